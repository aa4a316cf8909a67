"""The vehicle's own parameters: PX4's multicopter rate controller (``mc_rate_control``).

These belong to the autopilot, not to the firmware controller (:mod:`firmware_model.params`):
a rigid plant's vehicle (:class:`fta_hil.fleet.plant.RigidPlant`) serves them over the PARAM
protocol after the firmware's rows, under PX4's names, and its rate loop reads them while it
runs. Rows are shaped as :data:`firmware_model.params.PARAMS` (``name, type, default, min,
max, unit, description``), validated by the same code.

Defaults are PX4's (src/modules/mc_rate_control/mc_rate_control_params.c, v1.14). PX4's
output is a *normalised* torque per axis in [-1, 1] (the control allocator's full scale);
here 1 is the plant's torque limit on that axis (``torque_limit``, N m), so PX4's gains mean
what they mean on a vehicle whose full-scale torque is that limit (docs/plant.md). The ranges
are wider than the hints QGroundControl shows for PX4 (e.g. MC_ROLLRATE_P 0.01 .. 0.5), so a
CubeSat's gains (small torque, large inertia) fit.
"""

from __future__ import annotations

import array

from firmware_model.params import DEFAULT, check_value, param_index

__all__ = ["RATE_PARAMS", "RateParams"]

_Row = tuple[str, str, int | float, int | float, int | float, str, str]


def _axis(axis: str, short: str, p: float, i: float, d: float) -> tuple[_Row, ...]:
    """The six rows of one axis (``ROLL``, ``PITCH``, ``YAW``; integrator limit ``short``)."""
    a = axis.lower()
    return (
        (f"MC_{axis}RATE_P", "f", p, 0.0, 1000.0, "",
         f"{axis.capitalize()} rate P gain: normalised torque per rad/s of {a} rate error"),
        (f"MC_{axis}RATE_I", "f", i, 0.0, 1000.0, "",
         f"{axis.capitalize()} rate I gain: normalised torque per rad of integrated {a} rate "
         "error"),
        (f"MC_{axis}RATE_D", "f", d, 0.0, 100.0, "",
         f"{axis.capitalize()} rate D gain, on the measured rate's derivative (not the "
         "error's): normalised torque per rad/s^2"),
        (f"MC_{axis}RATE_FF", "f", 0.0, 0.0, 1000.0, "",
         f"{axis.capitalize()} rate feed-forward: normalised torque per rad/s of setpoint"),
        (f"MC_{axis}RATE_K", "f", 1.0, 0.01, 100.0, "",
         f"{axis.capitalize()} rate controller gain: multiplies P, I and D (not FF)"),
        (f"MC_{short}_INT_LIM", "f", 0.3, 0.0, 1.0, "",
         f"{axis.capitalize()} rate integrator limit, normalised torque"),
    )


#: PX4's rate-controller parameters (one table: validation, MAVLink PARAM, docs).
RATE_PARAMS: tuple[_Row, ...] = (
    *_axis("ROLL", "RR", 0.15, 0.2, 0.003),
    *_axis("PITCH", "PR", 0.15, 0.2, 0.003),
    *_axis("YAW", "YR", 0.2, 0.1, 0.0),
    ("IMU_DGYRO_CUTOFF", "f", 30.0, 0.0, 1000.0, "Hz",
     "Cutoff of the second-order low-pass on the rate derivative (D term); 0 disables it"),
)

#: Row offsets inside one axis' six rows, and where each axis starts
ROW_P, ROW_I, ROW_D, ROW_FF, ROW_K, ROW_INT_LIM = 0, 1, 2, 3, 4, 5
AXIS_ROWS = 6
DGYRO_CUTOFF = 3 * AXIS_ROWS


class RateParams:
    """One vehicle's rate-controller values, indexed like :data:`RATE_PARAMS`; ``version``
    increments on every accepted change (the rate loop re-reads its gains then). Unknown
    names, wrong types and values out of range are refused as the firmware's table refuses
    them (``KeyError`` / ``ValueError`` naming the parameter, the value and the range)."""

    def __init__(self, overrides: dict[str, float] | None = None) -> None:
        self.values = array.array("d", [float(r[DEFAULT]) for r in RATE_PARAMS])
        self.version = 0
        if overrides:
            for name in overrides:
                self.set(name, overrides[name])

    def index(self, name: str) -> int:
        """Row of ``name``; -1 when unknown."""
        return param_index(name, RATE_PARAMS)

    def set(self, name: str, value: object) -> float:
        """Validate and store; return the stored value. On error nothing changes."""
        v = check_value(name, value, RATE_PARAMS)
        self.values[param_index(name, RATE_PARAMS)] = v
        self.version += 1
        return v

    def get(self, name: str) -> float:
        k = param_index(name, RATE_PARAMS)
        if k < 0:
            raise KeyError("unknown parameter " + repr(name))
        return self.values[k]

    def as_dict(self) -> dict[str, float]:
        return {r[0]: self.values[k] for k, r in enumerate(RATE_PARAMS)}

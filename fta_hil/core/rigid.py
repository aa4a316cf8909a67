"""The rigid plant's configuration: inertia presets (with their sources), torque limits, the
inner rate loop's rate and parameters, each checked with the field named (docs/plant.md).

The plant itself (Euler's equations, the PX4-style rate loop, the integrator) is
:class:`fta_hil.fleet.plant.RigidPlant`; this module only says what it is built from, so that
a scenario (:mod:`fta_hil.core.scenarios`), a fleet spec and the command line agree on it.

Frames: body FRD; the inertia is about the centre of mass in the body frame (kg m^2); the
torque limit is per body axis (N m), the full scale of the rate loop's normalised output.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from bridge.mavlink.px4_params import RATE_PARAMS, RateParams
from fta_hil.errors import ConfigError

__all__ = ["PLANT_DEFAULTS", "PLANT_FIELDS", "PLANT_KINDS", "PRESETS", "Preset", "RigidModel",
           "check_plant", "inertia_matrix", "lowpass2p", "plant_of", "plant_text", "rigid_model"]

#: what the plant is: ``kinematic`` (the paper's model: the commanded body rates are the body
#: rates) or ``rigid`` (Euler's equations behind a PX4-style rate loop)
PLANT_KINDS = ("kinematic", "rigid")

Matrix3 = tuple[float, float, float, float, float, float, float, float, float]


@dataclass(frozen=True)
class Preset:
    """A vehicle the rigid plant can be: principal inertia (kg m^2, body FRD, diagonal), the
    rate loop's torque full scale per axis (N m), its rate (Hz), its parameters over PX4's
    defaults, and where the numbers come from."""

    name: str
    inertia: tuple[float, float, float]
    torque_limit: tuple[float, float, float]
    rate_loop_hz: float
    rate_params: dict[str, float] = field(default_factory=dict)
    source: str = ""


# PX4 SITL's Gazebo "iris" (Tools/sitl_gazebo, models/iris/iris.sdf): base_link inertia
# 0.029125, 0.029125, 0.055225 kg m^2, mass 1.5 kg; rotors at x = +-0.13 m, y = +-0.22 / +-0.20 m,
# motorConstant 5.84e-6 N/(rad/s)^2, maxRotVelocity 1100 rad/s (7.07 N a rotor), momentConstant
# 0.06 m. Torque full scale: each rotor's thrust margin about hover (7.07 N - 1.52 kg * g / 4 =
# 3.34 N) on its lever: roll 3.34 * (0.22 + 0.20 + 0.22 + 0.20) = 2.8 N m, pitch 3.34 * 4 * 0.13
# = 1.7 N m, yaw 3.34 * 4 * 0.06 = 0.8 N m. Rate loop: PX4's IMU_GYRO_RATEMAX default, 400 Hz;
# gains: PX4's defaults (bridge/mavlink/px4_params.py).
_QUAD = Preset("quadrotor", (0.029125, 0.029125, 0.055225), (2.8, 1.7, 0.8), 400.0, {},
               "PX4 SITL Gazebo iris (iris.sdf): inertia; torque from its rotor model about "
               "hover; PX4's default rate gains at IMU_GYRO_RATEMAX 400 Hz")

# A 3U CubeSat at the CubeSat Design Specification's (rev 14) mass limit, 4.0 kg, as a uniform
# cuboid 0.10 x 0.10 x 0.34 m with its long axis on body z: Jxx = Jyy = m (0.1^2 + 0.34^2) / 12
# = 0.041867, Jzz = m (0.1^2 + 0.1^2) / 12 = 0.006667 kg m^2. Torque: an assumed reaction-wheel
# set of 2 mN m per axis (the order of commercial 3U wheels; not one datasheet). Rate loop:
# 100 Hz (an assumed ADCS loop); P for a ~2 rad/s loop bandwidth, P = 2 J / torque (PX4's
# quadrotor gains would give 0.007 rad/s), no I or D (no disturbance torques modelled).
_SAT_J = (4.0 * (0.1**2 + 0.34**2) / 12.0, 4.0 * (0.1**2 + 0.34**2) / 12.0,
          4.0 * (0.1**2 + 0.1**2) / 12.0)
_SAT_T = 0.002
_SAT = Preset("cubesat-3u", _SAT_J, (_SAT_T, _SAT_T, _SAT_T), 100.0,
              {"MC_ROLLRATE_P": round(2.0 * _SAT_J[0] / _SAT_T, 3),
               "MC_PITCHRATE_P": round(2.0 * _SAT_J[1] / _SAT_T, 3),
               "MC_YAWRATE_P": round(2.0 * _SAT_J[2] / _SAT_T, 3),
               "MC_ROLLRATE_I": 0.0, "MC_PITCHRATE_I": 0.0, "MC_YAWRATE_I": 0.0,
               "MC_ROLLRATE_D": 0.0, "MC_PITCHRATE_D": 0.0, "MC_YAWRATE_D": 0.0},
              "3U CubeSat, 4 kg (CubeSat Design Specification rev 14 limit) as a uniform "
              "10 x 10 x 34 cm cuboid; 2 mN m wheels assumed; P for ~2 rad/s bandwidth")

PRESETS: dict[str, Preset] = {p.name: p for p in (_QUAD, _SAT)}

def lowpass2p(fc: float, fs: float) -> tuple[float, float, float, float, float]:
    """PX4's ``math::LowPassFilter2p`` (second-order Butterworth, direct form II) at cutoff
    ``fc`` for sample rate ``fs`` (Hz): ``(b0, b1, b2, a1, a2)``; a pass-through ``(1, 0, 0, 0,
    0)`` when the cutoff is 0 or not below the Nyquist rate, as PX4's."""
    if fc <= 0.0 or fc >= 0.5 * fs:
        return (1.0, 0.0, 0.0, 0.0, 0.0)
    ohm = math.tan(math.pi * fc / fs)
    c2 = 2.0 * math.cos(math.pi / 4.0) * ohm
    c = 1.0 + c2 + ohm * ohm
    b0 = ohm * ohm / c
    return (b0, 2.0 * b0, b0, 2.0 * (ohm * ohm - 1.0) / c, (1.0 - c2 + ohm * ohm) / c)


#: the rate loop's rate: from the control rate to this (Hz)
RATE_LOOP_MAX_HZ = 20000.0


@dataclass(frozen=True)
class RigidModel:
    """A rigid plant resolved for one control period: inertia (row-major 3x3, kg m^2, body FRD),
    torque full scale per axis (N m), sub-steps of the rate loop per control tick and their
    rate (Hz), the rate loop's parameter values (every row of
    :data:`bridge.mavlink.px4_params.RATE_PARAMS`) and the preset named (None: custom)."""

    inertia: Matrix3
    torque_limit: tuple[float, float, float]
    substeps: int
    rate_loop_hz: float
    rate_params: dict[str, float]
    preset: str | None

    def summary(self) -> dict[str, Any]:
        return {"plant": "rigid", "inertia": list(self.inertia), "preset": self.preset,
                "torque_limit": list(self.torque_limit), "rate_loop_hz": self.rate_loop_hz,
                "substeps": self.substeps, "rate_params": dict(self.rate_params)}


def plant_text(summary: dict[str, Any]) -> str | None:
    """A result table's ``plant`` row from a summary's ``plant`` section (:meth:`RigidModel.summary`);
    None for the kinematic plant (no row)."""
    if summary.get("plant") != "rigid":
        return None
    J = summary["inertia"]
    return (f"rigid, {summary['preset'] or 'custom'}: J diag {J[0]:.4g}, {J[4]:.4g}, {J[8]:.4g} "
            f"kg m^2, torque limit {', '.join(f'{t:g}' for t in summary['torque_limit'])} N m, "
            f"rate loop {summary['rate_loop_hz']:g} Hz")


def _number(v: object) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def inertia_matrix(value: object, field: str = "inertia") -> tuple[Matrix3, str | None]:
    """``value`` (a preset's name, ``[Jxx, Jyy, Jzz]`` or a 3x3 list, kg m^2) as a row-major
    3x3 and the preset's name; a :class:`ConfigError` naming ``field`` unless it is a real
    body's inertia: finite, symmetric, positive definite, its principal moments satisfying the
    triangle inequality (J1 + J2 >= J3)."""
    allowed = (f"{' | '.join(PRESETS)}, [Jxx, Jyy, Jzz] or a symmetric positive-definite 3x3 "
               "(kg m^2, body FRD)")
    if isinstance(value, str):
        if value not in PRESETS:
            raise ConfigError(field, value, allowed)
        a, b, c = PRESETS[value].inertia
        return (a, 0.0, 0.0, 0.0, b, 0.0, 0.0, 0.0, c), value
    rows: list[list[float]]
    if isinstance(value, (list, tuple)) and len(value) == 3 and all(
            _number(v) is not None for v in value):
        d = [float(v) for v in value]
        rows = [[d[0], 0.0, 0.0], [0.0, d[1], 0.0], [0.0, 0.0, d[2]]]
    elif (isinstance(value, (list, tuple)) and len(value) == 3
          and all(isinstance(r, (list, tuple)) and len(r) == 3
                  and all(_number(v) is not None for v in r) for r in value)):
        rows = [[float(v) for v in r] for r in value]
    elif (isinstance(value, (list, tuple)) and len(value) == 9
          and all(_number(v) is not None for v in value)):
        f = [float(v) for v in value]
        rows = [f[0:3], f[3:6], f[6:9]]
    else:
        raise ConfigError(field, value, allowed)
    scale = max(abs(v) for r in rows for v in r)
    for i in range(3):
        for j in range(i + 1, 3):
            if abs(rows[i][j] - rows[j][i]) > 1e-12 * max(scale, 1e-300):
                raise ConfigError(field, value, allowed, f"not symmetric: J[{i}][{j}] = "
                                  f"{rows[i][j]!r} but J[{j}][{i}] = {rows[j][i]!r}")
    import numpy as np

    eig = np.linalg.eigvalsh(np.array(rows))
    if not float(eig[0]) > 0.0:
        raise ConfigError(field, value, allowed, f"not positive definite: eigenvalues "
                          f"{', '.join(f'{e:.6g}' for e in eig)} kg m^2")
    if float(eig[0] + eig[1]) < float(eig[2]) * (1.0 - 1e-9):
        raise ConfigError(field, value, allowed, "no rigid body has these principal moments: "
                          f"{eig[0]:.6g} + {eig[1]:.6g} < {eig[2]:.6g} (J1 + J2 >= J3)")
    m = (rows[0][0], rows[0][1], rows[0][2], rows[1][0], rows[1][1], rows[1][2], rows[2][0],
         rows[2][1], rows[2][2])
    return m, None


def _torque(value: object, field: str) -> tuple[float, float, float]:
    allowed = "N m > 0 per body axis: one number or [x, y, z]"
    vals: Sequence[object] = [value] * 3 if _number(value) is not None else (
        value if isinstance(value, (list, tuple)) and len(value) == 3 else [])
    out = [_number(v) for v in vals]
    if len(out) != 3 or any(v is None or v <= 0.0 for v in out):
        raise ConfigError(field, value, allowed)
    return (float(out[0]), float(out[1]), float(out[2]))  # type: ignore[arg-type]


def rigid_model(inertia: object, torque_limit: object, rate_loop_hz: object,
                rate_params: object, dt: float, *, names: dict[str, str] | None = None
                ) -> RigidModel:
    """The rigid plant for control period ``dt`` (s). ``inertia``: a preset's name
    (:data:`PRESETS`), ``[Jxx, Jyy, Jzz]`` or 3x3; ``torque_limit``: N m per axis, None for the
    preset's (a custom inertia needs one); ``rate_loop_hz``: a whole number of sub-steps of
    ``dt``, at least the control rate (0: the preset's rate rounded to whole sub-steps, 400 Hz
    for a custom inertia); ``rate_params``: PX4 rate-loop parameters over the preset's. Bad
    values are a :class:`ConfigError` naming the field (as ``names`` calls it, e.g.
    ``{"inertia": "--inertia"}``; default the spec's field names)."""
    nm = names or {}

    def f(key: str) -> str:
        return nm.get(key, key)

    J, preset = inertia_matrix(inertia, f("inertia"))
    pre = PRESETS.get(preset) if preset is not None else None
    if torque_limit is None:
        if pre is None:
            raise ConfigError(f("torque_limit"), None, "N m > 0 per body axis: one number "
                              "or [x, y, z]", "a custom inertia has no preset torque limit")
        tl = pre.torque_limit
    else:
        tl = _torque(torque_limit, f("torque_limit"))
    control_hz = 1.0 / dt
    hz = _number(rate_loop_hz)
    f_hz = f("rate_loop_hz")
    allowed = (f"0 (the preset's, to whole sub-steps) or a whole multiple of the control rate "
               f"{control_hz:g} Hz, up to {RATE_LOOP_MAX_HZ:g} Hz")
    if hz is None or hz < 0.0:
        raise ConfigError(f_hz, rate_loop_hz, allowed)
    if hz == 0.0:
        substeps = max(1, round((pre.rate_loop_hz if pre is not None else 400.0) * dt))
    else:
        if hz < control_hz * (1.0 - 1e-9):
            raise ConfigError(f_hz, rate_loop_hz, allowed, f"below the control rate "
                              f"{control_hz:g} Hz: the rate loop runs sub-steps of each tick")
        substeps = round(hz * dt)
        if abs(substeps - hz * dt) > 1e-6 * hz * dt:
            raise ConfigError(f_hz, rate_loop_hz, allowed, f"{hz:g} Hz is {hz * dt:.6g} "
                              "sub-steps of a tick: not a whole number")
    if substeps / dt > RATE_LOOP_MAX_HZ * (1.0 + 1e-9):
        raise ConfigError(f_hz, rate_loop_hz, allowed)
    if not isinstance(rate_params, dict):
        raise ConfigError(f("rate_params"), rate_params, "a table NAME = value of "
                          + ", ".join(r[0] for r in RATE_PARAMS))
    over = dict(pre.rate_params) if pre is not None else {}
    over.update(rate_params)
    try:
        store = RateParams(over)
    except KeyError as e:
        raise ConfigError(f("rate_params"), rate_params, "PX4's rate-loop names: "
                          + ", ".join(r[0] for r in RATE_PARAMS), str(e).strip("\"'").split(
                              ";")[0]) from None
    except ValueError as e:
        raise ConfigError(f("rate_params"), rate_params, "values in their ranges",
                          str(e)) from None
    return RigidModel(J, tl, int(substeps), substeps / dt, store.as_dict(), preset)


def check_plant(plant: object, inertia: object, torque_limit: object, rate_loop_hz: object,
                rate_params: object, dt: float, *, names: dict[str, str] | None = None
                ) -> RigidModel | None:
    """The plant a spec describes: None for ``kinematic`` (which takes none of the rigid
    plant's options: each given is refused by name), else :func:`rigid_model`."""
    nm = names or {}
    if plant not in PLANT_KINDS:
        raise ConfigError(nm.get("plant", "plant"), plant, " | ".join(PLANT_KINDS))
    if plant == "kinematic":
        for name, v, default in (("inertia", inertia, "quadrotor"),
                                 ("torque_limit", torque_limit, None),
                                 ("rate_loop_hz", rate_loop_hz, 0.0),
                                 ("rate_params", rate_params, {})):
            if v != default:
                raise ConfigError(nm.get(name, name), v, f"the default ({default!r}) with plant "
                                  "= kinematic", "it sets the rigid plant: give plant = rigid")
        return None
    return rigid_model(inertia, torque_limit, rate_loop_hz, rate_params, dt, names=nm)


#: the fields of a fleet spec (and of a scenario's ``plant``) that say what the plant is, and
#: their defaults (the kinematic plant)
PLANT_DEFAULTS: dict[str, Any] = {"plant": "kinematic", "inertia": "quadrotor", "torque_limit": None,
                                  "rate_loop_hz": 0.0, "rate_params": {}}
PLANT_FIELDS = tuple(PLANT_DEFAULTS)


def plant_of(fields: dict[str, Any], dt: float, *, names: dict[str, str] | None = None
             ) -> RigidModel | None:
    """:func:`check_plant` of some of the plant's fields (:data:`PLANT_FIELDS`; the others at
    their defaults), e.g. a scenario's ``plant``; an unknown field is refused by name."""
    nm = names or {}
    for k in fields:
        if k not in PLANT_DEFAULTS:
            raise ConfigError(nm.get(k, k), fields[k], "one of " + ", ".join(PLANT_FIELDS))
    d = {**PLANT_DEFAULTS, **fields}
    return check_plant(d["plant"], d["inertia"], d["torque_limit"], d["rate_loop_hz"],
                       d["rate_params"], dt, names=nm)

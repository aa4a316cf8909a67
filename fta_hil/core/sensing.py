"""The measurement model's settings: what a vehicle's attitude estimate and gyro get wrong.

A :class:`SensorModel` is plain data (it travels in a fleet spec as ``sensor``, a scenario may
carry one); the per-tick sensor that applies it is :class:`fta_hil.fleet.sensor.Sensor`, and
docs/sensors.md describes the model. Every draw is counter-based (a hash of the seed, the agent,
the tick and the axis), so a run's noise depends on nothing but these settings.

Units: ``att_noise`` rad (per-axis standard deviation of the body-frame rotation vector of the
attitude error), ``gyro_noise`` rad/s (per-axis standard deviation of the white rate noise),
``gyro_bias`` rad/s (per-axis standard deviation of each agent's constant bias, drawn once per
agent), ``delay`` ticks of the control period (sensor to controller).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

from fta_hil.errors import ConfigError

__all__ = ["ATT_NOISE_MAX", "GYRO_MAX", "SENSOR_KEYS", "SensorModel", "sensor_model"]

#: the largest attitude-noise standard deviation accepted (rad): beyond it the error's rotation
#: reaches the principal branch's edge (pi) within a few draws and the "estimate" means nothing
ATT_NOISE_MAX = 0.5
#: the largest gyro noise or bias standard deviation accepted (rad/s): the vehicle's own
#: largest body rate (:class:`bridge.mavlink.vehicle.MavlinkVehicle`'s ``max_body_rate``)
GYRO_MAX = 100.0
#: the largest seed: the noise hashes it as an unsigned 64-bit integer
SEED_MAX = 2**64 - 1

#: the settings' names, as the spec's ``sensor`` table and the TOML keys spell them (the
#: command line: ``--att-noise``, ``--gyro-noise``, ``--gyro-bias``, ``--sensor-delay``,
#: ``--sensor-seed``)
SENSOR_KEYS = ("att_noise", "gyro_noise", "gyro_bias", "delay", "seed")


@dataclass(frozen=True)
class SensorModel:
    """Attitude-estimate noise, gyro noise and bias, and a sensor-to-controller delay (see the
    module docstring for units). All zero: the vehicle reports the truth, as without a model.
    Build it with :func:`sensor_model` to have bad values named as the user spelled them."""

    att_noise: float = 0.0
    gyro_noise: float = 0.0
    gyro_bias: float = 0.0
    delay: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        _checked(asdict(self), _names(None, "sensor."), "sensor.")

    @property
    def active(self) -> bool:
        """Whether the model changes anything the vehicle reports."""
        return bool(self.att_noise or self.gyro_noise or self.gyro_bias or self.delay)

    def check_steps(self, steps: int, field: str = "sensor.delay") -> None:
        """A delay must leave the run something to see: ``delay < steps``."""
        if self.delay >= steps:
            raise ConfigError(field, self.delay, f"0 .. {steps - 1} ticks (less than the run's "
                              f"{steps} ticks)", "a delay longer than the run reports nothing "
                              "but the initial state")

    def to_dict(self) -> dict[str, Any]:
        """The spec's ``sensor`` table: ``{}`` when inactive (the spec, its JSON and its digest
        stay what they were without a model), else every setting."""
        return asdict(self) if self.active else {}

    def describe(self) -> str:
        """One line: ``att 0.01 rad, gyro 0.005 rad/s + bias 0.002 rad/s, delay 3 ticks, seed 0``."""
        if not self.active:
            return "off (the truth)"
        return (f"att {self.att_noise:g} rad, gyro {self.gyro_noise:g} rad/s + bias "
                f"{self.gyro_bias:g} rad/s, delay {self.delay} ticks, seed {self.seed}")


def _names(fields: Mapping[str, str] | None, prefix: str) -> dict[str, str]:
    return {k: (fields or {}).get(k, f"{prefix}{k}") for k in SENSOR_KEYS}


def sensor_model(values: Mapping[str, Any], *, fields: Mapping[str, str] | None = None,
                 prefix: str = "sensor.") -> SensorModel:
    """A :class:`SensorModel` from ``values`` (keys of :data:`SENSOR_KEYS`; missing ones 0),
    every value checked first: an unknown key, a negative, non-finite or too large noise, a
    negative delay or a bad seed is a :class:`ConfigError` naming the field (``fields[key]``,
    e.g. ``--att-noise``, else ``prefix + key``), the value and the allowed range."""
    return SensorModel(**_checked(values, _names(fields, prefix), prefix))


def _checked(values: Mapping[str, Any], names: dict[str, str], prefix: str) -> dict[str, Any]:
    if not isinstance(values, Mapping):
        raise ConfigError(prefix.rstrip("."), values, f"a table of {', '.join(SENSOR_KEYS)}")
    for k in values:
        if k not in SENSOR_KEYS:
            raise ConfigError(f"{prefix}{k}", values[k], f"one of the keys {', '.join(SENSOR_KEYS)}")
    out: dict[str, Any] = {}
    for k, hi, unit in (("att_noise", ATT_NOISE_MAX, "rad"), ("gyro_noise", GYRO_MAX, "rad/s"),
                        ("gyro_bias", GYRO_MAX, "rad/s")):
        v = values.get(k, 0.0)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
                math.isfinite(v) and 0.0 <= v <= hi):
            raise ConfigError(names[k], v, f"a standard deviation in 0 .. {hi:g} {unit}")
        out[k] = float(v)
    for k, top, what in (("delay", math.inf, "an integer number of ticks >= 0 (less than the "
                                             "run's ticks)"),
                         ("seed", SEED_MAX, f"an integer in 0 .. {SEED_MAX}")):
        n = values.get(k, 0)
        if isinstance(n, float) and n.is_integer():
            n = int(n)
        if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= top:
            raise ConfigError(names[k], n, what)
        out[k] = n
    return out

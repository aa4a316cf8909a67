"""One agent's sensor: between its plant's truth and what its vehicle reports (docs/sensors.md).

A :class:`Sensor` takes the plant's attitude and body rates once per tick (:meth:`Sensor.sample`)
and is the vehicle's :class:`bridge.mavlink.vehicle.VehicleState`: ATTITUDE_QUATERNION,
ATTITUDE and ATTITUDE_TARGET carry its estimate, so the controller steps on it and publishes
it on the mesh, as a real agent shares its estimate, not the truth. A fleet without a
measurement model has no sensor at all (the vehicle reads the plant).

The measurement of tick ``k`` (frames: body FRD, world NED; ``q`` body to world, w first)::

    q_meas(k)  = q(k) ⊗ exp(att_noise · n_a(k))            n_a: three standard normals
    w_meas(k)  = w(k) + gyro_noise · n_g(k) + b              b: the agent's constant bias,
                                                               gyro_bias · three standard normals

and tick ``k`` reports the measurement of tick ``k - delay``. Before the run (and, for an agent
restarted at tick ``k0``, before ``k0``) the body sat still at its state then: the ring is
primed with the measurements of ticks ``k0 - delay .. k0`` of that state, each with its own
tick's noise, so an agent restarted from where its body rested gets the very numbers it would
have had if never killed.

Every normal is counter-based: :func:`uniform` hashes ``(seed, agent, tick, stream)`` with
splitmix64's finaliser, and Box-Muller turns two uniforms into two normals. Nothing is shared
between agents or kept between ticks, so the noise does not depend on how agents are split over
workers, on restarts or on the order anything runs, and the reference
(:mod:`fta_hil.fleet.reference`) computes the same bits with the same functions.

Part of the compiled hot path (:mod:`bridge.accel`) when a model is on: pure ``math`` and the
firmware's SO(3) maps (:mod:`firmware_model.so3lite`); no numpy (the replay of a whole run,
:func:`fta_hil.fleet.launch.measured_trajectory`, lives with the run's files).
"""

from __future__ import annotations

import array
import math

from firmware_model.so3lite import quat_mul, rotvec_to_quat
from fta_hil.core.sensing import SensorModel

__all__ = ["Sensor", "gauss_pair", "sensor_for", "uniform"]

_M64 = 0xFFFFFFFFFFFFFFFF
_TWO_PI = 2.0 * math.pi
_2_53 = 1.0 / 9007199254740992.0
#: the streams of one tick: normals (0, 1) and (2, 3) the attitude error's x, y and z (3 pairs
#: with the gyro's x), (4, 5) the gyro's y and z; the bias draws streams 6..9 of tick 0
_BIAS_STREAM = 6


def _mix(z: int) -> int:
    """splitmix64's step and finaliser on a 64-bit unsigned ``z``."""
    z = (z + 0x9E3779B97F4A7C15) & _M64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _M64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _M64
    return z ^ (z >> 31)


def _agent_key(seed: int, agent: int) -> int:
    """The hash state after ``seed`` and ``agent`` (constant per sensor)."""
    return _mix(_mix(seed & _M64) ^ (agent & _M64))


def _tick_key(agent_key: int, tick: int) -> int:
    """The hash state after ``tick`` too (once per sample)."""
    return _mix(agent_key ^ (tick & _M64))


def _uniform(tick_key: int, stream: int) -> float:
    return float((_mix(tick_key ^ (stream & _M64)) >> 11) + 1) * _2_53


def _gauss(tick_key: int, pair: int) -> tuple[float, float]:
    u1 = _uniform(tick_key, 2 * pair)
    u2 = _uniform(tick_key, 2 * pair + 1)
    r = math.sqrt(-2.0 * math.log(u1))
    th = _TWO_PI * u2
    return r * math.cos(th), r * math.sin(th)


def uniform(seed: int, agent: int, tick: int, stream: int) -> float:
    """A uniform draw in ``(0, 1]`` (53 bits) for ``(seed, agent, tick, stream)``: splitmix64's
    finaliser chained over the four (``tick`` may be negative, the ticks before the run: two's
    complement, 64 bits)."""
    return _uniform(_tick_key(_agent_key(seed, agent), tick), stream)


def gauss_pair(seed: int, agent: int, tick: int, pair: int) -> tuple[float, float]:
    """Two independent standard normals (Box-Muller) from streams ``2 pair`` and ``2 pair + 1``."""
    return _gauss(_tick_key(_agent_key(seed, agent), tick), pair)


class Sensor:
    """Agent ``agent``'s sensor (see the module docstring): ``att_noise`` rad, ``gyro_noise``
    and ``gyro_bias`` rad/s (standard deviations per axis), ``delay`` ticks, ``seed``; primed
    at tick ``k0`` with the body at rest at ``q0`` (rates ``w0``)."""

    def __init__(self, agent: int, att_noise: float, gyro_noise: float, gyro_bias: float,
                 delay: int, seed: int, q0: tuple[float, float, float, float],
                 w0: tuple[float, float, float] = (0.0, 0.0, 0.0), k0: int = 0) -> None:
        self.agent = agent
        self.att_noise = att_noise
        self.gyro_noise = gyro_noise
        self.delay = delay
        self.seed = seed
        self._key = _agent_key(seed, agent)
        t0 = _tick_key(self._key, 0)
        b0, b1 = _gauss(t0, _BIAS_STREAM // 2)
        b2, _ = _gauss(t0, _BIAS_STREAM // 2 + 1)
        #: the agent's constant gyro bias (rad/s, body FRD)
        self.bias: tuple[float, float, float] = (gyro_bias * b0, gyro_bias * b1, gyro_bias * b2)
        self._gyro = gyro_noise != 0.0 or gyro_bias != 0.0
        self._q: list[tuple[float, float, float, float]] = [q0] * (delay + 1)
        self._w: list[tuple[float, float, float]] = [w0] * (delay + 1)
        self._pos = 0
        self._scratch = array.array("d", [0.0] * 8)
        self.q: tuple[float, float, float, float] = q0
        self.w: tuple[float, float, float] = w0
        self.prime(k0, q0, w0)

    def prime(self, k0: int, q0: tuple[float, float, float, float],
              w0: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        """Start over at tick ``k0`` with the body at rest at ``q0`` since before ``k0 - delay``:
        the ring holds the measurements of ticks ``k0 - delay .. k0``; tick ``k0`` reports that
        of ``k0 - delay``."""
        d = self.delay
        for j in range(d + 1):
            self._q[j], self._w[j] = self.measure(k0 - d + j, q0, w0)
        self._pos = 0
        self.q = self._q[0]
        self.w = self._w[0]

    def measure(self, k: int, q: tuple[float, float, float, float],
                w: tuple[float, float, float]
                ) -> tuple[tuple[float, float, float, float], tuple[float, float, float]]:
        """The measurement taken at tick ``k`` of the truth ``q``, ``w`` (no delay)."""
        tk = _tick_key(self._key, k)
        qm = q
        g3 = 0.0
        if self.att_noise != 0.0:
            s = self.att_noise
            g0, g1 = _gauss(tk, 0)
            g2, g3 = _gauss(tk, 1)
            b = self._scratch  # exp(δ) at 0..3, q ⊗ exp(δ) at 4..7: the firmware's own maps
            rotvec_to_quat(s * g0, s * g1, s * g2, b, 0)
            quat_mul(q[0], q[1], q[2], q[3], b[0], b[1], b[2], b[3], b, 4)
            mw, mx, my, mz = b[4], b[5], b[6], b[7]
            n = math.sqrt(mw * mw + mx * mx + my * my + mz * mz)
            qm = (mw / n, mx / n, my / n, mz / n)
        wm = w
        if self._gyro:
            sg = self.gyro_noise
            if self.att_noise == 0.0:
                _, g3 = _gauss(tk, 1)
            h4, h5 = _gauss(tk, 2)
            bx_, by_, bz_ = self.bias
            wm = (w[0] + sg * g3 + bx_, w[1] + sg * h4 + by_, w[2] + sg * h5 + bz_)
        return qm, wm

    def sample(self, k: int, q: tuple[float, float, float, float],
               w: tuple[float, float, float]) -> None:
        """Tick ``k``'s truth (the plant's attitude and body rates): measured now, reported
        ``delay`` ticks later; from now on :meth:`attitude` reports the measurement of tick
        ``k - delay``."""
        pos = self._pos
        self._q[pos], self._w[pos] = self.measure(k, q, w)
        pos += 1
        if pos > self.delay:
            pos = 0
        self._pos = pos
        self.q = self._q[pos]
        self.w = self._w[pos]

    def attitude(self) -> tuple[float, float, float, float]:
        """The reported attitude estimate (unit quaternion body FRD to world NED, w first)."""
        return self.q

    def body_rates(self) -> tuple[float, float, float]:
        """The reported gyro rates (rad/s, body FRD)."""
        return self.w


def sensor_for(model: SensorModel, agent: int, q0: tuple[float, float, float, float],
               k0: int = 0) -> Sensor | None:
    """Agent ``agent``'s sensor under ``model``, primed at tick ``k0`` at rest at ``q0``; None
    when the model changes nothing (the vehicle then reads its plant directly)."""
    if not model.active:
        return None
    return Sensor(agent, model.att_noise, model.gyro_noise, model.gyro_bias, model.delay,
                  model.seed, q0, (0.0, 0.0, 0.0), k0)


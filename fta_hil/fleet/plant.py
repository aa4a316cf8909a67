"""The simulated attitude plant of one agent: an exact zero-order hold on SO(3).

``R <- R exp(h hat(omega))`` as quaternions, ``q <- normalise(q * exp_q(h omega))``, in scalar
floating point with exactly the operations (and C-library ``sin``/``cos``) of the vectorised
simulator's step (:func:`fta_hil.sim.engine._plant_step`), so a fleet of these plants reproduces the
simulator and the reference fleet bit for bit. Frames: body FRD, world NED; ``q`` maps body to
world, w first; ``omega`` in rad/s in the body frame.
"""

from __future__ import annotations

import math

from fta_hil.core import so3
from fta_hil.errors import ConfigError

__all__ = ["Plant"]

_SMALL = 1e-2


class Plant:
    """One rigid body's attitude (no dynamics beyond kinematics: rates are commanded)."""

    def __init__(self, x0: tuple[float, float, float]) -> None:
        x = so3.validate_rotvecs([list(x0)], field="x0")[0]
        q = so3.quat_exp(x, libm=True)
        self.q: tuple[float, float, float, float] = (float(q[0]), float(q[1]), float(q[2]), float(q[3]))
        self.omega: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def attitude(self) -> tuple[float, float, float, float]:
        return self.q

    def body_rates(self) -> tuple[float, float, float]:
        return self.omega

    def step(self, h: float, omega: tuple[float, float, float]) -> None:
        """Hold ``omega`` for ``h`` seconds."""
        if not (h > 0 and math.isfinite(h)):
            raise ConfigError("h", h, "a finite number of seconds > 0")
        self.omega = omega
        vx, vy, vz = h * omega[0], h * omega[1], h * omega[2]
        t = math.sqrt(vx * vx + vy * vy + vz * vz)
        half = 0.5 * t
        if half < _SMALL:
            t2 = half * half
            sinc = 1.0 - t2 / 6.0 + t2 * t2 / 120.0 - t2 * t2 * t2 / 5040.0
        else:
            sinc = math.sin(half) / half
        k = 0.5 * sinc
        bw, bx, by, bz = math.cos(half), k * vx, k * vy, k * vz
        aw, ax, ay, az = self.q
        w = aw * bw - ax * bx - ay * by - az * bz
        x = aw * bx + ax * bw + ay * bz - az * by
        y = aw * by - ax * bz + ay * bw + az * bx
        z = aw * bz + ax * by - ay * bx + az * bw
        n = math.sqrt(w * w + x * x + y * y + z * z)
        self.q = (w / n, x / n, y / n, z / n)

    @property
    def angle(self) -> float:
        """Rotation angle of the attitude (rad, in [0, pi])."""
        w, x, y, z = self.q
        return 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), abs(w))

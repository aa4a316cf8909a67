"""The rigid plant over a whole fleet at once (numpy rows, one per agent): the vectorised
simulator's form of :class:`fta_hil.fleet.plant.RigidPlant`, the same rate loop and integrator
operation for operation on ``(n, 3)`` arrays (docs/plant.md). It agrees with the scalar plant
to rounding (numpy's products and sums are ordered differently), not bit for bit: a fleet is
compared bit for bit with the reference fleet, which flies the scalar plant.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from fta_hil.core import so3
from fta_hil.core.rigid import RigidModel, lowpass2p

__all__ = ["RigidFleet"]

Array = NDArray[np.float64]

_G1 = 0.5 - math.sqrt(3.0) / 6.0
_G2 = 0.5 + math.sqrt(3.0) / 6.0
_MAGNUS2 = math.sqrt(3.0) / 12.0
_I_FACTOR_RATE = math.radians(400.0)
_AXES = ("ROLL", "PITCH", "YAW")
_LIMITS = ("MC_RR_INT_LIM", "MC_PR_INT_LIM", "MC_YR_INT_LIM")


class RigidFleet:
    """``n`` rigid bodies of one model, at rest: body rates ``w``, the rate loops' integrators,
    filtered rate derivatives and low-pass states (each ``(n, 3)``)."""

    def __init__(self, n: int, model: RigidModel) -> None:
        rp = model.rate_params
        k = np.array([rp[f"MC_{a}RATE_K"] for a in _AXES])
        self.kp = k * np.array([rp[f"MC_{a}RATE_P"] for a in _AXES])
        self.ki = k * np.array([rp[f"MC_{a}RATE_I"] for a in _AXES])
        self.kd = k * np.array([rp[f"MC_{a}RATE_D"] for a in _AXES])
        self.ff = np.array([rp[f"MC_{a}RATE_FF"] for a in _AXES])
        self.lim = np.array([rp[name] for name in _LIMITS])
        self.cutoff = float(rp["IMU_DGYRO_CUTOFF"])
        self.J = np.array(model.inertia).reshape(3, 3)
        self.Ji = np.linalg.inv(self.J)
        self.torque_limit = np.array(model.torque_limit)
        self.substeps = model.substeps
        z = np.zeros((n, 3))
        self.w, self.integral, self.accel, self.d1, self.d2 = z, z, z, z, z
        self.torque = z

    def _euler(self, w: Array, tau: Array) -> Array:
        """``J^-1 (tau - w x J w)`` per row."""
        return np.asarray((tau - np.cross(w, w @ self.J.T)) @ self.Ji.T)

    def step(self, q: Array, sp: Array, h: float) -> tuple[Array, tuple[Array, ...]]:
        """The rate loops track ``sp`` (``(n, 3)`` rad/s, body FRD) for ``h`` s from attitudes
        ``q`` (``(n, 4)``): the new attitudes and the new state, for :meth:`commit` (the caller
        may refuse the step: a ball exit)."""
        n = self.substeps
        ds = h / n
        b0, b1, b2, a1, a2 = lowpass2p(self.cutoff, 1.0 / ds)
        w, integ, acc, d1, d2 = self.w, self.integral, self.accel, self.d1, self.d2
        tau = self.torque
        hs = 0.5 * ds
        for _ in range(n):
            e = sp - w
            u = self.kp * e + integ - self.kd * acc + self.ff * sp
            ei = np.where(u > 1.0, np.minimum(e, 0.0), np.where(u < -1.0, np.maximum(e, 0.0), e))
            u = np.clip(u, -1.0, 1.0)
            f = ei / _I_FACTOR_RATE
            f = np.maximum(0.0, 1.0 - f * f)
            ri = integ + f * self.ki * ei * ds
            integ = np.where(np.isfinite(ri), np.clip(ri, -self.lim, self.lim), integ)
            tau = u * self.torque_limit
            k1 = self._euler(w, tau)
            k2 = self._euler(w + hs * k1, tau)
            k3 = self._euler(w + hs * k2, tau)
            k4 = self._euler(w + ds * k3, tau)
            wn = w + (ds / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            m1 = self._euler(wn, tau)
            wa = _hermite(_G1, ds, w, wn, k1, m1)
            wb = _hermite(_G2, ds, w, wn, k1, m1)
            v = hs * (wa + wb) + (_MAGNUS2 * ds * ds) * np.cross(wa, wb)
            qn = so3.quat_mul(q, so3.quat_exp(v, libm=True))
            q = qn / np.sqrt(np.sum(qn * qn, axis=1))[:, None]
            d0 = (wn - w) / ds - d1 * a1 - d2 * a2
            acc = d0 * b0 + d1 * b1 + d2 * b2
            d1, d2 = d0, d1
            w = wn
        return np.asarray(q), (w, integ, acc, d1, d2, tau)

    def commit(self, state: tuple[Array, ...]) -> None:
        """Take the state :meth:`step` returned."""
        self.w, self.integral, self.accel, self.d1, self.d2, self.torque = state


def _hermite(s: float, ds: float, a: Array, b: Array, ma: Array, mb: Array) -> Array:
    s2, s3 = s * s, s * s * s
    return np.asarray((2.0 * s3 - 3.0 * s2 + 1.0) * a + ((s3 - 2.0 * s2 + s) * ds) * ma
                      + (-2.0 * s3 + 3.0 * s2) * b + ((s3 - s2) * ds) * mb)

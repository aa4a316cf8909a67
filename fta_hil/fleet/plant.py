"""The simulated attitude plant of one agent: an exact zero-order hold on SO(3) (the paper's
kinematic plant, :class:`Plant`), or a rigid body behind a PX4-style rate loop
(:class:`RigidPlant`, docs/plant.md).

``R <- R exp(h hat(omega))`` as quaternions, ``q <- normalise(q * exp_q(h omega))``, in scalar
floating point with exactly the operations (and C-library ``sin``/``cos``) of the vectorised
simulator's step (:func:`fta_hil.sim.engine._plant_step`), so a fleet of these plants reproduces the
simulator and the reference fleet bit for bit. Frames: body FRD, world NED; ``q`` maps body to
world, w first; ``omega`` in rad/s in the body frame.
"""

from __future__ import annotations

import math

from bridge.mavlink import px4_params as px4
from bridge.mavlink.px4_params import RateParams
from fta_hil.core import so3
from fta_hil.core.rigid import lowpass2p
from fta_hil.errors import ConfigError

__all__ = ["Plant", "RigidPlant", "advance", "euler_rates", "rigid_substep"]

_SMALL = 1e-2


def advance(q: tuple[float, float, float, float], vx: float, vy: float, vz: float
            ) -> tuple[float, float, float, float]:
    """``normalise(q * exp_q(v))``: the attitude ``q`` (body to world, w first) turned by the
    body-frame rotation vector ``v`` (rad), in the simulator's exact operations."""
    t = math.sqrt(vx * vx + vy * vy + vz * vz)
    half = 0.5 * t
    if half < _SMALL:
        t2 = half * half
        sinc = 1.0 - t2 / 6.0 + t2 * t2 / 120.0 - t2 * t2 * t2 / 5040.0
    else:
        sinc = math.sin(half) / half
    k = 0.5 * sinc
    bw, bx, by, bz = math.cos(half), k * vx, k * vy, k * vz
    aw, ax, ay, az = q
    w = aw * bw - ax * bx - ay * by - az * bz
    x = aw * bx + ax * bw + ay * bz - az * by
    y = aw * by - ax * bz + ay * bw + az * bx
    z = aw * bz + ax * by - ay * bx + az * bw
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return (w / n, x / n, y / n, z / n)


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
        self.q = advance(self.q, h * omega[0], h * omega[1], h * omega[2])

    @property
    def angle(self) -> float:
        """Rotation angle of the attitude (rad, in [0, pi])."""
        w, x, y, z = self.q
        return 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), abs(w))


_G1 = 0.5 - math.sqrt(3.0) / 6.0  # the two Gauss-Legendre points of a sub-step (fractions)
_G2 = 0.5 + math.sqrt(3.0) / 6.0
_MAGNUS2 = math.sqrt(3.0) / 12.0
_I_FACTOR_RATE = math.radians(400.0)  # PX4's rate-error scale of the integrator's gain cut


def euler_rates(w0: float, w1: float, w2: float, t0: float, t1: float, t2: float,
                J: tuple[float, float, float, float, float, float, float, float, float],
                Ji: tuple[float, float, float, float, float, float, float, float, float]
                ) -> tuple[float, float, float]:
    """Euler's equations: ``w' = J^-1 (tau - w x J w)`` (body frame; rad/s^2 from rad/s, N m
    and the row-major inertia ``J`` and its inverse ``Ji``, kg m^2)."""
    h0 = J[0] * w0 + J[1] * w1 + J[2] * w2
    h1 = J[3] * w0 + J[4] * w1 + J[5] * w2
    h2 = J[6] * w0 + J[7] * w1 + J[8] * w2
    r0 = t0 - (w1 * h2 - w2 * h1)
    r1 = t1 - (w2 * h0 - w0 * h2)
    r2 = t2 - (w0 * h1 - w1 * h0)
    return (Ji[0] * r0 + Ji[1] * r1 + Ji[2] * r2, Ji[3] * r0 + Ji[4] * r1 + Ji[5] * r2,
            Ji[6] * r0 + Ji[7] * r1 + Ji[8] * r2)


def rigid_substep(q: tuple[float, float, float, float], w: tuple[float, float, float],
                  tau: tuple[float, float, float], ds: float,
                  J: tuple[float, float, float, float, float, float, float, float, float],
                  Ji: tuple[float, float, float, float, float, float, float, float, float]
                  ) -> tuple[tuple[float, float, float, float], tuple[float, float, float]]:
    """One sub-step of ``ds`` seconds with the torque ``tau`` held: the body rates by classic
    RK4 of Euler's equations, the attitude by the exact exponential map of the fourth-order
    Magnus rotation vector ``ds/2 (wa + wb) + sqrt(3) ds^2/12 (wa x wb)``, ``wa`` and ``wb``
    the rates at the sub-step's Gauss points from the cubic Hermite interpolant of the RK4
    step (both ends' rates and Euler accelerations). Local error O(ds^5) in both."""
    t0, t1, t2 = tau
    a0, a1, a2 = w
    k1 = euler_rates(a0, a1, a2, t0, t1, t2, J, Ji)
    hs = 0.5 * ds
    k2 = euler_rates(a0 + hs * k1[0], a1 + hs * k1[1], a2 + hs * k1[2], t0, t1, t2, J, Ji)
    k3 = euler_rates(a0 + hs * k2[0], a1 + hs * k2[1], a2 + hs * k2[2], t0, t1, t2, J, Ji)
    k4 = euler_rates(a0 + ds * k3[0], a1 + ds * k3[1], a2 + ds * k3[2], t0, t1, t2, J, Ji)
    s6 = ds / 6.0
    b0 = a0 + s6 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
    b1 = a1 + s6 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
    b2 = a2 + s6 * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])
    m1 = euler_rates(b0, b1, b2, t0, t1, t2, J, Ji)
    wa = _hermite(_G1, ds, a0, a1, a2, b0, b1, b2, k1, m1)
    wb = _hermite(_G2, ds, a0, a1, a2, b0, b1, b2, k1, m1)
    c = _MAGNUS2 * ds * ds
    v0 = hs * (wa[0] + wb[0]) + c * (wa[1] * wb[2] - wa[2] * wb[1])
    v1 = hs * (wa[1] + wb[1]) + c * (wa[2] * wb[0] - wa[0] * wb[2])
    v2 = hs * (wa[2] + wb[2]) + c * (wa[0] * wb[1] - wa[1] * wb[0])
    return advance(q, v0, v1, v2), (b0, b1, b2)


def _hermite(s: float, ds: float, a0: float, a1: float, a2: float, b0: float, b1: float,
             b2: float, ma: tuple[float, float, float], mb: tuple[float, float, float]
             ) -> tuple[float, float, float]:
    """The cubic Hermite interpolant at fraction ``s`` of a sub-step of ``ds`` from rates ``a``
    to ``b`` with derivatives ``ma`` and ``mb``."""
    s2 = s * s
    s3 = s2 * s
    h00 = 2.0 * s3 - 3.0 * s2 + 1.0
    h10 = (s3 - 2.0 * s2 + s) * ds
    h01 = -2.0 * s3 + 3.0 * s2
    h11 = (s3 - s2) * ds
    return (h00 * a0 + h10 * ma[0] + h01 * b0 + h11 * mb[0],
            h00 * a1 + h10 * ma[1] + h01 * b1 + h11 * mb[1],
            h00 * a2 + h10 * ma[2] + h01 * b2 + h11 * mb[2])


class RigidPlant(Plant):
    """One rigid body, ``J w' = tau - w x J w``, behind a PX4-style rate loop that tracks the
    commanded body rates (docs/plant.md).

    Each :meth:`step` of ``h`` runs ``substeps`` sub-steps of ``ds = h / substeps``; each one:
    the rate loop computes the normalised torque (per axis, PX4's ``RateControl::update``:
    ``K P e + integral - K D dw_f + FF sp``, ``e = sp - w``, ``dw_f`` the measured rate's
    derivative through PX4's second-order low-pass at IMU_DGYRO_CUTOFF), clips it to [-1, 1]
    (1 = ``torque_limit`` on that axis, N m), updates the integrator (PX4's anti-windup: not
    further into a saturated direction, gain cut at large errors, clamped to the INT_LIM), and
    the body advances under that torque held for ``ds`` (:func:`rigid_substep`). Gains come
    from ``params`` (:class:`bridge.mavlink.px4_params.RateParams`, the vehicle serves them
    over PARAM) and are re-read at the start of a step after any change.

    :meth:`body_rates` is the body's own rate ``w`` (what the vehicle reports), ``omega`` the
    setpoint last held, ``torque`` the last sub-step's torque (N m), ``impulse`` the actuator
    effort since construction, ``integral |tau| dt`` (N m s, the Euclidean norm of each
    sub-step's held torque times ``ds``, summed)."""

    def __init__(self, x0: tuple[float, float, float],
                 inertia: tuple[float, float, float, float, float, float, float, float, float],
                 torque_limit: tuple[float, float, float], substeps: int,
                 params: RateParams) -> None:
        super().__init__(x0)
        if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise ConfigError("substeps", substeps, "an integer >= 1 (rate-loop sub-steps a tick)")
        for v in torque_limit:
            if not (v > 0 and math.isfinite(v)):
                raise ConfigError("torque_limit", torque_limit, "N m > 0 per body axis")
        J = inertia
        det = (J[0] * (J[4] * J[8] - J[5] * J[7]) - J[1] * (J[3] * J[8] - J[5] * J[6])
               + J[2] * (J[3] * J[7] - J[4] * J[6]))
        if not (det > 0 and math.isfinite(det)):
            raise ConfigError("inertia", inertia, "a positive-definite 3x3 (kg m^2)")
        self.J = J
        self.Ji = ((J[4] * J[8] - J[5] * J[7]) / det, (J[2] * J[7] - J[1] * J[8]) / det,
                   (J[1] * J[5] - J[2] * J[4]) / det, (J[5] * J[6] - J[3] * J[8]) / det,
                   (J[0] * J[8] - J[2] * J[6]) / det, (J[2] * J[3] - J[0] * J[5]) / det,
                   (J[3] * J[7] - J[4] * J[6]) / det, (J[1] * J[6] - J[0] * J[7]) / det,
                   (J[0] * J[4] - J[1] * J[3]) / det)
        self.torque_limit = torque_limit
        self.substeps = substeps
        self.params = params
        self.w: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.torque: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.impulse = 0.0
        self._integral = [0.0, 0.0, 0.0]
        self._accel = [0.0, 0.0, 0.0]  # the filtered derivative of the measured rate
        self._d1 = [0.0, 0.0, 0.0]  # the low-pass's delay elements (direct form II)
        self._d2 = [0.0, 0.0, 0.0]
        self._kp = [0.0, 0.0, 0.0]
        self._ki = [0.0, 0.0, 0.0]
        self._kd = [0.0, 0.0, 0.0]
        self._ff = [0.0, 0.0, 0.0]
        self._lim = [0.0, 0.0, 0.0]
        self._version = -1
        self._ds = -1.0
        self._lp = (1.0, 0.0, 0.0, 0.0, 0.0)  # b0, b1, b2, a1, a2; (1, 0...): pass-through

    def body_rates(self) -> tuple[float, float, float]:
        return self.w

    def _load_gains(self) -> None:
        v = self.params.values
        for a in range(3):
            base = a * px4.AXIS_ROWS
            k = v[base + px4.ROW_K]
            self._kp[a] = k * v[base + px4.ROW_P]
            self._ki[a] = k * v[base + px4.ROW_I]
            self._kd[a] = k * v[base + px4.ROW_D]
            self._ff[a] = v[base + px4.ROW_FF]
            self._lim[a] = v[base + px4.ROW_INT_LIM]
        self._version = self.params.version
        self._ds = -1.0  # the cutoff may have changed: the low-pass is designed again

    def _design_lowpass(self, ds: float) -> None:
        """PX4's ``math::LowPassFilter2p`` (second-order Butterworth) at IMU_DGYRO_CUTOFF for
        the sample rate ``1 / ds``; off (pass-through) when the cutoff is 0 or not below the
        Nyquist rate, as PX4's."""
        self._lp = lowpass2p(self.params.values[px4.DGYRO_CUTOFF], 1.0 / ds)
        self._ds = ds

    def step(self, h: float, omega: tuple[float, float, float]) -> None:
        """The rate loop tracks ``omega`` (rad/s, body FRD) for ``h`` seconds."""
        if not (h > 0 and math.isfinite(h)):
            raise ConfigError("h", h, "a finite number of seconds > 0")
        self.omega = omega
        if self.params.version != self._version:
            self._load_gains()
        n = self.substeps
        ds = h / n
        if ds != self._ds:
            self._design_lowpass(ds)
        b0, b1, b2, a1, a2 = self._lp
        kp, ki, kd, ff, lim = self._kp, self._ki, self._kd, self._ff, self._lim
        integ, acc, d1, d2 = self._integral, self._accel, self._d1, self._d2
        tl = self.torque_limit
        q, w = self.q, self.w
        u = [0.0, 0.0, 0.0]
        effort = 0.0
        for _ in range(n):
            for a in range(3):
                sp = omega[a]
                e = sp - w[a]
                ua = kp[a] * e + integ[a] - kd[a] * acc[a] + ff[a] * sp
                ei = e
                if ua > 1.0:  # saturated: the integrator goes no further that way
                    ua = 1.0
                    ei = min(ei, 0.0)
                elif ua < -1.0:
                    ua = -1.0
                    ei = max(ei, 0.0)
                f = ei / _I_FACTOR_RATE
                f = max(0.0, 1.0 - f * f)
                ri = integ[a] + f * ki[a] * ei * ds
                if math.isfinite(ri):  # as PX4: an invalid result is not propagated
                    integ[a] = min(max(ri, -lim[a]), lim[a])
                u[a] = ua
            tau = (u[0] * tl[0], u[1] * tl[1], u[2] * tl[2])
            effort += math.sqrt(tau[0] * tau[0] + tau[1] * tau[1] + tau[2] * tau[2])
            q, wn = rigid_substep(q, w, tau, ds, self.J, self.Ji)
            for a in range(3):  # the measured rate's derivative, low-passed (for the D term)
                x = (wn[a] - w[a]) / ds
                d0 = x - d1[a] * a1 - d2[a] * a2
                acc[a] = d0 * b0 + d1[a] * b1 + d2[a] * b2
                d2[a] = d1[a]
                d1[a] = d0
            w = wn
            self.torque = tau
        self.q = q
        self.w = w
        self.impulse += effort * ds

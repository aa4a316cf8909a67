"""One agent's finite-time attitude-synchronization controller: a state object and a pure step.

Use, once per base tick ``tick`` (an integer counted by the shell; the firmware has no clock)::

    ctrl.set_attitude(qw, qx, qy, qz)     # own attitude as received (e.g. ATTITUDE_QUATERNION)
    publish(ctrl.x)                        # own rotation vector x_i = log(R_i), rad
    ctrl.table.update(j, x0, x1, x2, tick) # for each neighbour state received
    cmd = ctrl.step(tick)                  # body-rate command, rad/s (body frame), array('d', 3)

``step`` computes a new command when ``tick % FTA_RATE_DIV == 0`` and otherwise returns the held
one (a fixed-rate loop under a zero-order hold). The law comes from the parameter table:

* protocol 1: ``u = sum_j a_ij (x_j - x_i)`` over fresh neighbours, then ``f_i``: sign
  (``g u/|u|``, 0 at 0), linear (``k u``) or saturated linear;
* protocol 2: ``g sum_j a_ij sign_c(x_j - x_i)``;
* discretisation of the sign: plain; boundary layer (``g u/max(|u|, width)``); or the implicit
  SO(3) step: the target is ``y = x + relax * u/d`` (``d`` = sum of fresh weights, ``relax``
  the fraction of the way to the neighbour average); with ``e = log(R^T exp(y))``, if
  ``|e| <= g h`` the command ``e/h`` lands exactly on it; else, inside the capture zone
  ``|u|/d <= K g h``, it heads along the geodesic at ``g e/|e|``; else it is the paper's law.
  As ``h -> 0`` the zone vanishes and the paper's law is recovered.

The output is saturated to ``FTA_RATE_MAX`` per axis (scaled, so the direction is kept), then
quantised as an actuator interface would be (none, int16 counts, a few levels, float32); a
non-finite result is never output (zeros, counted as a fault).

Every code of the law tables (``laws``, read here through their re-export in ``params``: a
compiled build then looks them up in a compiled module) has its branch here; codes it does not
know (a row added to the tables before its branch) give zero commands, counted as faults, never
another law.

Portable: imports only ``array`` and ``math``; no module-level state, no clock, no I/O; the
step allocates no containers. Runs unchanged under MicroPython.
"""

import array
import math

from . import params as prm
from .neighbours import NeighbourTable
from .so3lite import quat_mul, quat_to_rotvec, rotvec_to_quat

_PI = math.pi
_INT16 = 32767.0


def _round_half_away(s: float) -> float:
    """Round to the nearest integer (halves away from 0), in float arithmetic."""
    a = abs(s) + 0.5
    r = a - math.fmod(a, 1.0)
    return r if s >= 0.0 else -r


def _implements(protocol: int, law: int, disc: int, quant: int) -> bool:
    """Whether :meth:`Controller.step` has a branch for these codes of the law tables."""
    if protocol == prm.PROTO_DIRECTION:
        if law != prm.LAW_SIGN and law != prm.LAW_LINEAR and law != prm.LAW_SATURATED:
            return False
    elif protocol != prm.PROTO_COMPONENT:
        return False
    if disc != prm.DISC_PLAIN and disc != prm.DISC_BOUNDARY and disc != prm.DISC_IMPLICIT:
        return False
    return (quant == prm.QUANT_NONE or quant == prm.QUANT_INT16 or quant == prm.QUANT_LEVELS
            or quant == prm.QUANT_FLOAT32)


class Controller:
    """State of one agent's controller. ``agent_id`` is the agent's index in the graph."""

    def __init__(self, agent_id: object, params: "prm.ParamStore | None" = None,
                 capacity: object = 8) -> None:  # object: validated here (see bridge.accel)
        if isinstance(agent_id, bool) or not isinstance(agent_id, int) or agent_id < 0:
            raise ValueError("agent_id = " + repr(agent_id) + "; allowed: integer >= 0")
        self.agent_id = agent_id
        self.params = params if params is not None else prm.ParamStore()
        self.table = NeighbourTable(capacity)
        self.q = array.array("d", [1.0, 0.0, 0.0, 0.0])  # own attitude, unit, w >= 0
        self.x = array.array("d", [0.0, 0.0, 0.0])  # own rotation vector (rad)
        self.cmd = array.array("d", [0.0, 0.0, 0.0])  # body-rate command (rad/s)
        self.own_valid = False
        # counters (read by the shell for telemetry)
        self.runs = 0
        self.faults = 0  # steps with no valid own attitude or a non-finite result
        self.isolated = 0  # steps with no fresh neighbour
        self.stale_excluded = 0  # neighbour entries left out for staleness
        self.attitude_rejected = 0
        self.saturated = 0
        # scratch (preallocated; the step writes only into these)
        self._u = array.array("d", [0.0, 0.0, 0.0])
        self._qa = array.array("d", [0.0, 0.0, 0.0, 0.0])
        self._qb = array.array("d", [0.0, 0.0, 0.0, 0.0])
        self._e = array.array("d", [0.0, 0.0, 0.0])
        self._f32 = array.array("f", [0.0])
        # derived constants (refreshed when the parameter store changes)
        self._version = -1
        self._derive()

    # ------------------------------------------------------------------ configuration
    def _derive(self) -> None:
        v = self.params.values
        idx = prm.param_index
        self._protocol = int(v[idx("FTA_PROTOCOL")])
        self._law = int(v[idx("FTA_LAW")])
        self._g = v[idx("FTA_GAIN")]
        self._k = v[idx("FTA_LIN_GAIN")]
        self._lim = v[idx("FTA_LIN_LIMIT")]
        self._disc = int(v[idx("FTA_DISC")])
        self._width = v[idx("FTA_BL_WIDTH")]
        self._capk = v[idx("FTA_CAPTURE_K")]
        self._relax = v[idx("FTA_RELAX")]
        self._zero = v[idx("FTA_ZERO_TOL")]
        self._rmax = v[idx("FTA_RATE_MAX")]
        self._quant = int(v[idx("FTA_QUANT")])
        self._levels = float((int(v[idx("FTA_QUANT_LVL")]) - 1) // 2)
        self._div = v[idx("FTA_RATE_DIV")]
        self._h = v[idx("FTA_RATE_DIV")] / v[idx("FTA_BASE_HZ")]
        self._stale = v[idx("FTA_STALE_TCK")]
        self._implemented = _implements(self._protocol, self._law, self._disc, self._quant)
        self._version = self.params.version

    def add_neighbour(self, agent_id: object, weight: object = 1.0) -> int:
        if agent_id == self.agent_id:
            raise ValueError("neighbour id = " + repr(agent_id) + " is the agent itself")
        return self.table.add(agent_id, weight)

    # ------------------------------------------------------------------ inputs
    def set_attitude(self, qw: float, qx: float, qy: float, qz: float) -> bool:
        """Take the own attitude (unit quaternion, w first). A non-finite quaternion, one whose
        norm is off by more than 1e-3, or a rotation angle at pi is rejected (counted) and
        the controller holds zero rates until a valid one arrives. Returns acceptance."""
        n2 = qw * qw + qx * qx + qy * qy + qz * qz
        if n2 - n2 != 0.0 or abs(n2 - 1.0) > 2e-3:  # non-finite (NaN - NaN, inf - inf) or not unit
            self._reject_attitude()
            return False
        n = math.sqrt(n2)
        if qw < 0.0:
            n = -n
        w = qw / n
        x = qx / n
        y = qy / n
        z = qz / n
        # principal rotation vector, as so3lite.quat_to_rotvec (inlined: this runs every tick)
        s = math.sqrt(x * x + y * y + z * z)
        theta = 2.0 * math.atan2(s, w)
        if theta >= _PI:
            self._reject_attitude()
            return False
        k = theta / s if s > 0.0 else 2.0 / w
        xv = self.x
        xv[0] = k * x
        xv[1] = k * y
        xv[2] = k * z
        q = self.q
        q[0] = w
        q[1] = x
        q[2] = y
        q[3] = z
        self.own_valid = True
        return True

    def _reject_attitude(self) -> None:
        """Invalid own attitude: count it and hold zero rates from now on (also between control
        ticks) until a valid one arrives."""
        self.attitude_rejected += 1
        self.own_valid = False
        cmd = self.cmd
        cmd[0] = 0.0
        cmd[1] = 0.0
        cmd[2] = 0.0

    # ------------------------------------------------------------------ the step
    def step(self, tick: int) -> "array.array[float]":
        """Body-rate command (rad/s) for base tick ``tick``; recomputed on the control period."""
        if self._version != self.params.version:
            self._derive()
        t = float(tick)
        if math.fmod(t, self._div) != 0.0:
            return self.cmd
        self.runs += 1
        cmd = self.cmd
        if not self.own_valid or not self._implemented:
            self.faults += 1
            cmd[0] = 0.0
            cmd[1] = 0.0
            cmd[2] = 0.0
            return cmd
        component = self._protocol == prm.PROTO_COMPONENT
        d = self._component_sum(t) if component else self._neighbour_sum(t)
        if d <= 0.0:
            self.isolated += 1
            cmd[0] = 0.0
            cmd[1] = 0.0
            cmd[2] = 0.0
            return cmd
        u = self._u
        if self._protocol == prm.PROTO_COMPONENT:
            g = self._g
            if self._disc == prm.DISC_IMPLICIT and self._implicit(d, g * d * math.sqrt(3.0)):
                pass
            else:
                cmd[0] = g * u[0]
                cmd[1] = g * u[1]
                cmd[2] = g * u[2]
        elif self._law == prm.LAW_SIGN:
            self._sign(d)
        else:
            k = self._k
            c0 = k * u[0]
            c1 = k * u[1]
            c2 = k * u[2]
            if self._law == prm.LAW_SATURATED:
                nc = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
                if nc > self._lim:
                    s = self._lim / nc
                    c0 *= s
                    c1 *= s
                    c2 *= s
            cmd[0] = c0
            cmd[1] = c1
            cmd[2] = c2
        self._output()
        return cmd

    def _neighbour_sum(self, t: float) -> float:
        """``u = sum a_ij (x_j - x_i)`` over fresh entries into ``_u``; return ``d = sum a_ij``."""
        tb = self.table
        x = self.x
        xs = tb.x
        u = self._u
        u0 = 0.0
        u1 = 0.0
        u2 = 0.0
        d = 0.0
        rx = tb.rx_tick
        stale = self._stale
        wt = tb.weight
        x0 = x[0]
        x1 = x[1]
        x2 = x[2]
        n = tb.n
        k = -1
        while k + 1 < n:  # a while loop: no range object per step
            k += 1
            r = rx[k]
            if r < 0.0 or t - r > stale:
                self.stale_excluded += 1
                continue
            w = wt[k]
            j = 3 * k
            u0 += w * (xs[j] - x0)
            u1 += w * (xs[j + 1] - x1)
            u2 += w * (xs[j + 2] - x2)
            d += w
        u[0] = u0
        u[1] = u1
        u[2] = u2
        return d

    def _component_sum(self, t: float) -> float:
        """Protocol 2: ``_u = sum a_ij sign_c(x_j - x_i)``; the plain neighbour sum goes to
        ``_e`` (for the implicit step); return ``d``."""
        tb = self.table
        x = self.x
        xs = tb.x
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        v0 = 0.0
        v1 = 0.0
        v2 = 0.0
        d = 0.0
        rx = tb.rx_tick
        stale = self._stale
        wt = tb.weight
        x0 = x[0]
        x1 = x[1]
        x2 = x[2]
        n = tb.n
        k = -1
        while k + 1 < n:  # a while loop: no range object per step
            k += 1
            r = rx[k]
            if r < 0.0 or t - r > stale:
                self.stale_excluded += 1
                continue
            w = wt[k]
            j = 3 * k
            a = xs[j] - x0
            b = xs[j + 1] - x1
            c = xs[j + 2] - x2
            v0 += w * a
            v1 += w * b
            v2 += w * c
            s0 += w if a > 0.0 else (-w if a < 0.0 else 0.0)
            s1 += w if b > 0.0 else (-w if b < 0.0 else 0.0)
            s2 += w if c > 0.0 else (-w if c < 0.0 else 0.0)
            d += w
        u = self._u
        u[0] = s0
        u[1] = s1
        u[2] = s2
        e = self._e
        e[0] = v0
        e[1] = v1
        e[2] = v2
        return d

    def _sign(self, d: float) -> None:
        """Protocol-1 sign agent, with the configured discretisation, into ``cmd``."""
        u = self._u
        cmd = self.cmd
        g = self._g
        nu = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
        if self._disc == prm.DISC_IMPLICIT:
            e = self._e
            e[0] = u[0]
            e[1] = u[1]
            e[2] = u[2]
            if self._implicit(d, g):
                return
        if self._disc == prm.DISC_BOUNDARY:
            s = g / (nu if nu > self._width else self._width)
        elif nu > self._zero and nu > 0.0:
            s = g / nu
        else:
            s = 0.0  # sign(0) = 0: never a fixed direction
        cmd[0] = s * u[0]
        cmd[1] = s * u[1]
        cmd[2] = s * u[2]

    def _implicit(self, d: float, speed: float) -> bool:
        """Implicit SO(3) step toward ``y = x + relax * v/d`` where ``v`` (the plain neighbour
        sum) is in ``_e``. Writes ``cmd`` and returns True inside the capture zone."""
        e = self._e
        nv = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
        h = self._h
        if nv > self._capk * self._g * h * d:
            return False
        x = self.x
        r = self._relax / d
        y0 = x[0] + r * e[0]
        y1 = x[1] + r * e[1]
        y2 = x[2] + r * e[2]
        ny = y0 * y0 + y1 * y1 + y2 * y2
        if ny - ny != 0.0:  # overflowed sums (huge weights): sin/cos of inf would raise
            return False  # the paper's law then, whose non-finite result _output zeroes
        qa = self._qa
        qb = self._qb
        rotvec_to_quat(y0, y1, y2, qa, 0)
        q = self.q
        # relative rotation R^T exp(y) = conj(q) * q_y
        quat_mul(q[0], -q[1], -q[2], -q[3], qa[0], qa[1], qa[2], qa[3], qb, 0)
        quat_to_rotvec(qb[0], qb[1], qb[2], qb[3], e, 0)
        ne = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
        cmd = self.cmd
        s = 1.0 / h if ne <= speed * h else speed / ne
        cmd[0] = s * e[0]
        cmd[1] = s * e[1]
        cmd[2] = s * e[2]
        return True

    def _output(self) -> None:
        """Saturate (direction kept) and quantise ``cmd``; never leave it non-finite."""
        cmd = self.cmd
        c0 = cmd[0]
        c1 = cmd[1]
        c2 = cmd[2]
        if not (math.isfinite(c0) and math.isfinite(c1) and math.isfinite(c2)):
            self.faults += 1
            cmd[0] = 0.0
            cmd[1] = 0.0
            cmd[2] = 0.0
            return
        rmax = self._rmax
        m = abs(c0)
        if abs(c1) > m:
            m = abs(c1)
        if abs(c2) > m:
            m = abs(c2)
        if m > rmax:
            self.saturated += 1
            s = rmax / m
            c0 *= s
            c1 *= s
            c2 *= s
        qm = self._quant
        if qm == prm.QUANT_INT16:
            f = _INT16 / rmax
            c0 = _round_half_away(c0 * f) / f
            c1 = _round_half_away(c1 * f) / f
            c2 = _round_half_away(c2 * f) / f
        elif qm == prm.QUANT_LEVELS:
            f = self._levels / rmax
            c0 = _round_half_away(c0 * f) / f
            c1 = _round_half_away(c1 * f) / f
            c2 = _round_half_away(c2 * f) / f
        elif qm == prm.QUANT_FLOAT32:
            b = self._f32
            b[0] = c0
            c0 = b[0]
            b[0] = c1
            c1 = b[0]
            b[0] = c2
            c2 = b[0]
        cmd[0] = c0
        cmd[1] = c1
        cmd[2] = c2

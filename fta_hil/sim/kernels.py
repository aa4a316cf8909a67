"""Fused numba kernels: the simulator's fast engine.

:class:`NumbaEngine` has the interface and semantics of :class:`fta_hil.sim.engine.NumpyEngine` with
``integrator="so3"``: the law of :func:`fta_hil.core.protocols.compute_rates` for plain protocols
(protocol 1 with per-agent ``sign`` / ``linear`` / ``saturated`` maps, ``sign_zero`` ``"zero"`` /
``"radial"`` with ``zero_tol``; protocol 2, component-wise sign with edge weights), held over each
step and applied exactly on SO(3): ``q <- normalize(q * exp_q(h omega))``, then ``x = log(q)``.

Layout
------
The state is a struct of arrays, double-buffered: ``Q[b, c, i]`` (buffer ``b`` in {0, 1},
component ``c`` = w, x, y, z, agent ``i``) and ``X[b, c, i]`` (rotation vector), every
``Q[b, c]`` / ``X[b, c]`` a contiguous float64 row. A step reads buffer ``b`` and writes buffer
``1 - b`` in one parallel pass over the agents, so no agent ever sees a neighbour's new value,
and a step in which an agent leaves the pi-ball (new ``w <= 0``) leaves the current buffer as it
was: the state is not updated, as in the numpy engine.

Two modes
---------
``exact=False`` (default, fast). The agents are cut into blocks; per block a gather loop forms the
neighbour sums ``u_i = sum_j a_ij (x_j - x_i)`` from the CSR adjacency, then one branch-free loop
gives every sign agent its step: ``|omega_i| = g_i`` whenever it is non-zero, so
``exp_q(h omega_i) = (cos(g_i h / 2), sin(g_i h / 2) u_i / |u_i|)`` from per-agent constants
computed once per step size, and ``x = log(q)`` uses an inlined rational ``atan``
(Cephes' reduction and coefficients, relative error ~2e-16) instead of the C library's
``atan2``. With no call left in it, LLVM vectorises that loop. Lipschitz agents (and every agent
under protocol 2) are then redone by the full formula. No ``fastmath``: every operation is IEEE;
results differ from the numpy engine only by rounding (~1e-16 per step).

``exact=True``. The same operations in the same order as ``compute_rates`` and
``NumpyEngine`` (C-library ``sin``/``cos``/``atan2``, the renormalisation inside ``quat_log``):
the trajectory is bit for bit that of the numpy engine, several times slower than the fast mode.

Why both: a sign law that chatters (``|u_i|`` of order ``g h``) amplifies any rounding
difference up to the chattering amplitude (~``g h``) within a few hundred steps. The numpy engine
started from a quaternion perturbed by one ulp departs from itself exactly as much, so that is
a property of the discontinuous law, not an error of either engine. Before the agents chatter the
two modes agree to ~1e-15; through chattering only ``exact=True`` reproduces the numpy run.

Fleets from :data:`PARALLEL_MIN_AGENTS` agents on use all of numba's threads, smaller ones one;
below :data:`SMALL_MAX_AGENTS` the fast mode runs a plain loop instead of the blocked kernel
(starting the thread pool costs ~1 us per step, more than such a fleet's whole step). Measured
here (2 cores, OpenMP layer): ~0.6 us + 33 ns/agent (plain loop), ~1.4 us + 20 ns/agent
(blocked, one thread), ~11 ns/agent (blocked, two threads, 1e5 agents). With numba's
``workqueue`` threading layer a parallel region costs tens of microseconds instead.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

from firmware_model import laws as fw
from fta_hil.core import so3
from fta_hil.core.graphs import Graph
from fta_hil.core.protocols import Protocol
from fta_hil.errors import ConfigError

__all__ = ["BLOCK", "PARALLEL_MIN_AGENTS", "SMALL_MAX_AGENTS", "NumbaEngine"]

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
#: Fleets at least this large run on all of numba's threads (smaller ones on one thread).
PARALLEL_MIN_AGENTS = 512
#: Fleets smaller than this (on one thread) use the plain-loop kernel in the fast mode.
SMALL_MAX_AGENTS = 64
#: Agents per block of the fast step (its scratch, 3 floats per agent, stays in L1).
BLOCK = 512
# Same switch point as fta_hil.core.so3._SMALL for the series of sin(t)/t.
_SMALL = 1e-2
# codes of the law tables (numba freezes globals into the compiled kernels)
_PROTO_DIRECTION = fw.PROTO_DIRECTION
_PROTO_COMPONENT = fw.PROTO_COMPONENT
_LAW_SIGN = fw.LAW_SIGN
#: The protocol-1 maps ``_law`` implements (``linear`` and ``saturated`` by one formula with the
#: agent's limit); a protocol with any other is refused, never run as another.
_KERNEL_LAWS = (fw.LAW_SIGN, fw.LAW_LINEAR, fw.LAW_SATURATED)

# atan on [0, inf): Cephes' ranges (0.66, tan(3 pi / 8)) and rational approximation.
_T3P8 = 2.41421356237309504880
_MOREBITS = 6.123233995736765886130e-17
_P0, _P1, _P2, _P3, _P4 = (
    -8.750608600031904122785e-1, -1.615753718733365076637e1, -7.500855792314704667340e1,
    -1.228866684490136173410e2, -6.485021904942025371773e1,
)
_Q0, _Q1, _Q2, _Q3, _Q4 = (
    2.485846490142306297962e1, 1.650270098316988542046e2, 4.328810604912902668951e2,
    4.853903996359136964868e2, 1.945506571482613964425e2,
)
_PIO2 = math.pi / 2.0
_PIO4 = math.pi / 4.0


# --------------------------------------------------------------------------- scalar pieces
@numba.njit(inline="always", cache=True, error_model="numpy")
def _log_coefficient(s: float, w: float) -> float:  # pragma: no cover - compiled
    """``2 atan2(s, w) / s`` for ``s >= 0``, ``w > 0`` (``2 / w`` at ``s = 0``): the factor that
    turns the vector part ``v`` (``|v| = s``) of a unit quaternion into its rotation vector."""
    t = s / w
    big = t > _T3P8
    mid = t > 0.66
    y = -w / s if big else ((t - 1.0) / (t + 1.0) if mid else t)
    z = y * y
    r = z * ((((_P0 * z + _P1) * z + _P2) * z + _P3) * z + _P4) / (
        ((((z + _Q0) * z + _Q1) * z + _Q2) * z + _Q3) * z + _Q4
    )
    base = _PIO2 + _MOREBITS if big else (_PIO4 + 0.5 * _MOREBITS if mid else 0.0)
    # small angle: atan(t) / t = 1 + r, so 2 atan(t) / s = (2 / w)(1 + r), no division by s
    return 2.0 * (base + (y * r + y)) / s if mid else (2.0 / w) * (1.0 + r)


@numba.njit(cache=True, error_model="numpy")
def _sinc(t: float) -> float:  # pragma: no cover - compiled
    """``sin(t) / t`` with the series of ``fta_hil.core.so3._sinc`` below ``_SMALL``."""
    if t < _SMALL:
        t2 = t * t
        return 1.0 - t2 / 6.0 + t2 * t2 / 120.0 - t2 * t2 * t2 / 5040.0
    return math.sin(t) / t


@numba.njit(inline="always", cache=True, error_model="numpy")
def _sign(d: float) -> float:  # pragma: no cover - compiled
    return 1.0 if d > 0.0 else (-1.0 if d < 0.0 else 0.0)


@numba.njit(cache=True, error_model="numpy")
def _neighbour_sum(
    i: int, xa0: Array, xa1: Array, xa2: Array,
    indptr: NDArray[np.int32], indices: NDArray[np.int32], data: Array, number: int,
) -> tuple[float, float, float]:  # pragma: no cover - compiled
    """Protocol 1: ``sum_j a_ij (x_j - x_i)``; protocol 2: ``sum_j a_ij sign_c(x_j - x_i)``;
    accumulated ``0 + t_1 + t_2 + ...`` in neighbour order, like ``protocols.neighbour_sums``."""
    xi0 = xa0[i]
    xi1 = xa1[i]
    xi2 = xa2[i]
    u0 = 0.0
    u1 = 0.0
    u2 = 0.0
    if number == _PROTO_DIRECTION:
        for p in range(indptr[i], indptr[i + 1]):
            j = indices[p]
            w = data[p]
            u0 += w * (xa0[j] - xi0)
            u1 += w * (xa1[j] - xi1)
            u2 += w * (xa2[j] - xi2)
    else:
        for p in range(indptr[i], indptr[i + 1]):
            j = indices[p]
            w = data[p]
            u0 += w * _sign(xa0[j] - xi0)
            u1 += w * _sign(xa1[j] - xi1)
            u2 += w * _sign(xa2[j] - xi2)
    return u0, u1, u2


@numba.njit(cache=True, error_model="numpy")
def _law(
    i: int, u0: float, u1: float, u2: float, x0: float, x1: float, x2: float,
    number: int, code: NDArray[np.int8], gain: Array, limit: Array, radial: bool,
    zero_tol: float,
) -> tuple[float, float, float]:  # pragma: no cover - compiled
    """``omega_i`` (rad/s) from the neighbour sum, operation by operation as
    ``protocols.compute_rates`` for a plain protocol (non-finite rates become 0)."""
    g = gain[i]
    if number == _PROTO_COMPONENT:
        r0 = g * u0
        r1 = g * u1
        r2 = g * u2
    elif code[i] == _LAW_SIGN:
        nu = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
        if radial and nu <= zero_tol:
            nx = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
            if nx > 0.0:
                r0 = g * x0 / nx
                r1 = g * x1 / nx
                r2 = g * x2 / nx
            else:
                r0 = 0.0
                r1 = 0.0
                r2 = 0.0
        else:
            s = g / nu if (nu > zero_tol and nu > 0.0) else 0.0
            r0 = s * u0
            r1 = s * u1
            r2 = s * u2
    else:
        r0 = g * u0
        r1 = g * u1
        r2 = g * u2
        nv = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        if nv > limit[i]:
            sc = limit[i] / nv
            r0 = r0 * sc
            r1 = r1 * sc
            r2 = r2 * sc
    if not (math.isfinite(r0) and math.isfinite(r1) and math.isfinite(r2)):
        return 0.0, 0.0, 0.0
    return r0, r1, r2


@numba.njit(cache=True, error_model="numpy")
def _plant_exact(
    w1: float, x1: float, y1: float, z1: float, r0: float, r1: float, r2: float, h: float,
) -> tuple[float, float, float, float, float, float, float]:  # pragma: no cover - compiled
    """``q * exp_q(h omega)`` renormalised, and its ``quat_log``, as ``sim._plant_step`` and
    ``so3.quat_log(libm=True)`` compute them (the log renormalises once more)."""
    a0 = h * r0
    a1 = h * r1
    a2 = h * r2
    half = 0.5 * math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    k = 0.5 * _sinc(half)
    ew = math.cos(half)
    e0 = k * a0
    e1 = k * a1
    e2 = k * a2
    qw = w1 * ew - x1 * e0 - y1 * e1 - z1 * e2
    qx = w1 * e0 + x1 * ew + y1 * e2 - z1 * e1
    qy = w1 * e1 - x1 * e2 + y1 * ew + z1 * e0
    qz = w1 * e2 + x1 * e1 - y1 * e0 + z1 * ew
    nq = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw = qw / nq
    qx = qx / nq
    qy = qy / nq
    qz = qz / nq
    n2 = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    aw = qw / n2
    ax = qx / n2
    ay = qy / n2
    az = qz / n2
    if aw < 0.0:
        aw = -aw
        ax = -ax
        ay = -ay
        az = -az
    s = math.sqrt(ax * ax + ay * ay + az * az)
    kx = 2.0 * math.atan2(s, aw) / s if s > 0.0 else 2.0 / aw
    return qw, qx, qy, qz, kx * ax, kx * ay, kx * az


@numba.njit(cache=True, error_model="numpy")
def _compose(
    i: int, ew: float, e0: float, e1: float, e2: float,
    qa0: Array, qa1: Array, qa2: Array, qa3: Array,
    xb0: Array, xb1: Array, xb2: Array, qb0: Array, qb1: Array, qb2: Array, qb3: Array,
) -> int:  # pragma: no cover - compiled
    """Fast mode: ``q_b = normalize(q_a * e)``, ``x_b = log(q_b)`` for agent ``i``; 1 if the
    new ``w <= 0``."""
    w1 = qa0[i]
    x1 = qa1[i]
    y1 = qa2[i]
    z1 = qa3[i]
    qw = w1 * ew - x1 * e0 - y1 * e1 - z1 * e2
    qx = w1 * e0 + x1 * ew + y1 * e2 - z1 * e1
    qy = w1 * e1 - x1 * e2 + y1 * ew + z1 * e0
    qz = w1 * e2 + x1 * e1 - y1 * e0 + z1 * ew
    nq = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw /= nq
    qx /= nq
    qy /= nq
    qz /= nq
    qb0[i] = qw
    qb1[i] = qx
    qb2[i] = qy
    qb3[i] = qz
    kx = _log_coefficient(math.sqrt(qx * qx + qy * qy + qz * qz), qw)
    xb0[i] = kx * qx
    xb1[i] = kx * qy
    xb2[i] = kx * qz
    return 1 if qw <= 0.0 else 0


# --------------------------------------------------------------------------- one step
# The body of the parallel loop is written out by hand, without tuples and without numba-level
# inlining of array-taking helpers: numba's alias analysis then finds nothing, marks the arrays
# ``noalias`` and LLVM vectorises the sign-agent loop (check: the assembly has vsqrtpd).
# Longer than ~80 lines on purpose: the same kernel with its three steps (gather, sign loop,
# general agents) as njit helpers called per block kept the trajectory bit for bit but lost
# half of the vectorised code (4 ymm vsqrtpd in the assembly instead of 8) and measured 2-4 %
# slower per agent-step (one thread, n = 2e3 and 2e4, protocols 1 and 2; CPU time, the best
# of 7 interleaved runs of 25 batches each against the original).
@numba.njit(parallel=True, cache=True, error_model="numpy")
def _step_fast(
    xa0: Array, xa1: Array, xa2: Array, qa0: Array, qa1: Array, qa2: Array, qa3: Array,
    xb0: Array, xb1: Array, xb2: Array, qb0: Array, qb1: Array, qb2: Array, qb3: Array,
    indptr: NDArray[np.int32], indices: NDArray[np.int32], data: Array, number: int,
    general: IntArray, is_general: NDArray[np.int8], gain: Array, limit: Array,
    radial: bool, zero_tol: float, ch: Array, sh: Array, h: float,
    U0s: Array, U1s: Array, U2s: Array,
) -> int:  # pragma: no cover - compiled
    """One fast step from buffer ``a`` into buffer ``b``; returns how many agents left the ball.

    Chunk ``t`` of ``U0s.shape[0]`` (one per thread) takes an equal share of the agents, in
    blocks of ``U0s.shape[1]``, with its own scratch rows ``U*s[t]``. Per block:
    (1) gather the neighbour sums; (2) protocol 1: one branch-free loop gives every agent the
    sign law's ``exp_q(h omega)`` from ``ch``/``sh`` and updates its quaternion and rotation
    vector; (3) the ``general`` agents (sorted: the Lipschitz ones, or every agent under
    protocol 2) are updated again by the full formula (their result of (2) is overwritten and
    not counted)."""
    n = xa0.shape[0]
    nchunk = U0s.shape[0]
    block = U0s.shape[1]
    nbad = 0
    for t in numba.prange(nchunk):
        bad = 0
        hi_t = (t + 1) * n // nchunk
        for lo in range(t * n // nchunk, hi_t, block):
            hi = min(hi_t, lo + block)
            for i in range(lo, hi):
                xi0 = xa0[i]
                xi1 = xa1[i]
                xi2 = xa2[i]
                u0 = 0.0
                u1 = 0.0
                u2 = 0.0
                if number == _PROTO_DIRECTION:
                    for p in range(indptr[i], indptr[i + 1]):
                        j = indices[p]
                        w = data[p]
                        u0 += w * (xa0[j] - xi0)
                        u1 += w * (xa1[j] - xi1)
                        u2 += w * (xa2[j] - xi2)
                else:
                    for p in range(indptr[i], indptr[i + 1]):
                        j = indices[p]
                        w = data[p]
                        u0 += w * _sign(xa0[j] - xi0)
                        u1 += w * _sign(xa1[j] - xi1)
                        u2 += w * _sign(xa2[j] - xi2)
                U0s[t, i - lo] = u0
                U1s[t, i - lo] = u1
                U2s[t, i - lo] = u2
            if number == _PROTO_DIRECTION:
                for i in range(lo, hi):
                    u0 = U0s[t, i - lo]
                    u1 = U1s[t, i - lo]
                    u2 = U2s[t, i - lo]
                    x0 = xa0[i]
                    x1 = xa1[i]
                    x2 = xa2[i]
                    nu = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
                    nx = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
                    # sign(0) = 0 (nu <= zero_tol), or the radial selection x / |x|
                    at_zero = nu <= zero_tol
                    use_x = at_zero & radial & (nx > 0.0)
                    zero = at_zero & ~use_x
                    den = nx if use_x else (1.0 if zero else nu)
                    s = 0.0 if zero else sh[i]
                    out = _compose(
                        i, 1.0 if zero else ch[i],
                        s * ((x0 if use_x else u0) / den),
                        s * ((x1 if use_x else u1) / den),
                        s * ((x2 if use_x else u2) / den),
                        qa0, qa1, qa2, qa3, xb0, xb1, xb2, qb0, qb1, qb2, qb3,
                    )
                    bad += 0 if is_general[i] else out
            for g in range(np.searchsorted(general, lo), np.searchsorted(general, hi)):
                i = general[g]
                gi = gain[i]
                v0 = gi * U0s[t, i - lo]
                v1 = gi * U1s[t, i - lo]
                v2 = gi * U2s[t, i - lo]
                if number == _PROTO_DIRECTION:
                    nv = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
                    if nv > limit[i]:
                        sc = limit[i] / nv
                        v0 = v0 * sc
                        v1 = v1 * sc
                        v2 = v2 * sc
                a0 = h * v0
                a1 = h * v1
                a2 = h * v2
                half = 0.5 * math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
                k = 0.5 * _sinc(half)
                bad += _compose(
                    i, math.cos(half), k * a0, k * a1, k * a2,
                    qa0, qa1, qa2, qa3, xb0, xb1, xb2, qb0, qb1, qb2, qb3,
                )
        nbad += bad
    return nbad


@numba.njit(cache=True, error_model="numpy")
def _fast_sign_exp(
    u0: float, u1: float, u2: float, x0: float, x1: float, x2: float, radial: bool,
    zero_tol: float, ch: float, sh: float,
) -> tuple[float, float, float, float]:  # pragma: no cover - compiled
    """Fast mode, sign agent: ``exp_q(h omega)`` (the formulas of :func:`_step_fast` (2))."""
    nu = math.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
    nx = math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    at_zero = nu <= zero_tol
    use_x = at_zero & radial & (nx > 0.0)
    zero = at_zero & ~use_x
    den = nx if use_x else (1.0 if zero else nu)
    s = 0.0 if zero else sh
    return (
        1.0 if zero else ch,
        s * ((x0 if use_x else u0) / den),
        s * ((x1 if use_x else u1) / den),
        s * ((x2 if use_x else u2) / den),
    )


@numba.njit(cache=True, error_model="numpy")
def _fast_general_exp(
    u0: float, u1: float, u2: float, number: int, gi: float, lim: float, h: float,
) -> tuple[float, float, float, float]:  # pragma: no cover - compiled
    """Fast mode, Lipschitz agent or protocol 2: ``exp_q(h omega)`` (:func:`_step_fast` (3))."""
    v0 = gi * u0
    v1 = gi * u1
    v2 = gi * u2
    if number == _PROTO_DIRECTION:
        nv = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        if nv > lim:
            sc = lim / nv
            v0 = v0 * sc
            v1 = v1 * sc
            v2 = v2 * sc
    a0 = h * v0
    a1 = h * v1
    a2 = h * v2
    half = 0.5 * math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    k = 0.5 * _sinc(half)
    return math.cos(half), k * a0, k * a1, k * a2


@numba.njit(cache=True, error_model="numpy")
def _compose_scalar(
    w1: float, x1: float, y1: float, z1: float, ew: float, e0: float, e1: float, e2: float,
) -> tuple[float, float, float, float, float]:  # pragma: no cover - compiled
    """:func:`_compose` on scalars: ``(q_b, kx)`` with ``x_b = kx * (qx, qy, qz)``."""
    qw = w1 * ew - x1 * e0 - y1 * e1 - z1 * e2
    qx = w1 * e0 + x1 * ew + y1 * e2 - z1 * e1
    qy = w1 * e1 - x1 * e2 + y1 * ew + z1 * e0
    qz = w1 * e2 + x1 * e1 - y1 * e0 + z1 * ew
    nq = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw /= nq
    qx /= nq
    qy /= nq
    qz /= nq
    return qw, qx, qy, qz, _log_coefficient(math.sqrt(qx * qx + qy * qy + qz * qz), qw)


@numba.njit(cache=True, error_model="numpy")
def _step_small(
    xa0: Array, xa1: Array, xa2: Array, qa0: Array, qa1: Array, qa2: Array, qa3: Array,
    xb0: Array, xb1: Array, xb2: Array, qb0: Array, qb1: Array, qb2: Array, qb3: Array,
    indptr: NDArray[np.int32], indices: NDArray[np.int32], data: Array, number: int,
    is_general: NDArray[np.int8], gain: Array, limit: Array, radial: bool, zero_tol: float,
    ch: Array, sh: Array, h: float,
) -> int:  # pragma: no cover - compiled
    """:func:`_step_fast` for small fleets: one plain loop, no thread pool (whose start costs
    about a microsecond per step), the same arithmetic (a test checks bit equality). No
    array is passed to a helper, so no reference counting happens per agent."""
    bad = 0
    for i in range(xa0.shape[0]):
        xi0 = xa0[i]
        xi1 = xa1[i]
        xi2 = xa2[i]
        u0 = 0.0
        u1 = 0.0
        u2 = 0.0
        if number == _PROTO_DIRECTION:
            for p in range(indptr[i], indptr[i + 1]):
                j = indices[p]
                w = data[p]
                u0 += w * (xa0[j] - xi0)
                u1 += w * (xa1[j] - xi1)
                u2 += w * (xa2[j] - xi2)
        else:
            for p in range(indptr[i], indptr[i + 1]):
                j = indices[p]
                w = data[p]
                u0 += w * _sign(xa0[j] - xi0)
                u1 += w * _sign(xa1[j] - xi1)
                u2 += w * _sign(xa2[j] - xi2)
        if is_general[i]:
            ew, e0, e1, e2 = _fast_general_exp(u0, u1, u2, number, gain[i], limit[i], h)
        else:
            ew, e0, e1, e2 = _fast_sign_exp(
                u0, u1, u2, xi0, xi1, xi2, radial, zero_tol, ch[i], sh[i]
            )
        qw, qx, qy, qz, kx = _compose_scalar(qa0[i], qa1[i], qa2[i], qa3[i], ew, e0, e1, e2)
        qb0[i] = qw
        qb1[i] = qx
        qb2[i] = qy
        qb3[i] = qz
        xb0[i] = kx * qx
        xb1[i] = kx * qy
        xb2[i] = kx * qz
        bad += 1 if qw <= 0.0 else 0
    return bad


@numba.njit(parallel=True, cache=True, error_model="numpy")
def _step_exact(
    xa0: Array, xa1: Array, xa2: Array, qa0: Array, qa1: Array, qa2: Array, qa3: Array,
    xb0: Array, xb1: Array, xb2: Array, qb0: Array, qb1: Array, qb2: Array, qb3: Array,
    indptr: NDArray[np.int32], indices: NDArray[np.int32], data: Array, number: int,
    code: NDArray[np.int8], gain: Array, limit: Array, radial: bool, zero_tol: float,
    h: float, nchunk: int,
) -> int:  # pragma: no cover - compiled
    """One step, bit for bit as ``NumpyEngine``; returns how many agents left the ball."""
    n = xa0.shape[0]
    nbad = 0
    for t in numba.prange(nchunk):
        bad = 0
        for i in range(t * n // nchunk, (t + 1) * n // nchunk):
            u0, u1, u2 = _neighbour_sum(i, xa0, xa1, xa2, indptr, indices, data, number)
            r0, r1, r2 = _law(
                i, u0, u1, u2, xa0[i], xa1[i], xa2[i], number, code, gain, limit, radial,
                zero_tol,
            )
            qw, qx, qy, qz, y0, y1, y2 = _plant_exact(qa0[i], qa1[i], qa2[i], qa3[i], r0, r1, r2, h)
            qb0[i] = qw
            qb1[i] = qx
            qb2[i] = qy
            qb3[i] = qz
            xb0[i] = y0
            xb1[i] = y1
            xb2[i] = y2
            bad += 1 if qw <= 0.0 else 0
        nbad += bad
    return nbad


@numba.njit(cache=True, error_model="numpy")
def _first_exit(Q: Array, b: int) -> int:  # pragma: no cover - compiled
    """First agent whose quaternion in buffer ``b`` has ``w <= 0``."""
    for i in range(Q.shape[2]):
        if Q[b, 0, i] <= 0.0:
            return i
    return -1


@numba.njit(cache=True, error_model="numpy")
def _advance_fast(
    nsteps: int, cur: int, Q: Array, X: Array,
    indptr: NDArray[np.int32], indices: NDArray[np.int32], data: Array, number: int,
    general: IntArray, is_general: NDArray[np.int8], gain: Array, limit: Array,
    radial: bool, zero_tol: float, ch: Array, sh: Array, h: float,
    U0s: Array, U1s: Array, U2s: Array, small: bool,
) -> tuple[int, int, int]:  # pragma: no cover - compiled
    """``nsteps`` fast steps from buffer ``cur`` (``small``: the plain-loop kernel); returns
    ``(step, agent, cur)`` with ``step = -1`` when no agent left the ball, else the state stays
    in the returned ``cur`` as it was before step ``step``, and ``agent`` is the first agent
    whose new ``w`` was ``<= 0``."""
    for k in range(nsteps):
        b = 1 - cur
        if small:
            nbad = _step_small(
                X[cur, 0], X[cur, 1], X[cur, 2], Q[cur, 0], Q[cur, 1], Q[cur, 2], Q[cur, 3],
                X[b, 0], X[b, 1], X[b, 2], Q[b, 0], Q[b, 1], Q[b, 2], Q[b, 3],
                indptr, indices, data, number, is_general, gain, limit, radial, zero_tol,
                ch, sh, h,
            )
        else:
            nbad = _step_fast(
                X[cur, 0], X[cur, 1], X[cur, 2], Q[cur, 0], Q[cur, 1], Q[cur, 2], Q[cur, 3],
                X[b, 0], X[b, 1], X[b, 2], Q[b, 0], Q[b, 1], Q[b, 2], Q[b, 3],
                indptr, indices, data, number, general, is_general, gain, limit, radial,
                zero_tol, ch, sh, h, U0s, U1s, U2s,
            )
        if nbad > 0:
            return k, _first_exit(Q, b), cur
        cur = b
    return -1, -1, cur


@numba.njit(cache=True, error_model="numpy")
def _advance_exact(
    nsteps: int, cur: int, Q: Array, X: Array,
    indptr: NDArray[np.int32], indices: NDArray[np.int32], data: Array, number: int,
    code: NDArray[np.int8], gain: Array, limit: Array, radial: bool, zero_tol: float,
    h: float, nchunk: int,
) -> tuple[int, int, int]:  # pragma: no cover - compiled
    """:func:`_advance_fast` with the bit-exact step."""
    for k in range(nsteps):
        b = 1 - cur
        nbad = _step_exact(
            X[cur, 0], X[cur, 1], X[cur, 2], Q[cur, 0], Q[cur, 1], Q[cur, 2], Q[cur, 3],
            X[b, 0], X[b, 1], X[b, 2], Q[b, 0], Q[b, 1], Q[b, 2], Q[b, 3],
            indptr, indices, data, number, code, gain, limit, radial, zero_tol, h, nchunk,
        )
        if nbad > 0:
            return k, _first_exit(Q, b), cur
        cur = b
    return -1, -1, cur


@numba.njit(cache=True, error_model="numpy")
def _rates(
    cur: int, X: Array, indptr: NDArray[np.int32], indices: NDArray[np.int32], data: Array,
    number: int, code: NDArray[np.int8], gain: Array, limit: Array, radial: bool,
    zero_tol: float, out: Array,
) -> None:  # pragma: no cover - compiled
    """``omega`` (rad/s, ``(n, 3)``) of the states in buffer ``cur``."""
    xa0 = X[cur, 0]
    xa1 = X[cur, 1]
    xa2 = X[cur, 2]
    for i in range(X.shape[2]):
        u0, u1, u2 = _neighbour_sum(i, xa0, xa1, xa2, indptr, indices, data, number)
        r0, r1, r2 = _law(
            i, u0, u1, u2, xa0[i], xa1[i], xa2[i], number, code, gain, limit, radial, zero_tol
        )
        out[i, 0] = r0
        out[i, 1] = r1
        out[i, 2] = r2


# --------------------------------------------------------------------------- the engine
class NumbaEngine:
    """Fused-kernel engine with the interface of :class:`fta_hil.sim.engine.NumpyEngine` (``so3``).

    ``x`` (``(n, 3)``, rad), ``q`` (``(n, 4)``, w, x, y, z) and ``omega`` (``(n, 3)``, rad/s, the
    law at the current ``x``) are assembled on access (copies); the state itself lives in the
    struct-of-arrays buffers ``Q`` and ``X`` (see the module docstring).

    ``exact``: bit for bit the numpy engine (slower) instead of the fast kernels.
    ``parallel``: ``None`` uses all of numba's threads from :data:`PARALLEL_MIN_AGENTS` agents on.
    ``kernel`` (fast mode): ``"small"`` plain loop, ``"blocked"`` vectorised blocks on the thread
    pool, ``"auto"`` the first below :data:`SMALL_MAX_AGENTS` agents on one thread. All give
    the same bits.
    Only plain protocols (paper's law, ideal actuator) are supported.
    """

    integrator = "so3"

    def __init__(
        self,
        graph: Graph,
        protocol: Protocol,
        q0: Array,
        *,
        exact: bool = False,
        parallel: bool | None = None,
        kernel: str = "auto",
    ) -> None:
        protocol.validate_for(graph)
        if not protocol.is_plain:
            raise ConfigError(
                "engine", "numba", "numpy for discretisations other than plain and for a "
                "saturating or quantising actuator",
            )
        code, gain, limit = protocol.arrays()
        if protocol.number not in (fw.PROTO_DIRECTION, fw.PROTO_COMPONENT) or (
                protocol.number == fw.PROTO_DIRECTION and not np.all(np.isin(code, _KERNEL_LAWS))):
            raise ConfigError("engine", "numba", "numpy for protocols and laws the kernels do not "
                              "implement")
        q = np.asarray(q0, dtype=np.float64)
        n = graph.n
        if q.shape != (n, 4):
            raise ConfigError("q0", f"array of shape {q.shape}", f"shape ({n}, 4)")
        x = so3.quat_log(q, field="x", libm=True)  # validates: finite, non-zero, angle < pi
        self.graph = graph
        self.protocol = protocol
        self.n = n
        self.exact = bool(exact)
        self.parallel = n >= PARALLEL_MIN_AGENTS if parallel is None else bool(parallel)
        if kernel not in ("auto", "small", "blocked"):
            raise ConfigError("kernel", kernel, "auto | small | blocked")
        if kernel == "small" and self.parallel:
            raise ConfigError("kernel", kernel, "blocked (or auto) with parallel=True")
        if kernel == "auto":
            kernel = "small" if n < SMALL_MAX_AGENTS and not self.parallel else "blocked"
        #: fast-mode kernel: "small" (plain loop) or "blocked" (vectorised, thread pool)
        self.kernel = kernel
        self.block = BLOCK
        self.h = 0.0
        self.Q = np.empty((2, 4, n))
        self.X = np.empty((2, 3, n))
        self.Q[0] = q.T
        self.X[0] = x.T
        self.cur = 0
        A = graph.csr
        self._indptr = np.ascontiguousarray(A.indptr, dtype=np.int32)
        self._indices = np.ascontiguousarray(A.indices, dtype=np.int32)
        self._data = np.ascontiguousarray(A.data, dtype=np.float64)
        self._number = int(protocol.number)
        self._code = np.ascontiguousarray(code, dtype=np.int8)
        self._gain = np.ascontiguousarray(gain, dtype=np.float64)
        self._limit = np.ascontiguousarray(limit, dtype=np.float64)
        self._radial = protocol.sign_zero == "radial"
        self._zero_tol = float(protocol.zero_tol)
        if self._number == fw.PROTO_COMPONENT:
            self._general: IntArray = np.arange(n, dtype=np.int64)
        else:
            self._general = np.flatnonzero(self._code != fw.LAW_SIGN).astype(np.int64)
        self._is_general = np.zeros(n, dtype=np.int8)
        self._is_general[self._general] = 1
        self._h = math.nan
        self._ch = np.ones(n)
        self._sh = np.zeros(n)
        self._scratch: tuple[Array, Array, Array] = (np.empty((0, 0)),) * 3

    # ------------------------------------------------------------------ views of the state
    @property
    def x(self) -> Array:
        """Current rotation vectors ``(n, 3)`` (rad), a copy."""
        return np.ascontiguousarray(self.X[self.cur].T)

    @property
    def q(self) -> Array:
        """Current quaternions ``(n, 4)`` (w, x, y, z), a copy."""
        return np.ascontiguousarray(self.Q[self.cur].T)

    @property
    def omega(self) -> Array:
        """Rates ``(n, 3)`` (rad/s) of the law at the current states (as ``compute_rates``)."""
        out = np.empty((self.n, 3))
        _rates(
            self.cur, self.X, self._indptr, self._indices, self._data, self._number,
            self._code, self._gain, self._limit, self._radial, self._zero_tol, out,
        )
        return out

    @property
    def state_bytes(self) -> int:
        """Bytes of the double-buffered state (``Q`` and ``X``: 112 per agent)."""
        return int(self.Q.nbytes + self.X.nbytes)

    @property
    def total_bytes(self) -> int:
        """State plus graph (CSR), per-agent law arrays and scratch."""
        extra = (
            self._indptr, self._indices, self._data, self._code, self._gain, self._limit,
            self._general, self._is_general, self._ch, self._sh, *self._scratch,
        )
        return self.state_bytes + sum(int(a.nbytes) for a in extra)

    # ------------------------------------------------------------------ stepping
    def start(self, h: float) -> None:
        """Prepare for period ``h`` (s); the rates need nothing (plain protocols only)."""
        self._half_angles(float(h))
        self.h = float(h)

    def _half_angles(self, h: float) -> None:
        if h != self._h:
            half = 0.5 * h * self._gain
            self._ch = np.cos(half)
            self._sh = np.sin(half)
            self._h = h

    def advance(self, h: float, nsteps: int) -> tuple[int, int] | None:
        """Advance ``nsteps`` steps of ``h`` s; return ``(step, agent)`` of the first agent whose
        quaternion ``w`` would become ``<= 0`` (it left the pi-ball; the state is left at the
        start of that step), else ``None``."""
        h = float(h)
        if not (math.isfinite(h) and h > 0):
            raise ConfigError("h", h, "a finite step > 0 s")
        if nsteps <= 0:
            return None
        self._half_angles(h)
        saved = numba.get_num_threads()
        threads = saved if self.parallel else 1
        if not self.exact and self._scratch[0].shape != (threads, self.block):
            self._scratch = (
                np.empty((threads, self.block)),
                np.empty((threads, self.block)),
                np.empty((threads, self.block)),
            )
        numba.set_num_threads(threads)
        try:
            if self.exact:
                k, agent, cur = _advance_exact(
                    int(nsteps), self.cur, self.Q, self.X, self._indptr, self._indices,
                    self._data, self._number, self._code, self._gain, self._limit,
                    self._radial, self._zero_tol, h, threads,
                )
            else:
                k, agent, cur = _advance_fast(
                    int(nsteps), self.cur, self.Q, self.X, self._indptr, self._indices,
                    self._data, self._number, self._general, self._is_general, self._gain,
                    self._limit, self._radial, self._zero_tol, self._ch, self._sh, h,
                    *self._scratch, self.kernel == "small",
                )
        finally:
            numba.set_num_threads(saved)
        self.cur = int(cur)
        if k >= 0:
            return int(k), int(agent)
        return None

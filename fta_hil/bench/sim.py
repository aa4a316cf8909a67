"""``fta-hil bench sim``: the vectorised simulator measured side by side, in one run.

Three comparisons, each timed as the best of a few repeats (the machine may be shared), every
engine already compiled:

1. **Python loop.** The numba engine (:class:`fta_hil.sim.kernels.NumbaEngine`, default fast mode)
   against a straightforward per-agent loop in pure Python (``math`` and lists) that runs the
   same law and the same exact SO(3) step (:class:`PythonLoopFleet`), on a ring of 1000 agents
   under protocol 1 with one linear agent and sign agents elsewhere. Time per step. Both start
   from the same state and the run asserts that they end in the same state (to 1e-12 against the
   fast engine, bit for bit against ``exact=True``), so the ratio compares equal work.

2. **scipy's solve_ivp (RK45) at equal final error.** The simulator advances the sampled-data
   loop: the law evaluated every ``h`` and held (zero-order hold), the plant stepped exactly on
   SO(3). As an approximation of the continuous-time closed loop ``dx/dt = L_x omega(x)`` that
   is first order in ``h``. RK45 integrates that continuous loop directly with an efficient
   vectorised right-hand side (``L_x omega = omega + x x omega / 2 + b(|x|) x x (x x omega)``).
   Both are measured against a high-accuracy reference of the continuous loop, and RK45's
   tolerance (``rtol = atol``, quarter-decade grid) is tuned until its final error (max over
   agents of ``|x_i(T) - x_ref,i(T)|``, rad) matches ours; the RK45 time at exactly our error is
   interpolated (log-log) between the two bracketing tolerances. Two problems:

   * *smooth*: protocol 1, all agents linear (k = 1/s), ring of 100, T = 5 s, ours at
     h = 1 ms; reference DOP853 at rtol = atol = 1e-12. A smooth problem is RK45's home
     ground: a fifth-order method needs a handful of steps where a first-order one needs
     thousands, so here the comparison is close to even (it is reported as measured).
   * *sign* (the paper's protocol): one linear agent, sign elsewhere, ring of 20, T = 2 s (past
     the finite convergence time, ~1 s). The right-hand side is discontinuous; the reference is
     the simulator itself at h = 10 us (its difference to h = 20 us is printed: the reference's
     own error). RK45's error control has to resolve every switch of the sign, so its step
     shrinks with the tolerance and its cost grows ~10x per decade of accuracy.

   The headline ``ivp_ratio`` is the sign problem (what the simulator is for); the smooth one is
   ``ivp_ratio_smooth``.

3. **Throughput and the memory floor.** Agent-steps per second of the numba engine on a ring of
   1e5 agents (all threads numba has), next to the rate at which numpy copies the same state
   arrays (each step reads and writes the 112 bytes per agent of the double-buffered struct of
   arrays; ``np.copyto`` of buffer 0 onto buffer 1 moves the same bytes: the memory floor), and
   their ratio. Then a ring of 1e6 agents: the bytes of the engine's state and a few steps run.

4. **The numpy engine on a small fleet.** Time per step of :func:`fta_hil.sim.engine.simulate`
   with the numpy engine (records every step, as a run of a few thousand steps makes them) on
   Example 2's line of three agents (one linear, two sign) at h = 1 ms, for each
   discretisation and with an int16-quantising actuator: what the tests, the theory checks and
   ``bench discrete`` pay, where numpy's per-call overhead, not arithmetic, is the cost.

``quick=True`` runs tiny sizes (the figures are then meaningless but finite).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray
from scipy.integrate import solve_ivp

from fta_hil.bench.discrete import example2_states
from fta_hil.core import so3
from fta_hil.core.graphs import Graph
from fta_hil.core.protocols import Actuator, Discretisation, Protocol
from fta_hil.sim.engine import SimConfig, simulate
from fta_hil.sim.kernels import NumbaEngine

__all__ = ["PythonLoopFleet", "closed_loop_rhs", "run_bench_sim"]

Array = NDArray[np.float64]
Out = Callable[[str], object]


# --------------------------------------------------------------------------- pure Python loop
class PythonLoopFleet:
    """The fleet as plain Python: lists of floats, one ``for`` over the agents per step.

    Same law as :func:`fta_hil.core.protocols.compute_rates` for protocol 1 with ``sign`` and
    ``linear`` / ``saturated`` agents (``sign(0) = 0``), same zero-order hold and exact SO(3)
    step as the simulator, operation by operation (so it matches the engines bit for bit in
    ``exact`` mode). A straightforward loop, not a tuned one."""

    def __init__(self, graph: Graph, protocol: Protocol, q0: Array) -> None:
        if protocol.number != 1 or protocol.sign_zero != "zero" or protocol.zero_tol != 0.0:
            raise ValueError("the Python loop implements protocol 1 with sign(0) = 0 only")
        A = graph.adjacency
        self.nbrs = [
            list(zip(A.indices[A.indptr[i] : A.indptr[i + 1]].tolist(),
                     A.data[A.indptr[i] : A.indptr[i + 1]].tolist(), strict=True))
            for i in range(graph.n)
        ]
        code, gain, limit = protocol.arrays()
        self.law = list(zip(code.tolist(), gain.tolist(), limit.tolist(), strict=True))
        self.q = [list(map(float, row)) for row in q0]
        x = so3.quat_log(q0, field="x", libm=True)
        self.xs = [list(map(float, row)) for row in x]

    @property
    def x(self) -> Array:
        return np.array(self.xs)

    def step(self, h: float) -> bool:
        """One step of ``h`` s; ``False`` (state unchanged) when an agent left the pi-ball."""
        xs, qs = self.xs, self.q
        new_q = []
        new_x = []
        sqrt, cos, sin, atan2 = math.sqrt, math.cos, math.sin, math.atan2
        for i, (kind, g, lim) in enumerate(self.law):
            xi = xs[i]
            u0 = u1 = u2 = 0.0
            for j, w in self.nbrs[i]:
                xj = xs[j]
                u0 += w * (xj[0] - xi[0])
                u1 += w * (xj[1] - xi[1])
                u2 += w * (xj[2] - xi[2])
            if kind == 0:  # sign: g u / |u|, 0 at u = 0
                nu = sqrt(u0 * u0 + u1 * u1 + u2 * u2)
                s = g / nu if nu > 0.0 else 0.0
                r0, r1, r2 = s * u0, s * u1, s * u2
            else:  # linear, saturated at lim
                r0, r1, r2 = g * u0, g * u1, g * u2
                nv = sqrt(r0 * r0 + r1 * r1 + r2 * r2)
                if nv > lim:
                    sc = lim / nv
                    r0, r1, r2 = r0 * sc, r1 * sc, r2 * sc
            # q <- normalize(q * exp_q(h omega))
            a0, a1, a2 = h * r0, h * r1, h * r2
            half = 0.5 * sqrt(a0 * a0 + a1 * a1 + a2 * a2)
            if half < 1e-2:
                t2 = half * half
                sinc = 1.0 - t2 / 6.0 + t2 * t2 / 120.0 - t2 * t2 * t2 / 5040.0
            else:
                sinc = sin(half) / half
            k = 0.5 * sinc
            ew, e0, e1, e2 = cos(half), k * a0, k * a1, k * a2
            w1, x1, y1, z1 = qs[i]
            qw = w1 * ew - x1 * e0 - y1 * e1 - z1 * e2
            qx = w1 * e0 + x1 * ew + y1 * e2 - z1 * e1
            qy = w1 * e1 - x1 * e2 + y1 * ew + z1 * e0
            qz = w1 * e2 + x1 * e1 - y1 * e0 + z1 * ew
            nq = sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            qw, qx, qy, qz = qw / nq, qx / nq, qy / nq, qz / nq
            if qw <= 0.0:
                return False
            new_q.append([qw, qx, qy, qz])
            # x = log(q), renormalised as so3.quat_log does
            n2 = sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            aw, ax, ay, az = qw / n2, qx / n2, qy / n2, qz / n2
            sv = sqrt(ax * ax + ay * ay + az * az)
            kx = 2.0 * atan2(sv, aw) / sv if sv > 0.0 else 2.0 / aw
            new_x.append([kx * ax, kx * ay, kx * az])
        self.q = new_q
        self.xs = new_x
        return True


# --------------------------------------------------------------------------- continuous loop
def closed_loop_rhs(graph: Graph, protocol: Protocol) -> Callable[[float, Array], Array]:
    """``f(t, y)`` of the continuous-time closed loop ``dx/dt = L_x omega(x)`` (protocol 1, sign
    and linear agents, ``y`` = ``x`` flattened), vectorised with numpy, for ``solve_ivp``."""
    code, gain, _ = protocol.arrays()
    sign = code == 0
    L = graph.laplacian.tocsr()
    n = graph.n

    def f(_t: float, y: Array) -> Array:
        x = y.reshape(n, 3)
        u = -(L @ x)
        u0, u1, u2 = u[:, 0], u[:, 1], u[:, 2]
        nu = np.sqrt(u0 * u0 + u1 * u1 + u2 * u2)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(sign, np.where(nu > 0.0, gain / nu, 0.0), gain)
        w0, w1, w2 = s * u0, s * u1, s * u2
        x0, x1, x2 = x[:, 0], x[:, 1], x[:, 2]
        th2 = x0 * x0 + x1 * x1 + x2 * x2
        th = np.sqrt(th2)
        with np.errstate(invalid="ignore", divide="ignore"):
            hf = 0.5 * th
            closed = (1.0 - hf * np.cos(hf) / np.sin(hf)) / th2
        b = np.where(th < 1e-2, 1.0 / 12.0 + th2 / 720.0 + th2 * th2 / 30240.0, closed)
        c0 = x1 * w2 - x2 * w1  # x cross omega
        c1 = x2 * w0 - x0 * w2
        c2 = x0 * w1 - x1 * w0
        d0 = x1 * c2 - x2 * c1  # x cross (x cross omega)
        d1 = x2 * c0 - x0 * c2
        d2 = x0 * c1 - x1 * c0
        out = np.empty((n, 3))
        out[:, 0] = w0 + 0.5 * c0 + b * d0
        out[:, 1] = w1 + 0.5 * c1 + b * d1
        out[:, 2] = w2 + 0.5 * c2 + b * d2
        return out.reshape(-1)

    return f


# --------------------------------------------------------------------------- helpers
def _best(fn: Callable[[], object], repeats: int) -> float:
    """Smallest wall time (s) of ``repeats`` calls."""
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _engine(
    graph: Graph, protocol: Protocol, x0: Array, *, exact: bool = False,
    parallel: bool | None = None,
) -> NumbaEngine:
    return NumbaEngine(graph, protocol, so3.quat_exp(x0, libm=True), exact=exact, parallel=parallel)


def _max_err(a: Array, b: Array) -> float:
    return float(np.max(np.abs(a - b)))


# --------------------------------------------------------------------------- 1. Python loop
def _bench_python(quick: bool, out: Out) -> dict[str, float]:
    n = 100 if quick else 1000
    h = 1e-4  # small enough that no sign agent chatters during the compared steps
    py_steps = 2 if quick else 20
    eng_steps = 200 if quick else 5000
    rng = np.random.default_rng(1)
    g = Graph.ring(n)
    pr = Protocol.protocol1(n, lipschitz_agents=[0])
    x0 = rng.uniform(-1.0, 1.0, (n, 3))
    q0 = so3.quat_exp(x0, libm=True)

    fleet = PythonLoopFleet(g, pr, q0)
    t0 = time.perf_counter()
    for _ in range(py_steps):
        assert fleet.step(h)
    t_py = (time.perf_counter() - t0) / py_steps

    fast = _engine(g, pr, x0)  # the default: all threads from PARALLEL_MIN_AGENTS on
    single = _engine(g, pr, x0, parallel=False)
    exact = _engine(g, pr, x0, exact=True)
    for e in (fast, single, exact):
        assert e.advance(h, py_steps) is None
    d_fast = max(_max_err(fast.x, fleet.x), _max_err(single.x, fleet.x))
    d_exact = _max_err(exact.x, fleet.x)
    assert d_fast <= 1e-12, f"Python loop and numba engine disagree by {d_fast:.3g} rad"
    assert d_exact == 0.0, f"Python loop and exact numba engine differ by {d_exact:.3g} rad"

    reps = 3 if quick else 5
    t_fast = _best(lambda: fast.advance(h, eng_steps), reps) / eng_steps
    t_single = _best(lambda: single.advance(h, eng_steps), reps) / eng_steps
    t_exact = _best(lambda: exact.advance(h, eng_steps // 5), reps) / (eng_steps // 5)
    threads = numba.get_num_threads() if fast.parallel else 1
    out(f"1. per-agent Python loop vs numba engine: ring n={n}, protocol 1 "
        f"(1 linear, {n - 1} sign), h={h:g} s")
    out(f"   Python loop           {t_py * 1e3:9.4f} ms/step  ({py_steps} steps)")
    out(f"   numba, {threads} thread(s)    {t_fast * 1e3:9.4f} ms/step  ({eng_steps} steps)  "
        f"ratio {t_py / t_fast:6.0f}x   same states: max |dx| = {d_fast:.1e} rad")
    out(f"   numba, 1 thread       {t_single * 1e3:9.4f} ms/step  ({eng_steps} steps)  "
        f"ratio {t_py / t_single:6.0f}x")
    out(f"   numba exact=True      {t_exact * 1e3:9.4f} ms/step  ({eng_steps // 5} steps)  "
        f"ratio {t_py / t_exact:6.0f}x   same states: bit for bit")
    return {
        "python_loop_s_per_step": t_py,
        "numba_s_per_step": t_fast,
        "numba_1thread_s_per_step": t_single,
        "numba_exact_s_per_step": t_exact,
        "python_loop_ratio": t_py / t_fast,
        "python_loop_ratio_1thread": t_py / t_single,
        "python_loop_ratio_exact": t_py / t_exact,
        "python_loop_max_diff": d_fast,
    }


# --------------------------------------------------------------------------- 2. solve_ivp
@dataclass
class _IvpResult:
    err_ours: float
    t_ours: float
    steps: int
    t_ivp: float  # interpolated at err_ours
    rtol_lo: float  # loosest tolerance that reached err_ours
    err_lo: float
    t_lo: float
    bracketed: bool
    nfev: int


def _rk45_at_equal_error(
    f: Callable[[float, Array], Array], y0: Array, T: float, x_ref: Array, target: float,
    budget: float, reps: int,
) -> tuple[float, float, float, float, bool, int]:
    """Walk RK45's tolerance down a quarter-decade grid until its final error is <= ``target``;
    return (time interpolated at ``target``, that tolerance, its error, its time, bracketed,
    its number of right-hand-side evaluations)."""
    prev: tuple[float, float] | None = None  # (err, time) of the last run that missed
    nfev = [0]
    for k in range(4, 4 * 13 + 1):
        rtol = 10.0 ** (-k / 4)

        def solve(rtol: float = rtol) -> Array:
            sol = solve_ivp(f, (0.0, T), y0, method="RK45", rtol=rtol, atol=rtol)
            nfev[0] = int(sol.nfev)
            return np.asarray(sol.y[:, -1])

        t0 = time.perf_counter()
        y = solve()
        t = time.perf_counter() - t0
        err = _max_err(y.reshape(x_ref.shape), x_ref)
        if err <= target:
            if t < 1.0:
                t = min(t, _best(solve, reps))
            if prev is None or prev[0] <= err:
                return t, rtol, err, t, False, nfev[0]
            e1, t1 = prev
            # log-log interpolation of the time at exactly the target error
            a = (math.log(target) - math.log(e1)) / (math.log(err) - math.log(e1))
            ti = math.exp(math.log(t1) + a * (math.log(t) - math.log(t1)))
            return ti, rtol, err, t, True, nfev[0]
        if t > budget:
            break
        prev = (err, t if t >= 1.0 else min(t, _best(solve, reps)))
    raise RuntimeError("RK45 did not reach the simulator's error within the time budget")


def _bench_ivp_case(
    g: Graph, pr: Protocol, x0: Array, T: float, h: float, x_ref: Array, budget: float,
    reps: int,
) -> _IvpResult:
    steps = round(T / h)
    eng = _engine(g, pr, x0)
    eng.advance(h, steps)
    err_ours = _max_err(eng.x, x_ref)

    def run() -> None:
        e = _engine(g, pr, x0)
        e.advance(h, steps)

    t_ours = _best(run, reps)
    f = closed_loop_rhs(g, pr)
    t_ivp, rtol, err_lo, t_lo, br, nfev = _rk45_at_equal_error(
        f, x0.reshape(-1), T, x_ref, err_ours, budget, reps
    )
    return _IvpResult(err_ours, t_ours, steps, t_ivp, rtol, err_lo, t_lo, br, nfev)


def _bench_ivp(quick: bool, out: Out) -> dict[str, float]:
    reps = 2 if quick else 3
    budget = 2.0 if quick else 60.0
    rng = np.random.default_rng(2)
    res: dict[str, float] = {}
    out("2. vs scipy solve_ivp RK45 at equal final error (continuous closed loop; "
        "error = max_i |x_i(T) - x_ref,i(T)|)")

    # smooth: all linear
    n, T, h = (10, 1.0, 1e-3) if quick else (100, 5.0, 1e-3)
    g = Graph.ring(n)
    pr = Protocol.protocol1(n, lipschitz_agents=list(range(n)))
    x0 = rng.uniform(-0.5, 0.5, (n, 3))
    f = closed_loop_rhs(g, pr)
    sol = solve_ivp(f, (0.0, T), x0.reshape(-1), method="DOP853", rtol=1e-12, atol=1e-12)
    x_ref = np.asarray(sol.y[:, -1]).reshape(n, 3)
    r = _bench_ivp_case(g, pr, x0, T, h, x_ref, budget, reps)
    _print_ivp(out, f"smooth: ring n={n}, all linear, T={T:g} s, ours h={h:g} s; "
               "reference DOP853 rtol=atol=1e-12", r)
    res.update(ivp_smooth_err=r.err_ours, ivp_smooth_ours_s=r.t_ours, ivp_smooth_rk45_s=r.t_ivp,
               ivp_ratio_smooth=r.t_ivp / r.t_ours)

    # sign: the paper's protocol 1, finite-time convergence within T
    n, T, h, h_ref = (6, 0.5, 1e-3, 1e-4) if quick else (20, 2.0, 1e-3, 1e-5)
    g = Graph.ring(n)
    pr = Protocol.protocol1(n, lipschitz_agents=[0])
    x0 = rng.uniform(-0.5, 0.5, (n, 3))
    ref = _engine(g, pr, x0, exact=True)
    ref.advance(h_ref, round(T / h_ref))
    ref2 = _engine(g, pr, x0, exact=True)
    ref2.advance(2 * h_ref, round(T / (2 * h_ref)))
    ref_self = _max_err(ref.x, ref2.x)
    r = _bench_ivp_case(g, pr, x0, T, h, ref.x, budget, reps)
    _print_ivp(out, f"sign: ring n={n}, 1 linear + {n - 1} sign, T={T:g} s, ours h={h:g} s; "
               f"reference: simulator at h={h_ref:g} s (vs 2h: {ref_self:.1e} rad)", r)
    res.update(ivp_sign_err=r.err_ours, ivp_sign_ours_s=r.t_ours, ivp_sign_rk45_s=r.t_ivp,
               ivp_sign_ref_self_err=ref_self, ivp_ratio=r.t_ivp / r.t_ours)
    return res


def _print_ivp(out: Out, title: str, r: _IvpResult) -> None:
    out(f"   {title}")
    how = "interpolated" if r.bracketed else "at the first tolerance"
    out(f"     simulator  error {r.err_ours:.2e} rad  {r.t_ours * 1e3:9.2f} ms  ({r.steps} steps)")
    out(f"     RK45       error {r.err_ours:.2e} rad  {r.t_ivp * 1e3:9.2f} ms  ({how}; rtol "
        f"{r.rtol_lo:.1e}: {r.err_lo:.2e} rad in {r.t_lo * 1e3:.2f} ms, {r.nfev} f-evals)  "
        f"ratio {r.t_ivp / r.t_ours:.2f}x")


# --------------------------------------------------------------------------- 3. throughput
def _bench_throughput(quick: bool, out: Out) -> dict[str, float]:
    n = 20_000 if quick else 100_000
    n_big = 50_000 if quick else 1_000_000
    steps = 20 if quick else 100
    reps = 3 if quick else 5
    h = 1e-3
    rng = np.random.default_rng(3)
    g = Graph.ring(n)
    pr = Protocol.protocol1(n, lipschitz_agents=[0])
    eng = _engine(g, pr, rng.uniform(-1.0, 1.0, (n, 3)))
    eng.advance(h, 2)
    t_step = _best(lambda: eng.advance(h, steps), reps) / steps
    Q, X = eng.Q, eng.X

    def copy() -> None:
        for _ in range(steps):
            np.copyto(Q[1], Q[0])
            np.copyto(X[1], X[0])

    t_copy = _best(copy, reps) / steps
    rate = n / t_step
    floor = n / t_copy
    threads = numba.get_num_threads() if eng.parallel else 1
    out(f"3. throughput: ring n={n}, protocol 1 (1 linear), threads={threads}")
    out(f"   numba engine  {rate:10.3e} agent-steps/s  ({t_step * 1e3:.3f} ms/step)")
    out(f"   numpy copy    {floor:10.3e} agent-steps/s  ({t_copy * 1e3:.3f} ms per copy of the "
        f"{eng.state_bytes / 2 / 1e6:.1f} MB state: 112 B/agent read + written)")
    out(f"   engine / copy {rate / floor:10.2f}")

    t0 = time.perf_counter()
    gb = Graph.ring(n_big)
    pb = Protocol.protocol1(n_big, lipschitz_agents=[0])
    xb = rng.uniform(-1.0, 1.0, (n_big, 3))
    t_build = time.perf_counter() - t0
    big = _engine(gb, pb, xb)
    big.advance(h, 1)
    big_steps = 5
    t_big = _best(lambda: big.advance(h, big_steps), 3) / big_steps
    x_big = big.x
    assert np.all(np.isfinite(x_big)) and float(np.max(np.linalg.norm(x_big, axis=1))) < math.pi
    Qb, Xb = big.Q, big.X

    def copy_big() -> None:
        np.copyto(Qb[1], Qb[0])
        np.copyto(Xb[1], Xb[0])

    t_copy_big = _best(copy_big, 3)
    out(f"   ring n={n_big:.0e}: state {big.state_bytes / 1e6:.0f} MB "
        f"(total with graph and law arrays {big.total_bytes / 1e6:.0f} MB), "
        f"{big_steps} steps at {t_big * 1e3:.1f} ms/step = {n_big / t_big:.3e} agent-steps/s "
        f"(numpy copy {n_big / t_copy_big:.3e}; graph + protocol built in {t_build:.1f} s)")
    return {
        "throughput_agent_steps_per_s": rate,
        "copy_floor_agent_steps_per_s": floor,
        "throughput_over_copy": rate / floor,
        "big_n": float(n_big),
        "big_state_bytes": float(big.state_bytes),
        "big_total_bytes": float(big.total_bytes),
        "big_agent_steps_per_s": n_big / t_big,
        "big_copy_floor_agent_steps_per_s": n_big / t_copy_big,
        "threads": float(threads),
    }


# --------------------------------------------------------------------------- 4. small fleet
def _bench_small(quick: bool, out: Out) -> dict[str, float]:
    steps = 50 if quick else 1000
    reps = 2 if quick else 5
    g = Graph.line(3)
    base = Protocol.protocol1(3, lipschitz_agents=[0])
    cases = {
        "plain": base,
        "boundary": base.with_discretisation(Discretisation("boundary")),
        "implicit": base.with_discretisation(Discretisation("implicit")),
        "int16": base.with_actuator(Actuator(rate_max=2.0, quantiser="int16")),
    }
    cfg = SimConfig(dt=1e-3, duration=steps * 1e-3, tol=1e-9, record_states=False)
    x0 = example2_states(None)
    res: dict[str, float] = {}
    out(f"4. numpy engine, small fleet: line n=3, protocol 1 (1 linear, 2 sign), h=1 ms, "
        f"{steps} steps, a record every step")
    for name, pr in cases.items():

        def run(pr: Protocol = pr) -> None:
            simulate(g, pr, x0, cfg)

        t = _best(run, reps) / steps
        out(f"   {name:9s} {t * 1e3:9.4f} ms/step")
        res[f"numpy_small_{name}_s_per_step"] = t
    return res


# --------------------------------------------------------------------------- entry point
def run_bench_sim(*, quick: bool = False, out: Out = print) -> dict[str, float]:
    """Run the four comparisons (see the module docstring), print a short report through
    ``out`` and return the figures (seconds, ratios, agent-steps/s, bytes)."""
    t0 = time.perf_counter()
    figures: dict[str, float] = {}
    figures.update(_bench_python(quick, out))
    figures.update(_bench_ivp(quick, out))
    figures.update(_bench_throughput(quick, out))
    figures.update(_bench_small(quick, out))
    targets = (
        ("python_loop_ratio", 100.0, "Python-loop ratio >= 100x"),
        ("ivp_ratio", 50.0, "solve_ivp ratio (sign) >= 50x"),
        ("ivp_ratio_smooth", 50.0, "solve_ivp ratio (smooth) >= 50x"),
        ("throughput_agent_steps_per_s", 5e7, "throughput >= 5e7 agent-steps/s"),
    )
    if quick:
        out("targets: not assessed (quick run, tiny sizes)")
    else:
        out("targets: " + "; ".join(
            f"{label}: {'met' if figures[key] >= goal else 'NOT met'}"
            for key, goal, label in targets
        ))
    out(f"(bench wall time {time.perf_counter() - t0:.1f} s)")
    return figures

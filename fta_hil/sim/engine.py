"""Vectorised discrete-time simulator of a fleet under the paper's protocols.

Every agent's attitude is one row of an ``(n, 4)`` quaternion array. One step of length ``dt``:

1. ``x = log(q)`` (principal rotation vectors; the paper's ``x_i``),
2. ``omega = protocol(x)`` (neighbour sums over the graph, then ``f_i`` or ``sign_c``),
3. the plant holds ``omega`` over the step (zero-order hold, as a fixed-rate controller applies
   it) and is advanced exactly on SO(3): ``R <- R exp(dt hat(omega))``, i.e.
   ``q <- q * exp_q(dt omega)``; or, on the rigid plant (``SimConfig.plant``), rate loops track
   ``omega`` through Euler's equations (:mod:`fta_hil.sim.rigid`, docs/plant.md).

``integrator="xdot"`` instead integrates the paper's ``dx/dt = L_x omega`` (RK4, same held
``omega``); both are the same flow, and their agreement is tested.

An attitude that reaches the rotation angle pi has left the principal ball (the paper's
``B_pi(I)``) and its axis-angle is no longer defined; the run stops there and says so.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fta_hil.core import so3
from fta_hil.core.graphs import Graph
from fta_hil.core.metrics import convergence_time, lyapunov_v, max_pairwise_disagreement
from fta_hil.core.protocols import Protocol, RateLaw
from fta_hil.core.rigid import RigidModel
from fta_hil.errors import AttitudeDomainError, ConfigError
from fta_hil.sim.rigid import RigidFleet

__all__ = ["SimConfig", "SimResult", "default_tolerance", "simulate"]

Array = NDArray[np.float64]
Progress = Callable[[float], None]
_MAX_RECORDS = 20_000
_MAX_STATE_FLOATS = 30_000_000


@dataclass(frozen=True)
class SimConfig:
    """Discretisation of a run.

    ``dt``: control period and plant step (s). ``duration``: simulated time (s).
    ``integrator``: ``"so3"`` (exact) or ``"xdot"`` (RK4 of ``dx/dt = L_x omega``).
    ``tol``: disagreement band (rad) for the convergence time; ``None`` picks
    :func:`default_tolerance`. ``record_every``: steps between samples (``0`` = automatic, at
    most 20 000 samples). ``record_states``: keep per-agent ``x`` and ``omega`` at each sample.
    ``engine``: ``"numpy"`` or ``"numba"`` (fused kernels; identical law, see ``kernels``).
    ``settle``: stop early once the disagreement has stayed within ``tol`` for this long (s).
    ``plant``: the rigid plant (docs/plant.md; engine numpy, integrator so3), None: the
    paper's kinematic plant.
    """

    dt: float = 1e-3
    duration: float = 10.0
    integrator: Literal["so3", "xdot"] = "so3"
    tol: float | None = None
    record_every: int = 0
    record_states: bool = True
    engine: Literal["numpy", "numba"] = "numpy"
    settle: float | None = None
    plant: RigidModel | None = None

    def __post_init__(self) -> None:
        for name in ("dt", "duration"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ConfigError(name, v, "a finite number of seconds > 0")
        if self.dt > self.duration:
            raise ConfigError("dt", self.dt, f"<= duration ({self.duration} s)")
        if self.integrator not in ("so3", "xdot"):
            raise ConfigError("integrator", self.integrator, "so3 | xdot")
        if self.tol is not None and not (math.isfinite(self.tol) and self.tol > 0):
            raise ConfigError("tol", self.tol, "a finite number of rad > 0")
        if not isinstance(self.record_every, int) or self.record_every < 0:
            raise ConfigError("record_every", self.record_every, "an integer >= 0")
        if self.settle is not None and not (math.isfinite(self.settle) and self.settle > 0):
            raise ConfigError("settle", self.settle, "a finite number of seconds > 0")
        if self.engine not in ("numpy", "numba"):
            raise ConfigError("engine", self.engine, "numpy | numba")
        if self.plant is not None:
            if self.engine != "numpy":
                raise ConfigError("engine", self.engine, "numpy with the rigid plant (the numba "
                                  "kernels fuse the kinematic plant)")
            if self.integrator != "so3":
                raise ConfigError("integrator", self.integrator, "so3 with the rigid plant")

    @property
    def steps(self) -> int:
        return round(self.duration / self.dt)


@dataclass
class SimResult:
    """Samples of a run; all angles in rad, times in s."""

    t: Array
    disagreement: Array
    max_norm: Array
    V: Array
    mean: Array
    tol: float
    steps: int
    x: Array | None = None
    omega: Array | None = None
    final_x: Array = field(default_factory=lambda: np.zeros((0, 3)))
    final_q: Array = field(default_factory=lambda: np.zeros((0, 4)))
    left_ball: dict[str, float] | None = None
    wall_time: float = 0.0

    @property
    def convergence_time(self) -> float | None:
        """First time the max pairwise disagreement enters and stays within ``tol``."""
        return convergence_time(self.t, self.disagreement, self.tol)

    @property
    def final_disagreement(self) -> float:
        return float(self.disagreement[-1])

    @property
    def consensus_point(self) -> Array:
        """Mean of the final states (rad): the consensus attitude once converged."""
        return np.asarray(self.mean[-1])


def default_tolerance(graph: Graph, protocol: Protocol, dt: float, d0: float) -> float:
    """The disagreement band for "converged" in discrete time.

    A sign law at period ``dt`` chatters with an amplitude of order ``rate * dt``; the band is
    ``20 * dt * max_i |omega_i|max`` over the sign-type agents (``g_i`` for protocol 1,
    ``sqrt(3) d_i g_i`` for protocol 2), never below ``1e-9 * max(d0, 1)`` rad."""
    rb = protocol.rate_bound(graph)
    band = 20.0 * dt * float(np.max(rb)) if rb.size else 0.0
    return max(band, 1e-9 * max(d0, 1.0))


class NumpyEngine:
    """Reference engine: plain numpy, one step at a time."""

    def __init__(self, graph: Graph, protocol: Protocol, q0: Array, integrator: str,
                 plant: RigidModel | None = None) -> None:
        self.graph = graph
        #: the rigid plants (None: the kinematic plant, the exact zero-order hold)
        self.rigid = RigidFleet(graph.n, plant) if plant is not None else None
        self.protocol = protocol
        self.q = q0.copy()
        self.integrator = integrator
        self.h = 0.0
        # quat_log(q) through its two halves: the principal unit quaternion of q is kept for the
        # implicit step, which would renormalise q the same way (None: not at hand)
        self._qp: Array | None = so3.quat_principal(self.q, field="x")
        self._qp_of = self.q  # the q that _qp belongs to (a q assigned from outside has none)
        self.x = so3.quat_log_principal(self._qp, field="x", libm=True)
        self.omega = np.zeros_like(self.x)
        self._law: RateLaw | None = None

    def start(self, h: float) -> None:
        """Compute the first command (at t = 0) for period ``h``."""
        self.h = h
        self.omega = self._rates()

    def _rates(self) -> Array:
        """``compute_rates`` at the current state, through a :class:`RateLaw` built once per
        protocol, graph and period (the law's constants are not recomputed every step)."""
        law = self._law
        if law is None or law.protocol is not self.protocol or law.graph is not self.graph or (
                law.h != self.h):
            law = self._law = RateLaw(self.protocol, self.graph, self.h)
        qp = self._qp if self._qp_of is self.q else None
        return law.rates(self.x, self.q, q_principal=qp)

    def advance(self, h: float, nsteps: int) -> tuple[int, int] | None:
        """Advance ``nsteps`` steps; return ``(step, agent)`` of a ball exit, else ``None``."""
        for k in range(nsteps):
            if self.integrator == "so3":
                rigid = self.rigid
                if rigid is None:
                    qn = _plant_step(self.q, self.omega, h)
                else:
                    qn, state = rigid.step(self.q, self.omega, h)
                bad = qn[:, 0] <= 0.0
                if np.count_nonzero(bad):  # np.any(bad), at a fraction of its call overhead
                    return k, int(np.argmax(bad))
                qp = so3.quat_principal(qn, field="x")
                try:
                    xn = so3.quat_log_principal(qp, field="x", libm=True)
                except AttitudeDomainError:  # w > 0 but the angle rounds to pi: an exit too
                    w, v = qn[:, 0], qn[:, 1:]
                    theta = 2.0 * np.arctan2(np.linalg.norm(v, axis=1), w)
                    return k, int(np.argmax(theta))
                self.q = self._qp_of = qn
                self.x = xn
                self._qp = qp
                if rigid is not None:
                    rigid.commit(state)
            else:
                xn = _rk4_xdot(self.x, self.omega, h)
                nrm = np.linalg.norm(xn, axis=1)
                bad = nrm >= math.pi
                if np.count_nonzero(bad):
                    return k, int(np.argmax(bad))
                self.x = xn
                self.q = so3.quat_exp(xn)
                self._qp = None
            self.omega = self._rates()
        return None


def _plant_step(q: Array, omega: Array, h: float) -> Array:
    """Exact zero-order hold on SO(3): ``q * exp_q(h omega)``, renormalised. Transcendentals come
    from the C library (``libm=True``) so every engine and the reference fleet agree bit for bit."""
    qn = so3.quat_mul(q, so3.quat_exp(h * omega, libm=True))
    return np.asarray(qn / _norm4(qn)[:, None])


def _norm4(q: Array) -> Array:
    """``sqrt(w*w + x*x + y*y + z*z)`` per row, summed in that order (the squares in one call,
    freed before the caller's division allocates)."""
    sq = q * q
    return np.asarray(np.sqrt(sq[:, 0] + sq[:, 1] + sq[:, 2] + sq[:, 3]))


def _xdot(x: Array, omega: Array) -> Array:
    return np.asarray(np.einsum("nij,nj->ni", so3.inv_right_jacobian(x), omega))


def _rk4_xdot(x: Array, omega: Array, h: float) -> Array:
    k1 = _xdot(x, omega)
    k2 = _xdot(x + 0.5 * h * k1, omega)
    k3 = _xdot(x + 0.5 * h * k2, omega)
    k4 = _xdot(x + h * k3, omega)
    return np.asarray(x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4))


def _make_engine(graph: Graph, protocol: Protocol, q0: Array, cfg: SimConfig) -> NumpyEngine:
    if cfg.engine == "numba":
        if cfg.integrator != "so3":
            raise ConfigError("integrator", cfg.integrator, "so3 with engine=numba")
        if not protocol.is_plain:
            raise ConfigError("engine", "numba", "numpy for discretisations other than plain "
                              "and for a saturating or quantising actuator")
        from fta_hil.sim.kernels import NumbaEngine

        eng: NumpyEngine = NumbaEngine(graph, protocol, q0)  # type: ignore[assignment]
    else:
        eng = NumpyEngine(graph, protocol, q0, cfg.integrator, cfg.plant)
    if hasattr(eng, "start"):
        eng.start(cfg.dt)
    return eng


def simulate(
    graph: Graph,
    protocol: Protocol,
    x0: ArrayLike,
    cfg: SimConfig,
    *,
    progress: Progress | None = None,
) -> SimResult:
    """Run the fleet from initial rotation vectors ``x0`` (``(n, 3)``, rad, each ``|x0_i| < pi``).

    Everything is validated before the first step. ``progress(fraction)`` is called now and then.
    """
    protocol.validate_for(graph)
    x_init = so3.validate_rotvecs(x0, field="x0")
    if x_init.shape != (graph.n, 3):
        raise ConfigError("x0", f"array of shape {x_init.shape}", f"shape ({graph.n}, 3)")
    steps = cfg.steps
    every = cfg.record_every or max(1, math.ceil(steps / _MAX_RECORDS))
    nrec = -(-steps // every) + 1  # a trailing partial chunk is recorded too
    keep = cfg.record_states and nrec * graph.n * 6 <= _MAX_STATE_FLOATS
    samples = _Samples(graph, cfg.dt, nrec, keep)
    q0 = so3.quat_exp(x_init, libm=True)
    engine = _make_engine(graph, protocol, q0, cfg)
    tol = cfg.tol if cfg.tol is not None else default_tolerance(
        graph, protocol, cfg.dt, max_pairwise_disagreement(x_init)
    )
    t_start = time.perf_counter()
    step, r, left = _run(engine, samples, cfg, every, tol, progress)
    if r < nrec or left is not None:
        samples.keep_first(r)
    if progress is not None:
        progress(1.0)
    return SimResult(
        t=samples.ts,
        disagreement=samples.dis,
        max_norm=samples.mx,
        V=samples.V,
        mean=samples.mean,
        tol=tol,
        steps=step,
        x=samples.xs,
        omega=samples.ws,
        final_x=engine.x.copy(),
        final_q=engine.q.copy(),
        left_ball=left,
        wall_time=time.perf_counter() - t_start,
    )


class _Samples:
    """The samples of a run, allocated for ``nrec`` records up front: time, disagreement,
    largest angle, ``V``, mean state and (``keep``) every agent's ``x`` and ``omega``."""

    def __init__(self, graph: Graph, dt: float, nrec: int, keep: bool) -> None:
        self.graph = graph
        self.dt = dt
        self.ts = np.empty(nrec)
        self.dis = np.empty(nrec)
        self.mx = np.empty(nrec)
        self.V = np.empty(nrec)
        self.mean = np.empty((nrec, 3))
        self.xs = np.empty((nrec, graph.n, 3)) if keep else None
        self.ws = np.empty((nrec, graph.n, 3)) if keep else None

    def record(self, r: int, step: int, engine: NumpyEngine) -> None:
        """Record ``r``: the engine's state after ``step`` steps."""
        x = engine.x
        self.ts[r] = step * self.dt
        self.dis[r] = max_pairwise_disagreement(x)
        # max |x_i|: np.linalg.norm(x, axis=1) is sqrt(add.reduce(x * x, axis=1)), and the
        # largest square root is the root of the largest square (sqrt is monotone)
        self.mx[r] = math.sqrt(float(np.maximum.reduce(np.add.reduce(x * x, axis=1))))
        self.V[r] = lyapunov_v(self.graph, x)
        # x.mean(axis=0) is add.reduce(x, axis=0) divided by the count, in place
        mean = self.mean[r]
        np.add.reduce(x, axis=0, out=mean)
        mean /= len(x)
        if self.xs is not None and self.ws is not None:
            self.xs[r] = x
            self.ws[r] = engine.omega

    def keep_first(self, r: int) -> None:
        """Drop the records from ``r`` on (a run that stopped early)."""
        self.ts, self.dis, self.mx, self.V = self.ts[:r], self.dis[:r], self.mx[:r], self.V[:r]
        self.mean = self.mean[:r]
        if self.xs is not None and self.ws is not None:
            self.xs, self.ws = self.xs[:r], self.ws[:r]


def _run(engine: NumpyEngine, samples: _Samples, cfg: SimConfig, every: int, tol: float,
         progress: Progress | None) -> tuple[int, int, dict[str, float] | None]:
    """Step ``engine`` in chunks of ``every`` steps, recording after each (and after a
    trailing partial chunk), until ``cfg.steps``, an agent leaves the ball, or the
    disagreement has stayed within ``tol`` for ``cfg.settle`` s. Return the steps taken, the
    records made and, after a ball exit, when and which agent."""
    steps = cfg.steps
    samples.record(0, 0, engine)
    r = 1
    step = 0
    left: dict[str, float] | None = None
    inside_since: float | None = None if samples.dis[0] > tol else 0.0
    while step < steps:
        n = min(every, steps - step)
        exit_ = engine.advance(cfg.dt, n)
        if exit_ is not None:
            k, agent = exit_
            # steps k+1 would have taken the agent out; the state stays at step + k
            left = {"t": (step + k + 1) * cfg.dt, "agent": float(agent)}
            step += k
            if k > 0:
                samples.record(r, step, engine)
                r += 1
            break
        step += n
        if n == every or step == steps:
            samples.record(r, step, engine)
            r += 1
            if samples.dis[r - 1] > tol:
                inside_since = None
            elif inside_since is None:
                inside_since = float(samples.ts[r - 1])
            if (
                cfg.settle is not None
                and inside_since is not None
                and samples.ts[r - 1] - inside_since >= cfg.settle
            ):
                break
        if progress is not None:
            progress(step / steps)
    return step, r, left

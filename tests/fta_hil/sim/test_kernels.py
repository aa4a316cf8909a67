"""The numba engine against the numpy reference engine.

``exact=True`` must reproduce the numpy engine bit for bit, through chattering. The fast mode
(the default) agrees to rounding while no sign agent chatters; once one does, the sign law
itself amplifies rounding up to the chattering amplitude ~ g h (the numpy engine does the same to
a one-ulp perturbation of its own start), so there only that envelope is asserted.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fta_hil.core import so3
from fta_hil.core.graphs import Graph
from fta_hil.core.protocols import AgentLaw, Discretisation, Protocol, compute_rates, neighbour_sums
from fta_hil.errors import ConfigError
from fta_hil.sim.engine import NumpyEngine, SimConfig, simulate
from fta_hil.sim.kernels import NumbaEngine, _log_coefficient

Array = np.ndarray


def _mixed(n: int, rng: np.random.Generator) -> Protocol:
    """Protocol 1 cycling linear / saturated / sign agents with random gains."""
    laws = []
    for i in range(n):
        if i % 5 == 0:
            laws.append(AgentLaw("linear", float(rng.uniform(0.5, 2.0))))
        elif i % 5 == 1:
            laws.append(AgentLaw("saturated", float(rng.uniform(1.0, 3.0)), 0.7))
        else:
            laws.append(AgentLaw("sign", float(rng.uniform(0.5, 1.5))))
    return Protocol(1, laws=tuple(laws))


def _case(name: str) -> tuple[Graph, Protocol, Array]:
    rng = np.random.default_rng(sum(map(ord, name)))
    n = 40
    if name == "line-mixed":
        g, pr = Graph.line(n), _mixed(n, rng)
    elif name == "random-mixed":
        g, pr = Graph.random_connected(n, p=0.15, seed=2), _mixed(n, rng)
    elif name == "weighted-mixed":
        base = Graph.random_connected(n, p=0.15, seed=5)
        g = Graph.from_edges(n, base.edges, rng.uniform(0.5, 2.0, base.m))
        pr = _mixed(n, rng)
    elif name == "protocol2-weighted":
        base = Graph.random_connected(n, p=0.15, seed=7)
        g = Graph.from_edges(n, base.edges, rng.uniform(0.5, 2.0, base.m))
        pr = Protocol(2, gains=tuple(float(v) for v in rng.uniform(0.5, 1.5, n)))
    elif name == "radial-triangle":  # the paper's Example 1, sliding-consensus selection
        n = 3
        g, pr = Graph.complete(3), Protocol.protocol1(3, sign_zero="radial", zero_tol=1e-2)
    else:  # pragma: no cover
        raise AssertionError(name)
    x0 = rng.uniform(-1.0, 1.0, (n, 3))
    return g, pr, x0


CASES = ["line-mixed", "random-mixed", "weighted-mixed", "protocol2-weighted", "radial-triangle"]


def _engines(g: Graph, pr: Protocol, x0: Array, h: float, **kw: object) -> tuple[NumpyEngine, NumbaEngine]:
    q0 = so3.quat_exp(x0, libm=True)
    ref = NumpyEngine(g, pr, q0, "so3")
    ref.start(h)
    eng = NumbaEngine(g, pr, q0, **kw)  # type: ignore[arg-type]
    eng.start(h)
    return ref, eng


@pytest.mark.parametrize("name", CASES)
def test_exact_mode_is_bitwise_the_numpy_engine(name: str) -> None:
    g, pr, x0 = _case(name)
    h = 1e-3
    ref, eng = _engines(g, pr, x0, h, exact=True)
    assert np.array_equal(ref.omega, eng.omega)
    for _ in range(4):
        assert ref.advance(h, 500) is None
        assert eng.advance(h, 500) is None
        assert np.array_equal(ref.x, eng.x)
        assert np.array_equal(ref.q, eng.q)
        assert np.array_equal(ref.omega, eng.omega)
    if name == "radial-triangle":  # the radial branch was taken: the consensus slid
        assert np.linalg.norm(eng.x.mean(axis=0) - x0.mean(axis=0)) > 0.1


def _min_sign_drive(g: Graph, pr: Protocol, x: Array) -> float:
    """Smallest |u_i| over the sign agents (protocol 1): the fast and the numpy engine can only
    drift apart where this is of order g h (chattering)."""
    code, _, _ = pr.arrays()
    u = neighbour_sums(g, x)
    return float(np.min(np.linalg.norm(u[code == 0], axis=1))) if np.any(code == 0) else math.inf


@pytest.mark.parametrize("kernel", ["small", "blocked"])
@pytest.mark.parametrize("name", CASES)
def test_fast_mode_matches_numpy_to_1e12_over_2000_steps(name: str, kernel: str) -> None:
    g, pr, x0 = _case(name)
    # protocol 1: a step where no sign agent reaches its local consensus within 2000 steps;
    # protocol 2 and the radial triangle are insensitive and run right through chattering
    h = 1e-4 if pr.number == 1 and name != "radial-triangle" else 1e-3
    ref, eng = _engines(g, pr, x0, h, kernel=kernel)
    np.testing.assert_allclose(eng.omega, ref.omega, rtol=0, atol=1e-14)
    for _ in range(4):
        assert ref.advance(h, 500) is None
        assert eng.advance(h, 500) is None
        if pr.number == 1 and name != "radial-triangle":
            assert _min_sign_drive(g, pr, ref.x) > 100 * h
    assert np.max(np.abs(eng.x - ref.x)) <= 1e-12
    assert np.max(np.abs(eng.q - ref.q)) <= 1e-12
    np.testing.assert_allclose(eng.omega, ref.omega, rtol=0, atol=1e-9)


def test_fast_mode_through_chattering_stays_within_the_chattering_envelope() -> None:
    g, pr, x0 = _case("line-mixed")
    h = 1e-3
    ref, eng = _engines(g, pr, x0, h)
    q0 = so3.quat_exp(x0, libm=True)
    q1 = q0.copy()
    q1[:, 1] *= 1.0 + 2.0**-52  # one ulp
    twin = NumpyEngine(g, pr, q1, "so3")
    twin.start(h)
    for e in (ref, eng, twin):
        assert e.advance(h, 2000) is None
    gmax = max(law.gain for law in pr.laws if law.kind == "sign")
    d_fast = float(np.max(np.abs(eng.x - ref.x)))
    d_twin = float(np.max(np.abs(twin.x - ref.x)))
    assert _min_sign_drive(g, pr, ref.x) < 10 * h  # some sign agent does chatter
    assert d_twin > 1e-12  # the law amplifies a single ulp ...
    assert d_fast <= 20 * gmax * h  # ... up to the chattering scale, and no further
    assert d_twin <= 20 * gmax * h


@pytest.mark.parametrize("kernel", ["small", "blocked"])
def test_one_step_matches_numpy_at_rounding_including_zero_drive(kernel: str) -> None:
    rng = np.random.default_rng(11)
    n = 30
    g = Graph.complete(n)
    x0 = rng.uniform(-2.0, 2.0, (n, 3))
    x0[5:10] = x0[4]  # identical states: several agents with u = 0 exactly on a sub-clique
    g = Graph.from_edges(n, [(i, j) for i, j in g.edges if not (4 <= i < j < 10)] + [(4, 5)])
    for radial in (False, True):
        laws = tuple(
            AgentLaw("sign", 1.3) if i % 3 else AgentLaw("saturated", 2.0, 0.4) for i in range(n)
        )
        pr = Protocol(1, laws=laws, sign_zero="radial" if radial else "zero", zero_tol=0.0)
        ref, eng = _engines(g, pr, x0, 0.02, kernel=kernel)
        assert np.array_equal(eng.omega, compute_rates(pr, g, ref.x))
        ref.advance(0.02, 1)
        eng.advance(0.02, 1)
        assert np.max(np.abs(eng.x - ref.x)) <= 4e-15
        assert np.max(np.abs(eng.q - ref.q)) <= 4e-16


@pytest.mark.parametrize("exact", [False, True])
@pytest.mark.parametrize("parallel", [False, True])
def test_ball_exit_reports_the_same_step_and_agent(exact: bool, parallel: bool) -> None:
    # agent 3 (linear, unstable zero-order hold: 2 k h = 2.1) overshoots past pi
    h = 0.01
    z = np.array([0.0, 0.0, 1.0])
    x0 = np.array([0.3, 1.0, 3.0, 2.99, 3.0, 2.0])[:, None] * z + np.array([0.0, 1e-3, 0.0])
    laws = tuple(AgentLaw("linear", 1.05 / h) if i == 3 else AgentLaw("sign", 0.01) for i in range(6))
    g, pr = Graph.line(6), Protocol(1, laws=laws)
    ref, eng = _engines(g, pr, x0, h, exact=exact, parallel=parallel)
    assert ref.advance(h, 10) is None and eng.advance(h, 10) is None
    before = eng.x
    assert ref.advance(h, 10) == (2, 3)
    assert eng.advance(h, 10) == (2, 3)
    after = eng.x
    np.testing.assert_allclose(after, ref.x, rtol=0, atol=1e-12)
    assert float(np.max(np.linalg.norm(after, axis=1))) < math.pi
    assert not np.array_equal(before, after)  # steps 0 and 1 of the call were kept
    # the state stays where it was: the next call exits at once, again
    assert eng.advance(h, 10) == (0, 3)
    assert np.array_equal(eng.x, after)


@pytest.mark.parametrize("number", [1, 2])
def test_every_fast_kernel_gives_the_same_bits(number: int) -> None:
    n = 3001  # blocks of 512 do not divide it, nor do two threads' shares
    rng = np.random.default_rng(3)
    g = Graph.ring(n)
    if number == 1:
        pr = Protocol.protocol1(
            n, lipschitz_agents=[0, 17, 511, 512, 2500], lipschitz_kind="saturated", limit=0.5
        )
    else:
        pr = Protocol.protocol2(n, gain=0.7)
    q0 = so3.quat_exp(rng.uniform(-1.0, 1.0, (n, 3)))
    engines = [
        NumbaEngine(g, pr, q0, parallel=False, kernel="small"),
        NumbaEngine(g, pr, q0, parallel=False, kernel="blocked"),
        NumbaEngine(g, pr, q0, parallel=True),
    ]
    for e in engines:
        assert e.advance(1e-3, 50) is None
    for e in engines[1:]:
        assert np.array_equal(e.x, engines[0].x) and np.array_equal(e.q, engines[0].q)


def test_log_coefficient_matches_atan2_to_rounding() -> None:
    rng = np.random.default_rng(0)
    theta = np.concatenate(
        [rng.uniform(0.0, 3.14159, 20000), np.logspace(-300, 0, 200), [0.0, 1e-320],
         2 * np.arctan([0.66, np.nextafter(0.66, 1), 2.41421356237309504880, 3.0])]
    )
    s, w = np.sin(theta / 2), np.cos(theta / 2)
    got = np.array([_log_coefficient(float(a), float(b)) for a, b in zip(s, w, strict=True)])
    with np.errstate(invalid="ignore", divide="ignore"):
        ref = np.where(s > 0, 2 * np.arctan2(s, w) / s, 2 / w)
    assert np.max(np.abs(got - ref) / ref) <= 1e-15


def test_simulate_with_numba_engine_matches_numpy_engine() -> None:
    n = 12
    rng = np.random.default_rng(8)
    g = Graph.ring(n)
    pr = Protocol.protocol1(n, lipschitz_agents=list(range(n)), lipschitz_kind="saturated", limit=0.8)
    x0 = rng.uniform(-1.0, 1.0, (n, 3))
    a = simulate(g, pr, x0, SimConfig(dt=1e-3, duration=2.0, record_every=100))
    b = simulate(g, pr, x0, SimConfig(dt=1e-3, duration=2.0, record_every=100, engine="numba"))
    assert a.steps == b.steps == 2000
    np.testing.assert_allclose(b.final_x, a.final_x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.disagreement, a.disagreement, rtol=0, atol=1e-12)
    assert a.x is not None and b.x is not None and a.omega is not None and b.omega is not None
    np.testing.assert_allclose(b.x, a.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.omega, a.omega, rtol=0, atol=1e-12)


def test_bad_input_is_refused() -> None:
    g = Graph.ring(4)
    pr = Protocol.protocol1(4)
    q0 = so3.quat_exp(np.full((4, 3), 0.1))
    with pytest.raises(ConfigError, match="q0"):
        NumbaEngine(g, pr, q0[:3])
    with pytest.raises(ConfigError, match="engine"):
        NumbaEngine(g, pr.with_discretisation(Discretisation("boundary")), q0)
    with pytest.raises(ConfigError, match="protocol agents"):
        NumbaEngine(g, Protocol.protocol1(5), q0)
    with pytest.raises(ConfigError, match="kernel"):
        NumbaEngine(g, pr, q0, kernel="vector")
    with pytest.raises(ConfigError, match="kernel"):
        NumbaEngine(g, pr, q0, kernel="small", parallel=True)
    eng = NumbaEngine(g, pr, q0)
    assert eng.kernel == "small" and not eng.parallel
    with pytest.raises(ConfigError, match="h"):
        eng.advance(float("nan"), 1)
    assert eng.advance(1e-3, 0) is None
    assert eng.state_bytes == 4 * 112

"""Tests of fta_hil.core.theory: which of the paper's results apply (``assess``) and Theorem 1's
finite-time bound (``finite_time_bound``).

Independent references: the Laplacian is rebuilt here from the edge list as a dense matrix,
``V = sqrt(x^T (L kron I3) x)`` with ``np.kron``, ``lambda_2`` from ``eigvalsh``, and
``c1 = (theta/2) cot(theta/2)`` from its closed form. The inequality the bound rests on,
``dV/dt <= -kappa g c1 sqrt(lambda_2)``, is checked directly on random states, and the bound
itself against simulated convergence times.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fta_hil.core import so3
from fta_hil.core.graphs import Graph, parse_graph
from fta_hil.core.protocols import AgentLaw, Protocol, compute_rates
from fta_hil.core.theory import assess, finite_time_bound
from fta_hil.errors import ConfigError
from fta_hil.sim.engine import SimConfig, simulate

PI = math.pi


# ---------------------------------------------------------------- independent references


def dense_laplacian(graph: Graph) -> np.ndarray:
    L = np.zeros((graph.n, graph.n))
    for (i, j), w in zip(graph.edges.tolist(), graph.weights.tolist(), strict=True):
        L[i, j] -= w
        L[j, i] -= w
        L[i, i] += w
        L[j, j] += w
    return L


def ref_V(graph: Graph, x: np.ndarray) -> float:
    Lh = np.kron(dense_laplacian(graph), np.eye(3))
    xf = x.reshape(-1)
    return math.sqrt(float(xf @ Lh @ xf))


def ref_lambda2(graph: Graph) -> float:
    return float(np.linalg.eigvalsh(dense_laplacian(graph))[1])


def ref_c1(theta: float) -> float:
    return 1.0 if theta == 0.0 else (theta / 2.0) / math.tan(theta / 2.0)


def ref_bound(graph: Graph, x: np.ndarray, g: float, n_lipschitz: int) -> float:
    theta = float(np.max(np.linalg.norm(x, axis=1)))
    kappa = 0.5 if n_lipschitz == 1 else 1.0
    assert n_lipschitz == 1 or (n_lipschitz == 0 and graph.n == 2)
    return ref_V(graph, x) / (kappa * g * ref_c1(theta) * math.sqrt(ref_lambda2(graph)))


def rotvecs(rng: np.random.Generator, n: int, max_angle: float) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * rng.uniform(0.0, max_angle, size=(n, 1))


def random_weighted_graph(rng: np.random.Generator, n: int) -> Graph:
    base = Graph.random_connected(n, p=float(rng.uniform(0.0, 0.7)), seed=int(rng.integers(1 << 30)))
    w = rng.uniform(0.2, 3.0, size=base.m)
    return Graph.from_edges(n, base.edges, w)


X3 = np.array([[0.4, -0.2, 0.1], [-0.3, 0.5, 0.2], [0.1, 0.1, -0.6]])


# ---------------------------------------------------------------- the verdict table


def test_theorem1_i_n3_one_lipschitz() -> None:
    v = assess(Graph.line(3), Protocol.protocol1(3, lipschitz_agents=[0]), X3)
    assert (v.protocol, v.n, v.n_lipschitz) == (1, 3, 1)
    assert v.lemma1 and v.theorem1 and v.finite_time and v.asymptotic
    assert not v.theorem2
    assert "|I_c| = 1" in v.theorem1_reason and "(i)" in v.theorem1_reason
    assert "|I_c| = 1" in v.lemma1_reason
    assert v.bound is not None and v.bound > 0
    assert v.kappa == 0.5
    assert "Theorem 1 (i)" in v.summary


@pytest.mark.parametrize("lip", [[], [1]])
def test_theorem1_ii_n2(lip: list[int]) -> None:
    x = X3[:2]
    v = assess(Graph.line(2), Protocol.protocol1(2, lipschitz_agents=lip), x)
    assert v.n_lipschitz == len(lip)
    assert v.lemma1 and v.theorem1 and v.finite_time and v.asymptotic
    assert "n = 2" in v.theorem1_reason and "(ii)" in v.theorem1_reason
    assert f"|I_c| = {len(lip)}" in v.theorem1_reason
    assert v.kappa == (1.0 if not lip else 0.5)
    assert v.bound is not None
    assert "Theorem 1 (ii)" in v.summary


def test_n2_both_lipschitz_only_asymptotic() -> None:
    v = assess(Graph.line(2), Protocol.protocol1(2, lipschitz_agents=[0, 1]), X3[:2])
    assert v.n_lipschitz == 2
    assert v.lemma1 and v.asymptotic
    assert not v.theorem1 and not v.finite_time
    assert v.bound is None and v.c1 is None and v.kappa is None and v.gain is None
    assert "Lipschitz" in v.theorem1_reason and "asymptotic" in v.theorem1_reason
    assert "asymptotic" in v.summary


def test_n3_all_sign_sliding() -> None:
    v = assess(Graph.complete(3), Protocol.protocol1(3), X3)
    assert v.n_lipschitz == 0
    assert not v.lemma1 and not v.theorem1 and not v.finite_time and not v.asymptotic
    assert v.bound is None
    assert "sliding" in v.lemma1_reason
    assert "|I_c| = 0" in v.theorem1_reason and "Example 1" in v.theorem1_reason
    assert "sliding" in v.summary


def test_n4_two_lipschitz_lemma1_only() -> None:
    x = np.vstack([X3, [[0.2, 0.2, 0.2]]])
    v = assess(Graph.ring(4), Protocol.protocol1(4, lipschitz_agents=[0, 2]), x)
    assert v.n_lipschitz == 2
    assert v.lemma1 and v.asymptotic
    assert not v.theorem1 and not v.finite_time
    assert v.bound is None
    assert "|I_c| = 2" in v.lemma1_reason and "Lemma 1 (ii)" in v.lemma1_reason
    assert "|I_c| = 2 > 1" in v.theorem1_reason and "asymptotic" in v.theorem1_reason
    assert "Lemma 1/2 only" in v.summary


def test_all_lipschitz_n3() -> None:
    v = assess(Graph.line(3), Protocol.protocol1(3, lipschitz_agents=[0, 1, 2]), X3)
    assert v.lemma1 and not v.theorem1 and v.bound is None
    assert "all 3 agents Lipschitz" in v.theorem1_reason


def test_theorem2_local_region() -> None:
    g = Graph.ring(4)
    p = Protocol.protocol2(4)
    d = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [0.6, 0.8, 0]])
    # sum |x_i|^2 = 4 a^2 on either side of pi^2
    for a, ok in ((0.999 * PI / 2, True), (1.001 * PI / 2, False), (0.5, True), (1.7, False)):
        v = assess(g, p, a * d)
        s2 = 4 * a * a
        assert (s2 < PI**2) == ok
        assert v.protocol == 2
        assert v.theorem2 is ok and v.finite_time is ok
        assert not v.theorem1 and not v.lemma1
        assert v.bound is None
        assert "pi^2" in v.theorem2_reason
        assert ("< pi^2" in v.theorem2_reason) == ok
        assert (">= pi^2" in v.theorem2_reason) == (not ok)
        assert f"{s2:.4g}" in v.theorem2_reason
        assert v.summary.startswith("Theorem 2") == ok


def test_theorem2_boundary_is_excluded() -> None:
    # four agents at pi/2 on the axes: sum |x_i|^2 == pi^2 exactly in floating point
    x = (PI / 2) * np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [-1.0, 0, 0]])
    assert float(np.sum(np.linalg.norm(x, axis=1) ** 2)) == PI**2
    v = assess(Graph.ring(4), Protocol.protocol2(4), x)
    assert not v.theorem2 and not v.finite_time
    assert ">= pi^2" in v.theorem2_reason
    # one ulp inside: holds
    v = assess(Graph.ring(4), Protocol.protocol2(4), x * (1 - 2**-52))
    assert v.theorem2


def test_reasons_are_nonempty_strings() -> None:
    cases = [
        (Graph.line(3), Protocol.protocol1(3, lipschitz_agents=[1]), X3),
        (Graph.line(3), Protocol.protocol1(3), X3),
        (Graph.line(2), Protocol.protocol1(2, lipschitz_agents=[0, 1]), X3[:2]),
        (Graph.line(3), Protocol.protocol2(3), X3),
    ]
    for g, p, x in cases:
        v = assess(g, p, x)
        for r in (v.lemma1_reason, v.theorem1_reason, v.theorem2_reason, v.summary):
            assert isinstance(r, str) and r.strip()
        d = v.as_dict()
        assert d["summary"] == v.summary and d["bound"] == v.bound


def test_assess_rejects_bad_input() -> None:
    g = Graph.line(3)
    with pytest.raises(ConfigError, match="protocol agents"):
        assess(g, Protocol.protocol1(4, lipschitz_agents=[0]), np.zeros((4, 3)))
    with pytest.raises(ConfigError, match="x0"):
        assess(g, Protocol.protocol1(3, lipschitz_agents=[0]), np.zeros((5, 3)))
    with pytest.raises(ConfigError, match="x0"):
        assess(g, Protocol.protocol1(3, lipschitz_agents=[0]), np.zeros((2, 3)))
    with pytest.raises(ConfigError, match="x0"):
        finite_time_bound(g, np.zeros((4, 3)), gain=1.0, n_lipschitz=1)
    x = X3.copy()
    x[1] = [0.0, 0.0, 3.2]
    with pytest.raises(ConfigError, match=r"x0\[1\]"):
        assess(g, Protocol.protocol1(3, lipschitz_agents=[0]), x)
    x[1] = [0.0, math.nan, 0.0]
    with pytest.raises(ConfigError, match=r"x0\[1\]"):
        assess(g, Protocol.protocol1(3, lipschitz_agents=[0]), x)
    for bad in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(ConfigError, match="gain"):
            finite_time_bound(g, X3, gain=bad, n_lipschitz=1)
    for nl in (0, 2, 3):  # outside Theorem 1 for n = 3: no bound is claimed
        with pytest.raises(ConfigError, match="n_lipschitz"):
            finite_time_bound(g, X3, gain=1.0, n_lipschitz=nl)


# ---------------------------------------------------------------- the bound's value


GRAPHS_N = [
    ("line", 3), ("line", 5), ("ring", 4), ("ring", 6), ("star", 5), ("complete", 4),
    ("0-1:2,1-2:0.5,2-0", 3), ("random", 6),
]


@pytest.mark.parametrize(("k", "spec", "n"), [(k, *c) for k, c in enumerate(GRAPHS_N)])
def test_bound_matches_independent_formula(k: int, spec: str, n: int) -> None:
    rng = np.random.default_rng(30 + k)
    graph = parse_graph(spec, n, seed=4)
    for trial in range(5):
        x = rotvecs(rng, n, 3.0)
        g = float(rng.uniform(0.2, 3.0))
        lip = int(rng.integers(n))
        proto = Protocol.protocol1(n, lipschitz_agents=[lip], gain=g, lipschitz_gain=2.0)
        v = assess(graph, proto, x)
        theta = float(np.max(np.linalg.norm(x, axis=1)))
        assert v.theorem1
        assert v.gain == pytest.approx(g, rel=1e-15)
        assert v.theta_max == pytest.approx(theta, rel=1e-14)
        assert v.V0 == pytest.approx(ref_V(graph, x), rel=1e-11)
        assert v.lambda2 == pytest.approx(ref_lambda2(graph), rel=1e-10)
        assert v.c1 == pytest.approx(ref_c1(theta), rel=1e-12)
        expected = 2.0 * ref_V(graph, x) / (g * ref_c1(theta) * math.sqrt(ref_lambda2(graph)))
        assert v.bound == pytest.approx(expected, rel=1e-10), trial
        b, c1, kappa = finite_time_bound(graph, x, gain=g, n_lipschitz=1)
        assert b == pytest.approx(expected, rel=1e-10)
        assert c1 == v.c1 and kappa == 0.5


@pytest.mark.parametrize("spec", ["line", "0-1:3.5"])
def test_bound_n2_no_lipschitz(spec: str) -> None:
    graph = parse_graph(spec, 2)
    rng = np.random.default_rng(21)
    for _ in range(5):
        x = rotvecs(rng, 2, 3.0)
        v = assess(graph, Protocol.protocol1(2, gain=0.8), x)
        theta = float(np.max(np.linalg.norm(x, axis=1)))
        lam2 = ref_lambda2(graph)
        assert lam2 == pytest.approx(2.0 * graph.weights[0])
        expected = ref_V(graph, x) / (0.8 * ref_c1(theta) * math.sqrt(lam2))
        assert v.kappa == 1.0
        assert v.bound == pytest.approx(expected, rel=1e-10)
        # for n = 2: V = sqrt(w) |x1 - x2| and lambda2 = 2w, so T = |x1 - x2| / (sqrt(2) g c1)
        d = float(np.linalg.norm(x[0] - x[1]))
        assert v.bound == pytest.approx(d / (math.sqrt(2.0) * 0.8 * ref_c1(theta)), rel=1e-10)


def test_bound_at_consensus_and_at_origin() -> None:
    c = np.array([0.3, -1.0, 0.7])
    v = assess(Graph.line(3), Protocol.protocol1(3, lipschitz_agents=[2]), np.tile(c, (3, 1)))
    assert v.bound == 0.0 and v.V0 == 0.0
    v = assess(Graph.line(3), Protocol.protocol1(3, lipschitz_agents=[2]), np.zeros((3, 3)))
    assert v.bound == 0.0 and v.c1 == 1.0
    # c1 -> 0 as theta -> pi: the bound blows up
    x = np.array([[0.0, 0.0, 3.14159], [0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    v = assess(Graph.line(3), Protocol.protocol1(3, lipschitz_agents=[1]), x)
    assert v.c1 == pytest.approx(ref_c1(3.14159), rel=1e-9)
    assert v.c1 < 1e-5
    assert v.bound == pytest.approx(ref_bound(Graph.line(3), x, 1.0, 1), rel=1e-8)


def test_bound_scaling_with_sign_gain() -> None:
    graph = parse_graph("0-1:2,1-2:0.5,2-0")
    x = rotvecs(np.random.default_rng(22), 3, 2.5)
    b1 = assess(graph, Protocol.protocol1(3, lipschitz_agents=[0], gain=0.7), x).bound
    b2 = assess(graph, Protocol.protocol1(3, lipschitz_agents=[0], gain=1.4), x).bound
    b4 = assess(graph, Protocol.protocol1(3, lipschitz_agents=[0], gain=2.8), x).bound
    assert b1 is not None and b2 is not None and b4 is not None
    assert b2 == pytest.approx(b1 / 2, rel=1e-14)
    assert b4 == pytest.approx(b1 / 4, rel=1e-14)


def test_bound_uses_min_sign_gain() -> None:
    graph = Graph.line(4)
    x = rotvecs(np.random.default_rng(23), 4, 2.0)
    laws = (AgentLaw("sign", 2.0), AgentLaw("linear", 0.01), AgentLaw("sign", 0.5),
            AgentLaw("sign", 1.0))
    v = assess(graph, Protocol(1, laws=laws), x)
    assert v.gain == 0.5
    assert v.bound == pytest.approx(ref_bound(graph, x, 0.5, 1), rel=1e-10)


def test_bound_independent_of_lipschitz_gain_and_kind() -> None:
    graph = Graph.ring(5)
    x = rotvecs(np.random.default_rng(24), 5, 2.0)
    bounds = set()
    for kind, k, lim in (("linear", 0.01, math.inf), ("linear", 100.0, math.inf),
                         ("saturated", 1.0, 0.1), ("saturated", 50.0, 5.0)):
        p = Protocol.protocol1(5, lipschitz_agents=[3], lipschitz_kind=kind, lipschitz_gain=k,
                               limit=lim, gain=1.3)
        b = assess(graph, p, x).bound
        assert b is not None
        bounds.add(b)
    assert len(bounds) == 1
    assert bounds.pop() == pytest.approx(ref_bound(graph, x, 1.3, 1), rel=1e-10)


def test_weights_enter_through_laplacian() -> None:
    x = rotvecs(np.random.default_rng(25), 3, 2.0)
    p = Protocol.protocol1(3, lipschitz_agents=[1])
    unit = parse_graph("0-1,1-2,2-0")
    weighted = parse_graph("0-1:2,1-2:0.5,2-0")
    bu, bw = assess(unit, p, x).bound, assess(weighted, p, x).bound
    assert bu == pytest.approx(ref_bound(unit, x, 1.0, 1), rel=1e-10)
    assert bw == pytest.approx(ref_bound(weighted, x, 1.0, 1), rel=1e-10)
    assert abs(bu - bw) > 1e-3 * bu
    # scaling every weight by s scales V by sqrt(s) and sqrt(lambda2) by sqrt(s): no change;
    # this fails if weights enter only one of the two
    scaled = parse_graph("0-1:8,1-2:2,2-0:4")
    assert assess(scaled, p, x).bound == pytest.approx(bw, rel=1e-12)
    assert assess(scaled, p, x).V0 == pytest.approx(2.0 * assess(weighted, p, x).V0, rel=1e-12)


# ---------------------------------------------------------------- the inequality behind the bound


def _dVdt(graph: Graph, x: np.ndarray, omega: np.ndarray) -> float:
    """``(L^ x)^T L_x omega / V`` with ``L_x`` the block diagonal of ``so3.inv_right_jacobian``."""
    Lh = np.kron(dense_laplacian(graph), np.eye(3))
    grad = Lh @ x.reshape(-1)
    Lx = so3.inv_right_jacobian(x)
    xdot = np.einsum("nij,nj->ni", Lx, omega).reshape(-1)
    return float(grad @ xdot) / ref_V(graph, x)


def test_lyapunov_decrease_rate_one_lipschitz_agent() -> None:
    rng = np.random.default_rng(26)
    worst = -math.inf
    for trial in range(400):
        n = int(rng.integers(3, 9))
        graph = random_weighted_graph(rng, n) if trial % 2 else Graph.random_connected(
            n, p=0.3, seed=trial
        )
        max_angle = float(rng.choice([0.5, 2.0, 3.0, 3.1]))
        x = rotvecs(rng, n, max_angle)
        lip = int(rng.integers(n))
        if trial % 3 == 0:
            lip_law = AgentLaw("saturated", float(rng.uniform(0.1, 5.0)), float(rng.uniform(0.1, 2)))
        else:
            lip_law = AgentLaw("linear", float(rng.uniform(0.1, 5.0)))
        gains = rng.uniform(0.3, 3.0, size=n)
        laws = tuple(lip_law if i == lip else AgentLaw("sign", float(gains[i])) for i in range(n))
        proto = Protocol(1, laws=laws)
        omega = compute_rates(proto, graph, x)
        g = float(min(gains[i] for i in range(n) if i != lip))
        theta = float(np.max(np.linalg.norm(x, axis=1)))
        rate = 0.5 * g * ref_c1(theta) * math.sqrt(ref_lambda2(graph))
        dV = _dVdt(graph, x, omega)
        assert dV <= -rate * (1 - 1e-9), (trial, dV, rate)
        worst = max(worst, dV / rate)
        # and this is the rate of the code's bound: V / T = kappa g c1 sqrt(lambda2)
        T, _, _ = finite_time_bound(graph, x, gain=g, n_lipschitz=1)
        assert ref_V(graph, x) / T == pytest.approx(rate, rel=1e-9)
    assert worst < -1.0  # sanity: the checked ratio is of order one, not vacuous


def test_lyapunov_decrease_rate_two_sign_agents() -> None:
    # n = 2, I_c empty: kappa = 1
    rng = np.random.default_rng(27)
    for _ in range(200):
        w = float(rng.uniform(0.2, 3.0))
        graph = Graph.from_edges(2, [(0, 1)], [w])
        x = rotvecs(rng, 2, 3.1)
        gains = rng.uniform(0.3, 3.0, size=2)
        proto = Protocol(1, laws=(AgentLaw("sign", float(gains[0])), AgentLaw("sign", float(gains[1]))))
        omega = compute_rates(proto, graph, x)
        theta = float(np.max(np.linalg.norm(x, axis=1)))
        rate = float(gains.min()) * ref_c1(theta) * math.sqrt(ref_lambda2(graph))
        assert _dVdt(graph, x, omega) <= -rate * (1 - 1e-9)


# ---------------------------------------------------------------- against simulation


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_simulated_convergence_within_bound(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(3, 6))
    graph = random_weighted_graph(rng, n)
    x0 = rotvecs(rng, n, 2.8)
    g = float(rng.uniform(0.8, 1.5))
    kind = "saturated" if seed % 2 else "linear"
    proto = Protocol.protocol1(n, lipschitz_agents=[int(rng.integers(n))], gain=g,
                               lipschitz_kind=kind, lipschitz_gain=1.0, limit=1.0)
    v = assess(graph, proto, x0)
    assert v.theorem1 and v.bound is not None
    assert v.bound == pytest.approx(ref_bound(graph, x0, g, 1), rel=1e-10)
    res = simulate(graph, proto, x0,
                   SimConfig(dt=1e-3, duration=v.bound + 1.0, settle=0.2, record_states=False))
    assert res.left_ball is None
    t = res.convergence_time
    assert t is not None
    assert 0.0 < t <= v.bound
    assert res.final_disagreement <= res.tol
    # Lemma 1: the max norm never grows beyond its initial value (up to the chattering band)
    assert float(np.max(res.max_norm)) <= v.theta_max + 2 * g * 1e-3

"""Tests of fta_hil.core.protocols: the paper's protocol 1 (direction-preserving sign / Lipschitz
maps) and protocol 2 (component-wise sign), and their configuration checks.

Every expected value is recomputed here from the paper's definitions with explicit per-agent
loops over an independently written adjacency (the weights are spelled out below), never from
the vectorised code under test.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from fta_hil.core.graphs import Graph, parse_graph
from fta_hil.core.protocols import AgentLaw, Protocol, compute_rates, neighbour_sums
from fta_hil.errors import ConfigError

# The weighted triangle of the brief, with its weights written out independently.
SPEC = "0-1:2,1-2:0.5,2-0"
WEIGHTS = {(0, 1): 2.0, (1, 2): 0.5, (0, 2): 1.0}
EX = np.array([1.0, 0.0, 0.0])


def weight(i: int, j: int) -> float:
    return WEIGHTS.get((min(i, j), max(i, j)), 0.0)


def ref_neighbour_sum(graph: Graph, x: np.ndarray, w=None) -> np.ndarray:
    """``u_i = sum_{j in N_i} a_ij (x_j - x_i)`` by an explicit loop."""
    u = np.zeros_like(x)
    for i in range(graph.n):
        for j in graph.neighbours(i):
            a = weight(i, int(j)) if w is None else w(i, int(j))
            assert a > 0
            u[i] += a * (x[j] - x[i])
    return u


def rotvecs(rng: np.random.Generator, n: int, max_angle: float = 3.0) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * rng.uniform(0.0, max_angle, size=(n, 1))


@pytest.fixture
def tri() -> Graph:
    return parse_graph(SPEC)


def test_weighted_triangle_structure(tri: Graph) -> None:
    # the reference loops rely on neighbours() and on the weights being parsed as written
    assert tri.n == 3
    assert [sorted(tri.neighbours(i).tolist()) for i in range(3)] == [[1, 2], [0, 2], [0, 1]]
    A = tri.adjacency.toarray()
    for i in range(3):
        for j in range(3):
            assert A[i, j] == weight(i, j)


# ---------------------------------------------------------------- protocol 1: sign agents


@pytest.mark.parametrize("g", [1.0, 0.37, 2.5])
def test_sign_agents_match_per_agent_loop(tri: Graph, g: float) -> None:
    rng = np.random.default_rng(1)
    proto = Protocol.protocol1(3, gain=g)
    for _ in range(50):
        x = rotvecs(rng, 3)
        u = ref_neighbour_sum(tri, x)
        expected = np.array([g * u[i] / np.linalg.norm(u[i]) for i in range(3)])
        got = compute_rates(proto, tri, x)
        assert got.shape == (3, 3)
        assert_allclose(got, expected, rtol=1e-12, atol=1e-14)
        assert_allclose(np.linalg.norm(got, axis=1), g, rtol=1e-12)
        assert_allclose(neighbour_sums(tri, x), u, rtol=1e-12, atol=1e-14)


def test_sign_agents_with_different_gains(tri: Graph) -> None:
    gains = (0.5, 1.0, 3.0)
    proto = Protocol(1, laws=tuple(AgentLaw("sign", g) for g in gains))
    x = rotvecs(np.random.default_rng(2), 3)
    u = ref_neighbour_sum(tri, x)
    got = compute_rates(proto, tri, x)
    for i, g in enumerate(gains):
        assert_allclose(got[i], g * u[i] / np.linalg.norm(u[i]), rtol=1e-12)
        assert math.isclose(float(np.linalg.norm(got[i])), g, rel_tol=1e-12)


def test_sign_zero_neighbour_sum_gives_exactly_zero(tri: Graph) -> None:
    proto = Protocol.protocol1(3, gain=1.7)
    c = np.array([0.25, -0.5, 1.0])  # dyadic, so the balance below is exact in floating point
    # consensus: every neighbour sum is exactly zero
    assert np.all(compute_rates(proto, tri, np.tile(c, (3, 1))) == 0.0)
    # agent 0 alone at a weighted balance: u_0 = 2 (x1 - x0) + 1 (x2 - x0) = 0 exactly
    x = np.array([c, c + 0.25 * EX, c - 0.5 * EX])
    assert np.all(ref_neighbour_sum(tri, x)[0] == 0.0)
    w = compute_rates(proto, tri, x)
    assert np.all(w[0] == 0.0)
    assert_allclose(np.linalg.norm(w[1:], axis=1), 1.7, rtol=1e-12)


def test_sign_zero_radial_selection(tri: Graph) -> None:
    g, tol = 1.3, 1e-3
    proto = Protocol.protocol1(3, gain=g, sign_zero="radial", zero_tol=tol)
    c = np.array([0.25, -0.5, 1.0])  # dyadic: exact balances
    # at consensus every agent drifts radially, g x_i/|x_i| (Example 1's sliding solution)
    w = compute_rates(proto, tri, np.tile(c, (3, 1)))
    assert_allclose(w, np.tile(g * c / np.linalg.norm(c), (3, 1)), rtol=1e-12)
    # near consensus (|u_i| <= tol for every agent) still radial, per agent's own x_i
    x = np.tile(c, (3, 1)) + 1e-5 * np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    u = ref_neighbour_sum(tri, x)
    assert np.all(np.linalg.norm(u, axis=1) <= tol)
    w = compute_rates(proto, tri, x)
    assert_allclose(w, g * x / np.linalg.norm(x, axis=1, keepdims=True), rtol=1e-12)
    # far from consensus: the ordinary direction-preserving sign
    x = rotvecs(np.random.default_rng(3), 3)
    u = ref_neighbour_sum(tri, x)
    assert np.all(np.linalg.norm(u, axis=1) > tol)
    w = compute_rates(proto, tri, x)
    assert_allclose(w, g * u / np.linalg.norm(u, axis=1, keepdims=True), rtol=1e-12)
    # mixed: agent 0 balanced (u_0 = 0) gets radial, the others the normal sign
    x = np.array([c, c + 0.25 * EX, c - 0.5 * EX])
    u = ref_neighbour_sum(tri, x)
    w = compute_rates(proto, tri, x)
    assert_allclose(w[0], g * c / np.linalg.norm(c), rtol=1e-12)
    assert_allclose(w[1:], g * u[1:] / np.linalg.norm(u[1:], axis=1, keepdims=True), rtol=1e-12)


def test_sign_zero_tol_boundary_and_zero_mode(tri: Graph) -> None:
    # "zero" mode with a tolerance: |u_i| <= zero_tol -> 0, above it -> the sign
    c = np.array([0.375, 0.125, -0.25])
    h = 2.0**-13  # dyadic offsets: every neighbour sum below is exact
    x = np.tile(c, (3, 1))
    x[1] += h * EX
    u = ref_neighbour_sum(tri, x)
    nu = np.linalg.norm(u, axis=1)
    assert np.all(nu == np.array([2.0, 2.5, 0.5]) * h)
    tol = 2.2 * h
    proto = Protocol.protocol1(3, gain=2.0, zero_tol=tol)
    w = compute_rates(proto, tri, x)
    for i in range(3):
        if nu[i] <= tol:
            assert np.all(w[i] == 0.0)
        else:
            assert_allclose(w[i], 2.0 * u[i] / nu[i], rtol=1e-12)
    assert np.count_nonzero(nu <= tol) == 2
    # radial mode with the agent at the origin: radial direction undefined -> 0, no NaN
    proto = Protocol.protocol1(3, gain=1.0, sign_zero="radial", zero_tol=1e-9)
    w = compute_rates(proto, tri, np.zeros((3, 3)))
    assert np.all(w == 0.0)


# ---------------------------------------------------------------- protocol 1: Lipschitz agents


def _single(law: AgentLaw, y: np.ndarray) -> np.ndarray:
    """``f(y)`` for one law: agent 0 of a 2-node unit graph with ``x_0 = 0, x_1 = y`` has
    neighbour sum exactly ``y``."""
    graph = Graph.line(2)
    proto = Protocol(1, laws=(law, AgentLaw("sign", 1.0)))
    return compute_rates(proto, graph, np.array([np.zeros(3), y]))[0]


def test_linear_law(tri: Graph) -> None:
    rng = np.random.default_rng(4)
    for k in (0.2, 1.0, 7.5):
        proto = Protocol.protocol1(3, lipschitz_agents=[0, 2], lipschitz_gain=k, gain=0.9)
        for _ in range(20):
            x = rotvecs(rng, 3)
            u = ref_neighbour_sum(tri, x)
            w = compute_rates(proto, tri, x)
            assert_allclose(w[0], k * u[0], rtol=1e-12, atol=1e-15)
            assert_allclose(w[2], k * u[2], rtol=1e-12, atol=1e-15)
            assert_allclose(w[1], 0.9 * u[1] / np.linalg.norm(u[1]), rtol=1e-12)


def test_saturated_law_clips_norm_and_keeps_direction() -> None:
    rng = np.random.default_rng(5)
    k, lim = 3.0, 0.8
    law = AgentLaw("saturated", k, lim)
    n_clipped = n_linear = 0
    for _ in range(200):
        y = rng.normal(size=3) * rng.uniform(0.01, 1.0)
        f = _single(law, y)
        ky = k * np.linalg.norm(y)
        if ky > lim:
            n_clipped += 1
            assert math.isclose(float(np.linalg.norm(f)), lim, rel_tol=1e-12)
            assert_allclose(f, lim * y / np.linalg.norm(y), rtol=1e-12)
        else:
            n_linear += 1
            assert_allclose(f, k * y, rtol=1e-12)
        # direction preserving: f(y)^T y = |f(y)| |y| != 0
        assert math.isclose(float(f @ y), float(np.linalg.norm(f) * np.linalg.norm(y)),
                            rel_tol=1e-12)
        assert float(f @ y) > 0
    assert n_clipped > 20 and n_linear > 20  # both branches exercised


def test_saturated_law_in_protocol_matches_loop(tri: Graph) -> None:
    k, lim = 2.0, 0.5
    proto = Protocol.protocol1(3, lipschitz_agents=[1], lipschitz_kind="saturated",
                               lipschitz_gain=k, limit=lim)
    rng = np.random.default_rng(6)
    for _ in range(30):
        x = rotvecs(rng, 3)
        u = ref_neighbour_sum(tri, x)[1]
        v = k * u
        expected = v if np.linalg.norm(v) <= lim else lim * v / np.linalg.norm(v)
        assert_allclose(compute_rates(proto, tri, x)[1], expected, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize(
    "law",
    [AgentLaw("linear", 2.5), AgentLaw("saturated", 2.5, 0.6), AgentLaw("saturated", 0.4, 3.0)],
)
def test_lipschitz_laws_are_k_lipschitz(law: AgentLaw) -> None:
    rng = np.random.default_rng(7)
    worst = 0.0
    for _ in range(300):
        a = rng.normal(size=3) * rng.uniform(0.0, 1.0)
        b = a + rng.normal(size=3) * rng.choice([1e-3, 0.1, 1.0])
        ratio = np.linalg.norm(_single(law, a) - _single(law, b)) / np.linalg.norm(a - b)
        assert ratio <= law.gain * (1 + 1e-12)
        worst = max(worst, float(ratio))
    # the constant is attained (linear region), so the check is not vacuous
    assert worst > 0.5 * law.gain


@pytest.mark.parametrize(
    "law",
    [AgentLaw("linear", 1.5), AgentLaw("saturated", 1.5, 0.2), AgentLaw("sign", 2.0)],
)
def test_assumption1_properties(law: AgentLaw) -> None:
    # f(0) = 0
    assert np.all(_single(law, np.zeros(3)) == 0.0)
    # f(y)^T y = |f(y)||y| != 0 for y != 0, on tiny, moderate and large arguments
    rng = np.random.default_rng(8)
    for scale in (1e-9, 1e-3, 0.5, 3.0):
        for _ in range(20):
            y = rng.normal(size=3) * scale
            f = _single(law, y)
            nf, ny = float(np.linalg.norm(f)), float(np.linalg.norm(y))
            assert nf > 0
            assert math.isclose(float(f @ y), nf * ny, rel_tol=1e-12)
            assert_allclose(np.cross(f, y), 0.0, atol=1e-12 * nf * ny)
    assert law.lipschitz == (law.kind != "sign")


def test_lipschitz_agents_set() -> None:
    proto = Protocol.protocol1(5, lipschitz_agents=[3, 1, 3], lipschitz_kind="saturated", limit=1.0)
    assert proto.lipschitz_agents == (1, 3)
    assert [law.kind for law in proto.laws] == ["sign", "saturated", "sign", "saturated", "sign"]
    assert proto.n == 5


# ---------------------------------------------------------------- protocol 2


def ref_protocol2(graph: Graph, x: np.ndarray, gains, w=weight) -> np.ndarray:
    out = np.zeros_like(x)
    for i in range(graph.n):
        for j in graph.neighbours(i):
            out[i] += w(i, int(j)) * np.array([np.sign(x[j, c] - x[i, c]) for c in range(3)])
        out[i] *= gains[i]
    return out


@pytest.mark.parametrize("g", [1.0, 0.25])
def test_protocol2_matches_per_agent_loop(tri: Graph, g: float) -> None:
    proto = Protocol.protocol2(3, gain=g)
    rng = np.random.default_rng(9)
    for _ in range(50):
        x = rotvecs(rng, 3)
        assert_allclose(compute_rates(proto, tri, x), ref_protocol2(tri, x, [g] * 3),
                        rtol=1e-14, atol=0)
    # ties (equal components) contribute sign(0) = 0
    x = np.array([[0.1, 0.2, 0.3], [0.1, 0.5, 0.0], [0.1, 0.2, -0.4]])
    w = compute_rates(proto, tri, x)
    assert_allclose(w, ref_protocol2(tri, x, [g] * 3), rtol=1e-14, atol=0)
    assert np.all(w[:, 0] == 0.0)


def test_protocol2_per_agent_gains(tri: Graph) -> None:
    gains = (0.5, 2.0, 1.25)
    proto = Protocol(2, gains=gains)
    x = rotvecs(np.random.default_rng(10), 3)
    assert_allclose(compute_rates(proto, tri, x), ref_protocol2(tri, x, gains), rtol=1e-14)


def test_protocol2_finitely_many_values_and_zero_sum() -> None:
    rng = np.random.default_rng(11)
    g = 0.7
    graph = Graph.random_connected(7, p=0.4, seed=3)
    deg = graph.degree
    proto = Protocol.protocol2(7, gain=g)
    seen: set[tuple[int, ...]] = set()
    for _ in range(400):
        x = rotvecs(rng, 7, 1.0)
        w = compute_rates(proto, graph, x)
        m = w / g
        assert_allclose(m, np.round(m), atol=1e-12)  # integer multiples of g
        assert np.all(np.abs(m) <= deg[:, None] + 1e-12)
        ref = ref_protocol2(graph, x, [g] * 7, w=lambda i, j: 1.0)
        assert_allclose(w, ref, rtol=1e-14, atol=1e-15)
        # antisymmetry of edges: the sum over agents vanishes
        assert_allclose(w.sum(axis=0), 0.0, atol=1e-12)
        seen.update(tuple(int(v) for v in np.round(m[i])) for i in range(7))
    assert len(seen) <= int(2 * deg.max() + 1) ** 3
    assert len(seen) > 10
    # the rate bound of protocol 2 is g d_i sqrt(3)
    assert_allclose(proto.rate_bound(graph), g * deg * math.sqrt(3.0), rtol=1e-14)


def test_protocol2_zero_sum_weighted_but_not_with_unequal_gains(tri: Graph) -> None:
    x = rotvecs(np.random.default_rng(12), 3)
    w = compute_rates(Protocol.protocol2(3, gain=1.0), tri, x)
    assert_allclose(w.sum(axis=0), 0.0, atol=1e-12)
    w = compute_rates(Protocol(2, gains=(1.0, 2.0, 3.0)), tri, x)
    assert np.linalg.norm(w.sum(axis=0)) > 0.1


# ---------------------------------------------------------------- configuration errors


def _raises(field: str):
    return pytest.raises(ConfigError, match=field)


def test_config_error_is_value_error() -> None:
    assert issubclass(ConfigError, ValueError)
    with pytest.raises(ValueError):
        AgentLaw("bang-bang")


def test_unknown_law_kind() -> None:
    with _raises(r"law\.kind") as e:
        AgentLaw("bang-bang")  # type: ignore[arg-type]
    assert e.value.field == "law.kind"
    assert "bang-bang" in str(e.value)
    with _raises("lipschitz_kind"):
        Protocol.protocol1(3, lipschitz_agents=[0], lipschitz_kind="sign")


@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf, -math.inf, True])
@pytest.mark.parametrize("kind", ["sign", "linear", "saturated"])
def test_bad_gain(kind: str, bad: float) -> None:
    with _raises(r"law\.gain") as e:
        AgentLaw(kind, bad, 1.0)  # type: ignore[arg-type]
    assert e.value.field == "law.gain"


@pytest.mark.parametrize("bad", [math.inf, math.nan, 0.0, -2.0])
def test_saturated_needs_finite_positive_limit(bad: float) -> None:
    with _raises(r"law\.limit") as e:
        AgentLaw("saturated", 1.0, bad)
    assert e.value.field == "law.limit"
    with _raises(r"law\.limit"):
        Protocol.protocol1(3, lipschitz_agents=[0], lipschitz_kind="saturated", limit=bad)
    # and a saturated law is refused without any limit (the default is inf)
    with _raises(r"law\.limit"):
        AgentLaw("saturated", 1.0)


@pytest.mark.parametrize("bad", [3, -1, 7, 1.0, True])
def test_lipschitz_agent_out_of_range(bad: object) -> None:
    with _raises("lipschitz_agents") as e:
        Protocol.protocol1(3, lipschitz_agents=[0, bad])  # type: ignore[list-item]
    assert e.value.field == "lipschitz_agents"


@pytest.mark.parametrize("bad", [0.0, -0.5, math.nan, math.inf])
def test_protocol2_bad_gain(bad: float) -> None:
    with _raises(r"protocol\.gains\[0\]"):
        Protocol.protocol2(3, gain=bad)
    with _raises(r"protocol\.gains\[2\]"):
        Protocol(2, gains=(1.0, 1.0, bad))
    with _raises(r"protocol\.gains"):
        Protocol(2, gains=())


def test_protocol_other_fields() -> None:
    with _raises("protocol") as e:
        Protocol(3)  # type: ignore[arg-type]
    assert e.value.field == "protocol"
    with _raises(r"protocol\.laws"):
        Protocol(1)
    with _raises("sign_zero"):
        Protocol.protocol1(3, sign_zero="up")  # type: ignore[arg-type]
    for bad in (-1e-3, math.nan, math.inf):
        with _raises("zero_tol"):
            Protocol.protocol1(3, zero_tol=bad)


def test_validate_for_size_mismatch(tri: Graph) -> None:
    for proto in (Protocol.protocol1(4), Protocol.protocol2(2)):
        with _raises("protocol agents") as e:
            proto.validate_for(tri)
        assert e.value.field == "protocol agents"
        assert "3" in e.value.allowed
    Protocol.protocol1(3).validate_for(tri)  # the right size passes
    Protocol.protocol2(3).validate_for(tri)

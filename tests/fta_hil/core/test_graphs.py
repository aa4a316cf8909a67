"""Tests of fta_hil.core.graphs: constructors, Laplacian identities, lambda_2 and validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from fta_hil.core.graphs import GRAPH_KINDS, Graph, parse_graph
from fta_hil.errors import ConfigError, GraphError

SIZES = [*range(2, 13), 500]


def dense_lambda2(g: Graph) -> float:
    return float(np.linalg.eigvalsh(g.laplacian_dense())[1])


def edge_set(g: Graph) -> set[tuple[int, int]]:
    return {(int(i), int(j)) for i, j in g.edges}


def is_connected(g: Graph) -> bool:
    """Breadth-first search over the edge list (independent of scipy's connected_components)."""
    adj: dict[int, set[int]] = {v: set() for v in range(g.n)}
    for i, j in edge_set(g):
        adj[i].add(j)
        adj[j].add(i)
    seen = {0}
    frontier = [0]
    while frontier:
        v = frontier.pop()
        for u in adj[v] - seen:
            seen.add(u)
            frontier.append(u)
    return len(seen) == g.n


def check_invariants(g: Graph) -> None:
    """Properties every valid graph must have, checked against independent computations."""
    n, m = g.n, g.m
    assert g.edges.shape == (m, 2)
    assert g.weights.shape == (m,)
    assert np.all(g.edges[:, 0] < g.edges[:, 1])
    assert np.all((g.edges >= 0) & (g.edges < n))
    assert len(edge_set(g)) == m  # no duplicates
    keys = g.edges[:, 0] * n + g.edges[:, 1]
    assert np.all(np.diff(keys) > 0)  # sorted lexicographically
    L = g.laplacian_dense()
    assert L.shape == (n, n)
    assert_allclose(L, L.T, atol=0)
    assert_allclose(L @ np.ones(n), 0.0, atol=1e-12)
    assert_allclose(np.ones(n) @ L, 0.0, atol=1e-12)
    # L == B diag(w) B^T with the oriented incidence matrix
    B = g.incidence
    assert B.shape == (n, m)
    assert_allclose(B.sum(axis=0), 0.0, atol=0)
    assert_allclose(np.abs(B).sum(axis=0), 2.0, atol=0)
    assert_allclose(B @ np.diag(g.weights) @ B.T, L, rtol=0, atol=1e-12)
    # adjacency / degree by hand
    A = np.zeros((n, n))
    for (i, j), w in zip(g.edges, g.weights, strict=True):
        A[i, j] = A[j, i] = w
    assert_allclose(g.adjacency.toarray(), A, atol=0)
    assert_allclose(g.degree, A.sum(axis=1), rtol=1e-15)
    assert_allclose(np.diag(L), A.sum(axis=1), rtol=1e-15)
    for i in range(min(n, 20)):
        assert g.neighbours(i).tolist() == np.nonzero(A[i])[0].tolist()
    # the summation plans the protocols read, against the CSR arrays walked by hand
    rows = [i for i in range(n) for _ in g.neighbours(i)]
    assert g.csr_rows.tolist() == rows and g.csr_rows is g.csr_rows  # computed once
    order, start, counts = g.by_degree
    deg = [len(g.neighbours(i)) for i in range(n)]
    assert order.tolist() == sorted(range(n), key=lambda i: -deg[i])  # stable: ties by index
    assert start.tolist() == [int(g.adjacency.indptr[i]) for i in order]
    assert counts.tolist() == [sum(d > k for d in deg) for k in range(max(deg))]
    # positive semidefinite with a simple zero eigenvalue (connected <=> lambda2 > 0)
    ev = np.linalg.eigvalsh(L)
    assert ev[0] == pytest.approx(0.0, abs=1e-12)
    assert np.all(ev[1:] > 1e-12)
    assert is_connected(g)
    assert g.lambda2 > 0.0


# --------------------------------------------------------------------------- constructors


@pytest.mark.parametrize("n", SIZES)
def test_complete(n: int) -> None:
    g = Graph.complete(n)
    assert g.n == n
    assert g.kind == "complete"
    assert g.m == n * (n - 1) // 2
    assert_allclose(g.degree, n - 1, atol=0)
    assert edge_set(g) == {(i, j) for i in range(n) for j in range(i + 1, n)}
    assert g.lambda2 == float(n)
    assert abs(g.lambda2 - dense_lambda2(g)) <= 1e-12 * max(1.0, g.lambda2)
    if n <= 12:
        check_invariants(g)
        # spectrum {0, n (n-1 times)}
        assert_allclose(np.linalg.eigvalsh(g.laplacian_dense()), [0.0] + [n] * (n - 1), atol=1e-12)


@pytest.mark.parametrize("n", SIZES)
def test_line(n: int) -> None:
    g = Graph.line(n)
    assert g.kind == "line"
    assert g.m == n - 1
    assert edge_set(g) == {(i, i + 1) for i in range(n - 1)}
    deg = np.full(n, 2.0)
    deg[[0, -1]] = 1.0
    assert_allclose(g.degree, deg, atol=0)
    expect = 2.0 * (1.0 - math.cos(math.pi / n))
    assert g.lambda2 == pytest.approx(expect, rel=1e-13)
    assert abs(g.lambda2 - dense_lambda2(g)) <= 1e-12
    if n <= 12:
        check_invariants(g)


@pytest.mark.parametrize("n", SIZES)
def test_ring(n: int) -> None:
    g = Graph.ring(n)
    if n == 2:  # a 2-cycle would repeat the edge: it is the single edge 0-1
        assert g.m == 1
        assert g.kind == "line"
        assert g.lambda2 == pytest.approx(2.0, rel=1e-15)
    else:
        assert g.kind == "ring"
        assert g.m == n
        assert edge_set(g) == {tuple(sorted((i, (i + 1) % n))) for i in range(n)}
        assert_allclose(g.degree, 2.0, atol=0)
        assert g.lambda2 == pytest.approx(2.0 * (1.0 - math.cos(2 * math.pi / n)), rel=1e-13)
    assert abs(g.lambda2 - dense_lambda2(g)) <= 1e-12 * max(1.0, g.lambda2)
    if n <= 12:
        check_invariants(g)
    if n == 3:
        assert edge_set(g) == edge_set(Graph.complete(3))
        assert g.lambda2 == pytest.approx(3.0, rel=1e-15)


@pytest.mark.parametrize("n", SIZES)
def test_star(n: int) -> None:
    g = Graph.star(n)
    assert g.kind == "star"
    assert g.m == n - 1
    assert edge_set(g) == {(0, j) for j in range(1, n)}
    assert g.degree[0] == n - 1
    assert_allclose(g.degree[1:], 1.0, atol=0)
    assert g.lambda2 == (2.0 if n == 2 else 1.0)
    assert abs(g.lambda2 - dense_lambda2(g)) <= 1e-12
    assert g.neighbours(0).tolist() == list(range(1, n))
    if n <= 12:
        check_invariants(g)
        # spectrum {0, 1 (n-2 times), n}
        ev = np.linalg.eigvalsh(g.laplacian_dense())
        assert_allclose(ev, [0.0] + [1.0] * (n - 2) + [float(n)], atol=1e-12)


@pytest.mark.parametrize("n", [2, 3, 5, 12, 60])
@pytest.mark.parametrize("p", [0.0, 0.2, 1.0])
def test_random_connected(n: int, p: float) -> None:
    g = Graph.random_connected(n, p=p, seed=7)
    assert g.kind == "random"
    assert g.n == n
    check_invariants(g)
    assert g.lambda2 == pytest.approx(dense_lambda2(g), rel=1e-12, abs=1e-12)
    if p == 0.0:
        assert g.m == n - 1  # just the spanning tree
    if p == 1.0:
        assert g.m == n * (n - 1) // 2
        assert g.lambda2 == pytest.approx(float(n), rel=1e-12)


def test_random_connected_reproducible_and_seed_dependent() -> None:
    a = Graph.random_connected(40, p=0.1, seed=3)
    b = Graph.random_connected(40, p=0.1, seed=3)
    c = Graph.random_connected(40, p=0.1, seed=4)
    assert np.array_equal(a.edges, b.edges)
    assert a.lambda2 == b.lambda2
    assert edge_set(a) != edge_set(c)
    # the spanning tree alone differs between seeds too
    trees = {frozenset(edge_set(Graph.random_connected(30, p=0.0, seed=s))) for s in range(10)}
    assert len(trees) == 10
    # parse_graph passes the seed through
    assert edge_set(parse_graph("random:0.1", 40, seed=3)) == edge_set(a)


def test_random_connected_density_roughly_p() -> None:
    n, p = 200, 0.1
    g = Graph.random_connected(n, p=p, seed=11)
    pairs = n * (n - 1) // 2
    # tree edges plus Binomial(pairs, p) extras (minus overlaps): well within 5 sigma
    sigma = math.sqrt(pairs * p * (1 - p))
    assert abs(g.m - pairs * p) < 5 * sigma + n


def test_random_connected_sparse_sampling_branch() -> None:
    # n > 3000 samples the extra edges instead of drawing every pair
    n, p = 3001, 2e-4
    g = Graph.random_connected(n, p=p, seed=5)
    h = Graph.random_connected(n, p=p, seed=5)
    assert np.array_equal(g.edges, h.edges)
    assert is_connected(g)
    assert np.all(g.edges[:, 0] < g.edges[:, 1])
    assert len(edge_set(g)) == g.m
    extra = n * (n - 1) // 2 * p
    assert n - 1 + 0.5 * extra < g.m < n - 1 + 1.5 * extra
    assert edge_set(Graph.random_connected(n, p=p, seed=6)) != edge_set(g)


def test_random_connected_many_seeds_always_connected() -> None:
    for seed in range(40):
        g = Graph.random_connected(15, p=0.05, seed=seed)
        assert is_connected(g)
        assert g.lambda2 > 1e-9
        assert g.lambda2 == pytest.approx(dense_lambda2(g), rel=1e-10)


def test_lambda2_sparse_branch_above_dense_limit() -> None:
    """n > 2000 with no closed form uses the sparse shift-invert eigensolver."""
    n = 2500
    i = np.arange(n - 1)
    path = Graph.from_edges(n, np.stack([i, i + 1], 1))  # kind "edges": no closed form
    assert path.kind == "edges"
    assert path.lambda2 == pytest.approx(4 * math.sin(math.pi / (2 * n)) ** 2, rel=1e-8)
    j = np.arange(n)
    cyc = Graph.from_edges(n, np.stack([j, (j + 1) % n], 1), weights=np.full(n, 2.0))
    assert cyc.lambda2 == pytest.approx(2.0 * 4 * math.sin(math.pi / n) ** 2, rel=1e-8)


# --------------------------------------------------------------------------- weights


def test_weighted_edges_from_spec() -> None:
    g = parse_graph("0-1:2.5,1-2")
    assert g.n == 3
    assert g.edges.tolist() == [[0, 1], [1, 2]]
    assert g.weights.tolist() == [2.5, 1.0]
    assert_allclose(g.degree, [2.5, 3.5, 1.0], atol=0)
    L = np.array([[2.5, -2.5, 0.0], [-2.5, 3.5, -1.0], [0.0, -1.0, 1.0]])
    assert_allclose(g.laplacian_dense(), L, atol=0)
    check_invariants(g)
    # path with weights a, b: lambda2 = a + b - sqrt(a^2 - a b + b^2)
    a, b = 2.5, 1.0
    assert g.lambda2 == pytest.approx(a + b - math.sqrt(a * a - a * b + b * b), rel=1e-12)


def test_weights_follow_their_edges_when_sorted() -> None:
    g = Graph.from_edges(4, [(3, 2), (1, 0), (2, 1)], weights=[3.0, 1.0, 2.0])
    assert g.edges.tolist() == [[0, 1], [1, 2], [2, 3]]
    assert g.weights.tolist() == [1.0, 2.0, 3.0]
    check_invariants(g)


def test_weighted_named_kind_does_not_use_unit_closed_form() -> None:
    i = np.arange(6)
    g = Graph.from_edges(6, np.stack([i, (i + 1) % 6], 1), weights=np.full(6, 3.0), kind="ring")
    assert g.lambda2 == pytest.approx(3.0 * 4 * math.sin(math.pi / 6) ** 2, rel=1e-12)
    assert g.lambda2 == pytest.approx(dense_lambda2(g), rel=1e-12)


def test_parse_named_kinds() -> None:
    for spec, ctor in [("complete", Graph.complete), ("line", Graph.line),
                       ("ring", Graph.ring), ("star", Graph.star)]:
        g = parse_graph(spec, 6)
        assert g.kind == spec
        assert edge_set(g) == edge_set(ctor(6))
        assert g.lambda2 == ctor(6).lambda2
    assert parse_graph("  RING ", 5).kind == "ring"
    assert parse_graph("random", 10).kind == "random"
    assert edge_set(parse_graph("random:0", 10, seed=1)) == edge_set(
        Graph.random_connected(10, p=0.0, seed=1)
    )
    assert set(GRAPH_KINDS) >= {"complete", "line", "ring", "star", "random", "edges"}


def test_parse_edge_list_variants() -> None:
    g = parse_graph("0-1, 1-2 ,2-0,")
    assert g.n == 3
    assert edge_set(g) == {(0, 1), (1, 2), (0, 2)}
    assert g.weights.tolist() == [1.0, 1.0, 1.0]
    assert g.kind == "edges"
    g = parse_graph("0-1,1-2", n=3)
    assert g.n == 3
    assert parse_graph("1-0:0.5").weights.tolist() == [0.5]


# --------------------------------------------------------------------------- errors


def _raises(spec: str, n: int | None = None) -> GraphError:
    with pytest.raises(GraphError) as e:
        parse_graph(spec, n)
    err = e.value
    assert isinstance(err, ValueError)
    assert isinstance(err, ConfigError)
    assert str(err).startswith(err.field)
    return err


def test_graph_error_is_value_error() -> None:
    assert issubclass(GraphError, ValueError)
    assert issubclass(GraphError, ConfigError)


def test_disconnected_spec_names_components() -> None:
    err = _raises("0-1,2-3")
    assert err.field == "graph"
    msg = str(err)
    assert "2 components" in msg
    assert "{0, 1}" in msg
    assert "{2, 3}" in msg
    assert "connected" in msg
    # isolated node because n is larger than the edges reach
    err = _raises("0-1,1-2", 4)
    assert "2 components" in str(err)
    assert "{3}" in str(err)


def test_disconnected_many_components_truncated() -> None:
    edges = [(2 * k, 2 * k + 1) for k in range(6)]
    with pytest.raises(GraphError, match="6 components") as e:
        Graph.from_edges(12, edges)
    assert str(e.value).endswith("...)")


def test_self_loop() -> None:
    err = _raises("0-1,1-1")
    assert err.field == "graph.edges[1]"
    assert "self-loop" in str(err)
    with pytest.raises(GraphError, match="self-loop"):
        Graph.from_edges(3, [(0, 1), (2, 2)])


def test_duplicate_edge() -> None:
    err = _raises("0-1,1-2,2-1")
    assert err.field == "graph.edges[2]"
    assert "each edge once" in str(err)
    err = _raises("0-1,1-2,0-1:3")
    assert err.field == "graph.edges[2]"


@pytest.mark.parametrize("w", ["-2", "0", "nan", "inf", "-inf"])
def test_bad_weight(w: str) -> None:
    err = _raises(f"0-1,1-2:{w}")
    assert err.field == "graph.weights[1]"
    assert "> 0" in str(err)


def test_bad_weights_array() -> None:
    with pytest.raises(GraphError) as e:
        Graph.from_edges(3, [(0, 1), (1, 2)], weights=[1.0])
    assert e.value.field == "graph.weights"
    assert "2 values" in str(e.value)


def test_out_of_range_index() -> None:
    err = _raises("0-1,1-5", 3)
    assert err.field == "graph.edges[1]"
    assert "[0, 2]" in str(err)
    with pytest.raises(GraphError, match=r"graph\.edges\[0\]"):
        Graph.from_edges(3, [(-1, 2), (0, 1)])


@pytest.mark.parametrize(
    "spec", ["abc", "0-1,x", "0_1", "0-1-2", "0-a", "0-1:heavy", "-1-2", "0:1"]
)
def test_bad_spec_text(spec: str) -> None:
    err = _raises(spec)
    assert err.field.startswith("graph edge ")
    assert "0-1,1-2" in str(err)  # shows the accepted syntax


def test_bad_spec_text_names_item_index() -> None:
    err = _raises("0-1,1-2,zz")
    assert err.field == "graph edge 2"
    assert err.value == "zz"


def test_empty_spec() -> None:
    err = _raises("")
    assert err.field == "graph"
    err = _raises(" , ")
    assert err.field == "graph"


@pytest.mark.parametrize("kind", ["complete", "line", "ring", "star", "random"])
def test_named_kind_without_n(kind: str) -> None:
    err = _raises(kind)
    assert err.field == "agents"
    assert "needs --agents" in str(err)


@pytest.mark.parametrize("kind", ["complete", "line", "ring", "star", "random"])
@pytest.mark.parametrize("n", [1, 0, -3])
def test_named_kind_n_below_two(kind: str, n: int) -> None:
    err = _raises(kind, n)
    assert err.field == "agents"
    assert ">= 2" in str(err)


def test_edge_list_with_n_below_two() -> None:
    err = _raises("0-1", 1)
    assert err.field == "graph.n"
    assert ">= 2" in str(err)


def test_named_kind_arguments() -> None:
    err = _raises("ring:3", 4)
    assert err.field == "graph"
    assert "takes no argument" in str(err)
    err = _raises("random:often", 4)
    assert err.field == "graph"
    for p in ("1.5", "-0.1", "nan"):
        err = _raises(f"random:{p}", 4)
        assert err.field == "graph.p"
        assert "[0, 1]" in str(err)


@pytest.mark.parametrize("bad", [2.0, True, "3", None, np.float64(3.0)])
def test_constructors_reject_non_integer_n(bad: object) -> None:
    for ctor in (Graph.complete, Graph.line, Graph.ring, Graph.star, Graph.random_connected):
        with pytest.raises(GraphError) as e:
            ctor(bad)  # type: ignore[arg-type]
        assert e.value.field == "agents"
    with pytest.raises(GraphError) as e:
        Graph.from_edges(bad, [(0, 1)])  # type: ignore[arg-type]
    assert e.value.field == "graph.n"


def test_constructors_accept_numpy_integer_n() -> None:
    g = Graph.ring(np.int64(5))
    assert g.n == 5
    assert type(g.n) is int
    assert Graph.from_edges(np.int32(2), [(0, 1)]).n == 2


@pytest.mark.parametrize(
    ("edges", "field"),
    [
        ([], "graph.edges"),
        ([0, 1], "graph.edges"),
        ([(0, 1, 2)], "graph.edges"),
        ([(0.5, 1.0)], "graph.edges"),
        ([(0.0, float("nan"))], "graph.edges"),
        ([("a", "b")], "graph.edges"),
        ([(0, 1), (1, "x")], "graph.edges"),
        ([(0, 1), (1,)], "graph.edges"),
        ([(0, None)], "graph.edges"),
    ],
)
def test_from_edges_bad_edge_arrays(edges: object, field: str) -> None:
    with pytest.raises(GraphError) as e:
        Graph.from_edges(3, edges)  # type: ignore[arg-type]
    assert e.value.field == field


def test_from_edges_accepts_integral_floats() -> None:
    g = Graph.from_edges(3, [(0.0, 1.0), (1.0, 2.0)])
    assert g.edges.dtype == np.int64
    assert edge_set(g) == {(0, 1), (1, 2)}


def test_describe() -> None:
    s = Graph.ring(6).describe()
    assert s == "ring graph, n=6, m=6, lambda2=1"

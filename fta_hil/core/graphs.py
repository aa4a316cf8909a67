"""Undirected weighted communication graphs: constructors, Laplacian, lambda_2, validation.

A :class:`Graph` is immutable once built and always valid: at least two nodes, no self-loops,
no duplicate edges, finite positive weights, connected. Anything else is refused with a
:class:`~fta_hil.errors.GraphError` that says which field is wrong and why.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fta_hil.errors import GraphError

if TYPE_CHECKING:
    import scipy.sparse as sp

__all__ = ["GRAPH_KINDS", "Csr", "Graph", "parse_graph"]


class Csr(NamedTuple):
    """The symmetric weighted adjacency as plain CSR arrays, each row's columns increasing:
    row ``i`` is ``indices[indptr[i]:indptr[i+1]]`` with weights ``data[...]``. What every
    process of a fleet needs, without scipy (whose import costs a worker 0.2-0.5 s);
    :attr:`Graph.adjacency` is the same matrix as a scipy ``csr_matrix``."""

    indptr: NDArray[np.intp]
    indices: NDArray[np.intp]
    data: NDArray[np.float64]

    @property
    def nnz(self) -> int:
        return int(self.indices.size)

GRAPH_KINDS = ("complete", "line", "ring", "star", "random", "edges")
_DENSE_EIG_MAX = 2000


@dataclass(frozen=True, eq=False)
class Graph:
    """An undirected, connected, weighted graph on nodes ``0 .. n-1``.

    Attributes
    ----------
    n: number of nodes (agents).
    edges: ``(m, 2)`` int array, each unordered edge once with ``edges[k, 0] < edges[k, 1]``.
    weights: ``(m,)`` positive edge weights ``w_ij`` (the paper's ``a_ij``).
    kind: the constructor that made it (used for closed-form spectra).
    """

    n: int
    edges: NDArray[np.int64]
    weights: NDArray[np.float64]
    kind: str = "edges"

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_edges(
        cls,
        n: int,
        edges: ArrayLike,
        weights: ArrayLike | None = None,
        *,
        kind: str = "edges",
    ) -> Graph:
        """Validate and build a graph from an edge list ``[(i, j), ...]`` (0-based)."""
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
            raise GraphError("graph.n", n, "integer >= 2", "consensus needs at least two agents")
        n = int(n)
        try:
            e = np.asarray(edges)
            ef = e if np.issubdtype(e.dtype, np.integer) else e.astype(float)
        except (TypeError, ValueError):  # ragged lists, strings, None
            raise GraphError("graph.edges", edges, "a list of (i, j) integer pairs") from None
        if e.size == 0:
            raise GraphError("graph.edges", [], "at least one edge", "the graph is disconnected")
        if e.ndim != 2 or e.shape[1] != 2:
            raise GraphError("graph.edges", e.tolist(), "a list of (i, j) pairs")
        if ef is not e and (not np.all(np.isfinite(ef)) or np.any(ef != np.round(ef))):
            raise GraphError("graph.edges", e.tolist(), "integer node indices")
        e = e.astype(np.int64)
        for k, (i, j) in enumerate(e):
            if not (0 <= i < n and 0 <= j < n):
                raise GraphError(
                    f"graph.edges[{k}]", (int(i), int(j)), f"node indices in [0, {n - 1}]"
                )
            if i == j:
                raise GraphError(f"graph.edges[{k}]", (int(i), int(j)), "i != j", "no self-loops")
        e = np.sort(e, axis=1)
        if weights is None:
            w = np.ones(len(e))
        else:
            w = np.asarray(weights, dtype=np.float64).reshape(-1)
            if w.shape != (len(e),):
                raise GraphError("graph.weights", w.tolist(), f"{len(e)} values, one per edge")
            bad = ~np.isfinite(w) | (w <= 0)
            if np.any(bad):
                k = int(np.argmax(bad))
                raise GraphError(f"graph.weights[{k}]", float(w[k]), "finite and > 0")
        keys = e[:, 0] * n + e[:, 1]
        uniq, counts = np.unique(keys, return_counts=True)
        if np.any(counts > 1):
            k = int(np.nonzero(keys == uniq[np.argmax(counts > 1)])[0][1])
            raise GraphError(f"graph.edges[{k}]", tuple(int(v) for v in e[k]), "each edge once")
        order = np.argsort(keys, kind="stable")
        e, w = e[order], w[order]
        g = cls(n=n, edges=e, weights=w, kind=kind)
        ncomp, labels = _components(g.csr, n)
        if ncomp > 1:
            comps = [np.nonzero(labels == c)[0] for c in range(ncomp)]
            show = "; ".join(
                "{" + ", ".join(str(int(v)) for v in c[:8]) + (", ..." if len(c) > 8 else "") + "}"
                for c in comps[:4]
            )
            raise GraphError(
                "graph", f"{kind} graph on {n} nodes", "a connected graph",
                f"it has {ncomp} components: {show}{' ...' if ncomp > 4 else ''}",
            )
        return g

    @classmethod
    def complete(cls, n: int) -> Graph:
        """Every pair of agents connected."""
        cls._check_n(n, "complete")
        i, j = np.triu_indices(n, 1)
        return cls.from_edges(n, np.stack([i, j], 1), kind="complete")

    @classmethod
    def line(cls, n: int) -> Graph:
        """Path 0 - 1 - ... - (n-1)."""
        cls._check_n(n, "line")
        i = np.arange(n - 1)
        return cls.from_edges(n, np.stack([i, i + 1], 1), kind="line")

    @classmethod
    def ring(cls, n: int) -> Graph:
        """Cycle 0 - 1 - ... - (n-1) - 0 (for n = 2 a single edge)."""
        cls._check_n(n, "ring")
        if n == 2:
            return cls.from_edges(2, [(0, 1)], kind="line")
        i = np.arange(n)
        return cls.from_edges(n, np.stack([i, (i + 1) % n], 1), kind="ring")

    @classmethod
    def star(cls, n: int) -> Graph:
        """Node 0 is the hub, linked to every other node."""
        cls._check_n(n, "star")
        j = np.arange(1, n)
        return cls.from_edges(n, np.stack([np.zeros_like(j), j], 1), kind="star")

    @classmethod
    def random_connected(cls, n: int, *, p: float = 0.2, seed: int = 0) -> Graph:
        """A random spanning tree (uniform random attachment over a shuffled order) plus
        each other pair with probability ``p``; reproducible from ``seed``."""
        cls._check_n(n, "random")
        if not (isinstance(p, (int, float, np.floating)) and 0.0 <= p <= 1.0 and math.isfinite(p)):
            raise GraphError("graph.p", p, "a probability in [0, 1]")
        rng = np.random.default_rng(seed)
        perm = rng.permutation(n)
        parents = np.array([perm[rng.integers(0, k)] for k in range(1, n)], dtype=np.int64)
        tree = np.stack([perm[1:], parents], 1)
        edges = [tuple(sorted((int(a), int(b)))) for a, b in tree]
        if p > 0 and n > 2:
            if n <= 3000:
                iu, ju = np.triu_indices(n, 1)
                pick = rng.random(iu.size) < p
                edges += list(zip(iu[pick].tolist(), ju[pick].tolist(), strict=True))
            else:  # sparse sampling for very large graphs
                m_extra = rng.binomial(n * (n - 1) // 2, p)
                a = rng.integers(0, n, m_extra)
                b = rng.integers(0, n, m_extra)
                keep = a != b
                pairs = zip(a[keep].tolist(), b[keep].tolist(), strict=True)
                edges += [tuple(sorted(t)) for t in pairs]
        uniq = np.unique(np.asarray(edges, dtype=np.int64), axis=0)
        return cls.from_edges(n, uniq, kind="random")

    @staticmethod
    def _check_n(n: object, kind: str) -> None:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) < 2:
            raise GraphError("agents", n, "integer >= 2", f"a {kind} graph needs two or more nodes")

    # ------------------------------------------------------------------ matrices
    @property
    def m(self) -> int:
        """Number of edges."""
        return len(self.edges)

    @cached_property
    def csr(self) -> Csr:
        """Symmetric weighted adjacency ``A`` as CSR arrays (:class:`Csr`), columns increasing
        in every row; no scipy."""
        i, j = self.edges[:, 0], self.edges[:, 1]
        rows = np.concatenate([i, j])
        cols = np.concatenate([j, i])
        order = np.lexsort((cols, rows))
        indptr = np.zeros(self.n + 1, dtype=np.intp)
        np.cumsum(np.bincount(rows, minlength=self.n), out=indptr[1:])
        data = np.concatenate([self.weights, self.weights])[order]
        return Csr(indptr, cols[order].astype(np.intp), np.ascontiguousarray(data, np.float64))

    @cached_property
    def adjacency(self) -> sp.csr_matrix:
        """Symmetric weighted adjacency ``A`` (scipy CSR, ``n x n``, sorted indices): the
        arrays of :attr:`csr`."""
        import scipy.sparse as sp

        c = self.csr
        return sp.csr_matrix((c.data, c.indices, c.indptr), shape=(self.n, self.n))

    @cached_property
    def degree(self) -> NDArray[np.float64]:
        """Weighted degrees ``d_i = sum_j a_ij``."""
        c = self.csr
        return np.bincount(np.repeat(np.arange(self.n), np.diff(c.indptr)), weights=c.data,
                           minlength=self.n).astype(np.float64)

    @cached_property
    def laplacian(self) -> sp.csr_matrix:
        """Graph Laplacian ``L = diag(d) - A`` (CSR)."""
        import scipy.sparse as sp

        return (sp.diags(self.degree) - self.adjacency).tocsr()

    def laplacian_dense(self) -> NDArray[np.float64]:
        """Dense Laplacian (for small graphs and tests)."""
        L = np.zeros((self.n, self.n))
        c = self.csr
        L[self.csr_rows, c.indices] = -c.data
        L[np.arange(self.n), np.arange(self.n)] = self.degree
        return L

    @cached_property
    def incidence(self) -> NDArray[np.float64]:
        """Oriented incidence matrix ``B`` (``n x m``): +1 at the tail ``i``, -1 at the head ``j``
        of edge ``(i, j)``; ``L = B diag(w) B^T``."""
        B = np.zeros((self.n, self.m))
        k = np.arange(self.m)
        B[self.edges[:, 0], k] = 1.0
        B[self.edges[:, 1], k] = -1.0
        return B

    @cached_property
    def csr_rows(self) -> NDArray[np.intp]:
        """The agent (row) of each stored entry of :attr:`adjacency`, in CSR order: the edge
        differences ``x_j - x_i`` as the neighbour sums visit them are
        ``x[adjacency.indices] - x[csr_rows]``."""
        A = self.csr
        return np.repeat(np.arange(self.n), np.diff(A.indptr))

    @cached_property
    def by_degree(self) -> tuple[NDArray[np.intp], NDArray[np.signedinteger[Any]], NDArray[np.intp]]:
        """The plan for summing every agent's CSR row in order with ``max degree`` vector
        operations: the agents by decreasing degree (stable), where each one's row starts in
        the CSR arrays (in that order), and for each ``k`` how many agents have degree ``> k``
        (so the ``k``-th terms of all rows still going are a prefix of that order)."""
        A = self.csr
        deg = np.diff(A.indptr)
        order = np.argsort(-deg, kind="stable")
        sdeg = deg[order]
        n_above = np.searchsorted(-sdeg, -np.arange(int(sdeg[0]) if sdeg.size else 0), side="left")
        return order, A.indptr[:-1][order], n_above

    @cached_property
    def neighbour_slots(self) -> tuple[NDArray[np.intp], NDArray[np.float64]] | None:
        """Every agent's CSR row as ``max degree`` slots: ``(J, W)`` of shape ``(K, n)`` with
        ``J[k, i]``, ``W[k, i]`` the ``k``-th neighbour of ``i`` (increasing index) and its
        weight; past ``i``'s degree the slot is ``i`` itself at weight 0. Summing
        ``0.0 + W[0] (x[J[0]] - x) + W[1] (...) + ...`` is then ``K`` whole-array steps, and a
        padding term ``0 * (x_i - x_i) = +0.0`` leaves such a sum unchanged bit for bit (a sum
        started at ``+0.0`` is never ``-0.0``) when the states are finite.

        ``None`` when the slots would more than double the stored entries (very uneven
        degrees, e.g. a large star): :attr:`by_degree` is the plan then."""
        A = self.csr
        deg = np.diff(A.indptr)
        K = int(deg.max())
        if K * self.n > max(2 * A.nnz, 4096):
            return None
        rows = self.csr_rows
        k = np.arange(A.nnz) - A.indptr[:-1][rows]
        J = np.tile(np.arange(self.n, dtype=np.intp), (K, 1))
        W = np.zeros((K, self.n))
        J[k, rows] = A.indices
        W[k, rows] = A.data
        return J, W

    def neighbours(self, i: int) -> NDArray[np.int64]:
        """Neighbours ``N_i`` of node ``i`` in increasing order."""
        A = self.csr
        return np.asarray(A.indices[A.indptr[i] : A.indptr[i + 1]], dtype=np.int64)

    @cached_property
    def lambda2(self) -> float:
        """Algebraic connectivity (second-smallest Laplacian eigenvalue), > 0 when connected."""
        unit = bool(np.all(self.weights == 1.0))
        n = self.n
        if unit and self.kind == "complete":
            return float(n)
        if unit and self.kind == "ring":
            return float(4.0 * math.sin(math.pi / n) ** 2)
        if unit and self.kind == "line":
            return float(4.0 * math.sin(math.pi / (2 * n)) ** 2)
        if unit and self.kind == "star":
            return 1.0 if n > 2 else 2.0
        if n <= _DENSE_EIG_MAX:
            ev = np.linalg.eigvalsh(self.laplacian_dense())
            return float(ev[1])
        from scipy.sparse.linalg import eigsh

        vals = eigsh(self.laplacian.astype(np.float64), k=2, sigma=-1e-3, which="LM",
                     return_eigenvectors=False)
        return float(np.sort(vals)[1])

    def describe(self) -> str:
        return f"{self.kind} graph, n={self.n}, m={self.m}, lambda2={self.lambda2:.6g}"


def _components(c: Csr, n: int) -> tuple[int, NDArray[np.intp]]:
    """Connected components (count, label of each node) of the undirected CSR graph ``c``:
    a breadth-first search by whole frontiers (one numpy step per level), so a graph of
    diameter ``d`` takes ``d`` steps; beyond a few thousand levels (a long line or ring) scipy's
    ``connected_components`` does it instead."""
    labels = np.full(n, -1, dtype=np.intp)
    ncomp = 0
    deg = np.diff(c.indptr)
    for s in range(n):
        if labels[s] >= 0:
            continue
        labels[s] = ncomp
        frontier = np.array([s], dtype=np.intp)
        levels = 0
        while frontier.size:
            levels += 1
            if levels > 2000:
                from scipy.sparse import csr_matrix
                from scipy.sparse.csgraph import connected_components

                k, lab = connected_components(
                    csr_matrix((c.data, c.indices, c.indptr), shape=(n, n)), directed=False)
                return int(k), np.asarray(lab, dtype=np.intp)
            starts = c.indptr[frontier]
            counts = deg[frontier]
            if counts.sum() == 0:
                break
            idx = np.repeat(starts - np.cumsum(counts) + counts, counts) + np.arange(counts.sum())
            nb = c.indices[idx]
            nb = np.unique(nb[labels[nb] < 0])
            labels[nb] = ncomp
            frontier = nb
        ncomp += 1
    return ncomp, labels


def parse_graph(spec: str, n: int | None = None, *, seed: int = 0) -> Graph:
    """Build a graph from a command-line spec.

    ``complete`` | ``line`` | ``ring`` | ``star`` | ``random`` | ``random:P`` (needs ``n``),
    or an explicit 0-based edge list ``"0-1,1-2,2-0"`` (``n`` = largest index + 1 unless given),
    optionally weighted ``"0-1:2.5,1-2"``.
    """
    s = spec.strip().lower()
    kind, _, arg = s.partition(":")
    if kind in ("complete", "line", "ring", "star", "random"):
        if n is None:
            raise GraphError("agents", None, "an integer >= 2", f"graph '{spec}' needs --agents")
        if kind == "random":
            p = 0.2
            if arg:
                try:
                    p = float(arg)
                except ValueError:
                    raise GraphError("graph", spec, "random or random:P with P in [0, 1]") from None
            return Graph.random_connected(n, p=p, seed=seed)
        if arg:
            raise GraphError("graph", spec, f"'{kind}' takes no argument")
        ctor = {
            "complete": Graph.complete, "line": Graph.line, "ring": Graph.ring, "star": Graph.star
        }
        return ctor[kind](n)
    edges: list[tuple[int, int]] = []
    weights: list[float] = []
    for k, item in enumerate(t for t in s.replace(" ", "").split(",") if t):
        pair, _, wtxt = item.partition(":")
        a, dash, b = pair.partition("-")
        try:
            if not dash:
                raise ValueError
            edges.append((int(a), int(b)))
            weights.append(float(wtxt) if wtxt else 1.0)
        except ValueError:
            raise GraphError(
                f"graph edge {k}", item,
                "one of complete|line|ring|star|random[:P], or edges like '0-1,1-2' or '0-1:2.5'",
            ) from None
    if not edges:
        raise GraphError("graph", spec, "one of complete|line|ring|star|random[:P] or an edge list")
    nn = max(max(e) for e in edges) + 1 if n is None else n
    return Graph.from_edges(nn, edges, weights)

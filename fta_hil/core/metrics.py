"""Metrics of a fleet state: disagreement, Lyapunov function, convergence time, decay rate; and
the one statistic of a real-time run's timing samples (:func:`pooled_percentile`)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from fta_hil.core.graphs import Graph

__all__ = [
    "convergence_time",
    "disagreement_band",
    "fit_decay_rate",
    "lyapunov_v",
    "max_pairwise_disagreement",
    "pooled_label",
    "pooled_percentile",
]

Array = NDArray[np.float64]
_EXACT_MAX = 2048


def max_pairwise_disagreement(x: Array) -> float:
    """``max_{i,j} |x_i - x_j|`` (rad) of states ``x`` of shape ``(n, 3)``; exact.

    Small fleets compare every pair; large ones only the convex-hull vertices (the diameter of
    a point set is attained on its hull)."""
    n = len(x)
    if n < 2:
        return 0.0
    pts = x
    if n > _EXACT_MAX:
        from scipy.spatial import ConvexHull, QhullError

        lo, hi = x.min(axis=0), x.max(axis=0)
        if float(np.linalg.norm(hi - lo)) == 0.0:
            return 0.0
        try:
            pts = x[ConvexHull(x).vertices]
        except (QhullError, ValueError):  # flat or collinear cloud: joggled hull
            pts = x[ConvexHull(x, qhull_options="QJ").vertices]
    best = 0.0
    m = len(pts)
    chunk = max(1, 4_000_000 // max(m, 1))
    for s in range(0, m, chunk):
        d = pts[s : s + chunk, None, :] - pts[None, :, :]
        # np.sqrt(np.max(...)) without np.max's Python wrapper (the same IEEE sqrt)
        best = max(best, math.sqrt(float(np.maximum.reduce(np.einsum("ijk,ijk->ij", d, d),
                                                            axis=None))))
    return best


def disagreement_band(dt: float, gains: Sequence[float]) -> float:
    """The band (rad) a fleet's disagreement must settle in to count as converged: ``20 h g``
    for period ``dt`` = h (s) and the largest gain g (rad/s), the sign law's chattering at a fixed
    rate with room to spare (its convergence tolerance)."""
    return 20.0 * dt * max(gains)


def lyapunov_v(graph: Graph, x: Array) -> float:
    """``V = sqrt(x^T (L kron I3) x) = sqrt(sum_edges w_ij |x_i - x_j|^2)`` (rad)."""
    e = graph.edges
    d = x.take(e[:, 0], axis=0) - x.take(e[:, 1], axis=0)  # x[e[:, 0]] - x[e[:, 1]], cheaper
    return float(math.sqrt(float(np.dot(graph.weights, np.einsum("ij,ij->i", d, d)))))


def convergence_time(t: Array, disagreement: Array, tol: float) -> float | None:
    """First time after which ``disagreement <= tol`` holds at every later sample, or ``None``
    when the last sample is still above ``tol``."""
    above = np.asarray(disagreement) > tol
    if len(above) == 0 or above[-1]:
        return None
    idx = np.nonzero(above)[0]
    return float(t[0] if len(idx) == 0 else t[idx[-1] + 1])


def fit_decay_rate(t: Array, y: Array, lo: float, hi: float) -> float | None:
    """Least-squares rate ``r`` of ``y ~ exp(-r t)`` over samples with ``lo < y < hi``
    (``None`` with fewer than 10 such samples)."""
    y = np.asarray(y)
    sel = (y > lo) & (y < hi)
    if np.count_nonzero(sel) < 10:
        return None
    slope = np.polyfit(np.asarray(t)[sel], np.log(y[sel]), 1)[0]
    return float(-slope)


def pooled_percentile(samples: Array, p: float) -> float:
    """The ``p``-th percentile of timing samples (s or ms) pooled over every process of a run,
    ``np.percentile`` (linear interpolation); NaN for no sample. The summary, the result table
    and the plots of a real-time fleet all give this one (:mod:`fta_hil.fleet.timing`)."""
    return float(np.percentile(samples, p)) if samples.size else math.nan


def pooled_label(samples: int, processes: int) -> str:
    """What a :func:`pooled_percentile` is of, as the table and the plots label it."""
    return f"pooled over {samples} samples of {processes} process{'es' if processes != 1 else ''}"

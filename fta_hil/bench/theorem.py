"""``fta-hil check theorem``: Theorem 1 against many random configurations.

Each trial draws a graph (complete, line, ring, star or random connected), a size, gains, one
Lipschitz agent (or, for two agents, none or one) and initial attitudes inside the pi-ball, so
that Theorem 1 applies; it simulates until the disagreement has settled in the chattering band
and compares the measured convergence time with the bound.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np

from fta_hil.core.graphs import Graph
from fta_hil.core.protocols import LawKind, Protocol
from fta_hil.core.scenarios import random_rotvecs
from fta_hil.core.theory import assess
from fta_hil.sim.engine import SimConfig, simulate

__all__ = ["TheoremCheck", "check_theorem"]


@dataclass
class TheoremCheck:
    trials: int
    converged_within_bound: int
    ratios: list[float]
    failures: list[dict[str, object]]

    @property
    def fraction(self) -> float:
        return self.converged_within_bound / self.trials if self.trials else float("nan")

    def quantiles(self) -> dict[str, float]:
        r = np.asarray(self.ratios)
        if r.size == 0:
            return {}
        q = np.quantile(r, [0.0, 0.1, 0.5, 0.9, 1.0])
        return dict(zip(("min", "p10", "median", "p90", "max"), (float(v) for v in q), strict=True))

    def format(self) -> str:
        q = self.quantiles()
        lines = [
            f"trials                     {self.trials}",
            f"converged within bound     {self.converged_within_bound} "
            f"({100 * self.fraction:.1f} %)",
        ]
        if q:
            lines.append(
                "T / bound                  "
                + "  ".join(f"{k} {v:.3g}" for k, v in q.items())
            )
            lines.append(f"bound / T (looseness)      median {1 / q['median']:.3g}x, "
                         f"min {1 / q['max']:.3g}x")
        for f in self.failures[:5]:
            lines.append(f"FAILED trial {f}")
        return "\n".join(lines)


def _trial(rng: np.random.Generator, max_n: int) -> tuple[Graph, Protocol, np.ndarray]:
    n = int(rng.integers(2, max_n + 1))
    kind = str(rng.choice(["complete", "line", "ring", "star", "random"]))
    if kind == "random":
        g = Graph.random_connected(n, p=float(rng.uniform(0.1, 0.6)), seed=int(rng.integers(2**31)))
    else:
        g = {"complete": Graph.complete, "line": Graph.line, "ring": Graph.ring, "star": Graph.star}[
            kind
        ](n)
    n_lip = int(rng.integers(0, 2)) if n == 2 else 1
    lip = [int(rng.integers(0, n))] if n_lip else []
    lkind: LawKind = "linear" if rng.random() < 0.5 else "saturated"
    gain = float(rng.uniform(0.5, 2.0))
    p = Protocol.protocol1(
        n, lipschitz_agents=lip, gain=gain, lipschitz_kind=lkind,
        lipschitz_gain=float(rng.uniform(0.3, 3.0)), limit=float(rng.uniform(0.5, 3.0)),
    )
    x0 = random_rotvecs(n, float(rng.uniform(0.2, 0.95)) * math.pi, rng)
    return g, p, x0


def check_theorem(
    trials: int = 1000,
    *,
    seed: int = 0,
    max_agents: int = 10,
    dt: float = 1e-3,
    engine: Literal["numpy", "numba"] = "numba",
    progress: Callable[[float], None] | None = None,
) -> TheoremCheck:
    """Run ``trials`` random configurations where Theorem 1 holds; count those that converge
    (enter and stay in the chattering band) no later than the theorem's bound."""
    rng = np.random.default_rng(seed)
    ok = 0
    ratios: list[float] = []
    failures: list[dict[str, object]] = []
    for k in range(trials):
        g, p, x0 = _trial(rng, max_agents)
        v = assess(g, p, x0)
        assert v.theorem1 and v.bound is not None
        cfg = SimConfig(dt=dt, duration=v.bound + 1.0, settle=0.5, record_every=5,
                        record_states=False, engine=engine)
        r = simulate(g, p, x0, cfg)
        T = r.convergence_time
        if T is not None and T <= v.bound and r.left_ball is None:
            ok += 1
            ratios.append(T / v.bound)
        else:
            failures.append({"trial": k, "n": g.n, "graph": g.kind, "bound": v.bound, "T": T})
        if progress is not None:
            progress((k + 1) / trials)
    return TheoremCheck(trials, ok, ratios, failures)

"""What a sign law does at a fixed period, and what the remedies and quantisers cost.

``discretisation_table`` runs Example 2 (line 1-2-3, agent 1 linear, agents 2-3 sign, g = 1
rad/s) with its initial states moved so the fleet agrees near a chosen consensus attitude, for
each control period ``h`` and discretisation, and reports:

* the residual: the largest pairwise disagreement over the last second (rad);
* ``T(10gh)``: when the disagreement enters and stays below ``10 g h`` (the approach, which all
  discretisations share since they all run the paper's law far from consensus);
* ``T(1e-9)``: when it enters and stays below 1e-9 rad (``None``: never);
* for the implicit step the target ``T(1e-9) <= T(10gh) + 60 h``.

``quantiser_table`` gives the residual floor of each actuator quantiser (int16 counts, coarse
levels, float32) under the plain and implicit discretisations.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from fta_hil.core.graphs import Graph
from fta_hil.core.metrics import convergence_time
from fta_hil.core.protocols import Actuator, DiscKind, Discretisation, Protocol
from fta_hil.progress import track
from fta_hil.sim.engine import SimConfig, simulate

__all__ = [
    "DiscRow",
    "QuantRow",
    "discretisation_table",
    "example2_states",
    "format_disc",
    "format_quant",
    "quantiser_table",
]

_EX2 = np.array([[1.0, -0.5, 0.8], [-0.9, 1.2, 0.3], [0.2, 0.4, -1.9]])
_AXIS = np.array([0.48, -0.6, 0.64])


def example2_states(consensus: float | None, seed: int = 1) -> NDArray[np.float64]:
    """Example 2's initial states (``None``), or three states within 0.25 rad of a point at
    angle ``consensus`` (rad) on a fixed axis, so the fleet agrees near that attitude."""
    if consensus is None:
        return _EX2.copy()
    rng = np.random.default_rng(seed)
    off = rng.normal(size=(3, 3))
    off *= 0.25 / np.linalg.norm(off, axis=1, keepdims=True)
    return np.asarray(consensus * _AXIS / np.linalg.norm(_AXIS) + off)


@dataclass(frozen=True)
class DiscRow:
    h: float
    consensus: float  # measured final consensus angle |mean x| (rad)
    kind: str
    residual: float
    t_10gh: float | None
    t_1e9: float | None

    @property
    def meets_target(self) -> bool:
        """The implicit step's target: residual <= 1e-12 and T(1e-9) <= T(10gh) + 60 h."""
        return (
            self.residual <= 1e-12
            and self.t_10gh is not None
            and self.t_1e9 is not None
            and self.t_1e9 <= self.t_10gh + 60 * self.h + 1e-9
        )


def _run(x0: NDArray[np.float64], proto: Protocol, h: float, duration: float) -> tuple[
        NDArray[np.float64], NDArray[np.float64], float]:
    r = simulate(Graph.line(3), proto, x0, SimConfig(dt=h, duration=duration, tol=1e-9,
                                                      record_states=False))
    return r.t, r.disagreement, float(np.linalg.norm(r.mean[-1]))


def discretisation_table(
    periods: Sequence[float] = (1e-2, 3e-3, 1e-3),
    consensus: Sequence[float | None] = (None, 1.0, 2.0, 2.6, 2.9),
    kinds: Sequence[DiscKind] = ("plain", "boundary", "implicit"),
    *,
    duration: float = 8.0,
    bl_width_gh: float = 10.0,
) -> list[DiscRow]:
    """Rows for every (period, consensus attitude, discretisation); boundary-layer width is
    ``bl_width_gh * g * h``."""
    base = Protocol.protocol1(3, lipschitz_agents=[0])
    rows = []
    for c in track(consensus, "bench discrete: attitudes"):
        x0 = example2_states(c)
        for h in periods:
            for kind in kinds:
                p = base.with_discretisation(Discretisation(kind, width=bl_width_gh * h))
                t, dis, cons = _run(x0, p, h, duration)
                tail = dis[t >= t[-1] - 1.0]
                rows.append(DiscRow(h, cons, kind, float(np.max(tail)),
                                    convergence_time(t, dis, 10 * h),
                                    convergence_time(t, dis, 1e-9)))
    return rows


@dataclass(frozen=True)
class QuantRow:
    quantiser: str
    resolution: float  # rad/s per count / level (0 for none), or float32 relative epsilon
    kind: str
    h: float
    residual: float


def quantiser_table(
    h: float = 1e-3, rate_max: float = 2.0, duration: float = 6.0,
    levels: Sequence[int] = (7, 15, 255),
) -> list[QuantRow]:
    """Residual disagreement (rad, max over the last second) of Example 2 for each quantiser."""
    base = Protocol.protocol1(3, lipschitz_agents=[0])
    acts: list[tuple[str, float, Actuator]] = [
        ("none", 0.0, Actuator()),
        ("float32", float(np.finfo(np.float32).eps), Actuator(quantiser="float32")),
        ("int16", rate_max / 32767, Actuator(rate_max=rate_max, quantiser="int16")),
    ]
    for L in levels:
        acts.append((f"levels({L})", rate_max / ((L - 1) // 2),
                     Actuator(rate_max=rate_max, quantiser="levels", levels=L)))
    rows = []
    x0 = example2_states(None)
    for name, res, act in acts:
        for kind in ("plain", "implicit"):
            p = base.with_discretisation(Discretisation(kind)).with_actuator(act)
            t, dis, _ = _run(x0, p, h, duration)
            rows.append(QuantRow(name, res, kind, h, float(np.max(dis[t >= t[-1] - 1.0]))))
    return rows


def _fmt(v: float | None) -> str:
    return "never" if v is None else f"{v:.3f}"


def format_disc(rows: Sequence[DiscRow]) -> str:
    lines = [f"{'h [s]':>7} {'cons [rad]':>10} {'law':>9} {'residual':>10} {'T(10gh)':>8} "
             f"{'T(1e-9)':>8}  target"]
    for r in rows:
        tgt = ("met" if r.meets_target else "MISSED") if r.kind == "implicit" else ""
        lines.append(f"{r.h:7.0e} {r.consensus:10.3f} {r.kind:>9} {r.residual:10.2e} "
                     f"{_fmt(r.t_10gh):>8} {_fmt(r.t_1e9):>8}  {tgt}")
    return "\n".join(lines)


def format_quant(rows: Sequence[QuantRow]) -> str:
    lines = [f"{'quantiser':>12} {'resolution':>11} {'law':>9} {'residual [rad]':>14} "
             f"{'residual/(res*h)':>16} {'residual/(g*h)':>14}"]
    for r in rows:
        ratio = r.residual / (r.resolution * r.h) if r.resolution and "float" not in r.quantiser \
            else math.nan
        lines.append(f"{r.quantiser:>12} {r.resolution:11.3e} {r.kind:>9} {r.residual:14.3e} "
                     f"{ratio:16.3g} {r.residual / r.h:14.3g}")
    return "\n".join(lines)

"""PNG plots of a run (matplotlib, headless Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure

from .sim import SimResult
from .theory import Verdict

__all__ = ["write_plots"]


def write_plots(result: SimResult, verdict: Verdict, out: Path, *, title: str = "") -> list[Path]:
    """Write ``norms.png``, ``disagreement.png``, ``lyapunov.png`` and (with states) ``rates.png``
    into ``out``; return their paths."""
    out.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    t = result.t
    T = result.convergence_time

    fig, ax = plt.subplots(figsize=(7, 4))
    if result.x is not None:
        norms = np.linalg.norm(result.x, axis=2)
        for i in range(norms.shape[1]):
            ax.plot(t, norms[:, i], lw=1, label=f"agent {i + 1}" if norms.shape[1] <= 10 else None)
        if norms.shape[1] <= 10:
            ax.legend(loc="best", fontsize=8)
    else:
        ax.plot(t, result.max_norm, lw=1.2, label="max_i |x_i|")
        ax.legend(loc="best", fontsize=8)
    ax.axhline(np.pi, color="k", ls=":", lw=1)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("|x_i| [rad]")
    ax.set_title(f"{title}: attitude angle per agent")
    paths.append(_save(fig, out / "norms.png"))

    fig, ax = plt.subplots(figsize=(7, 4))
    ax.semilogy(t, np.maximum(result.disagreement, 1e-300), lw=1.2, label="max_ij |x_i - x_j|")
    ax.axhline(result.tol, color="tab:gray", ls="--", lw=1, label=f"tol {result.tol:.2g} rad")
    if T is not None:
        ax.axvline(T, color="tab:green", lw=1, label=f"measured T {T:.3g} s")
    if verdict.bound is not None:
        ax.axvline(verdict.bound, color="tab:red", lw=1, ls="--", label=f"bound {verdict.bound:.3g} s")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("disagreement [rad]")
    ax.set_title(f"{title}: disagreement")
    ax.legend(loc="best", fontsize=8)
    paths.append(_save(fig, out / "disagreement.png"))

    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(t, result.V, lw=1.2, label="V = sqrt(x^T (L kron I) x)")
    if verdict.bound is not None and verdict.c1 is not None and verdict.kappa and verdict.gain:
        slope = verdict.kappa * verdict.gain * verdict.c1 * np.sqrt(verdict.lambda2)
        tb = np.array([0.0, verdict.bound])
        ax.plot(tb, verdict.V0 - slope * tb, "r--", lw=1, label="guaranteed V(0) - rate t")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("V [rad]")
    ax.set_title(f"{title}: Lyapunov function and Theorem 1 bound")
    ax.legend(loc="best", fontsize=8)
    ax.set_ylim(bottom=0)
    paths.append(_save(fig, out / "lyapunov.png"))

    if result.omega is not None:
        fig, ax = plt.subplots(figsize=(7, 4))
        n = result.omega.shape[1]
        for i in range(min(n, 6)):
            ax.plot(t, result.omega[:, i, 0], lw=0.6, label=f"agent {i + 1} omega_x")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("body rate [rad/s]")
        ax.set_title(f"{title}: rate commands (x axis)")
        ax.legend(loc="best", fontsize=8)
        paths.append(_save(fig, out / "rates.png"))
    return paths


def _save(fig: Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_fleet_plots(res: object, out: Path) -> list[Path]:
    """``fleet_norms.png`` and ``fleet_disagreement.png`` of a fleet run."""
    from . import so3
    from .metrics import max_pairwise_disagreement

    q = res.q  # type: ignore[attr-defined]
    dt = res.spec.dt  # type: ignore[attr-defined]
    x = so3.quat_log(q, libm=True)
    t = np.arange(len(x)) * dt
    paths = []
    fig, ax = plt.subplots(figsize=(7, 4))
    norms = np.linalg.norm(x, axis=2)
    for i in range(min(norms.shape[1], 12)):
        ax.plot(t, norms[:, i], lw=1, label=f"vehicle {i + 1}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("|x_i| [rad]")
    ax.set_title("fleet: attitude angle per vehicle")
    ax.legend(loc="best", fontsize=8)
    paths.append(_save(fig, out / "fleet_norms.png"))
    fig, ax = plt.subplots(figsize=(7, 4))
    dis = np.array([max_pairwise_disagreement(xk) for xk in x])
    ax.semilogy(t, np.maximum(dis, 1e-17), lw=1.2)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("max_ij |x_i - x_j| [rad]")
    ax.set_title("fleet: disagreement")
    paths.append(_save(fig, out / "fleet_disagreement.png"))
    return paths

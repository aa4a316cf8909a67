"""PNG plots of a run (matplotlib, headless Agg backend)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure
from numpy.typing import NDArray

from fta_hil.core.theory import Verdict
from fta_hil.sim.engine import SimResult

__all__ = ["ZOOM_S", "PlotPaths", "save_png", "write_fleet_plots", "write_plots"]

Array = NDArray[np.float64]

#: width (s) of the zoomed panel of the rate plots
ZOOM_S = 0.2


class PlotPaths(list[Path]):
    """The PNGs written (a list of paths), and in ``data`` the numbers each plot used (sample
    counts, histogram counts, bound), so a caller or a test can check what is drawn."""

    def __init__(self) -> None:
        super().__init__()
        self.data: dict[str, Any] = {}


def write_plots(result: SimResult, verdict: Verdict, out: Path, *, title: str = "") -> PlotPaths:
    """Write ``norms.png`` (per-agent angle), ``disagreement.png`` (log scale, with the band,
    the measured T and the bound), ``lyapunov.png`` (V and the straight line Theorem 1
    guarantees it stays under) and, with states, ``rates.png`` (commands, and the last
    ``ZOOM_S`` s as held steps) into ``out``; return their paths, with ``.data`` the numbers
    plotted."""
    out.mkdir(parents=True, exist_ok=True)
    paths = PlotPaths()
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
        paths.append(_rates_figure(t, result.omega, out / "rates.png", title=title,
                                   data=paths.data))
    paths.data.update(
        samples=len(t), agents=int(result.x.shape[1]) if result.x is not None else None,
        convergence_time=T, bound=verdict.bound, tol=result.tol,
    )
    return paths


def _rates_figure(t: Array, omega: Array, path: Path, *, title: str, data: dict[str, Any],
                  zoom: float = ZOOM_S, label: str = "agent") -> Path:
    """Body-rate commands, x axis, of up to 6 agents: the whole run, and below it the last
    ``zoom`` seconds as held steps, where the sign law's chattering (a switch every period) and
    the command quantisation (a few distinct levels) are visible."""
    n = omega.shape[1]
    t = t[: len(omega)]
    shown = min(n, 6)
    fig, (ax, az) = plt.subplots(2, 1, figsize=(7, 6))
    for i in range(shown):
        ax.plot(t, omega[:, i, 0], lw=0.6, label=f"{label} {i + 1}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("omega_x [rad/s]")
    ax.set_title(f"{title}: rate commands (x axis)")
    ax.legend(loc="best", fontsize=8)
    t_end = float(t[-1]) if len(t) else 0.0
    sel = t >= t_end - zoom
    levels = []
    for i in range(shown):
        az.step(t[sel], omega[sel, i, 0], where="post", lw=0.8, label=f"{label} {i + 1}")
        levels.append(len(np.unique(omega[sel, i, 0])))
    az.set_xlabel("t [s]")
    az.set_ylabel("omega_x [rad/s]")
    # sign flips per agent in the window: a chattering law switches nearly every period
    flips = [int(np.count_nonzero(np.diff(np.sign(omega[sel, i, 0])) != 0)) for i in range(shown)]
    az.set_title(f"last {zoom:g} s as held: {max(flips, default=0)} sign flips, "
                 f"{max(levels, default=0)} distinct values (most of any agent)")
    data.update(rates_agents_shown=shown, rates_zoom_s=zoom, rates_zoom_samples=int(sel.sum()),
                rates_zoom_distinct_values=levels, rates_zoom_sign_flips=flips)
    return _save(fig, path)


def save_png(fig: Figure, path: Path, *, dpi: int = 110) -> Path:
    """Lay ``fig`` out tightly, write it to ``path`` as a PNG at ``dpi`` and close it."""
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


_save = save_png


def write_fleet_plots(res: Any, out: Path) -> PlotPaths:
    """The plots of a fleet run (a :class:`fta_hil.fleet.launch.FleetResult`): ``fleet_norms.png``,
    ``fleet_disagreement.png`` (log), ``fleet_lyapunov.png`` (V with Theorem 1's guaranteed
    line), ``fleet_rates.png`` (the rates each plant applied, with the last ``ZOOM_S`` s held)
    and, for a real-time run, ``fleet_latency.png`` (histogram of every attitude -> command
    latency sample) and ``fleet_jitter.png`` (histogram of every tick's start jitter). Returns
    the paths with ``.data`` the numbers plotted (e.g. ``latency_hist_total``, the samples the
    histogram counts, equal to ``latency_samples``)."""
    from fta_hil.core import so3

    out.mkdir(parents=True, exist_ok=True)
    spec = res.spec
    dt = spec.dt
    x = so3.quat_log(res.q, libm=True)
    t = np.arange(len(x)) * dt
    paths = PlotPaths()
    paths.append(_fleet_norms(t, x, out / "fleet_norms.png"))
    summary = res.summary
    T = summary.get("convergence_time")
    bound = summary.get("theory", {}).get("bound")
    paths.append(_fleet_disagreement(t, x, summary, out / "fleet_disagreement.png"))
    path, V0 = _fleet_lyapunov(t, x, spec, out / "fleet_lyapunov.png", paths.data)
    paths.append(path)
    paths.data.update(samples=len(t), agents=int(x.shape[1]), bound=bound, convergence_time=T,
                      V0=V0)
    omega = np.asarray(res.omega)
    if omega.size:
        paths.append(_rates_figure(t, omega, out / "fleet_rates.png", title="fleet",
                                   data=paths.data, label="vehicle"))
    if spec.mode == "realtime":
        lat = np.asarray(getattr(res, "latency", np.zeros(0)), dtype=np.float64) * 1e3
        jit = np.asarray(getattr(res, "jitter", np.zeros(0)), dtype=np.float64) * 1e3
        procs = int((summary.get("realtime") or {}).get("processes", 1))
        for name, vals, what in (("latency", lat, "attitude sent -> its rate command received"),
                                 ("jitter", jit, "tick start - scheduled start")):
            paths.append(_fleet_histogram(name, vals, what, dt, out / f"fleet_{name}.png",
                                          paths.data, processes=procs))
    return paths


def _fleet_norms(t: Array, x: Array, path: Path) -> Path:
    """Each vehicle's attitude angle ``|x_i|`` (the first 12 vehicles), and pi."""
    fig, ax = plt.subplots(figsize=(7, 4))
    norms = np.linalg.norm(x, axis=2)
    for i in range(min(norms.shape[1], 12)):
        ax.plot(t, norms[:, i], lw=1, label=f"vehicle {i + 1}")
    ax.axhline(np.pi, color="k", ls=":", lw=1)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("|x_i| [rad]")
    ax.set_title("fleet: attitude angle per vehicle")
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path)


def _fleet_disagreement(t: Array, x: Array, summary: dict[str, Any], path: Path) -> Path:
    """The largest pairwise disagreement (log), with the summary's tolerance, measured
    convergence time and bound."""
    from fta_hil.core.metrics import max_pairwise_disagreement

    T = summary.get("convergence_time")
    bound = summary.get("theory", {}).get("bound")
    fig, ax = plt.subplots(figsize=(7, 4))
    dis = np.array([max_pairwise_disagreement(xk) for xk in x])
    ax.semilogy(t, np.maximum(dis, 1e-17), lw=1.2, label="max_ij |x_i - x_j|")
    if summary.get("tol"):
        ax.axhline(summary["tol"], color="tab:gray", ls="--", lw=1, label=f"tol {summary['tol']:.2g} rad")
    if T is not None:
        ax.axvline(T, color="tab:green", lw=1, label=f"measured T {T:.3g} s")
    if bound is not None:
        ax.axvline(bound, color="tab:red", lw=1, ls="--", label=f"bound {bound:.3g} s")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("disagreement [rad]")
    ax.set_title("fleet: disagreement")
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path)


def _fleet_lyapunov(t: Array, x: Array, spec: Any, path: Path, data: dict[str, Any]
                    ) -> tuple[Path, float]:
    """``V`` over the run and the straight line Theorem 1 guarantees it stays under (its
    slope into ``data["lyapunov_slope"]``), saved to ``path``; return the path and ``V(0)``."""
    from fta_hil.core.metrics import lyapunov_v

    g = spec.graph()
    V = np.array([lyapunov_v(g, xk) for xk in x])
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(t, V, lw=1.2, label="V = sqrt(x^T (L kron I) x)")
    verdict = _fleet_verdict(spec)
    if verdict is not None and verdict.bound is not None and verdict.c1 and verdict.kappa \
            and verdict.gain:
        slope = verdict.kappa * verdict.gain * verdict.c1 * np.sqrt(verdict.lambda2)
        tb = np.array([0.0, verdict.bound])
        ax.plot(tb, verdict.V0 - slope * tb, "r--", lw=1, label="guaranteed V(0) - rate t")
        data["lyapunov_slope"] = float(slope)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("V [rad]")
    ax.set_title("fleet: Lyapunov function and Theorem 1 bound")
    ax.legend(loc="best", fontsize=8)
    ax.set_ylim(bottom=0)
    return _save(fig, path), float(V[0])


def _fleet_histogram(name: str, vals: Array, what: str, dt: float, path: Path,
                     data: dict[str, Any], processes: int = 1) -> Path:
    """Histogram of a real-time run's ``name`` samples (ms; every process's, pooled as in
    ``timing.npz``) with their p50 and p99, the summary's; its counts into ``data``
    (``{name}_samples``, ``_hist_total``, ``_hist_bins``, ``_p50_ms``, ``_p99_ms``)."""
    from fta_hil.core.metrics import pooled_label, pooled_percentile

    fig, ax = plt.subplots(figsize=(7, 4))
    finite = vals[np.isfinite(vals)]
    pooled = pooled_label(int(finite.size), processes)
    if finite.size:
        counts, edges, _ = ax.hist(finite, bins=min(60, max(5, finite.size // 5)),
                                   color="tab:blue" if name == "latency" else "tab:orange")
        p50, p99 = pooled_percentile(finite, 50), pooled_percentile(finite, 99)
        ax.axvline(p50, color="k", lw=1, label=f"p50 {p50:.3f} ms")
        ax.axvline(p99, color="tab:red", lw=1, ls="--", label=f"p99 {p99:.3f} ms ({pooled})")
        ax.legend(loc="best", fontsize=8)
        data.update({f"{name}_p50_ms": float(p50), f"{name}_p99_ms": float(p99)})
    else:
        counts, edges = np.zeros(0), np.zeros(0)
        ax.text(0.5, 0.5, "no samples", ha="center", transform=ax.transAxes)
    ax.set_xlabel(f"{name} [ms]: {what}")
    ax.set_ylabel("samples")
    ax.set_title(f"fleet, real time at {1 / dt:g} Hz: {name}, {pooled}")
    data.update({f"{name}_samples": int(vals.size), f"{name}_hist_total": int(np.sum(counts)),
                 f"{name}_hist_bins": int(max(0, len(edges) - 1))})
    return _save(fig, path)


def _fleet_verdict(spec: Any) -> Verdict | None:
    """What the theory says about the fleet's configuration (as its summary does)."""
    from fta_hil.core.protocols import Protocol
    from fta_hil.core.theory import assess

    proto = Protocol.of_firmware(spec.params)
    try:
        return assess(spec.graph(), proto, np.asarray(spec.x0))
    except ValueError:
        return None

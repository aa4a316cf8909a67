"""``fta-hil bench robust``: how far the paper's finite-time consensus survives a real loop.

Every case is one run of the in-process reference fleet (:func:`fta_hil.fleet.launch.
reference_fleet`: the firmware controllers, MAVLink's float32 wire, the plants and the
measurement model), which a lockstep fleet of the same spec equals bit for bit, so no sockets
are needed. The sweep (docs/robustness.md):

- **laws** (:data:`LAWS`): protocol 1 with one linear agent (agent 0) and the others on the
  sign law, discretised ``plain`` (the paper's law held over the period), ``boundary`` (a
  boundary layer of width 10 g h, as ``bench discrete``), ``tuned`` (a boundary layer as wide
  as the loop's delay needs, :func:`tuned_width`) or ``implicit`` (the SO(3) step); every agent
  ``linear`` (k = g, only asymptotic); ``protocol2`` (the component-wise sign, gain g an edge);
- **plants**: kinematic, and the rigid quadrotor (PX4 SITL's iris) with its rate loop's
  MC_*RATE_K at :data:`RATE_K` (three closed-loop bandwidths, :func:`loop_bandwidths`);
- **noise**: none, or the attitude and gyro noise of ``paper-global-noisy`` (:data:`NOISE`);
- **delay**: 0, 1, 3 and 10 control periods from sensor to controller;
- **fleets**: the paper's Example 2 (line 1-2-3) and a ring of 10, both from initial attitudes
  in Theorem 2's region (so every law's theorem applies), at g = 1 rad/s, h = 10 ms, 8 s.

Metrics of one run (``D(t) = max_ij angle(R_i^T R_j)``, the geodesic disagreement of the true
attitudes, rad):

- ``T``: the first time after which ``D`` stays below :data:`SETTLED_RAD` to the end; None
  (never) unless that holds over the whole last :data:`TAIL_S` s at least;
- ``band``: the largest ``D`` over the last :data:`TAIL_S` s;
- ``chatter``: the RMS over the last :data:`TAIL_S` s, every agent and tick, of the rate
  command's tick-to-tick change ``|w_cmd(k) - w_cmd(k-1)|`` (rad/s);
- ``variation``: ``sum_k |w_cmd(k) - w_cmd(k-1)|`` over the whole run, the mean per agent
  (rad/s): the command's total variation, the effort it asks of any actuator;
- ``impulse``: on the rigid plant, ``integral |tau| dt`` over the run, the mean per agent
  (N m s; :attr:`fta_hil.fleet.plant.RigidPlant.impulse`).

A second sweep fits the band's scaling law ``band ~ c g (h + d h)`` over gains, periods and
delays (:func:`fit_scaling`), on the kinematic Example 2 without noise.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge.mavlink.px4_params import RateParams
from fta_hil.core.graphs import Graph
from fta_hil.core.metrics import convergence_time
from fta_hil.core.protocols import Discretisation, Protocol
from fta_hil.core.rigid import PRESETS, rigid_model
from fta_hil.core.scenarios import NOISY_SENSOR, Scenario
from fta_hil.core.sensing import SensorModel
from fta_hil.errors import ConfigError, check_writable
from fta_hil.fleet.plant import RigidPlant

__all__ = ["LAWS", "Case", "disagreement", "fit_scaling", "loop_bandwidths", "run_bench_robust",
           "run_case", "scaling_x", "tuned_width"]

Array = NDArray[np.float64]

#: the control period (s) and the sign gain g (rad/s; the linear agents' k, 1/s) of the sweep
DT = 0.01
GAIN = 1.0
#: every run's length and the window its band and chattering are measured over (s)
DURATION_S = 8.0
TAIL_S = 2.0
#: the disagreement the convergence time is read at (rad), as ``bench sensors``
SETTLED_RAD = 0.1
#: the rate loop's stiffness of the rigid cases: MC_ROLLRATE_K = MC_PITCHRATE_K = MC_YAWRATE_K
RATE_K = (0.5, 1.0, 3.0)
DELAYS = (0, 1, 3, 10)
#: the band the printed gain budget is for (rad)
BAND_BUDGET_RAD = 0.05
#: the realistic noise level: ``paper-global-noisy``'s attitude and gyro noise, without its delay
NOISE = replace(NOISY_SENSOR, delay=0)
#: law name -> what it is (the table's rows, in order)
LAWS: dict[str, str] = {
    "sign": "protocol 1, sign agents plain (the paper's law held over h)",
    "boundary": "protocol 1, sign agents in a boundary layer of width 10 g h",
    "tuned": "protocol 1, boundary layer as wide as the delay needs (tuned_width)",
    "implicit": "protocol 1, sign agents on the implicit SO(3) step",
    "linear": "every agent linear, k = g (Lipschitz: asymptotic only)",
    "protocol2": "protocol 2, component-wise sign, g per edge",
}
GRAPHS = ("example2", "ring10")
PRESET = "quadrotor"
_AXES = ("ROLL", "PITCH", "YAW")
#: the scaling sweep: laws, gains (rad/s), periods (s), delays (ticks)
SCALING_LAWS = ("sign", "implicit", "protocol2")
SCALING_GAINS = (0.5, 1.0, 2.0)
SCALING_PERIODS = (0.005, 0.01, 0.02)
_EX2 = np.array([[1.0, -0.5, 0.8], [-0.9, 1.2, 0.3], [0.2, 0.4, -1.9]])


@dataclass(frozen=True)
class Case:
    """One run: fleet, law, plant (``rate_k`` None: kinematic), noise on or off, delay (ticks),
    gain g (rad/s), period h (s), length (s)."""

    graph: str
    law: str
    rate_k: float | None
    noise: bool
    delay: int
    gain: float = GAIN
    dt: float = DT
    duration: float = DURATION_S

    def __post_init__(self) -> None:
        if self.graph not in GRAPHS:
            raise ConfigError("graph", self.graph, " | ".join(GRAPHS))
        if self.law not in LAWS:
            raise ConfigError("law", self.law, " | ".join(LAWS))
        if self.rate_k is not None and not 0.01 <= self.rate_k <= 100.0:
            raise ConfigError("rate_k", self.rate_k, "None (kinematic) or 0.01 .. 100 "
                              "(MC_*RATE_K's range)")
        if not (isinstance(self.delay, int) and 0 <= self.delay < round(self.duration / self.dt)):
            raise ConfigError("delay", self.delay, "0 .. the run's ticks - 1")

    @property
    def plant(self) -> str:
        return "kinematic" if self.rate_k is None else f"rigid K={self.rate_k:g}"


def fleet(name: str) -> tuple[Graph, Array]:
    """The graph and initial rotation vectors (rad) of ``example2`` (the paper's: line 1-2-3,
    ``sum |x_i|^2 = 8.0 < pi^2``) or ``ring10`` (a ring of 10, seeded normals scaled to
    ``sum |x_i|^2 = 0.8 pi^2``, Theorem 2's region as ``protocol2-local``)."""
    if name == "example2":
        return Graph.line(3), _EX2.copy()
    rng = np.random.default_rng(0)
    x = rng.normal(size=(10, 3))
    x *= math.sqrt(0.8) * math.pi / math.sqrt(float(np.sum(x**2)))
    return Graph.ring(10), np.asarray(x)


def loop_bandwidths(rate_k: float) -> tuple[float, float, float]:
    """The rate loop's closed-loop bandwidth per axis (rad/s) of the quadrotor preset with
    PX4's default gains and MC_*RATE_K = ``rate_k``: per axis, with the torque ``torque_limit
    K (P (sp - w) - D dw/dt)`` (PX4's D acts on the measured rate; its 30 Hz low-pass and the I
    term neglected), ``(J + K D torque_limit) dw/dt = K P torque_limit (sp - w)``, a first-order
    loop with its pole at ``K P torque_limit / (J + K D torque_limit)``
    (:func:`measured_bandwidths` checks it on the plant)."""
    pre = PRESETS[PRESET]
    rp = RateParams()
    return tuple(rate_k * rp.get(f"MC_{a}RATE_P") * pre.torque_limit[i]
                 / (pre.inertia[i] + rate_k * rp.get(f"MC_{a}RATE_D") * pre.torque_limit[i])
                 for i, a in enumerate(_AXES))  # type: ignore[return-value]


def _rate_over(rate_k: float) -> dict[str, float]:
    return {f"MC_{a}RATE_K": rate_k for a in _AXES}


def measured_bandwidths(rate_k: float, step: float = 0.1) -> tuple[float, float, float]:
    """``1 / t63`` per axis (rad/s): the rigid plant's answer to a ``step`` rad/s rate step on
    every axis at once, ``t63`` the end of the first rate-loop sub-step (the preset's 400 Hz:
    2.5 ms resolution) at which the rate reaches 63 % of the step."""
    ds = 1.0 / PRESETS[PRESET].rate_loop_hz
    m = rigid_model(PRESET, None, 0.0, _rate_over(rate_k), ds)
    p = RigidPlant((0.0, 0.0, 0.0), m.inertia, m.torque_limit, m.substeps,
                   RateParams(m.rate_params))
    t63: list[float | None] = [None, None, None]
    for k in range(round(5.0 / ds)):
        p.step(ds, (step, step, step))
        for a in range(3):
            if t63[a] is None and p.w[a] >= (1.0 - math.exp(-1.0)) * step:
                t63[a] = (k + 1) * ds
    return tuple(1.0 / t if t else 0.0 for t in t63)  # type: ignore[return-value]


def lambda_max(graph: Graph) -> float:
    """The Laplacian's largest eigenvalue (the delay margin of linear consensus)."""
    return float(np.linalg.eigvalsh(graph.laplacian_dense())[-1])


def tuned_width(gain: float, dt: float, delay: int, graph: Graph, rate_k: float | None
                ) -> float:
    """A boundary-layer width (rad) that keeps the layer's linear consensus stable under the
    loop's delay: inside the layer the law is ``w = (g / width) u``, linear consensus with gain
    ``k``, and ``dx/dt = -k L x(t - tau)`` is stable iff ``k lambda_max(L) tau < pi / 2``
    (Olfati-Saber and Murray, 2004). With ``tau`` the loop's effective delay, ``(d + 1/2) h``
    (the sensor delay and the zero-order hold's half period) plus, on the rigid plant, its
    slowest axis' time constant ``1 / bandwidth``, the width ``g lambda_max tau`` puts the
    layer at ``k lambda_max tau = 1`` (a margin of pi/2); never below ``10 g h``."""
    tau = (delay + 0.5) * dt + (0.0 if rate_k is None else 1.0 / min(loop_bandwidths(rate_k)))
    return max(10.0 * gain * dt, gain * lambda_max(graph) * tau)


def protocol_for(case: Case, graph: Graph) -> Protocol:
    """The case's protocol on ``graph`` (agent 0 the linear one of protocol 1)."""
    n, g = graph.n, case.gain
    if case.law == "linear":
        return Protocol.protocol1(n, lipschitz_agents=range(n), lipschitz_gain=g)
    if case.law == "protocol2":
        return Protocol.protocol2(n, gain=g)
    p = Protocol.protocol1(n, lipschitz_agents=[0], gain=g, lipschitz_gain=g)
    if case.law == "sign":
        return p
    if case.law == "implicit":
        return p.with_discretisation(Discretisation("implicit"))
    width = (10.0 * g * case.dt if case.law == "boundary"
             else tuned_width(g, case.dt, case.delay, graph, case.rate_k))
    return p.with_discretisation(Discretisation("boundary", width=width))


def disagreement(q: Array) -> Array:
    """``max_ij angle(R_i^T R_j)`` (rad) per row of quaternions ``q`` (``(..., n, 4)``, w
    first): ``2 atan2(|vec(q_i^* q_j)|, |w(q_i^* q_j)|)``, accurate at small angles too."""
    a0, b0 = q[..., :, None, 0], q[..., None, :, 0]
    a, b = q[..., :, None, 1:], q[..., None, :, 1:]
    w = a0 * b0 + np.sum(a * b, axis=-1)
    v = a0[..., None] * b - b0[..., None] * a - np.cross(a, b)
    ang = 2.0 * np.arctan2(np.linalg.norm(v, axis=-1), np.abs(w))
    return np.asarray(np.max(ang, axis=(-2, -1)))


def run_case(case: Case) -> dict[str, Any]:
    """One case's row: its settings, ``T_s``, ``band_rad``, ``chatter_rad_s``,
    ``variation_rad_s``, ``impulse_Nms`` (None on the kinematic plant), the boundary layer's
    width (rad; None for the other laws) and the loop's bandwidths (rad/s)."""
    from fta_hil.fleet.launch import reference_fleet
    from fta_hil.fleet.spec import PortPlan, spec_from_scenario

    graph, x0 = fleet(case.graph)
    proto = protocol_for(case, graph)
    sensor = replace(NOISE if case.noise else SensorModel(), delay=case.delay)
    sc = Scenario(case.graph, "", graph, proto, x0, case.dt, case.duration, "finite-time")
    plant = None if case.rate_k is None else {"plant": "rigid", "inertia": PRESET,
                                              "rate_params": _rate_over(case.rate_k)}
    spec = spec_from_scenario(sc, dt=case.dt, duration=case.duration, protocol=proto,
                              ports=PortPlan(), tlog=False, sensor=sensor, plant=plant)
    ref = reference_fleet(spec)
    steps, n = spec.steps, graph.n
    q = np.empty((steps + 1, n, 4))
    cmd = np.empty((steps, n, 3))
    q[0] = ref.q
    for k in range(steps):
        cmd[k] = ref.step()
        q[k + 1] = ref.q
    d = np.asarray(disagreement(q), dtype=np.float64)
    t = np.arange(steps + 1, dtype=np.float64) * case.dt
    tail = round(TAIL_S / case.dt)
    dw = np.linalg.norm(np.diff(cmd, axis=0, prepend=np.zeros((1, n, 3))), axis=-1)
    settled = convergence_time(t, d, SETTLED_RAD)
    width = proto.disc_of(1).width if case.law in ("boundary", "tuned") else None
    return {**asdict(case), "plant": case.plant,
            "bandwidth_rad_s": None if case.rate_k is None else min(loop_bandwidths(case.rate_k)),
            "width_rad": width,
            "T_s": settled if settled is not None and settled <= t[-tail] else None,
            "band_rad": float(np.max(d[-tail:])),
            "chatter_rad_s": float(np.sqrt(np.mean(dw[-tail:] ** 2))),
            "variation_rad_s": float(np.mean(np.sum(dw, axis=0))),
            "impulse_Nms": None if ref.plants is None else float(np.mean(
                [p.impulse for p in ref.plants]))}


def sweep_cases(quick: bool) -> list[Case]:
    """The main sweep (the module docstring); ``quick``: Example 2 without noise, the
    kinematic plant and PX4's default loop (K = 1), delays 0 and 3."""
    graphs, ks, noises, delays = (("example2",), (None, 1.0), (False,), (0, 3)) if quick else (
        GRAPHS, (None, *RATE_K), (False, True), DELAYS)
    return [Case(g, law, k, nz, d) for g in graphs for nz in noises for k in ks for law in LAWS
            for d in delays]


def scaling_cases(quick: bool) -> list[Case]:
    """The scaling sweep: :data:`SCALING_LAWS` x gains x periods x delays on the kinematic
    Example 2 without noise; ``quick``: the sign law, g 0.5 and 1, h = 10 ms, delays 0, 1, 3."""
    laws, gains, periods, delays = (("sign",), (0.5, 1.0), (0.01,), (0, 1, 3)) if quick else (
        SCALING_LAWS, SCALING_GAINS, SCALING_PERIODS, DELAYS)
    return [Case("example2", law, None, False, d, gain=g, dt=h) for law in laws for g in gains
            for h in periods for d in delays]


def run_cases(cases: Sequence[Case], jobs: int) -> list[dict[str, Any]]:
    """Every case's row, in order; over ``jobs`` processes (spawned: each case depends on its
    settings only, so the rows are the same however they are spread)."""
    if jobs <= 1 or len(cases) < 2:
        return [run_case(c) for c in cases]
    with ProcessPoolExecutor(jobs, mp_context=get_context("spawn")) as ex:
        return list(ex.map(run_case, cases, chunksize=max(1, len(cases) // (8 * jobs))))


#: the scaling law's delay factor per law: the implicit step lands at zero delay (its band is
#: at rounding there), so its band is ``c g h d``; the others' ``c g h (1 + d)``
_NO_PERIOD_TERM = frozenset({"implicit"})


def scaling_x(law: str, gain: float, dt: float, delay: int) -> float:
    """The scaling law's variable (rad): ``g (h + d h)``, or ``g d h`` for the implicit step."""
    return gain * dt * (delay if law in _NO_PERIOD_TERM else 1 + delay)


def fit_scaling(rows: Iterable[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per law, least squares of the band on :func:`scaling_x` through the origin (``band ~
    c x``: ``c``, ``r2`` and the largest relative residual ``max_rel_err``, over the points
    with ``x > 0``; for the implicit step ``zero_delay_max``, its largest band at ``d = 0``)
    and of the band on ``g h`` and ``g h d`` (``band ~ g h (a + b d)``: ``a``, ``b``,
    ``r2_affine``), over every point."""
    by: dict[str, list[tuple[float, float, float, float]]] = {}
    for r in rows:
        by.setdefault(r["law"], []).append((r["gain"], r["dt"], r["delay"], r["band_rad"]))
    out = {}
    for law, pts in by.items():
        a = np.array(pts)
        gh, d, band = a[:, 0] * a[:, 1], a[:, 2], a[:, 3]
        x = np.array([scaling_x(law, *p[:2], int(p[2])) for p in pts])
        on = x > 0.0
        c = float(np.dot(x[on], band[on]) / np.dot(x[on], x[on]))
        r2 = 1.0 - float(np.sum((band[on] - c * x[on]) ** 2)
                         / np.sum((band[on] - band[on].mean()) ** 2))
        A = np.stack([gh, gh * d], axis=1)
        (ca, cb), *_ = np.linalg.lstsq(A, band, rcond=None)
        r2a = 1.0 - float(np.sum((band - A @ np.array([ca, cb])) ** 2)
                          / np.sum((band - band.mean()) ** 2))
        fit = {"c": c, "r2": r2, "max_rel_err": float(np.max(np.abs(band[on] - c * x[on])
                                                             / band[on])),
               "a": float(ca), "b": float(cb), "r2_affine": r2a, "points": float(len(pts))}
        if law in _NO_PERIOD_TERM:
            fit["zero_delay_max"] = float(np.max(band[~on]))
        out[law] = fit
    return out


def _fmt(v: float | None, spec: str = ".3g") -> str:
    return "never" if v is None else format(v, spec)


def format_rows(rows: Sequence[dict[str, Any]]) -> list[str]:
    """The full table, one line a case."""
    lines = [f"  {'fleet':8s} {'law':9s} {'plant':11s} {'noise':5s} {'delay':>5s} "
             f"{'T(0.1)':>7s} {'band':>9s} {'chatter':>9s} {'variation':>9s} {'impulse':>8s}",
             f"  {'':8s} {'':9s} {'':11s} {'':5s} {'ticks':>5s} {'s':>7s} {'rad':>9s} "
             f"{'rad/s':>9s} {'rad/s':>9s} {'N m s':>8s}"]
    for r in rows:
        lines.append(f"  {r['graph']:8s} {r['law']:9s} {r['plant']:11s} "
                     f"{'on' if r['noise'] else 'off':5s} {r['delay']:5d} "
                     f"{_fmt(r['T_s'], '.2f'):>7s} {r['band_rad']:9.3g} "
                     f"{r['chatter_rad_s']:9.3g} {r['variation_rad_s']:9.3g} "
                     f"{'-' if r['impulse_Nms'] is None else format(r['impulse_Nms'], '.3g'):>8s}")
    return lines


def format_bands(rows: Sequence[dict[str, Any]], graph: str, noise: bool) -> list[str]:
    """Band (rad) by delay, one line per law and plant, of one fleet and noise setting."""
    sel = [r for r in rows if r["graph"] == graph and r["noise"] == noise]
    delays = sorted({r["delay"] for r in sel})
    plants = list(dict.fromkeys(r["plant"] for r in sel))
    lines = [f"  {'law':9s} {'plant':11s} " + " ".join(f"{f'd={d}':>9s}" for d in delays)]
    for law in LAWS:
        for p in plants:
            cells = {r["delay"]: r for r in sel if r["law"] == law and r["plant"] == p}
            if cells:
                lines.append((f"  {law:9s} {p:11s} " + " ".join(
                    f"{cells[d]['band_rad']:9.3g}" + ("*" if cells[d]["T_s"] is None else " ")
                    for d in delays)).rstrip())
    return lines


def format_widths(rows: Sequence[dict[str, Any]]) -> list[str]:
    """The tuned boundary layers' widths (rad) by delay, one line per fleet and plant."""
    sel = [r for r in rows if r["law"] == "tuned" and not r["noise"]]
    delays = sorted({r["delay"] for r in sel})
    lines = [f"  {'fleet':24s} {'plant':11s} " + " ".join(f"{f'd={d}':>7s}" for d in delays)]
    for g in dict.fromkeys(r["graph"] for r in sel):
        lam = lambda_max(fleet(g)[0])
        for p in dict.fromkeys(r["plant"] for r in sel):
            w = {r["delay"]: r["width_rad"] for r in sel if r["graph"] == g and r["plant"] == p}
            lines.append(f"  {f'{g} (lambda_max {lam:.3g})':24s} {p:11s} "
                         + " ".join(f"{w[d]:7.3g}" for d in delays))
    return lines


def write_outputs(out_dir: Path, rows: Sequence[dict[str, Any]],
                  scaling: Sequence[dict[str, Any]], fits: dict[str, dict[str, float]]
                  ) -> list[Path]:
    """``robust.json`` (every row, the fits), ``robust.csv`` (the main sweep's rows) and the
    PNGs: ``robust_band_vs_delay.png``, ``robust_chatter_vs_bandwidth.png``,
    ``robust_scaling.png``."""
    import matplotlib.pyplot as plt

    import fta_hil.plots  # noqa: F401  (the headless Agg backend, chosen before pyplot draws)

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / "robust.json", out_dir / "robust.csv"]
    paths[0].write_text(json.dumps({"rows": list(rows), "scaling": list(scaling), "fits": fits},
                                   indent=1))
    with paths[1].open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    ex2 = [r for r in rows if r["graph"] == "example2" and not r["noise"]]
    plants = list(dict.fromkeys(r["plant"] for r in ex2))
    fig, axes = plt.subplots(1, len(plants), figsize=(2.6 * len(plants), 2.8), sharey=True,
                             squeeze=False)
    for ax, p in zip(axes[0], plants, strict=True):
        for law in LAWS:
            pts = sorted((r["delay"], r["band_rad"]) for r in ex2 if r["law"] == law
                         and r["plant"] == p)
            if pts:
                ax.semilogy([a for a, _ in pts], [max(b, 1e-9) for _, b in pts], "o-", ms=3,
                            lw=1, label=law)
        ax.set_title(p, fontsize=8)
        ax.set_xlabel("delay [ticks]", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0][0].set_ylabel("band [rad]", fontsize=8)
    axes[0][0].legend(fontsize=6)
    fig.suptitle("Example 2, no noise: band (max disagreement, last 2 s) vs delay", fontsize=8)
    paths.append(_save(fig, out_dir / "robust_band_vs_delay.png"))

    fig, ax = plt.subplots(figsize=(4.6, 2.8))
    d0 = [r for r in ex2 if r["delay"] == 0]
    loops = sorted({r["bandwidth_rad_s"] for r in d0 if r["bandwidth_rad_s"] is not None})
    ticks = [*loops, math.inf]  # the kinematic plant: an infinitely fast loop, at the right
    for law in LAWS:
        ys = {r["bandwidth_rad_s"] or math.inf: r["chatter_rad_s"] for r in d0
              if r["law"] == law}
        if ys:
            ax.semilogy(range(len(ticks)), [max(ys.get(b, math.nan), 1e-9) for b in ticks],
                        "o-", ms=3, lw=1, label=law)
    ax.set_xticks(range(len(ticks)), [f"{b:.3g}" for b in loops] + ["kinematic"])
    paths.append(_finish(fig, ax, "rate-loop bandwidth, slowest axis [rad/s]",
                         "chatter: RMS |dw_cmd| [rad/s]", "Example 2, delay 0, no noise "
                         "(1e-9: none)", out_dir / "robust_chatter_vs_bandwidth.png"))

    fig, ax = plt.subplots(figsize=(4.2, 2.8))
    for law, fit in fits.items():
        sel = [(scaling_x(law, r["gain"], r["dt"], r["delay"]), r["band_rad"]) for r in scaling
               if r["law"] == law]
        x = np.array([v for v, _ in sel if v > 0.0])
        ax.loglog(x, [b for v, b in sel if v > 0.0], "o", ms=3,
                  label=f"{law}: c = {fit['c']:.2f}, R^2 = {fit['r2']:.3f}")
        xs = np.array([x.min(), x.max()])
        ax.loglog(xs, fit["c"] * xs, "-", lw=0.8, color=ax.lines[-1].get_color())
    paths.append(_finish(fig, ax, "g (h + d h); implicit: g d h [rad]", "band [rad]",
                         "band ~ c g (h + d h): Example 2, kinematic",
                         out_dir / "robust_scaling.png"))
    return paths


def _finish(fig: Any, ax: Any, xlabel: str, ylabel: str, title: str, path: Path) -> Path:
    """Label one panel's axes, title and legend in the plots' small type, and save it."""
    ax.set_xlabel(xlabel, fontsize=8)
    ax.set_ylabel(ylabel, fontsize=8)
    ax.set_title(title, fontsize=8)
    ax.tick_params(labelsize=7)
    ax.legend(fontsize=6)
    return _save(fig, path)


def _save(fig: Any, path: Path) -> Path:
    from fta_hil.plots import save_png

    return save_png(fig, path, dpi=80)  # small: docs/img keeps them


def run_bench_robust(*, quick: bool = False, jobs: int | None = None, out_dir: Path | None = None,
                     out: Callable[[str], None] = print) -> dict[str, Any]:
    """Both sweeps, printed; ``out_dir``: the JSON, CSV and PNGs too. ``jobs``: processes
    (default: 1 with ``quick``, else the CPUs, at most 2)."""
    if jobs is None:
        jobs = 1 if quick else min(2, os.cpu_count() or 1)
    if isinstance(jobs, bool) or not isinstance(jobs, int) or not 1 <= jobs <= 64:
        raise ConfigError("--jobs", jobs, "an integer in 1 .. 64 (processes)")
    if out_dir is not None:  # before the sweep, not after its minutes
        check_writable(out_dir / "robust.json", "--out",
                       "a folder robust.json, robust.csv and the PNGs can be written in")
    t0 = time.perf_counter()
    cases = sweep_cases(quick)
    scal = scaling_cases(quick)
    rows = run_cases(cases, jobs)
    scaling = run_cases(scal, jobs)
    fits = fit_scaling(scaling)
    bw = {k: {"model": loop_bandwidths(k), "measured": measured_bandwidths(k)}
          for k in sorted({c.rate_k for c in cases if c.rate_k is not None})}
    out(f"Robustness sweep: {len(rows)} runs of the in-process reference fleet (bit-equal to a "
        f"lockstep fleet), h = {DT * 1e3:g} ms, g = {GAIN:g} rad/s, {DURATION_S:g} s each")
    out("Rate loop (quadrotor, PX4 gains x MC_*RATE_K): bandwidth K P torque_limit / (J + K D "
        "torque_limit) per axis roll, pitch, yaw [rad/s], and 1/t63 of a 0.1 rad/s step on the "
        "plant")
    for k, b in bw.items():
        out(f"  K = {k:<4g} model {', '.join(f'{v:.3g}' for v in b['model'])}   measured "
            f"{', '.join(f'{v:.3g}' for v in b['measured'])}")
    out(f"T(0.1): when D = max_ij angle(R_i^T R_j) stays below {SETTLED_RAD:g} rad; band: max D "
        f"over the last {TAIL_S:g} s; chatter: RMS |w_cmd(k) - w_cmd(k-1)| there; variation: "
        "sum_k |dw_cmd| per agent; impulse: integral |tau| dt per agent")
    for line in format_rows(rows):
        out(line)
    out("")
    out(f"Boundary layers: 'boundary' {10 * GAIN * DT:g} rad (10 g h); 'tuned' g lambda_max "
        "((d + 1/2) h + 1 / slowest bandwidth), at least 10 g h [rad]:")
    for line in format_widths(rows):
        out(line)
    for g in dict.fromkeys(r["graph"] for r in rows):
        for nz in dict.fromkeys(r["noise"] for r in rows):
            out("")
            out(f"Band [rad] by delay, {g}, noise {'on' if nz else 'off'} (* never below "
                f"{SETTLED_RAD:g} rad)")
            for line in format_bands(rows, g, nz):
                out(line)
    out("")
    out(f"Scaling: band ~ c g (h + d h), Example 2, kinematic, no noise, {len(scaling)} runs "
        f"(g {', '.join(f'{v:g}' for v in sorted({c.gain for c in scal}))} rad/s; h "
        f"{', '.join(f'{v * 1e3:g}' for v in sorted({c.dt for c in scal}))} ms; d "
        f"{', '.join(str(v) for v in sorted({c.delay for c in scal}))} ticks)")
    for law, f in fits.items():
        form = "c g d h    " if law in _NO_PERIOD_TERM else "c g (h+d h)"
        zero = (f"; at d = 0 at most {f['zero_delay_max']:.2g} rad"
                if "zero_delay_max" in f else "")
        out(f"  {law:9s} band ~ {form}: c = {f['c']:.3f}, R^2 = {f['r2']:.4f}, max rel. error "
            f"{f['max_rel_err']:.2f}{zero}  |  band ~ g h ({f['a']:.3f} + {f['b']:.3f} d), "
            f"R^2 = {f['r2_affine']:.4f}")
    sign = fits.get("sign")
    if sign is not None:
        out(f"  the largest g for a band of {BAND_BUDGET_RAD:g} rad at h = {DT * 1e3:g} ms (plain "
            "sign, band ~ g h (a + b d)): " + ", ".join(
                f"d = {d}: {BAND_BUDGET_RAD / (DT * (sign['a'] + sign['b'] * d)):.3g} rad/s"
                for d in DELAYS))
    out(f"{len(rows) + len(scaling)} runs in {time.perf_counter() - t0:.0f} s on {jobs} "
        f"process{'es' if jobs > 1 else ''}")
    paths: list[str] = []
    if out_dir is not None:
        paths = [str(p) for p in write_outputs(out_dir, rows, scaling, fits)]
        out(f"wrote {', '.join(Path(p).name for p in paths)} to {out_dir}")
    return {"rows": rows, "scaling": scaling, "fits": fits,
            "bandwidths": {str(k): v for k, v in bw.items()}, "files": paths}

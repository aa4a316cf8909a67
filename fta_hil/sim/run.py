"""Run one configuration end to end: verdict, simulation, summary, files."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from fta_hil.core.metrics import fit_decay_rate
from fta_hil.core.rigid import plant_of, plant_text
from fta_hil.core.scenarios import Scenario
from fta_hil.core.theory import Verdict, assess
from fta_hil.errors import ConfigError
from fta_hil.sim.engine import Progress, SimConfig, SimResult, simulate
from fta_hil.view.plan import DEFAULT_MCAP, MAX_VIEW_AGENTS

__all__ = ["RunOutcome", "format_rows", "format_table", "run_scenario", "table_rows",
           "write_outputs"]


@dataclass
class RunOutcome:
    scenario: Scenario
    config: SimConfig
    verdict: Verdict
    result: SimResult
    summary: dict[str, Any]


def run_scenario(sc: Scenario, cfg: SimConfig, *, progress: Progress | None = None) -> RunOutcome:
    """Check the paper's conditions, then simulate; everything is validated before work starts.
    A scenario with a measurement model (``sc.sensor``) is refused: the vectorised simulator
    flies the truth; ``fta-hil fleet`` (and its reference) model the sensors. A scenario on the
    rigid plant (``Scenario.plant``) runs on it (engine numpy)."""
    if sc.sensor.active:
        raise ConfigError("scenario", sc.name, "a scenario without a measurement model",
                          f"its sensors ({sc.sensor.describe()}) are modelled by the fleet and "
                          f"its reference: fta-hil fleet --scenario {sc.name} (docs/sensors.md)")
    if sc.plant and cfg.plant is None:  # the scenario's plant, resolved for the run's period
        model = plant_of(sc.plant, cfg.dt)
        if model is not None:
            cfg = replace(cfg, plant=model)
    verdict = assess(sc.graph, sc.protocol, sc.x0)
    result = simulate(sc.graph, sc.protocol, sc.x0, cfg, progress=progress)
    T = result.convergence_time
    d0 = float(result.disagreement[0])
    rate = fit_decay_rate(result.t, result.disagreement, max(result.tol * 1e-6, 1e-10), 0.5 * d0)
    within = None if verdict.bound is None or T is None else bool(T <= verdict.bound)
    summary: dict[str, Any] = {
        "scenario": sc.name,
        "description": sc.description,
        "expect": sc.expect,
        "graph": {
            "kind": sc.graph.kind,
            "n": sc.graph.n,
            "edges": sc.graph.edges.tolist(),
            "weights": sc.graph.weights.tolist(),
            "lambda2": sc.graph.lambda2,
        },
        "protocol": sc.protocol.describe(),
        "lipschitz_agents": list(sc.protocol.lipschitz_agents),
        "dt": cfg.dt,
        "duration": cfg.duration,
        "integrator": cfg.integrator,
        "engine": cfg.engine,
        # the plant: kinematic (the paper's), or rigid with its inertia, torque and rate loop
        "plant": {"plant": "kinematic"} if cfg.plant is None else cfg.plant.summary(),
        "steps": result.steps,
        "x0": sc.x0.tolist(),
        "theory": verdict.as_dict(),
        "tol": result.tol,
        "convergence_time": T,
        "within_bound": within,
        "initial_disagreement": d0,
        "final_disagreement": result.final_disagreement,
        "final_max_norm": float(result.max_norm[-1]),
        "consensus_point": result.consensus_point.tolist(),
        "consensus_drift": float(np.linalg.norm(result.mean[-1] - result.mean[0])),
        "decay_rate_fit": rate,
        "left_ball": result.left_ball,
        "wall_time_s": result.wall_time,
    }
    return RunOutcome(sc, cfg, verdict, result, summary)


def _jsonable(o: Any) -> Any:
    if isinstance(o, float) and not math.isfinite(o):
        return None if math.isnan(o) else ("inf" if o > 0 else "-inf")
    if isinstance(o, dict):
        return {k: _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.generic):
        return o.item()
    return o


def write_outputs(run: RunOutcome, out: Path, *, plots: bool = True,
                  mcap_rate: float | None = 30.0) -> list[Path]:
    """Write ``summary.json``, ``trajectory.npz``, (``plots``) the PNGs and (``mcap_rate``, with
    the states recorded, up to :data:`~fta_hil.view.plan.MAX_VIEW_AGENTS` agents)
    ``run.mcap`` into ``out``: the view's channels
    (:mod:`fta_hil.view.channels`) at ``mcap_rate`` frames per simulated second."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "summary.json", out / "trajectory.npz"]
    paths[0].write_text(json.dumps(_jsonable(run.summary), indent=2) + "\n")
    r = run.result
    arrays: dict[str, Any] = dict(
        t=r.t, disagreement=r.disagreement, max_norm=r.max_norm, V=r.V, mean=r.mean,
        final_x=r.final_x, final_q=r.final_q, x0=run.scenario.x0, edges=run.scenario.graph.edges,
        weights=run.scenario.graph.weights,
    )
    if r.x is not None and r.omega is not None:
        arrays.update(x=r.x, omega=r.omega)
    np.savez_compressed(paths[1], **arrays)
    if plots:
        from fta_hil.plots import write_plots

        paths += write_plots(r, run.verdict, out, title=run.scenario.name)
    if (mcap_rate is not None and r.x is not None and r.omega is not None
            and r.x.shape[1] <= MAX_VIEW_AGENTS):
        paths.append(_write_mcap(run, out / DEFAULT_MCAP, mcap_rate))
    return paths


def _write_mcap(run: RunOutcome, path: Path, rate: float) -> Path:
    """``run.mcap`` of a run with recorded states: each sample's attitudes, and with it the
    command of the sample before (held over the step that ends there when samples are every
    step, as by default up to 20 000 steps)."""
    from fta_hil.core import so3
    from fta_hil.view.channels import ViewModel
    from fta_hil.view.replay import held_before, write_mcap

    r, sc = run.result, run.scenario
    assert r.x is not None and r.omega is not None
    model = ViewModel.of_protocol(sc.graph, sc.protocol, sc.x0, run.config.dt, r.tol)
    write_mcap(path, model, r.t, so3.quat_exp(r.x), held_before(r.omega[:-1]), rate=rate)
    return path


def format_table(run: RunOutcome) -> str:
    """The short human-readable table printed by ``fta-hil simulate``."""
    return format_rows(table_rows(run.summary))


def format_rows(rows: list[tuple[str, str]]) -> str:
    """(label, value) rows as the commands print them: labels left-aligned in one column."""
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {val}" for k, val in rows)


def table_rows(s: dict[str, Any]) -> list[tuple[str, str]]:
    """The rows of ``fta-hil simulate``'s table, from a run's summary alone (the dict of
    :func:`run_scenario`, or ``summary.json`` read back: ``fta-hil report``)."""
    from fta_hil.core.graphs import Graph

    v = s["theory"]
    g = s["graph"]
    graph = Graph.from_edges(int(g["n"]), g["edges"], g["weights"], kind=str(g["kind"]))
    T = s["convergence_time"]
    bound = v["bound"]
    rows = [
        ("scenario", f"{s['scenario']}: {s['description']}"),
        ("graph", graph.describe()),
        ("protocol", s["protocol"]),
        ("discretisation", f"dt = {s['dt']:g} s, {s['steps']} steps, {s['integrator']}"),
        ("theorem", v["summary"]),
        ("  why", v["theorem1_reason"] if v["protocol"] == 1 else v["theorem2_reason"]),
        ("bound T", "-" if bound is None else
         f"{bound:.4g} s (c1 = {v['c1']:.4g}, V0 = {v['V0']:.4g} rad)"),
        ("measured T", "not within tol" if T is None else f"{T:.4g} s (tol {s['tol']:.3g} rad)"),
        ("final disagreement", f"{s['final_disagreement']:.3e} rad"),
        ("consensus point", "[" + ", ".join(f"{c:+.4f}" for c in s["consensus_point"]) + "] rad"),
    ]
    pl = plant_text(s.get("plant") or {})
    if pl is not None:
        rows[4] = ("theorem", f"{v['summary']} (the paper's, for the kinematic plant)")
        rows.insert(4, ("plant", pl))
    if s["decay_rate_fit"] is not None and s["expect"] == "asymptotic":
        rows.append(("fitted decay rate", f"{s['decay_rate_fit']:.4f} 1/s"))
    if s["left_ball"] is not None:
        lb = s["left_ball"]
        rows.append(("LEFT the pi-ball", f"agent {int(lb['agent']) + 1} at t = {lb['t']:.4g} s"))
    return rows

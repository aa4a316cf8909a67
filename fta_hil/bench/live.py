"""``fta-hil bench live``: what the live Foxglove view costs a real-time fleet.

The same real-time fleet (the benches' ring, 100 Hz, two workers on Zenoh peers) runs with the
view off and with ``--live`` on, alternating, so that both see the machine in the same state:
deadline misses, the workers' busy time, start jitter p99 and attitude -> command latency p99
side by side; the workers' tick work in CPU seconds (their loop threads: what the view's
streams cost the hot path, whatever else the cores run); the view process's own CPU (user +
system seconds, as a share of one core over the fleet's run), the frames it logged and the
datagrams it took from the ground-station port. Then the cost a default run pays for its
``run.mcap`` (written after the run from the trajectory), against the floor of writing
``trajectory.npz`` itself from the same arrays.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from fta_hil.bench.fleet import ring_scenario
from fta_hil.fleet.launch import run_fleet
from fta_hil.fleet.live import write_run_mcap
from fta_hil.fleet.spec import PortPlan, spec_from_scenario
from fta_hil.view.plan import ViewPlan

__all__ = ["run_bench_live"]

Out = Callable[[str], None]


def _run(n: int, duration: float, live: bool, d: Path, sched: str, rate_hz: float = 100.0
         ) -> dict[str, Any]:
    sc = ring_scenario(n)
    spec = spec_from_scenario(sc, duration=duration, dt=1.0 / rate_hz, transport="zenoh",
                              mode="realtime",
                              ports=PortPlan.free(n), protocol=sc.protocol, tlog=False)
    plan = ViewPlan(live=True, port=0, sched=sched) if live else ViewPlan(record=False)
    res = run_fleet(spec, d, workers=2, compare=False, view=plan)
    rt = res.summary["realtime"]
    row: dict[str, Any] = {"n": n, "view": "on" if live else "off",
                           "miss_fraction": rt["miss_fraction"],
                           "jitter_p99_s": rt["jitter_p99_s"], "latency_p99_s": rt["latency_p99_s"],
                           "busy_p50_s": rt["busy_p50_s"],
                           # the workers' tick work in CPU seconds (their loop threads): what
                           # serving the view's streams costs the hot path, whatever else the
                           # cores run
                           "workers_cpu_s": sum(st["loop_cpu_s"]
                                                for st in res.summary["workers_stats"]),
                           "run_s": max(st["run_s"] for st in res.summary["workers_stats"])}
    if live:
        v = res.summary["view"]
        row.update(view_cpu_s=v["cpu_s"], view_wall_s=v["wall_s"], frames=v["frames"],
                   datagrams=v["datagrams"], vehicles=v["vehicles"], error=v.get("error"),
                   # of one core while the fleet ran (its idle wait before the start is in
                   # cpu_s too: an upper bound)
                   view_cpu_share=v["cpu_s"] / row["run_s"])
    row["q"], row["omega"], row["spec"] = res.q, res.omega, spec
    return row


def _mcap_cost(row: dict[str, Any], d: Path, out: Out) -> dict[str, Any]:
    """The post-run writer's seconds for this run's trajectory, and the floor: np.savez_compressed
    of the same trajectory (what every run writes anyway)."""
    spec, q, omega = row["spec"], row["q"], row["omega"]
    t0 = time.perf_counter()
    np.savez_compressed(d / "floor.npz", q=q, omega=omega, t=np.arange(len(q)) * spec.dt)
    floor = time.perf_counter() - t0
    t0 = time.perf_counter()
    w = write_run_mcap(spec, ViewPlan(), d, q, omega)
    cost = time.perf_counter() - t0
    assert w is not None
    size = (d / "run.mcap").stat().st_size
    out(f"run.mcap after the run ({spec.n} agents, {spec.steps} ticks -> {w['frames']} frames): "
        f"{cost:.3f} s, {size / 1e6:.2f} MB; trajectory.npz of the same arrays {floor:.3f} s "
        f"({cost / floor:.2f}x)")
    return {"mcap_write_s": cost, "mcap_bytes": size, "npz_write_s": floor,
            "mcap_over_npz": cost / floor, "frames": w["frames"]}


def run_bench_live(*, quick: bool = False, agents: int | None = None, rounds: int | None = None,
                   rate_hz: float = 100.0, sched: str = "idle", out: Out = print
                   ) -> dict[str, Any]:
    """Misses with the view off and on, side by side, ``rounds`` pairs of runs of ``agents``
    (default 256 agents, 4 s runs, 3 rounds; ``quick``: 16 agents, 1 s, 1 round) at ``rate_hz``,
    and the post-run MCAP's cost. ``sched``: the view's scheduling (``fta-hil view --sched``)."""
    n = agents or (16 if quick else 256)
    duration = 1.0 if quick else 4.0
    rounds = rounds or (1 if quick else 3)
    out(f"real time at {rate_hz:g} Hz, {n} agents (ring), 2 workers (zenoh peers), {duration:g} s runs; "
        f"view on: fta-hil view ({'SCHED_IDLE' if sched == 'idle' else 'normal scheduling'}) "
        "reads the ground-station port (30 Hz streams) and serves Foxglove")
    out(f"  {'view':>4} {'misses':>8} {'busy p50 ms':>11} {'workers CPU s':>13} "
        f"{'jitter p99 ms':>13} {'latency p99 ms':>14} "
        f"{'view CPU (core)':>15} {'frames':>6} {'datagrams/s':>11}")
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(rounds):
            for live in (False, True):
                d = Path(tmp) / f"{k}-{int(live)}"
                row = _run(n, duration, live, d, sched, rate_hz)
                rows.append(row)
                view = "-"
                rate = "-"
                frames = "-"
                if live:
                    view = f"{row['view_cpu_s']:.2f} s ({100 * row['view_cpu_share']:.0f} %)"
                    rate = f"{row['datagrams'] / row['run_s']:.0f}"
                    frames = str(row["frames"])
                out(f"  {row['view']:>4} {100 * row['miss_fraction']:7.2f}% "
                    f"{row['busy_p50_s'] * 1e3:11.3f} {row['workers_cpu_s']:13.2f} "
                    f"{row['jitter_p99_s'] * 1e3:13.3f} {row['latency_p99_s'] * 1e3:14.3f} "
                    f"{view:>15} {frames:>6} {rate:>11}")
        cost = _mcap_cost(rows[0], Path(tmp), out)
    off = [r["miss_fraction"] for r in rows if r["view"] == "off"]
    on = [r["miss_fraction"] for r in rows if r["view"] == "on"]
    cpu_off = float(np.median([r["workers_cpu_s"] for r in rows if r["view"] == "off"]))
    cpu_on = float(np.median([r["workers_cpu_s"] for r in rows if r["view"] == "on"]))
    view_cpu = float(np.median([r["view_cpu_s"] for r in rows if r["view"] == "on"]))
    out(f"CPU, median: the workers' ticks {cpu_off:.2f} s with the view off, {cpu_on:.2f} s on "
        f"({cpu_on / cpu_off:.2f}x: the vehicles' 30 Hz streams); the view itself {view_cpu:.2f} s "
        f"({view_cpu / cpu_off:.2f}x the workers' off)")
    out(f"misses, median of {rounds} run(s): view off {100 * float(np.median(off)):.2f} %, view on "
        f"{100 * float(np.median(on)):.2f} %; worst: off {100 * max(off):.2f} %, on "
        f"{100 * max(on):.2f} % (target with the view on < 1 %: "
        f"{'met' if max(on) < 0.01 else 'NOT met'})")
    for row in rows:
        del row["q"], row["omega"], row["spec"]
    return {"agents": n, "rate_hz": rate_hz, "duration_s": duration, "runs": rows, "worst_miss_off": max(off),
            "worst_miss_on": max(on), "median_miss_off": float(np.median(off)),
            "median_miss_on": float(np.median(on)), "workers_cpu_off_s": cpu_off,
            "workers_cpu_on_s": cpu_on, "view_cpu_s": view_cpu, "post_run_mcap": cost}

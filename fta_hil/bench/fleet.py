"""``fta-hil bench fleet``: what a virtual fleet sustains on this machine.

* Lockstep throughput (agent-ticks per wall second) over MAVLink + the mesh: one worker on the
  in-process loopback mesh, and two workers on Zenoh (a router in the launcher);
* real time at 100 Hz for growing fleets on two workers: deadline misses, start jitter p50/p99,
  attitude -> command latency p50/p99 (in-worker), and the largest fleet with < 1 % misses;
* what a real-time tick costs per agent, phase by phase, in one worker process (loopback mesh):
  ticks back to back, then at 100 Hz sleeping and spinning between ticks (:func:`tick_breakdown`);
* the attitude -> command latency with plants and controllers in two processes;
* the compiled hot path against pure Python (:mod:`bridge.accel`): the back-to-back tick of one
  worker in two fresh processes, one with ``FTA_HIL_PURE_PYTHON=1``, alternating
  (:func:`compiled_vs_pure`).

Fleets are rings with one Lipschitz agent, initial angles up to 0.8 pi, implicit discretisation.
Every run is a real launch (worker processes, sockets); the figures are one run each.
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bridge.mesh.registry import mesh_backend
from fta_hil.core.graphs import Graph
from fta_hil.core.protocols import Discretisation, Protocol
from fta_hil.core.scenarios import Scenario, random_rotvecs
from fta_hil.fleet.launch import run_fleet
from fta_hil.fleet.spec import PortPlan, spec_from_scenario

__all__ = ["compiled_vs_pure", "run_bench_fleet", "tick_breakdown"]

_PHASES = ("mesh", "plants", "controllers", "setpoints")


def tick_breakdown(n: int, ticks: int, how: str) -> dict[str, float]:
    """Microseconds per agent and tick of one :class:`fta_hil.fleet.workers.RealtimeWorker` of ``n``
    agents on the loopback mesh, by phase (``mesh``: drain and publish; ``plants``: setpoint
    applied, plant step, ground-station streams, ATTITUDE_QUATERNION out; ``controllers``:
    sample in, neighbour states, firmware step, SET_ATTITUDE_TARGET out; ``setpoints``: the
    answers in) and in all (``tick``). ``how``: ``"back-to-back"`` (ticks run one after the
    other, the cost of the work itself), ``"sleep"`` or ``"spin"`` (at 100 Hz with that idle
    mode; ``tick`` is then the median tick)."""
    from bridge.mesh.loopback import LoopbackBus, LoopbackHub
    from fta_hil.fleet.workers import RealtimeWorker

    sc = _scenario(n)
    spec = spec_from_scenario(sc, duration=ticks * 0.01, dt=0.01, ports=PortPlan.free(n),
                              protocol=sc.protocol, tlog=False, mode="realtime",
                              idle="spin" if how == "spin" else "sleep")
    bus = LoopbackBus(LoopbackHub())
    warm = min(20, ticks // 5)
    try:
        w = RealtimeWorker(spec, list(range(n)), bus)
        try:
            if how == "back-to-back":
                for k in range(warm):  # caches and code paths warm, not counted
                    w.step_rt(k)
                w.t_mesh_rx = w.t_mesh_tx = 0.0
                w.t_phases = [0.0, 0.0, 0.0]
                t0 = time.perf_counter()
                for k in range(warm, ticks):
                    w.step_rt(k)
                tick = (time.perf_counter() - t0) / (ticks - warm)
                ran = ticks - warm
            else:
                w.run()
                tick = float(np.median(w.busy))
                ran = ticks
            per = 1e6 / (n * ran)
            out = {"mesh": (w.t_mesh_rx + w.t_mesh_tx) * per, "plants": w.t_phases[0] * per,
                   "controllers": w.t_phases[1] * per, "setpoints": w.t_phases[2] * per,
                   "tick": tick * 1e6 / n}
        finally:
            w.close()
    finally:
        bus.close()
    return out


_TICK_IN_CHILD = ("import json, sys; from bridge.accel import status; "
                  "from fta_hil.bench.fleet import tick_breakdown; "
                  "b = tick_breakdown(int(sys.argv[1]), int(sys.argv[2]), 'back-to-back'); "
                  "print(json.dumps({'compiled': status()['compiled'], **b}))")


def compiled_vs_pure(n: int, ticks: int, rounds: int = 2) -> dict[str, Any]:
    """Per-agent cost of a back-to-back real-time tick (:func:`tick_breakdown`) of one worker of
    ``n`` agents, in fresh processes with the hot path as installed and with
    ``FTA_HIL_PURE_PYTHON=1``, alternating ``rounds`` times (the machine's drift hits both);
    medians of the rounds, µs. ``ratio``: compiled / pure (None when this install is not
    compiled: both are then pure Python)."""
    from bridge.accel import run_python

    runs: dict[str, list[dict[str, float]]] = {"installed": [], "pure": []}
    for _ in range(rounds):
        for which in ("installed", "pure"):
            runs[which].append(run_python(_TICK_IN_CHILD, str(n), str(ticks), pure=which == "pure"))
    compiled = all(bool(r["compiled"]) for r in runs["installed"])
    med = {w: {k: float(np.median([r[k] for r in rs])) for k in (*_PHASES, "tick")}
           for w, rs in runs.items()}
    return {"agents": n, "ticks": ticks, "rounds": rounds, "compiled": compiled,
            "installed": med["installed"], "pure": med["pure"],
            "ratio": med["installed"]["tick"] / med["pure"]["tick"] if compiled else None}


def _scenario(n: int, seed: int = 0) -> Scenario:
    g = Graph.ring(n)
    p = Protocol.protocol1(n, lipschitz_agents=[0]).with_discretisation(Discretisation("implicit"))
    x0 = random_rotvecs(n, 0.8 * math.pi, np.random.default_rng(seed))
    return Scenario("bench", f"ring of {n}", g, p, x0, 0.01, 1.0, "finite-time")


def _run(n: int, transport: str, workers: int, mode: str, duration: float,
         zenoh_mode: str = "peer", idle: str = "sleep") -> dict[str, Any]:
    sc = _scenario(n)
    spec = spec_from_scenario(sc, duration=duration, dt=0.01, transport=transport,
                              mode=mode, ports=PortPlan.free(n), protocol=sc.protocol,  # type: ignore[arg-type]
                              tlog=False, idle=idle)  # type: ignore[arg-type]
    with tempfile.TemporaryDirectory() as d:
        res = run_fleet(spec, Path(d), workers=workers, compare=(mode == "lockstep"),
                        zenoh_mode=zenoh_mode)
    s = res.summary
    run_s = max(st["run_s"] for st in s["workers_stats"])
    return {"n": n, "transport": transport, "workers": workers, "mode": mode,
            "zenoh_mode": zenoh_mode, "idle": idle,
            "agent_ticks_per_s": n * spec.steps / run_s, "equal": res.equal_to_reference,
            "realtime": s["realtime"]}


def run_bench_fleet(*, quick: bool = False, out: Callable[[str], None] = print,
                    sizes: Sequence[int] | None = None, repeats: int = 3) -> dict[str, Any]:
    """Lockstep throughput (best and median of ``repeats`` launches per case: the machine is
    shared, a single run can be 2x off), real-time fleets of growing size, and the attitude ->
    command latency with plants and controllers in two processes (:mod:`fta_hil.bench.split`)."""
    from bridge.accel import status
    from fta_hil.bench.split import measure_split_latency

    figs: dict[str, Any] = {"lockstep": [], "realtime": [], "split": []}
    reps = 1 if quick else repeats
    st = status()
    figs["compiled"] = st["compiled"]
    out(f"hot path: {'compiled (mypyc)' if st['compiled'] else st['reason']}")
    out(f"lockstep throughput (agent-ticks per wall second of the run phase; 100 Hz ticks; "
        f"best / median of {reps})")
    cases = [(8, "loopback", 1, "peer"), (8, "zenoh", 2, "peer")] if quick else [
        (64, "loopback", 1, "peer"), (128, "zenoh", 2, "peer"), (256, "zenoh", 2, "peer"),
        (128, "zenoh", 2, "router")]
    for n, tr, w, zm in cases:
        runs = [_run(n, tr, w, "lockstep", 0.3 if quick else 2.0, zm) for _ in range(reps)]
        rates = sorted(r["agent_ticks_per_s"] for r in runs)
        r = dict(runs[0], agent_ticks_per_s=rates[-1], median_agent_ticks_per_s=rates[len(rates) // 2],
                 all_agent_ticks_per_s=rates, equal=all(x["equal"] for x in runs))
        figs["lockstep"].append(r)
        how = f"{tr} ({zm})" if mesh_backend(tr).endpoints else tr
        out(f"  {n:4d} agents  {how:15s} {w} worker(s)  {rates[-1]:9.0f} / "
            f"{rates[len(rates) // 2]:9.0f} agent-ticks/s  equal to reference: {r['equal']}")
    out("real time at 100 Hz on 2 workers (zenoh peers); latency in-worker; busy: the worker's "
        "tick work, p50 per agent")
    out(f"  {'agents':>6} {'idle':>5} {'misses':>8} {'jitter p50/p99 ms':>18} "
        f"{'latency p50/p99 ms':>19} {'busy us/agent':>13}")
    ns = list(sizes) if sizes is not None else ([8] if quick else [32, 64, 128, 192, 256])
    largest = {"sleep": 0, "spin": 0}
    failed = {"sleep": False, "spin": False}
    workers = 2
    # the two idle modes side by side, size by size, so both see the machine in the same state
    for n in ns:
        for idle in ("sleep", "spin"):
            r = _run(n, "zenoh", workers, "realtime", 1.0 if quick else 4.0, idle=idle)
            rt = r["realtime"]
            figs["realtime"].append(r)
            out(f"  {n:6d} {idle:>5} {100 * rt['miss_fraction']:7.2f}% "
                f"{rt['jitter_p50_s'] * 1e3:8.3f} / {rt['jitter_p99_s'] * 1e3:7.3f} "
                f"{rt['latency_p50_s'] * 1e3:8.3f} / {rt['latency_p99_s'] * 1e3:7.3f} "
                f"{rt['busy_p50_s'] / (n / workers) * 1e6:13.1f}")
            # the largest size that passed with every smaller one (a pass after a failure is
            # the machine's noise, not headroom)
            if rt["miss_fraction"] < 0.01 and not failed[idle]:
                largest[idle] = n
            else:
                failed[idle] = True
    figs["largest_realtime_fleet_under_1pct_misses"] = largest["sleep"]
    figs["largest_realtime_fleet_under_1pct_misses_spin"] = largest["spin"]
    out(f"largest real-time fleet with < 1 % deadline misses (and every smaller one): "
        f"{largest['sleep']} agents (idle sleep), {largest['spin']} agents (idle spin)")
    nb = 16 if quick else 128
    out(f"one real-time worker of {nb} agents (loopback mesh): us per agent and tick, by phase")
    out(f"  {'ticks':>12} " + " ".join(f"{p:>11}" for p in _PHASES) + f" {'tick':>7}")
    figs["breakdown"] = []
    for how in ("back-to-back", "sleep", "spin"):
        b = tick_breakdown(nb, 100 if quick else 300, how)
        figs["breakdown"].append({"agents": nb, "how": how, **b})
        out(f"  {how:>12} " + " ".join(f"{b[p]:11.1f}" for p in _PHASES) + f" {b['tick']:7.1f}")
    cv = compiled_vs_pure(nb, 100 if quick else 300)
    figs["compiled_vs_pure"] = cv
    out(f"the same worker, ticks back to back, in fresh processes ({cv['rounds']} rounds, "
        f"alternating): us per agent and tick")
    for which, label in (("installed", "compiled" if cv["compiled"] else "as installed"),
                         ("pure", "pure Python")):
        b = cv[which]
        out(f"  {label:>12} " + " ".join(f"{b[p]:11.1f}" for p in _PHASES) + f" {b['tick']:7.1f}")
    if cv["ratio"] is not None:
        out(f"  compiled / pure Python: {cv['ratio']:.2f} of the CPU per agent-tick")
    out("plants and controllers in two processes, 100 Hz: attitude -> command latency across "
        "processes")
    out(f"  {'agents':>6} {'unanswered':>10} {'latency p50/p99 ms':>19}")
    for n in ([4] if quick else [16, 32, 64, 128]):
        sc = _scenario(n)
        spec = spec_from_scenario(sc, duration=1.0, dt=0.01, mode="realtime",
                                  ports=PortPlan.free(n), protocol=sc.protocol, tlog=False)
        sp = measure_split_latency(spec, seconds=1.0 if quick else 3.0)
        figs["split"].append(sp)
        out(f"  {n:6d} {100 * sp['miss_fraction']:9.2f}% {sp['latency_p50_s'] * 1e3:8.3f} / "
            f"{sp['latency_p99_s'] * 1e3:7.3f}")
    return figs

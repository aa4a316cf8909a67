"""``fta-hil bench hosts``: one fleet spread over processes that stand in for hosts, over one
Zenoh router and over two routers connected to each other (docs/hosts.md, sizing).

Each process is the worker entry point the ``agent`` subcommand runs
(``python -m fta_hil.fleet.process --agents A-B --zenoh-router ...``), running one block of
agents of one ring fleet (e.g. 48 agents in 3 or 6 processes), a client of a router. The routers
are Python sessions in router mode in this process (:func:`bridge.mesh.zenoh_bus.run_router`);
with two, the second connects to the first and the processes alternate between them, so that
every boundary between two blocks of the ring crosses both routers (the worst case: each tick's
states take the extra hop). Measured side by side in one run:

* **lockstep**: ticks/s and agent-ticks/s of the run phase (from the last process's first tick
  to the last process's end: lockstep processes wait for each other at every tick), against an
  added per-hop delay (``spec.faults`` delay, which lockstep applies to each state from
  another process: :meth:`bridge.mesh.faults.FaultyBus.wait_many`) of 0, 1 and 5 ms; the tick
  period's rise against 0 ms; whether the joined trajectory equals the in-process reference bit
  for bit (it must, whatever the delay); every process's exit status;
* **a router hop, alone**: the round trip of a Zenoh query between two client sessions of
  this process through one router and through two (:func:`router_round_trip`), nothing else
  running;
* **real time** at 100 Hz (fleets of 12, 24 and 48), the processes started as ``fta-hil agent``
  starts them by hand (the start agreed over Zenoh, :mod:`fta_hil.fleet.sync`): deadline misses
  over all worker-ticks, start jitter p99, and the clock agreement's round trip to the proposer
  (the process of agent 0, on the first router), median of the processes on the proposer's
  router and of those on the other router: their difference is what one more router hop costs a
  round trip;
* **per added router**: the lockstep tick period with two routers minus with one (0 ms delay),
  per process count, beside the round trips' differences.

The figures are one launch each (``repeats`` of the lockstep ones, best kept); the machine's
two cores run every process and both routers, so the absolute rates are this machine's.
"""

from __future__ import annotations

import contextlib
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from fta_hil.fleet.launch import stop_children
from fta_hil.fleet.spec import FleetSpec, PortPlan, free_port, spec_from_scenario
from fta_hil.progress import track

__all__ = ["hosts_run", "run_bench_hosts"]

Out = Callable[[str], None]



@contextlib.contextmanager
def _routers(count: int) -> Iterator[list[str]]:
    """``count`` (1 or 2) routers on loopback; the second connects to the first. Their
    endpoints."""
    from bridge.mesh.zenoh_bus import endpoint, run_router

    eps = [endpoint(free_port()) for _ in range(count)]
    with contextlib.ExitStack() as stack:
        for k, ep in enumerate(eps):
            stack.enter_context(run_router(ep, connect=eps[:1] if k else ()))
        yield eps


def router_round_trip(routers: int, rounds: int, warmup: int = 20) -> dict[str, float]:
    """Round trips (s) of a Zenoh query between two client sessions in this process through
    ``routers`` routers (1: both on one router; 2: one on each, the second router connected to
    the first), nothing else running: the answer is sent from Zenoh's thread as the query
    arrives. ``p50``, ``p90``, ``min`` over ``rounds`` (after ``warmup``)."""
    import zenoh

    from bridge.mesh.zenoh_bus import ZenohConfig

    key = "fta/bench-hosts/ping"
    with _routers(routers) as eps:
        a = zenoh.open(ZenohConfig(mode="client", connect=(eps[0],)).to_zenoh())
        b = zenoh.open(ZenohConfig(mode="client", connect=(eps[-1],)).to_zenoh())
        try:
            q = b.declare_queryable(key, lambda query: query.reply(query.key_expr, b""))
            rtts: list[float] = []
            deadline = time.monotonic() + 10.0
            while len(rtts) < rounds + warmup:  # the first queries may find no route yet
                t1 = time.perf_counter()
                for reply in a.get(key, timeout=1.0, consolidation=zenoh.ConsolidationMode.NONE):
                    if reply.ok is not None:
                        rtts.append(time.perf_counter() - t1)
                        break
                if time.monotonic() > deadline:
                    raise RuntimeError(f"bench hosts: no answer through {routers} router(s)")
            q.undeclare()  # type: ignore[no-untyped-call]
        finally:
            a.close()  # type: ignore[no-untyped-call]
            b.close()  # type: ignore[no-untyped-call]
    got = sorted(rtts[warmup:])
    return {"routers": float(routers), "rounds": float(rounds), "p50_s": got[len(got) // 2],
            "p90_s": got[int(0.9 * (len(got) - 1))], "min_s": got[0]}


def _blocks(n: int, procs: int) -> list[tuple[int, int]]:
    """``procs`` contiguous blocks of the ring's ``n`` agents, as even as can be."""
    cuts = [round(k * n / procs) for k in range(procs + 1)]
    return [(cuts[k], cuts[k + 1] - 1) for k in range(procs)]


def _spec(n: int, mode: str, duration: float, delay: float) -> FleetSpec:
    from fta_hil.bench.fleet import ring_scenario

    sc = ring_scenario(n)
    return spec_from_scenario(sc, duration=duration, dt=0.01, transport="zenoh",
                              mode=mode, ports=PortPlan.free(n), protocol=sc.protocol,  # type: ignore[arg-type]
                              tlog=False, faults={"delay": delay} if delay > 0 else None)


def hosts_run(n: int, procs: int, routers: int, mode: str, duration: float,
              delay: float = 0.0, timeout: float = 120.0, lead: float = 0.5) -> dict[str, Any]:
    """One fleet (a ring of ``n``) in ``procs`` worker processes over ``routers`` routers;
    its figures (see the module docstring; ``lead``: real time, the agreed start lies this far
    after its proposal, s). Every process is stopped and reaped, whatever
    happens."""
    from fta_hil.fleet.launch import WorkerPart, compare_to_reference, merge_parts

    spec = _spec(n, mode, duration, delay)
    blocks = _blocks(n, procs)
    with tempfile.TemporaryDirectory() as d, _routers(routers) as eps:
        spec_file = Path(d) / "spec.json"
        spec_file.write_text(spec.to_json())
        results = [Path(d) / f"agents{a}-{b}.npz" for a, b in blocks]
        logs = [Path(d) / f"agents{a}-{b}.log" for a, b in blocks]
        ps: list[subprocess.Popen[bytes]] = []
        t0 = time.monotonic()
        try:
            for k, ((a, b), res, log) in enumerate(zip(blocks, results, logs, strict=True)):
                cmd = [sys.executable, "-m", "fta_hil.fleet.process", "--spec", str(spec_file),
                       "--agents", f"{a}-{b}", "--result", str(res),
                       "--zenoh-router", eps[k % routers], "--die-with-parent", str(os.getpid())]
                if mode == "realtime":
                    cmd += ["--sync-start", "--sync-lead", repr(lead), "--join-timeout", "60"]
                with log.open("wb") as fh:
                    ps.append(subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT))
            for p in ps:
                p.wait(timeout=max(1.0, timeout - (time.monotonic() - t0)))
        finally:
            stop_children(ps)
        codes = [p.returncode for p in ps]
        row: dict[str, Any] = {"n": n, "processes": procs, "routers": routers, "mode": mode,
                               "delay_s": delay, "ticks": spec.steps, "exit_codes": codes,
                               "errors": [log.read_text()[-600:] for log, c in
                                          zip(logs, codes, strict=True) if c != 0]}
        if any(codes):
            return row
        q, _, _, stats, _ = merge_parts(spec, [WorkerPart(list(range(a, b + 1)), r)
                                                     for (a, b), r in zip(blocks, results,
                                                                          strict=True)])
        eq, diff = compare_to_reference(spec, q)
        row.update(equal=eq, max_diff=diff)
    if mode == "lockstep":
        first = max(st["run_start_monotonic"] + st["preflight_s"] for st in stats)
        end = max(st["run_start_monotonic"] + st["run_s"] for st in stats)
        span = end - first
        row.update(run_s=span, ticks_per_s=spec.steps / span,
                   agent_ticks_per_s=n * spec.steps / span, tick_s=span / spec.steps,
                   delayed=sum(st["mesh"].get("fault_delayed", 0) for st in stats))
        return row
    tm = [st["timing"] for st in stats]
    misses = sum(t["deadline_misses"] for t in tm)
    ticks = sum(t["ticks"] for t in tm)
    # the clock agreement's round trip to the proposer, by router: process k is on router
    # k % routers, the proposer (agent 0's process) on router 0
    same = [st["sync"]["round_trip_s"] for k, st in enumerate(stats)
            if k > 0 and k % routers == 0 and st["sync"].get("round_trip_s") is not None]
    other = [st["sync"]["round_trip_s"] for k, st in enumerate(stats)
             if k % routers != 0 and st["sync"].get("round_trip_s") is not None]
    row.update(deadline_misses=int(misses), worker_ticks=int(ticks),
               miss_fraction=misses / max(1.0, ticks),
               jitter_p99_s=max(t["jitter_p99_s"] for t in tm),
               busy_p50_per_agent_s=statistics.median(
                   t["busy_p50_s"] / (b - a + 1) for t, (a, b) in zip(tm, blocks, strict=True)),
               rtt_same_router_s=statistics.median(same) if same else None,
               rtt_other_router_s=statistics.median(other) if other else None)
    return row


def _ms(v: float | None) -> str:
    return f"{'-':>6}" if v is None else f"{v * 1e3:6.2f}"


def _check(row: dict[str, Any]) -> None:
    from fta_hil.errors import FleetError

    if any(row["exit_codes"]):
        raise FleetError(f"bench hosts: {row['processes']} processes over {row['routers']} "
                           f"router(s), {row['mode']}: exit statuses {row['exit_codes']}: "
                           + " | ".join(row["errors"]))


def run_bench_hosts(*, quick: bool = False, out: Out = print, repeats: int = 2
                    ) -> dict[str, Any]:
    """The figures of the module docstring. Full: a ring of 48 in 3 and 6 processes, 0, 1 and
    5 ms over one and two routers, 200 lockstep ticks (best of ``repeats``), 4 s of real time
    over one and two routers; ``quick``: a ring of 12 in 3 processes, lockstep 50 ticks over two
    routers (0 and 5 ms), real time 0.5 s over two routers (and the round trips through one
    and two)."""
    from bridge.accel import status
    from fta_hil.bench.floor import in_reference_iterations, reference_loop, reference_text

    n = 12 if quick else 48
    proc_counts: Sequence[int] = (3,) if quick else (3, 6)
    # lockstep: (routers, delays); real time: routers
    cases: Sequence[tuple[int, Sequence[float]]] = (
        ((2, (0.0, 5e-3)),) if quick else ((1, (0.0, 1e-3, 5e-3)), (2, (0.0, 1e-3, 5e-3))))
    rt_routers: Sequence[int] = (2,) if quick else (1, 2)
    rt_sizes: Sequence[int] = (12,) if quick else (12, 24, 48)
    ls_dur, rt_dur = (0.5, 0.5) if quick else (2.0, 3.0)
    reps = 1 if quick else repeats
    st = status()
    ref = reference_loop(1 if quick else 3)
    out(reference_text(ref))
    out(f"a ring of {n} in {' or '.join(map(str, proc_counts))} worker processes (stand-ins for "
        f"hosts, each a block of agents), clients of 1 router or of 2 routers connected to each "
        f"other (processes alternating: every block boundary crosses both); hot path: "
        f"{'compiled' if st['compiled'] else 'pure Python'}")
    pings: dict[int, list[dict[str, float]]] = {1: [], 2: []}
    for _ in range(1 if quick else reps + 1):  # interleaved: the machine's drift hits both
        for routers in (1, 2):
            pings[routers].append(router_round_trip(routers, 200 if quick else 1000))
    ping = {k: min(v, key=lambda x: x["p50_s"]) for k, v in pings.items()}
    out(f"a Zenoh query and its answer between two sessions, nothing else running: through 1 "
        f"router {ping[1]['p50_s'] * 1e3:.3f} ms p50 ({ping[1]['p90_s'] * 1e3:.3f} p90), through "
        f"2 routers {ping[2]['p50_s'] * 1e3:.3f} ms p50 ({ping[2]['p90_s'] * 1e3:.3f} p90): "
        f"{(ping[2]['p50_s'] - ping[1]['p50_s']) * 1e3:+.3f} ms a round trip per added router")
    out(f"lockstep, {round(ls_dur / 0.01)} ticks, run phase; added delay per hop (each state from "
        f"another process){'' if reps == 1 else f', best of {reps}'}")
    out(f"  {'routers':>7} {'procs':>5} {'delay ms':>8} {'ticks/s':>8} {'agent-ticks/s':>13} "
        f"{'tick ms':>7} {'+ms vs 0':>8} {'ref. it.':>8} {'equal':>6} {'exit':>10}")
    lockstep: list[dict[str, Any]] = []
    for procs in track(proc_counts, "bench hosts: lockstep", describe=lambda p: f"{p} processes"):
        base: dict[int, float] = {}
        for routers, delays in cases:
            for delay in delays:
                runs = []
                for _ in range(reps):
                    r = hosts_run(n, procs, routers, "lockstep", ls_dur, delay)
                    _check(r)
                    runs.append(r)
                r = max(runs, key=lambda x: x["ticks_per_s"])
                r["all_ticks_per_s"] = [x["ticks_per_s"] for x in runs]
                r["equal"] = all(x["equal"] is True for x in runs)
                if delay == 0.0:
                    base[routers] = r["tick_s"]
                r["tick_rise_s"] = r["tick_s"] - base[routers]
                r["agent_tick_reference_iterations"] = in_reference_iterations(
                    1.0 / r["agent_ticks_per_s"], ref)
                lockstep.append(r)
                out(f"  {routers:>7} {procs:>5} {delay * 1e3:8g} {r['ticks_per_s']:8.0f} "
                    f"{r['agent_ticks_per_s']:13.0f} {r['tick_s'] * 1e3:7.2f} "
                    f"{r['tick_rise_s'] * 1e3:8.2f} {r['agent_tick_reference_iterations']:8.0f} "
                    f"{r['equal']!s:>6} "
                    f"{','.join(map(str, r['exit_codes'])):>10}")
    out(f"real time, 100 Hz, {rt_dur:g} s, the start agreed over Zenoh (as fta-hil agent does); "
        "round trip: the clock agreement's to agent 0's process (router 1)")
    out(f"  {'agents':>6} {'routers':>7} {'procs':>5} {'misses':>8} {'worker-ticks':>12} "
        f"{'jitter p99 ms':>13} {'busy us/agent':>13} {'rtt same/other router ms':>24} "
        f"{'exit':>10}")
    realtime: list[dict[str, Any]] = []
    rt_cases = [(m, p, r) for m in rt_sizes for p in proc_counts for r in rt_routers]
    for m, procs, routers in track(rt_cases, "bench hosts: real time",
                                   describe=lambda c: f"{c[0]} agents, {c[1]} processes"):
        r = hosts_run(m, procs, routers, "realtime", rt_dur, lead=0.5)
        _check(r)
        realtime.append(r)
        out(f"  {m:>6} {routers:>7} {procs:>5} {100 * r['miss_fraction']:7.2f}% "
            f"{r['worker_ticks']:12d} {r['jitter_p99_s'] * 1e3:13.3f} "
            f"{r['busy_p50_per_agent_s'] * 1e6:13.1f} "
            f"{_ms(r['rtt_same_router_s']):>11} / {_ms(r['rtt_other_router_s']):<10} "
            f"{','.join(map(str, r['exit_codes'])):>10}")
    hops = []
    for procs in proc_counts:
        one = next((r for r in lockstep if r["processes"] == procs and r["routers"] == 1
                    and r["delay_s"] == 0.0), None)
        two = next(r for r in lockstep if r["processes"] == procs and r["routers"] == 2
                   and r["delay_s"] == 0.0)
        # the smallest real-time fleet: its round trips are the mesh's, not a saturated CPU's
        rt2 = next(r for r in realtime if r["processes"] == procs and r["routers"] == 2
                   and r["n"] == rt_sizes[0])
        rtt = (None if rt2["rtt_other_router_s"] is None or rt2["rtt_same_router_s"] is None
               else rt2["rtt_other_router_s"] - rt2["rtt_same_router_s"])
        hop: dict[str, Any] = {"processes": procs, "tick_two_routers_s": two["tick_s"],
                               "rtt_added_s": rtt,
                               "idle_rtt_added_s": ping[2]["p50_s"] - ping[1]["p50_s"]}
        rt_text = ("n/a" if rtt is None else f"{rtt * 1e3:+.2f} ms") + (
            f" (other router - same, {rt_sizes[0]} agents)")
        if one is None:  # the quick form runs lockstep over two routers only
            out(f"per added router, {procs} processes: real-time round trip {rt_text}")
        else:
            hop.update(tick_one_router_s=one["tick_s"], tick_added_s=two["tick_s"] - one["tick_s"],
                       ticks_per_s_ratio=two["ticks_per_s"] / one["ticks_per_s"])
            out(f"per added router, {procs} processes: lockstep tick {one['tick_s'] * 1e3:.2f} -> "
                f"{two['tick_s'] * 1e3:.2f} ms ({hop['tick_added_s'] * 1e3:+.2f} ms, "
                f"{hop['ticks_per_s_ratio']:.2f}x the tick rate); real-time round trip {rt_text}")
        hops.append(hop)
    equal = all(r["equal"] is True for r in lockstep)
    out(f"every lockstep run equal to the reference bit for bit: {equal}; every process exited 0: "
        f"{all(not any(r['exit_codes']) for r in lockstep + realtime)}")
    return {"agents": n, "compiled": st["compiled"], "lockstep": lockstep, "realtime": realtime,
            "per_router": hops, "all_equal": equal, "router_round_trip": pings,
            "floors": {"reference_loop": ref}}

"""``fta-hil bench fleet``: what a virtual fleet sustains on this machine.

* Lockstep throughput (agent-ticks per wall second) over MAVLink + the mesh: one worker on the
  in-process loopback mesh, and two workers on Zenoh (a router in the launcher);
* real time at 100 Hz for growing fleets on two workers: deadline misses, start jitter p50/p99,
  attitude -> command latency p50/p99 (in-worker), and the largest fleet with < 1 % misses;
* what a real-time tick costs per agent, phase by phase, in one worker process (loopback mesh):
  ticks back to back, then at 100 Hz sleeping and spinning between ticks (:func:`tick_breakdown`);
* the attitude -> command latency with plants and controllers in two processes;
* external controllers (docs/hil.md), each agent's one a pymavlink process
  (``examples/firmware_over_mavlink.py``), in one worker on the loopback mesh: in real time the
  external controllers' attitude -> command latency against the in-fleet controllers' of the
  same run, and lockstep agent-ticks/s with 0, 1 and 2 external agents, side by side
  (:func:`external_controllers`);
* the compiled hot path against pure Python (:mod:`bridge.accel`): the back-to-back tick of one
  worker in two fresh processes, one with ``FTA_HIL_PURE_PYTHON=1``, alternating
  (:func:`compiled_vs_pure`);
* two floors measured in the same run, so that every figure can be read as a ratio: the bare
  agent-tick (:func:`bare_agent_tick`: the tick's system calls, MAVLink encodes and decodes,
  firmware step and plant step, each timed alone in this process), against which the measured
  tick is a multiple, and the CPython reference loop (:mod:`fta_hil.bench.floor`), in whose
  iterations every agent-tick figure is also given.

Fleets are rings with one Lipschitz agent, initial angles up to 0.8 pi, implicit discretisation.
Every run is a real launch (worker processes, sockets); the figures are one run each.
"""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import tempfile
import time
import timeit
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bridge.mesh.registry import mesh_backend
from fta_hil.bench.floor import in_reference_iterations, reference_loop, reference_text
from fta_hil.core.graphs import Graph
from fta_hil.core.protocols import Discretisation, Protocol
from fta_hil.core.scenarios import Scenario, random_rotvecs
from fta_hil.fleet.launch import run_fleet, stop_children
from fta_hil.fleet.spec import FleetSpec, PortPlan, spec_from_scenario
from fta_hil.progress import track

__all__ = ["bare_agent_tick", "compiled_vs_pure", "external_controllers", "run_bench_fleet",
           "tick_breakdown"]

#: the fleet's firmware as an external pymavlink program (docs/hil.md)
EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "firmware_over_mavlink.py"

_PHASES = ("mesh", "plants", "controllers", "setpoints")


def tick_breakdown(n: int, ticks: int, how: str, *, record: Path | None = None
                   ) -> dict[str, float]:
    """Microseconds per agent and tick of one :class:`fta_hil.fleet.workers.RealtimeWorker` of ``n``
    agents on the loopback mesh, by phase (``mesh``: drain and publish; ``plants``: setpoint
    applied, plant step, ground-station streams, ATTITUDE_QUATERNION out; ``controllers``:
    sample in, neighbour states, firmware step, SET_ATTITUDE_TARGET out; ``setpoints``: the
    answers in) and in all (``tick``). ``how``: ``"back-to-back"`` (ticks run one after the
    other, the cost of the work itself), ``"sleep"`` or ``"spin"`` (at 100 Hz with that idle
    mode; ``tick`` is then the median tick). ``messages``: the MAVLink frames sent per agent and
    tick (vehicle and offboard link: each one UDP ``sendto``). ``record``: the worker keeps its
    samples in this live record (:mod:`fta_hil.fleet.record`), as a launched worker does."""
    from bridge.mesh.loopback import LoopbackBus, LoopbackHub
    from fta_hil.fleet.process import _prefault
    from fta_hil.fleet.workers import RealtimeWorker

    sc = ring_scenario(n)
    spec = spec_from_scenario(sc, duration=ticks * 0.01, dt=0.01, ports=PortPlan.free(n),
                              protocol=sc.protocol, tlog=False, mode="realtime",
                              idle="spin" if how == "spin" else "sleep")
    bus = LoopbackBus(LoopbackHub())
    warm = min(20, ticks // 5)
    try:
        w = RealtimeWorker(spec, list(range(n)), bus, record_path=record)
        try:
            _prefault(w)  # as a launched worker does: no page fault in the loop
            if how == "back-to-back":
                for k in range(warm):  # caches and code paths warm, not counted
                    w.step_rt(k)
                w.t_mesh_rx = w.t_mesh_tx = 0.0
                w.t_phases = [0.0, 0.0, 0.0]
                sent0 = _frames_sent(w)
                t0 = time.perf_counter()
                for k in range(warm, ticks):
                    w.step_rt(k)
                tick = (time.perf_counter() - t0) / (ticks - warm)
                ran = ticks - warm
            else:
                sent0 = _frames_sent(w)
                w.run()
                tick = float(np.median(w.busy))
                ran = ticks
            per = 1e6 / (n * ran)
            out = {"mesh": (w.t_mesh_rx + w.t_mesh_tx) * per, "plants": w.t_phases[0] * per,
                   "controllers": w.t_phases[1] * per, "setpoints": w.t_phases[2] * per,
                   "tick": tick * 1e6 / n, "messages": (_frames_sent(w) - sent0) / (n * ran)}
        finally:
            w.close()
    finally:
        bus.close()
    return out


def _frames_sent(w: Any) -> int:
    """MAVLink frames the worker's vehicles and offboard links have sent (or tried to)."""
    return sum(a.vehicle.counters.sent
               + (a.offboard.udp.sent + a.offboard.udp.send_errors if a.offboard else 0)
               for a in w.agents)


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


def ring_scenario(n: int, seed: int = 0) -> Scenario:
    """The benches' fleet: a ring of ``n``, agent 0 on the linear law, the rest on the sign law
    (implicit), attitudes seeded within 0.8 pi."""
    g = Graph.ring(n)
    p = Protocol.protocol1(n, lipschitz_agents=[0]).with_discretisation(Discretisation("implicit"))
    x0 = random_rotvecs(n, 0.8 * math.pi, np.random.default_rng(seed))
    return Scenario("bench", f"ring of {n}", g, p, x0, 0.01, 1.0, "finite-time")


def _run(n: int, transport: str, workers: int, mode: str, duration: float,
         zenoh_mode: str = "peer", idle: str = "sleep") -> dict[str, Any]:
    sc = ring_scenario(n)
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


def _per_call_us(stmt: str, names: dict[str, Any], n: int, repeats: int) -> float:
    """Best of ``repeats`` tight loops (:mod:`timeit`: no call around ``stmt``) of ``n`` runs of
    ``stmt``, in microseconds per run."""
    return min(timeit.Timer(stmt, globals=names).repeat(repeats, n)) / n * 1e6


def _udp_pair_us(frame: bytes, n: int, repeats: int) -> float:
    """One ``sendto`` and one ``recvfrom`` of ``frame`` between two non-blocking UDP sockets on
    127.0.0.1 (the raw socket calls, as the tick's links make them), µs per pair."""
    import select

    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rx.bind(("127.0.0.1", 0))
        rx.setblocking(False)
        tx.bind(("127.0.0.1", 0))
        tx.setblocking(False)

        def late() -> None:  # not yet delivered (rare on loopback): wait for it
            select.select([rx], [], [], 1.0)
            rx.recvfrom(8192)

        names = {"tx": tx.sendto, "rx": rx.recvfrom, "frame": frame, "to": rx.getsockname(),
                 "late": late}
        stmt = "tx(frame, to)\ntry:\n    rx(8192)\nexcept BlockingIOError:\n    late()"
        return _per_call_us(stmt, names, n, repeats)
    finally:
        tx.close()
        rx.close()


def bare_agent_tick(messages: float, *, n: int = 20_000, repeats: int = 5) -> dict[str, float]:
    """The floor of one real-time agent-tick, in µs: its work with nothing around it, each part
    timed alone in a tight loop in this process (the build as installed; best of ``repeats``
    loops of ``n``), then summed (``bare_us``):

    * ``udp_us``: ``messages`` (the frames one agent-tick sends, from :func:`tick_breakdown`)
      times a ``sendto`` + ``recvfrom`` pair on loopback (``udp_pair_us``);
    * ``encode_us``: ATTITUDE_QUATERNION and SET_ATTITUDE_TARGET, and one ATTITUDE for each
      further frame (the ground-station streams);
    * ``decode_us``: the single-frame decodes of the ATTITUDE_QUATERNION and the
      SET_ATTITUDE_TARGET;
    * ``firmware_us``: ``set_attitude``, its two neighbour states (a ring) and ``step`` of the
      bench fleet's agent 1 (sign, implicit discretisation, its initial attitude);
    * ``plant_us``: one plant step of 10 ms.
    """
    import itertools

    from bridge.mavlink import codec
    from bridge.mavlink.vehicle import TYPE_MASK_BODY_RATES
    from firmware_model.controller import Controller
    from firmware_model.params import ParamStore
    from fta_hil.fleet.plant import Plant

    if not messages >= 2.0:
        raise ValueError(f"messages = {messages!r}; allowed: >= 2 (the attitude and its answer)")
    sc = ring_scenario(8)
    spec = spec_from_scenario(sc, duration=0.01, dt=0.01, protocol=sc.protocol, tlog=False)
    plant = Plant(tuple(spec.x0[1]))  # type: ignore[arg-type]
    ctrl = Controller(1, ParamStore(spec.params[1]), capacity=2)
    ctrl.add_neighbour(0, 1.0)
    ctrl.add_neighbour(2, 1.0)
    q = plant.q
    assert ctrl.set_attitude(*q)
    c0 = ctrl.step(0)
    cmd = (c0[0], c0[1], c0[2])
    aq = codec.encode_attitude_quaternion(7, 2, 1, 123456, q[0], q[1], q[2], q[3], *cmd)
    sat = codec.encode_set_attitude_target(7, 2, 191, 123456, 2, 1, TYPE_MASK_BODY_RATES,
                                           (1.0, 0.0, 0.0, 0.0), *cmd, 0.0)
    parser = codec.FastParser()
    aq_id, aq_p = codec.MSG_ID_ATTITUDE_QUATERNION, codec.PAYLOAD_ATTITUDE_QUATERNION
    sat_id, sat_p = codec.MSG_ID_SET_ATTITUDE_TARGET, codec.PAYLOAD_SET_ATTITUDE_TARGET
    if parser.single(aq, aq_id, aq_p) is None or parser.single(sat, sat_id, sat_p) is None:
        raise RuntimeError("bare_agent_tick: the codec does not decode its own frames")
    ns: dict[str, Any] = {
        "c": ctrl, "up": ctrl.table.update, "nxt": itertools.count(1).__next__, "q": q,
        "a": tuple(spec.x0[0]), "b": tuple(spec.x0[2]), "plant": plant.step, "w": cmd,
        "codec": codec, "mask": TYPE_MASK_BODY_RATES, "one": (1.0, 0.0, 0.0, 0.0),
        "single": parser.single, "aq": aq, "sat": sat, "aq_id": aq_id, "aq_p": aq_p,
        "sat_id": sat_id, "sat_p": sat_p,
    }
    enc_aq, enc_sat, enc_att = (codec.encode_attitude_quaternion, codec.encode_set_attitude_target,
                                codec.encode_attitude)
    ns.update(enc_aq=enc_aq, enc_sat=enc_sat, enc_att=enc_att)
    t = {
        "udp_pair_us": _udp_pair_us(aq, n, repeats),
        "encode_attitude_quaternion_us": _per_call_us(
            "enc_aq(7, 2, 1, 123456, q[0], q[1], q[2], q[3], w[0], w[1], w[2])", ns, n, repeats),
        "encode_set_attitude_target_us": _per_call_us(
            "enc_sat(7, 2, 191, 123456, 2, 1, mask, one, w[0], w[1], w[2], 0.0)", ns, n, repeats),
        "encode_attitude_us": _per_call_us(
            "enc_att(7, 2, 1, 123456, 0.1, -0.2, 0.3, w[0], w[1], w[2])", ns, n, repeats),
        "decode_attitude_quaternion_us": _per_call_us("single(aq, aq_id, aq_p)", ns, n, repeats),
        "decode_set_attitude_target_us": _per_call_us("single(sat, sat_id, sat_p)", ns, n, repeats),
        "firmware_us": _per_call_us("k = nxt(); c.set_attitude(q[0], q[1], q[2], q[3]); "
                                    "up(0, a[0], a[1], a[2], k); up(2, b[0], b[1], b[2], k); "
                                    "c.step(k)", ns, n, repeats),
        "plant_us": _per_call_us("plant(0.01, w)", ns, n, repeats),
    }
    t["messages"] = messages
    t["udp_us"] = messages * t["udp_pair_us"]
    t["encode_us"] = (t["encode_attitude_quaternion_us"] + t["encode_set_attitude_target_us"]
                      + (messages - 2.0) * t["encode_attitude_us"])
    t["decode_us"] = t["decode_attitude_quaternion_us"] + t["decode_set_attitude_target_us"]
    t["bare_us"] = t["udp_us"] + t["encode_us"] + t["decode_us"] + t["firmware_us"] + t["plant_us"]
    return t


Out = Callable[[str], None]


def _ref_it(us: float, ref: dict[str, float]) -> float:
    """``us`` microseconds in reference-loop iterations."""
    return in_reference_iterations(us * 1e-6, ref)


def _lockstep(quick: bool, reps: int, ref: dict[str, float], out: Out) -> list[dict[str, Any]]:
    out(f"lockstep throughput (agent-ticks per wall second of the run phase; 100 Hz ticks; "
        f"best / median of {reps}; one agent-tick in reference-loop iterations)")
    cases = [(8, "loopback", 1, "peer"), (8, "zenoh", 2, "peer")] if quick else [
        (64, "loopback", 1, "peer"), (128, "zenoh", 2, "peer"), (256, "zenoh", 2, "peer"),
        (128, "zenoh", 2, "router")]
    rows = []
    for n, tr, w, zm in track(cases, "bench fleet: lockstep",
                              describe=lambda c: f"{c[0]} agents, {c[1]}, {c[2]} worker(s)"):
        runs = [_run(n, tr, w, "lockstep", 0.3 if quick else 2.0, zm) for _ in range(reps)]
        rates = sorted(r["agent_ticks_per_s"] for r in runs)
        it = _ref_it(1e6 / rates[-1], ref)
        r = dict(runs[0], agent_ticks_per_s=rates[-1], median_agent_ticks_per_s=rates[len(rates) // 2],
                 all_agent_ticks_per_s=rates, equal=all(x["equal"] for x in runs),
                 agent_tick_reference_iterations=it)
        rows.append(r)
        how = f"{tr} ({zm})" if mesh_backend(tr).endpoints else tr
        out(f"  {n:4d} agents  {how:15s} {w} worker(s)  {rates[-1]:9.0f} / "
            f"{rates[len(rates) // 2]:9.0f} agent-ticks/s  {it:7.0f} ref. it.  "
            f"equal to reference: {r['equal']}")
    return rows


def _realtime(ns: list[int], quick: bool, figs: dict[str, Any], out: Out) -> None:
    out("real time at 100 Hz on 2 workers (zenoh peers); latency in-worker; busy: the worker's "
        "tick work, p50 per agent")
    out(f"  {'agents':>6} {'idle':>5} {'misses':>8} {'jitter p50/p99 ms':>18} "
        f"{'latency p50/p99 ms':>19} {'busy us/agent':>13}")
    largest = {"sleep": 0, "spin": 0}
    failed = {"sleep": False, "spin": False}
    workers = 2
    # the two idle modes side by side, size by size, so both see the machine in the same state
    for n in track(ns, "bench fleet: real time", describe=lambda n: f"{n} agents"):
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


def record_cost(nb: int, quick: bool, out: Out) -> dict[str, float]:
    """What the live record (:mod:`fta_hil.fleet.record`: the launcher's progress, a killed
    process's samples) costs a real-time worker of ``nb`` agents: its tick back to back with
    its samples in a record's mapped file and in plain memory (us per agent; interleaved
    rounds, the best of each), and the counter stores the loop makes after each tick (outside
    the tick), against an empty loop."""
    from fta_hil.fleet.record import create_record

    ticks, rounds = (100, 1) if quick else (300, 4)
    with tempfile.TemporaryDirectory() as tmp:
        plain, mapped = [], []
        for r in range(rounds):
            plain.append(tick_breakdown(nb, ticks, "back-to-back")["tick"])
            mapped.append(tick_breakdown(nb, ticks, "back-to-back",
                                         record=Path(tmp) / f"w{r}.record.npy")["tick"])
        c = create_record(Path(tmp) / "c.record.npy", 10, 1).counters
        n, reps = (20_000, 3) if quick else (200_000, 5)
        names = {"c": c, "k": 7, "m": 0}
        stores = _per_call_us("c[1] = m; c[2] = m; c[3] = k; c[4] = m; c[0] = k", names, n, reps)
        empty = _per_call_us("pass", names, n, reps)
    per_tick = max(0.0, stores - empty)
    fig = {"tick_with_record_us": min(mapped), "tick_without_record_us": min(plain),
           "record_over_plain": min(mapped) / min(plain), "counter_stores_us": per_tick,
           "counter_stores_over_tick": per_tick / (min(plain) * nb)}
    out(f"live record (progress, a killed process's samples), one worker of {nb} agents back to "
        f"back, best of {rounds}: us per agent and tick with the samples in the record "
        f"{fig['tick_with_record_us']:.1f}, in plain memory {fig['tick_without_record_us']:.1f} "
        f"(ratio {fig['record_over_plain']:.3f}); the counter stores after a tick "
        f"{per_tick:.3f} us = {100 * fig['counter_stores_over_tick']:.4f} % of the tick")
    return fig


def _breakdown(nb: int, quick: bool, ref: dict[str, float], out: Out) -> list[dict[str, Any]]:
    out(f"one real-time worker of {nb} agents (loopback mesh): us per agent and tick, by phase "
        f"(and the tick in reference-loop iterations)")
    out(f"  {'ticks':>12} " + " ".join(f"{p:>11}" for p in _PHASES) + f" {'tick':>7} {'ref. it.':>8}")
    rows = []
    for how in ("back-to-back", "sleep", "spin"):
        b = tick_breakdown(nb, 100 if quick else 300, how)
        rows.append({"agents": nb, "how": how, **b, "tick_reference_iterations": _ref_it(b["tick"], ref)})
        out(f"  {how:>12} " + " ".join(f"{b[p]:11.1f}" for p in _PHASES)
            + f" {b['tick']:7.1f} {_ref_it(b['tick'], ref):8.0f}")
    return rows


def _bare(rows: list[dict[str, Any]], quick: bool, ref: dict[str, float], out: Out) -> dict[str, Any]:
    """The bare agent-tick of the back-to-back row's work, and each row's tick as a multiple."""
    b = bare_agent_tick(rows[0]["messages"], n=2000 if quick else 20_000, repeats=3 if quick else 5)
    m = b["messages"]
    out("the same agent-tick bare: each part alone in a tight loop in this process, us")
    out(f"  {m:.2f} UDP sendto + recvfrom pairs on loopback (the frames an agent-tick sends) "
        f"x {b['udp_pair_us']:.2f} = {b['udp_us']:.2f}")
    out(f"  MAVLink encodes: ATTITUDE_QUATERNION {b['encode_attitude_quaternion_us']:.2f}, "
        f"SET_ATTITUDE_TARGET {b['encode_set_attitude_target_us']:.2f}, {m - 2:.2f} x ATTITUDE "
        f"{b['encode_attitude_us']:.2f} = {b['encode_us']:.2f}")
    out(f"  MAVLink decodes: ATTITUDE_QUATERNION {b['decode_attitude_quaternion_us']:.2f}, "
        f"SET_ATTITUDE_TARGET {b['decode_set_attitude_target_us']:.2f} = {b['decode_us']:.2f}")
    out(f"  firmware: set_attitude, 2 neighbour states, step = {b['firmware_us']:.2f}")
    out(f"  plant step = {b['plant_us']:.2f}")
    out(f"  bare agent-tick: {b['bare_us']:.2f} us ({_ref_it(b['bare_us'], ref):.0f} ref. it.)")
    ratios = {r["how"]: r["tick"] / b["bare_us"] for r in rows}
    for r in rows:
        r["tick_over_bare"] = ratios[r["how"]]
    out("  measured tick / bare: " + ", ".join(f"{how} {v:.2f}" for how, v in ratios.items()))
    return {**b, "bare_reference_iterations": _ref_it(b["bare_us"], ref), "tick_over_bare": ratios}


def _compiled(nb: int, quick: bool, ref: dict[str, float], out: Out) -> dict[str, Any]:
    cv = compiled_vs_pure(nb, 100 if quick else 300)
    out(f"the same worker, ticks back to back, in fresh processes ({cv['rounds']} rounds, "
        f"alternating): us per agent and tick")
    for which, label in (("installed", "compiled" if cv["compiled"] else "as installed"),
                         ("pure", "pure Python")):
        b = cv[which]
        b["tick_reference_iterations"] = _ref_it(b["tick"], ref)
        out(f"  {label:>12} " + " ".join(f"{b[p]:11.1f}" for p in _PHASES)
            + f" {b['tick']:7.1f} {b['tick_reference_iterations']:8.0f}")
    if cv["ratio"] is not None:
        out(f"  compiled / pure Python: {cv['ratio']:.2f} of the CPU per agent-tick")
    return cv


def _split(quick: bool, out: Out) -> list[dict[str, Any]]:
    from fta_hil.bench.split import measure_split_latency

    out("plants and controllers in two processes, 100 Hz: attitude -> command latency across "
        "processes")
    out(f"  {'agents':>6} {'unanswered':>10} {'latency p50/p99 ms':>19}")
    rows = []
    for n in ([4] if quick else [16, 32, 64, 128]):
        sc = ring_scenario(n)
        spec = spec_from_scenario(sc, duration=1.0, dt=0.01, mode="realtime",
                                  ports=PortPlan.free(n), protocol=sc.protocol, tlog=False)
        sp = measure_split_latency(spec, seconds=1.0 if quick else 3.0)
        rows.append(sp)
        out(f"  {n:6d} {100 * sp['miss_fraction']:9.2f}% {sp['latency_p50_s'] * 1e3:8.3f} / "
            f"{sp['latency_p99_s'] * 1e3:7.3f}")
    return rows


def _listening(port: int) -> bool | None:
    """Whether a UDP socket is bound to ``port`` on 127.0.0.1 (Linux: ``/proc/net/udp``);
    None where that cannot be read."""
    try:
        lines = Path("/proc/net/udp").read_text().splitlines()[1:]
    except OSError:
        return None
    want = f"0100007F:{port:04X}"
    return any(ln.split()[1] == want for ln in lines if len(ln.split()) > 1)


def _wait_listening(spec: FleetSpec, external: list[int], procs: list[subprocess.Popen[str]]) -> None:
    """Until each program of ``procs`` (agent ``external[r]``'s controller) has bound its
    offboard port (60 s at most)."""
    deadline = time.monotonic() + 60.0
    for i, p in zip(external, procs, strict=True):
        port = spec.ports.vehicle(i).offboard_remote.port
        while not _listening(port):
            if _listening(port) is None:  # cannot tell: give it its start-up
                time.sleep(2.0)
                break
            if p.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"external controller of agent {i} did not start: "
                                   f"{p.communicate()[0][-800:]}")
            time.sleep(0.02)


def _external_run(n: int, external: list[int], mode: str, duration: float) -> dict[str, Any]:
    """One launch: a ring of ``n`` (one worker, loopback mesh) whose agents ``external`` are
    flown by ``examples/firmware_over_mavlink.py``, one process each, started first (in real
    time: until they listen, so that the fleet does not start without them; a lockstep fleet's
    pre-flight waits for their handshake anyway). ``agent_ticks_per_s``:
    over the worker's run phase less its pre-flight (the wait for the external controllers'
    handshake, which includes their start-up)."""
    sc = ring_scenario(n)
    spec = spec_from_scenario(
        sc, duration=duration, dt=0.01, transport="loopback", mode=mode,  # type: ignore[arg-type]
        ports=PortPlan.free(n), protocol=sc.protocol, tlog=False, external=external)
    procs: list[subprocess.Popen[str]] = []
    with tempfile.TemporaryDirectory() as d:
        spec_file = Path(d) / "spec.json"
        spec_file.write_text(spec.to_json())
        try:
            for i in external:
                procs.append(subprocess.Popen(
                    [sys.executable, str(EXAMPLE), "--spec", str(spec_file), "--agent", str(i),
                     "--idle-exit", "5" if mode == "lockstep" else "0.5"],
                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                    start_new_session=True))
            if mode == "realtime":
                _wait_listening(spec, external, procs)
            res = run_fleet(spec, Path(d) / "run", workers=1, compare=(mode == "lockstep"))
            outs = [p.communicate(timeout=60)[0] for p in procs]
        finally:
            stop_children(procs, grace=5.0)
    for i, p, text in zip(external, procs, outs, strict=True):
        if p.returncode != 0:
            raise RuntimeError(f"external controller of agent {i} exited {p.returncode}: "
                               f"{text[-800:]}")
    st = res.summary["workers_stats"][0]
    run_s = st["run_s"] - st["preflight_s"]
    return {"n": n, "external": list(external), "mode": mode, "ticks": spec.steps,
            "agent_ticks_per_s": n * spec.steps / run_s, "run_s": run_s,
            "preflight_s": st["preflight_s"], "equal": res.equal_to_reference,
            "realtime": res.summary["realtime"]}


def _externals_of(n: int, count: int) -> list[int]:
    """``count`` sign-law agents of a ring of ``n`` apart from each other (agent 0 is the
    Lipschitz one)."""
    return [1, n // 2 + 1][:count]


def external_controllers(*, quick: bool = False, out: Out = print,
                         repeats: int = 3) -> dict[str, Any]:
    """External controllers against in-fleet ones, each measured side by side in one run (a
    ring, one worker, loopback mesh; each external agent flown by
    ``examples/firmware_over_mavlink.py``, a pymavlink process):

    * ``realtime``: a 100 Hz fleet with 1 (full run: and 2) external agents; per row the
      attitude -> command latency p50/p99 of the in-fleet controllers and of the external ones
      (s), both from the vehicle's sample sent to the SET_ATTITUDE_TARGET with its
      ``time_boot_ms`` read by the vehicle, on the worker's clock
      (:class:`fta_hil.fleet.workers.RealtimeWorker`); the samples sent to the external
      controllers once armed and those answered before the next tick;
    * ``lockstep``: agent-ticks/s of the same fleet with 0, 1 and 2 external agents (the
      fleet waits for each external answer), launches interleaved, best and median of
      ``repeats`` (1 with ``quick``); ``ratio``: best against the best with none; ``equal``:
      every launch equal to the in-process reference bit for bit."""
    n = 8 if quick else 16  # one worker: pure Python at 32 agents overran half its ticks here
    reps = 1 if quick else repeats
    if not EXAMPLE.is_file():  # an install without the source tree's examples
        out(f"external controllers: skipped ({EXAMPLE} not found: run from a source checkout)")
        return {"agents": n, "skipped": f"{EXAMPLE} not found", "realtime": [], "lockstep": []}
    out(f"external controllers ({EXAMPLE.name}, a pymavlink process per external agent): "
        f"ring of {n}, 1 worker, loopback mesh")
    out("  real time, 100 Hz: attitude -> command latency (the vehicle's sample sent -> the "
        "SET_ATTITUDE_TARGET of its time_boot_ms read by the vehicle, worker's clock)")
    out(f"  {'external':>8} {'in-fleet p50/p99 ms':>20} {'external p50/p99 ms':>20} "
        f"{'answered':>14}  {'misses':>6}")
    rt_rows = []
    for count in ([1] if quick else [1, 2]):
        r = _external_run(n, _externals_of(n, count), "realtime", 1.0 if quick else 4.0)
        rt = r["realtime"]
        row = {"n": n, "external": r["external"], "ticks": r["ticks"],
               "in_fleet_latency_p50_s": rt["latency_p50_s"],
               "in_fleet_latency_p99_s": rt["latency_p99_s"],
               "external_latency_p50_s": _or_nan(rt["external_latency_p50_s"]),
               "external_latency_p99_s": _or_nan(rt["external_latency_p99_s"]),
               "external_samples": rt["external_samples"],
               "external_answered": rt["external_answered"],
               "miss_fraction": rt["miss_fraction"]}
        row["external_over_in_fleet_p50"] = (row["external_latency_p50_s"]
                                             / row["in_fleet_latency_p50_s"])
        rt_rows.append(row)
        out(f"  {r['external']!s:>8} {row['in_fleet_latency_p50_s'] * 1e3:9.3f} / "
            f"{row['in_fleet_latency_p99_s'] * 1e3:7.3f} "
            f"{row['external_latency_p50_s'] * 1e3:9.3f} / "
            f"{row['external_latency_p99_s'] * 1e3:7.3f} "
            f"{row['external_answered']:6d} / {row['external_samples']:<6d} "
            f"{100 * row['miss_fraction']:5.2f}%")
    duration = 0.5 if quick else 2.0
    counts = (0, 1, 2)
    runs: dict[int, list[dict[str, Any]]] = {c: [] for c in counts}
    for _ in range(reps):  # interleaved: the machine's drift hits every case
        for c in counts:
            runs[c].append(_external_run(n, _externals_of(n, c), "lockstep", duration))
    out(f"  lockstep, {round(duration / 0.01)} ticks: agent-ticks/s of the run phase without "
        f"the pre-flight, best / median of {reps}")
    ls_rows = []
    for c in counts:
        rates = sorted(r["agent_ticks_per_s"] for r in runs[c])
        ls_rows.append({"n": n, "external": runs[c][0]["external"], "ticks": runs[c][0]["ticks"],
                        "agent_ticks_per_s": rates[-1],
                        "median_agent_ticks_per_s": rates[len(rates) // 2],
                        "all_agent_ticks_per_s": rates,
                        "equal": all(r["equal"] is True for r in runs[c])})
    for row in ls_rows:
        row["ratio"] = row["agent_ticks_per_s"] / ls_rows[0]["agent_ticks_per_s"]
        out(f"  {row['external']!s:>8} {row['agent_ticks_per_s']:9.0f} / "
            f"{row['median_agent_ticks_per_s']:9.0f} agent-ticks/s  {row['ratio']:5.2f} of none  "
            f"equal to reference: {row['equal']}")
    return {"agents": n, "realtime": rt_rows, "lockstep": ls_rows}


def _or_nan(v: float | None) -> float:
    return math.nan if v is None else float(v)


def run_bench_fleet(*, quick: bool = False, out: Out = print,
                    sizes: Sequence[int] | None = None, repeats: int = 3) -> dict[str, Any]:
    """Lockstep throughput (best and median of ``repeats`` launches per case: the machine is
    shared, a single run can be 2x off), real-time fleets of growing size, one worker's tick by
    phase against its bare cost (:func:`bare_agent_tick`), compiled against pure Python, the
    attitude -> command latency with plants and controllers in two processes
    (:mod:`fta_hil.bench.split`), external controllers against in-fleet ones
    (:func:`external_controllers`), and the CPython reference loop (:mod:`fta_hil.bench.floor`)
    at the start and at the end, in whose iterations the agent-tick figures are also given."""
    from bridge.accel import status

    figs: dict[str, Any] = {"lockstep": [], "realtime": [], "split": []}
    st = status()
    figs["compiled"] = st["compiled"]
    out(f"hot path: {'compiled (mypyc)' if st['compiled'] else st['reason']}")
    ref = reference_loop()
    out(reference_text(ref))
    figs["lockstep"] = _lockstep(quick, 1 if quick else repeats, ref, out)
    _realtime(list(sizes) if sizes is not None else ([8] if quick else [32, 64, 128, 192, 256]),
              quick, figs, out)
    nb = 16 if quick else 128
    figs["breakdown"] = _breakdown(nb, quick, ref, out)
    figs["record"] = record_cost(nb, quick, out)
    bare = _bare(figs["breakdown"], quick, ref, out)
    figs["compiled_vs_pure"] = _compiled(nb, quick, ref, out)
    figs["split"] = _split(quick, out)
    figs["external"] = external_controllers(quick=quick, out=out, repeats=repeats)
    end = reference_loop()
    out(reference_text(end) + " (again, at the end)")
    figs["floors"] = {"reference_loop": ref, "reference_loop_end": end, "bare_agent_tick": bare}
    return figs

"""Launch a virtual fleet as worker processes, stop them all, collect and check the result.

``run_fleet`` writes the spec, starts ``K`` worker processes (``python -m fta_hil.fleet.process``), each
running a contiguous block of agents, plus a Zenoh router session when the transport is Zenoh
and there is more than one worker; it waits for them, and stops every process it started (by
PID) if one fails, on a timeout or on Ctrl-C. The workers' trajectories are merged and compared
with the in-process reference fleet under the same wire model; the summary says whether they
are equal bit for bit.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fta_hil.core import so3
from fta_hil.core.metrics import convergence_time, lyapunov_v, max_pairwise_disagreement
from fta_hil.errors import ConfigError, FleetError
from fta_hil.fleet.spec import FleetSpec

__all__ = ["FleetResult", "reference_for", "run_fleet", "split_agents"]

Array = NDArray[np.float64]


def split_agents(n: int, workers: int) -> list[list[int]]:
    """``workers`` contiguous blocks of agents, sizes differing by at most one."""
    if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= n:
        raise ConfigError("workers", workers, f"an integer in [1, {n}] (one agent at least each)")
    base, extra = divmod(n, workers)
    out, s = [], 0
    for w in range(workers):
        m = base + (1 if w < extra else 0)
        out.append(list(range(s, s + m)))
        s += m
    return out


@dataclass
class FleetResult:
    spec: FleetSpec
    q: Array  # (steps+1, n, 4)
    omega: Array  # (steps, n, 3)
    wall_time: float
    equal_to_reference: bool | None
    max_diff_to_reference: float | None
    summary: dict[str, Any]
    #: real time: every attitude -> command latency sample and every tick's start jitter (s),
    #: all workers concatenated (also in ``timing.npz``); empty in lockstep
    latency: Array = field(default_factory=lambda: np.zeros(0))
    jitter: Array = field(default_factory=lambda: np.zeros(0))


def _free_tcp_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def _router(port: int) -> Iterator[None]:
    from bridge.mesh.zenoh_bus import run_router

    with run_router(f"tcp/127.0.0.1:{port}"):
        yield


def _stop(procs: list[subprocess.Popen[bytes]]) -> None:
    """Stop every child we started, by PID: SIGTERM, then SIGKILL after 3 s."""
    for p in procs:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + 3.0
    for p in procs:
        remaining = max(0.0, deadline - time.monotonic())
        try:
            p.wait(timeout=remaining)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signal.SIGKILL)
            p.wait()


def _agents_arg(block: list[int]) -> str:
    if block == list(range(block[0], block[-1] + 1)):
        return f"{block[0]}-{block[-1]}"
    return ",".join(str(i) for i in block)


def plan_workers(spec: FleetSpec, workers: int) -> list[list[int]]:
    """The agents of each worker process: ``workers`` blocks of the agents that are never killed,
    then one process per agent that is (so its kill stops nothing else)."""
    from fta_hil.fleet.fault_plan import Faults

    faults = Faults.from_dict(spec.faults)
    killed = [k.agent for k in faults.kills]
    rest = [i for i in range(spec.n) if i not in killed]
    blocks = [[rest[j] for j in b] for b in split_agents(len(rest), workers)]
    return blocks + [[k] for k in killed]


@dataclass
class _Proc:
    popen: subprocess.Popen[bytes]
    agents: list[int]
    result: Path
    traj: Path | None
    log: Any
    role: str = "worker"  # or "restart"
    killed_at: float | None = None


def run_fleet(spec: FleetSpec, out: Path, *, workers: int = 1, timeout: float | None = None,
              compare: bool = True, zenoh_mode: str = "peer",
              on_start: Callable[[Sequence[int]], None] | None = None) -> FleetResult:
    """Run the fleet; raise :class:`FleetError` (after stopping everything) if a worker fails.

    Zenoh: ``zenoh_mode="peer"`` (each worker listens on its own port and connects to the
    workers that host its agents' graph neighbours: Zenoh 1.x peers do not relay, so this is
    what lets neighbours hear each other) or ``"router"`` (one router session in the launcher,
    the workers its clients). ``on_start``, if given, is called with the workers' PIDs once
    they have all been started (e.g. to sample them from outside: ``fta-hil bench soak``).

    Real time: the workers set up, then start together (a start time the launcher hands out
    once every worker is ready). Faults (``spec.faults``, :mod:`fta_hil.fleet.fault_plan`): killed agents
    run in processes of their own, SIGKILLed on schedule and restarted from the attitude they
    had; the summary's ``faults`` section says who noticed, when, and whether the remaining graph
    stayed connected."""
    from fta_hil.fleet.fault_plan import Faults

    if zenoh_mode not in ("peer", "router"):
        raise ConfigError("zenoh_mode", zenoh_mode, "peer | router")
    if spec.transport in ("loopback", "can") and workers != 1:
        raise ConfigError("workers", workers, f"1 for transport {spec.transport!r} (its bus is "
                          "in-process: python-can 'virtual' / loopback); use zenoh for more")
    faults = Faults.from_dict(spec.faults)
    faults.check(n=spec.n, duration=spec.steps * spec.dt, mode=spec.mode, transport=spec.transport)
    blocks = plan_workers(spec, workers)
    realtime = spec.mode == "realtime"
    out.mkdir(parents=True, exist_ok=True)
    for stale in [*out.glob("worker*.ready"), out / "go", *out.glob("worker*.traj.npy"),
                  *out.glob("restart*.traj.npy")]:
        stale.unlink(missing_ok=True)
    spec_path = out / "spec.json"
    spec_path.write_text(spec.to_json())
    extra_of: list[list[str]] = [[] for _ in blocks]
    router_port = None
    if spec.transport == "zenoh" and zenoh_mode == "router":
        router_port = _free_tcp_port()
        extra_of = [["--zenoh-router", f"tcp/127.0.0.1:{router_port}"] for _ in blocks]
    elif spec.transport == "zenoh":
        wports = [_free_tcp_port() for _ in blocks]
        owner = {i: w for w, b in enumerate(blocks) for i in b}
        A = spec.graph().adjacency
        for w, b in enumerate(blocks):
            peers = sorted({owner[int(j)] for i in b
                            for j in A.indices[A.indptr[i]:A.indptr[i + 1]]} - {w})
            # connect from the higher-numbered worker only: one link per pair (a killed agent's
            # process comes last, so its restart connects to the others again)
            conn = [f"127.0.0.1:{wports[p]}" for p in peers if p < w]
            extra_of[w] = ["--zenoh-listen", f"127.0.0.1:{wports[w]}"] + (
                ["--zenoh-connect", ",".join(conn)] if conn else [])
    limit = timeout if timeout is not None else 120.0 + spec.steps * spec.n * 2e-3
    procs: list[_Proc] = []
    go = out / "go"
    fleet_t0: float | None = None
    kill_of = {k.agent: k for k in faults.kills}
    kills_done: dict[int, dict[str, Any]] = {}

    def launch(w: int, block: list[int], *, role: str = "worker",
               extra: tuple[str, ...] = (), spec_file: Path = spec_path) -> _Proc:
        name = f"worker{w}" if role == "worker" else f"restart{block[0]}"
        log = open(out / f"{name}.log", "wb")  # noqa: SIM115 (closed below)
        traj = out / f"{name}.traj.npy" if realtime else None
        cmd = [sys.executable, "-m", "fta_hil.fleet.process", "--spec", str(spec_file),
               "--agents", _agents_arg(block), "--result", str(out / f"{name}.npz"),
               "--tlog-dir", str(out / "tlog"), "--die-with-parent", str(os.getpid()),
               *extra_of[w], *extra]
        if traj is not None:
            cmd += ["--traj", str(traj)]
        if realtime and role == "worker":
            cmd += ["--ready-file", str(out / f"{name}.ready"), "--go-file", str(go)]
        pr = _Proc(subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT), block,
                   out / f"{name}.npz", traj, log, role)
        procs.append(pr)
        return pr

    t0 = time.perf_counter()
    ctx: contextlib.AbstractContextManager[None] = (
        _router(router_port) if router_port is not None else contextlib.nullcontext())
    try:
        with ctx:
            for w, block in enumerate(blocks):
                launch(w, block)
            if on_start is not None:
                on_start([p.popen.pid for p in procs])
            deadline = time.monotonic() + limit
            while True:
                failed = [p for p in procs if p.killed_at is None and p.popen.poll() not in (None, 0)]
                if failed:
                    p = failed[0]
                    tail = Path(p.log.name).read_text(errors="replace")[-1500:]
                    who = (f"worker {procs.index(p)}" if p.role == "worker"
                           else f"the restart of agent {p.agents[0]}")
                    raise FleetError(f"{who} (agents {_agents_arg(p.agents)}) exited with "
                                     f"{p.popen.returncode}:\n{tail}")
                if all(p.killed_at is not None or p.popen.poll() == 0 for p in procs) and (
                        len(kills_done) == len(kill_of)):
                    break
                now = time.monotonic()
                if now > deadline:
                    raise FleetError(f"fleet did not finish within {limit:.0f} s")
                if realtime and fleet_t0 is None and all(
                        (out / f"worker{w}.ready").exists() for w in range(len(blocks))):
                    fleet_t0 = now + 0.2
                    tmp = out / "go.tmp"
                    tmp.write_text(repr(fleet_t0))
                    tmp.replace(go)
                if fleet_t0 is not None:
                    for kl in faults.kills:
                        if kl.agent not in kills_done and now >= fleet_t0 + kl.at:
                            kills_done[kl.agent] = _kill_and_restart(
                                spec, kl, procs, blocks, out, fleet_t0, launch)
                time.sleep(0.001 if kill_of else 0.02)
    finally:
        _stop([p.popen for p in procs])
        for p in procs:
            p.log.close()
    wall = time.perf_counter() - t0
    q = np.full((spec.steps + 1, spec.n, 4), np.nan)
    omega = np.zeros((spec.steps, spec.n, 3))
    stats: list[dict[str, Any]] = []
    lat_parts: list[Array] = []
    jit_parts: list[Array] = []
    for p in procs:
        if p.killed_at is not None:
            assert p.traj is not None
            qk = np.load(p.traj)  # written row by row up to the kill
            q[:, p.agents] = np.where(np.isnan(q[:, p.agents]), qk, q[:, p.agents])
            continue
        z = np.load(p.result)
        st = json.loads(str(z["stats"]))
        st["role"] = p.role
        stats.append(st)
        first = int(st.get("timing", {}).get("first_tick", 0))
        if "latency" in z.files:
            lat_parts.append(np.asarray(z["latency"], dtype=np.float64))
            jit_parts.append(np.asarray(z["jitter"], dtype=np.float64)[first:])  # ticks it ran
        q[first:, p.agents] = z["q"][first:]
        omega[first:, p.agents] = z["omega"][first:]
    # an agent that was down: its body kept the attitude it had (rates zero)
    for row in range(1, spec.steps + 1):
        gap = np.isnan(q[row, :, 0])
        if gap.any():
            q[row, gap] = q[row - 1, gap]
    eq = diff = None
    if compare and not faults.active:
        ref = reference_for(spec)
        # the same quaternion up to sign (a real-time run may differ by more than rounding)
        sgn = np.where(np.sum(ref * q, axis=-1, keepdims=True) < 0, -1.0, 1.0)
        diff = float(np.max(np.abs(ref - sgn * q)))
        eq = bool(np.array_equal(ref, q))
    summary = _summary(spec, q, wall, stats, eq, diff, workers)
    if faults.active:
        summary["faults"] = _fault_report(spec, faults, kills_done, stats, fleet_t0)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    np.savez_compressed(out / "trajectory.npz", q=q, omega=omega,
                        x=so3.quat_log(q, libm=True), t=np.arange(spec.steps + 1) * spec.dt)
    latency = np.concatenate(lat_parts) if lat_parts else np.zeros(0)
    jitter = np.concatenate(jit_parts) if jit_parts else np.zeros(0)
    if realtime:
        np.savez_compressed(out / "timing.npz", latency=latency, jitter=jitter)
    return FleetResult(spec, q, omega, wall, eq, diff, summary, latency, jitter)


#: A restarted agent's process is started at the kill, loads its modules, and joins the mesh
#: (sockets, Zenoh session, liveliness token) this long before its restart time.
_RESTART_LEAD_S = 0.15


def _kill_and_restart(spec: FleetSpec, kill: Any, procs: list[_Proc], blocks: list[list[int]],
                      out: Path, fleet_t0: float, launch: Any) -> dict[str, Any]:
    """SIGKILL the process of ``kill.agent``; start its replacement (which sleeps until shortly
    before the restart time, then joins from the attitude the body kept)."""
    from dataclasses import replace

    p = next(pr for pr in procs if pr.agents == [kill.agent] and pr.role == "worker")
    with contextlib.suppress(ProcessLookupError):
        os.kill(p.popen.pid, signal.SIGKILL)
    t_kill = time.monotonic()
    p.popen.wait()
    p.killed_at = t_kill
    rep: dict[str, Any] = {"agent": kill.agent, "at": kill.at, "restart": kill.restart,
                           "pid": p.popen.pid, "killed_s": t_kill - fleet_t0}
    if kill.restart is None:
        return rep
    assert p.traj is not None
    qk = np.load(p.traj)[:, 0]
    done = np.flatnonzero(~np.isnan(qk[:, 0]))
    last = qk[done[-1]]
    rep["ticks_before_kill"] = int(done[-1])
    x0 = [list(r) for r in spec.x0]
    x0[kill.agent] = [float(v) for v in so3.quat_log(last[None, :], libm=True)[0]]
    rspec = replace(spec, x0=x0)
    rpath = out / f"spec_restart{kill.agent}.json"
    rpath.write_text(rspec.to_json())
    first = round(kill.restart / spec.dt)
    w = next(i for i, b in enumerate(blocks) if b == [kill.agent])
    launch(w, [kill.agent], role="restart", spec_file=rpath,
           extra=("--start-at", repr(fleet_t0), "--first-tick", str(first),
                  "--not-before", repr(fleet_t0 + kill.restart - _RESTART_LEAD_S)))
    rep["restart_tick"] = first
    return rep


def _fault_report(spec: FleetSpec, faults: Any, kills: dict[int, dict[str, Any]],
                  stats: list[dict[str, Any]], fleet_t0: float | None) -> dict[str, Any]:
    """Who noticed each death and return, when (in control periods), and the remaining graph."""
    from fta_hil.fleet.fault_plan import remaining_components

    g = spec.graph()
    A = g.adjacency
    h = spec.dt
    rep: dict[str, Any] = {"drop": faults.drop, "delay_s": faults.delay, "seed": faults.seed}
    mesh = [st.get("mesh", {}) for st in stats]
    rep["mesh_seen"] = int(sum(m.get("fault_seen", 0) for m in mesh))
    rep["mesh_dropped"] = int(sum(m.get("fault_dropped", 0) for m in mesh))
    rep["mesh_delayed"] = int(sum(m.get("fault_delayed", 0) for m in mesh))
    out = []
    for agent, kr in sorted(kills.items()):
        nbrs = [int(j) for j in A.indices[A.indptr[agent]:A.indptr[agent + 1]]]
        t_kill = (fleet_t0 or 0.0) + kr["killed_s"]
        t_back = None if kr.get("restart") is None else (fleet_t0 or 0.0) + kr["restart"]
        gone: dict[str, float | None] = {}
        back: dict[str, float | None] = {}
        for j in nbrs:
            st = next((s for s in stats if j in s["agents"] and s.get("role") == "worker"), None)
            evs = [] if st is None else [e for e in st.get("liveliness", []) if e["agent"] == agent]
            dead = [e["t"] for e in evs if not e["alive"] and e["t"] >= t_kill - 0.05]
            gone[str(j)] = (dead[0] - t_kill) / h if dead else None
            if t_back is not None:
                alive = [e["t"] for e in evs if e["alive"] and dead and e["t"] > dead[0]]
                back[str(j)] = (alive[0] - t_back) / h if alive else None
        comps = remaining_components(g, {agent})
        item = dict(kr)
        item.update({
            "neighbours": nbrs,
            "noticed_after_periods": gone,
            "max_noticed_after_periods": max((v for v in gone.values() if v is not None),
                                             default=None),
            "all_noticed": all(v is not None for v in gone.values()),
            "remaining_graph_connected": len(comps) == 1,
            "remaining_components": comps,
        })
        if t_back is not None:
            item["rejoin_seen_after_restart_periods"] = back
            item["rejoined"] = all(v is not None for v in back.values())
        out.append(item)
    rep["kills"] = out
    return rep


def reference_for(spec: FleetSpec) -> Array:
    """The in-process reference's quaternions for ``spec`` under its wire model."""
    from bridge.mesh.base import INT16
    from firmware_model.params import ParamStore
    from fta_hil.fleet.reference import ReferenceFleet, WireModel

    g = spec.graph()
    stores = [ParamStore(p) for p in spec.params]
    rt = INT16.roundtrip if spec.transport == "can" else None

    def roundtrip(a: float, b: float, c: float) -> tuple[float, float, float]:
        assert rt is not None
        return rt((a, b, c))

    wire = WireModel.mavlink(roundtrip if rt is not None else None)
    fleet = ReferenceFleet.build(g, None, np.asarray(spec.x0), dt=spec.dt, stores=stores, wire=wire)
    out = np.empty((spec.steps + 1, g.n, 4))
    out[0] = fleet.q
    for k in range(spec.steps):
        fleet.step()
        out[k + 1] = fleet.q
    return out


_REJECTIONS = ("unsigned_rejected", "bad_signature", "replayed")


def signing_summary(spec: FleetSpec, stats: list[dict[str, Any]]) -> dict[str, Any]:
    """Signing on/off and, per vehicle (by agent, with its sysid and MAVLink network), the
    frames its vehicle refused as unsigned, badly signed or replayed (and the same for its
    offboard link), with totals."""
    vehicles = sorted((v for st in stats for v in st.get("vehicles", [])),
                      key=lambda v: int(v["agent"]))
    per: list[dict[str, Any]] = []
    total = dict.fromkeys(_REJECTIONS, 0)
    for v in vehicles:
        own = {k: int(v.get(k, 0)) for k in _REJECTIONS}
        off = {k: int(v.get("offboard", {}).get(k, 0)) for k in _REJECTIONS}
        for k in _REJECTIONS:
            total[k] += own[k] + off[k]
        per.append({"agent": int(v["agent"]), "sysid": int(v["sysid"]),
                    "network": int(v["network"]), **own, "offboard": off})
    return {"enabled": spec.signing_key_file is not None, "key_file": spec.signing_key_file,
            "rejected_total": total, "vehicles": per}


def _summary(spec: FleetSpec, q: Array, wall: float, stats: list[dict[str, Any]],
             eq: bool | None, diff: float | None, workers: int) -> dict[str, Any]:
    from fta_hil.core.protocols import Protocol
    from fta_hil.core.theory import assess

    x = so3.quat_log(q, libm=True)
    g = spec.graph()
    t = np.arange(spec.steps + 1, dtype=np.float64) * spec.dt
    dis = np.array([max_pairwise_disagreement(xk) for xk in x], dtype=np.float64)
    V = np.array([lyapunov_v(g, xk) for xk in x])
    laws = [int(p.get("FTA_LAW", 0)) for p in spec.params]
    proto_n = int(spec.params[0].get("FTA_PROTOCOL", 1))
    if proto_n == 1:
        lip = [i for i, law in enumerate(laws) if law != 0]
        proto = Protocol.protocol1(g.n, lipschitz_agents=lip,
                                   gain=min(p["FTA_GAIN"] for p in spec.params))
    else:
        proto = Protocol.protocol2(g.n, gain=min(p["FTA_GAIN"] for p in spec.params))
    verdict = assess(g, proto, np.asarray(spec.x0))
    gmax = max(p["FTA_GAIN"] for p in spec.params)
    tol = 20.0 * spec.dt * gmax
    T = convergence_time(t, dis, tol)
    agent_ticks = spec.n * spec.steps
    timing = [st["timing"] for st in stats if "timing" in st]
    rt: dict[str, Any] | None = None
    if timing:
        rt = {
            "deadline_misses": int(sum(t_["deadline_misses"] for t_ in timing)),
            "skipped_ticks": int(sum(t_.get("skipped_ticks", 0) for t_ in timing)),
            "miss_fraction": float(sum(t_["deadline_misses"] for t_ in timing)
                                   / sum(t_["ticks"] for t_ in timing)),
            "jitter_p50_s": float(max(t_["jitter_p50_s"] for t_ in timing)),
            "jitter_p99_s": float(max(t_["jitter_p99_s"] for t_ in timing)),
            "busy_p50_s": float(max(t_["busy_p50_s"] for t_ in timing)),
            "busy_p99_s": float(max(t_["busy_p99_s"] for t_ in timing)),
            "latency_p50_s": float(max(t_["latency_p50_s"] for t_ in timing)),
            "latency_p99_s": float(max(t_["latency_p99_s"] for t_ in timing)),
            "note": "worst worker per statistic; latency = ATTITUDE_QUATERNION sent -> its "
                    "SET_ATTITUDE_TARGET received by the vehicle (same worker)",
        }
    return {
        "mode": spec.mode,
        "transport": spec.transport,
        "workers": workers,
        "agents": spec.n,
        "dt": spec.dt,
        "steps": spec.steps,
        "theory": {"summary": verdict.summary, "theorem1": verdict.theorem1,
                   "theorem2": verdict.theorem2, "bound": verdict.bound},
        "tol": tol,
        "convergence_time": T,
        "within_bound": None if verdict.bound is None or T is None else bool(T <= verdict.bound),
        "initial_disagreement": float(dis[0]),
        "final_disagreement": float(dis[-1]),
        "final_V": float(V[-1]),
        "equal_to_reference": eq,
        "max_abs_diff_to_reference": diff,
        "wall_time_s": wall,
        "agent_ticks_per_s": agent_ticks / wall if wall > 0 else math.nan,
        # every worker's hot path compiled (mypyc) or not: see bridge.accel
        "compiled": all(bool(st.get("compiled", False)) for st in stats) if stats else None,
        "realtime": rt,
        "signing": signing_summary(spec, stats),
        "workers_stats": stats,
    }

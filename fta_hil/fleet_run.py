"""Launch a virtual fleet as worker processes, stop them all, collect and check the result.

``run_fleet`` writes the spec, starts ``K`` worker processes (``python -m fta_hil.worker``), each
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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import so3
from .errors import ConfigError
from .fleet import FleetError, FleetSpec
from .metrics import convergence_time, lyapunov_v, max_pairwise_disagreement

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


def run_fleet(spec: FleetSpec, out: Path, *, workers: int = 1, timeout: float | None = None,
              compare: bool = True, zenoh_mode: str = "peer",
              on_start: Callable[[Sequence[int]], None] | None = None) -> FleetResult:
    """Run the fleet; raise :class:`FleetError` (after stopping everything) if a worker fails.

    Zenoh: ``zenoh_mode="peer"`` (each worker listens on its own port and connects to the
    workers that host its agents' graph neighbours: Zenoh 1.x peers do not relay, so this is
    what lets neighbours hear each other) or ``"router"`` (one router session in the launcher,
    the workers its clients). ``on_start``, if given, is called with the workers' PIDs once
    they have all been started (e.g. to sample them from outside: ``fta-hil bench soak``)."""
    if zenoh_mode not in ("peer", "router"):
        raise ConfigError("zenoh_mode", zenoh_mode, "peer | router")
    if spec.transport in ("loopback", "can") and workers != 1:
        raise ConfigError("workers", workers, f"1 for transport {spec.transport!r} (its bus is "
                          "in-process: python-can 'virtual' / loopback); use zenoh for more")
    blocks = split_agents(spec.n, workers)
    out.mkdir(parents=True, exist_ok=True)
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
            # connect from the higher-numbered worker only: one link per pair
            conn = [f"127.0.0.1:{wports[p]}" for p in peers if p < w]
            extra_of[w] = ["--zenoh-listen", f"127.0.0.1:{wports[w]}"] + (
                ["--zenoh-connect", ",".join(conn)] if conn else [])
    limit = timeout if timeout is not None else 120.0 + spec.steps * spec.n * 2e-3
    procs: list[subprocess.Popen[bytes]] = []
    logs = []
    t0 = time.perf_counter()
    ctx: contextlib.AbstractContextManager[None] = (
        _router(router_port) if router_port is not None else contextlib.nullcontext())
    try:
        with ctx:
            for w, block in enumerate(blocks):
                log = open(out / f"worker{w}.log", "wb")  # noqa: SIM115 (closed below)
                logs.append(log)
                cmd = [sys.executable, "-m", "fta_hil.worker", "--spec", str(spec_path),
                       "--agents", f"{block[0]}-{block[-1]}", "--result", str(out / f"worker{w}.npz"),
                       "--tlog-dir", str(out / "tlog"), "--die-with-parent", str(os.getpid()),
                       *extra_of[w]]
                procs.append(subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT))
            if on_start is not None:
                on_start([p.pid for p in procs])
            deadline = time.monotonic() + limit
            while any(p.poll() is None for p in procs):
                failed = [p for p in procs if p.poll() not in (None, 0)]
                if failed:
                    break
                if time.monotonic() > deadline:
                    raise FleetError(f"fleet did not finish within {limit:.0f} s")
                time.sleep(0.02)
            bad = [(w, p.returncode) for w, p in enumerate(procs) if p.poll() not in (None, 0)]
            if bad:
                w, rc = bad[0]
                tail = (out / f"worker{w}.log").read_text(errors="replace")[-1500:]
                raise FleetError(f"worker {w} exited with {rc}:\n{tail}")
    finally:
        _stop(procs)
        for log in logs:
            log.close()
    wall = time.perf_counter() - t0
    qs, ws, stats = [], [], []
    for w in range(len(blocks)):
        z = np.load(out / f"worker{w}.npz")
        qs.append(z["q"])
        ws.append(z["omega"])
        stats.append(json.loads(str(z["stats"])))
    q = np.concatenate(qs, axis=1)
    omega = np.concatenate(ws, axis=1)
    eq = diff = None
    if compare:
        ref = reference_for(spec)
        # the same quaternion up to sign (a real-time run may differ by more than rounding)
        sgn = np.where(np.sum(ref * q, axis=-1, keepdims=True) < 0, -1.0, 1.0)
        diff = float(np.max(np.abs(ref - sgn * q)))
        eq = bool(np.array_equal(ref, q))
    summary = _summary(spec, q, wall, stats, eq, diff, workers)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    np.savez_compressed(out / "trajectory.npz", q=q, omega=omega,
                        x=so3.quat_log(q, libm=True), t=np.arange(spec.steps + 1) * spec.dt)
    return FleetResult(spec, q, omega, wall, eq, diff, summary)


def reference_for(spec: FleetSpec) -> Array:
    """The in-process reference's quaternions for ``spec`` under its wire model."""
    from bridge.mesh.base import INT16
    from firmware_model.params import ParamStore

    from .reference import ReferenceFleet, WireModel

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


def _summary(spec: FleetSpec, q: Array, wall: float, stats: list[dict[str, Any]],
             eq: bool | None, diff: float | None, workers: int) -> dict[str, Any]:
    from .protocols import Protocol
    from .theory import assess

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
            "miss_fraction": float(sum(t_["deadline_misses"] for t_ in timing)
                                   / sum(t_["ticks"] for t_ in timing)),
            "jitter_p50_s": float(max(t_["jitter_p50_s"] for t_ in timing)),
            "jitter_p99_s": float(max(t_["jitter_p99_s"] for t_ in timing)),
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
        "realtime": rt,
        "workers_stats": stats,
    }

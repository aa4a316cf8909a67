"""Plants and controllers in different processes: the attitude -> command latency across processes.

A fleet worker runs each agent's plant and controller back to back in one process. A HIL rig
often splits them: the plant simulator on one machine (or process), the flight controllers on
another, joined by their MAVLink offboard links, as PX4 SITL and an offboard computer are. This
module measures that arrangement on this machine:

* the *plant side* (the caller's process) runs the vehicles in real time: each tick every
  plant advances, and its vehicle sends ATTITUDE_QUATERNION on the offboard link; then it waits
  for the answers until the next tick is due;
* the *controller side* (``python -m fta_hil.split``, one process) serves every offboard link
  and firmware controller, event-driven: ``poll(2)`` on all offboard sockets, and each sample
  that arrives is answered at once (the controllers share an in-process loopback mesh).

The latency of one sample is the time from its ATTITUDE_QUATERNION leaving the plant side to
the SET_ATTITUDE_TARGET that answers it (the same ``time_boot_ms``) arriving there, both read on
the plant side's clock. A sample unanswered when the next tick is due counts as a miss.
"""

from __future__ import annotations

import argparse
import math
import os
import select
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from .fleet import FleetSpec, LocalAgent, mavlink_address

__all__ = ["measure_split_latency"]


def _controllers(spec: FleetSpec, ready: Path, seconds: float) -> int:
    """The controller side: every agent's offboard link and controller, event-driven."""
    from bridge.mesh.loopback import LoopbackBus, LoopbackHub
    from bridge.offboard import OffboardLink
    from firmware_model.controller import Controller
    from firmware_model.params import ParamStore

    g = spec.graph()
    A = g.adjacency
    bus = LoopbackBus(LoopbackHub())
    links: dict[int, tuple[int, OffboardLink, Controller]] = {}
    poller = select.poll()
    try:
        for i in range(spec.n):
            ports = spec.ports.vehicle(i)
            nb = [int(j) for j in A.indices[A.indptr[i]:A.indptr[i + 1]]]
            ctrl = Controller(i, ParamStore(spec.params[i]), capacity=max(1, len(nb)))
            for j, w in zip(nb, A.data[A.indptr[i]:A.indptr[i + 1]], strict=True):
                ctrl.add_neighbour(j, float(w))
            bus.attach(i, nb)
            off = OffboardLink(mavlink_address(i)[0], ports.offboard_remote, ports.offboard_local)
            links[off.udp.sock.fileno()] = (i, off, ctrl)
            poller.register(off.udp.sock.fileno(), select.POLLIN)
        ready.write_text(str(os.getpid()))
        ms_per_tick = spec.dt * 1000.0
        end = time.monotonic() + seconds
        newest = 1 << 32  # take() reads to the newest waiting sample (stamps are u32)
        while time.monotonic() < end:
            for fd, _ in poller.poll(2):
                i, off, ctrl = links[fd]
                s = off.take(newest)
                if s is None:
                    continue
                tick = round(s.time_boot_ms / ms_per_tick)
                q = s.q
                if ctrl.set_attitude(q[0], q[1], q[2], q[3]):
                    x = ctrl.x
                    bus.publish(i, tick, (x[0], x[1], x[2]))
                update = ctrl.table.update
                for m in bus.poll(i):
                    x = m.x
                    update(m.sender, x[0], x[1], x[2], tick)
                off.send_rates(s.time_boot_ms, ctrl.step(tick))
    finally:
        for _, off, _ in links.values():
            off.close()
        bus.close()
    return 0


def measure_split_latency(spec: FleetSpec, *, seconds: float = 3.0) -> dict[str, Any]:
    """Run ``spec``'s plants here and its controllers in a child process for ``seconds`` of
    real time at ``1/spec.dt`` Hz; return latency percentiles (s), misses and counts."""
    from dataclasses import replace

    spec = replace(spec, mode="realtime", tlog=False)
    steps = max(1, round(seconds / spec.dt))
    with tempfile.TemporaryDirectory() as d:
        spec_path = Path(d) / "spec.json"
        spec_path.write_text(spec.to_json())
        ready = Path(d) / "ready"
        agents: list[LocalAgent] = []
        child: subprocess.Popen[bytes] | None = None
        try:
            g = spec.graph()
            for i in range(spec.n):
                a = LocalAgent(i, spec, g, None)
                a.offboard.close()  # the controller side owns that port
                agents.append(a)
            child = subprocess.Popen(
                [sys.executable, "-m", "fta_hil.split", "--spec", str(spec_path), "--ready",
                 str(ready), "--seconds", str(seconds + 5.0)],
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            deadline = time.monotonic() + 30.0
            while not ready.exists():
                if child.poll() is not None or time.monotonic() > deadline:
                    err = child.stderr.read().decode(errors="replace") if child.stderr else ""
                    raise RuntimeError(f"controller process did not start: {err[-800:]}")
                time.sleep(0.01)
            return _plant_loop(spec, agents, steps)
        finally:
            for a in agents:
                a.vehicle.close()
            if child is not None:  # stopped by its PID, reaped
                if child.poll() is None:
                    child.terminate()
                try:
                    child.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    child.kill()
                    child.wait()


def _plant_loop(spec: FleetSpec, agents: list[LocalAgent], steps: int) -> dict[str, Any]:
    h = spec.dt
    now = time.monotonic
    poller = select.poll()
    by_fd = {}
    for r, a in enumerate(agents):
        fd = a.vehicle.links[0].udp.sock.fileno()
        poller.register(fd, select.POLLIN)
        by_fd[fd] = r
    lat: list[float] = []
    misses = 0
    warmup = min(steps // 5, 50)  # the first ticks load caches and the child's code paths
    t0 = now() + 0.1
    for k in range(steps):
        due = t0 + k * h
        while now() < due:
            time.sleep(min(3e-4, max(0.0, due - now())))
        t = k * h
        ms = round((t + h) * 1000.0)
        sent = [0.0] * len(agents)
        for r, a in enumerate(agents):
            v = a.vehicle
            a.plant.step(h, v.applied_rates())
            v.service(t + h)
            v.send_attitude_quaternion(only="offboard")
            sent[r] = now()
        waiting = set(range(len(agents)))
        nxt = due + h
        while waiting:
            left = nxt - now()
            if left <= 0:
                break
            for fd, _ in poller.poll(max(0, int(left * 1000.0))):
                r = by_fd[fd]
                v = agents[r].vehicle
                if v.take_setpoint(ms) and r in waiting:
                    waiting.discard(r)
                    if k >= warmup:
                        lat.append(now() - sent[r])
        if k >= warmup:
            misses += len(waiting)
    arr = np.asarray(lat) if lat else np.array([math.nan])
    samples = (steps - warmup) * len(agents)
    return {"agents": len(agents), "ticks": steps - warmup, "samples": samples,
            "answered": len(lat), "misses": misses, "miss_fraction": misses / max(1, samples),
            "latency_p50_s": float(np.nanpercentile(arr, 50)),
            "latency_p99_s": float(np.nanpercentile(arr, 99)),
            "latency_max_s": float(np.nanmax(arr))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fta_hil.split", description="the controller side")
    ap.add_argument("--spec", type=Path, required=True)
    ap.add_argument("--ready", type=Path, required=True)
    ap.add_argument("--seconds", type=float, required=True)
    a = ap.parse_args(argv)
    return _controllers(FleetSpec.from_json(a.spec.read_text()), a.ready, a.seconds)


if __name__ == "__main__":
    sys.exit(main())

"""Plants and controllers in different processes: the attitude -> command latency across processes.

A fleet worker runs each agent's plant and controller back to back in one process. A HIL rig
often splits them: the plant simulator on one machine (or process), the flight controllers on
another, joined by their MAVLink offboard links, as PX4 SITL and an offboard computer are. This
module measures that arrangement on this machine:

* the *plant side* (the caller's process) runs the vehicles in real time: each tick every
  plant advances, and its vehicle sends ATTITUDE_QUATERNION on the offboard link; then it waits
  for the answers until the next tick is due;
* the *controller side* (``python -m fta_hil.bench.split``, one process) serves every offboard link
  and firmware controller, event-driven: ``epoll`` on all offboard sockets; the samples waiting
  at a wake-up are answered together, phase by phase (read, one mesh batch, step, answer; the
  controllers share an in-process loopback mesh). Each controller flies PX4's handshake as the
  fleet's own do (a setpoint, then :meth:`~bridge.mavlink.offboard.OffboardLink.keep_ready`:
  OFFBOARD, then arming), so the vehicles apply its rates once armed in OFFBOARD.

With two or more CPUs each side keeps a CPU of its own, as two computers would (see
:func:`_own_cpu`).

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

from fta_hil.fleet.agent import Agent, build_agent
from fta_hil.fleet.spec import FleetSpec, mavlink_address

__all__ = ["measure_split_latency"]


class _Poller:
    """Readiness of many sockets: epoll where there is one (its cost grows with the sockets that
    are ready, not with all of them, as poll(2)'s does), else poll. ``poll(timeout)`` in s."""

    def __init__(self) -> None:
        self._ep = select.epoll() if hasattr(select, "epoll") else None
        self._p = select.poll() if self._ep is None else None

    def register(self, fd: int) -> None:
        if self._ep is not None:
            self._ep.register(fd, select.EPOLLIN)
        else:
            assert self._p is not None
            self._p.register(fd, select.POLLIN)

    def poll(self, timeout: float) -> list[tuple[int, int]]:
        if self._ep is not None:
            return self._ep.poll(max(0.0, timeout))
        assert self._p is not None
        return self._p.poll(max(0, int(timeout * 1000.0)))

    def close(self) -> None:
        if self._ep is not None:
            self._ep.close()


def _own_cpu(side: int) -> set[int] | None:
    """Keep this process on a CPU of its own (``side`` 0: the plant side, 1: the controllers),
    as two computers would be, when the machine has two or more; return the CPUs it had
    (None: nothing changed). Left alone, the scheduler puts a process woken by a datagram on
    the sender's CPU (wake-affine), where it waits until the sender sleeps: on this 2-vCPU
    machine that added about 1 ms to every tick's first answer."""
    if not hasattr(os, "sched_getaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        return None
    os.sched_setaffinity(0, {cpus[side % len(cpus)]})
    return set(cpus)


def _controllers(spec: FleetSpec, ready: Path, seconds: float) -> int:
    """The controller side: every agent's offboard link and controller, event-driven."""
    _own_cpu(1)
    from bridge.mavlink.offboard import OffboardLink
    from bridge.mesh.loopback import LoopbackBus, LoopbackHub
    from firmware_model.controller import Controller
    from firmware_model.params import ParamStore

    g = spec.graph()
    A = g.csr
    bus = LoopbackBus(LoopbackHub())
    links: dict[int, tuple[int, OffboardLink, Controller]] = {}
    poller = _Poller()
    try:
        for i in range(spec.n):
            ports = spec.ports.vehicle(i)
            nb = [int(j) for j in A.indices[A.indptr[i]:A.indptr[i + 1]]]
            ctrl = Controller(i, ParamStore(spec.params[i]), capacity=max(1, len(nb)))
            for j, w in zip(nb, A.data[A.indptr[i]:A.indptr[i + 1]], strict=True):
                ctrl.add_neighbour(j, float(w))
            bus.attach(i, nb)
            off = OffboardLink(mavlink_address(i)[0], ports.offboard_remote, ports.offboard_local)
            links[off.udp.fileno()] = (i, off, ctrl)
            poller.register(off.udp.fileno())
        ready.write_text(str(os.getpid()))
        ms_per_tick = spec.dt * 1000.0
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            # the samples that are waiting, phase by phase (one mesh batch for all of them):
            # read, publish the states, take the neighbours', step and answer
            batch = []
            states: dict[int, list[tuple[int, tuple[float, float, float]]]] = {}
            for fd, _ in poller.poll(0.002):
                i, off, ctrl = links[fd]
                s = off.take(0)  # the first sample waiting; a backlog stays ready for the next poll
                if s is None:
                    continue
                tick = round(s.time_boot_ms / ms_per_tick)
                q = s.q
                if ctrl.set_attitude(q[0], q[1], q[2], q[3]):
                    x = ctrl.x
                    states.setdefault(tick, []).append((i, (x[0], x[1], x[2])))
                batch.append((i, off, ctrl, s.time_boot_ms, tick))
            if not batch:
                continue
            for tick, st in states.items():
                bus.publish_many(tick, st)
            heard = bus.poll_many([b[0] for b in batch])
            for i, off, ctrl, ms, tick in batch:
                update = ctrl.table.update
                for m in heard[i]:
                    xj = m.x
                    update(m.sender, xj[0], xj[1], xj[2], tick)
                off.send_rates(ms, ctrl.step(tick))
                if not off.ready:  # PX4's handshake: the setpoint streams, then OFFBOARD, arm
                    off.keep_ready(time.monotonic())
    finally:
        for _, off, _ in links.values():
            off.close()
        bus.close()
        poller.close()
    return 0


def measure_split_latency(spec: FleetSpec, *, seconds: float = 3.0) -> dict[str, Any]:
    """Run ``spec``'s plants here and its controllers in a child process for ``seconds`` of
    real time at ``1/spec.dt`` Hz; return latency percentiles (s), misses and counts, the
    fraction of agent-ticks after warm-up whose plant moved (``moving_fraction``: a non-zero
    rate applied) and how many vehicles were armed in OFFBOARD at the end (``ready_at_end``)."""
    from dataclasses import replace

    spec = replace(spec, mode="realtime", tlog=False)
    steps = max(1, round(seconds / spec.dt))
    with tempfile.TemporaryDirectory() as d:
        spec_path = Path(d) / "spec.json"
        spec_path.write_text(spec.to_json())
        ready = Path(d) / "ready"
        agents: list[Agent] = []
        child: subprocess.Popen[bytes] | None = None
        try:
            g = spec.graph()
            for i in range(spec.n):
                a = build_agent(i, spec, g, None)
                if a.offboard is not None:
                    a.offboard.close()  # the controller side owns that port
                agents.append(a)
            child = subprocess.Popen(
                [sys.executable, "-m", "fta_hil.bench.split", "--spec", str(spec_path), "--ready",
                 str(ready), "--seconds", str(seconds + 5.0)],
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            deadline = time.monotonic() + 30.0
            while not ready.exists():
                if child.poll() is not None or time.monotonic() > deadline:
                    err = child.stderr.read().decode(errors="replace") if child.stderr else ""
                    raise RuntimeError(f"controller process did not start: {err[-800:]}")
                time.sleep(0.01)
            had = _own_cpu(0)
            try:
                return _plant_loop(spec, agents, steps)
            finally:
                if had is not None:
                    os.sched_setaffinity(0, had)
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


def _plant_loop(spec: FleetSpec, agents: list[Agent], steps: int) -> dict[str, Any]:
    h = spec.dt
    now = time.monotonic
    poller = _Poller()
    by_fd = {}
    for r, a in enumerate(agents):
        fd = a.vehicle.offboard.udp.fileno()
        poller.register(fd)
        by_fd[fd] = r
    lat: list[float] = []
    misses = 0
    moving = 0  # agent-ticks whose plant moved (a non-zero rate applied: armed in OFFBOARD)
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
            w = v.applied_rates()
            a.plant.step(h, w)
            if k >= warmup and w != (0.0, 0.0, 0.0):
                moving += 1
            v.service(t + h)
            v.send_attitude_quaternion(only="offboard")
            sent[r] = now()
        waiting = set(range(len(agents)))
        nxt = due + h
        while waiting:
            left = nxt - now()
            if left <= 0:
                break
            for fd, _ in poller.poll(left):
                r = by_fd[fd]
                v = agents[r].vehicle
                if v.take_setpoint(ms) and r in waiting:
                    waiting.discard(r)
                    if k >= warmup:
                        lat.append(now() - sent[r])
        if k >= warmup:
            misses += len(waiting)
    poller.close()
    arr = np.asarray(lat) if lat else np.array([math.nan])
    samples = (steps - warmup) * len(agents)
    return {"agents": len(agents), "ticks": steps - warmup, "samples": samples,
            "answered": len(lat), "misses": misses, "miss_fraction": misses / max(1, samples),
            "moving_fraction": moving / max(1, samples),
            "ready_at_end": sum(a.vehicle.ready for a in agents),
            "latency_p50_s": float(np.nanpercentile(arr, 50)),
            "latency_p99_s": float(np.nanpercentile(arr, 99)),
            "latency_max_s": float(np.nanmax(arr))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fta_hil.bench.split", description="the controller side")
    ap.add_argument("--spec", type=Path, required=True)
    ap.add_argument("--ready", type=Path, required=True)
    ap.add_argument("--seconds", type=float, required=True)
    a = ap.parse_args(argv)
    return _controllers(FleetSpec.from_json(a.spec.read_text()), a.ready, a.seconds)


if __name__ == "__main__":
    sys.exit(main())

"""The fleet target: a 3-agent lockstep fleet (``paper-global``, implicit step, in-process
loopback mesh) with fuzz datagrams injected into every vehicle's ground-station port between
ticks; its trajectory must equal the reference fleet's bit for bit and converge."""

from __future__ import annotations

import random
import socket
import time
from typing import Any, cast

from fta_hil.fuzz.frames import MavFuzzer
from fta_hil.fuzz.report import BATCH_BOUND_S, TargetReport
from fta_hil.fuzz.udp import BIG_BUFFERS, param_violations

__all__ = ["fuzz_fleet"]


def fuzz_fleet(ticks: int, seed: int, *, per_tick: int = 4) -> TargetReport:
    """A 3-agent lockstep fleet (``paper-global``, implicit step, loopback mesh, in process)
    with ``per_tick`` fuzz datagrams sent to every vehicle's ground-station port between ticks
    (valid frames restricted so they leave the fleet's behaviour unchanged). The trajectory must
    equal the reference fleet's bit for bit, and the disagreement must shrink."""
    from bridge.mesh.loopback import LoopbackBus, LoopbackHub
    from fta_hil.core.protocols import Discretisation
    from fta_hil.core.scenarios import build_scenario
    from fta_hil.fleet.spec import PortPlan, spec_from_scenario
    from fta_hil.fleet.workers import LockstepWorker

    rep = TargetReport("fleet/gcs")
    rng = random.Random(f"fleet/{seed}")
    sc = build_scenario("paper-global")
    proto = sc.protocol.with_discretisation(Discretisation("implicit"))
    # the ports are not part of what the seed reproduces: two runs of one seed side by side
    # (the test suite's two processes) must not pick the same ones
    spec = spec_from_scenario(sc, duration=ticks * 0.01, dt=0.01, ports=PortPlan.free(3),
                              protocol=proto, tlog=False)
    bus = LoopbackBus(LoopbackHub())
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender.bind(("127.0.0.1", 0))
    t0 = time.perf_counter()
    try:
        with LockstepWorker(spec, [0, 1, 2], cast(Any, bus)) as w:
            _fuzzed_ticks(w, sender, rng, spec.steps, per_tick, rep)
            for a in w.agents:
                a.vehicle.poll(only="gcs")
            rep.wall_s = time.perf_counter() - t0
            _fleet_figures(w, rep)
            if w.tick == spec.steps:
                _fleet_verdict(w, spec, rep)
    finally:
        sender.close()
        bus.close()
    return rep


def _fuzzed_ticks(w: Any, sender: socket.socket, rng: random.Random, steps: int, per_tick: int,
                  rep: TargetReport) -> None:
    """Step the fleet ``steps`` times, ``per_tick`` fuzz datagrams to every vehicle's
    ground-station port before each tick."""
    fz = [MavFuzzer(rng, a.i + 1, safe=True, params=a.store) for a in w.agents]
    ports = [a.vehicle.gcs.udp.port for a in w.agents]
    for a in w.agents:
        a.vehicle.gcs.udp.set_buffer_sizes(BIG_BUFFERS)
    for r, a in enumerate(w.agents):
        w.q[0, r] = a.plant.q
    for _ in range(steps):
        for f, p in zip(fz, ports, strict=True):
            for _ in range(per_tick):
                d = f.datagram()
                sender.sendto(d.data, ("127.0.0.1", p))
                rep.frames += d.frames
                rep.datagrams += 1
                rep.valid_sent += len(d.valid)
        t_start = time.monotonic()
        try:
            w.step()
        except Exception as exc:
            rep.fail(f"tick {w.tick}: step raised {type(exc).__name__}: {exc}")
            break
        if time.monotonic() - t_start > BATCH_BOUND_S:
            rep.fail(f"tick {w.tick} took {time.monotonic() - t_start:.1f} s")


def _fleet_figures(w: Any, rep: TargetReport) -> None:
    """The vehicles' counters, summed; every agent's parameters still in range."""
    c = [a.vehicle.counters for a in w.agents]
    rep.rejects = {"vehicle.bad_frames": sum(x.bad_frames for x in c),
                   "vehicle.wrong_target": sum(x.wrong_target for x in c),
                   "vehicle.setpoints_rejected": sum(x.setpoints_rejected for x in c),
                   "vehicle.params_rejected": sum(x.params_rejected for x in c),
                   "vehicle.unsupported_commands": sum(x.unsupported_commands for x in c)}
    rep.counters = {"ticks": w.tick, "params_set": sum(x.params_set for x in c),
                    "commands": sum(x.commands for x in c)}
    for a in w.agents:
        bad = param_violations(a.store)
        if bad:
            rep.fail(f"agent {a.i}: " + "; ".join(bad))


def _fleet_verdict(w: Any, spec: Any, rep: TargetReport) -> None:
    """The trajectory equals the reference fleet's bit for bit, and the disagreement shrank."""
    import numpy as np

    from fta_hil.core import so3
    from fta_hil.core.metrics import max_pairwise_disagreement
    from fta_hil.fleet.launch import reference_for

    q = w.q
    ref = reference_for(spec, w.param_changes)  # any fuzzed PARAM_SET accepted, at its tick
    equal = bool(np.array_equal(q, ref))
    x = so3.quat_log(q, libm=True)
    dis0 = max_pairwise_disagreement(x[0])
    dis1 = max_pairwise_disagreement(x[-1])
    rep.counters["bit_equal_to_reference"] = int(equal)
    rep.notes.append(f"disagreement {dis0:.3f} rad at t = 0 -> {dis1:.2e} rad at "
                     f"t = {spec.steps * spec.dt:g} s; trajectory "
                     f"{'equals' if equal else 'DIFFERS from'} the reference bit for bit"
                     + ("" if equal else f" (max diff {float(np.max(np.abs(q - ref))):.3g})"))
    if not equal:
        rep.fail("the fuzzed fleet's trajectory differs from the reference")
    if not dis1 < 0.05 * dis0:
        rep.fail(f"final disagreement {dis1:.3g} rad is not small (initial {dis0:.3g} rad)")

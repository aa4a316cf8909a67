"""The two workers share a base (agents, bus, tlogs, the ground-station poll, the plants'
advance, close), not an inheritance in which real time pretends to be lockstep."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from bridge.mesh.loopback import LoopbackBus, LoopbackHub
from fta_hil.core.protocols import Discretisation
from fta_hil.core.scenarios import build_scenario
from fta_hil.errors import ConfigError
from fta_hil.fleet.spec import FleetSpec, PortPlan, spec_from_scenario
from fta_hil.fleet.workers import LockstepWorker, RealtimeWorker, _Worker


def _spec(mode: str) -> FleetSpec:
    sc = build_scenario("paper-global")
    proto = sc.protocol.with_discretisation(Discretisation("implicit"))
    return spec_from_scenario(sc, duration=0.05, dt=0.01, ports=PortPlan.free(sc.graph.n),
                              protocol=proto, tlog=False, mode=mode)  # type: ignore[arg-type]


def test_real_time_is_not_a_kind_of_lockstep() -> None:
    assert not issubclass(RealtimeWorker, LockstepWorker)
    assert issubclass(RealtimeWorker, _Worker) and issubclass(LockstepWorker, _Worker)


@pytest.mark.parametrize("worker", [LockstepWorker, RealtimeWorker])
def test_both_workers_check_the_shared_settings_alike(worker: type[_Worker]) -> None:
    spec = _spec("lockstep" if worker is LockstepWorker else "realtime")
    for bad, match in ((replace(spec, idle="nap"), "idle = 'nap'"),  # type: ignore[arg-type]
                       (replace(spec, speed_factor=-1.0), "speed_factor = -1.0"),
                       (replace(spec, dt=5e-4), r"dt = 0\.0005")):
        bus = LoopbackBus(LoopbackHub())
        try:
            with pytest.raises(ConfigError, match=match):
                worker(bad, [0, 1, 2], bus, None)
        finally:
            bus.close()


def test_a_lockstep_worker_refuses_a_real_time_spec() -> None:
    bus = LoopbackBus(LoopbackHub())
    try:
        with pytest.raises(ConfigError, match=r"mode = 'realtime'.*lockstep for LockstepWorker"):
            LockstepWorker(_spec("realtime"), [0, 1, 2], bus)
    finally:
        bus.close()


def test_a_real_time_worker_keeps_its_own_loop_on_the_shared_base() -> None:
    """Its spec is its own (real time, not a lockstep copy), its ticks fill the shared
    trajectory, and the lockstep waits it never does stay zero."""
    spec = _spec("realtime")
    bus = LoopbackBus(LoopbackHub())
    try:
        with RealtimeWorker(spec, [0, 1, 2], bus) as w:
            assert w.spec is spec and w.spec.mode == "realtime"
            assert [a.i for a in w.agents] == [0, 1, 2]
            for r, a in enumerate(w.agents):
                w.q[0, r] = a.plant.q
            for k in range(spec.steps):
                w.step_rt(k)
            assert np.isfinite(w.q).all() and np.isfinite(w.omega).all()
            assert (w.t_wait_mesh, w.t_barrier, w.t_wait_mav, w.republished) == (0.0, 0.0, 0.0, 0)
            agents = w.agents
        assert w.agents == [] and all(a.vehicle.gcs.udp.fileno() == -1 for a in agents)
    finally:
        bus.close()


@pytest.mark.parametrize("worker", [LockstepWorker, RealtimeWorker])
def test_the_preflight_flies_every_vehicle_with_px4s_handshake(worker: type[_Worker]) -> None:
    """Before the first tick: each controller streamed a zero setpoint (ignored: disarmed),
    asked for OFFBOARD and armed; every vehicle is ready, its controller knows it, and the
    stamp is cleared so that tick 0 waits for its own answer."""
    spec = _spec("lockstep" if worker is LockstepWorker else "realtime")
    bus = LoopbackBus(LoopbackHub())
    try:
        with worker(spec, [0, 1, 2], bus, None) as w:
            assert not any(a.vehicle.ready for a in w.agents)
            w.preflight(0)
            assert w.preflown and w.preflight_rounds == 2
            for a in w.agents:
                v, c = a.vehicle, a.vehicle.counters
                assert v.ready and v.armed and v.custom_mode == 0x00060000 and a.offboard.ready
                assert (c.setpoints, c.setpoints_ignored, c.arms, c.mode_changes) == (1, 1, 1, 1)
                assert c.commands_denied == 0 and a.offboard.requests == 2
                assert v.setpoint.time_boot_ms == -1 and v.applied_rates() == (0.0, 0.0, 0.0)
                assert v.time_s == 0.0  # no simulated time passed
    finally:
        bus.close()


def test_a_real_time_controller_asks_again_after_a_disarm_and_an_offboard_loss() -> None:
    """A ground station's disarm, then a stall past COM_OF_LOSS_T (the vehicle goes to Hold):
    each time the controller asks again (one request each: at most one per 0.5 s) and its
    vehicle flies again."""
    from pymavlink.dialects.v20 import common as mav2

    from bridge.net import Endpoint, UdpLink, free_udp_port

    sc = build_scenario("paper-global")
    spec = spec_from_scenario(sc, duration=4.0, dt=0.01, ports=PortPlan.free(sc.graph.n),
                              tlog=False, mode="realtime")
    bus = LoopbackBus(LoopbackHub())
    gcs = UdpLink(Endpoint("127.0.0.1", free_udp_port()))
    mav = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
    try:
        with RealtimeWorker(spec, [0, 1, 2], bus) as w:
            for r, a in enumerate(w.agents):
                w.q[0, r] = a.plant.q
            a0 = w.agents[0]
            v, off, c = a0.vehicle, a0.offboard, a0.vehicle.counters
            k = 0

            def run_until(cond: Any, ticks: int) -> None:
                nonlocal k
                for _ in range(ticks):
                    w.step_rt(k)
                    k += 1
                    if cond():
                        return
                raise AssertionError(f"not within {ticks} ticks (tick {k}): {c}, link acks "
                                     f"{off.acks}, requests {off.requests}, ready {off.ready}")

            run_until(lambda: v.ready and k >= 5, 10)
            assert off.requests == 2  # the pre-flight's
            gcs.send_to(mav.command_long_encode(1, 1, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                0, 0, 0, 0, 0, 0, 0).pack(mav), v.gcs.udp.port)
            run_until(lambda: not v.armed, 100)
            assert w.omega[k - 1, 0].tolist() == [0.0, 0.0, 0.0]  # held still, disarmed
            run_until(lambda: v.ready, 150)  # the controller hears it at the next heartbeat (1 Hz)
            assert (c.disarms, c.arms, off.requests) == (1, 2, 3)  # one ARM: OFFBOARD stayed
            run_until(lambda: bool(np.any(w.omega[k - 1, 0] != 0.0)), 5)
            w._skip(k, 120, 0.0)  # a stall: 1.2 s of ticks skipped, no setpoint meanwhile
            k += 120
            run_until(lambda: not v.in_offboard, 1)  # found in this tick, after its plant step
            run_until(lambda: True, 1)
            assert c.offboard_losses == 1 and v.armed and w.omega[k - 1, 0].tolist() == [0.0, 0.0, 0.0]
            run_until(lambda: v.ready, 150)
            assert (c.mode_changes, c.arms, off.requests) == (3, 2, 4)  # one OFFBOARD request
            assert c.commands_denied == 0
            others = [a.vehicle.counters for a in w.agents[1:]]
            assert all((o.arms, o.disarms, o.offboard_losses) == (1, 0, 1) for o in others)
    finally:
        gcs.close()
        bus.close()

"""The two workers share a base (agents, bus, tlogs, the ground-station poll, the plants'
advance, close), not an inheritance in which real time pretends to be lockstep."""

from __future__ import annotations

from dataclasses import replace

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

"""One agent of a worker, and the real-time tick's per-agent chain over a chunk of agents.

Part of the compiled hot path (:mod:`bridge.accel`): from here the calls into the vehicle, the
offboard link, the plant and the firmware are direct calls between compiled modules. The
workers (:mod:`fta_hil.fleet.workers`) build the agents (:func:`build_agent`) and schedule the ticks.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, BinaryIO

from bridge.mavlink.offboard import OffboardLink
from bridge.mavlink.vehicle import MavlinkVehicle
from bridge.mesh.base import StateMsg
from firmware_model.controller import Controller
from firmware_model.params import ParamStore
from fta_hil.core.graphs import Graph
from fta_hil.fleet.plant import Plant
from fta_hil.fleet.spec import FleetSpec, mavlink_address

__all__ = ["Agent", "build_agent", "realtime_chunk"]


class Agent:
    """Plant + MAVLink vehicle + offboard link + firmware controller of agent ``i`` (built by
    :func:`build_agent`)."""

    def __init__(self, i: int, plant: Plant, store: ParamStore, ctrl: Controller,
                 vehicle: MavlinkVehicle, offboard: OffboardLink, neighbours: list[int]) -> None:
        self.i = i
        self.plant = plant
        self.store = store
        self.ctrl = ctrl
        self.vehicle = vehicle
        self.offboard = offboard
        self.neighbours = neighbours

    def close(self) -> None:
        self.offboard.close()
        self.vehicle.close()


def realtime_chunk(chunk: list[Agent], k: int, h: float, ms: int,
                   heard: dict[int, list[StateMsg]], now: Callable[[], float],
                   omegas: list[tuple[float, float, float]],
                   qs: list[tuple[float, float, float, float]],
                   states: list[tuple[int, tuple[float, float, float]]],
                   sent: list[float], lat: Any, nl: int, phases: list[float]) -> int:
    """Tick ``k`` (simulated time ``k h``; samples stamped ``ms``) for the agents of ``chunk``,
    phase by phase: each vehicle applies the newest setpoint, its plant advances ``h``, it sends
    ATTITUDE_QUATERNION; each controller takes that sample and the neighbour states heard,
    steps and answers (and, when its vehicle is no longer ready, asks again for OFFBOARD and
    arming, at most every 0.5 s); each vehicle takes the answer (applied next tick). Appends the applied
    rates, the new attitudes and the controllers' states; writes the attitude -> command
    latencies into ``lat`` from index ``nl`` and returns the new count; adds the phases' times
    (plants, controllers, setpoints) to ``phases``."""
    t = k * h
    p0 = now()
    for r, a in enumerate(chunk):  # the plants: the setpoint taken at the end of the last tick
        v = a.vehicle
        w = v.applied_rates()
        omegas.append(w)
        a.plant.step(h, w)
        qs.append(a.plant.q)
        v.service(t + h)
        v.send_attitude_quaternion(only="offboard")
        sent[r] = now()
    for a in chunk:  # the controllers: newest sample and neighbour states, a step, the answer
        off = a.offboard
        sample = off.take(ms)
        ctrl = a.ctrl
        if sample is not None:
            q = sample.q
            ctrl.set_attitude(q[0], q[1], q[2], q[3])
            x = ctrl.x
            states.append((a.i, (x[0], x[1], x[2])))
        table = ctrl.table
        for m in heard[a.i]:
            xm = m.x
            table.update(m.sender, xm[0], xm[1], xm[2], k)
        cmd = ctrl.step(k)
        latest = off.latest
        if latest is not None:
            off.send_rates(latest.time_boot_ms, cmd)
            if not off.ready:  # after an offboard loss or a disarm: ask again, every 0.5 s
                off.keep_ready(t)  # the tick's time: on the wall clock's grid
    p2 = now()
    for r, a in enumerate(chunk):  # the vehicles stamp the setpoints' arrival now
        if a.vehicle.take_setpoint(ms):  # the answer to this sample (applied next tick)
            lat[nl] = now() - sent[r]
            nl += 1
    p1 = sent[len(chunk) - 1]
    phases[0] += p1 - p0
    phases[1] += p2 - p1
    phases[2] += now() - p2
    return nl


def build_agent(i: int, spec: FleetSpec, graph: Graph, tlog: BinaryIO | None, *,
               signing_key: bytes | None = None) -> Agent:
    """Plant + MAVLink vehicle + offboard link + firmware controller of agent ``i`` of
    ``spec`` (an :class:`fta_hil.fleet.agent.Agent`)."""
    plant = Plant(tuple(spec.x0[i]))  # type: ignore[arg-type]
    store = ParamStore(spec.params[i])
    A = graph.adjacency
    nbrs = A.indices[A.indptr[i] : A.indptr[i + 1]]
    neighbours = [int(j) for j in nbrs]
    ctrl = Controller(i, store, capacity=max(1, len(neighbours)))
    for j, w in zip(neighbours, A.data[A.indptr[i] : A.indptr[i + 1]], strict=True):
        ctrl.add_neighbour(j, float(w))
    ports = spec.ports.vehicle(i)
    # telemetry streams go to the ground station; the offboard link carries the controller's
    # ATTITUDE_QUATERNION every tick (and HEARTBEAT, as every link)
    streams = ("gcs",)
    sysid = mavlink_address(i)[0]
    vehicle = MavlinkVehicle(sysid, ports, store, plant, tlog=tlog,
                             offboard_timeout=spec.offboard_timeout,
                             stream_links=streams, signing_key=signing_key)
    try:
        offboard = OffboardLink(sysid, ports.offboard_remote, ports.offboard_local,
                                signing_key=signing_key)
    except Exception:
        vehicle.close()
        raise
    return Agent(i, plant, store, ctrl, vehicle, offboard, neighbours)

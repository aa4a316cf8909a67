"""One agent of a worker, and the real-time tick's per-agent chain over a chunk of agents.

An *external* agent (``spec.external``, docs/hil.md) has its plant and vehicle but no offboard
link: its controller is a program outside the fleet on 127.0.0.1:14540+i. Its firmware
controller is kept unstepped, only to turn the vehicle's own sample into the ``x_i`` its
neighbours get (:func:`own_state`), the bits the in-fleet controller would have published.

Part of the compiled hot path (:mod:`bridge.accel`): from here the calls into the vehicle, the
offboard link, the plant and the firmware are direct calls between compiled modules. The
workers (:mod:`fta_hil.fleet.workers`) build the agents (:func:`build_agent`) and schedule the ticks.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from typing import Any, BinaryIO

from bridge.mavlink.offboard import OffboardLink
from bridge.mavlink.px4_params import RateParams
from bridge.mavlink.vehicle import MavlinkVehicle, ParamChange
from bridge.mesh.base import StateMsg
from firmware_model.controller import Controller
from firmware_model.params import ParamStore
from fta_hil.core.graphs import Graph
from fta_hil.fleet.plant import Plant, RigidPlant
from fta_hil.fleet.sensor import Sensor, sensor_for
from fta_hil.fleet.spec import FleetSpec, mavlink_address

__all__ = ["Agent", "build_agent", "build_controller", "build_plant", "external_tick", "own_state",
           "realtime_chunk", "relay_states", "sense"]

_F32X4 = struct.Struct("<4f")


class Agent:
    """Plant + MAVLink vehicle + offboard link + firmware controller of agent ``i`` (built by
    :func:`build_agent`); an external agent (``offboard`` None) has no offboard link, and its
    controller is never stepped."""

    def __init__(self, i: int, plant: Plant, store: ParamStore, ctrl: Controller,
                 vehicle: MavlinkVehicle, offboard: OffboardLink | None,
                 neighbours: list[int]) -> None:
        self.i = i
        self.plant = plant
        self.store = store
        self.ctrl = ctrl
        self.vehicle = vehicle
        self.offboard = offboard
        self.neighbours = neighbours
        self.external = offboard is None
        #: external: the neighbours' states relayed with the current sample (re-sent with it)
        self.relayed: list[tuple[int, float, float, float]] = []
        #: the measurement model's sensor (what the vehicle reports; docs/sensors.md), or None:
        #: the vehicle reports its plant's truth
        self.sensor: Sensor | None = None

    def close(self) -> None:
        if self.offboard is not None:
            self.offboard.close()
        self.vehicle.close()


def sense(a: Agent, k: int) -> None:
    """The measurement model: the sensor (if any) takes tick ``k``'s truth, just after the
    plant reached it (docs/sensors.md)."""
    s = a.sensor
    if s is not None:
        p = a.plant
        s.sample(k, p.attitude(), p.body_rates())


def own_state(a: Agent) -> tuple[float, float, float]:
    """An external agent's ``x_i`` for its neighbours: its vehicle's own attitude as the sample
    carries it (float32) through the firmware's ``set_attitude``, exactly what an in-fleet
    controller takes from that sample and publishes."""
    w, x, y, z = _F32X4.unpack(_F32X4.pack(*a.vehicle.state.attitude()))
    ctrl = a.ctrl
    ctrl.set_attitude(w, x, y, z)
    xv = ctrl.x
    return (xv[0], xv[1], xv[2])


def relay_states(a: Agent, ms: int, states: list[tuple[int, float, float, float]]) -> None:
    """Send an external agent's neighbours' states ``(agent, x0, x1, x2)`` on its offboard
    link, each as that neighbour's ATTITUDE_QUATERNION stamped ``ms``; kept for re-sending."""
    v = a.vehicle
    for j, x0, x1, x2 in states:
        v.relay_state(mavlink_address(j)[0], ms, x0, x1, x2)
    a.relayed = states


def external_tick(a: Agent, k: int, h: float, ms: int, heard: list[StateMsg]
                  ) -> tuple[tuple[float, float, float], tuple[float, float, float, float],
                             tuple[float, float, float]]:
    """Real time, an external agent's tick ``k``: its vehicle takes what arrived on the offboard
    link (the newest setpoint is applied now), its plant advances ``h``, the neighbour states
    heard this tick are relayed and then the sample stamped ``ms`` goes out (so a controller
    that steps on its own sample has them), last thing. Returns the applied rates, the new
    attitude and the agent's state for the mesh."""
    v = a.vehicle
    v.poll(k * h, only="offboard")
    w = v.applied_rates()
    a.plant.step(h, w)
    sense(a, k + 1)
    v.service(k * h + h)
    x = own_state(a)  # before the sample goes out: the caller stamps its sending on return
    relay_states(a, ms, [(m.sender, m.x[0], m.x[1], m.x[2]) for m in heard])
    v.send_attitude_quaternion(only="offboard")
    return w, a.plant.q, x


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
        if a.sensor is not None:
            sense(a, k + 1)
        qs.append(a.plant.q)
        v.service(t + h)
        v.send_attitude_quaternion(only="offboard")
        sent[r] = now()
    for a in chunk:  # the controllers: newest sample and neighbour states, a step, the answer
        off = a.offboard
        assert off is not None  # external agents tick in external_tick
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


def build_controller(i: int, spec: FleetSpec, graph: Graph | None = None
                     ) -> tuple[Controller, ParamStore, list[int]]:
    """Agent ``i``'s firmware controller as the fleet builds it (its parameter table, its
    neighbours with their edge weights), its parameter store and its neighbours; what an
    external controller builds to be the fleet's own (``examples/firmware_over_mavlink.py``)."""
    g = graph if graph is not None else spec.graph()
    store = ParamStore(spec.params[i])
    A = g.csr
    nbrs = A.indices[A.indptr[i] : A.indptr[i + 1]]
    neighbours = [int(j) for j in nbrs]
    ctrl = Controller(i, store, capacity=max(1, len(neighbours)))
    for j, w in zip(neighbours, A.data[A.indptr[i] : A.indptr[i + 1]], strict=True):
        ctrl.add_neighbour(j, float(w))
    return ctrl, store, neighbours


def build_plant(i: int, spec: FleetSpec) -> tuple[Plant, RateParams | None]:
    """Agent ``i``'s plant as ``spec`` says, and the rate loop's parameters its vehicle serves
    (None: kinematic, no rate loop)."""
    x0 = (float(spec.x0[i][0]), float(spec.x0[i][1]), float(spec.x0[i][2]))
    m = spec.rigid()
    if m is None:
        return Plant(x0), None
    rp = RateParams(m.rate_params)
    return RigidPlant(x0, m.inertia, m.torque_limit, m.substeps, rp), rp


def build_agent(i: int, spec: FleetSpec, graph: Graph, tlog: BinaryIO | None, *,
               signing_key: bytes | None = None,
               on_param_set: Callable[[ParamChange], None] | None = None) -> Agent:
    """Plant + MAVLink vehicle + offboard link + firmware controller of agent ``i`` of
    ``spec`` (an :class:`fta_hil.fleet.agent.Agent`); an agent of ``spec.external`` gets no
    offboard link (its controller is outside the fleet). ``on_param_set``: called with every
    parameter change its vehicle accepts."""
    plant, rate_params = build_plant(i, spec)
    sensor = sensor_for(spec.sensor_model, i, plant.attitude()) if spec.sensor else None
    ctrl, store, neighbours = build_controller(i, spec, graph)
    ports = spec.ports.vehicle(i)
    # telemetry streams go to the ground station; the offboard link carries the controller's
    # ATTITUDE_QUATERNION every tick (and HEARTBEAT, as every link)
    streams = ("gcs",)
    sysid = mavlink_address(i)[0]
    vehicle = MavlinkVehicle(sysid, ports, store, plant if sensor is None else sensor, tlog=tlog,
                             offboard_timeout=spec.offboard_timeout,
                             stream_links=streams, signing_key=signing_key,
                             on_param_set=on_param_set, rate_params=rate_params)
    offboard = None
    if i not in spec.external:
        try:
            offboard = OffboardLink(sysid, ports.offboard_remote, ports.offboard_local,
                                    signing_key=signing_key)
        except Exception:
            vehicle.close()
            raise
    a = Agent(i, plant, store, ctrl, vehicle, offboard, neighbours)
    a.sensor = sensor
    return a

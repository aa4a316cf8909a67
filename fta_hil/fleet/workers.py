"""A virtual fleet: per agent a plant that speaks MAVLink, a firmware controller behind an
offboard MAVLink link, and neighbour states over a mesh (loopback, Zenoh or CAN).

Lockstep (:class:`LockstepWorker`): simulated time advances only once every controller
has answered tick ``k``. One tick, for the agents of one worker:

1. each vehicle services its ground-station streams at ``t = k h`` and sends one
   ATTITUDE_QUATERNION (``time_boot_ms = k h`` in ms) on its offboard link;
2. each controller takes that sample (``set_attitude``) and publishes its ``x_i`` on the mesh;
3. each controller waits for every neighbour's tick-``k`` state, steps, and sends
   SET_ATTITUDE_TARGET stamped with the same ``time_boot_ms``;
4. each vehicle waits for the setpoint answering tick ``k`` and its plant holds it for ``h``.

The agents with a neighbour in another worker go first in every step, and their states go out
as one batch before the others': the interior agents step while those states travel.

Everything crosses real sockets (MAVLink 2 over loopback UDP; the mesh), so the trajectory is
that of :class:`fta_hil.fleet.reference.ReferenceFleet` with the matching :class:`WireModel`
(float32 MAVLink fields, the mesh's quantisation) — bit for bit.

Real time (:class:`RealtimeWorker`): wall-clock loops at the control rate; nothing waits, a
command reaches its plant at the next tick, and misses, jitter and latency are measured. Faults
(:mod:`fta_hil.fleet.fault_plan`) are injected there: a lossy, slow mesh, and liveliness losses that
take a dead neighbour out of the sums at once.
"""

from __future__ import annotations

import contextlib
import functools
import gc
import math
import select
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, BinaryIO, Protocol, Self

import numpy as np
from numpy.typing import NDArray

from bridge.mavlink.vehicle import ParamChange
from firmware_model.params import param_index
from fta_hil.errors import ConfigError, FleetError
from fta_hil.fleet.agent import (
    Agent,
    build_agent,
    external_tick,
    own_state,
    realtime_chunk,
    relay_states,
    sense,
)
from fta_hil.fleet.record import T_EXTERNAL, T_FIRST, T_LATENCY, T_MISSES, T_SKIPPED, T_TICK
from fta_hil.fleet.spec import FleetSpec, load_signing_key, mavlink_address

Array = NDArray[np.float64]


class MeshBus(Protocol):
    """What the fleet needs of a :mod:`bridge.mesh` neighbour bus."""

    def attach(self, agent: int, neighbours: Sequence[int]) -> None: ...

    def publish_many(self, tick: int, states: Sequence[tuple[int, Sequence[float]]]) -> None: ...

    def wait_many(self, tick: int, agents: Sequence[int], timeout: float
                  ) -> dict[int, dict[int, Any]]: ...

    def poll_many(self, agents: Sequence[int]) -> dict[int, list[Any]]: ...

    def take_liveliness_events(self) -> list[tuple[float, int, bool]]: ...

    def close(self) -> None: ...


class _Worker:
    """What both workers share: agents ``agent_ids`` of ``spec`` built (plant, vehicle,
    controller, offboard link; ``tlog_dir``: one ``.tlog`` each) and attached to ``bus``, one
    ``poll(2)`` over their ground-station sockets, the trajectory ``q`` / ``omega`` (and the
    bodies' ``rates``), the plants' advance over one period and ``close``. Each worker keeps
    its own tick loop."""

    def __init__(self, spec: FleetSpec, agent_ids: Sequence[int], bus: MeshBus,
                 tlog_dir: Path | None) -> None:
        if not (math.isfinite(spec.speed_factor) and spec.speed_factor >= 0):
            raise ConfigError("speed_factor", spec.speed_factor, "a finite number >= 0")
        if spec.idle not in ("sleep", "spin"):
            raise ConfigError("idle", spec.idle, "sleep | spin")
        if spec.dt < 1e-3:  # in real time too: its ticks travel as time_boot_ms as well
            raise ConfigError("dt", spec.dt, ">= 0.001 s in lockstep (ticks travel as "
                              "MAVLink time_boot_ms)")
        self.spec = spec
        self.graph = spec.graph()
        self.bus = bus
        self.agents: list[Agent] = []
        self._tlogs: list[BinaryIO] = []
        #: every parameter change the vehicles accepted, in the order taken (see
        #: :meth:`_param_changed`)
        self.param_changes: list[dict[str, Any]] = []
        #: the first tick whose control step sees a change taken now: the tick loop sets it to
        #: ``k`` while it reads the ground-station links at the start of tick ``k`` and to
        #: ``k + 1`` after (a change taken later, on an offboard link, meets controllers that
        #: have stepped already)
        self._change_tick = 0
        #: the tick whose plant step comes next (a rate-loop parameter taken now is in force there)
        self._plant_tick = 0
        key = load_signing_key(spec)
        try:
            for i in agent_ids:
                tl = None
                if tlog_dir is not None and spec.tlog:
                    tlog_dir.mkdir(parents=True, exist_ok=True)
                    tl = open(tlog_dir / f"agent{i + 1}.tlog", "wb")  # noqa: SIM115 (closed in close())
                    self._tlogs.append(tl)
                a = build_agent(i, spec, self.graph, tl, signing_key=key,
                                on_param_set=functools.partial(self._param_changed, i))
                self.agents.append(a)
                bus.attach(i, a.neighbours)
        except Exception:
            self.close()
            raise
        self._ids = [a.i for a in self.agents]
        # one poll(2) call per tick tells which ground-station sockets have anything waiting
        self._gcs_poller = select.poll()
        self._gcs_of: dict[int, Agent] = {}
        for a in self.agents:
            fd = a.vehicle.gcs.udp.fileno()
            self._gcs_poller.register(fd, select.POLLIN)
            self._gcs_of[fd] = a
        self.q = np.empty((spec.steps + 1, len(self.agents), 4))
        self.omega = np.zeros((spec.steps, len(self.agents), 3))
        #: the bodies' own rates at every tick (body FRD, rad/s; row ``k`` after the plant
        #: step of tick ``k - 1``, a row the worker did not run 0: at rest), recorded where
        #: they are not the commands held (the rigid plant) or a sensor reads them (a
        #: measurement model); None otherwise: the kinematic plant's are ``omega`` a tick on
        #: (:func:`records_rates`)
        self.rates: Array | None = (np.zeros((spec.steps + 1, len(self.agents), 3))
                                    if records_rates(spec) else None)
        #: time spent waiting (s, whole run): for the mesh's states and the neighbours' (the
        #: barrier), for the vehicles' setpoints; and states said again after a wait. Lockstep
        #: waits; in real time nothing waits and these stay 0
        self.t_wait_mesh = 0.0
        self.t_barrier = 0.0  # of which: waiting for the neighbours' states (lockstep)
        self.t_wait_mav = 0.0
        self.republished = 0
        #: the PX4 handshake done (see :meth:`preflight`), how many rounds it took and how long
        #: (s, every pre-flight of the run: a lockstep run's wait for its external controllers)
        self.preflown = False
        self.preflight_rounds = 0
        self.t_preflight = 0.0

    def preflight(self, k: int = 0, *, wait_external: bool = False) -> None:
        """PX4's handshake for every local agent before tick ``k`` (no simulated time passes:
        the vehicles stay at ``t = k h``), as an offboard program flies a PX4 SITL vehicle:
        each vehicle sends HEARTBEAT and its tick-``k`` sample on the offboard link; each
        controller that does not see its vehicle ready yet streams a zero-rate setpoint, asks
        for OFFBOARD, then arms; the vehicles read that; until every vehicle is ready (armed in
        OFFBOARD) and every controller has heard so. Loopback UDP keeps each socket's order,
        so every zero setpoint (ignored: the vehicle is not ready when it arrives) precedes the
        requests. Last, the vehicles forget the zero setpoints' stamp, so that tick ``k`` waits
        for its own answer. ``FleetError`` naming the agents after ``spec.peer_timeout`` s.

        An external agent's controller is outside the fleet and flies the handshake itself:
        with ``wait_external`` (lockstep) its vehicle re-sends HEARTBEAT and the tick-``k``
        sample every :data:`_RESEND_S` s and answers what comes, until it is ready; after
        ``spec.external_timeout`` s the error names it. Without (real time), nothing waits for
        it: its vehicle applies setpoints once its controller has armed it in OFFBOARD."""
        h = self.spec.dt
        t = k * h
        ms = round(t * 1000.0)
        agents = [a for a in self.agents if not a.external]
        externals = [a for a in self.agents if a.external] if wait_external else []
        start = time.monotonic()
        deadline = start + self.spec.peer_timeout
        ext_deadline = start + self.spec.external_timeout
        resend = start
        for a in self.agents:
            a.vehicle.time_s = t
        rounds = 0
        while True:
            rounds += 1
            for a in agents:
                v = a.vehicle
                v.send_heartbeat(only="offboard")
                v.send_attitude_quaternion(only="offboard")
            now = time.monotonic()
            ext_waiting = [a for a in externals if not a.vehicle.ready]
            if ext_waiting and now >= resend:
                for a in ext_waiting:
                    a.vehicle.send_heartbeat(only="offboard")
                    a.vehicle.send_attitude_quaternion(only="offboard")
                resend = now + _RESEND_S
            for a in agents:
                off = a.offboard
                assert off is not None
                off.poll()
            waiting = [a for a in agents if not (a.vehicle.ready and a.offboard is not None
                                                 and a.offboard.ready)]
            for a in ext_waiting:
                a.vehicle.poll(t, only="offboard")  # its controller's setpoints and commands
            ext_waiting = [a for a in ext_waiting if not a.vehicle.ready]
            if not waiting and not ext_waiting:
                break
            if waiting and now > deadline:
                raise FleetError(f"pre-flight: the vehicles of agents {[a.i for a in waiting]} "
                                 f"not armed in OFFBOARD within {self.spec.peer_timeout} s")
            if ext_waiting and now > ext_deadline:
                ports = self.spec.ports
                who = "; ".join(f"agent {a.i} (sysid {a.vehicle.sysid}, offboard "
                                f"{ports.host}:{ports.base_offboard_remote + a.i})"
                                for a in ext_waiting)
                raise FleetError(f"tick {k}, pre-flight: the vehicle of the external controller "
                                 f"of {who} was not armed in OFFBOARD within external_timeout "
                                 f"= {self.spec.external_timeout} s (PX4's handshake: stream "
                                 "setpoints, DO_SET_MODE OFFBOARD, arm)")
            for a in waiting:
                off = a.offboard
                assert off is not None
                off.send_rates(ms, (0.0, 0.0, 0.0))
                if not off.in_offboard:
                    off.request_offboard()
                if not off.armed:
                    off.arm()
            for a in waiting:
                a.vehicle.poll(t, only="offboard")
            if ext_waiting:
                time.sleep(_EXTERNAL_POLL_S)  # another process's handshake: let it run
            elif rounds > 3:  # not the usual two rounds: let whatever is slow catch up
                time.sleep(0.001)
        for a in self.agents:
            if a.external and not wait_external:
                continue  # real time: its controller may be mid-handshake, its stamps its own
            a.vehicle.poll(t, only="offboard")  # nothing of the handshake left behind
            a.vehicle.clear_stamp()
        self.preflight_rounds = rounds
        self.preflown = True
        self.t_preflight += time.monotonic() - start

    def _param_changed(self, i: int, ch: ParamChange) -> None:
        """Record a change agent ``i``'s vehicle accepted: its time (s) and first tick in
        force, who (agent, sysid, MAVLink network), what (name, old and new value), from whom
        (the sender's sysid and compid) and on which link (gcs | offboard)."""
        sysid, network = mavlink_address(i)
        # a rigid plant's rate-loop parameter is first in force at the plant step of the tick
        # being run (the plants step last in a tick), whichever link it came on
        tick = self._change_tick if param_index(ch.name) >= 0 else self._plant_tick
        self.param_changes.append({
            "t_s": ch.time_s, "tick": tick, "agent": i, "sysid": sysid,
            "network": network, "name": ch.name, "old": ch.old, "new": ch.new, "link": ch.link,
            "sender_sysid": ch.sender_sysid, "sender_compid": ch.sender_compid})

    def _gcs_ready(self) -> list[Agent]:
        return [self._gcs_of[fd] for fd, _ in self._gcs_poller.poll(0)]

    def _advance_plants(self, k: int) -> None:
        """Every plant holds its vehicle's applied rates for one period: rows ``omega[k]`` and
        ``q[k + 1]`` (and ``rates[k + 1]``)."""
        h = self.spec.dt
        omegas = []
        qs = []
        for a in self.agents:
            w = a.vehicle.applied_rates()
            omegas.append(w)
            a.plant.step(h, w)
            if a.sensor is not None:  # the measurement model (docs/sensors.md)
                sense(a, k + 1)
            qs.append(a.plant.q)
        self.omega[k] = omegas
        self.q[k + 1] = qs
        self._record_rates(k + 1)

    def _record_rates(self, row: int) -> None:
        """Row ``row`` of ``rates``: every local body's own rates now (if recorded)."""
        rates = self.rates
        if rates is not None:
            rates[row] = [a.plant.body_rates() for a in self.agents]

    def close(self) -> None:
        for a in self.agents:
            a.close()
        self.agents = []
        for f in self._tlogs:
            f.close()
        self._tlogs = []

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class LockstepWorker(_Worker):
    """Runs agents ``agent_ids`` of ``spec`` in lockstep over ``bus``."""

    def __init__(self, spec: FleetSpec, agent_ids: Sequence[int], bus: MeshBus,
                 tlog_dir: Path | None = None, *, record_path: Path | None = None) -> None:
        if spec.mode != "lockstep":
            raise ConfigError("mode", spec.mode, "lockstep for LockstepWorker")
        from fta_hil.fleet.fault_plan import Faults

        delay = Faults.from_dict(spec.faults).delay
        if delay > 0.0:  # each state from another worker handed out that much later
            from bridge.mesh.faults import FaultyBus

            bus = FaultyBus(bus, delay=delay)  # type: ignore[arg-type]
        super().__init__(spec, agent_ids, bus, tlog_dir)
        self.tick = 0
        # boundary agents (a neighbour in another worker) go first in every phase of a lockstep
        # tick: their states leave early, and the interior's work hides the mesh's latency
        here = set(self._ids)
        self._boundary = [a for a in self.agents if any(j not in here for j in a.neighbours)]
        self._interior = [a for a in self.agents if all(j in here for j in a.neighbours)]
        self._order = self._boundary + self._interior
        self._published: dict[int, tuple[float, float, float]] = {}
        #: samples re-sent to external controllers that had not answered yet
        self.resent = 0
        #: the live record's counters (``record_path``, :mod:`fta_hil.fleet.record`): the
        #: ticks done, for the launcher's progress
        self._counters: Array | None = None
        if record_path is not None:
            from fta_hil.fleet.record import create_record

            self._counters = create_record(record_path, spec.steps, len(self.agents), 0).counters

    def _wait_neighbours(self, k: int, timeout: float, agents: Sequence[Agent]
                         ) -> dict[int, dict[int, Any]]:
        """Every local agent's neighbours' tick-``k`` states. A state can be lost in flight
        (e.g. a mesh link re-established, a liveliness flap that drops a sender's data), and
        then both sides would wait for ever: after a short wait this worker says its own
        tick-``k`` states again (a duplicate for the same tick is harmless: the receiver keeps
        the earliest)."""
        deadline = time.monotonic() + timeout
        pause = 0.02
        while True:
            remaining = deadline - time.monotonic()
            got = self.bus.wait_many(k, [a.i for a in agents], max(0.0, min(pause, remaining)))
            # a neighbour the mesh thinks gone (a liveliness flap under load) comes back with an
            # older state or none: only a tick-k state will do
            missing: dict[int, list[int]] = {}
            for a in agents:
                states = got[a.i]
                for j in a.neighbours:
                    m = states.get(j)
                    if m is None or m.tick != k:
                        missing.setdefault(a.i, []).append(j)
            if not missing:
                return got
            if remaining <= 0:
                raise FleetError(self._lost(k, timeout, missing))
            self.republished += 1
            self.bus.publish_many(k, list(self._published.items()))
            time.sleep(0.002)
            pause = min(2 * pause, 0.5)

    def _lost(self, k: int, timeout: float, missing: dict[int, list[int]]) -> str:
        """Tick ``k``'s error when neighbours' states did not come (``missing``: local agent ->
        neighbours): those not on the mesh (no liveliness token: their process ended or never
        joined, or its host is unreachable) named first, as lost."""
        alive = getattr(self.bus, "alive", None)
        gone: set[int] = set()
        if alive is not None:
            for i, js in missing.items():
                live = alive(i)
                gone.update(j for j in js if j not in live)
        who = "; ".join(f"agent {i} from {js}" for i, js in sorted(missing.items())[:8])
        lost = (f"lost agent(s) {sorted(gone)} (not on the mesh: their process ended or never "
                "joined, or their host is unreachable); " if gone else "")
        return f"tick {k}: {lost}no tick-{k} state within {timeout} s: {who}"

    def _no_answer(self, k: int, ms: int, late: Sequence[Agent]) -> str:
        ext = [ag for ag in late if ag.external]
        if not ext:
            return (f"tick {k}: the vehicles of agents {[ag.i for ag in late]} got no "
                    f"setpoint within {self.spec.peer_timeout} s")
        ports = self.spec.ports
        who = "; ".join(f"agent {ag.i} (sysid {ag.vehicle.sysid}, offboard "
                        f"{ports.host}:{ports.base_offboard_remote + ag.i})" for ag in ext)
        return (f"tick {k}: the external controller of {who} sent no SET_ATTITUDE_TARGET "
                f"stamped time_boot_ms = {ms} within external_timeout = "
                f"{self.spec.external_timeout} s")

    def _ms(self, k: int) -> int:
        return round(k * self.spec.dt * 1000.0)

    def run(self) -> None:
        """All ticks; with ``speed_factor > 0`` tick ``k`` starts no earlier than
        ``k h / speed_factor`` wall seconds after the first (PX4 SITL's lockstep speed factor:
        1 keeps ground stations' 1 Hz heartbeat timing real)."""
        for r, a in enumerate(self.agents):
            self.q[0, r] = a.plant.q
        self._record_rates(0)
        if not self.preflown:
            self.preflight(self.tick, wait_external=True)
        sf = self.spec.speed_factor
        t0 = time.monotonic()
        counters = self._counters
        with _frozen_heap():
            for k in range(self.spec.steps):
                if sf > 0:
                    delay = t0 + k * self.spec.dt / sf - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                self.step()
                if counters is not None:
                    counters[T_TICK] = self.tick  # the ticks done

    def step(self) -> None:
        k = self.tick
        if not self.preflown:
            self.preflight(k, wait_external=True)
        h = self.spec.dt
        t = k * h
        ms = self._ms(k)
        timeout = self.spec.peer_timeout
        self._change_tick = self._plant_tick = k
        for a in self._gcs_ready():
            a.vehicle.poll(t, only="gcs")  # ground-station commands and parameter edits
        self._change_tick = k + 1
        for a in self._order:
            a.vehicle.service(t)
            a.vehicle.send_attitude_quaternion(only="offboard")
        # 2. controllers take their sample and publish x_i (a batch for the boundary agents,
        # then one for the interior); an external agent's x_i comes from its own sample through
        # the firmware (what its in-fleet controller would have published)
        published = self._published
        for group in (self._boundary, self._interior):
            pending = []
            for a in group:
                if a.external:
                    published[a.i] = own_state(a)
                else:
                    pending.append(a)
            deadline = time.monotonic() + timeout
            while pending:
                rest = []
                for a in pending:
                    off = a.offboard
                    assert off is not None
                    s = off.take(ms)  # lockstep: exactly one sample is on its way
                    if s is not None and s.time_boot_ms == ms:
                        q = s.q
                        a.ctrl.set_attitude(q[0], q[1], q[2], q[3])
                        x = a.ctrl.x
                        published[a.i] = (x[0], x[1], x[2])
                    else:
                        rest.append(a)
                pending = rest
                if pending and time.monotonic() > deadline:
                    raise FleetError(f"tick {k}: no ATTITUDE_QUATERNION from the vehicles of "
                                     f"agents {[a.i for a in pending]} within {timeout} s")
            if group:
                self.bus.publish_many(k, [(a.i, published[a.i]) for a in group])
        # 3. controllers wait for their neighbours (the interior's are all here), step, answer;
        # the vehicle of an external agent relays its neighbours' states to its controller
        t0 = time.perf_counter()
        for group in (self._interior, self._boundary):
            if not group:
                continue
            tb = time.perf_counter()
            got = self._wait_neighbours(k, timeout, group)
            self.t_barrier += time.perf_counter() - tb
            for a in group:
                if a.external:
                    relay_states(a, ms, [(j, m.x[0], m.x[1], m.x[2])
                                         for j, m in sorted(got[a.i].items())])
                    continue
                update = a.ctrl.table.update
                for j, m in got[a.i].items():
                    x = m.x
                    update(j, x[0], x[1], x[2], k)
                off = a.offboard
                assert off is not None
                off.send_rates(ms, a.ctrl.step(k))
        self.t_wait_mesh += time.perf_counter() - t0
        # 4. vehicles apply the answer to tick k (an external controller's: re-sending the
        # sample and the relayed states now and then, for a controller that started late or
        # lost a datagram)
        t0 = time.perf_counter()
        waiting = self._order
        start = time.monotonic()
        deadline = start + timeout
        ext_deadline = start + self.spec.external_timeout
        resend = start + _RESEND_S
        while waiting:
            still: list[Agent] = []
            for ag in waiting:
                if not ag.vehicle.take_setpoint(ms, t):
                    still.append(ag)
            waiting = still
            if not waiting:
                break
            now = time.monotonic()
            late = [ag for ag in waiting if now > (ext_deadline if ag.external else deadline)]
            if late:
                raise FleetError(self._no_answer(k, ms, late))
            if now > resend and any(ag.external for ag in waiting):
                for ag in waiting:
                    if ag.external:
                        ag.vehicle.send_attitude_quaternion(only="offboard")
                        relay_states(ag, ms, ag.relayed)
                        self.resent += 1
                resend = now + _RESEND_S
            if any(ag.external for ag in waiting):
                time.sleep(_EXTERNAL_POLL_S)  # another process's answer: let it run
        self._advance_plants(k)
        self.t_wait_mav += time.perf_counter() - t0
        self.tick = k + 1


def records_rates(spec: FleetSpec) -> bool:
    """Whether the workers of ``spec`` record their bodies' rates (``rates``): on the rigid
    plant (its body lags the commands) or with a measurement model (its gyro's truth). The
    kinematic plant's body rates are the commands it held (``rates[k + 1] = omega[k]``), so a
    run without either leaves them to :func:`fta_hil.fleet.launch.merge_parts`, and its ticks
    pay nothing for them."""
    return spec.plant != "kinematic" or bool(spec.sensor)


def rates_path(traj_path: Path) -> Path:
    """Where a real-time worker writing its trajectory to ``traj_path`` (``NAME.traj.npy``)
    writes its bodies' rates row by row (``NAME.traj.rates.npy``; only if it records them)."""
    return traj_path.with_name(traj_path.name.removesuffix(".npy") + ".rates.npy")


#: Lockstep: an external controller that has not answered a sample yet gets it again (with
#: its neighbours' states) every this many seconds
_RESEND_S = 0.1
#: Lockstep: while waiting for an external controller, the worker sleeps this long between
#: looks at its vehicles' sockets (s)
_EXTERNAL_POLL_S = 5e-5

#: Real time, ``idle = "sleep"``: a tick's wait ends in a spin this long (s), for the start
#: jitter of a sleep's wake-up
_SPIN_TAIL = 3e-4


class RealtimeWorker(_Worker):
    """Runs agents in real time: a wall-clock loop at the control rate, nothing waits for anyone.

    Tick ``k`` is scheduled at ``t0 + k h`` (sleep, then a short spin; with several workers,
    ``t0`` is the fleet's common start). In it, the mesh is drained once (neighbour states and
    liveliness: a neighbour whose token vanished leaves the neighbour sums at once); then, for
    chunks of 4 local agents: each vehicle applies the newest setpoint it has received, its plant
    advances ``h``, it sends ATTITUDE_QUATERNION on the offboard link; each controller takes
    that sample and the neighbour states (stamped with the receiving tick: older than
    ``FTA_STALE_TCK`` ticks they are left out), steps and answers; each vehicle takes the
    answer (applied next tick). The worker's states go out on the mesh at the end of the tick.
    Measured per tick: start jitter (actual - scheduled), overrun (a tick that ends after the
    next one should start is a deadline miss), and per sample the attitude -> command latency
    (ATTITUDE_QUATERNION sent -> its SET_ATTITUDE_TARGET received by the vehicle).

    An external agent (docs/hil.md) ticks on its own (:func:`external_tick`): its controller
    answers from another process, at its own pace, and the vehicle applies the newest setpoint
    at the next tick. Its attitude -> command latency is measured apart (``external_latency``),
    on the same clock: from its sample sent to the SET_ATTITUDE_TARGET with the same
    ``time_boot_ms`` read by its vehicle, which looks for it after each later chunk of the tick
    (a non-blocking read) and, between ticks, as it arrives (``select`` on the external
    vehicles' offboard sockets, until the next tick's spin). Only samples sent while the
    vehicle is armed in OFFBOARD count (the handshake's setpoints carry a sample's stamp too);
    a sample not answered before the next tick is counted in ``external_samples`` only.
    """

    def __init__(self, spec: FleetSpec, agent_ids: Sequence[int], bus: MeshBus,
                 tlog_dir: Path | None = None, *, first_tick: int = 0,
                 traj_path: Path | None = None, record_path: Path | None = None) -> None:
        from fta_hil.fleet.fault_plan import Faults

        faults = Faults.from_dict(spec.faults)
        if faults.lossy:  # each worker loses and delays its own receptions (seeded per worker)
            from bridge.mesh.faults import FaultyBus

            bus = FaultyBus(bus, drop=faults.drop, delay=faults.delay,  # type: ignore[arg-type]
                            seed=faults.seed * 100003 + min(agent_ids))
        super().__init__(spec, agent_ids, bus, tlog_dir)
        n = spec.steps
        if not 0 <= first_tick < n:
            raise ConfigError("first_tick", first_tick, f"0 .. {n - 1}")
        self.first_tick = first_tick
        #: monotonic time (s) at which tick 0 of the fleet is (or would have been) due; None:
        #: 50 ms after run() is called
        self.start_at: float | None = None
        if traj_path is not None:  # written row by row: survives a SIGKILL of this process
            self.q = np.lib.format.open_memmap(traj_path, mode="w+", dtype=np.float64,
                                               shape=(n + 1, len(self.agents), 4))
            self.q[:] = np.nan
            if self.rates is not None:  # the bodies' rates beside it (zero: at rest)
                self.rates = np.lib.format.open_memmap(
                    rates_path(traj_path), mode="w+", dtype=np.float64,
                    shape=(n + 1, len(self.agents), 3))
        self.jitter = np.zeros(n)
        self.busy = np.zeros(n)
        self.misses = 0
        self.skipped_ticks = 0  # of the misses: ticks given up after a stall (see _run)
        self.skipped = np.zeros(n, dtype=bool)
        self.late_start_ticks = 0
        # one latency sample per agent and tick at most, allocated up front: nothing in the
        # loop grows with the run (``fta-hil bench soak``)
        self._latency = np.zeros(n * len(self.agents))
        self.n_latency = 0
        #: the external agents; per external agent the stamp of the sample it has to answer
        #: (-1: none) and when it was sent (``perf_counter``, s); their latencies, and how many
        #: samples went to a ready vehicle (answered or not)
        self._externals = [a for a in self.agents if a.external]
        self._ext_row = {a.i: r for r, a in enumerate(self._externals)}
        self._ext_ms = [-1] * len(self._externals)
        self._ext_sent = [0.0] * len(self._externals)
        self._ext_fds = [a.vehicle.offboard.udp.fileno() for a in self._externals]
        self._ext_latency = np.zeros(n * len(self._externals))
        self.n_ext_latency = 0
        #: the live record (``record_path``, :mod:`fta_hil.fleet.record`): the same arrays in a
        #: mapped file, and the counters the loop writes after each tick
        self._counters: Array | None = None
        if record_path is not None:
            from fta_hil.fleet.record import create_record

            rec = create_record(record_path, n, len(self.agents), len(self._externals),
                                first_tick=first_tick)
            self._counters = rec.counters
            self._latency, self.jitter, self.busy = rec.latency, rec.jitter, rec.busy
            self._ext_latency = rec.external_latency
        self.external_samples = 0
        #: agents whose attitude -> command chains run phase by phase together (plants, then
        #: controllers, then setpoints): the same code for several agents in a row runs warm,
        #: at the price of a latency of about a chunk's work
        self._chunk = 4
        #: the agents in their order, in chunks of at most ``_chunk`` in-fleet agents; an
        #: external agent is a chunk of its own
        self._chunks: list[list[Agent]] = []
        for a in self.agents:
            last = self._chunks[-1] if self._chunks else None
            if a.external or last is None or last[0].external or len(last) == self._chunk:
                self._chunks.append([a])
            else:
                last.append(a)
        self.liveliness: list[dict[str, Any]] = []
        #: time spent draining the mesh and publishing on it (s, whole run)
        self.t_mesh_rx = 0.0
        self.t_mesh_tx = 0.0
        #: time in the chunks' three phases (s, whole run): plants (the setpoint applied, the
        #: plant step, ground-station streams, ATTITUDE_QUATERNION out), controllers (the sample
        #: in, neighbour states, the firmware step, SET_ATTITUDE_TARGET out), setpoints in
        self.t_phases = [0.0, 0.0, 0.0]
        self._listeners_of: dict[int, list[Agent]] = {}
        for a in self.agents:
            for j in a.neighbours:
                self._listeners_of.setdefault(j, []).append(a)

    def run(self) -> None:
        with _frozen_heap():
            self._run()

    def _run(self) -> None:
        h = self.spec.dt
        now = time.monotonic
        k0 = self.first_tick
        if self.start_at is None and not self.preflown:
            self.preflight(k0)
        t0 = (self.start_at if self.start_at is not None else now() + 0.05)
        if not self.preflown:  # at the tick it will start at (a restart joins late)
            self.preflight(min(self.spec.steps - 1, max(k0, k0 + int((now() - (t0 + k0 * h)) // h))))
        # "spin": never sleep between ticks (the core stays busy and its caches warm: 6-30 %
        # less work per tick on this machine, at the price of a whole core per worker)
        spin = math.inf if self.spec.idle == "spin" else _SPIN_TAIL
        late = int((now() - (t0 + k0 * h)) // h)
        if late > 0:  # came up after its first tick was due (a restart): join at the current one
            k0 = min(self.spec.steps - 1, k0 + late)
            self.late_start_ticks = k0 - self.first_tick
            self.first_tick = k0
        for r, a in enumerate(self.agents):
            self.q[k0, r] = a.plant.q
            if a.sensor is not None and k0:  # a restart: its body rested where it starts
                a.sensor.prime(k0, a.plant.attitude())
        self._record_rates(k0)
        steps = self.spec.steps
        k = k0
        ext = bool(self._externals)
        counters = self._counters
        if counters is not None:
            counters[T_FIRST] = counters[T_TICK] = k0
        while k < steps:
            due = t0 + k * h
            if ext:  # the external controllers' answers as they arrive, until the spin
                self._await_external(due - _SPIN_TAIL, k * h)
            wait = due - now()
            if wait > spin:
                time.sleep(wait - spin)
            while now() < due:
                pass
            start = now()
            self.jitter[k] = start - due
            self.step_rt(k)
            end = now()
            self.busy[k] = end - start
            if end > due + h:
                self.misses += 1
            k += 1
            # a tick whose whole period is over before it could start is skipped, as a periodic
            # timerfd reports overruns instead of firing late: after a stall the loop is back on
            # its grid at once instead of running a cascade of late ticks
            over = int((end - (t0 + k * h)) // h)
            if over > 0 and k < steps:
                m = min(over, steps - k)
                self._skip(k, m, end - (t0 + k * h))
                k += m
            if counters is not None:  # after the samples they count (record.T_*)
                counters[T_MISSES] = self.misses
                counters[T_SKIPPED] = self.skipped_ticks
                counters[T_LATENCY] = self.n_latency
                counters[T_EXTERNAL] = self.n_ext_latency
                counters[T_TICK] = k
        for rows in (self.q, self.rates):
            if isinstance(rows, np.memmap):
                rows.flush()

    def _skip(self, k: int, m: int, late: float) -> None:
        """Ticks ``k .. k+m-1`` did not run (``late``: how late tick ``k`` would have started,
        s): each is a deadline miss; the plants go through them with the rates they hold (the
        world does not wait), the controllers do not run (a missed cycle's output is the last
        one), nothing goes out on MAVLink or the mesh."""
        h = self.spec.dt
        for j in range(k, k + m):
            self._advance_plants(j)
            self.jitter[j] = late - (j - k) * h  # how late each was when given up (>= h)
            self.busy[j] = 0.0
            self.skipped[j] = True
        self.misses += m
        self.skipped_ticks += m

    def step_rt(self, k: int) -> None:
        """One real-time tick, agent by agent (each agent's attitude -> command chain runs
        back to back, so its latency is that chain's, not the whole worker's)."""
        if not self.preflown:
            self.preflight(k)
        h = self.spec.dt
        t = k * h
        now = time.perf_counter
        bus = self.bus
        self._change_tick = self._plant_tick = k
        for a in self._gcs_ready():  # ground-station commands and parameter edits
            a.vehicle.poll(t, only="gcs")
        self._change_tick = k + 1
        # neighbour states that arrived since the last tick, for every local agent at once (one
        # drain of the transport; a local neighbour's state of this tick is taken next tick)
        tm0 = now()
        heard = bus.poll_many(self._ids)
        self.t_mesh_rx += now() - tm0
        for tm, j, alive in bus.take_liveliness_events():
            self.liveliness.append({"t": tm, "tick": k, "agent": j, "alive": alive})
            if not alive:  # gone (its token vanished): out of the neighbour sums at once
                for a in self._listeners_of.get(j, ()):
                    a.ctrl.table.forget(j)
        omegas: list[tuple[float, float, float]] = []
        qs: list[tuple[float, float, float, float]] = []
        states: list[tuple[int, tuple[float, float, float]]] = []
        nl = self.n_latency
        ms = round((t + h) * 1000.0)
        sent = [0.0] * self._chunk
        for chunk in self._chunks:
            if chunk[0].external:  # a chunk of its own: its controller is outside the fleet
                a = chunk[0]
                w, q, x = external_tick(a, k, h, ms, heard[a.i])
                if a.vehicle.ready:  # the sample is out: its answer's latency from now
                    r = self._ext_row[a.i]
                    self._ext_sent[r] = now()
                    self._ext_ms[r] = ms
                    self.external_samples += 1
                omegas.append(w)
                qs.append(q)
                states.append((a.i, x))
                continue
            nl = realtime_chunk(chunk, k, h, ms, heard, now, omegas, qs,
                                states, sent, self._latency, nl, self.t_phases)
            if self.external_samples:
                self._external_answers(t + h)
        self.n_latency = nl
        # the states go out together (the other workers read them at their next tick anyway)
        if states:
            tm0 = now()
            bus.publish_many(k, states)
            self.t_mesh_tx += now() - tm0
        self.omega[k] = omegas
        self.q[k + 1] = qs
        self._record_rates(k + 1)

    def _external_answers(self, t: float) -> None:
        """Each external vehicle that waits for an answer reads its offboard socket (without
        waiting) until it has it (its latency recorded) or the socket is empty; ``t`` stamps
        what it reads, as the next tick's poll would."""
        now = time.perf_counter
        for r, a in enumerate(self._externals):
            ms = self._ext_ms[r]
            if ms >= 0 and a.vehicle.take_setpoint(ms, t):
                self._ext_latency[self.n_ext_latency] = now() - self._ext_sent[r]
                self.n_ext_latency += 1
                self._ext_ms[r] = -1

    def _await_external(self, until: float, t: float) -> None:
        """Between ticks: wait (``select``) for the answers the external vehicles still wait
        for, reading each as it arrives, until they are in or the monotonic time ``until``.
        A sample still unanswered then is given up (its answer, when it comes, is applied
        all the same)."""
        mono = time.monotonic
        while True:
            fds = [fd for r, fd in enumerate(self._ext_fds) if self._ext_ms[r] >= 0]
            left = until - mono()
            if not fds or left <= 0:
                break
            ready, _, _ = select.select(fds, [], [], left)
            if ready:
                self._external_answers(t)
        for r in range(len(self._ext_ms)):
            self._ext_ms[r] = -1

    @property
    def latency(self) -> Array:
        """Attitude -> command latency samples so far (s), in order (in-fleet controllers)."""
        return self._latency[: self.n_latency]

    @property
    def external_latency(self) -> Array:
        """The external controllers' attitude -> command latency samples so far (s)."""
        return self._ext_latency[: self.n_ext_latency]

    def timing(self) -> dict[str, float]:
        """Jitter, busy time and latency statistics (s)."""
        lat = self.latency if self.n_latency else np.array([math.nan])
        ext = self.external_latency if self.n_ext_latency else np.array([math.nan])
        ran = self.spec.steps - self.first_tick
        jit = self.jitter[self.first_tick:]
        busy = self.busy[self.first_tick:]
        return {
            "ticks": float(ran),
            "first_tick": float(self.first_tick),
            "late_start_ticks": float(self.late_start_ticks),
            "deadline_misses": float(self.misses),
            "skipped_ticks": float(self.skipped_ticks),
            "miss_fraction": self.misses / max(1, ran),
            "jitter_p50_s": float(np.percentile(jit, 50)),
            "jitter_p99_s": float(np.percentile(jit, 99)),
            "jitter_max_s": float(np.max(jit)),
            "busy_p50_s": float(np.percentile(busy, 50)),
            "busy_p99_s": float(np.percentile(busy, 99)),
            "latency_p50_s": _nan_percentile(lat, 50),
            "latency_p99_s": _nan_percentile(lat, 99),
            "latency_samples": float(self.n_latency),
            # external controllers (NaN without one): samples sent to a ready vehicle, answered
            "external_latency_p50_s": _nan_percentile(ext, 50),
            "external_latency_p99_s": _nan_percentile(ext, 99),
            "external_latency_samples": float(self.n_ext_latency),
            "external_samples": float(self.external_samples),
            "mesh_rx_mean_s": self.t_mesh_rx / max(1, ran),
            "mesh_tx_mean_s": self.t_mesh_tx / max(1, ran),
            "plants_mean_s": self.t_phases[0] / max(1, ran),
            "controllers_mean_s": self.t_phases[1] / max(1, ran),
            "setpoints_mean_s": self.t_phases[2] / max(1, ran),
        }


def _nan_percentile(a: Array, p: float) -> float:
    """``np.nanpercentile`` (NaN for no sample, without numpy's "All-NaN slice" warning, which
    a process started by hand would print)."""
    return math.nan if bool(np.all(np.isnan(a))) else float(np.nanpercentile(a, p))


def vehicle_counts(agents: Sequence[Agent]) -> list[dict[str, Any]]:
    """Per vehicle: what it received and refused (signing rejections apart), for the worker's
    stats and the fleet summary."""
    out = []
    for a in agents:
        c = a.vehicle.counters
        o = a.offboard
        sysid, network = mavlink_address(a.i)
        out.append({"agent": a.i, "sysid": sysid, "network": network,
                    "external": a.external,
                    "received": c.received, "sent": c.sent,
                    "bad_frames": c.bad_frames, "unsigned_rejected": c.unsigned_rejected,
                    "bad_signature": c.bad_signature, "replayed": c.replayed,
                    "wrong_target": c.wrong_target, "setpoints": c.setpoints,
                    "params_set": c.params_set, "params_refused": c.params_rejected,
                    "setpoints_rejected": c.setpoints_rejected,
                    "setpoints_ignored": c.setpoints_ignored, "armed": a.vehicle.armed,
                    "custom_mode": a.vehicle.custom_mode, "mode_changes": c.mode_changes,
                    "arms": c.arms, "disarms": c.disarms, "commands_denied": c.commands_denied,
                    "offboard_losses": c.offboard_losses,
                    # an external agent's offboard side is outside the fleet: nothing counted
                    "offboard": {"unsigned_rejected": o.unsigned_rejected if o else 0,
                                 "bad_signature": o.bad_signature if o else 0,
                                 "replayed": o.replayed if o else 0,
                                 "bad_frames": o.bad if o else 0,
                                 "requests": o.requests if o else 0}})
    return out


@contextlib.contextmanager
def _frozen_heap() -> Iterator[None]:
    """Everything allocated during set-up (modules, sockets, Zenoh, numpy) moves to the
    permanent generation for the run: the cyclic collector then scans only what the loop
    allocates, instead of pausing for a full scan of the heap (milliseconds) now and then."""
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()

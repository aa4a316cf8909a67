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
that of :class:`fta_hil.reference.ReferenceFleet` with the matching :class:`WireModel`
(float32 MAVLink fields, the mesh's quantisation) — bit for bit.

Real time (:class:`RealtimeWorker`): wall-clock loops at the control rate; nothing waits, a
command reaches its plant at the next tick, and misses, jitter and latency are measured. Faults
(:mod:`fta_hil.faults`) are injected there: a lossy, slow mesh, and liveliness losses that
take a dead neighbour out of the sums at once.
"""

from __future__ import annotations

import contextlib
import gc
import itertools
import json
import math
import select
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, ClassVar, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from bridge.offboard import OffboardLink
from bridge.vehicle import MavlinkVehicle, VehiclePorts
from firmware_model.controller import Controller
from firmware_model.params import ParamStore

from .errors import ConfigError, FtaHilError
from .graphs import Graph
from .plant import Plant
from .tick import Agent, realtime_chunk

__all__ = ["FleetError", "FleetSpec", "LockstepWorker", "MeshBus", "PortPlan"]

Array = NDArray[np.float64]


class FleetError(FtaHilError, RuntimeError):
    """A fleet could not proceed (a peer did not answer in time, a child process died)."""


class MeshBus(Protocol):
    """What the fleet needs of a :mod:`bridge.mesh` neighbour bus."""

    def attach(self, agent: int, neighbours: Sequence[int]) -> None: ...

    def publish_many(self, tick: int, states: Sequence[tuple[int, Sequence[float]]]) -> None: ...

    def wait_many(self, tick: int, agents: Sequence[int], timeout: float
                  ) -> dict[int, dict[int, Any]]: ...

    def poll_many(self, agents: Sequence[int]) -> dict[int, list[Any]]: ...

    def take_liveliness_events(self) -> list[tuple[float, int, bool]]: ...

    def close(self) -> None: ...


#: Vehicles on one MAVLink network: system ids 1..254 (0 is broadcast; 255 is the ground
#: station's by convention, QGroundControl's and MAVProxy's own id).
SYSIDS_PER_NETWORK = 254


def mavlink_address(i: int) -> tuple[int, int]:
    """``(system id, network)`` of agent ``i``: agents 0..253 are systems 1..254 of network 0
    (ground-station port ``gcs_port``), agents 254..507 systems 1..254 of network 1
    (``gcs_port + 1``), and so on; a ground station sees each network on its own port, as it
    would see fleets behind separate MAVLink routers."""
    return i % SYSIDS_PER_NETWORK + 1, i // SYSIDS_PER_NETWORK


def networks_for(n: int) -> int:
    """MAVLink networks (ground-station ports) a fleet of ``n`` agents needs."""
    return max(1, -(-n // SYSIDS_PER_NETWORK))


@dataclass(frozen=True)
class PortPlan:
    """UDP ports after PX4 SITL (vehicle ``i``): offboard ``base_offboard + i`` (vehicle side) and
    ``base_offboard_remote + i`` (controller side); ground station: from ``base_gcs_local + i``
    to ``gcs_port`` (to ``gcs_port + 1`` for agents 254..507, the second MAVLink network: see
    :func:`mavlink_address`). All on ``host`` (loopback)."""

    host: str = "127.0.0.1"
    base_offboard: int = 14580
    base_offboard_remote: int = 14540
    base_gcs_local: int = 18570
    gcs_port: int = 14550

    #: Largest fleet on PX4 SITL's own ports: beyond it 14540+i reaches the ground station's
    #: 14550 (PX4's multi-vehicle SITL scripts stop at the same point)
    PX4_MAX_AGENTS: ClassVar[int] = 10
    #: Where a larger fleet's ports start (offboard remote, then vehicle offboard, then
    #: ground-station local ports, each ``n`` wide)
    WIDE_BASE: ClassVar[int] = 30000

    @classmethod
    def for_fleet(cls, n: int, *, offset: int = 0, gcs_port: int = 14550) -> PortPlan:
        """The default plan for ``n`` agents: PX4 SITL's ports (offboard 14580+i <-> 14540+i,
        ground station from 18570+i) up to :attr:`PX4_MAX_AGENTS` agents; a larger fleet gets
        three adjacent ranges from :attr:`WIDE_BASE` (controller side ``30000+i``, vehicle side
        ``30000+n+i``, ground-station local ``30000+2n+i``). ``offset`` shifts every base (two
        fleets side by side); the ground-station port stays ``gcs_port``."""
        if n <= cls.PX4_MAX_AGENTS:
            return cls(base_offboard=14580 + offset, base_offboard_remote=14540 + offset,
                       base_gcs_local=18570 + offset, gcs_port=gcs_port)
        b = cls.WIDE_BASE + offset
        return cls(base_offboard=b + n, base_offboard_remote=b, base_gcs_local=b + 2 * n,
                   gcs_port=gcs_port)

    @classmethod
    def free(cls, n: int, *, seed: int | None = None) -> PortPlan:
        """A plan whose ``3 n + 1`` UDP ports (one more per further MAVLink network) were all
        free a moment ago (for tests and for fleets run side by side): random bases in
        20000..60000, each range probed by binding."""
        import random
        import socket

        rng = random.Random(seed)
        nets = networks_for(n)
        for _ in range(200):
            base = rng.randrange(20000, 60000 - 4 * n - 10)
            ports = list(range(base, base + 3 * n + nets))
            socks = []
            try:
                for p in ports:
                    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                    socks.append(s)
                    s.bind(("127.0.0.1", p))
            except OSError:
                continue
            finally:
                for s in socks:
                    s.close()
            return cls(base_offboard=base, base_offboard_remote=base + n,
                       base_gcs_local=base + 2 * n, gcs_port=base + 3 * n)
        raise FleetError(f"no free range of {3 * n + nets} UDP ports found on 127.0.0.1")

    def vehicle(self, i: int) -> VehiclePorts:
        return VehiclePorts.px4(i, host=self.host, offboard_base=self.base_offboard,
                                offboard_remote_base=self.base_offboard_remote,
                                gcs_local_base=self.base_gcs_local,
                                gcs_port=self.gcs_port + mavlink_address(i)[1])

    def gcs_ports(self, n: int) -> list[int]:
        """The ground-station port of each MAVLink network of a fleet of ``n`` agents."""
        return [self.gcs_port + k for k in range(networks_for(n))]

    def check(self, n: int) -> None:
        for name, base in (("base_offboard", self.base_offboard),
                           ("base_offboard_remote", self.base_offboard_remote),
                           ("base_gcs_local", self.base_gcs_local)):
            if not (1024 <= base and base + n - 1 <= 65535):
                raise ConfigError(f"ports.{name}", base, f"1024 .. {65535 - n + 1} for {n} agents")
        ranges = sorted([(self.base_offboard, "base_offboard"),
                         (self.base_offboard_remote, "base_offboard_remote"),
                         (self.base_gcs_local, "base_gcs_local")])
        for (a, na), (b, nb) in itertools.pairwise(ranges):
            if a + n > b:
                raise ConfigError(f"ports.{nb}", b, f">= {a + n} ({na} + {n} agents overlap it)")
        last = self.gcs_ports(n)[-1]
        if not 1024 <= self.gcs_port <= last <= 65535:
            raise ConfigError("ports.gcs_port", self.gcs_port,
                              f"1024 .. {65535 - (last - self.gcs_port)} for {n} agents")
        for base, nm in ranges:
            if base <= last and self.gcs_port < base + n:
                what = (f"{self.gcs_port} .. {last} (one port per {SYSIDS_PER_NETWORK} vehicles) "
                        if last > self.gcs_port else "")
                raise ConfigError("ports.gcs_port", self.gcs_port,
                                  f"{what}outside {nm} {base} .. {base + n - 1}")


@dataclass(frozen=True)
class FleetSpec:
    """Everything a worker needs to rebuild its agents (JSON-serialisable)."""

    n: int
    edges: list[tuple[int, int]]
    weights: list[float]
    x0: list[list[float]]
    params: list[dict[str, float]]  # firmware parameter overrides per agent
    dt: float
    steps: int
    mode: Literal["lockstep", "realtime"] = "lockstep"
    transport: Literal["loopback", "zenoh", "can"] = "loopback"
    ports: PortPlan = field(default_factory=PortPlan)
    fleet: str = "fta"
    offboard_timeout: float = 1.0
    peer_timeout: float = 10.0
    tlog: bool = True
    speed_factor: float = 0.0  # lockstep pacing: simulated s per wall s (0: as fast as possible)
    #: real time: what a worker does between ticks, "sleep" (then a short spin) or "spin"
    idle: Literal["sleep", "spin"] = "sleep"
    faults: dict[str, Any] = field(default_factory=dict)  # fta_hil.faults.Faults.to_dict()
    #: MAVLink 2 signing: the key file (see :mod:`bridge.signing`; the key itself never goes
    #: into the spec); None: unsigned
    signing_key_file: str | None = None

    def graph(self) -> Graph:
        return Graph.from_edges(self.n, self.edges, self.weights)

    def to_json(self) -> str:
        d = self.__dict__.copy()
        d["ports"] = self.ports.__dict__
        return json.dumps(d)

    @classmethod
    def from_json(cls, text: str) -> FleetSpec:
        d = json.loads(text)
        d["ports"] = PortPlan(**d["ports"])
        d["edges"] = [tuple(e) for e in d["edges"]]
        return cls(**d)


def LocalAgent(i: int, spec: FleetSpec, graph: Graph, tlog: BinaryIO | None, *,
               signing_key: bytes | None = None) -> Agent:
    """Plant + MAVLink vehicle + offboard link + firmware controller of agent ``i`` of
    ``spec`` (an :class:`fta_hil.tick.Agent`)."""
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


class LockstepWorker:
    """Runs agents ``agent_ids`` of ``spec`` in lockstep over ``bus``."""

    def __init__(self, spec: FleetSpec, agent_ids: Sequence[int], bus: MeshBus,
                 tlog_dir: Path | None = None) -> None:
        if spec.mode != "lockstep":
            raise ConfigError("mode", spec.mode, "lockstep for LockstepWorker")
        if not (math.isfinite(spec.speed_factor) and spec.speed_factor >= 0):
            raise ConfigError("speed_factor", spec.speed_factor, "a finite number >= 0")
        if spec.idle not in ("sleep", "spin"):
            raise ConfigError("idle", spec.idle, "sleep | spin")
        if spec.dt < 1e-3:
            raise ConfigError("dt", spec.dt, ">= 0.001 s in lockstep (ticks travel as "
                              "MAVLink time_boot_ms)")
        self.spec = spec
        self.graph = spec.graph()
        self.bus = bus
        self.agents: list[Agent] = []
        self._tlogs: list[BinaryIO] = []
        key = load_signing_key(spec)
        try:
            for i in agent_ids:
                tl = None
                if tlog_dir is not None and spec.tlog:
                    tlog_dir.mkdir(parents=True, exist_ok=True)
                    tl = open(tlog_dir / f"agent{i + 1}.tlog", "wb")  # noqa: SIM115 (closed in close())
                    self._tlogs.append(tl)
                a = LocalAgent(i, spec, self.graph, tl, signing_key=key)
                self.agents.append(a)
                bus.attach(i, a.neighbours)
        except Exception:
            self.close()
            raise
        self.tick = 0
        self._ids = [a.i for a in self.agents]
        # boundary agents (a neighbour in another worker) go first in every phase of a lockstep
        # tick: their states leave early, and the interior's work hides the mesh's latency
        here = set(self._ids)
        self._boundary = [a for a in self.agents if any(j not in here for j in a.neighbours)]
        self._interior = [a for a in self.agents if all(j in here for j in a.neighbours)]
        self._order = self._boundary + self._interior
        self._published: dict[int, tuple[float, float, float]] = {}
        self.republished = 0
        # one poll(2) call per tick tells which ground-station sockets have anything waiting
        self._gcs_poller = select.poll()
        self._gcs_of: dict[int, Agent] = {}
        for a in self.agents:
            fd = a.vehicle.links[1].udp.sock.fileno()
            self._gcs_poller.register(fd, select.POLLIN)
            self._gcs_of[fd] = a
        self.q = np.empty((spec.steps + 1, len(self.agents), 4))
        self.omega = np.zeros((spec.steps, len(self.agents), 3))
        self.t_wait_mesh = 0.0
        self.t_barrier = 0.0  # of which: waiting for the neighbours' states (lockstep)
        self.t_wait_mav = 0.0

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
                who = "; ".join(f"agent {i} from {js}" for i, js in sorted(missing.items())[:8])
                raise FleetError(f"tick {k}: no tick-{k} state within {timeout} s: {who}")
            self.republished += 1
            self.bus.publish_many(k, list(self._published.items()))
            time.sleep(0.002)
            pause = min(2 * pause, 0.5)

    def _gcs_ready(self) -> list[Agent]:
        return [self._gcs_of[fd] for fd, _ in self._gcs_poller.poll(0)]

    def _ms(self, k: int) -> int:
        return round(k * self.spec.dt * 1000.0)

    def run(self) -> None:
        """All ticks; with ``speed_factor > 0`` tick ``k`` starts no earlier than
        ``k h / speed_factor`` wall seconds after the first (PX4 SITL's lockstep speed factor:
        1 keeps ground stations' 1 Hz heartbeat timing real)."""
        for r, a in enumerate(self.agents):
            self.q[0, r] = a.plant.q
        sf = self.spec.speed_factor
        t0 = time.monotonic()
        with _frozen_heap():
            for k in range(self.spec.steps):
                if sf > 0:
                    delay = t0 + k * self.spec.dt / sf - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                self.step()

    def step(self) -> None:
        k = self.tick
        h = self.spec.dt
        t = k * h
        ms = self._ms(k)
        timeout = self.spec.peer_timeout
        for a in self._gcs_ready():
            a.vehicle.poll(t, only="gcs")  # ground-station commands and parameter edits
        for a in self._order:
            a.vehicle.service(t)
            a.vehicle.send_attitude_quaternion(only="offboard")
        # 2. controllers take their sample and publish x_i (a batch for the boundary agents,
        # then one for the interior)
        published = self._published
        for group in (self._boundary, self._interior):
            pending = group
            deadline = time.monotonic() + timeout
            while pending:
                rest = []
                for a in pending:
                    s = a.offboard.take(ms)  # lockstep: exactly one sample is on its way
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
        # 3. controllers wait for their neighbours (the interior's are all here), step, answer
        t0 = time.perf_counter()
        for group in (self._interior, self._boundary):
            if not group:
                continue
            tb = time.perf_counter()
            got = self._wait_neighbours(k, timeout, group)
            self.t_barrier += time.perf_counter() - tb
            for a in group:
                update = a.ctrl.table.update
                for j, m in got[a.i].items():
                    x = m.x
                    update(j, x[0], x[1], x[2], k)
                a.offboard.send_rates(ms, a.ctrl.step(k))
        self.t_wait_mesh += time.perf_counter() - t0
        # 4. vehicles apply the answer to tick k
        t0 = time.perf_counter()
        waiting = self._order
        deadline = time.monotonic() + timeout
        while waiting:
            still: list[Agent] = []
            for ag in waiting:
                if not ag.vehicle.take_setpoint(ms, t):
                    still.append(ag)
            waiting = still
            if waiting and time.monotonic() > deadline:
                raise FleetError(f"tick {k}: the vehicles of agents {[ag.i for ag in waiting]} got no "
                                 f"setpoint within {timeout} s")
        self._advance_plants(k)
        self.t_wait_mav += time.perf_counter() - t0
        self.tick = k + 1

    def _advance_plants(self, k: int) -> None:
        """Every plant holds its vehicle's applied rates for one period: rows ``omega[k]`` and
        ``q[k + 1]``."""
        h = self.spec.dt
        omegas = []
        qs = []
        for a in self.agents:
            w = a.vehicle.applied_rates()
            omegas.append(w)
            a.plant.step(h, w)
            qs.append(a.plant.q)
        self.omega[k] = omegas
        self.q[k + 1] = qs

    def close(self) -> None:
        for a in self.agents:
            a.close()
        self.agents = []
        for f in self._tlogs:
            f.close()
        self._tlogs = []

    def __enter__(self) -> LockstepWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


#: Real time, ``idle = "sleep"``: a tick's wait ends in a spin this long (s), for the start
#: jitter of a sleep's wake-up
_SPIN_TAIL = 3e-4


class RealtimeWorker(LockstepWorker):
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
    """

    def __init__(self, spec: FleetSpec, agent_ids: Sequence[int], bus: MeshBus,
                 tlog_dir: Path | None = None, *, first_tick: int = 0,
                 traj_path: Path | None = None) -> None:
        from .faults import Faults

        faults = Faults.from_dict(spec.faults)
        if faults.lossy:  # each worker loses and delays its own receptions (seeded per worker)
            from bridge.mesh.faults import FaultyBus

            bus = FaultyBus(bus, drop=faults.drop, delay=faults.delay,  # type: ignore[arg-type]
                            seed=faults.seed * 100003 + min(agent_ids))
        super().__init__(_as_lockstep(spec), agent_ids, bus, tlog_dir)
        self.spec = spec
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
        #: agents whose attitude -> command chains run phase by phase together (plants, then
        #: controllers, then setpoints): the same code for several agents in a row runs warm,
        #: at the price of a latency of about a chunk's work
        self._chunk = 4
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
        t0 = (self.start_at if self.start_at is not None else now() + 0.05)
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
        steps = self.spec.steps
        k = k0
        while k < steps:
            due = t0 + k * h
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
        if isinstance(self.q, np.memmap):
            self.q.flush()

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
        h = self.spec.dt
        t = k * h
        now = time.perf_counter
        bus = self.bus
        for a in self._gcs_ready():  # ground-station commands and parameter edits
            a.vehicle.poll(t, only="gcs")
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
        agents = self.agents
        for c0 in range(0, len(agents), self._chunk):
            nl = realtime_chunk(agents[c0:c0 + self._chunk], k, h, ms, heard, now, omegas, qs,
                                states, sent, self._latency, nl, self.t_phases)
        self.n_latency = nl
        # the states go out together (the other workers read them at their next tick anyway)
        if states:
            tm0 = now()
            bus.publish_many(k, states)
            self.t_mesh_tx += now() - tm0
        self.omega[k] = omegas
        self.q[k + 1] = qs

    @property
    def latency(self) -> Array:
        """Attitude -> command latency samples so far (s), in order."""
        return self._latency[: self.n_latency]

    def timing(self) -> dict[str, float]:
        """Jitter, busy time and latency statistics (s)."""
        lat = self.latency if self.n_latency else np.array([math.nan])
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
            "latency_p50_s": float(np.nanpercentile(lat, 50)),
            "latency_p99_s": float(np.nanpercentile(lat, 99)),
            "latency_samples": float(self.n_latency),
            "mesh_rx_mean_s": self.t_mesh_rx / max(1, ran),
            "mesh_tx_mean_s": self.t_mesh_tx / max(1, ran),
            "plants_mean_s": self.t_phases[0] / max(1, ran),
            "controllers_mean_s": self.t_phases[1] / max(1, ran),
            "setpoints_mean_s": self.t_phases[2] / max(1, ran),
        }


def load_signing_key(spec: FleetSpec) -> bytes | None:
    """The spec's signing key (None: signing off); a bad key file is a :class:`ConfigError`
    naming the file, its size and what is allowed."""
    if spec.signing_key_file is None:
        return None
    from bridge.signing import SigningKeyError, load_key_file

    try:
        return load_key_file(spec.signing_key_file)
    except SigningKeyError as e:
        raise ConfigError("signing_key_file", spec.signing_key_file, e.allowed,
                          e.problem) from None


def vehicle_counts(agents: Sequence[Agent]) -> list[dict[str, Any]]:
    """Per vehicle: what it received and refused (signing rejections apart), for the worker's
    stats and the fleet summary."""
    out = []
    for a in agents:
        c = a.vehicle.counters
        o = a.offboard
        sysid, network = mavlink_address(a.i)
        out.append({"agent": a.i, "sysid": sysid, "network": network,
                    "received": c.received, "sent": c.sent,
                    "bad_frames": c.bad_frames, "unsigned_rejected": c.unsigned_rejected,
                    "bad_signature": c.bad_signature, "replayed": c.replayed,
                    "wrong_target": c.wrong_target, "setpoints": c.setpoints,
                    "offboard": {"unsigned_rejected": o.unsigned_rejected,
                                 "bad_signature": o.bad_signature, "replayed": o.replayed,
                                 "bad_frames": o.bad}})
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


def _as_lockstep(spec: FleetSpec) -> FleetSpec:
    from dataclasses import replace

    return replace(spec, mode="lockstep")


def spec_from_scenario(sc: Any, *, duration: float | None = None, dt: float | None = None,
                       mode: Literal["lockstep", "realtime"] = "lockstep",
                       transport: Literal["loopback", "zenoh", "can"] = "loopback",
                       ports: PortPlan | None = None, protocol: Any = None,
                       tlog: bool = True, speed_factor: float = 0.0,
                       idle: Literal["sleep", "spin"] = "sleep",
                       faults: dict[str, Any] | None = None,
                       signing_key_file: str | None = None) -> FleetSpec:
    """A :class:`FleetSpec` for a :class:`fta_hil.scenarios.Scenario` (firmware parameters from
    :func:`fta_hil.reference.params_for_agent`)."""
    from .reference import params_for_agent

    h = dt if dt is not None else sc.dt
    dur = duration if duration is not None else sc.duration
    proto = protocol if protocol is not None else sc.protocol
    g = sc.graph
    steps = round(dur / h)
    if steps < 1:
        raise ConfigError("duration", dur, f">= dt ({h} s)")
    stores = [params_for_agent(proto, i, base_hz=1.0 / h) for i in range(g.n)]
    from firmware_model.params import PARAMS

    params = [{p[0]: st.values[k] for k, p in enumerate(PARAMS)} for st in stores]
    pp = ports or PortPlan()
    pp.check(g.n)
    return FleetSpec(n=g.n, edges=[(int(a), int(b)) for a, b in g.edges],
                     weights=[float(w) for w in g.weights],
                     x0=[[float(v) for v in row] for row in sc.x0], params=params, dt=h,
                     steps=steps, mode=mode, transport=transport, ports=pp, tlog=tlog,
                     speed_factor=speed_factor, idle=idle, faults=dict(faults or {}),
                     signing_key_file=signing_key_file)


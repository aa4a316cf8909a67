"""bridge.mesh: one contract test class run against every entry of the backend registry
(``bridge.mesh.registry.MESH_BACKENDS``), then the registry itself, the backend-specific parts
(configuration refusals, wire formats, liveliness of killed and frozen processes) and the
benchmark.

Harnesses (how the contract makes connected buses of an entry and writes raw messages on its
wire): in-process loopback (the reference), Zenoh peers connected along the graph, Zenoh
clients of one router (``run_router``), python-can ``virtual``; an entry without a harness
fails the contract. Zenoh and CAN buses are opened by the registry's factories, as a worker
opens them. Malformed and out-of-order input
is injected with a raw transport write (a raw Zenoh put, a raw CAN frame, ``LoopbackHub.inject``).
Every wait is a polling loop on a condition with a generous deadline; nothing relies on a bare
sleep. Ports come from binding 127.0.0.1:0. All randomness is seeded.
"""

from __future__ import annotations

import abc
import json
import math
import os
import random
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, TypeVar

import can
import pytest
import zenoh

from bridge.mesh import EXACT, INT16, ConfigError, LoopbackBus, LoopbackHub, MeshError, NeighbourBus
from bridge.mesh.base import Codec, StateMsg, check_x, unwrap
from bridge.mesh.can_bus import (
    KIND_HEARTBEAT,
    KIND_STATE,
    CanBus,
    CanConfig,
    can_id,
    heartbeat_frame,
    open_can,
    state_frame,
)
from bridge.mesh.registry import MESH_BACKENDS, MeshBackend, MeshSite, mesh_backend
from bridge.mesh.zenoh_bus import (
    PAYLOAD,
    PAYLOAD_SIZE,
    ZenohBus,
    ZenohConfig,
    check_endpoint,
    decode_state,
    encode_state,
    endpoint,
    run_router,
    state_key,
)
from fta_hil.bench.mesh import bench_mesh
from tests.helpers import ROOT as REPO
from tests.helpers import free_tcp_port as free_port
from tests.helpers import until

T = TypeVar("T")
PI = math.pi


def delta(after: dict[str, int], before: dict[str, int]) -> dict[str, int]:
    return {k: after.get(k, 0) - before.get(k, 0) for k in set(after) | set(before)
            if after.get(k, 0) != before.get(k, 0)}


def matching(pub: zenoh.Publisher) -> bool:
    """Whether a subscriber matches ``pub`` (the 1.x stub types ``matching_status`` as bool, the
    object returned is a ``MatchingStatus``)."""
    st: Any = pub.matching_status
    return bool(getattr(st, "matching", st))


def n_counted(bus: NeighbourBus, agent: int, before: dict[str, int]) -> int:
    """Poll ``bus`` (drains its transport), then count counter increments since ``before``."""
    bus.poll(agent)
    return sum(delta(bus.counters, before).values())


# ---------------------------------------------------------------------------------------------
# Backends under the contract: each makes connected buses and writes raw messages on its wire.

Graph = dict[int, Sequence[int]]


class Backend(abc.ABC):
    """The contract's harness of one registry entry (``entry``): its codec is the entry's."""

    name: str
    seq_modulus: int
    #: a closed bus's agents disappear from the others' alive() within this many seconds
    gone_bound: float

    def __init__(self, entry: MeshBackend) -> None:
        self.entry = entry
        self.buses: list[NeighbourBus] = []

    @property
    def codec(self) -> Codec:
        """What the registry says the wire does (the reference's wire model applies it)."""
        return self.entry.codec

    def make(self, graph: Graph, placement: Sequence[Sequence[int]], *, wait: bool = True
             ) -> list[NeighbourBus]:
        """One bus per entry of ``placement``, serving those agents; wait until every agent
        sees all its neighbours alive."""
        host = {a: b for b, agents in enumerate(placement) for a in agents}
        made = []
        for b, agents in enumerate(placement):
            linked = sorted({host[n] for a in agents for n in graph[a] if host.get(n, b) < b}
                            | {host[a2] for a2, ns in graph.items() for a in agents
                               if a in ns and host.get(a2, b) < b})
            bus = self.new_bus(b, linked)
            self.buses.append(bus)
            made.append(bus)
            for a in agents:
                bus.attach(a, graph[a])
        if wait:
            for bus, agents in zip(made, placement, strict=True):
                for a in agents:
                    want = {n for n in graph[a] if n in host}
                    assert bus.wait_alive(a, 5.0, want) >= want, f"{self.name}: agent {a} alone"
        return made

    @abc.abstractmethod
    def new_bus(self, index: int, linked: Sequence[int]) -> NeighbourBus:
        """Bus number ``index``, connected to the earlier buses ``linked`` (where it matters)."""

    @abc.abstractmethod
    def inject(self, sender: int, seq: int, tick: int, x: tuple[float, float, float]) -> None:
        """Write one well-formed state message on the wire as ``sender``."""

    @abc.abstractmethod
    def inject_malformed(self, sender: int) -> dict[str, int]:
        """Write malformed traffic as ``sender``; return the expected counter increments."""

    def close(self) -> None:
        for b in self.buses:
            b.close()


class LoopbackBackend(Backend):
    """Buses on one hub (the registry's factory gives a worker process a hub of its own)."""

    name = "loopback"
    seq_modulus = 1 << 64
    gone_bound = 0.1

    def __init__(self, entry: MeshBackend) -> None:
        super().__init__(entry)
        self.hub = LoopbackHub()

    def new_bus(self, index: int, linked: Sequence[int]) -> NeighbourBus:
        return LoopbackBus(self.hub, codec=self.entry.codec)

    def inject(self, sender: int, seq: int, tick: int, x: tuple[float, float, float]) -> None:
        self.hub.inject(sender, seq, tick, x)

    def inject_malformed(self, sender: int) -> dict[str, int]:
        for x in [(math.nan, 0.0, 0.0), (0.0, math.inf, 0.0), (PI, 0.0, 0.0), (2.0, 2.0, 2.0),
                  (1e200, 1e200, 0.0)]:
            self.hub.inject(sender, 1000, 0, x)
        return {"nonfinite": 2, "range": 3}


class ZenohBackend(Backend):
    """Sessions opened by the registry's factory as a real-time worker's (drop on congestion,
    batching: Zenoh's defaults), peers connected along the graph or clients of one router."""

    seq_modulus = 1 << 32
    gone_bound = 0.5  # the lease; a clean close is seen in a few ms

    def __init__(self, entry: MeshBackend, routed: bool) -> None:
        super().__init__(entry)
        self.routed = routed
        self.name = "zenoh-router" if routed else "zenoh-peer"
        self.fleet = "t" + uuid.uuid4().hex[:8]
        self.ports: list[int] = []
        self._router_cm: Any = None
        self._raw: zenoh.Session | None = None
        self._raw_pubs: dict[int, zenoh.Publisher] = {}
        if routed:
            self.router_port = free_port()
            self._router_cm = run_router(endpoint(self.router_port))
            self._router_cm.__enter__()

    def new_bus(self, index: int, linked: Sequence[int]) -> NeighbourBus:
        if self.routed:
            return self.entry.open(MeshSite(self.fleet, realtime=True,
                                            router=endpoint(self.router_port)))
        port = free_port()
        self.ports.append(port)
        return self.entry.open(MeshSite(self.fleet, realtime=True, listen=f"127.0.0.1:{port}",
                                        connect=tuple(f"127.0.0.1:{self.ports[b]}"
                                                      for b in linked)))

    def raw_publisher(self, sender: int) -> zenoh.Publisher:
        if self._raw is None:
            connect = ((endpoint(self.router_port),) if self.routed
                       else tuple(endpoint(p) for p in self.ports))
            mode = "client" if self.routed else "peer"
            self._raw = zenoh.open(ZenohConfig(mode=mode, connect=connect).to_zenoh())
        pub = self._raw_pubs.get(sender)
        if pub is None:
            pub = self._raw.declare_publisher(state_key(self.fleet, sender))
            until(lambda: matching(pub), 5.0, "a subscriber matching the raw put")
            self._raw_pubs[sender] = pub
        return pub

    def inject(self, sender: int, seq: int, tick: int, x: tuple[float, float, float]) -> None:
        self.raw_publisher(sender).put(encode_state(sender, seq, tick, x))

    def inject_malformed(self, sender: int) -> dict[str, int]:
        pub = self.raw_publisher(sender)
        good = encode_state(sender, 1000, 0, (0.1, 0.2, 0.3))
        pub.put(b"")
        pub.put(good[:-1])
        pub.put(good + b"\0")
        pub.put(bytes([2]) + good[1:])  # version 2
        pub.put(good[:1] + bytes([0x80]) + good[2:])  # unknown flag
        pub.put(PAYLOAD.pack(1, 0, sender + 1, 1000, 0, 0.1, 0.2, 0.3))  # key/sender mismatch
        pub.put(encode_state(sender, 1000, 0, (math.nan, 0.0, 0.0)))
        pub.put(encode_state(sender, 1000, 0, (0.0, 0.0, -math.inf)))
        pub.put(encode_state(sender, 1000, 0, (0.0, PI, 0.0)))
        pub.put(encode_state(sender, 1000, 0, (1e300, 1e300, 1e300)))
        pub.delete()
        return {"length": 3, "version": 1, "flags": 1, "sender": 1, "nonfinite": 2, "range": 2,
                "delete": 1}

    def close(self) -> None:
        try:
            super().close()
        finally:
            if self._raw is not None:
                self._raw.close()  # type: ignore[no-untyped-call]
            if self._router_cm is not None:
                self._router_cm.__exit__(None, None, None)


class CanBackend(Backend):
    """Buses opened by the registry's factory as a lockstep worker's (python-can ``virtual``
    channel ``fta-<fleet>``, heartbeat 0.1 s, timeout 0.5 s)."""

    name = "can-virtual"
    seq_modulus = 32
    gone_bound = 0.5  # the goodbye heartbeat is immediate; the timeout is 0.5 s

    def __init__(self, entry: MeshBackend) -> None:
        super().__init__(entry)
        self.fleet = "t" + uuid.uuid4().hex
        self.channel = f"fta-{self.fleet}"
        self._raw: can.BusABC | None = None

    def new_bus(self, index: int, linked: Sequence[int]) -> NeighbourBus:
        return self.entry.open(MeshSite(self.fleet))

    @property
    def raw(self) -> can.BusABC:
        if self._raw is None:
            self._raw = open_can("virtual", self.channel)
        return self._raw

    def inject(self, sender: int, seq: int, tick: int, x: tuple[float, float, float]) -> None:
        self.raw.send(state_frame(sender, 0, seq, tick, x))

    def inject_malformed(self, sender: int) -> dict[str, int]:
        sid = can_id(KIND_STATE, 0, sender)
        good = bytes(state_frame(sender, 0, 5, 0, (0.1, 0.2, 0.3)).data)
        frames = [
            can.Message(arbitration_id=sid, data=good[:7], is_extended_id=True),  # dlc
            can.Message(arbitration_id=sid, data=good[:6] + bytes([0, 0x00]), is_extended_id=True),
            can.Message(arbitration_id=sid, data=good[:6] + bytes([0, 0xA0 | 3]),  # toggle set
                        is_extended_id=True),
            can.Message(arbitration_id=sid, data=bytes([0x00, 0x80]) + good[2:],  # count -32768
                        is_extended_id=True),
            can.Message(arbitration_id=sid, is_remote_frame=True, dlc=8, is_extended_id=True),
            can.Message(arbitration_id=can_id(5, 0, sender), data=good, is_extended_id=True),
            can.Message(arbitration_id=can_id(KIND_HEARTBEAT, 0, sender), data=bytes([9, 0xC0]),
                        is_extended_id=True),  # status 9
            can.Message(arbitration_id=can_id(KIND_HEARTBEAT, 0, sender), data=bytes([1]),
                        is_extended_id=True),  # dlc
            # not for this protocol / fleet: filtered out, not counted
            can.Message(arbitration_id=0x123, data=good, is_extended_id=False),
            can.Message(arbitration_id=can_id(KIND_STATE, 1, sender), data=good, is_extended_id=True),
        ]
        for f in frames:
            self.raw.send(f)
        return {"dlc": 2, "tail": 2, "range": 1, "frame": 1, "kind": 1, "status": 1}

    def close(self) -> None:
        try:
            super().close()
        finally:
            if self._raw is not None:
                self._raw.shutdown()


#: The contract's harnesses of each registry entry, by label (an entry joined in several
#: ways has several). A new entry of the registry is run through the contract with its
#: harness, and fails it without one.
HARNESSES: dict[str, dict[str, Callable[[MeshBackend], Backend]]] = {
    "loopback": {"loopback": LoopbackBackend},
    "zenoh": {"zenoh-peer": lambda e: ZenohBackend(e, routed=False),
              "zenoh-router": lambda e: ZenohBackend(e, routed=True)},
    "can": {"can-virtual": CanBackend},
}


def _contract_params() -> list[Any]:
    """One parameter per harness of every registry entry (one for an entry without any)."""
    return [pytest.param((name, label), id=label) for name in MESH_BACKENDS
            for label in (HARNESSES.get(name) or {f"{name}-without-harness": None})]


@pytest.fixture(params=_contract_params())
def backend(request: pytest.FixtureRequest) -> Iterator[Backend]:
    name, label = request.param
    make = HARNESSES.get(name, {}).get(label)
    if make is None:
        pytest.fail(f"mesh backend {name!r} of bridge.mesh.registry has no contract harness: "
                    f"add one to HARNESSES in {Path(__file__).name}")
    b = make(MESH_BACKENDS[name])
    try:
        yield b
    finally:
        b.close()


def ring(n: int) -> Graph:
    return {i: ((i - 1) % n, (i + 1) % n) for i in range(n)}


def line(n: int) -> Graph:
    return {i: tuple(j for j in (i - 1, i + 1) if 0 <= j < n) for i in range(n)}


def rand_x(rng: random.Random, radius: float = 2.5) -> tuple[float, float, float]:
    while True:
        x = (rng.uniform(-radius, radius), rng.uniform(-radius, radius), rng.uniform(-radius, radius))
        if math.sqrt(x[0] ** 2 + x[1] ** 2 + x[2] ** 2) < radius:
            return x


# ---------------------------------------------------------------------------------------------
# The contract


class TestContract:
    """What every NeighbourBus backend does, identically."""

    def test_publish_poll_latest_wins(self, backend: Backend) -> None:
        a, b = backend.make(line(2), [[0], [1]])
        xs = [(0.01 * k, -0.02 * k, 0.5) for k in range(10)]
        for k, x in enumerate(xs):
            assert a.publish(0, k, x) == k
        got: list[StateMsg] = []

        def newest_is_last() -> bool:
            batch = b.poll(1)
            assert len(batch) <= 1 and all(m.sender == 0 for m in batch)  # one per sender
            got.extend(batch)
            return bool(got) and got[-1].tick == 9

        until(newest_is_last, 5.0, "tick 9")
        assert [m.seq for m in got] == sorted({m.seq for m in got})  # increasing, no repeats
        assert got[-1] == StateMsg(0, 9, 9, backend.codec.roundtrip(xs[9]))
        if not backend.entry.spans_processes:  # in-process: everything was there at the first poll
            assert len(got) == 1
        assert b.poll(1) == []  # nothing new
        assert a.poll(0) == []  # a hears nothing from itself
        assert b.counters.get("accepted", 0) >= 1 and "out_of_order" not in b.counters

    @pytest.mark.parametrize("batched", [False, True], ids=["per-agent", "batched"])
    def test_lockstep_consensus_equals_reference(self, backend: Backend, batched: bool) -> None:
        """Five agents on a ring served by three buses (two of them serve two agents), each
        bus driven by its own thread in lockstep through wait() alone (or publish_many and
        wait_many, as a fleet worker does); the trajectory equals an in-process reference that
        applies the codec, bit for bit."""
        n, ticks, gain = 5, 12, 0.2
        graph = ring(n)
        placement = [[0, 1], [2], [3, 4]]
        buses = backend.make(graph, placement)
        rng = random.Random(7)
        x0 = [rand_x(rng, 1.0) for _ in range(n)]
        rt = backend.codec.roundtrip

        def step(xi: tuple[float, float, float], xj: list[tuple[float, float, float]]
                 ) -> tuple[float, float, float]:
            u = [sum(v[c] - xi[c] for v in xj) for c in range(3)]
            return (xi[0] + gain * u[0], xi[1] + gain * u[1], xi[2] + gain * u[2])

        ref = [list(x0)]
        for _ in range(ticks):
            cur = ref[-1]
            ref.append([step(cur[i], [rt(cur[j]) for j in graph[i]]) for i in range(n)])

        traj: dict[int, list[tuple[float, float, float]]] = {i: [x0[i]] for i in range(n)}
        errors: list[BaseException] = []

        def run(bus: NeighbourBus, agents: list[int]) -> None:
            try:
                for k in range(ticks):
                    if batched:
                        bus.publish_many(k, [(i, traj[i][k]) for i in agents])
                        many = bus.wait_many(k, agents, 10.0)
                        assert sorted(many) == sorted(agents)
                    else:
                        for i in agents:
                            bus.publish(i, k, traj[i][k])
                    for i in agents:
                        got = many[i] if batched else bus.wait(i, k, 10.0)
                        assert sorted(got) == sorted(graph[i]), (i, k, got)
                        assert all(m.tick == k for m in got.values()), (i, k, got)
                        traj[i].append(step(traj[i][k], [got[j].x for j in graph[i]]))
            except BaseException as exc:  # reported by the main thread
                errors.append(exc)

        threads = [threading.Thread(target=run, args=(bus, agents))
                   for bus, agents in zip(buses, placement, strict=True)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30.0)
        assert not errors, errors
        for i in range(n):
            assert traj[i] == [ref[k][i] for k in range(ticks + 1)], f"agent {i}"
        spread = max(abs(ref[-1][i][c] - ref[-1][0][c]) for i in range(n) for c in range(3))
        assert spread < 0.2 * max(abs(x0[i][c] - x0[0][c]) for i in range(n) for c in range(3))

    def test_publish_many_checks_every_state_before_sending_any(self, backend: Backend) -> None:
        a, b = backend.make(ring(3), [[0, 1], [2]])
        with pytest.raises(ValueError, match=r"x of agent 1 .*\|x\| < pi"):
            a.publish_many(0, [(0, (0.1, 0.0, 0.0)), (1, (3.2, 0.0, 0.0))])
        with pytest.raises(ValueError, match=r"x of agent 0 .*finite"):
            a.publish_many(0, [(0, (math.nan, 0.0, 0.0)), (1, (0.1, 0.0, 0.0))])
        with pytest.raises(ConfigError, match="agent = 2 is not attached"):
            a.publish_many(0, [(0, (0.1, 0.0, 0.0)), (2, (0.1, 0.0, 0.0))])
        a.publish_many(1, [(0, (0.1, 0.0, 0.0)), (1, (0.0, 0.2, 0.0))])
        got = b.wait(2, 1, 5.0)
        # nothing of the refused batches went out: each sender's first message is seq 0
        assert {j: (m.tick, m.seq, m.x) for j, m in got.items()} == {
            0: (1, 0, backend.codec.roundtrip((0.1, 0.0, 0.0))),
            1: (1, 0, backend.codec.roundtrip((0.0, 0.2, 0.0)))}

    def test_wait_returns_the_tick_asked_for_when_a_neighbour_runs_ahead(self, backend: Backend
                                                                        ) -> None:
        a, b = backend.make(line(2), [[0], [1]])
        a.publish(0, 0, (0.1, 0.0, 0.0))
        a.publish(0, 1, (0.2, 0.0, 0.0))

        def tick1_in() -> bool:  # wait() returns the newest (tick 0) until tick 1 is in
            m = b.wait(1, 1, 0.0).get(0)
            return m is not None and m.tick == 1

        until(tick1_in, 5.0, "tick 1")
        # both in: wait(0) gives tick 0 although tick 1 is newer, wait(1) gives tick 1
        assert b.wait(1, 0, 1.0)[0].tick == 0
        assert b.wait(1, 1, 1.0)[0] == StateMsg(0, 1, 1, backend.codec.roundtrip((0.2, 0.0, 0.0)))
        assert b.poll(1) == []  # read by wait()

    def test_wait_times_out_without_the_tick(self, backend: Backend) -> None:
        a, b = backend.make(line(2), [[0], [1]])
        a.publish(0, 3, (0.0, 0.0, 0.0))
        until(lambda: b.wait(1, 3, 0.01), 5.0, "tick 3")
        t0 = time.monotonic()
        got = b.wait(1, 4, 0.2)
        dt = time.monotonic() - t0
        assert got[0].tick == 3 and 0.19 <= dt < 2.0  # newest returned, tick 4 missing

    def test_wait_lockstep_many_ticks_single_thread(self, backend: Backend) -> None:
        """300 ticks: past CAN's 8-bit tick and 5-bit sequence wraparounds."""
        a, b = backend.make(line(3), [[0, 2], [1]])
        for k in range(300):
            for bus, agent in ((a, 0), (a, 2), (b, 1)):
                bus.publish(agent, k, (0.001 * (k % 100), agent * 0.1, 0.0))
            got = b.wait(1, k, 5.0)
            assert {j: m.tick for j, m in got.items()} == {0: k, 2: k}
            assert a.wait(0, k, 5.0)[1].tick == k
            assert a.wait(2, k, 5.0)[1].tick == k
        assert got[0].seq == 299 and got[2].seq == 299

    def test_sequence_order_with_wraparound(self, backend: Backend) -> None:
        """A sender (7, injected raw) crosses the sequence wraparound; old and repeated
        sequence numbers are dropped and counted, newer ones accepted."""
        (b,) = backend.make({1: (7,)}, [[1]], wait=False)
        m = backend.seq_modulus
        seen: list[StateMsg] = []
        for k, seq in enumerate([m - 2, m - 1, 0, 1]):
            backend.inject(7, seq, 10 + k, (0.1 * k, 0.0, 0.0))
            seen.append(until(lambda: b.poll(1), 5.0, f"seq {seq}")[0])
        assert [s.tick for s in seen] == [10, 11, 12, 13]
        assert [s.seq - seen[0].seq for s in seen] == [0, 1, 2, 3]  # unwrapped across the wrap
        before = b.counters
        backend.inject(7, 0, 14, (0.0, 0.0, 0.0))  # older than 1
        backend.inject(7, 1, 14, (0.0, 0.0, 0.0))  # repeat of 1
        until(lambda: n_counted(b, 1, before) >= 2, 5.0, "two rejections")
        assert delta(b.counters, before) == {"out_of_order": 1, "duplicate": 1}
        backend.inject(7, 2, 15, (0.3, 0.0, 0.0))
        last = until(lambda: b.poll(1), 5.0, "seq 2")[0]
        assert (last.tick, last.seq - seen[0].seq) == (15, 4)
        assert last.x == backend.codec.roundtrip((0.3, 0.0, 0.0))

    def test_malformed_input_is_counted_not_raised(self, backend: Backend) -> None:
        a, b = backend.make(line(2), [[0], [1]])
        a.publish(0, 0, (0.1, 0.1, 0.1))
        until(lambda: b.poll(1), 5.0, "first state")
        before = b.counters
        expected = backend.inject_malformed(0)
        until(lambda: n_counted(b, 1, before) >= sum(expected.values()), 5.0,
              "every malformed message counted")
        # a sentinel behind them on the same wire (a repeat of the accepted state: counted as a
        # duplicate, no change to the sender's sequence): once it is counted, anything
        # unexpected the malformed traffic caused has arrived too, and the count is exact
        backend.inject(0, 0, 0, (0.1, 0.1, 0.1))

        def sentinel_counted() -> bool:
            b.poll(1)
            return delta(b.counters, before).get("duplicate", 0) >= 1

        until(sentinel_counted, 5.0, "the sentinel counted")
        assert delta(b.counters, before) == {**expected, "duplicate": 1}
        assert b.poll(1) == []  # nothing malformed got through
        a.publish(0, 1, (0.2, 0.2, 0.2))  # and the bus still works
        got = until(lambda: b.poll(1), 5.0, "state after the bad input")
        assert got == [StateMsg(0, 1, 1, backend.codec.roundtrip((0.2, 0.2, 0.2)))]

    def test_closed_bus_leaves_alive_set(self, backend: Backend) -> None:
        a, b, c = backend.make(line(3), [[0], [1], [2]])
        assert b.alive(1) == {0, 2} and a.alive(0) == {1} and c.alive(2) == {1}
        c.publish(2, 0, (0.0, 0.0, 0.1))
        until(lambda: b.wait(1, 0, 0.0).get(2), 5.0, "agent 2's state")
        t0 = time.monotonic()
        c.close()
        until(lambda: 2 not in b.alive(1), 5.0, "agent 2 gone")
        dt = time.monotonic() - t0
        print(f"\n{backend.name}: closed bus gone from alive() after {dt * 1e3:.2f} ms")
        assert dt < backend.gone_bound
        assert b.alive(1) == {0}
        # what it sent before leaving stays readable by wait() (a lockstep peer that sent its
        # last state and left at once is not lost), and poll() does not return it again
        assert b.wait(1, 0, 0.0)[2].x == backend.codec.roundtrip((0.0, 0.0, 0.1))
        assert [m for m in b.poll(1) if m.sender == 2] == []
        with pytest.raises(MeshError):
            c.publish(2, 1, (0.0, 0.0, 0.0))
        c.close()  # idempotent

    def test_agents_on_one_bus_hear_each_other_through_the_codec(self, backend: Backend) -> None:
        (bus,) = backend.make({1: (2,), 2: (1,)}, [[1, 2]])
        assert bus.alive(1) == {2} and bus.alive(2) == {1} and bus.agents == (1, 2)
        x = (0.123456789, -1.0, 2.0)
        bus.publish(2, 5, x)
        assert bus.poll(1) == [StateMsg(2, 5, 0, backend.codec.roundtrip(x))]
        assert bus.poll(2) == []

    def test_codec_roundtrip_is_what_arrives(self, backend: Backend) -> None:
        a, b = backend.make(line(2), [[0], [1]])
        rng = random.Random(3)
        edge = [(PI * (1 - 1e-15), 0.0, 0.0), (0.0, -PI + 1e-9, 0.0), (-0.0, 0.0, 5e-324),
                (1.8, 1.8, 1.8 - 1e-9)]
        edge = [x for x in edge if math.sqrt(sum(v * v for v in x)) < PI]
        xs = edge + [rand_x(rng, PI) for _ in range(40)]
        for k, x in enumerate(xs):
            a.publish(0, k, x)
            got = b.wait(1, k, 5.0)[0]
            assert got.tick == k
            want = backend.codec.roundtrip(x)
            assert got.x == want and all(math.copysign(1, g) == math.copysign(1, w)
                                         for g, w in zip(got.x, want, strict=True))
            if backend.codec is EXACT:
                assert want == x
        assert "range" not in b.counters  # quantisation never pushes a state to pi

    def test_bad_arguments(self, backend: Backend) -> None:
        (bus,) = backend.make({1: (2,)}, [[1]], wait=False)
        cases: list[tuple[Callable[[], object], str]] = [
            (lambda: bus.attach(1, [3]), "already attached"),
            (lambda: bus.attach(3, [3]), "itself"),
            (lambda: bus.attach(3, [4, 4]), "repeated"),
            (lambda: bus.attach(bus.max_agent_id + 1, []), "agent"),
            (lambda: bus.attach(-1, []), "agent"),
            (lambda: bus.attach(True, []), "agent"),
            (lambda: bus.publish(9, 0, (0, 0, 0)), "not attached"),
            (lambda: bus.publish(1, 1.5, (0, 0, 0)), "tick"),  # type: ignore[arg-type]
            (lambda: bus.publish(1, 0, (math.nan, 0, 0)), "finite"),
            (lambda: bus.publish(1, 0, (PI, 0, 0)), "pi"),
            (lambda: bus.publish(1, 0, (0, 0)), "3"),
            (lambda: bus.wait(1, 0, -1.0), "timeout"),
            (lambda: bus.poll(5), "not attached")]
        for bad, field in cases:
            with pytest.raises(ValueError, match=field):
                bad()
        assert bus.poll(1) == []
        assert bus.publish(1, 0, (0.0, 0.0, 0.0)) == 0  # nothing was consumed by the failures


# ---------------------------------------------------------------------------------------------
# The registry


def test_every_registry_entry_has_a_contract_harness() -> None:
    assert set(HARNESSES) == set(MESH_BACKENDS)
    assert all(b.name == n for n, b in MESH_BACKENDS.items())
    with pytest.raises(ConfigError, match=r"^transport = 'udp' is not allowed; allowed: "
                       r"loopback \| zenoh \| can$"):
        mesh_backend("udp")


@pytest.mark.parametrize("name", list(MESH_BACKENDS))
def test_registry_factory_opens_a_bus_on_the_stated_wire(name: str) -> None:
    """Each entry's factory opens, for a lockstep and a real-time worker, a bus whose codec is
    the entry's (what the reference's wire model applies); two agents on it hear each other
    through that codec."""
    entry = MESH_BACKENDS[name]
    fleet = "r" + uuid.uuid4().hex[:8]
    x = (0.123456789012345, -1.0, 2.0)
    for realtime in (False, True):
        listen = f"127.0.0.1:{free_port()}" if entry.endpoints else None
        with entry.open(MeshSite(fleet, (0, 1), 0.02, realtime, listen=listen)) as bus:
            assert isinstance(bus, NeighbourBus) and bus.codec is entry.codec
            bus.attach(0, [1])
            bus.attach(1, [0])
            bus.publish(1, 0, x)
            assert bus.poll(0) == [StateMsg(1, 0, 0, entry.codec.roundtrip(x))]


def test_worker_buses_follow_the_time_mode() -> None:
    """Zenoh: lockstep blocks on congestion and sends at once, real time drops and batches; a
    session needs an endpoint. CAN: real time heartbeats every period and gives a neighbour 2.5
    periods, lockstep keeps the defaults."""
    zen, cn = mesh_backend("zenoh"), mesh_backend("can")
    p1, pr = free_port(), free_port()
    with run_router(endpoint(pr)), \
            zen.open(MeshSite("tm", listen=f"127.0.0.1:{p1}")) as lock, \
            zen.open(MeshSite("tm", realtime=True, router=endpoint(pr))) as rt:
        assert isinstance(lock, ZenohBus) and isinstance(rt, ZenohBus)
        assert (lock.config.mode, lock.config.congestion, lock.config.express) == (
            "peer", "block", True)
        assert lock.config.listen == (endpoint(p1),)
        assert (rt.config.mode, rt.config.congestion, rt.config.express) == ("client", "drop", False)
    with pytest.raises(ConfigError, match="needs a router's endpoint"):
        zen.open(MeshSite("tm"))
    with cn.open(MeshSite("tm", dt=0.02, realtime=True)) as a, cn.open(MeshSite("tm")) as b:
        assert isinstance(a, CanBus) and isinstance(b, CanBus)
        assert (a.config.channel, a.config.heartbeat_s, a.config.timeout_s) == ("fta-tm", 0.02, 0.05)
        assert (b.config.heartbeat_s, b.config.timeout_s) == (CanConfig().heartbeat_s,
                                                            CanConfig().timeout_s)


_LAZY = """
import sys
import bridge.mesh, fta_hil.cli, fta_hil.fleet.launch, fta_hil.fleet.process
from bridge.mesh.registry import MESH_BACKENDS
facts = [(b.codec, b.kills, b.endpoints) for b in MESH_BACKENDS.values()]
print(sorted(m for m in ("zenoh", "can", "bridge.mesh.zenoh_bus", "bridge.mesh.can_bus")
             if m in sys.modules))
MESH_BACKENDS["can"].load()
print("can" in sys.modules, "zenoh" in sys.modules)
"""


def test_the_registry_loads_no_transport_before_it_is_used() -> None:
    """The CLI, the launcher and the worker read the registry without importing Zenoh or
    python-can; a backend's module is loaded when one of its buses is opened (or loaded)."""
    r = subprocess.run([sys.executable, "-c", _LAZY], capture_output=True, text=True, cwd=REPO,
                       timeout=120, check=False)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split("\n")[:2] == ["[]", "True False"], r.stdout


# ---------------------------------------------------------------------------------------------
# Codecs and base helpers


def test_int16_codec_step_and_quantisation() -> None:
    assert INT16.step == math.pi / 32767
    rng = random.Random(11)
    for _ in range(2000):
        x = rand_x(rng, PI * 0.999)
        c = INT16.encode(x)
        y = INT16.roundtrip(x)
        assert all(isinstance(v, int) and -32767 <= v <= 32767 for v in c)
        assert y == (c[0] * INT16.step, c[1] * INT16.step, c[2] * INT16.step)
        assert all(abs(a - b) <= INT16.step / 2 * (1 + 1e-12) for a, b in zip(x, y, strict=True))
        assert INT16.roundtrip(y) == y  # idempotent
    # neighbouring counts are one step apart
    assert INT16.roundtrip((INT16.step * 101, 0, 0))[0] - INT16.roundtrip((INT16.step * 100, 0, 0))[0] \
        == pytest.approx(INT16.step, rel=1e-12)
    # within half a step of pi the largest count moves inward so |x| < pi survives the wire
    for x in [(PI - 1e-12, 0.0, 0.0), (0.0, 0.0, -(PI - 1e-9)),
              (PI / math.sqrt(3) - 1e-13,) * 3]:
        y = INT16.roundtrip(x)
        assert y[0] ** 2 + y[1] ** 2 + y[2] ** 2 < PI * PI
        assert max(abs(a - b) for a, b in zip(x, y, strict=True)) < 2 * INT16.step
    assert INT16.encode((PI - 1e-12, 0.0, 0.0)) == (32766, 0, 0)
    assert EXACT.roundtrip((-0.0, 1e-300, 3.0)) == (-0.0, 1e-300, 3.0)
    with pytest.raises(ValueError, match="pi"):
        INT16.roundtrip((PI, 0.0, 0.0))


def test_unwrap_and_check_x() -> None:
    assert unwrap(3, 254, 8) == 259
    assert unwrap(250, 260, 8) == 250
    assert unwrap(0, 0, 5) == 0 and unwrap(31, 0, 5) == -1 and unwrap(16, 0, 5) == -16
    assert check_x([0, 1, 2]) == (0.0, 1.0, 2.0)
    with pytest.raises(ValueError, match="x has 2 components"):
        check_x([0.0, 1.0])
    with pytest.raises(ValueError, match="expected three numbers"):
        check_x(["a", 0, 0])  # type: ignore[list-item]


# ---------------------------------------------------------------------------------------------
# Zenoh specifics


def test_zenoh_payload_layout() -> None:
    data = encode_state(513, (1 << 32) + 5, -7, (0.5, -0.25, 1.0))
    assert len(data) == PAYLOAD_SIZE == 40
    assert data[:8] == bytes([1, 0, 1, 2, 5, 0, 0, 0])
    assert data[8:16] == (-7).to_bytes(8, "little", signed=True)
    assert decode_state(data) == (513, 5, -7, (0.5, -0.25, 1.0))


@pytest.mark.parametrize("field,value,match", [
    ("listen", ("tcp/0.0.0.0:7447",), r"listen\[0\].*0\.0\.0\.0 is the unspecified address"),
    ("listen", ("tcp/[::]:7447",), r"listen\[0\].*unspecified"),
    ("listen", ("tcp/224.0.0.224:7447",), r"listen\[0\].*multicast"),
    ("connect", ("tcp/127.0.0.1:7447", "tcp/239.255.0.1:7447"),
     r"connect\[1\].*239\.255\.0\.1 is a multicast"),
    ("connect", ("tcp/255.255.255.255:7447",), r"connect\[0\].*broadcast"),
    ("connect", ("tcp/[ff02::1]:7446",), r"ff02::1 is a multicast"),
    ("connect", ("udp/127.0.0.1:7447",), r"connect\[0\].*expected 'tcp/HOST:PORT'"),
    ("connect", ("tcp/localhost:7447",), r"IPv4 literal"),  # no name is looked up
    ("connect", ("tcp/127.0.0.1:7447#iface=eth0",), r"no options"),
    ("connect", ("tcp/[192.0.2.1]:7447",), r"IPv6 address goes in brackets"),
    ("connect", ("tcp/2001:db8::1:7447",), r"expected 'tcp/HOST:PORT'"),  # v6 without brackets
    ("connect", ("tcp/127.0.0.1:0",), r"port 0"),
    ("connect", ("tcp/127.0.0.1:70000",), r"port 70000"),
    ("connect", "tcp/127.0.0.1:7447", r"expected a list"),
    ("lease_ms", 10, r"lease_ms = 10"),
    ("mode", "router", r"mode = 'router'"),
    ("congestion", "maybe", r"congestion"),
])
def test_zenoh_config_refuses_multicast_broadcast_and_bad_values(field: str, value: Any,
                                                                 match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        ZenohConfig(**{field: value})


def test_zenoh_config_writes_every_loopback_rule() -> None:
    with pytest.raises(ConfigError, match="a client listens on nothing"):
        ZenohConfig(mode="client", listen=("tcp/127.0.0.1:7447",), connect=("tcp/127.0.0.1:7448",))
    with pytest.raises(ConfigError, match="router's endpoint"):
        ZenohConfig(mode="client")
    with pytest.raises(ConfigError, match=r"listen.*unspecified"), run_router("tcp/0.0.0.0:7447"):
        pass
    with pytest.raises(ConfigError, match="fleet"):
        ZenohBus("a/b", ZenohConfig())
    assert check_endpoint("tcp/[::1]:7447", "e") == "tcp/[::1]:7447"
    cfg = ZenohConfig.peer(7000, [7001, 7002]).to_zenoh()
    assert zget(cfg, "scouting/multicast/enabled") is False
    assert zget(cfg, "scouting/gossip/enabled") is False
    assert zget(cfg, "listen/endpoints") == ["tcp/127.0.0.1:7000"]
    assert zget(cfg, "connect/endpoints") == ["tcp/127.0.0.1:7001", "tcp/127.0.0.1:7002"]
    assert zget(cfg, "transport/link/tx/lease") == 500
    assert zget(cfg, "transport/link/tx/queue/batching/enabled") is True
    bare = ZenohConfig().to_zenoh()  # no listen given: listen on nothing, not Zenoh's default
    assert zget(bare, "listen/endpoints") == []
    assert zget(ZenohConfig.client(7447).to_zenoh(), "mode") == "client"


def zget(cfg: zenoh.Config, key: str) -> Any:
    return json.loads(cfg.get_json(key))


def _our_listening_sockets() -> list[str]:
    """Local addresses of TCP/UDP sockets of this process that listen (or are bound for UDP)."""
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        try:
            lines = Path(f"/proc/net/{proto}").read_text().splitlines()[1:]
        except OSError:
            continue
        for ln in lines:
            f = ln.split()
            if f[9] in inodes and (proto.startswith("udp") or f[3] == "0A"):  # 0A: LISTEN
                found.append(f"{proto} {f[1]}")
    return found


def test_zenoh_binds_only_loopback() -> None:
    """With sessions open in peer, client and router mode, every socket this process listens on
    (or has bound for UDP) is on 127.0.0.1: no default listener, no multicast scouting."""
    p1, p2, pr = free_port(), free_port(), free_port()
    with run_router(endpoint(pr)), \
            ZenohBus("b", ZenohConfig.peer(p1)) as a, \
            ZenohBus("b", ZenohConfig.peer(p2, [p1])) as b, \
            ZenohBus("b", ZenohConfig(mode="peer")) as c, \
            ZenohBus("b", ZenohConfig.client(pr)) as d:
        for k, bus in enumerate((a, b, c, d)):
            bus.attach(k, [])
        socks = _our_listening_sockets()
        assert socks, "expected the listeners of the sessions"
        loop4, loop6 = "0100007F:", "00000000000000000000000001000000:"
        assert all(s.split()[1].startswith((loop4, loop6)) for s in socks), socks
        assert not any(s.startswith("udp") for s in socks), socks


def test_zenoh_does_not_subscribe_to_its_own_agents() -> None:
    """A bus serving agents 0 and 1 (neighbours of each other) and 2 (neighbour of remote 5)
    subscribes over Zenoh to 5 only, whichever order the agents attach in: a subscription to
    a local agent would make its publisher matched, and every one of its puts routed, for
    nothing (the base class delivers it). The remote state still arrives, and 0 hears 1."""
    p1, p2 = free_port(), free_port()
    with ZenohBus("own", ZenohConfig.peer(p1)) as a, ZenohBus("own", ZenohConfig.peer(p2, [p1])) as b:
        a.attach(0, [1])  # 1 is not attached yet: subscribed to, then dropped when it attaches
        a.attach(1, [0, 2])
        a.attach(2, [1, 5])
        b.attach(5, [2])
        pubs = a._pubs
        deadline = time.monotonic() + 10.0
        while not pubs[2].matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.005)
        assert pubs[2].matching_status.matching  # b's agent 5 listens to 2
        assert not pubs[0].matching_status.matching and not pubs[1].matching_status.matching
        assert [n for n, _ in a._remote_subs] == [5] and [n for n, _ in a._remote_lsubs] == [5]
        a.publish(1, 1, (0.1, 0.0, 0.0))
        assert [m.sender for m in a.poll(0)] == [1]
        got: dict[int, Any] = {}
        for k in range(200):  # until 5's state crosses the session link (bounded waits)
            b.publish(5, k, (0.0, 0.2, 0.0))
            got = a.wait(2, k, 0.02)
            if 5 in got:
                break
        assert got[5].x == (0.0, 0.2, 0.0)


_CHILD = r"""
import sys, time
from bridge.mesh.zenoh_bus import ZenohBus, ZenohConfig
port, lease = int(sys.argv[1]), int(sys.argv[2])
with ZenohBus("kill", ZenohConfig(mode="peer", connect=(f"tcp/127.0.0.1:{port}",),
                                  lease_ms=lease)) as bus:
    bus.attach(9, [1])
    bus.publish(9, 0, (0.1, 0.0, 0.0))
    print("ready", flush=True)
    while True:
        bus.poll(9)
        time.sleep(0.01)
"""


@pytest.mark.parametrize("how", ["SIGKILL", "SIGSTOP"])
def test_zenoh_liveliness_of_killed_and_frozen_process(how: str) -> None:
    """A killed peer is seen gone in milliseconds (its TCP link closes); a frozen one only when
    its 500 ms lease expires (between lease - keep-alive period and lease + margin)."""
    port, lease = free_port(), 500
    with ZenohBus("kill", ZenohConfig.peer(port, lease_ms=lease)) as bus:
        bus.attach(1, [9])
        child = subprocess.Popen([sys.executable, "-c", _CHILD, str(port), str(lease)],
                                 stdout=subprocess.PIPE, text=True, cwd=REPO)
        try:
            assert child.stdout is not None and child.stdout.readline().strip() == "ready"
            until(lambda: 9 in bus.alive(1), 10.0, "child alive")
            t0 = time.monotonic()
            child.send_signal(getattr(signal, how))
            until(lambda: 9 not in bus.alive(1), 5.0, "child gone")
            dt = time.monotonic() - t0
            print(f"\nzenoh {how}: liveliness lost after {dt * 1e3:.1f} ms (lease {lease} ms)")
            if how == "SIGKILL":
                assert dt < 0.25
            else:
                assert 0.5 * lease / 1e3 < dt < lease / 1e3 + 0.4
        finally:
            child.send_signal(signal.SIGCONT)
            child.kill()
            child.wait(10)
            if child.stdout is not None:
                child.stdout.close()


def test_zenoh_router_process() -> None:
    """One router process (``python -m bridge.mesh.zenoh_bus router``), two clients here; when
    the router dies, each client sees the other gone."""
    port = free_port()
    router = subprocess.Popen([sys.executable, "-m", "bridge.mesh.zenoh_bus", "router",
                               "--listen", endpoint(port)], stdout=subprocess.PIPE, text=True,
                              cwd=REPO)
    try:
        assert router.stdout is not None
        assert router.stdout.readline().startswith("ready: router listening on tcp/127.0.0.1:")
        with ZenohBus("rp", ZenohConfig.client(port)) as a, \
                ZenohBus("rp", ZenohConfig.client(port)) as b:
            a.attach(0, [1])
            b.attach(1, [0])
            assert b.wait_alive(1, 5.0) == {0} and a.wait_alive(0, 5.0) == {1}
            a.publish(0, 0, (0.0, 0.5, 0.0))
            assert b.wait(1, 0, 5.0)[0] == StateMsg(0, 0, 0, (0.0, 0.5, 0.0))
            t0 = time.monotonic()
            router.send_signal(signal.SIGTERM)
            assert router.wait(10) == 0
            until(lambda: not b.alive(1) and not a.alive(0), 5.0, "peers gone with the router")
            print(f"\nzenoh router stopped: clients lost each other after "
                  f"{(time.monotonic() - t0) * 1e3:.1f} ms")
    finally:
        router.kill()
        router.wait(10)
        if router.stdout is not None:
            router.stdout.close()
    bad = subprocess.run([sys.executable, "-m", "bridge.mesh.zenoh_bus", "router", "--listen",
                          "tcp/0.0.0.0:7447"], capture_output=True, text=True, cwd=REPO, timeout=30)
    assert bad.returncode == 2 and "unspecified address" in bad.stderr


# ---------------------------------------------------------------------------------------------
# CAN specifics


def test_can_frame_layout() -> None:
    f = state_frame(7, 3, 37, 258, (INT16.step * 100, -INT16.step * 2, 0.0))
    assert f.is_extended_id and f.arbitration_id == (0x1FA << 20) | (0 << 16) | (3 << 8) | 7
    assert f.arbitration_id < (1 << 29)
    assert bytes(f.data) == bytes([100, 0, 0xFE, 0xFF, 0, 0, 2, 0xC0 | (37 & 31)])
    h = heartbeat_frame(7, 3, 1, 33)
    assert h.arbitration_id == can_id(KIND_HEARTBEAT, 3, 7) and bytes(h.data) == bytes([1, 0xC1])
    assert can_id(KIND_STATE, 0, 255) < can_id(KIND_HEARTBEAT, 0, 0)  # state wins arbitration


def test_can_config_refusals() -> None:
    with pytest.raises(ConfigError, match="interface = 'udp_multicast'"):
        CanConfig(interface="udp_multicast")
    with pytest.raises(ConfigError, match="fleet_id = 256"):
        CanConfig(fleet_id=256)
    with pytest.raises(ConfigError, match="must exceed heartbeat_s"):
        CanConfig(heartbeat_s=0.2, timeout_s=0.2)
    assert CanConfig(interface="socketcan", channel="can0").interface == "socketcan"


def test_can_fleets_share_a_bus() -> None:
    ch = "t" + uuid.uuid4().hex
    with CanBus(CanConfig(channel=ch, fleet_id=1)) as a, CanBus(CanConfig(channel=ch, fleet_id=2)) as b, \
            CanBus(CanConfig(channel=ch, fleet_id=1)) as c:
        a.attach(0, [1])
        b.attach(1, [0])  # other fleet: never hears fleet 1's agent 0
        c.attach(1, [0])
        assert c.wait_alive(1, 5.0) == {0}
        a.publish(0, 0, (0.1, 0.0, 0.0))
        until(lambda: c.poll(1), 5.0, "same fleet")
        b.wait(1, 0, 0.2)
        assert b.poll(1) == [] and b.alive(1) == set() and b.counters == {}


def test_can_frozen_agent_times_out() -> None:
    """Without the heartbeat thread, an agent whose loop stops calling its bus sends no
    heartbeat: it is dead after timeout_s (never before timeout_s - heartbeat_s). With the
    thread (default), an unserviced bus stays alive."""
    ch = "t" + uuid.uuid4().hex
    hb, to = 0.05, 0.3
    cfg = CanConfig(channel=ch, heartbeat_s=hb, timeout_s=to, heartbeat_thread=False)
    with CanBus(cfg) as a, CanBus(cfg) as b:
        a.attach(0, [1])
        b.attach(1, [0])
        assert b.wait_alive(1, 5.0) == {0}
        deadline = time.monotonic() + 0.3
        while time.monotonic() < deadline:  # both serviced: stays alive past the timeout
            a.poll(0)
            assert b.alive(1) == {0}
            time.sleep(0.005)
        t0 = time.monotonic()  # from now on nobody calls a: frozen
        until(lambda: not b.alive(1), 5.0, "frozen agent timed out")
        dt = time.monotonic() - t0
        print(f"\ncan: frozen agent seen dead after {dt * 1e3:.0f} ms (timeout {to * 1e3:.0f} ms)")
        assert to - hb - 0.01 <= dt < to + 0.2
        a.poll(0)  # thawed: heartbeats again
        until(lambda: b.alive(1) == {0}, 5.0, "back")
    with CanBus(CanConfig(channel=ch, heartbeat_s=hb, timeout_s=to)) as c, \
            CanBus(CanConfig(channel=ch, heartbeat_s=hb, timeout_s=to)) as d:
        c.attach(5, [6])
        d.attach(6, [5])
        assert d.wait_alive(6, 5.0) == {5}
        deadline = time.monotonic() + 2 * to
        while time.monotonic() < deadline:  # c never called: its thread keeps it alive
            assert d.alive(6) == {5}
            time.sleep(0.01)


# ---------------------------------------------------------------------------------------------
# Benchmark (figures printed; the numbers in the docs come from bench_mesh())


def test_bench_mesh_runs() -> None:
    res = bench_mesh(n_rtt=200, n_rate=2000)
    for key in ("loopback_rtt_us_median", "zenoh_peer_rtt_us_median", "zenoh_peer_rtt_us_p99",
                "zenoh_peer_wait_rtt_us_median", "zenoh_peer_rate_publish_msgs_s",
                "zenoh_router_rtt_us_median", "can_virtual_rtt_us_median"):
        assert res[key] > 0, key
    print("\n" + "\n".join(f"{k}: {v}" for k, v in res.items()))

"""In-process loopback mesh: the reference backend.

A :class:`LoopbackHub` is the medium; every :class:`LoopbackBus` created on one hub hears the
others (and the agents served by one bus hear each other through the base class). The wire is a
per-bus inbox of Python tuples: states travel exactly (or through a chosen codec, so a loopback
can stand in for CAN's quantisation), liveliness is immediate: an agent is alive from
:meth:`~bridge.mesh.base.NeighbourBus.attach` until its bus is closed. Thread-safe; waiting
blocks on a condition variable, so a message wakes a waiter at once.

:meth:`LoopbackHub.inject` puts an arbitrary (possibly bad) message on the medium, as a raw
transport write would: tests use it for malformed and out-of-order input.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Sequence

from bridge.mesh.base import EXACT, IGNORED, Codec, ConfigError, NeighbourBus, Vec3
from bridge.mesh.registry import MeshSite

_STATE = 0
_ALIVE = 1

_Event = tuple[int, int, int, int, Vec3]  # (kind, sender, seq or alive flag, tick, x)


class LoopbackHub:
    """The shared medium of a set of :class:`LoopbackBus` objects (thread-safe)."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._buses: list[LoopbackBus] = []
        self._owner: dict[int, LoopbackBus] = {}

    def inject(self, sender: int, seq: int, tick: int, x: tuple[float, float, float]) -> None:
        """Deliver a raw state message to every bus, as if ``sender`` had sent it (no checks)."""
        self._broadcast(None, (_STATE, sender, seq, tick, x))

    def _broadcast(self, src: LoopbackBus | None, ev: _Event) -> None:
        with self._cv:
            for b in self._buses:
                if b is not src:
                    b._inbox.append(ev)
            self._cv.notify_all()

    def _broadcast_many(self, src: LoopbackBus, evs: list[_Event]) -> None:
        with self._cv:
            for b in self._buses:
                if b is not src:
                    b._inbox.extend(evs)
            self._cv.notify_all()

    def _join(self, bus: LoopbackBus) -> None:
        with self._cv:
            self._buses.append(bus)

    def _claim(self, bus: LoopbackBus, agent: int) -> None:
        with self._cv:
            owner = self._owner.get(agent)
            if owner is not None and owner is not bus:
                raise ConfigError(f"agent {agent} is already served by another bus on this hub")
            self._owner[agent] = bus
            # the newcomer learns who is there, everyone else learns of the newcomer
            for a, b in self._owner.items():
                if b is not bus:
                    bus._inbox.append((_ALIVE, a, 1, 0, (0.0, 0.0, 0.0)))
            for b in self._buses:
                if b is not bus:
                    b._inbox.append((_ALIVE, agent, 1, 0, (0.0, 0.0, 0.0)))
            self._cv.notify_all()

    def _leave(self, bus: LoopbackBus) -> None:
        with self._cv:
            if bus in self._buses:
                self._buses.remove(bus)
            gone = [a for a, b in self._owner.items() if b is bus]
            for a in gone:
                del self._owner[a]
                for b in self._buses:
                    b._inbox.append((_ALIVE, a, 0, 0, (0.0, 0.0, 0.0)))
            self._cv.notify_all()


class LoopbackBus(NeighbourBus):
    """A bus on a :class:`LoopbackHub`.

    Parameters
    ----------
    hub
        The medium shared with the other buses.
    codec
        What the medium does to ``x``: :data:`~bridge.mesh.base.EXACT` (default) or e.g.
        :data:`~bridge.mesh.base.INT16` to reproduce CAN's quantisation in process.
    """

    seq_bits = 64
    tick_bits = None

    def __init__(self, hub: LoopbackHub, *, codec: Codec = EXACT) -> None:
        super().__init__()
        self.codec = codec
        self.hub = hub
        self._inbox: deque[_Event] = deque()
        hub._join(self)

    def _attach_hook(self, agent: int, neighbours: tuple[int, ...]) -> None:
        self.hub._claim(self, agent)

    def _transmit(self, agent: int, seq: int, tick: int, x: Vec3) -> None:
        self.hub._broadcast(self, (_STATE, agent, seq, tick, self.codec.roundtrip(x)))

    def _transmit_many(self, batch: Sequence[tuple[int, int, int, Vec3]]) -> None:
        rt = self.codec.roundtrip
        self.hub._broadcast_many(self, [(_STATE, a, seq, tick, rt(x)) for a, seq, tick, x in batch])

    def _pump(self) -> None:
        inbox = self._inbox
        while inbox:
            kind, sender, val, tick, x = inbox.popleft()
            if kind == _ALIVE:
                self._set_alive(sender, bool(val))
            elif sender in self._listeners or sender in self._locals:
                self._receive(sender, val % (1 << self.seq_bits), tick, x)
            else:
                self._reject(IGNORED)

    def _idle(self, pause: float, remaining: float) -> None:
        with self.hub._cv:
            if not self._inbox:
                self.hub._cv.wait(min(remaining, 0.05))

    def _close_hook(self) -> None:
        self.hub._leave(self)
        self._inbox.clear()


def open_bus(site: MeshSite) -> LoopbackBus:
    """The registry's factory: a worker's bus on a hub of its own (the loopback mesh lives in
    one process, so that worker serves every agent)."""
    return LoopbackBus(LoopbackHub())

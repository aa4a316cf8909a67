"""A lossy, slow mesh on top of any :class:`~bridge.mesh.base.NeighbourBus`: fault injection.

:class:`FaultyBus` wraps a bus and, on the receiving side, loses each state message on each
directed edge ``j -> i`` with probability ``drop`` (independently, from a seeded generator) and
hands the others out only ``delay`` seconds after the inner bus delivered them. Sending,
liveliness and the counters are the inner bus's. Loss is meant for real-time fleets, which take
the newest neighbour states each tick (:meth:`poll_many`); lockstep waits for every neighbour's
state of each tick and has no use for a lossy link.

The delay applies in lockstep too (:meth:`wait_many`, ``drop`` must be 0 there): each state
from another process (a neighbour that is not one of this bus's own agents) is handed out
``delay`` s after the inner bus first handed it to this wrapper, the wait for a tick's states
returning only once every one of them is due. The states are the same, only later: a lockstep
run with a delay stays deterministic and equal to the in-process reference, and its tick rate
shows what an added per-hop latency costs (``fta-hil bench hosts``). A Zenoh bus takes in what
arrived when its owner waits, so the delay counts from the start of the wait at the latest: an
upper bound of a link's added latency, which the worker's interior work would partly hide.

The clock and the sleep are injectable (``clock``, ``sleep``), so tests drive them without
sleeping.
"""

from __future__ import annotations

import math
import random
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from bridge.mesh.base import ConfigError, NeighbourBus, StateMsg

__all__ = ["FaultyBus"]


class FaultyBus:
    """``inner`` with message loss ``drop`` (probability in [0, 1)) and added ``delay`` (s)."""

    def __init__(self, inner: NeighbourBus, *, drop: float = 0.0, delay: float = 0.0,
                 seed: int = 0, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        if not (isinstance(drop, (int, float)) and 0.0 <= drop < 1.0):
            raise ConfigError(f"faults.drop = {drop!r}; allowed: probability in [0, 1)")
        if not (isinstance(delay, (int, float)) and math.isfinite(delay) and 0.0 <= delay <= 10.0):
            raise ConfigError(f"faults.delay = {delay!r}; allowed: seconds in [0, 10]")
        self.inner = inner
        self.drop = float(drop)
        self.delay = float(delay)
        self._rng = random.Random(seed)
        self._clock = clock
        self._sleep = sleep
        #: lockstep: (receiver, sender, seq) -> when the state is due (clock s)
        self._due: dict[tuple[int, int, int], float] = {}
        self._tick_of: dict[tuple[int, int, int], int] = {}  # ... and its tick
        self._pruned = 0
        self._held: deque[tuple[float, int, StateMsg]] = deque()  # (due, receiver, msg)
        self.seen = 0  # states the inner bus delivered (per receiving agent)
        self.dropped = 0
        self.delayed = 0

    # the sending side and everything else: the inner bus's
    def attach(self, agent: int, neighbours: Sequence[int]) -> None:
        self.inner.attach(agent, neighbours)

    def publish(self, agent: int, tick: int, x: Iterable[float]) -> int:
        return self.inner.publish(agent, tick, x)

    def publish_many(self, tick: int, states: Sequence[tuple[int, Iterable[float]]]) -> None:
        self.inner.publish_many(tick, states)

    def wait_alive(self, agent: int, timeout: float, neighbours: Iterable[int] | None = None
                   ) -> set[int]:
        return self.inner.wait_alive(agent, timeout, neighbours)

    def take_liveliness_events(self) -> list[tuple[float, int, bool]]:
        return self.inner.take_liveliness_events()

    @property
    def counters(self) -> dict[str, int]:
        c = self.inner.counters
        c["fault_seen"] = self.seen
        c["fault_dropped"] = self.dropped
        c["fault_delayed"] = self.delayed
        return c

    def close(self) -> None:
        self.inner.close()

    def __getattr__(self, name: str) -> Any:  # wait, wait_many, alive, ...: not faulted
        return getattr(self.inner, name)

    # the receiving side
    def poll_many(self, agents: Sequence[int]) -> dict[int, list[StateMsg]]:
        """Newest released message per neighbour for each agent (see the module docstring)."""
        fresh = self.inner.poll_many(agents)
        now = self._clock()
        drop = self.drop
        rnd = self._rng.random
        held = self._held
        due = now + self.delay
        for i in agents:
            self.seen += len(fresh[i])
            for m in fresh[i]:
                if drop > 0.0 and rnd() < drop:
                    self.dropped += 1
                    continue
                held.append((due, i, m))
        out: dict[int, list[StateMsg]] = {i: [] for i in agents}
        newest: dict[tuple[int, int], StateMsg] = {}
        later: list[tuple[float, int, StateMsg]] = []  # released, but for an agent not asked for
        while held and held[0][0] <= now:
            item = held.popleft()
            _, i, m = item
            if i not in out:
                later.append(item)
                continue
            if self.delay > 0.0:
                self.delayed += 1
            key = (i, m.sender)
            old = newest.get(key)
            if old is None or m.seq > old.seq:
                newest[key] = m
        held.extendleft(reversed(later))
        for (i, _), m in newest.items():
            out[i].append(m)
        return out

    def poll(self, agent: int) -> list[StateMsg]:
        return self.poll_many([agent])[agent]

    def wait(self, agent: int, tick: int, timeout: float) -> dict[int, StateMsg]:
        return self.wait_many(tick, [agent], timeout)[agent]

    def wait_many(self, tick: int, agents: Sequence[int], timeout: float
                  ) -> dict[int, dict[int, StateMsg]]:
        """The inner bus's :meth:`~bridge.mesh.base.NeighbourBus.wait_many`, each state from
        another process held ``delay`` s after this wrapper first got it (the module
        docstring): returns once every state it got is due, or at ``timeout`` without the
        states not due yet."""
        if self.delay <= 0.0:
            return self.inner.wait_many(tick, agents, timeout)
        if self.drop > 0.0:
            raise ConfigError(f"faults.drop = {self.drop!r} with a lockstep wait; allowed: 0 "
                              "(a lost state stalls lockstep)")
        clock = self._clock
        deadline = clock() + timeout
        local = set(self.inner.agents)
        due_of = self._due
        while True:
            got = self.inner.wait_many(tick, agents, max(0.0, deadline - clock()))
            now = clock()
            first = math.inf  # the earliest state not due yet
            for i in agents:
                states = got[i]
                for j in [j for j in states if j not in local]:
                    key = (i, j, states[j].seq)
                    due = due_of.get(key)
                    if due is None:
                        due = due_of[key] = now + self.delay
                        self._tick_of[key] = states[j].tick
                        self.seen += 1
                        self.delayed += 1
                    if due > now:
                        del states[j]
                        first = min(first, due)
            if first == math.inf or first > deadline:
                break
            self._sleep(first - now)
        if tick > self._pruned + 1:  # states of ticks before the last are read: forget them
            for key in [key for key, t in self._tick_of.items() if t < tick - 1]:
                del due_of[key], self._tick_of[key]
            self._pruned = tick
        return got

"""The neighbour mesh interface: :class:`NeighbourBus`, its message, its codecs.

One bus object per process serves one or several *local agents*. Each agent is declared with
:meth:`NeighbourBus.attach` together with the agents it listens to (its in-neighbours in the
communication graph), publishes its own state ``x_i`` (axis-angle, rad, ``|x_i| < pi``) once per
controller tick with :meth:`~NeighbourBus.publish`, and reads its neighbours' states either

* **latest value wins** -- :meth:`~NeighbourBus.poll` never blocks and returns, per neighbour,
  only the newest message received since the previous read (older ones are superseded, never
  queued behind it); this is what a real-time loop uses; or
* **lockstep** -- :meth:`~NeighbourBus.wait` blocks until every live neighbour has published
  tick ``k`` (or a timeout) and returns, per neighbour, the message *for* tick ``k`` even when that
  neighbour has already run ahead to ``k + 1`` (a short per-sender history is kept for this), so a
  fleet driven through the mesh alone is deterministic.

The shared logic lives here, in the manner of python-can's ``BusABC``: argument checks, sequence
numbers per local agent, the latest-per-sender store and its history, sequence-order checks with
wraparound (duplicates and out-of-order messages are dropped and counted), checks of received
states (non-finite components, ``|x| >= pi``), counters of everything rejected by kind, local
delivery between agents served by the same bus, neighbour liveliness bookkeeping and the
polled-then-sleeping wait loop. A backend fills a few private hooks: ``_attach_hook``,
``_transmit``, ``_pump`` (drain the transport without blocking; report with ``_receive``,
``_reject`` and ``_set_alive``), ``_idle`` and ``_close_hook``. No backend uses callbacks on a
transport thread: everything received is handled in the caller's thread, inside ``poll``,
``wait``, ``alive`` and ``publish``.

What the wire does to ``x`` is stated by the bus's :attr:`NeighbourBus.codec`: Zenoh and the
loopback carry float64 exactly (:data:`EXACT`); CAN carries int16 counts of ``pi/32767`` rad
(:data:`INT16`). ``codec.roundtrip(x)`` is exactly what a receiver gets, so a reference
simulation can apply the same quantisation and compare trajectories bit for bit.

Counter kinds (``bus.counters``): ``accepted``; ``duplicate`` and ``out_of_order`` (sequence
checks); ``nonfinite`` and ``range`` (state checks); ``own_id`` (another node sends with the id of
an agent served here); ``unknown_sender``; ``resync`` (a sender accepted again after a run of
out-of-order messages, e.g. after a restart); ``ignored`` (traffic of agents nobody here listens
to, normal on a shared medium, not an error); and the backends' own malformed-payload kinds
(see each backend's module docstring).
"""

from __future__ import annotations

import abc
import math
import threading
import time
from collections import Counter, deque
from collections.abc import Iterable, Sequence
from types import TracebackType
from typing import NamedTuple

from bridge.errors import BridgeError
from bridge.errors import ConfigError as ConfigError  # re-exported: the mesh's bad input

Vec3 = tuple[float, float, float]

PI = math.pi
_PI2 = PI * PI

ACCEPTED = "accepted"
DUPLICATE = "duplicate"
OUT_OF_ORDER = "out_of_order"
NONFINITE = "nonfinite"
RANGE = "range"
OWN_ID = "own_id"
UNKNOWN_SENDER = "unknown_sender"
RESYNC = "resync"
IGNORED = "ignored"

#: Consecutive out-of-order messages from one sender after which it is accepted again as a new
#: stream (a sender that restarted its sequence numbers without its departure being seen).
RESYNC_AFTER = 4

#: The wait loops poll, then sleep (releasing the GIL) between polls: ``PAUSE_MIN`` s (on Linux
#: a sleep lasts at least ~50 us more: the timer slack) during the first ``PAUSE_FAST`` s of a
#: wait, then doubling up to ``PAUSE_MAX`` s.
PAUSE_MIN = 2e-5
PAUSE_FAST = 2e-3
PAUSE_MAX = 1e-3

_TICK_MIN = -(1 << 63)
_TICK_MAX = (1 << 63) - 1


class MeshError(BridgeError):
    """A mesh operation failed at run time (closed bus, transport failure). A bad argument or
    setting is a :class:`bridge.errors.ConfigError` instead (re-exported here)."""


class StateMsg(NamedTuple):
    """One neighbour state as received.

    sender
        Agent id of the publisher.
    tick
        The publisher's controller tick when it published (integer, no unit).
    seq
        The publisher's message counter as reconstructed by the receiver: exact on Zenoh and the
        loopback; on CAN congruent to it modulo 32 (the frame carries 5 bits).
    x
        Axis-angle attitude ``log(R)`` in rad, ``|x| < pi``, after the wire's codec.
    """

    sender: int
    tick: int
    seq: int
    x: Vec3


def check_x(x: Iterable[float], field: str = "x") -> Vec3:
    """Return ``x`` as a tuple of three floats or raise :class:`ValueError` naming ``field``.

    Allowed: three finite numbers with Euclidean norm strictly below pi (the principal ball of
    the axis-angle map; at pi the axis is ambiguous).
    """
    if type(x) is tuple and len(x) == 3:  # the hot path: a state as the fleet makes it
        x0, x1, x2 = x
        if (type(x0) is float and type(x1) is float and type(x2) is float
                and x0 * x0 + x1 * x1 + x2 * x2 < _PI2):  # False for NaN/inf too
            return x
    try:
        vals = tuple(float(v) for v in x)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{field} = {x!r}: expected three numbers (rad)") from exc
    if len(vals) != 3:
        raise ValueError(f"{field} has {len(vals)} components; expected 3 (axis-angle, rad)")
    x0, x1, x2 = vals
    if not (math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2)):
        raise ValueError(f"{field} = {vals!r}: components must be finite")
    if x0 * x0 + x1 * x1 + x2 * x2 >= _PI2:
        raise ValueError(f"{field} = {vals!r}: |x| = {math.sqrt(x0 * x0 + x1 * x1 + x2 * x2)!r} rad; "
                         "allowed: |x| < pi")
    return (x0, x1, x2)


def check_int(value: object, field: str, lo: int, hi: int) -> int:
    """Return ``value`` if it is an ``int`` (not ``bool``) in ``[lo, hi]``; else raise."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{field} = {value!r}: expected an integer in [{lo}, {hi}]")
    if not lo <= value <= hi:
        raise ConfigError(f"{field} = {value!r}: allowed range [{lo}, {hi}]")
    return value


def check_seconds(value: object, field: str) -> float:
    """Return ``value`` as a float if it is a finite number >= 0 (seconds); else raise."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or value < 0:
        raise ConfigError(f"{field} = {value!r}: expected a finite number of seconds >= 0")
    return float(value)


def unwrap(wire: int, ref: int, bits: int) -> int:
    """The integer congruent to ``wire`` modulo ``2**bits`` nearest to ``ref`` (ties go below)."""
    m = 1 << bits
    half = m >> 1
    return ref + ((wire - ref + half) % m) - half


def _next_pause(pause: float, waited: float) -> float:
    if waited < PAUSE_FAST:
        return PAUSE_MIN
    return min(max(2.0 * pause, PAUSE_MIN), PAUSE_MAX)


# --------------------------------------------------------------------------------------------
# Codecs


class Codec(abc.ABC):
    """What a transport does to a state ``x``: ``roundtrip(x)`` is what the receiver gets."""

    #: Short name, e.g. for reports.
    name: str
    #: Quantisation step in rad (0.0: exact).
    step: float

    @abc.abstractmethod
    def roundtrip(self, x: Iterable[float]) -> Vec3:
        """Encode and decode ``x`` (checked with :func:`check_x`) as the wire does."""

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name}>"


class ExactCodec(Codec):
    """float64 on the wire: the identity (``-0.0`` and every bit kept)."""

    name = "float64"
    step = 0.0

    def roundtrip(self, x: Iterable[float]) -> Vec3:
        return check_x(x)


class Int16Codec(Codec):
    """Three int16 counts of ``pi/32767`` rad, as in the CAN frame.

    Encoding: ``c = round(x_k / step)`` per axis (Python ``round``: ties to even), clipped to
    ``[-32767, 32767]``; if the decoded vector would reach ``|x| >= pi`` (possible within half a
    step of the boundary), the largest-magnitude count is moved one step toward zero until it does
    not, so every encoded state is a valid one. Decoding: ``x_k = c * step`` with
    ``step = math.pi / 32767`` (the float quotient). The count ``-32768`` is never produced, and a
    received one decodes past pi and is rejected.
    """

    name = "int16 pi/32767"
    step = PI / 32767.0
    full = 32767

    def encode(self, x: Iterable[float]) -> tuple[int, int, int]:
        """Counts for ``x`` (checked with :func:`check_x`)."""
        v = check_x(x)
        f = self.full
        step = self.step
        c = [max(-f, min(f, round(vk / step))) for vk in v]
        while True:
            d0, d1, d2 = c[0] * step, c[1] * step, c[2] * step
            if d0 * d0 + d1 * d1 + d2 * d2 < _PI2:
                return (c[0], c[1], c[2])
            k = max(range(3), key=lambda i: abs(c[i]))
            c[k] -= 1 if c[k] > 0 else -1

    def decode(self, counts: Sequence[int]) -> Vec3:
        """``x`` in rad for three counts (not checked: the receiver checks the range)."""
        step = self.step
        return (counts[0] * step, counts[1] * step, counts[2] * step)

    def roundtrip(self, x: Iterable[float]) -> Vec3:
        return self.decode(self.encode(x))


EXACT: ExactCodec = ExactCodec()
INT16: Int16Codec = Int16Codec()


# --------------------------------------------------------------------------------------------
# The bus


class _Local:
    """One agent served by this bus: its neighbours and what it has received from them."""

    __slots__ = ("agent", "history", "neighbours", "nset", "ref_tick", "returned")

    def __init__(self, agent: int, neighbours: tuple[int, ...]) -> None:
        self.agent = agent
        self.neighbours = neighbours
        self.nset = frozenset(neighbours)
        self.history: dict[int, deque[StateMsg]] = {}
        self.returned: dict[int, int] = {}  # sender -> seq of the newest message handed out
        self.ref_tick: int | None = None  # latest tick published or waited for


class _Sender:
    """Sequence-order state of one sender (shared by every local agent listening to it)."""

    __slots__ = ("last_seq", "last_tick", "streak")

    def __init__(self, seq: int, tick: int) -> None:
        self.last_seq = seq
        self.last_tick = tick
        self.streak = 0  # consecutive out-of-order rejections


class NeighbourBus(abc.ABC):
    """One process's access to the fleet mesh, serving one or several local agents.

    Thread-safe: several threads may use one bus (e.g. one per local agent). Use as a context
    manager or call :meth:`close`.
    """

    #: What the wire does to ``x`` (see :class:`Codec`).
    codec: Codec = EXACT
    #: Largest agent id the wire can carry.
    max_agent_id: int = 65535
    #: Width in bits of the sequence number on the wire (order checks wrap around at 2**bits).
    seq_bits: int = 64
    #: Width in bits of the tick on the wire (None: the full tick travels).
    tick_bits: int | None = None
    #: Messages kept per sender and local agent for :meth:`wait` (a neighbour may run ahead).
    history_depth: int = 8

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._locals: dict[int, _Local] = {}
        self._listeners: dict[int, list[_Local]] = {}  # sender -> local agents listening
        self._senders: dict[int, _Sender] = {}
        self._remote_alive: set[int] = set()
        self._next_seq: dict[int, int] = {}
        self._counters: Counter[str] = Counter()
        self._closed = False
        self._liveliness: list[tuple[float, int, bool]] = []  # (monotonic s, sender, alive)

    # ---- public API ------------------------------------------------------------------------

    def attach(self, agent: int, neighbours: Sequence[int]) -> None:
        """Serve ``agent`` on this bus; it listens to the agents ``neighbours``.

        Raises :class:`ConfigError` for an id outside ``[0, max_agent_id]``, a repeated or
        self-referencing neighbour, or an agent already attached.
        """
        a = check_int(agent, "agent", 0, self.max_agent_id)
        if isinstance(neighbours, (str, bytes)):
            raise ConfigError(f"neighbours = {neighbours!r}: expected a sequence of agent ids")
        ns = tuple(check_int(n, f"neighbours[{k}]", 0, self.max_agent_id)
                   for k, n in enumerate(neighbours))
        if a in ns:
            raise ConfigError(f"neighbours of agent {a} = {ns!r}: an agent does not listen to itself")
        if len(set(ns)) != len(ns):
            raise ConfigError(f"neighbours of agent {a} = {ns!r}: repeated id")
        with self._lock:
            self._check_open()
            if a in self._locals:
                raise ConfigError(f"agent {a} is already attached to this bus")
            self._attach_hook(a, ns)
            loc = _Local(a, ns)
            self._locals[a] = loc
            self._next_seq[a] = 0
            for n in ns:
                self._listeners.setdefault(n, []).append(loc)

    def publish(self, agent: int, tick: int, x: Iterable[float]) -> int:
        """Send local ``agent``'s state ``x`` (rad, ``|x| < pi``) stamped with ``tick``.

        Assigns the agent's next sequence number (0, 1, 2, ...) and returns it. Local agents
        listening to ``agent`` receive ``codec.roundtrip(x)`` at once.
        """
        t = check_int(tick, "tick", _TICK_MIN, _TICK_MAX)
        xv = check_x(x)
        with self._lock:
            loc = self._local(agent)
            seq = self._next_seq[loc.agent]
            self._next_seq[loc.agent] = seq + 1
            if loc.ref_tick is None or t > loc.ref_tick:
                loc.ref_tick = t
            self._transmit(loc.agent, seq, t, xv)
            if loc.agent in self._listeners:
                self._accept(loc.agent, seq, t, self.codec.roundtrip(xv))
            return seq

    def publish_many(self, tick: int, states: Sequence[tuple[int, Iterable[float]]]) -> None:
        """:meth:`publish` for several local agents at once (one lock, one batch on the wire):
        ``states`` holds ``(agent, x)`` pairs. Every ``x`` is checked before anything is sent,
        so a bad one raises and nothing of the batch goes out."""
        t = check_int(tick, "tick", _TICK_MIN, _TICK_MAX)
        checked: list[tuple[int, Vec3]] = []
        for a, x in states:
            if type(x) is tuple and len(x) == 3:  # the fleet's states: check_x's test, inline
                x0, x1, x2 = x
                if (type(x0) is float and type(x1) is float and type(x2) is float
                        and x0 * x0 + x1 * x1 + x2 * x2 < _PI2):
                    checked.append((a, x))
                    continue
            checked.append((a, check_x(x, f"x of agent {a}")))
        with self._lock:
            self._check_open()
            known = self._locals.get
            locs = [known(a) or self._local(a) for a, _ in checked]  # all known before any change
            batch: list[tuple[int, int, int, Vec3]] = []
            for loc, (_, xv) in zip(locs, checked, strict=True):
                agent = loc.agent
                seq = self._next_seq[agent]
                self._next_seq[agent] = seq + 1
                if loc.ref_tick is None or t > loc.ref_tick:
                    loc.ref_tick = t
                batch.append((agent, seq, t, xv))
            self._transmit_many(batch)
            listeners = self._listeners
            exact = self.codec is EXACT  # its roundtrip is check_x, already passed
            roundtrip = self.codec.roundtrip
            for agent, seq, _, xv in batch:
                if agent in listeners:
                    self._accept(agent, seq, t, xv if exact else roundtrip(xv))

    def poll(self, agent: int) -> list[StateMsg]:
        """Newest message per neighbour received since the last read; never blocks.

        Older messages from the same sender are superseded (latest value wins). Ordered as the
        neighbours were given to :meth:`attach`.
        """
        return self.poll_many([agent])[agent]

    def poll_many(self, agents: Sequence[int]) -> dict[int, list[StateMsg]]:
        """:meth:`poll` for several local agents at once (the transport is drained once)."""
        with self._lock:
            self._check_open()
            known = self._locals.get
            locs = [known(a) or self._local(a) for a in agents]
            self._pump()
            out: dict[int, list[StateMsg]] = {}
            for loc in locs:
                got: list[StateMsg] = []
                returned = loc.returned
                for n in loc.neighbours:
                    h = loc.history.get(n)
                    if h:
                        m = h[-1]
                        if m.seq > returned.get(n, -1):
                            got.append(m)
                            returned[n] = m.seq
                out[loc.agent] = got
            return out

    def wait(self, agent: int, tick: int, timeout: float) -> dict[int, StateMsg]:
        """Block until every live neighbour has a message with ``msg.tick >= tick``, or timeout.

        Returns, for each neighbour that has sent anything, the *earliest* held message with
        ``msg.tick >= tick`` (in lockstep: the one for this tick, even if the neighbour already
        published the next), or else its newest. Check completeness with ``len(result)`` and the
        ticks. The returned messages count as read for :meth:`poll`.

        A neighbour not yet seen alive is not waited for: call :meth:`wait_alive` first.
        """
        return self.wait_many(tick, [agent], timeout)[agent]

    def wait_many(self, tick: int, agents: Sequence[int], timeout: float
                  ) -> dict[int, dict[int, StateMsg]]:
        """:meth:`wait` for several local agents at once: blocks until every live neighbour of
        every agent in ``agents`` has a message with ``msg.tick >= tick`` (or timeout), and
        returns, per agent, what :meth:`wait` would."""
        t = check_int(tick, "tick", _TICK_MIN, _TICK_MAX)
        limit = check_seconds(timeout, "timeout")
        deadline = time.monotonic() + limit
        pause = 0.0
        with self._lock:
            locs = [self._local(a) for a in agents]
            for loc in locs:
                if loc.ref_tick is None or t > loc.ref_tick:
                    loc.ref_tick = t
        while True:
            with self._lock:
                self._check_open()
                self._pump()
                missing = False
                local_ids = self._locals
                alive = self._remote_alive
                for loc in locs:
                    hist = loc.history
                    for n in loc.neighbours:
                        if n in local_ids or n in alive:
                            h = hist.get(n)
                            if not h or h[-1].tick < t:
                                missing = True
                                break
                    if missing:
                        break
                if not missing:
                    break
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                break
            self._idle(min(pause, remaining), remaining)
            pause = _next_pause(pause, limit - remaining)
        out: dict[int, dict[int, StateMsg]] = {}
        with self._lock:
            self._check_open()
            for loc in locs:
                result: dict[int, StateMsg] = {}
                returned = loc.returned
                for n in loc.neighbours:
                    h = loc.history.get(n)
                    if not h:
                        continue
                    pick = h[-1]
                    if len(h) > 1:
                        for m in h:
                            if m.tick >= t:
                                pick = m
                                break
                    result[n] = pick
                    if pick.seq > returned.get(n, -1):
                        returned[n] = pick.seq
                out[loc.agent] = result
        return out

    def alive(self, agent: int) -> set[int]:
        """Neighbours of ``agent`` currently alive (liveliness token / heartbeat / local)."""
        with self._lock:
            loc = self._local(agent)
            self._pump()
            return self._alive_of(loc)

    def wait_alive(self, agent: int, timeout: float, neighbours: Iterable[int] | None = None
                   ) -> set[int]:
        """Block until ``neighbours`` (default: all of ``agent``'s) are alive, or timeout;
        return the live set."""
        limit = check_seconds(timeout, "timeout")
        deadline = time.monotonic() + limit
        pause = 0.0
        with self._lock:
            want = set(self._local(agent).neighbours if neighbours is None else neighbours)
        while True:
            live = self.alive(agent)
            remaining = deadline - time.monotonic()
            if want <= live or remaining <= 0.0:
                return live
            self._idle(min(pause, remaining), remaining)
            pause = _next_pause(pause, limit - remaining)

    def take_liveliness_events(self) -> list[tuple[float, int, bool]]:
        """Remote agents that came or went since the last call: ``(t, agent, alive)`` with
        ``t`` the ``time.monotonic()`` at which this bus learnt it (the same clock in every
        process of this machine). Drains the transport first."""
        with self._lock:
            self._check_open()
            self._pump()
            ev, self._liveliness = self._liveliness, []
            return ev

    @property
    def agents(self) -> tuple[int, ...]:
        """Local agents, in attach order."""
        with self._lock:
            return tuple(self._locals)

    def neighbours(self, agent: int) -> tuple[int, ...]:
        """The neighbours ``agent`` was attached with."""
        with self._lock:
            return self._local(agent).neighbours

    @property
    def counters(self) -> dict[str, int]:
        """Snapshot of the counters by kind (accepted, rejected by reason, ignored)."""
        with self._lock:
            return dict(self._counters)

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Leave the mesh (neighbours see this bus's agents go) and free the transport.
        Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._close_hook()

    def __enter__(self) -> NeighbourBus:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # ---- for backends ----------------------------------------------------------------------

    def _receive(self, sender: int, seq_wire: int, tick_wire: int, x: Vec3) -> None:
        """A well-formed message arrived from a remote ``sender``: check it and store it.

        ``seq_wire`` is the sequence number modulo ``2**seq_bits``; ``tick_wire`` the tick
        (modulo ``2**tick_bits`` when the wire truncates it). Call under the bus lock (from
        ``_pump`` or ``_idle``).
        """
        if sender in self._locals:
            self._reject(OWN_ID)
            return
        if sender not in self._listeners:
            self._reject(UNKNOWN_SENDER)
            return
        x0, x1, x2 = x
        s = x0 * x0 + x1 * x1 + x2 * x2
        if not math.isfinite(s):
            if math.isfinite(x0) and math.isfinite(x1) and math.isfinite(x2):
                self._reject(RANGE)  # finite but huge: the square overflowed
            else:
                self._reject(NONFINITE)
            return
        if s >= _PI2:
            self._reject(RANGE)
            return
        m = 1 << self.seq_bits
        st = self._senders.get(sender)
        if st is None:
            seq = seq_wire
        else:
            d = (seq_wire - st.last_seq) % m
            if d == 0:
                self._reject(DUPLICATE)
                return
            if d >= m >> 1:
                st.streak += 1
                if st.streak < RESYNC_AFTER:
                    self._reject(OUT_OF_ORDER)
                    return
                self._forget(sender)
                self._counters[RESYNC] += 1
                st = None
                seq = seq_wire
            else:
                seq = st.last_seq + d
        bits = self.tick_bits
        if bits is None:
            tick = tick_wire
        else:
            if st is not None:
                ref = st.last_tick
            else:
                refs = [loc.ref_tick for loc in self._listeners[sender] if loc.ref_tick is not None]
                ref = max(refs) if refs else 0
            tick = unwrap(tick_wire, ref, bits)
        self._accept(sender, seq, tick, (x0, x1, x2))

    def _accept(self, sender: int, seq: int, tick: int, x: Vec3) -> None:
        st = self._senders.get(sender)
        if st is None:
            # a new incarnation of the sender (first message, after a departure or a resync):
            # what was held from an earlier one goes now
            for loc in self._listeners[sender]:
                loc.history.pop(sender, None)
                loc.returned.pop(sender, None)
            self._senders[sender] = _Sender(seq, tick)
        else:
            st.last_seq = seq
            st.last_tick = tick
            st.streak = 0
        msg = StateMsg(sender, tick, seq, x)
        depth = self.history_depth
        for loc in self._listeners[sender]:
            h = loc.history.get(sender)
            if h is None:
                h = loc.history[sender] = deque(maxlen=depth)
            h.append(msg)
        self._counters[ACCEPTED] += 1

    def _reject(self, kind: str) -> None:
        """Count a dropped message (or frame, payload, sample) of ``kind``."""
        self._counters[kind] += 1

    def _set_alive(self, sender: int, alive: bool) -> None:
        """Liveliness of a remote agent changed. On departure its sequence tracking ends (a
        restarted sender starts a new sequence), but what it sent before leaving stays readable
        by :meth:`wait`, so a lockstep peer that sent its last state and left at once is not
        lost; :meth:`poll` never returns it again. A new incarnation's first message replaces it."""
        if alive:
            if sender not in self._remote_alive:
                self._remote_alive.add(sender)
                self._liveliness.append((time.monotonic(), sender, True))
        elif sender in self._remote_alive:
            self._remote_alive.discard(sender)
            self._senders.pop(sender, None)
            self._liveliness.append((time.monotonic(), sender, False))

    def _forget(self, sender: int) -> None:
        self._senders.pop(sender, None)
        for loc in self._listeners.get(sender, ()):
            loc.history.pop(sender, None)
            loc.returned.pop(sender, None)

    def _alive_of(self, loc: _Local) -> set[int]:
        return {n for n in loc.neighbours if n in self._locals or n in self._remote_alive}

    def _local(self, agent: int) -> _Local:
        self._check_open()
        loc = self._locals.get(agent)
        if loc is None:
            raise ConfigError(f"agent = {agent!r} is not attached to this bus "
                              f"(attached: {sorted(self._locals)})")
        return loc

    def _check_open(self) -> None:
        if self._closed:
            raise MeshError(f"{type(self).__name__} is closed")

    # ---- hooks -----------------------------------------------------------------------------

    @abc.abstractmethod
    def _attach_hook(self, agent: int, neighbours: tuple[int, ...]) -> None:
        """Declare ``agent`` on the transport (publisher, liveliness) and listen to
        ``neighbours``. Called under the lock, before the agent is registered."""

    @abc.abstractmethod
    def _transmit(self, agent: int, seq: int, tick: int, x: Vec3) -> None:
        """Put one state on the wire (``x`` checked, not yet encoded). Under the lock."""

    def _transmit_many(self, batch: Sequence[tuple[int, int, int, Vec3]]) -> None:
        """Put several ``(agent, seq, tick, x)`` states on the wire. Under the lock. Default:
        one :meth:`_transmit` each; a backend that can batch (one datagram, one wake-up)
        overrides it."""
        for agent, seq, tick, x in batch:
            self._transmit(agent, seq, tick, x)

    @abc.abstractmethod
    def _pump(self) -> None:
        """Handle everything the transport has received, without blocking. Under the lock."""

    def _idle(self, pause: float, remaining: float) -> None:
        """Wait for traffic for up to ``pause`` s (``remaining``: time left in the caller's
        wait). Called without the lock. Default: sleep (releases the GIL)."""
        time.sleep(pause)

    @abc.abstractmethod
    def _close_hook(self) -> None:
        """Undeclare everything and free the transport. Under the lock, once."""

"""One start time for real-time processes started by hand, agreed over Zenoh, and the clock
offsets between them, measured over Zenoh (NTP-style ping-pong).

Keys (``<fleet>`` as in :mod:`bridge.mesh.zenoh_bus`; a *member* is one process, named by the
lowest agent id it serves, ``<m>`` in decimal):

* ``fta/<fleet>/sync/member/<m>/<agents>`` -- the member's liveliness token; the last chunk
  lists the agents it serves as ``_``-separated ``A`` or ``A-B`` ranges (``0-3_7``), so a
  member counts for its agents in a quorum. Withdrawn when its session closes or its process
  dies.
* ``fta/<fleet>/sync/start`` -- proposals (puts) and a queryable on every member that has
  adopted a start: a member that joins late asks it for the start already agreed.
* ``fta/<fleet>/sync/clock/<m>`` -- a queryable answering a ping with the member's *fleet
  clock* at reception and at reply (its own clock plus its measured offset): any member that
  has adopted a start serves the fleet clock.

The fleet clock is the clock of the member that proposed the start (the *proposer*). The
agreement, on each member (:meth:`StartAgreement.agree`):

1. declare the token and the queryables, then ask ``sync/start``: an answer means the fleet
   has started already (or is about to): adopt it (a late joiner);
2. otherwise wait until the members alive serve at least ``quorum`` agents; the member with the
   lowest id among them proposes ``t0 = now + lead`` on its own clock (which becomes the fleet
   clock) and puts it on ``sync/start``; the others wait for that put (so the proposer's
   quorum is the one that counts);
3. each member except the proposer measures its offset to the proposer's clock
   (:func:`measure_offset`: ``rounds`` ping-pongs, the sample of lowest round trip kept) and
   converts ``t0`` to its own clock: ``t0_local = t0 - offset``;
4. until ``settle`` s before ``t0`` a member keeps listening: a proposal from a lower member
   id (two members that both thought they were the lowest, their tokens crossing in flight)
   replaces the one adopted, on every member alike.

Every proposal carries the fleet's ``digest`` (the caller's fingerprint of what must be the
same everywhere: the spec): a member with another one refuses the start, naming both.

A late joiner gets ``t0`` in the past: its caller starts at the next tick boundary of the grid
``t0 + k h``, as a restarted agent does.

Offset convention (NTP's): ``offset = ((t2 - t1) + (t3 - t4)) / 2`` is the reference clock
minus this member's clock, ``round_trip = (t4 - t1) - (t3 - t2)``, for ``t1`` (ping sent,
here), ``t2`` (received there), ``t3`` (answered there), ``t4`` (answer received, here). The
error of one sample is at most half its round trip (the asymmetry of the two paths).

The queryables answer on Zenoh's threads (a Python callback each: a ping must be answered
while the caller runs its control loop). Each answer is two clock readings and a reply,
and pings come only from a member that joins, so the control loop hardly feels them.
Everything else is polled in the caller's thread. Payloads are small JSON objects.
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import zenoh

from bridge.mesh.base import ConfigError, MeshError, check_int
from bridge.mesh.zenoh_bus import check_fleet

__all__ = ["ClockSample", "Offset", "Start", "StartAgreement", "agents_chunk", "best_offset",
           "measure_offset", "ntp_sample", "parse_agents_chunk"]

Clock = Callable[[], float]


def _key(fleet: str, *chunks: object) -> str:
    return "/".join(("fta", fleet, "sync", *(str(c) for c in chunks)))


def agents_chunk(agents: Sequence[int], sep: str = "_") -> str:
    """``[0, 1, 2, 3, 7]`` -> ``"0-3_7"`` (sorted, runs as ranges, joined by ``sep``): one key
    chunk (with ``sep=", "``: the text tables print)."""
    out: list[str] = []
    ids = sorted(set(agents))
    k = 0
    while k < len(ids):
        j = k
        while j + 1 < len(ids) and ids[j + 1] == ids[j] + 1:
            j += 1
        out.append(str(ids[k]) if j == k else f"{ids[k]}-{ids[j]}")
        k = j + 1
    return sep.join(out)


def parse_agents_chunk(chunk: str) -> tuple[int, ...]:
    """The inverse of :func:`agents_chunk`; :class:`ValueError` if malformed."""
    ids: list[int] = []
    for part in chunk.split("_"):
        lo, _, hi = part.partition("-")
        a, b = int(lo), int(hi or lo)
        if not 0 <= a <= b or b - a > 1 << 16:
            raise ValueError(chunk)
        ids.extend(range(a, b + 1))
    return tuple(ids)


@dataclass(frozen=True)
class ClockSample:
    """One ping-pong: offset (reference minus own clock, s) and round trip (s)."""

    offset: float
    round_trip: float


def ntp_sample(t1: float, t2: float, t3: float, t4: float) -> ClockSample:
    """NTP's estimate from one exchange (see the module docstring)."""
    return ClockSample(((t2 - t1) + (t3 - t4)) / 2.0, (t4 - t1) - (t3 - t2))


@dataclass(frozen=True)
class Offset:
    """The offset of this member's clock to a reference member's (s, reference minus own),
    from the sample of lowest round trip among ``samples``; ``reference``: that member's id
    (this member's own id, offset 0, round trip 0 and no samples: it is the reference)."""

    offset: float
    round_trip: float
    samples: int
    reference: int
    #: the spread of the samples' offsets (max - min, s): 0 for one sample
    spread: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {"clock_offset_s": self.offset, "round_trip_s": self.round_trip,
                "samples": self.samples, "against_member": self.reference,
                "offset_spread_s": self.spread}


def best_offset(samples: Sequence[ClockSample], reference: int) -> Offset:
    """The sample of lowest round trip (ties: the first), as an :class:`Offset`."""
    if not samples:
        raise MeshError(f"no clock sample from member {reference}")
    best = min(samples, key=lambda s: s.round_trip)
    offs = [s.offset for s in samples]
    return Offset(best.offset, best.round_trip, len(samples), reference, max(offs) - min(offs))


def measure_offset(session: zenoh.Session, fleet: str, reference: int, clock: Clock, *,
                   rounds: int = 16, timeout: float = 1.0) -> Offset:
    """``rounds`` ping-pongs with member ``reference``'s clock queryable (one after the other);
    :class:`MeshError` if none is answered."""
    check_int(rounds, "rounds", 1, 1000)
    key = _key(fleet, "clock", reference)
    samples: list[ClockSample] = []
    for _ in range(rounds):
        t1 = clock()
        try:
            # no consolidation: the answer is handed over as it arrives (t4 at once)
            replies = session.get(key, payload=json.dumps({"t1": t1}), timeout=timeout,
                                  consolidation=zenoh.ConsolidationMode.NONE,
                                  allowed_destination=zenoh.Locality.REMOTE)
            for reply in replies:
                t4 = clock()
                ok = reply.ok
                if ok is None:
                    continue
                d = json.loads(ok.payload.to_bytes())
                samples.append(ntp_sample(t1, float(d["t2"]), float(d["t3"]), t4))
                break
        except (zenoh.ZError, ValueError, KeyError, TypeError) as exc:
            raise MeshError(f"clock ping to member {reference} failed: {exc}") from exc
    return best_offset(samples, reference)


@dataclass(frozen=True)
class Start:
    """An agreed start: tick 0 of the fleet at ``t0`` s of the fleet clock (the proposer's),
    proposed by member ``proposer`` once the members alive served ``agents``."""

    t0: float
    proposer: int
    agents: tuple[int, ...]
    quorum: int
    digest: str = ""

    def to_json(self) -> str:
        return json.dumps({"t0": self.t0, "proposer": self.proposer, "agents": list(self.agents),
                           "quorum": self.quorum, "digest": self.digest})

    @classmethod
    def from_json(cls, data: bytes | str) -> Start:
        d = json.loads(data)
        t0 = float(d["t0"])
        if not math.isfinite(t0):
            raise ValueError(f"t0 = {t0!r}")
        return cls(t0, int(d["proposer"]), tuple(int(a) for a in d["agents"]), int(d["quorum"]),
                   str(d.get("digest", "")))


@dataclass
class _Members:
    """The members alive (id -> agents), from the liveliness subscriber."""

    alive: dict[int, tuple[int, ...]] = field(default_factory=dict)

    def update(self, key: str, present: bool) -> None:
        parts = key.split("/")
        try:
            m = int(parts[-2])
            agents = parse_agents_chunk(parts[-1])
        except (IndexError, ValueError):
            return  # not one of ours
        if present:
            self.alive[m] = agents
        else:
            self.alive.pop(m, None)

    def agents(self) -> set[int]:
        return {a for ags in self.alive.values() for a in ags}


class StartAgreement:
    """This process's part in the start agreement (see the module docstring), on ``session``
    (an open Zenoh session: the mesh bus's). ``agents``: the agents it serves (its member id is
    the lowest); ``clock``: this process's clock (s; ``time.monotonic`` unless a test shifts
    it); ``digest``: what every member's must equal (see the module docstring). :meth:`close`
    withdraws everything it declared (the session stays open)."""

    def __init__(self, session: zenoh.Session, fleet: str, agents: Sequence[int], *,
                 clock: Clock = time.monotonic, digest: str = "") -> None:
        self.fleet = check_fleet(fleet)
        if not agents:
            raise ConfigError("agents = (): a member serves at least one agent")
        self.agents = tuple(sorted(int(a) for a in agents))
        self.member = self.agents[0]
        self.clock = clock
        self.digest = digest
        self._session = session
        self._lock = threading.Lock()
        #: once a start is adopted: this member's fleet-clock offset (fleet minus own clock)
        self._offset: float | None = None
        self._start: Start | None = None
        self.members = _Members()
        self.offset: Offset | None = None
        #: the start was agreed before this member asked (it joined an agreed fleet)
        self.joined_agreed = False
        self.joined_at_start: tuple[int, ...] = ()
        self._declared: list[Any] = []
        try:
            s = session
            self._msub = s.liveliness().declare_subscriber(_key(fleet, "member", "**"),
                                                           history=True)
            self._declared.append(self._msub)
            self._psub = s.declare_subscriber(_key(fleet, "start"))
            self._declared.append(self._psub)
            self._declared.append(s.declare_queryable(_key(fleet, "clock", self.member),
                                                      self._on_ping))
            self._declared.append(s.declare_queryable(_key(fleet, "start"), self._on_start_query))
            self._declared.append(s.liveliness().declare_token(
                _key(fleet, "member", self.member, agents_chunk(self.agents))))
        except zenoh.ZError as exc:
            self.close()
            raise MeshError(f"cannot declare the start agreement's keys on Zenoh: {exc}") from exc

    # -- served on Zenoh's threads --------------------------------------------------------

    def _on_ping(self, query: zenoh.Query) -> None:
        t2 = self.clock()
        with self._lock:
            off = self._offset
        if off is None:  # not synchronised yet: no fleet clock to give
            return
        t3 = self.clock()
        query.reply(query.key_expr, json.dumps({"t2": t2 + off, "t3": t3 + off}))

    def _on_start_query(self, query: zenoh.Query) -> None:
        with self._lock:
            st = self._start
        if st is not None:
            query.reply(query.key_expr, st.to_json())

    # -- the caller's thread ----------------------------------------------------------------

    def _pump_members(self) -> None:
        while (s := self._msub.try_recv()) is not None:
            self.members.update(str(s.key_expr), s.kind == zenoh.SampleKind.PUT)

    def _proposals(self) -> list[Start]:
        out = []
        while (s := self._psub.try_recv()) is not None:
            try:
                out.append(Start.from_json(s.payload.to_bytes()))
            except (ValueError, KeyError, TypeError):
                continue  # not a proposal: ignored
        return out

    def _ask_start(self, timeout: float) -> Start | None:
        try:
            # every member that has a start may answer; the first answer will do
            for reply in self._session.get(_key(self.fleet, "start"), timeout=timeout,
                                           target=zenoh.QueryTarget.ALL,
                                           consolidation=zenoh.ConsolidationMode.NONE,
                                           allowed_destination=zenoh.Locality.REMOTE):
                ok = reply.ok
                if ok is not None:
                    return Start.from_json(ok.payload.to_bytes())
        except (zenoh.ZError, ValueError, KeyError, TypeError) as exc:
            raise MeshError(f"cannot ask {_key(self.fleet, 'start')}: {exc}") from exc
        return None

    def _adopt(self, st: Start, rounds: int) -> None:
        """Take ``st``: this member's offset to the fleet clock measured (the proposer's, or,
        if it is gone, any synchronised member's), then served."""
        if st.digest != self.digest:
            raise MeshError(f"the start proposed by member {st.proposer} is for another fleet: "
                            f"digest {st.digest!r}, this member's {self.digest!r} (the same "
                            "spec on every process?)")
        off: Offset | None = None
        refs: list[int] = []
        if st.proposer == self.member:
            off = Offset(0.0, 0.0, 0, self.member)
        else:
            self._pump_members()
            refs = [st.proposer, *sorted(m for m in self.members.alive
                                         if m not in (st.proposer, self.member))]
            for ref in refs:
                try:
                    off = measure_offset(self._session, self.fleet, ref, self.clock,
                                         rounds=rounds, timeout=0.5)
                    break
                except MeshError:
                    continue
        if off is None:
            raise MeshError(f"no member answered a clock ping (tried members {refs})")
        with self._lock:
            self._start = st
            self._offset = off.offset
        self.offset = off

    def agree(self, quorum: int, *, lead: float = 0.5, settle: float = 0.15,
              timeout: float = 60.0, rounds: int = 16,
              check: Callable[[], None] | None = None) -> Start:
        """The start (see the module docstring); :attr:`start_local` is then its ``t0`` on this
        member's clock. ``quorum``: agents that must have joined before a start is proposed;
        ``lead``: how far ahead of the proposal its ``t0`` lies (s); ``settle``: until how long
        before ``t0`` a lower member's proposal still replaces it (s); ``timeout``: how long
        to wait for the quorum (s); ``check``: called after each look at the members (it may
        raise to end the agreement: e.g. :meth:`bridge.mesh.zenoh_spec.SpecGuard.check`).
        :class:`MeshError` on a timeout, naming who is missing."""
        check_int(quorum, "quorum", 1, 1 << 16)
        checked = check if check is not None else (lambda: None)
        if not (settle >= 0 and lead > settle and math.isfinite(lead)):
            raise ConfigError(f"lead = {lead!r}, settle = {settle!r}: allowed: "
                              "0 <= settle < lead (s)")
        st = self._ask_start(timeout=0.5)
        if st is not None:  # the fleet has agreed already: join it
            self.joined_agreed = True
            self._pump_members()
            checked()
            self.joined_at_start = st.agents
            self._adopt(st, rounds)
            return st
        deadline = time.monotonic() + timeout
        ask_again = time.monotonic() + 0.5
        chosen: Start | None = None
        while chosen is None:
            self._pump_members()
            checked()  # before the members seen count for a quorum
            props = self._proposals()
            if props:
                chosen = min(props, key=lambda p: p.proposer)
                break
            joined = self.members.agents() | set(self.agents)
            if len(joined) >= quorum and time.monotonic() > ask_again:
                # the quorum is there but no proposal came: one may have gone out before this
                # member's subscriber was declared (and its question missed it): ask again
                ask_again = time.monotonic() + 0.5
                st = self._ask_start(timeout=0.5)
                if st is not None:
                    self.joined_agreed = True
                    self.joined_at_start = st.agents
                    self._adopt(st, rounds)
                    return st
            if len(joined) >= quorum and self.member == min(self.members.alive.keys()
                                                            | {self.member}):
                chosen = Start(self.clock() + lead, self.member, tuple(sorted(joined)), quorum,
                               self.digest)
                with self._lock:  # served at once: a member joining now gets this start
                    self._start = chosen
                    self._offset = 0.0
                try:
                    self._session.put(_key(self.fleet, "start"), chosen.to_json())
                except zenoh.ZError as exc:
                    raise MeshError(f"cannot publish the start: {exc}") from exc
                break
            if time.monotonic() > deadline:
                have = sorted(joined)
                raise MeshError(f"start agreement: {len(have)} agents joined within {timeout} s "
                                f"(agents {have}); quorum = {quorum}")
            time.sleep(0.002)
        self._adopt(chosen, rounds)
        # settle: a lower member's crossing proposal wins, on every member alike
        while True:
            assert self.offset is not None
            local_t0 = chosen.t0 - self.offset.offset
            if self.clock() >= local_t0 - settle:
                break
            checked()
            lower = [p for p in self._proposals() if p.proposer < chosen.proposer]
            if lower:
                chosen = min(lower, key=lambda p: p.proposer)
                self._adopt(chosen, rounds)
                continue
            time.sleep(0.002)
        self.joined_at_start = chosen.agents
        return chosen

    @property
    def start(self) -> Start | None:
        return self._start

    @property
    def start_local(self) -> float:
        """The agreed ``t0`` on this member's clock (s)."""
        if self._start is None or self.offset is None:
            raise MeshError("no start agreed yet")
        return self._start.t0 - self.offset.offset

    def close(self) -> None:
        """Withdraw the token, the subscribers and the queryables (idempotent)."""
        for d in reversed(self._declared):
            with contextlib.suppress(zenoh.ZError):  # the session closed already
                d.undeclare()
        self._declared = []

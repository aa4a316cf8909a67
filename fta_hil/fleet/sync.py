"""Real time without the launcher: worker processes started by hand (``fta-hil agent``) agree on
one start tick over the Zenoh mesh and measure their clock offsets
(:mod:`bridge.mesh.zenoh_sync`), then each runs its wall-clock loop on the agreed grid.

A process that joins after the start (a quorum of fewer than all agents, or a restart by hand)
starts at the next tick boundary of the grid, as a restarted agent does; its neighbours take it
into their sums when its liveliness token appears, and out when it goes (the fault machinery's
handling of a kill, :mod:`fta_hil.fleet.fault_plan`). The report (:func:`sync_report`, in the
worker's statistics under ``sync``) says, per process: the start, the measured clock offset and
round trip, whether it joined late and at which tick, and per local agent when each neighbour
was first heard of, left and came back.

``FTA_HIL_CLOCK_OFFSET_S`` (s, default 0) shifts this process's clock for the agreement: a
stand-in, on one machine, for a host whose clock is off by that much (tests).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

from bridge.mesh.base import MeshError
from fta_hil.errors import ConfigError, FleetError
from fta_hil.fleet.spec import FleetSpec
from fta_hil.fleet.workers import RealtimeWorker

__all__ = ["CLOCK_OFFSET_ENV", "StartSync", "clock_offset_from_env", "sync_report"]

#: Environment variable: a fake offset (s) added to this process's clock (tests).
CLOCK_OFFSET_ENV = "FTA_HIL_CLOCK_OFFSET_S"


def clock_offset_from_env() -> float:
    """``FTA_HIL_CLOCK_OFFSET_S`` as a float (0 when unset); :class:`ConfigError` if it is not a
    finite number of seconds within +-1 day."""
    text = os.environ.get(CLOCK_OFFSET_ENV, "").strip()
    if not text:
        return 0.0
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and abs(v) <= 86400.0):
        raise ConfigError(CLOCK_OFFSET_ENV, text, "a number of seconds in [-86400, 86400]")
    return v


def check_quorum(quorum: object, spec: FleetSpec, field: str = "--quorum") -> int:
    """``quorum`` if it is an integer in ``[1, spec.n]`` (agents), else :class:`ConfigError`."""
    if isinstance(quorum, bool) or not isinstance(quorum, int) or not 1 <= quorum <= spec.n:
        raise ConfigError(field, quorum, f"an integer in [1, {spec.n}] (agents of the spec that "
                          "must have joined before the start is agreed)")
    return quorum


def spec_digest(spec: FleetSpec) -> str:
    """The fingerprint every process of one fleet must share: :meth:`FleetSpec.digest` (the
    SHA-256 of the spec but the signing key's path: each host names its own copy), the same
    digest a part records (``spec_sha256``) and the spec guard's token names
    (:mod:`bridge.mesh.zenoh_spec`)."""
    return spec.digest()


class StartSync:
    """The start agreement of one worker process, open for the whole run (its queryables
    answer late joiners' questions and clock pings); :meth:`close` before the bus closes."""

    def __init__(self, spec: FleetSpec, ids: Sequence[int], bus: object, *, quorum: int,
                 lead: float = 0.5, timeout: float = 60.0, digest: str | None = None,
                 check: Callable[[], None] | None = None) -> None:
        from bridge.mesh.zenoh_sync import StartAgreement

        if spec.mode != "realtime":
            raise ConfigError("mode", spec.mode, "realtime for an agreed start (lockstep needs "
                              "none: every tick waits for the neighbours)")
        self.quorum = check_quorum(quorum, spec)
        if not (math.isfinite(lead) and 0.2 <= lead <= 60.0):
            raise ConfigError("--sync-lead", lead, "[0.2, 60] s")
        session = getattr(bus, "session", None)
        if session is None:
            raise ConfigError("transport", spec.transport, "zenoh for an agreed start")
        self.spec, self.ids, self.lead, self.timeout = spec, list(ids), lead, timeout
        self.fake_offset = clock_offset_from_env()
        fake = self.fake_offset
        self.agreement = StartAgreement(session, spec.fleet, ids,
                                        clock=lambda: time.monotonic() + fake,
                                        digest=spec_digest(spec) if digest is None else digest)
        #: called while the agreement waits (the spec guard's check: a process of another spec
        #: is refused before the start)
        self.check = check
        self.start_at: float | None = None

    def agree(self, w: RealtimeWorker, bus: Any) -> float:
        """Agree on the start, wait (until shortly before it) for the neighbours that joined,
        set ``w.start_at`` (monotonic s of the fleet's tick 0) and return it."""
        ag = self.agreement
        try:
            st = ag.agree(self.quorum, lead=self.lead, timeout=self.timeout, check=self.check)
        except MeshError as e:
            raise FleetError(str(e)) from None
        # tick 0 of the grid on this process's monotonic clock
        self.start_at = ag.start_local - self.fake_offset
        joined = set(st.agents)
        for a in w.agents:  # the neighbours that joined: their tokens by now, or soon
            want = [j for j in a.neighbours if j in joined]
            left = max(0.0, self.start_at - time.monotonic() - 0.05)
            bus.wait_alive(a.i, min(self.spec.peer_timeout, left), want)
        w.start_at = self.start_at
        off = ag.offset
        assert off is not None
        h = self.spec.dt
        tick = max(0, math.ceil((time.monotonic() - self.start_at) / h))
        print(f"sync: start agreed: proposer agent {st.proposer}, {len(st.agents)} of "
              f"{self.spec.n} agents joined (quorum {st.quorum}); "
              + (f"joining late, at about tick {tick}; " if tick > 0 else "")
              + f"clock offset {off.offset:+.6f} s to agent {off.reference}'s, round trip "
              f"{off.round_trip:.6f} s ({off.samples} samples); tick 0 at monotonic "
              f"{self.start_at:.6f} s of this host", flush=True)
        return self.start_at

    def close(self) -> None:
        self.agreement.close()


def sync_report(s: StartSync, w: RealtimeWorker) -> dict[str, Any]:
    """The ``sync`` section of a worker's statistics (see the module docstring)."""
    ag = s.agreement
    st = ag.start
    off = ag.offset
    joined = set(st.agents) if st is not None else set()
    neighbours: dict[str, dict[str, Any]] = {}
    for a in w.agents:
        per: dict[str, Any] = {}
        for j in a.neighbours:
            evs = [e for e in w.liveliness if e["agent"] == j]
            per[str(j)] = {
                "joined_at_start": j in joined or j in s.ids,
                # the first sign of it during the run (a late joiner), the ticks it left at
                # (its token gone: out of the sums) and came back at
                "first_seen_tick": next((e["tick"] for e in evs if e["alive"]), None),
                "left_ticks": [e["tick"] for e in evs if not e["alive"]],
                "back_ticks": [e["tick"] for i, e in enumerate(evs)
                               if e["alive"] and any(not p["alive"] for p in evs[:i])],
            }
        neighbours[str(a.i)] = per
    out: dict[str, Any] = {
        "member": ag.member, "quorum": s.quorum,
        # asked for the start and got one agreed before; came up after tick 0 (first_tick > 0)
        "joined_agreed": ag.joined_agreed, "late": w.first_tick > 0,
        "proposer": None if st is None else st.proposer,
        "agents_at_start": sorted(joined),
        "t0_fleet_clock_s": None if st is None else st.t0,
        "start_at": s.start_at, "first_tick": w.first_tick,
        "fake_clock_offset_s": s.fake_offset,
        "neighbours": neighbours,
    }
    if off is not None:
        out.update(off.as_dict())
    return out

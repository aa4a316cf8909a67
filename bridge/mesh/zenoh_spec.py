"""One spec for every process of a fleet started by hand, checked over Zenoh before tick 0.

Processes started by hand (``fta-hil agent``, one per host or block of agents) each read their
own copy of the fleet's spec. Two copies that differ (one rewritten with another gain, an old
file on one host) would run two different fleets on one mesh; lockstep would even run to the
end. Each process therefore says which spec it runs, as a liveliness token

* ``fta/<fleet>/spec/<digest>/<agents>`` -- ``<digest>`` the caller's fingerprint of the spec
  (a single key chunk: ``fta_hil`` uses the spec's SHA-256 in hex), ``<agents>`` the agents
  the process serves (:func:`bridge.mesh.zenoh_sync.agents_chunk`, ``0-3_7``),

declared *before* its agents' ``alive`` tokens and its start agreement's member token (so a
process that has seen those of another has that process's spec token too: one session's
declarations reach the others in order), and reads everyone else's (a liveliness subscriber
with history, drained by :meth:`SpecGuard.check` in the caller's thread; and
:meth:`SpecGuard.confirm`, a liveliness query answered by the router or the peers, just before
tick 0). A token of another digest, once seen, is a :class:`SpecMismatchError` naming both digests
and the other process's agents, even if it has gone since: the other process may have seen this
one's token first and refused already, and both refuse (whichever of two processes declares its
token later gets the earlier's in the history of its subscriber, declared just before; the
earlier one gets the later's as it comes).
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Sequence
from typing import Any

import zenoh

from bridge.mesh.base import ConfigError, MeshError
from bridge.mesh.zenoh_bus import check_fleet
from bridge.mesh.zenoh_sync import agents_chunk, parse_agents_chunk

__all__ = ["SpecGuard", "SpecMismatchError", "spec_key"]

_DIGEST_RE = re.compile(r"[A-Za-z0-9_-]{1,128}\Z")


def spec_key(fleet: str, digest: str, agents: Sequence[int]) -> str:
    """``fta/<fleet>/spec/<digest>/<agents>``: the token of a process serving ``agents``."""
    return f"fta/{fleet}/spec/{digest}/{agents_chunk(agents)}"


class SpecMismatchError(MeshError):
    """Another process of the fleet runs another spec: ``digest`` (this process's),
    ``other`` (theirs) and ``other_agents`` (the agents that process serves)."""

    def __init__(self, digest: str, other: str, other_agents: tuple[int, ...],
                 agents: tuple[int, ...]) -> None:
        self.digest, self.other, self.other_agents, self.agents = digest, other, other_agents, agents
        super().__init__(f"the process of agents {agents_chunk(other_agents)} runs spec "
                         f"{other}, this process (agents {agents_chunk(agents)}) spec {digest}")


class SpecGuard:
    """This process's spec token and its view of the others' (see the module docstring), on
    ``session`` (the mesh bus's, open); :meth:`close` withdraws both (the session stays open)."""

    def __init__(self, session: zenoh.Session, fleet: str, digest: str,
                 agents: Sequence[int]) -> None:
        self.fleet = check_fleet(fleet)
        if not isinstance(digest, str) or not _DIGEST_RE.match(digest):
            raise ConfigError(f"digest = {digest!r}: allowed: 1-128 characters of [A-Za-z0-9_-] "
                              "(one key chunk)")
        if not agents:
            raise ConfigError("agents = (): a process serves at least one agent")
        self.digest = digest
        self.agents = tuple(sorted(int(a) for a in agents))
        self._session = session
        self._all = f"fta/{fleet}/spec/**"
        #: the other processes' tokens alive: key -> (digest, agents)
        self.others: dict[str, tuple[str, tuple[int, ...]]] = {}
        #: the first token of another digest seen (alive or not since)
        self.mismatch: SpecMismatchError | None = None
        self._declared: list[Any] = []
        try:
            self._sub = session.liveliness().declare_subscriber(self._all, history=True)
            self._declared.append(self._sub)
            self.key = spec_key(fleet, digest, self.agents)
            self._declared.append(session.liveliness().declare_token(self.key))
        except zenoh.ZError as exc:
            self.close()
            raise MeshError(f"cannot declare the spec token on Zenoh: {exc}") from exc

    def _note(self, key: str, present: bool) -> None:
        if key == self.key:
            return  # this process's own token
        parts = key.split("/")
        try:
            if len(parts) != 5:
                raise ValueError(key)
            agents = parse_agents_chunk(parts[4])
        except ValueError:
            return  # not a spec token
        if present:
            self.others[key] = (parts[3], agents)
            if parts[3] != self.digest and self.mismatch is None:
                self.mismatch = SpecMismatchError(self.digest, parts[3], agents, self.agents)
        else:
            self.others.pop(key, None)

    def check(self) -> None:
        """Drain the subscriber; :class:`SpecMismatchError` if a process of another spec has been
        seen (the first one seen, when several were)."""
        while (s := self._sub.try_recv()) is not None:
            self._note(str(s.key_expr), s.kind == zenoh.SampleKind.PUT)
        if self.mismatch is not None:
            raise self.mismatch

    def confirm(self, timeout: float = 1.0) -> None:
        """Ask for every spec token alive now (the router's, or the connected peers', view),
        then :meth:`check`: the last look before tick 0."""
        try:
            for reply in self._session.liveliness().get(self._all, timeout=timeout):
                ok = reply.ok
                if ok is not None:
                    self._note(str(ok.key_expr), True)
        except zenoh.ZError as exc:
            raise MeshError(f"cannot ask {self._all}: {exc}") from exc
        self.check()

    def close(self) -> None:
        """Withdraw the token and the subscriber (idempotent)."""
        for d in reversed(self._declared):
            with contextlib.suppress(zenoh.ZError):  # the session closed already
                d.undeclare()
        self._declared = []

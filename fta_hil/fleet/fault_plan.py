"""Fault injection for real-time fleets: a lossy, slow mesh and agents that die and come back.

``drop`` and ``delay`` act on every directed mesh edge on the receiving side
(:class:`bridge.mesh.faults.FaultyBus`). A delay alone runs in lockstep too: each tick then
waits ``delay`` longer for the states from other processes, and the run still equals the
reference (what ``fta-hil bench hosts`` measures the tick rate against).

A kill is a real crash: the agent runs alone in a worker process, and the launcher SIGKILLs
that process at ``at`` seconds of fleet time (its Zenoh session and sockets die with it, so
neighbours see its liveliness token vanish). While it is down its body keeps the attitude it
had (rates zero). At ``restart`` a new process takes the agent over from that attitude, on the
same ports and mesh keys, and its neighbours accept it as a new incarnation (a new sequence).
Kills need a mesh that spans processes and carries liveliness
(:attr:`bridge.mesh.registry.MeshBackend.kills`: Zenoh): python-can's ``virtual`` bus and the
loopback mesh live inside one process.

Spelled on the command line as ``--fault-drop P``, ``--fault-delay S``,
``--fault-kill K@T[:T2]`` (agent ``K``, 0-based, killed at ``T`` s and restarted at ``T2`` s),
and in a TOML spec as ``fault_drop``, ``fault_delay``, ``fault_kill = ["2@1.0:2.0"]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from bridge.mesh.registry import MESH_BACKENDS, mesh_names, one_of
from fta_hil.core.graphs import Graph
from fta_hil.errors import ConfigError

__all__ = ["Faults", "Kill", "remaining_components"]


@dataclass(frozen=True)
class Kill:
    """Agent ``agent`` dies at ``at`` s of fleet time and, unless ``restart`` is None, comes
    back at ``restart`` s."""

    agent: int
    at: float
    restart: float | None = None

    @classmethod
    def parse(cls, text: str) -> Kill:
        """``"K@T"`` or ``"K@T:T2"``."""
        field = "--fault-kill"
        k, sep, rest = str(text).partition("@")
        t1, _, t2 = rest.partition(":")
        try:
            if not sep:
                raise ValueError
            kill = cls(int(k), float(t1), float(t2) if t2 else None)
        except ValueError:
            raise ConfigError(field, text, "AGENT@T or AGENT@T:T_RESTART (e.g. 2@1.0:2.5)") from None
        return kill

    def __str__(self) -> str:
        return f"{self.agent}@{self.at:g}" + ("" if self.restart is None else f":{self.restart:g}")


@dataclass(frozen=True)
class Faults:
    """What goes wrong in a fleet run (see the module docstring)."""

    drop: float = 0.0
    delay: float = 0.0
    seed: int = 0
    kills: tuple[Kill, ...] = ()

    @property
    def active(self) -> bool:
        return self.drop > 0.0 or self.delay > 0.0 or bool(self.kills)

    @property
    def lossy(self) -> bool:
        return self.drop > 0.0 or self.delay > 0.0

    def keeps_reference(self, mode: str) -> bool:
        """Whether a run with these faults still equals the in-process reference: none, or a
        lockstep run with only a delay (each tick waits for its states, however late: the
        same states, later; :meth:`bridge.mesh.faults.FaultyBus.wait_many`)."""
        return not self.active or (mode == "lockstep" and self.drop == 0.0 and not self.kills)

    def to_dict(self) -> dict[str, Any]:
        return {"drop": self.drop, "delay": self.delay, "seed": self.seed,
                "kills": [[k.agent, k.at, k.restart] for k in self.kills]}

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> Faults:
        if not d:
            return cls()
        unknown = set(d) - {"drop", "delay", "seed", "kills"}
        if unknown:
            raise ConfigError("faults", sorted(unknown)[0], "drop, delay, seed, kills")
        kills = tuple(Kill(int(a), float(t), None if r is None else float(r))
                      for a, t, r in d.get("kills", []))
        return cls(float(d.get("drop", 0.0)), float(d.get("delay", 0.0)), int(d.get("seed", 0)),
                   kills)

    def check(self, *, n: int, duration: float, mode: str, transport: str) -> None:
        """Refuse what cannot run, naming the field, the value and what is allowed."""
        if not (math.isfinite(self.drop) and 0.0 <= self.drop < 1.0):
            raise ConfigError("--fault-drop", self.drop, "a probability in [0, 1)")
        if not (math.isfinite(self.delay) and 0.0 <= self.delay <= 10.0):
            raise ConfigError("--fault-delay", self.delay, "seconds in [0, 10]")
        if (self.drop > 0.0 or self.kills) and mode != "realtime":
            raise ConfigError("--mode", mode, "realtime when states are lost or agents killed "
                              "(lockstep waits for every neighbour's state of every tick: a lost "
                              "one stalls it; --fault-delay alone runs in lockstep too)")
        seen: set[int] = set()
        for k in self.kills:
            if not 0 <= k.agent < n:
                raise ConfigError("--fault-kill", str(k), f"an agent in 0 .. {n - 1}")
            if k.agent in seen:
                raise ConfigError("--fault-kill", str(k), "one kill per agent")
            seen.add(k.agent)
            if not (math.isfinite(k.at) and 0.0 < k.at < duration):
                raise ConfigError("--fault-kill", str(k), f"a kill time in (0, {duration:g}) s")
            if k.restart is not None and not (math.isfinite(k.restart)
                                              and k.at < k.restart < duration):
                raise ConfigError("--fault-kill", str(k),
                                  f"a restart time in ({k.at:g}, {duration:g}) s")
        mesh = MESH_BACKENDS.get(transport)
        if self.kills and (mesh is None or not mesh.kills):
            in_process = " and ".join(mesh_names(lambda b: not b.spans_processes))
            raise ConfigError("--transport", transport,
                              f"{one_of(mesh_names(lambda b: b.kills))} when agents are killed",
                              f"a kill stops a process; the {in_process} meshes are in-process")
        if len(seen) >= n:
            raise ConfigError("--fault-kill", ",".join(map(str, self.kills)),
                              "at most n - 1 agents killed")


def remaining_components(g: Graph, dead: set[int]) -> list[list[int]]:
    """Connected components of ``g`` without the agents ``dead`` (sorted lists)."""
    A = g.csr
    alive = [i for i in range(g.n) if i not in dead]
    seen: set[int] = set()
    comps: list[list[int]] = []
    for s in alive:
        if s in seen:
            continue
        comp = []
        stack = [s]
        seen.add(s)
        while stack:
            i = stack.pop()
            comp.append(i)
            for j in A.indices[A.indptr[i]:A.indptr[i + 1]]:
                jj = int(j)
                if jj not in dead and jj not in seen:
                    seen.add(jj)
                    stack.append(jj)
        comps.append(sorted(comp))
    return comps

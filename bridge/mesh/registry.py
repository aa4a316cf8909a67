"""The mesh backends by name: one table that the CLI, the fleet spec, the launcher, the worker
process, the fault plan and the reference's wire model read (in the manner of python-can's
``BACKENDS`` table).

Each entry (:class:`MeshBackend`) says how a worker process opens the backend's bus (a lazy
factory: ``"module:function"``, imported on first use, because the Zenoh and CAN modules load
their transports), what the wire does to a state (its :class:`~bridge.mesh.base.Codec`, the
object the reference applies), whether one medium spans worker processes (else one worker
holds every agent), whether neighbours see a process die (liveliness; killing an agent needs
both), and what it needs of the launcher (an endpoint per worker; a router it can serve).

Adding a backend: one module with ``open_bus(site: MeshSite) -> NeighbourBus``, one entry in
:data:`MESH_BACKENDS`, and a harness in the contract tests (``tests/bridge/mesh/test_mesh.py``
runs its whole suite against every entry and fails for an entry without a harness).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import cast

from bridge.mesh.base import EXACT, INT16, Codec, ConfigError, NeighbourBus

__all__ = ["MESH_BACKENDS", "MeshBackend", "MeshSite", "mesh_backend", "mesh_names", "one_of"]


@dataclass(frozen=True)
class MeshSite:
    """What a worker process knows when it opens its bus; a factory takes what it needs.

    fleet
        The fleet's name (Zenoh key chunk, CAN virtual channel ``fta-<fleet>``).
    agents
        The agents this process serves.
    dt
        The control period, s (a real-time CAN bus heartbeats every period).
    realtime
        Real-time loops (prefer the newest state: a congested link drops) or lockstep (never
        lose a state: it would stall the fleet).
    router
        Endpoint ``tcp/HOST:PORT`` of a router to join as a client, or None.
    listen
        ``HOST:PORT`` to listen on as a peer, or None.
    connect
        ``HOST:PORT`` of the peers (other workers) to connect to.
    """

    fleet: str
    agents: tuple[int, ...] = ()
    dt: float = 0.01
    realtime: bool = False
    router: str | None = None
    listen: str | None = None
    connect: tuple[str, ...] = ()


def _resolve(path: str) -> object:
    module, _, name = path.partition(":")
    return getattr(importlib.import_module(module), name)


@dataclass(frozen=True)
class MeshBackend:
    """One mesh backend (see the module docstring).

    name
        The value of ``--transport`` and of a spec's ``transport``.
    medium
        What carries the states, in a few words (help texts, messages).
    factory
        ``"module:function"``: ``function(site: MeshSite) -> NeighbourBus``, imported on first
        use.
    codec
        What the wire does to a state: :data:`~bridge.mesh.base.EXACT` or
        :data:`~bridge.mesh.base.INT16` (the bus's own ``codec``; the contract tests check it).
    spans_processes
        One medium joins the buses of several worker processes (else: one worker process).
    liveliness
        A neighbour sees an agent's bus go (closed, or its process dead).
    endpoints
        Each worker needs an endpoint: a router's (``MeshSite.router``) or one to listen on
        (``MeshSite.listen``, connecting to the workers of its neighbours).
    router
        ``"module:function"``: ``function(listen: str)``, a context manager that serves a
        router in the launcher for workers that join it as clients; None: none.
    """

    name: str
    medium: str
    factory: str
    codec: Codec
    spans_processes: bool
    liveliness: bool
    endpoints: bool = False
    router: str | None = None

    @property
    def kills(self) -> bool:
        """Whether an agent's process can be killed and its neighbours notice (fault plans)."""
        return self.spans_processes and self.liveliness

    def load(self) -> None:
        """Import the backend's module now (a restarted agent loads it before its join time)."""
        _resolve(self.factory)

    def open(self, site: MeshSite) -> NeighbourBus:
        """The bus of one worker process, as ``site`` describes it."""
        fn = cast(Callable[[MeshSite], NeighbourBus], _resolve(self.factory))
        return fn(site)

    def serve_router(self, listen: str) -> AbstractContextManager[object]:
        """A router for the workers, listening on ``listen`` (``tcp/HOST:PORT``), while the
        ``with`` block runs."""
        if self.router is None:
            raise ConfigError(f"transport = {self.name!r} has no router; allowed: "
                              f"{' | '.join(b.name for b in MESH_BACKENDS.values() if b.router)}")
        fn = cast(Callable[[str], AbstractContextManager[object]], _resolve(self.router))
        return fn(listen)


#: Every mesh backend by name, in the order help texts list them.
MESH_BACKENDS: dict[str, MeshBackend] = {b.name: b for b in (
    MeshBackend("loopback", "in-process loopback", "bridge.mesh.loopback:open_bus", EXACT,
                spans_processes=False, liveliness=True),
    MeshBackend("zenoh", "Zenoh over tcp/127.0.0.1", "bridge.mesh.zenoh_bus:open_bus", EXACT,
                spans_processes=True, liveliness=True, endpoints=True,
                router="bridge.mesh.zenoh_bus:run_router"),
    # python-can's virtual bus lives in one process (socketcan would span them: not wired here)
    MeshBackend("can", "python-can's virtual bus", "bridge.mesh.can_bus:open_bus", INT16,
                spans_processes=False, liveliness=True),
)}


def mesh_names(where: Callable[[MeshBackend], bool] | None = None) -> tuple[str, ...]:
    """The backends' names (those for which ``where`` holds), in table order."""
    return tuple(n for n, b in MESH_BACKENDS.items() if where is None or where(b))


def one_of(names: Iterable[str]) -> str:
    """``"a | b | c"``: the allowed values in a message."""
    return " | ".join(names)


def mesh_backend(name: object, field: str = "transport") -> MeshBackend:
    """The backend called ``name``; else :class:`~bridge.mesh.base.ConfigError` naming
    ``field``, the value and the allowed names."""
    b = MESH_BACKENDS.get(name) if isinstance(name, str) else None
    if b is None:
        raise ConfigError(f"{field} = {name!r} is not allowed; allowed: {one_of(MESH_BACKENDS)}")
    return b

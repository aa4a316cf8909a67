"""Neighbour mesh of the fleet: one small interface, three backends, one registry, one contract
test.

* :mod:`bridge.mesh.base` -- :class:`NeighbourBus`, :class:`StateMsg`, the codecs;
* :mod:`bridge.mesh.registry` -- :data:`MESH_BACKENDS`: every backend by name (its factory,
  codec, whether it spans processes, carries liveliness, needs endpoints), read by the CLI,
  the fleet spec, the launcher, the worker and the reference's wire model;
* :mod:`bridge.mesh.loopback` -- in-process reference (:class:`LoopbackHub`, :class:`LoopbackBus`);
* :mod:`bridge.mesh.zenoh_bus` -- Zenoh peers or clients of a router (``ZenohBus``);
* :mod:`bridge.mesh.can_bus` -- CAN through python-can (``CanBus``);
* :mod:`fta_hil.bench.mesh` -- latency and throughput figures (``bench_mesh``).

The Zenoh and CAN modules are imported on demand (they load their transports): the registry
names them by import path.
"""

from bridge.mesh.base import (
    EXACT,
    INT16,
    Codec,
    ConfigError,
    ExactCodec,
    Int16Codec,
    MeshError,
    NeighbourBus,
    StateMsg,
    check_x,
)
from bridge.mesh.loopback import LoopbackBus, LoopbackHub
from bridge.mesh.registry import MESH_BACKENDS, MeshBackend, MeshSite, mesh_backend, mesh_names

__all__ = [
    "EXACT",
    "INT16",
    "MESH_BACKENDS",
    "Codec",
    "ConfigError",
    "ExactCodec",
    "Int16Codec",
    "LoopbackBus",
    "LoopbackHub",
    "MeshBackend",
    "MeshError",
    "MeshSite",
    "NeighbourBus",
    "StateMsg",
    "check_x",
    "mesh_backend",
    "mesh_names",
]

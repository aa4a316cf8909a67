"""Neighbour mesh of the fleet: one small interface, three backends, one contract test.

* :mod:`bridge.mesh.base` -- :class:`NeighbourBus`, :class:`StateMsg`, the codecs;
* :mod:`bridge.mesh.loopback` -- in-process reference (:class:`LoopbackHub`, :class:`LoopbackBus`);
* :mod:`bridge.mesh.zenoh_bus` -- Zenoh peers or clients of a router (``ZenohBus``);
* :mod:`bridge.mesh.can_bus` -- CAN through python-can (``CanBus``);
* :mod:`fta_hil.bench.mesh` -- latency and throughput figures (``bench_mesh``).

The Zenoh and CAN modules are imported on demand (they load their transports).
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

__all__ = [
    "EXACT",
    "INT16",
    "Codec",
    "ConfigError",
    "ExactCodec",
    "Int16Codec",
    "LoopbackBus",
    "LoopbackHub",
    "MeshError",
    "NeighbourBus",
    "StateMsg",
    "check_x",
]

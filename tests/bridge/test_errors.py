"""One exception tree: the bridge's :class:`bridge.errors.ConfigError` is the only class of
that meaning in the bridge (the mesh re-exports it), and fta-hil's subclasses it."""

from __future__ import annotations

import pytest

import bridge.errors
import bridge.mesh
import fta_hil.errors
from bridge.mavlink.signing import SigningKeyError, parse_key
from bridge.mesh.faults import FaultyBus
from bridge.mesh.loopback import LoopbackBus, LoopbackHub


def test_the_mesh_raises_the_bridge_config_error() -> None:
    assert bridge.mesh.ConfigError is bridge.errors.ConfigError
    assert not issubclass(bridge.errors.ConfigError, bridge.mesh.MeshError)  # bad input, not a failure
    assert issubclass(bridge.mesh.MeshError, bridge.errors.BridgeError)
    inner = LoopbackBus(LoopbackHub())
    try:
        with pytest.raises(bridge.errors.ConfigError, match=r"^faults\.drop = 1\.0; allowed: "):
            FaultyBus(inner, drop=1.0, delay=0.0)
    finally:
        inner.close()


def _bad_key() -> None:
    parse_key(b"short", source="k.key")


def _bad_graph() -> None:
    raise fta_hil.errors.GraphError("graph", 1, "x")


def test_one_except_catches_the_bad_input_of_both_packages() -> None:
    caught: list[str] = []
    for raise_it in (_bad_key, _bad_graph):
        try:
            raise_it()
        except bridge.errors.ConfigError as e:
            caught.append(str(e))
    assert len(caught) == 2
    assert caught[0].startswith("k.key: ") and issubclass(SigningKeyError, ValueError)
    # fta-hil's message is its own (field, value, allowed), unchanged by the new base
    assert caught[1] == "graph = 1 is not allowed; allowed: x"
    assert issubclass(fta_hil.errors.ConfigError, fta_hil.errors.FtaHilError)
    assert issubclass(fta_hil.errors.ConfigError, ValueError)

"""A router that connects to other routers (``fta-hil router --connect``, ``run_router(...,
connect=...)``): what reaches the Zenoh configuration, and what is refused, without opening a
socket (the configuration is captured on its way to ``zenoh.open``). That two routers connected
this way really route between their clients is what ``bench hosts`` runs
(``tests/fta_hil/bench/test_bench_hosts.py``: the processes on the second router see their
neighbours on the first, and the run equals the reference)."""

from __future__ import annotations

import json
from typing import Any

import pytest

from bridge.mesh import zenoh_bus
from bridge.mesh.base import ConfigError as MeshConfigError
from fta_hil.errors import FtaHilError


class _CapturedError(Exception):
    def __init__(self, cfg: Any) -> None:
        super().__init__("captured")
        self.cfg = cfg


@pytest.fixture(autouse=True)
def no_session(monkeypatch: pytest.MonkeyPatch) -> None:
    def capture(cfg: Any, what: str) -> Any:
        raise _CapturedError(cfg)

    monkeypatch.setattr(zenoh_bus, "_open_session", capture)


def _json(cfg: Any, key: str) -> Any:
    return json.loads(cfg.get_json(key))


def _router_cli(*argv: str) -> Any:
    from fta_hil.cli import build_parser
    from fta_hil.cli.router import run

    parser = build_parser()
    return run(parser.parse_args(["router", *argv]), parser)


def test_connect_reaches_the_router_config() -> None:
    with pytest.raises(_CapturedError) as got, zenoh_bus.run_router(
            "tcp/127.0.0.1:17447", connect=["tcp/127.0.0.1:17448", "tcp/192.0.2.10:7447"]):
        pass
    cfg = got.value.cfg
    assert _json(cfg, "mode") == "router"
    assert _json(cfg, "listen/endpoints") == ["tcp/127.0.0.1:17447"]
    assert _json(cfg, "connect/endpoints") == ["tcp/127.0.0.1:17448", "tcp/192.0.2.10:7447"]
    assert _json(cfg, "scouting/multicast/enabled") is False
    assert _json(cfg, "scouting/gossip/enabled") is False
    with pytest.raises(_CapturedError) as got, zenoh_bus.run_router("tcp/127.0.0.1:17447"):
        pass
    assert _json(got.value.cfg, "connect/endpoints") == []  # none unless named


def test_router_command_passes_connect_and_announces_what_leaves(capsys: pytest.CaptureFixture[str]
                                                                 ) -> None:
    with pytest.raises(_CapturedError) as got:
        _router_cli("--listen", "tcp/127.0.0.1:17447", "--connect", "tcp/192.0.2.10:7447")
    assert _json(got.value.cfg, "connect/endpoints") == ["tcp/192.0.2.10:7447"]
    assert "--connect tcp/192.0.2.10:7447 is not loopback" in capsys.readouterr().out


@pytest.mark.parametrize(("connect", "match"), [
    ("tcp/224.0.0.1:7447", r"--connect\[0\] = 'tcp/224.0.0.1:7447': 224.0.0.1 is a multicast"),
    ("tcp/127.0.0.1:99999", r"--connect\[0\] = 'tcp/127.0.0.1:99999'.*port 99999"),
    ("tcp/127.0.0.1:17447", r"--connect = 'tcp/127.0.0.1:17447'; allowed: another router"),
])
def test_router_command_refuses_bad_connect(connect: str, match: str) -> None:
    with pytest.raises(FtaHilError, match=match):
        _router_cli("--listen", "tcp/127.0.0.1:17447", "--connect", connect)


def test_run_router_refuses_connecting_to_itself_and_multicast() -> None:
    with pytest.raises(MeshConfigError, match=r"connect = 'tcp/127.0.0.1:17447': allowed: another"), \
            zenoh_bus.run_router("tcp/127.0.0.1:17447", connect="tcp/127.0.0.1:17447"):
        pass
    with pytest.raises(MeshConfigError, match=r"connect\[0\]"), \
            zenoh_bus.run_router("tcp/127.0.0.1:17447", connect="tcp/[ff02::1]:7447"):
        pass

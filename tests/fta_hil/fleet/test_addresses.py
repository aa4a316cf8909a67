"""Explicit addresses (issue 15): an address the user names reaches the Zenoh configuration and
the UDP layer as given, defaults stay on loopback, and multicast, broadcast, the unspecified
address, malformed text and ports out of range are refused by field and value. Nothing here
opens a socket to another address: Zenoh configurations are captured on their way to
``zenoh.open`` (which is never called), UDP endpoints are constructed and never bound, and
``socket.socket`` is made to fail where a refusal must come first. Documentation addresses
only (192.0.2.0/24, 2001:db8::/32).

And the parts of a distributed run (``fta-hil join``), from part files written here."""

from __future__ import annotations

import argparse
import json
import re
import socket
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bridge.mesh import zenoh_bus
from bridge.net import Endpoint, UdpLink, check_host
from fta_hil.core.scenarios import build_scenario
from fta_hil.errors import ConfigError, FtaHilError
from fta_hil.fleet.spec import FleetSpec, PortPlan, spec_from_scenario

MULTICAST_OR_BROADCAST = ["224.0.0.1", "239.255.255.250", "ff02::1", "ff05::fb",
                          "255.255.255.255"]


class _CapturedError(Exception):
    """Raised instead of opening a Zenoh session: the configuration it would have opened."""

    def __init__(self, cfg: Any) -> None:
        super().__init__("captured")
        self.cfg = cfg


@pytest.fixture
def no_session(monkeypatch: pytest.MonkeyPatch) -> None:
    def capture(cfg: Any, what: str) -> Any:
        raise _CapturedError(cfg)

    monkeypatch.setattr(zenoh_bus, "_open_session", capture)


def _spec(transport: str = "zenoh") -> FleetSpec:
    sc = build_scenario("paper-global", dt=0.01)
    return spec_from_scenario(sc, duration=0.1, dt=0.01, transport=transport)


def _json(cfg: Any, key: str) -> Any:
    return json.loads(cfg.get_json(key))


def _agent_config(argv: list[str]) -> Any:
    """The Zenoh configuration ``fta-hil agent ARGV`` opens (captured, never opened), through
    the command's own path: its options, the worker's, the worker's bus."""
    from fta_hil.cli import build_parser
    from fta_hil.cli.agent import _mesh_args
    from fta_hil.fleet.process import _open_bus, _parser

    a = build_parser().parse_args(["agent", "--spec", "s.json", "--agents", "0", *argv])
    mesh, _ = _mesh_args(a)
    w = _parser().parse_args(["--spec", "s.json", "--agents", "0", "--result", "r.npz", *mesh])
    with pytest.raises(_CapturedError) as got:
        _open_bus(_spec(), [0], w)
    return got.value.cfg


def _no_multicast(cfg: Any) -> None:
    assert _json(cfg, "scouting/multicast/enabled") is False
    assert _json(cfg, "scouting/gossip/enabled") is False


@pytest.mark.usefixtures("no_session")
def test_explicit_router_listen_and_connect_reach_the_zenoh_config() -> None:
    cfg = _agent_config(["--router", "tcp/192.0.2.10:7447"])
    assert _json(cfg, "mode") == "client"
    assert _json(cfg, "connect/endpoints") == ["tcp/192.0.2.10:7447"]
    assert _json(cfg, "listen/endpoints") == []  # not Zenoh's default (every interface)
    _no_multicast(cfg)
    cfg = _agent_config(["--listen", "tcp/[2001:db8::1]:7447", "--connect", "tcp/192.0.2.10:7448",
                         "--connect", "tcp/[2001:db8::2]:7449"])
    assert _json(cfg, "mode") == "peer"
    assert _json(cfg, "listen/endpoints") == ["tcp/[2001:db8::1]:7447"]
    assert _json(cfg, "connect/endpoints") == ["tcp/192.0.2.10:7448", "tcp/[2001:db8::2]:7449"]
    _no_multicast(cfg)
    with pytest.raises(_CapturedError) as got, zenoh_bus.run_router("tcp/192.0.2.10:7447"):
        pass
    assert _json(got.value.cfg, "mode") == "router"
    assert _json(got.value.cfg, "listen/endpoints") == ["tcp/192.0.2.10:7447"]
    _no_multicast(got.value.cfg)


def test_agent_records_and_announces_what_is_not_loopback() -> None:
    from fta_hil.fleet.network import network_section, notes
    from fta_hil.fleet.process import _parser, _part_info

    w = _parser().parse_args(["--spec", "s.json", "--agents", "0", "--result", "r.npz",
                              "--zenoh-listen", "127.0.0.1:7000", "--zenoh-connect",
                              "[2001:db8::1]:7447,127.0.0.1:7001"])
    spec = _spec()
    info = _part_info(spec, w)
    assert info["spec_sha256"] == spec.digest() and len(info["spec_sha256"]) == 64
    assert info["network"] == {"loopback_only": False, "multicast_scouting": False,
                               "non_loopback": [{"field": "--connect",
                                                 "address": "tcp/[2001:db8::1]:7447"}]}
    assert notes(info["network"]) == ["note: --connect tcp/[2001:db8::1]:7447 is not loopback: "
                                      "this run leaves the machine"]
    assert network_section([("--router", "tcp/127.0.0.1:7447"), ("--gcs-host", "::1")]) == {
        "loopback_only": True, "non_loopback": [], "multicast_scouting": False}


def test_agent_takes_a_router_or_a_peer_endpoint() -> None:
    from fta_hil.cli import build_parser
    from fta_hil.cli.agent import _mesh_args

    def mesh(*argv: str) -> list[str]:
        a = build_parser().parse_args(["agent", "--spec", "s", "--agents", "0", *argv])
        return _mesh_args(a)[0]

    with pytest.raises(ConfigError, match=r"--router/--listen = None .* exactly one"):
        mesh()
    with pytest.raises(ConfigError, match="exactly one"):
        mesh("--router", "tcp/127.0.0.1:1", "--listen", "tcp/127.0.0.1:2")
    with pytest.raises(ConfigError, match=r"--connect .* none with --router"):
        mesh("--router", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2")
    with pytest.raises(FtaHilError, match=r"--listen = 'tcp/\[::\]:7447': :: is the unspecified"):
        mesh("--listen", "tcp/[::]:7447")
    assert mesh("--listen", "tcp/192.0.2.10:7447", "--connect", "tcp/[2001:db8::1]:7") == [
        "--zenoh-listen", "192.0.2.10:7447", "--zenoh-connect", "[2001:db8::1]:7"]


def test_udp_endpoint_for_an_explicit_address(monkeypatch: pytest.MonkeyPatch) -> None:
    ep = Endpoint.parse("192.0.2.10:14550", field="--gcs")
    assert (ep.host, ep.port, ep.family, ep.is_loopback) == ("192.0.2.10", 14550,
                                                             socket.AF_INET, False)
    v6 = Endpoint.parse("[2001:db8::1]:14550")
    assert (v6.host, v6.family, str(v6)) == ("2001:db8::1", socket.AF_INET6, "[2001:db8::1]:14550")
    # the vehicles of a fleet whose ground station is on another host: offboard links stay on
    # loopback; the ground-station link sends there from a socket on every interface
    plan = PortPlan(gcs_host="192.0.2.20")
    v = plan.vehicle(3)
    assert v.gcs_remote == Endpoint("192.0.2.20", 14550)
    assert v.gcs_local == Endpoint("0.0.0.0", 18573)
    assert v.offboard_local.is_loopback and v.offboard_remote.is_loopback
    v6p = PortPlan(gcs_host="2001:db8::1").vehicle(0)
    assert (v6p.gcs_local.host, v6p.gcs_remote.host) == ("::", "2001:db8::1")
    assert FleetSpec.from_json(spec_from_scenario(build_scenario("paper-global"), duration=0.1,
                                                  ports=plan).to_json()).ports == plan

    def no_socket(*a: object, **k: object) -> None:
        raise AssertionError("a socket was opened")

    monkeypatch.setattr("bridge.net.socket.socket", no_socket)
    with pytest.raises(ValueError, match=r"remote = 0\.0\.0\.0:14550: the unspecified address"):
        UdpLink(Endpoint("127.0.0.1", 0), Endpoint("0.0.0.0", 14550))  # refused before a socket
    with pytest.raises(ValueError, match="different IP families"):
        UdpLink(Endpoint("127.0.0.1", 0), v6)


def test_defaults_never_leave_loopback() -> None:
    from fta_hil.cli import build_parser, subparser
    from fta_hil.fleet.network import fleet_endpoints, network_section

    parser = build_parser()
    assert subparser(parser, "router").get_default("listen") == "tcp/127.0.0.1:7447"
    assert subparser(parser, "fleet").get_default("gcs_host") == "127.0.0.1"
    for plan in (PortPlan(), PortPlan.for_fleet(3), PortPlan.for_fleet(300)):
        for i in (0, 2, 299):
            v = plan.vehicle(i)
            assert all(e.is_loopback for e in (v.offboard_local, v.offboard_remote, v.gcs_local,
                                                v.gcs_remote)), (plan, i)
    assert network_section(fleet_endpoints(_spec()))["loopback_only"] is True
    assert zenoh_bus.is_loopback_endpoint(zenoh_bus.endpoint(7447))
    assert not zenoh_bus.is_loopback_endpoint("tcp/192.0.2.10:7447")


@pytest.mark.parametrize("addr", MULTICAST_OR_BROADCAST)
def test_multicast_and_broadcast_are_always_refused(addr: str) -> None:
    from fta_hil.cli.args import host_arg

    what = "broadcast" if addr == "255.255.255.255" else "multicast"
    ep = f"tcp/[{addr}]:7447" if ":" in addr else f"tcp/{addr}:7447"
    udp = f"[{addr}]:14550" if ":" in addr else f"{addr}:14550"
    with pytest.raises(ValueError, match=f"host = '{addr}' is .*{what}"):
        Endpoint(addr, 14550)
    with pytest.raises(ValueError, match=rf"--gcs = '{re.escape(udp)}': '{addr}' is .*{what}"):
        Endpoint.parse(udp, field="--gcs")
    with pytest.raises(ValueError, match=rf"--router = '{re.escape(ep)}': .*{what}"):
        zenoh_bus.check_endpoint(ep, "--router")
    with pytest.raises(ConfigError, match=f"ports.gcs_host = '{addr}' is not allowed.*{what}"):
        PortPlan(gcs_host=addr)
    with pytest.raises(argparse.ArgumentTypeError, match=f"--gcs-host = '{addr}' is .*{what}"):
        host_arg("--gcs-host")(addr)
    with pytest.raises(ValueError, match=f"connect.*{what}"):
        zenoh_bus.ZenohConfig(mode="client", connect=(ep,))


@pytest.mark.parametrize(("text", "match"), [
    ("192.0.2.10", "allowed: HOST:PORT"), ("192.0.2.10:0", "port 0; allowed: HOST:PORT"),
    ("192.0.2.10:65536", "port 65536"), ("gcs.example:14550", "not an IP address"),
    ("0.0.0.0:14550", "unspecified"), ("[::]:14550", "unspecified"),
    ("[192.0.2.1]:5", "not bracketed as it should be"), ("2001:db8::1:5", "not bracketed"),
])
def test_malformed_udp_addresses_name_the_field(text: str, match: str) -> None:
    with pytest.raises(ValueError, match=f"--gcs = '{re.escape(text)}'.*{match}"):
        Endpoint.parse(text, field="--gcs")
    assert check_host("f", "localhost") == "127.0.0.1"


# ------------------------------------------------------------------------- parts and join


def _write_part(path: Path, spec: FleetSpec, agents: list[int], q: np.ndarray, **stats: Any
                ) -> Path:
    st = {"agents": agents, "setup_s": 0.1, "run_s": 0.5, "ticks_done": spec.steps,
          "spec_sha256": spec.digest(), "host": "h", "network": {"non_loopback": []}, **stats}
    np.savez(path, q=q[:, agents], omega=np.zeros((spec.steps, len(agents), 3)),
             stats=json.dumps(st), spec=spec.to_json())
    return path


def test_join_merges_parts_and_refuses_what_does_not_fit(tmp_path: Path) -> None:
    from fta_hil.fleet.launch import reference_for
    from fta_hil.fleet.parts import join_parts, load_part, part_rows

    spec = _spec()
    ref = reference_for(spec)
    a, b = tmp_path / "hostA", tmp_path / "hostB"
    a.mkdir()
    b.mkdir()
    _write_part(a / "agents0-1.npz", spec, [0, 1], ref)
    _write_part(b / "agents2-2.npz", spec, [2], ref, network={"non_loopback": [
        {"field": "--router", "address": "tcp/192.0.2.10:7447"}]})
    res = join_parts([a, b / "agents2-2.npz"], tmp_path / "joined")
    s = res.summary
    assert s["equal_to_reference"] is True and s["max_abs_diff_to_reference"] == 0.0
    assert s["workers"] == 2 and [p["agents"] for p in s["parts"]] == [[0, 1], [2]]
    assert s["network"]["non_loopback"] == [{"field": "--router", "address": "tcp/192.0.2.10:7447"}]
    assert np.array_equal(np.load(tmp_path / "joined" / "trajectory.npz")["q"], ref)
    assert json.loads((tmp_path / "joined" / "summary.json").read_text())["final_disagreement"] \
        == s["final_disagreement"]
    rows = dict(part_rows(load_part(b / "agents2-2.npz")))
    assert rows["equals reference"].startswith("True (max |diff| 0;")
    assert rows["ticks"] == f"{spec.steps} of {spec.steps}"
    wrong = ref.copy()
    wrong[-1, 2, 0] += 1e-9
    _write_part(tmp_path / "agents2-2.npz", spec, [2], wrong)
    assert dict(part_rows(load_part(tmp_path / "agents2-2.npz")))["equals reference"].startswith(
        "False")

    other = FleetSpec.from_json(spec.to_json().replace('"steps": 10', '"steps": 11'))
    _write_part(tmp_path / "agents2-2.npz", other, [2], reference_for(other))
    with pytest.raises(ConfigError, match=r"part = '.*agents2-2.npz' .*agents 2 ran a different "
                                          r"spec"):
        join_parts([a, tmp_path / "agents2-2.npz"], tmp_path / "j")
    with pytest.raises(ConfigError, match=r"parts = .*agents 2 are in none"):
        join_parts([a], tmp_path / "j")
    _write_part(tmp_path / "agents1-2.npz", spec, [1, 2], ref)
    with pytest.raises(ConfigError, match=r"agents1-2.npz.*agent 1 is in .*agents0-1.npz too"):
        join_parts([a, tmp_path / "agents1-2.npz"], tmp_path / "j")
    _write_part(b / "agents2-2.npz", spec, [2], ref, ticks_done=4, error="no state of agent 1")
    with pytest.raises(ConfigError, match=r"agents 2 stopped at tick 4 of 10: no state of agent 1"):
        join_parts([a, b], tmp_path / "j")
    (tmp_path / "junk.npz").write_bytes(b"not a part")
    with pytest.raises(ConfigError, match=r"part = '.*junk.npz' is not allowed; allowed: an "
                                          r"agentsA-B.npz"):
        join_parts([tmp_path / "junk.npz"], tmp_path / "j")


def test_fleet_gcs_host_from_the_command_line_and_toml(tmp_path: Path) -> None:
    """``--gcs-host`` and TOML ``gcs_host`` reach the spec's port plan and the vehicles' UDP
    endpoints (constructed, not bound), and the run says it leaves the machine."""
    from fta_hil.cli import build_parser
    from fta_hil.cli.fleet import fleet_spec_from_args, reparse
    from fta_hil.fleet.network import fleet_endpoints, network_section, notes

    parser = build_parser()
    argv = ["fleet", "--gcs-host", "2001:db8::20", "--gcs-port", "14560"]
    spec, _ = fleet_spec_from_args(parser.parse_args(argv))
    assert spec.ports.gcs_host == "2001:db8::20"
    assert spec.ports.vehicle(1).gcs_remote == Endpoint("2001:db8::20", 14560)
    assert notes(network_section(fleet_endpoints(spec))) == [
        "note: --gcs-host 2001:db8::20 is not loopback: this run leaves the machine"]
    toml = tmp_path / "fleet.toml"
    toml.write_text('[fleet]\ngcs_host = "192.0.2.20"\n')
    argv = ["fleet", "--spec", str(toml)]
    spec, _ = fleet_spec_from_args(reparse(parser, argv, parser.parse_args(argv)))
    assert spec.ports.gcs_host == "192.0.2.20"
    assert FleetSpec.from_json(spec.to_json()).ports.vehicle(0).gcs_remote.host == "192.0.2.20"
    spec, _ = fleet_spec_from_args(build_parser().parse_args(["fleet"]))  # (reparse set defaults)
    assert network_section(fleet_endpoints(spec))["loopback_only"] is True
    toml.write_text('[fleet]\ngcs_host = "239.1.1.1"\n')
    with pytest.raises(ConfigError, match=r"--spec key 'gcs_host' = '239\.1\.1\.1' is not allowed"
                                          r".*multicast"):
        reparse(parser, argv, parser.parse_args(argv))

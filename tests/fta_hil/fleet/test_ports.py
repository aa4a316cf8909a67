"""Ports in use: the launcher (and `fta-hil agent`, `fta-hil router`) refuse a run whose port
another socket holds before any process starts, naming the option, which port it is and the
port; each port probed with the protocol it is used with."""

from __future__ import annotations

import socket
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path

import pytest

from fta_hil.errors import ConfigError
from fta_hil.fleet.network import PortUse, check_ports_free, fleet_ports
from fta_hil.fleet.spec import PortPlan
from tests.helpers import FTA_HIL, ROOT, free_fleet_ports, free_tcp_port, free_udp_port


@contextmanager
def held(kind: str, port: int) -> Iterator[socket.socket]:
    """A socket holding ``127.0.0.1:port``: a bound UDP socket, or a listening TCP one."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM if kind == "udp" else socket.SOCK_STREAM)
    try:
        s.bind(("127.0.0.1", port))
        if kind == "tcp":
            s.listen()
        yield s
    finally:
        s.close()


def fta(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*FTA_HIL, *args], cwd=cwd, capture_output=True, text=True,
                          timeout=120, check=False)


def test_each_protocol_is_probed_as_it_is_used() -> None:
    from bridge.net import port_in_use

    u = free_udp_port()
    assert port_in_use("127.0.0.1", u, "udp") is None
    with held("udp", u):
        assert port_in_use("127.0.0.1", u, "udp") == "Address already in use"
        assert port_in_use("127.0.0.1", u, "tcp") is None  # a UDP socket holds no TCP port
    assert port_in_use("127.0.0.1", u, "udp") is None  # the probe itself keeps nothing
    t = free_tcp_port()
    with held("tcp", t):
        assert port_in_use("127.0.0.1", t, "tcp") == "Address already in use"
        assert port_in_use("127.0.0.1", t, "udp") is None
    with pytest.raises(ValueError, match=r"^kind = 'sctp'; allowed: udp \| tcp$"):
        port_in_use("127.0.0.1", t, "sctp")


def test_the_ports_a_fleet_binds_and_the_option_that_moves_them() -> None:
    from fta_hil.core.scenarios import build_scenario
    from fta_hil.fleet.spec import spec_from_scenario

    sc = build_scenario("paper-global")
    spec = spec_from_scenario(sc, duration=0.1, dt=0.01,
                              ports=PortPlan.for_fleet(3, offset=7, gcs_port=14999))
    uses = fleet_ports(spec)
    assert [(u.port, u.kind, u.option) for u in uses[:3]] == [
        (14587, "udp", "--port-offset"), (14547, "udp", "--port-offset"),
        (18577, "udp", "--port-offset")]
    assert [u.what for u in uses[3:6]] == [
        "agent 1's offboard port, vehicle side", "agent 1's offboard port, controller side",
        "agent 1's ground-station port, vehicle side"]
    assert len(uses) == 9 and 14999 not in {u.port for u in uses}  # the GCS binds its own
    # an external controller on UDP binds its own port (in use on purpose); its serial relay
    # is the fleet's
    ext = replace(spec, external=[1])
    assert 14548 not in {u.port for u in fleet_ports(ext)}
    assert [u.what for u in fleet_ports(replace(ext, link="serial")) if u.port == 14548] == [
        "agent 1's offboard port, its serial line's relay"]
    # a plan made in code (not the command line's): the spec's field is what moves it
    free = replace(spec, ports=PortPlan.free(3, seed=5))
    assert {u.option for u in fleet_ports(free)} == {
        "ports.base_offboard", "ports.base_offboard_remote", "ports.base_gcs_local"}
    # a large fleet's 3 x 256 ports are each probed (all free here)
    big = PortPlan.free(256, seed=7)
    wide = replace(spec, n=256, ports=big, external=[])
    assert len(fleet_ports(wide)) == 768
    check_ports_free(fleet_ports(wide))
    with held("udp", big.base_gcs_local + 255), pytest.raises(ConfigError) as e:
        check_ports_free(fleet_ports(wide))
    assert str(e.value).startswith(
        "ports.base_gcs_local (agent 255's ground-station port, vehicle side, UDP on "
        f"127.0.0.1) = {big.base_gcs_local + 255} is not allowed")
    check_ports_free([PortUse("127.0.0.1", big.base_gcs_local + 255, "udp", "x", "y")])


@pytest.mark.parametrize(("kind", "agent"), [("offboard", 2), ("ground-station", 1)])
def test_fleet_refuses_a_port_in_use_before_anything_starts(kind: str, agent: int,
                                                            tmp_path: Path) -> None:
    off, gcs = free_fleet_ports()
    port = (14580 if kind == "offboard" else 18570) + off + agent
    out = tmp_path / "run"
    with held("udp", port):
        p = fta("fleet", "--port-offset", str(off), "--gcs-port", str(gcs), "--out", str(out),
                cwd=tmp_path)
    assert p.returncode == 2, p.stderr
    assert p.stderr == (f"fta-hil: error: --port-offset (agent {agent}'s {kind} port, vehicle "
                        f"side, UDP on 127.0.0.1) = {port} is not allowed; allowed: a port no "
                        "other socket holds: stop what holds it, or move the fleet's ports with "
                        "--port-offset N (in use: Address already in use)\n")
    assert not out.exists()  # refused before the output folder, a worker or a router
    if kind == "offboard":  # docs/fleet.md shows this line for the default ports (offset 0)
        shown = next(ln for ln in (ROOT / "docs" / "fleet.md").read_text().splitlines()
                     if ln.startswith("fta-hil: error: --port-offset (agent 2's"))
        assert shown.replace("= 14582 ", f"= {port} ") == p.stderr.rstrip("\n")


def test_a_tcp_listener_on_a_fleets_udp_port_is_no_conflict(tmp_path: Path) -> None:
    """Same port numbers, other protocol: the fleet runs (and equals the reference)."""
    off, gcs = free_fleet_ports()
    with held("tcp", 14580 + off + 2), held("tcp", 18570 + off + 1):
        p = fta("fleet", "--port-offset", str(off), "--gcs-port", str(gcs), "--duration", "0.2",
                "--no-plots", "--no-tlog", "--out", str(tmp_path / "run"), cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert "equals reference    True" in p.stdout


def test_router_and_agent_refuse_a_listen_port_in_use(tmp_path: Path) -> None:
    port = free_tcp_port()
    with held("tcp", port):
        r = fta("router", "--listen", f"tcp/127.0.0.1:{port}", cwd=tmp_path)
    assert r.returncode == 2
    assert r.stderr.startswith("fta-hil: error: --listen (the router's listen port, TCP on "
                               f"127.0.0.1) = {port} is not allowed")
    off, gcs = free_fleet_ports()
    spec = tmp_path / "spec.json"
    w = fta("fleet", "--transport", "zenoh", "--port-offset", str(off), "--gcs-port", str(gcs),
            "--write-spec", str(spec), cwd=ROOT)
    assert w.returncode == 0, w.stderr
    with held("udp", 14540 + off + 1):  # agent 1's controller side: its own firmware's
        a = fta("agent", "--spec", str(spec), "--agents", "0-2", "--listen",
                f"tcp/127.0.0.1:{free_tcp_port()}", "--out", str(tmp_path / "out"), cwd=ROOT)
    assert a.returncode == 2
    assert (f"--port-offset (agent 1's offboard port, controller side, UDP on 127.0.0.1) = "
            f"{14540 + off + 1} is not allowed") in a.stderr
    assert not (tmp_path / "out").exists()

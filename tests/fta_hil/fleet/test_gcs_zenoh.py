"""One ground station for a fleet on several hosts (docs/hosts.md, "One ground station for all
hosts"): three `fta-hil agent` processes, one agent each, with `--gcs zenoh`, a Zenoh router,
one `fta-hil gcs-bridge`; MAVSDK, MAVProxy and a QGroundControl-like pymavlink link each see
all three vehicles through that one bridge, and a PARAM_SET and a COMMAND_LONG reach exactly
the vehicle they address. Loopback only, free ports, every process reaped by PID.
"""

from __future__ import annotations

import contextlib
import json
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav2

from fta_hil.fleet.spec import FleetSpec
from tests.fta_hil.fleet.test_gcs import _MAVPROXY, Console, QgcLink, _bound_udp_hosts, _is
from tests.helpers import FTA_HIL, free_fleet_ports, free_tcp_port, reaped, until

N = 3


class Lines:
    """A process's output, line by line as it comes (a reader thread)."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.proc = proc
        self.lines: list[str] = []
        self._cv = threading.Condition()
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cv:
                self.lines.append(line.rstrip("\n"))
                self._cv.notify_all()

    def wait_for(self, pattern: str, timeout: float = 20.0) -> re.Match[str]:
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout
        with self._cv:
            while True:
                for ln in self.lines:
                    if (m := rx.search(ln)) is not None:
                        return m
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    raise AssertionError(f"no /{pattern}/ in: {self.lines[-20:]}")
                self._cv.wait(min(left, 0.2))

    def join(self) -> None:
        self._t.join(timeout=10)


@dataclass
class Hosts:
    spec: FleetSpec
    gcs_port: int
    bridge: Lines
    agents: list[subprocess.Popen[bytes]]
    out: Path


def _popen(args: list[str], **kw: object) -> subprocess.Popen[str]:
    return subprocess.Popen(args, start_new_session=True, **kw)  # type: ignore[call-overload,no-any-return]


@pytest.fixture
def hosts(tmp_path: Path) -> Iterator[Hosts]:
    from fta_hil.cli import main as cli

    off, gcs = free_fleet_ports(N)
    spec_file = tmp_path / "spec.json"
    # the docs' spec (Example 2, 3 agents, Zenoh), paced at wall-clock time for a ground station
    assert cli(["fleet", "--transport", "zenoh", "--speed-factor", "1", "--duration", "30",
                "--gain", "0.1", "--port-offset", str(off), "--gcs-port", str(gcs),
                "--write-spec", str(spec_file)]) == 0
    spec = FleetSpec.from_json(spec_file.read_text())
    assert spec.gcs == "udp"  # the default; each agent below is told --gcs zenoh
    router = f"tcp/127.0.0.1:{free_tcp_port()}"
    out = tmp_path / "out"
    with contextlib.ExitStack() as stack:
        stack.enter_context(spec.mesh.serve_router(router))  # the router, in this process
        bp = _popen([*FTA_HIL, "gcs-bridge", "--router", router, "--gcs-port", str(gcs)],
                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        stack.enter_context(reaped(bp))
        bridge = Lines(bp)
        bridge.wait_for(r"^ready: gcs-bridge for fleet fta")
        agents = []
        for i in range(N):
            log = stack.enter_context(open(tmp_path / f"agent{i}.log", "wb"))
            p = _popen([*FTA_HIL, "agent", "--spec", str(spec_file), "--agents", str(i),
                        "--router", router, "--gcs", "zenoh", "--out", str(out)],
                       stdout=log, stderr=subprocess.STDOUT)
            stack.enter_context(reaped(p))
            agents.append(p)
        for v in range(1, N + 1):  # the bridge found every vehicle through its out key
            bridge.wait_for(rf"^vehicle {v} \(network 0\): to 127\.0\.0\.1:{gcs} from")
        yield Hosts(spec, gcs, bridge, agents, out)


def _stop(p: subprocess.Popen[str] | subprocess.Popen[bytes], sig: int = signal.SIGINT) -> int:
    with contextlib.suppress(ProcessLookupError):
        p.send_signal(sig)
    return p.wait(timeout=15)


def test_one_bridge_for_three_agent_processes(hosts: Hosts, tmp_path: Path) -> None:
    pytest.importorskip("mavsdk", reason="MAVSDK-Python (pip install mavsdk, in the test extra)")
    pytest.importorskip("MAVProxy", reason="MAVProxy (pip install MAVProxy, in the test extra)")
    from mavsdk import Autopilot, ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.param import Param

    gcs, spec = hosts.gcs_port, hosts.spec
    t0 = time.monotonic()
    # 1. MAVSDK: three systems on one udpin port, each answering its own parameters
    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        m.add_any_connection(f"udpin://127.0.0.1:{gcs}")
        systems = until(lambda: (ss if len(ss := m.get_systems()) == N
                                 and all(s.is_connected() for s in ss) else None),
                        10, f"{N} connected MAVSDK systems")
        sys_ = {s.get_system_id(): s for s in systems}
        assert sorted(sys_) == [1, 2, 3]
        for sid, s in sys_.items():
            assert s.autopilot_type() == Autopilot.PX4
            # a request and its answer through the bridge, the router and that agent's relay
            assert Param(s).get_param_float("FTA_GAIN") == pytest.approx(
                spec.params[sid - 1]["FTA_GAIN"], rel=1e-6)
    finally:
        m.destroy()
    t_mavsdk = time.monotonic() - t0

    # 2. MAVProxy, headless: detects every vehicle on its one link, fetches vehicle 2's params
    t1 = time.monotonic()
    state = tmp_path / "mavproxy"
    mp = Console([*_MAVPROXY, f"--master=udpin:127.0.0.1:{gcs}", "--non-interactive",
                  "--target-system=2", f"--state-basedir={state}"], cwd=tmp_path)
    try:
        for v in (1, 2, 3):
            mp.expect(rf"Detected vehicle {v}:1 on link 0")
        mp.expect(r"Received 16 parameters")
    finally:
        mp.stop(eof=False)
    p2 = dict(ln.split() for ln in (state / "mav_2_1.parm").read_text().splitlines() if ln.strip())
    assert float(p2["FTA_GAIN"]) == pytest.approx(spec.params[1]["FTA_GAIN"], rel=1e-5)
    t_mavproxy = time.monotonic() - t1

    # 3. pymavlink as QGroundControl's UDP link: every datagram to every vehicle address
    t2 = time.monotonic()
    until(lambda: _bound_udp_hosts(gcs) == [], 5, "MAVProxy's socket released")
    qgc = QgcLink(gcs)
    try:
        i = 0
        for s in (1, 2, 3):
            i, _ = qgc.expect(f"HEARTBEAT of {s}", _is(0, s), 0)
        assert len(set(qgc.peers.values())) == N  # each vehicle from its own address
        i = len(qgc.frames)
        qgc.send(qgc.mav.param_set_encode(2, 1, b"FTA_ZERO_TOL", 0.002,
                                          mav2.MAV_PARAM_TYPE_REAL32))
        i, pv = qgc.expect("PARAM_VALUE of 2", _is(mav2.MAVLINK_MSG_ID_PARAM_VALUE, 2,
                                                    param_id="FTA_ZERO_TOL"), i)
        assert pv.msg.param_value == pytest.approx(0.002)
        for s in (1, 3):  # the others kept theirs
            qgc.send(qgc.mav.param_request_read_encode(s, 1, b"FTA_ZERO_TOL", -1))
            i, pv = qgc.expect(f"PARAM_VALUE of {s}", _is(mav2.MAVLINK_MSG_ID_PARAM_VALUE, s,
                                                           param_id="FTA_ZERO_TOL"), i)
            assert pv.msg.param_value == pytest.approx(spec.params[s - 1]["FTA_ZERO_TOL"])
            assert pv.msg.param_value != pytest.approx(0.002)
        start = len(qgc.frames)
        qgc.send(qgc.mav.command_long_encode(3, 1, mav2.MAV_CMD_REQUEST_MESSAGE, 0,
                                             mav2.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                                             0, 0, 0, 0, 0, 0))
        i, ack = qgc.expect("ACK of 3", _is(mav2.MAVLINK_MSG_ID_COMMAND_ACK, 3,
                                            command=mav2.MAV_CMD_REQUEST_MESSAGE), start)
        assert ack.msg.result == mav2.MAV_RESULT_ACCEPTED and ack.msg.target_system == 255
        i, av = qgc.expect("AUTOPILOT_VERSION of 3",
                           _is(mav2.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 3), start)
        assert av.msg.uid == 3
        answers = {mav2.MAVLINK_MSG_ID_COMMAND_ACK, mav2.MAVLINK_MSG_ID_AUTOPILOT_VERSION}
        assert [f.sysid for f in qgc.frames[start:] if f.msgid in answers] == [3, 3]
    finally:
        qgc.close()
    t_pymavlink = time.monotonic() - t2

    # the bridge's counts at Ctrl-C; the agents' records of the parameter change
    assert _stop(hosts.bridge.proc) == 0
    hosts.bridge.join()
    m_ = hosts.bridge.wait_for(r"^gcs-bridge: 3 vehicles; to the ground station (\d+) datagrams; "
                               r"to the vehicles (\d+) frames; malformed (\d+); unknown target "
                               r"(\d+); for another vehicle (\d+)")
    to_gcs, to_veh, malformed, unknown, other = map(int, m_.groups())
    # at least what this test sent and saw answered: 3 parameter reads (MAVSDK), a list
    # request (MAVProxy), the PARAM_SET, 2 reads and the COMMAND_LONG
    assert to_gcs > 100 and to_veh >= 8 and malformed == 0 and unknown == 0
    assert other >= 4  # the PARAM_SET to 2 and the COMMAND_LONG to 3 on the others' addresses
    for p in hosts.agents:
        assert _stop(p, signal.SIGTERM) == 3  # lockstep: stopped mid-run, its ticks saved
    changes = [json.loads(str(np.load(hosts.out / f"agents{k}-{k}.npz")["stats"]))["param_changes"]
               for k in range(N)]
    assert changes[0] == [] and changes[2] == []
    assert [(c["sysid"], c["name"], c["link"], c["sender_sysid"]) for c in changes[1]] == [
        (2, "FTA_ZERO_TOL", "gcs", 255)]
    print(f"\nthrough one gcs-bridge: MAVSDK {t_mavsdk:.2f} s (3 systems, a parameter each), "
          f"MAVProxy {t_mavproxy:.2f} s (3 vehicles, 16 parameters of vehicle 2), pymavlink "
          f"{t_pymavlink:.2f} s; bridge: {to_gcs} datagrams to the GCS, {to_veh} frames back, "
          f"{other} for another vehicle dropped", file=sys.stderr)


# ----------------------------------------------------------------------------- the pieces
def test_keys_and_headers() -> None:
    from bridge.mavlink_zenoh import frame_sysid, in_key, out_key, out_wildcard, parse_out_key

    assert out_key("fta", 0, 3) == "fta/fta/mavlink/0/3/out"
    assert in_key("fta", 1, 0) == "fta/fta/mavlink/1/0/in"  # network 1's broadcast key
    assert out_wildcard("f-1") == "fta/f-1/mavlink/*/*/out"
    assert parse_out_key("fta/fta/mavlink/1/254/out") == (1, 254)
    for bad in ("fta/fta/mavlink/0/0/out", "fta/fta/mavlink/0/255/out", "fta/fta/mavlink/0/3/in",
                "fta/fta/agent/0/state", "fta/fta/mavlink/x/3/out"):
        assert parse_out_key(bad) is None, bad
    m = mav2.MAVLink(None, srcSystem=7, srcComponent=1)
    assert frame_sysid(m.heartbeat_encode(2, 12, 0, 0, 0).pack(m)) == 7
    assert frame_sysid(bytes([0xFE, 9, 0, 9, 1, 0]) + bytes(11)) == 9  # v1: byte 3
    assert frame_sysid(b"garbage-garbage") is None and frame_sysid(b"\xfd\x01") is None


def test_relay_and_bridge_in_process_count_what_they_refuse() -> None:
    """A relay for vehicles 1 and 2 (two sockets standing in for them), a bridge, a ground
    station socket: frames each way, the broadcast key, and every refusal counted."""
    import socket

    from bridge.mavlink_zenoh import GcsBridge, GcsRelay, in_key
    from bridge.mesh.zenoh_bus import run_router
    from bridge.net import Endpoint

    def udp() -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        s.settimeout(5)
        return s

    veh, gcs = [udp(), udp()], udp()
    router = f"tcp/127.0.0.1:{free_tcp_port()}"
    m = [mav2.MAVLink(None, srcSystem=k, srcComponent=1) for k in (1, 2, 5)]
    g = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
    try:
        with run_router(router), GcsRelay(
                "fta", router, {(0, k + 1): Endpoint("127.0.0.1", v.getsockname()[1])
                                for k, v in enumerate(veh)}) as relay, GcsBridge(
                router, gcs_port=gcs.getsockname()[1]) as br:
            to_relay = ("127.0.0.1", relay.base_port)
            peers: dict[int, tuple[str, int]] = {}

            def heard() -> bool:  # the subscriptions may take a moment to reach the router
                for k in (0, 1):
                    veh[k].sendto(m[k].heartbeat_encode(2, 12, 0, 0, 0).pack(m[k]), to_relay)
                with contextlib.suppress(TimeoutError):
                    gcs.settimeout(0.05)
                    while True:
                        data, addr = gcs.recvfrom(1000)
                        peers[data[5]] = addr
                return len(peers) == 2

            until(heard, 10, "both vehicles at the ground station")
            gcs.settimeout(5)
            assert peers[1] != peers[2]  # one address per vehicle
            veh[0].sendto(b"junk", to_relay)  # malformed
            veh[0].sendto(m[2].heartbeat_encode(2, 12, 0, 0, 0).pack(m[2]), to_relay)  # foreign
            ps = g.param_set_encode(2, 1, b"FTA_GAIN", 0.5, 9).pack(g)
            for a in peers.values():  # as QGroundControl: to every vehicle address
                gcs.sendto(ps, a)
            assert veh[1].recv(1000) == ps
            gcs.sendto(b"\xfd\x09garbage", peers[1])  # malformed
            gcs.sendto(g.param_set_encode(7, 1, b"FTA_GAIN", 0.5, 9).pack(g), peers[1])  # unknown
            hb = g.heartbeat_encode(6, 8, 0, 0, 0).pack(g)
            gcs.sendto(hb, peers[1])  # no target: to vehicle 1 only
            assert veh[0].recv(1000) == hb
            # the broadcast key, as a Zenoh-native ground station would use it
            import zenoh

            from bridge.mavlink_zenoh import _client_config
            with zenoh.open(_client_config(router)) as z:
                pub = z.declare_publisher(in_key("fta", 0, 0))
                until(lambda: bool(pub.put(hb)) or relay.counts.to_vehicles >= 4, 5,
                      "the broadcast at the relay")
            assert veh[0].recv(1000) == hb and veh[1].recv(1000) == hb
            until(lambda: br.counts.unknown_target == 1, 5, "the bridge's counts")
            # the last heartbeats heard() sent may still be on their way through the router
            until(lambda: br.counts.to_gcs == relay.counts.to_zenoh, 5,
                  "every frame the relay published at the bridge")
    finally:
        for s in (*veh, gcs):
            s.close()
    assert br.stats() | {"to_gcs": 0} == {
        "vehicles": ["0/1", "0/2"], "to_gcs": 0, "to_vehicles": 2, "malformed": 1,
        "unknown_target": 1, "other_vehicle": 1, "bad_keys": 0}
    rs = relay.stats()
    assert (rs["malformed"], rs["foreign"]) == (1, 1) and rs["to_vehicles"] >= 4
    assert br.counts.to_gcs == relay.counts.to_zenoh >= 2


@pytest.mark.parametrize("args, needle", [
    (["gcs-bridge", "--router", "tcp/127.0.0.1:99999"], "port 99999; allowed range [1, 65535]"),
    (["gcs-bridge", "--router", "udp/127.0.0.1:7447"], "expected 'tcp/HOST:PORT'"),
    (["gcs-bridge", "--router", "tcp/127.0.0.1:7447", "--gcs-port", "70000"],
     "--gcs-port = '70000'; allowed: an integer in [1, 65535]"),
    (["gcs-bridge", "--router", "tcp/127.0.0.1:7447", "--fleet", "a/b"], "--fleet = 'a/b'"),
    (["fleet", "--gcs", "zenoh"], "--gcs = 'zenoh' is not allowed; allowed: udp, or zenoh with "
     "--transport zenoh"),
    (["fleet", "--gcs", "zenoh", "--transport", "zenoh"], "zenoh with --zenoh-mode router"),
])
def test_bad_input_is_refused_before_anything_starts(args: list[str], needle: str,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    from fta_hil.cli import main as cli

    with contextlib.suppress(SystemExit):
        assert cli(args) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err


def test_spec_gcs_field() -> None:
    from dataclasses import replace

    from fta_hil.core.scenarios import build_scenario
    from fta_hil.errors import ConfigError
    from fta_hil.fleet.gcs_zenoh import start_relay
    from fta_hil.fleet.spec import PortPlan, spec_from_scenario

    spec = spec_from_scenario(build_scenario("paper-global"), duration=0.1, ports=PortPlan())
    assert spec.gcs == "udp" and start_relay(spec, [0], None) == (None, spec)  # nothing opened
    with pytest.raises(ConfigError, match=r"gcs = 'tcp' is not allowed; allowed: udp \| zenoh"):
        replace(spec, gcs="tcp")
    with pytest.raises(ConfigError, match=r"transport = 'loopback'"):
        replace(spec, gcs="zenoh")
    z = replace(spec, transport="zenoh", gcs="zenoh")
    assert FleetSpec.from_json(z.to_json()).gcs == "zenoh"
    with pytest.raises(Exception, match="needs a Zenoh router"):
        start_relay(z, [0], None)

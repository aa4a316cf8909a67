"""Ground stations against a live fleet on 127.0.0.1: every vehicle visible on one UDP port with
its own sysid, commands and parameter edits reaching the vehicle they address.

The clients are the ecosystem's own, run the way docs/ground-station.md tells a user to run them
(the fleet command, the MAVProxy commands and the MAVSDK script are taken from that page):

- MAVSDK-Python 4 (``pip install mavsdk``: a binding with MAVSDK's C++ core inside the wheel), in
  this process through its synchronous API, and the guide's asyncio script as a subprocess;
- MAVProxy, interactive through its stdin, and headless.

Each test gets its own fleet (``--speed-factor 1``: lockstep paced at wall-clock time) on ports
that were free a moment ago, and stops it, and everything it started, by PID.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import re
import shlex
import signal
import socket
import statistics
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav2
from pymavlink.generator.mavcrc import x25crc

from firmware_model.params import PARAMS
from tests.helpers import FLEET_PORT_BASES, FTA_HIL, ROOT, free_fleet_ports, until

GUIDE = ROOT / "docs" / "ground-station.md"
N = 3
FLEET_S = 30  # wall seconds each fleet lives (each test needs well under that)
_FTA = FTA_HIL
_MAVPROXY = [sys.executable, "-u", "-m", "MAVProxy.mavproxy"]  # -u: its output as it comes

T = TypeVar("T")


# ----------------------------------------------------------------------------- the guide
def _guide_blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", GUIDE.read_text(), re.S)


def _guide_command(prefix: str, contains: str = "") -> list[str]:
    """The guide's shell command that starts with ``prefix`` (and contains ``contains``)."""
    for block in _guide_blocks("sh"):
        for line in block.splitlines():
            if line.startswith(prefix) and contains in line:
                return shlex.split(line)
    raise AssertionError(f"no `{prefix} ...{contains}...` command in {GUIDE.name}")


def _mavproxy_args(cmd: list[str], port: int, state: Path) -> list[str]:
    """The guide's MAVProxy command with this test's port and state directory."""
    assert cmd[0] == "mavproxy.py"
    out = []
    for a in cmd[1:]:
        if a.startswith("--master="):
            assert a == "--master=udpin:127.0.0.1:14550", a  # the guide listens on loopback only
            a = f"--master=udpin:127.0.0.1:{port}"
        elif a.startswith("--state-basedir="):
            a = f"--state-basedir={state}"
        out.append(a)
    return [*_MAVPROXY, *out]


# ----------------------------------------------------------------------------- helpers
def _bound_udp_hosts(port: int) -> list[str]:
    """The local IPv4 addresses UDP sockets are bound to on ``port`` (from /proc/net/udp)."""
    hosts = []
    for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
        addr, p = line.split()[1].split(":")
        if int(p, 16) == port:
            hosts.append(socket.inet_ntoa(bytes.fromhex(addr)[::-1]))
    return hosts


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d.name))
            except (OSError, IndexError, ValueError):
                continue
    return out


def _alive(pid: int, needle: str) -> bool:
    """``pid`` still runs the process we started: its command line holds ``needle`` (a zombie's
    is empty; a reused PID's differs)."""
    try:
        return needle.encode() in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False


def _stop_fleet(proc: subprocess.Popen[bytes]) -> list[str]:
    """Stop ``fta-hil fleet`` as a user does: Ctrl-C (SIGINT, by PID), on which it must stop
    its workers by PID and exit 130 within 15 s. What it failed to do is then done here (SIGKILL
    to it after 15 s, and to any worker it left) and returned as problems (none)."""
    problems: list[str] = []
    workers = [pid for pid in _children(proc.pid) if _alive(pid, "fta_hil.fleet.process")]
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(proc.pid, signal.SIGINT)
        try:
            rc = proc.wait(timeout=15)
            if rc != 130:
                problems.append(f"fleet exited with {rc} on Ctrl-C (expected 130)")
        except subprocess.TimeoutExpired:
            problems.append("fleet still running 15 s after Ctrl-C")
            proc.kill()
            proc.wait()
    # the launcher reaps its workers before it exits: none may be left
    left = [pid for pid in workers if _alive(pid, "fta_hil.fleet.process")]
    if left:
        problems.append(f"fleet workers still running after the fleet exited: {left}")
    for pid in left:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + 5
    while ([pid for pid in left if _alive(pid, "fta_hil.fleet.process")]
           and time.monotonic() < deadline):
        time.sleep(0.01)
    return problems


# ----------------------------------------------------------------------------- the fleet
@dataclass
class Fleet:
    proc: subprocess.Popen[bytes]
    gcs_port: int
    out: Path
    startup_s: float  # from Popen to a datagram from every vehicle on the ground-station port

    def params(self, sysid: int) -> dict[str, float]:
        """Vehicle ``sysid``'s parameters as the fleet was started (its spec.json)."""
        spec = json.loads((self.out / "spec.json").read_text())
        return dict(spec["params"][sysid - 1])


@pytest.fixture
def fleet(tmp_path: Path, sigint_default: None) -> Iterator[Fleet]:
    """The guide's fleet command, for ``FLEET_S`` s, on free ports; running when yielded."""
    cmd = _guide_command("fta-hil fleet", "--speed-factor 1")
    args = cmd[2:]
    assert "--duration" in args and "--gain" in args, cmd
    args[args.index("--duration") + 1] = str(FLEET_S)
    off, gcs = free_fleet_ports(N)
    out = tmp_path / "fleet"
    args += ["--gcs-port", str(gcs), "--port-offset", str(off), "--out", str(out), "--no-plots",
             "--no-tlog"]
    # listen before the fleet starts, so its first datagrams tell when every vehicle is up
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", gcs))
    probe.settimeout(0.1)
    log = open(tmp_path / "fleet.log", "wb")  # noqa: SIM115 (closed in finally)
    t0 = time.monotonic()
    proc = subprocess.Popen([*_FTA, "fleet", *args], stdout=log, stderr=subprocess.STDOUT,
                            cwd=tmp_path)
    try:
        senders: set[int] = set()
        deadline = t0 + 60
        with probe:
            while len(senders) < N:
                if proc.poll() is not None or time.monotonic() > deadline:
                    log.flush()
                    tail = (tmp_path / "fleet.log").read_text(errors="replace")[-2000:]
                    raise AssertionError(f"fleet not up (exit {proc.poll()}, heard {senders}):\n{tail}")
                with contextlib.suppress(TimeoutError):
                    senders.add(probe.recvfrom(4096)[1][1])
        assert senders == {FLEET_PORT_BASES[2] + off + i for i in range(N)}  # ground-station links
        yield Fleet(proc, gcs, out, time.monotonic() - t0)
    finally:
        problems = _stop_fleet(proc)
        log.close()
    assert problems == [], problems


# ----------------------------------------------------------------------------- MAVSDK
def _norm(q: Any) -> float:
    return math.sqrt(q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z)


def _angle(a: Any, b: Any) -> float:
    """Rotation angle between two unit quaternions (rad)."""
    d = abs(a.w * b.w + a.x * b.x + a.y * b.y + a.z * b.z) / (_norm(a) * _norm(b))
    return 2.0 * math.acos(min(1.0, d))


def test_mavsdk_discovers_every_vehicle_streams_sets_a_rate_and_edits_params(fleet: Fleet) -> None:
    pytest.importorskip("mavsdk", reason="MAVSDK-Python (pip install mavsdk, in the test extra)")
    from mavsdk import Autopilot, ComponentType, Configuration, Mavsdk, Vehicle
    from mavsdk.plugins.param import Param, ParamError
    from mavsdk.plugins.telemetry import FlightMode, Telemetry

    m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        t0 = time.monotonic()
        m.add_any_connection(f"udpin://127.0.0.1:{fleet.gcs_port}")
        assert _bound_udp_hosts(fleet.gcs_port) == ["127.0.0.1"]  # loopback only

        def all_connected() -> list[Any] | None:
            ss = m.get_systems()
            return ss if len(ss) == N and all(s.is_connected() for s in ss) else None

        systems = until(all_connected, 10, f"{N} connected MAVSDK systems")
        discovery_s = time.monotonic() - t0
        sys_ = {s.get_system_id(): s for s in systems}
        assert sorted(sys_) == [1, 2, 3]
        for s in systems:
            assert s.has_autopilot() and s.component_ids() == [1]
            assert s.autopilot_type() == Autopilot.PX4 and s.vehicle_type() == Vehicle.MULTICOPTER

        # attitude: unit quaternions, each vehicle its own, moving
        tel = {i: Telemetry(s) for i, s in sys_.items()}
        # PX4's state from the heartbeat: the fleet's controllers armed them in OFFBOARD
        until(lambda: all(t.armed() and t.flight_mode() == FlightMode.OFFBOARD for t in tel.values()),
              10, "every vehicle armed in OFFBOARD, as MAVSDK reads it")
        quats: dict[int, list[Any]] = {i: [] for i in sys_}
        for i in sys_:
            tel[i].subscribe_attitude_quaternion(lambda q, *_, i=i: quats[i].append(q))
        until(lambda: all(len(v) >= 25 for v in quats.values()), 10, "25 attitudes per vehicle")
        for i, qs in quats.items():
            qs = list(qs)
            for q in qs:
                assert abs(_norm(q) - 1.0) < 1e-5 and all(-1.0 <= c <= 1.0 for c in (q.w, q.x, q.y, q.z))
            stamps = [q.timestamp_us for q in qs]
            assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
            assert _angle(qs[0], qs[-1]) > 1e-3, f"vehicle {i} does not move"
        last = {i: quats[i][-1] for i in sys_}
        assert min(_angle(last[a], last[b]) for a, b in ((1, 2), (1, 3), (2, 3))) > 0.05

        # a stream rate (MAV_CMD_SET_MESSAGE_INTERVAL, which raises unless ACKed) on vehicle 2 only
        assert statistics.median(_steps_us(quats[2][-10:])) == 100_000  # 10 Hz (PX4 normal mode)
        tel[2].set_rate_attitude_quaternion(5.0)
        k2, k1 = len(quats[2]), len(quats[1])
        until(lambda: len(quats[2]) >= k2 + 8, 10, "8 attitudes at 5 Hz")
        assert statistics.median(_steps_us(quats[2][k2 + 2:])) == 200_000  # now 5 Hz
        assert statistics.median(_steps_us(quats[1][k1:])) == 100_000  # vehicle 1 unchanged

        # parameters over the plain PARAM protocol, per vehicle
        prm = {i: Param(s) for i, s in sys_.items()}
        for i in sys_:
            want = fleet.params(i)
            assert prm[i].get_param_float("FTA_GAIN") == pytest.approx(want["FTA_GAIN"], rel=1e-6)
            assert prm[i].get_param_float("FTA_LIN_GAIN") == pytest.approx(want["FTA_LIN_GAIN"], rel=1e-6)
            # integers as REAL32 holding their value, which MAVSDK reads right
            assert prm[i].get_param_float("FTA_STALE_TCK") == want["FTA_STALE_TCK"] == 50
            assert prm[i].get_param_float("FTA_LAW") == want["FTA_LAW"]
        assert fleet.params(2)["FTA_GAIN"] == pytest.approx(0.1)  # the guide's --gain 0.1
        t1 = time.monotonic()
        every = prm[2].get_all_params()
        all_params_s = time.monotonic() - t1
        assert not every.int_params
        got = {p.name: p.value for p in every.float_params}
        assert set(got) == {p[0] for p in PARAMS}
        want2 = fleet.params(2)
        assert (got["FTA_PROTOCOL"], got["FTA_STALE_TCK"]) == (want2["FTA_PROTOCOL"], 50) == (1, 50)
        for name in (p[0] for p in PARAMS):
            assert got[name] == pytest.approx(want2[name], rel=1e-6), name

        # a float edit that takes effect on the vehicle it addresses: cap vehicle 3's body rates
        rates: list[Any] = []
        tel[3].subscribe_attitude_angular_velocity_body(lambda w, *_: rates.append(w))
        until(lambda: len(rates) >= 5, 10, "body rates of vehicle 3")
        assert max(_max_axis(w) for w in rates) > 0.03  # the sign law at 0.1 rad/s, uncapped
        prm[3].set_param_float("FTA_RATE_MAX", 0.02)
        assert prm[3].get_param_float("FTA_RATE_MAX") == pytest.approx(0.02)
        k = len(rates)
        until(lambda: len(rates) >= k + 10, 10, "body rates after the edit")
        assert max(_max_axis(w) for w in rates[k + 5 :]) <= 0.02 + 1e-6
        for i in (1, 2):
            assert prm[i].get_param_float("FTA_RATE_MAX") == pytest.approx(fleet.params(i)["FTA_RATE_MAX"])

        # an integer edit (as the REAL32 it is on the wire) on vehicle 2 only; not integral: refused
        prm[2].set_param_float("FTA_QUANT_LVL", 9.0)
        assert prm[2].get_param_float("FTA_QUANT_LVL") == 9.0
        assert prm[1].get_param_float("FTA_QUANT_LVL") == fleet.params(1)["FTA_QUANT_LVL"]
        with pytest.raises(ParamError):
            prm[2].set_param_float("FTA_QUANT_LVL", 9.5)
        assert prm[2].get_param_float("FTA_QUANT_LVL") == 9.0

        # out of range: refused, the vehicle keeps its value
        with pytest.raises(ParamError):
            prm[2].set_param_float("FTA_GAIN", 1000.0)
        assert prm[2].get_param_float("FTA_GAIN") == pytest.approx(0.1)
        print(f"\nMAVSDK {_version('mavsdk')}: fleet up in {fleet.startup_s:.2f} s, {N} systems "
              f"connected {discovery_s:.2f} s after add_any_connection, all 16 params of a "
              f"vehicle in {all_params_s:.3f} s")
    finally:
        m.destroy()
    assert _bound_udp_hosts(fleet.gcs_port) == []  # the socket is released


def _steps_us(qs: list[Any]) -> list[int]:
    return [b.timestamp_us - a.timestamp_us for a, b in itertools.pairwise(qs)]


def _max_axis(w: Any) -> float:
    return max(abs(w.roll_rad_s), abs(w.pitch_rad_s), abs(w.yaw_rad_s))


def _version(dist: str) -> str:
    from importlib.metadata import version

    return version(dist)


def test_the_guide_mavsdk_script(fleet: Fleet, tmp_path: Path) -> None:
    pytest.importorskip("mavsdk", reason="MAVSDK-Python (pip install mavsdk, in the test extra)")
    (script,) = _guide_blocks("python")
    path = tmp_path / "watch_fleet.py"
    path.write_text(script)
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, str(path), str(fleet.gcs_port)], capture_output=True,
                       text=True, timeout=60, check=False, cwd=tmp_path)
    wall = time.monotonic() - t0
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    rows = re.findall(r"^vehicle (\d): q = \(([^)]*)\) at t = (\S+) s, FTA_GAIN = (\S+) rad/s$",
                      p.stdout, re.M)
    assert [int(r[0]) for r in rows] == [1, 2, 3], p.stdout
    for sysid, q, _, gain in rows:
        assert math.fsum(float(c) ** 2 for c in q.split(",")) == pytest.approx(1.0, abs=1e-4)
        assert float(gain) == pytest.approx(fleet.params(int(sysid))["FTA_GAIN"], rel=1e-5)
    assert re.search(r"^vehicle 3: FTA_RATE_MAX = 0.05 rad/s$", p.stdout, re.M), p.stdout
    print(f"\nthe guide's MAVSDK script: {wall:.2f} s")


# ----------------------------------------------------------------------------- MAVProxy
class Console:
    """A MAVProxy process: its output collected line by line as it comes, its stdin for commands."""

    def __init__(self, args: list[str], cwd: Path) -> None:
        self.proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, cwd=cwd, text=True, bufsize=1)
        self.lines: list[tuple[float, str]] = []
        self._eof = False
        self._cv = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cv:
                self.lines.append((time.monotonic(), line.rstrip("\n")))
                self._cv.notify_all()
        with self._cv:
            self._eof = True
            self._cv.notify_all()

    def send(self, command: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def expect(self, pattern: str, since: int = 0, timeout: float = 15.0) -> tuple[int, float, re.Match[str]]:
        """The first output line from index ``since`` on that matches ``pattern``: (index after
        it, when it was read, the match)."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout
        i = since
        with self._cv:
            while True:
                while i < len(self.lines):
                    t, line = self.lines[i]
                    i += 1
                    if (m := rx.search(line)) is not None:
                        return i, t, m
                left = deadline - time.monotonic()
                if left <= 0 or self._eof:
                    tail = "\n".join(ln for _, ln in self.lines[-40:])
                    raise AssertionError(f"MAVProxy never printed /{pattern}/; its output ends:\n{tail}")
                self._cv.wait(left)

    def stop(self, *, eof: bool) -> None:
        """End of input (``eof``: MAVProxy's prompt quits on it, as on Ctrl-D), else SIGTERM
        (its handler for headless runs), then SIGKILL: by PID, always."""
        assert self.proc.stdin is not None
        if eof:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(timeout=10)
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(timeout=10)
        for f in (self.proc.stdin, self.proc.stdout):
            if f is not None:
                with contextlib.suppress(OSError):
                    f.close()


def _parm_name(sysid: int) -> str:
    """The file MAVProxy saves a vehicle's parameters to (``mav.parm`` for system 1)."""
    return "mav.parm" if sysid == 1 else f"mav_{sysid}_1.parm"


def _parm_file(path: Path) -> dict[str, float]:
    return {k: float(v) for k, v in (ln.split() for ln in path.read_text().splitlines() if ln.strip())}


def test_mavproxy_sees_every_vehicle_fetches_and_edits_params_of_the_one_it_addresses(
        fleet: Fleet, tmp_path: Path) -> None:
    pytest.importorskip("MAVProxy", reason="MAVProxy (pip install MAVProxy, in the test extra)")
    state = tmp_path / "state"
    cmd = _guide_command("mavproxy.py", "--state-basedir")
    assert "--non-interactive" not in cmd
    mp = Console(_mavproxy_args(cmd, fleet.gcs_port, state), cwd=tmp_path)
    try:
        # MAVProxy addresses the first vehicle it hears (the vehicles' heartbeats are spread over
        # the second by sysid, so which one that is depends on when it started listening)
        _, t_first, m0 = mp.expect(r"Detected vehicle (\d):1 on link 0")
        first = int(m0[1])
        others = [v for v in (1, 2, 3) if v != first]
        for v in others:
            mp.expect(rf"Detected vehicle {v}:1 on link 0")
        assert _bound_udp_hosts(fleet.gcs_port) == ["127.0.0.1"]
        # MAVFTP first, our NAK, the PARAM protocol at MAVProxy's next 1 Hz check
        i, t_params, _ = mp.expect(r"Received 16 parameters")
        first_fetch_s = t_params - t_first
        assert first_fetch_s < 5.0  # an unanswered MAVFTP open would take > 10 s of retries
        i, _, _ = mp.expect(rf"Saved 16 parameters to .*/{re.escape(_parm_name(first))}", since=i)
        p1 = _parm_file(state / _parm_name(first))
        want1 = fleet.params(first)
        assert set(p1) == {p[0] for p in PARAMS}
        for name in (p[0] for p in PARAMS):  # integers too: REAL32 holding their value
            assert p1[name] == pytest.approx(want1[name], rel=1e-5, abs=1e-6), name

        mp.send("param show FTA_LIN_GAIN")
        i, _, m = mp.expect(r"^(?:\S+> )*FTA_LIN_GAIN\s+(\S+)$", since=i)
        assert float(m[1]) == pytest.approx(want1["FTA_LIN_GAIN"])
        for name, value in (("FTA_PROTOCOL", 1), ("FTA_STALE_TCK", 50)):
            assert want1[name] == value
            mp.send(f"param show {name}")
            i, _, m = mp.expect(rf"^(?:\S+> )*{name}\s+(\S+)$", since=i)
            assert float(m[1]) == value  # not 1.4e-45: no bytewise guessing

        # the other vehicles, one at a time: their own parameter lists
        fetch_s = [first_fetch_s]
        for v in others:
            mp.send(f"vehicle {v}")
            i, t_set, _ = mp.expect(rf"Set vehicle {v}\b", since=i)
            i, t_got, _ = mp.expect(r"Received 16 parameters", since=i)
            fetch_s.append(t_got - t_set)
            i, _, _ = mp.expect(rf"Saved 16 parameters to .*/{re.escape(_parm_name(v))}", since=i)  # written
            pv = _parm_file(state / _parm_name(v))
            assert pv["FTA_GAIN"] == pytest.approx(fleet.params(v)["FTA_GAIN"])

        # an edit on vehicle 2 reaches vehicle 2 only
        mp.send("vehicle 2")
        i, _, _ = mp.expect(r"Set vehicle 2\b", since=i)
        mp.send("param show FTA_GAIN")
        i, _, m = mp.expect(r"^(?:\S+> )*FTA_GAIN\s+(\S+)$", since=i)
        assert float(m[1]) == pytest.approx(0.1)
        mp.send("param set FTA_ZERO_TOL 0.002")
        i = _fetch_until(mp, "FTA_ZERO_TOL", 0.002, since=i)
        for v in (1, 3):
            mp.send(f"vehicle {v}")
            i, _, _ = mp.expect(rf"Set vehicle {v}\b", since=i)
            i = _fetch_until(mp, "FTA_ZERO_TOL", 0.0, since=i, tries=1)
        print(f"\nMAVProxy {_version('MAVProxy')}: parameter list of vehicles {first}, "
              f"{others[0]}, {others[1]} fetched in "
              + ", ".join(f"{s:.2f}" for s in fetch_s) + " s (MAVFTP NAK, then PARAM_REQUEST_LIST)")
    finally:
        mp.stop(eof=True)  # MAVProxy has no exit command unless requireexit is set


def _fetch_until(mp: Console, name: str, value: float, since: int, tries: int = 20) -> int:
    """``param fetch NAME`` (a PARAM_REQUEST_READ to the current vehicle) until the vehicle
    answers ``value``; a fetch sent right after a ``param set`` may overtake the set."""
    i = since
    got: list[float] = []
    for _ in range(tries):
        mp.send(f"param fetch {name}")
        i, _, m = mp.expect(rf"^(?:\S+> )*{name} = (\S+)$", since=i)
        got.append(float(m[1]))
        if got[-1] == pytest.approx(value, abs=1e-7):
            return i
    raise AssertionError(f"{name}: the vehicle answered {got}, not {value}")


def _tlog_exchange(path: Path, sysid: int) -> dict[str, float]:
    """When MAVProxy's telemetry log saw each step of fetching ``sysid``'s parameters."""
    t: dict[str, float] = {}
    if not path.exists():
        return t
    log = mavutil.mavlink_connection(str(path), dialect="common")
    values: set[int] = set()
    try:
        while (msg := log.recv_match()) is not None:
            typ, src = msg.get_type(), msg.get_srcSystem()
            if typ == "HEARTBEAT" and src == sysid:
                t.setdefault("heartbeat", msg._timestamp)
            elif typ == "FILE_TRANSFER_PROTOCOL" and msg.target_system == sysid:
                t.setdefault("ftp_request", msg._timestamp)
            elif typ == "FILE_TRANSFER_PROTOCOL" and src == sysid:
                assert msg.payload[3] == 129  # NAK
                t.setdefault("ftp_nak", msg._timestamp)
            elif typ == "PARAM_REQUEST_LIST":
                assert msg.target_system == sysid
                t.setdefault("request_list", msg._timestamp)
            elif typ == "PARAM_VALUE" and src == sysid and msg.get_srcComponent() == 1:
                values.add(msg.param_index)
                if len(values) == len(PARAMS):
                    t.setdefault("all_values", msg._timestamp)
    finally:
        log.close()
    return t


def test_mavproxy_headless_fetches_the_addressed_vehicles_params_after_an_ftp_nak(
        fleet: Fleet, tmp_path: Path) -> None:
    pytest.importorskip("MAVProxy", reason="MAVProxy (pip install MAVProxy, in the test extra)")
    state = tmp_path / "state"
    cmd = _guide_command("mavproxy.py", "--non-interactive")
    assert "--target-system=2" in cmd
    # flushlogs: its telemetry log is written as packets come, so it can be read while it runs
    mp = Console([*_mavproxy_args(cmd, fleet.gcs_port, state), "--cmd=set flushlogs True"], cwd=tmp_path)
    try:
        for v in (1, 2, 3):
            mp.expect(rf"Detected vehicle {v}:1 on link 0")
        i, _, _ = mp.expect(r"Received 16 parameters")
        mp.expect(r"Saved 16 parameters to .*mav_2_1\.parm", since=i)
        # the exchange, from MAVProxy's own telemetry log (its receive and send times)
        def complete() -> dict[str, float] | None:
            d = _tlog_exchange(state / "mav.tlog", 2)
            return d if "all_values" in d else None

        t = until(complete, 10, "the whole exchange in mav.tlog")
    finally:
        mp.stop(eof=False)  # SIGTERM: MAVProxy's handler for headless runs
    p2 = _parm_file(state / "mav_2_1.parm")
    want2 = fleet.params(2)
    for name in (p[0] for p in PARAMS):  # integers too (REAL32)
        assert p2[name] == pytest.approx(want2[name], rel=1e-5, abs=1e-6), name
    assert not (state / "mav.parm").exists()  # only vehicle 2 was asked
    assert list(t) == ["heartbeat", "ftp_request", "ftp_nak", "request_list", "all_values"], t
    assert t["ftp_nak"] - t["ftp_request"] < 0.5  # answered at once
    assert t["request_list"] - t["ftp_nak"] < 1.5  # MAVProxy falls back at its next 1 Hz check
    assert t["all_values"] - t["request_list"] < 0.5
    print(f"\nMAVProxy headless: heartbeat -> MAVFTP open {t['ftp_request'] - t['heartbeat']:.2f} s, "
          f"NAK {t['ftp_nak'] - t['ftp_request']:.3f} s later, PARAM_REQUEST_LIST "
          f"{t['request_list'] - t['ftp_nak']:.2f} s later, all 16 values "
          f"{t['all_values'] - t['request_list']:.3f} s later")


# ----------------------------------------------------------------------------- QGroundControl
@dataclass
class Frame:
    sysid: int
    msgid: int
    payload: bytes  # MAVLink 2 payload, trailing zeros restored to ``length`` when known
    msg: Any  # the pymavlink message, None for ids pymavlink does not define


_PROTOCOL_VERSION = (300, 217, struct.Struct("<HHH8B8B"))  # id, CRC extra, layout


class QgcLink:
    """A UDP link the way QGroundControl's UDPLink works: bound to the ground-station port, it
    remembers every address that sent to it and writes each outgoing datagram to all of them
    (the vehicles sort out what is addressed to whom). Sends as QGroundControl: 255/190."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.mav = mav2.MAVLink(None, srcSystem=255, srcComponent=mav2.MAV_COMP_ID_MISSIONPLANNER)
        self.mav.robust_parsing = True
        self.peers: dict[int, tuple[str, int]] = {}
        self.frames: list[Frame] = []

    def send(self, msg: Any) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        for addr in self.peers.values():
            self.sock.sendto(buf, addr)

    def _receive(self) -> None:
        try:
            data, addr = self.sock.recvfrom(65536)
        except TimeoutError:
            return
        if len(data) < 12 or data[0] != 0xFD:
            raise AssertionError(f"not a MAVLink 2 frame from {addr}: {data[:12].hex()}")
        n, sysid = data[1], data[5]
        msgid = int.from_bytes(data[7:10], "little")
        self.peers.setdefault(sysid, addr)
        payload = bytes(data[10 : 10 + n])
        if msgid == _PROTOCOL_VERSION[0]:  # pymavlink >= 2.4.4x no longer defines it
            crc = x25crc(data[1 : 10 + n])
            crc.accumulate(bytes([_PROTOCOL_VERSION[1]]))
            assert crc.crc == int.from_bytes(data[10 + n : 12 + n], "little"), "PROTOCOL_VERSION CRC"
            self.frames.append(Frame(sysid, msgid, payload.ljust(_PROTOCOL_VERSION[2].size, b"\0"), None))
            return
        for m in self.mav.parse_buffer(data) or []:
            assert not m.get_type().startswith(("BAD_DATA", "UNKNOWN")), m
            self.frames.append(Frame(m.get_srcSystem(), m.get_msgId(), payload, m))

    def expect(self, what: str, match: Callable[[Frame], bool], since: int,
               timeout: float = 5.0) -> tuple[int, Frame]:
        deadline = time.monotonic() + timeout
        i = since
        while True:
            while i < len(self.frames):
                f = self.frames[i]
                i += 1
                if match(f):
                    return i, f
            if time.monotonic() > deadline:
                raise AssertionError(f"no {what} within {timeout} s")
            self._receive()

    def close(self) -> None:
        self.sock.close()


def _is(msgid: int, sysid: int, **fields: object) -> Callable[[Frame], bool]:
    def match(f: Frame) -> bool:
        return (f.msgid == msgid and f.sysid == sysid
                and all(getattr(f.msg, k) == v for k, v in fields.items()))
    return match


def test_qgroundcontrol_connect_sequence_each_vehicle_answers_for_itself(fleet: Fleet) -> None:
    """What QGroundControl asks each vehicle on connect (InitialConnectStateMachine: AUTOPILOT_VERSION,
    PROTOCOL_VERSION, component metadata, the parameter list, the mission; GeoFence and rally
    points only when the capabilities say so), over one link to the whole fleet; QGroundControl
    itself needs a display."""
    qgc = QgcLink(fleet.gcs_port)
    try:
        i = 0
        for s in (1, 2, 3):
            i, hb = qgc.expect(f"HEARTBEAT of {s}", _is(0, s), 0)
            assert hb.msg.get_srcComponent() == 1 and hb.msg.type == mav2.MAV_TYPE_QUADROTOR
            assert hb.msg.autopilot == mav2.MAV_AUTOPILOT_PX4
        i = len(qgc.frames)
        answers = {mav2.MAVLINK_MSG_ID_COMMAND_ACK, mav2.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                   _PROTOCOL_VERSION[0], mav2.MAVLINK_MSG_ID_PARAM_VALUE, mav2.MAVLINK_MSG_ID_MISSION_COUNT}
        for s in (1, 2, 3):
            start = i

            def request(msgid: int, s: int = s) -> Any:
                return qgc.mav.command_long_encode(s, mav2.MAV_COMP_ID_AUTOPILOT1,
                                                   mav2.MAV_CMD_REQUEST_MESSAGE, 0, msgid, 0, 0, 0, 0, 0, 0)

            ack = mav2.MAVLINK_MSG_ID_COMMAND_ACK
            qgc.send(request(mav2.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
            i, a = qgc.expect("ACK", _is(ack, s, command=mav2.MAV_CMD_REQUEST_MESSAGE), i)
            assert a.msg.result == mav2.MAV_RESULT_ACCEPTED and a.msg.target_system == 255
            i, av = qgc.expect("AUTOPILOT_VERSION", _is(mav2.MAVLINK_MSG_ID_AUTOPILOT_VERSION, s), i)
            caps = av.msg.capabilities
            assert caps & mav2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            assert caps & mav2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST  # REAL32 values
            assert not caps & mav2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            assert not caps & (mav2.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
                               | mav2.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)  # so QGC skips those
            assert av.msg.uid == s

            # unanswered, QGroundControl sets the link to MAVLink 1 ("_setMaxProtoVersion 100")
            qgc.send(request(_PROTOCOL_VERSION[0]))
            i, a = qgc.expect("ACK", _is(ack, s, command=mav2.MAV_CMD_REQUEST_MESSAGE), i)
            assert a.msg.result == mav2.MAV_RESULT_ACCEPTED
            i, pv = qgc.expect("PROTOCOL_VERSION", lambda f, s=s: f.msgid == 300 and f.sysid == s, i)
            version, lo, hi, *_ = _PROTOCOL_VERSION[2].unpack(pv.payload)
            assert (version, lo, hi) == (200, 100, 200)

            qgc.send(request(397))  # COMPONENT_METADATA: refused, QGC uses what it has built in
            i, a = qgc.expect("ACK", _is(ack, s, command=mav2.MAV_CMD_REQUEST_MESSAGE), i)
            assert a.msg.result == mav2.MAV_RESULT_UNSUPPORTED

            qgc.send(qgc.mav.param_request_list_encode(s, mav2.MAV_COMP_ID_AUTOPILOT1))
            want = fleet.params(s)
            for k, (name, typ, *_) in enumerate(PARAMS):
                i, pv = qgc.expect(name, _is(mav2.MAVLINK_MSG_ID_PARAM_VALUE, s, param_index=k), i)
                assert pv.msg.param_id == name and pv.msg.param_count == len(PARAMS)
                # every parameter a REAL32 holding its value (integers exact), which
                # QGroundControl reads as the float it is
                assert pv.msg.param_type == mav2.MAV_PARAM_TYPE_REAL32
                if typ == "i":
                    assert pv.msg.param_value == want[name]
                else:
                    assert pv.msg.param_value == pytest.approx(want[name], rel=1e-6)

            # unanswered, QGroundControl retries, then: "Mission transfer failed. Retry transfer."
            qgc.send(qgc.mav.mission_request_list_encode(s, mav2.MAV_COMP_ID_AUTOPILOT1, 0))
            i, mc = qgc.expect("MISSION_COUNT", _is(mav2.MAVLINK_MSG_ID_MISSION_COUNT, s), i)
            assert mc.msg.count == 0 and mc.msg.target_system == 255 and mc.msg.mission_type == 0

            others = [f for f in qgc.frames[start:i] if f.sysid != s and f.msgid in answers]
            assert others == [], f"vehicles other than {s} answered requests addressed to {s}"
    finally:
        qgc.close()

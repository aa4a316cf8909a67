"""MAVLink 2 signing end to end: a signed vehicle over real loopback UDP against pymavlink peers
(with the key, without, with a wrong key, replaying), a signed lockstep fleet, key files."""

from __future__ import annotations

import hashlib
import io
import itertools
import json
import math
import struct
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mav2

from bridge.mavlink.codec import FastParser, RawFrame
from bridge.mavlink.signing import (
    SIGNING_EPOCH,
    SignatureVerdict,
    SignatureVerifier,
    SigningKeyError,
    WallClockSigning,
    load_key_file,
    parse_key,
    signing_timestamp,
)
from bridge.mavlink.vehicle import TYPE_MASK_BODY_RATES, MavlinkVehicle, VehiclePorts
from bridge.net import Endpoint, UdpLink, free_udp_port
from firmware_model.params import ParamStore
from fta_hil.core.protocols import Discretisation
from fta_hil.core.scenarios import build_scenario
from fta_hil.fleet.launch import run_fleet
from fta_hil.fleet.spec import PortPlan, spec_from_scenario
from tests.helpers import FTA_HIL, free_fleet_ports, until

KEY = hashlib.sha256(b"fta-hil test passphrase").digest()  # as MAVProxy `signing key PASS`
WRONG = hashlib.sha256(b"not the passphrase").digest()
_CMD = FTA_HIL


def _now_ts() -> int:
    """A signing timestamp computed here, independently of bridge.mavlink.signing (as MAVProxy does)."""
    return int((time.time() - SIGNING_EPOCH) * 1e5)


class StaticState:
    def attitude(self) -> tuple[float, float, float, float]:
        return (1.0, 0.0, 0.0, 0.0)

    def body_rates(self) -> tuple[float, float, float]:
        return (0.0, 0.0, 0.0)


class Peer:
    """A pymavlink ground station / offboard computer on its own loopback socket, signing with
    ``key`` the way MAVProxy's ``setup_signing`` does (wall-clock initial timestamp), or not."""

    def __init__(self, sysid: int, compid: int, key: bytes | None) -> None:
        self.link = UdpLink(Endpoint("127.0.0.1", free_udp_port()))
        self.mav = mav2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 3
            self.mav.signing.timestamp = _now_ts()

    def pack(self, msg: Any) -> bytes:
        buf = bytes(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256
        return buf

    def send_raw(self, buf: bytes, to: int) -> None:
        self.link.send_to(buf, to)

    def recv_raw(self, sender: UdpLink) -> list[bytes]:
        """The datagrams waiting from ``sender`` (a vehicle's link whose only peer this is),
        read until this peer has read as many as ``sender`` has sent."""
        out: list[bytes] = []

        def all_read() -> bool:
            out.extend(self.link.recv_all())
            return self.link.received >= sender.sent

        until(all_read, 5.0, f"the {sender.sent} datagrams sent to this peer")
        return out

    def close(self) -> None:
        self.link.close()


Rig = tuple[MavlinkVehicle, dict[str, Peer], ParamStore]


@pytest.fixture
def rig() -> Iterator[Rig]:
    peers = {"good": Peer(255, 190, KEY), "unsigned": Peer(254, 190, None),
             "wrong": Peer(253, 190, WRONG), "off": Peer(3, 191, KEY)}
    ports = VehiclePorts(Endpoint("127.0.0.1", free_udp_port()),
                         Endpoint("127.0.0.1", peers["off"].link.port),
                         Endpoint("127.0.0.1", free_udp_port()),
                         Endpoint("127.0.0.1", peers["good"].link.port))
    store = ParamStore()
    v = MavlinkVehicle(3, ports, store, StaticState(), tlog=io.BytesIO(), signing_key=KEY)
    try:
        _fly(v, peers["off"])
        yield v, peers, store
    finally:
        v.close()
        for p in peers.values():
            p.close()


def _rates(p: Peer, w: tuple[float, float, float], ms: int = 7) -> bytes:
    return p.pack(p.mav.set_attitude_target_encode(ms, 3, 1, TYPE_MASK_BODY_RATES,
                                                   [1.0, 0.0, 0.0, 0.0], *w, 0.0))


def _fly(v: MavlinkVehicle, off: Peer) -> None:
    """PX4's handshake, signed: a setpoint (ignored: disarmed in Hold), OFFBOARD, arm."""
    def command(cmd: int, *params: float) -> bytes:
        return off.pack(off.mav.command_long_encode(3, 1, cmd, 0, *params, *([0.0] * (7 - len(params)))))

    _deliver(v, off, _rates(off, (0.0, 0.0, 0.0), ms=0),
             command(mav2.MAV_CMD_DO_SET_MODE, 1, 6, 0), command(mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    assert v.ready and v.setpoint.count == 1 and v.counters.setpoints_ignored == 1
    assert v.counters.commands_denied == 0 and _rejections(v) == (0, 0, 0)


def _param(p: Peer, value: float) -> bytes:
    return p.pack(p.mav.param_set_encode(3, 1, b"FTA_GAIN", value, mav2.MAV_PARAM_TYPE_REAL32))


def _deliver(v: MavlinkVehicle, peer: Peer, *bufs: bytes, link: str = "offboard") -> None:
    """Send each of ``bufs`` (one datagram each) to the vehicle's ``link`` and poll until that
    link has read them all (every datagram read by a poll is handled in it)."""
    lk = v.offboard if link == "offboard" else v.gcs
    want = lk.udp.received + len(bufs)
    for b in bufs:
        peer.send_raw(b, lk.udp.port)
    until(lambda: v.poll() >= 0 and lk.udp.received >= want, 5.0,
          f"{len(bufs)} datagram(s) read on the {link} link")


def _rejections(v: MavlinkVehicle) -> tuple[int, int, int]:
    c = v.counters
    return (c.unsigned_rejected, c.bad_signature, c.replayed)


def _accept_baseline(rig: Rig) -> None:
    """A known accepted state: setpoint (0.1, 0.2, 0.3), FTA_GAIN 2, nothing rejected."""
    v, peers, store = rig
    _deliver(v, peers["off"], _rates(peers["off"], (0.1, 0.2, 0.3)))
    _deliver(v, peers["good"], _param(peers["good"], 2.0), link="gcs")
    assert v.setpoint.omega == pytest.approx((0.1, 0.2, 0.3)) and store.get("FTA_GAIN") == 2.0
    assert v.setpoint.count == 2 and _rejections(v) == (0, 0, 0)  # the handshake's, this one


# --------------------------------------------------------------------------- (a) accepted
def test_signed_setpoint_and_param_set_from_a_keyed_peer_are_accepted(rig: Rig) -> None:
    v, peers, store = rig
    good, off = peers["good"], peers["off"]
    assert v.setpoint.count == 1 and store.get("FTA_GAIN") == 1.0  # the handshake's (ignored)
    _deliver(v, off, _rates(off, (0.1, 0.2, 0.3)))
    assert v.setpoint.count == 2 and v.setpoint.omega == pytest.approx((0.1, 0.2, 0.3))
    _deliver(v, good, _param(good, 2.5), link="gcs")
    assert store.get("FTA_GAIN") == 2.5 and v.counters.params_set == 1
    assert _rejections(v) == (0, 0, 0)
    # the answer (PARAM_VALUE) and the telemetry are signed, and verify with the key in the peer
    for k in range(100):  # one second: every stream is due once (each at its vehicle's phase)
        v.service(k * 0.01)
    bufs = good.recv_raw(v.gcs.udp)
    msgs = [m for b in bufs for m in good.mav.parse_buffer(b) or []]
    types = {m.get_type() for m in msgs}
    assert {"PARAM_VALUE", "HEARTBEAT", "ATTITUDE"} <= types, types
    assert all(m.get_signed() for m in msgs)
    frames = [f for b in bufs for f in FastParser().feed(b)]
    assert frames and all(type(f) is RawFrame and f.signed for f in frames)
    # the vehicle signs with wall-clock timestamps (a ground station accepts the stream)
    ts = [SignatureVerifier.timestamp_of(f.data) for f in frames if type(f) is RawFrame]
    assert all(abs(t - _now_ts()) < 10 * 100_000 for t in ts)
    assert all(b > a for a, b in itertools.pairwise(ts))


# --------------------------------------------------------------------------- (b) unsigned
def test_unsigned_frames_are_rejected_and_counted_as_unsigned(rig: Rig) -> None:
    v, peers, store = rig
    _accept_baseline(rig)
    bad = peers["unsigned"]
    count = v.setpoint.count
    _deliver(v, bad, _rates(bad, (-1.0, -1.0, -1.0)), _param(bad, 9.0), link="gcs")
    _deliver(v, bad, _rates(bad, (-1.0, -1.0, -1.0)))  # the hot-path message, offboard
    assert _rejections(v) == (3, 0, 0)
    assert v.setpoint.count == count and v.setpoint.omega == pytest.approx((0.1, 0.2, 0.3))
    assert store.get("FTA_GAIN") == 2.0 and v.counters.params_set == 1


# --------------------------------------------------------------------------- (c) wrong key
def test_frames_signed_with_a_wrong_key_are_bad_signatures(rig: Rig) -> None:
    v, peers, store = rig
    _accept_baseline(rig)
    bad = peers["wrong"]
    count = v.setpoint.count
    _deliver(v, bad, _rates(bad, (-1.0, -1.0, -1.0)), _param(bad, 9.0), link="gcs")
    assert _rejections(v) == (0, 2, 0)
    assert v.setpoint.count == count and v.setpoint.omega == pytest.approx((0.1, 0.2, 0.3))
    assert store.get("FTA_GAIN") == 2.0
    # an altered frame (right key, one payload bit flipped, CRC fixed up) is a bad signature too
    good = peers["good"]
    raw = bytearray(_param(good, 3.0))
    raw[10 + 1] ^= 0x01  # a byte of param_value (the payload's first field)
    crcbuf = bytes(raw[1:-15]) + bytes([mav2.MAVLink_param_set_message.crc_extra])
    struct.pack_into("<H", raw, len(raw) - 15, mav2.x25crc(crcbuf).crc)
    _deliver(v, good, bytes(raw), link="gcs")
    assert _rejections(v) == (0, 3, 0) and store.get("FTA_GAIN") == 2.0


def test_a_forged_future_timestamp_does_not_lock_out_the_genuine_sender(rig: Rig) -> None:
    # pymavlink records a stream's timestamp before checking the signature; we do not
    v, peers, _ = rig
    off = peers["off"]
    forger = Peer(3, 191, WRONG)  # the offboard computer's ids and link id, the wrong key
    try:
        forger.mav.signing.link_id = off.mav.signing.link_id
        forger.mav.signing.timestamp = _now_ts() + 10**9
        _deliver(v, forger, _rates(forger, (-1.0, -1.0, -1.0)))
        assert _rejections(v) == (0, 1, 0)
        _deliver(v, off, _rates(off, (0.4, 0.5, 0.6)))
        assert _rejections(v) == (0, 1, 0)
        assert v.setpoint.omega == pytest.approx((0.4, 0.5, 0.6))
    finally:
        forger.close()


# --------------------------------------------------------------------------- (d) replay
def test_replayed_frames_are_rejected_and_counted_as_replays(rig: Rig) -> None:
    v, peers, store = rig
    good, off = peers["good"], peers["off"]
    first_rates = _rates(off, (0.1, 0.2, 0.3))
    first_param = _param(good, 2.0)
    _deliver(v, off, first_rates)
    _deliver(v, good, first_param, link="gcs")
    _deliver(v, off, _rates(off, (0.4, 0.5, 0.6)))
    _deliver(v, good, _param(good, 3.0), link="gcs")
    count = v.setpoint.count
    assert count == 3 and store.get("FTA_GAIN") == 3.0 and _rejections(v) == (0, 0, 0)
    # byte-identical resends of frames accepted before
    _deliver(v, off, first_rates)
    _deliver(v, good, first_param, link="gcs")
    assert _rejections(v) == (0, 0, 2)
    assert v.setpoint.count == count and v.setpoint.omega == pytest.approx((0.4, 0.5, 0.6))
    assert store.get("FTA_GAIN") == 3.0
    # ... on the other link (the streams are the vehicle's, not a link's)
    _deliver(v, off, first_rates, link="gcs")
    assert _rejections(v) == (0, 0, 3) and v.setpoint.count == count
    # a correctly signed frame whose timestamp went backwards
    off.mav.signing.timestamp -= 50
    _deliver(v, off, _rates(off, (-1.0, -1.0, -1.0)))
    assert _rejections(v) == (0, 0, 4) and v.setpoint.count == count
    # a new stream more than a minute in the past (a recording replayed to a restarted vehicle)
    old = Peer(9, 1, KEY)
    try:
        old.mav.signing.timestamp = _now_ts() - 2 * 6_000_000
        _deliver(v, old, _param(old, 5.0), link="gcs")
        assert _rejections(v) == (0, 0, 5) and store.get("FTA_GAIN") == 3.0
        old.mav.signing.timestamp = _now_ts()  # the same sender, current clock: accepted
        _deliver(v, old, _param(old, 5.0), link="gcs")
        assert _rejections(v) == (0, 0, 5) and store.get("FTA_GAIN") == 5.0
    finally:
        old.close()


# --------------------------------------------------------------------------- helpers, units
def test_verifier_and_wall_clock_timestamps() -> None:
    clock = [1000]
    sig = WallClockSigning(KEY, link_id=2, clock=lambda: clock[0])
    m = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    m.signing = sig
    frames = [bytes(m.heartbeat_encode(2, 0, 0, 0, 0).pack(m)) for _ in range(3)]
    ts = [SignatureVerifier.timestamp_of(f) for f in frames]
    assert ts == [1000, 1001, 1002] and all(f[-13] == 2 for f in frames)
    clock[0] = 500  # the wall clock steps back: still strictly increasing
    assert SignatureVerifier.timestamp_of(bytes(m.heartbeat_encode(2, 0, 0, 0, 0).pack(m))) == 1003
    clock[0] = 5000
    assert SignatureVerifier.timestamp_of(bytes(m.heartbeat_encode(2, 0, 0, 0, 0).pack(m))) == 5000
    ver = SignatureVerifier(KEY, clock=lambda: 1000)
    assert [ver.check(f, 1, 1) for f in frames] == [SignatureVerdict.OK] * 3
    assert ver.check(frames[1], 1, 1) is SignatureVerdict.REPLAYED
    assert SignatureVerifier(WRONG, clock=lambda: 0).check(frames[0], 1, 1) is SignatureVerdict.BAD_SIGNATURE
    assert abs(signing_timestamp() - _now_ts()) < 100_000
    assert signing_timestamp(SIGNING_EPOCH + 1.5) == 150_000


def test_key_file_formats(tmp_path: Path) -> None:
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    hexed = tmp_path / "hex.key"
    hexed.write_text(KEY.hex().upper() + "\n")
    assert load_key_file(raw) == KEY and load_key_file(hexed) == KEY
    assert parse_key(KEY.hex().encode()) == KEY
    for data, needle in ((b"x" * 17, "holds 17 bytes"), (b"z" * 64, "not all hexadecimal"),
                         (b"", "holds 0 bytes"), (KEY + b"\n", "holds 33 bytes")):
        p = tmp_path / "bad.key"
        p.write_bytes(data)
        with pytest.raises(SigningKeyError, match=needle) as e:
            load_key_file(p)
        assert "bad.key" in str(e.value) and "32 raw bytes" in str(e.value)
    with pytest.raises(SigningKeyError, match="cannot be read"):
        load_key_file(tmp_path / "missing.key")


# --------------------------------------------------------------------------- (e) a fleet
def _spec(key_file: Path | None, duration: float = 0.3):  # type: ignore[no-untyped-def]
    sc = build_scenario("paper-global")
    proto = sc.protocol.with_discretisation(Discretisation("implicit"))
    return spec_from_scenario(sc, duration=duration, dt=0.01, transport="loopback",
                              ports=PortPlan.free(sc.graph.n), protocol=proto,
                              signing_key_file=None if key_file is None else str(key_file))


def _tlog_frames(path: Path) -> list[Any]:
    """Every frame of a tlog (records: 8-byte big-endian µs stamp, then one frame)."""
    data = path.read_bytes()
    frames: list[Any] = []
    i = 0
    while i < len(data):
        at = i + 8
        if data[at] == 0xFD:
            size = 12 + data[at + 1] + (13 if data[at + 2] & 1 else 0)
        else:
            assert data[at] == 0xFE, f"no frame at byte {at}"
            size = 8 + data[at + 1]
        got = FastParser().feed(data[at : at + size])
        assert len(got) == 1, (at, got)
        frames.append(got[0])
        i = at + size
    return frames


def test_signed_lockstep_fleet_equals_the_reference_bit_for_bit(tmp_path: Path) -> None:
    key = tmp_path / "fleet.key"
    key.write_text(KEY.hex() + "\n")
    spec = _spec(key)
    res = run_fleet(spec, tmp_path / "run")
    assert res.equal_to_reference is True and res.max_diff_to_reference == 0.0
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    sg = s["signing"]
    assert sg["enabled"] is True
    assert sg["rejected_total"] == {"unsigned_rejected": 0, "bad_signature": 0, "replayed": 0}
    assert [v["sysid"] for v in sg["vehicles"]] == [1, 2, 3]
    for v in sg["vehicles"]:
        assert (v["unsigned_rejected"], v["bad_signature"], v["replayed"]) == (0, 0, 0)
    stats = s["workers_stats"][0]["vehicles"]
    # every tick's setpoint applied, after the pre-flight's zero one (ignored: not armed yet)
    assert all(v["setpoints"] - v["setpoints_ignored"] == spec.steps for v in stats)
    assert all(v["setpoints_ignored"] >= 1 and v["armed"] and v["custom_mode"] == 0x00060000
               and v["commands_denied"] == 0 and v["arms"] == 1 for v in stats)
    # every frame on the wire (sent and received, both links) was signed
    frames = _tlog_frames(tmp_path / "run" / "tlog" / "agent2.tlog")
    assert len(frames) >= 2 * spec.steps
    assert all(type(f) is RawFrame and f.signed for f in frames)


def test_unsigned_fleet_summary_says_signing_off(tmp_path: Path) -> None:
    res = run_fleet(_spec(None, duration=0.05), tmp_path)
    assert res.equal_to_reference is True
    sg = res.summary["signing"]
    assert sg["enabled"] is False and len(sg["vehicles"]) == 3
    frames = _tlog_frames(tmp_path / "tlog" / "agent1.tlog")
    assert frames and not any(type(f) is RawFrame and f.signed for f in frames)


# --------------------------------------------------------------------------- (f) CLI
def _fta(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*_CMD, *args], cwd=cwd, capture_output=True, text=True, timeout=120,
                          check=False)


@pytest.mark.parametrize("content", [b"0123456789abcdef0", b"g" * 64, None])
def test_bad_key_file_is_exit_2_and_one_clear_line(content: bytes | None, tmp_path: Path) -> None:
    key = tmp_path / "my.key"
    if content is not None:
        key.write_bytes(content)
    for cmd in (["fleet", "--signing-key", str(key), "--out", str(tmp_path / "o")],
                ["agent", "--spec", str(tmp_path / "spec.json"), "--agents", "0",
                 "--router", "tcp/127.0.0.1:7447", "--signing-key", str(key),
                 "--out", str(tmp_path / "a")]):
        p = _fta(*cmd, cwd=tmp_path)
        assert p.returncode == 2, p.stderr
        assert "Traceback" not in p.stderr and len(p.stderr.strip().splitlines()) == 1
        assert "--signing-key" in p.stderr and "my.key" in p.stderr
        assert "32 raw bytes" in p.stderr and "64 hexadecimal" in p.stderr
        if content is None:
            assert "cannot be read" in p.stderr
        else:
            assert f"holds {len(content)} bytes" in p.stderr
    assert not (tmp_path / "o").exists()


def test_cli_signed_fleet_from_a_toml_spec(tmp_path: Path) -> None:
    (tmp_path / "k.bin").write_bytes(KEY)
    off, gcs = free_fleet_ports(3)
    (tmp_path / "fleet.toml").write_text(
        f'[fleet]\nduration = 0.2\nsigning_key = "k.bin"\nno_plots = true\nout = "o"\n'
        f"port_offset = {off}\ngcs_port = {gcs}\n")
    p = _fta("fleet", "--spec", "fleet.toml", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert "signing             on; refused: 0 unsigned, 0 bad signature, 0 replayed" in p.stdout
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["signing"]["enabled"] is True and s["equal_to_reference"] is True
    assert s["signing"]["key_file"] == str((tmp_path / "k.bin").resolve())
    spec = json.loads((tmp_path / "o" / "spec.json").read_text())
    assert KEY.hex() not in json.dumps(spec) and spec["signing_key_file"].endswith("k.bin")
    assert math.isfinite(s["wall_time_s"])

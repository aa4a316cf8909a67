"""The fuzzer (``fta-hil bench fuzz``): its frames, its oracle, small seeded runs of every target,
and regression tests for the bugs it found."""

from __future__ import annotations

import math
import random
import struct
import uuid
from collections.abc import Iterator
from typing import Any

import can
import pytest
from pymavlink.dialects.v20 import common as mav2

from bridge.mavlink.codec import FastParser, SetAttitudeTarget, encode_set_attitude_target, parse_frames
from bridge.mavlink.vehicle import TYPE_MASK_BODY_RATES, MavlinkVehicle, VehiclePorts
from bridge.mesh.can_bus import CanBus, CanConfig, open_can, state_frame
from bridge.net import Endpoint, UdpLink, free_udp_port
from firmware_model.params import PARAMS, ParamStore
from fta_hil.cli import main
from fta_hil.fuzz.can import fuzz_can
from fta_hil.fuzz.fleet import fuzz_fleet
from fta_hil.fuzz.frames import MavFuzzer, accepted_end, defuse, mav1_frame, mav2_frame
from fta_hil.fuzz.udp import fuzz_offboard, fuzz_vehicle
from fta_hil.fuzz.zenoh import fuzz_zenoh, fuzz_zenoh_decode
from tests.helpers import until


class _State:
    def attitude(self) -> tuple[float, float, float, float]:
        return (1.0, 0.0, 0.0, 0.0)

    def body_rates(self) -> tuple[float, float, float]:
        return (0.0, 0.0, 0.0)


class _Rig:
    """A vehicle (sysid 3) and a ground station that sends to its GCS port and hears it."""

    def __init__(self) -> None:
        self.gcs = UdpLink(Endpoint("127.0.0.1", free_udp_port()))
        self.off = UdpLink(Endpoint("127.0.0.1", free_udp_port()))
        ports = VehiclePorts(Endpoint("127.0.0.1", free_udp_port()),
                             Endpoint("127.0.0.1", self.off.port),
                             Endpoint("127.0.0.1", free_udp_port()),
                             Endpoint("127.0.0.1", self.gcs.port))
        self.store = ParamStore()
        self.v = MavlinkVehicle(3, ports, self.store, _State())
        self.mav = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
        self.mav.robust_parsing = True

    def send(self, data: bytes) -> None:
        self.gcs.send_to(data, self.v.gcs.udp.port)

    def pump(self, datagrams: int) -> None:
        """Poll until the vehicle's GCS link has read ``datagrams`` more."""
        want = self.v.gcs.udp.received + datagrams
        until(lambda: self.v.poll() >= 0 and self.v.gcs.udp.received >= want, 5.0,
              f"{datagrams} datagrams read")

    def replies(self, typ: str) -> list[Any]:
        """The vehicle's answers of type ``typ``: polled until there is one."""
        out: list[Any] = []

        def answered() -> bool:
            for d in self.gcs.recv_all(1000):
                out.extend(m for m in self.mav.parse_buffer(d) or [] if m.get_type() == typ)
            if not out:
                self.v.poll()
            return bool(out)

        until(answered, 5.0, f"a {typ}")
        return out

    def close(self) -> None:
        self.v.close()
        self.gcs.close()
        self.off.close()


@pytest.fixture
def rig() -> Iterator[_Rig]:
    r = _Rig()
    try:
        yield r
    finally:
        r.close()


# ---------------------------------------------------------------------------------------------
# frames and the oracle


def test_frames_are_pymavlink_frames() -> None:
    mav = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
    want = mav.param_set_encode(3, 1, b"FTA_GAIN", 2.5, mav2.MAV_PARAM_TYPE_REAL32).pack(mav)
    payload = struct.pack("<fBB16sB", 2.5, 3, 1, b"FTA_GAIN", mav2.MAV_PARAM_TYPE_REAL32)
    assert mav2_frame(23, payload, seq=0) == want
    rx = mav2.MAVLink(None)
    rx.robust_parsing = True
    (m1,) = rx.parse_buffer(mav1_frame(23, payload, seq=9, sysid=7, compid=8))
    assert m1.get_type() == "PARAM_SET" and m1.param_id == "FTA_GAIN" and m1.param_value == 2.5
    assert (m1.get_srcSystem(), m1.get_srcComponent(), m1.get_seq()) == (7, 8, 9)
    signed = mav2_frame(23, payload, incompat=1, signature=bytes(13))
    (m2,) = rx.parse_buffer(signed)
    assert m2.get_type() == "PARAM_SET" and len(signed) == len(want) + 13


def test_fuzzer_is_seeded() -> None:
    a = MavFuzzer(random.Random(5), 3)
    b = MavFuzzer(random.Random(5), 3)
    da = [a.datagram().data for _ in range(300)]
    assert da == [b.datagram().data for _ in range(300)]
    assert len(set(da)) > 250


def test_every_intact_valid_frame_is_found_by_the_parser() -> None:
    """The oracle agrees with the codec datagram by datagram: the valid frames a datagram
    claims are exactly the ones decoded (hot ids) and a corrupted one always costs a reject."""
    fz = MavFuzzer(random.Random(11), 3)
    parser = FastParser()
    found = claimed = corrupt = 0
    for _ in range(3000):
        d = fz.datagram()
        before = parser.reject_total
        frames = parser.feed(d.data[:8192])
        hot = [f for f in frames if type(f) is SetAttitudeTarget]
        want = [v for v in d.valid if v[0] == "SET_ATTITUDE_TARGET" and not v[2]]
        assert len(hot) == len(want), d.kinds
        found += len(hot)
        claimed += len(want)
        if d.corrupt:
            corrupt += 1
            assert parser.reject_total > before, d.kinds
    assert claimed == found > 300 and corrupt > 500


def test_accepted_end_and_defuse() -> None:
    good = encode_set_attitude_target(0, 255, 190, 1, 3, 1, TYPE_MASK_BODY_RATES,
                                      (1.0, 0.0, 0.0, 0.0), 0.1, 0.2, 0.3, 0.0)
    assert accepted_end(good, 0, resyncing=False) == len(good)
    assert accepted_end(good[:-1] + bytes([good[-1] ^ 1]), 0, resyncing=False) == -1
    # a cut header whose message id bytes come from the next frame: an id outside the dialect,
    # taken at its length byte; it would swallow the valid frame after it
    cut = good[:7]
    data = cut + good
    assert accepted_end(data, 0, resyncing=False) == 10 + good[1] + 2
    frames, _, _ = parse_frames(data)
    assert not any(type(f) is SetAttitudeTarget for f in frames)  # swallowed: by design
    parts, kinds = [cut, good], ["truncate", "valid"]
    defuse(parts, kinds, random.Random(0))
    assert kinds == ["magic", "valid"] and parts[1] == good and parts[0][0] not in (0xFD, 0xFE)
    frames, _, rej = parse_frames(b"".join(parts))
    assert [type(f) for f in frames] == [SetAttitudeTarget] and rej.bad_magic == 1


# ---------------------------------------------------------------------------------------------
# known-bad input, counted by kind


def test_known_bad_frames_are_counted_by_kind(rig: _Rig) -> None:
    def sat(seq: int, rates: tuple[float, float, float] = (0.1, 0.2, 0.3), mask: int = 192) -> bytes:
        return encode_set_attitude_target(seq, 255, 190, 1000 + seq, 3, 1, mask,
                                          (1.0, 0.0, 0.0, 0.0), *rates, 0.0)

    bad_crc = [sat(k)[:-1] + bytes([sat(k)[-1] ^ 0x5A]) for k in range(5)]
    truncated = [sat(k)[:20] for k in range(3)]
    incompat = [sat(k)[:2] + b"\x04" + sat(k)[3:] for k in range(2)]
    magic = [b"\x00" + sat(k)[1:] for k in range(4)]
    valid = [sat(k) for k in range(6)]
    refused = [sat(10, (math.nan, 0.0, 0.0)), sat(11, (0.0, math.inf, 0.0)), sat(12, mask=1)]
    def command(cmd: int, p1: float, p2: float = 0.0) -> bytes:
        data: bytes = rig.mav.command_long_encode(3, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0).pack(rig.mav)
        return data

    # PX4's handshake first (a setpoint, OFFBOARD, arm), so that valid setpoints are applied
    fly = [sat(99, (0.0, 0.0, 0.0)), command(mav2.MAV_CMD_DO_SET_MODE, 1, 6),
           command(mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1)]
    sent = fly + bad_crc + truncated + incompat + magic + [b""] + valid + refused
    for d in sent:
        rig.send(d)
    rig.pump(len(sent))
    assert rig.v.ready
    st = rig.v.gcs.parser.stats
    assert (st.bad_crc, st.truncated, st.bad_incompat, st.bad_magic) == (5, 3, 2, 4)
    c = rig.v.counters
    assert c.bad_frames == 14 and c.setpoints == 7 and c.setpoints_rejected == 3
    assert c.setpoints_ignored == 1  # the handshake's, before the vehicle was armed in OFFBOARD
    assert c.by_type["SET_ATTITUDE_TARGET"] == 10 and c.received == 12
    assert rig.v.setpoint.omega == pytest.approx((0.1, 0.2, 0.3), abs=1e-7)
    assert rig.v.setpoint.time_boot_ms == 1005


def test_params_stay_in_range_and_param_read_still_answers(rig: _Rig) -> None:
    m = rig.mav
    n = 0
    for row in PARAMS:
        for value in (math.nan, math.inf, -math.inf, float(row[4]) * 2 + 1, float(row[3]) - 1):
            rig.send(m.param_set_encode(3, 1, str(row[0]).encode(), value,
                                        mav2.MAV_PARAM_TYPE_REAL32).pack(m))
            n += 1
    rig.send(m.param_set_encode(3, 1, b"\xff\xfeNOPE", 1.0, mav2.MAV_PARAM_TYPE_REAL32).pack(m))
    rig.pump(n + 1)
    assert rig.v.counters.params_rejected == n + 1 and rig.v.counters.params_set == 0
    assert list(rig.store.values) == [float(p[2]) for p in PARAMS]
    rig.gcs.recv_all(100_000)
    rig.send(m.param_request_read_encode(3, 1, b"FTA_GAIN", -1).pack(m))
    (pv,) = rig.replies("PARAM_VALUE")
    assert pv.param_id == "FTA_GAIN" and pv.param_value == 1.0 and pv.param_count == len(PARAMS)


# ---------------------------------------------------------------------------------------------
# regressions: the bugs the fuzzer found


@pytest.mark.parametrize(("cmd", "p1", "result"), [
    (mav2.MAV_CMD_SET_MESSAGE_INTERVAL, math.nan, mav2.MAV_RESULT_DENIED),
    (mav2.MAV_CMD_SET_MESSAGE_INTERVAL, -math.inf, mav2.MAV_RESULT_DENIED),
    (mav2.MAV_CMD_REQUEST_MESSAGE, math.inf, mav2.MAV_RESULT_UNSUPPORTED),
    (mav2.MAV_CMD_REQUEST_MESSAGE, math.nan, mav2.MAV_RESULT_UNSUPPORTED),
])
def test_command_long_with_non_finite_message_id_is_answered_not_raised(
        rig: _Rig, cmd: int, p1: float, result: int) -> None:
    """Found by the fuzzer: ``int(msg.param1)`` raised ValueError/OverflowError out of
    ``poll`` (and lost the rest of the datagrams read with it)."""
    m = rig.mav
    frame = m.command_long_encode(3, 1, cmd, 0, p1, 40_000.0, 0, 0, 0, 0, 0).pack(m)
    follow = encode_set_attitude_target(1, 255, 190, 77, 3, 1, TYPE_MASK_BODY_RATES,
                                        (1.0, 0.0, 0.0, 0.0), 0.5, 0.0, 0.0, 0.0)
    rig.send(frame + follow)  # the frame after it in the same datagram is still handled
    rig.pump(1)
    (ack,) = rig.replies("COMMAND_ACK")
    assert ack.command == cmd and ack.result == result
    assert rig.v.counters.commands == 1 and rig.v.setpoint.time_boot_ms == 77


def test_can_foreign_frame_does_not_stall_a_poll() -> None:
    """Found by the fuzzer: on the virtual interface python-can's software filter made
    ``recv(timeout=0)`` return None at a frame of another protocol, so one foreign frame left
    every frame behind it queued until a later poll."""
    ch = "t" + uuid.uuid4().hex
    bus = CanBus(CanConfig(interface="virtual", channel=ch, heartbeat_thread=False))
    raw = open_can("virtual", ch)
    try:
        bus.attach(0, [1])
        raw.send(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False))
        for k in range(5):
            raw.send(state_frame(1, 0, k, k, (0.1, 0.2, 0.3)))
        got = bus.poll(0)
        assert [(m.sender, m.tick, m.seq) for m in got] == [(1, 4, 4)]
        assert bus.counters == {"accepted": 5}  # the foreign frame: dropped, uncounted
    finally:
        bus.close()
        raw.shutdown()


# ---------------------------------------------------------------------------------------------
# small seeded runs of every target


def test_fuzz_vehicle_gcs_small() -> None:
    rep = fuzz_vehicle(3000, seed=1, link="gcs")
    assert rep.ok, rep.failures
    assert rep.frames >= 3000 and rep.datagrams > 500
    assert rep.counters["received"] == rep.valid_sent > 1000  # every intact frame, no more
    assert rep.rejects["vehicle.bad_frames"] > rep.counters["sent.bad_crc"] > 50
    assert any("clean PARAM_REQUEST_READ" in n for n in rep.notes)


def test_fuzz_offboard_link_small() -> None:
    rep = fuzz_offboard(2000, seed=2)
    assert rep.ok, rep.failures
    assert rep.counters["samples"] > 300 and rep.rejects["offboard.bad"] > 300


def test_fuzz_can_small() -> None:
    rep = fuzz_can(2048, seed=3)
    assert rep.ok, rep.failures
    assert rep.frames == 2048
    # every frame of this fleet's id space landed in exactly one counter
    counted = sum(rep.rejects.values()) - rep.rejects.get("resync", 0) + rep.counters["accepted"]
    assert counted == rep.counters["counted_expected"] > 1000
    for kind in ("dlc", "tail", "kind", "frame", "own_id", "ignored"):
        assert rep.rejects.get(kind, 0) > 0, kind


def test_fuzz_zenoh_small() -> None:
    dec = fuzz_zenoh_decode(3000, seed=4)
    assert dec.ok and set(dec.rejects) == {"length", "version", "flags"}
    assert dec.counters["decoded"] + sum(dec.rejects.values()) == 3000
    rep = fuzz_zenoh(600, seed=4)
    assert rep.ok, rep.failures
    assert rep.frames == 600
    for kind in ("length", "version", "flags", "sender", "nonfinite", "range"):
        assert rep.rejects.get(kind, 0) > 0, kind


def test_fuzzed_lockstep_fleet_equals_the_reference_and_converges() -> None:
    rep = fuzz_fleet(250, seed=5)
    assert rep.ok, rep.failures
    assert rep.counters["ticks"] == 250 and rep.counters["bit_equal_to_reference"] == 1
    assert rep.datagrams == 250 * 3 * 4 and rep.rejects["vehicle.bad_frames"] > 500


def test_cli_bench_fuzz(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "fuzz", "--count", "3"]) == 2
    assert "--count = 3" in capsys.readouterr().err
    assert main(["bench", "fuzz", "--quick", "--count", "300", "--seed", "7"]) == 0
    out = capsys.readouterr().out
    assert "fuzz, seed 7" in out and "verdict: PASS" in out and "vehicle/offboard" in out

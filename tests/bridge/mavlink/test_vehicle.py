"""A MAVLink vehicle over real loopback UDP, driven by a pymavlink ground station and offboard link."""

from __future__ import annotations

import io
import math
import struct
from collections.abc import Iterator
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mav2

from bridge.mavlink.vehicle import TYPE_MASK_BODY_RATES, MavlinkVehicle, VehiclePorts, euler_zyx
from bridge.net import Endpoint, UdpLink, free_udp_port
from firmware_model.params import PARAMS, ParamStore
from tests.helpers import until


class StaticState:
    def __init__(self) -> None:
        a = 0.4
        self.q = (math.cos(a / 2), math.sin(a / 2), 0.0, 0.0)  # roll 0.4 rad

    def attitude(self) -> tuple[float, float, float, float]:
        return self.q

    def body_rates(self) -> tuple[float, float, float]:
        return (0.1, -0.2, 0.3)


class Peer:
    """A pymavlink endpoint (GCS sysid 255 or offboard controller) on its own UDP socket."""

    def __init__(self, sysid: int, compid: int) -> None:
        self.link = UdpLink(Endpoint("127.0.0.1", free_udp_port()))
        self.mav = mav2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True

    def send(self, msg: Any, to: int) -> None:
        self.link.send_to(msg.pack(self.mav), to)

    def recv(self, vehicle: MavlinkVehicle, t: float | None = None) -> list[Any]:
        """What the vehicle has sent this peer, answers included: polls the vehicle until it has
        read every datagram this peer sent it (each is handled by the poll that reads it) and
        reads until this peer has every datagram the vehicle's link to it has sent."""
        link = vehicle.offboard if vehicle.offboard.udp.remote == self.link.local else vehicle.gcs
        out: list[Any] = []

        def all_in() -> bool:
            vehicle.poll(t)
            for d in self.link.recv_all():
                out.extend(m for m in self.mav.parse_buffer(d) or [] if m.get_type() != "BAD_DATA")
            return link.udp.received >= self.link.sent and self.link.received >= link.udp.sent

        until(all_in, 5.0, f"the exchange with the vehicle's {link.name} link")
        return out

    def close(self) -> None:
        self.link.close()


Rig = tuple[MavlinkVehicle, "Peer", "Peer", ParamStore]


@pytest.fixture
def rig() -> Iterator[tuple[MavlinkVehicle, Peer, Peer, ParamStore]]:
    gcs = Peer(255, mav2.MAV_COMP_ID_MISSIONPLANNER)
    off = Peer(250, mav2.MAV_COMP_ID_ONBOARD_COMPUTER)
    ports = VehiclePorts(Endpoint("127.0.0.1", free_udp_port()), Endpoint("127.0.0.1", off.link.port),
                         Endpoint("127.0.0.1", free_udp_port()), Endpoint("127.0.0.1", gcs.link.port))
    store = ParamStore()
    v = MavlinkVehicle(3, ports, store, StaticState(), tlog=io.BytesIO())
    try:
        yield v, gcs, off, store
    finally:
        v.close()
        gcs.close()
        off.close()


def _of(msgs: list[Any], typ: str) -> list[Any]:
    return [m for m in msgs if m.get_type() == typ]


def test_telemetry_streams_on_both_links(rig: Rig) -> None:
    v, gcs, off, _ = rig
    for k in range(100):  # one second: vehicle 3's 1 Hz streams are due at 0.236 s (its phase)
        v.service(k * 0.01)
    for peer in (gcs, off):
        msgs = peer.recv(v)
        hb = _of(msgs, "HEARTBEAT")
        assert len(hb) == 1 and hb[0].get_srcSystem() == 3 and hb[0].get_srcComponent() == 1
        assert hb[0].type == mav2.MAV_TYPE_QUADROTOR and hb[0].autopilot == mav2.MAV_AUTOPILOT_GENERIC
        aq = _of(msgs, "ATTITUDE_QUATERNION")[0]
        assert (aq.q1, aq.q2, aq.q3, aq.q4) == pytest.approx(StaticState().q, abs=1e-7)
        assert (aq.rollspeed, aq.pitchspeed, aq.yawspeed) == pytest.approx((0.1, -0.2, 0.3), abs=1e-7)
        att = _of(msgs, "ATTITUDE")[0]
        assert (att.roll, att.pitch, att.yaw) == pytest.approx((0.4, 0.0, 0.0), abs=1e-6)
        assert _of(msgs, "SYS_STATUS") and _of(msgs, "ATTITUDE_TARGET")


def test_stream_rates_and_set_message_interval(rig: Rig) -> None:
    v, gcs, _, _ = rig
    counts: dict[str, int] = {}
    for k in range(100):  # one simulated second at 100 Hz service
        v.service(k * 0.01)
    for m in gcs.recv(v):
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    # PX4's "normal" link rates: ATTITUDE 15 Hz, ATTITUDE_QUATERNION 10 Hz, ATTITUDE_TARGET 2 Hz
    assert counts["HEARTBEAT"] == 1 and counts["SYS_STATUS"] == 1
    assert counts["ATTITUDE_QUATERNION"] == 10 and counts["ATTITUDE_TARGET"] == 2
    assert counts["ATTITUDE"] == 15
    cmd = gcs.mav.command_long_encode(3, 1, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                      mav2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 40_000, 0, 0, 0, 0, 0)
    gcs.send(cmd, v.gcs.udp.port)
    ack = _of(gcs.recv(v), "COMMAND_ACK")
    assert ack[0].command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL and ack[0].result == mav2.MAV_RESULT_ACCEPTED
    counts = {}
    for k in range(100, 400):  # three simulated seconds
        v.service(k * 0.01)
    for m in gcs.recv(v):
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    assert counts["ATTITUDE_QUATERNION"] in (75, 76)  # 25 Hz, phase set by the command
    assert counts["ATTITUDE"] == 45  # unchanged
    assert counts["HEARTBEAT"] == 3
    bad = gcs.mav.command_long_encode(3, 1, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 9999, 1000, 0, 0, 0, 0, 0)
    gcs.send(bad, v.gcs.udp.port)
    assert _of(gcs.recv(v), "COMMAND_ACK")[0].result == mav2.MAV_RESULT_DENIED


def test_param_protocol(rig: Rig) -> None:
    v, gcs, _, store = rig
    port = v.gcs.udp.port
    gcs.send(gcs.mav.param_request_list_encode(3, 1), port)
    vals = _of(gcs.recv(v), "PARAM_VALUE")
    assert [p.param_index for p in vals] == list(range(len(PARAMS)))
    assert all(p.param_count == len(PARAMS) for p in vals)
    by = {p.param_id: p for p in vals}
    assert by["FTA_GAIN"].param_value == 1.0 and by["FTA_GAIN"].param_type == mav2.MAV_PARAM_TYPE_REAL32
    div = by["FTA_RATE_DIV"]
    assert div.param_type == mav2.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", div.param_value))[0] == 1  # bytewise, as PX4

    gcs.send(gcs.mav.param_set_encode(3, 1, b"FTA_GAIN", 2.5, mav2.MAV_PARAM_TYPE_REAL32), port)
    pv = _of(gcs.recv(v), "PARAM_VALUE")
    assert pv[0].param_id == "FTA_GAIN" and pv[0].param_value == 2.5 and store.get("FTA_GAIN") == 2.5

    gcs.send(gcs.mav.param_set_encode(3, 1, b"FTA_GAIN", 1000.0, mav2.MAV_PARAM_TYPE_REAL32), port)
    msgs = gcs.recv(v)
    assert _of(msgs, "PARAM_VALUE")[0].param_value == 2.5  # unchanged value echoed
    assert _of(msgs, "STATUSTEXT")[0].text == "FTA_GAIN=1000 refused: [1e-06,100]"
    assert store.get("FTA_GAIN") == 2.5 and v.counters.params_rejected == 1

    four = struct.unpack("<f", struct.pack("<i", 4))[0]
    gcs.send(gcs.mav.param_set_encode(3, 1, b"FTA_RATE_DIV", four, mav2.MAV_PARAM_TYPE_INT32), port)
    gcs.recv(v)
    assert store.get("FTA_RATE_DIV") == 4.0

    gcs.send(gcs.mav.param_set_encode(3, 1, b"NO_SUCH", 1.0, mav2.MAV_PARAM_TYPE_REAL32), port)
    assert "unknown parameter NO_SUCH" in _of(gcs.recv(v), "STATUSTEXT")[0].text

    gcs.send(gcs.mav.param_request_read_encode(3, 1, b"FTA_GAIN", -1), port)
    assert _of(gcs.recv(v), "PARAM_VALUE")[0].param_value == 2.5
    gcs.send(gcs.mav.param_set_encode(7, 1, b"FTA_GAIN", 3.0, mav2.MAV_PARAM_TYPE_REAL32), port)
    assert not _of(gcs.recv(v), "PARAM_VALUE") and store.get("FTA_GAIN") == 2.5


def test_commands_autopilot_version_unsupported_and_ftp(rig: Rig) -> None:
    v, gcs, _, _ = rig
    port = v.gcs.udp.port
    gcs.send(gcs.mav.command_long_encode(3, 1, mav2.MAV_CMD_REQUEST_MESSAGE, 0,
                                         mav2.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0), port)
    msgs = gcs.recv(v)
    assert _of(msgs, "COMMAND_ACK")[0].result == mav2.MAV_RESULT_ACCEPTED
    av = _of(msgs, "AUTOPILOT_VERSION")[0]
    assert av.capabilities & mav2.MAV_PROTOCOL_CAPABILITY_MAVLINK2 and av.uid == 3
    gcs.send(gcs.mav.command_long_encode(3, 1, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                         1, 0, 0, 0, 0, 0, 0), port)
    ack = _of(gcs.recv(v), "COMMAND_ACK")[0]
    assert ack.command == mav2.MAV_CMD_COMPONENT_ARM_DISARM and ack.result == mav2.MAV_RESULT_UNSUPPORTED
    req = bytearray(251)
    struct.pack_into("<HBBBBBB", req, 0, 7, 0, 4, 14, 0, 0, 0)  # OpenFileRO "@PARAM/param.pck"
    gcs.send(gcs.mav.file_transfer_protocol_encode(0, 3, 1, list(req)), port)
    ftp = _of(gcs.recv(v), "FILE_TRANSFER_PROTOCOL")[0]
    p = bytes(ftp.payload)
    assert p[3] == 129 and p[5] == 4 and p[12] == 10 and struct.unpack_from("<H", p)[0] == 8


@pytest.mark.parametrize("reader", ["poll", "take_setpoint"])
def test_setpoints_offboard_loss_and_recovery(rig: Rig, reader: str) -> None:
    """The same checks whichever way the setpoint is read: poll() (the general path) or
    take_setpoint() (the real-time loop's single-frame fast path)."""
    v, gcs, off, _ = rig
    port = v.offboard.udp.port

    def setpoint(t: float, rates: tuple[float, float, float], mask: int = TYPE_MASK_BODY_RATES) -> None:
        ms = int(t * 1000)
        msg = off.mav.set_attitude_target_encode(ms, 3, 1, mask, [1, 0, 0, 0], *rates, 0.0)
        off.send(msg, port)
        if reader == "poll":
            off.recv(v, t=t)
            return
        handled = v.counters.setpoints + v.counters.setpoints_rejected

        def read() -> bool:
            v.take_setpoint(ms, t)
            return v.counters.setpoints + v.counters.setpoints_rejected > handled

        until(read, 5.0, "the setpoint read by take_setpoint")

    v.service(0.0)
    assert v.offboard_lost and v.applied_rates() == (0.0, 0.0, 0.0)
    setpoint(0.1, (0.5, -0.25, 0.125))
    v.service(0.1)
    assert not v.offboard_lost
    assert v.applied_rates() == pytest.approx((0.5, -0.25, 0.125), abs=1e-7)
    setpoint(0.2, (1.0, 1.0, 1.0), mask=TYPE_MASK_BODY_RATES | 1)  # rates ignored: refused
    assert v.counters.setpoints_rejected == 1 and v.applied_rates()[0] == pytest.approx(0.5)
    setpoint(0.3, (math.nan, 0.0, 0.0))
    assert v.counters.setpoints_rejected == 2
    setpoint(0.35, (0.0, -3e38, 0.0))  # finite but beyond max_body_rate (100 rad/s): refused
    setpoint(0.36, (0.0, 0.0, 100.5))
    assert v.counters.setpoints_rejected == 4 and v.applied_rates()[1] == pytest.approx(-0.25)
    texts = [m.text for m in _of(gcs.recv(v), "STATUSTEXT")]
    assert "SET_ATT_TGT type_mask=193: rates ignored, bits 0-2" in texts
    assert "SET_ATT_TGT rate nan rad/s refused: |w|<=100" in texts
    assert "SET_ATT_TGT rate -3e+38 rad/s refused: |w|<=100" in texts
    assert "SET_ATT_TGT rate 100 rad/s refused: |w|<=100" in texts  # 100.5 at 3 digits
    v.service(1.05)
    assert not v.offboard_lost
    v.service(1.2)  # 1.1 s since the last accepted setpoint at 0.1 s
    assert v.offboard_lost and v.applied_rates() == (0.0, 0.0, 0.0)
    texts = [m.text for m in _of(gcs.recv(v), "STATUSTEXT")]
    assert any("offboard lost" in t for t in texts)
    setpoint(1.3, (0.0, 0.0, 0.2))
    assert not v.offboard_lost and v.applied_rates()[2] == pytest.approx(0.2)
    assert any("resumed" in m.text for m in _of(gcs.recv(v), "STATUSTEXT"))


def test_take_setpoint_counts_and_logs_as_poll_does(rig: Rig) -> None:
    """take_setpoint's fast path: a setpoint for another system is counted and not applied,
    a corrupt datagram is counted, and every datagram read is in the tlog."""
    v, _, off, _ = rig
    port = v.offboard.udp.port
    sent = []

    def put(data: bytes) -> None:
        off.link.send_to(data, port)
        sent.append(data)

    def sat(ms: int, target: int, p: float) -> bytes:
        frame: bytes = off.mav.set_attitude_target_encode(
            ms, target, 1, TYPE_MASK_BODY_RATES, [1, 0, 0, 0], p, 0.0, 0.0, 0.0).pack(off.mav)
        return frame

    put(sat(10, 9, 0.5))  # for system 9: not ours
    bad = bytearray(sat(20, 3, 0.5))
    bad[-3] ^= 0x10
    put(bytes(bad))
    put(sat(30, 0, 0.75))  # target 0: broadcast, ours too
    until(lambda: v.take_setpoint(30, 0.03), 5.0, "the setpoint stamped 30 ms")
    c = v.counters
    assert (c.wrong_target, c.bad_frames, c.setpoints, c.received) == (1, 1, 1, 2)
    assert v.setpoint.time_boot_ms == 30 and v.applied_rates()[0] == pytest.approx(0.75)
    log = v.tlog.getvalue()  # type: ignore[union-attr]
    assert all(d in log for d in sent)


def test_garbage_is_counted_and_the_tlog_records_traffic(rig: Rig) -> None:
    v, gcs, _, _ = rig
    gcs.link.send_to(b"\xfd\x09\x00\x00\x00garbage-frame-with-bad-crc", v.gcs.udp.port)
    gcs.link.send_to(bytes(range(256)), v.gcs.udp.port)
    until(lambda: v.poll() >= 0 and v.gcs.udp.received == 2, 5.0, "both datagrams read")
    assert v.counters.bad_frames >= 1 and v.counters.received == 0
    v.service(0.0)
    buf = v.tlog.getvalue()  # type: ignore[union-attr]
    # each record: 8-byte big-endian microseconds, then the packet
    us = struct.unpack(">Q", buf[:8])[0]
    assert us == 0 and buf[8] == 0xFD


def test_euler_matches_scipy() -> None:
    from scipy.spatial.transform import Rotation

    r = Rotation.from_euler("ZYX", [0.7, -0.3, 1.1])
    x, y, z, w = r.as_quat()
    roll, pitch, yaw = euler_zyx(w, x, y, z)
    assert (yaw, pitch, roll) == pytest.approx((0.7, -0.3, 1.1), abs=1e-12)


def test_ports_follow_px4_and_refuse_non_loopback() -> None:
    p = VehiclePorts.px4(2)
    assert (p.offboard_local.port, p.offboard_remote.port, p.gcs_local.port, p.gcs_remote.port) == (
        14582, 14542, 18572, 14550)
    with pytest.raises(ValueError, match="not a loopback address"):
        VehiclePorts.px4(0, host="192.0.2.5")  # TEST-NET-1, never contacted
    with pytest.raises(ValueError, match="port = 70000"):
        Endpoint("127.0.0.1", 70000)
    assert str(Endpoint.parse("[::1]:14550")) == "[::1]:14550"


def test_take_reads_until_the_stamped_sample_and_setpoint() -> None:
    """OffboardLink.take and MavlinkVehicle.take_setpoint (the real-time chain's reads): they
    drain a backlog up to the stamp asked for, skip other frames (a HEARTBEAT), and stop at
    an empty socket."""
    from bridge.mavlink.offboard import OffboardLink

    veh_port, off_port = free_udp_port(), free_udp_port()
    ports = VehiclePorts(Endpoint("127.0.0.1", veh_port), Endpoint("127.0.0.1", off_port),
                         Endpoint("127.0.0.1", free_udp_port()), Endpoint("127.0.0.1", free_udp_port()))
    v = MavlinkVehicle(3, ports, ParamStore(), StaticState())
    off = OffboardLink(3, Endpoint("127.0.0.1", off_port), Endpoint("127.0.0.1", veh_port))
    try:
        assert off.take(10) is None  # empty socket
        for ms in (10, 20, 30):
            v.time_s = ms / 1000.0
            v.send_attitude_quaternion(only="offboard")
        v.send_heartbeat()
        s = off.take(20)
        assert s is not None and s.time_boot_ms == 20 and off.samples == 2
        s = off.take(40)  # 30 is the newest; the heartbeat behind it read, then empty
        assert s is not None and s.time_boot_ms == 30 and off.heartbeats == 1
        assert off.take(40) is None
        assert not v.take_setpoint(50)
        for ms in (40, 50):
            off.send_rates(ms, (0.1 * ms, 0.0, 0.0))
        assert v.take_setpoint(40) and v.setpoint.count == 1
        assert v.take_setpoint(50) and v.applied_rates()[0] == pytest.approx(5.0)
        assert not v.take_setpoint(60) and v.setpoint.count == 2
    finally:
        off.close()
        v.close()

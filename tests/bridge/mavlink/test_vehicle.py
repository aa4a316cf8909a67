"""A MAVLink vehicle over real loopback UDP, driven by a pymavlink ground station and offboard link."""

from __future__ import annotations

import io
import math
import struct
from collections.abc import Iterator
from typing import Any

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav2

from bridge.mavlink.vehicle import (
    CUSTOM_MODE_HOLD,
    CUSTOM_MODE_OFFBOARD,
    TYPE_MASK_BODY_RATES,
    MavlinkVehicle,
    VehiclePorts,
    euler_zyx,
)
from bridge.net import Endpoint, UdpLink, free_udp_port
from firmware_model.params import PARAMS, ParamStore
from tests.helpers import until

OFFBOARD_BASE = 1 | 4 | 8 | 16  # CUSTOM_MODE_ENABLED, AUTO, GUIDED, STABILIZE (PX4's heartbeat)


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


def _command(peer: Peer, v: MavlinkVehicle, cmd: int, *params: float, t: float | None = None) -> Any:
    """COMMAND_LONG ``cmd`` (params 1.. ; the rest 0) from ``peer``; the vehicle's COMMAND_ACK
    and STATUSTEXTs (as texts), in a tuple."""
    p = [*params, *([0.0] * (7 - len(params)))]
    port = v.offboard.udp.port if v.offboard.udp.remote == peer.link.local else v.gcs.udp.port
    peer.send(peer.mav.command_long_encode(3, 1, cmd, 0, *p), port)
    msgs = peer.recv(v, t)
    acks = _of(msgs, "COMMAND_ACK")
    assert len(acks) == 1 and acks[0].command == cmd, msgs
    return acks[0], [m.text for m in _of(msgs, "STATUSTEXT")]


def _setpoint(off: Peer, v: MavlinkVehicle, t: float, rates: tuple[float, float, float]) -> None:
    """SET_ATTITUDE_TARGET stamped ``t`` (ms) from the offboard peer, read by the vehicle at ``t``."""
    off.send(off.mav.set_attitude_target_encode(round(t * 1000), 3, 1, TYPE_MASK_BODY_RATES,
                                                [1, 0, 0, 0], *rates, 0.0), v.offboard.udp.port)
    off.recv(v, t=t)


def _heartbeat(peer: Peer, v: MavlinkVehicle) -> Any:
    """The HEARTBEAT the vehicle sends now (on every link), as ``peer`` reads it (after any
    older one still on its way to ``peer``)."""
    v.send_heartbeat()
    hb = _of(peer.recv(v), "HEARTBEAT")
    assert hb
    return hb[-1]


def _fly(v: MavlinkVehicle, off: Peer, t: float) -> None:
    """PX4's handshake, as MAVSDK does it: a setpoint, OFFBOARD, arm."""
    _setpoint(off, v, t, (0.0, 0.0, 0.0))
    ack, _ = _command(off, v, mav2.MAV_CMD_DO_SET_MODE, 1, 6, 0, t=t)
    assert ack.result == mav2.MAV_RESULT_ACCEPTED
    ack, _ = _command(off, v, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1, t=t)
    assert ack.result == mav2.MAV_RESULT_ACCEPTED and v.ready


def test_telemetry_streams_on_both_links(rig: Rig) -> None:
    v, gcs, off, _ = rig
    for k in range(100):  # one second: vehicle 3's 1 Hz streams are due at 0.236 s (its phase)
        v.service(k * 0.01)
    for peer in (gcs, off):
        msgs = peer.recv(v)
        hb = _of(msgs, "HEARTBEAT")
        assert len(hb) == 1 and hb[0].get_srcSystem() == 3 and hb[0].get_srcComponent() == 1
        assert hb[0].type == mav2.MAV_TYPE_QUADROTOR and hb[0].autopilot == mav2.MAV_AUTOPILOT_PX4
        # boots disarmed in Hold (PX4 AUTO LOITER: main 4, sub 3), as MAVProxy names it
        assert hb[0].custom_mode == CUSTOM_MODE_HOLD == 0x03040000 and hb[0].base_mode == OFFBOARD_BASE
        assert mavutil.mode_string_v10(hb[0]) == "LOITER"
        assert hb[0].system_status == mav2.MAV_STATE_STANDBY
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
    # every parameter a REAL32 holding its value, integers too (exact: their maxima < 2^24)
    assert all(p.param_type == mav2.MAV_PARAM_TYPE_REAL32 for p in vals)
    assert (by["FTA_RATE_DIV"].param_value, by["FTA_STALE_TCK"].param_value) == (1.0, 50.0)
    assert by["FTA_PROTOCOL"].param_value == 1.0
    assert all(float(row[4]) < 2**24 and float(row[3]) > -(2**24) for row in PARAMS if row[1] == "i")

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
    pv = _of(gcs.recv(v), "PARAM_VALUE")  # bytewise INT32 still understood; answered as REAL32
    assert store.get("FTA_RATE_DIV") == 4.0 and pv[0].param_value == 4.0
    gcs.send(gcs.mav.param_set_encode(3, 1, b"FTA_RATE_DIV", 6.0, mav2.MAV_PARAM_TYPE_REAL32), port)
    pv = _of(gcs.recv(v), "PARAM_VALUE")  # an integer as a REAL32 (MAVProxy, MAVSDK's float)
    assert store.get("FTA_RATE_DIV") == 6.0 and pv[0].param_value == 6.0
    gcs.send(gcs.mav.param_set_encode(3, 1, b"FTA_RATE_DIV", 2.5, mav2.MAV_PARAM_TYPE_REAL32), port)
    msgs = gcs.recv(v)  # not integral: refused, the value in force echoed
    assert _of(msgs, "STATUSTEXT")[0].text == "FTA_RATE_DIV=2.5 refused: [1,10000]"
    assert _of(msgs, "PARAM_VALUE")[0].param_value == 6.0 and store.get("FTA_RATE_DIV") == 6.0
    assert v.counters.params_rejected == 2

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
    assert av.capabilities & mav2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    assert not av.capabilities & mav2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    ack, _ = _command(gcs, v, mav2.MAV_CMD_NAV_TAKEOFF)
    assert ack.result == mav2.MAV_RESULT_UNSUPPORTED and v.counters.unsupported_commands == 1
    req = bytearray(251)
    struct.pack_into("<HBBBBBB", req, 0, 7, 0, 4, 14, 0, 0, 0)  # OpenFileRO "@PARAM/param.pck"
    gcs.send(gcs.mav.file_transfer_protocol_encode(0, 3, 1, list(req)), port)
    ftp = _of(gcs.recv(v), "FILE_TRANSFER_PROTOCOL")[0]
    p = bytes(ftp.payload)
    assert p[3] == 129 and p[5] == 4 and p[12] == 10 and struct.unpack_from("<H", p)[0] == 8


@pytest.mark.parametrize("reader", ["poll", "take_setpoint"])
def test_setpoints_fly_only_armed_in_offboard_and_offboard_loss_holds(rig: Rig, reader: str) -> None:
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
    assert not v.ready and v.applied_rates() == (0.0, 0.0, 0.0)
    # disarmed in Hold: valid setpoints ignored (counted), zero rates, but stamp and signal kept
    setpoint(0.05, (0.5, -0.25, 0.125))
    assert v.counters.setpoints_ignored == 1 and v.applied_rates() == (0.0, 0.0, 0.0)
    assert v.setpoint.time_boot_ms == 50 and v.setpoint.received_at == 0.05
    # armed but still in Hold: ignored too
    ack, _ = _command(off, v, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1, t=0.06)
    assert ack.result == mav2.MAV_RESULT_ACCEPTED and v.armed and not v.ready
    setpoint(0.07, (0.5, -0.25, 0.125))
    assert v.counters.setpoints_ignored == 2 and v.applied_rates() == (0.0, 0.0, 0.0)
    ack, _ = _command(off, v, mav2.MAV_CMD_DO_SET_MODE, 1, 6, 0, t=0.08)
    assert ack.result == mav2.MAV_RESULT_ACCEPTED and v.ready
    assert v.applied_rates() == (0.0, 0.0, 0.0)  # no revival of an ignored setpoint
    setpoint(0.1, (0.5, -0.25, 0.125))
    v.service(0.1)
    assert v.applied_rates() == pytest.approx((0.5, -0.25, 0.125), abs=1e-7)
    assert v.counters.setpoints == 3 and v.counters.setpoints_ignored == 2
    setpoint(0.2, (1.0, 1.0, 1.0), mask=TYPE_MASK_BODY_RATES | 1)  # rates ignored: refused
    assert v.counters.setpoints_rejected == 1 and v.applied_rates()[0] == pytest.approx(0.5)
    setpoint(0.3, (math.nan, 0.0, 0.0))
    assert v.counters.setpoints_rejected == 2
    setpoint(0.35, (0.0, -3e38, 0.0))  # finite but beyond max_body_rate (100 rad/s): refused
    setpoint(0.36, (0.0, 0.0, 100.5))
    assert v.counters.setpoints_rejected == 4 and v.applied_rates()[1] == pytest.approx(-0.25)
    assert v.setpoint.time_boot_ms == 100  # a refused setpoint is no answer
    texts = [m.text for m in _of(gcs.recv(v), "STATUSTEXT")]
    assert "SET_ATT_TGT type_mask=193: rates ignored, bits 0-2" in texts
    assert "SET_ATT_TGT rate nan rad/s refused: |w|<=100" in texts
    assert "SET_ATT_TGT rate -3e+38 rad/s refused: |w|<=100" in texts
    assert "SET_ATT_TGT rate 100 rad/s refused: |w|<=100" in texts  # 100.5 at 3 digits
    v.service(1.05)
    assert v.ready and v.counters.offboard_losses == 0
    v.service(1.2)  # 1.1 s since the last valid setpoint at 0.1 s: PX4's failsafe, Hold
    assert not v.ready and not v.in_offboard and v.armed and v.custom_mode == CUSTOM_MODE_HOLD
    assert v.applied_rates() == (0.0, 0.0, 0.0) and v.counters.offboard_losses == 1
    assert "offboard lost > 1 s: Hold, zero rates" in [m.text for m in _of(gcs.recv(v), "STATUSTEXT")]
    hb = _heartbeat(gcs, v)
    assert mavutil.mode_string_v10(hb) == "LOITER" and hb.base_mode == OFFBOARD_BASE | 128
    # setpoints again: no return by itself (PX4 needs a new OFFBOARD request)
    setpoint(1.3, (0.0, 0.0, 0.2))
    v.service(1.3)
    assert not v.ready and v.applied_rates() == (0.0, 0.0, 0.0) and v.counters.setpoints_ignored == 3
    ack, _ = _command(off, v, mav2.MAV_CMD_DO_SET_MODE, 1, 6, 0, t=1.35)
    assert ack.result == mav2.MAV_RESULT_ACCEPTED and v.ready
    setpoint(1.4, (0.0, 0.0, 0.2))
    assert v.applied_rates()[2] == pytest.approx(0.2)
    assert v.counters.mode_changes == 3 and v.counters.arms == 1  # OFFBOARD, Hold, OFFBOARD


def test_arming_acks_and_shows_in_the_heartbeat(rig: Rig) -> None:
    v, gcs, off, _ = rig
    ack, _ = _command(gcs, v, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert ack.result == mav2.MAV_RESULT_ACCEPTED and ack.target_system == 255 and v.armed
    hb = _heartbeat(gcs, v)
    assert hb.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == mav2.MAV_STATE_ACTIVE
    assert _heartbeat(off, v).base_mode == OFFBOARD_BASE | 128  # every link says the same
    ack, _ = _command(gcs, v, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1)  # again: no change
    assert ack.result == mav2.MAV_RESULT_ACCEPTED and v.counters.arms == 1
    ack, _ = _command(gcs, v, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 0)
    assert ack.result == mav2.MAV_RESULT_ACCEPTED and not v.armed
    hb = _heartbeat(gcs, v)
    assert hb.base_mode == OFFBOARD_BASE and hb.system_status == mav2.MAV_STATE_STANDBY
    ack, _ = _command(gcs, v, mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196)  # forced (MAVSDK)
    assert ack.result == mav2.MAV_RESULT_ACCEPTED and v.armed
    assert (v.counters.arms, v.counters.disarms, v.counters.commands_denied) == (2, 1, 0)
    for bad in (math.nan, 0.5, 7.0, -1.0):
        ack, texts = _command(gcs, v, mav2.MAV_CMD_COMPONENT_ARM_DISARM, bad)
        assert ack.result == mav2.MAV_RESULT_DENIED and v.armed  # nothing changed
        assert texts == [f"ARM_DISARM param1={bad:g}: allowed 0 or 1"]
    assert v.counters.commands_denied == 4 and (v.counters.arms, v.counters.disarms) == (2, 1)


def test_offboard_needs_a_setpoint_stream(rig: Rig) -> None:
    v, gcs, off, _ = rig
    ack, texts = _command(off, v, mav2.MAV_CMD_DO_SET_MODE, 1, 6, 0, t=0.0)  # none ever
    assert ack.result == mav2.MAV_RESULT_TEMPORARILY_REJECTED and not v.in_offboard
    assert texts == ["OFFBOARD refused: no setpoint stream (> 2 Hz)"]
    _setpoint(off, v, 1.0, (0.0, 0.0, 0.0))
    ack, _ = _command(off, v, mav2.MAV_CMD_DO_SET_MODE, 1, 6, 0, t=1.51)  # 0.51 s old: too old
    assert ack.result == mav2.MAV_RESULT_TEMPORARILY_REJECTED and v.custom_mode == CUSTOM_MODE_HOLD
    assert v.counters.commands_denied == 2 and v.counters.mode_changes == 0
    ack, _ = _command(off, v, mav2.MAV_CMD_DO_SET_MODE, 1, 6, 0, t=1.5)  # 0.5 s: in time
    assert ack.result == mav2.MAV_RESULT_ACCEPTED and v.in_offboard and not v.armed
    hb = _heartbeat(gcs, v)
    assert hb.custom_mode == CUSTOM_MODE_OFFBOARD == 0x00060000 and hb.base_mode == OFFBOARD_BASE
    assert mavutil.mode_string_v10(hb) == "OFFBOARD" and v.counters.mode_changes == 1
    # Hold on request (MAVProxy's "mode LOITER" sends its px4_map entry as DO_SET_MODE)
    base, main, sub = mavutil.px4_map["LOITER"]
    ack, _ = _command(gcs, v, mav2.MAV_CMD_DO_SET_MODE, base, main, sub, t=1.6)
    assert ack.result == mav2.MAV_RESULT_ACCEPTED and v.custom_mode == CUSTOM_MODE_HOLD
    assert mavutil.mode_string_v10(_heartbeat(gcs, v)) == "LOITER"


@pytest.mark.parametrize("p1", [1, 129, 1 | 32, 1 | 128 | 32])
def test_mavsdk_style_offboard_request(rig: Rig, p1: int) -> None:
    """MAVSDK's Offboard.start(): p1 = CUSTOM_MODE_ENABLED, plus 128 when armed and 32 when
    the heartbeat had HIL_ENABLED; p2 = 6; p3 = 0."""
    v, _, off, _ = rig
    _setpoint(off, v, 0.0, (0.0, 0.0, 0.0))
    ack, _ = _command(off, v, mav2.MAV_CMD_DO_SET_MODE, p1, 6, 0, t=0.1)
    assert ack.result == mav2.MAV_RESULT_ACCEPTED and ack.target_component == 191
    assert v.in_offboard and not v.armed  # the armed bit of p1 arms nothing


def test_set_mode_by_command_int_and_by_set_mode(rig: Rig) -> None:
    v, gcs, off, _ = rig
    _setpoint(off, v, 0.0, (0.0, 0.0, 0.0))
    gcs.send(gcs.mav.command_int_encode(3, 1, 0, mav2.MAV_CMD_DO_SET_MODE, 0, 0, 1, 6, 0, 0, 0, 0, 0),
             v.gcs.udp.port)
    ack = _of(gcs.recv(v, 0.1), "COMMAND_ACK")[0]
    assert ack.command == mav2.MAV_CMD_DO_SET_MODE and ack.result == mav2.MAV_RESULT_ACCEPTED
    assert v.in_offboard
    gcs.send(gcs.mav.set_mode_encode(3, 1, CUSTOM_MODE_HOLD), v.gcs.udp.port)  # SET_MODE (#11)
    ack = _of(gcs.recv(v, 0.2), "COMMAND_ACK")[0]
    assert ack.command == mav2.MAV_CMD_DO_SET_MODE and ack.result == mav2.MAV_RESULT_ACCEPTED
    assert v.custom_mode == CUSTOM_MODE_HOLD and v.counters.mode_changes == 2
    gcs.send(gcs.mav.set_mode_encode(3, 1, 3 << 16), v.gcs.udp.port)  # POSCTL: not served
    ack = _of(gcs.recv(v, 0.3), "COMMAND_ACK")[0]
    assert ack.result == mav2.MAV_RESULT_DENIED and v.custom_mode == CUSTOM_MODE_HOLD
    gcs.send(gcs.mav.command_int_encode(3, 1, 0, mav2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0, 0),
             v.gcs.udp.port)
    assert _of(gcs.recv(v), "COMMAND_ACK")[0].result == mav2.MAV_RESULT_UNSUPPORTED


@pytest.mark.parametrize(("params", "text"), [
    ((1, 3, 0), "mode 3/0 unsupported: OFFBOARD 6, Hold 4/3"),  # POSCTL: not served here
    ((1, 4, 4), "mode 4/4 unsupported: OFFBOARD 6, Hold 4/3"),  # AUTO MISSION
    ((1, 99, 0), "mode 99/0 unsupported: OFFBOARD 6, Hold 4/3"),  # no such mode
    ((0, 6, 0), "DO_SET_MODE base_mode=0: needs custom bit 1"),
    ((128 | 64, 6, 0), "DO_SET_MODE base_mode=192: needs custom bit 1"),
    ((math.nan, 6, 0), "DO_SET_MODE nan/6/0: integers 0-255"),
    ((1, math.nan, 0), "DO_SET_MODE 1/nan/0: integers 0-255"),
    ((1, 6.5, 0), "DO_SET_MODE 1/6.5/0: integers 0-255"),
    ((1, 4, math.inf), "DO_SET_MODE 1/4/inf: integers 0-255"),
    ((1, 6 + 256, 0), "DO_SET_MODE 1/262/0: integers 0-255"),
])
def test_bad_mode_requests_are_denied_and_change_nothing(rig: Rig, params: tuple[float, ...],
                                                         text: str) -> None:
    v, gcs, off, _ = rig
    _fly(v, off, 0.0)
    ack, texts = _command(gcs, v, mav2.MAV_CMD_DO_SET_MODE, *params, t=0.1)
    assert ack.result == mav2.MAV_RESULT_DENIED and texts == [text]
    assert v.ready and v.custom_mode == CUSTOM_MODE_OFFBOARD and v.armed
    assert v.counters.commands_denied == 1 and v.counters.mode_changes == 1


def test_heartbeat_cannot_be_slowed_below_1_hz(rig: Rig) -> None:
    """One ground station asking for no (or slow) heartbeats would make every other client of
    the link think the vehicle lost; faster is fine, 0 restores the default."""
    v, gcs, _, _ = rig
    hb_id = mav2.MAVLINK_MSG_ID_HEARTBEAT
    for interval_us, text in ((-1, "HEARTBEAT interval -1 us: >= 1 Hz only"),
                              (2_000_000, "HEARTBEAT interval 2e+06 us: >= 1 Hz only")):
        ack, texts = _command(gcs, v, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, hb_id, interval_us)
        assert ack.result == mav2.MAV_RESULT_DENIED and texts == [text]
    assert v.counters.commands_denied == 2

    def heartbeats(t0: float, t1: float) -> int:
        for k in range(round(t0 * 100), round(t1 * 100)):
            v.service(k * 0.01)
        return len(_of(gcs.recv(v), "HEARTBEAT"))

    assert heartbeats(0.0, 3.0) == 3  # still 1 Hz
    ack, _ = _command(gcs, v, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, hb_id, 500_000)  # 2 Hz: fine
    assert ack.result == mav2.MAV_RESULT_ACCEPTED
    assert heartbeats(3.0, 5.0) == 5  # 2 Hz from the request (at 2.99 s): 3.0, 3.49, ... 4.99
    ack, _ = _command(gcs, v, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, hb_id, 0)  # default again
    assert ack.result == mav2.MAV_RESULT_ACCEPTED
    assert heartbeats(5.0, 8.0) == 4  # 1 Hz from the request (at 4.99 s): 5.0, 5.99, 6.99, 7.99


def test_clear_stamp_makes_take_setpoint_wait_for_a_new_answer(rig: Rig) -> None:
    v, _, off, _ = rig
    _setpoint(off, v, 0.0, (0.0, 0.0, 0.0))  # ignored (disarmed), but its stamp is kept
    assert v.counters.setpoints_ignored == 1 and v.take_setpoint(0)
    v.clear_stamp()
    assert v.setpoint.time_boot_ms == -1 and not v.take_setpoint(0)
    off.send(off.mav.set_attitude_target_encode(0, 3, 1, TYPE_MASK_BODY_RATES, [1, 0, 0, 0],
                                                0.0, 0.0, 0.0, 0.0), v.offboard.udp.port)
    until(lambda: v.take_setpoint(0), 5.0, "the new setpoint stamped 0")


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

    _fly(v, off, 0.0)  # counted apart: a setpoint, two commands
    c = v.counters
    base = (c.wrong_target, c.bad_frames, c.setpoints, c.received)
    put(sat(10, 9, 0.5))  # for system 9: not ours
    bad = bytearray(sat(20, 3, 0.5))
    bad[-3] ^= 0x10
    put(bytes(bad))
    put(sat(30, 0, 0.75))  # target 0: broadcast, ours too
    until(lambda: v.take_setpoint(30, 0.03), 5.0, "the setpoint stamped 30 ms")
    assert (c.wrong_target, c.bad_frames, c.setpoints, c.received) == (1, 1, base[2] + 1, base[3] + 2)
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


def test_ports_follow_px4_and_refuse_multicast() -> None:
    p = VehiclePorts.px4(2)
    assert (p.offboard_local.port, p.offboard_remote.port, p.gcs_local.port, p.gcs_remote.port) == (
        14582, 14542, 18572, 14550)
    assert all(e.is_loopback for e in (p.offboard_local, p.offboard_remote, p.gcs_local,
                                        p.gcs_remote))
    # an address named explicitly is accepted (constructed, never bound here: TEST-NET-1)
    assert VehiclePorts.px4(0, host="192.0.2.5").gcs_remote == Endpoint("192.0.2.5", 14550)
    with pytest.raises(ValueError, match="multicast"):
        VehiclePorts.px4(0, host="239.1.2.3")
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
        off.send_rates(35, (0.0, 0.0, 0.0))  # PX4's handshake: a setpoint, OFFBOARD, arm
        off.request_offboard()
        off.arm()
        until(lambda: v.poll(0.035) >= 0 and v.ready, 5.0, "the vehicle armed in OFFBOARD")
        for ms in (40, 50):
            off.send_rates(ms, (0.1 * ms, 0.0, 0.0))
        assert v.take_setpoint(40) and v.setpoint.count == 2
        assert v.take_setpoint(50) and v.applied_rates()[0] == pytest.approx(5.0)
        assert not v.take_setpoint(60) and v.setpoint.count == 3
    finally:
        off.close()
        v.close()

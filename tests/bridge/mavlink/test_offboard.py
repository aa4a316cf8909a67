"""The offboard link flies a vehicle with PX4's handshake (stream setpoints, OFFBOARD, arm) and
reads its state from the autopilot's HEARTBEAT and the COMMAND_ACKs, over loopback UDP; signed too."""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest
from pymavlink.dialects.v20 import common as mav2

from bridge.mavlink.offboard import REQUEST_PERIOD, OffboardLink
from bridge.mavlink.signing import WallClockSigning
from bridge.mavlink.vehicle import CUSTOM_MODE_HOLD, CUSTOM_MODE_OFFBOARD, MavlinkVehicle, VehiclePorts
from bridge.net import Endpoint, free_udp_port
from firmware_model.params import ParamStore
from tests.helpers import until

KEY = bytes(range(32))


class _Still:
    def attitude(self) -> tuple[float, float, float, float]:
        return (1.0, 0.0, 0.0, 0.0)

    def body_rates(self) -> tuple[float, float, float]:
        return (0.0, 0.0, 0.0)


@pytest.fixture(params=[None, KEY], ids=["unsigned", "signed"])
def pair(request: pytest.FixtureRequest) -> Iterator[tuple[MavlinkVehicle, OffboardLink]]:
    key: bytes | None = request.param
    veh_port, off_port = free_udp_port(), free_udp_port()
    ports = VehiclePorts(Endpoint("127.0.0.1", veh_port), Endpoint("127.0.0.1", off_port),
                         Endpoint("127.0.0.1", free_udp_port()), Endpoint("127.0.0.1", free_udp_port()))
    v = MavlinkVehicle(3, ports, ParamStore(), _Still(), signing_key=key)
    off = OffboardLink(3, Endpoint("127.0.0.1", off_port), Endpoint("127.0.0.1", veh_port),
                       signing_key=key)
    try:
        yield v, off
    finally:
        off.close()
        v.close()


def _exchange(v: MavlinkVehicle, off: OffboardLink, t: float) -> None:
    """The vehicle reads what the link sent (at ``t``), then the link reads the answers."""
    until(lambda: v.poll(t, only="offboard") >= 0 and v.offboard.udp.received >= off.udp.sent,
          5.0, "the link's datagrams read by the vehicle")
    until(lambda: off.poll() is not None and off.udp.received >= v.offboard.udp.sent, 5.0,
          "the vehicle's answers read by the link")


def test_the_handshake_and_the_state_the_link_reads(pair: tuple[MavlinkVehicle, OffboardLink]) -> None:
    v, off = pair
    assert (off.ready, off.armed, off.in_offboard, off.custom_mode) == (False, False, False, -1)
    v.send_heartbeat()
    _exchange(v, off, 0.0)
    assert off.heartbeats == 1 and off.custom_mode == CUSTOM_MODE_HOLD and not off.armed

    off.request_offboard()  # no setpoint yet: PX4 refuses, "not now"
    _exchange(v, off, 0.0)
    assert off.acks == {mav2.MAV_CMD_DO_SET_MODE: mav2.MAV_RESULT_TEMPORARILY_REJECTED}
    assert not off.in_offboard and not v.in_offboard

    off.send_rates(0, (0.0, 0.0, 0.0))
    off.request_offboard()
    off.arm()
    _exchange(v, off, 0.1)
    assert v.ready and v.counters.setpoints_ignored == 1  # the setpoint came before the requests
    assert off.acks == {mav2.MAV_CMD_DO_SET_MODE: mav2.MAV_RESULT_ACCEPTED,
                        mav2.MAV_CMD_COMPONENT_ARM_DISARM: mav2.MAV_RESULT_ACCEPTED}
    assert off.ready and off.in_offboard and off.armed  # from the ACKs, before any heartbeat
    assert off.ack_count == 3 and off.requests == 3
    assert v.counters.by_type["COMMAND_LONG"] == 3 and v.counters.wrong_target == 0

    off.send_rates(200, (0.25, 0.0, 0.0))  # now flown
    _exchange(v, off, 0.2)
    assert v.applied_rates()[0] == pytest.approx(0.25)

    v.service(1.3)  # 1.1 s without a setpoint: Hold; the link learns it from the heartbeat
    v.send_heartbeat()
    _exchange(v, off, 1.3)
    assert not off.ready and not off.in_offboard and off.armed and off.custom_mode == CUSTOM_MODE_HOLD

    off.send_rates(1400, (0.0, 0.0, 0.0))
    assert off.keep_ready(100.0)  # only OFFBOARD is missing: one request
    _exchange(v, off, 1.4)
    assert off.requests == 4 and off.ready and v.ready and v.custom_mode == CUSTOM_MODE_OFFBOARD
    assert not off.keep_ready(100.1)  # ready: nothing to ask

    off.disarm()
    _exchange(v, off, 1.45)
    assert not v.armed and not off.armed and not off.ready


def test_keep_ready_asks_at_most_every_half_second(pair: tuple[MavlinkVehicle, OffboardLink]) -> None:
    v, off = pair
    assert REQUEST_PERIOD == 0.5
    off.send_rates(0, (0.0, 0.0, 0.0))
    assert off.keep_ready(10.0) and off.requests == 2  # OFFBOARD, then arm
    assert not off.keep_ready(10.0 + 0.49) and off.requests == 2  # not ready yet, but too soon
    _exchange(v, off, 0.0)
    assert off.ready and v.ready
    v.send_heartbeat()  # the heartbeat agrees with the ACKs
    _exchange(v, off, 0.0)
    assert off.ready and off.custom_mode == CUSTOM_MODE_OFFBOARD
    assert v.counters.arms == 1 and v.counters.mode_changes == 1
    v.service(2.0)  # offboard loss
    v.send_heartbeat()
    _exchange(v, off, 2.0)
    assert not off.ready
    assert off.keep_ready(10.5) and off.requests == 3  # half a second after the first: again


def test_the_link_ignores_other_components_and_refuses_non_finite_rates(
        pair: tuple[MavlinkVehicle, OffboardLink]) -> None:
    """A HEARTBEAT of another component of the same system (a camera, a gimbal) says nothing
    about the autopilot's mode."""
    v, off = pair
    other = mav2.MAVLink(None, srcSystem=3, srcComponent=mav2.MAV_COMP_ID_CAMERA)
    if off._is_signed:  # the camera signs as the system's components do
        other.signing = WallClockSigning(KEY, link_id=2)
    hb = other.heartbeat_encode(mav2.MAV_TYPE_CAMERA, mav2.MAV_AUTOPILOT_INVALID,
                                mav2.MAV_MODE_FLAG_SAFETY_ARMED | 1, CUSTOM_MODE_OFFBOARD, 4)
    v.offboard.udp.send(hb.pack(other))
    until(lambda: off.poll() is not None and off.heartbeats == 1, 5.0, "the camera's heartbeat")
    assert not off.armed and not off.in_offboard and off.custom_mode == -1
    with pytest.raises(ValueError, match="rate command"):
        off.send_rates(0, (math.nan, 0.0, 0.0))

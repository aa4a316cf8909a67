"""The offboard side of one vehicle: what a companion computer (or MAVSDK) would be.

An :class:`OffboardLink` listens where the vehicle's offboard link sends (PX4 SITL: 14540+i),
takes the vehicle's ATTITUDE_QUATERNION, HEARTBEAT and COMMAND_ACK, and sends SET_ATTITUDE_TARGET
with body rates (type_mask ignoring attitude and thrust) back to the vehicle (14580+i). It is
transport only: the control law lives in :mod:`firmware_model`.

It flies a vehicle the way a PX4 offboard program does (MAVSDK's ``Offboard.start()`` and
``Action.arm()``): stream setpoints, :meth:`OffboardLink.request_offboard`, then
:meth:`OffboardLink.arm`. What the vehicle is in comes from its autopilot's (component 1)
HEARTBEAT (``SAFETY_ARMED``, PX4 ``custom_mode``) and from the COMMAND_ACKs of those requests:
``armed``, ``custom_mode``, ``in_offboard`` and ``ready`` (armed in OFFBOARD: the one flag a loop
checks per tick).
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

from pymavlink.dialects.v20 import common as mav2

from bridge.mavlink.codec import (
    MSG_ID_ATTITUDE_QUATERNION,
    PAYLOAD_ATTITUDE_QUATERNION,
    AttitudeQuaternion,
    FastParser,
    Heartbeat,
    RawFrame,
    encode_set_attitude_target,
)
from bridge.mavlink.signing import SignatureVerdict, SignatureVerifier, WallClockSigning
from bridge.mavlink.vehicle import (
    ARM_FORCE_MAGIC,
    CUSTOM_MODE_OFFBOARD,
    PX4_MAIN_OFFBOARD,
    TYPE_MASK_BODY_RATES,
)
from bridge.net import Endpoint, UdpLink

__all__ = ["REQUEST_PERIOD", "AttitudeSample", "OffboardLink"]

#: At most one OFFBOARD / arming request per this many seconds from :meth:`OffboardLink.keep_ready`
#: (MAVSDK waits 0.5 s for a COMMAND_ACK before it sends a command again)
REQUEST_PERIOD = 0.5

_ONBOARD = mav2.MAV_COMP_ID_ONBOARD_COMPUTER
_AUTOPILOT = mav2.MAV_COMP_ID_AUTOPILOT1
_ACK = mav2.MAVLINK_MSG_ID_COMMAND_ACK
_SET_MODE_CMD = mav2.MAV_CMD_DO_SET_MODE
_ARM_CMD = mav2.MAV_CMD_COMPONENT_ARM_DISARM
_ACCEPTED = mav2.MAV_RESULT_ACCEPTED
_SAFETY_ARMED = mav2.MAV_MODE_FLAG_SAFETY_ARMED
_CUSTOM_ENABLED = mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
_NO_ATTITUDE = (1.0, 0.0, 0.0, 0.0)  # ignored (type_mask), sent as the identity
_AQ = MSG_ID_ATTITUDE_QUATERNION
_P_AQ = PAYLOAD_ATTITUDE_QUATERNION
_new_sample: Any = tuple.__new__  # a NamedTuple from a tuple, without its keyword __new__


class AttitudeSample(NamedTuple):
    """One ATTITUDE_QUATERNION as received (float32 values widened to float)."""

    time_boot_ms: int
    q: tuple[float, float, float, float]
    rates: tuple[float, float, float]


class OffboardLink:
    """MAVLink 2 offboard client of vehicle ``target_sysid`` (our own sysid/compid: the
    onboard computer of that vehicle, component MAV_COMP_ID_ONBOARD_COMPUTER)."""

    def __init__(self, target_sysid: int, local: Endpoint, vehicle: Endpoint, *,
                 signing_key: bytes | None = None) -> None:
        self.target = target_sysid
        self.udp = UdpLink(local, vehicle)
        self.mav = mav2.MAVLink(None, srcSystem=target_sysid, srcComponent=mav2.MAV_COMP_ID_ONBOARD_COMPUTER)
        self.mav.robust_parsing = True
        self._is_signed = signing_key is not None
        self._verifier: SignatureVerifier | None = None
        if signing_key is not None:  # wall-clock timestamps; frames verified as the vehicle does
            self.mav.signing = WallClockSigning(signing_key)
            self._verifier = SignatureVerifier(signing_key)
        # decodes the cold-path frames (COMMAND_ACK; signed: every frame once verified)
        self._rx = mav2.MAVLink(None, srcSystem=target_sysid, srcComponent=_ONBOARD)
        self._rx.robust_parsing = True
        # signing on: frames refused as unsigned, with a bad signature, or replayed
        self.unsigned_rejected = 0
        self.bad_signature = 0
        self.replayed = 0
        self._parser = FastParser()
        self._seq = 0
        self.latest: AttitudeSample | None = None
        self.samples = 0
        self.bad = 0
        self.heartbeats = 0
        #: the vehicle's state as its autopilot's HEARTBEAT (and the ACKs of our requests) say
        self.armed = False
        self.custom_mode = -1  # none heard yet
        self.in_offboard = False
        #: armed and in OFFBOARD: the vehicle flies the setpoints sent
        self.ready = False
        #: the last COMMAND_ACK result per command (MAV_CMD -> MAV_RESULT) addressed to us
        self.acks: dict[int, int] = {}
        self.ack_count = 0
        self.requests = 0  # COMMAND_LONGs sent (OFFBOARD and arming requests)
        self._asked_at = -math.inf
        self._arm_sent = 1.0  # param1 of the last ARM_DISARM sent: what its ACCEPTED means

    def poll(self, limit: int = 256) -> list[AttitudeSample]:
        """Every attitude sample that arrived since the last poll (reading at most ``limit``
        datagrams), oldest first."""
        out: list[AttitudeSample] = []
        for data in self.udp.recv_all(limit):
            self._datagram(data, out)
        return out

    def _datagram(self, data: bytes, out: list[AttitudeSample]) -> None:
        if self._is_signed:
            self._poll_signed(data, out)
            return
        parser = self._parser
        before = parser.reject_total
        for f in parser.feed(data):
            if f.sysid != self.target:
                continue
            if type(f) is AttitudeQuaternion:
                s = AttitudeSample(f.time_boot_ms, (f.q1, f.q2, f.q3, f.q4),
                                   (f.rollspeed, f.pitchspeed, f.yawspeed))
                self.latest = s
                self.samples += 1
                out.append(s)
            elif type(f) is Heartbeat:
                self.heartbeats += 1
                if f.compid == _AUTOPILOT:
                    self._on_heartbeat(f.base_mode, f.custom_mode)
            elif type(f) is RawFrame and f.msgid == _ACK:
                try:
                    msgs = self._rx.parse_buffer(f.data) or []
                except Exception:  # pymavlink raises on some malformed input
                    self.bad += 1
                    continue
                for m in msgs:
                    self._take(m, out)
        self.bad += parser.reject_total - before

    def take(self, until_ms: int, limit: int = 64) -> AttitudeSample | None:
        """Read datagrams one at a time until a sample stamped ``time_boot_ms >= until_ms``
        arrives (returned), the socket is empty, or ``limit`` datagrams were read; then the
        newest sample read, or None. For a loop that has just made the vehicle send that
        sample: one ``recvfrom`` in the common case, where :meth:`poll` needs a second one
        to find the socket empty. A datagram that is one unsigned ATTITUDE_QUATERNION of the
        target is decoded in place; anything else goes the general way (counted there)."""
        newest: AttitudeSample | None = None
        recv = self.udp.recv_one
        single = self._parser.single
        fast = not self._is_signed
        target = self.target
        got: list[AttitudeSample] = []
        for _ in range(limit):
            data = recv()
            if data is None:  # nothing waiting
                break
            v = single(data, _AQ, _P_AQ) if fast else None
            if v is not None and data[5] == target:
                newest = self.latest = _new_sample(AttitudeSample, (v[0], (v[1], v[2], v[3], v[4]),
                                                                    (v[5], v[6], v[7])))
                self.samples += 1
                if v[0] >= until_ms:
                    break
                continue
            self._datagram(data, got)
            if got:
                newest = got[-1]
                if newest.time_boot_ms >= until_ms:
                    break
        return newest

    def _poll_signed(self, data: bytes, out: list[AttitudeSample]) -> None:
        assert self._verifier is not None
        before = self._parser.reject_total
        frames = self._parser.feed(data)
        self.bad += self._parser.reject_total - before
        for f in frames:
            if type(f) is not RawFrame or not f.signed:
                self.unsigned_rejected += 1
                continue
            verdict = self._verifier.check(f.data, f.sysid, f.compid)
            if verdict is SignatureVerdict.BAD_SIGNATURE:
                self.bad_signature += 1
            elif verdict is SignatureVerdict.REPLAYED:
                self.replayed += 1
            else:
                try:
                    msgs = self._rx.parse_buffer(f.data) or []
                except Exception:
                    self.bad += 1
                    continue
                for m in msgs:
                    self._take(m, out)

    def _take(self, m: Any, out: list[AttitudeSample]) -> None:
        typ = m.get_type()
        if m.get_srcSystem() != self.target:
            return
        if typ == "ATTITUDE_QUATERNION":
            s = AttitudeSample(int(m.time_boot_ms), (m.q1, m.q2, m.q3, m.q4),
                               (m.rollspeed, m.pitchspeed, m.yawspeed))
            self.latest = s
            self.samples += 1
            out.append(s)
        elif typ == "HEARTBEAT":
            self.heartbeats += 1
            if m.get_srcComponent() == _AUTOPILOT:
                self._on_heartbeat(int(m.base_mode), int(m.custom_mode))
        elif typ == "COMMAND_ACK":
            if m.get_srcComponent() == _AUTOPILOT and m.target_component in (0, _ONBOARD):
                self._on_ack(int(m.command), int(m.result))
        elif typ == "BAD_DATA":
            self.bad += 1

    def _on_heartbeat(self, base_mode: int, custom_mode: int) -> None:
        self.armed = bool(base_mode & _SAFETY_ARMED)
        self.custom_mode = custom_mode
        # MAVSDK's test: CUSTOM_MODE_ENABLED and PX4 main mode OFFBOARD (the sub mode not read)
        self.in_offboard = bool(base_mode & _CUSTOM_ENABLED) and (
            custom_mode & 0x00FF0000) == CUSTOM_MODE_OFFBOARD
        self.ready = self.armed and self.in_offboard

    def _on_ack(self, command: int, result: int) -> None:
        """A COMMAND_ACK for us; ACCEPTED for one of our requests is in force at once (the next
        HEARTBEAT says so too, up to a second later)."""
        self.acks[command] = result
        self.ack_count += 1
        if result != _ACCEPTED:
            return
        if command == _SET_MODE_CMD:
            self.in_offboard = True  # the only mode this link asks for
            self.custom_mode = CUSTOM_MODE_OFFBOARD
        elif command == _ARM_CMD:
            self.armed = self._arm_sent == 1.0
        self.ready = self.armed and self.in_offboard

    # ------------------------------------------------------------------ PX4 handshake
    def _command(self, command: int, p1: float, p2: float = 0.0, p3: float = 0.0) -> None:
        """COMMAND_LONG ``command`` from this onboard computer to the vehicle's autopilot
        (component 1); signed when signing is on."""
        msg = self.mav.command_long_encode(self.target, _AUTOPILOT, command, 0, p1, p2, p3,
                                           0.0, 0.0, 0.0, 0.0)
        if self._is_signed:
            self.udp.send(msg.pack(self.mav))
            self.mav.seq = (self.mav.seq + 1) % 256
        else:  # one sequence number with the fast encoder's setpoints
            self.mav.seq = self._seq
            self.udp.send(msg.pack(self.mav))
            self._seq = (self._seq + 1) & 0xFF
        self.requests += 1

    def request_offboard(self) -> None:
        """MAV_CMD_DO_SET_MODE to PX4 OFFBOARD, as MAVSDK's ``Offboard.start()`` sends it (p1 =
        CUSTOM_MODE_ENABLED, p2 = 6, p3 = 0). PX4 accepts it only while setpoints stream: send
        one first (:meth:`send_rates`)."""
        self._command(_SET_MODE_CMD, float(_CUSTOM_ENABLED), float(PX4_MAIN_OFFBOARD), 0.0)

    def arm(self, *, force: bool = False) -> None:
        """MAV_CMD_COMPONENT_ARM_DISARM p1 = 1 (``force``: p2 = 21196, as MAVSDK)."""
        self._arm_sent = 1.0
        self._command(_ARM_CMD, 1.0, float(ARM_FORCE_MAGIC) if force else 0.0)

    def disarm(self) -> None:
        """MAV_CMD_COMPONENT_ARM_DISARM p1 = 0."""
        self._arm_sent = 0.0
        self._command(_ARM_CMD, 0.0)

    def keep_ready(self, now: float) -> bool:
        """When the vehicle is not ``ready``: ask for what is missing (OFFBOARD, then arming),
        at most once per :data:`REQUEST_PERIOD` of ``now`` (s, any monotonic clock); True if a
        request went out. Call it right after a setpoint (PX4's stream check)."""
        if self.ready or now - self._asked_at < REQUEST_PERIOD:
            return False
        self._asked_at = now
        if not self.in_offboard:
            self.request_offboard()
        if not self.armed:
            self.arm()
        return True

    def send_rates(self, time_boot_ms: int, omega: tuple[float, float, float] | Any) -> None:
        """SET_ATTITUDE_TARGET with body rates ``omega`` (rad/s, FRD); non-finite is refused."""
        try:
            p, q, r = omega
            finite = math.isfinite(p) and math.isfinite(q) and math.isfinite(r)
        except (TypeError, ValueError):
            finite = False
        if not finite:
            raise ValueError(f"rate command = {omega!r}; allowed: three finite numbers (rad/s)")
        if self._is_signed:
            msg = self.mav.set_attitude_target_encode(
                time_boot_ms & 0xFFFFFFFF, self.target, mav2.MAV_COMP_ID_AUTOPILOT1,
                TYPE_MASK_BODY_RATES, [1.0, 0.0, 0.0, 0.0], p, q, r, 0.0)
            self.udp.send(msg.pack(self.mav))
            self.mav.seq = (self.mav.seq + 1) % 256
            return
        seq = self._seq
        self._seq = (seq + 1) & 0xFF
        self.udp.send(encode_set_attitude_target(
            seq, self.target, _ONBOARD, time_boot_ms & 0xFFFFFFFF, self.target, _AUTOPILOT,
            TYPE_MASK_BODY_RATES, _NO_ATTITUDE, p, q, r, 0.0))

    def close(self) -> None:
        self.udp.close()

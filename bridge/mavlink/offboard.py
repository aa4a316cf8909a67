"""The offboard side of one vehicle: what a companion computer (or MAVSDK) would be.

An :class:`OffboardLink` listens where the vehicle's offboard link sends (PX4 SITL: 14540+i),
takes the vehicle's ATTITUDE_QUATERNION and HEARTBEAT, and sends SET_ATTITUDE_TARGET with body
rates (type_mask ignoring attitude and thrust) back to the vehicle (14580+i). It is transport
only: the control law lives in :mod:`firmware_model`.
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
from bridge.mavlink.vehicle import TYPE_MASK_BODY_RATES
from bridge.net import Endpoint, UdpLink

__all__ = ["AttitudeSample", "OffboardLink"]

_ONBOARD = mav2.MAV_COMP_ID_ONBOARD_COMPUTER
_AUTOPILOT = mav2.MAV_COMP_ID_AUTOPILOT1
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
        elif typ == "BAD_DATA":
            self.bad += 1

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

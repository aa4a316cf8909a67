"""The MAVLink face of one simulated vehicle (a plant), in the manner of PX4 SITL.

A :class:`MavlinkVehicle` speaks MAVLink 2 as system ``sysid`` (component 1) on two UDP links,
like a PX4 SITL instance: an *offboard* link (local ``14580+i`` <-> remote ``14540+i``) where the
controller reads the attitude and sends ``SET_ATTITUDE_TARGET``, and a *ground-station* link
(local ``18570+i`` -> ``14550``) where QGroundControl, MAVProxy or MAVSDK see it. Both links carry
the same telemetry and accept the same commands.

It serves HEARTBEAT (1 Hz), SYS_STATUS (1 Hz), ATTITUDE, ATTITUDE_QUATERNION and ATTITUDE_TARGET
(rates changeable by MAV_CMD_SET_MESSAGE_INTERVAL; HEARTBEAT never below 1 Hz: a request for
slower or off is DENIED, since every client of the link relies on it), the PARAM protocol over
the controller's parameter table (:mod:`firmware_model.params`; every value as
MAV_PARAM_TYPE_REAL32, integers exact) followed, for a rigid plant, by the autopilot's own
rate-loop parameters (``rate_params``: PX4's MC_*RATE_*, :mod:`bridge.mavlink.px4_params`),
COMMAND_LONG with COMMAND_ACK (SET_MESSAGE_INTERVAL,
REQUEST_MESSAGE incl. AUTOPILOT_VERSION and PROTOCOL_VERSION, DO_SET_MODE, COMPONENT_ARM_DISARM,
UNSUPPORTED otherwise; COMMAND_INT and SET_MODE for DO_SET_MODE), an empty mission
(MISSION_COUNT 0) to MISSION_REQUEST_LIST, and answers MAVLink FTP with a NAK so clients fall
back to the PARAM protocol at once.

It shows PX4's vehicle state, so MAVSDK, QGroundControl and MAVProxy read it as they read a PX4
SITL vehicle: HEARTBEAT with MAV_AUTOPILOT_PX4, ``custom_mode`` in PX4's encoding
(``main << 16 | sub << 24``) and ``SAFETY_ARMED`` when armed. It boots disarmed in Hold (AUTO
LOITER); it serves OFFBOARD and Hold (MAV_CMD_DO_SET_MODE, p1 with CUSTOM_MODE_ENABLED, p2 main
mode, p3 sub mode) and arming (MAV_CMD_COMPONENT_ARM_DISARM, p1 = 1 or 0). As PX4, it enters
OFFBOARD only while setpoints stream (the last valid SET_ATTITUDE_TARGET within 0.5 s; else
TEMPORARILY_REJECTED and a STATUSTEXT saying why). Bad parameters (an unknown mode, NaN, no
CUSTOM_MODE_ENABLED) are DENIED, counted and change nothing.

Setpoints fly the plant only when the vehicle is ``ready`` (armed and in OFFBOARD); otherwise it
holds zero rates and counts them as ignored, though they still refresh the offboard signal and
the stamp :meth:`MavlinkVehicle.take_setpoint` waits on. In OFFBOARD, when setpoints stop for
longer than ``offboard_timeout`` (PX4's COM_OF_LOSS_T, 1 s), it switches to Hold with zero rates
and says so in a STATUSTEXT; only a new OFFBOARD request brings it back. Everything that
arrives malformed, addressed elsewhere or, when signing is on (``signing_key``), unsigned,
badly signed or replayed is counted (each apart) and dropped, never raised; see
:mod:`bridge.mavlink.signing`.

Frames: the plant's world frame is NED and its body frame FRD, so the attitude quaternion (body
to NED, w first) and body rates go on the wire as they are.

The vehicle is driven by its owner: ``poll()`` handles what arrived, ``service(t)`` sends what
is due at time ``t`` (simulated or wall-clock seconds; the vehicle has no clock of its own).
"""

from __future__ import annotations

import array
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, BinaryIO, ClassVar, NamedTuple, Protocol

from pymavlink.dialects.v20 import common as mav2

from bridge.mavlink.codec import (
    MSG_ID_SET_ATTITUDE_TARGET,
    PAYLOAD_SET_ATTITUDE_TARGET,
    FastParser,
    RawFrame,
    SetAttitudeTarget,
    encode_attitude,
    encode_attitude_quaternion,
    encode_attitude_target,
    encode_heartbeat,
    encode_statustext,
)
from bridge.mavlink.extra import PROTOCOL_VERSION_ID, ProtocolVersion
from bridge.mavlink.px4_params import RATE_PARAMS, RateParams
from bridge.mavlink.signing import SignatureVerdict, SignatureVerifier, WallClockSigning
from bridge.net import Endpoint, UdpLink
from firmware_model.params import PARAMS, ParamStore, param_index
from firmware_model.so3lite import rotvec_to_quat

__all__ = [
    "ARM_FORCE_MAGIC",
    "CUSTOM_MODE_HOLD",
    "CUSTOM_MODE_OFFBOARD",
    "OFFBOARD_STREAM_AGE",
    "PX4_MAIN_AUTO",
    "PX4_MAIN_OFFBOARD",
    "PX4_SUB_AUTO_LOITER",
    "TYPE_MASK_BODY_RATES",
    "MavlinkVehicle",
    "ParamChange",
    "RateSetpoint",
    "VehiclePorts",
    "VehicleState",
    "euler_zyx",
]

#: SET_ATTITUDE_TARGET type_mask for "body rates only": ignore thrust (64) and attitude (128).
TYPE_MASK_BODY_RATES = 64 | 128
_IGNORE_RATES = 1 | 2 | 4
_SAT = MSG_ID_SET_ATTITUDE_TARGET
_P_SAT = PAYLOAD_SET_ATTITUDE_TARGET
_HEARTBEAT = mav2.MAVLINK_MSG_ID_HEARTBEAT
_COMP = mav2.MAV_COMP_ID_AUTOPILOT1
# parameters go as MAV_PARAM_TYPE_REAL32 holding their value (integers exact below 2^24), which
# every client reads right: C_CAST, not BYTEWISE
_CAPS = (mav2.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav2.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
         | mav2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST)
_AUTOPILOT = mav2.MAV_AUTOPILOT_PX4

#: PX4's custom modes (px4_custom_mode.h): ``main_mode << 16 | sub_mode << 24``
PX4_MAIN_AUTO = 4
PX4_MAIN_OFFBOARD = 6
PX4_SUB_AUTO_LOITER = 3
#: HEARTBEAT custom_mode of OFFBOARD (main 6) and of Hold (AUTO main 4, sub LOITER 3)
CUSTOM_MODE_OFFBOARD = PX4_MAIN_OFFBOARD << 16
CUSTOM_MODE_HOLD = (PX4_MAIN_AUTO << 16) | (PX4_SUB_AUTO_LOITER << 24)
#: MAV_CMD_COMPONENT_ARM_DISARM param2 that forces arming/disarming (PX4, MAVSDK's kill)
ARM_FORCE_MAGIC = 21196
# HEARTBEAT base_mode flags PX4 sets in both modes served (mavlink_messages.cpp: AUTO_LOITER and
# OFFBOARD alike), SAFETY_ARMED added when armed
_BASE_MODE = (mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav2.MAV_MODE_FLAG_AUTO_ENABLED
              | mav2.MAV_MODE_FLAG_STABILIZE_ENABLED | mav2.MAV_MODE_FLAG_GUIDED_ENABLED)
#: PX4 enters OFFBOARD only with setpoints streaming (> 2 Hz): the last within this (s)
OFFBOARD_STREAM_AGE = 0.5
_ZERO_RATES = (0.0, 0.0, 0.0)
#: Default stream rates (Hz): PX4's "normal" MAVLink mode, the one its SITL runs on the
#: ground-station port (mavlink_main.cpp: ATTITUDE 15, ATTITUDE_QUATERNION 10, ATTITUDE_TARGET 2).
_STREAMS = {
    mav2.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mav2.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mav2.MAVLINK_MSG_ID_ATTITUDE: 15.0,
    mav2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 10.0,
    mav2.MAVLINK_MSG_ID_ATTITUDE_TARGET: 2.0,
}


@dataclass(frozen=True)
class VehiclePorts:
    """UDP ports of vehicle ``i`` (all on 127.0.0.1 by default), after PX4 SITL."""

    offboard_local: Endpoint
    offboard_remote: Endpoint
    gcs_local: Endpoint
    gcs_remote: Endpoint

    @classmethod
    def px4(cls, i: int, *, host: str = "127.0.0.1", offboard_base: int = 14580,
            offboard_remote_base: int = 14540, gcs_local_base: int = 18570,
            gcs_port: int = 14550) -> VehiclePorts:
        return cls(Endpoint(host, offboard_base + i), Endpoint(host, offboard_remote_base + i),
                   Endpoint(host, gcs_local_base + i), Endpoint(host, gcs_port))


class VehicleState(Protocol):
    """What the vehicle reads from its plant."""

    def attitude(self) -> tuple[float, float, float, float]:
        """Unit quaternion body (FRD) to world (NED), w first."""

    def body_rates(self) -> tuple[float, float, float]:
        """Body rates being applied, rad/s (FRD)."""


@dataclass(slots=True)
class RateSetpoint:
    """The body-rate setpoint in force (rad/s, FRD) and the last valid one received.

    ``omega`` is the last setpoint applied (zero after the vehicle stopped being ready: disarmed
    or out of OFFBOARD). ``received_at``, ``time_boot_ms`` and ``count`` are those of every valid
    SET_ATTITUDE_TARGET, applied or ignored: the offboard signal (PX4's stream check) and the
    lockstep barrier (:meth:`MavlinkVehicle.take_setpoint`) read them."""

    omega: tuple[float, float, float] = (0.0, 0.0, 0.0)
    received_at: float = -math.inf
    time_boot_ms: int = -1  # the sender's stamp (lockstep: the tick it answers); -1: none
    count: int = 0


class ParamChange(NamedTuple):
    """A PARAM_SET the vehicle accepted (what ``on_param_set`` is called with): the parameter,
    its value before and after, the vehicle's time when it took it (s, as given to ``poll``),
    the link it came on (``"gcs"`` or ``"offboard"``) and the sender's system and component
    ids (from the MAVLink frame). A NamedTuple: immutable, and plain under mypyc."""

    name: str
    old: float
    new: float
    time_s: float
    link: str
    sender_sysid: int
    sender_compid: int


@dataclass
class Counters:
    received: int = 0
    sent: int = 0
    bad_frames: int = 0
    unsigned_rejected: int = 0  # signing on: an unsigned frame (MAVLink 1 included)
    bad_signature: int = 0  # signing on: a signature that does not verify (wrong key, altered)
    replayed: int = 0  # signing on: a stream's timestamp that did not increase (a replay)
    wrong_target: int = 0
    setpoints: int = 0  # valid SET_ATTITUDE_TARGETs, applied or ignored
    setpoints_rejected: int = 0  # invalid (NaN, too fast, rates masked): refused
    setpoints_ignored: int = 0  # valid, but the vehicle was disarmed or not in OFFBOARD
    mode_changes: int = 0  # custom_mode changed (a command, or the offboard-loss failsafe)
    arms: int = 0  # disarmed -> armed
    disarms: int = 0  # armed -> disarmed
    commands_denied: int = 0  # a supported command answered DENIED or TEMPORARILY_REJECTED
    params_set: int = 0
    params_rejected: int = 0
    commands: int = 0
    unsupported_commands: int = 0
    ftp_nak: int = 0
    offboard_losses: int = 0
    by_type: dict[str, int] = field(default_factory=dict)


class _Link:
    """One of the vehicle's UDP links: its socket, MAVLink sequence number and parsers."""

    __slots__ = ("mav", "name", "parser", "seq", "udp")

    def __init__(self, name: str, udp: UdpLink, mav: Any) -> None:
        self.name = name
        self.udp = udp
        self.mav = mav  # pymavlink: cold-path encoding (and signing); its seq is set per pack
        self.seq = 0  # the link's MAVLink sequence number, shared by both encoders
        self.parser = FastParser()  # hot path (unsigned links); the rest goes to pymavlink


class MavlinkVehicle:
    """MAVLink 2 vehicle ``sysid`` over two loopback UDP links (see module docstring)."""

    def __init__(
        self,
        sysid: int,
        ports: VehiclePorts,
        params: ParamStore,
        state: VehicleState,
        *,
        offboard_timeout: float = 1.0,
        max_body_rate: float = 100.0,
        signing_key: bytes | None = None,
        tlog: BinaryIO | None = None,
        wall_clock_us: Callable[[], int] | None = None,
        on_param_set: Callable[[ParamChange], None] | None = None,
        stream_links: tuple[str, ...] = ("offboard", "gcs"),
        rate_params: RateParams | None = None,
    ) -> None:
        if isinstance(sysid, bool) or not isinstance(sysid, int) or not 1 <= sysid <= 255:
            raise ValueError(f"sysid = {sysid!r}; allowed: integer in [1, 255]")
        if not (math.isfinite(offboard_timeout) and offboard_timeout > 0):
            raise ValueError(f"offboard_timeout = {offboard_timeout!r}; allowed: seconds > 0")
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError(f"signing key of {len(signing_key)} bytes; allowed: exactly 32 bytes")
        self.sysid = sysid
        self.params = params
        #: the autopilot's own parameters (a rigid plant's rate loop: PX4's MC_*RATE_*), served
        #: after the firmware's rows; None: the firmware's only
        self.rate_params = rate_params
        self._n_params = len(PARAMS) + (len(RATE_PARAMS) if rate_params is not None else 0)
        self.state = state
        self.offboard_timeout = offboard_timeout
        if not (math.isfinite(max_body_rate) and max_body_rate > 0):
            raise ValueError(f"max_body_rate = {max_body_rate!r}; allowed: rad/s > 0")
        #: largest |body rate| per axis a setpoint may ask for (rad/s); beyond it the setpoint is
        #: refused, like NaN (default: the firmware's largest FTA_RATE_MAX)
        self.max_body_rate = max_body_rate
        self.setpoint = RateSetpoint()
        self.counters = Counters()
        self.tlog = tlog
        self._wall_us = wall_clock_us
        self._param_hook = on_param_set
        self._signing_key = signing_key
        # signing on: one verifier (replay timestamps) for both links, and a keyless pymavlink
        # that decodes frames once they are verified
        self._verifier = SignatureVerifier(signing_key) if signing_key is not None else None
        self._rx = mav2.MAVLink(None, srcSystem=sysid, srcComponent=_COMP)
        self._rx.robust_parsing = True
        bad_links = set(stream_links) - {"offboard", "gcs"}
        if bad_links:
            raise ValueError(f"stream_links = {stream_links!r}; allowed: 'offboard' and/or 'gcs'")
        self._stream_links = stream_links
        # PX4's vehicle state: boots disarmed in Hold; flies setpoints only when armed in
        # OFFBOARD (``ready``). Read through the properties; changed only by commands and the
        # offboard-loss failsafe
        self._armed = False
        self._custom_mode = CUSTOM_MODE_HOLD
        self._in_offboard = False
        self._ready = False
        self.time_s = 0.0
        self._interval = dict(_STREAMS)
        # a fleet's vehicles spread their streams over each period (golden-ratio phases by
        # sysid: vehicle 1 at 0 s), so the ticks of a worker serving many of them share the
        # cost evenly instead of paying for every vehicle's HEARTBEAT in the same tick
        self._phase = ((sysid - 1) * 0.6180339887498949) % 1.0
        self._next_due = {mid: self._phase / hz for mid, hz in _STREAMS.items()}
        #: both links, offboard first (what close() closes: the links opened so far)
        self.links: tuple[_Link, ...] = ()
        try:
            #: the controller's link (signing link id 0) and the ground station's (link id 1)
            self.offboard = _Link("offboard", UdpLink(ports.offboard_local, ports.offboard_remote),
                                  self._new_mav(0))
            self.links = (self.offboard,)
            self.gcs = _Link("gcs", UdpLink(ports.gcs_local, ports.gcs_remote), self._new_mav(1))
            self.links = (self.offboard, self.gcs)
        except Exception:
            self.close()
            raise
        # which links a frame goes out on: (only, streaming) -> links
        self._route: dict[tuple[str | None, bool], tuple[_Link, ...]] = {}
        for only in (None, "offboard", "gcs"):
            for streaming in (False, True):
                self._route[(only, streaming)] = tuple(
                    lk for lk in self.links if (only is None or lk.name == only)
                    and (not streaming or lk.name in stream_links))
        self._due_min = min(self._next_due.values())  # earliest due of any enabled stream
        self._relay_q = array.array("d", [1.0, 0.0, 0.0, 0.0])  # relay_state's scratch
        self._relay_seq: dict[int, int] = {}  # relay_state: sequence number per relayed system

    def _new_mav(self, link_id: int) -> Any:
        m = mav2.MAVLink(None, srcSystem=self.sysid, srcComponent=_COMP)
        m.robust_parsing = True
        if self._signing_key is not None:
            # wall-clock timestamps, strictly increasing per link; link id = the link's index
            # (ArduPilot: the channel number)
            m.signing = WallClockSigning(self._signing_key, link_id=link_id)
            m.signing.allow_unsigned_callback = _allow_unsigned
        return m

    # ----------------------------------------------------------------- outgoing
    _streaming = False

    def _send(self, msg: Any, *, only: str | None = None) -> None:
        for link in self._route[(only, self._streaming)]:
            mav = link.mav
            mav.seq = link.seq
            buf = msg.pack(mav)
            link.seq = (link.seq + 1) & 0xFF
            self._put(link, buf)

    def _put(self, link: _Link, buf: bytes) -> None:
        link.udp.send(buf)
        self.counters.sent += 1
        if self.tlog is not None:
            self._log(buf)

    def _send_encoded(self, encode: Callable[[int], bytes], only: str | None = None) -> None:
        """Send a frame built by ``encode(seq)`` (the fast codec) on the links it is due on; a
        signed vehicle goes through pymavlink instead (see the callers)."""
        for link in self._route[(only, self._streaming)]:
            seq = link.seq
            link.seq = (seq + 1) & 0xFF
            self._put(link, encode(seq))

    def _log(self, buf: bytes) -> None:
        assert self.tlog is not None
        us = self._wall_us() if self._wall_us is not None else int(self.time_s * 1e6)
        self.tlog.write(struct.pack(">Q", us) + buf)

    def _time_boot_ms(self) -> int:
        return round(self.time_s * 1000.0) & 0xFFFFFFFF

    # ----------------------------------------------------------------- PX4 state
    @property
    def armed(self) -> bool:
        """Armed (HEARTBEAT ``SAFETY_ARMED``): by MAV_CMD_COMPONENT_ARM_DISARM only."""
        return self._armed

    @property
    def custom_mode(self) -> int:
        """PX4 custom mode in force, as in HEARTBEAT (:data:`CUSTOM_MODE_OFFBOARD` or
        :data:`CUSTOM_MODE_HOLD`)."""
        return self._custom_mode

    @property
    def in_offboard(self) -> bool:
        """In OFFBOARD mode (armed or not)."""
        return self._in_offboard

    @property
    def ready(self) -> bool:
        """Armed and in OFFBOARD: the only state in which setpoints are applied."""
        return self._ready

    def _set_state(self, armed: bool, custom_mode: int) -> None:
        """Arming state and mode; leaving ``ready`` zeroes the rates held (a later return to
        ``ready`` waits for a new setpoint instead of reviving an old one)."""
        c = self.counters
        if custom_mode != self._custom_mode:
            c.mode_changes += 1
        if armed and not self._armed:
            c.arms += 1
        elif self._armed and not armed:
            c.disarms += 1
        self._armed = armed
        self._custom_mode = custom_mode
        self._in_offboard = custom_mode == CUSTOM_MODE_OFFBOARD
        ready = armed and self._in_offboard
        if self._ready and not ready:
            self.setpoint.omega = _ZERO_RATES
        self._ready = ready

    def clear_stamp(self) -> None:
        """Forget the stamp of the last setpoint received (``setpoint.time_boot_ms = -1``), so
        that ``take_setpoint`` waits for a new one: the fleet's pre-flight ends with it (its
        zero setpoints carry the first tick's stamp)."""
        self.setpoint.time_boot_ms = -1

    def send_heartbeat(self, *, only: str | None = None) -> None:
        """HEARTBEAT as PX4 sends it: MAV_AUTOPILOT_PX4, the mode in ``custom_mode`` and
        ``base_mode`` (CUSTOM_MODE_ENABLED, AUTO, STABILIZE, GUIDED; SAFETY_ARMED when armed),
        system_status ACTIVE when armed, else STANDBY."""
        armed = self._armed
        base = _BASE_MODE | (mav2.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        status = mav2.MAV_STATE_ACTIVE if armed else mav2.MAV_STATE_STANDBY
        mode = self._custom_mode
        if self._signing_key is not None:
            self._send(self.offboard.mav.heartbeat_encode(
                mav2.MAV_TYPE_QUADROTOR, _AUTOPILOT, base, mode, status), only=only)
            return
        sysid = self.sysid
        self._send_encoded(lambda seq: encode_heartbeat(
            seq, sysid, _COMP, mav2.MAV_TYPE_QUADROTOR, _AUTOPILOT, base, mode, status), only)

    def send_sys_status(self) -> None:
        sensors = mav2.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
        m = self.offboard.mav.sys_status_encode(sensors, sensors, sensors, 0, 0, -1, -1, 0,
                                                self.counters.bad_frames % 65536, 0, 0, 0, 0)
        self._send(m)

    def send_attitude_quaternion(self, *, only: str | None = None) -> None:
        w, x, y, z = self.state.attitude()
        p, q, r = self.state.body_rates()
        if self._signing_key is not None:
            m = self.offboard.mav.attitude_quaternion_encode(self._time_boot_ms(), w, x, y, z, p, q, r)
            self._send(m, only=only)
            return
        ms = round(self.time_s * 1000.0) & 0xFFFFFFFF
        sysid = self.sysid  # the hot-path codec: byte-identical to pymavlink (tested)
        for link in self._route[(only, self._streaming)]:
            seq = link.seq
            link.seq = (seq + 1) & 0xFF
            self._put(link, encode_attitude_quaternion(seq, sysid, _COMP, ms, w, x, y, z, p, q, r))

    def relay_state(self, sysid: int, time_boot_ms: int, x0: float, x1: float, x2: float) -> None:
        """Forward another system's state on the offboard link as a MAVLink router forwards the
        systems it hears over a mesh radio: ATTITUDE_QUATERNION from ``sysid`` (component 1),
        stamped ``time_boot_ms``, its quaternion the rotation vector ``x`` (rad) through the
        firmware's own exp (:func:`firmware_model.so3lite.rotvec_to_quat`), sent as float32;
        body rates 0 (the mesh carries none). For an external controller's neighbours
        (docs/hil.md); each relayed system has its own sequence numbers."""
        if isinstance(sysid, bool) or not isinstance(sysid, int) or not 1 <= sysid <= 255:
            raise ValueError(f"relayed sysid = {sysid!r}; allowed: integer in [1, 255]")
        qb = self._relay_q
        rotvec_to_quat(x0, x1, x2, qb, 0)
        ms = time_boot_ms & 0xFFFFFFFF
        seq = self._relay_seq.get(sysid, 0)
        self._relay_seq[sysid] = (seq + 1) & 0xFF
        if self._signing_key is not None:
            mav = self.offboard.mav
            own = mav.srcSystem
            mav.srcSystem = sysid
            try:
                mav.seq = seq
                buf = mav.attitude_quaternion_encode(ms, qb[0], qb[1], qb[2], qb[3], 0.0, 0.0,
                                                     0.0).pack(mav)
            finally:
                mav.srcSystem = own
            self._put(self.offboard, buf)
            return
        self._put(self.offboard, encode_attitude_quaternion(seq, sysid, _COMP, ms, qb[0], qb[1],
                                                            qb[2], qb[3], 0.0, 0.0, 0.0))

    def send_attitude(self) -> None:
        w, x, y, z = self.state.attitude()
        roll, pitch, yaw = euler_zyx(w, x, y, z)
        p, q, r = self.state.body_rates()
        ms = self._time_boot_ms()
        if self._signing_key is not None:
            self._send(self.offboard.mav.attitude_encode(ms, roll, pitch, yaw, p, q, r))
            return
        sysid = self.sysid
        self._send_encoded(lambda seq: encode_attitude(seq, sysid, _COMP, ms, roll, pitch, yaw,
                                                       p, q, r))

    def send_attitude_target(self) -> None:
        w, x, y, z = self.state.attitude()
        p, q, r = self.applied_rates()
        ms = self._time_boot_ms()
        if self._signing_key is not None:
            self._send(self.offboard.mav.attitude_target_encode(
                ms, TYPE_MASK_BODY_RATES, [w, x, y, z], p, q, r, 0.0))
            return
        sysid = self.sysid
        self._send_encoded(lambda seq: encode_attitude_target(
            seq, sysid, _COMP, ms, TYPE_MASK_BODY_RATES, (w, x, y, z), p, q, r, 0.0))

    def statustext(self, severity: int, text: str) -> None:
        """STATUSTEXT on every link (``text`` cut to its 50 bytes)."""
        raw = text.encode()[:50]
        if self._signing_key is not None:
            self._send(self.offboard.mav.statustext_encode(severity, raw))
            return
        sysid = self.sysid
        self._send_encoded(lambda seq: encode_statustext(seq, sysid, _COMP, severity, raw))

    _SENDERS: ClassVar[dict[int, str]] = {
        mav2.MAVLINK_MSG_ID_HEARTBEAT: "send_heartbeat",
        mav2.MAVLINK_MSG_ID_SYS_STATUS: "send_sys_status",
        mav2.MAVLINK_MSG_ID_ATTITUDE: "send_attitude",
        mav2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: "send_attitude_quaternion",
        mav2.MAVLINK_MSG_ID_ATTITUDE_TARGET: "send_attitude_target",
    }

    def service(self, t: float) -> None:
        """Advance the vehicle's notion of time to ``t`` (s): offboard-loss check, then every
        stream that is due (on the ``stream_links``; in lockstep the offboard link instead gets
        exactly one ATTITUDE_QUATERNION per tick from :meth:`send_attitude_quaternion`)."""
        self.time_s = t
        if self._in_offboard and t - self.setpoint.received_at > self.offboard_timeout:
            self._offboard_loss()
        if t + 1e-9 < self._due_min:
            return  # nothing due (most ticks of a fast control loop)
        due_min = math.inf
        for mid, interval_hz in self._interval.items():
            if interval_hz <= 0:
                continue
            if t + 1e-9 >= self._next_due[mid]:
                # HEARTBEAT goes out on every link (clients find the vehicle by it, e.g. MAVSDK
                # on the offboard port); the other streams only on the stream_links
                self._streaming = mid != _HEARTBEAT
                try:
                    getattr(self, self._SENDERS[mid])()
                finally:
                    self._streaming = False
                period = 1.0 / interval_hz
                nxt = self._next_due[mid] + period
                self._next_due[mid] = nxt if nxt > t else t + period
            due_min = min(due_min, self._next_due[mid])
        self._due_min = due_min

    def _offboard_loss(self) -> None:
        """PX4's offboard-loss failsafe (COM_OF_LOSS_T): no setpoint for ``offboard_timeout``
        in OFFBOARD -> Hold, zero rates. No way back but a new OFFBOARD request."""
        self.counters.offboard_losses += 1
        self._set_state(self._armed, CUSTOM_MODE_HOLD)
        self.statustext(mav2.MAV_SEVERITY_WARNING,
                        f"offboard lost > {self.offboard_timeout:g} s: Hold, zero rates")

    def applied_rates(self) -> tuple[float, float, float]:
        """The rates the plant must apply now: the last setpoint when ``ready`` (armed, in
        OFFBOARD), else zero."""
        return self.setpoint.omega if self._ready else _ZERO_RATES

    # ----------------------------------------------------------------- incoming
    def poll(self, t: float | None = None, *, only: str | None = None, limit: int = 256) -> int:
        """Handle every datagram waiting on both links (or the link ``only``); return how many
        messages were handled. ``t`` stamps setpoints (defaults to the last ``service`` time)."""
        now = self.time_s if t is None else t
        n = 0
        for link in self._route[(only, False)]:
            for data in link.udp.recv_all(limit):
                n += self._datagram(link, data, now)
        return n

    def _datagram(self, link: _Link, data: bytes, now: float) -> int:
        """Handle one datagram; return how many messages it held."""
        if self.tlog is not None:
            self._log(data)
        if self._verifier is not None:
            return self._poll_signed(link, data, now)
        c = self.counters
        n = 0
        parser = link.parser
        before = parser.reject_total
        frames = parser.feed(data)
        c.bad_frames += parser.reject_total - before
        for f in frames:
            if type(f) is SetAttitudeTarget:
                n += 1
                c.received += 1
                bt = c.by_type
                bt["SET_ATTITUDE_TARGET"] = bt.get("SET_ATTITUDE_TARGET", 0) + 1
                if f.target_system != self.sysid and f.target_system != 0:
                    c.wrong_target += 1
                else:
                    self._on_set_attitude_target(link, f, now)
            elif type(f) is RawFrame:
                n += self._pymavlink(link, f.data, now)
            else:  # a decoded message the vehicle does not act on (e.g. a GCS heartbeat)
                n += 1
                c.received += 1
        return n

    def take_setpoint(self, time_boot_ms: int, t: float | None = None, limit: int = 64) -> bool:
        """Handle offboard datagrams one at a time until the setpoint stamped ``time_boot_ms``
        is in force (True), the socket is empty or ``limit`` were read (False). For a loop
        that has just sent that setpoint: one ``recvfrom`` in the common case. A datagram that
        is one unsigned SET_ATTITUDE_TARGET is decoded in place (same checks and counters as
        :meth:`poll`); anything else goes the general way."""
        sp = self.setpoint
        if sp.time_boot_ms == time_boot_ms:
            return True
        link = self.offboard
        recv = link.udp.recv_one
        single = link.parser.single
        fast = self._verifier is None
        sysid = self.sysid
        c = self.counters
        now = self.time_s if t is None else t
        for _ in range(limit):
            data = recv()
            if data is None:
                return False
            v = single(data, _SAT, _P_SAT) if fast else None
            if v is not None and (v[9] == sysid or v[9] == 0):
                if self.tlog is not None:
                    self._log(data)
                c.received += 1
                bt = c.by_type
                bt["SET_ATTITUDE_TARGET"] = bt.get("SET_ATTITUDE_TARGET", 0) + 1
                # fields: time_boot_ms, q[4], roll, pitch, yaw rates, thrust, target sys/comp, mask
                self._setpoint(v[11], v[5], v[6], v[7], v[0], now)
            else:
                self._datagram(link, data, now)
            if sp.time_boot_ms == time_boot_ms:
                return True
        return False

    def _pymavlink(self, link: _Link, data: bytes, now: float) -> int:
        try:
            msgs = link.mav.parse_buffer(data) or []
        except Exception:  # pymavlink raises on some malformed input
            self.counters.bad_frames += 1
            return 0
        for msg in msgs:
            self._handle(link, msg, now)
        return len(msgs)

    def _poll_signed(self, link: _Link, data: bytes, now: float) -> int:
        """Signing on: every frame of ``data`` is verified (signature, then replay timestamp)
        before it is decoded; unsigned, badly signed and replayed frames are counted apart."""
        assert self._verifier is not None
        c = self.counters
        parser = link.parser
        before = parser.reject_total
        frames = parser.feed(data)
        c.bad_frames += parser.reject_total - before
        n = 0
        for f in frames:
            if type(f) is not RawFrame or not f.signed:  # the parser decodes unsigned hot frames
                c.unsigned_rejected += 1
                continue
            verdict = self._verifier.check(f.data, f.sysid, f.compid)
            if verdict is SignatureVerdict.BAD_SIGNATURE:
                c.bad_signature += 1
                continue
            if verdict is SignatureVerdict.REPLAYED:
                c.replayed += 1
                continue
            sig = link.mav.signing  # our next timestamp: at least the newest one received
            ts = SignatureVerifier.timestamp_of(f.data)
            if ts > sig.timestamp:
                sig.timestamp = ts
            try:
                msgs = self._rx.parse_buffer(f.data) or []
            except Exception:
                c.bad_frames += 1
                continue
            for msg in msgs:
                self._handle(link, msg, now)
            n += len(msgs)
        return n

    def _handle(self, link: _Link, msg: Any, now: float) -> None:
        c = self.counters
        typ = msg.get_type()
        if typ == "BAD_DATA" or typ.startswith("UNKNOWN"):  # bad CRC/length, or unknown id
            c.bad_frames += 1
            return
        c.received += 1
        c.by_type[typ] = c.by_type.get(typ, 0) + 1
        target = getattr(msg, "target_system", None)
        if target is not None and target not in (0, self.sysid):
            c.wrong_target += 1
            return
        handler = _HANDLERS.get(typ)
        if handler is not None:
            handler(self, link, msg, now)

    def _on_set_attitude_target(self, link: _Link, msg: Any, now: float) -> None:
        self._setpoint(msg.type_mask, float(msg.body_roll_rate), float(msg.body_pitch_rate),
                       float(msg.body_yaw_rate), int(msg.time_boot_ms), now)

    def _setpoint(self, type_mask: int, p: float, q: float, r: float, time_boot_ms: int,
                  now: float) -> None:
        """A SET_ATTITUDE_TARGET's body rates (rad/s, FRD): in force from ``now`` when the
        vehicle is ``ready``, else ignored (counted; it still refreshes the offboard signal and
        the stamp); refused (counted, and said in a STATUSTEXT) if they are ignored by
        ``type_mask``, NaN or beyond ``max_body_rate``."""
        lim = self.max_body_rate
        if type_mask & _IGNORE_RATES or not (-lim <= p <= lim and -lim <= q <= lim
                                             and -lim <= r <= lim):  # False for NaN too
            self.counters.setpoints_rejected += 1
            # STATUSTEXT holds 50 characters: the field, the value and what is allowed
            if type_mask & _IGNORE_RATES:
                why = f"type_mask={type_mask}: rates ignored, bits 0-2"
            else:
                bad = next(v for v in (p, q, r) if not -lim <= v <= lim)
                why = f"rate {bad:.3g} rad/s refused: |w|<={lim:g}"
            self.statustext(mav2.MAV_SEVERITY_WARNING, f"SET_ATT_TGT {why}"[:50])
            return
        sp = self.setpoint  # updated in place (the plant reads it every tick)
        if self._ready:
            sp.omega = (p, q, r)
        else:  # disarmed or not in OFFBOARD: the signal counts (PX4's stream check), not the rates
            self.counters.setpoints_ignored += 1
        sp.received_at = now
        sp.time_boot_ms = time_boot_ms
        sp.count += 1
        self.counters.setpoints += 1

    def _param_row(self, k: int) -> tuple[str, str, int | float, int | float, int | float, str,
                                           str]:
        """Row ``k`` of the table served: the firmware's rows, then the autopilot's."""
        n = len(PARAMS)
        return PARAMS[k] if k < n else RATE_PARAMS[k - n]

    def _param_get(self, k: int) -> float:
        n = len(PARAMS)
        if k < n:
            return self.params.values[k]
        assert self.rate_params is not None
        return self.rate_params.values[k - n]

    def _param_find(self, name: str) -> int:
        """Index of ``name`` in the table served; -1 when unknown."""
        k = param_index(name)
        if k < 0 and self.rate_params is not None:
            r = self.rate_params.index(name)
            return len(PARAMS) + r if r >= 0 else -1
        return k

    def _param_store(self, k: int, name: str, value: float) -> None:
        """Validate and store (``KeyError`` / ``ValueError`` naming the range on refusal)."""
        if k < len(PARAMS):
            self.params.set(name, value)
        else:
            assert self.rate_params is not None
            self.rate_params.set(name, value)

    def _param_value(self, k: int) -> Any:
        # every parameter as MAV_PARAM_TYPE_REAL32 holding its value (integers: exact, their
        # maxima are below 2^24): MAVProxy, MAVSDK and QGroundControl all read a REAL32 as the
        # float it is, whereas each decodes an INT32 its own way (bytewise or not, by autopilot)
        return self.offboard.mav.param_value_encode(self._param_row(k)[0].encode(),
                                                    self._param_get(k),
                                                    mav2.MAV_PARAM_TYPE_REAL32, self._n_params, k)

    def _on_param_request_list(self, link: _Link, msg: Any, now: float) -> None:
        for k in range(self._n_params):
            self._send(self._param_value(k), only=link.name)

    def _on_param_request_read(self, link: _Link, msg: Any, now: float) -> None:
        k = int(msg.param_index)
        if k < 0:
            k = self._param_find(_param_id(msg.param_id))
        if 0 <= k < self._n_params:
            self._send(self._param_value(k), only=link.name)

    def _on_param_set(self, link: _Link, msg: Any, now: float) -> None:
        name = _param_id(msg.param_id)
        k = self._param_find(name)
        if k < 0:
            self.counters.params_rejected += 1
            self.statustext(mav2.MAV_SEVERITY_WARNING, f"unknown parameter {name[:30]}")
            return
        row = self._param_row(k)
        raw = float(msg.param_value)
        if row[1] == "i":
            value: float = float(struct.unpack("<i", struct.pack("<f", raw))[0])
            if msg.param_type not in (mav2.MAV_PARAM_TYPE_INT32, mav2.MAV_PARAM_TYPE_INT16,
                                      mav2.MAV_PARAM_TYPE_INT8, mav2.MAV_PARAM_TYPE_UINT8,
                                      mav2.MAV_PARAM_TYPE_UINT16, mav2.MAV_PARAM_TYPE_UINT32):
                value = raw  # a client that sent the value as a plain float
        else:
            value = raw
        try:
            old = self._param_get(k)
            self._param_store(k, name, value)
            self.counters.params_set += 1
        except (KeyError, ValueError):
            self.counters.params_rejected += 1
            # STATUSTEXT holds 50 characters: name, value and the allowed range, tersely
            self.statustext(mav2.MAV_SEVERITY_WARNING,
                            f"{name}={value:.6g} refused: [{row[3]:g},{row[4]:g}]"[:50])
        else:  # outside the try: a failing hook is not a refused value
            if self._param_hook is not None:
                self._param_hook(ParamChange(name, old, self._param_get(k), now, link.name,
                                             msg.get_srcSystem(), msg.get_srcComponent()))
        # PARAM_SET is always answered with the value now in force (unchanged on rejection)
        self._send(self._param_value(k))

    def _on_mission_request_list(self, link: _Link, msg: Any, now: float) -> None:
        # no mission storage: answer "empty" (QGroundControl asks on connect, and without an
        # answer retries, then reports "Mission transfer failed")
        m = link.mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                          int(msg.mission_type))
        self._send(m, only=link.name)

    def _ack(self, link: _Link, msg: Any, result: int, command: int = -1) -> None:
        """COMMAND_ACK to the sender of ``msg`` (for ``command``, default ``msg.command``); a
        refusal of a supported command is counted in ``commands_denied``."""
        if result in (mav2.MAV_RESULT_DENIED, mav2.MAV_RESULT_TEMPORARILY_REJECTED):
            self.counters.commands_denied += 1
        m = link.mav.command_ack_encode(msg.command if command < 0 else command, result, 0, 0,
                                        msg.get_srcSystem(), msg.get_srcComponent())
        self._send(m, only=link.name)

    def _deny(self, link: _Link, msg: Any, why: str, command: int = -1,
              result: int = mav2.MAV_RESULT_DENIED) -> None:
        """A refused command: STATUSTEXT ``why`` (50 characters at most) and the ACK."""
        self.statustext(mav2.MAV_SEVERITY_WARNING, why[:50])
        self._ack(link, msg, result, command)

    def _set_mode(self, link: _Link, msg: Any, base_mode: float, main_mode: float,
                  sub_mode: float, now: float, command: int) -> None:
        """MAV_CMD_DO_SET_MODE (COMMAND_LONG or COMMAND_INT; SET_MODE is mapped to it, as PX4
        does): ``base_mode`` must carry CUSTOM_MODE_ENABLED (other bits, e.g. MAVSDK's 128 when
        armed or 32 with HIL, are ignored), PX4 ``main_mode`` 6 (OFFBOARD, any sub mode) or 4 with
        ``sub_mode`` 3 (Hold). OFFBOARD needs setpoints streaming: the last valid one within
        :data:`OFFBOARD_STREAM_AGE` s of ``now``."""
        vals = (base_mode, main_mode, sub_mode)
        # DENIED, not UNSUPPORTED: the command is supported (UNSUPPORTED says it is not), the
        # values given never will be, and PX4 answers DENIED for parameter values it cannot take
        # (DO_SET_HOME non-finite, MISSION_START out of range); TEMPORARILY_REJECTED is kept for
        # "not now, ask again", as PX4 and MAVLink mean it: OFFBOARD before setpoints stream
        if not all(math.isfinite(v) and v == math.floor(v) and 0 <= v <= 255 for v in vals):
            self._deny(link, msg, "DO_SET_MODE " + "/".join(f"{v:g}" for v in vals)
                       + ": integers 0-255", command)
            return
        base, main, sub = int(base_mode), int(main_mode), int(sub_mode)
        if not base & mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._deny(link, msg, f"DO_SET_MODE base_mode={base}: needs custom bit 1", command)
            return
        if main == PX4_MAIN_OFFBOARD:
            if now - self.setpoint.received_at > OFFBOARD_STREAM_AGE:  # -inf: none yet
                self._deny(link, msg, "OFFBOARD refused: no setpoint stream (> 2 Hz)", command,
                           mav2.MAV_RESULT_TEMPORARILY_REJECTED)
                return
            mode = CUSTOM_MODE_OFFBOARD
        elif main == PX4_MAIN_AUTO and sub == PX4_SUB_AUTO_LOITER:
            mode = CUSTOM_MODE_HOLD
        else:
            self._deny(link, msg, f"mode {main}/{sub} unsupported: OFFBOARD 6, Hold 4/3", command)
            return
        self._set_state(self._armed, mode)
        self._ack(link, msg, mav2.MAV_RESULT_ACCEPTED, command)

    def _arm_disarm(self, link: _Link, msg: Any, action: float) -> None:
        """MAV_CMD_COMPONENT_ARM_DISARM: ``action`` (param1) exactly 1 arms, 0 disarms; param2
        (21196: forced) changes nothing here, as this vehicle has no pre-arm checks to skip.
        Anything else is refused (PX4 rounds param1 and would arm on 0.5; refusing it is safer)."""
        if action == 1.0:
            self._set_state(True, self._custom_mode)
        elif action == 0.0:
            self._set_state(False, self._custom_mode)
        else:
            self._deny(link, msg, f"ARM_DISARM param1={action:g}: allowed 0 or 1")
            return
        self._ack(link, msg, mav2.MAV_RESULT_ACCEPTED)

    def _on_set_mode(self, link: _Link, msg: Any, now: float) -> None:
        # SET_MODE (#11, deprecated, some clients still send it): as PX4, a DO_SET_MODE with
        # custom_mode split into main (bits 16-23) and sub mode (bits 24-31), answered by a
        # COMMAND_ACK for DO_SET_MODE
        self.counters.commands += 1
        cm = int(msg.custom_mode)
        self._set_mode(link, msg, float(msg.base_mode), float((cm >> 16) & 0xFF),
                       float((cm >> 24) & 0xFF), now, mav2.MAV_CMD_DO_SET_MODE)

    def _on_command_int(self, link: _Link, msg: Any, now: float) -> None:
        c = self.counters
        c.commands += 1
        if msg.target_component not in (0, _COMP):
            c.wrong_target += 1
            return
        if int(msg.command) == mav2.MAV_CMD_DO_SET_MODE:
            self._set_mode(link, msg, float(msg.param1), float(msg.param2), float(msg.param3),
                           now, mav2.MAV_CMD_DO_SET_MODE)
        else:
            c.unsupported_commands += 1
            self._ack(link, msg, mav2.MAV_RESULT_UNSUPPORTED)

    def _on_command_long(self, link: _Link, msg: Any, now: float) -> None:
        c = self.counters
        c.commands += 1
        if msg.target_component not in (0, _COMP):
            c.wrong_target += 1
            return
        cmd = int(msg.command)
        if cmd == mav2.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid = _msg_id(msg.param1)
            interval_us = float(msg.param2)
            if mid not in self._interval or not math.isfinite(interval_us):
                self._ack(link, msg, mav2.MAV_RESULT_DENIED)
                return
            # HEARTBEAT is shared by every client of the link: slower than 1 Hz (or off) would
            # make the others think the vehicle lost (QGroundControl: after 3.5 s)
            if mid == _HEARTBEAT and (interval_us == -1 or interval_us > 1e6):
                self._deny(link, msg, f"HEARTBEAT interval {interval_us:g} us: >= 1 Hz only")
                return
            if interval_us == -1:
                self._interval[mid] = 0.0
            elif interval_us == 0:
                self._interval[mid] = _STREAMS[mid]
            elif interval_us > 0:
                self._interval[mid] = min(1e6 / interval_us, 1000.0)
            else:
                self._ack(link, msg, mav2.MAV_RESULT_DENIED)
                return
            self._next_due[mid] = self.time_s
            self._due_min = min(self._due_min, self.time_s)
            self._ack(link, msg, mav2.MAV_RESULT_ACCEPTED)
        elif cmd == mav2.MAV_CMD_REQUEST_MESSAGE:
            mid = _msg_id(msg.param1)
            if mid == mav2.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
                self._ack(link, msg, mav2.MAV_RESULT_ACCEPTED)
                self._send(self._autopilot_version(link), only=link.name)
            elif mid == PROTOCOL_VERSION_ID:  # QGroundControl's handshake (else: MAVLink 1)
                self._ack(link, msg, mav2.MAV_RESULT_ACCEPTED)
                self._send(ProtocolVersion(), only=link.name)
            elif mid in self._SENDERS:
                self._ack(link, msg, mav2.MAV_RESULT_ACCEPTED)
                getattr(self, self._SENDERS[mid])()
            else:
                self._ack(link, msg, mav2.MAV_RESULT_UNSUPPORTED)
        elif cmd == mav2.MAV_CMD_DO_SET_MODE:
            self._set_mode(link, msg, float(msg.param1), float(msg.param2), float(msg.param3),
                           now, cmd)
        elif cmd == mav2.MAV_CMD_COMPONENT_ARM_DISARM:
            self._arm_disarm(link, msg, float(msg.param1))
        elif cmd == mav2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._ack(link, msg, mav2.MAV_RESULT_ACCEPTED)
            self._send(self._autopilot_version(link), only=link.name)
        else:
            c.unsupported_commands += 1
            self._ack(link, msg, mav2.MAV_RESULT_UNSUPPORTED)

    def _autopilot_version(self, link: _Link) -> Any:
        return link.mav.autopilot_version_encode(
            _CAPS, 0x00010000, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.sysid)

    def _on_ftp(self, link: _Link, msg: Any, now: float) -> None:
        req = bytes(msg.payload)
        seq = struct.unpack_from("<H", req, 0)[0] if len(req) >= 2 else 0
        session = req[2] if len(req) > 2 else 0
        opcode = req[3] if len(req) > 3 else 0
        # NAK (129) with FileNotFound (10) for opens, UnknownCommand (9) otherwise: no MAVFTP
        err = 10 if opcode in (4, 6, 7) else 9
        payload = bytearray(251)
        struct.pack_into("<HBBBBBB", payload, 0, (seq + 1) % 65536, session, 129, 1, opcode, 0, 0)
        payload[12] = err
        m = link.mav.file_transfer_protocol_encode(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                                   list(payload))
        self.counters.ftp_nak += 1
        self._send(m, only=link.name)

    def close(self) -> None:
        for link in self.links:
            link.udp.close()

    def __enter__(self) -> MavlinkVehicle:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _allow_unsigned(mav: Any, msgid: int) -> bool:
    # with signing on, unsigned frames are rejected by the vehicle itself (counted), except none
    return False


def _msg_id(param: float) -> int:
    """A COMMAND_LONG parameter that names a message id, as an int; -1 (no such message) when
    it is NaN or infinite, which ``int()`` would raise on."""
    v = float(param)
    return int(v) if math.isfinite(v) else -1


def _param_id(raw: Any) -> str:
    s = raw.decode(errors="replace") if isinstance(raw, bytes) else str(raw)
    return s.split("\x00", 1)[0]


def euler_zyx(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad; ZYX, as MAVLink ATTITUDE) of a unit quaternion body -> NED."""
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    s = 2.0 * (w * y - z * x)
    pitch = math.copysign(math.pi / 2, s) if abs(s) >= 1.0 else math.asin(s)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


_HANDLERS: dict[str, Callable[[MavlinkVehicle, _Link, Any, float], None]] = {
    "SET_ATTITUDE_TARGET": MavlinkVehicle._on_set_attitude_target,
    "PARAM_REQUEST_LIST": MavlinkVehicle._on_param_request_list,
    "PARAM_REQUEST_READ": MavlinkVehicle._on_param_request_read,
    "PARAM_SET": MavlinkVehicle._on_param_set,
    "COMMAND_LONG": MavlinkVehicle._on_command_long,
    "COMMAND_INT": MavlinkVehicle._on_command_int,
    "SET_MODE": MavlinkVehicle._on_set_mode,
    "FILE_TRANSFER_PROTOCOL": MavlinkVehicle._on_ftp,
    "MISSION_REQUEST_LIST": MavlinkVehicle._on_mission_request_list,
}

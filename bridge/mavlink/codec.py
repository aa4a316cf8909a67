"""Hot-path MAVLink 2 codec for the messages a fleet exchanges every control tick.

Stock pymavlink builds a message object per frame and costs tens of microseconds for an
encode plus a parse; a fleet of N agents pays that N times per tick. This module encodes and
decodes the five per-tick messages with precompiled :class:`struct.Struct` objects and a CRC
computed in C, and produces **the same bytes as pymavlink's** ``msg.pack(mav)`` for an unsigned
MAVLink 2 link (property-tested against pymavlink in ``tests/test_mavcodec.py``):

==========================  ====  =========  ====================================================
message                     id    crc_extra  wire payload (MAVLink orders fields by type size)
==========================  ====  =========  ====================================================
HEARTBEAT                   0     50         custom_mode u32, type, autopilot, base_mode,
                                             system_status, mavlink_version (u8) — 9 bytes
ATTITUDE                    30    39         time_boot_ms u32, roll, pitch, yaw, rollspeed,
                                             pitchspeed, yawspeed (f32) — 28 bytes
ATTITUDE_QUATERNION         31    246        time_boot_ms u32, q1..q4, rollspeed, pitchspeed,
                                             yawspeed (f32); extension repr_offset_q f32[4] — 48
SET_ATTITUDE_TARGET         82    49         time_boot_ms u32, q f32[4], body roll/pitch/yaw
                                             rate, thrust (f32), target_system, target_component,
                                             type_mask (u8) — 39; extension thrust_body f32[3] — 51
ATTITUDE_TARGET             83    22         time_boot_ms u32, q f32[4], body rates, thrust (f32),
                                             type_mask (u8) — 37 bytes
==========================  ====  =========  ====================================================

Frame: ``0xFD, len, incompat_flags, compat_flags, seq, sysid, compid, msgid (3 bytes, LE)``,
the payload with trailing zero bytes removed (at least one byte kept), then the X.25
(CRC-16/MCRF4XX) checksum of everything after the magic plus the message's ``crc_extra``,
little-endian. A receiver zero-fills a short payload back to full length, so a zero extension
costs nothing on the wire.

Encoding
    ``encode_heartbeat``, ``encode_attitude``, ``encode_attitude_quaternion``,
    ``encode_set_attitude_target``, ``encode_attitude_target``: unsigned MAVLink 2 frames,
    ``incompat_flags = compat_flags = 0``. Field values go to the wire as they are (NaN and
    infinities included, as pymavlink does; several MAVLink fields use NaN for "not set");
    a value the wire type cannot hold (an int out of range, a float beyond float32, an array
    of the wrong length) raises ``ValueError`` naming the field, its value and the range.
    Signed outgoing frames are pymavlink's job (``MAVLink.setup_signing``): signing needs a key
    and a timestamp state this module does not keep.

Decoding
    :func:`parse_frames` (a pure function over one buffer) and :class:`FastParser` (datagrams or
    a byte stream, with counters). Each frame found becomes either a typed named tuple
    (:class:`Heartbeat`, :class:`Attitude`, :class:`AttitudeQuaternion`,
    :class:`SetAttitudeTarget`, :class:`AttitudeTarget`; fields in pymavlink's order after
    ``msgid, sysid, compid, seq``) or a :class:`RawFrame` holding the complete frame bytes,
    which the caller hands to pymavlink (``mav.parse_buffer(raw.data)``). Raw frames are those
    of every other message id, and **every signed frame** (incompat flag 0x01), hot ids
    included. Signed frames are left to pymavlink on purpose: checking a
    signature needs the secret key and pymavlink's per-stream replay timestamps, and decoding
    fields of an unverified signed frame would invite trusting them. A signed frame's CRC is
    still checked, and its 13-byte signature block is ``RawFrame.signature``. On a link that
    requires signing, route all frames to pymavlink (unsigned hot frames would otherwise bypass
    ``allow_unsigned_callback``).

    Validation, never raising on bad input: the magic (0xFD, or 0xFE for MAVLink 1), the
    incompat flags (only 0x01 is known, as in pymavlink), the length (the frame must fit in the
    buffer), and the CRC whenever the message's ``crc_extra`` is known (default: every message
    of pymavlink's ``common`` dialect; :attr:`RawFrame.crc_checked` says whether it was). A
    rejected candidate costs one byte and the scan resumes at the next magic byte, so a good
    frame right after a corrupt one is still found (pymavlink instead drops the whole claimed
    length). While resynchronising, a frame whose CRC cannot be checked is not trusted. A
    payload longer than the message (a newer dialect's extensions) is cut to the known fields, a
    shorter one zero-filled, as pymavlink does. Rejects are counted by reason (:class:`Rejects`).
    MAVLink 1 frames (magic 0xFE) of the five messages are decoded as well.

Use, on a UDP offboard link (one parser per link; ``mav`` a pymavlink ``MAVLink`` for the rest)::

    parser = FastParser()
    for frame in parser.feed(datagram):
        if type(frame) is AttitudeQuaternion:
            ...  # frame.q1 .. frame.q4, frame.rollspeed, ...
        elif type(frame) is RawFrame:
            mav.parse_buffer(frame.data)  # anything else, signed frames included
    # body rates only: type_mask 64 | 128 ignores thrust and attitude
    q_any = (1.0, 0.0, 0.0, 0.0)
    cmd = encode_set_attitude_target(seq, 255, 190, t_ms, 1, 1, 0b11000000, q_any, wx, wy, wz, 0.0)

Benchmark: :func:`bench_codec` (ours against pymavlink, side by side).

No module-level mutable state: the tables below are tuples, bytes and read-only mappings.
"""

from __future__ import annotations

import math
import struct
import time
from binascii import crc_hqx
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, NamedTuple, SupportsFloat

from pymavlink.dialects.v20 import common as _common

__all__ = [
    "COMMON_CRC_EXTRAS",
    "HOT_CRC_EXTRAS",
    "MSG_ID_ATTITUDE",
    "MSG_ID_ATTITUDE_QUATERNION",
    "MSG_ID_ATTITUDE_TARGET",
    "MSG_ID_HEARTBEAT",
    "MSG_ID_SET_ATTITUDE_TARGET",
    "PAYLOAD_ATTITUDE_QUATERNION",
    "PAYLOAD_SET_ATTITUDE_TARGET",
    "Attitude",
    "AttitudeQuaternion",
    "AttitudeTarget",
    "FastParser",
    "Frame",
    "Heartbeat",
    "ParseStats",
    "RawFrame",
    "Rejects",
    "SetAttitudeTarget",
    "bench_codec",
    "crc_x25",
    "encode_attitude",
    "encode_attitude_quaternion",
    "encode_attitude_target",
    "encode_heartbeat",
    "encode_set_attitude_target",
    "encode_statustext",
    "parse_frames",
]

MSG_ID_HEARTBEAT = 0
MSG_ID_ATTITUDE = 30
MSG_ID_ATTITUDE_QUATERNION = 31
MSG_ID_SET_ATTITUDE_TARGET = 82
MSG_ID_ATTITUDE_TARGET = 83

_CRC_EXTRA_HEARTBEAT = 50
_CRC_EXTRA_ATTITUDE = 39
_CRC_EXTRA_ATTITUDE_QUATERNION = 246
_CRC_EXTRA_SET_ATTITUDE_TARGET = 49
_CRC_EXTRA_ATTITUDE_TARGET = 22
_CRC_EXTRA_STATUSTEXT = 83
MSG_ID_STATUSTEXT = 253

HOT_CRC_EXTRAS: Mapping[int, int] = MappingProxyType(
    {
        MSG_ID_HEARTBEAT: _CRC_EXTRA_HEARTBEAT,
        MSG_ID_ATTITUDE: _CRC_EXTRA_ATTITUDE,
        MSG_ID_ATTITUDE_QUATERNION: _CRC_EXTRA_ATTITUDE_QUATERNION,
        MSG_ID_SET_ATTITUDE_TARGET: _CRC_EXTRA_SET_ATTITUDE_TARGET,
        MSG_ID_ATTITUDE_TARGET: _CRC_EXTRA_ATTITUDE_TARGET,
    }
)
"""``crc_extra`` of the five messages this module encodes and decodes, by message id."""

COMMON_CRC_EXTRAS: Mapping[int, int] = MappingProxyType(
    {int(cls.id): int(cls.crc_extra) for cls in _common.mavlink_map.values()}
)
"""``crc_extra`` of every message of pymavlink's ``common`` dialect (the parsers' default)."""

# ---------------------------------------------------------------------------------------------
# CRC-16/MCRF4XX ("X.25" in MAVLink): poly 0x1021 reflected, init 0xFFFF, no final xor.
# binascii.crc_hqx is the same polynomial, unreflected, table-driven in C. Reflecting the input
# bytes and the register maps one onto the other: mcrf4xx(d) = rev16(crc_hqx(rev8(d), 0xFFFF)).
# The byte reversal is one bytes.translate call, so the whole CRC runs in C.

_REV8 = bytes(int(f"{i:08b}"[::-1], 2) for i in range(256))
"""Bit-reversal of each byte value, a ``bytes.translate`` table."""

_REV8_ONE = tuple(bytes((_REV8[i],)) for i in range(256))
"""``_REV8_ONE[x]`` is the one-byte string of bit-reversed ``x`` (the crc_extra byte)."""


def crc_x25(data: bytes | bytearray | memoryview, crc_extra: int) -> int:
    """X.25 checksum of a MAVLink frame as the wire carries it (``0 <= result < 2**16``).

    Parameters
    ----------
    data
        The frame after its magic byte up to the end of the payload (header and payload).
    crc_extra
        The message's ``crc_extra`` seed byte (0..255), appended to ``data``.
    """
    if not 0 <= crc_extra <= 255:
        raise ValueError(f"crc_extra = {crc_extra!r}; allowed: 0..255")
    if isinstance(data, memoryview):
        data = data.tobytes()
    r = crc_hqx(_REV8_ONE[crc_extra], crc_hqx(data.translate(_REV8), 0xFFFF))
    return (_REV8[r & 0xFF] << 8) | _REV8[r >> 8]


# ---------------------------------------------------------------------------------------------
# Encoding

_HDR9 = struct.Struct("<BBBBBBBBB")  # the header after the 0xFD magic
_CRC_BE = struct.Struct(">H")

_P_HEARTBEAT = struct.Struct("<IBBBBB")
_P_ATTITUDE = struct.Struct("<Iffffff")
_P_ATTITUDE_QUATERNION = struct.Struct("<Ifffffff4f")
_P_SET_ATTITUDE_TARGET = struct.Struct("<I4fffffBBB3f")
_P_ATTITUDE_TARGET = struct.Struct("<I4fffffB")
_P_STATUSTEXT = struct.Struct("<B50sHB")
#: Full-length payload structs for :meth:`FastParser.single` (fields in wire order)
PAYLOAD_ATTITUDE_QUATERNION = _P_ATTITUDE_QUATERNION
PAYLOAD_SET_ATTITUDE_TARGET = _P_SET_ATTITUDE_TARGET

_ZEROS = bytes(64)  # zero fill for a truncated payload (the longest here is 51 bytes)


def _frame(payload: bytes, seq: int, sysid: int, compid: int, msgid: int, crc_extra: int) -> bytes:
    """Wrap a full-length payload into an unsigned MAVLink 2 frame (pymavlink's ``_pack``)."""
    p = payload.rstrip(b"\x00") or b"\x00"
    body = _HDR9.pack(len(p), 0, 0, seq, sysid, compid, msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16) + p
    r = crc_hqx(_REV8_ONE[crc_extra], crc_hqx(body.translate(_REV8), 0xFFFF))
    # the wire wants rev16(r) little-endian, which is r big-endian with each byte reversed
    return b"\xfd" + body + _CRC_BE.pack(r).translate(_REV8)


_ALLOWED = MappingProxyType(
    {
        "B": "an integer 0..255",
        "H": "an integer 0..65535",
        "I": "an integer 0..4294967295",
        "f": "a float within float32 range (|x| <= 3.4028235e38), NaN or inf",
    }
)


def _bad_field(message: str, fields: Sequence[tuple[str, str, object]], err: Exception) -> ValueError:
    """The error for an encoder call whose values do not fit the wire (the cold path): names the
    first offending field, its value and the allowed range. ``fields``: (name, code, value),
    code a struct code, with a count for arrays (``"4f"``)."""
    header = {"seq", "sysid", "compid"}
    for name, code, value in fields:
        where = name if name in header else f"{message}.{name}"
        kind = code[-1]
        count = int(code[:-1] or "1")
        try:
            if count == 1:
                struct.pack("<" + kind, value)
                continue
            items = list(value)  # type: ignore[call-overload]
        except (struct.error, OverflowError, TypeError):
            return ValueError(f"{where} = {value!r}; allowed: {_ALLOWED[kind]}")
        if len(items) != count:
            return ValueError(f"{where} = {value!r}; allowed: a sequence of {count} floats")
        for k, item in enumerate(items):
            try:
                struct.pack("<" + kind, item)
            except (struct.error, OverflowError, TypeError):
                return ValueError(f"{where}[{k}] = {item!r}; allowed: {_ALLOWED[kind]}")
    return ValueError(f"{message}: {err}")


def _hdr(seq: int, sysid: int, compid: int) -> list[tuple[str, str, object]]:
    return [("seq", "B", seq), ("sysid", "B", sysid), ("compid", "B", compid)]


def encode_heartbeat(
    seq: int,
    sysid: int,
    compid: int,
    type: int,
    autopilot: int,
    base_mode: int,
    custom_mode: int,
    system_status: int,
    mavlink_version: int = 3,
) -> bytes:
    """HEARTBEAT (#0) as an unsigned MAVLink 2 frame; ``type`` is MAV_TYPE, ``autopilot``
    MAV_AUTOPILOT, ``base_mode`` MAV_MODE_FLAG bits, ``system_status`` MAV_STATE."""
    try:
        payload = _P_HEARTBEAT.pack(custom_mode, type, autopilot, base_mode, system_status, mavlink_version)
        return _frame(payload, seq, sysid, compid, MSG_ID_HEARTBEAT, _CRC_EXTRA_HEARTBEAT)
    except (struct.error, OverflowError, TypeError) as err:
        fields: list[tuple[str, str, object]] = [
            ("type", "B", type),
            ("autopilot", "B", autopilot),
            ("base_mode", "B", base_mode),
            ("custom_mode", "I", custom_mode),
            ("system_status", "B", system_status),
            ("mavlink_version", "B", mavlink_version),
        ]
        raise _bad_field("HEARTBEAT", _hdr(seq, sysid, compid) + fields, err) from err


def encode_attitude(
    seq: int,
    sysid: int,
    compid: int,
    time_boot_ms: int,
    roll: SupportsFloat,
    pitch: SupportsFloat,
    yaw: SupportsFloat,
    rollspeed: SupportsFloat,
    pitchspeed: SupportsFloat,
    yawspeed: SupportsFloat,
) -> bytes:
    """ATTITUDE (#30): Euler angles (rad) and body rates (rad/s), FRD body, NED frame."""
    try:
        payload = _P_ATTITUDE.pack(time_boot_ms, roll, pitch, yaw, rollspeed, pitchspeed, yawspeed)
        return _frame(payload, seq, sysid, compid, MSG_ID_ATTITUDE, _CRC_EXTRA_ATTITUDE)
    except (struct.error, OverflowError, TypeError) as err:
        fields: list[tuple[str, str, object]] = [
            ("time_boot_ms", "I", time_boot_ms),
            ("roll", "f", roll),
            ("pitch", "f", pitch),
            ("yaw", "f", yaw),
            ("rollspeed", "f", rollspeed),
            ("pitchspeed", "f", pitchspeed),
            ("yawspeed", "f", yawspeed),
        ]
        raise _bad_field("ATTITUDE", _hdr(seq, sysid, compid) + fields, err) from err


def encode_attitude_quaternion(
    seq: int,
    sysid: int,
    compid: int,
    time_boot_ms: int,
    q1: SupportsFloat,
    q2: SupportsFloat,
    q3: SupportsFloat,
    q4: SupportsFloat,
    rollspeed: SupportsFloat,
    pitchspeed: SupportsFloat,
    yawspeed: SupportsFloat,
    repr_offset_q: Sequence[float] = (0.0, 0.0, 0.0, 0.0),
) -> bytes:
    """ATTITUDE_QUATERNION (#31): quaternion ``q1..q4`` = (w, x, y, z) of FRD body in NED, body
    rates (rad/s), and the ``repr_offset_q`` extension (all zero: "not supported")."""
    try:
        r = repr_offset_q
        payload = _P_ATTITUDE_QUATERNION.pack(
            time_boot_ms, q1, q2, q3, q4, rollspeed, pitchspeed, yawspeed, r[0], r[1], r[2], r[3]
        )
        return _frame(payload, seq, sysid, compid, MSG_ID_ATTITUDE_QUATERNION, _CRC_EXTRA_ATTITUDE_QUATERNION)
    except (struct.error, OverflowError, TypeError, IndexError) as err:
        fields: list[tuple[str, str, object]] = [
            ("time_boot_ms", "I", time_boot_ms),
            ("q1", "f", q1),
            ("q2", "f", q2),
            ("q3", "f", q3),
            ("q4", "f", q4),
            ("rollspeed", "f", rollspeed),
            ("pitchspeed", "f", pitchspeed),
            ("yawspeed", "f", yawspeed),
            ("repr_offset_q", "4f", repr_offset_q),
        ]
        raise _bad_field("ATTITUDE_QUATERNION", _hdr(seq, sysid, compid) + fields, err) from err


def encode_set_attitude_target(
    seq: int,
    sysid: int,
    compid: int,
    time_boot_ms: int,
    target_system: int,
    target_component: int,
    type_mask: int,
    q: Sequence[float],
    body_roll_rate: SupportsFloat,
    body_pitch_rate: SupportsFloat,
    body_yaw_rate: SupportsFloat,
    thrust: SupportsFloat,
    thrust_body: Sequence[float] = (0.0, 0.0, 0.0),
) -> bytes:
    """SET_ATTITUDE_TARGET (#82): ``q`` = (w, x, y, z), body rates (rad/s, FRD), ``thrust``
    normalised, ``type_mask`` ATTITUDE_TARGET_TYPEMASK bits (1/2/4 ignore body rates, 64 thrust,
    128 attitude).

    ``thrust_body`` is the extension of upstream common.xml (3-D normalised thrust, FRD). The
    pymavlink dialects (2.4.x, from ArduPilot's message definitions) do not have it: with
    ``thrust_body`` zero the frame is byte-identical to pymavlink's (the zero extension is
    truncated away); a non-zero value is sent as a 51-byte payload, which pymavlink parses,
    ignoring the extension (crc_extra is computed from the base fields only, so the checksum
    still agrees).
    """
    try:
        tb = thrust_body
        payload = _P_SET_ATTITUDE_TARGET.pack(
            time_boot_ms,
            q[0],
            q[1],
            q[2],
            q[3],
            body_roll_rate,
            body_pitch_rate,
            body_yaw_rate,
            thrust,
            target_system,
            target_component,
            type_mask,
            tb[0],
            tb[1],
            tb[2],
        )
        return _frame(payload, seq, sysid, compid, MSG_ID_SET_ATTITUDE_TARGET, _CRC_EXTRA_SET_ATTITUDE_TARGET)
    except (struct.error, OverflowError, TypeError, IndexError) as err:
        fields: list[tuple[str, str, object]] = [
            ("time_boot_ms", "I", time_boot_ms),
            ("target_system", "B", target_system),
            ("target_component", "B", target_component),
            ("type_mask", "B", type_mask),
            ("q", "4f", q),
            ("body_roll_rate", "f", body_roll_rate),
            ("body_pitch_rate", "f", body_pitch_rate),
            ("body_yaw_rate", "f", body_yaw_rate),
            ("thrust", "f", thrust),
            ("thrust_body", "3f", thrust_body),
        ]
        raise _bad_field("SET_ATTITUDE_TARGET", _hdr(seq, sysid, compid) + fields, err) from err


def encode_statustext(seq: int, sysid: int, compid: int, severity: int, text: bytes,
                      id: int = 0, chunk_seq: int = 0) -> bytes:
    """STATUSTEXT (#253): ``severity`` MAV_SEVERITY, ``text`` at most 50 bytes (NUL-padded on
    the wire, no terminator when full), the ``id``/``chunk_seq`` extensions (0: one chunk).
    Byte-identical to pymavlink's (which computes its checksum in Python, about 20x slower): a
    fleet's vehicles announce offboard mode in the same tick."""
    if not isinstance(text, (bytes, bytearray)) or len(text) > 50:
        raise ValueError(f"STATUSTEXT.text = {text!r}; allowed: at most 50 bytes")
    try:
        payload = _P_STATUSTEXT.pack(severity, bytes(text), id, chunk_seq)
        return _frame(payload, seq, sysid, compid, MSG_ID_STATUSTEXT, _CRC_EXTRA_STATUSTEXT)
    except (struct.error, OverflowError, TypeError) as err:
        fields: list[tuple[str, str, object]] = [
            ("severity", "B", severity), ("id", "H", id), ("chunk_seq", "B", chunk_seq)]
        raise _bad_field("STATUSTEXT", _hdr(seq, sysid, compid) + fields, err) from err


def encode_attitude_target(
    seq: int,
    sysid: int,
    compid: int,
    time_boot_ms: int,
    type_mask: int,
    q: Sequence[float],
    body_roll_rate: SupportsFloat,
    body_pitch_rate: SupportsFloat,
    body_yaw_rate: SupportsFloat,
    thrust: SupportsFloat,
) -> bytes:
    """ATTITUDE_TARGET (#83): the setpoint a vehicle reports; fields as SET_ATTITUDE_TARGET."""
    try:
        payload = _P_ATTITUDE_TARGET.pack(
            time_boot_ms,
            q[0],
            q[1],
            q[2],
            q[3],
            body_roll_rate,
            body_pitch_rate,
            body_yaw_rate,
            thrust,
            type_mask,
        )
        return _frame(payload, seq, sysid, compid, MSG_ID_ATTITUDE_TARGET, _CRC_EXTRA_ATTITUDE_TARGET)
    except (struct.error, OverflowError, TypeError, IndexError) as err:
        fields: list[tuple[str, str, object]] = [
            ("time_boot_ms", "I", time_boot_ms),
            ("type_mask", "B", type_mask),
            ("q", "4f", q),
            ("body_roll_rate", "f", body_roll_rate),
            ("body_pitch_rate", "f", body_pitch_rate),
            ("body_yaw_rate", "f", body_yaw_rate),
            ("thrust", "f", thrust),
        ]
        raise _bad_field("ATTITUDE_TARGET", _hdr(seq, sysid, compid) + fields, err) from err


# ---------------------------------------------------------------------------------------------
# Decoded frames


class Heartbeat(NamedTuple):
    """HEARTBEAT (#0) as received."""

    msgid: int
    sysid: int
    compid: int
    seq: int
    type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int
    mavlink_version: int


class Attitude(NamedTuple):
    """ATTITUDE (#30) as received: angles in rad, rates in rad/s."""

    msgid: int
    sysid: int
    compid: int
    seq: int
    time_boot_ms: int
    roll: float
    pitch: float
    yaw: float
    rollspeed: float
    pitchspeed: float
    yawspeed: float


class AttitudeQuaternion(NamedTuple):
    """ATTITUDE_QUATERNION (#31) as received: ``q1..q4`` = (w, x, y, z), rates in rad/s."""

    msgid: int
    sysid: int
    compid: int
    seq: int
    time_boot_ms: int
    q1: float
    q2: float
    q3: float
    q4: float
    rollspeed: float
    pitchspeed: float
    yawspeed: float
    repr_offset_q: tuple[float, float, float, float]


class SetAttitudeTarget(NamedTuple):
    """SET_ATTITUDE_TARGET (#82) as received; ``thrust_body`` zero when the sender omitted it."""

    msgid: int
    sysid: int
    compid: int
    seq: int
    time_boot_ms: int
    target_system: int
    target_component: int
    type_mask: int
    q: tuple[float, float, float, float]
    body_roll_rate: float
    body_pitch_rate: float
    body_yaw_rate: float
    thrust: float
    thrust_body: tuple[float, float, float]


class AttitudeTarget(NamedTuple):
    """ATTITUDE_TARGET (#83) as received."""

    msgid: int
    sysid: int
    compid: int
    seq: int
    time_boot_ms: int
    type_mask: int
    q: tuple[float, float, float, float]
    body_roll_rate: float
    body_pitch_rate: float
    body_yaw_rate: float
    thrust: float


class RawFrame(NamedTuple):
    """A frame this module does not decode: ``data`` is the complete frame (magic to the end of
    the signature, if any), ready for ``pymavlink MAVLink.parse_buffer(data)``.

    ``crc_checked`` is True when the message's crc_extra was known and the CRC matched; False
    when the id is not in the parser's table (pymavlink checks it only if its dialect knows the
    id; otherwise it returns a ``MAVLink_unknown`` unchecked).
    """

    msgid: int
    sysid: int
    compid: int
    seq: int
    signed: bool
    crc_checked: bool
    data: bytes

    @property
    def signature(self) -> bytes:
        """The 13-byte signature block (link id, 48-bit timestamp, 6-byte signature); empty
        when unsigned."""
        return self.data[-13:] if self.signed else b""


Frame = Heartbeat | Attitude | AttitudeQuaternion | SetAttitudeTarget | AttitudeTarget | RawFrame
"""What the parsers return for one frame."""


class Rejects(NamedTuple):
    """Counts of rejected frame candidates, by reason, for one :func:`parse_frames` call.

    ``bad_crc``: a complete candidate whose checksum did not match. ``truncated``: the buffer
    ended inside a candidate (counted at most once per call, and only when the buffer is
    final). ``bad_magic``: runs of bytes that start where a frame should and are no magic.
    ``bad_incompat``: a MAVLink 2 header with unknown incompat flags. ``unverified``: a frame of
    a message id without a known crc_extra, met while resynchronising (after discarded bytes),
    which cannot be told from noise. ``junk_bytes``: bytes discarded in total, whatever the
    reason; every byte of a final buffer is either in a returned frame or counted here.
    """

    bad_crc: int = 0
    truncated: int = 0
    bad_magic: int = 0
    bad_incompat: int = 0
    unverified: int = 0
    junk_bytes: int = 0

    @property
    def total(self) -> int:
        """Number of rejected candidates (``junk_bytes`` not counted)."""
        return self.bad_crc + self.truncated + self.bad_magic + self.bad_incompat + self.unverified


# ---------------------------------------------------------------------------------------------
# Payload decoders: (padded, payload offset, seq, sysid, compid) -> frame. ``padded`` holds the
# payload as received followed by at least 51 zero bytes: the zero fill of a truncated payload.

_Decoder = Callable[[bytes, int, int, int, int], Frame]
_tuple_new: Callable[..., Any] = tuple.__new__


def _dec_heartbeat(padded: bytes, off: int, seq: int, sysid: int, compid: int) -> Frame:
    v = _P_HEARTBEAT.unpack_from(padded, off)
    return Heartbeat(MSG_ID_HEARTBEAT, sysid, compid, seq, v[1], v[2], v[3], v[0], v[4], v[5])


def _dec_attitude(padded: bytes, off: int, seq: int, sysid: int, compid: int) -> Frame:
    frame: Attitude = _tuple_new(
        Attitude, (MSG_ID_ATTITUDE, sysid, compid, seq, *_P_ATTITUDE.unpack_from(padded, off))
    )
    return frame


def _dec_attitude_quaternion(padded: bytes, off: int, seq: int, sysid: int, compid: int) -> Frame:
    v = _P_ATTITUDE_QUATERNION.unpack_from(padded, off)
    frame: AttitudeQuaternion = _tuple_new(
        AttitudeQuaternion, (MSG_ID_ATTITUDE_QUATERNION, sysid, compid, seq, *v[:8], v[8:])
    )
    return frame


def _dec_set_attitude_target(padded: bytes, off: int, seq: int, sysid: int, compid: int) -> Frame:
    v = _P_SET_ATTITUDE_TARGET.unpack_from(padded, off)
    frame: SetAttitudeTarget = _tuple_new(
        SetAttitudeTarget,
        (MSG_ID_SET_ATTITUDE_TARGET, sysid, compid, seq, v[0], v[9], v[10], v[11], v[1:5], *v[5:9], v[12:]),
    )
    return frame


def _dec_attitude_target(padded: bytes, off: int, seq: int, sysid: int, compid: int) -> Frame:
    v = _P_ATTITUDE_TARGET.unpack_from(padded, off)
    frame: AttitudeTarget = _tuple_new(
        AttitudeTarget, (MSG_ID_ATTITUDE_TARGET, sysid, compid, seq, v[0], v[9], v[1:5], *v[5:9])
    )
    return frame


_DECODERS: Mapping[int, _Decoder] = MappingProxyType(
    {
        MSG_ID_HEARTBEAT: _dec_heartbeat,
        MSG_ID_ATTITUDE: _dec_attitude,
        MSG_ID_ATTITUDE_QUATERNION: _dec_attitude_quaternion,
        MSG_ID_SET_ATTITUDE_TARGET: _dec_set_attitude_target,
        MSG_ID_ATTITUDE_TARGET: _dec_attitude_target,
    }
)

# counter slots of the scanner
_BAD_CRC, _TRUNCATED, _BAD_MAGIC, _BAD_INCOMPAT, _UNVERIFIED, _JUNK, _RAW = range(7)


def _extras_table(crc_extras: Mapping[int, int] | None) -> Mapping[int, int]:
    """The crc_extra table a parser uses: the hot messages always, plus ``crc_extras``."""
    if crc_extras is None:
        return COMMON_CRC_EXTRAS
    table = dict(crc_extras)
    for msgid, extra in HOT_CRC_EXTRAS.items():
        if table.setdefault(msgid, extra) != extra:
            raise ValueError(f"crc_extras[{msgid}] = {table[msgid]!r}; this codec's message needs {extra}")
    for msgid, extra in table.items():
        if not (0 <= msgid < 2**24 and 0 <= extra <= 255):
            raise ValueError(f"crc_extras has {msgid!r}: {extra!r}; allowed: id 0..2**24-1 -> 0..255")
    return MappingProxyType(table)


def _scan(
    buf: bytes,
    final: bool,
    extras: Mapping[int, int],
    out: list[Frame],
    counts: list[int],
    resyncing: bool = False,
) -> tuple[int, bool]:
    """Append the frames of ``buf`` to ``out`` and count rejects in ``counts``.

    Returns the offset of the first byte not consumed (an incomplete frame at the end when
    ``final`` is False) and whether the scan was resynchronising there. ``resyncing`` is True
    after bytes were discarded: until a frame is accepted again, a frame whose CRC cannot be
    checked (unknown crc_extra) cannot be told from noise and is skipped as ``unverified``.
    """
    n = len(buf)
    i = 0
    truncated_seen = False
    rev = _REV8
    rev_one = _REV8_ONE
    zeros = _ZEROS
    decoders = _DECODERS
    append = out.append
    while i < n:
        magic = buf[i]
        if magic == 0xFD:  # MAVLink 2: FD len incompat compat seq sysid compid msgid[3] payload crc [sig]
            hlen = 9
            if n - i >= 12:
                flags = buf[i + 2]
                if flags & 0xFE:
                    counts[_BAD_INCOMPAT] += 1
                    counts[_JUNK] += 1
                    i += 1
                    resyncing = True
                    continue
                end = i + 10 + buf[i + 1]  # offset of the CRC
                total = end + 15 if flags else end + 2
                if total <= n:
                    msgid = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
                    seq_at = i + 4
                else:
                    msgid = -1
            else:
                msgid = -1
        elif magic == 0xFE:  # MAVLink 1: FE len seq sysid compid msgid payload crc
            hlen = 5
            flags = 0
            if n - i >= 8:
                end = i + 6 + buf[i + 1]
                total = end + 2
                if total <= n:
                    msgid = buf[i + 5]
                    seq_at = i + 2
                else:
                    msgid = -1
            else:
                msgid = -1
        else:  # no magic: skip to the next byte that could start a frame
            j = buf.find(b"\xfd", i + 1)
            j1 = buf.find(b"\xfe", i + 1)
            if j < 0:
                j = n
            if 0 <= j1 < j:
                j = j1
            if not resyncing:
                counts[_BAD_MAGIC] += 1
            counts[_JUNK] += j - i
            i = j
            resyncing = True
            continue
        if msgid >= 0:  # a complete frame candidate from i to total
            extra = extras.get(msgid)
            if extra is not None:
                body = buf[i + 1 : end]
                if (
                    crc_hqx(rev_one[extra], crc_hqx(body.translate(rev), 0xFFFF))
                    != (rev[buf[end]] << 8) | rev[buf[end + 1]]
                ):
                    counts[_BAD_CRC] += 1
                    counts[_JUNK] += 1
                    i += 1
                    resyncing = True
                    continue
                if not flags:
                    dec = decoders.get(msgid)
                    if dec is not None:
                        append(dec(body + zeros, hlen, buf[seq_at], buf[seq_at + 1], buf[seq_at + 2]))
                        i = total
                        resyncing = False
                        continue
            elif resyncing:
                counts[_UNVERIFIED] += 1
                counts[_JUNK] += 1
                i += 1
                continue
            counts[_RAW] += 1
            append(
                RawFrame(
                    msgid,
                    buf[seq_at + 1],
                    buf[seq_at + 2],
                    buf[seq_at],
                    flags != 0,
                    extra is not None,
                    buf[i:total],
                )
            )
            i = total
            resyncing = False
            continue
        # here: a magic byte whose frame runs past the end of the buffer
        if not final:
            return i, resyncing
        if not truncated_seen:
            counts[_TRUNCATED] += 1
            truncated_seen = True
        counts[_JUNK] += 1
        i += 1
        resyncing = True
    return n, resyncing


def parse_frames(
    buf: bytes | bytearray | memoryview,
    *,
    final: bool = True,
    crc_extras: Mapping[int, int] | None = None,
) -> tuple[list[Frame], bytes, Rejects]:
    """Decode every frame in ``buf``; never raises on malformed bytes.

    Parameters
    ----------
    buf
        One datagram, or the bytes a stream has delivered so far.
    final
        True (a datagram): a frame cut off at the end is rejected as ``truncated`` and the
        remainder is empty. False (a stream): the scan stops at such a frame and returns it
        as the remainder, to be prefixed to the next bytes.
    crc_extras
        ``crc_extra`` by message id for CRC-checking frames of other ids (always including this
        module's five); default :data:`COMMON_CRC_EXTRAS`.

    Returns
    -------
    (frames, remaining, rejects)
        Frames in wire order (typed tuples for the hot messages, :class:`RawFrame` otherwise),
        the unconsumed tail, and the reject counts.
    """
    data = buf if isinstance(buf, bytes) else bytes(buf)
    extras = _extras_table(crc_extras)
    out: list[Frame] = []
    counts = [0] * 7
    i = _scan(data, final, extras, out, counts)[0]
    return out, data[i:], Rejects(*counts[:_RAW])


@dataclass
class ParseStats:
    """Running counters of a :class:`FastParser`: ``frames`` returned (typed and raw),
    ``raw_frames`` among them, and the rejects by reason (see :class:`Rejects`)."""

    frames: int = 0
    raw_frames: int = 0
    bad_crc: int = 0
    truncated: int = 0
    bad_magic: int = 0
    bad_incompat: int = 0
    unverified: int = 0
    junk_bytes: int = 0

    @property
    def rejects(self) -> int:
        """Rejected frame candidates, all reasons."""
        return self.bad_crc + self.truncated + self.bad_magic + self.bad_incompat + self.unverified


_COMMON_EXTRAS: dict[int, int] = dict(COMMON_CRC_EXTRAS)  # read-only by convention


class FastParser:
    """Incremental decoder for one link; counts what it rejects and never raises on bad bytes.

    Use :meth:`feed` for datagrams (UDP: each datagram holds whole frames; a cut-off frame is a
    ``truncated`` reject) or :meth:`feed_stream` for a byte stream (serial, TCP: a frame may be
    split across calls and is completed by the next ones). Use one mode per parser.

    Parameters
    ----------
    crc_extras
        As in :func:`parse_frames`; default :data:`COMMON_CRC_EXTRAS`.
    """

    def __init__(self, *, crc_extras: Mapping[int, int] | None = None) -> None:
        # the default table is one dict shared by every parser: a worker with hundreds of
        # links keeps a single copy warm in cache
        self._extras = _COMMON_EXTRAS if crc_extras is None else dict(_extras_table(crc_extras))
        self._pending = b""
        self._counts = [0] * 7
        self._frames = 0
        self._resync = False
        #: Rejected frame candidates so far, all reasons (a plain attribute: read it per datagram)
        self.reject_total = 0

    def feed(self, datagram: bytes | bytearray | memoryview) -> list[Frame]:
        """Decode one datagram (complete frames only); the stream buffer is not touched."""
        data = datagram if isinstance(datagram, bytes) else bytes(datagram)
        # the common case first: the datagram is one unsigned frame of a hot message
        n = len(data)
        if n >= 12 and data[0] == 0xFD and data[2] == 0 and n == 12 + data[1]:
            dec = _DECODERS.get(data[7] | (data[8] << 8) | (data[9] << 16))
            if dec is not None:
                extra = self._extras[data[7] | (data[8] << 8) | (data[9] << 16)]
                body = data[1 : n - 2]
                if (crc_hqx(_REV8_ONE[extra], crc_hqx(body.translate(_REV8), 0xFFFF))
                        == (_REV8[data[n - 2]] << 8) | _REV8[data[n - 1]]):
                    self._frames += 1
                    return [dec(body + _ZEROS, 9, data[4], data[5], data[6])]
        out: list[Frame] = []
        c = self._counts
        _scan(data, True, self._extras, out, c)
        self._frames += len(out)
        self.reject_total = c[_BAD_CRC] + c[_TRUNCATED] + c[_BAD_MAGIC] + c[_BAD_INCOMPAT] + c[_UNVERIFIED]
        return out

    def single(self, data: bytes, msgid: int, payload: struct.Struct) -> tuple[Any, ...] | None:
        """The payload fields of ``data`` if it is exactly one unsigned MAVLink 2 frame of
        ``msgid`` (< 256) with a good checksum, unpacked with ``payload`` (the message's
        full-length struct: a truncated payload is zero-extended, as the protocol says); else
        None, and nothing is counted: the caller hands ``data`` to :meth:`feed`, which decodes
        or counts whatever it holds. The header is in ``data``: seq ``data[4]``, sysid
        ``data[5]``, compid ``data[6]``.

        The receive hot path: a loop that expects one message per datagram (an offboard link)
        skips the general dispatch and the frame tuple."""
        n = len(data)
        if (n < 12 or data[0] != 0xFD or data[2] != 0 or n != 12 + data[1] or data[7] != msgid
                or data[8] != 0 or data[9] != 0):
            return None
        body = data[1 : n - 2]
        if (crc_hqx(_REV8_ONE[self._extras[msgid]], crc_hqx(body.translate(_REV8), 0xFFFF))
                != (_REV8[data[n - 2]] << 8) | _REV8[data[n - 1]]):
            return None
        self._frames += 1
        values: tuple[Any, ...] = payload.unpack_from(body + _ZEROS, 9)
        return values

    def feed_stream(self, chunk: bytes | bytearray | memoryview) -> list[Frame]:
        """Decode the frames completed by ``chunk``; keeps an incomplete tail (at most one frame,
        <= 280 bytes) for the next call."""
        data = chunk if isinstance(chunk, bytes) else bytes(chunk)
        if self._pending:
            data = self._pending + data
        out: list[Frame] = []
        c = self._counts
        i, self._resync = _scan(data, False, self._extras, out, c, self._resync)
        self._frames += len(out)
        self.reject_total = c[_BAD_CRC] + c[_TRUNCATED] + c[_BAD_MAGIC] + c[_BAD_INCOMPAT] + c[_UNVERIFIED]
        self._pending = data[i:]
        return out

    @property
    def pending(self) -> int:
        """Bytes held back by :meth:`feed_stream` (an incomplete frame)."""
        return len(self._pending)

    def reset(self) -> None:
        """Drop the stream buffer (counters are kept)."""
        self._pending = b""
        self._resync = False

    @property
    def rejects(self) -> int:
        """Rejected frame candidates so far, all reasons (cheap: no snapshot object)."""
        return self.reject_total

    @property
    def stats(self) -> ParseStats:
        """A snapshot of the counters."""
        c = self._counts
        return ParseStats(
            self._frames,
            c[_RAW],
            c[_BAD_CRC],
            c[_TRUNCATED],
            c[_BAD_MAGIC],
            c[_BAD_INCOMPAT],
            c[_UNVERIFIED],
            c[_JUNK],
        )


# ---------------------------------------------------------------------------------------------
# Benchmark


def _best_us(fn: Callable[[], object], n: int, repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter_ns() - t0) / n / 1e3)
    return best


def bench_codec(n: int = 2000, repeats: int = 5) -> dict[str, float]:
    """Microseconds per agent-tick: encode + parse of one ATTITUDE_QUATERNION and one
    SET_ATTITUDE_TARGET, this codec against pymavlink (``msg.pack(mav)`` and
    ``mav.parse_buffer``), best of ``repeats`` runs of ``n`` ticks each.

    Keys: ``{ours,pymavlink}_{encode,parse,total}_us`` and ``speedup`` (pymavlink / ours).
    """
    if n < 1 or repeats < 1:
        raise ValueError(f"n = {n!r}, repeats = {repeats!r}; allowed: >= 1")
    q = (0.9238795, 0.0, 0.3826834, 0.0)
    aq_args = (123456, q[0], q[1], q[2], q[3], 0.01, -0.02, 0.03)
    sat_args = (123456, 1, 1, 0b10000000 | 0b01000000, q, 0.1, -0.2, 0.3, 0.5)

    def ours_encode() -> tuple[bytes, bytes]:
        return (
            encode_attitude_quaternion(7, 1, 1, *aq_args),
            encode_set_attitude_target(7, 1, 1, *sat_args),
        )

    aq_frame, sat_frame = ours_encode()
    parser = FastParser()

    def ours_parse() -> tuple[list[Frame], list[Frame]]:
        return parser.feed(aq_frame), parser.feed(sat_frame)

    def ours_tick() -> None:
        a, s = ours_encode()
        parser.feed(a)
        parser.feed(s)

    mav = _common.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.seq = 7
    mav_rx = _common.MAVLink(None, srcSystem=255, srcComponent=190)

    def pym_encode() -> tuple[bytes, bytes]:
        return (
            mav.attitude_quaternion_encode(*aq_args).pack(mav),
            mav.set_attitude_target_encode(*sat_args).pack(mav),
        )

    pa, ps = pym_encode()
    if (pa, ps) != (aq_frame, sat_frame):
        raise RuntimeError("bench_codec: this codec's frames differ from pymavlink's")

    def pym_parse() -> tuple[object, object]:
        return mav_rx.parse_buffer(pa), mav_rx.parse_buffer(ps)

    def pym_tick() -> None:
        a, s = pym_encode()
        mav_rx.parse_buffer(a)
        mav_rx.parse_buffer(s)

    res = {
        "ours_encode_us": _best_us(ours_encode, n, repeats),
        "ours_parse_us": _best_us(ours_parse, n, repeats),
        "ours_total_us": _best_us(ours_tick, n, repeats),
        "pymavlink_encode_us": _best_us(pym_encode, n, repeats),
        "pymavlink_parse_us": _best_us(pym_parse, n, repeats),
        "pymavlink_total_us": _best_us(pym_tick, n, repeats),
    }
    res["speedup"] = res["pymavlink_total_us"] / res["ours_total_us"]
    return res

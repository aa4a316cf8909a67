"""Hot-path MAVLink 2 codec for the messages a fleet exchanges every control tick.

Stock pymavlink builds a message object per frame and costs tens of microseconds for an
encode plus a parse; a fleet of N agents pays that N times per tick. This module encodes and
decodes the five per-tick messages (HEARTBEAT, ATTITUDE, ATTITUDE_QUATERNION,
SET_ATTITUDE_TARGET, ATTITUDE_TARGET; it also encodes STATUSTEXT) with precompiled
:class:`struct.Struct` objects and a CRC computed in C, and produces **the same bytes as
pymavlink's** ``msg.pack(mav)`` for an unsigned MAVLink 2 link (property-tested against
pymavlink in ``tests/bridge/mavlink/test_codec.py``).

Each message is specified once, in :data:`SPECS` (a :class:`MessageSpec`: name, id,
``crc_extra`` and its fields as the MAVLink XML declares them, with a :mod:`struct` code each).
The wire order (MAVLink sorts the base fields by type size), the payload structs, the lengths,
:data:`HOT_CRC_EXTRAS`, the ``MSG_ID_*`` constants and the field lists of the encoders' errors
are derived from it; the decoded named tuples are checked against it at import, and a test
checks every spec against pymavlink's ``common`` dialect. The encoders and decoders themselves
are written out by hand, one per message: a generic one driven by the spec would be slower.
Adding a message: its spec in :data:`SPECS`, its encoder, and, when it is decoded too, its
named tuple and decoder in the decoder table (which checks the two agree).

Frame: ``0xFD, len, incompat_flags, compat_flags, seq, sysid, compid, msgid (3 bytes, LE)``,
the payload with trailing zero bytes removed (at least one byte kept), then the X.25
(CRC-16/MCRF4XX) checksum of everything after the magic plus the message's ``crc_extra``,
little-endian. A receiver zero-fills a short payload back to full length, so a zero extension
costs nothing on the wire.

Encoding
    ``encode_heartbeat``, ``encode_attitude``, ``encode_attitude_quaternion``,
    ``encode_set_attitude_target``, ``encode_attitude_target``, ``encode_statustext``: unsigned
    MAVLink 2 frames, ``incompat_flags = compat_flags = 0``. Field values go to the wire as they
    are (NaN and infinities included, as pymavlink does; several MAVLink fields use NaN for "not
    set"); a value the wire type cannot hold (an int out of range, a float beyond float32, an
    array of the wrong length) raises ``ValueError`` naming the field, its value and the range.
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

Benchmark: ``fta-hil bench codec`` (:mod:`fta_hil.bench.codec`: ours against pymavlink).

No module-level mutable state: the tables below are tuples, bytes, frozen specs and read-only
mappings.
"""

from __future__ import annotations

import struct
from binascii import crc_hqx
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Final, NamedTuple, SupportsFloat

from pymavlink.dialects.v20 import common as _common

__all__ = [
    "COMMON_CRC_EXTRAS",
    "HOT_CRC_EXTRAS",
    "MSG_ID_ATTITUDE",
    "MSG_ID_ATTITUDE_QUATERNION",
    "MSG_ID_ATTITUDE_TARGET",
    "MSG_ID_HEARTBEAT",
    "MSG_ID_SET_ATTITUDE_TARGET",
    "MSG_ID_STATUSTEXT",
    "PAYLOAD_ATTITUDE_QUATERNION",
    "PAYLOAD_SET_ATTITUDE_TARGET",
    "SPECS",
    "Attitude",
    "AttitudeQuaternion",
    "AttitudeTarget",
    "FastParser",
    "Frame",
    "Heartbeat",
    "MessageSpec",
    "ParseStats",
    "RawFrame",
    "Rejects",
    "SetAttitudeTarget",
    "crc_x25",
    "encode_attitude",
    "encode_attitude_quaternion",
    "encode_attitude_target",
    "encode_heartbeat",
    "encode_set_attitude_target",
    "encode_statustext",
    "parse_frames",
]

# ---------------------------------------------------------------------------------------------
# The messages, one specification each


@dataclass(frozen=True)
class MessageSpec:
    """One MAVLink message as its XML definition declares it; the rest is derived from it.

    ``fields`` (the base fields) and ``extensions`` are ``(name, struct code)`` pairs in the
    order of the definition, which is also the order of the decoded named tuple's fields, of the
    encoder's arguments and of its checks. A struct code is a :mod:`struct` format character,
    with a count for arrays (``"4f"``: ``float[4]``; ``"50s"``: ``char[50]``).
    ``upstream_only``: extension fields of upstream ``common.xml`` that pymavlink's dialects
    (generated from ArduPilot's definitions) do not have; pymavlink's payload ends before them.
    """

    name: str
    msgid: int
    crc_extra: int
    fields: tuple[tuple[str, str], ...]
    extensions: tuple[tuple[str, str], ...] = ()
    upstream_only: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not (0 <= self.msgid < 2**24 and 0 <= self.crc_extra <= 255):
            raise ValueError(f"{self.name}: msgid = {self.msgid!r}, crc_extra = {self.crc_extra!r}; "
                             "allowed: 0..2**24-1 and 0..255")
        names = self.names
        if len(set(names)) != len(names) or not set(self.upstream_only) <= {n for n, _ in self.extensions}:
            raise ValueError(f"{self.name}: fields {names!r}, upstream_only {self.upstream_only!r}; "
                             "allowed: distinct names, upstream_only among the extensions")
        struct.calcsize("<" + "".join(code for _, code in self.declared))  # a bad code raises

    @property
    def declared(self) -> tuple[tuple[str, str], ...]:
        """Every field (base, then extensions) in the definition's order."""
        return self.fields + self.extensions

    @property
    def names(self) -> tuple[str, ...]:
        """The field names in the definition's order (the decoded tuple's, after the header)."""
        return tuple(name for name, _ in self.declared)

    @property
    def wire(self) -> tuple[tuple[str, str], ...]:
        """The fields in wire order: the base fields sorted by the size of their element type,
        largest first, the definition's order kept among equals (MAVLink's rule, a stable
        sort); then the extensions, unsorted."""
        base = sorted(self.fields, key=lambda f: -struct.calcsize("<" + f[1][-1]))
        return (*base, *self.extensions)

    @property
    def payload(self) -> struct.Struct:
        """The full-length payload (extensions included), fields in wire order."""
        return struct.Struct("<" + "".join(code for _, code in self.wire))

    @property
    def length(self) -> int:
        """Bytes of the full-length payload (the most a frame of it carries)."""
        return self.payload.size


_HEARTBEAT = MessageSpec("HEARTBEAT", 0, 50, (
    ("type", "B"), ("autopilot", "B"), ("base_mode", "B"), ("custom_mode", "I"),
    ("system_status", "B"), ("mavlink_version", "B")))
_ATTITUDE = MessageSpec("ATTITUDE", 30, 39, (
    ("time_boot_ms", "I"), ("roll", "f"), ("pitch", "f"), ("yaw", "f"), ("rollspeed", "f"),
    ("pitchspeed", "f"), ("yawspeed", "f")))
_ATTITUDE_QUATERNION = MessageSpec("ATTITUDE_QUATERNION", 31, 246, (
    ("time_boot_ms", "I"), ("q1", "f"), ("q2", "f"), ("q3", "f"), ("q4", "f"), ("rollspeed", "f"),
    ("pitchspeed", "f"), ("yawspeed", "f")), extensions=(("repr_offset_q", "4f"),))
_SET_ATTITUDE_TARGET = MessageSpec("SET_ATTITUDE_TARGET", 82, 49, (
    ("time_boot_ms", "I"), ("target_system", "B"), ("target_component", "B"), ("type_mask", "B"),
    ("q", "4f"), ("body_roll_rate", "f"), ("body_pitch_rate", "f"), ("body_yaw_rate", "f"),
    ("thrust", "f")), extensions=(("thrust_body", "3f"),), upstream_only=("thrust_body",))
_ATTITUDE_TARGET = MessageSpec("ATTITUDE_TARGET", 83, 22, (
    ("time_boot_ms", "I"), ("type_mask", "B"), ("q", "4f"), ("body_roll_rate", "f"),
    ("body_pitch_rate", "f"), ("body_yaw_rate", "f"), ("thrust", "f")))
_STATUSTEXT = MessageSpec("STATUSTEXT", 253, 83, (("severity", "B"), ("text", "50s")),
                          extensions=(("id", "H"), ("chunk_seq", "B")))

_DECODED = (_HEARTBEAT, _ATTITUDE, _ATTITUDE_QUATERNION, _SET_ATTITUDE_TARGET, _ATTITUDE_TARGET)
SPECS: tuple[MessageSpec, ...] = (*_DECODED, _STATUSTEXT)
"""Every message this module encodes; all but STATUSTEXT are decoded too."""

MSG_ID_HEARTBEAT: Final = _HEARTBEAT.msgid
MSG_ID_ATTITUDE: Final = _ATTITUDE.msgid
MSG_ID_ATTITUDE_QUATERNION: Final = _ATTITUDE_QUATERNION.msgid
MSG_ID_SET_ATTITUDE_TARGET: Final = _SET_ATTITUDE_TARGET.msgid
MSG_ID_ATTITUDE_TARGET: Final = _ATTITUDE_TARGET.msgid
MSG_ID_STATUSTEXT: Final = _STATUSTEXT.msgid

HOT_CRC_EXTRAS: Mapping[int, int] = MappingProxyType({s.msgid: s.crc_extra for s in _DECODED})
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

_P_HEARTBEAT: Final = _HEARTBEAT.payload
_P_ATTITUDE: Final = _ATTITUDE.payload
_P_ATTITUDE_QUATERNION: Final = _ATTITUDE_QUATERNION.payload
_P_SET_ATTITUDE_TARGET: Final = _SET_ATTITUDE_TARGET.payload
_P_ATTITUDE_TARGET: Final = _ATTITUDE_TARGET.payload
_P_STATUSTEXT: Final = _STATUSTEXT.payload
#: Full-length payload structs for :meth:`FastParser.single` (fields in wire order)
PAYLOAD_ATTITUDE_QUATERNION = _P_ATTITUDE_QUATERNION
PAYLOAD_SET_ATTITUDE_TARGET = _P_SET_ATTITUDE_TARGET

_ZEROS: Final = bytes(max(s.length for s in SPECS))  # zero fill for a truncated payload


def _frame(payload: bytes, seq: int, sysid: int, compid: int, spec: MessageSpec) -> bytes:
    """Wrap a full-length payload into an unsigned MAVLink 2 frame (pymavlink's ``_pack``)."""
    msgid = spec.msgid
    p = payload.rstrip(b"\x00") or b"\x00"
    body = _HDR9.pack(len(p), 0, 0, seq, sysid, compid, msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16) + p
    r = crc_hqx(_REV8_ONE[spec.crc_extra], crc_hqx(body.translate(_REV8), 0xFFFF))
    # the wire wants rev16(r) little-endian, which is r big-endian with each byte reversed
    return b"\xfd" + body + _CRC_BE.pack(r).translate(_REV8)


_ALLOWED = MappingProxyType(
    {
        "B": "an integer 0..255",
        "H": "an integer 0..65535",
        "I": "an integer 0..4294967295",
        "f": "a float within float32 range (|x| <= 3.4028235e38), NaN or inf",
        "s": "a bytes string",
    }
)

_PACK_ERRORS = (struct.error, OverflowError, TypeError)
_ARRAY_PACK_ERRORS = (struct.error, OverflowError, TypeError, IndexError)  # and a short array


def _misfit(where: str, code: str, value: object) -> str | None:
    """Why ``value`` does not fit the struct ``code`` (a count for arrays, ``"4f"``), or None."""
    kind = code[-1]
    count = int(code[:-1] or "1")
    try:
        if count == 1 or kind == "s":
            struct.pack("<" + code, value)
            return None
        items = list(value)  # type: ignore[call-overload]
    except _PACK_ERRORS:
        return f"{where} = {value!r}; allowed: {_ALLOWED[kind]}"
    if len(items) != count:
        return f"{where} = {value!r}; allowed: a sequence of {count} floats"
    for k, item in enumerate(items):
        try:
            struct.pack("<" + kind, item)
        except _PACK_ERRORS:
            return f"{where}[{k}] = {item!r}; allowed: {_ALLOWED[kind]}"
    return None


def _bad_field(spec: MessageSpec, header: tuple[object, object, object], values: tuple[object, ...],
               err: Exception) -> ValueError:
    """The error for an encoder call whose values do not fit the wire (the cold path): names the
    first offending value (the header's ``seq``, ``sysid``, ``compid``, then ``values``, the
    message's fields in the definition's order), its value and the allowed range."""
    for where, value in zip(("seq", "sysid", "compid"), header, strict=True):
        why = _misfit(where, "B", value)
        if why is not None:
            return ValueError(why)
    for (name, code), value in zip(spec.declared, values, strict=True):
        why = _misfit(f"{spec.name}.{name}", code, value)
        if why is not None:
            return ValueError(why)
    return ValueError(f"{spec.name}: {err}")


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
        return _frame(payload, seq, sysid, compid, _HEARTBEAT)
    except _PACK_ERRORS as err:
        values = (type, autopilot, base_mode, custom_mode, system_status, mavlink_version)
        raise _bad_field(_HEARTBEAT, (seq, sysid, compid), values, err) from err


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
        return _frame(payload, seq, sysid, compid, _ATTITUDE)
    except _PACK_ERRORS as err:
        values = (time_boot_ms, roll, pitch, yaw, rollspeed, pitchspeed, yawspeed)
        raise _bad_field(_ATTITUDE, (seq, sysid, compid), values, err) from err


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
        return _frame(payload, seq, sysid, compid, _ATTITUDE_QUATERNION)
    except _ARRAY_PACK_ERRORS as err:
        values = (time_boot_ms, q1, q2, q3, q4, rollspeed, pitchspeed, yawspeed, repr_offset_q)
        raise _bad_field(_ATTITUDE_QUATERNION, (seq, sysid, compid), values, err) from err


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
        return _frame(payload, seq, sysid, compid, _SET_ATTITUDE_TARGET)
    except _ARRAY_PACK_ERRORS as err:
        values = (time_boot_ms, target_system, target_component, type_mask, q, body_roll_rate,
                  body_pitch_rate, body_yaw_rate, thrust, thrust_body)
        raise _bad_field(_SET_ATTITUDE_TARGET, (seq, sysid, compid), values, err) from err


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
        return _frame(payload, seq, sysid, compid, _STATUSTEXT)
    except _PACK_ERRORS as err:
        raise _bad_field(_STATUSTEXT, (seq, sysid, compid), (severity, text, id, chunk_seq), err) from err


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
        return _frame(payload, seq, sysid, compid, _ATTITUDE_TARGET)
    except _ARRAY_PACK_ERRORS as err:
        values = (time_boot_ms, type_mask, q, body_roll_rate, body_pitch_rate, body_yaw_rate, thrust)
        raise _bad_field(_ATTITUDE_TARGET, (seq, sysid, compid), values, err) from err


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
# payload as received followed by enough zero bytes to fill the longest payload (``_ZEROS``).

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


def _decoder_table(table: tuple[tuple[MessageSpec, type[Frame], _Decoder], ...]) -> Mapping[int, _Decoder]:
    """The decoders by message id, once each decoded type is checked against its spec (a type
    whose fields differ from the spec's is a bug, caught at import)."""
    for spec, cls, _ in table:
        if cls._fields[4:] != spec.names:
            raise TypeError(f"{cls.__name__} fields {cls._fields[4:]!r}; the spec of {spec.name} "
                            f"has {spec.names!r}")
    return MappingProxyType({spec.msgid: dec for spec, _, dec in table})


_DECODERS: Mapping[int, _Decoder] = _decoder_table((
    (_HEARTBEAT, Heartbeat, _dec_heartbeat),
    (_ATTITUDE, Attitude, _dec_attitude),
    (_ATTITUDE_QUATERNION, AttitudeQuaternion, _dec_attitude_quaternion),
    (_SET_ATTITUDE_TARGET, SetAttitudeTarget, _dec_set_attitude_target),
    (_ATTITUDE_TARGET, AttitudeTarget, _dec_attitude_target),
))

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

    One long function on purpose: this loop is the receive path of every frame, and a helper
    call per frame (header, CRC, dispatch) would cost more than the body it would hold.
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

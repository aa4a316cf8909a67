"""bridge.mavlink.codec: byte-identical to pymavlink both ways, robust to corrupt input, and faster.

Property tests run with ``derandomize=True``; the fuzz uses a seeded numpy generator. Floats are
compared by their float32 bit patterns (NaN payloads, -0.0 and subnormals included).
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from bridge.mavlink import codec as mc
from tests.helpers import examples

# ---------------------------------------------------------------------------------------------
# helpers


def f32(x: float) -> bytes:
    """The float32 bit pattern the wire carries for ``x``."""
    return struct.pack("<f", x)


def same_value(got: Any, want: Any) -> bool:
    """Field equality: ints exactly, floats by float32 bits, sequences element-wise."""
    if isinstance(want, (list, tuple)):
        return len(got) == len(want) and all(same_value(g, w) for g, w in zip(got, want, strict=True))
    if isinstance(want, float):
        return isinstance(got, float) and f32(got) == f32(want)
    return bool(got == want) and not isinstance(got, float)


def pym(seq: int = 0, sysid: int = 0, compid: int = 0) -> Any:
    """A pymavlink MAVLink 2 endpoint with the given header state."""
    m = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    m.seq = seq
    return m


def crc_reference(data: bytes, crc_extra: int) -> int:
    """Bitwise X.25 of MAVLink's checksum.h (crc_accumulate), independent of the module."""
    crc = 0xFFFF
    for b in bytes(data) + bytes([crc_extra]):
        tmp = (b ^ (crc & 0xFF)) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


_KIND_OF_CODE = {"B": "u8", "I": "u32", "f": "f32", "3f": "f32x3", "4f": "f32x4"}


@dataclass(frozen=True)
class Spec:
    """One decoded message under test: the codec's spec of it, our encoder and our decoded type.
    ``fields``: the fields pymavlink's dialect has, as (name, kind, wire position), in the
    definition's order; kinds are u8, u32, f32, f32x3, f32x4 (``test_spec_equals_pymavlink``
    checks the spec itself against pymavlink)."""

    msg: mc.MessageSpec
    encode: Callable[..., bytes]
    cls: Any

    @property
    def msgid(self) -> int:
        return self.msg.msgid

    @property
    def pym_name(self) -> str:
        """pymavlink's name of the message (its ``<name>_encode`` method)."""
        return self.msg.name.lower()

    @property
    def fields(self) -> tuple[tuple[str, str, int], ...]:
        known = self.msg.upstream_only
        wire = [n for n, _ in self.msg.wire if n not in known]
        return tuple((n, _KIND_OF_CODE[c], wire.index(n)) for n, c in self.msg.declared if n not in known)


_MSG = {m.name: m for m in mc.SPECS}
SPECS = {
    name: Spec(_MSG[name], encode, cls)
    for name, encode, cls in (
        ("HEARTBEAT", mc.encode_heartbeat, mc.Heartbeat),
        ("ATTITUDE", mc.encode_attitude, mc.Attitude),
        ("ATTITUDE_QUATERNION", mc.encode_attitude_quaternion, mc.AttitudeQuaternion),
        ("SET_ATTITUDE_TARGET", mc.encode_set_attitude_target, mc.SetAttitudeTarget),
        ("ATTITUDE_TARGET", mc.encode_attitude_target, mc.AttitudeTarget),
    )
}

# float32 values: any bit pattern (NaNs with payloads, infinities, subnormals), doubles that the
# wire rounds, and the edge cases by name; zero is drawn often so that trailing fields vanish
_F32_ANY_BITS = st.integers(0, 2**32 - 1).map(lambda b: struct.unpack("<f", struct.pack("<I", b))[0])
_FLT_MIN_NORMAL, _FLT_MAX = 1.1754943508222875e-38, 3.4028234663852886e38
_F32_SPECIAL = st.sampled_from(
    [
        0.0,
        -0.0,
        math.nan,
        -math.nan,
        math.inf,
        -math.inf,
        1e-45,
        -1e-45,
        1e-30,
        1e30,
        1.0,
        -1.0,
        _FLT_MIN_NORMAL,
    ]
)
_F32_EXTREMES = st.sampled_from([_FLT_MAX, -_FLT_MAX, -_FLT_MIN_NORMAL])
FLOATS = st.one_of(
    st.just(0.0),
    _F32_SPECIAL,
    _F32_EXTREMES,
    _F32_ANY_BITS,
    st.floats(width=32),
    st.floats(min_value=-3.4e38, max_value=3.4e38),
)
U8 = st.one_of(st.just(0), st.just(255), st.integers(0, 255))
U32 = st.one_of(st.just(0), st.just(2**32 - 1), st.integers(0, 2**32 - 1))
HEADER = st.tuples(U8, U8, U8)  # seq, sysid, compid

_KIND = {
    "u8": U8,
    "u32": U32,
    "f32": FLOATS,
    "f32x3": st.tuples(FLOATS, FLOATS, FLOATS),
    "f32x4": st.tuples(FLOATS, FLOATS, FLOATS, FLOATS),
}
_ZERO = {"u8": 0, "u32": 0, "f32": 0.0, "f32x3": (0.0, 0.0, 0.0), "f32x4": (0.0, 0.0, 0.0, 0.0)}


@st.composite
def message_args(draw: st.DrawFn, spec: Spec) -> dict[str, Any]:
    """Field values; then the last k fields in wire order set to zero (payload truncation)."""
    args = {name: draw(_KIND[kind]) for name, kind, _ in spec.fields}
    k = draw(st.integers(0, len(spec.fields)))
    for name, kind, pos in spec.fields:
        if pos >= len(spec.fields) - k:
            args[name] = _ZERO[kind]
    return args


def pym_pack(spec: Spec, seq: int, sysid: int, compid: int, args: dict[str, Any], **kw: Any) -> bytes:
    m = pym(seq, sysid, compid)
    frame: bytes = getattr(m, spec.pym_name + "_encode")(**args).pack(m, **kw)
    return frame


def only_frame(buf: bytes) -> mc.Frame:
    frames, rest, rejects = mc.parse_frames(buf)
    assert rest == b"" and rejects == mc.Rejects(), rejects
    assert len(frames) == 1
    return frames[0]


# ---------------------------------------------------------------------------------------------
# tables and CRC


_TYPE_OF_CODE = {"B": "uint8_t", "H": "uint16_t", "I": "uint32_t", "f": "float", "s": "char"}


def crc_extra_of(spec: mc.MessageSpec) -> int:
    """MAVLink's crc_extra, computed as its generator does (mavparse.py) from the spec alone:
    X.25 over the name and, for each base field in wire order, its type, name and array length."""
    data = (spec.name + " ").encode()
    for name, code in spec.wire[: len(spec.fields)]:
        data += f"{_TYPE_OF_CODE[code[-1]]} {name} ".encode() + bytes([int(code[:-1])] if code[:-1] else [])
    crc = mavlink2.x25crc(data)
    return int((crc.crc & 0xFF) ^ (crc.crc >> 8))


@pytest.mark.parametrize("spec", mc.SPECS, ids=lambda s: s.name)
def test_spec_equals_pymavlink(spec: mc.MessageSpec) -> None:
    """Each spec is its message of pymavlink's ``common`` dialect: id, crc_extra, field names,
    types and array lengths, wire order, struct and length (but for the extensions marked
    ``upstream_only``, which that dialect lacks), so a spec cannot drift from MAVLink."""
    cls = getattr(mavlink2, f"MAVLink_{spec.name.lower()}_message")
    assert mavlink2.mavlink_map[spec.msgid] is cls
    assert (cls.msgname, cls.id, cls.crc_extra) == (spec.name, spec.msgid, spec.crc_extra)
    assert crc_extra_of(spec) == spec.crc_extra
    declared = [(n, c) for n, c in spec.declared if n not in spec.upstream_only]
    wire = [(n, c) for n, c in spec.wire if n not in spec.upstream_only]
    assert [n for n, _ in declared] == list(cls.fieldnames)
    assert [n for n, _ in wire] == list(cls.ordered_fieldnames)
    types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))  # in wire order
    code_of = {t: c for c, t in _TYPE_OF_CODE.items()}
    assert declared == [(n, f"{lengths[n] or ''}{code_of[types[n]]}") for n in cls.fieldnames]
    assert "<" + "".join(c for _, c in wire) == cls.unpacker.format
    extra = struct.calcsize("<" + "".join(c for n, c in spec.extensions if n in spec.upstream_only))
    assert spec.length == spec.payload.size == cls.unpacker.size + extra


def test_decoded_types_and_tables_follow_the_specs() -> None:
    assert [s.msg.names for s in SPECS.values()] == [s.cls._fields[4:] for s in SPECS.values()]
    assert dict(mc.HOT_CRC_EXTRAS) == {s.msgid: s.msg.crc_extra for s in SPECS.values()}
    ids = (mc.MSG_ID_HEARTBEAT, mc.MSG_ID_ATTITUDE, mc.MSG_ID_ATTITUDE_QUATERNION,
           mc.MSG_ID_SET_ATTITUDE_TARGET, mc.MSG_ID_ATTITUDE_TARGET, mc.MSG_ID_STATUSTEXT)
    assert ids == tuple(m.msgid for m in mc.SPECS)
    assert mc.PAYLOAD_SET_ATTITUDE_TARGET.size == 51 and mc.PAYLOAD_ATTITUDE_QUATERNION.size == 48
    assert dict(mc.COMMON_CRC_EXTRAS) == {c.id: c.crc_extra for c in mavlink2.mavlink_map.values()}
    with pytest.raises(ValueError, match="distinct names"):
        mc.MessageSpec("X", 1, 2, (("a", "B"), ("a", "f")))
    with pytest.raises(ValueError, match="crc_extra = 256"):
        mc.MessageSpec("X", 1, 256, (("a", "B"),))


@settings(derandomize=True, max_examples=examples(300), deadline=None)
@given(data=st.binary(max_size=300), extra=st.integers(0, 255))
def test_crc_matches_reference_and_pymavlink(data: bytes, extra: int) -> None:
    want = crc_reference(data, extra)
    assert mc.crc_x25(data, extra) == want
    assert mc.crc_x25(bytearray(data), extra) == want
    assert mc.crc_x25(memoryview(data), extra) == want
    crc = mavlink2.x25crc(data)
    crc.accumulate(bytes([extra]))
    assert crc.crc == want


def test_crc_rejects_bad_extra() -> None:
    with pytest.raises(ValueError, match="crc_extra"):
        mc.crc_x25(b"abc", 256)


# ---------------------------------------------------------------------------------------------
# byte identity and decoding, both ways


@pytest.mark.parametrize("name", list(SPECS))
@settings(derandomize=True, max_examples=examples(250), deadline=None)
@given(data=st.data())
def test_encode_equals_pymavlink_and_both_decoders_agree(name: str, data: st.DataObject) -> None:
    spec = SPECS[name]
    seq, sysid, compid = data.draw(HEADER)
    args = data.draw(message_args(spec))
    ours = spec.encode(seq, sysid, compid, **args)
    theirs = pym_pack(spec, seq, sysid, compid, args)
    assert ours == theirs

    # our bytes through pymavlink
    msgs = pym().parse_buffer(ours)
    assert msgs is not None and len(msgs) == 1
    msg = msgs[0]
    assert (msg.get_msgId(), msg.get_seq(), msg.get_srcSystem(), msg.get_srcComponent()) == (
        spec.msgid,
        seq,
        sysid,
        compid,
    )
    for field, want in args.items():
        assert same_value(getattr(msg, field), want), (field, getattr(msg, field), want)

    # pymavlink's bytes through ours, as a datagram and as a stream
    frame = only_frame(theirs)
    assert type(frame) is spec.cls
    assert frame[:4] == (spec.msgid, sysid, compid, seq)
    for field, want in args.items():
        assert same_value(getattr(frame, field), want), (field, getattr(frame, field), want)
        assert same_value(getattr(frame, field), getattr(msg, field))
    parser = mc.FastParser()
    half = len(theirs) // 2
    got = parser.feed_stream(theirs[:half]) + parser.feed_stream(theirs[half:])
    assert len(got) == 1 and repr(got[0]) == repr(frame)
    assert parser.pending == 0 and parser.stats.rejects == 0


_SINGLE = {
    "ATTITUDE_QUATERNION": mc.PAYLOAD_ATTITUDE_QUATERNION,
    "SET_ATTITUDE_TARGET": mc.PAYLOAD_SET_ATTITUDE_TARGET,
}


@pytest.mark.parametrize("name", list(_SINGLE))
@settings(derandomize=True, max_examples=examples(250), deadline=None)
@given(data=st.data())
def test_single_frame_fast_path_equals_pymavlink(name: str, data: st.DataObject) -> None:
    """FastParser.single (the offboard links' receive path) gives pymavlink's field values, in
    wire order, for every payload length the truncation leaves."""
    spec = SPECS[name]
    seq, sysid, compid = data.draw(HEADER)
    args = data.draw(message_args(spec))
    frame = pym_pack(spec, seq, sysid, compid, args)
    parser = mc.FastParser()
    values = parser.single(frame, spec.msgid, _SINGLE[name])
    assert values is not None
    assert (frame[4], frame[5], frame[6]) == (seq, sysid, compid)
    flat: list[Any] = list(values)
    # the typed decoder (itself tested against pymavlink above) names the fields: the tuple
    # holds them in wire order
    typed = only_frame(frame)
    for field, want in args.items():
        assert same_value(getattr(typed, field), want), field
    wire = [typed.time_boot_ms]
    if name == "ATTITUDE_QUATERNION":
        wire += [typed.q1, typed.q2, typed.q3, typed.q4, typed.rollspeed, typed.pitchspeed,
                 typed.yawspeed, *typed.repr_offset_q]
    else:
        wire += [*typed.q, typed.body_roll_rate, typed.body_pitch_rate, typed.body_yaw_rate,
                 typed.thrust, typed.target_system, typed.target_component, typed.type_mask,
                 *typed.thrust_body]
    assert same_value(flat, wire)
    assert parser.stats.frames == 1 and parser.reject_total == 0


@pytest.mark.parametrize("name", list(_SINGLE))
def test_single_frame_fast_path_declines_everything_else(name: str) -> None:
    """Anything but exactly one unsigned, intact frame of the message asked for is declined
    (None) and counts nothing: the caller hands it to feed(), which decodes or counts it."""
    spec = SPECS[name]
    payload = _SINGLE[name]
    args = {n: (0.25 if k == "f32" else 3 if k.startswith("u") else _ZERO[k]) for n, k, _ in spec.fields}
    good = pym_pack(spec, 5, 2, 1, args)
    other = SPECS["HEARTBEAT"]
    hb = pym_pack(other, 5, 2, 1, {n: 1 for n, _, _ in other.fields})
    flipped = bytearray(good)
    flipped[-1] ^= 0x01
    signer = pym(5, 2, 1)
    signer.signing.secret_key = bytes(range(32))
    signer.signing.link_id = 0
    signer.signing.timestamp = 1
    signer.signing.sign_outgoing = True
    signed = getattr(signer, spec.pym_name + "_encode")(**args).pack(signer)
    assert signed[2] == 1  # MAVLINK_IFLAG_SIGNED
    declined = {
        "two frames": good + good,
        "bad crc": bytes(flipped),
        "other message": hb,
        "signed": signed,
        "mavlink 1": pym_pack(spec, 5, 2, 1, args, force_mavlink1=True),
        "cut": good[:-1],
        "empty": b"",
        "junk": bytes(40),
    }
    parser = mc.FastParser()
    for why, data in declined.items():
        assert parser.single(data, spec.msgid, payload) is None, why
    assert parser.stats.frames == 0 and parser.reject_total == 0
    assert parser.single(good, spec.msgid, payload) is not None


@settings(derandomize=True, max_examples=examples(300), deadline=None)
@given(header=HEADER, severity=U8, text=st.binary(max_size=50), ident=st.integers(0, 65535),
       chunk=U8)
def test_statustext_equals_pymavlink(header: tuple[int, int, int], severity: int, text: bytes,
                                     ident: int, chunk: int) -> None:
    seq, sysid, compid = header
    ours = mc.encode_statustext(seq, sysid, compid, severity, text, ident, chunk)
    m = pym(seq, sysid, compid)
    theirs = m.statustext_encode(severity, text, ident, chunk).pack(m)
    assert ours == theirs
    msgs = pym().parse_buffer(ours)
    assert msgs is not None and len(msgs) == 1 and msgs[0].get_type() == "STATUSTEXT"
    assert msgs[0].severity == severity and (msgs[0].id, msgs[0].chunk_seq) == (ident, chunk)


def test_statustext_refuses_what_does_not_fit() -> None:
    with pytest.raises(ValueError, match=r"STATUSTEXT\.text = .*at most 50 bytes"):
        mc.encode_statustext(0, 1, 1, 4, b"x" * 51)
    with pytest.raises(ValueError, match=re.escape("STATUSTEXT.severity = 256; allowed: an integer 0..255")):
        mc.encode_statustext(0, 1, 1, 256, b"hi")
    with pytest.raises(ValueError, match=re.escape("STATUSTEXT.id = -1; allowed: an integer 0..65535")):
        mc.encode_statustext(0, 1, 1, 4, b"hi", id=-1)


@pytest.mark.parametrize("name", list(SPECS))
def test_all_zero_message_keeps_one_payload_byte(name: str) -> None:
    spec = SPECS[name]
    args = {n: _ZERO[k] for n, k, _ in spec.fields}
    ours = spec.encode(0, 0, 0, **args)
    assert ours == pym_pack(spec, 0, 0, 0, args)
    assert ours[1] == 1 and len(ours) == 13 and ours[10] == 0
    frame = only_frame(ours)
    for field, want in args.items():
        assert same_value(getattr(frame, field), want)


@pytest.mark.parametrize("name", list(SPECS))
def test_mavlink1_frames_decode(name: str) -> None:
    """pymavlink's force_mavlink1 frames (quirk: it keeps extension bytes in a v1 payload)."""
    spec = SPECS[name]
    args = {n: (1.5 if k == "f32" else 7 if k.startswith("u") else _ZERO[k]) for n, k, _ in spec.fields}
    v1 = pym_pack(spec, 9, 4, 1, args, force_mavlink1=True)
    assert v1[0] == 0xFE
    frame = only_frame(v1)
    assert type(frame) is spec.cls and frame[:4] == (spec.msgid, 4, 1, 9)
    for field, want in args.items():
        assert same_value(getattr(frame, field), want)


def test_thrust_body_extension() -> None:
    """pymavlink's dialect lacks SET_ATTITUDE_TARGET.thrust_body (upstream common.xml has it):
    a non-zero value travels as an extension that pymavlink parses past."""
    spec = SPECS["SET_ATTITUDE_TARGET"]
    args: dict[str, Any] = {
        "time_boot_ms": 1000,
        "target_system": 2,
        "target_component": 1,
        "type_mask": 7,
        "q": (1.0, 0.0, 0.0, 0.0),
        "body_roll_rate": 0.0,
        "body_pitch_rate": 0.0,
        "body_yaw_rate": 0.0,
        "thrust": 0.5,
    }
    tb = (0.0, -0.25, 0.75)
    ours = mc.encode_set_attitude_target(3, 1, 1, **args, thrust_body=tb)
    assert ours[1] == 51
    frame = only_frame(ours)
    assert isinstance(frame, mc.SetAttitudeTarget) and same_value(frame.thrust_body, tb)
    pym_cls = mavlink2.mavlink_map[82]
    if "thrust_body" in pym_cls.fieldnames:  # a future pymavlink: then bytes must agree too
        assert ours == pym_pack(spec, 3, 1, 1, {**args, "thrust_body": tb})
        return
    base = pym_pack(spec, 3, 1, 1, args)
    assert ours[6 : 10 + 39] == base[6 : 10 + 39]  # same header ids and base payload
    msgs = pym().parse_buffer(ours)
    assert msgs is not None and len(msgs) == 1 and msgs[0].get_type() == "SET_ATTITUDE_TARGET"
    for field, want in args.items():
        assert same_value(getattr(msgs[0], field), want)
    # zero thrust_body is byte-identical to pymavlink (the extension is truncated away)
    assert mc.encode_set_attitude_target(3, 1, 1, **args, thrust_body=(0.0, 0.0, 0.0)) == base


def test_longer_payload_from_newer_dialect_is_cut() -> None:
    """A payload with unknown trailing extension bytes decodes to the known fields."""
    base = mc.encode_attitude(1, 2, 3, 10, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
    payload = base[10:-2] + b"\x01\x02\x03\x04"
    body = bytes([len(payload)]) + base[2:10] + payload
    frame_bytes = b"\xfd" + body + struct.pack("<H", mc.crc_x25(body, 39))
    frame = only_frame(frame_bytes)
    assert isinstance(frame, mc.Attitude) and same_value(frame.yawspeed, 0.6)
    msgs = pym().parse_buffer(frame_bytes)
    assert msgs is not None and same_value(msgs[0].yawspeed, 0.6)


# ---------------------------------------------------------------------------------------------
# raw frames and signing


def test_other_messages_come_back_raw_for_pymavlink() -> None:
    m = pym(4, 255, 190)
    cmd = m.command_long_encode(1, 1, 511, 0, 31, 20000, 0, 0, 0, 0, 0).pack(m)
    frame = only_frame(cmd)
    assert isinstance(frame, mc.RawFrame)
    assert (frame.msgid, frame.sysid, frame.compid, frame.seq) == (76, 255, 190, 4)
    assert frame.crc_checked and not frame.signed and frame.signature == b"" and frame.data == cmd
    msgs = pym().parse_buffer(frame.data)
    assert msgs is not None and msgs[0].get_type() == "COMMAND_LONG" and msgs[0].param2 == 20000
    # with only the hot messages known, the CRC of other ids is not checked
    frames, _, _ = mc.parse_frames(cmd, crc_extras={})
    assert isinstance(frames[0], mc.RawFrame) and not frames[0].crc_checked


def test_unknown_id_trusted_only_in_sync() -> None:
    body = bytes([2, 0, 0, 1, 9, 9, 0xEF, 0xCD, 0xAB]) + b"\x05\x06"
    unknown = b"\xfd" + body + struct.pack("<H", crc_reference(body, 0))
    frame = only_frame(unknown)
    assert isinstance(frame, mc.RawFrame) and frame.msgid == 0xABCDEF and not frame.crc_checked
    good = mc.encode_heartbeat(0, 1, 1, 2, 8, 0, 0, 4)
    frames, _, rejects = mc.parse_frames(b"\x00\x01" + unknown + good)
    assert [type(f) for f in frames] == [mc.Heartbeat]  # after junk, unverifiable is skipped
    assert rejects.unverified == 1 and rejects.bad_magic == 1
    assert rejects.junk_bytes == 2 + len(unknown)
    frames, _, _ = mc.parse_frames(good + unknown)  # right after a good frame: in sync
    assert [type(f) for f in frames] == [mc.Heartbeat, mc.RawFrame]


def test_crc_extras_argument_is_validated() -> None:
    with pytest.raises(ValueError, match=r"crc_extras\[31\]"):
        mc.FastParser(crc_extras={31: 1})
    with pytest.raises(ValueError, match="crc_extras"):
        mc.parse_frames(b"", crc_extras={1000: 300})


def test_signed_frames_go_to_pymavlink() -> None:
    key = bytes(range(32))
    tx = pym(5, 3, 1)
    tx.signing.secret_key = key
    tx.signing.sign_outgoing = True
    tx.signing.link_id = 2
    tx.signing.timestamp = 123456789
    signed = tx.attitude_quaternion_encode(10, 1.0, 0.0, 0.0, 0.0, 0.1, 0.2, 0.3).pack(tx)
    assert signed[2] == 1
    frame = only_frame(signed)
    assert isinstance(frame, mc.RawFrame)
    assert (frame.msgid, frame.sysid, frame.compid, frame.seq) == (31, 3, 1, 5)
    assert frame.signed and frame.crc_checked and frame.data == signed
    assert frame.signature == signed[-13:] and frame.signature[0] == 2
    rx = pym()
    rx.signing.secret_key = key
    msgs = rx.parse_buffer(frame.data)
    assert msgs is not None and msgs[0].get_signed() and same_value(msgs[0].yawspeed, 0.3)
    # a forged signature passes our CRC check (it does not cover the signature); pymavlink rejects
    forged = signed[:-1] + bytes([signed[-1] ^ 0xFF])
    assert isinstance(only_frame(forged), mc.RawFrame)
    rx2 = pym()
    rx2.signing.secret_key = key
    with pytest.raises(mavlink2.MAVError, match="signature"):
        rx2.parse_buffer(forged)
    # a corrupt CRC in a signed frame is ours to reject
    bad = bytearray(signed)
    bad[-14] ^= 0x01
    frames, _, rejects = mc.parse_frames(bytes(bad))
    assert frames == [] and rejects.bad_crc == 1


# ---------------------------------------------------------------------------------------------
# corrupt input: counted, never raised


def _aq() -> bytes:
    return mc.encode_attitude_quaternion(17, 2, 1, 5000, 0.5, 0.5, -0.5, 0.5, 0.1, -0.2, 0.3)


def _sat() -> bytes:
    return mc.encode_set_attitude_target(
        18, 255, 190, 5000, 2, 1, 7, (0.5, 0.5, -0.5, 0.5), 0.0, 0.0, 0.0, 0.6
    )


@pytest.mark.parametrize("make", [_aq, _sat])
def test_every_single_bit_flip_is_rejected(make: Callable[[], bytes]) -> None:
    good = make()
    for pos in range(len(good)):
        for bit in range(8):
            bad = bytearray(good)
            bad[pos] ^= 1 << bit
            frames, rest, rejects = mc.parse_frames(bytes(bad))
            assert rest == b""
            # never a decoded message nor a CRC-checked frame out of a corrupt one; an unknown
            # message id (a flip in msgid) may pass as an unchecked raw frame, for pymavlink
            for f in frames:
                assert isinstance(f, mc.RawFrame) and not f.crc_checked, (pos, bit, f)
            if not frames:
                assert rejects.total >= 1 and rejects.junk_bytes == len(bad)
            else:
                assert rejects.junk_bytes + sum(
                    len(f.data) for f in frames if isinstance(f, mc.RawFrame)
                ) == len(bad)


@pytest.mark.parametrize("make", [_aq, _sat])
def test_a_good_frame_after_a_corrupt_one_is_found(make: Callable[[], bytes]) -> None:
    good = make()
    want = only_frame(good)
    for pos in range(1, len(good)):
        bad = bytearray(good)
        bad[pos] ^= 0x40
        frames, _, _ = mc.parse_frames(bytes(bad) + good)
        assert frames[-1] == want, pos
        # as a stream, the good frames arriving after it are found too
        parser = mc.FastParser()
        got = parser.feed_stream(bytes(bad))
        for _ in range(8):
            got += parser.feed_stream(good)
        typed = [f for f in got if not isinstance(f, mc.RawFrame)]
        assert typed and all(f == want for f in typed) and got[-1] == want


@pytest.mark.parametrize("make", [_aq, _sat])
def test_truncated_frames(make: Callable[[], bytes]) -> None:
    good = make()
    for k in range(1, len(good)):
        frames, rest, rejects = mc.parse_frames(good[:k])
        assert frames == [] and rest == b""
        assert rejects.truncated == 1 and rejects.total == 1 and rejects.junk_bytes == k
        frames, rest, rejects = mc.parse_frames(good[:k], final=False)
        assert frames == [] and rest == good[:k] and rejects == mc.Rejects()
        parser = mc.FastParser()
        assert parser.feed(good[:k]) == [] and parser.stats.truncated == 1


def test_wrong_crc() -> None:
    good = _aq()
    for delta in (b"\x01\x00", b"\x00\x80"):
        bad = good[:-2] + bytes(a ^ b for a, b in zip(good[-2:], delta, strict=True))
        frames, rest, rejects = mc.parse_frames(bad)
        assert frames == [] and rest == b"" and rejects.bad_crc == 1 and rejects.junk_bytes == len(bad)


def test_bad_incompat_flags() -> None:
    bad = bytearray(_aq())
    bad[2] = 0x02
    frames, _, rejects = mc.parse_frames(bytes(bad))
    assert frames == [] and rejects.bad_incompat == 1


@settings(derandomize=True, max_examples=examples(300), deadline=None)
@given(garbage=st.binary(min_size=1, max_size=120).filter(lambda g: g[0] not in (0xFD, 0xFE)))
def test_garbage_prefix(garbage: bytes) -> None:
    good = _aq()
    frames, rest, rejects = mc.parse_frames(garbage + good)
    assert frames == [only_frame(good)] and rest == b""
    assert rejects.bad_magic == 1 and rejects.junk_bytes == len(garbage)
    # as a stream, a false frame start in the garbage may hold the scan until enough bytes arrive
    parser = mc.FastParser()
    got = [f for c in (garbage, good[:5], good[5:], *[good] * 7) for f in parser.feed_stream(c)]
    assert len(got) >= 2 and all(f == frames[0] for f in got)


def test_concatenated_frames_and_every_split() -> None:
    m = pym(1, 9, 1)
    raw = m.command_ack_encode(511, 0).pack(m)
    hb = mc.encode_heartbeat(0, 9, 1, 2, 8, 0, 0, 4)
    stream = _aq() + _sat() + hb + raw
    want = [only_frame(_aq()), only_frame(_sat()), only_frame(hb), only_frame(raw)]
    frames, rest, rejects = mc.parse_frames(stream)
    assert frames == want and rest == b"" and rejects == mc.Rejects()
    msgs = pym().parse_buffer(stream)
    assert msgs is not None
    assert [x.get_type() for x in msgs] == [
        "ATTITUDE_QUATERNION",
        "SET_ATTITUDE_TARGET",
        "HEARTBEAT",
        "COMMAND_ACK",
    ]
    for cut in range(len(stream) + 1):
        parser = mc.FastParser()
        got = parser.feed_stream(stream[:cut]) + parser.feed_stream(stream[cut:])
        assert got == want and parser.pending == 0 and parser.stats.rejects == 0, cut
    parser = mc.FastParser()
    got = [f for i in range(len(stream)) for f in parser.feed_stream(stream[i : i + 1])]
    assert got == want
    stats = parser.stats
    assert (stats.frames, stats.raw_frames, stats.rejects, stats.junk_bytes) == (4, 1, 0, 0)


def test_inputs_may_be_bytearray_or_memoryview() -> None:
    good = _aq()
    want = only_frame(good)
    parser = mc.FastParser()
    assert parser.feed(bytearray(good)) == [want]
    assert parser.feed_stream(memoryview(good)) == [want]
    assert mc.parse_frames(memoryview(good))[0] == [want]


def test_fuzz_random_bytes_never_raise() -> None:
    """10^4 seeded random byte strings, half with magic bytes and real frame pieces mixed in."""
    rng = np.random.default_rng(20240611)
    pieces = [_aq(), _sat(), mc.encode_heartbeat(1, 1, 1, 2, 8, 0, 0, 4)]
    originals = {only_frame(p) for p in pieces}
    parser = mc.FastParser()
    for i in range(10_000):
        n = int(rng.integers(0, 300))
        buf = bytearray(rng.integers(0, 256, n, dtype=np.uint8).tobytes())
        if i % 2:
            for _ in range(int(rng.integers(1, 6))):  # splice in magic bytes and frame pieces
                at = int(rng.integers(0, len(buf) + 1))
                p = pieces[int(rng.integers(0, len(pieces)))]
                a = int(rng.integers(0, len(p)))
                chunk = p[a:] if rng.random() < 0.5 else p
                buf[at:at] = bytes([0xFD if rng.random() < 0.7 else 0xFE]) + chunk[1:]
            for _ in range(int(rng.integers(0, 3))):  # and flip a few bytes
                if buf:
                    buf[int(rng.integers(0, len(buf)))] ^= int(rng.integers(1, 256))
        data = bytes(buf)
        frames, rest, rejects = mc.parse_frames(data)
        assert rest == b""
        raw_len = sum(len(f.data) for f in frames if isinstance(f, mc.RawFrame))
        for f in frames:
            assert isinstance(f, mc.RawFrame) or f in originals
        if all(isinstance(f, mc.RawFrame) for f in frames):
            assert rejects.junk_bytes + raw_len == len(data)
        _, rest_s, _ = mc.parse_frames(data, final=False)
        assert len(rest_s) <= 280 and data.endswith(rest_s)
        cut = int(rng.integers(0, len(data) + 1))
        parser.feed_stream(data[:cut])
        parser.feed_stream(data[cut:])
        assert parser.pending <= 280
        parser.feed(data)


# ---------------------------------------------------------------------------------------------
# bad arguments


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: mc.encode_heartbeat(256, 1, 1, 2, 8, 0, 0, 4), r"^seq = 256; allowed: an integer 0\.\.255"),
        (lambda: mc.encode_heartbeat(0, -1, 1, 2, 8, 0, 0, 4), r"^sysid = -1; allowed"),
        (
            lambda: mc.encode_heartbeat(0, 1, 1, 2, 8, 0, -5, 4),
            r"HEARTBEAT\.custom_mode = -5; allowed: an integer 0",
        ),
        (
            lambda: mc.encode_attitude(0, 1, 1, 2**32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
            r"ATTITUDE\.time_boot_ms = 4294967296; allowed: an integer 0\.\.4294967295",
        ),
        (
            lambda: mc.encode_attitude(0, 1, 1, 0, 1e39, 0.0, 0.0, 0.0, 0.0, 0.0),
            r"ATTITUDE\.roll = 1e\+39; allowed: a float within float32 range",
        ),
        (
            lambda: mc.encode_attitude(0, 1, 1, 0, 0.0, "x", 0.0, 0.0, 0.0, 0.0),  # type: ignore[arg-type]
            r"ATTITUDE\.pitch = 'x'",
        ),
        (
            lambda: mc.encode_attitude_quaternion(0, 1, 1, 0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, (1.0, 0.0)),
            r"ATTITUDE_QUATERNION\.repr_offset_q = \(1\.0, 0\.0\); allowed: a sequence of 4 floats",
        ),
        (
            lambda: mc.encode_set_attitude_target(
                0, 1, 1, 0, 1, 1, 256, (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, 0.0
            ),
            r"SET_ATTITUDE_TARGET\.type_mask = 256",
        ),
        (
            lambda: mc.encode_set_attitude_target(
                0, 1, 1, 0, 1, 1, 0, (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0, 0.0, (0.0, 0.0, -1e40)
            ),
            r"SET_ATTITUDE_TARGET\.thrust_body\[2\] = -1e\+40",
        ),
        (
            lambda: mc.encode_attitude_target(0, 1, 1, 0, 0, (1.0, 0.0, 0.0), 0.0, 0.0, 0.0, 0.0),
            r"ATTITUDE_TARGET\.q = \(1\.0, 0\.0, 0\.0\); allowed: a sequence of 4 floats",
        ),
    ],
)
def test_values_outside_the_wire_types_raise_value_error(call: Callable[[], bytes], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        call()


def test_float64_overflow_behaves_as_pymavlink() -> None:
    m = pym()
    with pytest.raises(OverflowError):
        m.attitude_encode(0, 1e39, 0.0, 0.0, 0.0, 0.0, 0.0).pack(m)
    with pytest.raises(ValueError, match=r"ATTITUDE\.roll"):
        mc.encode_attitude(0, 0, 0, 0, 1e39, 0.0, 0.0, 0.0, 0.0, 0.0)

"""firmware_model.mavlite: the on-board MAVLink 2 codec, against pymavlink both ways.

* Its constants (msgid, crc_extra, lengths, wire field orders, enums) against pymavlink's
  ``common`` dialects (v2 and v1), and its CRC table recomputed bit by bit.
* The writer's frames equal pymavlink's bytes for the same sequence number and decode in
  pymavlink to the float32-rounded arguments.
* Streams made by pymavlink (truncated payloads, other messages, MAVLink 1, signed frames,
  garbage) fed in random chunkings decode to the values pymavlink encoded, with every counter
  predicted by a model of the documented resynchronisation rule (written here, not taken from
  the parser).
* The same code under the real ``micropython`` binary prints exactly what CPython prints for a
  fixed corpus, and allocates what docs/firmware.md says.

Hypothesis runs derandomized; corpora come from seeded ``random.Random``.
"""

from __future__ import annotations

import json
import math
import random
import struct
import subprocess
import sys
import tracemalloc
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v10 import common as mav1
from pymavlink.dialects.v20 import common as mav2
from pymavlink.generator.mavcrc import x25crc

from firmware_model import mavlite as ml
from tests.firmware_model.test_firmware import _NEED_UPY, FW_DIR, FW_FILES, MICROPYTHON, REPO

FLT_MAX = struct.unpack("<f", b"\xff\xff\x7f\x7f")[0]
VEHICLE = 2  # the vehicle's sysid in these streams; 3 and 4 are relayed neighbours
FLUSH = bytes(300)  # no magic byte, longer than any frame: every pending candidate resolves


def f32(v: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", v))[0])


def same(a: float, b: float) -> bool:
    """Equal as floats, the sign of zero included; NaN equals NaN."""
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)


# ====================================================================== constants
def test_the_new_file_is_among_the_checked_firmware_files() -> None:
    # the parametrised portability, mpy-cross tests glob firmware_model/*.py
    assert FW_DIR / "mavlite.py" in FW_FILES


@pytest.mark.parametrize("row", ml.MESSAGES, ids=lambda r: r[0])
def test_message_constants_match_pymavlink(row: tuple[Any, ...]) -> None:
    name, msgid, crc_extra, length, length1, wire = row
    cls = mav2.mavlink_map[msgid]
    assert cls.msgname == name and cls.id == msgid
    assert cls.crc_extra == crc_extra
    assert cls.unpacker.size == length
    fmt = "<" + "".join(code for _, code in wire)
    assert fmt == cls.unpacker.format  # field types, counts and wire order
    assert struct.calcsize(fmt) == length
    assert [n for n, _ in wire] == list(cls.ordered_fieldnames)
    cls1 = mav1.mavlink_map[msgid]  # MAVLink 1: the base fields only
    assert cls1.unpacker.size == length1 and cls1.crc_extra == crc_extra
    assert ml.crc_extra_of(msgid) == crc_extra
    assert ml.MAX_FRAME_LEN == 280
    if msgid in (ml.MSG_HEARTBEAT, ml.MSG_COMMAND_LONG, ml.MSG_SET_ATTITUDE_TARGET):  # encoded
        assert ml.TX_CAPACITY >= ml.HEADER_LEN + length + ml.CRC_LEN
    if msgid in (ml.MSG_HEARTBEAT, ml.MSG_ATTITUDE_QUATERNION, ml.MSG_COMMAND_ACK):  # decoded
        assert len(ml.Parser()._pl) >= length  # room to zero-extend a truncated payload


def test_enum_constants_match_pymavlink() -> None:
    for name in ("MAV_TYPE_ONBOARD_CONTROLLER", "MAV_AUTOPILOT_INVALID", "MAV_STATE_ACTIVE",
                 "MAV_COMP_ID_AUTOPILOT1", "MAV_COMP_ID_ONBOARD_COMPUTER", "MAV_CMD_DO_SET_MODE",
                 "MAV_CMD_COMPONENT_ARM_DISARM", "MAV_MODE_FLAG_CUSTOM_MODE_ENABLED",
                 "MAV_RESULT_ACCEPTED"):
        assert getattr(ml, name) == getattr(mav2, name), name
    assert ml.TYPE_MASK_BODY_RATES == (mav2.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
                                       | mav2.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE) == 192
    assert ml.MAVLINK_VERSION == 3 and ml.crc_extra_of(30) == -1


def test_crc_table_is_x25_bit_by_bit() -> None:
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ 0x8408 if c & 1 else c >> 1
        assert ml._X25[i] == c, i
    assert len(ml._X25) == 256
    assert ml.crc_x25(b"123456789", 0, 9) == 0x6F91  # CRC-16/MCRF4XX check value


@settings(derandomize=True, max_examples=100, deadline=None)
@given(data=st.binary(max_size=300), cut=st.integers(0, 300))
def test_crc_equals_pymavlink_and_continues(data: bytes, cut: int) -> None:
    cut = min(cut, len(data))
    assert ml.crc_x25(data, 0, len(data)) == x25crc(data).crc
    assert ml.crc_x25(data, cut, len(data), ml.crc_x25(data, 0, cut)) == x25crc(data).crc
    assert ml.crc_x25(b"xx" + data, 2, 2 + len(data)) == x25crc(data).crc


# ====================================================================== writer
U8 = st.integers(0, 255)
SRC = st.integers(1, 255)
U32 = st.one_of(st.just(0), st.integers(0, 2**32 - 1))
F32 = st.one_of(st.sampled_from([0.0, -0.0, 1e-45, -FLT_MAX, FLT_MAX]),
                st.floats(-FLT_MAX, FLT_MAX, allow_nan=False), st.floats(-10.0, 10.0))


def _pymavlink_decode(frame: bytes) -> Any:
    rx = mav2.MAVLink(None)
    msgs = rx.parse_buffer(frame)
    assert msgs is not None and len(msgs) == 1, frame.hex()
    return msgs[0]


def _ref_frame(msg: Any, sysid: int, compid: int, seq: int) -> bytes:
    tx = mav2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    tx.seq = seq
    return bytes(msg.pack(tx))


@settings(derandomize=True, max_examples=150, deadline=None)
@given(sysid=SRC, compid=SRC, seq=U8, t=U32, ts=U8, tc=U8, rates=st.tuples(F32, F32, F32))
def test_set_attitude_target_equals_pymavlink(sysid: int, compid: int, seq: int, t: int, ts: int,
                                              tc: int, rates: tuple[float, float, float]) -> None:
    w = ml.Writer(sysid, compid)
    w.seq = seq
    n = w.set_attitude_target(t, ts, tc, *rates)
    frame = bytes(w.buf[:n])
    ref = mav2.MAVLink_set_attitude_target_message(t, ts, tc, 192, [1.0, 0.0, 0.0, 0.0], *rates, 0.0)
    assert frame == _ref_frame(ref, sysid, compid, seq)
    m = _pymavlink_decode(frame)
    assert (m.get_srcSystem(), m.get_srcComponent(), m.get_seq()) == (sysid, compid, seq)
    assert (m.time_boot_ms, m.target_system, m.target_component, m.type_mask) == (t, ts, tc, 192)
    got = (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate)
    assert all(same(g, f32(r)) for g, r in zip(got, rates, strict=True)), (got, rates)
    assert list(m.q) == [1.0, 0.0, 0.0, 0.0] and m.thrust == 0.0
    assert w.seq == (seq + 1) % 256 and n == ml.TX_CAPACITY  # type_mask last: never truncated


@settings(derandomize=True, max_examples=150, deadline=None)
@given(sysid=SRC, compid=SRC, seq=U8, ts=U8, tc=U8, cmd=st.one_of(st.sampled_from([176, 400, 0]),
       st.integers(0, 65535)), conf=st.one_of(st.just(0), U8),
       params=st.lists(st.one_of(st.just(0.0), F32), min_size=7, max_size=7))
def test_command_long_equals_pymavlink(sysid: int, compid: int, seq: int, ts: int, tc: int, cmd: int,
                                       conf: int, params: list[float]) -> None:
    w = ml.Writer(sysid, compid)
    w.seq = seq
    n = w.command_long(ts, tc, cmd, conf, *params)
    frame = bytes(w.buf[:n])
    ref = mav2.MAVLink_command_long_message(ts, tc, cmd, conf, *params)
    assert frame == _ref_frame(ref, sysid, compid, seq)  # truncation included
    m = _pymavlink_decode(frame)
    assert (m.target_system, m.target_component, m.command, m.confirmation) == (ts, tc, cmd, conf)
    got = [m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7]
    assert all(same(g, f32(p)) for g, p in zip(got, params, strict=True))


def test_handshake_commands_and_heartbeat_as_px4_expects() -> None:
    w = ml.Writer(VEHICLE)  # the onboard computer of vehicle 2
    n = w.command_offboard(VEHICLE)
    m = _pymavlink_decode(bytes(w.buf[:n]))
    assert (m.get_type(), m.command, m.param1, m.param2, m.target_system, m.target_component) == (
        "COMMAND_LONG", 176, 1.0, 6.0, VEHICLE, 1)
    assert n == ml.HEADER_LEN + 32 + ml.CRC_LEN  # confirmation 0: the last byte truncated
    n = w.command_arm(VEHICLE)
    m = _pymavlink_decode(bytes(w.buf[:n]))
    assert (m.command, m.param1, m.param2, m.get_seq()) == (400, 1.0, 0.0, 1)
    n = w.command_arm(VEHICLE, arm=False, confirmation=2)
    m = _pymavlink_decode(bytes(w.buf[:n]))
    assert (m.command, m.param1, m.confirmation) == (400, 0.0, 2)
    n = w.heartbeat()
    frame = bytes(w.buf[:n])
    m = _pymavlink_decode(frame)
    assert (m.get_srcSystem(), m.get_srcComponent()) == (VEHICLE, 191)
    assert (m.type, m.autopilot, m.base_mode, m.custom_mode, m.system_status, m.mavlink_version) == (
        mav2.MAV_TYPE_ONBOARD_CONTROLLER, mav2.MAV_AUTOPILOT_INVALID, 0, 0, mav2.MAV_STATE_ACTIVE, 3)
    assert frame == _ref_frame(mav2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3), VEHICLE, 191, 3)


def test_sequence_numbers_are_per_writer_and_wrap() -> None:
    a, b = ml.Writer(1), ml.Writer(1)
    seqs = []
    for _ in range(300):
        n = a.heartbeat()
        seqs.append(_pymavlink_decode(bytes(a.buf[:n])).get_seq())
    assert seqs == [k % 256 for k in range(300)] and a.frames == 300
    n = b.heartbeat()
    assert b.buf[4] == 0 and b.seq == 1 and n == 21  # a's 300 frames did not move b


@pytest.mark.parametrize(("call", "name"), [
    (lambda w: w.set_attitude_target(-1, 1, 1, 0.0, 0.0, 0.0), "time_boot_ms"),
    (lambda w: w.set_attitude_target(2**32, 1, 1, 0.0, 0.0, 0.0), "time_boot_ms"),
    (lambda w: w.set_attitude_target(1.0, 1, 1, 0.0, 0.0, 0.0), "time_boot_ms"),
    (lambda w: w.set_attitude_target(0, 256, 1, 0.0, 0.0, 0.0), "target_system"),
    (lambda w: w.set_attitude_target(0, True, 1, 0.0, 0.0, 0.0), "target_system"),
    (lambda w: w.set_attitude_target(0, 1, -1, 0.0, 0.0, 0.0), "target_component"),
    (lambda w: w.set_attitude_target(0, 1, 1, math.nan, 0.0, 0.0), "roll_rate"),
    (lambda w: w.set_attitude_target(0, 1, 1, 0.0, math.inf, 0.0), "pitch_rate"),
    (lambda w: w.set_attitude_target(0, 1, 1, 0.0, 0.0, -3.5e38), "yaw_rate"),
    (lambda w: w.set_attitude_target(0, 1, 1, 0.0, 0.0, "1"), "yaw_rate"),
    (lambda w: w.command_long(1, 1, 65536, 0, 0, 0, 0, 0, 0, 0, 0), "command"),
    (lambda w: w.command_long(1, 1, 176, 256, 0, 0, 0, 0, 0, 0, 0), "confirmation"),
    (lambda w: w.command_long(1, 1, 176, 0, 0, 0, 0, 0, 0, 0, math.nan), "param7"),
    (lambda w: w.heartbeat(300), "system_status"),
])
def test_writer_rejects_what_the_wire_cannot_carry(call: Callable[[ml.Writer], int], name: str) -> None:
    w = ml.Writer(5)
    w.heartbeat()
    before = (bytes(w.buf), w.seq, w.frames)
    with pytest.raises(ValueError, match=name) as ei:
        call(w)
    assert "allowed" in str(ei.value)
    assert (bytes(w.buf), w.seq, w.frames) == before  # nothing written, no sequence used


@pytest.mark.parametrize(("sysid", "compid", "name"), [
    (0, 191, "sysid = 0"), (256, 191, "sysid = 256"), (1, 0, "compid = 0"), (True, 1, "sysid = True"),
    (1.0, 1, "sysid = 1.0")])
def test_writer_rejects_bad_addresses(sysid: Any, compid: Any, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        ml.Writer(sysid, compid)


# ====================================================================== parser: the stream model
@dataclass
class Item:
    """One piece of a stream: ``kind`` is ``known`` (decoded here), ``other`` (another MAVLink 2
    message), ``v1known`` / ``v1other`` (MAVLink 1) or ``garbage``."""

    kind: str
    data: bytes
    want: tuple[Any, ...] = ()  # known: what the parser must hand out
    signed: bool = False


def _signer(sysid: int, compid: int) -> Any:
    tx = mav2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    tx.signing.secret_key = bytes(range(32))
    tx.signing.link_id = 1
    tx.signing.timestamp = 1000
    tx.signing.sign_outgoing = True
    return tx


def _known(kind: int, sysid: int, compid: int, seq: int, signed: bool, vals: Sequence[Any]) -> Item:
    """A frame pymavlink makes, and the record the parser must produce for it."""
    tx = _signer(sysid, compid) if signed else mav2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    tx.seq = seq
    if kind == ml.MSG_HEARTBEAT:
        msg = mav2.MAVLink_heartbeat_message(*vals)
        fields = (vals[0], vals[1], vals[2], vals[3], vals[4], vals[5])
    elif kind == ml.MSG_COMMAND_ACK:
        msg = mav2.MAVLink_command_ack_message(*vals)
        fields = tuple(vals)
    else:
        t, q, rates, ro = vals
        msg = mav2.MAVLink_attitude_quaternion_message(t, *q, *rates, ro)
        fields = (t, *map(f32, q), *map(f32, rates), *map(f32, ro))
    data = bytes(msg.pack(tx))
    plen = data[1]
    return Item("known", data, (kind, sysid, compid, seq, int(signed), plen, fields), signed)


def _other(choice: int, sysid: int, seq: int, signed: bool, x: float) -> Item:
    msgs = [
        mav2.MAVLink_attitude_message(7, x, -x, 0.5, 0.0, 0.0, 1.0),
        mav2.MAVLink_sys_status_message(*[3] * 13),
        mav2.MAVLink_statustext_message(4, b"\xfd\xfe garbage-like text", 9, 0),
        mav2.MAVLink_command_long_message(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, x),  # encode-only here
        mav2.MAVLink_set_attitude_target_message(5, 1, 1, 192, [1, 0, 0, 0], x, 0, 0, 0),
        mav2.MAVLink_param_value_message(b"FTA_GAIN", x, 9, 20, 3),
        mav2.MAVLink_timesync_message(0, 2**40 + 7),
        mav2.MAVLink_gps_raw_int_message(1, 3, 1, 2, 3, 4, 5, 6, 7, 8),  # msgid 24, extensions
        mav2.MAVLink_open_drone_id_basic_id_message(0, 0, [0] * 20, 1, 2, [0xFD] * 20),  # id 12900
    ]
    tx = _signer(sysid, 1) if signed else mav2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    tx.seq = seq
    return Item("other", bytes(msgs[choice % len(msgs)].pack(tx)), signed=signed)


def _v1(known: bool, sysid: int, x: float) -> Item:
    tx = mav1.MAVLink(None, srcSystem=sysid, srcComponent=1)
    if known:
        return Item("v1known", bytes(mav1.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(tx)))
    return Item("v1other", bytes(mav1.MAVLink_attitude_message(9, x, 0.0, 0.0, 0.0, 0.0, 0.0).pack(tx)))


@dataclass
class Expect:
    records: list[tuple[Any, ...]] = field(default_factory=list)
    frames: int = 0
    signed: int = 0
    unknown: int = 0
    mavlink1: int = 0
    skipped_bytes: int = 0
    frame_bytes: int = 0
    magic_in_skipped: int = 0  # bounds the candidates rejected inside skipped bytes


def model(items: Sequence[Item]) -> Expect:
    """The documented rule, item by item, for a stream ending in :data:`FLUSH`: frames of the
    decoded messages and MAVLink 1 HEARTBEATs are checked by CRC and always found; another
    frame is skipped whole only right after an accepted frame (or at the start) and before a
    magic byte, otherwise its bytes are skipped like garbage. (Garbage items never start with a
    magic byte: one that does could pose as such a frame.)"""
    e = Expect()
    synced = True

    def skip(data: bytes) -> None:
        e.skipped_bytes += len(data)
        e.magic_in_skipped += sum(b in (0xFD, 0xFE) for b in data)

    for k, it in enumerate(items):
        nxt = items[k + 1] if k + 1 < len(items) else None
        if it.kind == "known":
            e.records.append(it.want)
            e.frames += 1
            e.signed += it.signed
            e.frame_bytes += len(it.data)
            synced = True
        elif it.kind == "v1known":
            e.mavlink1 += 1
            e.frame_bytes += len(it.data)
            synced = True
        elif it.kind == "garbage":
            skip(it.data)
            synced = False
        elif synced and nxt is not None and nxt.kind != "garbage":
            if it.kind == "other":
                e.unknown += 1
                e.signed += it.signed
            else:
                e.mavlink1 += 1
            e.frame_bytes += len(it.data)
        else:
            skip(it.data)
            synced = False
    skip(FLUSH)
    return e


def record(p: ml.Parser, m: int) -> tuple[Any, ...]:
    if m == ml.MSG_HEARTBEAT:
        h = p.heartbeat
        fields: tuple[Any, ...] = (h.type, h.autopilot, h.base_mode, h.custom_mode, h.system_status,
                                   h.mavlink_version)
    elif m == ml.MSG_COMMAND_ACK:
        k = p.ack
        fields = (k.command, k.result, k.progress, k.result_param2, k.target_system, k.target_component)
    else:
        a = p.attitude
        fields = (a.time_boot_ms, *a.q, *a.rates, *a.repr_offset_q)
    return (m, p.sysid, p.compid, p.seq, p.incompat_flags, p.payload_len, fields)


def run_parser(stream: bytes, chunks: Sequence[int], capacity: int = ml.RX_CAPACITY) -> tuple[
        ml.Parser, list[tuple[Any, ...]]]:
    """Feed ``stream`` then :data:`FLUSH` in chunks of the given sizes (cycled), polling after
    every feed as the documented loop does."""
    p = ml.Parser(capacity)
    out = []
    data = stream + FLUSH
    pos = 0
    k = 0
    while pos < len(data):
        chunk = data[pos:pos + chunks[k % len(chunks)]]
        k += 1
        pos += len(chunk)
        off = 0
        while off < len(chunk):
            off += p.feed(chunk, off)
            m = p.poll()
            while m != ml.NONE:
                out.append(record(p, m))
                m = p.poll()
    return p, out


def same_record(a: tuple[Any, ...], b: tuple[Any, ...]) -> bool:
    return a[:6] == b[:6] and len(a[6]) == len(b[6]) and all(
        same(x, y) if isinstance(y, float) else x == y for x, y in zip(a[6], b[6], strict=True))


def check_against_model(items: Sequence[Item], chunks: Sequence[int], capacity: int) -> ml.Parser:
    stream = b"".join(it.data for it in items)
    p, got = run_parser(stream, chunks, capacity)
    e = model(items)
    assert len(got) == len(e.records), (got, e.records)
    for g, w in zip(got, e.records, strict=True):
        assert same_record(g, w), (g, w)
    assert (p.frames, p.signed, p.unknown, p.mavlink1, p.skipped_bytes, p.frame_bytes) == (
        e.frames, e.signed, e.unknown, e.mavlink1, e.skipped_bytes, e.frame_bytes)
    assert p.pending == 0 and p.fed == len(stream) + len(FLUSH) == p.frame_bytes + p.skipped_bytes
    assert p.crc_errors + p.length_errors + p.flag_errors <= e.magic_in_skipped
    return p


# ---------------------------------------------------------------------- strategies
F32ANY = st.one_of(st.just(0.0), st.floats(width=32), st.floats(-1.0, 1.0, width=32))
SYSID = st.one_of(st.sampled_from([VEHICLE, 3, 4]), SRC)


@st.composite
def known_item(draw: st.DrawFn) -> Item:
    kind = draw(st.sampled_from([ml.MSG_HEARTBEAT, ml.MSG_ATTITUDE_QUATERNION, ml.MSG_COMMAND_ACK]))
    z = st.one_of(st.just(0), U8)  # zeros: MAVLink 2 truncates them
    if kind == ml.MSG_HEARTBEAT:
        vals: list[Any] = [draw(z), draw(z), draw(z), draw(U32), draw(z), draw(z)]
    elif kind == ml.MSG_COMMAND_ACK:
        vals = [draw(st.one_of(st.just(0), st.integers(0, 65535))), draw(z), draw(z),
                draw(st.one_of(st.just(0), st.integers(-2**31, 2**31 - 1))), draw(z), draw(z)]
    else:
        ro = draw(st.one_of(st.just([0.0] * 4), st.lists(F32ANY, min_size=4, max_size=4)))
        vals = [draw(U32), draw(st.lists(F32ANY, min_size=4, max_size=4)),
                draw(st.one_of(st.just([0.0] * 3), st.lists(F32ANY, min_size=3, max_size=3))), ro]
    return _known(kind, draw(SYSID), draw(SRC), draw(U8), draw(st.booleans()), vals)


GARBAGE = st.binary(min_size=1, max_size=40).filter(lambda g: g[0] not in (0xFD, 0xFE)).map(
    lambda g: Item("garbage", g))
ITEM = st.one_of(
    known_item(), known_item(),
    st.builds(_other, st.integers(0, 100), SYSID, U8, st.booleans(), st.floats(-2.0, 2.0)),
    st.builds(_v1, st.booleans(), SYSID, st.floats(-2.0, 2.0)),
    GARBAGE)
CHUNKS = st.one_of(st.just([1]), st.just([4096]), st.lists(st.integers(1, 90), min_size=1, max_size=8))
CAPACITY = st.sampled_from([ml.MIN_CAPACITY, 300, ml.RX_CAPACITY])


@settings(derandomize=True, max_examples=200, deadline=None)
@given(items=st.lists(ITEM, max_size=14), chunks=CHUNKS, capacity=CAPACITY)
def test_pymavlink_streams_decode_as_the_model_says(items: list[Item], chunks: list[int],
                                                    capacity: int) -> None:
    check_against_model(items, chunks, capacity)


@settings(derandomize=True, max_examples=60, deadline=None)
@given(items=st.lists(st.one_of(known_item(), st.builds(_other, st.integers(0, 100), SYSID, U8,
                                                        st.booleans(), st.floats(-2.0, 2.0))),
                      min_size=1, max_size=10), chunks=CHUNKS)
def test_clean_streams_lose_nothing(items: list[Item], chunks: list[int]) -> None:
    """No garbage: every frame is decoded or skipped whole (the last other frame, with only the
    flush behind it, is the one scanned through)."""
    p = check_against_model(items, chunks, ml.RX_CAPACITY)
    assert p.frames == sum(it.kind == "known" for it in items)
    assert p.unknown == sum(it.kind == "other" for it in items) - (items[-1].kind == "other")


def test_chunking_does_not_change_the_result() -> None:
    rng = random.Random(5)
    items = _corpus_items(rng, 120)
    stream = b"".join(it.data for it in items)
    ref_p, ref = run_parser(stream, [len(stream) + len(FLUSH)])
    assert ref_p.frames > 30 and ref_p.unknown > 5 and ref_p.mavlink1 > 5 and ref_p.signed > 5
    assert ref_p.crc_errors + ref_p.length_errors + ref_p.flag_errors > 0
    counters = _counters(ref_p)
    for chunks, cap in (([1], 281), ([7, 1, 300, 2], 281), ([5000], 512), ([64], 1024)):
        p, got = run_parser(stream, chunks, cap)
        assert len(got) == len(ref) and all(same_record(a, b) for a, b in zip(got, ref, strict=True))
        assert _counters(p) == counters, chunks


def _counters(p: ml.Parser) -> list[int]:
    return [p.frames, p.crc_errors, p.length_errors, p.flag_errors, p.unknown, p.mavlink1, p.signed,
            p.skipped_bytes, p.frame_bytes, p.fed, p.pending]


# ---------------------------------------------------------------------- malformed input
@settings(derandomize=True, max_examples=150, deadline=None)
@given(data=st.binary(max_size=600), chunks=CHUNKS, capacity=CAPACITY)
def test_random_bytes_never_raise_and_are_accounted_for(data: bytes, chunks: list[int],
                                                        capacity: int) -> None:
    p, got = run_parser(data, chunks, capacity)
    assert p.fed == p.frame_bytes + p.skipped_bytes + p.pending == len(data) + len(FLUSH)
    assert p.pending == 0 and len(got) == p.frames


@settings(derandomize=True, max_examples=100, deadline=None)
@given(items=st.lists(known_item(), min_size=1, max_size=8),
       flips=st.lists(st.tuples(st.integers(0, 10**6), st.integers(1, 255)), min_size=1, max_size=6),
       chunks=CHUNKS)
def test_corrupted_frames_are_never_handed_out(items: list[Item], flips: list[tuple[int, int]],
                                               chunks: list[int]) -> None:
    stream = bytearray(b"".join(it.data for it in items))
    hit = set()
    for pos, x in flips:
        stream[pos % len(stream)] ^= x
        hit.add(pos % len(stream))
    p, got = run_parser(bytes(stream), chunks)
    intact = []
    start = 0
    for it in items:  # frames none of whose bytes changed
        if not any(start <= h < start + len(it.data) for h in hit):
            intact.append(it.want)
        start += len(it.data)
    wants = [it.want for it in items]
    for g in got:  # every frame handed out is one that was sent (CRC-checked)
        assert any(same_record(g, w) for w in wants), g
    for w in intact:  # and every intact frame is still found
        assert any(same_record(g, w) for g in got), w
    assert p.fed == p.frame_bytes + p.skipped_bytes and p.pending == 0


def _aq(sysid: int = VEHICLE, seq: int = 0, t: int = 40) -> bytes:
    """An ATTITUDE_QUATERNION as PX4 sends it: repr_offset_q zero (truncated), 44 bytes."""
    tx = mav2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    tx.seq = seq
    return bytes(mav2.MAVLink_attitude_quaternion_message(t, 0.5, 0.5, -0.5, 0.5, 0.25, 0, 0.125,
                                                          [0] * 4).pack(tx))


def _reframe(frame: bytes, **change: int) -> bytes:
    """``frame`` with header bytes changed (``flags``, ``msgid``, ``plen``) and its CRC redone
    with the given message's crc_extra, so only the changed property is wrong."""
    b = bytearray(frame)
    if "flags" in change:
        b[2] = change["flags"]
    if "msgid" in change:
        b[7:10] = change["msgid"].to_bytes(3, "little")
    if "plen" in change:
        del b[10 + change["plen"]:10 + b[1]]
        b[1] = change["plen"]
    crc = x25crc(bytes(b[1:10 + b[1]]))
    crc.accumulate(bytes([change.get("extra", ml.crc_extra_of(frame[7]))]))
    b[10 + b[1]:12 + b[1]] = struct.pack("<H", crc.crc)
    return bytes(b[:12 + b[1]])


def test_each_reject_is_counted_apart_and_the_next_frame_is_found() -> None:
    good = _aq(seq=9)
    bad_crc = bytearray(_aq(seq=1))
    bad_crc[12] ^= 0x40
    cases = {
        "crc_errors": bytes(bad_crc),
        "flag_errors": _reframe(_aq(seq=2), flags=0x02),
        "length_errors": b"\xfd\x00\x00\x00\x05\x02\x01\x1f\x00\x00\x11\x22",  # empty payload
        "unknown": _reframe(_aq(seq=3), msgid=12345, extra=0),
    }
    for counter, frame in cases.items():
        p, got = run_parser(good + frame + good, [len(good) + len(frame) + 3])
        assert [r[3] for r in got] == [9, 9], counter  # both good frames found
        for name in ("crc_errors", "flag_errors", "length_errors", "unknown"):
            assert getattr(p, name) == (1 if name == counter else 0), (counter, name)
        assert p.frame_bytes == 2 * len(good) + (len(frame) if counter == "unknown" else 0)
    # a MAVLink 1 HEARTBEAT of the wrong length is a length error, its bytes skipped
    v1 = bytearray(_v1(True, 2, 0.0).data)
    v1[1] = 8
    p, got = run_parser(bytes(v1) + good, [100])
    assert p.length_errors == 1 and p.mavlink1 == 0 and len(got) == 1
    assert p.skipped_bytes == len(v1) + len(FLUSH)


def test_truncated_and_longer_payloads() -> None:
    full = _aq()
    assert full[1] == 32  # repr_offset_q zeros: pymavlink truncated the extension
    p, got = run_parser(full, [100])
    assert got[0][5] == 32 and list(p.attitude.repr_offset_q) == [0.0] * 4
    assert got[0][6][:8] == (40, 0.5, 0.5, -0.5, 0.5, 0.25, 0.0, 0.125)
    # a longer payload (a newer dialect's extension) is cut to the known fields
    pl = full[10:42] + struct.pack("<4f", 0.5, 0, 0, 0) + b"\x07\x07"
    hdr = bytes([0xFD, len(pl)]) + full[2:10]
    crc = x25crc(hdr[1:] + pl)
    crc.accumulate(bytes([246]))
    p, got = run_parser(hdr + pl + struct.pack("<H", crc.crc), [100])
    assert p.frames == 1 and got[0][5] == 50
    assert got[0][6] == (40, 0.5, 0.5, -0.5, 0.5, 0.25, 0.0, 0.125, 0.5, 0.0, 0.0, 0.0)
    # a one-byte payload (everything else zero) zero-extends
    tx = mav2.MAVLink(None, srcSystem=7, srcComponent=1)
    one = bytes(mav2.MAVLink_command_ack_message(5, 0, 0, 0, 0, 0).pack(tx))
    p, got = run_parser(one, [3])
    assert one[1] == 1 and got == [(77, 7, 1, 0, 0, 1, (5, 0, 0, 0, 0, 0))]
    # after a long frame, a short one leaves no stale bytes from it
    tx2 = mav2.MAVLink(None, srcSystem=7, srcComponent=1)
    big = bytes(mav2.MAVLink_command_ack_message(5, 4, 9, -7, 3, 3).pack(tx2))
    p, got = run_parser(big + one, [100])
    assert got[0][6] == (5, 4, 9, -7, 3, 3) and got[1][6] == (5, 0, 0, 0, 0, 0)


def test_a_stray_magic_byte_after_a_frame_swallows_nothing() -> None:
    """The case the skip rule is for: garbage starting with 0xFD right after a frame, whose
    header claims another message with a long payload that would cover the next frames."""
    good = [_aq(seq=s) for s in range(4)]
    stray = b"\xfd\xf0\x00\x00\x00\x09\x09\x99\x00\x00"  # 'msgid 153, 240 bytes'
    p, got = run_parser(good[0] + stray + good[1] + good[2] + good[3], [1])
    assert [r[3] for r in got] == [0, 1, 2, 3] and p.unknown == 0
    assert p.skipped_bytes == len(stray) + len(FLUSH)


def test_own_and_neighbour_attitudes_by_source_sysid() -> None:
    own = _aq(VEHICLE, t=100)
    tx = mav2.MAVLink(None, srcSystem=3, srcComponent=1)
    nbr = bytes(mav2.MAVLink_attitude_quaternion_message(100, 0.0, 1.0, 0.0, 0.0, 0, 0, 0).pack(tx))
    p = ml.Parser()
    p.feed(nbr + own)
    seen = []
    m = p.poll()
    while m != ml.NONE:
        assert m == ml.MSG_ATTITUDE_QUATERNION
        seen.append((p.sysid, p.attitude.time_boot_ms, list(p.attitude.q)))
        m = p.poll()
    assert seen == [(3, 100, [0.0, 1.0, 0.0, 0.0]), (VEHICLE, 100, [0.5, 0.5, -0.5, 0.5])]


def test_feed_takes_what_fits_and_reset_drops_the_rest() -> None:
    frames = b"".join(_aq(seq=s) for s in range(40))  # 40 x 44 bytes
    cap = ml.MIN_CAPACITY
    per, left = divmod(cap, 44)
    p = ml.Parser(cap)
    assert p.feed(frames) == cap and p.feed(frames, 10) == 0  # full: poll first
    seqs = []
    while p.poll() != ml.NONE:
        seqs.append(p.seq)
    assert seqs == list(range(per)) and p.pending == left
    # the bytes left are moved to the front (no overlap), then the buffer is filled again
    assert p.feed(frames, cap) == cap - left and p.pending == cap
    while p.poll() != ml.NONE:
        seqs.append(p.seq)
    assert seqs == list(range(2 * per))
    p.reset()
    assert p.pending == 0 and p.fed == p.frame_bytes + p.skipped_bytes == 2 * cap - left
    for bad in (ml.MAX_FRAME_LEN, 0, 512.0, True, "512"):
        with pytest.raises(ValueError, match="capacity"):
            ml.Parser(bad)


def test_the_longest_frame_is_skipped_whole_in_the_smallest_buffer() -> None:
    """A signed 255-byte payload of another message (280 bytes) needs the byte after it to be
    skipped whole: the smallest buffer holds both, fed byte by byte."""
    tx = _signer(3, 1)
    enc = bytes(mav2.MAVLink_encapsulated_data_message(7, list(range(1, 254))).pack(tx))
    assert len(enc) == ml.MAX_FRAME_LEN and enc[2] == ml.INCOMPAT_SIGNED
    data = _aq(seq=1) + enc + _aq(seq=2)
    p, got = run_parser(data, [1], ml.MIN_CAPACITY)
    assert [r[3] for r in got] == [1, 2] and (p.unknown, p.signed) == (1, 1)
    assert p.skipped_bytes == len(FLUSH) and p.frame_bytes == len(data)


def test_compaction_of_a_long_partial_frame_overlapping_its_old_place() -> None:
    """A frame still incomplete that is longer than what was consumed before it is moved byte by
    byte (a slice copy of overlapping memory would be undefined)."""
    tx = mav2.MAVLink(None, srcSystem=3, srcComponent=1)
    ftp = bytes(mav2.MAVLink_file_transfer_protocol_message(0, 0, 0, list(range(1, 252))).pack(tx))
    assert len(ftp) == 12 + 254
    data = _aq(seq=1) + ftp + _aq(seq=2)
    p = ml.Parser(300)
    assert p.feed(data) == 300
    assert p.poll() == ml.MSG_ATTITUDE_QUATERNION and p.poll() == ml.NONE
    assert p.pending == 256  # > the 44 bytes consumed: the copy overlaps
    assert p.feed(data, 300) == 300 - 256  # the rest of the long frame, 34 bytes of the next
    assert p.poll() == ml.NONE and p.unknown == 1 and p.pending == 34  # skipped whole
    assert p.feed(data, 344) == 10
    assert p.poll() == ml.MSG_ATTITUDE_QUATERNION and p.seq == 2
    assert p.attitude.time_boot_ms == 40 and list(p.attitude.q) == [0.5, 0.5, -0.5, 0.5]
    assert p.poll() == ml.NONE and p.skipped_bytes == 0 and p.frame_bytes == len(data)


# ====================================================================== allocation, CPython
def _drain_all(p: ml.Parser, frames: list[bytes]) -> int:
    n = 0
    for d in frames:
        p.feed(d)
        m = p.poll()
        while m != ml.NONE:
            n += 1
            m = p.poll()
    return n


def test_parser_and_writer_retain_nothing_on_cpython() -> None:
    rng = random.Random(3)
    frames = [it.data for it in _corpus_items(rng, 400)]
    p = ml.Parser()
    w = ml.Writer(VEHICLE)
    # every counter starts past CPython's small-int cache: one crossing 256 inside the window
    # would show as one more int held (its value, not a leak)
    for name in ("frames", "crc_errors", "length_errors", "flag_errors", "unknown", "mavlink1",
                 "signed", "skipped_bytes", "frame_bytes", "fed"):
        setattr(p, name, 10**6)
    w.frames = 10**6

    def work() -> int:
        for k in range(500):
            w.set_attitude_target(k * 20, VEHICLE, 1, 0.1, -0.2, 0.3)
            w.command_offboard(VEHICLE)
            w.heartbeat()
        return _drain_all(p, frames)

    flt = [tracemalloc.Filter(True, str(FW_DIR / "*"))]
    tracemalloc.start(1)
    try:
        work()  # the same work as measured: the counters and fields end on the same values
        s0 = tracemalloc.take_snapshot().filter_traces(flt)
        tracemalloc.reset_peak()
        base = tracemalloc.get_traced_memory()[0]
        n = work() + work()
        cur, peak = tracemalloc.get_traced_memory()
        s1 = tracemalloc.take_snapshot().filter_traces(flt)
    finally:
        tracemalloc.stop()
    assert n > 400
    # nothing held per frame or per encode: one object kept per frame would be >= 16 B x 800
    # frames, per encode >= 16 B x 3000 encodes. What may show is CPython's freelists: a freed
    # slice, tuple or float is kept for reuse, still attributed to the line that made it, and
    # which line freed the last one before a snapshot depends on what else ran (xdist's order):
    # a few objects, a few hundred bytes
    held = [s for s in s1.compare_to(s0, "lineno") if s.size_diff]
    assert sum(s.size_diff for s in held) <= 1024, held
    # Transient: struct.unpack_from's tuple and its floats, and ints past the small-int cache
    # (counters, time_boot_ms, custom_mode) made before the ones they replace are freed;
    # measured about 1.1 kB on CPython 3.11, the same for one pass as for two.
    assert 0 <= peak - base <= 2048, peak - base
    assert cur >= 0


# ====================================================================== MicroPython
def _corpus_items(rng: random.Random, n: int) -> list[Item]:
    """A seeded mix of everything the property tests draw."""
    items: list[Item] = []
    for _ in range(n):
        r = rng.random()
        sysid = rng.choice([VEHICLE, 3, 4, rng.randint(1, 255)])
        signed = rng.random() < 0.15
        if r < 0.55:
            kind = rng.choice([ml.MSG_HEARTBEAT, ml.MSG_ATTITUDE_QUATERNION, ml.MSG_COMMAND_ACK])
            if kind == ml.MSG_HEARTBEAT:
                vals: list[Any] = [rng.choice([0, 2, 18]), rng.choice([0, 12]), rng.randint(0, 255),
                                   rng.choice([0, 6 << 16, rng.randint(0, 2**32 - 1)]), 4, 3]
            elif kind == ml.MSG_COMMAND_ACK:
                vals = [rng.choice([176, 400, 0]), rng.choice([0, 4]), 0,
                        rng.choice([0, -5, 2**31 - 1]), rng.choice([0, VEHICLE]), 0]
            else:
                q = [rng.uniform(-1, 1) for _ in range(4)]
                rates = [0.0] * 3 if rng.random() < 0.5 else [rng.gauss(0, 1) for _ in range(3)]
                ro = [0.0] * 4 if rng.random() < 0.8 else [rng.gauss(0, 1) for _ in range(4)]
                vals = [rng.randint(0, 2**32 - 1), q, rates, ro]
            items.append(_known(kind, sysid, rng.randint(1, 255), rng.randint(0, 255), signed, vals))
        elif r < 0.75:
            items.append(_other(rng.randint(0, 100), sysid, rng.randint(0, 255), signed,
                                rng.uniform(-2, 2)))
        elif r < 0.85:
            items.append(_v1(rng.random() < 0.5, sysid, rng.uniform(-2, 2)))
        else:
            g = bytes(rng.choice([0xFD, 0xFE, 0, rng.randint(0, 255)]) for _ in range(rng.randint(1, 30)))
            items.append(Item("garbage", bytes([g[0] & 0x7F]) + g[1:]))
    return items


# Runs under micropython and CPython alike: parses the corpus stream in the given chunks and
# prints one line per frame (header and fields; floats as little-endian double hex), then the
# counters; then encodes the writer calls and prints each frame's hex.
_DRIVER = r'''
import sys
import json
import struct
import binascii

sys.path.insert(0, sys.argv[1])
from firmware_model.mavlite import Parser, Writer, NONE, MSG_HEARTBEAT, MSG_COMMAND_ACK


def hx(v):
    return binascii.hexlify(struct.pack("<d", v)).decode()


fh = open(sys.argv[2])
spec = json.loads(fh.read())
fh.close()
data = binascii.unhexlify(spec["stream"])
chunks = spec["chunks"]
p = Parser(spec["capacity"])
pos = 0
k = 0
while pos < len(data):
    n = chunks[k % len(chunks)]
    k += 1
    chunk = data[pos:pos + n]
    pos += len(chunk)
    off = 0
    while off < len(chunk):
        off += p.feed(chunk, off)
        m = p.poll()
        while m != NONE:
            head = "%d %d %d %d %d %d " % (m, p.sysid, p.compid, p.seq, p.incompat_flags, p.payload_len)
            if m == MSG_HEARTBEAT:
                h = p.heartbeat
                print(head + "%d %d %d %d %d %d" % (h.type, h.autopilot, h.base_mode, h.custom_mode,
                                                    h.system_status, h.mavlink_version))
            elif m == MSG_COMMAND_ACK:
                a = p.ack
                print(head + "%d %d %d %d %d %d" % (a.command, a.result, a.progress, a.result_param2,
                                                    a.target_system, a.target_component))
            else:
                a = p.attitude
                print(head + str(a.time_boot_ms) + " " + "".join(hx(v) for v in a.q)
                      + "".join(hx(v) for v in a.rates) + "".join(hx(v) for v in a.repr_offset_q))
            m = p.poll()
print(json.dumps([p.frames, p.crc_errors, p.length_errors, p.flag_errors, p.unknown, p.mavlink1,
                  p.signed, p.skipped_bytes, p.frame_bytes, p.fed, p.pending]))
w = Writer(spec["sysid"])
for c in spec["writes"]:
    if c[0] == "sat":
        n = w.set_attitude_target(c[1], c[2], c[3], c[4], c[5], c[6])
    elif c[0] == "long":
        n = w.command_long(c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8], c[9], c[10], c[11])
    elif c[0] == "offboard":
        n = w.command_offboard(c[1])
    elif c[0] == "arm":
        n = w.command_arm(c[1], 1, c[2])
    else:
        n = w.heartbeat()
    print(binascii.hexlify(w.buf[:n]).decode())
'''


def _writes(rng: random.Random, n: int) -> list[list[Any]]:
    out: list[list[Any]] = []
    for k in range(n):
        r = rng.random()
        if r < 0.5:
            out.append(["sat", 20 * k, VEHICLE, 1, rng.gauss(0, 1), rng.gauss(0, 1),
                        rng.choice([0.0, -0.0, rng.gauss(0, 1), 1e-40])])
        elif r < 0.7:
            out.append(["long", VEHICLE, 1, rng.randint(0, 65535), rng.choice([0, 1]),
                        *[rng.choice([0.0, rng.uniform(-1e3, 1e3)]) for _ in range(7)]])
        else:
            out.append([rng.choice(["offboard", "arm", "hb"]), VEHICLE, rng.choice([True, False])])
    return out


def _pymavlink_writes(writes: list[list[Any]], sysid: int) -> list[str]:
    tx = mav2.MAVLink(None, srcSystem=sysid, srcComponent=191)
    out = []
    for c in writes:
        if c[0] == "sat":
            msg = mav2.MAVLink_set_attitude_target_message(c[1], c[2], c[3], 192, [1, 0, 0, 0], *c[4:7], 0)
        elif c[0] == "long":
            msg = mav2.MAVLink_command_long_message(*c[1:])
        elif c[0] == "offboard":
            msg = mav2.MAVLink_command_long_message(c[1], 1, 176, 0, 1, 6, 0, 0, 0, 0, 0)
        elif c[0] == "arm":
            msg = mav2.MAVLink_command_long_message(c[1], 1, 400, 0, 1 if c[2] else 0, 0, 0, 0, 0, 0, 0)
        else:
            msg = mav2.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3)
        out.append(bytes(msg.pack(tx)).hex())
        tx.seq = (tx.seq + 1) % 256
    return out


@pytest.mark.skipif(MICROPYTHON is None, reason=_NEED_UPY)
def test_micropython_decodes_and_encodes_the_corpus_like_cpython(tmp_path: Path) -> None:
    rng = random.Random(2024)
    items = _corpus_items(rng, 600)
    stream = b"".join(it.data for it in items) + FLUSH
    writes = _writes(rng, 200)
    spec = {"stream": stream.hex(), "chunks": [1, 3, 64, 200, 17, 4096, 9], "capacity": 300,
            "sysid": VEHICLE, "writes": writes}
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    driver = tmp_path / "driver.py"
    driver.write_text(_DRIVER)
    outs = []
    for exe in (str(MICROPYTHON), sys.executable):
        r = subprocess.run([exe, str(driver), str(REPO), str(tmp_path / "spec.json")], capture_output=True,
                           text=True, timeout=300, check=False, cwd=tmp_path)
        assert r.returncode == 0, (r.stdout + r.stderr)[-2000:]
        outs.append(r.stdout)
    upy, cpy = outs
    assert upy == cpy  # the same frames, fields (bit for bit), counters and encoded bytes
    lines = cpy.splitlines()
    counters = json.loads(lines[-len(writes) - 1])
    e = model(items)  # the stream ends in the flush, as the model assumes
    assert lines[:-len(writes) - 1] == [_line(w) for w in e.records]
    assert counters[0] == e.frames > 250
    assert counters[4:10] == [e.unknown, e.mavlink1, e.signed, e.skipped_bytes, e.frame_bytes,
                              len(stream)]
    assert 0 < sum(counters[1:4]) <= e.magic_in_skipped and counters[10] == 0
    assert e.unknown > 50 and e.mavlink1 > 20 and e.signed > 50
    assert lines[-len(writes):] == _pymavlink_writes(writes, VEHICLE)


def _line(rec: tuple[Any, ...]) -> str:
    """A model record as the driver prints a decoded frame."""
    head = " ".join(str(int(v)) for v in rec[:6]) + " "
    f = rec[6]
    if rec[0] == ml.MSG_ATTITUDE_QUATERNION:
        return head + str(f[0]) + " " + "".join(struct.pack("<d", v).hex() for v in f[1:])
    return head + " ".join(str(v) for v in f)


# Under micropython: bytes allocated per frame (gc.mem_alloc with the collector off, the
# harness's own allocation subtracted) and microseconds per frame, for each message decoded and
# encoded; printed as one JSON line.
_BENCH = r'''
import sys
import gc
import json
import time
import binascii

sys.path.insert(0, sys.argv[1])
from firmware_model.mavlite import Parser, Writer, NONE

fh = open(sys.argv[2])
fr = json.loads(fh.read())
fh.close()
N = 200


def drain(p, d):
    p.feed(d)
    m = p.poll()
    while m != NONE:
        m = p.poll()


def sat(w, d):
    w.set_attitude_target(123456, 2, 1, 0.1, -0.2, 0.3)


def cmd(w, d):
    w.command_offboard(2)


def hb(w, d):
    w.heartbeat()


def null(o, d):
    pass


def run(f, o, d, n):
    for i in range(n):
        f(o, d)


def measure(f, o, d):
    run(f, o, d, 20)
    run(null, o, d, 20)
    gc.collect()
    gc.disable()
    a0 = gc.mem_alloc()
    run(null, o, d, N)
    a1 = gc.mem_alloc()
    run(f, o, d, N)
    a2 = gc.mem_alloc()
    gc.enable()
    best = 1e9
    for r in range(5):
        t0 = time.ticks_us()
        run(f, o, d, N)
        best = min(best, time.ticks_diff(time.ticks_us(), t0) / N)
    return [(a2 - a1 - (a1 - a0)) / N, best]


out = {}
for k in fr:
    p = Parser()
    out[k] = measure(drain, p, binascii.unhexlify(fr[k])) + [p.frames]
w = Writer(2)
out["encode SET_ATTITUDE_TARGET"] = measure(sat, w, None)
out["encode COMMAND_LONG"] = measure(cmd, w, None)
out["encode HEARTBEAT"] = measure(hb, w, None)
print(json.dumps(out))
'''


def _bench_frames() -> dict[str, str]:
    veh = mav2.MAVLink(None, srcSystem=VEHICLE, srcComponent=1)
    nbr = mav2.MAVLink(None, srcSystem=3, srcComponent=1)
    return {
        "ATTITUDE_QUATERNION own": veh.attitude_quaternion_encode(
            123456, 0.9, 0.1, -0.2, 0.3, 0.01, 0.02, 0.03).pack(veh).hex(),
        "ATTITUDE_QUATERNION relayed": nbr.attitude_quaternion_encode(
            123456, 0.9, 0.1, -0.2, 0.3, 0.0, 0.0, 0.0).pack(nbr).hex(),
        "HEARTBEAT": veh.heartbeat_encode(2, 12, 157, 6 << 16, 4, 3).pack(veh).hex(),
        "COMMAND_ACK": veh.command_ack_encode(176, 0).pack(veh).hex(),
    }


@pytest.mark.skipif(MICROPYTHON is None, reason=_NEED_UPY)
def test_micropython_allocations_per_frame(tmp_path: Path) -> None:
    frames = _bench_frames()
    driver = tmp_path / "bench.py"
    driver.write_text(_BENCH)
    (tmp_path / "frames.json").write_text(json.dumps(frames))
    r = subprocess.run([str(MICROPYTHON), str(driver), str(REPO), str(tmp_path / "frames.json")],
                       capture_output=True, text=True, timeout=300, check=False, cwd=tmp_path)
    assert r.returncode == 0, (r.stdout + r.stderr)[-2000:]
    out = json.loads(r.stdout)
    for name, row in out.items():
        print(f"micropython {name}: {row[0]:.0f} B/frame, {row[1]:.1f} us/frame")
    for name in frames:
        assert out[name][2] == 20 + 200 + 5 * 200, name  # every frame was decoded
    # Measured on the unix port (64-bit, 32-byte heap blocks): 0 B for HEARTBEAT, COMMAND_ACK
    # and every encode; 320 B for ATTITUDE_QUATERNION: struct.unpack_from's 8-tuple (96 B) and
    # its 7 boxed floats (32 B each), which the caller's floats cost anyway in this object model.
    for name in ("HEARTBEAT", "COMMAND_ACK", "encode SET_ATTITUDE_TARGET", "encode COMMAND_LONG",
                 "encode HEARTBEAT"):
        assert out[name][0] == 0, (name, out[name])
    for name in ("ATTITUDE_QUATERNION own", "ATTITUDE_QUATERNION relayed"):
        assert 0 < out[name][0] <= 320, (name, out[name])


def test_cpython_cost_per_frame() -> None:
    """Not a bound (the machine is shared): prints the cost, as docs/firmware.md quotes it."""
    import time

    frames = {k: bytes.fromhex(v) for k, v in _bench_frames().items()}
    for name, d in frames.items():
        p = ml.Parser()
        best = 1e9
        for _ in range(5):
            t0 = time.perf_counter()
            for _ in range(2000):
                p.feed(d)
                while p.poll() != ml.NONE:
                    pass
            best = min(best, (time.perf_counter() - t0) / 2000)
        assert p.frames == 10000
        print(f"cpython {name}: {best * 1e6:.1f} us/frame")
    w = ml.Writer(VEHICLE)
    calls: dict[str, Callable[[int], int]] = {
        "SET_ATTITUDE_TARGET": lambda k: w.set_attitude_target(k, VEHICLE, 1, 0.1, -0.2, 0.3),
        "COMMAND_LONG": lambda k: w.command_offboard(VEHICLE),
        "HEARTBEAT": lambda k: w.heartbeat(),
    }
    for name, call in calls.items():
        best = 1e9
        for _ in range(5):
            t0 = time.perf_counter()
            for k in range(2000):
                call(k)
            best = min(best, (time.perf_counter() - t0) / 2000)
        print(f"cpython encode {name}: {best * 1e6:.1f} us/frame")
    assert w.frames == 3 * 5 * 2000


def test_the_docs_example_prints_what_the_page_says(tmp_path: Path) -> None:
    """docs/firmware.md's codec example (tests/test_docs.py runs it under MicroPython too)."""
    import re

    text = (REPO / "docs" / "firmware.md").read_text()
    m = re.search(r"```python\n(\"\"\"An onboard computer's side.*?)```.*?```text\n(.*?)```", text, re.S)
    assert m is not None
    (tmp_path / "ex.py").write_text(m.group(1))
    r = subprocess.run([sys.executable, str(tmp_path / "ex.py")], capture_output=True, text=True,
                       timeout=60, check=False, cwd=tmp_path, env={"PYTHONPATH": str(REPO)})
    assert r.returncode == 0, r.stderr
    assert r.stdout == m.group(2)

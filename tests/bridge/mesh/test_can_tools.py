"""The CAN mesh in the CAN tools: the shipped DBC file is what the codec's constants write, and
``cantools`` decodes the frames a :class:`CanBus` sends on python-can's virtual bus to the values
the project's decoder gives; :class:`CanRecorder` logs them with python-can's loggers and a log
replayed with ``can.LogReader``/``can.MessageSync`` gives a bus the same states."""

from __future__ import annotations

import math
import random
import struct
import time
import uuid
from pathlib import Path
from typing import Any

import can
import cantools
import pytest

from bridge.mesh.base import INT16, RANGE
from bridge.mesh.can_bus import (
    KIND_HEARTBEAT,
    KIND_STATE,
    STATE,
    CanBus,
    CanConfig,
    can_id,
    open_can,
)
from bridge.mesh.can_tools import DBC_PATH, FRAME_ID_MASK, CanRecorder, dbc_text


def _db(text: str | None = None) -> cantools.database.can.Database:
    if text is None:
        db = cantools.database.load_file(str(DBC_PATH), frame_id_mask=FRAME_ID_MASK)
    else:
        db = cantools.database.load_string(text, database_format="dbc")
    assert isinstance(db, cantools.database.can.Database)
    return db


def test_shipped_dbc_is_what_the_codec_writes() -> None:
    assert DBC_PATH.read_text() == dbc_text(), "regenerate: DBC_PATH.write_text(dbc_text())"
    db = _db()
    st = db.get_message_by_name("FTA_STATE")
    assert st.frame_id == can_id(KIND_STATE, 0, 0) == 0x1FA00000 and st.is_extended_frame
    assert st.length == STATE.size == 8
    xs = [st.get_signal_by_name(f"X{k}") for k in range(3)]
    assert [(s.start, s.length, s.is_signed, s.byte_order) for s in xs] == [
        (16 * k, 16, True, "little_endian") for k in range(3)]
    assert all(s.scale == INT16.step == math.pi / 32767 and s.offset == 0 and s.unit == "rad"
               for s in xs)
    hb = db.get_message_by_name("FTA_HEARTBEAT")
    assert hb.frame_id == can_id(KIND_HEARTBEAT, 0, 0) and hb.is_extended_frame and hb.length == 2
    # per-agent messages for exact-id tools
    per = _db(dbc_text(fleet_id=3, agents=[2, 0]))
    assert sorted(m.name for m in per.messages) == [
        "FTA_HEARTBEAT_0", "FTA_HEARTBEAT_2", "FTA_STATE_0", "FTA_STATE_2"]
    assert per.get_message_by_name("FTA_STATE_2").frame_id == can_id(KIND_STATE, 3, 2)
    with pytest.raises(ValueError, match="fleet_id = 256"):
        dbc_text(fleet_id=256)


def _decode(db: cantools.database.can.Database, frame_id: int, data: bytes,
            choices: bool = False) -> dict[str, Any]:
    """cantools' decoding of one frame, its message looked up by the (masked) id."""
    d = db.get_message_by_frame_id(frame_id).decode(data, decode_choices=choices)
    assert isinstance(d, dict)
    return d


def _states(rng: random.Random, n: int) -> list[tuple[float, float, float]]:
    full = 32767 * INT16.step
    edge: list[tuple[float, float, float]] = [
        (0.0, 0.0, 0.0), (-0.0, 0.0, -0.0),
        (math.pi - 1e-12, 0.0, 0.0), (0.0, -(math.pi - 1e-12), 0.0), (0.0, 0.0, full * 0.999999),
        (INT16.step / 2, -INT16.step / 2, 1.5 * INT16.step),  # ties to even
        (2.0, 2.0, 1.0),  # |x| = 3 < pi: saturation never moves it
        (1.8137993642, 1.8137993642, 1.8137993642),  # |x| just under pi: the encoder's pull-in
    ]
    out = list(edge)
    while len(out) < n:
        v = [rng.uniform(-math.pi, math.pi) for _ in range(3)]
        if math.sqrt(sum(c * c for c in v)) < math.pi:
            out.append((v[0], v[1], v[2]))
    return out


def test_cantools_decodes_the_buses_frames_as_the_project_does() -> None:
    """Frames sent by a CanBus (fleet 5, agents 0..3) on the virtual bus: a raw listener's
    copies decoded by cantools equal the project's decoding (``INT16.decode`` of the counts,
    bit for bit), and the receiving CanBus's states; tick and tail fields too."""
    rng = random.Random(16)
    ch = "t" + uuid.uuid4().hex
    db = _db()
    cfg = CanConfig(channel=ch, fleet_id=5)
    xs = _states(rng, 64)
    with CanBus(cfg) as tx, CanBus(cfg) as rx:
        spy = open_can("virtual", ch)
        try:
            senders = (0, 1, 2, 255)
            for s in senders:
                tx.attach(s, [])
            rx.attach(7, list(senders))
            sent: list[tuple[int, int, tuple[float, float, float]]] = []
            got: list[tuple[int, int, tuple[float, float, float]]] = []
            for t, x in enumerate(xs):
                s = senders[t % len(senders)]
                tx.publish(s, 5 * t, x)  # ticks wrap past 255
                sent.append((s, 5 * t, x))
                for _ in range(1000):
                    new = [(m.sender, m.tick, m.x) for m in rx.poll(7)]
                    got += new
                    if new:
                        break
                    time.sleep(0.001)
            frames = []
            while (f := spy.recv(timeout=0.5)) is not None:
                if f.dlc == 8:
                    frames.append(f)
                if len(frames) == len(xs):
                    break
        finally:
            spy.shutdown()
    assert len(frames) == len(xs) and len(got) == len(xs)
    for f, (s, tick, x), (gs, gt, gx) in zip(frames, sent, got, strict=True):
        c0, c1, c2, tick_lo, tail = STATE.unpack(bytes(f.data))
        ours = INT16.decode((c0, c1, c2))
        msg = db.get_message_by_frame_id(f.arbitration_id)
        assert msg.name == "FTA_STATE" and f.is_extended_id
        d = _decode(db, f.arbitration_id, bytes(f.data))
        assert (d["X0"], d["X1"], d["X2"]) == ours == gx == INT16.roundtrip(x)
        assert (f.arbitration_id >> 8) & 0xFF == 5 and f.arbitration_id & 0xFF == s == gs
        assert d["TICK"] == tick_lo == tick & 0xFF and gt == tick
        assert d["TRANSFER_ID"] == tail & 0x1F and (d["START_OF_TRANSFER"], d["END_OF_TRANSFER"],
                                                    d["TOGGLE"]) == (1, 1, 0)
    counts = [c for f in frames for c in struct.unpack("<hhh", bytes(f.data)[:6])]
    # saturation: 32767 counts would decode to |x| = pi, so the encoder's full scale is 32766
    assert max(counts) == 32766 and min(counts) == -32766 and 0 in counts
    # raw edge frames: +-full scale and the count the encoder never emits
    for c in (32767, -32767, -32768, 0, 1, -1):
        data = STATE.pack(c, -c if c != -32768 else 0, 0, 9, 0xC0)
        d = _decode(db, can_id(KIND_STATE, 9, 200), data)
        assert (d["X0"], d["X1"]) == INT16.decode((c, -c if c != -32768 else 0, 0))[:2]
    assert _decode(db, can_id(KIND_HEARTBEAT, 1, 3), bytes([0, 0xC4]), True)["STATUS"] == "leaving"


def test_a_recorded_log_replays_to_the_same_states(tmp_path: Path) -> None:
    """A CanRecorder on the channel writes each format; can.LogReader + MessageSync replay it
    into another virtual channel, where a CanBus receives the states the sender sent, in order.
    .asc and .blf number channels by the digits ending the name (``x3`` -> 3); a name whose digits
    do not fit .blf's 16 bits is written as the writer's default channel."""
    rng = random.Random(7)
    xs = _states(rng, 24)
    for suffix, tail, number in [(s, t, n) for s in (".asc", ".blf", ".log")
                                 for t, n in (("x3", 3), ("70000", 0))]:
        ch = "t" + uuid.uuid4().hex + tail
        path = tmp_path / f"mesh{tail}{suffix}"
        with CanRecorder(ch, path) as rec, CanBus(CanConfig(channel=ch)) as tx:
            tx.attach(0, [])
            tx.attach(1, [])
            for t, x in enumerate(xs):
                tx.publish(t % 2, t // 2, x)
        assert rec.states == len(xs) and rec.frames >= len(xs) + 4  # + alive/leaving heartbeats
        logged = list(can.LogReader(str(path)))
        assert len(logged) == rec.frames
        assert {m.channel for m in logged} == ({ch} if suffix == ".log" else {number})
        replay = "t" + uuid.uuid4().hex
        with CanBus(CanConfig(channel=replay)) as rx:
            rx.attach(9, [0, 1])
            src = open_can("virtual", replay)
            heard: list[tuple[int, int, tuple[float, float, float]]] = []
            try:
                for m in can.MessageSync(logged, timestamps=False):
                    src.send(m)
                    heard += [(s.sender, s.tick, s.x) for s in rx.poll(9)]
            finally:
                src.shutdown()
        want = [(t % 2, t // 2, INT16.roundtrip(x)) for t, x in enumerate(xs)]
        assert heard == want, suffix
        assert rx.counters.get(RANGE, 0) == 0

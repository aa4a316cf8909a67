"""The serial line of an external controller (bridge.serial_line): the framer's
resynchronisation, the pty wire's pacing, counters and garbage, the line meter's overruns, the
relay, and device specs."""

from __future__ import annotations

import os
import random
import threading
import time
import tty
from collections.abc import Iterator

import pytest
from pymavlink.dialects.v20 import common as mav2

from bridge.mavlink.codec import encode_attitude_quaternion, encode_set_attitude_target
from bridge.net import Endpoint, UdpLink
from bridge.serial_line import (
    DEFAULT_BAUD,
    DeviceSpec,
    LineMeter,
    MavlinkFramer,
    PtyWire,
    SerialConfigError,
    SerialLineError,
    SerialRelay,
    check_baud,
)
from tests.helpers import free_udp_port, until


def _frames(seed: int, count: int) -> list[bytes]:
    """``count`` MAVLink frames of several messages (v2, one signed, one v1), seeded."""
    rng = random.Random(seed)
    mav = mav2.MAVLink(None, srcSystem=2, srcComponent=1)
    mav1 = mav2.MAVLink(None, srcSystem=3, srcComponent=1)
    mav1.WIRE_PROTOCOL_VERSION = "1.0"
    out: list[bytes] = []
    for k in range(count):
        kind = k % 5
        if kind == 0:
            out.append(encode_attitude_quaternion(k & 255, 2, 1, 10 * k, 1.0, rng.random(), 0.0,
                                                  0.0, 0.1, 0.2, rng.random()))
        elif kind == 1:
            out.append(encode_set_attitude_target(k & 255, 2, 191, 10 * k, 2, 1, 192,
                                                  (1.0, 0.0, 0.0, 0.0), rng.random(), 0.0, 0.0,
                                                  0.0))
        elif kind == 2:
            out.append(mav2.MAVLink_statustext_message(6, b"line %d" % k).pack(mav))
        elif kind == 3:
            out.append(mav2.MAVLink_param_value_message(b"FTA_GAIN", rng.random(), 9, 40, k)
                       .pack(mav))
        else:
            out.append(mav2.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(mav1))
    return out


def _corrupted(frames: list[bytes], hits: list[tuple[int, bytes]]) -> set[int]:
    """Indices of the frames that an insertion (``(offset in the stream, bytes)``) strictly
    inside them corrupted. One exception: a lone burst right after the frame's magic byte that
    ends with that magic byte leaves the frame whole right after it (the framer finds it)."""
    out = set()
    for k, (a, b) in enumerate(_spans(frames)):
        inside = [(off, junk) for off, junk in hits if a < off < b]
        if inside and not (len(inside) == 1 and inside[0][0] == a + 1
                           and inside[0][1][-1] == frames[k][0]):
            out.add(k)
    return out


def _spans(frames: list[bytes]) -> list[tuple[int, int]]:
    out, pos = [], 0
    for f in frames:
        out.append((pos, pos + len(f)))
        pos += len(f)
    return out


def test_the_framer_resynchronises_after_seeded_garbage_and_loses_no_intact_frame() -> None:
    """Garbage bursts (seeded) inserted at random places in a stream of 400 frames, fed in
    random chunks: every frame no burst fell inside comes out whole and in order; the frames a
    burst split are dropped; every byte is accounted for."""
    frames = _frames(1, 400)
    stream = b"".join(frames)
    rng = random.Random(7)
    hits = sorted((rng.randrange(len(stream) + 1),
                   bytes(rng.choice((0xFD, 0xFE, rng.randrange(256)))
                         for _ in range(rng.randint(1, 12)))) for _ in range(120))
    noisy = bytearray()
    prev = 0
    for off, junk in hits:
        noisy += stream[prev:off] + junk
        prev = off
    noisy += stream[prev:] + bytes(300)  # zeros after: any open candidate is decided
    framer = MavlinkFramer()
    got: list[bytes] = []
    pos = 0
    while pos < len(noisy):
        n = rng.randint(1, 200)
        got += framer.feed(noisy[pos:pos + n])
        pos += n
    bad = _corrupted(frames, hits)
    assert 0 < len(bad) < 120
    assert got == [f for k, f in enumerate(frames) if k not in bad]
    assert framer.frames == len(got)
    assert framer.frame_bytes + framer.garbage_bytes + framer.pending == len(noisy)
    injected = sum(len(junk) for _, junk in hits)
    # the garbage skipped: the bursts, the split frames, the zeros, nothing of an intact frame
    assert framer.garbage_bytes + framer.pending == injected + 300 + sum(
        len(frames[k]) for k in bad)
    assert framer.crc_errors > 0


def _raw(path: str) -> int:
    fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
    tty.setraw(fd)
    return fd


class _Reader:
    """Reads an fd in a thread, timestamping every read (monotonic s, bytes)."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.events: list[tuple[float, bytes]] = []
        self.stop = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def _run(self) -> None:
        import select

        while not self.stop.is_set():
            r, _, _ = select.select([self.fd], [], [], 0.02)
            if r:
                try:
                    data = os.read(self.fd, 65536)
                except OSError:
                    return
                self.events.append((time.monotonic(), data))

    @property
    def data(self) -> bytes:
        return b"".join(d for _, d in self.events)

    def close(self) -> None:
        self.stop.set()
        self.th.join(timeout=5)


@pytest.fixture
def wire_ends() -> Iterator[tuple[PtyWire, int, int]]:
    """A 115200-baud wire and both slaves opened raw (the host's end, the board's end)."""
    w = PtyWire(115200).start()
    a, b = _raw(w.bridge_path), _raw(w.controller_path)
    try:
        yield w, a, b
    finally:
        os.close(a)
        os.close(b)
        w.stop()


def test_the_wire_carries_the_byte_rate_of_its_baud_each_way(
        wire_ends: tuple[PtyWire, int, int]) -> None:
    """5760 bytes written at once each way arrive at 115200 / 10 = 11520 bytes/s (within 5 %,
    measured on the reads' timestamps), not faster; the counters and the backlog say so."""
    w, a, b = wire_ends
    rate = 115200 / 10
    n = 5760
    at_b, at_a = _Reader(b), _Reader(a)
    try:
        t0 = time.monotonic()
        os.write(a, bytes(range(256)) * (n // 256) + bytes(n % 256))
        os.write(b, bytes(n))
        until(lambda: len(at_b.data) == n and len(at_a.data) == n, timeout=10,
              what="both ways delivered")
    finally:
        at_b.close()
        at_a.close()
    assert at_b.data == bytes(range(256)) * (n // 256) + bytes(n % 256)
    for r in (at_b, at_a):
        (t1, first), (t2, _) = r.events[0], r.events[-1]
        measured = (n - len(first)) / (t2 - t1)
        assert abs(measured / rate - 1.0) < 0.05, (measured, rate)
        assert t2 - t0 >= (n - 64) / rate  # never faster than the line
    st = w.stats()
    for way in ("down", "up"):
        assert st[way]["bytes_in"] == st[way]["bytes_out"] == n
        assert st[way]["backlog_max_bytes"] > n // 2  # written at once: queued on the line
        assert st[way]["garbage_injected"] == 0 and st[way]["dropped"] == 0
    assert st["baud"] == 115200 and st["bytes_per_s"] == rate


def test_the_wire_injects_seeded_garbage_both_ways_and_only_hit_frames_are_lost() -> None:
    """Garbage injected both ways (probability 0.5 per chunk, seeded): a framer on each far
    end finds every frame the garbage did not fall inside, and the injections are counted."""
    frames = _frames(3, 60)
    w = PtyWire(921600, garbage=(0.5, 0.5), seed=11).start()
    a, b = _raw(w.bridge_path), _raw(w.controller_path)
    at_b, at_a = _Reader(b), _Reader(a)
    try:
        total = 0
        for f in frames:  # one chunk each (mostly): each gets its own draw
            os.write(a, f)
            os.write(b, f)
            total += len(f)
            until(lambda n=total: w.down.bytes_in == w.up.bytes_in == n, what="the wire's reads")
        until(lambda: len(at_b.data) == total + w.down.injected
              and len(at_a.data) == total + w.up.injected, timeout=10, what="both ways")
        os.write(a, bytes(300))
        os.write(b, bytes(300))
        until(lambda: len(at_b.data) == total + 300 + w.down.injected
              and len(at_a.data) == total + 300 + w.up.injected, timeout=10)
    finally:
        at_b.close()
        at_a.close()
        os.close(a)
        os.close(b)
        w.stop()
    for way, reader in ((w.down, at_b), (w.up, at_a)):
        assert way.injected > 0 and len(way.injections) > 5
        bad = _corrupted(frames, way.injections)
        got = MavlinkFramer().feed(reader.data)
        assert got == [f for k, f in enumerate(frames) if k not in bad]
        assert way.framer.frames == len(got)
        assert way.framer.garbage_bytes >= way.injected
    st = w.stats()
    assert st["down"]["garbage_injected"] == w.down.injected > 0
    # seeded: the same seed, the same injections
    w2 = PtyWire(921600, garbage=(0.5, 0.5), seed=11)
    try:
        out = [w2._inject(w2.down, bytes(50)) for _ in range(20)]
        w3 = PtyWire(921600, garbage=(0.5, 0.5), seed=11)
        try:
            assert out == [w3._inject(w3.down, bytes(50)) for _ in range(20)]
        finally:
            w3.stop()
    finally:
        w2.stop()


def _tick_stream(ticks: int, sysid: int, neighbours: list[int]) -> list[bytes]:
    """Per tick: the relayed neighbours' ATTITUDE_QUATERNION, then the vehicle's own."""
    out = []
    for k in range(ticks):
        frames = [encode_attitude_quaternion(k & 255, j, 1, 10 * k, 0.9, 0.1, 0.2, 0.3, 0.0,
                                             0.0, 0.0) for j in neighbours]
        frames.append(encode_attitude_quaternion(k & 255, sysid, 1, 10 * k, 0.9, 0.1, 0.2, 0.3,
                                                 0.1, 0.2, 0.3))
        out.append(b"".join(frames))
    return out


def test_the_meter_shows_a_stream_the_line_cannot_carry_as_overruns() -> None:
    """Three neighbours' relayed states and the own sample per 10 ms tick, answered with one
    SET_ATTITUDE_TARGET: at 9600 baud (9.6 bytes per tick) every tick overruns; at 921600 none."""
    stream = _tick_stream(50, 2, [1, 3, 4])
    per_tick = len(stream[1])
    answer = len(encode_set_attitude_target(0, 2, 191, 0, 2, 1, 192, (1.0, 0.0, 0.0, 0.0),
                                            0.1, 0.2, 0.3, 0.0))
    for baud, over in ((9600, True), (DEFAULT_BAUD, False)):
        m = LineMeter(baud, 0.01, 2)
        for chunk in stream:
            m.down(chunk)
            m.up(answer)
        st = m.stats()
        cap = baud / 10 * 0.01
        assert st["capacity_bytes_per_tick"] == cap and st["ticks"] == 49
        assert st["down"]["bytes"] == per_tick * 50 and st["up"]["bytes"] == answer * 50
        assert st["down"]["utilisation_max"] == pytest.approx(per_tick / cap)
        assert st["down"]["utilisation_mean"] == pytest.approx(per_tick / cap)
        assert st["up"]["utilisation_max"] == pytest.approx(answer / cap)
        assert st["tick0_bytes"] == {"down": per_tick, "up": answer}
        if over:
            assert st["down"]["utilisation_max"] > 10 and st["down"]["overruns"] == 49
            assert st["up"]["overruns"] == 49 and st["overruns_any"] == 49
        else:
            assert st["down"]["utilisation_max"] < 0.2 and st["overruns_any"] == 0


def test_the_relay_carries_datagrams_onto_the_line_and_frames_back_one_per_datagram() -> None:
    """Vehicle datagrams go through the relay and a 921600 wire to the board's end; what the
    board writes back (with garbage between frames) reaches the vehicle one frame per
    datagram, the garbage counted."""
    w = PtyWire(921600).start()
    veh_port, ctl_port = free_udp_port(), free_udp_port()
    vehicle = UdpLink(Endpoint("127.0.0.1", veh_port), Endpoint("127.0.0.1", ctl_port))
    relay = SerialRelay(DeviceSpec(w.bridge_path), Endpoint("127.0.0.1", ctl_port),
                        Endpoint("127.0.0.1", veh_port), label="agent 1").start()
    board = _raw(w.controller_path)
    at_board = _Reader(board)
    try:
        down = _tick_stream(5, 2, [1, 3])
        for d in down:
            vehicle.send(d)
        until(lambda: len(at_board.data) == sum(map(len, down)), what="the board's bytes")
        assert at_board.data == b"".join(down)
        answers = [encode_set_attitude_target(k, 2, 191, 10 * k, 2, 1, 192, (1.0, 0.0, 0.0, 0.0),
                                              0.1 * k, 0.0, 0.0, 0.0) for k in range(5)]
        os.write(board, b"\x00\xfd\x07junk" + b"".join(answers[:2]) + b"\xfe\x01" +
                 b"".join(answers[2:]))
        got: list[bytes] = []
        until(lambda: got.extend(vehicle.recv_all()) or len(got) >= 5, what="5 datagrams")
        assert got == answers
    finally:
        at_board.close()
        relay.stop()
        os.close(board)
        w.stop()
        vehicle.close()
    st = relay.stats()
    assert st["datagrams_from_vehicle"] == 5 and st["bytes_to_device"] == sum(map(len, down))
    assert st["frames_to_vehicle"] == 5 and st["garbage_bytes_from_device"] == 9
    assert st["error"] is None and st["device"] == w.bridge_path


def test_a_device_that_cannot_be_opened_names_the_relay_and_the_device() -> None:
    relay = SerialRelay(DeviceSpec("/nonexistent/ttyACM9", 115200),
                        Endpoint("127.0.0.1", free_udp_port()),
                        Endpoint("127.0.0.1", free_udp_port()), label="agent 1")
    with pytest.raises(SerialLineError, match=r"^agent 1: cannot open serial device "
                       r"/nonexistent/ttyACM9 at 115200 baud: .*No such file"):
        relay.start()
    relay.stop()


def test_device_specs_and_bauds() -> None:
    assert DeviceSpec.parse("/dev/ttyACM0") == DeviceSpec("/dev/ttyACM0", 921600)
    assert DeviceSpec.parse("/dev/ttyACM0:57600") == DeviceSpec("/dev/ttyACM0", 57600)
    assert DeviceSpec.parse(" /dev/ttyUSB1 ", default_baud=115200).baud == 115200
    assert DeviceSpec.parse("/dev/serial/by-id/usb-PX4:x") == DeviceSpec(
        "/dev/serial/by-id/usb-PX4:x")  # a colon not followed by digits is in the path
    assert str(DeviceSpec("/dev/ttyS0", 9600)) == "/dev/ttyS0:9600"
    assert check_baud(921600) == 921600
    bad = [("/dev/ttyACM0:1234", r"^device = '/dev/ttyACM0:1234' is not allowed; allowed: one of "
            r"9600, 19200, .*921600, .*3000000 \(bit/s, 8N1\) \(baud 1234\)$"),
           ("", r"^device = '' is not allowed; allowed: PATH\[:BAUD\], e\.g\. /dev/ttyACM0"),
           (":921600", r"\(no path\)"), (7, r"device = 7 is not allowed")]
    for text, msg in bad:
        with pytest.raises(SerialConfigError, match=msg):
            DeviceSpec.parse(text)
    for v, why in ((0, ""), (True, "not an integer"), (921600.0, "not an integer"), (-9600, "")):
        with pytest.raises(SerialConfigError, match=rf"^baud = {v!r} is not allowed; allowed: "
                           rf"one of 9600, .*{why}"):
            check_baud(v)
    with pytest.raises(ValueError, match=r"garbage\[1\] = 2\.0 is not allowed; allowed: a "
                       r"probability in \[0, 1\]"):
        PtyWire(garbage=(0.0, 2.0))
    with pytest.raises(ValueError, match=r"^dt = 0 is not allowed"):
        LineMeter(9600, 0, 1)


def test_a_receiver_that_does_not_read_loses_bytes_and_the_line_does_not_wait() -> None:
    """Nobody reads the board's end: once its tty buffer is full the line keeps sending at its
    rate and the bytes with no room are dropped (a UART's receiver overrun), counted."""
    w = PtyWire(3000000).start()
    a = _raw(w.bridge_path)
    n = 200_000
    try:
        data = bytes(n)
        sent = 0
        while sent < n:
            sent += os.write(a, data[sent:])
        until(lambda: w.down.bytes_in == n and w.down.backlog == 0, timeout=10,
              what="the line to have sent everything")
    finally:
        os.close(a)
        w.stop()
    st = w.stats()["down"]
    assert st["dropped"] > 0 and st["bytes_out"] > 0
    assert st["bytes_out"] + st["dropped"] == n

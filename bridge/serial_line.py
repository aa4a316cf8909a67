"""An external controller's offboard link on a serial line, as PX4 HITL uses one (MAVLink over
USB serial, 921600 baud, 8N1).

The vehicle keeps its UDP offboard link (vehicle side 127.0.0.1:14580+i, controller side
14540+i). A :class:`SerialRelay` binds the controller's UDP endpoint and does what
mavlink-router does between a serial port and UDP: each datagram the vehicle sends goes onto
the serial device as bytes; the bytes coming back are framed into MAVLink frames
(:class:`MavlinkFramer`: any message of pymavlink's ``all`` dialect, the CRC checked with its
``crc_extra``; garbage counted and skipped, resynchronising at the next magic byte), and each
frame goes to the vehicle as one datagram.

Without a real device the line is a :class:`PtyWire`: two pseudo-terminals A and B in raw
mode and a thread per direction copying master A <-> master B (the shape of ``socat PTY,PTY``).
The relay opens slave A with pyserial, as a host opens ``/dev/ttyACM0``; the controller opens
slave B, a plain tty path, as a board opens its UART. The wire carries at most the byte rate of
the baud (8N1: ``baud / 10`` bytes/s each way), paced: what exceeds it waits in the wire's
backlog (counted), never vanishes. It can inject seeded garbage bytes in either direction.

:class:`LineMeter` measures what the control loop asks of the line: per control tick (found
from the vehicle's own ATTITUDE_QUATERNION frames and their ``time_boot_ms``, decoded by the
portable :class:`firmware_model.mavlite.Parser`) the bytes that entered the line each way,
against the capacity of one period (``baud / 10 * dt``): utilisation per tick (max, mean) and
overruns (ticks above 1). A stream the line cannot carry at the control rate shows there.

Layering: imports ``bridge`` and ``firmware_model`` only; pyserial is imported when a relay
opens its device.
"""

from __future__ import annotations

import contextlib
import os
import random
import select
import threading
import time
import tty
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bridge.errors import BridgeError, ConfigError
from bridge.mavlink.codec import crc_x25
from bridge.net import Endpoint, UdpLink
from firmware_model import mavlite

__all__ = ["BITS_PER_BYTE", "DEFAULT_BAUD", "STANDARD_BAUDS", "DeviceSpec", "LineMeter",
           "MavlinkFramer", "PtyWire", "SerialConfigError", "SerialLineError", "SerialRelay",
           "check_baud"]

#: the baud rates a serial line may take (the POSIX/Linux termios rates from 9600 up; PX4's
#: MAVLink instances offer these, 921600 on USB and TELEM ports)
STANDARD_BAUDS: tuple[int, ...] = (9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000,
                                   576000, 921600, 1000000, 1152000, 1500000, 2000000, 3000000)
#: PX4 HITL's (and its USB MAVLink instance's) rate
DEFAULT_BAUD = 921600
#: 8N1: a start bit, 8 data bits, no parity, a stop bit
BITS_PER_BYTE = 10


class SerialConfigError(ConfigError):
    """Bad serial-line input; names the field, the value and what is allowed."""

    def __init__(self, field: str, value: object, allowed: str, why: str = "") -> None:
        self.field, self.value, self.allowed, self.why = field, value, allowed, why
        msg = f"{field} = {value!r} is not allowed; allowed: {allowed}"
        super().__init__(msg + (f" ({why})" if why else ""))


class SerialLineError(BridgeError, OSError):
    """A serial line could not be opened or made (the message names the device)."""


def check_baud(value: object, field: str = "baud") -> int:
    """``value`` as a baud rate of :data:`STANDARD_BAUDS`, else :class:`SerialConfigError`."""
    allowed = "one of " + ", ".join(str(b) for b in STANDARD_BAUDS) + " (bit/s, 8N1)"
    if isinstance(value, bool) or not isinstance(value, int):
        raise SerialConfigError(field, value, allowed, "not an integer")
    if value not in STANDARD_BAUDS:
        raise SerialConfigError(field, value, allowed)
    return int(value)


@dataclass(frozen=True)
class DeviceSpec:
    """A serial device and its baud rate (``PATH[:BAUD]``)."""

    path: str
    baud: int = DEFAULT_BAUD

    def __post_init__(self) -> None:
        if not isinstance(self.path, str) or not self.path.strip():
            raise SerialConfigError("device", self.path, "a device path such as /dev/ttyACM0")
        check_baud(self.baud, "baud")

    @classmethod
    def parse(cls, text: object, *, default_baud: int = DEFAULT_BAUD,
              field: str = "device") -> DeviceSpec:
        """``"/dev/ttyACM0"`` or ``"/dev/ttyACM0:921600"`` (a trailing ``:DIGITS`` is the baud)."""
        syntax = "PATH[:BAUD], e.g. /dev/ttyACM0 or /dev/ttyACM0:921600"
        if not isinstance(text, str) or not text.strip():
            raise SerialConfigError(field, text, syntax)
        path, colon, tail = text.strip().rpartition(":")
        if not colon or not tail.isdigit():
            path, tail = text.strip(), ""
        if not path:
            raise SerialConfigError(field, text, syntax, "no path")
        try:
            baud = check_baud(int(tail) if tail else default_baud, f"{field} baud")
        except SerialConfigError as e:
            raise SerialConfigError(field, text, e.allowed, f"baud {e.value!r}") from None
        return cls(path, baud)

    def __str__(self) -> str:
        return f"{self.path}:{self.baud}"


def _dialect_table() -> Mapping[int, tuple[int, int]]:
    """``msgid -> (crc_extra, full payload length)`` of pymavlink's ``all`` dialect (every
    message id it knows; ``common`` when ``all`` is missing)."""
    try:
        from pymavlink.dialects.v20 import all as dialect
    except ImportError:  # an older pymavlink
        from pymavlink.dialects.v20 import common as dialect
    return {int(c.id): (int(c.crc_extra), int(c.unpacker.size))
            for c in dialect.mavlink_map.values()}


class MavlinkFramer:
    """Frames a byte stream into whole MAVLink frames (v2 and v1, signed or not), any message
    whose ``crc_extra`` pymavlink knows. A candidate is accepted only when its header is
    plausible (incompat flags 0 or 1, a known message id, a payload no longer than the
    message's) and its CRC matches; a rejected candidate costs one byte and the scan resumes at
    the next magic byte, so no good frame after garbage is lost. Bytes skipped are
    :attr:`garbage_bytes` (of which :attr:`crc_errors` candidates failed their CRC). Every byte
    fed is in :attr:`frame_bytes`, :attr:`garbage_bytes` or :attr:`pending`."""

    def __init__(self, table: Mapping[int, tuple[int, int]] | None = None) -> None:
        self.table = table if table is not None else _dialect_table()
        self.buf = bytearray()
        self.frames = 0
        self.frame_bytes = 0
        self.garbage_bytes = 0
        self.crc_errors = 0

    @property
    def pending(self) -> int:
        return len(self.buf)

    def _skip(self, n: int) -> None:
        del self.buf[:n]
        self.garbage_bytes += n

    def feed(self, data: bytes | bytearray | memoryview) -> list[bytes]:
        """The frames completed by ``data``, each as its bytes."""
        buf = self.buf
        buf += data
        out: list[bytes] = []
        while buf:
            i = 0
            while i < len(buf) and buf[i] != 0xFD and buf[i] != 0xFE:
                i += 1
            if i:
                self._skip(i)
                continue
            if buf[0] == 0xFD:
                if len(buf) < mavlite.HEADER_LEN:
                    break
                n, flags = buf[1], buf[2]
                msgid = buf[7] | buf[8] << 8 | buf[9] << 16
                known = self.table.get(msgid)
                if flags & ~mavlite.INCOMPAT_SIGNED or known is None or not 1 <= n <= known[1]:
                    self._skip(1)
                    continue
                end = mavlite.HEADER_LEN + n
                total = end + 2 + (mavlite.SIGNATURE_LEN if flags & mavlite.INCOMPAT_SIGNED else 0)
            else:
                if len(buf) < mavlite.HEADER_LEN_V1:
                    break
                n, msgid = buf[1], buf[5]
                known = self.table.get(msgid)
                if known is None or n > known[1]:
                    self._skip(1)
                    continue
                end = mavlite.HEADER_LEN_V1 + n
                total = end + 2
            if len(buf) < total:
                break
            if crc_x25(memoryview(buf)[1:end], known[0]) != buf[end] | buf[end + 1] << 8:
                self.crc_errors += 1
                self._skip(1)
                continue
            out.append(bytes(buf[:total]))
            del buf[:total]
            self.frames += 1
            self.frame_bytes += total
        return out


class LineMeter:
    """Bytes per control tick on a line of ``baud`` (8N1) against one period's capacity.

    :meth:`down` takes the bytes entering the line toward the controller: its MAVLink frames
    are parsed (:class:`firmware_model.mavlite.Parser`) and each ATTITUDE_QUATERNION is
    counted in the tick of its ``time_boot_ms`` (``round(ms / (dt * 1000))``); the vehicle's
    own one (``sysid``) moves the current tick forward, and every other byte counts in the
    current tick. :meth:`up` counts bytes toward the vehicle in the current tick. Tick 0 holds
    the pre-flight (the handshake, the samples re-sent until armed) and is reported apart
    (``tick0_bytes``); the statistics are over ticks 1 .. the last one seen. Thread-safe."""

    def __init__(self, baud: int, dt: float, sysid: int) -> None:
        self.baud = check_baud(baud)
        if not (isinstance(dt, (int, float)) and 0 < dt < 1e3):
            raise SerialConfigError("dt", dt, "a control period in seconds, > 0")
        self.dt, self.sysid = float(dt), sysid
        self.bytes_per_s = self.baud / BITS_PER_BYTE
        self.capacity = self.bytes_per_s * self.dt  # bytes per control period
        self._h_ms = self.dt * 1000.0
        self._parser = mavlite.Parser()
        self._lock = threading.Lock()
        self.tick = 0
        self.per_tick: dict[str, dict[int, int]] = {"down": {}, "up": {}}
        self.total = {"down": 0, "up": 0}

    def _add(self, way: str, tick: int, n: int) -> None:
        d = self.per_tick[way]
        d[tick] = d.get(tick, 0) + n
        self.total[way] += n

    def down(self, data: bytes | bytearray | memoryview) -> None:
        with self._lock:
            p = self._parser
            off = 0
            before = p.frame_bytes + p.skipped_bytes
            while off < len(data):
                off += p.feed(data, off)
                m = p.poll()
                while m != mavlite.NONE:
                    used = p.frame_bytes + p.skipped_bytes
                    tick = self.tick
                    if m == mavlite.MSG_ATTITUDE_QUATERNION:
                        tick = round(p.attitude.time_boot_ms / self._h_ms)
                        if p.sysid == self.sysid and tick > self.tick:
                            self.tick = tick
                    self._add("down", tick, used - before)
                    before = used
                    m = p.poll()
            used = p.frame_bytes + p.skipped_bytes
            if used > before:  # skipped frames and garbage after the last decoded frame
                self._add("down", self.tick, used - before)

    def up(self, n: int) -> None:
        with self._lock:
            self._add("up", self.tick, n)

    def stats(self) -> dict[str, Any]:
        """``capacity_bytes_per_tick``, ``ticks`` (1 .. last), ``tick0_bytes`` and, per way
        (``down``: to the controller, ``up``: to the vehicle), ``bytes``, ``utilisation_max``,
        ``utilisation_mean`` (bytes per tick / capacity) and ``overruns`` (ticks above 1);
        ``overruns_any``: ticks above 1 either way."""
        with self._lock:
            last = self.tick
            out: dict[str, Any] = {"capacity_bytes_per_tick": self.capacity, "ticks": last,
                                   "tick0_bytes": {w: self.per_tick[w].get(0, 0)
                                                   for w in ("down", "up")}}
            for way in ("down", "up"):
                u = [self.per_tick[way].get(k, 0) / self.capacity for k in range(1, last + 1)]
                out[way] = {"bytes": self.total[way],
                            "utilisation_max": max(u) if u else None,
                            "utilisation_mean": sum(u) / len(u) if u else None,
                            "overruns": sum(1 for x in u if x > 1.0)}
            cap = self.capacity
            out["overruns_any"] = sum(
                1 for k in range(1, last + 1)
                if max(self.per_tick["down"].get(k, 0), self.per_tick["up"].get(k, 0)) > cap)
            return out


class _Way:
    """One direction of a :class:`PtyWire`: its descriptors and counters."""

    def __init__(self, name: str, src: int, dst: int, garbage: float) -> None:
        self.name, self.src, self.dst, self.garbage = name, src, dst, garbage
        self.bytes_in = 0  # read from the sending side
        self.bytes_out = 0  # written to the receiving side (injected garbage included)
        self.injected = 0  # garbage bytes injected
        self.injections: list[tuple[int, bytes]] = []  # (offset in the bytes read, the bytes)
        self.backlog = 0
        self.backlog_max = 0
        self.dropped = 0  # bytes the receiver never took (backlog above the cap)
        self.first_out: float | None = None
        self.last_out: float | None = None
        self.framer = MavlinkFramer()  # over what is delivered: frames and garbage seen


class PtyWire:
    """A serial line between two ptys, paced at ``baud / 10`` bytes/s each way.

    ``bridge_path`` (slave A) is the host's end (the relay opens it with pyserial);
    ``controller_path`` (slave B) is the board's end, a plain tty in raw mode, which
    ``link`` (if given) names as a symlink, as ``socat PTY,link=...`` does. Both slaves stay
    open here too, so the pair lives until :meth:`stop` whoever opens and closes its ends.

    Pacing: the line sends queued bytes one after the other at the byte rate, from the moment
    they arrive (an idle line starts at once), delivered in slices of about 0.5 ms of bytes;
    bytes waiting are the backlog (its largest is counted; above ``backlog_cap`` the oldest are
    dropped). Bytes the receiving end has no room for (nobody reads it) are dropped and counted,
    as a UART's receiver overrun loses them: the line never waits for its reader. ``garbage``: per way
    (``(to controller, to vehicle)``), the probability per chunk read that a burst of 1..8
    random bytes is inserted at a random place in it (``seed``: the draws). ``meter``: gets
    every byte read each way (what the loop asks of the line, garbage excluded)."""

    def __init__(self, baud: int = DEFAULT_BAUD, *, meter: LineMeter | None = None,
                 garbage: tuple[float, float] = (0.0, 0.0), seed: int = 0,
                 link: Path | None = None, backlog_cap: int = 1 << 20) -> None:
        self.baud = check_baud(baud)
        for k, p in enumerate(garbage):
            if not (isinstance(p, (int, float)) and 0.0 <= p <= 1.0):
                raise SerialConfigError(f"garbage[{k}]", p, "a probability in [0, 1]")
        self.bytes_per_s = self.baud / BITS_PER_BYTE
        self.meter, self.link, self.backlog_cap = meter, link, backlog_cap
        self._rng = random.Random(seed)
        self._rng_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._fds: list[int] = []
        try:
            ma, sa = os.openpty()
            self._fds += [ma, sa]
            mb, sb = os.openpty()
            self._fds += [mb, sb]
            for fd in (sa, sb):
                tty.setraw(fd)
            for fd in (ma, mb):
                os.set_blocking(fd, False)
            self.bridge_path = os.ttyname(sa)
            self.controller_path = os.ttyname(sb)
            self._wake_r, self._wake_w = os.pipe()
            self._fds += [self._wake_r, self._wake_w]
        except OSError as e:
            self._close_fds()
            raise SerialLineError(f"cannot make a pty pair: {e}") from None
        if link is not None:
            link.parent.mkdir(parents=True, exist_ok=True)
            with contextlib.suppress(FileNotFoundError):
                link.unlink()
            link.symlink_to(self.controller_path)
        self.down = _Way("down", ma, mb, float(garbage[0]))  # vehicle -> controller
        self.up = _Way("up", mb, ma, float(garbage[1]))  # controller -> vehicle

    def start(self) -> PtyWire:
        for w in (self.down, self.up):
            t = threading.Thread(target=self._pump, args=(w,), name=f"pty-wire-{w.name}",
                                 daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def _inject(self, w: _Way, data: bytes) -> bytes:
        with self._rng_lock:
            if w.garbage <= 0.0 or self._rng.random() >= w.garbage:
                return data
            pos = self._rng.randrange(len(data) + 1)
            junk = bytes(self._rng.randrange(256) for _ in range(self._rng.randint(1, 8)))
        w.injections.append((w.bytes_in - len(data) + pos, junk))
        w.injected += len(junk)
        return data[:pos] + junk + data[pos:]

    def _pump(self, w: _Way) -> None:
        rate = self.bytes_per_s
        slice_n = max(1, int(rate * 0.0005))
        q = bytearray()
        t_line = 0.0  # when the line has sent the bytes taken off the queue so far
        while not self._stop.is_set():
            timeout = 0.05
            if q:
                timeout = max(0.0, t_line + min(len(q), slice_n) / rate - time.monotonic())
            try:
                r, _, _ = select.select([w.src, self._wake_r], [], [], timeout)
            except (OSError, ValueError):
                return
            now = time.monotonic()
            if w.src in r:
                try:
                    data = os.read(w.src, 65536)
                except BlockingIOError:
                    data = b""
                except OSError:
                    return
                if data:
                    if not q:
                        t_line = max(t_line, now)  # an idle line starts sending now
                    w.bytes_in += len(data)
                    if self.meter is not None:
                        if w is self.down:
                            self.meter.down(data)
                        else:
                            self.meter.up(len(data))
                    q += self._inject(w, data)
                    if len(q) > self.backlog_cap:
                        extra = len(q) - self.backlog_cap
                        del q[:extra]
                        w.dropped += extra
                    w.backlog_max = max(w.backlog_max, len(q))
            if q:
                n = min(len(q), int((now - t_line) * rate + 1e-6))
                if n >= 1:  # the line has sent n more bytes: deliver them
                    chunk = bytes(q[:n])
                    del q[:n]
                    t_line += n / rate
                    try:
                        sent = os.write(w.dst, chunk)
                    except BlockingIOError:
                        sent = 0
                    except OSError:
                        return
                    # a receiver that does not read loses what its buffer cannot hold (a
                    # UART's overrun): the line does not wait for it
                    w.dropped += n - sent
                    w.bytes_out += sent
                    w.first_out = now if w.first_out is None else w.first_out
                    w.last_out = now
                    w.framer.feed(chunk[:sent])
            w.backlog = len(q)

    def stats(self) -> dict[str, Any]:
        """Per way (``down``: to the controller, ``up``: to the vehicle): bytes read and
        written, garbage injected, the backlog's largest (bytes and seconds at the line's
        rate), bytes dropped, and the frames and garbage bytes a framer saw in what was
        delivered."""
        out: dict[str, Any] = {"baud": self.baud, "bytes_per_s": self.bytes_per_s,
                               "bridge_path": self.bridge_path,
                               "controller_path": self.controller_path,
                               "link": None if self.link is None else str(self.link)}
        for w in (self.down, self.up):
            out[w.name] = {"bytes_in": w.bytes_in, "bytes_out": w.bytes_out,
                           "garbage_injected": w.injected, "backlog_max_bytes": w.backlog_max,
                           "backlog_max_s": w.backlog_max / self.bytes_per_s,
                           "dropped": w.dropped, "frames_delivered": w.framer.frames,
                           "garbage_bytes_delivered": w.framer.garbage_bytes}
        return out

    def stop(self) -> None:
        self._stop.set()
        with contextlib.suppress(OSError):
            os.write(self._wake_w, b"x")
        for t in self._threads:
            t.join(timeout=5)
        self._threads.clear()
        self._close_fds()
        if self.link is not None:
            with contextlib.suppress(OSError):
                if self.link.is_symlink():
                    self.link.unlink()

    def _close_fds(self) -> None:
        for fd in self._fds:
            with contextlib.suppress(OSError):
                os.close(fd)
        self._fds.clear()

    def __enter__(self) -> PtyWire:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class SerialRelay:
    """The vehicle's offboard UDP link onto a serial device, as mavlink-router bridges one.

    Binds ``local`` (the controller's UDP endpoint, 127.0.0.1:14540+i) and sends to
    ``vehicle`` (its offboard endpoint, 14580+i). Each datagram received is written to the
    device as it is; the bytes read from the device go through a :class:`MavlinkFramer` and
    each frame is sent to the vehicle as one datagram. ``meter`` (given when no
    :class:`PtyWire` measures the line) gets the bytes each way. ``label`` names the relay in
    errors (e.g. ``"agent 1"``)."""

    def __init__(self, device: DeviceSpec, local: Endpoint, vehicle: Endpoint, *,
                 label: str = "relay", meter: LineMeter | None = None) -> None:
        self.device, self.local, self.vehicle, self.label, self.meter = (
            device, local, vehicle, label, meter)
        self.framer = MavlinkFramer()
        self.datagrams_from_vehicle = 0
        self.bytes_to_device = 0
        self.bytes_from_device = 0
        self.frames_to_vehicle = 0
        self.error: str | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._ser: Any = None
        self._udp: UdpLink | None = None

    def start(self) -> SerialRelay:
        import serial

        d = self.device
        try:
            self._ser = serial.Serial(d.path, d.baud, bytesize=serial.EIGHTBITS,
                                      parity=serial.PARITY_NONE, stopbits=serial.STOPBITS_ONE,
                                      timeout=0.05, write_timeout=5.0)
        except (serial.SerialException, OSError, ValueError) as e:
            raise SerialLineError(f"{self.label}: cannot open serial device {d.path} at "
                                  f"{d.baud} baud: {e}") from None
        try:
            self._udp = UdpLink(self.local, self.vehicle)
        except ValueError as e:
            self._ser.close()
            raise SerialLineError(f"{self.label}: serial relay for {d.path}: {e}") from None
        for name, fn in (("down", self._down), ("up", self._up)):
            t = threading.Thread(target=fn, name=f"serial-relay-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def _down(self) -> None:
        """Vehicle datagrams -> device bytes."""
        udp, ser = self._udp, self._ser
        assert udp is not None
        while not self._stop.is_set():
            r, _, _ = select.select([udp.fileno()], [], [], 0.05)
            if not r:
                continue
            for dgram in udp.recv_all():
                self.datagrams_from_vehicle += 1
                if self.meter is not None:
                    self.meter.down(dgram)
                try:
                    ser.write(dgram)
                except Exception as e:  # serial.SerialException, its timeout, OSError
                    self.error = f"write to {self.device.path}: {e}"
                    return
                self.bytes_to_device += len(dgram)

    def _up(self) -> None:
        """Device bytes -> one datagram per MAVLink frame."""
        udp, ser = self._udp, self._ser
        assert udp is not None
        while not self._stop.is_set():
            try:
                data = ser.read(max(1, ser.in_waiting))
            except Exception as e:  # serial.SerialException (device gone), OSError
                if not self._stop.is_set():
                    self.error = f"read from {self.device.path}: {e}"
                return
            if not data:
                continue
            self.bytes_from_device += len(data)
            if self.meter is not None:
                self.meter.up(len(data))
            for frame in self.framer.feed(data):
                udp.send(frame)
                self.frames_to_vehicle += 1

    def stats(self) -> dict[str, Any]:
        f = self.framer
        return {"device": self.device.path, "baud": self.device.baud,
                "udp": str(self.local), "vehicle": str(self.vehicle),
                "datagrams_from_vehicle": self.datagrams_from_vehicle,
                "bytes_to_device": self.bytes_to_device,
                "bytes_from_device": self.bytes_from_device,
                "frames_to_vehicle": self.frames_to_vehicle,
                "garbage_bytes_from_device": f.garbage_bytes,
                "crc_errors_from_device": f.crc_errors, "error": self.error}

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5)
        self._threads.clear()
        if self._ser is not None:
            with contextlib.suppress(Exception):
                self._ser.close()
        if self._udp is not None:
            self._udp.close()

    def __enter__(self) -> SerialRelay:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

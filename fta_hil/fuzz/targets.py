"""``fta-hil bench fuzz``: a seeded, bounded fuzzer of every input the bridge reads.

Targets, each over its real transport (loopback only):

* ``vehicle/offboard`` and ``vehicle/gcs`` -- a :class:`bridge.mavlink.vehicle.MavlinkVehicle`'s two UDP
  ports; ``offboard-link`` -- a :class:`bridge.mavlink.offboard.OffboardLink`'s UDP port. Datagrams hold
  one or several MAVLink frames: valid frames of every message id the vehicle handles (PARAM_SET
  with garbage names and values, COMMAND_LONG with random commands and NaN/inf parameters,
  SET_ATTITUDE_TARGET with odd type masks and NaN/inf rates, FILE_TRANSFER_PROTOCOL payloads,
  MISSION_REQUEST_LIST, PARAM_REQUEST_*, HEARTBEAT, other common ids), the same as MAVLink 1 and
  as signed frames, and mutations of them (bit flips, truncation, a lying length byte, a bad
  CRC, unknown incompat flags, a bad magic, a signed flag without its signature, unknown
  message ids), random bytes, empty and oversized datagrams (> the 8192 bytes a link reads).
* ``can`` -- a :class:`bridge.mesh.can_bus.CanBus` on python-can's in-process ``virtual``
  interface: valid state and heartbeat frames of neighbours, mutated ones (data bit flips, DLC,
  tail byte, kind, fleet), random ids, standard/remote/error/FD frames.
* ``zenoh/decode`` and ``zenoh/session`` -- random and mutated 40-byte state payloads, straight
  into :func:`bridge.mesh.zenoh_bus.decode_state` and through a real Zenoh session (peer mode,
  multicast scouting off, ``tcp/127.0.0.1`` endpoints) into a :class:`ZenohBus`, DELETE samples
  included.
* ``fleet`` -- a 3-agent lockstep fleet (``paper-global``, implicit step, in-process loopback
  mesh) with fuzz datagrams injected into every vehicle's ground-station port between ticks;
  its trajectory must equal the reference fleet's bit for bit and converge.

Invariants checked as it runs (a violation is recorded, the run continues): no exception escapes
``poll``/``service``/``wait``; no batch takes longer than a bound; every datagram sent is read;
every intact valid frame is received (``counters.received`` and ``by_type`` match what was sent)
and every datagram with a corrupted frame is counted as rejected at least once; every bus input
lands in exactly one counter; the vehicle's parameters stay inside their table's ranges, its
setpoint stays finite, every frame it sends parses cleanly; afterwards clean traffic still works
(PARAM_REQUEST_READ, PARAM_SET, COMMAND_LONG, SET_ATTITUDE_TARGET; a clean CAN/Zenoh state is
delivered; ``wait`` returns in time).

Everything is drawn from ``random.Random(seed)``: one seed, one run (up to Zenoh and kernel
timing, which the counts do not depend on).
"""

from __future__ import annotations

import math
import random
import socket
import struct
import time
import uuid
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

from pymavlink.dialects.v20 import common as mav2

from bridge.mavlink.codec import COMMON_CRC_EXTRAS, FastParser, crc_x25
from bridge.net import Endpoint, UdpLink, free_udp_port
from firmware_model.params import PARAMS

__all__ = [
    "FULL_COUNTS",
    "HANDLED",
    "QUICK_COUNTS",
    "Datagram",
    "FuzzReport",
    "MavFuzzer",
    "TargetReport",
    "accepted_end",
    "fuzz_can",
    "fuzz_fleet",
    "fuzz_offboard",
    "fuzz_vehicle",
    "fuzz_zenoh",
    "fuzz_zenoh_decode",
    "mav1_frame",
    "mav2_frame",
    "run_fuzz",
]

#: Frames (MAVLink), CAN frames and Zenoh payloads of the full benchmark.
FULL_COUNTS = {"mavlink": 10**6, "can": 10**5, "zenoh": 10**5, "fleet_ticks": 800}
#: ``--quick``.
QUICK_COUNTS = {"mavlink": 20_000, "can": 5_000, "zenoh": 2_000, "fleet_ticks": 300}

#: A batch (one poll round) must complete within this many seconds.
BATCH_BOUND_S = 5.0
_LINK_READ = 8192  # bridge.net.UdpLink.MAX_DATAGRAM

_MAP = mav2.mavlink_map
_ID_PARAM_SET = 23
_ID_PARAM_REQUEST_READ = 20
_ID_PARAM_REQUEST_LIST = 21
_ID_MISSION_REQUEST_LIST = 43
_ID_COMMAND_LONG = 76
_ID_SET_ATTITUDE_TARGET = 82
_ID_FTP = 110
_ID_HEARTBEAT = 0
_ID_ATTITUDE = 30
_ID_ATTITUDE_QUATERNION = 31
#: Message ids the vehicle acts on (their ``by_type`` counts are checked exactly).
HANDLED = ("SET_ATTITUDE_TARGET", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET",
           "COMMAND_LONG", "FILE_TRANSFER_PROTOCOL", "MISSION_REQUEST_LIST")
_KNOWN_IDS = tuple(sorted(COMMON_CRC_EXTRAS))
_KNOWN_V1_IDS = tuple(i for i in _KNOWN_IDS if i < 256)
_UNKNOWN_V2_IDS = tuple(i for i in range(1, 70000) if i not in COMMON_CRC_EXTRAS)[-2000:]

_S_PARAM_SET = struct.Struct("<fBB16sB")
_S_PARAM_REQUEST_READ = struct.Struct("<hBB16s")
_S_PARAM_REQUEST_LIST = struct.Struct("<BB")
_S_COMMAND_LONG = struct.Struct("<7fHBBB")
_S_SET_ATTITUDE_TARGET = struct.Struct("<I4fffffBBB")
_S_FTP = struct.Struct("<BBB251s")
_S_MISSION_REQUEST_LIST = struct.Struct("<BBB")
_S_HEARTBEAT = struct.Struct("<IBBBBB")
_S_ATTITUDE_QUATERNION = struct.Struct("<Ifffffff4f")
_S_F32 = struct.Struct("<f")
_S_I32 = struct.Struct("<i")


# ---------------------------------------------------------------------------------------------
# MAVLink frames


def mav2_frame(msgid: int, payload: bytes, *, seq: int = 0, sysid: int = 255, compid: int = 190,
               crc_extra: int | None = None, incompat: int = 0, signature: bytes = b"",
               trim: bool = True) -> bytes:
    """A MAVLink 2 frame of ``payload`` (trailing zeros trimmed when ``trim``, one byte kept);
    ``crc_extra`` defaults to the common dialect's. ``signature`` (13 bytes) follows the CRC."""
    extra = COMMON_CRC_EXTRAS[msgid] if crc_extra is None else crc_extra
    p = (payload.rstrip(b"\x00") or b"\x00") if trim else payload
    body = bytes((len(p), incompat, 0, seq & 0xFF, sysid, compid, msgid & 0xFF, (msgid >> 8) & 0xFF,
                  msgid >> 16)) + p
    return b"\xfd" + body + struct.pack("<H", crc_x25(body, extra)) + signature


def mav1_frame(msgid: int, payload: bytes, *, seq: int = 0, sysid: int = 255, compid: int = 190,
               crc_extra: int | None = None) -> bytes:
    """A MAVLink 1 frame (full-length payload, ``msgid < 256``)."""
    extra = COMMON_CRC_EXTRAS[msgid] if crc_extra is None else crc_extra
    body = bytes((len(payload), seq & 0xFF, sysid, compid, msgid)) + payload
    return b"\xfe" + body + struct.pack("<H", crc_x25(body, extra))


def _full_len(msgid: int) -> int:
    return int(_MAP[msgid].unpacker.size)


@dataclass(slots=True)
class Datagram:
    """One generated datagram and what it should do: ``valid`` the message names of the intact
    valid frames in it that the receiver reads (within the link's 8192 bytes), ``corrupt``
    whether it holds a corrupted frame (the receiver must count a reject), ``frames`` how many
    frames (or garbage blobs) it holds, ``kinds`` one label per frame."""

    data: bytes
    frames: int
    valid: list[tuple[str, int, bool]]  # (message name, sender sysid, signed)
    corrupt: bool
    kinds: list[str]


class MavFuzzer:
    """Seeded generator of MAVLink datagrams for a vehicle ``sysid`` (see the module docstring).

    ``role``: ``"vehicle"`` (messages a ground station or offboard computer sends) or
    ``"offboard"`` (messages a vehicle sends: ATTITUDE_QUATERNION, HEARTBEAT, ...). ``safe``:
    valid frames leave a running vehicle's behaviour unchanged (PARAM_SET only with the value
    already in force or refused ones; setpoints stamped with times no tick has), for the fleet
    phase. ``params``: the values in force (for ``safe``)."""

    def __init__(self, rng: random.Random, sysid: int, *, role: str = "vehicle", safe: bool = False,
                 params: Any = None) -> None:
        if role not in ("vehicle", "offboard"):
            raise ValueError(f"role = {role!r}; allowed: 'vehicle' or 'offboard'")
        self.rng = rng
        self.sysid = sysid
        self.role = role
        self.safe = safe
        self.params = params
        self._seq = 0
        if role == "vehicle":
            self._valid: list[tuple[float, Callable[[], tuple[int, bytes, int]]]] = [
                (6.0, self._set_attitude_target), (5.0, self._param_set), (5.0, self._command_long),
                (2.0, self._param_request_read), (0.1, self._param_request_list),
                (2.0, self._ftp), (1.5, self._mission_request_list), (1.5, self._heartbeat),
                (2.0, self._other_known),
            ]
        else:
            self._valid = [(8.0, self._attitude_quaternion), (2.0, self._heartbeat),
                           (2.0, self._other_known)]
        self._vw = [w for w, _ in self._valid]
        self._vf = [f for _, f in self._valid]
        self._mutations: list[tuple[float, str]] = [
            (3.0, "bitflip"), (2.0, "truncate"), (2.0, "length_lie"), (2.0, "bad_crc"),
            (1.0, "incompat"), (1.0, "magic"), (0.7, "signed_no_sig"), (1.0, "unknown_msgid"),
        ]
        self._mw = [w for w, _ in self._mutations]
        self._mk = [k for _, k in self._mutations]

    # ---- field values --------------------------------------------------------------------
    def f32(self) -> float:
        """A float32 value: ordinary, zero, huge, tiny, NaN, +-inf or random bits."""
        r = self.rng
        u = r.random()
        if u < 0.35:
            return float(_S_F32.unpack(_S_F32.pack(r.uniform(-10.0, 10.0)))[0])
        if u < 0.45:
            return r.choice((0.0, -0.0, 1.0, -1.0, 3.4028234663852886e38, -3.4028234663852886e38,
                             1.401298464324817e-45, math.nan, math.inf, -math.inf))
        if u < 0.55:
            return math.nan
        return float(_S_F32.unpack(r.randbytes(4))[0])

    def _target(self) -> int:
        r = self.rng.random()
        if r < 0.7:
            return self.sysid
        if r < 0.85:
            return 0
        return self.rng.randrange(256)

    def _src(self) -> tuple[int, int]:
        if self.role == "offboard":
            return (self.sysid if self.rng.random() < 0.8 else self.rng.randrange(256)), 1
        return self.rng.choice((255, 250, self.rng.randrange(256))), self.rng.randrange(256)

    def _name(self) -> bytes:
        r = self.rng
        u = r.random()
        if u < 0.4:
            return str(r.choice(PARAMS)[0]).encode()
        if u < 0.6:
            n = str(r.choice(PARAMS)[0]).encode()
            return n[: r.randrange(1, len(n))] + r.randbytes(r.randrange(0, 4))
        if u < 0.8:
            return r.randbytes(16)
        return bytes(r.choice(b"FTA_GAINXZ\x00\xff") for _ in range(r.randrange(0, 17)))

    # ---- valid messages: (msgid, payload, sysid) -------------------------------------------
    def _set_attitude_target(self) -> tuple[int, bytes, int]:
        r = self.rng
        ms = r.randrange(1 << 32)
        if self.safe:
            ms |= 1 << 31
        mask = r.choice((64 | 128, 0, 1, 2, 4, 7, 255, r.randrange(256)))
        q = [self.f32() for _ in range(4)]
        rates = [self.f32() if r.random() < 0.5 else r.uniform(-2.0, 2.0) for _ in range(3)]
        p = _S_SET_ATTITUDE_TARGET.pack(ms, *q, *rates, self.f32(), self._target(), r.randrange(256),
                                        mask)
        return _ID_SET_ATTITUDE_TARGET, p, self.sysid

    def _param_set(self) -> tuple[int, bytes, int]:
        r = self.rng
        ptype = r.choice((mav2.MAV_PARAM_TYPE_REAL32, mav2.MAV_PARAM_TYPE_INT32, r.randrange(256)))
        k = r.randrange(len(PARAMS))
        row = PARAMS[k]
        u = r.random()
        if self.safe:
            if u < 0.4 and self.params is not None:  # the value already in force: a no-op set
                name = str(row[0]).encode()
                v = float(self.params.values[k])
                if row[1] == "i":
                    ptype = mav2.MAV_PARAM_TYPE_INT32
                    value = float(_S_F32.unpack(_S_I32.pack(int(v)))[0])
                else:
                    ptype = mav2.MAV_PARAM_TYPE_REAL32
                    value = v
            elif u < 0.7:  # refused: out of range or not finite
                name = str(row[0]).encode()
                ptype = mav2.MAV_PARAM_TYPE_REAL32
                value = r.choice((math.nan, math.inf, -math.inf, float(row[4]) * 10.0 + 1.0,
                                  float(row[3]) - 1.0))
                if row[1] == "i":  # a float type for an int parameter is taken as the value
                    ptype = mav2.MAV_PARAM_TYPE_REAL32
            else:  # unknown names
                name = b"ZZ" + r.randbytes(r.randrange(0, 14))
                value = self.f32()
        else:
            name = self._name()
            if u < 0.3:
                value = float(_S_F32.unpack(_S_F32.pack(r.uniform(float(row[3]), float(row[4]))))[0])
            elif u < 0.45 and row[1] == "i":
                value = float(_S_F32.unpack(_S_I32.pack(r.randrange(int(row[3]), int(row[4]) + 1)))[0])
                ptype = mav2.MAV_PARAM_TYPE_INT32
            else:
                value = self.f32()
        p = _S_PARAM_SET.pack(value, self._target(), r.choice((1, 0, r.randrange(256))), name[:16],
                              ptype)
        return _ID_PARAM_SET, p, self.sysid

    def _command_long(self) -> tuple[int, bytes, int]:
        r = self.rng
        cmd = r.choice((mav2.MAV_CMD_SET_MESSAGE_INTERVAL, mav2.MAV_CMD_REQUEST_MESSAGE,
                        mav2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, r.randrange(65536)))
        params = [self.f32() for _ in range(7)]
        if r.random() < 0.5:  # plausible message ids and intervals
            params[0] = float(r.choice((0, 1, 30, 31, 83, 148, 300, 12345, -1)))
            params[1] = float(r.choice((-1.0, 0.0, 1.0, 1e-3, 40_000.0, 1e9, -5.0, params[1])))
        if self.safe and cmd == mav2.MAV_CMD_SET_MESSAGE_INTERVAL and r.random() < 0.9:
            params[0] = 12345.0  # a stream the vehicle has not: DENIED, nothing changes
        p = _S_COMMAND_LONG.pack(*params, cmd, self._target(), r.choice((1, 0, r.randrange(256))),
                                 r.randrange(256))
        return _ID_COMMAND_LONG, p, self.sysid

    def _param_request_read(self) -> tuple[int, bytes, int]:
        r = self.rng
        idx = r.choice((-1, r.randrange(len(PARAMS)), r.randrange(-32768, 32768)))
        p = _S_PARAM_REQUEST_READ.pack(idx, self._target(), r.randrange(256), self._name()[:16])
        return _ID_PARAM_REQUEST_READ, p, self.sysid

    def _param_request_list(self) -> tuple[int, bytes, int]:
        return _ID_PARAM_REQUEST_LIST, _S_PARAM_REQUEST_LIST.pack(self._target(), 1), self.sysid

    def _ftp(self) -> tuple[int, bytes, int]:
        r = self.rng
        body = r.randbytes(r.randrange(0, 252))
        if body and r.random() < 0.5:  # plausible opcodes (open, read, list, ...)
            body = body[:3] + bytes((r.choice((0, 1, 3, 4, 5, 6, 7, 15, 255)),)) + body[4:]
        p = _S_FTP.pack(r.randrange(256), self._target(), r.randrange(256), body.ljust(251, b"\0"))
        return _ID_FTP, p, self.sysid

    def _mission_request_list(self) -> tuple[int, bytes, int]:
        r = self.rng
        p = _S_MISSION_REQUEST_LIST.pack(self._target(), r.randrange(256), r.randrange(256))
        return _ID_MISSION_REQUEST_LIST, p, self.sysid

    def _heartbeat(self) -> tuple[int, bytes, int]:
        r = self.rng
        p = _S_HEARTBEAT.pack(r.randrange(1 << 32), r.randrange(256), r.randrange(256),
                              r.randrange(256), r.randrange(256), r.choice((3, r.randrange(256))))
        return _ID_HEARTBEAT, p, self.sysid

    def _attitude_quaternion(self) -> tuple[int, bytes, int]:
        r = self.rng
        vals = [self.f32() for _ in range(11)]
        return _ID_ATTITUDE_QUATERNION, _S_ATTITUDE_QUATERNION.pack(r.randrange(1 << 32), *vals), \
            self.sysid

    def _other_known(self) -> tuple[int, bytes, int]:
        """A frame of another id of the common dialect with a random payload (not the messages
        the target acts on: a random COMMAND_LONG is generated by its own generator)."""
        r = self.rng
        while True:
            mid = r.choice(_KNOWN_IDS)
            if _MAP[mid].msgname not in HANDLED and mid not in (_ID_ATTITUDE_QUATERNION,):
                break
        return mid, r.randbytes(_full_len(mid)), self.sysid

    # ---- frames ---------------------------------------------------------------------------
    def valid_frame(self) -> tuple[bytes, str, int, bool]:
        """An intact valid frame: (bytes, message name, sender sysid, signed)."""
        r = self.rng
        gen = r.choices(self._vf, self._vw)[0]
        mid, payload, _ = gen()
        sysid, compid = self._src()
        seq = self._seq
        self._seq = (seq + 1) & 0xFF
        u = r.random()
        signed = False
        if u < 0.12 and mid < 256:
            frame = mav1_frame(mid, payload, seq=seq, sysid=sysid, compid=compid)
        elif u < 0.2:
            frame = mav2_frame(mid, payload, seq=seq, sysid=sysid, compid=compid, incompat=1,
                               signature=r.randbytes(13))
            signed = True
        else:
            frame = mav2_frame(mid, payload, seq=seq, sysid=sysid, compid=compid, trim=u < 0.9)
        return frame, str(_MAP[mid].msgname), sysid, signed

    def corrupt_frame(self, last: bool) -> tuple[bytes, str]:
        """A corrupted frame and the mutation's name (``signed_no_sig`` only when ``last``: in
        the middle of a datagram the next frame's bytes would pass as its signature)."""
        r = self.rng
        while True:
            kind = r.choices(self._mk, self._mw)[0]
            if kind != "signed_no_sig" or last:
                break
        frame, _, _, signed = self.valid_frame()
        b = bytearray(frame)
        if kind == "bitflip":  # not in a signature: no CRC covers it (only the key would)
            span = len(b) - 13 if signed else len(b)
            for _ in range(r.randrange(1, 5)):
                b[r.randrange(span)] ^= 1 << r.randrange(8)
            if bytes(b) == frame:  # flips cancelled out
                b[-1] ^= 0x01
        elif kind == "truncate":  # at least the CRC goes (a frame cut in its signature is valid)
            b = b[: r.randrange(1, len(b) - (15 if signed else 2))]
        elif kind == "length_lie":
            b[1] = (b[1] + r.randrange(1, 256)) & 0xFF
        elif kind == "bad_crc":
            i = len(b) - (15 if b[0] == 0xFD and b[2] & 1 else 2) + r.randrange(2)
            b[i] ^= r.randrange(1, 256)
        elif kind == "incompat":
            if b[0] != 0xFD:
                b = bytearray(mav2_frame(_ID_HEARTBEAT, bytes(9)))
            b[2] = r.randrange(1, 128) << 1 | (b[2] & 1)
        elif kind == "magic":
            b[0] = r.choice([x for x in range(256) if x not in (0xFD, 0xFE)])
        elif kind == "signed_no_sig":
            if b[0] != 0xFD or b[2] & 1:
                frame = mav2_frame(_ID_HEARTBEAT, r.randbytes(9))
                b = bytearray(frame)
            body = bytes(b[1:-2])
            body = body[:1] + bytes((1,)) + body[2:]
            b = bytearray(b"\xfd" + body + struct.pack("<H", crc_x25(body, COMMON_CRC_EXTRAS[
                b[7] | (b[8] << 8) | (b[9] << 16)])))
        elif kind == "unknown_msgid":
            mid = r.choice(_UNKNOWN_V2_IDS)
            b = bytearray(mav2_frame(mid, r.randbytes(r.randrange(1, 64)), crc_extra=r.randrange(256)))
        return bytes(b), kind

    def garbage(self) -> bytes:
        r = self.rng
        data = r.randbytes(r.randrange(1, 300))
        if r.random() < 0.5:
            data = bytes((r.choice((0xFD, 0xFE)),)) + data
        return data

    def datagram(self) -> Datagram:
        """One datagram (see :class:`Datagram`)."""
        r = self.rng
        u = r.random()
        if u < 0.03:
            return Datagram(self.garbage(), 1, [], True, ["garbage"])
        if u < 0.035:
            return Datagram(b"", 0, [], False, ["empty"])
        if u < 0.0375:
            return self._oversized()
        n = 1 if u < 0.6 else r.randrange(2, 9)
        parts: list[bytes] = []
        valid: list[tuple[str, int, bool]] = []
        kinds: list[str] = []
        for k in range(n):
            if r.random() < 0.55:
                f, name, sysid, signed = self.valid_frame()
                valid.append((name, sysid, signed))
                kinds.append("valid")
            else:
                f, kind = self.corrupt_frame(last=k == n - 1)
                kinds.append(kind)
            parts.append(f)
        _defuse(parts, kinds, r)
        # a frame of an unknown id is not a reject for every reader (an offboard link ignores
        # other dialects' traffic; the vehicle counts it as bad): it alone makes no "corrupt"
        corrupt = any(k not in ("valid", "unknown_msgid") for k in kinds)
        return Datagram(b"".join(parts), n, valid, corrupt, kinds)

    def _oversized(self) -> Datagram:
        r = self.rng
        size = r.randrange(_LINK_READ + 1, _LINK_READ + _LINK_READ // 2)
        parts: list[bytes] = []
        valid: list[tuple[str, int, bool]] = []
        total = 0
        corrupt = False
        while total < size:
            f, name, sysid, signed = self.valid_frame()
            if total + len(f) <= _LINK_READ:
                valid.append((name, sysid, signed))
            elif total < _LINK_READ:
                corrupt = True  # cut by the reader: a truncated frame
            parts.append(f)
            total += len(f)
        return Datagram(b"".join(parts), len(parts), valid, corrupt, ["oversized"] * len(parts))


def accepted_end(data: bytes, p: int, resyncing: bool) -> int:
    """Where a frame a parser would accept at offset ``p`` of ``data`` ends, or -1.

    Accepted: a complete frame whose CRC checks, or (when not ``resyncing``) one of an id
    outside the dialect, whose CRC cannot be checked and which is taken at its word (its length
    byte), as pymavlink does. Either kind, found at the start of a corrupted frame or among its
    bytes (a CRC-16 collision), consumes what it claims, valid frames after it included."""
    n = len(data)
    b = data[p]
    if b == 0xFD:
        if n - p < 12 or data[p + 2] & 0xFE:
            return -1
        end = p + 10 + data[p + 1]
        total = end + (15 if data[p + 2] else 2)
        mid = data[p + 7] | (data[p + 8] << 8) | (data[p + 9] << 16) if total <= n else -1
    elif b == 0xFE:
        if n - p < 8:
            return -1
        end = p + 6 + data[p + 1]
        total = end + 2
        mid = data[p + 5] if total <= n else -1
    else:
        return -1
    if mid < 0:
        return -1
    extra = COMMON_CRC_EXTRAS.get(mid)
    if extra is None:
        return -1 if resyncing else total
    return total if crc_x25(data[p + 1 : end], extra) == data[end] | (data[end + 1] << 8) else -1


def _defuse(parts: list[bytes], kinds: list[str], r: random.Random) -> None:
    """Make every corrupted part unable to swallow what follows it: a part at whose start or
    inside which a parser would accept a frame running past the part's end (see
    :func:`accepted_end`) loses its magic bytes. So every intact valid frame sent is one the
    receiver must find; a frame of an unknown id that is exactly a part is left alone."""
    for _ in range(len(parts) + 1):
        data = b"".join(parts)
        o = 0
        changed = False
        for k, part in enumerate(parts):
            stop = o + len(part)
            if kinds[k] != "valid" and part:
                for q in range(o, stop):
                    if data[q] not in (0xFD, 0xFE):
                        continue
                    end = accepted_end(data, q, resyncing=q != o)
                    if end > stop or (q == o and end >= 0 and (end != stop
                                                               or kinds[k] != "unknown_msgid")):
                        parts[k] = bytes((r.choice((0x00, 0x55, 0xAA, 0xFF)),)) + bytes(
                            x if x not in (0xFD, 0xFE) else 0 for x in part[1:])
                        kinds[k] = "magic"
                        changed = True
                        break
                if changed:
                    break
            o = stop
        if not changed:
            return


# ---------------------------------------------------------------------------------------------
# Reports


@dataclass
class TargetReport:
    """What one target received and how it fared."""

    target: str
    frames: int = 0
    datagrams: int = 0
    valid_sent: int = 0
    wall_s: float = 0.0
    rejects: dict[str, int] = field(default_factory=dict)
    counters: dict[str, int] = field(default_factory=dict)
    failures: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failures

    @property
    def rate(self) -> float:
        return self.frames / self.wall_s if self.wall_s > 0 else 0.0

    def fail(self, text: str) -> None:
        if len(self.failures) < 50:
            self.failures.append(text)

    def as_dict(self) -> dict[str, Any]:
        return {"target": self.target, "frames": self.frames, "datagrams": self.datagrams,
                "valid_sent": self.valid_sent, "wall_s": self.wall_s, "frames_per_s": self.rate,
                "rejects": self.rejects, "counters": self.counters, "failures": self.failures,
                "notes": self.notes, "ok": self.ok}


@dataclass
class FuzzReport:
    seed: int
    targets: list[TargetReport]
    wall_s: float

    @property
    def ok(self) -> bool:
        return all(t.ok for t in self.targets)

    def as_dict(self) -> dict[str, Any]:
        return {"seed": self.seed, "wall_s": self.wall_s, "ok": self.ok,
                "targets": [t.as_dict() for t in self.targets]}

    def format(self) -> str:
        lines = [f"fuzz, seed {self.seed}"]
        lines.append(f"  {'target':18s} {'frames':>9s} {'datagrams':>9s} {'valid':>8s} "
                     f"{'wall s':>7s} {'frames/s':>9s}  verdict")
        for t in self.targets:
            lines.append(f"  {t.target:18s} {t.frames:9d} {t.datagrams:9d} {t.valid_sent:8d} "
                         f"{t.wall_s:7.2f} {t.rate:9.0f}  {'ok' if t.ok else 'FAIL'}")
        for t in self.targets:
            rej = ", ".join(f"{k} {v}" for k, v in sorted(t.rejects.items()) if v)
            lines.append(f"  {t.target}: rejects: {rej or 'none'}")
            ctr = ", ".join(f"{k} {v}" for k, v in sorted(t.counters.items()) if v)
            if ctr:
                lines.append(f"  {t.target}: counters: {ctr}")
            for n in t.notes:
                lines.append(f"  {t.target}: {n}")
            for f in t.failures[:10]:
                lines.append(f"  {t.target}: FAILURE: {f}")
        lines.append(f"wall time {self.wall_s:.1f} s; verdict: "
                     f"{'PASS' if self.ok else 'FAIL'}")
        return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# UDP helpers


class _StaticState:
    def attitude(self) -> tuple[float, float, float, float]:
        return (math.cos(0.2), math.sin(0.2), 0.0, 0.0)

    def body_rates(self) -> tuple[float, float, float]:
        return (0.1, -0.2, 0.3)


#: kernel buffers asked for the fuzzed sockets (bytes; capped by net.core.rmem_max)
_BIG_BUFFERS = 4 << 20


class _Peer:
    """A pymavlink endpoint on its own loopback socket that the vehicle answers to."""

    def __init__(self, sysid: int = 255, compid: int = 190) -> None:
        self.link = UdpLink(Endpoint("127.0.0.1", free_udp_port()))
        self.link.set_buffer_sizes(_BIG_BUFFERS)
        self.mav = mav2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.parser = FastParser()
        self.responses = 0

    @property
    def port(self) -> int:
        return self.link.port

    def send_to(self, port: int, data: bytes) -> None:
        self.link.send_to(data, port)

    def drain(self) -> int:
        """Read what arrived and check that it parses cleanly; return the datagrams read."""
        got = self.link.recv_all(100_000)
        for d in got:
            self.parser.feed(d)
        self.responses += len(got)
        return len(got)

    def close(self) -> None:
        self.link.close()


def _param_violations(store: Any) -> list[str]:
    bad = []
    for k, row in enumerate(PARAMS):
        v = store.values[k]
        if not (math.isfinite(v) and float(row[3]) <= v <= float(row[4])):
            bad.append(f"{row[0]} = {v!r} outside [{row[3]}, {row[4]}]")
        elif row[1] == "i" and v != math.floor(v):
            bad.append(f"{row[0]} = {v!r} is not an integer")
    return bad


def _delivered(link: UdpLink, before: int, want: int, pump: Callable[[], None], deadline: float
               ) -> bool:
    while link.received - before < want:
        pump()
        if time.monotonic() > deadline:
            return False
    return True


# ---------------------------------------------------------------------------------------------
# Vehicle


def fuzz_vehicle(frames: int, seed: int, *, link: str = "offboard", batch: int = 32,
                 sysid: int = 3) -> TargetReport:
    """Fuzz one link (``"offboard"`` or ``"gcs"``) of a fresh :class:`MavlinkVehicle` with about
    ``frames`` frames, then check it still answers clean requests."""
    from bridge.mavlink.vehicle import MavlinkVehicle, VehiclePorts
    from firmware_model.params import ParamStore

    rep = TargetReport(f"vehicle/{link}")
    rng = random.Random(f"vehicle/{link}/{seed}")
    fz = MavFuzzer(rng, sysid)
    off, gcs = _Peer(250, 191), _Peer(255, 190)
    ports = VehiclePorts(Endpoint("127.0.0.1", free_udp_port()), Endpoint("127.0.0.1", off.port),
                         Endpoint("127.0.0.1", free_udp_port()), Endpoint("127.0.0.1", gcs.port))
    store = ParamStore()
    v = MavlinkVehicle(sysid, ports, store, _StaticState())
    vlink = v.offboard if link == "offboard" else v.gcs
    for lk in v.links:
        lk.udp.set_buffer_sizes(_BIG_BUFFERS)
    port = vlink.udp.port
    sender = off if link == "offboard" else gcs
    c = v.counters
    exp_received = 0
    exp_by_type: Counter[str] = Counter()
    corrupt_dgrams = 0
    kinds: Counter[str] = Counter()
    bt0 = dict(c.by_type)
    recv0, bad0 = c.received, c.bad_frames
    t_sim = 0.0
    exceptions = 0

    def pump() -> None:
        nonlocal exceptions
        try:
            v.poll(t_sim)
        except Exception as exc:  # an escape: the bug this fuzzer looks for
            exceptions += 1
            rep.fail(f"poll raised {type(exc).__name__}: {exc}")

    t0 = time.perf_counter()
    try:
        while rep.frames < frames:
            dgs = [fz.datagram() for _ in range(batch)]
            before = vlink.udp.received
            t_start = time.monotonic()
            for d in dgs:
                sender.send_to(port, d.data)
                rep.frames += d.frames
                rep.datagrams += 1
                rep.valid_sent += len(d.valid)
                exp_received += len(d.valid)
                for name, _, _ in d.valid:
                    if name in HANDLED:
                        exp_by_type[name] += 1
                corrupt_dgrams += d.corrupt
                kinds.update(d.kinds)
            if not _delivered(vlink.udp, before, len(dgs), pump, t_start + BATCH_BOUND_S):
                rep.fail(f"batch at frame {rep.frames}: {vlink.udp.received - before} of {len(dgs)} "
                         f"datagrams read within {BATCH_BOUND_S} s")
            t_sim += 0.01
            try:
                v.service(t_sim)
            except Exception as exc:
                rep.fail(f"service raised {type(exc).__name__}: {exc}")
            if time.monotonic() - t_start > BATCH_BOUND_S:
                rep.fail(f"batch at frame {rep.frames} took {time.monotonic() - t_start:.1f} s")
            off.drain()
            gcs.drain()
            bad = _param_violations(store)
            if bad:
                rep.fail("parameters out of range: " + "; ".join(bad))
                break
            if not all(math.isfinite(w) for w in v.applied_rates()):
                rep.fail(f"applied setpoint not finite: {v.applied_rates()}")
                break
        rep.wall_s = time.perf_counter() - t0
        got = c.received - recv0
        if got < exp_received:
            rep.fail(f"{exp_received - got} intact valid frames not received "
                     f"({got} of {exp_received})")
        elif got > exp_received:
            rep.notes.append(f"{got - exp_received} frames accepted beyond the intact ones sent "
                             "(CRC-16 collisions among mutated bytes)")
        for name in HANDLED:
            n = c.by_type.get(name, 0) - bt0.get(name, 0)
            if n < exp_by_type[name]:
                rep.fail(f"{name}: {n} handled of {exp_by_type[name]} intact frames sent")
        if c.bad_frames - bad0 < corrupt_dgrams:
            rep.fail(f"bad_frames grew by {c.bad_frames - bad0} for {corrupt_dgrams} datagrams "
                     "with a corrupted frame")
        st = vlink.parser.stats
        rep.rejects = {"bad_crc": st.bad_crc, "truncated": st.truncated, "bad_magic": st.bad_magic,
                       "bad_incompat": st.bad_incompat, "unverified": st.unverified,
                       "junk_bytes": st.junk_bytes, "vehicle.bad_frames": c.bad_frames,
                       "vehicle.wrong_target": c.wrong_target,
                       "vehicle.setpoints_rejected": c.setpoints_rejected,
                       "vehicle.params_rejected": c.params_rejected,
                       "vehicle.unsupported_commands": c.unsupported_commands}
        rep.counters = {"received": c.received, "setpoints": c.setpoints, "params_set": c.params_set,
                        "commands": c.commands, "ftp_nak": c.ftp_nak, "sent": c.sent,
                        "responses_read": off.responses + gcs.responses,
                        **{f"sent.{k}": n for k, n in sorted(kinds.items())}}
        for peer, nm in ((off, "offboard"), (gcs, "gcs")):
            if peer.parser.reject_total:
                rep.fail(f"the vehicle sent {peer.parser.reject_total} malformed frames on {nm}")
        rep.notes.append(f"expected received {exp_received}, got {got}; corrupted datagrams "
                         f"{corrupt_dgrams}, bad_frames +{c.bad_frames - bad0}")
        _clean_checks(v, sender, port, rep, sysid)
    finally:
        v.close()
        off.close()
        gcs.close()
    return rep


def _roundtrip(v: Any, peer: _Peer, port: int, msg: Any, want: str, rounds: int = 200
               ) -> list[Any]:
    peer.link.recv_all(100_000)
    peer.send_to(port, msg.pack(peer.mav))
    out: list[Any] = []
    for _ in range(rounds):  # bounded: loopback datagrams arrive within microseconds
        v.poll()
        for d in peer.link.recv_all(1000):
            out += [m for m in peer.mav.parse_buffer(d) or [] if m.get_type() == want]
        if out:
            return out
        time.sleep(0.001)
    return out


def _clean_checks(v: Any, peer: _Peer, port: int, rep: TargetReport, sysid: int) -> None:
    """After the fuzz: the endpoint still answers correctly (not wedged)."""
    from bridge.mavlink.vehicle import TYPE_MASK_BODY_RATES

    m = peer.mav
    try:
        got = _roundtrip(v, peer, port, m.param_request_read_encode(sysid, 1, b"FTA_RATE_MAX", -1),
                         "PARAM_VALUE")
        k = [p[0] for p in PARAMS].index("FTA_RATE_MAX")
        if not got or got[0].param_id != "FTA_RATE_MAX" or got[0].param_value != \
                float(_S_F32.unpack(_S_F32.pack(v.params.values[k]))[0]):
            rep.fail(f"clean PARAM_REQUEST_READ unanswered or wrong: {got[:1]}")
        got = _roundtrip(v, peer, port, m.param_set_encode(sysid, 1, b"FTA_GAIN", 2.5,
                                                           mav2.MAV_PARAM_TYPE_REAL32), "PARAM_VALUE")
        if not got or got[0].param_value != 2.5 or v.params.get("FTA_GAIN") != 2.5:
            rep.fail(f"clean PARAM_SET FTA_GAIN = 2.5 not applied: {got[:1]}")
        got = _roundtrip(v, peer, port, m.command_long_encode(
            sysid, 1, mav2.MAV_CMD_REQUEST_MESSAGE, 0, mav2.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
            0, 0, 0, 0, 0, 0), "COMMAND_ACK")
        if not got or got[0].result != mav2.MAV_RESULT_ACCEPTED:
            rep.fail(f"clean COMMAND_LONG REQUEST_MESSAGE not acknowledged: {got[:1]}")
        before = v.setpoint.count
        peer.send_to(port, m.set_attitude_target_encode(
            1234, sysid, 1, TYPE_MASK_BODY_RATES, [1.0, 0.0, 0.0, 0.0], 0.25, -0.5, 0.75, 0.0
        ).pack(m))
        for _ in range(200):
            v.poll(v.time_s)
            if v.setpoint.count != before:
                break
            time.sleep(0.001)
        if v.setpoint.omega != (0.25, -0.5, 0.75) or v.setpoint.time_boot_ms != 1234:
            rep.fail(f"clean SET_ATTITUDE_TARGET not applied: {v.setpoint}")
        else:
            rep.notes.append("after the fuzz: clean PARAM_REQUEST_READ, PARAM_SET, COMMAND_LONG "
                             "and SET_ATTITUDE_TARGET all answered/applied")
    except Exception as exc:
        rep.fail(f"clean check raised {type(exc).__name__}: {exc}")


# ---------------------------------------------------------------------------------------------
# Offboard link


def fuzz_offboard(frames: int, seed: int, *, batch: int = 32, sysid: int = 2) -> TargetReport:
    """Fuzz an :class:`OffboardLink`'s port with vehicle-side traffic (ATTITUDE_QUATERNION,
    HEARTBEAT, other ids, mutations), then check a clean sample gets through."""
    from bridge.mavlink.codec import encode_attitude_quaternion
    from bridge.mavlink.offboard import OffboardLink

    rep = TargetReport("offboard-link")
    rng = random.Random(f"offboard/{seed}")
    fz = MavFuzzer(rng, sysid, role="offboard")
    veh = _Peer(sysid, 1)
    ob = OffboardLink(sysid, Endpoint("127.0.0.1", free_udp_port()), Endpoint("127.0.0.1", veh.port))
    ob.udp.set_buffer_sizes(_BIG_BUFFERS)
    port = ob.udp.port
    exp_samples = exp_hb = corrupt_dgrams = 0
    kinds: Counter[str] = Counter()

    def pump() -> None:
        try:
            ob.poll()
        except Exception as exc:
            rep.fail(f"poll raised {type(exc).__name__}: {exc}")

    t0 = time.perf_counter()
    try:
        while rep.frames < frames:
            dgs = [fz.datagram() for _ in range(batch)]
            before = ob.udp.received
            t_start = time.monotonic()
            for d in dgs:
                veh.send_to(port, d.data)
                rep.frames += d.frames
                rep.datagrams += 1
                rep.valid_sent += len(d.valid)
                # an unsigned OffboardLink reads unsigned frames only (signed ones are raw frames
                # for pymavlink, which it does not consult): the expectation follows
                exp_samples += sum(1 for n, s, sg in d.valid
                                   if n == "ATTITUDE_QUATERNION" and s == sysid and not sg)
                exp_hb += sum(1 for n, s, sg in d.valid if n == "HEARTBEAT" and s == sysid and not sg)
                corrupt_dgrams += d.corrupt
                kinds.update(d.kinds)
            if not _delivered(ob.udp, before, len(dgs), pump, t_start + BATCH_BOUND_S):
                rep.fail(f"batch at frame {rep.frames}: not all datagrams read in time")
        rep.wall_s = time.perf_counter() - t0
        if ob.samples < exp_samples or ob.heartbeats < exp_hb:
            rep.fail(f"samples {ob.samples} of {exp_samples}, heartbeats {ob.heartbeats} of {exp_hb}")
        if ob.bad < corrupt_dgrams:
            rep.fail(f"bad = {ob.bad} for {corrupt_dgrams} datagrams with a corrupted frame")
        st = ob._parser.stats
        rep.rejects = {"bad_crc": st.bad_crc, "truncated": st.truncated, "bad_magic": st.bad_magic,
                       "bad_incompat": st.bad_incompat, "unverified": st.unverified,
                       "junk_bytes": st.junk_bytes, "offboard.bad": ob.bad,
                       "raw_frames_ignored": st.raw_frames}
        rep.counters = {"samples": ob.samples, "heartbeats": ob.heartbeats,
                        **{f"sent.{k}": n for k, n in sorted(kinds.items())}}
        rep.notes.append(f"expected samples {exp_samples} (got {ob.samples}), heartbeats {exp_hb} "
                         f"(got {ob.heartbeats})")
        veh.send_to(port, encode_attitude_quaternion(0, sysid, 1, 4321, 1.0, 0.0, 0.0, 0.0,
                                                     0.5, 0.25, 0.125))
        for _ in range(200):
            pump()
            if ob.latest is not None and ob.latest.time_boot_ms == 4321:
                break
            time.sleep(0.001)
        if ob.latest is None or ob.latest != (4321, (1.0, 0.0, 0.0, 0.0), (0.5, 0.25, 0.125)):
            rep.fail(f"clean ATTITUDE_QUATERNION after the fuzz: {ob.latest}")
        else:
            rep.notes.append("after the fuzz: a clean ATTITUDE_QUATERNION is delivered exactly")
    finally:
        ob.close()
        veh.close()
    return rep


# ---------------------------------------------------------------------------------------------
# CAN


def _rand_x(rng: random.Random) -> tuple[float, float, float]:
    """A valid state (|x| < pi): components in [-1.7, 1.7]."""
    return (rng.uniform(-1.7, 1.7), rng.uniform(-1.7, 1.7), rng.uniform(-1.7, 1.7))


def _can_frames(rng: random.Random, fleet: int) -> tuple[Any, str]:
    """One CAN frame for a bus of ``fleet`` listening to agents 1 and 2 (agent 0 local)."""
    import can

    from bridge.mesh.can_bus import KIND_HEARTBEAT, KIND_STATE, can_id, heartbeat_frame, state_frame

    u = rng.random()
    sender = rng.choice((1, 2, 1, 2, 0, 3, rng.randrange(256)))
    if u < 0.3:
        x = _rand_x(rng)
        return state_frame(sender, fleet, rng.randrange(32), rng.randrange(256), x), "state"
    if u < 0.4:
        return heartbeat_frame(sender, fleet, rng.choice((0, 1, 1, 1, rng.randrange(256))),
                               rng.randrange(32)), "heartbeat"
    if u < 0.7:  # mutated state frame
        x = _rand_x(rng)
        m = state_frame(sender, fleet, rng.randrange(32), rng.randrange(256), x)
        data = bytearray(m.data)
        kind = rng.choice(("bitflip", "dlc", "tail", "counts", "kind", "fleet"))
        aid = m.arbitration_id
        if kind == "bitflip":
            for _ in range(rng.randrange(1, 4)):
                data[rng.randrange(8)] ^= 1 << rng.randrange(8)
        elif kind == "dlc":
            data = data[: rng.randrange(0, 8)] if rng.random() < 0.7 else data  # short
        elif kind == "tail":
            data[7] = rng.randrange(256)
        elif kind == "counts":
            struct.pack_into("<hhh", data, 0, *(rng.choice((-32768, 32767, -32767, 0,
                                                             rng.randrange(-32768, 32768)))
                                               for _ in range(3)))
        elif kind == "kind":
            aid = can_id(rng.randrange(2, 16), fleet, sender)
        else:
            aid = can_id(KIND_STATE, rng.randrange(256), sender)
        return can.Message(arbitration_id=aid, data=bytes(data), is_extended_id=True), \
            "mutated_" + kind
    if u < 0.8:
        return can.Message(arbitration_id=rng.randrange(1 << 29), data=rng.randbytes(rng.randrange(9)),
                           is_extended_id=True), "random_id"
    if u < 0.85:
        return can.Message(arbitration_id=rng.randrange(1 << 11), data=rng.randbytes(rng.randrange(9)),
                           is_extended_id=False), "standard_id"
    if u < 0.9:
        return can.Message(arbitration_id=can_id(rng.choice((KIND_STATE, KIND_HEARTBEAT)), fleet,
                                                 sender),
                           is_remote_frame=True, dlc=rng.randrange(9), is_extended_id=True), "remote"
    if u < 0.95:
        return can.Message(arbitration_id=can_id(KIND_STATE, fleet, sender), is_error_frame=True,
                           data=rng.randbytes(rng.randrange(9)), is_extended_id=True), "error"
    return can.Message(arbitration_id=can_id(KIND_STATE, fleet, sender), is_fd=True,
                       data=rng.randbytes(rng.choice((8, 12, 16, 32, 64))), is_extended_id=True), "fd"


def _passes_filter(m: Any, fleet: int) -> bool:
    from bridge.mesh.can_bus import can_id

    mask = (0x1FF << 20) | (0xFF << 8)
    return bool(m.is_extended_id) and ((m.arbitration_id ^ can_id(0, fleet, 0)) & mask) == 0


def _uncounted_heartbeat(m: Any, fleet: int, local: set[int], listened: set[int]) -> bool:
    """Valid heartbeats of a neighbour change liveliness and touch no counter."""
    from bridge.mesh.can_bus import KIND_HEARTBEAT

    if m.is_remote_frame or m.is_error_frame or m.is_fd or not _passes_filter(m, fleet):
        return False
    aid = m.arbitration_id
    sender = aid & 0xFF
    if (aid >> 16) & 0xF != KIND_HEARTBEAT or sender in local or sender not in listened:
        return False
    d = bytes(m.data)
    return len(d) == 2 and d[1] & 0xE0 == 0xC0 and d[0] in (0, 1)


def fuzz_can(frames: int, seed: int, *, batch: int = 256) -> TargetReport:
    """Fuzz a :class:`CanBus` (virtual interface, in process) serving agent 0, neighbours 1, 2."""
    from bridge.mesh.base import INT16, RESYNC
    from bridge.mesh.can_bus import CanBus, CanConfig, open_can, state_frame

    rep = TargetReport("can")
    rng = random.Random(f"can/{seed}")
    channel = "fuzz" + uuid.UUID(int=rng.getrandbits(128)).hex
    fleet = 7
    bus = CanBus(CanConfig(interface="virtual", channel=channel, fleet_id=fleet,
                           heartbeat_thread=False))
    raw = open_can("virtual", channel)
    kinds: Counter[str] = Counter()
    expected = 0
    t0 = time.perf_counter()
    try:
        bus.attach(0, [1, 2])
        tick = 0
        while rep.frames < frames:
            before = bus.counters
            t_start = time.monotonic()
            n_exp = 0
            for _ in range(batch):
                m, kind = _can_frames(rng, fleet)
                raw.send(m)
                kinds[kind] += 1
                rep.frames += 1
                rep.valid_sent += kind in ("state", "heartbeat")
                if _passes_filter(m, fleet) and not _uncounted_heartbeat(m, fleet, {0}, {1, 2}):
                    n_exp += 1
            try:
                got = bus.poll(0)
                for msg in got:
                    s = msg.x[0] ** 2 + msg.x[1] ** 2 + msg.x[2] ** 2
                    if not (math.isfinite(s) and s < math.pi ** 2):
                        rep.fail(f"poll delivered an invalid state {msg}")
                tick += 1
                bus.wait(0, tick, 0.0)
            except Exception as exc:
                rep.fail(f"poll/wait raised {type(exc).__name__}: {exc}")
            after = bus.counters
            counted = sum(after.values()) - sum(before.values()) \
                - (after.get(RESYNC, 0) - before.get(RESYNC, 0))
            if counted != n_exp:
                rep.fail(f"batch at frame {rep.frames}: {counted} counted of {n_exp} frames "
                         "that passed the filter")
            expected += n_exp
            if time.monotonic() - t_start > BATCH_BOUND_S:
                rep.fail(f"batch at frame {rep.frames} took {time.monotonic() - t_start:.1f} s")
            raw.recv(0.0)  # the bus's own heartbeats, so the raw queue stays short
            while raw.recv(0.0) is not None:
                pass
        rep.wall_s = time.perf_counter() - t0
        ctr = bus.counters
        rep.rejects = {k: v for k, v in ctr.items() if k != "accepted"}
        rep.counters = {"accepted": ctr.get("accepted", 0), "counted_expected": expected,
                        **{f"sent.{k}": n for k, n in sorted(kinds.items())}}
        # clean traffic afterwards: sender 1 continues a fresh sequence and is heard
        x = (0.3, -0.2, 0.1)
        for k in range(12):
            raw.send(state_frame(1, fleet, 100 + k, tick + 1, x))
        deadline = time.monotonic() + 2.0
        got_x = None
        while time.monotonic() < deadline and got_x is None:
            for msg in bus.poll(0):
                if msg.sender == 1 and msg.x == INT16.roundtrip(x):
                    got_x = msg.x
        t_w = time.monotonic()
        bus.wait(0, 1 << 40, 0.05)
        if time.monotonic() - t_w > 1.0:
            rep.fail("wait(timeout=0.05) took more than 1 s after the fuzz")
        if got_x is None:
            rep.fail("a clean state from neighbour 1 was not delivered after the fuzz")
        else:
            rep.notes.append("after the fuzz: a clean state from neighbour 1 is delivered; "
                             "wait() returns within its timeout")
    finally:
        bus.close()
        raw.shutdown()
    return rep


# ---------------------------------------------------------------------------------------------
# Zenoh


def _zenoh_payload(rng: random.Random) -> tuple[bytes, str, int]:
    """A payload for the key of agent 1 or 2 and its label; the int is the key's agent."""
    from bridge.mesh.zenoh_bus import PAYLOAD, encode_state

    key = rng.choice((1, 2))
    u = rng.random()
    x = _rand_x(rng)
    good = encode_state(key, rng.randrange(1 << 32), rng.randrange(-(1 << 63), 1 << 63), x)
    if u < 0.3:
        return good, "valid", key
    if u < 0.4:
        return rng.randbytes(rng.randrange(0, 81)), "random", key
    b = bytearray(good)
    kind = rng.choice(("bitflip", "truncate", "extend", "version", "flags", "sender", "nan", "inf",
                       "huge", "range"))
    if kind == "bitflip":
        for _ in range(rng.randrange(1, 5)):
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
    elif kind == "truncate":
        b = b[: rng.randrange(0, len(b))]
    elif kind == "extend":
        b += rng.randbytes(rng.randrange(1, 40))
    elif kind == "version":
        b[0] = rng.choice([v for v in range(256) if v != 1])
    elif kind == "flags":
        b[1] = rng.randrange(1, 256)
    elif kind == "sender":
        struct.pack_into("<H", b, 2, rng.choice([s for s in (0, 1, 2, 3, 65535) if s != key]))
    else:
        v = {"nan": math.nan, "inf": rng.choice((math.inf, -math.inf)), "huge": 1e300,
             "range": math.pi}[kind]
        xs = list(x)
        xs[rng.randrange(3)] = v
        b = bytearray(PAYLOAD.pack(1, 0, key, rng.randrange(1 << 32), 0, *xs))
    return bytes(b), kind, key


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def fuzz_zenoh_decode(payloads: int, seed: int) -> TargetReport:
    """Random and mutated payloads straight into :func:`decode_state`: each returns a state or
    raises :class:`PayloadError` (whose ``kind`` is a counter name); nothing else."""
    from bridge.mesh.zenoh_bus import PayloadError, decode_state

    rep = TargetReport("zenoh/decode")
    rng = random.Random(f"zenoh-decode/{seed}")
    kinds: Counter[str] = Counter()
    rej: Counter[str] = Counter()
    ok = 0
    t0 = time.perf_counter()
    for _ in range(payloads):
        data, kind, _ = _zenoh_payload(rng)
        kinds[kind] += 1
        rep.frames += 1
        try:
            decode_state(data)
            ok += 1
        except PayloadError as exc:
            rej[exc.kind] += 1
        except Exception as exc:
            rep.fail(f"decode_state({data.hex()}) raised {type(exc).__name__}: {exc}")
    rep.wall_s = time.perf_counter() - t0
    rep.valid_sent = kinds["valid"]
    rep.rejects = dict(rej)
    rep.counters = {"decoded": ok, **{f"sent.{k}": n for k, n in sorted(kinds.items())}}
    return rep


def fuzz_zenoh(payloads: int, seed: int, *, batch: int = 128) -> TargetReport:
    """Random and mutated payloads (and DELETE samples) through a real Zenoh session into a
    :class:`ZenohBus` serving agent 0 (neighbours 1, 2); each batch must be counted in full."""
    import zenoh

    from bridge.mesh.base import RESYNC
    from bridge.mesh.zenoh_bus import ZenohBus, ZenohConfig, alive_key, encode_state, state_key

    rep = TargetReport("zenoh/session")
    rng = random.Random(f"zenoh/{seed}")
    fleet = "fuzz" + uuid.UUID(int=rng.getrandbits(128)).hex[:8]
    port = _free_tcp_port()
    bus = ZenohBus(fleet, ZenohConfig.peer(port), ring_capacity=4 * batch)
    raw: Any = None
    kinds: Counter[str] = Counter()
    try:
        bus.attach(0, [1, 2])
        raw = zenoh.open(ZenohConfig(mode="peer", connect=(f"tcp/127.0.0.1:{port}",)).to_zenoh())
        pubs = {a: raw.declare_publisher(state_key(fleet, a),
                                         congestion_control=zenoh.CongestionControl.BLOCK,
                                         reliability=zenoh.Reliability.RELIABLE) for a in (1, 2)}
        tokens = [raw.liveliness().declare_token(alive_key(fleet, a)) for a in (1, 2)]
        if bus.wait_alive(0, 10.0) != {1, 2}:
            rep.fail("the raw session's agents 1 and 2 never came alive")
            return rep
        # a subscriber must match before the first put (or the first samples go nowhere)
        deadline = time.monotonic() + 10.0
        probe = 0
        while sum(bus.counters.values()) == 0 and time.monotonic() < deadline:
            pubs[1].put(b"")
            probe += 1
            bus.poll(0)
            time.sleep(0.005)
        while sum(bus.counters.values()) < probe and time.monotonic() < deadline:
            bus.poll(0)  # the probes still in flight
            time.sleep(0.001)
        base = bus.counters
        t0 = time.perf_counter()
        tick = 0
        while rep.frames < payloads:
            before = bus.counters
            t_start = time.monotonic()
            n = min(batch, payloads - rep.frames)
            for _ in range(n):
                if rng.random() < 0.02:
                    pubs[rng.choice((1, 2))].delete()
                    kinds["delete"] += 1
                else:
                    data, kind, key = _zenoh_payload(rng)
                    pubs[key].put(data)
                    kinds[kind] += 1
                    rep.valid_sent += kind == "valid"
                rep.frames += 1
            counted = 0
            while True:
                try:
                    for msg in bus.poll(0):
                        s = msg.x[0] ** 2 + msg.x[1] ** 2 + msg.x[2] ** 2
                        if not (math.isfinite(s) and s < math.pi ** 2):
                            rep.fail(f"poll delivered an invalid state {msg}")
                except Exception as exc:
                    rep.fail(f"poll raised {type(exc).__name__}: {exc}")
                    break
                after = bus.counters
                counted = sum(after.values()) - sum(before.values()) \
                    - (after.get(RESYNC, 0) - before.get(RESYNC, 0))
                if counted >= n or time.monotonic() - t_start > BATCH_BOUND_S:
                    break
                time.sleep(0.0002)
            if counted != n:
                rep.fail(f"batch at payload {rep.frames}: {counted} counted of {n} sent")
            tick += 1
            try:
                bus.wait(0, tick, 0.0)
            except Exception as exc:
                rep.fail(f"wait raised {type(exc).__name__}: {exc}")
        rep.wall_s = time.perf_counter() - t0
        ctr = bus.counters
        rep.rejects = {k: v - base.get(k, 0) for k, v in ctr.items() if k != "accepted"}
        rep.counters = {"accepted": ctr.get("accepted", 0) - base.get("accepted", 0),
                        **{f"sent.{k}": n for k, n in sorted(kinds.items())}}
        rep.notes.append(f"{probe} empty probe put(s) before the run (counted as length, "
                         "not in the figures)")
        # clean afterwards: a fresh stream of sender 2 is heard exactly
        x = (0.5, 0.25, -0.125)
        for k in range(8):
            pubs[2].put(encode_state(2, (1 << 31) + k, tick + 1, x))
        deadline = time.monotonic() + 5.0
        seen = False
        while time.monotonic() < deadline and not seen:
            seen = any(m.sender == 2 and m.x == x for m in bus.poll(0))
            time.sleep(0.001)
        if not seen:
            rep.fail("a clean state from neighbour 2 was not delivered after the fuzz")
        else:
            rep.notes.append("after the fuzz: a clean state from neighbour 2 is delivered exactly")
        del tokens
    finally:
        bus.close()
        if raw is not None:
            raw.close()
    return rep


# ---------------------------------------------------------------------------------------------
# Fleet


def fuzz_fleet(ticks: int, seed: int, *, per_tick: int = 4) -> TargetReport:
    """A 3-agent lockstep fleet (``paper-global``, implicit step, loopback mesh, in process)
    with ``per_tick`` fuzz datagrams sent to every vehicle's ground-station port between ticks
    (valid frames restricted so they leave the fleet's behaviour unchanged). The trajectory must
    equal the reference fleet's bit for bit, and the disagreement must shrink."""
    import numpy as np

    from bridge.mesh.loopback import LoopbackBus, LoopbackHub
    from fta_hil.core import so3
    from fta_hil.core.metrics import max_pairwise_disagreement
    from fta_hil.core.protocols import Discretisation
    from fta_hil.core.scenarios import build_scenario
    from fta_hil.fleet.launch import reference_for
    from fta_hil.fleet.spec import PortPlan, spec_from_scenario
    from fta_hil.fleet.workers import LockstepWorker

    rep = TargetReport("fleet/gcs")
    rng = random.Random(f"fleet/{seed}")
    sc = build_scenario("paper-global")
    proto = sc.protocol.with_discretisation(Discretisation("implicit"))
    spec = spec_from_scenario(sc, duration=ticks * 0.01, dt=0.01, ports=PortPlan.free(3, seed=seed),
                              protocol=proto, tlog=False)
    hub = LoopbackHub()
    bus = LoopbackBus(hub)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender.bind(("127.0.0.1", 0))
    t0 = time.perf_counter()
    try:
        with LockstepWorker(spec, [0, 1, 2], cast(Any, bus)) as w:
            fz = [MavFuzzer(rng, a.i + 1, safe=True, params=a.store) for a in w.agents]
            ports = [a.vehicle.gcs.udp.port for a in w.agents]
            for a in w.agents:
                a.vehicle.gcs.udp.set_buffer_sizes(_BIG_BUFFERS)
            for r, a in enumerate(w.agents):
                w.q[0, r] = a.plant.q
            for _ in range(spec.steps):
                for f, p in zip(fz, ports, strict=True):
                    for _ in range(per_tick):
                        d = f.datagram()
                        sender.sendto(d.data, ("127.0.0.1", p))
                        rep.frames += d.frames
                        rep.datagrams += 1
                        rep.valid_sent += len(d.valid)
                t_start = time.monotonic()
                try:
                    w.step()
                except Exception as exc:
                    rep.fail(f"tick {w.tick}: step raised {type(exc).__name__}: {exc}")
                    break
                if time.monotonic() - t_start > BATCH_BOUND_S:
                    rep.fail(f"tick {w.tick} took {time.monotonic() - t_start:.1f} s")
            for a in w.agents:
                a.vehicle.poll(only="gcs")
            rep.wall_s = time.perf_counter() - t0
            c = [a.vehicle.counters for a in w.agents]
            rep.rejects = {"vehicle.bad_frames": sum(x.bad_frames for x in c),
                           "vehicle.wrong_target": sum(x.wrong_target for x in c),
                           "vehicle.setpoints_rejected": sum(x.setpoints_rejected for x in c),
                           "vehicle.params_rejected": sum(x.params_rejected for x in c),
                           "vehicle.unsupported_commands": sum(x.unsupported_commands for x in c)}
            rep.counters = {"ticks": w.tick, "params_set": sum(x.params_set for x in c),
                            "commands": sum(x.commands for x in c)}
            for a in w.agents:
                bad = _param_violations(a.store)
                if bad:
                    rep.fail(f"agent {a.i}: " + "; ".join(bad))
            if w.tick == spec.steps:
                q = w.q
                ref = reference_for(spec)
                equal = bool(np.array_equal(q, ref))
                x = so3.quat_log(q, libm=True)
                dis0 = max_pairwise_disagreement(x[0])
                dis1 = max_pairwise_disagreement(x[-1])
                rep.counters["bit_equal_to_reference"] = int(equal)
                rep.notes.append(f"disagreement {dis0:.3f} rad at t = 0 -> {dis1:.2e} rad at "
                                 f"t = {spec.steps * spec.dt:g} s; trajectory "
                                 f"{'equals' if equal else 'DIFFERS from'} the reference bit for bit"
                                 + ("" if equal else
                                    f" (max diff {float(np.max(np.abs(q - ref))):.3g})"))
                if not equal:
                    rep.fail("the fuzzed fleet's trajectory differs from the reference")
                if not dis1 < 0.05 * dis0:
                    rep.fail(f"final disagreement {dis1:.3g} rad is not small "
                             f"(initial {dis0:.3g} rad)")
    finally:
        sender.close()
        bus.close()
    return rep


# ---------------------------------------------------------------------------------------------
# The benchmark


def run_fuzz(*, quick: bool = False, seed: int = 0, count: int | None = None,
             out: Callable[[str], None] = print) -> FuzzReport:
    """The whole fuzz: ``count`` MAVLink frames (default 10**6, ``quick`` 2*10**4) split
    40/40/20 over the vehicle's offboard and ground-station ports and an offboard link, a tenth
    of that (at most 10**5) CAN frames and Zenoh payloads (into the decoder and through a
    session), then the fleet phase."""
    counts = dict(QUICK_COUNTS if quick else FULL_COUNTS)
    if count is not None:
        if count < 10:
            raise ValueError(f"count = {count!r}; allowed: >= 10 MAVLink frames")
        counts["mavlink"] = count
        counts["can"] = min(10**5, max(100, count // 10))
        counts["zenoh"] = min(10**5, max(100, count // 10))
    n = counts["mavlink"]
    t0 = time.perf_counter()
    reps: list[TargetReport] = []
    steps: list[tuple[str, Callable[[], TargetReport]]] = [
        ("vehicle/offboard", lambda: fuzz_vehicle(n * 2 // 5, seed, link="offboard")),
        ("vehicle/gcs", lambda: fuzz_vehicle(n * 2 // 5, seed, link="gcs")),
        ("offboard-link", lambda: fuzz_offboard(n - 2 * (n * 2 // 5), seed)),
        ("can", lambda: fuzz_can(counts["can"], seed)),
        ("zenoh/decode", lambda: fuzz_zenoh_decode(counts["zenoh"], seed)),
        ("zenoh/session", lambda: fuzz_zenoh(counts["zenoh"], seed)),
        ("fleet/gcs", lambda: fuzz_fleet(counts["fleet_ticks"], seed)),
    ]
    for name, fn in steps:
        out(f"fuzzing {name} ...")
        try:
            r = fn()
        except Exception as exc:  # the harness itself failed: a failed target, not a traceback
            r = TargetReport(name)
            r.fail(f"{type(exc).__name__}: {exc}")
        reps.append(r)
        out(f"  {r.frames} frames in {r.wall_s:.2f} s: {'ok' if r.ok else 'FAIL'}")
    return FuzzReport(seed, reps, time.perf_counter() - t0)

"""Seeded MAVLink frames for the fuzz targets: valid frames of the messages a ground station, an
offboard computer or a vehicle sends, their mutations, garbage, and the oracle that says which
frames a receiver must find (:func:`accepted_end`, :func:`defuse`).

Message ids and payload layouts are those of pymavlink's ``common`` dialect (its message classes'
``id`` and ``unpacker``): the frames are the ones a pymavlink peer sends.
"""

from __future__ import annotations

import math
import random
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mav2

from bridge.mavlink.codec import COMMON_CRC_EXTRAS, crc_x25
from firmware_model.params import PARAMS

__all__ = [
    "HANDLED",
    "LINK_READ",
    "Datagram",
    "MavFuzzer",
    "accepted_end",
    "defuse",
    "mav1_frame",
    "mav2_frame",
    "rand_state",
]

LINK_READ = 8192
"""Bytes a link reads per datagram (``bridge.net.UdpLink.MAX_DATAGRAM``)."""

_MAP = mav2.mavlink_map
# the messages generated: pymavlink's classes hold each one's id and payload struct
_HEARTBEAT = mav2.MAVLink_heartbeat_message
_PARAM_REQUEST_READ = mav2.MAVLink_param_request_read_message
_PARAM_REQUEST_LIST = mav2.MAVLink_param_request_list_message
_PARAM_SET = mav2.MAVLink_param_set_message
_ATTITUDE_QUATERNION = mav2.MAVLink_attitude_quaternion_message
_MISSION_REQUEST_LIST = mav2.MAVLink_mission_request_list_message
_COMMAND_LONG = mav2.MAVLink_command_long_message
_SET_ATTITUDE_TARGET = mav2.MAVLink_set_attitude_target_message
_FTP = mav2.MAVLink_file_transfer_protocol_message

#: Message ids the vehicle acts on (their ``by_type`` counts are checked exactly).
HANDLED = ("SET_ATTITUDE_TARGET", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET",
           "COMMAND_LONG", "FILE_TRANSFER_PROTOCOL", "MISSION_REQUEST_LIST")
_KNOWN_IDS = tuple(sorted(COMMON_CRC_EXTRAS))
_UNKNOWN_V2_IDS = tuple(i for i in range(1, 70000) if i not in COMMON_CRC_EXTRAS)[-2000:]

_S_F32 = struct.Struct("<f")
_S_I32 = struct.Struct("<i")


def rand_state(rng: random.Random) -> tuple[float, float, float]:
    """A valid neighbour state (|x| < pi): components in [-1.7, 1.7]."""
    return (rng.uniform(-1.7, 1.7), rng.uniform(-1.7, 1.7), rng.uniform(-1.7, 1.7))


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
        p = _SET_ATTITUDE_TARGET.unpacker.pack(ms, *q, *rates, self.f32(), self._target(), r.randrange(256),
                                        mask)
        return _SET_ATTITUDE_TARGET.id, p, self.sysid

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
        p = _PARAM_SET.unpacker.pack(value, self._target(), r.choice((1, 0, r.randrange(256))), name[:16],
                              ptype)
        return _PARAM_SET.id, p, self.sysid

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
        p = _COMMAND_LONG.unpacker.pack(*params, cmd, self._target(), r.choice((1, 0, r.randrange(256))),
                                 r.randrange(256))
        return _COMMAND_LONG.id, p, self.sysid

    def _param_request_read(self) -> tuple[int, bytes, int]:
        r = self.rng
        idx = r.choice((-1, r.randrange(len(PARAMS)), r.randrange(-32768, 32768)))
        p = _PARAM_REQUEST_READ.unpacker.pack(idx, self._target(), r.randrange(256), self._name()[:16])
        return _PARAM_REQUEST_READ.id, p, self.sysid

    def _param_request_list(self) -> tuple[int, bytes, int]:
        return _PARAM_REQUEST_LIST.id, _PARAM_REQUEST_LIST.unpacker.pack(self._target(), 1), self.sysid

    def _ftp(self) -> tuple[int, bytes, int]:
        r = self.rng
        body = r.randbytes(r.randrange(0, 252))
        if body and r.random() < 0.5:  # plausible opcodes (open, read, list, ...)
            body = body[:3] + bytes((r.choice((0, 1, 3, 4, 5, 6, 7, 15, 255)),)) + body[4:]
        p = _FTP.unpacker.pack(r.randrange(256), self._target(), r.randrange(256), *body.ljust(251, b"\0"))
        return _FTP.id, p, self.sysid

    def _mission_request_list(self) -> tuple[int, bytes, int]:
        r = self.rng
        p = _MISSION_REQUEST_LIST.unpacker.pack(self._target(), r.randrange(256), r.randrange(256))
        return _MISSION_REQUEST_LIST.id, p, self.sysid

    def _heartbeat(self) -> tuple[int, bytes, int]:
        r = self.rng
        p = _HEARTBEAT.unpacker.pack(r.randrange(1 << 32), r.randrange(256), r.randrange(256),
                              r.randrange(256), r.randrange(256), r.choice((3, r.randrange(256))))
        return _HEARTBEAT.id, p, self.sysid

    def _attitude_quaternion(self) -> tuple[int, bytes, int]:
        r = self.rng
        vals = [self.f32() for _ in range(11)]
        return _ATTITUDE_QUATERNION.id, _ATTITUDE_QUATERNION.unpacker.pack(r.randrange(1 << 32), *vals), \
            self.sysid

    def _other_known(self) -> tuple[int, bytes, int]:
        """A frame of another id of the common dialect with a random payload (not the messages
        the target acts on: a random COMMAND_LONG is generated by its own generator)."""
        r = self.rng
        while True:
            mid = r.choice(_KNOWN_IDS)
            if _MAP[mid].msgname not in HANDLED and mid != _ATTITUDE_QUATERNION.id:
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
                b = bytearray(mav2_frame(_HEARTBEAT.id, bytes(9)))
            b[2] = r.randrange(1, 128) << 1 | (b[2] & 1)
        elif kind == "magic":
            b[0] = r.choice([x for x in range(256) if x not in (0xFD, 0xFE)])
        elif kind == "signed_no_sig":
            if b[0] != 0xFD or b[2] & 1:
                frame = mav2_frame(_HEARTBEAT.id, r.randbytes(9))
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
        defuse(parts, kinds, r)
        # a frame of an unknown id is not a reject for every reader (an offboard link ignores
        # other dialects' traffic; the vehicle counts it as bad): it alone makes no "corrupt"
        corrupt = any(k not in ("valid", "unknown_msgid") for k in kinds)
        return Datagram(b"".join(parts), n, valid, corrupt, kinds)

    def _oversized(self) -> Datagram:
        r = self.rng
        size = r.randrange(LINK_READ + 1, LINK_READ + LINK_READ // 2)
        parts: list[bytes] = []
        valid: list[tuple[str, int, bool]] = []
        total = 0
        corrupt = False
        while total < size:
            f, name, sysid, signed = self.valid_frame()
            if total + len(f) <= LINK_READ:
                valid.append((name, sysid, signed))
            elif total < LINK_READ:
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


def defuse(parts: list[bytes], kinds: list[str], r: random.Random) -> None:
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

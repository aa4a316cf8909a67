"""A minimal MAVLink 2 codec for an on-board controller: the few messages it needs, no more.

Parses HEARTBEAT (#0), ATTITUDE_QUATERNION (#31: the vehicle's own and the neighbours' relayed
ones, told apart by the frame's source system id) and COMMAND_ACK (#77); encodes HEARTBEAT (as
an onboard computer: MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, as PX4's companion
computers send it), SET_ATTITUDE_TARGET (#82, body rates only: type_mask 64 | 128 ignores thrust
and attitude, the identity quaternion and zero thrust on the wire, as the fleet's offboard link
sends it) and COMMAND_LONG (#76; helpers for PX4's handshake: DO_SET_MODE 176 to OFFBOARD,
COMPONENT_ARM_DISARM 400).

Frame (MAVLink 2): ``0xFD, len, incompat_flags, compat_flags, seq, sysid, compid, msgid (3 bytes,
little-endian)``, the payload, then the CRC-16/MCRF4XX (X.25) of everything after the magic
byte followed by the message's ``crc_extra``, little-endian; with incompat flag 0x01 a 13-byte
signature follows. The encoder drops the payload's trailing zero bytes (keeping at least one);
the parser zero-extends a short payload back to the message's length and ignores bytes past it
(a newer dialect's extensions). ``crc_extra``, lengths and field orders are constants here,
checked against pymavlink's ``common`` dialect by the tests, never read at run time.

:class:`Parser` is a streaming parser over one fixed buffer (a ``bytearray`` made once)::

    p = Parser()
    off = 0
    while off < len(chunk):                # any chunking: bytes, datagrams, split frames
        off += p.feed(chunk, off)          # copies what fits; never more than the buffer
        m = p.poll()
        while m != NONE:                   # the fields are valid until the next poll()
            if m == MSG_ATTITUDE_QUATERNION and p.sysid == vehicle_sysid:
                a = p.attitude             # a.q (w, x, y, z), a.rates, a.time_boot_ms
            m = p.poll()

``poll`` decodes into objects made at construction (:attr:`Parser.heartbeat`,
:attr:`Parser.attitude`, :attr:`Parser.ack`; the header in :attr:`Parser.sysid` and friends)
and returns the message id, or :data:`NONE` when no complete frame is buffered. It never
raises on malformed input. Resynchronisation: a frame of a message decoded here is accepted
only when its CRC matches; a rejected candidate costs one byte and the scan resumes at the next
magic byte, so a good frame right after a corrupt one is found. MAVLink 1 frames of these
three messages are CRC-checked too, then skipped (counted). A frame that cannot be checked
(another message: its ``crc_extra`` is not known here) is skipped whole only when it starts
where the previous frame ended (no byte skipped in between; true at the start) and a magic
byte follows it; otherwise it is scanned through as garbage. So garbage can hide good frames
only when it starts with a magic byte right after a frame and a magic byte sits where its
claimed length ends. The buffer (:data:`RX_CAPACITY`, at least :data:`MIN_CAPACITY`) holds the
longest frame and the byte after it, so every frame can be decided. Signed frames are decoded
like unsigned ones and their signature is skipped, **not verified**
(:attr:`Parser.incompat_flags` says a frame was signed): a link that requires signing must not
trust this parser. Every byte fed is accounted for: in a
decoded frame, a skipped frame (:attr:`Parser.unknown`, :attr:`Parser.mavlink1`),
:attr:`Parser.skipped_bytes`, or still buffered (:attr:`Parser.pending`).

:class:`Writer` encodes into its own ``bytearray`` (:attr:`Writer.buf`) and returns the frame's
length; each frame takes the link's next sequence number (one writer per link).

Portable: imports only ``array`` and ``struct``; no module-level state. Allocations per frame
are stated and measured in docs/firmware.md.
"""

import array
import struct

NONE = -1  # Parser.poll: no complete frame buffered

MAGIC_V2 = 0xFD
MAGIC_V1 = 0xFE
INCOMPAT_SIGNED = 0x01  # the only incompat flag MAVLink 2 defines
HEADER_LEN = 10  # MAVLink 2 header, magic byte included
HEADER_LEN_V1 = 6
CRC_LEN = 2
SIGNATURE_LEN = 13
#: the longest frame on the wire: a signed MAVLink 2 frame with a 255-byte payload
MAX_FRAME_LEN = HEADER_LEN + 255 + CRC_LEN + SIGNATURE_LEN  # 280
#: the smallest parser buffer: one longest frame and the byte after it (a frame that cannot be
#: CRC-checked is skipped whole only when a magic byte follows it)
MIN_CAPACITY = MAX_FRAME_LEN + 1
#: the parser's default buffer: the smallest plus room, so a datagram of several frames is
#: taken in one copy and the buffer is compacted rarely
RX_CAPACITY = 512

# message ids
MSG_HEARTBEAT = 0
MSG_ATTITUDE_QUATERNION = 31
MSG_COMMAND_LONG = 76
MSG_COMMAND_ACK = 77
MSG_SET_ATTITUDE_TARGET = 82

# crc_extra, the full MAVLink 2 payload length (extensions included) and the MAVLink 1 length
# (base fields only) of each message, and its fields in wire order with their struct codes
CRC_HEARTBEAT = 50
LEN_HEARTBEAT = 9
LEN1_HEARTBEAT = 9
WIRE_HEARTBEAT = (("custom_mode", "I"), ("type", "B"), ("autopilot", "B"), ("base_mode", "B"),
                  ("system_status", "B"), ("mavlink_version", "B"))
CRC_ATTITUDE_QUATERNION = 246
LEN_ATTITUDE_QUATERNION = 48
LEN1_ATTITUDE_QUATERNION = 32
WIRE_ATTITUDE_QUATERNION = (("time_boot_ms", "I"), ("q1", "f"), ("q2", "f"), ("q3", "f"),
                            ("q4", "f"), ("rollspeed", "f"), ("pitchspeed", "f"),
                            ("yawspeed", "f"), ("repr_offset_q", "4f"))
CRC_COMMAND_ACK = 143
LEN_COMMAND_ACK = 10
LEN1_COMMAND_ACK = 3
WIRE_COMMAND_ACK = (("command", "H"), ("result", "B"), ("progress", "B"), ("result_param2", "i"),
                    ("target_system", "B"), ("target_component", "B"))
CRC_COMMAND_LONG = 152
LEN_COMMAND_LONG = 33
LEN1_COMMAND_LONG = 33
WIRE_COMMAND_LONG = (("param1", "f"), ("param2", "f"), ("param3", "f"), ("param4", "f"),
                     ("param5", "f"), ("param6", "f"), ("param7", "f"), ("command", "H"),
                     ("target_system", "B"), ("target_component", "B"), ("confirmation", "B"))
CRC_SET_ATTITUDE_TARGET = 49
LEN_SET_ATTITUDE_TARGET = 39  # pymavlink's dialect: no thrust_body extension
LEN1_SET_ATTITUDE_TARGET = 39
WIRE_SET_ATTITUDE_TARGET = (("time_boot_ms", "I"), ("q", "4f"), ("body_roll_rate", "f"),
                            ("body_pitch_rate", "f"), ("body_yaw_rate", "f"), ("thrust", "f"),
                            ("target_system", "B"), ("target_component", "B"), ("type_mask", "B"))

#: (name, msgid, crc_extra, MAVLink 2 length, MAVLink 1 length, wire fields) of every message here
MESSAGES = (
    ("HEARTBEAT", MSG_HEARTBEAT, CRC_HEARTBEAT, LEN_HEARTBEAT, LEN1_HEARTBEAT, WIRE_HEARTBEAT),
    ("ATTITUDE_QUATERNION", MSG_ATTITUDE_QUATERNION, CRC_ATTITUDE_QUATERNION,
     LEN_ATTITUDE_QUATERNION, LEN1_ATTITUDE_QUATERNION, WIRE_ATTITUDE_QUATERNION),
    ("COMMAND_LONG", MSG_COMMAND_LONG, CRC_COMMAND_LONG, LEN_COMMAND_LONG, LEN1_COMMAND_LONG,
     WIRE_COMMAND_LONG),
    ("COMMAND_ACK", MSG_COMMAND_ACK, CRC_COMMAND_ACK, LEN_COMMAND_ACK, LEN1_COMMAND_ACK,
     WIRE_COMMAND_ACK),
    ("SET_ATTITUDE_TARGET", MSG_SET_ATTITUDE_TARGET, CRC_SET_ATTITUDE_TARGET,
     LEN_SET_ATTITUDE_TARGET, LEN1_SET_ATTITUDE_TARGET, WIRE_SET_ATTITUDE_TARGET),
)

# the largest frame the writer makes (SET_ATTITUDE_TARGET, unsigned, untruncated)
TX_CAPACITY = HEADER_LEN + LEN_SET_ATTITUDE_TARGET + CRC_LEN

# enums (MAVLink common)
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
MAV_COMP_ID_AUTOPILOT1 = 1
MAV_COMP_ID_ONBOARD_COMPUTER = 191
MAVLINK_VERSION = 3  # HEARTBEAT.mavlink_version
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_RESULT_ACCEPTED = 0
PX4_CUSTOM_MAIN_MODE_OFFBOARD = 6
#: SET_ATTITUDE_TARGET type_mask: ignore thrust (64) and attitude (128): body rates only
TYPE_MASK_BODY_RATES = 64 | 128

_FLT_MAX = 3.4028234663852886e38  # the largest finite float32
_NEG_FLT_MAX = -3.4028234663852886e38  # (a literal: negating at run time allocates a float)
_U32_MAX = 0xFFFFFFFF

#: CRC-16/MCRF4XX table (reflected polynomial 0x8408); a test recomputes it bit by bit
_X25 = (
    0x0000, 0x1189, 0x2312, 0x329B, 0x4624, 0x57AD, 0x6536, 0x74BF, 0x8C48, 0x9DC1, 0xAF5A, 0xBED3,
    0xCA6C, 0xDBE5, 0xE97E, 0xF8F7, 0x1081, 0x0108, 0x3393, 0x221A, 0x56A5, 0x472C, 0x75B7, 0x643E,
    0x9CC9, 0x8D40, 0xBFDB, 0xAE52, 0xDAED, 0xCB64, 0xF9FF, 0xE876, 0x2102, 0x308B, 0x0210, 0x1399,
    0x6726, 0x76AF, 0x4434, 0x55BD, 0xAD4A, 0xBCC3, 0x8E58, 0x9FD1, 0xEB6E, 0xFAE7, 0xC87C, 0xD9F5,
    0x3183, 0x200A, 0x1291, 0x0318, 0x77A7, 0x662E, 0x54B5, 0x453C, 0xBDCB, 0xAC42, 0x9ED9, 0x8F50,
    0xFBEF, 0xEA66, 0xD8FD, 0xC974, 0x4204, 0x538D, 0x6116, 0x709F, 0x0420, 0x15A9, 0x2732, 0x36BB,
    0xCE4C, 0xDFC5, 0xED5E, 0xFCD7, 0x8868, 0x99E1, 0xAB7A, 0xBAF3, 0x5285, 0x430C, 0x7197, 0x601E,
    0x14A1, 0x0528, 0x37B3, 0x263A, 0xDECD, 0xCF44, 0xFDDF, 0xEC56, 0x98E9, 0x8960, 0xBBFB, 0xAA72,
    0x6306, 0x728F, 0x4014, 0x519D, 0x2522, 0x34AB, 0x0630, 0x17B9, 0xEF4E, 0xFEC7, 0xCC5C, 0xDDD5,
    0xA96A, 0xB8E3, 0x8A78, 0x9BF1, 0x7387, 0x620E, 0x5095, 0x411C, 0x35A3, 0x242A, 0x16B1, 0x0738,
    0xFFCF, 0xEE46, 0xDCDD, 0xCD54, 0xB9EB, 0xA862, 0x9AF9, 0x8B70, 0x8408, 0x9581, 0xA71A, 0xB693,
    0xC22C, 0xD3A5, 0xE13E, 0xF0B7, 0x0840, 0x19C9, 0x2B52, 0x3ADB, 0x4E64, 0x5FED, 0x6D76, 0x7CFF,
    0x9489, 0x8500, 0xB79B, 0xA612, 0xD2AD, 0xC324, 0xF1BF, 0xE036, 0x18C1, 0x0948, 0x3BD3, 0x2A5A,
    0x5EE5, 0x4F6C, 0x7DF7, 0x6C7E, 0xA50A, 0xB483, 0x8618, 0x9791, 0xE32E, 0xF2A7, 0xC03C, 0xD1B5,
    0x2942, 0x38CB, 0x0A50, 0x1BD9, 0x6F66, 0x7EEF, 0x4C74, 0x5DFD, 0xB58B, 0xA402, 0x9699, 0x8710,
    0xF3AF, 0xE226, 0xD0BD, 0xC134, 0x39C3, 0x284A, 0x1AD1, 0x0B58, 0x7FE7, 0x6E6E, 0x5CF5, 0x4D7C,
    0xC60C, 0xD785, 0xE51E, 0xF497, 0x8028, 0x91A1, 0xA33A, 0xB2B3, 0x4A44, 0x5BCD, 0x6956, 0x78DF,
    0x0C60, 0x1DE9, 0x2F72, 0x3EFB, 0xD68D, 0xC704, 0xF59F, 0xE416, 0x90A9, 0x8120, 0xB3BB, 0xA232,
    0x5AC5, 0x4B4C, 0x79D7, 0x685E, 0x1CE1, 0x0D68, 0x3FF3, 0x2E7A, 0xE70E, 0xF687, 0xC41C, 0xD595,
    0xA12A, 0xB0A3, 0x8238, 0x93B1, 0x6B46, 0x7ACF, 0x4854, 0x59DD, 0x2D62, 0x3CEB, 0x0E70, 0x1FF9,
    0xF78F, 0xE606, 0xD49D, 0xC514, 0xB1AB, 0xA022, 0x92B9, 0x8330, 0x7BC7, 0x6A4E, 0x58D5, 0x495C,
    0x3DE3, 0x2C6A, 0x1EF1, 0x0F78,
)


def crc_x25(data: "bytes | bytearray | memoryview", start: int, end: int, crc: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX (MAVLink's X.25 checksum) of ``data[start:end]``, continuing from ``crc``
    (``0xFFFF`` starts one). Allocates nothing."""
    t = _X25
    i = start
    while i < end:
        crc = (crc >> 8) ^ t[(crc ^ data[i]) & 0xFF]
        i += 1
    return crc


def crc_extra_of(msgid: int) -> int:
    """``crc_extra`` of a message this module decodes or encodes, else ``-1``."""
    if msgid == MSG_ATTITUDE_QUATERNION:
        return CRC_ATTITUDE_QUATERNION
    if msgid == MSG_HEARTBEAT:
        return CRC_HEARTBEAT
    if msgid == MSG_COMMAND_ACK:
        return CRC_COMMAND_ACK
    if msgid == MSG_COMMAND_LONG:
        return CRC_COMMAND_LONG
    if msgid == MSG_SET_ATTITUDE_TARGET:
        return CRC_SET_ATTITUDE_TARGET
    return -1


class Heartbeat:
    """The last HEARTBEAT decoded (fields as MAVLink names them)."""

    def __init__(self) -> None:
        self.type = 0  # MAV_TYPE
        self.autopilot = 0  # MAV_AUTOPILOT
        self.base_mode = 0  # MAV_MODE_FLAG bits
        self.custom_mode = 0  # PX4: main << 16 | sub << 24
        self.system_status = 0  # MAV_STATE
        self.mavlink_version = 0


class CommandAck:
    """The last COMMAND_ACK decoded."""

    def __init__(self) -> None:
        self.command = 0  # MAV_CMD
        self.result = 0  # MAV_RESULT (0: accepted)
        self.progress = 0
        self.result_param2 = 0  # int32
        self.target_system = 0
        self.target_component = 0


class AttitudeQuaternion:
    """The last ATTITUDE_QUATERNION decoded: the vehicle's own or a neighbour's relayed one (the
    frame's source system id, :attr:`Parser.sysid`, says which). Body FRD to NED, float32 on the
    wire, held here as doubles."""

    def __init__(self) -> None:
        self.time_boot_ms = 0
        self.q = array.array("d", [1.0, 0.0, 0.0, 0.0])  # q1..q4 = w, x, y, z
        self.rates = array.array("d", [0.0, 0.0, 0.0])  # rollspeed, pitchspeed, yawspeed, rad/s
        self.repr_offset_q = array.array("d", [0.0, 0.0, 0.0, 0.0])  # zeros when not sent


class Parser:
    """Streaming MAVLink parser over a fixed buffer of ``capacity`` bytes (at least
    :data:`MIN_CAPACITY`: any frame and the byte after it fit, so any frame can be decided).

    Counters (all bytes and frames since construction):

    * ``frames``: frames decoded and handed out by :meth:`poll` (``signed`` of them signed);
    * ``crc_errors``: candidates of a message known here whose CRC did not match;
    * ``length_errors``: candidates whose length cannot be right (a MAVLink 2 frame with an
      empty payload, a MAVLink 1 frame of a known message with another length);
    * ``flag_errors``: MAVLink 2 candidates with incompat flags other than 0x01 (which a
      receiver must drop);
    * ``unknown``: MAVLink 2 frames of other messages, skipped whole;
    * ``mavlink1``: MAVLink 1 frames, skipped whole;
    * ``signed``: signed frames decoded or skipped (signatures are not verified);
    * ``skipped_bytes``: bytes dropped while resynchronising (garbage, and one byte per
      rejected candidate);
    * ``frame_bytes``: bytes of the frames decoded or skipped whole;
    * ``fed``: bytes taken by :meth:`feed` (always ``frame_bytes + skipped_bytes + pending``).
    """

    def __init__(self, capacity: object = RX_CAPACITY) -> None:  # object: validated here
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < MIN_CAPACITY:
            raise ValueError("capacity = " + repr(capacity) + "; allowed: integer >= "
                             + str(MIN_CAPACITY))
        self.capacity = capacity
        self.buf = bytearray(capacity)
        self._mv = memoryview(self.buf)
        self._pl = bytearray(LEN_ATTITUDE_QUATERNION)  # a short payload, zero-extended
        self._r = 0  # first byte not yet consumed
        self._w = 0  # end of the bytes fed
        self._synced = True  # no byte skipped since the last frame accepted (or the start)
        # the last frame decoded
        self.msgid = NONE
        self.sysid = 0
        self.compid = 0
        self.seq = 0
        self.incompat_flags = 0  # 0x01: it was signed (signature not verified)
        self.payload_len = 0  # as on the wire (before zero extension)
        self.heartbeat = Heartbeat()
        self.attitude = AttitudeQuaternion()
        self.ack = CommandAck()
        # counters
        self.frames = 0
        self.crc_errors = 0
        self.length_errors = 0
        self.flag_errors = 0
        self.unknown = 0
        self.mavlink1 = 0
        self.signed = 0
        self.skipped_bytes = 0
        self.frame_bytes = 0
        self.fed = 0

    @property
    def pending(self) -> int:
        """Bytes fed and not yet consumed (a frame still incomplete, or not yet polled)."""
        return self._w - self._r

    def feed(self, data: "bytes | bytearray | memoryview", start: int = 0, end: int = -1) -> int:
        """Copy ``data[start:end]`` (``end`` < 0: to the end of ``data``) into the buffer, as
        much as fits; return how many bytes were taken (0 when the buffer is full of frames not
        yet polled). Poll between feeds. With ``end`` (a port's fixed buffer holding ``end``
        bytes) a part is copied byte by byte: nothing is allocated."""
        size = len(data)
        if end < 0 or end > size:
            end = size
        n = end - start
        if n <= 0:
            return 0
        cap = self.capacity
        w = self._w
        if n > cap - w and self._r > 0:
            self._compact()
            w = self._w
        k = cap - w
        if k > n:
            k = n
        if k <= 0:
            return 0
        if start == 0 and k == size:
            self.buf[w:w + k] = data
        elif end < size:  # a fixed buffer: a slice or a memoryview of it would be allocated
            buf = self.buf
            i = 0
            while i < k:
                buf[w + i] = data[start + i]
                i += 1
        else:
            self.buf[w:w + k] = memoryview(data)[start:start + k]
        self._w = w + k
        self.fed += k
        return k

    def _compact(self) -> None:
        """Move the unconsumed bytes to the front of the buffer."""
        buf = self.buf
        r = self._r
        m = self._w - r
        if m <= r:  # source and destination do not overlap
            buf[0:m] = self._mv[r:r + m]
        else:
            i = 0
            while i < m:
                buf[i] = buf[r + i]
                i += 1
        self._r = 0
        self._w = m

    def reset(self) -> None:
        """Drop the buffered bytes (counted as skipped); the counters stay."""
        self.skipped_bytes += self._w - self._r
        self._r = 0
        self._w = 0
        self._synced = True

    def poll(self) -> int:
        """Decode the next complete frame of a message known here; return its message id
        (:data:`MSG_HEARTBEAT`, :data:`MSG_ATTITUDE_QUATERNION` or :data:`MSG_COMMAND_ACK`), or
        :data:`NONE` when the buffer holds no complete frame. Frames of other messages (and of
        MAVLink 1, and corrupt candidates) are consumed on the way, counted, never raised on."""
        buf = self.buf
        r = self._r
        w = self._w
        synced = self._synced
        while True:
            s = r
            while r < w:
                b = buf[r]
                if MAGIC_V2 <= b <= MAGIC_V1:  # 0xFD or 0xFE (a tuple would be allocated)
                    break
                r += 1
            if r > s:
                self.skipped_bytes += r - s
                synced = False
            if r >= w:
                self._r = 0
                self._w = 0
                self._synced = synced
                return NONE
            avail = w - r
            if buf[r] == MAGIC_V2:
                if avail < HEADER_LEN:
                    break
                plen = buf[r + 1]
                flags = buf[r + 2]
                if flags & 0xFE:
                    self.flag_errors += 1
                elif plen == 0:
                    self.length_errors += 1
                else:
                    msgid = buf[r + 7] | buf[r + 8] << 8 | buf[r + 9] << 16
                    total = HEADER_LEN + plen + CRC_LEN
                    if flags:
                        total += SIGNATURE_LEN
                    if msgid == MSG_ATTITUDE_QUATERNION:
                        extra = CRC_ATTITUDE_QUATERNION
                    elif msgid == MSG_HEARTBEAT:
                        extra = CRC_HEARTBEAT
                    elif msgid == MSG_COMMAND_ACK:
                        extra = CRC_COMMAND_ACK
                    else:  # cannot be checked: skipped whole only between two frames
                        if synced:
                            if avail <= total:
                                break  # wait for the byte after it
                            b = buf[r + total]
                            if MAGIC_V2 <= b <= MAGIC_V1:
                                self.unknown += 1
                                if flags:
                                    self.signed += 1
                                self.frame_bytes += total
                                r += total
                                continue
                        r += 1
                        self.skipped_bytes += 1
                        synced = False
                        continue
                    if avail < total:
                        break
                    e = r + HEADER_LEN + plen
                    crc = crc_x25(buf, r + 1, e, 0xFFFF)
                    crc = (crc >> 8) ^ _X25[(crc ^ extra) & 0xFF]
                    if crc == buf[e] | buf[e + 1] << 8:
                        self._decode(msgid, r, plen)
                        self.incompat_flags = flags
                        self.frames += 1
                        if flags:
                            self.signed += 1
                        self.frame_bytes += total
                        self._r = r + total
                        self._synced = True
                        return msgid
                    self.crc_errors += 1
            else:  # MAVLink 1: 0xFE, len, seq, sysid, compid, msgid, payload, crc
                if avail < HEADER_LEN_V1:
                    break
                plen = buf[r + 1]
                msgid = buf[r + 5]
                total = HEADER_LEN_V1 + plen + CRC_LEN
                if msgid == MSG_ATTITUDE_QUATERNION:
                    extra = CRC_ATTITUDE_QUATERNION
                    want = LEN1_ATTITUDE_QUATERNION
                elif msgid == MSG_HEARTBEAT:
                    extra = CRC_HEARTBEAT
                    want = LEN1_HEARTBEAT
                elif msgid == MSG_COMMAND_ACK:
                    extra = CRC_COMMAND_ACK
                    want = LEN1_COMMAND_ACK
                else:
                    if synced:
                        if avail <= total:
                            break
                        b = buf[r + total]
                        if MAGIC_V2 <= b <= MAGIC_V1:
                            self.mavlink1 += 1
                            self.frame_bytes += total
                            r += total
                            continue
                    r += 1
                    self.skipped_bytes += 1
                    synced = False
                    continue
                if plen != want:
                    self.length_errors += 1
                else:
                    if avail < total:
                        break
                    e = r + HEADER_LEN_V1 + plen
                    crc = crc_x25(buf, r + 1, e, 0xFFFF)
                    crc = (crc >> 8) ^ _X25[(crc ^ extra) & 0xFF]
                    if crc == buf[e] | buf[e + 1] << 8:
                        self.mavlink1 += 1
                        self.frame_bytes += total
                        r += total
                        synced = True
                        continue
                    self.crc_errors += 1
            r += 1  # a rejected candidate costs one byte
            self.skipped_bytes += 1
            synced = False
        self._r = r  # an incomplete frame at r: wait for more bytes
        self._synced = synced
        return NONE

    def _decode(self, msgid: int, r: int, plen: int) -> None:
        """Fields of the CRC-checked MAVLink 2 frame at ``buf[r]`` into the reused objects."""
        buf = self.buf
        self.msgid = msgid
        self.seq = buf[r + 4]
        self.sysid = buf[r + 5]
        self.compid = buf[r + 6]
        self.payload_len = plen
        if msgid == MSG_ATTITUDE_QUATERNION:
            full = LEN_ATTITUDE_QUATERNION
        elif msgid == MSG_HEARTBEAT:
            full = LEN_HEARTBEAT
        else:
            full = LEN_COMMAND_ACK
        src = buf
        o = r + HEADER_LEN
        if plen < full:  # MAVLink 2 truncation: zero-extend a copy
            src = self._pl
            i = 0
            while i < plen:
                src[i] = buf[o + i]
                i += 1
            while i < full:
                src[i] = 0
                i += 1
            o = 0
        if msgid == MSG_ATTITUDE_QUATERNION:
            a = self.attitude
            t = struct.unpack_from("<I7f", src, o)
            a.time_boot_ms = t[0]
            q = a.q
            q[0] = t[1]
            q[1] = t[2]
            q[2] = t[3]
            q[3] = t[4]
            w = a.rates
            w[0] = t[5]
            w[1] = t[6]
            w[2] = t[7]
            ro = a.repr_offset_q
            if plen > LEN1_ATTITUDE_QUATERNION:  # the extension is on the wire
                t = struct.unpack_from("<4f", src, o + LEN1_ATTITUDE_QUATERNION)
                ro[0] = t[0]
                ro[1] = t[1]
                ro[2] = t[2]
                ro[3] = t[3]
            else:
                ro[0] = 0.0
                ro[1] = 0.0
                ro[2] = 0.0
                ro[3] = 0.0
        elif msgid == MSG_HEARTBEAT:
            h = self.heartbeat
            h.custom_mode = src[o] | src[o + 1] << 8 | src[o + 2] << 16 | src[o + 3] << 24
            h.type = src[o + 4]
            h.autopilot = src[o + 5]
            h.base_mode = src[o + 6]
            h.system_status = src[o + 7]
            h.mavlink_version = src[o + 8]
        else:
            k = self.ack
            k.command = src[o] | src[o + 1] << 8
            k.result = src[o + 2]
            k.progress = src[o + 3]
            v = src[o + 4] | src[o + 5] << 8 | src[o + 6] << 16 | src[o + 7] << 24
            if v >= 0x80000000:
                v -= 0x100000000
            k.result_param2 = v
            k.target_system = src[o + 8]
            k.target_component = src[o + 9]


def _check_u8(name: str, v: object, lo: int) -> int:
    if type(v) is not int or not lo <= v <= 255:  # type(True) is bool: refused
        raise ValueError(name + " = " + repr(v) + "; allowed: integer in [" + str(lo) + ", 255]")
    return v


def _check_u32(name: str, v: object) -> None:
    if type(v) is not int or not 0 <= v <= _U32_MAX:
        raise ValueError(name + " = " + repr(v) + "; allowed: integer in [0, 4294967295]")


def _check_f32(name: str, v: object) -> None:
    if not ((type(v) is float or type(v) is int) and _NEG_FLT_MAX <= v <= _FLT_MAX):
        raise ValueError(name + " = " + repr(v) + "; allowed: finite number within float32 "
                         "(|v| <= 3.4028234663852886e+38)")


class Writer:
    """MAVLink 2 encoder for one link: unsigned frames from system ``sysid``, component
    ``compid`` (default MAV_COMP_ID_ONBOARD_COMPUTER, 191), into :attr:`buf`
    (:data:`TX_CAPACITY` bytes, made once). Each method writes one frame at ``buf[0]``, returns
    its length and advances :attr:`seq` (mod 256); the frame is valid until the next call. An
    argument the wire cannot carry raises ``ValueError`` naming it (nothing is written)."""

    def __init__(self, sysid: object, compid: object = MAV_COMP_ID_ONBOARD_COMPUTER) -> None:
        self.sysid = _check_u8("sysid", sysid, 1)
        self.compid = _check_u8("compid", compid, 1)
        self.seq = 0  # of the next frame
        self.frames = 0
        self.buf = bytearray(TX_CAPACITY)

    def _finish(self, msgid: int, extra: int, plen: int) -> int:
        """Header, truncation and CRC around the payload packed at ``buf[10:10+plen]``."""
        buf = self.buf
        while plen > 1 and buf[HEADER_LEN - 1 + plen] == 0:  # MAVLink 2: drop trailing zeros
            plen -= 1
        buf[0] = MAGIC_V2
        buf[1] = plen
        buf[2] = 0
        buf[3] = 0
        buf[4] = self.seq
        buf[5] = self.sysid
        buf[6] = self.compid
        buf[7] = msgid & 0xFF
        buf[8] = (msgid >> 8) & 0xFF
        buf[9] = msgid >> 16
        e = HEADER_LEN + plen
        crc = crc_x25(buf, 1, e, 0xFFFF)
        crc = (crc >> 8) ^ _X25[(crc ^ extra) & 0xFF]
        buf[e] = crc & 0xFF
        buf[e + 1] = crc >> 8
        self.seq = (self.seq + 1) & 0xFF
        self.frames += 1
        return e + CRC_LEN

    def heartbeat(self, system_status: int = MAV_STATE_ACTIVE) -> int:
        """HEARTBEAT of an onboard computer: MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID,
        base_mode 0, custom_mode 0, ``system_status`` (MAV_STATE), mavlink_version 3."""
        _check_u8("system_status", system_status, 0)
        struct.pack_into("<IBBBBB", self.buf, HEADER_LEN, 0, MAV_TYPE_ONBOARD_CONTROLLER,
                         MAV_AUTOPILOT_INVALID, 0, system_status, MAVLINK_VERSION)
        return self._finish(MSG_HEARTBEAT, CRC_HEARTBEAT, LEN_HEARTBEAT)

    def set_attitude_target(self, time_boot_ms: int, target_system: int, target_component: int,
                            roll_rate: float, pitch_rate: float, yaw_rate: float) -> int:
        """SET_ATTITUDE_TARGET with body rates (rad/s, body FRD): type_mask 64 | 128 (thrust and
        attitude ignored), q = (1, 0, 0, 0), thrust 0. Rates go to the wire as float32."""
        _check_u32("time_boot_ms", time_boot_ms)
        _check_u8("target_system", target_system, 0)
        _check_u8("target_component", target_component, 0)
        _check_f32("roll_rate", roll_rate)
        _check_f32("pitch_rate", pitch_rate)
        _check_f32("yaw_rate", yaw_rate)
        struct.pack_into("<I8fBBB", self.buf, HEADER_LEN, time_boot_ms, 1.0, 0.0, 0.0, 0.0,
                         roll_rate, pitch_rate, yaw_rate, 0.0, target_system, target_component,
                         TYPE_MASK_BODY_RATES)
        return self._finish(MSG_SET_ATTITUDE_TARGET, CRC_SET_ATTITUDE_TARGET,
                            LEN_SET_ATTITUDE_TARGET)

    def command_long(self, target_system: int, target_component: int, command: int,
                     confirmation: int, param1: float, param2: float, param3: float,
                     param4: float, param5: float, param6: float, param7: float) -> int:
        """COMMAND_LONG (arguments in MAVLink's field order); params go to the wire as float32."""
        _check_u8("target_system", target_system, 0)
        _check_u8("target_component", target_component, 0)
        if type(command) is not int or not 0 <= command <= 0xFFFF:
            raise ValueError("command = " + repr(command) + "; allowed: integer in [0, 65535]")
        _check_u8("confirmation", confirmation, 0)
        _check_f32("param1", param1)
        _check_f32("param2", param2)
        _check_f32("param3", param3)
        _check_f32("param4", param4)
        _check_f32("param5", param5)
        _check_f32("param6", param6)
        _check_f32("param7", param7)
        struct.pack_into("<7fHBBB", self.buf, HEADER_LEN, param1, param2, param3, param4, param5,
                         param6, param7, command, target_system, target_component, confirmation)
        return self._finish(MSG_COMMAND_LONG, CRC_COMMAND_LONG, LEN_COMMAND_LONG)

    def command_offboard(self, target_system: int, target_component: int = MAV_COMP_ID_AUTOPILOT1,
                         confirmation: int = 0) -> int:
        """PX4's OFFBOARD request: DO_SET_MODE, p1 = CUSTOM_MODE_ENABLED (1), p2 = 6 (OFFBOARD)."""
        return self.command_long(target_system, target_component, MAV_CMD_DO_SET_MODE,
                                 confirmation, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                 PX4_CUSTOM_MAIN_MODE_OFFBOARD, 0.0, 0.0, 0.0, 0.0, 0.0)

    def command_arm(self, target_system: int, target_component: int = MAV_COMP_ID_AUTOPILOT1,
                    arm: bool = True, confirmation: int = 0) -> int:
        """COMPONENT_ARM_DISARM, p1 = 1 (arm) or 0 (disarm)."""
        return self.command_long(target_system, target_component, MAV_CMD_COMPONENT_ARM_DISARM,
                                 confirmation, 1.0 if arm else 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

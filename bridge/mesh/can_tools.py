"""The CAN mesh in the CAN tools: a DBC description of its frames and a recorder of its traffic.

:func:`dbc_text` writes the DBC file of the frames of :mod:`bridge.mesh.can_bus` from that
module's constants (the shipped ``bridge/mesh/fta_state.dbc`` is ``dbc_text()``; a test checks
that they are equal, so the file cannot drift from the codec). DBC messages have fixed
identifiers, whereas the mesh's identifier carries the fleet and the sender: the shipped file
describes fleet 0's agent 0 (``FTA_STATE``, ``FTA_HEARTBEAT``) and a tool decodes any agent of
any fleet by masking the lookup with :data:`FRAME_ID_MASK` (prefix and kind), e.g.
``cantools.database.load_file(path, frame_id_mask=FRAME_ID_MASK)``;
``dbc_text(fleet_id, agents)`` writes one message per agent instead, for tools that match
identifiers exactly.

:class:`CanRecorder` is a passive node on a python-can bus that writes every frame it hears with
python-can's own loggers (:class:`can.Logger`: ``.asc`` Vector ASC, ``.blf`` Vector BLF, ``.log``
candump), as ``candump -l`` would on a SocketCAN interface.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import can

from bridge.mesh.base import INT16
from bridge.mesh.can_bus import (
    HEARTBEAT,
    KIND_HEARTBEAT,
    KIND_STATE,
    PREFIX,
    STATE,
    STATUS_ALIVE,
    STATUS_LEAVING,
    TAIL_EOT,
    TAIL_SOT,
    TAIL_TID,
    TAIL_TOGGLE,
    can_id,
    open_can,
)

__all__ = ["DBC_PATH", "FRAME_ID_MASK", "LOG_SUFFIXES", "CanRecorder", "dbc_text"]

#: The shipped DBC file (package data).
DBC_PATH = Path(__file__).with_name("fta_state.dbc")

#: The bits of the arbitration id that select the message (prefix and kind): mask lookups with
#: it and one DBC message decodes the frames of every agent of every fleet.
FRAME_ID_MASK = (0x1FF << 20) | (0xF << 16)

#: File name endings :class:`CanRecorder` writes, and the format python-can's logger picks.
LOG_SUFFIXES: dict[str, str] = {".asc": "Vector ASC", ".blf": "Vector BLF", ".log": "candump -l"}

_EXTENDED = 0x80000000  # DBC: bit 31 of a message id marks a 29-bit extended identifier
_NODE = "FTA_AGENT"


def _bit(mask: int) -> int:
    return mask.bit_length() - 1


def _tail_signals(byte: int) -> list[str]:
    """The tail byte at ``byte`` as its four fields (little-endian bit numbering)."""
    b = 8 * byte
    tid_len = TAIL_TID.bit_length()
    return [
        f' SG_ TRANSFER_ID : {b}|{tid_len}@1+ (1,0) [0|{TAIL_TID}] "" Vector__XXX',
        f' SG_ TOGGLE : {b + _bit(TAIL_TOGGLE)}|1@1+ (1,0) [0|1] "" Vector__XXX',
        f' SG_ END_OF_TRANSFER : {b + _bit(TAIL_EOT)}|1@1+ (1,0) [0|1] "" Vector__XXX',
        f' SG_ START_OF_TRANSFER : {b + _bit(TAIL_SOT)}|1@1+ (1,0) [0|1] "" Vector__XXX',
    ]


def dbc_text(fleet_id: int = 0, agents: Iterable[int] | None = None) -> str:
    """The DBC file of the CAN mesh's frames for fleet ``fleet_id``: one state and one heartbeat
    message for agent 0 (``agents=None``: decode others with :data:`FRAME_ID_MASK`), or per agent
    of ``agents`` (``FTA_STATE_<agent>``, ``FTA_HEARTBEAT_<agent>``)."""
    if not isinstance(fleet_id, int) or not 0 <= fleet_id <= 255:
        raise ValueError(f"fleet_id = {fleet_id!r}: allowed range 0..255")
    ids = [0] if agents is None else sorted(set(agents))
    for a in ids:
        if not isinstance(a, int) or not 0 <= a <= 255:
            raise ValueError(f"agent = {a!r}: allowed range 0..255")
    step = INT16.step
    full = INT16.full
    assert STATE.format == "<hhhBB" and HEARTBEAT.format == "<BB", "update dbc_text"
    lines = [
        'VERSION ""',
        "",
        "NS_ :",
        "\tCM_",
        "\tBA_DEF_",
        "\tBA_",
        "\tBA_DEF_DEF_",
        "\tVAL_",
        "",
        "BS_:",
        "",
        f"BU_: {_NODE}",
        "",
    ]
    comments: list[str] = []
    values: list[str] = []
    attrs: list[str] = []
    for a in ids:
        sfx = "" if agents is None else f"_{a}"
        sid = can_id(KIND_STATE, fleet_id, a) | _EXTENDED
        hid = can_id(KIND_HEARTBEAT, fleet_id, a) | _EXTENDED
        lines.append(f"BO_ {sid} FTA_STATE{sfx}: {STATE.size} {_NODE}")
        for k in range(3):
            lines.append(f" SG_ X{k} : {16 * k}|16@1- ({step!r},0) [{-full * step!r}|{full * step!r}]"
                         ' "rad" Vector__XXX')
        lines.append(' SG_ TICK : 48|8@1+ (1,0) [0|255] "" Vector__XXX')
        lines += _tail_signals(7)
        lines.append("")
        lines.append(f"BO_ {hid} FTA_HEARTBEAT{sfx}: {HEARTBEAT.size} {_NODE}")
        lines.append(' SG_ STATUS : 0|8@1+ (1,0) [0|1] "" Vector__XXX')
        lines += _tail_signals(1)
        lines.append("")
        who = ("agent 0 (any agent, any fleet: mask the id with "
               f"0x{FRAME_ID_MASK:08X})" if agents is None else f"agent {a}")
        comments += [
            f'CM_ BO_ {sid} "State of {who} of fleet {fleet_id}: its attitude x = log(R) and '
            'controller tick, one single-frame transfer per tick.";',
            f'CM_ BO_ {hid} "Heartbeat of {who} of fleet {fleet_id}, sent after '
            'heartbeat_s of silence; 0 = leaving.";',
        ]
        for k in range(3):
            comments.append(f'CM_ SG_ {sid} X{k} "Rotation-vector component {k} in rad: int16 '
                            f'counts of pi/{full} rad, |count| <= {full}; -{full + 1} is '
                            'rejected.";')
        comments.append(f'CM_ SG_ {sid} TICK "The sender\'s controller tick mod 256.";')
        for mid in (sid, hid):
            comments.append(f'CM_ SG_ {mid} TRANSFER_ID "Tail byte bits 4..0: the sender\'s '
                            'transfer counter mod 32.";')
            comments.append(f'CM_ SG_ {mid} TOGGLE "Tail byte bit 5: always 0 (single frame).";')
            comments.append(f'CM_ SG_ {mid} END_OF_TRANSFER "Tail byte bit 6: always 1.";')
            comments.append(f'CM_ SG_ {mid} START_OF_TRANSFER "Tail byte bit 7: always 1.";')
            attrs.append(f'BA_ "VFrameFormat" BO_ {mid} 1;')
        values.append(f'VAL_ {hid} STATUS {STATUS_ALIVE} "alive" {STATUS_LEAVING} "leaving" ;')
    head = ('CM_ "fta-hil neighbour mesh over CAN (bridge/mesh/can_bus.py), written by '
            "bridge.mesh.can_tools.dbc_text: 29-bit extended identifiers "
            f"(prefix 0x{PREFIX:03X} in bits 28..20, kind in 19..16: {KIND_STATE} state, "
            f"{KIND_HEARTBEAT} heartbeat, fleet id in 15..8, sender agent id in 7..0), classic "
            'CAN data frames, little-endian, DroneCAN-style tail byte.";')
    lines += [
        head,
        *comments,
        'BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN";',
        'BA_DEF_DEF_ "VFrameFormat" "StandardCAN";',
        *attrs,
        *values,
        "",
    ]
    return "\n".join(lines)


class _Tap(can.Listener):
    """Writes to ``writer`` and counts; its ``stop`` (called by the notifier) leaves the writer
    open, so what is still queued can be written after the notifier stops."""

    def __init__(self, writer: can.Listener, unnumbered: bool = False) -> None:
        self.writer = writer
        self.unnumbered = unnumbered
        self.frames = 0
        self.states = 0

    def stop(self) -> None:
        pass

    def on_message_received(self, msg: can.Message) -> None:
        if self.unnumbered:  # the recorder's own copy of the frame: the writer's default channel
            msg.channel = None
        self.writer.on_message_received(msg)
        self.frames += 1
        if msg.is_extended_id and (msg.arbitration_id >> 16) == (PREFIX << 4) | KIND_STATE:
            self.states += 1


class CanRecorder:
    """Write every frame heard on ``channel`` to ``path`` with python-can's logger for its
    ending (:data:`LOG_SUFFIXES`), from a :class:`can.Notifier` thread, until :meth:`close`.

    It opens a bus of its own on ``interface`` (a passive node: it never sends), so it hears
    what every other bus of the channel sends (``where``: a socketcand server's ``host`` and
    ``port``); open it before the buses it records, and
    close it after them to keep their last frames (``close`` drains what is queued)."""

    def __init__(self, channel: str, path: Path | str, interface: str = "virtual",
                 **where: Any) -> None:
        p = Path(path)
        if p.suffix.lower() not in LOG_SUFFIXES:
            raise ValueError(f"path = {str(p)!r}: allowed endings: {', '.join(LOG_SUFFIXES)}")
        self.path = p
        self.format = LOG_SUFFIXES[p.suffix.lower()]
        # where: a socketcand server's host and port (open_can); a passive node hears no echo
        own: dict[str, Any] = {} if interface == "socketcand" else {"receive_own_messages": False}
        self._bus = open_can(interface, channel, **where, **own)
        try:
            self._writer = can.Logger(str(p))
        except BaseException:
            self._bus.shutdown()
            raise
        # .asc and .blf number channels (a 16-bit field in .blf): python-can takes the digits that
        # end the name ("vcan0" -> 0); a name with none, or too many, is written as channel 1
        num = can.util.channel2int(channel)
        unnumbered = p.suffix.lower() != ".log" and (num is None or not 0 <= num < 0xFFFF)
        self._counter = _Tap(self._writer, unnumbered)
        self._notifier = can.Notifier(self._bus, [self._counter], timeout=0.05)
        self._closed = False

    @property
    def frames(self) -> int:
        """Frames written so far."""
        return self._counter.frames

    @property
    def states(self) -> int:
        """State frames (of any fleet) written so far."""
        return self._counter.states

    def close(self) -> int:
        """Stop, write what is still queued, close the file; the number of frames written."""
        if not self._closed:
            self._closed = True
            try:
                self._notifier.stop()
                while (m := self._bus.recv(timeout=0.0)) is not None:
                    self._counter.on_message_received(m)
            finally:
                self._writer.stop()
                self._bus.shutdown()
        return self._counter.frames

    def __enter__(self) -> CanRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

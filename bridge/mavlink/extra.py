"""MAVLink messages the vehicle answers that pymavlink's ``common`` dialect no longer defines.

Kept out of the compiled hot path (``bridge.accel``): these subclass pymavlink's interpreted
message class, which a compiled (native) class cannot.
"""

from __future__ import annotations

import struct
from typing import Any

from pymavlink.dialects.v20 import common as mav2

__all__ = ["PROTOCOL_VERSION_ID", "ProtocolVersion"]

PROTOCOL_VERSION_ID = 300


class ProtocolVersion(mav2.MAVLink_message):  # type: ignore[misc]
    """PROTOCOL_VERSION (300): MAVLink 2.0, versions 1.0 to 2.0, no hashes. Recent pymavlink
    no longer defines it (deprecated upstream), but QGroundControl asks for it on connect and,
    unanswered, treats the link as MAVLink 1."""

    id = PROTOCOL_VERSION_ID
    msgname = "PROTOCOL_VERSION"
    crc_extra = 217
    unpacker = struct.Struct("<HHH8B8B")

    def __init__(self) -> None:
        super().__init__(self.id, self.msgname)

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        payload = self.unpacker.pack(200, 100, 200, *([0] * 16))
        return bytes(self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1))

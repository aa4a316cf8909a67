"""MAVLink 2 signing: the key file, wall-clock signing timestamps, and a verifier that tells a
bad signature from a replay.

Key file (``--signing-key FILE``)
    Exactly 32 raw bytes (the secret key itself), or 64 hexadecimal characters (the same 32
    bytes written out; surrounding whitespace, e.g. a trailing newline, is ignored). MAVProxy
    (``signing key PASSPHRASE``) and QGroundControl (Application Settings -> MAVLink -> signing
    key) both use the SHA-256 of the passphrase as the key, so
    ``printf %s PASSPHRASE | sha256sum | cut -c1-64 > fleet.key`` makes a file that matches a
    ground station given PASSPHRASE. Anything else is refused with the file, its size and
    what is allowed named (:class:`SigningKeyError`).

Timestamps (:class:`WallClockSigning`)
    A signature carries a 48-bit timestamp in 10 µs units since 2015-01-01 00:00 UTC, and a
    receiver rejects a stream (link id, sysid, compid) whose timestamp does not increase. The
    timestamp is always *wall* time, never the fleet's simulated time: a ground station
    accepts a new stream only if it is at most a minute behind its own clock, so a lockstep
    fleet (whose simulated time starts at 0) stamping simulated time would be refused.
    Every signed frame is stamped ``max(previous + 1, now)``, strictly increasing per link
    even if the wall clock steps back; a link sending more than 100 000 frames a second runs
    ahead of the wall clock, which receivers accept. (A bare pymavlink ``MAVLink`` starts at
    timestamp 0 and adds 1 per frame: a ground station would drop such a stream as a minute
    too old.)

Verification (:class:`SignatureVerifier`), as the MAVLink C library (``mavlink_signature_check``,
which ArduPilot's ``GCS_Signing.cpp`` and PX4's signing use) and unlike pymavlink 2.4's
``MAVLink.check_signature``, checks the signature *before* the timestamp and only records the
timestamp of an authentic frame: in pymavlink a forged frame with a far-future timestamp
advances the stream's timestamp and the genuine sender is then refused as replaying. Verdicts:
``OK``; ``BAD_SIGNATURE`` (wrong key or altered frame); ``REPLAYED`` (the stream's timestamp
did not increase: a byte-identical resend or an older frame; or a stream not seen before
whose timestamp is more than a minute behind the newest timestamp this receiver knows, e.g.
a recording replayed to a restarted vehicle). Streams are keyed ``(link_id, sysid, compid)``
and shared by every link of a receiver (as ArduPilot shares its signing streams across
channels), so a frame captured on one link cannot be replayed on another.
"""

from __future__ import annotations

import hashlib
import os
import time
from collections.abc import Callable
from enum import Enum
from pathlib import Path

from bridge.errors import ConfigError

__all__ = [
    "ALLOWED_KEYS",
    "KEY_BYTES",
    "SIGNING_EPOCH",
    "SignatureVerdict",
    "SignatureVerifier",
    "SigningKeyError",
    "WallClockSigning",
    "load_key_file",
    "parse_key",
    "signing_timestamp",
]

#: 2015-01-01 00:00:00 UTC, the origin of MAVLink signing timestamps (Unix seconds).
SIGNING_EPOCH = 1420070400
KEY_BYTES = 32
#: A new stream may be this far behind the newest timestamp known (10 µs units: one minute).
NEW_STREAM_SLACK = 6000 * 1000
ALLOWED_KEYS = (f"a file of exactly {KEY_BYTES} raw bytes, or of {2 * KEY_BYTES} hexadecimal "
            "characters (e.g. `printf %s PASSPHRASE | sha256sum | cut -c1-64`, the key MAVProxy "
            "and QGroundControl derive from PASSPHRASE)")


class SigningKeyError(ConfigError):
    """A signing key file that cannot be used: ``source`` (the file), ``problem`` (e.g. its
    size) and ``allowed``, all three in the message."""

    def __init__(self, source: str, problem: str) -> None:
        self.source = source
        self.problem = problem
        self.allowed = ALLOWED_KEYS
        super().__init__(f"{source}: {problem}; allowed: {ALLOWED_KEYS}")


def parse_key(data: bytes, *, source: str = "signing key") -> bytes:
    """The 32-byte key in ``data``: 32 raw bytes, or 64 hex characters (whitespace around
    them ignored)."""
    if len(data) == KEY_BYTES:
        return bytes(data)
    text = data.strip()
    if len(text) == 2 * KEY_BYTES:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            raise SigningKeyError(source, f"it holds {len(data)} bytes, {2 * KEY_BYTES} "
                                  "characters that are not all hexadecimal digits") from None
    raise SigningKeyError(source, f"it holds {len(data)} bytes")


def load_key_file(path: str | os.PathLike[str]) -> bytes:
    """Read and check a key file (see the module docstring); :class:`SigningKeyError` names the
    file, its size and what is allowed."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise SigningKeyError(f"signing key file {str(p)!r}",
                              f"it cannot be read: {e.strerror or e}") from None
    return parse_key(data, source=f"signing key file {str(p)!r}")


def signing_timestamp(now: float | None = None) -> int:
    """Wall time ``now`` (Unix s; default: the current time) as a signing timestamp (10 µs units
    since 2015-01-01)."""
    t = time.time() if now is None else now
    return max(0, int((t - SIGNING_EPOCH) * 100_000))


class WallClockSigning:
    """A drop-in for pymavlink's ``MAVLinkSigning`` (``mav.signing = WallClockSigning(key)``)
    whose ``timestamp`` never lags the wall clock: pymavlink stamps a frame with
    ``signing.timestamp`` and then adds 1, so each frame gets ``max(previous + 1, now)``."""

    def __init__(self, key: bytes, *, link_id: int = 0, sign_outgoing: bool = True,
                 clock: Callable[[], int] = signing_timestamp) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"signing key of {len(key)} bytes; allowed: exactly {KEY_BYTES} bytes")
        if not 0 <= link_id <= 255:
            raise ValueError(f"link_id = {link_id!r}; allowed: 0 .. 255")
        self.secret_key: bytes | None = key
        self.link_id = link_id
        self.sign_outgoing = sign_outgoing
        self.allow_unsigned_callback: Callable[[object, int], bool] | None = None
        self.stream_timestamps: dict[tuple[int, int, int], int] = {}
        self.sig_count = 0
        self.badsig_count = 0
        self.goodsig_count = 0
        self.unsigned_count = 0
        self.reject_count = 0
        self._clock = clock
        self._ts = 0

    @property
    def timestamp(self) -> int:
        now = self._clock()
        return now if now > self._ts else self._ts

    @timestamp.setter
    def timestamp(self, value: int) -> None:
        self._ts = int(value)


class SignatureVerdict(Enum):
    """What :meth:`SignatureVerifier.check` found on one signed frame."""

    OK = "ok"
    BAD_SIGNATURE = "bad_signature"
    REPLAYED = "replayed"


class SignatureVerifier:
    """Checks signed MAVLink 2 frames against one key, with per-stream replay timestamps (see
    the module docstring for the order of the checks and the verdicts)."""

    def __init__(self, key: bytes, *, clock: Callable[[], int] = signing_timestamp) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"signing key of {len(key)} bytes; allowed: exactly {KEY_BYTES} bytes")
        self._key = key
        self._clock = clock
        self.streams: dict[tuple[int, int, int], int] = {}
        self.newest = 0  # the newest timestamp accepted

    def check(self, frame: bytes, sysid: int, compid: int) -> SignatureVerdict:
        """The verdict on one complete signed frame (magic to the end of its 13-byte signature
        block, CRC already checked); an ``OK`` frame's timestamp is recorded."""
        if len(frame) < 13 + 12:
            return SignatureVerdict.BAD_SIGNATURE
        h = hashlib.sha256(self._key)
        h.update(frame[:-6])
        if h.digest()[:6] != frame[-6:]:
            return SignatureVerdict.BAD_SIGNATURE
        ts = int.from_bytes(frame[-12:-6], "little")
        key = (frame[-13], sysid, compid)
        last = self.streams.get(key)
        if last is not None:
            if ts <= last:
                return SignatureVerdict.REPLAYED
        else:
            known = max(self.newest, self._clock())
            if ts + NEW_STREAM_SLACK < known:
                return SignatureVerdict.REPLAYED
        self.streams[key] = ts
        if ts > self.newest:
            self.newest = ts
        return SignatureVerdict.OK

    @staticmethod
    def timestamp_of(frame: bytes) -> int:
        """The signing timestamp of a signed frame."""
        return int.from_bytes(frame[-12:-6], "little")

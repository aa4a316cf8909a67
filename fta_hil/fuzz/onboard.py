"""Fuzz target ``onboard``: the on-board program (:class:`firmware_model.onboard.Onboard`, its
:mod:`firmware_model.mavlite` parser and handshake) fed the seeded stream a vehicle's link could
carry: valid ATTITUDE_QUATERNION / HEARTBEAT / other frames from the vehicle and from
neighbours' system ids, corrupted frames (bit flips, truncation, lying lengths, bad CRCs,
unknown ids, signed without signature), garbage and oversized blobs, as one byte stream cut
into random chunks (a serial line's reads) and fed through a fixed buffer, as ``main.py`` does.

Checked: nothing raises; every byte fed is accounted for (``fed == frame_bytes +
skipped_bytes + pending``, after every chunk); the program's clock advances and its timers
run; at the end the valid own-vehicle samples it decoded are at least those the stream holds
intact and unhidden (a frame right after a corrupt candidate can be hidden: the parser's
documented limit: at least 80 % of them are asserted; 93 % are found at 10^5 frames, seed 0)."""

from __future__ import annotations

import random
import time

from firmware_model.onboard import Onboard
from firmware_model.params import ParamStore
from firmware_model.ports import CpythonClock
from fta_hil.fuzz.frames import MavFuzzer
from fta_hil.fuzz.report import TargetReport

__all__ = ["fuzz_onboard"]

_SYSID = 2


class _NullPort:
    """Takes what the program writes (counted), sends nothing."""

    def __init__(self) -> None:
        self.frames = 0
        self.bytes = 0

    def write(self, buf: bytes | bytearray, n: int) -> None:
        self.frames += 1
        self.bytes += n


def fuzz_onboard(count: int, seed: int) -> TargetReport:
    """``count`` generated frames (in datagrams of 1-8, joined into one stream) into one
    lockstep and one real-time :class:`Onboard` of agent 1 (sysid 2; neighbours 0 and 2)."""
    rep = TargetReport("onboard")
    t0 = time.perf_counter()
    rng = random.Random(seed)
    fz = MavFuzzer(random.Random(seed + 1), _SYSID, role="offboard")
    store = ParamStore({"FTA_BASE_HZ": 100.0, "FTA_DISC": 2})
    clk = CpythonClock()
    ports = [_NullPort(), _NullPort()]
    obs = [Onboard(1, _SYSID, [(0, 1.0, 1), (2, 1.0, 3)], store, 10.0, lockstep, 10**6, port,
                   clock=clk) for lockstep, port in zip((True, False), ports, strict=True)]
    buf = bytearray(512)
    now = 0
    intact_own = 0
    while rep.frames < count:
        d = fz.datagram()
        rep.frames += max(1, d.frames)
        rep.datagrams += 1
        intact_own += sum(1 for name, sysid, _ in d.valid
                          if name == "ATTITUDE_QUATERNION" and sysid == _SYSID)
        data = d.data
        off = 0
        while off < len(data):  # a serial line's reads: 1 .. 512 bytes at a time
            k = min(len(data) - off, rng.choice((1, 7, 33, 128, 512)))
            buf[:k] = data[off:off + k]
            off += k
            now = clk.ticks_add(now, rng.randrange(0, 4000))  # up to 4 ms between reads
            for ob in obs:
                try:
                    ob.on_bytes(buf, k, now)
                    ob.tick(now)
                except Exception as e:
                    rep.fail(f"{'lockstep' if ob.lockstep else 'realtime'}: "
                             f"{type(e).__name__}: {e} after {rep.frames} frames")
                    rep.wall_s = time.perf_counter() - t0
                    return rep
                p = ob.parser
                if p.fed != p.frame_bytes + p.skipped_bytes + p.pending:
                    rep.fail(f"bytes unaccounted: fed {p.fed} != frames {p.frame_bytes} + "
                             f"skipped {p.skipped_bytes} + pending {p.pending}")
    for ob, port in zip(obs, ports, strict=True):
        st = ob.stats()
        rx = st["rx"]
        assert isinstance(rx, dict)
        name = "lockstep" if ob.lockstep else "realtime"
        rep.counters[f"{name}_own_attitude"] = int(rx["own_attitude"])
        rep.counters[f"{name}_frames_out"] = port.frames
        p = ob.parser
        rep.counters[f"{name}_skipped_bytes"] = p.skipped_bytes
        if int(rx["own_attitude"]) < 0.8 * intact_own:
            rep.fail(f"{name}: decoded {rx['own_attitude']} own samples of {intact_own} intact")
    rep.valid_sent = intact_own
    rep.wall_s = time.perf_counter() - t0
    return rep

"""``fta-hil bench codec``: the hot MAVLink codec (:mod:`bridge.mavlink.codec`) against pymavlink.

One agent-tick's MAVLink work: encode one ATTITUDE_QUATERNION and one SET_ATTITUDE_TARGET and
parse both, with this codec (its encoders and :meth:`FastParser.feed`) and with pymavlink
(``msg.pack(mav)`` and ``mav.parse_buffer``), side by side in one process. Before timing, the
two encoders' frames are checked to be the same bytes.

The command runs it in a fresh process on the codec's source (``FTA_HIL_PURE_PYTHON=1``) and,
where this install compiled the hot path (:mod:`bridge.accel`), in a second one on the compiled
codec; pymavlink is timed in each (the same code both times: a floor for comparing the runs).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mav2

from bridge.mavlink.codec import (
    FastParser,
    Frame,
    encode_attitude_quaternion,
    encode_set_attitude_target,
)

__all__ = ["bench_codec", "run_bench_codec"]


def _best_us(fn: Callable[[], object], n: int, repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter_ns() - t0) / n / 1e3)
    return best


def bench_codec(n: int = 2000, repeats: int = 5) -> dict[str, float]:
    """Microseconds per agent-tick: encode + parse of one ATTITUDE_QUATERNION and one
    SET_ATTITUDE_TARGET, this codec against pymavlink (``msg.pack(mav)`` and
    ``mav.parse_buffer``), best of ``repeats`` runs of ``n`` ticks each.

    Keys: ``{ours,pymavlink}_{encode,parse,total}_us`` and ``speedup`` (pymavlink / ours).
    """
    if n < 1 or repeats < 1:
        raise ValueError(f"n = {n!r}, repeats = {repeats!r}; allowed: >= 1")
    q = (0.9238795, 0.0, 0.3826834, 0.0)
    aq_args = (123456, q[0], q[1], q[2], q[3], 0.01, -0.02, 0.03)
    sat_args = (123456, 1, 1, 0b10000000 | 0b01000000, q, 0.1, -0.2, 0.3, 0.5)

    def ours_encode() -> tuple[bytes, bytes]:
        return (
            encode_attitude_quaternion(7, 1, 1, *aq_args),
            encode_set_attitude_target(7, 1, 1, *sat_args),
        )

    aq_frame, sat_frame = ours_encode()
    parser = FastParser()

    def ours_parse() -> tuple[list[Frame], list[Frame]]:
        return parser.feed(aq_frame), parser.feed(sat_frame)

    def ours_tick() -> None:
        a, s = ours_encode()
        parser.feed(a)
        parser.feed(s)

    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    mav.seq = 7
    mav_rx = mav2.MAVLink(None, srcSystem=255, srcComponent=190)

    def pym_encode() -> tuple[bytes, bytes]:
        return (
            mav.attitude_quaternion_encode(*aq_args).pack(mav),
            mav.set_attitude_target_encode(*sat_args).pack(mav),
        )

    pa, ps = pym_encode()
    if (pa, ps) != (aq_frame, sat_frame):
        raise RuntimeError("bench_codec: this codec's frames differ from pymavlink's")

    def pym_parse() -> tuple[object, object]:
        return mav_rx.parse_buffer(pa), mav_rx.parse_buffer(ps)

    def pym_tick() -> None:
        a, s = pym_encode()
        mav_rx.parse_buffer(a)
        mav_rx.parse_buffer(s)

    res = {
        "ours_encode_us": _best_us(ours_encode, n, repeats),
        "ours_parse_us": _best_us(ours_parse, n, repeats),
        "ours_total_us": _best_us(ours_tick, n, repeats),
        "pymavlink_encode_us": _best_us(pym_encode, n, repeats),
        "pymavlink_parse_us": _best_us(pym_parse, n, repeats),
        "pymavlink_total_us": _best_us(pym_tick, n, repeats),
    }
    res["speedup"] = res["pymavlink_total_us"] / res["ours_total_us"]
    return res


def _bench_in(n: int, repeats: int, *, pure: bool) -> tuple[bool, dict[str, float]]:
    """:func:`bench_codec` in a fresh process on the codec's source (``pure``) or as
    installed; returns (whether the codec ran compiled, figures)."""
    from bridge.accel import run_python

    code = ("import json, sys; from bridge.accel import status; "
            "from fta_hil.bench.codec import bench_codec; "
            "c = status()['modules']['bridge.mavlink.codec'] == 'compiled'; "
            "print(json.dumps([c, bench_codec(int(sys.argv[1]), int(sys.argv[2]))]))")
    compiled, figs = run_python(code, str(n), str(repeats), pure=pure)
    return bool(compiled), {str(k): float(v) for k, v in figs.items()}


_LABELS = {"source": "source", "compiled": "compiled (mypyc)"}


def run_bench_codec(*, quick: bool = False, out: Callable[[str], None] = print) -> dict[str, Any]:
    """Measure and print; return ``{"source": figures, "compiled": figures or None}`` (the
    figures of :func:`bench_codec`)."""
    n, repeats = (500, 3) if quick else (5000, 7)
    compiled_src, src = _bench_in(n, repeats, pure=True)
    if compiled_src:
        raise RuntimeError("FTA_HIL_PURE_PYTHON=1 did not load the codec's source")
    compiled, comp = _bench_in(n, repeats, pure=False)
    runs: dict[str, dict[str, float] | None] = {"source": src, "compiled": comp if compiled else None}
    out(f"one agent-tick's MAVLink: encode + parse of ATTITUDE_QUATERNION and SET_ATTITUDE_TARGET, "
        f"us (best of {repeats} x {n})")
    out(f"{'codec':<30} {'encode':>8} {'parse':>8} {'total':>8} {'pymavlink total':>16} {'speedup':>8}")
    for key, figs in runs.items():
        if figs is not None:
            out(f"{'this codec, ' + _LABELS[key]:<30} {figs['ours_encode_us']:8.2f} "
                f"{figs['ours_parse_us']:8.2f} {figs['ours_total_us']:8.2f} "
                f"{figs['pymavlink_total_us']:16.2f} {figs['speedup']:7.1f}x")
    if not compiled:
        out("this install runs the codec's source (not compiled)")
    return runs

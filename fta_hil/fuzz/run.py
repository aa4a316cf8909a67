"""The whole fuzz run of ``fta-hil bench fuzz``: every target in turn, one report."""

from __future__ import annotations

import time
from collections.abc import Callable

from fta_hil.fuzz.can import fuzz_can
from fta_hil.fuzz.fleet import fuzz_fleet
from fta_hil.fuzz.onboard import fuzz_onboard
from fta_hil.fuzz.report import FuzzReport, TargetReport
from fta_hil.fuzz.udp import fuzz_offboard, fuzz_vehicle
from fta_hil.fuzz.zenoh import fuzz_zenoh, fuzz_zenoh_decode
from fta_hil.progress import track

__all__ = ["FULL_COUNTS", "QUICK_COUNTS", "run_fuzz"]

#: Frames (MAVLink), CAN frames and Zenoh payloads of the full benchmark.
FULL_COUNTS = {"mavlink": 10**6, "can": 10**5, "zenoh": 10**5, "fleet_ticks": 800,
               "onboard": 10**5}
#: ``--quick``.
QUICK_COUNTS = {"mavlink": 20_000, "can": 5_000, "zenoh": 2_000, "fleet_ticks": 300,
                "onboard": 3_000}


def run_fuzz(*, quick: bool = False, seed: int = 0, count: int | None = None,
             out: Callable[[str], None] = print) -> FuzzReport:
    """The whole fuzz: ``count`` MAVLink frames (default 10**6, ``quick`` 2*10**4) split
    40/40/20 over the vehicle's offboard and ground-station ports and an offboard link, a tenth
    of that (at most 10**5) CAN frames and Zenoh payloads (into the decoder and through a
    session), 10**5 frames (``quick`` 3000) into the on-board program
    (:mod:`fta_hil.fuzz.onboard`), then the fleet phase."""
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
        ("onboard", lambda: fuzz_onboard(counts["onboard"], seed)),
        ("can", lambda: fuzz_can(counts["can"], seed)),
        ("zenoh/decode", lambda: fuzz_zenoh_decode(counts["zenoh"], seed)),
        ("zenoh/session", lambda: fuzz_zenoh(counts["zenoh"], seed)),
        ("fleet/gcs", lambda: fuzz_fleet(counts["fleet_ticks"], seed)),
    ]
    for name, fn in track(steps, "fuzz: targets", describe=lambda st: st[0]):
        out(f"fuzzing {name} ...")
        try:
            r = fn()
        except Exception as exc:  # the harness itself failed: a failed target, not a traceback
            r = TargetReport(name)
            r.fail(f"{type(exc).__name__}: {exc}")
        reps.append(r)
        out(f"  {r.frames} frames in {r.wall_s:.2f} s: {'ok' if r.ok else 'FAIL'}")
    return FuzzReport(seed, reps, time.perf_counter() - t0)

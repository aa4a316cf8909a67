"""Floors: what a benchmark's figures are read against, measured in the same run.

A figure measured on another machine can be compared with ours only as a ratio to something
measured beside it. :func:`reference_loop` times a fixed pure-Python loop
(:data:`REFERENCE_LOOP`: :data:`REFERENCE_ITERATIONS` iterations of a dict lookup and three float
operations): the interpreter's speed on this machine at this moment. A time divided by the loop's
time per iteration (:func:`in_reference_iterations`) is a cost in reference iterations, which
should move much less between machines than the time itself. The loop's source is plain enough
to run unchanged under MicroPython (``bench firmware`` times it there too).

Used by ``bench fleet`` (beside its own floor, the bare agent-tick), ``bench firmware`` and
``bench faults``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any, cast

__all__ = ["REFERENCE_ITERATIONS", "REFERENCE_LOOP", "in_reference_iterations", "reference_loop",
           "reference_text"]

#: Iterations of :data:`REFERENCE_LOOP` per timed run (fixed: the quick benches run it whole too).
REFERENCE_ITERATIONS = 1_000_000

#: The reference loop's source (one function, ``reference_loop(n)``), the same for CPython and
#: MicroPython. Its value stays finite (a contraction towards 0.5).
REFERENCE_LOOP = '''
def reference_loop(n):
    d = {"k": 0.999999}
    x = 0.5
    for _ in range(n):
        x = (x * d["k"] + 0.25) * 0.5
    return x
'''


def _loop() -> Callable[[int], float]:
    ns: dict[str, Any] = {}
    exec(REFERENCE_LOOP, ns)  # a constant of this module: the same source MicroPython runs
    return cast("Callable[[int], float]", ns["reference_loop"])


def reference_loop(repeats: int = 3) -> dict[str, float]:
    """Time :data:`REFERENCE_LOOP` over :data:`REFERENCE_ITERATIONS` iterations, ``repeats``
    times; the best run: ``seconds``, ``ns_per_iteration`` (and ``iterations``, ``repeats``)."""
    if repeats < 1:
        raise ValueError(f"repeats = {repeats!r}; allowed: an integer >= 1")
    fn = _loop()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn(REFERENCE_ITERATIONS)
        best = min(best, time.perf_counter() - t0)
    return {"iterations": float(REFERENCE_ITERATIONS), "repeats": float(repeats), "seconds": best,
            "ns_per_iteration": best / REFERENCE_ITERATIONS * 1e9}


def in_reference_iterations(seconds: float, ref: Mapping[str, float]) -> float:
    """``seconds`` as a number of reference-loop iterations (``ref`` from :func:`reference_loop`)."""
    return seconds / (ref["ns_per_iteration"] * 1e-9)


def reference_text(ref: Mapping[str, float], interpreter: str = "CPython") -> str:
    """One line saying what the reference loop took."""
    return (f"{interpreter} reference loop (fta_hil.bench.floor: {REFERENCE_ITERATIONS:,} "
            f"iterations of a dict lookup and 3 float operations, best of {ref['repeats']:.0f}): "
            f"{ref['seconds'] * 1e3:.1f} ms, {ref['ns_per_iteration']:.1f} ns per iteration")

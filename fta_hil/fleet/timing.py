"""The real-time figures of a fleet run: one statistic, pooled over every process's samples.

Every latency, jitter and busy-time sample of every process of the run (each worker, a
restarted agent's process, and a killed one's up to its kill, from its live record:
:mod:`fta_hil.fleet.record`) goes into ``timing.npz``; the summary's ``realtime`` section, the
result table and the plots (``fleet_latency.png``, ``fleet_jitter.png``) all give the p50 and
p99 of those pooled samples (:func:`fta_hil.core.metrics.pooled_percentile`, numpy's
``np.percentile``), labelled as such. The per-process figures stay in
``workers_stats[*].timing``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fta_hil.core.metrics import pooled_percentile

__all__ = ["POOLED", "TimingSamples", "realtime_section"]

Array = NDArray[np.float64]

#: what the summary's percentiles are (its ``realtime.statistic``)
POOLED = ("p50/p99 over the samples of every process of the run pooled (timing.npz): each "
          "worker, each restarted agent's process, and a killed process's up to its kill")


def _empty() -> Array:
    return np.zeros(0)


@dataclass
class TimingSamples:
    """Every process's samples (s), concatenated: attitude -> command latency, tick start
    jitter and busy time (one per tick a process ran), the external controllers' latency."""

    latency: Array = field(default_factory=_empty)
    jitter: Array = field(default_factory=_empty)
    busy: Array = field(default_factory=_empty)
    external_latency: Array = field(default_factory=_empty)


def realtime_section(timing: list[dict[str, Any]], samples: TimingSamples) -> dict[str, Any]:
    """The summary's ``realtime`` section from every process's ``timing`` statistics (the
    counts) and their pooled ``samples`` (the percentiles)."""
    ticks = sum(t_["ticks"] for t_ in timing)
    misses = sum(t_["deadline_misses"] for t_ in timing)
    rt: dict[str, Any] = {
        "deadline_misses": int(misses),
        "skipped_ticks": int(sum(t_.get("skipped_ticks", 0) for t_ in timing)),
        "miss_fraction": float(misses / ticks) if ticks else math.nan,
        "processes": len(timing),
        "statistic": POOLED,
    }
    for name, vals in (("jitter", samples.jitter), ("busy", samples.busy),
                       ("latency", samples.latency)):
        rt[f"{name}_p50_s"] = pooled_percentile(vals, 50)
        rt[f"{name}_p99_s"] = pooled_percentile(vals, 99)
        rt[f"{name}_samples"] = int(vals.size)
    rt["note"] = ("latency = ATTITUDE_QUATERNION sent -> its SET_ATTITUDE_TARGET received by the "
                  "vehicle (same process); jitter = tick start - its scheduled start; busy = a "
                  "tick's work")
    # the external controllers' (docs/hil.md), apart: samples sent to a ready vehicle, those
    # answered before the next tick, and the answers' latency (None: no answer)
    ext = samples.external_latency
    rt["external_samples"] = int(sum(t_.get("external_samples", 0) for t_ in timing))
    rt["external_answered"] = int(ext.size)
    for p in (50, 99):
        rt[f"external_latency_p{p}_s"] = pooled_percentile(ext, p) if ext.size else None
    return rt

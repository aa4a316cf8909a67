"""A run's MCAP written after the run from its trajectory (``trajectory.npz``): off the hot
path, at the view's rate, with the same channels as the live view (:mod:`fta_hil.view.channels`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fta_hil.view.channels import FleetView, ViewModel
from fta_hil.view.sink import ViewSink

__all__ = ["decimated_ticks", "write_mcap"]

Array = NDArray[np.float64]


def decimated_ticks(steps: int, dt: float, rate: float) -> NDArray[np.int64]:
    """The ticks a view at ``rate`` (Hz) shows of a run of ``steps`` ticks of ``dt`` (s): every
    ``max(1, round(1 / (rate dt)))``-th from tick 0, and the last."""
    stride = max(1, round(1.0 / (rate * dt)))
    ticks = np.arange(0, steps + 1, stride, dtype=np.int64)
    if ticks[-1] != steps:
        ticks = np.append(ticks, steps)
    return ticks


def write_mcap(path: Path, model: ViewModel, q: Array, omega: Array, *, rate: float,
               field: str = "--mcap") -> dict[str, Any]:
    """Write ``path`` from a run's quaternions ``q`` (``(steps+1, n, 4)``) and applied rate
    commands ``omega`` (``(steps, n, 3)``, ``omega[k]`` held over tick ``k``), at the ticks of
    :func:`decimated_ticks`. A frame at tick ``k`` shows ``q[k]`` and the command held over the
    period ending there, ``omega[k-1]`` (zero at tick 0: nothing was commanded yet), as a
    vehicle's ATTITUDE_TARGET stamped ``k h`` reports it. Returns what was written (path,
    frames, per-topic counts, seconds taken)."""
    t0 = time.perf_counter()
    steps = q.shape[0] - 1
    dt = model.dt
    ticks = decimated_ticks(steps, dt, rate)
    zero = np.zeros((model.n, 3))
    with ViewSink(model, mcap=path, fields=(field, "--live-port")) as sink:
        view: FleetView = sink.view
        for k in ticks:
            t = float(k) * dt
            stamps = np.full(model.n, t)
            view.log_frame(t, q[k], stamps, omega[k - 1] if k > 0 else zero, stamps)
        counts = dict(view.counts)
    return {"live": False, "mcap": str(path), "source": "trajectory", "frames": len(ticks), "counts": counts,
            "rate_hz": rate, "write_s": time.perf_counter() - t0}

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

__all__ = ["decimated", "held_before", "write_mcap"]

Array = NDArray[np.float64]


def decimated(t: Array, rate: float) -> NDArray[np.int64]:
    """The samples a view at ``rate`` (Hz) shows of samples at times ``t`` (s, increasing):
    the first at or after each multiple of ``1 / rate`` (as a vehicle's stream at that rate
    picks its ticks), and the last."""
    grid = np.arange(0.0, float(t[-1]) + 0.5 / rate, 1.0 / rate)
    idx = np.unique(np.searchsorted(t, grid - 1e-9 * max(1.0, float(t[-1]))))
    idx = idx[idx < len(t)]
    if idx[-1] != len(t) - 1:
        idx = np.append(idx, len(t) - 1)
    return idx.astype(np.int64)


def held_before(omega: Array) -> Array:
    """Per sample ``k`` of ``omega`` (``(steps, n, 3)``, ``omega[k]`` held over step ``k``):
    the command held over the step ending at sample ``k``, ``omega[k-1]``, zero at ``k = 0``
    (nothing commanded yet), as a vehicle's ATTITUDE_TARGET stamped ``k h`` reports it. Shape
    ``(steps + 1, n, 3)``."""
    return np.concatenate([np.zeros((1, *omega.shape[1:])), omega], axis=0)


def write_mcap(path: Path, model: ViewModel, t: Array, q: Array, omega: Array, *, rate: float,
               field: str = "--mcap") -> dict[str, Any]:
    """Write ``path`` from a run's samples: times ``t`` (s), quaternions ``q`` (``(m, n, 4)``,
    ``(w, x, y, z)``) and the rate commands ``omega`` (``(m, n, 3)``, rad/s) shown with each
    (:func:`held_before` of a fleet's), at the samples of :func:`decimated`. Returns what was
    written (path, frames, per-topic counts, seconds taken)."""
    t0 = time.perf_counter()
    idx = decimated(t, rate)
    with ViewSink(model, mcap=path, fields=(field, "--live-port")) as sink:
        view: FleetView = sink.view
        for k in idx:
            tk = float(t[k])
            stamps = np.full(model.n, tk)
            view.log_frame(tk, q[k], stamps, omega[k], stamps)
        counts = dict(view.counts)
    return {"live": False, "mcap": str(path), "source": "trajectory", "frames": len(idx),
            "counts": counts, "rate_hz": rate, "write_s": time.perf_counter() - t0}

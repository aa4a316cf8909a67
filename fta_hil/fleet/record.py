"""A worker process's live record: its counters and real-time samples in one memory-mapped file.

A worker started with ``--record FILE`` (:mod:`fta_hil.fleet.process`; the launcher gives every
one its own ``OUT/worker*.record.npy``) keeps its tick counter, deadline misses and sample
counts in the first slots of ``FILE``, and (real time) its per-tick jitter and busy time and its
attitude -> command latency samples in the rest: the arrays it fills tick by tick anyway, no
copy, no system call per tick. What it has written is in the page cache at once, so it is
there for others to read while the run goes and after a SIGKILL:

- the launcher's wait loop reads the counters for its progress bar (fleet ticks and, in real
  time, the misses so far: :func:`read_counters`);
- a process killed by the fault plan (``--fault-kill``) never writes its result file, and its
  samples up to the kill come from here (:func:`killed_timing`), so that ``timing.npz`` pools
  every sample of every process.

The file is a ``.npy`` of float64 (counts are exact up to 2**53): :data:`HEADER` slots of
counters (``T_*``), then ``latency`` (steps x agents), ``jitter`` (steps), ``busy`` (steps) and
``external_latency`` (steps x external agents). A counter is written after the samples it
counts, so a reader never counts a sample not yet written.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from fta_hil.core.metrics import pooled_percentile

__all__ = ["HEADER", "FleetProgress", "Record", "create_record", "killed_timing", "open_counters",
           "read_counters"]

Array = NDArray[np.float64]

#: the counter slots: the next tick to run (= the ticks done, from tick 0), deadline misses, of
#: them skipped ticks, latency samples, external latency samples, the first tick it ran, the
#: spec's steps, agents, external agents
T_TICK, T_MISSES, T_SKIPPED, T_LATENCY, T_EXTERNAL, T_FIRST, T_STEPS, T_AGENTS, T_EXTERNALS = (
    range(9))
HEADER = 16


@dataclass
class Record:
    """The views a worker writes into (plain ndarrays over the mapped file)."""

    counters: Array
    latency: Array
    jitter: Array
    busy: Array
    external_latency: Array


def _views(m: Array, steps: int, agents: int, externals: int) -> Record:
    a = HEADER
    b = a + steps * agents
    c = b + steps
    d = c + steps
    return Record(m[:HEADER], m[a:b], m[b:c], m[c:d], m[d:d + steps * externals])


def create_record(path: Path, steps: int, agents: int, externals: int = 0, *,
                  first_tick: int = 0) -> Record:
    """Create ``path`` (written aside, then renamed: a reader sees the whole file or none) for
    a run of ``steps`` ticks of ``agents`` agents (``externals`` of them external)."""
    tmp = path.with_name(path.name + ".tmp")
    size = HEADER + steps * (agents + 2 + externals)
    m = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float64, shape=(size,))
    os.replace(tmp, path)
    arr = m.view(np.ndarray)
    rec = _views(arr, steps, agents, externals)
    rec.counters[:] = 0.0
    rec.counters[T_TICK] = rec.counters[T_FIRST] = float(first_tick)
    rec.counters[T_STEPS], rec.counters[T_AGENTS], rec.counters[T_EXTERNALS] = (
        float(steps), float(agents), float(externals))
    return rec


def open_counters(path: Path) -> Array | None:
    """The counters of the record at ``path``, mapped read-only (None: no record yet, or not
    a whole one)."""
    try:
        m = np.load(path, mmap_mode="r")
    except (OSError, ValueError):
        return None
    if m.dtype != np.float64 or m.ndim != 1 or m.shape[0] < HEADER:
        return None
    return np.asarray(m[:HEADER])


def read_counters(counters: Array) -> dict[str, int]:
    """``tick`` (the next tick to run), ``first_tick``, ``misses``, ``skipped``, ``latency``
    (samples) of mapped counters."""
    c = np.array(counters)  # one copy: the values read together
    return {"tick": int(c[T_TICK]), "first_tick": int(c[T_FIRST]), "misses": int(c[T_MISSES]),
            "skipped": int(c[T_SKIPPED]), "latency": int(c[T_LATENCY])}


def killed_timing(path: Path) -> tuple[dict[str, Any], Array, Array, Array, Array] | None:
    """A killed process's timing up to its kill: the statistics its result file would have had
    (``ticks``, ``first_tick``, ``deadline_misses``, ``skipped_ticks``, ``latency_samples``,
    ...) and its latency, jitter (the ticks it ran), busy and external latency samples; None
    without a record."""
    try:
        m = np.array(np.load(path, mmap_mode="r"))
    except (OSError, ValueError):
        return None
    c = m[:HEADER]
    steps, agents, externals = int(c[T_STEPS]), int(c[T_AGENTS]), int(c[T_EXTERNALS])
    rec = _views(m, steps, agents, externals)
    first, tick = int(c[T_FIRST]), int(c[T_TICK])
    lat = rec.latency[: int(c[T_LATENCY])].copy()
    ext = rec.external_latency[: int(c[T_EXTERNAL])].copy()
    jit = rec.jitter[first:tick].copy()
    busy = rec.busy[first:tick].copy()
    ran = tick - first
    timing: dict[str, Any] = {
        "ticks": float(ran), "first_tick": float(first),
        "deadline_misses": float(c[T_MISSES]), "skipped_ticks": float(c[T_SKIPPED]),
        "miss_fraction": float(c[T_MISSES]) / max(1, ran),
        "latency_samples": float(lat.size), "external_latency_samples": float(ext.size),
        "from_record": True,  # read from the live record: the process was killed
    }
    for name, vals in (("jitter", jit), ("busy", busy), ("latency", lat),
                       ("external_latency", ext)):
        for p in (50, 99):
            timing[f"{name}_p{p}_s"] = pooled_percentile(vals, p)
    return timing, lat, jit, busy, ext


class _Running(Protocol):
    """What :class:`FleetProgress` reads of a launched process (the launcher's ``_Proc``)."""

    record: Path | None
    role: str
    killed_at: float | None


class FleetProgress:
    """The launcher's progress bar of a fleet run (:class:`fta_hil.progress.Progress`): the
    fleet's ticks (the slowest running worker's; a restarted agent's process joins late and is
    not waited for) and, in real time, the deadline misses so far of every process, killed ones
    included. :meth:`poll` reads the processes' live records, at most every ``every`` s; the
    workers' loops do nothing for it but the counter stores they make anyway."""

    def __init__(self, steps: int, realtime: bool, *, label: str = "fleet",
                 every: float = 0.1) -> None:
        from fta_hil.progress import Progress

        self.bar = Progress(label, float(steps), unit="ticks")
        self.realtime = realtime
        self.every = every
        self.ticks = 0
        self._next = 0.0
        self._mapped: dict[Path, Array] = {}

    def _counters(self, path: Path) -> dict[str, int] | None:
        m = self._mapped.get(path)
        if m is None:
            m = open_counters(path)
            if m is None:
                return None
            self._mapped[path] = m
        return read_counters(m)

    def poll(self, procs: Sequence[_Running], *, force: bool = False) -> None:
        """Read the records (not more often than ``every`` s unless ``force``) and redraw."""
        if not self.bar.enabled:
            return
        now = time.monotonic()
        if now < self._next and not force:
            return
        self._next = now + self.every
        running: list[int] = []
        misses = 0
        for p in procs:
            c = None if p.record is None else self._counters(p.record)
            if c is None:
                if p.role == "worker" and p.killed_at is None:
                    running.append(0)  # not set up yet
                continue
            misses += c["misses"]
            if p.role == "worker" and p.killed_at is None:
                running.append(c["tick"])
        self.ticks = max(self.ticks, min(running, default=0))
        note = f"misses {misses}" if self.realtime else ""
        if self.ticks == 0:
            note = "setting up" + (f", {note}" if note and misses else "")
        self.bar.update(float(self.ticks), note=note)

    def close(self, procs: Sequence[_Running], *, completed: bool) -> None:
        if completed:
            self.poll(procs, force=True)
        self.bar.close(completed=completed)

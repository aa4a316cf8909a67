"""``fta-hil bench soak --minutes M``: a real-time fleet left running, watched for leaks and
for deadline misses that creep in over time.

One launch of a real-time fleet (100 Hz by default, a ring with one Lipschitz agent, as in
``fta-hil bench fleet``) for ``M`` minutes. From outside, by PID (``run_fleet``'s ``on_start``
hook hands them over), a sampler thread reads every worker's ``VmRSS``, thread count
(``/proc/<pid>/status``) and open file descriptors (``/proc/<pid>/fd``) several times per
interval. The workers write their per-tick start jitter, busy time and miss flags into their
result. Per interval (every 10 s, or ``M * 60 / 12`` s for runs shorter than 2 minutes) the
report gives each worker's RSS and descriptors at the end of the interval, its misses in the
interval and its jitter p99.

Verdict "no growth past warm-up": over the second half of the run (the first half is the
warm-up), for each worker the least-squares slope of RSS against time is below
``GROWTH_BOUND_MIB_PER_MIN``. Nothing a worker records grows as it runs: its trajectory and
timing arrays, latency samples included (one per agent and tick), are allocated for the whole
run and touched before the first tick (``fta_hil.fleet.process._prefault``); a list of floats
cost 40 bytes per sample. And its descriptor and thread counts in the second half never exceed
their warm-up maxima (Zenoh's runtime starts and ends threads).
"""

from __future__ import annotations

import itertools
import math
import os
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fta_hil.errors import ConfigError
from fta_hil.fleet.launch import FleetResult, run_fleet, split_agents
from fta_hil.fleet.spec import FleetSpec, PortPlan, spec_from_scenario

__all__ = ["GROWTH_BOUND_MIB_PER_MIN", "run_bench_soak"]

#: allowed RSS slope past warm-up per worker (MiB per minute): 1 MiB per minute is 60 MiB an
#: hour, a leak still worth fixing, but below what a short run resolves
GROWTH_BOUND_MIB_PER_MIN = 1.0


@dataclass(frozen=True)
class Sample:
    t: float  # time.monotonic()
    pid: int
    rss_kib: int
    threads: int
    fds: int


def read_status(pid: int) -> tuple[int, int] | None:
    """``(VmRSS in KiB, Threads)`` of ``pid``, or None once it is gone."""
    try:
        text = (Path("/proc") / str(pid) / "status").read_text()
    except OSError:
        return None
    rss = threads = None
    for line in text.splitlines():
        if line.startswith("VmRSS:"):
            rss = int(line.split()[1])
        elif line.startswith("Threads:"):
            threads = int(line.split()[1])
    if rss is None or threads is None:  # a zombie has no VmRSS
        return None
    return rss, threads


def count_fds(pid: int) -> int | None:
    try:
        return len(os.listdir(Path("/proc") / str(pid) / "fd"))
    except OSError:
        return None


@dataclass
class Sampler:
    """Samples processes by PID in a background thread every ``period`` seconds."""

    period: float
    samples: list[Sample] = field(default_factory=list)
    pids: list[int] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self, pids: Sequence[int]) -> None:
        self.pids = list(pids)
        self._thread = threading.Thread(target=self._loop, name="soak-sampler", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        nxt = time.monotonic()
        while not self._stop.is_set():
            for pid in self.pids:
                st = read_status(pid)
                fds = count_fds(pid)
                if st is not None and fds is not None:
                    self.samples.append(Sample(time.monotonic(), pid, st[0], st[1], fds))
            nxt += self.period
            self._stop.wait(max(0.0, nxt - time.monotonic()))

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)


def _slope_per_min(t: np.ndarray, y: np.ndarray) -> float:
    """Least-squares slope of ``y`` against ``t`` (s), per minute; nan for < 3 points."""
    if len(t) < 3 or float(np.ptp(t)) <= 0:
        return math.nan
    return float(np.polyfit(t, y, 1)[0]) * 60.0


def _theil_sen_per_min(t: np.ndarray, y: np.ndarray) -> float:
    """Median of the pairwise slopes, per minute: steady growth shows in it, a single step
    (a buffer grown once under a stall) hardly does. Reported beside the verdict's slope."""
    if len(t) < 3:
        return math.nan
    i, j = np.triu_indices(len(t), 1)
    dt = t[j] - t[i]
    ok = dt > 0
    return float(np.median((y[j] - y[i])[ok] / dt[ok])) * 60.0 if ok.any() else math.nan


def interval_for(minutes: float) -> float:
    """Report interval (s): 10 s, or a twelfth of shorter runs."""
    return min(10.0, minutes * 60.0 / 12.0)


def run_bench_soak(minutes: float, *, agents: int = 32, workers: int = 2,
                   transport: str = "zenoh",
                   zenoh_mode: str = "peer", rate: float = 100.0, interval: float | None = None,
                   seed: int = 0, out: Callable[[str], None] = print) -> dict[str, Any]:
    """Run the soak; print the table through ``out`` and return every figure."""
    from fta_hil.bench.fleet import ring_scenario

    if not (math.isfinite(minutes) and minutes > 0):
        raise ConfigError("--minutes", minutes, "a finite number > 0")
    if not 2 <= agents <= 254:
        raise ConfigError("--agents", agents, "an integer in [2, 254]")
    split_agents(agents, workers)  # checks --workers
    dt = 1.0 / rate
    steps = round(minutes * 60.0 / dt)
    every = interval if interval is not None else interval_for(minutes)
    per = max(1, round(every / dt))  # ticks per interval
    n_int = math.ceil(steps / per)
    sc = ring_scenario(agents, seed)
    spec = spec_from_scenario(sc, duration=steps * dt, dt=dt, transport=transport, mode="realtime",
                              ports=PortPlan.free(agents, seed=seed + os.getpid()),
                              protocol=sc.protocol, tlog=False)
    sampler = Sampler(period=min(1.0, per * dt / 5.0))
    out(f"soak: {agents} agents ({sc.graph.describe()}), {transport}"
        f"{f' ({zenoh_mode})' if spec.mesh.endpoints else ''}, {workers} worker(s), real time "
        f"{rate:g} Hz, {steps * dt / 60:.3g} min; report every {per * dt:g} s")
    res, per_tick = _run_watched(spec, workers, zenoh_mode, sampler)
    stats = res.summary["workers_stats"]
    pids = sampler.pids
    by_pid = {p: [s for s in sampler.samples if s.pid == p] for p in pids}
    starts = [float(stats[w]["run_start_monotonic"]) for w in range(len(pids))]
    intervals = _intervals(by_pid, pids, starts, per_tick, per, steps, dt)
    blocks = split_agents(agents, workers)
    verdicts = [_verdict(by_pid[pid], pid, len(blocks[w]), starts[w], per, steps, dt)
                for w, pid in enumerate(pids)]
    reported = [int(st["timing"]["deadline_misses"]) for st in stats]
    counted = [int(np.count_nonzero(pt["missed"])) for pt in per_tick]
    no_growth = all(v["no_growth"] for v in verdicts)
    figs: dict[str, Any] = {
        "minutes": steps * dt / 60.0, "agents": agents, "workers": workers,
        "transport": transport, "zenoh_mode": zenoh_mode, "rate_hz": rate, "steps": steps,
        "interval_s": per * dt, "ticks_per_interval": per, "n_intervals": n_int,
        "sample_period_s": sampler.period, "samples": len(sampler.samples), "worker_pids": pids,
        "intervals": intervals,
        "deadline_misses_reported": reported, "deadline_misses_counted": counted,
        "deadline_misses": sum(reported), "miss_fraction": sum(reported) / (steps * workers),
        "realtime": res.summary["realtime"], "per_worker": verdicts,
        "growth_bound_mib_per_min": GROWTH_BOUND_MIB_PER_MIN,
        "no_growth_past_warmup": no_growth,
    }
    _print(figs, out)
    return figs


def _run_watched(spec: FleetSpec, workers: int, zenoh_mode: str, sampler: Sampler
                 ) -> tuple[FleetResult, list[dict[str, np.ndarray]]]:
    """Run the fleet with ``sampler`` watching its workers from their start on; the fleet's
    result and each worker's per-tick ``jitter``, ``busy`` and ``missed`` arrays."""
    with tempfile.TemporaryDirectory(prefix="fta-soak-") as d:
        try:
            res = run_fleet(spec, Path(d), workers=workers, compare=False, zenoh_mode=zenoh_mode,
                            on_start=sampler.start)
        finally:
            sampler.stop()
        per_tick = []
        for w in range(workers):
            with np.load(Path(d) / f"worker{w}.npz") as z:
                per_tick.append({k: np.array(z[k]) for k in ("jitter", "busy", "missed")})
    return res, per_tick


def _intervals(by_pid: dict[int, list[Sample]], pids: Sequence[int], starts: Sequence[float],
               per_tick: Sequence[dict[str, np.ndarray]], per: int, steps: int, dt: float
               ) -> list[dict[str, Any]]:
    """One report row per interval of ``per`` ticks: per worker (its run began at monotonic
    ``starts[w]``) the last sample inside the interval, its misses and its jitter p99."""
    intervals: list[dict[str, Any]] = []
    for j in range(math.ceil(steps / per)):
        lo, hi = j * per, min((j + 1) * per, steps)
        row: dict[str, Any] = {"index": j, "t_start_s": lo * dt, "t_end_s": hi * dt,
                               "ticks": hi - lo, "rss_mib": [], "fds": [], "threads": [],
                               "rss_samples": [], "misses": [], "jitter_p99_s": []}
        for w, pid in enumerate(pids):
            t0 = starts[w]
            inside = [s for s in by_pid[pid] if t0 + lo * dt <= s.t < t0 + hi * dt]
            last = inside[-1] if inside else None
            row["rss_samples"].append(len(inside))
            row["rss_mib"].append(last.rss_kib / 1024.0 if last else math.nan)
            row["fds"].append(last.fds if last else -1)
            row["threads"].append(last.threads if last else -1)
            row["misses"].append(int(np.count_nonzero(per_tick[w]["missed"][lo:hi])))
            row["jitter_p99_s"].append(float(np.percentile(per_tick[w]["jitter"][lo:hi], 99)))
        row["misses_total"] = sum(row["misses"])
        intervals.append(row)
    return intervals


def _verdict(samples: Sequence[Sample], pid: int, agents: int, t0: float, per: int, steps: int,
             dt: float) -> dict[str, Any]:
    """One worker's verdict over the second half of its run (begun at monotonic ``t0``): RSS
    slope below the bound, descriptors and threads no more than during warm-up."""
    run_s = steps * dt
    half = [s for s in samples if t0 + run_s / 2 <= s.t < t0 + run_s]
    ts = np.array([s.t - t0 for s in half])
    rss = np.array([s.rss_kib / 1024.0 for s in half])
    slope = _slope_per_min(ts, rss)
    warm = [s for s in samples if s.t < t0 + run_s / 2]  # setup + first half
    fds = sorted({s.fds for s in half})
    threads = sorted({s.threads for s in half})
    # descriptors and threads may come and go (Zenoh's runtime), but not grow past warm-up
    fds_ok = bool(half and warm and fds[-1] <= max(s.fds for s in warm))
    threads_ok = bool(half and warm and threads[-1] <= max(s.threads for s in warm))
    ok = bool(math.isfinite(slope) and slope < GROWTH_BOUND_MIB_PER_MIN and fds_ok
              and threads_ok)
    return {
        "pid": pid, "agents": agents, "samples_second_half": len(half),
        "rss_first_mib": samples[0].rss_kib / 1024.0 if samples else math.nan,
        "rss_last_mib": samples[-1].rss_kib / 1024.0 if samples else math.nan,
        "rss_peak_mib": max((s.rss_kib for s in samples), default=0) / 1024.0,
        "rss_slope_mib_per_min": slope,
        "rss_theil_sen_mib_per_min": _theil_sen_per_min(ts, rss),
        "largest_interval_step_mib": _largest_step(samples, t0, per * dt, run_s),
        "fds_second_half": fds, "threads_second_half": threads, "fds_within_warmup": fds_ok,
        "threads_within_warmup": threads_ok, "no_growth": ok,
    }


def _largest_step(samples: Sequence[Sample], t0: float, every: float, run_s: float) -> float:
    """Largest RSS rise (MiB) between the ends of consecutive report intervals of the run."""
    ends = []
    for j in range(1, math.ceil(run_s / every) + 1):
        inside = [s for s in samples if s.t < t0 + min(j * every, run_s)]
        if inside:
            ends.append(inside[-1].rss_kib / 1024.0)
    return max((b - a for a, b in itertools.pairwise(ends)), default=math.nan)


def _print(f: dict[str, Any], out: Callable[[str], None]) -> None:
    k = f["workers"]
    ws = "/".join(f"w{w}" for w in range(k))
    out(f"  {'t (s)':>13}  {'RSS ' + ws + ' (MiB)':>{max(18, 8 * k + 6)}}  "
        f"{'fds ' + ws:>{max(9, 4 * k + 4)}}  {'misses':>6}  {'jitter p99 (ms)':>15}")
    for r in f["intervals"]:
        rss = " / ".join("   n/a" if math.isnan(x) else f"{x:6.1f}" for x in r["rss_mib"])
        fds = " / ".join(f"{x:3d}" for x in r["fds"])
        out(f"  {r['t_start_s']:6.1f}-{r['t_end_s']:6.1f}  {rss:>{max(18, 8 * k + 6)}}  "
            f"{fds:>{max(9, 4 * k + 4)}}  {r['misses_total']:6d}  "
            f"{max(r['jitter_p99_s']) * 1e3:15.3f}")
    total = f["steps"] * k
    out(f"deadline misses: {f['deadline_misses']} of {total} worker-ticks "
        f"({100 * f['miss_fraction']:.2f} %); per worker {f['deadline_misses_reported']}")
    rt = f["realtime"]
    out(f"jitter p50/p99 {rt['jitter_p50_s'] * 1e3:.3f} / {rt['jitter_p99_s'] * 1e3:.3f} ms, "
        f"latency p50/p99 {rt['latency_p50_s'] * 1e3:.3f} / {rt['latency_p99_s'] * 1e3:.3f} ms "
        "(worst worker)")
    for w, v in enumerate(f["per_worker"]):
        out(f"worker {w} ({v['agents']} agents): RSS {v['rss_first_mib']:.1f} at start, "
            f"peak {v['rss_peak_mib']:.1f}, last sample {v['rss_last_mib']:.1f} MiB; second half: slope "
            f"{v['rss_slope_mib_per_min']:+.2f} MiB/min "
            f"(Theil-Sen slope {v['rss_theil_sen_mib_per_min']:+.2f}; largest rise in one "
            f"interval {v['largest_interval_step_mib']:.2f} MiB); fds {v['fds_second_half']}, "
            f"threads {v['threads_second_half']}")
    word = "yes" if f["no_growth_past_warmup"] else "NO"
    out(f"no growth past warm-up: {word} (second half of the run: RSS slope "
        f"< {f['growth_bound_mib_per_min']:g} MiB/min per worker; fds and "
        "threads no more than during warm-up)")

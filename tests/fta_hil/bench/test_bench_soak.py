"""``fta-hil bench soak``: a short real run through the command line, its figures checked."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fta_hil.bench.soak import (
    GROWTH_BOUND_MIB_PER_MIN,
    Sample,
    _verdict,
    count_fds,
    interval_for,
    read_status,
    run_bench_soak,
)
from fta_hil.errors import ConfigError
from tests.helpers import ROOT


def _run(args: list[str], timeout: float) -> tuple[int, str, str]:
    """``fta-hil`` in its own process group, stopped (group and PID) whatever happens."""
    proc = subprocess.Popen([sys.executable, "-m", "fta_hil.cli", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
        return proc.returncode, out, err
    finally:
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _is_worker(pid: int) -> bool:
    try:
        cmd = (Path("/proc") / str(pid) / "cmdline").read_bytes()
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return b"fta_hil.fleet.process" in cmd and state != "Z"


def test_short_soak_reports_measured_figures() -> None:
    n, workers = 8, 2
    rc, out, err = _run(["bench", "soak", "--minutes", "0.1", "--agents", str(n), "--workers",
                         str(workers), "--json"], timeout=120)
    assert rc == 0, err[-2000:]
    table, _, js = out.partition("\n{")
    f = json.loads("{" + js)
    assert "no growth past warm-up: " in table and "deadline misses: " in table
    # 0.1 min at 100 Hz, reported every 6 s / 12 = 0.5 s: 12 intervals of 50 ticks
    assert interval_for(0.1) == pytest.approx(0.5)
    assert f["steps"] == 600 and f["ticks_per_interval"] == 50 and f["n_intervals"] == 12
    rows = f["intervals"]
    assert len(rows) == 12 and [r["ticks"] for r in rows] == [50] * 12
    assert [r["index"] for r in rows] == list(range(12))
    assert rows[0]["t_start_s"] == 0.0 and rows[-1]["t_end_s"] == pytest.approx(6.0)
    assert len(table.strip().splitlines()) >= 1 + 1 + 12  # title, header, one line a row
    pids = f["worker_pids"]
    assert len(set(pids)) == workers and all(isinstance(p, int) for p in pids)
    # RSS sampled by PID: a Python process with numpy, Zenoh and 4 agents, 20 MiB .. 2 GiB
    for r in rows:
        assert len(r["rss_mib"]) == workers
        for rss in r["rss_mib"]:
            assert math.isfinite(rss) and 20.0 < rss < 2048.0, r
        assert all(k >= 2 for k in r["rss_samples"]), r  # every 0.1 s: about 5 an interval
        assert all(fd > 3 for fd in r["fds"]) and all(t >= 1 for t in r["threads"])
        assert all(isinstance(m, int) and 0 <= m <= 50 for m in r["misses"])
        assert r["misses_total"] == sum(r["misses"])
        assert all(0.0 <= j < 1.0 for j in r["jitter_p99_s"])
    assert f["samples"] >= sum(sum(r["rss_samples"]) for r in rows) >= 12 * workers * 2
    # the per-interval misses add up to what each worker itself counted in its run loop
    for w in range(workers):
        per = [r["misses"][w] for r in rows]
        assert sum(per) == f["deadline_misses_reported"][w] == f["deadline_misses_counted"][w]
    assert f["deadline_misses"] == sum(f["deadline_misses_reported"])
    assert f["realtime"]["deadline_misses"] == f["deadline_misses"]
    assert f["miss_fraction"] == pytest.approx(f["deadline_misses"] / (600 * workers))
    # the verdict's inputs
    for v in f["per_worker"]:
        assert v["agents"] == n // workers and v["samples_second_half"] >= 10
        assert 0.0 < v["rss_first_mib"] <= v["rss_peak_mib"] and v["rss_last_mib"] > 20.0
        assert math.isfinite(v["rss_slope_mib_per_min"])
        assert math.isfinite(v["rss_theil_sen_mib_per_min"])
        assert math.isfinite(v["largest_interval_step_mib"]) and v["largest_interval_step_mib"] < 50
        lat = f["realtime"]["latency_p50_s"]
        assert math.isfinite(lat) and lat > 0
        assert v["fds_second_half"] and v["threads_second_half"]
        # the verdict follows from its inputs: the slope against the bound, and descriptors
        # and threads of the second half against the warm-up's
        assert v["no_growth"] == (v["rss_slope_mib_per_min"] < GROWTH_BOUND_MIB_PER_MIN
                                  and v["fds_within_warmup"] and v["threads_within_warmup"])
        assert f["growth_bound_mib_per_min"] == GROWTH_BOUND_MIB_PER_MIN
    assert isinstance(f["no_growth_past_warmup"], bool)
    assert f["no_growth_past_warmup"] == all(v["no_growth"] for v in f["per_worker"])
    assert not any(_is_worker(p) for p in pids)  # the fleet's workers were all stopped


def _samples(slope_mib_per_min: float, *, fds_after: int = 40, threads_after: int = 9,
             seed: int = 1) -> list[Sample]:
    """A minute of samples every 0.5 s from t0 = 100 s: RSS 100 MiB growing at the given
    slope plus 16 KiB of seeded noise; 40 descriptors and 9 threads, ``fds_after`` and
    ``threads_after`` in the second half."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(121):
        t = 0.5 * k
        rss = 100 * 1024 + slope_mib_per_min * 1024 * t / 60 + int(rng.integers(-16, 17))
        late = t >= 30.0
        out.append(Sample(100.0 + t, 7, int(rss), threads_after if late else 9,
                          fds_after if late else 40))
    return out


def test_the_verdict_sees_growth_and_leaked_descriptors() -> None:
    """The verdict on synthetic samples: the fitted slope is the one put in, and growth above
    the bound, or more descriptors or threads than during warm-up, is a "no"."""
    def verdict(samples: list[Sample]) -> dict[str, Any]:
        return _verdict(samples, 7, 4, 100.0, per=100, steps=6000, dt=0.01)

    flat = verdict(_samples(0.0))
    assert flat["no_growth"] is True and flat["samples_second_half"] == 60
    assert abs(float(flat["rss_slope_mib_per_min"])) < 0.05
    grow = verdict(_samples(3.0))
    assert float(grow["rss_slope_mib_per_min"]) == pytest.approx(3.0, abs=0.05)
    assert grow["no_growth"] is False
    assert verdict(_samples(0.9))["no_growth"] is True  # below the bound of 1 MiB/min
    leak = verdict(_samples(0.0, fds_after=41))
    assert leak["fds_within_warmup"] is False and leak["no_growth"] is False
    threads = verdict(_samples(0.0, threads_after=10))
    assert threads["threads_within_warmup"] is False and threads["no_growth"] is False
    assert verdict(_samples(0.0, fds_after=39, threads_after=8))["no_growth"] is True


def test_samplers_read_this_process() -> None:
    st = read_status(os.getpid())
    assert st is not None and st[0] > 10 * 1024 and st[1] >= 1
    fds = count_fds(os.getpid())
    assert fds is not None and fds >= 3
    assert read_status(2**22 + 1) is None and count_fds(2**22 + 1) is None  # above pid_max


def test_soak_configuration_errors() -> None:
    with pytest.raises(ConfigError, match="--agents"):
        run_bench_soak(0.2, agents=1)
    with pytest.raises(ConfigError, match="workers = 3"):
        run_bench_soak(0.2, agents=2, workers=3)
    rc, _, err = _run(["bench", "soak", "--minutes", "0"], timeout=60)
    assert rc == 2 and "--minutes = '0'" in err and "Traceback" not in err

"""``fta-hil bench live --quick``: a real-time fleet of 16 with the view off, then on, for real
(worker processes, the ``fta-hil view`` process, its WebSocket server), and the post-run MCAP.

What would be wrong if the code were: a view that hears no vehicle or logs no frame (its
figures would be zero), one whose requests for 30 Hz streams are not taken (about 10 samples a
second per vehicle, the default, instead of about 30), a view that fails (its error), a row
missing for either side of the comparison.
"""

from __future__ import annotations

from typing import Any

from fta_hil.bench.live import run_bench_live


def test_bench_live_quick() -> None:
    lines: list[str] = []
    # the view scheduled normally: on a CI host whose cores other tests keep busy, an idle-class
    # view could be starved past the end of these short runs (the bench's default is idle)
    figs: dict[str, Any] = run_bench_live(quick=True, sched="normal", out=lines.append)
    runs = figs["runs"]
    assert [r["view"] for r in runs] == ["off", "on"] and figs["agents"] == 16
    on = runs[1]
    assert on["error"] is None and on["vehicles"] == 16
    # 16 vehicles x (ATTITUDE_QUATERNION + ATTITUDE_TARGET) at 30 Hz for ~1 s of run (plus the
    # heartbeats and status; minus the first ticks before the requests were taken)
    assert 16 * 2 * 30 * 0.7 <= on["datagrams"] <= 16 * 2 * 30 * 1.0 + 16 * 2 * 3
    assert 25 <= on["frames"] <= 32
    assert 0 < on["view_cpu_s"] and 0 < on["view_cpu_share"] < 1
    for r in runs:
        assert 0.0 <= r["miss_fraction"] <= 1.0 and r["workers_cpu_s"] > 0
    assert figs["workers_cpu_on_s"] == on["workers_cpu_s"] and figs["view_cpu_s"] > 0
    assert any(ln.startswith("CPU, median: the workers' ticks") for ln in lines)
    mc = figs["post_run_mcap"]
    assert mc["frames"] == 31 and mc["mcap_bytes"] > 10_000 and mc["mcap_write_s"] > 0
    assert figs["worst_miss_on"] == on["miss_fraction"]
    assert any(ln.startswith("misses, median of 1 run(s): view off") for ln in lines)
    assert any(ln.startswith("run.mcap after the run (16 agents, 100 ticks -> 31 frames)")
               for ln in lines)

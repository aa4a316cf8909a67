"""``fta-hil bench hosts --quick``: a fleet of 12 in 3 worker processes over two connected
routers, for real (the processes, the routers, the delay, the reference), and the round trip
through one router and through two.

What would be wrong if the code were: a delay that lockstep ignores (the tick rate would not
fall: 5 ms per tick caps it at 200 ticks/s), two routers that do not route between each other
(the processes on the second router would never see their neighbours: exit status 3), a run
that stops equalling the reference under a delay or over two routers, a real-time run whose
start is not agreed (the processes would not run their ticks).
"""

from __future__ import annotations

from typing import Any

import pytest

from fta_hil.bench.hosts import _blocks, run_bench_hosts

#: one xdist worker runs the module, so its module fixture (a whole quick bench) runs once
pytestmark = pytest.mark.xdist_group("bench-hosts")


@pytest.fixture(scope="module")
def quick() -> tuple[dict[str, Any], list[str]]:
    lines: list[str] = []
    return run_bench_hosts(quick=True, out=lines.append), lines


def test_blocks_cover_the_ring_once() -> None:
    assert _blocks(48, 6) == [(0, 7), (8, 15), (16, 23), (24, 31), (32, 39), (40, 47)]
    assert _blocks(12, 3) == [(0, 3), (4, 7), (8, 11)]
    assert _blocks(10, 3) == [(0, 2), (3, 6), (7, 9)]


def test_lockstep_over_two_routers_with_a_delay(quick: tuple[dict[str, Any], list[str]]) -> None:
    figs, lines = quick
    ls = figs["lockstep"]
    assert [(r["routers"], r["delay_s"]) for r in ls] == [(2, 0.0), (2, 5e-3)]
    for r in ls:
        assert r["exit_codes"] == [0, 0, 0] and r["processes"] == 3 and r["n"] == 12
        assert r["equal"] is True and r["max_diff"] == 0.0, r  # two routers and delays too
        assert r["ticks"] == 50 and r["ticks_per_s"] * r["tick_s"] == pytest.approx(1.0)
        assert r["agent_ticks_per_s"] == pytest.approx(12 * r["ticks_per_s"])
    fast, slow = ls
    # 5 ms on each state from another process: every tick waits at least that long
    assert slow["tick_s"] >= 5e-3 and slow["ticks_per_s"] <= 200.0
    assert fast["ticks_per_s"] > slow["ticks_per_s"]
    assert slow["tick_rise_s"] == pytest.approx(slow["tick_s"] - fast["tick_s"])
    assert slow["tick_rise_s"] > 0.0
    # each of the 3 processes gets 2 states from other processes per tick (a ring's 2
    # boundaries), each delayed (and a state said again after a long wait, once more)
    assert fast["delayed"] == 0 and slow["delayed"] >= 3 * 2 * 50
    assert figs["all_equal"] is True
    assert any("every lockstep run equal to the reference bit for bit: True" in ln for ln in lines)


def test_realtime_over_two_routers(quick: tuple[dict[str, Any], list[str]]) -> None:
    figs, lines = quick
    rt = figs["realtime"]
    [two] = rt
    assert two["routers"] == 2 and two["exit_codes"] == [0, 0, 0]
    # 0.5 s at 100 Hz: every process from tick 0, or (a process late on a loaded machine) the
    # next tick of the agreed grid
    assert 3 * 50 - 10 <= two["worker_ticks"] <= 3 * 50
    assert 0.0 <= two["miss_fraction"] <= 1.0 and two["deadline_misses"] <= two["worker_ticks"]
    assert two["equal"] is not None and two["max_diff"] >= 0.0
    # process 2 is on the proposer's router (agent 0's process), process 1 on the other
    assert two["rtt_same_router_s"] > 0 and two["rtt_other_router_s"] > 0
    for routers in (1, 2):
        for ping in figs["router_round_trip"][routers]:
            assert ping["routers"] == routers and ping["rounds"] == 200
            assert 0.0 < ping["min_s"] <= ping["p50_s"] <= ping["p90_s"] < 0.1
    hop = figs["per_router"][0]
    assert hop["rtt_added_s"] == pytest.approx(two["rtt_other_router_s"] - two["rtt_same_router_s"])
    assert any(ln.startswith("per added router, 3 processes") for ln in lines)

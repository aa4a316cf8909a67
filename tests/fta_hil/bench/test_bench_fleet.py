"""``fta-hil bench fleet`` prints its floors, measured in the same run, beside its figures.

The quick bench runs here with its launched fleets (lockstep, real time, compiled against pure,
across processes) replaced by fixed figures: those launches are the README command's to run
(``tests/fta_hil/cli/test_cli.py``); what is checked here is that the floors (the CPython
reference loop, the bare agent-tick) are really measured, sane, and that every ratio printed and
put into the figures is the one its numbers give. The worker's tick by phase is measured for
real, and so are the external controllers (``examples/firmware_over_mavlink.py`` processes
flying agents of real fleets): their figures are there, finite, consistent, and their lockstep
runs equal the reference.
"""

from __future__ import annotations

import json
import math
from typing import Any

import pytest

from fta_hil.bench import fleet as bf
from fta_hil.bench.floor import REFERENCE_ITERATIONS

Quick = tuple[dict[str, Any], list[str]]
_RATES = {("loopback", 1): 40_000.0, ("zenoh", 2): 25_000.0}  # agent-ticks/s of the fake fleets


def _fake_run(n: int, transport: str, workers: int, mode: str, duration: float,
              zenoh_mode: str = "peer", idle: str = "sleep") -> dict[str, Any]:
    rt = {"miss_fraction": 0.0, "jitter_p50_s": 1e-4, "jitter_p99_s": 5e-4, "latency_p50_s": 2e-4,
          "latency_p99_s": 4e-4, "busy_p50_s": 3e-4}
    return {"n": n, "transport": transport, "workers": workers, "mode": mode,
            "zenoh_mode": zenoh_mode, "idle": idle, "agent_ticks_per_s": _RATES[(transport, workers)],
            "equal": True, "realtime": rt}


def _fake_compiled_vs_pure(n: int, ticks: int, rounds: int = 2) -> dict[str, Any]:
    row = {"mesh": 2.0, "plants": 6.0, "controllers": 10.0, "setpoints": 2.5, "tick": 21.0}
    return {"agents": n, "ticks": ticks, "rounds": rounds, "compiled": False, "installed": dict(row),
            "pure": dict(row), "ratio": None}


def _fake_split(spec: Any, seconds: float) -> dict[str, float]:
    return {"miss_fraction": 0.0, "latency_p50_s": 3e-4, "latency_p99_s": 1e-3}


#: one xdist worker runs the module, so its module fixture (a whole quick bench) runs once
pytestmark = pytest.mark.xdist_group("bench-fleet")


@pytest.fixture(scope="module")
def quick() -> Quick:
    mp = pytest.MonkeyPatch()
    mp.setattr(bf, "_run", _fake_run)
    mp.setattr(bf, "compiled_vs_pure", _fake_compiled_vs_pure)
    mp.setattr("fta_hil.bench.split.measure_split_latency", _fake_split)
    lines: list[str] = []
    try:
        figs = bf.run_bench_fleet(quick=True, out=lines.append)
    finally:
        mp.undo()
    return figs, lines


def _close(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=1e-9)


def test_the_reference_loop_is_timed_at_the_start_and_the_end(quick: Quick) -> None:
    figs, lines = quick
    for key in ("reference_loop", "reference_loop_end"):
        ref = figs["floors"][key]
        assert ref["iterations"] == REFERENCE_ITERATIONS and ref["repeats"] >= 1
        # a CPython iteration of a dict lookup and 3 float operations: tens of ns on a 2020s
        # core, never below 1 ns nor above 10 us even on a loaded machine
        assert 1.0 < ref["ns_per_iteration"] < 10_000.0
        assert _close(ref["seconds"], ref["ns_per_iteration"] * 1e-9 * REFERENCE_ITERATIONS)
    assert sum("reference loop" in line for line in lines) == 2
    assert json.loads(json.dumps(figs, default=str))["floors"]["reference_loop"]["iterations"] == 1e6


def test_the_live_record_is_measured_against_plain_memory(quick: Quick) -> None:
    """The record's figures are the two back-to-back ticks and the counter stores, each as
    printed (no target here: the bench says what they cost, docs/benchmarks.md reads it)."""
    figs, lines = quick
    r = figs["record"]
    assert 0.0 < r["tick_with_record_us"] < 10_000.0 and 0.0 < r["tick_without_record_us"] < 10_000.0
    assert _close(r["record_over_plain"], r["tick_with_record_us"] / r["tick_without_record_us"])
    assert 0.0 <= r["counter_stores_us"] < 100.0
    assert _close(r["counter_stores_over_tick"],
                  r["counter_stores_us"] / (16 * r["tick_without_record_us"]))
    (line,) = [ln for ln in lines if ln.startswith("live record")]
    assert f"ratio {r['record_over_plain']:.3f}" in line and f"{r['counter_stores_us']:.3f} us" in line


def test_the_bare_agent_tick_is_its_parts_and_the_measured_tick_is_set_against_it(quick: Quick) -> None:
    figs, lines = quick
    bare = figs["floors"]["bare_agent_tick"]
    parts = ("udp_pair_us", "encode_attitude_quaternion_us", "encode_set_attitude_target_us",
             "encode_attitude_us", "decode_attitude_quaternion_us", "decode_set_attitude_target_us",
             "firmware_us", "plant_us")
    assert all(0.0 < bare[p] < 1000.0 for p in parts), bare
    # the frames one agent-tick sends: its attitude and the answer, plus 29 + 1 stream frames
    # per second at 100 Hz (ground station, and the HEARTBEAT on the offboard link)
    m = bare["messages"]
    assert 2.2 < m < 2.4
    back = figs["breakdown"][0]
    assert back["how"] == "back-to-back" and _close(m, back["messages"])
    assert _close(bare["udp_us"], m * bare["udp_pair_us"])
    assert _close(bare["encode_us"], bare["encode_attitude_quaternion_us"]
                  + bare["encode_set_attitude_target_us"] + (m - 2) * bare["encode_attitude_us"])
    assert _close(bare["decode_us"], bare["decode_attitude_quaternion_us"]
                  + bare["decode_set_attitude_target_us"])
    assert _close(bare["bare_us"], bare["udp_us"] + bare["encode_us"] + bare["decode_us"]
                  + bare["firmware_us"] + bare["plant_us"])
    # (that the tick costs more than its parts is the bench's figure, not this test's: both are
    # timings, and another job on the cores inflates one and not the other)
    for row in figs["breakdown"]:
        assert _close(row["tick_over_bare"], row["tick"] / bare["bare_us"])
        assert _close(bare["tick_over_bare"][row["how"]], row["tick_over_bare"])
    assert back["tick_over_bare"] > 0.0
    assert any(line.strip().startswith("bare agent-tick:") for line in lines)
    assert any("measured tick / bare: back-to-back" in line for line in lines)


def test_every_agent_tick_figure_is_also_in_reference_iterations(quick: Quick) -> None:
    figs, _ = quick
    ns = figs["floors"]["reference_loop"]["ns_per_iteration"]
    assert len(figs["lockstep"]) == 2
    for r in figs["lockstep"]:
        assert _close(r["agent_tick_reference_iterations"], 1e9 / r["agent_ticks_per_s"] / ns)
    for r in figs["breakdown"]:
        assert _close(r["tick_reference_iterations"], r["tick"] * 1e3 / ns)
    for which in ("installed", "pure"):
        b = figs["compiled_vs_pure"][which]
        assert _close(b["tick_reference_iterations"], b["tick"] * 1e3 / ns)
    bare = figs["floors"]["bare_agent_tick"]
    assert _close(bare["bare_reference_iterations"], bare["bare_us"] * 1e3 / ns)


def _finite_positive(*v: float) -> bool:
    return all(math.isfinite(x) and x > 0 for x in v)


def test_the_external_controllers_latency_is_measured_beside_the_in_fleet_one(quick: Quick) -> None:
    """Real time with one external agent (the example): the in-fleet and the external
    controllers' latency p50/p99 of the same run, each sample an answer read by its vehicle;
    the answered samples are some of those sent to the armed vehicle."""
    figs, lines = quick
    ext = figs["external"]
    assert ext["agents"] == 8 and len(ext["realtime"]) == 1
    r = ext["realtime"][0]
    assert r["external"] == [1] and r["ticks"] == 100
    assert _finite_positive(r["in_fleet_latency_p50_s"], r["in_fleet_latency_p99_s"],
                            r["external_latency_p50_s"], r["external_latency_p99_s"])
    assert r["in_fleet_latency_p50_s"] <= r["in_fleet_latency_p99_s"]
    assert r["external_latency_p50_s"] <= r["external_latency_p99_s"]
    assert 0 < r["external_answered"] <= r["external_samples"] <= r["ticks"]
    assert 0.0 <= r["miss_fraction"] <= 1.0
    assert _close(r["external_over_in_fleet_p50"],
                  r["external_latency_p50_s"] / r["in_fleet_latency_p50_s"])
    row = next(i for i, ln in enumerate(lines) if ln.startswith("external controllers ("))
    assert "ring of 8" in lines[row]
    assert any(ln.split()[:1] == ["[1]"] and f"{r['external_answered']} / "
               f"{r['external_samples']}" in ln for ln in lines[row:]), lines[row:]


def test_lockstep_with_external_controllers_equals_the_reference(quick: Quick) -> None:
    """Lockstep, the same fleet with 0, 1 and 2 external agents: agent-ticks/s finite and
    positive, each ratio the one its rates give, every run equal to the reference bit for bit."""
    figs, lines = quick
    rows = figs["external"]["lockstep"]
    assert [r["external"] for r in rows] == [[], [1], [1, 5]]
    for r in rows:
        assert r["equal"] is True and r["ticks"] == 50
        assert _finite_positive(r["agent_ticks_per_s"], r["median_agent_ticks_per_s"], r["ratio"])
        assert r["agent_ticks_per_s"] == max(r["all_agent_ticks_per_s"])
        assert _close(r["ratio"], r["agent_ticks_per_s"] / rows[0]["agent_ticks_per_s"])
    assert rows[0]["ratio"] == 1.0
    printed = [ln for ln in lines if "of none  equal to reference: True" in ln]
    assert len(printed) == 3, lines

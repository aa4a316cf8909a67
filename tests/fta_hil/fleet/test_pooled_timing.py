"""One latency statistic everywhere: in a faulted real-time run the table, summary.json and the
plots give the p50/p99 of every process's samples pooled in timing.npz, the killed process's
(from its live record, fta_hil/fleet/record.py) and the restarted one's included."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from fta_hil.cli.fleet import result_rows
from fta_hil.core.graphs import Graph
from fta_hil.core.protocols import Discretisation, Protocol
from fta_hil.core.scenarios import Scenario
from fta_hil.fleet.fault_plan import Faults, Kill
from fta_hil.fleet.launch import run_fleet
from fta_hil.fleet.record import HEADER, create_record, killed_timing, open_counters, read_counters
from fta_hil.fleet.spec import PortPlan, spec_from_scenario
from fta_hil.plots import write_fleet_plots


def test_a_record_survives_its_writer_and_counts_only_what_was_written(tmp_path: Path) -> None:
    path = tmp_path / "w.record.npy"
    rec = create_record(path, steps=10, agents=2, externals=1, first_tick=3)
    assert read_counters(open_counters(path)) == {  # type: ignore[arg-type]
        "tick": 3, "first_tick": 3, "misses": 0, "skipped": 0, "latency": 0}
    rec.latency[:5] = [1e-4, 2e-4, 3e-4, 4e-4, 9.0]  # the fifth not counted yet
    rec.jitter[3:6] = [1e-5, 2e-5, 3e-5]
    rec.busy[3:6] = [5e-4, 6e-4, 7e-4]
    rec.external_latency[0] = 2e-3
    rec.counters[[1, 3, 4, 0]] = [1, 4, 1, 6]  # misses, latency, external, tick
    del rec  # the writer is gone (as after a SIGKILL): the file holds it all
    timing, lat, jit, busy, ext = killed_timing(path)  # type: ignore[misc]
    assert lat.tolist() == [1e-4, 2e-4, 3e-4, 4e-4] and ext.tolist() == [2e-3]
    assert jit.tolist() == [1e-5, 2e-5, 3e-5] and busy.tolist() == [5e-4, 6e-4, 7e-4]
    assert timing["ticks"] == 3 and timing["first_tick"] == 3 and timing["deadline_misses"] == 1
    assert timing["latency_p99_s"] == np.percentile(lat, 99)
    assert np.load(path, mmap_mode="r").shape == (HEADER + 10 * (2 + 2 + 1),)


def test_faulted_realtime_run_gives_one_pooled_statistic(tmp_path: Path) -> None:
    """Agent 1 of a ring of 3 (100 Hz, 2.5 s) is killed at 0.5 s and restarted at 1.2 s."""
    n = 3
    p = Protocol.protocol1(n, lipschitz_agents=[0]).with_discretisation(Discretisation("implicit"))
    x0 = np.array([[0.6, -0.3, 0.2], [-0.5, 0.4, 0.1], [0.2, 0.5, -0.6]])
    sc = Scenario("faults", "ring of 3", Graph.ring(n), p, x0, 0.01, 2.5, "finite-time")
    faults = Faults(kills=(Kill(1, 0.5, 1.2),))
    spec = spec_from_scenario(sc, mode="realtime", transport="zenoh", ports=PortPlan.free(n),
                              protocol=p, tlog=False, faults=faults.to_dict())
    res = run_fleet(spec, tmp_path, workers=1)
    s, rt = res.summary, res.summary["realtime"]
    z = np.load(tmp_path / "timing.npz")
    lat, jit = z["latency"], z["jitter"]
    # every process is in: the worker of agents 0 and 2, the killed process up to its kill
    # (from its record) and the restarted one, each sample once
    procs = {st["role"]: st for st in s["workers_stats"]}
    assert sorted(procs) == ["killed", "restart", "worker"] and rt["processes"] == 3
    tm = {role: st["timing"] for role, st in procs.items()}
    killed, restart = tm["killed"], tm["restart"]
    assert 40 <= killed["ticks"] <= 60 and killed["first_tick"] == 0  # killed at 0.5 s
    assert restart["first_tick"] >= 120 and restart["ticks"] == spec.steps - restart["first_tick"]
    assert jit.size == rt["jitter_samples"] == sum(t["ticks"] for t in tm.values())
    assert jit.size == spec.steps + killed["ticks"] + restart["ticks"]
    assert lat.size == rt["latency_samples"] == sum(t["latency_samples"] for t in tm.values())
    # one sample per agent and tick run (the answer comes within its tick on loopback)
    for role, agents in (("worker", 2), ("killed", 1), ("restart", 1)):
        assert agents * tm[role]["ticks"] - 2 <= tm[role]["latency_samples"] <= (
            agents * tm[role]["ticks"]), role
    assert rt["deadline_misses"] == sum(int(t["deadline_misses"]) for t in tm.values())
    # the one statistic: summary == np.percentile of timing.npz == the table == the plots
    for key, vals in (("latency", lat), ("jitter", jit)):
        for q in (50, 99):
            assert rt[f"{key}_p{q}_s"] == np.percentile(vals, q)
    rows = dict(result_rows(s, spec, graph="ring", workers=1, rate=100.0,
                            discretisation="implicit"))
    m = re.fullmatch(r"(\S+) / (\S+) ms, pooled over (\d+) samples of 3 processes",
                     rows["att->cmd latency p50/p99"])
    assert m is not None, rows["att->cmd latency p50/p99"]
    assert m.group(2) == f"{np.percentile(lat, 99) * 1e3:.3f}" and int(m.group(3)) == lat.size
    m = re.fullmatch(r"(\S+) / (\S+) ms, pooled over (\d+) samples of 3 processes",
                     rows["jitter p50/p99"])
    assert m is not None and int(m.group(3)) == jit.size
    data = write_fleet_plots(res, tmp_path).data
    # (the plots draw ms: the same percentile, up to rounding of the scaling)
    assert data["latency_p99_ms"] == pytest.approx(rt["latency_p99_s"] * 1e3, rel=1e-12)
    assert data["latency_samples"] == data["latency_hist_total"] == lat.size
    assert data["jitter_p99_ms"] == pytest.approx(rt["jitter_p99_s"] * 1e3, rel=1e-12, abs=1e-12)

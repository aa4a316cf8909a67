"""Bad input across processes started by hand (issue 15, docs/hosts.md "When something goes
wrong"): a process of another spec is refused before tick 0; a process lost mid-run is named
with the tick by its neighbours, which keep their parts, and `join` names the agents missing."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from fta_hil.fleet.spec import FleetSpec
from tests.fta_hil.fleet.test_sync import _Hosts
from tests.helpers import free_fleet_ports, until


def _write_spec(path: Path, *extra: str, peer_timeout: float | None = None,
                ports: tuple[int, int] | None = None) -> FleetSpec:
    """``fta-hil fleet --transport zenoh ... --write-spec path`` (``ports``: its port offset and
    ground-station port, default free ones), with the spec's ``peer_timeout`` set to
    ``peer_timeout`` s (no option sets it: edited in the JSON)."""
    from fta_hil.cli import main

    off, gcs = free_fleet_ports(3) if ports is None else ports
    assert main(["fleet", "--transport", "zenoh", "--port-offset", str(off), "--gcs-port",
                 str(gcs), "--no-tlog", *extra, "--write-spec", str(path)]) == 0
    if peer_timeout is not None:
        d = json.loads(path.read_text())
        d["peer_timeout"] = peer_timeout
        path.write_text(json.dumps(d))
    return FleetSpec.from_json(path.read_text())


def test_a_process_of_another_spec_is_refused_before_tick_0(tmp_path: Path) -> None:
    """Lockstep: agent 0 of a spec and agent 1 of the same spec but for the gain, through one
    router. Each refuses (exit 2) naming both digests and the other process's agents, and
    neither has run a tick (no part written)."""
    ports = free_fleet_ports(3)
    a = _write_spec(tmp_path / "a.json", "--duration", "0.5", ports=ports)
    b = _write_spec(tmp_path / "b.json", "--duration", "0.5", "--gain", "2", ports=ports)
    # the one difference: the agents' gains
    assert {**a.__dict__, "params": None} == {**b.__dict__, "params": None}
    assert [p["FTA_GAIN"] for p in a.params] == [1.0] * 3
    assert [p["FTA_GAIN"] for p in b.params][1:] == [2.0] * 2
    da, db = a.digest(), b.digest()
    assert da != db
    with contextlib.ExitStack() as stack:
        h = _Hosts(tmp_path, stack)
        h.agent(0, tmp_path / "a.json")
        h.agent(1, tmp_path / "b.json")
        codes = {i: p.wait(timeout=30) for i, p in h.agents.items()}
    logs = {i: h.log(i) for i in h.agents}
    assert codes == {0: 2, 1: 2}, logs
    for i, mine, theirs, other in ((0, da, db, 1), (1, db, da, 0)):
        assert (f"the process of agents {other} runs spec sha256 {theirs[:16]}..." in logs[i]
                and f"this process, agents {i}, read spec sha256 {mine[:16]}...: refused before "
                "tick 0" in logs[i]), logs[i]
        assert not (tmp_path / "out" / f"agents{i}-{i}.npz").exists()


@contextlib.contextmanager
def _watch_states(router_ep: str, fleet: str, agent: int) -> Iterator[Callable[[], int]]:
    """A Zenoh client of the router that reads agent ``agent``'s state samples: yields a call
    returning the newest tick it has published (-1: none yet)."""
    import zenoh

    from bridge.mesh.zenoh_bus import ZenohConfig, decode_state, state_key

    port = int(router_ep.rsplit(":", 1)[1])
    s = zenoh.open(ZenohConfig.client(port).to_zenoh())
    newest = [-1]
    try:
        sub = s.declare_subscriber(state_key(fleet, agent))

        def tick() -> int:
            while (m := sub.try_recv()) is not None:
                newest[0] = max(newest[0], decode_state(m.payload.to_bytes())[2])
            return newest[0]

        yield tick
    finally:
        s.close()  # type: ignore[no-untyped-call]


def test_a_process_lost_mid_run_is_named_with_the_tick_and_the_others_keep_their_parts(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Lockstep, three `agent` processes through one router, the spec's peer_timeout 1 s:
    agent 1's process is SIGKILLed once it has published tick 30. Its neighbours 0 and 2 fail
    within the timeout (exit 3) naming agent 1 as lost and the tick, and write their parts with
    the ticks done (equal to the reference's); `join` names agent 1 as missing."""
    from dataclasses import replace

    from fta_hil.cli import main
    from fta_hil.fleet.launch import reference_for

    spec_file = tmp_path / "spec.json"
    spec = _write_spec(spec_file, "--duration", "10", peer_timeout=1.0)
    with contextlib.ExitStack() as stack:
        h = _Hosts(tmp_path, stack)
        watch = stack.enter_context(_watch_states(h.router_ep, spec.fleet, 1))
        for i in range(3):
            h.agent(i, spec_file)
        until(lambda: watch() >= 30, timeout=30, what="agent 1 at tick 30")
        os.kill(h.agents[1].pid, signal.SIGKILL)
        killed_at, seen = time.monotonic(), watch()
        codes = {i: h.agents[i].wait(timeout=30) for i in (0, 2)}
        took = time.monotonic() - killed_at
        # what agent 1 published before it died: the watcher may still have been catching up
        # when the kill was sent (seen), not once its neighbours have given up on it
        last = watch()
    logs = {i: h.log(i) for i in (0, 2)}
    assert codes == {0: 3, 2: 3}, logs
    assert took < spec.peer_timeout + 3.0, took  # the timeout, and writing the part
    assert not (tmp_path / "out" / "agents1-1.npz").exists()
    for i in (0, 2):
        m = re.search(r"tick (\d+): lost agent\(s\) \[1\] \(not on the mesh: their process "
                      r"ended or never joined, or their host is unreachable\); no tick-\d+ "
                      rf"state within 1.0 s: agent {i} from \[1\]", logs[i])
        assert m is not None, logs[i]
        k = int(m.group(1))
        assert seen <= k <= last + 2, (seen, last, k)
        z = np.load(tmp_path / "out" / f"agents{i}-{i}.npz")
        st = json.loads(str(z["stats"]))
        assert st["ticks_done"] == k and m.group(0) in st["error"]
        ref = reference_for(replace(spec, steps=k))  # the same run's first k ticks
        assert np.array_equal(z["q"][:, 0], ref[:, i])  # the ticks done, kept
        assert f"ticks               {k} of {spec.steps} (stopped: tick {k}: lost" in logs[i]
    capsys.readouterr()
    assert main(["join", str(tmp_path / "out"), "--no-plots"]) == 2
    err = capsys.readouterr().err
    assert ("allowed: parts covering all 3 agents of the spec (agents 1 are in none (their "
            "process wrote no part: lost, or its part not copied here); ") in err, err
    assert re.search(r"agents0-0.npz: agents 0 stopped at tick \d+ of 1000: tick \d+: lost "
                     r"agent\(s\) \[1\]", err), err
    assert not (tmp_path / "out" / "summary.json").exists()
    assert (tmp_path / "out" / "agents0-0.npz").exists()  # the others' files are kept


def test_a_real_time_process_lost_mid_run_leaves_its_neighbours_sums(tmp_path: Path) -> None:
    """Real time, three `agent` processes agreeing on their start: agent 2's process is
    SIGKILLed once it has published tick 40. Its neighbour (agent 1) takes it out of its sums
    when its token goes, reports the tick it left at, runs to the end and exits 0 with its
    part; agent 0 (not a neighbour of 2) too."""
    spec_file = tmp_path / "rt.json"
    spec = _write_spec(spec_file, "--mode", "realtime", "--duration", "1")
    with contextlib.ExitStack() as stack:
        h = _Hosts(tmp_path, stack)
        watch = stack.enter_context(_watch_states(h.router_ep, spec.fleet, 2))
        for i in range(3):
            h.agent(i, spec_file)
        until(lambda: watch() >= 40, timeout=30, what="agent 2 at tick 40")
        os.kill(h.agents[2].pid, signal.SIGKILL)
        seen = watch()
        assert h.agents[2].wait(timeout=10) == -signal.SIGKILL
        del h.agents[2]
        res = h.results()  # agents 0 and 1: exit 0, their parts
    assert not (tmp_path / "out" / "agents2-2.npz").exists()
    left = res[1][1]["sync"]["neighbours"]["1"]["2"]
    assert left["joined_at_start"] and left["back_ticks"] == [], left
    assert len(left["left_ticks"]) == 1 and seen <= left["left_ticks"][0] <= seen + 20, (seen, left)
    assert res[1][1]["sync"]["neighbours"]["1"]["0"]["left_ticks"] == []
    for z, st in res.values():
        assert np.isfinite(z["q"]).all() and st["timing"]["ticks"] == spec.steps
        assert st["ticks_done"] == spec.steps and "error" not in st

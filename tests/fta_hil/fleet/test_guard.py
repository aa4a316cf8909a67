"""Bad input across processes started by hand (issue 15, docs/hosts.md "When something goes
wrong"): a process of another spec is refused before tick 0; a process lost mid-run is named
with the tick by its neighbours, which keep their parts, and `join` names the agents missing."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

from fta_hil.fleet.spec import FleetSpec
from tests.fta_hil.fleet.test_sync import _Hosts
from tests.helpers import free_fleet_ports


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

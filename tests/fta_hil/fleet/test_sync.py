"""Real time across processes started by hand (docs/hosts.md, "Real time across hosts"): the
start agreed over Zenoh, clock offsets measured NTP-style, a late joiner on the agreed grid."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bridge.mesh.zenoh_sync import ClockSample, best_offset, ntp_sample
from fta_hil.errors import ConfigError
from fta_hil.fleet.sync import CLOCK_OFFSET_ENV, clock_offset_from_env
from tests.helpers import ROOT, free_fleet_ports, free_tcp_port, reaped

CLI = [sys.executable, "-m", "fta_hil.cli"]

#: ``python -c _LATE LOG ARGS...``: load what an agent needs, wait until the log file LOG says
#: when tick 0 is, then 50 ms more, then run ``fta-hil ARGS...``
_LATE = """
import re, sys, time
from pathlib import Path
import numpy, zenoh
import fta_hil.cli, fta_hil.cli.agent, fta_hil.fleet.process, fta_hil.fleet.sync
import bridge.mesh.zenoh_bus, bridge.mesh.zenoh_sync
deadline = time.monotonic() + 60
while (m := re.search(r"tick 0 at monotonic ([0-9.]+) s", Path(sys.argv[1]).read_text())) is None:
    if time.monotonic() > deadline:
        sys.exit("no start announced")
    time.sleep(0.005)
time.sleep(max(0.0, float(m.group(1)) + 0.05 - time.monotonic()))
sys.exit(fta_hil.cli.main(sys.argv[2:]))
"""


def test_ntp_sample_and_the_lowest_round_trip() -> None:
    # the reference clock 0.3 s ahead; 2 ms out, 4 ms back, 1 ms to answer
    t1 = 10.0
    t2 = t1 + 0.002 + 0.3
    t3 = t2 + 0.001
    t4 = t3 - 0.3 + 0.004
    s = ntp_sample(t1, t2, t3, t4)
    assert s.round_trip == pytest.approx(0.006, abs=1e-12)
    # the asymmetry (2 ms) halves into the error: 0.3 - 0.001
    assert s.offset == pytest.approx(0.299, abs=1e-12)
    sym = ntp_sample(t1, t1 + 0.001 + 0.3, t1 + 0.0015 + 0.3, t1 + 0.0025)
    assert sym.offset == pytest.approx(0.3, abs=1e-12)
    off = best_offset([s, sym, ClockSample(0.31, 0.02)], reference=4)
    assert (off.offset, off.round_trip, off.samples, off.reference) == (sym.offset, sym.round_trip,
                                                                          3, 4)
    assert off.spread == pytest.approx(0.011)


def test_bad_clock_offset_and_quorum_are_named(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    from fta_hil.cli import main

    monkeypatch.setenv(CLOCK_OFFSET_ENV, "abc")
    with pytest.raises(ConfigError, match=r"FTA_HIL_CLOCK_OFFSET_S = 'abc'.*\[-86400, 86400\]"):
        clock_offset_from_env()
    monkeypatch.setenv(CLOCK_OFFSET_ENV, "-0.5")
    assert clock_offset_from_env() == -0.5
    monkeypatch.delenv(CLOCK_OFFSET_ENV)
    rt, ls = tmp_path / "rt.json", tmp_path / "ls.json"
    assert main(["fleet", "--transport", "zenoh", "--mode", "realtime", "--write-spec", str(rt)]) == 0
    assert main(["fleet", "--transport", "zenoh", "--write-spec", str(ls)]) == 0
    capsys.readouterr()
    router = ["--router", "tcp/127.0.0.1:7447", "--out", str(tmp_path / "o")]
    assert main(["agent", "--spec", str(rt), "--agents", "0", "--quorum", "4", *router]) == 2
    assert "--quorum = 4 is not allowed; allowed: an integer in [1, 3]" in capsys.readouterr().err
    assert main(["agent", "--spec", str(ls), "--agents", "0", "--quorum", "2", *router]) == 2
    assert "--quorum = 2 is not allowed; allowed: only with a real-time spec" in \
        capsys.readouterr().err
    assert main(["agent", "--spec", str(rt), "--agents", "0", "--sync-lead", "0.01", *router]) == 2
    assert "--sync-lead = 0.01 is not allowed; allowed: [0.2, 60] s" in capsys.readouterr().err


def _spec(tmp_path: Path, duration: float) -> Path:
    off, gcs = free_fleet_ports(3)
    spec = tmp_path / "spec.json"
    w = subprocess.run([*CLI, "fleet", "--transport", "zenoh", "--mode", "realtime",
                        "--duration", str(duration), "--port-offset", str(off), "--gcs-port",
                        str(gcs), "--no-tlog", "--write-spec", str(spec)],
                       capture_output=True, text=True, timeout=60, check=False, cwd=ROOT)
    assert w.returncode == 0, w.stderr
    return spec


class _Hosts:
    """A router and `fta-hil agent` processes, each in its own session, reaped at the end."""

    def __init__(self, tmp_path: Path, stack: contextlib.ExitStack) -> None:
        self.tmp, self.stack = tmp_path, stack
        self.router_ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        r = self._start([*CLI, "router", "--listen", self.router_ep], "router", stdout=True)
        assert r.stdout is not None
        assert "ready" in r.stdout.readline()
        self.agents: dict[int, subprocess.Popen[str]] = {}

    def _start(self, cmd: list[str], name: str, *, stdout: bool = False,
               env: dict[str, str] | None = None) -> subprocess.Popen[str]:
        log = open(self.tmp / f"{name}.log", "w")  # noqa: SIM115 (closed by the stack)
        self.stack.callback(log.close)
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE if stdout else log,
                             stderr=subprocess.STDOUT if stdout else log, text=True, cwd=ROOT,
                             start_new_session=True, env={**os.environ, **(env or {})})
        self.stack.enter_context(reaped(p))
        return p

    def agent(self, i: int, spec: Path, *extra: str, env: dict[str, str] | None = None,
              after: Path | None = None) -> None:
        """`fta-hil agent` for agent ``i``; with ``after``, its modules are loaded at once but
        it runs only 50 ms after the tick 0 that log file announces (a late joiner whose late
        start does not hang on how long its imports take)."""
        cmd = [*CLI] if after is None else [sys.executable, "-c", _LATE, str(after)]
        self.agents[i] = self._start([*cmd, "agent", "--spec", str(spec), "--agents", str(i),
                                      "--router", self.router_ep, "--out", str(self.tmp / "out"),
                                      *extra], f"agent{i}", env=env)

    def log(self, i: int) -> str:
        return (self.tmp / f"agent{i}.log").read_text()

    def results(self) -> dict[int, tuple[Any, dict[str, Any]]]:
        for i, p in self.agents.items():
            assert p.wait(timeout=60) == 0, self.log(i)[-2000:]
        out = {}
        for i in self.agents:
            z = np.load(self.tmp / "out" / f"agents{i}-{i}.npz")
            out[i] = (z, json.loads(str(z["stats"])))
        return out


def test_three_agents_by_hand_start_on_one_grid_with_a_shifted_clock(tmp_path: Path) -> None:
    """Three `agent` processes of a real-time spec agree on one start; the clock offsets
    measured over Zenoh are ~0, and recover the 0.25 s that agent 2's clock is shifted by:
    without the conversion its start would be 0.25 s off."""
    spec = _spec(tmp_path, 1.0)
    with contextlib.ExitStack() as stack:
        h = _Hosts(tmp_path, stack)
        for i in range(3):
            h.agent(i, spec, env={CLOCK_OFFSET_ENV: "0.25"} if i == 2 else None)
        res = h.results()
    sync = {i: st["sync"] for i, (_, st) in res.items()}
    assert {s["proposer"] for s in sync.values()} == {0}
    assert len({s["t0_fleet_clock_s"] for s in sync.values()}) == 1
    assert all(s["agents_at_start"] == [0, 1, 2] and s["first_tick"] == 0 for s in sync.values())
    # one machine: the monotonic clocks are one; every process starts tick 0 at the same time
    starts = [res[i][1]["start_at"] for i in range(3)]
    assert max(starts) - min(starts) < 2e-3, starts
    assert sync[0]["samples"] == 0 and sync[0]["clock_offset_s"] == 0.0  # the reference
    assert abs(sync[1]["clock_offset_s"]) < 2e-3 and sync[1]["round_trip_s"] > 0
    assert sync[1]["samples"] == 16 and sync[1]["against_member"] == 0
    assert abs(sync[2]["clock_offset_s"] + 0.25) < 2e-3 and sync[2]["round_trip_s"] > 0
    for z, st in res.values():
        assert np.isfinite(z["q"]).all() and st["timing"]["ticks"] == 100
    # the joined run reports every agent's clock against the proposer's
    from fta_hil.fleet.parts import join_parts

    clocks = join_parts([tmp_path / "out"], tmp_path / "joined", compare=False).summary["clocks"]
    by = {c["agent"]: c for c in clocks}
    assert sorted(by) == [0, 1, 2] and by[0]["clock_offset_s"] == 0.0
    assert abs(by[2]["clock_offset_s"] + 0.25) < 2e-3 and by[2]["samples"] == 16
    assert all(c["proposer"] == 0 and not c["late"] for c in clocks)


def test_a_late_joiner_starts_on_the_agreed_grid(tmp_path: Path) -> None:
    """Quorum 2 of 3: agents 0 and 1 start; agent 2, started once they have agreed, joins at
    a later tick of the same grid, and its neighbour (agent 1) reports when it appeared."""
    spec = _spec(tmp_path, 2.0)
    with contextlib.ExitStack() as stack:
        h = _Hosts(tmp_path, stack)
        h.agent(2, spec, "--quorum", "2", after=tmp_path / "agent0.log")
        h.agent(0, spec, "--quorum", "2")
        h.agent(1, spec, "--quorum", "2")
        res = h.results()
    sync = {i: st["sync"] for i, (_, st) in res.items()}
    assert all(s["agents_at_start"] == [0, 1] and s["proposer"] == 0 for s in sync.values())
    first = sync[2]["first_tick"]
    assert first > 0 and sync[2]["late"] and sync[2]["joined_agreed"]
    assert res[2][1]["timing"]["first_tick"] == first
    starts = [res[i][1]["start_at"] for i in range(3)]
    assert max(starts) - min(starts) < 2e-3, starts  # the same grid
    assert abs(sync[2]["clock_offset_s"]) < 2e-3
    q2 = res[2][0]["q"][:, 0]
    assert np.isnan(q2[:first, 0]).all() and np.isfinite(q2[first:]).all()
    # agent 1 listens to agent 2: it was not there at the start, then heard of it before its
    # first tick (its liveliness token is declared when its process attaches its agent)
    seen = sync[1]["neighbours"]["1"]["2"]
    assert not seen["joined_at_start"] and 0 < seen["first_seen_tick"] <= first, seen
    assert sync[1]["neighbours"]["1"]["0"]["joined_at_start"]


def test_agreement_in_process_late_joiner_digest_and_timeout() -> None:
    """The agreement on three sessions of one router: a member alone proposes (quorum 1), one
    of another spec is refused by name, one joining later with a clock 1 s behind measures
    +1 s and gets the same t0; a quorum that never comes times out naming who joined."""
    import time

    import zenoh

    from bridge.mesh.base import MeshError
    from bridge.mesh.zenoh_bus import ZenohConfig, run_router
    from bridge.mesh.zenoh_sync import StartAgreement, agents_chunk, parse_agents_chunk

    assert agents_chunk([7, 0, 1, 2, 3]) == "0-3_7"
    assert parse_agents_chunk("0-3_7") == (0, 1, 2, 3, 7)
    port = free_tcp_port()
    with run_router(f"tcp/127.0.0.1:{port}"), contextlib.ExitStack() as stack:
        sessions = []
        for _ in range(3):
            s = zenoh.open(ZenohConfig.client(port).to_zenoh())
            stack.callback(s.close)
            sessions.append(s)
        a = StartAgreement(sessions[0], "t", [0], digest="x")
        stack.callback(a.close)
        st = a.agree(1, lead=0.3, settle=0.1, timeout=5.0)
        assert st.proposer == 0 and st.agents == (0,) and a.offset is not None
        assert a.offset.samples == 0 and a.start_local == st.t0
        b = StartAgreement(sessions[1], "t", [1, 2], digest="y")
        stack.callback(b.close)
        with pytest.raises(MeshError, match=r"digest 'x', this member's 'y'"):
            b.agree(3, timeout=5.0)
        c = StartAgreement(sessions[2], "t", [3], digest="x",
                           clock=lambda: time.monotonic() - 1.0)
        stack.callback(c.close)
        st_c = c.agree(3, timeout=5.0)
        assert st_c == st and c.joined_agreed and c.offset is not None
        assert abs(c.offset.offset - 1.0) < 2e-3 and c.offset.round_trip > 0
        assert abs((c.start_local + 1.0) - a.start_local) < 2e-3
        d = StartAgreement(sessions[1], "u", [5])
        stack.callback(d.close)
        with pytest.raises(MeshError, match=r"1 agents joined within 0.2 s \(agents \[5\]\); "
                                            r"quorum = 2"):
            d.agree(2, timeout=0.2)

"""The virtual fleet: worker processes, real MAVLink over loopback UDP, a real mesh."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav2

from bridge.net import Endpoint, UdpLink
from fta_hil.core.protocols import Discretisation
from fta_hil.core.scenarios import build_scenario
from fta_hil.errors import ConfigError, FleetError
from fta_hil.fleet.launch import run_fleet, split_agents
from fta_hil.fleet.spec import PortPlan, spec_from_scenario
from tests.helpers import ROOT, free_fleet_ports


def _spec(transport: str, duration: float = 0.5, n_name: str = "paper-global", **kw: object):  # type: ignore[no-untyped-def]
    sc = build_scenario(n_name)
    proto = sc.protocol.with_discretisation(Discretisation("implicit"))
    return spec_from_scenario(sc, duration=duration, dt=0.01, transport=transport,  # type: ignore[arg-type]
                              ports=PortPlan.free(sc.graph.n), protocol=proto, **kw)


@pytest.mark.parametrize(("transport", "workers", "zmode"),
                         [("loopback", 1, "peer"), ("can", 1, "peer"), ("zenoh", 2, "peer"),
                          ("zenoh", 3, "peer"), ("zenoh", 2, "router")])
def test_lockstep_fleet_equals_reference_bit_for_bit(transport: str, workers: int, zmode: str,
                                                     tmp_path: Path) -> None:
    spec = _spec(transport)
    res = run_fleet(spec, tmp_path, workers=workers, zenoh_mode=zmode)
    assert res.equal_to_reference is True and res.max_diff_to_reference == 0.0
    assert res.q.shape == (spec.steps + 1, 3, 4)
    assert res.summary["initial_disagreement"] > res.summary["final_disagreement"]
    assert (tmp_path / "summary.json").exists() and (tmp_path / "trajectory.npz").exists()


def test_ground_station_sees_every_vehicle_and_the_tlog_is_readable(tmp_path: Path) -> None:
    spec = _spec("loopback", duration=2.5)
    gcs = UdpLink(Endpoint("127.0.0.1", spec.ports.gcs_port))
    mav = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
    mav.robust_parsing = True
    seen: dict[int, int] = {}
    stop = threading.Event()

    def listen() -> None:  # a ground station reads as it goes (its socket buffer is finite)
        while not stop.is_set():
            for d in gcs.recv_all(limit=1000):
                for m in mav.parse_buffer(d) or []:
                    if m.get_type() == "HEARTBEAT":
                        seen[m.get_srcSystem()] = seen.get(m.get_srcSystem(), 0) + 1
            stop.wait(0.005)

    th = threading.Thread(target=listen, daemon=True)
    th.start()
    try:
        run_fleet(spec, tmp_path)
    finally:
        stop.set()
        th.join(timeout=5)
        gcs.close()
    assert set(seen) == {1, 2, 3} and all(c >= 2 for c in seen.values()), seen  # 1 Hz, 2.5 s
    tlog = tmp_path / "tlog" / "agent2.tlog"
    dump = subprocess.run([sys.executable, "-m", "pymavlink.tools.mavlogdump", "--types",
                           "ATTITUDE_QUATERNION", str(tlog)], capture_output=True, text=True,
                          timeout=120, check=False)
    if dump.returncode != 0 or not dump.stdout:  # older pymavlink: the script, not a module
        script = Path(sys.executable).with_name("mavlogdump.py")
        dump = subprocess.run([sys.executable, str(script), "--types", "ATTITUDE_QUATERNION",
                               str(tlog)], capture_output=True, text=True, timeout=120, check=False)
    assert dump.returncode == 0, dump.stderr
    assert dump.stdout.count("ATTITUDE_QUATERNION") >= spec.steps


def test_a_failing_worker_stops_the_fleet_and_no_child_survives(tmp_path: Path) -> None:
    spec = _spec("zenoh", duration=5.0)
    # occupy vehicle 2's offboard port: its worker cannot bind and must fail
    blocker = UdpLink(Endpoint("127.0.0.1", spec.ports.base_offboard + 2))
    before = set(_children())
    try:
        with pytest.raises(FleetError, match=r"(?s)worker 1 \(agents 2-2\) exited with 2:.*cannot bind UDP"):
            run_fleet(spec, tmp_path, workers=2)
    finally:
        blocker.close()
    assert set(_children()) <= before  # every worker was reaped


def _children() -> list[int]:
    me = os.getpid()
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(stat[1]) == me:
                out.append(int(d.name))
    return out


def test_more_than_254_vehicles_are_a_second_mavlink_network(tmp_path: Path) -> None:
    """Agents 254 and up are systems 1.. again, on the next ground-station port; a fleet of
    256 runs, in lockstep equal to the reference bit for bit."""
    from fta_hil.core.graphs import Graph
    from fta_hil.core.protocols import Protocol
    from fta_hil.core.scenarios import Scenario
    from fta_hil.fleet.agent import build_agent
    from fta_hil.fleet.spec import mavlink_address, networks_for

    n = 256
    assert [mavlink_address(i) for i in (0, 253, 254, 255)] == [(1, 0), (254, 0), (1, 1), (2, 1)]
    assert (networks_for(254), networks_for(255), networks_for(508), networks_for(509)) == (1, 2, 2, 3)
    base = build_scenario("paper-global")
    x0 = np.tile(base.x0, (n // 3 + 1, 1))[:n] * 0.9
    sc = Scenario("big", "ring of 256", Graph.ring(n), Protocol.protocol1(n),
                  x0, 0.01, 0.05, "finite-time")
    spec = spec_from_scenario(sc, duration=0.05, dt=0.01, ports=PortPlan.free(n), tlog=False)
    assert spec.ports.gcs_ports(n) == [spec.ports.gcs_port, spec.ports.gcs_port + 1]
    listeners = [UdpLink(Endpoint("127.0.0.1", p)) for p in spec.ports.gcs_ports(n)]
    agents = [build_agent(i, spec, spec.graph(), None) for i in (252, 253, 254, 255)]
    try:
        for a in agents:
            a.vehicle.send_heartbeat()
        heard: list[set[int]] = [set(), set()]
        mav = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
        for _ in range(200):  # bounded: loopback datagrams arrive within microseconds
            for k, lk in enumerate(listeners):
                for d in lk.recv_all():
                    heard[k] |= {m.get_srcSystem() for m in mav.parse_buffer(d) or []}
            if heard == [{253, 254}, {1, 2}]:
                break
            threading.Event().wait(0.001)
        assert heard == [{253, 254}, {1, 2}]
    finally:
        for a in agents:
            a.close()
        for lk in listeners:
            lk.close()
    res = run_fleet(spec, tmp_path, workers=1)
    assert res.equal_to_reference is True
    tail = [(v["agent"], v["sysid"], v["network"]) for v in res.summary["signing"]["vehicles"]][252:]
    assert tail == [(252, 253, 0), (253, 254, 0), (254, 1, 1), (255, 2, 1)]


def test_fleet_configuration_errors() -> None:
    with pytest.raises(ConfigError, match="workers = 2"):
        run_fleet(_spec("loopback"), Path("/tmp/unused-fleet"), workers=2)
    with pytest.raises(ConfigError, match="workers = 5"):
        split_agents(3, 5)
    assert split_agents(7, 3) == [[0, 1, 2], [3, 4], [5, 6]]
    with pytest.raises(ConfigError, match=r"ports\.base_offboard_remote"):
        PortPlan(base_offboard=14580, base_offboard_remote=14581).check(3)


def test_fleet_cli_default_run(tmp_path: Path) -> None:
    off, gcs = free_fleet_ports(3)
    p = subprocess.run([sys.executable, "-m", "fta_hil.cli", "fleet", "--duration", "3",
                        "--port-offset", str(off), "--gcs-port", str(gcs),
                        "--out", str(tmp_path), "--json"],
                       capture_output=True, text=True, timeout=300, check=False, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    import json

    s = json.loads(p.stdout)
    assert s["equal_to_reference"] is True and s["agents"] == 3
    assert s["convergence_time"] is not None and s["within_bound"] is True
    assert s["final_disagreement"] < 1e-6  # implicit step; float32 attitudes on the wire
    assert (tmp_path / "fleet_disagreement.png").read_bytes()[:4] == b"\x89PNG"
    z = np.load(tmp_path / "trajectory.npz")
    assert z["x"].shape == (301, 3, 3)


@pytest.mark.parametrize("idle", ["sleep", "spin"])
def test_realtime_fleet_converges_and_reports_timing(tmp_path: Path, idle: str) -> None:
    spec = _spec("loopback", duration=3.0, mode="realtime", idle=idle)
    res = run_fleet(spec, tmp_path)
    s = res.summary
    rt = s["realtime"]
    assert rt is not None and s["mode"] == "realtime"
    assert res.equal_to_reference is False  # commands apply one period late: not the lockstep run
    assert 0.0 < res.max_diff_to_reference < 0.1  # ... but close to it
    assert s["final_disagreement"] < 1e-3 and s["within_bound"] is True
    st = s["workers_stats"][0]["timing"]
    assert st["ticks"] == spec.steps and st["latency_samples"] > 0.9 * spec.steps * 3
    # sanity only (speed targets live in `fta-hil bench fleet`): an answer arrives within a period
    assert 0.0 < rt["latency_p50_s"] < spec.dt
    assert 0 <= rt["deadline_misses"] <= spec.steps
    # three agents' ticks take a few percent of each period: a sleeping loop uses little of
    # its thread's CPU, a spinning one all of it (unless the machine preempts it often)
    share = s["workers_stats"][0]["loop_cpu_s"] / s["workers_stats"][0]["run_s"]
    assert (share > 0.6) if idle == "spin" else (share < 0.3), share


def test_agents_started_by_hand_join_through_a_router(tmp_path: Path) -> None:
    """`fta-hil router` + one `fta-hil agent` process per agent: the lockstep fleet of the
    written spec, equal to the reference bit for bit."""
    from fta_hil.fleet.launch import _free_tcp_port, reference_for

    ports = PortPlan.free(3)
    spec_file = tmp_path / "spec.json"
    cli = [sys.executable, "-m", "fta_hil.cli"]
    w = subprocess.run([*cli, "fleet", "--transport", "zenoh", "--duration", "0.5",
                        "--gcs-port", str(ports.gcs_port),
                        "--port-offset", str(ports.base_offboard - 14580),
                        "--write-spec", str(spec_file)],
                       capture_output=True, text=True, timeout=120, check=False, cwd=ROOT)
    assert w.returncode == 0, w.stderr
    from fta_hil.fleet.spec import FleetSpec

    spec = FleetSpec.from_json(spec_file.read_text())
    router_ep = f"tcp/127.0.0.1:{_free_tcp_port()}"
    procs: list[subprocess.Popen[str]] = []
    try:
        router = subprocess.Popen([*cli, "router", "--listen", router_ep], stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True, cwd=ROOT)
        procs.append(router)
        assert router.stdout is not None
        assert "ready" in router.stdout.readline()
        for i in range(3):
            procs.append(subprocess.Popen([*cli, "agent", "--spec", str(spec_file), "--agents",
                                           str(i), "--router", router_ep, "--out",
                                           str(tmp_path / "out")], cwd=ROOT))
        for p in procs[1:]:
            assert p.wait(timeout=120) == 0
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
                p.wait(timeout=10)
    q = np.concatenate([np.load(tmp_path / "out" / f"agents{i}-{i}.npz")["q"] for i in range(3)],
                       axis=1)
    assert np.array_equal(q, reference_for(spec))


def test_toml_fleet_spec(tmp_path: Path) -> None:
    from fta_hil.cli.fleet import load_fleet_toml

    f = tmp_path / "fleet.toml"
    f.write_text('[fleet]\nagents = 4\ngraph = "ring"\nrate = 50\nlipschitz_agents = [1]\n')
    assert load_fleet_toml(f) == {"agents": 4, "graph": "ring", "rate": 50, "lipschitz_agents": [1]}
    f.write_text('[fleet]\nagentz = 4\n')
    with pytest.raises(ConfigError, match=r"key 'agentz'.*allowed: agents"):
        load_fleet_toml(f)
    f.write_text('[fleet\n')
    with pytest.raises(ConfigError, match="valid TOML"):
        load_fleet_toml(f)


@pytest.mark.parametrize("sig", ["SIGINT", "SIGKILL"])
def test_stopping_the_launcher_stops_every_worker(sig: str, tmp_path: Path) -> None:
    """Ctrl-C: the launcher stops its workers and exits 130. SIGKILL: the kernel stops them
    (PR_SET_PDEATHSIG), so nothing outlives the fleet."""
    import signal
    import time

    ports = PortPlan.free(3)
    p = subprocess.Popen([sys.executable, "-m", "fta_hil.cli", "fleet", "--transport", "zenoh",
                          "--workers", "2", "--speed-factor", "1", "--duration", "60",
                          "--gcs-port", str(ports.gcs_port),
                          "--port-offset", str(ports.base_offboard - 14580),
                          "--out", str(tmp_path)], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        workers: list[int] = []
        while time.monotonic() < deadline and len(workers) < 2:
            workers = _children_of(p.pid)
            time.sleep(0.05)
        assert len(workers) == 2
        os.kill(p.pid, getattr(signal, sig))
        rc = p.wait(timeout=30)
        assert rc == (130 if sig == "SIGINT" else -9)
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and any(_alive(w) for w in workers):
            time.sleep(0.05)
        assert not any(_alive(w) for w in workers)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def _children_of(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text().rsplit(")", 1)[1].split()
                cmd = (d / "cmdline").read_bytes()
            except OSError:
                continue
            if int(stat[1]) == pid and b"fta_hil.fleet.process" in cmd:
                out.append(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_plants_and_controllers_in_two_processes_answer_every_sample() -> None:
    """fta_hil.bench.split: the controllers run in a child process, event-driven; every sample the
    plants send is answered (same time_boot_ms), the latency is measured on the plant side's
    clock, and the child is reaped."""
    from fta_hil.bench.split import measure_split_latency

    before = set(_children())
    spec = _spec("loopback", duration=1.0, mode="realtime")
    r = measure_split_latency(spec, seconds=1.5)
    assert set(_children()) <= before
    assert r["agents"] == 3 and r["samples"] == 3 * r["ticks"] and r["ticks"] >= 100
    assert r["answered"] + r["misses"] == r["samples"]
    # sanity (a stall of the shared host leaves a few ticks unanswered; the figures live in
    # bench fleet)
    assert r["answered"] >= 0.8 * r["samples"]
    assert 1e-5 < r["latency_p50_s"] <= r["latency_p99_s"] <= r["latency_max_s"]
    assert r["latency_p50_s"] < 0.01  # an answer within a period (a stall may exceed it)


def test_tick_breakdown_accounts_for_the_tick() -> None:
    """The phase timers of a real-time worker cover its tick: back to back, the phases add up
    to most of the measured tick and never to more (the rest is the loop around them)."""
    from fta_hil.bench.fleet import _PHASES, tick_breakdown

    b = tick_breakdown(8, 60, "back-to-back")
    parts = [b[p] for p in _PHASES]
    assert all(v > 0 for v in parts), b
    assert 0.6 * b["tick"] < sum(parts) <= b["tick"] * 1.0001, b
    assert b["controllers"] > b["setpoints"]  # a firmware step and a send against one read


def test_a_stall_skips_the_ticks_whose_period_passed() -> None:
    """A tick that ends 35 ms late gives up the ticks whose whole period is over (counted as
    misses) instead of running them late: through them each plant holds its rates exactly,
    and no controller runs."""
    import time

    from bridge.mesh.loopback import LoopbackBus, LoopbackHub
    from fta_hil.fleet.plant import Plant
    from fta_hil.fleet.workers import RealtimeWorker

    spec = _spec("loopback", duration=0.6, mode="realtime")
    bus = LoopbackBus(LoopbackHub())
    w = RealtimeWorker(spec, list(range(3)), bus)
    try:
        run_tick = w.step_rt
        at: list[int] = []

        def stalled(k: int) -> None:
            run_tick(k)
            if k >= 20 and not at:  # the first tick from 20 on that runs
                at.append(k)
                time.sleep(0.035)  # the stall (the loop's own clock sees it as a host would)

        w.step_rt = stalled  # type: ignore[method-assign]
        w.run()
        k = at[0]
        assert w.skipped[k + 1] and w.skipped[k + 2] and not w.skipped[k]
        assert w.misses >= w.skipped_ticks + 1  # the stalled tick itself ended late
        t = w.timing()
        assert t["skipped_ticks"] == w.skipped_ticks and t["deadline_misses"] == w.misses
        assert np.isfinite(w.q).all()
        h = spec.dt
        for j in np.nonzero(w.skipped)[0]:
            for r in range(3):
                p = Plant((0.0, 0.0, 0.0))
                p.q = tuple(float(v) for v in w.q[j, r])  # type: ignore[assignment]
                p.step(h, tuple(float(v) for v in w.omega[j, r]))  # type: ignore[arg-type]
                assert p.q == tuple(float(v) for v in w.q[j + 1, r])
        for a in w.agents:  # one controller step per tick that ran, none for a skipped one
            assert a.ctrl.runs == spec.steps - w.skipped_ticks
    finally:
        w.close()
        bus.close()

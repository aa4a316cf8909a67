"""The virtual fleet: worker processes, real MAVLink over loopback UDP, a real mesh."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav2

from bridge.net import Endpoint, UdpLink
from fta_hil.core.protocols import Discretisation
from fta_hil.core.scenarios import build_scenario
from fta_hil.errors import ConfigError, FleetError
from fta_hil.fleet.launch import run_fleet, split_agents
from fta_hil.fleet.spec import FleetSpec, PortPlan, spec_from_scenario
from tests.helpers import ROOT, ReportPage, free_fleet_ports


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
    assert "faults" not in res.summary  # a run without faults has no faults section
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


def test_a_failing_worker_stops_the_fleet_and_no_child_survives(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    spec = _spec("zenoh", duration=5.0)
    # occupy vehicle 2's offboard port: its worker cannot bind and must fail. The launcher
    # refuses such a run before any process starts (tests/fta_hil/fleet/test_ports.py); that
    # check is taken out here to reach a worker that fails once the others are running
    monkeypatch.setattr("fta_hil.fleet.launch.check_ports_free", lambda uses: None)
    blocker = UdpLink(Endpoint("127.0.0.1", spec.ports.base_offboard + 2))
    before = set(_children())
    try:
        with pytest.raises(FleetError, match=r"(?s)worker 1 \(agents 2-2\) exited with 2:.*cannot bind UDP"):
            run_fleet(spec, tmp_path, workers=2)
    finally:
        blocker.close()
    assert set(_children()) <= before  # every worker was reaped
    # the failed run's folder has its report: the error and the ticks done, no plots
    from fta_hil.cli import main

    assert main(["report", str(tmp_path)]) == 0
    page = ReportPage((tmp_path / "report.html").read_text())
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["failed"] is True
    rows = dict(page.tables["summary"])
    assert "cannot bind UDP" in rows["failed"]
    assert rows["ticks done"] == f"{s['ticks_done']} of {spec.steps}"
    assert dict(page.tables["verdict"])["run"] == "FAILED" and page.images == {}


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
    for transport in ("loopback", "can"):  # in-process buses: one worker
        with pytest.raises(ConfigError, match=rf"workers = 2 .*1 for transport '{transport}'"
                           r".*use zenoh for more"):
            run_fleet(_spec(transport), Path("/tmp/unused-fleet"), workers=2)
    with pytest.raises(ConfigError, match=r"transport = 'udp' is not allowed; allowed: "
                       r"loopback \| zenoh \| can"):
        FleetSpec.from_json(_spec("loopback").to_json().replace('"loopback"', '"udp"'))
    with pytest.raises(ConfigError, match="workers = 5"):
        split_agents(3, 5)
    assert split_agents(7, 3) == [[0, 1, 2], [3, 4], [5, 6]]
    with pytest.raises(ConfigError, match=r"ports\.base_offboard_remote"):
        PortPlan(base_offboard=14580, base_offboard_remote=14581).check(3)


def test_the_reference_applies_the_registrys_codec(monkeypatch: pytest.MonkeyPatch) -> None:
    """The reference's wire model is the mesh backend's codec object, not a name: a loopback
    stated to quantise as CAN does gives CAN's reference, which differs from the exact one."""
    import dataclasses

    from bridge.mesh.base import INT16
    from bridge.mesh.registry import MESH_BACKENDS
    from fta_hil.fleet.launch import reference_for

    exact = _spec("loopback")
    as_can = dataclasses.replace(exact, transport="can")
    ref_exact, ref_can = reference_for(exact), reference_for(as_can)
    assert not np.array_equal(ref_exact, ref_can)
    monkeypatch.setitem(MESH_BACKENDS, "loopback",
                        dataclasses.replace(MESH_BACKENDS["loopback"], codec=INT16))
    assert np.array_equal(reference_for(exact), ref_can)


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
    # its thread's CPU (about 0.05 here), a spinning one all it is given (about 1 on an idle
    # machine, 0.5 when the other test process and its fleets share the two cores)
    share = s["workers_stats"][0]["loop_cpu_s"] / s["workers_stats"][0]["run_s"]
    assert (share > 0.3) if idle == "spin" else (share < 0.15), share


def test_agents_started_by_hand_join_through_a_router(tmp_path: Path) -> None:
    """docs/hosts.md, step by step: `fta-hil router` + one `fta-hil agent` process per agent
    (each printing its own table), then `fta-hil join`: the lockstep fleet of the written spec,
    equal to the reference bit for bit, with the table `fta-hil fleet` prints."""
    from fta_hil.cli.fleet import result_rows
    from fta_hil.fleet.launch import fleet_summary, reference_for
    from fta_hil.fleet.spec import free_port

    ports = PortPlan.free(3)
    spec_file = tmp_path / "spec.json"
    cli = [sys.executable, "-m", "fta_hil.cli"]
    w = subprocess.run([*cli, "fleet", "--transport", "zenoh", "--duration", "0.5",
                        "--gcs-port", str(ports.gcs_port),
                        "--port-offset", str(ports.base_offboard - 14580),
                        "--write-spec", str(spec_file)],
                       capture_output=True, text=True, timeout=120, check=False, cwd=ROOT)
    assert w.returncode == 0, w.stderr

    spec = FleetSpec.from_json(spec_file.read_text())
    router_ep = f"tcp/127.0.0.1:{free_port()}"
    procs: list[subprocess.Popen[str]] = []
    outputs: list[str] = []
    try:
        router = subprocess.Popen([*cli, "router", "--listen", router_ep], stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True, cwd=ROOT)
        procs.append(router)
        assert router.stdout is not None
        assert "ready" in router.stdout.readline()
        for i in range(3):
            procs.append(subprocess.Popen([*cli, "agent", "--spec", str(spec_file), "--agents",
                                           str(i), "--router", router_ep, "--out",
                                           str(tmp_path / "out")], cwd=ROOT,
                                          stdout=subprocess.PIPE, text=True))
        for p in procs[1:]:
            outputs.append(p.communicate(timeout=120)[0])
            assert p.returncode == 0, outputs[-1]
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
                p.wait(timeout=10)
        if router.stdout is not None:
            router.stdout.close()
    ref = reference_for(spec)
    q = np.concatenate([np.load(tmp_path / "out" / f"agents{i}-{i}.npz")["q"] for i in range(3)],
                       axis=1)
    assert np.array_equal(q, ref)
    for i, text in enumerate(outputs):  # each process's own table, for its agent
        assert f"agents              {i} of 3 (line graph" in text, text
        assert "equals reference    True (max |diff| 0; these agents)" in text, text
        assert "note:" not in text  # loopback: nothing leaves the machine
    j = subprocess.run([*cli, "join", str(tmp_path / "out"), "--no-plots"], capture_output=True,
                       text=True, timeout=120, check=False, cwd=ROOT)
    assert j.returncode == 0, j.stderr
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["equal_to_reference"] is True and s["max_abs_diff_to_reference"] == 0.0
    assert s["network"]["loopback_only"] is True
    assert np.array_equal(np.load(tmp_path / "out" / "trajectory.npz")["q"], ref)
    # the table fleet prints for this spec in 3 workers (but the wall time): from the reference
    expected = fleet_summary(spec, ref, 1.0, [], True, 0.0, 3, [])
    assert s["final_disagreement"] == expected["final_disagreement"]
    assert s["convergence_time"] == expected["convergence_time"]
    rows = result_rows(expected, spec, graph=build_scenario("paper-global").graph.describe(),
                       workers=3, rate=100.0, discretisation="implicit")
    printed = j.stdout.splitlines()
    for label, value in rows:
        if label != "throughput":
            assert any(ln.startswith(label) and ln.endswith(f"  {value}") for ln in printed), (
                label, value, j.stdout)
    assert any(ln.startswith("throughput") for ln in printed)
    # its report (docs/fleet.md): join's table, and the plots join skipped drawn from the files
    r = subprocess.run([*cli, "report", str(tmp_path / "out")], capture_output=True, text=True,
                       timeout=120, check=False, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    page = ReportPage((tmp_path / "out" / "report.html").read_text())
    assert page.network_refs() == []
    table = page.tables["summary"]
    w = max(len(k) for k, _ in table)
    assert [f"{k:<{w}}  {v}" for k, v in table] == printed[:-1]  # all but the "joined" line
    assert sorted(page.images) == ["fleet_disagreement.png", "fleet_lyapunov.png",
                                   "fleet_norms.png", "fleet_rates.png"]
    assert all(page.png(name)[:4] == b"\x89PNG" for name in page.images)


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


def _spec_written(out: Path, launcher: int) -> bool:
    return (out / "spec.json").exists()


def _first_log(out: Path, launcher: int) -> bool:
    return (out / "worker0.log").exists()  # opened just before worker 0 is started


def _a_worker(out: Path, launcher: int) -> bool:
    return len(_children_of(launcher)) >= 1  # it runs its imports (about a second)


def _both_workers(out: Path, launcher: int) -> bool:
    return len(_children_of(launcher)) >= 2


def _both_ready(out: Path, launcher: int) -> bool:
    return all((out / f"worker{w}.ready").exists() for w in (0, 1))


#: Moments of a 2-worker Zenoh fleet's start-up, each with the options it needs and the
#: condition (on the output folder and the launcher's PID) that says it has come.
_MOMENTS: dict[str, tuple[list[str], Callable[[Path, int], bool]]] = {
    "router-opening": (["--zenoh-mode", "router"], _spec_written),
    "worker0-starting": ([], _first_log),
    "a-worker-importing": ([], _a_worker),
    "every-worker-started": ([], _both_workers),
    "every-worker-ready": (["--mode", "realtime"], _both_ready),
}


@pytest.mark.parametrize(("sig", "moment"), [
    *[("SIGINT", m) for m in _MOMENTS], ("SIGKILL", "every-worker-started"),
    ("group-SIGINT", "a-worker-importing")])
def test_stopping_the_launcher_stops_every_worker(sig: str, moment: str, tmp_path: Path,
                                                  sigint_default: None) -> None:
    """Ctrl-C (SIGINT to the launcher) at each moment of the start-up: the launcher stops its
    workers and exits 130 within seconds, with one line and no traceback. A terminal's Ctrl-C
    (SIGINT to the whole process group) while a worker imports: no worker is interrupted (it
    would die with a traceback, or in a Zenoh call), the launcher stops them. SIGKILL: the
    kernel stops the workers (PR_SET_PDEATHSIG). Afterwards no process of the run is left,
    seen by the test or not, and no log holds a traceback."""
    import signal
    import time

    opts, reached = _MOMENTS[moment]
    ports = PortPlan.free(3)
    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, "-m", "fta_hil.cli", "fleet", "--transport", "zenoh",
                          "--workers", "2", "--speed-factor", "1", "--duration", "60",
                          "--gcs-port", str(ports.gcs_port),
                          "--port-offset", str(ports.base_offboard - 14580),
                          "--out", str(out), *opts], cwd=ROOT, stderr=subprocess.PIPE, text=True,
                         start_new_session=sig == "group-SIGINT")
    try:
        deadline = time.monotonic() + 60
        while not reached(out, p.pid):
            assert p.poll() is None and time.monotonic() < deadline, f"{moment} never came"
            time.sleep(0.001)
        if sig == "group-SIGINT":
            _ctrl_c_reaches_no_worker(p.pid)
        else:
            os.kill(p.pid, getattr(signal, sig))
        rc = p.wait(timeout=20)
        err = p.stderr.read() if p.stderr is not None else ""
        assert rc == (-9 if sig == "SIGKILL" else 130), err
        if sig != "SIGKILL":
            assert err == "fta-hil: interrupted\n"
        assert _until_gone(out) == []
        logs = {f.name: f.read_text(errors="replace") for f in out.glob("*.log")}
        assert not [n for n, t in logs.items() if "Traceback" in t], logs
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        if p.stderr is not None:
            p.stderr.close()
        for pid in _of_run(out):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, 9)


def _ctrl_c_reaches_no_worker(launcher: int) -> None:
    """A terminal's Ctrl-C (SIGINT to the launcher's process group) while the launcher is
    stopped, so it cannot act first: every worker keeps running with the SIGINT pending
    (blocked, as it started), none is interrupted; then the launcher goes on and acts on it."""
    import signal
    import time

    os.kill(launcher, signal.SIGSTOP)
    try:
        workers = _children_of(launcher)
        assert workers
        os.killpg(launcher, signal.SIGINT)
        deadline = time.monotonic() + 15
        while not all(not _alive(w) or _sigint_pending(w) for w in workers):
            assert time.monotonic() < deadline, "a worker neither ended nor holds the SIGINT"
            time.sleep(0.001)
        assert [w for w in workers if not _alive(w)] == []  # none was interrupted
    finally:
        os.kill(launcher, signal.SIGCONT)


def _sigint_pending(pid: int) -> bool:
    """SIGINT is pending for process ``pid`` (its ShdPnd mask, /proc/PID/status)."""
    try:
        status = (Path("/proc") / str(pid) / "status").read_text()
    except OSError:
        return False
    pnd = next(ln for ln in status.splitlines() if ln.startswith("ShdPnd:")).split()[1]
    return bool(int(pnd, 16) & (1 << (2 - 1)))


def _of_run(out: Path) -> list[int]:
    """Live processes whose command line names ``out`` (the launcher and its workers)."""
    needle = str(out).encode()
    return [int(d.name) for d in Path("/proc").iterdir()
            if d.name.isdigit() and _alive(int(d.name)) and needle in _cmdline(d)]


def _cmdline(d: Path) -> bytes:
    try:
        return (d / "cmdline").read_bytes()
    except OSError:
        return b""


def _until_gone(out: Path, timeout: float = 15.0) -> list[int]:
    """Wait until no process of the run is left; return those still there after ``timeout``."""
    import time

    deadline = time.monotonic() + timeout
    while (left := _of_run(out)) and time.monotonic() < deadline:
        time.sleep(0.01)
    return left


_WINDOW = r"""
import json, os, signal, subprocess, sys, threading, time
from pathlib import Path
from fta_hil.core.scenarios import build_scenario
from fta_hil.fleet.launch import run_fleet
from fta_hil.fleet.spec import PortPlan, spec_from_scenario

window, out = sys.argv[1], Path(sys.argv[2])
started = []


class InterruptingLock:
    # Popen's waitpid lock: Ctrl-C comes the first time poll() has just taken it
    def __init__(self):
        self.lock, self.fired = threading.Lock(), False

    def acquire(self, blocking=True, timeout=-1):
        got = self.lock.acquire(blocking, timeout)
        if got and not blocking and not self.fired:
            self.fired = True
            os.kill(os.getpid(), signal.SIGINT)
        return got

    def release(self):
        self.lock.release()

    def __enter__(self):
        self.acquire()
        return self

    def __exit__(self, *exc):
        self.release()


class Popen(subprocess.Popen):
    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        started.append(self.pid)
        if window == "recording":  # Ctrl-C between starting a worker and recording it
            os.kill(os.getpid(), signal.SIGINT)
        else:
            self._waitpid_lock = InterruptingLock()


subprocess.Popen = Popen
spec = spec_from_scenario(build_scenario("paper-global"), duration=60.0, dt=0.01,
                          ports=PortPlan.free(3), speed_factor=1.0)
t0 = time.monotonic()
try:
    run_fleet(spec, out)
    outcome = "returned"
except KeyboardInterrupt:
    outcome = "interrupted"
print(json.dumps({"outcome": outcome, "s": time.monotonic() - t0, "started": started,
                  "left": [p for p in started if Path(f"/proc/{p}").exists()]}))
"""


@pytest.mark.parametrize("window", ["recording", "poll-lock"])
def test_ctrl_c_in_the_launchers_narrow_windows(window: str, tmp_path: Path,
                                                sigint_default: None) -> None:
    """Ctrl-C at the two moments where a KeyboardInterrupt raised by the signal itself breaks
    the stop: right after a worker is started, before the launcher has recorded it (it would
    never be stopped), and inside ``Popen.poll`` just after it took its lock (the ``wait``
    that reaps the worker would block forever). The launcher (in a child process, a bounded
    run) must raise KeyboardInterrupt within seconds, having stopped and reaped its worker."""
    import json

    r = subprocess.run([sys.executable, "-c", _WINDOW, window, str(tmp_path / "run")],
                       capture_output=True, text=True, cwd=ROOT, timeout=90, check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["outcome"] == "interrupted" and len(res["started"]) == 1, res
    assert res["left"] == [], res  # stopped and reaped, not left running or a zombie
    assert res["s"] < 20.0, res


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
    clock, and the child is reaped. The controllers fly PX4's handshake, so the vehicles end
    armed in OFFBOARD and the plants move on their rates."""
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
    # the handshake takes a few ticks (each request answered within one); then the sign and
    # linear laws command non-zero rates (Example 2 takes ~2 s to converge)
    assert r["ready_at_end"] == 3
    assert r["moving_fraction"] > 0.5, r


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


def test_a_worker_that_joined_late_leaves_no_hole_in_the_trajectory(tmp_path: Path) -> None:
    """A real-time worker that came up after tick 0 was due (a loaded host) joins at a later
    tick and has no row 0: its bodies sat at their initial attitudes until it joined, and the
    merged trajectory says so instead of holding NaN (which the summary would refuse)."""
    import json
    from typing import Any, cast

    from fta_hil.fleet.launch import _merge, _Proc
    from fta_hil.fleet.plant import Plant

    sc = build_scenario("paper-global", dt=0.01)
    spec = spec_from_scenario(sc, duration=0.05, mode="realtime", ports=PortPlan.free(3))
    first = 3  # the worker's first tick
    q = np.full((spec.steps + 1, 3, 4), np.nan)
    later = np.array([[0.5, 0.5, 0.5, 0.5]] * 3)
    q[first:] = later
    np.savez(tmp_path / "w.npz", q=q, omega=np.zeros((spec.steps, 3, 3)),
             stats=json.dumps({"timing": {"first_tick": first}}))
    proc = _Proc(popen=cast(Any, None), agents=[0, 1, 2], result=tmp_path / "w.npz", traj=None,
                 log=cast(Any, None))
    merged = _merge(spec, [proc])[0]
    assert not np.isnan(merged).any()
    for i in range(3):
        start = Plant(tuple(spec.x0[i])).q  # type: ignore[arg-type]
        assert all(tuple(merged[k, i]) == start for k in range(first))
    assert (merged[first:] == later).all()

"""External controllers (docs/hil.md): agents whose controller is a program outside the fleet,
on the vehicle's PX4 SITL offboard port, flown over real MAVLink by real subprocesses."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav2

from bridge.mavlink.offboard import OffboardLink
from fta_hil.core.protocols import Discretisation
from fta_hil.core.scenarios import build_scenario
from fta_hil.errors import ConfigError, FleetError
from fta_hil.fleet.launch import reference_for, run_fleet
from fta_hil.fleet.spec import FleetSpec, PortPlan, parse_agent_set, spec_from_scenario
from tests.helpers import ROOT, reaped

EXAMPLE = ROOT / "examples" / "firmware_over_mavlink.py"


def _spec(transport: str = "loopback", duration: float = 0.2, **kw: object) -> FleetSpec:
    sc = build_scenario("paper-global")  # the paper's Example 2: 3 agents on a line
    proto = sc.protocol.with_discretisation(Discretisation("implicit"))
    return spec_from_scenario(sc, duration=duration, dt=0.01, transport=transport,
                              ports=PortPlan.free(sc.graph.n), protocol=proto, **kw)  # type: ignore[arg-type]


def _example(spec_file: Path, i: int) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, str(EXAMPLE), "--spec", str(spec_file), "--agent",
                             str(i), "--idle-exit", "20"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=ROOT,
                            start_new_session=True)


@pytest.mark.parametrize(("transport", "workers", "external"),
                         [("loopback", 1, [1]), ("loopback", 1, [0, 2]), ("zenoh", 2, [1, 2])])
def test_external_firmware_over_mavlink_equals_the_reference_bit_for_bit(
        transport: str, workers: int, external: list[int], tmp_path: Path) -> None:
    """The example flies agents ``external`` as separate processes over pymavlink; the fleet,
    in lockstep, equals the in-process reference (whose wire model relays those agents'
    neighbour states as float32 quaternions) bit for bit."""
    spec = _spec(transport, external=external)
    spec_file = tmp_path / "hil.json"
    spec_file.write_text(spec.to_json())
    procs = [_example(spec_file, i) for i in external]
    try:
        res = run_fleet(spec, tmp_path / "run", workers=workers)
        outs = [p.communicate(timeout=60)[0] for p in procs]
    finally:
        for p in procs:
            with reaped(p):
                pass
    assert [p.returncode for p in procs] == [0] * len(procs), outs
    for i, out in zip(external, outs, strict=True):
        assert f"agent {i}: answered {spec.steps} samples" in out, out
    assert res.equal_to_reference is True and res.max_diff_to_reference == 0.0
    # the relay is modelled: without it the reference is another trajectory (from tick 6 when
    # agent 0, on the linear law, or 2 is external; agent 1's sign law at full rate does not
    # feel the float32 of a neighbour's quaternion in these first ticks)
    from dataclasses import replace

    if external != [1]:
        assert not np.array_equal(reference_for(replace(spec, external=[])), res.q)
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["external"] == external and s["failed"] is False
    vehicles = {v["agent"]: v for st in s["workers_stats"] for v in st["vehicles"]}
    for i in range(spec.n):
        assert vehicles[i]["external"] is (i in external)
        assert vehicles[i]["setpoints"] >= spec.steps  # one answer per tick (re-sent: more)


def test_a_silent_external_controller_fails_naming_agent_and_tick_and_keeps_the_ticks_done(
        tmp_path: Path) -> None:
    """Agent 1's controller (a stand-in on its offboard port) flies PX4's handshake, answers
    ticks 0..2 with zero rates (each sample seen, again when re-sent) and then falls silent:
    the run fails after ``external_timeout`` naming agent 1 and tick 3, and keeps those 3
    ticks: summary.json marks it failed, trajectory.npz holds 4 attitudes per agent, agent 1's
    body never moved."""
    spec = _spec(external=[1], external_timeout=1.0, duration=0.5)
    ports = spec.ports.vehicle(1)
    off = OffboardLink(2, ports.offboard_remote, ports.offboard_local)
    stop = threading.Event()
    answered: set[int] = set()

    def answer_three() -> None:
        asked = False
        while not stop.is_set():
            for s in off.poll():
                if not asked:  # PX4's handshake: a setpoint streaming, OFFBOARD, then arm
                    off.send_rates(s.time_boot_ms, (0.0, 0.0, 0.0))
                    off.request_offboard()
                    asked = True
                elif off.in_offboard and not off.armed:
                    off.arm()
                elif off.ready and s.time_boot_ms < 30:
                    off.send_rates(s.time_boot_ms, (0.0, 0.0, 0.0))
                    answered.add(s.time_boot_ms)
            stop.wait(0.001)

    th = threading.Thread(target=answer_three, daemon=True)
    th.start()
    out = tmp_path / "run"
    t0 = time.monotonic()
    try:
        with pytest.raises(FleetError, match=(
                r"tick 3: the external controller of agent 1 \(sysid 2, offboard "
                rf"127\.0\.0\.1:{ports.offboard_remote.port}\) sent no SET_ATTITUDE_TARGET "
                r"stamped time_boot_ms = 30 within external_timeout = 1\.0 s")):
            run_fleet(spec, out)
    finally:
        stop.set()
        th.join(timeout=5)
        off.close()
    assert answered == {0, 10, 20}
    assert time.monotonic() - t0 < 30  # the timeout, not the launcher's limit
    s = json.loads((out / "summary.json").read_text())
    assert s["failed"] is True and s["ticks_done"] == 3 and s["external"] == [1]
    assert "tick 3: the external controller of agent 1" in s["error"]
    z = np.load(out / "trajectory.npz")
    assert z["q"].shape == (4, 3, 4) and z["omega"].shape == (3, 3, 3) and z["t"][-1] == 0.03
    assert np.all(z["omega"][:, 1] == 0.0)  # zero rates held: only the renormalisation's rounding
    assert np.max(np.abs(z["q"][:, 1] - z["q"][0, 1])) < 1e-15
    assert np.all(np.abs(z["omega"][:, [0, 2]]).max(axis=-1) > 0.1)  # the others flew
    assert np.array_equal(z["q"][0], reference_for(spec, steps=0)[0])


def test_no_external_controller_fails_in_the_preflight_naming_the_agent(tmp_path: Path) -> None:
    """Nobody on agent 2's offboard port: the fleet never starts tick 0 (PX4's handshake
    never came) and fails after ``external_timeout`` naming agent 2; the run keeps its
    initial attitudes."""
    spec = _spec(external=[2], external_timeout=0.5)
    port = spec.ports.vehicle(2).offboard_remote.port
    out = tmp_path / "run"
    with pytest.raises(FleetError, match=(
            r"tick 0, pre-flight: the vehicle of the external controller of agent 2 \(sysid 3, "
            rf"offboard 127\.0\.0\.1:{port}\) was not armed in OFFBOARD within "
            r"external_timeout = 0\.5 s")):
        run_fleet(spec, out)
    s = json.loads((out / "summary.json").read_text())
    assert s["failed"] is True and s["ticks_done"] == 0 and "agent 2" in s["error"]
    z = np.load(out / "trajectory.npz")
    assert z["q"].shape == (1, 3, 4) and z["omega"].shape == (0, 3, 3)
    assert np.array_equal(z["q"][0], reference_for(spec, steps=0)[0])
    assert s["equal_to_reference"] is True


def test_external_realtime_is_flown_by_the_example(tmp_path: Path) -> None:
    """Real time: the vehicle streams its sample every tick and applies the newest setpoint
    the example sent; agent 1 follows its neighbours (its setpoints arrive, the fleet
    converges)."""
    spec = _spec(mode="realtime", external=[1], duration=2.5)  # Example 2 converges by ~2 s
    spec_file = tmp_path / "hil.json"
    spec_file.write_text(spec.to_json())
    p = subprocess.Popen([sys.executable, str(EXAMPLE), "--spec", str(spec_file), "--agent", "1",
                          "--idle-exit", "0.5"], stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, cwd=ROOT, start_new_session=True)
    with reaped(p):
        res = run_fleet(spec, tmp_path / "run")
        text = p.communicate(timeout=60)[0]
    assert p.returncode == 0 and "agent 1: answered" in text, text
    v = next(v for st in res.summary["workers_stats"] for v in st["vehicles"] if v["agent"] == 1)
    assert v["external"] is True and v["setpoints"] > 0.5 * spec.steps
    assert res.summary["final_disagreement"] < 0.05 * res.summary["initial_disagreement"]
    # agent 1 flew on the example's rates (the sign law: |omega| = 1 rad/s while far apart;
    # zero until the example has armed it, which real time does not wait for)
    moving = np.linalg.norm(res.omega[:, 1], axis=-1) > 0.5
    assert moving.sum() > 0.2 * spec.steps
    # the example's attitude -> command latency, measured apart from the in-fleet agents': one
    # sample per answer read before the next tick, of the samples sent to the armed vehicle
    rt = res.summary["realtime"]
    lat = res.external_latency
    assert rt["external_answered"] == lat.size <= rt["external_samples"] <= spec.steps
    assert lat.size > 0.2 * spec.steps and np.all(np.isfinite(lat)) and np.all(lat > 0)
    assert rt["external_latency_p50_s"] <= rt["external_latency_p99_s"]
    assert rt["external_latency_p50_s"] == np.percentile(lat, 50)
    assert res.latency.size > 0  # the in-fleet agents' (0 and 2), as before
    z = np.load(tmp_path / "run" / "timing.npz")
    assert np.array_equal(z["external_latency"], lat)


def test_external_agents_are_named_as_on_the_command_line() -> None:
    assert parse_agent_set("1", 3) == [1]
    assert parse_agent_set("0,2", 3) == [0, 2]
    assert parse_agent_set("2,0", 3) == [0, 2]
    assert parse_agent_set("0-3", 5) == [0, 1, 2, 3]
    assert parse_agent_set(" all ", 3) == [0, 1, 2]
    bad = [("3", r"--external = \[3\] is not allowed; allowed: distinct agent indices in 0 \.\. 2 "
                 r"\(agent 3 is out of range: the fleet has 3 agents\)"),
           ("0,0", r"--external = \[0, 0\] .*\(agent 0 is named twice\)"),
           ("1-0", r"--external = '1-0' is not allowed; allowed: all, or a comma list of A and "
                   r"A-B \(0-based agent indices in 0 \.\. 2\) \('1-0' is not A or A-B with 0 <= A <= B\)"),
           ("one", r"--external = 'one' .*\('one' is not A or A-B\)"),
           ("", r"--external = '' .*is not A or A-B"), ("-1", r"is not A or A-B")]
    for text, msg in bad:
        with pytest.raises(ConfigError, match=msg):
            parse_agent_set(text, 3)
    with pytest.raises(ConfigError, match=r"^external = \[1, 5\] is not allowed; allowed: "
                       r"distinct agent indices in 0 \.\. 2 \(agent 5 is out of range"):
        _spec(external=[1, 5])
    with pytest.raises(ConfigError, match=r"^external_timeout = 0\.0 is not allowed; allowed: "
                       r"a finite number of seconds > 0$"):
        _spec(external=[1], external_timeout=0.0)


def test_external_in_a_toml_spec(tmp_path: Path) -> None:
    from fta_hil.cli.fleet import fleet_spec_from_file

    f = tmp_path / "hil.toml"
    for value, want in (("[0, 2]", [0, 2]), ('"all"', [0, 1, 2]), ("1", [1]), ('"1-2"', [1, 2])):
        f.write_text(f"[fleet]\nexternal = {value}\nexternal_timeout = 2.5\nduration = 0.1\n")
        spec = fleet_spec_from_file(f)
        assert spec.external == want and spec.external_timeout == 2.5 and spec.steps == 10
    f.write_text("[fleet]\nexternal = [0, true]\n")
    with pytest.raises(ConfigError, match=r"--spec key 'external' = \[0, True\] is not allowed"):
        fleet_spec_from_file(f)
    f.write_text('[fleet]\nexternal = "0,7"\n')
    with pytest.raises(ConfigError, match=r"agent 7 is out of range"):
        fleet_spec_from_file(f)


def test_the_vehicle_relays_a_neighbour_as_its_own_attitude_quaternion() -> None:
    """relay_state: ATTITUDE_QUATERNION from the neighbour's sysid, component 1, the given
    stamp, the firmware's exp of x in float32 (what pymavlink decodes), zero rates."""
    import array

    from bridge.mavlink.vehicle import MavlinkVehicle, VehiclePorts
    from bridge.net import Endpoint, UdpLink
    from firmware_model.params import ParamStore
    from firmware_model.so3lite import rotvec_to_quat
    from fta_hil.fleet.plant import Plant
    from tests.helpers import free_udp_port, until

    ports = VehiclePorts(Endpoint("127.0.0.1", free_udp_port()), Endpoint("127.0.0.1", free_udp_port()),
                         Endpoint("127.0.0.1", free_udp_port()), Endpoint("127.0.0.1", free_udp_port()))
    rx = UdpLink(ports.offboard_remote)
    mav = mav2.MAVLink(None)
    x = (0.3, -1.2, 2.0)
    with MavlinkVehicle(2, ports, ParamStore(), Plant((0.0, 0.0, 0.0))) as v:
        v.relay_state(3, 1230, *x)
        v.relay_state(3, 1240, *x)
        msgs = until(lambda: [m for d in rx.recv_all() for m in mav.parse_buffer(d) or []],
                     what="the relayed frames")
        while len(msgs) < 2:
            msgs += until(lambda: [m for d in rx.recv_all() for m in mav.parse_buffer(d) or []])
        with pytest.raises(ValueError, match=r"relayed sysid = 0; allowed: integer in \[1, 255\]"):
            v.relay_state(0, 0, *x)
    rx.close()
    q = array.array("d", [0.0] * 4)
    rotvec_to_quat(*x, q, 0)
    q32 = np.asarray(q, dtype=np.float32).astype(np.float64)
    for m, ms, seq in zip(msgs, (1230, 1240), (0, 1), strict=True):
        assert m.get_type() == "ATTITUDE_QUATERNION"
        assert (m.get_srcSystem(), m.get_srcComponent(), m.get_seq()) == (3, 1, seq)
        assert m.time_boot_ms == ms and (m.rollspeed, m.pitchspeed, m.yawspeed) == (0.0, 0.0, 0.0)
        assert np.array_equal([m.q1, m.q2, m.q3, m.q4], q32)


def _hil_blocks() -> tuple[str, list[list[str]]]:
    """docs/hil.md's TOML spec and its command blocks (each a list of lines)."""
    import re

    text = (ROOT / "docs" / "hil.md").read_text()
    toml = re.findall(r"```toml\n(.*?)```", text, re.S)
    blocks = [b.strip().splitlines() for b in re.findall(r"```text\n(.*?)```", text, re.S)
              if "firmware_over_mavlink" in b]
    assert len(toml) == 1 and len(blocks) == 3, (toml, blocks)
    return toml[0], blocks


@pytest.mark.parametrize("block", [0, 1, 2])
def test_the_commands_of_the_hil_page_run(block: int, tmp_path: Path) -> None:
    """Each command block of docs/hil.md as a user types it (on ports that were free a moment
    ago): background lines in the background, the last in the foreground; every process exits
    0 and the fleet equals the reference."""
    import shlex

    from tests.helpers import FTA_HIL, free_fleet_ports

    toml, blocks = _hil_blocks()
    off, gcs = free_fleet_ports()
    # the fleet's ports, for the fleet and the program alike (the spec is what both read)
    (tmp_path / "hil.toml").write_text(f"{toml}port_offset = {off}\ngcs_port = {gcs}\n")
    procs: list[subprocess.Popen[str]] = []
    fleets: list[subprocess.Popen[str]] = []
    try:
        for line in blocks[block]:
            background = line.endswith("&")
            args = shlex.split(line.rstrip("&"))
            if args[0] == "fta-hil":
                args = [*FTA_HIL, *args[1:], "--port-offset", str(off), "--gcs-port", str(gcs)]
            else:
                assert args[:2] == ["python", "examples/firmware_over_mavlink.py"], args
                args = [sys.executable, str(EXAMPLE), *args[2:]]
            p = subprocess.Popen(args, cwd=tmp_path, stdout=subprocess.PIPE,
                                 stderr=subprocess.STDOUT, text=True, start_new_session=True)
            procs.append(p)
            if "fleet" in args and "--write-spec" not in args:
                fleets.append(p)
            if not background:
                out = p.communicate(timeout=120)[0]
                assert p.returncode == 0, (line, out[-2000:])
        outs = [p.communicate(timeout=120)[0] for p in procs]
    finally:
        for p in procs:
            with reaped(p):
                pass
    assert all(p.returncode == 0 for p in procs), [o[-1500:] for o in outs]
    assert len(fleets) == 1
    table = outs[procs.index(fleets[0])]
    assert any(ln.startswith("equals reference") and " True (max |diff| 0)" in ln
               for ln in table.splitlines()), table
    assert "external controllers: agents" in table
    if any("--link serial" in line for line in blocks[block]):  # "Over a serial line"
        assert "agent 1: serial line /dev/pts/" in table and "at 921600 baud" in table
        assert any(ln.startswith("serial, agent 1") and "0 overrun ticks" in ln
                   for ln in table.splitlines()), table

"""A user's own offboard controller with MAVSDK-Python 4 (``examples/offboard_mavsdk.py``, the
commands of docs/hil.md "A MAVSDK-Python program") flying an external agent of a real-time
``fta-hil fleet`` subprocess, on ports that were free a moment ago.

What is checked, each from a record of its own: what MAVSDK reported (the example's output),
what the vehicle received and sent (its ``.tlog``, stamped with the fleet's simulated time),
what the plant did (``trajectory.npz``) and what the vehicle counted (``summary.json``).
"""

from __future__ import annotations

import json
import math
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bridge.mavlink.vehicle import CUSTOM_MODE_HOLD, CUSTOM_MODE_OFFBOARD
from tests.helpers import FTA_HIL, ROOT, free_fleet_ports, reaped

pytest.importorskip("mavsdk", reason="MAVSDK-Python (pip install mavsdk, in the test extra)")

EXAMPLE = ROOT / "examples" / "offboard_mavsdk.py"
RATES_DEG = (10.0, -20.0, 30.0)  # the example's default --rates
H = 0.01  # the fleet's default 100 Hz
SAFETY_ARMED = 128


def _page_block() -> list[str]:
    """docs/hil.md's command block that runs the example (a list of lines)."""
    blocks: list[list[str]] = [b.strip().splitlines() for b in
              re.findall(r"```text\n(.*?)```", (ROOT / "docs" / "hil.md").read_text(), re.S)
              if "python examples/offboard_mavsdk.py" in b]
    assert len(blocks) == 1, blocks
    return blocks[0]


def _run(lines: list[str], cwd: Path) -> list[tuple[list[str], str]]:
    """Run shell lines as typed (``&``: in the background, the last in the foreground) on
    ports that were free a moment ago: ``--port-offset`` (and the fleet's ``--gcs-port``)
    appended. Returns each line's arguments and output; every process exits 0."""
    off, gcs = free_fleet_ports(3)
    procs: list[tuple[list[str], subprocess.Popen[str]]] = []
    try:
        for line in lines:
            args = shlex.split(line.rstrip("&"))
            if args[0] == "fta-hil":
                cmd = [*FTA_HIL, *args[1:], "--port-offset", str(off), "--gcs-port", str(gcs)]
            else:
                assert args[:2] == ["python", "examples/offboard_mavsdk.py"], args
                cmd = [sys.executable, str(EXAMPLE), *args[2:], "--port-offset", str(off)]
            p = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True, start_new_session=True)
            procs.append((args, p))
        outs = [(a, p.communicate(timeout=90)) for a, p in procs]
    finally:
        for _, p in procs:
            with reaped(p):
                pass
    for (a, p), (_, (out, err)) in zip(procs, outs, strict=True):
        assert p.returncode == 0, (a, out[-2000:], err[-3000:])
    return [(a, out) for a, (out, _) in outs]


def _tlog(path: Path) -> list[Any]:
    """Every message of a vehicle's .tlog (both directions), with ``_timestamp`` = the fleet's
    simulated time (s) at which the vehicle sent or handled it."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(str(path))
    msgs = []
    while (msg := m.recv_match()) is not None:
        msgs.append(msg)
    m.close()
    return msgs


def _body_rate(q0: np.ndarray, q1: np.ndarray, dt: float) -> np.ndarray:
    """The constant body rate (rad/s) taking unit quaternion ``q0`` to ``q1`` in ``dt``."""
    w0, v0 = q0[0], -q0[1:]
    w = w0 * q1[0] - v0 @ q1[1:]
    v = w0 * q1[1:] + q1[0] * v0 + np.cross(v0, q1[1:])
    if w < 0:
        w, v = -w, -v
    s = float(np.linalg.norm(v))
    rate: np.ndarray = 2.0 * math.atan2(s, w) / s * v / dt
    return rate


def _example_report(out: str, agent: int) -> dict[str, Any]:
    """What the example printed: its port, times, commanded and measured rates, mode."""
    p = f"agent {agent}: "
    found = re.search(rf"^{p}system {agent + 1} on udpin://127\.0\.0\.1:(\d+), found in (\S+) s$",
                      out, re.M)
    times = re.search(rf"^{p}arm\(\) in (\S+) s, offboard start\(\) in (\S+) s$", out, re.M)
    cmd = re.search(rf"^{p}commanded body rate \(deg/s\): roll (\S+) pitch (\S+) yaw (\S+)$",
                    out, re.M)
    meas = re.search(rf"^{p}measured body rate \(deg/s\):  roll (\S+) pitch (\S+) yaw (\S+) "
                     r"\(attitude from t = (\S+) to (\S+) s, (\d+) samples\)$", out, re.M)
    mode = re.search(rf"^{p}flight mode (\w+), armed (\w+)$", out, re.M)
    assert found and times and cmd and meas and mode, out
    return {"port": int(found[1]), "arm_s": float(times[1]), "start_s": float(times[2]),
            "commanded": [float(cmd[i]) for i in (1, 2, 3)],
            "measured": [float(meas[i]) for i in (1, 2, 3)],
            "window": (float(meas[4]), float(meas[5]), int(meas[6])),
            "mode": mode[1], "armed": mode[2]}


def _check_flight(rep: dict[str, Any], z: Any, agent: int, msgs: list[Any]
                  ) -> tuple[int, int, float]:
    """The checks both cases share: MAVSDK's calls succeeded fast, it read OFFBOARD and armed,
    measured the commanded rate (within 10 %), and the plant turned at that rate (trajectory:
    one block of ticks at exactly the setpoint MAVSDK streamed, the attitude's rate over it
    within 10 %); MAVSDK's handshake and stream as the vehicle received them. Returns the
    block's first and last tick and the stamp of the last setpoint received."""
    assert rep["arm_s"] < 1.0 and rep["start_s"] < 1.0  # no retry (MAVSDK: 0.5 s each)
    assert (rep["mode"], rep["armed"]) == ("OFFBOARD", "True")
    assert rep["commanded"] == list(RATES_DEG)
    for c, m in zip(RATES_DEG, rep["measured"], strict=True):
        assert abs(m - c) <= 0.1 * abs(c), rep
    ta, tb, n = rep["window"]
    assert tb - ta > 0.9 and n >= 80  # --fly 1: the 100 Hz sample stream, in simulated time

    want = np.radians(RATES_DEG)
    w = z["omega"][:, agent]
    moving = np.flatnonzero(np.linalg.norm(w, axis=-1) > 0)
    first, last = int(moving[0]), int(moving[-1])
    assert np.array_equal(moving, np.arange(first, last + 1)), "one block of flown ticks"
    assert np.allclose(w[first:last + 1], want, rtol=1e-6, atol=0)  # float32 rad/s of MAVSDK
    assert (last + 1 - first) * H > 1.15  # --settle 0.2 + --fly 1 (wall-clock sleeps)
    q = z["q"][:, agent]
    measured = _body_rate(q[first], q[last + 1], (last + 1 - first) * H)
    assert np.all(np.abs(measured - want) <= 0.1 * np.abs(want)), np.degrees(measured)
    assert np.allclose(measured, want, rtol=1e-5)  # the plant holds the rate exactly

    # MAVSDK's handshake as the vehicle took it: arm (400, p1 = 1) and OFFBOARD (176, p1 = 1,
    # p2 = 6) each ACCEPTED, after its first setpoint; then its 20 Hz stream, type_mask 128
    sysid = agent + 1
    gcs = [m for m in msgs if m.get_srcSystem() == 245]  # MAVSDK as a ground station
    sats = [m for m in gcs if m.get_type() == "SET_ATTITUDE_TARGET"]
    cmds = [m for m in gcs if m.get_type() == "COMMAND_LONG" and m.command in (400, 176)]
    assert [(m.command, m.param1) for m in cmds[:2]] == [(400, 1.0), (176, 1.0)]
    assert cmds[1].param2 == 6.0  # PX4 main mode OFFBOARD
    acks = {m.command: m.result for m in msgs
            if m.get_type() == "COMMAND_ACK" and m.get_srcSystem() == sysid}
    assert acks[400] == acks[176] == 0  # MAV_RESULT_ACCEPTED
    assert sats[0]._timestamp <= cmds[0]._timestamp
    assert {m.type_mask for m in sats} == {128}
    flown = [m for m in sats if (m.body_roll_rate, m.body_pitch_rate) != (0.0, 0.0)]
    assert np.allclose([(m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate) for m in flown],
                       want, rtol=1e-6)
    steps = np.diff([m._timestamp for m in flown])
    assert np.median(steps) == pytest.approx(0.05, abs=0.011)  # 20 Hz
    return first, last, sats[-1]._timestamp


def test_the_mavsdk_example_of_the_hil_page_flies_and_vanishes(tmp_path: Path) -> None:
    """docs/hil.md's commands as typed: MAVSDK arms agent 0, starts offboard, flies it at the
    commanded rate, and exits without Offboard.stop(); 1 s after the last setpoint the vehicle
    says offboard lost, shows Hold (armed) in its heartbeat and holds zero rates; agents 1 and
    2 fly on, on the fleet's own controllers."""
    (fleet_args, table), (_, out) = _run(_page_block(), tmp_path)
    assert "--then" in _page_block()[1] and "vanish" in _page_block()[1]
    rep = _example_report(out, 0)
    assert "agent 0: leaving without Offboard.stop()" in out, out
    # the page shows what it prints: the same lines (numbers aside), in the same order
    (shown,) = [b for b in re.findall(r"```text\n(.*?)```", (ROOT / "docs" / "hil.md").read_text(),
                                      re.S) if b.startswith("agent 0: system 1 on")]
    assert _example_report(shown, 0)["measured"] == list(RATES_DEG)

    def shape(text: str) -> list[str]:
        return [re.sub(r"[-+]?\d+(\.\d+)?", "N", ln) for ln in text.splitlines()
                if ln.startswith("agent 0: ")]

    assert shape(shown) == shape(out), (shown, out)
    run = tmp_path / fleet_args[fleet_args.index("--out") + 1]
    z = np.load(run / "trajectory.npz")
    s = json.loads((run / "summary.json").read_text())
    msgs = _tlog(run / "tlog" / "agent1.tlog")
    first, last, t_last = _check_flight(rep, z, 0, msgs)

    # what else MAVSDK asked on connect (docs/hil.md): EXTENDED_SYS_STATE at 1 Hz, DENIED (not
    # served); HOME_POSITION, UNSUPPORTED
    asked = {(m.command, m.param1) for m in msgs if m.get_type() == "COMMAND_LONG"}
    answered = {(m.command, m.result) for m in msgs if m.get_type() == "COMMAND_ACK"}
    assert (511, 245.0) in asked and (511, 2) in answered
    assert (512, 242.0) in asked and (512, 3) in answered

    # the offboard loss: COM_OF_LOSS_T = 1 s after the last setpoint (the vehicle checks each
    # 10 ms tick), said in a STATUSTEXT; Hold in every heartbeat after it, still armed
    lost = [m for m in msgs if m.get_type() == "STATUSTEXT" and "offboard lost" in m.text]
    assert lost and lost[0].text == "offboard lost > 1 s: Hold, zero rates"
    t_loss = lost[0]._timestamp
    assert 1.0 - 1e-6 <= t_loss - t_last <= 1.0 + 2 * H + 1e-6, (t_last, t_loss)
    beats = [(m._timestamp, m.custom_mode, m.base_mode) for m in msgs
             if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1]
    flying = [b for b in beats if first * H < b[0] < t_last]
    after = [b for b in beats if b[0] > t_loss]
    assert flying and all(b[1] == CUSTOM_MODE_OFFBOARD and b[2] & SAFETY_ARMED for b in flying)
    assert after and all(b[1] == CUSTOM_MODE_HOLD and b[2] & SAFETY_ARMED for b in after)
    # zero rates from the tick after the loss: agent 0 stands still to the end
    assert last == round(t_loss / H) - 1, (last, t_loss)
    q0 = z["q"][:, 0]
    assert len(q0) - 1 - (last + 1) >= 20, "the run ended before the hold could be seen"
    assert np.max(np.abs(q0[last + 1:] - q0[last + 1])) < 1e-15

    assert s["failed"] is False and s["external"] == [0] and s["mode"] == "realtime"
    v = {v["agent"]: v for st in s["workers_stats"] for v in st["vehicles"]}
    assert v[0]["external"] is True and v[0]["offboard_losses"] == 1 and v[0]["arms"] == 1
    assert v[0]["custom_mode"] == CUSTOM_MODE_HOLD == 50593792 and v[0]["armed"] is True
    assert v[0]["setpoints_rejected"] == 0 and v[0]["setpoints"] == len(
        [m for m in msgs if m.get_type() == "SET_ATTITUDE_TARGET"])
    # the fleet's own agents: armed in OFFBOARD all along, a setpoint every tick, flying their
    # sign law (at most the gain, 1 rad/s; at it while apart from their neighbours)
    for i in (1, 2):
        assert v[i]["external"] is False and v[i]["offboard_losses"] == 0
        assert v[i]["armed"] is True and v[i]["custom_mode"] == CUSTOM_MODE_OFFBOARD
        assert v[i]["setpoints"] >= 0.95 * s["steps"]
        speed = np.linalg.norm(z["omega"][:, i], axis=-1)
        assert speed.max() <= 1.0 + 1e-6 and np.mean(speed > 1.0 - 1e-6) > 0.3
    assert "external controllers: agents [0]" in table
    traj = np.degrees(_body_rate(q0[first], q0[last + 1], (last + 1 - first) * H))
    print(f"\nMAVSDK on the page's fleet: commanded {RATES_DEG} deg/s, measured by MAVSDK "
          f"{tuple(rep['measured'])}, from the trajectory {tuple(round(float(c), 4) for c in traj)};"
          f" arm() {rep['arm_s']:.3f} s, start() {rep['start_s']:.3f} s; offboard loss "
          f"{t_loss - t_last:.3f} s after the last setpoint")


def test_the_mavsdk_example_stops_offboard_and_disarms(tmp_path: Path) -> None:
    """``--then stop`` on agent 1 (between two fleet agents): Offboard.stop() takes the vehicle
    to Hold at once (MAVSDK's DO_SET_MODE 4/3), disarm follows, MAVSDK reads HOLD and disarmed;
    zero rates from then on and no offboard loss counted."""
    (_, _), (_, out) = _run([
        "fta-hil fleet --external 1 --mode realtime --duration 4 --no-plots --out run &",
        "python examples/offboard_mavsdk.py --agent 1"], tmp_path)
    rep = _example_report(out, 1)
    assert "agent 1: offboard stopped: flight mode HOLD, armed False" in out, out
    z = np.load(tmp_path / "run" / "trajectory.npz")
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    msgs = _tlog(tmp_path / "run" / "tlog" / "agent2.tlog")
    _, last, t_last = _check_flight(rep, z, 1, msgs)
    hold = [m for m in msgs if m.get_type() == "COMMAND_LONG" and m.command == 176
            and m.param2 == 4.0]
    assert hold and (hold[0].param1 % 128, hold[0].param3) == (1.0, 3.0)  # AUTO / LOITER
    disarm = [m for m in msgs if m.get_type() == "COMMAND_LONG" and m.command == 400
              and m.param1 == 0.0]
    assert disarm and disarm[0]._timestamp >= hold[0]._timestamp
    # the setpoints stopped with the stop, and the plant's rates went to zero on the tick the
    # vehicle took it (it polls its offboard link before the plant steps)
    assert t_last <= hold[0]._timestamp
    assert last == round(hold[0]._timestamp / H) - 1, (last, hold[0]._timestamp)
    q1 = z["q"][:, 1]
    assert np.max(np.abs(q1[last + 1:] - q1[last + 1])) < 1e-15
    assert not [m for m in msgs if m.get_type() == "STATUSTEXT" and "offboard lost" in m.text]
    v = {v["agent"]: v for st in s["workers_stats"] for v in st["vehicles"]}
    assert v[1]["offboard_losses"] == 0 and (v[1]["arms"], v[1]["disarms"]) == (1, 1)
    assert v[1]["armed"] is False and v[1]["custom_mode"] == CUSTOM_MODE_HOLD
    assert s["failed"] is False and s["external"] == [1]


def test_the_mavsdk_example_in_lockstep_is_told_to_use_real_time(tmp_path: Path) -> None:
    """Lockstep: MAVSDK flies the pre-flight handshake (arm, OFFBOARD: ACCEPTED), but stamps
    its setpoints with its own clock, so the barrier never gets tick 0's answer: the fleet
    stops after --external-timeout naming agent 0, and the example says to use real time."""
    off, gcs = free_fleet_ports(3)
    fleet = subprocess.Popen(
        [*FTA_HIL, "fleet", "--external", "0", "--duration", "0.5", "--external-timeout", "2",
         "--no-plots", "--out", "run", "--port-offset", str(off), "--gcs-port", str(gcs)],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True)
    ex = subprocess.Popen([sys.executable, str(EXAMPLE), "--agent", "0", "--port-offset",
                           str(off), "--fly", "0.5"], cwd=tmp_path, stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True, start_new_session=True)
    with reaped(fleet), reaped(ex):
        table = fleet.communicate(timeout=90)[0]
        out, err = ex.communicate(timeout=90)
    assert fleet.returncode != 0 and ex.returncode == 1, (table, out, err[-2000:])
    assert re.search(r"tick 0: the external controller of agent 0 \(sysid 1, offboard "
                     rf"127\.0\.0\.1:{14540 + off}\) sent no SET_ATTITUDE_TARGET stamped "
                     r"time_boot_ms = 0 within external_timeout = 2\.0 s", table), table
    assert "agent 0: arm() in" in out, out  # the handshake went through
    assert re.search(r"agent 0: the vehicle's time_boot_ms stayed at 0\.00 s for 0\.5 s: a "
                     r"lockstep fleet .* run the fleet with --mode realtime", err), err[-2000:]
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["failed"] is True and s["ticks_done"] == 0
    v = next(v for st in s["workers_stats"] for v in st["vehicles"] if v["agent"] == 0)
    assert v["armed"] is True and v["custom_mode"] == CUSTOM_MODE_OFFBOARD
    msgs = _tlog(tmp_path / "run" / "tlog" / "agent1.tlog")
    stamps = {m.time_boot_ms for m in msgs if m.get_type() == "SET_ATTITUDE_TARGET"}
    assert stamps and 0 not in stamps  # MAVSDK's own clock, never the sample's 0 ms

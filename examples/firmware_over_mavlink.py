#!/usr/bin/env python3
"""Agent i's firmware controller as a program outside the fleet, flown over MAVLink (pymavlink).

What a companion computer, or a board on the vehicle, would run against PX4 SITL: it listens
where PX4 SITL's offboard API sends (``udpin 127.0.0.1:14540+i``), reads the vehicle's own
ATTITUDE_QUATERNION and its neighbours' states (relayed by the vehicle as the neighbours' own
ATTITUDE_QUATERNION, each from that neighbour's system id), runs the fleet's own firmware step
and answers every sample with SET_ATTITUDE_TARGET (body rates) stamped with the sample's
``time_boot_ms``. First it flies PX4's handshake: zero-rate setpoints streaming, DO_SET_MODE
OFFBOARD, arm (:func:`px4_handshake`). Run the fleet with ``--external I`` and this with the same spec::

    fta-hil fleet --spec hil.toml --external 1 &
    python examples/firmware_over_mavlink.py --spec hil.toml --agent 1

Over a serial line (the fleet's ``--link serial``, as PX4 HITL's USB serial): ``--device
PATH[:BAUD]`` opens the controller's end of the agent's line (``OUT/tty/agentI``, or a real
device) with pymavlink instead of UDP; the rest is the same.

``--spec`` takes what the fleet runs: a TOML fleet spec, the JSON of ``fta-hil fleet
--write-spec``, or a run folder (its ``spec.json``). The controller is built exactly as the
fleet builds its own (same parameter table, neighbours and edge weights), so a lockstep run
equals the in-process reference bit for bit.

Lockstep (the spec's mode): sample ``k`` is stamped ``k h`` (ms); for each new stamp the
program waits for its own sample and every neighbour's relayed state of the same stamp, steps
once, and answers; a sample seen again (the fleet re-sends while it waits) gets the cached
answer, never a second step. Real time: it steps on each new own sample with the newest
neighbour states it has. It exits when the last tick is answered, when no sample came for
``--idle-exit`` seconds, or when its serial line closes (the fleet has ended).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from array import array
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")  # pymavlink's switch: MAVLink 2 frames, as PX4 sends

from pymavlink import mavutil

from firmware_model.so3lite import quat_to_rotvec
from fta_hil.cli.fleet import fleet_spec_from_file
from fta_hil.fleet.agent import build_controller
from fta_hil.fleet.spec import mavlink_address

MAV_COMP_ID_ONBOARD_COMPUTER = 191
#: SET_ATTITUDE_TARGET type_mask: body rates only (ignore thrust 64 and attitude 128)
BODY_RATES_ONLY = 64 | 128
MAV_CMD_DO_SET_MODE = 176
MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
PX4_MAIN_MODE_OFFBOARD = 6
MAV_RESULT_ACCEPTED = 0
#: a command not acknowledged within this (s) is sent again (MAVSDK: 0.5 s)
COMMAND_RETRY_S = 0.5


def px4_handshake(conn: mavutil.mavfile, sysid: int, own: dict[int, tuple[float, float, float, float]],
                  timeout: float) -> bool:
    """Put the vehicle in OFFBOARD and arm it, as a PX4 offboard program does (MAVSDK's
    ``Offboard.start()`` then ``Action.arm()``): stream zero-rate setpoints (PX4 takes OFFBOARD
    only while setpoints stream), DO_SET_MODE p1 = CUSTOM_MODE_ENABLED, p2 = 6 (OFFBOARD) until
    ACCEPTED, then COMPONENT_ARM_DISARM p1 = 1 until ACCEPTED. No placeholder setpoint goes out
    after the arm command: from then on every setpoint answers a sample. The vehicle's own
    samples seen meanwhile go into ``own``. False when not armed in OFFBOARD within ``timeout``."""
    deadline = time.monotonic() + timeout
    stamp: int | None = None  # the newest own sample's time_boot_ms
    in_offboard = False
    next_setpoint = next_request = 0.0
    while True:
        now = time.monotonic()
        if now > deadline:
            return False
        if stamp is not None and not in_offboard:
            if now >= next_setpoint:  # a zero-rate stream, 20 Hz (MAVSDK's rate)
                conn.mav.set_attitude_target_send(stamp, sysid, 1, BODY_RATES_ONLY,
                                                  [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0)
                next_setpoint = now + 0.05
            if now >= next_request:
                conn.mav.command_long_send(sysid, 1, MAV_CMD_DO_SET_MODE, 0,
                                           MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                           PX4_MAIN_MODE_OFFBOARD, 0, 0, 0, 0, 0)
                next_request = now + COMMAND_RETRY_S
        elif in_offboard and now >= next_request:
            conn.mav.command_long_send(sysid, 1, MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0,
                                       0, 0)
            next_request = now + COMMAND_RETRY_S
        msg = conn.recv_match(type=["ATTITUDE_QUATERNION", "COMMAND_ACK"], blocking=True,
                              timeout=0.02)
        if msg is None or msg.get_srcSystem() != sysid:
            continue  # (a neighbour's relayed state: none come before the vehicle is ready)
        if msg.get_type() == "ATTITUDE_QUATERNION":
            stamp = int(msg.time_boot_ms)
            own[stamp] = (msg.q1, msg.q2, msg.q3, msg.q4)
        elif msg.result == MAV_RESULT_ACCEPTED:
            if msg.command == MAV_CMD_DO_SET_MODE and not in_offboard:
                in_offboard = True
                next_request = 0.0  # arm now
            elif msg.command == MAV_CMD_COMPONENT_ARM_DISARM and in_offboard:
                return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--spec", type=Path, required=True,
                    help="the fleet spec: TOML, the JSON of --write-spec, or a run folder")
    ap.add_argument("--agent", type=int, required=True, help="0-based agent index")
    ap.add_argument("--device", metavar="PATH[:BAUD]",
                    help="fly over a serial line instead of UDP (the fleet's --link serial): "
                    "the controller's end, e.g. runs/ser/tty/agent1 or /dev/ttyUSB0:921600 "
                    "(default baud 921600); waited for until it exists")
    ap.add_argument("--idle-exit", type=float, default=5.0, metavar="S",
                    help="exit when no sample came for S seconds (after the first; default 5)")
    ap.add_argument("--first-sample-timeout", type=float, default=60.0, metavar="S",
                    help="give up when the vehicle is not armed in OFFBOARD within S seconds of "
                    "the start (default 60)")
    a = ap.parse_args(argv)

    spec = fleet_spec_from_file(a.spec)
    i = a.agent
    if not 0 <= i < spec.n:
        print(f"--agent = {i} is not allowed; allowed: 0 .. {spec.n - 1}", file=sys.stderr)
        return 2
    ctrl, _store, neighbours = build_controller(i, spec)  # exactly the fleet's controller
    sysid = mavlink_address(i)[0]
    agent_of = {mavlink_address(j)[0]: j for j in neighbours}  # relayed sysid -> neighbour
    h_ms = spec.dt * 1000.0
    last_tick = spec.steps - 1
    lockstep = spec.mode == "lockstep"
    port = spec.ports.vehicle(i).offboard_remote  # PX4 SITL: 14540 + i

    if a.device is None:
        where = f"udpin {port}"
        conn = mavutil.mavlink_connection(f"udpin:{port.host}:{port.port}", source_system=sysid,
                                          source_component=MAV_COMP_ID_ONBOARD_COMPUTER)
    else:
        from bridge.serial_line import DeviceSpec

        try:
            dev = DeviceSpec.parse(a.device, field="--device")
        except ValueError as e:
            print(e, file=sys.stderr)
            return 2
        where = f"serial {dev.path} at {dev.baud} baud"
        deadline = time.monotonic() + a.first_sample_timeout
        while not os.path.exists(dev.path):  # the fleet makes its lines as it starts
            if time.monotonic() > deadline:
                print(f"agent {i}: no serial device {dev.path} within {a.first_sample_timeout} s",
                      file=sys.stderr)
                return 3
            time.sleep(0.02)
        conn = mavutil.mavlink_connection(dev.path, baud=dev.baud, source_system=sysid,
                                          source_component=MAV_COMP_ID_ONBOARD_COMPUTER)
    own: dict[int, tuple[float, float, float, float]] = {}  # stamp -> own quaternion
    heard: dict[int, dict[int, tuple[float, float, float]]] = {}  # stamp -> {j: x_j}
    answers: dict[int, tuple[float, float, float]] = {}  # stamp -> the rates sent for it
    x = array("d", [0.0, 0.0, 0.0])
    answered = 0
    done = False

    if not px4_handshake(conn, sysid, own, a.first_sample_timeout):
        print(f"agent {i}: vehicle not armed in OFFBOARD via {where} within "
              f"{a.first_sample_timeout} s", file=sys.stderr)
        return 3
    if not lockstep:
        own.clear()  # real time: the next sample is the one to answer
    last_rx = time.monotonic()

    def answer(ms: int, rates: tuple[float, float, float]) -> None:
        conn.mav.set_attitude_target_send(ms, sysid, 1, BODY_RATES_ONLY, [1.0, 0.0, 0.0, 0.0],
                                          rates[0], rates[1], rates[2], 0.0)

    def step(ms: int) -> None:
        nonlocal answered, done
        k = round(ms / h_ms)  # the tick the sample belongs to
        q = own.pop(ms)
        ctrl.set_attitude(q[0], q[1], q[2], q[3])
        for j, xj in heard.pop(ms, {}).items():
            ctrl.table.update(j, xj[0], xj[1], xj[2], k)
        cmd = ctrl.step(k)
        rates = (cmd[0], cmd[1], cmd[2])
        answer(ms, rates)
        answers[ms] = rates
        answered += 1
        for old in [s for s in answers if s < ms - 10 * h_ms]:  # keep the last few answers
            del answers[old]
        for old in [s for s in heard if s < ms]:
            del heard[old]
        if lockstep and k >= last_tick:
            done = True

    while True:
        if time.monotonic() - last_rx > a.idle_exit:
            break
        try:
            msg = conn.recv_match(type="ATTITUDE_QUATERNION", blocking=True, timeout=0.2)
        except OSError as e:  # a serial line gone: the fleet removes its lines when it ends
            if lockstep and not done:  # (real time: the fleet's end is the program's)
                print(f"agent {i}: the link ({where}) closed before the last tick: {e}",
                      file=sys.stderr)
            break
        if done and (msg is None or msg.get_srcSystem() != sysid):  # linger for a lost answer
            if msg is None:
                break
            continue
        if msg is None:
            continue
        last_rx = time.monotonic()
        ms = int(msg.time_boot_ms)
        src = msg.get_srcSystem()
        if src == sysid:  # the vehicle's own sample
            if ms in answers:
                answer(ms, answers[ms])  # seen again: the same answer, no second step
                continue
            own[ms] = (msg.q1, msg.q2, msg.q3, msg.q4)
        elif src in agent_of and ms not in answers:  # a neighbour's state, relayed
            quat_to_rotvec(msg.q1, msg.q2, msg.q3, msg.q4, x, 0)  # as set_attitude's log
            if lockstep:
                heard.setdefault(ms, {})[agent_of[src]] = (x[0], x[1], x[2])
            else:  # real time: the newest state of each neighbour
                ctrl.table.update(agent_of[src], x[0], x[1], x[2], round(ms / h_ms))
            if ms not in own:
                continue
        else:
            continue
        if ms in own and (not lockstep or len(heard.get(ms, {})) == len(neighbours)):
            step(ms)
    conn.close()
    print(f"agent {i}: answered {answered} samples on {where} (sysid {sysid}, "
          f"neighbours {neighbours})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

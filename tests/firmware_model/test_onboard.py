"""The on-board program (``firmware_model.onboard``, ``ports``, ``main``): its handshake, intake
and answers against a scripted vehicle (frames packed by pymavlink), and the real thing: the
paper's Example 2 in lockstep with agents flown by ``micropython`` (and once CPython) processes
running ``firmware_model/main.py`` over UDP, equal to the in-process reference bit for bit.

Expected answers come from a twin :class:`Controller` fed what the frames carry (float32 through
pymavlink), never from the code under test. Randomness is seeded.
"""

from __future__ import annotations

import json
import math
import os
import random
import struct
import subprocess
from pathlib import Path
from typing import Any

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mav2

from firmware_model import mavlite as ml
from firmware_model.controller import Controller
from firmware_model.onboard import (
    ARM,
    COMMAND_RETRY_US,
    FLYING,
    REQUEST_OFFBOARD,
    WAIT_SAMPLE,
    Onboard,
    Ticks,
)
from firmware_model.params import ParamStore
from firmware_model.so3lite import quat_to_rotvec
from fta_hil.fleet import onboard as fo
from tests.helpers import ROOT, reaped

VEHICLE = 2  # agent 1's vehicle; its neighbours 0 and 2 fly as sysids 1 and 3
NBRS = [(0, 1.0, 1), (2, 0.5, 3)]
HOLD = (4 << 16) | (3 << 24)  # PX4 AUTO LOITER
OFFBOARD = 6 << 16
BASE = 1 | 4 | 8 | 16  # CUSTOM_MODE_ENABLED, AUTO, GUIDED, STABILIZE (as the vehicle sends)
ARMED = 128
PARAMS = {"FTA_BASE_HZ": 100.0, "FTA_DISC": 2}
MICROPYTHON = fo.micropython_binary()
_NEED_UPY = "micropython not installed (it is in the [test] extra)"
HEAP = "128k"  # 64k: MemoryError while importing (docs/firmware.md, "The on-board program")

_veh = mav2.MAVLink(None, srcSystem=VEHICLE, srcComponent=1)
_src = {s: mav2.MAVLink(None, srcSystem=s, srcComponent=1) for s in (1, 3, 9)}


class Wire:
    """The port: what the program writes, decoded by pymavlink."""

    def __init__(self) -> None:
        self.mav = mav2.MAVLink(None)
        self.mav.robust_parsing = True
        self.msgs: list[Any] = []

    def write(self, buf: bytearray, n: int) -> None:
        self.msgs += self.mav.parse_buffer(bytes(buf[:n])) or []

    def take(self) -> list[Any]:
        out, self.msgs = self.msgs, []
        return out


def _types(msgs: list[Any]) -> list[str]:
    return [m.get_type() if m.get_type() != "COMMAND_LONG" else f"COMMAND_LONG {m.command}"
            for m in msgs]


def heartbeat(custom_mode: int, base_mode: int) -> bytes:
    return bytes(_veh.heartbeat_encode(2, 12, base_mode, custom_mode, 4, 3).pack(_veh))


def own(ms: int, q: tuple[float, float, float, float]) -> bytes:
    return bytes(_veh.attitude_quaternion_encode(ms, *q, 0.01, 0.02, 0.03).pack(_veh))


def relayed(sysid: int, ms: int, q: tuple[float, float, float, float]) -> bytes:
    m = _src[sysid]
    return bytes(m.attitude_quaternion_encode(ms, *q, 0.0, 0.0, 0.0).pack(m))


def ack(command: int, result: int, sysid: int = VEHICLE) -> bytes:
    m = _veh if sysid == VEHICLE else _src[sysid]
    return bytes(m.command_ack_encode(command, result, 0, 0, VEHICLE, 191).pack(m))


def feed(ob: Onboard, data: bytes, now: int) -> None:
    buf = bytearray(600)  # a port's fixed buffer, longer than what it holds
    buf[:len(data)] = data
    ob.on_bytes(buf, len(data), now)


def _quat(a: float, axis: int) -> tuple[float, float, float, float]:
    q = [math.cos(a / 2), 0.0, 0.0, 0.0]
    q[1 + axis] = math.sin(a / 2)
    return (q[0], q[1], q[2], q[3])


def _f32(q: tuple[float, ...]) -> tuple[float, ...]:
    return struct.unpack(f"<{len(q)}f", struct.pack(f"<{len(q)}f", *q))


def _onboard(lockstep: bool = True, last_tick: int = 1000) -> tuple[Onboard, Wire]:
    w = Wire()
    return Onboard(1, VEHICLE, NBRS, ParamStore(PARAMS), 10.0, lockstep, last_tick, w), w


def _twin() -> Controller:
    c = Controller(1, ParamStore(PARAMS), capacity=2)
    for j, wt, _s in NBRS:
        c.add_neighbour(j, wt)
    return c


def _flying(lockstep: bool = True, last_tick: int = 1000) -> tuple[Onboard, Wire]:
    """An Onboard whose vehicle is armed in OFFBOARD from the start (FLYING at its first sample,
    stamp 0, which lockstep then waits on)."""
    ob, w = _onboard(lockstep, last_tick)
    feed(ob, heartbeat(OFFBOARD, BASE | ARMED) + own(0, _quat(0.1, 0)), 0)
    assert ob.state == FLYING
    ob.tick(0)
    assert _types(w.take()) == ["HEARTBEAT"]  # (the next one at 1 s)
    return ob, w


# ====================================================================== handshake
def test_the_handshake_streams_asks_for_offboard_then_arms_with_retries_on_the_clock() -> None:
    ob, w = _onboard()
    ob.tick(0)
    msgs = w.take()
    assert _types(msgs) == ["HEARTBEAT"] and ob.state == WAIT_SAMPLE
    assert (msgs[0].type, msgs[0].autopilot, msgs[0].get_srcSystem(),
            msgs[0].get_srcComponent()) == (18, 8, VEHICLE, 191)
    ob.tick(40_000)
    assert w.take() == []  # nothing heard from the vehicle: nothing but the 1 Hz HEARTBEAT
    feed(ob, heartbeat(HOLD, BASE) + own(120, _quat(0.2, 1)), 41_000)
    assert ob.state == REQUEST_OFFBOARD and ob.rx_heartbeat == 1
    ob.tick(42_000)  # a setpoint first (PX4 takes OFFBOARD only while they stream), then the ask
    msgs = w.take()
    assert _types(msgs) == ["SET_ATTITUDE_TARGET", "COMMAND_LONG 176"]
    sp, cmd = msgs
    assert (sp.time_boot_ms, sp.type_mask, sp.target_system, sp.target_component) == (120, 192, 2, 1)
    assert (sp.body_roll_rate, sp.body_pitch_rate, sp.body_yaw_rate) == (0.0, 0.0, 0.0)
    assert (cmd.param1, cmd.param2, cmd.target_system, cmd.target_component) == (1.0, 6.0, 2, 1)
    sent: list[tuple[int, str]] = []
    for t in range(52_000, 42_000 + COMMAND_RETRY_US + 1, 10_000):  # a 100 Hz loop for 0.5 s
        ob.tick(t)
        sent += [(t, s) for s in _types(w.take())]
    zero = [t for t, s in sent if s == "SET_ATTITUDE_TARGET"]
    assert zero == list(range(92_000, 542_001, 50_000))  # 20 Hz from the last one (42 ms)
    assert [t for t, s in sent if s == "COMMAND_LONG 176"] == [542_000]  # retried after 0.5 s
    assert ob.offboard_requests == 2 and ob.zero_setpoints == 11
    feed(ob, ack(176, 0, sysid=9), 550_000)  # not the vehicle's: ignored
    assert ob.state == REQUEST_OFFBOARD and ob.rx_other == 1
    feed(ob, ack(176, 0), 551_000)
    assert ob.state == ARM and ob.in_offboard
    ob.tick(552_000)
    msgs = w.take()
    assert _types(msgs) == ["COMMAND_LONG 400"] and msgs[0].param1 == 1.0
    sent = []
    for t in range(562_000, 552_000 + COMMAND_RETRY_US, 10_000):
        if t == 900_000:  # TEMPORARILY_REJECTED: counted, asked again on time
            feed(ob, ack(400, 1), t)
            assert ob.state == ARM and ob.acks_refused == 1
        ob.tick(t)
        sent += [(t, s) for s in _types(w.take())]
    assert sent == [(1_002_000, "HEARTBEAT")]  # 1 Hz; no placeholder setpoint after the arm
    ob.tick(1_052_000)
    assert _types(w.take()) == ["COMMAND_LONG 400"]  # the arm retry
    assert ob.arm_requests == 2 and ob.heartbeats_sent == 2
    feed(ob, ack(400, 0), 1_060_000)
    assert ob.state == FLYING and ob.flown and ob.acks_accepted == 2
    ob.tick(1_600_000)
    assert w.take() == []  # flying: only answers (none asked yet) and the heartbeat


def test_the_clock_wraps_like_a_boards_ticks() -> None:
    t = Ticks(1 << 30)
    near = (1 << 30) - 1000
    ob = Onboard(1, VEHICLE, NBRS, ParamStore(PARAMS), 10.0, True, 5, Wire(), clock=t)
    w = ob.port
    assert isinstance(w, Wire)
    feed(ob, heartbeat(HOLD, BASE) + own(0, _quat(0.2, 1)), near)
    ob.tick(near)
    assert _types(w.take()) == ["HEARTBEAT", "SET_ATTITUDE_TARGET", "COMMAND_LONG 176"]
    after = t.ticks_add(near, COMMAND_RETRY_US)  # wrapped past 0
    assert after < near
    ob.tick(t.ticks_add(after, -1))
    assert "COMMAND_LONG 176" not in _types(w.take())
    ob.tick(after)
    assert "COMMAND_LONG 176" in _types(w.take())


def test_recovery_after_the_vehicle_shows_hold_or_disarms() -> None:
    """Offboard loss -> Hold (the HEARTBEAT says so): ask for OFFBOARD again, then arm, as
    keep_ready does; samples keep being answered meanwhile (the stream PX4 wants)."""
    ob, w = _flying(lockstep=False)
    feed(ob, heartbeat(HOLD, BASE | ARMED), 10_000)
    assert ob.state == REQUEST_OFFBOARD and ob.recoveries == 1
    ob.tick(11_000)
    assert _types(w.take()) == ["COMMAND_LONG 176"]  # no zero stream: it has flown
    feed(ob, relayed(1, 20, _quat(0.3, 0)) + relayed(3, 20, _quat(0.1, 2)) + own(20, _quat(0.2, 1)),
         12_000)
    ob.tick(13_000)
    msgs = w.take()
    assert _types(msgs) == ["SET_ATTITUDE_TARGET"] and msgs[0].time_boot_ms == 20
    ob.tick(11_000 + COMMAND_RETRY_US)
    assert _types(w.take()) == ["COMMAND_LONG 176"]
    feed(ob, heartbeat(OFFBOARD, BASE | ARMED), 600_000)  # back (the ACK was lost)
    assert ob.state == FLYING and ob.recoveries == 1
    feed(ob, heartbeat(OFFBOARD, BASE), 700_000)  # disarmed: arm again
    assert ob.state == ARM and ob.recoveries == 2
    ob.tick(701_000)
    assert _types(w.take()) == ["COMMAND_LONG 400"]
    feed(ob, ack(400, 0), 702_000)
    assert ob.state == FLYING


# ====================================================================== answers
def _expect(states: list[tuple[int, tuple[float, ...], int]], q: tuple[float, ...], k: int,
            c: Controller | None = None) -> tuple[float, float, float]:
    """A twin's answer: the own quaternion and the neighbours' as float32 on the wire."""
    c = c or _twin()
    qq = _f32(q)
    c.set_attitude(*qq)
    x = [0.0, 0.0, 0.0]
    import array

    xa = array.array("d", x)
    for j, qj, tick in states:
        quat_to_rotvec(*_f32(qj), xa, 0)
        c.table.update(j, xa[0], xa[1], xa[2], tick)
    cmd = c.step(k)
    r = _f32((cmd[0], cmd[1], cmd[2]))
    return (r[0], r[1], r[2])


def _rates(m: Any) -> tuple[float, float, float]:
    return (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate)


def test_lockstep_steps_once_per_stamp_and_re_answers_from_the_cache() -> None:
    ob, w = _flying(lockstep=True, last_tick=2)
    twin = _twin()
    q0, a0, b0 = _quat(0.1, 0), _quat(0.9, 1), _quat(-0.5, 2)
    feed(ob, relayed(1, 0, a0), 1000)
    assert w.take() == []  # stamp 0: still waiting for neighbour 2
    feed(ob, relayed(3, 0, b0), 2000)
    msgs = w.take()
    assert _types(msgs) == ["SET_ATTITUDE_TARGET"] and msgs[0].time_boot_ms == 0
    assert _rates(msgs[0]) == _expect([(0, a0, 0), (2, b0, 0)], q0, 0, twin)
    assert _rates(msgs[0]) != (0.0, 0.0, 0.0)
    feed(ob, own(0, q0) + relayed(1, 0, a0), 3000)  # re-sent while the fleet waited
    again = w.take()
    assert _types(again) == ["SET_ATTITUDE_TARGET"] and _rates(again[0]) == _rates(msgs[0])
    assert (ob.stepped, ob.resent, ob.rx_stale) == (1, 1, 1)
    q1, a1, b1 = _quat(0.12, 0), _quat(0.8, 1), _quat(-0.4, 2)
    feed(ob, relayed(3, 10, b1) + relayed(1, 10, a1), 4000)  # neighbours first this time
    assert w.take() == []
    feed(ob, own(10, q1), 5000)
    msgs = w.take()
    assert msgs[0].time_boot_ms == 10
    assert _rates(msgs[0]) == _expect([(0, a1, 1), (2, b1, 1)], q1, 1, twin)
    assert not ob.done
    feed(ob, own(20, q1) + relayed(1, 20, a1) + relayed(3, 20, b1), 6000)
    assert ob.done and ob.stepped == 3 and ob.answered == 3  # tick 2 = last_tick
    feed(ob, relayed(9, 20, a1), 7000)
    assert ob.rx_foreign == 1


def test_real_time_steps_on_the_newest_sample_with_the_newest_states() -> None:
    ob, w = _flying(lockstep=False)
    twin = _twin()
    q1, q2 = _quat(0.2, 0), _quat(0.25, 0)
    a1, a2, b2 = _quat(0.5, 1), _quat(0.6, 1), _quat(-0.3, 2)
    feed(ob, relayed(1, 10, a1) + own(10, q1) + relayed(1, 20, a2) + relayed(3, 20, b2)
         + own(20, q2), 1000)
    assert w.take() == []  # the step runs at the tick, on the newest sample
    ob.tick(2000)
    msgs = w.take()
    assert _types(msgs) == ["SET_ATTITUDE_TARGET"] and msgs[0].time_boot_ms == 20
    assert _rates(msgs[0]) == _expect([(0, a1, 1), (0, a2, 2), (2, b2, 2)], q2, 2, twin)
    assert (ob.stepped, ob.superseded) == (1, 1)
    ob.tick(3000)
    assert w.take() == []  # no new sample: no step


def test_garbage_between_frames_is_skipped_counted_and_the_answers_are_the_same() -> None:
    rng = random.Random(14)
    ticks = 6
    frames = []
    for k in range(ticks):
        frames.append(own(10 * k, _quat(0.1 + 0.01 * k, 0)) + relayed(1, 10 * k, _quat(0.7, 1))
                      + relayed(3, 10 * k, _quat(-0.2, 2)))
    clean, w0 = _flying(lockstep=True)
    for f in frames:
        feed(clean, f, 0)
    want = [(m.time_boot_ms, _rates(m)) for m in w0.take()]
    assert [ms for ms, _ in want] == [10 * k for k in range(ticks)]
    dirty, w1 = _flying(lockstep=True)
    garbage = 0
    stream = bytearray()
    for f in frames:
        junk = bytes(rng.choice([b for b in range(256) if b not in (0xFD, 0xFE)])
                     for _ in range(rng.randint(1, 40)))
        garbage += len(junk)
        stream += junk + f
    bad = bytearray(own(0, _quat(0.1, 0)))  # and a corrupt copy of a frame: CRC rejected
    bad[20] ^= 0x55
    stream += bad + heartbeat(OFFBOARD, BASE | ARMED)  # (a frame after it: all decided)
    i = 0
    while i < len(stream):  # any chunking
        n = rng.randint(1, 90)
        feed(dirty, bytes(stream[i:i + n]), 0)
        i += n
    got = [(m.time_boot_ms, _rates(m)) for m in w1.take()]
    assert got == want
    p = dirty.parser
    assert p.crc_errors == 1
    assert p.skipped_bytes == garbage + len(bad) and p.pending == 0  # the bad frame scanned through
    assert dirty.rx_heartbeat == 2 and dirty.state == FLYING
    assert p.fed == p.frame_bytes + p.skipped_bytes + p.pending


# ====================================================================== the real thing
def _spec(**kw: Any) -> Any:
    from tests.fta_hil.fleet.test_external import _spec as spec

    return spec(**kw)


def _fly(tmp_path: Path, external: list[int], how: dict[int, tuple[str, str]]
         ) -> tuple[Any, Any, dict[int, dict[str, Any]], list[str]]:
    """Run Example 2 in lockstep with ``external`` agents flown by main.py processes (``how``:
    agent -> (interpreter, UDP peer mode)); return the spec, the result, the stats, outputs."""
    from fta_hil.fleet.launch import run_fleet

    spec = _spec(duration=0.2, external=external)
    procs = []
    for i in external:
        interp, peer = how[i]
        cfg = tmp_path / f"agent{i}.json"
        fo.write_config(spec, i, fo.udp_link(spec, i, peer), cfg, stats=tmp_path / f"stats{i}.json",
                        idle_exit_s=20.0, start_timeout_s=30.0)
        argv = fo.command(cfg, heap=HEAP) if interp == "micropython" else fo.cpython_command(cfg)
        procs.append(subprocess.Popen(argv, env=fo.command_env(), cwd=tmp_path,
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                      start_new_session=True))
    try:
        res = run_fleet(spec, tmp_path / "run")
        outs = [p.communicate(timeout=60)[0] for p in procs]
    finally:
        for p in procs:
            with reaped(p):
                pass
    assert [p.returncode for p in procs] == [0] * len(procs), outs
    stats = {i: fo.read_stats(tmp_path / f"stats{i}.json") for i in external}
    return spec, res, stats, outs


def _check(spec: Any, res: Any, stats: dict[int, dict[str, Any]], outs: list[str]) -> None:
    import numpy as np

    from fta_hil.fleet.launch import reference_for

    assert res.equal_to_reference is True and res.max_diff_to_reference == 0.0
    assert np.array_equal(res.q, reference_for(spec))
    nbrs = {0: 1, 1: 2, 2: 1}  # Example 2: a line
    for (i, s), out in zip(stats.items(), outs, strict=True):
        assert f"agent {i}: answered {spec.steps} samples, state FLYING, exit 0" in out, out
        ob = s["onboard"]
        assert s["error"] is None and s["code"] == 0
        assert ob["done"] and ob["stepped"] == ob["answered"] == spec.steps
        assert ob["recoveries"] == 0 and ob["offboard_requests"] >= 1 and ob["arm_requests"] >= 1
        assert ob["controller"]["runs"] == spec.steps and ob["controller"]["faults"] == 0
        rx = ob["rx"]
        assert rx["own_attitude"] >= spec.steps and rx["acks_accepted"] >= 2
        assert rx["neighbour_attitude"] >= nbrs[i] * spec.steps
        p = ob["parser"]
        assert p["skipped_bytes"] == 0 and p["crc_errors"] == 0 and p["pending"] == 0
        # every frame out is a heartbeat, a zero setpoint, a request or an answer
        assert ob["frames_out"] == (ob["heartbeats_sent"] + ob["zero_setpoints"] + ob["offboard_requests"]
                                    + ob["arm_requests"] + ob["answered"] + ob["resent"])
        h = s["heap"]
        if s["interpreter"] == "micropython":
            assert h["available"] and 0 < h["high_water"] < h["size"]
            assert h["collections"] >= 1 and h["pause_max_us"] > 0
            # collected in idle time only (gc_margin 32 kB above the ~10 kB a step allocates)
            assert h["auto_collections"] == 0, h
        else:
            assert h["available"] is False and s["interpreter"] == "cpython"


@pytest.mark.skipif(MICROPYTHON is None, reason=_NEED_UPY)
def test_micropython_on_board_programs_fly_example_2_bit_for_bit(tmp_path: Path) -> None:
    """Agents 0 and 2 are ``micropython -X heapsize=128k firmware_model/main.py`` processes
    (UDP: one answering the last sender, one connected to the first)."""
    spec, res, stats, outs = _fly(tmp_path, [0, 2], {0: ("micropython", "last"),
                                                     2: ("micropython", "first")})
    _check(spec, res, stats, outs)
    for i, s in stats.items():
        h = s["heap"]
        print(f"agent {i}: heap {h['size']} B, high-water {h['high_water']} B, "
              f"{h['collections']} + {h['auto_collections']} auto collections, "
              f"longest pause {h['pause_max_us']} us, {h['allocated_per_step']:.0f} B/step, "
              f"busy {s['loop']['busy_per_step_us']:.0f} us/step")


def test_the_same_program_under_cpython_flies_an_agent_bit_for_bit(tmp_path: Path) -> None:
    spec, res, stats, outs = _fly(tmp_path, [1], {1: ("cpython", "last")})
    _check(spec, res, stats, outs)


def test_the_config_carries_the_fleets_controller_exactly(tmp_path: Path) -> None:
    from fta_hil.fleet.agent import build_controller

    spec = _spec(duration=0.2, external=[1])
    cfg = fo.write_config(spec, 1, {"kind": "serial", "device": "/dev/null", "baud": 0},
                          tmp_path / "c.json", stats=None)
    assert json.loads((tmp_path / "c.json").read_text()) == cfg
    hexf = lambda s: struct.unpack("<d", bytes.fromhex(s))[0]  # noqa: E731
    _c, store, nbrs = build_controller(1, spec)
    assert [row[0] for row in cfg["neighbours"]] == nbrs == [0, 2]
    assert [row[2] for row in cfg["neighbours"]] == [1, 3]
    assert [hexf(v) for _n, v in cfg["params"]] == list(store.values)
    assert hexf(cfg["h_ms"]) == spec.dt * 1000.0 and cfg["last_tick"] == spec.steps - 1
    assert cfg["lockstep"] is True and cfg["sysid"] == 2 and cfg["compid"] == 191
    argv = fo.command(tmp_path / "c.json", binary=Path("/x/micropython"))
    assert argv == ["/x/micropython", "-X", "heapsize=128k", str(ROOT / "firmware_model" / "main.py"),
                    str(tmp_path / "c.json")]
    assert fo.command_env({})["MICROPYPATH"] == f"{ROOT}:.frozen"


# ====================================================================== allocation per tick
_ALLOC = r'''
import sys, gc, time, json
from firmware_model.onboard import Onboard
from firmware_model.params import ParamStore


class Port:
    def __init__(self):
        self.n = 0

    def write(self, buf, n):
        self.n += 1


fh = open(sys.argv[1])
fr = json.loads(fh.read())
fh.close()
frames = [bytes.fromhex(h) for h in fr["frames"]]
hb = bytes.fromhex(fr["hb"])
N = len(frames) // 3
st = ParamStore()
st.set("FTA_BASE_HZ", 100.0)
st.set("FTA_DISC", 2.0)
buf = bytearray(512)


def make():
    ob = Onboard(1, 2, [(0, 1.0, 1), (2, 0.5, 3)], st, 10.0, True, 10 ** 6, Port())
    buf[0:len(hb)] = hb
    ob.on_bytes(buf, len(hb), 0)
    return ob


def run(ob, k0, k1):
    now = 0
    for k in range(k0, k1):
        for f in range(3):
            d = frames[3 * k + f]
            n = len(d)
            buf[0:n] = d
            ob.on_bytes(buf, n, now)
        now += 10000
        ob.tick(now)


def null(ob, k0, k1):
    now = 0
    for k in range(k0, k1):
        for f in range(3):
            d = frames[3 * k + f]
            n = len(d)
            buf[0:n] = d
        now += 10000


ob = make()
run(ob, 0, 20)
null(ob, 0, 20)
M = 30
gc.collect()
gc.disable()
a0 = gc.mem_alloc()
null(ob, 20, 20 + M)
a1 = gc.mem_alloc()
run(ob, 20, 20 + M)
a2 = gc.mem_alloc()
gc.enable()
ob2 = make()
t0 = time.ticks_us()
run(ob2, 0, N)
dt = time.ticks_diff(time.ticks_us(), t0)
print(json.dumps({"bytes_per_tick": (a2 - a1 - (a1 - a0)) / M, "us_per_tick": dt / N,
                  "stepped": ob.stepped, "stepped2": ob2.stepped, "ticks": N}))
'''


@pytest.mark.skipif(MICROPYTHON is None, reason=_NEED_UPY)
def test_micropython_allocation_and_cost_per_steady_state_tick(tmp_path: Path) -> None:
    """One lockstep tick of agent 1 (2 neighbours, implicit step): its own sample and two
    relayed states decoded, the step, the answer encoded. Under micropython, gc.mem_alloc with
    the collector off, the harness's own allocation subtracted."""
    fr = []
    for k in range(120):
        a = 0.3 + 0.001 * k
        fr += [own(10 * k, _quat(a, 0)).hex(), relayed(1, 10 * k, _quat(a / 2, 1)).hex(),
               relayed(3, 10 * k, _quat(a / 3, 2)).hex()]
    (tmp_path / "frames.json").write_text(json.dumps(
        {"frames": fr, "hb": heartbeat(OFFBOARD, BASE | ARMED).hex()}))
    (tmp_path / "alloc.py").write_text(_ALLOC)
    r = subprocess.run([str(MICROPYTHON), "-X", "heapsize=1m", str(tmp_path / "alloc.py"),
                        str(tmp_path / "frames.json")], capture_output=True, text=True,
                       timeout=120, check=False, cwd=tmp_path, env=fo.command_env())
    assert r.returncode == 0, (r.stdout + r.stderr)[-2000:]
    out = json.loads(r.stdout)
    print(f"micropython on-board tick: {out['bytes_per_tick']:.0f} B, {out['us_per_tick']:.0f} us")
    assert out["stepped"] == 50 and out["stepped2"] == out["ticks"] == 120
    # Measured (unix port, 64-bit): about 7.2 kB per tick, all boxed floats (the controller's
    # implicit step about 5.5 kB of them, the three ATTITUDE_QUATERNION decodes 3 x 320 B), none
    # retained; about 450 us per tick on this machine
    assert 0 < out["bytes_per_tick"] <= 8192, out
    assert ml.RX_CAPACITY == 512  # the main loop's read buffer and the parser's


# ====================================================================== a serial link (a pty)
class _PtyVehicle:
    """A scripted PX4 on the master side of a pty: reads what the program writes (pymavlink)."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        os.set_blocking(self.master, False)
        self.mav = mav2.MAVLink(None)
        self.mav.robust_parsing = True

    def send(self, data: bytes) -> None:
        os.write(self.master, data)

    def wait_for(self, pred: Any, timeout: float = 20.0, poke: bytes = b"") -> Any:
        """Read frames until ``pred(msg)``; ``poke`` is sent every 0.1 s meanwhile (the fleet
        re-sends what it waits on)."""
        import select
        import time

        deadline = time.monotonic() + timeout
        nxt = 0.0
        while True:
            now = time.monotonic()
            assert now < deadline, "timed out waiting for the program"
            if poke and now >= nxt:
                self.send(poke)
                nxt = now + 0.1
            r, _, _ = select.select([self.master], [], [], 0.02)
            if not r:
                continue
            try:
                data = os.read(self.master, 4096)
            except BlockingIOError:
                continue
            for m in self.mav.parse_buffer(data) or []:
                if pred(m):
                    return m

    def close(self) -> None:
        os.close(self.master)
        os.close(self.slave)


@pytest.mark.parametrize("interp", ["micropython", "cpython"])
def test_main_flies_a_serial_link_on_a_pty(interp: str, tmp_path: Path) -> None:
    """TtyPort (raw mode, select.poll) under both interpreters: PX4's handshake, then five
    lockstep ticks, each answered with the fleet controller's command bit for bit (float32)."""
    if interp == "micropython" and MICROPYTHON is None:
        pytest.skip(_NEED_UPY)
    import array

    from fta_hil.fleet.agent import build_controller

    spec = _spec(duration=0.05, external=[1])  # 5 ticks
    veh = _PtyVehicle()
    cfg = tmp_path / "serial.json"
    fo.write_config(spec, 1, {"kind": "serial", "device": os.ttyname(veh.slave), "baud": 0}, cfg,
                    stats=tmp_path / "stats.json", idle_exit_s=10.0, start_timeout_s=20.0)
    argv = fo.command(cfg, heap=HEAP) if interp == "micropython" else fo.cpython_command(cfg)
    p = subprocess.Popen(argv, env=fo.command_env(), cwd=tmp_path, stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True, start_new_session=True)
    twin, _store, nbrs = build_controller(1, spec)
    assert nbrs == [0, 2]
    try:
        with reaped(p):
            # its first HEARTBEAT: the pty is raw by then (bytes before are cooked, garbage)
            veh.wait_for(lambda m: m.get_type() == "HEARTBEAT")
            hold = heartbeat(HOLD, BASE) + own(0, _quat(0.4, 0))
            m = veh.wait_for(lambda m: m.get_type() == "COMMAND_LONG", poke=hold)
            assert m.command == 176
            veh.send(ack(176, 0))
            m = veh.wait_for(lambda m: m.get_type() == "COMMAND_LONG" and m.command == 400)
            veh.send(ack(400, 0) + heartbeat(OFFBOARD, BASE | ARMED))
            xa = array.array("d", [0.0, 0.0, 0.0])
            for k in range(spec.steps):
                ms = 10 * k
                q, a, b = _quat(0.4 - 0.01 * k, 0), _quat(-0.3, 1), _quat(0.2 + 0.01 * k, 2)
                tick = own(ms, q) + relayed(1, ms, a) + relayed(3, ms, b)
                m = veh.wait_for(lambda m, ms=ms: m.get_type() == "SET_ATTITUDE_TARGET"
                                 and m.time_boot_ms == ms, poke=tick)
                twin.set_attitude(*_f32(q))
                for j, qj in ((0, a), (2, b)):
                    quat_to_rotvec(*_f32(qj), xa, 0)
                    twin.table.update(j, xa[0], xa[1], xa[2], k)
                cmd = twin.step(k)
                assert _rates(m) == _f32((cmd[0], cmd[1], cmd[2])), k
            out = p.communicate(timeout=30)[0]
    finally:
        veh.close()
    assert p.returncode == 0, out
    s = fo.read_stats(tmp_path / "stats.json")
    ob = s["onboard"]
    assert s["error"] is None and ob["done"] and ob["stepped"] == spec.steps
    assert ob["parser"]["skipped_bytes"] == 0 and ob["rx"]["acks_accepted"] == 2
    assert s["interpreter"] == interp


@pytest.mark.skipif(MICROPYTHON is None, reason=_NEED_UPY)
def test_micropython_on_board_program_flies_real_time(tmp_path: Path) -> None:
    """Real time: nothing waits for the program; once it has armed its vehicle in OFFBOARD it
    answers the newest sample each period, and agent 1 flies on its rates."""
    import numpy as np

    from fta_hil.fleet.launch import run_fleet

    spec = _spec(mode="realtime", external=[1], duration=1.0)
    cfg = tmp_path / "rt.json"
    fo.write_config(spec, 1, fo.udp_link(spec, 1, "first"), cfg, stats=tmp_path / "stats.json",
                    idle_exit_s=0.5, start_timeout_s=30.0)
    p = subprocess.Popen(fo.command(cfg, heap=HEAP), env=fo.command_env(), cwd=tmp_path,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         start_new_session=True)
    with reaped(p):
        res = run_fleet(spec, tmp_path / "run")
        out = p.communicate(timeout=60)[0]
    assert p.returncode == 0, out
    s = fo.read_stats(tmp_path / "stats.json")
    ob = s["onboard"]
    assert s["error"] is None and ob["flown"] and ob["state"] == "FLYING"
    assert ob["stepped"] == ob["answered"] > 0.3 * spec.steps, ob
    assert ob["rx"]["neighbour_attitude"] >= ob["stepped"]  # relayed before each sample
    assert s["heap"]["high_water"] < s["heap"]["size"]
    v = next(v for st in res.summary["workers_stats"] for v in st["vehicles"] if v["agent"] == 1)
    assert v["external"] is True and v["setpoints"] > 0.3 * spec.steps
    moving = np.linalg.norm(res.omega[:, 1], axis=-1) > 0.5  # the sign law: |omega| = 1 rad/s
    assert moving.sum() > 0.3 * spec.steps
    print(f"real time: {ob['stepped']} of {spec.steps} samples answered, "
          f"{ob['superseded']} superseded, {s['loop']['overruns']} overruns")

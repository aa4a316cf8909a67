"""The on-board program minus its I/O: what a board (or a companion computer) runs around the
controller, over a MAVLink byte stream to its vehicle (PX4's offboard API).

:class:`Onboard` owns the controller (built from plain values, as
``fta_hil.fleet.agent.build_controller`` builds the fleet's own), a :class:`mavlite.Parser` and a
:class:`mavlite.Writer`; the caller hands it bytes and a clock (``on_bytes``, ``tick``) and it
writes frames through ``port.write(buf, n)``. The reference behaviour is
``examples/firmware_over_mavlink.py`` (pymavlink, CPython): the same answers, bit for bit.

PX4's handshake, a state machine driven by an integer microsecond clock (``ticks_us``; wrapping
arithmetic through the clock's ``ticks_diff``/``ticks_add``)::

    WAIT_SAMPLE -> REQUEST_OFFBOARD -> ARM -> FLYING

* WAIT_SAMPLE: nothing heard from the vehicle yet (only the 1 Hz HEARTBEAT goes out);
* REQUEST_OFFBOARD: zero-rate SET_ATTITUDE_TARGET streaming at 20 Hz, stamped with the newest
  own sample's ``time_boot_ms`` (PX4 takes OFFBOARD only while setpoints stream), and
  DO_SET_MODE OFFBOARD every 0.5 s until ACCEPTED (or a HEARTBEAT shows OFFBOARD);
* ARM: COMPONENT_ARM_DISARM 1 every 0.5 s until ACCEPTED (or a HEARTBEAT shows armed); no
  placeholder setpoint goes out from here on (lockstep: a zero setpoint would be taken as the
  answer to the sample the vehicle waits on);
* FLYING: every sample is answered (below).

Recovery: the vehicle's HEARTBEAT (sysid = the vehicle's, component 1) carries its state
(``custom_mode`` main mode 6 with CUSTOM_MODE_ENABLED = OFFBOARD; ``base_mode`` bit 128 =
armed). When it shows the vehicle left OFFBOARD (PX4's offboard loss -> Hold) or disarmed, the
program asks again for what is missing (OFFBOARD, then arming, every 0.5 s), as PX4 offboard
programs and ``OffboardLink.keep_ready`` do, and keeps answering samples meanwhile (the answers
are the setpoint stream PX4 wants); counted in ``recoveries``.

Answers. Lockstep: for each new stamp the program waits for its own ATTITUDE_QUATERNION and
every neighbour's relayed one of the same stamp (each from that neighbour's sysid, turned into
``x_j`` by ``quat_to_rotvec``), steps once with ``k = round(ms / h_ms)`` and answers
SET_ATTITUDE_TARGET stamped ``ms``; a sample seen again gets the cached answer (``resent``),
never a second step. Intake slots are fixed: one stamp and one ``x`` per neighbour, the own
stamp and quaternion, a ring of the last :data:`ANSWER_RING` answers. Real time: each
neighbour state goes into the controller's table at once (the newest wins) and the step runs
on the newest own sample not answered yet, at the next :meth:`Onboard.tick` (``superseded``
counts the samples a newer one replaced before the step).

Portable: imports only ``array`` and firmware modules; no module-level state. Allocation: none
of its own per frame or step beyond the boxed floats MicroPython makes for float arithmetic and
array reads (measured in docs/firmware.md).
"""

import array

from . import mavlite as ml
from .controller import Controller
from .so3lite import quat_to_rotvec

# handshake states
WAIT_SAMPLE = 0
REQUEST_OFFBOARD = 1
ARM = 2
FLYING = 3
STATE_NAMES = ("WAIT_SAMPLE", "REQUEST_OFFBOARD", "ARM", "FLYING")

#: a command not acknowledged within this is sent again (MAVSDK: 0.5 s), us
COMMAND_RETRY_US = 500000
#: the zero-rate stream's period during the handshake (20 Hz, MAVSDK's rate), us
STREAM_US = 50000
#: the companion computer's HEARTBEAT period (1 Hz), us
HEARTBEAT_US = 1000000
#: answers kept for re-sending (a sample seen again)
ANSWER_RING = 8

_SAFETY_ARMED = 128  # HEARTBEAT base_mode: MAV_MODE_FLAG_SAFETY_ARMED
_CUSTOM_ENABLED = 1  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
_MAIN_MODE_MASK = 0x00FF0000
_CUSTOM_MODE_OFFBOARD = 0x00060000  # PX4: main mode 6 << 16
_AUTOPILOT = 1  # MAV_COMP_ID_AUTOPILOT1

#: the portable clock's period (MicroPython boards: 2**30; the unix port: 2**62)
TICKS_PERIOD = 1 << 30


class Ticks:
    """Wrapping tick arithmetic with period :data:`TICKS_PERIOD`, as MicroPython's ``time``
    (``ticks_diff``, ``ticks_add``); for the tests and any shell without those."""

    def __init__(self, period: int = TICKS_PERIOD) -> None:
        self.period = period
        self._mask = period - 1
        self._half = period >> 1

    def ticks_diff(self, a: int, b: int) -> int:
        """``a - b`` in ticks, in ``[-period/2, period/2)``."""
        return ((a - b + self._half) & self._mask) - self._half

    def ticks_add(self, t: int, d: int) -> int:
        return (t + d) & self._mask


class Onboard:
    """Agent ``agent``'s on-board program (see the module's docstring).

    ``sysid``: the vehicle's system id (its own samples and HEARTBEAT come from it; the
    answers and commands go to it, component 1); ``neighbours``: ``(j, weight, sysid_j)`` as
    the fleet builds them; ``params``: a :class:`params.ParamStore`; ``h_ms``: the base tick in
    ms (a sample stamped ``ms`` belongs to tick ``round(ms / h_ms)``); ``lockstep``: the
    spec's mode; ``last_tick``: lockstep ends when it is answered (:attr:`done`); ``port``:
    anything with ``write(buf, n)``; ``clock``: anything with ``ticks_diff`` and ``ticks_add``
    (MicroPython's ``time``; default :class:`Ticks`)."""

    def __init__(self, agent: int, sysid: int, neighbours: "list[tuple[int, float, int]]",
                 params: object, h_ms: float, lockstep: bool, last_tick: int, port: object,
                 compid: int = ml.MAV_COMP_ID_ONBOARD_COMPUTER, clock: object = None,
                 rx_capacity: int = ml.RX_CAPACITY) -> None:
        if not (h_ms > 0.0):
            raise ValueError("h_ms = " + repr(h_ms) + "; allowed: a number > 0 (ms)")
        n = len(neighbours)
        self.agent = agent
        self.sysid = sysid
        self.compid = compid
        self.h_ms = float(h_ms)
        self.lockstep = bool(lockstep)
        self.last_tick = last_tick
        self.port = port
        ck = clock if clock is not None else Ticks()
        self._diff = ck.ticks_diff  # type: ignore[attr-defined]
        self._add = ck.ticks_add  # type: ignore[attr-defined]
        self.ctrl = Controller(agent, params, capacity=max(1, n))  # type: ignore[arg-type]
        self.parser = ml.Parser(rx_capacity)
        self.writer = ml.Writer(sysid, compid)
        # neighbours: row r <-> agent j, its sysid; sysid -> row by a 256-entry table
        self.n = n
        self._row = array.array("h", [-1] * 256)
        self._nb_agent = array.array("h", [0] * max(1, n))
        for r in range(n):
            j, w, s = neighbours[r]
            if not 1 <= s <= 255 or s == sysid or self._row[s] >= 0:
                raise ValueError("neighbour " + repr(j) + " sysid = " + repr(s)
                                 + "; allowed: distinct integers in [1, 255], not the vehicle's")
            self.ctrl.add_neighbour(j, w)
            self._row[s] = r
            self._nb_agent[r] = j
        # lockstep intake: per neighbour the stamp and x of its newest relayed state
        self._nb_ms = array.array("l", [-1] * max(1, n))
        self._nb_x = array.array("d", [0.0] * (3 * max(1, n)))
        self._own_ms = -1  # own sample waiting for its step (-1: none)
        self._own_q = array.array("d", [1.0, 0.0, 0.0, 0.0])
        self.newest_ms = -1  # the newest own sample's stamp
        # answers, for re-sending: a ring of stamps and rates
        self._ans_ms = array.array("l", [-1] * ANSWER_RING)
        self._ans = array.array("d", [0.0] * (3 * ANSWER_RING))
        self._ans_i = 0
        # the vehicle's state as its HEARTBEAT and the ACKs of our requests say
        self.armed = False
        self.in_offboard = False
        self.state = WAIT_SAMPLE
        self.flown = False  # FLYING reached once (from then on samples are answered)
        self.done = False  # lockstep: the last tick answered
        self._started = False
        self._next_hb = 0
        self._next_req = 0
        self._last_sp = 0
        self._sp_sent = False
        # counters
        self.stepped = 0  # steps run (one per answered stamp)
        self.answered = 0  # SET_ATTITUDE_TARGET answering a sample (first time)
        self.resent = 0  # cached answers re-sent for a sample seen again
        self.superseded = 0  # real time: own samples replaced by a newer one before a step
        self.zero_setpoints = 0  # the handshake's zero-rate stream
        self.offboard_requests = 0
        self.arm_requests = 0
        self.heartbeats_sent = 0
        self.recoveries = 0  # FLYING left because the vehicle left OFFBOARD or disarmed
        self.rx_own = 0  # ATTITUDE_QUATERNION from the vehicle
        self.rx_neighbour = 0  # ... relayed from a neighbour's sysid
        self.rx_foreign = 0  # ... from any other sysid (ignored)
        self.rx_stale = 0  # a neighbour's state for a stamp already answered (ignored)
        self.rx_heartbeat = 0  # the vehicle autopilot's HEARTBEAT
        self.rx_ack = 0  # COMMAND_ACK from the vehicle's autopilot to us
        self.acks_accepted = 0
        self.acks_refused = 0
        self.rx_other = 0  # decoded frames not for us (other sysids or components)

    # ------------------------------------------------------------------ input
    def on_bytes(self, buf: "bytes | bytearray", n: int, now: int) -> None:
        """Take ``buf[:n]`` (any chunking; ``now``: the clock's ticks_us) and handle every
        complete frame: intake, lockstep steps and answers, ACKs, the vehicle's state."""
        p = self.parser
        off = 0
        while off < n:
            k = p.feed(buf, off, n)
            off += k
            m = p.poll()
            while m != ml.NONE:
                if m == ml.MSG_ATTITUDE_QUATERNION:
                    self._attitude(now)
                elif m == ml.MSG_HEARTBEAT:
                    self._heartbeat(now)
                elif m == ml.MSG_COMMAND_ACK:
                    self._ack(now)
                m = p.poll()
            if k == 0 and p.pending >= p.capacity:  # cannot happen: poll() drains full frames
                p.reset()

    def _attitude(self, now: int) -> None:
        p = self.parser
        a = p.attitude
        ms = a.time_boot_ms
        src = p.sysid
        if src == self.sysid:
            self.rx_own += 1
            if self.flown:
                r = self._answered(ms)
                if r >= 0:  # seen again: the same answer, no second step
                    self.resent += 1
                    o = 3 * r
                    ans = self._ans
                    self._send(self.writer.set_attitude_target(
                        ms, self.sysid, _AUTOPILOT, ans[o], ans[o + 1], ans[o + 2]), now)
                    return
            q = a.q
            oq = self._own_q
            oq[0] = q[0]
            oq[1] = q[1]
            oq[2] = q[2]
            oq[3] = q[3]
            if self._own_ms >= 0 and self._own_ms != ms and not self.lockstep and self.flown:
                self.superseded += 1
            self._own_ms = ms
            self.newest_ms = ms
            if self.state == WAIT_SAMPLE:
                self._enter(self._wanted(), now)
            if self.lockstep:
                self._try_step(now)
            return
        r = self._row[src]
        if r < 0:
            self.rx_foreign += 1
            return
        self.rx_neighbour += 1
        if self._answered(ms) >= 0:
            self.rx_stale += 1
            return
        q = a.q
        x = self._nb_x
        quat_to_rotvec(q[0], q[1], q[2], q[3], x, 3 * r)  # as the example: x_j of the frame
        if self.lockstep:
            self._nb_ms[r] = ms
            self._try_step(now)
        else:  # real time: the newest state of each neighbour, stamped with its tick
            o = 3 * r
            self.ctrl.table.update(self._nb_agent[r], x[o], x[o + 1], x[o + 2],
                                   round(ms / self.h_ms))

    def _heartbeat(self, now: int) -> None:
        p = self.parser
        if p.sysid != self.sysid or p.compid != _AUTOPILOT:
            self.rx_other += 1
            return
        self.rx_heartbeat += 1
        hb = p.heartbeat
        self.armed = (hb.base_mode & _SAFETY_ARMED) != 0
        self.in_offboard = ((hb.base_mode & _CUSTOM_ENABLED) != 0
                            and (hb.custom_mode & _MAIN_MODE_MASK) == _CUSTOM_MODE_OFFBOARD)
        if self.state != WAIT_SAMPLE:
            self._enter(self._wanted(), now)

    def _ack(self, now: int) -> None:
        p = self.parser
        ack = p.ack
        if p.sysid != self.sysid or p.compid != _AUTOPILOT or (
                ack.target_component != 0 and ack.target_component != self.compid):
            self.rx_other += 1
            return
        self.rx_ack += 1
        if ack.result != ml.MAV_RESULT_ACCEPTED:
            self.acks_refused += 1
            return
        self.acks_accepted += 1
        st = self.state
        if ack.command == ml.MAV_CMD_DO_SET_MODE and st == REQUEST_OFFBOARD:
            self.in_offboard = True  # the only mode asked for
        elif ack.command == ml.MAV_CMD_COMPONENT_ARM_DISARM and st == ARM:
            self.armed = True  # the only arming command sent is "arm"
        else:
            return
        self._enter(self._wanted(), now)

    # ------------------------------------------------------------------ the handshake
    def _wanted(self) -> int:
        if not self.in_offboard:
            return REQUEST_OFFBOARD
        if not self.armed:
            return ARM
        return FLYING

    def _enter(self, st: int, now: int) -> None:
        old = self.state
        if st == old:
            return
        if old == FLYING:
            self.recoveries += 1
        self.state = st
        if st == FLYING:
            if not self.flown:
                self.flown = True
                if not self.lockstep:
                    self._own_ms = -1  # real time: the next sample is the one to answer
            if self.lockstep:
                self._try_step(now)
        else:
            self._next_req = now  # ask at the next tick (after a setpoint, PX4's stream check)

    def tick(self, now: int) -> None:
        """Timers at ``now`` (the clock's ticks_us): the 1 Hz HEARTBEAT, the handshake's
        stream and requests with their retries; real time, the step on the newest sample."""
        diff = self._diff
        if not self._started:
            self._started = True
            self._next_hb = now
        if diff(now, self._next_hb) >= 0:
            self._send(self.writer.heartbeat(), now)
            self.heartbeats_sent += 1
            self._next_hb = self._add(now, HEARTBEAT_US)
        st = self.state
        if st == REQUEST_OFFBOARD:
            if not self.flown and (not self._sp_sent or diff(now, self._last_sp) >= STREAM_US):
                self._send(self.writer.set_attitude_target(
                    self.newest_ms, self.sysid, _AUTOPILOT, 0.0, 0.0, 0.0), now)
                self.zero_setpoints += 1
            if diff(now, self._next_req) >= 0:
                self._send(self.writer.command_offboard(self.sysid), now)
                self.offboard_requests += 1
                self._next_req = self._add(now, COMMAND_RETRY_US)
        elif st == ARM and diff(now, self._next_req) >= 0:
            self._send(self.writer.command_arm(self.sysid), now)
            self.arm_requests += 1
            self._next_req = self._add(now, COMMAND_RETRY_US)
        if not self.lockstep and self.flown and self._own_ms >= 0:
            self._step(now)

    # ------------------------------------------------------------------ steps
    def _answered(self, ms: int) -> int:
        """The ring slot of the answer to stamp ``ms``, else -1."""
        a = self._ans_ms
        for r in range(ANSWER_RING):
            if a[r] == ms:
                return r
        return -1

    def _try_step(self, now: int) -> None:
        """Lockstep: step when the own sample and every neighbour's state of its stamp are in."""
        ms = self._own_ms
        if ms < 0 or not self.flown:
            return
        nb = self._nb_ms
        for r in range(self.n):
            if nb[r] != ms:
                return
        self._step(now)

    def _step(self, now: int) -> None:
        ms = self._own_ms
        k = round(ms / self.h_ms)  # the tick the sample belongs to
        c = self.ctrl
        q = self._own_q
        c.set_attitude(q[0], q[1], q[2], q[3])
        if self.lockstep:
            x = self._nb_x
            upd = c.table.update
            ag = self._nb_agent
            for r in range(self.n):
                o = 3 * r
                upd(ag[r], x[o], x[o + 1], x[o + 2], k)
        cmd = c.step(k)
        i = self._ans_i
        self._ans_ms[i] = ms
        o = 3 * i
        ans = self._ans
        ans[o] = cmd[0]
        ans[o + 1] = cmd[1]
        ans[o + 2] = cmd[2]
        self._ans_i = (i + 1) % ANSWER_RING
        self._own_ms = -1
        self.stepped += 1
        self.answered += 1
        self._send(self.writer.set_attitude_target(ms, self.sysid, _AUTOPILOT, cmd[0], cmd[1],
                                                   cmd[2]), now)
        if self.lockstep and k >= self.last_tick:
            self.done = True

    def _send(self, n: int, now: int) -> None:
        buf = self.writer.buf
        if buf[7] == ml.MSG_SET_ATTITUDE_TARGET:
            self._last_sp = now
            self._sp_sent = True
        self.port.write(buf, n)  # type: ignore[attr-defined]

    # ------------------------------------------------------------------ telemetry
    def stats(self) -> "dict[str, object]":
        """Every counter (allocates: call it at the end, not per tick)."""
        p = self.parser
        c = self.ctrl
        return {
            "state": STATE_NAMES[self.state], "done": self.done, "flown": self.flown,
            "stepped": self.stepped, "answered": self.answered, "resent": self.resent,
            "superseded": self.superseded, "zero_setpoints": self.zero_setpoints,
            "offboard_requests": self.offboard_requests, "arm_requests": self.arm_requests,
            "heartbeats_sent": self.heartbeats_sent, "recoveries": self.recoveries,
            "frames_out": self.writer.frames,
            "rx": {"own_attitude": self.rx_own, "neighbour_attitude": self.rx_neighbour,
                   "foreign_attitude": self.rx_foreign, "stale_neighbour": self.rx_stale,
                   "heartbeat": self.rx_heartbeat, "command_ack": self.rx_ack,
                   "acks_accepted": self.acks_accepted, "acks_refused": self.acks_refused,
                   "not_for_us": self.rx_other},
            "parser": {"fed": p.fed, "frames": p.frames, "skipped_bytes": p.skipped_bytes,
                       "crc_errors": p.crc_errors, "length_errors": p.length_errors,
                       "flag_errors": p.flag_errors, "unknown": p.unknown,
                       "mavlink1": p.mavlink1, "signed": p.signed, "pending": p.pending},
            "controller": {"runs": c.runs, "faults": c.faults, "isolated": c.isolated,
                           "stale_excluded": c.stale_excluded,
                           "attitude_rejected": c.attitude_rejected, "saturated": c.saturated},
        }

"""The UDP targets: a :class:`~bridge.mavlink.vehicle.MavlinkVehicle`'s two links and an
:class:`~bridge.mavlink.offboard.OffboardLink`, fuzzed over loopback with the datagrams of
:class:`~fta_hil.fuzz.frames.MavFuzzer`, then checked with clean traffic."""

from __future__ import annotations

import math
import random
import struct
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mav2

from bridge.mavlink.codec import FastParser
from bridge.net import Endpoint, UdpLink, free_udp_port
from firmware_model.params import PARAMS
from fta_hil.fuzz.frames import HANDLED, Datagram, MavFuzzer
from fta_hil.fuzz.report import BATCH_BOUND_S, TargetReport

__all__ = ["BIG_BUFFERS", "fuzz_offboard", "fuzz_vehicle", "param_violations"]

_S_F32 = struct.Struct("<f")


class _StaticState:
    def attitude(self) -> tuple[float, float, float, float]:
        return (math.cos(0.2), math.sin(0.2), 0.0, 0.0)

    def body_rates(self) -> tuple[float, float, float]:
        return (0.1, -0.2, 0.3)


#: kernel buffers asked for the fuzzed sockets (bytes; capped by net.core.rmem_max): a batch
#: of fuzz datagrams is not dropped
BIG_BUFFERS = 4 << 20


class _Peer:
    """A pymavlink endpoint on its own loopback socket that the vehicle answers to."""

    def __init__(self, sysid: int = 255, compid: int = 190) -> None:
        self.link = UdpLink(Endpoint("127.0.0.1", free_udp_port()))
        self.link.set_buffer_sizes(BIG_BUFFERS)
        self.mav = mav2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        self.parser = FastParser()
        self.responses = 0

    @property
    def port(self) -> int:
        return self.link.port

    def send_to(self, port: int, data: bytes) -> None:
        self.link.send_to(data, port)

    def drain(self) -> int:
        """Read what arrived and check that it parses cleanly; return the datagrams read."""
        got = self.link.recv_all(100_000)
        for d in got:
            self.parser.feed(d)
        self.responses += len(got)
        return len(got)

    def close(self) -> None:
        self.link.close()


def param_violations(store: Any) -> list[str]:
    """The parameters of ``store`` outside their table's range (or not integers where they must be)."""
    bad = []
    for k, row in enumerate(PARAMS):
        v = store.values[k]
        if not (math.isfinite(v) and float(row[3]) <= v <= float(row[4])):
            bad.append(f"{row[0]} = {v!r} outside [{row[3]}, {row[4]}]")
        elif row[1] == "i" and v != math.floor(v):
            bad.append(f"{row[0]} = {v!r} is not an integer")
    return bad


@dataclass
class _Sent:
    """What the datagrams sent so far hold: their intact valid frames, (message name, sender
    sysid, signed) -> count; their parts by kind; how many held a corrupted frame."""

    valid: Counter[tuple[str, int, bool]] = field(default_factory=Counter)
    kinds: Counter[str] = field(default_factory=Counter)
    corrupt: int = 0

    def add(self, d: Datagram) -> None:
        self.valid.update(d.valid)
        self.kinds.update(d.kinds)
        self.corrupt += d.corrupt

    def valid_of(self, name: str, sysid: int | None = None, signed: bool | None = None) -> int:
        """Intact valid frames of ``name`` (from ``sysid``, signed or not, when given)."""
        return sum(n for (m, s, sg), n in self.valid.items()
                   if m == name and sysid in (None, s) and signed in (None, sg))


def _send_batch(fz: MavFuzzer, sender: _Peer, port: int, link: UdpLink, batch: int,
                pump: Callable[[], None], rep: TargetReport, sent: _Sent) -> tuple[int, int, float]:
    """Send ``batch`` fuzz datagrams to ``port`` and pump the receiver until ``link`` has read
    them all (or :data:`BATCH_BOUND_S` passed). Returns (datagrams sent, datagrams read, the
    batch's start on the monotonic clock)."""
    dgs = [fz.datagram() for _ in range(batch)]
    before = link.received
    t_start = time.monotonic()
    for d in dgs:
        sender.send_to(port, d.data)
        rep.frames += d.frames
        rep.datagrams += 1
        rep.valid_sent += len(d.valid)
        sent.add(d)
    deadline = t_start + BATCH_BOUND_S
    while link.received - before < len(dgs) and time.monotonic() <= deadline:
        pump()
    return len(dgs), link.received - before, t_start


# ---------------------------------------------------------------------------------------------
# Vehicle


def fuzz_vehicle(frames: int, seed: int, *, link: str = "offboard", batch: int = 32,
                 sysid: int = 3) -> TargetReport:
    """Fuzz one link (``"offboard"`` or ``"gcs"``) of a fresh :class:`MavlinkVehicle` with about
    ``frames`` frames, then check it still answers clean requests."""
    from bridge.mavlink.vehicle import MavlinkVehicle, VehiclePorts
    from firmware_model.params import ParamStore

    rep = TargetReport(f"vehicle/{link}")
    fz = MavFuzzer(random.Random(f"vehicle/{link}/{seed}"), sysid)
    off, gcs = _Peer(250, 191), _Peer(255, 190)
    ports = VehiclePorts(Endpoint("127.0.0.1", free_udp_port()), Endpoint("127.0.0.1", off.port),
                         Endpoint("127.0.0.1", free_udp_port()), Endpoint("127.0.0.1", gcs.port))
    v = MavlinkVehicle(sysid, ports, ParamStore(), _StaticState())
    try:
        vlink = v.offboard if link == "offboard" else v.gcs
        for lk in v.links:
            lk.udp.set_buffer_sizes(BIG_BUFFERS)
        sender = off if link == "offboard" else gcs
        c = v.counters
        bt0 = dict(c.by_type)
        recv0, bad0 = c.received, c.bad_frames
        sent = _Sent()
        t0 = time.perf_counter()
        _vehicle_batches(v, vlink, sender, (off, gcs), fz, frames, batch, rep, sent)
        rep.wall_s = time.perf_counter() - t0
        _vehicle_verdict(v, sent, bt0, recv0, bad0, rep)
        _vehicle_figures(v, vlink, (off, gcs), sent, rep)
        _clean_checks(v, sender, vlink.udp.port, rep, sysid)
    finally:
        v.close()
        off.close()
        gcs.close()
    return rep


def _vehicle_batches(v: Any, vlink: Any, sender: _Peer, peers: tuple[_Peer, _Peer], fz: MavFuzzer,
                     frames: int, batch: int, rep: TargetReport, sent: _Sent) -> None:
    """The fuzz proper: batches until ``frames`` were sent, the vehicle polled and serviced in
    between, its peers drained, its parameters and setpoint checked after each."""
    t_sim = 0.0

    def pump() -> None:
        try:
            v.poll(t_sim)
        except Exception as exc:  # an escape: the bug this fuzzer looks for
            rep.fail(f"poll raised {type(exc).__name__}: {exc}")

    while rep.frames < frames:
        n, read, t_start = _send_batch(fz, sender, vlink.udp.port, vlink.udp, batch, pump, rep, sent)
        if read < n:
            rep.fail(f"batch at frame {rep.frames}: {read} of {n} datagrams read within "
                     f"{BATCH_BOUND_S} s")
        t_sim += 0.01
        try:
            v.service(t_sim)
        except Exception as exc:
            rep.fail(f"service raised {type(exc).__name__}: {exc}")
        if time.monotonic() - t_start > BATCH_BOUND_S:
            rep.fail(f"batch at frame {rep.frames} took {time.monotonic() - t_start:.1f} s")
        for peer in peers:
            peer.drain()
        bad = param_violations(v.params)  # the vehicle's ParamStore
        if bad:
            rep.fail("parameters out of range: " + "; ".join(bad))
            break
        if not all(math.isfinite(w) for w in v.applied_rates()):
            rep.fail(f"applied setpoint not finite: {v.applied_rates()}")
            break


def _vehicle_verdict(v: Any, sent: _Sent, bt0: dict[str, int], recv0: int, bad0: int,
                     rep: TargetReport) -> None:
    """Every intact valid frame was received and handled, every corrupted datagram counted."""
    c = v.counters
    expected = sum(sent.valid.values())
    got = c.received - recv0
    if got < expected:
        rep.fail(f"{expected - got} intact valid frames not received ({got} of {expected})")
    elif got > expected:
        rep.notes.append(f"{got - expected} frames accepted beyond the intact ones sent "
                         "(CRC-16 collisions among mutated bytes)")
    for name in HANDLED:
        n = c.by_type.get(name, 0) - bt0.get(name, 0)
        if n < sent.valid_of(name):
            rep.fail(f"{name}: {n} handled of {sent.valid_of(name)} intact frames sent")
    if c.bad_frames - bad0 < sent.corrupt:
        rep.fail(f"bad_frames grew by {c.bad_frames - bad0} for {sent.corrupt} datagrams "
                 "with a corrupted frame")
    rep.notes.append(f"expected received {expected}, got {got}; corrupted datagrams "
                     f"{sent.corrupt}, bad_frames +{c.bad_frames - bad0}")


def _vehicle_figures(v: Any, vlink: Any, peers: tuple[_Peer, _Peer], sent: _Sent,
                     rep: TargetReport) -> None:
    """The report's rejects and counters; the vehicle's own frames must all have parsed."""
    c = v.counters
    off, gcs = peers
    st = vlink.parser.stats
    rep.rejects = {"bad_crc": st.bad_crc, "truncated": st.truncated, "bad_magic": st.bad_magic,
                   "bad_incompat": st.bad_incompat, "unverified": st.unverified,
                   "junk_bytes": st.junk_bytes, "vehicle.bad_frames": c.bad_frames,
                   "vehicle.wrong_target": c.wrong_target,
                   "vehicle.setpoints_rejected": c.setpoints_rejected,
                   "vehicle.params_rejected": c.params_rejected,
                   "vehicle.unsupported_commands": c.unsupported_commands}
    rep.counters = {"received": c.received, "setpoints": c.setpoints, "params_set": c.params_set,
                    "commands": c.commands, "ftp_nak": c.ftp_nak, "sent": c.sent,
                    "responses_read": off.responses + gcs.responses,
                    **{f"sent.{k}": n for k, n in sorted(sent.kinds.items())}}
    for peer, nm in ((off, "offboard"), (gcs, "gcs")):
        if peer.parser.reject_total:
            rep.fail(f"the vehicle sent {peer.parser.reject_total} malformed frames on {nm}")


def _roundtrip(v: Any, peer: _Peer, port: int, msg: Any, want: str, rounds: int = 200
               ) -> list[Any]:
    peer.link.recv_all(100_000)
    peer.send_to(port, msg.pack(peer.mav))
    out: list[Any] = []
    for _ in range(rounds):  # bounded: loopback datagrams arrive within microseconds
        v.poll()
        for d in peer.link.recv_all(1000):
            out += [m for m in peer.mav.parse_buffer(d) or [] if m.get_type() == want]
        if out:
            return out
        time.sleep(0.001)
    return out


def _clean_checks(v: Any, peer: _Peer, port: int, rep: TargetReport, sysid: int) -> None:
    """After the fuzz: the endpoint still answers correctly (not wedged)."""
    from bridge.mavlink.vehicle import TYPE_MASK_BODY_RATES

    m = peer.mav
    try:
        got = _roundtrip(v, peer, port, m.param_request_read_encode(sysid, 1, b"FTA_RATE_MAX", -1),
                         "PARAM_VALUE")
        k = [p[0] for p in PARAMS].index("FTA_RATE_MAX")
        if not got or got[0].param_id != "FTA_RATE_MAX" or got[0].param_value != \
                float(_S_F32.unpack(_S_F32.pack(v.params.values[k]))[0]):
            rep.fail(f"clean PARAM_REQUEST_READ unanswered or wrong: {got[:1]}")
        got = _roundtrip(v, peer, port, m.param_set_encode(sysid, 1, b"FTA_GAIN", 2.5,
                                                           mav2.MAV_PARAM_TYPE_REAL32), "PARAM_VALUE")
        if not got or got[0].param_value != 2.5 or v.params.get("FTA_GAIN") != 2.5:
            rep.fail(f"clean PARAM_SET FTA_GAIN = 2.5 not applied: {got[:1]}")
        got = _roundtrip(v, peer, port, m.command_long_encode(
            sysid, 1, mav2.MAV_CMD_REQUEST_MESSAGE, 0, mav2.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
            0, 0, 0, 0, 0, 0), "COMMAND_ACK")
        if not got or got[0].result != mav2.MAV_RESULT_ACCEPTED:
            rep.fail(f"clean COMMAND_LONG REQUEST_MESSAGE not acknowledged: {got[:1]}")
        # PX4's handshake (the fuzz may have left it disarmed or in Hold): a setpoint, OFFBOARD, arm
        peer.send_to(port, m.set_attitude_target_encode(
            1233, sysid, 1, TYPE_MASK_BODY_RATES, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, 0.0).pack(m))
        for what, cmd, p1, p2 in (("OFFBOARD", mav2.MAV_CMD_DO_SET_MODE, 1.0, 6.0),
                                  ("arming", mav2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0)):
            got = _roundtrip(v, peer, port, m.command_long_encode(sysid, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0),
                             "COMMAND_ACK")
            if not got or got[-1].result != mav2.MAV_RESULT_ACCEPTED:
                rep.fail(f"clean {what} request not accepted: {got[-1:]}")
        before = v.setpoint.count
        peer.send_to(port, m.set_attitude_target_encode(
            1234, sysid, 1, TYPE_MASK_BODY_RATES, [1.0, 0.0, 0.0, 0.0], 0.25, -0.5, 0.75, 0.0
        ).pack(m))
        for _ in range(200):
            v.poll(v.time_s)
            if v.setpoint.count != before:
                break
            time.sleep(0.001)
        if v.setpoint.omega != (0.25, -0.5, 0.75) or v.setpoint.time_boot_ms != 1234:
            rep.fail(f"clean SET_ATTITUDE_TARGET not applied: {v.setpoint}")
        else:
            rep.notes.append("after the fuzz: clean PARAM_REQUEST_READ, PARAM_SET, COMMAND_LONG, "
                             "OFFBOARD, arming and SET_ATTITUDE_TARGET all answered/applied")
    except Exception as exc:
        rep.fail(f"clean check raised {type(exc).__name__}: {exc}")


# ---------------------------------------------------------------------------------------------
# Offboard link


def fuzz_offboard(frames: int, seed: int, *, batch: int = 32, sysid: int = 2) -> TargetReport:
    """Fuzz an :class:`OffboardLink`'s port with vehicle-side traffic (ATTITUDE_QUATERNION,
    HEARTBEAT, other ids, mutations), then check a clean sample gets through."""
    from bridge.mavlink.offboard import OffboardLink

    rep = TargetReport("offboard-link")
    fz = MavFuzzer(random.Random(f"offboard/{seed}"), sysid, role="offboard")
    veh = _Peer(sysid, 1)
    ob = OffboardLink(sysid, Endpoint("127.0.0.1", free_udp_port()), Endpoint("127.0.0.1", veh.port))
    sent = _Sent()

    def pump() -> None:
        try:
            ob.poll()
        except Exception as exc:
            rep.fail(f"poll raised {type(exc).__name__}: {exc}")

    try:
        ob.udp.set_buffer_sizes(BIG_BUFFERS)
        t0 = time.perf_counter()
        while rep.frames < frames:
            n, read, _ = _send_batch(fz, veh, ob.udp.port, ob.udp, batch, pump, rep, sent)
            if read < n:
                rep.fail(f"batch at frame {rep.frames}: not all datagrams read in time")
        rep.wall_s = time.perf_counter() - t0
        _offboard_verdict(ob, sysid, sent, rep)
        _offboard_clean_check(ob, veh, sysid, pump, rep)
    finally:
        ob.close()
        veh.close()
    return rep


def _offboard_verdict(ob: Any, sysid: int, sent: _Sent, rep: TargetReport) -> None:
    """Every intact unsigned sample and heartbeat of the vehicle was read, every corrupted
    datagram counted; the report's figures."""
    # an unsigned OffboardLink reads unsigned frames only (signed ones are raw frames for
    # pymavlink, which it does not consult): the expectation follows
    exp_samples = sent.valid_of("ATTITUDE_QUATERNION", sysid, signed=False)
    exp_hb = sent.valid_of("HEARTBEAT", sysid, signed=False)
    if ob.samples < exp_samples or ob.heartbeats < exp_hb:
        rep.fail(f"samples {ob.samples} of {exp_samples}, heartbeats {ob.heartbeats} of {exp_hb}")
    if ob.bad < sent.corrupt:
        rep.fail(f"bad = {ob.bad} for {sent.corrupt} datagrams with a corrupted frame")
    st = ob._parser.stats
    rep.rejects = {"bad_crc": st.bad_crc, "truncated": st.truncated, "bad_magic": st.bad_magic,
                   "bad_incompat": st.bad_incompat, "unverified": st.unverified,
                   "junk_bytes": st.junk_bytes, "offboard.bad": ob.bad,
                   "raw_frames_ignored": st.raw_frames}
    rep.counters = {"samples": ob.samples, "heartbeats": ob.heartbeats,
                    **{f"sent.{k}": n for k, n in sorted(sent.kinds.items())}}
    rep.notes.append(f"expected samples {exp_samples} (got {ob.samples}), heartbeats {exp_hb} "
                     f"(got {ob.heartbeats})")


def _offboard_clean_check(ob: Any, veh: _Peer, sysid: int, pump: Callable[[], None],
                          rep: TargetReport) -> None:
    """After the fuzz, a clean ATTITUDE_QUATERNION is delivered exactly."""
    from bridge.mavlink.codec import encode_attitude_quaternion

    veh.send_to(ob.udp.port, encode_attitude_quaternion(0, sysid, 1, 4321, 1.0, 0.0, 0.0, 0.0,
                                                        0.5, 0.25, 0.125))
    for _ in range(200):
        pump()
        if ob.latest is not None and ob.latest.time_boot_ms == 4321:
            break
        time.sleep(0.001)
    if ob.latest is None or ob.latest != (4321, (1.0, 0.0, 0.0, 0.0), (0.5, 0.25, 0.125)):
        rep.fail(f"clean ATTITUDE_QUATERNION after the fuzz: {ob.latest}")
    else:
        rep.notes.append("after the fuzz: a clean ATTITUDE_QUATERNION is delivered exactly")

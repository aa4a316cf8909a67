"""The live view: a fleet read the way a ground station reads it, shown on Foxglove.

:class:`MavlinkSource` binds the ground-station port(s) on 127.0.0.1 as QGroundControl does
(one UDP port per MAVLink network of the fleet), hears every vehicle that streams to it, and asks
each one it hears (``MAV_CMD_SET_MESSAGE_INTERVAL``, as QGroundControl and MAVSDK do, paced at
400 a second so that a large fleet does not get them all in one tick, retried until
acknowledged) for ATTITUDE_QUATERNION and ATTITUDE_TARGET at the view's rate, and to stop
ATTITUDE (the view does not use it: the fleet's workers then send less). Datagrams are decoded by
the project's hot-path codec (:class:`bridge.mavlink.codec.FastParser`: one struct unpack per
message); nothing of the fleet waits for the view, so a view that lags, stops or loses its
viewers changes nothing in the run.

:func:`run_live` turns what the source heard into frames at the view's rate (simulated time,
from the vehicles' ``time_boot_ms``) and logs them on a :class:`~fta_hil.view.sink.ViewSink`.
"""

from __future__ import annotations

import contextlib
import math
import resource
import select
import socket
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from bridge.mavlink.codec import AttitudeQuaternion, AttitudeTarget, FastParser, Frame, RawFrame
from bridge.mavlink.signing import SignatureVerdict, SignatureVerifier, WallClockSigning
from fta_hil.errors import ConfigError
from fta_hil.view.sink import ViewSink

__all__ = ["MavlinkSource", "run_live"]

Array = NDArray[np.float64]

_MSG_ATTITUDE = 30
_MSG_ATTITUDE_QUATERNION = 31
_MSG_ATTITUDE_TARGET = 83
_MSG_COMMAND_ACK = 77
_CMD_SET_MESSAGE_INTERVAL = 511
#: the view's own MAVLink address: a ground station's (255), component MAV_COMP_ID_MISSIONPLANNER
VIEW_SYSID, VIEW_COMPID = 255, 190
#: a request not acknowledged within this long (wall s) is sent again, at most _RETRIES times
_RETRY_S = 1.0
_RETRIES = 5
#: a vehicle whose sample time goes back by more than this (s) was restarted: a new run
_RESTART_S = 1.0
_RCVBUF = 4 << 20
#: stream requests sent per second at most, and in one burst (a fleet's vehicles handle
#: commands in their ticks: 768 of them at once, for 256 vehicles, cost a real-time fleet ticks)
_REQUESTS_PER_S = 400.0
_REQUEST_BURST = 16.0


def bind_addresses(host: str, ports: Sequence[int]) -> list[tuple[int, tuple[str, int]]]:
    """Where the view binds each ground-station port: ``(family, (host, port))``, IPv6 for an
    IPv6 literal. ``host`` is checked already (:func:`bridge.net.check_host`): 127.0.0.1 by
    default, another unicast address of this machine (or every interface) only when named."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    return [(family, (host, int(p))) for p in ports]


class MavlinkSource:
    """The latest attitude and rate command of each of ``n`` agents, heard on the ground-station
    ``ports`` (UDP on 127.0.0.1; network ``k`` on ``ports[k]``). ``agent_of(network, sysid)``
    is the agent of a vehicle (None: not one of the fleet's). ``rate`` (Hz): the streams
    requested. Bind errors name ``field``."""

    def __init__(self, ports: Sequence[int], n: int, *, rate: float,
                 agent_of: Callable[[int, int], int | None], field: str = "--gcs-port",
                 signing_key: bytes | None = None, forward: int | None = None,
                 host: str = "127.0.0.1") -> None:
        from pymavlink.dialects.v20 import common as mav2

        self.n, self.rate, self.agent_of = n, rate, agent_of
        # msgid -> interval (us) asked of every vehicle: the two streams at the view's rate,
        # ATTITUDE off (-1)
        us = 1e6 / rate
        self._requests = {_MSG_ATTITUDE_QUATERNION: us, _MSG_ATTITUDE_TARGET: us,
                          _MSG_ATTITUDE: -1.0}
        self.socks: list[socket.socket] = []
        try:
            for family, addr in bind_addresses(host, ports):
                s = socket.socket(family, socket.SOCK_DGRAM)
                self.socks.append(s)
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _RCVBUF)
                try:
                    s.bind(addr)
                except OSError as e:
                    raise ConfigError(field, addr[1], f"a UDP port free on {host} (the fleet's "
                                      "ground-station port: no other ground station on it)",
                                      e.strerror or str(e)) from None
                s.setblocking(False)
            # --forward: a ground station on 127.0.0.1:forward+k gets network k's datagrams
            # from a socket of the view's, and what it sends there goes to the vehicles
            self.forward = forward
            self._fwd: list[socket.socket] = []
            for _ in ports if forward is not None else ():
                f = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._fwd.append(f)
                f.bind(("127.0.0.1", 0))
                f.setblocking(False)
        except BaseException:
            self.close()
            raise
        self._parsers = [FastParser() for _ in ports]
        self._mav = mav2.MAVLink(None, srcSystem=VIEW_SYSID, srcComponent=VIEW_COMPID)
        # a signed fleet (--signing-key): the requests are signed, the vehicles' frames checked
        self._verifier = None if signing_key is None else SignatureVerifier(signing_key)
        if signing_key is not None:
            self._mav.signing = WallClockSigning(signing_key)
        self._plain = mav2.MAVLink(None)  # decodes verified signed frames
        self._router = mav2.MAVLink(None)  # reads the forwarded ground station's targets
        self._router.robust_parsing = True
        self.q = np.full((n, 4), np.nan)
        self.q_t = np.full(n, np.nan)
        self.omega = np.zeros((n, 3))
        self.omega_t = np.full(n, np.nan)
        #: simulated time of the newest sample (s; None: nothing heard yet)
        self.clock: float | None = None
        #: set when a vehicle's time went back (a new run): the caller starts over
        self.restarted = False
        # (network, sysid) -> [address, {msgid: (sent at or None: queued, tries)} of the
        # requests not yet acknowledged]; the queue of requests to send, oldest first
        self._vehicles: dict[tuple[int, int], list[Any]] = {}
        self._queue: deque[tuple[tuple[int, int], int]] = deque()
        self._tokens, self._token_t = float(_REQUEST_BURST), time.monotonic()
        self.stats = {"datagrams": 0, "attitude_quaternion": 0, "attitude_target": 0,
                      "not_in_fleet": 0, "requests_sent": 0, "requests_acked": 0,
                      "bad_frames": 0, "non_finite": 0, "restarts": 0,
                      "signed_without_key": 0, "bad_signature": 0, "forwarded_up": 0}

    def _request(self, sock: socket.socket, addr: Any, sysid: int, msgid: int,
                 interval_us: float, tries: int) -> None:
        msg = self._mav.command_long_encode(sysid, 1, _CMD_SET_MESSAGE_INTERVAL, tries,
                                            float(msgid), interval_us, 0, 0, 0, 0, 0)
        try:
            sock.sendto(msg.pack(self._mav), addr)
        except OSError:
            return  # the vehicle's port is gone (it stopped): nothing to ask
        self.stats["requests_sent"] += 1

    def _heard(self, net: int, sysid: int, addr: Any) -> None:
        key = (net, sysid)
        v = self._vehicles.get(key)
        if v is not None:
            v[0] = addr
            return
        # every request queued: sent at the pace of _REQUESTS_PER_S (_pace), so that a fleet
        # of hundreds heard at once does not get hundreds of commands in one of its ticks
        self._vehicles[key] = [addr, dict.fromkeys(self._requests, (None, 0))]
        self._queue.extend((key, msgid) for msgid in self._requests)

    def _pace(self) -> None:
        """Send the queued requests the budget allows (a token bucket of _REQUESTS_PER_S)."""
        now = time.monotonic()
        self._tokens = min(_REQUEST_BURST, self._tokens + (now - self._token_t) * _REQUESTS_PER_S)
        self._token_t = now
        while self._queue and self._tokens >= 1.0:
            key, msgid = self._queue.popleft()
            v = self._vehicles.get(key)
            if v is None or msgid not in v[1]:
                continue  # answered meanwhile, or the vehicles were forgotten (a new run)
            addr, pending = v
            tries = pending[msgid][1]
            self._request(self.socks[key[0]], addr, key[1], msgid, self._requests[msgid], tries)
            pending[msgid] = (now, tries + 1)
            self._tokens -= 1.0

    def _retry(self) -> None:
        now = time.monotonic()
        for key, (_, pending) in self._vehicles.items():
            for msgid, (sent, tries) in list(pending.items()):
                if sent is not None and now - sent >= _RETRY_S:
                    if tries >= _RETRIES:
                        del pending[msgid]  # never acknowledged: keep the default stream
                        continue
                    pending[msgid] = (None, tries)
                    self._queue.append((key, msgid))

    def _ack(self, net: int, sysid: int, command: int) -> None:
        if command != _CMD_SET_MESSAGE_INTERVAL:
            return
        v = self._vehicles.get((net, sysid))
        if v is None:
            return
        sent = {m: t for m, (t, _) in v[1].items() if t is not None}
        if sent:
            # acks carry no message id: the oldest request sent is the one answered (the
            # vehicle handles its link's commands in order)
            del v[1][min(sent, key=sent.__getitem__)]
            self.stats["requests_acked"] += 1

    def _restart(self) -> None:
        """A new run on the same ports: forget every sample and ask every vehicle again."""
        self.q[:] = np.nan
        self.q_t[:] = np.nan
        self.omega[:] = 0.0
        self.omega_t[:] = np.nan
        self.clock = None
        self._vehicles.clear()
        self._queue.clear()
        self.restarted = True
        self.stats["restarts"] += 1

    def poll(self, timeout: float, after: Callable[[], None] | None = None) -> int:
        """Wait up to ``timeout`` s for datagrams, then take every one waiting, calling
        ``after()`` after each (a view that fell behind still sees every moment in order);
        return how many were taken."""
        ready, _, _ = select.select(self.socks + self._fwd, [], [], timeout)
        got = 0
        for s in ready:
            if s in self._fwd:
                self._from_ground_station(self._fwd.index(s))
                continue
            net = self.socks.index(s)
            parser = self._parsers[net]
            fwd = self._fwd[net] if self._fwd else None
            to = ("127.0.0.1", (self.forward or 0) + net)
            while True:
                try:
                    data, addr = s.recvfrom(2048)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:  # e.g. ECONNREFUSED of an earlier send on some systems
                    continue
                got += 1
                self._datagram(net, parser, data, addr)
                if fwd is not None:
                    with contextlib.suppress(OSError):  # no ground station there (yet)
                        fwd.sendto(data, to)
                if after is not None:
                    after()
        self._retry()
        self._pace()
        self.stats["datagrams"] += got
        return got

    def _from_ground_station(self, net: int) -> None:
        """What the forwarded ground station sent to network ``net``: to the vehicle it names
        (``target_system``), or to every vehicle of the network (0, or no target)."""
        sock = self._fwd[net]
        while True:
            try:
                data, _ = sock.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            self.stats["forwarded_up"] += 1
            try:
                msgs = self._router.parse_buffer(data) or []
            except Exception:  # pymavlink's own errors: undecodable, sent to every vehicle
                msgs = []
            targets = {int(getattr(m, "target_system", 0) or 0) for m in msgs} or {0}
            for (n, sysid), (addr, _) in list(self._vehicles.items()):
                if n == net and (0 in targets or sysid in targets):
                    with contextlib.suppress(OSError):
                        self.socks[net].sendto(data, addr)

    def _datagram(self, net: int, parser: FastParser, data: bytes, addr: Any) -> None:
        before = parser.reject_total
        for raw in parser.feed(data):
            f = self._signed(raw) if isinstance(raw, RawFrame) and raw.signed else raw
            if f is None or f.compid != 1:
                continue
            agent = self.agent_of(net, f.sysid)
            if agent is None or not 0 <= agent < self.n:
                self.stats["not_in_fleet"] += 1
                continue
            self._heard(net, f.sysid, addr)
            if isinstance(f, AttitudeQuaternion):
                if not all(map(math.isfinite, (f.q1, f.q2, f.q3, f.q4))):
                    self.stats["non_finite"] += 1
                    continue
                t = f.time_boot_ms / 1000.0
                last = self.q_t[agent]
                if not math.isnan(last) and t < last - _RESTART_S:
                    self._restart()
                    self._heard(net, f.sysid, addr)
                self.q[agent] = (f.q1, f.q2, f.q3, f.q4)
                self.q_t[agent] = t
                self.clock = t if self.clock is None else max(self.clock, t)
                self.stats["attitude_quaternion"] += 1
            elif isinstance(f, AttitudeTarget):
                if not all(map(math.isfinite, (f.body_roll_rate, f.body_pitch_rate,
                                               f.body_yaw_rate))):
                    self.stats["non_finite"] += 1
                    continue
                self.omega[agent] = (f.body_roll_rate, f.body_pitch_rate, f.body_yaw_rate)
                self.omega_t[agent] = f.time_boot_ms / 1000.0
                self.stats["attitude_target"] += 1
            elif isinstance(f, RawFrame) and f.msgid == _MSG_COMMAND_ACK and f.crc_checked:
                body = f.data[10:-2] + bytes(2)  # the MAVLink 2 payload, zero-extended
                self._ack(net, f.sysid, body[0] | (body[1] << 8))
        self.stats["bad_frames"] += parser.reject_total - before

    def _signed(self, f: RawFrame) -> Frame | None:
        """A signed frame as the unsigned ones are decoded (None: not for the view): verified
        with the fleet's key first (no key, a bad signature or a replay: dropped, counted),
        then decoded by pymavlink (signed fleets take this slower path)."""
        if self._verifier is None:
            self.stats["signed_without_key"] += 1
            return None
        if self._verifier.check(f.data, f.sysid, f.compid) is not SignatureVerdict.OK:
            self.stats["bad_signature"] += 1
            return None
        try:
            msgs = self._plain.parse_buffer(f.data) or []
        except Exception:  # pymavlink raises its own MAVError on what it cannot decode
            self.stats["bad_frames"] += 1
            return None
        for m in msgs:
            if m.get_msgId() == _MSG_ATTITUDE_QUATERNION:
                return AttitudeQuaternion(_MSG_ATTITUDE_QUATERNION, f.sysid, f.compid, f.seq,
                                          m.time_boot_ms, m.q1, m.q2, m.q3, m.q4, m.rollspeed,
                                          m.pitchspeed, m.yawspeed, tuple(m.repr_offset_q))
            if m.get_msgId() == _MSG_ATTITUDE_TARGET:
                return AttitudeTarget(_MSG_ATTITUDE_TARGET, f.sysid, f.compid, f.seq,
                                      m.time_boot_ms, m.type_mask, tuple(m.q), m.body_roll_rate,
                                      m.body_pitch_rate, m.body_yaw_rate, m.thrust)
            if m.get_msgId() == _MSG_COMMAND_ACK:
                return RawFrame(_MSG_COMMAND_ACK, f.sysid, f.compid, f.seq, False, True,
                                bytes(10) + int(m.command).to_bytes(2, "little") + bytes(3))
        return None

    @property
    def vehicles(self) -> int:
        """Vehicles heard so far."""
        return len(self._vehicles)

    def close(self) -> None:
        for s in [*self.socks, *getattr(self, "_fwd", [])]:
            s.close()
        self.socks = []
        self._fwd = []

    def __enter__(self) -> MavlinkSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run_live(source: MavlinkSource, sink: ViewSink, *, stop: Callable[[], bool],
             duration: float | None = None, poll_s: float = 0.05,
             batch_s: float = 0.01) -> dict[str, Any]:
    """Log a frame on ``sink`` each time the fleet's simulated time (the newest sample's)
    passes the next multiple of ``1 / source.rate``, until ``stop()`` or ``duration`` wall
    seconds; then take what is still waiting, log a last frame and return the figures
    (frames, the source's counts, the view's CPU seconds and wall time). Datagrams are taken
    in batches ``batch_s`` apart (the socket buffers hold them meanwhile: 150 of them at 256
    vehicles and 30 Hz)."""
    rate = source.rate
    view = sink.view
    t_wall = time.monotonic()
    cpu0 = _cpu_s()
    next_t: float | None = None
    frames = 0
    shown = 0  # samples taken when the last frame was logged

    def samples() -> int:
        return source.stats["attitude_quaternion"] + source.stats["attitude_target"]

    def frame() -> None:
        nonlocal next_t, frames, shown
        t = source.clock
        assert t is not None
        view.log_frame(t, source.q, source.q_t, source.omega, source.omega_t)
        sink.broadcast_time(t)
        frames += 1
        shown = samples()
        next_t = (math.floor(t * rate + 1e-9) + 1) / rate

    def after() -> None:  # each datagram: a frame once the fleet's time passed the next one
        nonlocal next_t
        if source.restarted:
            source.restarted = False
            next_t = None
            view.restart()
        if source.clock is not None and (next_t is None or source.clock >= next_t):
            frame()

    while not stop() and (duration is None or time.monotonic() - t_wall < duration):
        if source.poll(poll_s, after) and batch_s > 0:
            # take the datagrams in batches: a view woken by every one of them (thousands a
            # second) would take the cores from the fleet's workers that many times
            time.sleep(batch_s)
    while source.poll(0.0, after):  # what the fleet sent before it stopped
        pass
    if source.clock is not None and samples() != shown:  # the samples since the last frame
        frame()
    return {"frames": frames, "counts": dict(view.counts), "rate_hz": rate,
            "vehicles": source.vehicles, **source.stats,
            "cpu_s": _cpu_s() - cpu0, "wall_s": time.monotonic() - t_wall}


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime

"""A fleet's ground-station MAVLink over Zenoh: one ground station for vehicles on several hosts,
in the manner of zenoh-plugin-mavlink (raw MAVLink frames as Zenoh payloads), with a key per
vehicle.

Keys (``<fleet>`` the mesh's fleet name, ``<net>`` the MAVLink network of the vehicle: 0 for
agents 0..253, 1 for 254..507, ...; ``<sysid>`` its system id, 1..254)::

    fta/<fleet>/mavlink/<net>/<sysid>/out   what vehicle <sysid> sends its ground station
    fta/<fleet>/mavlink/<net>/<sysid>/in    what the ground station sends vehicle <sysid>
    fta/<fleet>/mavlink/<net>/0/in          to every vehicle of network <net> (target_system 0)

Each payload is one UDP datagram as it was sent (one or more whole MAVLink frames, signed or
not, never re-encoded). The keys sit beside the neighbour mesh's ``fta/<fleet>/agent/<id>/...``
(one prefix per fleet, so one router serves both and ``fta/<fleet>/**`` is the whole fleet), and
are by system id, not agent id, because that is the address MAVLink uses: a ground station
addresses ``target_system``, and the bridge routes on it without knowing the spec. ``0`` is
MAVLink's broadcast address, so ``.../0/in`` is the broadcast key. The network chunk keeps
fleets of more than 254 agents apart (their system ids repeat per network), as the direct layout
keeps them apart by ground-station port (``gcs_port + net``).

Two pieces, both polling their Zenoh subscribers from their own thread (no Python runs on
Zenoh's threads) and always closing their session:

* :class:`GcsRelay`, in the process that owns the vehicles (the way
  :class:`bridge.serial_line.SerialRelay` carries an offboard link onto a serial line): binds
  the UDP port(s) the vehicles send their ground-station traffic to (the caller points the
  vehicles' ``gcs_port`` at :attr:`GcsRelay.base_port`), publishes each datagram on its
  sender's ``out`` key (the system id read from the frame header), and sends what arrives on
  its vehicles' ``in`` keys (and the broadcast key) to each vehicle's ground-station port.
* :class:`GcsBridge`, on the ground station's host (``fta-hil gcs-bridge``): subscribes every
  ``out`` key and re-emits each vehicle's datagrams to the ground station
  (``127.0.0.1:gcs_port + net``) from a UDP socket of its own per vehicle, so the ground station
  sees each vehicle from its own address, as with PX4 SITL and the fleet's direct UDP links;
  what the ground station sends to that address is that vehicle's link (see :class:`GcsBridge`
  for the routing by ``target_system``).

Layering: ``bridge`` only (and pymavlink, zenoh).
"""

from __future__ import annotations

import atexit
import contextlib
import re
import select
import socket
import threading
import weakref
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import zenoh

from bridge.errors import ConfigError
from bridge.mesh.base import MeshError
from bridge.mesh.zenoh_bus import ZenohConfig, _open_session, check_fleet
from bridge.net import Endpoint, require_loopback

__all__ = ["GcsBridge", "GcsRelay", "bind_block", "frame_sysid", "in_key", "out_key",
           "out_wildcard", "parse_out_key"]

#: Largest datagram read whole (a MAVLink 2 frame is at most 280 bytes)
MAX_DATAGRAM = 8192
#: how long the polling threads wait on their sockets before draining Zenoh, s
POLL_S = 0.002
#: samples buffered per subscriber between two polls (oldest dropped first)
RING = 1024


_OPEN: weakref.WeakSet[GcsRelay | GcsBridge] = weakref.WeakSet()


@atexit.register
def _close_all() -> None:  # safety net: an open session must not outlive the interpreter
    for x in list(_OPEN):
        x.stop()


def out_key(fleet: str, net: int, sysid: int) -> str:
    return f"fta/{fleet}/mavlink/{net}/{sysid}/out"


def in_key(fleet: str, net: int, sysid: int) -> str:
    """``sysid`` 0: the network's broadcast key."""
    return f"fta/{fleet}/mavlink/{net}/{sysid}/in"


def out_wildcard(fleet: str) -> str:
    return f"fta/{fleet}/mavlink/*/*/out"


_OUT_RE = re.compile(r"fta/[A-Za-z0-9_-]+/mavlink/([0-9]{1,5})/([0-9]{1,3})/out\Z")


def parse_out_key(key: str) -> tuple[int, int] | None:
    """``(net, sysid)`` of an ``out`` key, None for anything else (sysid outside 1..254)."""
    m = _OUT_RE.match(key)
    if m is None:
        return None
    net, sysid = int(m[1]), int(m[2])
    return (net, sysid) if 1 <= sysid <= 254 else None


def frame_sysid(data: bytes) -> int | None:
    """The sender's system id from the header of the datagram's first MAVLink frame (v2: byte
    5, v1: byte 3), None when it does not start like one."""
    if len(data) >= 12 and data[0] == 0xFD:
        return data[5]
    if len(data) >= 8 and data[0] == 0xFE:
        return data[3]
    return None


def _client_config(router: str) -> zenoh.Config:
    """A client of ``router`` (checked as the mesh checks it): multicast scouting and gossip
    off, listening on nothing."""
    try:
        return ZenohConfig(mode="client", connect=(router,)).to_zenoh()
    except ConfigError as e:
        raise ConfigError(f"router: {e}") from None


def bind_block(host: str, offsets: Sequence[int], ok: Callable[[int], bool] = lambda p: True,
               tries: int = 50) -> tuple[int, list[socket.socket]]:
    """UDP sockets bound to ``host:base + k`` for each ``k`` of ``offsets`` (the first port
    picked by the kernel, the others next to it), where ``ok(base)`` holds; ``(base, sockets)``
    in the order of ``offsets``."""
    require_loopback("host", host)
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    for _ in range(tries):
        first = socket.socket(fam, socket.SOCK_DGRAM)
        first.bind((host, 0))
        base = int(first.getsockname()[1]) - offsets[0]
        socks = [first]
        try:
            if base < 1024 or base + max(offsets) > 65535 or not ok(base):
                raise OSError("unsuitable")
            for k in offsets[1:]:
                s = socket.socket(fam, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind((host, base + k))
        except OSError:
            for s in socks:
                s.close()
            continue
        for s in socks:
            s.setblocking(False)
        return base, socks
    raise MeshError(f"no free block of UDP ports {list(offsets)} (+ base) on {host}")


@dataclass
class RelayCounts:
    """What a :class:`GcsRelay` carried."""

    to_zenoh: int = 0  # datagrams from its vehicles published on their out keys
    to_vehicles: int = 0  # datagrams from in keys sent to a vehicle
    malformed: int = 0  # datagrams from a vehicle port that are no MAVLink frame
    foreign: int = 0  # datagrams whose sysid is none of this relay's vehicles
    per_vehicle_in: dict[str, int] = field(default_factory=dict)  # "net/sysid" -> datagrams


class _Pump:
    """What the relay and the bridge share: a thread pumping between UDP sockets and a Zenoh
    session; :meth:`stop` (or leaving ``with``) ends the thread, then closes the session and
    the sockets."""

    _stop: threading.Event
    _thread: threading.Thread | None
    _session: zenoh.Session | None
    _socks: Mapping[Any, socket.socket]

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        _OPEN.discard(self)  # type: ignore[arg-type]
        if self._session is not None:
            sess, self._session = self._session, None
            sess.close()  # type: ignore[no-untyped-call]
        for s in self._socks.values():
            s.close()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class GcsRelay(_Pump):
    """The ground-station links of this process's vehicles onto Zenoh.

    ``vehicles``: ``{(net, sysid): the vehicle's ground-station endpoint}`` (where it listens,
    ``ports.gcs_local``). Binds one UDP port per network of its vehicles on ``host``, at
    :attr:`base_port` + net (``base_ok(base)``: whether a base is acceptable, e.g. outside
    the fleet's other port ranges); the vehicles of network ``net`` must send to
    ``base_port + net``. Joins ``router`` as a Zenoh client. :meth:`start` runs its thread,
    :meth:`stop` (or ``with``) ends it and closes the session and the sockets."""

    def __init__(self, fleet: str, router: str, vehicles: Mapping[tuple[int, int], Endpoint], *,
                 host: str = "127.0.0.1", base_ok: Callable[[int], bool] = lambda p: True) -> None:
        self.fleet = check_fleet(fleet)
        if not vehicles:
            raise ConfigError("vehicles = {}: a relay needs at least one vehicle")
        self.vehicles = dict(vehicles)
        cfg = _client_config(router)
        nets = sorted({n for n, _ in self.vehicles})
        self.base_port, socks = bind_block(host, nets, base_ok)
        self._socks = dict(zip(nets, socks, strict=True))
        self.counts = RelayCounts()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._session: zenoh.Session | None = None
        try:
            sess = _open_session(cfg, f"ground-station relay, client of {router}")
        except BaseException:
            for sk in socks:
                sk.close()
            raise
        self._session = sess
        _OPEN.add(self)
        try:
            drop = zenoh.CongestionControl.DROP
            self._pubs = {k: sess.declare_publisher(out_key(fleet, *k), congestion_control=drop)
                          for k in self.vehicles}
            self._subs: list[tuple[int, int, Any]] = []
            for net in nets:
                for sysid in [0, *sorted(v for n, v in self.vehicles if n == net)]:
                    self._subs.append((net, sysid, sess.declare_subscriber(
                        in_key(fleet, net, sysid), zenoh.handlers.RingChannel(RING))))
        except zenoh.ZError as exc:
            self.stop()
            raise MeshError(f"ground-station relay: cannot declare its keys: {exc}") from exc

    def start(self) -> GcsRelay:
        self._thread = threading.Thread(target=self._run, name="gcs-relay", daemon=True)
        self._thread.start()
        return self

    def _send(self, net: int, data: bytes, to: Endpoint) -> None:
        with contextlib.suppress(OSError):
            self._socks[net].sendto(data, (to.host, to.port))

    def _run(self) -> None:
        c = self.counts
        by_fd = {s.fileno(): (net, s) for net, s in self._socks.items()}
        fds = list(by_fd)
        while not self._stop.is_set():
            try:
                r, _, _ = select.select(fds, [], [], POLL_S)
            except (OSError, ValueError):
                return
            for fd in r:
                net, sock = by_fd[fd]
                while True:
                    try:
                        data = sock.recv(MAX_DATAGRAM)
                    except (BlockingIOError, InterruptedError):
                        break
                    except OSError:  # ICMP port unreachable from an earlier send (reported
                        break  # once); the rest waits for the next select
                    sysid = frame_sysid(data)
                    if sysid is None:
                        c.malformed += 1
                        continue
                    pub = self._pubs.get((net, sysid))
                    if pub is None:
                        c.foreign += 1
                        continue
                    try:
                        pub.put(data)
                    except zenoh.ZError:
                        return  # the session is closing
                    c.to_zenoh += 1
            for net, sysid, sub in self._subs:
                while (smp := sub.try_recv()) is not None:
                    data = smp.payload.to_bytes()
                    targets = ([k for k in self.vehicles if k[0] == net] if sysid == 0
                               else [(net, sysid)])
                    for k in targets:
                        self._send(net, data, self.vehicles[k])
                        c.to_vehicles += 1
                        name = f"{k[0]}/{k[1]}"
                        c.per_vehicle_in[name] = c.per_vehicle_in.get(name, 0) + 1

    def stats(self) -> dict[str, Any]:
        c = self.counts
        return {"base_port": self.base_port, "vehicles": len(self.vehicles),
                "to_zenoh": c.to_zenoh, "to_vehicles": c.to_vehicles, "malformed": c.malformed,
                "foreign": c.foreign, "per_vehicle_in": dict(c.per_vehicle_in)}

    def __enter__(self) -> GcsRelay:
        return self.start()


@dataclass
class BridgeCounts:
    """What a :class:`GcsBridge` carried (datagrams to the ground station, frames back)."""

    to_gcs: int = 0  # datagrams from the vehicles' out keys re-emitted to the ground station
    to_vehicles: int = 0  # frames from the ground station put on a vehicle's in key
    malformed: int = 0  # frames (or bytes between frames) from the ground station pymavlink refused
    unknown_target: int = 0  # frames for a target_system no out key has shown
    other_vehicle: int = 0  # frames sent to one vehicle's address for another known vehicle
    bad_keys: int = 0  # samples on keys that are no vehicle's out key


class GcsBridge(_Pump):
    """Every vehicle of ``fleet`` (found by its ``out`` key, through ``router``) to a ground
    station on ``gcs_host:gcs_port + net``, and back.

    Each vehicle ``(net, sysid)`` gets its own UDP socket on ``gcs_host`` (a port picked by the
    kernel) from which its datagrams go to the ground station: the ground station sees one
    address per vehicle, as with PX4 SITL. Each frame the ground station sends to that address
    (parsed with pymavlink's ``all`` dialect) goes to that vehicle's ``in`` key when it is
    addressed to it, broadcast (``target_system`` 0) or has no target (HEARTBEAT): ground
    stations send their broadcasts to every vehicle address they know, as they do with PX4
    SITL, so each vehicle gets one copy. A frame for another vehicle that the bridge knows is
    dropped (``other_vehicle``): QGroundControl and pymavlink/MAVProxy's ``udpin`` write every
    datagram to every address, and the addressed vehicle gets its own copy on its own address
    (a SITL vehicle ignores the others too); one for a system id it has not seen is dropped
    as ``unknown_target``; what pymavlink cannot parse as ``malformed``.
    """

    def __init__(self, router: str, *, fleet: str = "fta", gcs_port: int = 14550,
                 gcs_host: str = "127.0.0.1",
                 on_vehicle: Callable[[int, int, int], None] | None = None) -> None:
        self.fleet = check_fleet(fleet)
        if isinstance(gcs_port, bool) or not isinstance(gcs_port, int) or not (
                1 <= gcs_port <= 65535):
            raise ConfigError(f"gcs_port = {gcs_port!r}: allowed range [1, 65535]")
        try:
            self.gcs_host = require_loopback("gcs_host", gcs_host)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        self.gcs_port = gcs_port
        self.on_vehicle = on_vehicle
        self.counts = BridgeCounts()
        self._fam = socket.AF_INET6 if ":" in gcs_host else socket.AF_INET
        self._socks: dict[tuple[int, int], socket.socket] = {}
        self._by_fd: dict[int, tuple[int, int]] = {}
        self._parsers: dict[tuple[int, int], Any] = {}
        self._pubs: dict[tuple[int, int], Any] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        from pymavlink.dialects.v20 import all as dialect

        self._dialect = dialect
        self._session: zenoh.Session | None = _open_session(
            _client_config(router), f"gcs-bridge, client of {router}")
        _OPEN.add(self)
        try:
            self._sub = self._session.declare_subscriber(
                out_wildcard(fleet), zenoh.handlers.RingChannel(RING * 4))
        except zenoh.ZError as exc:
            self.stop()
            raise MeshError(f"gcs-bridge: cannot subscribe {out_wildcard(fleet)}: {exc}") from exc

    @property
    def vehicles(self) -> list[tuple[int, int]]:
        """``(net, sysid)`` of every vehicle heard, sorted."""
        return sorted(self._socks)

    def _vehicle(self, key: tuple[int, int]) -> socket.socket:
        s = self._socks.get(key)
        if s is None:
            assert self._session is not None
            s = socket.socket(self._fam, socket.SOCK_DGRAM)
            s.bind((self.gcs_host, 0))
            s.setblocking(False)
            self._socks[key] = s
            self._by_fd[s.fileno()] = key
            p = self._dialect.MAVLink(None)
            p.robust_parsing = True
            self._parsers[key] = p
            self._pubs[key] = self._session.declare_publisher(in_key(self.fleet, *key))
            if self.on_vehicle is not None:
                self.on_vehicle(key[0], key[1], int(s.getsockname()[1]))
        return s

    def start(self) -> GcsBridge:
        self._thread = threading.Thread(target=self._run, name="gcs-bridge", daemon=True)
        self._thread.start()
        return self

    def _down(self) -> None:
        """The vehicles' datagrams to the ground station."""
        while (smp := self._sub.try_recv()) is not None:
            key = parse_out_key(str(smp.key_expr))
            if key is None:
                self.counts.bad_keys += 1
                continue
            s = self._vehicle(key)
            with contextlib.suppress(OSError):  # nobody listening yet: ICMP, ECONNREFUSED
                s.sendto(smp.payload.to_bytes(), (self.gcs_host, self.gcs_port + key[0]))
                self.counts.to_gcs += 1

    def _route(self, key: tuple[int, int], data: bytes) -> None:
        """One datagram the ground station sent to vehicle ``key``'s address."""
        c = self.counts
        p = self._parsers[key]
        try:
            msgs = p.parse_buffer(data) or []
        except Exception:  # pymavlink raises on some malformed input despite robust_parsing
            msgs = []
            c.malformed += 1
        if p.buf_len():  # a truncated frame: datagrams are parsed whole, one by one
            c.malformed += 1
            p.buf, p.buf_index = bytearray(), 0
        net, sysid = key
        known = {v for n, v in self._socks if n == net}
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                c.malformed += 1
                continue
            target = getattr(m, "target_system", None)
            if target in (None, 0, sysid):
                self._pubs[key].put(bytes(m.get_msgbuf()))
                c.to_vehicles += 1
            elif target in known:
                c.other_vehicle += 1
            else:
                c.unknown_target += 1

    def _up(self, timeout: float) -> None:
        fds = list(self._by_fd)
        try:
            r, _, _ = select.select(fds, [], [], timeout) if fds else ([], [], [])
        except (OSError, ValueError):
            return
        if not fds:
            self._stop.wait(timeout)
        for fd in r:
            key = self._by_fd[fd]
            s = self._socks[key]
            while True:
                try:
                    data = s.recv(MAX_DATAGRAM)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:  # ICMP port unreachable from an earlier send: no GCS yet
                    break  # (reported once); the rest waits for the next select
                self._route(key, data)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._down()
                self._up(POLL_S)
            except zenoh.ZError:
                return  # the session is closing

    def stats(self) -> dict[str, Any]:
        c = self.counts
        return {"vehicles": [f"{n}/{s}" for n, s in self.vehicles], "to_gcs": c.to_gcs,
                "to_vehicles": c.to_vehicles, "malformed": c.malformed,
                "unknown_target": c.unknown_target, "other_vehicle": c.other_vehicle,
                "bad_keys": c.bad_keys}

    def __enter__(self) -> GcsBridge:
        return self.start()

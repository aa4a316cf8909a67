"""Zenoh backend of the neighbour mesh (eclipse-zenoh 1.x).

Keys (``<fleet>`` a single chunk of ``[A-Za-z0-9_-]``, ``<id>`` the agent id in decimal):

* ``fta/<fleet>/agent/<id>/state`` -- the agent's state, one put per publish;
* ``fta/<fleet>/agent/<id>/alive`` -- the agent's liveliness token, declared on attach and
  withdrawn when its session closes or dies.

Payload of a state sample: 40 bytes, little-endian, ``struct`` format ``<BBHIq3d``::

    offset size  field
      0     1    version   = 1
      1     1    flags     = 0 (reserved; anything else is rejected)
      2     2    sender    agent id, u16; must equal <id> of the key
      4     4    seq       per-agent message counter, u32, wraps around
      8     8    tick      publisher's controller tick, i64
     16    24    x         axis-angle, 3 x float64, rad, |x| < pi

A received sample that is not exactly this is dropped and counted, never raised: ``length``
(not 40 bytes), ``version``, ``flags``, ``sender`` (payload sender differs from the key),
``delete`` (a DELETE sample on a state key), plus the base checks ``nonfinite``, ``range``,
``duplicate``, ``out_of_order`` (see :mod:`bridge.mesh.base`).

Transport rules, all set by :class:`ZenohConfig` and not overridable: multicast scouting off,
gossip off, explicit ``tcp/HOST:PORT`` endpoints only, with IP literals (loopback,
``tcp/127.0.0.1:PORT`` or ``tcp/[::1]:PORT``, by default and in every test; another unicast
address when a user names it, never 0.0.0.0 / ``::``: :func:`check_endpoint`; Zenoh's default
listen endpoint binds every interface, so listen endpoints are always written, possibly empty),
a short link lease (default 500 ms, keep-alive every lease/4): a peer whose process dies is seen
gone within milliseconds (its TCP connection closes), a frozen one only when its lease expires.
Zenoh 1.x peers do not relay for each other: in ``peer`` mode each agent's session connects to
the sessions of its graph neighbours; in ``client`` mode every session connects to one router
(:func:`run_router`, a Python session in router mode; no ``zenohd`` needed).

Reception is polled: one subscriber per neighbour on its exact state key (never a wildcard) and
one liveliness subscriber per neighbour, each with a ring channel (drop oldest, never blocks
Zenoh's threads), drained with ``try_recv`` in the caller's thread. No Python callbacks run on
Zenoh threads (they would contend for the GIL with a busy control loop). Samples from this
session are not looped back (``Locality.REMOTE``); agents served by one bus are delivered
locally by the base class. Batching stays on (``transport/link/tx/queue/batching``).

Every session is closed by :meth:`ZenohBus.close` (also on ``with`` exit); as a safety net an
``atexit`` hook closes buses still open at interpreter exit.
"""

from __future__ import annotations

import atexit
import ipaddress
import json
import re
import struct
import weakref
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import zenoh

from bridge.mesh.base import EXACT, ConfigError, MeshError, NeighbourBus, Vec3, check_int
from bridge.mesh.registry import MeshSite

PAYLOAD = struct.Struct("<BBHIq3d")
PAYLOAD_SIZE = PAYLOAD.size  # 40
VERSION = 1

LENGTH = "length"
BAD_VERSION = "version"
FLAGS = "flags"
SENDER = "sender"
DELETE = "delete"

_FLEET_RE = re.compile(r"[A-Za-z0-9_-]+\Z")
_ENDPOINT_RE = re.compile(r"tcp/(?:\[(?P<v6>[^\]]*)\]|(?P<v4>[0-9.]+)):(?P<port>[0-9]{1,5})\Z")
_MODES = ("peer", "client")
_CONGESTION = ("drop", "block")


def check_fleet(fleet: object) -> str:
    """Return ``fleet`` if it is a valid single key chunk; else raise :class:`ConfigError`."""
    if not isinstance(fleet, str) or not _FLEET_RE.match(fleet):
        raise ConfigError(f"fleet = {fleet!r}: allowed: non-empty [A-Za-z0-9_-]")
    return fleet


def state_key(fleet: str, agent: int) -> str:
    return f"fta/{fleet}/agent/{agent}/state"


def alive_key(fleet: str, agent: int) -> str:
    return f"fta/{fleet}/agent/{agent}/alive"


_EP_ALLOWED = ("'tcp/HOST:PORT', HOST an IPv4 literal or an IPv6 literal in brackets (e.g. "
               "tcp/127.0.0.1:7447, tcp/[::1]:7447, tcp/192.0.2.10:7447, tcp/[2001:db8::1]:7447), "
               "unicast (not multicast 224.0.0.0/4 or ff00::/8, not broadcast), PORT in "
               "[1, 65535], no options")


def check_endpoint(endpoint: object, field: str) -> str:
    """Return ``endpoint`` if it is ``tcp/HOST:PORT`` with an IP literal ``HOST`` (IPv6 in
    brackets) that is unicast, and ``1 <= PORT <= 65535``; else raise :class:`ConfigError`
    naming ``field`` and the value. Loopback is the default everywhere; another address is
    accepted because a user named it (:func:`is_loopback_endpoint` tells them apart). The
    unspecified address (``tcp/0.0.0.0:PORT``, ``tcp/[::]:PORT``) is refused to listen on too:
    it binds every interface, and endpoints stay explicit (name the interface's address). Host
    names are refused: no name is looked up (see :mod:`bridge.net`)."""
    if not isinstance(endpoint, str):
        raise ConfigError(f"{field} = {endpoint!r}: expected a string {_EP_ALLOWED}")
    m = _ENDPOINT_RE.match(endpoint)
    if m is None:
        raise ConfigError(f"{field} = {endpoint!r}: expected {_EP_ALLOWED}")
    host = m.group("v4") if m.group("v4") is not None else m.group("v6")
    try:
        addr = ipaddress.ip_address(host)
    except ValueError as exc:
        raise ConfigError(f"{field} = {endpoint!r}: {host!r} is not an IP address; "
                          f"expected {_EP_ALLOWED}") from exc
    if (m.group("v6") is not None) != (addr.version == 6):
        raise ConfigError(f"{field} = {endpoint!r}: an IPv6 address goes in brackets, an IPv4 "
                          f"one without; expected {_EP_ALLOWED}")
    if addr.is_multicast:
        raise ConfigError(f"{field} = {endpoint!r}: {host} is a multicast address; "
                          f"expected {_EP_ALLOWED}")
    if addr == ipaddress.ip_address("255.255.255.255"):
        raise ConfigError(f"{field} = {endpoint!r}: {host} is the broadcast address; "
                          f"expected {_EP_ALLOWED}")
    if addr.is_unspecified:
        raise ConfigError(f"{field} = {endpoint!r}: {host} is the unspecified address (every "
                          "interface: name the interface's own address); "
                          f"expected {_EP_ALLOWED}")
    port = int(m.group("port"))
    if not 1 <= port <= 65535:
        raise ConfigError(f"{field} = {endpoint!r}: port {port}; allowed range [1, 65535]")
    return endpoint


def endpoint_host(endpoint: str) -> str:
    """The address of a checked endpoint ``tcp/HOST:PORT`` (without brackets)."""
    m = _ENDPOINT_RE.match(endpoint)
    if m is None:
        raise ConfigError(f"endpoint = {endpoint!r}: expected {_EP_ALLOWED}")
    return str(m.group("v4") if m.group("v4") is not None else m.group("v6"))


def is_loopback_endpoint(endpoint: str) -> bool:
    """Whether a checked endpoint ``tcp/HOST:PORT`` is on loopback (127.0.0.0/8 or ``::1``)."""
    return ipaddress.ip_address(endpoint_host(endpoint)).is_loopback


def endpoint(port: int, host: str = "127.0.0.1") -> str:
    """``tcp/127.0.0.1:PORT`` (or ``tcp/[::1]:PORT`` for ``host='::1'``), checked."""
    h = f"[{host}]" if ":" in host else host
    return check_endpoint(f"tcp/{h}:{port}", "endpoint")


def _endpoints(value: object, field: str) -> tuple[str, ...]:
    if isinstance(value, str) or not isinstance(value, (list, tuple)):
        raise ConfigError(f"{field} = {value!r}: expected a list of endpoints")
    return tuple(check_endpoint(e, f"{field}[{k}]") for k, e in enumerate(value))


def _base_config(mode: str, listen: Sequence[str], connect: Sequence[str], lease_ms: int,
                 keep_alive: int, batching: bool, retry_ms: int) -> zenoh.Config:
    settings: dict[str, Any] = {
        "mode": mode,
        "listen/endpoints": list(listen),
        "connect/endpoints": list(connect),
        "connect/retry": {"period_init_ms": retry_ms, "period_max_ms": max(retry_ms, 1000),
                          "period_increase_factor": 2},
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        "scouting/delay": 0,  # don't wait at open for neighbours not up yet
        "transport/link/tx/lease": lease_ms,
        "transport/link/tx/keep_alive": keep_alive,
        "transport/link/tx/queue/batching/enabled": batching,
        "adminspace/enabled": False,
        "plugins_loading/enabled": False,
    }
    cfg = zenoh.Config()
    for key, val in settings.items():
        cfg.insert_json5(key, json.dumps(val))
    return cfg


@dataclass(frozen=True)
class ZenohConfig:
    """Transport settings of one :class:`ZenohBus` session (checked on construction).

    mode
        ``"peer"``: listen on ``listen`` and connect to the neighbours' sessions in ``connect``;
        ``"client"``: connect to a router (``connect``), listen on nothing.
    listen, connect
        Endpoints ``tcp/HOST:PORT`` (:func:`check_endpoint`): loopback by default, another
        unicast address when named explicitly.
    lease_ms
        Link lease, ms: a silent (frozen) peer is dropped after this; in [50, 60000].
    keep_alive
        Keep-alive messages per lease, in [1, 32].
    batching
        Zenoh's tx batching (on by default).
    express
        Publish each state without waiting for a batch (lower latency under load).
    congestion
        ``"drop"`` (real time: a congested link drops) or ``"block"`` (lockstep: never lose).
    connect_retry_ms
        First retry period for connect endpoints that are not up yet, ms, in [10, 10000].
    """

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    lease_ms: int = 500
    keep_alive: int = 4
    batching: bool = True
    express: bool = False
    congestion: str = "drop"
    connect_retry_ms: int = 50

    def __post_init__(self) -> None:
        if self.mode not in _MODES:
            raise ConfigError(f"mode = {self.mode!r}: allowed: {', '.join(_MODES)}")
        listen = _endpoints(self.listen, "listen")
        connect = _endpoints(self.connect, "connect")
        object.__setattr__(self, "listen", listen)
        object.__setattr__(self, "connect", connect)
        if self.mode == "client":
            if listen:
                raise ConfigError(f"listen = {listen!r}: a client listens on nothing; "
                                  "use mode='peer' or drop listen")
            if not connect:
                raise ConfigError("connect = (): a client needs the router's endpoint")
        check_int(self.lease_ms, "lease_ms", 50, 60000)
        check_int(self.keep_alive, "keep_alive", 1, 32)
        check_int(self.connect_retry_ms, "connect_retry_ms", 10, 10000)
        for name in ("batching", "express"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name} = {getattr(self, name)!r}: expected True or False")
        if self.congestion not in _CONGESTION:
            raise ConfigError(f"congestion = {self.congestion!r}: allowed: {', '.join(_CONGESTION)}")

    @classmethod
    def peer(cls, port: int, neighbour_ports: Sequence[int] = (), **kw: Any) -> ZenohConfig:
        """Peer listening on ``tcp/127.0.0.1:port``, connecting to the given neighbour ports."""
        return cls(mode="peer", listen=(endpoint(port),),
                   connect=tuple(endpoint(p) for p in neighbour_ports), **kw)

    @classmethod
    def client(cls, router_port: int, **kw: Any) -> ZenohConfig:
        """Client of the router at ``tcp/127.0.0.1:router_port``."""
        return cls(mode="client", connect=(endpoint(router_port),), **kw)

    def to_zenoh(self) -> zenoh.Config:
        """The complete ``zenoh.Config`` (every loopback rule written explicitly)."""
        return _base_config(self.mode, self.listen, self.connect, self.lease_ms, self.keep_alive,
                            self.batching, self.connect_retry_ms)


def encode_state(sender: int, seq: int, tick: int, x: Vec3) -> bytes:
    """The 40-byte payload (``seq`` is reduced modulo 2**32)."""
    return PAYLOAD.pack(VERSION, 0, sender, seq & 0xFFFFFFFF, tick, x[0], x[1], x[2])


class PayloadError(MeshError, ValueError):
    """A state payload is malformed; ``kind`` is the counter it goes to."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


def decode_state(data: bytes) -> tuple[int, int, int, Vec3]:
    """``(sender, seq, tick, x)`` from a payload, or :class:`PayloadError` (length, version,
    flags). The state itself (finite, ``|x| < pi``) is checked by the bus."""
    if len(data) != PAYLOAD_SIZE:
        raise PayloadError(LENGTH, f"payload of {len(data)} bytes; expected {PAYLOAD_SIZE}")
    version, flags, sender, seq, tick, x0, x1, x2 = PAYLOAD.unpack(data)
    if version != VERSION:
        raise PayloadError(BAD_VERSION, f"payload version {version}; expected {VERSION}")
    if flags != 0:
        raise PayloadError(FLAGS, f"payload flags {flags:#04x}; expected 0")
    return sender, seq, tick, (x0, x1, x2)


_OPEN: weakref.WeakSet[ZenohBus] = weakref.WeakSet()
_ROUTERS: weakref.WeakSet[Router] = weakref.WeakSet()


@atexit.register
def _close_all() -> None:  # safety net: an open session must not outlive the interpreter
    for bus in list(_OPEN):
        bus.close()
    for r in list(_ROUTERS):
        r.close()


def _open_session(cfg: zenoh.Config, what: str) -> zenoh.Session:
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        raise MeshError(f"cannot open Zenoh session ({what}): {exc}") from exc


class ZenohBus(NeighbourBus):
    """Neighbour mesh over Zenoh: one session per bus.

    Parameters
    ----------
    fleet
        Fleet name, the second chunk of every key.
    config
        :class:`ZenohConfig` (peer or client mode, endpoints, lease).
    ring_capacity
        Samples buffered per neighbour between two polls (oldest dropped first).
    """

    codec = EXACT
    max_agent_id = 65535
    seq_bits = 32
    tick_bits = None

    def __init__(self, fleet: str, config: ZenohConfig, *, ring_capacity: int = 16) -> None:
        super().__init__()
        self.fleet = check_fleet(fleet)
        if not isinstance(config, ZenohConfig):
            raise ConfigError(f"config = {config!r}: expected a ZenohConfig")
        self.config = config
        self._ring = check_int(ring_capacity, "ring_capacity", 1, 1 << 16)
        self._session = _open_session(config.to_zenoh(), f"mode {config.mode}, listen "
                                      f"{list(config.listen)}, connect {list(config.connect)}")
        _OPEN.add(self)
        self._pubs: dict[int, zenoh.Publisher] = {}
        self._tokens: dict[int, zenoh.LivelinessToken] = {}
        self._subs: dict[int, Any] = {}
        self._lsubs: dict[int, Any] = {}
        self._remote_subs: list[tuple[int, Any]] = []
        self._remote_lsubs: list[tuple[int, Any]] = []
        cc = config.congestion
        self._cc = zenoh.CongestionControl.BLOCK if cc == "block" else zenoh.CongestionControl.DROP

    @property
    def session(self) -> zenoh.Session:
        """The bus's Zenoh session (for other keys of the fleet on the same links, e.g. the
        start agreement of :mod:`bridge.mesh.zenoh_sync`; closed with the bus)."""
        return self._session

    def _attach_hook(self, agent: int, neighbours: tuple[int, ...]) -> None:
        s = self._session
        try:
            self._pubs[agent] = s.declare_publisher(
                state_key(self.fleet, agent), congestion_control=self._cc,
                express=self.config.express, reliability=zenoh.Reliability.RELIABLE)
            local = set(self._locals) | {agent}
            # an agent served by this bus is delivered locally by the base class: no Zenoh
            # subscription to it (one would also make its publisher "matched" for nothing)
            for stale in (self._subs.pop(agent, None), self._lsubs.pop(agent, None)):
                if stale is not None:
                    stale.undeclare()
            for n in neighbours:
                if n not in self._subs and n not in local:
                    self._subs[n] = s.declare_subscriber(
                        state_key(self.fleet, n), zenoh.handlers.RingChannel(self._ring),
                        allowed_origin=zenoh.Locality.REMOTE)
                    self._lsubs[n] = s.liveliness().declare_subscriber(
                        alive_key(self.fleet, n), zenoh.handlers.RingChannel(self._ring),
                        history=True)
            self._tokens[agent] = s.liveliness().declare_token(alive_key(self.fleet, agent))
        except zenoh.ZError as exc:
            raise MeshError(f"cannot declare agent {agent} on Zenoh: {exc}") from exc
        self._remote_subs = list(self._subs.items())
        self._remote_lsubs = list(self._lsubs.items())

    def _transmit(self, agent: int, seq: int, tick: int, x: Vec3) -> None:
        self._transmit_many(((agent, seq, tick, x),))

    def _transmit_many(self, batch: Sequence[tuple[int, int, int, Vec3]]) -> None:
        pubs = self._pubs
        try:
            for agent, seq, tick, x in batch:
                pubs[agent].put(encode_state(agent, seq, tick, x))
        except zenoh.ZError as exc:
            raise MeshError(f"Zenoh put failed: {exc}") from exc

    def _pump(self) -> None:
        put = zenoh.SampleKind.PUT
        for n, ls in self._remote_lsubs:
            while (s := ls.try_recv()) is not None:
                self._set_alive(n, s.kind == put)
        for n, sub in self._remote_subs:
            while (s := sub.try_recv()) is not None:
                if s.kind != put:
                    self._reject(DELETE)
                    continue
                try:
                    sender, seq, tick, x = decode_state(s.payload.to_bytes())
                except PayloadError as exc:
                    self._reject(exc.kind)
                    continue
                if sender != n:
                    self._reject(SENDER)
                    continue
                self._receive(sender, seq, tick, x)

    def _close_hook(self) -> None:
        _OPEN.discard(self)
        self._pubs.clear()
        self._subs.clear()
        self._lsubs.clear()
        self._tokens.clear()
        self._session.close()  # type: ignore[no-untyped-call]


def open_bus(site: MeshSite) -> ZenohBus:
    """The registry's factory: a worker's session, a peer listening on ``site.listen`` and
    connected to ``site.connect`` when it has a listen address, else a client of
    ``site.router``. Lockstep must not lose a state (a lost one stalls the fleet): block on
    congestion; and a peer waits for each state, so it goes out at once (express, no
    batching). Real time prefers the newest state to an old one: drop, and batch."""
    cc = "drop" if site.realtime else "block"
    express = not site.realtime
    if site.listen is not None:  # peer mode: listen here, connect to the neighbour workers
        peers = tuple(f"tcp/{p}" for p in site.connect)
        return ZenohBus(site.fleet, ZenohConfig(mode="peer", listen=(f"tcp/{site.listen}",),
                                                connect=peers, congestion=cc, express=express))
    if site.router is None:
        raise ConfigError("router = None, listen = None: a Zenoh bus needs a router's endpoint "
                          "(tcp/127.0.0.1:PORT) or an address to listen on (127.0.0.1:PORT)")
    return ZenohBus(site.fleet, ZenohConfig(mode="client", listen=(), connect=(site.router,),
                                            congestion=cc, express=express))


class Router:
    """A Zenoh session in router mode (see :func:`run_router`)."""

    def __init__(self, listen: tuple[str, ...], lease_ms: int, connect: tuple[str, ...] = ()) -> None:
        self.listen = listen
        self.connect = connect  #: other routers this one connects to (routers relay between them)
        self.lease_ms = lease_ms
        self._session: zenoh.Session | None = _open_session(
            _base_config("router", listen, connect, lease_ms, 4, True, 50),
            f"router on {list(listen)}" + (f", connected to {list(connect)}" if connect else ""))
        _ROUTERS.add(self)

    def close(self) -> None:
        if self._session is not None:
            _ROUTERS.discard(self)
            self._session.close()  # type: ignore[no-untyped-call]
            self._session = None

    @property
    def closed(self) -> bool:
        return self._session is None


@contextmanager
def run_router(listen: str | Sequence[str], *, lease_ms: int = 500,
               connect: str | Sequence[str] = ()) -> Iterator[Router]:
    """Run a Zenoh router in this process for the duration of the ``with`` block.

    ``listen``: one endpoint or several, each ``tcp/HOST:PORT`` (:func:`check_endpoint`;
    loopback unless the caller names another address).
    ``connect``: other routers' endpoints (same form) this one connects to: Zenoh routers
    route between each other, so clients of either reach the clients of both (one router per
    rack or site, connected to the others: docs/hosts.md).
    Multicast scouting and gossip are off; clients connect to it explicitly
    (:meth:`ZenohConfig.client`).
    """
    eps = _endpoints((listen,) if isinstance(listen, str) else tuple(listen), "listen")
    if not eps:
        raise ConfigError("listen = (): a router needs at least one endpoint")
    others = _endpoints((connect,) if isinstance(connect, str) else tuple(connect), "connect")
    same = sorted(set(eps) & set(others))
    if same:
        raise ConfigError(f"connect = {same[0]!r}: allowed: another router's endpoint (this "
                          "router listens there)")
    check_int(lease_ms, "lease_ms", 50, 60000)
    router = Router(eps, lease_ms, others)
    try:
        yield router
    finally:
        router.close()


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m bridge.mesh.zenoh_bus router --listen tcp/127.0.0.1:7447 [--lease-ms 500]``:
    run a router process until SIGINT or SIGTERM (prints ``ready`` once listening)."""
    import argparse
    import signal
    import threading

    ap = argparse.ArgumentParser(prog="python -m bridge.mesh.zenoh_bus",
                                 description="Zenoh router for the fleet mesh (explicit "
                                 "endpoints; multicast scouting off).")
    sub = ap.add_subparsers(dest="command", required=True)
    rp = sub.add_parser("router", help="run a router until SIGINT/SIGTERM")
    rp.add_argument("--listen", action="append", required=True,
                    help="endpoint tcp/127.0.0.1:PORT (repeatable)")
    rp.add_argument("--lease-ms", type=int, default=500)
    rp.add_argument("--connect", action="append", default=[],
                    help="another router's endpoint tcp/127.0.0.1:PORT to connect to (repeatable)")
    args = ap.parse_args(argv)
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    try:
        with run_router(args.listen, lease_ms=args.lease_ms, connect=args.connect) as router:
            print(f"ready: router listening on {' '.join(router.listen)}"
                  + (f", connecting to {' '.join(router.connect)}" if router.connect else ""),
                  flush=True)
            while not stop.wait(0.2):
                pass
    except ConfigError as exc:
        ap.error(str(exc))
    return 0


__all__ = [
    "PAYLOAD",
    "PAYLOAD_SIZE",
    "VERSION",
    "PayloadError",
    "Router",
    "ZenohBus",
    "ZenohConfig",
    "alive_key",
    "check_endpoint",
    "check_fleet",
    "decode_state",
    "encode_state",
    "endpoint",
    "endpoint_host",
    "is_loopback_endpoint",
    "main",
    "open_bus",
    "run_router",
    "state_key",
]


if __name__ == "__main__":
    raise SystemExit(main())

"""UDP endpoints: loopback by default, any explicit unicast address on request.

Every default of this project binds and sends on the loopback interface (127.0.0.0/8 or
``::1``). A user may name another unicast address explicitly (a ground station on another
host): :func:`check_host` accepts it and refuses, before a socket exists and with the field and
value named, what is never a place to send a vehicle's frames: multicast (224.0.0.0/4,
ff00::/8), the limited broadcast 255.255.255.255, the unspecified address as a destination
(0.0.0.0 / ``::``, allowed as a local bind only), and text that is not an IP literal.
A subnet-directed broadcast (e.g. 192.0.2.255 on a /24) cannot be told apart from a unicast
address without the interface's netmask; the kernel refuses to send to one anyway, since no
socket here sets ``SO_BROADCAST`` (``EACCES``).

Host names are refused (``localhost`` excepted: 127.0.0.1): checking one would need a name
lookup, possibly off this machine, and what the lookup returns can change between the check
and the connect; an IP literal is what is checked, printed, recorded and used.
"""

from __future__ import annotations

import contextlib
import ipaddress
import socket
from dataclasses import dataclass

__all__ = ["Endpoint", "UdpLink", "check_host", "free_udp_port", "is_loopback", "port_in_use",
           "require_loopback"]

_ALLOWED = ("an IPv4 or IPv6 literal (e.g. 127.0.0.1, ::1, 192.0.2.10, 2001:db8::1), unicast: "
            "not multicast (224.0.0.0/4, ff00::/8), not broadcast (255.255.255.255)")


def _host_problem(host: object, unspecified: bool) -> str | None:
    """What is wrong with ``host`` as an address (None: nothing)."""
    if not isinstance(host, str):
        return "is not a string"
    try:
        ip = ipaddress.ip_address("127.0.0.1" if host == "localhost" else host)
    except ValueError:
        return "is not an IP address (host names are not looked up)"
    if ip.is_multicast:
        return "is a multicast address"
    if isinstance(ip, ipaddress.IPv4Address) and ip == ipaddress.IPv4Address("255.255.255.255"):
        return "is the broadcast address"
    if ip.is_unspecified and not unspecified:
        return "is the unspecified address (nothing to send to)"
    return None


def check_host(field: str, host: object, *, unspecified: bool = False) -> str:
    """``host`` as an IP literal (``localhost`` -> ``127.0.0.1``) if it is a unicast address,
    else ``ValueError`` naming ``field`` and the value. ``unspecified``: also accept 0.0.0.0 /
    ``::`` (a local bind on every interface; never a destination)."""
    problem = _host_problem(host, unspecified)
    if problem is not None:
        raise ValueError(f"{field} = {host!r} {problem}; allowed: {_ALLOWED}")
    assert isinstance(host, str)
    return "127.0.0.1" if host == "localhost" else host


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an IP literal, or ``localhost``) is a loopback address."""
    try:
        return ipaddress.ip_address("127.0.0.1" if host == "localhost" else host).is_loopback
    except ValueError:
        return False


def require_loopback(field: str, host: str) -> str:
    """Return ``host`` if it is a loopback address, else raise ``ValueError`` naming ``field``
    (for what this project itself picks: free ports, tests)."""
    h = "127.0.0.1" if host == "localhost" else host
    try:
        ip = ipaddress.ip_address(h)
    except ValueError:
        raise ValueError(f"{field} = {host!r} is not an IP address; allowed: 127.0.0.1 or ::1 "
                         "(loopback only)") from None
    if not ip.is_loopback:
        raise ValueError(f"{field} = {host!r} is not a loopback address; allowed: 127.0.0.0/8 or "
                         "::1")
    return h


@dataclass(frozen=True)
class Endpoint:
    """A validated ``host:port``: ``host`` an IP literal, unicast or (a local bind only) the
    unspecified address; see :func:`check_host`. Constructing one opens nothing."""

    host: str
    port: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "host", check_host("host", self.host, unspecified=True))
        if isinstance(self.port, bool) or not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ValueError(f"port = {self.port!r}; allowed: integer in [0, 65535]")

    @classmethod
    def parse(cls, text: str, *, field: str = "endpoint", remote: bool = True) -> Endpoint:
        """``"127.0.0.1:14550"``, ``"[::1]:14550"``, ``"192.0.2.10:14550"`` or
        ``"[2001:db8::1]:14550"``; ``remote``: a destination (the unspecified address is
        refused)."""
        syntax = "HOST:PORT (IPv6 as [HOST]:PORT), PORT an integer in [1, 65535]"
        t = text.strip()
        bracketed = t.startswith("[")
        if bracketed:
            host, _, rest = t[1:].partition("]")
            port_s = rest.removeprefix(":")
        else:
            host, _, port_s = t.rpartition(":")
        try:
            port = int(port_s)
        except ValueError:
            raise ValueError(f"{field} = {text!r}; allowed: {syntax}") from None
        if not 1 <= port <= 65535:
            raise ValueError(f"{field} = {text!r}: port {port}; allowed: {syntax}")
        problem = _host_problem(host, not remote)
        if problem is None and bracketed != (":" in host):
            problem = "is not bracketed as it should be (IPv6 only, and always, in brackets)"
        if problem is not None:
            raise ValueError(f"{field} = {text!r}: {host!r} {problem}; allowed: {_ALLOWED}")
        return cls(check_host(field, host, unspecified=not remote), port)

    @property
    def is_loopback(self) -> bool:
        return is_loopback(self.host)

    @property
    def family(self) -> int:
        return socket.AF_INET6 if ":" in self.host else socket.AF_INET

    def __str__(self) -> str:
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port on ``host`` that was free a moment ago (bind to port 0 and release)."""
    require_loopback("host", host)
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(fam, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def port_in_use(host: str, port: int, kind: str) -> str | None:
    """Whether a socket of ``kind`` (``"udp"`` or ``"tcp"``) could bind ``host:port`` a moment
    ago: None if it could (it is bound and closed at once), else why not (the OS's words).

    Each protocol is probed as it is used: UDP as :class:`UdpLink` binds (no ``SO_REUSEADDR``,
    so a socket that holds the port, with or without it, makes the bind fail), TCP as a
    listener binds (``SO_REUSEADDR``, as servers such as Zenoh's set: a connection of a
    previous run in ``TIME_WAIT`` does not count, another listener does). A UDP socket on a
    port does not make that TCP port in use, nor the other way round."""
    if kind not in ("udp", "tcp"):
        raise ValueError(f"kind = {kind!r}; allowed: udp | tcp")
    fam = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(fam, socket.SOCK_DGRAM if kind == "udp" else socket.SOCK_STREAM) as s:
        if kind == "tcp":
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as e:
            return e.strerror or str(e)
    return None


class UdpLink:
    """A non-blocking UDP socket bound to ``local``; sends to ``remote`` or, when ``remote`` is
    None, to whoever last sent to it (the way a ground station answers a vehicle)."""

    def __init__(self, local: Endpoint, remote: Endpoint | None = None) -> None:
        if remote is not None and ipaddress.ip_address(remote.host).is_unspecified:
            raise ValueError(f"remote = {remote}: the unspecified address is nothing to send to")
        if remote is not None and remote.family != local.family:
            raise ValueError(f"remote = {remote} and local = {local} are of different IP families")
        self.local = local
        self.remote = remote
        self._peer: tuple[str, int] | None = (remote.host, remote.port) if remote else None
        self.sock = socket.socket(local.family, socket.SOCK_DGRAM)
        try:
            self.sock.bind((local.host, local.port))
        except OSError as e:
            self.sock.close()
            raise ValueError(f"cannot bind UDP {local}: {e.strerror}") from None
        self.sock.setblocking(False)
        self.sent = 0
        self.received = 0
        self.send_errors = 0

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def fileno(self) -> int:
        """The socket's descriptor, for ``select``/``poll``/``epoll`` (reads stay with this
        link: :meth:`recv_all`, :meth:`recv_one`)."""
        return self.sock.fileno()

    def set_buffer_sizes(self, nbytes: int) -> None:
        """Ask for ``nbytes`` of kernel receive and send buffer (best effort: Linux caps them
        at ``net.core.rmem_max`` / ``wmem_max``; a refusal leaves the size as it was)."""
        for opt in (socket.SO_RCVBUF, socket.SO_SNDBUF):
            with contextlib.suppress(OSError):
                self.sock.setsockopt(socket.SOL_SOCKET, opt, nbytes)

    def send_to(self, data: bytes, port: int) -> None:
        """Send ``data`` to ``port`` on this link's own (loopback) host, whoever the link's
        peer is (a test or fuzzer aiming at several ports from one socket). Unlike
        :meth:`send`, an error is raised: the caller sent on purpose."""
        self.sock.sendto(data, (self.local.host, port))
        self.sent += 1

    def send(self, data: bytes) -> None:
        if self._peer is None:
            return
        try:
            self.sock.sendto(data, self._peer)
            self.sent += 1
        except OSError:  # e.g. ECONNREFUSED reported for an earlier datagram: nobody listening yet
            self.send_errors += 1

    #: Largest datagram read whole (MAVLink frames are at most 280 bytes; ground stations send
    #: one per datagram). A larger one is cut, and its frames then fail their CRC (counted).
    MAX_DATAGRAM = 8192

    def recv_all(self, limit: int = 256) -> list[bytes]:
        """Every datagram waiting (at most ``limit``), without blocking."""
        out = []
        for _ in range(limit):
            try:
                data, addr = self.sock.recvfrom(self.MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ICMP port unreachable surfaced on a later recv
                continue
            if self.remote is None:
                self._peer = (addr[0], addr[1])
            out.append(data)
            self.received += 1
        return out

    def recv_one(self) -> bytes | None:
        """One waiting datagram, or None if there is none (never blocks)."""
        while True:
            try:
                data, addr = self.sock.recvfrom(self.MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return None
            except OSError:  # ICMP port unreachable surfaced on a later recv
                continue
            if self.remote is None:
                self._peer = (addr[0], addr[1])
            self.received += 1
            return data

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> UdpLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

"""Loopback audit: every socket a launched fleet's process tree opens stays on loopback.

Real fleets (``python -m fta_hil.cli fleet``) run as subprocesses over each transport that opens
sockets: the loopback mesh (MAVLink over UDP only), Zenoh peers, Zenoh with a router in the
launcher, and CAN (python-can ``virtual``, in-process). While each fleet runs, its process tree
(the launcher and every descendant, found through the ``ppid`` field of ``/proc/*/stat``) is
sampled several times: the socket inodes of ``/proc/<pid>/fd`` are mapped to the kernel's
tables of the process's network namespace (``/proc/<pid>/net/{tcp,tcp6,udp,udp6}``, plus
``raw``/``packet``/``unix``/``netlink`` to classify every other socket). Asserted:

* every TCP/UDP socket's local address is loopback (127.0.0.0/8, ``::1`` or a v4-mapped
  127.x); a wildcard bind (``0.0.0.0``/``::``) is a failure;
* every remote address is loopback; ``0.0.0.0``/``::`` as the remote (unconnected) is allowed
  for UDP and for a listening TCP socket only;
* no socket is bound to (or connected to) a multicast or broadcast address, and nothing is bound
  to the Zenoh scouting ports 7446/7447 off loopback. Multicast *membership*
  (``/proc/net/igmp``) is per interface, not per process, so it is not read; instead the Zenoh
  configurations the fleet builds (the workers' peer and client sessions, the launcher's
  router) are captured in-process and asserted to have multicast scouting and gossip off and
  only explicit loopback TCP endpoints;
* no raw or packet socket, and no socket the tables do not explain;
* the audit is not vacuous: every per-agent MAVLink UDP port of the fleet is seen, and Zenoh
  runs show a listening and an established loopback TCP socket.

The audit can fail: :func:`test_audit_flags_a_wildcard_bind` audits this test process itself,
finds the sockets it opened, and flags one whose table entry says ``0.0.0.0``. That entry is
rewritten on its way from ``/proc`` to the audit rather than made with a real wildcard bind,
because this project never binds off loopback, not even in a test.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from tests.helpers import FLEET_PORT_BASES, ROOT, free_fleet_ports, free_tcp_port, reaped

INET_TABLES = ("tcp", "tcp6", "udp", "udp6")
#: sockets that are not IP at all (local IPC, kernel messages): allowed, counted
LOCAL_TABLES = ("unix", "netlink")
#: sockets this project must never open
FORBIDDEN_TABLES = ("raw", "raw6", "packet", "udplite", "udplite6")
TCP_STATES = {
    "01": "ESTABLISHED", "02": "SYN_SENT", "03": "SYN_RECV", "04": "FIN_WAIT1", "05": "FIN_WAIT2",
    "06": "TIME_WAIT", "07": "CLOSE", "08": "CLOSE_WAIT", "09": "LAST_ACK", "0A": "LISTEN",
    "0B": "CLOSING", "0C": "NEW_SYN_RECV",
}
ZENOH_SCOUTING_PORTS = (7446, 7447)

Reader = Callable[[int, str], str]


# --------------------------------------------------------------------------- the audit helper


@dataclass(frozen=True)
class Sock:
    pid: int
    proto: str  # tcp | tcp6 | udp | udp6
    local: tuple[str, int]
    remote: tuple[str, int]
    state: str
    inode: int


@dataclass
class Snapshot:
    pids: list[int]
    socks: list[Sock] = field(default_factory=list)
    local_ipc: int = 0  # unix + netlink sockets
    forbidden: list[tuple[int, str, int]] = field(default_factory=list)  # (pid, table, inode)
    unknown: list[tuple[int, int]] = field(default_factory=list)  # (pid, inode)


def decode_addr(hexaddr: str) -> tuple[str, int]:
    """``0100007F:1F90`` -> ``('127.0.0.1', 8080)``; IPv6 likewise (``/proc`` prints each 32-bit
    word of the address in host byte order)."""
    host, port = hexaddr.split(":")
    raw = bytes.fromhex(host)
    if sys.byteorder == "little":
        raw = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))
    return str(ipaddress.ip_address(raw)), int(port, 16)


def parse_inet(proto: str, text: str) -> dict[int, tuple[tuple[str, int], tuple[str, int], str]]:
    """inode -> (local, remote, state) of a ``/proc/net/{tcp,tcp6,udp,udp6}`` table."""
    out = {}
    for line in text.splitlines()[1:]:
        f = line.split()
        if len(f) < 10:
            continue
        st = TCP_STATES.get(f[3], f[3]) if proto.startswith("tcp") else f[3]
        out[int(f[9])] = (decode_addr(f[1]), decode_addr(f[2]), st)
    return out


def parse_inodes(name: str, text: str) -> set[int]:
    """The inodes of any other ``/proc/net`` socket table (column found by its header)."""
    lines = text.splitlines()
    if not lines:
        return set()
    header = [h.lower() for h in lines[0].split()]
    # raw/udplite: the tcp/udp layout, whose header does not split like its rows
    col = 9 if name.startswith(("raw", "udplite")) else header.index("inode")
    return {int(f[col]) for f in (ln.split() for ln in lines[1:]) if len(f) > col}


def read_proc_net(pid: int, name: str) -> str:
    try:
        return (Path("/proc") / str(pid) / "net" / name).read_text()
    except FileNotFoundError:  # e.g. no IPv6 or no packet sockets in this kernel
        return ""


def descendants(root: int) -> list[int]:
    """``root`` and every live process descending from it."""
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [root]
    while todo:
        p = todo.pop()
        if p == root or (Path("/proc") / str(p)).exists():
            out.append(p)
        todo.extend(children.get(p, []))
    return sorted(set(out))


def socket_inodes(pid: int) -> set[int]:
    out = set()
    fd_dir = Path("/proc") / str(pid) / "fd"
    try:
        fds = list(fd_dir.iterdir())
    except OSError:  # the process is gone
        return out
    for fd in fds:
        try:
            target = os.readlink(fd)
        except OSError:  # closed meanwhile
            continue
        if target.startswith("socket:["):
            out.add(int(target[8:-1]))
    return out


def snapshot(pids: Iterable[int], read: Reader = read_proc_net) -> Snapshot:
    """Every socket ``pids`` hold, classified by the tables of their network namespace."""
    pids = list(pids)
    snap = Snapshot(pids)
    tables: dict[str, dict[str, Any]] = {}  # netns -> tables

    def load(pid: int) -> dict[str, Any]:
        t: dict[str, Any] = {n: parse_inet(n, read(pid, n)) for n in INET_TABLES}
        t["local"] = set().union(*(parse_inodes(n, read(pid, n)) for n in LOCAL_TABLES))
        t["forbidden"] = {n: parse_inodes(n, read(pid, n)) for n in FORBIDDEN_TABLES}
        return t

    for pid in pids:
        inodes = socket_inodes(pid)
        if not inodes:
            continue
        try:
            ns = os.readlink(f"/proc/{pid}/ns/net")
        except OSError:
            continue
        if ns not in tables:
            tables[ns] = load(pid)
        for attempt in (0, 1):
            t = tables[ns]
            left = set()
            for ino in inodes:
                hit = next(((n, t[n][ino]) for n in INET_TABLES if ino in t[n]), None)
                if hit is not None:
                    name, (loc, rem, st) = hit
                    snap.socks.append(Sock(pid, name, loc, rem, st, ino))
                elif ino in t["local"]:
                    snap.local_ipc += 1
                elif any(ino in s for s in t["forbidden"].values()):
                    table = next(n for n, s in t["forbidden"].items() if ino in s)
                    snap.forbidden.append((pid, table, ino))
                else:
                    left.add(ino)
            if not left:
                break
            # opened after the tables were read? read them again, then keep what is still open
            inodes = left & socket_inodes(pid)
            if attempt == 0:
                tables[ns] = load(pid)
            else:
                snap.unknown.extend((pid, ino) for ino in sorted(inodes))
    return snap


def _is_loopback(ip: ipaddress.IPv4Address | ipaddress.IPv6Address) -> bool:
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        return ip.ipv4_mapped.is_loopback
    return ip.is_loopback


def violations(socks: Iterable[Sock]) -> list[str]:
    """What breaks the loopback rule, one line per socket and reason (empty: all good)."""
    bad = []
    for s in socks:
        who = f"pid {s.pid} {s.proto} inode {s.inode} {s.local[0]}:{s.local[1]} -> " \
              f"{s.remote[0]}:{s.remote[1]} ({s.state})"
        lip, rip = ipaddress.ip_address(s.local[0]), ipaddress.ip_address(s.remote[0])
        if lip.is_unspecified:
            bad.append(f"{who}: bound to the wildcard address (every interface)")
        elif lip.is_multicast:
            bad.append(f"{who}: bound to a multicast group address")
        elif not _is_loopback(lip):
            bad.append(f"{who}: local address is not loopback")
        if s.local[1] in ZENOH_SCOUTING_PORTS and not _is_loopback(lip):
            bad.append(f"{who}: Zenoh scouting port {s.local[1]} off loopback")
        if rip.is_unspecified:
            if s.proto.startswith("tcp") and s.state != "LISTEN":
                bad.append(f"{who}: TCP socket with no remote that is not listening")
        elif rip.is_multicast:
            bad.append(f"{who}: connected to a multicast group")
        elif not _is_loopback(rip):
            bad.append(f"{who}: remote address is not loopback")
    return bad


# --------------------------------------------------------------------------- running fleets


@dataclass
class AuditRun:
    rc: int
    log: str
    launcher: int
    samples: list[Snapshot]
    worker_pids: set[int]
    summary: dict[str, Any] | None

    @property
    def socks(self) -> set[Sock]:
        return {s for snap in self.samples for s in snap.socks}


def _is_worker(pid: int) -> bool:
    try:
        return b"fta_hil.fleet.process" in (Path("/proc") / str(pid) / "cmdline").read_bytes()
    except OSError:
        return False


@contextlib.contextmanager
def _fleet(args: list[str], out: Path, n: int) -> Iterator[tuple[subprocess.Popen[bytes], set[int],
                                                                 int]]:
    off, gcs = free_fleet_ports(n)
    cmd = [sys.executable, "-m", "fta_hil.cli", "fleet", *args, "--port-offset", str(off),
           "--gcs-port", str(gcs), "--out", str(out), "--no-plots", "--no-tlog", "--json"]
    out.mkdir(parents=True, exist_ok=True)
    seen: set[int] = set()
    with open(out / "launcher.log", "wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT,
                                start_new_session=True)
        with reaped(proc, seen):
            yield proc, seen, off


def audit_fleet(args: list[str], out: Path, *, n: int = 3, period: float = 0.2,
                timeout: float = 60.0) -> tuple[AuditRun, int]:
    samples: list[Snapshot] = []
    workers: set[int] = set()
    with _fleet(args, out, n) as (proc, seen, off):
        deadline = time.monotonic() + timeout
        while proc.poll() is None and time.monotonic() < deadline:
            tree = descendants(proc.pid)
            seen.update(tree)
            workers.update(p for p in tree if _is_worker(p))
            samples.append(snapshot(tree))
            time.sleep(period)
        rc = proc.wait(timeout=max(1.0, deadline - time.monotonic()))
    text = (out / "launcher.log").read_text(errors="replace")
    summary = None
    with contextlib.suppress(ValueError):
        summary = json.loads(text[text.index("{"):])
    return AuditRun(rc, text, proc.pid, samples, workers, summary), off


def _check_common(run: AuditRun, n: int, off: int) -> None:
    assert run.rc == 0, run.log[-2000:]
    assert run.summary is not None and run.summary["agents"] == n
    live = [s for s in run.samples if set(s.pids) & run.worker_pids and s.socks]
    assert len(live) >= 3, f"only {len(live)} samples while workers ran"
    bad = violations(run.socks)
    assert not bad, "\n".join(bad)
    assert not [f for s in run.samples for f in s.forbidden]
    assert not [u for s in run.samples for u in s.unknown]
    # not vacuous: every agent's MAVLink sockets (vehicle offboard, controller side, vehicle
    # ground-station link) were seen, on 127.0.0.1
    udp_ports = {s.local[1] for s in run.socks if s.proto.startswith("udp")}
    want = {base + off + i for base in FLEET_PORT_BASES for i in range(n)}
    assert want <= udp_ports, sorted(want - udp_ports)


def _tcp(run: AuditRun) -> list[Sock]:
    return [s for s in run.socks if s.proto.startswith("tcp")]


# --------------------------------------------------------------------------- the tests


def test_audit_flags_a_wildcard_bind() -> None:
    """The audit sees this process's own sockets, and flags one said to be bound to 0.0.0.0."""
    me = os.getpid()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as u, \
            socket.socket(socket.AF_INET, socket.SOCK_STREAM) as t:
        u.bind(("127.0.0.1", 0))
        t.bind(("127.0.0.1", 0))
        t.listen()
        uport, tport = u.getsockname()[1], t.getsockname()[1]
        honest = snapshot([me])
        mine = {(s.proto, s.local): s for s in honest.socks}
        assert ("udp", ("127.0.0.1", uport)) in mine
        assert mine[("tcp", ("127.0.0.1", tport))].state == "LISTEN"
        assert not violations(honest.socks)
        target = mine[("udp", ("127.0.0.1", uport))]

        def wildcard(pid: int, name: str) -> str:  # the same table, this socket on 0.0.0.0
            text = read_proc_net(pid, name)
            return text.replace(f"0100007F:{uport:04X}", f"00000000:{uport:04X}") \
                if name == "udp" else text

        bad = violations(snapshot([me], read=wildcard).socks)
    assert len(bad) == 1 and f"inode {target.inode} 0.0.0.0:{uport}" in bad[0]
    assert "wildcard" in bad[0]


def test_audit_rules_on_table_rows() -> None:
    """Rows as the kernel prints them: loopback passes; wildcard, LAN, multicast, scouting and
    broadcast fail; IPv6 words are decoded in host byte order."""
    head = "  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid  " \
           "timeout inode\n"

    def row(loc: str, rem: str, st: str, ino: int) -> str:
        return f"   0: {loc} {rem} {st} 00000000:00000000 00:00000000 00000000  1000 0 {ino} 2\n"

    def le(ip: str) -> str:
        return bytes(reversed(ipaddress.IPv4Address(ip).packed)).hex().upper()

    udp = head + "".join([
        row(f"{le('127.0.0.1')}:3A98", "00000000:0000", "07", 1),  # fine: unconnected
        row(f"{le('127.0.0.5')}:3A98", f"{le('127.0.0.1')}:1F90", "01", 2),  # fine: 127/8
        row("00000000:1D17", "00000000:0000", "07", 3),  # wildcard on 7447
        row(f"{le('224.0.0.224')}:1D16", "00000000:0000", "07", 4),  # Zenoh's multicast group
        row(f"{le('192.168.1.7')}:3A98", "00000000:0000", "07", 5),
        row(f"{le('127.0.0.1')}:3A98", f"{le('255.255.255.255')}:1D16", "01", 6),
    ])
    t = parse_inet("udp", udp)
    socks = [Sock(1, "udp", *t[i], i) for i in sorted(t)]
    bad = violations(socks)
    assert not violations(socks[:2])
    assert [b.split(" ")[4] for b in bad] == ["3", "3", "4", "4", "5", "6"]
    assert "wildcard" in bad[0] and "Zenoh scouting port 7447" in bad[1]
    assert "multicast group address" in bad[2] and "Zenoh scouting port 7446" in bad[3]
    assert "local address is not loopback" in bad[4] and "remote address is not loopback" in bad[5]
    # tcp6: [::1]:port listening is fine; [::]:port listening and an unconnected non-listener fail
    v6 = head + "".join([
        row("00000000000000000000000001000000:1F90", "00000000000000000000000000000000:0000",
            "0A", 7),
        row("00000000000000000000000000000000:1F90", "00000000000000000000000000000000:0000",
            "0A", 8),
        row("0000000000000000FFFF00000100007F:1F91", "00000000000000000000000000000000:0000",
            "07", 9),
    ])
    t6 = parse_inet("tcp6", v6)
    assert t6[7] == (("::1", 8080), ("::", 0), "LISTEN")
    assert ipaddress.ip_address(t6[9][0][0]) == ipaddress.ip_address("::ffff:127.0.0.1")
    bad6 = violations(Sock(1, "tcp6", *t6[i], i) for i in sorted(t6))
    assert len(bad6) == 2 and "inode 8" in bad6[0] and "not listening" in bad6[1]


def _zenoh_json(cfg: Any, key: str) -> Any:
    return json.loads(cfg.get_json(key))


def test_zenoh_configs_of_the_fleet_have_multicast_scouting_off(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The sessions the fleet opens (router in the launcher, worker clients and peers), built
    by the fleet's own code paths and captured on their way to ``zenoh.open``."""
    from bridge.mesh import zenoh_bus
    from fta_hil.core.scenarios import build_scenario
    from fta_hil.fleet.process import _open_bus, _parser
    from fta_hil.fleet.spec import PortPlan, free_port, spec_from_scenario

    captured: list[tuple[Any, str]] = []
    real_open = zenoh_bus._open_session

    def spy(cfg: Any, what: str) -> Any:
        captured.append((cfg, what))
        return real_open(cfg, what)

    monkeypatch.setattr(zenoh_bus, "_open_session", spy)
    sc = build_scenario("paper-global", dt=0.01)
    spec = spec_from_scenario(sc, duration=0.1, dt=0.01, transport="zenoh", ports=PortPlan.free(3))
    router_port = free_port()
    peer_port = free_port()

    def worker_args(*mesh: str) -> Any:  # a worker's command line, as the launcher writes it
        return _parser().parse_args(["--spec", "spec.json", "--agents", "0", "--result", "r.npz",
                                     *mesh])

    with spec.mesh.serve_router(f"tcp/127.0.0.1:{router_port}"):  # the launcher's router
        client = _open_bus(spec, [0], worker_args("--zenoh-router",
                                                  f"tcp/127.0.0.1:{router_port}"))
        try:
            peer = _open_bus(spec, [0], worker_args("--zenoh-listen", f"127.0.0.1:{peer_port}",
                                                    "--zenoh-connect",
                                                    f"127.0.0.1:{router_port}"))
            peer.close()
        finally:
            client.close()
    # the default configurations too
    cfgs = [(c, w) for c, w in captured] + [
        (zenoh_bus.ZenohConfig(listen=(zenoh_bus.endpoint(peer_port),)).to_zenoh(), "default"),
        (zenoh_bus.ZenohConfig.client(router_port).to_zenoh(), "client()")]
    assert [_zenoh_json(c, "mode") for c, _ in cfgs] == ["router", "client", "peer", "peer",
                                                         "client"]
    for cfg, what in cfgs:
        whole = json.loads(str(cfg))
        assert whole["scouting"]["multicast"]["enabled"] is False, what
        assert _zenoh_json(cfg, "scouting/multicast/enabled") is False, what
        assert _zenoh_json(cfg, "scouting/gossip/enabled") is False, what
        listen = _zenoh_json(cfg, "listen/endpoints")
        connect = _zenoh_json(cfg, "connect/endpoints")
        eps = (listen if isinstance(listen, list) else [listen]) + connect
        assert eps, what
        for ep in eps:
            zenoh_bus.check_endpoint(ep, what)  # explicit tcp/HOST:PORT
            assert zenoh_bus.is_loopback_endpoint(ep), (what, ep)  # and on loopback
        if _zenoh_json(cfg, "mode") == "client":
            assert listen == [], what  # Zenoh's default listen endpoint binds every interface
        else:
            assert listen, what


def test_loopback_mesh_fleet_uses_loopback_udp_only(tmp_path: Path) -> None:
    """With the live view on: its process (a descendant) is audited with the rest."""
    port = free_tcp_port()
    run, off = audit_fleet(["--transport", "loopback", "--speed-factor", "1", "--duration", "2.5",
                            "--live", "--live-port", str(port)], tmp_path)
    _check_common(run, 3, off)
    # MAVLink over UDP, the mesh in-process: the one TCP socket is the live view's Foxglove
    # server, listening on 127.0.0.1 only; the view reads the ground-station port over UDP
    assert {(s.local, s.state) for s in _tcp(run)} == {(("127.0.0.1", port), "LISTEN")}
    assert run.summary is not None and run.summary["view"]["live"] is True
    gcs_port = json.loads((tmp_path / "spec.json").read_text())["ports"]["gcs_port"]
    view = {s.local for s in run.socks if s.proto == "udp" and s.pid not in run.worker_pids}
    assert ("127.0.0.1", gcs_port) in view
    assert run.summary is not None and run.summary["equal_to_reference"] is True
    assert run.summary["network"] == {"loopback_only": True, "non_loopback": [],
                                      "multicast_scouting": False}


def test_zenoh_peer_fleet_stays_on_loopback(tmp_path: Path) -> None:
    run, off = audit_fleet(["--transport", "zenoh", "--workers", "2", "--mode", "realtime",
                            "--duration", "2.5"], tmp_path)
    _check_common(run, 3, off)
    assert len(run.worker_pids) == 2
    tcp = _tcp(run)
    assert any(s.state == "LISTEN" and s.pid in run.worker_pids for s in tcp)
    assert any(s.state == "ESTABLISHED" for s in tcp)


def test_zenoh_router_fleet_stays_on_loopback(tmp_path: Path) -> None:
    run, off = audit_fleet(["--transport", "zenoh", "--workers", "2", "--zenoh-mode", "router",
                            "--speed-factor", "1", "--duration", "2.5"], tmp_path)
    _check_common(run, 3, off)
    tcp = _tcp(run)
    # the router listens in the launcher; every worker is its client (an established link)
    assert any(s.state == "LISTEN" and s.pid == run.launcher for s in tcp)
    assert {s.pid for s in tcp if s.state == "ESTABLISHED"} >= run.worker_pids
    assert not any(s.state == "LISTEN" and s.pid in run.worker_pids for s in tcp)
    assert run.summary is not None and run.summary["equal_to_reference"] is True


def test_can_fleet_stays_on_loopback(tmp_path: Path) -> None:
    run, off = audit_fleet(["--transport", "can", "--mode", "realtime", "--duration", "2.5"],
                           tmp_path)
    _check_common(run, 3, off)
    assert not _tcp(run)  # the virtual CAN bus is in-process

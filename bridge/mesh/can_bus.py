"""CAN backend of the neighbour mesh (python-can), in the manner of DroneCAN single frames.

Arbitration id: 29-bit extended, one id per (kind, fleet, agent)::

    bits 28..20  0x1FA        prefix of this protocol
    bits 19..16  kind         0 = state, 1 = heartbeat (lower id wins arbitration: state first)
    bits 15..8   fleet id     0..255, several fleets can share a bus
    bits  7..0   agent id     0..255, the sender

State frame, DLC 8, ``struct`` format ``<hhhBB``::

    bytes 0..5  x as 3 x int16 little-endian counts of pi/32767 rad (see Int16Codec)
    byte  6     tick mod 256 (the publisher's controller tick, low byte)
    byte  7     tail byte: start-of-transfer 0x80 | end-of-transfer 0x40 | toggle 0x20 (= 0)
                | transfer id (5 bits) = the agent's sequence number mod 32

Heartbeat frame, DLC 2: ``status`` (1 = alive, 0 = leaving: sent by ``close``), tail byte (own
transfer-id counter). Every local agent sends one whenever it has sent nothing for
``heartbeat_s``; any valid frame of a sender counts as a sign of life; a sender silent for
``timeout_s`` is dead, one that says it is leaving is dead at once. Heartbeats are sent by a
small daemon thread (``heartbeat_thread=True``, the default: it only sends, every
``heartbeat_s / 2`` at most, and never touches received data), so an agent is alive while its
process runs -- the same meaning as a Zenoh liveliness token, whose keep-alives are sent by
Zenoh's own threads. With ``heartbeat_thread=False`` heartbeats are sent only from inside the
bus calls (``poll``, ``wait``, ``alive``, ``publish``), as a flight controller's main loop would:
an agent whose loop stops calling the bus for ``timeout_s`` is then seen dead.

Ticks: the frame carries only the low byte. The receiver takes the tick congruent to it mod 256
nearest to the previous tick of that sender (the first frame of a sender: nearest to the latest
tick the receiving agent has published or waited for, else 0). This is exact as long as two
consecutive received frames of a sender are less than 128 ticks apart and a sender's first frame
is within 128 ticks of the receiver's own tick -- always the case in lockstep, where neighbours
are at most one tick apart; the order check uses the 5-bit transfer id (window of 15 ahead).

Frames of other protocols or fleets (a standard id, or another prefix or fleet id) are dropped
uncounted, as an acceptance filter would (on SocketCAN the kernel's filter does it). Rejected and
counted, never raised: ``frame`` (a remote or error frame, or CAN FD, with this fleet's id),
``kind`` (unknown kind), ``dlc`` (wrong data length), ``tail`` (not a single-frame transfer
tail), ``status`` (unknown heartbeat status), plus the base checks (``range`` covers the count
-32768, which the encoder never emits). Frames of fleet agents nobody here listens to are
``ignored``.

Interfaces: ``virtual`` (python-can's in-process bus; tests), ``socketcan`` (Linux, channel
e.g. ``can0`` or ``vcan0``, bitrate set with ``ip link``: not exercised here) and ``socketcand``
(python-can's client of a socketcand server over TCP, ``host``/``port``: e.g. the loopback hub of
:mod:`bridge.mesh.can_hub`, through which other processes see the fleet's frames). A fleet's
worker opens ``virtual`` unless the environment names another interface
(:func:`site_settings`: ``FTA_HIL_CAN_INTERFACE``, ``FTA_HIL_CAN_CHANNEL``,
``FTA_HIL_CAN_SOCKETCAND``). The bus class is
built directly, so python-can's implicit configuration files and environment are never read.
On the virtual bus, a receiver that is never polled accumulates frames without bound.
"""

from __future__ import annotations

import os
import struct
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import can

from bridge.mesh.base import (
    IGNORED,
    INT16,
    OWN_ID,
    ConfigError,
    MeshError,
    NeighbourBus,
    Vec3,
    check_int,
)
from bridge.mesh.registry import MeshSite

PREFIX = 0x1FA
KIND_STATE = 0
KIND_HEARTBEAT = 1

STATE = struct.Struct("<hhhBB")
HEARTBEAT = struct.Struct("<BB")

TAIL_SOT = 0x80
TAIL_EOT = 0x40
TAIL_TOGGLE = 0x20
TAIL_TID = 0x1F
_TAIL_SINGLE = TAIL_SOT | TAIL_EOT

STATUS_LEAVING = 0
STATUS_ALIVE = 1

FRAME = "frame"
KIND = "kind"
DLC = "dlc"
TAIL = "tail"
STATUS = "status"
TX_ERROR = "tx_error"

_INTERFACES = ("virtual", "socketcan", "socketcand")
#: socketcand's own default TCP port
SOCKETCAND_PORT = 29536
_ID_MASK = (0x1FF << 20) | (0xFF << 8)  # prefix and fleet


def can_id(kind: int, fleet_id: int, agent: int) -> int:
    """The 29-bit arbitration id of a frame of ``kind`` sent by ``agent`` of ``fleet_id``."""
    return (PREFIX << 20) | ((kind & 0xF) << 16) | ((fleet_id & 0xFF) << 8) | (agent & 0xFF)


def state_frame(agent: int, fleet_id: int, seq: int, tick: int, x: Vec3) -> can.Message:
    """The state frame (``x`` checked and quantised with :data:`~bridge.mesh.base.INT16`)."""
    c0, c1, c2 = INT16.encode(x)
    data = STATE.pack(c0, c1, c2, tick & 0xFF, _TAIL_SINGLE | (seq & TAIL_TID))
    return can.Message(arbitration_id=can_id(KIND_STATE, fleet_id, agent), data=data,
                       is_extended_id=True)


def heartbeat_frame(agent: int, fleet_id: int, status: int, tid: int) -> can.Message:
    data = HEARTBEAT.pack(status, _TAIL_SINGLE | (tid & TAIL_TID))
    return can.Message(arbitration_id=can_id(KIND_HEARTBEAT, fleet_id, agent), data=data,
                       is_extended_id=True)


@dataclass(frozen=True)
class CanConfig:
    """Settings of one :class:`CanBus` (checked on construction).

    interface
        ``"virtual"`` (in-process, tests) or ``"socketcan"`` (Linux).
    channel
        Virtual: any name shared by the buses that hear each other. SocketCAN: the network
        interface (``can0``, ``vcan0``).
    fleet_id
        0..255, in every arbitration id.
    heartbeat_s
        A local agent silent for this long sends a heartbeat, s, in (0, 10].
    timeout_s
        A neighbour silent for this long is dead, s; must exceed ``heartbeat_s``.
    heartbeat_thread
        Send heartbeats from a daemon thread (True) or only from the bus calls (False).
    host, port
        ``socketcand`` only: the server's address (default 127.0.0.1, port 29536). Another
        host is used only when named.
    """

    interface: str = "virtual"
    channel: str = "fta0"
    fleet_id: int = 0
    heartbeat_s: float = 0.1
    timeout_s: float = 0.5
    heartbeat_thread: bool = True
    host: str = "127.0.0.1"
    port: int = SOCKETCAND_PORT

    def __post_init__(self) -> None:
        if self.interface not in _INTERFACES:
            raise ConfigError(f"interface = {self.interface!r}: allowed: {', '.join(_INTERFACES)}"
                              " (no network-backed interfaces: loopback rule)")
        if not isinstance(self.channel, str) or not self.channel:
            raise ConfigError(f"channel = {self.channel!r}: expected a non-empty name")
        check_int(self.fleet_id, "fleet_id", 0, 255)
        check_int(self.port, "port", 1, 65535)
        if not isinstance(self.host, str) or not self.host:
            raise ConfigError(f"host = {self.host!r}: expected a host name or IP literal")
        for name in ("heartbeat_s", "timeout_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v <= 10:
                raise ConfigError(f"{name} = {v!r}: allowed range (0, 10] s")
        if not isinstance(self.heartbeat_thread, bool):
            raise ConfigError(f"heartbeat_thread = {self.heartbeat_thread!r}: expected True or False")
        if self.timeout_s <= self.heartbeat_s:
            raise ConfigError(f"timeout_s = {self.timeout_s!r}: must exceed heartbeat_s = "
                              f"{self.heartbeat_s!r}")


def open_can(interface: str, channel: str, *, host: str = "127.0.0.1", port: int = SOCKETCAND_PORT,
             **kw: Any) -> can.BusABC:
    """Open a python-can bus by class (no implicit configuration files or environment);
    ``host``/``port``: a socketcand server's (``interface="socketcand"`` only)."""
    if interface == "virtual":
        from can.interfaces.virtual import VirtualBus

        return VirtualBus(channel=channel, **kw)
    if interface == "socketcan":
        from can.interfaces.socketcan import SocketcanBus

        return SocketcanBus(channel=channel, **kw)
    if interface == "socketcand":
        from can.interfaces.socketcand import SocketCanDaemonBus

        return SocketCanDaemonBus(channel=channel, host=host, port=port, tcp_tune=True,  # type: ignore[no-untyped-call,unused-ignore]
                                  **kw)
    raise ConfigError(f"interface = {interface!r}: allowed: {', '.join(_INTERFACES)}")


class CanBus(NeighbourBus):
    """Neighbour mesh over one CAN bus (see the module docstring for the frames)."""

    codec = INT16
    max_agent_id = 255
    seq_bits = 5
    tick_bits = 8

    def __init__(self, config: CanConfig | None = None) -> None:
        super().__init__()
        cfg = CanConfig() if config is None else config
        if not isinstance(cfg, CanConfig):
            raise ConfigError(f"config = {cfg!r}: expected a CanConfig")
        self.config = cfg
        self._fleet = cfg.fleet_id
        # SocketCAN filters in the kernel. python-can filters other interfaces in recv(), whose
        # recv(timeout=0) then returns None for a frame filtered out although more are queued
        # behind it (one foreign frame would stall a poll): there this bus drops foreign frames
        # itself, uncounted, as the filter would.
        filters = ([{"can_id": can_id(0, cfg.fleet_id, 0), "can_mask": _ID_MASK, "extended": True}]
                   if cfg.interface == "socketcan" else None)
        try:
            self._bus = open_can(cfg.interface, cfg.channel, can_filters=filters,
                                 receive_own_messages=False, host=cfg.host, port=cfg.port)
        except (can.CanError, OSError) as exc:
            raise MeshError(f"cannot open CAN {cfg.interface} channel {cfg.channel!r}: {exc}") from exc
        self._rx_lock = threading.Lock()
        self._last_heard: dict[int, float] = {}
        self._last_tx: dict[int, float] = {}
        self._hb_tid: dict[int, int] = {}
        self._stop = threading.Event()
        self._hb_thread: threading.Thread | None = None
        if cfg.heartbeat_thread:
            self._hb_thread = threading.Thread(target=self._heartbeat_loop, daemon=True,
                                               name=f"can-heartbeat-{cfg.channel}")
            self._hb_thread.start()

    def close(self) -> None:
        super().close()
        t = self._hb_thread
        if t is not None and t is not threading.current_thread():
            t.join(5.0)

    # ---- hooks -----------------------------------------------------------------------------

    def _attach_hook(self, agent: int, neighbours: tuple[int, ...]) -> None:
        self._hb_tid[agent] = 0
        self._heartbeat(agent, STATUS_ALIVE, time.monotonic())

    def _transmit(self, agent: int, seq: int, tick: int, x: Vec3) -> None:
        try:
            self._bus.send(state_frame(agent, self._fleet, seq, tick, x))
        except can.CanError as exc:
            raise MeshError(f"CAN send of agent {agent} failed: {exc}") from exc
        self._last_tx[agent] = time.monotonic()

    def _pump(self) -> None:
        if self._rx_lock.acquire(blocking=False):
            try:
                while (m := self._bus.recv(timeout=0.0)) is not None:
                    self._on_frame(m, time.monotonic())
            finally:
                self._rx_lock.release()
        self._housekeeping(time.monotonic())

    def _idle(self, pause: float, remaining: float) -> None:
        if not self._rx_lock.acquire(blocking=False):
            time.sleep(pause)
            return
        try:
            m = self._bus.recv(timeout=min(remaining, 0.5 * self.config.heartbeat_s))
            if m is not None:
                with self._lock:
                    if not self._closed:
                        self._on_frame(m, time.monotonic())
        finally:
            self._rx_lock.release()

    def _close_hook(self) -> None:
        self._stop.set()
        now = time.monotonic()
        try:
            for agent in self._locals:
                self._heartbeat(agent, STATUS_LEAVING, now)
        finally:
            self._bus.shutdown()  # a thread blocked in recv() times out on its own

    # ---- internals -------------------------------------------------------------------------

    def _heartbeat(self, agent: int, status: int, now: float) -> None:
        tid = self._hb_tid.get(agent, 0)
        self._hb_tid[agent] = (tid + 1) & TAIL_TID
        try:
            self._bus.send(heartbeat_frame(agent, self._fleet, status, tid))
        except can.CanError:
            self._reject(TX_ERROR)
        self._last_tx[agent] = now

    def _housekeeping(self, now: float) -> None:
        timeout = self.config.timeout_s
        for n in [n for n in self._remote_alive if now - self._last_heard.get(n, -1e300) > timeout]:
            self._set_alive(n, False)
        self._heartbeats_due(now)

    def _heartbeats_due(self, now: float) -> None:
        period = self.config.heartbeat_s
        for agent in self._locals:
            if now - self._last_tx.get(agent, -1e300) >= period:
                self._heartbeat(agent, STATUS_ALIVE, now)

    def _heartbeat_loop(self) -> None:
        while not self._stop.wait(0.5 * self.config.heartbeat_s):
            with self._lock:
                if self._closed:
                    return
                self._heartbeats_due(time.monotonic())

    def _on_frame(self, m: can.Message, now: float) -> None:
        aid = m.arbitration_id
        if not m.is_extended_id or aid & _ID_MASK != can_id(0, self._fleet, 0):
            return  # another protocol's or fleet's traffic: what the acceptance filter drops
        if m.is_remote_frame or m.is_error_frame or m.is_fd:
            self._reject(FRAME)
            return
        kind = (aid >> 16) & 0xF
        sender = aid & 0xFF
        if sender in self._locals:
            self._reject(OWN_ID)
            return
        if sender not in self._listeners:
            self._reject(IGNORED)
            return
        data = bytes(m.data)
        if kind == KIND_STATE:
            if len(data) != STATE.size:
                self._reject(DLC)
                return
            c0, c1, c2, tick_lo, tail = STATE.unpack(data)
            if tail & (TAIL_SOT | TAIL_EOT | TAIL_TOGGLE) != _TAIL_SINGLE:
                self._reject(TAIL)
                return
            self._heard(sender, now)
            self._receive(sender, tail & TAIL_TID, tick_lo, INT16.decode((c0, c1, c2)))
        elif kind == KIND_HEARTBEAT:
            if len(data) != HEARTBEAT.size:
                self._reject(DLC)
                return
            status, tail = HEARTBEAT.unpack(data)
            if tail & (TAIL_SOT | TAIL_EOT | TAIL_TOGGLE) != _TAIL_SINGLE:
                self._reject(TAIL)
            elif status == STATUS_ALIVE:
                self._heard(sender, now)
            elif status == STATUS_LEAVING:
                self._last_heard.pop(sender, None)
                self._set_alive(sender, False)
            else:
                self._reject(STATUS)
        else:
            self._reject(KIND)

    def _heard(self, sender: int, now: float) -> None:
        self._last_heard[sender] = now
        self._set_alive(sender, True)


def fleet_channel(fleet: str) -> str:
    """The python-can ``virtual`` channel of fleet ``fleet``'s worker: ``fta-<fleet>``."""
    return f"fta-{fleet}"


#: the environment a fleet worker reads for its CAN interface (:func:`site_settings`)
ENV_INTERFACE, ENV_CHANNEL, ENV_SOCKETCAND = ("FTA_HIL_CAN_INTERFACE", "FTA_HIL_CAN_CHANNEL",
                                              "FTA_HIL_CAN_SOCKETCAND")


def site_settings(fleet: str, env: Mapping[str, str] | None = None) -> dict[str, Any]:
    """The interface settings of a fleet worker's bus (``CanConfig`` keywords): python-can's
    ``virtual`` channel ``fta-<fleet>`` unless ``env`` (default ``os.environ``) names another:
    ``FTA_HIL_CAN_INTERFACE`` (virtual | socketcan | socketcand), ``FTA_HIL_CAN_CHANNEL`` (the
    channel; default ``fta-<fleet>``) and, for socketcand, ``FTA_HIL_CAN_SOCKETCAND`` =
    ``HOST:PORT`` (default 127.0.0.1:29536). Checked here: a bad value names the variable."""
    e = os.environ if env is None else env
    iface = e.get(ENV_INTERFACE) or "virtual"
    if iface not in _INTERFACES:
        raise ConfigError(f"{ENV_INTERFACE} = {iface!r}: allowed: {', '.join(_INTERFACES)}")
    out: dict[str, Any] = {"interface": iface,
                           "channel": e.get(ENV_CHANNEL) or fleet_channel(fleet)}
    addr = e.get(ENV_SOCKETCAND)
    if addr:
        if iface != "socketcand":
            raise ConfigError(f"{ENV_SOCKETCAND} = {addr!r}: only with {ENV_INTERFACE}=socketcand "
                              f"(it is {iface!r})")
        host, sep, port = addr.rpartition(":")
        if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
            raise ConfigError(f"{ENV_SOCKETCAND} = {addr!r}: expected HOST:PORT, port in [1, 65535]")
        out["host"], out["port"] = host.strip("[]"), int(port)
    return out


def open_bus(site: MeshSite) -> CanBus:
    """The registry's factory: a worker's bus on :func:`site_settings`' interface (python-can's
    ``virtual`` channel ``fta-<fleet>`` by default). Real time: a silent neighbour is dead after
    2.5 control periods (heartbeat every period); lockstep, whose ticks do not follow the wall
    clock: the defaults (0.5 s)."""
    where = site_settings(site.fleet)
    if site.realtime:
        return CanBus(CanConfig(**where, heartbeat_s=site.dt, timeout_s=2.5 * site.dt))
    return CanBus(CanConfig(**where))


__all__ = [
    "HEARTBEAT",
    "KIND_HEARTBEAT",
    "KIND_STATE",
    "PREFIX",
    "SOCKETCAND_PORT",
    "STATE",
    "CanBus",
    "CanConfig",
    "can_id",
    "fleet_channel",
    "heartbeat_frame",
    "open_bus",
    "open_can",
    "site_settings",
    "state_frame",
]

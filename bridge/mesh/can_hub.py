"""A CAN bus between processes on one machine: a small server speaking socketcand's raw mode on
loopback TCP, so that python-can's own ``socketcand`` interface connects to it.

python-can's ``virtual`` bus lives in one process, and SocketCAN's ``vcan`` needs root. This hub
joins every client that opened the same channel: a frame one client sends (``< send ID DLC B0
.. >``) reaches every other client of the channel (``< frame ID SEC.USEC HEX >``), never its
sender, as on a CAN bus without local echo. A fleet's worker (``FTA_HIL_CAN_INTERFACE=
socketcand``, :func:`bridge.mesh.can_bus.site_settings`) and a test's ``can.Bus`` then share
the mesh. Only the protocol subset python-can's client uses is served (``open``, ``rawmode``,
``send``); it binds 127.0.0.1 unless another address is named.

    with CanHub() as hub:           # 127.0.0.1, a free port
        bus = can.Bus(interface="socketcand", host="127.0.0.1", port=hub.port, channel="fta0")
"""

from __future__ import annotations

import contextlib
import queue
import socket
import threading
import time
from types import TracebackType

__all__ = ["CanHub"]


class _Client:
    """One connection; what it is sent goes through a bounded queue and a writer thread, so a
    client that stops reading loses frames (counted in ``overruns``, as a CAN controller's
    receive overrun) and never blocks the senders."""

    def __init__(self, sock: socket.socket, depth: int) -> None:
        self.sock = sock
        self.channel: str | None = None
        self.raw = False
        self.overruns = 0
        self._q: queue.Queue[str | None] = queue.Queue(depth)
        threading.Thread(target=self._write, daemon=True, name="can-hub-writer").start()

    def send(self, text: str) -> None:
        try:
            self._q.put_nowait(text)
        except queue.Full:
            self.overruns += 1

    def stop(self) -> None:
        with contextlib.suppress(queue.Full):
            self._q.put_nowait(None)

    def _write(self) -> None:
        while (text := self._q.get()) is not None:
            try:
                self.sock.sendall(text.encode("ascii"))
            except OSError:
                return


class CanHub:
    """The hub (see the module docstring): a listening socket and one thread per client, all
    daemon threads, stopped by :meth:`close`. ``depth`` frames wait for each client that is
    slow to read; beyond that its frames are lost and counted (:meth:`overruns`)."""

    #: frames queued per client by default (about 3 MB of socketcand text)
    DEPTH = 65536

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *, depth: int = DEPTH) -> None:
        if depth < 1:
            raise ValueError(f"depth = {depth!r}: at least 1 frame per client")
        self._depth = depth
        self._srv = socket.create_server((host, port))
        self.host, self.port = host, int(self._srv.getsockname()[1])
        self._clients: list[_Client] = []
        self._lock = threading.Lock()
        self._closed = False
        #: frames relayed so far (each counted once, whatever the number of receivers)
        self.frames = 0
        self._accept = threading.Thread(target=self._serve, daemon=True, name="can-hub")
        self._accept.start()

    @property
    def address(self) -> str:
        """``HOST:PORT``, as ``FTA_HIL_CAN_SOCKETCAND`` takes it."""
        return f"{self.host}:{self.port}"

    def overruns(self) -> dict[str, int]:
        """Frames lost so far by each connected client that lost any, by ``HOST:PORT`` of its
        end (a CAN controller's receive overrun)."""
        with self._lock:
            clients = list(self._clients)
        out: dict[str, int] = {}
        for c in clients:
            if c.overruns:
                with contextlib.suppress(OSError):
                    host, port = c.sock.getpeername()[:2]
                    out[f"{host}:{port}"] = c.overruns
        return out

    def __enter__(self) -> CanHub:
        return self

    def __exit__(self, et: type[BaseException] | None, e: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        self._closed = True
        with contextlib.suppress(OSError):
            self._srv.shutdown(socket.SHUT_RDWR)
        self._srv.close()
        with self._lock:
            clients, self._clients = self._clients, []
        for c in clients:
            c.stop()
            with contextlib.suppress(OSError):
                c.sock.shutdown(socket.SHUT_RDWR)
            c.sock.close()
        self._accept.join(2.0)

    # ---- internals -------------------------------------------------------------------------

    def _serve(self) -> None:
        while not self._closed:
            try:
                sock, _ = self._srv.accept()
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            c = _Client(sock, self._depth)
            with self._lock:
                self._clients.append(c)
            threading.Thread(target=self._client, args=(c,), daemon=True, name="can-hub-client").start()

    def _client(self, c: _Client) -> None:
        buf = ""
        try:
            c.send("< hi >")
            while True:
                try:
                    data = c.sock.recv(4096)
                except OSError:
                    return
                if not data:
                    return
                buf += data.decode("ascii", "replace")
                while (end := buf.find(">")) != -1:
                    start = buf.find("<")
                    cmd, buf = (buf[start + 1:end].split() if 0 <= start < end else []), buf[end + 1:]
                    self._command(c, cmd)
        finally:
            with self._lock:
                if c in self._clients:
                    self._clients.remove(c)
            c.stop()
            c.sock.close()

    def _command(self, c: _Client, cmd: list[str]) -> None:
        if not cmd:
            return
        if cmd[0] == "open" and len(cmd) == 2:
            c.channel = cmd[1]
            c.send("< ok >")
        elif cmd[0] == "rawmode" and c.channel is not None:
            c.raw = True
            c.send("< ok >")
        elif cmd[0] == "send" and c.raw and len(cmd) >= 3:
            try:
                can_id, dlc = cmd[1], int(cmd[2], 16)
                data = bytes(int(b, 16) for b in cmd[3:3 + dlc])
                int(can_id, 16)
            except ValueError:
                c.send("< error bad frame >")
                return
            now = time.time()
            frame = f"< frame {can_id} {int(now)}.{int(now % 1 * 1e6):06d} {data.hex().upper()} >"
            with self._lock:
                self.frames += 1
                others = [o for o in self._clients if o is not c and o.raw and o.channel == c.channel]
            for o in others:
                o.send(frame)
        else:
            c.send("< error unknown command >")

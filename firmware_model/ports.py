"""Byte ports and a clock for the on-board program (``firmware_model.main``).

A port is anything with

* ``read_into(buf) -> n``: non-blocking; the bytes waiting (at most ``len(buf)``) copied into
  ``buf``, ``0`` when there are none;
* ``write(buf, n)``: send ``buf[:n]`` (a datagram or bytes on a stream);
* ``wait(timeout_us) -> bool``: block until readable (True) or ``timeout_us`` passed (False);
* ``close()``.

Adapters: :class:`UdpPort` (MicroPython's unix port and CPython), :class:`TtyPort` (a serial
device or a pty by path: MicroPython's unix port and CPython), :class:`PyserialPort` (CPython,
pyserial), :class:`UartPort` (``machine.UART`` on a board: **not run here**, there is no board).
:func:`clock` gives ``ticks_us``, ``ticks_diff``, ``ticks_add`` and ``sleep_us``: MicroPython's
``time`` itself, or :class:`CpythonClock` (on ``time.monotonic_ns``, wrapping as a board's
ticks do). :func:`open_link` builds the port a config's ``link`` names.

Imports only what it adapts (``socket``, ``select``, ``time``, ``termios``, ``sys``, and, in the
adapter that needs it, ``machine`` or ``serial``); no module-level state.
"""

import select
import sys
import time

#: ticks period of the CPython clock (a MicroPython board's: 2**30 us, about 18 minutes)
CPY_TICKS_PERIOD = 1 << 30


def is_micropython() -> bool:
    return sys.implementation.name == "micropython"


class CpythonClock:
    """MicroPython's ticks API on CPython: ``ticks_us`` from ``time.monotonic_ns``, wrapping
    every :data:`CPY_TICKS_PERIOD` us."""

    def __init__(self, period: int = CPY_TICKS_PERIOD) -> None:
        self._mask = period - 1
        self._half = period >> 1

    def ticks_us(self) -> int:
        return (time.monotonic_ns() // 1000) & self._mask

    def ticks_diff(self, a: int, b: int) -> int:
        return ((a - b + self._half) & self._mask) - self._half

    def ticks_add(self, t: int, d: int) -> int:
        return (t + d) & self._mask

    def sleep_us(self, us: int) -> None:
        if us > 0:
            time.sleep(us / 1e6)


def clock() -> object:
    """MicroPython's ``time`` module (it has the ticks API), else a :class:`CpythonClock`."""
    if is_micropython():
        return time
    return CpythonClock()


def _poll_ms(timeout_us: int) -> int:
    """A poll timeout in ms for ``timeout_us`` (rounded up: a poll never returns early)."""
    if timeout_us <= 0:
        return 0
    return (timeout_us + 999) // 1000


def _wait(poller: object, timeout_us: int) -> bool:
    ms = _poll_ms(timeout_us)
    if is_micropython():
        for _ in poller.ipoll(ms):  # type: ignore[attr-defined]  # (no list allocated)
            return True
        return False
    return len(poller.poll(ms)) > 0  # type: ignore[attr-defined]


class UdpPort:
    """UDP on ``host:port`` (bound, like pymavlink's ``udpin``). ``peer = "last"``: answers
    whoever sent the last datagram (``recvfrom`` per datagram: on MicroPython it allocates the
    datagram and its address, about 160 B); ``peer = "first"``: connects to the first sender
    and from then on reads with ``readinto`` and writes ``buf[:n]`` with no allocation (a link
    with one vehicle). Nothing goes out before a datagram came in (``tx_dropped``)."""

    def __init__(self, host: str, port: int, peer: str = "last") -> None:
        import socket

        if peer != "last" and peer != "first":
            raise ValueError("peer = " + repr(peer) + "; allowed: 'last' or 'first'")
        self.peer = peer
        self._upy = is_micropython()
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(socket.getaddrinfo(host, port)[0][-1])
        except Exception:
            s.close()
            raise
        s.setblocking(False)
        self.sock = s
        self._poller = select.poll()
        self._poller.register(s, select.POLLIN)
        self.addr: object = None
        self.connected = False
        self.rx_datagrams = 0
        self.tx_dropped = 0

    def read_into(self, buf: bytearray) -> int:
        s = self.sock
        try:
            if self.connected:
                n = s.readinto(buf) if self._upy else s.recv_into(buf)  # type: ignore[attr-defined]
                if n is None:
                    return 0
            else:
                data, addr = s.recvfrom(len(buf))
                n = len(data)
                buf[0:n] = data
                self.addr = addr
                if self.peer == "first":
                    s.connect(addr)
                    self.connected = True
        except OSError:  # EAGAIN: nothing waiting (CPython: BlockingIOError)
            return 0
        self.rx_datagrams += 1
        return n

    def write(self, buf: bytearray, n: int) -> None:
        s = self.sock
        try:
            if self.connected:
                if self._upy:
                    s.write(buf, n)  # type: ignore[attr-defined]  # MicroPython: write(buf, max_len)
                else:
                    s.send(memoryview(buf)[:n])
            elif self.addr is not None:
                s.sendto(memoryview(buf)[:n], self.addr)  # type: ignore[call-overload]
            else:
                self.tx_dropped += 1
        except OSError:  # the peer is gone (ECONNREFUSED) or the buffer is full: a lost datagram
            self.tx_dropped += 1

    def wait(self, timeout_us: int) -> bool:
        return _wait(self._poller, timeout_us)

    def close(self) -> None:
        self.sock.close()


def _set_raw(fd: int, baud: int) -> None:
    """Raw mode (no echo, no line discipline, 8 bits), reads that return at once with what is
    there (VMIN = VTIME = 0) and, if ``baud`` > 0, that speed. MicroPython's ``termios.setraw``
    where it exists, else cfmakeraw's flags by hand (CPython's termios has no setraw)."""
    import termios

    if hasattr(termios, "setraw"):
        termios.setraw(fd)
        a = termios.tcgetattr(fd)
    else:
        a = termios.tcgetattr(fd)
        a[0] &= ~(termios.IGNBRK | termios.BRKINT | termios.PARMRK | termios.ISTRIP
                  | termios.INLCR | termios.IGNCR | termios.ICRNL | termios.IXON)
        a[1] &= ~termios.OPOST
        a[2] &= ~(termios.CSIZE | termios.PARENB)
        a[2] |= termios.CS8
        a[3] &= ~(termios.ECHO | termios.ECHONL | termios.ICANON | termios.ISIG | termios.IEXTEN)
    if baud > 0:
        speed = getattr(termios, "B" + str(baud))
        a[4] = speed
        a[5] = speed
    cc = a[6]
    cc[getattr(termios, "VTIME", 5)] = 0
    cc[getattr(termios, "VMIN", 6)] = 0
    termios.tcsetattr(fd, termios.TCSANOW, a)
    if hasattr(termios, "tcflush"):  # what the line discipline took in before (CPython)
        termios.tcflush(fd, termios.TCIFLUSH)


class TtyPort:
    """A serial device or a pty by path: ``open(path, 'r+b')``, raw mode (``termios``),
    ``select.poll`` to wait. MicroPython's unix port and CPython. ``baud`` 0 keeps the speed
    (a pty has none)."""

    def __init__(self, path: str, baud: int = 0) -> None:
        self._upy = is_micropython()
        # unbuffered: one read() per readinto (MicroPython's files are unbuffered anyway)
        f = open(path, "r+b", 0)  # noqa: SIM115  (kept open: the port's life)
        try:
            _set_raw(f.fileno(), baud)
        except Exception:
            f.close()
            raise
        self.f = f
        self._poller = select.poll()
        self._poller.register(f, select.POLLIN)

    def read_into(self, buf: bytearray) -> int:
        try:
            n = self.f.readinto(buf)
        except OSError:
            return 0
        return n or 0

    def write(self, buf: bytearray, n: int) -> None:
        if self._upy:
            self.f.write(buf, n)  # type: ignore[call-arg]  # MicroPython: write(buf, max_len)
        else:
            self.f.write(memoryview(buf)[:n])

    def wait(self, timeout_us: int) -> bool:
        return _wait(self._poller, timeout_us)

    def close(self) -> None:
        self.f.close()


class PyserialPort:
    """A serial device through pyserial (CPython only): ``serial.Serial(device, baud,
    timeout=0)``; waits with ``select.poll`` on its descriptor (POSIX)."""

    def __init__(self, device: str, baud: int = 115200) -> None:
        import serial  # type: ignore[import-untyped,unused-ignore]

        self.s = serial.Serial(device, baud, timeout=0)
        self._poller = select.poll()
        self._poller.register(self.s.fileno(), select.POLLIN)

    def read_into(self, buf: bytearray) -> int:
        n = self.s.in_waiting
        if n <= 0:
            return 0
        data = self.s.read(min(n, len(buf)))
        k = len(data)
        buf[0:k] = data
        return k

    def write(self, buf: bytearray, n: int) -> None:
        self.s.write(memoryview(buf)[:n])

    def wait(self, timeout_us: int) -> bool:
        return _wait(self._poller, timeout_us)

    def close(self) -> None:
        self.s.close()


class UartPort:
    """``machine.UART`` on a MicroPython board (``UartPort(1, 921600, tx=4, rx=5)``).

    **Cannot run here** (no board in this repository's tests: written to the documented
    ``machine.UART`` API and never executed). ``readinto`` and ``write(buf, n)`` are the UART
    stream's own (no allocation); ``wait`` polls the UART with ``select.poll`` (ports whose UART
    is not pollable: a ``sleep_us`` of the timeout, then ``any()``)."""

    def __init__(self, uart_id: int, baud: int, tx: object = None, rx: object = None,
                 rxbuf: int = 1024) -> None:
        import machine  # type: ignore[import-not-found]

        if tx is not None and rx is not None:
            self.u = machine.UART(uart_id, baudrate=baud, tx=tx, rx=rx, rxbuf=rxbuf, timeout=0)
        else:
            self.u = machine.UART(uart_id, baudrate=baud, rxbuf=rxbuf, timeout=0)
        self._poller: object = None
        try:
            p = select.poll()
            p.register(self.u, select.POLLIN)
            self._poller = p
        except Exception:  # a port whose UART is not pollable
            self._poller = None

    def read_into(self, buf: bytearray) -> int:
        if not self.u.any():
            return 0
        n = self.u.readinto(buf)
        return n or 0

    def write(self, buf: bytearray, n: int) -> None:
        self.u.write(buf, n)

    def wait(self, timeout_us: int) -> bool:
        if self._poller is not None:
            return _wait(self._poller, timeout_us)
        if self.u.any():
            return True
        time.sleep_us(timeout_us)  # type: ignore[attr-defined]
        return bool(self.u.any())

    def close(self) -> None:
        self.u.deinit()


def open_link(link: "dict[str, object]") -> object:
    """The port a config's ``link`` names: ``{"kind": "udp", "host", "port", "peer"?}``,
    ``{"kind": "serial", "device", "baud"}`` (a path: :class:`TtyPort`; CPython with
    ``"driver": "pyserial"``: :class:`PyserialPort`) or ``{"kind": "uart", "id", "baud",
    "tx"?, "rx"?}`` (a board: :class:`UartPort`)."""
    kind = link.get("kind")
    if kind == "udp":
        return UdpPort(str(link["host"]), int(link["port"]),  # type: ignore[call-overload]
                       str(link.get("peer", "last")))
    if kind == "serial":
        baud = int(link.get("baud", 0) or 0)  # type: ignore[call-overload]
        if link.get("driver") == "pyserial":
            return PyserialPort(str(link["device"]), baud or 115200)
        return TtyPort(str(link["device"]), baud)
    if kind == "uart":
        return UartPort(int(link["id"]), int(link["baud"]),  # type: ignore[call-overload]
                        link.get("tx"), link.get("rx"))
    raise ValueError("link kind = " + repr(kind) + "; allowed: 'udp', 'serial', 'uart'")

"""The loopback CAN hub (socketcand's raw mode): python-can's own ``socketcand`` client on both
ends, a frame reaches every other client of its channel and never its sender, and a client that
stops reading loses frames that are counted exactly, without stalling the bus."""

from __future__ import annotations

import socket
import time

import can
import pytest

from bridge.mesh.can_hub import CanHub

_DEADLINE_S = 10.0


def _bus(hub: CanHub, channel: str = "fta0") -> can.BusABC:
    return can.Bus(interface="socketcand", host=hub.host, port=hub.port, channel=channel)


def _until(cond: object, what: str) -> None:
    end = time.monotonic() + _DEADLINE_S
    while not cond():  # type: ignore[operator]
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.001)


class _RawClient:
    """A socketcand client by hand that reads only when told: the slow receiver."""

    def __init__(self, hub: CanHub, channel: str) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1024)  # a small window
        self.sock.settimeout(_DEADLINE_S)
        self.sock.connect((hub.host, hub.port))
        self.buf = b""
        self.replies: list[str] = []
        self._expect("< hi >")
        self.sock.sendall(f"< open {channel} >".encode())
        self._expect("< ok >")
        self.sock.sendall(b"< rawmode >")
        self._expect("< ok >")

    def name(self) -> str:
        host, port = self.sock.getsockname()[:2]
        return f"{host}:{port}"

    def _expect(self, text: str) -> None:
        while text.encode() not in self.buf:
            self.buf += self.sock.recv(4096)
        k = self.buf.index(text.encode()) + len(text)
        self.buf = self.buf[k:]

    def frames(self, n: int) -> list[str]:
        """Read until ``n`` frames have arrived (deadline-bounded)."""
        self.sock.settimeout(_DEADLINE_S)
        while self.buf.count(b"< frame ") < n:
            chunk = self.sock.recv(1 << 16)
            assert chunk, "the hub closed the connection"
            self.buf += chunk
        return [f.strip() for f in self.buf.decode().split(">") if f.strip()]

    def close(self) -> None:
        self.sock.close()


def test_a_frame_reaches_every_other_client_of_its_channel_and_never_its_sender() -> None:
    with CanHub() as hub:
        a, b, other = _bus(hub), _bus(hub), _bus(hub, "fta1")
        try:
            sent = [can.Message(arbitration_id=0x10000 + k, data=bytes([k, 0xA5, 0xFF]),
                                is_extended_id=True) for k in range(3)]
            for m in sent:
                a.send(m)
            got = [b.recv(_DEADLINE_S) for _ in sent]
            assert [(m.arbitration_id, bytes(m.data), m.is_extended_id) for m in got if m] == \
                [(m.arbitration_id, bytes(m.data), True) for m in sent]
            # B's marker is queued for A after everything A sent had been relayed: were A's own
            # frames echoed, they would come first
            b.send(can.Message(arbitration_id=0x7FF, data=b"\x01", is_extended_id=False))
            first = a.recv(_DEADLINE_S)
            assert first is not None and first.arbitration_id == 0x7FF
            assert not first.is_extended_id
            # the other channel heard neither: its first frame is its own channel's
            a2 = _bus(hub, "fta1")
            try:
                a2.send(can.Message(arbitration_id=0x123, data=b"", is_extended_id=False))
                m = other.recv(_DEADLINE_S)
                assert m is not None and m.arbitration_id == 0x123
            finally:
                a2.shutdown()
            assert hub.frames == 5
            assert hub.overruns() == {}
        finally:
            for bus in (a, b, other):
                bus.shutdown()


def test_a_client_that_stops_reading_loses_frames_counted_exactly_and_stalls_nobody() -> None:
    burst, most = 50, 200_000
    with CanHub(depth=2 * burst) as hub:
        slow = _RawClient(hub, "fta0")
        a, b = _bus(hub), _bus(hub)
        try:
            got: list[int] = []

            def burst_through(k0: int) -> None:
                for k in range(k0, k0 + burst):
                    a.send(can.Message(arbitration_id=k, data=k.to_bytes(8, "little"), is_extended_id=True))
                for _ in range(burst):
                    m = b.recv(_DEADLINE_S)
                    assert m is not None, f"the reading client lost a frame after {len(got)}"
                    got.append(m.arbitration_id)

            # the reader keeps up burst by burst; the slow one never reads, so once the kernel's
            # buffers of its connection are full its frames queue at the hub and then are lost
            n = 0
            while n < most and not hub.overruns():
                burst_through(n)
                n += burst
            for _ in range(4):  # and then more, some of them lost to it too
                burst_through(n)
                n += burst
            assert got == list(range(n))
            _until(lambda: hub.frames == n, "the hub to relay every frame")
            lost = hub.overruns()
            assert set(lost) == {slow.name()}, lost
            dropped = lost[slow.name()]
            assert 0 < dropped < n
            # what it did not lose is all still there: received + lost == sent, exactly
            frames = slow.frames(n - dropped)
            assert len(frames) == n - dropped
            ids = [int(f.split()[2], 16) for f in frames]
            assert ids == sorted(ids) and ids[0] == 0  # the first frames went out before the stall
        finally:
            a.shutdown()
            b.shutdown()
            slow.close()


def test_bad_frames_are_answered_with_an_error_and_relay_nothing() -> None:
    with CanHub() as hub:
        c = _RawClient(hub, "fta0")
        try:
            c.sock.sendall(b"< send zz 1 00 >< send 10 x >< bogus >")
            for _ in range(2):
                c._expect("< error bad frame >")
            c._expect("< error unknown command >")
            assert hub.frames == 0
        finally:
            c.close()
    with pytest.raises(ValueError, match="depth = 0"):
        CanHub(depth=0)

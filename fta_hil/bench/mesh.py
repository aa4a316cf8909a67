"""Latency and throughput of the mesh backends, in one process (``bench_mesh``).

Round trip: agent 0 (bus A) publishes tick k, agent 1 (bus B) sees it and publishes tick k back,
agent 0 sees that; the time of the whole exchange, per tick. ``poll`` variants spin on
:meth:`~bridge.mesh.base.NeighbourBus.poll` (the transport's floor); ``wait`` variants use the
lockstep call :meth:`~bridge.mesh.base.NeighbourBus.wait` (polled with a growing sleep of 20 us
up to 1 ms, or blocking where the backend can). Rate: one publisher sends ``n_rate`` states as
fast as it can; ``publish`` is the sender's rate, ``delivered`` the end-to-end rate until the
last one is seen by the receiver (latest value wins: intermediate states may be superseded;
``received_of_n`` counts those the receiver still got). The Zenoh peers here use
``congestion="block"``: with ``"drop"`` a burst like this one can lose its *last* sample at
the sender (seen with ``express=True``), so a lockstep fleet must block, while a real-time one
is repaired by its next periodic publish.

Run: ``python -m fta_hil.bench.mesh`` (prints JSON). Figures are medians and 99th percentiles
in microseconds, rates in messages per second.
"""

from __future__ import annotations

import json
import socket
import statistics
import time
import uuid
from collections.abc import Callable

from bridge.mesh.base import NeighbourBus
from bridge.mesh.can_bus import CanBus, CanConfig
from bridge.mesh.loopback import LoopbackBus, LoopbackHub
from bridge.mesh.zenoh_bus import ZenohBus, ZenohConfig, endpoint, run_router

_X = (0.1, -0.2, 0.3)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _pair(a: NeighbourBus, b: NeighbourBus) -> None:
    a.attach(0, [1])
    b.attach(1, [0])
    if a.wait_alive(0, 10.0) != {1} or b.wait_alive(1, 10.0) != {0}:
        raise RuntimeError("bench: the two buses did not see each other")


def _await(bus: NeighbourBus, agent: int, tick: int, use_wait: bool) -> None:
    if use_wait:
        got = bus.wait(agent, tick, 5.0)
        if not got or next(iter(got.values())).tick < tick:
            raise RuntimeError(f"bench: tick {tick} lost")
        return
    deadline = time.monotonic() + 5.0
    while True:
        for m in bus.poll(agent):
            if m.tick >= tick:
                return
        if time.monotonic() > deadline:
            raise RuntimeError(f"bench: tick {tick} lost")


def _rtt(a: NeighbourBus, b: NeighbourBus, n: int, use_wait: bool, start: int) -> list[float]:
    out = []
    for k in range(start, start + n):
        t0 = time.perf_counter()
        a.publish(0, k, _X)
        _await(b, 1, k, use_wait)
        b.publish(1, k, _X)
        _await(a, 0, k, use_wait)
        out.append(time.perf_counter() - t0)
    return out


def _stats(prefix: str, xs: list[float], res: dict[str, float]) -> None:
    xs = sorted(xs)
    res[prefix + "_median"] = round(statistics.median(xs) * 1e6, 1)
    res[prefix + "_p99"] = round(xs[min(len(xs) - 1, int(0.99 * len(xs)))] * 1e6, 1)


def _rate(a: NeighbourBus, b: NeighbourBus, n: int, start: int, res: dict[str, float], prefix: str
          ) -> None:
    before = b.counters.get("accepted", 0)
    t0 = time.perf_counter()
    for k in range(start, start + n):
        a.publish(0, k, _X)
    t1 = time.perf_counter()
    _await(b, 1, start + n - 1, False)
    t2 = time.perf_counter()
    res[prefix + "_publish_msgs_s"] = round(n / (t1 - t0))
    res[prefix + "_delivered_msgs_s"] = round(n / (t2 - t0))
    # the receiver polls only at the end: its ring keeps the newest few (latest value wins)
    res[prefix + "_received_of_n"] = b.counters.get("accepted", 0) - before


def _measure(name: str, make: Callable[[], tuple[NeighbourBus, NeighbourBus]], n_rtt: int,
             n_rate: int, res: dict[str, float], rate: bool) -> None:
    a, b = make()
    try:
        _pair(a, b)
        _rtt(a, b, 50, False, 0)  # warm up
        _stats(name + "_rtt_us", _rtt(a, b, n_rtt, False, 50), res)
        _stats(name + "_wait_rtt_us", _rtt(a, b, n_rtt, True, 50 + n_rtt), res)
        if rate:
            _rate(a, b, n_rate, 50 + 2 * n_rtt, res, name + "_rate")
    finally:
        a.close()
        b.close()


def bench_mesh(n_rtt: int = 2000, n_rate: int = 20000) -> dict[str, float]:
    """Measure every backend in this process; return ``{figure: value}`` (us or msgs/s)."""
    res: dict[str, float] = {}

    def loopback() -> tuple[NeighbourBus, NeighbourBus]:
        hub = LoopbackHub()
        return LoopbackBus(hub), LoopbackBus(hub)

    def zenoh_peer(express: bool) -> Callable[[], tuple[NeighbourBus, NeighbourBus]]:
        def make() -> tuple[NeighbourBus, NeighbourBus]:
            p1, p2 = _free_port(), _free_port()
            fleet = "bench" + uuid.uuid4().hex[:6]
            a = ZenohBus(fleet, ZenohConfig.peer(p1, express=express, congestion="block"))
            try:
                return a, ZenohBus(fleet, ZenohConfig.peer(p2, [p1], express=express,
                                                           congestion="block"))
            except BaseException:
                a.close()
                raise
        return make

    def can_virtual() -> tuple[NeighbourBus, NeighbourBus]:
        ch = "bench" + uuid.uuid4().hex
        return CanBus(CanConfig(channel=ch)), CanBus(CanConfig(channel=ch))

    _measure("loopback", loopback, n_rtt, n_rate, res, True)
    _measure("zenoh_peer", zenoh_peer(False), n_rtt, n_rate, res, True)
    _measure("zenoh_peer_express", zenoh_peer(True), n_rtt, n_rate, res, True)
    port = _free_port()
    with run_router(endpoint(port)):
        fleet = "bench" + uuid.uuid4().hex[:6]

        def routed() -> tuple[NeighbourBus, NeighbourBus]:
            a = ZenohBus(fleet, ZenohConfig.client(port))
            try:
                return a, ZenohBus(fleet, ZenohConfig.client(port))
            except BaseException:
                a.close()
                raise

        _measure("zenoh_router", routed, n_rtt, n_rate, res, False)
    _measure("can_virtual", can_virtual, n_rtt, n_rate, res, True)
    return res


if __name__ == "__main__":
    print(json.dumps(bench_mesh(), indent=1))

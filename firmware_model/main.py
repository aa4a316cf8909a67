"""The program a board boots (``main.py``), run here by ``micropython`` (or CPython) as::

    MICROPYPATH=<repo>:.frozen micropython -X heapsize=64k firmware_model/main.py CONFIG

Reads the config (JSON: ``argv[1]``, else :data:`DEFAULT_CONFIG`), builds the port
(:func:`ports.open_link`) and the :class:`onboard.Onboard`, runs the loop, writes the stats
(JSON, to the config's ``stats`` path) and exits: 0 when the last tick was answered (lockstep)
or after ``idle_exit_s`` of silence (real time); 3 when no sample came within
``start_timeout_s``; 4 on MemoryError; 5 when lockstep went silent before its last tick.

The loop (integer ticks from ``ticks_us``): every pass reads everything waiting (each read
handed to ``Onboard.on_bytes``: lockstep steps as a stamp completes), then ``Onboard.tick``
(timers; real time, the step on the newest sample), then, at each period boundary (the
controller's period ``h_ms``, a fixed grid ``t0 + n h`` from the ticks; behind it, the grid
restarts from now and ``overruns`` counts it), the exit checks. Then idle time: an explicit
``gc.collect()`` when free heap is below ``gc_margin`` (timed with ticks_us), then
``port.wait`` until the next boundary (it returns as soon as bytes arrive). Automatic
collections (the allocator's, when the heap ran out) are counted from drops of
``gc.mem_alloc()`` not caused by an explicit collect.

Config (floats as the hex of their little-endian IEEE-754 double, ``struct.pack('<d',
v).hex()``: MicroPython's decimal parsing is not always correctly rounded): ``agent``,
``sysid``, ``compid``, ``neighbours`` ``[[j, weight_hex, sysid_j]]``, ``params``
``[[NAME, value_hex]]``, ``h_ms`` (hex), ``lockstep``, ``last_tick``, ``link``,
``idle_exit_s``, ``start_timeout_s``, ``stats`` (path or null), ``gc_margin`` (bytes); optional
``linger_s`` (lockstep: after the last answer, exit after this much silence; default 0.3).
"""

import gc
import json
import struct
import sys

from firmware_model import ports
from firmware_model.onboard import STATE_NAMES, Onboard
from firmware_model.params import ParamStore

DEFAULT_CONFIG = "onboard.json"
RX_BUF = 512
#: a drop of gc.mem_alloc() up to this (B) is a block given back, not a collection
SHRINK = 1024


def hexf(s: str) -> float:
    """A float from the hex of its little-endian IEEE-754 double."""
    return float(struct.unpack("<d", bytes.fromhex(s))[0])


def load_config(path: str) -> "dict[str, object]":
    with open(path) as f:
        cfg: dict[str, object] = json.loads(f.read())
    return cfg


class Heap:
    """Heap accounting the board way: explicit collections in idle time, timed; automatic ones
    counted; the high-water of ``gc.mem_alloc()``. CPython has no ``mem_alloc``: only the
    explicit collections are timed there."""

    def __init__(self, clk: object, margin: int) -> None:
        self.clk = clk
        self.margin = margin
        self.have = hasattr(gc, "mem_alloc")
        self.size = gc.mem_alloc() + gc.mem_free() if self.have else 0  # type: ignore[attr-defined]
        self.collections = 0
        self.auto = 0
        self.pause_max_us = 0
        self.pause_total_us = 0
        self.high = 0
        self.allocated = 0  # bytes allocated between samples (drops excluded)
        self.drops: list[list[int]] = []  # the first automatic ones: [mem_alloc before, after]
        self.shrinks = 0
        self._last = gc.mem_alloc() if self.have else 0  # type: ignore[attr-defined]

    def sample(self) -> None:
        if not self.have:
            return
        a = gc.mem_alloc()  # type: ignore[attr-defined]
        if a + SHRINK < self._last:
            self.auto += 1  # a drop no explicit collect made: the allocator collected
            if len(self.drops) < 8:
                self.drops.append([self._last, a])
        elif a < self._last:
            self.shrinks += 1  # a block given back (a realloc shrinking), not a collection
        else:
            self.allocated += a - self._last
        if a > self.high:
            self.high = a
        self._last = a

    def collect(self, force: bool = False) -> None:
        self.sample()
        if not force and (not self.have or gc.mem_free() >= self.margin):  # type: ignore[attr-defined]
            return
        c = self.clk
        t0 = c.ticks_us()  # type: ignore[attr-defined]
        gc.collect()
        dt = c.ticks_diff(c.ticks_us(), t0)  # type: ignore[attr-defined]
        self.collections += 1
        self.pause_total_us += dt
        if dt > self.pause_max_us:
            self.pause_max_us = dt
        if self.have:
            self._last = gc.mem_alloc()  # type: ignore[attr-defined]


def build(cfg: "dict[str, object]", port: object, clk: object) -> Onboard:
    store = ParamStore()
    for row in cfg["params"]:  # type: ignore[attr-defined]
        store.set(row[0], hexf(row[1]))
    nbrs = []
    for row in cfg["neighbours"]:  # type: ignore[attr-defined]
        nbrs.append((int(row[0]), hexf(row[1]), int(row[2])))
    return Onboard(int(cfg["agent"]), int(cfg["sysid"]), nbrs, store,  # type: ignore[call-overload]
                   hexf(cfg["h_ms"]), bool(cfg["lockstep"]), int(cfg["last_tick"]),  # type: ignore[arg-type, call-overload]
                   port, int(cfg.get("compid", 191)), clk)  # type: ignore[call-overload]


def run(cfg: "dict[str, object]", ob: Onboard, port: object, clk: object, heap: Heap,
        out: "dict[str, object]") -> int:
    """The loop; fills ``out`` as it goes (the stats survive an exception); the exit code."""
    ticks_us = clk.ticks_us  # type: ignore[attr-defined]
    diff = clk.ticks_diff  # type: ignore[attr-defined]
    add = clk.ticks_add  # type: ignore[attr-defined]
    read_into = port.read_into  # type: ignore[attr-defined]
    wait = port.wait  # type: ignore[attr-defined]
    period = round(ob.h_ms * 1000.0)
    if period < 1:
        period = 1
    idle_us = int(float(cfg.get("idle_exit_s", 5.0)) * 1e6)  # type: ignore[arg-type]
    start_us = int(float(cfg.get("start_timeout_s", 60.0)) * 1e6)  # type: ignore[arg-type]
    linger_us = int(float(cfg.get("linger_s", 0.3)) * 1e6)  # type: ignore[arg-type]
    buf = bytearray(RX_BUF)
    t0 = ticks_us()
    nxt = add(t0, period)
    last_rx = t0
    heard = False
    passes = 0
    periods = 0
    overruns = 0
    busy_us = 0
    busy_max_us = 0
    steps0 = 0
    code = 0
    heap.collect(True)
    while True:
        now = ticks_us()
        n = read_into(buf)
        got = n > 0
        while n > 0:
            ob.on_bytes(buf, n, now)
            n = read_into(buf)
        ob.tick(now)
        passes += 1
        if got:
            last_rx = now
            heard = heard or ob.newest_ms >= 0
            b = diff(ticks_us(), now)
            busy_us += b
            if b > busy_max_us:
                busy_max_us = b
        heap.sample()
        if diff(now, nxt) >= 0:  # a period boundary
            periods += 1
            nxt = add(nxt, period)
            if diff(nxt, now) <= 0:
                overruns += 1
                nxt = add(now, period)
            quiet = diff(now, last_rx)
            if ob.done and quiet >= linger_us:
                break
            if heard and quiet >= idle_us:
                code = 0 if not ob.lockstep else 5
                break
            if not heard and diff(now, t0) >= start_us:
                code = 3
                break
        heap.collect()
        left = diff(nxt, ticks_us())
        if left > 0:
            wait(left)
    elapsed = diff(ticks_us(), t0)
    out["code"] = code
    out["elapsed_s"] = elapsed / 1e6
    out["loop"] = {"passes": passes, "periods": periods, "overruns": overruns,
                   "period_us": period, "busy_us": busy_us, "busy_max_us": busy_max_us,
                   "busy_per_step_us": busy_us / ob.stepped if ob.stepped > steps0 else 0.0}
    return code


def heap_stats(heap: Heap, elapsed_s: float, ob: "Onboard | None") -> "dict[str, object]":
    total = heap.collections + heap.auto
    return {
        "available": heap.have, "size": heap.size, "high_water": heap.high,
        "collections": heap.collections, "auto_collections": heap.auto,
        "collections_per_s": total / elapsed_s if elapsed_s > 0 else 0.0,
        "pause_max_us": heap.pause_max_us, "pause_total_us": heap.pause_total_us,
        "margin": heap.margin, "allocated": heap.allocated, "auto_drops": heap.drops,
        "shrinks": heap.shrinks,
        "allocated_per_step": heap.allocated / ob.stepped if ob is not None and ob.stepped else 0.0,
    }


def write_stats(path: object, stats: "dict[str, object]") -> None:
    if path is None:
        return
    with open(str(path), "w") as f:
        f.write(json.dumps(stats))


def main(argv: "list[str]") -> int:
    path = argv[1] if len(argv) > 1 else DEFAULT_CONFIG
    cfg = load_config(path)
    gc.collect()  # the imports' and the config's garbage, before the accounting starts
    clk = ports.clock()
    heap = Heap(clk, int(cfg.get("gc_margin", 8192)))  # type: ignore[call-overload]
    stats: dict[str, object] = {"agent": cfg.get("agent"), "interpreter": sys.implementation.name,
                                "config": path, "error": None}
    ob = None
    code = 4
    port = ports.open_link(cfg["link"])  # type: ignore[arg-type]
    try:
        ob = build(cfg, port, clk)
        code = run(cfg, ob, port, clk, heap, stats)
    except MemoryError:
        stats["error"] = "MemoryError"
        code = 4
    except Exception as e:  # a board logs it and exits, the stats written
        stats["error"] = type(e).__name__ + ": " + str(e)
        print("onboard: " + str(stats["error"]))
        code = 1
    finally:
        port.close()  # type: ignore[attr-defined]
    elapsed = float(stats.get("elapsed_s", 0.0))  # type: ignore[arg-type]
    heap.collect(True)
    stats["code"] = code
    stats["heap"] = heap_stats(heap, elapsed, ob)
    if ob is not None:
        stats["onboard"] = ob.stats()
        print("agent " + str(ob.agent) + ": answered " + str(ob.answered) + " samples, state "
              + STATE_NAMES[ob.state] + ", exit " + str(code))
    write_stats(cfg.get("stats"), stats)
    return code


if __name__ == "__main__":
    sys.exit(main(sys.argv))

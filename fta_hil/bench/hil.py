"""``fta-hil bench hil``: the on-board program under MicroPython in the loop (docs/firmware.md).

Every figure comes from fleets launched with ``--controller micropython``: each controller is a
``micropython`` unix-port process with a small board's heap (96 KiB) running
``firmware_model/main.py`` (compiled by mpy-cross)
against its vehicle, over UDP or a serial line (a pty pair paced at 921600 baud, 8N1):

* **per-tick cost** of the on-board program under MicroPython, measured by the program itself
  (``ticks_us`` around the work a sample triggers: parse, step, encode, write) against the
  10 ms period, mean and worst, and its heap (high water, collections per second, longest
  pause);
* **lockstep agent-ticks/s** with MicroPython controllers (rings of 3, 8, 16; one worker), the
  run phase without the pre-flight, and whether each equals the reference bit for bit;
* **real time at 100 Hz**: deadline misses and start jitter of the fleet's worker, the attitude
  -> command latency (the vehicle's sample sent -> the SET_ATTITUDE_TARGET with its
  ``time_boot_ms`` read by the vehicle, the worker's clock), the samples answered before the
  next tick, and the controllers' own loop overruns, for 3, 8 and 16 controllers over UDP and
  over serial.

This machine has 2 cores: 16 MicroPython processes and the fleet's worker share them, so the
real-time rows at 16 measure a host that is oversubscribed, which is what they show.
"""

from __future__ import annotations

import math
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fta_hil.core.protocols import Discretisation
from fta_hil.core.scenarios import build_scenario
from fta_hil.fleet.launch import run_fleet
from fta_hil.fleet.spec import PortPlan, spec_from_scenario
from fta_hil.progress import track

__all__ = ["fleet_run", "run_bench_hil"]

Out = Callable[[str], None]


def _scenario(n: int) -> Any:
    """Example 2 for 3 agents, else ``bench fleet``'s ring (agent 0 linear, seeded attitudes)."""
    from fta_hil.bench.fleet import ring_scenario

    return build_scenario("paper-global") if n == 3 else ring_scenario(n)


def fleet_run(n: int, mode: str, link: str, duration: float) -> dict[str, Any]:
    """One fleet of ``n`` MicroPython controllers (Example 2 for 3, else a ring; implicit
    discretisation; one worker, loopback mesh) and its figures."""
    sc = _scenario(n)
    proto = sc.protocol.with_discretisation(Discretisation("implicit"))
    spec = spec_from_scenario(sc, duration=duration, dt=0.01, mode=mode,  # type: ignore[arg-type]
                              ports=PortPlan.free(n), protocol=proto, tlog=False,
                              external=list(range(n)), controller="micropython", link=link)  # type: ignore[arg-type]
    with tempfile.TemporaryDirectory() as d:
        res = run_fleet(spec, Path(d) / "run", workers=1, compare=(mode == "lockstep"))
    s = res.summary
    ctrl = [c for c in s["controllers"] if c["kind"] == "micropython"]
    stats = [c["stats"] for c in ctrl]
    loops = [st["loop"] for st in stats]
    heaps = [st["heap"] for st in stats]
    steps = [st["onboard"]["stepped"] for st in stats]
    busy = sum(lp["busy_us"] for lp in loops) / max(1, sum(steps))
    w = s["workers_stats"][0]
    row: dict[str, Any] = {
        "n": n, "mode": mode, "link": link, "ticks": spec.steps,
        "equal": s["equal_to_reference"],
        "step_us_mean": busy, "step_us_max": max(lp["busy_max_us"] for lp in loops),
        "period_us": 10_000,
        "heap_high_water": max(h["high_water"] for h in heaps),
        "heap_size": heaps[0]["size"],
        "collections_per_s": max(h["collections_per_s"] for h in heaps),
        "gc_pause_max_us": max(h["pause_max_us"] for h in heaps),
        "allocated_per_step": max(h["allocated_per_step"] for h in heaps),
        "controller_overruns": sum(lp["overruns"] for lp in loops),
        "errors": [st["error"] for st in stats if st["error"]],
    }
    if mode == "lockstep":
        run_s = w["run_s"] - w["preflight_s"]
        row["agent_ticks_per_s"] = n * spec.steps / run_s
    else:
        rt = s["realtime"]
        row.update(miss_fraction=rt["miss_fraction"], deadline_misses=rt["deadline_misses"],
                   jitter_p50_s=rt["jitter_p50_s"], jitter_p99_s=rt["jitter_p99_s"],
                   latency_p50_s=rt["external_latency_p50_s"],
                   latency_p99_s=rt["external_latency_p99_s"],
                   samples=rt["external_samples"], answered=rt["external_answered"])
    if link == "serial":
        row["line_utilisation_max"] = max(ln["utilisation_max"] or 0.0 for ln in s["serial"])
        row["line_overruns"] = sum(ln["overruns"] for ln in s["serial"])
    return row


#: Under micropython, in the flash image: the heap each module of the program takes once imported
#: (bytecode and objects: the unix port loads the .mpy onto the heap), cumulative by import order
_FOOTPRINT = """
import gc, json
gc.collect()
base = gc.mem_alloc()
out = {}
last = base
for m in ("firmware_model.mavlite", "firmware_model.controller", "firmware_model.onboard",
          "firmware_model.ports", "firmware_model.main"):
    __import__(m)
    gc.collect()
    a = gc.mem_alloc()
    out[m.split(".")[1]] = a - last
    last = a
out["total"] = last - base
print(json.dumps(out))
"""


def import_footprint() -> dict[str, Any]:
    """What the program's modules take of the heap once imported under micropython (from the
    mpy-cross flash image the fleet runs), and whether it loads in a 64 KiB heap at all."""
    import json
    import os
    import subprocess

    from fta_hil.fleet.controllers import flash_image
    from fta_hil.fleet.onboard import micropython_binary

    mp = micropython_binary()
    if mp is None:
        raise RuntimeError("micropython not found")
    with tempfile.TemporaryDirectory() as d:
        flash = flash_image(Path(d))
        size = sum(f.stat().st_size for f in (flash / "firmware_model").glob("*.mpy"))
        env = {**os.environ, "MICROPYPATH": str(flash)}
        p = subprocess.run([str(mp), "-X", "heapsize=512k", "-c", _FOOTPRINT], cwd=flash, env=env,
                           capture_output=True, text=True, timeout=60, check=True)
        small = subprocess.run([str(mp), "-X", "heapsize=64k", "-c", "import firmware_model.main"],
                               cwd=flash, env=env, capture_output=True, text=True, timeout=60,
                               check=False)
    mods: dict[str, int] = json.loads(p.stdout)
    return {"mpy_bytes": size, "modules": mods,
            "fits_64k": small.returncode == 0,
            "error_64k": None if small.returncode == 0 else
            ((small.stderr + small.stdout).strip().splitlines() or ["exit " + str(small.returncode)])[-1]}


def _ms(v: float | None) -> str:
    return "   n/a" if v is None or not math.isfinite(v) else f"{v * 1e3:6.2f}"


def run_bench_hil(*, quick: bool = False, out: Out = print) -> dict[str, Any]:
    """The figures of the module docstring; ``quick``: 3 controllers only, short runs."""
    fp = import_footprint()
    mods = ", ".join(f"{k} {v / 1024:.1f}" for k, v in fp["modules"].items() if k != "total")
    out(f"the program loaded: {fp['mpy_bytes'] / 1000:.1f} kB of .mpy take "
        f"{fp['modules']['total'] / 1024:.1f} KiB of heap once imported ({mods} KiB); "
        f"64 KiB heap: {'loads' if fp['fits_64k'] else 'does not load: ' + str(fp['error_64k'])}")
    sizes = [3] if quick else [3, 8, 16]
    ls_dur, rt_dur = (0.2, 0.5) if quick else (1.0, 3.0)
    out("MicroPython controllers (micropython -X heapsize=96k -m firmware_model.main, mpy-cross "
        "bytecode), one process per agent; 1 worker, loopback mesh, implicit, 100 Hz")
    out(f"lockstep ({round(ls_dur / 0.01)} ticks): per-tick cost of the on-board program "
        "against the 10 ms period, heap, throughput")
    out(f"  {'n':>3} {'link':>6} {'step mean/max us':>17} {'of period':>9} {'heap high':>10} "
        f"{'gc/s':>6} {'gc max us':>9} {'B/step':>7} {'agent-ticks/s':>13} {'equal':>6}")
    lockstep = []
    for n in track(sizes, "bench hil: lockstep", describe=lambda n: f"{n} controllers"):
        r = fleet_run(n, "lockstep", "udp", ls_dur)
        lockstep.append(r)
        out(f"  {n:>3} {'udp':>6} {r['step_us_mean']:8.0f} /{r['step_us_max']:7.0f} "
            f"{r['step_us_mean'] / r['period_us']:9.3f} {r['heap_high_water'] / 1024:7.1f} KiB "
            f"{r['collections_per_s']:6.2f} {r['gc_pause_max_us']:9.0f} "
            f"{r['allocated_per_step']:7.0f} {r['agent_ticks_per_s']:13.0f} {r['equal']!s:>6}")
    out(f"real time, 100 Hz, {rt_dur:g} s: the worker's misses and jitter; attitude -> command "
        "latency (sample sent -> its answer read by the vehicle)")
    out(f"  {'n':>3} {'link':>6} {'misses':>7} {'jitter p50/p99 ms':>18} "
        f"{'latency p50/p99 ms':>19} {'answered':>15} {'ctrl overruns':>13} {'line util':>9}")
    realtime = []
    for n in track(sizes, "bench hil: real time", describe=lambda n: f"{n} controllers"):
        for link in ("udp", "serial"):
            r = fleet_run(n, "realtime", link, rt_dur)
            realtime.append(r)
            util = f"{r['line_utilisation_max']:9.3f}" if link == "serial" else f"{'-':>9}"
            out(f"  {n:>3} {link:>6} {100 * r['miss_fraction']:6.2f}% "
                f"{_ms(r['jitter_p50_s'])} / {_ms(r['jitter_p99_s'])}  "
                f"{_ms(r['latency_p50_s'])} / {_ms(r['latency_p99_s'])}  "
                f"{r['answered']:6d} / {r['samples']:<6d} {r['controller_overruns']:13d} {util}")
    return {"footprint": fp, "lockstep": lockstep, "realtime": realtime}

"""`fta-hil bench WHAT`: every benchmark, each printing figures measured side by side in one run.

Each benchmark is one entry of :data:`BENCHES`: its help, its options and a runner that returns
its figures (printed as JSON with ``--json``) and the exit code. Adding a benchmark: a module in
:mod:`fta_hil.bench` and one entry here.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bridge.mesh.registry import mesh_names
from fta_hil.cli.args import int_in, positive_float
from fta_hil.errors import ConfigError

__all__ = ["BENCHES", "add_parser", "run"]

_JSON = "also print the figures as JSON"


def _sim(a: argparse.Namespace) -> tuple[Any, int]:
    from fta_hil.bench.sim import run_bench_sim

    return run_bench_sim(quick=a.quick), 0


def _discrete(a: argparse.Namespace) -> tuple[Any, int]:
    from fta_hil.bench.discrete import discretisation_table, format_disc, format_quant, quantiser_table

    # --quick: one period, the two ends of the consensus attitudes, one level count, and the
    # quantisers at h = 5 ms for 4 s (their floors scale with h; reached by ~2 s)
    if a.quick:
        rows = discretisation_table(periods=(1e-2,), consensus=(None, 2.9))
        quant = quantiser_table(h=5e-3, duration=4.0, levels=(7,))
    else:
        rows = discretisation_table()
        quant = quantiser_table()
    print("Example 2 (g = 1 rad/s) at a fixed period: residual = max disagreement over the "
          "last second; boundary layer width 10 g h")
    print(format_disc(rows))
    print()
    print(f"Command quantisers (Example 2, h = {quant[0].h * 1e3:g} ms, full scale 2 rad/s)")
    print(format_quant(quant))
    return None, 0 if all(r.meets_target for r in rows if r.kind == "implicit") else 1


def _fleet(a: argparse.Namespace) -> tuple[Any, int]:
    from fta_hil.bench.fleet import run_bench_fleet

    return run_bench_fleet(quick=a.quick), 0


def _plant(a: argparse.Namespace) -> tuple[Any, int]:
    from fta_hil.bench.plant import run_bench_plant

    return run_bench_plant(quick=a.quick), 0


def _live(a: argparse.Namespace) -> tuple[Any, int]:
    from fta_hil.bench.live import run_bench_live

    figs = run_bench_live(quick=a.quick, agents=a.agents, rounds=a.rounds, rate_hz=a.rate)
    return figs, 0 if not any(r.get("error") for r in figs["runs"]) else 1


def _live_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--agents", type=int_in("--agents", 3, 1000), default=None,
                   help="fleet size, a ring (default 256; --quick: 16)")
    p.add_argument("--rounds", type=int_in("--rounds", 1, 20), default=None,
                   help="off/on pairs of runs (default 3; --quick: 1)")
    p.add_argument("--rate", type=int_in("--rate", 10, 1000), default=100, metavar="HZ",
                   help="the fleet's control rate (default 100 Hz)")


def _hil(a: argparse.Namespace) -> tuple[Any, int]:
    from fta_hil.bench.hil import run_bench_hil

    figs = run_bench_hil(quick=a.quick)
    ok = all(r["equal"] is True and not r["errors"] for r in figs["lockstep"])
    return figs, 0 if ok else 1


def _hosts(a: argparse.Namespace) -> tuple[Any, int]:
    from fta_hil.bench.hosts import run_bench_hosts

    figs = run_bench_hosts(quick=a.quick)
    return figs, 0 if figs["all_equal"] else 1


def _faults(a: argparse.Namespace) -> tuple[Any, int]:
    from fta_hil.bench.faults import run_bench_faults

    return run_bench_faults(quick=a.quick, seed=a.seed), 0


def _soak(a: argparse.Namespace) -> tuple[Any, int]:
    from fta_hil.bench.soak import run_bench_soak

    return run_bench_soak(a.minutes, agents=a.agents, workers=a.workers, transport=a.transport,
                          zenoh_mode=a.zenoh_mode, rate=a.rate, interval=a.interval), 0


def _sensors(a: argparse.Namespace) -> tuple[Any, int]:
    from fta_hil.bench.sensors import run_bench_sensors

    figs = run_bench_sensors(quick=a.quick)
    return figs, 0 if figs["tick"]["equal_off"] and figs["tick"]["equal_on"] else 1


def _robust(a: argparse.Namespace) -> tuple[Any, int]:
    from fta_hil.bench.robust import run_bench_robust

    return run_bench_robust(quick=a.quick, jobs=a.jobs, out_dir=a.out), 0


def _robust_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--jobs", type=int, help="processes for the cases (default: 1 with --quick, "
                   "else the CPUs, at most 2)")
    p.add_argument("--out", type=Path, help="folder for robust.json, robust.csv and the PNGs")


def _firmware(a: argparse.Namespace) -> tuple[Any, int]:
    from fta_hil.bench.firmware import run_bench_firmware

    return run_bench_firmware(quick=a.quick), 0


def _codec(a: argparse.Namespace) -> tuple[Any, int]:
    from fta_hil.bench.codec import run_bench_codec

    return run_bench_codec(quick=a.quick), 0


def _fuzz(a: argparse.Namespace) -> tuple[Any, int]:
    from fta_hil.fuzz.run import run_fuzz

    if a.count is not None and a.count < 10:
        raise ConfigError("--count", a.count, "an integer >= 10 (MAVLink frames)")
    rep = run_fuzz(quick=a.quick, seed=a.seed, count=a.count,
                   out=(lambda s: None) if a.json else print)
    print(json.dumps(rep.as_dict(), indent=2) if a.json else rep.format())
    return None, 0 if rep.ok else 1


def _seed(help: str) -> Callable[[argparse.ArgumentParser], None]:
    def add(p: argparse.ArgumentParser) -> None:
        p.add_argument("--seed", type=int, default=0, help=help)

    return add


def _soak_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--minutes", type=positive_float("--minutes"), required=True,
                   help="how long the fleet runs (wall minutes)")
    p.add_argument("--agents", type=int, default=32, help="fleet size, a ring (default 32)")
    p.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--transport", choices=mesh_names(), default="zenoh",
                   help="the neighbour mesh (default zenoh)")
    p.add_argument("--zenoh-mode", choices=("peer", "router"), default="peer",
                   help="Zenoh peers or one router (default peer)")
    p.add_argument("--rate", type=positive_float("--rate"), default=100.0, help="Hz")
    p.add_argument("--interval", type=positive_float("--interval"),
                   help="report interval, s (default 10, or a twelfth of shorter runs)")


def _fuzz_options(p: argparse.ArgumentParser) -> None:
    _seed("seed of every generator (default 0)")(p)
    p.add_argument("--count", type=int, help="MAVLink frames (default 10^6); CAN frames and "
                   "Zenoh payloads: a tenth of it, at most 10^5")


@dataclass(frozen=True)
class Bench:
    """One benchmark of ``fta-hil bench``."""

    help: str
    run: Callable[[argparse.Namespace], tuple[Any, int]]
    quick: str | None = None  #: help of ``--quick`` (None: the benchmark has none)
    json: str | None = _JSON  #: help of ``--json`` (None: it has none)
    options: Callable[[argparse.ArgumentParser], None] | None = None
    description: str | None = None


#: Benchmark name -> its entry, in the order ``fta-hil bench --help`` lists them.
BENCHES: dict[str, Bench] = {
    "sim": Bench("vectorised simulator vs a Python loop, solve_ivp, memcpy", _sim,
                 quick="tiny sizes (seconds)"),
    "discrete": Bench("chattering of the sign at a fixed rate, the remedies (boundary layer, "
                      "implicit SO(3) step) and the command quantisers", _discrete,
                      quick="two periods, two attitudes", json=None),
    "fleet": Bench("lockstep throughput and real-time deadline misses, jitter and latency of "
                   "launched fleets, with in-fleet and external controllers", _fleet,
                   quick="small fleets (seconds)"),
    "live": Bench("the live Foxglove view's cost to a real-time fleet: deadline misses with the "
                  "view off and on side by side, the view's CPU, and what run.mcap adds to a "
                  "run", _live, quick="16 agents, 1 s (seconds)",
                  options=_live_options),
    "hil": Bench("the on-board program under MicroPython in the loop: its per-tick cost and "
                 "heap, lockstep throughput, real-time misses, jitter and latency over UDP and "
                 "serial", _hil, quick="3 controllers, short runs (seconds)"),
    "hosts": Bench("a fleet over 3-6 processes standing in for hosts, through one Zenoh "
                   "router and two connected routers: lockstep tick rate against an added "
                   "per-hop delay, real-time misses, what a router hop costs", _hosts,
                   quick="12 agents in 3 processes, short runs (seconds)"),
    "faults": Bench("convergence of a real-time fleet with mesh loss, delay and a "
                    "killed-and-restarted agent, side by side with a clean run", _faults,
                    quick="shorter runs (seconds)",
                    options=_seed("seed of the message-loss draws (default 0)")),
    "sensors": Bench("the measurement model: the band consensus settles in with attitude noise, "
                     "gyro noise and bias, sensor delays, and what the sensor costs a tick",
                     _sensors, quick="4 s runs and 300-tick fleets (seconds)"),
    "robust": Bench("each law and discretisation x plant (kinematic, rigid at 3 rate-loop "
                    "bandwidths) x noise x delay on Example 2 and a ring of 10: convergence "
                    "time, band, chattering, effort; the band's scaling law fitted", _robust,
                    quick="Example 2, 24 cases (seconds)", options=_robust_options),
    "soak": Bench("a real-time fleet left running for minutes: worker memory (RSS), "
                  "descriptors and deadline misses over time", _soak,
                  json="also print every figure as JSON", options=_soak_options,
                  description="Run a real-time fleet (100 Hz) for --minutes and report, per "
                  "interval, every worker's RSS and open descriptors (sampled by PID), its "
                  "deadline misses and jitter p99, and whether memory grows past warm-up."),
    "plant": Bench("the rigid plant: conservation and order of its integrator, the "
                   "intermediate-axis flip, a stiffening rate loop against the kinematic plant, "
                   "paper-global-rigid, the cost of a step", _plant,
                   quick="10^4 sub-steps, fewer repetitions (seconds)"),
    "firmware": Bench("controller step cost on CPython and MicroPython, allocations per tick",
                      _firmware, quick="fewer repetitions (seconds)"),
    "codec": Bench("the hot MAVLink codec against pymavlink: encode + parse of one "
                   "agent-tick's messages, source and compiled", _codec,
                   quick="fewer repetitions (seconds)"),
    "fuzz": Bench("seeded fuzzing of the vehicle, offboard link, CAN and Zenoh inputs over "
                  "their real transports, then a fuzzed lockstep fleet", _fuzz,
                  quick="2*10^4 MAVLink frames (seconds)", json="print the report as JSON",
                  options=_fuzz_options),
}


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """The command's options: one sub-command per entry of :data:`BENCHES`."""
    b = sub.add_parser("bench", help="benchmarks (figures measured side by side in one run)",
                       description="Benchmarks; docs/benchmarks.md lists their figures on the "
                       "development machine.")
    bsub = b.add_subparsers(dest="what", metavar="WHAT")
    for name, bench in BENCHES.items():
        p = bsub.add_parser(name, help=bench.help, description=bench.description)
        if bench.quick is not None:
            p.add_argument("--quick", action="store_true", help=bench.quick)
        if bench.options is not None:
            bench.options(p)
        if bench.json is not None:
            p.add_argument("--json", action="store_true", help=bench.json)


def run(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    if a.what is None:
        parser.parse_args(["bench", "--help"])
    bench = BENCHES.get(a.what)
    if bench is None:
        raise ConfigError("bench", a.what, " | ".join(BENCHES))
    from fta_hil.progress import Progress

    # a row for the whole benchmark (its cases and fleets get rows of their own below it)
    with Progress(f"bench {a.what}"):
        figures, rc = bench.run(a)
    if figures is not None and getattr(a, "json", False):
        print(json.dumps(figures, indent=2, default=str))
    return rc

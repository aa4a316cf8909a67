"""`fta-hil bench WHAT`: every benchmark, each printing figures measured side by side in one run."""

from __future__ import annotations

import argparse
import json

from bridge.mesh.registry import mesh_names
from fta_hil.cli.args import positive_float
from fta_hil.errors import ConfigError

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """The command's options."""
    b = sub.add_parser("bench", help="benchmarks (figures measured side by side in one run)",
                       description="Benchmarks; docs/benchmarks.md lists their figures on the "
                       "development machine.")
    bsub = b.add_subparsers(dest="what", metavar="WHAT")
    bs = bsub.add_parser("sim", help="vectorised simulator vs a Python loop, solve_ivp, memcpy")
    bs.add_argument("--quick", action="store_true", help="tiny sizes (seconds)")
    bs.add_argument("--json", action="store_true", help="also print the figures as JSON")
    bd = bsub.add_parser("discrete", help="chattering of the sign at a fixed rate, the remedies "
                         "(boundary layer, implicit SO(3) step) and the command quantisers")
    bd.add_argument("--quick", action="store_true", help="two periods, two attitudes")
    bfl = bsub.add_parser("fleet", help="lockstep throughput and real-time deadline misses, "
                          "jitter and latency of launched fleets")
    bfl.add_argument("--quick", action="store_true", help="two small fleets (seconds)")
    bfl.add_argument("--json", action="store_true", help="also print the figures as JSON")
    bfa = bsub.add_parser("faults", help="convergence of a real-time fleet with mesh loss, "
                          "delay and a killed-and-restarted agent, side by side with a clean run")
    bfa.add_argument("--quick", action="store_true", help="shorter runs (seconds)")
    bfa.add_argument("--seed", type=int, default=0, help="seed of the message-loss draws (default 0)")
    bfa.add_argument("--json", action="store_true", help="also print the figures as JSON")
    bso = bsub.add_parser("soak", help="a real-time fleet left running for minutes: worker "
                          "memory (RSS), descriptors and deadline misses over time",
                          description="Run a real-time fleet (100 Hz) for --minutes and report, "
                          "per interval, every worker's RSS and open descriptors (sampled by "
                          "PID), its deadline misses and jitter p99, and whether memory grows "
                          "past warm-up.")
    bso.add_argument("--minutes", type=positive_float("--minutes"), required=True,
                     help="how long the fleet runs (wall minutes)")
    bso.add_argument("--agents", type=int, default=32, help="fleet size, a ring (default 32)")
    bso.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    bso.add_argument("--transport", choices=mesh_names(), default="zenoh",
                     help="the neighbour mesh (default zenoh)")
    bso.add_argument("--zenoh-mode", choices=("peer", "router"), default="peer",
                     help="Zenoh peers or one router (default peer)")
    bso.add_argument("--rate", type=positive_float("--rate"), default=100.0, help="Hz")
    bso.add_argument("--interval", type=positive_float("--interval"),
                     help="report interval, s (default 10, or a twelfth of shorter runs)")
    bso.add_argument("--json", action="store_true", help="also print every figure as JSON")
    bf = bsub.add_parser("firmware", help="controller step cost on CPython and MicroPython, "
                         "allocations per tick")
    bf.add_argument("--quick", action="store_true", help="fewer repetitions (seconds)")
    bf.add_argument("--json", action="store_true", help="also print the figures as JSON")
    bc = bsub.add_parser("codec", help="the hot MAVLink codec against pymavlink: encode + parse "
                         "of one agent-tick's messages, source and compiled")
    bc.add_argument("--quick", action="store_true", help="fewer repetitions (seconds)")
    bc.add_argument("--json", action="store_true", help="also print the figures as JSON")
    bz = bsub.add_parser("fuzz", help="seeded fuzzing of the vehicle, offboard link, CAN and "
                         "Zenoh inputs over their real transports, then a fuzzed lockstep fleet")
    bz.add_argument("--quick", action="store_true", help="2*10^4 MAVLink frames (seconds)")
    bz.add_argument("--seed", type=int, default=0, help="seed of every generator (default 0)")
    bz.add_argument("--count", type=int, help="MAVLink frames (default 10^6); CAN frames and "
                    "Zenoh payloads: a tenth of it, at most 10^5")
    bz.add_argument("--json", action="store_true", help="print the report as JSON")


def run(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    if a.what is None:
        parser.parse_args(["bench", "--help"])
    if a.what == "discrete":
        from fta_hil.bench.discrete import discretisation_table, format_disc, format_quant, quantiser_table

        if a.quick:
            rows = discretisation_table(periods=(1e-2, 1e-3), consensus=(None, 2.9))
        else:
            rows = discretisation_table()
        print("Example 2 (g = 1 rad/s) at a fixed period: residual = max disagreement over the "
              "last second; boundary layer width 10 g h")
        print(format_disc(rows))
        print()
        print("Command quantisers (Example 2, h = 1 ms, full scale 2 rad/s)")
        print(format_quant(quantiser_table(levels=(7,) if a.quick else (7, 15, 255))))
        return 0 if all(r.meets_target for r in rows if r.kind == "implicit") else 1
    if a.what == "fleet":
        from fta_hil.bench.fleet import run_bench_fleet

        ff = run_bench_fleet(quick=a.quick)
        if a.json:
            print(json.dumps(ff, indent=2, default=str))
        return 0
    if a.what == "faults":
        from fta_hil.bench.faults import run_bench_faults

        fa = run_bench_faults(quick=a.quick, seed=a.seed)
        if a.json:
            print(json.dumps(fa, indent=2, default=str))
        return 0
    if a.what == "soak":
        from fta_hil.bench.soak import run_bench_soak

        soak = run_bench_soak(a.minutes, agents=a.agents, workers=a.workers,
                              transport=a.transport, zenoh_mode=a.zenoh_mode, rate=a.rate,
                              interval=a.interval)
        if a.json:
            print(json.dumps(soak, indent=2, default=str))
        return 0
    if a.what == "firmware":
        from fta_hil.bench.firmware import run_bench_firmware

        figs = run_bench_firmware(quick=a.quick)
        if a.json:
            print(json.dumps(figs, indent=2))
        return 0
    if a.what == "codec":
        from fta_hil.bench.codec import run_bench_codec

        codec = run_bench_codec(quick=a.quick)
        if a.json:
            print(json.dumps(codec, indent=2))
        return 0
    if a.what == "fuzz":
        from fta_hil.fuzz.run import run_fuzz

        if a.count is not None and a.count < 10:
            raise ConfigError("--count", a.count, "an integer >= 10 (MAVLink frames)")
        rep = run_fuzz(quick=a.quick, seed=a.seed, count=a.count,
                       out=(lambda s: None) if a.json else print)
        print(json.dumps(rep.as_dict(), indent=2) if a.json else rep.format())
        return 0 if rep.ok else 1
    if a.what != "sim":
        raise ConfigError("bench", a.what, "sim | discrete | firmware | codec | fleet | faults | fuzz | soak")
    from fta_hil.bench.sim import run_bench_sim

    figures = run_bench_sim(quick=a.quick)
    if a.json:
        print(json.dumps(figures, indent=2))
    return 0

"""The ``fta-hil`` command line."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from . import __version__
from .errors import ConfigError, FtaHilError
from .graphs import parse_graph
from .protocols import Protocol
from .scenarios import SCENARIOS, Scenario, build_scenario, random_rotvecs
from .sim import ProgressBar, SimConfig

__all__ = ["build_parser", "main"]


def _positive_float(name: str) -> type:
    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} = {text!r} is not a number; "
                                             "allowed: a finite number > 0") from None
        if not math.isfinite(v) or v <= 0:
            raise argparse.ArgumentTypeError(f"{name} = {text!r}; allowed: a finite number > 0")
        return v

    conv.__name__ = name
    return conv  # type: ignore[return-value]


def _nonneg_float(name: str) -> type:
    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} = {text!r} is not a number; "
                                             "allowed: a finite number >= 0") from None
        if not math.isfinite(v) or v < 0:
            raise argparse.ArgumentTypeError(f"{name} = {text!r}; allowed: a finite number >= 0")
        return v

    conv.__name__ = name
    return conv  # type: ignore[return-value]


def _int_in(name: str, lo: int, hi: int | None = None) -> type:
    allowed = f"an integer >= {lo}" if hi is None else f"an integer in [{lo}, {hi}]"

    def conv(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} = {text!r}; allowed: {allowed}") from None
        if v < lo or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"{name} = {text!r}; allowed: {allowed}")
        return v

    conv.__name__ = name
    return conv  # type: ignore[return-value]


def _agent_list(text: str) -> list[int]:
    if text.strip() == "":
        return []
    try:
        return [int(t) for t in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--lipschitz-agents = {text!r}; allowed: comma-separated 0-based agent indices"
        ) from None


class _VersionAction(argparse.Action):
    """``fta-hil X.Y.Z (compiled: yes)``, as mypy prints it: whether the per-tick hot path
    runs as mypyc-compiled modules (see :mod:`bridge.accel`); the reason when it does not."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: object, option_string: str | None = None) -> None:
        from bridge.accel import status

        st = status()
        how = "yes" if st["compiled"] else f"no: {st['reason']}"
        print(f"fta-hil {__version__} (compiled: {how})")
        parser.exit()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fta-hil",
        description="Finite-time attitude synchronization: simulate the paper's protocols, "
        "check its theorems, benchmark the simulator.",
    )
    p.add_argument("--version", action=_VersionAction, nargs=0,
                   help="show the version and whether the hot path is compiled, and exit")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("simulate", help="simulate a named scenario or a custom fleet",
                       description="Simulate a fleet in discrete time (zero-order-hold rates, "
                       "exact SO(3) plant), check the paper's conditions and compare the measured "
                       "convergence time with the finite-time bound.")
    s.add_argument("--scenario", choices=sorted(SCENARIOS), help="a named scenario (the paper's "
                   "examples or 'random'); other options override its dt/duration/gain/seed")
    s.add_argument("--graph", help="complete|line|ring|star|random[:P] or an edge list '0-1,1-2'")
    s.add_argument("--agents", type=int, help="number of agents (custom fleet)")
    s.add_argument("--protocol", type=int, choices=(1, 2), default=1, help="1: direction-"
                   "preserving sign / Lipschitz per agent; 2: component-wise sign (default 1)")
    s.add_argument("--lipschitz-agents", type=_agent_list, default=[0],
                   help="0-based agents in I_c (protocol 1), comma-separated; '' for none "
                   "(default 0)")
    s.add_argument("--lipschitz-kind", choices=("linear", "saturated"), default="linear",
                   help="the Lipschitz agents' map: linear k u, or saturated at --limit "
                   "(default linear)")
    s.add_argument("--lipschitz-gain", type=_positive_float("--lipschitz-gain"), default=1.0,
                   help="slope of the Lipschitz map (1/s, default 1)")
    s.add_argument("--limit", type=_positive_float("--limit"), default=math.inf,
                   help="rate limit of the saturated map (rad/s)")
    s.add_argument("--gain", type=_positive_float("--gain"), help="sign gain (rad/s, default 1)")
    s.add_argument("--dt", type=_positive_float("--dt"), help="control period (s, default 1e-3)")
    s.add_argument("--duration", type=_positive_float("--duration"), help="simulated time (s)")
    s.add_argument("--seed", type=int, help="seed of random graphs and attitudes (default 0)")
    s.add_argument("--init-angle", type=_positive_float("--init-angle"), default=0.8 * math.pi,
                   help="largest initial rotation angle of a custom fleet (rad, < pi)")
    s.add_argument("--tol", type=_positive_float("--tol"), help="disagreement band (rad) for the "
                   "convergence time (default 20 * dt * max rate)")
    s.add_argument("--integrator", choices=("so3", "xdot"), default="so3",
                   help="so3: exact zero-order-hold step R <- R exp(dt hat(omega)); xdot: RK4 on "
                   "dx/dt = L_x omega (default so3)")
    s.add_argument("--engine", choices=("numpy", "numba"), default="numpy",
                   help="numpy (vectorised) or numba (fused kernels, for large fleets; compiles "
                   "on first use). Default numpy")
    s.add_argument("--out", type=Path, default=Path("runs/simulate"),
                   help="output folder (default runs/simulate)")
    s.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    s.add_argument("--json", action="store_true", help="print summary.json instead of the table")

    f = sub.add_parser("fleet", help="launch a virtual fleet: MAVLink vehicles, firmware "
                       "controllers, a Zenoh/CAN/loopback mesh",
                       description="Launch a virtual fleet (default: the paper's Example 2, 3 "
                       "agents, lockstep, implicit discretisation). Each agent is a simulated plant "
                       "speaking MAVLink 2 on loopback UDP (PX4 SITL ports: offboard 14580+i <-> "
                       "14540+i, ground station 14550) and a firmware controller behind its "
                       "offboard link; neighbour states travel over the chosen mesh. Writes "
                       "summary.json, trajectory.npz, plots and a .tlog per vehicle.")
    f.add_argument("--spec", type=Path, help="a TOML fleet spec: keys are these options' long "
                   "names with '_' for '-' (e.g. agents = 8, graph = \"ring\"); flags given on "
                   "the command line override it")
    f.add_argument("--write-spec", type=Path, help="write the worker spec (JSON) and exit: "
                   "for `fta-hil agent` processes started by hand or on other hosts")
    f.add_argument("--scenario", choices=sorted(SCENARIOS), help="default paper-global")
    f.add_argument("--graph", help="custom fleet graph (as for simulate)")
    f.add_argument("--agents", type=int, help="custom fleet size")
    f.add_argument("--lipschitz-agents", type=_agent_list, default=[0],
                   help="0-based agents on the linear law, comma-separated; the others run the "
                   "sign law (default 0)")
    f.add_argument("--gain", type=_positive_float("--gain"),
                   help="every agent's gain: sign rate in rad/s, linear slope in 1/s (default 1)")
    f.add_argument("--seed", type=int, help="seed of random graphs and attitudes (default 0)")
    f.add_argument("--init-angle", type=_positive_float("--init-angle"), default=0.8 * math.pi,
                   help="largest initial rotation angle of a custom fleet (rad, < pi)")
    f.add_argument("--transport", choices=("loopback", "zenoh", "can"), default="loopback",
                   help="the neighbour mesh: in-process loopback, Zenoh over tcp/127.0.0.1, or "
                   "python-can's virtual bus (default loopback)")
    f.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep: time advances when every controller answered (deterministic, "
                   "equals the reference bit for bit); realtime: wall-clock loops at --rate, "
                   "deadline misses, jitter and latency measured")
    f.add_argument("--rate", type=_positive_float("--rate"), default=100.0,
                   help="control rate, Hz (lockstep: at most 1000)")
    f.add_argument("--duration", type=_positive_float("--duration"), help="simulated s (default 4)")
    f.add_argument("--speed-factor", type=_nonneg_float("--speed-factor"), default=0.0,
                   help="lockstep pacing: simulated seconds per wall second (1 = real time, for "
                   "ground stations; 0 = as fast as possible, the default)")
    f.add_argument("--idle", choices=("sleep", "spin"), default="sleep",
                   help="real time: between ticks each worker sleeps (the default) or spins "
                   "(a whole core per worker: see docs/fleet.md)")
    f.add_argument("--workers", type=_int_in("--workers", 1), default=1,
                   help="worker processes (zenoh for > 1; default 1)")
    f.add_argument("--zenoh-mode", choices=("peer", "router"), default="peer",
                   help="peer: workers connect to the workers of their neighbours; router: "
                   "one router session in the launcher (default peer)")
    f.add_argument("--discretisation", choices=("plain", "boundary", "implicit"),
                   default="implicit", help="of the sign law in the firmware (default implicit)")
    f.add_argument("--gcs-port", type=_int_in("--gcs-port", 1024, 65535), default=14550,
                   help="ground-station UDP port on 127.0.0.1 (default 14550)")
    f.add_argument("--port-offset", type=int, default=0,
                   help="added to every vehicle port base (run two fleets side by side)")
    f.add_argument("--fault-drop", type=float, default=0.0, metavar="P",
                   help="real time: lose each mesh state message on each edge with probability P")
    f.add_argument("--fault-delay", type=float, default=0.0, metavar="S",
                   help="real time: deliver mesh state messages S seconds late")
    f.add_argument("--fault-kill", action="append", default=None, metavar="K@T[:T2]",
                   help="real time, zenoh: SIGKILL agent K's process at T s, restart it at T2 s "
                   "(repeatable)")
    f.add_argument("--fault-seed", type=int, default=0,
                   help="seed of the message-loss draws (default 0)")
    f.add_argument("--signing-key", type=Path, metavar="FILE",
                   help="MAVLink 2 signing: every vehicle and offboard link signs what it sends "
                   "and vehicles refuse unsigned, badly signed and replayed frames. FILE holds "
                   "the 32-byte key: 32 raw bytes or 64 hex characters (a MAVProxy or "
                   "QGroundControl passphrase's key is its SHA-256; see docs/ground-station.md)")
    f.add_argument("--no-tlog", action="store_true", help="do not record a .tlog per vehicle")
    f.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    f.add_argument("--out", type=Path, default=Path("runs/fleet"),
                   help="output folder (default runs/fleet)")
    f.add_argument("--json", action="store_true", help="print summary.json instead of the table")

    ag = sub.add_parser("agent", help="run agents of a fleet spec in this process (joins the "
                        "others through a Zenoh router)",
                        description="Run agents A..B of a spec written by `fta-hil fleet "
                        "--write-spec`, connecting to a Zenoh router, so one fleet can span "
                        "processes and hosts. Lockstep: it waits for its neighbours at every tick.")
    ag.add_argument("--spec", type=Path, required=True,
                    help="the worker spec (JSON) written by `fta-hil fleet --write-spec`")
    ag.add_argument("--agents", required=True, help="A or A-B (0-based, inclusive)")
    ag.add_argument("--router", required=True, help="tcp/127.0.0.1:PORT of the Zenoh router")
    ag.add_argument("--out", type=Path, default=Path("runs/agent"),
                    help="output folder: agentsA-B.npz and tlog/ (default runs/agent)")
    ag.add_argument("--signing-key", type=Path, metavar="FILE",
                    help="MAVLink 2 signing key file (as for fleet; overrides the spec's)")

    ro = sub.add_parser("router", help="run a Zenoh router for fleets spanning processes",
                        description="A Zenoh router (a Python session in router mode; "
                        "multicast scouting off) until Ctrl-C.")
    ro.add_argument("--listen", default="tcp/127.0.0.1:7447",
                    help="endpoint tcp/127.0.0.1:PORT or tcp/[::1]:PORT (loopback only; "
                    "default tcp/127.0.0.1:7447)")
    ro.add_argument("--lease-ms", type=_int_in("--lease-ms", 1), default=500,
                    help="Zenoh session lease, ms: a peer silent this long is dropped (default 500)")

    pp = sub.add_parser("params", help="the firmware parameter table (name, type, default, "
                        "range, unit, description)",
                        description="Print the firmware parameter table (firmware_model/params.py), "
                        "the parameters every vehicle serves over the MAVLink PARAM protocol.")
    pp.add_argument("--markdown", action="store_true", help="as the Markdown of docs/parameters.md")

    c = sub.add_parser("check", help="check a theorem against random trials",
                       description="Check the paper's results against random trials.")
    csub = c.add_subparsers(dest="what", metavar="WHAT")
    ct = csub.add_parser("theorem", help="Theorem 1 on random graphs, sizes, gains, attitudes",
                         description="Simulate random configurations that satisfy Theorem 1 (i) "
                         "or (ii) and count how many reach consensus within the bound; exits 1 "
                         "if any does not.")
    ct.add_argument("--trials", type=int, default=1000, help="random configurations (default 1000)")
    ct.add_argument("--seed", type=int, default=0, help="seed of the trials (default 0)")
    ct.add_argument("--max-agents", type=int, default=10,
                    help="largest fleet drawn, >= 2 (default 10)")
    ct.add_argument("--dt", type=_positive_float("--dt"), default=1e-3,
                    help="control period, s (default 1e-3)")
    ct.add_argument("--engine", choices=("numpy", "numba"), default="numba",
                    help="simulator engine (default numba)")
    ct.add_argument("--json", action="store_true", help="print the result as JSON")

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
    bso.add_argument("--minutes", type=_positive_float("--minutes"), required=True,
                     help="how long the fleet runs (wall minutes)")
    bso.add_argument("--agents", type=int, default=32, help="fleet size, a ring (default 32)")
    bso.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    bso.add_argument("--transport", choices=("zenoh", "loopback", "can"), default="zenoh",
                     help="the neighbour mesh (default zenoh)")
    bso.add_argument("--zenoh-mode", choices=("peer", "router"), default="peer",
                     help="Zenoh peers or one router (default peer)")
    bso.add_argument("--rate", type=_positive_float("--rate"), default=100.0, help="Hz")
    bso.add_argument("--interval", type=_positive_float("--interval"),
                     help="report interval, s (default 10, or a twelfth of shorter runs)")
    bso.add_argument("--json", action="store_true", help="also print every figure as JSON")
    bf = bsub.add_parser("firmware", help="controller step cost on CPython and MicroPython, "
                         "allocations per tick")
    bf.add_argument("--quick", action="store_true", help="fewer repetitions (seconds)")
    bf.add_argument("--json", action="store_true", help="also print the figures as JSON")
    bz = bsub.add_parser("fuzz", help="seeded fuzzing of the vehicle, offboard link, CAN and "
                         "Zenoh inputs over their real transports, then a fuzzed lockstep fleet")
    bz.add_argument("--quick", action="store_true", help="2*10^4 MAVLink frames (seconds)")
    bz.add_argument("--seed", type=int, default=0, help="seed of every generator (default 0)")
    bz.add_argument("--count", type=int, help="MAVLink frames (default 10^6); CAN frames and "
                    "Zenoh payloads: a tenth of it, at most 10^5")
    bz.add_argument("--json", action="store_true", help="print the report as JSON")
    return p


def _scenario_from_args(a: argparse.Namespace) -> tuple[Scenario, SimConfig]:
    dt = a.dt if a.dt is not None else 1e-3
    gain = a.gain if a.gain is not None else 1.0
    seed = a.seed if a.seed is not None else 0
    if a.scenario:
        if a.graph or a.agents is not None:
            raise ConfigError("--graph/--agents", a.graph or a.agents,
                              "not together with --scenario (a scenario fixes its fleet)")
        sc = build_scenario(a.scenario, dt=dt, gain=gain, seed=seed)
        duration = a.duration if a.duration is not None else sc.duration
    else:
        if not a.graph:
            raise ConfigError("--scenario/--graph", None, "one of them")
        g = parse_graph(a.graph, a.agents, seed=seed)
        if a.agents is not None and a.agents != g.n:
            raise ConfigError("--agents", a.agents, f"{g.n} (the edge list's node count)")
        if not a.init_angle < math.pi:
            raise ConfigError("--init-angle", a.init_angle, "0 < angle < pi rad")
        if a.protocol == 1:
            proto = Protocol.protocol1(
                g.n, lipschitz_agents=a.lipschitz_agents, gain=gain,
                lipschitz_kind=a.lipschitz_kind, lipschitz_gain=a.lipschitz_gain, limit=a.limit,
            )
        else:
            proto = Protocol.protocol2(g.n, gain=gain)
        x0 = random_rotvecs(g.n, a.init_angle, np.random.default_rng(seed))
        duration = a.duration if a.duration is not None else 10.0
        sc = Scenario("custom", f"{g.kind} graph of {g.n}, seed {seed}", g, proto, x0, dt,
                      duration, "finite-time")
    cfg = SimConfig(dt=dt, duration=duration, integrator=a.integrator, tol=a.tol, engine=a.engine)
    return sc, cfg


def _cmd_simulate(a: argparse.Namespace) -> int:
    from .runner import format_table, run_scenario, write_outputs

    sc, cfg = _scenario_from_args(a)
    run = run_scenario(sc, cfg, progress=ProgressBar("simulate"))
    paths = write_outputs(run, a.out, plots=not a.no_plots)
    if a.json:
        print(json.dumps(json.loads(paths[0].read_text()), indent=2))
    else:
        print(format_table(run))
        print(f"wrote {', '.join(p.name for p in paths)} to {a.out}")
    return 0


_FLEET_KEYS = {
    "scenario", "graph", "agents", "lipschitz_agents", "gain", "seed", "init_angle", "transport",
    "mode", "rate", "duration", "speed_factor", "idle", "workers", "discretisation", "gcs_port",
    "port_offset", "no_tlog", "no_plots", "out", "zenoh_mode", "signing_key",
}


def load_fleet_toml(path: Path, parser: argparse.ArgumentParser | None = None) -> dict[str, object]:
    """A TOML fleet spec as option values; unknown keys are refused by name, and (given the
    ``fleet`` sub-parser) each value is checked as its command-line option would be."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef,import-not-found,unused-ignore]
    try:
        data = tomllib.loads(path.read_text())
    except OSError as e:
        raise ConfigError("--spec", str(path), "a readable TOML file", e.strerror or "") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError("--spec", str(path), "valid TOML", str(e)) from None
    data = data.get("fleet", data)
    if not isinstance(data, dict):
        raise ConfigError("--spec [fleet]", data, "a table of options")
    out: dict[str, object] = {}
    for k, v in data.items():
        key = k.replace("-", "_")
        if key not in _FLEET_KEYS:
            raise ConfigError(f"--spec key {k!r}", v, ", ".join(sorted(_FLEET_KEYS)))
        if key in ("out", "signing_key"):  # relative paths: to the working directory
            v = Path(str(v))
        if key == "lipschitz_agents" and isinstance(v, list):
            if not all(isinstance(t, int) and not isinstance(t, bool) for t in v):
                raise ConfigError(f"--spec key {k!r}", v, "a list of 0-based agent indices")
            v = [int(t) for t in v]
        if parser is not None:
            v = _check_toml_value(parser, k, key, v)
        out[key] = v
    return out


def _check_toml_value(parser: argparse.ArgumentParser, k: str, key: str, v: object) -> object:
    """``v`` for option ``key`` converted and checked as the command line would (its type,
    choices and range); a bad value is one :class:`ConfigError` naming the key."""
    act = next(a for a in parser._actions if a.dest == key)
    field = f"--spec key {k!r}"
    if act.nargs == 0:  # a flag such as --no-tlog
        if not isinstance(v, bool):
            raise ConfigError(field, v, "true or false")
        return v
    if isinstance(v, bool) or (isinstance(v, (dict, list)) and key != "lipschitz_agents"):
        raise ConfigError(field, v, f"what --{key.replace('_', '-')} takes (not true/false, "
                          "not a list or table)")
    if act.choices is not None:
        if v not in act.choices:
            raise ConfigError(field, v, " | ".join(map(str, act.choices)))
        return v
    conv = act.type
    if key == "lipschitz_agents" or isinstance(v, Path) or conv is None or conv is Path:
        if conv is None and not isinstance(v, str):
            raise ConfigError(field, v, "a string")
        return v
    if conv is int and not isinstance(v, int):
        raise ConfigError(field, v, "an integer")
    try:
        return conv(str(v))  # type: ignore[operator]
    except (argparse.ArgumentTypeError, ValueError) as e:
        raise ConfigError(field, v, str(e).split("allowed: ")[-1]) from None


def _cmd_fleet(a: argparse.Namespace) -> int:
    from .fleet import PortPlan, spec_from_scenario
    from .fleet_run import run_fleet
    from .protocols import Discretisation

    if a.rate > 1000.0:
        raise ConfigError("--rate", a.rate, "<= 1000 Hz in lockstep (ticks travel as time_boot_ms)")
    dt = 1.0 / a.rate
    if a.graph is None and a.scenario is None:
        a.scenario = "paper-global"
    ns = argparse.Namespace(**vars(a))
    ns.dt, ns.tol, ns.integrator, ns.engine, ns.protocol = dt, None, "so3", "numpy", 1
    ns.lipschitz_kind, ns.lipschitz_gain, ns.limit = "linear", 1.0, math.inf
    sc, _ = _scenario_from_args(ns)
    proto = sc.protocol.with_discretisation(Discretisation(a.discretisation))
    ports = PortPlan.for_fleet(sc.graph.n, offset=a.port_offset, gcs_port=a.gcs_port)
    duration = a.duration if a.duration is not None else 4.0
    key_file = _signing_key_file(a.signing_key)
    from .faults import Faults, Kill

    faults = Faults(a.fault_drop, a.fault_delay, a.fault_seed,
                    tuple(Kill.parse(k) for k in (a.fault_kill or [])))
    faults.check(n=sc.graph.n, duration=duration, mode=a.mode, transport=a.transport)
    spec = spec_from_scenario(sc, duration=duration, dt=dt, transport=a.transport, ports=ports,
                              protocol=proto, tlog=not a.no_tlog, speed_factor=a.speed_factor,
                              idle=a.idle,
                              mode=a.mode, faults=faults.to_dict() if faults.active else None,
                              signing_key_file=key_file)
    if a.write_spec is not None:
        a.write_spec.parent.mkdir(parents=True, exist_ok=True)
        a.write_spec.write_text(spec.to_json())
        print(f"wrote the spec of {spec.n} agents to {a.write_spec}")
        return 0
    res = run_fleet(spec, a.out, workers=a.workers, zenoh_mode=a.zenoh_mode)
    s = res.summary
    if not a.no_plots:
        from .plots import write_fleet_plots

        write_fleet_plots(res, a.out)
    if a.json:
        print(json.dumps(s, indent=2))
    else:
        T = s["convergence_time"]
        rows = [
            ("fleet", f"{spec.n} agents, {sc.graph.describe()}"),
            ("transport", f"{spec.transport}, {a.workers} worker(s), {spec.mode}, "
                          f"{a.rate:g} Hz, {a.discretisation}"),
            ("theorem", s["theory"]["summary"]),
            ("measured T", "not within tol" if T is None else f"{T:.4g} s (tol {s['tol']:.3g} rad)"),
            ("final disagreement", f"{s['final_disagreement']:.3e} rad"),
            ("equals reference", "not compared" if s["max_abs_diff_to_reference"] is None else
             f"{s['equal_to_reference']} (max |diff| {s['max_abs_diff_to_reference']:.3g})"),
            ("throughput", f"{s['agent_ticks_per_s']:.0f} agent-ticks/s (wall {s['wall_time_s']:.2f} s)"),
        ]
        sg = s["signing"]
        if sg["enabled"]:
            rej = sg["rejected_total"]
            rows.append(("signing", f"on; refused: {rej['unsigned_rejected']} unsigned, "
                                    f"{rej['bad_signature']} bad signature, {rej['replayed']} replayed"))
        rt = s.get("realtime")
        if rt:
            d = s["max_abs_diff_to_reference"]
            rows[5] = ("vs lockstep reference", "not compared" if d is None else f"max |q - q_ref| {d:.3g}")
            miss = f"{rt['deadline_misses']} ({100 * rt['miss_fraction']:.2f} %)"
            if rt.get("skipped_ticks"):
                miss += f", of which {rt['skipped_ticks']} skipped after stalls"
            rows.append(("deadline misses", miss))
            jit = f"{rt['jitter_p50_s'] * 1e3:.3f} / {rt['jitter_p99_s'] * 1e3:.3f} ms"
            rows.append(("jitter p50/p99", jit))
            rows.append(("att->cmd latency p50/p99",
                         f"{rt['latency_p50_s'] * 1e3:.3f} / {rt['latency_p99_s'] * 1e3:.3f} ms"))
        fr = s.get("faults")
        if fr:
            rows[5] = ("faults", f"drop {fr['drop']:g}, delay {fr['delay_s'] * 1e3:g} ms: "
                                 f"{fr['mesh_dropped']} states lost, {fr['mesh_delayed']} delayed")
            for kr in fr["kills"]:
                noticed = kr["max_noticed_after_periods"]
                txt = (f"killed at {kr['killed_s']:.3f} s; neighbours {kr['neighbours']} noticed "
                       + ("(not all)" if not kr["all_noticed"] or noticed is None
                          else f"within {noticed:.2f} periods"))
                if kr.get("restart") is not None:
                    txt += f"; restarted at {kr['restart']:g} s, rejoined: {kr.get('rejoined')}"
                if not kr["remaining_graph_connected"]:
                    txt += f"; remaining graph DISCONNECTED: {kr['remaining_components']}"
                rows.append((f"agent {kr['agent']}", txt))
        w = max(len(k) for k, _ in rows)
        print("\n".join(f"{k:<{w}}  {v}" for k, v in rows))
        print(f"wrote summary.json, trajectory.npz{'' if a.no_tlog else ', tlog/'} to {a.out}")
    return 0 if s["equal_to_reference"] or a.mode == "realtime" else 1


def _signing_key_file(path: Path | None) -> str | None:
    """``--signing-key FILE`` checked now (a bad file is one clear error naming it, its size and
    what is allowed), as the absolute path the workers read."""
    if path is None:
        return None
    from bridge.signing import SigningKeyError, load_key_file

    try:
        load_key_file(path)
    except SigningKeyError as e:
        raise ConfigError("--signing-key", str(path), e.allowed, e.problem) from None
    return str(path.resolve())


def _cmd_agent(a: argparse.Namespace) -> int:
    from .fleet import FleetSpec
    from .worker import main as worker_main

    key_file = _signing_key_file(a.signing_key)  # checked first: a bad key is named at once
    try:
        spec = FleetSpec.from_json(a.spec.read_text())
    except OSError as e:
        raise ConfigError("--spec", str(a.spec), "a readable spec file (fta-hil fleet --write-spec)",
                          e.strerror or "") from None
    except (ValueError, KeyError, TypeError) as e:
        raise ConfigError("--spec", str(a.spec), "a JSON spec written by fta-hil fleet --write-spec",
                          f"{type(e).__name__}: {e}") from None
    lo, _, hi = a.agents.partition("-")
    try:
        ids = (int(lo), int(hi or lo))
    except ValueError:
        raise ConfigError("--agents", a.agents, "A or A-B (0-based agent indices)") from None
    if not 0 <= ids[0] <= ids[1] < spec.n:
        raise ConfigError("--agents", a.agents, f"A or A-B with 0 <= A <= B <= {spec.n - 1} "
                          f"(the spec has {spec.n} agents)")
    _check_router_endpoint(a.router, "--router")
    a.out.mkdir(parents=True, exist_ok=True)
    return worker_main(["--spec", str(a.spec), "--agents", f"{ids[0]}-{ids[1]}",
                        "--result", str(a.out / f"agents{ids[0]}-{ids[1]}.npz"),
                        "--tlog-dir", str(a.out / "tlog"), "--zenoh-router", a.router,
                        *(["--signing-key", key_file] if key_file else [])])


def _check_router_endpoint(endpoint: str, field: str) -> None:
    """Refuse anything but a loopback ``tcp/127.0.0.1:PORT`` (or ``tcp/[::1]:PORT``) at once."""
    from bridge.mesh.zenoh_bus import check_endpoint

    try:
        check_endpoint(endpoint, field)
    except ValueError as e:
        raise FtaHilError(str(e)) from None


def _cmd_router(a: argparse.Namespace) -> int:
    from bridge.mesh.zenoh_bus import main as router_main

    _check_router_endpoint(a.listen, "--listen")
    return router_main(["router", "--listen", a.listen, "--lease-ms", str(a.lease_ms)])


def params_markdown() -> str:
    """docs/parameters.md, generated from ``firmware_model.params.PARAMS``."""
    from firmware_model.params import PARAMS

    lines = [
        "# Firmware parameters",
        "",
        "Generated by `fta-hil params --markdown` from `firmware_model/params.py` (the one table",
        "that validates values, serves the MAVLink PARAM protocol and feeds this page).",
        "Types: `i` integer (sent as MAV_PARAM_TYPE_INT32), `f` float (MAV_PARAM_TYPE_REAL32).",
        "",
        "| name | type | default | min | max | unit | description |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, typ, default, lo, hi, unit, desc in PARAMS:
        lines.append(f"| `{name}` | {typ} | {default} | {lo} | {hi} | {unit} | {desc} |")
    return "\n".join(lines) + "\n"


def _cmd_params(a: argparse.Namespace) -> int:
    from firmware_model.params import PARAMS

    if a.markdown:
        print(params_markdown(), end="")
        return 0
    w = max(len(p[0]) for p in PARAMS)
    for name, typ, default, lo, hi, unit, desc in PARAMS:
        print(f"{name:<{w}}  {typ}  default {default!s:<8} [{lo}, {hi}] {unit:<6} {desc}")
    return 0


def _cmd_check(a: argparse.Namespace) -> int:
    if a.what != "theorem":
        raise ConfigError("check", a.what, "theorem")
    if a.trials < 1:
        raise ConfigError("--trials", a.trials, "an integer >= 1")
    if a.max_agents < 2:
        raise ConfigError("--max-agents", a.max_agents, "an integer >= 2")
    from .check import check_theorem

    res = check_theorem(a.trials, seed=a.seed, max_agents=a.max_agents, dt=a.dt, engine=a.engine,
                        progress=ProgressBar("check theorem"))
    if a.json:
        print(json.dumps({"trials": res.trials, "within_bound": res.converged_within_bound,
                          "fraction": res.fraction, "T_over_bound": res.quantiles(),
                          "failures": res.failures}, indent=2))
    else:
        print(res.format())
    return 0 if res.converged_within_bound == res.trials else 1


def _cmd_bench(a: argparse.Namespace) -> int:
    if a.what == "discrete":
        from .discrete import discretisation_table, format_disc, format_quant, quantiser_table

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
        from .bench_fleet import run_bench_fleet

        ff = run_bench_fleet(quick=a.quick)
        if a.json:
            print(json.dumps(ff, indent=2, default=str))
        return 0
    if a.what == "faults":
        from .bench_faults import run_bench_faults

        fa = run_bench_faults(quick=a.quick, seed=a.seed)
        if a.json:
            print(json.dumps(fa, indent=2, default=str))
        return 0
    if a.what == "soak":
        from .bench_soak import run_bench_soak

        soak = run_bench_soak(a.minutes, agents=a.agents, workers=a.workers,
                              transport=a.transport, zenoh_mode=a.zenoh_mode, rate=a.rate,
                              interval=a.interval)
        if a.json:
            print(json.dumps(soak, indent=2, default=str))
        return 0
    if a.what == "firmware":
        from .bench_firmware import run_bench_firmware

        figs = run_bench_firmware(quick=a.quick)
        if a.json:
            print(json.dumps(figs, indent=2))
        return 0
    if a.what == "fuzz":
        from .fuzz import run_fuzz

        if a.count is not None and a.count < 10:
            raise ConfigError("--count", a.count, "an integer >= 10 (MAVLink frames)")
        rep = run_fuzz(quick=a.quick, seed=a.seed, count=a.count,
                       out=(lambda s: None) if a.json else print)
        print(json.dumps(rep.as_dict(), indent=2) if a.json else rep.format())
        return 0 if rep.ok else 1
    if a.what != "sim":
        raise ConfigError("bench", a.what, "sim | discrete | firmware | fleet | faults | fuzz | soak")
    from .bench import run_bench_sim

    figures = run_bench_sim(quick=a.quick)
    if a.json:
        print(json.dumps(figures, indent=2))
    return 0


def _subparser(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    for act in parser._actions:
        if isinstance(act, argparse._SubParsersAction):
            sp = act.choices[name]
            assert isinstance(sp, argparse.ArgumentParser)
            return sp
    raise KeyError(name)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    a = parser.parse_args(argv)
    try:
        if a.command == "simulate":
            return _cmd_simulate(a)
        if a.command == "fleet":
            if a.spec is not None:
                fp = _subparser(parser, "fleet")
                fp.set_defaults(**load_fleet_toml(a.spec, fp))
                a = parser.parse_args(argv)
            return _cmd_fleet(a)
        if a.command == "agent":
            return _cmd_agent(a)
        if a.command == "router":
            return _cmd_router(a)
        if a.command == "params":
            return _cmd_params(a)
        if a.command == "check":
            if a.what is None:
                parser.parse_args(["check", "--help"])
            return _cmd_check(a)
        if a.command == "bench":
            if a.what is None:
                parser.parse_args(["bench", "--help"])
            return _cmd_bench(a)
        parser.print_help()
        return 2
    except FtaHilError as e:
        print(f"fta-hil: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fta-hil: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `fta-hil params | head`
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())

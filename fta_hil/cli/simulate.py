"""`fta-hil simulate`: the vectorised simulator on a named scenario or a custom fleet."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from fta_hil.cli.args import agent_list, positive_float
from fta_hil.core.graphs import parse_graph
from fta_hil.core.protocols import LIPSCHITZ_KINDS, Protocol
from fta_hil.core.scenarios import SCENARIOS, Scenario, build_scenario, random_rotvecs
from fta_hil.errors import ConfigError
from fta_hil.progress import Progress
from fta_hil.sim.engine import SimConfig

__all__ = ["add_parser", "run", "scenario_from_args"]


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """The command's options."""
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
    s.add_argument("--lipschitz-agents", type=agent_list, default=[0],
                   help="0-based agents in I_c (protocol 1), comma-separated; '' for none "
                   "(default 0)")
    s.add_argument("--lipschitz-kind", choices=LIPSCHITZ_KINDS, default="linear",
                   help="the Lipschitz agents' map: linear k u, or saturated at --limit "
                   "(default linear)")
    s.add_argument("--lipschitz-gain", type=positive_float("--lipschitz-gain"), default=1.0,
                   help="slope of the Lipschitz map (1/s, default 1)")
    s.add_argument("--limit", type=positive_float("--limit"), default=math.inf,
                   help="rate limit of the saturated map (rad/s)")
    s.add_argument("--gain", type=positive_float("--gain"), help="sign gain (rad/s, default 1)")
    s.add_argument("--dt", type=positive_float("--dt"), help="control period (s, default 1e-3)")
    s.add_argument("--duration", type=positive_float("--duration"), help="simulated time (s)")
    s.add_argument("--seed", type=int, help="seed of random graphs and attitudes (default 0)")
    s.add_argument("--init-angle", type=positive_float("--init-angle"), default=0.8 * math.pi,
                   help="largest initial rotation angle of a custom fleet (rad, < pi)")
    s.add_argument("--tol", type=positive_float("--tol"), help="disagreement band (rad) for the "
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
    s.add_argument("--no-mcap", action="store_true", help="do not write run.mcap (the run for "
                   "Foxglove: docs/live.md)")
    s.add_argument("--view-rate", type=positive_float("--view-rate"), default=30.0,
                   help="frames per simulated second of run.mcap (default 30)")
    s.add_argument("--json", action="store_true", help="print summary.json instead of the table")


def scenario_from_args(a: argparse.Namespace) -> tuple[Scenario, SimConfig]:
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


def run(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from fta_hil.sim.run import format_table, run_scenario, write_outputs
    from fta_hil.view.plan import DEFAULT_MCAP, check_mcap_path, check_rate

    sc, cfg = scenario_from_args(a)
    rate = None if a.no_mcap else check_rate(a.view_rate)
    if rate is not None:
        check_mcap_path(a.out / DEFAULT_MCAP, "--out")
    with Progress("simulate", cfg.steps, unit="steps") as bar:
        run = run_scenario(sc, cfg, progress=bar)
    paths = write_outputs(run, a.out, plots=not a.no_plots, mcap_rate=rate)
    if a.json:
        print(json.dumps(json.loads(paths[0].read_text()), indent=2))
    else:
        print(format_table(run))
        print(f"wrote {', '.join(p.name for p in paths)} to {a.out}")
    return 0

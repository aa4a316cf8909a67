"""`fta-hil check theorem`: the paper's results against random trials."""

from __future__ import annotations

import argparse
import json

from fta_hil.cli.args import positive_float
from fta_hil.errors import ConfigError
from fta_hil.progress import Progress

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """The command's options."""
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
    ct.add_argument("--dt", type=positive_float("--dt"), default=1e-3,
                    help="control period, s (default 1e-3)")
    ct.add_argument("--engine", choices=("numpy", "numba"), default="numba",
                    help="simulator engine (default numba)")
    ct.add_argument("--json", action="store_true", help="print the result as JSON")


def run(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    if a.what is None:
        parser.parse_args(["check", "--help"])
    if a.what != "theorem":
        raise ConfigError("check", a.what, "theorem")
    if a.trials < 1:
        raise ConfigError("--trials", a.trials, "an integer >= 1")
    if a.max_agents < 2:
        raise ConfigError("--max-agents", a.max_agents, "an integer >= 2")
    from fta_hil.bench.theorem import check_theorem

    with Progress("check theorem", float(a.trials), unit="trials") as bar:
        res = check_theorem(a.trials, seed=a.seed, max_agents=a.max_agents, dt=a.dt,
                            engine=a.engine, progress=bar)
    if a.json:
        print(json.dumps({"trials": res.trials, "within_bound": res.converged_within_bound,
                          "fraction": res.fraction, "T_over_bound": res.quantiles(),
                          "failures": res.failures}, indent=2))
    else:
        print(res.format())
    return 0 if res.converged_within_bound == res.trials else 1

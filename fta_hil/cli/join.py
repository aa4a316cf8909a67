"""`fta-hil join`: merge the parts of a distributed run (the `agentsA-B.npz` of `fta-hil agent`
processes, possibly from several hosts' folders) into one result, as `fta-hil fleet` writes it."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from fta_hil.fleet.spec import FleetSpec

__all__ = ["add_parser", "run", "run_rows"]


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """The command's options."""
    j = sub.add_parser("join", help="merge the parts of `fta-hil agent` processes into one "
                       "fleet result (summary, trajectory, plots, reference comparison)",
                       description="Merge the agentsA-B.npz parts that `fta-hil agent` "
                       "processes wrote (folders or files, from one host or several) into "
                       "summary.json, trajectory.npz and plots, compared with the in-process "
                       "reference, and print the table `fta-hil fleet` prints. Parts of "
                       "different specs, agents missing or covered twice, and parts that "
                       "stopped early are refused by name.")
    j.add_argument("parts", nargs="+", type=Path, metavar="RUN_DIR_OR_PART",
                   help="a folder of parts (fta-hil agent --out) or a part file")
    j.add_argument("--out", type=Path,
                   help="output folder (default: the first RUN_DIR, or the first part's folder)")
    j.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    j.add_argument("--json", action="store_true", help="print summary.json instead of the table")


def run(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from fta_hil.fleet.parts import join_parts

    first = a.parts[0]
    out = a.out if a.out is not None else (first if first.is_dir() else first.parent)
    res = join_parts(a.parts, out)
    s, spec = res.summary, res.spec
    if not a.no_plots:
        from fta_hil.plots import write_fleet_plots

        write_fleet_plots(res, out)
    if a.json:
        print(json.dumps(s, indent=2))
    else:
        rows = run_rows(s, spec)
        w = max(len(k) for k, _ in rows)
        print("\n".join(f"{k:<{w}}  {v}" for k, v in rows))
        print(f"joined {len(s['parts'])} part(s); wrote summary.json, trajectory.npz to {out}")
    return 0 if s["equal_to_reference"] or spec.mode == "realtime" else 1


def run_rows(s: dict[str, Any], spec: FleetSpec) -> list[tuple[str, str]]:
    """The table ``fta-hil fleet`` and ``fta-hil join`` print, from a run's ``summary.json``
    and ``spec.json`` alone (``fta-hil report`` shows the same rows): the fleet's result rows
    and, for parts started by hand in real time, their clocks against the proposer's."""
    from fta_hil.cli.fleet import result_rows, spec_discretisation

    rows = result_rows(s, spec, graph=spec.describe_graph(), workers=s["workers"],
                       rate=1.0 / spec.dt, discretisation=spec_discretisation(spec))
    clocks = s.get("clocks") or []
    if clocks:
        worst = max(clocks, key=lambda c: abs(c["clock_offset_s"]))
        rts = [c["round_trip_s"] for c in clocks if c["round_trip_s"] is not None]
        late = [c["agent"] for c in clocks if c["late"]]
        rows.append(("clocks", f"largest offset {worst['clock_offset_s'] * 1e3:+.3f} ms "
                     f"(agent {worst['agent']}) against the proposer's"
                     + (f", round trip up to {max(rts) * 1e3:.3f} ms" if rts else "")
                     + (f"; late: agents {late}" if late else "")))
    return rows

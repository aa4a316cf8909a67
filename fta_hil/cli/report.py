"""`fta-hil report RUN_DIR`: one self-contained HTML page of a run (``fta_hil.report``)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from fta_hil.report import FLEET_PLOTS, Page

__all__ = ["add_parser", "fleet_page", "run"]


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """The command's options."""
    r = sub.add_parser("report", help="one self-contained HTML page of a run: its table, "
                       "verdict and plots, readable offline",
                       description="Write one HTML page of the run in RUN_DIR (a folder of "
                       "fta-hil simulate, fleet or join): the table the command printed, the "
                       "theorem's verdict and bound, every plot and, for a real-time fleet, the "
                       "latency and jitter histograms. The page holds everything itself (plots "
                       "as data URIs, inline CSS, no script, nothing fetched): open it offline "
                       "or mail it. Plots the folder lacks (--no-plots) are drawn from its "
                       "trajectory.npz and timing.npz.")
    r.add_argument("run_dir", type=Path, metavar="RUN_DIR",
                   help="the run's folder (e.g. runs/simulate, runs/fleet, the folder of a join)")
    r.add_argument("-o", "--out", type=Path, metavar="FILE",
                   help="the HTML file to write (default RUN_DIR/report.html)")


def fleet_page(run_dir: Path, kind: str) -> Page:
    """The page of an ``fta-hil fleet`` or ``fta-hil join`` folder: the table those commands
    print (:func:`fta_hil.cli.join.run_rows`), the verdict with the bound for the run, and
    the fleet's plots (real time: the latency and jitter histograms)."""
    from fta_hil.cli.join import run_rows
    from fta_hil.fleet.parts import read_run
    from fta_hil.plots import write_fleet_plots
    from fta_hil.report import figures_of, verdict_rows

    res = read_run(run_dir)
    s, spec = res.summary, res.spec
    wanted = [n for n in FLEET_PLOTS if spec.mode == "realtime"
              or n not in ("fleet_latency.png", "fleet_jitter.png")]
    if not res.omega.size:
        wanted.remove("fleet_rates.png")

    def draw(tmp: Path) -> list[Path]:
        return list(write_fleet_plots(res, tmp))

    if s.get("failed"):
        rows = _failed_rows(s)
        verdict = [("run", "FAILED"), ("error", str(s.get("error", "")).splitlines()[0]
                                       if s.get("error") else "-")]
    else:
        rows = run_rows(s, spec)
        verdict = verdict_rows(s, s["theorem"]["run_bound"])
    figs, notes = figures_of(run_dir, FLEET_PLOTS, [] if s.get("failed") else wanted, draw)
    title = (f"{kind}, {spec.n} agents, {spec.transport}, {spec.mode}, {1.0 / spec.dt:g} Hz")
    return Page(title, kind, run_dir, rows, verdict, figs, s, notes,
                table_title="What the failed run's summary kept (it printed its error, no "
                "table)" if s.get("failed") else "")


def _failed_rows(s: dict[str, Any]) -> list[tuple[str, str]]:
    """A failed fleet printed its error, not a table: the page says what the summary kept."""
    rows = [("failed", str(s.get("error", "")).strip() or "-"),
            ("ticks done", f"{s.get('ticks_done', 0)} of {s.get('steps', '?')}")]
    if s.get("max_abs_diff_to_reference") is not None:
        rows.append(("equals reference", f"{s['equal_to_reference']} (max |diff| "
                                         f"{s['max_abs_diff_to_reference']:.3g}; the ticks done)"))
    return rows


def run(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from fta_hil.report import check_out, read_summary, run_kind, simulate_page, write_page

    run_dir: Path = a.run_dir
    out = check_out(a.out if a.out is not None else run_dir / "report.html")
    s = read_summary(run_dir)
    kind = run_kind(run_dir, s)
    page = simulate_page(run_dir, s) if kind == "simulate" else fleet_page(run_dir, kind)
    write_page(page, out)
    drawn = sum(not f.from_folder for f in page.figures)
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KiB): the {kind} table "
          f"({len(page.rows)} rows), {len(page.figures)} plot(s)"
          + (f", {drawn} drawn from the run's arrays" if drawn else ""))
    return 0

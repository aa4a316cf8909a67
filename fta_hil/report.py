"""One self-contained HTML page of a run (``fta-hil report RUN_DIR``): the table the command
printed, the theorem's verdict and bound, every plot, and for a real-time fleet the timing
histograms, readable offline.

The page needs nothing but itself: the PNGs are embedded as ``data:image/png;base64`` URIs,
the style sheet is inline, there is no script, no web font and no link to follow. What it
shows comes from the run's own files (``summary.json``, ``trajectory.npz``, ``timing.npz``, the
PNGs); a plot the folder lacks (a run with ``--no-plots``) is drawn from those files by
:mod:`fta_hil.plots`, the functions the run itself would have used.

This module knows the folder of ``fta-hil simulate`` (:func:`simulate_page`) and how to lay a
page out (:func:`render`); a fleet's page is built by the command from the fleet's own table
(``fta_hil.cli.report``), since the fleet layer sits above this one.
"""

from __future__ import annotations

import base64
import html
import json
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fta_hil.errors import ConfigError

__all__ = ["FLEET_PLOTS", "PNG_MAGIC", "SIMULATE_PLOTS", "Figure", "Page", "check_out", "figures_of",
           "read_summary", "render", "run_kind", "simulate_page", "verdict_rows", "write_page"]

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

#: The plots ``fta-hil simulate`` writes, in the page's order, with what each shows.
SIMULATE_PLOTS: dict[str, str] = {
    "norms.png": "each agent's rotation angle |x_i| (rad), with pi dotted",
    "disagreement.png": "max_ij |x_i - x_j| (rad, log scale) with the band tol, the measured T "
                        "and the bound",
    "lyapunov.png": "V = sqrt(x^T (L kron I3) x) (rad) and the line Theorem 1 guarantees it "
                    "stays under",
    "rates.png": "the commanded body rates (x axis, rad/s), and the last 0.2 s as held values",
}

#: The plots ``fta-hil fleet`` and ``fta-hil join`` write (the last two in real time only).
FLEET_PLOTS: dict[str, str] = {
    "fleet_norms.png": "each vehicle's attitude angle |x_i| (rad), with pi dotted",
    "fleet_disagreement.png": "max_ij |x_i - x_j| (rad, log scale) with the band tol, the "
                              "measured T and the bound",
    "fleet_lyapunov.png": "V (rad) and the line Theorem 1 guarantees it stays under",
    "fleet_rates.png": "the rates each plant applied (x axis, rad/s), and the last 0.2 s as held",
    "fleet_latency.png": "real time: every attitude -> command latency sample (ms), p50 and p99",
    "fleet_jitter.png": "real time: every tick's start minus its scheduled time (ms), p50 and p99",
}

_RUN = "a run folder of fta-hil simulate, fleet or join (summary.json, trajectory.npz)"


@dataclass(frozen=True)
class Figure:
    """One plot of the page: its file name, what it shows, its PNG bytes and whether the run's
    folder held it (False: drawn for the page from the run's arrays)."""

    name: str
    caption: str
    png: bytes
    from_folder: bool = True

    def data_uri(self) -> str:
        return "data:image/png;base64," + base64.b64encode(self.png).decode("ascii")


@dataclass
class Page:
    """What one report shows: ``rows`` is the table the command printed, ``verdict`` the
    theorem's verdict and bound at the top, ``summary`` the whole ``summary.json``."""

    title: str
    kind: str  # "simulate", "fleet" or "join"
    run_dir: Path
    rows: list[tuple[str, str]]
    verdict: list[tuple[str, str]]
    figures: list[Figure]
    summary: dict[str, Any]
    notes: list[str] = field(default_factory=list)
    #: the heading of ``rows`` (default: the table the command printed)
    table_title: str = ""


def read_summary(run_dir: Path) -> dict[str, Any]:
    """``RUN_DIR/summary.json``, refused (:class:`ConfigError` naming ``RUN_DIR`` and what is
    missing) when ``run_dir`` is not a run's folder."""
    if not run_dir.is_dir():
        raise ConfigError("RUN_DIR", str(run_dir), _RUN,
                          "no such folder" if not run_dir.exists() else "not a folder")
    path = run_dir / "summary.json"
    if not path.is_file():
        raise ConfigError("RUN_DIR", str(run_dir), _RUN, "it has no summary.json")
    try:
        s = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ConfigError("RUN_DIR", str(run_dir), _RUN, f"summary.json is not readable JSON: "
                          f"{e}") from None
    if not isinstance(s, dict):
        raise ConfigError("RUN_DIR", str(run_dir), _RUN, "summary.json is not a JSON object")
    return s


def run_kind(run_dir: Path, s: dict[str, Any]) -> str:
    """Which command wrote the folder: ``"simulate"`` (a scenario's summary), ``"join"`` (a
    fleet merged from parts) or ``"fleet"``; refused when the summary is none of them or the
    files the page needs are missing (named)."""
    if "scenario" in s and "graph" in s:
        kind = "simulate"
    elif "parts" in s:
        kind = "join"
    elif "mode" in s and "agents" in s:
        kind = "fleet"
    else:
        raise ConfigError("RUN_DIR", str(run_dir), _RUN, "its summary.json is neither a "
                          "simulate summary (scenario, graph) nor a fleet's (mode, agents)")
    needed = ["trajectory.npz"]
    if kind == "fleet":
        needed.append("spec.json")
    missing = [n for n in needed if not (run_dir / n).is_file()]
    if missing:
        raise ConfigError("RUN_DIR", str(run_dir), _RUN,
                          f"a {kind} run's folder without {' and '.join(missing)}")
    return kind


def figures_of(run_dir: Path, known: dict[str, str], wanted: Sequence[str],
               draw: Callable[[Path], Sequence[Path]]) -> tuple[list[Figure], list[str]]:
    """The page's figures: the ``wanted`` plots in ``known``'s order, each from the folder or,
    when the folder lacks one, from ``draw(tmp) -> paths`` (the plot functions writing into a
    temporary folder, called once at most), then every other PNG of the folder; and the
    notes saying which were drawn for the page."""
    figs: list[Figure] = []
    notes: list[str] = []
    drawn: dict[str, bytes] | None = None
    # a run writes its plots after its summary: a PNG older than summary.json is a previous
    # run's, left in the folder by a run with --no-plots
    written = (run_dir / "summary.json").stat().st_mtime_ns
    stale: list[str] = []
    for name in [n for n in known if n in wanted]:
        path = run_dir / name
        if path.is_file() and path.stat().st_mtime_ns >= written:
            figs.append(Figure(name, known[name], path.read_bytes()))
            continue
        if path.is_file():
            stale.append(name)
        if drawn is None:
            with tempfile.TemporaryDirectory(prefix="fta-hil-report-") as tmp:
                drawn = {Path(p).name: Path(p).read_bytes() for p in draw(Path(tmp))}
        if name in drawn:
            figs.append(Figure(name, known[name], drawn[name], from_folder=False))
    redrawn = [f.name for f in figs if not f.from_folder]
    if redrawn:
        notes.append(f"{', '.join(redrawn)}: not in the folder (a run with --no-plots"
                     + (f"; {', '.join(stale)} there are older than its summary.json, a previous "
                        "run's" if stale else "")
                     + "), drawn for this page from its trajectory.npz"
                     + (" and timing.npz" if any("latency" in n or "jitter" in n
                                                  for n in redrawn) else ""))
    for path in sorted(run_dir.glob("*.png")):
        if path.name not in known:
            figs.append(Figure(path.name, "a PNG of the run's folder", path.read_bytes()))
    for f in figs:
        if not f.png.startswith(PNG_MAGIC):
            raise ConfigError("RUN_DIR", str(run_dir / f.name), "PNG files", "not a PNG")
    return figs, notes


def verdict_rows(s: dict[str, Any], bound: float | None) -> list[tuple[str, str]]:
    """The page's head: the theorem's verdict, its bound, the measured convergence time and
    whether it is within the bound (from the summary)."""
    T = s.get("convergence_time")
    within = s.get("within_bound")
    return [
        ("verdict", str(s["theory"]["summary"])),
        ("bound T", "none (no finite-time guarantee)" if bound is None else f"{bound:.4g} s"),
        ("measured T", "not within tol" if T is None else f"{T:.4g} s"),
        ("within bound", "-" if within is None else ("yes" if within else "NO")),
    ]


def simulate_page(run_dir: Path, s: dict[str, Any]) -> Page:
    """The page of an ``fta-hil simulate`` folder: :func:`fta_hil.sim.run.table_rows` (the
    table the command printed), the verdict, the four plots."""
    from fta_hil.sim.run import table_rows

    def draw(tmp: Path) -> list[Path]:
        from fta_hil.plots import write_plots

        result, verdict = _sim_result(run_dir, s)
        return list(write_plots(result, verdict, tmp, title=str(s["scenario"])))

    with_rates = "omega" in _npz_names(run_dir / "trajectory.npz")
    wanted = [n for n in SIMULATE_PLOTS if n != "rates.png" or with_rates]
    figs, notes = figures_of(run_dir, SIMULATE_PLOTS, wanted, draw)
    return Page(f"simulate {s['scenario']}", "simulate", run_dir, table_rows(s),
                verdict_rows(s, s["theory"]["bound"]), figs, s, notes)


def _npz_names(path: Path) -> list[str]:
    import numpy as np

    try:
        with np.load(path) as z:
            return list(z.files)
    except (OSError, ValueError) as e:
        raise ConfigError("RUN_DIR", str(path.parent), _RUN, f"{path.name} is not readable: "
                          f"{e}") from None


def _sim_result(run_dir: Path, s: dict[str, Any]) -> tuple[Any, Any]:
    """The run's :class:`~fta_hil.sim.engine.SimResult` and
    :class:`~fta_hil.core.theory.Verdict`, read back from its files."""
    import dataclasses

    import numpy as np

    from fta_hil.core.theory import Verdict
    from fta_hil.sim.engine import SimResult

    with np.load(run_dir / "trajectory.npz") as z:
        arrays = {k: np.asarray(z[k]) for k in z.files}
    result = SimResult(arrays["t"], arrays["disagreement"], arrays["max_norm"], arrays["V"],
                       arrays["mean"], float(s["tol"]), int(s["steps"]), arrays.get("x"),
                       arrays.get("omega"), arrays["final_x"], arrays["final_q"], s["left_ball"],
                       float(s.get("wall_time_s", 0.0)))
    th = s["theory"]
    verdict = Verdict(**{f.name: th[f.name] for f in dataclasses.fields(Verdict)})
    return result, verdict


_CSS = """
body { font: 15px/1.45 system-ui, -apple-system, "Segoe UI", sans-serif; color: #1b1f24;
       max-width: 1100px; margin: 1.5em auto; padding: 0 1em; }
h1 { font-size: 1.5em; margin-bottom: 0.1em; }
h2 { font-size: 1.15em; border-bottom: 1px solid #d0d7de; padding-bottom: 0.2em; margin-top: 1.6em; }
.sub { color: #57606a; margin-top: 0; }
table { border-collapse: collapse; }
td { padding: 0.2em 0.9em 0.2em 0; vertical-align: top; }
td.k { white-space: pre; color: #57606a; }
td.v { font-family: ui-monospace, SFMono-Regular, Menlo, Consolas, monospace; font-size: 0.92em;
       white-space: pre-wrap; }
.verdict { background: #f6f8fa; border: 1px solid #d0d7de; border-radius: 6px; padding: 0.6em 1em; }
.verdict td.v { font-size: 1em; }
figure { margin: 1em 0 1.6em; }
figure img { max-width: 100%; height: auto; border: 1px solid #eaeef2; }
figcaption { color: #57606a; font-size: 0.9em; }
.note { color: #9a6700; }
pre { background: #f6f8fa; padding: 0.8em; overflow-x: auto; font-size: 0.85em; }
"""


def _table(rows: Sequence[tuple[str, str]], cls: str) -> str:
    body = "\n".join(f'<tr><td class="k">{html.escape(k)}</td>'
                     f'<td class="v">{html.escape(v)}</td></tr>' for k, v in rows)
    return f'<table class="{cls}">\n{body}\n</table>'


def render(page: Page) -> str:
    """The page as one HTML document: inline CSS, images as data URIs, no script."""
    e = html.escape
    figs = "\n".join(
        f'<figure id="{e(f.name)}"><img src="{f.data_uri()}" alt="{e(f.name)}">'
        f"<figcaption><b>{e(f.name)}</b>: {e(f.caption)}"
        f"{'' if f.from_folder else ' (drawn for this page)'}</figcaption></figure>"
        for f in page.figures)
    notes = "\n".join(f'<p class="note">{e(n)}</p>' for n in page.notes)
    summary = json.dumps(page.summary, indent=2)
    return f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>fta-hil report: {e(page.title)}</title>
<style>{_CSS}</style>
</head>
<body>
<h1>fta-hil report: {e(page.title)}</h1>
<p class="sub">fta-hil {e(page.kind)} run, folder {e(str(page.run_dir))}</p>
<div class="verdict">
{_table(page.verdict, "verdict")}
</div>
<h2>{e(page.table_title or f"Summary (the table fta-hil {page.kind} printed)")}</h2>
{_table(page.rows, "summary")}
<h2>Plots</h2>
{notes}
{figs or '<p class="note">no plots</p>'}
<h2>summary.json</h2>
<details><summary>the whole summary ({len(summary)} characters)</summary>
<pre>{e(summary)}</pre>
</details>
</body>
</html>
"""


def check_out(path: Path) -> Path:
    """``-o FILE`` checked before anything is read or drawn, and without making anything: not
    a folder, and the nearest folder of it that exists is writable (the rest is made when
    the page is written)."""
    import os

    allowed = "a writable file path (default RUN_DIR/report.html)"
    if path.is_dir():
        raise ConfigError("-o", str(path), allowed, "it is a folder")
    anc = path.parent
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise ConfigError("-o", str(path), allowed, f"{anc} is not a folder")
    if not os.access(anc, os.W_OK):
        raise ConfigError("-o", str(path), allowed, f"{anc} is not writable")
    return path


def write_page(page: Page, path: Path) -> Path:
    """Write :func:`render` of ``page`` to ``path`` (its folder made); the path."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(render(page), encoding="utf-8")
    except OSError as err:
        raise ConfigError("-o", str(path), "a writable file", err.strerror or str(err)) from None
    return path

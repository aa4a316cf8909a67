"""`fta-hil report RUN_DIR`: one self-contained HTML page of a simulate or fleet run, parsed
back with html.parser (the join's page is checked where a join is run:
tests/fta_hil/fleet/test_fleet.py)."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import FTA_HIL, ROOT, ReportPage, free_fleet_ports

PNG = b"\x89PNG\r\n\x1a\n"


def fta(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*FTA_HIL, *args], cwd=cwd, capture_output=True, text=True,
                          timeout=180, check=False)


def _table(stdout: str) -> list[str]:
    """The table a command printed: its lines before the closing ``wrote ...`` line."""
    lines = stdout.splitlines()
    return lines[: next(k for k, ln in enumerate(lines) if ln.startswith("wrote "))]


def _printed(rows: list[tuple[str, str]]) -> list[str]:
    from fta_hil.sim.run import format_rows

    return format_rows(rows).splitlines()


def _page(path: Path) -> ReportPage:
    text = path.read_text(encoding="utf-8")
    page = ReportPage(text)
    assert page.network_refs() == []  # no http://, https://, //, nor a file next to it
    assert "script" not in page.tags and "link" not in page.tags and "iframe" not in page.tags
    assert "http://" not in text and "https://" not in text
    return page


def test_simulate_report_holds_the_printed_table_the_numbers_and_every_png(
        tmp_path: Path) -> None:
    run = tmp_path / "sim"
    p = fta("simulate", "--scenario", "paper-global", "--duration", "3", "--out", str(run))
    assert p.returncode == 0, p.stderr
    r = fta("report", str(run))
    assert r.returncode == 0, r.stderr
    assert f"wrote {run / 'report.html'}" in r.stdout
    page = _page(run / "report.html")
    s = json.loads((run / "summary.json").read_text())
    # the table is the one simulate printed, row for row
    assert _printed(page.tables["summary"]) == _table(p.stdout)
    rows = dict(page.tables["summary"])
    assert rows["final disagreement"] == f"{s['final_disagreement']:.3e} rad"
    assert rows["measured T"] == f"{s['convergence_time']:.4g} s (tol {s['tol']:.3g} rad)"
    assert rows["bound T"].startswith(f"{s['theory']['bound']:.4g} s (c1 = {s['theory']['c1']:.4g}")
    verdict = dict(page.tables["verdict"])
    assert verdict["verdict"] == s["theory"]["summary"]
    assert verdict["bound T"] == f"{s['theory']['bound']:.4g} s"
    assert verdict["within bound"] == ("yes" if s["within_bound"] else "NO")
    # every PNG of the folder, byte for byte, as a data URI
    pngs = sorted(q.name for q in run.glob("*.png"))
    assert pngs == ["disagreement.png", "lyapunov.png", "norms.png", "rates.png"]
    assert sorted(page.images) == pngs
    for name in pngs:
        assert page.png(name) == (run / name).read_bytes()
    # without the folder's PNGs (a --no-plots run) the page draws them from trajectory.npz;
    # so it does for PNGs older than summary.json (a previous run's, left by a --no-plots run)
    for name in pngs[:2]:
        (run / name).unlink()
    newest = max((run / n).stat().st_mtime_ns for n in pngs[2:])
    os.utime(run / "summary.json", ns=(newest + 10**9, newest + 10**9))
    r = fta("report", str(run), "-o", str(tmp_path / "elsewhere" / "page.html"))
    assert r.returncode == 0, r.stderr
    assert "4 drawn from the run's arrays" in r.stdout
    page2 = _page(tmp_path / "elsewhere" / "page.html")
    assert "norms.png, rates.png there are older than its summary.json" in (
        tmp_path / "elsewhere" / "page.html").read_text()
    assert sorted(page2.images) == pngs
    assert all(page2.png(n).startswith(PNG) and len(page2.png(n)) > 10_000 for n in pngs)
    assert page2.tables["summary"] == page.tables["summary"]


def test_fleet_reports_lockstep_and_real_time_with_its_histograms(tmp_path: Path) -> None:
    """A lockstep fleet's page: the table `fta-hil fleet` printed and its four plots; a
    real-time fleet run with --no-plots: the page draws its latency and jitter histograms from
    timing.npz with plots.py, the same PNGs `fta-hil fleet` would have written."""
    from fta_hil.fleet.parts import read_run
    from fta_hil.plots import write_fleet_plots

    for mode in ("lockstep", "realtime"):
        run = tmp_path / mode
        off, gcs = free_fleet_ports()
        p = fta("fleet", "--mode", mode, "--duration", "0.4", "--out", str(run), "--no-tlog",
                "--port-offset", str(off), "--gcs-port", str(gcs),
                *(["--no-plots"] if mode == "realtime" else []))
        assert p.returncode == 0, p.stderr
        r = fta("report", str(run))
        assert r.returncode == 0, r.stderr
        page = _page(run / "report.html")
        s = json.loads((run / "summary.json").read_text())
        assert _printed(page.tables["summary"]) == _table(p.stdout)
        rows = dict(page.tables["summary"])
        assert rows["final disagreement"] == f"{s['final_disagreement']:.3e} rad"
        assert dict(page.tables["verdict"])["bound T"] == f"{s['theorem']['run_bound']:.4g} s"
        plots = ["fleet_disagreement.png", "fleet_lyapunov.png", "fleet_norms.png",
                 "fleet_rates.png"]
        if mode == "lockstep":
            assert rows["equals reference"] == "True (max |diff| 0)"
            assert sorted(page.images) == sorted(q.name for q in run.glob("*.png")) == plots
            for name in plots:
                assert page.png(name) == (run / name).read_bytes()
            continue
        rt = s["realtime"]
        assert rows["jitter p50/p99"] == (
            f"{rt['jitter_p50_s'] * 1e3:.3f} / {rt['jitter_p99_s'] * 1e3:.3f} ms, pooled over "
            f"{rt['jitter_samples']} samples of {rt['processes']} process")
        assert not list(run.glob("*.png"))
        hist = ["fleet_jitter.png", "fleet_latency.png"]
        assert sorted(page.images) == sorted(plots + hist)
        drawn = write_fleet_plots(read_run(run), tmp_path / "drawn")
        assert drawn.data["latency_hist_total"] == drawn.data["latency_samples"] > 0
        assert drawn.data["jitter_samples"] == len(np.load(run / "timing.npz")["jitter"]) > 0
        for name in hist:
            assert page.png(name) == (tmp_path / "drawn" / name).read_bytes()


def test_a_folder_that_is_not_a_run_is_refused_by_what_it_lacks(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from fta_hil.cli import main

    def refused(*args: str) -> str:
        assert main(["report", *args]) == 2
        err = capsys.readouterr().err
        assert err.startswith("fta-hil: error: ") and "Traceback" not in err
        return err

    assert "(no such folder)" in refused(str(tmp_path / "nope"))
    assert "RUN_DIR = " in refused(str(tmp_path)) and "(it has no summary.json)" in refused(
        str(tmp_path))
    (tmp_path / "summary.json").write_text("[1, 2]")
    assert "summary.json is not a JSON object" in refused(str(tmp_path))
    (tmp_path / "summary.json").write_text(json.dumps({"scenario": "x", "graph": {}}))
    assert "a simulate run's folder without trajectory.npz" in refused(str(tmp_path))
    (tmp_path / "summary.json").write_text(json.dumps({"mode": "lockstep", "agents": 3}))
    assert "a fleet run's folder without trajectory.npz and spec.json" in refused(str(tmp_path))
    (tmp_path / "summary.json").write_text(json.dumps({"hello": 1}))
    assert "neither a simulate summary" in refused(str(tmp_path))
    (tmp_path / "dir.html").mkdir()
    assert "-o = " in refused(str(tmp_path), "-o", str(tmp_path / "dir.html"))
    assert not (tmp_path / "report.html").exists()

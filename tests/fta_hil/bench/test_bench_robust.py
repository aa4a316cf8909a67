"""``fta-hil bench robust --quick``, run whole in process: the sweep's figures agree with each
other and with what the laws are (docs/robustness.md)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest

from fta_hil.bench.robust import (
    Case,
    loop_bandwidths,
    run_bench_robust,
    run_cases,
    tuned_width,
)
from fta_hil.core.graphs import Graph
from fta_hil.errors import ConfigError


def test_bench_robust_quick_figures_are_consistent(tmp_path: Path) -> None:
    """The plain sign's band is one g h at zero delay and grows with the delay; the implicit
    step's band at zero delay is below the plain sign's; the plain sign's chattering and effort
    exceed the boundary layer's; the delay-tuned layer holds a delay the 10 g h layer cannot
    on the rigid plant; the linear law is slower on the kinematic plant; the band's scaling fit is good; every
    figure is finite and the files hold them."""
    lines: list[str] = []
    figs = run_bench_robust(quick=True, out_dir=tmp_path, out=lines.append)
    text = "\n".join(lines)
    rows = {(r["law"], r["plant"], r["delay"]): r for r in figs["rows"]}
    assert len(rows) == len(figs["rows"]) == 24
    for r in figs["rows"]:
        for k in ("band_rad", "chatter_rad_s", "variation_rad_s"):
            assert math.isfinite(r[k]) and r[k] >= 0.0, (r, k)
        assert (r["impulse_Nms"] is None) == (r["rate_k"] is None)
        assert r["impulse_Nms"] is None or r["impulse_Nms"] > 0.0
    for plant in ("kinematic", "rigid K=1"):
        sign0, sign3 = rows["sign", plant, 0], rows["sign", plant, 3]
        assert sign3["band_rad"] > 2.0 * sign0["band_rad"], plant
        assert rows["implicit", plant, 0]["band_rad"] < sign0["band_rad"], plant
        for d in (0, 3):
            b = rows["boundary", plant, d]
            assert rows["sign", plant, d]["variation_rad_s"] > 1.3 * b["variation_rad_s"]
            assert rows["sign", plant, d]["chatter_rad_s"] > b["chatter_rad_s"]
    # the paper's law at h = 10 ms, g = 1 rad/s: a band of one g h (kinematic), chattering at
    # the full 2 g of a sign flip, and the implicit step landing on consensus (float32 floor)
    kin = rows["sign", "kinematic", 0]
    assert kin["band_rad"] == pytest.approx(0.0102, rel=0.03)
    assert kin["T_s"] == pytest.approx(1.97, abs=0.05)
    assert rows["implicit", "kinematic", 0]["band_rad"] < 1e-6
    assert rows["linear", "kinematic", 0]["T_s"] > 1.5 * kin["T_s"]  # asymptotic: e^-t
    assert rows["sign", "rigid K=1", 0]["impulse_Nms"] > 2.0 * rows[
        "boundary", "rigid K=1", 0]["impulse_Nms"]
    # the rigid loop's lag plus 3 ticks: the 10 g h layer oscillates, the tuned one does not
    assert rows["boundary", "rigid K=1", 3]["band_rad"] > 0.08
    assert rows["tuned", "rigid K=1", 3]["band_rad"] < 0.05
    assert rows["tuned", "rigid K=1", 3]["width_rad"] > 0.9
    fit = figs["fits"]["sign"]
    assert 1.0 < fit["c"] < 1.5 and fit["r2"] > 0.95 and fit["r2_affine"] > 0.99
    assert fit["a"] == pytest.approx(1.0, abs=0.1) and 1.2 < fit["b"] < 1.6
    bw = figs["bandwidths"]["1.0"]
    for model, measured in zip(bw["model"], bw["measured"], strict=True):
        assert measured == pytest.approx(model, rel=0.25)
    assert "Scaling: band ~ c g (h + d h)" in text and "Band [rad] by delay" in text
    data = json.loads((tmp_path / "robust.json").read_text())
    assert data["rows"] == figs["rows"]
    with (tmp_path / "robust.csv").open() as f:
        assert len(list(csv.DictReader(f))) == 24
    for name in ("robust_band_vs_delay.png", "robust_chatter_vs_bandwidth.png",
                 "robust_scaling.png"):
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cases_spread_over_processes_give_the_same_rows() -> None:
    cases = [Case("example2", "sign", None, True, 1, duration=1.0),
             Case("example2", "implicit", 1.0, False, 3, duration=1.0)]
    assert run_cases(cases, 2) == run_cases(cases, 1)


def test_the_tuned_width_follows_the_delay_margin() -> None:
    """``g lambda_max tau``: the line of 3 has lambda_max = 3; tau = (d + 1/2) h plus the rigid
    loop's slowest time constant; never below 10 g h."""
    line = Graph.line(3)
    assert tuned_width(1.0, 0.01, 0, line, None) == pytest.approx(0.1)
    assert tuned_width(1.0, 0.01, 10, line, None) == pytest.approx(3 * 0.105)
    slow = 1.0 / min(loop_bandwidths(1.0))
    assert tuned_width(2.0, 0.01, 3, line, 1.0) == pytest.approx(2 * 3 * (0.035 + slow))


@pytest.mark.parametrize(("kw", "field"), [({"law": "bang-bang"}, "law"),
                                           ({"graph": "star"}, "graph"),
                                           ({"rate_k": 0.0}, "rate_k"),
                                           ({"delay": 800}, "delay")])
def test_bad_cases_are_refused_by_name(kw: dict[str, object], field: str) -> None:
    args: dict[str, object] = {"graph": "example2", "law": "sign", "rate_k": None,
                               "noise": False, "delay": 0} | kw
    with pytest.raises(ConfigError, match=field):
        Case(**args)  # type: ignore[arg-type]


def test_bad_jobs_are_refused_before_anything_runs() -> None:
    with pytest.raises(ConfigError, match="--jobs"):
        run_bench_robust(quick=True, jobs=0, out=lambda s: None)


def test_an_unwritable_out_is_refused_before_anything_runs(tmp_path: Path) -> None:
    (tmp_path / "taken").write_text("a file, not a folder")
    lines: list[str] = []
    with pytest.raises(ConfigError, match=r"--out = .*taken.*robust\.json"):
        run_bench_robust(quick=True, out_dir=tmp_path / "taken", out=lines.append)
    assert lines == []

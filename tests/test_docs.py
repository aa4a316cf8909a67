"""The user surface: help for every option, --version, errors without tracebacks, the theory
page's function names, the Python examples of the guides, and the plots."""

from __future__ import annotations

import argparse
import importlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.helpers import FTA_HIL, ROOT

DOCS = ROOT / "docs"

_CMD = FTA_HIL


def fta(*args: str, cwd: Path | None = None, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*_CMD, *args], cwd=cwd or ROOT, capture_output=True, text=True,
                          timeout=timeout, check=False)


# ----------------------------------------------------------------------------- help and version
def _walk(parser: argparse.ArgumentParser, path: str) -> list[tuple[str, argparse.ArgumentParser]]:
    out = [(path, parser)]
    for act in parser._actions:
        if isinstance(act, argparse._SubParsersAction):
            helps = {ca.dest: ca.help for ca in act._choices_actions}
            for name, sub in act.choices.items():
                assert helps.get(name), f"`{path} {name}` has no help string in `{path} --help`"
                out += _walk(sub, f"{path} {name}")
    return out


def test_every_subcommand_and_option_has_help() -> None:
    from fta_hil.cli import build_parser

    tree = _walk(build_parser(), "fta-hil")
    assert len(tree) >= 14  # fta-hil, simulate, fleet, agent, router, params, check (1), bench (5)
    missing = []
    for path, parser in tree:
        for act in parser._actions:
            if isinstance(act, (argparse._HelpAction, argparse._SubParsersAction)):
                continue
            if not (act.help and act.help.strip()) or act.help == argparse.SUPPRESS:
                missing.append(f"{path} {'/'.join(act.option_strings) or act.dest}")
    assert not missing, f"options without help: {missing}"


def test_version_is_the_pyproject_version() -> None:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    p = fta("--version")
    assert p.returncode == 0 and p.stdout.startswith(f"fta-hil {version} (compiled: ")


# ----------------------------------------------------------------------------- bad input
@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("bad")
    f = {
        "bad_toml": d / "bad.toml", "unknown_key": d / "unknown.toml", "bad_value": d / "value.toml",
        "negative": d / "negative.toml", "spec": d / "spec.json", "missing": d / "missing.toml",
    }
    f["bad_toml"].write_text("[fleet]\nagents = \n")
    f["unknown_key"].write_text("[fleet]\nagentz = 3\n")
    f["bad_value"].write_text('[fleet]\ntransport = "udp"\n')
    f["negative"].write_text("[fleet]\nduration = -1.0\n")
    f["bad_gcs_host"] = d / "gcs_host.toml"
    f["bad_gcs_host"].write_text('[fleet]\ngcs_host = "0.0.0.0"\n')
    p = fta("fleet", "--write-spec", str(f["spec"]))
    assert p.returncode == 0, p.stderr
    return f


BAD = [
    (["simulate", "--graph", "hexagon", "--agents", "3"], "graph edge 0 = 'hexagon'"),
    (["simulate", "--graph", "0-1,2-3"], "2 components"),
    (["simulate", "--scenario", "nope"], "invalid choice: 'nope'"),
    (["simulate", "--scenario", "paper-global", "--duration", "-1"],
     "--duration = '-1'; allowed: a finite number > 0"),
    (["simulate", "--scenario", "paper-global", "--gain", "nan"],
     "--gain = 'nan'; allowed: a finite number > 0"),
    (["fleet", "--gcs-port", "70000"], "--gcs-port = '70000'; allowed: an integer in [1024, 65535]"),
    (["fleet", "--speed-factor", "-1"], "--speed-factor = '-1'; allowed: a finite number >= 0"),
    (["fleet", "--rate", "0"], "--rate = '0'; allowed: a finite number > 0"),
    (["fleet", "--graph", "ring", "--agents", "300", "--gcs-port", "30300"],
     "ports.gcs_port = 30300 is not allowed; allowed: 30300 .. 30301 (one port per 254 vehicles) "
     "outside base_offboard 30300 .. 30599"),
    (["fleet", "--graph", "ring", "--agents", "300", "--port-offset", "40000"],
     "ports.base_offboard = 70300 is not allowed; allowed: 1024 .. 65236 for 300 agents"),
    (["fleet", "--graph", "0-1,2-3"], "2 components"),
    (["fleet", "--external", "3"], "--external = [3] is not allowed; allowed: distinct agent "
                                   "indices in 0 .. 2 (agent 3 is out of range"),
    (["fleet", "--external", "0-x"], "--external = '0-x' is not allowed; allowed: all, or a comma "
                                     "list of A and A-B"),
    (["fleet", "--external-timeout", "0"], "--external-timeout = '0'; allowed: a finite number > 0"),
    (["fleet", "--spec", "{bad_toml}"], "allowed: valid TOML"),
    (["fleet", "--spec", "{unknown_key}"], "--spec key 'agentz' = 3 is not allowed; allowed: agents,"),
    (["fleet", "--spec", "{bad_value}"], "--spec key 'transport' = 'udp' is not allowed; "
                                         "allowed: loopback | zenoh | can"),
    (["fleet", "--spec", "{negative}"], "--spec key 'duration' = -1.0 is not allowed"),
    (["fleet", "--spec", "{missing}"], "allowed: a readable TOML file"),
    (["agent", "--spec", "{missing}", "--agents", "0", "--router", "tcp/127.0.0.1:7447"],
     "allowed: a readable spec file"),
    (["agent", "--spec", "{bad_toml}", "--agents", "0", "--router", "tcp/127.0.0.1:7447"],
     "allowed: a JSON spec written by fta-hil fleet --write-spec"),
    (["agent", "--spec", "{spec}", "--agents", "5", "--router", "tcp/127.0.0.1:7447"],
     "--agents = '5' is not allowed; allowed: A or A-B with 0 <= A <= B <= 2"),
    (["agent", "--spec", "{spec}", "--agents", "0", "--router", "tcp/224.0.0.1:7447"],
     "--router = 'tcp/224.0.0.1:7447': 224.0.0.1 is a multicast address; expected 'tcp/HOST:PORT'"),
    (["agent", "--spec", "{spec}", "--agents", "0", "--listen", "tcp/127.0.0.1:7447",
      "--connect", "tcp/127.0.0.1:7448", "--connect", "tcp/255.255.255.255:7447"],
     "--connect[1] = 'tcp/255.255.255.255:7447': 255.255.255.255 is the broadcast address"),
    (["fleet", "--gcs-host", "ff02::1"], "--gcs-host = 'ff02::1' is a multicast address"),
    (["fleet", "--spec", "{bad_gcs_host}"], "--spec key 'gcs_host' = '0.0.0.0' is not allowed"),
    (["join", "{spec}"], "part = '"),
    (["router", "--listen", "tcp/127.0.0.1:99999"], "port 99999; allowed range [1, 65535]"),
    (["check", "theorem", "--trials", "0"], "--trials = 0 is not allowed; allowed: an integer >= 1"),
    (["bench", "robust", "--jobs", "0"], "--jobs = 0 is not allowed; allowed: an integer in 1 .. 64"),
]


@pytest.mark.parametrize(("args", "needle"), BAD, ids=[" ".join(a)[:60] for a, _ in BAD])
def test_bad_input_exits_2_naming_the_value_and_no_traceback(
        args: list[str], needle: str, files: dict[str, Path], tmp_path: Path) -> None:
    argv = [a.format(**{k: str(v) for k, v in files.items()}) for a in args]
    if argv[0] in ("simulate", "fleet"):
        argv += ["--out", str(tmp_path / "out"), "--no-plots"]
    p = fta(*argv, cwd=tmp_path)
    assert p.returncode == 2, (p.returncode, p.stdout[-500:], p.stderr[-1500:])
    assert needle in p.stderr, p.stderr
    assert "Traceback" not in p.stderr + p.stdout


# ----------------------------------------------------------------------------- theory page
_REF = re.compile(r"`((?:fta_hil|firmware_model|bridge)(?:\.\w+)+(?::\w+(?:\.\w+)*)?)")


def _resolve(ref: str) -> object:
    """``pkg.mod:obj.attr`` or ``pkg.mod.obj.attr``: import the longest module prefix, then
    getattr the rest."""
    if ":" in ref:
        mod, _, rest = ref.partition(":")
        obj: object = importlib.import_module(mod)
        names = rest.split(".")
    else:
        parts = ref.split(".")
        for k in range(len(parts), 0, -1):
            try:
                obj = importlib.import_module(".".join(parts[:k]))
            except ModuleNotFoundError:
                continue
            names = parts[k:]
            break
        else:
            raise AssertionError(f"{ref}: no importable module prefix")
    for n in names:
        obj = getattr(obj, n)
    return obj


def test_every_function_named_on_the_theory_page_exists() -> None:
    refs = sorted(set(_REF.findall((DOCS / "theory.md").read_text())))
    assert len(refs) >= 20, refs
    bad = []
    for r in refs:
        try:
            _resolve(r)
        except (ImportError, AttributeError) as e:
            bad.append(f"{r}: {e}")
    assert not bad, bad


# ----------------------------------------------------------------------------- Python examples
def _python_blocks() -> list[tuple[str, int, str]]:
    """Every ```python block of README.md and docs/*.md, except ground-station.md's MAVSDK
    script (tests/test_gcs.py runs it against a live fleet)."""
    out = []
    for path in [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]:
        if path.name == "ground-station.md":
            continue
        for k, block in enumerate(re.findall(r"```python\n(.*?)```", path.read_text(), re.S)):
            out.append((path.name, k, block))
    return out


def _micropython() -> Path | None:
    p = Path(sys.executable).with_name("micropython")
    return p if p.exists() else None


@pytest.mark.parametrize(("page", "k", "code"), _python_blocks(),
                         ids=[f"{p}#{k}" for p, k, _ in _python_blocks()])
def test_python_examples_run(page: str, k: int, code: str, tmp_path: Path) -> None:
    script = tmp_path / "example.py"
    script.write_text(code)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MICROPYPATH": f"{ROOT}:.frozen"}
    p = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True,
                       timeout=60, check=False, env=env)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.strip()
    upy = _micropython()
    imports = set(re.findall(r"^(?:from|import) (\w+)", code, re.M))
    if upy is not None and imports <= {"firmware_model", "math", "array", "struct"}:
        # firmware-only examples must run unchanged under MicroPython, and print the same
        m = subprocess.run([str(upy), str(script)], cwd=tmp_path, capture_output=True, text=True,
                           timeout=60, check=False, env=env)
        assert m.returncode == 0, (m.stdout + m.stderr)[-2000:]
        assert m.stdout == p.stdout


def test_firmware_page_has_a_micropython_example() -> None:
    blocks = [c for p, _, c in _python_blocks() if p == "firmware.md"]
    assert any("from firmware_model.controller import Controller" in c for c in blocks)


# ----------------------------------------------------------------------------- plots
def _png_ok(path: Path) -> None:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, path


def test_simulate_plots_show_the_chattering_of_the_plain_sign(tmp_path: Path) -> None:
    from fta_hil.core.scenarios import build_scenario
    from fta_hil.plots import ZOOM_S, write_plots
    from fta_hil.sim.engine import SimConfig
    from fta_hil.sim.run import run_scenario

    sc = build_scenario("paper-global")
    run = run_scenario(sc, SimConfig(dt=1e-3, duration=3.0))
    paths = write_plots(run.result, run.verdict, tmp_path, title=sc.name)
    assert [p.name for p in paths] == ["norms.png", "disagreement.png", "lyapunov.png", "rates.png"]
    for p in paths:
        _png_ok(p)
    d = paths.data
    assert d["samples"] == len(run.result.t) == 3001
    assert d["bound"] == run.verdict.bound and d["convergence_time"] == run.result.convergence_time
    assert d["rates_zoom_s"] == ZOOM_S and d["rates_zoom_samples"] in (200, 201)
    # after consensus (T ~ 2 s) the plain sign law switches sign nearly every period
    assert max(d["rates_zoom_sign_flips"]) > 0.5 * d["rates_zoom_samples"]


def _fleet_spec(mode: str, duration: float) -> Any:
    from fta_hil.core.protocols import Discretisation
    from fta_hil.core.scenarios import build_scenario
    from fta_hil.fleet.spec import PortPlan, spec_from_scenario

    sc = build_scenario("paper-global")
    proto = sc.protocol.with_discretisation(Discretisation("implicit"))
    return spec_from_scenario(sc, duration=duration, dt=0.01, transport="loopback",
                              ports=PortPlan.free(sc.graph.n), protocol=proto, mode=mode)  # type: ignore[arg-type]


def test_realtime_fleet_plots_latency_and_jitter_histograms(tmp_path: Path) -> None:
    from fta_hil.fleet.launch import run_fleet
    from fta_hil.plots import write_fleet_plots

    spec = _fleet_spec("realtime", 1.0)
    res = run_fleet(spec, tmp_path)
    paths = write_fleet_plots(res, tmp_path)
    names = {p.name for p in paths}
    assert names == {"fleet_norms.png", "fleet_disagreement.png", "fleet_lyapunov.png",
                     "fleet_rates.png", "fleet_latency.png", "fleet_jitter.png"}
    for p in paths:
        _png_ok(p)
    d = paths.data
    # every sample the workers measured is drawn, and only those
    timing = [st["timing"] for st in res.summary["workers_stats"]]
    n_lat = int(sum(t["latency_samples"] for t in timing))
    assert n_lat > 0 and d["latency_samples"] == d["latency_hist_total"] == res.latency.size == n_lat
    assert d["jitter_samples"] == d["jitter_hist_total"] == res.jitter.size == spec.steps
    z = np.load(tmp_path / "timing.npz")
    assert np.array_equal(z["latency"], res.latency) and np.array_equal(z["jitter"], res.jitter)
    rt = res.summary["realtime"]
    assert d["latency_p50_ms"] == pytest.approx(rt["latency_p50_s"] * 1e3)
    assert d["jitter_p99_ms"] == pytest.approx(rt["jitter_p99_s"] * 1e3)
    assert d["samples"] == spec.steps + 1 and d["agents"] == 3


def test_lockstep_fleet_plots(tmp_path: Path) -> None:
    from fta_hil.fleet.launch import run_fleet
    from fta_hil.plots import write_fleet_plots

    spec = _fleet_spec("lockstep", 1.0)
    res = run_fleet(spec, tmp_path)
    paths = write_fleet_plots(res, tmp_path)
    assert [p.name for p in paths] == ["fleet_norms.png", "fleet_disagreement.png",
                                       "fleet_lyapunov.png", "fleet_rates.png"]
    for p in paths:
        _png_ok(p)
    assert res.latency.size == 0 and not (tmp_path / "timing.npz").exists()
    d = paths.data
    assert d["bound"] == res.summary["theory"]["bound"] and d["lyapunov_slope"] > 0
    assert d["rates_zoom_samples"] in (20, 21)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["equal_to_reference"] is True


def test_toml_examples_load_as_fleet_specs(tmp_path: Path) -> None:
    from fta_hil.cli import build_parser
    from fta_hil.cli import subparser as _subparser
    from fta_hil.cli.fleet import load_fleet_toml

    fleet = _subparser(build_parser(), "fleet")
    blocks = [b for path in sorted(DOCS.glob("*.md"))
              for b in re.findall(r"```toml\n(.*?)```", path.read_text(), re.S)]
    assert blocks
    for k, b in enumerate(blocks):
        f = tmp_path / f"spec{k}.toml"
        f.write_text(b)
        assert load_fleet_toml(f, fleet)


def test_readme_links_every_guide() -> None:
    readme = (ROOT / "README.md").read_text()
    guides = readme.split("## Guides", 1)[1].split("\n## ", 1)[0]
    for page in sorted(DOCS.glob("*.md")):
        assert f"(docs/{page.name})" in guides, page.name

"""The command line, run as a real subprocess: outputs, errors without tracebacks, README commands."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import ROOT

# the installed console script next to this interpreter (what a user types), else the module
_SCRIPT = Path(sys.executable).with_name("fta-hil")
_CMD = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "fta_hil.cli"]


def fta(*args: str, cwd: Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [*_CMD, *args],
        cwd=cwd or ROOT, capture_output=True, text=True, timeout=timeout, check=False,
    )


def test_simulate_scenario_writes_summary_trajectory_and_plots(tmp_path: Path) -> None:
    out = tmp_path / "run"
    p = fta("simulate", "--scenario", "paper-global", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "Theorem 1 (i): finite time" in p.stdout
    assert re.search(r"measured T\s+2\.0\d* s", p.stdout)
    s = json.loads((out / "summary.json").read_text())
    assert s["scenario"] == "paper-global" and s["within_bound"] is True
    assert s["theory"]["theorem1"] is True and s["theory"]["bound"] > s["convergence_time"]
    z = np.load(out / "trajectory.npz")
    assert z["x"].shape == (8001, 3, 3) and z["t"][-1] == pytest.approx(8.0)
    np.testing.assert_allclose(z["x"][0], s["x0"])
    for name in ("norms", "disagreement", "lyapunov", "rates"):
        png = (out / f"{name}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_simulate_custom_fleet_json(tmp_path: Path) -> None:
    p = fta("simulate", "--graph", "ring", "--agents", "6", "--lipschitz-agents", "2",
            "--gain", "2", "--duration", "4", "--seed", "3", "--no-plots", "--json",
            "--out", str(tmp_path))
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout)
    assert s["graph"]["n"] == 6 and s["lipschitz_agents"] == [2]
    assert s["theory"]["gain"] == 2.0 and s["within_bound"] is True
    assert not (tmp_path / "norms.png").exists()


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["simulate", "--graph", "0-1,2-3"], "2 components"),
        (["simulate", "--graph", "ring", "--agents", "1"], "agents = 1"),
        (["simulate", "--graph", "ring"], "needs --agents"),
        (["simulate", "--scenario", "paper-global", "--dt", "0"], "--dt = '0'"),
        (["simulate", "--scenario", "nope"], "invalid choice: 'nope'"),
        (["simulate", "--graph", "line", "--agents", "3", "--lipschitz-agents", "5"],
         "lipschitz_agents = 5"),
        (["simulate", "--graph", "line", "--agents", "3", "--init-angle", "3.2"],
         "--init-angle = 3.2"),
        (["simulate"], "--scenario/--graph"),
        (["check", "theorem", "--trials", "0"], "--trials = 0"),
    ],
)
def test_bad_input_is_one_clear_line_and_no_traceback(args: list[str], needle: str) -> None:
    p = fta(*args)
    assert p.returncode == 2
    assert needle in p.stderr
    assert "Traceback" not in p.stderr


def test_version_and_help() -> None:
    p = fta("--version")
    assert p.returncode == 0 and re.fullmatch(r"fta-hil \S+ \(compiled: (yes|no: .+)\)\n", p.stdout)
    h = fta("simulate", "--help")
    for opt in ("--scenario", "--graph", "--agents", "--protocol", "--lipschitz-agents",
                "--gain", "--dt", "--duration", "--seed", "--out"):
        assert opt in h.stdout


def _readme_commands() -> list[str]:
    """Every ``fta-hil ...`` command shown in README.md and docs/*.md."""
    text = "\n".join(p.read_text() for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))])
    cmds = re.findall(r"`(fta-hil [^`]+)`", text)
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in block.splitlines():
            for part in line.split("&&"):
                if part.strip().startswith("fta-hil "):
                    cmds.append(part.strip())
    return sorted(set(cmds))


def test_readme_test_command_is_what_ci_runs() -> None:
    text = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    assert 'pip install -e ".[test]" && pytest' in text
    assert 'pip install -e ".[test]"' in ci and "pytest" in ci
    assert "pip install -e . && fta-hil fleet" in text


@pytest.mark.parametrize("cmd", _readme_commands())
def test_every_readme_command_runs(cmd: str, tmp_path: Path) -> None:
    args = shlex.split(cmd)[1:]
    if "NAME" in args:  # the table's placeholder: run every scenario name
        names = ["paper-sliding", "paper-global", "paper-modified", "protocol2-local", "random"]
        runs = [[a if a != "NAME" else n for a in args] for n in names]
    else:
        runs = [args]
    for a in runs:
        if a[0] in ("simulate", "fleet") and "--help" not in a:
            a = [*a, "--out", str(tmp_path / "out"), "--no-plots"]
        p = fta(*a, cwd=tmp_path)
        assert p.returncode == 0, f"{cmd}: {p.stderr[-2000:]}"
        assert p.stdout.strip()


def test_parameter_reference_is_generated_from_the_table() -> None:
    from fta_hil.cli.params import params_markdown

    assert (ROOT / "docs" / "parameters.md").read_text() == params_markdown()
    p = fta("params")
    assert p.returncode == 0 and "FTA_GAIN" in p.stdout and "rad/s" in p.stdout


def test_transport_choices_are_the_mesh_registry() -> None:
    """``--transport`` of ``fleet`` and ``bench soak``, and a spec's ``transport``, accept
    exactly the registry's backends (adding one there adds it here)."""
    from bridge.mesh.registry import MESH_BACKENDS
    from fta_hil.cli import build_parser, subparser
    from fta_hil.errors import ConfigError
    from fta_hil.fleet.spec import FleetSpec

    parser = build_parser()
    soak = subparser(subparser(parser, "bench"), "soak")
    for p in (subparser(parser, "fleet"), soak):
        act = next(a for a in p._actions if a.dest == "transport")
        assert tuple(act.choices or ()) == tuple(MESH_BACKENDS)
    with pytest.raises(ConfigError, match=r"^transport = 'udp' is not allowed; allowed: "
                       r"loopback \| zenoh \| can$"):
        FleetSpec(n=1, edges=[], weights=[], x0=[[0.0, 0.0, 0.0]], params=[{}], dt=0.01, steps=1,
                  transport="udp")

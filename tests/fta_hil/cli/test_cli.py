"""The command line, run as a real subprocess: outputs, errors without tracebacks, README commands."""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import re
import shlex
import subprocess
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import FTA_HIL, ROOT, free_fleet_ports

_CMD = FTA_HIL  # the installed console script (what a user types), else the module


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


#: Documented commands that are full benchmarks or long runs, and the smaller scale this test
#: runs them at: ``fta-hil bench ...`` is where their figures are measured, at full size, and
#: each bench has its own tests (tests/fta_hil/bench/); here the point is that the command a
#: reader copies works. So the exact documented line must parse, and then its reduced version
#: (the same command and options, fewer trials, ``--quick``, a shorter run) must run to the end
#: and print what the full one prints (``_PRINTS``).
_MAX_TRIALS = 20  # check theorem: 20 random configurations instead of 1000
#: simulate: 1 s of simulated time prints every row of the table (whether the run converges is
#: what tests/fta_hil/core/test_scenarios.py checks, on the same scenarios at full length)
_MAX_SIMULATED_S = 1.0
_PRINTS = {
    ("bench", "discrete"): ("Command quantisers", "implicit"),
    ("bench", "sim"): ("numba engine", "agent-steps/s"),
    ("bench", "faults"): ("clean", "rejoined: True"),
    ("bench", "firmware"): ("protocol 1 sign, implicit SO(3)", "MicroPython"),
    ("bench", "hil"): ("KiB of heap once imported", "per-tick cost", "latency p50/p99"),
    ("bench", "hosts"): ("per added router", "equal to the reference bit for bit: True"),
    ("bench", "plant"): ("fourth order", "paper-global-rigid  T = 1.94 s", "x kinematic",
                         "recorded = the commands a tick on: True"),
    ("check", "theorem"): ("converged within bound",),
    ("simulate",): ("measured T",),
    ("report",): ("wrote ", "report.html"),
}

#: The run folders documented ``fta-hil report RUN_DIR`` lines read, and the documented command
#: (shortened as :func:`_smaller` does) that writes each: it runs first, in the same folder.
_RUN_DIRS = {
    "runs/simulate": ["simulate", "--scenario", "paper-global", "--duration", "1"],
    "runs/fleet": ["fleet", "--duration", "0.5", "--no-tlog"],
}


#: Benchmarks whose whole ``--quick`` run is what their own test module runs, in process, with
#: every figure asserted (at twice the cost when the command also ran here): their documented
#: line is parsed, and the command's runner is checked to be that function.
_RUN_WHOLE_BY_THEIR_TESTS = {
    ("bench", "fleet"): ("tests/fta_hil/bench/test_bench_fleet.py", "run_bench_fleet"),
    ("bench", "sim"): ("tests/fta_hil/bench/test_bench_sim.py", "run_bench_sim"),
    ("bench", "hosts"): ("tests/fta_hil/bench/test_bench_hosts.py", "run_bench_hosts"),
    ("bench", "sensors"): ("tests/fta_hil/bench/test_bench_sensors.py", "run_bench_sensors"),
    ("bench", "live"): ("tests/fta_hil/bench/test_bench_live.py", "run_bench_live"),
    ("bench", "robust"): ("tests/fta_hil/bench/test_bench_robust.py", "run_bench_robust"),
}


def _has_option(args: list[str], option: str) -> bool:
    """Whether the (sub)command of ``args`` accepts ``option``."""
    from fta_hil.cli import build_parser

    parser = build_parser()
    for word in args:
        sub = next((a for a in parser._actions if isinstance(a, argparse._SubParsersAction)), None)
        if sub is None or word not in sub.choices:
            break
        parser = sub.choices[word]
    return any(option in a.option_strings for a in parser._actions)


def _set(args: list[str], option: str, value: str) -> list[str]:
    if option in args:
        k = args.index(option)
        return [*args[:k + 1], value, *args[k + 2:]]
    return [*args, option, value]


def _smaller(args: list[str]) -> list[str]:
    """``args`` at the scale this test runs it (see :data:`_PRINTS`)."""
    if args[0] == "bench" and "--quick" not in args and _has_option(args[:2], "--quick"):
        args = [*args, "--quick"]
    if args[:2] == ["check", "theorem"] and "--trials" in args:
        trials = int(args[args.index("--trials") + 1])
        args = _set(args, "--trials", str(min(trials, _MAX_TRIALS)))
    if args[0] == "simulate" and "--help" not in args:  # the scenarios run 8 to 10 s
        duration = float(args[args.index("--duration") + 1]) if "--duration" in args else math.inf
        args = _set(args, "--duration", str(min(duration, _MAX_SIMULATED_S)))
    return args


def _prints(args: list[str]) -> tuple[str, ...]:
    if "--help" in args:
        return ("usage: fta-hil",)
    return _PRINTS.get(tuple(args[:2]), _PRINTS.get(tuple(args[:1]), ()))


def _parses(args: list[str]) -> None:
    """The documented line, as typed, is a valid command (``--help``/``--version`` exit 0)."""
    from fta_hil.cli import build_parser

    try:
        with contextlib.redirect_stdout(io.StringIO()):
            a = build_parser().parse_args(args)
    except SystemExit as e:
        assert e.code == 0 and ({"--help", "--version"} & set(args)), args
        return
    assert a.command == args[0]


#: documented fleets that a test runs as they are, and checks more closely than exit 0 can (it
#: names the scenario in its source): the command's line is parsed here, not run a second time
_FLEETS_RUN_BY_THEIR_TESTS = {
    # the README's faulted run: a ring of 5, agent 2 killed at 1.0 s and restarted at 2.2 s
    "fta-hil fleet --mode realtime --transport zenoh --graph ring --agents 5 --duration 4 "
    "--fault-kill 2@1.0:2.2": ("tests/fta_hil/fleet/test_faults.py",
                               ("_spec(5, ", "Faults(kills=(Kill(2, 1.0, 2.2),))")),
}


def _runs_elsewhere(cmd: str, reduced: list[str]) -> bool:
    """Whether a documented line that sorts before ``cmd`` reduces to the same ``reduced``
    command (``bench fleet`` and ``bench fleet --quick``: one run of it is the check)."""
    for other in _readme_commands():
        if other >= cmd:
            return False
        args = shlex.split(other)[1:]
        if "NAME" not in args and _smaller(args) == reduced:
            return True
    return False


@pytest.mark.parametrize("cmd", _readme_commands())
def test_every_readme_command_runs(cmd: str, tmp_path: Path) -> None:
    """Every command of README.md and docs/*.md: the documented line parses, and its reduced
    version (:func:`_smaller`: benchmarks and long runs are measured at full size by
    ``fta-hil bench`` and by their own tests) exits 0 and prints what the command prints.
    Fleets run on ports that were free a moment ago (the suite runs on two cores)."""
    args = shlex.split(cmd)[1:]
    if "NAME" in args:  # the table's placeholder: run every scenario name
        names = ["paper-sliding", "paper-global", "paper-global-rigid", "paper-modified",
                 "protocol2-local", "random"]
        runs = [[a if a != "NAME" else n for a in args] for n in names]
    else:
        runs = [args]
    for a in runs:
        _parses(a)
        a = _smaller(a)
        if _runs_elsewhere(cmd, a):
            continue  # another documented line reduces to this same command, and runs it
        if cmd in _FLEETS_RUN_BY_THEIR_TESTS:
            test_file, needles = _FLEETS_RUN_BY_THEIR_TESTS[cmd]
            assert all(nd in (ROOT / test_file).read_text() for nd in needles), (cmd, test_file)
            continue
        whole = _RUN_WHOLE_BY_THEIR_TESTS.get(tuple(a[:2]))
        if whole is not None and "--help" not in a:
            from fta_hil.cli.bench import BENCHES

            test_file, runner = whole
            assert runner in BENCHES[a[1]].run.__code__.co_names, (a, runner)
            assert f"{runner}(quick=True" in (ROOT / test_file).read_text(), (test_file, runner)
            continue
        if a[0] == "report" and "--help" not in a:
            maker = _RUN_DIRS[a[1]]
            if maker[0] == "fleet":
                off, gcs = free_fleet_ports()
                maker = [*maker, "--port-offset", str(off), "--gcs-port", str(gcs)]
            made = fta(*maker, cwd=tmp_path)
            assert made.returncode == 0, f"{cmd}: {made.stderr[-2000:]}"
        if a[0] in ("simulate", "fleet") and "--help" not in a:
            a = [*a, "--out", str(tmp_path / "out"), "--no-plots"]
        if a[0] == "fleet" and "--port-offset" not in a:
            off, gcs = free_fleet_ports()
            a = [*a, "--port-offset", str(off), "--gcs-port", str(gcs)]
        p = fta(*a, cwd=tmp_path)
        assert p.returncode == 0, f"{cmd}: {p.stderr[-2000:]}"
        assert p.stdout.strip()
        assert "Traceback" not in p.stderr
        for needle in _prints(a):
            assert needle in p.stdout, (a, needle, p.stdout[-2000:])


def test_the_reduced_commands_are_the_documented_ones_smaller() -> None:
    """What :func:`_smaller` does to the commands of the docs: only scale options change."""
    assert _smaller(["bench", "sim"]) == ["bench", "sim", "--quick"]
    assert _smaller(["bench", "fleet", "--quick"]) == ["bench", "fleet", "--quick"]
    assert _smaller(["check", "theorem", "--trials", "1000"]) == ["check", "theorem", "--trials", "20"]
    assert _smaller(["simulate", "--graph", "ring", "--duration", "10", "--seed", "3"]) == [
        "simulate", "--graph", "ring", "--duration", "1.0", "--seed", "3"]
    assert _smaller(["simulate", "--scenario", "random"]) == [
        "simulate", "--scenario", "random", "--duration", "1.0"]
    assert _smaller(["simulate", "--help"]) == ["simulate", "--help"]
    assert _smaller(["fleet", "--duration", "2"]) == ["fleet", "--duration", "2"]
    assert not _has_option(["params"], "--quick")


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

"""The compiled hot path (bridge.accel): the install is compiled where a C compiler exists, the
pure-Python switch and the stale-build guard work, and both builds compute the same bits."""

from __future__ import annotations

import importlib
import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bridge import accel
from tests.helpers import FTA_HIL, ROOT

SRC = Path(accel.__file__).resolve().parents[1]  # where the packages were imported from
_CMD = FTA_HIL

_STATUS = ("import importlib, json, fta_hil, bridge.accel as a; "
           "[importlib.import_module(m) for m in a.HOT_MODULES]; print(json.dumps(a.status()))")


def _status_in_subprocess(pure: bool, cwd: Path, pythonpath: Path | None = None
                          ) -> tuple[dict[str, Any], str]:
    env = accel.environ(pure)
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    p = subprocess.run([sys.executable, "-c", _STATUS], cwd=cwd, env=env, capture_output=True,
                       text=True, timeout=120, check=False)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout), p.stderr


_COMPILED = accel.status()["compiled"]
needs_build = pytest.mark.skipif(not _COMPILED, reason="this install is not compiled")


def _pyproject_hot_modules() -> list[str]:
    """``[tool.fta-hil] hot-modules`` of pyproject.toml: the list setup.py compiles."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    return list(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["fta-hil"]["hot-modules"])


def test_the_build_and_the_guard_name_the_same_hot_modules() -> None:
    """The list lives with the build (pyproject.toml, read by setup.py); the build's record
    carries it; the runtime guard reads it from the record (from pyproject.toml when there is
    no record). All three agree, in order, and every module has its source."""
    listed = _pyproject_hot_modules()
    assert listed and len(set(listed)) == len(listed)
    assert list(accel.HOT_MODULES) == listed
    for name in listed:
        assert (SRC / Path(*name.split("."))).with_suffix(".py").is_file(), name
    if _COMPILED:
        rec = json.loads((SRC / "bridge" / accel.SOURCES_FILE).read_text())
        assert list(rec) == listed  # `pip install -e .` again after editing the list
        for name, digest in rec.items():
            assert digest == accel.source_digest((SRC / Path(*name.split("."))).with_suffix(".py"))


def test_the_build_switch_names_no_module_of_a_package_above_it() -> None:
    """bridge/accel.py (in ``bridge``, below ``fta_hil``) holds no module name of ``fta_hil``:
    no string in its code (docstrings aside) starts with ``fta_hil``."""
    import ast

    tree = ast.parse(Path(accel.__file__).read_text())
    docstrings = {id(n.body[0].value) for n in ast.walk(tree)
                  if isinstance(n, (ast.Module, ast.FunctionDef, ast.ClassDef)) and n.body
                  and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
    strings = [n.value for n in ast.walk(tree) if isinstance(n, ast.Constant)
               and isinstance(n.value, str) and id(n) not in docstrings]
    assert strings  # not vacuous
    assert not [s for s in strings if s.startswith("fta_hil")]


def test_the_install_is_compiled_where_a_c_compiler_exists() -> None:
    """A silent fallback to pure Python would cost about a third of the fleet's CPU: where the
    build could compile (a C compiler, no opt-out), it must have."""
    if os.environ.get(accel.ENV_PURE, "") not in ("", "0"):
        pytest.skip(f"{accel.ENV_PURE} is set")
    if not (shutil.which("cc") or shutil.which("gcc")):
        pytest.skip("no C compiler here: the pure-Python build is the expected one")
    if not (Path(sysconfig.get_paths()["include"]) / "Python.h").exists():
        pytest.skip("no Python headers here: the pure-Python build is the expected one")
    for name in accel.HOT_MODULES:
        importlib.import_module(name)
    st = accel.status()
    assert st["compiled"], f"hot path not compiled: {st['reason']}"
    assert set(st["modules"].values()) == {"compiled"}


def test_the_pure_python_switch_loads_every_hot_module_from_source(tmp_path: Path) -> None:
    st, _ = _status_in_subprocess(True, tmp_path)
    assert st["compiled"] is False
    assert set(st["modules"].values()) == {"pure"}
    assert accel.ENV_PURE in st["reason"] or "not compiled" in st["reason"]
    p = subprocess.run([*_CMD, "--version"], env=accel.environ(True), capture_output=True, text=True,
                       timeout=60, check=False)
    assert p.returncode == 0 and "(compiled: no" in p.stdout


def _copy_of_the_build(tmp_path: Path) -> Path:
    """The three packages, their extensions, the build's record and pyproject.toml, copied."""
    tree = tmp_path / "tree"
    for pkg in ("bridge", "firmware_model", "fta_hil"):
        shutil.copytree(SRC / pkg, tree / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    for lib in SRC.glob("*__mypyc*"):  # the shared library the compiled modules live in
        shutil.copy2(lib, tree / lib.name)
    shutil.copy2(ROOT / "pyproject.toml", tree / "pyproject.toml")
    return tree


@needs_build
def test_a_stale_build_is_ignored_with_a_warning(tmp_path: Path) -> None:
    """A source edited after compiling (an editable install being worked on) must not run the
    old compiled code: every hot module then loads from source, and a warning says why."""
    tree = _copy_of_the_build(tmp_path)
    st, _ = _status_in_subprocess(False, tmp_path, pythonpath=tree)
    assert st["compiled"] is True  # the copy as built
    plant = tree / "fta_hil" / "fleet" / "plant.py"
    plant.write_text(plant.read_text() + "\n# edited after the build\n")
    st, err = _status_in_subprocess(False, tmp_path, pythonpath=tree)
    assert st["compiled"] is False
    assert set(st["modules"].values()) == {"pure"}
    assert "fta_hil.fleet.plant" in st["reason"] and "pip install -e ." in st["reason"]
    assert "running pure Python" in err and "fta_hil.fleet.plant" in err


@needs_build
def test_extensions_without_the_record_of_their_build_are_refused(tmp_path: Path) -> None:
    """The guard reads the compiled modules from the build's record; with the record gone,
    the extensions are still there, and pyproject.toml's list tells the guard what to refuse."""
    tree = _copy_of_the_build(tmp_path)
    (tree / "bridge" / accel.SOURCES_FILE).unlink()
    st, err = _status_in_subprocess(False, tmp_path, pythonpath=tree)
    assert st["compiled"] is False
    assert sorted(st["modules"]) == sorted(accel.HOT_MODULES)
    assert set(st["modules"].values()) == {"pure"}
    assert "running pure Python" in err


def _fleet(out: Path, pure: bool, *args: str) -> tuple[dict[str, Any], Any]:
    p = subprocess.run([*_CMD, "fleet", "--agents", "5", "--graph", "ring", "--duration", "5",
                        *args, "--no-plots", "--no-tlog", "--out", str(out)],
                       env=accel.environ(pure), capture_output=True, text=True, timeout=300, check=False)
    assert p.returncode == 0, p.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    with np.load(out / "trajectory.npz") as z:
        arrays = {k: z[k] for k in z.files}
    return summary, arrays


@needs_build
def test_compiled_and_pure_python_fleets_agree_bit_for_bit(tmp_path: Path) -> None:
    """The same lockstep fleet (hostile start: some agents near pi, sign law and linear law)
    with the compiled hot path and with pure Python: the same trajectory to the last bit, and
    each equal to the in-process reference."""
    args = ("--lipschitz-agents", "1,3", "--init-angle", "3.0", "--seed", "7")
    s_c, a_c = _fleet(tmp_path / "compiled", False, *args)
    s_p, a_p = _fleet(tmp_path / "pure", True, *args)
    assert s_c["compiled"] is True and s_p["compiled"] is False
    assert s_c["equal_to_reference"] is True and s_p["equal_to_reference"] is True
    assert sorted(a_c) == sorted(a_p)
    for k in a_c:
        assert a_c[k].shape == a_p[k].shape, k
        assert np.array_equal(a_c[k].view(np.uint8), a_p[k].view(np.uint8)), k
    assert s_c["final_disagreement"] < 0.01 * s_c["initial_disagreement"]  # converged


#: The hot modules' own tests, run again on the pure-Python build. One child pytest per suite,
#: so that the two cores share them. The reference suite runs its whole matrix (5 actuators x 3
#: discretisations) on the installed build; here each discretisation once (the firmware's code
#: paths, in pure Python; the quantising actuators' own code is in the firmware suite's
#: quantiser tests, rerun here too), and protocol 2 on its implicit case.
_MATRIX = "test_reference_equals_simulator_example2"
_PURE_CASES = ("ideal-plain", "saturating-boundary", "int16-implicit")
_P2 = "test_reference_equals_simulator_protocol2_and_random_weighted"
_PURE_SUITES = {
    "codec": ["tests/bridge/mavlink/test_codec.py"],
    # the firmware's tests on CPython (MicroPython and mpy-cross run the sources either way)
    "firmware": ["tests/firmware_model/test_firmware.py", "-k", "not micropython and not mpy"],
    "vehicle": ["tests/bridge/mavlink/test_vehicle.py"],
    "reference": ["tests/fta_hil/fleet/test_reference.py",
                  "-k", f"(not {_MATRIX} and not {_P2}) or {_P2}[implicit] or "
                  + " or ".join(_PURE_CASES)],
}


@pytest.mark.parametrize("suite", list(_PURE_SUITES))
def test_the_pure_python_build_passes_the_hot_modules_own_tests(suite: str) -> None:
    """The fallback is a build too: the hot modules' own tests (codec against pymavlink,
    firmware, vehicle, reference) run again on pure Python (in a
    child pytest on one core: ``-n 0``; conftest.py checks the child's hot path is pure), the
    property tests on the first fifth of their cases (``tests.helpers.examples``)."""
    p = subprocess.run([sys.executable, "-m", "pytest", "-v", "-p", "no:cacheprovider", "-n", "0",
                        *_PURE_SUITES[suite]],
                       cwd=ROOT, env={**accel.environ(True), "FTA_HIL_PURE_RERUN": "1"},
                       capture_output=True, text=True, timeout=600,
                       check=False)
    assert p.returncode == 0, p.stdout[-3000:]
    assert " PASSED" in p.stdout and " FAILED" not in p.stdout
    if suite == "reference":  # the selection is the one intended, not an empty one
        ran = sorted(re.findall(rf"{_MATRIX}\[([\w-]+)\] PASSED", p.stdout))
        assert ran == sorted(_PURE_CASES), ran

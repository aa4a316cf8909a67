"""The import rule of docs/architecture.md, checked on the code.

Imports point one way: ``fta_hil -> bridge -> firmware_model`` (and ``fta_hil ->
firmware_model``); inside ``fta_hil`` a layer imports only the layers below it. Every import
counts, a function's deferred ``import`` too: a lazy import is still a dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.helpers import ROOT

PACKAGES = ("firmware_model", "bridge", "fta_hil")

#: The layers of ``fta_hil``, lowest first; a module may import its own layer and those below.
#: ``fta_hil`` itself (its ``__init__``), ``errors`` and ``progress`` (the bars every layer's long
#: runs show) are the floor; ``plots`` draws what the simulator and the fleet produce and sits
#: with the simulator, and so do ``report`` (the HTML page of a run; the ``report`` command
#: fills it with a fleet's table) and ``view`` (their trajectories as Foxglove messages; the
#: fleet's launcher starts it); ``pytest_plugin`` (users' test fixtures) drives the ``fleet``
#: command and sits on top.
FTA_HIL_LAYERS: dict[str, int] = {
    "fta_hil": 0, "fta_hil.errors": 0, "fta_hil.progress": 0,
    "fta_hil.core": 1,
    "fta_hil.sim": 2, "fta_hil.plots": 2, "fta_hil.report": 2, "fta_hil.view": 2,
    "fta_hil.fleet": 3,
    "fta_hil.bench": 4, "fta_hil.fuzz": 4,
    "fta_hil.cli": 5,
    "fta_hil.pytest_plugin": 6,
}

#: What each top-level package may import of the three.
ALLOWED_PACKAGES: dict[str, set[str]] = {
    "firmware_model": {"firmware_model"},
    "bridge": {"bridge", "firmware_model"},
    "fta_hil": {"fta_hil", "bridge", "firmware_model"},
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in ``path``, relative ones resolved."""
    mod = _module_name(path)
    pkg = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                name = ".".join([*base, node.module] if node.module else base)
            else:
                name = node.module or ""
            out.append((node.lineno, name))
            # `from fta_hil import cli` names a submodule: count it as one
            out += [(node.lineno, f"{name}.{a.name}") for a in node.names
                    if (ROOT / Path(*name.split("."), a.name)).exists()
                    or (ROOT / Path(*name.split("."), a.name + ".py")).exists()]
    return out


def _layer(mod: str) -> int | None:
    best = None
    for prefix, rank in FTA_HIL_LAYERS.items():
        if (mod == prefix or mod.startswith(prefix + ".")) and (best is None or len(prefix) > len(best[0])):
            best = (prefix, rank)
    return None if best is None else best[1]


def _sources() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def test_the_rule_sees_every_module_and_its_imports() -> None:
    """The checker itself: it finds the packages' modules, and imports it must see."""
    mods = {_module_name(p) for p in _sources()}
    assert {"firmware_model.controller", "bridge.mesh.base", "fta_hil.fleet.launch",
            "fta_hil.cli"} <= mods
    seen = {m for _, m in _imports(ROOT / "fta_hil" / "cli" / "__init__.py")}
    assert "fta_hil.cli.fleet" in seen and "fta_hil.errors" in seen
    for m in mods:
        if m.startswith("fta_hil"):
            assert _layer(m) is not None, f"{m} is in no layer of FTA_HIL_LAYERS"


@pytest.mark.parametrize("path", _sources(), ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_point_down(path: Path) -> None:
    mod = _module_name(path)
    top = mod.split(".")[0]
    bad = []
    for line, name in _imports(path):
        other = name.split(".")[0]
        if other not in PACKAGES:
            continue
        if other not in ALLOWED_PACKAGES[top]:
            bad.append(f"line {line}: {name} ({top} imports nothing of {other})")
        elif top == "fta_hil" and other == "fta_hil":
            mine, theirs = _layer(mod), _layer(name)
            assert mine is not None and theirs is not None
            if theirs > mine:
                bad.append(f"line {line}: {name} (layer {theirs}) from layer {mine}")
    assert not bad, f"{mod} imports upward:\n" + "\n".join(bad)

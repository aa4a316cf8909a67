"""Compiled hot path: which modules run as mypyc-compiled C extensions, and the way back to
pure Python.

The hot modules (everything one agent does per tick: the firmware step, the plant, the MAVLink
codec, the UDP links, the vehicle and the offboard link) are ordinary, fully typed Python. Which
ones they are is the build's business: ``pyproject.toml`` lists them (``[tool.fta-hil]
hot-modules``), ``pip install`` compiles them with mypyc when it can (``setup.py``; the way mypy
and black ship) and writes the list into its record beside this file (:data:`SOURCES_FILE`),
which is where this guard reads it (:data:`HOT_MODULES`): no record, nothing compiled. The same
source, about 45 % less CPU per agent-tick (``fta-hil bench fleet`` measures both side by side).
Nothing else changes: the firmware's source still runs unchanged under MicroPython, and the
pure-Python modules are always there.

Pure Python is used instead, for all of these modules together (compiled modules call each
other directly, so a mix is not allowed), when

* ``FTA_HIL_PURE_PYTHON=1`` is set (at install time it skips the compilation, at run time it
  ignores a compiled build), or
* a module's source changed after it was compiled (an editable install being worked on): a
  stale build would silently run the old code, so it is ignored with a warning until
  ``pip install -e .`` compiles again.

This switch works when it is imported before any of the hot modules: ``bridge`` and
``fta_hil`` import it first thing (``firmware_model`` cannot: it imports only ``math``,
``array`` and ``struct``).
"""

from __future__ import annotations

import hashlib
import importlib.abc
import importlib.machinery
import importlib.util
import json
import os
import sys
import warnings
from pathlib import Path
from types import ModuleType
from typing import Any

__all__ = ["ENV_PURE", "HOT_MODULES", "SOURCES_FILE", "environ", "run_python", "source_digest",
           "status"]

#: Set to 1 (or any value but 0 / empty): pure Python, at install time and at run time.
ENV_PURE = "FTA_HIL_PURE_PYTHON"

#: Written by ``setup.py`` beside this file after a successful compilation: the compiled
#: modules (in the order ``pyproject.toml`` lists them), each with the SHA-256 of its source.
SOURCES_FILE = "_compiled_sources.json"

_ROOT = Path(__file__).resolve().parent.parent  # the directory holding the three packages


def _read_record() -> dict[str, str] | None:
    """The build's record (module name -> SHA-256 of the source it was compiled from), or None
    when there is none or it is unreadable."""
    try:
        rec = json.loads(Path(__file__).with_name(SOURCES_FILE).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or not all(isinstance(k, str) and isinstance(v, str)
                                            for k, v in rec.items()):
        return None
    return rec


def _listed_in_pyproject() -> tuple[str, ...]:
    """``[tool.fta-hil] hot-modules`` of the source tree's ``pyproject.toml`` (a checkout or an
    editable install); ``()`` where there is none (an installed wheel: it always has a record
    when it has extensions)."""
    try:
        text = (_ROOT / "pyproject.toml").read_text()
    except OSError:
        return ()
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover - Python 3.10
        import tomli as tomllib
    try:
        mods = tomllib.loads(text)["tool"]["fta-hil"]["hot-modules"]
    except (ValueError, KeyError, TypeError):
        return ()
    return tuple(str(m) for m in mods)


_RECORD = _read_record()

#: The modules the build compiled, as its record lists them; without a record (nothing was
#: compiled, or the record was lost), the list of ``pyproject.toml``, so that extensions left
#: without their record are still refused (a test keeps the two lists equal).
HOT_MODULES: tuple[str, ...] = tuple(_RECORD) if _RECORD is not None else _listed_in_pyproject()


def _source(name: str) -> Path:
    return _ROOT.joinpath(*name.split(".")).with_suffix(".py")


def _extension(name: str) -> Path | None:
    base = _ROOT.joinpath(*name.split("."))
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        p = base.with_name(base.name + suffix)
        if p.exists():
            return p
    return None


def source_digest(path: Path) -> str:
    """SHA-256 (hex) of a source file, as ``setup.py`` records it."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _pure_requested() -> bool:
    return os.environ.get(ENV_PURE, "") not in ("", "0")


def environ(pure: bool) -> dict[str, str]:
    """This process's environment for a child that runs the hot path as installed
    (``pure=False``) or as pure Python (``pure=True``)."""
    env = {k: v for k, v in os.environ.items() if k != ENV_PURE}
    if pure:
        env[ENV_PURE] = "1"
    return env


def run_python(code: str, *args: str, pure: bool, timeout: float = 600) -> Any:
    """Run ``code`` in a fresh interpreter on the chosen build (see :func:`environ`), with
    ``args`` as ``sys.argv[1:]``; return the JSON value its last line of output holds. A
    failing child raises ``RuntimeError`` with the end of its stderr."""
    import subprocess

    p = subprocess.run([sys.executable, "-c", code, *args], env=environ(pure),
                       capture_output=True, text=True, timeout=timeout, check=False)
    if p.returncode != 0:
        raise RuntimeError(f"child Python failed ({'pure' if pure else 'as installed'}): "
                           f"{p.stderr[-1000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def _stale() -> list[str]:
    """The hot modules whose source no longer matches the compiled build (or all of them when
    the record of the build is missing or unreadable)."""
    if _RECORD is None:
        return list(HOT_MODULES)
    out = []
    for name in HOT_MODULES:
        try:
            if _RECORD.get(name) != source_digest(_source(name)):
                out.append(name)
        except OSError:
            out.append(name)
    return out


class _SourceFirst(importlib.abc.MetaPathFinder):
    """Loads the hot modules from their ``.py`` files although a compiled one sits beside
    them (the normal path finder prefers the extension)."""

    def find_spec(self, fullname: str, path: Any = None, target: ModuleType | None = None
                  ) -> importlib.machinery.ModuleSpec | None:
        if fullname not in HOT_MODULES:
            return None
        src = _source(fullname)
        if not src.exists():
            return None
        return importlib.util.spec_from_file_location(fullname, src)


_REASON = "not compiled"


def _decide() -> None:
    """Run once, at import: use the compiled build, or fall back to pure Python (all modules)."""
    global _REASON
    built = [n for n in HOT_MODULES if _extension(n) is not None]
    if not built:
        _REASON = f"not compiled (no build; {ENV_PURE} at install time, or no C compiler)"
        return
    why = ""
    if _pure_requested():
        why = f"{ENV_PURE} is set"
    else:
        stale = _stale()
        missing = [n for n in HOT_MODULES if n not in built]
        if missing:
            why = "compiled build incomplete: " + ", ".join(missing) + " not built"
        elif stale:
            why = ("sources changed since they were compiled: " + ", ".join(stale)
                   + " (`pip install -e .` compiles them again)")
            warnings.warn(f"fta-hil: running pure Python, {why}", RuntimeWarning, stacklevel=3)
    if not why:
        _REASON = "compiled (mypyc)"
        return
    loaded = [n for n in HOT_MODULES if n in sys.modules]
    if loaded:  # too late to switch these: say so rather than mix silently
        warnings.warn("fta-hil: cannot switch to pure Python, already imported: " + ", ".join(loaded),
                      RuntimeWarning, stacklevel=3)
    if not any(isinstance(f, _SourceFirst) for f in sys.meta_path):
        sys.meta_path.insert(0, _SourceFirst())
    _REASON = "pure Python: " + why


def status() -> dict[str, Any]:
    """Whether the hot path runs compiled: ``{"compiled": bool, "reason": str, "modules":
    {name: "compiled" | "pure" | "compiled, not imported" | "source, not imported"}}``. An
    imported module counts as compiled when it is an extension module; nothing is imported
    here (``bridge`` imports nothing of ``fta_hil``)."""
    ext = tuple(importlib.machinery.EXTENSION_SUFFIXES)
    use_build = _REASON.startswith("compiled")
    mods: dict[str, str] = {}
    for name in HOT_MODULES:
        m = sys.modules.get(name)
        if m is not None:
            mods[name] = "compiled" if str(getattr(m, "__file__", "") or "").endswith(ext) else "pure"
        else:
            built = use_build and _extension(name) is not None
            mods[name] = "compiled, not imported" if built else "source, not imported"
    compiled = bool(mods) and all(v.startswith("compiled") for v in mods.values())
    reason = _REASON
    if use_build and not compiled:
        reason = "compiled build, but some modules were imported as pure Python"
    return {"compiled": compiled, "reason": reason, "modules": mods}


_decide()

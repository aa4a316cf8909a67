"""Build hook: compiles the per-tick hot path with mypyc when it can (see ``bridge/accel.py``).

Everything else about the package is in ``pyproject.toml``. The compiled modules are the same
typed Python sources, turned into C extensions; when compiling is not possible (no C compiler,
mypyc failing) or not wanted (``FTA_HIL_PURE_PYTHON=1``), the build goes on as pure Python and
says so. ``fta-hil --version`` tells which one is installed.
"""

from __future__ import annotations

import ast
import hashlib
import json
import os
import sys
from pathlib import Path
from typing import Any

from setuptools import setup
from setuptools.command.build_ext import build_ext

HERE = Path(__file__).resolve().parent
ENV_PURE = "FTA_HIL_PURE_PYTHON"
RECORD = Path("bridge") / "_compiled_sources.json"


def _note(msg: str) -> None:
    print(f"fta-hil build: {msg}", file=sys.stderr)


def hot_modules() -> list[str]:
    """``bridge.accel.HOT_MODULES``, read without importing the package."""
    tree = ast.parse((HERE / "bridge" / "accel.py").read_text())
    for node in tree.body:
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and node.target.id == "HOT_MODULES" and node.value is not None):
            return [str(m) for m in ast.literal_eval(node.value)]
    raise RuntimeError("bridge/accel.py: HOT_MODULES not found")


def _source(name: str) -> Path:
    return Path(*name.split(".")).with_suffix(".py")


def ext_modules() -> list[Any]:
    if set(sys.argv[1:2]) & {"egg_info", "dist_info"}:
        return []  # metadata only (pip asks for it before it builds): no need to type-check
    if os.environ.get(ENV_PURE, "") not in ("", "0"):
        _note(f"{ENV_PURE} is set: pure Python")
        return []
    try:
        from mypyc.build import mypycify
    except ImportError:
        _note("mypyc not available: pure Python")
        return []
    os.chdir(HERE)  # mypyc wants the sources relative to the project
    try:
        exts = mypycify(["--ignore-missing-imports", *(str(_source(m)) for m in hot_modules())],
                        opt_level="3")
    except (Exception, SystemExit) as e:  # mypyc reports type errors by exiting
        _note(f"mypyc failed ({e!r}): pure Python")
        return []
    for ext in exts:
        # a*b + c stays two roundings (no fused multiply-add) on every CPU: the compiled plant
        # and firmware stay bit for bit equal to the pure-Python and numpy versions
        ext.extra_compile_args = [*ext.extra_compile_args, "-ffp-contract=off"]
    return exts


class OptionalBuildExt(build_ext):
    """Builds the compiled hot path, or nothing: a failed compilation leaves no extension
    behind (a partial build would be refused at import anyway), and the install goes on."""

    def run(self) -> None:
        if not self.extensions:
            return
        try:
            super().run()
        except Exception as e:
            _note(f"compiling failed ({e!r}): pure Python")
            for path in self.get_outputs():
                Path(path).unlink(missing_ok=True)
            return
        record = {m: hashlib.sha256((HERE / _source(m)).read_bytes()).hexdigest() for m in hot_modules()}
        base = HERE if self.inplace else Path(self.build_lib)
        (base / RECORD).write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
        if not self.inplace:
            self._record_file = str(base / RECORD)
        _note(f"compiled {len(record)} modules with mypyc")

    def get_outputs(self) -> list[str]:
        out = list(super().get_outputs())
        rec = getattr(self, "_record_file", None)
        return [*out, rec] if rec else out


setup(ext_modules=ext_modules(), cmdclass={"build_ext": OptionalBuildExt})

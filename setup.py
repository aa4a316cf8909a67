"""Build hook: compiles the per-tick hot path with mypyc when it can (see ``bridge/accel.py``).

Everything else about the package is in ``pyproject.toml``, the list of hot modules too
(``[tool.fta-hil] hot-modules``). The compiled modules are the same typed Python sources, turned
into C extensions; when compiling is not possible (no C compiler, mypyc failing) or not wanted
(``FTA_HIL_PURE_PYTHON=1``), the build goes on as pure Python and says so. ``fta-hil --version``
tells which one is installed.

mypyc writes one C file per module (``multi_file``), and the C files are compiled on every core
at once: the extensions side by side (``build_ext``'s ``parallel``) and, within the shared
library that holds the modules, its C files side by side, the largest first.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from setuptools import setup
from setuptools.command.build_ext import build_ext

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

HERE = Path(__file__).resolve().parent
ENV_PURE = "FTA_HIL_PURE_PYTHON"
RECORD = Path("bridge") / "_compiled_sources.json"


def _note(msg: str) -> None:
    print(f"fta-hil build: {msg}", file=sys.stderr)


def hot_modules() -> list[str]:
    """``[tool.fta-hil] hot-modules`` of ``pyproject.toml``: the modules mypyc compiles."""
    table = tomllib.loads((HERE / "pyproject.toml").read_text())["tool"]["fta-hil"]
    return [str(m) for m in table["hot-modules"]]


def _source(name: str) -> Path:
    return Path(*name.split(".")).with_suffix(".py")


def _jobs() -> int:
    """C compilers run at once: one per core this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


# The type analysis mypyc compiles from. Not `mypy`'s strict configuration (`mypy` checks the
# whole tree, in CI): the modules the hot ones import from firmware_model, bridge and
# fta_hil.errors (stdlib only) are analysed for their types but not reported on; every other
# import (fta_hil's numpy modules, pymavlink, numpy itself) is taken as Any. Following numpy's
# stubs costs 40 s of a 47 s analysis and types nothing the compiled code runs on.
MYPYC_CONFIG = """\
[mypy]
ignore_missing_imports = True
follow_imports = skip

[mypy-firmware_model.*,bridge.*,fta_hil.errors]
follow_imports = silent
"""


def _mypyc_config() -> Path:
    path = HERE / "build" / "mypyc.ini"
    path.parent.mkdir(exist_ok=True)
    path.write_text(MYPYC_CONFIG)
    return path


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
        exts = mypycify(["--config-file", str(_mypyc_config()), *(str(_source(m)) for m in hot_modules())],
                        opt_level="3", multi_file=True)
    except (Exception, SystemExit) as e:  # mypyc reports type errors by exiting
        _note(f"mypyc failed ({e!r}): pure Python")
        return []
    for ext in exts:
        # a*b + c stays two roundings (no fused multiply-add) on every CPU: the compiled plant
        # and firmware stay bit for bit equal to the pure-Python and numpy versions
        ext.extra_compile_args = [*ext.extra_compile_args, "-ffp-contract=off"]
    return exts


def _parallel(compiler: Any, jobs: int) -> None:
    """Let ``compiler`` run up to ``jobs`` commands at once: ``compile`` hands each source to a
    thread (largest first: the longest one sets the wall time), and every command it spawns,
    compiling or linking, from any thread, waits for one of ``jobs`` slots."""
    serial_compile: Callable[..., list[str]] = compiler.compile
    serial_spawn: Callable[..., None] = compiler.spawn
    slots = threading.BoundedSemaphore(jobs)

    def spawn(cmd: list[str], **kwargs: Any) -> None:
        with slots:
            serial_spawn(cmd, **kwargs)

    def compile(sources: list[str], *args: Any, **kwargs: Any) -> list[str]:
        if len(sources) < 2:
            return serial_compile(sources, *args, **kwargs)
        order = sorted(sources, key=lambda s: -os.path.getsize(s) if os.path.exists(s) else 0)
        with ThreadPoolExecutor(max_workers=jobs) as pool:
            futures = [pool.submit(serial_compile, [s], *args, **kwargs) for s in order]
            try:
                done = {s: f.result() for s, f in zip(order, futures, strict=True)}
            except BaseException:  # the first failure ends the build: nothing more is started
                for f in futures:
                    f.cancel()
                raise
        return [obj for s in sources for obj in done[s]]

    compiler.spawn = spawn
    compiler.compile = compile


class OptionalBuildExt(build_ext):
    """Builds the compiled hot path, or nothing: a failed compilation leaves no extension
    behind (a partial build would be refused at import anyway), and the install goes on."""

    def finalize_options(self) -> None:
        super().finalize_options()
        if not self.parallel:
            self.parallel = _jobs()

    def build_extensions(self) -> None:
        jobs = _jobs() if self.parallel is True or not self.parallel else int(self.parallel)
        _parallel(self.compiler, jobs)
        _note(f"compiling {len(self.extensions)} extensions, {jobs} compilers at once")
        super().build_extensions()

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
        # the record of the build: which modules were compiled (in the order pyproject.toml
        # lists them) and from which sources; bridge/accel.py reads both at import
        record = {m: hashlib.sha256((HERE / _source(m)).read_bytes()).hexdigest() for m in hot_modules()}
        base = HERE if self.inplace else Path(self.build_lib)
        (base / RECORD).write_text(json.dumps(record, indent=1) + "\n")
        if not self.inplace:
            self._record_file = str(base / RECORD)
        _note(f"compiled {len(record)} modules with mypyc")

    def get_outputs(self) -> list[str]:
        out = list(super().get_outputs())
        rec = getattr(self, "_record_file", None)
        return [*out, rec] if rec else out


setup(ext_modules=ext_modules(), cmdclass={"build_ext": OptionalBuildExt})

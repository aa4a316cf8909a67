"""The ``fta-hil`` command line: one module per command, each with its options
(``add_parser``) next to its handler (``run``); :data:`COMMANDS` lists them in help order.

Adding a command: a module here with ``add_parser(sub)`` and ``run(args, parser) -> int``, and
one entry in :data:`COMMANDS`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from types import ModuleType

from fta_hil.cli import (
    agent,
    bench,
    check,
    fleet,
    gcs_bridge,
    join,
    params,
    report,
    router,
    simulate,
    view,
)
from fta_hil.cli.args import VersionAction, subparser
from fta_hil.errors import FtaHilError

__all__ = ["COMMANDS", "build_parser", "main", "subparser"]

#: Command name -> its module, in the order ``fta-hil --help`` lists them.
COMMANDS: dict[str, ModuleType] = {
    "simulate": simulate,
    "fleet": fleet,
    "agent": agent,
    "router": router,
    "join": join,
    "report": report,
    "gcs-bridge": gcs_bridge,
    "view": view,
    "params": params,
    "check": check,
    "bench": bench,
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fta-hil",
        description="Finite-time attitude synchronization: simulate the paper's protocols, "
        "check its theorems, benchmark the simulator.",
    )
    p.add_argument("--version", action=VersionAction, nargs=0,
                   help="show the version and whether the hot path is compiled, and exit")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for mod in COMMANDS.values():
        mod.add_parser(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    a = parser.parse_args(argv)
    mod = COMMANDS.get(a.command)
    if mod is None:
        parser.print_help()
        return 2
    try:
        if hasattr(mod, "reparse"):  # a command whose defaults come from a file (fleet --spec)
            a = mod.reparse(parser, argv, a)
        rc: int = mod.run(a, parser)
        return rc
    except FtaHilError as e:
        print(f"fta-hil: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fta-hil: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `fta-hil params | head`
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0

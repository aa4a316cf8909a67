"""Argument types shared by the commands: each names the option, the value and what is
allowed."""

from __future__ import annotations

import argparse
import math

import fta_hil

__all__ = ["VersionAction", "agent_list", "host_arg", "int_in", "nonneg_float", "positive_float",
           "subparser"]


def _finite_float(name: str, *, strict: bool) -> type:
    """A float option that must be finite and > 0 (``strict``) or >= 0."""
    allowed = f"a finite number {'>' if strict else '>='} 0"

    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} = {text!r} is not a number; "
                                             f"allowed: {allowed}") from None
        if not math.isfinite(v) or v < 0 or (strict and v == 0):
            raise argparse.ArgumentTypeError(f"{name} = {text!r}; allowed: {allowed}")
        return v

    conv.__name__ = name
    return conv  # type: ignore[return-value]


def positive_float(name: str) -> type:
    """Option ``name``: a finite number > 0."""
    return _finite_float(name, strict=True)


def nonneg_float(name: str) -> type:
    """Option ``name``: a finite number >= 0."""
    return _finite_float(name, strict=False)


def int_in(name: str, lo: int, hi: int | None = None) -> type:
    allowed = f"an integer >= {lo}" if hi is None else f"an integer in [{lo}, {hi}]"

    def conv(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} = {text!r}; allowed: {allowed}") from None
        if v < lo or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"{name} = {text!r}; allowed: {allowed}")
        return v

    conv.__name__ = name
    return conv  # type: ignore[return-value]


def host_arg(name: str) -> type:
    """Option ``name``: an IP literal, unicast (:func:`bridge.net.check_host`)."""
    from bridge.net import check_host

    def conv(text: str) -> str:
        try:
            return check_host(name, text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    conv.__name__ = name
    return conv  # type: ignore[return-value]


def agent_list(text: str) -> list[int]:
    if text.strip() == "":
        return []
    try:
        return [int(t) for t in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--lipschitz-agents = {text!r}; allowed: comma-separated 0-based agent indices"
        ) from None


class VersionAction(argparse.Action):
    """``fta-hil X.Y.Z (compiled: yes)``, as mypy prints it: whether the per-tick hot path
    runs as mypyc-compiled modules (see :mod:`bridge.accel`); the reason when it does not."""

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: object, option_string: str | None = None) -> None:
        from bridge.accel import status

        st = status()
        how = "yes" if st["compiled"] else f"no: {st['reason']}"
        print(f"fta-hil {fta_hil.__version__} (compiled: {how})")
        parser.exit()


def subparser(parser: argparse.ArgumentParser, name: str) -> argparse.ArgumentParser:
    for act in parser._actions:
        if isinstance(act, argparse._SubParsersAction):
            sp = act.choices[name]
            assert isinstance(sp, argparse.ArgumentParser)
            return sp
    raise KeyError(name)

"""Helpers shared by the tests: the repository root, free ports, waiting on a condition, and
subprocesses that are reaped even when a test fails."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")

#: The repository root (where pyproject.toml, docs/ and the three packages are).
ROOT = Path(__file__).resolve().parents[1]


def until(cond: Callable[[], T], timeout: float = 5.0, what: str = "condition") -> T:
    """Poll ``cond`` (which does the work that makes progress, e.g. a ``poll()``, or watches
    another thread's) until it returns something truthy, and return that; fail after
    ``timeout`` s. A counted condition to wait on, instead of a sleep."""
    deadline = time.monotonic() + timeout
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.001)

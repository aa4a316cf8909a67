"""Helpers shared by the tests: the repository root, free ports, waiting on a condition, and
subprocesses that are reaped even when a test fails."""

from __future__ import annotations

from pathlib import Path

#: The repository root (where pyproject.toml, docs/ and the three packages are).
ROOT = Path(__file__).resolve().parents[1]

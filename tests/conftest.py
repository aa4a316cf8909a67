"""Imports ``bridge.accel`` before any test module imports a hot module, so the choice between
the compiled hot path and pure Python (``FTA_HIL_PURE_PYTHON``) covers every test."""

from __future__ import annotations

import importlib
import os

import pytest

from bridge import accel


def pytest_report_header(config: pytest.Config) -> str:
    st = accel.status()
    return f"fta-hil hot path: {'compiled' if st['compiled'] else st['reason']}"


def pytest_sessionstart(session: pytest.Session) -> None:
    if os.environ.get(accel.ENV_PURE, "") not in ("", "0"):
        for name in accel.HOT_MODULES:
            importlib.import_module(name)
        st = accel.status()
        if st["compiled"] or set(st["modules"].values()) != {"pure"}:
            raise pytest.UsageError(f"{accel.ENV_PURE} is set but the hot path is not pure: {st}")

"""Fixtures of the fleet tests."""

from __future__ import annotations

import signal
from collections.abc import Iterator

import pytest


@pytest.fixture
def sigint_default() -> Iterator[None]:
    """Processes started during the test get SIGINT's default disposition, however pytest was
    started: a background job of a non-interactive shell (``bash .ci/run &``, a CI runner's
    step) inherits SIGINT *ignored*, Python then keeps ignoring it, and so would every
    ``fta-hil fleet`` it starts, so a test's Ctrl-C would reach no one. A Python handler here
    (pytest's main thread) becomes SIG_DFL in the children's exec."""
    before = signal.getsignal(signal.SIGINT)
    if before == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        if before == signal.SIG_IGN:
            signal.signal(signal.SIGINT, signal.SIG_IGN)

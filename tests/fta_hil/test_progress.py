"""Progress bars (fta_hil/progress.py): on a terminal and past their delay only, never on stdout.

The command-line tests run a real-time fleet of 1.5 s (150 ticks) as a real subprocess, once
with stderr on a pseudo-terminal (``os.openpty``), once on a pipe; stdout is a pipe both times
and holds the table alone.
"""

from __future__ import annotations

import contextlib
import os
import re
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import IO

from fta_hil.progress import Progress, active
from tests.helpers import FTA_HIL, ROOT, free_fleet_ports, reaped

_BAR = re.compile(r"(\d+)/150 ticks misses (\d+)")


@contextlib.contextmanager
def _terminal() -> Iterator[tuple[int, IO[str]]]:
    """A pseudo-terminal: its master fd (to read what was drawn) and its slave as a stream."""
    master, slave = os.openpty()
    os.set_blocking(master, False)
    stream = os.fdopen(slave, "w", encoding="utf-8")
    try:
        yield master, stream
    finally:
        stream.close()
        os.close(master)


def _drawn(master: int) -> str:
    out = b""
    with contextlib.suppress(BlockingIOError):
        while chunk := os.read(master, 65536):
            out += chunk
    return out.decode("utf-8", errors="replace")


def test_a_bar_shows_on_a_terminal_once_its_delay_has_passed() -> None:
    with _terminal() as (master, tty):
        quick = Progress("quick", 10.0, unit="steps", stream=tty, delay=3600.0)
        assert quick.enabled and active() is quick
        quick.update(5.0)
        quick.close(completed=True)
        assert not quick.shown and active() is None and _drawn(master) == ""
        with Progress("long", 10.0, unit="steps", stream=tty, delay=0.0) as bar:
            bar.update(4.0, note="half way")  # past its delay: drawn now
            assert bar.shown
            with Progress("inner", 3.0, unit="cases", stream=tty, delay=0.0) as inner:
                inner.update(1.0)
                assert active() is inner
            assert active() is bar
        text = _drawn(master)
    assert "long" in text and "4/10 steps" in text and "half way" in text
    assert "inner" in text and "/3 cases" in text  # a row of its own while it ran
    assert "10/10 steps" in text  # closed as completed: drawn full


def test_no_bar_on_a_pipe() -> None:
    r, w = os.pipe()
    os.set_blocking(r, False)
    with os.fdopen(w, "w") as stream, Progress("piped", 10.0, unit="steps", stream=stream,
                                               delay=0.0) as bar:
        bar.update(5.0)
        assert not bar.enabled and not bar.shown and active() is None
    with contextlib.suppress(BlockingIOError):
        assert os.read(r, 100) == b""  # EOF: not a byte was written
    os.close(r)


def _fleet(out: Path) -> list[str]:
    off, gcs = free_fleet_ports(3)
    return [*FTA_HIL, "fleet", "--mode", "realtime", "--duration", "1.5", "--no-plots",
            "--no-tlog", "--port-offset", str(off), "--gcs-port", str(gcs), "--out", str(out)]


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("FORCE_COLOR", "TTY_COMPATIBLE",
                                                             "NO_COLOR")}
    return dict(env, TERM="xterm", COLUMNS="120")


def test_fleet_on_a_terminal_shows_ticks_and_misses_as_it_runs(tmp_path: Path) -> None:
    master, slave = os.openpty()
    try:
        proc = subprocess.Popen(_fleet(tmp_path / "run"), cwd=ROOT, stdin=subprocess.DEVNULL,
                                stdout=subprocess.PIPE, stderr=slave, env=_env(),
                                start_new_session=True)
        os.close(slave)
        drawn = b""
        with reaped(proc):
            while True:  # until the child's side closes (EIO), i.e. it exited
                try:
                    chunk = os.read(master, 65536)
                except OSError:
                    break
                if not chunk:
                    break
                drawn += chunk
            assert proc.stdout is not None
            stdout = proc.stdout.read().decode()
            assert proc.wait(timeout=60) == 0, stdout
    finally:
        os.close(master)
    text = drawn.decode("utf-8", errors="replace")
    frames = [(int(t), int(m)) for t, m in _BAR.findall(text)]
    ticks = [t for t, _ in frames]
    # redrawn as the run went: counts below the end, rising, then the end
    assert len(set(ticks)) >= 3 and ticks == sorted(ticks) and ticks[-1] == 150, text
    assert any(t < 150 for t in ticks)
    # the bar's last misses are the table's; and none of the bar went to stdout
    misses = re.search(r"deadline misses\s+(\d+) ", stdout)
    assert misses is not None and frames[-1][1] == int(misses.group(1))
    assert "/150 ticks" not in stdout and "\x1b[" not in stdout and "━" not in stdout


def test_fleet_on_a_pipe_shows_no_bar(tmp_path: Path) -> None:
    proc = subprocess.run(_fleet(tmp_path / "run"), cwd=ROOT, capture_output=True, text=True,
                          env=_env(), timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert "deadline misses" in proc.stdout
    assert "/150 ticks" not in proc.stderr and "\x1b[" not in proc.stderr and "━" not in proc.stderr

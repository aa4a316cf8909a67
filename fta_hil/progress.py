"""Progress on long work: a bar per run on stderr (rich), for a person watching a terminal.

``Progress(label, total, unit=...)`` is one row of the process's one live display. It appears
only when its stream (stderr) is a terminal and once the run has lasted :data:`DELAY_S`
(a second): a quick run, a pipe, a file, CI logs and pytest's capture see nothing, and not a
byte of it goes to stdout (which tests and scripts parse). Rows nest: a run started while
another shows (a fleet inside a benchmark) gets a row below it, removed when it ends; the
outermost row stays on screen with its final state, as tqdm's and rich's bars do.

While a row shows, what the program prints to stderr, and to stdout when stdout is the same
terminal, goes out above the bar (rich's redirection) instead of through it.

Uses: ``simulate`` and ``check theorem`` (the simulator's fraction callback: call the object
with a fraction), ``fleet`` (ticks, and in real time the deadline misses so far:
:class:`fta_hil.fleet.record.FleetProgress`), every benchmark (a row per ``bench`` command, its
steps on a row of their own, each named as it runs: :func:`track`) and the fuzzers (one step per target).
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sized
from types import TracebackType
from typing import IO, TYPE_CHECKING, TypeVar

if TYPE_CHECKING:
    from rich.progress import Progress as RichProgress
    from rich.progress import TaskID

__all__ = ["DELAY_S", "Progress", "active", "track"]

#: a run shows its bar once it has lasted this long (s)
DELAY_S = 1.0

T = TypeVar("T")


def _is_terminal(stream: IO[str]) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def _same_terminal(a: IO[str], b: IO[str]) -> bool:
    """Whether ``a`` and ``b`` are the same terminal (stdout's lines may then go above the bar)."""
    try:
        return _is_terminal(a) and os.path.samestat(os.fstat(a.fileno()), os.fstat(b.fileno()))
    except (AttributeError, OSError, ValueError):
        return False


class _Display:
    """The process's one live display (a rich Progress) and the rows open in it, innermost last."""

    def __init__(self) -> None:
        self.lock = threading.RLock()
        self.rich: RichProgress | None = None
        self.stream: IO[str] | None = None
        self.open: list[Progress] = []

    def start(self, stream: IO[str]) -> RichProgress:
        from rich.console import Console
        from rich.progress import BarColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn
        from rich.progress import Progress as RichProgress

        if self.rich is None:
            console = Console(file=stream, force_terminal=True)
            self.rich = RichProgress(
                TextColumn("{task.description}"), BarColumn(bar_width=30),
                TextColumn("{task.fields[count]}"), TextColumn("{task.fields[note]}"),
                TimeElapsedColumn(), TextColumn("eta"), TimeRemainingColumn(),
                console=console, redirect_stdout=_same_terminal(sys.stdout, stream),
                redirect_stderr=True, refresh_per_second=8)
            self.stream = stream
            self.rich.start()
        return self.rich

    def stop(self) -> None:
        if self.rich is not None:
            self.rich.stop()
            self.rich = None
            self.stream = None


_DISPLAY = _Display()


class Progress:
    """One run's row: ``total`` units (None: unknown; a fraction callback then counts 0..1),
    ``unit`` named in its count (``"ticks"``; None: a percentage). Update it with
    :meth:`update` (absolute), :meth:`advance`, or call it with a fraction done (the
    simulator's ``progress`` callback); :meth:`close` it (or use it as a context manager).

    ``stream``: default stderr; ``enabled``: default whether ``stream`` is a terminal;
    ``delay``: it appears once the run has lasted this long (s)."""

    def __init__(self, label: str, total: float | None = None, *, unit: str | None = None,
                 stream: IO[str] | None = None, enabled: bool | None = None,
                 delay: float = DELAY_S) -> None:
        self.label = label
        self.total = total
        self.unit = unit
        self.stream: IO[str] = stream if stream is not None else sys.stderr
        self.enabled = _is_terminal(self.stream) if enabled is None else enabled
        self.done = 0.0
        self.note_text = ""
        self.closed = False
        self.t0 = time.monotonic()
        self.delay = delay
        self._task: TaskID | None = None
        self._timer: threading.Timer | None = None
        if self.enabled:
            with _DISPLAY.lock:
                _DISPLAY.open.append(self)
            self._timer = threading.Timer(delay, self._show)
            self._timer.daemon = True
            self._timer.start()

    @property
    def shown(self) -> bool:
        """Whether the row is on screen (it was enabled, and the run lasted the delay)."""
        return self._task is not None

    def _count(self) -> str:
        if self.total is None:
            return f"{self.done:.0f} {self.unit}" if self.unit else ""
        if self.unit:
            return f"{self.done:.0f}/{self.total:.0f} {self.unit}"
        return f"{100.0 * self.done / self.total:5.1f}%" if self.total else ""

    def _show(self) -> None:
        with _DISPLAY.lock:
            if self.closed or self._task is not None:
                return
            rich = _DISPLAY.start(self.stream)
            self._task = rich.add_task(self.label, total=self.total, completed=self.done,  # type: ignore[arg-type]
                                       count=self._count(), note=self.note_text)
            for task in rich.tasks:  # its clock from the run's start, not from the bar's
                if task.id == self._task:
                    task.start_time = self.t0
            rich.refresh()  # on screen now, not at the next tick of rich's refresh thread

    def _refresh(self) -> None:
        if not self.enabled:
            return
        with _DISPLAY.lock:
            if self._task is None:
                if self.closed or time.monotonic() - self.t0 < self.delay:
                    return
                self._show()
                return
            assert _DISPLAY.rich is not None
            _DISPLAY.rich.update(self._task, total=self.total, completed=self.done,
                                 count=self._count(), note=self.note_text)

    def update(self, done: float | None = None, *, total: float | None = None,
               note: str | None = None) -> None:
        """``done`` units so far (and a new ``total``, a ``note`` shown after the count)."""
        if total is not None:
            self.total = total
        if done is not None:
            self.done = done
        if note is not None:
            self.note_text = note
        self._refresh()

    def advance(self, units: float = 1.0, *, note: str | None = None) -> None:
        """``units`` more done."""
        self.update(self.done + units, note=note)

    def __call__(self, fraction: float) -> None:
        """A fraction done (0..1) of the whole: the simulator's ``progress`` callback."""
        self.update(fraction * (self.total if self.total is not None else 1.0))

    def close(self, *, completed: bool = False) -> None:
        """The run is over (``completed``: it finished, the bar is drawn full). The outermost
        row stays on screen as it ended; a nested one is removed."""
        if self.closed:
            return
        if self._timer is not None:
            self._timer.cancel()
        if not self.enabled:
            self.closed = True
            return
        with _DISPLAY.lock:
            if completed and self.total is not None:
                self.done = self.total
            self._refresh()
            self.closed = True
            if self in _DISPLAY.open:
                _DISPLAY.open.remove(self)
            rich = _DISPLAY.rich
            if rich is not None and self._task is not None and _DISPLAY.open:
                rich.remove_task(self._task)  # a nested row: gone with its run
            if not _DISPLAY.open:
                _DISPLAY.stop()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close(completed=exc is None)


def active() -> Progress | None:
    """The innermost row open in this process (None: none, or not on a terminal)."""
    with _DISPLAY.lock:
        return _DISPLAY.open[-1] if _DISPLAY.open else None


def track(items: Iterable[T], label: str, *, total: int | None = None,
          describe: Callable[[T], str] | None = None) -> Iterator[T]:
    """Iterate ``items`` on a row of their own (``label``; nested below an open row, and
    removed with the loop): ``total`` (default ``len(items)``) steps, ``describe(item)``, if
    given, its note while it runs."""
    if total is None and isinstance(items, Sized):
        total = len(items)
    with Progress(label, None if total is None else float(total), unit="steps") as p:
        for k, item in enumerate(items):
            p.update(float(k), note=describe(item) if describe is not None else None)
            yield item

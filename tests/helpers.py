"""Helpers shared by the tests: the repository root, free ports, waiting on a condition, and
subprocesses that are reaped even when a test fails.

The suite runs on several cores (pytest-xdist: ``-n 2`` in pyproject.toml), so nothing here
hands out a fixed or seeded port: two tests, or two engineers' suites on one machine, must not
pick the same one. Ports are bound (and released) to check they were free a moment ago.
"""

from __future__ import annotations

import contextlib
import os
import random
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")

#: The repository root (where pyproject.toml, docs/ and the three packages are).
ROOT = Path(__file__).resolve().parents[1]

#: ``fta-hil`` as a user types it: the console script next to this interpreter, else the module.
_SCRIPT = Path(sys.executable).with_name("fta-hil")
FTA_HIL: list[str] = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "fta_hil.cli"]

# ----------------------------------------------------------------------------- free ports


def _free_port(kind: socket.SocketKind) -> int:
    from fta_hil.fleet.spec import free_port

    return free_port(int(kind))  # below the kernel's ephemeral ports (see there)


def free_udp_port() -> int:
    """A UDP port free on 127.0.0.1 a moment ago (below the kernel's ephemeral ports)."""
    return _free_port(socket.SOCK_DGRAM)


def free_tcp_port() -> int:
    """A TCP port free on 127.0.0.1 a moment ago (below the kernel's ephemeral ports)."""
    return _free_port(socket.SOCK_STREAM)


def udp_port_is_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


#: Vehicle ``i`` of ``fta-hil fleet --port-offset OFF`` (up to 10 agents) binds UDP
#: ``base + OFF + i`` for each of these bases (offboard vehicle side, offboard controller
#: side, ground-station local): see ``fta_hil.fleet.spec.PortPlan.for_fleet``.
FLEET_PORT_BASES = (14580, 14540, 18570)


def free_fleet_ports(n: int = 10) -> tuple[int, int]:
    """``(port_offset, gcs_port)`` for ``fta-hil fleet`` of up to ``n`` (<= 10) agents: every
    UDP port it will bind on 127.0.0.1, and the ground-station port, were free a moment ago.
    Unseeded on purpose (see the module's docstring)."""
    assert n <= 10, "fleets above 10 agents take ports from 30000 + offset"
    from fta_hil.fleet.spec import fixed_port_range

    rng = random.SystemRandom()
    lo, hi = fixed_port_range(n)  # below the kernel's ephemeral ports (see there)
    for _ in range(500):
        off = rng.randrange(1000, max(1001, hi - max(FLEET_PORT_BASES)))
        gcs = rng.randrange(lo, hi)
        ports = [base + off + i for base in FLEET_PORT_BASES for i in range(n)]
        if gcs not in ports and all(udp_port_is_free(p) for p in [*ports, gcs]):
            return off, gcs
    raise AssertionError("no free UDP ports on 127.0.0.1")


# ----------------------------------------------------------------------------- waiting


def until(cond: Callable[[], T | None], timeout: float = 5.0, what: str = "condition",
          poll: float = 0.005) -> T:
    """Poll ``cond`` until it returns something truthy and return that; fail after ``timeout``
    s. A wait on a condition the test states (a count reached, a file written), never a fixed
    sleep standing in for one."""
    deadline = time.monotonic() + timeout
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(poll)


# ----------------------------------------------------------------------------- processes


def session_of(pid: int) -> int | None:
    """The session id of ``pid`` (from /proc), or None when it is gone."""
    try:
        return int((Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[4])
    except (OSError, IndexError, ValueError):
        return None


def reap(proc: subprocess.Popen[bytes] | subprocess.Popen[str], seen: Iterable[int] = (),
         *, grace: float = 5.0) -> None:
    """Stop ``proc``, started with ``start_new_session=True`` (its own session and process
    group), and every descendant PID in ``seen``: SIGTERM to its group, SIGKILL after ``grace``
    s, then SIGKILL to each PID of ``seen`` still in that session (a PID is only signalled while
    it belongs to the session: a reused PID is never hit). Waits until they are gone."""
    from fta_hil.fleet.launch import stop_session

    stop_session(proc, grace)
    rest = [p for p in seen if p != proc.pid]
    for pid in rest:
        if session_of(pid) == proc.pid:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    with contextlib.suppress(AssertionError):
        until(lambda: not any(session_of(p) == proc.pid for p in rest), timeout=grace,
              what="the session's processes to exit", poll=0.02)


@contextlib.contextmanager
def reaped(proc: subprocess.Popen[bytes] | subprocess.Popen[str], seen: Iterable[int] = ()
           ) -> Iterator[None]:
    """``with reaped(Popen(..., start_new_session=True)):`` the process and its session are
    stopped (:func:`reap`) when the block ends, whether it passed or failed."""
    try:
        yield
    finally:
        reap(proc, seen)


# ----------------------------------------------------------------------------- property tests
#: set by tests/bridge/test_accel.py for its child pytest on the pure-Python build
PURE_RERUN = os.environ.get("FTA_HIL_PURE_RERUN") == "1"


def examples(n: int) -> int:
    """Hypothesis examples of a property test: ``n`` on the installed build; a fifth (at least
    30) when tests/bridge/test_accel.py reruns the suite on the pure-Python build, where the
    same derandomized search has already run ``n`` times against the modules compiled from
    these very sources: the rerun checks the pure build on the first fifth of those cases."""
    return max(30, n // 5) if PURE_RERUN else n


# ----------------------------------------------------------------------------- report pages


class ReportPage:
    """An ``fta-hil report`` page parsed with :mod:`html.parser`: its tables by class (rows of
    (label, value) text), its images (``alt`` -> ``src``), every ``src``/``href`` value, the
    tags it uses and its inline style sheet."""

    def __init__(self, text: str) -> None:
        from html.parser import HTMLParser

        self.tables: dict[str, list[tuple[str, str]]] = {}
        self.images: dict[str, str] = {}
        self.refs: list[str] = []
        self.tags: set[str] = set()
        self.style = ""
        page = self

        class _Parser(HTMLParser):
            def __init__(self) -> None:
                super().__init__(convert_charrefs=True)
                self.table: str | None = None
                self.cells: list[str] = []
                self.cell: list[str] | None = None
                self.in_style = False

            def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
                a = {k: v or "" for k, v in attrs}
                page.tags.add(tag)
                page.refs += [v for k, v in a.items() if k in ("src", "href", "srcset", "data")]
                if tag == "table":
                    self.table = a.get("class", "")
                    page.tables[self.table] = []
                elif tag == "tr":
                    self.cells = []
                elif tag == "td":
                    self.cell = []
                elif tag == "img":
                    page.images[a.get("alt", "")] = a.get("src", "")
                elif tag == "style":
                    self.in_style = True

            def handle_endtag(self, tag: str) -> None:
                if tag == "td" and self.cell is not None:
                    self.cells.append("".join(self.cell))
                    self.cell = None
                elif tag == "tr" and self.table is not None:
                    page.tables[self.table].append((self.cells[0], self.cells[1]))
                elif tag == "table":
                    self.table = None
                elif tag == "style":
                    self.in_style = False

            def handle_data(self, data: str) -> None:
                if self.cell is not None:
                    self.cell.append(data)
                if self.in_style:
                    page.style += data

        p = _Parser()
        p.feed(text)
        p.close()

    def png(self, name: str) -> bytes:
        """The decoded bytes of image ``name``, which must be a PNG data URI."""
        import base64

        src = self.images[name]
        prefix = "data:image/png;base64,"
        assert src.startswith(prefix), src[:40]
        return base64.b64decode(src[len(prefix):], validate=True)

    def network_refs(self) -> list[str]:
        """Whatever would be fetched: a ``src``/``href`` or CSS ``url()`` that is not a data
        URI or an in-page anchor (``http://``, ``https://``, ``//``, a relative file)."""
        import re

        urls = self.refs + re.findall(r"url\(([^)]*)\)", self.style) + re.findall(
            r"@import\s+(\S+)", self.style)
        return [u for u in urls if not u.strip("'\" ").startswith(("data:", "#"))]

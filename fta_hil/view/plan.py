"""What a run shows and records (:class:`ViewPlan`), checked before anything starts.

Plain data without the Foxglove SDK: the launcher and the command line import it on every run;
``foxglove`` is imported only by the modules that write (:mod:`fta_hil.view.channels`).
"""

from __future__ import annotations

import errno
import math
import socket
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from fta_hil.errors import ConfigError, check_writable

__all__ = [
    "DEFAULT_MCAP",
    "DEFAULT_PORT",
    "DEFAULT_RATE_HZ",
    "DEFAULT_VIEW",
    "MAX_RATE_HZ",
    "MAX_VIEW_AGENTS",
    "ViewPlan",
    "check_forward",
    "check_mcap_path",
    "check_rate",
    "check_server_port",
]

#: The file every run records beside ``trajectory.npz`` unless told not to.
DEFAULT_MCAP = "run.mcap"
#: Foxglove's own default WebSocket port.
DEFAULT_PORT = 8765
#: About what a viewer takes without falling behind.
DEFAULT_RATE_HZ = 30.0
#: The largest fleet a simulation's run.mcap shows (a frame per body per 1/30 s: beyond it the
#: file and its writing grow past what a viewer takes)
MAX_VIEW_AGENTS = 2048
#: The vehicles serve a stream at most this fast (``bridge.mavlink.vehicle``).
MAX_RATE_HZ = 1000.0


@dataclass(frozen=True)
class ViewPlan:
    """How a fleet run is viewed and recorded.

    ``live``: a separate ``fta-hil view`` process reads the vehicles' ground-station streams
    (as a ground station does) and serves them on a Foxglove WebSocket at
    ``ws://127.0.0.1:port`` (``port`` 0: any free one), recording what it received to the
    MCAP. Without ``live`` the MCAP is written after the run from ``trajectory.npz``, off the
    hot path. ``rate``: frames per second of the view (Hz). ``record``: write an MCAP at all;
    ``mcap``: where (None: ``OUT/run.mcap``)."""

    live: bool = False
    port: int = DEFAULT_PORT
    rate: float = DEFAULT_RATE_HZ
    record: bool = True
    mcap: Path | None = None
    #: the live view's scheduling (``fta-hil view --sched``): "idle" (SCHED_IDLE, the
    #: default: the fleet's workers always come first) or "normal"
    sched: str = "idle"
    #: the live view relays the fleet to a ground station on 127.0.0.1:forward (and back):
    #: ``fta-hil view --forward``; None: no relay
    forward: int | None = None

    def mcap_path(self, out: Path) -> Path | None:
        """Where this run's MCAP goes (None: not recorded)."""
        if not self.record:
            return None
        return self.mcap if self.mcap is not None else out / DEFAULT_MCAP

    def check(self, out: Path, *, fields: tuple[str, str, str] = ("--mcap", "--live-port",
                                                                   "--view-rate")) -> None:
        """Refuse what cannot work, naming the option (``fields``: the MCAP path's, the port's,
        the rate's): an MCAP path that cannot be written, a WebSocket port out of range or in
        use on 127.0.0.1, a rate outside ``(0, 1000]`` Hz."""
        mcap_field, port_field, rate_field = fields
        check_rate(self.rate, rate_field)
        if self.sched not in ("idle", "normal"):
            raise ConfigError("sched", self.sched, "idle | normal")
        path = self.mcap_path(out)
        if path is not None:
            check_mcap_path(path, mcap_field)
        if self.live:
            check_server_port(self.port, port_field)


#: A run's default view: ``OUT/run.mcap`` written after the run at 30 Hz, no live view.
DEFAULT_VIEW = ViewPlan()


def check_rate(rate: float, field: str = "--view-rate") -> float:
    """``rate`` (Hz) if it is a finite number in ``(0, MAX_RATE_HZ]``."""
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not (
            math.isfinite(rate) and 0 < rate <= MAX_RATE_HZ):
        raise ConfigError(field, rate, f"a rate in (0, {MAX_RATE_HZ:g}] Hz (default "
                          f"{DEFAULT_RATE_HZ:g})")
    return float(rate)


def check_forward(forward: int, gcs_ports: Sequence[int], field: str = "--forward") -> int:
    """``forward`` if the ground station the view relays to (``forward``, ``forward + 1``, ...:
    one port per ground-station port) fits below 65536 and misses ``gcs_ports`` (the view
    holds those); else :class:`ConfigError` naming ``field``."""
    fwd = range(forward, forward + len(gcs_ports))
    if fwd[-1] > 65535 or set(fwd) & set(gcs_ports):
        raise ConfigError(field, forward, f"a port in 1024 .. {65536 - len(gcs_ports)} whose "
                          f"{len(gcs_ports)} port(s) miss the ground-station port(s) "
                          f"{gcs_ports[0]} .. {gcs_ports[-1]} (the view holds those)")
    return forward


def check_mcap_path(path: Path, field: str = "--mcap") -> Path:
    """``path`` if an MCAP can be written there: its folder made, the file opened for writing
    (a file created to try is removed again); else :class:`ConfigError` naming ``field``."""
    allowed = "a writable file path (its folder is made), e.g. runs/fleet/run.mcap"
    p = Path(path)
    if p.is_dir():
        raise ConfigError(field, str(p), allowed, "it is a folder")
    return check_writable(p, field, allowed)


def check_server_port(port: int, field: str = "--live-port") -> int:
    """``port`` if a WebSocket server can listen on 127.0.0.1 there now (0: any free port);
    else :class:`ConfigError` naming ``field`` (out of range, or in use)."""
    allowed = "0 (any free port) or 1024 .. 65535, free on 127.0.0.1"
    if isinstance(port, bool) or not isinstance(port, int) or not (
            port == 0 or 1024 <= port <= 65535):
        raise ConfigError(field, port, allowed)
    if port == 0:
        return port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError as e:
            why = "in use on 127.0.0.1" if e.errno == errno.EADDRINUSE else (e.strerror or str(e))
            raise ConfigError(field, port, allowed, why) from None
    return port

"""The view of a launched fleet (:class:`fta_hil.view.plan.ViewPlan`): with ``live``, an
``fta-hil view`` process started before the workers and stopped after them; else the MCAP
written after the run from its trajectory.

The live view is a process of its own that reads the vehicles' ground-station streams, as a
ground station would: the workers' hot path sends the same datagrams it sends with no view (at
the view's stream rate), and nothing of the fleet waits for it. A view that fails is reported
(the summary's ``view``), never the fleet's failure.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from types import TracebackType
from typing import IO, TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from fta_hil.errors import ConfigError, FleetError
from fta_hil.fleet.spec import FleetSpec
from fta_hil.view.plan import ViewPlan, check_forward

if TYPE_CHECKING:
    from fta_hil.view.channels import ViewModel

__all__ = ["LiveView", "check_view", "view_model", "write_run_mcap"]

#: how long the view may take to bind its ports and open its sinks (s)
_READY_S = 30.0
#: how long it may take to finish its MCAP once stopped (s)
_FINISH_S = 30.0


def check_view(spec: FleetSpec, plan: ViewPlan, out: Path) -> None:
    """Refuse a view that cannot work, before anything starts (:class:`ConfigError` naming the
    option): a bad MCAP path, WebSocket port or rate; ``--live`` for vehicles that do not send
    to a UDP ground station on 127.0.0.1."""
    plan.check(out)
    if plan.live:
        from bridge.net import is_loopback, port_in_use

        if spec.gcs != "udp" or not is_loopback(spec.ports.gcs_host):
            raise ConfigError("--live", True, "with --gcs udp and --gcs-host 127.0.0.1",
                              "the view reads the vehicles' ground-station streams on loopback")
        gcs = spec.ports.gcs_ports(spec.n)
        if plan.forward is not None:
            check_forward(plan.forward, gcs, "--live-forward")
        for p in gcs:
            if (why := port_in_use("127.0.0.1", p, "udp")) is not None:
                raise ConfigError("--gcs-port", p, "a UDP port free on 127.0.0.1 for the "
                                  "live view (a ground station holds it? give the fleet "
                                  "another --gcs-port)", why)


def view_model(spec: FleetSpec) -> ViewModel:
    """The :class:`~fta_hil.view.channels.ViewModel` of ``spec`` (graph, verdict, band)."""
    from fta_hil.core.metrics import disagreement_band
    from fta_hil.view.channels import ViewModel

    return ViewModel.of_fleet(spec.graph(), np.asarray(spec.x0), spec.params, spec.dt,
                              disagreement_band(spec.dt, [p["FTA_GAIN"] for p in spec.params]))


def write_run_mcap(spec: FleetSpec, plan: ViewPlan, out: Path, q: NDArray[np.float64],
                   omega: NDArray[np.float64]) -> dict[str, Any] | None:
    """The run's MCAP from its trajectory (not live; None: not recorded)."""
    path = plan.mcap_path(out)
    if path is None:
        return None
    from fta_hil.view.replay import held_before, write_mcap

    t = np.arange(len(q), dtype=np.float64) * spec.dt
    return write_mcap(path, view_model(spec), t, q, held_before(omega), rate=plan.rate)


class LiveView:
    """The ``fta-hil view`` process of a run (``plan.live``): started by ``__enter__``, which
    returns once it listens (its URL in :attr:`url`); stopped by SIGTERM at ``__exit__`` (it
    takes what is still waiting, finishes the MCAP and writes its figures, :attr:`figures`)."""

    def __init__(self, spec: FleetSpec, plan: ViewPlan, out: Path, spec_path: Path) -> None:
        self.spec, self.plan, self.out, self.spec_path = spec, plan, out, spec_path
        self.proc: subprocess.Popen[bytes] | None = None
        self.url: str | None = None
        self.figures: dict[str, Any] = {}
        self._log: IO[bytes] | None = None
        self._ready = out / "view.ready"
        self._stats = out / "view.json"

    def __enter__(self) -> LiveView:
        if not self.plan.live:
            return self
        from fta_hil.fleet.launch import _spawn

        for stale in (self._ready, self._stats):
            stale.unlink(missing_ok=True)
        mcap = self.plan.mcap_path(self.out)
        cmd = [sys.executable, "-m", "fta_hil.cli", "view", "--spec", str(self.spec_path),
               "--port", str(self.plan.port), "--rate", repr(self.plan.rate),
               "--sched", self.plan.sched,
               "--ready-file", str(self._ready), "--stats", str(self._stats),
               "--die-with-parent", str(os.getpid())]
        if mcap is not None:
            cmd += ["--mcap", str(mcap)]
        if self.plan.forward is not None:
            cmd += ["--forward", str(self.plan.forward)]
        self._log = open(self.out / "view.log", "wb")
        self.proc = _spawn(cmd, self._log)
        deadline = time.monotonic() + _READY_S
        while not self._ready.exists():
            if self.proc.poll() is not None or time.monotonic() > deadline:
                tail = (self.out / "view.log").read_text(errors="replace")[-1500:]
                self._stop()
                raise FleetError(f"the live view did not start:\n{tail}")
            time.sleep(0.01)
        self.url = json.loads(self._ready.read_text())["url"]
        self._ready.unlink()
        return self

    def _stop(self) -> None:
        from fta_hil.fleet.launch import stop_children

        if self.proc is not None:
            stop_children([self.proc], grace=_FINISH_S)
        if self._log is not None:
            self._log.close()
            self._log = None

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self.proc is None:
            return
        self._stop()
        rc = self.proc.returncode
        try:
            self.figures = json.loads(self._stats.read_text())
        except (OSError, ValueError):
            self.figures = {}
        if rc != 0:
            tail = (self.out / "view.log").read_text(errors="replace")[-1500:]
            self.figures["error"] = f"the live view exited with {rc}: {tail}"

    def summary(self) -> dict[str, Any]:
        """The summary's ``view`` section of a live run."""
        mcap = self.plan.mcap_path(self.out)
        return {"live": True, "url": self.url, "mcap": None if mcap is None else str(mcap),
                "source": "mavlink", "pid": None if self.proc is None else self.proc.pid,
                **self.figures}

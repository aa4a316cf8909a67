"""Launch a virtual fleet as worker processes, stop them all, collect and check the result.

``run_fleet`` writes the spec, starts ``K`` worker processes (``python -m fta_hil.fleet.process``), each
running a contiguous block of agents, plus a router session in the launcher when the mesh
(:mod:`bridge.mesh.registry`) is joined through one (Zenoh, ``zenoh_mode="router"``); it waits
for them, and stops every process it started (by PID) if one fails, on a timeout or on Ctrl-C.
The workers' trajectories are merged and compared with the in-process reference fleet under the
same wire model; the summary says whether they are equal bit for bit.

Ctrl-C stops a fleet at any moment of its start-up and run: the launcher takes SIGINT at its own
checkpoints (:class:`_Interrupts`), and its workers start with SIGINT blocked, so the Ctrl-C a
terminal sends to the whole process group is acted on once, by the launcher, which stops them.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from fta_hil.core import so3
from fta_hil.core.metrics import (
    convergence_time,
    disagreement_band,
    lyapunov_v,
    max_pairwise_disagreement,
)
from fta_hil.core.sensing import SensorModel
from fta_hil.errors import ConfigError, FleetError, check_writable
from fta_hil.fleet.controllers import MicroPythonControllers, controllers_summary
from fta_hil.fleet.fault_plan import Faults, Kill, remaining_components
from fta_hil.fleet.links import ExternalLinks
from fta_hil.fleet.live import LiveView, check_view, write_run_mcap
from fta_hil.fleet.network import check_ports_free, fleet_endpoints, fleet_ports, network_section
from fta_hil.fleet.plant import Plant
from fta_hil.fleet.record import FleetProgress, killed_timing
from fta_hil.fleet.sensor import Sensor
from fta_hil.fleet.spec import FleetSpec, free_port
from fta_hil.fleet.timing import TimingSamples, realtime_section
from fta_hil.view.plan import DEFAULT_VIEW, ViewPlan

if TYPE_CHECKING:
    from fta_hil.core.theory import Verdict
    from fta_hil.fleet.reference import ReferenceFleet

__all__ = ["FleetResult", "WorkerPart", "compare_to_reference", "fleet_summary",
           "measured_arrays", "measured_trajectory", "merge_parts", "param_changes",
           "reference_fleet", "reference_for", "reference_run", "run_fleet", "sensor_summary",
           "split_agents", "theorem_over_run", "write_run_files"]

Array = NDArray[np.float64]


def split_agents(n: int, workers: int) -> list[list[int]]:
    """``workers`` contiguous blocks of agents, sizes differing by at most one."""
    if isinstance(workers, bool) or not isinstance(workers, int) or not 1 <= workers <= n:
        raise ConfigError("workers", workers, f"an integer in [1, {n}] (one agent at least each)")
    base, extra = divmod(n, workers)
    out, s = [], 0
    for w in range(workers):
        m = base + (1 if w < extra else 0)
        out.append(list(range(s, s + m)))
        s += m
    return out


@dataclass
class FleetResult:
    spec: FleetSpec
    q: Array  # (steps+1, n, 4)
    omega: Array  # (steps, n, 3)
    wall_time: float
    equal_to_reference: bool | None
    max_diff_to_reference: float | None
    summary: dict[str, Any]
    #: real time: every attitude -> command latency sample and every tick's start jitter (s),
    #: all workers concatenated (also in ``timing.npz``); empty in lockstep
    latency: Array = field(default_factory=lambda: np.zeros(0))
    jitter: Array = field(default_factory=lambda: np.zeros(0))
    #: real time: the external controllers' attitude -> command latency samples (s; also in
    #: ``timing.npz``); empty without external agents
    external_latency: Array = field(default_factory=lambda: np.zeros(0))
    #: the bodies' own rates at every tick, ``(steps+1, n, 3)`` (body FRD, rad/s; also in
    #: ``trajectory.npz``; :func:`merge_parts`); None: not known (a run read back from before
    #: they were recorded)
    rates: Array | None = None



def stop_session(proc: subprocess.Popen[Any], grace: float = 5.0) -> None:
    """Stop ``proc``, started with ``start_new_session=True`` (its own process group): SIGTERM
    to its group, SIGKILL after ``grace`` s; waits until it is gone."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=grace)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def stop_children(procs: Sequence[subprocess.Popen[Any]], grace: float = 3.0) -> None:
    """Stop every child we started, by PID: SIGTERM, then SIGKILL after ``grace`` s; reaped."""
    for p in procs:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + grace
    for p in procs:
        remaining = max(0.0, deadline - time.monotonic())
        try:
            p.wait(timeout=remaining)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signal.SIGKILL)
            p.wait()


def _agents_arg(block: list[int]) -> str:
    if block == list(range(block[0], block[-1] + 1)):
        return f"{block[0]}-{block[-1]}"
    return ",".join(str(i) for i in block)


def plan_workers(spec: FleetSpec, workers: int) -> list[list[int]]:
    """The agents of each worker process: ``workers`` blocks of the agents that are never killed,
    then one process per agent that is (so its kill stops nothing else)."""
    faults = Faults.from_dict(spec.faults)
    killed = [k.agent for k in faults.kills]
    rest = [i for i in range(spec.n) if i not in killed]
    blocks = [[rest[j] for j in b] for b in split_agents(len(rest), workers)]
    return blocks + [[k] for k in killed]


def _checked_faults(spec: FleetSpec, workers: int, zenoh_mode: str) -> Faults:
    """Refuse what cannot run (naming the field, the value and what is allowed); the faults."""
    from bridge.mesh.registry import mesh_names, one_of

    if zenoh_mode not in ("peer", "router"):
        raise ConfigError("zenoh_mode", zenoh_mode, "peer | router")
    mesh = spec.mesh
    if not mesh.spans_processes and workers != 1:
        raise ConfigError("workers", workers, f"1 for transport {mesh.name!r} (its bus, "
                          f"{mesh.medium}, lives in one process); use "
                          f"{one_of(mesh_names(lambda b: b.spans_processes))} for more")
    faults = Faults.from_dict(spec.faults)
    faults.check(n=spec.n, duration=spec.steps * spec.dt, mode=spec.mode, transport=spec.transport)
    return faults


def check_can_log(path: Path | str | None, transport: str, field: str = "--can-log"
                  ) -> Path | None:
    """``path`` for recording a CAN fleet's traffic, refused (:class:`ConfigError` naming
    ``field``) unless the transport is ``can``, its ending is one python-can writes
    (:data:`bridge.mesh.can_tools.LOG_SUFFIXES`) and the file can be written (its folder made);
    checked before anything starts (a file it creates to try is removed again)."""
    if path is None:
        return None
    from bridge.mesh.can_tools import LOG_SUFFIXES

    p = Path(path)
    allowed = f"a writable file ending in {', '.join(LOG_SUFFIXES)} (python-can's loggers)"
    if transport != "can":
        raise ConfigError(field, str(p), "only with --transport can",
                          f"--transport {transport}: no CAN traffic to record")
    if p.suffix.lower() not in LOG_SUFFIXES:
        raise ConfigError(field, str(p), allowed, f"unknown ending {p.suffix or '(none)'!r}")
    return check_writable(p, field, allowed).resolve()


def _prepare_out(spec: FleetSpec, out: Path) -> Path:
    """The output folder without a previous run's hand-over files; the spec written in it."""
    out.mkdir(parents=True, exist_ok=True)
    for stale in [*out.glob("worker*.ready"), out / "go", out / "links.json",
                  *out.glob("worker*.traj.npy"), *out.glob("worker*.canlog.json"),
                  *out.glob("restart*.traj.npy"), *out.glob("*.traj.rates.npy"),
                  *out.glob("*.record.npy*")]:
        stale.unlink(missing_ok=True)
    spec_path = out / "spec.json"
    spec_path.write_text(spec.to_json())
    return spec_path


def _mesh_args(spec: FleetSpec, blocks: list[list[int]], zenoh_mode: str
               ) -> tuple[list[list[str]], int | None]:
    """Each worker's mesh endpoints (its command-line arguments) and the launcher's router port
    (None: no router). A mesh that needs endpoints gets either one router that every worker
    joins (``"router"``) or a listen port per worker, each connecting to the workers that host
    its agents' graph neighbours (``"peer"``: Zenoh 1.x peers do not relay)."""
    if not spec.mesh.endpoints:
        return [[] for _ in blocks], None
    if zenoh_mode == "router":
        port = free_port()
        return [["--zenoh-router", f"tcp/127.0.0.1:{port}"] for _ in blocks], port
    wports = [free_port() for _ in blocks]
    owner = {i: w for w, b in enumerate(blocks) for i in b}
    A = spec.graph().csr
    args: list[list[str]] = []
    for w, b in enumerate(blocks):
        peers = sorted({owner[int(j)] for i in b
                        for j in A.indices[A.indptr[i]:A.indptr[i + 1]]} - {w})
        # connect from the higher-numbered worker only: one link per pair (a killed agent's
        # process comes last, so its restart connects to the others again)
        conn = [f"127.0.0.1:{wports[p]}" for p in peers if p < w]
        args.append(["--zenoh-listen", f"127.0.0.1:{wports[w]}"] + (
            ["--zenoh-connect", ",".join(conn)] if conn else []))
    return args, None


class _Interrupts:
    """Ctrl-C (SIGINT) during a launch, taken at the launch's own checkpoints.

    While the launch starts, runs and stops its processes, SIGINT only sets :attr:`pending`;
    :meth:`check` (before each worker is started, every pass of the wait loop) raises
    :class:`KeyboardInterrupt`, and so does the exit of the ``with`` block if it came later. A
    KeyboardInterrupt raised anywhere else could fall between starting a worker and recording
    it (nothing would stop that worker), or inside ``Popen.poll`` once it holds its lock (the
    ``wait`` that reaps the process would then block forever), and a second Ctrl-C would cut
    the stopping short. Installed only over Python's default handler and from the main thread:
    an ignored SIGINT (a background job of a script) stays ignored, an application's own
    handler stays in charge.
    """

    def __init__(self) -> None:
        self.pending = False
        self._previous: Any = None

    def __enter__(self) -> _Interrupts:
        if (threading.current_thread() is threading.main_thread()
                and signal.getsignal(signal.SIGINT) is signal.default_int_handler):
            self._previous = signal.signal(signal.SIGINT, self._on_sigint)
        return self

    def _on_sigint(self, signum: int, frame: object) -> None:
        self.pending = True

    def check(self) -> None:
        if self.pending:
            raise KeyboardInterrupt

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None
        if self.pending and not isinstance(exc, KeyboardInterrupt):
            raise KeyboardInterrupt from exc  # Ctrl-C wins over what it interrupted


def _spawn(cmd: list[str], log: IO[bytes]) -> subprocess.Popen[bytes]:
    """Start ``cmd`` with SIGINT blocked (the child inherits the mask, before its interpreter
    runs a line): a terminal's Ctrl-C goes to the whole process group, and a worker interrupted
    while it imports or opens its mesh session would exit with a traceback or leave the session
    open; the launcher acts on it alone, and stops the workers by PID."""
    if not hasattr(signal, "pthread_sigmask"):  # not POSIX: no process groups to worry about
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


@dataclass
class _Proc:
    popen: subprocess.Popen[bytes]
    agents: list[int]
    result: Path
    traj: Path | None
    log: IO[bytes]
    role: str = "worker"  # or "restart"
    killed_at: float | None = None
    #: its live record (:mod:`fta_hil.fleet.record`): ticks and misses as it runs, and a killed
    #: process's samples
    record: Path | None = None


#: A restarted agent's process is started at the kill, loads its modules, and joins the mesh
#: (sockets, Zenoh session, liveliness token) this long before its restart time.
_RESTART_LEAD_S = 0.15


class _Launch:
    """The processes of one fleet run, as steps: :meth:`run` starts the router (if any) and the
    workers, waits for them (handing out the start time, killing and restarting agents on
    schedule) and stops every one it started, whatever happens."""

    def __init__(self, spec: FleetSpec, out: Path, spec_path: Path, blocks: list[list[int]],
                 faults: Faults, mesh_args: list[list[str]], router_port: int | None,
                 limit: float, links: ExternalLinks | None = None,
                 on_links: Callable[[list[dict[str, Any]]], None] | None = None,
                 can_log: Path | None = None, view: ViewPlan | None = None) -> None:
        self.spec, self.out, self.spec_path, self.blocks = spec, out, spec_path, blocks
        self.view = view if view is not None else ViewPlan(record=False)
        #: the live view's process (``view.live``; else it starts nothing)
        self.live = LiveView(spec, self.view, out, spec_path)
        self.can_log = can_log
        self.links = links if links is not None else ExternalLinks(spec, out)
        self.on_links = on_links
        self.faults, self.mesh_args, self.router_port, self.limit = (
            faults, mesh_args, router_port, limit)
        self.realtime = spec.mode == "realtime"
        self.go = out / "go"
        self.procs: list[_Proc] = []
        self.fleet_t0: float | None = None
        self.kills_done: dict[int, dict[str, Any]] = {}
        self.interrupts = _Interrupts()
        #: the MicroPython controllers (spec.controller == "micropython"), once the links exist
        self.mpy: MicroPythonControllers | None = None
        #: the progress bar on a terminal (ticks, and in real time the misses so far), from the
        #: first worker's start to the last one's end
        self.progress: FleetProgress | None = None

    def run(self, on_start: Callable[[Sequence[int]], None] | None) -> None:
        # the lines and the live view before the workers; the view stops after them
        with self.interrupts, self._router(), self.links, self.live:
            if self.live.url is not None:
                print(f"live view: {self.live.url} (Foxglove WebSocket; docs/live.md)",
                      file=sys.stderr, flush=True)
            if self.spec.gcs == "zenoh" and self.router_port is not None:
                print(f"ground station: fta-hil gcs-bridge --router tcp/127.0.0.1:"
                      f"{self.router_port} --fleet {self.spec.fleet}", file=sys.stderr, flush=True)
            if self.on_links is not None and self.links.described:
                self.on_links(self.links.described)
            self.mpy = MicroPythonControllers(self.spec, self.out, self.links.described)
            with self.mpy:  # the controllers wait for their vehicles' first samples
                try:
                    self.progress = FleetProgress(self.spec.steps, self.realtime)
                    for w, block in enumerate(self.blocks):
                        self.interrupts.check()
                        self._launch(w, block)
                    if on_start is not None:
                        on_start([p.popen.pid for p in self.procs])
                    self._wait()
                    self.mpy.wait()  # each exits once its last tick is answered
                    self.progress.close(self.procs, completed=True)
                finally:  # the workers first, then the router they may still be joined to
                    if self.progress is not None:
                        self.progress.close(self.procs, completed=False)
                    stop_children([p.popen for p in self.procs])
                    for p in self.procs:
                        p.log.close()

    def _router(self) -> AbstractContextManager[object]:
        if self.router_port is None:
            return contextlib.nullcontext()
        return self.spec.mesh.serve_router(f"tcp/127.0.0.1:{self.router_port}")

    def _launch(self, w: int, block: list[int], *, role: str = "worker",
                extra: tuple[str, ...] = (), spec_file: Path | None = None) -> _Proc:
        out = self.out
        name = f"worker{w}" if role == "worker" else f"restart{block[0]}"
        traj = out / f"{name}.traj.npy" if self.realtime else None
        cmd = [sys.executable, "-m", "fta_hil.fleet.process",
               "--spec", str(spec_file or self.spec_path),
               "--agents", _agents_arg(block), "--result", str(out / f"{name}.npz"),
               "--tlog-dir", str(out / "tlog"), "--die-with-parent", str(os.getpid()),
               *self.mesh_args[w], *extra]
        if traj is not None:
            cmd += ["--traj", str(traj)]
        record = out / f"{name}.record.npy"
        cmd += ["--record", str(record)]
        if self.can_log is not None and role == "worker":  # CAN: one worker, the whole bus
            cmd += ["--can-log", str(self.can_log)]
        if self.realtime and role == "worker":
            cmd += ["--ready-file", str(out / f"{name}.ready"), "--go-file", str(self.go)]
        log = open(out / f"{name}.log", "wb")  # noqa: SIM115 (closed by run)
        try:
            popen = _spawn(cmd, log)
        except BaseException:
            log.close()
            raise
        pr = _Proc(popen, block, out / f"{name}.npz", traj, log, role, record=record)
        self.procs.append(pr)
        return pr

    def _wait(self) -> None:
        """Until every process has finished (and every kill is done); raise
        :class:`FleetError` if one fails or on the time limit."""
        deadline = time.monotonic() + self.limit
        pause = 0.001 if self.faults.kills else 0.02
        while True:
            self.interrupts.check()
            self._raise_on_failure()
            if all(p.killed_at is not None or p.popen.poll() == 0 for p in self.procs) and (
                    len(self.kills_done) == len(self.faults.kills)):
                return
            now = time.monotonic()
            if now > deadline:
                raise FleetError(f"fleet did not finish within {self.limit:.0f} s")
            if self.realtime and self.fleet_t0 is None:
                self._go_when_ready(now)
            if self.fleet_t0 is not None:
                for kl in self.faults.kills:
                    if kl.agent not in self.kills_done and now >= self.fleet_t0 + kl.at:
                        self.kills_done[kl.agent] = self._kill_and_restart(kl, self.fleet_t0)
            if self.progress is not None:
                self.progress.poll(self.procs)
            time.sleep(pause)

    def _raise_on_failure(self) -> None:
        if self.mpy is not None:  # a controller that died is the cause of what follows
            self.mpy.check()
        failed = [p for p in self.procs if p.killed_at is None and p.popen.poll() not in (None, 0)]
        if failed:
            p = failed[0]
            tail = Path(p.log.name).read_text(errors="replace")[-1500:]
            who = (f"worker {self.procs.index(p)}" if p.role == "worker"
                   else f"the restart of agent {p.agents[0]}")
            mpy = [i for i in p.agents if self.mpy is not None and i in self.mpy.running()]
            if mpy and self.mpy is not None:  # e.g. a controller that hangs: its own output
                self.mpy.check()
                tail += "\n" + self.mpy.tails(mpy)
            raise FleetError(f"{who} (agents {_agents_arg(p.agents)}) exited with "
                             f"{p.popen.returncode}:\n{tail}")

    def _go_when_ready(self, now: float) -> None:
        """Real time: once every worker is ready, hand out the fleet's start time (0.2 s on)."""
        if all((self.out / f"worker{w}.ready").exists() for w in range(len(self.blocks))):
            self.fleet_t0 = now + 0.2
            tmp = self.out / "go.tmp"
            tmp.write_text(repr(self.fleet_t0))
            tmp.replace(self.go)

    def _kill_and_restart(self, kill: Kill, fleet_t0: float) -> dict[str, Any]:
        """SIGKILL the process of ``kill.agent``; start its replacement (which sleeps until
        shortly before the restart time, then joins from the attitude the body kept)."""
        from dataclasses import replace

        spec = self.spec
        p = next(pr for pr in self.procs if pr.agents == [kill.agent] and pr.role == "worker")
        with contextlib.suppress(ProcessLookupError):
            os.kill(p.popen.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        p.popen.wait()
        p.killed_at = t_kill
        rep: dict[str, Any] = {"agent": kill.agent, "at": kill.at, "restart": kill.restart,
                               "pid": p.popen.pid, "killed_s": t_kill - fleet_t0}
        if kill.restart is None:
            return rep
        assert p.traj is not None
        qk = np.load(p.traj)[:, 0]
        done = np.flatnonzero(~np.isnan(qk[:, 0]))
        last = qk[done[-1]]
        rep["ticks_before_kill"] = int(done[-1])
        x0 = [list(r) for r in spec.x0]
        x0[kill.agent] = [float(v) for v in so3.quat_log(last[None, :], libm=True)[0]]
        rpath = self.out / f"spec_restart{kill.agent}.json"
        rpath.write_text(replace(spec, x0=x0).to_json())
        first = round(kill.restart / spec.dt)
        w = next(i for i, b in enumerate(self.blocks) if b == [kill.agent])
        self._launch(w, [kill.agent], role="restart", spec_file=rpath,
                     extra=("--start-at", repr(fleet_t0), "--first-tick", str(first),
                            "--not-before", repr(fleet_t0 + kill.restart - _RESTART_LEAD_S)))
        rep["restart_tick"] = first
        return rep


def run_fleet(spec: FleetSpec, out: Path, *, workers: int = 1, timeout: float | None = None,
              compare: bool = True, zenoh_mode: str = "peer",
              on_start: Callable[[Sequence[int]], None] | None = None,
              on_links: Callable[[list[dict[str, Any]]], None] | None = None,
              line_garbage: tuple[float, float] = (0.0, 0.0), line_seed: int = 0,
              can_log: Path | str | None = None, view: ViewPlan = DEFAULT_VIEW) -> FleetResult:
    """Run the fleet; raise :class:`FleetError` (after stopping everything) if a worker fails.

    Zenoh: ``zenoh_mode="peer"`` (each worker listens on its own port and connects to the
    workers that host its agents' graph neighbours: Zenoh 1.x peers do not relay, so this is
    what lets neighbours hear each other) or ``"router"`` (one router session in the launcher,
    the workers its clients). ``on_start``, if given, is called with the workers' PIDs once
    they have all been started (e.g. to sample them from outside: ``fta-hil bench soak``).

    Real time: the workers set up, then start together (a start time the launcher hands out
    once every worker is ready). Faults (``spec.faults``, :mod:`fta_hil.fleet.fault_plan`): killed agents
    run in processes of their own, SIGKILLed on schedule and restarted from the attitude they
    had; the summary's ``faults`` section says who noticed, when, and whether the remaining graph
    stayed connected. Ctrl-C (:class:`KeyboardInterrupt`) at any moment stops every process
    started, then propagates.

    External agents (docs/hil.md): before the workers start, ``OUT/links.json`` says where each
    external controller connects (``on_links``, if given, gets the same list: the CLI prints
    it); with ``spec.link == "serial"`` the launcher first makes their serial lines
    (:class:`fta_hil.fleet.links.ExternalLinks`; ``line_garbage``/``line_seed``: garbage a pty
    wire injects, for tests) and the summary gets a ``serial`` section per agent.

    ``can_log`` (transport ``can``): the worker records every frame of its CAN channel to this
    file with python-can's logger for its ending (``.asc``, ``.blf``, candump ``.log``;
    :func:`check_can_log`); the summary's ``can_log`` says where and how many frames.

    ``view`` (:class:`fta_hil.view.plan.ViewPlan`): by default the run's MCAP
    (``OUT/run.mcap``, docs/live.md) is written after the run from its trajectory; with
    ``live`` an ``fta-hil view`` process reads the vehicles' ground-station streams during the
    run, serves them to Foxglove and records the MCAP (:mod:`fta_hil.fleet.live`); the
    summary's ``view`` says what was written."""
    faults = _checked_faults(spec, workers, zenoh_mode)
    log_path = check_can_log(can_log, spec.transport)
    check_ports_free(fleet_ports(spec))  # a port another socket holds: refused, nothing started
    check_view(spec, view, out)
    blocks = plan_workers(spec, workers)
    spec_path = _prepare_out(spec, out)
    mesh_args, router_port = _mesh_args(spec, blocks, zenoh_mode)
    limit = timeout if timeout is not None else 120.0 + spec.steps * spec.n * 2e-3
    links = ExternalLinks(spec, out, line_garbage=line_garbage, line_seed=line_seed)
    launch = _Launch(spec, out, spec_path, blocks, faults, mesh_args, router_port, limit, links,
                     on_links, log_path, view)
    t0 = time.perf_counter()
    try:
        launch.run(on_start)
    except FleetError as e:
        _failed_results(launch, time.perf_counter() - t0, workers, e)
        raise
    wall = time.perf_counter() - t0
    return _results(launch, wall, workers, compare)


def _failed_results(launch: _Launch, wall: float, workers: int, error: FleetError) -> None:
    """A run that failed keeps what it did: every lockstep worker writes the ticks it completed
    (also when the launcher stops it), and the fleet's trajectory is the ticks all of them
    completed; ``summary.json`` says the run failed, with the error, and whether those ticks
    equal the reference."""
    spec, out = launch.spec, launch.out
    parts: list[tuple[list[int], Any, dict[str, Any]]] = []
    for p in launch.procs:
        if p.role != "worker" or not p.result.exists():
            continue
        try:
            z = np.load(p.result)
            st = json.loads(str(z["stats"]))
            parts.append((p.agents, z, st))
        except (OSError, ValueError, KeyError):
            continue  # a worker killed while it wrote its result
    covered = {i for agents, _, _ in parts for i in agents}
    done = min([int(st.get("ticks_done", 0)) for _, _, st in parts]
               + ([0] if len(covered) < spec.n else []))
    q = np.empty((done + 1, spec.n, 4))
    omega = np.zeros((done, spec.n, 3))
    rates = np.zeros((done + 1, spec.n, 3))
    for i in range(spec.n):
        q[:, i] = Plant(tuple(spec.x0[i])).q  # type: ignore[arg-type]
    for agents, z, _ in parts:
        q[:, agents] = z["q"][:done + 1]
        omega[:, agents] = z["omega"][:done]
        rates[:, agents] = _part_rates(spec, z, 0)[:done + 1]
    errors = [st["error"] for _, _, st in parts if st.get("error") and "SIGTERM" not in st["error"]]
    stats = [st for _, _, st in parts]
    ref = (reference_for(spec, param_changes(stats), steps=done) if spec.mode == "lockstep"
           else None)
    summary: dict[str, Any] = {
        "failed": True,
        "error": errors[0] if errors else str(error),
        "mode": spec.mode, "transport": spec.transport, "workers": workers, "agents": spec.n,
        "external": list(spec.external), "dt": spec.dt, "steps": spec.steps,
        "ticks_done": done,
        "equal_to_reference": None if ref is None else bool(np.array_equal(ref, q)),
        "max_abs_diff_to_reference": None if ref is None else float(np.max(np.abs(ref - q))),
        "wall_time_s": wall,
        "workers_stats": stats,
        "param_changes": param_changes(stats),
        "link": spec.link,
        "controllers": controllers_summary(spec, launch.blocks, _worker_pids(launch), launch.mpy),
    }
    if spec.link == "serial":
        summary["serial"] = launch.links.serial
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    np.savez_compressed(out / "trajectory.npz", q=q, omega=omega, rates=rates,
                        x=so3.quat_log(q, libm=True), t=np.arange(done + 1) * spec.dt,
                        **measured_arrays(spec, q, rates))  # type: ignore[arg-type]


def _worker_pids(launch: _Launch) -> list[int]:
    return [p.popen.pid for p in launch.procs if p.role == "worker"]


@dataclass(frozen=True)
class WorkerPart:
    """One worker's share of a run: its agents and its result file (``--result`` of
    :mod:`fta_hil.fleet.process`: ``q``, ``omega``, ``stats``, and ``rates`` where it records
    them), or, for a process killed by the fault plan, the trajectory it wrote row by row up to
    the kill (``killed_traj``; its bodies' rates beside it, if recorded)."""

    agents: list[int]
    result: Path
    role: str = "worker"  # or "restart"
    killed_traj: Path | None = None
    #: a killed process's live record (:mod:`fta_hil.fleet.record`): its timing up to the kill
    killed_record: Path | None = None


def merge_parts(spec: FleetSpec, parts: Sequence[WorkerPart]
                ) -> tuple[Array, Array, Array, list[dict[str, Any]], TimingSamples]:
    """The workers' results as one fleet: quaternions, commanded rates (``omega``), the
    bodies' own rates (``rates``: as recorded, or on the kinematic plant without a sensor the
    commands a tick on; :func:`_part_rates`), each process's statistics (a killed one's, role
    ``"killed"``: its timing up to the kill, from its live record), and (real time) every
    process's latency, jitter and busy samples and the external controllers' latencies,
    pooled (:mod:`fta_hil.fleet.timing`). (``fta-hil fleet`` merges its workers with it,
    ``fta-hil join`` the parts of ``agent`` processes.)"""
    from fta_hil.fleet.workers import rates_path

    q = np.full((spec.steps + 1, spec.n, 4), np.nan)
    omega = np.zeros((spec.steps, spec.n, 3))
    rates = np.zeros((spec.steps + 1, spec.n, 3))  # a row no process ran: the body at rest
    stats: list[dict[str, Any]] = []
    pooled: dict[str, list[Array]] = {"latency": [], "jitter": [], "busy": [],
                                      "external_latency": []}
    for p in parts:
        if p.killed_traj is not None:
            qk = np.load(p.killed_traj)  # written row by row up to the kill
            q[:, p.agents] = np.where(np.isnan(q[:, p.agents]), qk, q[:, p.agents])
            rk = rates_path(p.killed_traj)
            if rk.exists():  # its bodies' rates, beside it, over the rows it ran
                ran = ~np.isnan(qk[:, :, 0])
                rates[:, p.agents] = np.where(ran[:, :, None], np.load(rk), rates[:, p.agents])
            rec = None if p.killed_record is None else killed_timing(p.killed_record)
            if rec is not None:  # the samples it took before the kill
                timing, *taken = rec
                stats.append({"agents": list(p.agents), "role": "killed", "timing": timing})
                for key, vals in zip(pooled, taken, strict=True):
                    pooled[key].append(vals)
            continue
        z = np.load(p.result)
        st = json.loads(str(z["stats"]))
        st["role"] = p.role
        stats.append(st)
        first = int(st.get("timing", {}).get("first_tick", 0))
        if "latency" in z.files:
            pooled["latency"].append(np.asarray(z["latency"], dtype=np.float64))
            for key in ("jitter", "busy"):  # the ticks it ran
                if key in z.files:
                    pooled[key].append(np.asarray(z[key], dtype=np.float64)[first:])
        if "external_latency" in z.files:
            pooled["external_latency"].append(np.asarray(z["external_latency"], dtype=np.float64))
        q[first:, p.agents] = z["q"][first:]
        omega[first:, p.agents] = z["omega"][first:]
        rates[first:, p.agents] = _part_rates(spec, z, first)[first:]
    # a worker that came up after tick 0 was due (a loaded host) joined at a later tick: until
    # then its bodies sat at their initial attitudes, exactly what its plants start from
    for i in np.flatnonzero(np.isnan(q[0, :, 0])):
        q[0, i] = Plant(tuple(spec.x0[i])).q  # type: ignore[arg-type]
    # an agent that was down: its body kept the attitude it had (rates zero)
    for row in range(1, spec.steps + 1):
        gap = np.isnan(q[row, :, 0])
        if gap.any():
            q[row, gap] = q[row - 1, gap]
    samples = TimingSamples(**{k: np.concatenate(v) if v else np.zeros(0)
                               for k, v in pooled.items()})
    return q, omega, rates, stats, samples


def _part_rates(spec: FleetSpec, z: Any, first: int) -> Array:
    """A result file's bodies' rates, ``(rows, agents, 3)``: its ``rates`` where the worker
    recorded them (:func:`fta_hil.fleet.workers.records_rates`); else, on the kinematic plant,
    its commands a tick on (that plant's body rates are the rates it held; at rest at its
    first tick ``first``); else (a rigid run's part from before the rates were recorded) NaN:
    not known."""
    if "rates" in z.files:
        return np.asarray(z["rates"], dtype=np.float64)
    omega = np.asarray(z["omega"], dtype=np.float64)
    out = np.zeros((omega.shape[0] + 1, *omega.shape[1:]))
    if spec.plant != "kinematic":
        out.fill(np.nan)
    else:
        out[first + 1:] = omega[first:]
    return out


def _merge(spec: FleetSpec, procs: list[_Proc]
           ) -> tuple[Array, Array, Array, list[dict[str, Any]], TimingSamples]:
    """:func:`merge_parts` of a launch's processes."""
    return merge_parts(spec, [WorkerPart(p.agents, p.result, p.role,
                                         p.traj if p.killed_at is not None else None,
                                         p.record if p.killed_at is not None else None)
                              for p in procs])


def compare_to_reference(spec: FleetSpec, q: Array, changes: Sequence[dict[str, Any]] = (),
                         agents: Sequence[int] | None = None) -> tuple[bool, float]:
    """Whether ``q`` (the fleet's, or the columns of ``agents`` only) equals the in-process
    reference (:func:`reference_for`) bit for bit, and the largest difference (the same
    quaternion up to sign: a real-time run may differ by more than rounding)."""
    ref = reference_for(spec, changes)
    if agents is not None:
        ref = ref[:, list(agents)]
    sgn = np.where(np.sum(ref * q, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    return bool(np.array_equal(ref, q)), float(np.max(np.abs(ref - sgn * q)))


def write_run_files(out: Path, spec: FleetSpec, q: Array, omega: Array, rates: Array,
                    summary: dict[str, Any], samples: TimingSamples | None = None, *,
                    measured: dict[str, Array] | None = None) -> None:
    """A run's ``summary.json``, ``trajectory.npz`` (``q``, ``omega`` the commanded rates held
    over each tick, ``rates`` the bodies' own at each tick, ``x``, ``t``; with a measurement
    model ``q_measured`` and ``gyro_measured``: ``measured``, or :func:`measured_arrays` of
    them when not given) and (real time) ``timing.npz`` (every process's ``latency``,
    ``jitter``, ``busy`` and ``external_latency`` samples, s) in ``out``."""
    if measured is None:
        measured = measured_arrays(spec, q, rates)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    np.savez_compressed(out / "trajectory.npz", q=q, omega=omega, rates=rates,
                        x=so3.quat_log(q, libm=True), t=np.arange(spec.steps + 1) * spec.dt,
                        **measured)  # type: ignore[arg-type]
    if spec.mode == "realtime":
        sm = samples if samples is not None else TimingSamples()
        np.savez_compressed(out / "timing.npz", latency=sm.latency, jitter=sm.jitter,
                            busy=sm.busy, external_latency=sm.external_latency)


def measured_trajectory(model: SensorModel, q: Array, rates: Array) -> tuple[Array, Array]:
    """What the vehicles reported at each tick of a run whose truth is ``q`` (``(steps+1, n,
    4)``) and ``rates`` (``(steps+1, n, 3)``, the bodies' own rates at each tick, the gyros'
    truth: trajectory.npz's ``rates``, not the commands ``omega``): the attitude estimates
    ``(steps+1, n, 4)`` and gyro rates ``(steps+1, n, 3)``, the very numbers the vehicles sent
    (the same sensor replayed over the truth; primed at tick 0 at rest, as a vehicle's).
    Without a model: the truth."""
    steps, n = q.shape[0] - 1, q.shape[1]
    if rates.shape != (steps + 1, n, 3):
        raise ConfigError("rates", f"an array of shape {rates.shape}",
                          f"shape {(steps + 1, n, 3)} (the body rates at each tick of q)")
    qm = np.empty_like(q)
    wm = np.zeros((steps + 1, n, 3))
    for i in range(n):
        s = Sensor(i, model.att_noise, model.gyro_noise, model.gyro_bias, model.delay,
                   model.seed, _q4(q[0, i]), (0.0, 0.0, 0.0), 0)
        qm[0, i] = s.q
        wm[0, i] = s.w
        for k in range(1, steps + 1):
            s.sample(k, _q4(q[k, i]), _w3(rates[k, i]))
            qm[k, i] = s.q
            wm[k, i] = s.w
    return qm, wm


def _q4(r: Array) -> tuple[float, float, float, float]:
    return (float(r[0]), float(r[1]), float(r[2]), float(r[3]))


def _w3(r: Array) -> tuple[float, float, float]:
    return (float(r[0]), float(r[1]), float(r[2]))


def measured_arrays(spec: FleetSpec, q: Array, rates: Array) -> dict[str, Array]:
    """With a measurement model (docs/sensors.md), what the vehicles reported next to the
    truth ``q`` and the bodies' ``rates`` (:func:`measured_trajectory`): ``q_measured``
    (attitude estimates, as ``q``) and ``gyro_measured`` (rates, ``(steps+1, n, 3)``); without
    one, nothing (the vehicles reported ``q``)."""
    if not spec.sensor:
        return {}
    qm, wm = measured_trajectory(spec.sensor_model, q, rates)
    return {"q_measured": qm, "gyro_measured": wm}


def sensor_summary(spec: FleetSpec, q: Array, measured: dict[str, Array]) -> dict[str, Any] | None:
    """The summary's ``sensor`` section: the model and how far the reported attitudes
    (``measured``: :func:`measured_arrays` of the run) were from the truth ``q`` (the angle of
    ``q_meas^-1 q``, rad: mean, p99, max over every agent and tick); None without a model."""
    if not spec.sensor:
        return None
    qm = measured["q_measured"]
    dot = np.abs(np.sum(qm * q, axis=-1))
    err = 2.0 * np.arccos(np.clip(dot, 0.0, 1.0))
    return {**spec.sensor_model.to_dict(), "delay_s": spec.sensor_model.delay * spec.dt,
            "estimate_error_mean_rad": float(np.mean(err)),
            "estimate_error_p99_rad": float(np.percentile(err, 99)),
            "estimate_error_max_rad": float(np.max(err))}


def _results(launch: _Launch, wall: float, workers: int, compare: bool) -> FleetResult:
    """Merge, compare with the reference, summarise, and write the run's files."""
    spec, out, faults = launch.spec, launch.out, launch.faults
    q, omega, rates, stats, samples = _merge(spec, launch.procs)
    changes = param_changes(stats)
    eq: bool | None = None
    diff: float | None = None
    if compare and faults.keeps_reference(spec.mode):
        eq, diff = compare_to_reference(spec, q, changes)
    summary = fleet_summary(spec, q, wall, stats, eq, diff, workers, changes, samples)
    summary["controllers"] = controllers_summary(spec, launch.blocks, _worker_pids(launch),
                                                 launch.mpy)
    summary["network"] = network_section(fleet_endpoints(spec))
    measured = measured_arrays(spec, q, rates)  # the sensor replayed once, for both
    summary["sensor"] = sensor_summary(spec, q, measured)
    if spec.link == "serial":
        summary["serial"] = launch.links.serial
    if faults.active:
        summary["faults"] = _fault_report(spec, faults, launch.kills_done, stats, launch.fleet_t0)
    if launch.can_log is not None:
        summary["can_log"] = _can_log_summary(launch)
    summary["view"] = (launch.live.summary() if launch.view.live
                       else write_run_mcap(spec, launch.view, out, q, omega))
    write_run_files(out, spec, q, omega, rates, summary, samples, measured=measured)
    return FleetResult(spec, q, omega, wall, eq, diff, summary, samples.latency, samples.jitter,
                       samples.external_latency, rates)


def _can_log_summary(launch: _Launch) -> dict[str, Any]:
    """The recording's path, format and frame counts, as its worker wrote them (every frame, and
    the state frames among them)."""
    counts = [json.loads(p.result.with_suffix(".canlog.json").read_text())
              for p in launch.procs if p.role == "worker"]
    return {"path": str(launch.can_log), "format": counts[0]["format"],
            "frames": sum(c["frames"] for c in counts), "states": sum(c["states"] for c in counts)}


def _fault_report(spec: FleetSpec, faults: Faults, kills: dict[int, dict[str, Any]],
                  stats: list[dict[str, Any]], fleet_t0: float | None) -> dict[str, Any]:
    """Who noticed each death and return, when (in control periods), and the remaining graph."""
    g = spec.graph()
    A = g.csr
    h = spec.dt
    rep: dict[str, Any] = {"drop": faults.drop, "delay_s": faults.delay, "seed": faults.seed}
    mesh = [st.get("mesh", {}) for st in stats]
    rep["mesh_seen"] = int(sum(m.get("fault_seen", 0) for m in mesh))
    rep["mesh_dropped"] = int(sum(m.get("fault_dropped", 0) for m in mesh))
    rep["mesh_delayed"] = int(sum(m.get("fault_delayed", 0) for m in mesh))
    out = []
    for agent, kr in sorted(kills.items()):
        nbrs = [int(j) for j in A.indices[A.indptr[agent]:A.indptr[agent + 1]]]
        t_kill = (fleet_t0 or 0.0) + kr["killed_s"]
        t_back = None if kr.get("restart") is None else (fleet_t0 or 0.0) + kr["restart"]
        gone: dict[str, float | None] = {}
        back: dict[str, float | None] = {}
        for j in nbrs:
            st = next((s for s in stats if j in s["agents"] and s.get("role") == "worker"), None)
            evs = [] if st is None else [e for e in st.get("liveliness", []) if e["agent"] == agent]
            dead = [e["t"] for e in evs if not e["alive"] and e["t"] >= t_kill - 0.05]
            gone[str(j)] = (dead[0] - t_kill) / h if dead else None
            if t_back is not None:
                alive = [e["t"] for e in evs if e["alive"] and dead and e["t"] > dead[0]]
                back[str(j)] = (alive[0] - t_back) / h if alive else None
        comps = remaining_components(g, {agent})
        item = dict(kr)
        item.update({
            "neighbours": nbrs,
            "noticed_after_periods": gone,
            "max_noticed_after_periods": max((v for v in gone.values() if v is not None),
                                             default=None),
            "all_noticed": all(v is not None for v in gone.values()),
            "remaining_graph_connected": len(comps) == 1,
            "remaining_components": comps,
        })
        if t_back is not None:
            item["rejoin_seen_after_restart_periods"] = back
            item["rejoined"] = all(v is not None for v in back.values())
        out.append(item)
    rep["kills"] = out
    return rep


def reference_fleet(spec: FleetSpec) -> ReferenceFleet:
    """The in-process reference of ``spec`` at tick 0, under its wire model (MAVLink's float32
    attitudes and commands; the mesh backend's codec on neighbour states; the relay to external
    controllers): a lockstep fleet of ``spec`` equals it bit for bit, tick after tick."""
    from bridge.mavlink.px4_params import RateParams
    from firmware_model.params import ParamStore
    from fta_hil.fleet.reference import ReferenceFleet, WireModel

    g = spec.graph()
    stores = [ParamStore(p) for p in spec.params]
    rigid = spec.rigid()
    rate_stores = None if rigid is None else [RateParams(rigid.rate_params) for _ in range(g.n)]
    codec = spec.mesh.codec
    rt = None if codec.step == 0.0 else codec.roundtrip  # exact: states pass untouched

    def roundtrip(a: float, b: float, c: float) -> tuple[float, float, float]:
        assert rt is not None
        return rt((a, b, c))

    wire = WireModel.mavlink(roundtrip if rt is not None else None, relayed_to=spec.external)
    return ReferenceFleet.build(g, None, np.asarray(spec.x0), dt=spec.dt, stores=stores,
                                wire=wire, sensor=spec.sensor_model, rigid=rigid,
                                rate_stores=rate_stores)


def reference_for(spec: FleetSpec, changes: Sequence[dict[str, Any]] = (),
                  steps: int | None = None) -> Array:
    """The in-process reference's quaternions for ``spec`` (its first ``steps`` ticks; default
    all) under its wire model (MAVLink's float32 attitudes and commands; the mesh backend's
    codec on neighbour states; the relay to external controllers), with the run's parameter
    ``changes`` (:func:`param_changes`) applied at the tick each was first in force."""
    return reference_run(spec, changes, steps)[0]


def reference_run(spec: FleetSpec, changes: Sequence[dict[str, Any]] = (),
                  steps: int | None = None) -> tuple[Array, Array]:
    """:func:`reference_for`'s quaternions ``(steps+1, n, 4)`` and its plants' body rates at
    each tick ``(steps+1, n, 3)`` (body FRD, rad/s; at rest at tick 0): what a lockstep
    fleet's trajectory.npz holds as ``q`` and ``rates``."""
    from firmware_model.params import param_index

    fleet = reference_fleet(spec)
    stores = [c.params for c in fleet.controllers]
    rate_stores = None if fleet.plants is None else [p.params for p in fleet.plants]
    g = fleet.graph
    n_steps = spec.steps if steps is None else steps
    out = np.empty((n_steps + 1, g.n, 4))
    out[0] = fleet.q
    rates = np.zeros((n_steps + 1, g.n, 3))
    due = sorted(changes, key=lambda c: int(c["tick"]))  # stable: the order they were taken
    nxt = 0
    for k in range(n_steps):
        while nxt < len(due) and int(due[nxt]["tick"]) <= k:
            ch = due[nxt]
            name, agent = str(ch["name"]), int(ch["agent"])
            if rate_stores is not None and param_index(name) < 0:  # the vehicle's rate loop
                rate_stores[agent].set(name, float(ch["new"]))
            else:
                stores[agent].set(name, float(ch["new"]))
            nxt += 1
        fleet.step()
        out[k + 1] = fleet.q
        assert fleet.omega is not None  # after a step: the body rates over it
        rates[k + 1] = fleet.omega
    return out, rates


_REJECTIONS = ("unsigned_rejected", "bad_signature", "replayed")


def param_changes(stats: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every parameter change the workers' vehicles accepted during the run (see
    :meth:`fta_hil.fleet.workers._Worker._param_changed`), in time order (then tick, then agent;
    one vehicle's in the order it took them)."""
    rows = [dict(c) for st in stats for c in st.get("param_changes", [])]
    rows.sort(key=lambda c: (float(c["t_s"]), int(c["tick"]), int(c["agent"])))
    return rows


def param_refusals(stats: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The vehicles that refused a PARAM_SET (unknown name or value out of range), with how
    many."""
    vehicles = sorted((v for st in stats for v in st.get("vehicles", [])),
                      key=lambda v: int(v["agent"]))
    return [{"agent": int(v["agent"]), "sysid": int(v["sysid"]), "network": int(v["network"]),
             "refused": int(v["params_refused"])}
            for v in vehicles if int(v.get("params_refused", 0)) > 0]


def _verdict_fields(v: Verdict) -> dict[str, Any]:
    return {"summary": v.summary, "theorem1": v.theorem1, "theorem2": v.theorem2,
            "bound": v.bound, "gain": v.gain, "n_lipschitz": v.n_lipschitz}


def theorem_over_run(spec: FleetSpec, changes: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """What the theory (:func:`fta_hil.core.theory.assess` of ``Protocol.of_firmware``) says of
    the parameters in force over the run, from ``x(0)``; marks each change with
    ``alters_theorem`` (the verdict after it differs from the one before).

    ``initial``: from the spec's parameters, valid until the first change that altered the
    verdict (``valid_until_s``/``valid_until_tick``; None: for the whole run). ``final``: from
    the parameters in force at the end, since the last such change (``valid_from_s``/
    ``valid_from_tick``; 0: the initial verdict). ``run_bound``: a bound on the convergence
    time for the run as it went, the largest of the bounds of the parameter sets in force (each
    gives ``dV/dt <= -V(0)/bound`` while it is, with the same ball from Lemma 1); None unless
    Theorem 1 held for every one of them."""
    from fta_hil.core.protocols import Protocol
    from fta_hil.core.theory import assess

    g = spec.graph()
    x0 = np.asarray(spec.x0)
    params = [dict(p) for p in spec.params]
    proto = Protocol.of_firmware(params)
    verdicts = [assess(g, proto, x0)]
    starts: list[dict[str, Any] | None] = [None]  # the change that started each verdict
    for ch in changes:
        params[int(ch["agent"])][str(ch["name"])] = float(ch["new"])
        p = Protocol.of_firmware(params)
        altered = False
        if p != proto:
            proto = p
            v = assess(g, proto, x0)
            if v != verdicts[-1]:
                altered = True
                verdicts.append(v)
                starts.append(ch)
        ch["alters_theorem"] = altered
    initial = _verdict_fields(verdicts[0])
    first = starts[1] if len(starts) > 1 else None
    initial["valid_until_s"] = None if first is None else float(first["t_s"])
    initial["valid_until_tick"] = None if first is None else int(first["tick"])
    final = _verdict_fields(verdicts[-1])
    last = starts[-1]
    final["valid_from_s"] = 0.0 if last is None else float(last["t_s"])
    final["valid_from_tick"] = 0 if last is None else int(last["tick"])
    bounds = [v.bound for v in verdicts]
    run_bound = None if any(b is None for b in bounds) else max(b for b in bounds if b is not None)
    return {"changed": first is not None, "initial": initial, "final": final,
            "run_bound": run_bound, "verdicts": len(verdicts)}


def signing_summary(spec: FleetSpec, stats: list[dict[str, Any]]) -> dict[str, Any]:
    """Signing on/off and, per vehicle (by agent, with its sysid and MAVLink network), the
    frames its vehicle refused as unsigned, badly signed or replayed (and the same for its
    offboard link), with totals."""
    vehicles = sorted((v for st in stats for v in st.get("vehicles", [])),
                      key=lambda v: int(v["agent"]))
    per: list[dict[str, Any]] = []
    total = dict.fromkeys(_REJECTIONS, 0)
    for v in vehicles:
        own = {k: int(v.get(k, 0)) for k in _REJECTIONS}
        off = {k: int(v.get("offboard", {}).get(k, 0)) for k in _REJECTIONS}
        for k in _REJECTIONS:
            total[k] += own[k] + off[k]
        per.append({"agent": int(v["agent"]), "sysid": int(v["sysid"]),
                    "network": int(v["network"]), **own, "offboard": off})
    return {"enabled": spec.signing_key_file is not None, "key_file": spec.signing_key_file,
            "rejected_total": total, "vehicles": per}


def fleet_summary(spec: FleetSpec, q: Array, wall: float, stats: list[dict[str, Any]],
                  eq: bool | None, diff: float | None, workers: int,
                  changes: list[dict[str, Any]], samples: TimingSamples | None = None
                  ) -> dict[str, Any]:
    """The summary of a whole fleet's trajectory ``q`` (``summary.json``, less the sections
    of the launch: controllers, serial, faults, network), from the processes' ``stats`` and
    (real time) their pooled timing ``samples`` (:func:`merge_parts`)."""
    x = so3.quat_log(q, libm=True)
    g = spec.graph()
    t = np.arange(spec.steps + 1, dtype=np.float64) * spec.dt
    dis = np.array([max_pairwise_disagreement(xk) for xk in x], dtype=np.float64)
    V = np.array([lyapunov_v(g, xk) for xk in x])
    theorem = theorem_over_run(spec, changes)
    final, bound = theorem["final"], theorem["run_bound"]
    tol = disagreement_band(spec.dt, [p["FTA_GAIN"] for p in spec.params])
    T = convergence_time(t, dis, tol)
    agent_ticks = spec.n * spec.steps
    timing = [st["timing"] for st in stats if "timing" in st]
    rt = realtime_section(timing, samples or TimingSamples()) if timing else None
    return {
        "failed": False,
        "mode": spec.mode,
        "transport": spec.transport,
        "workers": workers,
        "agents": spec.n,
        # agents whose controller ran outside the fleet (docs/hil.md)
        "external": list(spec.external),
        # the external controllers' offboard link: udp, or serial (the "serial" section)
        "link": spec.link,
        "dt": spec.dt,
        "steps": spec.steps,
        # the plant: kinematic (the paper's), or rigid with its inertia, torque and rate loop
        "plant": spec.plant_summary(),
        # the verdict for the parameters in force at the end (the spec's, when no change
        # altered it); theorem: the initial and final verdicts and the bound for the run
        "theory": {k: final[k] for k in ("summary", "theorem1", "theorem2", "bound")},
        "theorem": theorem,
        "param_changes": changes,
        "param_refusals": param_refusals(stats),
        "tol": tol,
        "convergence_time": T,
        "within_bound": None if bound is None or T is None else bool(T <= bound),
        "initial_disagreement": float(dis[0]),
        "final_disagreement": float(dis[-1]),
        "final_V": float(V[-1]),
        "equal_to_reference": eq,
        "max_abs_diff_to_reference": diff,
        "wall_time_s": wall,
        "agent_ticks_per_s": agent_ticks / wall if wall > 0 else math.nan,
        # every worker's hot path compiled (mypyc) or not: see bridge.accel
        "compiled": (all(bool(st.get("compiled", False)) for st in stats
                         if st.get("role") != "killed") if stats else None),
        "realtime": rt,
        "signing": signing_summary(spec, stats),
        "workers_stats": stats,
    }

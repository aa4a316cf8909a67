"""One fleet worker process: ``python -m fta_hil.fleet.process --spec SPEC --agents A-B --result R``.

Runs agents ``A..B`` of the fleet spec in lockstep over the spec's transport and writes their
trajectory (``q``, ``omega``; ``rates``, the bodies' own, on the rigid plant or with a
measurement model) and timing to ``R`` (``.npz``; in real time also the raw
``latency`` and ``jitter`` samples, s). Exits 0 on success, 2 on bad
input, 3 when the fleet cannot proceed (a peer or an external controller never answered; a
lockstep worker then still writes ``R`` with the ticks it completed, its statistics saying
``error`` and ``ticks_done``, and so it does when the launcher stops it with SIGTERM).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from bridge.accel import status as accel_status
from bridge.mesh.base import NeighbourBus
from bridge.mesh.registry import MeshSite
from fta_hil.errors import ConfigError, FleetError, FtaHilError
from fta_hil.fleet.gcs_zenoh import start_relay, stop_relay
from fta_hil.fleet.spec import FleetSpec
from fta_hil.fleet.workers import LockstepWorker, RealtimeWorker, vehicle_counts

if TYPE_CHECKING:
    from bridge.mavlink_zenoh import GcsRelay
    from bridge.mesh.can_tools import CanRecorder


def _open_bus(spec: FleetSpec, ids: list[int], a: argparse.Namespace) -> NeighbourBus:
    """This worker's bus, opened by the spec's mesh backend (:mod:`bridge.mesh.registry`) with
    the endpoints the launcher gave (``--zenoh-router``, or ``--zenoh-listen`` and
    ``--zenoh-connect``)."""
    mesh = spec.mesh
    if mesh.endpoints and a.zenoh_router is None and a.zenoh_listen is None:
        raise FtaHilError(f"transport {mesh.name} needs --zenoh-router tcp/127.0.0.1:PORT or "
                          "--zenoh-listen 127.0.0.1:PORT")
    connect = tuple(p for p in (a.zenoh_connect or "").split(",") if p)
    return mesh.open(MeshSite(spec.fleet, tuple(ids), spec.dt, spec.mode == "realtime",
                              router=a.zenoh_router, listen=a.zenoh_listen, connect=connect))


def _prefault(w: RealtimeWorker) -> None:
    """Touch the arrays a real-time run fills tick by tick, before its first tick: no page
    fault in the loop (numpy asks for huge pages for arrays >= 4 MiB, and a huge-page fault may
    compact memory first), and a resident set that does not grow with them (``bench soak``).
    Every element is written by the run anyway (``q`` is NaN until then)."""
    w.q.fill(np.nan)
    for a in (w.omega, w.jitter, w.busy, w._latency, w._ext_latency):
        a.fill(0.0)
    if w.rates is not None:
        w.rates.fill(0.0)
    w.skipped.fill(False)


def _per_tick(w: RealtimeWorker) -> dict[str, Any]:
    """A real-time run's per-tick timing (s) and deadline misses, for analyses over time
    (``fta-hil bench soak``). A miss is the run loop's ``end > due + h``, here ``jitter + busy >
    h``: both differences are exact (Sterbenz), so the two agree except for an end within
    one rounding of ``due + h`` (about 1e-11 s); a skipped tick (given up after a stall) is a
    miss."""
    missed = ((w.jitter + w.busy) > w.spec.dt) | w.skipped
    return {"jitter": w.jitter, "busy": w.busy, "missed": missed, "skipped": w.skipped}


def _die_with_parent(parent: int) -> None:
    """Linux: ask the kernel to SIGTERM this worker if its launcher ``parent`` dies (even by
    SIGKILL), so no worker outlives the fleet that started it. A launcher that died before this
    call (the race PR_SET_PDEATHSIG cannot see) is caught by comparing the parent pid."""

    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes
        import signal

        libc = ctypes.CDLL(None, use_errno=True)
        pr_set_pdeathsig = 1
        libc.prctl(pr_set_pdeathsig, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):  # not available: the launcher still reaps by PID
        return
    if os.getppid() != parent:
        raise SystemExit(4)


def parse_agents(text: str) -> list[int]:
    """``"A-B"``, ``"A"`` or a comma list of those (0-based, inclusive)."""
    ids: list[int] = []
    try:
        for part in text.split(","):
            lo, _, hi = part.partition("-")
            ids.extend(range(int(lo), int(hi or lo) + 1))
    except ValueError:
        raise FtaHilError(f"--agents = {text!r}; allowed: A, A-B or a comma list of those "
                          "(0-based agent indices)") from None
    if not ids or len(set(ids)) != len(ids) or min(ids) < 0:
        raise FtaHilError(f"--agents = {text!r}; allowed: distinct indices >= 0")
    return ids


def _wait_go(go: Path, timeout: float) -> float:
    """Block until the launcher writes ``go`` (the fleet's start time, monotonic s)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return float(go.read_text())
        except (FileNotFoundError, ValueError):
            pass
        if time.monotonic() > deadline:
            raise FleetError(f"no start signal ({go}) within {timeout} s")
        time.sleep(0.002)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="fta_hil.fleet.process")
    ap.add_argument("--spec", type=Path, required=True)
    ap.add_argument("--agents", required=True, help="A-B (inclusive, 0-based)")
    ap.add_argument("--result", type=Path, required=True)
    ap.add_argument("--tlog-dir", type=Path)
    ap.add_argument("--zenoh-router")
    ap.add_argument("--zenoh-listen", help="peer mode: HOST:PORT to listen on (loopback)")
    ap.add_argument("--zenoh-connect", help="peer mode: HOST:PORT,... of the neighbour workers")
    ap.add_argument("--die-with-parent", type=int, metavar="PID",
                    help="terminate when process PID (the launcher) dies (set by fta-hil fleet)")
    ap.add_argument("--ready-file", type=Path, help="real time: write this file when set up...")
    ap.add_argument("--go-file", type=Path, help="...then start at the monotonic time it holds")
    ap.add_argument("--start-at", type=float, help="real time: monotonic s of the fleet's tick 0")
    ap.add_argument("--first-tick", type=int, default=0, help="real time: the first tick to run")
    ap.add_argument("--not-before", type=float,
                    help="sleep until this monotonic time before joining the mesh (a restart)")
    ap.add_argument("--traj", type=Path, help="real time: write the trajectory here row by row")
    ap.add_argument("--record", type=Path, help="keep the tick counter, misses and (real time) "
                    "timing samples in this mapped file as the run goes (fta_hil.fleet.record)")
    ap.add_argument("--signing-key", type=Path, metavar="FILE",
                    help="MAVLink 2 signing key file (overrides the spec's signing_key_file)")
    ap.add_argument("--gcs", choices=("udp", "zenoh"),
                    help="the vehicles' ground-station links (overrides the spec's gcs)")
    # real time without the launcher: the start agreed over the mesh (fta_hil.fleet.sync)
    ap.add_argument("--sync-start", action="store_true",
                    help="real time: agree on the start with the other processes over Zenoh")
    ap.add_argument("--quorum", type=int, help="--sync-start: agents joined before the start "
                    "is agreed (default: all of the spec's)")
    ap.add_argument("--sync-lead", type=float, default=0.5,
                    help="--sync-start: the start lies this far after its proposal (s)")
    ap.add_argument("--join-timeout", type=float, default=60.0,
                    help="--sync-start: how long to wait for the quorum (s)")
    ap.add_argument("--can-log", type=Path, metavar="FILE",
                    help="transport can: record the fleet's CAN channel to FILE (.asc, .blf, "
                    ".log) and its frame count to RESULT with suffix .canlog.json")
    ap.add_argument("--check-spec", action="store_true",
                    help="refuse (exit 2) before tick 0 when another process of the fleet runs "
                    "another spec (bridge.mesh.zenoh_spec; set by fta-hil agent)")
    return ap


def _load_spec(a: argparse.Namespace) -> tuple[FleetSpec, str]:
    """This process's spec (the file's, with its own signing key path and ground-station
    link) and the file spec's digest: what every process of the fleet must share (the options
    a process adds for itself, and its relay's port, are not part of it)."""
    spec = FleetSpec.from_json(a.spec.read_text())
    digest = spec.digest()
    if a.signing_key is not None:
        from dataclasses import replace

        spec = replace(spec, signing_key_file=str(a.signing_key.resolve()))
    if a.gcs is not None:
        from dataclasses import replace

        spec = replace(spec, gcs=a.gcs)
    return spec, digest


def _new_worker(spec: FleetSpec, ids: list[int], bus: NeighbourBus, a: argparse.Namespace
                ) -> LockstepWorker | RealtimeWorker:
    if spec.mode == "realtime":
        return RealtimeWorker(spec, ids, bus, tlog_dir=a.tlog_dir, first_tick=a.first_tick,
                              traj_path=a.traj, record_path=a.record)
    return LockstepWorker(spec, ids, bus, tlog_dir=a.tlog_dir, record_path=a.record)


class _Guard:
    """``--check-spec``: this process's spec token and its look at the others'
    (:class:`bridge.mesh.zenoh_spec.SpecGuard`); a mismatch is a :class:`ConfigError` naming
    both digests and the other process's agents (exit status 2)."""

    def __init__(self, bus: NeighbourBus, spec: FleetSpec, ids: list[int], digest: str,
                 path: Path) -> None:
        from bridge.mesh.zenoh_spec import SpecGuard

        session = getattr(bus, "session", None)
        if session is None:
            raise FtaHilError(f"--check-spec: transport {spec.transport!r} has no Zenoh session; "
                              "allowed: zenoh")
        self.path = path
        self.guard = SpecGuard(session, spec.fleet, digest, ids)

    def _refuse(self, e: Exception) -> ConfigError:
        from bridge.mesh.zenoh_spec import SpecMismatchError

        assert isinstance(e, SpecMismatchError)
        return ConfigError("--spec", str(self.path), f"the spec of the fleet's other processes "
                           f"(the process of agents {_chunk(e.other_agents)} runs spec sha256 "
                           f"{e.other[:16]}...)", f"this process, agents {_chunk(e.agents)}, "
                           f"read spec sha256 {e.digest[:16]}...: refused before tick 0; copy "
                           "one spec file to every host")

    def check(self) -> None:
        from bridge.mesh.zenoh_spec import SpecMismatchError

        try:
            self.guard.check()
        except SpecMismatchError as e:
            raise self._refuse(e) from None

    def confirm(self) -> None:
        from bridge.mesh.zenoh_spec import SpecMismatchError

        try:
            self.guard.confirm()
        except SpecMismatchError as e:
            raise self._refuse(e) from None

    def close(self) -> None:
        self.guard.close()


def _chunk(ids: tuple[int, ...]) -> str:
    from bridge.mesh.zenoh_sync import agents_chunk

    return agents_chunk(ids).replace("_", ", ")


def _get_ready(w: LockstepWorker | RealtimeWorker, bus: NeighbourBus, spec: FleetSpec,
               a: argparse.Namespace, guard: _Guard | None = None) -> None:
    """Every neighbour outside this worker reachable (with ``guard``: every process seen
    meanwhile, and at the end every process alive, of the same spec), then (real time) the
    start time: from the launcher's go file once this worker said it is ready, or given (a
    restart)."""
    for ag in w.agents:
        if guard is None:
            bus.wait_alive(ag.i, spec.peer_timeout)
            continue
        want = set(ag.neighbours)
        deadline = time.monotonic() + spec.peer_timeout
        while True:  # short waits, the other processes' spec tokens looked at in between
            guard.check()
            left = deadline - time.monotonic()
            if want <= bus.wait_alive(ag.i, max(0.0, min(0.05, left))) or left <= 0:
                break
    if guard is not None:
        guard.confirm()
    if isinstance(w, RealtimeWorker):
        _prefault(w)
        if a.ready_file is not None and a.go_file is not None:
            a.ready_file.write_text(str(os.getpid()))
            w.start_at = _wait_go(a.go_file, spec.peer_timeout + 30.0)
        elif a.start_at is not None:
            w.start_at = a.start_at


def _part_info(spec: FleetSpec, a: argparse.Namespace, digest: str | None = None
               ) -> dict[str, Any]:
    """What makes a result file a part of a run that ``fta-hil join`` can merge: the spec's
    digest (``digest``: the spec file's, default ``spec``'s), the host, and the addresses this
    process used (the ``network`` section)."""
    import platform

    from fta_hil.fleet.network import fleet_endpoints, network_section

    eps = [("--router", a.zenoh_router)] if a.zenoh_router else []
    if a.zenoh_listen:
        eps.append(("--listen", f"tcp/{a.zenoh_listen}"))
    eps += [("--connect", f"tcp/{c}") for c in (a.zenoh_connect or "").split(",") if c]
    return {"spec_sha256": spec.digest() if digest is None else digest, "host": platform.node(),
            "network": network_section([*eps, *fleet_endpoints(spec)])}


def _run_and_save(w: LockstepWorker | RealtimeWorker, spec: FleetSpec, ids: list[int], result: Path,
                  t0: float, sync: Any = None, info: dict[str, Any] | None = None) -> None:
    """Run the worker; write its trajectory, statistics and (real time) timing to ``result``
    (``t0``: ``perf_counter`` when the bus was open, for the set-up time; ``info``: added to
    the statistics, and the spec's JSON goes into ``result`` as ``spec``)."""
    t_run = time.perf_counter()
    run_start_monotonic = time.monotonic()  # comparable across processes (Linux)
    cpu0 = time.thread_time()
    error: FleetError | None = None
    if isinstance(w, LockstepWorker):
        # a lockstep run that cannot go on (a controller never answered, the launcher stopped
        # it after another worker failed) keeps the ticks it has done: saved, then re-raised
        previous = signal.signal(signal.SIGTERM, _stopped)
        try:
            w.run()
        except FleetError as e:
            error = e
        finally:
            signal.signal(signal.SIGTERM, previous)
    else:
        w.run()
    t_end = time.perf_counter()
    stats = {"agents": ids, "setup_s": t_run - t0, "run_s": t_end - t_run,
             # CPU time of the loop's thread (not Zenoh's): with idle "spin" about run_s, with
             # "sleep" the ticks' work only
             "loop_cpu_s": time.thread_time() - cpu0,
             "mesh_wait_s": w.t_wait_mesh, "barrier_wait_s": w.t_barrier,
             "mavlink_wait_s": w.t_wait_mav,
             # of run_s: PX4's handshake before the first tick (lockstep: with the wait for
             # the external controllers to fly it)
             "preflight_s": w.t_preflight,
             "republished": w.republished,
             "mesh": getattr(w.bus, "counters", {}),
             "signing": spec.signing_key_file is not None,
             "vehicles": vehicle_counts(w.agents),
             "param_changes": w.param_changes,
             "run_start_monotonic": run_start_monotonic,
             "compiled": bool(accel_status()["compiled"]), **(info or {})}
    arrays: dict[str, Any] = {"spec": spec.to_json()}
    if isinstance(w, RealtimeWorker):
        stats["timing"] = w.timing()
        stats["liveliness"] = w.liveliness
        stats["start_at"] = w.start_at
        if sync is not None:  # the start agreed over the mesh, the clock offset, late joiners
            from fta_hil.fleet.sync import sync_report

            stats["sync"] = sync_report(sync, w)
        arrays.update(_per_tick(w))
        # the raw samples behind the timing statistics (for the plots)
        arrays["latency"] = np.asarray(w.latency, dtype=np.float64)
        arrays["external_latency"] = np.asarray(w.external_latency, dtype=np.float64)
    if error is not None:
        assert isinstance(w, LockstepWorker)
        done = w.tick  # ticks completed: rows q[0 .. done], omega[0 .. done - 1]
        stats["error"] = str(error)
        stats["ticks_done"] = done
        arrays.update(q=w.q[:done + 1], omega=w.omega[:done], stats=json.dumps(stats, default=str))
        if w.rates is not None:
            arrays["rates"] = w.rates[:done + 1]
        np.savez(result, **arrays)
        raise error
    stats["ticks_done"] = spec.steps
    arrays.update(q=w.q, omega=w.omega, stats=json.dumps(stats, default=str))
    if w.rates is not None:  # the bodies' own rates (fta_hil.fleet.workers.records_rates)
        arrays["rates"] = w.rates
    np.savez(result, **arrays)


def _run_synced(w: LockstepWorker | RealtimeWorker, bus: NeighbourBus, spec: FleetSpec,
                ids: list[int], a: argparse.Namespace, t0: float, digest: str,
                guard: _Guard | None = None) -> None:
    """Real time, started by hand: the start agreed with the other processes over the mesh
    (:mod:`fta_hil.fleet.sync`), then the run; the agreement stays up to answer late joiners."""
    from fta_hil.fleet.sync import StartSync

    if not isinstance(w, RealtimeWorker):
        raise FtaHilError(f"--sync-start: mode = {spec.mode!r}; allowed: realtime (lockstep "
                          "needs no agreed start)")
    sync = StartSync(spec, ids, bus, quorum=spec.n if a.quorum is None else a.quorum,
                     lead=a.sync_lead, timeout=a.join_timeout, digest=digest,
                     check=None if guard is None else guard.check)
    try:
        _prefault(w)
        sync.agree(w, bus)
        if guard is not None:
            guard.confirm()
        _run_and_save(w, spec, ids, a.result, t0, sync, info=_part_info(spec, a, digest))
    finally:
        sync.close()


class _StoppedError(FleetError):
    """SIGTERM during a lockstep run: the launcher stops this worker (another one failed)."""


def _stopped(signum: int, frame: object) -> None:
    raise _StoppedError("stopped by the launcher (SIGTERM) while running")


def _serve(a: argparse.Namespace) -> None:
    """Load the spec, join the mesh, run the agents, write the result; close the bus."""
    spec, digest = _load_spec(a)
    ids = parse_agents(a.agents)
    if a.not_before is not None:  # a restart: load everything, join the mesh just in time
        spec.mesh.load()
        time.sleep(max(0.0, a.not_before - time.monotonic()))
    recorder = _can_recorder(spec, a)  # before the bus: its first heartbeats are recorded
    try:
        relay, spec = start_relay(spec, ids, a.zenoh_router)  # gcs = "zenoh" only (docs/hosts.md)
        _serve_bus(a, spec, ids, digest, relay)
    finally:
        if recorder is not None:
            _close_recorder(recorder, a.result)


def _can_recorder(spec: FleetSpec, a: argparse.Namespace) -> CanRecorder | None:
    """``--can-log``: a passive node on this worker's CAN channel writing every frame (None
    without the option)."""
    if a.can_log is None:
        return None
    if spec.transport != "can":
        raise ConfigError("--can-log", str(a.can_log), "only with transport can",
                          f"transport {spec.transport!r}")
    from bridge.mesh.can_bus import site_settings
    from bridge.mesh.can_tools import CanRecorder

    where = site_settings(spec.fleet)  # the worker's own bus: virtual, socketcan or socketcand
    return CanRecorder(where.pop("channel"), a.can_log, where.pop("interface"), **where)


def _close_recorder(recorder: CanRecorder, result: Path) -> None:
    """Close the log once the bus has closed (its leaving heartbeats are in it); its count goes
    to ``RESULT.canlog.json`` for the launcher's summary."""
    frames = recorder.close()
    result.with_suffix(".canlog.json").write_text(json.dumps(
        {"path": str(recorder.path), "format": recorder.format, "frames": frames,
         "states": recorder.states}))


def _serve_bus(a: argparse.Namespace, spec: FleetSpec, ids: list[int], digest: str,
               relay: GcsRelay | None) -> None:
    bus = _open_bus(spec, ids, a)
    t0 = time.perf_counter()
    guard: _Guard | None = None
    try:
        # the spec token goes out before the agents' alive tokens (and the start agreement's
        # member token): a process that sees those of this one sees its spec first
        guard = _Guard(bus, spec, ids, digest, a.spec) if a.check_spec else None
        with _new_worker(spec, ids, bus, a) as w:
            if a.sync_start:
                _run_synced(w, bus, spec, ids, a, t0, digest, guard)
            else:
                _get_ready(w, bus, spec, a, guard)
                _run_and_save(w, spec, ids, a.result, t0, info=_part_info(spec, a, digest))
    finally:
        if guard is not None:
            guard.close()
        bus.close()
        stop_relay(relay)


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    if a.die_with_parent is not None:
        _die_with_parent(a.die_with_parent)
    try:
        _serve(a)
    except FleetError as e:
        print(f"fta_hil.fleet.process: {e}", file=sys.stderr)
        return 3
    except (FtaHilError, ValueError) as e:
        print(f"fta_hil.fleet.process: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

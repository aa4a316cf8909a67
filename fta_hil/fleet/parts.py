"""The parts of a distributed run: what each ``fta-hil agent`` process reports for its agents,
and ``fta-hil join``, which merges the parts (``agentsA-B.npz``, possibly from several hosts'
folders) into the result of a one-machine ``fta-hil fleet``: the same ``summary.json``,
``trajectory.npz``, plots and comparison with the in-process reference.

A part is the result file of :mod:`fta_hil.fleet.process`: ``q``, ``omega``, ``stats`` (with
``agents``, ``ticks_done``, ``spec_sha256``: :meth:`FleetSpec.digest`, ``host``, ``network``)
and ``spec`` (the spec's JSON). Parts are refused by name, before anything is written: a file
that is not a part, parts of different specs (their digests differ), agents covered twice or
not at all, a part that stopped before the end (its agents and the tick).
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from fta_hil.errors import ConfigError
from fta_hil.fleet.spec import FleetSpec

if TYPE_CHECKING:
    from fta_hil.fleet.launch import FleetResult

__all__ = ["Part", "expand_parts", "join_parts", "load_part", "part_rows", "read_run"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Part:
    path: Path
    agents: list[int]
    stats: dict[str, Any]
    spec: FleetSpec
    q: Array

    @property
    def digest(self) -> str:
        return str(self.stats.get("spec_sha256") or self.spec.digest())


def _ranges(ids: Sequence[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``"0-2, 5"``."""
    from bridge.mesh.zenoh_sync import agents_chunk

    return agents_chunk(ids, ", ")


def load_part(path: Path) -> Part:
    """One part file; a file that is not one is a :class:`ConfigError` naming it."""
    allowed = "an agentsA-B.npz written by fta-hil agent"
    try:
        with np.load(path) as z:
            stats = json.loads(str(z["stats"]))
            spec = FleetSpec.from_json(str(z["spec"]))
            q = np.asarray(z["q"], dtype=np.float64)
    except OSError as e:
        raise ConfigError("part", str(path), allowed, e.strerror or str(e)) from None
    except (KeyError, ValueError, TypeError) as e:
        raise ConfigError("part", str(path), allowed, f"{type(e).__name__}: {e}") from None
    return Part(path, [int(i) for i in stats["agents"]], stats, spec, q)


def expand_parts(items: Sequence[Path]) -> list[Path]:
    """Folders (their ``agents*.npz``) and files, in order, each once."""
    out: list[Path] = []
    for it in items:
        if it.is_dir():
            found = sorted(it.glob("agents*.npz"))
            if not found:
                raise ConfigError("RUN_DIR", str(it), "a folder holding agentsA-B.npz parts "
                                  "(fta-hil agent --out)", "none found")
            out += found
        else:
            out.append(it)
    seen: list[Path] = []
    for p in out:
        if p.resolve() not in [s.resolve() for s in seen]:
            seen.append(p)
    return seen


def _check(parts: list[Part]) -> FleetSpec:
    """The spec the parts share; refuse different specs, gaps, overlaps and stopped parts."""
    first = parts[0]
    for p in parts[1:]:
        if p.digest != first.digest:
            raise ConfigError("part", str(p.path), f"a part of the spec of {first.path} "
                              f"(sha256 {first.digest[:12]}...)", f"agents {_ranges(p.agents)} "
                              f"ran a different spec (sha256 {p.digest[:12]}...)")
    spec = first.spec
    owner: dict[int, Path] = {}
    stopped: list[str] = []
    for p in parts:
        for i in p.agents:
            if i in owner:
                raise ConfigError("part", str(p.path), "parts covering each agent once",
                                  f"agent {i} is in {owner[i]} too")
            owner[i] = p.path
        done = int(p.stats.get("ticks_done", spec.steps))
        if p.stats.get("error") or done < spec.steps:
            stopped.append(f"{p.path}: agents {_ranges(p.agents)} stopped at tick {done} of "
                           f"{spec.steps}: {p.stats.get('error', 'no error recorded')}")
    missing = [i for i in range(spec.n) if i not in owner]
    if missing:  # a process lost mid-run leaves no part: named first, then who stopped
        raise ConfigError("parts", ", ".join(str(p.path) for p in parts),
                          f"parts covering all {spec.n} agents of the spec",
                          "; ".join([f"agents {_ranges(missing)} are in none (their process "
                                     "wrote no part: lost, or its part not copied here)",
                                     *stopped]))
    if stopped:
        raise ConfigError("part", stopped[0].partition(": ")[0], "parts of a run that ended",
                          "; ".join(s.partition(": ")[2] if k == 0 else s
                                    for k, s in enumerate(stopped)))
    return spec


def join_parts(items: Sequence[Path], out: Path, *, compare: bool = True) -> Any:
    """Merge the parts found in ``items`` into ``out`` (``summary.json``, ``trajectory.npz``,
    real time ``timing.npz``) as ``fta-hil fleet`` would have; the
    :class:`fta_hil.fleet.launch.FleetResult`."""
    from fta_hil.fleet.controllers import controllers_summary
    from fta_hil.fleet.fault_plan import Faults
    from fta_hil.fleet.launch import (
        FleetResult,
        WorkerPart,
        compare_to_reference,
        fleet_summary,
        measured_arrays,
        merge_parts,
        param_changes,
        sensor_summary,
        write_run_files,
    )
    from fta_hil.fleet.network import fleet_endpoints, merge_sections, network_section

    paths = expand_parts(items)
    if not paths:
        raise ConfigError("RUN_DIR_OR_PART", [str(i) for i in items], "one or more part files "
                          "or folders of them")
    parts = sorted((load_part(p) for p in paths), key=lambda p: min(p.agents))
    spec = _check(parts)
    q, omega, rates, stats, samples = merge_parts(spec, [WorkerPart(p.agents, p.path)
                                                         for p in parts])
    changes = param_changes(stats)
    eq: bool | None = None
    diff: float | None = None
    if compare and Faults.from_dict(spec.faults).keeps_reference(spec.mode):
        eq, diff = compare_to_reference(spec, q, changes)
    # the slowest process's set-up and run: the run's wall time as its last part saw it
    wall = max(float(st.get("setup_s", 0.0)) + float(st.get("run_s", 0.0)) for st in stats)
    summary = fleet_summary(spec, q, wall, stats, eq, diff, len(parts), changes, samples)
    blocks = [p.agents for p in parts]
    summary["controllers"] = controllers_summary(spec, blocks, [], None)
    summary["network"] = merge_sections([st.get("network", {}) for st in stats]
                                        + [network_section(fleet_endpoints(spec))])
    measured = measured_arrays(spec, q, rates)  # the sensor replayed once, for both
    summary["sensor"] = sensor_summary(spec, q, measured)
    summary["parts"] = [{"file": str(p.path), "agents": p.agents, "host": p.stats.get("host"),
                         "spec_sha256": p.digest} for p in parts]
    clocks = clock_rows(parts)
    if clocks:
        summary["clocks"] = clocks
    write_run_files(out, spec, q, omega, rates, summary, samples, measured=measured)
    return FleetResult(spec, q, omega, wall, eq, diff, summary, samples.latency, samples.jitter,
                       samples.external_latency, rates)


def clock_rows(parts: Sequence[Part]) -> list[dict[str, Any]]:
    """Real time started by hand: per agent, its process's clock against the fleet clock (the
    proposer's), as the start agreement measured it (``fta_hil.fleet.sync``): offset (the
    reference clock minus this one), round trip, samples, whether it joined late."""
    rows: list[dict[str, Any]] = []
    for p in parts:
        sy = p.stats.get("sync")
        if not sy:
            continue
        for i in p.agents:
            rows.append({"agent": i, "host": p.stats.get("host"), "member": sy.get("member"),
                         "proposer": sy.get("proposer"),
                         "clock_offset_s": sy.get("clock_offset_s", 0.0),
                         "round_trip_s": sy.get("round_trip_s"),
                         "samples": sy.get("samples", 0), "late": bool(sy.get("late")),
                         "first_tick": sy.get("first_tick", 0)})
    return rows


def part_rows(part: Part) -> list[tuple[str, str]]:
    """What an ``agent`` process reports at the end for its agents: ticks, their final
    disagreement, and (lockstep) whether they equal the reference's same agents."""
    from fta_hil.core import so3
    from fta_hil.core.metrics import max_pairwise_disagreement
    from fta_hil.fleet.launch import compare_to_reference, param_changes

    spec, st = part.spec, part.stats
    done = int(st.get("ticks_done", spec.steps))
    x = so3.quat_log(_filled(part)[: done + 1], libm=True)
    rows = [("agents", f"{_ranges(part.agents)} of {spec.n} ({spec.describe_graph()})"),
            ("transport", f"{spec.transport}, {spec.mode}, {1.0 / spec.dt:g} Hz"),
            ("ticks", f"{done} of {spec.steps}" + (f" (stopped: {st['error']})"
                                                   if st.get("error") else "")),
            ("final disagreement", f"{max_pairwise_disagreement(x[-1]):.3e} rad (among these "
                                   f"{len(part.agents)} agent(s))"),
            ("final |x| max", f"{float(np.max(np.linalg.norm(x[-1], axis=-1))):.3e} rad")]
    if done == spec.steps and _keeps_reference(spec):
        eq, diff = compare_to_reference(spec, part.q, param_changes([st]), part.agents)
        label = "equals reference" if spec.mode == "lockstep" else "vs lockstep reference"
        rows.append((label, f"{eq} (max |diff| {diff:.3g}; these agents)" if spec.mode ==
                     "lockstep" else f"max |q - q_ref| {diff:.3g} (these agents)"))
    rows.append(("time", f"set-up {st.get('setup_s', 0.0):.2f} s, run {st.get('run_s', 0.0):.2f} s"))
    net = st.get("network", {})
    if net.get("non_loopback"):
        rows.append(("network", ", ".join(f"{e['field']} {e['address']}"
                                          for e in net["non_loopback"]) + " (not loopback)"))
    rows.append(("part", f"{part.path} (spec sha256 {part.digest[:12]}...)"))
    return rows


def _filled(part: Part) -> Any:
    """The part's quaternions with the rows it did not run filled as the fleet merge fills
    them: before a late joiner's first tick its bodies sat at their initial attitudes, and a
    gap keeps the attitude the body had."""
    from fta_hil.fleet.plant import Plant

    q = np.array(part.q, dtype=np.float64)
    for c, i in enumerate(part.agents):
        if np.isnan(q[0, c, 0]):
            q[0, c] = Plant(tuple(part.spec.x0[i])).q  # type: ignore[arg-type]
        for row in range(1, q.shape[0]):
            if np.isnan(q[row, c, 0]):
                q[row, c] = q[row - 1, c]
    return q


def _keeps_reference(spec: FleetSpec) -> bool:
    from fta_hil.fleet.fault_plan import Faults

    return Faults.from_dict(spec.faults).keeps_reference(spec.mode)


def read_run(run_dir: Path) -> FleetResult:
    """A finished run of ``fta-hil fleet`` or ``fta-hil join`` read back from its folder
    (``summary.json``, ``trajectory.npz``, real time ``timing.npz``; the spec from
    ``spec.json`` or, for a join, from the parts its summary names or the folder holds) as the
    :class:`fta_hil.fleet.launch.FleetResult` the command had: what ``fta-hil report`` draws
    and tabulates. A missing or unreadable file is a :class:`ConfigError` naming it."""
    from fta_hil.fleet.launch import FleetResult

    allowed = "the folder of a finished fta-hil fleet or join run"
    summary = json.loads((run_dir / "summary.json").read_text())
    spec = _run_spec(run_dir, summary)
    arrays: dict[str, Array] = {}
    names = ["trajectory.npz"] + (["timing.npz"] if spec.mode == "realtime" else [])
    for name in names:
        try:
            with np.load(run_dir / name) as z:
                arrays.update({k: np.asarray(z[k], dtype=np.float64) for k in z.files})
        except OSError as e:
            raise ConfigError("RUN_DIR", str(run_dir), allowed, f"{name}: "
                              f"{e.strerror or e}" + (" (a real-time run's latency and jitter "
                                                      "samples)" if name == "timing.npz" else "")
                              ) from None
        except ValueError as e:
            raise ConfigError("RUN_DIR", str(run_dir), allowed, f"{name}: {e}") from None
    z0 = np.zeros(0)
    return FleetResult(spec, arrays["q"], arrays["omega"], float(summary.get("wall_time_s", 0.0)),
                       summary.get("equal_to_reference"),
                       summary.get("max_abs_diff_to_reference"), summary,
                       arrays.get("latency", z0), arrays.get("jitter", z0),
                       arrays.get("external_latency", z0), arrays.get("rates"))


def _run_spec(run_dir: Path, summary: dict[str, Any]) -> FleetSpec:
    """The run's spec: ``spec.json`` (``fta-hil fleet``), else the first readable part among
    those the summary names and those in the folder (``fta-hil join``)."""
    path = run_dir / "spec.json"
    if path.is_file():
        try:
            return FleetSpec.from_json(path.read_text())
        except (ValueError, KeyError, TypeError) as e:
            raise ConfigError("RUN_DIR", str(run_dir), "a run folder whose spec.json fta-hil "
                              "fleet wrote", f"{type(e).__name__}: {e}") from None
    named = [Path(p["file"]) for p in summary.get("parts", [])]
    candidates = [*named, *(run_dir / p.name for p in named), *sorted(run_dir.glob("agents*.npz"))]
    for c in candidates:
        if c.is_file():
            with contextlib.suppress(ConfigError):
                return load_part(c).spec
    raise ConfigError("RUN_DIR", str(run_dir), "a fleet run's folder (spec.json) or a join's "
                      "(its parts, agentsA-B.npz)", "no spec.json, and none of the parts "
                      + (", ".join(map(str, named)) if named else "agents*.npz") + " is readable")

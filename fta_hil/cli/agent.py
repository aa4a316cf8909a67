"""`fta-hil agent`: run some agents of a written spec in this process, joined to the others over
Zenoh (through a router, or as a peer connecting to its neighbours' processes directly); at the
end, its own result table and a part file for `fta-hil join`."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from fta_hil.cli.fleet import signing_key_file
from fta_hil.cli.router import check_router_endpoint
from fta_hil.errors import ConfigError

if TYPE_CHECKING:
    from fta_hil.fleet.spec import FleetSpec

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """The command's options."""
    ag = sub.add_parser("agent", help="run agents of a fleet spec in this process (joins the "
                        "others over Zenoh: a router, or peers)",
                        description="Run agents A..B of a spec written by `fta-hil fleet "
                        "--write-spec`, joined to the other agents' processes over Zenoh (as a "
                        "client of a router, --router, or as a peer, --listen and --connect), "
                        "so one fleet can span processes and hosts. Lockstep: it waits for its "
                        "neighbours at every tick. Real time: the processes agree on one start "
                        "tick over Zenoh once all (or --quorum N) agents have joined, and measure "
                        "their clock offsets. At the end it prints its agents' table and writes "
                        "OUT/agentsA-B.npz, a part for `fta-hil join`.")
    ag.add_argument("--spec", type=Path, required=True,
                    help="the worker spec (JSON) written by `fta-hil fleet --write-spec`")
    ag.add_argument("--agents", required=True, help="A or A-B (0-based, inclusive)")
    ag.add_argument("--router", metavar="tcp/HOST:PORT",
                    help="the Zenoh router's endpoint (e.g. tcp/127.0.0.1:7447; another host's "
                    "address for a fleet across hosts)")
    ag.add_argument("--listen", metavar="tcp/HOST:PORT",
                    help="peer mode, instead of --router: listen here for the processes of "
                    "this process's neighbours (an address of this host)")
    ag.add_argument("--connect", action="append", default=None, metavar="tcp/HOST:PORT",
                    help="peer mode: connect to the process of neighbours listening there "
                    "(repeatable; Zenoh peers do not relay: one per process hosting a "
                    "neighbour, from one side of each pair)")
    ag.add_argument("--out", type=Path, default=Path("runs/agent"),
                    help="output folder: agentsA-B.npz and tlog/ (default runs/agent)")
    ag.add_argument("--signing-key", type=Path, metavar="FILE",
                    help="MAVLink 2 signing key file (as for fleet; overrides the spec's)")
    ag.add_argument("--gcs", choices=("udp", "zenoh"),
                    help="the vehicles' ground-station links: udp (to the spec's gcs_port on this "
                    "host) or zenoh (over the router, for fta-hil gcs-bridge on the ground "
                    "station's host: docs/hosts.md); default: the spec's gcs (udp unless written "
                    "with fleet --gcs zenoh)")
    # a real-time spec: the processes agree on the start over Zenoh (docs/hosts.md)
    ag.add_argument("--quorum", type=int, metavar="N",
                    help="real time: start once N agents of the spec have joined (default: "
                    "all); the others join late, at the next tick of the agreed grid")
    ag.add_argument("--sync-lead", type=float, default=0.5, metavar="S",
                    help="real time: the proposed start lies S s ahead (default 0.5)")
    ag.add_argument("--join-timeout", type=float, default=60.0, metavar="S",
                    help="real time: give up (exit 3) when the quorum has not joined within "
                    "S s (default 60)")


def _mesh_args(a: argparse.Namespace) -> tuple[list[str], list[tuple[str, str]]]:
    """The worker's mesh options and the ``(field, endpoint)`` pairs used, every endpoint
    checked (named by its option) before anything starts."""
    if (a.router is None) == (a.listen is None):
        raise ConfigError("--router/--listen", a.router or a.listen,
                          "exactly one: --router tcp/HOST:PORT (a client of a router) or "
                          "--listen tcp/HOST:PORT (a peer)")
    if a.router is not None:
        if a.connect:
            raise ConfigError("--connect", a.connect, "none with --router (a client connects "
                              "to its router only); use --listen for a peer")
        return ["--zenoh-router", check_router_endpoint(a.router, "--router")], [
            ("--router", a.router)]
    listen = check_router_endpoint(a.listen, "--listen")
    conn = [check_router_endpoint(c, f"--connect[{k}]") for k, c in enumerate(a.connect or [])]
    args = ["--zenoh-listen", listen.removeprefix("tcp/")]
    if conn:
        args += ["--zenoh-connect", ",".join(c.removeprefix("tcp/") for c in conn)]
    return args, [("--listen", listen), *(("--connect", c) for c in conn)]


def run(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from fta_hil.fleet.network import (
        check_ports_free,
        endpoint_port,
        fleet_endpoints,
        fleet_ports,
        network_section,
        notes,
    )
    from fta_hil.fleet.process import main as worker_main
    from fta_hil.fleet.spec import FleetSpec

    key_file = signing_key_file(a.signing_key)  # checked first: a bad key is named at once
    try:
        spec = FleetSpec.from_json(a.spec.read_text())
    except OSError as e:
        raise ConfigError("--spec", str(a.spec), "a readable spec file (fta-hil fleet --write-spec)",
                          e.strerror or "") from None
    except (ValueError, KeyError, TypeError) as e:
        raise ConfigError("--spec", str(a.spec), "a JSON spec written by fta-hil fleet --write-spec",
                          f"{type(e).__name__}: {e}") from None
    lo, _, hi = a.agents.partition("-")
    try:
        ids = (int(lo), int(hi or lo))
    except ValueError:
        raise ConfigError("--agents", a.agents, "A or A-B (0-based agent indices)") from None
    if not 0 <= ids[0] <= ids[1] < spec.n:
        raise ConfigError("--agents", a.agents, f"A or A-B with 0 <= A <= B <= {spec.n - 1} "
                          f"(the spec has {spec.n} agents)")
    mesh, used = _mesh_args(a)
    sync = _sync_args(a, spec)
    ports = fleet_ports(spec, range(ids[0], ids[1] + 1))
    if a.listen is not None:
        ports.append(endpoint_port(a.listen, "--listen", "this process's Zenoh listen port"))
    check_ports_free(ports)
    for line in notes(network_section([*used, *fleet_endpoints(spec)])):
        print(line, flush=True)
    a.out.mkdir(parents=True, exist_ok=True)
    result = a.out / f"agents{ids[0]}-{ids[1]}.npz"
    result.unlink(missing_ok=True)  # a previous run's part is not this run's
    rc = worker_main(["--spec", str(a.spec), "--agents", f"{ids[0]}-{ids[1]}",
                      "--result", str(result), "--tlog-dir", str(a.out / "tlog"), *mesh,
                      *(["--signing-key", key_file] if key_file else []),
                      *(["--gcs", a.gcs] if a.gcs else []), *sync,
                      # a process of another spec is refused before tick 0 (docs/hosts.md)
                      *(["--check-spec"] if spec.transport == "zenoh" else [])])
    if result.exists():
        _report(result)
    return rc


def _sync_args(a: argparse.Namespace, spec: FleetSpec) -> list[str]:
    """A real-time spec: the worker's arguments for a start agreed over Zenoh, checked."""
    import math

    from fta_hil.fleet.sync import check_quorum, clock_offset_from_env

    if spec.mode != "realtime":
        if a.quorum is not None:
            raise ConfigError("--quorum", a.quorum, "only with a real-time spec (fta-hil fleet "
                              "--mode realtime --write-spec); lockstep waits for every agent")
        return []
    clock_offset_from_env()  # a bad fake offset is named before anything starts
    args = ["--sync-start", "--sync-lead", repr(a.sync_lead), "--join-timeout",
            repr(a.join_timeout)]
    if a.quorum is not None:
        args += ["--quorum", str(check_quorum(a.quorum, spec))]
    if not (math.isfinite(a.sync_lead) and 0.2 <= a.sync_lead <= 60.0):
        raise ConfigError("--sync-lead", a.sync_lead, "[0.2, 60] s")
    if not (math.isfinite(a.join_timeout) and a.join_timeout > 0):
        raise ConfigError("--join-timeout", a.join_timeout, "a number of seconds > 0")
    return args


def _report(result: Path) -> None:
    """This process's table (its agents), and how to merge the parts."""
    from fta_hil.fleet.parts import load_part, part_rows

    rows = part_rows(load_part(result))
    w = max(len(k) for k, _ in rows)
    print("\n".join(f"{k:<{w}}  {v}" for k, v in rows))
    print(f"merge every process's part: fta-hil join {result.parent}", flush=True)

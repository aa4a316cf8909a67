"""`fta-hil agent`: run some agents of a written spec in this process, joined through a Zenoh
router."""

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
                        "others through a Zenoh router)",
                        description="Run agents A..B of a spec written by `fta-hil fleet "
                        "--write-spec`, connecting to a Zenoh router, so one fleet can span "
                        "processes and hosts. Lockstep: it waits for its neighbours at every tick. Real "
                        "time: the processes agree on one start tick over Zenoh once all (or "
                        "--quorum N) agents have joined, and measure their clock offsets.")
    ag.add_argument("--spec", type=Path, required=True,
                    help="the worker spec (JSON) written by `fta-hil fleet --write-spec`")
    ag.add_argument("--agents", required=True, help="A or A-B (0-based, inclusive)")
    ag.add_argument("--router", required=True, help="tcp/127.0.0.1:PORT of the Zenoh router")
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


def run(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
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
    check_router_endpoint(a.router, "--router")
    sync = _sync_args(a, spec)
    a.out.mkdir(parents=True, exist_ok=True)
    return worker_main(["--spec", str(a.spec), "--agents", f"{ids[0]}-{ids[1]}",
                        "--result", str(a.out / f"agents{ids[0]}-{ids[1]}.npz"),
                        "--tlog-dir", str(a.out / "tlog"), "--zenoh-router", a.router,
                        *(["--signing-key", key_file] if key_file else []),
                        *(["--gcs", a.gcs] if a.gcs else []), *sync])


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

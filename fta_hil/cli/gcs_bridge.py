"""`fta-hil gcs-bridge`: one ground station for a fleet spread over hosts: every vehicle's
ground-station MAVLink from the Zenoh router to UDP 127.0.0.1:14550, and back."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from fta_hil.cli.args import int_in
from fta_hil.cli.router import check_router_endpoint
from fta_hil.errors import ConfigError, FtaHilError

__all__ = ["add_parser", "run"]


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """The command's options."""
    g = sub.add_parser("gcs-bridge", help="one ground station for a fleet on several hosts "
                       "(MAVLink over the Zenoh router to UDP 14550)",
                       description="Subscribe every vehicle's ground-station MAVLink "
                       "(fta/FLEET/mavlink/NET/SYSID/out, put there by agents run with --gcs "
                       "zenoh) through a Zenoh router and re-emit it on UDP to 127.0.0.1:GCS_PORT, "
                       "each vehicle from its own source port as with PX4 SITL; carry what the "
                       "ground station sends each vehicle back to it. Runs until Ctrl-C, then "
                       "prints what it carried.")
    g.add_argument("--router", required=True, help="tcp/127.0.0.1:PORT of the Zenoh router")
    g.add_argument("--gcs-port", type=int_in("--gcs-port", 1, 65535), default=14550,
                   help="the ground station's UDP port on 127.0.0.1 (default 14550; network k of "
                   "a fleet of more than 254 agents goes to GCS_PORT + k)")
    g.add_argument("--fleet", default="fta",
                   help="the fleet's name, as in its spec (default fta)")
    g.add_argument("--json", action="store_true", help="print the counts at exit as JSON")


def run(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from bridge.mesh.zenoh_bus import check_fleet

    check_router_endpoint(a.router, "--router")
    try:
        check_fleet(a.fleet)
    except ValueError:
        raise ConfigError("--fleet", a.fleet, "a fleet name of [A-Za-z0-9_-]") from None
    from bridge.mavlink_zenoh import GcsBridge
    from bridge.mesh.base import MeshError

    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

    def on_vehicle(net: int, sysid: int, port: int) -> None:
        print(f"vehicle {sysid} (network {net}): to 127.0.0.1:{a.gcs_port + net} from "
              f"127.0.0.1:{port}", flush=True)

    try:
        try:
            bridge = GcsBridge(a.router, fleet=a.fleet, gcs_port=a.gcs_port,
                               on_vehicle=on_vehicle)
        except (MeshError, ValueError) as e:
            raise FtaHilError(str(e)) from None
        with bridge:
            print(f"ready: gcs-bridge for fleet {a.fleet} via {a.router} to "
                  f"udp 127.0.0.1:{a.gcs_port}", flush=True)
            while not stop.wait(0.2):
                pass
        s = bridge.stats()
    finally:
        for sig, h in previous.items():
            signal.signal(sig, h)
    if a.json:
        print(json.dumps(s))
    else:
        print(f"gcs-bridge: {len(s['vehicles'])} vehicles; to the ground station "
              f"{s['to_gcs']} datagrams; to the vehicles {s['to_vehicles']} frames; malformed "
              f"{s['malformed']}; unknown target {s['unknown_target']}; for another vehicle "
              f"{s['other_vehicle']} (dropped: it has its own copy)", file=sys.stdout, flush=True)
    return 0

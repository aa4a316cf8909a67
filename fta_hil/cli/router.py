"""`fta-hil router`: a Zenoh router for fleets spanning processes."""

from __future__ import annotations

import argparse

from fta_hil.cli.args import int_in
from fta_hil.errors import FtaHilError

__all__ = ["add_parser", "check_router_endpoint", "run"]


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """The command's options."""
    ro = sub.add_parser("router", help="run a Zenoh router for fleets spanning processes",
                        description="A Zenoh router (a Python session in router mode; "
                        "multicast scouting off) until Ctrl-C.")
    ro.add_argument("--listen", default="tcp/127.0.0.1:7447",
                    help="endpoint tcp/127.0.0.1:PORT or tcp/[::1]:PORT (loopback only; "
                    "default tcp/127.0.0.1:7447)")
    ro.add_argument("--lease-ms", type=int_in("--lease-ms", 1), default=500,
                    help="Zenoh session lease, ms: a peer silent this long is dropped (default 500)")


def check_router_endpoint(endpoint: str, field: str) -> None:
    """Refuse anything but a loopback ``tcp/127.0.0.1:PORT`` (or ``tcp/[::1]:PORT``) at once."""
    from bridge.mesh.zenoh_bus import check_endpoint

    try:
        check_endpoint(endpoint, field)
    except ValueError as e:
        raise FtaHilError(str(e)) from None


def run(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from bridge.mesh.zenoh_bus import main as router_main

    check_router_endpoint(a.listen, "--listen")
    return router_main(["router", "--listen", a.listen, "--lease-ms", str(a.lease_ms)])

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
                    help="endpoint tcp/HOST:PORT, HOST an IP literal (IPv6 in brackets): "
                    "default tcp/127.0.0.1:7447 (loopback); an address of this host that the "
                    "agents can reach for a fleet across hosts (printed as leaving the machine)")
    ro.add_argument("--connect", action="append", default=[], metavar="tcp/HOST:PORT",
                    help="another router to connect to (repeatable): routers relay between "
                    "each other, so the clients of both form one mesh (a router per rack or "
                    "site: docs/hosts.md)")
    ro.add_argument("--lease-ms", type=int_in("--lease-ms", 1), default=500,
                    help="Zenoh session lease, ms: a peer silent this long is dropped (default 500)")


def check_router_endpoint(endpoint: str, field: str) -> str:
    """``endpoint`` if it is an explicit ``tcp/HOST:PORT`` with a unicast IP literal
    (:func:`bridge.mesh.zenoh_bus.check_endpoint`), else an error naming ``field`` at once."""
    from bridge.mesh.zenoh_bus import check_endpoint

    try:
        return check_endpoint(endpoint, field)
    except ValueError as e:
        raise FtaHilError(str(e)) from None


def run(a: argparse.Namespace, parser: argparse.ArgumentParser) -> int:
    from bridge.mesh.zenoh_bus import main as router_main
    from fta_hil.fleet.network import check_ports_free, endpoint_port, network_section, notes

    check_router_endpoint(a.listen, "--listen")
    conn = [check_router_endpoint(c, f"--connect[{k}]") for k, c in enumerate(a.connect)]
    if a.listen in conn:
        raise FtaHilError(f"--connect = {a.listen!r}; allowed: another router's endpoint (this "
                          "one listens there)")
    check_ports_free([endpoint_port(a.listen, "--listen", "the router's listen port")])
    for line in notes(network_section([("--listen", a.listen),
                                       *(("--connect", c) for c in conn)])):
        print(line, flush=True)
    return router_main(["router", "--listen", a.listen, "--lease-ms", str(a.lease_ms),
                        *(x for c in conn for x in ("--connect", c))])

"""A worker's ground-station relay (spec ``gcs = "zenoh"``): its vehicles' ground-station
links onto the Zenoh keys ``fta/<fleet>/mavlink/<net>/<sysid>/{out,in}``
(:mod:`bridge.mavlink_zenoh`), for one ``fta-hil gcs-bridge`` on the ground station's host.

The vehicles are not touched: the relay binds a UDP port of its own (one per MAVLink network of
the worker's agents) and the worker's copy of the spec sends each vehicle's ground-station
traffic there (``ports.gcs_port``); nothing else in the spec changes, so a lockstep run still
equals the reference.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING

from fta_hil.errors import ConfigError, FtaHilError
from fta_hil.fleet.spec import FleetSpec, mavlink_address

if TYPE_CHECKING:
    from bridge.mavlink_zenoh import GcsRelay

__all__ = ["start_relay", "stop_relay"]


def _base_ok(spec: FleetSpec) -> Callable[[int], bool]:
    """Whether the relay's ports from ``base`` keep clear of the spec's vehicle ports."""
    def ok(base: int) -> bool:
        try:
            replace(spec.ports, gcs_port=base).check(spec.n)
        except ConfigError:
            return False
        return True
    return ok


def start_relay(spec: FleetSpec, ids: list[int], router: str | None
                ) -> tuple[GcsRelay | None, FleetSpec]:
    """For ``spec.gcs == "zenoh"``: the running relay of agents ``ids`` (a Zenoh client of
    ``router``) and the spec whose vehicles send to it; else ``(None, spec)``."""
    if spec.gcs != "zenoh":
        return None, spec
    if router is None:
        raise FtaHilError("gcs = 'zenoh' needs a Zenoh router (fta-hil agent --router; "
                          "fta-hil fleet: --zenoh-mode router)")
    from bridge.mavlink_zenoh import GcsRelay

    vehicles = {}
    for i in ids:
        sysid, net = mavlink_address(i)
        vehicles[(net, sysid)] = spec.ports.vehicle(i).gcs_local
    relay = GcsRelay(spec.fleet, router, vehicles, host=spec.ports.host, base_ok=_base_ok(spec))
    relay.start()
    return relay, replace(spec, ports=replace(spec.ports, gcs_port=relay.base_port))


def stop_relay(relay: GcsRelay | None) -> None:
    """Stop ``relay`` (its session closed) and print what it carried (stderr: the worker's log)."""
    if relay is not None:
        relay.stop()
        print(f"gcs relay: {json.dumps(relay.stats())}", file=sys.stderr, flush=True)

"""Which addresses a run uses off loopback: the ``network`` section of ``summary.json`` and the
``note:`` lines printed at start.

Every default is loopback. An address a user names explicitly (``fta-hil router --listen``,
``fta-hil agent --router/--listen/--connect``, ``fta-hil fleet --gcs-host``) may be another
unicast one; such a run leaves the machine, and says so: once on the terminal before anything
starts, and in the summary (``network.non_loopback``: each field and address).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from fta_hil.fleet.spec import FleetSpec

__all__ = ["fleet_endpoints", "is_loopback_address", "merge_sections", "network_section", "notes"]


def is_loopback_address(address: str) -> bool:
    """Whether ``address`` (``tcp/HOST:PORT``, ``HOST:PORT``, ``[V6]:PORT`` or a bare IP
    literal) is on loopback."""
    from bridge.net import is_loopback

    a = address.removeprefix("tcp/")
    if a.startswith("["):
        host = a[1:].partition("]")[0]
    elif a.count(":") == 1:
        host = a.partition(":")[0]
    else:
        host = a  # a bare IPv4 or IPv6 literal
    return is_loopback(host)


def fleet_endpoints(spec: FleetSpec) -> list[tuple[str, str]]:
    """The addresses a spec itself names: the vehicles' ground station."""
    return [("--gcs-host", spec.ports.gcs_host)]


def network_section(endpoints: Iterable[tuple[str, str]]) -> dict[str, Any]:
    """``{"loopback_only", "non_loopback": [{"field", "address"}], "multicast_scouting"}`` for
    the ``(field, address)`` pairs a run used."""
    off = [{"field": f, "address": a} for f, a in endpoints if not is_loopback_address(a)]
    return {"loopback_only": not off, "non_loopback": off, "multicast_scouting": False}


def merge_sections(sections: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One section for several processes' (``fta-hil join``): every distinct non-loopback
    endpoint once, in order."""
    seen: list[dict[str, Any]] = []
    for s in sections:
        for e in s.get("non_loopback", []):
            if e not in seen:
                seen.append(dict(e))
    return {"loopback_only": not seen, "non_loopback": seen, "multicast_scouting": False}


def notes(section: dict[str, Any]) -> list[str]:
    """The lines printed at start for each non-loopback endpoint."""
    return [f"note: {e['field']} {e['address']} is not loopback: this run leaves the machine"
            for e in section["non_loopback"]]

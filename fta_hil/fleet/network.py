"""Which addresses a run uses off loopback: the ``network`` section of ``summary.json`` and the
``note:`` lines printed at start; and which ports a run binds, each checked free before anything
starts (:func:`fleet_ports`, :func:`check_ports_free`).

Every default is loopback. An address a user names explicitly (``fta-hil router --listen``,
``fta-hil agent --router/--listen/--connect``, ``fta-hil fleet --gcs-host``) may be another
unicast one; such a run leaves the machine, and says so: once on the terminal before anything
starts, and in the summary (``network.non_loopback``: each field and address).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from fta_hil.errors import ConfigError

if TYPE_CHECKING:
    from fta_hil.fleet.spec import FleetSpec

__all__ = ["PortUse", "check_ports_free", "endpoint_port", "fleet_endpoints", "fleet_ports",
           "is_loopback_address", "merge_sections", "network_section", "notes"]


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


@dataclass(frozen=True)
class PortUse:
    """One port a run binds: where (``host``), how (``kind``: ``"udp"`` or ``"tcp"``), what it
    is (``"agent 2's offboard port, vehicle side"``) and the option that sets it."""

    host: str
    port: int
    kind: str
    what: str
    option: str


def _plan_of_the_cli(spec: FleetSpec) -> bool:
    """Whether the spec's port plan is the one ``fta-hil fleet`` makes (``PortPlan.for_fleet``,
    shifted by ``--port-offset``), not one made in code (e.g. ``PortPlan.free``)."""
    from fta_hil.fleet.spec import PortPlan

    p = spec.ports
    offset = p.base_offboard_remote - PortPlan.for_fleet(spec.n).base_offboard_remote
    try:
        cli = PortPlan.for_fleet(spec.n, offset=offset, gcs_port=p.gcs_port, gcs_host=p.gcs_host)
    except ConfigError:
        return False
    return cli == p


def fleet_ports(spec: FleetSpec, agents: Iterable[int] | None = None) -> list[PortUse]:
    """Every port the fleet's own processes bind for ``agents`` (default all), all UDP: each
    vehicle's offboard port and its ground-station port (on the address the vehicles bind:
    :meth:`~fta_hil.fleet.spec.PortPlan.gcs_bind_host`), and the controller side of the
    offboard link where the fleet runs it (its firmware controller; for an external agent, the
    serial line's relay of ``--link serial`` or the MicroPython controller; an external program
    on UDP binds its own port, which is then in use on purpose). The ground station's port
    itself is the ground station's to bind; the mesh's ports are picked free by the launcher."""
    p = spec.ports
    ids = range(spec.n) if agents is None else agents
    # the option that moves each range: --port-offset for the command's plan, else the field
    cli = _plan_of_the_cli(spec)
    opts = {f: "--port-offset" if cli else f"ports.{f}"
            for f in ("base_offboard", "base_offboard_remote", "base_gcs_local")}
    gcs_host = p.gcs_bind_host()
    out: list[PortUse] = []
    for i in ids:
        out.append(PortUse(p.host, p.base_offboard + i, "udp",
                           f"agent {i}'s offboard port, vehicle side", opts["base_offboard"]))
        if i not in spec.external:
            side = "controller side"
        elif spec.link == "serial":
            side = "its serial line's relay"
        elif spec.controller == "micropython":
            side = "its MicroPython controller"
        else:
            side = ""
        if side:
            out.append(PortUse(p.host, p.base_offboard_remote + i, "udp",
                               f"agent {i}'s offboard port, {side}", opts["base_offboard_remote"]))
        out.append(PortUse(gcs_host, p.base_gcs_local + i, "udp",
                           f"agent {i}'s ground-station port, vehicle side",
                           opts["base_gcs_local"]))
    return out


def endpoint_port(endpoint: str, option: str, what: str) -> PortUse:
    """The TCP port a Zenoh endpoint ``tcp/HOST:PORT`` (``[V6]:PORT``; checked already) listens
    on, as a :class:`PortUse` named by ``option``."""
    hostport = endpoint.removeprefix("tcp/")
    host, _, port = hostport.rpartition(":")
    return PortUse(host.strip("[]"), int(port), "tcp", what, option)


def check_ports_free(uses: Sequence[PortUse]) -> None:
    """Refuse (:class:`ConfigError` naming the option, which port it is and the port) a run
    one of whose ports another socket holds, before anything starts: each is bound with its
    own protocol on its own address and closed at once (:func:`bridge.net.port_in_use`; a few
    ms for the 768 ports of 256 agents). The first taken port is named, with the others."""
    from bridge.net import port_in_use

    taken = [(u, why) for u in uses if (why := port_in_use(u.host, u.port, u.kind)) is not None]
    if not taken:
        return
    u, why = taken[0]
    more = [f"{o.port}/{o.kind}" for o, _ in taken[1:]]
    if more:
        why += (f"; {len(more)} more of the run's ports are taken: {', '.join(more[:8])}"
                + (", ..." if len(more) > 8 else ""))
    move = (f"stop what holds it, or move the fleet's ports with {u.option} N"
            if u.option == "--port-offset" else f"stop what holds it, or choose another with "
            f"{u.option}")
    raise ConfigError(f"{u.option} ({u.what}, {u.kind.upper()} on {u.host})", u.port,
                      f"a port no other socket holds: {move}", f"in use: {why}")

"""The external controllers' offboard links, set up by the launcher before its workers start
(docs/hil.md): where each controller must connect, written to ``OUT/links.json``, and, for
``link = "serial"``, the serial lines themselves (:mod:`bridge.serial_line`: a paced pty wire
and a relay per agent, or a relay onto a real device) and their per-agent ``serial`` section of
``summary.json``.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import TracebackType
from typing import Any

from bridge.serial_line import LineMeter, PtyWire, SerialLineError, SerialRelay
from fta_hil.errors import FleetError
from fta_hil.fleet.spec import FleetSpec, device_specs, mavlink_address

__all__ = ["ExternalLinks"]


class _Line:
    """One agent's serial line: a relay, and the pty wire it opens (None: a real device)."""

    def __init__(self, agent: int, relay: SerialRelay, wire: PtyWire | None, meter: LineMeter,
                 link: Path | None) -> None:
        self.agent, self.relay, self.wire, self.meter, self.link = agent, relay, wire, meter, link


class ExternalLinks:
    """``with ExternalLinks(spec, out, line_garbage=..., line_seed=...) as links:`` the lines
    exist (serial: wires and relays started) and ``OUT/links.json`` says where each external
    controller connects (:attr:`described`); on exit they are stopped and :attr:`serial` holds
    each agent's ``serial`` summary. ``line_garbage``: per way (to the controller, to the
    vehicle), the probability per chunk that a pty wire injects a burst of garbage bytes
    (seeded by ``line_seed`` and the agent), for tests."""

    def __init__(self, spec: FleetSpec, out: Path, *,
                 line_garbage: tuple[float, float] = (0.0, 0.0), line_seed: int = 0) -> None:
        self.spec, self.out = spec, out
        self.line_garbage, self.line_seed = line_garbage, line_seed
        self.lines: list[_Line] = []
        self.described: list[dict[str, Any]] = []
        self.serial: list[dict[str, Any]] = []

    def __enter__(self) -> ExternalLinks:
        try:
            if self.spec.link == "serial":
                self._start_serial()
            self.described = [self._describe(i) for i in self.spec.external]
            if self.spec.external:
                tmp = self.out / "links.json.tmp"
                tmp.write_text(json.dumps({"link": self.spec.link, "agents": self.described},
                                          indent=2) + "\n")
                tmp.replace(self.out / "links.json")
        except BaseException:
            self._stop()
            raise
        return self

    def _start_serial(self) -> None:
        spec = self.spec
        devices = device_specs(spec)
        for i in spec.external:
            sysid = mavlink_address(i)[0]
            meter = LineMeter(devices[i].baud if i in devices else spec.baud, spec.dt, sysid)
            ports = spec.ports.vehicle(i)
            wire = None
            link = None
            try:
                if i in devices:
                    dev = devices[i]
                else:
                    from bridge.serial_line import DeviceSpec

                    link = self.out / "tty" / f"agent{i}"
                    wire = PtyWire(spec.baud, meter=meter, garbage=self.line_garbage,
                                   seed=self.line_seed * 1000 + i, link=link).start()
                    dev = DeviceSpec(wire.bridge_path, spec.baud)
                relay = SerialRelay(dev, ports.offboard_remote, ports.offboard_local,
                                    label=f"agent {i}", meter=meter if wire is None else None)
                self.lines.append(_Line(i, relay, wire, meter, link))
                relay.start()
            except SerialLineError as e:  # (what was started is stopped by __enter__)
                raise FleetError(f"serial line of agent {i} (sysid {sysid}): {e}") from None

    def _describe(self, i: int) -> dict[str, Any]:
        ports = self.spec.ports.vehicle(i)
        d: dict[str, Any] = {"agent": i, "sysid": mavlink_address(i)[0], "link": self.spec.link,
                             "udp": str(ports.offboard_remote)}
        line = next((ln for ln in self.lines if ln.agent == i), None)
        if line is not None:
            d["baud"] = line.relay.device.baud
            if line.wire is not None:
                d.update(kind="pty", controller_device=line.wire.controller_path,
                         controller_link=str(line.link), bridge_device=line.wire.bridge_path)
            else:
                d.update(kind="device", device=line.relay.device.path)
        return d

    @staticmethod
    def text(d: dict[str, Any]) -> str:
        """Where the controller of one agent connects, as the launcher prints it."""
        if d["link"] == "udp":
            return f"agent {d['agent']}: udpin {d['udp']} (sysid {d['sysid']})"
        if d["kind"] == "pty":
            return (f"agent {d['agent']}: serial line {d['controller_device']} "
                    f"({d['controller_link']}) at {d['baud']} baud (sysid {d['sysid']})")
        return (f"agent {d['agent']}: serial device {d['device']} at {d['baud']} baud, the host's "
                f"end (sysid {d['sysid']})")

    def _stop(self) -> None:
        for ln in self.lines:
            ln.relay.stop()
            if ln.wire is not None:
                ln.wire.stop()
        self.serial = [self._summary(ln) for ln in self.lines]
        self.lines = []

    def _summary(self, ln: _Line) -> dict[str, Any]:
        m = ln.meter.stats()
        r = ln.relay.stats()
        w = ln.wire.stats() if ln.wire is not None else None
        ways: dict[str, Any] = {}
        for way, name in (("down", "to_controller"), ("up", "to_vehicle")):
            d = dict(m[way])
            if w is not None:
                d.update(backlog_max_bytes=w[way]["backlog_max_bytes"],
                         backlog_max_s=w[way]["backlog_max_s"], dropped=w[way]["dropped"],
                         garbage_injected=w[way]["garbage_injected"])
            ways[name] = d
        ways["to_controller"].update(
            frames_relayed=r["datagrams_from_vehicle"],
            # what the controller's end received: garbage a framer found there (pty only)
            garbage_bytes=None if w is None else w["down"]["garbage_bytes_delivered"])
        ways["to_vehicle"].update(frames_relayed=r["frames_to_vehicle"],
                                  garbage_bytes=r["garbage_bytes_from_device"],
                                  crc_errors=r["crc_errors_from_device"])
        utils = [v for v in (m["down"]["utilisation_max"], m["up"]["utilisation_max"])
                 if v is not None]
        return {
            "agent": ln.agent, "sysid": mavlink_address(ln.agent)[0],
            "kind": "pty" if w is not None else "device",
            "bridge_device": r["device"],
            "controller_device": None if w is None else w["controller_path"],
            "baud": r["baud"], "bytes_per_s": ln.meter.bytes_per_s,
            "capacity_bytes_per_tick": m["capacity_bytes_per_tick"],
            "ticks": m["ticks"], "tick0_bytes": m["tick0_bytes"],
            "utilisation_max": max(utils) if utils else None,
            "overruns": m["overruns_any"],
            **ways,
            "error": r["error"],
        }

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self._stop()

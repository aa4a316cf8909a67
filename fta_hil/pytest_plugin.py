"""pytest fixtures for your own tests against a virtual fleet (``pytest11`` entry point
``fta_hil``, as pytest-embedded and labgrid ship theirs). See docs/testing.md.

- ``fta_fleet``: a factory; ``run = fta_fleet(agents=8, graph="ring", transport="can", ...)``
  starts ``fta-hil fleet`` as a subprocess (its own session) with those options, on UDP ports
  that were free a moment ago, writing into ``tmp_path``; ``run.gcs`` is a pymavlink ground
  station on the fleet's ground-station port, ``run.wait()`` the end, then ``run.summary``
  (summary.json) and ``run.out``. Every fleet started is stopped and reaped when the test ends,
  passed or failed.
- ``fta_gcs``: the ground-station connection of the last fleet ``fta_fleet`` started (a default
  fleet, started now, when the test started none).
- ``fta_can_bus``: a python-can bus on that fleet's CAN mesh (``transport="can"``).
- ``--fta-can-interface`` / ``--fta-can-channel``: where the CAN mesh is. By default a loopback
  hub speaking socketcand's protocol (:mod:`bridge.mesh.can_hub`) joins the fleet's worker and the
  test's bus (python-can's ``virtual`` bus cannot leave a process); ``socketcan`` and a channel
  (``vcan0``) put both on that kernel interface instead.

Inert until used: importing this module imports nothing of the fleet; nothing starts unless a
test asks for one of the fixtures.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import itertools
import os
import random
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:
    import can
    from pymavlink import mavutil

    from fta_hil.fleet.spec import PortPlan

__all__ = ["FleetFailedError", "FleetRun", "fta_can_bus", "fta_fleet", "fta_gcs", "pytest_addoption"]

#: options the fixture sets itself (ports, output) or that do not launch a fleet
_OWNED = {"port_offset": "picked free by the fixture (run.port_offset)",
          "gcs_port": "picked free by the fixture (run.gcs_port)",
          "out": "the fixture's run folder in tmp_path (run.out)",
          "json": "set by the fixture", "write_spec": "does not launch a fleet"}
GCS_SYSID, GCS_COMPID = 246, 190  # the fixture's ground station's MAVLink address


class FleetFailedError(AssertionError):
    """The fleet command exited with an error (its exit code and the end of its output)."""


def pytest_addoption(parser: pytest.Parser) -> None:
    g = parser.getgroup("fta-hil", "fta-hil fleet fixtures")
    g.addoption("--fta-can-interface", default=None, choices=("socketcand", "socketcan"),
                help="the CAN mesh of fleets started by fta_fleet with transport='can', and of "
                "fta_can_bus: socketcand (the default: a loopback hub the fixture starts) or "
                "socketcan (a kernel interface, --fta-can-channel)")
    g.addoption("--fta-can-channel", default=None,
                help="the CAN channel: with socketcan the interface (e.g. vcan0); with the hub "
                "a name of its own per fleet by default")


# ----------------------------------------------------------------------------- options


def fleet_argv(options: dict[str, Any]) -> list[str]:
    """``fta-hil fleet``'s arguments for ``options`` (its long options' names with ``_``): a
    flag for ``True``, repeated for a list of a repeatable option, ``a,b`` for
    ``lipschitz_agents``. Unknown names and the options the fixture owns are refused by name."""
    from fta_hil.cli import build_parser
    from fta_hil.cli.args import subparser
    from fta_hil.errors import ConfigError

    fp = subparser(build_parser(), "fleet")
    acts = {a.dest: a for a in fp._actions if a.option_strings and a.dest != "help"}
    allowed = ", ".join(sorted(set(acts) - set(_OWNED)))
    unknown = sorted(k for k in options if k not in acts)
    if unknown:
        raise ConfigError("fta_fleet options", unknown, allowed, "not options of fta-hil fleet")
    argv: list[str] = []
    for k, v in options.items():
        if k in _OWNED:
            raise ConfigError(f"fta_fleet option {k!r}", v, allowed, _OWNED[k])
        act, flag = acts[k], acts[k].option_strings[-1]
        if act.nargs == 0:
            if not isinstance(v, bool):
                raise ConfigError(f"fta_fleet option {k!r}", v, "True or False")
            argv += [flag] if v else []
        elif isinstance(act, argparse._AppendAction) and isinstance(v, (list, tuple)):
            for item in v:
                argv += [flag, str(item)]
        elif isinstance(v, (list, tuple)):
            argv += [flag, ",".join(str(t) for t in v)]
        elif v is not None:
            argv += [flag, str(v)]
    return argv


def _agents_of(argv: list[str]) -> int:
    """The fleet's size, from its options checked as the command checks them (a bad value is
    the command's error, before anything starts)."""
    from fta_hil.cli import build_parser
    from fta_hil.cli.fleet import fleet_spec_from_args, reparse
    from fta_hil.errors import ConfigError

    parser = build_parser()
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            a = reparse(parser, ["fleet", *argv], parser.parse_args(["fleet", *argv]))
    except SystemExit:
        raise ConfigError("fta_fleet options", argv, "what fta-hil fleet accepts",
                          err.getvalue().strip().splitlines()[-1]) from None
    return fleet_spec_from_args(a)[0].n


def _udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_ports(n: int) -> tuple[int, int]:
    """``(port_offset, gcs_port)`` for a fleet of ``n`` agents: every UDP port of its plan
    (:meth:`fta_hil.fleet.spec.PortPlan.for_fleet`) was free on 127.0.0.1 a moment ago."""
    from fta_hil.fleet.spec import PortPlan, fixed_port_range

    rng = random.SystemRandom()
    # below the kernel's ephemeral ports, so no socket it numbers itself takes one meanwhile
    lo, hi = fixed_port_range(3 * n + 8)
    base = 18570 if n <= PortPlan.PX4_MAX_AGENTS else PortPlan.WIDE_BASE + 2 * n
    top = max(1001, hi - base) if hi > base + 1000 else 40000
    for _ in range(500):
        off, gcs = rng.randrange(1000, top), rng.randrange(lo, hi)
        plan = PortPlan.for_fleet(n, offset=off, gcs_port=gcs)
        ports = [e.port for i in range(n) for e in (plan.vehicle(i).offboard_local,
                                                    plan.vehicle(i).offboard_remote,
                                                    plan.vehicle(i).gcs_local)]
        gp = plan.gcs_ports(n)
        if not set(gp) & set(ports) and all(_udp_free(p) for p in [*ports, *gp]):
            return off, gcs
    raise RuntimeError("no free UDP ports on 127.0.0.1 for the fleet")


# ----------------------------------------------------------------------------- the handle


class FleetRun:
    """One fleet started by ``fta_fleet`` (see the module docstring)."""

    def __init__(self, options: dict[str, Any], argv: list[str], n: int, out: Path,
                 port_offset: int, gcs_port: int, can_settings: dict[str, Any] | None) -> None:
        from fta_hil.fleet.spec import PortPlan

        self.options, self.argv, self.n, self.out = options, argv, n, out
        self.port_offset, self.gcs_port = port_offset, gcs_port
        self.ports: PortPlan = PortPlan.for_fleet(n, offset=port_offset, gcs_port=gcs_port)
        #: the CAN mesh (interface, channel, host, port) with transport="can", else None
        self.can = can_settings
        self.returncode: int | None = None
        self.log = out.with_name(out.name + ".log")
        self._gcs: mavutil.mavudp | None = None
        self._ready = False
        self.proc: subprocess.Popen[bytes] | None = None

    def _start(self) -> None:
        from pymavlink import mavutil

        # bound before the vehicles start: the ground station's port is ours from now on
        self._gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.gcs_port}",
                                               source_system=GCS_SYSID, source_component=GCS_COMPID)
        env = dict(os.environ)
        if self.can is not None:
            from bridge.mesh.can_bus import ENV_CHANNEL, ENV_INTERFACE, ENV_SOCKETCAND

            env[ENV_INTERFACE], env[ENV_CHANNEL] = self.can["interface"], self.can["channel"]
            if self.can["interface"] == "socketcand":
                env[ENV_SOCKETCAND] = f"{self.can['host']}:{self.can['port']}"
        cmd = [sys.executable, "-m", "fta_hil.cli", "fleet", *self.argv, "--port-offset",
               str(self.port_offset), "--gcs-port", str(self.gcs_port), "--out", str(self.out),
               "--json"]
        with self.log.open("wb") as log:
            self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env,
                                         start_new_session=True)

    @property
    def gcs(self) -> mavutil.mavudp:
        """A pymavlink ground station on the fleet's ground-station port (udpin on 127.0.0.1),
        once a frame came from every vehicle of its first MAVLink network."""
        if self._gcs is None:
            raise RuntimeError("the fleet's ground station is closed")
        if not self._ready:
            self.wait_ready()
        return self._gcs

    def wait_ready(self, timeout: float = 30.0) -> None:
        """Wait for a frame (HEARTBEAT or stream) from every vehicle (sysids 1..min(n, 255)):
        each link is up, and the ground station's sends reach them."""
        assert self._gcs is not None
        want, deadline = set(range(1, min(self.n, 255) + 1)), time.monotonic() + timeout
        while want:
            self._check_alive("before every vehicle's heartbeat")
            if time.monotonic() > deadline:
                raise TimeoutError(f"no frame within {timeout} s from vehicles {sorted(want)}")
            m = self._gcs.recv_match(blocking=True, timeout=0.2)
            if m is not None:
                want.discard(m.get_srcSystem())
        self._ready = True

    def param_set(self, agent: int, name: str, value: float, timeout: float = 10.0) -> Any:
        """PARAM_SET ``name = value`` on vehicle ``agent + 1`` over :attr:`gcs`; returns the
        vehicle's PARAM_VALUE saying so (a refusal times out: the vehicle's STATUSTEXT says why)."""
        from pymavlink.dialects.v20 import common as mav2

        gcs, sysid = self.gcs, agent + 1
        gcs.mav.param_set_send(sysid, 1, name.encode(), float(value), mav2.MAV_PARAM_TYPE_REAL32)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self._check_alive(f"before vehicle {sysid}'s PARAM_VALUE {name}")
            m = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
            if (m is not None and m.get_srcSystem() == sysid and m.param_id == name
                    and m.param_value == float(value)):
                return m
        raise TimeoutError(f"vehicle {sysid} did not confirm {name} = {value} within {timeout} s")

    def _check_alive(self, what: str) -> None:
        assert self.proc is not None
        if self.proc.poll() is not None:
            self.returncode = self.proc.returncode
            raise FleetFailedError(f"the fleet exited ({self.returncode}) {what}:\n{self.tail()}")

    def tail(self, lines: int = 30) -> str:
        """The end of the fleet command's output."""
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""

    def wait(self, timeout: float = 120.0) -> dict[str, Any]:
        """Wait for the fleet to end; its summary. :class:`FleetFailedError` if it exited with an
        error (lockstep: 1 when it differs from its reference)."""
        assert self.proc is not None
        try:
            self.returncode = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.stop()
            raise TimeoutError(f"the fleet ran over {timeout} s; stopped:\n{self.tail()}") from None
        if self.returncode != 0:
            raise FleetFailedError(f"the fleet exited with {self.returncode}:\n{self.tail()}")
        return self.summary

    @property
    def summary(self) -> dict[str, Any]:
        """The run's summary.json (after :meth:`wait`)."""
        import json

        if self.returncode is None:
            raise RuntimeError("the fleet is still running: call run.wait() first")
        data: dict[str, Any] = json.loads((self.out / "summary.json").read_text())
        return data

    def stop(self, grace: float = 5.0) -> None:
        """Stop the fleet's session (SIGTERM, SIGKILL after ``grace`` s) and close the ground
        station. Idempotent."""
        from fta_hil.fleet.launch import stop_session

        p = self.proc
        if p is not None:
            stop_session(p, grace)
            # the launcher's workers die with it (PR_SET_PDEATHSIG); any left in the session go now
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p.pid, signal.SIGKILL)
        if self._gcs is not None:
            self._gcs.close()
            self._gcs = None


# ----------------------------------------------------------------------------- fixtures


class _Fleets:
    def __init__(self, config: pytest.Config, tmp_path: Path) -> None:
        self.config, self.tmp_path = config, tmp_path
        self.runs: list[FleetRun] = []
        self.hub: Any = None
        self._can: dict[str, Any] | None = None
        self._k = itertools.count()

    def can_settings(self) -> dict[str, Any]:
        """The test's CAN mesh: one channel for its CAN fleets and its ``fta_can_bus``."""
        if self._can is None:
            self._can = self._can_settings()
        return self._can

    def _can_settings(self) -> dict[str, Any]:
        iface = self.config.getoption("--fta-can-interface") or "socketcand"
        channel = self.config.getoption("--fta-can-channel")
        if iface == "socketcan":
            if not channel:
                raise pytest.UsageError("--fta-can-interface socketcan needs --fta-can-channel "
                                        "(e.g. vcan0)")
            return {"interface": "socketcan", "channel": channel}
        if self.hub is None:
            from bridge.mesh.can_hub import CanHub

            self.hub = CanHub()
        return {"interface": "socketcand", "channel": channel or f"fta{os.getpid()}-{id(self):x}",
                "host": self.hub.host, "port": self.hub.port}

    def __call__(self, **options: Any) -> FleetRun:
        argv = fleet_argv(options)
        n = _agents_of(argv)
        k = next(self._k)
        can_cfg = None
        if options.get("transport") == "can":
            busy = [r for r in self.runs if r.can is not None and r.proc is not None
                    and r.proc.poll() is None]
            if busy:  # one bus, fleet id 0: their frames would mix, as on one vcan
                raise pytest.UsageError("fta_fleet: a CAN fleet of this test is still running "
                                        "(run.wait() it first): they would share one bus")
            can_cfg = self.can_settings()
        off, gcs = free_ports(n)
        run = FleetRun(options, argv, n, self.tmp_path / f"fleet{k}", off, gcs, can_cfg)
        self.runs.append(run)
        run._start()
        return run

    def close(self) -> None:
        for run in reversed(self.runs):
            run.stop()
        if self.hub is not None:
            self.hub.close()


@pytest.fixture
def fta_fleet(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Callable[..., FleetRun]]:
    """``fta_fleet(**options)``: start ``fta-hil fleet`` with those options; a :class:`FleetRun`.
    Everything started is stopped when the test ends."""
    fleets = _Fleets(request.config, tmp_path)
    try:
        yield fleets
    finally:
        fleets.close()


def _last_run(request: pytest.FixtureRequest) -> FleetRun:
    fleets = request.getfixturevalue("fta_fleet")
    assert isinstance(fleets, _Fleets)
    return fleets.runs[-1] if fleets.runs else fleets()


@pytest.fixture
def fta_gcs(request: pytest.FixtureRequest) -> mavutil.mavudp:
    """The ground station (pymavlink, a frame from every vehicle received) of the last fleet ``fta_fleet``
    started in this test, or of a default fleet started now."""
    return _last_run(request).gcs


@pytest.fixture
def fta_can_bus(request: pytest.FixtureRequest) -> Iterator[can.BusABC]:
    """A python-can bus on the test's CAN mesh: the one every fleet it starts with
    ``fta_fleet(transport="can", ...)`` puts its frames on (the loopback hub's channel, or
    ``--fta-can-interface socketcan --fta-can-channel vcan0``). Open before the fleet starts,
    so it hears the fleet from its first frame; shut down at the end."""
    from bridge.mesh.can_bus import SOCKETCAND_PORT, open_can

    fleets = request.getfixturevalue("fta_fleet")
    assert isinstance(fleets, _Fleets)
    c = fleets.can_settings()
    bus = open_can(c["interface"], c["channel"], host=c.get("host", "127.0.0.1"),
                   port=c.get("port", SOCKETCAND_PORT))
    try:
        yield bus
    finally:
        bus.shutdown()

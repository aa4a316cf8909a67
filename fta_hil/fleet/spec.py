"""What a fleet is: its graph, initial attitudes, firmware parameters, time mode, transport
and port plan (:class:`FleetSpec`, :class:`PortPlan`), and the MAVLink addresses of its agents.

A spec is plain data (it travels to worker processes as JSON); building agents from it is
:func:`fta_hil.fleet.agent.build_agent`, running them :mod:`fta_hil.fleet.workers`.
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np
from numpy.typing import NDArray

from bridge.mavlink.vehicle import VehiclePorts
from bridge.mesh.registry import MESH_BACKENDS, MeshBackend, one_of
from fta_hil.core.graphs import Graph
from fta_hil.core.rigid import RigidModel, check_plant
from fta_hil.core.sensing import SensorModel, sensor_model
from fta_hil.errors import ConfigError, FleetError

Array = NDArray[np.float64]


#: Vehicles on one MAVLink network: system ids 1..254 (0 is broadcast; 255 is the ground
#: station's by convention, QGroundControl's and MAVProxy's own id).
SYSIDS_PER_NETWORK = 254


def mavlink_address(i: int) -> tuple[int, int]:
    """``(system id, network)`` of agent ``i``: agents 0..253 are systems 1..254 of network 0
    (ground-station port ``gcs_port``), agents 254..507 systems 1..254 of network 1
    (``gcs_port + 1``), and so on; a ground station sees each network on its own port, as it
    would see fleets behind separate MAVLink routers."""
    return i % SYSIDS_PER_NETWORK + 1, i // SYSIDS_PER_NETWORK


def ephemeral_floor() -> int:
    """The lowest port the kernel hands out by itself (a socket bound to port 0, a client's
    source port): Linux's ``net.ipv4.ip_local_port_range``, else 32768 (Linux's default; BSDs'
    and Windows' 49152 is above it)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def fixed_port_range(width: int) -> tuple[int, int]:
    """Where a block of ``width`` fixed ports chosen at random should start, ``[lo, hi)``: below
    :func:`ephemeral_floor`, so that no socket the kernel numbers itself (another test's
    ``bind(("127.0.0.1", 0))``, a TCP client) takes one between the probe and the bind; a block
    too wide for that starts anywhere in 20000..60000."""
    hi = min(ephemeral_floor(), 60000) - width
    if hi - 20000 >= 1000:
        return 20000, hi
    if hi - 1024 >= 1000:
        return 1024, hi
    return 20000, 60000 - width


def free_port(kind: int = 1, host: str = "127.0.0.1") -> int:
    """A port of ``kind`` (``socket.SOCK_STREAM``, 1, or ``SOCK_DGRAM``) free on ``host`` a
    moment ago, drawn at random below :func:`ephemeral_floor` (:func:`fixed_port_range`), so
    that no socket the kernel numbers itself takes it before whoever asked binds it (a port the
    kernel hands out for ``bind(0)`` is the next one it hands out to anyone); the kernel's pick
    if 200 draws find none."""
    import random
    import socket

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    lo, hi = fixed_port_range(1)
    rng = random.SystemRandom()
    for _ in range(200):
        port = rng.randrange(lo, hi)
        with socket.socket(family, kind) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
            return port
    with socket.socket(family, kind) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def networks_for(n: int) -> int:
    """MAVLink networks (ground-station ports) a fleet of ``n`` agents needs."""
    return max(1, -(-n // SYSIDS_PER_NETWORK))


@dataclass(frozen=True)
class PortPlan:
    """UDP ports after PX4 SITL (vehicle ``i``): offboard ``base_offboard + i`` (vehicle side) and
    ``base_offboard_remote + i`` (controller side); ground station: from ``base_gcs_local + i``
    to ``gcs_port`` (to ``gcs_port + 1`` for agents 254..507, the second MAVLink network: see
    :func:`mavlink_address`). All on ``host`` (loopback), except the ground station itself:
    ``gcs_host`` (127.0.0.1 by default; another unicast address when the user names one, e.g.
    ``fta-hil fleet --gcs-host 192.0.2.20``: then each vehicle's ground-station socket binds
    every interface, port ``base_gcs_local + i``, as PX4 SITL's does, and sends there)."""

    host: str = "127.0.0.1"
    base_offboard: int = 14580
    base_offboard_remote: int = 14540
    base_gcs_local: int = 18570
    gcs_port: int = 14550
    gcs_host: str = "127.0.0.1"

    def __post_init__(self) -> None:
        from bridge.net import check_host, is_loopback

        if not isinstance(self.host, str) or not is_loopback(self.host):
            raise ConfigError("ports.host", self.host, "a loopback address (127.0.0.1 or ::1): "
                              "the vehicles' offboard links stay on their host")
        try:
            object.__setattr__(self, "gcs_host", check_host("ports.gcs_host", self.gcs_host))
        except ValueError as e:
            raise ConfigError("ports.gcs_host", self.gcs_host, "a unicast IPv4 or IPv6 literal "
                              "(default 127.0.0.1; not multicast, broadcast or 0.0.0.0)",
                              str(e).split("; allowed")[0].split(" is ", 1)[-1]) from None

    #: Largest fleet on PX4 SITL's own ports: beyond it 14540+i reaches the ground station's
    #: 14550 (PX4's multi-vehicle SITL scripts stop at the same point)
    PX4_MAX_AGENTS: ClassVar[int] = 10
    #: Where a larger fleet's ports start (offboard remote, then vehicle offboard, then
    #: ground-station local ports, each ``n`` wide)
    WIDE_BASE: ClassVar[int] = 30000

    @classmethod
    def for_fleet(cls, n: int, *, offset: int = 0, gcs_port: int = 14550,
                  gcs_host: str = "127.0.0.1") -> PortPlan:
        """The default plan for ``n`` agents: PX4 SITL's ports (offboard 14580+i <-> 14540+i,
        ground station from 18570+i) up to :attr:`PX4_MAX_AGENTS` agents; a larger fleet gets
        three adjacent ranges from :attr:`WIDE_BASE` (controller side ``30000+i``, vehicle side
        ``30000+n+i``, ground-station local ``30000+2n+i``). ``offset`` shifts every base (two
        fleets side by side); the ground-station port stays ``gcs_port``."""
        if n <= cls.PX4_MAX_AGENTS:
            return cls(base_offboard=14580 + offset, base_offboard_remote=14540 + offset,
                       base_gcs_local=18570 + offset, gcs_port=gcs_port, gcs_host=gcs_host)
        b = cls.WIDE_BASE + offset
        return cls(base_offboard=b + n, base_offboard_remote=b, base_gcs_local=b + 2 * n,
                   gcs_port=gcs_port, gcs_host=gcs_host)

    @classmethod
    def free(cls, n: int, *, seed: int | None = None) -> PortPlan:
        """A plan whose ``3 n + 1`` UDP ports (one more per further MAVLink network) were all
        free a moment ago (for tests and for fleets run side by side): random bases below the
        kernel's ephemeral ports (:func:`fixed_port_range`), each range probed by binding."""
        import random
        import socket

        rng = random.Random(seed)
        nets = networks_for(n)
        lo, hi = fixed_port_range(3 * n + nets)
        for _ in range(200):
            base = rng.randrange(lo, hi)
            ports = list(range(base, base + 3 * n + nets))
            socks = []
            try:
                for p in ports:
                    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                    socks.append(s)
                    s.bind(("127.0.0.1", p))
            except OSError:
                continue
            finally:
                for s in socks:
                    s.close()
            return cls(base_offboard=base, base_offboard_remote=base + n,
                       base_gcs_local=base + 2 * n, gcs_port=base + 3 * n)
        raise FleetError(f"no free range of {3 * n + nets} UDP ports found on 127.0.0.1")

    def gcs_bind_host(self) -> str:
        """Where each vehicle's ground-station socket binds: ``host`` (loopback) when the
        ground station is on loopback (its own family's loopback if that differs), else every
        interface of ``gcs_host``'s family (0.0.0.0 or ``::``): a socket bound to loopback
        cannot reach another host."""
        from bridge.net import is_loopback

        v6 = ":" in self.gcs_host
        if is_loopback(self.gcs_host):
            return self.host if (":" in self.host) == v6 else self.gcs_host
        return "::" if v6 else "0.0.0.0"

    def vehicle(self, i: int) -> VehiclePorts:
        from bridge.net import Endpoint

        h = self.host
        return VehiclePorts(Endpoint(h, self.base_offboard + i),
                            Endpoint(h, self.base_offboard_remote + i),
                            Endpoint(self.gcs_bind_host(), self.base_gcs_local + i),
                            Endpoint(self.gcs_host, self.gcs_port + mavlink_address(i)[1]))

    def gcs_ports(self, n: int) -> list[int]:
        """The ground-station port of each MAVLink network of a fleet of ``n`` agents."""
        return [self.gcs_port + k for k in range(networks_for(n))]

    def check(self, n: int) -> None:
        for name, base in (("base_offboard", self.base_offboard),
                           ("base_offboard_remote", self.base_offboard_remote),
                           ("base_gcs_local", self.base_gcs_local)):
            if not (1024 <= base and base + n - 1 <= 65535):
                raise ConfigError(f"ports.{name}", base, f"1024 .. {65535 - n + 1} for {n} agents")
        ranges = sorted([(self.base_offboard, "base_offboard"),
                         (self.base_offboard_remote, "base_offboard_remote"),
                         (self.base_gcs_local, "base_gcs_local")])
        for (a, na), (b, nb) in itertools.pairwise(ranges):
            if a + n > b:
                raise ConfigError(f"ports.{nb}", b, f">= {a + n} ({na} + {n} agents overlap it)")
        last = self.gcs_ports(n)[-1]
        if not 1024 <= self.gcs_port <= last <= 65535:
            raise ConfigError("ports.gcs_port", self.gcs_port,
                              f"1024 .. {65535 - (last - self.gcs_port)} for {n} agents")
        for base, nm in ranges:
            if base <= last and self.gcs_port < base + n:
                what = (f"{self.gcs_port} .. {last} (one port per {SYSIDS_PER_NETWORK} vehicles) "
                        if last > self.gcs_port else "")
                raise ConfigError("ports.gcs_port", self.gcs_port,
                                  f"{what}outside {nm} {base} .. {base + n - 1}")


@dataclass(frozen=True)
class FleetSpec:
    """Everything a worker needs to rebuild its agents (JSON-serialisable)."""

    n: int
    edges: list[tuple[int, int]]
    weights: list[float]
    x0: list[list[float]]
    params: list[dict[str, float]]  # firmware parameter overrides per agent
    dt: float
    steps: int
    mode: Literal["lockstep", "realtime"] = "lockstep"
    #: the neighbour mesh, a name in :data:`bridge.mesh.registry.MESH_BACKENDS` (see :attr:`mesh`)
    transport: str = "loopback"
    ports: PortPlan = field(default_factory=PortPlan)
    fleet: str = "fta"
    offboard_timeout: float = 1.0
    peer_timeout: float = 10.0
    tlog: bool = True
    speed_factor: float = 0.0  # lockstep pacing: simulated s per wall s (0: as fast as possible)
    #: real time: what a worker does between ticks, "sleep" (then a short spin) or "spin"
    idle: Literal["sleep", "spin"] = "sleep"
    faults: dict[str, Any] = field(default_factory=dict)  # fta_hil.fleet.fault_plan.Faults.to_dict()
    #: MAVLink 2 signing: the key file (see :mod:`bridge.mavlink.signing`; the key itself never goes
    #: into the spec); None: unsigned
    signing_key_file: str | None = None
    #: agents whose controller is a program outside the fleet (docs/hil.md): their vehicles keep
    #: streaming to 127.0.0.1:14540+i, where the fleet binds nothing, and relay the neighbours'
    #: states there as MAVLink
    external: list[int] = field(default_factory=list)
    #: lockstep: how long (s) a vehicle waits for its external controller's answer to one
    #: sample (re-sending the sample meanwhile) before the run fails naming agent and tick
    external_timeout: float = 30.0
    #: what flies the external agents: "program" (yours, started by you: docs/hil.md) or
    #: "micropython" (the fleet starts the on-board program, ``firmware_model/main.py``, as a
    #: ``micropython`` unix-port process per external agent and reaps it: docs/firmware.md)
    controller: str = "program"
    #: the MicroPython controllers' heap (``micropython -X heapsize=...``): bytes, or with k / m
    micropython_heap: str = "96k"
    #: the external controllers' offboard link (docs/hil.md): "udp" (PX4 SITL's offboard port)
    #: or "serial" (MAVLink on a serial line, as PX4 HITL: a relay in the launcher carries the
    #: vehicle's UDP link onto a pty pair paced at ``baud``, or onto a real device)
    link: Literal["udp", "serial"] = "udp"
    #: link "serial": real devices by agent (``{"1": "/dev/ttyACM0:921600"}``, keys the agent
    #: index as a string, as JSON has them); the other external agents get a pty line
    devices: dict[str, str] = field(default_factory=dict)
    #: link "serial": the baud of the pty lines and of the devices named without one (8N1)
    baud: int = 921600
    #: the vehicles' ground-station links: "udp" (each vehicle to ``ports.gcs_port`` on its host,
    #: PX4 SITL's 14550) or "zenoh" (a relay in each worker process carries them on the Zenoh
    #: keys ``fta/<fleet>/mavlink/...``, for ``fta-hil gcs-bridge`` on the ground station's host:
    #: docs/hosts.md; needs a router)
    gcs: str = "udp"
    #: the constructor of the graph (``line``, ``ring``, ...; ``edges``: a list), for its
    #: description in result tables (``fta-hil join`` prints what ``fleet`` does)
    graph_kind: str = "edges"
    # -- the measurement model (docs/sensors.md) --
    #: what the vehicles report instead of the truth: a :class:`fta_hil.core.sensing.SensorModel`
    #: as its table (``att_noise``, ``gyro_noise``, ``gyro_bias``, ``delay``, ``seed``); ``{}``:
    #: the truth (then left out of the JSON, so the digest is the one without a model)
    sensor: dict[str, Any] = field(default_factory=dict)

    @property
    def sensor_model(self) -> SensorModel:
        """The measurement model of :attr:`sensor` (all zero: off)."""
        return sensor_model(self.sensor)

    def _check_sensor(self) -> None:
        m = sensor_model(self.sensor)
        m.check_steps(self.steps)
        object.__setattr__(self, "sensor", m.to_dict())
    # -- end of the measurement model --

    # ---- the plant (docs/plant.md; checked by fta_hil.core.rigid.check_plant) ----
    #: "kinematic" (the paper's: the commanded body rates are the body rates) or "rigid"
    #: (Euler's equations behind a PX4-style rate loop); the others are the rigid plant's only
    plant: str = "kinematic"
    #: a preset ("quadrotor", "cubesat-3u"), [Jxx, Jyy, Jzz] or a 3x3 list (kg m^2, body FRD)
    inertia: Any = "quadrotor"
    #: the rate loop's full-scale torque per body axis (N m; one number or three); None: the
    #: preset's
    torque_limit: Any = None
    #: the rate loop's rate (Hz): a whole number of sub-steps of a tick; 0: the preset's
    rate_loop_hz: float = 0.0
    #: PX4 rate-loop parameters (MC_ROLLRATE_P, ...) over the preset's, every vehicle alike
    rate_params: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._check_sensor()
        self.rigid()  # the plant's fields, each refused by name before anything starts
        if self.gcs not in GCS_LINKS:
            raise ConfigError("gcs", self.gcs, " | ".join(GCS_LINKS))
        if self.gcs == "zenoh" and self.transport != "zenoh":
            raise ConfigError("gcs", self.gcs, "udp, or zenoh with transport = zenoh",
                              f"transport = {self.transport!r}: the relay joins the mesh's router")
        if not isinstance(self.transport, str) or self.transport not in MESH_BACKENDS:
            raise ConfigError("transport", self.transport, one_of(MESH_BACKENDS))
        check_external(self.external, self.n)
        t = self.external_timeout
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not (0 < t < math.inf):
            raise ConfigError("external_timeout", t, "a finite number of seconds > 0")
        if self.controller not in CONTROLLERS:
            raise ConfigError("controller", self.controller, " | ".join(CONTROLLERS))
        if self.controller == "micropython" and not self.external:
            raise ConfigError("controller", self.controller, "program, or micropython with at "
                              "least one external agent", "no agent is external")
        heap_bytes(self.micropython_heap)
        object.__setattr__(self, "devices", check_link(self.link, self.devices, self.baud,
                                                       self.external))

    def rigid(self) -> RigidModel | None:
        """The rigid plant the spec describes, resolved for its tick (None: kinematic)."""
        return check_plant(self.plant, self.inertia, self.torque_limit, self.rate_loop_hz,
                           self.rate_params, self.dt)

    def plant_summary(self) -> dict[str, Any]:
        """What the plant is, for ``summary.json`` (``plant``)."""
        m = self.rigid()
        return {"plant": "kinematic"} if m is None else m.summary()

    @property
    def mesh(self) -> MeshBackend:
        """The mesh backend of :attr:`transport` (its factory, codec, reach)."""
        return MESH_BACKENDS[self.transport]

    def graph(self) -> Graph:
        return Graph.from_edges(self.n, self.edges, self.weights)

    def describe_graph(self) -> str:
        """The graph as ``fta-hil fleet`` describes it (``line graph, n=3, ...``)."""
        return Graph.from_edges(self.n, self.edges, self.weights, kind=self.graph_kind).describe()

    def digest(self) -> str:
        """SHA-256 (hex) of the spec's canonical JSON, without ``signing_key_file`` (each host
        has the key at a path of its own): two processes with equal digests run the same
        fleet (``fta-hil join`` refuses parts whose digests differ)."""
        import hashlib

        d = json.loads(self.to_json())
        d.pop("signing_key_file", None)
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()

    def to_json(self) -> str:
        d = self.__dict__.copy()
        d["ports"] = self.ports.__dict__
        if not d["sensor"]:  # no measurement model: the JSON (and digest) of before it existed
            del d["sensor"]
        return json.dumps(d)

    @classmethod
    def from_json(cls, text: str) -> FleetSpec:
        d = json.loads(text)
        d["ports"] = PortPlan(**d["ports"])
        d["edges"] = [tuple(e) for e in d["edges"]]
        return cls(**d)


#: how the vehicles reach their ground station (:attr:`FleetSpec.gcs`)
GCS_LINKS = ("udp", "zenoh")
#: what flies a fleet's external agents (:attr:`FleetSpec.controller`)
CONTROLLERS = ("program", "micropython")
#: the MicroPython heap sizes accepted (bytes): from a small board's to a large one's
HEAP_RANGE = (8 * 1024, 64 * 1024 * 1024)


def heap_bytes(text: object, field: str = "micropython_heap") -> int:
    """A MicroPython heap size as ``-X heapsize`` takes it (``65536``, ``64k``, ``2m``) in
    bytes, within :data:`HEAP_RANGE`; else a :class:`ConfigError` naming ``field``."""
    allowed = f"bytes, or with k or m (e.g. 64k), from {HEAP_RANGE[0] // 1024}k to " \
              f"{HEAP_RANGE[1] // (1024 * 1024)}m"
    t = str(text).strip().lower() if isinstance(text, (str, int)) and not isinstance(
        text, bool) else ""
    mult = {"k": 1024, "m": 1024 * 1024}.get(t[-1:], 1)
    digits = t[:-1] if mult != 1 else t
    if not digits.isdigit():
        raise ConfigError(field, text, allowed)
    n = int(digits) * mult
    if not HEAP_RANGE[0] <= n <= HEAP_RANGE[1]:
        raise ConfigError(field, text, allowed)
    return n


def check_external(agents: object, n: int, field: str = "external") -> list[int]:
    """``agents`` as a list of distinct agent indices in ``0 .. n-1`` (the external agents), or a
    :class:`ConfigError` naming ``field``, the value and what is allowed."""
    allowed = f"distinct agent indices in 0 .. {n - 1}"
    if not isinstance(agents, (list, tuple)) or not all(
            isinstance(i, int) and not isinstance(i, bool) for i in agents):
        raise ConfigError(field, agents, f"a list of {allowed}")
    for i in agents:
        if not 0 <= i < n:
            raise ConfigError(field, agents, allowed, f"agent {i} is out of range: the fleet has "
                              f"{n} agents")
    dup = sorted({i for i in agents if list(agents).count(i) > 1})
    if dup:
        raise ConfigError(field, agents, allowed, f"agent {dup[0]} is named twice")
    return [int(i) for i in agents]


def check_link(link: object, devices: object, baud: object, external: list[int], *,
               fields: tuple[str, str, str] = ("link", "devices", "baud")) -> dict[str, str]:
    """The serial-line settings checked (:class:`ConfigError` naming the field, the value and
    what is allowed): ``link`` "udp" or "serial" (serial needs an external agent); ``devices``
    only for external agents on link "serial", each ``PATH[:BAUD]``; ``baud`` a standard rate.
    Returns ``devices`` with string keys (``str(agent)``)."""
    from bridge.serial_line import DeviceSpec, SerialConfigError, check_baud

    f_link, f_dev, f_baud = fields
    if link not in ("udp", "serial"):
        raise ConfigError(f_link, link, "udp | serial")
    if link == "serial" and not external:
        raise ConfigError(f_link, link, "udp, or serial with at least one external agent",
                          "no agent is external: a serial line carries an external "
                          "controller's offboard link")
    try:
        check_baud(baud, f_baud)
    except SerialConfigError as e:
        raise ConfigError(e.field, e.value, e.allowed, e.why) from None
    if not isinstance(devices, dict):
        raise ConfigError(f_dev, devices, "a table of agent -> PATH[:BAUD]")
    out: dict[str, str] = {}
    for key, path in devices.items():
        try:
            i = int(key)
        except (TypeError, ValueError):
            raise ConfigError(f_dev, devices, "agent indices as keys", f"{key!r} is not an "
                              "agent index") from None
        if link != "serial":
            raise ConfigError(f_dev, devices, "none with link = udp (a device carries an external "
                              "agent's link = serial)")
        if i not in external:
            raise ConfigError(f_dev, devices, f"devices for the external agents {external} only",
                              f"agent {i} is not external")
        try:
            DeviceSpec.parse(path, default_baud=int(baud), field=f"{f_dev}[{i}]")  # type: ignore[call-overload]
        except SerialConfigError as e:
            raise ConfigError(e.field, e.value, e.allowed, e.why) from None
        out[str(i)] = str(path)
    return out


def device_specs(spec: FleetSpec) -> dict[int, Any]:
    """``{agent: bridge.serial_line.DeviceSpec}`` of the spec's real serial devices."""
    from bridge.serial_line import DeviceSpec

    return {int(k): DeviceSpec.parse(v, default_baud=spec.baud, field=f"devices[{k}]")
            for k, v in spec.devices.items()}


def parse_device_option(text: str, field: str = "--device") -> tuple[int, str]:
    """``AGENT=PATH[:BAUD]`` (e.g. ``1=/dev/ttyACM0:921600``) as ``(agent, "PATH[:BAUD]")``;
    the path and baud are checked with the rest of the spec (:func:`check_link`)."""
    syntax = "AGENT=PATH[:BAUD], e.g. 1=/dev/ttyACM0 or 1=/dev/ttyACM0:921600"
    agent, eq, path = text.partition("=")
    if not eq or not agent.strip().isdigit() or not path.strip():
        raise ConfigError(field, text, syntax)
    return int(agent), path.strip()


def parse_agent_set(text: str, n: int, field: str = "--external") -> list[int]:
    """Agents named as on the command line: ``all``, or a comma list of ``A`` and ``A-B``
    (0-based, inclusive), e.g. ``1``, ``0,2``, ``0-3``; sorted. Out-of-range, repeated and
    malformed entries are a :class:`ConfigError` naming ``field``."""
    t = text.strip()
    if t == "all":
        return list(range(n))
    syntax = f"all, or a comma list of A and A-B (0-based agent indices in 0 .. {n - 1})"
    ids: list[int] = []
    for part in t.split(","):
        lo, dash, hi = part.strip().partition("-")
        try:
            a = int(lo)
            b = int(hi) if dash else a
        except ValueError:
            raise ConfigError(field, text, syntax, f"{part.strip()!r} is not A or A-B") from None
        if a < 0 or b < a:
            raise ConfigError(field, text, syntax, f"{part.strip()!r} is not A or A-B with "
                              "0 <= A <= B")
        ids.extend(range(a, b + 1))
    return sorted(check_external(ids, n, field))


def load_signing_key(spec: FleetSpec) -> bytes | None:
    """The spec's signing key (None: signing off); a bad key file is a :class:`ConfigError`
    naming the file, its size and what is allowed."""
    if spec.signing_key_file is None:
        return None
    from bridge.mavlink.signing import SigningKeyError, load_key_file

    try:
        return load_key_file(spec.signing_key_file)
    except SigningKeyError as e:
        raise ConfigError("signing_key_file", spec.signing_key_file, e.allowed,
                          e.problem) from None


def spec_from_scenario(sc: Any, *, duration: float | None = None, dt: float | None = None,
                       mode: Literal["lockstep", "realtime"] = "lockstep",
                       transport: str = "loopback",
                       ports: PortPlan | None = None, protocol: Any = None,
                       tlog: bool = True, speed_factor: float = 0.0,
                       idle: Literal["sleep", "spin"] = "sleep",
                       faults: dict[str, Any] | None = None,
                       signing_key_file: str | None = None,
                       external: list[int] | None = None,
                       external_timeout: float = 30.0, controller: str = "program",
                       micropython_heap: str = "96k", link: Literal["udp", "serial"] = "udp",
                       devices: dict[str, str] | None = None, baud: int = 921600,
                       sensor: SensorModel | None = None,
                       plant: dict[str, Any] | None = None) -> FleetSpec:
    """A :class:`FleetSpec` for a :class:`fta_hil.core.scenarios.Scenario` (firmware parameters from
    :func:`fta_hil.fleet.reference.params_for_agent`); ``sensor``: the measurement model, else
    the scenario's; ``plant``: the plant's fields (``plant``, ``inertia``, ...) over the
    scenario's (``Scenario.plant``)."""
    from fta_hil.fleet.reference import params_for_agent

    h = dt if dt is not None else sc.dt
    dur = duration if duration is not None else sc.duration
    proto = protocol if protocol is not None else sc.protocol
    g = sc.graph
    steps = round(dur / h)
    if steps < 1:
        raise ConfigError("duration", dur, f">= dt ({h} s)")
    stores = [params_for_agent(proto, i, base_hz=1.0 / h) for i in range(g.n)]
    from firmware_model.params import PARAMS

    params = [{p[0]: st.values[k] for k, p in enumerate(PARAMS)} for st in stores]
    pp = ports or PortPlan()
    pp.check(g.n)
    return FleetSpec(n=g.n, edges=[(int(a), int(b)) for a, b in g.edges],
                     weights=[float(w) for w in g.weights],
                     x0=[[float(v) for v in row] for row in sc.x0], params=params, dt=h,
                     steps=steps, mode=mode, transport=transport, ports=pp, tlog=tlog,
                     speed_factor=speed_factor, idle=idle, faults=dict(faults or {}),
                     signing_key_file=signing_key_file, external=list(external or []),
                     external_timeout=external_timeout, controller=controller,
                     micropython_heap=micropython_heap, link=link, devices=dict(devices or {}),
                     baud=baud, graph_kind=str(getattr(g, "kind", "edges")),
                     sensor=(sensor if sensor is not None else sc.sensor).to_dict(),
                     **_plant_fields({**dict(getattr(sc, "plant", {})), **dict(plant or {})}))


def _plant_fields(fields: dict[str, Any]) -> dict[str, Any]:
    """The plant's fields of a spec (:data:`fta_hil.core.rigid.PLANT_FIELDS`); another name is
    refused by name (not a TypeError from the constructor)."""
    from fta_hil.core.rigid import PLANT_FIELDS

    for k in fields:
        if k not in PLANT_FIELDS:
            raise ConfigError(f"plant field {k!r}", fields[k], ", ".join(PLANT_FIELDS))
    return fields

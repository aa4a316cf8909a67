"""In-process reference fleet: N plants and N firmware controllers stepped in lockstep.

This is the ground truth the networked fleet is compared with: the very controller code that
would be flashed (``firmware_model``), fed by exact SO(3) plants, with neighbour states passed
by direct calls. For the same configuration and discretisation it equals the vectorised
simulator (``fta_hil.sim.engine``) to rounding.

One lockstep tick ``k``: every plant's attitude goes to its controller (``set_attitude``),
every controller's ``x_i`` goes into its neighbours' tables (received at tick ``k``), every
controller steps, and every plant advances one base period under the command it got.
"""

from __future__ import annotations

import array
import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from bridge.mavlink.px4_params import RateParams
from firmware_model import laws as fwl
from firmware_model import params as fwp
from firmware_model.controller import Controller
from firmware_model.so3lite import quat_to_rotvec, rotvec_to_quat
from fta_hil.core import so3
from fta_hil.core.graphs import Graph
from fta_hil.core.protocols import Protocol
from fta_hil.core.rigid import RigidModel
from fta_hil.core.sensing import SensorModel
from fta_hil.errors import ConfigError
from fta_hil.fleet.plant import RigidPlant
from fta_hil.fleet.sensor import Sensor, sensor_for
from fta_hil.sim.engine import _plant_step

__all__ = ["ReferenceFleet", "WireModel", "params_for_agent", "relay_roundtrip", "run_reference"]

_F32X4 = struct.Struct("<4f")

Array = NDArray[np.float64]


def params_for_agent(protocol: Protocol, i: int, *, base_hz: float, rate_div: int = 1,
                     stale_ticks: int = 50) -> fwp.ParamStore:
    """The firmware parameter table of agent ``i`` that runs ``protocol`` at period
    ``rate_div / base_hz``. Raises :class:`ConfigError` for what the firmware cannot express."""
    if protocol.sign_zero != "zero" or protocol.zero_tol > 1.0:
        raise ConfigError("sign_zero", protocol.sign_zero,
                          "zero (the firmware never picks a fixed direction for sign(0))")
    d = protocol.disc_of(i)
    a = protocol.actuator
    over: dict[str, float] = {
        "FTA_PROTOCOL": protocol.number,
        "FTA_DISC": fwl.code(fwl.DISCS, d.kind),
        "FTA_BL_WIDTH": d.width,
        "FTA_CAPTURE_K": d.capture_k,
        "FTA_RELAX": protocol.relax_of(i),
        "FTA_ZERO_TOL": protocol.zero_tol,
        "FTA_RATE_MAX": min(a.rate_max, 100.0),
        "FTA_QUANT": fwl.code(fwl.QUANTS, a.quantiser),
        "FTA_QUANT_LVL": a.levels,
        "FTA_RATE_DIV": rate_div,
        "FTA_BASE_HZ": base_hz,
        "FTA_STALE_TCK": stale_ticks,
    }
    if protocol.number == fwl.PROTO_DIRECTION:
        law = protocol.laws[i]
        over["FTA_LAW"] = fwl.code(fwl.LAWS, law.kind)
        over[fwl.text(fwl.LAWS, law.kind, fwl.GAIN_PARAM)] = law.gain
        limit = fwl.text(fwl.LAWS, law.kind, fwl.LIMIT_PARAM)
        if limit:
            over[limit] = law.limit
        elif law.limit != math.inf and law.lipschitz:  # the numpy law would cap it at the limit
            raise ConfigError(f"agent {i} law.limit", law.limit,
                              f"inf: the firmware's {law.kind} map has no rate limit")
    else:
        over["FTA_GAIN"] = protocol.gains[i]
    try:
        return fwp.ParamStore(over)
    except (KeyError, ValueError) as e:
        raise ConfigError(f"agent {i} firmware parameter", str(e), "the firmware's ranges") from None


@dataclass(frozen=True)
class WireModel:
    """What the links between plant, controller and neighbours do to the numbers, so the
    reference can reproduce a networked fleet bit for bit: MAVLink carries attitudes and rate
    setpoints as float32; a mesh may quantise neighbour states (CAN: int16 counts); an external
    controller (agents ``relayed_to``) gets its neighbours' states, as its worker received them,
    relayed on its offboard link as ATTITUDE_QUATERNION (:func:`relay_roundtrip`)."""

    attitude_f32: bool = False
    command_f32: bool = False
    state_roundtrip: Callable[[float, float, float], tuple[float, float, float]] | None = None
    relayed_to: frozenset[int] = frozenset()

    @classmethod
    def mavlink(cls, state_roundtrip: Callable[[float, float, float], tuple[float, float, float]]
                | None = None, *, relayed_to: Sequence[int] = ()) -> WireModel:
        return cls(True, True, state_roundtrip, frozenset(relayed_to))


def relay_roundtrip(x0: float, x1: float, x2: float) -> tuple[float, float, float]:
    """What an external controller takes from a neighbour's relayed state ``x`` (rad): the
    firmware's exp (:func:`firmware_model.so3lite.rotvec_to_quat`), float32 on the wire, the
    firmware's log (:func:`firmware_model.so3lite.quat_to_rotvec`, as ``set_attitude``)."""
    q = array.array("d", [0.0] * 4)
    rotvec_to_quat(x0, x1, x2, q, 0)
    w, a, b, c = _F32X4.unpack(_F32X4.pack(q[0], q[1], q[2], q[3]))
    out = array.array("d", [0.0] * 3)
    quat_to_rotvec(w, a, b, c, out, 0)
    return out[0], out[1], out[2]


def _f32(v: float) -> float:
    return float(np.float32(v))


@dataclass
class ReferenceFleet:
    """Plants (quaternions, exact SO(3) zero-order hold) and firmware controllers."""

    graph: Graph
    controllers: list[Controller]
    q: Array
    base_dt: float
    tick: int = 0
    wire: WireModel = WireModel()
    #: the measurement model's sensors, one per agent (docs/sensors.md), or None: the truth
    sensors: list[Sensor] | None = None
    omega: Array | None = None  # the body rates over the last tick (the sensors' gyro truth)
    #: the rigid plants (docs/plant.md), the same class a fleet's vehicles fly; None: the
    #: kinematic plant, stepped for the whole fleet at once (``_plant_step``)
    plants: list[RigidPlant] | None = None

    @classmethod
    def build(cls, graph: Graph, protocol: Protocol | None, x0: Array, *, dt: float,
              rate_div: int = 1, stores: Sequence[fwp.ParamStore] | None = None,
              wire: WireModel | None = None, sensor: SensorModel | None = None,
              rigid: RigidModel | None = None,
              rate_stores: Sequence[RateParams] | None = None) -> ReferenceFleet:
        """Fleet whose controllers run every ``rate_div`` base ticks of ``dt / rate_div`` s,
        configured from ``protocol`` or, when given, from explicit parameter ``stores``; on
        ``rigid`` plants (their rate loops' parameters ``rate_stores``, default the model's),
        else on the kinematic plant; its controllers see what ``sensor`` reports (default: the
        truth)."""
        if stores is None:
            if protocol is None:
                raise ConfigError("protocol", None, "a Protocol, or explicit parameter stores")
            protocol.validate_for(graph)
        elif len(stores) != graph.n:
            raise ConfigError("stores", len(stores), f"{graph.n} (one per agent)")
        x = so3.validate_rotvecs(x0, field="x0")
        if x.shape != (graph.n, 3):
            raise ConfigError("x0", f"array of shape {x.shape}", f"shape ({graph.n}, 3)")
        base_dt = dt / rate_div
        ctrls = []
        A = graph.csr
        cap = int(np.max(np.diff(A.indptr)))
        for i in range(graph.n):
            if stores is not None:
                st = stores[i]
            else:
                assert protocol is not None
                st = params_for_agent(protocol, i, base_hz=1.0 / base_dt, rate_div=rate_div)
            c = Controller(i, st, capacity=cap)
            for k in range(A.indptr[i], A.indptr[i + 1]):
                c.add_neighbour(int(A.indices[k]), float(A.data[k]))
            ctrls.append(c)
        plants = None
        if rigid is not None:
            if rate_stores is not None and len(rate_stores) != graph.n:
                raise ConfigError("rate_stores", len(rate_stores), f"{graph.n} (one per agent)")
            plants = [RigidPlant((float(x[i][0]), float(x[i][1]), float(x[i][2])), rigid.inertia,
                                 rigid.torque_limit, rigid.substeps,
                                 rate_stores[i] if rate_stores is not None
                                 else RateParams(rigid.rate_params)) for i in range(graph.n)]
        q = so3.quat_exp(x, libm=True)
        # the measurement model, primed at tick 0 (an inactive one builds no sensor)
        built = [] if sensor is None else [
            sensor_for(sensor, i, (float(r[0]), float(r[1]), float(r[2]), float(r[3])))
            for i, r in enumerate(q)]
        return cls(graph, ctrls, q, base_dt, wire=wire or WireModel(),
                   sensors=[s for s in built if s is not None] or None, plants=plants)

    def step(self) -> Array:
        """One lockstep base tick; returns the commands applied over it, ``(n, 3)`` rad/s."""
        k = self.tick
        ctrls = self.controllers
        wire = self.wire
        qin = self.q if self.sensors is None else self._sense(k)
        if wire.attitude_f32:
            qin = qin.astype(np.float32).astype(np.float64)
        for i, c in enumerate(ctrls):
            q = qin[i]
            c.set_attitude(float(q[0]), float(q[1]), float(q[2]), float(q[3]))
        A = self.graph.csr
        rt = wire.state_roundtrip
        for i, c in enumerate(ctrls):
            x0, x1, x2 = c.x[0], c.x[1], c.x[2]
            if rt is not None:
                x0, x1, x2 = rt(x0, x1, x2)
            relayed = relay_roundtrip(x0, x1, x2) if wire.relayed_to else (x0, x1, x2)
            for j in A.indices[A.indptr[i] : A.indptr[i + 1]]:
                y0, y1, y2 = relayed if int(j) in wire.relayed_to else (x0, x1, x2)
                ctrls[int(j)].table.update(i, y0, y1, y2, k)
        omega = np.array([list(c.step(k)) for c in ctrls])
        if wire.command_f32:
            omega = omega.astype(np.float32).astype(np.float64)
        if self.plants is None:
            self.q = _plant_step(self.q, omega, self.base_dt)
            self.omega = omega
        else:
            for i, p in enumerate(self.plants):
                p.step(self.base_dt, (float(omega[i, 0]), float(omega[i, 1]), float(omega[i, 2])))
            self.q = np.array([p.q for p in self.plants])
            self.omega = np.array([p.body_rates() for p in self.plants])  # as a vehicle's sensor
        self.tick = k + 1
        return omega

    def _sense(self, k: int) -> Array:
        """The measurement model: each sensor takes tick ``k``'s truth (tick 0's was taken when
        it was primed) and reports its estimate, as each vehicle of a fleet does."""
        assert self.sensors is not None
        out = np.empty_like(self.q)
        for i, s in enumerate(self.sensors):
            if k > 0:
                r = self.q[i]
                assert self.omega is not None
                w = self.omega[i]
                s.sample(k, (float(r[0]), float(r[1]), float(r[2]), float(r[3])),
                         (float(w[0]), float(w[1]), float(w[2])))
            out[i] = s.q
        return out

    @property
    def x(self) -> Array:
        return so3.quat_log(self.q, field="x", libm=True)


def run_reference(graph: Graph, protocol: Protocol, x0: Array, *, dt: float, steps: int,
                  rate_div: int = 1, wire: WireModel | None = None,
                  sensor: SensorModel | None = None) -> tuple[Array, Array]:
    """States ``x`` (``(steps+1, n, 3)``, the truth) and commands (``(steps, n, 3)``) of a
    reference run (its controllers on what ``sensor`` reports)."""
    fleet = ReferenceFleet.build(graph, protocol, x0, dt=dt, rate_div=rate_div, wire=wire,
                                 sensor=sensor)
    xs = np.empty((steps + 1, graph.n, 3))
    ws = np.empty((steps, graph.n, 3))
    xs[0] = fleet.x
    for k in range(steps):
        ws[k] = fleet.step()
        xs[k + 1] = fleet.x
    if not math.isfinite(float(np.max(np.abs(xs)))):
        raise ConfigError("reference run", "non-finite state", "finite")
    return xs, ws

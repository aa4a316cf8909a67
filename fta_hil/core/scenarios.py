"""Named scenarios: the paper's examples and a seeded random fleet.

Each scenario fixes a graph, a protocol, initial attitudes (rotation vectors, rad) and a
discretisation, and states what the paper predicts (``expect``):

``paper-sliding``   Example 1: complete graph of 3, every agent on sign. The Filippov inclusion
                    admits *sliding consensus*: at consensus any common velocity is a solution, so
                    the fleet can drift out of the pi-ball. The run selects that solution
                    (``sign_zero="radial"`` once ``|u_i| <= 50 g dt``) and shows the exit; with the
                    paper's ``sign(0) = 0`` the discrete system barely drifts (``sign_zero="zero"``).
``paper-global``    Example 2, first system: line 1-2-3, agent 1 linear, agents 2 and 3 sign;
                    Theorem 1 (i) holds: finite-time consensus within the bound.
``paper-modified``  Example 2, modified: agents 1 and 3 linear, agent 2 sign; Theorem 1 does not
                    apply. From ``x1 + x3 = x2 = 0`` the solution decays like ``e^{-t}``: only
                    asymptotic.
``protocol2-local`` Protocol 2 on a ring of 4 with ``sum |x_i(0)|^2 = 0.8 pi^2 < pi^2``
                    (Theorem 2's local region): finite time.
``random``          A seeded random connected graph, one linear agent, initial angles up to 0.9 pi.
``paper-global-noisy`` ``paper-global`` flown on what a real vehicle reports: a noisy attitude
                    estimate (0.01 rad per axis), a noisy, biased gyro and a 3-tick delay
                    (:data:`NOISY_SENSOR`, docs/sensors.md). The sign laws chatter around
                    consensus in a band several times wider than without the model; a
                    measurement model needs the fleet or its reference (``fta-hil fleet``), the
                    vectorised simulator refuses it.
``paper-global-rigid`` ``paper-global`` on the rigid plant (``plant``): each agent a quadrotor
                    (PX4 SITL's iris inertia and torque) whose PX4-style rate loop tracks the
                    commanded rates (docs/plant.md); the simulator runs it on numpy.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from fta_hil.core.graphs import Graph
from fta_hil.core.protocols import Protocol
from fta_hil.core.sensing import SensorModel
from fta_hil.errors import ConfigError

__all__ = ["NOISY_SENSOR", "SCENARIOS", "Scenario", "build_scenario", "random_rotvecs"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    graph: Graph
    protocol: Protocol
    x0: Array
    dt: float
    duration: float
    expect: str  # "finite-time" | "asymptotic" | "sliding" | "finite-time-local" | "noisy-band"
    #: what the vehicles report instead of the truth (all zero: the truth; docs/sensors.md)
    sensor: SensorModel = field(default_factory=SensorModel)
    #: the plant's fields of a fleet spec (``plant``, ``inertia``, ...: fta_hil.core.rigid);
    #: empty: the paper's kinematic plant
    plant: dict[str, Any] = field(default_factory=dict)


def random_rotvecs(n: int, max_angle: float, rng: np.random.Generator) -> Array:
    """``n`` rotation vectors uniform in the ball ``|x| < max_angle`` (rad) of R^3."""
    if not (0 < max_angle < math.pi):
        raise ConfigError("init angle", max_angle, "0 < angle < pi rad")
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = max_angle * rng.random(n) ** (1.0 / 3.0)
    return np.asarray(d * r[:, None])


# Initial attitudes of the paper's three-agent examples (rad); the paper gives none, these
# spread the agents over most of the pi-ball (norms 1.37, 1.53, 1.95).
_X3 = np.array([[1.0, -0.5, 0.8], [-0.9, 1.2, 0.3], [0.2, 0.4, -1.9]])


def _paper_sliding(dt: float, gain: float, seed: int) -> Scenario:
    return Scenario(
        "paper-sliding",
        "Example 1: all-sign complete graph of 3; sliding consensus leaves the pi-ball",
        Graph.complete(3),
        Protocol.protocol1(3, gain=gain, sign_zero="radial", zero_tol=50.0 * gain * dt),
        _X3.copy(), dt, 10.0, "sliding",
    )


def _paper_global(dt: float, gain: float, seed: int) -> Scenario:
    return Scenario(
        "paper-global",
        "Example 2: line 1-2-3, agent 1 linear, agents 2-3 sign (Theorem 1 (i))",
        Graph.line(3),
        Protocol.protocol1(3, lipschitz_agents=[0], gain=gain, lipschitz_gain=gain),
        _X3.copy(), dt, 8.0, "finite-time",
    )


def _paper_global_rigid(dt: float, gain: float, seed: int) -> Scenario:
    sc = _paper_global(dt, gain, seed)
    return Scenario(
        "paper-global-rigid",
        "Example 2 on rigid quadrotors: PX4-style rate loops track the commanded rates",
        sc.graph, sc.protocol, sc.x0, dt, sc.duration, "finite-time",
        plant={"plant": "rigid", "inertia": "quadrotor"},
    )


def _paper_modified(dt: float, gain: float, seed: int) -> Scenario:
    a = np.array([0.9, -0.6, 0.5])
    return Scenario(
        "paper-modified",
        "Example 2 modified: agents 1 and 3 linear, 2 sign; from x1 + x3 = x2 = 0 decays like e^-t",
        Graph.line(3),
        # sign(u) = 0 for |u| <= 1e-12 rad: the group product leaves x1 + x3 ~ 1e-17 off zero,
        # which an exact sign amplifies to g*dt (agent 2 then chatters around 0: another
        # Filippov solution); this keeps the run on the paper's e^-t solution.
        Protocol.protocol1(
            3, lipschitz_agents=[0, 2], gain=gain, lipschitz_gain=gain, zero_tol=1e-12
        ),
        np.stack([a, np.zeros(3), -a]), dt, 12.0, "asymptotic",
    )


def _protocol2_local(dt: float, gain: float, seed: int) -> Scenario:
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(4, 3))
    x *= math.sqrt(0.8) * math.pi / math.sqrt(float(np.sum(x**2)))
    return Scenario(
        "protocol2-local",
        "Protocol 2 (component-wise sign), ring of 4, sum |x_i(0)|^2 = 0.8 pi^2 (Theorem 2)",
        Graph.ring(4),
        Protocol.protocol2(4, gain=gain),
        x, dt, 6.0, "finite-time-local",
    )


def _random(dt: float, gain: float, seed: int) -> Scenario:
    rng = np.random.default_rng(seed)
    n = 8
    g = Graph.random_connected(n, p=0.3, seed=seed)
    return Scenario(
        "random",
        f"random connected graph of {n} (seed {seed}), agent 0 linear, angles up to 0.9 pi",
        g,
        Protocol.protocol1(n, lipschitz_agents=[0], gain=gain, lipschitz_gain=gain),
        random_rotvecs(n, 0.9 * math.pi, rng), dt, 10.0, "finite-time",
    )


#: ``paper-global-noisy``'s measurement model: an attitude estimate good to 0.01 rad (0.6 deg)
#: per axis, a gyro with 0.005 rad/s of white noise and a 0.002 rad/s bias per axis, three
#: control periods from sensor to controller (30 ms at the fleet's 100 Hz)
NOISY_SENSOR = SensorModel(att_noise=0.01, gyro_noise=0.005, gyro_bias=0.002, delay=3, seed=0)


def _paper_global_noisy(dt: float, gain: float, seed: int) -> Scenario:
    sc = _paper_global(dt, gain, seed)
    return Scenario(
        "paper-global-noisy",
        "Example 2 (paper-global) on a noisy attitude estimate, a noisy biased gyro and a "
        "3-tick sensor delay",
        sc.graph, sc.protocol, sc.x0, dt, sc.duration, "noisy-band",
        SensorModel(NOISY_SENSOR.att_noise, NOISY_SENSOR.gyro_noise, NOISY_SENSOR.gyro_bias,
                    NOISY_SENSOR.delay, seed),
    )


SCENARIOS: dict[str, Callable[[float, float, int], Scenario]] = {
    "paper-sliding": _paper_sliding,
    "paper-global": _paper_global,
    "paper-global-rigid": _paper_global_rigid,
    "paper-modified": _paper_modified,
    "protocol2-local": _protocol2_local,
    "random": _random,
    "paper-global-noisy": _paper_global_noisy,
}


def build_scenario(name: str, *, dt: float = 1e-3, gain: float = 1.0, seed: int = 0) -> Scenario:
    """The scenario ``name`` at control period ``dt`` (s) and gain ``gain`` (rad/s)."""
    if name not in SCENARIOS:
        raise ConfigError("scenario", name, " | ".join(SCENARIOS))
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ConfigError("dt", dt, "a finite number of seconds > 0")
    if not (isinstance(gain, (int, float)) and math.isfinite(gain) and gain > 0):
        raise ConfigError("gain", gain, "a finite number of rad/s > 0")
    return SCENARIOS[name](float(dt), float(gain), int(seed))

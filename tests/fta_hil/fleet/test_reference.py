"""The in-process reference fleet (firmware controllers + plants) equals the vectorised simulator."""

from __future__ import annotations

import numpy as np
import pytest

from fta_hil.core.graphs import Graph
from fta_hil.core.protocols import Actuator, Discretisation, Protocol
from fta_hil.core.scenarios import build_scenario, random_rotvecs
from fta_hil.errors import ConfigError
from fta_hil.fleet.reference import ReferenceFleet, params_for_agent, run_reference
from fta_hil.sim.engine import SimConfig, simulate

ACTUATORS = {
    "ideal": Actuator(),
    "int16": Actuator(rate_max=4.0, quantiser="int16"),
    "levels": Actuator(rate_max=2.0, quantiser="levels", levels=7),
    "float32": Actuator(quantiser="float32"),
    "saturating": Actuator(rate_max=0.6),
}


def _compare(graph: Graph, proto: Protocol, x0: np.ndarray, dt: float, steps: int) -> tuple[float, float]:
    xs, ws = run_reference(graph, proto, x0, dt=dt, steps=steps)
    r = simulate(graph, proto, x0, SimConfig(dt=dt, duration=steps * dt, record_every=1))
    assert r.x is not None and r.omega is not None
    return float(np.max(np.abs(xs - r.x))), float(np.max(np.abs(ws - r.omega[:-1])))


@pytest.mark.parametrize("disc", ["plain", "boundary", "implicit"])
@pytest.mark.parametrize("act", list(ACTUATORS))
def test_reference_equals_simulator_example2(disc: str, act: str) -> None:
    sc = build_scenario("paper-global")
    p = sc.protocol.with_discretisation(Discretisation(disc)).with_actuator(ACTUATORS[act])  # type: ignore[arg-type]
    dx, dw = _compare(sc.graph, p, sc.x0, 1e-3, 2500)
    assert dx <= 1e-12 and dw <= 1e-9  # measured: 0.0 and 0.0 (bit for bit)


@pytest.mark.parametrize("disc", ["plain", "implicit"])
def test_reference_equals_simulator_protocol2_and_random_weighted(disc: str) -> None:
    sc = build_scenario("protocol2-local")
    p = sc.protocol.with_discretisation(Discretisation(disc))  # type: ignore[arg-type]
    dx, _ = _compare(sc.graph, p, sc.x0, 1e-3, 1500)
    assert dx <= 1e-12
    g = Graph.from_edges(5, [(0, 1), (1, 2), (2, 3), (3, 4), (4, 0), (1, 3)],
                         [1.0, 0.5, 2.0, 1.5, 0.75, 1.25])
    x0 = random_rotvecs(5, 2.8, np.random.default_rng(3))
    laws = Protocol.protocol1(5, lipschitz_agents=[2], lipschitz_kind="saturated", limit=0.7,
                              gain=1.3, lipschitz_gain=2.0)
    mixed = laws.with_discretisation([Discretisation(disc), Discretisation("boundary"),
                                      Discretisation(disc), Discretisation("plain"),
                                      Discretisation(disc)])  # type: ignore[arg-type]
    dx, _ = _compare(g, mixed, x0, 2e-3, 1500)
    assert dx <= 1e-12


def test_rate_divider_holds_the_command_between_control_ticks() -> None:
    sc = build_scenario("paper-global")
    fleet = ReferenceFleet.build(sc.graph, sc.protocol, sc.x0, dt=4e-3, rate_div=4)
    cmds = np.array([fleet.step() for _ in range(40)])
    for k in range(40):
        np.testing.assert_array_equal(cmds[k], cmds[k - k % 4])
    assert not np.array_equal(cmds[0], cmds[4])
    # four base sub-steps of the held rate equal one control step of the simulator (to rounding)
    r = simulate(sc.graph, sc.protocol, sc.x0, SimConfig(dt=4e-3, duration=0.04, record_every=1))
    assert r.x is not None
    np.testing.assert_allclose(fleet.x, r.x[-1], atol=1e-12)


def test_firmware_cannot_express_the_sliding_selection() -> None:
    sc = build_scenario("paper-sliding")
    with pytest.raises(ConfigError, match="sign_zero"):
        params_for_agent(sc.protocol, 0, base_hz=1000.0)

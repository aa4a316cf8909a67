"""The vectorised simulator on the rigid plant (fta_hil/sim/rigid.py): the fleet's scalar
plant, row by row, to rounding; ``simulate --scenario paper-global-rigid`` converges."""

from __future__ import annotations

import numpy as np
import pytest

from bridge.mavlink.px4_params import RateParams
from fta_hil.core.rigid import rigid_model
from fta_hil.core.scenarios import build_scenario
from fta_hil.core.theory import assess
from fta_hil.errors import ConfigError
from fta_hil.fleet.plant import RigidPlant
from fta_hil.sim.engine import SimConfig
from fta_hil.sim.rigid import RigidFleet
from fta_hil.sim.run import run_scenario


def test_the_vectorised_rigid_plant_is_the_scalar_one_to_rounding() -> None:
    """Three bodies (non-diagonal J, I, D and FF all on, a torque limit the commands saturate)
    under seeded random rate commands for 100 ticks of 10 ms at 400 Hz: attitudes and rates
    agree with three :class:`RigidPlant` to 1e-12."""
    m = rigid_model([[0.03, 0.001, 0.0], [0.001, 0.04, 0.002], [0.0, 0.002, 0.06]], [0.3, 0.3, 0.2],
                    400.0, {"MC_ROLLRATE_FF": 0.05, "MC_YAWRATE_D": 0.002}, 0.01)
    rng = np.random.default_rng(7)
    x0 = rng.normal(scale=0.5, size=(3, 3))
    plants = [RigidPlant((float(x[0]), float(x[1]), float(x[2])), m.inertia, m.torque_limit,
                         m.substeps, RateParams(m.rate_params)) for x in x0]
    fleet = RigidFleet(3, m)
    q = np.array([p.q for p in plants])
    saturated = 0
    for _ in range(100):
        cmd = rng.normal(scale=2.0, size=(3, 3))
        for p, c in zip(plants, cmd, strict=True):
            p.step(0.01, (float(c[0]), float(c[1]), float(c[2])))
        q, state = fleet.step(q, cmd, 0.01)
        fleet.commit(state)
        saturated += int(np.count_nonzero(np.abs(fleet.torque) >= fleet.torque_limit))
    assert saturated > 0  # the clip and the anti-windup were exercised
    np.testing.assert_allclose(q, np.array([p.q for p in plants]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(fleet.w, np.array([p.w for p in plants]), rtol=0, atol=1e-12)


def test_simulate_runs_paper_global_rigid_on_numpy_only() -> None:
    sc = build_scenario("paper-global-rigid", dt=0.01)
    run = run_scenario(sc, SimConfig(dt=0.01, duration=sc.duration))
    s = run.summary
    assert s["plant"]["plant"] == "rigid" and s["plant"]["substeps"] == 4
    T, bound = run.result.convergence_time, assess(sc.graph, sc.protocol, sc.x0).bound
    assert T is not None and bound is not None and 1.5 < T <= bound
    assert run.result.final_disagreement < 0.02
    with pytest.raises(ConfigError, match=r"engine = 'numba'.*numpy with the rigid plant"):
        run_scenario(sc, SimConfig(dt=0.01, duration=1.0, engine="numba"))
    with pytest.raises(ConfigError, match=r"integrator = 'xdot'.*so3 with the rigid plant"):
        run_scenario(sc, SimConfig(dt=0.01, duration=1.0, integrator="xdot"))

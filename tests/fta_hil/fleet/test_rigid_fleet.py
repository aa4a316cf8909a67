"""Fleets on the rigid plant (docs/plant.md): lockstep equals the in-process reference bit for
bit over loopback and Zenoh, with a ground station's MC_ROLLRATE_P change mid-run; the named
scenario ``paper-global-rigid`` converges."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fta_hil.core import so3
from fta_hil.core.metrics import max_pairwise_disagreement
from fta_hil.core.protocols import Discretisation
from fta_hil.core.scenarios import build_scenario
from fta_hil.core.theory import assess
from fta_hil.fleet.launch import reference_for, run_fleet
from fta_hil.fleet.spec import FleetSpec, PortPlan, spec_from_scenario
from tests.fta_hil.fleet.test_param_changes import _Client, run_with_client


def _spec(transport: str, duration: float, speed_factor: float = 0.0,
          **plant: object) -> FleetSpec:
    sc = build_scenario("paper-global-rigid")
    proto = sc.protocol.with_discretisation(Discretisation("implicit"))
    return spec_from_scenario(sc, duration=duration, dt=0.01, transport=transport,
                              ports=PortPlan.free(sc.graph.n), protocol=proto, tlog=False,
                              speed_factor=speed_factor, plant=dict(plant) or None)


@pytest.mark.parametrize(("transport", "workers"), [("loopback", 1), ("can", 1), ("zenoh", 2)])
def test_a_rigid_lockstep_fleet_equals_the_reference_bit_for_bit(transport: str, workers: int,
                                                                 tmp_path: Path) -> None:
    # 200 ticks; a 3U CubeSat's inertia with the quadrotor's torque and its own rate loop rate,
    # so the options travel to the workers (spec JSON) as well as the preset's defaults
    spec = _spec(transport, 2.0, inertia=[0.041867, 0.041867, 0.006667], torque_limit=0.5,
                 rate_loop_hz=500.0, rate_params={"MC_YAWRATE_P": 0.5})
    res = run_fleet(spec, tmp_path, workers=workers)
    assert res.equal_to_reference is True and res.max_diff_to_reference == 0.0
    pl = res.summary["plant"]
    assert (pl["plant"], pl["preset"], pl["substeps"], pl["rate_loop_hz"]) == ("rigid", None, 5,
                                                                              500.0)
    assert pl["rate_params"]["MC_YAWRATE_P"] == 0.5 and pl["torque_limit"] == [0.5, 0.5, 0.5]
    # the kinematic plant under the same controllers is another trajectory
    kin = reference_for(replace(spec, plant="kinematic", inertia="quadrotor", torque_limit=None,
                                rate_loop_hz=0.0, rate_params={}))
    assert float(np.max(np.abs(kin - res.q))) > 1e-2


def test_a_rigid_fleet_runs_in_real_time(tmp_path: Path) -> None:
    """The real-time tick's per-agent chain (the compiled hot path) steps the rigid plants too:
    100 ticks at 100 Hz on the wall clock, the disagreement falling as in lockstep."""
    spec = replace(_spec("loopback", 1.0), mode="realtime")
    res = run_fleet(spec, tmp_path)
    s = res.summary
    assert s["plant"]["plant"] == "rigid" and s["realtime"] is not None
    assert s["final_disagreement"] < 0.7 * s["initial_disagreement"]  # lockstep: 2.96 -> 1.68
    assert s["max_abs_diff_to_reference"] is not None and s["max_abs_diff_to_reference"] < 0.5


def test_a_ground_stations_rate_gain_change_mid_run_is_in_the_reference_too(
        tmp_path: Path) -> None:
    """MC_ROLLRATE_P set over pymavlink on vehicle 2's ground-station link and on vehicle 3's
    offboard link of a running fleet (paced at wall-clock time, 2 s): each is recorded at the
    tick whose plant step first used it, and the reference that applies them there equals the
    fleet bit for bit (the one without them does not)."""
    spec = _spec("loopback", 2.0, speed_factor=1.0)

    def act(client: _Client) -> None:
        client.param_set(1, "MC_ROLLRATE_P", 0.05)
        client.param_value(2, "MC_ROLLRATE_P", np.float32(0.05), "vehicle 2's MC_ROLLRATE_P")
        client.param_set(2, "MC_ROLLRATE_P", 0.4, link="offboard")
        client.param_value(3, "MC_ROLLRATE_P", np.float32(0.4), "vehicle 3's MC_ROLLRATE_P")

    res = run_with_client(spec, tmp_path / "run", act)
    ch = res.summary["param_changes"]
    assert [(c["agent"], c["name"], c["old"], c["link"]) for c in ch] == [
        (1, "MC_ROLLRATE_P", 0.15, "gcs"), (2, "MC_ROLLRATE_P", 0.15, "offboard")]
    assert 0 < ch[0]["tick"] <= ch[1]["tick"] < spec.steps
    assert [c["alters_theorem"] for c in ch] == [False, False]  # the firmware's law is the same
    assert res.equal_to_reference is True
    assert not np.array_equal(reference_for(spec), res.q)


def test_paper_global_rigid_converges() -> None:
    """The paper's Example 2 on rigid quadrotors (iris inertia and torque, PX4's default rate
    gains, 400 Hz rate loop) at the fleet's 100 Hz: the disagreement falls within the fleet's
    tolerance (20 g dt = 0.2 rad) in 1.94 s, inside Theorem 1's bound for the kinematic plant,
    and stays in a band of 0.011 rad over the last second (the kinematic plant's implicit step
    reaches 1e-8 rad: the rate loop's lag keeps the sign agents chattering)."""
    sc = build_scenario("paper-global-rigid")
    proto = sc.protocol.with_discretisation(Discretisation("implicit"))
    spec = spec_from_scenario(sc, dt=0.01, protocol=proto, ports=PortPlan.free(sc.graph.n))
    m = spec.rigid()
    assert m is not None and (m.preset, m.substeps) == ("quadrotor", 4)
    x = so3.quat_log(reference_for(spec), libm=True)
    d = np.array([max_pairwise_disagreement(xk) for xk in x])
    t = np.arange(len(d)) * spec.dt
    tol = 20.0 * spec.dt * 1.0
    T = float(t[np.flatnonzero(d > tol)[-1] + 1])
    bound = assess(sc.graph, sc.protocol, sc.x0).bound
    assert bound is not None and 1.5 < T <= bound, (T, bound)
    assert float(np.max(d[-100:])) < 0.015 and float(d[-1]) < 0.005, (d[-100:].max(), d[-1])

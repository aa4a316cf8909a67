"""Each named scenario reproduces what the paper states (in discrete time, dt = 1 ms)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fta_hil.core.metrics import convergence_time
from fta_hil.core.protocols import Protocol
from fta_hil.core.scenarios import SCENARIOS, build_scenario
from fta_hil.errors import ConfigError
from fta_hil.sim.engine import SimConfig, simulate
from fta_hil.sim.run import RunOutcome, run_scenario


def _run(name: str, **kw: float) -> RunOutcome:
    sc = build_scenario(name, **kw)  # type: ignore[arg-type]
    return run_scenario(sc, SimConfig(dt=sc.dt, duration=sc.duration))


def test_paper_global_converges_in_finite_time_within_the_bound() -> None:
    run = _run("paper-global")
    v = run.verdict
    assert v.theorem1 and v.finite_time and "Theorem 1 (i)" in v.summary
    assert v.bound == pytest.approx(11.1, abs=0.05)  # README states 11.1 s
    T = run.result.convergence_time
    assert T is not None and 1.9 < T < 2.2 <= v.bound  # README states about 2.0 s
    # in discrete time the sign law chatters at ~ g * dt around consensus
    assert 0.5e-3 < run.result.final_disagreement < 3e-3
    # V decreases at least at the guaranteed rate until T
    assert v.c1 is not None and v.kappa is not None and v.gain is not None
    slope = v.kappa * v.gain * v.c1 * math.sqrt(v.lambda2)
    t, V = run.result.t, run.result.V
    before = t <= T
    assert np.all(V[before] <= v.V0 - slope * t[before] + 1e-9)


def test_paper_modified_only_decays_exponentially() -> None:
    run = _run("paper-modified")
    v = run.verdict
    assert not v.theorem1 and v.lemma1 and v.asymptotic and not v.finite_time
    r = run.result
    assert r.x is not None
    # the paper's solution: x2 stays 0, x1 = -x3 = x1(0) e^{-t}
    assert float(np.max(np.abs(r.x[:, 1]))) == 0.0
    rate = run.summary["decay_rate_fit"]
    assert rate == pytest.approx(-math.log(1 - 1e-3) / 1e-3, rel=1e-6)  # README: 1.0005
    expected = r.disagreement[0] * (1 - 1e-3) ** (r.t / 1e-3)
    np.testing.assert_allclose(r.disagreement, expected, rtol=1e-9)


def test_paper_modified_exact_sign_leaves_the_special_solution_but_not_the_decay() -> None:
    # With an exact sign (zero_tol = 0) the rounding of x1 + x3 (~1e-17) is amplified to g*dt:
    # agent 2 leaves x2 = 0 and chatters at ~g*dt, yet the disagreement still decays like e^-t
    # down to that chattering floor: the Lipschitz pair sets the pace, not the sign agent.
    sc = build_scenario("paper-modified")
    exact = Protocol.protocol1(3, lipschitz_agents=[0, 2], zero_tol=0.0)
    r = simulate(sc.graph, exact, sc.x0, SimConfig(dt=1e-3, duration=12.0))
    assert r.x is not None
    x2 = float(np.max(np.abs(r.x[:, 1])))
    assert 1e-4 < x2 < 3e-3
    from fta_hil.core.metrics import fit_decay_rate

    rate = fit_decay_rate(r.t, r.disagreement, 1e-2, 1.0)
    assert rate == pytest.approx(1.0, abs=0.02)
    assert 2e-4 < r.final_disagreement < 1e-3


def test_paper_sliding_leaves_the_pi_ball() -> None:
    run = _run("paper-sliding")
    v = run.verdict
    assert not v.lemma1 and not v.theorem1 and "sliding" in v.summary
    r = run.result
    assert r.left_ball is not None
    T = convergence_time(r.t, r.disagreement, 0.05)
    assert T is not None and T < 2.0  # consensus first ...
    assert 3.5 < r.left_ball["t"] < 5.0  # ... then the consensus point slides out to pi
    k = np.searchsorted(r.t, 2.5)
    speed = (np.linalg.norm(r.mean[-1]) - np.linalg.norm(r.mean[k])) / (r.t[-1] - r.t[k])
    assert 0.8 < speed < 1.0 + 1e-9  # at most the sign gain, 1 rad/s


def test_all_sign_with_sign0_zero_barely_drifts_in_discrete_time() -> None:
    sc = build_scenario("paper-sliding")
    p = Protocol.protocol1(3)  # the paper's sign(0) = 0, no selection
    r = simulate(sc.graph, p, sc.x0, SimConfig(dt=1e-3, duration=10.0))
    assert r.left_ball is None
    T = r.convergence_time
    assert T is not None and T < 2.0
    k = np.searchsorted(r.t, T + 0.5)
    drift = float(np.linalg.norm(r.mean[-1] - r.mean[k]))
    assert drift < 2e-3  # over ~7.5 s: orders of magnitude below the sliding speed of 1 rad/s


def test_protocol2_local_converges_in_finite_time_and_chatters_in_proportion_to_dt() -> None:
    run = _run("protocol2-local")
    v = run.verdict
    assert v.theorem2 and v.finite_time and v.bound is None
    assert sum(float(np.dot(x, x)) for x in run.scenario.x0) == pytest.approx(0.8 * math.pi**2)
    T = run.result.convergence_time
    assert T is not None and T < 2.0
    coarse = _run("protocol2-local", dt=4e-3)
    ratio = coarse.result.final_disagreement / run.result.final_disagreement
    assert 2.0 < ratio < 8.0  # ~ proportional to dt (4x)


def test_random_scenario_is_seeded_and_within_bound() -> None:
    a = build_scenario("random", seed=4)
    b = build_scenario("random", seed=4)
    c = build_scenario("random", seed=5)
    np.testing.assert_array_equal(a.x0, b.x0)
    assert not np.array_equal(a.x0, c.x0)
    assert float(np.max(np.linalg.norm(a.x0, axis=1))) < 0.9 * math.pi
    run = run_scenario(a, SimConfig(dt=1e-3, duration=a.duration))
    assert run.verdict.theorem1 and run.verdict.bound is not None
    T = run.result.convergence_time
    assert T is not None and T <= run.verdict.bound


def test_every_scenario_is_listed_and_unknown_names_are_refused() -> None:
    assert set(SCENARIOS) == {
        "paper-sliding", "paper-global", "paper-global-rigid", "paper-modified", "protocol2-local",
        "random", "paper-global-noisy",  # the fleet's (tests/fta_hil/fleet/test_sensor.py)
    }
    with pytest.raises(ConfigError, match=r"scenario = 'paper'.*paper-global"):
        build_scenario("paper")
    with pytest.raises(ConfigError, match="dt = 0"):
        build_scenario("paper-global", dt=0)

"""The vectorised simulator: exact SO(3) zero-order hold, integrator agreement, metrics, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.distance import pdist
from scipy.spatial.transform import Rotation

from fta_hil.core import so3
from fta_hil.core.graphs import Graph
from fta_hil.core.metrics import (
    convergence_time,
    fit_decay_rate,
    lyapunov_v,
    max_pairwise_disagreement,
)
from fta_hil.core.protocols import Protocol, compute_rates
from fta_hil.core.scenarios import random_rotvecs
from fta_hil.errors import AttitudeDomainError, ConfigError
from fta_hil.sim.engine import SimConfig, simulate


def _x0(n: int, seed: int, angle: float = 2.5) -> np.ndarray:
    return random_rotvecs(n, angle, np.random.default_rng(seed))


def test_one_step_is_exact_zero_order_hold_on_so3() -> None:
    g = Graph.random_connected(6, p=0.4, seed=1)
    p = Protocol.protocol1(6, lipschitz_agents=[2], gain=0.7, lipschitz_gain=1.3)
    x0 = _x0(6, 2)
    h = 0.01
    r = simulate(g, p, x0, SimConfig(dt=h, duration=3 * h, record_every=1))
    assert r.x is not None and r.omega is not None
    for k in range(3):
        omega = compute_rates(p, g, r.x[k])
        np.testing.assert_allclose(r.omega[k], omega, atol=1e-15)
        # independent step with scipy: R_{k+1} = R_k exp(h omega)
        R_next = Rotation.from_rotvec(r.x[k]) * Rotation.from_rotvec(h * omega)
        np.testing.assert_allclose(r.x[k + 1], R_next.as_rotvec(), atol=1e-13)


def test_exact_and_xdot_integrators_agree_for_lipschitz_laws() -> None:
    # With Lipschitz laws the closed loop is smooth; the held omega is the same in both, and RK4
    # on dx/dt = L_x omega differs from the exact step by O(h^5) per step.
    g = Graph.line(4)
    p = Protocol.protocol1(4, lipschitz_agents=[0, 1, 2, 3], lipschitz_gain=1.0)
    x0 = _x0(4, 5, angle=2.8)
    cfg = dict(dt=1e-2, duration=2.0, record_every=1)
    a = simulate(g, p, x0, SimConfig(**cfg, integrator="so3"))  # type: ignore[arg-type]
    b = simulate(g, p, x0, SimConfig(**cfg, integrator="xdot"))  # type: ignore[arg-type]
    assert a.x is not None and b.x is not None
    err = float(np.max(np.abs(a.x - b.x)))
    assert err < 1e-8
    # halving the step shrinks the gap by ~2^4 (RK4 global order)
    c = simulate(g, p, x0, SimConfig(dt=5e-3, duration=2.0, integrator="so3", record_every=2))
    d = simulate(g, p, x0, SimConfig(dt=5e-3, duration=2.0, integrator="xdot", record_every=2))
    assert c.x is not None and d.x is not None
    err2 = float(np.max(np.abs(c.x - d.x)))
    assert 8.0 < err / err2 < 32.0


def test_sign_law_integrators_agree_before_chattering() -> None:
    g = Graph.line(3)
    p = Protocol.protocol1(3, lipschitz_agents=[0])
    x0 = np.array([[1.0, -0.5, 0.8], [-0.9, 1.2, 0.3], [0.2, 0.4, -1.9]])
    a = simulate(g, p, x0, SimConfig(dt=1e-3, duration=0.5, integrator="so3"))
    b = simulate(g, p, x0, SimConfig(dt=1e-3, duration=0.5, integrator="xdot"))
    assert a.x is not None and b.x is not None
    assert float(np.max(np.abs(a.x - b.x))) < 1e-10


def test_metrics_match_independent_formulas() -> None:
    rng = np.random.default_rng(7)
    x = rng.normal(size=(120, 3))
    assert max_pairwise_disagreement(x) == pytest.approx(pdist(x).max(), rel=1e-14)
    big = rng.normal(size=(6000, 3))  # hull path
    assert max_pairwise_disagreement(big) == pytest.approx(pdist(big).max(), rel=1e-14)
    flat = big.copy()
    flat[:, 2] = 0.25  # degenerate hull
    assert max_pairwise_disagreement(flat) == pytest.approx(pdist(flat).max(), rel=1e-14)
    assert max_pairwise_disagreement(np.ones((5000, 3))) == 0.0
    g = Graph.random_connected(10, p=0.3, seed=2)
    xs = rng.normal(size=(10, 3))
    Lhat = np.kron(g.laplacian_dense(), np.eye(3))
    assert lyapunov_v(g, xs) == pytest.approx(math.sqrt(xs.reshape(-1) @ Lhat @ xs.reshape(-1)))


def test_convergence_time_is_first_entry_that_stays() -> None:
    t = np.arange(8.0)
    d = np.array([5.0, 0.5, 2.0, 0.5, 0.4, 0.3, 0.2, 0.1])
    assert convergence_time(t, d, 1.0) == 3.0
    assert convergence_time(t, d, 10.0) == 0.0
    assert convergence_time(t, np.append(d[:-1], 3.0), 1.0) is None
    y = 2.0 * np.exp(-0.7 * np.linspace(0, 10, 200))
    assert fit_decay_rate(np.linspace(0, 10, 200), y, 1e-9, 3.0) == pytest.approx(0.7, rel=1e-9)


def test_settle_stops_early_and_keeps_the_time() -> None:
    g = Graph.line(3)
    p = Protocol.protocol1(3, lipschitz_agents=[0])
    x0 = np.array([[1.0, -0.5, 0.8], [-0.9, 1.2, 0.3], [0.2, 0.4, -1.9]])
    full = simulate(g, p, x0, SimConfig(dt=1e-3, duration=8.0, record_every=1))
    early = simulate(g, p, x0, SimConfig(dt=1e-3, duration=8.0, record_every=1, settle=0.5))
    assert early.convergence_time == full.convergence_time
    assert full.convergence_time is not None
    assert early.t[-1] == pytest.approx(full.convergence_time + 0.5, abs=1.5e-3)
    assert full.t[-1] == pytest.approx(8.0)


@pytest.mark.parametrize(
    ("x0", "exc", "needle"),
    [
        (np.array([[0.1, 0, 0], [np.nan, 0, 0], [0, 0, 0.1]]), ConfigError, "x0[1]"),
        (np.array([[0.1, 0, 0], [0, math.pi, 0], [0, 0, 0.1]]), AttitudeDomainError, "x0[1]"),
        (np.array([[0.1, 0, 0], [0, 3.5, 0], [0, 0, 0.1]]), AttitudeDomainError, "[0, 3.14159"),
        (np.zeros((2, 3)), ConfigError, "shape (3, 3)"),
        (np.zeros((3, 2)), ConfigError, "shape (..., 3)"),
    ],
)
def test_bad_initial_states_are_refused_with_field_and_range(
    x0: np.ndarray, exc: type[Exception], needle: str
) -> None:
    g = Graph.line(3)
    p = Protocol.protocol1(3, lipschitz_agents=[0])
    with pytest.raises(exc) as e:
        simulate(g, p, x0, SimConfig())
    assert needle in str(e.value)


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"dt": 0.0}, "dt = 0.0"),
        ({"dt": -1e-3}, "dt = -0.001"),
        ({"dt": float("nan")}, "dt = nan"),
        ({"duration": float("inf")}, "duration = inf"),
        ({"dt": 2.0, "duration": 1.0}, "<= duration"),
        ({"integrator": "euler"}, "so3 | xdot"),
        ({"tol": -1.0}, "tol"),
    ],
)
def test_bad_discretisation_is_refused(kwargs: dict[str, object], needle: str) -> None:
    with pytest.raises(ConfigError) as e:
        SimConfig(**kwargs)  # type: ignore[arg-type]
    assert needle in str(e.value)


def test_protocol_size_must_match_graph() -> None:
    with pytest.raises(ConfigError, match="protocol agents"):
        simulate(Graph.ring(4), Protocol.protocol1(3), np.zeros((4, 3)), SimConfig())


def test_ball_exit_is_reported_and_the_state_kept_inside() -> None:
    # Two agents at exact consensus with the radial selection of sign(0): both drift outwards at
    # exactly g (L_x x = x), so they reach angle pi at t = (pi - |x|)/g.
    g = Graph.line(3)
    xbar = np.array([0.6, 0.8, 0.0])  # |xbar| = 1
    x0 = np.tile(xbar, (3, 1))
    p = Protocol.protocol1(3, gain=2.0, sign_zero="radial", zero_tol=0.0)
    r = simulate(g, p, x0, SimConfig(dt=1e-3, duration=5.0, record_every=1))
    assert r.left_ball is not None
    assert r.left_ball["t"] == pytest.approx((math.pi - 1.0) / 2.0, abs=2e-3)
    assert float(np.max(np.linalg.norm(r.final_x, axis=1))) < math.pi
    assert float(np.max(r.disagreement)) == 0.0  # identical agents stay identical


def test_large_fleet_runs_without_state_recording() -> None:
    n = 100_000
    g = Graph.ring(n)
    p = Protocol.protocol1(n, lipschitz_agents=[0])
    x0 = _x0(n, 11, angle=1.0)
    r = simulate(g, p, x0, SimConfig(dt=1e-3, duration=3e-3, record_states=False))
    assert r.x is None and r.steps == 3
    assert r.final_x.shape == (n, 3)
    # every sign agent moved by exactly g*dt per step in rotation angle terms at most
    moved = np.linalg.norm(r.final_x - x0, axis=1)
    assert float(np.max(moved[1:])) <= 3 * 1e-3 * (1 + 1e-6) / so3.c1_coefficient(1.0)

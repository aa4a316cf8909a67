"""``fta-hil bench sim`` in its quick form, and the pure-Python loop it compares against."""

from __future__ import annotations

import math

import numpy as np

from fta_hil.bench.sim import PythonLoopFleet, closed_loop_rhs, run_bench_sim
from fta_hil.core import so3
from fta_hil.core.graphs import Graph
from fta_hil.core.protocols import AgentLaw, Protocol, compute_rates
from fta_hil.sim.engine import NumpyEngine
from fta_hil.sim.kernels import NumbaEngine

KEYS = (
    "python_loop_s_per_step", "numba_s_per_step", "numba_1thread_s_per_step",
    "numba_exact_s_per_step", "python_loop_ratio", "python_loop_ratio_1thread",
    "python_loop_ratio_exact", "ivp_smooth_err", "ivp_smooth_ours_s", "ivp_smooth_rk45_s",
    "ivp_ratio_smooth", "ivp_sign_err", "ivp_sign_ours_s", "ivp_sign_rk45_s",
    "ivp_sign_ref_self_err", "ivp_ratio", "throughput_agent_steps_per_s",
    "copy_floor_agent_steps_per_s", "throughput_over_copy", "big_n", "big_state_bytes",
    "big_total_bytes", "big_agent_steps_per_s", "big_copy_floor_agent_steps_per_s", "threads",
)


def test_quick_bench_reports_every_figure() -> None:
    lines: list[str] = []
    figures = run_bench_sim(quick=True, out=lines.append)
    assert set(KEYS) <= set(figures)
    for key in KEYS:
        v = figures[key]
        assert isinstance(v, float) and math.isfinite(v) and v > 0, (key, v)
    # the Python loop and the engine computed the same states (asserted inside the bench too)
    assert figures["python_loop_max_diff"] <= 1e-12
    assert figures["big_state_bytes"] == 112 * figures["big_n"]
    assert any(line.startswith("3. throughput") for line in lines)
    assert lines[-2].startswith("targets: not assessed")


def test_python_loop_is_the_exact_engine_bit_for_bit() -> None:
    n = 12
    rng = np.random.default_rng(4)
    base = Graph.random_connected(n, p=0.3, seed=1)
    g = Graph.from_edges(n, base.edges, rng.uniform(0.5, 2.0, base.m))
    laws = tuple(
        AgentLaw("saturated", 2.0, 0.3) if i % 4 == 0 else AgentLaw("sign", 0.8) for i in range(n)
    )
    pr = Protocol(1, laws=laws)
    x0 = rng.uniform(-1.0, 1.0, (n, 3))
    q0 = so3.quat_exp(x0, libm=True)
    fleet = PythonLoopFleet(g, pr, q0)
    eng = NumbaEngine(g, pr, q0, exact=True)
    ref = NumpyEngine(g, pr, q0, "so3")
    ref.start(1e-2)
    for _ in range(300):  # through chattering: only bit equality survives it
        assert fleet.step(1e-2)
    assert eng.advance(1e-2, 300) is None and ref.advance(1e-2, 300) is None
    assert np.array_equal(fleet.x, eng.x)
    assert np.array_equal(fleet.x, ref.x)


def test_python_loop_stops_at_a_ball_exit_without_updating() -> None:
    h = 0.01
    z = np.array([0.0, 0.0, 1.0])
    x0 = np.array([3.0, 2.99, 3.0])[:, None] * z
    laws = (AgentLaw("sign", 0.01), AgentLaw("linear", 1.05 / h), AgentLaw("sign", 0.01))
    fleet = PythonLoopFleet(Graph.line(3), Protocol(1, laws=laws), so3.quat_exp(x0, libm=True))
    steps = 0
    while fleet.step(h):
        steps += 1
        assert steps < 100
    before = fleet.x
    assert not fleet.step(h)
    assert np.array_equal(fleet.x, before)
    assert float(np.max(np.linalg.norm(before, axis=1))) < math.pi


def test_closed_loop_rhs_is_l_x_omega() -> None:
    n = 9
    rng = np.random.default_rng(5)
    g = Graph.ring(n)
    pr = Protocol.protocol1(n, lipschitz_agents=[0, 4], lipschitz_gain=1.7, gain=0.6)
    x = rng.uniform(-1.5, 1.5, (n, 3))
    x[3] = 1e-4 * x[3]  # the series branch of b(|x|)
    want = np.einsum("nij,nj->ni", so3.inv_right_jacobian(x), compute_rates(pr, g, x))
    got = closed_loop_rhs(g, pr)(0.0, x.reshape(-1)).reshape(n, 3)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-13)

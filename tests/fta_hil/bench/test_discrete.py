"""Discrete-time behaviour of the sign law: chattering, the remedies and the quantisers."""

from __future__ import annotations

import numpy as np
import pytest

from fta_hil.bench.discrete import discretisation_table, example2_states, quantiser_table

#: The tests of the module's table run on one worker of the parallel run: it is computed once.
on_the_table = pytest.mark.xdist_group("discrete-table")


@pytest.fixture(scope="module")
def table() -> dict[tuple[float, str, str], object]:
    """The rows of ``fta-hil bench discrete --quick``, its runs at h = 1 ms shortened from 8 s to
    4 s of simulated time (half this module's cost): every figure asserted on them has settled
    by 3 s (T(1e-9) <= 2.5 s; the residual is the last second's), and they equal the 8 s run's
    to the digits ``bench discrete`` prints. The boundary layer at h = 10 ms needs the 8 s
    (T(1e-9) = 6.04 s)."""
    rows = [*discretisation_table(periods=(1e-2,), consensus=(None, 2.9)),
            *discretisation_table(periods=(1e-3,), consensus=(None, 2.9), duration=4.0)]
    return {(r.h, "ex2" if r.consensus < 1 else "2.9", r.kind): r for r in rows}


@on_the_table
@pytest.mark.parametrize("h", [1e-2, 1e-3])
@pytest.mark.parametrize("where", ["ex2", "2.9"])
def test_implicit_step_reaches_rounding_within_60_steps_of_the_band(
    table: dict, h: float, where: str  # type: ignore[type-arg]
) -> None:
    r = table[(h, where, "implicit")]
    assert r.residual <= 1e-12
    assert r.t_10gh is not None and r.t_1e9 is not None
    assert r.t_1e9 <= r.t_10gh + 60 * h
    assert r.meets_target


@on_the_table
@pytest.mark.parametrize("h", [1e-2, 1e-3])
def test_plain_sign_chatters_at_about_g_h_and_more_at_large_attitudes(table: dict, h: float) -> None:  # type: ignore[type-arg]
    small = table[(h, "ex2", "plain")]
    large = table[(h, "2.9", "plain")]
    assert 0.8 * h < small.residual < 1.5 * h  # ~1 g h near a small consensus attitude
    assert large.residual > 5 * h  # the skew part of L_x makes agents circle the target
    assert small.t_1e9 is None and large.t_1e9 is None


@on_the_table
def test_boundary_layer_is_slow_and_fails_at_large_attitudes(table: dict) -> None:  # type: ignore[type-arg]
    bl = table[(1e-2, "ex2", "boundary")]
    imp = table[(1e-2, "ex2", "implicit")]
    assert bl.t_1e9 is not None and imp.t_1e9 is not None
    assert bl.t_1e9 > imp.t_1e9 + 2.0  # exponential tail with time constant ~ width/g
    assert table[(1e-3, "2.9", "boundary")].t_1e9 is None


def test_example2_states_are_near_the_requested_attitude() -> None:
    x = example2_states(2.9)
    assert np.all(np.abs(np.linalg.norm(x.mean(axis=0)) - 2.9) < 0.25)
    assert np.all(np.linalg.norm(x, axis=1) < np.pi)


def test_quantiser_floors() -> None:
    # h = 5 ms, 4 s simulated (a quarter of the steps at 1 ms): the floors scale with h and are
    # reached by ~2 s, and the residual is the last second's. Measured: int16 0.82 and
    # levels(7) 2.40 of (resolution * h); at 1 ms, 3.5 s: the same within the bounds below
    h = 5e-3
    rows = {(r.quantiser, r.kind): r for r in quantiser_table(h=h, levels=(7,), duration=4.0)}
    assert rows[("none", "implicit")].residual < 1e-12
    assert rows[("float32", "implicit")].residual < 1e-12  # relative rounding: no floor
    q = rows[("int16", "implicit")]
    assert 0.3 < q.residual / (q.resolution * h) < 3.0  # ~ one count held for one period
    lv = rows[("levels(7)", "implicit")]
    assert 1.0 < lv.residual / (lv.resolution * h) < 4.0
    # the plain sign's own chattering (~g h) dominates every quantiser finer than it
    assert rows[("int16", "plain")].residual == pytest.approx(rows[("none", "plain")].residual, rel=1e-3)

"""Tests of fta_hil.core.so3: the SO(3) maps, L_x (the paper's kinematics matrix) and input checks.

Independent references: scipy.spatial.transform.Rotation for exp/log/quaternions, the paper's
sinc formula for L_x, finite differences of the group kinematics, and an exact Bernoulli series
for the small-angle coefficients.
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose
from scipy.spatial.transform import Rotation

from fta_hil.core import so3
from fta_hil.errors import AttitudeDomainError, ConfigError

PI = math.pi
EPS = np.finfo(float).eps

# Angles in [0, pi) that stress every branch: exactly 0, far below / around / above the series
# switch (1e-2), moderate, and right up against pi.
EDGE_ANGLES = [
    0.0,
    1e-300,
    1e-12,
    1e-8,
    1e-3,
    0.0099999,
    0.01,
    0.0100001,
    0.5,
    1.0,
    2.0,
    3.0,
    PI - 1e-3,
    PI - 1e-6,
    PI - 1e-9,
]


def unit(rng: np.random.Generator, size: int | tuple[int, ...] = ()) -> np.ndarray:
    shape = (size,) if isinstance(size, int) else size
    v = rng.normal(size=(*shape, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def rotvecs(rng: np.random.Generator, n: int, max_angle: float = PI - 1e-6) -> np.ndarray:
    """n random rotation vectors with angles uniform in [0, max_angle)."""
    return unit(rng, n) * rng.uniform(0.0, max_angle, size=(n, 1))


def sinc(a: float) -> float:
    """sin(a)/a, sinc(0) = 1: the paper's unnormalised sinc (np.sinc is sin(pi x)/(pi x))."""
    return 1.0 if a == 0.0 else math.sin(a) / a


def hat_ref(v: np.ndarray) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def lx_paper(x: np.ndarray) -> np.ndarray:
    """The paper's L_x written out: I + hat(x)/2 + (1 - sinc(t)/sinc(t/2)^2) (hat(x)/t)^2."""
    t = float(np.linalg.norm(x))
    K = hat_ref(x)
    if t == 0.0:
        return np.eye(3)
    c = sinc(t) / sinc(t / 2) ** 2
    return np.eye(3) + K / 2 + (1.0 - c) * (K / t) @ (K / t)


# Bernoulli numbers B_2 .. B_12; (t/2) cot(t/2) = sum_k (-1)^k B_{2k} t^{2k} / (2k)!.
_BERNOULLI = [
    Fraction(1, 6),
    Fraction(-1, 30),
    Fraction(1, 42),
    Fraction(-1, 30),
    Fraction(5, 66),
    Fraction(-691, 2730),
]


def lx_quadratic_ref(t: float) -> float:
    """(1 - (t/2)cot(t/2)) / t^2 from the exact Bernoulli series (no cancellation at small t)."""
    tt = Fraction(t) ** 2
    total = Fraction(0)
    for k, b in enumerate(_BERNOULLI, start=1):
        total += (-1) ** (k + 1) * b * tt ** (k - 1) / math.factorial(2 * k)
    return float(total)


def scipy_quat_wxyz(r: Rotation) -> np.ndarray:
    xyzw = r.as_quat()
    return np.concatenate([xyzw[..., 3:], xyzw[..., :3]], -1)


def same_quat(q: np.ndarray, p: np.ndarray, atol: float) -> None:
    """q and p are the same rotation: equal up to an overall sign."""
    q = np.asarray(q)
    p = np.asarray(p)
    s = np.sign(np.sum(q * p, axis=-1, keepdims=True))
    assert_allclose(q, s * p, rtol=0, atol=atol)


# --------------------------------------------------------------------------- hat / vee


def test_hat_known_matrix_and_cross_product() -> None:
    v = np.array([1.0, 2.0, 3.0])
    assert_allclose(so3.hat(v), [[0, -3, 2], [3, 0, -1], [-2, 1, 0]], rtol=0, atol=0)
    rng = np.random.default_rng(11)
    V = rng.normal(size=(200, 3))
    U = rng.normal(size=(200, 3))
    H = so3.hat(V)
    assert H.shape == (200, 3, 3)
    assert_allclose(np.einsum("nij,nj->ni", H, U), np.cross(V, U), rtol=0, atol=1e-14)
    assert_allclose(H, -np.swapaxes(H, -1, -2), rtol=0, atol=0)


def test_vee_inverts_hat_and_takes_skew_part() -> None:
    rng = np.random.default_rng(12)
    V = rng.normal(size=(100, 3))
    assert_allclose(so3.vee(so3.hat(V)), V, rtol=0, atol=0)
    # vee of a general matrix is vee of its skew part: the symmetric part is ignored
    S = rng.normal(size=(100, 3, 3))
    S = S + np.swapaxes(S, -1, -2)
    assert_allclose(so3.vee(so3.hat(V) + S), V, rtol=0, atol=1e-14)


@settings(derandomize=True, max_examples=200, deadline=None)
@given(
    st.lists(
        st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False),
        min_size=6,
        max_size=6,
    )
)
def test_hat_vee_property(vals: list[float]) -> None:
    v = np.array(vals[:3])
    u = np.array(vals[3:])
    assert_allclose(so3.vee(so3.hat(v)), v, rtol=0, atol=0)
    scale = max(1.0, float(np.abs(v).max() * np.abs(u).max()))
    assert_allclose(so3.hat(v) @ u, np.cross(v, u), rtol=0, atol=4 * EPS * scale)


# --------------------------------------------------------------------------- exp / log


@pytest.mark.parametrize("theta", EDGE_ANGLES)
def test_exp_log_round_trip_at_edge_angles(theta: float) -> None:
    rng = np.random.default_rng(21)
    axes = unit(rng, 20)
    v = theta * axes
    R = so3.exp_so3(v)
    # R is a rotation
    assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-15)
    assert_allclose(np.linalg.det(R), 1.0, rtol=0, atol=3e-15)
    # log(exp v) = v, absolute error at rounding level even next to pi
    w = so3.log_so3(R)
    assert_allclose(w, v, rtol=0, atol=2e-15)
    # exp(log R) = R
    assert_allclose(so3.exp_so3(w), R, rtol=0, atol=2e-15)
    # tiny angles keep their relative accuracy (no loss of digits at the identity)
    if 0.0 < theta < 1e-2:
        assert_allclose(w, v, rtol=1e-14, atol=0)
        if theta > 1e-150:  # angle_of squares its input: it underflows below ~1e-154
            assert_allclose(so3.angle_of(w), theta, rtol=1e-14)


def test_exp_of_zero_is_identity_exactly() -> None:
    assert np.array_equal(so3.exp_so3(np.zeros(3)), np.eye(3))
    assert np.array_equal(so3.log_so3(np.eye(3)), np.zeros(3))
    assert np.array_equal(so3.quat_exp(np.zeros(3)), [1.0, 0.0, 0.0, 0.0])
    assert np.array_equal(so3.quat_log([1.0, 0.0, 0.0, 0.0]), np.zeros(3))


def test_exp_known_rotation_direction() -> None:
    # +90 deg about z maps e_x to e_y (anticlockwise, body -> world convention)
    R = so3.exp_so3([0.0, 0.0, PI / 2])
    assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=2e-16)
    assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=2e-16)


def test_exp_log_random_against_scipy() -> None:
    rng = np.random.default_rng(22)
    v = rotvecs(rng, 500)
    R = so3.exp_so3(v)
    assert_allclose(R, Rotation.from_rotvec(v).as_matrix(), rtol=0, atol=1e-15)
    assert_allclose(so3.log_so3(R), Rotation.from_matrix(R).as_rotvec(), rtol=0, atol=1e-14)
    assert_allclose(so3.log_so3(R), v, rtol=0, atol=2e-15)


def test_log_of_random_scipy_rotations_is_principal() -> None:
    R = Rotation.random(400, random_state=23).as_matrix()
    w = so3.log_so3(R)
    assert np.all(so3.angle_of(w) < PI)
    assert_allclose(so3.exp_so3(w), R, rtol=0, atol=2e-15)
    assert_allclose(w, Rotation.from_matrix(R).as_rotvec(), rtol=0, atol=1e-14)


@settings(derandomize=True, max_examples=300, deadline=None)
@given(
    st.floats(min_value=0.0, max_value=PI - 1e-9),
    st.lists(st.floats(min_value=-1.0, max_value=1.0), min_size=3, max_size=3),
)
def test_log_exp_property(theta: float, axis: list[float]) -> None:
    a = np.array(axis)
    n = np.linalg.norm(a)
    if n < 1e-3:
        a, n = np.array([0.0, 0.0, 1.0]), 1.0
    v = theta * a / n
    assert_allclose(so3.log_so3(so3.exp_so3(v)), v, rtol=0, atol=2e-15)
    assert_allclose(so3.quat_log(so3.quat_exp(v)), v, rtol=0, atol=2e-15)


# --------------------------------------------------------------------------- quaternions


def test_quat_exp_and_rotmat_against_scipy() -> None:
    rng = np.random.default_rng(31)
    v = rotvecs(rng, 300)
    q = so3.quat_exp(v)
    assert_allclose(np.linalg.norm(q, axis=-1), 1.0, rtol=0, atol=4e-16)
    assert np.all(q[:, 0] >= 0.0)  # angles below pi: w = cos(theta/2) > 0
    r = Rotation.from_rotvec(v)
    same_quat(q, scipy_quat_wxyz(r), atol=1e-15)
    assert_allclose(so3.quat_to_rotmat(q), r.as_matrix(), rtol=0, atol=1e-15)
    assert_allclose(so3.quat_to_rotmat(q), so3.exp_so3(v), rtol=0, atol=1e-15)
    # scipy's scalar-last order, reordered by hand, gives our matrix
    xyzw = np.concatenate([q[:, 1:], q[:, :1]], -1)
    assert_allclose(Rotation.from_quat(xyzw).as_matrix(), so3.quat_to_rotmat(q), atol=1e-15)
    assert_allclose(so3.quat_log(q), v, rtol=0, atol=2e-15)


def test_quat_known_values() -> None:
    # 90 deg about x: (cos 45, sin 45, 0, 0)
    q = so3.quat_exp([PI / 2, 0.0, 0.0])
    s = math.sqrt(0.5)
    assert_allclose(q, [s, s, 0.0, 0.0], atol=1e-16)
    # scalar first: the identity is (1, 0, 0, 0), not (0, 0, 0, 1)
    assert_allclose(so3.quat_to_rotmat([1.0, 0, 0, 0]), np.eye(3), atol=0)
    assert_allclose(so3.quat_to_rotmat([0.0, 0, 0, 1]), np.diag([-1.0, -1.0, 1.0]), atol=1e-16)


def test_rotmat_to_quat_all_shepperd_branches() -> None:
    # Near-pi rotations about each axis force each of the four branches (w, x, y or z largest)
    rng = np.random.default_rng(32)
    vs = [rotvecs(rng, 50, max_angle=1.0)]
    for k in range(3):
        axis = np.zeros(3)
        axis[k] = 1.0
        a = axis + 0.1 * rng.normal(size=(50, 3))
        a /= np.linalg.norm(a, axis=-1, keepdims=True)
        vs.append(a * rng.uniform(PI - 0.5, PI - 1e-9, size=(50, 1)))
    v = np.concatenate(vs)
    R = so3.exp_so3(v)
    q = so3.rotmat_to_quat(R)
    assert np.all(q[:, 0] >= 0.0)
    assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=4e-16)
    same_quat(q, so3.quat_exp(v), atol=2e-15)
    same_quat(q, scipy_quat_wxyz(Rotation.from_matrix(R)), atol=2e-15)
    assert_allclose(so3.quat_to_rotmat(q), R, rtol=0, atol=2e-15)


def test_quat_mul_composes_like_matrix_product() -> None:
    rng = np.random.default_rng(33)
    q = so3.quat_exp(rotvecs(rng, 200))
    p = so3.quat_exp(rotvecs(rng, 200))
    qp = so3.quat_mul(q, p)
    assert_allclose(so3.quat_to_rotmat(qp), so3.quat_to_rotmat(q) @ so3.quat_to_rotmat(p),
                    rtol=0, atol=2e-15)
    rq = Rotation.from_quat(np.concatenate([q[:, 1:], q[:, :1]], -1))
    rp = Rotation.from_quat(np.concatenate([p[:, 1:], p[:, :1]], -1))
    same_quat(qp, scipy_quat_wxyz(rq * rp), atol=2e-15)
    # not commutative: p*q is generally a different rotation
    pq = so3.quat_mul(p, q)
    assert np.max(np.abs(np.abs(np.sum(qp * pq, -1)) - 1.0)) > 1e-3
    # Hamilton basis: i*j = k, j*i = -k
    i, j, k = np.eye(4)[1], np.eye(4)[2], np.eye(4)[3]
    assert_allclose(so3.quat_mul(i, j), k, atol=0)
    assert_allclose(so3.quat_mul(j, i), -k, atol=0)
    assert_allclose(so3.quat_mul(i, i), [-1.0, 0, 0, 0], atol=0)


def test_quat_mul_broadcasts() -> None:
    rng = np.random.default_rng(34)
    q = so3.quat_exp(rotvecs(rng, 5))
    p = so3.quat_exp(rng.normal(size=3))
    out = so3.quat_mul(q, p)
    assert out.shape == (5, 4)
    for n in range(5):
        assert_allclose(out[n], so3.quat_mul(q[n], p), atol=0)


def test_quat_conj_is_inverse() -> None:
    rng = np.random.default_rng(35)
    q = so3.quat_exp(rotvecs(rng, 50))
    qc = so3.quat_conj(q)
    ident = np.broadcast_to([1.0, 0.0, 0.0, 0.0], q.shape)
    assert_allclose(so3.quat_mul(q, qc), ident, atol=4e-16)
    R = so3.quat_to_rotmat(q)
    assert_allclose(so3.quat_to_rotmat(qc), np.swapaxes(R, -1, -2), atol=4e-16)
    assert_allclose(so3.quat_log(qc), -so3.quat_log(q), atol=2e-15)


def test_q_and_minus_q_give_same_log_and_matrix() -> None:
    rng = np.random.default_rng(36)
    v = rotvecs(rng, 100)
    q = so3.quat_exp(v)
    assert_allclose(so3.quat_log(-q), v, rtol=0, atol=2e-15)
    assert_allclose(so3.quat_log(q), so3.quat_log(-q), rtol=0, atol=0)
    assert_allclose(so3.quat_to_rotmat(-q), so3.quat_to_rotmat(q), atol=0)


def test_quat_log_and_rotmat_normalise_non_unit_quaternions() -> None:
    rng = np.random.default_rng(37)
    v = rotvecs(rng, 50)
    q = so3.quat_exp(v)
    scale = rng.uniform(1e-6, 1e6, size=(50, 1))
    assert_allclose(so3.quat_log(scale * q), v, rtol=0, atol=2e-15)
    assert_allclose(so3.quat_to_rotmat(scale * q), so3.exp_so3(v), atol=2e-15)
    assert_allclose(np.linalg.norm(so3.quat_normalize(scale * q), axis=-1), 1.0, atol=4e-16)


def test_quat_log_near_pi_with_negative_w() -> None:
    # A quaternion just past w = 0 on the negative side is a rotation just below pi about -axis
    d = 1e-9
    q = np.array([-math.sin(d / 2), math.cos(d / 2), 0.0, 0.0])
    assert_allclose(so3.quat_log(q), [-(PI - d), 0.0, 0.0], rtol=0, atol=2e-15)


# --------------------------------------------------------------------------- axis-angle


def test_axis_angle_split_and_join() -> None:
    rng = np.random.default_rng(41)
    v = rotvecs(rng, 30)
    axis, angle = so3.rotvec_to_axis_angle(v)
    assert_allclose(np.linalg.norm(axis, axis=-1), 1.0, atol=4e-16)
    assert_allclose(angle, np.linalg.norm(v, axis=-1), atol=0)
    assert_allclose(so3.rotvec_from_axis_angle(3.0 * axis, angle), v, atol=1e-15)
    ax0, an0 = so3.rotvec_to_axis_angle(np.zeros(3))
    assert_allclose(ax0, [1.0, 0.0, 0.0], atol=0)
    assert an0 == 0.0
    with pytest.raises(ConfigError, match="axis"):
        so3.rotvec_from_axis_angle(np.zeros(3), 1.0)
    with pytest.raises(ConfigError, match="axis"):
        so3.rotvec_from_axis_angle([np.nan, 0.0, 0.0], 1.0)


# --------------------------------------------------------------------------- L_x


def test_lx_fixes_x_and_inverts_right_jacobian() -> None:
    rng = np.random.default_rng(51)
    x = np.concatenate([rotvecs(rng, 200), 1e-4 * unit(rng, 5), (PI - 1e-6) * unit(rng, 5)])
    L = so3.inv_right_jacobian(x)
    Jr = so3.right_jacobian(x)
    assert_allclose(np.einsum("nij,nj->ni", L, x), x, rtol=0, atol=4e-15)
    # L_x stays bounded on [0, pi] (it is singular only at 2 pi), so both checks are tight
    assert np.abs(L).max() < 2.0
    assert_allclose(L, np.linalg.inv(Jr), rtol=0, atol=4e-15)
    assert_allclose(L @ Jr, np.broadcast_to(np.eye(3), L.shape), rtol=0, atol=4e-15)


@pytest.mark.parametrize("theta", [1e-8, 1e-3, 0.0099999, 0.0100001, 0.3, 1.0, 2.0, 3.0, PI - 1e-6])
def test_lx_equals_paper_formula(theta: float) -> None:
    rng = np.random.default_rng(52)
    for a in unit(rng, 5):
        x = theta * a
        ref = lx_paper(x)
        # the paper's form loses ~eps/theta^2 relative in its coefficient (1 - c)/theta^2 at small
        # theta, but that term is multiplied by theta^2: matrices agree to rounding.
        assert_allclose(so3.inv_right_jacobian(x), ref, rtol=0, atol=5e-16)


def test_lx_symmetric_part_eigenvalues() -> None:
    rng = np.random.default_rng(53)
    for theta in [1e-6, 0.005, 0.02, 0.5, 1.5, 2.5, 3.1, PI - 1e-6]:
        x = theta * unit(rng)
        L = so3.inv_right_jacobian(x)
        S = 0.5 * (L + L.T)
        ev, evec = np.linalg.eigh(S)
        h = theta / 2
        c = h / math.tan(h)
        assert_allclose(ev, sorted([c, c, 1.0]), rtol=0, atol=1e-14)
        # eigenvalue 1 belongs to the direction of x
        k = int(np.argmin(np.abs(ev - 1.0)))
        if theta > 1e-3:  # c1 is far enough from 1 for the eigenvector to be well defined
            assert abs(abs(evec[:, k] @ x) / theta - 1.0) < 1e-10
        # skew part is hat(x)/2 exactly
        assert_allclose(0.5 * (L - L.T), so3.hat(x) / 2, rtol=0, atol=1e-16)
        assert_allclose(so3.c1_coefficient(theta), c, rtol=1e-15, atol=1e-16)


def test_lx_small_angle_limit_and_continuity_across_series_switch() -> None:
    assert np.array_equal(so3.inv_right_jacobian(np.zeros(3)), np.eye(3))
    assert np.array_equal(so3.right_jacobian(np.zeros(3)), np.eye(3))
    rng = np.random.default_rng(54)
    a = unit(rng)
    K = so3.hat(a)
    for t in [1e-12, 1e-6, 0.0099999, 0.01, 0.0100001, 0.0101]:
        L = so3.inv_right_jacobian(t * a)
        ref = np.eye(3) + 0.5 * t * K + lx_quadratic_ref(t) * t * t * (K @ K)
        assert_allclose(L, ref, rtol=0, atol=1.2e-16)
        # the second-order part alone, relative: series side exact, closed form side loses
        # digits to cancellation in 1 - c1 (~eps / (t^2/12)), harmless after the t^2 factor
        quad = L - np.eye(3) - 0.5 * t * K
        rtol = 1e-15 if t < so3._SMALL else 1e-10
        assert_allclose(quad, ref - np.eye(3) - 0.5 * t * K, rtol=rtol, atol=1e-30)
    # the jump between the two sides of the switch is what the smooth map predicts
    lo, hi = 0.0099999, 0.0100001
    jump = so3.inv_right_jacobian(hi * a) - so3.inv_right_jacobian(lo * a)
    expect = 0.5 * (hi - lo) * K + (lx_quadratic_ref(hi) * hi**2 - lx_quadratic_ref(lo) * lo**2) * (
        K @ K
    )
    assert_allclose(jump, expect, rtol=0, atol=2e-16)
    # and the series coefficients themselves agree with the closed form at the switch
    t = np.array([0.0099999, 0.0100001])
    c = so3.c1_coefficient(t)
    assert_allclose(c, (t / 2) / np.tan(t / 2), rtol=2e-16)


def _taylor(t: float, offset: int, terms: int = 8) -> float:
    """sum_k (-1)^k t^(2k) / (2k + offset)!  in exact arithmetic:
    offset 1: sin(t)/t, 2: (1 - cos t)/t^2, 3: (t - sin t)/t^3."""
    tt = Fraction(t) ** 2
    return float(sum((-1) ** k * tt**k / math.factorial(2 * k + offset) for k in range(terms)))


@pytest.mark.parametrize("t", [1e-6, 1e-4, 1e-3, 0.005, 0.0099999, 0.0100001, 0.02, 0.1])
def test_small_angle_coefficients_against_exact_series(t: float) -> None:
    """Every coefficient, read back from the parts of the matrices that carry it alone, against
    an exact Taylor series: the skew part (order t) and the symmetric off-diagonals (order t^2)."""
    a = np.array([0.48, 0.6, 0.64])  # unit, all off-diagonals of a a^T non-zero
    off = ~np.eye(3, dtype=bool)
    aat = np.outer(a, a)[off]
    A, B, C = _taylor(t, 1), _taylor(t, 2), _taylor(t, 3)
    b = lx_quadratic_ref(t)
    closed = t >= so3._SMALL
    # rounding of entries of size ~t limits the t^2 parts to ~eps/t relative; the closed forms
    # lose a further ~eps/t^2 to cancellation (1 - cos t, t - sin t, 1 - c1)
    rtol2 = 8 * EPS / t + (1e-10 if closed else 1e-14)
    rtol1 = 1e-12 if closed else 4e-16

    def sym_off(M: np.ndarray) -> np.ndarray:
        return (0.5 * (M + M.T))[off]

    R = so3.exp_so3(t * a)
    assert_allclose(so3.vee(R), A * t * a, rtol=4e-16, atol=0)
    assert_allclose(sym_off(R), B * t * t * aat, rtol=rtol2, atol=0)
    J = so3.right_jacobian(t * a)
    assert_allclose(so3.vee(J), -B * t * a, rtol=rtol1, atol=0)
    assert_allclose(sym_off(J), C * t * t * aat, rtol=rtol2, atol=0)
    L = so3.inv_right_jacobian(t * a)
    assert_allclose(so3.vee(L), 0.5 * t * a, rtol=0, atol=0)
    assert_allclose(sym_off(L), b * t * t * aat, rtol=rtol2, atol=0)
    q = so3.quat_exp(t * a)
    assert_allclose(q[1:], 0.5 * _taylor(t / 2, 1) * t * a, rtol=4e-16, atol=0)
    assert_allclose(q[0], math.cos(t / 2), rtol=2e-16)
    assert_allclose(so3.c1_coefficient(t), 1.0 - b * t * t, rtol=2e-16)


@pytest.mark.parametrize("t", [0.0, 1e-8, 1e-4, 0.003, 0.0099999])
def test_series_branch_coefficients_exact(t: float) -> None:
    """The private series (used below 1e-2) equal the exact expansions to the last bit; this
    pins coefficients whose errors would be invisible in the matrices."""
    tt = np.array(t)
    assert_allclose(so3._sinc(tt), _taylor(t, 1), rtol=2.3e-16, atol=0)
    assert_allclose(so3._one_minus_cos_over_t2(tt), _taylor(t, 2), rtol=2.3e-16, atol=0)
    assert_allclose(so3._t_minus_sin_over_t3(tt), _taylor(t, 3), rtol=2.3e-16, atol=0)
    assert_allclose(so3._lx_quadratic_coefficient(tt), lx_quadratic_ref(t), rtol=2.3e-16, atol=0)
    c_ref = 1.0 - float(Fraction(lx_quadratic_ref(t)) * Fraction(t) ** 2)
    assert_allclose(so3.c1_coefficient(t), c_ref, rtol=2.3e-16, atol=0)


def test_lx_is_the_kinematics_by_finite_difference() -> None:
    """d/dt log(exp(x) exp(t omega)) at t = 0 equals L_x omega (dR/dt = R hat(omega))."""
    rng = np.random.default_rng(55)
    h = 1e-5
    for theta in [0.0, 1e-3, 0.5, 1.5, 2.5, 3.0]:
        for _ in range(4):
            x = theta * unit(rng)
            omega = rng.normal(size=3)
            R = so3.exp_so3(x)
            xp = so3.log_so3(R @ so3.exp_so3(h * omega))
            xm = so3.log_so3(R @ so3.exp_so3(-h * omega))
            fd = (xp - xm) / (2 * h)
            assert_allclose(so3.inv_right_jacobian(x) @ omega, fd, rtol=0, atol=1e-7)
            # and J_r maps x-rates back to body rates: exp(x + h d) ~ exp(x) exp(h J_r d)
            d = rng.normal(size=3)
            dp = so3.log_so3(R.T @ so3.exp_so3(x + h * d))
            dm = so3.log_so3(R.T @ so3.exp_so3(x - h * d))
            assert_allclose(so3.right_jacobian(x) @ d, (dp - dm) / (2 * h), rtol=0, atol=1e-7)


def test_lx_wrong_sign_would_fail_the_kinematics() -> None:
    # guard against a hat(x)/2 sign slip: the transpose of L_x is NOT the kinematics
    rng = np.random.default_rng(56)
    x = 1.2 * unit(rng)
    omega = rng.normal(size=3)
    h = 1e-5
    R = so3.exp_so3(x)
    fd = (so3.log_so3(R @ so3.exp_so3(h * omega)) - so3.log_so3(R @ so3.exp_so3(-h * omega))) / (
        2 * h
    )
    L = so3.inv_right_jacobian(x)
    assert np.linalg.norm(L.T @ omega - fd) > 1e-2
    assert np.linalg.norm(L @ omega - fd) < 1e-7


# --------------------------------------------------------------------------- c1


def test_c1_coefficient_values_and_monotonicity() -> None:
    assert so3.c1_coefficient(0.0) == 1.0
    assert abs(float(so3.c1_coefficient(PI))) < 1e-15
    t = np.linspace(0.0, PI, 2001)
    c = so3.c1_coefficient(t)
    assert c.shape == t.shape
    ref = np.array([sinc(s) / sinc(s / 2) ** 2 for s in t])
    assert_allclose(c, ref, rtol=1e-14, atol=1e-15)
    assert np.all(np.diff(c) < 0.0)  # strictly decreasing on [0, pi]
    assert np.all((c >= -1e-15) & (c <= 1.0))
    # concave on [0, pi] (the paper's remark): second differences are negative
    assert np.all(np.diff(c, 2) < 1e-15)
    # even in theta, negative past pi
    assert_allclose(so3.c1_coefficient(-t), c, rtol=0, atol=0)
    assert float(so3.c1_coefficient(3.5)) < 0.0
    # small angles: 1 - t^2/12
    assert_allclose(so3.c1_coefficient(1e-4), 1.0 - 1e-8 / 12, rtol=1e-16)


# --------------------------------------------------------------------------- errors


def _assert_domain_message(err: pytest.ExceptionInfo[AttitudeDomainError], field: str) -> None:
    msg = str(err.value)
    assert msg.startswith(field), msg
    assert "[0, 3.14159265358979" in msg, msg
    assert isinstance(err.value, ValueError)


def test_log_at_exactly_pi_raises_domain_error() -> None:
    with pytest.raises(AttitudeDomainError) as e:
        so3.log_so3(np.diag([1.0, -1.0, -1.0]))
    _assert_domain_message(e, "R rotation angle")
    assert e.value.value == PI
    with pytest.raises(AttitudeDomainError) as e:
        so3.log_so3(np.diag([-1.0, -1.0, 1.0]), field="attitude")
    _assert_domain_message(e, "attitude rotation angle")
    # pi about an oblique axis: R = 2 n n^T - I
    n = np.array([0.6, 0.8, 0.0])
    with pytest.raises(AttitudeDomainError):
        so3.log_so3(2 * np.outer(n, n) - np.eye(3))
    with pytest.raises(AttitudeDomainError) as e:
        so3.quat_log([0.0, 1.0, 0.0, 0.0])
    _assert_domain_message(e, "q rotation angle")
    with pytest.raises(AttitudeDomainError) as e:
        so3.quat_log([0.0, 0.0, 0.0, -2.0], field="x0")
    _assert_domain_message(e, "x0 rotation angle")


def test_log_domain_error_names_batch_index() -> None:
    R = np.broadcast_to(np.eye(3), (2, 3, 3, 3)).copy()
    R[1, 2] = np.diag([1.0, -1.0, -1.0])
    with pytest.raises(AttitudeDomainError) as e:
        so3.log_so3(R, field="R0")
    _assert_domain_message(e, "R0[1, 2] rotation angle")


def test_log_custom_max_angle() -> None:
    v = np.array([[0.5, 0.0, 0.0], [0.0, 1.5, 0.0]])
    assert_allclose(so3.log_so3(so3.exp_so3(v), max_angle=2.0), v, atol=1e-15)
    with pytest.raises(AttitudeDomainError) as e:
        so3.log_so3(so3.exp_so3(v), max_angle=1.0)
    assert str(e.value).startswith("R[1] rotation angle")
    assert "[0, 1)" in str(e.value)


def test_validate_rotvecs_angle_domain() -> None:
    ok = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, np.nextafter(PI, 0.0)]])
    out = so3.validate_rotvecs(ok)
    assert out.dtype == np.float64
    assert_allclose(out, ok, atol=0)
    for bad in (PI, PI + 1e-12, 4.0, 10.0):
        x = np.array([[0.1, 0.0, 0.0], [0.0, bad, 0.0]])
        with pytest.raises(AttitudeDomainError) as e:
            so3.validate_rotvecs(x, field="x0")
        _assert_domain_message(e, "x0[1] rotation angle")
        assert e.value.value == pytest.approx(bad, rel=1e-15)
    with pytest.raises(AttitudeDomainError) as e:
        so3.validate_rotvecs([0.0, -PI, 0.0])
    _assert_domain_message(e, "x rotation angle")
    with pytest.raises(AttitudeDomainError, match=r"x\[0\] rotation angle"):
        so3.validate_rotvecs([[0.6, 0.0, 0.0]], max_angle=0.5)


def test_nan_inputs_raise_config_error_naming_index() -> None:
    x = np.zeros((4, 3))
    x[2, 1] = np.nan
    with pytest.raises(ConfigError) as e:
        so3.validate_rotvecs(x, field="x0")
    assert not isinstance(e.value, AttitudeDomainError)
    assert e.value.field == "x0[2]"
    assert str(e.value).startswith("x0[2] = [0.0, nan, 0.0]")
    assert "finite" in str(e.value)
    x = np.zeros((2, 3, 3))
    x[1, 0, 2] = np.inf
    with pytest.raises(ConfigError) as e:
        so3.validate_rotvecs(x)
    assert e.value.field == "x[1, 0]"
    # an unbatched vector is named without an (empty) index
    with pytest.raises(ConfigError) as e:
        so3.validate_rotvecs([np.nan, 0.0, 0.0], field="x_i")
    assert e.value.field == "x_i"
    # NaN quaternions and matrices are named by the caller's field, with the index
    q = np.tile([1.0, 0.0, 0.0, 0.0], (3, 1))
    q[1, 0] = np.nan
    with pytest.raises(ConfigError) as e:
        so3.quat_log(q, field="x")
    assert e.value.field == "x[1]"
    R = np.broadcast_to(np.eye(3), (3, 3, 3)).copy()
    R[2, 1, 1] = np.nan
    with pytest.raises(ConfigError) as e:
        so3.log_so3(R, field="R_meas")
    assert not isinstance(e.value, AttitudeDomainError)
    assert e.value.field == "R_meas[2]"
    with pytest.raises(ConfigError) as e:
        so3.rotmat_to_quat(np.full((3, 3), np.nan))
    assert e.value.field == "R"


def test_zero_quaternion_raises() -> None:
    with pytest.raises(ConfigError) as e:
        so3.quat_normalize([0.0, 0.0, 0.0, 0.0])
    assert e.value.field == "q"
    assert "non-zero" in str(e.value)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (2, 2, 1))
    q[1, 0] = 0.0
    for f in (so3.quat_normalize, so3.quat_to_rotmat, so3.quat_log):
        with pytest.raises(ConfigError) as e:
            f(q)
        assert e.value.field == "q[1, 0]"
    with pytest.raises(ConfigError):
        so3.quat_normalize([1e-13, 0.0, 0.0, 0.0])
    # just above the zero threshold is fine
    assert_allclose(so3.quat_normalize([1e-11, 0.0, 0.0, 0.0]), [1.0, 0, 0, 0], atol=0)


@pytest.mark.parametrize(
    ("func", "arg", "field"),
    [
        (so3.hat, np.zeros(2), "v"),
        (so3.hat, np.zeros((3, 4)), "v"),
        (so3.vee, np.zeros(3), "M"),
        (so3.vee, np.zeros((4, 4)), "M"),
        (so3.vee, np.zeros((3, 2)), "M"),
        (so3.exp_so3, np.zeros((2, 4)), "v"),
        (so3.inv_right_jacobian, np.zeros(4), "x"),
        (so3.right_jacobian, np.zeros(2), "x"),
        (so3.quat_exp, np.zeros(4), "v"),
        (so3.quat_normalize, np.zeros(3), "q"),
        (so3.quat_to_rotmat, np.zeros(3), "q"),
        (so3.quat_log, np.ones(3), "q"),
        (so3.quat_conj, np.zeros(5), "q"),
        (so3.rotmat_to_quat, np.eye(4), "R"),
        (so3.log_so3, np.zeros((3, 4)), "R"),
        (so3.validate_rotvecs, np.zeros((2, 2)), "x"),
        (so3.rotvec_to_axis_angle, np.zeros(2), "v"),
    ],
)
def test_wrong_shapes_raise_config_error(func: object, arg: np.ndarray, field: str) -> None:
    assert callable(func)
    with pytest.raises(ConfigError) as e:
        func(arg)
    assert e.value.field == field
    assert "shape" in str(e.value)


def test_quat_mul_wrong_shape_names_operand() -> None:
    with pytest.raises(ConfigError) as e:
        so3.quat_mul(np.zeros(4), np.zeros(3))
    assert e.value.field == "p"
    with pytest.raises(ConfigError, match="x0"):
        so3.validate_rotvecs(np.zeros(4), field="x0")


# --------------------------------------------------------------------------- vectorisation


def test_vectorised_shapes_match_per_element() -> None:
    rng = np.random.default_rng(61)
    shape = (5, 7)
    v = unit(rng, shape) * rng.uniform(0.0, PI - 1e-3, size=(*shape, 1))
    v[0, 0] = 0.0  # include the identity and a small angle in the batch
    v[1, 2] *= 1e-9
    R = so3.exp_so3(v)
    q = so3.quat_exp(v)
    out = {
        "hat": so3.hat(v),
        "exp": R,
        "log": so3.log_so3(R),
        "L": so3.inv_right_jacobian(v),
        "Jr": so3.right_jacobian(v),
        "qexp": q,
        "qlog": so3.quat_log(q),
        "q2R": so3.quat_to_rotmat(q),
        "R2q": so3.rotmat_to_quat(R),
        "angle": so3.angle_of(v),
        "c1": so3.c1_coefficient(so3.angle_of(v)),
        "valid": so3.validate_rotvecs(v),
        "vee": so3.vee(so3.hat(v)),
    }
    shapes = {
        "hat": (5, 7, 3, 3), "exp": (5, 7, 3, 3), "log": (5, 7, 3), "L": (5, 7, 3, 3),
        "Jr": (5, 7, 3, 3), "qexp": (5, 7, 4), "qlog": (5, 7, 3), "q2R": (5, 7, 3, 3),
        "R2q": (5, 7, 4), "angle": (5, 7), "c1": (5, 7), "valid": (5, 7, 3), "vee": (5, 7, 3),
    }
    for k, s in shapes.items():
        assert out[k].shape == s, k
    for i in range(shape[0]):
        for j in range(shape[1]):
            x = v[i, j]
            assert_allclose(out["hat"][i, j], so3.hat(x), atol=0)
            assert_allclose(out["exp"][i, j], so3.exp_so3(x), atol=0)
            assert_allclose(out["log"][i, j], so3.log_so3(R[i, j]), atol=0)
            assert_allclose(out["L"][i, j], so3.inv_right_jacobian(x), atol=0)
            assert_allclose(out["Jr"][i, j], so3.right_jacobian(x), atol=0)
            assert_allclose(out["qexp"][i, j], so3.quat_exp(x), atol=0)
            assert_allclose(out["qlog"][i, j], so3.quat_log(q[i, j]), atol=0)
            assert_allclose(out["q2R"][i, j], so3.quat_to_rotmat(q[i, j]), atol=0)
            assert_allclose(out["R2q"][i, j], so3.rotmat_to_quat(R[i, j]), atol=0)
            assert out["angle"][i, j] == so3.angle_of(x)
            assert out["c1"][i, j] == so3.c1_coefficient(so3.angle_of(x))
    assert_allclose(out["log"], v, atol=2e-15)
    assert_allclose(out["vee"], v, atol=0)


def test_log_refuses_matrices_that_are_not_rotations() -> None:
    for bad in (np.zeros((3, 3)), np.diag([1.0, 1.0, -1.0]), 2.0 * np.eye(3)):
        with pytest.raises(ConfigError, match="a rotation matrix"):
            so3.log_so3(bad)
    ok = so3.exp_so3(np.array([0.3, -0.2, 0.1]))
    assert_allclose(so3.log_so3(ok), [0.3, -0.2, 0.1], atol=1e-15)

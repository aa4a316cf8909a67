"""SO(3) maps, vectorised over leading axes.

Conventions
-----------
* Rotation vectors ("axis-angle", the paper's ``x_i``) have shape ``(..., 3)`` in radians; the
  rotation is ``exp(hat(x))``, anticlockwise by ``|x|`` about ``x``.
* Rotation matrices have shape ``(..., 3, 3)``. ``R`` maps body-frame coordinates to world-frame
  coordinates (``v_world = R @ v_body``); body rates ``omega`` are in the body frame, so the
  kinematics is ``dR/dt = R hat(omega)`` and ``dx/dt = L_x omega``.
* Quaternions are Hamilton, scalar first ``(w, x, y, z)``, shape ``(..., 4)``; ``q`` and ``-q``
  are the same rotation. ``quat_mul(q, p)`` composes like ``R_q @ R_p``.
* ``log`` returns the principal branch, rotation angle in ``[0, pi)``. An angle at or over pi has no
  unique logarithm and raises :class:`~fta_hil.errors.AttitudeDomainError`.

Near zero angle every coefficient switches to its Taylor series (error below 1e-20 at the
switch point), so the maps are smooth and exact to rounding at the identity.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fta_hil.errors import AttitudeDomainError, ConfigError

__all__ = [
    "PI",
    "angle_of",
    "c1_coefficient",
    "check_angles",
    "exp_so3",
    "hat",
    "inv_right_jacobian",
    "log_so3",
    "quat_conj",
    "quat_exp",
    "quat_log",
    "quat_mul",
    "quat_normalize",
    "quat_to_rotmat",
    "right_jacobian",
    "rotmat_to_quat",
    "rotvec_from_axis_angle",
    "rotvec_to_axis_angle",
    "validate_rotvecs",
    "vee",
]

Array = NDArray[np.float64]
PI = math.pi
# Below this angle (rad) the closed forms are replaced by their series.
_SMALL = 1e-2


def _as3(v: ArrayLike, name: str) -> Array:
    a = np.asarray(v, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise ConfigError(name, f"array of shape {a.shape}", "shape (..., 3)")
    return a


def _as4(q: ArrayLike, name: str) -> Array:
    a = np.asarray(q, dtype=np.float64)
    if a.shape[-1:] != (4,):
        raise ConfigError(name, f"array of shape {a.shape}", "shape (..., 4), order (w, x, y, z)")
    return a


def hat(v: ArrayLike) -> Array:
    """Skew matrix ``hat(v)`` with ``hat(v) @ u == cross(v, u)``; shape ``(..., 3, 3)``."""
    a = _as3(v, "v")
    x, y, z = a[..., 0], a[..., 1], a[..., 2]
    o = np.zeros_like(x)
    return np.stack(
        [np.stack([o, -z, y], -1), np.stack([z, o, -x], -1), np.stack([-y, x, o], -1)], -2
    )


def vee(M: ArrayLike) -> Array:
    """Inverse of :func:`hat` on the skew part: ``vee(hat(v)) == v``; shape ``(..., 3)``."""
    m = np.asarray(M, dtype=np.float64)
    if m.shape[-2:] != (3, 3):
        raise ConfigError("M", f"array of shape {m.shape}", "shape (..., 3, 3)")
    return 0.5 * np.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]],
        -1,
    )


def angle_of(v: ArrayLike) -> Array:
    """Euclidean norm over the last axis (the rotation angle of a rotation vector)."""
    return np.asarray(np.linalg.norm(np.asarray(v, dtype=np.float64), axis=-1))


_LIBM: dict[str, Callable[..., float]] = {"sin": math.sin, "cos": math.cos, "atan2": math.atan2}
_NUMPY = {"sin": np.sin, "cos": np.cos, "atan2": np.arctan2}


def _fn(name: str, libm: bool, *args: Array) -> Array:
    """``np.<name>`` or, with ``libm``, the C library's function element by element (what
    ``math``, MicroPython and numba call), so results match the firmware bit for bit."""
    if not libm:
        return np.asarray(_NUMPY[name](*args))
    # ``math.<name>`` on each element as a Python float (exact both ways); ``fromiter(map(...))``
    # is the cheapest way there at every size (a ``frompyfunc`` goes through object arrays)
    a = args[0]
    if len(args) == 1:
        return np.fromiter(map(_LIBM[name], a.ravel().tolist()), np.float64, a.size).reshape(a.shape)
    shape = a.shape
    if any(b.shape != shape for b in args):
        shape = np.broadcast_shapes(*(b.shape for b in args))
        args = tuple(np.broadcast_to(b, shape) for b in args)
    flat = [b.ravel().tolist() for b in args]
    return np.fromiter(map(_LIBM[name], *flat), np.float64, math.prod(shape)).reshape(shape)


def _count(mask: NDArray[np.bool_]) -> int:
    """How many entries of ``mask`` are true (``count_nonzero``: the cheapest test of
    ``any`` / ``all`` on small arrays, a fraction of ``np.any``'s call overhead)."""
    return int(np.count_nonzero(mask))


def _norm3(a: Array) -> Array:
    """``sqrt(x*x + y*y + z*z)`` over the last axis, in that order (bitwise like the firmware)."""
    sq = a * a  # the three squares in one call; the sums stay explicit, left to right
    return np.asarray(np.sqrt(sq[..., 0] + sq[..., 1] + sq[..., 2]))


def _norm4(a: Array) -> Array:
    """``sqrt(w*w + x*x + y*y + z*z)`` over the last axis, in that order. (The squares are a
    temporary of this function alone: freed before the caller allocates its result, which
    for a large fleet can then reuse the memory instead of faulting in new pages.)"""
    sq = a * a
    return np.asarray(np.sqrt(sq[..., 0] + sq[..., 1] + sq[..., 2] + sq[..., 3]))


def _sinc(t: Array, libm: bool = False) -> Array:
    """sin(t)/t with its series below ``_SMALL``.

    Each form is evaluated only when some entry needs it (the same values as computing both
    and selecting): a step of a few mrad needs no ``sin`` at all."""
    small = t < _SMALL
    ns = _count(small)
    if not ns:  # every t >= _SMALL (or NaN): no 0 / 0 to silence
        return np.asarray(_fn("sin", libm, t) / t)
    t2 = t * t
    t4 = t2 * t2  # t2 * t2 * t2 is (t2 * t2) * t2: the same t4
    series = np.asarray(1.0 - t2 / 6.0 + t4 / 120.0 - t4 * t2 / 5040.0)
    if ns == small.size:
        return series
    with np.errstate(invalid="ignore", divide="ignore"):
        closed = _fn("sin", libm, t) / t
    return np.where(small, series, closed)


def _one_minus_cos_over_t2(t: Array) -> Array:
    t2 = t * t
    series = 0.5 - t2 / 24.0 + t2 * t2 / 720.0 - t2 * t2 * t2 / 40320.0
    with np.errstate(invalid="ignore", divide="ignore"):
        closed = (1.0 - np.cos(t)) / t2
    return np.where(t < _SMALL, series, closed)


def _t_minus_sin_over_t3(t: Array) -> Array:
    t2 = t * t
    series = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0 - t2 * t2 * t2 / 362880.0
    with np.errstate(invalid="ignore", divide="ignore"):
        closed = (t - np.sin(t)) / (t2 * t)
    return np.where(t < _SMALL, series, closed)


def c1_coefficient(theta: ArrayLike) -> Array:
    """``(theta/2) cot(theta/2)``: the smaller eigenvalue of the symmetric part of ``L_x``.

    Equals the paper's ``sinc(theta) / sinc(theta/2)**2``; 1 at 0, decreasing, 0 at pi and
    negative beyond. Shape follows ``theta``.
    """
    t = np.abs(np.asarray(theta, dtype=np.float64))
    t2 = t * t
    series = 1.0 - t2 / 12.0 - t2 * t2 / 720.0 - t2 * t2 * t2 / 30240.0
    with np.errstate(invalid="ignore", divide="ignore"):
        h = 0.5 * t
        closed = h * np.cos(h) / np.sin(h)
    return np.asarray(np.where(t < _SMALL, series, closed))


def _lx_quadratic_coefficient(t: Array) -> Array:
    """``(1 - c1(t)) / t**2``, the coefficient of ``hat(x)**2`` in ``L_x``."""
    t2 = t * t
    series = 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0 + t2 * t2 * t2 / 1209600.0
    with np.errstate(invalid="ignore", divide="ignore"):
        closed = (1.0 - c1_coefficient(t)) / t2
    return np.where(t < _SMALL, series, closed)


def exp_so3(v: ArrayLike) -> Array:
    """Rodrigues' formula: rotation matrices ``exp(hat(v))``, shape ``(..., 3, 3)``."""
    a = _as3(v, "v")
    t = angle_of(a)
    K = hat(a)
    A = _sinc(t)[..., None, None]
    B = _one_minus_cos_over_t2(t)[..., None, None]
    eye = np.broadcast_to(np.eye(3), K.shape)
    return np.asarray(eye + A * K + B * (K @ K))


def inv_right_jacobian(x: ArrayLike) -> Array:
    """The paper's ``L_x``: ``dx/dt = L_x omega`` for body rates ``omega``.

    ``L_x = I + hat(x)/2 + (1 - c1(|x|)) / |x|**2 * hat(x)**2``; at ``x = 0`` it is ``I``.
    It is the inverse of the right Jacobian of SO(3). Its symmetric part has eigenvalue 1 along
    ``x`` and ``c1(|x|)`` (twice) across it; ``L_x @ x == x``. Shape ``(..., 3, 3)``.
    """
    a = _as3(x, "x")
    t = angle_of(a)
    K = hat(a)
    b = _lx_quadratic_coefficient(t)[..., None, None]
    eye = np.broadcast_to(np.eye(3), K.shape)
    return np.asarray(eye + 0.5 * K + b * (K @ K))


def right_jacobian(x: ArrayLike) -> Array:
    """Right Jacobian ``J_r(x)``: ``omega = J_r(x) dx/dt``. Used to cross-check ``L_x``."""
    a = _as3(x, "x")
    t = angle_of(a)
    K = hat(a)
    eye = np.broadcast_to(np.eye(3), K.shape)
    B = _one_minus_cos_over_t2(t)[..., None, None]
    C = _t_minus_sin_over_t3(t)[..., None, None]
    return np.asarray(eye - B * K + C * (K @ K))


def _indexed(field: str, idx: tuple[int, ...]) -> str:
    """``field[i, j]`` for an entry of a batch, plain ``field`` for an unbatched input."""
    return f"{field}{list(idx)}" if idx else field


def quat_normalize(q: ArrayLike, *, field: str = "q") -> Array:
    """Unit quaternions; a zero or non-finite quaternion raises naming ``field[index]``."""
    a = _as4(q, field)
    n = _norm4(a)
    if _count(np.isfinite(n)) != n.size or _count(n < 1e-12):
        bad = ~np.isfinite(n) | (n < 1e-12)
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ConfigError(_indexed(field, idx), a[idx].tolist(), "finite, non-zero quaternion")
    return np.asarray(a / n[..., None])


def quat_conj(q: ArrayLike) -> Array:
    """Conjugate (the inverse rotation for unit quaternions)."""
    a = _as4(q, "q")
    return np.asarray(a * _CONJ)


_CONJ = np.array([1.0, -1.0, -1.0, -1.0])
# The Hamilton product as four terms per component: term t of component c is
# a[t] * (_QM_SIGN[t, c] * b[_QM_INDEX[t, c]]), i.e. component 0 is
# w1*w2 - x1*x2 - y1*y2 - z1*z2, component 1 is w1*x2 + x1*w2 + y1*z2 - z1*y2, ...
# (a - p == a + (-p) and x * (-y) == -(x * y) exactly, so the sums are the written ones).
_QM_SMALL = 4 * 64  # up to 64 quaternions: the two-call product (measured: the break-even)
_QM_INDEX = np.array([[0, 1, 2, 3], [1, 0, 3, 2], [2, 3, 0, 1], [3, 2, 1, 0]])
_QM_SIGN = np.array([[1.0, 1.0, 1.0, 1.0], [-1.0, 1.0, -1.0, 1.0], [-1.0, 1.0, 1.0, -1.0],
                     [-1.0, -1.0, 1.0, 1.0]])


def quat_mul(q: ArrayLike, p: ArrayLike) -> Array:
    """Hamilton product ``q * p`` (rotation ``R_q @ R_p``), broadcast over leading axes."""
    a = _as4(q, "q")
    b = _as4(p, "p")
    if a.size <= _QM_SMALL and b.size <= _QM_SMALL:
        # all 16 products in two calls, then the four terms summed in the order written out
        # below (few calls: what a small fleet pays for; ``take`` is cheaper than b[..., idx])
        prod = a[..., :, None] * (b.take(_QM_INDEX, axis=-1) * _QM_SIGN)
        out = prod[..., 0, :] + prod[..., 1, :]
        out += prod[..., 2, :]
        out += prod[..., 3, :]
        return np.asarray(out)
    # many quaternions: column by column (the (..., 4, 4) temporaries would cost more memory
    # traffic than the calls they save)
    w1, x1, y1, z1 = (a[..., k] for k in range(4))
    w2, x2, y2, z2 = (b[..., k] for k in range(4))
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        -1,
    )


def quat_exp(v: ArrayLike, *, libm: bool = False) -> Array:
    """Unit quaternion of rotation vector ``v``: ``(cos(t/2), sin(t/2)/t * v)``.

    ``libm=True`` evaluates sin/cos with the C library (bitwise like ``firmware_model``)."""
    a = _as3(v, "v")
    t = _norm3(a)
    half = 0.5 * t
    k = 0.5 * _sinc(half, libm)  # sin(t/2)/t
    return np.concatenate([_fn("cos", libm, half)[..., None], k[..., None] * a], -1)


def quat_log(q: ArrayLike, *, field: str = "q", max_angle: float = PI, libm: bool = False) -> Array:
    """Principal rotation vector of (not necessarily unit) quaternions ``q``.

    The sign of ``q`` is chosen with ``w >= 0`` so the angle lies in ``[0, pi]``; an angle
    ``>= max_angle`` (default pi) raises :class:`AttitudeDomainError` naming ``field[index]``.
    ``libm=True`` evaluates atan2 with the C library (bitwise like ``firmware_model``).
    """
    return quat_log_principal(quat_principal(q, field=field), field=field, max_angle=max_angle,
                              libm=libm)


def quat_principal(q: ArrayLike, *, field: str = "q") -> Array:
    """The unit quaternions of ``q`` with ``w >= 0`` (``quat_normalize``, then ``-q`` where
    ``w < 0``): what :func:`quat_log` takes the logarithm of."""
    a = quat_normalize(q, field=field)
    neg = a[..., 0] < 0.0
    if _count(neg):
        a = np.where(neg[..., None], -a, a)
    return a


def quat_log_principal(a: Array, *, field: str = "q", max_angle: float = PI,
                       libm: bool = False) -> Array:
    """:func:`quat_log` of quaternions already through :func:`quat_principal` (for a caller
    that needs both, e.g. the simulator's implicit step, which works on that quaternion)."""
    w = a[..., 0]
    v = a[..., 1:]
    s = _norm3(v)
    theta = 2.0 * _fn("atan2", libm, s, w)
    check_angles(theta, field=field, max_angle=max_angle)
    pos = s > 0.0
    if _count(pos) == pos.size:  # no rotation is the identity: theta / s throughout
        k = theta / s
    else:
        with np.errstate(invalid="ignore", divide="ignore"):
            k = np.where(pos, theta / s, 2.0 / w)
    return np.asarray(k[..., None] * v)


def check_angles(theta: ArrayLike, *, field: str, max_angle: float = PI) -> None:
    """Raise :class:`AttitudeDomainError` for the first angle non-finite or ``>= max_angle``."""
    t = np.asarray(theta, dtype=np.float64)
    if _count(np.abs(t) < max_angle) == t.size:  # all finite and below (NaN compares false)
        return
    bad = ~np.isfinite(t) | (t >= max_angle)
    if _count(bad):
        idx = tuple(int(i) for i in np.argwhere(bad)[0]) if t.ndim else ()
        val = float(t[idx]) if t.ndim else float(t)
        raise AttitudeDomainError(
            f"{field}{list(idx) if idx else ''} rotation angle",
            val,
            f"finite and in [0, {max_angle:.17g}) rad"
            " (principal branch of log; pi has no unique log)",
        )


def validate_rotvecs(x: ArrayLike, *, field: str = "x", max_angle: float = PI) -> Array:
    """Return ``x`` as float array ``(..., 3)`` after checking every entry is finite and every
    angle is below ``max_angle``; raise a :class:`ConfigError` naming the first bad entry."""
    a = _as3(x, field)
    fin = np.isfinite(a).all(axis=-1)
    if not np.all(fin):
        idx = tuple(int(i) for i in np.argwhere(~fin)[0])
        raise ConfigError(_indexed(field, idx), a[idx].tolist(), "finite numbers (rad)")
    check_angles(angle_of(a), field=field, max_angle=max_angle)
    return a


def quat_to_rotmat(q: ArrayLike) -> Array:
    """Rotation matrices of quaternions (normalised first); shape ``(..., 3, 3)``."""
    a = quat_normalize(q)
    w, x, y, z = (a[..., k] for k in range(4))
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def rotmat_to_quat(R: ArrayLike, *, field: str = "R") -> Array:
    """Unit quaternions (``w >= 0``) of rotation matrices, by Shepperd's method (accurate at
    every angle, including near pi, where the trace formula loses half the digits).

    A non-finite matrix raises :class:`ConfigError` naming ``field[index]``."""
    m = np.asarray(R, dtype=np.float64)
    if m.shape[-2:] != (3, 3):
        raise ConfigError(field, f"array of shape {m.shape}", "shape (..., 3, 3)")
    fin = np.isfinite(m).all(axis=(-2, -1))
    if not np.all(fin):
        idx = tuple(int(i) for i in np.argwhere(~fin)[0])
        raise ConfigError(_indexed(field, idx), m[idx].tolist(), "finite rotation matrix")
    # a rotation: R^T R = I and det R = +1 (to 1e-6, generous for accumulated rounding)
    gram = np.swapaxes(m, -1, -2) @ m - np.eye(3)
    orth_err = np.max(np.abs(gram), axis=(-2, -1))
    bad = (orth_err > 1e-6) | (np.linalg.det(m) <= 0)
    if np.any(bad):
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ConfigError(
            _indexed(field, idx), m[idx].tolist(), "a rotation matrix (R^T R = I to 1e-6, det R = +1)"
        )
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    diag = np.stack([tr, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    choice = np.argmax(diag, axis=-1)
    out = np.empty((*m.shape[:-2], 4))
    # case 0: w largest
    with np.errstate(invalid="ignore", divide="ignore"):
        r0 = np.sqrt(np.maximum(1.0 + tr, 0.0))
        q0 = np.stack(
            [
                0.5 * r0,
                (m[..., 2, 1] - m[..., 1, 2]) / (2 * r0),
                (m[..., 0, 2] - m[..., 2, 0]) / (2 * r0),
                (m[..., 1, 0] - m[..., 0, 1]) / (2 * r0),
            ],
            -1,
        )
        cases = [q0]
        for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
            r = np.sqrt(np.maximum(1.0 + m[..., i, i] - m[..., j, j] - m[..., k, k], 0.0))
            qi = np.empty_like(q0)
            qi[..., 0] = (m[..., k, j] - m[..., j, k]) / (2 * r)
            qi[..., 1 + i] = 0.5 * r
            qi[..., 1 + j] = (m[..., j, i] + m[..., i, j]) / (2 * r)
            qi[..., 1 + k] = (m[..., k, i] + m[..., i, k]) / (2 * r)
            cases.append(qi)
    for c, qc in enumerate(cases):
        sel = choice == c
        out[sel] = qc[sel]
    out = np.where(out[..., :1] < 0.0, -out, out)
    return np.asarray(out / np.linalg.norm(out, axis=-1, keepdims=True))


def log_so3(R: ArrayLike, *, field: str = "R", max_angle: float = PI) -> Array:
    """Principal logarithm of rotation matrices as rotation vectors, shape ``(..., 3)``.

    Computed through the quaternion (accurate up to pi); an angle ``>= max_angle`` raises.
    """
    return quat_log(rotmat_to_quat(R, field=field), field=field, max_angle=max_angle)


def rotvec_to_axis_angle(v: ArrayLike) -> tuple[Array, Array]:
    """Split rotation vectors into unit axes and angles; the axis of a zero vector is ``e_x``."""
    a = _as3(v, "v")
    t = angle_of(a)
    with np.errstate(invalid="ignore", divide="ignore"):
        axis = np.where(t[..., None] > 0, a / t[..., None], np.array([1.0, 0.0, 0.0]))
    return np.asarray(axis), t


def rotvec_from_axis_angle(axis: ArrayLike, angle: ArrayLike) -> Array:
    """Rotation vectors ``angle * axis/|axis|``; a zero axis raises."""
    ax = _as3(axis, "axis")
    n = angle_of(ax)
    if np.any(n <= 0) or not np.all(np.isfinite(n)):
        raise ConfigError("axis", ax.tolist(), "finite non-zero 3-vectors")
    return np.asarray(np.asarray(angle, dtype=np.float64)[..., None] * ax / n[..., None])

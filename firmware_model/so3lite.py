"""Scalar SO(3) maps for the firmware: quaternions (w, x, y, z) and rotation vectors (rad).

Results are written into caller-owned ``array('d')`` buffers at an offset, so a control step
allocates no containers. The formulas (and their series below 1e-2 rad) match
``fta_hil.core.so3`` so the firmware and the vectorised simulator agree to rounding.

Portable: imports only ``math``; runs unchanged under MicroPython.
"""

import array
import math

_SMALL = 1e-2


def sinc(t: float) -> float:
    """sin(t)/t, with its series below 1e-2."""
    if t < _SMALL:
        t2 = t * t
        return 1.0 - t2 / 6.0 + t2 * t2 / 120.0 - t2 * t2 * t2 / 5040.0
    return math.sin(t) / t


def quat_to_rotvec(qw: float, qx: float, qy: float, qz: float, out: "array.array[float]",
                   o: int) -> float:
    """Principal rotation vector of quaternion ``q`` into ``out[o:o+3]``; return the angle.

    ``q`` need not be unit; ``-q`` gives the same result. Returns ``-1.0`` (and writes zeros) when
    ``q`` is zero or not finite. The angle lies in ``[0, pi]``; the caller decides about pi."""
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    if not (n > 1e-12) or not math.isfinite(n):
        out[o] = 0.0
        out[o + 1] = 0.0
        out[o + 2] = 0.0
        return -1.0
    if qw < 0.0:
        n = -n
    w = qw / n
    x = qx / n
    y = qy / n
    z = qz / n
    s = math.sqrt(x * x + y * y + z * z)
    theta = 2.0 * math.atan2(s, w)
    k = theta / s if s > 0.0 else 2.0 / w
    out[o] = k * x
    out[o + 1] = k * y
    out[o + 2] = k * z
    return theta


def rotvec_to_quat(x: float, y: float, z: float, out: "array.array[float]", o: int) -> None:
    """Unit quaternion of rotation vector ``(x, y, z)`` into ``out[o:o+4]``."""
    t = math.sqrt(x * x + y * y + z * z)
    half = 0.5 * t
    k = 0.5 * sinc(half)
    out[o] = math.cos(half)
    out[o + 1] = k * x
    out[o + 2] = k * y
    out[o + 3] = k * z


def quat_mul(aw: float, ax: float, ay: float, az: float, bw: float, bx: float, by: float,
             bz: float, out: "array.array[float]", o: int) -> None:
    """Hamilton product ``a * b`` into ``out[o:o+4]``."""
    out[o] = aw * bw - ax * bx - ay * by - az * bz
    out[o + 1] = aw * bx + ax * bw + ay * bz - az * by
    out[o + 2] = aw * by - ax * bz + ay * bw + az * bx
    out[o + 3] = aw * bz + ax * by - ay * bx + az * bw

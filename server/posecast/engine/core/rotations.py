"""Rotation conversions, batched over leading axes.

The one convention of the engine, declared here and nowhere else:

* quaternions are unit quaternions stored ``[..., 4]`` in **w, x, y, z** order;
* rotation matrices ``[..., 3, 3]`` act on column vectors, ``v' = M @ v``;
* exponential maps ``[..., 3]`` are axis * angle in radians;
* composition ``quat_mul(a, b)`` means "apply b, then a" (``M(a) @ M(b)``);
* Euler angles ``[..., 3]`` are in radians, ordered like the letters of ``order``
  (e.g. ``"ZXY"``), intrinsic: ``M = R_Z(a0) @ R_X(a1) @ R_Y(a2)``, which is how BVH
  channel lists read.

Every function accepts float32 or float64 and returns the same dtype (integers are
promoted to float64). Shapes are checked only where a wrong one would otherwise broadcast
silently.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.floating[Any]]

EULER_ORDERS = ("XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX")
_AXIS = {"X": 0, "Y": 1, "Z": 2}


def _as_float(a: ArrayLike) -> FloatArray:
    arr = np.asarray(a)
    if arr.dtype not in (np.float32, np.float64):
        arr = arr.astype(np.float64)
    return arr


def _check_last(a: FloatArray, n: int, name: str) -> None:
    if a.ndim < 1 or a.shape[-1] != n:
        raise ValueError(f"{name} must have shape (..., {n}), got {a.shape}")


def _eps(a: FloatArray) -> float:
    return 1e-6 if a.dtype == np.float32 else 1e-12


def quat_identity(shape: tuple[int, ...] = (), dtype: Any = np.float64) -> FloatArray:
    """Identity quaternions of shape ``shape + (4,)``, ``[w, x, y, z] = [1, 0, 0, 0]``."""
    q = np.zeros((*shape, 4), dtype=dtype)
    q[..., 0] = 1.0
    return q


def quat_normalize(q: ArrayLike) -> FloatArray:
    """Unit quaternions ``(..., 4)``; a zero quaternion becomes the identity."""
    q = _as_float(q)
    _check_last(q, 4, "q")
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    out = q / np.where(n > 0, n, 1.0)
    zero = n[..., 0] == 0
    if np.any(zero):
        out = out.copy()
        out[zero] = np.array([1, 0, 0, 0], dtype=out.dtype)
    return out


def quat_conj(q: ArrayLike) -> FloatArray:
    """Conjugate (the inverse for unit quaternions), ``(..., 4)``."""
    q = _as_float(q)
    out = q.copy()
    out[..., 1:] *= -1
    return out


quat_inv = quat_conj


def quat_mul(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Hamilton product ``a * b`` (apply b, then a); broadcasts, ``(..., 4)``."""
    a = _as_float(a)
    b = _as_float(b)
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    shape = np.broadcast_shapes(a.shape, b.shape)
    out = np.empty(shape, dtype=np.result_type(a.dtype, b.dtype))
    out[..., 0] = aw * bw - ax * bx - ay * by - az * bz
    out[..., 1] = aw * bx + ax * bw + ay * bz - az * by
    out[..., 2] = aw * by - ax * bz + ay * bw + az * bx
    out[..., 3] = aw * bz + ax * by - ay * bx + az * bw
    return out


def quat_rotate(q: ArrayLike, v: ArrayLike) -> FloatArray:
    """Rotate vectors ``v (..., 3)`` by unit quaternions ``q (..., 4)``; broadcasts."""
    q = _as_float(q)
    v = _as_float(v)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_fix(q: ArrayLike, axis: int = 0) -> FloatArray:
    """Flip signs along ``axis`` so consecutive quaternions lie in one hemisphere.

    ``q`` has shape ``(..., 4)``; ``axis`` is the time axis (not the last one).
    """
    q = _as_float(q).copy()
    _check_last(q, 4, "q")
    qt = np.moveaxis(q, axis, 0)
    if qt.shape[0] < 2:
        return q
    dots = np.sum(qt[1:] * qt[:-1], axis=-1)
    flips = np.cumsum(dots < 0, axis=0) % 2
    sign = np.concatenate([np.ones_like(flips[:1]), 1 - 2 * flips], axis=0)
    qt *= sign[..., None]
    return np.moveaxis(qt, 0, axis)


def quat_from_axis_angle(axis: ArrayLike, angle: ArrayLike) -> FloatArray:
    """Quaternions from unit axes ``(..., 3)`` and angles ``(...)`` in radians."""
    axis = _as_float(axis)
    angle = np.asarray(angle, dtype=axis.dtype)
    half = 0.5 * angle
    return np.concatenate([np.cos(half)[..., None], axis * np.sin(half)[..., None]], axis=-1)


def quat_from_expmap(r: ArrayLike) -> FloatArray:
    """Exponential maps ``(..., 3)`` (axis * radians) to unit quaternions ``(..., 4)``."""
    r = _as_float(r)
    _check_last(r, 3, "r")
    theta2 = np.einsum("...i,...i->...", r, r)
    theta = np.sqrt(theta2)
    half = 0.5 * theta
    # sin(theta/2)/theta, with its Taylor series near zero
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.sin(half) / theta
    small = theta < 1e-4
    if np.any(small):
        k = np.where(small, 0.5 - theta2 / 48.0, k)
    out = np.empty((*r.shape[:-1], 4), dtype=r.dtype)
    out[..., 0] = np.cos(half)
    out[..., 1:] = r * k[..., None]
    return out


def expmap_from_quat(q: ArrayLike) -> FloatArray:
    """Unit quaternions ``(..., 4)`` to exponential maps ``(..., 3)`` with angle in [0, pi]."""
    q = _as_float(q)
    _check_last(q, 4, "q")
    q = np.where(q[..., :1] < 0, -q, q)
    w = np.clip(q[..., 0], -1.0, 1.0)
    s = np.linalg.norm(q[..., 1:], axis=-1)
    theta = 2.0 * np.arctan2(s, w)
    small = s < 1e-6
    safe = np.where(small, 1.0, s)
    # theta / sin(theta/2); near zero sin(theta/2) ~ s and theta ~ 2 s / w
    k = np.where(small, 2.0 / np.maximum(w, 1e-12), theta / safe)
    return (q[..., 1:] * k[..., None]).astype(q.dtype)


def expmap_unwrap(r: ArrayLike, axis: int = 0) -> FloatArray:
    """Make exponential maps continuous over time.

    Each rotation has equivalent vectors ``r + 2*pi*k * r/|r|`` (k integer). Walking along
    ``axis`` (time), pick for every frame the equivalent nearest the previous frame's
    vector, so that linear blending and PCA never see a 2*pi jump. ``r`` is ``(..., 3)``.
    """
    r = _as_float(r).copy()
    _check_last(r, 3, "r")
    rt = np.moveaxis(r, axis, 0)
    for t in range(1, rt.shape[0]):
        cur = rt[t]
        prev = rt[t - 1]
        theta = np.linalg.norm(cur, axis=-1, keepdims=True)
        ok = theta[..., 0] > 1e-9
        u = np.where(ok[..., None], cur / np.where(theta > 1e-9, theta, 1.0), 0.0)
        # Candidates theta + 2 pi k along u, and also the flipped axis (-u, 2 pi - theta).
        proj = np.sum(prev * u, axis=-1, keepdims=True)
        k = np.round((proj - theta) / (2 * np.pi))
        best = u * (theta + 2 * np.pi * k)
        d_best = np.sum((best - prev) ** 2, axis=-1)
        for dk in (-1.0, 1.0):
            cand = u * (theta + 2 * np.pi * (k + dk))
            d = np.sum((cand - prev) ** 2, axis=-1)
            better = d < d_best
            best = np.where(better[..., None], cand, best)
            d_best = np.where(better, d, d_best)
        # A (near) zero rotation is 2*pi*k about any axis: take the previous frame's.
        pn = np.linalg.norm(prev, axis=-1, keepdims=True)
        zero = cur + prev / np.where(pn > 1e-9, pn, 1.0) * (2 * np.pi * np.round(pn / (2 * np.pi)))
        rt[t] = np.where(ok[..., None], best, zero)
    return np.moveaxis(rt, 0, axis)


def matrix_from_quat(q: ArrayLike) -> FloatArray:
    """Unit quaternions ``(..., 4)`` to rotation matrices ``(..., 3, 3)``."""
    q = _as_float(q)
    _check_last(q, 4, "q")
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    m = np.stack(
        [
            1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
            2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
            2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
        ],
        axis=-1,
    )  # fmt: skip
    return m.reshape((*q.shape[:-1], 3, 3))


def quat_from_matrix(m: ArrayLike) -> FloatArray:
    """Rotation matrices ``(..., 3, 3)`` to unit quaternions ``(..., 4)`` with w >= 0."""
    m = _as_float(m)
    if m.ndim < 2 or m.shape[-2:] != (3, 3):
        raise ValueError(f"m must have shape (..., 3, 3), got {m.shape}")
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    # Four candidate solutions; take the numerically largest denominator (Shepperd).
    cands = np.stack(
        [
            np.stack([1 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01], -1),
            np.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], -1),
            np.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], -1),
            np.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], -1),
        ],
        axis=-2,
    )
    diag = np.stack([m00 + m11 + m22, m00, m11, m22], axis=-1)
    choice = np.argmax(diag, axis=-1)
    qn = quat_normalize(np.take_along_axis(cands, choice[..., None, None], axis=-2)[..., 0, :])
    return np.where(qn[..., :1] < 0, -qn, qn)


def _axis_quat(axis: int, angle: FloatArray) -> FloatArray:
    q = np.zeros((*angle.shape, 4), dtype=angle.dtype)
    q[..., 0] = np.cos(0.5 * angle)
    q[..., 1 + axis] = np.sin(0.5 * angle)
    return q


def _check_order(order: str) -> str:
    o = order.upper()
    if o not in EULER_ORDERS:
        raise ValueError(f"Euler order must be one of {EULER_ORDERS}, got {order!r}")
    return o


def quat_from_euler(angles: ArrayLike, order: str) -> FloatArray:
    """Intrinsic Euler angles ``(..., 3)`` in radians to quaternions ``(..., 4)``.

    ``angles[..., i]`` is the angle about axis ``order[i]``; the result is
    ``R(order[0]) * R(order[1]) * R(order[2])``.
    """
    a = _as_float(angles)
    _check_last(a, 3, "angles")
    o = _check_order(order)
    q = _axis_quat(_AXIS[o[0]], a[..., 0])
    q = quat_mul(q, _axis_quat(_AXIS[o[1]], a[..., 1]))
    return quat_mul(q, _axis_quat(_AXIS[o[2]], a[..., 2]))


def euler_from_matrix(m: ArrayLike, order: str) -> FloatArray:
    """Rotation matrices ``(..., 3, 3)`` to intrinsic Euler angles ``(..., 3)`` in radians.

    The middle angle lies in [-pi/2, pi/2]; at gimbal lock the last angle is set to 0.
    """
    m = _as_float(m)
    o = _check_order(order)
    i, j, k = _AXIS[o[0]], _AXIS[o[1]], _AXIS[o[2]]
    s = 1.0 if (i, j, k) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1.0
    # cos(b) from the row's other two entries: arcsin(m[i, k]) loses half the digits
    # near +-pi/2, and the regular formulas stay exact until cos(b) is tiny.
    cb = np.hypot(m[..., i, i], m[..., i, j])
    b = np.arctan2(s * m[..., i, k], cb)
    a = np.arctan2(-s * m[..., j, k], m[..., k, k])
    c = np.arctan2(-s * m[..., i, j], m[..., i, i])
    lock = cb < (1e-4 if m.dtype == np.float32 else 1e-9)
    if np.any(lock):
        # M = R_i(a) R_j(+-pi/2) R_k(c) depends only on a +- c; put it all in a.
        a_lock = np.arctan2(s * m[..., k, j], m[..., j, j])
        a = np.where(lock, a_lock, a)
        c = np.where(lock, 0.0, c)
    return np.stack([a, b, c], axis=-1).astype(m.dtype)


def euler_from_quat(q: ArrayLike, order: str) -> FloatArray:
    """Unit quaternions ``(..., 4)`` to intrinsic Euler angles ``(..., 3)`` in radians."""
    return euler_from_matrix(matrix_from_quat(q), order)


def matrix_from_euler(angles: ArrayLike, order: str) -> FloatArray:
    """Intrinsic Euler angles ``(..., 3)`` in radians to rotation matrices ``(..., 3, 3)``."""
    return matrix_from_quat(quat_from_euler(angles, order))


def expmap_from_matrix(m: ArrayLike) -> FloatArray:
    """Rotation matrices ``(..., 3, 3)`` to exponential maps ``(..., 3)``."""
    return expmap_from_quat(quat_from_matrix(m))


def matrix_from_expmap(r: ArrayLike) -> FloatArray:
    """Exponential maps ``(..., 3)`` to rotation matrices ``(..., 3, 3)``."""
    return matrix_from_quat(quat_from_expmap(r))


def quat_between(u: ArrayLike, v: ArrayLike) -> FloatArray:
    """Shortest-arc rotation taking direction ``u (..., 3)`` onto ``v (..., 3)``.

    Vectors need not be unit length. For opposite vectors the axis is any perpendicular.
    """
    uf = _as_float(u)
    vf = _as_float(v)
    un = uf / np.maximum(np.linalg.norm(uf, axis=-1, keepdims=True), _eps(uf))
    vn = vf / np.maximum(np.linalg.norm(vf, axis=-1, keepdims=True), _eps(vf))
    d = np.sum(un * vn, axis=-1)
    c = np.cross(un, vn)
    q = np.concatenate([(1.0 + d)[..., None], c], axis=-1)
    # (1 + d, u x v) is accurate until u x v itself is at rounding level (the error of
    # either choice is about max(|u x v|, eps / |u x v|)); only then pick an axis.
    opposite = (d < 0) & (np.linalg.norm(c, axis=-1) < np.sqrt(np.finfo(un.dtype).eps))
    if np.any(opposite):
        alt = np.cross(un, np.array([1.0, 0.0, 0.0], dtype=un.dtype))
        small = np.linalg.norm(alt, axis=-1) < 1e-6
        alt = np.where(
            small[..., None], np.cross(un, np.array([0.0, 1.0, 0.0], dtype=un.dtype)), alt
        )
        alt = alt / np.linalg.norm(alt, axis=-1, keepdims=True)
        q = np.where(opposite[..., None], np.concatenate([np.zeros_like(d)[..., None], alt], -1), q)
    return quat_normalize(q)


def quat_slerp(a: ArrayLike, b: ArrayLike, t: ArrayLike) -> FloatArray:
    """Spherical interpolation from ``a`` to ``b`` (``(..., 4)``) by ``t`` (broadcast)."""
    a = _as_float(a)
    b = _as_float(b)
    t = np.asarray(t, dtype=a.dtype)[..., None]
    d = np.sum(a * b, axis=-1, keepdims=True)
    b = np.where(d < 0, -b, b)
    d = np.abs(d)
    theta = np.arccos(np.clip(d, -1.0, 1.0))
    sin_t = np.sin(theta)
    small = sin_t < 1e-6
    safe = np.where(small, 1.0, sin_t)
    wa = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    wb = np.where(small, t, np.sin(t * theta) / safe)
    return quat_normalize(wa * a + wb * b)


def quat_pow(q: ArrayLike, t: ArrayLike) -> FloatArray:
    """``q`` raised to the real power ``t``: the same axis, ``t`` times the angle."""
    r = expmap_from_quat(q)
    t = np.asarray(t, dtype=r.dtype)
    return quat_from_expmap(r * t[..., None])


def quat_angle(a: ArrayLike, b: ArrayLike | None = None) -> FloatArray:
    """Rotation angle in radians of ``a`` (or of ``a^-1 b``), ``(...)``, in [0, pi].

    ``2 atan2(|xyz|, |w|)``: accurate near 0 and independent of the quaternions' norm
    (``2 arccos(w)`` reads a float32 round trip's norm error of 1e-7 as 0.05 degrees).
    """
    a = _as_float(a)
    if b is not None:
        a = quat_mul(quat_conj(a), b)
    return 2.0 * np.arctan2(np.linalg.norm(a[..., 1:], axis=-1), np.abs(a[..., 0]))


def quat_yaw(q: ArrayLike) -> FloatArray:
    """Heading angle about +Y in radians, ``(...)``: the direction the rotated +Z points."""
    f = quat_rotate(q, np.array([0.0, 0.0, 1.0]))
    return np.arctan2(f[..., 0], f[..., 2])


def quat_from_yaw(yaw: ArrayLike) -> FloatArray:
    """Rotations about +Y by ``yaw (...)`` radians, ``(..., 4)``."""
    yaw = _as_float(yaw)
    q = np.zeros((*yaw.shape, 4), dtype=yaw.dtype)
    q[..., 0] = np.cos(0.5 * yaw)
    q[..., 2] = np.sin(0.5 * yaw)
    return q

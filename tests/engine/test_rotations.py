"""Properties of engine/rotations.py: conversions, composition, continuity, shapes."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from posecast.engine.core import rotations as R

DTYPES = (np.float32, np.float64)
TOL = {np.float32: 2e-3, np.float64: 1e-9}

_angle = st.floats(-np.pi, np.pi, allow_nan=False, width=64)
_unit_ball = st.floats(-1.0, 1.0, allow_nan=False, width=64)


@st.composite
def quats(draw: st.DrawFn, n: int = 8) -> np.ndarray:
    """``(n, 4)`` random unit quaternions (components drawn, then normalised)."""
    q = draw(arrays(np.float64, (n, 4), elements=_unit_ball))
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(norm > 0.1, q, np.array([1.0, 0.0, 0.0, 0.0]))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


@st.composite
def eulers(draw: st.DrawFn, n: int = 8) -> np.ndarray:
    """``(n, 3)`` Euler angles, the middle one away from gimbal lock (|b| < 80 deg)."""
    a = draw(arrays(np.float64, (n, 3), elements=_angle))
    a[:, 1] *= np.deg2rad(80.0) / np.pi
    return a


def _axis_matrix(axis: str, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    if axis == "X":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "Y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _same_rotation(a: Any, b: Any, tol: float) -> bool:
    """Quaternions ``a`` and ``b`` (..., 4) are the same rotation (q and -q)."""
    d = np.abs(np.sum(np.asarray(a, np.float64) * np.asarray(b, np.float64), axis=-1))
    return bool(np.all(d > 1.0 - tol))


# --------------------------------------------------------------------------- Euler angles


@pytest.mark.parametrize("order", R.EULER_ORDERS)
def test_euler_convention_is_intrinsic_product_of_axis_matrices(order: str) -> None:
    a = np.array([0.3, -0.7, 1.9])
    expected = _axis_matrix(order[0], a[0]) @ _axis_matrix(order[1], a[1])
    expected = expected @ _axis_matrix(order[2], a[2])
    np.testing.assert_allclose(R.matrix_from_euler(a, order), expected, atol=1e-12)


@pytest.mark.parametrize("order", R.EULER_ORDERS)
@pytest.mark.parametrize("dtype", DTYPES)
@settings(max_examples=40, deadline=None)
@given(a=eulers())
def test_euler_quat_round_trip(order: str, dtype: Any, a: np.ndarray) -> None:
    a = a.astype(dtype)
    q = R.quat_from_euler(a, order)
    assert q.dtype == dtype
    back = R.euler_from_quat(q, order)
    assert back.dtype == dtype
    # Angles come back up to 2*pi (the drawn range is closed at +-pi).
    diff = np.angle(np.exp(1j * (back.astype(np.float64) - a.astype(np.float64))))
    np.testing.assert_allclose(diff, 0.0, atol=TOL[dtype] * 5)


@pytest.mark.parametrize("order", R.EULER_ORDERS)
@pytest.mark.parametrize("dtype", DTYPES)
@settings(max_examples=40, deadline=None)
@given(q=quats())
def test_quat_euler_quat_same_rotation_even_at_gimbal_lock(
    order: str, dtype: Any, q: np.ndarray
) -> None:
    # Half the batch exactly at gimbal lock: middle angle +-90 degrees.
    locked = R.quat_from_euler(np.array([[0.4, np.pi / 2, -1.1], [2.0, -np.pi / 2, 0.3]]), order)
    q = np.concatenate([q, locked]).astype(dtype)
    back = R.quat_from_euler(R.euler_from_quat(q, order), order)
    assert _same_rotation(back, q, TOL[dtype])


# --------------------------------------------------------------------------- matrices, exp maps


@pytest.mark.parametrize("dtype", DTYPES)
@settings(max_examples=60, deadline=None)
@given(q=quats())
def test_matrix_quat_round_trip(dtype: Any, q: np.ndarray) -> None:
    q = q.astype(dtype)
    m = R.matrix_from_quat(q)
    assert m.shape == (8, 3, 3) and m.dtype == dtype
    np.testing.assert_allclose(m @ np.swapaxes(m, -1, -2), np.broadcast_to(np.eye(3), m.shape),
                               atol=TOL[dtype])  # fmt: skip
    np.testing.assert_allclose(np.linalg.det(m.astype(np.float64)), 1.0, atol=TOL[dtype])
    back = R.quat_from_matrix(m)
    assert back.dtype == dtype and np.all(back[..., 0] >= 0)
    assert _same_rotation(back, q, TOL[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
@settings(max_examples=60, deadline=None)
@given(q=quats())
def test_expmap_quat_round_trip(dtype: Any, q: np.ndarray) -> None:
    q = q.astype(dtype)
    r = R.expmap_from_quat(q)
    assert r.dtype == dtype
    assert np.all(np.linalg.norm(r, axis=-1) <= np.pi + 1e-5)
    assert _same_rotation(R.quat_from_expmap(r), q, TOL[dtype])
    np.testing.assert_allclose(R.matrix_from_expmap(r), R.matrix_from_quat(q), atol=TOL[dtype] * 5)


@settings(max_examples=60, deadline=None)
@given(r=arrays(np.float64, (8, 3), elements=st.floats(-1.8, 1.8, allow_nan=False)))
def test_quat_expmap_round_trip_inside_pi(r: np.ndarray) -> None:
    # |r| <= 1.8 * sqrt(3) < pi: the exp map is unique there.
    np.testing.assert_allclose(R.expmap_from_quat(R.quat_from_expmap(r)), r, atol=1e-9)
    np.testing.assert_allclose(R.expmap_from_matrix(R.matrix_from_expmap(r)), r, atol=1e-7)


def test_expmap_tiny_angles_are_accurate() -> None:
    r = np.array([[1e-9, 0.0, 0.0], [0.0, 3e-5, -2e-5], [0.0, 0.0, 0.0]])
    q = R.quat_from_expmap(r)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-15)
    np.testing.assert_allclose(R.expmap_from_quat(q), r, atol=1e-15)


# --------------------------------------------------------------------------- composition


@pytest.mark.parametrize("dtype", DTYPES)
@settings(max_examples=60, deadline=None)
@given(a=quats(), b=quats(), v=arrays(np.float64, (8, 3), elements=_unit_ball))
def test_quat_mul_and_rotate_match_matrices(
    dtype: Any, a: np.ndarray, b: np.ndarray, v: np.ndarray
) -> None:
    a, b, v = a.astype(dtype), b.astype(dtype), v.astype(dtype)
    ab = R.quat_mul(a, b)
    assert ab.dtype == dtype
    np.testing.assert_allclose(
        R.matrix_from_quat(ab), R.matrix_from_quat(a) @ R.matrix_from_quat(b), atol=TOL[dtype]
    )
    mv = (R.matrix_from_quat(a) @ v[..., None])[..., 0]
    np.testing.assert_allclose(R.quat_rotate(a, v), mv, atol=TOL[dtype])
    # apply b, then a
    np.testing.assert_allclose(
        R.quat_rotate(ab, v), R.quat_rotate(a, R.quat_rotate(b, v)), atol=TOL[dtype]
    )
    np.testing.assert_allclose(
        R.quat_mul(a, R.quat_inv(a)), R.quat_identity((8,), dtype), atol=TOL[dtype]
    )


def test_batched_equals_one_by_one() -> None:
    rng = np.random.default_rng(3)
    a = rng.uniform(-np.pi, np.pi, (4, 5, 3))
    batched = R.quat_from_euler(a, "ZXY")
    for i in range(4):
        for j in range(5):
            np.testing.assert_array_equal(batched[i, j], R.quat_from_euler(a[i, j], "ZXY"))


@settings(max_examples=80, deadline=None)
@given(
    u=arrays(np.float64, (6, 3), elements=_unit_ball),
    v=arrays(np.float64, (6, 3), elements=_unit_ball),
)
def test_quat_between_maps_u_onto_v(u: np.ndarray, v: np.ndarray) -> None:
    ok = (np.linalg.norm(u, axis=-1) > 1e-3) & (np.linalg.norm(v, axis=-1) > 1e-3)
    u, v = u[ok], v[ok]
    # include exactly opposite and identical pairs, along and off the axes
    u = np.concatenate([u, [[1.0, 0, 0], [0, 2.0, 0], [0.3, -0.2, 0.9], [0, 0, 1.0]]])
    v = np.concatenate([v, [[-1.0, 0, 0], [0, -1.0, 0], [-0.6, 0.4, -1.8], [0, 0, 3.0]]])
    q = R.quat_between(u, v)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    got = R.quat_rotate(q, u / np.linalg.norm(u, axis=-1, keepdims=True))
    # near-opposite pairs: the error is at most sqrt(eps) ~ 1.5e-8
    np.testing.assert_allclose(got, v / np.linalg.norm(v, axis=-1, keepdims=True), atol=1e-7)


def test_quat_between_keeps_float32_for_opposite_vectors() -> None:
    u = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=np.float32)
    q = R.quat_between(u, -u)
    assert q.dtype == np.float32
    np.testing.assert_allclose(R.quat_rotate(q, u), -u, atol=1e-6)


def test_quat_pow_and_slerp() -> None:
    q = R.quat_from_axis_angle(np.array([0.0, 0.6, 0.8]), 1.2)
    np.testing.assert_allclose(R.quat_angle(R.quat_pow(q, 0.25)), 0.3, atol=1e-12)
    half = R.quat_slerp(R.quat_identity(), q, 0.5)
    np.testing.assert_allclose(R.quat_mul(half, half), q, atol=1e-12)


# --------------------------------------------------------------------------- continuity


def test_expmap_unwrap_removes_2pi_jumps_about_a_fixed_axis() -> None:
    axis = np.array([0.0, 0.0, 1.0])
    angles = np.linspace(0.0, 4 * np.pi, 101)
    r = R.expmap_from_quat(R.quat_from_axis_angle(axis, angles))  # principal: jumps at pi
    assert np.max(np.abs(np.diff(r[:, 2]))) > 6.0
    u = R.expmap_unwrap(r)
    np.testing.assert_allclose(u[:, 2], angles, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(
    start=quats(n=1),
    steps=arrays(np.float64, (60, 3), elements=st.floats(-0.15, 0.15, allow_nan=False)),
)
def test_expmap_unwrap_picks_the_nearest_equivalent_and_keeps_rotations(
    start: np.ndarray, steps: np.ndarray
) -> None:
    # A random walk of rotations that passes through angle pi (where the principal
    # exp map flips to the opposite side) many times.
    q = [start[0]]
    for s in steps:
        q.append(R.quat_mul(q[-1], R.quat_from_expmap(s + np.array([0.0, 0.35, 0.0]))))
    qs = np.array(q)
    r = R.expmap_from_quat(qs)
    u = R.expmap_unwrap(r[:, None, :], axis=0)[:, 0]
    assert _same_rotation(R.quat_from_expmap(u), qs, 1e-9)
    # Every frame is the equivalent vector r + 2*pi*k*r/|r| nearest the previous one.
    theta = np.linalg.norm(r[1:], axis=-1, keepdims=True)
    axis = r[1:] / np.maximum(theta, 1e-12)
    ks = np.arange(-4, 5)[:, None, None]
    cands = axis[None] * (theta[None] + 2 * np.pi * ks)  # (9, F-1, 3)
    d_cands = np.linalg.norm(cands - u[None, :-1], axis=-1).min(axis=0)
    d_got = np.linalg.norm(u[1:] - u[:-1], axis=-1)
    assert np.all(d_got <= d_cands + 1e-9)
    assert np.all(d_got <= np.linalg.norm(r[1:] - u[:-1], axis=-1) + 1e-9)


def test_quat_fix_makes_neighbours_agree_in_sign() -> None:
    q = R.quat_from_axis_angle(np.array([1.0, 0.0, 0.0]), np.linspace(0, 6, 50))
    flipped = q * np.where(np.arange(50) % 3 == 0, -1.0, 1.0)[:, None]
    fixed = R.quat_fix(flipped)
    assert np.all(np.sum(fixed[1:] * fixed[:-1], axis=-1) > 0)
    assert _same_rotation(fixed, q, 1e-12)


# --------------------------------------------------------------------------- shapes


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (
            lambda: R.quat_normalize(np.zeros((2, 3))),
            r"q must have shape \(\.\.\., 4\), got \(2, 3\)",
        ),
        (lambda: R.quat_from_expmap(np.zeros(4)), r"r must have shape \(\.\.\., 3\), got \(4,\)"),
        (lambda: R.expmap_from_quat(np.zeros((5, 3))), r"q must have shape \(\.\.\., 4\)"),
        (lambda: R.matrix_from_quat(np.zeros(3)), r"q must have shape \(\.\.\., 4\)"),
        (lambda: R.quat_from_matrix(np.zeros((4, 4))), r"m must have shape \(\.\.\., 3, 3\)"),
        (lambda: R.quat_from_euler(np.zeros(2), "XYZ"), r"angles must have shape \(\.\.\., 3\)"),
        (lambda: R.quat_from_euler(np.zeros(3), "XXY"), r"Euler order must be one of"),
        (lambda: R.expmap_unwrap(np.zeros((4, 2))), r"r must have shape \(\.\.\., 3\)"),
        (lambda: R.quat_fix(np.zeros((4, 3))), r"q must have shape \(\.\.\., 4\)"),
    ],
)
def test_shape_errors(call: Any, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        call()


def test_integer_input_is_promoted_to_float64() -> None:
    assert R.quat_from_euler(np.array([0, 0, 0]), "XYZ").dtype == np.float64
    np.testing.assert_array_equal(R.quat_normalize(np.zeros(4)), [1.0, 0.0, 0.0, 0.0])

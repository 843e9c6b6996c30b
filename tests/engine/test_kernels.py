"""The crowd's pose pipeline: the numba backend against the numpy reference, backend choice,
and the pieces the fast path relies on (IK without a second FK, the compiled noise)."""

from __future__ import annotations

import numpy as np
import pytest

from posecast.engine.core import rotations as R
from posecast.engine.core.ik import LEG_JOINTS, leg_fk, solve_legs, two_joint_ik
from posecast.engine.core.noise import fractal1d
from posecast.engine.core.skeleton import NUM_JOINTS
from posecast.engine.database.motiondb import MotionDB
from posecast.engine.idle import kernels
from posecast.engine.idle.crowd import Crowd, Overlay
from posecast.engine.idle.kernels import compiled as KN
from posecast.engine.idle.kernels import reference as K
from posecast.engine.idle.kernels import types as T
from posecast.engine.idle.library import IdleLibrary, build_library
from posecast.engine.idle.profile import Profile


@pytest.fixture(scope="module")
def lib(starter_db: MotionDB) -> IdleLibrary:
    return build_library(starter_db)


def _crowd(db: MotionDB, lib: IdleLibrary, backend: str) -> Crowd:
    c = Crowd(db, library=lib, backend=backend)
    profiles = [Profile(), Profile(pause_min=0.3, pause_offset=0.5, supplemental_rate=0.5),
                Profile(speed=1.3, blend_time=0.8), Profile(noise_amplitude=2.0),
                Profile(sway=0.4, foot_motion=0.005, individuality=1.0)]  # fmt: skip
    rng = np.random.default_rng(4)
    for i in range(12):
        e = rng.uniform(-0.8, 0.8, size=2)
        c.add(50 + i, profiles[i % 5], emotion=(e[0], e[1]), position=(1.5 * i, 0.0, -i),
              heading=0.5 * i - 2.0, lod=int(i % 5 == 4))  # fmt: skip
    return c


def test_numba_backend_gives_the_numpy_reference_poses(
    starter_db: MotionDB, lib: IdleLibrary
) -> None:
    ref, fast = _crowd(starter_db, lib, "numpy"), _crowd(starter_db, lib, "numba")
    assert (ref.backend, fast.backend) == ("numpy", "numba")
    g = np.zeros((3, NUM_JOINTS, 3))
    g[:, 18] = [0.0, 0.3, 1.2]
    g[:, 10] = [0.4, 0.0, 0.0]
    w = np.zeros((3, NUM_JOINTS))
    w[:, 18], w[:, 10] = 0.8, 0.5
    fades = 0
    for t in range(1, 500):
        ov = Overlay(np.array([1, 5, 9]), g, w) if 100 <= t < 300 else None
        if t == 200:
            for c in (ref, fast):
                c.set_emotion(2, -0.9, -0.2)
                c.request_shift(3, (int(c.category[3]) + 1) % 3, t)
        a, b = ref.step(t, ov), fast.step(t, ov)
        fades += int(np.sum(t - ref.blend_start[a.slots] < ref.blend_ticks[a.slots]))
        np.testing.assert_array_equal(a.slots, b.slots)
        dq = np.abs(a.rotations - b.rotations)
        assert np.minimum(dq, np.abs(a.rotations + b.rotations)).max() < 2e-6, t
        np.testing.assert_allclose(a.expmap, b.expmap, atol=4e-6)
        np.testing.assert_allclose(a.root_pos, b.root_pos, atol=4e-6)
        np.testing.assert_allclose(a.feet, b.feet, atol=4e-6)
    assert fades > 500  # the cross-fade path ran many times
    for name in ("next_event", "category", "phase"):
        np.testing.assert_array_equal(getattr(ref, name), getattr(fast, name))


def test_backend_choice_and_errors(starter_db: MotionDB, lib: IdleLibrary) -> None:
    # the choice is the caller's (Settings.engine_backend in the service): no environment
    assert kernels.numba_available()
    assert kernels.backend("auto").name == "numba"
    assert kernels.backend().name == "numba"
    assert kernels.backend("numpy") is K.NUMPY
    assert kernels.backend("numpy", wide_vectors=False) is K.NUMPY  # numpy has no vectors
    with pytest.raises(ValueError, match="engine backend must be one of"):
        kernels.backend("gpu")
    c = Crowd(starter_db, library=lib, backend="numpy", wide_vectors=False)
    assert c.backend == "numpy" and c.kernels is K.NUMPY


def test_solve_legs_ankles_are_where_forward_kinematics_puts_them() -> None:
    rng = np.random.default_rng(0)
    n = 200
    root = np.column_stack([rng.normal(0, 0.05, n), 0.9 + rng.normal(0, 0.03, n),
                            rng.normal(0, 0.05, n)])  # fmt: skip
    q_root = R.quat_from_expmap(rng.normal(0, 0.15, (n, 3)))
    leg = R.quat_from_expmap(rng.normal(0, 0.3, (n, 2, 3, 3)))
    glob, pos = leg_fk(root, q_root, leg)
    target = pos[:, :, 2] + rng.normal(0, 0.05, (n, 2, 3))
    weight = rng.uniform(0, 1, (n, 2))
    new_leg, ankle = solve_legs(glob, pos, q_root, target, weight)
    np.testing.assert_allclose(two_joint_ik(glob, pos, leg, target, weight), new_leg, atol=1e-12)
    _, pos2 = leg_fk(root, q_root, new_leg)
    np.testing.assert_allclose(pos2[:, :, 2], ankle, atol=1e-9)
    # weight 1 and a reachable target: the ankle arrives
    near = pos[:, :, 2] + np.array([0.02, 0.03, 0.0])
    _, ankle1 = solve_legs(glob, pos, q_root, near, np.ones((n, 2)))
    ok = np.linalg.norm(near - pos[:, :, 0], axis=-1) < 0.75  # inside the soft reach (0.795)
    assert ok.sum() > 20
    np.testing.assert_allclose(ankle1[ok], near[ok], atol=1e-9)
    assert LEG_JOINTS.shape == (2, 3)


@pytest.mark.parametrize("n", [64, 2500])  # 2,500: more than one block of the scratch
def test_compiled_noise_equals_the_reference(n: int) -> None:
    rng = np.random.default_rng(1)
    k = 12
    freq = (0.25 * np.sqrt(np.arange(1, k + 1))).astype(np.float32)
    speed = rng.uniform(0.5, 2.0, n)
    phase = rng.uniform(0, 1e4, (n, k))
    amp = rng.uniform(0, 0.1, (n, k))
    ref = np.empty((n, k), np.float32)
    fast = np.empty((n, k), np.float32)
    for t in (0.0, 1.7, 123.456, *np.linspace(0.0, 900.0, 41)):  # any fused multiply-add
        K.noise_coefficients(t, freq, speed, phase, amp, ref)  # would show somewhere
        KN.noise_coefficients(t, freq, speed, phase, amp, fast)
        np.testing.assert_array_equal(ref, fast)
        x = t * freq.astype(np.float64)[None] * speed[:, None] + phase
        np.testing.assert_allclose(ref, (fractal1d(x) * amp).astype(np.float32))
    strided = np.zeros((n, k + 3), np.float32)[:, 1 : k + 1]  # not contiguous
    KN.noise_coefficients(1.7, freq, speed, phase, amp, strided)
    K.noise_coefficients(1.7, freq, speed, phase, amp, ref)
    np.testing.assert_array_equal(strided, ref)


def test_compiled_sin_cos_and_quaternions_match_numpy() -> None:
    x = np.concatenate([np.linspace(-40.0, 40.0, 20001), [0.0, 1e-9, np.pi / 4, np.pi]])
    sc = np.array([KN._sin_cos(float(v)) for v in x])
    np.testing.assert_allclose(sc[:, 0], np.sin(x), atol=4e-16 * 64)
    np.testing.assert_allclose(sc[:, 1], np.cos(x), atol=4e-16 * 64)
    # the float32 sine and cosine of the quaternion stage: within 2 float32 ulp
    x32 = x.astype(np.float32)
    sc32 = np.array([KN._sin_cos_f32(v) for v in x32])
    want = np.stack([np.sin(x32.astype(np.float64)), np.cos(x32.astype(np.float64))], axis=1)
    np.testing.assert_allclose(sc32, want, atol=2.5e-7)
    e = np.random.default_rng(2).normal(0, 1.5, (5000, 3)).astype(np.float32)
    e[:6] = [[0, 0, 0], [1e-6, 0, 0], [0, 3.0, 0], [0, 0, 2 * np.pi], [7.0, -2.0, 1.0],
             [0, 9e-4, 0]]  # fmt: skip
    q = np.empty((e.shape[0], 4), np.float32)
    KN._quats(e.reshape(-1), q.reshape(-1))
    np.testing.assert_allclose(q, R.quat_from_expmap(e.astype(np.float64)), atol=6e-7)


def test_style_weights_are_the_normalised_gaussian_kernel() -> None:
    rng = np.random.default_rng(3)
    e = rng.uniform(-1, 1, (500, 2))
    pts = rng.uniform(-1, 1, (13, 2))
    strength = rng.uniform(0, 1, 500)
    s2 = 2 * T.STYLE_SIGMA**2
    k = np.exp(-np.sum((e[:, None, :] - pts[None]) ** 2, axis=-1) / s2)
    k0 = np.exp(-np.sum(e**2, axis=-1) / s2)[:, None]
    want = k / (k0 + k.sum(axis=1, keepdims=True)) * strength[:, None]
    np.testing.assert_allclose(K.style_weights(e, pts, strength), want, rtol=1e-12, atol=1e-15)


def test_compiled_atan2_matches_libm() -> None:
    import math

    rng = np.random.default_rng(5)
    y = rng.standard_normal(5000) * 10.0 ** rng.uniform(-8, 4, 5000)
    x = rng.standard_normal(5000) * 10.0 ** rng.uniform(-8, 4, 5000)
    pairs = [*zip(y.tolist(), x.tolist(), strict=True), (0.0, 1.0), (1.0, 0.0), (0.0, -1.0),
             (-1.0, 0.0), (0.0, 0.0), (1e-300, 1.0), (1.0, 1.0), (-3.0, -3.0)]  # fmt: skip
    for a, b in pairs:
        assert abs(KN._atan2(a, b) - math.atan2(a, b)) <= 4.5e-16 * max(1.0, abs(math.atan2(a, b)))
        if a >= 0 and b >= 0 and (a, b) != (0.0, 0.0):
            assert abs(KN._atan2_pos(a, b) - math.atan2(a, b)) <= 2.3e-16 * 4

"""The vectorized numba pose kernel: chunk splitting, the branch-free maths against numpy,
and the model constants read at every call (numba's on-disk cache cannot freeze them)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from posecast.engine.core import ik
from posecast.engine.core import rotations as R
from posecast.engine.database.motiondb import MotionDB
from posecast.engine.idle.crowd import Crowd, Poses
from posecast.engine.idle.kernels import compiled as KN
from posecast.engine.idle.kernels import types as T
from posecast.engine.idle.library import IdleLibrary, build_library
from posecast.engine.idle.profile import Profile


@pytest.fixture(scope="module")
def lib(starter_db: MotionDB) -> IdleLibrary:
    return build_library(starter_db)


def _run(db: MotionDB, lib: IdleLibrary, backend: str, n: int, ticks: int) -> list[Poses]:
    c = Crowd(db, library=lib, backend=backend, capacity=n)
    rng = np.random.default_rng(11)
    for i in range(n):
        e = rng.uniform(-0.8, 0.8, size=2)
        c.add(i, Profile(blend_time=0.3 + 0.1 * (i % 5)), emotion=(e[0], e[1]),
              position=(0.7 * i, 0.0, 0.0), heading=0.3 * i)  # fmt: skip
    return [c.step(t) for t in range(1, ticks + 1)]


def _assert_same(a: list[Poses], b: list[Poses]) -> None:
    for pa, pb in zip(a, b, strict=True):
        dq = np.abs(pa.rotations - pb.rotations)
        # (3e-6: the default profile's posture noise is three times the old one's, so are
        # its exp maps' float32 roundings)
        assert np.minimum(dq, np.abs(pa.rotations + pb.rotations)).max() < 3e-6, pa.tick
        np.testing.assert_allclose(pa.expmap, pb.expmap, atol=6e-6)
        # scene positions hundreds of metres out: float32 rounding (1-2 ulp) on top
        np.testing.assert_allclose(pa.root_pos, pb.root_pos, atol=4e-6, rtol=2.5e-7)
        np.testing.assert_allclose(pa.feet, pb.feet, atol=4e-6, rtol=2.5e-7)


def test_chunks_bigger_than_the_compiled_rows_are_split(
    starter_db: MotionDB, lib: IdleLibrary, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a crowd of 1,300 in one chunk: the kernel runs it as 1,024 + 276 (and leg blocks
    # of 256), with cross-fades and planted feet in both parts
    monkeypatch.setattr(T, "CHUNK", 4096)
    ref = _run(starter_db, lib, "numpy", 1300, 40)
    fast = _run(starter_db, lib, "numba", 1300, 40)
    _assert_same(ref, fast)
    assert KN.ROWS < 1300


def test_model_constants_are_read_at_every_call(
    starter_db: MotionDB, lib: IdleLibrary, monkeypatch: pytest.MonkeyPatch
) -> None:
    base = _run(starter_db, lib, "numba", 24, 120)
    monkeypatch.setattr(ik, "SOFT_REACH", 0.9)
    monkeypatch.setattr(ik, "POLE_FORWARD", 0.4)
    monkeypatch.setattr(ik, "_OFF", ik._OFF * 1.05)
    monkeypatch.setattr(T, "MAX_REACH", 0.97)
    monkeypatch.setattr(T, "RELOCK_DISTANCE", 0.05)
    monkeypatch.setattr(T, "IK_RAMP", 0.1)
    p, legs = KN.model_constants(0.5)
    assert p[:5].tolist() == [0.9, 0.4, 0.97, 0.05, 5.0]
    np.testing.assert_array_equal(p[5:].reshape(2, 3, 3), ik._OFF)
    np.testing.assert_array_equal(legs, ik.LEG_JOINTS)
    ref = _run(starter_db, lib, "numpy", 24, 120)
    fast = _run(starter_db, lib, "numba", 24, 120)
    _assert_same(ref, fast)
    # the changed constants matter: the legs and feet moved
    moved = max(float(np.abs(a.feet - b.feet).max()) for a, b in zip(base, fast, strict=True))
    assert moved > 1e-3


def test_branch_free_maths_matches_numpy() -> None:
    rng = np.random.default_rng(6)
    x = np.concatenate([-np.geomspace(1e-12, 700.0, 3000), [0.0, -1e-300, -745.0, -1e4]])
    got = np.array([KN._exp_neg(float(v)) for v in x])
    want = np.exp(np.maximum(x, -700.0))
    np.testing.assert_allclose(got, want, rtol=4e-16, atol=0.0)
    assert KN._exp_neg(3.0) == 1.0  # clamped to [-700, 0]
    q = R.quat_from_expmap(rng.normal(0, 1.2, (2000, 3)))
    q[:4] = [[1, 0, 0, 0], [-1, 0, 0, 0], [0, 1, 0, 0], [np.cos(1e-8), np.sin(1e-8), 0, 0]]
    e = np.array([KN._expmap_from_quat(*map(float, v)) for v in q])
    np.testing.assert_allclose(e, R.expmap_from_quat(q), atol=2e-15)
    u, v = rng.normal(0, 1, (2, 2000, 3))
    u[:3] = [[1, 0, 0], [0, 2, 0], [0.3, -0.2, 0.9]]
    v[:3] = -u[:3]  # opposite: a half turn about an axis perpendicular to u
    iu = 1.0 / np.linalg.norm(u, axis=1)
    iv = 1.0 / np.linalg.norm(v, axis=1)
    arc: Any = KN._arc
    arcs = np.array([arc(*u[i], *v[i], iu[i], iv[i]) for i in range(u.shape[0])])
    np.testing.assert_allclose(np.linalg.norm(arcs, axis=1), 1.0, atol=1e-15)
    turned = R.quat_rotate(arcs, u * iu[:, None])
    np.testing.assert_allclose(turned, v * iv[:, None], atol=1e-12)
    np.testing.assert_allclose(arcs[3:], R.quat_between(u[3:], v[3:]), atol=1e-13)
    assert math.isclose(abs(arcs[0, 0]), 0.0, abs_tol=1e-15)


def test_kernel_q16_words_are_the_protocol_packers(starter_db: MotionDB, lib: IdleLibrary) -> None:
    """The words the kernel writes beside its rotations are ``pack_wxyz``'s, bit for bit,
    and a frame built from them has the same bytes as one packed by the protocol."""
    from posecast_protocol import encode_frame
    from posecast_protocol.quaternions import pack_wxyz

    poses = _run(starter_db, lib, "numba", 300, 30)
    for p in poses:
        assert p.q16 is not None and p.q16.shape == (300, p.rotations.shape[1], 3)
        np.testing.assert_array_equal(p.q16.reshape(-1, 3), pack_wxyz(p.rotations))
    p = poses[-1]
    assert encode_frame(7, 1.5, 2, p.slots, p.root_pos, p.rotations, rotations_q16=p.q16) == \
        encode_frame(7, 1.5, 2, p.slots, p.root_pos, p.rotations)  # fmt: skip
    assert _run(starter_db, lib, "numpy", 3, 2)[-1].q16 is None


def test_pack_q16_edge_quaternions() -> None:
    """Ties between the largest components, negative and signed-zero components, half
    turns, rounding ties: the compiled packer's words are the protocol packer's."""
    from posecast_protocol.quaternions import Q16_STEPS, pack_wxyz

    h = math.sqrt(0.5)
    vals = [0.0, -0.0, 1.0, -1.0, 0.5, -0.5, h, -h]
    grid = np.array(np.meshgrid(vals, vals, vals, vals, indexing="ij")).reshape(4, -1).T
    unit = grid[np.abs(np.linalg.norm(grid, axis=1) - 1.0) < 1e-6]
    rng = np.random.default_rng(3)
    rand = rng.normal(size=(50_000, 4)) * [4.0, 1.0, 1.0, 1.0]
    rand /= np.linalg.norm(rand, axis=1, keepdims=True)
    v = (np.arange(-16383, 16383) + 0.5) / (Q16_STEPS * np.sqrt(2.0))
    ties = np.stack([np.full_like(v, -0.8), v, 0.5 * v, -0.3 * v], axis=1)
    for q in (unit, rand, ties, rand[:, [1, 0, 3, 2]]):
        q = q.astype(np.float32)[:, None, :]
        np.testing.assert_array_equal(KN.pack_q16(q).reshape(-1, 3), pack_wxyz(q))


def test_vector_width_is_chosen_once_before_compiling(
    monkeypatch: pytest.MonkeyPatch, starter_db: MotionDB, lib: IdleLibrary
) -> None:
    import numba
    from llvmlite import binding as ll

    from posecast.engine.idle import kernels
    from posecast.engine.idle.kernels import target

    # importing compiled made the default choice (wide vectors on) before compiling
    assert target.configured()
    assert kernels.backend("numba", wide_vectors=True) is KN.BACKEND
    with pytest.raises(ValueError, match="chosen once per process"):
        kernels.backend("numba", wide_vectors=False)
    with pytest.raises(ValueError, match="chosen once per process"):
        Crowd(starter_db, library=lib, backend="numba", wide_vectors=False)

    def fresh(features: str | None) -> None:  # a process that has not chosen yet
        monkeypatch.setattr(target, "_chosen", None)
        monkeypatch.setattr(target, "_features", None)
        monkeypatch.setattr(numba.config, "CPU_FEATURES", features)

    fresh("+avx2")  # the user's NUMBA_CPU_FEATURES wins
    assert target.configure(wide_vectors=True) is None and numba.config.CPU_FEATURES == "+avx2"
    assert not target.wide_vectors()
    fresh(None)
    assert target.configure(wide_vectors=False) is None and numba.config.CPU_FEATURES is None
    assert not target.wide_vectors() and target.configure(wide_vectors=False) is None
    fresh(None)
    host = ll.get_host_cpu_features().flatten()
    got = target.configure(wide_vectors=True)
    if "+avx512f" in host.split(","):
        assert got == host + ",-prefer-256-bit" == numba.config.CPU_FEATURES
        assert target.wide_vectors()
    else:
        assert got is None and numba.config.CPU_FEATURES is None

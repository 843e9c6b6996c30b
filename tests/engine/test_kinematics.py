"""engine/kinematics.py: forward kinematics, batched over leading axes."""

from __future__ import annotations

import numpy as np
import pytest

from posecast.engine.core import rotations as R
from posecast.engine.core.kinematics import (
    canonical_end_positions,
    check_parents,
    depth_levels,
    end_positions,
    fk_canonical,
    forward_kinematics,
    local_from_global,
)
from posecast.engine.core.skeleton import CANONICAL

NC = CANONICAL.num_joints


def test_rest_pose_matches_the_skeleton() -> None:
    q = R.quat_identity((NC,))
    g, p = fk_canonical(np.array([0.0, 0.95, 0.0]), q)
    lift = np.array([0.0, 0.95, 0.0])
    np.testing.assert_allclose(p, CANONICAL.rest_positions() + lift, atol=1e-12)
    np.testing.assert_array_equal(g, q)
    tips = canonical_end_positions(g, p)
    head = CANONICAL.index["skullbase"]
    np.testing.assert_allclose(tips[head], p[head] + [0.0, 0.18, 0.0])


def test_two_bone_chain_by_hand() -> None:
    parents = np.array([-1, 0, 1])
    offsets = np.array([[9.0, 9.0, 9.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]])  # root's ignored
    quarter = R.quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), np.pi / 2)  # x -> y
    q = np.stack([quarter, quarter, R.quat_identity()])
    g, p = forward_kinematics(parents, offsets, np.array([0.0, 0.0, 1.0]), q)
    # joint 1: root + Rz90 (1,0,0) = (0,1,1); joint 2: + Rz180 (0,2,0) = (0,-1,1)
    np.testing.assert_allclose(p, [[0, 0, 1], [0, 1, 1], [0, -1, 1]], atol=1e-12)
    np.testing.assert_allclose(R.quat_angle(g[2]), np.pi, atol=1e-12)
    tip = end_positions(np.array([[0, 0, 0], [0, 0, 0], [3.0, 0, 0]]), g, p)
    np.testing.assert_allclose(tip[2], [-3, -1, 1], atol=1e-12)


def test_batched_equals_one_by_one_and_keeps_float32() -> None:
    rng = np.random.default_rng(0)
    q = R.quat_from_expmap(rng.normal(0, 1, (3, 4, NC, 3))).astype(np.float32)
    root = rng.normal(0, 1, (3, 4, 3)).astype(np.float32)
    g, p = fk_canonical(root, q)
    assert g.dtype == np.float32 and p.dtype == np.float32
    assert g.shape == (3, 4, NC, 4) and p.shape == (3, 4, NC, 3)
    for i in range(3):
        for k in range(4):
            g1, p1 = fk_canonical(root[i, k], q[i, k])
            np.testing.assert_allclose(g[i, k], g1, atol=1e-6)
            np.testing.assert_allclose(p[i, k], p1, atol=1e-6)


def test_per_frame_offsets_and_local_from_global_inverts() -> None:
    rng = np.random.default_rng(1)
    q = R.quat_from_expmap(rng.normal(0, 1, (5, NC, 3)))
    offs = CANONICAL.offsets[None] * rng.uniform(0.5, 1.5, (5, NC, 1))
    g, p = forward_kinematics(CANONICAL.parents, offs, np.zeros((5, 3)), q)
    bone = np.linalg.norm(p[:, 1:] - p[:, CANONICAL.parents[1:]], axis=-1)
    np.testing.assert_allclose(bone, np.linalg.norm(offs[:, 1:], axis=-1), atol=1e-12)
    back = local_from_global(CANONICAL.parents, g)
    assert float(np.max(R.quat_angle(back, q))) < 1e-6


def test_depth_levels() -> None:
    levels = depth_levels(CANONICAL.parents)
    assert levels[0].tolist() == [0]
    assert sorted(np.concatenate(levels).tolist()) == list(range(NC))
    assert len(levels) == 10  # root, vl5, vl1, vt10, vt6, vt1, clavicle, shoulder, elbow, wrist


@pytest.mark.parametrize(
    ("parents", "match"),
    [
        (np.array([0, 0]), r"parents\[0\] must be -1"),
        (np.array([-1, 1]), r"parents\[1\] = 1 must lie in \[0, 1\)"),
        (np.array([-1, -1]), r"parents\[1\] = -1 must lie in \[0, 1\)"),
        (np.array([], dtype=int), r"non-empty \(J,\) integer array"),
        (np.array([-1.0, 0.0]), r"integer array"),
    ],
)
def test_bad_parents(parents: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        check_parents(parents)


def test_shape_errors() -> None:
    q = R.quat_identity((2, NC))
    with pytest.raises(ValueError, match=r"local_quats must have shape \(\.\.\., 25, 4\)"):
        fk_canonical(np.zeros((2, 3)), q[:, :5])
    with pytest.raises(ValueError, match=r"root_pos must have shape \(2, 3\), got \(3,\)"):
        fk_canonical(np.zeros(3), q)
    with pytest.raises(ValueError, match=r"offsets must have shape \(\.\.\., 25, 3\)"):
        forward_kinematics(CANONICAL.parents, np.zeros((24, 3)), np.zeros((2, 3)), q)

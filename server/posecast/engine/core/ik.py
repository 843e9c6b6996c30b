"""Leg kinematics for foot planting: forward kinematics of the legs and two-joint IK.

Everything is batched over characters and both legs at once: arrays of shape
``(N, 2, ...)`` where axis 1 is (left, right). Quaternions are w, x, y, z; positions in
metres in the character's own space (see ``crowd``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core import rotations as R
from posecast.engine.core.skeleton import CANONICAL

#: Joint indices of (hip, knee, ankle) for the left and the right leg: ``(2, 3)``.
LEG_JOINTS = np.array(
    [
        [CANONICAL.index[n] for n in ("l_hip", "l_knee", "l_talocrural")],
        [CANONICAL.index[n] for n in ("r_hip", "r_knee", "r_talocrural")],
    ],
    dtype=np.int64,
)
LEG_JOINTS.setflags(write=False)

_OFF = CANONICAL.offsets[LEG_JOINTS]  # (2, 3, 3): offsets of hip, knee, ankle

#: Share of the leg's length above which reaching is softened (see ``two_joint_ik``).
SOFT_REACH = 0.99
#: How strongly (in thigh lengths) the knee's pole leans forward.
POLE_FORWARD = 0.05


def leg_fk(
    root_pos: NDArray[Any], root_rot: NDArray[Any], leg_rot: NDArray[Any]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Global rotations and positions of hips, knees and ankles.

    Args:
        root_pos: ``(N, 3)`` root position, metres.
        root_rot: ``(N, 4)`` root rotation (global), w, x, y, z.
        leg_rot: ``(N, 2, 3, 4)`` local rotations of (hip, knee, ankle) per leg.

    Returns:
        ``(glob (N, 2, 3, 4), pos (N, 2, 3, 3))``: global rotations and positions.
    """
    n = root_pos.shape[0]
    glob = np.empty((n, 2, 3, 4))
    pos = np.empty((n, 2, 3, 3))
    parent_rot = np.broadcast_to(root_rot[:, None, :], (n, 2, 4))
    parent_pos = np.broadcast_to(root_pos[:, None, :], (n, 2, 3))
    for k in range(3):
        pos[:, :, k] = parent_pos + R.quat_rotate(parent_rot, _OFF[None, :, k])
        glob[:, :, k] = R.quat_mul(parent_rot, leg_rot[:, :, k])
        parent_rot = glob[:, :, k]
        parent_pos = pos[:, :, k]
    return glob, pos


def two_joint_ik(
    glob: NDArray[Any],
    pos: NDArray[Any],
    leg_rot: NDArray[Any],
    target: NDArray[Any],
    weight: NDArray[Any],
) -> NDArray[np.float64]:
    """Bend hips and knees so that ankles reach ``target``; keep each foot's orientation.

    Two-bone IK with a pole: the new knee lies in the plane of the hip-target line and
    the animated knee's offset from it, always on the forward side (a source knee that is
    straight or slightly hyper-extended bends forward, continuously); the hip and the
    knee turn by the shortest arcs onto their new bone directions, so no twist is added.
    Distances near full extension are compressed softly (``SOFT_REACH``): there the knee
    angle would change without bound with the target's distance.

    Args:
        glob: ``(N, 2, 3, 4)`` global rotations of (hip, knee, ankle), from ``leg_fk``.
        pos: ``(N, 2, 3, 3)`` their positions.
        leg_rot: ``(N, 2, 3, 4)`` their local rotations.
        target: ``(N, 2, 3)`` ankle targets, metres.
        weight: ``(N, 2)`` in [0, 1]: 0 leaves the leg as it is, 1 reaches the target.

    Returns:
        New local rotations ``(N, 2, 3, 4)`` of (hip, knee, ankle).
    """
    root_rot = R.quat_mul(np.asarray(glob)[:, 0, 0], R.quat_conj(np.asarray(leg_rot)[:, 0, 0]))
    return solve_legs(glob, pos, root_rot, target, weight)[0]


def solve_legs(
    glob: NDArray[Any],
    pos: NDArray[Any],
    root_rot: NDArray[Any],
    target: NDArray[Any],
    weight: NDArray[Any],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``two_joint_ik`` given the root's global rotation, also returning the new ankles.

    Args:
        glob, pos, target, weight: as for ``two_joint_ik``.
        root_rot: ``(N, 4)`` global rotation of the root (the hips' parent).

    Returns:
        ``(leg_rot (N, 2, 3, 4), ankle (N, 2, 3))``: new local rotations of (hip, knee,
        ankle) and where the ankles now are (metres; what ``leg_fk`` of the new rotations
        gives, without running it again).
    """
    a, b, c = pos[:, :, 0], pos[:, :, 1], pos[:, :, 2]
    w = np.asarray(weight, dtype=np.float64)[..., None]
    t = c + w * (target - c)
    a_gr, b_gr, c_gr = glob[:, :, 0], glob[:, :, 1], glob[:, :, 2]
    eps = 1e-6

    def unit(v: NDArray[Any]) -> NDArray[Any]:
        return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)

    def dot(u: NDArray[Any], v: NDArray[Any]) -> NDArray[Any]:
        return np.sum(u * v, axis=-1, keepdims=True)

    lab = np.linalg.norm(b - a, axis=-1, keepdims=True)
    lcb = np.linalg.norm(c - b, axis=-1, keepdims=True)
    reach = lab + lcb
    dvec = t - a
    d = np.maximum(np.linalg.norm(dvec, axis=-1, keepdims=True), eps)
    soft = SOFT_REACH * reach
    span = np.maximum(reach - soft, eps)
    lat = np.where(d > soft, soft + span * (1.0 - np.exp(-(d - soft) / span)), d)
    lat = np.clip(lat, np.abs(lab - lcb) + eps, reach - eps)
    dh = dvec / d
    cos_alpha = np.clip((lab**2 + lat**2 - lcb**2) / (2.0 * lab * lat), -1.0, 1.0)
    sin_alpha = np.sqrt(1.0 - cos_alpha**2)

    # Pole: the animated knee's offset from the hip-target line, reflected forward.
    fwd = R.quat_rotate(a_gr, np.array([0.0, 0.0, 1.0]))
    fwd = unit(fwd - dot(fwd, dh) * dh)
    off = (b - a) - dot(b - a, dh) * dh
    back = dot(off, fwd)
    off = np.where(back < 0, off - 2.0 * back * fwd, off)
    pole = unit(off + POLE_FORWARD * lab * fwd)

    b_new = a + lab * (cos_alpha * dh + sin_alpha * pole)
    c_new = a + lat * dh
    q_hip = R.quat_between(b - a, b_new - a)
    q_knee = R.quat_between(R.quat_rotate(q_hip, c - b), c_new - b_new)
    hip_g = R.quat_mul(q_hip, a_gr)
    knee_g = R.quat_mul(q_knee, R.quat_mul(q_hip, b_gr))

    root_g = np.broadcast_to(np.asarray(root_rot, np.float64)[:, None, :], hip_g.shape)
    out = np.empty((*a.shape[:2], 3, 4), dtype=np.float64)
    out[:, :, 0] = R.quat_mul(R.quat_conj(root_g), hip_g)
    out[:, :, 1] = R.quat_mul(R.quat_conj(hip_g), knee_g)
    # Keep the foot's global orientation: new ankle local = inv(new knee global) * old.
    out[:, :, 2] = R.quat_mul(R.quat_conj(knee_g), c_gr)
    return out, c_new

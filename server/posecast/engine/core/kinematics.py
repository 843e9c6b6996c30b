"""Forward kinematics of any kinematic tree, batched over leading axes.

A tree is given by ``parents (J,)`` in topological order: ``parents[0] == -1`` (the root)
and ``parents[j] < j`` for every other joint. Rotations follow ``rotations``: unit
quaternions w, x, y, z; a joint's global rotation is ``G[parent] * L[joint]``, and its
world position ``P[parent] + G[parent] * offset[joint]``.

The loop runs over the tree's depth levels (about ten for a human), never over frames or
characters: every level is one batched quaternion product over all of its joints.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from posecast.engine.core import rotations as R
from posecast.engine.core.skeleton import CANONICAL

FloatArray = NDArray[np.floating[Any]]


def _as_float(a: ArrayLike) -> FloatArray:
    arr = np.asarray(a)
    if arr.dtype not in (np.float32, np.float64):
        arr = arr.astype(np.float64)
    return arr


def check_parents(parents: ArrayLike) -> NDArray[np.int64]:
    """Validate a parent array and return it as ``(J,)`` int64.

    Raises ValueError unless ``parents[0] == -1`` and ``0 <= parents[j] < j`` for j > 0.
    """
    p = np.asarray(parents)
    if p.ndim != 1 or p.shape[0] == 0 or not np.issubdtype(p.dtype, np.integer):
        raise ValueError(f"parents must be a non-empty (J,) integer array, got {p.shape} {p.dtype}")
    p = p.astype(np.int64)
    if p[0] != -1:
        raise ValueError(f"parents[0] must be -1 (the root), got {p[0]}")
    j = np.arange(p.shape[0])
    bad = (p[1:] < 0) | (p[1:] >= j[1:])
    if np.any(bad):
        k = int(np.flatnonzero(bad)[0]) + 1
        raise ValueError(f"parents[{k}] = {p[k]} must lie in [0, {k}) (topological order)")
    return p


def depth_levels(parents: ArrayLike) -> list[NDArray[np.int64]]:
    """Joint indices grouped by depth: ``[array([0]), children of root, ...]``."""
    p = check_parents(parents)
    depth = np.zeros(p.shape[0], dtype=np.int64)
    for j in range(1, p.shape[0]):
        depth[j] = depth[p[j]] + 1
    return [np.flatnonzero(depth == d) for d in range(int(depth.max()) + 1)]


def forward_kinematics(
    parents: ArrayLike,
    offsets: ArrayLike,
    root_pos: ArrayLike,
    local_quats: ArrayLike,
) -> tuple[FloatArray, FloatArray]:
    """Global rotations and world positions of every joint.

    Args:
        parents: ``(J,)`` int, topological order, ``parents[0] == -1``.
        offsets: ``(J, 3)`` or ``(..., J, 3)`` (broadcast against the frames), the local
            translation of each joint in its parent's frame, metres. The root's entry is
            ignored: ``root_pos`` places the root.
        root_pos: ``(..., 3)`` world position of the root, metres.
        local_quats: ``(..., J, 4)`` local rotations, w, x, y, z.

    Returns:
        ``(global_quats (..., J, 4), positions (..., J, 3))`` in the dtype of
        ``local_quats`` (float32 stays float32).
    """
    p = check_parents(parents)
    q = _as_float(local_quats)
    n = p.shape[0]
    if q.ndim < 2 or q.shape[-2:] != (n, 4):
        raise ValueError(f"local_quats must have shape (..., {n}, 4), got {q.shape}")
    lead = q.shape[:-2]
    off = np.asarray(offsets, dtype=q.dtype)
    if off.ndim < 2 or off.shape[-2:] != (n, 3):
        raise ValueError(f"offsets must have shape (..., {n}, 3), got {off.shape}")
    rp = np.asarray(root_pos, dtype=q.dtype)
    if rp.shape != (*lead, 3):
        raise ValueError(f"root_pos must have shape {(*lead, 3)}, got {rp.shape}")
    off = np.broadcast_to(off, (*lead, n, 3))

    g = np.empty_like(q)
    pos = np.empty((*lead, n, 3), dtype=q.dtype)
    g[..., 0, :] = q[..., 0, :]
    pos[..., 0, :] = rp
    for idx in depth_levels(p)[1:]:
        par = p[idx]
        gp = g[..., par, :]
        g[..., idx, :] = R.quat_mul(gp, q[..., idx, :])
        pos[..., idx, :] = pos[..., par, :] + R.quat_rotate(gp, off[..., idx, :])
    return g, pos


def end_positions(
    end_offsets: ArrayLike, global_quats: ArrayLike, positions: ArrayLike
) -> FloatArray:
    """World positions ``(..., J, 3)`` of the bone tips ``P[j] + G[j] * end_offsets[j]``.

    ``end_offsets`` is ``(J, 3)`` (or broadcastable), metres, in each joint's own frame;
    ``global_quats (..., J, 4)`` and ``positions (..., J, 3)`` come from
    ``forward_kinematics``. Joints without a tip (offset 0) return their own position.
    """
    g = _as_float(global_quats)
    pos = np.asarray(positions, dtype=g.dtype)
    e = np.asarray(end_offsets, dtype=g.dtype)
    return pos + R.quat_rotate(g, e)


def local_from_global(parents: ArrayLike, global_quats: ArrayLike) -> FloatArray:
    """Local rotations ``inv(G[parent]) * G[joint]`` of ``global_quats (..., J, 4)``."""
    p = check_parents(parents)
    g = _as_float(global_quats)
    if g.ndim < 2 or g.shape[-2:] != (p.shape[0], 4):
        raise ValueError(f"global_quats must have shape (..., {p.shape[0]}, 4), got {g.shape}")
    out = g.copy()
    out[..., 1:, :] = R.quat_mul(R.quat_conj(g[..., p[1:], :]), g[..., 1:, :])
    return out


def fk_canonical(root_pos: ArrayLike, local_quats: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """``forward_kinematics`` on ``skeleton.CANONICAL``.

    ``root_pos (..., 3)`` metres, ``local_quats (..., 25, 4)``; returns global rotations
    ``(..., 25, 4)`` and world positions ``(..., 25, 3)``.
    """
    return forward_kinematics(CANONICAL.parents, CANONICAL.offsets, root_pos, local_quats)


def canonical_end_positions(global_quats: ArrayLike, positions: ArrayLike) -> FloatArray:
    """Bone tips ``(..., 25, 3)`` of the canonical skeleton (head top, hands, toes)."""
    return end_positions(CANONICAL.end_offsets, global_quats, positions)

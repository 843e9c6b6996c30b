"""Retarget a BVH motion onto the canonical skeleton (``skeleton.CANONICAL``).

Skeleton families differ in joint names, proportions, rest poses and bone orientations
(Bandai's rest pose has every bone along +X; CMU's is a T-pose; ReActIdle's bones follow
Blender's). Local angles are therefore never compared: everything goes through *global*
rotations and *bone directions* at a reference frame where the source stands.

Method:

1. Joints are mapped by ``bonemap.choose_mapping``: a user's bone map, else the name
   profile (``skeleton.resolve_aliases``, detected per family) when the skeleton's
   structure at the reference frame agrees with it, else the structure itself (chains,
   geometry and sides: ``bonemap.infer_mapping``), so that unknown or misleading names
   (an upper arm called ``LeftShoulder``) still map.
2. Forward kinematics of the source gives global rotations ``G_s (F, J, 4)`` and positions.
3. At the reference frame each mapped canonical joint gets a global rotation ``R_j``:

   * *branch* joints (the root; the chest, which carries neck and shoulders): the Kabsch
     rotation best aligning the canonical left-right axis (left child minus right child:
     hips, clavicles, or the shoulders where the source's clavicles coincide) and the
     midline chord with the source's. For the root the midline chord is the spine's,
     from its first joint to the chest: skeletons put the lumbar joint in different
     places (ACCAD's ToSpine is 7 cm *behind* the hips, CMU's LowerBack on them), but
     the spine stands upright at the reference;
   * *chain* joints (one mapped joint further down): the shortest arc taking the
     canonical chord, as the parent's ``R`` carries it, onto the source chord, composed
     with the parent's ``R`` (no twist relative to the parent at the reference);
   * *ends* (no mapped joint below: hands, feet, head; ReActIdle's forearms): the same
     with the canonical bone tip and the source's End Site, or else the mean of the
     source joint's children that are offset from it (Mixamo's finger roots). An End
     Site shorter than 30% of the canonical bone (after scaling) is a marker, not a
     bone (ReActIdle's 2.6 cm ``face`` End Site points along the nose); such ends, like
     Bandai's zero-length End Sites and CMU's hands (whose finger joints sit on the
     wrist), keep their parent's orientation at the reference (local identity).

4. Every frame: ``G_c[j](t) = G_s[src(j)](t) * inv(G_s[src(j)](ref)) * R_j``.
5. Canonical joints with no source joint *between* two mapped ones (``vl1``, ``vt10``,
   ``vt6`` for a two-joint spine; ``vc2``) share the rotation between their mapped ancestor
   ``a`` and descendant ``d`` evenly: ``G = B * q**i`` with ``q = (inv(B) G_c[d]) ** (1/n)``.
   Beyond the plain even split, the ancestor's orientation ``B`` is re-aimed (a swing,
   iterated to convergence, no twist) so that the chord of the bent chain from ``a`` to
   ``d`` follows the source bone ``src(a) -> src(d)`` every frame; without it the chord of
   a bending spine or neck drifts by about half the change of bend (measured on
   ../shared/mocap: up to 16 degrees for ACCAD's spine, 13 for Bandai's neck; with it,
   under 0.05 degrees). Single-child mapped
   joints are re-aimed the same way, which only matters where the source bone is not
   rigid (position channels, skipped source joints). Unmapped ends get local identity.
6. Local rotations are ``inv(G_c[parent]) * G_c[j]``. The root translation is the source
   root's world position scaled by ``canonical leg length / source leg length``, lifted
   so that the canonical feet (ankles, toes, toe tips) touch ``y = 0`` at their lowest
   (1st percentile over frames): the source's floor need not be at 0 (ReActIdle's is at
   -0.67 m).

A source that *is* the canonical skeleton (every canonical joint by its H-Anim name, the
same hierarchy, every bone within ``CANONICAL_TOLERANCE_DEG`` of the canonical direction
in the rest pose, no animated joint translations below the root: what ``posecast
convert``, ``simulate`` and ``naturalize`` write) needs no correspondence: its local
rotations are the canonical ones. It is copied exactly (``RetargetResult.exact``): the
rotations as given (whatever frame 0 is: a reference frame would reset twists that the
file does have), the root translation scaled by the leg-length ratio (1 for our own
proportions) and not lifted onto the floor, so that converting such a file is the
identity.

``bone_direction_errors`` measures the result: the angle between each canonical bone
(or chain chord) and its source counterpart, per frame.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core import rotations as R
from posecast.engine.core.kinematics import (
    end_positions,
    fk_canonical,
    forward_kinematics,
    local_from_global,
)
from posecast.engine.core.skeleton import CANONICAL

from .bonemap import BoneMapError, StructureError, choose_mapping
from .bvh import BVHMotion

__all__ = [
    "BoneCheck",
    "RetargetError",
    "RetargetResult",
    "bone_direction_errors",
    "retarget",
]

_NC = CANONICAL.num_joints
_REST = CANONICAL.rest_positions()
_CHILDREN = [CANONICAL.children(j) for j in range(_NC)]
_LEG = ("hip", "knee", "talocrural")
_FOOT = ("talocrural", "metatarsophalangeal")
#: A source bone within this angle of the canonical one (rest pose) counts as canonical.
CANONICAL_TOLERANCE_DEG = 1.0
#: Leg-length ratios within this of 1 are taken as exactly 1 (BVH lengths have 6 decimals).
_SCALE_SNAP = 1e-4
#: An End Site shorter than this share of the canonical bone it would aim is a marker.
MIN_TIP_RATIO = 0.3
#: Re-aiming iterations stop when the correction falls below this angle (radians).
_AIM_TOL = 1e-8
_AIM_MAX_ITER = 30


class RetargetError(ValueError):
    """The source skeleton cannot be mapped onto the canonical one (the message says why)."""


@dataclass(frozen=True)
class RetargetResult:
    """A motion on the canonical skeleton.

    Attributes:
        root_pos: ``(F, 3)`` float32, metres, root (``humanoid_root``) translation.
        rotations: ``(F, 25, 4)`` float32, local unit quaternions w, x, y, z, in
            ``CANONICAL.names`` order.
        fps: frames per second.
        mapping: source joint name -> canonical joint name, for the joints used.
        scale: canonical leg length / source leg length, applied to the root translation.
        profile: the alias profile used (``"bandai"``, ``"accad"``, ...).
        source: the source's ``BVHMotion.source``.
        exact: the source is the canonical skeleton: rotations copied as given, the root
            translation only scaled (see the module docstring).
        note: why the skeleton's structure was preferred to its names, or "".
    """

    root_pos: NDArray[np.float32]
    rotations: NDArray[np.float32]
    fps: float
    mapping: dict[str, str]
    scale: float
    profile: str
    source: str
    exact: bool = False
    note: str = ""

    @property
    def num_frames(self) -> int:
        return int(self.rotations.shape[0])


@dataclass(frozen=True)
class BoneCheck:
    """Direction error of one canonical bone (or chain chord) against its source bone.

    Attributes:
        name: ``"parent->child"`` in canonical names (``"vl5->vt1"`` spans a chain).
        kind: ``"chain"`` (shaped by the source bone itself: must match), ``"end"`` (the
            bone tip against the source End Site or finger centroid), or ``"branch"``
            (root or chest to one of several children: a best fit, so the error is
            a constant set by the skeletons' proportions; what must not change over
            time is that error).
        source: ``"src_parent->src_child"`` (``"*"`` for a descendant centroid).
        degrees: ``(F,)`` float64, the angle between the two directions per frame.
    """

    name: str
    kind: Literal["chain", "end", "branch"]
    source: str
    degrees: NDArray[np.float64]


# ---------------------------------------------------------------------------------------
# The mapping and the correspondences it implies


@dataclass
class _Plan:
    src: NDArray[np.int64]  # (25,) source joint of each canonical joint, -1 if none
    mapping: dict[str, str]
    profile: str
    next_mapped: list[list[int]]  # mapped canonical joints just below each joint
    tips: dict[int, tuple[NDArray[np.float64], str]]  # end joints: canonical tip dir, src


def _plan(motion: BVHMotion, mapping: dict[str, str], prof: str) -> _Plan:
    src = np.full(_NC, -1, dtype=np.int64)
    for s_name, c_name in mapping.items():
        src[CANONICAL.index[c_name]] = motion.names.index(s_name)
    by = f"profile {prof!r}" if prof not in ("structure", "bone-map") else f"the {prof}"
    if src[0] < 0:
        raise RetargetError(
            f"{motion.source}: no joint maps to humanoid_root with {by} "
            f"(joints: {', '.join(motion.names[:8])}, ...)"
        )
    for side in "lr":
        leg = [src[CANONICAL.index[f"{side}_{n}"]] for n in _LEG]
        if min(leg) < 0:
            raise RetargetError(
                f"{motion.source}: {by} maps no {side}_hip, {side}_knee and "
                f"{side}_talocrural: both legs are needed (for the left-right axis and scale)"
            )
    # Each mapped joint must sit below its nearest mapped canonical ancestor in the source.
    anc = _mapped_ancestor(src)
    for c in range(1, _NC):
        a = anc[c]
        if src[c] >= 0 and not _is_source_ancestor(motion.parents, src[a], src[c]):
            raise RetargetError(
                f"{motion.source}: {motion.names[src[c]]} ({CANONICAL.names[c]}) is not below "
                f"{motion.names[src[a]]} ({CANONICAL.names[a]}) in the source hierarchy"
            )
    next_mapped: list[list[int]] = [[] for _ in range(_NC)]
    for c in range(1, _NC):
        if src[c] >= 0:
            next_mapped[anc[c]].append(c)
    for c in range(1, _NC):
        # An unmapped joint leading to mapped ones on several branches cannot be split.
        if src[c] < 0:
            led = [k for k in _CHILDREN[c] if _has_mapped_below(src, k)]
            if len(led) > 1:
                raise RetargetError(
                    f"{motion.source}: canonical branch joint {CANONICAL.names[c]} has no source "
                    f"joint ({by})"
                )
    return _Plan(src, mapping, prof, next_mapped, {})


def _mapped_ancestor(src: NDArray[np.int64]) -> NDArray[np.int64]:
    """Nearest mapped canonical ancestor of every joint (-1 for the root)."""
    anc = np.full(_NC, -1, dtype=np.int64)
    for c in range(1, _NC):
        p = int(CANONICAL.parents[c])
        anc[c] = p if src[p] >= 0 else anc[p]
    return anc


def _has_mapped_below(src: NDArray[np.int64], c: int) -> bool:
    return bool(src[c] >= 0) or any(_has_mapped_below(src, k) for k in _CHILDREN[c])


def _is_source_ancestor(parents: NDArray[np.int64], a: int, j: int) -> bool:
    j = int(parents[j])
    while j >= 0:
        if j == a:
            return True
        j = int(parents[j])
    return False


def _canonical_tip(c: int) -> NDArray[np.float64] | None:
    """Canonical bone vector below an end joint: its one child's offset, or its tip."""
    kids = _CHILDREN[c]
    if len(kids) == 1:
        return np.asarray(CANONICAL.offsets[kids[0]], dtype=np.float64)
    if not kids and np.any(CANONICAL.end_offsets[c] != 0):
        return np.asarray(CANONICAL.end_offsets[c], dtype=np.float64)
    return None


def _source_tip(
    motion: BVHMotion, j: int, pos: NDArray[np.float64], tips: NDArray[np.float64], eps: float
) -> tuple[NDArray[np.float64], str] | None:
    """World vector ``(..., 3)`` from source joint j to its bone tip, and a label.

    The tip is the End Site, or else the mean of the children that are offset from the
    joint (Mixamo's finger roots, fixed in the hand's frame). Children at the joint
    itself (CMU's LeftFingerBase and LThumb) give no direction: what lies beyond them
    moves with the fingers. ``pos``/``tips`` are ``(..., J, 3)`` world joint positions
    and End Site positions.
    """
    if motion.has_end[j] and np.linalg.norm(motion.end_offsets[j]) > eps:
        return tips[..., j, :] - pos[..., j, :], f"{motion.names[j]}->End Site"
    kids = [
        k for k in np.flatnonzero(motion.parents == j) if np.linalg.norm(motion.offsets[k]) > eps
    ]
    if not kids:
        return None
    vec = pos[..., kids, :].mean(axis=-2) - pos[..., j, :]
    return vec, f"{motion.names[j]}->mean({','.join(motion.names[k] for k in kids)})"


# ---------------------------------------------------------------------------------------
# Reference rotations


def _kabsch(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Quaternion of the rotation best taking unit rows ``a (K, 3)`` onto ``b (K, 3)``."""
    h = a.T @ b
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    m = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return np.asarray(R.quat_from_matrix(m), dtype=np.float64)


def _unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.asarray(v / np.linalg.norm(v, axis=-1, keepdims=True), dtype=np.float64)


def _targets(
    plan: _Plan, c: int, pos: NDArray[np.float64], eps: float
) -> list[tuple[int, NDArray[np.float64], NDArray[np.float64]]]:
    """Mapped joints below c with a usable source chord: (canonical joint, canon, source).

    A zero-length source chord (CMU's LowerBack sits on its Hips) is replaced by the
    chords to the mapped joints below that one.
    """
    out = []
    todo = list(plan.next_mapped[c])
    while todo:
        d = todo.pop(0)
        s = pos[plan.src[d]] - pos[plan.src[c]]
        if np.linalg.norm(s) > eps:
            out.append((d, _REST[d] - _REST[c], s))
        else:
            todo.extend(plan.next_mapped[d])
    return out


def _spine_chord(
    plan: _Plan,
    t: tuple[int, NDArray[np.float64], NDArray[np.float64]],
    pos: NDArray[np.float64],
    eps: float,
) -> tuple[int, NDArray[np.float64], NDArray[np.float64]]:
    """The root's midline target as the spine's chord, from its first joint to the chest.

    Skeletons place the lumbar joint differently relative to the hips (ACCAD's ToSpine
    is 7 cm behind them, ours straight above), so the short root-to-spine bone says
    little about the pelvis's up; the spine itself stands upright at the reference.
    """
    d = t[0]
    if CANONICAL.names[d].startswith(("l_", "r_")):
        return t
    k = d
    while len(plan.next_mapped[k]) == 1:
        k = plan.next_mapped[k][0]
    s = pos[plan.src[k]] - pos[plan.src[d]]
    if k == d or np.linalg.norm(s) <= eps:
        return t
    return (d, _REST[k] - _REST[d], s)


def _reference_rotations(
    plan: _Plan,
    ref: BVHMotion,
    pos: NDArray[np.float64],
    tips: NDArray[np.float64],
    eps: float,
    scale: float,
) -> NDArray[np.float64]:
    """``R (25, 4)``: canonical global rotations at the reference frame.

    ``pos``/``tips``: ``(J, 3)`` source world joint and End Site positions at the reference.
    """
    rr = np.zeros((_NC, 4))
    rr[:, 0] = 1.0
    anc = _mapped_ancestor(plan.src)
    for c in range(_NC):
        par = rr[anc[c]] if c > 0 else np.array([1.0, 0.0, 0.0, 0.0])
        if plan.src[c] < 0:
            rr[c] = par
            continue
        tg = _targets(plan, c, pos, eps)
        if c == 0:
            tg = [_spine_chord(plan, t, pos, eps) for t in tg]
        if len(plan.next_mapped[c]) >= 2 or c == 0:
            rr[c] = _branch_rotation(plan, tg, par, pos, eps)
        elif tg:
            rr[c] = _aim(par, tg[0][1], tg[0][2])
        else:
            rr[c] = par
            can = _canonical_tip(c)
            st = _source_tip(ref, int(plan.src[c]), pos, tips, eps)
            if can is not None and st is not None:
                vec, label = st
                if np.linalg.norm(vec) * scale >= MIN_TIP_RATIO * np.linalg.norm(can):
                    rr[c] = _aim(par, can, vec)
                    plan.tips[c] = (can, label)
    return rr


def _aim(par: NDArray[np.float64], can: NDArray[np.float64], src: NDArray[np.float64]) -> Any:
    """``quat_between(par * can, src) * par``: aim ``can`` with the least twist."""
    return R.quat_mul(R.quat_between(R.quat_rotate(par, can), src), par)


def _branch_rotation(
    plan: _Plan,
    tg: list[tuple[int, NDArray[np.float64], NDArray[np.float64]]],
    par: NDArray[np.float64],
    pos: NDArray[np.float64],
    eps: float,
) -> NDArray[np.float64]:
    """Rotation of a joint with several children: left-right axis plus midline chords.

    The left-right axis runs between a mirrored pair of children (hips, clavicles); when
    the source pair coincides (ReActIdle's clavicles both sit on the neck) the next
    mirrored pair below is used (the shoulders).
    """
    by_name = {CANONICAL.names[d]: (d, can, s) for d, can, s in tg}
    a_rows: list[NDArray[np.float64]] = []
    b_rows: list[NDArray[np.float64]] = []
    left = [n for n in by_name if n.startswith("l_") and "r_" + n[2:] in by_name]
    lr: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
    if left:
        ld, rd = by_name[left[0]][0], by_name["r_" + left[0][2:]][0]
        while lr is None:
            s_lr = pos[plan.src[ld]] - pos[plan.src[rd]]
            if np.linalg.norm(s_lr) > eps:
                lr = (_REST[ld] - _REST[rd], s_lr)
                break
            nl, nr = plan.next_mapped[ld], plan.next_mapped[rd]
            if len(nl) != 1 or len(nr) != 1:
                break
            ld, rd = nl[0], nr[0]
    if lr is not None:
        a_rows.append(lr[0])
        b_rows.append(lr[1])
        for n, (_, can, s) in by_name.items():
            if not n.startswith(("l_", "r_")):
                a_rows.append(can)
                b_rows.append(s)
    else:
        for _, can, s in by_name.values():
            a_rows.append(can)
            b_rows.append(s)
    if len(a_rows) >= 2:
        return _kabsch(_unit(np.array(a_rows)), _unit(np.array(b_rows)))
    if len(a_rows) == 1:
        return np.asarray(_aim(par, a_rows[0], b_rows[0]), dtype=np.float64)
    return par


# ---------------------------------------------------------------------------------------
# Per-frame rotations


def _split_chains(
    plan: _Plan, g: NDArray[np.float64], pos: NDArray[np.float64], eps: float
) -> None:
    """Fill unmapped joints between mapped ones and re-aim chain starts, in place.

    ``g`` is ``(F, 25, 4)`` with mapped joints set; ``pos`` the source world positions
    ``(F, J, 3)``. A chain runs from a mapped joint ``a`` to the next mapped joint ``d``
    below it. Chains are processed bottom-up (decreasing ``d``), so each one sees the
    final orientation of the joint that ends it. Only a start with a single child and a
    single chain is re-aimed; a branch joint's orientation stays the best fit.
    """
    anc = _mapped_ancestor(plan.src)
    for d in range(_NC - 1, 0, -1):
        if plan.src[d] < 0:
            continue
        a = int(anc[d])
        path = [d]
        while int(CANONICAL.parents[path[-1]]) != a:
            path.append(int(CANONICAL.parents[path[-1]]))
        path.reverse()  # c_1 .. c_n = d
        n = len(path)
        reaim = len(_CHILDREN[a]) == 1 and len(plan.next_mapped[a]) == 1
        if not reaim and n == 1:
            continue
        b: NDArray[Any] = g[:, a].copy()
        end = g[:, d]
        if reaim:
            offs = np.asarray(CANONICAL.offsets[path], dtype=np.float64)  # (n, 3)
            target = pos[:, plan.src[d]] - pos[:, plan.src[a]]  # (F, 3)
            ok = np.linalg.norm(target, axis=-1) > eps
            powers = np.arange(n, dtype=np.float64)  # q**0 .. q**(n-1) carry offsets 1..n
            if n == 1:  # the chord is b's own bone: one swing aims it exactly
                chord = R.quat_rotate(b, offs[0])
                fix = R.quat_between(chord, np.where(ok[:, None], target, chord))
                g[:, a] = R.quat_normalize(R.quat_mul(fix, b))
                continue
            # Turning b by x turns the chord by about x (n + 1) / 2n (the bend shrinks as
            # b approaches the end): over-relaxing by the inverse converges in a few steps.
            gain = 2.0 * n / (n + 1.0)
            for _ in range(_AIM_MAX_ITER):
                q = R.quat_pow(R.quat_mul(R.quat_conj(b), end), 1.0 / n)  # (F, 4)
                qi = R.quat_pow(q[:, None, :], powers[None, :])  # (F, n, 4)
                chord = R.quat_rotate(b, np.sum(R.quat_rotate(qi, offs[None]), axis=1))
                fix = R.quat_between(chord, np.where(ok[:, None], target, chord))
                b = R.quat_normalize(R.quat_mul(R.quat_pow(fix, gain), b))
                if float(np.max(R.quat_angle(fix))) < _AIM_TOL:
                    break
            g[:, a] = b
        q = R.quat_pow(R.quat_mul(R.quat_conj(b), end), 1.0 / n)
        for i, c in enumerate(path[:-1], start=1):
            g[:, c] = R.quat_mul(b, R.quat_pow(q, float(i)))


def _leg_length(pos: NDArray[np.float64], idx: list[int]) -> float:
    """Mean over frames of hip-knee plus knee-ankle distance; ``pos (F, J, 3)``."""
    hip, knee, ankle = (pos[:, i] for i in idx)
    seg = np.linalg.norm(knee - hip, axis=-1) + np.linalg.norm(ankle - knee, axis=-1)
    return float(seg.mean())


def _source_fk(motion: BVHMotion) -> tuple[NDArray[np.float64], ...]:
    g, p = forward_kinematics(
        motion.parents, motion.positions, motion.root_positions, motion.rotations
    )
    tips = end_positions(motion.end_offsets, g, p)
    return np.asarray(g, np.float64), np.asarray(p, np.float64), np.asarray(tips, np.float64)


def retarget(
    motion: BVHMotion,
    *,
    reference: tuple[BVHMotion, int] | None = None,
    profile: str | None = None,
    bone_map: Mapping[str, str] | None = None,
) -> RetargetResult:
    """Retarget ``motion`` onto ``skeleton.CANONICAL`` (see the module docstring).

    Args:
        motion: the source motion (metres, as ``read_bvh`` returns it), F >= 1 frames.
        reference: ``(clip, frame)`` whose pose defines the correspondence between source
            and canonical bones, so a whole family can share one; the clip must have the
            same joint names and hierarchy. Default: frame 0 of ``motion`` (ReActIdle,
            Bandai and ACCAD clips start standing). Not used for a source on the
            canonical skeleton, which is copied exactly (``RetargetResult.exact``).
        profile: alias profile name (``skeleton.PROFILES``: the names decide),
            ``"structure"`` (the skeleton's structure decides), or None (automatic: see
            ``bonemap.choose_mapping``).
        bone_map: source joint name -> canonical joint name (``bonemap.load_bone_map``):
            used as it is, instead of names and structure.

    Returns:
        ``RetargetResult`` with float32 root translation ``(F, 3)`` and local rotations
        ``(F, 25, 4)``.

    Raises:
        RetargetError: no frames, a bad reference, or a skeleton that does not map.
    """
    if motion.num_frames == 0:
        raise RetargetError(f"{motion.source}: the motion has no frames")
    ref_motion, ref_frame = reference if reference is not None else (motion, 0)
    if ref_motion is not motion and (
        ref_motion.names != motion.names or not np.array_equal(ref_motion.parents, motion.parents)
    ):
        raise RetargetError(
            f"{motion.source}: the reference {ref_motion.source} has a different skeleton"
        )
    if not 0 <= ref_frame < ref_motion.num_frames:
        raise RetargetError(
            f"{motion.source}: reference frame {ref_frame} is outside "
            f"{ref_motion.source}'s {ref_motion.num_frames} frames"
        )
    choice = _choose(ref_motion, ref_frame, profile, bone_map)
    plan = _plan(motion, choice.mapping, choice.how)
    if _is_canonical(motion, plan):
        return _copy_canonical(motion, plan)
    gs, ps, ts = _source_fk(motion)
    if ref_motion is motion:
        sl = slice(ref_frame, ref_frame + 1)
        g_ref, p_ref, t_ref = gs[sl], ps[sl], ts[sl]
    else:
        g_ref, p_ref, t_ref = _source_fk(_frame(ref_motion, ref_frame))

    legs = [[int(plan.src[CANONICAL.index[f"{s}_{n}"]]) for n in _LEG] for s in "lr"]
    src_leg = 0.5 * (_leg_length(ps, legs[0]) + _leg_length(ps, legs[1]))
    can_idx = [CANONICAL.index[f"l_{n}"] for n in _LEG]
    can_leg = _leg_length(_REST[None], can_idx)
    if not src_leg > 0:
        raise RetargetError(f"{motion.source}: the source legs have zero length")
    scale = can_leg / src_leg
    eps = 1e-3 * src_leg

    rr = _reference_rotations(plan, ref_motion, p_ref[0], t_ref[0], eps, scale)
    mapped = np.flatnonzero(plan.src >= 0)
    sj = plan.src[mapped]
    nf = motion.num_frames
    g = np.zeros((nf, _NC, 4))
    g[..., 0] = 1.0
    g[:, mapped] = R.quat_mul(R.quat_mul(gs[:, sj], R.quat_conj(g_ref[0, sj])), rr[mapped])
    _split_chains(plan, g, ps, eps)
    has_source = np.array([_has_mapped_below(plan.src, c) for c in range(_NC)])
    for c in range(1, _NC):  # unmapped ends: local identity
        if not has_source[c]:
            g[:, c] = g[:, int(CANONICAL.parents[c])]
    local = R.quat_fix(R.quat_normalize(local_from_global(CANONICAL.parents, g)), axis=0)

    root = scale * ps[:, plan.src[0]]
    gc, pc = fk_canonical(root, local)
    feet = [CANONICAL.index[f"{s}_{n}"] for s in "lr" for n in _FOOT]
    tips = end_positions(CANONICAL.end_offsets, gc, pc)
    low = np.minimum(pc[:, feet, 1].min(axis=1), tips[:, feet, 1].min(axis=1))
    root[:, 1] -= float(np.percentile(low, 1.0))
    return RetargetResult(
        root_pos=root.astype(np.float32),
        rotations=local.astype(np.float32),
        fps=motion.fps,
        mapping=dict(plan.mapping),
        scale=float(scale),
        profile=plan.profile,
        source=motion.source,
        note=choice.note,
    )


def _choose(
    ref: BVHMotion, frame: int, profile: str | None, bone_map: Mapping[str, str] | None
) -> Any:
    """``bonemap.choose_mapping`` on the geometry of ``ref`` at ``frame``."""
    _, p, t = _source_fk(_frame(ref, frame))
    rest_pos = np.zeros((ref.num_joints, 3))
    for j, par in enumerate(ref.parents):
        if par >= 0:
            rest_pos[j] = rest_pos[par] + ref.offsets[j]
    rest = (rest_pos, rest_pos + ref.end_offsets)
    try:
        return choose_mapping(ref.names, ref.parents, p[0], t[0], ref.has_end, profile,
                              bone_map, rest)  # fmt: skip
    except (StructureError, BoneMapError) as e:
        raise RetargetError(f"{ref.source}: {e}") from None
    except KeyError as e:
        raise RetargetError(str(e.args[0])) from None


def _is_canonical(motion: BVHMotion, plan: _Plan) -> bool:
    """The source is the canonical skeleton (module docstring): all 25 joints mapped, the
    same parents, rest bones along the canonical ones, rigid bones below the root."""
    src = plan.src
    if np.any(src < 0):
        return False
    par = CANONICAL.parents
    if np.any(motion.parents[src[1:]] != src[par[1:]]):
        return False
    off = motion.offsets[src[1:]]
    can = np.asarray(CANONICAL.offsets[1:], dtype=np.float64)
    n_off, n_can = np.linalg.norm(off, axis=-1), np.linalg.norm(can, axis=-1)
    if np.any(n_off <= 1e-9):
        return False
    cos = np.sum(off * can, axis=-1) / (n_off * n_can)
    if np.any(cos < np.cos(np.radians(CANONICAL_TOLERANCE_DEG))):
        return False
    moved = motion.positions[:, src[1:]] - off
    return bool(np.all(np.abs(moved) <= 1e-6 * max(float(n_off.max()), 1.0)))


def _copy_canonical(motion: BVHMotion, plan: _Plan) -> RetargetResult:
    """The canonical source as it is: local rotations copied, the root scaled."""
    src = plan.src
    # the bones are rigid: a leg is its knee's and ankle's offsets
    shin = [CANONICAL.index[f"{s}_{n}"] for s in "lr" for n in _LEG[1:]]
    src_leg = 0.5 * float(np.linalg.norm(motion.offsets[src[shin]], axis=-1).sum())
    can_leg = 0.5 * float(np.linalg.norm(CANONICAL.offsets[shin], axis=-1).sum())
    scale = can_leg / src_leg
    if abs(scale - 1.0) <= _SCALE_SNAP:
        scale = 1.0
    rot = R.quat_fix(R.quat_normalize(motion.rotations[:, src]), axis=0)
    return RetargetResult(
        root_pos=(scale * motion.root_positions).astype(np.float32),
        rotations=np.asarray(rot, dtype=np.float32),
        fps=motion.fps,
        mapping=dict(plan.mapping),
        scale=float(scale),
        profile=plan.profile,
        source=motion.source,
        exact=True,
    )


def _frame(motion: BVHMotion, f: int) -> BVHMotion:
    """A one-frame copy of ``motion`` at frame ``f``."""
    return BVHMotion(
        names=motion.names,
        parents=motion.parents,
        offsets=motion.offsets,
        end_offsets=motion.end_offsets,
        has_end=motion.has_end,
        channels=motion.channels,
        fps=motion.fps,
        positions=motion.positions[f : f + 1],
        rotations=motion.rotations[f : f + 1],
        source=motion.source,
        scale=motion.scale,
    )


# ---------------------------------------------------------------------------------------
# Checking


def bone_direction_errors(
    motion: BVHMotion,
    result: RetargetResult,
    *,
    reference: tuple[BVHMotion, int] | None = None,
) -> list[BoneCheck]:
    """Per-frame angle between canonical bones and the source bones they follow.

    Covers every pair of mapped canonical joints ``a -> d`` with ``d`` the next mapped
    joint below ``a`` (through unmapped ones, compared as the chord), and the tips of
    mapped end joints that were aimed at a source End Site or finger centroid.
    Directions are world-space, from forward kinematics of both skeletons. Pass the same
    ``reference`` as to ``retarget``.
    """
    plan = _plan(motion, dict(result.mapping), result.profile)
    _, ps, ts = _source_fk(motion)
    ref_motion, ref_frame = reference if reference is not None else (motion, 0)
    _, p_ref, t_ref = _source_fk(_frame(ref_motion, ref_frame))
    src_leg = 0.5 * sum(
        _leg_length(ps, [int(plan.src[CANONICAL.index[f"{s}_{n}"]]) for n in _LEG]) for s in "lr"
    )
    _reference_rotations(plan, ref_motion, p_ref[0], t_ref[0], 1e-3 * src_leg, result.scale)
    gc, pc = fk_canonical(result.root_pos.astype(np.float64), result.rotations.astype(np.float64))
    out: list[BoneCheck] = []

    def angle(u: NDArray[Any], v: NDArray[Any]) -> NDArray[np.float64]:
        cos = np.sum(_unit(u) * _unit(v), axis=-1)
        return np.asarray(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))), dtype=np.float64)

    names = motion.names
    for a in range(_NC):
        if plan.src[a] < 0:
            continue
        kind: Literal["chain", "branch"] = "branch" if len(plan.next_mapped[a]) >= 2 else "chain"
        if a == 0:
            kind = "branch"
        for d in plan.next_mapped[a]:
            s = ps[:, plan.src[d]] - ps[:, plan.src[a]]
            if np.min(np.linalg.norm(s, axis=-1)) <= 1e-3 * src_leg:
                continue  # zero-length source bone: no direction to compare
            c = pc[:, d] - pc[:, a]
            out.append(
                BoneCheck(
                    f"{CANONICAL.names[a]}->{CANONICAL.names[d]}",
                    kind,
                    f"{names[plan.src[a]]}->{names[plan.src[d]]}",
                    angle(c, s),
                )
            )
    for c_j, (can, label) in plan.tips.items():
        st = _source_tip(motion, int(plan.src[c_j]), ps, ts, 1e-3 * src_leg)
        if st is None:
            continue
        c_vec = R.quat_rotate(gc[:, c_j], can)
        out.append(BoneCheck(f"{CANONICAL.names[c_j]}->tip", "end", label, angle(c_vec, st[0])))
    return out

"""Derived, read-only views of a motion database that the idle engine needs every tick.

Built once per database (and per process), shared by every character: foot positions and
root headings of every frame, transition clips grouped by their start posture, noise
amplitudes per principal component, and emotional resting-posture offsets.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core import rotations as R
from posecast.engine.core.ik import LEG_JOINTS, leg_fk
from posecast.engine.database.build import REPRESENTATIVE_REST_S, representative_rests
from posecast.engine.database.motiondb import ClipKind, MotionDB
from posecast.engine.idle.decisions import DecisionTables, build_tables

#: Number of full-body principal components that carry posture noise.
NOISE_COMPONENTS = 12


@dataclass(frozen=True)
class IdleLibrary:
    """Per-frame and per-clip tables derived from a MotionDB.

    Attributes:
        db: the database.
        foot_pos: ``(F, 2, 3)`` float32, left/right ankle positions of every frame in the
            clip's own space, metres.
        root_yaw: ``(F,)`` float32, heading of the root about +Y, radians.
        transitions_from: for each posture category (0 left, 1 right, 2 both), the
            balance-shift clip indices that start in it, ``(n_c,)`` int64: the
            TRANSITION clips; for a category that no transition leaves, its REST clips,
            played in place (a database of one resting posture, or of rests only, still
            moves: see ``in_place``).
        in_place: ``(3,)`` bool, the category's "shifts" are its REST clips.
        supplemental: ``(S,)`` int64 supplemental idle clip indices.
        hold_clips: ``(H,)`` int64 clips whose last frame a character may stand in when
            it is added: every shift of ``transitions_from``; without any, the
            supplemental idles; without those, every standing clip (GESTURE), then every
            clip (a database of gestures only still stands and breathes).
        noise_components: ``(K, 78)`` float32 full-body PCA rows carrying noise.
        noise_std: ``(K,)`` float32 spread of those PCs within resting motion: the
            pooled within-clip spread over the first seconds of each idle recording's
            representative rests (``database.build.representative_rests``).
        noise_freq: ``(K,)`` float32 base frequency of each PC's noise, Hz (slower for
            the early, larger components).
        style_points: ``(S2, 2)`` float32 emotion (e, a) of each emotional resting style.
        style_offsets: ``(S2, J, 3)`` float32 exp-map offsets of that style's resting
            posture from the neutral one (upper body only; zeros elsewhere).
        style_names: the styles' names, in the order of ``style_points``.
        decisions: idle-clip tables of the crowd's batched decisions (``decisions``).
        performer_pose: ``(P, J, 3)`` float32 mean exp maps of each performer's resting
            frames (REST clips; else its transitions; else all its clips), rows
            ``decisions.performers``: what a character's sway scales its pose about.
    """

    db: MotionDB
    foot_pos: NDArray[np.float32]
    root_yaw: NDArray[np.float32]
    transitions_from: tuple[NDArray[np.int64], ...]
    in_place: NDArray[np.bool_]
    supplemental: NDArray[np.int64]
    hold_clips: NDArray[np.int64]
    noise_components: NDArray[np.float32]
    noise_std: NDArray[np.float32]
    noise_freq: NDArray[np.float32]
    style_points: NDArray[np.float32]
    style_offsets: NDArray[np.float32]
    style_names: tuple[str, ...]
    decisions: DecisionTables
    performer_pose: NDArray[np.float32]


def _within_clip_std(db: MotionDB, clips: NDArray[np.int64], k: int,
                     max_frames: int | None = None) -> NDArray[np.float64]:  # fmt: skip
    """Pooled within-clip standard deviation of the first ``k`` full-body PCs (over each
    clip's first ``max_frames`` frames, if given)."""
    pca = db.pca_full
    comps = np.asarray(pca.components[:k], dtype=np.float64)
    sq = np.zeros(k)
    n = 0
    for c in clips:
        s, e = int(db.clip_start[c]), int(db.clip_stop[c])
        if max_frames is not None:
            e = min(e, s + max_frames)
        if e - s < 3:
            continue
        root = np.asarray(db.root_pos[s:e], dtype=np.float64)
        root = root - root.mean(axis=0)
        x = np.concatenate([root, np.asarray(db.expmap[s:e], np.float64).reshape(e - s, -1)], 1)
        proj = (x - x.mean(axis=0)) @ comps.T
        sq += np.sum(proj**2, axis=0)
        n += e - s - 1
    return np.sqrt(sq / max(n, 1))


def build_library(db: MotionDB) -> IdleLibrary:
    """Derive the idle engine's tables from ``db`` (vectorized over all frames)."""
    rot = np.asarray(db.rotations, dtype=np.float64)
    root_pos = np.asarray(db.root_pos, dtype=np.float64)
    _, pos = leg_fk(root_pos, rot[:, 0], rot[:, LEG_JOINTS])
    foot_pos = pos[:, :, 2].astype(np.float32)
    root_yaw = R.quat_yaw(rot[:, 0]).astype(np.float32)

    kind = np.asarray(db.clip_kind)
    trans = np.flatnonzero(kind == int(ClipKind.TRANSITION))
    rests = np.flatnonzero(kind == int(ClipKind.REST))
    frm = np.asarray(db.clip_from)
    transitions_from, in_place = _shifts(trans, rests, frm)
    supplemental = np.flatnonzero(kind == int(ClipKind.SUPPLEMENTAL))
    hold = np.concatenate(transitions_from)
    if hold.size == 0:
        hold = supplemental
    if hold.size == 0:
        hold = np.flatnonzero(kind == int(ClipKind.GESTURE))
    if hold.size == 0:
        hold = np.arange(db.num_clips, dtype=np.int64)

    k = min(NOISE_COMPONENTS, db.pca_full.num_components)
    # posture noise: the spread within the rests that stand for each idle recording (the
    # same ones, and the same seconds, as the compact built-in database keeps)
    seconds = (np.asarray(db.clip_stop) - np.asarray(db.clip_start)) / db.fps
    chosen = representative_rests(kind, db.clip_sources, frm, seconds)
    # (no REST clip at all: the spread within the balance shifts, an upper bound)
    idle_clips = chosen if chosen.size else trans
    first = round(REPRESENTATIVE_REST_S * db.fps)
    noise_std = _within_clip_std(db, idle_clips, k, first).astype(np.float32)
    noise_freq = (0.25 * np.sqrt(np.arange(1, k + 1))).astype(np.float32)

    points, offsets, names = _style_offsets(db, rests)
    decisions = build_tables(db, transitions_from, supplemental)
    return IdleLibrary(
        db=db,
        foot_pos=_ro(foot_pos),
        root_yaw=_ro(root_yaw),
        transitions_from=tuple(_ro(t) for t in transitions_from),
        in_place=_ro(in_place),
        supplemental=_ro(supplemental),
        hold_clips=_ro(hold.astype(np.int64)),
        noise_components=_ro(np.asarray(db.pca_full.components[:k], dtype=np.float32)),
        noise_std=_ro(noise_std),
        noise_freq=_ro(noise_freq),
        style_points=_ro(points),
        style_offsets=_ro(offsets),
        style_names=names,
        decisions=decisions,
        performer_pose=_ro(_performer_poses(db, decisions.clip_performer,
                                            len(decisions.performers))),
    )  # fmt: skip


def _performer_poses(db: MotionDB, clip_performer: NDArray[np.int64], n: int
                     ) -> NDArray[np.float32]:  # fmt: skip
    """``(n, J, 3)`` each performer's mean resting pose (``IdleLibrary.performer_pose``)."""
    kind = np.asarray(db.clip_kind)
    out = np.zeros((max(n, 1), db.skeleton.num_joints, 3), np.float32)
    starts, stops = np.asarray(db.clip_start), np.asarray(db.clip_stop)
    for p in range(n):
        mine = clip_performer == p
        for k in (ClipKind.REST, ClipKind.TRANSITION, None):
            sel = np.flatnonzero(mine & (kind == int(k) if k is not None else mine))
            if sel.size:
                break
        frames = np.concatenate([np.arange(starts[c], stops[c]) for c in sel])
        out[p] = np.asarray(db.expmap[frames], np.float64).mean(axis=0)
    return out


def _shifts(
    trans: NDArray[np.int64], rests: NDArray[np.int64], frm: NDArray[np.int8]
) -> tuple[tuple[NDArray[np.int64], ...], NDArray[np.bool_]]:
    """The balance shifts out of each category (``IdleLibrary.transitions_from``) and
    whether they are REST clips played in place (``in_place``)."""
    out = []
    in_place = np.zeros(3, bool)
    for c in range(3):
        t = trans[frm[trans] == c]
        if t.size == 0:
            t = rests[frm[rests] == c]
            in_place[c] = t.size > 0
        out.append(t.astype(np.int64))
    return tuple(out), in_place


def _ro(a: NDArray[Any]) -> NDArray[Any]:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _style_offsets(
    db: MotionDB, rests: NDArray[np.int64]
) -> tuple[NDArray[np.float32], NDArray[np.float32], tuple[str, ...]]:
    """Mean upper-body resting posture of each emotional style minus the neutral one."""
    from posecast.engine.core.skeleton import NUM_JOINTS, UPPER_MASK

    by_style: dict[str, list[int]] = {}
    for c in rests:
        style = db.clip_styles[int(c)]
        if style:
            by_style.setdefault(style, []).append(int(c))
    neutral = by_style.pop("normal", None)
    empty = (np.zeros((0, 2), np.float32), np.zeros((0, NUM_JOINTS, 3), np.float32), ())
    if not neutral or not by_style:
        return empty

    def mean_pose(clips: list[int]) -> NDArray[np.float64]:
        frames = np.concatenate([np.arange(db.clip_start[c], db.clip_stop[c]) for c in clips])
        return np.asarray(db.expmap[frames], dtype=np.float64).mean(axis=0)

    base = mean_pose(neutral)
    names = tuple(sorted(by_style))
    points = np.zeros((len(names), 2), np.float32)
    offsets = np.zeros((len(names), NUM_JOINTS, 3), np.float32)
    for i, s in enumerate(names):
        iv = np.asarray(db.clip_emotion_end[by_style[s]], dtype=np.float64).mean(axis=0)
        points[i] = [(iv[0] + iv[1]) / 2, (iv[2] + iv[3]) / 2]
        off = mean_pose(by_style[s]) - base
        off[~UPPER_MASK] = 0.0
        offsets[i] = off
    return points, offsets, names

"""Measures of synthesized motion: pops, foot sliding, posture variation.

Used by the tests that hold the idle engine to the paper's claims and by the benchmark
that reports them. ``record`` runs a crowd and keeps, per tick, only what the measures
need, so ten minutes of twenty characters fit in a few megabytes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core import rotations as R
from posecast.engine.core.ik import LEG_JOINTS, leg_fk
from posecast.engine.database.motiondb import ClipKind, MotionDB
from posecast.engine.database.pca import full_posture_vectors
from posecast.engine.idle.crowd import Crowd, Event, Phase

#: Clip kinds the idle engine plays.
IDLE_KINDS = (ClipKind.REST, ClipKind.TRANSITION, ClipKind.SUPPLEMENTAL)


@dataclass
class Recording:
    """What ``record`` kept of a simulation (T ticks, N characters).

    Attributes:
        step: ``(T, N)`` float32, largest local joint rotation change of each character
            from the previous tick, radians (0 on the first tick).
        feet: ``(T, N, 2, 3)`` float32 left/right ankle positions in the scene, metres.
        phase: ``(T, N)`` int8, ``crowd.Phase`` of each character at each tick.
        pcs: ``(T, N, K)`` float32 full-body PC coefficients of each character's pose in
            character space (root relative to its position at the tick of recording).
        events: the crowd's decisions.
        first_tick: tick number of row 0.
    """

    step: NDArray[np.float32]
    feet: NDArray[np.float32]
    phase: NDArray[np.int8]
    pcs: NDArray[np.float32]
    events: list[Event]
    first_tick: int


def record(crowd: Crowd, ticks: int, start: int = 1, pcs: int = 10) -> Recording:
    """Step ``crowd`` for ``ticks`` ticks from ``start`` and keep the measures' inputs."""
    crowd.record_events = True
    n = crowd.num_characters
    step = np.zeros((ticks, n), np.float32)
    feet = np.zeros((ticks, n, 2, 3), np.float32)
    phase = np.zeros((ticks, n), np.int8)
    coef = np.zeros((ticks, n, pcs), np.float32)
    comps = np.asarray(crowd.db.pca_full.components[:pcs], np.float64)
    mean = np.asarray(crowd.db.pca_full.mean, np.float64)
    prev: NDArray[Any] | None = None
    for t in range(ticks):
        p = crowd.step(start + t)
        if prev is not None:
            step[t] = R.quat_angle(prev, p.rotations).max(axis=1)
        prev = p.rotations
        feet[t] = p.feet
        phase[t] = crowd.phase[p.slots]
        # Character space: remove the scene placement from the root.
        root = p.root_pos.astype(np.float64) - crowd.position[p.slots]
        vec = np.concatenate([root, p.expmap.reshape(n, -1).astype(np.float64)], axis=1)
        coef[t] = (vec - mean) @ comps.T
    return Recording(step, feet, phase, coef, list(crowd.events), start)


def junction_steps(rec: Recording, crowd: Crowd, slots: NDArray[np.int64]) -> NDArray[np.float32]:
    """Per-tick rotation changes within the cross-fade after every clip start."""
    row = {int(s): i for i, s in enumerate(slots)}
    out = []
    for e in rec.events:
        if e.kind == "rest" or e.slot not in row:
            continue
        t0 = e.tick - rec.first_tick
        t1 = t0 + int(crowd.blend_ticks[e.slot]) + 2
        out.append(rec.step[max(t0, 1) : min(t1, rec.step.shape[0]), row[e.slot]])
    return np.concatenate(out) if out else np.zeros(0, np.float32)


def source_steps(db: MotionDB, kinds: tuple[ClipKind, ...] = IDLE_KINDS) -> NDArray[np.float32]:
    """Largest local joint rotation change between consecutive frames inside source clips.

    One value per frame pair (max over joints), at the database frame rate, radians.
    """
    vals = []
    for c in np.flatnonzero(np.isin(db.clip_kind, [int(k) for k in kinds])):
        s, e = int(db.clip_start[c]), int(db.clip_stop[c])
        if e - s >= 2:
            q = np.asarray(db.rotations[s:e], np.float64)
            vals.append(R.quat_angle(q[:-1], q[1:]).max(axis=1))
    return np.concatenate(vals).astype(np.float32)


def _segments(phase: NDArray[np.int8], value: int) -> list[tuple[int, int]]:
    """Half-open [start, stop) runs where ``phase == value`` in one character's column."""
    on = np.concatenate([[False], phase == value, [False]])
    d = np.diff(on.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def rest_foot_motion(rec: Recording, skip: int = 0) -> NDArray[np.float64]:
    """For every rest of every character, how far each foot moved from its place, metres.

    Returns ``(R,)``: the largest displacement of either ankle from its position at the
    rest's first tick (after ``skip`` ticks) over the rest.
    """
    out = []
    for i in range(rec.phase.shape[1]):
        for a, b in _segments(rec.phase[:, i], int(Phase.REST)):
            a = a + skip
            if b - a < 2:
                continue
            f = rec.feet[a:b, i].astype(np.float64)
            out.append(float(np.linalg.norm(f - f[0], axis=-1).max()))
    return np.array(out)


def shift_foot_slide(rec: Recording, db: MotionDB) -> NDArray[np.float64]:
    """For every balance shift: the slide of each foot planted throughout its source clip.

    A foot counts as planted when the database marks it in contact on every frame of the
    clip. Returns ``(S,)`` largest horizontal displacement from the shift's first tick,
    metres.
    """
    out = []
    for i in range(rec.phase.shape[1]):
        for a, b in _segments(rec.phase[:, i], int(Phase.SHIFT)):
            ev = [e for e in rec.events
                  if e.kind == "shift" and e.tick - rec.first_tick == a]  # fmt: skip
            if not ev:
                continue
            c = ev[0].clip
            s, e = int(db.clip_start[c]), int(db.clip_stop[c])
            planted = np.asarray(db.contacts[s:e]).all(axis=0)
            f = rec.feet[a:b, i][:, planted][..., [0, 2]].astype(np.float64)
            if f.size:
                out.append(float(np.linalg.norm(f - f[0], axis=-1).max()))
    return np.array(out)


def source_shift_slide(db: MotionDB) -> NDArray[np.float64]:
    """The same measure as ``shift_foot_slide`` on the source transition clips themselves."""
    out = []
    for c in np.flatnonzero(db.clip_kind == int(ClipKind.TRANSITION)):
        s, e = int(db.clip_start[c]), int(db.clip_stop[c])
        planted = np.asarray(db.contacts[s:e]).all(axis=0)
        if not planted.any():
            continue
        rot = np.asarray(db.rotations[s:e], np.float64)
        _, pos = leg_fk(np.asarray(db.root_pos[s:e], np.float64), rot[:, 0], rot[:, LEG_JOINTS])
        f = pos[:, planted, 2][..., [0, 2]]
        out.append(float(np.linalg.norm(f - f[0], axis=-1).max()))
    return np.array(out)


def source_rest_foot_motion(db: MotionDB) -> NDArray[np.float64]:
    """Largest ankle displacement within each source REST clip, metres."""
    out = []
    for c in np.flatnonzero(db.clip_kind == int(ClipKind.REST)):
        s, e = int(db.clip_start[c]), int(db.clip_stop[c])
        rot = np.asarray(db.rotations[s:e], np.float64)
        _, pos = leg_fk(np.asarray(db.root_pos[s:e], np.float64), rot[:, 0], rot[:, LEG_JOINTS])
        f = pos[:, :, 2]
        out.append(float(np.linalg.norm(f - f[0], axis=-1).max()))
    return np.array(out)


def within_rest_pc_spread(rec: Recording) -> NDArray[np.float64]:
    """Pooled within-rest standard deviation of each recorded PC, ``(K,)``."""
    sq = np.zeros(rec.pcs.shape[2])
    n = 0
    for i in range(rec.phase.shape[1]):
        for a, b in _segments(rec.phase[:, i], int(Phase.REST)):
            if b - a < 3:
                continue
            x = rec.pcs[a:b, i].astype(np.float64)
            sq += ((x - x.mean(axis=0)) ** 2).sum(axis=0)
            n += b - a - 1
    return np.sqrt(sq / max(n, 1))


def source_rest_pc_spread(db: MotionDB, k: int = 10) -> NDArray[np.float64]:
    """Pooled within-clip standard deviation of the first ``k`` PCs in source REST clips."""
    comps = np.asarray(db.pca_full.components[:k], np.float64)
    sq = np.zeros(k)
    n = 0
    for c in np.flatnonzero(db.clip_kind == int(ClipKind.REST)):
        s, e = int(db.clip_start[c]), int(db.clip_stop[c])
        if e - s < 3:
            continue
        v = full_posture_vectors(np.asarray(db.root_pos[s:e]), np.asarray(db.expmap[s:e]))
        x = (np.asarray(v, np.float64) - db.pca_full.mean) @ comps.T
        sq += ((x - x.mean(axis=0)) ** 2).sum(axis=0)
        n += e - s - 1
    return np.sqrt(sq / max(n, 1))

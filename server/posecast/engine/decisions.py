"""Read-only per-database tables for the crowd's idle decisions, and their look-ups.

A decision (``Crowd``: a rest ends, pick the next balance shift or supplemental idle)
filters the database's *idle clips* (balance-shift transitions and supplemental idles) by
start posture, emotion interval, performer and junction gap, then draws one. For a whole
tick's due characters at once this is a few boolean ``(R, I)`` matrices over the ``I``
idle clips, built from the tables below, which are computed once per database and shared
by every crowd (``IdleLibrary.decisions``).

Columns (the ``I`` idle clips) are ordered as the candidate lists of the per-character
rules: transitions starting in posture 0 (ascending clip index), then 1, then 2, then the
supplemental idles; so "the k-th candidate" of any subset is the same clip in both.

The *junction gap* from a database frame to a clip is the largest joint rotation (radians,
joints below the root) between that frame and the clip's first frame: ``2 arccos |a . b|``
per joint, maximised (``gap_from_frames``). A resting character holds the last frame of
the clip it played, so ``gap`` tabulates it from the last frame of every idle clip.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .motiondb import MotionDB


@dataclass(frozen=True)
class DecisionTables:
    """Idle-clip tables of one database (all arrays read-only).

    Attributes (``I`` idle clips, ``C`` database clips, ``J`` joints):
        clips: ``(I,)`` int64 database clip of each column.
        column: ``(C,)`` int64 column of each database clip, -1 for non-idle clips.
        supplemental: ``(I,)`` bool, the column is a supplemental idle (else a transition).
        start: ``(I,)`` int8 resting posture a transition starts in (-1 for supplementals).
        end: ``(I,)`` int8 resting posture a transition ends in (-1 for supplementals).
        intervals: ``(I, 4)`` float32 target emotion interval ``[e_min, e_max, a_min,
            a_max]`` (``clip_emotion_end``).
        neutral: ``(I,)`` bool, member of the neutral fallback set.
        performer: ``(I,)`` int64 performer id (index into ``performers``).
        clip_performer: ``(C,)`` int64 performer id of every database clip.
        performers: the performer names, sorted.
        first_rot: ``(I, J - 1, 4)`` float64 first-frame rotations below the root (w, x,
            y, z).
        last_frame: ``(I,)`` int64 database frame index of each column's last frame.
        gap: ``(I, I)`` float64 junction gap, radians, from the last frame of the row's
            clip to the first frame of the column's clip.
    """

    clips: NDArray[np.int64]
    column: NDArray[np.int64]
    supplemental: NDArray[np.bool_]
    start: NDArray[np.int8]
    end: NDArray[np.int8]
    intervals: NDArray[np.float32]
    neutral: NDArray[np.bool_]
    performer: NDArray[np.int64]
    clip_performer: NDArray[np.int64]
    performers: tuple[str, ...]
    first_rot: NDArray[np.float64]
    last_frame: NDArray[np.int64]
    gap: NDArray[np.float64]

    @property
    def num_columns(self) -> int:
        return int(self.clips.shape[0])


def build_tables(
    db: MotionDB, transitions_from: tuple[NDArray[np.int64], ...], supplemental: NDArray[np.int64]
) -> DecisionTables:
    """The tables of ``db`` given its transitions grouped by start posture and its
    supplemental idles (``IdleLibrary.transitions_from`` / ``.supplemental``)."""
    trans = np.concatenate([np.asarray(t, np.int64) for t in transitions_from])
    clips = np.concatenate([trans, np.asarray(supplemental, np.int64)])
    column = np.full(len(db.clip_performers), -1, np.int64)
    column[clips] = np.arange(clips.size)
    supp = np.zeros(clips.size, bool)
    supp[trans.size :] = True
    start = np.where(supp, -1, np.asarray(db.clip_from)[clips]).astype(np.int8)
    end = np.where(supp, -1, np.asarray(db.clip_to)[clips]).astype(np.int8)
    names, ids = np.unique(np.asarray(db.clip_performers, dtype=object).astype(str),
                           return_inverse=True)  # fmt: skip
    clip_start = np.asarray(db.clip_start, np.int64)
    rot = np.asarray(db.rotations)
    first_rot = np.ascontiguousarray(rot[clip_start[clips], 1:], np.float64)
    last_frame = np.asarray(db.clip_stop, np.int64)[clips] - 1
    gap = gap_from_frames(rot, first_rot, last_frame) if clips.size else np.zeros((0, 0))
    return DecisionTables(
        clips=_ro(clips),
        column=_ro(column),
        supplemental=_ro(supp),
        start=_ro(start),
        end=_ro(end),
        intervals=_ro(np.asarray(db.clip_emotion_end, np.float32)[clips]),
        neutral=_ro(np.asarray(db.clip_neutral, bool)[clips]),
        performer=_ro(ids.astype(np.int64)[clips]),
        clip_performer=_ro(ids.astype(np.int64)),
        performers=tuple(str(n) for n in names),
        first_rot=_ro(first_rot),
        last_frame=_ro(last_frame),
        gap=_ro(gap),
    )


def gap_from_frames(
    rotations: Any, first_rot: NDArray[np.float64], frames: NDArray[np.int64]
) -> NDArray[np.float64]:
    """``(R, I)`` float64 junction gaps (radians) from database ``frames (R,)`` to every
    column's first frame; ``rotations (F, J, 4)`` the database's (w, x, y, z)."""
    out = np.empty((frames.shape[0], first_rot.shape[0]))
    for r, f in enumerate(frames.tolist()):  # one (I, J - 1) product per frame
        here = np.asarray(rotations[f, 1:], dtype=np.float64)
        d = np.abs(np.einsum("...jc,jc->...j", first_rot, here))
        out[r] = 2.0 * np.arccos(np.clip(d.min(axis=-1), 0.0, 1.0))
    return out


def gap_rows(
    tables: DecisionTables, rotations: Any, clips: NDArray[np.int64], frames: NDArray[np.int64]
) -> NDArray[np.float64]:
    """``(R, I)`` junction gaps from ``frames (R,)``, each shown while playing ``clips
    (R,)``: the table's row where the frame is that clip's last one (a resting character),
    computed otherwise."""
    col = tables.column[clips]
    held = col >= 0
    held[held] = tables.last_frame[col[held]] == frames[held]
    if held.all():
        return tables.gap[col]
    out = np.empty((clips.shape[0], tables.num_columns))
    out[held] = tables.gap[col[held]]
    out[~held] = gap_from_frames(rotations, tables.first_rot, frames[~held])
    return out


def kth_true(mask: NDArray[np.bool_], k: NDArray[np.int64]) -> NDArray[np.int64]:
    """``(R,)`` column of the ``k[r]``-th (0-based) True of each row of ``mask (R, I)``
    (requires ``0 <= k[r] < mask[r].sum()``)."""
    if mask.shape[0] == 0:
        return np.zeros(0, np.int64)
    return (np.cumsum(mask, axis=1) <= k[:, None]).sum(axis=1)


def prefer(pool: NDArray[np.bool_], sub: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Row-wise preference ``(R, I)`` bool: the row of ``sub`` (a subset of ``pool``'s)
    where ``pool``'s row holds more than one clip and ``sub``'s is not empty, else
    ``pool``'s row (a filter that applies only when there is a choice, and never empties
    a row)."""
    use = (pool.sum(axis=1) > 1) & sub.any(axis=1)
    return np.where(use[:, None], sub, pool)


def _ro(a: NDArray[Any]) -> NDArray[Any]:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a

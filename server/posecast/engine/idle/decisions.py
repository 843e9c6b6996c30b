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

A tick's masks are *bit rows*: ``(R, W)`` uint64, column ``c`` in bit ``c % 64`` of word
``c // 64`` (``pack_rows``/``unpack_rows``), so that combining, counting and preferring
rows costs a few operations on ``W = ceil(I / 64)`` words per character instead of ``I``
booleans. *Candidate pools* (``CandidatePools``) hold, for each distinct clip mask a
crowd's profiles use (their performers), the columns a decision starts from in every
resting posture, as bit rows that a tick's decisions gather; ``ColumnWords`` holds the
per-column facts of the emotional selection (target intervals, neutral set, performers).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.database.motiondb import MotionDB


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
        words: the columns' intervals, neutral set and performers as bit rows.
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
    words: ColumnWords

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
    intervals = np.asarray(db.clip_emotion_end, np.float32)[clips]
    neutral = np.asarray(db.clip_neutral, bool)[clips]
    performer = ids.astype(np.int64)[clips]
    return DecisionTables(
        clips=_ro(clips),
        column=_ro(column),
        supplemental=_ro(supp),
        start=_ro(start),
        end=_ro(end),
        intervals=_ro(intervals),
        neutral=_ro(neutral),
        performer=_ro(performer),
        clip_performer=_ro(ids.astype(np.int64)),
        performers=tuple(str(n) for n in names),
        first_rot=_ro(first_rot),
        last_frame=_ro(last_frame),
        gap=_ro(gap),
        words=ColumnWords.build(intervals, neutral, performer, len(names)),
    )


class CandidatePools:
    """The candidate columns of the clip masks a crowd's profiles use, one row per mask.

    Row 0 allows every idle clip; ``row_of`` adds a row for each further distinct mask.
    Attributes (``M`` rows, bit rows of ``W`` words over the ``I`` columns; posture ``p``
    in -1 .. 2 at index ``p + 1``, target posture ``q`` in 0 .. 2):

        supplemental: ``(M, W)`` uint64, the allowed supplemental idles.
        has_supplemental: ``(M,)`` bool, some supplemental idle is allowed.
        has_shift: ``(M,)`` bool, some balance shift (transition) is allowed.
        shifts: ``(M, 4, W)`` uint64, the allowed shifts starting in ``p``, or every
            allowed shift where none does.
        shifts_to: ``(M, 4, 3, W)`` uint64, the allowed shifts from ``p`` to ``q``.
        has_shift_to: ``(M, 4, 3)`` bool, ``shifts_to`` is not empty.
    """

    def __init__(self, tables: DecisionTables) -> None:
        self.tables = tables
        self._rows: dict[bytes, int] = {}
        w = num_words(tables.num_columns)
        self.supplemental = np.zeros((0, w), np.uint64)
        self.has_supplemental = np.zeros(0, bool)
        self.has_shift = np.zeros(0, bool)
        self.shifts = np.zeros((0, 4, w), np.uint64)
        self.shifts_to = np.zeros((0, 4, 3, w), np.uint64)
        self.has_shift_to = np.zeros((0, 4, 3), bool)
        self.row_of(None)

    def row_of(self, allowed: NDArray[np.bool_] | None) -> int:
        """The row of ``allowed`` (``(I,)`` bool over the columns, None: every column),
        added if new."""
        t = self.tables
        allowed = np.ones(t.num_columns, bool) if allowed is None else np.asarray(allowed, bool)
        key = allowed.tobytes()
        row = self._rows.get(key)
        if row is not None:
            return row
        supp = allowed & t.supplemental
        trans = allowed & ~t.supplemental
        start = trans[None, :] & (t.start[None, :] == np.arange(-1, 3)[:, None])  # (4, I)
        shifts = np.where(start.any(axis=1)[:, None], start, trans[None, :])
        shifts_to = start[:, None, :] & (t.end == np.arange(3)[:, None])[None]  # (4, 3, I)
        w = self.supplemental.shape[1]
        self.supplemental = np.concatenate([self.supplemental, pack_rows(supp[None])])
        self.has_supplemental = np.append(self.has_supplemental, supp.any())
        self.has_shift = np.append(self.has_shift, trans.any())
        self.shifts = np.concatenate([self.shifts, pack_rows(shifts)[None]])
        to = pack_rows(shifts_to.reshape(12, -1)).reshape(1, 4, 3, w)
        self.shifts_to = np.concatenate([self.shifts_to, to])
        self.has_shift_to = np.concatenate([self.has_shift_to, shifts_to.any(axis=2)[None]])
        row = self._rows[key] = len(self._rows)
        return row


@dataclass(frozen=True)
class ColumnWords:
    """Per-column facts of the emotional selection as bit rows (``W`` words over ``I``
    columns), for ``emotion_select.eligible_words``.

    Attributes:
        bounds: ``(4, I)`` float32, each of the intervals' bounds ``e_min, e_max, a_min,
            a_max`` sorted ascending.
        within: ``(4, I + 1, W)`` uint64, row ``j`` of bound ``b``: the columns whose
            bound ``b`` admits a value ``v`` with ``j = searchsorted(bounds[b], v, side)``:
            for the lower bounds (``b`` = 0, 2; side "right") the ``j`` lowest, those
            ``<= v``; for the upper bounds (1, 3; side "left") all but the ``j`` lowest,
            those ``>= v``.
        neutral: ``(W,)`` uint64, the neutral fallback set.
        performer: ``(P, W)`` uint64, the columns of each performer id.
        other_than: ``(I + 1, W)`` uint64, row ``c``: every column but ``c``; row ``I``:
            every column.
    """

    bounds: NDArray[np.float32]
    within: NDArray[np.uint64]
    neutral: NDArray[np.uint64]
    performer: NDArray[np.uint64]
    other_than: NDArray[np.uint64]

    @classmethod
    def build(cls, intervals: NDArray[Any], neutral: NDArray[np.bool_],
              performer: NDArray[np.int64], num_performers: int) -> ColumnWords:  # fmt: skip
        """From ``intervals (I, 4)`` float32 ``[e_min, e_max, a_min, a_max]``, ``neutral
        (I,)`` and ``performer (I,)`` ids below ``num_performers``."""
        iv = np.asarray(intervals, np.float32).reshape(-1, 4)
        i = iv.shape[0]
        order = np.argsort(iv, axis=0, kind="stable").T  # (4, I)
        bounds = np.take_along_axis(iv.T, order, axis=1)
        within = np.zeros((4, i + 1, i), bool)
        lowest = np.arange(i + 1)[:, None] > np.arange(i)[None, :]  # row j: the j first
        for b in range(4):
            inside = lowest if b % 2 == 0 else ~lowest
            within[b][:, order[b]] = inside
            within[b][:, np.isnan(iv[:, b])] = False  # a NaN bound admits nothing
        pids = np.arange(max(num_performers, 1))[:, None]
        return cls(
            bounds=_ro(bounds),
            within=_ro(pack_rows(within.reshape(4 * (i + 1), i)).reshape(4, i + 1, -1)),
            neutral=_ro(pack_rows(np.asarray(neutral, bool)[None])[0]),
            performer=_ro(pack_rows(np.asarray(performer)[None, :] == pids)),
            other_than=_ro(pack_rows(~np.eye(i + 1, i, dtype=bool))),
        )


# --------------------------------------------------------------------------- bit rows
def num_words(i: int) -> int:
    """Words of a bit row over ``i`` columns."""
    return max(1, -(-i // 64))


def pack_rows(mask: NDArray[np.bool_]) -> NDArray[np.uint64]:
    """``(R, W)`` uint64 bit rows of ``mask (R, I)`` bool (padding bits zero)."""
    r, i = mask.shape
    b = np.zeros((r, 8 * num_words(i)), np.uint8)
    b[:, : -(-i // 8)] = np.packbits(mask, axis=1, bitorder="little")
    return b.view(np.uint64)


def unpack_rows(words: NDArray[np.uint64], i: int) -> NDArray[np.bool_]:
    """``(R, I)`` bool, the first ``i`` columns of the bit rows ``words (R, W)``."""
    bits = np.unpackbits(np.ascontiguousarray(words).view(np.uint8), axis=1, count=i,
                         bitorder="little")  # fmt: skip
    return bits.view(bool)


def any_rows(words: NDArray[np.uint64]) -> NDArray[np.bool_]:
    """``(R,)`` bool, the bit row holds a column."""
    return np.asarray(words.any(axis=1))


def count_rows(words: NDArray[np.uint64]) -> NDArray[np.int64]:
    """``(R,)`` int64, the number of columns in each bit row."""
    return np.asarray(np.bitwise_count(words).sum(axis=1, dtype=np.int64))


def prefer_rows(pool: NDArray[np.uint64], sub: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """``prefer`` on bit rows ``(R, W)``."""
    use = (count_rows(pool) > 1) & any_rows(sub)
    return np.where(use[:, None], sub, pool)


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
    r, i = mask.shape
    if r == 0:
        return np.zeros(0, np.int64)
    at = np.flatnonzero(mask)  # the Trues in row-major order
    first = np.arange(r) * i
    return at[np.searchsorted(at, first) + k] - first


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

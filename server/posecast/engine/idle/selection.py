"""Emotional clip selection (section 3.3.1): target intervals with a neutral fallback.

``select_transition`` applies the rules to one character's candidate list;
``eligible_transitions`` applies the same rules to many characters at once, each row a
boolean mask over the same clips, and ``eligible_words`` to bit rows (``decisions``: the
crowd's batched decisions); drawing uniformly among a row's eligible clips then gives what
``select_transition`` would.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from posecast.engine.database.motiondb import MotionDB
from posecast.engine.idle.decisions import (
    ColumnWords,
    any_rows,
    pack_rows,
    prefer_rows,
    unpack_rows,
)


def interval_contains(intervals: NDArray[Any], point: NDArray[Any]) -> NDArray[np.bool_]:
    """Which of ``intervals (n, 4)`` ``[e_min, e_max, a_min, a_max]`` contain ``point (2,)``."""
    e, a = float(point[0]), float(point[1])
    iv = np.asarray(intervals)
    return (iv[:, 0] <= e) & (e <= iv[:, 1]) & (iv[:, 2] <= a) & (a <= iv[:, 3])


def select_transition(
    db: MotionDB,
    candidates: NDArray[np.int64],
    emotion: NDArray[Any],
    rng: np.random.Generator,
    avoid: int = -1,
    performer: str | None = None,
) -> tuple[int, bool]:
    """Pick one of ``candidates`` (clip indices) for the emotion ``(e_e, e_a)``.

    Only clips whose *target* (end) interval contains the emotion are eligible; when none
    is, the neutral set among the candidates is used, and when that is empty too, all
    candidates. Among the eligible clips, those recorded by ``performer`` (the one the
    character is playing now) are preferred when there are any — a character stays one
    person, whose arms and stance do not jump between recordings — and one is drawn
    uniformly, avoiding ``avoid`` (the clip played last) when there is a choice.
    Returns ``(clip, matched)`` where
    ``matched`` tells whether an interval contained the emotion.
    """
    if candidates.size == 0:
        raise ValueError("no candidate clips to choose from")
    inside = interval_contains(db.clip_emotion_end[candidates], emotion)
    matched = bool(inside.any())
    if matched:
        pool = candidates[inside]
    else:
        neutral = np.asarray(db.clip_neutral)[candidates]
        pool = candidates[neutral] if neutral.any() else candidates
    if performer is not None and pool.size > 1:
        same = np.asarray(db.clip_performers, dtype=object)[pool] == performer
        if same.any():
            pool = pool[same]
    if pool.size > 1 and avoid >= 0:
        keep = pool != avoid
        if keep.any():
            pool = pool[keep]
    return int(pool[rng.integers(pool.size)]), matched


def eligible_transitions(
    candidates: NDArray[np.bool_],
    emotion: NDArray[Any],
    intervals: NDArray[np.float32],
    neutral: NDArray[np.bool_],
    performer: NDArray[np.int64],
    current_performer: NDArray[np.int64],
    avoid: NDArray[np.int64],
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """``select_transition``'s pool for many characters at once, as masks over I clips.

    Args:
        candidates: ``(R, I)`` bool, each character's candidate clips (no row empty).
        emotion: ``(R, 2)`` (e_e, e_a) of each character.
        intervals: ``(I, 4)`` float32 target intervals ``[e_min, e_max, a_min, a_max]``
            (compared in float32, as ``interval_contains`` does).
        neutral: ``(I,)`` bool, the neutral fallback set.
        performer: ``(I,)`` int64 performer id of each clip.
        current_performer: ``(R,)`` int64 performer id of the clip each character plays.
        avoid: ``(R,)`` int64 column of the clip each character played last, -1 for none.

    Returns:
        ``(pool, matched)``: ``(R, I)`` bool, the clips one of which is drawn uniformly
        (same rules and order as ``select_transition``), and ``(R,)`` bool, whether a
        target interval contained the emotion.

    Raises:
        ValueError: a row of ``candidates`` is empty.
    """
    if candidates.shape[0] == 0:
        return candidates.copy(), np.zeros(0, bool)
    perf = np.asarray(performer, np.int64)
    cur = np.asarray(current_performer, np.int64)
    ids = int(max(perf.max(initial=0), cur.max(initial=0))) + 1
    words = ColumnWords.build(intervals, neutral, perf, ids)
    pool, matched = eligible_words(pack_rows(candidates), emotion, words, cur, avoid)
    return unpack_rows(pool, candidates.shape[1]), matched


def eligible_words(
    candidates: NDArray[np.uint64],
    emotion: NDArray[Any],
    words: ColumnWords,
    current_performer: NDArray[np.int64],
    avoid: NDArray[np.int64],
) -> tuple[NDArray[np.uint64], NDArray[np.bool_]]:
    """``eligible_transitions`` on bit rows: ``candidates (R, W)`` uint64 and the pool
    returned (``decisions.pack_rows``), the clips' facts in ``words``; ``emotion (R, 2)``,
    ``current_performer (R,)`` ids and ``avoid (R,)`` columns (-1: none) as there.

    Raises:
        ValueError: a row of ``candidates`` is empty.
    """
    if candidates.shape[0] == 0:
        return candidates.copy(), np.zeros(0, bool)
    if not any_rows(candidates).all():
        raise ValueError("no candidate clips to choose from")
    # the target interval contains the emotion (compared in float32, as
    # interval_contains does): four look-ups of the columns each bound admits
    e = np.asarray(emotion, np.float64).T.astype(np.float32)  # (2, R): rows of needles
    inside = candidates.copy()
    sides: tuple[Literal["left", "right"], ...] = ("right", "left", "right", "left")
    for b, side in enumerate(sides):
        j = np.searchsorted(words.bounds[b], e[b // 2], side=side)
        inside &= words.within[b].take(j, axis=0)
    matched = any_rows(inside)
    neut = candidates & words.neutral
    fallback = np.where(any_rows(neut)[:, None], neut, candidates)
    pool = np.where(matched[:, None], inside, fallback)
    pool = prefer_rows(pool, pool & words.performer.take(current_performer, axis=0))
    none = words.other_than.shape[0] - 1
    other = words.other_than.take(np.where(avoid >= 0, avoid, none), axis=0)
    return prefer_rows(pool, pool & other), matched

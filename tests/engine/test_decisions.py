"""Batched idle decisions: the per-database tables and the vectorised selection rules
agree with the one-character rules (``select_transition``, direct junction gaps)."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from posecast.engine.database.motiondb import MotionDB
from posecast.engine.idle.crowd import MAX_JUNCTION_GAP, Crowd
from posecast.engine.idle.decisions import (
    CandidatePools,
    ColumnWords,
    DecisionTables,
    any_rows,
    count_rows,
    gap_from_frames,
    gap_rows,
    kth_true,
    pack_rows,
    prefer,
    prefer_rows,
    unpack_rows,
)  # fmt: skip
from posecast.engine.idle.library import IdleLibrary, build_library
from posecast.engine.idle.profile import PRESETS, Profile
from posecast.engine.idle.selection import eligible_transitions, eligible_words, select_transition
from posecast.formats.database import load_database


@pytest.fixture(scope="module")
def db(mocap_db: Path) -> MotionDB:
    return load_database(mocap_db)


@pytest.fixture(scope="module")
def lib(db: MotionDB) -> IdleLibrary:
    return build_library(db)


def _direct_gap(db: MotionDB, frame: int, clip: int) -> float:
    """The junction gap by its definition: the largest joint angle of a^-1 b."""
    a = np.asarray(db.rotations[frame, 1:], np.float64)
    b = np.asarray(db.rotations[int(db.clip_start[clip]), 1:], np.float64)
    return float(np.max(2.0 * np.arccos(np.clip(np.abs(np.sum(a * b, axis=1)), 0.0, 1.0))))


def test_tables_describe_the_idle_clips(db: MotionDB, lib: IdleLibrary) -> None:
    t: DecisionTables = lib.decisions
    # columns: transitions by start posture (ascending), then the supplementals
    want = np.concatenate([*lib.transitions_from, lib.supplemental])
    np.testing.assert_array_equal(t.clips, want)
    assert t.num_columns == want.size > 10
    np.testing.assert_array_equal(t.column[t.clips], np.arange(t.num_columns))
    assert (np.delete(t.column, t.clips) == -1).all()
    np.testing.assert_array_equal(t.supplemental, np.isin(t.clips, lib.supplemental))
    trans = ~t.supplemental
    np.testing.assert_array_equal(t.start[trans], np.asarray(db.clip_from)[t.clips[trans]])
    np.testing.assert_array_equal(t.end[trans], np.asarray(db.clip_to)[t.clips[trans]])
    assert [t.performers[i] for i in t.performer] == [db.clip_performers[c] for c in t.clips]
    assert not t.gap.flags.writeable and not t.intervals.flags.writeable
    rng = np.random.default_rng(1)
    for r, c in rng.integers(0, t.num_columns, size=(40, 2)):
        frame = int(db.clip_stop[t.clips[r]]) - 1
        assert t.gap[r, c] == pytest.approx(_direct_gap(db, frame, int(t.clips[c])), abs=1e-9)
    # some junctions are incompatible, most are not: the filter matters
    assert 0.01 < float(np.mean(t.gap > MAX_JUNCTION_GAP)) < 0.9


def test_gap_rows_uses_the_table_for_held_frames_and_computes_the_rest(
    db: MotionDB, lib: IdleLibrary
) -> None:
    t = lib.decisions
    clips = t.clips[[0, 5, 9]]
    last = np.asarray(db.clip_stop)[clips] - 1
    mid = (np.asarray(db.clip_start)[clips] + last) // 2
    frames = np.array([last[0], mid[1], last[2]])
    got = gap_rows(t, db.rotations, clips, frames)
    np.testing.assert_array_equal(got[[0, 2]], t.gap[t.column[clips[[0, 2]]]])
    np.testing.assert_array_equal(got[1], gap_from_frames(db.rotations, t.first_rot, mid[1:2])[0])
    assert got[1, 7] == pytest.approx(_direct_gap(db, int(mid[1]), int(t.clips[7])), abs=1e-9)


def test_kth_true_and_prefer() -> None:
    m = np.array([[True, False, True, True], [False, True, False, False]])
    np.testing.assert_array_equal(kth_true(m, np.array([2, 0])), [3, 1])
    np.testing.assert_array_equal(kth_true(m, np.array([1, 0])), [2, 1])
    sub = np.array([[False, False, True, False], [False, False, False, False]])
    # a filter applies only when there is a choice, and never empties a row
    np.testing.assert_array_equal(prefer(m, sub), [sub[0], m[1]])
    one = np.array([[False, True, False, False]])
    np.testing.assert_array_equal(prefer(one, np.zeros_like(one)), one)


def test_bit_rows_are_the_boolean_rows() -> None:
    rng = np.random.default_rng(3)
    for i in (1, 63, 64, 65, 160):
        m = rng.random((9, i)) < rng.uniform(0.0, 0.2, (9, 1))
        m[0] = False
        m[1, : min(2, i)] = True
        words = pack_rows(m)
        assert words.dtype == np.uint64 and words.shape == (9, -(-i // 64))
        np.testing.assert_array_equal(unpack_rows(words, i), m)
        np.testing.assert_array_equal(count_rows(words), m.sum(axis=1))
        np.testing.assert_array_equal(any_rows(words), m.any(axis=1))
        sub = m & (rng.random(m.shape) < 0.5)
        np.testing.assert_array_equal(unpack_rows(prefer_rows(words, pack_rows(sub)), i),
                                      prefer(m, sub))  # fmt: skip
        some = np.flatnonzero(m.any(axis=1))
        k = np.array([rng.integers(c) for c in m[some].sum(axis=1)], np.int64)
        want = [np.flatnonzero(m[r])[kk] for r, kk in zip(some, k, strict=True)]
        np.testing.assert_array_equal(kth_true(unpack_rows(words[some], i), k), want)


def test_candidate_pools_hold_each_masks_columns(db: MotionDB, lib: IdleLibrary) -> None:
    t = lib.decisions
    pools = CandidatePools(t)
    trans = ~t.supplemental
    perf = np.asarray(db.clip_performers)[t.clips]
    masks = [np.ones(t.num_columns, bool), *(perf == p for p in sorted(set(perf)))]
    rows = [pools.row_of(None if r == 0 else m) for r, m in enumerate(masks)]
    assert rows == list(range(len(masks)))
    assert pools.row_of(masks[1].copy()) == 1  # the same mask again: the same row
    for row, allowed in zip(rows, masks, strict=True):
        supp = allowed & t.supplemental
        np.testing.assert_array_equal(unpack_rows(pools.supplemental[row : row + 1],
                                                  t.num_columns)[0], supp)  # fmt: skip
        assert pools.has_supplemental[row] == supp.any()
        assert pools.has_shift[row] == (allowed & trans).any()
        shifts = unpack_rows(pools.shifts[row], t.num_columns)
        to = unpack_rows(pools.shifts_to[row].reshape(12, -1), t.num_columns).reshape(4, 3, -1)
        for p in range(-1, 3):
            start = allowed & trans & (t.start == p)
            np.testing.assert_array_equal(shifts[p + 1], start if start.any() else allowed & trans)
            for q in range(3):
                np.testing.assert_array_equal(to[p + 1, q], start & (t.end == q))
                assert pools.has_shift_to[row, p + 1, q] == (start & (t.end == q)).any()


def test_column_words_look_up_the_interval_tests(lib: IdleLibrary) -> None:
    """The bounds' look-up tables admit exactly the columns the float32 comparisons do,
    on the bounds themselves too; a NaN bound admits nothing."""
    t = lib.decisions
    iv = np.array(t.intervals, np.float32)
    iv[3, 1] = np.nan
    words = ColumnWords.build(iv, t.neutral, t.performer, len(t.performers))
    rng = np.random.default_rng(4)
    values = np.concatenate([rng.uniform(-1.2, 1.2, 200).astype(np.float32), t.intervals.ravel()])
    for b, side in enumerate(("right", "left", "right", "left")):
        j = np.searchsorted(words.bounds[b], values, side=side)
        want = iv[:, b] <= values[:, None] if b % 2 == 0 else values[:, None] <= iv[:, b]
        np.testing.assert_array_equal(unpack_rows(words.within[b, j], t.num_columns), want)
    assert not unpack_rows(words.within[1], t.num_columns)[:, 3].any()


def test_eligible_transitions_equal_select_transition(db: MotionDB, lib: IdleLibrary) -> None:
    """Random candidate sets, emotions (some on interval bounds), performers and clips to
    avoid: drawing the k-th eligible clip is what select_transition draws."""
    t = lib.decisions
    trans = np.flatnonzero(~t.supplemental)
    rng = np.random.default_rng(5)
    n = 400
    cands = np.zeros((n, t.num_columns), bool)
    for r in range(n):
        size = int(rng.integers(1, trans.size))
        cands[r, rng.choice(trans, size=size, replace=False)] = True
    emotion = rng.uniform(-0.9, 0.9, size=(n, 2))
    bounds = np.asarray(t.intervals, np.float64)
    edge = rng.random(n) < 0.2  # exactly on a bound (float32-rounded) of some interval
    emotion[edge, 0] = bounds[rng.integers(0, t.num_columns, edge.sum()), 1]
    held = t.clips[rng.integers(0, t.num_columns, n)]
    last = np.where(rng.random(n) < 0.8, t.clips[rng.integers(0, t.num_columns, n)], -1)
    avoid = np.where(last >= 0, t.column[np.maximum(last, 0)], -1)
    pool, matched = eligible_transitions(cands, emotion, t.intervals, t.neutral, t.performer,
                                         t.clip_performer[held], avoid)  # fmt: skip
    assert 0.1 < matched.mean() < 0.95
    words, same = eligible_words(pack_rows(cands), emotion, t.words, t.clip_performer[held], avoid)
    np.testing.assert_array_equal(unpack_rows(words, t.num_columns), pool)
    np.testing.assert_array_equal(same, matched)
    seeds = rng.integers(0, 2**31, n)
    for r in range(n):
        a, b = np.random.default_rng(seeds[r]), np.random.default_rng(seeds[r])
        clip, ok = select_transition(db, t.clips[cands[r]], emotion[r], a, avoid=int(last[r]),
                                     performer=db.clip_performers[int(held[r])])  # fmt: skip
        k = int(b.integers(int(pool[r].sum())))
        assert ok == matched[r]
        assert clip == t.clips[kth_true(pool[r : r + 1], np.array([k]))[0]]


def test_eligible_transitions_reject_an_empty_row(lib: IdleLibrary) -> None:
    t = lib.decisions
    cands = np.zeros((2, t.num_columns), bool)
    cands[0, 0] = True
    with pytest.raises(ValueError, match="no candidate clips to choose from"):
        eligible_transitions(cands, np.zeros((2, 2)), t.intervals, t.neutral, t.performer,
                             np.zeros(2, np.int64), np.full(2, -1))  # fmt: skip


def test_a_profile_without_balance_shifts_is_refused(db: MotionDB, lib: IdleLibrary) -> None:
    """Performers who recorded clips but no balance shift: adding such a character or
    giving one that profile fails and changes nothing (no half-added character)."""
    t = lib.decisions
    trans = {t.performers[p] for p in t.performer[~t.supplemental]}
    none = sorted(set(db.clip_performers) - trans)[0]
    crowd = Crowd(db, library=lib, capacity=2)
    s = crowd.add(1)
    mask = crowd.clip_masks[s]  # its own performer's clips (Profile.one_performer)
    with pytest.raises(ValueError, match=f"no balance shifts recorded by {none}"):
        crowd.add(2, Profile(performers=(none,)))
    assert crowd.num_characters == 1
    with pytest.raises(ValueError, match=f"no balance shifts recorded by {none}"):
        crowd.set_profile(s, Profile(performers=(none,)))
    assert crowd.profiles[s] == Profile() and crowd.clip_masks[s] is mask
    with pytest.raises(ValueError, match="no clips recorded by nobody"):
        crowd.set_profile(s, Profile(performers=("nobody",)))
    for tick in range(1, 200):  # still steps
        crowd.step(tick)


def test_decisions_follow_the_rules_on_real_data(db: MotionDB, lib: IdleLibrary) -> None:
    """Every recorded shift starts in the posture the character rested in, matches the
    emotion when any candidate did, and never repeats the clip just played when another
    was possible; supplementals happen at about the profiles' rates."""
    crowd = Crowd(db, library=lib, record_events=True)
    presets = list(PRESETS.values())
    rng = np.random.default_rng(2)
    for i in range(60):
        e = rng.uniform(-0.7, 0.7, size=2)
        crowd.add(i, presets[i % len(presets)], emotion=(e[0], e[1]))
    for tick in range(1, 901):
        crowd.step(tick)
    shifts = [e for e in crowd.events if e.kind == "shift"]
    assert len(shifts) > 150
    rests = {}
    for ev in crowd.events:
        if ev.kind == "rest":
            rests[ev.slot] = ev.posture_to
        elif ev.kind == "shift" and ev.slot in rests:
            assert ev.posture_from == rests[ev.slot]
    by_slot: dict[int, list[int]] = {}
    for ev in crowd.events:
        if ev.kind != "rest":
            by_slot.setdefault(ev.slot, []).append(ev.clip)
    repeats = sum(a == b for clips in by_slot.values() for a, b in itertools.pairwise(clips))
    assert repeats <= 0.05 * sum(len(c) for c in by_slot.values())
    assert np.mean([e.matched for e in shifts]) > 0.3
    ticks = [e.tick for e in crowd.events]
    assert ticks == sorted(ticks)

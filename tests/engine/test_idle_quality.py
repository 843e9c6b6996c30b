"""The idle engine on the database built from ../shared/mocap, held to issue 3's measures.

One simulation (20 characters, 10 minutes at 30 Hz) is recorded once per module and
measured by several tests: pops at clip junctions, feet during rests and shifts, the
spread of posture variations, and emotional clip selection.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from posecast.engine.database.motiondb import ClipKind, MotionDB
from posecast.engine.idle import quality as Q
from posecast.engine.idle.crowd import Crowd
from posecast.engine.idle.library import IdleLibrary, build_library
from posecast.engine.idle.profile import PRESETS, Profile
from posecast.formats.database import load_database

TICK_RATE = 30.0
MINUTES = 10
CHARACTERS = 20


@pytest.fixture(scope="module")
def db(mocap_db: Path) -> MotionDB:
    return load_database(mocap_db)


@pytest.fixture(scope="module")
def lib(db: MotionDB) -> IdleLibrary:
    return build_library(db)


@pytest.fixture(scope="module")
def sim(db: MotionDB, lib: IdleLibrary) -> tuple[Crowd, Q.Recording]:
    crowd = Crowd(db, tick_rate=TICK_RATE, library=lib, record_events=True)
    presets = list(PRESETS.values())
    rng = np.random.default_rng(0)
    for i in range(CHARACTERS):
        e = rng.uniform(-0.7, 0.7, size=2)
        crowd.add(1000 + i, presets[i % len(presets)], emotion=(e[0], e[1]),
                  position=(2.0 * i, 0.0, 0.0))  # fmt: skip
    rec = Q.record(crowd, int(MINUTES * 60 * TICK_RATE))
    return crowd, rec


def test_no_pops_at_clip_junctions(db: MotionDB, sim: tuple[Crowd, Q.Recording]) -> None:
    crowd, rec = sim
    src = Q.source_steps(db)
    ref = float(np.percentile(src, 99.9))
    junction = Q.junction_steps(rec, crowd, crowd.slots())
    assert junction.size > 1000
    print(f"junction max {junction.max():.4f} rad, source p99.9 {ref:.4f} rad, "
          f"ratio {junction.max() / ref:.2f}")  # fmt: skip
    assert junction.max() <= 1.5 * ref


def test_feet_do_not_slide(db: MotionDB, sim: tuple[Crowd, Q.Recording]) -> None:
    crowd, rec = sim
    rest = Q.rest_foot_motion(rec)
    shift = Q.shift_foot_slide(rec, db)
    src_rest = Q.source_rest_foot_motion(db)
    src_shift = Q.source_shift_slide(db)
    print(
        f"rests: ours max {rest.max() * 100:.2f} cm (n={rest.size}), source REST clips "
        f"median {np.median(src_rest) * 100:.2f} / max {src_rest.max() * 100:.2f} cm"
    )
    print(f"shifts: ours max {shift.max() * 100:.2f} cm (n={shift.size}), source median "
          f"{np.median(src_shift) * 100:.2f} / max {src_shift.max() * 100:.2f} cm")  # fmt: skip
    assert rest.size > 100 and shift.size > 50
    # The first rest of each character starts before the IK has ramped in: skip 10 ticks.
    # Planted feet wander by ``Profile.foot_motion`` (a few millimetres) and no more.
    wander = 4.0 * float(crowd.params.foot_amp[crowd.slots()].max())
    assert Q.rest_foot_motion(rec, skip=10).max() < 0.01 + wander
    assert shift.max() < 0.03 + wander


def test_posture_variation_matches_real_rests(db: MotionDB, sim: tuple[Crowd, Q.Recording]) -> None:
    """Within a rest the posture varies of the order of the database's rest clips: at
    least half, at most five times as much. (Not per unit of noise amplitude any more:
    the amplitude is calibrated to whole genuine recordings, ``posecast evaluate idle``
    holds it to real people, while the segmenter picks REST clips for their stillness, a
    centre of mass under 4 cm/s and feet within 1 cm, which underestimates how much people
    move while they wait.)"""
    _, rec = sim
    ours = Q.within_rest_pc_spread(rec)
    real = Q.source_rest_pc_spread(db, k=ours.size)
    ratio = ours / real
    print("PC spread ratio (ours / real):", np.round(ratio, 2))
    assert np.all((ratio >= 0.5) & (ratio <= 5.0))


def test_emotion_selects_matching_transitions(db: MotionDB, lib: IdleLibrary) -> None:
    trans = np.flatnonzero(db.clip_kind == int(ClipKind.TRANSITION))
    iv = np.asarray(db.clip_emotion_end[trans])
    # An emotion inside an annotated, non-neutral interval, and one outside all of them.
    non_neutral = trans[~np.asarray(db.clip_neutral)[trans]]
    assert non_neutral.size, "the database has no emotional transitions"
    c = int(non_neutral[0])
    inside = (float(db.clip_emotion_end[c, :2].mean()), float(db.clip_emotion_end[c, 2:].mean()))
    grid = np.stack(np.meshgrid(np.linspace(-0.99, 0.99, 41), np.linspace(-0.99, 0.99, 41)), -1)
    grid = grid.reshape(-1, 2)
    grid = grid[np.hypot(grid[:, 0], grid[:, 1]) <= 1]
    e, a = grid[:, None, 0], grid[:, None, 1]
    covered = (iv[:, 0] <= e) & (e <= iv[:, 1]) & (iv[:, 2] <= a) & (a <= iv[:, 3])
    outside_pts = grid[~covered.any(axis=1)]
    assert outside_pts.size, "annotated intervals cover the whole disc"
    outside = (float(outside_pts[0, 0]), float(outside_pts[0, 1]))
    for emotion, want_match in ((inside, True), (outside, False)):
        crowd = Crowd(db, library=lib, record_events=True)
        for i in range(30):
            crowd.add(i, Profile(pause_min=0.5, pause_offset=1.0, supplemental_rate=0.0,
                                 one_performer=False), emotion=emotion, lod=1)  # fmt: skip
        for t in range(1, 30 * 60):
            crowd.step(t)
        shifts = [e for e in crowd.events if e.kind == "shift"]
        assert len(shifts) > 100
        matched = np.mean([e.matched for e in shifts])
        if want_match:
            print(f"emotion {inside}: {matched:.0%} of {len(shifts)} shifts matched")
            assert matched >= 0.9
        else:
            assert matched == 0.0
            assert all(bool(db.clip_neutral[e.clip]) for e in shifts)

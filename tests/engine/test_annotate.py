"""Automatic gesture annotation: sync points, mode, standing ends, episodes."""

from __future__ import annotations

import numpy as np
import pytest

from posecast.engine.core.kinematics import fk_canonical
from posecast.engine.core.skeleton import MIRROR_INDEX
from posecast.engine.database import annotate
from posecast.engine.database.build import fk_positions
from posecast.engine.database.motiondb import ClipKind, MotionDB


def _clip_positions(db: MotionDB, name: str) -> np.ndarray:
    c = db.clip_names.index(name)
    s, e = int(db.clip_start[c]), int(db.clip_stop[c])
    return fk_positions(db.root_pos[s:e], db.rotations[s:e])


def _clip_fk(db: MotionDB, name: str) -> tuple[np.ndarray, np.ndarray]:
    c = db.clip_names.index(name)
    s, e = int(db.clip_start[c]), int(db.clip_stop[c])
    g, p = fk_canonical(db.root_pos[s:e].astype(float), db.rotations[s:e].astype(float))
    return np.asarray(g), np.asarray(p)


@pytest.mark.parametrize(
    ("lexeme", "mode"),
    [("wave", "right"), ("beat", "right"), ("point", "right"), ("shrug", "both"), ("nod", ""),
     ("bow", "")],
)  # fmt: skip
def test_mode_from_the_wrists(starter_db: MotionDB, lexeme: str, mode: str) -> None:
    g, pos = _clip_fk(starter_db, f"gesture/{lexeme}/normal")
    assert annotate.gesture_mode(pos, g) == mode
    if lexeme != "bow":  # the keyed bow's arms turn with the chest: only the chest frame knows
        assert annotate.gesture_mode(pos) == mode
    mirrored = pos[:, MIRROR_INDEX] * np.array([-1.0, 1.0, 1.0])  # left <-> right
    flip = {"right": "left", "left": "right"}.get(mode, mode)
    if lexeme != "bow":
        assert annotate.gesture_mode(mirrored) == flip


def test_sync_points_are_ordered_and_bracket_the_stroke(starter_db: MotionDB) -> None:
    db = starter_db
    for c in db.clips_of_kind(ClipKind.GESTURE):
        s, e = int(db.clip_start[c]), int(db.clip_stop[c])
        g, pos = fk_canonical(db.root_pos[s:e].astype(float), db.rotations[s:e].astype(float))
        sync = np.array(annotate.gesture_sync(np.asarray(pos), np.asarray(g)))
        assert np.all(np.diff(sync) >= 0) and sync[0] >= 0 and sync[-1] < e - s
        # the keyed stroke time lies between the found strokeStart and strokeEnd (+-0.2 s)
        keyed = db.clip_sync[c][3]
        assert sync[2] - 6 <= keyed <= sync[4] + 6, (db.clip_names[c], sync, keyed)
    still = np.repeat(_clip_positions(db, "rest/normal/both/0")[:1], 20, axis=0)
    assert annotate.gesture_sync(still) == (-1.0,) * 7


def test_standing_ends_found_around_a_gesture(starter_db: MotionDB) -> None:
    rest = _clip_positions(starter_db, "rest/normal/both/0")
    wave = _clip_positions(starter_db, "gesture/wave/normal")
    pos = np.concatenate([np.repeat(wave[:1], 24, axis=0), wave, np.repeat(wave[-1:], 45, axis=0)])
    start, end = annotate.standing_ends(pos, 30.0)
    assert start is not None and 24 <= start[1] <= 24 + 15 and start[0] == 0
    assert end is not None and end[1] == len(pos) and end[1] - end[0] == 30  # capped at 1 s
    moving_feet = pos.copy()
    moving_feet[:, 3, 0] += np.linspace(0, 0.2, len(pos))  # the left ankle slides away
    s2, _ = annotate.standing_ends(moving_feet, 30.0)
    assert s2 is None or s2[1] <= 3 * 2
    assert annotate.standing_ends(rest[:5], 30.0) == (None, None)  # too short


def test_episodes_merge_pad_and_drop() -> None:
    x = np.zeros(300)
    x[50:80] = 1.0  # an episode
    x[88:100] = 1.0  # close to it: merged
    x[200:205] = 1.0  # too short even when padded? 5 + 2 * 7 frames < 0.8 s at 30 Hz
    x[260:300] = 0.5  # above low but never above high: not an episode
    eps = annotate.episodes(x, 30.0, high=0.8, low=0.2, min_s=0.8, merge_s=0.5, pad_s=0.25)
    assert eps == [(50 - 8, 100 + 8)]


def test_head_turn_measures_the_glance(starter_db: MotionDB) -> None:
    c = starter_db.clip_names.index("supplemental/look_around/0")
    s, e = int(starter_db.clip_start[c]), int(starter_db.clip_stop[c])
    g, _ = fk_canonical(
        starter_db.root_pos[s:e].astype(float), starter_db.rotations[s:e].astype(float)
    )
    turn = annotate.head_turn(np.asarray(g))
    assert turn[0] == pytest.approx(0.0, abs=1e-6)
    assert 0.4 < turn.max() < 1.2  # keyed: up to 0.65 rad of head yaw plus the chest
    eps = annotate.episodes(turn, 30.0, high=0.26, low=0.1, min_s=1.0, merge_s=0.6, pad_s=0.4)
    assert len(eps) in (1, 2)


def test_annotate_checks_shapes() -> None:
    with pytest.raises(ValueError, match=r"\(F >= 1, 25, 3\)"):
        annotate.activity(np.zeros((4, 24, 3)))

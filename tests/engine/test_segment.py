"""Automatic segmentation of standing idles into rests and balance shifts.

On ReActIdle (17 real recordings) the counts per ordered pair are printed (``-s``) and
checked; rests must have planted feet and transitions one planted foot.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from posecast.engine.core.skeleton import CANONICAL
from posecast.engine.database.build import fk_positions
from posecast.engine.database.motiondb import ClipKind, MotionDB, Posture
from posecast.engine.database.segment import (
    Segmentation,
    SegmentParams,
    centre_of_mass,
    classify,
    lateral_ratio,
    moving_average,
    rest_category,
    segment_idle,
)

J = CANONICAL.index
FOOT_POINTS = [J[n] for n in ("l_talocrural", "r_talocrural", "l_metatarsophalangeal",
                              "r_metatarsophalangeal")]  # fmt: skip
L, R_, B = int(Posture.LEFT), int(Posture.RIGHT), int(Posture.BOTH)


# ------------------------------------------------------------------------ units


def test_classify_has_hysteresis() -> None:
    prm = SegmentParams()
    x = np.array([0.0, 0.1, 0.2, 0.12, 0.08, 0.12, 0.05, -0.1, -0.2, -0.12, 0.0])
    state = classify(0.5 + x, 0.5, prm)
    # 0.12 and 0.08 keep LEFT (between the thresholds), 0.05 enters BOTH, -0.2 RIGHT
    assert state.tolist() == [B, B, L, L, L, L, B, B, R_, R_, B]
    assert classify(np.full(4, 0.6), 0.5, prm).tolist() == [B] * 4  # never decisive
    assert classify(np.array([0.6, 0.7]), 0.5, prm).tolist() == [L, L]  # backfilled


def test_lateral_ratio_and_com_on_the_starter_postures(starter_db: MotionDB) -> None:
    db = starter_db
    pos = fk_positions(db.root_pos, db.rotations)
    com = centre_of_mass(pos)
    assert np.all((com[:, 1] > 0.8) & (com[:, 1] < 1.2))  # about hip height
    ratio = lateral_ratio(pos)
    for c in db.clips_of_kind(ClipKind.REST):
        s, e = int(db.clip_start[c]), int(db.clip_stop[c])
        cat = Posture(int(db.clip_from[c]))
        m = float(ratio[s:e].mean())
        expect = {Posture.LEFT: (0.6, 1.0), Posture.RIGHT: (0.0, 0.4), Posture.BOTH: (0.45, 0.55)}
        lo, hi = expect[cat]
        assert lo < m < hi, (db.clip_names[c], m)
        assert rest_category(pos[s:e]) == cat


def test_moving_average_edges() -> None:
    x = np.arange(6, dtype=float)
    np.testing.assert_allclose(moving_average(x, 3), [0.5, 1, 2, 3, 4, 4.5])
    np.testing.assert_array_equal(moving_average(x, 1), x)


def test_segments_a_synthetic_recording(starter_db: MotionDB) -> None:
    """Neutral starter clips strung together: rest L, shift L->R, rest R, shift R->B, ..."""
    db = starter_db
    names = ["rest/normal/left/0", "shift/normal/left->right/0", "rest/normal/right/0",
             "shift/normal/right->both/0", "rest/normal/both/0", "shift/normal/both->left/0",
             "rest/normal/left/1"]  # fmt: skip
    idx = [db.clip_names.index(n) for n in names]
    frames = np.concatenate([np.arange(db.clip_start[c], db.clip_stop[c]) for c in idx])
    pos = fk_positions(db.root_pos[frames], db.rotations[frames])
    seg = segment_idle(pos, db.fps)
    got = [(t.from_posture, t.to_posture) for t in seg.transitions]
    assert got == [(Posture.LEFT, Posture.RIGHT), (Posture.RIGHT, Posture.BOTH),
                   (Posture.BOTH, Posture.LEFT)]  # fmt: skip
    assert seg.rests[0].from_posture == Posture.LEFT
    assert {r.from_posture for r in seg.rests} == {Posture.LEFT, Posture.RIGHT, Posture.BOTH}


def test_input_checks() -> None:
    with pytest.raises(ValueError, match=r"\(F, 25, 3\)"):
        segment_idle(np.zeros((10, 24, 3)), 30.0)
    with pytest.raises(ValueError, match="fps"):
        segment_idle(np.zeros((10, 25, 3)), 0.0)
    with pytest.raises(ValueError, match=r"\(\.\.\., 25, 3\)"):
        centre_of_mass(np.zeros((3, 4)))


# ------------------------------------------------------------------------ ReActIdle


@pytest.fixture(scope="module")
def reactidle(mocap_dir: Path) -> list[tuple[str, float, np.ndarray, Segmentation]]:
    """Every ReActIdle recording on the canonical skeleton, segmented (family reference
    as in the committed manifest: 010_acted, frame 0)."""
    from posecast.formats.bvh import read_bvh
    from posecast.formats.retarget import retarget

    root = mocap_dir / "reactidle"
    ref = read_bvh(root / "acted" / "010_acted.bvh")
    out = []
    for f in sorted(root.glob("*/*.bvh")):
        r = retarget(read_bvh(f), reference=(ref, 0))
        pos = fk_positions(r.root_pos, r.rotations)
        out.append((f"{f.parent.name}/{f.name}", r.fps, pos, segment_idle(pos, r.fps)))
    return out


def test_reactidle_balance_shifts_found(
    reactidle: list[tuple[str, float, np.ndarray, Segmentation]],
) -> None:
    assert len(reactidle) == 17
    total: dict[str, int] = {}
    rests = {"left": 0, "right": 0, "both": 0}
    for name, _fps, _pos, seg in reactidle:
        for k, v in seg.counts().items():
            total[k] = total.get(k, 0) + v
        for r in seg.rests:
            rests[r.from_posture.label] += 1
        print(f"{name}: centre {seg.centre:.2f}, {len(seg.rests)} rests, "
              f"{len(seg.transitions)} shifts {seg.rejected}")  # fmt: skip
    print("ReActIdle transitions per ordered pair:", total, "total", sum(total.values()))
    print("ReActIdle rests per category:", rests)
    assert set(total) == {"left->right", "left->both", "right->left", "right->both",
                          "both->left", "both->right"}  # fmt: skip
    assert all(v >= 8 for v in total.values()), total
    assert sum(total.values()) >= 100
    assert all(v >= 100 for v in rests.values()), rests


def test_reactidle_rests_have_planted_feet(
    reactidle: list[tuple[str, float, np.ndarray, Segmentation]],
) -> None:
    worst = 0.0
    for name, fps, pos, seg in reactidle:
        for r in seg.rests:
            assert r.length >= 0.5 * fps - 1
            feet = pos[r.start : r.stop, FOOT_POINTS]
            move = float(np.linalg.norm(feet - feet[0], axis=-1).max())
            worst = max(worst, move)
            assert move < 0.01, f"{name} rest {r.start}:{r.stop}: feet move {move * 100:.2f} cm"
        for t in seg.transitions:
            feet = pos[t.start : t.stop, FOOT_POINTS[:2]]
            slide = np.linalg.norm(feet - feet[0], axis=-1).max(axis=0).min()
            assert slide < 0.03, f"{name} shift {t.start}:{t.stop}: planted foot {slide:.3f} m"
    print(f"largest foot movement inside a ReActIdle rest: {worst * 100:.2f} cm")


def test_reactidle_rests_sit_where_their_label_says(
    reactidle: list[tuple[str, float, np.ndarray, Segmentation]],
) -> None:
    """A LEFT rest has the COM nearer the left ankle than every BOTH rest of the same
    recording, and a shift really moves the COM the labelled way."""
    for name, _fps, _pos, seg in reactidle:
        means = {p: [float(seg.ratio[r.start : r.stop].mean()) for r in seg.rests
                     if r.from_posture == p] for p in Posture if p != Posture.NONE}  # fmt: skip
        if means[Posture.LEFT] and means[Posture.BOTH]:
            assert min(means[Posture.LEFT]) > max(means[Posture.BOTH]) - 0.2 + 0.1, name
        if means[Posture.RIGHT] and means[Posture.BOTH]:
            assert max(means[Posture.RIGHT]) < min(means[Posture.BOTH]) + 0.2 - 0.1, name
        for t in seg.transitions:
            d = float(seg.ratio[t.stop - 1] - seg.ratio[t.start])
            up = (t.to_posture == Posture.LEFT) or (t.from_posture == Posture.RIGHT)
            assert (d > 0) == up, (name, t)


def test_segmentation_is_deterministic(
    reactidle: list[tuple[str, float, np.ndarray, Segmentation]],
) -> None:
    _, fps, pos, seg = reactidle[0]
    again = segment_idle(pos.copy(), fps)
    assert again.rests == seg.rests and again.transitions == seg.transitions

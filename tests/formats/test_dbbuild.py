"""Database assembly, the file format round trip, and the built-in starter database."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from posecast.engine.core import rotations as R
from posecast.engine.core.skeleton import CANONICAL, POSTURE_DIM, UPPER_DIM
from posecast.engine.database.build import (
    ClipData,
    assemble,
    fk_positions,
    foot_contacts,
    resample,
    sole_heights,
)
from posecast.engine.database.motiondb import FULL_DISC, SYNC_POINTS, ClipKind, MotionDB, Posture
from posecast.engine.database.synthetic import (
    build_starter_database,
    pose_from_params,
    starter_clips,
)
from posecast.formats.database import DatabaseError, load_database, save_database

J = CANONICAL.index
FEET = [
    J["l_talocrural"],
    J["r_talocrural"],
    J["l_metatarsophalangeal"],
    J["r_metatarsophalangeal"],
]


def _standing(n: int, fps: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """A still standing pose: identity rotations, root at its rest height."""
    root = np.tile([0.0, 0.95, 0.0], (n, 1))
    rot = R.quat_identity((n, 25))
    return root, rot


def _clip(name: str, kind: ClipKind = ClipKind.REST, n: int = 30, **kw: Any) -> ClipData:
    root, rot = _standing(n)
    return ClipData(name=name, source=kw.pop("source", name), performer="t", kind=kind,
                    root_pos=root, rotations=rot, fps=kw.pop("fps", 30.0), **kw)  # fmt: skip


# ------------------------------------------------------------------------ assemble


def test_resample_keeps_duration_and_interpolates() -> None:
    n = 25  # 1 s at 24 Hz
    root = np.zeros((n, 3))
    root[:, 0] = np.arange(n) / 24.0  # 1 m/s
    ang = np.linspace(0.0, 1.0, n)
    rot = np.zeros((n, 25, 4))
    rot[..., 0] = 1.0
    rot[:, 1] = R.quat_from_axis_angle(np.array([1.0, 0.0, 0.0]), ang)
    r2, q2 = resample(root, rot, 24.0, 30.0)
    assert r2.shape == (31, 3) and q2.shape == (31, 25, 4)
    np.testing.assert_allclose(r2[:, 0], np.arange(31) / 30.0, atol=1e-12)
    np.testing.assert_allclose(R.quat_angle(q2[:, 1]), np.linspace(0.0, 1.0, 31), atol=1e-9)
    same_r, _ = resample(root, rot, 30.0, 30.0)
    np.testing.assert_array_equal(same_r, root)
    assert same_r is not root  # callers' arrays are never modified in place


def test_assemble_places_clips_on_the_floor_between_the_feet() -> None:
    root, rot = _standing(40)
    # a clip recorded 3 m away, turned by 100 degrees, floor 0.4 m below zero
    turn = R.quat_from_yaw(np.array(np.radians(100.0)))
    rot[:, 0] = R.quat_mul(turn, rot[:, 0])
    root = root + np.array([3.0, -0.4, -2.0])
    clip = ClipData("a", "src", "p", ClipKind.REST, root, rot, 30.0)
    db = assemble([clip, _clip("b")])
    pos = fk_positions(db.root_pos[:40], db.rotations[:40])
    mid = pos[:, [J["l_talocrural"], J["r_talocrural"]]].mean(axis=(0, 1))
    np.testing.assert_allclose(mid[[0, 2]], 0.0, atol=1e-5)
    np.testing.assert_allclose(np.median(sole_heights(pos).min(axis=1)), 0.0, atol=1e-5)
    np.testing.assert_allclose(R.quat_yaw(db.rotations[:40, 0].astype(np.float64)), 0.0, atol=1e-5)
    assert db.contacts[:40].all()  # standing still: both feet planted


def test_expmaps_are_continuous_through_pi() -> None:
    n = 90
    root, rot = _standing(n)
    ang = np.linspace(0.0, 1.8 * np.pi, n)  # the shoulder swings past pi
    rot[:, J["l_shoulder"]] = R.quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), ang)
    db = assemble([ClipData("spin", "s", "p", ClipKind.REST, root, rot, 30.0)])
    e = db.expmap[:, J["l_shoulder"]].astype(np.float64)
    assert np.abs(np.diff(e, axis=0)).max() < 0.1
    np.testing.assert_allclose(e[-1, 2], 1.8 * np.pi, atol=1e-4)  # not wrapped back
    back = R.quat_from_expmap(e)
    assert np.all(R.quat_angle(back, db.rotations[:, J["l_shoulder"]].astype(np.float64)) < 1e-3)


def test_contacts_see_a_lifted_foot() -> None:
    root, rot = _standing(30)
    pos = fk_positions(root, rot)
    pos[10:20, J["l_talocrural"], 1] += 0.2  # lifted 20 cm
    pos[10:20, J["l_metatarsophalangeal"], 1] += 0.2
    c = foot_contacts(pos - [0.0, pos[0, J["r_metatarsophalangeal"], 1] - 0.02, 0.0], 30.0)
    assert c[:, 1].all() and c[:8, 0].all() and not c[10:20, 0].any()


def test_assemble_validates() -> None:
    with pytest.raises(ValueError, match="no clips"):
        assemble([])
    with pytest.raises(ValueError, match="duplicate clip names"):
        assemble([_clip("a"), _clip("a")])
    with pytest.raises(ValueError, match="no standing clips"):
        assemble([_clip("o", ClipKind.OTHER)])
    root, rot = _standing(5)
    with pytest.raises(ValueError, match=r"rotations must be \(5, 25, 4\)"):
        ClipData("x", "s", "p", ClipKind.REST, root, rot[:, :24], 30.0)
    with pytest.raises(ValueError, match=r"root_pos must be \(F >= 2, 3\)"):
        ClipData("x", "s", "p", ClipKind.REST, root[:1], rot[:1], 30.0)
    with pytest.raises(ValueError, match="bad emotion interval"):
        ClipData("x", "s", "p", ClipKind.REST, root, rot, 30.0, emotion_end=(0.5, 0.1, 0, 1))
    bad = root.copy()
    bad[2, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        assemble([ClipData("x", "s", "p", ClipKind.REST, bad, rot, 30.0)])


def test_sync_frames_follow_the_rate() -> None:
    sync = (0.0, 6.0, 8.0, 12.0, 16.0, 18.0, 23.0)
    c = _clip("g", ClipKind.GESTURE, n=24, fps=24.0, sync=sync, lexeme="beat")
    db = assemble([c, _clip("r")])
    np.testing.assert_allclose(db.clip_sync[0], np.array(sync) * 30 / 24)
    assert list(db.clip_sync[1]) == [-1.0] * len(SYNC_POINTS)


# ------------------------------------------------------------------------ file format


def _assert_same(a: MotionDB, b: MotionDB) -> None:
    for name, arr in a.arrays().items():
        np.testing.assert_array_equal(arr, b.arrays()[name], err_msg=name)
        assert arr.dtype == b.arrays()[name].dtype, name
    for name in MotionDB.STRING_FIELDS:
        assert getattr(a, name) == getattr(b, name)
    assert a.fps == b.fps and a.synthetic == b.synthetic and a.meta == b.meta


def test_save_load_round_trip_read_only_memmap(tmp_path: Path, starter_db: MotionDB) -> None:
    path = tmp_path / "starter.db"
    save_database(starter_db, path)
    t0 = time.perf_counter()
    db = load_database(path)
    assert time.perf_counter() - t0 < 1.0
    _assert_same(starter_db, db)
    for name, arr in db.arrays().items():
        assert not arr.flags.writeable, name
        base = arr
        while not isinstance(base, np.memmap) and base.base is not None:
            base = base.base
        assert isinstance(base, np.memmap), f"{name} is not memory-mapped"
    with pytest.raises(ValueError, match="read-only"):
        db.root_pos[0, 0] = 1.0
    # a second load maps the same file again (shared page cache), equal contents
    _assert_same(db, load_database(path))


def test_load_rejects_bad_files(tmp_path: Path, starter_db: MotionDB) -> None:
    with pytest.raises(DatabaseError, match="No such file"):
        load_database(tmp_path / "missing.db")
    (tmp_path / "junk.db").write_bytes(b"not a database at all")
    with pytest.raises(DatabaseError, match="bad magic"):
        load_database(tmp_path / "junk.db")
    good = tmp_path / "good.db"
    save_database(starter_db, good)
    raw = good.read_bytes()
    (tmp_path / "cut.db").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(DatabaseError, match="truncated"):
        load_database(tmp_path / "cut.db")
    (tmp_path / "head.db").write_bytes(raw[:20])
    with pytest.raises(DatabaseError, match="truncated header"):
        load_database(tmp_path / "head.db")


# ------------------------------------------------------------------------ starter database


def test_starter_database_contract(starter_db: MotionDB) -> None:
    db = starter_db
    assert db.synthetic and db.meta["synthetic"] is True
    assert db.fps == 30.0
    assert db.pca_full.dim == POSTURE_DIM and db.pca_upper.dim == UPPER_DIM
    kind = np.asarray(db.clip_kind)
    trans = np.flatnonzero(kind == int(ClipKind.TRANSITION))
    cats = (Posture.LEFT, Posture.RIGHT, Posture.BOTH)
    for a in cats:
        for b in cats:
            if a != b:
                n = np.sum((db.clip_from[trans] == a) & (db.clip_to[trans] == b))
                assert n >= 2, f"{a.label}->{b.label}: {n}"
                neutral = np.sum(
                    (db.clip_from[trans] == a) & (db.clip_to[trans] == b) & db.clip_neutral[trans]
                )
                assert neutral >= 2
    styles: dict[str, set[str]] = {}
    for c in np.flatnonzero(kind == int(ClipKind.GESTURE)):
        styles.setdefault(db.clip_lexemes[c], set()).add(db.clip_styles[c])
        sync = db.clip_sync[c]
        assert np.all(sync >= 0) and np.all(np.diff(sync) >= 0)
        assert sync[-1] <= db.clip_length(int(c))
    assert {"beat", "wave", "bow", "nod", "shrug", "point"} <= set(styles)
    assert all(len(s) >= 5 for s in styles.values())
    supp = {db.clip_lexemes[c] for c in np.flatnonzero(kind == int(ClipKind.SUPPLEMENTAL))}
    assert supp == {"touch_face", "look_around"}
    rests = np.flatnonzero(kind == int(ClipKind.REST))
    assert {db.clip_styles[c] for c in rests} >= {"normal", "sad", "happy", "angry", "tired"}
    # emotional clips carry their style's interval; neutral ones contain the disc centre
    for c in rests:
        iv = db.clip_emotion_end[c]
        assert (iv[0] <= 0 <= iv[1] and iv[2] <= 0 <= iv[3]) == bool(db.clip_neutral[c])
    assert np.all(db.rest_pc_std[:10] > 1e-3)
    assert float(np.sum(db.pca_upper.explained_variance_ratio[:20])) >= 0.9


def test_starter_feet_stay_planted(starter_db: MotionDB) -> None:
    db = starter_db
    pos = fk_positions(db.root_pos, db.rotations)
    for c in range(db.num_clips):
        s, e = int(db.clip_start[c]), int(db.clip_stop[c])
        feet = pos[s:e, FEET]
        drift = np.linalg.norm(feet - feet[0], axis=-1).max()
        assert drift < 1e-3, f"{db.clip_names[c]}: feet move {drift * 100:.2f} cm"
    assert np.abs(sole_heights(pos)).max() < 1e-3
    assert db.contacts.all()


def test_starter_postures_mean_what_they_say(starter_db: MotionDB) -> None:
    """Weight on the left puts the pelvis over the left foot (+X), and so on."""
    db = starter_db
    rests = db.clips_of_kind(ClipKind.REST)
    x = {p: [] for p in (Posture.LEFT, Posture.RIGHT, Posture.BOTH)}  # type: ignore[var-annotated]
    for c in rests:
        s, e = int(db.clip_start[c]), int(db.clip_stop[c])
        x[Posture(int(db.clip_from[c]))].append(float(db.root_pos[s:e, 0].mean()))
    assert min(x[Posture.LEFT]) > 0.03 and max(x[Posture.RIGHT]) < -0.03
    assert max(abs(v) for v in x[Posture.BOTH]) < 0.01
    # sad rests slump: the head is lower and further forward than in normal rests
    pos = fk_positions(db.root_pos, db.rotations)
    head = {}
    for style in ("normal", "sad"):
        cs = [c for c in rests if db.clip_styles[c] == style]
        frames = np.concatenate([np.arange(db.clip_start[c], db.clip_stop[c]) for c in cs])
        head[style] = pos[frames, J["skullbase"]].mean(axis=0)
    assert head["sad"][1] < head["normal"][1] - 0.03 and head["sad"][2] > head["normal"][2]


def test_starter_database_is_deterministic_and_quick(starter_db: MotionDB) -> None:
    t0 = time.perf_counter()
    again = build_starter_database()
    assert time.perf_counter() - t0 < 5.0
    _assert_same(starter_db, again)


def test_pose_from_params_solves_legs_exactly() -> None:
    rng = np.random.default_rng(0)
    params = np.zeros((50, 18))
    params[:, 0] = rng.uniform(-0.07, 0.07, 50)  # pelvis shift
    params[:, 3] = rng.uniform(-0.1, 0.1, 50)  # pelvis roll
    params[:, 5] = rng.uniform(0.0, 0.5, 50)  # pelvis pitch (a bow)
    root, rot = pose_from_params(params)
    pos = fk_positions(root, rot)
    for ankle in (J["l_talocrural"], J["r_talocrural"]):
        np.testing.assert_allclose(pos[:, ankle], np.tile(pos[0, ankle], (50, 1)), atol=1e-9)
    knee = pos[:, J["l_knee"]] - pos[:, J["l_hip"]]
    assert np.all(knee[:, 2] > -1e-6)  # knees bend forward, never backward


def test_starter_clips_default_intervals() -> None:
    clips = starter_clips()
    assert len({c.name for c in clips}) == len(clips)
    assert all(c.emotion_start != FULL_DISC for c in clips)

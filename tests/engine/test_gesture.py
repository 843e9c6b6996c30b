"""The gesture lexicon: procedural gestures, phase detection, modifiers, emotion choice."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from posecast.engine.core import rotations as R
from posecast.engine.core.kinematics import fk_canonical
from posecast.engine.core.skeleton import CANONICAL, MIRROR_INDEX
from posecast.engine.database.motiondb import SYNC_POINTS, MotionDB
from posecast.engine.gesture.lexicon import (
    FLAT_TOP,
    OP_MIRROR,
    OP_NONE,
    OP_SYM_FROM_R,
    Lexicon,
    UnknownLexeme,
    apply_mode_ops,
    detect_phases,
    effector_positions,
    effector_speed,
    lexicon_entries,
    mirror,
    normalize_lexeme,
    scale_amplitude,
    segment_speed,
    symmetrize,
)
from posecast.engine.gesture.procedural import (
    PROCEDURAL_LEXEMES,
    aim_arm,
    aim_spine,
    head_gesture,
    procedural_gestures,
)
from posecast.formats.database import load_database

J = CANONICAL.index
#: The joints a procedural gesture may key: shoulders, elbows, wrists, neck, head.
KEYABLE = {"l_shoulder", "l_elbow", "l_radiocarpal", "r_shoulder", "r_elbow", "r_radiocarpal",
           "vc4", "skullbase"}  # fmt: skip


def _speed(expmap: np.ndarray, fps: float, eff: list[int]) -> np.ndarray:
    p = effector_positions(expmap)[:, eff].reshape(expmap.shape[0], -1)
    return np.linalg.norm(np.gradient(p, axis=0), axis=-1) * fps


# --------------------------------------------------------------------------- procedural
def test_procedural_lexicon_is_complete_and_neutral_at_both_ends() -> None:
    gs = procedural_gestures()
    assert [g.lexeme for g in gs] == list(PROCEDURAL_LEXEMES)
    for g in gs:
        assert np.all(g.expmap[0] == 0) and np.all(g.expmap[-1] == 0), g.lexeme
        assert np.all(np.diff(g.sync) >= 0) and g.sync[0] == 0.0, g.lexeme
        assert g.sync[-1] == pytest.approx(g.duration, abs=1 / 30)
        keyed = {CANONICAL.names[j] for j in np.flatnonzero(g.keyed)}
        assert keyed and keyed <= KEYABLE, (g.lexeme, keyed)
        # nothing else moves: spine, clavicles and legs stay at neutral
        assert np.all(g.expmap[:, ~g.keyed] == 0), g.lexeme


def test_procedural_strokes_are_hand_speed_peaks() -> None:
    """Each stroke (``stroke``, ``stroke:2``...) is the speed peak of its movement; with
    one stroke, the peak of the whole stroke phase."""
    for g in procedural_gestures():
        eff = {"RIGHT_HAND": [1], "LEFT_HAND": [0], "BOTH_HANDS": [0, 1], "HEAD": [2]}[g.mode]
        v = _speed(g.expmap.astype(np.float64), g.fps, eff)
        strokes = [g.sync[3], *(t for _, t in g.extra_sync)]
        for t in strokes:
            k = round(t * g.fps)
            window = v[max(k - 4, 0) : k + 5]
            assert abs(max(k - 4, 0) + int(np.argmax(window)) - t * g.fps) <= 1.0, g.lexeme
        if len(strokes) == 1:
            a, b = (round(g.sync[i] * g.fps) for i in (2, 4))
            assert abs(a + int(np.argmax(v[a : b + 1])) - g.sync[3] * g.fps) <= 1.0, g.lexeme


def test_gesture_poses_go_where_they_should() -> None:
    gs = {g.lexeme: g for g in procedural_gestures()}

    def wrist(g_lex: str, t: float, side: str = "r") -> np.ndarray:
        g = gs[g_lex]
        pos = effector_positions(g.expmap[round(t * g.fps)].astype(np.float64))
        return pos[0 if side == "l" else 1]

    rest = effector_positions(np.zeros((25, 3)))
    assert wrist("wave", gs["wave"].sync[3])[1] > rest[2][1] - 0.35  # the hand up by the head
    assert wrist("point", gs["point"].sync[4])[2] > 0.45  # reaching forward
    assert wrist("stop", gs["stop"].sync[4])[2] > 0.4
    shrug = gs["shrug"].sync[4]
    assert wrist("shrug", shrug, "l")[0] > rest[0][0] and wrist("shrug", shrug)[0] < rest[1][0]
    nod = gs["nod"]
    head = effector_positions(nod.expmap[round(nod.sync[4] * nod.fps)].astype(np.float64))
    assert head[2][2] > rest[2][2] + 0.02  # the face goes forward and down
    assert head[2][1] < rest[2][1] - 0.03


def test_head_gesture_repetitions_and_errors() -> None:
    g = head_gesture("NOD", repetition=3, amount=1.0)
    assert [n for n, _ in g.extra_sync] == ["stroke:2", "stroke:3"]
    times = [g.sync[3], *(t for _, t in g.extra_sync)]
    assert np.all(np.diff(times) > 0.3) and times[-1] < g.sync[4]
    big, small = head_gesture("shake", 1, 1.0), head_gesture("shake", 1, 0.25)
    assert np.abs(big.expmap).max() == pytest.approx(4 * np.abs(small.expmap).max(), rel=1e-4)
    with pytest.raises(ValueError, match="head lexeme must be one of"):
        head_gesture("WINK")
    with pytest.raises(ValueError, match="repetition must be"):
        head_gesture("nod", 0)
    with pytest.raises(ValueError, match="amount must lie"):
        head_gesture("nod", 1, 1.5)


def test_aim_arm_points_along_the_direction() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        d = rng.normal(size=3)
        d[2] = abs(d[2]) + 0.2  # in front
        d /= np.linalg.norm(d)
        side = "l" if d[0] >= 0 else "r"
        e = np.zeros((25, 3))
        for n, v in aim_arm(d, side, elbow=0.0).items():
            e[J[n]] = v
        _, p = fk_canonical(np.zeros(3), R.quat_from_expmap(e))
        arm = p[J[f"{side}_radiocarpal"]] - p[J[f"{side}_shoulder"]]
        assert np.degrees(np.arccos(np.clip(arm @ d / np.linalg.norm(arm), -1, 1))) < 1.0


def test_aim_spine_turns_the_face_toward_the_target() -> None:
    for influence in ("NECK", "SHOULDER", "WAIST", "WHOLE"):
        e = np.zeros((25, 3))
        for n, v in aim_spine([1.0, 0.0, 1.0], influence).items():
            e[J[n]] = v
        g, _ = fk_canonical(np.zeros(3), R.quat_from_expmap(e))
        face = R.quat_rotate(g[J["skullbase"]], np.array([0.0, 0.0, 1.0]))
        yaw = np.degrees(np.arctan2(face[0], face[2]))
        assert 40 < yaw < 50, (influence, yaw)  # 45 degrees to the left
    with pytest.raises(ValueError, match="influence must be one of"):
        aim_spine([0, 0, 1], "KNEES")


# --------------------------------------------------------------------------- modifiers
POSES = arrays(np.float64, (25, 3), elements=st.floats(-1.2, 1.2))


@settings(max_examples=40, deadline=None)
@given(POSES)
def test_mirror_is_a_reflection_of_the_body(e: np.ndarray) -> None:
    np.testing.assert_allclose(mirror(mirror(e)), e)
    root = np.array([0.1, 0.9, -0.2])
    _, p = fk_canonical(root, R.quat_from_expmap(e))
    _, pm = fk_canonical(root * [-1, 1, 1], R.quat_from_expmap(mirror(e)))
    # mirrored joints sit at the reflection (x -> -x) of their partners
    np.testing.assert_allclose(pm, p[MIRROR_INDEX] * [-1, 1, 1], atol=1e-9)


@settings(max_examples=20, deadline=None)
@given(POSES)
def test_symmetrize_makes_both_sides_alike(e: np.ndarray) -> None:
    s = symmetrize(e, "r")
    np.testing.assert_allclose(mirror(s), s, atol=1e-12)
    right = [j for j, n in enumerate(CANONICAL.names) if n.startswith("r_")]
    np.testing.assert_array_equal(s[right], e[right])
    ops = np.array([OP_NONE, OP_MIRROR, OP_SYM_FROM_R])
    batch = apply_mode_ops(np.stack([e, e, e]), ops)
    np.testing.assert_allclose(batch, [e, mirror(e), s])


def test_scale_is_about_neutral() -> None:
    e = np.ones((2, 25, 3))
    np.testing.assert_allclose(scale_amplitude(e, np.array([0.5, 2.0]))[:, 0, 0], [0.5, 2.0])


# --------------------------------------------------------------------------- phases
def test_detect_phases_on_a_synthetic_wave() -> None:
    """Raise the right hand, swing it three times (the middle swing fastest), lower it."""
    fps, n = 30.0, 120
    t = np.arange(n) / fps
    up = np.clip((t - 0.3) / 0.6, 0, 1) * np.clip((3.7 - t) / 0.6, 0, 1)
    up = up * up * (3 - 2 * up)
    swing = np.where((t > 1.2) & (t < 3.0), np.sin(2 * np.pi * (t - 1.2) / 0.6), 0.0)
    swing *= np.where((t > 1.8) & (t < 2.4), 1.6, 1.0)
    e = np.zeros((n, 25, 3))
    e[:, J["r_shoulder"], 2] = -1.3 * up
    e[:, J["r_elbow"], 0] = -1.6 * up + 0.3 * swing * up
    ph = detect_phases(e, fps)
    assert ph.mode == "RIGHT_HAND" and ph.dynamic
    s = ph.sync
    assert s[0] == 0 and s[-1] == n - 1 and np.all(np.diff(s) >= 0)
    assert 0.3 * fps < s[1] < 1.0 * fps and 3.0 * fps < s[5] < 3.7 * fps  # arrived / leaving
    assert 1.8 * fps <= s[3] <= 2.4 * fps  # the fastest swing
    fast = ph.speed[int(1.8 * fps) : int(2.4 * fps) + 1]
    assert ph.speed[s[3]] == pytest.approx(fast.max())  # the peak of that swing
    # the raise itself is faster still, but it is preparation, not a stroke
    assert ph.speed[s[1] : s[5]].max() > ph.speed[s[3]]


def test_detect_phases_of_a_still_clip_and_bad_input() -> None:
    ph = detect_phases(np.zeros((31, 25, 3)), 30.0)
    np.testing.assert_array_equal(ph.sync, [0, 6, 10, 15, 20, 24, 30])
    with pytest.raises(ValueError, match="expmap must have shape"):
        detect_phases(np.zeros((2, 25, 3)), 30.0)


def test_segment_speed_is_effector_speed_of_each_run() -> None:
    """Runs of different lengths in one batch give, bit for bit, each run's own speed:
    ``np.gradient`` (one-sided at the run's ends), the norm over the mode's effectors,
    and the 5-tap binomial smoothing padded at the run's ends, not at its neighbours."""
    rng = np.random.default_rng(5)
    lengths = [2, 3, 7, 4, 30]
    modes = ["LEFT_HAND", "BOTH_HANDS", "HEAD", "RIGHT_HAND", "BODY"]
    runs = [rng.normal(scale=0.4, size=(n, 25, 3)) for n in lengths]
    v = segment_speed(np.concatenate(runs), 60.0, modes, lengths)
    eff = {"LEFT_HAND": [0], "RIGHT_HAND": [1], "BOTH_HANDS": [0, 1], "HEAD": [2], "BODY": [2]}
    start = 0
    for e, n, mode in zip(runs, lengths, modes, strict=True):
        own = effector_speed(e, 60.0, mode)
        np.testing.assert_array_equal(v[start : start + n], own)
        raw = _speed(e, 60.0, eff[mode])  # unsmoothed, from np.gradient
        pad = np.pad(raw, 2, mode="edge")
        np.testing.assert_allclose(own, np.convolve(pad, [1, 4, 6, 4, 1], "valid") / 16,
                                   rtol=1e-12)  # fmt: skip
        start += n
    # one mode for all; and (R, F) poses through effector_speed
    same = segment_speed(np.concatenate(runs), 60.0, "HEAD", lengths)
    np.testing.assert_array_equal(same[2:5], effector_speed(runs[1], 60.0, "HEAD"))
    grid = rng.normal(scale=0.4, size=(3, 6, 25, 3))
    rows = effector_speed(grid, 30.0, ["LEFT_HAND", "HEAD", "BOTH_HANDS"])
    np.testing.assert_array_equal(rows[1], effector_speed(grid[1], 30.0, "HEAD"))
    with pytest.raises(ValueError, match="at least 2 frames"):
        segment_speed(np.zeros((5, 25, 3)), 30.0, "HEAD", [4, 1])
    with pytest.raises(ValueError, match="M=6"):
        segment_speed(np.zeros((5, 25, 3)), 30.0, "HEAD", [4, 2])
    with pytest.raises(ValueError, match="one per run"):
        segment_speed(np.zeros((6, 25, 3)), 30.0, ["HEAD"] * 3, [4, 2])
    with pytest.raises(ValueError, match="mode must be one of"):
        segment_speed(np.zeros((6, 25, 3)), 30.0, "FEET", [4, 2])


# --------------------------------------------------------------------------- lexicon
def test_lexicon_select_modes_and_errors(starter_db: MotionDB) -> None:
    lx = Lexicon(starter_db)
    assert set(PROCEDURAL_LEXEMES) <= set(lx.lexemes())
    ch = lx.select("BEAT")  # the starter database's clip before the procedural one
    assert lx.gestures[ch.a].source == "starter"
    ch = lx.select("beat", source="procedural", mode="LEFT_HAND")
    assert ch.mode_op == OP_MIRROR and ch.mode == "LEFT_HAND"
    ch = lx.select("beat", source="procedural", mode="BOTH_HANDS")
    assert ch.mode_op == OP_SYM_FROM_R
    ch = lx.select("shrug", source="procedural", mode="RIGHT_HAND")
    assert ch.mode_op == OP_NONE and ch.drop_side == "l"
    ch = lx.select("shrug", source="procedural", mode="RIGHT_HAND", flip=True)
    assert ch.drop_side == "r" and ch.mode_op == OP_MIRROR
    assert lx.select("nod", source="procedural", mode="LEFT_HAND").mode_op == OP_NONE
    assert normalize_lexeme("Open-Palms") == "offer" and normalize_lexeme("COME HERE") == "beckon"
    with pytest.raises(UnknownLexeme, match="no gesture with lexeme 'juggle'; known: "):
        lx.select("juggle")
    with pytest.raises(UnknownLexeme, match="has no style 'giant'"):
        lx.select("beat", style="giant")
    with pytest.raises(ValueError, match="mode must be one of"):
        lx.select("beat", mode="BOTH_FEET")


def test_emotion_picks_the_nearest_style_and_blends(starter_db: MotionDB) -> None:
    lx = Lexicon(starter_db)
    neutral = lx.select("beat", emotion=(0.0, 0.0))
    assert neutral.alpha == 0.0 and lx.gestures[neutral.a].style == "normal"
    happy = next(g for g in lx.gestures if g.lexeme == "beat" and g.style == "happy")
    p = np.array(happy.emotion)
    full = lx.select("beat", emotion=tuple(p))
    assert lx.gestures[full.b].style == "happy" and full.alpha == pytest.approx(1.0)
    half = lx.select("beat", emotion=tuple(0.5 * p))
    assert lx.gestures[half.a].style == "normal" and lx.gestures[half.b].style == "happy"
    assert half.alpha == pytest.approx(0.5)
    sad = lx.select("beat", emotion=(-0.6, -0.3))
    assert lx.gestures[sad.b].style == "sad" and 0.4 < sad.alpha <= 1.0
    forced = lx.select("beat", emotion=tuple(p), style="angry")
    assert lx.gestures[forced.a].style == "angry" and forced.alpha == 0.0


def test_entries_are_plain_data(starter_db: MotionDB) -> None:
    entries = lexicon_entries(Lexicon(starter_db))
    by = {(e["lexeme"], e["source"]): e for e in entries}
    wave = by[("wave", "procedural")]
    assert wave["modes"] == ["RIGHT_HAND", "LEFT_HAND", "BOTH_HANDS"]
    assert list(wave["sync_points"])[:7] == list(SYNC_POINTS)
    assert "stroke:2" in wave["sync_points"] and wave["filtered"] is True
    assert by[("nod", "procedural")]["modes"] == []
    assert set(by[("beat", "starter")]["styles"]) >= {"normal", "happy", "sad"}
    for e in entries:
        t = [e["sync_points"][n] for n in SYNC_POINTS]
        assert t == sorted(t) and t[-1] == pytest.approx(e["duration"], abs=0.05)


# --------------------------------------------------------------------------- real data
@pytest.fixture(scope="module")
def real(mocap_db: Path) -> MotionDB:
    return load_database(mocap_db)


def test_real_gestures_phases(real: MotionDB) -> None:
    lx = Lexicon(real)
    mocap = [g for g in lx.gestures if g.source == "mocap"]
    lexemes = {g.lexeme for g in mocap}
    assert {"bow", "bye", "byebye", "guide", "respond", "call"} <= lexemes
    assert len({g.style for g in mocap if g.lexeme == "guide"}) >= 10
    for g in mocap:
        assert g.detected and np.all(np.diff(g.sync) >= 0) and g.sync[0] == 0.0, g.name
        assert g.sync[1] <= g.sync[3] <= g.sync[5], g.name
    normal = {g.lexeme: g for g in mocap if g.style == "normal"}
    assert normal["bye"].mode == "RIGHT_HAND"
    assert normal["respond"].mode == "LEFT_HAND"
    assert normal["byebye"].mode == "BOTH_HANDS"
    assert normal["bow"].mode == "BODY"
    # every stroke is the hand-speed peak of its stroke phase (the middle of a flat top,
    # within FLAT_TOP of it), a dynamic one between ready and relax; the stroke phase is
    # the peak's lobe: its ends are slower than the stroke
    for g in mocap:
        ph = detect_phases(g.expmap, g.fps, g.mode)
        k, v = ph.sync, ph.speed
        assert v[k[3]] >= (1.0 - FLAT_TOP) * v[k[2] : k[4] + 1].max() - 1e-12, g.name
        assert max(v[k[2]], v[k[4]]) < v[k[3]], g.name
        assert k[1] <= k[2] and k[4] <= k[5], g.name

"""Cleaning source motion at build (``engine.database.clean``, the ease-out of
``engine.database.build``): spikes, hitches and jitter out, real fast motion kept; and on
the real data, a crowd without pops at any tick rate and emotion (issue 14, point 2)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from posecast.engine.core import rotations as R
from posecast.engine.core.skeleton import CANONICAL
from posecast.engine.database import clean as C
from posecast.engine.database.build import EASE_S, ease_out
from posecast.engine.idle import quality as Q

FPS = 30.0
ELBOW = CANONICAL.index["l_elbow"]
NECK = CANONICAL.index["vc4"]


def _take(seconds: float = 20.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A pose whose elbow waves at 1.5 Hz over 1.2 rad (up to ~330 deg/s, turning at
    each end of the swing) and whose neck drifts slowly."""
    f = round(seconds * FPS)
    t = np.arange(f) / FPS
    root = np.zeros((f, 3))
    root[:, 1] = 0.95
    rot = np.zeros((f, 25, 4))
    rot[..., 0] = 1.0
    rot[:, ELBOW] = R.quat_from_expmap(np.stack([0.6 - 0.6 * np.cos(3 * np.pi * t), 0 * t,
                                                 0 * t], -1))  # fmt: skip
    rot[:, NECK] = R.quat_from_expmap(np.stack([0 * t, 0.2 * np.sin(0.3 * t), 0 * t], -1))
    return root, rot, t


def test_real_fast_motion_is_left_bit_for_bit() -> None:
    root, rot, _ = _take()
    r2, q2, rep = C.despike(root, rot, FPS)
    assert rep.joint_frames == 0 and rep.spikes == 0 and rep.left == 0
    np.testing.assert_array_equal(r2, root)
    assert np.abs(np.abs(np.sum(q2 * rot, axis=-1)) - 1.0).max() < 1e-12


@pytest.mark.parametrize("width", [1, 2])
def test_a_spike_is_repaired_where_it_is(width: int) -> None:
    """A neck that jumps 0.15 rad for one or two frames (a marker swap): found, re-
    interpolated, no pop left; every frame away from it untouched."""
    root, rot, _ = _take()
    k = 300
    bad = rot.copy()
    jump = R.quat_from_expmap(np.array([0.15, 0.0, 0.0]))
    bad[k : k + width, NECK] = R.quat_mul(jump, rot[k : k + width, NECK])
    assert Q.pop_frames(bad, FPS).any()
    _r2, q2, rep = C.despike(root, bad, FPS)
    assert not Q.pop_frames(q2, FPS).any()
    assert rep.spikes >= 1 and rep.left == 0 and set(rep.joints) == {"vc4"}
    assert rep.joint_frames <= C.MAX_RUN + 2
    err = np.degrees(R.quat_angle(q2[:, NECK], rot[:, NECK]))
    assert err.max() < 0.5  # back on the true path (which is nearly straight there)
    far = np.ones(rot.shape[0], bool)
    far[k - 4 : k + width + 4] = False
    assert np.abs(np.abs(np.sum(q2[far] * bad[far], axis=-1)) - 1.0).max() < 1e-12


def test_a_hitch_is_repaired_a_turn_is_not() -> None:
    """The elbow waits one frame in mid-swing (a frame that ran ahead): a hitch, repaired;
    the wave's own turns at each end, as slow, are left alone."""
    root, rot, _t = _take()
    k = 2 * 30 + 5  # a quarter period into the 1.5 Hz swing: full speed
    bad = rot.copy()
    bad[k] = bad[k + 1]
    _r2, q2, rep = C.despike(root, bad, FPS)
    assert rep.joints.get("l_elbow", 0) >= 1 and rep.joint_frames <= C.MAX_RUN + 2
    w = np.degrees(R.quat_angle(q2[:-1, ELBOW], q2[1:, ELBOW])) * FPS
    assert w[k - 2 : k + 3].min() > 100  # moving through, no stall


def test_jitter_low_pass_keeps_motion_and_removes_noise() -> None:
    root, rot, t = _take()
    rng = np.random.default_rng(1)
    noise = R.quat_from_expmap(rng.normal(0.0, np.radians(0.7), size=(t.size, 25, 3)))
    noisy = R.quat_mul(rot, noise)
    _r2, q2 = C.smooth(root, noisy)

    def steps(q: np.ndarray) -> np.ndarray:  # frame-to-frame jitter: the steps' error
        return np.degrees(R.quat_angle(q[:-1], q[1:]))

    before = np.abs(steps(noisy) - steps(rot)).mean()
    after = np.abs(steps(q2) - steps(rot)).mean()
    assert after < 0.5 * before
    # the 1.5 Hz swing keeps 93% or more of its peak speed
    _, clean = C.smooth(root, rot)
    w0 = np.degrees(R.quat_angle(rot[:-1, ELBOW], rot[1:, ELBOW])).max()
    w1 = np.degrees(R.quat_angle(clean[:-1, ELBOW], clean[1:, ELBOW])).max()
    assert w1 > 0.93 * w0
    # a constant pose and a huge root turn are filtered without harm
    still = np.tile(R.quat_from_yaw(np.array(3.0))[None, None], (50, 25, 1))
    _, s2 = C.smooth(root[:50], still)
    assert np.degrees(R.quat_angle(s2, still)).max() < 1e-6


def test_a_clip_cut_in_motion_eases_into_its_last_frame() -> None:
    """An elbow turning at a steady 120 deg/s when the clip ends: it slows down linearly
    over the added frames to a stop in the same last pose; no pop when it is held."""
    f = 60
    t = np.arange(f) / FPS
    root = np.zeros((f, 3))
    rot = np.zeros((f, 25, 4))
    rot[..., 0] = 1.0
    rot[:, ELBOW] = R.quat_from_expmap(np.stack([np.radians(120.0) * t, 0 * t, 0 * t], -1))
    r, q = ease_out(root, rot, FPS)
    k = round(EASE_S * FPS)
    assert q.shape[0] == f + k and r.shape[0] == f + k
    assert np.degrees(R.quat_angle(q[-1], rot[-1])).max() < 1e-6
    w = np.degrees(R.quat_angle(q[:-1, ELBOW], q[1:, ELBOW])) * FPS
    assert w[-1] < 0.1 * 120.0 and np.all(np.diff(w[-2 * k :]) < 0.5)  # slowing down
    np.testing.assert_allclose(w[: f - k - 2], 120.0, rtol=1e-6)  # untouched before
    held = np.concatenate([q, np.repeat(q[-1:], 30, 0)])
    assert not Q.pop_frames(held, FPS).any()
    # a clip that ends still is kept as it is
    still = np.repeat(rot[:1], 40, 0)
    assert ease_out(root[:40], still, FPS)[1] is still


# ----------------------------------------------------------------------- on the real data
def test_accad_spikes_go_fast_motion_stays(mocap_dir: Path) -> None:
    from posecast.engine.core.kinematics import fk_canonical
    from posecast.formats.mocapdb import read_canonical

    files = {"accad-female1/Female1_D2_Wait.bvh": 100.0,
             "accad-female1/Female1_D3_ConversationGestures.bvh": 80.0,
             "bandai-namco/dataset-1/data/dataset-1_guide_angry_001.bvh": 0.0,
             "reactidle/genuine/002_genuine.bvh": 3.0}  # fmt: skip
    for name, pops_before in files.items():
        t = read_canonical(mocap_dir / name)
        minutes = t.rotations.shape[0] / t.fps / 60
        before = Q.pop_frames(t.rotations, t.fps).sum() / minutes
        root, rot, rep = C.clean_motion(t.root_pos, t.rotations, t.fps)
        after = Q.pop_frames(rot, t.fps).sum() / minutes
        share = rep.joint_frames / (rot.shape[0] * 26)
        print(f"{name}: {before:.1f} -> {after:.2f} pops/min, {100 * share:.2f}% repaired")
        assert before >= pops_before and after == 0.0 and share < 0.03
        # the wrists' fast motion (their speed relative to the pelvis) stays
        _, p0 = fk_canonical(t.root_pos, t.rotations)
        _, p1 = fk_canonical(root, rot)
        wr = [CANONICAL.index["l_radiocarpal"], CANONICAL.index["r_radiocarpal"]]
        v0 = np.linalg.norm(np.diff(p0[:, wr] - p0[:, :1], axis=0), axis=-1)
        v1 = np.linalg.norm(np.diff(p1[:, wr] - p1[:, :1], axis=0), axis=-1)
        assert np.percentile(v1, 99) > 0.95 * np.percentile(v0, 99)


def test_db_info_reports_the_repairs(mocap_db: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from posecast.cli import main

    assert main(["db", "info", str(mocap_db), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)["repairs"]
    assert rep["joint_frames"] > 1000 and rep["left"] < 0.01 * rep["spikes"]
    assert any("Female1" in f for f in rep["files_repaired"]) and "l_elbow" in rep["joints"]
    assert rep["smoothing_frames"] == C.JITTER_SIGMA
    assert main(["db", "info", str(mocap_db)]) == 0
    assert "joint-frames re-interpolated" in capsys.readouterr().out


@pytest.mark.parametrize("tick_rate", [24.0, 30.0, 60.0])
def test_no_pops_at_any_tick_rate_or_emotion(mocap_db: Path, tick_rate: float) -> None:
    """Six characters, three minutes, at activation -0.8, 0 and 0.8: at most 0.5 pops per
    character-minute by ``posecast evaluate``'s measure (before cleaning: up to 46)."""
    from posecast.engine.idle.library import build_library
    from posecast.formats.database import load_database

    db = load_database(mocap_db)
    lib = build_library(db)
    for a in (-0.8, 0.0, 0.8):
        takes = Q.simulate_takes(db, 6, 180.0, tick_rate=tick_rate, emotion=(0.0, a),
                                 seed=7, library=lib)  # fmt: skip
        pops = [Q.pop_frames(r.astype(np.float64), tick_rate).sum() / 3.0 for _, r in takes]
        print(f"{tick_rate:g} Hz, activation {a:+.1f}: {np.mean(pops):.2f} pops/min")
        assert np.mean(pops) <= 0.5, (tick_rate, a, pops)

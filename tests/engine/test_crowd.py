"""The idle engine on the built-in starter database: behaviour, determinism, batching."""

from __future__ import annotations

import numpy as np
import pytest

from posecast.engine.core import rotations as R
from posecast.engine.core.skeleton import NUM_JOINTS
from posecast.engine.database.motiondb import ClipKind, MotionDB, Posture
from posecast.engine.idle.crowd import Crowd, Overlay, Poses
from posecast.engine.idle.library import IdleLibrary, build_library
from posecast.engine.idle.profile import Profile


@pytest.fixture(scope="module")
def lib(starter_db: MotionDB) -> IdleLibrary:
    return build_library(starter_db)


def run(crowd: Crowd, ticks: int, start: int = 1) -> list[Poses]:
    return [crowd.step(t) for t in range(start, start + ticks)]


def test_batched_equals_one_by_one(starter_db: MotionDB, lib: IdleLibrary) -> None:
    emotions = [(0.0, 0.0), (0.6, 0.5), (-0.7, -0.4), (0.2, -0.9), (-0.3, 0.8)]
    profiles = [Profile(), Profile(pause_min=0.5, pause_offset=1.0), Profile(speed=1.2),
                Profile(noise_amplitude=0.0), Profile(supplemental_rate=0.5)]  # fmt: skip
    batch = Crowd(starter_db, library=lib)
    for i, (e, p) in enumerate(zip(emotions, profiles, strict=True)):
        batch.add(100 + i, p, emotion=e, position=(i * 1.5, 0.0, 0.0), heading=0.3 * i)
    singles = []
    for i, (e, p) in enumerate(zip(emotions, profiles, strict=True)):
        c = Crowd(starter_db, library=lib)
        c.add(100 + i, p, emotion=e, position=(i * 1.5, 0.0, 0.0), heading=0.3 * i)
        singles.append(c)
    for t in range(1, 400):
        pb = batch.step(t)
        for i, c in enumerate(singles):
            ps = c.step(t)
            np.testing.assert_allclose(pb.rotations[i], ps.rotations[0], atol=2e-6)
            np.testing.assert_allclose(pb.root_pos[i], ps.root_pos[0], atol=2e-6)


def test_same_seed_same_frames_other_seed_differs(starter_db: MotionDB, lib: IdleLibrary) -> None:
    a, b, c = (Crowd(starter_db, library=lib) for _ in range(3))
    a.add(7)
    b.add(7)
    c.add(8)
    ra, rb, rc = run(a, 600), run(b, 600), run(c, 600)
    for x, y in zip(ra, rb, strict=True):
        assert np.array_equal(x.rotations, y.rotations)
        assert np.array_equal(x.root_pos, y.root_pos)
    diff = [float(np.abs(x.rotations - z.rotations).max()) for x, z in zip(ra, rc, strict=True)]
    assert np.mean(np.array(diff) > 1e-3) > 0.9


def test_pause_law_with_and_without_adaptation(starter_db: MotionDB, lib: IdleLibrary) -> None:
    # One crowd, six groups of 60 characters: (adaptation on/off) x (e_a = -1, 0, 1).
    p_m, p_o = 0.5, 1.0
    crowd = Crowd(starter_db, library=lib, record_events=True)
    groups = {}
    for adapt in (True, False):
        for e_a in (-1.0, 0.0, 1.0):
            prof = Profile(pause_min=p_m, pause_offset=p_o, adapt_pause=adapt,
                           supplemental_rate=0.0, noise_amplitude=0.0,
                           individuality=0.0, speed=1.0, blend_time=0.5)  # fmt: skip
            for _ in range(60):
                slot = crowd.add(len(groups), prof, emotion=(0.0, e_a), lod=1)
                groups[slot] = (adapt, e_a)
    run(crowd, 30 * 45)
    for adapt in (True, False):
        for e_a in (-1.0, 0.0, 1.0):
            rests = (
                np.array(
                    [
                        e.rest_ticks
                        for e in crowd.events
                        if e.kind == "rest" and groups[e.slot] == (adapt, e_a)
                    ]
                )
                / 30.0
            )
            assert rests.size > 600
            expected = p_m + ((1.0 - e_a) * 1.0 * p_o if adapt else p_o) / 2
            assert abs(rests.mean() - expected) / expected < 0.05, (adapt, e_a, rests.mean())


def test_rest_lengths_lie_in_the_law_interval(starter_db: MotionDB, lib: IdleLibrary) -> None:
    crowd = Crowd(starter_db, library=lib, record_events=True)
    prof = Profile(pause_min=1.0, pause_offset=3.0, alpha=1.5, beta=0.5, individuality=0.0)
    for i in range(20):
        crowd.add(i, prof, emotion=(0.0, 0.5), lod=1)
    run(crowd, 30 * 30)
    rests = np.array([e.rest_ticks for e in crowd.events if e.kind == "rest"]) / 30.0
    hi = 1.0 + (1.5 - 0.5) * 0.5 * 3.0
    assert rests.min() >= 1.0 - 1 / 30 and rests.max() <= hi + 1 / 30


def test_level_of_detail_switches_noise_off(starter_db: MotionDB, lib: IdleLibrary) -> None:
    far = Crowd(starter_db, library=lib)
    quiet = Crowd(starter_db, library=lib)
    near = Crowd(starter_db, library=lib)
    far.add(3, Profile(), lod=2)
    quiet.add(3, Profile(noise_amplitude=0.0, foot_motion=0.0))
    near.add(3, Profile())
    rf, rq, rn = run(far, 200), run(quiet, 200), run(near, 200)
    assert all(np.array_equal(a.rotations, b.rotations) for a, b in zip(rf, rq, strict=True))
    assert max(float(np.abs(a.rotations - b.rotations).max())
               for a, b in zip(rf, rn, strict=True)) > 1e-3  # fmt: skip


def test_membership_lod_and_profile_changes_reach_the_next_tick(
    starter_db: MotionDB, lib: IdleLibrary
) -> None:
    """The tick reuses its slot list and noise rows until a character comes or goes or
    its level of detail or profile changes; each change shows at the next tick."""
    crowd = Crowd(starter_db, library=lib)
    a, b = crowd.add(1), crowd.add(2)
    s = lib.style_points.shape[0]
    p1, p2 = crowd.step(1), crowd.step(2)
    assert p2.slots is p1.slots and not p1.slots.flags.writeable
    assert (crowd.coef[[a, b], s:] != 0).all()
    crowd.set_lod(a, 1)
    crowd.step(3)
    assert (crowd.coef[a, s:] == 0).all() and (crowd.coef[b, s:] != 0).all()
    crowd.set_profile(b, Profile(noise_amplitude=0.0))
    crowd.set_lod(a, 0)
    crowd.step(4)
    assert (crowd.coef[a, s:] != 0).all() and (crowd.coef[b, s:] == 0).all()
    c = crowd.add(3)
    p5 = crowd.step(5)
    assert list(p5.slots) == [a, b, c] and (crowd.coef[c, s:] != 0).all()
    crowd.remove(a)
    assert list(crowd.step(6).slots) == [b, c]


def test_rest_is_alive_but_feet_stay_planted(starter_db: MotionDB, lib: IdleLibrary) -> None:
    """During a rest the posture varies; planted feet stay (foot_motion 0) or creep by
    millimetres (foot_motion 4 mm: their wander), never more."""
    crowd = Crowd(starter_db, library=lib)
    rest = Profile(pause_min=30.0, pause_offset=0.0, individuality=0.0)
    crowd.add(11, rest.updated(foot_motion=0.0))
    crowd.add(11, rest.updated(foot_motion=0.004), position=(2.0, 0.0, 0.0))
    poses = run(crowd, 300)[30:]  # skip the IK ramp-in
    feet = np.stack([p.feet for p in poses])
    rot = np.stack([p.rotations[0] for p in poses])
    still = np.abs(feet[:, 0] - feet[0, 0]).max()
    creep = np.linalg.norm(feet[:, 1] - feet[0, 1], axis=-1).max()
    assert still < 0.001 and 0.001 < creep < 0.02  # metres
    assert R.quat_angle(rot[0], rot).max() > 0.005  # the posture varies (radians)


def test_shifts_visit_every_pair_and_request_shift(starter_db: MotionDB, lib: IdleLibrary) -> None:
    crowd = Crowd(starter_db, library=lib, record_events=True)
    for i in range(10):
        crowd.add(i, Profile(pause_min=0.5, pause_offset=1.0, supplemental_rate=0.0), lod=1)
    run(crowd, 30 * 40)
    pairs = {(e.posture_from, e.posture_to) for e in crowd.events if e.kind == "shift"}
    assert len(pairs) == 6
    s = crowd.slots()[0]
    target = (int(crowd.category[s]) + 1) % 3
    crowd.request_shift(int(s), target, 30 * 40 + 1)
    run(crowd, 200, start=30 * 40 + 1)
    assert any(e.kind == "shift" and e.slot == s and e.posture_to == target
               and e.tick >= 30 * 40 + 1 for e in crowd.events)  # fmt: skip
    with pytest.raises(ValueError, match="resting posture"):
        crowd.request_shift(int(s), 7, 0)


def test_overlay_blends_only_where_weighted(starter_db: MotionDB, lib: IdleLibrary) -> None:
    a = Crowd(starter_db, library=lib)
    b = Crowd(starter_db, library=lib)
    a.add(5)
    b.add(5)
    target = np.zeros((1, NUM_JOINTS, 3))
    target[0, 18] = [0.0, 0.0, 1.2]  # l_shoulder: raise the arm sideways
    weight = np.zeros((1, NUM_JOINTS))
    weight[0, 18] = 1.0
    for t in range(1, 60):
        pa = a.step(t)
        pb = b.step(t, Overlay(np.array([0]), target, weight))
    np.testing.assert_allclose(pb.expmap[0, 18], target[0, 18], atol=1e-6)
    others = [j for j in range(NUM_JOINTS) if j != 18]
    np.testing.assert_allclose(pa.rotations[0, others], pb.rotations[0, others], atol=1e-6)


def test_emotion_is_smoothed_and_clamped(starter_db: MotionDB, lib: IdleLibrary) -> None:
    crowd = Crowd(starter_db, library=lib)
    s = crowd.add(1, Profile(emotion_tau=1.0))
    crowd.set_emotion(s, 3.0, 4.0)
    np.testing.assert_allclose(crowd.emotion_target[s], [0.6, 0.8])
    crowd.step(1)
    assert 0 < crowd.emotion[s, 0] < 0.1
    run(crowd, 300, start=2)
    np.testing.assert_allclose(crowd.emotion[s], [0.6, 0.8], atol=1e-3)


def test_emotion_smoothing_settles_bit_for_bit(starter_db: MotionDB, lib: IdleLibrary) -> None:
    """Smoothing skips the emotions a step would leave as they are, and resumes when the
    target, the profile or the step size changes: the emotions stay those of the plain
    per-tick formula, bit for bit."""
    crowd = Crowd(starter_db, library=lib)
    tau = np.array([0.1, 0.0, 0.05])
    slots = [crowd.add(i, Profile(emotion_tau=float(t)), emotion=(0.2, -0.1)) for i, t in
             enumerate(tau)]  # fmt: skip
    want = crowd.emotion[slots].copy()
    target = want.copy()
    tick = 0
    for step in range(320):
        if step in (5, 200):
            s = 0 if step == 5 else 2
            target[s] = (0.7, 0.4) if step == 5 else (-0.3, 0.6)
            crowd.set_emotion(slots[s], *target[s])
            crowd.set_emotion(slots[1], *target[s][::-1])
            target[1] = target[s][::-1]
        if step == 260:
            tau[2] = 0.2
            crowd.set_profile(slots[2], Profile(emotion_tau=0.2))
            assert not crowd.settled[slots[2]]
        skip = 2 if step in (150, 151, 300) else 1
        tick += skip
        crowd.step(tick)
        k = np.where(tau > 0, 1.0 - np.exp(-(skip / crowd.tick_rate) / np.maximum(tau, 1e-9)), 1.0)
        want = want + k[:, None] * (target - want)
        np.testing.assert_array_equal(crowd.emotion[slots], want)
        if step in (5, 200):
            assert not crowd.settled[slots].all()
        if step in (149, 199, 259):  # long after the last change: every emotion settled
            assert crowd.settled[slots].all()
    np.testing.assert_allclose(crowd.emotion[slots], target, atol=1e-12)


def test_profile_validation() -> None:
    with pytest.raises(ValueError, match="alpha must be >= 1"):
        Profile(alpha=0.5)
    with pytest.raises(ValueError, match="beta must be >= 0"):
        Profile(beta=-1)
    with pytest.raises(ValueError, match="unknown profile field"):
        Profile.from_dict({"speeed": 1})


def test_remove_and_reuse_slots(starter_db: MotionDB, lib: IdleLibrary) -> None:
    crowd = Crowd(starter_db, library=lib, capacity=2)
    slots = [crowd.add(i) for i in range(5)]
    assert crowd.capacity >= 5
    crowd.remove(slots[1])
    p = crowd.step(1)
    assert list(p.slots) == [0, 2, 3, 4]
    assert crowd.add(9) == 1
    with pytest.raises(KeyError):
        crowd.set_lod(42, 1)
    assert Posture(int(crowd.category[0])) in (Posture.LEFT, Posture.RIGHT, Posture.BOTH)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_last_expmap_is_the_last_output(starter_db: MotionDB, lib: IdleLibrary,
                                        backend: str) -> None:  # fmt: skip
    """``last_expmap``: the last tick's character-space exp maps; a character added since
    (in a free or a reused slot) is at its first database frame."""
    crowd = Crowd(starter_db, library=lib, backend=backend, capacity=4)
    slots = np.array([crowd.add(i) for i in range(4)])
    first = crowd.last_expmap(slots)
    np.testing.assert_array_equal(first, starter_db.expmap[crowd.spawn_frame[slots]])
    p = run(crowd, 20)[-1]
    np.testing.assert_array_equal(crowd.last_expmap(slots[::-1]), p.expmap[::-1])
    crowd.remove(int(slots[2]))
    reused = crowd.add(77)
    assert reused == slots[2]
    got = crowd.last_expmap(slots)
    np.testing.assert_array_equal(got[[0, 1, 3]], p.expmap[[0, 1, 3]])
    np.testing.assert_array_equal(got[2], starter_db.expmap[crowd.spawn_frame[reused]])
    assert not np.array_equal(got[2], p.expmap[2])
    p = crowd.step(21)
    np.testing.assert_array_equal(crowd.last_expmap(slots), p.expmap)


def test_posture_noise_keeps_characters_in_place_with_their_feet_down(
    starter_db: MotionDB, lib: IdleLibrary
) -> None:
    """Posture noise is measured within resting motion: on the starter database (no REST
    clip shares a source with a balance shift) it once came from the balance shifts
    themselves, and noise of a weight shift's size, times the profile's amplitude, carried
    roots up to 1.5 m from their places in 4 s with both feet 0.1 m off the floor."""
    from posecast.engine.database.build import representative_rests

    kind = np.asarray(starter_db.clip_kind)
    seconds = (
        np.asarray(starter_db.clip_stop) - np.asarray(starter_db.clip_start)
    ) / starter_db.fps
    chosen = representative_rests(kind, starter_db.clip_sources, np.asarray(starter_db.clip_from),
                                  seconds)  # fmt: skip
    assert chosen.size and set(kind[chosen].tolist()) == {int(ClipKind.REST)}
    assert float(np.max(lib.noise_std)) < 0.05, lib.noise_std  # (a shift's PC: 0.17)
    from posecast.engine.simulation import Simulation

    sim = Simulation(starter_db, library=lib, seed=0)
    n = 100
    place = np.array([[3.0 * i, 0.0, 0.0] for i in range(n)])
    for i in range(n):
        sim.add_character(f"c{i:03d}", position=tuple(place[i]))
    off, foot = [], []
    for _ in range(150):
        p = sim.step().poses
        off.append(np.hypot(*(np.asarray(p.root_pos) - place)[:, [0, 2]].T))
        foot.append(np.asarray(p.feet)[:, :, 1].min(axis=1))  # the lower ankle, metres
    assert np.max(off) < 0.15, float(np.max(off))  # (lod 1, no noise at all: 0.04)
    assert np.max(foot) < 0.08, float(np.max(foot))  # (an ankle on the floor: 0.07)

"""Per-character traits and the calibration's response-surface fit (``engine.idle.fit``)."""

from __future__ import annotations

import numpy as np
import pytest

from posecast.engine.database.motiondb import MotionDB
from posecast.engine.idle import fit as F
from posecast.engine.idle.calibration import MAX_Z, TRAITS, character_draws, trait_factors
from posecast.engine.idle.crowd import Crowd
from posecast.engine.idle.profile import Profile


def test_character_draws_are_seeded_and_bounded() -> None:
    z1, ph1, u1 = character_draws(7)
    z2, ph2, u2 = character_draws(7)
    np.testing.assert_array_equal(z1, z2)
    np.testing.assert_array_equal(ph1, ph2)
    assert u1 == u2 and 0.0 <= u1 < 1.0
    others = np.array([character_draws(s)[0] for s in range(200)])
    assert np.abs(others).max() <= MAX_Z and abs(others.mean()) < 0.2
    assert 0.8 < others.std() < 1.2
    f = trait_factors(z1, 0.0)
    assert f == dict.fromkeys(TRAITS, 1.0)
    f1 = trait_factors(np.ones(len(TRAITS)), 1.0, dict.fromkeys(TRAITS, np.log(2.0)))
    assert all(v == pytest.approx(2.0) for v in f1.values())


def test_characters_differ_as_their_profile_says(starter_db: MotionDB) -> None:
    """individuality 0: every character gets its profile as it is; 1: each its own sway,
    pauses, noise, foot motion and speed, the same for the same seed; its own generator
    (its decisions' draws) is the one it had without traits."""
    spread = dict.fromkeys(TRAITS, 0.5)
    same = Crowd(starter_db, trait_spread=spread)
    diff = Crowd(starter_db, trait_spread=spread)
    p0 = Profile(sway=0.5, foot_motion=0.003, individuality=0.0)
    for s in range(6):
        same.add(s, p0)
        diff.add(s, p0.updated(individuality=1.0))
    for name in ("sway", "pause_min", "noise_amp", "noise_speed", "foot_amp", "speed"):
        a, b = getattr(same.params, name)[:6], getattr(diff.params, name)[:6]
        assert np.unique(a).size == 1, name
        assert np.unique(b).size == 6, name
    again = Crowd(starter_db, trait_spread=spread)
    again.add(3, p0.updated(individuality=1.0))
    assert again.params.sway[0] == diff.params.sway[3]
    plain = Crowd(starter_db)
    plain.add(3)
    g1, g2 = plain.generator(0), again.generator(0)
    assert g1.random() == g2.random()


def test_one_performer_keeps_a_character_one_person() -> None:
    """On the built-in database (14 performers): each character plays one performer's
    clips; different characters, different people."""
    from posecast.formats.database import open_database

    db = open_database()
    crowd = Crowd(db, record_events=True)
    for s in range(8):
        crowd.add(s, Profile(one_performer=True, pause_min=0.2, pause_offset=0.5))
    for t in range(1, 1800):
        crowd.step(t)
    perf = np.asarray(db.clip_performers)
    for s in range(8):
        clips = [e.clip for e in crowd.events if e.slot == s and e.kind != "rest"]
        assert clips and len(set(perf[clips])) == 1
    assert len({perf[e.clip] for e in crowd.events if e.kind != "rest"}) > 3


def _synthetic_design(
    n: int = 60, seed: int = 0, noise: float = 0.05
) -> tuple[F.Design, np.ndarray]:
    """A design whose statistics follow known planes in the log knobs."""
    rng = np.random.default_rng(seed)
    lo = np.log([F.DESIGN_RANGE[t][0] for t in TRAITS])
    hi = np.log([F.DESIGN_RANGE[t][1] for t in TRAITS])
    logk = lo + rng.random((n, len(TRAITS))) * (hi - lo)
    coef = np.zeros((len(F.FIT_STATS), 1 + len(TRAITS)))
    coef[:, 0] = np.linspace(0.5, 2.0, len(F.FIT_STATS))
    for i, s in enumerate(F.FIT_STATS):  # each statistic answers mostly its own knob
        for k, t in enumerate(TRAITS):
            coef[i, 1 + k] = 0.9 if F.PRIMARY[t] == s and t != "noise_speed" else 0.1 * (k - i) / 5
    y = coef[:, 0] + logk @ coef[:, 1:].T + rng.normal(0, noise, (n, len(F.FIT_STATS)))
    stats = [{s: float(np.exp(y[r, i]) - F.EPS[s]) for i, s in enumerate(F.FIT_STATS)}
             for r in range(n)]  # fmt: skip
    return F.Design(np.exp(logk), stats), coef


def test_the_response_planes_are_recovered_and_inverted() -> None:
    d, coef = _synthetic_design()
    resp = F.fit_response(d)
    np.testing.assert_allclose(resp.coef[:, 1:], coef[:, 1:], atol=0.05)
    np.testing.assert_allclose(resp.coef[:, 0], coef[:, 0], atol=0.15)  # extrapolated
    assert np.all(resp.resid < 0.08)
    # real takes made by the same planes at known knobs: the solve finds them back
    want = {"sway": 0.4, "pause": 1.3, "noise_amplitude": 2.0, "noise_speed": 0.3,
            "foot_motion": 0.004, "speed": 0.9}  # fmt: skip
    logk = np.log([want[t] for t in TRAITS])
    rng = np.random.default_rng(5)
    real = []
    for _ in range(9):
        y = coef[:, 0] + (logk + rng.normal(0, 0.3, len(TRAITS))) @ coef[:, 1:].T
        real.append({s: float(np.exp(y[i]) - F.EPS[s]) for i, s in enumerate(F.FIT_STATS)})
    cal = F.solve(resp, real)
    for t in ("sway", "pause", "noise_amplitude", "foot_motion"):
        assert cal.knobs[t] == pytest.approx(want[t], rel=0.35), t
    assert all(0.0 <= v <= F.MAX_SPREAD[t] for t, v in cal.spread.items())
    assert cal.spread["sway"] > 0.1 and cal.profile.individuality == 1.0
    assert cal.profile.sway == pytest.approx(cal.knobs["sway"])
    assert cal.profile.pause_min == pytest.approx(F.BASE.pause_min * cal.knobs["pause"])
    with pytest.raises(ValueError, match="at least two"):
        F.solve(resp, real[:1])

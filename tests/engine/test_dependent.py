"""engine/gesture/dependent.py: the learned dependent-joint estimator, its use in the
gesture layers and the realizer, and the held-out protocol on ../shared/mocap."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from posecast.engine.core import rotations as R
from posecast.engine.core.skeleton import CANONICAL, NUM_JOINTS
from posecast.engine.database.motiondb import MotionDB
from posecast.engine.gesture.dependent import (
    DEFAULT_RIDGE,
    DEPENDENT_JOINTS,
    KEYED_JOINTS,
    NUM_FEATURES,
    RIDGE_GRID,
    DependentModel,
    choose_ridge,
    dependent_joint_mask,
    dependent_model,
    features,
    fit_dependent_model,
    mirror_expmap,
    session_key,
)
from posecast.engine.gesture.dependent_eval import CANDIDATES, evaluate, folds
from posecast.engine.gesture.pcafilter import joint_mask
from posecast.engine.gesture.realizer import Realizer
from posecast.engine.idle.library import build_library
from posecast.engine.simulation import Simulation
from posecast.formats.bml import parse_bml
from posecast.formats.database import load_database

NS = 'xmlns="http://www.bml-initiative.org/bml/bml-1.0" xmlns:posecast="http://posecast.dev/bml"'
DEP = dependent_joint_mask()
KEY = joint_mask(KEYED_JOINTS)
RNG = np.random.default_rng(3)


def bml(body: str, bid: str, char: str) -> Any:
    return parse_bml(f'<bml {NS} id="{bid}" characterId="{char}">{body}</bml>')


def make(db: MotionDB, *chars: str) -> tuple[Simulation, Realizer]:
    sim = Simulation(db, seed=1, library=build_library(db))
    for i, c in enumerate(chars):
        sim.add_character(c, position=(1.5 * i, 0.0, 0.0))
    r = Realizer(sim)
    sim.layers.append(r)
    return sim, r


def run(sim: Simulation, ticks: int) -> list[Any]:
    events = []
    for _ in range(ticks):
        events += sim.step().events
    return events


def _poses(n: int = 40, spread: float = 0.8) -> np.ndarray:
    e = RNG.normal(0, spread, (n, NUM_JOINTS, 3))
    e[:, DEP] = 0.0
    return e


def test_features_see_only_the_keyed_joints_and_are_bounded() -> None:
    x = _poses()
    f = features(x)
    assert f.shape == (40, NUM_FEATURES) and f.dtype == np.float64
    y = x.copy()
    y[:, ~KEY] = RNG.normal(0, 1.0, (40, int((~KEY).sum()), 3))  # anything else
    np.testing.assert_array_equal(features(y), f)
    assert np.all(np.abs(f) <= 1.0 + 1e-9)  # unit directions and products of 0.54 m
    with pytest.raises(ValueError, match=r"expmap must have shape \(\.\.\., 25, 3\)"):
        features(np.zeros((3, 24, 3)))


def test_fit_is_deterministic_and_neutral_stays_about_neutral(starter_db: MotionDB) -> None:
    a, b = fit_dependent_model(starter_db), fit_dependent_model(starter_db)
    np.testing.assert_array_equal(a.weights, b.weights)
    assert a.families == ("synthetic",) and a.num_frames > 1000
    assert set(a.rests) == {"synthetic"}
    deg = np.degrees(np.linalg.norm(a.neutral_prediction(), axis=-1))
    assert deg.max() < 6.0, deg
    assert dependent_model(starter_db) is dependent_model(starter_db)  # cached


def test_apply_holds_every_joint_it_does_not_estimate(starter_db: MotionDB) -> None:
    m = fit_dependent_model(starter_db)
    x = _poses()
    y = m.apply(x)
    np.testing.assert_array_equal(y[:, ~DEP], x[:, ~DEP])
    np.testing.assert_allclose(y[:, DEP], m.predict(x), atol=1e-12)
    some = joint_mask("vc4 l_sternoclavicular")
    z = m.apply(x, free=some)
    np.testing.assert_array_equal(z[:, ~some], x[:, ~some])
    np.testing.assert_array_equal(z[:, some], y[:, some])
    np.testing.assert_array_equal(m.apply(x, free=np.zeros(25, bool)), x)
    with pytest.raises(ValueError, match=r"free joints must be dependent joints .*'l_elbow'"):
        m.apply(x, free=joint_mask("vl5 l_elbow"))
    with pytest.raises(ValueError, match="unknown family 'nobody'; the model knows synthetic"):
        m.predict(x, family="nobody")


def test_the_model_treats_left_and_right_alike(starter_db: MotionDB) -> None:
    """Fitted on every frame and its mirror, the estimate of a mirrored pose is the mirror
    of the estimate."""
    m = fit_dependent_model(starter_db, normalize_families=False)
    x = _poses()
    full = m.apply(x)
    np.testing.assert_allclose(m.apply(mirror_expmap(x))[:, DEP],
                               mirror_expmap(full)[:, DEP], atol=1e-9)  # fmt: skip


def test_a_family_rest_posture_is_taken_out_and_put_back(starter_db: MotionDB) -> None:
    m = fit_dependent_model(starter_db)
    rest = m.rests["synthetic"]
    # the family's rest posture (its keyed joints) is estimated as the family's rest
    x = np.asarray(R.expmap_from_quat(rest))[None]
    got = R.quat_from_expmap(m.predict(x, family="synthetic"))[0]
    want = R.quat_from_expmap(m.neutral_prediction())
    want = R.quat_mul(rest[[CANONICAL.index[n] for n in DEPENDENT_JOINTS]], want)
    assert float(np.degrees(R.quat_angle(got, want)).max()) < 1e-6


def test_weights_shape_and_empty_fit(starter_db: MotionDB) -> None:
    with pytest.raises(ValueError, match=r"weights must have shape \(30, 27\)"):
        DependentModel(np.zeros((3, 27)))
    with pytest.raises(ValueError, match="ridge must be a finite number > 0"):
        fit_dependent_model(starter_db, ridge=0.0)
    none = fit_dependent_model(starter_db, exclude=np.ones(starter_db.num_clips, bool))
    assert none.num_frames == 0 and not none.weights.any()
    np.testing.assert_array_equal(none.predict(_poses(3)), 0.0)


def test_a_session_rest_posture_and_its_weights(starter_db: MotionDB) -> None:
    """With a family and a style, the session's rest posture and weights are used; a
    session the model does not know, or a style without a family, is refused."""
    m = fit_dependent_model(starter_db)
    styles = ("angry", "happy", "normal", "proud", "sad", "tired")
    assert set(m.session_rests) == {session_key("synthetic", s) for s in styles}
    assert m.session_weights is not None and m.session_ridge is not None
    assert m.ridge.shape == m.session_ridge.shape == (9,)
    assert set(m.ridge.tolist()) <= set(RIDGE_GRID)
    rest = m.session_rests["synthetic:sad"]
    dep = [CANONICAL.index[n] for n in DEPENDENT_JOINTS]
    x = _poses(5)
    got = R.quat_from_expmap(m.predict(x, family="synthetic", style="sad"))
    q = R.quat_mul(R.quat_conj(rest), R.quat_from_expmap(x))
    y = (features(R.expmap_from_quat(q)) @ m.session_weights).reshape(5, 9, 3)
    want = R.quat_mul(rest[dep], R.quat_from_expmap(y))
    assert float(np.degrees(R.quat_angle(got, want)).max()) < 1e-6
    assert m.has_session("synthetic", "sad") and not m.has_session("synthetic", "calm")
    with pytest.raises(ValueError, match="unknown style 'calm' of family 'synthetic'; the "
                       "model knows angry, happy, normal, proud, sad, tired"):  # fmt: skip
        m.predict(x, family="synthetic", style="calm")
    with pytest.raises(ValueError, match="a style needs a family"):
        m.predict(x, style="sad")
    plain = fit_dependent_model(starter_db, sessions=False)
    assert plain.session_weights is None and not plain.session_rests
    np.testing.assert_array_equal(plain.weights, m.weights)


def test_choose_ridge_per_joint_by_leave_one_group_out() -> None:
    """A joint that is a clean linear function of the features gets a weak ridge, one
    that is noise the strongest of the grid; one group leaves nothing to hold out."""
    rng = np.random.default_rng(5)
    n = 600
    x = rng.normal(0, 0.3, (2 * n, NUM_FEATURES))
    y = 0.02 * rng.normal(size=(2 * n, 27))  # noise: nothing to learn
    y[:, 0:3] = x[:, :3] * 0.5  # joint 0 (vl5) follows three features exactly
    groups = np.repeat(np.array(["a", "b", "c"]), n // 3)
    lam = choose_ridge(x, y, groups)
    assert lam is not None and lam.shape == (9,)
    assert lam[0] == RIDGE_GRID[0]
    assert np.all(lam[1:] == RIDGE_GRID[-1])
    assert choose_ridge(x, y, np.full(n, "a")) is None


def test_one_lexeme_leaves_no_ridge_to_choose(starter_db: MotionDB) -> None:
    one = dataclasses.replace(starter_db, clip_lexemes=["beat"] * starter_db.num_clips)
    m = fit_dependent_model(one, sessions=False)
    np.testing.assert_array_equal(m.ridge, DEFAULT_RIDGE)
    np.testing.assert_array_equal(fit_dependent_model(starter_db, ridge=0.01).ridge, 0.01)


def test_the_layers_estimate_free_joints_of_keyed_gestures(starter_db: MotionDB) -> None:
    """A procedural gesture in the realizer: its dependent joints come from the model of
    its arms and head (the joints it keys and the protected ones stay as keyed), an
    additive head gesture gets the estimate's change from the neutral posture's."""
    sim, r = make(starter_db, "alice", "bob")
    r.submit(bml('<gesture id="g1" lexeme="offer" posecast:source="procedural" '
                 'posecast:protect="vc4"/>', "b1", "alice"))  # fmt: skip
    r.submit(bml('<head id="h1" lexeme="NOD" repetition="2"/>', "b2", "bob"))
    run(sim, 25)
    lay = r.layers
    rows = np.flatnonzero(lay.a["used"])
    x = lay.poses(rows, float(sim.tick))
    model = r.dependent
    assert lay.dependent is model
    for i, row in enumerate(rows):
        est = lay.a["est"][row]
        assert lay.a["hasest"][row]
        # the raw sample (before the estimate), with the modifiers, at this tick
        lay.a["hasest"][row] = False
        raw = lay.poses(rows[i : i + 1], float(sim.tick))[0]
        lay.a["hasest"][row] = True
        pred = model.predict(raw)
        if lay.a["additive"][row]:
            pred = pred - model.neutral_prediction()
        dep = np.array([CANONICAL.index[n] for n in DEPENDENT_JOINTS])
        np.testing.assert_allclose(x[i, dep[est]], pred[est], atol=1e-9)
        np.testing.assert_array_equal(x[i, dep[~est]], raw[dep[~est]])
        keep = np.ones(25, bool)
        keep[dep[est]] = False
        np.testing.assert_array_equal(x[i, keep], raw[keep])
        if not lay.a["additive"][row]:
            assert not est[DEPENDENT_JOINTS.index("vc4")]  # protected
            assert np.degrees(np.linalg.norm(pred[est], axis=-1)).max() > 0.5


def test_the_paper_filter_stays_selectable_in_bml(starter_db: MotionDB) -> None:
    sim, r = make(starter_db, "alice")
    r.submit(bml('<gesture id="g1" lexeme="offer" posecast:source="procedural" '
                 'posecast:filterStart="12"/>', "b1", "alice"))  # fmt: skip
    r.submit(bml('<gesture id="g2" lexeme="offer" posecast:source="procedural" '
                 'posecast:filterMode="scale"/>', "b2", "alice"))  # fmt: skip
    run(sim, 3)
    rows = np.flatnonzero(r.layers.a["used"])
    assert rows.size == 2
    assert not r.layers.a["hasest"][rows].any() and r.layers.a["filt"][rows].all()
    r.submit(bml('<gesture id="g3" lexeme="offer" posecast:filterMode="nope"/>', "b3", "alice"))
    evs = run(sim, 2)
    warned = [e for e in evs if "filterMode" in str(getattr(e, "description", ""))]
    assert len(warned) == 1 and "must be one of scale, map, regress" in warned[0].description


# --------------------------------------------------------------------------- real data
@pytest.fixture(scope="module")
def real(mocap_db: Path) -> MotionDB:
    return load_database(mocap_db)


def test_held_out_lexemes_and_styles(real: MotionDB) -> None:
    """The protocol of ``posecast evaluate naturalize`` on ../shared/mocap (issue 15's
    target): every held-out lexeme at least 20% below the neutral error (measured 21-56%:
    respond, one recording, 21.4%), every held-out style at least 30% (measured 34-66%),
    keyed joints exactly as given. Without the session rest postures (``regress-family``)
    call and respond miss the target; the paper's filter does far less and moves the keyed
    joints."""
    res = evaluate(real, folds(real), ("neutral", "regress", "regress-family", "scale"))
    table = {(r.fold.by, r.fold.name): r for r in res}
    print("\nheld out                regress  family   scale  (share of the neutral error removed)")
    for (by, name), r in table.items():
        print(f"  {by:6s} {name:14s} {100 * r.gain('regress'):6.1f}% "
              f"{100 * r.gain('regress-family'):6.1f}% {100 * r.gain('scale'):6.1f}%")  # fmt: skip
    lexemes = {n: r for (b, n), r in table.items() if b == "lexeme"}
    styles = {n: r for (b, n), r in table.items() if b == "style"}
    assert set(lexemes) == {"bow", "bye", "byebye", "call", "conversation", "guide", "respond"}
    assert len(styles) == 15
    for n, r in lexemes.items():
        assert r.gain("regress") >= 0.2, n
    for n in ("bow", "bye", "byebye", "conversation", "guide"):
        assert lexemes[n].gain("regress") >= 0.4, n
    assert min(lexemes[n].gain("regress-family") for n in ("call", "respond")) < 0.2
    for n, r in styles.items():
        assert r.gain("regress") >= 0.3, n
    for r in res:
        assert r.keyed_moved["regress"][1] < 1e-9  # exactly as given (up to rounding)
        assert r.gain("regress") > r.gain("scale")
    assert np.mean([r.keyed_moved["scale"][0] for r in res]) > 1.0  # the filter moves them


def test_every_candidate_runs(real: MotionDB) -> None:
    one = [f for f in folds(real, ("lexeme",)) if f.name == "respond"]
    res = evaluate(real, one, list(CANDIDATES))
    assert set(res[0].errors) == set(CANDIDATES)
    for c, e in res[0].errors.items():
        assert e.shape == (9,) and np.all(np.isfinite(e)), c
    with pytest.raises(ValueError, match="unknown candidates"):
        evaluate(real, one, ["oracle"])


def test_the_realizers_case_is_relative_to_the_family_rest(starter_db: MotionDB) -> None:
    """``at_rest``: the held-out frames relative to their family's rest posture (from the
    fit's REST clips), estimated without family: the neutral baseline is their angle from
    the identity and regress is the realizer's model on them."""
    fold = [f for f in folds(starter_db, ("lexeme",)) if f.name == "wave"]
    (res,) = evaluate(starter_db, fold, ("neutral", "regress"), at_rest=True)
    (plain,) = evaluate(starter_db, fold, ("neutral", "regress"))
    model = fit_dependent_model(starter_db, exclude=fold[0].exclude)
    dep = [CANONICAL.index[n] for n in DEPENDENT_JOINTS]
    frames = np.concatenate([np.arange(starter_db.clip_start[c], starter_db.clip_stop[c])
                             for c in fold[0].test])  # fmt: skip
    q = R.quat_normalize(np.asarray(starter_db.rotations[frames], np.float64))
    rel = R.quat_mul(R.quat_conj(model.rests["synthetic"]), q)
    truth = R.expmap_from_quat(np.where(rel[..., :1] < 0, -rel, rel))
    keyed = truth.copy()
    keyed[:, dep] = 0.0
    want_neutral = np.degrees(R.quat_angle(rel[:, dep], np.array([1.0, 0, 0, 0]))).mean(axis=0)
    np.testing.assert_allclose(res.errors["neutral"], want_neutral, atol=1e-6)
    pred = R.quat_from_expmap(model.predict(keyed))
    want = np.degrees(R.quat_angle(pred, rel[:, dep])).mean(axis=0)
    np.testing.assert_allclose(res.errors["regress"], want, atol=1e-6)
    assert not np.allclose(res.errors["neutral"], plain.errors["neutral"])

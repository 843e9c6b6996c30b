"""The PCA scaling filter (section 4): shapes, batching, the upper body only, and what it
does to real and keyed postures of ``../shared/mocap`` (the paper's Figures 4 and 5)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from posecast.engine.core import rotations as R
from posecast.engine.core.skeleton import LOWER_MASK, NUM_JOINTS, UPPER_DIM
from posecast.engine.database.build import STANDING_KINDS, upper_pca_weights
from posecast.engine.database.motiondb import ClipKind, MotionDB, PCAModel
from posecast.engine.database.pca import fit_pca, upper_body_vectors
from posecast.engine.gesture.lexicon import Lexicon
from posecast.engine.gesture.pcafilter import (
    FilterSpec,
    apply_matrix,
    dependent_mask,
    filter_pose,
    filter_scales,
    filter_upper,
    joint_mask,
    map_matrix,
    map_pose,
    pc_coefficients,
    pc_energy_above,
    pc_residual_above,
    scale_matrix,
)
from posecast.formats.database import load_database

RNG = np.random.default_rng(7)
#: Joints the paper calls dependent: spine, neck and the shoulder girdle (clavicles).
TRUNK = "vl5 vl1 vt10 vt6 vt1 vc4 vc2 l_sternoclavicular r_sternoclavicular"


def _model(n: int = 400, d: int = UPPER_DIM, seed: int = 0) -> PCAModel:
    """A PCA of correlated random data with a decaying spectrum."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, d)) * np.geomspace(1.0, 1e-3, d) @ np.linalg.qr(
        rng.normal(size=(d, d)))[0]  # fmt: skip
    return fit_pca(x + 0.3)


# --------------------------------------------------------------------------- shapes
def test_default_shape_is_the_papers() -> None:
    s = FilterSpec().scales(_model())
    assert s.shape == (48,)
    np.testing.assert_array_equal(s[:20], 1.0)
    np.testing.assert_allclose(s[20:24], [0.8, 0.6, 0.4, 0.2])
    np.testing.assert_array_equal(s[24:], 0.0)


def test_shapes_step_ramp_cosine() -> None:
    step = filter_scales(10, 4, 3, "step")
    np.testing.assert_array_equal(step, [1, 1, 1, 1, 0, 0, 0, 0, 0, 0])
    cos = filter_scales(10, 4, 3, "cosine")
    np.testing.assert_allclose(cos[:4], 1.0)
    assert np.all(np.diff(cos) <= 1e-12) and cos[-1] == 0.0
    np.testing.assert_allclose(cos[5], 0.5)  # the middle of the fall
    ramp = filter_scales(10, 2.5, 1, "ramp")  # a fractional start
    np.testing.assert_allclose(ramp[:5], [1, 1, 1, 0.25, 0])  # u = (i - 2.5 + 1) / 2


def test_default_start_scales_with_the_dimension() -> None:
    assert FilterSpec().resolved_start(48) == 20
    assert FilterSpec().resolved_start(24) == 10
    assert FilterSpec(7).resolved_start(24) == 7


@pytest.mark.parametrize(
    ("kw", "match"),
    [({"shape": "gauss"}, "shape must be one of"), ({"start": -1}, "start must be"),
     ({"width": 0}, "width must be"), ({"start": float("nan")}, "start must be")],
)  # fmt: skip
def test_bad_specs(kw: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        FilterSpec(**kw)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- algebra
def test_all_ones_is_identity_and_step_is_a_projection() -> None:
    m = _model()
    x = RNG.normal(size=(5, 48))
    np.testing.assert_allclose(filter_upper(x, m, np.ones(48)), x, atol=1e-5)
    s = filter_scales(48, 12, 1, "step")
    once = filter_upper(x, m, s)
    np.testing.assert_allclose(filter_upper(once, m, s), once, atol=1e-5)
    assert np.linalg.norm(once - x) > 1e-3
    # what was removed lies in the dropped components only
    c = pc_coefficients(once, m)
    np.testing.assert_allclose(c[:, 12:], 0.0, atol=1e-5)


@settings(max_examples=25, deadline=None)
@given(st.integers(min_value=1, max_value=6), st.floats(min_value=0, max_value=48))
def test_batched_per_row_scales_equal_one_by_one(n: int, start: float) -> None:
    m = _model()
    rng = np.random.default_rng(n)
    x = rng.normal(size=(n, 25, 3))
    scales = np.stack([filter_scales(48, start * (i + 1) / n, 2 + i, "ramp") for i in range(n)])
    keep = rng.uniform(size=(n, 25)) < 0.3
    batch = filter_pose(x, m, scales, keep)
    for i in range(n):
        np.testing.assert_allclose(batch[i], filter_pose(x[i], m, scales[i], keep[i]), atol=1e-9)


def test_only_the_upper_body_is_filtered_and_protected_joints_stay() -> None:
    m = _model()
    x = RNG.normal(size=(3, NUM_JOINTS, 3))
    keep = joint_mask("l_shoulder r_elbow")
    y = filter_pose(x, m, filter_scales(48, 5), keep)
    np.testing.assert_array_equal(y[:, LOWER_MASK], x[:, LOWER_MASK])  # root and legs
    np.testing.assert_array_equal(y[:, keep], x[:, keep])
    moved = ~LOWER_MASK & ~keep
    assert np.all(np.linalg.norm(y[:, moved] - x[:, moved], axis=-1).max(axis=1) > 1e-3)


def test_energy_above() -> None:
    c = np.array([[3.0, 4.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 1.0]])
    np.testing.assert_allclose(pc_energy_above(c, 1), [16 / 25, 0.0, 0.5])
    np.testing.assert_allclose(pc_energy_above(c, 0), [1.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="k must lie in"):
        pc_energy_above(c, 5)


def test_joint_mask_names_and_errors() -> None:
    m = joint_mask("l_shoulder, l_wrist")  # H-Anim 1.1 spelling of l_radiocarpal
    assert m.sum() == 2
    with pytest.raises(ValueError, match="unknown joint 'elbow'"):
        joint_mask(["elbow"])


def test_shape_errors() -> None:
    m = _model()
    with pytest.raises(ValueError, match=r"upper must have shape \(\.\.\., 48\)"):
        filter_upper(np.zeros((2, 47)), m, np.ones(48))
    with pytest.raises(ValueError, match=r"scales must have shape \(\.\.\., 48\)"):
        filter_upper(np.zeros((2, 48)), m, np.ones(20))
    with pytest.raises(ValueError, match=r"expmap must have shape"):
        filter_pose(np.zeros((2, 24, 3)), m, np.ones(48))
    with pytest.raises(ValueError, match="upper-body PCA of dimension 48"):
        filter_pose(np.zeros((2, 25, 3)), _model(d=30), np.ones(30))


# --------------------------------------------------------------------------- map mode
def test_scale_matrix_is_the_filter() -> None:
    m = _model()
    x = RNG.normal(size=(4, 48))
    s = filter_scales(48, 9, 3, "cosine")
    mat = scale_matrix(m, s)
    np.testing.assert_allclose(m.mean + (x - m.mean) @ mat, filter_upper(x, m, s), atol=1e-9)
    np.testing.assert_allclose(FilterSpec(9, 3, "cosine").matrix(m), mat)
    p = RNG.normal(size=(3, 25, 3))
    np.testing.assert_allclose(apply_matrix(p, m, mat), filter_pose(p, m, s), atol=1e-9)


def test_map_is_the_gaussian_conditional_mean() -> None:
    """With a full-rank model and small noise, the free joints get
    ``m_f + S_fh S_hh^-1 (x_h - m_h)`` of the model's covariance; held joints and the
    lower body stay exactly; the free joints' input does not matter."""
    m = _model(seed=3)
    free = joint_mask("vl5 vt6 vc4 l_sternoclavicular")
    fd = np.repeat(free[9:], 3)
    c = m.components.astype(np.float64)
    cov = (c.T * m.explained_variance.astype(np.float64)) @ c
    x = RNG.normal(size=(5, 25, 3))
    y = map_pose(x, m, free, noise=1e-12)
    up = x[:, 9:].reshape(5, 48)
    mu = m.mean.astype(np.float64)
    want = mu[fd] + (up[:, ~fd] - mu[~fd]) @ np.linalg.solve(cov[np.ix_(~fd, ~fd)],
                                                            cov[np.ix_(~fd, fd)])  # fmt: skip
    np.testing.assert_allclose(y[:, 9:].reshape(5, 48)[:, fd], want, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(y[:, ~free], x[:, ~free])
    x2 = x.copy()
    x2[:, free] = RNG.normal(size=(5, int(free.sum()), 3))
    np.testing.assert_allclose(map_pose(x2, m, free, noise=1e-12), y, atol=1e-9)


def test_map_recovers_a_posture_in_the_span_and_noise_shrinks_to_the_mean() -> None:
    m = _model(seed=5)
    free = joint_mask("vl1 vt10 vt1 r_sternoclavicular")
    coef = RNG.normal(size=(3, 12)) * np.sqrt(m.explained_variance[:12])
    up = m.mean + coef @ m.components[:12]  # postures of the first 12 components only
    x = np.zeros((3, 25, 3))
    x[:, 9:] = up.reshape(3, 16, 3)
    truth = x.copy()
    x[:, free] = 0.0
    y = map_pose(x, m, free, noise=1e-12, num_components=12)  # 36 held dims, 12 unknowns
    np.testing.assert_allclose(y, truth, atol=1e-5)
    huge = map_pose(x, m, free, noise=1e9)  # the prior wins: the free joints go to the mean
    mean = np.broadcast_to(m.mean.reshape(16, 3), (3, 16, 3))[:, free[9:]]
    np.testing.assert_allclose(huge[:, free], mean, atol=1e-5)


def test_map_matrix_holds_everything_without_free_joints_and_validates() -> None:
    m = _model()
    np.testing.assert_array_equal(map_matrix(m, np.zeros(25, bool)), np.eye(48))
    keep = joint_mask("vl5")
    f = map_matrix(m, joint_mask("vl5 vl1"))
    g = FilterSpec(mode="map").matrix(m, joint_mask("vl1"))
    x = RNG.normal(size=(2, 25, 3))
    np.testing.assert_allclose(map_pose(x, m, joint_mask("vl5 vl1"), keep=keep),
                               apply_matrix(x, m, g), atol=1e-12)  # fmt: skip
    assert not np.allclose(f, g)
    with pytest.raises(ValueError, match="upper-body joints, got \\['l_knee'\\]"):
        map_matrix(m, joint_mask("l_knee vl5"))
    with pytest.raises(ValueError, match="noise must be a finite number > 0"):
        map_matrix(m, joint_mask("vl5"), noise=0.0)
    with pytest.raises(ValueError, match=r"free must have shape \(25,\)"):
        map_matrix(m, np.ones(16, bool))
    with pytest.raises(ValueError, match="num_components must be >= 1"):
        map_matrix(m, joint_mask("vl5"), num_components=0)
    with pytest.raises(ValueError, match="filter mode must be one of"):
        FilterSpec(mode="nearest")
    with pytest.raises(ValueError, match="the regress mode is not a matrix"):
        FilterSpec(mode="regress").matrix(m)
    with pytest.raises(ValueError, match="filter noise must be"):
        FilterSpec(mode="map", noise=-1.0)
    with pytest.raises(ValueError, match=r"matrix must have shape \(48, 48\)"):
        apply_matrix(x, m, np.eye(47))


def test_dependent_mask_leaves_keyed_joints_held() -> None:
    assert dependent_mask().sum() == 9
    np.testing.assert_array_equal(dependent_mask(), joint_mask(TRUNK))
    x = np.zeros((4, 25, 3))
    x[2, joint_mask("vc4")] = 0.1  # a head gesture keys the neck
    x[:, joint_mask("r_shoulder")] = 0.5
    np.testing.assert_array_equal(dependent_mask(x), joint_mask(TRUNK) & ~joint_mask("vc4"))


def test_residual_above() -> None:
    c = np.array([[3.0, 4.0, 0.0, 12.0], [0.0, 0.0, 0.0, 0.0]])
    np.testing.assert_allclose(pc_residual_above(c, 1), [np.sqrt(160.0), 0.0])
    np.testing.assert_allclose(pc_residual_above(c, 4), [0.0, 0.0])
    with pytest.raises(ValueError, match="k must lie in"):
        pc_residual_above(c, 5)


def test_upper_pca_weights_balance_gesture_families() -> None:
    kind = np.array([ClipKind.GESTURE, ClipKind.GESTURE, ClipKind.REST, ClipKind.GESTURE,
                     ClipKind.OTHER])  # fmt: skip
    sources = ["bandai/a.bvh", "bandai/b.bvh", "reactidle/c.bvh", "accad/d.bvh", "x/e"]
    n = np.array([100, 300, 5000, 50, 70])
    w = upper_pca_weights(kind, sources, n)
    np.testing.assert_allclose(w * n, [0.125, 0.375, 0.0, 0.5, 0.0])  # per family 1/2
    idle = upper_pca_weights(np.array([ClipKind.REST, ClipKind.OTHER, ClipKind.TRANSITION]),
                             ["a/x", "b/y", "c/z"], np.array([10, 20, 30]))  # fmt: skip
    np.testing.assert_allclose(idle, [0.025, 0.0, 0.025])
    with pytest.raises(ValueError, match="one entry per clip"):
        upper_pca_weights(kind, sources[:2], n)


# --------------------------------------------------------------------------- real data
@pytest.fixture(scope="module")
def real(mocap_db: Path) -> MotionDB:
    return load_database(mocap_db)


def _frames(db: MotionDB, clips: np.ndarray) -> np.ndarray:
    return np.concatenate([np.arange(db.clip_start[c], db.clip_stop[c]) for c in clips])


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(R.quat_angle(R.quat_from_expmap(a), R.quat_from_expmap(b)))


def _keyed_postures() -> np.ndarray:
    """``(n, 25, 3)`` the procedural lexicon's frames away from the neutral ends."""
    keyed = np.concatenate([k.expmap for k in Lexicon(None).gestures]).astype(np.float64)
    return keyed[np.abs(keyed).max(axis=(1, 2)) > 0.05]


def _gesture_basis(db: MotionDB, exclude: np.ndarray | None = None) -> PCAModel:
    """The upper-body PCA the way ``dbbuild`` fits it, optionally without some clips."""
    kind = np.asarray(db.clip_kind).copy()
    if exclude is not None:
        kind[exclude] = int(ClipKind.OTHER)
    lengths = np.asarray(db.clip_stop - db.clip_start)
    w = upper_pca_weights(kind, db.clip_sources, lengths)
    fitted = np.flatnonzero(w > 0)
    x = upper_body_vectors(np.asarray(db.expmap[_frames(db, fitted)], np.float64))
    return fit_pca(x, weights=np.repeat(w[fitted], lengths[fitted]))


def _standing_basis(db: MotionDB, exclude: np.ndarray | None = None) -> PCAModel:
    """The former basis: every standing frame, equally weighted."""
    use = np.isin(db.clip_kind, [int(k) for k in STANDING_KINDS])
    if exclude is not None:
        use &= ~exclude
    return fit_pca(upper_body_vectors(np.asarray(db.expmap[_frames(db, np.flatnonzero(use))],
                                                 np.float64)))  # fmt: skip


def _energy(x: np.ndarray, model: PCAModel) -> tuple[float, float]:
    """Median share of the energy above PC 20 and median residual norm there (degrees)."""
    c = pc_coefficients(upper_body_vectors(x), model)
    return (float(np.median(pc_energy_above(c, 20))),
            float(np.degrees(np.median(pc_residual_above(c, 20)))))  # fmt: skip


def _bandai_styles(db: MotionDB) -> tuple[np.ndarray, list[str]]:
    bandai = np.array([s.startswith("bandai-namco/") for s in db.clip_sources])
    styles = sorted({db.clip_styles[c] for c in np.flatnonzero(bandai)} - {""})
    assert len(styles) >= 10
    return bandai, styles


def test_the_filter_basis_is_fitted_on_gestures_balanced_per_family(real: MotionDB) -> None:
    assert real.meta["pca_upper_fitted_on"] == ["GESTURE"]
    assert real.meta["pca_upper_families"] == ["accad-female1", "bandai-namco"]
    fit = _gesture_basis(real)
    np.testing.assert_allclose(real.pca_upper.mean, fit.mean, atol=1e-6)
    np.testing.assert_allclose(real.pca_upper.explained_variance, fit.explained_variance,
                               rtol=1e-3, atol=1e-9)  # fmt: skip
    k = int(np.sum(fit.explained_variance_ratio > 1e-6))  # the rest: variance ~0, any basis
    assert k >= 30
    np.testing.assert_allclose(real.pca_upper.components[:k], fit.components[:k], atol=1e-4)


def test_figures_4_and_5_energy_above_pc20(real: MotionDB) -> None:
    """Figure 4 (a posture from the database the PCA was fitted on: little above PC 20)
    against Figure 5 (postures keyed for a few joints: far more), as the share of the PC
    energy (about the mean) and as the residual norm above PC 20; also on Bandai styles
    held out of the fit, and against the former all-standing-frames basis."""
    g = real.clips_of_kind(ClipKind.GESTURE)
    gest = np.asarray(real.expmap[_frames(real, g)], np.float64)
    zero = gest.copy()
    zero[:, joint_mask(TRUNK)] = 0.0
    idle = np.flatnonzero(np.isin(real.clip_kind, [int(k) for k in STANDING_KINDS])
                          & (real.clip_kind != int(ClipKind.GESTURE)))  # fmt: skip
    rows = {"standing idle frames": np.asarray(real.expmap[_frames(real, idle)], np.float64),
            "real gesture frames": gest, "procedural keyed postures": _keyed_postures(),
            "real gestures, trunk at neutral": zero}  # fmt: skip
    table = {}
    for basis, model in (("gesture", real.pca_upper), ("standing", _standing_basis(real))):
        for name, x in rows.items():
            table[basis, name] = _energy(x, model)
    # held out: each Bandai style left out of the fit, its gesture frames measured
    bandai, styles = _bandai_styles(real)
    held_real, held_keyed = [], []
    for style in styles:
        held = bandai & np.array([s == style for s in real.clip_styles])
        test = held & (real.clip_kind == int(ClipKind.GESTURE))
        model = _gesture_basis(real, exclude=held)
        held_real.append(_energy(np.asarray(real.expmap[_frames(real, np.flatnonzero(test))],
                                            np.float64), model))  # fmt: skip
        held_keyed.append(_energy(rows["procedural keyed postures"], model))
    table["gesture, style held out", "real gesture frames"] = tuple(np.mean(held_real, axis=0))
    table["gesture, style held out", "procedural keyed postures"] = tuple(
        np.mean(held_keyed, axis=0)
    )
    print("\nabove PC 20 of 48 (medians): share of the energy / residual norm")
    for (basis, name), (share, norm) in table.items():
        print(f"  {basis:24s} {name:32s} {100 * share:5.2f}%  {norm:5.1f} deg")

    def ratio(basis: str, what: str, i: int) -> float:
        return table[basis, what][i] / table[basis, "real gesture frames"][i]

    # the communicative basis: keyed postures far above real ones, in both measures
    assert ratio("gesture", "procedural keyed postures", 0) > 3.0
    assert ratio("gesture", "procedural keyed postures", 1) > 1.5
    assert ratio("gesture", "real gestures, trunk at neutral", 0) > 1.6
    assert ratio("gesture", "real gestures, trunk at neutral", 1) > 1.3
    # ... still clearly above real gestures the fit has never seen
    assert ratio("gesture, style held out", "procedural keyed postures", 0) > 1.5
    assert ratio("gesture, style held out", "procedural keyed postures", 1) > 1.2
    # ... much clearer than with the all-standing basis (idle-dominated)
    assert ratio("gesture", "procedural keyed postures", 0) > 2 * ratio(
        "standing", "procedural keyed postures", 0
    )


def test_after_the_filter_the_spine_and_shoulders_move(real: MotionDB) -> None:
    trunk = joint_mask(TRUNK)
    for spec in (FilterSpec(), FilterSpec(mode="map")):
        mat = spec.matrix(real.pca_upper)
        rest = apply_matrix(np.zeros((1, 25, 3)), real.pca_upper, mat)
        off = _angle_deg(rest[:, trunk], np.zeros((1, int(trunk.sum()), 3))).max()
        print(f"\n{spec.mode}: the neutral posture's trunk moves {off:.1f} deg")
        if spec.mode == "scale":  # the neutral posture moves a little (no gesture frame)
            assert off < 4.0
        for g in Lexicon(None).gestures:
            x = g.expmap.astype(np.float64)
            y = apply_matrix(x, real.pca_upper, spec.matrix(real.pca_upper,
                                                            dependent_mask(x)))  # fmt: skip
            moved = _angle_deg(y[:, trunk], np.broadcast_to(rest[:, trunk], y[:, trunk].shape))
            assert moved.max() > 1.5, (spec.mode, g.lexeme)  # degrees, over the gesture
            if g.mode != "HEAD":  # an arm gesture moves the spine and the clavicles
                assert moved[:, :5].max() > 1.0 and moved[:, 7:].max() > 1.0, g.lexeme
            if spec.mode == "map":  # every joint the gesture keys stays as keyed
                held = ~dependent_mask(x)
                np.testing.assert_allclose(y[:, held], x[:, held], atol=1e-9)


def test_dependent_joints_recovered_on_held_out_styles(real: MotionDB) -> None:
    """Leave one Bandai style out of the PCA, put the spine, neck and clavicles of its
    gesture frames at neutral, estimate them: the paper's filter brings them closer to
    the truth and moves the arms a little; the MAP projection does clearly better still
    with the arms exactly as asked."""
    db = real
    bandai, styles = _bandai_styles(db)
    trunk = joint_mask(TRUNK)
    arms = joint_mask("l_shoulder l_elbow l_radiocarpal r_shoulder r_elbow r_radiocarpal")
    e = np.asarray(db.expmap, np.float64)
    err: dict[str, list[float]] = {}
    arm: dict[str, list[float]] = {}
    for style in styles:
        held = bandai & np.array([s == style for s in db.clip_styles])
        truth = e[_frames(db, np.flatnonzero(held & (db.clip_kind == int(ClipKind.GESTURE))))]
        x = truth.copy()
        x[:, trunk] = 0.0
        gesture = _gesture_basis(db, exclude=held)
        standing = _standing_basis(db, exclude=held)
        out = {"neutral": x,
               "scale, standing basis": filter_pose(x, standing, FilterSpec().scales(standing)),
               "scale": filter_pose(x, gesture, FilterSpec().scales(gesture)),
               "map, standing basis": map_pose(x, standing),
               "map": map_pose(x, gesture)}  # fmt: skip
        for name, y in out.items():
            err.setdefault(name, []).append(float(_angle_deg(y[:, trunk], truth[:, trunk]).mean()))
            arm.setdefault(name, []).append(float(_angle_deg(y[:, arms], truth[:, arms]).mean()))
    base = np.array(err["neutral"])
    print(f"\nleave-one-style-out over {len(styles)} Bandai styles: spine/neck/clavicle error")
    for name, v in err.items():
        f = float(np.mean(v))
        print(f"  {name:22s} {f:5.2f} deg ({100 * (1 - f / base.mean()):4.1f}% below neutral, "
              f"{int(np.sum(np.array(v) < base))}/{len(styles)} styles better), keyed arm "
              f"joints moved {np.mean(arm[name]):.2f} deg")  # fmt: skip
    b, s, m = (float(np.mean(err[k])) for k in ("neutral", "scale", "map"))
    assert s < 0.9 * b and m < 0.8 * b  # both recover, the projection clearly more
    assert m < 0.92 * s
    assert np.sum(np.array(err["map"]) < base) >= 0.8 * len(styles)
    assert np.sum(np.array(err["scale"]) < base) >= 0.8 * len(styles)
    assert np.mean(arm["scale"]) < 5.0 and max(arm["map"]) < 1e-6


def test_posecast_naturalize(tmp_path: Path, mocap_db: Path) -> None:
    from posecast.cli import main
    from posecast.engine.core.skeleton import CANONICAL, REST_ROOT_HEIGHT
    from posecast.engine.gesture.procedural import procedural_gestures
    from posecast.formats.bvh import read_bvh, write_bvh
    from posecast.formats.retarget import retarget

    g = next(k for k in procedural_gestures() if k.lexeme == "point")
    q = R.quat_from_expmap(g.expmap.astype(np.float64))
    root = np.tile([0.0, REST_ROOT_HEIGHT, 0.0], (q.shape[0], 1))
    src = tmp_path / "keyed.bvh"
    write_bvh(src, list(CANONICAL.names), CANONICAL.parents, CANONICAL.offsets,
              CANONICAL.end_offsets, 30.0, root, q)  # fmt: skip
    out = tmp_path / "out.bvh"
    rc = main(["naturalize", str(src), "-o", str(out), "--database", str(mocap_db),
               "--mode", "scale", "--keep", "r_shoulder,r_elbow"])  # fmt: skip
    assert rc == 0
    # the root is the retargeted input's (retarget puts the feet on the floor), unfiltered
    m = read_bvh(out)
    np.testing.assert_allclose(m.root_positions, retarget(read_bvh(src)).root_pos, atol=1e-5)
    qb = m.rotations[:, [m.names.index(n) for n in CANONICAL.names]]  # canonical order
    dq = np.degrees(R.quat_angle(qb, q))
    keep = joint_mask("r_shoulder r_elbow")
    assert dq[:, keep].max() < 0.1 and dq[:, LOWER_MASK].max() < 0.1  # kept, and the legs
    trunk = joint_mask(TRUNK)
    assert dq[:, trunk].max() > 1.0  # the spine and clavicles now move
    # --mode map: only the spine, neck and clavicles are estimated, the rest is as keyed
    rc = main(["naturalize", str(src), "-o", str(out), "--database", str(mocap_db),
               "--mode", "map"])  # fmt: skip
    assert rc == 0
    m = read_bvh(out)
    dq = np.degrees(R.quat_angle(m.rotations[:, [m.names.index(n) for n in CANONICAL.names]], q))
    assert dq[:, ~trunk].max() < 1e-3  # arms, head and legs exactly as keyed
    moving = dq[:, trunk] - dq[:1, trunk]  # the estimate follows the arm over the gesture
    assert np.abs(moving).max() > 1.0
    rc = main(["naturalize", str(src), "-o", str(out), "--database", str(mocap_db),
               "--mode", "map", "--free", "vl5 vl1", "--noise", "1e-3"])  # fmt: skip
    assert rc == 0
    m = read_bvh(out)
    dq = np.degrees(R.quat_angle(m.rotations[:, [m.names.index(n) for n in CANONICAL.names]], q))
    free = joint_mask("vl5 vl1")
    assert dq[:, ~free].max() < 1e-3 and dq[:, free].max() > 0.1
    assert main(["naturalize", str(src), "-o", str(out), "--keep", "elbow"]) == 2
    assert main(["naturalize", str(tmp_path / "none.bvh"), "-o", str(out)]) == 2
    assert main(["naturalize", str(src), "-o", str(out), "--free", "vl5",
                 "--mode", "scale"]) == 2  # fmt: skip
    assert main(["naturalize", str(src), "-o", str(out), "--mode", "map",
                 "--free", "l_knee"]) == 2  # fmt: skip
    assert main(["naturalize", str(src), "-o", str(out), "--mode", "map",
                 "--noise", "0"]) == 2  # fmt: skip

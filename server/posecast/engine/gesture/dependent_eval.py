"""The held-out protocol for dependent-joint estimators (``posecast evaluate naturalize``).

Each *fold* holds out one lexeme (every GESTURE clip of ``guide``, ...) or one style
(every gesture performed ``sad``): the estimator is fitted on the database without any
clip that comes from a held-out recording (so a held-out gesture's standing start, kept
as a REST clip, is held out too), then tested on the held-out gestures: their spine,
neck and clavicles (``DEPENDENT_JOINTS``) are put at the neutral posture, as an animator
keys a gesture on the arms and head only, and estimated again from the arms and the
head. Reported per fold and per dependent joint: the mean angle (degrees) between the
estimate and the recorded rotation, for every candidate and for the *neutral* baseline
(the joints left at neutral), and how far each candidate moves the keyed joints. With
``evaluate(..., at_rest=True)`` (``--at-rest``, the realizer's case) the held-out frames
are first expressed relative to their family's rest posture, so that they stand at our
neutral as a gesture keyed on our skeleton does, and no family or style is given.

Candidates (``CANDIDATES``):

* ``neutral``: the baseline, nothing estimated;
* ``regress``: ``dependent.DependentModel`` (geometric features, rest postures taken
  out, per-joint ridge chosen by leave-one-lexeme-out inside the training gestures; the
  default of ``naturalize`` and of the realizer); a test frame of a session (family and
  style) the fit has REST clips of, from other recordings, is estimated relative to that
  session's rest posture with the session weights, else of a family the model knows
  relative to the family's, else relative to the canonical neutral posture;
* ``regress-family``: the same with family rest postures only (no sessions);
* ``regress-canonical``: the same model applied as to motion of an unknown rig (the
  rest posture the canonical neutral one: ``naturalize`` without ``--family``, the
  realizer's keyed gestures);
* ``regress-raw``: the same without the family rest postures (absolute postures);
* ``regress-fixed``: family rest postures and one ridge strength (``DEFAULT_RIDGE``) for
  every joint: the model before the sessions and the per-joint ridge;
* ``scale``: the paper's PC-scaling filter (section 4) on an upper-body PCA fitted the
  way the database fits it (gesture frames, families weighted equally), start 20 of 48;
  it moves the keyed joints too;
* ``map``: the Gaussian conditional mean of the dependent joints given the keyed ones
  under the same PCA (``pcafilter.map_pose``);
* ``ridge-exp``: ridge regression (with intercept) from the keyed joints' exp maps to
  the dependent ones' exp maps; ``ridge-exp-vel``: with the keyed joints' exp-map
  velocities (per clip, rad/s) as further inputs;
* ``knn``: the mean of the dependent joints of the 20 training frames whose features
  (``dependent.features``) are nearest.

Pure numpy on a ``MotionDB``; deterministic.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core import rotations as R
from posecast.engine.core.skeleton import CANONICAL, NUM_JOINTS
from posecast.engine.database.build import upper_pca_weights
from posecast.engine.database.motiondb import ClipKind, MotionDB
from posecast.engine.database.pca import fit_pca, upper_body_vectors
from posecast.engine.gesture.dependent import (
    DEFAULT_RIDGE,
    DEPENDENT_JOINTS,
    KEYED_JOINTS,
    family_of,
    features,
    fit_dependent_model,
    mirror_expmap,
    rest_posture,
)
from posecast.engine.gesture.pcafilter import FilterSpec, filter_pose, joint_mask, map_pose

__all__ = ["CANDIDATES", "DEFAULT_CANDIDATES", "Fold", "FoldResult", "evaluate", "folds",
           "summary"]  # fmt: skip

_DEP = np.array([CANONICAL.index[n] for n in DEPENDENT_JOINTS], dtype=np.int64)
_KEY = np.array([CANONICAL.index[n] for n in KEYED_JOINTS], dtype=np.int64)
_DEP_MASK = joint_mask(DEPENDENT_JOINTS)
#: Neighbours of the ``knn`` candidate.
KNN_K = 20
#: Ridge strength of the ``ridge-exp`` candidates (relative to the mean input variance).
EXP_RIDGE = 1e-2


@dataclass(frozen=True)
class Fold:
    """One held-out set.

    Attributes:
        by: ``"lexeme"`` or ``"style"``.
        name: the held-out lexeme or style.
        test: ``(T,)`` int64 GESTURE clips tested.
        exclude: ``(C,)`` bool, clips left out of the fit (every clip of a held-out source).
    """

    by: str
    name: str
    test: NDArray[np.int64]
    exclude: NDArray[np.bool_]


@dataclass
class FoldResult:
    """Errors of one fold.

    Attributes:
        fold: the fold.
        frames: test frames.
        errors: candidate -> ``(9,)`` mean angle error per dependent joint, degrees.
        keyed_moved: candidate -> ``(mean, max)`` angle the keyed joints moved, degrees.
    """

    fold: Fold
    frames: int
    errors: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    keyed_moved: dict[str, tuple[float, float]] = field(default_factory=dict)

    def error(self, candidate: str) -> float:
        """Mean over the dependent joints, degrees."""
        return float(np.mean(self.errors[candidate]))

    def gain(self, candidate: str) -> float:
        """``1 - error / neutral error``: the share of the baseline's error removed."""
        base = self.error("neutral")
        return 1.0 - self.error(candidate) / base if base > 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "by": self.fold.by, "held_out": self.fold.name, "frames": self.frames,
            "clips": int(self.fold.test.size),
            "candidates": {
                c: {"error_deg": round(self.error(c), 4), "gain": round(self.gain(c), 4),
                    "per_joint_deg": {n: round(float(v), 4)
                                      for n, v in zip(DEPENDENT_JOINTS, e, strict=True)},
                    "keyed_moved_mean_deg": round(self.keyed_moved[c][0], 4),
                    "keyed_moved_max_deg": round(self.keyed_moved[c][1], 4)}
                for c, e in self.errors.items()
            },
        }  # fmt: skip


def folds(db: MotionDB, by: Sequence[str] = ("lexeme", "style"),
          min_clips: int = 1) -> list[Fold]:  # fmt: skip
    """Leave-one-out folds over the GESTURE clips' lexemes and/or styles (labels "" skipped).

    A label needs ``min_clips`` gesture clips to make a fold.
    """
    kind = np.asarray(db.clip_kind)
    gest = kind == int(ClipKind.GESTURE)
    sources = np.array(db.clip_sources, dtype=object)
    out = []
    for b in by:
        if b not in ("lexeme", "style"):
            raise ValueError(f"folds are by lexeme or style, got {b!r}")
        labels = np.array(db.clip_lexemes if b == "lexeme" else db.clip_styles, dtype=object)
        for name in sorted({str(v) for v in labels[gest]} - {""}):
            test = np.flatnonzero(gest & (labels == name))
            if test.size < min_clips:
                continue
            held = set(sources[test])
            exclude = np.array([s in held for s in sources], dtype=bool)
            out.append(Fold(b, name, test.astype(np.int64), exclude))
    return out


def _frames(db: MotionDB, clips: NDArray[np.int64]) -> NDArray[np.int64]:
    return np.concatenate([np.arange(db.clip_start[c], db.clip_stop[c]) for c in clips])


def _principal(q: NDArray[np.float64]) -> NDArray[np.float64]:
    u = R.quat_normalize(q)
    return np.asarray(R.expmap_from_quat(np.where(u[..., :1] < 0, -u, u)), dtype=np.float64)


@dataclass
class _Data:
    """What a candidate sees of one fold."""

    db: MotionDB  # the database the candidate is fitted on
    exclude: NDArray[np.bool_]  # clips of ``db`` held out of the fit
    train: NDArray[np.int64]  # training GESTURE frames of ``db``
    keyed: NDArray[np.float64]  # (T, 25, 3) test input, dependent joints at neutral
    families: list[str]  # family of each test frame
    styles: list[str]  # style of each test frame
    velocity: NDArray[np.float64]  # (T, 25, 3) exp-map velocity of the test input, rad/s


Candidate = Callable[[_Data], NDArray[np.float64]]


def _regress(normalize: bool, use_family: bool = True, use_session: bool = True,
             ridge: float | None = None) -> Candidate:  # fmt: skip
    def run(d: _Data) -> NDArray[np.float64]:
        model = fit_dependent_model(d.db, exclude=d.exclude, normalize_families=normalize,
                                    sessions=use_session, ridge=ridge)  # fmt: skip
        out = d.keyed.copy()
        pairs = list(zip(d.families, d.styles, strict=True))
        for f, s in sorted(set(pairs)):
            sel = np.array([p == (f, s) for p in pairs])
            family = f if use_family and f in model.rests else None
            style = s if family is not None and model.has_session(f, s) else None
            out[sel] = model.apply(d.keyed[sel], family=family, style=style)
        return out

    return run


def _pca(d: _Data) -> Any:
    kind = np.asarray(d.db.clip_kind).copy()
    kind[d.exclude] = int(ClipKind.OTHER)
    lengths = np.asarray(d.db.clip_stop - d.db.clip_start)
    w = upper_pca_weights(kind, d.db.clip_sources, lengths)
    fitted = np.flatnonzero(w > 0)
    x = upper_body_vectors(np.asarray(d.db.expmap[_frames(d.db, fitted)], np.float64))
    return fit_pca(x, weights=np.repeat(w[fitted], lengths[fitted]))


def _scale(d: _Data) -> NDArray[np.float64]:
    model = _pca(d)
    return filter_pose(d.keyed, model, FilterSpec(mode="scale").scales(model))


def _map(d: _Data) -> NDArray[np.float64]:
    return map_pose(d.keyed, _pca(d), _DEP_MASK)


def _velocity(db: MotionDB, frames: NDArray[np.int64], e: NDArray[np.float64]
              ) -> NDArray[np.float64]:  # fmt: skip
    """Exp-map velocity (rad/s) of frames ``frames`` (whole clips, in order) from ``e``."""
    clip = np.searchsorted(np.asarray(db.clip_stop), frames, side="right")
    v = np.zeros_like(e)
    for c in np.unique(clip):
        sel = np.flatnonzero(clip == c)
        if sel.size > 1:
            v[sel] = np.gradient(e[sel], axis=0) * db.fps
    return v


def _ridge_exp(with_velocity: bool) -> Candidate:
    def inputs(e: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray[np.float64]:
        x = [e[:, _KEY].reshape(len(e), -1)]
        if with_velocity:
            x.append(v[:, _KEY].reshape(len(e), -1))
        return np.concatenate(x, axis=1)

    def run(d: _Data) -> NDArray[np.float64]:
        e = _principal(np.asarray(d.db.rotations[d.train], np.float64))
        v = _velocity(d.db, d.train, e) if with_velocity else e
        x, y = inputs(e, v), e[:, _DEP].reshape(len(e), -1)
        mx, my = x.mean(axis=0), y.mean(axis=0)
        xc = x - mx
        a = xc.T @ xc / len(x)
        a += EXP_RIDGE * np.trace(a) / a.shape[0] * np.eye(a.shape[0])
        w = np.linalg.solve(a, xc.T @ (y - my) / len(x))
        out = d.keyed.copy()
        pred = my + (inputs(d.keyed, d.velocity) - mx) @ w
        out[:, _DEP] = pred.reshape(len(out), -1, 3)
        return out

    return run


def _knn(d: _Data) -> NDArray[np.float64]:
    e = _principal(np.asarray(d.db.rotations[d.train], np.float64))
    e = np.concatenate([e, mirror_expmap(e)])
    x, y = features(e), e[:, _DEP]
    xt = features(d.keyed)
    out = d.keyed.copy()
    n2 = np.sum(x * x, axis=1)
    k = min(KNN_K, len(x))
    for s in range(0, len(xt), 1024):
        dist = n2[None] - 2.0 * xt[s : s + 1024] @ x.T
        nn = np.argpartition(dist, k - 1, axis=1)[:, :k]
        out[s : s + 1024, _DEP] = y[nn].mean(axis=1)
    return out


CANDIDATES: dict[str, Candidate] = {
    "neutral": lambda d: d.keyed.copy(),
    "regress": _regress(True),
    "regress-family": _regress(True, use_session=False),
    "regress-canonical": _regress(True, use_family=False),
    "regress-raw": _regress(False),
    "regress-fixed": _regress(True, use_session=False, ridge=DEFAULT_RIDGE),
    "scale": _scale,
    "map": _map,
    "ridge-exp": _ridge_exp(False),
    "ridge-exp-vel": _ridge_exp(True),
    "knn": _knn,
}
#: What ``posecast evaluate naturalize`` runs without ``--candidates``: the modes of
#: ``naturalize`` and the baseline.
DEFAULT_CANDIDATES = ("neutral", "regress", "scale", "map")


def _relative_to_rests(db: MotionDB, exclude: NDArray[np.bool_], q: NDArray[np.float64],
                       families: list[str]) -> NDArray[np.float64]:  # fmt: skip
    """``q (T, 25, 4)`` relative to the rest posture of each frame's family in ``db``'s
    clips that ``exclude`` leaves in (frames of a family without REST clips unchanged)."""
    kind = np.asarray(db.clip_kind)
    fam = np.array([family_of(s) for s in db.clip_sources], dtype=object)
    fams = np.array(families, dtype=object)
    out = q.copy()
    for f in sorted(set(families)):
        cl = np.flatnonzero(~exclude & (fam == f) & (kind == int(ClipKind.REST)))
        if cl.size:
            sel = fams == f
            out[sel] = R.quat_mul(R.quat_conj(rest_posture(db, cl)), q[sel])
    return out


def _angle_deg(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.asarray(np.degrees(R.quat_angle(R.quat_from_expmap(a), R.quat_from_expmap(b))))


def evaluate(
    db: MotionDB,
    fold_list: Sequence[Fold],
    candidates: Sequence[str] = DEFAULT_CANDIDATES,
    progress: Callable[[str], None] | None = None,
    fit_db: MotionDB | None = None,
    at_rest: bool = False,
) -> list[FoldResult]:
    """Run ``candidates`` on every fold (module docstring); ``neutral`` is always included.

    ``fit_db``: fit every candidate on this whole database instead (the folds' gestures
    then only select what is tested, and ``exclude`` is not used): a database tested on
    another capture.

    ``at_rest``: the realizer's case. Every held-out frame is first expressed relative to
    its family's rest posture (``rest^-1 q`` per joint, the rest from the fit's REST clips;
    a family without any is taken as it is), so that standing at rest is the canonical
    neutral posture, as for a gesture keyed on our skeleton; the candidates are then given
    no family or style (``regress`` estimates as the realizer does) and the truth and the
    *neutral* baseline are those relative frames.

    Raises:
        ValueError: an unknown candidate.
    """
    unknown = [c for c in candidates if c not in CANDIDATES]
    if unknown:
        raise ValueError(f"unknown candidates {unknown}; known: {', '.join(CANDIDATES)}")
    names = ["neutral", *(c for c in candidates if c != "neutral")]
    fdb = db if fit_db is None else fit_db
    fkind = np.asarray(fdb.clip_kind)
    results = []
    for fold in fold_list:
        if progress is not None:
            progress(f"{fold.by} {fold.name}")
        tf = _frames(db, fold.test)
        exclude = fold.exclude if fit_db is None else np.zeros(fdb.num_clips, dtype=bool)
        fams = [family_of(db.clip_sources[c]) for c in fold.test
                for _ in range(db.clip_length(int(c)))]  # fmt: skip
        stys = [db.clip_styles[c] for c in fold.test for _ in range(db.clip_length(int(c)))]
        q = np.asarray(R.quat_normalize(np.asarray(db.rotations[tf], np.float64)), np.float64)
        if at_rest:
            q = _relative_to_rests(fdb, exclude, q, fams)
            fams, stys = [""] * len(fams), [""] * len(stys)
        truth = _principal(q)
        keyed = truth.copy()
        keyed[:, _DEP] = 0.0
        train_clips = np.flatnonzero(~exclude & (fkind == int(ClipKind.GESTURE)))
        train = _frames(fdb, train_clips) if train_clips.size else np.zeros(0, np.int64)
        vel = _velocity(db, tf, keyed) if "ridge-exp-vel" in names else keyed
        data = _Data(fdb, exclude, train, keyed, fams, stys, vel)
        res = FoldResult(fold, int(tf.size))
        for c in names:
            if c != "neutral" and train.size == 0:
                continue  # nothing to fit on
            out = CANDIDATES[c](data)
            assert out.shape == (tf.size, NUM_JOINTS, 3)
            res.errors[c] = _angle_deg(out[:, _DEP], truth[:, _DEP]).mean(axis=0)
            moved = _angle_deg(out[:, _KEY], keyed[:, _KEY])
            res.keyed_moved[c] = (float(moved.mean()), float(moved.max()))
        results.append(res)
    return results


def summary(results: Sequence[FoldResult]) -> dict[str, dict[str, Any]]:
    """Per candidate and per kind of fold: the smallest and the mean gain over the folds,
    how many folds reach 20%, and the keyed joints' largest move (degrees)."""
    out: dict[str, dict[str, Any]] = {}
    cands = list(results[0].errors) if results else []
    for c in cands:
        row: dict[str, Any] = {}
        for by in sorted({r.fold.by for r in results}):
            rs = [r for r in results if r.fold.by == by and c in r.errors]
            g = [r.gain(c) for r in rs]
            row[by] = {"folds": len(rs), "min_gain": round(min(g), 4),
                       "mean_gain": round(float(np.mean(g)), 4),
                       "folds_20pct": int(sum(v >= 0.2 for v in g))}  # fmt: skip
        row["keyed_moved_max_deg"] = round(max(r.keyed_moved[c][1] for r in results
                                               if c in r.keyed_moved), 4)  # fmt: skip
        out[c] = row
    return out

"""Dependent joints from keyed ones: the spine, neck and clavicles a person's arms and head imply.

An animator keys a gesture on the arms and the head; the spine (``vl5 .. vt1``), the neck
(``vc4``, ``vc2``) and the clavicles stay at the neutral posture. This module estimates
those nine *dependent* joints (``DEPENDENT_JOINTS``) from the seven *keyed* ones
(``KEYED_JOINTS``: shoulders, elbows, wrists, skullbase) with a model fitted on the
database's real gestures, and leaves every keyed joint exactly as given.

The model (``DependentModel``, fitted by ``fit_dependent_model``):

* **Features** (``features``, 30 per frame) are geometry, not angles: with the trunk at
  neutral, the directions of each upper arm, forearm and hand (the canonical bone
  direction ``(0, -1, 0)`` turned by the keyed chain, 9 per side), three products of the
  hand's position below the shoulder (``p_x p_y``, ``p_y^2``, ``p_z p_y``, ``p``
  = upper arm + forearm with the canonical bone lengths; 3 per side) and the head's up
  and forward directions (6). Directions are bounded and free of the twist about the
  bone, which exp maps of the same joints are not: the shoulders' local rotations carry
  35 degrees of twist in Bandai's data, and a linear model on exp maps extrapolates
  badly to raised arms (measured below).
* **Rig offsets are taken out.** Each skeleton family (the first component of a clip's
  source, e.g. ``bandai-namco``) stands in its own way on the canonical skeleton:
  ACCAD's retargeted clavicles sit ~30 degrees down and forward of ours in every frame,
  its arms compensate. Every training frame is expressed relative to its family's *rest
  posture* (the mean of the family's REST clips, per joint, ``rest^-1 q``), so the model
  learns how the trunk moves with the arms, not how one rig differs from another. The
  model keeps those rest postures (``rests``); ``predict(..., family=f)`` applies one
  (input keyed joints taken relative to it, the estimate composed with it), without a
  family the rest is the canonical neutral posture (keyed gestures, the realizer).
* **Sessions.** Within a family the standing posture differs from one capture session
  to the next by 5-15 degrees (Bandai's ``normal`` recordings stand with the pelvis
  ~1 degree from our neutral, its other styles ~6; one recording's right clavicle sits
  13 degrees from the family's mean): more than the motion the arms imply. A *session*
  is a family and a style (``session_key``); a second set of weights
  (``session_weights``) is fitted on frames relative to their session's rest posture
  (its REST clips; the family's where it has none), and ``predict(..., family=f,
  style=s)`` uses it for input from a session the database has recorded.
* **Ridge regression**, no intercept, on every GESTURE frame and its left/right mirror
  (so the model treats both sides alike and a left-handed gesture is covered by
  right-handed data): ``y = phi(x) W`` with ``y`` the 27 exp-map components of the
  dependent joints. Joint ``j``'s ridge term is ``ridge[j] * trace(A) / 30`` on
  ``A = Phi^T Phi / n``, its strength chosen from ``RIDGE_GRID`` by leave-one-lexeme-out
  *within the training gestures* (``choose_ridge``): the spine (vl5 .. vt1) ends up
  strongly regularised (0.1-3: the arms say little about it), the neck and clavicles
  weakly (1e-4 .. 3e-2). A family's rest maps to its rest (the neutral posture maps to
  about neutral: the realizer's keyed gestures do not start bent).

Everything is deterministic (no random numbers; the same database gives the same model).
Fitting on ``../shared/mocap``'s 11,000 gesture frames (and the rest postures of its
44,000 REST frames), both weight sets with their ridge choice, takes ~1.4 s (~0.7 s
without the session weights: ``dependent_model``, the realizer's; 0.5 s before the
per-joint ridge); a frame
costs a few quaternion products and a ``(30, 27)`` matrix product, batched over any
leading axes (the per-joint ridge changes the weights, not the cost). The realizer fits
the model when it is created (``dependent_model`` caches one per database object).

Measured (``posecast evaluate naturalize``, ``dependent_eval``, BENCHMARKS.md): leave one
lexeme or one style of the Bandai and ACCAD gestures of ``../shared/mocap`` out of the fit
(its recordings' REST clips too), put its dependent joints at neutral and estimate them:
21-56% below the neutral error on every held-out lexeme (respond, one recording, 21%;
call 27%), 34-66% on every held-out style, keyed joints exact. Without the session rest
postures call and respond reach 18% and 7%; with one fixed ridge (the previous model) 10%
and 5%. Geometric features beat exp maps of the same joints (ridge on exp maps: -47% to
+39%, worse than neutral on raised arms); k nearest neighbours in the same feature space
stay near neutral.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from posecast.engine.core import rotations as R
from posecast.engine.core.skeleton import CANONICAL, MIRROR_INDEX, NUM_JOINTS
from posecast.engine.database.motiondb import ClipKind, MotionDB

__all__ = [
    "DEFAULT_RIDGE",
    "DEPENDENT_JOINTS",
    "KEYED_JOINTS",
    "NUM_FEATURES",
    "RIDGE_GRID",
    "DependentModel",
    "choose_ridge",
    "dependent_joint_mask",
    "dependent_model",
    "family_of",
    "features",
    "fit_dependent_model",
    "mirror_expmap",
    "rest_posture",
    "session_key",
]

#: Joints estimated: the spine, neck and shoulder girdle.
DEPENDENT_JOINTS = ("vl5", "vl1", "vt10", "vt6", "vt1", "vc4", "vc2",
                    "l_sternoclavicular", "r_sternoclavicular")  # fmt: skip
#: Joints the estimate is made from: the arms and the head, as an animator keys them.
KEYED_JOINTS = ("l_shoulder", "l_elbow", "l_radiocarpal", "r_shoulder", "r_elbow",
                "r_radiocarpal", "skullbase")  # fmt: skip
#: Ridge strength relative to the mean feature variance where none can be chosen (fewer
#: than two training lexemes): the best single strength on the leave-one-lexeme-out protocol.
DEFAULT_RIDGE = 1e-3
#: The ridge strengths ``choose_ridge`` tries for each dependent joint.
RIDGE_GRID = (1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0, 3.0)
NUM_FEATURES = 30

_J = CANONICAL.index
_DEP = np.array([_J[n] for n in DEPENDENT_JOINTS], dtype=np.int64)
_KEY = np.array([_J[n] for n in KEYED_JOINTS], dtype=np.int64)
_DOWN = np.array([0.0, -1.0, 0.0])
_UP = np.array([0.0, 1.0, 0.0])
_FWD = np.array([0.0, 0.0, 1.0])
_UPPER_ARM = float(np.linalg.norm(CANONICAL.offsets[_J["l_elbow"]]))
_FOREARM = float(np.linalg.norm(CANONICAL.offsets[_J["l_radiocarpal"]]))
_MIRROR_SIGN = np.array([1.0, -1.0, -1.0])


def mirror_expmap(expmap: ArrayLike) -> NDArray[np.float64]:
    """Left/right mirror of poses ``(..., 25, 3)`` (exp maps, radians), float64: joints
    swapped with their partners, ``(x, y, z) -> (x, -y, -z)`` (a reflection in x)."""
    e = np.asarray(expmap, dtype=np.float64)
    return np.asarray(e[..., MIRROR_INDEX, :] * _MIRROR_SIGN)


_F = NDArray[np.floating[Any]]


def _quat(expmap: ArrayLike) -> _F:
    e = np.asarray(expmap, dtype=np.float64)
    if e.ndim < 2 or e.shape[-2:] != (NUM_JOINTS, 3):
        raise ValueError(f"expmap must have shape (..., {NUM_JOINTS}, 3), got {e.shape}")
    return np.asarray(R.quat_from_expmap(e))


def _features_q(q: _F) -> NDArray[np.float64]:
    """``(..., 30)`` features of local quaternions ``q (..., 25, 4)`` (keyed joints only)."""
    out = []
    for s in "lr":
        a = q[..., _J[f"{s}_shoulder"], :]
        b = R.quat_mul(a, q[..., _J[f"{s}_elbow"], :])
        c = R.quat_mul(b, q[..., _J[f"{s}_radiocarpal"], :])
        ua, fa, ha = (R.quat_rotate(x, _DOWN) for x in (a, b, c))
        p = _UPPER_ARM * ua + _FOREARM * fa
        prods = np.stack([p[..., 0] * p[..., 1], p[..., 1] ** 2, p[..., 2] * p[..., 1]], -1)
        out += [ua, fa, ha, prods]
    h = q[..., _J["skullbase"], :]
    out += [R.quat_rotate(h, _UP), R.quat_rotate(h, _FWD)]
    return np.concatenate(out, axis=-1)


def features(expmap: ArrayLike) -> NDArray[np.float64]:
    """The model's features of poses ``(..., 25, 3)`` (exp maps, radians): ``(..., 30)``
    float64, from the keyed joints alone (module docstring)."""
    return _features_q(_quat(expmap))


def _quat_mean(q: _F) -> NDArray[np.float64]:
    """``(J, 4)`` mean of unit quaternions ``(n, J, 4)`` per joint: the principal
    eigenvector of ``sum q q^T`` (sign-free), w >= 0."""
    m = np.einsum("nji,njk->jik", q, q)
    _, vecs = np.linalg.eigh(m)
    mean = vecs[..., -1]
    return np.asarray(np.where(mean[:, :1] < 0, -mean, mean))


def family_of(source: str) -> str:
    """The skeleton family of a clip source: its first path component."""
    return source.replace("\\", "/").split("/", 1)[0]


def rest_posture(db: MotionDB, clips: NDArray[np.int64]) -> NDArray[np.float64]:
    """``(25, 4)`` float64 mean local rotations over the frames of ``clips``."""
    idx = np.concatenate([np.arange(db.clip_start[c], db.clip_stop[c]) for c in clips])
    q = R.quat_normalize(np.asarray(db.rotations[idx], dtype=np.float64))
    return _quat_mean(q)


def session_key(family: str, style: str) -> str:
    """The key of a capture session in ``DependentModel.session_rests``: ``family:style``."""
    return f"{family}:{style}"


@dataclass(frozen=True)
class DependentModel:
    """A fitted dependent-joint estimator (module docstring).

    Attributes:
        weights: ``(30, 27)`` float64, ``y = features @ weights`` with ``y`` the exp maps
            (radians) of ``DEPENDENT_JOINTS`` relative to the family rest posture (or to
            the canonical neutral one): used without a session.
        rests: family name -> ``(25, 4)`` float64 rest posture (local quaternions).
        ridge: ``(9,)`` float64 ridge strength of each dependent joint's columns of
            ``weights`` (relative to the mean feature variance).
        num_frames: training frames (before mirroring).
        families: the families of the training frames.
        session_weights: ``(30, 27)`` float64, the same fitted on frames relative to their
            session's rest posture; used with a session of ``session_rests``.
        session_rests: ``session_key(family, style)`` -> ``(25, 4)`` float64 rest posture.
        session_ridge: ``(9,)`` float64 ridge strengths of ``session_weights``.
    """

    weights: NDArray[np.float64]
    rests: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    ridge: NDArray[np.float64] = field(
        default_factory=lambda: np.full(len(DEPENDENT_JOINTS), DEFAULT_RIDGE)
    )
    num_frames: int = 0
    families: tuple[str, ...] = ()
    session_weights: NDArray[np.float64] | None = None
    session_rests: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    session_ridge: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        shape = (NUM_FEATURES, 3 * len(DEPENDENT_JOINTS))
        if self.weights.shape != shape:
            raise ValueError(f"weights must have shape ({NUM_FEATURES}, 27)")
        if self.session_weights is not None and self.session_weights.shape != shape:
            raise ValueError(f"session_weights must have shape ({NUM_FEATURES}, 27)")
        if self.session_rests and self.session_weights is None:
            raise ValueError("session_rests need session_weights")
        for a in (self.weights, self.session_weights, self.ridge, self.session_ridge,
                  *self.rests.values(), *self.session_rests.values()):  # fmt: skip
            if a is not None:
                a.setflags(write=False)

    def _rest(self, family: str | None, style: str | None
              ) -> tuple[NDArray[np.float64] | None, NDArray[np.float64]]:  # fmt: skip
        """The rest posture (None: canonical) and the weights for a family and style."""
        if family is None:
            if style is not None:
                raise ValueError("a style needs a family")
            return None, self.weights
        if family not in self.rests:
            raise ValueError(
                f"unknown family {family!r}; the model knows {', '.join(sorted(self.rests))}"
            )
        if style is None:
            return self.rests[family], self.weights
        key = session_key(family, style)
        if key not in self.session_rests:
            known = sorted(k.split(":", 1)[1] for k in self.session_rests
                           if k.split(":", 1)[0] == family)  # fmt: skip
            raise ValueError(f"unknown style {style!r} of family {family!r}; the model knows "
                             f"{', '.join(known) or 'none'}")  # fmt: skip
        assert self.session_weights is not None
        return self.session_rests[key], self.session_weights

    def has_session(self, family: str, style: str) -> bool:
        """Whether ``family`` and ``style`` name a session with a rest posture."""
        return session_key(family, style) in self.session_rests

    def predict(self, expmap: ArrayLike, family: str | None = None,
                style: str | None = None) -> NDArray[np.float64]:  # fmt: skip
        """Estimated dependent joints of poses ``(..., 25, 3)`` (exp maps, radians).

        Only the keyed joints of the input are read. ``family``: a key of ``rests`` (the
        input's keyed joints are relative to that rest, and so is the estimate), or None
        for the canonical neutral posture. ``style``: with a family, the capture session
        (``session_rests``) the input comes from: its rest posture and ``session_weights``
        instead. Returns ``(..., 9, 3)`` float64 exp maps of ``DEPENDENT_JOINTS``
        (principal: angles up to pi).
        """
        q = _quat(expmap)
        rest, weights = self._rest(family, style)
        if rest is not None:
            q = R.quat_mul(R.quat_conj(rest), q)
        y = (_features_q(q) @ weights).reshape(*q.shape[:-2], len(_DEP), 3)
        if rest is None:
            return np.asarray(y)
        out = R.quat_mul(rest[_DEP], R.quat_from_expmap(y))
        out = np.where(out[..., :1] < 0, -out, out)
        return np.asarray(R.expmap_from_quat(out))

    def neutral_prediction(self) -> NDArray[np.float64]:
        """``(9, 3)`` the estimate for the canonical neutral posture (identity keyed joints)."""
        return self.predict(np.zeros((NUM_JOINTS, 3)))

    def apply(
        self,
        expmap: ArrayLike,
        free: ArrayLike | None = None,
        family: str | None = None,
        style: str | None = None,
    ) -> NDArray[np.float64]:
        """Poses ``(..., 25, 3)`` with the ``free`` joints estimated, every other joint
        exactly as given (float64 copy).

        ``free``: ``(25,)`` bool, a subset of ``DEPENDENT_JOINTS`` (default all nine);
        ``family``, ``style``: as ``predict``.
        """
        e = np.array(expmap, dtype=np.float64)
        f = dependent_joint_mask() if free is None else np.asarray(free, dtype=bool)
        if f.shape != (NUM_JOINTS,):
            raise ValueError(f"free must have shape ({NUM_JOINTS},), got {f.shape}")
        extra = np.flatnonzero(f & ~dependent_joint_mask())
        if extra.size:
            raise ValueError(f"free joints must be dependent joints "
                             f"({', '.join(DEPENDENT_JOINTS)}), got "
                             f"{[CANONICAL.names[j] for j in extra]}")  # fmt: skip
        if not f.any():
            return e
        y = self.predict(e, family, style)
        sel = f[_DEP]
        e[..., _DEP[sel], :] = y[..., sel, :]
        return e


def dependent_joint_mask() -> NDArray[np.bool_]:
    """``(25,)`` bool mask of ``DEPENDENT_JOINTS``."""
    m = np.zeros(NUM_JOINTS, dtype=bool)
    m[_DEP] = True
    return m


def _design(q: _F) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Features ``(2n, 30)`` and targets ``(2n, 27)`` of local quaternions ``q (n, 25, 4)``
    (relative to their rest postures) and their mirrors (rows ``n ..``)."""
    e = np.asarray(R.expmap_from_quat(np.where(q[..., :1] < 0, -q, q)))
    e_m = mirror_expmap(e)
    x = np.concatenate([_features_q(q), features(e_m)])
    y = np.concatenate([e[:, _DEP].reshape(len(e), -1), e_m[:, _DEP].reshape(len(e), -1)])
    return np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)


def _solve(gram: NDArray[np.float64], xty: NDArray[np.float64], n: int,
           ridge: NDArray[np.float64]) -> NDArray[np.float64]:  # fmt: skip
    """``(30, 27)`` ridge weights from ``X^T X (30, 30)``, ``X^T Y (30, 27)`` of ``n`` rows,
    joint ``j``'s three columns with ridge ``ridge[j] * trace(A) / 30`` on ``A = X^T X / n``."""
    a = gram / n
    scale = np.trace(a) / NUM_FEATURES
    w = np.empty_like(xty)
    for lam in np.unique(ridge):
        cols = np.repeat(ridge == lam, 3)
        w[:, cols] = np.linalg.solve(a + lam * scale * np.eye(NUM_FEATURES), xty[:, cols] / n)
    return np.asarray(w, dtype=np.float64)


def _angle(a: _F, b: _F) -> NDArray[np.float64]:
    """Angles (radians) between rotations given as exp maps ``(..., 3)`` (broadcast)."""
    dot = np.abs(np.sum(R.quat_from_expmap(a) * R.quat_from_expmap(b), axis=-1))
    return np.asarray(2.0 * np.arccos(np.minimum(dot, 1.0)))


def choose_ridge(x: NDArray[np.float64], y: NDArray[np.float64], groups: NDArray[Any],
                 grid: tuple[float, ...] = RIDGE_GRID) -> NDArray[np.float64] | None:  # fmt: skip
    """Each dependent joint's ridge strength by leave-one-group-out on the training rows.

    ``x (m, 30)``, ``y (m, 27)``: the design (``_design``: rows ``m/2 ..`` the mirrors of
    rows ``.. m/2``); ``groups (m/2,)``: the label (lexeme) of each unmirrored row. For
    each group, the rows of every other group (and their mirrors) are fitted and the
    group's unmirrored rows predicted; the score of a strength and joint is the sum over
    groups of that joint's mean angle error divided by the group's mean angle from the
    rest posture over the nine joints (each group counts alike, whatever its size).
    Returns ``(9,)`` float64, the best of ``grid`` per joint, or None with fewer than two
    groups (nothing to hold out).

    The rows come relative to rest postures computed on all the training data, so a held-out
    group's own standing clips are in the rests of its inner fold (never anything outside the
    training data: ``fit_dependent_model``'s ``exclude`` removes a held-out set from both).
    """
    n = len(groups)
    labels = sorted(set(groups.tolist()))
    if len(labels) < 2:
        return None
    g2 = np.concatenate([groups, groups])
    gram_all, xty_all = x.T @ x, x.T @ y
    nj = len(DEPENDENT_JOINTS)
    score = np.zeros((len(grid), nj))
    for lab in labels:
        held = g2 == lab
        test = np.flatnonzero(held[:n])
        xh, yh = x[held], y[held]
        gram, xty, m = gram_all - xh.T @ xh, xty_all - xh.T @ yh, int(len(x) - held.sum())
        truth = y[test].reshape(-1, nj, 3)
        base = float(np.mean(np.linalg.norm(truth, axis=-1)))
        if base <= 0:
            continue
        w = np.stack([_solve(gram, xty, m, np.full(nj, lam)) for lam in grid])
        pred = np.matmul(x[test][None], w).reshape(len(grid), -1, nj, 3)
        score += _angle(pred, truth[None]).mean(axis=1) / base
    return np.asarray(np.asarray(grid)[np.argmin(score, axis=0)], dtype=np.float64)


def _relative(db: MotionDB, clips: NDArray[np.int64],
              rest_of: Callable[[int], NDArray[np.float64] | None]) -> _F:  # fmt: skip
    """``(n, 25, 4)`` local quaternions of ``clips``' frames, each relative to its rest."""
    qs = []
    for c in clips:
        q: _F = R.quat_normalize(np.asarray(db.rotations[db.clip_start[c] : db.clip_stop[c]],
                                            dtype=np.float64))  # fmt: skip
        rest = rest_of(int(c))
        if rest is not None:
            q = R.quat_mul(R.quat_conj(rest), q)
        qs.append(q)
    return np.asarray(np.concatenate(qs), dtype=np.float64)


def _fit_weights(x: NDArray[np.float64], y: NDArray[np.float64], groups: NDArray[Any],
                 ridge: float | None) -> tuple[NDArray[np.float64], NDArray[np.float64]]:  # fmt: skip  # noqa: E501
    """Weights ``(30, 27)`` and the ridge strengths ``(9,)`` they were solved with."""
    lam = None if ridge is not None else choose_ridge(x, y, groups)
    if lam is None:
        lam = np.full(len(DEPENDENT_JOINTS), DEFAULT_RIDGE if ridge is None else ridge)
    return _solve(x.T @ x, x.T @ y, len(x), lam), lam


def fit_dependent_model(
    db: MotionDB,
    *,
    exclude: ArrayLike | None = None,
    ridge: float | None = None,
    normalize_families: bool = True,
    sessions: bool = True,
) -> DependentModel:
    """Fit the estimator on ``db``'s GESTURE clips (module docstring).

    Args:
        db: the database.
        exclude: optional ``(C,)`` bool, clips to leave out of everything (the gestures
            and the rest postures): a held-out set.
        ridge: one ridge strength (relative to the mean feature variance, > 0) for every
            joint, or None (the default): each joint's strength chosen from
            ``RIDGE_GRID`` by leave-one-lexeme-out on the training gestures
            (``choose_ridge``; ``DEFAULT_RIDGE`` with fewer than two lexemes).
        normalize_families: express frames relative to their family's rest posture (the
            mean of its REST clips; families without REST clips are taken as they are).
        sessions: also fit ``session_weights`` on frames relative to their session's rest
            posture (the REST clips of the same family and style; the family's where the
            session has none), for input whose session is known.

    Returns:
        A ``DependentModel``; with no gesture frame at all, one whose weights are 0
        (every dependent joint stays at the rest posture).
    """
    if ridge is not None and not (np.isfinite(ridge) and ridge > 0):
        raise ValueError(f"ridge must be a finite number > 0, got {ridge!r}")
    kind = np.asarray(db.clip_kind)
    use = np.ones(db.num_clips, dtype=bool)
    if exclude is not None:
        ex = np.asarray(exclude, dtype=bool)
        if ex.shape != (db.num_clips,):
            raise ValueError(f"exclude must have shape ({db.num_clips},), got {ex.shape}")
        use &= ~ex
    fam = np.array([family_of(s) for s in db.clip_sources], dtype=object)
    ses = np.array([session_key(f, s) for f, s in zip(fam, db.clip_styles, strict=True)],
                   dtype=object)  # fmt: skip
    is_rest = kind == int(ClipKind.REST)
    rests: dict[str, NDArray[np.float64]] = {}
    session_rests: dict[str, NDArray[np.float64]] = {}
    if normalize_families:
        rest_clips = np.flatnonzero(use & is_rest)
        if rest_clips.size:
            lengths = np.asarray(db.clip_stop - db.clip_start)[rest_clips]
            idx = np.concatenate([np.arange(db.clip_start[c], db.clip_stop[c]) for c in rest_clips])
            q_rest = R.quat_normalize(np.asarray(db.rotations[idx], dtype=np.float64))
            levels = [(fam, rests), (ses, session_rests)] if sessions else [(fam, rests)]
            for keys, out in levels:
                frame_keys = np.repeat(keys[rest_clips], lengths)
                for k in sorted(set(frame_keys.tolist())):
                    out[str(k)] = _quat_mean(q_rest[frame_keys == k])
    gest = np.flatnonzero(use & (kind == int(ClipKind.GESTURE)))
    n_out = 3 * len(_DEP)
    if gest.size == 0:
        zero = np.zeros((NUM_FEATURES, n_out))
        lam0 = np.full(len(DEPENDENT_JOINTS), DEFAULT_RIDGE if ridge is None else ridge)
        return DependentModel(zero, rests, lam0, 0, (), zero.copy() if session_rests else None,
                              session_rests, lam0.copy() if session_rests else None)  # fmt: skip
    lengths = np.asarray(db.clip_stop - db.clip_start)[gest]
    groups = np.repeat(np.array(db.clip_lexemes, dtype=object)[gest], lengths)
    q = _relative(db, gest, lambda c: rests.get(str(fam[c])))
    x, y = _design(q)
    weights, lam = _fit_weights(x, y, groups, ridge)
    s_weights = s_lam = None
    if session_rests:
        q = _relative(db, gest, lambda c: session_rests.get(str(ses[c]), rests.get(str(fam[c]))))
        x, y = _design(q)
        s_weights, s_lam = _fit_weights(x, y, groups, ridge)
    families = tuple(sorted({str(f) for f in fam[gest]}))
    return DependentModel(weights, rests, lam, len(q), families, s_weights, session_rests,
                          s_lam)  # fmt: skip


_CACHE: dict[int, DependentModel] = {}


def dependent_model(db: MotionDB) -> DependentModel:
    """``fit_dependent_model(db, sessions=False)``, fitted once per database object (cached
    while it lives): the realizer's model (keyed gestures are on our skeleton, no session
    applies; without the session weights the fit takes a third of the time)."""
    key = id(db)
    model = _CACHE.get(key)
    if model is None:
        model = fit_dependent_model(db, sessions=False)
        _CACHE[key] = model
        weakref.finalize(db, _CACHE.pop, key, None)
    return model

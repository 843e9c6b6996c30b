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
* **Ridge regression**, no intercept, on every GESTURE frame and its left/right mirror
  (so the model treats both sides alike and a left-handed gesture is covered by
  right-handed data): ``y = phi(x) W`` with ``y`` the 27 exp-map components of the
  dependent joints. The ridge term is ``ridge * trace(A) / 30`` on ``A = Phi^T Phi / n``.
  A family's rest maps to its rest (the neutral posture maps to about neutral: the
  realizer's keyed gestures do not start bent).

Everything is deterministic (no random numbers; the same database gives the same model)
and cheap: fitting on ``../shared/mocap``'s 11,000 gesture frames (and the rest postures of
its 44,000 REST frames) takes ~0.3 s, a frame
costs a few quaternion products and a ``(30, 27)`` matrix product, batched over any
leading axes. The realizer fits the model when it is created (``dependent_model`` caches
one per database object).

Measured (``posecast evaluate naturalize``, ``dependent_eval``, BENCHMARKS.md): leave one
lexeme or one style of the Bandai and ACCAD gestures of ``../shared/mocap`` out of the fit, put
its dependent joints at neutral and estimate them: 40-54% below the neutral error on the held-out
lexemes bow, bye, byebye, guide and conversation, 10% on call and 5% on respond (2 and 1
recordings), 26-62% on every held-out style, keyed joints exact. Geometric features beat exp maps
of the same joints (ridge on exp maps: -47% to +39%, worse than neutral on raised arms); taking
the family rest postures out adds up to 40 points on held-out lexemes (ACCAD's conversation: its
clavicles' rig offset) and costs 3 on call and respond; k nearest neighbours in the same feature
space stay near neutral (-22% to +33%).
"""

from __future__ import annotations

import weakref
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
    "DependentModel",
    "dependent_joint_mask",
    "dependent_model",
    "family_of",
    "features",
    "fit_dependent_model",
    "mirror_expmap",
    "rest_posture",
]

#: Joints estimated: the spine, neck and shoulder girdle.
DEPENDENT_JOINTS = ("vl5", "vl1", "vt10", "vt6", "vt1", "vc4", "vc2",
                    "l_sternoclavicular", "r_sternoclavicular")  # fmt: skip
#: Joints the estimate is made from: the arms and the head, as an animator keys them.
KEYED_JOINTS = ("l_shoulder", "l_elbow", "l_radiocarpal", "r_shoulder", "r_elbow",
                "r_radiocarpal", "skullbase")  # fmt: skip
#: Ridge strength relative to the mean feature variance: the best of 3e-4 .. 1e-2 on the
#: leave-one-lexeme-out protocol (1e-3 and 3e-3 within 0.3 points of each other).
DEFAULT_RIDGE = 1e-3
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


@dataclass(frozen=True)
class DependentModel:
    """A fitted dependent-joint estimator (module docstring).

    Attributes:
        weights: ``(30, 27)`` float64, ``y = features @ weights`` with ``y`` the exp maps
            (radians) of ``DEPENDENT_JOINTS`` relative to the rest posture.
        rests: family name -> ``(25, 4)`` float64 rest posture (local quaternions).
        ridge: the ridge strength it was fitted with.
        num_frames: training frames (before mirroring).
        families: the families of the training frames.
    """

    weights: NDArray[np.float64]
    rests: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    ridge: float = DEFAULT_RIDGE
    num_frames: int = 0
    families: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.weights.shape != (NUM_FEATURES, 3 * len(DEPENDENT_JOINTS)):
            raise ValueError(f"weights must have shape ({NUM_FEATURES}, 27)")
        self.weights.setflags(write=False)
        for r in self.rests.values():
            r.setflags(write=False)

    def _rest(self, family: str | None) -> NDArray[np.float64] | None:
        if family is None:
            return None
        try:
            return self.rests[family]
        except KeyError:
            raise ValueError(
                f"unknown family {family!r}; the model knows {', '.join(sorted(self.rests))}"
            ) from None

    def predict(self, expmap: ArrayLike, family: str | None = None) -> NDArray[np.float64]:
        """Estimated dependent joints of poses ``(..., 25, 3)`` (exp maps, radians).

        Only the keyed joints of the input are read. ``family``: a key of ``rests`` (the
        input's keyed joints are relative to that rest, and so is the estimate), or None
        for the canonical neutral posture. Returns ``(..., 9, 3)`` float64 exp maps of
        ``DEPENDENT_JOINTS`` (principal: angles up to pi).
        """
        q = _quat(expmap)
        rest = self._rest(family)
        if rest is not None:
            q = R.quat_mul(R.quat_conj(rest), q)
        y = (_features_q(q) @ self.weights).reshape(*q.shape[:-2], len(_DEP), 3)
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
    ) -> NDArray[np.float64]:
        """Poses ``(..., 25, 3)`` with the ``free`` joints estimated, every other joint
        exactly as given (float64 copy).

        ``free``: ``(25,)`` bool, a subset of ``DEPENDENT_JOINTS`` (default all nine).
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
        y = self.predict(e, family)
        sel = f[_DEP]
        e[..., _DEP[sel], :] = y[..., sel, :]
        return e


def dependent_joint_mask() -> NDArray[np.bool_]:
    """``(25,)`` bool mask of ``DEPENDENT_JOINTS``."""
    m = np.zeros(NUM_JOINTS, dtype=bool)
    m[_DEP] = True
    return m


def fit_dependent_model(
    db: MotionDB,
    *,
    exclude: ArrayLike | None = None,
    ridge: float = DEFAULT_RIDGE,
    normalize_families: bool = True,
) -> DependentModel:
    """Fit the estimator on ``db``'s GESTURE clips (module docstring).

    Args:
        db: the database.
        exclude: optional ``(C,)`` bool, clips to leave out of everything (the gestures
            and the rest postures): a held-out set.
        ridge: ridge strength relative to the mean feature variance, > 0.
        normalize_families: express frames relative to their family's rest posture (the
            mean of its REST clips; families without REST clips are taken as they are).

    Returns:
        A ``DependentModel``; with no gesture frame at all, one whose weights are 0
        (every dependent joint stays at the rest posture).
    """
    if not (np.isfinite(ridge) and ridge > 0):
        raise ValueError(f"ridge must be a finite number > 0, got {ridge!r}")
    kind = np.asarray(db.clip_kind)
    use = np.ones(db.num_clips, dtype=bool)
    if exclude is not None:
        ex = np.asarray(exclude, dtype=bool)
        if ex.shape != (db.num_clips,):
            raise ValueError(f"exclude must have shape ({db.num_clips},), got {ex.shape}")
        use &= ~ex
    fam = np.array([family_of(s) for s in db.clip_sources], dtype=object)
    rests: dict[str, NDArray[np.float64]] = {}
    if normalize_families:
        for f in sorted(set(fam[use])):
            cl = np.flatnonzero(use & (fam == f) & (kind == int(ClipKind.REST)))
            if cl.size:
                rests[f] = rest_posture(db, cl)
    gest = np.flatnonzero(use & (kind == int(ClipKind.GESTURE)))
    weights = np.zeros((NUM_FEATURES, 3 * len(_DEP)))
    if gest.size == 0:
        return DependentModel(weights, rests, float(ridge), 0, ())
    qs: list[_F] = []
    ys = []
    for c in gest:
        q: _F = R.quat_normalize(np.asarray(db.rotations[db.clip_start[c] : db.clip_stop[c]],
                                            dtype=np.float64))  # fmt: skip
        rest = rests.get(str(fam[c]))
        if rest is not None:
            q = R.quat_mul(R.quat_conj(rest), q)
        qs.append(q)
    q_all = np.asarray(np.concatenate(qs), dtype=np.float64)
    e = np.asarray(R.expmap_from_quat(np.where(q_all[..., :1] < 0, -q_all, q_all)))
    e_m = mirror_expmap(e)
    x = np.concatenate([_features_q(q_all), features(e_m)])
    for ee in (e, e_m):
        ys.append(ee[:, _DEP].reshape(len(ee), -1))
    y = np.concatenate(ys)
    a = x.T @ x / len(x)
    a += ridge * np.trace(a) / NUM_FEATURES * np.eye(NUM_FEATURES)
    weights = np.asarray(np.linalg.solve(a, x.T @ y / len(x)), dtype=np.float64)
    families = tuple(sorted({str(f) for f in fam[gest]}))
    return DependentModel(weights, rests, float(ridge), len(e), families)


_CACHE: dict[int, DependentModel] = {}


def dependent_model(db: MotionDB) -> DependentModel:
    """``fit_dependent_model(db)``, fitted once per database object (cached while it lives)."""
    key = id(db)
    model = _CACHE.get(key)
    if model is None:
        model = fit_dependent_model(db)
        _CACHE[key] = model
        weakref.finalize(db, _CACHE.pop, key, None)
    return model

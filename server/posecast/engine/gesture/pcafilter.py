"""The principal-component scaling filter (section 4): dependent joints for keyed gestures.

A posture keyed for a few joints (arms, hands, head; the spine and shoulder girdle left at
the neutral posture) is unlike anything people do: projected onto the upper-body principal
components of real motion it has a lot of energy in the high, rarely used components
(the paper's Figure 5, against Figure 4 for a real posture). Scaling those components down
and reconstructing removes the "unnatural" part, and what remains moves the joints that
depend on the keyed ones: the spine, neck and clavicles follow the arms and head.

Conventions:

* the filter works on the 48-dim upper-body vector (``pca.upper_body_vectors``: exp maps
  of ``skeleton.UPPER_BODY``, radians) and the model ``MotionDB.pca_upper``; the root and
  the legs are never touched, so a filtered gesture cannot make the character drift;
* ``y = mean + ((x - mean) @ C.T * s) @ C`` with the components ``C (K, 48)`` and the
  per-component scales ``s (K,)`` (or ``(..., K)``, one filter per row). A model with
  fewer components than dimensions also drops the residual outside its span;
* the *filter shape* gives ``s``: 1 for the first ``start`` components (0-based indices
  ``0 .. start - 1``, i.e. PCs 1..20 of 48 by default, the paper's setting), then down to
  0 over ``width`` components: ``"step"`` (0 from index ``start`` on, width ignored),
  ``"ramp"`` (linear: ``1 - (i - start + 1) / (width + 1)``) or ``"cosine"`` (half a
  cosine over the same span), 0 beyond. The default start is ``20 * D / 48`` rounded for
  a model of dimension D (our upper body has 48, the paper's too);
* protected joints (``keep``) get their input rotation back after filtering: the paper's
  proposed fix for gestures whose details matter.

Two estimators (``MODES``):

* ``"scale"`` (the default, the paper's filter): ``filter_pose`` with ``FilterSpec``
  scales. Every upper-body joint changes, the keyed ones too (the arms move a little
  away from what was asked);
* ``"map"``: a constrained projection. The *free* joints (by default the dependent ones,
  ``DEPENDENT_JOINTS``: spine, neck and clavicles, minus any the input keys) are
  estimated, every other upper-body joint is *held* exactly as asked. Read the PCA as a
  Gaussian prior on postures (mean ``m``, covariance ``C^T diag(v) C`` over its
  components with variance ``v > 0``) and the held dimensions ``h`` as observations
  with noise variance ``noise`` (rad^2): the MAP coefficients are
  ``c = (C_h C_h^T + noise * diag(1 / v))^{-1} C_h (x_h - m_h)`` (least squares on the
  held joints, ridge-regularised by the PC variances) and the free joints become
  ``m_f + C_f^T c``. As ``noise -> 0`` this is the conditional mean of the free joints
  given the held ones. It is linear in ``x`` like the scaling filter:
  ``y = m + (x - m) M`` with the ``(48, 48)`` matrix ``map_matrix``, so it costs the
  same per frame.

A third mode, ``"regress"``, is not a filter of the PCA but the learned estimator of
``dependent`` (``DependentModel``): the default of ``posecast naturalize`` and of the
realizer's keyed gestures. ``FilterSpec(mode="regress")`` names it; ``matrix`` refuses it
(it is not linear in the exp maps).

Measured with ``posecast evaluate naturalize`` (``dependent_eval``: leave one lexeme or
one style of the Bandai and ACCAD gestures of ``../shared/mocap`` out of the fit, put its
spine, neck and clavicles at neutral, estimate them; BENCHMARKS.md has the table): the
scaling filter removes 1-17% of the neutral error on held-out lexemes (worse than neutral
on two of seven) and moves the keyed joints ~3 degrees; "map" ranges from 32% better
(bow) to 104% worse (byebye: raised arms, outside the data's range, extrapolated
linearly); "regress" 21-56% better. "map" and "scale" stay selectable.

``scale_matrix`` gives the scaling filter as the same kind of matrix, and
``apply_matrix`` applies either to whole poses.

Everything is batched over leading axes and pure numpy.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from posecast.engine.core.skeleton import CANONICAL, NUM_JOINTS, PROFILES, UPPER_DIM, UPPER_INDEX
from posecast.engine.database.motiondb import PCAModel

__all__ = [
    "DEFAULT_NOISE",
    "DEFAULT_START",
    "DEFAULT_WIDTH",
    "DEPENDENT_JOINTS",
    "MODES",
    "SHAPES",
    "FilterSpec",
    "apply_matrix",
    "dependent_mask",
    "filter_pose",
    "filter_scales",
    "filter_upper",
    "joint_mask",
    "map_matrix",
    "map_pose",
    "pc_coefficients",
    "pc_energy_above",
    "pc_residual_above",
    "scale_matrix",
]

#: The paper's filter start, PC index 20 of 48 (components 0..19 are kept whole).
DEFAULT_START = 20
#: Components over which the default ramp falls from 1 to 0.
DEFAULT_WIDTH = 4
#: Filter shapes.
SHAPES = ("step", "ramp", "cosine")
#: Estimators: the paper's scaling filter, the MAP constrained projection, or the learned
#: dependent-joint model (``dependent``; not a matrix).
MODES = ("scale", "map", "regress")
#: Observation noise variance of the held joints in "map" mode, rad^2 (0.57 deg std):
#: the best of 1e-5 .. 3e-3 on held-out Bandai styles (1e-5 and 1e-4 within 0.1%).
DEFAULT_NOISE = 1e-4
#: Joints the "map" mode estimates by default: the spine, neck and shoulder girdle,
#: which the paper says depend on keyed arms and head.
DEPENDENT_JOINTS = ("vl5", "vl1", "vt10", "vt6", "vt1", "vc4", "vc2",
                    "l_sternoclavicular", "r_sternoclavicular")  # fmt: skip
#: Components with a variance below this share of the first one's are left out of the
#: "map" prior (the retargeted data has exact linear constraints, e.g. joints that
#: always share one source rotation, which leave components of variance ~0).
_MIN_VARIANCE_SHARE = 1e-9


@dataclass(frozen=True)
class FilterSpec:
    """A filter shape (see the module docstring).

    Attributes:
        start: number of leading components kept whole (a float is allowed: the ramp then
            starts between two components); ``None`` = ``20 * D / 48`` for a model of
            dimension D.
        width: components over which the scale falls to 0 (``> 0``; ignored by "step").
        shape: "step", "ramp" or "cosine".
        mode: "scale" (the paper's filter: start, width and shape apply), "map" (the
            constrained projection, ``map_matrix``: noise applies, and ``start`` caps
            the number of components of the prior when given) or "regress" (the learned
            estimator of ``dependent``; no parameter here applies).
        noise: observation noise variance of the held joints in "map" mode, rad^2, > 0.
    """

    start: float | None = None
    width: float = DEFAULT_WIDTH
    shape: str = "ramp"
    mode: str = "scale"
    noise: float = DEFAULT_NOISE

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise ValueError(f"filter shape must be one of {SHAPES}, got {self.shape!r}")
        if self.mode not in MODES:
            raise ValueError(f"filter mode must be one of {MODES}, got {self.mode!r}")
        if not (_finite(self.noise) and self.noise > 0):
            raise ValueError(f"filter noise must be a finite number > 0, got {self.noise!r}")
        if self.start is not None and not (_finite(self.start) and self.start >= 0):
            raise ValueError(f"filter start must be a finite number >= 0, got {self.start!r}")
        if not (_finite(self.width) and self.width > 0):
            raise ValueError(f"filter width must be a finite number > 0, got {self.width!r}")

    def resolved_start(self, dim: int) -> float:
        """The start for a model of dimension ``dim`` (the default scales with it)."""
        if self.start is not None:
            return float(self.start)
        return float(round(DEFAULT_START * dim / UPPER_DIM))

    def scales(self, model: PCAModel) -> NDArray[np.float64]:
        """``(K,)`` float64 scale of each of ``model``'s components, in [0, 1] (the
        "scale" mode's filter, whatever ``mode`` says). Read-only: shared by every
        request with the same filter (computed once per shape)."""
        return _shared_scales(model.num_components, self.resolved_start(model.dim),
                              float(self.width), self.shape)  # fmt: skip

    def matrix(self, model: PCAModel, free: ArrayLike | None = None) -> NDArray[np.float64]:
        """The ``(48, 48)`` float64 matrix ``M`` of this filter: ``y = m + (x - m) M``.

        "scale": ``scale_matrix(model, self.scales(model))`` (``free`` is ignored);
        "map": ``map_matrix(model, free, noise, start)`` with ``free`` the ``(25,)`` bool
        joints to estimate (default ``dependent_mask()``).
        """
        if self.mode == "scale":
            return scale_matrix(model, self.scales(model))
        if self.mode == "regress":
            raise ValueError("the regress mode is not a matrix (see dependent.DependentModel)")
        k = None if self.start is None else max(1, int(np.ceil(self.start)))
        return map_matrix(model, dependent_mask() if free is None else free, self.noise, k)


def filter_scales(
    num_components: int, start: float = DEFAULT_START, width: float = DEFAULT_WIDTH,
    shape: str = "ramp",
) -> NDArray[np.float64]:  # fmt: skip
    """``(num_components,)`` float64 per-component scales of a filter shape, in [0, 1].

    Index ``i`` (0-based) gets 1 for ``i < start``; for ``"ramp"``
    ``max(0, 1 - (i - start + 1) / (width + 1))``; for ``"cosine"``
    ``0.5 * (1 + cos(pi * u))`` with ``u = (i - start + 1) / (width + 1)`` clipped to
    [0, 1]; for ``"step"`` 0. ``FilterSpec`` validates the arguments the same way.
    """
    FilterSpec(start, width, shape)  # validation
    if num_components < 1:
        raise ValueError(f"num_components must be >= 1, got {num_components}")
    i = np.arange(num_components, dtype=np.float64)
    u = np.clip((i - start + 1.0) / (width + 1.0), 0.0, 1.0)
    if shape == "step":
        s = (i < start).astype(np.float64)
    elif shape == "ramp":
        s = 1.0 - u
    else:
        s = 0.5 * (1.0 + np.cos(np.pi * u))
    return np.where(i < start, 1.0, s)


def _finite(v: Any) -> bool:
    """``v`` is a finite real number (a Python or numpy scalar)."""
    return math.isfinite(v) if isinstance(v, (int, float)) else bool(np.isfinite(v))


@functools.lru_cache(maxsize=256)
def _shared_scales(num_components: int, start: float, width: float, shape: str
                   ) -> NDArray[np.float64]:  # fmt: skip
    s = filter_scales(num_components, start, width, shape)
    s.setflags(write=False)
    return s


def _float(a: ArrayLike) -> NDArray[np.floating[Any]]:
    x = np.asarray(a)
    if x.dtype not in (np.float32, np.float64):
        x = x.astype(np.float64)
    return x


def pc_coefficients(upper: ArrayLike, model: PCAModel) -> NDArray[np.float64]:
    """Upper-body vectors ``(..., D)`` to PC coefficients ``(..., K)`` float64."""
    x = _float(upper)
    if x.ndim < 1 or x.shape[-1] != model.dim:
        raise ValueError(f"upper must have shape (..., {model.dim}), got {x.shape}")
    comps = model.components.astype(np.float64)
    return (x.astype(np.float64) - model.mean.astype(np.float64)) @ comps.T


def filter_upper(upper: ArrayLike, model: PCAModel, scales: ArrayLike) -> NDArray[np.float64]:
    """Apply the scaling filter to upper-body vectors.

    Args:
        upper: ``(..., D)`` upper-body vectors (exp maps, radians), D = ``model.dim``.
        model: the upper-body PCA (``MotionDB.pca_upper``).
        scales: ``(K,)`` one filter for all rows, or ``(..., K)`` one per row (broadcast
            against the leading axes of ``upper``).

    Returns:
        ``(..., D)`` float64 filtered vectors ``mean + (coef * scales) @ components``.
    """
    s = np.asarray(scales, dtype=np.float64)
    k = model.num_components
    if s.ndim < 1 or s.shape[-1] != k:
        raise ValueError(f"scales must have shape (..., {k}), got {s.shape}")
    c = pc_coefficients(upper, model) * s
    return c @ model.components.astype(np.float64) + model.mean.astype(np.float64)


def filter_pose(
    expmap: ArrayLike,
    model: PCAModel,
    scales: ArrayLike,
    keep: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Filter the upper body of whole poses; the root and legs pass through unchanged.

    Args:
        expmap: ``(..., 25, 3)`` exp maps of the canonical joints, radians.
        model: the upper-body PCA (dimension 48).
        scales: ``(K,)`` or ``(..., K)`` per-component scales (``FilterSpec.scales``).
        keep: optional ``(25,)`` or ``(..., 25)`` bool, protected joints: they keep their
            input rotation (the others still see them in the projection).

    Returns:
        ``(..., 25, 3)`` float64 poses with the filtered upper body.
    """
    e = _float(expmap)
    if e.ndim < 2 or e.shape[-2:] != (NUM_JOINTS, 3):
        raise ValueError(f"expmap must have shape (..., {NUM_JOINTS}, 3), got {e.shape}")
    if model.dim != UPPER_DIM:
        raise ValueError(f"model must be an upper-body PCA of dimension {UPPER_DIM}, "
                         f"got {model.dim}")  # fmt: skip
    lead = e.shape[:-2]
    out = e.astype(np.float64, copy=True)
    up = out[..., UPPER_INDEX, :].reshape(*lead, UPPER_DIM)
    out[..., UPPER_INDEX, :] = filter_upper(up, model, scales).reshape(*lead, -1, 3)
    if keep is not None:
        k = np.asarray(keep, dtype=bool)
        if k.shape[-1:] != (NUM_JOINTS,):
            raise ValueError(f"keep must have shape (..., {NUM_JOINTS}), got {k.shape}")
        out = np.where(k[..., None], e, out)
    return out


def pc_energy_above(coefs: ArrayLike, k: int = DEFAULT_START) -> NDArray[np.float64]:
    """Share of the squared PC coefficients in components ``k`` and up (0-based).

    ``coefs (..., K)`` (``pc_coefficients``) -> ``(...,)`` float64 in [0, 1]:
    ``sum(c[k:]**2) / sum(c**2)``, 0 for an all-zero row. With the default k = 20 this is
    the part of a posture that the paper's filter removes (Figures 4 and 5).
    """
    c = np.asarray(coefs, dtype=np.float64)
    if c.ndim < 1 or not 0 <= k <= c.shape[-1]:
        raise ValueError(f"k must lie in [0, {c.shape[-1] if c.ndim else 0}], got {k}")
    e = c * c
    total = e.sum(axis=-1)
    hi = e[..., k:].sum(axis=-1)
    return np.where(total > 0, hi / np.where(total > 0, total, 1.0), 0.0)


def joint_mask(names: str | Iterable[str]) -> NDArray[np.bool_]:
    """``(25,)`` bool mask of joints named by canonical or H-Anim 1.1 names.

    ``names`` is an iterable of names, or one string of names separated by spaces or
    commas (``"l_shoulder l_elbow"``). Raises ValueError naming an unknown joint.
    """
    if isinstance(names, str):
        names = names.replace(",", " ").split()
    hanim = PROFILES["hanim"]
    m = np.zeros(NUM_JOINTS, dtype=bool)
    for n in names:
        c = hanim.get(n)
        if c is None:
            raise ValueError(f"unknown joint {n!r}; expected one of {', '.join(CANONICAL.names)}")
        m[CANONICAL.index[c]] = True
    return m


def pc_residual_above(coefs: ArrayLike, k: int = DEFAULT_START) -> NDArray[np.float64]:
    """Norm of the part of a posture in components ``k`` and up (0-based), radians.

    ``coefs (..., K)`` -> ``(...,)`` float64 ``sqrt(sum(c[k:]**2))``: since the components
    are orthonormal this is the length of the 48-dim exp-map vector that the step filter
    from ``k`` removes. Unlike ``pc_energy_above`` it does not shrink when the posture is
    far from the mean elsewhere (big arm movements).
    """
    c = np.asarray(coefs, dtype=np.float64)
    if c.ndim < 1 or not 0 <= k <= c.shape[-1]:
        raise ValueError(f"k must lie in [0, {c.shape[-1] if c.ndim else 0}], got {k}")
    return np.sqrt(np.sum(c[..., k:] ** 2, axis=-1))


def _upper_model(model: PCAModel) -> None:
    if model.dim != UPPER_DIM:
        raise ValueError(f"model must be an upper-body PCA of dimension {UPPER_DIM}, "
                         f"got {model.dim}")  # fmt: skip


def scale_matrix(model: PCAModel, scales: ArrayLike) -> NDArray[np.float64]:
    """The scaling filter as a ``(D, D)`` float64 matrix ``C^T diag(scales) C``.

    ``filter_upper(x, model, scales) == mean + (x - mean) @ scale_matrix(model, scales)``
    for ``(K,)`` scales.
    """
    s = np.asarray(scales, dtype=np.float64)
    if s.shape != (model.num_components,):
        raise ValueError(f"scales must have shape ({model.num_components},), got {s.shape}")
    c = model.components.astype(np.float64)
    return (c.T * s) @ c


def dependent_mask(expmap: ArrayLike | None = None, tol: float = 1e-6) -> NDArray[np.bool_]:
    """``(25,)`` bool: the ``DEPENDENT_JOINTS`` an animation leaves for "map" to estimate.

    Without ``expmap``, all of ``DEPENDENT_JOINTS``. With ``expmap (..., 25, 3)`` (radians,
    e.g. the frames of one keyed gesture), only those that stay at the neutral posture
    (``|exp map| <= tol`` radians in every frame): a dependent joint the animation keys is
    held like the other keyed joints.
    """
    m = joint_mask(DEPENDENT_JOINTS)
    if expmap is None:
        return m
    e = np.asarray(expmap, dtype=np.float64)
    if e.ndim < 2 or e.shape[-2:] != (NUM_JOINTS, 3):
        raise ValueError(f"expmap must have shape (..., {NUM_JOINTS}, 3), got {e.shape}")
    norms = np.linalg.norm(e.reshape(-1, NUM_JOINTS, 3), axis=-1)
    neutral = np.all(norms <= tol, axis=0) if norms.shape[0] else np.ones(NUM_JOINTS, bool)
    return m & neutral


def map_matrix(
    model: PCAModel,
    free: ArrayLike,
    noise: float = DEFAULT_NOISE,
    num_components: int | None = None,
) -> NDArray[np.float64]:
    """The "map" estimator (module docstring) as a ``(48, 48)`` float64 matrix ``M``.

    Args:
        model: the upper-body PCA (dimension 48); its components with variance above
            ``1e-9`` of the first one's form the prior.
        free: ``(25,)`` bool, the joints to estimate (upper-body joints only); every
            other upper-body joint is held.
        noise: observation noise variance of the held joints, rad^2, > 0.
        num_components: use at most the first this many components (default all).

    Returns:
        ``M`` with ``y = mean + (x - mean) @ M`` for row vectors ``x (..., 48)``: the
        held dimensions pass through (identity rows and columns), the free dimensions'
        input is ignored (zero rows) and their output is the MAP estimate.

    Raises:
        ValueError: a wrong model or mask shape, a lower-body joint in ``free``,
            ``noise <= 0`` or ``num_components < 1``.
    """
    _upper_model(model)
    f = np.asarray(free, dtype=bool)
    if f.shape != (NUM_JOINTS,):
        raise ValueError(f"free must have shape ({NUM_JOINTS},), got {f.shape}")
    lower = np.setdiff1d(np.flatnonzero(f), UPPER_INDEX)
    if lower.size:
        raise ValueError(f"free joints must be upper-body joints, got "
                         f"{[CANONICAL.names[j] for j in lower]}")  # fmt: skip
    if not (np.isfinite(noise) and noise > 0):
        raise ValueError(f"noise must be a finite number > 0, got {noise!r}")
    if num_components is not None and num_components < 1:
        raise ValueError(f"num_components must be >= 1, got {num_components}")
    fd = np.repeat(f[UPPER_INDEX], 3)
    hd = ~fd
    m = np.eye(UPPER_DIM)
    if not fd.any():
        return m
    var = model.explained_variance.astype(np.float64)
    use = np.flatnonzero(var > _MIN_VARIANCE_SHARE * max(float(var.max(initial=0.0)), 1e-300))
    if num_components is not None:
        use = use[:num_components]
    m[fd] = 0.0
    if use.size == 0 or not hd.any():
        return m  # no prior, or nothing held: the free joints go to the mean
    c = model.components.astype(np.float64)[use]  # (K, 48)
    ch = c[:, hd]
    a = ch @ ch.T + noise * np.diag(1.0 / var[use])
    b = np.linalg.solve(a, ch)  # (K, nh): coefficients per held input dimension
    m[np.ix_(hd, fd)] = b.T @ c[:, fd]
    return m


def apply_matrix(
    expmap: ArrayLike, model: PCAModel, matrix: ArrayLike, keep: ArrayLike | None = None
) -> NDArray[np.float64]:
    """Apply a filter matrix (``scale_matrix``, ``map_matrix``) to whole poses.

    Args:
        expmap: ``(..., 25, 3)`` exp maps of the canonical joints, radians.
        model: the upper-body PCA (its mean is the origin of the matrix).
        matrix: ``(48, 48)``, ``y = mean + (x - mean) @ matrix`` on the upper body.
        keep: optional ``(25,)`` or ``(..., 25)`` bool protected joints (input returned).

    Returns:
        ``(..., 25, 3)`` float64 poses; the root and legs pass through unchanged.
    """
    _upper_model(model)
    e = _float(expmap)
    if e.ndim < 2 or e.shape[-2:] != (NUM_JOINTS, 3):
        raise ValueError(f"expmap must have shape (..., {NUM_JOINTS}, 3), got {e.shape}")
    mat = np.asarray(matrix, dtype=np.float64)
    if mat.shape != (UPPER_DIM, UPPER_DIM):
        raise ValueError(f"matrix must have shape ({UPPER_DIM}, {UPPER_DIM}), got {mat.shape}")
    lead = e.shape[:-2]
    mean = model.mean.astype(np.float64)
    out = e.astype(np.float64, copy=True)
    up = out[..., UPPER_INDEX, :].reshape(*lead, UPPER_DIM)
    out[..., UPPER_INDEX, :] = (mean + (up - mean) @ mat).reshape(*lead, -1, 3)
    if keep is not None:
        k = np.asarray(keep, dtype=bool)
        if k.shape[-1:] != (NUM_JOINTS,):
            raise ValueError(f"keep must have shape (..., {NUM_JOINTS}), got {k.shape}")
        out = np.where(k[..., None], e, out)
    return out


def map_pose(
    expmap: ArrayLike,
    model: PCAModel,
    free: ArrayLike | None = None,
    noise: float = DEFAULT_NOISE,
    num_components: int | None = None,
    keep: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """The "map" estimator on whole poses: estimate ``free`` joints, hold the rest.

    Args:
        expmap: ``(..., 25, 3)`` exp maps of the canonical joints, radians.
        model: the upper-body PCA.
        free: ``(25,)`` bool joints to estimate; default ``dependent_mask(expmap)`` (the
            spine, neck and clavicles the animation leaves at neutral).
        noise, num_components: see ``map_matrix``.
        keep: optional ``(25,)`` bool protected joints: removed from ``free``.

    Returns:
        ``(..., 25, 3)`` float64 poses: held joints, the root and the legs exactly as
        given, free joints estimated.
    """
    f = dependent_mask(expmap) if free is None else np.asarray(free, dtype=bool)
    if keep is not None:
        k = np.asarray(keep, dtype=bool)
        if k.shape != (NUM_JOINTS,):
            raise ValueError(f"keep must have shape ({NUM_JOINTS},), got {k.shape}")
        f = f & ~k
    # held joints bit-exact (the identity rows would add rounding of the mean)
    return apply_matrix(expmap, model, map_matrix(model, f, noise, num_components), keep=~f)

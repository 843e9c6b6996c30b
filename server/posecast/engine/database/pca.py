"""Posture PCA: fitting principal components on posture vectors, and the posture vectors.

Two posture spaces (section 3.1 and 4 of the paper):

* the **full-body** vector, 78 floats: ``[root translation (3), exp maps of the 25 joints
  (75)]`` (``skeleton.posture_vector``). The root translation's horizontal part (x, z) is
  taken *relative to a clip origin* (by default the clip's own mean horizontal root
  position), because absolute world x, z says where a person stands, not how; the height
  y is kept absolute (metres above the floor), since crouching or sagging knees is posture.
* the **upper-body** vector, 48 floats: exp maps of the 16 joints from ``vl5`` up
  (``skeleton.UPPER_INDEX``), no root translation, the space of the gesture filter.

``fit_pca`` works in float64 on centred data (an SVD, or an eigendecomposition of the
covariance when there are many more samples than dimensions) and stores float32. The sign
of each component is fixed deterministically: its largest-magnitude loading is positive
(ties: the lowest index), so two fits of the same data give identical bases.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from posecast.engine.core.skeleton import (
    NUM_JOINTS,
    POSTURE_DIM,
    UPPER_DIM,
    UPPER_INDEX,
    posture_vector,
)
from posecast.engine.database.motiondb import PCAModel

__all__ = [
    "PCAModel",
    "cumulative_explained",
    "fit_pca",
    "full_posture_vectors",
    "num_components_for",
    "upper_body_vectors",
]


def _check_joints(expmap: NDArray[Any]) -> None:
    if expmap.ndim < 2 or expmap.shape[-2:] != (NUM_JOINTS, 3):
        raise ValueError(f"expmap must have shape (..., {NUM_JOINTS}, 3), got {expmap.shape}")


def upper_body_vectors(expmap: ArrayLike) -> NDArray[np.floating[Any]]:
    """Upper-body posture vectors.

    Args:
        expmap: ``(..., 25, 3)`` exponential maps (radians) of the canonical joints.

    Returns:
        ``(..., 48)`` the exp maps of ``skeleton.UPPER_BODY`` in skeleton order, same dtype
        (integers become float64).
    """
    e = np.asarray(expmap)
    if e.dtype not in (np.float32, np.float64):
        e = e.astype(np.float64)
    _check_joints(e)
    return e[..., UPPER_INDEX, :].reshape(*e.shape[:-2], UPPER_DIM)


def full_posture_vectors(
    root_pos: ArrayLike, expmap: ArrayLike, origin: ArrayLike | None = None
) -> NDArray[np.floating[Any]]:
    """Full-body posture vectors with the root's horizontal position made relative.

    Args:
        root_pos: ``(..., F, 3)`` root positions, metres, Y up.
        expmap: ``(..., F, 25, 3)`` exponential maps, radians.
        origin: the horizontal reference subtracted from the root's x and z: anything that
            broadcasts against ``root_pos`` (e.g. ``(3,)`` or ``(..., 1, 3)``; its y is
            ignored). ``None`` treats axis -2 of ``root_pos`` as the frames of one clip and
            uses their mean x, z, so ``root_pos`` must then have at least 2 dimensions.

    Returns:
        ``(..., F, 78)`` ``[x - x0, y, z - z0, expmap (75)]``, dtype of the inputs.
    """
    r = np.asarray(root_pos)
    e = np.asarray(expmap)
    if r.dtype not in (np.float32, np.float64):
        r = r.astype(np.float64)
    _check_joints(e)
    if r.shape[-1:] != (3,) or r.shape[:-1] != e.shape[:-2]:
        raise ValueError(
            f"root_pos must have shape (..., 3) matching expmap (..., 25, 3): "
            f"got {r.shape} and {e.shape}"
        )
    if origin is None:
        if r.ndim < 2:
            raise ValueError("origin=None needs root_pos of shape (..., F, 3) (one clip)")
        o = r.mean(axis=-2, keepdims=True)
    else:
        o = np.asarray(origin, dtype=r.dtype)
    rel = r.copy()
    rel[..., 0] -= o[..., 0]
    rel[..., 2] -= o[..., 2]
    out = posture_vector(rel, e.astype(np.result_type(r.dtype, e.dtype), copy=False))
    assert out.shape[-1] == POSTURE_DIM
    return out


def fit_pca(
    x: ArrayLike,
    max_components: int | None = None,
    weights: ArrayLike | None = None,
) -> PCAModel:
    """Principal components of the rows of ``x``.

    Args:
        x: ``(n, D)`` samples (any float dtype; computed in float64), n >= 2, finite.
        max_components: keep at most this many components (default ``min(n, D)``; a model
            never has more components than ``min(n, D)``).
        weights: optional ``(n,)`` non-negative sample weights (e.g. to stop one long
            recording from dominating); default all ones.

    Returns:
        A ``PCAModel`` with ``mean (D,)``, ``components (K, D)`` orthonormal rows in
        decreasing variance, ``explained_variance (K,)`` (the weighted variance along each
        component, divided by ``sum(w) * n / (n - 1)`` like an unbiased sample variance)
        and ``explained_variance_ratio (K,)``, each variance over the *total* variance of
        ``x`` (so the ratios of a complete model sum to 1, of a truncated one to less). All
        float32. Data with zero total variance gives ratios of 0.

    Raises:
        ValueError: on a wrong shape, fewer than 2 samples, non-finite values, bad weights
            or ``max_components < 1``.
    """
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2:
        raise ValueError(f"x must have shape (n, D), got {a.shape}")
    n, d = a.shape
    if n < 2 or d < 1:
        raise ValueError(f"x needs at least 2 samples and 1 dimension, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("x contains NaN or infinite values")
    if max_components is not None and max_components < 1:
        raise ValueError(f"max_components must be >= 1, got {max_components}")
    if weights is None:
        w = np.ones(n)
    else:
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (n,) or not np.all(np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
            raise ValueError(f"weights must be ({n},) finite, >= 0 and not all zero")
    w = w / w.sum()
    mean = w @ a
    c = (a - mean) * np.sqrt(w)[:, None]
    scale = n / (n - 1)
    k_max = min(n, d)
    if n >= 4 * d:
        # Many more samples than dimensions: the D x D covariance is cheaper than an SVD.
        cov = c.T @ c
        evals, evecs = np.linalg.eigh(cov)
        order = np.argsort(evals)[::-1]
        var = np.clip(evals[order], 0.0, None)[:k_max]
        comps = evecs[:, order].T[:k_max]
    else:
        _, s, vt = np.linalg.svd(c, full_matrices=False)
        var = s * s
        comps = vt
    total = float(np.sum(c * c))
    k = k_max if max_components is None else min(k_max, max_components)
    comps = comps[:k]
    var = var[:k]
    # Deterministic signs: the largest-magnitude loading of each component is positive.
    idx = np.argmax(np.abs(comps), axis=1)
    sign = np.sign(comps[np.arange(k), idx])
    comps = comps * np.where(sign == 0, 1.0, sign)[:, None]
    ratio = var / total if total > 0 else np.zeros_like(var)
    return PCAModel(
        mean=mean.astype(np.float32),
        components=np.ascontiguousarray(comps, dtype=np.float32),
        explained_variance=(var * scale).astype(np.float32),
        explained_variance_ratio=ratio.astype(np.float32),
    )


def cumulative_explained(model: PCAModel) -> NDArray[np.float64]:
    """``(K,)`` float64 share of the total variance explained by the first 1..K components."""
    return np.cumsum(model.explained_variance_ratio.astype(np.float64))


def num_components_for(model: PCAModel, share: float) -> int:
    """Fewest leading components explaining at least ``share`` (0..1] of the variance.

    Returns ``model.num_components + 1`` if even all stored components fall short.
    """
    if not 0.0 < share <= 1.0:
        raise ValueError(f"share must lie in (0, 1], got {share}")
    cum = cumulative_explained(model)
    hit = np.flatnonzero(cum >= share - 1e-6)
    return int(hit[0]) + 1 if hit.size else model.num_components + 1

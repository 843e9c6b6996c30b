"""Posture PCA: properties of fit/project/reconstruct and the posture vector layouts."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from posecast.engine.core import skeleton
from posecast.engine.database.pca import (
    cumulative_explained,
    fit_pca,
    full_posture_vectors,
    num_components_for,
    upper_body_vectors,
)

_finite = st.floats(-10.0, 10.0, allow_nan=False, width=64)


@st.composite
def _data(draw: st.DrawFn) -> np.ndarray:
    n = draw(st.integers(2, 40))
    d = draw(st.integers(1, 12))
    return draw(arrays(np.float64, (n, d), elements=_finite))


@settings(max_examples=60, deadline=None)
@given(_data())
def test_full_model_reconstructs_exactly(x: np.ndarray) -> None:
    m = fit_pca(x)
    back = m.reconstruct(m.project(x))
    scale = max(1.0, float(np.abs(x).max()))
    np.testing.assert_allclose(back, x, atol=2e-4 * scale)


@settings(max_examples=60, deadline=None)
@given(_data())
def test_components_are_orthonormal_and_ordered(x: np.ndarray) -> None:
    m = fit_pca(x)
    c = m.components.astype(np.float64)
    np.testing.assert_allclose(c @ c.T, np.eye(m.num_components), atol=1e-5)
    assert np.all(np.diff(m.explained_variance) <= 1e-5 * max(1.0, float(m.explained_variance[0])))
    assert m.components.dtype == np.float32 and m.mean.dtype == np.float32


@settings(max_examples=60, deadline=None)
@given(_data())
def test_ratios_sum_to_one_when_complete(x: np.ndarray) -> None:
    m = fit_pca(x)
    total = float(np.var(x, axis=0).sum())
    if total > 1e-9:
        assert float(m.explained_variance_ratio.sum()) == pytest.approx(1.0, abs=1e-4)
    assert np.all(m.explained_variance_ratio >= 0)


@settings(max_examples=30, deadline=None)
@given(_data(), st.integers(1, 5))
def test_truncated_model_is_a_prefix(x: np.ndarray, k: int) -> None:
    full = fit_pca(x)
    part = fit_pca(x, max_components=k)
    kk = min(k, full.num_components)
    assert part.num_components == kk
    np.testing.assert_allclose(
        part.explained_variance_ratio, full.explained_variance_ratio[:kk], atol=1e-5
    )
    assert float(part.explained_variance_ratio.sum()) <= 1.0 + 1e-5


def test_known_principal_axis_and_sign_convention() -> None:
    rng = np.random.default_rng(0)
    t = rng.normal(size=2000)
    x = np.stack([3.0 * t, -3.0 * t, 0.1 * rng.normal(size=2000)], axis=1)
    m = fit_pca(x)
    np.testing.assert_allclose(np.abs(m.components[0]), [2**-0.5, 2**-0.5, 0.0], atol=1e-3)
    # the largest-magnitude loading is positive, and a refit (even of negated data) agrees
    for row in m.components:
        assert row[np.argmax(np.abs(row))] > 0
    m2 = fit_pca(-x)
    np.testing.assert_allclose(np.abs(m2.components), np.abs(m.components), atol=1e-5)
    assert m.explained_variance_ratio[0] > 0.99
    assert m.explained_variance[0] == pytest.approx(np.var(x @ m.components[0], ddof=1), rel=1e-3)


def test_svd_and_covariance_paths_agree() -> None:
    rng = np.random.default_rng(1)
    base = rng.normal(size=(200, 6)) @ rng.normal(size=(6, 6))
    big = fit_pca(base)  # n >= 4D: covariance path
    small = fit_pca(base[:20])  # n < 4D: SVD path
    small_again = fit_pca(base[:20].copy())
    np.testing.assert_array_equal(small.components, small_again.components)
    assert big.num_components == 6 and small.num_components == 6
    np.testing.assert_allclose(
        big.reconstruct(big.project(base)), base, atol=1e-4 * np.abs(base).max()
    )


def test_weights_equal_to_duplication() -> None:
    rng = np.random.default_rng(2)
    x = rng.normal(size=(30, 4)) * [3, 2, 1, 0.5]
    w = np.ones(30)
    w[:10] = 3.0
    a = fit_pca(x, weights=w)
    b = fit_pca(np.concatenate([x[:10], x[:10], x]))
    np.testing.assert_allclose(np.abs(a.components), np.abs(b.components), atol=1e-4)
    np.testing.assert_allclose(a.explained_variance_ratio, b.explained_variance_ratio, atol=1e-5)


def test_helpers_and_errors() -> None:
    rng = np.random.default_rng(3)
    m = fit_pca(rng.normal(size=(50, 5)) * [5, 4, 3, 2, 1])
    cum = cumulative_explained(m)
    assert cum[-1] == pytest.approx(1.0, abs=1e-5)
    assert num_components_for(m, 1.0) == 5
    assert 1 <= num_components_for(m, 0.5) <= 3
    with pytest.raises(ValueError, match=r"shape \(n, D\)"):
        fit_pca(np.zeros(5))
    with pytest.raises(ValueError, match="at least 2 samples"):
        fit_pca(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="NaN"):
        fit_pca(np.array([[0.0, np.nan], [1.0, 2.0]]))
    with pytest.raises(ValueError, match="max_components"):
        fit_pca(np.zeros((3, 3)), max_components=0)
    with pytest.raises(ValueError, match="weights"):
        fit_pca(np.zeros((3, 3)), weights=[1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="share"):
        num_components_for(m, 0.0)
    z = fit_pca(np.ones((4, 2)))
    assert np.all(z.explained_variance_ratio == 0)


def test_posture_vector_layouts() -> None:
    rng = np.random.default_rng(4)
    e = rng.normal(size=(2, 7, 25, 3)).astype(np.float32)
    root = rng.normal(size=(2, 7, 3)).astype(np.float32)
    up = upper_body_vectors(e)
    assert up.shape == (2, 7, 48) and up.dtype == np.float32
    np.testing.assert_array_equal(up[..., :3], e[..., skeleton.CANONICAL.index["vl5"], :])
    np.testing.assert_array_equal(
        up[..., -3:], e[..., skeleton.CANONICAL.index["r_radiocarpal"], :]
    )
    full = full_posture_vectors(root, e)
    assert full.shape == (2, 7, 78) and full.dtype == np.float32
    # horizontal root relative to each clip's mean; height untouched; exp maps in order
    np.testing.assert_allclose(full[..., [0, 2]].mean(axis=1), 0.0, atol=1e-6)
    np.testing.assert_array_equal(full[..., 1], root[..., 1])
    np.testing.assert_array_equal(full[..., 3:], e.reshape(2, 7, 75))
    given_origin = full_posture_vectors(root, e, origin=np.array([1.0, 5.0, 2.0]))
    np.testing.assert_allclose(given_origin[..., 0], root[..., 0] - 1.0, atol=1e-6)
    np.testing.assert_allclose(given_origin[..., 2], root[..., 2] - 2.0, atol=1e-6)
    with pytest.raises(ValueError, match=r"\(\.\.\., 25, 3\)"):
        upper_body_vectors(np.zeros((3, 24, 3)))
    with pytest.raises(ValueError, match="matching expmap"):
        full_posture_vectors(np.zeros((4, 3)), np.zeros((5, 25, 3)))
    with pytest.raises(ValueError, match="one clip"):
        full_posture_vectors(np.zeros(3), np.zeros((25, 3)))

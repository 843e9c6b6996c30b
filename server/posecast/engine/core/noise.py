"""Perlin gradient noise, vectorized: the source of small posture variations.

``perlin1d`` is Ken Perlin's improved gradient noise in one dimension: pseudo-random
gradients at integer lattice points (from an integer hash, so no tables and no state),
blended with the quintic fade ``6t^5 - 15t^4 + 10t^3``. It is a pure function of its
input: a character's noise at tick ``n`` depends only on its seed-derived phases and ``n``,
which keeps the engine deterministic and lets any subset of characters be evaluated alone.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

#: Standard deviation of ``fractal1d`` with the default octaves over a long run, measured
#: once (``tests/test_noise.py`` re-measures it); amplitudes are divided by it so that a
#: requested amplitude is the noise's standard deviation.
FRACTAL_STD = 0.1574

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


def _hash_gradient(i: NDArray[np.int64]) -> NDArray[np.float64]:
    """Gradient in [-1, 1) for each integer lattice point (splitmix64 finaliser)."""
    with np.errstate(over="ignore"):
        z = i.astype(np.uint64) + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * _M1
        z = (z ^ (z >> np.uint64(27))) * _M2
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) * (2.0 / 2.0**53) - 1.0


def perlin1d(x: NDArray[Any]) -> NDArray[np.float64]:
    """Gradient noise at positions ``x`` (any shape, float); values in about [-0.5, 0.5]."""
    x = np.asarray(x, dtype=np.float64)
    i0 = np.floor(x)
    f = x - i0
    i0i = i0.astype(np.int64)
    g0 = _hash_gradient(i0i)
    g1 = _hash_gradient(i0i + 1)
    fade = f * f * f * (f * (f * 6.0 - 15.0) + 10.0)
    return (1.0 - fade) * (g0 * f) + fade * (g1 * (f - 1.0))


def fractal1d(x: NDArray[Any], octaves: int = 2, gain: float = 0.5) -> NDArray[np.float64]:
    """Sum of ``octaves`` Perlin octaves (frequency doubling, amplitude ``gain``)."""
    x = np.asarray(x, dtype=np.float64)
    total = np.zeros_like(x)
    amp = 1.0
    freq = 1.0
    for o in range(octaves):
        # Offset octaves so that they do not share lattice points.
        total += amp * perlin1d(x * freq + 1013.0 * o)
        amp *= gain
        freq *= 2.0
    return total

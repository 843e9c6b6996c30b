"""Vectorized per-character streams draw exactly what numpy's generators draw."""

from __future__ import annotations

import numpy as np
import pytest

from posecast.engine.core.rng import Streams


def test_draws_equal_numpys_generators() -> None:
    """Random subsets of 300 generators (some with a kept 32-bit half) draw random() or
    integers(n) in batches, n from 1 (no draw) to 2^32 - 1 (bounds where Lemire's method
    rejects half the time): every number and every final state equals numpy's."""
    rng = np.random.default_rng(0)
    n = 300
    gens = [np.random.default_rng(int(s)) for s in rng.integers(0, 2**63, n)]
    streams = Streams.empty(n)
    for i, g in enumerate(gens):
        if i % 3:
            g.integers(7)  # leaves a 32-bit half kept
        streams.load(i, g)
    bounds = np.array([1, 2, 3, 5, 37, 160, 1000, 2**31 + 1, 2**32 - 1])
    for batch in range(200):
        slots = np.sort(rng.choice(n, int(rng.integers(1, n)), replace=False))
        if batch % 2:
            want = np.array([gens[s].random() for s in slots])
            np.testing.assert_array_equal(streams.random(slots), want)
        else:
            k = bounds[rng.integers(0, bounds.size, slots.size)]
            want = np.array([gens[s].integers(int(c)) for s, c in zip(slots, k, strict=True)])
            np.testing.assert_array_equal(streams.integers(slots, k), want)
    for i, g in enumerate(gens):
        assert streams.generator(i).bit_generator.state == g.bit_generator.state


def test_generator_is_a_copy_and_bad_input_is_refused() -> None:
    streams = Streams.empty(2)
    g = np.random.default_rng(5)
    streams.load(1, g)
    first = streams.generator(1).random()  # drawing from the copy leaves the slot as is
    assert streams.random(np.array([1]))[0] == first == g.random()
    with pytest.raises(ValueError, match="1 <= n <= 2\\*\\*32 - 1"):
        streams.integers(np.array([1]), np.array([0]))
    with pytest.raises(ValueError, match="1 <= n <= 2\\*\\*32 - 1"):
        streams.integers(np.array([1]), np.array([2**32]))
    with pytest.raises(ValueError, match="PCG64 generators, not MT19937"):
        streams.load(0, np.random.Generator(np.random.MT19937(1)))
    streams.grow(4)  # rows kept
    assert streams.state.shape == (4, 2)
    np.testing.assert_array_equal(streams.integers(np.array([1]), np.array([9])), [g.integers(9)])

"""Per-character random streams drawn together: numpy's ``PCG64`` generator, vectorized.

Every character draws from its own generator (``np.random.default_rng(seed)``, a ``PCG64``
bit generator), so that its decisions never depend on another's. A tick's decisions draw
a number or two from each of some dozens of generators; a ``Generator`` method call costs
~1 us of Python glue warm and 2-5 us within a tick (its objects are cold in the caches
after the pose pipeline). ``Streams`` keeps the generators' states as per-slot arrays and
draws for many slots in a few array operations, with the arithmetic of numpy's C code, so
that each slot gets exactly the numbers its ``Generator`` would have given, in order:

* the ``PCG64`` step: a 128-bit linear congruential generator, ``state = state * M +
  inc`` (mod 2^128) on two uint64 halves, and its XSL-RR output (``hi ^ lo`` of the new
  state rotated right by its top 6 bits);
* ``random()``: ``(next64 >> 11) * 2^-53``;
* ``integers(n)``: Lemire's bounded draw from 32-bit numbers (``next_uint32``: the low
  half of a 64-bit draw, the high half kept for the slot's next 32-bit draw); no draw at
  all for ``n = 1``, as numpy does.

``tests/engine/test_rng.py`` checks every draw against numpy's generators.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core.slots import SlotArrays

_M_HI = np.uint64(2549297995355413924)  # PCG_DEFAULT_MULTIPLIER_128, high and low halves
_M_LO = np.uint64(4865540595714422341)
_M_LO_0 = np.uint64(4865540595714422341 & 0xFFFFFFFF)
_M_LO_1 = np.uint64(4865540595714422341 >> 32)
_LOW32 = np.uint64(0xFFFFFFFF)
_U32 = np.uint64(32)


@dataclass
class Streams(SlotArrays):
    """``PCG64`` states by slot (capacity ``C``); a slot holds what ``load`` put there.

    Attributes:
        state: ``(C, 2)`` uint64, the 128-bit state's high and low halves.
        inc: ``(C, 2)`` uint64, the 128-bit increment's halves.
        has32: ``(C,)`` bool, a 32-bit half is kept for the next 32-bit draw.
        u32: ``(C,)`` uint64, that half.
    """

    state: NDArray[np.uint64]
    inc: NDArray[np.uint64]
    has32: NDArray[np.bool_]
    u32: NDArray[np.uint64]

    @classmethod
    def empty(cls, n: int) -> Streams:
        return cls(np.zeros((n, 2), np.uint64), np.ones((n, 2), np.uint64), np.zeros(n, bool),
                   np.zeros(n, np.uint64))  # fmt: skip

    def load(self, slot: int, rng: np.random.Generator) -> None:
        """Take over ``rng``'s state (a ``PCG64`` generator) for ``slot``.

        Raises:
            ValueError: ``rng``'s bit generator is not ``PCG64``.
        """
        st: dict[str, Any] = dict(rng.bit_generator.state)
        if st.get("bit_generator") != "PCG64":
            raise ValueError(f"streams hold PCG64 generators, not {st.get('bit_generator')}")
        for name in ("state", "inc"):
            v = int(st["state"][name])
            getattr(self, name)[slot] = (v >> 64, v & 0xFFFFFFFFFFFFFFFF)
        self.has32[slot] = bool(st["has_uint32"])
        self.u32[slot] = int(st["uinteger"])

    def generator(self, slot: int) -> np.random.Generator:
        """A new ``Generator`` in ``slot``'s state (drawing from it leaves ``slot`` as is)."""
        hi, lo = (int(v) for v in self.state[slot])
        ihi, ilo = (int(v) for v in self.inc[slot])
        bg = np.random.PCG64()
        bg.state = {
            "bit_generator": "PCG64",
            "state": {"state": hi << 64 | lo, "inc": ihi << 64 | ilo},
            "has_uint32": int(self.has32[slot]),
            "uinteger": int(self.u32[slot]),
        }
        return np.random.Generator(bg)

    def random(self, slots: NDArray[np.int64]) -> NDArray[np.float64]:
        """``(R,)`` float64 in [0, 1): each of ``slots (R,)`` (distinct) draws
        ``Generator.random()``."""
        return (self._next64(slots) >> np.uint64(11)).astype(np.float64) * (1.0 / 2.0**53)

    def uint64(self, slots: NDArray[np.int64]) -> NDArray[np.uint64]:
        """``(R,)`` uint64: each of ``slots (R,)`` (distinct) draws the next 64-bit output
        of its generator (``bit_generator.random_raw()``)."""
        return self._next64(slots)

    def integers(self, slots: NDArray[np.int64], n: NDArray[np.int64]) -> NDArray[np.int64]:
        """``(R,)`` int64: each of ``slots (R,)`` (distinct) draws ``Generator.integers(n)``
        for its ``n (R,)`` in 1 .. 2^32 - 1.

        Raises:
            ValueError: an ``n`` out of that range.
        """
        n = np.asarray(n, np.int64)
        out = np.zeros(slots.shape[0], np.int64)
        if n.size and (n.min() < 1 or n.max() > 0xFFFFFFFF):
            raise ValueError("integers draws need 1 <= n <= 2**32 - 1")
        todo = np.flatnonzero(n > 1)  # n = 1: 0, and nothing drawn
        bound = n[todo].astype(np.uint64)
        threshold = (np.uint64(2**32) - bound) % bound
        while todo.size:
            m = self._next32(slots[todo]) * bound
            again = (m & _LOW32) < threshold  # (rarely: the draw's rejection loop)
            out[todo[~again]] = (m[~again] >> _U32).astype(np.int64)
            todo, bound, threshold = todo[again], bound[again], threshold[again]
        return out

    # ---------------------------------------------------------------- the generator
    def _next64(self, slots: NDArray[np.int64]) -> NDArray[np.uint64]:
        """``(R,)`` each slot's next 64-bit output (its state steps once)."""
        st = self.state[slots]
        hi, lo = st[:, 0], st[:, 1]
        inc = self.inc[slots]
        # lo * M_lo's high 64 bits, from 32-bit parts (numpy has no 128-bit product)
        a0, a1 = lo & _LOW32, lo >> _U32
        p00, p01, p10 = a0 * _M_LO_0, a0 * _M_LO_1, a1 * _M_LO_0
        mid = (p00 >> _U32) + (p01 & _LOW32) + (p10 & _LOW32)
        new_hi = a1 * _M_LO_1 + (p01 >> _U32) + (p10 >> _U32) + (mid >> _U32)
        new_hi += lo * _M_HI + hi * _M_LO
        new_lo = lo * _M_LO + inc[:, 1]
        new_hi += inc[:, 0] + (new_lo < inc[:, 1]).astype(np.uint64)  # the carry
        st[:, 0], st[:, 1] = new_hi, new_lo
        self.state[slots] = st
        x = new_hi ^ new_lo
        rot = new_hi >> np.uint64(58)
        return (x >> rot) | (x << ((np.uint64(64) - rot) & np.uint64(63)))

    def _next32(self, slots: NDArray[np.int64]) -> NDArray[np.uint64]:
        """``(R,)`` each slot's next 32-bit output (``next_uint32``), as uint64."""
        kept = self.has32[slots]
        out = self.u32[slots]
        fresh = np.flatnonzero(~kept)
        if fresh.size:
            s = slots[fresh]
            v = self._next64(s)
            out[fresh] = v & _LOW32
            self.u32[s] = v >> _U32
        self.has32[slots] = ~kept
        return out

"""The per-tick composition of every face: one pass per character, numpy or compiled.

``Face.step`` draws the tick's saccades and blinks (sparse, per due character) and samples
the timed behaviours, then calls a *compose* function that, for each character i of the
tick (slot ``idx[i]``), in this order:

1. copies its emotional expression ``base[:, idx[i]]`` into ``planes[:, i]``;
2. adds each noise term ``gain * noise[i, channel]`` to its shape;
3. sets the eye angles (its saccade plus its gaze, clipped to the limits) and the eight
   ``eyeLook*`` shapes from them, and adds the lid's share of a downward look to the blinks;
4. adds the blink lid (closing over ``closing`` of the blink, then opening) while a blink
   runs;
5. clips the rows it added to (noise and blink shapes) to [0, 1].

``compose_numpy`` does it as array operations over the characters; ``compose_numba`` (the
``fast`` extra) as one compiled loop, the same float32 arithmetic in the same order (the
tests hold them equal). Both write ``planes (52, n)`` and ``eyes (n, 2, 2)`` in place.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["ComposeConstants", "compose_backend"]


@dataclass(frozen=True)
class ComposeConstants:
    """What every tick's composition reads besides the state.

    Attributes:
        term_row, term_channel: ``(T,)`` int64 the shape and noise channel of each term;
        term_gain: ``(T,)`` float32 its gain.
        look: ``(8,)`` int64 rows eyeLookOutLeft, eyeLookInRight (both: toward the left),
            eyeLookInLeft, eyeLookOutRight (toward the right), eyeLookUpLeft, eyeLookUpRight,
            eyeLookDownLeft, eyeLookDownRight.
        blink: ``(2,)`` int64 rows eyeBlinkLeft, eyeBlinkRight.
        clip: ``(R,)`` int64 rows to clip (noise and blink shapes).
        limits: ``(3,)`` float64 eye yaw, pitch up, pitch down limits, radians.
        lid_follow: the lid's share of a downward look; closing: the closing share of a blink.
    """

    term_row: NDArray[np.int64]
    term_channel: NDArray[np.int64]
    term_gain: NDArray[np.float32]
    look: NDArray[np.int64]
    blink: NDArray[np.int64]
    clip: NDArray[np.int64]
    limits: NDArray[np.float64]
    lid_follow: float
    closing: float

    @property
    def term_start(self) -> NDArray[np.int64]:
        """``(53,)`` the terms by shape row (stable in term order): row k's are
        ``term_*_sorted[term_start[k] : term_start[k + 1]]``."""
        return self._csr()[0]

    @property
    def term_ch_sorted(self) -> NDArray[np.int64]:
        return self._csr()[1]

    @property
    def term_gain_sorted(self) -> NDArray[np.float32]:
        return self._csr()[2]

    def _csr(self) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float32]]:
        got = self.__dict__.get("_csr_cache")
        if got is None:
            order = np.argsort(self.term_row, kind="stable")
            counts = np.bincount(self.term_row, minlength=52)
            start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
            got = (start, self.term_channel[order].copy(), self.term_gain[order].copy())
            object.__setattr__(self, "_csr_cache", got)
        return got


ComposeFn = Callable[..., None]


def compose_numpy(c: ComposeConstants, base: NDArray[np.float32], idx: NDArray[np.int64],
                  noise: NDArray[np.float32], sacc: NDArray[np.float32],
                  gaze: NDArray[np.float32], bstart: NDArray[np.float64],
                  blen: NDArray[np.float64], tick: float, planes: NDArray[np.float32],
                  eyes: NDArray[np.float32]) -> None:  # fmt: skip
    """The composition as array operations (see the module docstring). ``base (52, C)``
    float32, ``idx (n,)`` the slots, ``noise (n, K)`` float32, ``sacc (C, 2)`` float32,
    ``gaze (n, 2)`` float32, ``bstart``/``blen (C,)`` float64 ticks."""
    n = idx.size
    dense = n == 0 or int(idx[-1]) == n - 1
    planes[...] = base[:, :n] if dense else base[:, idx]
    if n == 0:
        return
    ch = np.ascontiguousarray(noise.T)
    tmp = np.empty(n, np.float32)
    for r, k, g in zip(c.term_row.tolist(), c.term_channel.tolist(), c.term_gain, strict=True):
        planes[r] += np.multiply(ch[k], g, out=tmp)
    s = sacc[:n] if dense else sacc[idx]
    yaw = s[:, 0] + gaze[:, 0]
    pitch = s[:, 1] + gaze[:, 1]
    ylim, up, down = (float(v) for v in c.limits)
    np.clip(yaw, np.float32(-ylim), np.float32(ylim), out=yaw)
    np.clip(pitch, np.float32(-down), np.float32(up), out=pitch)
    lk = c.look.tolist()
    left = np.maximum(yaw, np.float32(0.0), out=planes[lk[0]])
    left *= np.float32(1.0 / ylim)
    planes[lk[1]] = left
    right = np.maximum(-yaw, np.float32(0.0), out=planes[lk[2]])
    right *= np.float32(1.0 / ylim)
    planes[lk[3]] = right
    lu = np.maximum(pitch, np.float32(0.0), out=planes[lk[4]])
    lu *= np.float32(1.0 / up)
    planes[lk[5]] = lu
    ld = np.maximum(-pitch, np.float32(0.0), out=planes[lk[6]])
    ld *= np.float32(1.0 / down)
    planes[lk[7]] = ld
    follow = np.float32(c.lid_follow) * ld
    for r in c.blink.tolist():
        planes[r] += follow
    bs = bstart[:n] if dense else bstart[idx]
    bl = blen[:n] if dense else blen[idx]
    on = np.flatnonzero(tick - bs < bl)
    if on.size:
        ph = (tick - bs[on]) / bl[on]
        cl = c.closing
        closing = np.clip(ph / cl, 0.0, 1.0)
        opening = np.clip((ph - cl) / (1.0 - cl), 0.0, 1.0)
        lid = np.where(ph < cl, closing * closing * (3.0 - 2.0 * closing),
                       1.0 - opening * opening * (3.0 - 2.0 * opening))  # fmt: skip
        lid = np.where(ph >= 0.0, lid, 0.0).astype(np.float32)
        for r in c.blink.tolist():
            planes[r, on] += lid
    for r in c.clip.tolist():
        np.clip(planes[r], np.float32(0.0), np.float32(1.0), out=planes[r])
    eyes[:, :, 0] = yaw[:, None]
    eyes[:, :, 1] = pitch[:, None]


_KERNEL: Any = None


def _kernel() -> Any:
    """The compiled loop (numba, cached next to this module), built on first use."""
    global _KERNEL
    if _KERNEL is not None:
        return _KERNEL
    import numba as nb

    # exact float32: no fastmath contraction or reassociation (the numpy path's roundings);
    # no NaN or infinity can occur (finite inputs, clipped), which lets min/max vectorize
    @nb.njit(cache=True, nogil=True, error_model="numpy", fastmath={"nnan", "ninf", "nsz"})
    def kernel(base, idx, noise, sacc, gaze, bstart, blen, tick, t_start, t_ch, t_gain, look,
               blink, clip, limits, lid_follow, closing, planes, eyes):  # fmt: skip
        # rows first (the copy, then a noise row's terms and its clip), then one loop over
        # the characters for the eyes and the blinks; noise is (K, n) here
        n = idx.size
        ns = planes.shape[0]
        f0 = np.float32(0.0)
        f1 = np.float32(1.0)
        dense = n == 0 or idx[n - 1] == n - 1  # slots 0 .. n - 1: contiguous rows
        for k in range(ns):
            if k == blink[0] or k == blink[1]:
                continue  # written by the character loop
            row = planes[k]
            brow = base[k]
            if dense:  # an explicit loop: numba's slice assignment is several times slower
                for i in range(n):
                    row[i] = brow[i]
            else:
                for i in range(n):
                    row[i] = brow[idx[i]]
            a, b = t_start[k], t_start[k + 1]
            if a == b:
                continue
            for t in range(a, b):
                ch = noise[t_ch[t]]
                g = t_gain[t]
                for i in range(n):
                    row[i] += ch[i] * g
            for i in range(n):
                row[i] = min(max(row[i], f0), f1)
        ylim, up, down = limits[0], limits[1], limits[2]
        iy, iu, idn = np.float32(1.0 / ylim), np.float32(1.0 / up), np.float32(1.0 / down)
        fy, fu, fd = np.float32(ylim), np.float32(up), np.float32(down)
        follow = np.float32(lid_follow)
        b0, b1 = blink[0], blink[1]
        # the eyes: angles, then each eyeLook row in its own pass
        yaw = np.empty(n, np.float32)
        pitch = np.empty(n, np.float32)
        for i in range(n):
            s = idx[i]
            y = min(max(sacc[s, 0] + gaze[i, 0], -fy), fy)
            p = min(max(sacc[s, 1] + gaze[i, 1], -fd), fu)
            yaw[i] = y
            pitch[i] = p
            eyes[i, 0, 0] = y
            eyes[i, 1, 0] = y
            eyes[i, 0, 1] = p
            eyes[i, 1, 1] = p
        r0, r1, r2, r3 = planes[look[0]], planes[look[1]], planes[look[2]], planes[look[3]]
        r4, r5, r6, r7 = planes[look[4]], planes[look[5]], planes[look[6]], planes[look[7]]
        for i in range(n):
            v = max(yaw[i], f0) * iy
            r0[i] = v
            r1[i] = v
        for i in range(n):
            v = max(-yaw[i], f0) * iy
            r2[i] = v
            r3[i] = v
        for i in range(n):
            v = max(pitch[i], f0) * iu
            r4[i] = v
            r5[i] = v
        for i in range(n):
            v = max(-pitch[i], f0) * idn
            r6[i] = v
            r7[i] = v
        # the lids: the base and the downward look's share, then the blinks running
        for bk in (b0, b1):
            row = planes[bk]
            brow = base[bk]
            if dense:
                for i in range(n):
                    row[i] = brow[i] + follow * r6[i]
            else:
                for i in range(n):
                    row[i] = brow[idx[i]] + follow * r6[i]
        for i in range(n):
            s = idx[i]
            el = tick - bstart[s]
            if el < blen[s]:
                ph = el / blen[s]
                if ph < 0.0:
                    lid = 0.0
                elif ph < closing:
                    x = min(max(ph / closing, 0.0), 1.0)
                    lid = x * x * (3.0 - 2.0 * x)
                else:
                    x = min(max((ph - closing) / (1.0 - closing), 0.0), 1.0)
                    lid = 1.0 - x * x * (3.0 - 2.0 * x)
                lf = np.float32(lid)
                planes[b0, i] += lf
                planes[b1, i] += lf
        for bk in (b0, b1):
            row = planes[bk]
            for i in range(n):
                row[i] = min(max(row[i], f0), f1)

    _KERNEL = kernel
    return kernel


def compose_numba(c: ComposeConstants, base: NDArray[np.float32], idx: NDArray[np.int64],
                  noise: NDArray[np.float32], sacc: NDArray[np.float32],
                  gaze: NDArray[np.float32], bstart: NDArray[np.float64],
                  blen: NDArray[np.float64], tick: float, planes: NDArray[np.float32],
                  eyes: NDArray[np.float32]) -> None:  # fmt: skip
    """``compose_numpy``, compiled (same arguments, same results)."""
    _kernel()(base, idx, np.ascontiguousarray(noise.T, np.float32), sacc, gaze, bstart, blen,
              float(tick), c.term_start, c.term_ch_sorted, c.term_gain_sorted, c.look, c.blink,
              c.clip, c.limits, float(c.lid_follow), float(c.closing), planes, eyes)  # fmt: skip


def compose_backend(name: str, constants: ComposeConstants) -> ComposeFn:
    """The composition of backend ``name`` ("numpy" or "numba") bound to ``constants``."""
    fn = compose_numba if name == "numba" else compose_numpy

    def bound(*args: Any) -> None:
        fn(constants, *args)

    return bound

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


def _kernel() -> Any:
    """The compiled loop (``face.compiled``, numba; imported on first use)."""
    from posecast.engine.face.compiled import kernel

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


def warm(constants: ComposeConstants) -> None:
    """Compile the kernel now (into numba's cache), on two characters: a server does it at
    start, not in its first tick; the container image at build time."""
    base = np.zeros((52, 2), np.float32)
    compose_numba(constants, base, np.arange(2, dtype=np.int64), np.zeros((2, 4), np.float32),
                  np.zeros((2, 2), np.float32), np.zeros((2, 2), np.float32), np.zeros(2),
                  np.ones(2), 0.0, np.empty((52, 2), np.float32),
                  np.empty((2, 2, 2), np.float32))  # fmt: skip


def compose_backend(name: str, constants: ComposeConstants) -> ComposeFn:
    """The composition of backend ``name`` ("numpy" or "numba") bound to ``constants``
    (compiled first for "numba")."""
    if name == "numba":
        warm(constants)
    fn = compose_numba if name == "numba" else compose_numpy

    def bound(*args: Any) -> None:
        fn(constants, *args)

    return bound

"""Timed face behaviours as rows of arrays: expressions, speech tracks, gaze.

A row belongs to one character slot and is one of:

* an *expression* (faceLexeme, faceFacs, faceShift): a blendshape target ``(52,)`` times an
  envelope through up to ``KNOTS`` knots (tick, level), smoothstep between knots. Lexemes
  and AUs use the BML sync points ``start, attackPeak, ready, strokeStart, stroke,
  strokeEnd, relax, end`` with levels ``0, S, S, S, 1, S, S, 0`` (``SUSTAIN`` = S: the
  expression rises to S by attackPeak, peaks at the stroke, holds at S until relax, is gone
  at end); a faceShift rises from start to end and then holds (``persistent``) until the
  character's next faceShift replaces it (the old one fades out while the new one rises).
* a *track* (speech): ``(K, 52)`` weights, one per tick from its first tick (``speech.
  track``), added as they are; nothing before its first tick or after its last.
* a *gaze*: the eyes' yaw and pitch toward a target, in the head (radians): the eyes
  arrive first (a saccade of ``SACCADE_TIME``) while the head turns from start to ready,
  so the eyes' angle in the head is ``eye_env * target - head_env * head`` (``head``: the
  part of the turn the body's gaze makes, ``gesture.procedural.aim_spine``); from relax to
  end both return. gazeShift rows are persistent like faceShift.

Any row can be stopped (``interrupt``): its contribution fades to 0 over a given time.
Per tick ``sample`` evaluates every active row at once (arrays over rows, no Python loop
over rows) and sums them per character.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from posecast.engine.face.units import NUM_SHAPES

__all__ = ["EXPRESSION", "GAZE", "KNOTS", "SACCADE_TIME", "SUSTAIN", "TRACK", "FaceLayers",
           "LayerSample"]  # fmt: skip

KNOTS = 8
SUSTAIN = 0.85
#: Eye movement toward a gaze target, seconds (a 20-30 degree saccade lasts 60-90 ms:
#: duration ~ 21 ms + 2.2 ms per degree, the "main sequence", as in Lee, Badler & Badler
#: 2002, "Eyes alive").
SACCADE_TIME = 0.08
EXPRESSION, TRACK, GAZE = 0, 1, 2
#: Levels of a lexeme's / AU's knots (the eight sync points, see the module docstring).
LEXEME_LEVELS = (0.0, SUSTAIN, SUSTAIN, SUSTAIN, 1.0, SUSTAIN, SUSTAIN, 0.0)


@dataclass
class LayerSample:
    """What the rows give at one tick.

    Attributes:
        slots: ``(m,)`` int64 distinct slots with expression or track rows, ascending.
        weights: ``(m, 52)`` float32 their summed blendshape weights.
        gaze_slots: ``(g,)`` int64 distinct slots with gaze rows, ascending.
        gaze: ``(g, 2)`` float32 summed eye yaw (+ toward the character's left) and pitch
            (+ up), radians, in the head.
        speaking: ``(s,)`` int64 slots with a speech track running.
    """

    slots: NDArray[np.int64]
    weights: NDArray[np.float32]
    gaze_slots: NDArray[np.int64]
    gaze: NDArray[np.float32]
    speaking: NDArray[np.int64]


_NO = np.zeros(0, np.int64)
_EMPTY = LayerSample(_NO, np.zeros((0, NUM_SHAPES), np.float32), _NO, np.zeros((0, 2), np.float32),
                     _NO)  # fmt: skip
for _a in (_NO, _EMPTY.weights, _EMPTY.gaze):
    _a.setflags(write=False)


def _smooth(x: NDArray[np.float64]) -> NDArray[np.float64]:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


class FaceLayers:
    """The rows (see the module docstring). Ticks are floats (a knot may lie between
    ticks); ``capacity`` grows as needed."""

    def __init__(self, capacity: int = 64) -> None:
        n = max(1, capacity)
        self.used = np.zeros(n, bool)
        self.slot = np.zeros(n, np.int64)
        self.kind = np.zeros(n, np.int8)
        self.nk = np.zeros(n, np.int64)
        self.kt = np.full((n, KNOTS), np.inf)
        self.kl = np.zeros((n, KNOTS))
        self.persistent = np.zeros(n, bool)
        self.stop0 = np.full(n, np.inf)
        self.stop1 = np.full(n, np.inf)
        self.target = np.zeros((n, NUM_SHAPES), np.float32)
        self.gaze = np.zeros((n, 4), np.float32)  # eye yaw, eye pitch, head yaw, head pitch
        self.toff = np.zeros(n, np.int64)
        self.tlen = np.zeros(n, np.int64)
        self.gen = np.zeros(n, np.int64)  # counts the uses of each row
        self._track_of: dict[int, NDArray[np.float32]] = {}  # row -> its track
        self._bank = np.zeros((0, NUM_SHAPES), np.float32)
        self._bank_dirty = False

    @property
    def capacity(self) -> int:
        return int(self.used.size)

    def _grow(self) -> None:
        n = self.capacity * 2
        for name in ("used", "slot", "kind", "nk", "kt", "kl", "persistent", "stop0", "stop1",
                     "target", "gaze", "toff", "tlen", "gen"):  # fmt: skip
            a = getattr(self, name)
            b = np.zeros((n, *a.shape[1:]), a.dtype)
            if name in ("kt", "stop0", "stop1"):
                b[:] = np.inf
            b[: a.shape[0]] = a
            setattr(self, name, b)

    def _row(self, slot: int, kind: int) -> int:
        free = np.flatnonzero(~self.used)
        if free.size == 0:
            self._grow()
            free = np.flatnonzero(~self.used)
        r = int(free[0])
        self.used[r] = True
        self.gen[r] += 1
        self.slot[r] = slot
        self.kind[r] = kind
        self.nk[r] = 0
        self.kt[r] = np.inf
        self.kl[r] = 0.0
        self.persistent[r] = False
        self.stop0[r] = self.stop1[r] = np.inf
        self.target[r] = 0.0
        self.gaze[r] = 0.0
        return r

    # ------------------------------------------------------------------ adding rows
    def add_expression(self, slot: int, target: NDArray[np.floating], knots: NDArray[np.floating],
                       levels: NDArray[np.floating], persistent: bool = False) -> int:  # fmt: skip
        """An expression row: ``target (52,)`` weights times the envelope through
        ``knots (k,)`` ticks (non-decreasing, k <= ``KNOTS``) at ``levels (k,)``. A
        persistent row replaces the slot's earlier persistent expression (which fades out
        from this one's first knot to its last). Returns the row."""
        kt = np.maximum.accumulate(np.asarray(knots, np.float64))
        k = kt.size
        if not 1 <= k <= KNOTS or np.asarray(levels).shape != (k,):
            raise ValueError(f"an expression needs 1..{KNOTS} knots and as many levels")
        if persistent:
            self._replace(slot, EXPRESSION, float(kt[0]), float(kt[-1]))
        r = self._row(slot, EXPRESSION)
        self.nk[r] = k
        self.kt[r, :k] = kt
        self.kl[r, :k] = levels
        self.persistent[r] = persistent
        self.target[r] = np.asarray(target, np.float32)
        return r

    def add_track(self, slot: int, weights: NDArray[np.floating], first_tick: int) -> int:
        """A track row: ``weights (K, 52)``, the first at tick ``first_tick``."""
        w = np.ascontiguousarray(weights, np.float32)
        if w.ndim != 2 or w.shape[1] != NUM_SHAPES or w.shape[0] < 1:
            raise ValueError(f"a track must have shape (K, {NUM_SHAPES}), got {w.shape}")
        r = self._row(slot, TRACK)
        self.nk[r] = 2
        self.kt[r, :2] = (first_tick, first_tick + w.shape[0] - 1)
        self._track_of[r] = w
        self.tlen[r] = w.shape[0]
        self._bank_dirty = True
        return r

    def add_gaze(self, slot: int, eye: tuple[float, float], head: tuple[float, float],
                 knots: tuple[float, float, float, float], rate: float,
                 persistent: bool = False) -> int:  # fmt: skip
        """A gaze row: eyes toward ``eye`` (yaw, pitch) radians in the head's rest frame,
        the head turning ``head`` (yaw, pitch) of it; ``knots`` start, ready, relax, end
        ticks (a persistent row: start, ready only matter); ``rate`` ticks per second."""
        kt = np.maximum.accumulate(np.asarray(knots, np.float64))
        if persistent:
            self._replace(slot, GAZE, float(kt[0]), float(kt[1]))
            kt[2:] = np.inf  # held until replaced
        r = self._row(slot, GAZE)
        self.nk[r] = 4
        self.kt[r, :4] = kt
        self.kl[r, 0] = SACCADE_TIME * rate  # the saccade's length in ticks
        self.persistent[r] = persistent
        self.gaze[r] = (eye[0], eye[1], head[0], head[1])
        return r

    def _replace(self, slot: int, kind: int, t0: float, t1: float) -> None:
        old = np.flatnonzero(
            self.used & self.persistent & (self.slot == slot) & (self.kind == kind)
        )
        for r in old.tolist():
            self.persistent[r] = False
            self.stop0[r] = min(self.stop0[r], t0)
            self.stop1[r] = min(self.stop1[r], max(t1, t0 + 1.0))

    def handle(self, row: int) -> tuple[int, int]:
        """``(row, use)``: names this use of ``row`` (for ``interrupt`` after it may have
        been freed and reused)."""
        return row, int(self.gen[row])

    def interrupt(self, row: int, tick: float, fade: float, use: int | None = None) -> None:
        """Fade ``row`` out from ``tick`` over ``fade`` ticks (at least one); nothing if it
        is free, or ``use`` is given and the row has been reused since."""
        if self.used[row] and (use is None or self.gen[row] == use):
            self.persistent[row] = False
            self.stop0[row] = min(self.stop0[row], tick)
            self.stop1[row] = min(self.stop1[row], tick + max(fade, 1.0))

    def remove_slot(self, slot: int) -> None:
        """Drop every row of ``slot`` (its character left)."""
        self.used[self.slot == slot] = False

    def rows_of(self, slot: int) -> NDArray[np.int64]:
        return np.flatnonzero(self.used & (self.slot == slot))

    # ------------------------------------------------------------------ the tick
    def _finish(self, tick: float) -> None:
        last = self.kt[np.arange(self.capacity), np.maximum(self.nk - 1, 0)]
        ended = (last < tick) & ~self.persistent & np.isinf(self.stop1)
        done = self.used & (ended | (self.stop1 <= tick))
        self.used[done] = False

    def _bank_rebuild(self) -> None:
        """Concatenate the live tracks into one bank (after tracks were added)."""
        live = [r for r in np.flatnonzero(self.used & (self.kind == TRACK)).tolist()
                if r in self._track_of]  # fmt: skip
        self._track_of = {r: self._track_of[r] for r in live}
        off = 0
        for r in live:
            self.toff[r] = off
            off += self._track_of[r].shape[0]
        parts = [self._track_of[r] for r in live]
        self._bank = np.concatenate(parts) if parts else np.zeros((0, NUM_SHAPES), np.float32)
        self._bank_dirty = False

    def sample(self, tick: float) -> LayerSample:
        """Every row at ``tick`` (see ``LayerSample``); rows that have ended are freed."""
        if not self.used.any():  # nothing timed (the usual tick of most crowds)
            return _EMPTY
        if self._bank_dirty:
            self._bank_rebuild()
        self._finish(tick)
        act = np.flatnonzero(self.used & (self.kt[:, 0] <= tick))
        mult = np.ones(act.size)
        s0, s1 = self.stop0[act], self.stop1[act]
        stopping = tick >= s0
        if stopping.any():
            with np.errstate(invalid="ignore"):
                fade = np.clip((s1 - tick) / np.maximum(s1 - s0, 1e-9), 0.0, 1.0)
            mult = np.where(stopping, fade, 1.0)
        kind = self.kind[act]
        # expressions: the envelope through the knots
        e = act[kind == EXPRESSION]
        me = mult[kind == EXPRESSION]
        env = self._envelope(e, tick) * me
        t = act[kind == TRACK]
        mt = mult[kind == TRACK]
        pos = self.toff[t] + np.minimum((tick - self.kt[t, 0]).astype(np.int64), self.tlen[t] - 1)
        contrib = np.concatenate([env[:, None].astype(np.float32) * self.target[e],
                                  mt[:, None].astype(np.float32) * self._bank[pos]])  # fmt: skip
        slots, inv = np.unique(np.concatenate([self.slot[e], self.slot[t]]), return_inverse=True)
        w = np.zeros((slots.size, NUM_SHAPES), np.float32)
        if contrib.shape[0]:
            np.add.at(w, inv, contrib)
        g = act[kind == GAZE]
        gaze_slots, ginv = np.unique(self.slot[g], return_inverse=True)
        gaze = np.zeros((gaze_slots.size, 2), np.float32)
        if g.size:
            ge = self._gaze(g, tick) * mult[kind == GAZE][:, None]
            np.add.at(gaze, ginv, ge.astype(np.float32))
        return LayerSample(slots, w, gaze_slots, gaze, np.unique(self.slot[t]))

    def _envelope(self, rows: NDArray[np.int64], tick: float) -> NDArray[np.float64]:
        """``(r,)`` the envelope of expression ``rows`` at ``tick``."""
        if rows.size == 0:
            return np.zeros(0)
        kt, kl, nk = self.kt[rows], self.kl[rows], self.nk[rows]
        j = np.maximum((kt <= tick).sum(axis=1) - 1, 0)  # the knot at or before tick
        ar = np.arange(rows.size)
        after = j >= nk - 1  # past the last knot: its level (persistent rows hold it)
        j1 = np.minimum(j + 1, nk - 1)
        t0, t1 = kt[ar, j], kt[ar, j1]
        f = _smooth(np.where(t1 > t0, (tick - t0) / np.where(t1 > t0, t1 - t0, 1.0), 1.0))
        lv = kl[ar, j] + f * (kl[ar, j1] - kl[ar, j])
        return np.where(after, kl[ar, nk - 1], lv)

    def _gaze(self, rows: NDArray[np.int64], tick: float) -> NDArray[np.float64]:
        """``(r, 2)`` eye yaw and pitch in the head of gaze ``rows`` at ``tick``."""
        kt = self.kt[rows]
        start, ready, relax, end = kt[:, 0], kt[:, 1], kt[:, 2], kt[:, 3]
        holding = self.persistent[rows] | (tick < relax)
        with np.errstate(invalid="ignore"):
            up = _smooth((tick - start) / np.maximum(ready - start, 1e-9))
            down = 1.0 - _smooth((tick - relax) / np.maximum(end - relax, 1e-9))
            eye = np.clip((tick - start) / np.maximum(self.kl[rows, 0], 1e-9), 0.0, 1.0)
        head = np.where(holding, up, down)
        eye = np.where(holding, eye, head)
        g = self.gaze[rows].astype(np.float64)
        return eye[:, None] * g[:, :2] - head[:, None] * g[:, 2:]

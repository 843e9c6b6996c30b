"""Every character's face as arrays over slots, stepped all at once.

Per tick (``Face.step``), for the characters ``slots (n,)`` of the tick:

1. the emotional expression (``expressions``) is recomputed only for characters whose
   smoothed emotion changed since it was last computed, scaled by the character's
   *expressiveness* and its left / right sides by ``1 + asymmetry`` / ``1 - asymmetry``
   (drawn per character from its seed: mean ``ASYMMETRY_MEAN`` > 0, the left side more
   intense; Sackeim, Gur & Saucy 1978), and kept as ``(52, C)`` planes;
2. the timed face behaviours (``layers``: lexemes, AUs, shifts, speech tracks) are added;
3. micro-motion: Perlin noise (``core.noise``, the body's kernel) on ``NOISE_CHANNELS``
   signed channels (brows, lids, mouth corners, lips), ``NOISE_STD`` standard deviation;
4. eyes: small saccades around where the character looks (each character's next saccade
   drawn from its own stream: intervals ``SACCADE_MIN`` + exponential of mean
   ``SACCADE_MEAN``, magnitudes exponential of mean ``SACCADE_SIZE``, directions uniform;
   the statistical model of Lee, Badler & Badler 2002, "Eyes alive", with our parameters)
   plus the gaze rows, clipped to ``EYE_LIMITS``; the ``eyeLook*`` shapes follow them (1 at
   the limit), and the upper lid follows a downward look (``LID_FOLLOW``);
5. blinks: spontaneous blink rate 17 per minute at rest and 26 while speaking (Bentivoglio
   et al. 1997, "Analysis of blink rate patterns in normal subjects", Movement Disorders
   12(6): mean rates at rest and in conversation), times ``1 + BLINK_AROUSAL * activation``
   (ours: arousal raises the rate); a blink lasts ``BLINK_DURATION`` (0.2 s: within the
   100-400 ms of spontaneous blinks; Caffier, Erdmann & Ullsperger 2003, "Experimental
   evaluation of eye-blink parameters as a drowsiness measure", found blinks lengthen with
   drowsiness, so it is ``1 - BLINK_LENGTHEN * activation`` times that), a third of it closing
   and two thirds opening (the lid opens more slowly than it closes; VanderWerf et al. 2003,
   "Eyelid movements: behavioral studies of blinking in humans"). Intervals are
   ``BLINK_MIN_GAP`` + exponential, their mean matching the rate;
6. everything is clipped to [0, 1].

Randomness: one ``PCG64`` stream per character (``core.rng.Streams``), seeded from the
character's seed and ``FACE_SEED``, so the face never draws from the body's stream. The
tick is the clock. Python runs per character only when it is added.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core.noise import FRACTAL_STD
from posecast.engine.core.rng import Streams
from posecast.engine.face.compose import ComposeConstants, compose_backend
from posecast.engine.face.expressions import PROTOTYPE_AU, prototype_weights
from posecast.engine.face.layers import FaceLayers
from posecast.engine.face.units import ARKIT_INDEX, ARKIT_NAMES, AU_TO_ARKIT, NUM_AU, NUM_SHAPES
from posecast.engine.idle import kernels

__all__ = ["EYE_LIMITS", "Face", "FaceParams", "Faces"]

FACE_SEED = 0xFACE
BLINK_RATE_REST = 17.0  # per minute (Bentivoglio et al. 1997)
BLINK_RATE_SPEAKING = 26.0
BLINK_AROUSAL = 0.3
BLINK_DURATION = 0.2  # seconds
BLINK_LENGTHEN = 0.25
BLINK_CLOSING = 1.0 / 3.0
BLINK_MIN_GAP = 0.5  # seconds between blinks at least
SACCADE_MIN = 0.25
SACCADE_MEAN = 0.9
SACCADE_SIZE = np.radians(2.5)
SACCADE_MAX = np.radians(10.0)
#: Eye yaw (either way), pitch up, pitch down limits, radians; eyeLook* is 1 there.
EYE_LIMITS = (np.radians(30.0), np.radians(25.0), np.radians(30.0))
LID_FOLLOW = 0.35
ASYMMETRY_MEAN = 0.08
ASYMMETRY_SPREAD = 0.08
NOISE_STD = 0.04
#: Noise channels: (frequency Hz, {ARKit shape: gain}); negative gains move the opposite
#: shape (the final clip removes what goes below 0).
NOISE_CHANNELS: tuple[tuple[float, dict[str, float]], ...] = (
    (0.31, {"browInnerUp": 0.8, "browOuterUpLeft": 0.6, "browOuterUpRight": 0.6,
            "browDownLeft": -0.7, "browDownRight": -0.7}),
    (0.23, {"eyeSquintLeft": 0.6, "eyeSquintRight": 0.6, "eyeWideLeft": -0.5,
            "eyeWideRight": -0.5}),
    (0.17, {"mouthSmileLeft": 0.5, "mouthSmileRight": 0.5, "mouthFrownLeft": -0.4,
            "mouthFrownRight": -0.4}),
    (0.27, {"mouthPressLeft": 0.4, "mouthPressRight": 0.4, "mouthRollLower": -0.3,
            "mouthShrugLower": 0.3}),
)  # fmt: skip


def _noise_matrix() -> tuple[NDArray[np.int64], NDArray[np.float32], NDArray[np.float64]]:
    cols = sorted({ARKIT_INDEX[s] for _, g in NOISE_CHANNELS for s in g})
    m = np.zeros((len(NOISE_CHANNELS), len(cols)), np.float32)
    for k, (_, gains) in enumerate(NOISE_CHANNELS):
        for s, g in gains.items():
            m[k, cols.index(ARKIT_INDEX[s])] = g
    freq = np.array([f for f, _ in NOISE_CHANNELS])
    return np.array(cols, np.int64), m, freq


_NOISE_COLS, _NOISE_MAP, _NOISE_FREQ = _noise_matrix()
_NOISE_ROWS: tuple[int, ...] = tuple(int(c) for c in _NOISE_COLS)
#: (shape row, noise channel, gain) of every non-zero gain
_NOISE_TERMS: tuple[tuple[int, int, np.float32], ...] = tuple(
    (int(_NOISE_COLS[j]), k, np.float32(_NOISE_MAP[k, j]))
    for k in range(_NOISE_MAP.shape[0])
    for j in range(_NOISE_MAP.shape[1])
    if _NOISE_MAP[k, j]
)
_BLINK = (ARKIT_INDEX["eyeBlinkLeft"], ARKIT_INDEX["eyeBlinkRight"])
#: rows something is added to each tick (the eyeLook rows are set, within [0, 1])
_CLIP_ROWS: tuple[int, ...] = tuple(sorted({*_NOISE_ROWS, *_BLINK}))
_LOOK_ROWS = ("eyeLookOutLeft", "eyeLookInRight", "eyeLookInLeft", "eyeLookOutRight",
              "eyeLookUpLeft", "eyeLookUpRight", "eyeLookDownLeft", "eyeLookDownRight")  # fmt: skip
_CONSTANTS = ComposeConstants(
    term_row=np.array([t[0] for t in _NOISE_TERMS], np.int64),
    term_channel=np.array([t[1] for t in _NOISE_TERMS], np.int64),
    term_gain=np.array([t[2] for t in _NOISE_TERMS], np.float32),
    look=np.array([ARKIT_INDEX[k] for k in _LOOK_ROWS], np.int64),
    blink=np.array(_BLINK, np.int64),
    clip=np.array(_CLIP_ROWS, np.int64),
    limits=np.array(EYE_LIMITS, np.float64),
    lid_follow=LID_FOLLOW,
    closing=BLINK_CLOSING,
)
# each side's prototypes: the AUs of one side only, mapped (the asymmetry scales them)
_PROTO_L = (np.where(np.arange(2 * NUM_AU) < NUM_AU, PROTOTYPE_AU, 0.0) @ AU_TO_ARKIT).astype(
    np.float32)  # fmt: skip
_PROTO_R = (np.where(np.arange(2 * NUM_AU) >= NUM_AU, PROTOTYPE_AU, 0.0) @ AU_TO_ARKIT).astype(
    np.float32)  # fmt: skip


@dataclass
class FaceParams:
    """A character's face settings: ``expressiveness`` scales its emotional expression
    (0 = none, 1 = the prototypes, up to 2); ``asymmetry`` in [-0.5, 0.5] (None: drawn
    from its seed); ``blink_rate`` scales its blink rate (0.2 .. 3)."""

    expressiveness: float = 1.0
    asymmetry: float | None = None
    blink_rate: float = 1.0

    def check(self) -> None:
        if not 0.0 <= self.expressiveness <= 2.0:
            raise ValueError(f"expressiveness must lie in [0, 2], got {self.expressiveness}")
        if self.asymmetry is not None and not -0.5 <= self.asymmetry <= 0.5:
            raise ValueError(f"asymmetry must lie in [-0.5, 0.5], got {self.asymmetry}")
        if not 0.2 <= self.blink_rate <= 3.0:
            raise ValueError(f"blink_rate must lie in [0.2, 3], got {self.blink_rate}")


@dataclass
class Faces:
    """The crowd's faces at one tick.

    Attributes:
        tick: the tick number.
        slots: ``(N,)`` int64 slots, ascending (those of the tick's ``Poses``).
        planes: ``(52, N)`` float32 ARKit weights in [0, 1], one row per shape of
            ``units.ARKIT_NAMES`` (component planes: what the encoders read).
        eyes: ``(N, 2, 2)`` float32 left and right eye (yaw, pitch) in the head, radians:
            yaw about +Y (+ toward the character's left), pitch + up.
    """

    tick: int
    slots: NDArray[np.int64]
    planes: NDArray[np.float32]
    eyes: NDArray[np.float32]

    @property
    def weights(self) -> NDArray[np.float32]:
        """``(N, 52)`` float32 (a view of ``planes``)."""
        return self.planes.T

    def named(self, row: int) -> dict[str, float]:
        """The weights of the character in row ``row`` by ARKit name."""
        col = self.planes[:, row].tolist()
        return dict(zip(ARKIT_NAMES, col, strict=True))


class Face:
    """All characters' faces by slot (see the module docstring).

    Args:
        tick_rate: ticks per second.
        capacity: slots allocated at first (grown as needed).
        backend: the noise kernel's backend (``idle.kernels``: auto, numpy, numba).
        wide_vectors: the compiled kernels' vector width choice (``kernels.backend``): must
            be the body's, since the process compiles them once.
    """

    def __init__(self, tick_rate: float = 30.0, capacity: int = 16, backend: str = "auto",
                 wide_vectors: bool = True) -> None:  # fmt: skip
        self.tick_rate = float(tick_rate)
        self.kernels = kernels.backend(backend, wide_vectors=wide_vectors)
        self._compose = compose_backend(self.kernels.name, _CONSTANTS)
        self.layers = FaceLayers()
        self.last: Faces | None = None  # the last step's output
        self._ones = np.ones(0)
        n = max(1, capacity)
        self.capacity = n
        self._alloc(n)

    #: Per-slot arrays of a face (``base`` has the slot on its second axis).
    SLOT_ARRAYS = ("expressiveness", "asymmetry", "blink_scale", "base", "noise_phase",
                   "noise_amp", "blink_start", "blink_len", "next_blink", "next_saccade",
                   "saccade", "speaking")  # fmt: skip

    def _alloc(self, n: int) -> None:
        kn = len(NOISE_CHANNELS)
        self.active = np.zeros(n, bool)
        self.expressiveness = np.ones(n, np.float32)
        self.asymmetry = np.zeros(n, np.float32)
        self.blink_scale = np.ones(n)
        self.base = np.zeros((NUM_SHAPES, n), np.float32)
        self.seen = np.full((n, 2), np.nan)
        self.noise_phase = np.zeros((n, kn))
        self.noise_amp = np.zeros((n, kn))
        self.blink_start = np.full(n, -1e9)
        self.blink_len = np.ones(n)
        self.next_blink = np.zeros(n, np.int64)
        self.next_saccade = np.zeros(n, np.int64)
        self.saccade = np.zeros((n, 2), np.float32)
        self.speaking = np.zeros(n, bool)
        self.streams = Streams.empty(n)

    def _grow(self, need: int) -> None:
        n = self.capacity
        while n <= need:
            n *= 2
        old = {k: getattr(self, k) for k in ("active", "seen", *self.SLOT_ARRAYS)}
        streams = self.streams
        self._alloc(n)
        for k, a in old.items():
            b = getattr(self, k)
            if k == "base":
                b[:, : a.shape[1]] = a
            else:
                b[: a.shape[0]] = a
        streams.grow(n)
        self.streams = streams
        self.capacity = n

    # ------------------------------------------------------------------ characters
    def add(self, slot: int, seed: int, tick: int = 0, params: FaceParams | None = None) -> None:
        """Give the character in ``slot`` a face (seeded by ``seed``, starting at ``tick``)."""
        if slot >= self.capacity:
            self._grow(slot)
        p = params or FaceParams()
        p.check()
        rng = np.random.default_rng([int(seed) & 0xFFFFFFFFFFFF, FACE_SEED])
        asym = float(np.clip(rng.normal(ASYMMETRY_MEAN, ASYMMETRY_SPREAD), -0.5, 0.5))
        self.active[slot] = True
        self.expressiveness[slot] = p.expressiveness
        self.asymmetry[slot] = asym if p.asymmetry is None else p.asymmetry
        self.blink_scale[slot] = p.blink_rate
        self.seen[slot] = np.nan
        self.base[:, slot] = 0.0
        self.noise_phase[slot] = rng.uniform(0.0, 1.0e4, size=len(NOISE_CHANNELS))
        self.noise_amp[slot] = NOISE_STD / FRACTAL_STD
        self.blink_start[slot] = -1e9
        mean = 60.0 / BLINK_RATE_REST / p.blink_rate
        self.next_blink[slot] = tick + int(rng.uniform(0.0, mean) * self.tick_rate) + 1
        self.next_saccade[slot] = tick + int(rng.uniform(0.0, SACCADE_MEAN) * self.tick_rate) + 1
        self.saccade[slot] = 0.0
        self.speaking[slot] = False
        self.layers.remove_slot(slot)
        self.streams.load(slot, rng)

    def set_params(self, slot: int, params: FaceParams) -> None:
        params.check()
        self.expressiveness[slot] = params.expressiveness
        if params.asymmetry is not None:
            self.asymmetry[slot] = params.asymmetry
        self.blink_scale[slot] = params.blink_rate
        self.seen[slot] = np.nan

    def remove(self, slot: int) -> None:
        self.active[slot] = False
        self.layers.remove_slot(slot)

    def export_slot(self, slot: int) -> dict[str, NDArray[Any]]:
        """The face of ``slot`` as arrays (its rows, its generator), for
        :meth:`import_slot`; the face layers (BML) are not included."""
        out = {k: np.array(getattr(self, k)[:, slot] if k == "base" else getattr(self, k)[slot],
                           copy=True) for k in self.SLOT_ARRAYS}  # fmt: skip
        for f in self.streams.__dataclass_fields__:
            out[f"streams.{f}"] = np.array(getattr(self.streams, f)[slot], copy=True)
        return out

    def import_slot(self, slot: int, arrays: dict[str, NDArray[Any]], shift: int) -> None:
        """Give ``slot`` the face of an :meth:`export_slot`, ``shift`` ticks later on this
        face's clock than on the exporter's (its blink and saccade times and noise phases
        move with it).

        Raises:
            KeyError: an array is missing; ValueError: one has another shape.
        """
        if slot >= self.capacity:
            self._grow(slot)
        rows = {k: np.asarray(arrays[k]) for k in self.SLOT_ARRAYS}
        rows.update({f"streams.{f}": np.asarray(arrays[f"streams.{f}"])
                     for f in self.streams.__dataclass_fields__})  # fmt: skip
        for k, v in rows.items():
            cur = getattr(self.streams, k[8:]) if k.startswith("streams.") else getattr(self, k)
            want = cur.shape[:1] if k == "base" else cur.shape[1:]
            if v.shape != want:
                raise ValueError(f"face {k}: shape {v.shape}, expected {want}")
        for k in self.SLOT_ARRAYS:
            if k == "base":
                self.base[:, slot] = rows[k]
            else:
                getattr(self, k)[slot] = rows[k]
        for f in self.streams.__dataclass_fields__:
            getattr(self.streams, f)[slot] = rows[f"streams.{f}"]
        self.blink_start[slot] += shift
        self.next_blink[slot] += shift
        self.next_saccade[slot] += shift
        self.noise_phase[slot] -= (
            shift / self.tick_rate * np.asarray(_NOISE_FREQ, np.float32).astype(np.float64)
        )
        self.active[slot] = True
        self.seen[slot] = np.nan
        self.layers.remove_slot(slot)

    # ------------------------------------------------------------------ the tick
    def step(self, tick: int, slots: NDArray[np.int64], emotion: NDArray[np.float64]) -> Faces:
        """Every face of ``slots (n,)`` (ascending) at ``tick``; ``emotion (C, 2)`` float64
        the crowd's smoothed emotions by slot (``Crowd.emotion``)."""
        n = slots.size
        rows: slice | NDArray[np.int64] = slice(0, n) if n == 0 or slots[-1] == n - 1 else slots
        self._expressions(slots, rows, emotion)
        ls = self.layers.sample(float(tick))
        self.speaking[rows] = False
        if ls.speaking.size:
            self.speaking[ls.speaking] = True
        self._draw_saccades(tick, slots, rows)
        self._draw_blinks(tick, slots, rows, emotion)
        noise = self._noise_values(tick, rows, n)
        gaze = np.zeros((n, 2), np.float32)
        gp = _positions(slots, ls.gaze_slots)
        if gp.size:
            gaze[gp[0]] += ls.gaze[gp[1]]
        planes = np.empty((NUM_SHAPES, n), np.float32)
        eyes = np.empty((n, 2, 2), np.float32)
        idx = np.ascontiguousarray(slots, np.int64)
        self._compose(self.base, idx, noise, self.saccade, gaze, self.blink_start,
                      self.blink_len, float(tick), planes, eyes)  # fmt: skip
        # the timed behaviours, then their columns clipped (the rest is within [0, 1])
        pos = _positions(slots, ls.slots)
        if pos.size:
            planes[:, pos[0]] = np.clip(planes[:, pos[0]] + ls.weights[pos[1]].T, 0.0, 1.0)
        self.last = Faces(tick, slots, planes, eyes)
        return self.last

    def of(self, slot: int) -> dict[str, object] | None:
        """The last output of the character in ``slot``: ``{"weights": {ARKit name:
        weight}, "eyes": [[yaw, pitch] left, right]}``, or None (not stepped yet)."""
        f = self.last
        if f is None or f.slots.size == 0:
            return None
        row = int(np.searchsorted(f.slots, slot))
        if row >= f.slots.size or f.slots[row] != slot:
            return None
        return {"weights": f.named(row), "eyes": f.eyes[row].tolist()}

    def _expressions(self, slots: NDArray[np.int64], rows: slice | NDArray[np.int64],
                     emotion: NDArray[np.float64]) -> None:  # fmt: skip
        emo = emotion[rows]
        seen = self.seen[rows]
        stale = (emo[:, 0] != seen[:, 0]) | (emo[:, 1] != seen[:, 1])
        if not stale.any():
            return
        s = slots[stale]
        e = emo[stale]
        w = prototype_weights(e)
        k = self.expressiveness[s][:, None]
        a = self.asymmetry[s][:, None]
        base = k * ((1.0 + a) * (w @ _PROTO_L) + (1.0 - a) * (w @ _PROTO_R))
        self.base[:, s] = np.clip(base, 0.0, 1.0).T
        self.seen[s] = e

    def _noise_values(self, tick: int, rows: slice | NDArray[np.int64], n: int
                      ) -> NDArray[np.float32]:  # fmt: skip
        """``(n, K)`` float32 the noise channels of the tick's characters."""
        out = np.empty((n, len(NOISE_CHANNELS)), np.float32)
        if n:
            if self._ones.size != n:
                self._ones = np.ones(n)
            phase, amp = self.noise_phase[rows], self.noise_amp[rows]
            self.kernels.noise_coefficients(tick / self.tick_rate, _NOISE_FREQ, self._ones,
                                            phase, amp, out)  # fmt: skip
        return out

    def _draw_saccades(self, tick: int, slots: NDArray[np.int64],
                       rows: slice | NDArray[np.int64]) -> None:  # fmt: skip
        due = slots[self.next_saccade[rows] <= tick]
        if due.size == 0:
            return
        # one 64-bit draw: three 21-bit uniforms (size, direction, interval)
        bits = self.streams.uint64(due)
        scale = 1.0 / float(1 << 21)
        u, v, w = (((bits >> np.uint64(21 * i)) & np.uint64(0x1FFFFF)).astype(np.float64)
                   * scale for i in range(3))  # fmt: skip
        size = np.minimum(-np.log1p(-u) * SACCADE_SIZE, SACCADE_MAX)
        ang = 2.0 * np.pi * v
        self.saccade[due, 0] = size * np.cos(ang)
        self.saccade[due, 1] = size * np.sin(ang)
        gap = SACCADE_MIN - np.log1p(-w) * SACCADE_MEAN
        self.next_saccade[due] = tick + np.maximum(1, np.rint(gap * self.tick_rate)).astype(
            np.int64)  # fmt: skip

    def _draw_blinks(self, tick: int, slots: NDArray[np.int64], rows: slice | NDArray[np.int64],
                     emotion: NDArray[np.float64]) -> None:  # fmt: skip
        due = slots[self.next_blink[rows] <= tick]
        if due.size == 0:
            return
        act = emotion[due, 1]
        rate = np.where(self.speaking[due], BLINK_RATE_SPEAKING, BLINK_RATE_REST)
        rate = rate * np.maximum(1.0 + BLINK_AROUSAL * act, 0.1) * self.blink_scale[due]
        mean = 60.0 / rate
        u = self.streams.random(due)
        gap = BLINK_MIN_GAP - np.log1p(-u) * np.maximum(mean - BLINK_MIN_GAP, 0.05)
        self.blink_start[due] = tick
        self.blink_len[due] = BLINK_DURATION * (1.0 - BLINK_LENGTHEN * act) * self.tick_rate
        self.next_blink[due] = tick + np.maximum(1, np.rint(gap * self.tick_rate)).astype(np.int64)


def _positions(slots: NDArray[np.int64], want: NDArray[np.int64]) -> NDArray[np.int64]:
    """``(2, m)``: row in ``slots (n,)`` and index in ``want`` of each slot of ``want``
    that is among ``slots`` (both ascending)."""
    if want.size == 0 or slots.size == 0:
        return np.zeros((2, 0), np.int64)
    p = np.minimum(np.searchsorted(slots, want), slots.size - 1)
    ok = slots[p] == want
    return np.stack([p[ok], np.flatnonzero(ok)])

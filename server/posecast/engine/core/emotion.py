"""The emotional state of a character: a point on the activation-evaluation disc.

The paper (section 3.3, equation 1) represents an emotional state as ``e = [e_e, e_a]``
with ``-1 <= e_e, e_a <= 1`` and ``sqrt(e_e**2 + e_a**2) <= 1``: evaluation (negative to
positive, the x axis) and activation (passive to active, the y axis). Everywhere in posecast
a point is ``(e, a)`` in that order, float, dimensionless; arrays of points are ``(N, 2)``
with column 0 evaluation and column 1 activation; an interval is ``[e_min, e_max, a_min,
a_max]``, the order of ``MotionDB.clip_emotion_start`` / ``clip_emotion_end``.

Discrete emotions on the disc
-----------------------------
Layout: Russell's circumplex (Russell 1980, "A circumplex model of affect"): each emotion
word sits at an angle, measured counter-clockwise from the positive-evaluation axis, so
pleasure is 0 deg, excitement 45, arousal 90, distress 135, displeasure 180, depression 225,
sleepiness 270 and relaxation 315 (Russell's eight reference directions). FEELTRACE (Cowie et
al. 2000, the paper's reference [9]) uses the same activation-evaluation circle.

An emotion's angle is ``atan2(arousal, pleasure)`` of its published pleasure-arousal
coordinates, the dominance coordinate dropped:

* ``RM77``: Russell & Mehrabian (1977), "Evidence for a three-factor theory of emotions",
  PAD ratings of emotion terms (angry, disgusted, fearful, happy, sad, surprised,
  interested), as commonly tabulated from that paper.
* ``ALMA``: Gebhard (2005), "ALMA - a layered model of affect", table 1, the PAD
  placement of the OCC emotions (Ortony, Clore & Collins 1988) derived from Mehrabian.
* ``R80``: one of Russell's eight reference directions above; ``bored`` lies midway between
  depression (225) and sleepiness (270), our choice.
* ``= x``: a synonym placed at the angle of emotion ``x``.

The emotion's intensity in [0, 1] is the radius. Several emotions with intensities combine
as the intensity-weighted vector sum of their unit directions, clamped to the unit disc
(``emotions_to_disc``): two emotions 90 deg apart at intensity 0.5 give a point of radius
0.71 between them; opposite emotions cancel; emotions in the same direction add up until the
rim. ``neutral`` is accepted and contributes nothing.

Table (angle in degrees; vocabularies: big6 = Ekman's six, occ = the 22 OCC emotions as
EmotionML's occ-categories name them, ALMA = also in ALMA, everyday = EmotionML
everyday-categories)::

    name             angle  vocabularies    source
    anger            130.8  big6 occ        RM77/ALMA (-0.51, 0.59)
    disgust          149.7  big6            RM77 (-0.60, 0.35)
    fear             136.8  big6 occ        RM77/ALMA (-0.64, 0.60)
    happiness         32.2  big6            RM77 (0.81, 0.51)
    sadness          203.2  big6            RM77 (-0.63, -0.27)
    surprise          59.2  big6            RM77 (0.40, 0.67)
    admiration        31.0  occ             ALMA (0.50, 0.30)
    disappointment   161.6  occ             ALMA (-0.30, 0.10)
    disliking        153.4  ALMA            ALMA (-0.40, 0.20)
    distress         206.6  occ             ALMA (-0.40, -0.20)
    fears-confirmed  211.0  occ             ALMA (-0.50, -0.30)
    gloating         315.0  occ             ALMA (0.30, -0.30)
    gratification     39.8  occ             ALMA (0.60, 0.50)
    gratitude         26.6  occ             ALMA (0.40, 0.20)
    happy-for         26.6  occ             ALMA (0.40, 0.20)
    hate             135.0  occ             ALMA (-0.60, 0.60)
    hope              45.0  occ             ALMA (0.20, 0.20)
    joy               26.6  occ             ALMA (0.40, 0.20)
    liking            21.8  ALMA            ALMA (0.40, 0.16)
    love              18.4  occ             ALMA (0.30, 0.10)
    pity             206.6  occ             ALMA (-0.40, -0.20)
    pride             36.9  occ             ALMA (0.40, 0.30)
    relief           303.7  occ             ALMA (0.20, -0.30)
    remorse          161.6  occ             ALMA (-0.30, 0.10)
    reproach         198.4  occ             ALMA (-0.30, -0.10)
    resentment       236.3  occ             ALMA (-0.20, -0.30)
    satisfaction     326.3  occ             ALMA (0.30, -0.20)
    shame            161.6  occ             ALMA (-0.30, 0.10)
    affectionate      21.8  everyday        = liking
    afraid           136.8  everyday        = fear
    amused            26.6  everyday        = joy
    angry            130.8  everyday        = anger
    bored            247.5  everyday        R80 (between depression and sleepiness)
    confident         36.9  everyday        = pride
    content          326.3  everyday        = satisfaction
    disappointed     161.6  everyday        = disappointment
    excited           45.0  everyday        R80 (excitement)
    happy             32.2  everyday        = happiness
    interested        38.6  everyday        RM77 (0.64, 0.51)
    loving            18.4  everyday        = love
    pleased            0.0  everyday        R80 (pleasure)
    relaxed          315.0  everyday        R80 (relaxation)
    sad              203.2  everyday        = sadness
    satisfied        326.3  everyday        = satisfaction
    worried          136.8  everyday        = fear (OCC's prospect-based fear)

Names are matched case-insensitively, with ``_`` or a space read as ``-`` ("Happy_For" is
``happy-for``).

Bandai motion styles on the disc
--------------------------------
``STYLES`` places the 15 styles of the Bandai-Namco dataset-1 so the database manifest can
label their clips with emotion intervals (section 3.3.1) and a gesture can pick the style
nearest the current emotion (``nearest_style``). Each style has a point and a box of
half-width 0.12 (0.15 for ``normal``) around it; no two boxes overlap. Reasoning:

* ``normal`` (0, 0): the neutral style, the centre of the disc.
* ``happy``, ``sad``, ``angry``: at the angle of happiness, sadness and anger, radius 0.8
  (acted, clearly recognisable but not extreme).
* ``proud``: at the angle of pride, radius 0.45 (positive, moderately active).
* ``not-confident`` (-0.40, -0.20): hesitant, small, slumped movement: the direction of
  distress, weaker than sad.
* ``tired`` (-0.15, -0.75): Russell's sleepiness direction, slightly unpleasant.
* ``active`` (0.25, 0.80): energetic, large, fast movement: high activation, mildly positive.
* ``childish`` (0.50, 0.72): playful exuberance: between excitement and happiness.
* ``musical`` (0.65, 0.12): rhythmic, theatrical, pleasant, moderately lively.
* ``masculinity`` (0.10, 0.30): broad, forceful but emotionally neutral: slightly raised
  activation only (the dominance a PAD model would give it has no axis here).
* ``feminine`` (0.30, -0.10): soft, graceful: mildly positive, slightly calm.
* ``old`` (0.10, -0.55): slow and careful: low activation, neutral evaluation.
* ``giant`` (-0.10, -0.30): heavy, slow, lumbering: low activation, neutral evaluation,
  above ``old``.
* ``chimpira`` (-0.25, 0.40) (Japanese for a small-time thug): swaggering, provocative:
  negative and active, a milder neighbour of angry.

All functions are pure numpy: arrays in, arrays out.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, overload

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

# --------------------------------------------------------------------------- placements
#: (pleasure, arousal) coordinates of the sourced emotions, see the module docstring.
_PAD_SOURCES: dict[str, tuple[float, float]] = {
    # Russell & Mehrabian 1977 (Ekman's six, and "interested")
    "anger": (-0.51, 0.59),
    "disgust": (-0.60, 0.35),
    "fear": (-0.64, 0.60),
    "happiness": (0.81, 0.51),
    "sadness": (-0.63, -0.27),
    "surprise": (0.40, 0.67),
    "interested": (0.64, 0.51),
    # Gebhard 2005 (ALMA), the OCC emotions
    "admiration": (0.50, 0.30),
    "disappointment": (-0.30, 0.10),
    "disliking": (-0.40, 0.20),
    "distress": (-0.40, -0.20),
    "fears-confirmed": (-0.50, -0.30),
    "gloating": (0.30, -0.30),
    "gratification": (0.60, 0.50),
    "gratitude": (0.40, 0.20),
    "happy-for": (0.40, 0.20),
    "hate": (-0.60, 0.60),
    "hope": (0.20, 0.20),
    "joy": (0.40, 0.20),
    "liking": (0.40, 0.16),
    "love": (0.30, 0.10),
    "pity": (-0.40, -0.20),
    "pride": (0.40, 0.30),
    "relief": (0.20, -0.30),
    "remorse": (-0.30, 0.10),
    "reproach": (-0.30, -0.10),
    "resentment": (-0.20, -0.30),
    "satisfaction": (0.30, -0.20),
    "shame": (-0.30, 0.10),
}

#: Emotions placed on one of Russell's (1980) reference directions, degrees.
_RUSSELL_ANGLES: dict[str, float] = {
    "pleased": 0.0,
    "excited": 45.0,
    "bored": 247.5,
    "relaxed": 315.0,
}

#: Synonyms: name -> the emotion whose angle it takes.
_SYNONYMS: dict[str, str] = {
    "affectionate": "liking",
    "afraid": "fear",
    "amused": "joy",
    "angry": "anger",
    "confident": "pride",
    "content": "satisfaction",
    "disappointed": "disappointment",
    "happy": "happiness",
    "loving": "love",
    "sad": "sadness",
    "satisfied": "satisfaction",
    "worried": "fear",
}

#: Emotion vocabularies (the names each accepts), as EmotionML publishes them.
BIG6: tuple[str, ...] = ("anger", "disgust", "fear", "happiness", "sadness", "surprise")
OCC: tuple[str, ...] = (
    "admiration", "anger", "disappointment", "distress", "fear", "fears-confirmed",
    "gloating", "gratification", "gratitude", "happy-for", "hate", "hope", "joy", "love",
    "pity", "pride", "relief", "remorse", "reproach", "resentment", "satisfaction", "shame",
)  # fmt: skip
EVERYDAY: tuple[str, ...] = (
    "affectionate", "afraid", "amused", "angry", "bored", "confident", "content",
    "disappointed", "excited", "happy", "interested", "loving", "pleased", "relaxed", "sad",
    "satisfied", "worried",
)  # fmt: skip

#: The name that contributes nothing (the centre of the disc).
NEUTRAL = "neutral"


def _build_angles() -> dict[str, float]:
    out = {k: math.degrees(math.atan2(a, p)) % 360.0 for k, (p, a) in _PAD_SOURCES.items()}
    out.update(_RUSSELL_ANGLES)
    for name, target in _SYNONYMS.items():
        out[name] = out[target]
    return dict(sorted(out.items()))


#: Angle of every known emotion on the disc, degrees counter-clockwise from +evaluation.
EMOTION_ANGLES: Mapping[str, float] = MappingProxyType(_build_angles())


def normalize_emotion_name(name: str) -> str:
    """Lower-case, trimmed, with ``_`` and spaces read as ``-`` ("Happy_For" -> "happy-for")."""
    return "-".join(name.strip().lower().replace("_", " ").split())


def emotion_direction(name: str) -> tuple[float, float]:
    """Unit vector ``(e, a)`` of a named emotion; ``(0, 0)`` for ``neutral``.

    Raises:
        ValueError: the name is not in ``EMOTION_ANGLES`` (nor ``neutral``).
    """
    key = normalize_emotion_name(name)
    if key == NEUTRAL:
        return (0.0, 0.0)
    angle = EMOTION_ANGLES.get(key)
    if angle is None:
        raise ValueError(
            f"unknown emotion {name!r}: expected one of Ekman's six, the OCC emotions or "
            f"EmotionML's everyday categories ({', '.join(EMOTION_ANGLES)}) or 'neutral'"
        )
    rad = math.radians(angle)
    return (math.cos(rad), math.sin(rad))


def emotion_directions(names: Sequence[str]) -> FloatArray:
    """Unit vectors of K named emotions, ``(K, 2)`` float64 ``(e, a)`` (neutral -> zeros)."""
    out = np.zeros((len(names), 2), dtype=np.float64)
    for k, name in enumerate(names):
        out[k] = emotion_direction(name)
    return out


def _check_intensity(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"intensity of {name!r} must be a number in [0, 1], got {value!r}")
    v = float(value)
    if not (0.0 <= v <= 1.0):  # also rejects NaN
        raise ValueError(f"intensity of {name!r} must lie in [0, 1], got {value!r}")
    return v


def emotions_to_disc(emotions: Mapping[str, float]) -> tuple[float, float]:
    """Map discrete emotions with intensities to one point ``(e, a)`` of the disc.

    The intensity-weighted sum of the emotions' unit directions, clamped into the unit disc.
    An empty mapping gives ``(0, 0)``.

    Args:
        emotions: name -> intensity in [0, 1] (names as in ``EMOTION_ANGLES``, or ``neutral``;
            two spellings of one name, e.g. ``happy_for`` and ``happy-for``, are an error).

    Raises:
        ValueError: an unknown name, a repeated name, or an intensity outside [0, 1].
    """
    e = a = 0.0
    seen: set[str] = set()
    for name, value in emotions.items():
        key = normalize_emotion_name(name)
        if key in seen:
            raise ValueError(f"emotion {key!r} is given twice")
        seen.add(key)
        v = _check_intensity(name, value)
        de, da = emotion_direction(key)
        e += v * de
        a += v * da
    return clamp_to_disc(e, a)


def emotions_to_disc_batch(names: Sequence[str], intensities: ArrayLike) -> FloatArray:
    """Batched ``emotions_to_disc``: N characters, each with intensities for K emotions.

    Args:
        names: the K emotion names (columns of ``intensities``).
        intensities: ``(N, K)`` (or ``(K,)``) values in [0, 1].

    Returns:
        ``(N, 2)`` (or ``(2,)``) float64 points ``(e, a)`` inside the unit disc.
    """
    w = np.asarray(intensities, dtype=np.float64)
    if w.ndim not in (1, 2) or w.shape[-1] != len(names):
        raise ValueError(
            f"intensities must have shape (N, {len(names)}) or ({len(names)},), got {w.shape}"
        )
    if not np.all((w >= 0.0) & (w <= 1.0)):
        raise ValueError("intensities must lie in [0, 1]")
    return clamp_to_disc(w @ emotion_directions(names))


# --------------------------------------------------------------------------- disc maths
@overload
def clamp_to_disc(e: float, a: float) -> tuple[float, float]: ...
@overload
def clamp_to_disc(e: ArrayLike, a: None = None) -> FloatArray: ...
@overload
def clamp_to_disc(e: ArrayLike, a: ArrayLike) -> tuple[Any, Any]: ...


def clamp_to_disc(e: Any, a: Any = None) -> Any:
    """Pull points outside the unit disc radially back onto its rim (equation 1).

    Points inside are returned unchanged; a point outside keeps its angle and gets radius 1,
    so both components also end up in [-1, 1].

    Forms:
        ``clamp_to_disc(e, a)`` with two floats -> ``(e, a)`` floats;
        ``clamp_to_disc(points)`` with ``(..., 2)`` -> float64 array of the same shape;
        ``clamp_to_disc(e, a)`` with two broadcastable arrays -> a tuple of float64 arrays.

    Raises:
        ValueError: a component is NaN or infinite, or ``points`` does not end in 2.
    """
    if a is None:
        p = np.array(e, dtype=np.float64)
        if p.ndim == 0 or p.shape[-1] != 2:
            raise ValueError(
                f"points must have shape (..., 2) (evaluation, activation), got {p.shape}"
            )
        if not np.all(np.isfinite(p)):
            raise ValueError("emotion points must be finite")
        r = np.hypot(p[..., 0], p[..., 1])
        scale = np.where(r > 1.0, 1.0 / np.maximum(r, 1.0), 1.0)
        return p * scale[..., None]
    scalar = np.ndim(e) == 0 and np.ndim(a) == 0
    ee, aa = np.broadcast_arrays(np.asarray(e, dtype=np.float64), np.asarray(a, dtype=np.float64))
    out = clamp_to_disc(np.stack([ee, aa], axis=-1))
    if scalar:
        return (float(out[0]), float(out[1]))
    return (out[..., 0], out[..., 1])


def pause_offset(
    p_o: ArrayLike, e_a: ArrayLike, alpha: ArrayLike = 1.0, beta: ArrayLike = 1.0
) -> Any:
    """The paper's equation 2: ``p_o' = (alpha - e_a) * beta * p_o``.

    The rest between balance shifts is drawn from ``[p_m, p_m + p_o']``; higher activation
    shortens it. Broadcasts over characters.

    Args:
        p_o: maximum pause offset(s), seconds, >= 0.
        e_a: activation(s) in [-1, 1].
        alpha: >= 1 (default 1: at full activation the offset vanishes).
        beta: >= 0 (default 1: at zero activation the offset is ``p_o``).

    Returns:
        ``p_o'`` in seconds: a float when every argument is a scalar, else a float64 array of
        the broadcast shape.

    Raises:
        ValueError: alpha < 1, beta < 0, p_o < 0, e_a outside [-1, 1] or anything not finite.
    """
    args = [np.asarray(x, dtype=np.float64) for x in (p_o, e_a, alpha, beta)]
    po, ea, al, be = args
    if not all(np.all(np.isfinite(x)) for x in args):
        raise ValueError("pause_offset arguments must be finite")
    if np.any(al < 1.0):
        raise ValueError(f"alpha must be >= 1 (equation 2), got {np.min(al)}")
    if np.any(be < 0.0):
        raise ValueError(f"beta must be >= 0 (equation 2), got {np.min(be)}")
    if np.any(po < 0.0):
        raise ValueError(f"p_o must be >= 0 seconds, got {np.min(po)}")
    if np.any(np.abs(ea) > 1.0):
        raise ValueError(f"e_a must lie in [-1, 1], got {ea.flat[np.argmax(np.abs(ea))]}")
    out = (al - ea) * be * po
    if out.ndim == 0:
        return float(out)
    return out


def smooth_emotion(current: ArrayLike, target: ArrayLike, dt: float, tau: ArrayLike) -> FloatArray:
    """Move emotions exponentially toward their targets, so changes are gradual, not jumps.

    ``x(t + dt) = target + (x(t) - target) * exp(-dt / tau)``: after ``tau`` seconds 63% of
    a step change is done, after ``3 tau`` 95%. Exact for any step size (the same result
    whether one tick of 0.1 s or ten of 0.01 s). Each result lies on the segment from
    ``current`` to ``target``, so points inside the disc stay inside.

    Args:
        current: ``(N, 2)`` or ``(2,)`` points ``(e, a)``.
        target: same shape as ``current``.
        dt: elapsed time, seconds, >= 0.
        tau: time constant(s), seconds, >= 0, a scalar or ``(N,)``; 0 jumps to the target.

    Returns:
        float64 array shaped like ``current``.
    """
    cur = np.asarray(current, dtype=np.float64)
    tgt = np.asarray(target, dtype=np.float64)
    if cur.shape != tgt.shape or cur.ndim not in (1, 2) or cur.shape[-1] != 2:
        raise ValueError(
            "current and target must both have shape (N, 2) or (2,), "
            f"got {cur.shape} and {tgt.shape}"
        )
    t = np.asarray(tau, dtype=np.float64)
    if t.ndim > 1 or (t.ndim == 1 and (cur.ndim != 2 or t.shape[0] != cur.shape[0])):
        raise ValueError(
            f"tau must be a scalar or have shape (N,) = ({cur.shape[0]},), got {t.shape}"
        )
    if not (math.isfinite(dt) and dt >= 0.0):
        raise ValueError(f"dt must be a finite number of seconds >= 0, got {dt}")
    if not np.all(np.isfinite(t) & (t >= 0.0)):
        raise ValueError("tau must be finite and >= 0 seconds")
    if not (np.all(np.isfinite(cur)) and np.all(np.isfinite(tgt))):
        raise ValueError("emotion points must be finite")
    with np.errstate(divide="ignore"):
        keep = np.where(t > 0.0, np.exp(-dt / np.where(t > 0.0, t, 1.0)), 0.0)
    if cur.ndim == 2:
        keep = np.broadcast_to(keep, (cur.shape[0],))[:, None]
    return tgt + (cur - tgt) * keep


# --------------------------------------------------------------------------- intervals
@dataclass(frozen=True)
class EmotionInterval:
    """An axis-aligned box on the disc: ``e_min <= e <= e_max`` and ``a_min <= a <= a_max``.

    The paper annotates each clip's start and end with such an interval (section 3.3.1);
    ``as_array`` gives the ``MotionDB`` layout ``[e_min, e_max, a_min, a_max]``.
    """

    e_min: float
    e_max: float
    a_min: float
    a_max: float

    def __post_init__(self) -> None:
        vals = (self.e_min, self.e_max, self.a_min, self.a_max)
        if not all(math.isfinite(v) and -1.0 <= v <= 1.0 for v in vals):
            raise ValueError(f"interval bounds must lie in [-1, 1], got {vals}")
        if self.e_min > self.e_max or self.a_min > self.a_max:
            raise ValueError(f"interval needs e_min <= e_max and a_min <= a_max, got {vals}")

    @classmethod
    def around(cls, e: float, a: float, half_width: float) -> EmotionInterval:
        """The box of half-width ``half_width`` around ``(e, a)``, cut to [-1, 1]."""
        h = float(half_width)
        if not (math.isfinite(h) and h >= 0.0):
            raise ValueError(f"half_width must be >= 0, got {half_width}")

        def cut(x: float) -> float:
            return min(1.0, max(-1.0, x))

        return cls(cut(e - h), cut(e + h), cut(a - h), cut(a + h))

    @classmethod
    def from_array(cls, arr: ArrayLike) -> EmotionInterval:
        """From ``[e_min, e_max, a_min, a_max]``."""
        v = np.asarray(arr, dtype=np.float64)
        if v.shape != (4,):
            raise ValueError(f"an interval array must have shape (4,), got {v.shape}")
        return cls(float(v[0]), float(v[1]), float(v[2]), float(v[3]))

    def as_array(self) -> NDArray[np.float32]:
        """``(4,)`` float32 ``[e_min, e_max, a_min, a_max]``."""
        return np.array([self.e_min, self.e_max, self.a_min, self.a_max], dtype=np.float32)

    @property
    def center(self) -> tuple[float, float]:
        return ((self.e_min + self.e_max) / 2.0, (self.a_min + self.a_max) / 2.0)

    def overlaps(self, other: EmotionInterval) -> bool:
        """True if the two boxes share interior points (touching edges do not count)."""
        return (
            self.e_min < other.e_max
            and other.e_min < self.e_max
            and self.a_min < other.a_max
            and other.a_min < self.a_max
        )

    def contains(self, points: ArrayLike) -> Any:
        """Which points lie inside (bounds included).

        Args:
            points: ``(N, 2)`` or ``(2,)`` ``(e, a)``.

        Returns:
            ``(N,)`` bool array, or a bool for a single point.
        """
        p = np.asarray(points, dtype=np.float64)
        if p.ndim not in (1, 2) or p.shape[-1] != 2:
            raise ValueError(f"points must have shape (N, 2) or (2,), got {p.shape}")
        inside = (
            (p[..., 0] >= self.e_min)
            & (p[..., 0] <= self.e_max)
            & (p[..., 1] >= self.a_min)
            & (p[..., 1] <= self.a_max)
        )
        if p.ndim == 1:
            return bool(inside)
        return inside


def intervals_contain(intervals: ArrayLike, points: ArrayLike) -> NDArray[np.bool_]:
    """Every point against every interval at once (clip selection for a whole crowd).

    Args:
        intervals: ``(C, 4)`` rows ``[e_min, e_max, a_min, a_max]`` (e.g. ``clip_emotion_end``).
        points: ``(N, 2)`` ``(e, a)``.

    Returns:
        ``(N, C)`` bool: ``out[n, c]`` is True when point n lies in interval c.
    """
    iv = np.asarray(intervals, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    if iv.ndim != 2 or iv.shape[1] != 4:
        raise ValueError(f"intervals must have shape (C, 4), got {iv.shape}")
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2), got {p.shape}")
    e = p[:, 0:1]
    a = p[:, 1:2]
    return (e >= iv[:, 0]) & (e <= iv[:, 1]) & (a >= iv[:, 2]) & (a <= iv[:, 3])


# --------------------------------------------------------------------------- styles
@dataclass(frozen=True)
class StylePlacement:
    """Where a motion style sits on the disc: a point and the interval its clips get."""

    name: str
    point: tuple[float, float]
    interval: EmotionInterval


def _polar(angle_name: str, radius: float) -> tuple[float, float]:
    de, da = emotion_direction(angle_name)
    return (round(radius * de, 3), round(radius * da, 3))


def _styles() -> dict[str, StylePlacement]:
    points: dict[str, tuple[tuple[float, float], float]] = {
        "normal": ((0.0, 0.0), 0.15),
        "happy": (_polar("happiness", 0.8), 0.12),
        "sad": (_polar("sadness", 0.8), 0.12),
        "angry": (_polar("anger", 0.8), 0.12),
        "proud": (_polar("pride", 0.45), 0.12),
        "not-confident": ((-0.40, -0.20), 0.12),
        "tired": ((-0.15, -0.75), 0.12),
        "active": ((0.25, 0.80), 0.12),
        "masculinity": ((0.10, 0.30), 0.12),
        "feminine": ((0.30, -0.10), 0.12),
        "childish": ((0.50, 0.72), 0.12),
        "old": ((0.10, -0.55), 0.12),
        "musical": ((0.65, 0.12), 0.12),
        "giant": ((-0.10, -0.30), 0.12),
        "chimpira": ((-0.25, 0.40), 0.12),
    }
    return {
        name: StylePlacement(name, pt, EmotionInterval.around(pt[0], pt[1], h))
        for name, (pt, h) in points.items()
    }


#: The Bandai-Namco dataset-1 styles on the disc (see the module docstring for why).
STYLES: Mapping[str, StylePlacement] = MappingProxyType(_styles())
STYLE_NAMES: tuple[str, ...] = tuple(STYLES)


def style_points(names: Iterable[str] | None = None) -> FloatArray:
    """``(S, 2)`` float64 points of the given styles (default all, in ``STYLE_NAMES`` order)."""
    chosen = STYLE_NAMES if names is None else tuple(names)
    unknown = [n for n in chosen if n not in STYLES]
    if unknown:
        raise ValueError(f"unknown style(s) {unknown}; known: {', '.join(STYLE_NAMES)}")
    return np.array([STYLES[n].point for n in chosen], dtype=np.float64).reshape(-1, 2)


def nearest_style(points: ArrayLike, names: Sequence[str] | None = None) -> NDArray[np.int64]:
    """Index (into ``names``, default ``STYLE_NAMES``) of the style nearest each point.

    Args:
        points: ``(N, 2)`` ``(e, a)``.
        names: candidate styles, e.g. those a gesture lexeme has clips in.

    Returns:
        ``(N,)`` int64 indices; ties go to the earlier name.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2), got {p.shape}")
    sp = style_points(names)
    if sp.shape[0] == 0:
        raise ValueError("nearest_style needs at least one candidate style")
    d2 = np.sum((p[:, None, :] - sp[None, :, :]) ** 2, axis=-1)
    return np.argmin(d2, axis=1).astype(np.int64)

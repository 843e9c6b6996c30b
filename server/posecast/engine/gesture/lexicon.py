"""The gesture lexicon: motion-capture and procedural gestures, their phases and modifiers.

A ``Gesture`` is upper-body motion in character space (exp maps of all 25 joints; the
realizer only uses the upper body, the idle engine keeps the legs) with the seven BML sync
points in seconds. Two sources feed the ``Lexicon``:

* **motion capture**: every GESTURE clip of the database (the Bandai bow, bye, byebye,
  guide, respond and call in their styles; segments of the ACCAD conversation gestures;
  in the starter database, its keyed gestures, labelled source ``"starter"``). Their sync
  points come from ``detect_phases`` (hand speed) for motion capture, and from
  ``MotionDB.clip_sync`` for the starter database's authored keys (``Lexicon(phases=)``);
* **procedural** gestures keyed for a few joints (``procedural``): beat, point, wave,
  shrug, offer (open palms), beckon (come here), stop (palm out), nod, shake, tilt.
  They are PCA-filtered by default (``Gesture.filtered``); motion capture is not.

Phase detection (``detect_phases``), on the clip's own frames
-------------------------------------------------------------
1. Forward kinematics with the root at the origin and its rotation removed, so hand
   positions are relative to the pelvis (the lower body is the idle engine's anyway).
2. Effectors: the hand(s) of the clip's mode; without a mode, the head (mode "BODY")
   when it travels at least ``HEAD_LEAD`` (60%) of the hands' largest distance from
   where they started, or when neither wrist strays ``MIN_HAND_TRAVEL`` (a bow: the
   hands only ride along with the trunk); else the hand with the longer wrist path, or
   both when the shorter path is at least half the longer.
3. ``d(t)``: the effectors' joint distance from their first-frame position (the norm of
   the stacked displacements), ``v(t)``: their speed (the norm of the stacked
   velocities), smoothed with a 5-tap binomial filter.
4. ``ready`` is the first frame where ``d`` reaches ``ARRIVE`` (60%) of its maximum, and
   ``relax`` the last such frame: the hand has arrived in, and is about to leave, the
   gesture space. ``start`` and ``end`` are the clip's first and last frame.
5. The stroke is a hand-speed peak and the stroke phase its speed lobe, so that
   ``stroke`` is the fastest frame of [strokeStart, strokeEnd] (up to a flat top, 6.)
   and the realized stroke can be measured as that window's hand-speed peak. Stroke
   candidates are the local speed maxima strictly between ready and relax whose motion
   runs mostly across the gesture space: the radial speed ``|d'(t)|`` is at most
   ``TANGENTIAL`` (half) of the speed, so the tail of the preparation and the start of
   the retraction do not count; and that stand out of their lobe (6.): both its ends at
   most ``1 - PROMINENCE`` (80%) of the peak, so a ripple on the preparation's tail is
   not a stroke. If the highest candidate reaches ``DYNAMIC`` (30%) of the clip's peak
   speed, the stroke is *dynamic* (a wave, a beat). A repeated movement (waving: several
   cycles of nearly equal speed) has no single highest peak worth the name (which cycle
   wins is noise), so ``stroke`` is the *first* candidate reaching ``REPEAT`` (90%) of
   the highest. Otherwise the stroke is the movement into a *held* extreme (a bow, a
   raised hand): ``stroke`` is the highest speed peak before the frame of largest ``d``
   (the fastest frame of the bend or the raise), and the hold at the extreme is the
   post-stroke hold up to relax. (No speed peak before it at all: the frame of largest
   ``d``, with strokeStart = ready and strokeEnd = relax.)
6. ``strokeStart`` / ``strokeEnd`` are where the speed falls below ``STROKE_EDGE``
   (half) of the stroke's peak, or has a local minimum, on either side of it (a dynamic
   stroke kept within [ready, relax]). On a flat-topped lobe (neighbouring frames within
   ``FLAT_TOP`` (3%) of the peak) the highest frame is noise: the stroke is the middle
   of that run of frames. A held stroke's lobe may start before the 60% arrival:
   ``ready`` is then ``strokeStart`` (there is no separate preparation), and ``relax``
   at least ``strokeEnd``.

Modifiers: *stretch* (the realizer warps each phase linearly between sync points),
*scale* (``scale_amplitude``: exp maps times a factor, about the neutral posture), *flip*
(``mirror``: swap left and right joints and mirror each rotation across the YZ plane,
``(x, y, z) -> (x, -y, -z)``), and modes: a one-handed gesture asked for the other hand is
mirrored; asked for both hands it is symmetrised (the idle arm takes the mirror of the
active one, the midline the mean of both); a two-handed gesture asked for one hand keeps
that hand and leaves the other arm to idle motion (``Choice.drop_side``).

Emotion (``Lexicon.select``): each style of a lexeme has a point on the disc (the centre
of its clips' ``clip_emotion_end`` interval, else ``emotion.STYLES``). The character's
emotion ``e`` picks the nearest non-neutral style ``s`` and the blend weight
``alpha = clip(e . p_s / |p_s|^2, 0, 1)`` between the neutral ("normal") clip and the
``s`` clip; the realizer time-aligns the two by their sync points and blends them in
exp-map space (the paper's proposed interpolation between neutral and extreme motions).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from posecast.engine.core.emotion import STYLES
from posecast.engine.core.skeleton import CANONICAL, MIRROR_INDEX, NUM_JOINTS, UPPER_MASK
from posecast.engine.database.motiondb import SYNC_POINTS, ClipKind, MotionDB
from posecast.engine.gesture.procedural import KeyedGesture, procedural_gestures

__all__ = [
    "EFFECTORS",
    "FLAT_TOP",
    "HAND_MODES",
    "Choice",
    "Gesture",
    "Lexicon",
    "UnknownLexeme",
    "detect_phases",
    "effector_speed",
    "lexicon_entries",
    "mirror",
    "normalize_lexeme",
    "scale_amplitude",
    "segment_speed",
    "symmetrize",
]

_J = CANONICAL.index
#: BML gesture modes.
HAND_MODES = ("RIGHT_HAND", "LEFT_HAND", "BOTH_HANDS")
#: Database mode strings -> BML modes.
_DB_MODES = {"right": "RIGHT_HAND", "left": "LEFT_HAND", "both": "BOTH_HANDS"}
#: A wrist must travel this far (metres) for the hands to be the effectors.
MIN_HAND_TRAVEL = 0.10
#: Hand modes of gestures without a leading hand: head lexemes, trunk-led clips (a bow).
NO_HAND_MODES = ("HEAD", "BODY")
#: The head leads (mode "BODY") when it travels at least this share of the hands' distance.
HEAD_LEAD = 0.6
#: Share of the largest displacement at which the hand has "arrived" (ready / relax).
ARRIVE = 0.6
#: A stroke is dynamic when its speed peak reaches this share of the clip's peak speed.
DYNAMIC = 0.3
#: A stroke peak moves mostly across, not towards or away from, the rest position: its
#: radial speed is at most this share of its speed (else it is preparation or retraction).
TANGENTIAL = 0.5
#: Speed share (of the stroke's peak) bounding the stroke phase.
STROKE_EDGE = 0.5
#: Repeated strokes: the first candidate peak reaching this share of the highest one.
REPEAT = 0.9
#: A lobe's frames within this share of its peak speed form its flat top.
FLAT_TOP = 0.03
#: A dynamic stroke's peak exceeds both ends of its lobe by this share of its speed.
PROMINENCE = 0.2
#: Combination priority of joints a gesture does not key but fills (PCA filter).
DEPENDENT_PRIORITY = 0.1
#: Combination priority of the trunk (spine, neck, head) of a motion-capture gesture, so
#: that a head behaviour or a gaze running at the same time takes the head.
MOCAP_TRUNK_PRIORITY = 0.3

_SIDE_L = np.array([n.startswith("l_") for n in CANONICAL.names])
_SIDE_R = np.array([n.startswith("r_") for n in CANONICAL.names])
_MID = ~(_SIDE_L | _SIDE_R)
_ARMS = np.array([n.split("_", 1)[-1] in ("sternoclavicular", "shoulder", "elbow",
                                          "radiocarpal") for n in CANONICAL.names])  # fmt: skip
_MIRROR_SIGN = np.array([1.0, -1.0, -1.0])
for _a in (_SIDE_L, _SIDE_R, _MID, _ARMS):
    _a.setflags(write=False)

#: Lexeme aliases -> lexicon names (after ``normalize_lexeme``).
ALIASES = {
    "open_palms": "offer", "palms_up": "offer", "come_here": "beckon", "palm_out": "stop",
    "halt": "stop", "pointing": "point", "head_nod": "nod", "head_shake": "shake",
}  # fmt: skip


class UnknownLexeme(KeyError):
    """No gesture has that lexeme (the message lists the known ones)."""

    def __str__(self) -> str:
        return str(self.args[0])


def normalize_lexeme(name: str) -> str:
    """Lower case, ``-`` and spaces as ``_``, aliases resolved: ``"OPEN-PALMS"`` -> ``"offer"``."""
    n = name.strip().lower().replace("-", "_").replace(" ", "_")
    return ALIASES.get(n, n)


@dataclass(frozen=True, eq=False)
class Gesture:
    """One gesture of the lexicon.

    Attributes:
        lexeme: normalised lexeme ("bye", "beat", ...).
        style: style label ("normal" is neutral).
        mode: "RIGHT_HAND", "LEFT_HAND", "BOTH_HANDS", "HEAD" (head lexemes) or "BODY"
            (trunk-led clips such as a bow): the last two have no hand to mirror. A
            database clip keeps the database's mode unless ``detect_phases`` finds that
            its head leads (then "BODY").
        source: "mocap", "starter" (a synthetic database's keyed clips) or "procedural".
        fps: frame rate of ``expmap``, Hz.
        expmap: ``(F, 25, 3)`` float32 character-space exp maps, radians.
        sync: ``(7,)`` float64 seconds of ``SYNC_POINTS`` from the first frame,
            non-decreasing.
        keyed: ``(25,)`` bool, joints the gesture specifies (mocap: the upper body).
        priority: ``(25,)`` float32 weight of each joint when gestures are combined on one
            character (procedural: keyed 1, filled in by the filter ``DEPENDENT_PRIORITY``;
            motion capture: ``mocap_priority``).
        filtered: the PCA filter applies by default (procedural gestures).
        emotion: ``(e, a)`` of the style on the disc.
        name: the clip name or ``"procedural/<lexeme>"``.
        extra_sync: further strokes ``(("stroke:2", seconds), ...)``.
        detected: the sync points came from ``detect_phases``.
    """

    lexeme: str
    style: str
    mode: str
    source: str
    fps: float
    expmap: NDArray[np.float32]
    sync: NDArray[np.float64]
    keyed: NDArray[np.bool_]
    priority: NDArray[np.float32]
    filtered: bool
    emotion: tuple[float, float]
    name: str
    extra_sync: tuple[tuple[str, float], ...] = field(default=())
    detected: bool = False

    @property
    def duration(self) -> float:
        """Seconds from the first to the last frame."""
        return (self.expmap.shape[0] - 1) / self.fps

    def sync_dict(self) -> dict[str, float]:
        """``{sync point: seconds}`` including the extra strokes."""
        out = {n: float(t) for n, t in zip(SYNC_POINTS, self.sync, strict=True)}
        out.update(dict(self.extra_sync))
        return out

    @classmethod
    def from_keyed(cls, k: KeyedGesture) -> Gesture:
        """A procedural gesture as a lexicon entry."""
        return cls(
            lexeme=k.lexeme, style="normal", mode=k.mode, source="procedural", fps=k.fps,
            expmap=k.expmap, sync=k.sync, keyed=k.keyed,
            priority=np.where(k.keyed, 1.0, DEPENDENT_PRIORITY).astype(np.float32),
            filtered=True, emotion=(0.0, 0.0), name=f"procedural/{k.lexeme}",
            extra_sync=k.extra_sync,
        )  # fmt: skip


# ---------------------------------------------------------------------------------------
# Phases


@dataclass(frozen=True, eq=False)
class Phases:
    """Result of ``detect_phases``.

    Attributes:
        sync: ``(7,)`` int64 frames of the seven sync points.
        mode: the mode used ("RIGHT_HAND", "LEFT_HAND", "BOTH_HANDS", "HEAD" or "BODY").
        speed: ``(F,)`` float64 smoothed effector speed, m/s.
        displacement: ``(F,)`` float64 effector distance from the first frame, metres.
        dynamic: whether the stroke is a speed peak (else a held extreme).
    """

    sync: NDArray[np.int64]
    mode: str
    speed: NDArray[np.float64]
    displacement: NDArray[np.float64]
    dynamic: bool


#: The head's effector: a point on the face (metres, head frame) that nodding, shaking and
#: tilting all move (the top of the head stays put when it turns).
FACE_OFFSET = np.array([0.0, 0.10, 0.10])
FACE_OFFSET.setflags(write=False)


def _chain(*ends: str) -> NDArray[np.int64]:
    """Joints on the paths from the root's children to ``ends``, parents first."""
    par = CANONICAL.parents
    out: set[int] = set()
    for name in ends:
        j = _J[name]
        while j > 0:
            out.add(int(j))
            j = int(par[j])
    return np.array(sorted(out), dtype=np.int64)  # canonical order: parents first


#: The joints that place the wrists and the head (forward kinematics of just these), and
#: those of them whose rotation matters (all but the wrists: they are end points).
_EFFECTOR_CHAIN = _chain("l_radiocarpal", "r_radiocarpal", "skullbase")
_WRISTS = frozenset((_J["l_radiocarpal"], _J["r_radiocarpal"]))
_TURNING_CHAIN = np.array([j for j in _EFFECTOR_CHAIN.tolist() if j not in _WRISTS])


def effector_positions(expmap: ArrayLike) -> NDArray[np.float64]:
    """Left wrist, right wrist and face positions ``(..., 3, 3)`` relative to the pelvis.

    ``expmap (..., 25, 3)``; the root is put at the origin with no rotation, so only the
    upper body's own motion moves the effectors. Metres. Forward kinematics with rotation
    matrices along the three chains only (``fk_canonical``'s positions of those joints).
    """
    e = np.asarray(expmap, dtype=np.float64)
    if e.ndim < 2 or e.shape[-2:] != (NUM_JOINTS, 3):
        raise ValueError(f"expmap must have shape (..., {NUM_JOINTS}, 3), got {e.shape}")
    lead = e.shape[:-2]
    m = _rodrigues(e[..., _TURNING_CHAIN, :])  # (..., c, 3, 3)
    rot: dict[int, NDArray[np.float64]] = {0: np.broadcast_to(np.eye(3), (*lead, 3, 3))}
    pos: dict[int, NDArray[np.float64]] = {0: np.zeros((*lead, 3))}
    c = 0
    for j in _EFFECTOR_CHAIN.tolist():
        par = int(CANONICAL.parents[j])
        pos[j] = pos[par] + (rot[par] @ _OFFSETS[j])[..., 0]
        if j not in _WRISTS:  # a wrist's own rotation moves no effector
            rot[j] = rot[par] @ m[..., c, :, :]
            c += 1
    sk = _J["skullbase"]
    head = pos[sk] + (rot[sk] @ FACE_OFFSET[:, None])[..., 0]
    return np.stack([pos[_J["l_radiocarpal"]], pos[_J["r_radiocarpal"]], head], axis=-2)


#: Joint offsets as column vectors ``(25, 3, 1)``.
_OFFSETS = CANONICAL.offsets.astype(np.float64)[:, :, None]


def _rodrigues(r: NDArray[np.float64]) -> NDArray[np.float64]:
    """Rotation matrices ``(..., 3, 3)`` (acting on column vectors) of exp maps ``(..., 3)``:
    ``I cos t + (sin t / t) [r]x + ((1 - cos t) / t^2) r r^T`` with ``t = |r|``."""
    t2 = np.sum(r * r, axis=-1)
    t = np.sqrt(t2)
    small = t < 1e-6
    ts = np.where(small, 1.0, t)
    a = np.where(small, 1.0 - t2 / 6.0, np.sin(ts) / ts)
    b = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(ts)) / (ts * ts))
    c = 1.0 - b * t2  # cos t
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    out = np.empty((*r.shape[:-1], 3, 3))
    out[..., 0, 0] = c + b * x * x
    out[..., 0, 1] = b * x * y - a * z
    out[..., 0, 2] = b * x * z + a * y
    out[..., 1, 0] = b * x * y + a * z
    out[..., 1, 1] = c + b * y * y
    out[..., 1, 2] = b * y * z - a * x
    out[..., 2, 0] = b * x * z - a * y
    out[..., 2, 1] = b * y * z + a * x
    out[..., 2, 2] = c + b * z * z
    return out


def _smooth(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """5-tap binomial filter along the last axis, edges padded."""
    n = v.shape[-1]
    pad = np.pad(v, [(0, 0)] * (v.ndim - 1) + [(2, 2)], mode="edge")
    return (pad[..., 0:n] + 4.0 * pad[..., 1 : n + 1] + 6.0 * pad[..., 2 : n + 2]
            + 4.0 * pad[..., 3 : n + 3] + pad[..., 4 : n + 4]) / 16.0  # fmt: skip


#: Effector rows of ``effector_positions`` per mode.
EFFECTORS: dict[str, tuple[int, ...]] = {
    "LEFT_HAND": (0,), "RIGHT_HAND": (1,), "BOTH_HANDS": (0, 1), "HEAD": (2,), "BODY": (2,),
}  # fmt: skip


def effector_speed(expmap: ArrayLike, fps: float, mode: str | Sequence[str]
                   ) -> NDArray[np.float64]:  # fmt: skip
    """``(..., F)`` float64 smoothed speed (m/s) of a mode's effectors over poses
    ``(..., F, 25, 3)``.

    The effectors of ``mode`` (``EFFECTORS``: the wrist(s), or the face for "HEAD" and
    "BODY") relative to the pelvis (``effector_positions``); the speed is the norm of
    their stacked velocities (``np.gradient`` along the frames: central differences,
    one-sided at the two ends, times ``fps``), smoothed with a 5-tap binomial filter
    (edges padded). This is the hand speed of ``detect_phases`` and of the stroke-timing
    measurement. F >= 2; ``mode`` one for all, or one per leading row for ``(R, F, 25,
    3)`` poses. ``segment_speed`` is the same for runs of frames of different lengths.
    """
    e = np.asarray(expmap, dtype=np.float64)
    if e.ndim < 3 or e.shape[-2:] != (NUM_JOINTS, 3) or e.shape[-3] < 2:
        raise ValueError(f"expmap must have shape (..., F >= 2, {NUM_JOINTS}, 3), got {e.shape}")
    lead, f = e.shape[:-3], e.shape[-3]
    runs = int(np.prod(lead))
    if isinstance(mode, str):
        modes: str | list[str] = mode
    else:
        modes = list(mode)
        if e.ndim != 4 or e.shape[0] != len(modes):
            raise ValueError(f"one mode per row needs poses (R={len(modes)}, F, 25, 3), "
                             f"got {e.shape}")  # fmt: skip
    if runs == 0:
        return np.empty((*lead, f))
    v = segment_speed(e.reshape(runs * f, NUM_JOINTS, 3), fps, modes, np.full(runs, f))
    return v.reshape(*lead, f)


def segment_speed(expmap: ArrayLike, fps: float, mode: str | Sequence[str],
                  lengths: ArrayLike) -> NDArray[np.float64]:  # fmt: skip
    """``effector_speed`` of consecutive runs of poses: ``(M,)`` float64 m/s.

    ``expmap (M, 25, 3)`` holds the runs one after the other, ``lengths (S,)`` their frame
    counts (each >= 2, summing to M), ``mode`` one for all or one per run. Each run is
    differentiated and smoothed on its own (one-sided differences and edge padding at
    its two ends), exactly as ``effector_speed`` of that run alone: one batch for runs
    of several lengths (the realizer's stroke alignment of many rows at once).
    """
    e = np.asarray(expmap, dtype=np.float64)
    n = np.asarray(lengths, dtype=np.int64).reshape(-1)
    m = int(n.sum())
    if e.ndim != 3 or e.shape[1:] != (NUM_JOINTS, 3) or e.shape[0] != m:
        raise ValueError(f"expmap must have shape (M={m}, {NUM_JOINTS}, 3), got {e.shape}")
    if n.size == 0 or n.min() < 2:
        raise ValueError("every run needs at least 2 frames")
    modes = [mode] if isinstance(mode, str) else list(mode)
    bad = [x for x in modes if x not in EFFECTORS]
    if bad:
        raise ValueError(f"mode must be one of {', '.join(EFFECTORS)}, got {bad[0]!r}")
    if len(modes) not in (1, n.size):
        raise ValueError(f"one mode for all or one per run ({n.size}), got {len(modes)}")
    use = np.zeros((len(modes), 3))
    for k, x in enumerate(modes):
        use[k, list(EFFECTORS[x])] = 1.0
    run = np.repeat(np.arange(n.size), n)
    lo = (np.cumsum(n) - n)[run]  # each frame's run: [lo, hi]
    hi = lo + n[run] - 1
    idx = np.arange(m)
    ip, im = np.minimum(idx + 1, hi), np.maximum(idx - 1, lo)
    p = effector_positions(e)  # (M, 3, 3)
    # np.gradient: (f[i+1] - f[i-1]) / 2 inside, one-sided differences at the two ends
    vel = (p[ip] - p[im]) / (ip - im).astype(np.float64)[:, None, None]
    u = use[run] if len(modes) > 1 else use[0]
    v = np.sqrt(np.sum(u * np.sum(vel * vel, axis=-1), axis=-1)) * fps

    def at(k: int) -> NDArray[np.float64]:  # the edge-padded neighbour k frames away
        return v[np.clip(idx + k, lo, hi)]

    return (at(-2) + 4.0 * at(-1) + 6.0 * v + 4.0 * at(1) + at(2)) / 16.0


def _lobe(v: NDArray[np.float64], minima: NDArray[np.bool_], k: int, a: int, b: int
          ) -> tuple[int, int]:  # fmt: skip
    """Frames ``(s0, s1)`` bounding the speed lobe of the peak ``k`` within ``[a, b]``: the
    nearest frames on either side where the speed is below ``STROKE_EDGE`` of ``v[k]`` or
    has a local minimum (``minima``), else ``a`` / ``b``."""
    below = (v < STROKE_EDGE * v[k]) | minima
    before = np.flatnonzero(below[a:k])
    after = np.flatnonzero(below[k : b + 1])
    return (a + int(before[-1]) if before.size else a,
            k + int(after[0]) if after.size else b)  # fmt: skip


def detect_phases(expmap: ArrayLike, fps: float, mode: str | None = None) -> Phases:
    """Sync points of a gesture clip from hand speed (see the module docstring).

    Args:
        expmap: ``(F, 25, 3)`` exp maps of the clip, F >= 3.
        fps: frame rate, Hz.
        mode: "RIGHT_HAND", "LEFT_HAND", "BOTH_HANDS", "HEAD", "BODY", or None to detect.

    Returns:
        ``Phases`` with the seven sync frames (non-decreasing, from 0 to F - 1).
    """
    e = np.asarray(expmap, dtype=np.float64)
    if e.ndim != 3 or e.shape[1:] != (NUM_JOINTS, 3) or e.shape[0] < 3:
        raise ValueError(f"expmap must have shape (F >= 3, {NUM_JOINTS}, 3), got {e.shape}")
    if not fps > 0:
        raise ValueError(f"fps must be > 0, got {fps}")
    nf = e.shape[0]
    pos = effector_positions(e)  # (F, 3, 3)
    disp = np.linalg.norm(pos - pos[:1], axis=-1)  # (F, 3)
    path = np.linalg.norm(np.diff(pos, axis=0), axis=-1).sum(axis=0)
    if mode is None or mode not in (*HAND_MODES, *NO_HAND_MODES):
        hands = float(disp[:, :2].max())
        if hands < MIN_HAND_TRAVEL or float(disp[:, 2].max()) >= HEAD_LEAD * hands:
            mode = "BODY"
        elif min(path[0], path[1]) >= 0.5 * max(path[0], path[1]):
            mode = "BOTH_HANDS"
        else:
            mode = "LEFT_HAND" if path[0] > path[1] else "RIGHT_HAND"
    p = pos[:, list(EFFECTORS[mode])].reshape(nf, -1)
    d = np.linalg.norm(p - p[:1], axis=-1)
    v = _smooth(np.linalg.norm(np.gradient(p, axis=0), axis=-1) * fps)
    last = nf - 1
    dmax = float(d.max())
    if dmax < 1e-6:  # no motion at all: even phases
        frac = np.array([0.0, 0.2, 0.35, 0.5, 0.65, 0.8, 1.0])
        sync = np.rint(frac * last).astype(np.int64)
        return Phases(sync, mode, v, d, False)
    arrived = np.flatnonzero(d >= ARRIVE * dmax)
    ready, relax = int(arrived[0]), int(arrived[-1])
    # local maxima and minima of the speed (interior frames)
    hi = np.zeros(nf, dtype=bool)
    hi[1:-1] = (v[1:-1] >= v[:-2]) & (v[1:-1] > v[2:])
    lo = np.zeros(nf, dtype=bool)
    lo[1:-1] = (v[1:-1] <= v[:-2]) & (v[1:-1] <= v[2:])
    # Local speed maxima strictly inside [ready, relax] (not the tail of the preparation).
    i = np.arange(max(ready, 1), min(relax + 1, last))
    radial = np.abs(_smooth(np.gradient(d) * fps))
    peaks = i[hi[i] & (radial[i] <= TANGENTIAL * v[i])]
    # ... that stand out of their lobe (not a ripple on the preparation's tail)
    peaks = np.array([q for q in peaks.tolist()
                      if max(v[list(_lobe(v, lo, q, ready, relax))]) <= (1.0 - PROMINENCE) * v[q]],
                     dtype=np.int64)  # fmt: skip
    dynamic = bool(peaks.size and v[peaks].max() >= DYNAMIC * v.max())
    if dynamic:
        k = int(peaks[np.argmax(v[peaks] >= REPEAT * v[peaks].max())])
        a, b = ready, relax
    else:
        # the movement into the held extreme: the fastest peak before the largest d
        x = int(np.argmax(d))
        before_x = np.flatnonzero(hi[: x + 1])
        if before_x.size == 0:
            stroke = ready + int(np.argmax(d[ready : relax + 1]))
            sync = np.array([0, ready, ready, stroke, relax, relax, last], dtype=np.int64)
            return Phases(np.maximum.accumulate(sync), mode, v, d, False)
        k = int(before_x[np.argmax(v[before_x])])
        a, b = 0, last
    s0, s1 = _lobe(v, lo, k, a, b)
    # a flat top (the run of frames around k within FLAT_TOP of its speed): its middle
    t0 = t1 = k
    while t0 > s0 and v[t0 - 1] >= (1.0 - FLAT_TOP) * v[k]:
        t0 -= 1
    while t1 < s1 and v[t1 + 1] >= (1.0 - FLAT_TOP) * v[k]:
        t1 += 1
    stroke = (t0 + t1) // 2
    ready, relax = min(ready, s0), max(relax, s1)
    sync = np.array([0, ready, s0, stroke, s1, relax, last], dtype=np.int64)
    return Phases(np.maximum.accumulate(sync), mode, v, d, dynamic)


# ---------------------------------------------------------------------------------------
# Modifiers (batched over leading axes)


def mirror(expmap: ArrayLike) -> NDArray[np.floating[Any]]:
    """Left/right mirror of poses ``(..., 25, 3)``: joints swapped, ``(x, y, z) -> (x, -y, -z)``."""
    e = np.asarray(expmap)
    if e.ndim < 2 or e.shape[-2:] != (NUM_JOINTS, 3):
        raise ValueError(f"expmap must have shape (..., {NUM_JOINTS}, 3), got {e.shape}")
    return e[..., MIRROR_INDEX, :] * _MIRROR_SIGN.astype(e.dtype)


def symmetrize(expmap: ArrayLike, from_side: str) -> NDArray[np.floating[Any]]:
    """Both arms doing what the ``from_side`` ("l" or "r") arm does, ``(..., 25, 3)``.

    The other side takes the mirror of ``from_side``; midline joints the mean of the pose
    and its mirror (their sideways lean and twist cancel).
    """
    if from_side not in ("l", "r"):
        raise ValueError(f"from_side must be 'l' or 'r', got {from_side!r}")
    e = np.asarray(expmap)
    m = mirror(e)
    other = _SIDE_R if from_side == "l" else _SIDE_L
    out = np.where(other[:, None], m, e)
    return np.where(_MID[:, None], 0.5 * (e + m), out)


def scale_amplitude(expmap: ArrayLike, scale: ArrayLike) -> NDArray[np.float64]:
    """Amplitude about the neutral posture: ``expmap (..., 25, 3) * scale`` (``(...)``)."""
    e = np.asarray(expmap, dtype=np.float64)
    s = np.asarray(scale, dtype=np.float64)
    return e * s[..., None, None]


# ---------------------------------------------------------------------------------------
# The lexicon

#: Mode operations applied when sampling (``Choice.mode_op``).
OP_NONE, OP_MIRROR, OP_SYM_FROM_R, OP_SYM_FROM_L = 0, 1, 2, 3


@dataclass(frozen=True)
class Choice:
    """A gesture picked for one request.

    Attributes:
        a, b: indices into ``Lexicon.gestures``: the neutral and the emotional variant
            (equal when there is nothing to blend).
        alpha: blend weight of ``b`` in [0, 1].
        mode_op: ``OP_NONE``, ``OP_MIRROR``, ``OP_SYM_FROM_R`` or ``OP_SYM_FROM_L``.
        drop_side: "l" / "r": that arm is left to idle motion (a two-handed gesture asked
            for one hand), or "".
        mode: the mode the character performs.
    """

    a: int
    b: int
    alpha: float
    mode_op: int
    drop_side: str
    mode: str


def _style_point(db: MotionDB, c: int) -> tuple[float, float]:
    iv = np.asarray(db.clip_emotion_end[c], dtype=np.float64)
    if np.allclose(iv, [-1.0, 1.0, -1.0, 1.0]):
        st = STYLES.get(db.clip_styles[c])
        return st.point if st is not None else (0.0, 0.0)
    return float(0.5 * (iv[0] + iv[1])), float(0.5 * (iv[2] + iv[3]))


def mocap_priority(mode: str) -> NDArray[np.float32]:
    """``(25,)`` combination priority of a motion-capture gesture's joints by its mode.

    The arm(s) the gesture uses 1, the trunk (spine, neck, head) ``MOCAP_TRUNK_PRIORITY``,
    an arm it does not use ``DEPENDENT_PRIORITY`` (so a left-hand pointing at the same
    time takes that arm); a trunk-led gesture ("BODY", a bow): the trunk 1 and the arms
    ``MOCAP_TRUNK_PRIORITY``. Lower body 0.
    """
    arm_l, arm_r = side_mask("l"), side_mask("r")
    if mode == "BODY":
        p = np.where(_ARMS, MOCAP_TRUNK_PRIORITY, 1.0)
    else:
        use_l = mode in ("LEFT_HAND", "BOTH_HANDS")
        use_r = mode in ("RIGHT_HAND", "BOTH_HANDS")
        p = np.full(NUM_JOINTS, MOCAP_TRUNK_PRIORITY)
        p[arm_l] = 1.0 if use_l else DEPENDENT_PRIORITY
        p[arm_r] = 1.0 if use_r else DEPENDENT_PRIORITY
    return (p * UPPER_MASK).astype(np.float32)


def mode_joint_map(op: int, values: NDArray[Any]) -> NDArray[Any]:
    """Per-joint values ``(..., 25)`` (a keyed mask, priorities) after a mode operation:
    mirrored for ``OP_MIRROR``, the larger of both sides for the symmetrising ones."""
    if op == OP_MIRROR:
        return values[..., MIRROR_INDEX]
    if op in (OP_SYM_FROM_R, OP_SYM_FROM_L):
        return np.maximum(values, values[..., MIRROR_INDEX])
    return values


def _mocap_gesture(db: MotionDB, c: int, phases: str) -> Gesture:
    s, t = int(db.clip_start[c]), int(db.clip_stop[c])
    exp = np.asarray(db.expmap[s:t], dtype=np.float32)
    mode = _DB_MODES.get(db.clip_modes[c].lower(), None)
    auto = detect_phases(exp, db.fps)
    if mode is None or auto.mode == "BODY":  # the head leads: the hands only ride along
        mode = auto.mode
    given = np.asarray(db.clip_sync[c], dtype=np.float64)
    if phases == "speed" or np.any(given < 0):
        ph = auto if auto.mode == mode else detect_phases(exp, db.fps, mode)
        found = ph.sync.astype(np.float64)
        sync = found if phases == "speed" else np.where(given >= 0, given, found)
        detected = True
    else:
        sync, detected = given, False
    sync = np.clip(np.maximum.accumulate(sync), 0.0, t - s - 1) / db.fps
    return Gesture(
        lexeme=normalize_lexeme(db.clip_lexemes[c] or db.clip_names[c]),
        style=db.clip_styles[c] or "normal", mode=mode,
        source="starter" if db.synthetic else "mocap", fps=float(db.fps), expmap=exp,
        sync=sync, keyed=UPPER_MASK.copy(), priority=mocap_priority(mode), filtered=False,
        emotion=_style_point(db, c), name=db.clip_names[c], detected=detected,
    )  # fmt: skip


class Lexicon:
    """All gestures a realizer can play, by lexeme.

    Args:
        db: the motion database whose GESTURE clips become gestures (None: none).
        procedural: include the built-in procedural gestures.
        phases: sync points of database gestures: "speed" (``detect_phases``: strokes at
            hand-speed peaks), "database" (``MotionDB.clip_sync`` where known, detected
            elsewhere), or None: "database" for a synthetic database (its keys were
            authored with their sync points), "speed" for motion capture (the builder's
            annotation puts the stroke at the largest displacement, where the hand is
            slowest; BML's stroke is the effortful peak).
    """

    def __init__(self, db: MotionDB | None = None, *, procedural: bool = True,
                 phases: str | None = None) -> None:  # fmt: skip
        if phases not in (None, "speed", "database"):
            raise ValueError(f"phases must be 'speed', 'database' or None, got {phases!r}")
        gestures: list[Gesture] = []
        if db is not None:
            how = phases or ("database" if db.synthetic else "speed")
            gestures += [_mocap_gesture(db, int(c), how)
                         for c in db.clips_of_kind(ClipKind.GESTURE)]  # fmt: skip
        if procedural:
            gestures += [Gesture.from_keyed(k) for k in procedural_gestures()]
        self.gestures: list[Gesture] = gestures
        self._by: dict[tuple[str, str], list[int]] = {}
        for i, g in enumerate(gestures):
            self._by.setdefault((g.lexeme, g.source), []).append(i)

    def add(self, g: Gesture) -> int:
        """Add a gesture (e.g. a generated head gesture); returns its index."""
        self.gestures.append(g)
        i = len(self.gestures) - 1
        self._by.setdefault((g.lexeme, g.source), []).append(i)
        return i

    def lexemes(self) -> list[str]:
        """Sorted lexemes."""
        return sorted({k[0] for k in self._by})

    def sources(self, lexeme: str) -> list[str]:
        """Sources that have ``lexeme``, preferred first (mocap, starter, procedural)."""
        lex = normalize_lexeme(lexeme)
        order = ("mocap", "starter", "procedural")
        return [s for s in order if (lex, s) in self._by]

    def select(
        self,
        lexeme: str,
        *,
        mode: str | None = None,
        emotion: tuple[float, float] = (0.0, 0.0),
        style: str | None = None,
        source: str | None = None,
        variant: int = 0,
        flip: bool = False,
    ) -> Choice:
        """Pick the gesture(s) for a request (see the module docstring).

        Args:
            lexeme: any spelling ``normalize_lexeme`` accepts.
            mode: a ``HAND_MODES`` value, or None for the gesture's own.
            emotion: the character's ``(e, a)``.
            style: force one style (no blending); None: chosen by ``emotion``.
            source: "mocap", "starter" or "procedural"; None: motion capture first.
            variant: which take when a style has several (modulo their number).
            flip: mirror the result left/right (after ``mode``).

        Raises:
            UnknownLexeme: no such lexeme (or not from ``source``, or not in ``style``).
            ValueError: a bad ``mode``.
        """
        if mode is not None and mode not in HAND_MODES:
            raise ValueError(f"mode must be one of {', '.join(HAND_MODES)}, got {mode!r}")
        lex = normalize_lexeme(lexeme)
        srcs = self.sources(lex)
        if source is not None:
            srcs = [s for s in srcs if s == source]
        if not srcs:
            what = f"lexeme {lexeme!r}" + (f" from source {source!r}" if source else "")
            raise UnknownLexeme(f"no gesture with {what}; known: {', '.join(self.lexemes())}")
        idx = self._by[(lex, srcs[0])]
        by_style: dict[str, list[int]] = {}
        for i in idx:
            by_style.setdefault(self.gestures[i].style, []).append(i)
        if style is not None:
            if style not in by_style:
                raise UnknownLexeme(f"lexeme {lexeme!r} has no style {style!r}; styles: "
                                    f"{', '.join(sorted(by_style))}")  # fmt: skip
            a = b = _pick(by_style[style], variant)
            alpha = 0.0
        else:
            a, b, alpha = self._blend(by_style, emotion, variant)
        op, drop, performed = _mode_op(self.gestures[a].mode, mode)
        if flip:
            op = {OP_NONE: OP_MIRROR, OP_MIRROR: OP_NONE, OP_SYM_FROM_R: OP_SYM_FROM_L,
                  OP_SYM_FROM_L: OP_SYM_FROM_R}[op]  # fmt: skip
            drop = {"l": "r", "r": "l", "": ""}[drop]
            performed = {"LEFT_HAND": "RIGHT_HAND", "RIGHT_HAND": "LEFT_HAND"}.get(
                performed, performed)  # fmt: skip
        return Choice(a, b, alpha, op, drop, performed)

    def _blend(
        self, by_style: dict[str, list[int]], emotion: tuple[float, float], variant: int
    ) -> tuple[int, int, float]:
        if "normal" in by_style:
            neutral = "normal"
        else:  # the style nearest the centre of the disc stands in for neutral
            neutral = min(by_style, key=lambda s: float(np.hypot(
                *self.gestures[by_style[s][0]].emotion)))  # fmt: skip
        a = _pick(by_style[neutral], variant)
        others = [s for s in by_style if s != neutral]
        e = np.asarray(emotion, dtype=np.float64)
        if not others or float(np.hypot(*e)) < 1e-9:
            return a, a, 0.0
        pts = np.array([self.gestures[by_style[s][0]].emotion for s in others], np.float64)
        k = int(np.argmin(np.sum((pts - e) ** 2, axis=1)))
        p = pts[k]
        n2 = float(p @ p)
        alpha = float(np.clip(e @ p / n2, 0.0, 1.0)) if n2 > 1e-12 else 0.0
        b = _pick(by_style[others[k]], variant)
        return (a, b, alpha) if alpha > 0 else (a, a, 0.0)

    def entries(self) -> list[dict[str, Any]]:
        """One entry per (lexeme, source), see ``lexicon_entries``."""
        out = []
        for (lex, src), idx in sorted(self._by.items()):
            gs = [self.gestures[i] for i in idx]
            ref = next((g for g in gs if g.style == "normal"), gs[0])
            hands = any(g.mode in HAND_MODES for g in gs)
            modes = list(HAND_MODES) if hands else []
            out.append({
                "lexeme": lex, "source": src, "styles": sorted({g.style for g in gs}),
                "modes": modes, "native_mode": ref.mode,
                "sync_points": {k: round(v, 4) for k, v in ref.sync_dict().items()},
                "duration": round(ref.duration, 4), "filtered": ref.filtered,
            })  # fmt: skip
        return out


def _pick(idx: Sequence[int], variant: int) -> int:
    return int(idx[variant % len(idx)])


def _mode_op(native: str, want: str | None) -> tuple[int, str, str]:
    """(mode_op, drop_side, performed mode) for a gesture of ``native`` mode."""
    if want is None or native in NO_HAND_MODES or want == native:
        return OP_NONE, "", native
    if native in ("RIGHT_HAND", "LEFT_HAND"):
        if want == "BOTH_HANDS":
            return (OP_SYM_FROM_R if native == "RIGHT_HAND" else OP_SYM_FROM_L), "", want
        return OP_MIRROR, "", want
    # native both hands, one hand wanted: keep that hand, the other arm idles.
    return OP_NONE, ("l" if want == "RIGHT_HAND" else "r"), want


def apply_mode_ops(x: NDArray[np.float64], ops: NDArray[np.int64]) -> NDArray[np.float64]:
    """Apply ``Choice.mode_op`` per row: ``x (m, 25, 3)``, ``ops (m,)`` -> ``(m, 25, 3)``."""
    if not np.any(ops):
        return x
    m = mirror(x)
    out = np.where((ops == OP_MIRROR)[:, None, None], m, x)
    for op, other in ((OP_SYM_FROM_R, _SIDE_L), (OP_SYM_FROM_L, _SIDE_R)):
        rows = ops == op
        if rows.any():
            sym = np.where(other[:, None], m[rows], x[rows])
            out[rows] = np.where(_MID[:, None], 0.5 * (x[rows] + m[rows]), sym)
    return out


def side_mask(side: str) -> NDArray[np.bool_]:
    """``(25,)`` bool: the arm joints (clavicle to wrist) of side "l" or "r"."""
    return (_SIDE_L if side == "l" else _SIDE_R) & _ARMS


def lexicon_entries(lexicon: Lexicon) -> list[dict[str, Any]]:
    """The lexicon as plain data (for ``GET /lexicon``).

    Each entry: ``{"lexeme", "source" ("mocap" | "starter" | "procedural"), "styles",
    "modes" (the BML modes it can be performed in), "native_mode", "sync_points"
    ({name: seconds} of its neutral take, with extra strokes), "duration" (s),
    "filtered" (PCA filter on by default)}``, sorted by lexeme then source.
    """
    return lexicon.entries()

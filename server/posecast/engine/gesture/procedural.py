"""Procedural gestures keyed for a few joints, and analytic aiming of arms, head and spine.

These are the "gestures defined only for the arms, hands and head" of section 4: each key
gives exp maps for a handful of joints (shoulders, elbows, wrists, neck and head), every
other joint stays at the H-Anim neutral posture (identity, arms hanging down), and each
gesture starts and ends in that posture. The PCA filter (``pcafilter``) later fills in the
spine and shoulder girdle.

Keys and timing
---------------
A gesture is a list of keys ``(time, {joint: exp map})``; between keys every channel
follows a cubic ease (``3s^2 - 2s^3``: zero velocity at each key), linearly in exp-map
space. Keys sit at the seven BML sync points: start (neutral), ready (preparation done),
strokeStart, strokeEnd, relax, end (neutral); the stroke itself is the midpoint of the
segment leaving strokeStart, which is where an ease segment moves fastest, so the
stroke is the hand-speed peak of the stroke phase, the same rule ``gesture.detect_phases``
applies to motion capture. Gestures with several strokes (wave, beckon, shake, repeated
nods) list the later strokes as ``stroke:2``, ``stroke:3``, ...

Arm poses (``arm``) are written as anatomical angles in radians for one side: ``flex``
raises the arm forward, ``abd`` out to the side, ``twist`` turns the upper arm about its
own axis (positive: the forearm of a bent elbow swings outward), ``elbow`` bends the
elbow, ``etwist`` turns the forearm (positive: palm up when the forearm points forward),
``wflex`` bends the wrist up (back of the hand), ``wdev`` deviates it outward; the
left-side exp maps are the mirror of the right-side ones (``(x, y, z) -> (x, -y, -z)``).
Head angles: ``pitch`` > 0 looks down, ``yaw`` > 0 turns to the character's left (+X),
``roll`` > 0 tilts the head to its right; 40% goes to ``vc4`` (neck), 60% to ``skullbase``.

Aiming (``aim_arm``, ``aim_head``): a direction in character space (+Z forward, +X
left, +Y up) becomes the shoulder rotation taking the hanging arm (-Y) onto it, the elbow
slightly bent, and yaw/pitch of the neck and spine spread over the joints an influence
allows (``GAZE_INFLUENCE``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from posecast.engine.core import rotations as R
from posecast.engine.core.kinematics import fk_canonical
from posecast.engine.core.skeleton import CANONICAL, NUM_JOINTS, REST_ROOT_HEIGHT

__all__ = [
    "GAZE_INFLUENCE",
    "HEAD_LEXEMES",
    "PROCEDURAL_LEXEMES",
    "KeyedGesture",
    "aim_arm",
    "aim_spine",
    "arm",
    "bake_keys",
    "head",
    "head_gesture",
    "hold_gesture",
    "on_grid",
    "procedural_gestures",
]

_J = CANONICAL.index
Pose = Mapping[str, NDArray[np.float64]]

#: Database rate of baked procedural gestures, Hz.
BAKE_FPS = 30.0


def _exp(zxy: Sequence[float]) -> NDArray[np.float64]:
    q = R.quat_from_euler(np.asarray(zxy, dtype=np.float64), "ZXY")
    return np.asarray(R.expmap_from_quat(q), dtype=np.float64)


def arm(
    side: str, flex: float = 0.0, abd: float = 0.0, twist: float = 0.0, elbow: float = 0.0,
    etwist: float = 0.0, wflex: float = 0.0, wdev: float = 0.0,
) -> dict[str, NDArray[np.float64]]:  # fmt: skip
    """Exp maps of one arm (``side`` "l" or "r") from anatomical angles (module docstring)."""
    if side not in ("l", "r"):
        raise ValueError(f"side must be 'l' or 'r', got {side!r}")
    s = 1.0 if side == "l" else -1.0
    return {
        f"{side}_shoulder": _exp([s * abd, -flex, s * twist]),
        f"{side}_elbow": _exp([0.0, -elbow, s * etwist]),
        f"{side}_radiocarpal": _exp([s * wdev, -wflex, 0.0]),
    }


def head(pitch: float = 0.0, yaw: float = 0.0, roll: float = 0.0) -> dict[str, Any]:
    """Exp maps of neck (40%) and head (60%) for a head orientation (module docstring)."""
    return {
        "vc4": _exp([0.4 * roll, 0.4 * pitch, 0.4 * yaw]),
        "skullbase": _exp([0.6 * roll, 0.6 * pitch, 0.6 * yaw]),
    }


def both(**kw: float) -> dict[str, NDArray[np.float64]]:
    """Both arms in the same (mirrored) pose."""
    return {**arm("l", **kw), **arm("r", **kw)}


@dataclass(frozen=True, eq=False)
class KeyedGesture:
    """A gesture keyed for a few joints, baked at ``BAKE_FPS``.

    Attributes:
        lexeme: lower-case name.
        mode: "RIGHT_HAND", "LEFT_HAND", "BOTH_HANDS" or "HEAD".
        expmap: ``(F, 25, 3)`` float32 exp maps, neutral (0) at the first and last frame.
        sync: ``(7,)`` float64 seconds of the seven sync points from the start.
        keyed: ``(25,)`` bool, the joints the keys move.
        extra_sync: later strokes, ``(("stroke:2", seconds), ...)``.
    """

    lexeme: str
    mode: str
    expmap: NDArray[np.float32]
    sync: NDArray[np.float64]
    keyed: NDArray[np.bool_]
    extra_sync: tuple[tuple[str, float], ...] = field(default=())

    @property
    def fps(self) -> float:
        return BAKE_FPS

    @property
    def duration(self) -> float:
        return (self.expmap.shape[0] - 1) / BAKE_FPS


def _ease(s: NDArray[np.float64]) -> NDArray[np.float64]:
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def on_grid(times: Sequence[float] | NDArray[np.float64], fps: float = BAKE_FPS
            ) -> NDArray[np.float64]:  # fmt: skip
    """Key times rounded to the frame grid (so that every key is a frame), seconds."""
    t = np.rint(np.asarray(times, dtype=np.float64) * fps) / fps
    if t.ndim != 1 or t.size < 2 or t[0] != 0.0 or np.any(np.diff(t) <= 0):
        raise ValueError("key times must start at 0 and increase by at least one frame")
    return t


def bake_keys(
    times: Sequence[float] | NDArray[np.float64], poses: Sequence[Pose], fps: float = BAKE_FPS
) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Sample keys with eased segments.

    Args:
        times: K increasing key times, seconds, the first 0 (rounded with ``on_grid``).
        poses: K dicts joint name -> exp map ``(3,)``; missing joints are neutral.
        fps: sampling rate, Hz.

    Returns:
        ``(expmap (F, 25, 3) float32, keyed (25,) bool)`` with
        ``F = times[-1] * fps + 1``: the first and last frames are the first and last keys.
    """
    t = on_grid(times, fps)
    if len(poses) != t.size:
        raise ValueError(f"{t.size} key times but {len(poses)} poses")
    vals = np.zeros((t.size, NUM_JOINTS, 3))
    for i, p in enumerate(poses):
        for n, v in p.items():
            vals[i, _J[n]] = v
    nf = int(np.rint(t[-1] * fps)) + 1
    ft = np.arange(nf) / fps
    seg = np.clip(np.searchsorted(t, ft, side="right") - 1, 0, t.size - 2)
    s = _ease((ft - t[seg]) / (t[seg + 1] - t[seg]))[:, None, None]
    out = vals[seg] + s * (vals[seg + 1] - vals[seg])
    keyed = np.any(np.abs(vals) > 1e-9, axis=(0, 2))
    return out.astype(np.float32), keyed


def _gesture(
    lexeme: str, mode: str, keys: Sequence[tuple[float, Pose]], *, ready: int,
    strokes: Sequence[int], stroke_start: int, stroke_end: int, relax: int,
) -> KeyedGesture:  # fmt: skip
    """Bake a key list; arguments are key indices, ``strokes`` the segments (key i to
    i + 1) that are strokes: their midpoints are ``stroke``, ``stroke:2``, ..."""
    times = [float(x) for x in on_grid([k[0] for k in keys])]
    mids = [0.5 * (times[i] + times[i + 1]) for i in strokes]
    sync = np.array([0.0, times[ready], times[stroke_start], mids[0], times[stroke_end],
                     times[relax], times[-1]])  # fmt: skip
    if np.any(np.diff(sync) < 0):
        raise ValueError(f"{lexeme}: sync points out of order: {sync}")
    exp, keyed = bake_keys(times, [k[1] for k in keys])
    extra = tuple((f"stroke:{i + 2}", m) for i, m in enumerate(mids[1:]))
    return KeyedGesture(lexeme, mode, exp, sync, keyed, extra)


_N: dict[str, NDArray[np.float64]] = {}


def _merge(*poses: Pose) -> dict[str, NDArray[np.float64]]:
    out: dict[str, NDArray[np.float64]] = {}
    for p in poses:
        out.update(p)
    return out


def _arm_gestures() -> list[KeyedGesture]:
    out = []
    # beat: forearm forward, a quick downward flick of the hand.
    up = arm("r", flex=0.35, abd=0.15, twist=0.2, elbow=1.55, etwist=0.6, wflex=0.15)
    hi = arm("r", flex=0.38, abd=0.15, twist=0.2, elbow=1.7, etwist=0.6, wflex=0.3)
    lo = arm("r", flex=0.3, abd=0.15, twist=0.2, elbow=1.2, etwist=0.6, wflex=-0.15)
    out.append(_gesture("beat", "RIGHT_HAND",
                        [(0.0, _N), (0.5, up), (0.6, hi), (0.8, lo), (1.0, lo), (1.6, _N)],
                        ready=1, strokes=[2], stroke_start=2, stroke_end=3, relax=4))  # fmt: skip
    # point: the arm reaches forward, index along the forearm.
    half = arm("r", flex=1.05, abd=0.2, elbow=0.6)
    full = arm("r", flex=1.4, abd=0.15, elbow=0.12)
    out.append(_gesture("point", "RIGHT_HAND",
                        [(0.0, _N), (0.55, half), (0.6, half), (0.9, full), (1.5, full),
                         (2.1, _N)], ready=1, strokes=[2], stroke_start=2, stroke_end=3,
                        relax=4))  # fmt: skip
    # wave: hand up beside the head, the forearm swings side to side (elbow bend).
    w0 = arm("r", flex=0.3, abd=1.2, twist=1.57, elbow=1.7)
    wa = arm("r", flex=0.3, abd=1.2, twist=1.57, elbow=1.35)
    wb = arm("r", flex=0.3, abd=1.2, twist=1.57, elbow=2.05)
    out.append(_gesture("wave", "RIGHT_HAND",
                        [(0.0, _N), (0.6, w0), (0.72, wa), (0.97, wb), (1.22, wa), (1.47, wb),
                         (1.62, w0), (2.3, _N)], ready=1, strokes=[2, 3, 4], stroke_start=2,
                        stroke_end=5, relax=6))  # fmt: skip
    # shrug: elbows bent, forearms out, palms up, head tilted.
    s0 = _merge(both(flex=0.1, abd=0.1, twist=0.4, elbow=1.2, etwist=0.8), head(roll=0.05))
    s1 = _merge(both(flex=0.12, abd=0.22, twist=0.85, elbow=1.5, etwist=1.4, wflex=-0.4),
                head(roll=0.18, pitch=-0.05))  # fmt: skip
    out.append(_gesture("shrug", "BOTH_HANDS",
                        [(0.0, _N), (0.35, s0), (0.4, s0), (0.7, s1), (1.1, s1), (1.6, _N)],
                        ready=1, strokes=[2], stroke_start=2, stroke_end=3, relax=4))  # fmt: skip
    # offer (open palms): both forearms forward, opening outward, palms up.
    o0 = both(flex=0.35, abd=0.12, twist=0.1, elbow=1.35, etwist=1.0)
    o1 = both(flex=0.4, abd=0.3, twist=0.55, elbow=1.15, etwist=1.45, wflex=-0.2)
    out.append(_gesture("offer", "BOTH_HANDS",
                        [(0.0, _N), (0.45, o0), (0.5, o0), (0.8, o1), (1.3, o1), (1.9, _N)],
                        ready=1, strokes=[2], stroke_start=2, stroke_end=3, relax=4))  # fmt: skip
    # beckon (come here): palm up, the forearm and hand curl towards the body twice.
    b0 = arm("r", flex=0.5, abd=0.1, elbow=1.3, etwist=1.5)
    b1 = arm("r", flex=0.5, abd=0.1, elbow=1.9, etwist=1.5, wflex=0.6)
    out.append(_gesture("beckon", "RIGHT_HAND",
                        [(0.0, _N), (0.5, b0), (0.55, b0), (0.8, b1), (1.05, b0), (1.3, b1),
                         (1.5, b1), (2.1, _N)], ready=1, strokes=[2, 4], stroke_start=2,
                        stroke_end=5, relax=6))  # fmt: skip
    # stop: the arm pushes forward, the palm faces out (wrist bent up).
    p0 = arm("r", flex=0.9, abd=0.1, elbow=0.9, wflex=0.6)
    p1 = arm("r", flex=1.2, abd=0.1, elbow=0.35, wflex=1.1)
    out.append(_gesture("stop", "RIGHT_HAND",
                        [(0.0, _N), (0.45, p0), (0.5, p0), (0.7, p1), (1.4, p1), (2.0, _N)],
                        ready=1, strokes=[2], stroke_start=2, stroke_end=3, relax=4))  # fmt: skip
    return out


#: Head lexemes (BML ``head``): nod, shake, tilt.
HEAD_LEXEMES = ("nod", "shake", "tilt")
#: Largest angle of each head lexeme at amount 1, radians.
HEAD_AMPLITUDE = {"nod": 0.6, "shake": 0.7, "tilt": 0.5}


def head_gesture(lexeme: str, repetition: int = 1, amount: float = 0.5) -> KeyedGesture:
    """A head nod, shake or tilt.

    Args:
        lexeme: "nod" (pitch down and back), "shake" (yaw left-right) or "tilt" (roll,
            held): case-insensitive.
        repetition: number of nods / left-right cycles / (for tilt) hold periods, >= 1.
        amount: amplitude in [0, 1] of ``HEAD_AMPLITUDE`` (BML's default is 0.5).

    Returns:
        A ``KeyedGesture`` on ``vc4`` and ``skullbase`` with one stroke per repetition
        (``stroke:2``...). Raises ValueError on an unknown lexeme or bad values.
    """
    lex = lexeme.lower()
    if lex not in HEAD_LEXEMES:
        raise ValueError(f"head lexeme must be one of {', '.join(HEAD_LEXEMES)}, got {lexeme!r}")
    if not (isinstance(repetition, int) and 1 <= repetition <= 20):
        raise ValueError(f"repetition must be an integer in [1, 20], got {repetition!r}")
    if not (np.isfinite(amount) and 0.0 <= amount <= 1.0):
        raise ValueError(f"amount must lie in [0, 1], got {amount!r}")
    a = HEAD_AMPLITUDE[lex] * amount
    keys: list[tuple[float, Pose]] = [(0.0, _N)]
    t = 0.0
    if lex == "nod":  # down, partly up, down, ..., back to neutral
        strokes = []
        for k in range(repetition):
            strokes.append(len(keys) - 1)
            t += 0.3
            keys.append((t, head(pitch=a)))
            if k < repetition - 1:
                t += 0.25
                keys.append((t, head(pitch=0.15 * a)))
        last = len(keys) - 1
        keys.append((t + 0.45, _N))
        return _gesture(lex, "HEAD", keys, ready=0, strokes=strokes, stroke_start=0,
                        stroke_end=last, relax=last)  # fmt: skip
    if lex == "shake":  # turn one way, then swing across 2 * repetition times
        t = 0.25
        keys.append((t, head(yaw=a)))
        for k in range(2 * repetition):
            t += 0.3
            keys.append((t, head(yaw=-a if k % 2 == 0 else a)))
        last = len(keys) - 1
        keys.append((t + 0.3, _N))
        return _gesture(lex, "HEAD", keys, ready=1, strokes=list(range(1, last)),
                        stroke_start=1, stroke_end=last, relax=last)  # fmt: skip
    # tilt: tilt and hold (0.6 s per repetition)
    keys += [(0.3, head(roll=a)), (0.3 + 0.6 * repetition, head(roll=a))]
    keys.append((keys[-1][0] + 0.4, _N))
    return _gesture(lex, "HEAD", keys, ready=0, strokes=[0], stroke_start=0, stroke_end=1, relax=2)


def procedural_gestures() -> list[KeyedGesture]:
    """The built-in keyed lexicon: beat, point, wave, shrug, offer, beckon, stop, nod,
    shake, tilt (head lexemes at repetition 1, amount 0.5)."""
    return [*_arm_gestures(), *(head_gesture(h) for h in HEAD_LEXEMES)]


#: Lexemes of ``procedural_gestures``.
PROCEDURAL_LEXEMES = ("beat", "point", "wave", "shrug", "offer", "beckon", "stop", "nod",
                      "shake", "tilt")  # fmt: skip


# ---------------------------------------------------------------------------------------
# Aiming

_REST_Q = R.quat_identity((NUM_JOINTS,))
_, _REST_POS = fk_canonical(np.array([0.0, REST_ROOT_HEIGHT, 0.0]), _REST_Q)
_REST_POS.setflags(write=False)

#: Joints turned by gaze for each BML influence, with their share of the turn. The
#: skeleton has no eyes: EYES turns the head joint alone, by ``EYES_SHARE`` of the angle
#: (the eyes would do the rest).
GAZE_INFLUENCE: dict[str, dict[str, float]] = {
    "EYES": {"skullbase": 1.0},
    "NECK": {"vc4": 0.45, "vc2": 0.15, "skullbase": 0.4},
    "SHOULDER": {"vt6": 0.1, "vt1": 0.15, "vc4": 0.3, "vc2": 0.1, "skullbase": 0.35},
    "WAIST": {"vl5": 0.08, "vl1": 0.08, "vt10": 0.09, "vt6": 0.1, "vt1": 0.12, "vc4": 0.22,
              "vc2": 0.08, "skullbase": 0.23},
    "WHOLE": {"vl5": 0.12, "vl1": 0.1, "vt10": 0.1, "vt6": 0.1, "vt1": 0.1, "vc4": 0.2,
              "vc2": 0.06, "skullbase": 0.22},
}  # fmt: skip
EYES_SHARE = 0.35
#: Largest total yaw / pitch each influence can turn, radians.
GAZE_LIMITS: dict[str, tuple[float, float]] = {
    "EYES": (0.5, 0.4), "NECK": (1.3, 0.9), "SHOULDER": (1.6, 1.0), "WAIST": (2.0, 1.1),
    "WHOLE": (2.6, 1.2),
}  # fmt: skip


def _unit(v: ArrayLike) -> NDArray[np.float64]:
    d = np.asarray(v, dtype=np.float64)
    if d.shape != (3,) or not np.all(np.isfinite(d)):
        raise ValueError(f"direction must be 3 finite numbers, got {d!r}")
    n = float(np.linalg.norm(d))
    if n < 1e-9:
        raise ValueError("direction must not be the zero vector")
    return d / n


def aim_spine(direction: ArrayLike, influence: str = "NECK") -> dict[str, NDArray[np.float64]]:
    """Exp maps turning the head (and spine) toward a character-space direction.

    Yaw ``atan2(x, z)`` and pitch ``-asin(y)`` (> 0 looks down) are clipped to
    ``GAZE_LIMITS[influence]`` and spread over the joints of ``GAZE_INFLUENCE``.
    """
    inf = influence.upper()
    if inf not in GAZE_INFLUENCE:
        raise ValueError(f"influence must be one of {', '.join(GAZE_INFLUENCE)}, got "
                         f"{influence!r}")  # fmt: skip
    d = _unit(direction)
    yaw = float(np.arctan2(d[0], d[2]))
    pitch = float(-np.arcsin(np.clip(d[1], -1.0, 1.0)))
    ly, lp = GAZE_LIMITS[inf]
    yaw, pitch = float(np.clip(yaw, -ly, ly)), float(np.clip(pitch, -lp, lp))
    if inf == "EYES":
        yaw, pitch = EYES_SHARE * yaw, EYES_SHARE * pitch
    return {j: _exp([0.0, w * pitch, w * yaw]) for j, w in GAZE_INFLUENCE[inf].items()}


def aim_arm(direction: ArrayLike, side: str, elbow: float = 0.12) -> dict[str, Any]:
    """Exp maps pointing one arm along a character-space direction.

    The shoulder takes the hanging arm (-Y) onto ``direction`` by the shortest arc (the
    spine and clavicle at neutral), then the elbow bends by ``elbow`` radians; the
    direction is pulled into the half space in front of the shoulder's side (a person
    points behind by turning, which the spine does: see ``aim_spine``).
    """
    if side not in ("l", "r"):
        raise ValueError(f"side must be 'l' or 'r', got {side!r}")
    d = _unit(direction)
    # Across the body by at most ~30 degrees past the midline.
    s = 1.0 if side == "l" else -1.0
    if s * d[0] < -0.5:
        d = np.array([-0.5 * s, d[1], d[2]])
        d /= np.linalg.norm(d)
    q = R.quat_between(np.array([0.0, -1.0, 0.0]), d)
    return {
        f"{side}_shoulder": R.expmap_from_quat(q),
        f"{side}_elbow": _exp([0.0, -elbow, 0.0]),
    }


def shoulder_position(side: str) -> NDArray[np.float64]:
    """Character-space rest position ``(3,)`` of a shoulder joint, metres."""
    return np.array(_REST_POS[_J[f"{side}_shoulder"]])


def head_position() -> NDArray[np.float64]:
    """Character-space rest position ``(3,)`` of the head (skullbase), metres."""
    return np.array(_REST_POS[_J["skullbase"]])


def hold_gesture(
    lexeme: str, mode: str, pose: Pose, ready: float = 0.5, hold: float = 1.0,
    relax: float = 0.6,
) -> KeyedGesture:  # fmt: skip
    """Neutral -> ``pose`` in ``ready`` s, held ``hold`` s, back in ``relax`` s.

    Sync points: ready and strokeStart at the arrival, stroke a quarter into the hold
    (the pose is reached and still), strokeEnd and relax at the end of the hold. Used for
    pointing and gaze (their pose comes from the aim functions).
    """
    if not (ready > 0 and hold > 0 and relax > 0):
        raise ValueError("ready, hold and relax must be > 0 seconds")
    t = on_grid([0.0, ready, ready + hold, ready + hold + relax])
    exp, keyed = bake_keys(t, [_N, pose, pose, _N])
    ready, hold = t[1], t[2] - t[1]
    sync = np.array([0.0, ready, ready, ready + 0.25 * hold, t[2], t[2], t[3]])
    return KeyedGesture(lexeme, mode, exp, sync, keyed)

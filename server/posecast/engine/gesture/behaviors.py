"""What each BML behaviour makes a character do, before timing: motions and side effects.

``BehaviorBuilder`` turns one behaviour for one character into a ``Motion`` (the gesture
clip(s), their sync points in clip time and natural time, modifiers, filter and weights)
or, for postures, into side effects on the idle engine; the realizer then times it
(``schedule``) and plays it (``layers``). Failures raise ``Skip`` with a BML warning type.

Behaviours
----------
* ``gesture``: a lexicon entry (``gesture.Lexicon``: motion capture first, then
  procedural), mode LEFT_HAND / RIGHT_HAND / BOTH_HANDS (mirrored / symmetrised /
  one arm left to idle), the style nearest the character's emotion blended with the
  neutral take. Procedural gestures are PCA-filtered, motion capture is not (both
  configurable); a procedural gesture's tempo and amplitude follow the character's
  activation ``a``: natural timing times ``1 - PROC_TEMPO * a``, amplitude times
  ``1 + PROC_AMPLITUDE * a`` (there are no recorded styles to blend).
* ``head``: NOD, SHAKE, TILT with ``repetition`` and ``amount``
  (``procedural.head_gesture``), additive over other layers; each repetition's stroke is
  ``stroke``, ``stroke:2``, ...
* ``pointing``: the arm (``mode``, default the side of the target) aimed at the target
  (``procedural.aim_arm``), the head turned 60% of the way toward it, PCA-filtered so
  the trunk follows; natural timing ``POINT_TIMING``.
* ``gaze`` (held: start, ready, relax, end) / ``gazeShift`` and ``headDirectionShift``
  (lasting: held until the next gaze of that character): head and spine turn toward
  the target; ``influence`` EYES / NECK (default) / SHOULDER / WAIST / WHOLE picks the
  joints (``procedural.GAZE_INFLUENCE``); ``offsetAngle`` (degrees) and
  ``offsetDirection`` turn the direction. Not filtered (the aim is exact).
* ``posture`` (held until its relax) / ``postureShift`` (lasting): stance STANDING (other
  stances cannot be realized: the idle engine's characters stand) and ``<pose lexeme>``
  (the ``part`` is not used): resting postures ``POSTURE_LEXEMES`` (LEAN_LEFT /
  WEIGHT_LEFT / LEFT, LEAN_RIGHT / WEIGHT_RIGHT / RIGHT, NEUTRAL / BOTH / WEIGHT_BOTH /
  BALANCED / STAND / STANDING) become ``Crowd.request_shift``; emotional postures (a
  Bandai style name: HAPPY, SAD, ANGRY, PROUD, TIRED, NOT_CONFIDENT, OLD, ...; an alias
  of ``EMOTIONAL_POSTURE_ALIASES``: DEJECTED, SLUMPED, UPRIGHT, CONFIDENT, HESITANT, ...;
  or any emotion word of ``emotion.EMOTION_ANGLES`` at intensity ``POSTURE_INTENSITY``)
  set the character's emotion, whose resting postures and shifts the idle engine then
  plays (section 3.3). A held posture restores the previous posture / emotion at relax.
* ``speech``: it lasts ``len(text) / speech_rate`` seconds (14 characters per second by
  default, about 150 words a minute); a mark sits at its character offset over the rate
  unless the sender gave its time. With TTS visemes (``posecast:visemes``) it lasts until
  the last viseme (0.1 s more if that is not a silence) and an untimed mark sits at its
  share of the text. The mouth moves with it (``face_speech``: ``face.speech``).
* ``faceLexeme`` / ``faceFacs`` / ``faceShift`` (``face``): a lexeme of
  ``face.expressions.FACE_LEXEMES`` or an action unit of ``face.units.AUS`` on a side, at
  ``amount``; natural timing ``FACE_TIMING`` (start, attackPeak, ready, strokeStart, stroke,
  strokeEnd, relax, end) or ``FACE_SHIFT_TIME`` for a shift, which then holds.
* ``wait``: ``max-wait`` seconds (0 if not given), stretchable by constraints.

Targets (pointing, gaze): ``"x,y,z"`` (commas or spaces) is a *direction* in the scene
frame; a name set with ``Realizer.set_point`` is a point in the scene (metres); another
character's id is that character's head. Directions are taken from the character's
head (gaze) or shoulder (pointing) in its rest pose. Targets are resolved once, when the
behaviour is created.

Overrides (``posecast:`` attributes of a behaviour, or of the block for all of its
behaviours; JSON keys of the same name), ``parse_settings``: ``upperWeight`` (0..1,
default 0.75), ``fade`` (seconds, default 0.5), ``filter`` (on / off), ``filterMode``
(regress: the learned dependent-joint model, the default; scale: the paper's PC-scaling
filter; map), ``filterStart``, ``filterWidth``, ``filterShape`` (step / ramp / cosine:
the scaling filter's shape, so they select "scale" unless ``filterMode`` is given),
``protect`` (joint names: not mixed with idle, weight 1, and not filtered or estimated),
``scale`` (amplitude, (0, 3]), ``flip`` (true / false), ``style`` (force a style),
``source`` (mocap / starter / procedural), ``hold`` (seconds a pointing or gaze holds
when nothing else decides), ``character`` (ids: the behaviour runs on these characters of
the block only).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core import rotations as R
from posecast.engine.core.emotion import (
    EMOTION_ANGLES,
    STYLES,
    emotion_direction,
    normalize_emotion_name,
)
from posecast.engine.core.feedback import BehaviorLike, WarningEvent
from posecast.engine.core.skeleton import NUM_JOINTS, UPPER_MASK
from posecast.engine.database.motiondb import SYNC_POINTS, Posture
from posecast.engine.face.expressions import lexeme_au
from posecast.engine.face.speech import viseme_name
from posecast.engine.face.units import au_vector, to_arkit
from posecast.engine.gesture.layers import KNOTS
from posecast.engine.gesture.lexicon import OP_NONE, Choice, Gesture, Lexicon, UnknownLexeme
from posecast.engine.gesture.pcafilter import MODES, FilterSpec, joint_mask
from posecast.engine.gesture.procedural import (
    EYES_SHARE,
    GAZE_INFLUENCE,
    GAZE_LIMITS,
    HEAD_LEXEMES,
    KeyedGesture,
    aim_arm,
    aim_spine,
    bake_keys,
    head_gesture,
    head_position,
    hold_gesture,
    shoulder_position,
)
from posecast.engine.simulation import Simulation

__all__ = [
    "EMOTIONAL_POSTURE_ALIASES",
    "POSTURE_LEXEMES",
    "BehaviorBuilder",
    "FacePlan",
    "Motion",
    "PostureTiming",
    "Settings",
    "Skip",
    "parse_settings",
]

#: Procedural gestures: tempo and amplitude change per unit of activation.
PROC_TEMPO = 0.25
PROC_AMPLITUDE = 0.2
#: Natural timing of the behaviours the lexicon does not time, seconds.
POINT_TIMING = (0.5, 1.0, 0.6)  # reach, hold, return
GAZE_TIMING = (0.4, 1.5, 0.4)
POSTURE_TIMING = (1.0, 2.0, 1.0)  # ready, held until relax, end
SHIFT_TIME = 0.4
#: Natural timing of faceLexeme / faceFacs (the eight sync points), and a faceShift's.
FACE_TIMING = (0.0, 0.3, 0.3, 0.3, 0.45, 0.6, 1.6, 2.0)
FACE_SHIFT_TIME = 0.5
#: Emotional posture intensity of a plain emotion word.
POSTURE_INTENSITY = 0.7

POSTURE_LEXEMES: Mapping[str, Posture] = {
    "LEAN_LEFT": Posture.LEFT, "WEIGHT_LEFT": Posture.LEFT, "LEFT": Posture.LEFT,
    "LEAN_RIGHT": Posture.RIGHT, "WEIGHT_RIGHT": Posture.RIGHT, "RIGHT": Posture.RIGHT,
    "NEUTRAL": Posture.BOTH, "BOTH": Posture.BOTH, "WEIGHT_BOTH": Posture.BOTH,
    "BALANCED": Posture.BOTH, "STAND": Posture.BOTH, "STANDING": Posture.BOTH,
}  # fmt: skip
EMOTIONAL_POSTURE_ALIASES: Mapping[str, str] = {
    "dejected": "sad", "slumped": "tired", "upright": "proud", "confident": "proud",
    "hesitant": "not-confident", "insecure": "not-confident", "energetic": "active",
    "aggressive": "angry", "cheerful": "happy",
}  # fmt: skip


class Skip(Exception):
    """A behaviour that cannot be created: ``kind`` is the BML warning type."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind


@dataclass
class Settings:
    """Per-request settings (defaults from the realizer, overridden by attributes)."""

    upper_weight: float
    fade: float
    filter_on: bool | None  # None: the gesture's default
    spec: FilterSpec
    protect: NDArray[np.bool_]
    scale: float = 1.0
    flip: bool = False
    style: str | None = None
    source: str | None = None
    hold: float | None = None
    characters: tuple[str, ...] | None = None


@dataclass
class Motion:
    """What one character performs for one behaviour, before timing.

    Attributes:
        a, b: the neutral and the emotional take (the same object when not blending).
        alpha: blend weight of ``b``.
        names: knot names (sync points in time order, at most ``layers.KNOTS``).
        clip_a, clip_b: ``(k,)`` seconds of each name in the clip of ``a`` / ``b``.
        natural: ``(k,)`` natural seconds of each name (tempo applied), the schedule's input.
        mode_op, drop_side: see ``gesture.Choice``.
        scale: amplitude factor.
        filtered: apply the PCA filter.
        keyed, priority: ``(25,)`` joints it specifies, combination priority.
        additive: added over other layers (head gestures).
        persistent: held after its end (gaze shifts).
        dynamic: its clip was made for this request (stored in the bank per row).
    """

    a: Gesture | KeyedGesture
    b: Gesture | KeyedGesture
    alpha: float
    names: tuple[str, ...]
    clip_a: NDArray[np.float64]
    clip_b: NDArray[np.float64]
    natural: NDArray[np.float64]
    mode_op: int = OP_NONE
    drop_side: str = ""
    scale: float = 1.0
    filtered: bool = False
    keyed: NDArray[np.bool_] = field(default_factory=lambda: UPPER_MASK.copy())
    priority: NDArray[np.float32] = field(default_factory=lambda: np.ones(NUM_JOINTS, np.float32))
    additive: bool = False
    persistent: bool = False
    dynamic: bool = False
    eyes: tuple[float, float, float, float] | None = None  # gaze: eye yaw, pitch, head's


@dataclass
class FacePlan:
    """A face behaviour: sync names, natural times, the blendshape target ``(52,)`` at its
    peak, and whether it lasts (faceShift)."""

    names: tuple[str, ...]
    natural: NDArray[np.float64]
    target: NDArray[np.float32]
    persistent: bool


@dataclass
class PostureTiming:
    """A posture behaviour: its sync names, natural times and per-character side effects
    (``(sync name, action(tick))`` pairs run when the sync point is reached)."""

    names: tuple[str, ...]
    natural: NDArray[np.float64]
    actions: dict[str, list[tuple[str, Callable[[int], None]]]]


def _is_true(v: str) -> bool:
    s = v.strip().lower()
    if s in ("1", "true", "yes", "on"):
        return True
    if s in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"expected true or false, got {v!r}")


def parse_settings(attrs: Mapping[str, str], base: Settings, ident: str, chars: list[str],
                   warns: list[WarningEvent]) -> Settings:  # fmt: skip
    """``base`` overridden by the ``posecast:`` attributes in ``attrs`` (module docstring).

    A bad value adds a CUSTOM_ATTRIBUTE_NOT_SUPPORTED warning (one per character) to
    ``warns`` and keeps the base value.
    """
    s = copy.copy(base)
    if not any(key.startswith("posecast:") for key in attrs):
        return s
    start, width, shape, mode = s.spec.start, s.spec.width, s.spec.shape, s.spec.mode
    shaped = False  # a filterStart/Width/Shape asks for the paper's filter
    for key, value in attrs.items():
        if not key.startswith("posecast:"):
            continue
        name = key.split(":", 1)[1]
        try:
            if name == "upperWeight":
                v = float(value)
                if not 0.0 <= v <= 1.0:
                    raise ValueError("must lie in [0, 1]")
                s.upper_weight = v
            elif name == "fade":
                v = float(value)
                if not (v >= 0 and math.isfinite(v)):
                    raise ValueError("must be >= 0 seconds")
                s.fade = v
            elif name == "filter":
                s.filter_on = _is_true(value)
            elif name == "filterStart":
                start, shaped = float(value), True
            elif name == "filterWidth":
                width, shaped = float(value), True
            elif name == "filterShape":
                shape, shaped = value.strip().lower(), True
            elif name == "filterMode":
                if value.strip().lower() not in MODES:
                    raise ValueError(f"must be one of {', '.join(MODES)}")
                mode = value.strip().lower()
            elif name == "protect":
                s.protect = s.protect | joint_mask(value)
            elif name == "scale":
                v = float(value)
                if not (0.0 < v <= 3.0):
                    raise ValueError("must lie in (0, 3]")
                s.scale = v
            elif name == "flip":
                s.flip = _is_true(value)
            elif name == "style":
                s.style = value.strip().lower()
            elif name == "source":
                if value not in ("mocap", "starter", "procedural"):
                    raise ValueError("must be mocap, starter or procedural")
                s.source = value
            elif name == "hold":
                v = float(value)
                if not (v > 0 and math.isfinite(v)):
                    raise ValueError("must be > 0 seconds")
                s.hold = v
            elif name in ("character", "characters"):
                s.characters = tuple(value.replace(",", " ").split())
            elif name != "characterIds":
                warns += [WarningEvent(ident, "CUSTOM_ATTRIBUTE_NOT_SUPPORTED",
                                       f"unknown attribute {key!r}; ignored", c)
                          for c in chars]  # fmt: skip
        except ValueError as e:
            warns += [WarningEvent(ident, "CUSTOM_ATTRIBUTE_NOT_SUPPORTED",
                                   f"{key}={value!r}: {e}; the default is used", c)
                      for c in chars]  # fmt: skip
    if shaped and "posecast:filterMode" not in attrs:
        mode = "scale"
    try:
        s.spec = FilterSpec(start, width, shape, mode)
    except ValueError as e:
        warns += [
            WarningEvent(
                ident, "CUSTOM_ATTRIBUTE_NOT_SUPPORTED", f"filter: {e}; the default is used", c
            )
            for c in chars
        ]
    return s


# ------------------------------------------------------------------ planning


class BehaviorBuilder:
    """Makes ``Motion`` s for a realizer (see the module docstring).

    Args:
        sim: the simulation (characters, placements, emotions).
        lexicon: the gestures.
        points: the realizer's named scene points (shared, looked up at creation).
        rng: picks among several takes of a gesture.
        speech_rate: characters per second.
        filter_mocap: PCA-filter motion-capture gestures by default.
    """

    def __init__(
        self, sim: Simulation, lexicon: Lexicon, points: Mapping[str, Any],
        rng: np.random.Generator, speech_rate: float, filter_mocap: bool,
    ) -> None:  # fmt: skip
        self.sim = sim
        self.lexicon = lexicon
        self.points = points
        self.rng = rng
        self.speech_rate = speech_rate
        self.filter_mocap = filter_mocap

    def emotion(self, char: str) -> tuple[float, float]:
        return self.sim.emotion(char)

    def motion_from(self, ch: Choice, s: Settings, emotion: tuple[float, float]) -> Motion:
        ga, gb = self.lexicon.gestures[ch.a], self.lexicon.gestures[ch.b]
        da = ga.sync_dict()
        names = knot_names(da)
        ca = np.array([da[n] for n in names])
        if ch.b != ch.a:
            db_ = gb.sync_dict()
            cb = np.array([db_.get(n, da[n]) for n in names])
        else:
            cb = ca
        nat = (1.0 - ch.alpha) * ca + ch.alpha * cb
        scale = s.scale
        if ga.source == "procedural":
            act = float(emotion[1])
            nat = nat * (1.0 - PROC_TEMPO * act)
            scale *= 1.0 + PROC_AMPLITUDE * act
        filtered = ga.filtered if s.filter_on is None else s.filter_on
        if ga.source != "procedural" and s.filter_on is None:
            filtered = self.filter_mocap
        return Motion(ga, gb, ch.alpha, names, ca, cb, np.maximum.accumulate(nat),
                       ch.mode_op, ch.drop_side, scale, filtered, ga.keyed.copy(),
                       ga.priority.copy())  # fmt: skip

    def gesture(self, beh: BehaviorLike, char: str, s: Settings) -> Motion:
        lexeme = str(getattr(beh, "lexeme", "") or "")
        mode = getattr(beh, "mode", None)
        mode = str(mode) if mode is not None else None
        emo = self.emotion(char)
        try:
            ch = self.lexicon.select(lexeme, mode=mode, emotion=emo, style=s.style,
                                     source=s.source, flip=s.flip,
                                     variant=int(self.rng.integers(1 << 30)))  # fmt: skip
        except UnknownLexeme as e:
            raise Skip("CANNOT_CREATE_BEHAVIOR", str(e)) from None
        except ValueError as e:
            raise Skip("CANNOT_CREATE_BEHAVIOR", str(e)) from None
        return self.motion_from(ch, s, emo)

    def keyed_motion(self, k: KeyedGesture, filtered: bool, **kw: Any) -> Motion:
        d = {n: float(t) for n, t in zip(SYNC_POINTS, k.sync, strict=True)}
        d.update(dict(k.extra_sync))
        names = knot_names(d)
        c = np.array([d[n] for n in names])
        prio = np.where(k.keyed, 1.0, 0.1).astype(np.float32)
        return Motion(k, k, 0.0, names, c, c, c.copy(), filtered=filtered, keyed=k.keyed,
                       priority=prio, dynamic=True, **kw)  # fmt: skip

    def head(self, beh: BehaviorLike) -> Motion:
        lex = str(getattr(beh, "lexeme", "") or "").lower()
        if lex not in HEAD_LEXEMES:
            raise Skip(
                "CANNOT_CREATE_BEHAVIOR",
                f"head lexeme {lex.upper()!r} is not "
                f"supported; known: {', '.join(h.upper() for h in HEAD_LEXEMES)}",
            )
        try:
            k = head_gesture(lex, int(getattr(beh, "repetition", 1)),
                             float(getattr(beh, "amount", 0.5)))  # fmt: skip
        except ValueError as e:
            raise Skip("CANNOT_CREATE_BEHAVIOR", str(e)) from None
        return self.keyed_motion(k, True, additive=True)

    def direction(self, target: str, char: str, origin: NDArray[np.float64]
                   ) -> NDArray[np.float64]:  # fmt: skip
        """Character-space unit direction toward ``target`` from ``origin`` (char space)."""
        sim = self.sim
        (px, py, pz), heading = sim.placement(char)
        c, s_ = math.cos(-heading), math.sin(-heading)
        vec = numbers(target)
        if vec is not None:  # a direction in the scene frame
            if not np.all(np.isfinite(vec)) or np.linalg.norm(vec) < 1e-9:
                raise Skip("NO_SUCH_TARGET", f"target direction {target!r} is not a direction")
            local = np.array([c * vec[0] + s_ * vec[2], vec[1], -s_ * vec[0] + c * vec[2]])
            return local / np.linalg.norm(local)
        world: NDArray[np.float64] | None = None
        name = target.strip()
        if name in self.points:
            world = np.array(self.points[name])
        elif name in sim.characters and name != char:
            (ox, oy, oz), _ = sim.placement(name)
            world = np.array([ox, oy, oz]) + head_position()
        if world is None:
            raise Skip("NO_SUCH_TARGET", f"no target {target!r}: give a direction 'x,y,z', a "
                        "named point (set_point) or a character id")  # fmt: skip
        rel = world - np.array([px, py, pz])
        local = np.array([c * rel[0] + s_ * rel[2], rel[1], -s_ * rel[0] + c * rel[2]])
        d = local - origin
        n = float(np.linalg.norm(d))
        if n < 1e-6:
            raise Skip("NO_SUCH_TARGET", f"target {target!r} is where the character is")
        return d / n

    def pointing(self, beh: BehaviorLike, char: str, s: Settings) -> Motion:
        target = str(getattr(beh, "target", "") or "")
        mode = getattr(beh, "mode", None)
        mode = str(mode) if mode is not None else None
        d0 = self.direction(target, char, head_position())
        if mode is None:
            mode = "LEFT_HAND" if d0[0] >= 0 else "RIGHT_HAND"
        sides = {"LEFT_HAND": "l", "RIGHT_HAND": "r", "BOTH_HANDS": "lr"}[mode]
        if s.flip:
            sides = sides.translate(str.maketrans("lr", "rl"))
        pose: dict[str, Any] = {}
        for side in sides:
            pose.update(aim_arm(self.direction(target, char, shoulder_position(side)), side))
        pose.update({j: 0.6 * v for j, v in aim_spine(d0, "NECK").items()})
        reach, hold, back = POINT_TIMING
        k = hold_gesture("pointing", mode, pose, reach, s.hold or hold, back)
        filt = True if s.filter_on is None else s.filter_on
        return self.keyed_motion(k, filt)

    def gaze(self, beh: BehaviorLike, char: str, s: Settings) -> Motion:
        kind = str(beh.type)
        target = str(getattr(beh, "target", "") or "")
        inf = getattr(beh, "influence", None)
        influence = str(inf) if inf is not None else "NECK"
        if influence not in GAZE_INFLUENCE:
            raise Skip("CANNOT_CREATE_BEHAVIOR", f"gaze influence {influence!r} is unknown")
        d = self.direction(target, char, head_position())
        angle = float(getattr(beh, "offset_angle", 0.0) or 0.0)
        od = getattr(beh, "offset_direction", None)
        if angle and od is not None:
            d = offset_direction(d, math.radians(angle), str(od))
        pose = aim_spine(d, influence)
        eyes = gaze_eyes(d, influence)
        filt = False if s.filter_on is None else s.filter_on
        if kind == "gaze":
            ready, hold, back = GAZE_TIMING
            k = hold_gesture("gaze", "HEAD", pose, ready, s.hold or hold, back)
            return self.keyed_motion(k, filt, eyes=eyes)  # its relax is the end of the hold
        exp, keyed = bake_keys([0.0, SHIFT_TIME], [{}, pose])
        sync = np.array([0.0, SHIFT_TIME, SHIFT_TIME, SHIFT_TIME, SHIFT_TIME, SHIFT_TIME,
                         SHIFT_TIME])  # fmt: skip
        k = KeyedGesture(kind, "HEAD", exp, sync, keyed)
        return self.keyed_motion(k, filt, persistent=True, eyes=eyes)

    def face(self, beh: BehaviorLike) -> FacePlan:
        """The target and timing of a faceLexeme, faceFacs or faceShift."""
        kind = str(beh.type)
        amount = float(getattr(beh, "amount", 0.5))
        lexeme = getattr(beh, "lexeme", None)
        try:
            if lexeme is not None:
                au = lexeme_au(str(lexeme), amount)
            else:
                side = str(getattr(beh, "side", "BOTH") or "BOTH")
                au = au_vector({int(getattr(beh, "au", -1)): amount}, side)
        except ValueError as e:
            what = f"lexeme={lexeme!r}" if lexeme is not None else f"au={getattr(beh, 'au', None)}"
            raise Skip("CANNOT_CREATE_BEHAVIOR", f"{kind} {what}: {e}") from None
        target = to_arkit(au)
        if kind == "faceShift":
            return FacePlan(("start", "end"), np.array([0.0, FACE_SHIFT_TIME]), target, True)
        return FacePlan(FACE_SYNC, np.array(FACE_TIMING), target, False)

    def speech(self, beh: BehaviorLike) -> tuple[tuple[str, ...], NDArray[np.float64]]:
        text = str(getattr(beh, "text", "") or "")
        marks = list(getattr(beh, "marks", ()) or ())
        visemes = list(getattr(beh, "visemes", ()) or ())
        dur = len(text) / self.speech_rate
        per_char = 1.0 / self.speech_rate
        if visemes:
            last = visemes[-1]
            dur = float(last.time) + (0.0 if viseme_name(str(last.viseme)) == "sil" else 0.1)
            per_char = dur / max(len(text), 1)
        names = ["start"]
        times = [0.0]
        for m in marks:
            t = m.time if m.time is not None else m.offset * per_char
            names.append(str(m.id))
            times.append(max(float(t), times[-1]))
        names.append("end")
        times.append(max(dur, times[-1]))
        return tuple(names), np.array(times)

    def posture(self, beh: BehaviorLike, chars: list[str]) -> PostureTiming:
        """Timing and side effects of a posture / postureShift on ``chars``."""
        kind = str(beh.type)
        stance = getattr(beh, "stance", None)
        if stance is not None and str(stance) != "STANDING":
            raise Skip("CANNOT_CREATE_BEHAVIOR", f"stance {stance} is not supported: the idle "
                        "engine's characters stand")  # fmt: skip
        resting: Posture | None = None
        emotion: tuple[float, float] | None = None
        for pp in getattr(beh, "poses", ()) or ():
            lex = str(pp.lexeme)
            key = lex.upper().replace("-", "_").replace(" ", "_")
            if key in POSTURE_LEXEMES:
                resting = POSTURE_LEXEMES[key]
                continue
            emotion = posture_emotion(lex)
            if emotion is None:
                raise Skip("CANNOT_CREATE_BEHAVIOR", f"posture lexeme {lex!r} is unknown; "
                            f"resting postures: {', '.join(POSTURE_LEXEMES)}; emotional: a "
                            "style or emotion name")  # fmt: skip
        ready, held, back = POSTURE_TIMING
        if kind == "posture":
            names: tuple[str, ...] = ("start", "ready", "relax", "end")
            nat = np.array([0.0, ready, ready + held, ready + held + back])
        else:
            names, nat = ("start", "end"), np.array([0.0, ready])
        plan = PostureTiming(names, nat, {})
        sim = self.sim
        for c in chars:
            acts: list[tuple[str, Callable[[int], None]]] = []
            slot = sim.get(c).slot
            saved: dict[str, Any] = {}

            def start(tick: int, c: str = c, slot: int = slot, saved: dict[str, Any] = saved,
                      resting: Posture | None = resting,
                      emotion: tuple[float, float] | None = emotion) -> None:  # fmt: skip
                if c not in sim.characters:
                    return
                saved["category"] = int(sim.crowd.category[slot])
                saved["emotion"] = tuple(float(v) for v in sim.crowd.emotion_target[slot])
                if resting is not None:
                    sim.crowd.request_shift(slot, int(resting), tick)
                if emotion is not None:
                    sim.set_emotion(c, emotion[0], emotion[1])

            acts.append(("start", start))
            if kind == "posture":

                def restore(tick: int, c: str = c, slot: int = slot,
                            saved: dict[str, Any] = saved) -> None:  # fmt: skip
                    if c not in sim.characters or not saved:
                        return
                    if resting is not None:
                        sim.crowd.request_shift(slot, int(saved["category"]), tick)
                    if emotion is not None:
                        e, a = saved["emotion"]
                        sim.set_emotion(c, e, a)
                    saved.clear()

                acts.append(("relax", restore))
            plan.actions[c] = acts
        return plan


#: The sync points of faceLexeme and faceFacs (``formats.bmltypes.FACE_SYNC_POINTS``).
FACE_SYNC = ("start", "attackPeak", "ready", "strokeStart", "stroke", "strokeEnd", "relax", "end")


def gaze_eyes(d: NDArray[np.float64], influence: str) -> tuple[float, float, float, float]:
    """Eye yaw and pitch (+ up) toward the character-space unit direction ``d`` from the
    head, and the part of it the head turns (what ``aim_spine`` gives), radians."""
    yaw = math.atan2(float(d[0]), float(d[2]))
    pitch = math.asin(max(-1.0, min(1.0, float(d[1]))))
    ly, lp = GAZE_LIMITS[influence]
    hy, hp = max(-ly, min(ly, yaw)), max(-lp, min(lp, pitch))
    if influence == "EYES":
        hy, hp = EYES_SHARE * hy, EYES_SHARE * hp
    return yaw, pitch, hy, hp


def numbers(text: str) -> NDArray[np.float64] | None:
    """``"x,y,z"`` (commas or spaces) as ``(3,)`` float64, or None if it is not that."""
    parts = text.replace(",", " ").split()
    if len(parts) != 3:
        return None
    try:
        return np.array([float(v) for v in parts])
    except ValueError:
        return None


def knot_names(d: Mapping[str, float]) -> tuple[str, ...]:
    """The seven sync points plus the first extra strokes (``KNOTS`` in all), by time."""
    extra = [n for n in d if n not in SYNC_POINTS][: KNOTS - len(SYNC_POINTS)]
    names = [*SYNC_POINTS, *extra]
    rank = {n: i for i, n in enumerate(names)}
    return tuple(sorted(names, key=lambda n: (d[n], rank[n])))


def offset_direction(d: NDArray[np.float64], angle: float, direction: str) -> NDArray[np.float64]:
    """Turn a character-space direction by ``angle`` radians toward a BML offsetDirection."""
    yaw = {"LEFT": 1.0, "RIGHT": -1.0, "UPLEFT": 0.7071, "DOWNLEFT": 0.7071,
           "UPRIGHT": -0.7071, "DOWNRIGHT": -0.7071}.get(direction, 0.0)  # fmt: skip
    up = {"UP": 1.0, "DOWN": -1.0, "UPLEFT": 0.7071, "UPRIGHT": 0.7071, "DOWNLEFT": -0.7071,
          "DOWNRIGHT": -0.7071}.get(direction, 0.0)  # fmt: skip
    q = R.quat_mul(R.quat_from_axis_angle(np.array([0.0, 1.0, 0.0]), yaw * angle),
                   R.quat_from_axis_angle(np.array([-1.0, 0.0, 0.0]), up * angle))  # fmt: skip
    return np.asarray(R.quat_rotate(q, d), dtype=np.float64)


def posture_emotion(lexeme: str) -> tuple[float, float] | None:
    """The disc point of an emotional posture lexeme, or None."""
    key = lexeme.strip().lower().replace("_", "-").replace(" ", "-")
    key = EMOTIONAL_POSTURE_ALIASES.get(key, key)
    if key in STYLES:
        return STYLES[key].point
    name = normalize_emotion_name(key)
    if name in EMOTION_ANGLES or name == "neutral":
        e, a = emotion_direction(name)
        return POSTURE_INTENSITY * e, POSTURE_INTENSITY * a
    return None

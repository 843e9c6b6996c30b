"""The data model of parsed BML blocks: sync references, behaviours, constraints, blocks.

Plain frozen dataclasses the realizer schedules from; ``posecast.formats.bml`` reads XML and
JSON into them (its docstring describes the formats). Times are seconds.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from enum import StrEnum

from posecast.engine.database.motiondb import SYNC_POINTS as SYNC_POINTS

# the namespaces and the behaviours' sync points live with the feedback forms
from .bmlfeedback import BEHAVIOR_SYNC_POINTS as BEHAVIOR_SYNC_POINTS
from .bmlfeedback import BML_NS as BML_NS
from .bmlfeedback import FACE_SYNC_POINTS as FACE_SYNC_POINTS
from .bmlfeedback import POSECAST_NS as POSECAST_NS
from .bmlfeedback import SEVEN_SYNC_POINTS as SEVEN_SYNC_POINTS
from .bmlfeedback import WarningFeedback, WarningType

DEFAULT_MAX_BEHAVIORS = 256
DEFAULT_MAX_CONSTRAINTS = 256
#: Largest time or offset accepted, seconds (about 11.6 days).
MAX_TIME = 1.0e6
#: BML 1.0 core behaviours posecast does not realize (warned and dropped).
UNSUPPORTED_BEHAVIORS = ("face", "locomotion")
_KNOWN_SYNC_NAMES = (*SEVEN_SYNC_POINTS, "attackPeak")
_SYNC_KEYS = {n.lower(): n for n in _KNOWN_SYNC_NAMES}


class Composition(StrEnum):
    """How a block combines with the blocks already running (BML 1.0)."""

    MERGE = "MERGE"
    APPEND = "APPEND"
    REPLACE = "REPLACE"


class HandMode(StrEnum):
    LEFT_HAND = "LEFT_HAND"
    RIGHT_HAND = "RIGHT_HAND"
    BOTH_HANDS = "BOTH_HANDS"


class Stance(StrEnum):
    SITTING = "SITTING"
    CROUCHING = "CROUCHING"
    STANDING = "STANDING"
    LYING = "LYING"


class GazeInfluence(StrEnum):
    EYES = "EYES"
    NECK = "NECK"
    SHOULDER = "SHOULDER"
    WAIST = "WAIST"
    WHOLE = "WHOLE"


class OffsetDirection(StrEnum):
    RIGHT = "RIGHT"
    LEFT = "LEFT"
    UP = "UP"
    DOWN = "DOWN"
    UPRIGHT = "UPRIGHT"
    UPLEFT = "UPLEFT"
    DOWNLEFT = "DOWNLEFT"
    DOWNRIGHT = "DOWNRIGHT"


class FaceSide(StrEnum):
    LEFT = "LEFT"
    RIGHT = "RIGHT"
    BOTH = "BOTH"


class ConstraintKind(StrEnum):
    SYNCHRONIZE = "synchronize"
    BEFORE = "before"
    AFTER = "after"


# --------------------------------------------------------------------------- errors
class BMLError(ValueError):
    """A BML block was refused.

    Attributes:
        type: a ``WarningType`` value, "PARSING_FAILURE" for malformed input.
        block_id: the block's id when it was known.
        element: the element (or JSON object) at fault, e.g. ``"<gesture id='g1'>"``.
        attribute: the attribute (or JSON key) at fault.
    """

    def __init__(
        self,
        message: str,
        *,
        type: str = WarningType.PARSING_FAILURE,
        block_id: str | None = None,
        element: str | None = None,
        attribute: str | None = None,
    ) -> None:
        super().__init__(message)
        self.type = str(type)
        self.block_id = block_id
        self.element = element
        self.attribute = attribute

    def to_feedback(self, character_id: str | None = None) -> WarningFeedback:
        """The ``warningFeedback`` to send back for this error."""
        return WarningFeedback(self.block_id or "", self.type, str(self), character_id)


@dataclass(frozen=True)
class BMLWarning:
    """Something in a block was dropped. ``id`` is ``block:behaviour`` (or the block id)."""

    type: str
    id: str
    message: str

    def to_feedback(self, character_id: str | None = None) -> WarningFeedback:
        return WarningFeedback(self.id, self.type, self.message, character_id)


# --------------------------------------------------------------------------- sync refs
ID_RE = re.compile(r"^[A-Za-z_](?:[\w.]|-(?![\d.]))*\Z", re.ASCII)
_NUM = r"(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?"
NUMBER_RE = re.compile(rf"^\s*[+-]?{_NUM}\s*\Z", re.ASCII)
_ABSOLUTE = re.compile(rf"^\s*\+?\s*(?P<t>{_NUM})\s*\Z", re.ASCII)
_PART = r"[A-Za-z_0-9](?:[\w.]|-(?![\d.]))*"
_RELATIVE = re.compile(
    rf"^\s*(?P<path>{_PART}(?::{_PART}){{1,3}})\s*(?:(?P<sign>[+-])\s*(?P<off>{_NUM}))?\s*\Z",
    re.ASCII,
)


def normalize_sync_name(name: str) -> str:
    """The BML 1.0 spelling of a standard sync-point name (``stroke_start`` ->
    ``strokeStart``, case-insensitive); any other name (a speech mark) unchanged."""
    return _SYNC_KEYS.get(name.replace("_", "").replace("-", "").lower(), name)


def _fmt(x: float) -> str:
    return repr(float(x))


@dataclass(frozen=True)
class SyncRef:
    """A point in time: a behaviour's sync point plus an offset, or an absolute time.

    Attributes:
        behavior_id: the behaviour referred to; None for an absolute time.
        sync: its sync point (BML 1.0 spelling) or speech mark; None for an absolute time.
        offset: seconds added to the sync point; for an absolute time, seconds after the
            block's start (>= 0).
        block_id: the block of the behaviour when it is another block; None for this block.
        repetition: which repetition of a repeated stroke (``h1:stroke:2`` -> 2), 1-based.
    """

    behavior_id: str | None
    sync: str | None
    offset: float = 0.0
    block_id: str | None = None
    repetition: int = 1

    @property
    def is_absolute(self) -> bool:
        return self.behavior_id is None

    def __str__(self) -> str:
        if self.behavior_id is None:
            return _fmt(self.offset)
        parts = [self.block_id] if self.block_id else []
        parts += [self.behavior_id, str(self.sync)]
        if self.repetition != 1:
            parts.append(str(self.repetition))
        out = ":".join(parts)
        if self.offset > 0:
            out += "+" + _fmt(self.offset)
        elif self.offset < 0:
            out += "-" + _fmt(-self.offset)
        return out


def parse_sync_ref(text: str, *, block_id: str | None = None) -> SyncRef:
    """Parse one sync reference (syntax only; see the module docstring).

    Args:
        text: e.g. ``"g1:stroke+0.2"``, ``"bml1:g1:stroke_start"``, ``"h1:stroke:2"``, ``"1.5"``.
        block_id: the id of the block being parsed: a reference naming it is stored as a
            reference into this block (``block_id=None``).

    Raises:
        BMLError: not a valid reference, a negative absolute time, an offset over ``MAX_TIME``.
    """
    if not isinstance(text, str):
        raise BMLError(f"sync reference must be a string or a number, got {text!r}")
    m = _ABSOLUTE.match(text)
    if m:
        t = float(m.group("t"))
        if not t <= MAX_TIME:
            raise BMLError(f"time {text!r} is over the limit of {MAX_TIME:g} s")
        return SyncRef(None, None, t)
    if NUMBER_RE.match(text):
        raise BMLError(f"time {text!r} is negative; absolute times count from the block start")
    m = _RELATIVE.match(text)
    if not m:
        raise BMLError(
            f"bad sync reference {text!r}: expected 'behaviour:sync', 'block:behaviour:sync' or "
            "'behaviour:stroke:N', optionally followed by '+seconds' or '-seconds', or a time "
            "in seconds"
        )
    parts = m.group("path").split(":")
    rep = "1"
    if len(parts) == 2:
        blk, beh, sync = None, parts[0], parts[1]
    elif len(parts) == 3 and parts[2].isdigit():
        blk, beh, sync, rep = None, parts[0], parts[1], parts[2]
    elif len(parts) == 3:
        blk, beh, sync = parts
    else:
        blk, beh, sync, rep = parts
    for what, value in (("block id", blk), ("behaviour id", beh), ("sync point", sync)):
        if value is not None and not ID_RE.match(value):
            raise BMLError(f"bad sync reference {text!r}: {what} {value!r} is not a valid id")
    if not rep.isdigit() or int(rep) < 1:
        raise BMLError(f"bad sync reference {text!r}: repetition {rep!r} must be an integer >= 1")
    repeated = len(parts) == 4 or (len(parts) == 3 and parts[2].isdigit())
    if repeated and normalize_sync_name(sync) != "stroke":
        raise BMLError(
            f"bad sync reference {text!r}: {sync}:{rep} is not a sync point (only a stroke is "
            "repeated, as 'behaviour:stroke:N'; an offset is '+seconds' or '-seconds')"
        )
    offset = 0.0
    if m.group("off") is not None:
        offset = float(m.group("off"))
        if not offset <= MAX_TIME:
            raise BMLError(f"bad sync reference {text!r}: offset over {MAX_TIME:g} s")
        if m.group("sign") == "-":
            offset = -offset
    if blk == block_id:
        blk = None
    return SyncRef(beh, normalize_sync_name(sync), offset, blk, int(rep))


# --------------------------------------------------------------------------- behaviours
@dataclass(frozen=True, kw_only=True)
class Behavior:
    """A behaviour of a block.

    Attributes:
        type: the BML element name ("gesture", "gazeShift", ...).
        id: its id, unique in the block.
        attrs: attributes not understood as typed fields or sync points, as given
            (``"posecast:name"`` extensions for the realizer, and ignored custom ones).
        sync: constraints on its own sync points: sync name (BML 1.0 spelling) -> reference.
        required: inside a ``<required>`` sub-block (or ``"required": true`` in JSON).
    """

    type: str
    id: str
    attrs: dict[str, str] = field(default_factory=dict)
    sync: dict[str, SyncRef] = field(default_factory=dict)
    required: bool = False

    @property
    def sync_points(self) -> tuple[str, ...]:
        """The sync points it has, in order."""
        return BEHAVIOR_SYNC_POINTS[self.type]


@dataclass(frozen=True, kw_only=True)
class GestureBehavior(Behavior):
    type: str = "gesture"
    lexeme: str
    mode: HandMode | None = None
    target: str | None = None


@dataclass(frozen=True, kw_only=True)
class PointingBehavior(Behavior):
    type: str = "pointing"
    target: str
    mode: HandMode | None = None


@dataclass(frozen=True, kw_only=True)
class HeadBehavior(Behavior):
    """``lexeme`` as given (BML 1.0 names NOD and SHAKE; the lexicon decides the rest)."""

    type: str = "head"
    lexeme: str
    repetition: int = 1
    amount: float = 0.5


@dataclass(frozen=True, kw_only=True)
class HeadDirectionShiftBehavior(Behavior):
    type: str = "headDirectionShift"
    target: str


@dataclass(frozen=True, kw_only=True)
class GazeBehavior(Behavior):
    """``gaze`` (held) or ``gazeShift`` (a lasting change). ``offset_angle`` in degrees."""

    type: str = "gaze"
    target: str
    influence: GazeInfluence | None = None
    offset_angle: float = 0.0
    offset_direction: OffsetDirection | None = None


@dataclass(frozen=True)
class PosePart:
    """A ``<pose part lexeme>``: ``part`` None means the whole body."""

    part: str | None
    lexeme: str


@dataclass(frozen=True, kw_only=True)
class PostureBehavior(Behavior):
    """``posture`` (held) or ``postureShift`` (a lasting change of resting posture)."""

    type: str = "posture"
    stance: Stance | None = None
    poses: tuple[PosePart, ...] = ()


@dataclass(frozen=True)
class SpeechMark:
    """A ``<sync id>`` mark in speech text.

    Attributes:
        id: the mark's id (a sync point of the speech behaviour).
        offset: character index into ``SpeechBehavior.text`` of the character after the mark.
        time: seconds after the speech's start, when the sender gave it; else None.
    """

    id: str
    offset: int
    time: float | None = None


@dataclass(frozen=True)
class VisemeMark:
    """A viseme of a TTS engine: ``time`` seconds after the speech's start, ``viseme`` an
    OVR viseme name or an Amazon Polly viseme symbol (``engine.face.speech``)."""

    time: float
    viseme: str


@dataclass(frozen=True, kw_only=True)
class SpeechBehavior(Behavior):
    """Speech (no audio): the text, its marks and, when a TTS engine gave them, its visemes
    with their times (``posecast:visemes``); the mouth follows them."""

    type: str = "speech"
    text: str
    marks: tuple[SpeechMark, ...] = ()
    visemes: tuple[VisemeMark, ...] = ()

    @property
    def text_length(self) -> int:
        return len(self.text)

    @property
    def sync_points(self) -> tuple[str, ...]:
        return ("start", *(m.id for m in self.marks), "end")


@dataclass(frozen=True, kw_only=True)
class FaceLexemeBehavior(Behavior):
    """``faceLexeme``: a lexeme of the face lexicon (``engine.face.expressions``) at
    ``amount`` in [0, 1] (default 0.5)."""

    type: str = "faceLexeme"
    lexeme: str
    amount: float = 0.5


@dataclass(frozen=True, kw_only=True)
class FaceFacsBehavior(Behavior):
    """``faceFacs``: action unit ``au`` on ``side`` at ``amount`` in [0, 1] (default 0.5)."""

    type: str = "faceFacs"
    au: int
    side: FaceSide = FaceSide.BOTH
    amount: float = 0.5


@dataclass(frozen=True, kw_only=True)
class FaceShiftBehavior(Behavior):
    """``faceShift``: a lasting change of the face, a ``lexeme`` or an ``au`` (with
    ``side``), at ``amount``; it holds until the character's next faceShift."""

    type: str = "faceShift"
    lexeme: str | None = None
    au: int | None = None
    side: FaceSide = FaceSide.BOTH
    amount: float = 0.5


@dataclass(frozen=True, kw_only=True)
class WaitBehavior(Behavior):
    """``max_wait`` seconds, None when not given."""

    type: str = "wait"
    max_wait: float | None = None


@dataclass(frozen=True)
class Constraint:
    """One synchronize / before / after element of a ``<constraint>``.

    synchronize: ``ref`` (if given) and every target at one time. before: every target at or
    before ``ref``. after: every target at or after ``ref``.
    """

    kind: ConstraintKind
    targets: tuple[SyncRef, ...]
    ref: SyncRef | None = None
    id: str | None = None
    required: bool = False


@dataclass(frozen=True)
class BMLBlock:
    """A parsed, validated block.

    Attributes:
        id: block id.
        character_ids: characters addressed (empty: the character the request was sent to).
        composition: MERGE, APPEND or REPLACE.
        behaviors: the supported behaviours, in document order (required ones included).
        constraints: the constraints, in document order.
        warnings: what was dropped, in document order.
        attrs: ``posecast:`` extension attributes of the block.
    """

    id: str
    character_ids: list[str]
    composition: Composition
    behaviors: list[Behavior]
    constraints: list[Constraint]
    warnings: list[BMLWarning]
    attrs: dict[str, str] = field(default_factory=dict)

    def behavior(self, behavior_id: str) -> Behavior:
        """The behaviour with that id. Raises KeyError."""
        for b in self.behaviors:
            if b.id == behavior_id:
                return b
        raise KeyError(behavior_id)

    @property
    def behavior_ids(self) -> list[str]:
        return [b.id for b in self.behaviors]

"""BML 1.0 feedback events and their XML and JSON forms (what the realizer sends back).

XML, in the BML 1.0 namespace, as the reference (SAIBA) parser reads it::

    <blockProgress id="bml1:start" characterId="alice" globalTime="12.5"
        posecast:time="0.0" posecast:tick="375"/>
    <syncPointProgress id="bml1:g1:stroke" characterId="alice" time="1.2" globalTime="13.7"
        posecast:tick="411"/>
    <warningFeedback id="bml1:f1" type="BEHAVIOR_TYPE_NOT_SUPPORTED" characterId="alice">
        faceLexeme is not supported</warningFeedback>
    <predictionFeedback characterId="alice">
        <bml id="bml1" globalStart="12.5" globalEnd="15.0"/>
        <gesture id="bml1:g1" lexeme="BEAT" start="0.0" ready="0.4" ... end="2.5"/>
        <speech id="bml1:s1" start="0.0" end="2.0"><text><sync id="w1" ref="0.8"/></text></speech>
    </predictionFeedback>

A prediction's behaviour element carries the attributes BML 1.0 requires of it
(``REQUIRED_PREDICTION_ATTRIBUTES``: ``lexeme`` on gesture and head, ``target`` on pointing
and headDirectionShift; ``mode`` and ``target`` where given) and only sync points of its
type; writing one without them raises ValueError. Times are plain decimals
(``format_seconds``: never an exponent, never ``-0.0``), as BML parsers read sync times.

``time`` is seconds since the block's start; ``globalTime`` the realizer's (engine) clock in
seconds. posecast adds, in its namespace (``xmlns:posecast="http://posecast.dev/bml"``),
the engine ``tick``, ``time`` on blockProgress, and an optional ``wallTime`` (POSIX seconds).
Prediction times are seconds after the block's start, as SAIBA writes them.

JSON: one object per event with ``"feedback"`` naming the kind (``blockProgress``,
``syncPointProgress``, ``warningFeedback``, ``predictionFeedback``) and camelCase keys
(``blockId``, ``behaviorId``, ``sync``, ``characterId``, ``time``, ``globalTime``, ``tick``,
``wallTime``; ``type`` and ``description`` for warnings; ``globalStart``, ``globalEnd``,
``behaviors``, ``behaviorTypes``, ``behaviorAttributes`` (when any) for predictions;
``"interrupted": true`` on the end of an interrupted block). ``characterId`` is left out
when None.

The event classes are ``posecast.engine.core.feedback``'s (``BlockEvent``, ``SyncEvent``,
``WarningEvent``, ``PredictionEvent``; ``Feedback`` is its ``FeedbackEvent`` union), named
here as BML names them: the realizer's events are written as they come, never copied.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from enum import StrEnum
from typing import Any
from xml.sax.saxutils import escape, quoteattr

# The events are the engine's (it may not import formats); these are their BML names.
from posecast.engine.core.feedback import BlockEvent as BlockProgress
from posecast.engine.core.feedback import FeedbackEvent as Feedback
from posecast.engine.core.feedback import PredictionEvent as PredictionFeedback
from posecast.engine.core.feedback import SyncEvent as SyncPointProgress
from posecast.engine.core.feedback import WarningEvent as WarningFeedback
from posecast.engine.database.motiondb import SYNC_POINTS

BML_NS = "http://www.bml-initiative.org/bml/bml-1.0"
POSECAST_NS = "http://posecast.dev/bml"


class WarningType(StrEnum):
    """The standard BML 1.0 warning types."""

    PARSING_FAILURE = "PARSING_FAILURE"
    NO_SUCH_TARGET = "NO_SUCH_TARGET"
    IMPOSSIBLE_TO_SCHEDULE = "IMPOSSIBLE_TO_SCHEDULE"
    BEHAVIOR_TYPE_NOT_SUPPORTED = "BEHAVIOR_TYPE_NOT_SUPPORTED"
    CUSTOM_BEHAVIOUR_NOT_SUPPORTED = "CUSTOM_BEHAVIOUR_NOT_SUPPORTED"
    CUSTOM_ATTRIBUTE_NOT_SUPPORTED = "CUSTOM_ATTRIBUTE_NOT_SUPPORTED"
    CANNOT_CREATE_BEHAVIOR = "CANNOT_CREATE_BEHAVIOR"


#: The seven BML 1.0 sync points of gestures, pointing and head, in order.
SEVEN_SYNC_POINTS = SYNC_POINTS
#: Sync points of faceLexeme and faceFacs: BML 1.0's start, attackPeak, relax, end, and the
#: gesture's ready and stroke phase between them (so a face can peak on a stroke).
FACE_SYNC_POINTS = ("start", "attackPeak", "ready", "strokeStart", "stroke", "strokeEnd",
                    "relax", "end")  # fmt: skip
#: Sync points of each behaviour type posecast realizes (speech adds its marks).
BEHAVIOR_SYNC_POINTS: Mapping[str, tuple[str, ...]] = {
    "gesture": SEVEN_SYNC_POINTS,
    "pointing": SEVEN_SYNC_POINTS,
    "head": SEVEN_SYNC_POINTS,
    "headDirectionShift": ("start", "end"),
    "gaze": ("start", "ready", "relax", "end"),
    "gazeShift": ("start", "end"),
    "posture": ("start", "ready", "relax", "end"),
    "postureShift": ("start", "end"),
    "speech": ("start", "end"),
    "wait": ("start", "end"),
    "faceLexeme": FACE_SYNC_POINTS,
    "faceFacs": FACE_SYNC_POINTS,
    "faceShift": ("start", "end"),
}
#: Attributes a behaviour's element in a predictionFeedback may carry besides its id and
#: sync points, and those BML 1.0 requires (its reference parser refuses the element
#: without them).
PREDICTION_ATTRIBUTES: Mapping[str, tuple[str, ...]] = {
    "gesture": ("lexeme", "mode", "target"),
    "pointing": ("target", "mode"),
    "head": ("lexeme",),
    "headDirectionShift": ("target",),
    "gaze": ("target",),
    "gazeShift": ("target",),
    "faceLexeme": ("lexeme", "amount"),
    "faceFacs": ("au", "side", "amount"),
    "faceShift": ("lexeme", "au", "side", "amount"),
}
REQUIRED_PREDICTION_ATTRIBUTES: Mapping[str, tuple[str, ...]] = {
    "gesture": ("lexeme",),
    "head": ("lexeme",),
    "faceLexeme": ("lexeme",),
    "faceFacs": ("au",),
    "pointing": ("target",),
    "headDirectionShift": ("target",),
}

# characters XML 1.0 cannot carry at all; they become U+FFFD
_XML_INVALID = re.compile("[^\t\n\r\u0020-\ud7ff\ue000-\ufffd\U00010000-\U0010ffff]")


def _clean(text: str) -> str:
    return _XML_INVALID.sub("\ufffd", text)


def format_seconds(x: float) -> str:
    """A number as XML feedback writes it: the shortest round-trip decimal, never in
    exponent notation (BML parsers read sync times as plain decimals) and never ``-0.0``."""
    x = float(x)
    if x == 0.0:
        return "0.0"
    r = repr(x)
    if "e" in r or "E" in r:
        r = f"{x:.12f}".rstrip("0")
        r = r + "0" if r.endswith(".") else r
        if float(r) == 0.0:
            return "0.0"
    return r


def _a(name: str, value: str | float | int) -> str:
    if isinstance(value, float):
        value = format_seconds(value)
    return f" {name}={quoteattr(_clean(str(value)))}"


def _ns(posecast: bool) -> str:
    out = _a("xmlns", BML_NS)
    if posecast:
        out += _a("xmlns:posecast", POSECAST_NS)
    return out


def _char(character_id: str | None) -> str:
    return "" if character_id is None else _a("characterId", character_id)


def _prediction_xml(ev: PredictionFeedback) -> str:
    parts = [f"<predictionFeedback{_ns(False)}{_char(ev.character_id)}>"]
    if ev.global_start is not None and ev.global_end is not None:
        parts.append(
            f"<bml{_a('id', ev.block_id)}{_a('globalStart', float(ev.global_start))}"
            f"{_a('globalEnd', float(ev.global_end))}/>"
        )
    for beh, syncs in ev.behaviors.items():
        kind = ev.behavior_types.get(beh)
        if kind is None or kind not in BEHAVIOR_SYNC_POINTS:
            raise ValueError(
                f"predictionFeedback needs the BML element name of behaviour {beh!r} in "
                f"behavior_types (one of {', '.join(BEHAVIOR_SYNC_POINTS)}), got {kind!r}"
            )
        head = f"<{kind}{_a('id', f'{ev.block_id}:{beh}')}"
        attrs = ev.behavior_attrs.get(beh, {})
        for name in REQUIRED_PREDICTION_ATTRIBUTES.get(kind, ()):
            if not attrs.get(name):
                raise ValueError(f"predictionFeedback of {kind} {beh!r} needs its {name!r} "
                                 "(behavior_attrs): BML 1.0 requires it")  # fmt: skip
        for name, value in attrs.items():
            if name not in PREDICTION_ATTRIBUTES.get(kind, ()):
                raise ValueError(f"{kind} {beh!r} has no attribute {name!r} to predict")
            head += _a(name, str(value))
        marks = []
        for name, t in syncs.items():
            if kind == "speech" and name not in ("start", "end"):
                marks.append((float(t), name))
            elif name in BEHAVIOR_SYNC_POINTS[kind]:
                head += _a(name, float(t))
            else:
                raise ValueError(f"{kind} {beh!r} has no sync point {name!r} to predict")
        if marks:
            body = "".join(f"<sync{_a('id', n)}{_a('ref', t)}/>" for t, n in sorted(marks))
            parts.append(f"{head}><text>{body}</text></{kind}>")
        else:
            parts.append(head + "/>")
    parts.append("</predictionFeedback>")
    return "".join(parts)


def feedback_to_xml(event: Feedback) -> str:
    """The BML 1.0 XML of one feedback event (see the module docstring).

    Raises:
        ValueError: a prediction without the element name of one of its behaviours.
        TypeError: not a feedback event.
    """
    if isinstance(event, BlockProgress):
        extra = _a("posecast:time", float(event.time)) + _a("posecast:tick", event.tick)
        if event.wall_time is not None:
            extra += _a("posecast:wallTime", float(event.wall_time))
        return (
            f"<blockProgress{_ns(True)}{_a('id', f'{event.block_id}:{event.kind}')}"
            f"{_char(event.character_id)}{_a('globalTime', float(event.global_time))}"
            f"{extra}/>"
        )
    if isinstance(event, SyncPointProgress):
        ident = f"{event.block_id}:{event.behavior_id}:{event.sync}"
        extra = _a("posecast:tick", event.tick)
        if event.wall_time is not None:
            extra += _a("posecast:wallTime", float(event.wall_time))
        return (
            f"<syncPointProgress{_ns(True)}{_a('id', ident)}{_char(event.character_id)}"
            f"{_a('time', float(event.time))}{_a('globalTime', float(event.global_time))}"
            f"{extra}/>"
        )
    if isinstance(event, WarningFeedback):
        return (
            f"<warningFeedback{_ns(False)}{_a('id', event.id)}{_a('type', str(event.type))}"
            f"{_char(event.character_id)}>{escape(_clean(event.description))}"
            "</warningFeedback>"
        )
    if isinstance(event, PredictionFeedback):
        return _prediction_xml(event)
    raise TypeError(f"not a BML feedback event: {type(event).__name__}")


def _with_char(out: dict[str, Any], character_id: str | None) -> dict[str, Any]:
    if character_id is not None:
        out["characterId"] = character_id
    return out


def feedback_to_json(event: Feedback) -> dict[str, Any]:
    """The JSON form of one feedback event (see the module docstring).

    Raises:
        TypeError: not a feedback event.
    """
    if isinstance(event, BlockProgress | SyncPointProgress):
        out: dict[str, Any]
        if isinstance(event, BlockProgress):
            out = {
                "feedback": "blockProgress",
                "id": f"{event.block_id}:{event.kind}",
                "blockId": event.block_id,
                "kind": event.kind,
            }
        else:
            out = {
                "feedback": "syncPointProgress",
                "id": f"{event.block_id}:{event.behavior_id}:{event.sync}",
                "blockId": event.block_id,
                "behaviorId": event.behavior_id,
                "sync": event.sync,
            }
        _with_char(out, event.character_id)
        out.update(time=float(event.time), globalTime=float(event.global_time), tick=event.tick)
        if event.wall_time is not None:
            out["wallTime"] = float(event.wall_time)
        if isinstance(event, BlockProgress) and event.interrupted:
            out["interrupted"] = True
        return out
    if isinstance(event, WarningFeedback):
        return _with_char(
            {
                "feedback": "warningFeedback",
                "id": event.id,
                "type": str(event.type),
                "description": event.description,
            },
            event.character_id,
        )
    if isinstance(event, PredictionFeedback):
        out = _with_char(
            {"feedback": "predictionFeedback", "blockId": event.block_id}, event.character_id
        )
        if event.global_start is not None:
            out["globalStart"] = float(event.global_start)
        if event.global_end is not None:
            out["globalEnd"] = float(event.global_end)
        out["behaviors"] = {
            b: {k: float(v) for k, v in s.items()} for b, s in event.behaviors.items()
        }
        out["behaviorTypes"] = dict(event.behavior_types)
        if event.behavior_attrs:
            out["behaviorAttributes"] = {b: dict(a) for b, a in event.behavior_attrs.items()}
        return out
    raise TypeError(f"not a BML feedback event: {type(event).__name__}")

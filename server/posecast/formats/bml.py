"""BML 1.0 blocks (XML and JSON) parsed into plain, validated dataclasses for the realizer.

XML
---
``<bml xmlns="http://www.bml-initiative.org/bml/bml-1.0" id="bml1" characterId="alice"
composition="MERGE">`` (documents without the namespace read the same). The block holds
behaviours, ``<constraint>`` elements and ``<required>`` sub-blocks (whose behaviours and
constraints get ``required=True``). Parsing is safe (``xmlsafe``: no DTDs, no entities).

Supported behaviours and their sync points:

====================  ===========================================  ==============================
element               attributes (typed field)                     sync points
====================  ===========================================  ==============================
gesture               lexeme (required), mode, target              the seven: start, ready,
pointing              target (required), mode                      strokeStart, stroke, strokeEnd,
head                  lexeme (required), repetition=1, amount=0.5  relax, end
headDirectionShift    target (required)                            start, end
gaze                  target (required), influence, offsetAngle,   start, ready, relax, end
                      offsetDirection
gazeShift             as gaze                                      start, end
posture               ``<stance type>``, ``<pose part lexeme>``    start, ready, relax, end
postureShift          as posture                                   start, end
speech                ``<text>`` with ``<sync id>`` marks;         start, end, and the marks
                      ``posecast:visemes`` (TTS visemes)
wait                  max-wait (seconds)                           start, end
faceLexeme            lexeme (required), amount=0.5                start, attackPeak, ready,
faceFacs              au (required, integer), side=BOTH, amount    strokeStart, stroke,
                                                                   strokeEnd, relax, end
faceShift             lexeme or au (one), side, amount             start, end
====================  ===========================================  ==============================

TTS visemes: the visemes a TTS engine gave for the speech, so that the mouth follows the
audio: a JSON array, in XML the text of a ``<posecast:visemes>`` child of ``<speech>``
(namespace ``POSECAST_NS``), in JSON the key ``"posecast:visemes"`` of the speech. Each
element is ``{"time": seconds, "viseme": name}`` (an OVR viseme: sil, PP, FF, TH, DD, kk,
CH, SS, nn, RR, aa, E, ih, oh, ou) or an Amazon Polly speech mark as Polly writes it,
``{"time": milliseconds, "type": "viseme", "value": symbol}`` (Polly's symbols p, t, S, T,
f, k, i, r, s, u, @, a, e, E, o, O, sil); times from the speech's start, non-decreasing, at
most ``MAX_VISEMES`` of them. The speech then lasts until its last viseme.

Anything else is not an error: core behaviours posecast does not realize (face,
locomotion, unknown BML elements) give a ``BMLWarning``
BEHAVIOR_TYPE_NOT_SUPPORTED, elements of other namespaces CUSTOM_BEHAVIOUR_NOT_SUPPORTED,
attributes that are not part of the behaviour CUSTOM_ATTRIBUTE_NOT_SUPPORTED; the behaviour
(or attribute) is dropped (an unknown attribute stays in ``Behavior.attrs`` as given).
A sync reference to a dropped behaviour is dropped too, with an IMPOSSIBLE_TO_SCHEDULE
warning. A behaviour with a reference to a sync point its target does not have
(``start="s1:nope"``, ``h1:stroke:3`` of a head with two repetitions) is dropped, with an
IMPOSSIBLE_TO_SCHEDULE warning naming it and the attribute; in a constraint, that sync
point is left out. Inside ``<required>`` the same cases fail the whole block (``BMLError``
with that warning type), as BML 1.0 asks of required behaviours.

Sync references (attribute values and ``<sync ref>``): ``beh1:stroke``,
``bml1:beh1:stroke`` (another block's behaviour, or this block's), an offset in seconds
``beh1:stroke+0.5`` / ``beh1:stroke - 0.5``, a repeated stroke ``h1:stroke:2`` (or
``bml1:h1:stroke:2``; only ``stroke`` takes a repetition: ``h1:relax:2`` is an error), a
bare number: seconds after the block's start. A behaviour may refer to its own sync points
(``end="h1:start+1"``). Sync-point names are
read case-insensitively in the BML 1.0 (``strokeStart``), SmartBody (``stroke_start``) and old
draft (``stroke-start``) spellings, in references and attribute names alike, and always come
out in the BML 1.0 spelling. Ids (blocks, behaviours, speech marks, constraints) start with a
letter or ``_``, then letters, digits, ``_``, ``.``, ``-``; no ``-`` before a digit (it would
read as an offset).

Constraints: ``<constraint id>`` holding ``<synchronize [ref]>`` (all its syncs, and its
``ref``, at one time), ``<before ref>`` (each sync at or before ``ref``), ``<after ref>``
(each sync at or after ``ref``), each with ``<sync ref>`` children; one ``Constraint`` per
synchronize/before/after element.

Several characters: ``characterId`` may list several ids (space or comma separated); the
attribute ``posecast:characterIds`` (namespace ``POSECAST_NS``) adds more; the realizer
shares the block's sync points across them. Other ``posecast:`` attributes of the block or a
behaviour are passed through in ``attrs`` as ``"posecast:name"`` for the realizer.

JSON
----
The same block as one object (``parse_bml_json``)::

    {
      "id": "bml1",                              # required
      "characterId": "alice",                    # optional; may list several ids
      "characterIds": ["alice", "bob"],          # optional posecast extension, merged
      "composition": "MERGE",                    # MERGE (default) | APPEND | REPLACE
      "behaviors": [                             # also spelled "behaviours"
        {"type": "gesture", "id": "g1", "lexeme": "BEAT", "mode": "RIGHT_HAND",
         "stroke": "s1:w1+0.2", "required": true},
        {"type": "head", "id": "h1", "lexeme": "NOD", "repetition": 2, "amount": 0.4,
         "start": 1.5},                          # a number is seconds after block start
        {"type": "posture", "id": "p1", "stance": "STANDING",
         "poses": [{"part": "ARMS", "lexeme": "ARMS_CROSSED"}]},
        {"type": "speech", "id": "s1", "text": "Hello <sync id=\\"w1\\"/> world"},
        {"type": "speech", "id": "s2", "text": ["Hello ", {"sync": "w1", "time": 0.4}, "world"]},
        {"type": "wait", "id": "wt", "max-wait": 2.0}
      ],
      "constraints": [
        {"id": "c1", "type": "synchronize", "syncs": ["g1:stroke", "h1:stroke"]},
        {"id": "c2", "type": "before", "ref": "s1:end", "syncs": ["g1:end"], "required": true}
      ]                                          # entries sharing an id form one <constraint>
    }

Every other key of a behaviour is an attribute with the XML name (sync points in any of the
three spellings); its value is a string or a number. Keys ``posecast:name`` pass through to
``attrs``; other keys with a ``:`` are custom attributes (warned and ignored). Speech text
is a string whose marks are written ``<sync id="w1"/>`` (optionally ``time="0.4"``) and
whose other characters are literal, or a list of strings and ``{"sync": id, "time": t}``
marks. ``block_to_json`` writes this form.

Speech timing: ``SpeechBehavior.text`` is the text with whitespace collapsed; each mark has
its character offset into it (the index of the character after the mark) and, if the
sender gave one (``<sync id="w1" time="0.4"/>``, a posecast extension), a time in seconds
after the speech's start, so the realizer can estimate times from text length.

Errors: malformed input raises ``BMLError`` (a ``ValueError``, ``.type`` =
"PARSING_FAILURE" unless a standard warning type fits better) whose message names the
element and attribute: not XML or unsafe XML, a wrong root, a missing block id or required
attribute, a bad value, a bad sync reference, a duplicate id, a reference to an unknown
behaviour of this block, a bad composition,
more than ``max_behaviors`` behaviours or ``max_constraints`` constraints.
"""

from __future__ import annotations

import json
import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from posecast.engine.face.speech import viseme_name

from .bmlfeedback import (
    BlockProgress,
    PredictionFeedback,
    SyncPointProgress,
    WarningFeedback,
    WarningType,
    feedback_to_json,
    feedback_to_xml,
)
from .bmltypes import (
    BEHAVIOR_SYNC_POINTS,
    BML_NS,
    DEFAULT_MAX_BEHAVIORS,
    DEFAULT_MAX_CONSTRAINTS,
    ID_RE,
    MAX_TIME,
    NUMBER_RE,
    POSECAST_NS,
    SYNC_POINTS,
    UNSUPPORTED_BEHAVIORS,
    Behavior,
    BMLBlock,
    BMLError,
    BMLWarning,
    Composition,
    Constraint,
    ConstraintKind,
    FaceFacsBehavior,
    FaceLexemeBehavior,
    FaceShiftBehavior,
    FaceSide,
    GazeBehavior,
    GazeInfluence,
    GestureBehavior,
    HandMode,
    HeadBehavior,
    HeadDirectionShiftBehavior,
    OffsetDirection,
    PointingBehavior,
    PosePart,
    PostureBehavior,
    SpeechBehavior,
    SpeechMark,
    Stance,
    SyncRef,
    VisemeMark,
    WaitBehavior,
    normalize_sync_name,
    parse_sync_ref,
)
from .xmlsafe import DEFAULT_MAX_BYTES, XMLError, parse_xml

__all__ = [
    "BEHAVIOR_SYNC_POINTS",
    "BML_NS",
    "POSECAST_NS",
    "SYNC_POINTS",
    "UNSUPPORTED_BEHAVIORS",
    "BMLBlock",
    "BMLError",
    "BMLWarning",
    "Behavior",
    "BlockProgress",
    "Composition",
    "Constraint",
    "ConstraintKind",
    "FaceFacsBehavior",
    "FaceLexemeBehavior",
    "FaceShiftBehavior",
    "FaceSide",
    "GazeBehavior",
    "GazeInfluence",
    "GestureBehavior",
    "HandMode",
    "HeadBehavior",
    "HeadDirectionShiftBehavior",
    "OffsetDirection",
    "PointingBehavior",
    "PosePart",
    "PostureBehavior",
    "PredictionFeedback",
    "SpeechBehavior",
    "SpeechMark",
    "Stance",
    "SyncPointProgress",
    "SyncRef",
    "VisemeMark",
    "WaitBehavior",
    "WarningFeedback",
    "WarningType",
    "block_to_json",
    "feedback_to_json",
    "feedback_to_xml",
    "normalize_sync_name",
    "parse_bml",
    "parse_bml_json",
    "parse_bml_xml",
    "parse_sync_ref",
]


# --------------------------------------------------------------------------- raw form
@dataclass
class _Mark:
    id: str
    time: str | None


@dataclass
class _Raw:
    """A behaviour as read from XML or JSON, before validation."""

    type: str
    custom: bool  # from a foreign namespace (XML) or a prefixed type (JSON)
    attrs: dict[str, str]
    required: bool
    where: str
    text: list[str | _Mark] | None = None
    texts: int = 0
    stances: list[str] = field(default_factory=list)
    poses: list[tuple[str | None, str]] = field(default_factory=list)
    visemes: Any = None  # the decoded JSON array of posecast:visemes, or its text (XML)


@dataclass
class _RawConstraint:
    kind: str
    id: str | None
    ref: str | None
    syncs: list[str]
    required: bool
    where: str


@dataclass
class _Ctx:
    block_id: str
    max_behaviors: int
    max_constraints: int
    warnings: list[BMLWarning] = field(default_factory=list)
    ids: dict[str, str] = field(default_factory=dict)
    raws: list[_Raw] = field(default_factory=list)
    constraints: list[_RawConstraint] = field(default_factory=list)
    constraint_ids: set[str] = field(default_factory=set)

    def error(
        self,
        msg: str,
        *,
        element: str | None = None,
        attribute: str | None = None,
        type: str = WarningType.PARSING_FAILURE,
    ) -> BMLError:
        where = f"{element}: " if element else ""
        return BMLError(
            where + msg, type=type, block_id=self.block_id, element=element, attribute=attribute
        )

    def warn(self, type: str, what: str | None, msg: str) -> None:
        wid = f"{self.block_id}:{what}" if what else self.block_id
        self.warnings.append(BMLWarning(str(type), wid, msg))

    def claim(self, ident: str, where: str) -> None:
        if not ID_RE.match(ident):
            raise self.error(
                f"id {ident!r} is not valid (a letter or '_', then letters, digits, '_', '.', "
                "'-'; no '-' before a digit)",
                element=where,
                attribute="id",
            )
        if ident in self.ids:
            raise self.error(
                f"duplicate id {ident!r} (already used by {self.ids[ident]})",
                element=where,
                attribute="id",
            )
        self.ids[ident] = where

    def add_behavior(self, raw: _Raw) -> None:
        if len(self.raws) >= self.max_behaviors:
            raise self.error(f"more than {self.max_behaviors} behaviours in one block")
        self.raws.append(raw)

    def add_constraint(self, c: _RawConstraint) -> None:
        if len(self.constraints) >= self.max_constraints:
            raise self.error(f"more than {self.max_constraints} constraints in one block")
        self.constraints.append(c)


def _check_text(value: str, what: str) -> str:
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise BMLError(f"{what} is not valid Unicode text") from None
    return value


# --------------------------------------------------------------------------- XML reading
def _split(tag: str) -> tuple[str, str]:
    if tag.startswith("{"):
        ns, _, local = tag[1:].partition("}")
        return ns, local
    return "", tag


def _is_core(ns: str) -> bool:
    return ns in ("", BML_NS)


def _xml_attrs(el: ET.Element) -> dict[str, str]:
    """Attribute names: plain for BML ones, ``posecast:x`` for ours, ``{uri}x`` for others."""
    out: dict[str, str] = {}
    for key, value in el.attrib.items():
        ns, local = _split(key)
        if _is_core(ns):
            name = local
        elif ns == POSECAST_NS:
            name = "posecast:" + local
        else:
            name = key
        out[name] = value
    return out


def _label(kind: str, attrs: Mapping[str, str]) -> str:
    ident = attrs.get("id")
    return f"<{kind} id={ident!r}>" if ident is not None else f"<{kind}>"


def _xml_speech_text(el: ET.Element, raw: _Raw, ctx: _Ctx) -> None:
    raw.texts += 1
    segs: list[str | _Mark] = [el.text or ""]
    for child in el:
        ns, local = _split(child.tag)
        a = _xml_attrs(child)
        if _is_core(ns) and local == "sync":
            if "id" not in a:
                raise ctx.error("a <sync> mark in <text> needs an id", element=raw.where)
            segs.append(_Mark(a["id"], a.get("time")))
        elif _is_core(ns) and local == "mark":  # SSML / SmartBody spelling
            if "name" not in a:
                raise ctx.error("a <mark> in <text> needs a name", element=raw.where)
            segs.append(_Mark(a["name"], a.get("time")))
        else:
            raise ctx.error(
                f"unexpected element <{local}> in <text> (only <sync id> marks)", element=raw.where
            )
        segs.append(child.tail or "")
    raw.text = segs


def _xml_behavior(el: ET.Element, required: bool, ctx: _Ctx) -> None:
    ns, local = _split(el.tag)
    attrs = _xml_attrs(el)
    raw = _Raw(local, not _is_core(ns), attrs, required, _label(local, attrs))
    ctx.add_behavior(raw)
    if raw.custom or local not in BEHAVIOR_SYNC_POINTS:
        return
    for child in el:
        cns, clocal = _split(child.tag)
        ca = _xml_attrs(child)
        if _is_core(cns) and clocal == "description":
            continue  # alternative realizations (BML 1.0): not used
        if local == "speech" and _is_core(cns) and clocal == "text":
            _xml_speech_text(child, raw, ctx)
        elif local == "speech" and cns == POSECAST_NS and clocal == "visemes":
            if raw.visemes is not None:
                raise ctx.error("a speech takes one <posecast:visemes>", element=raw.where)
            raw.visemes = child.text or ""
        elif local in ("posture", "postureShift") and _is_core(cns) and clocal == "stance":
            if "type" not in ca:
                raise ctx.error("<stance> needs a type attribute", element=raw.where)
            raw.stances.append(ca["type"])
        elif local in ("posture", "postureShift") and _is_core(cns) and clocal == "pose":
            if "lexeme" not in ca:
                raise ctx.error("<pose> needs a lexeme attribute", element=raw.where)
            raw.poses.append((ca.get("part"), ca["lexeme"]))
        else:
            what = attrs.get("id")
            kind = (
                WarningType.BEHAVIOR_TYPE_NOT_SUPPORTED
                if _is_core(cns)
                else WarningType.CUSTOM_BEHAVIOUR_NOT_SUPPORTED
            )
            ctx.warn(kind, what, f"element <{clocal}> inside {raw.where} is not supported; ignored")


def _xml_constraint(el: ET.Element, required: bool, ctx: _Ctx) -> None:
    attrs = _xml_attrs(el)
    where = _label("constraint", attrs)
    cid = attrs.get("id")
    if cid is not None:
        ctx.claim(cid, where)
        ctx.constraint_ids.add(cid)
    found = False
    for child in el:
        ns, local = _split(child.tag)
        if not _is_core(ns):
            ctx.warn(
                WarningType.CUSTOM_BEHAVIOUR_NOT_SUPPORTED,
                cid,
                f"element {child.tag} inside {where} is not supported; ignored",
            )
            continue
        if local not in ("synchronize", "before", "after"):
            raise ctx.error(
                f"unexpected element <{local}> (expected synchronize, before, after)", element=where
            )
        found = True
        syncs: list[str] = []
        for s in child:
            sns, slocal = _split(s.tag)
            if not _is_core(sns) or slocal != "sync":
                raise ctx.error(
                    f"<{local}> may only hold <sync ref> elements, not <{slocal}>", element=where
                )
            sref = _xml_attrs(s).get("ref")
            if sref is None:
                raise ctx.error(
                    f"a <sync> in <{local}> needs a ref attribute", element=where, attribute="ref"
                )
            syncs.append(sref)
        ctx.add_constraint(
            _RawConstraint(
                local, cid, _xml_attrs(child).get("ref"), syncs, required, f"{where} <{local}>"
            )
        )
    if not found:
        raise ctx.error("a constraint needs a synchronize, before or after element", element=where)


def _xml_children(parent: ET.Element, required: bool, ctx: _Ctx) -> None:
    for child in parent:
        ns, local = _split(child.tag)
        if _is_core(ns) and local == "required":
            if required:
                raise ctx.error("<required> blocks cannot be nested", element="<required>")
            _xml_children(child, True, ctx)
        elif _is_core(ns) and local == "constraint":
            _xml_constraint(child, required, ctx)
        else:
            _xml_behavior(child, required, ctx)


def parse_bml_xml(
    data: str | bytes,
    *,
    max_behaviors: int = DEFAULT_MAX_BEHAVIORS,
    max_constraints: int = DEFAULT_MAX_CONSTRAINTS,
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> BMLBlock:
    """Parse one BML 1.0 XML block (see the module docstring).

    Raises:
        BMLError: unsafe or malformed XML, or an invalid block.
    """
    try:
        root = parse_xml(data, max_bytes=max_bytes)
    except XMLError as e:
        raise BMLError(f"BML refused: {e}") from None
    ns, local = _split(root.tag)
    if not _is_core(ns) or local != "bml":
        raise BMLError(
            f"root element must be <bml> in namespace {BML_NS}, got {root.tag!r}",
            element=f"<{local}>",
        )
    attrs = _xml_attrs(root)
    ctx = _block_ctx(attrs.get("id"), max_behaviors, max_constraints)
    _xml_children(root, False, ctx)
    return _finish(ctx, attrs, "attribute")


# --------------------------------------------------------------------------- JSON reading
_JSON_MARK = re.compile(
    r"""<\s*(?P<tag>sync|mark)\s+(?P<key>id|name)\s*=\s*(?P<q>["'])(?P<id>[^"'<>]*)(?P=q)"""
    r"""(?:\s+time\s*=\s*(?P<tq>["'])(?P<time>[^"'<>]*)(?P=tq))?\s*/\s*>"""
)
_NOT_SYNC_KEYS = ("type", "id", "required")


def _json_scalar(value: Any, what: str) -> str:
    if isinstance(value, str):
        return _check_text(value, what)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise BMLError(f"{what} must be a string or a number, got {value!r}")
    if isinstance(value, float) and not math.isfinite(value):
        raise BMLError(f"{what} must be finite, got {value!r}")
    return repr(value)


def _json_text(value: Any, raw: _Raw) -> None:
    segs: list[str | _Mark] = []
    if isinstance(value, str):
        _check_text(value, f"{raw.where} text")
        pos = 0
        for m in _JSON_MARK.finditer(value):
            segs.append(value[pos : m.start()])
            segs.append(_Mark(m.group("id"), m.group("time")))
            pos = m.end()
        segs.append(value[pos:])
    elif isinstance(value, list):
        for i, item in enumerate(value):
            if isinstance(item, str):
                segs.append(_check_text(item, f"{raw.where} text[{i}]"))
            elif isinstance(item, Mapping) and "sync" in item:
                if set(item) - {"sync", "time"}:
                    raise BMLError(f"{raw.where}: a mark in text[{i}] takes only 'sync' and 'time'")
                mid = _json_scalar(item["sync"], f"{raw.where} text[{i}] sync")
                t = item.get("time")
                segs.append(_Mark(mid, None if t is None else _json_scalar(t, "mark time")))
            else:
                raise BMLError(
                    f"{raw.where}: text[{i}] must be a string or a {{'sync': id}} mark, "
                    f"got {item!r}"
                )
    else:
        raise BMLError(f"{raw.where}: text must be a string or a list, got {type(value).__name__}")
    raw.text = segs
    raw.texts = 1


def _json_behavior(obj: Any, index: int, ctx: _Ctx) -> None:
    if not isinstance(obj, Mapping):
        raise ctx.error(f"behaviors[{index}] must be an object, got {type(obj).__name__}")
    btype = obj.get("type")
    if not isinstance(btype, str) or not btype:
        raise ctx.error(f"behaviors[{index}] needs a 'type' string", attribute="type")
    ident = obj.get("id")
    if ident is not None and not isinstance(ident, str):
        raise ctx.error(f"behaviors[{index}] 'id' must be a string, got {ident!r}", attribute="id")
    req = obj.get("required", False)
    if not isinstance(req, bool):
        raise ctx.error(
            f"behaviors[{index}] 'required' must be true or false", attribute="required"
        )
    where = f"behaviors[{index}] ({btype} {ident!r})" if ident else f"behaviors[{index}] ({btype})"
    custom = ":" in btype
    attrs: dict[str, str] = {}
    raw = _Raw(btype, custom, attrs, req, where)
    if ident is not None:
        attrs["id"] = ident
    for key, value in obj.items():
        if not isinstance(key, str):
            raise ctx.error(f"{where}: keys must be strings")
        if key in _NOT_SYNC_KEYS:
            continue
        if btype == "speech" and key == "text":
            _json_text(value, raw)
        elif btype == "speech" and key == "posecast:visemes":
            raw.visemes = value
        elif btype in ("posture", "postureShift") and key == "stance":
            raw.stances.append(_json_scalar(value, f"{where} stance"))
        elif btype in ("posture", "postureShift") and key == "poses":
            if not isinstance(value, list):
                raise ctx.error(f"{where}: 'poses' must be a list", attribute="poses")
            for i, p in enumerate(value):
                if not isinstance(p, Mapping) or "lexeme" not in p or set(p) - {"part", "lexeme"}:
                    raise ctx.error(
                        f"{where}: poses[{i}] must be {{'part': ..., 'lexeme': ...}}",
                        attribute="poses",
                    )
                part = p.get("part")
                raw.poses.append(
                    (
                        None if part is None else _json_scalar(part, "pose part"),
                        _json_scalar(p["lexeme"], "pose lexeme"),
                    )
                )
        else:
            attrs[key] = _json_scalar(value, f"{where} key {key!r}")
    ctx.add_behavior(raw)


def _json_constraint(obj: Any, index: int, ctx: _Ctx) -> None:
    where = f"constraints[{index}]"
    if not isinstance(obj, Mapping):
        raise ctx.error(f"{where} must be an object, got {type(obj).__name__}")
    extra = set(obj) - {"id", "type", "ref", "syncs", "required"}
    if extra:
        raise ctx.error(f"{where}: unknown key(s) {sorted(map(str, extra))}")
    kind = obj.get("type")
    if kind not in ("synchronize", "before", "after"):
        raise ctx.error(
            f"{where}: 'type' must be synchronize, before or after, got {kind!r}", attribute="type"
        )
    cid = obj.get("id")
    if cid is not None:
        if not isinstance(cid, str):
            raise ctx.error(f"{where}: 'id' must be a string", attribute="id")
        if cid not in ctx.constraint_ids:  # entries sharing an id form one <constraint>
            ctx.claim(cid, where)
            ctx.constraint_ids.add(cid)
    ref = obj.get("ref")
    syncs = obj.get("syncs", [])
    if not isinstance(syncs, list):
        raise ctx.error(f"{where}: 'syncs' must be a list of sync references", attribute="syncs")
    req = obj.get("required", False)
    if not isinstance(req, bool):
        raise ctx.error(f"{where}: 'required' must be true or false", attribute="required")
    ctx.add_constraint(
        _RawConstraint(
            str(kind),
            cid,
            None if ref is None else _json_scalar(ref, f"{where} ref"),
            [_json_scalar(s, f"{where} syncs[{i}]") for i, s in enumerate(syncs)],
            req,
            f"{where} ({kind})",
        )
    )


def parse_bml_json(
    obj: Any,
    *,
    max_behaviors: int = DEFAULT_MAX_BEHAVIORS,
    max_constraints: int = DEFAULT_MAX_CONSTRAINTS,
    max_bytes: int = DEFAULT_MAX_BYTES,
) -> BMLBlock:
    """Parse the JSON form of a block (see the module docstring).

    Args:
        obj: the decoded object, or its JSON text (``str`` / ``bytes``, at most ``max_bytes``).

    Raises:
        BMLError: invalid JSON or an invalid block.
    """
    if isinstance(obj, str | bytes | bytearray):
        if len(obj) > max_bytes:
            raise BMLError(f"BML JSON is {len(obj)} bytes, over the limit of {max_bytes}")
        try:
            obj = json.loads(obj)
        except (ValueError, UnicodeDecodeError, RecursionError) as err:
            raise BMLError(f"BML JSON is not valid JSON: {err}") from None
    if not isinstance(obj, Mapping):
        raise BMLError(f"a BML JSON block must be an object, got {type(obj).__name__}")
    if "behaviors" in obj and "behaviours" in obj:
        raise BMLError("give 'behaviors' or 'behaviours', not both")
    ident = obj.get("id")
    if ident is not None and not isinstance(ident, str):
        raise BMLError(f"block 'id' must be a string, got {ident!r}", attribute="id")
    ctx = _block_ctx(ident, max_behaviors, max_constraints)
    behaviors = obj.get("behaviors", obj.get("behaviours", []))
    constraints = obj.get("constraints", [])
    for key, value in (("behaviors", behaviors), ("constraints", constraints)):
        if not isinstance(value, list):
            raise ctx.error(f"'{key}' must be a list, got {type(value).__name__}", attribute=key)
    for i, b in enumerate(behaviors):
        _json_behavior(b, i, ctx)
    for i, c in enumerate(constraints):
        _json_constraint(c, i, ctx)
    attrs: dict[str, str] = {}
    for key, value in obj.items():
        if key in ("behaviors", "behaviours", "constraints"):
            continue
        if key in ("characterIds", "posecast:characterIds"):
            if not isinstance(value, list):
                raise ctx.error(f"'{key}' must be a list of strings", attribute=key)
            attrs["posecast:characterIds"] = " ".join(
                _json_scalar(v, f"{key}[{i}]") if isinstance(v, str) else _bad_char_id(v)
                for i, v in enumerate(value)
            )
        else:
            attrs[str(key)] = _json_scalar(value, f"block key {key!r}")
    return _finish(ctx, attrs, "key")


def _bad_char_id(value: Any) -> str:
    raise BMLError(f"character ids must be strings, got {value!r}", attribute="characterIds")


def parse_bml(data: Any, **limits: int) -> BMLBlock:
    """Either form: a mapping or JSON text (first non-blank character ``{``) is JSON, other
    text is XML. ``limits``: ``max_behaviors``, ``max_constraints``, ``max_bytes``.

    Raises:
        BMLError: as the parser chosen.
    """
    if isinstance(data, Mapping):
        return parse_bml_json(data, **limits)
    if isinstance(data, str | bytes | bytearray):
        if data.lstrip()[:1] in ("{", b"{"):
            return parse_bml_json(data, **limits)
        return parse_bml_xml(bytes(data) if isinstance(data, bytearray) else data, **limits)
    raise BMLError(f"BML must be XML or JSON, got {type(data).__name__}")


# --------------------------------------------------------------------------- validation
def _block_ctx(ident: str | None, max_behaviors: int, max_constraints: int) -> _Ctx:
    if ident is None:
        raise BMLError("the <bml> block needs an id", element="<bml>", attribute="id")
    ident = _check_text(ident, "block id").strip()
    if not ID_RE.match(ident):
        raise BMLError(f"block id {ident!r} is not a valid id", element="<bml>", attribute="id")
    return _Ctx(ident, max_behaviors, max_constraints)


def _char_ids(attrs: Mapping[str, str]) -> list[str]:
    out: list[str] = []
    for key in ("characterId", "posecast:characterIds"):
        for cid in re.split(r"[\s,]+", attrs.get(key, "")):
            if not cid:
                continue
            if len(cid) > 128 or not cid.isprintable():
                raise BMLError(
                    f"character id {cid!r} is not valid (printable, up to 128 chars)",
                    element="<bml>",
                    attribute=key,
                )
            if cid not in out:
                out.append(cid)
    return out


def _finish(ctx: _Ctx, attrs: Mapping[str, str], attr_word: str) -> BMLBlock:
    comp_text = attrs.get("composition", "MERGE").strip().upper()
    if comp_text not in Composition.__members__:
        raise ctx.error(
            f"composition {attrs['composition']!r} is not MERGE, APPEND or REPLACE",
            element="<bml>",
            attribute="composition",
        )
    characters = _char_ids(attrs)
    block_attrs: dict[str, str] = {}
    for key, value in attrs.items():
        if key in ("id", "characterId", "composition", "posecast:characterIds"):
            continue
        if key.startswith("posecast:"):
            block_attrs[key] = value
        else:
            ctx.warn(
                WarningType.CUSTOM_ATTRIBUTE_NOT_SUPPORTED,
                None,
                f"block {attr_word} {key!r} is not supported; ignored",
            )
    builder = _Builder(ctx, attr_word)
    behaviors = builder.build_all()
    constraints = builder.constraints()
    return BMLBlock(
        ctx.block_id,
        characters,
        Composition(comp_text),
        behaviors,
        constraints,
        ctx.warnings,
        block_attrs,
    )


_TYPED_ATTRS: Mapping[str, tuple[str, ...]] = {
    "gesture": ("lexeme", "mode", "target"),
    "pointing": ("target", "mode"),
    "head": ("lexeme", "repetition", "amount"),
    "headDirectionShift": ("target",),
    "gaze": ("target", "influence", "offsetAngle", "offsetDirection"),
    "gazeShift": ("target", "influence", "offsetAngle", "offsetDirection"),
    "posture": (),
    "postureShift": (),
    "speech": (),
    "wait": ("max-wait", "maxWait", "max_wait"),
    "faceLexeme": ("lexeme", "amount"),
    "faceFacs": ("au", "side", "amount"),
    "faceShift": ("lexeme", "au", "side", "amount"),
}
#: At most this many TTS visemes in one speech.
MAX_VISEMES = 20_000


class _Builder:
    """Turns raw behaviours into typed ones, then checks every sync reference."""

    def __init__(self, ctx: _Ctx, attr_word: str) -> None:
        self.ctx = ctx
        self.word = attr_word
        self.dropped: dict[str, str] = {}  # id -> why
        self.syncs: dict[str, set[str]] = {}  # id -> its sync points
        self.repetitions: dict[str, int] = {}

    # ---- typed attributes
    def _req(self, raw: _Raw, name: str) -> str:
        value = self._attr(raw, name, required=True)
        assert value is not None
        return value

    def _attr(self, raw: _Raw, name: str, required: bool = False) -> str | None:
        value = raw.attrs.get(name)
        if value is None:
            if required:
                raise self.ctx.error(
                    f"missing required {self.word} {name!r}", element=raw.where, attribute=name
                )
            return None
        value = value.strip()
        if not value:
            raise self.ctx.error(
                f"{self.word} {name!r} is empty", element=raw.where, attribute=name
            )
        return value

    def _enum(self, raw: _Raw, name: str, enum: type[StrEnum], value: str | None = None) -> Any:
        text = self._attr(raw, name) if value is None else value.strip()
        if text is None:
            return None
        key = text.upper()
        if key not in enum.__members__:
            allowed = ", ".join(enum.__members__)
            raise self.ctx.error(
                f"{self.word} {name!r} is {text!r}, not one of {allowed}",
                element=raw.where,
                attribute=name,
            )
        return enum(key)

    def _number(self, raw: _Raw, name: str, default: float, lo: float, hi: float) -> float:
        text = self._attr(raw, name)
        if text is None:
            return default
        if not NUMBER_RE.match(text) or not (lo <= float(text) <= hi):
            raise self.ctx.error(
                f"{self.word} {name!r} must be a number in [{lo:g}, {hi:g}], got {text!r}",
                element=raw.where,
                attribute=name,
            )
        return float(text)

    def _integer(self, raw: _Raw, name: str, default: int, lo: int, hi: int) -> int:
        text = self._attr(raw, name)
        if text is None:
            return default
        if not re.fullmatch(r"\d{1,9}", text, re.ASCII) or not (lo <= int(text) <= hi):
            raise self.ctx.error(
                f"{self.word} {name!r} must be an integer in [{lo}, {hi}], got {text!r}",
                element=raw.where,
                attribute=name,
            )
        return int(text)

    # ---- one behaviour
    def _typed(self, raw: _Raw, common: dict[str, Any]) -> Behavior:
        t = raw.type
        if t == "gesture":
            return GestureBehavior(
                lexeme=self._req(raw, "lexeme"),
                mode=self._enum(raw, "mode", HandMode),
                target=self._attr(raw, "target"),
                **common,
            )
        if t == "pointing":
            return PointingBehavior(
                target=self._req(raw, "target"), mode=self._enum(raw, "mode", HandMode), **common
            )
        if t == "head":
            return HeadBehavior(
                lexeme=self._req(raw, "lexeme"),
                repetition=self._integer(raw, "repetition", 1, 1, 100),
                amount=self._number(raw, "amount", 0.5, 0.0, 1.0),
                **common,
            )
        if t == "headDirectionShift":
            return HeadDirectionShiftBehavior(target=self._req(raw, "target"), **common)
        if t in ("gaze", "gazeShift"):
            return GazeBehavior(
                type=t,
                target=self._req(raw, "target"),
                influence=self._enum(raw, "influence", GazeInfluence),
                offset_angle=self._number(raw, "offsetAngle", 0.0, -360, 360),
                offset_direction=self._enum(raw, "offsetDirection", OffsetDirection),
                **common,
            )
        if t in ("posture", "postureShift"):
            if len(raw.stances) > 1:
                raise self.ctx.error("a posture takes one <stance>", element=raw.where)
            if not raw.stances and not raw.poses:
                raise self.ctx.error(
                    "a posture needs a <stance type> or a <pose lexeme>", element=raw.where
                )
            stance = self._enum(raw, "stance", Stance, raw.stances[0]) if raw.stances else None
            poses = []
            for part, lexeme in raw.poses:
                if not lexeme.strip() or (part is not None and not part.strip()):
                    raise self.ctx.error(
                        "a <pose> needs a non-empty lexeme (and part, if given)", element=raw.where
                    )
                poses.append(PosePart(None if part is None else part.strip(), lexeme.strip()))
            return PostureBehavior(type=t, stance=stance, poses=tuple(poses), **common)
        if t == "speech":
            text, marks = self._speech(raw)
            return SpeechBehavior(text=text, marks=marks, visemes=self._visemes(raw), **common)
        if t == "faceLexeme":
            return FaceLexemeBehavior(lexeme=self._req(raw, "lexeme"),
                                      amount=self._number(raw, "amount", 0.5, 0.0, 1.0),
                                      **common)  # fmt: skip
        if t == "faceFacs":
            self._req(raw, "au")
            side = self._enum(raw, "side", FaceSide) or FaceSide.BOTH
            amount = self._number(raw, "amount", 0.5, 0.0, 1.0)
            unit = self._integer(raw, "au", 0, 0, 999)
            return FaceFacsBehavior(au=unit, side=side, amount=amount, **common)
        if t == "faceShift":
            lex = self._attr(raw, "lexeme")
            au = self._integer(raw, "au", -1, 0, 999) if "au" in raw.attrs else None
            if (lex is None) == (au is None):
                raise self.ctx.error("a faceShift needs a lexeme or an au (one of them)",
                                     element=raw.where)  # fmt: skip
            side = self._enum(raw, "side", FaceSide) or FaceSide.BOTH
            amount = self._number(raw, "amount", 0.5, 0.0, 1.0)
            return FaceShiftBehavior(lexeme=lex, au=au, side=side, amount=amount, **common)
        if t == "wait":
            names = [n for n in ("max-wait", "maxWait", "max_wait") if n in raw.attrs]
            if len(names) > 1:
                raise self.ctx.error(
                    f"max-wait given twice ({', '.join(names)})", element=raw.where
                )
            mw = self._number(raw, names[0], 0.0, 0.0, MAX_TIME) if names else None
            return WaitBehavior(max_wait=mw, **common)
        raise AssertionError(t)  # pragma: no cover - guarded by BEHAVIOR_SYNC_POINTS

    def _visemes(self, raw: _Raw) -> tuple[VisemeMark, ...]:
        """The speech's TTS visemes (module docstring), checked."""
        v = raw.visemes
        if v is None:
            return ()
        where = f"{raw.where} posecast:visemes"
        if isinstance(v, str):
            try:
                v = json.loads(v)
            except (ValueError, RecursionError) as e:
                raise self.ctx.error(f"{where} is not a JSON array: {e}",
                                     element=raw.where) from None  # fmt: skip
        if not isinstance(v, list) or not v:
            raise self.ctx.error(f"{where} must be a non-empty JSON array", element=raw.where)
        if len(v) > MAX_VISEMES:
            raise self.ctx.error(f"{where} has {len(v)} visemes, over {MAX_VISEMES}",
                                 element=raw.where)  # fmt: skip
        out: list[VisemeMark] = []
        last = 0.0
        for i, item in enumerate(v):
            what = f"{where}[{i}]"
            if not isinstance(item, Mapping):
                raise self.ctx.error(f"{what} must be an object, got {item!r}", element=raw.where)
            polly = "value" in item
            name = item.get("value" if polly else "viseme")
            t = item.get("time")
            if polly and item.get("type", "viseme") != "viseme":
                continue  # other Polly speech marks (word, sentence, ssml): not visemes
            if not isinstance(name, str):
                raise self.ctx.error(f"{what} needs a {'value' if polly else 'viseme'} string",
                                     element=raw.where)  # fmt: skip
            if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
                raise self.ctx.error(f"{what} needs a finite numeric 'time', got {t!r}",
                                     element=raw.where)  # fmt: skip
            sec = float(t) / 1000.0 if polly else float(t)
            if not 0.0 <= sec <= MAX_TIME or sec < last:
                raise self.ctx.error(f"{what}: time {t!r} must be >= 0 and not before the "
                                     "previous viseme's", element=raw.where)  # fmt: skip
            try:
                viseme_name(name)
            except ValueError as e:
                raise self.ctx.error(f"{what}: {e}", element=raw.where) from None
            last = sec
            out.append(VisemeMark(sec, name))
        return tuple(out)

    def _speech(self, raw: _Raw) -> tuple[str, tuple[SpeechMark, ...]]:
        if raw.texts != 1 or raw.text is None:
            raise self.ctx.error("a speech needs exactly one <text>", element=raw.where)
        out = ""
        marks: list[SpeechMark] = []
        seen: set[str] = set()
        last_time = -math.inf
        for seg in raw.text:
            if isinstance(seg, str):
                piece = re.sub(r"\s+", " ", seg)
                if piece.startswith(" ") and (not out or out.endswith(" ")):
                    piece = piece[1:]
                out += piece
                continue
            if not ID_RE.match(seg.id):
                raise self.ctx.error(
                    f"speech mark id {seg.id!r} is not a valid id", element=raw.where
                )
            if (
                seg.id in seen
                or normalize_sync_name(seg.id) in ("start", "end")
                or normalize_sync_name(seg.id) != seg.id
            ):
                raise self.ctx.error(
                    f"speech mark id {seg.id!r} is a duplicate or a reserved sync-point name",
                    element=raw.where,
                )
            seen.add(seg.id)
            t: float | None = None
            if seg.time is not None:
                if not NUMBER_RE.match(seg.time) or not (0.0 <= float(seg.time) <= MAX_TIME):
                    raise self.ctx.error(
                        f"time of mark {seg.id!r} must be seconds >= 0, got {seg.time!r}",
                        element=raw.where,
                    )
                t = float(seg.time)
                if t < last_time:
                    raise self.ctx.error(
                        f"mark {seg.id!r} has a time before an earlier mark's", element=raw.where
                    )
                last_time = t
            marks.append(SpeechMark(seg.id, len(out), t))
        text = out.rstrip(" ")
        fixed = tuple(SpeechMark(m.id, min(m.offset, len(text)), m.time) for m in marks)
        return text, fixed

    def _one(self, raw: _Raw) -> Behavior | None:
        ctx = self.ctx
        ident = raw.attrs.get("id")
        if raw.custom or raw.type not in BEHAVIOR_SYNC_POINTS:
            if raw.custom:
                kind, why = WarningType.CUSTOM_BEHAVIOUR_NOT_SUPPORTED, "custom behaviour"
            else:
                kind, why = WarningType.BEHAVIOR_TYPE_NOT_SUPPORTED, "behaviour type"
            msg = f"{why} {raw.where} is not supported by posecast; dropped"
            if raw.required:
                raise ctx.error(f"required {why} is not supported", element=raw.where, type=kind)
            if ident is not None and ID_RE.match(ident.strip()):
                ctx.claim(ident.strip(), raw.where)  # a reference to it is then recognised
                self.dropped[ident.strip()] = raw.type
            ctx.warn(kind, ident, msg)
            return None
        if ident is None:
            raise ctx.error(f"missing required {self.word} 'id'", element=raw.where, attribute="id")
        ident = ident.strip()
        ctx.claim(ident, raw.where)
        names = BEHAVIOR_SYNC_POINTS[raw.type]
        typed = _TYPED_ATTRS[raw.type]
        sync: dict[str, SyncRef] = {}
        spelled: dict[str, str] = {}
        rest: dict[str, str] = {}
        for key, value in raw.attrs.items():
            if key == "id":
                continue
            canon = normalize_sync_name(key)
            if canon in names:
                if canon in sync:
                    raise ctx.error(
                        f"sync point {canon!r} given twice (as {spelled[canon]!r} and {key!r})",
                        element=raw.where,
                        attribute=key,
                    )
                try:
                    sync[canon] = parse_sync_ref(value, block_id=ctx.block_id)
                except BMLError as e:
                    raise ctx.error(
                        f"{self.word} {key!r}: {e}", element=raw.where, attribute=key
                    ) from None
                spelled[canon] = key
            elif key in typed:
                continue
            else:
                rest[key] = value
                if not key.startswith("posecast:"):
                    ctx.warn(
                        WarningType.CUSTOM_ATTRIBUTE_NOT_SUPPORTED,
                        ident,
                        f"{self.word} {key!r} of {raw.where} is not supported; ignored",
                    )
        common: dict[str, Any] = {
            "id": ident,
            "attrs": rest,
            "sync": sync,
            "required": raw.required,
        }
        beh = self._typed(raw, common)
        self.syncs[ident] = set(beh.sync_points)
        if isinstance(beh, HeadBehavior):
            self.repetitions[ident] = beh.repetition
        return beh

    def build_all(self) -> list[Behavior]:
        """The behaviours, references checked (``_check``). A behaviour with a reference to
        a sync point its target does not have is dropped (a warning; inside
        ``<required>`` an error); references to dropped behaviours are then ignored."""
        built = [self._one(r) for r in self.ctx.raws]
        for beh, raw in zip(built, self.ctx.raws, strict=True):
            if beh is None:
                continue
            for name, ref in beh.sync.items():
                why = self._missing(ref)
                if why is None:
                    continue
                msg = f"{self.word} {name!r} of {raw.where}: {why}"
                if raw.required:
                    raise self.ctx.error(
                        f"{self.word} {name!r}: {why} (a required behaviour)",
                        element=raw.where,
                        attribute=name,
                        type=WarningType.IMPOSSIBLE_TO_SCHEDULE,
                    )
                self.ctx.warn(WarningType.IMPOSSIBLE_TO_SCHEDULE, beh.id, msg + "; dropped")
                self.dropped[beh.id] = beh.type
                break
        out = [b for b in built if b is not None and b.id not in self.dropped]
        for beh, raw in zip(built, self.ctx.raws, strict=True):
            if beh is None or beh.id in self.dropped:
                continue
            for name in list(beh.sync):
                kept = self._check(
                    beh.sync[name], f"{self.word} {name!r}", raw.where, raw.required, beh.id
                )
                if kept is None:
                    del beh.sync[name]
        return out

    def _missing(self, ref: SyncRef) -> str | None:
        """Why ``ref`` names a sync point its target (a behaviour of this block) does not
        have, or None. Repeated strokes of a head are checked against its repetition; those
        of gestures and pointing are left to the realizer (they depend on the lexicon)."""
        beh = ref.behavior_id
        if ref.is_absolute or ref.block_id is not None or beh not in self.syncs:
            return None
        assert beh is not None
        if ref.sync not in self.syncs[beh]:
            have = ", ".join(sorted(self.syncs[beh]))
            return f"{str(ref)!r}: {beh!r} has no sync point {ref.sync!r} (it has {have})"
        if ref.repetition > 1 and beh in self.repetitions:
            reps = self.repetitions[beh]
            if ref.repetition > reps:
                return f"{str(ref)!r} asks for repetition {ref.repetition} but {beh!r} has {reps}"
        return None

    def _check(
        self, ref: SyncRef, what: str, where: str, required: bool, owner: str | None
    ) -> SyncRef | None:
        """Validate a reference into this block; None if it is to be ignored (it points at
        a dropped behaviour, or, in a constraint, at a sync point its target does not have).

        ``owner`` is the id of the behaviour or constraint holding the reference (warnings
        name it).
        """
        if ref.is_absolute or ref.block_id is not None:
            return ref
        assert ref.behavior_id is not None
        ctx = self.ctx
        if ref.behavior_id in self.dropped:
            msg = (
                f"{what} of {where}: {ref} refers to {ref.behavior_id!r}, a "
                f"{self.dropped[ref.behavior_id]} behaviour that was dropped"
            )
            if required:
                raise ctx.error(msg + " (required)", type=WarningType.IMPOSSIBLE_TO_SCHEDULE)
            ctx.warn(WarningType.IMPOSSIBLE_TO_SCHEDULE, owner, msg + "; ignored")
            return None
        if ref.behavior_id not in self.syncs:
            raise ctx.error(
                f"{what}: {str(ref)!r} refers to unknown behaviour "
                f"{ref.behavior_id!r} in block {ctx.block_id!r}",
                element=where,
            )
        why = self._missing(ref)
        if why is not None:  # (in a constraint: a behaviour's own were dropped before)
            msg = f"{what} of {where}: {why}"
            if required:
                raise ctx.error(msg + " (required)", type=WarningType.IMPOSSIBLE_TO_SCHEDULE)
            ctx.warn(WarningType.IMPOSSIBLE_TO_SCHEDULE, owner, msg + "; ignored")
            return None
        return ref

    def constraints(self) -> list[Constraint]:
        out: list[Constraint] = []
        for rc in self.ctx.constraints:
            kind = ConstraintKind(rc.kind)
            if kind is not ConstraintKind.SYNCHRONIZE and rc.ref is None:
                raise self.ctx.error(
                    f"<{kind}> needs a ref attribute", element=rc.where, attribute="ref"
                )
            if kind is not ConstraintKind.SYNCHRONIZE and not rc.syncs:
                raise self.ctx.error(f"<{kind}> needs at least one <sync ref>", element=rc.where)
            try:
                ref = None if rc.ref is None else parse_sync_ref(rc.ref, block_id=self.ctx.block_id)
                targets = [parse_sync_ref(s, block_id=self.ctx.block_id) for s in rc.syncs]
            except BMLError as e:
                raise self.ctx.error(str(e), element=rc.where, attribute="ref") from None
            if kind is ConstraintKind.SYNCHRONIZE and len(targets) + (ref is not None) < 2:
                raise self.ctx.error(
                    "<synchronize> needs at least two sync points", element=rc.where
                )
            kept_ref = (
                None if ref is None else self._check(ref, "ref", rc.where, rc.required, rc.id)
            )
            kept = [
                k for t in targets if (k := self._check(t, "sync", rc.where, rc.required, rc.id))
            ]
            if kind is ConstraintKind.SYNCHRONIZE:
                whole = len(kept) + (kept_ref is not None) >= 2
            else:
                whole = kept_ref is not None and bool(kept)
            if not whole:
                self.ctx.warn(
                    WarningType.IMPOSSIBLE_TO_SCHEDULE,
                    rc.id,
                    f"{rc.where} lost its sync points to dropped behaviours; ignored",
                )
                continue
            out.append(Constraint(kind, tuple(kept), kept_ref, rc.id, rc.required))
        return out


# --------------------------------------------------------------------------- JSON writing
def _behavior_json(b: Behavior) -> dict[str, Any]:
    out: dict[str, Any] = {"type": b.type, "id": b.id}
    if isinstance(b, GestureBehavior):
        out["lexeme"] = b.lexeme
        if b.mode is not None:
            out["mode"] = str(b.mode)
        if b.target is not None:
            out["target"] = b.target
    elif isinstance(b, PointingBehavior):
        out["target"] = b.target
        if b.mode is not None:
            out["mode"] = str(b.mode)
    elif isinstance(b, HeadBehavior):
        out.update(lexeme=b.lexeme, repetition=b.repetition, amount=b.amount)
    elif isinstance(b, HeadDirectionShiftBehavior):
        out["target"] = b.target
    elif isinstance(b, GazeBehavior):
        out.update(target=b.target, offsetAngle=b.offset_angle)
        if b.influence is not None:
            out["influence"] = str(b.influence)
        if b.offset_direction is not None:
            out["offsetDirection"] = str(b.offset_direction)
    elif isinstance(b, PostureBehavior):
        if b.stance is not None:
            out["stance"] = str(b.stance)
        out["poses"] = [
            ({"part": p.part} if p.part is not None else {}) | {"lexeme": p.lexeme} for p in b.poses
        ]
    elif isinstance(b, SpeechBehavior):
        segs: list[Any] = []
        pos = 0
        for m in b.marks:
            segs.append(b.text[pos : m.offset])
            segs.append({"sync": m.id} | ({} if m.time is None else {"time": m.time}))
            pos = m.offset
        segs.append(b.text[pos:])
        out["text"] = segs
    elif isinstance(b, WaitBehavior) and b.max_wait is not None:
        out["max-wait"] = b.max_wait
    elif isinstance(b, FaceLexemeBehavior):
        out.update(lexeme=b.lexeme, amount=b.amount)
    elif isinstance(b, FaceFacsBehavior):
        out.update(au=b.au, side=str(b.side), amount=b.amount)
    elif isinstance(b, FaceShiftBehavior):
        out.update({"lexeme": b.lexeme} if b.lexeme is not None else {"au": b.au})
        out.update(side=str(b.side), amount=b.amount)
    if isinstance(b, SpeechBehavior) and b.visemes:
        out["posecast:visemes"] = [{"time": m.time, "viseme": m.viseme} for m in b.visemes]
    out.update({k: str(v) for k, v in b.sync.items()})
    out.update(b.attrs)
    if b.required:
        out["required"] = True
    return out


def block_to_json(block: BMLBlock) -> dict[str, Any]:
    """The JSON form of a block (``parse_bml_json`` reads it back to an equal block)."""
    out: dict[str, Any] = {"id": block.id, "composition": str(block.composition)}
    if block.character_ids:
        out["characterIds"] = list(block.character_ids)
    out.update(block.attrs)
    out["behaviors"] = [_behavior_json(b) for b in block.behaviors]
    cons = []
    for c in block.constraints:
        d: dict[str, Any] = {"type": str(c.kind), "syncs": [str(t) for t in c.targets]}
        if c.id is not None:
            d["id"] = c.id
        if c.ref is not None:
            d["ref"] = str(c.ref)
        if c.required:
            d["required"] = True
        cons.append(d)
    out["constraints"] = cons
    return out

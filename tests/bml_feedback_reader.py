"""A strict reader of BML 1.0 feedback XML, for tests: an XSD-like structural check.

Written from what the reference (SAIBA / OpenBMLParser) feedback reader requires, not from
posecast's writer: it parses a message with ``xml.etree`` and raises ``FeedbackInvalid``
naming the element and attribute at fault. Rules:

* the root is ``blockProgress``, ``syncPointProgress``, ``warningFeedback`` or
  ``predictionFeedback`` in the BML 1.0 namespace; attributes without a namespace must be
  the element's own (anything else must be in another namespace: a custom attribute);
* blockProgress: ``id`` ``block:start`` or ``block:end`` (required), ``globalTime``
  (required number), ``characterId``;
* syncPointProgress: ``id`` ``block:behaviour:sync`` (required; a repeated stroke
  ``block:behaviour:stroke:N``), ``time`` and ``globalTime`` (required numbers),
  ``characterId``;
* warningFeedback: ``id`` and ``type`` (one of the seven BML 1.0 types) required,
  ``characterId``; text content only;
* predictionFeedback: ``characterId``; children ``bml`` (``id`` required, ``globalStart``
  / ``globalEnd`` numbers) and core behaviours, each with ``id`` ``block:behaviour``, the
  attributes its class requires (gesture and head: ``lexeme``; pointing and
  headDirectionShift: ``target``), ``mode`` one of LEFT_HAND / RIGHT_HAND / BOTH_HANDS, and
  sync-point attributes of its class only, each a plain decimal number (no exponent, as
  the reference reader's sync-reference parser splits on ``-`` and ``+``); a speech holds
  one ``<text>`` whose ``<sync id ref>`` children carry numbers.

Every number must be finite. ``read_feedback`` returns ``(kind, info)`` with what a test
cross-checks: ids and times.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from typing import Any

BML = "http://www.bml-initiative.org/bml/bml-1.0"
WARNING_TYPES = {
    "PARSING_FAILURE",
    "NO_SUCH_TARGET",
    "IMPOSSIBLE_TO_SCHEDULE",
    "BEHAVIOR_TYPE_NOT_SUPPORTED",
    "CUSTOM_BEHAVIOUR_NOT_SUPPORTED",
    "CUSTOM_ATTRIBUTE_NOT_SUPPORTED",
    "CANNOT_CREATE_BEHAVIOR",
}
_SEVEN = ("start", "ready", "strokeStart", "stroke", "strokeEnd", "relax", "end")
#: The reference parser's behaviour classes: default sync points, required and optional
#: attributes.
BEHAVIOURS: dict[str, tuple[tuple[str, ...], tuple[str, ...], tuple[str, ...]]] = {
    "gesture": (_SEVEN, ("lexeme",), ("mode", "target")),
    "pointing": (_SEVEN, ("target",), ("mode",)),
    "head": (_SEVEN, ("lexeme",), ("repetition", "amount")),
    "headDirectionShift": (_SEVEN, ("target",), ()),
    "gaze": (("start", "ready", "relax", "end"), (), ("target", "influence", "offsetAngle",
                                                      "offsetDirection")),
    "gazeShift": (("start", "end"), (), ("target", "influence", "offsetAngle",
                                         "offsetDirection")),
    "posture": (("start", "ready", "relax", "end"), (), ()),
    "postureShift": (("start", "end"), (), ()),
    "speech": (("start", "end"), (), ()),
    "wait": (("start", "end"), (), ("max-wait",)),
    "faceLexeme": (("start", "attackPeak", "relax", "end"), ("lexeme",), ("amount",)),
    # BML 1.0's faceFacs (STANDARDS.md: au, side, amount); faceShift, a lasting faceLexeme
    # (posecast also takes an au for it)
    "faceFacs": (("start", "attackPeak", "relax", "end"), ("au",), ("side", "amount")),
    "faceShift": (("start", "end"), (), ("lexeme", "au", "side", "amount")),
    "locomotion": (("start", "end"), ("target",), ("manner",)),
}  # fmt: skip
MODES = {"LEFT_HAND", "RIGHT_HAND", "BOTH_HANDS"}
_DECIMAL = re.compile(r"^-?\d+(\.\d+)?\Z")
_ID = re.compile(r"^[A-Za-z_][\w.\-]*\Z")


class FeedbackInvalid(ValueError):
    """The message is not BML 1.0 feedback the reference reader accepts."""


def _local(tag: str) -> tuple[str, str]:
    if tag.startswith("{"):
        ns, _, name = tag[1:].partition("}")
        return ns, name
    return "", tag


def _attrs(el: ET.Element, allowed: set[str], where: str) -> dict[str, str]:
    out = {}
    for key, value in el.attrib.items():
        ns, name = _local(key)
        if ns:
            continue  # a custom attribute in its own namespace
        if name not in allowed:
            raise FeedbackInvalid(f"{where}: attribute {name!r} is not allowed here")
        out[name] = value
    return out


def _required(a: dict[str, str], name: str, where: str) -> str:
    if name not in a:
        raise FeedbackInvalid(f"{where}: required attribute {name!r} is missing")
    return a[name]


def _number(text: str, what: str, *, decimal: bool = False) -> float:
    try:
        v = float(text)
    except ValueError:
        raise FeedbackInvalid(f"{what}: {text!r} is not a number") from None
    if not math.isfinite(v):
        raise FeedbackInvalid(f"{what}: {text!r} is not finite")
    if decimal and not _DECIMAL.match(text):
        raise FeedbackInvalid(f"{what}: {text!r} is not a plain decimal number")
    return v


def _ids(text: str, n: int, what: str) -> list[str]:
    parts = text.split(":")
    if len(parts) != n or not all(_ID.match(p) for p in parts):
        raise FeedbackInvalid(f"{what}: id {text!r} is not {n} ':'-separated ids")
    return parts


def read_feedback(text: str) -> tuple[str, dict[str, Any]]:
    """Check one feedback message (see the module docstring); ``(kind, info)``.

    info: blockProgress ``{"block", "kind", "globalTime", "characterId"}``;
    syncPointProgress ``{"block", "behaviour", "sync", "time", "globalTime",
    "characterId"}``; warningFeedback ``{"id", "type", "text", "characterId"}``;
    predictionFeedback ``{"characterId", "blocks": {id: (start, end)}, "behaviours":
    {(block, behaviour): (type, {sync: time})}}``.
    """
    try:
        root = ET.fromstring(text)
    except ET.ParseError as e:
        raise FeedbackInvalid(f"not well-formed XML: {e}") from None
    ns, kind = _local(root.tag)
    if ns != BML:
        raise FeedbackInvalid(f"root {root.tag!r} is not in the BML 1.0 namespace")
    if kind == "blockProgress":
        a = _attrs(root, {"id", "globalTime", "characterId"}, kind)
        parts = _required(a, "id", kind).split(":")
        if len(parts) != 2 or parts[1] not in ("start", "end") or not _ID.match(parts[0]):
            raise FeedbackInvalid(f"{kind}: id {a['id']!r} is not 'block:start' or 'block:end'")
        gt = _number(_required(a, "globalTime", kind), f"{kind} globalTime")
        _no_children(root, kind)
        return kind, {"block": parts[0], "kind": parts[1], "globalTime": gt,
                      "characterId": a.get("characterId")}  # fmt: skip
    if kind == "syncPointProgress":
        a = _attrs(root, {"id", "time", "globalTime", "characterId"}, kind)
        ident = _required(a, "id", kind)
        parts = ident.split(":")
        if len(parts) == 4:
            if parts[2] != "stroke" or not parts[3].isdigit():
                raise FeedbackInvalid(f"{kind}: id {ident!r}: only a stroke has a repetition")
            parts = [parts[0], parts[1], f"stroke:{parts[3]}"]
        else:
            parts = _ids(ident, 3, kind)
        t = _number(_required(a, "time", kind), f"{kind} time")
        gt = _number(_required(a, "globalTime", kind), f"{kind} globalTime")
        _no_children(root, kind)
        return kind, {"block": parts[0], "behaviour": parts[1], "sync": parts[2], "time": t,
                      "globalTime": gt, "characterId": a.get("characterId")}  # fmt: skip
    if kind == "warningFeedback":
        a = _attrs(root, {"id", "type", "characterId"}, kind)
        ident = _required(a, "id", kind)
        wtype = _required(a, "type", kind)
        if wtype not in WARNING_TYPES:
            raise FeedbackInvalid(f"{kind}: type {wtype!r} is not a BML 1.0 warning type")
        _no_children(root, kind)
        return kind, {"id": ident, "type": wtype, "text": root.text or "",
                      "characterId": a.get("characterId")}  # fmt: skip
    if kind == "predictionFeedback":
        a = _attrs(root, {"characterId"}, kind)
        blocks: dict[str, tuple[float | None, float | None]] = {}
        behaviours: dict[tuple[str, str], tuple[str, dict[str, float]]] = {}
        for child in root:
            cns, ckind = _local(child.tag)
            if cns != BML:
                continue  # custom content
            where = f"{kind} <{ckind}>"
            if ckind == "bml":
                ca = _attrs(child, {"id", "globalStart", "globalEnd"}, where)
                bid = _required(ca, "id", where)
                gs, ge = ca.get("globalStart"), ca.get("globalEnd")
                blocks[bid] = (
                    None if gs is None else _number(gs, f"{where} globalStart"),
                    None if ge is None else _number(ge, f"{where} globalEnd"),
                )
                continue
            if ckind not in BEHAVIOURS:
                raise FeedbackInvalid(f"{where}: not a BML 1.0 behaviour")
            syncs, required, optional = BEHAVIOURS[ckind]
            ca = _attrs(child, {"id", *syncs, *required, *optional}, where)
            bid, beh = _ids(_required(ca, "id", where), 2, where)
            where = f"{where} id={ca['id']!r}"
            for r in required:
                if not _required(ca, r, where).strip():
                    raise FeedbackInvalid(f"{where}: attribute {r!r} is empty")
            if "mode" in ca and ca["mode"] not in MODES:
                raise FeedbackInvalid(f"{where}: mode {ca['mode']!r} is not a BML 1.0 mode")
            times = {s: _number(ca[s], f"{where} {s}", decimal=True) for s in syncs if s in ca}
            if ckind == "speech":
                texts = [c for c in child if _local(c.tag) == (BML, "text")]
                if len(texts) > 1:
                    raise FeedbackInvalid(f"{where}: more than one <text>")
                for t in texts:
                    for mark in t:
                        if _local(mark.tag) != (BML, "sync"):
                            raise FeedbackInvalid(f"{where}: <text> holds only <sync> marks")
                        ma = _attrs(mark, {"id", "ref"}, f"{where} <sync>")
                        mid = _required(ma, "id", f"{where} <sync>")
                        ref = _required(ma, "ref", f"{where} <sync>")
                        times[mid] = _number(ref, f"{where} <sync id={mid!r}>", decimal=True)
            elif len(child):
                allowed = {"posture": {"stance", "pose"}, "postureShift": {"stance", "pose"}}
                for c in child:
                    if _local(c.tag)[1] not in allowed.get(ckind, set()) | {"description"}:
                        raise FeedbackInvalid(f"{where}: unexpected child {c.tag!r}")
            behaviours[(bid, beh)] = (ckind, times)
        return kind, {"characterId": a.get("characterId"), "blocks": blocks,
                      "behaviours": behaviours}  # fmt: skip
    raise FeedbackInvalid(f"{kind!r} is not a BML 1.0 feedback element")


def _no_children(el: ET.Element, where: str) -> None:
    if len(el):
        raise FeedbackInvalid(f"{where}: no child elements allowed")

"""Emotion requests from dialogue managers: EmotionML 1.0 documents and a JSON form.

Both become an ``EmotionRequest``: a point ``(evaluation, activation)`` inside the unit
disc (see ``posecast.engine.core.emotion``), where the emotion came from, and the discrete
emotions it named.

EmotionML
---------
``<emotionml xmlns="http://www.w3.org/2009/10/emotionml" version="1.0">`` holding
``<emotion>`` elements (a lone ``<emotion>`` root is accepted too, and so are documents
without the namespace). ``category-set`` / ``dimension-set`` on ``<emotionml>`` are the
defaults of its emotions. Understood vocabularies, named by their W3C URIs
``http://www.w3.org/TR/emotion-voc/xml#ID`` (dated versions of the note too):

=======================  ===========  =================================================
ID                       kind         use
=======================  ===========  =================================================
big6                     category     Ekman's six, placed as in ``engine.emotion``
everyday-categories      category     the 17 everyday words, placed as in ``engine.emotion``
occ-categories           category     the 22 OCC emotions, placed as in ``engine.emotion``
pad-dimensions           dimension    pleasure -> evaluation, arousal -> activation
                                      (dominance is read, checked and otherwise unused)
fsre-dimensions          dimension    valence -> evaluation, arousal -> activation
                                      (potency, unpredictability unused)
intensity-dimension      dimension    intensity scales the emotion's radius
=======================  ===========  =================================================

posecast publishes one vocabulary of its own, for activation-evaluation directly::

    POSECAST_VOCABULARY = "http://posecast.dev/emotionml/activation-evaluation"

with the dimensions ``activation`` and ``evaluation`` (``POSECAST_VOCABULARY_XML`` is its
definition in EmotionML's vocabulary format). Every EmotionML value lies in [0, 1]; a
dimension value v becomes the disc coordinate ``x = 2 v - 1``.

How one ``<emotion>`` becomes a point:

1. its categories (``value`` = intensity, default 1) combine as in
   ``emotions_to_disc``: the intensity-weighted vector sum of their directions;
2. a dimension mapped to evaluation or activation replaces that coordinate (the other stays
   as the categories gave it, 0 without categories);
3. an ``intensity`` dimension multiplies the result;
4. the point is clamped into the unit disc.

``confidence`` is checked ([0, 1]) and otherwise unused; a dimension's ``<trace>`` counts
as its last sample (the latest state). ``<info>``, ``<reference>``, ``<appraisal>`` and
``<action-tendency>`` are ignored, and so are elements of other namespaces. An emotion
needs at least one category or one evaluation/activation dimension.

JSON
----
``parse_emotion_json`` takes one of::

    {"evaluation": -0.2, "activation": 0.6}          # both, each in [-1, 1]
    {"emotions": {"happiness": 0.7, "hope": 0.3}}    # names of engine.emotion, values in [0, 1]

and ``parse_emotion_values`` the same values as arguments (a control socket's ``emotion``
message carries them as its fields): one check, one set of messages, for REST and sockets.

Errors: everything invalid raises ``EmotionError`` (a ``ValueError``) with a message
naming the element, attribute or key.
"""

from __future__ import annotations

import json
import math
import re
import xml.etree.ElementTree as ET
from collections.abc import Collection, Mapping
from dataclasses import dataclass, field
from typing import Any

from posecast.engine.core.emotion import (
    BIG6,
    EMOTION_ANGLES,
    EVERYDAY,
    NEUTRAL,
    OCC,
    clamp_to_disc,
    emotions_to_disc,
    normalize_emotion_name,
)

from .xmlsafe import DEFAULT_MAX_BYTES, XMLError, parse_xml

EMOTIONML_NS = "http://www.w3.org/2009/10/emotionml"
#: Most names one ``emotions`` object may give.
MAX_EMOTIONS = 32
POSECAST_VOCABULARY = "http://posecast.dev/emotionml/activation-evaluation"

POSECAST_VOCABULARY_XML = f"""<?xml version="1.0" encoding="UTF-8"?>
<emotionml xmlns="{EMOTIONML_NS}" version="1.0">
  <vocabulary type="dimension" id="activation-evaluation">
    <info>Activation-evaluation disc of posecast: a value v in [0, 1] is the disc
      coordinate 2v - 1 (0 = most passive / most negative, 0.5 = neutral).</info>
    <item name="activation"/>
    <item name="evaluation"/>
  </vocabulary>
</emotionml>
"""

_W3C_VOCAB = re.compile(
    r"^https?://www\.w3\.org/TR/(?:\d{4}/[A-Z]+-)?emotion-voc(?:-\d{8})?/xml#(?P<id>[\w-]+)\Z"
)
_NUMBER = re.compile(r"^\s*[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?\s*\Z", re.ASCII)


class EmotionError(ValueError):
    """An emotion request (EmotionML or JSON) is malformed or outside its ranges."""


@dataclass(frozen=True)
class EmotionRequest:
    """A request to set a character's emotion.

    Attributes:
        evaluation: e_e in [-1, 1], inside the unit disc together with ``activation``.
        activation: e_a in [-1, 1].
        source: where it came from, e.g. ``"json:dimensions"``, ``"json:emotions"``,
            ``"emotionml:big6"``, ``"emotionml:pad-dimensions+big6"``.
        categories: the discrete emotions given, normalised name -> intensity in [0, 1].
        dimensions: the dimension values given, name -> value in the request's own scale
            (EmotionML [0, 1]; JSON evaluation/activation [-1, 1]).
    """

    evaluation: float
    activation: float
    source: str
    categories: dict[str, float] = field(default_factory=dict)
    dimensions: dict[str, float] = field(default_factory=dict)

    @property
    def point(self) -> tuple[float, float]:
        """``(evaluation, activation)``."""
        return (self.evaluation, self.activation)


# --------------------------------------------------------------------------- vocabularies
@dataclass(frozen=True)
class _Vocabulary:
    id: str
    kind: str  # "category" or "dimension"
    names: tuple[str, ...]
    axes: Mapping[str, str] = field(default_factory=dict)  # dimension -> axis or ""


_VOCABULARIES: dict[str, _Vocabulary] = {
    v.id: v
    for v in (
        _Vocabulary("big6", "category", BIG6),
        _Vocabulary("everyday-categories", "category", EVERYDAY),
        _Vocabulary("occ-categories", "category", OCC),
        _Vocabulary(
            "pad-dimensions",
            "dimension",
            ("pleasure", "arousal", "dominance"),
            {"pleasure": "evaluation", "arousal": "activation", "dominance": ""},
        ),
        _Vocabulary(
            "fsre-dimensions",
            "dimension",
            ("valence", "potency", "arousal", "unpredictability"),
            {
                "valence": "evaluation",
                "arousal": "activation",
                "potency": "",
                "unpredictability": "",
            },
        ),
        _Vocabulary("intensity-dimension", "dimension", ("intensity",), {"intensity": "intensity"}),
        _Vocabulary(
            "activation-evaluation",
            "dimension",
            ("activation", "evaluation"),
            {"activation": "activation", "evaluation": "evaluation"},
        ),
    )
}
_KNOWN_W3C = (
    "big6",
    "everyday-categories",
    "occ-categories",
    "pad-dimensions",
    "fsre-dimensions",
    "intensity-dimension",
)


def _vocabulary(uri: str, kind: str, where: str) -> _Vocabulary:
    uri = uri.strip()
    vid: str | None = None
    if uri in (POSECAST_VOCABULARY, POSECAST_VOCABULARY + "#activation-evaluation"):
        vid = "activation-evaluation"
    else:
        m = _W3C_VOCAB.match(uri)
        if m and m.group("id") in _KNOWN_W3C:
            vid = m.group("id")
    if vid is None:
        raise EmotionError(
            f"{where}: unsupported {kind}-set {uri!r}; posecast understands the W3C vocabularies "
            f"http://www.w3.org/TR/emotion-voc/xml#ID with ID one of {', '.join(_KNOWN_W3C)}, "
            f"and {POSECAST_VOCABULARY}"
        )
    voc = _VOCABULARIES[vid]
    if voc.kind != kind:
        raise EmotionError(f"{where}: {uri!r} is a {voc.kind} vocabulary, not a {kind} vocabulary")
    return voc


# --------------------------------------------------------------------------- helpers
def _unit_value(text: str, where: str) -> float:
    if not _NUMBER.match(text):
        raise EmotionError(f"{where} must be a number in [0, 1], got {text!r}")
    v = float(text)
    if not (math.isfinite(v) and 0.0 <= v <= 1.0):
        raise EmotionError(f"{where} must lie in [0, 1], got {text!r}")
    return v


def _split(tag: str) -> tuple[str, str]:
    if tag.startswith("{"):
        ns, _, local = tag[1:].partition("}")
        return ns, local
    return "", tag


def _is_ours(ns: str) -> bool:
    return ns in ("", EMOTIONML_NS)


def _attrs(el: ET.Element) -> dict[str, str]:
    """Attributes without a namespace (the EmotionML ones)."""
    return {k: v for k, v in el.attrib.items() if not k.startswith("{")}


def _dimension_value(el: ET.Element, where: str) -> float:
    attrs = _attrs(el)
    traces = [c for c in el if _split(c.tag) == (_split(el.tag)[0], "trace")]
    if "value" in attrs:
        if traces:
            raise EmotionError(f"{where} has both a value and a <trace>; give one")
        return _unit_value(attrs["value"], f"{where} attribute value")
    if not traces:
        raise EmotionError(f"{where} needs a value attribute (or a <trace>)")
    if len(traces) > 1:
        raise EmotionError(f"{where} has {len(traces)} <trace> elements; give one")
    samples = traces[0].get("samples", "").split()
    if not samples:
        raise EmotionError(f"{where} <trace> needs a non-empty samples attribute")
    vals = [_unit_value(s, f"{where} <trace> sample {i + 1}") for i, s in enumerate(samples)]
    return vals[-1]


# --------------------------------------------------------------------------- EmotionML
def _emotion(el: ET.Element, index: int, defaults: Mapping[str, str]) -> EmotionRequest:
    attrs = _attrs(el)
    label = attrs.get("id")
    where = f"<emotion> {index + 1}" + (f" (id {label!r})" if label else "")
    version = attrs.get("version")
    if version is not None and version.strip() != "1.0":
        raise EmotionError(f"{where}: EmotionML version {version!r} is not supported (1.0)")
    cat_uri = attrs.get("category-set", defaults.get("category-set"))
    dim_uri = attrs.get("dimension-set", defaults.get("dimension-set"))

    categories: dict[str, float] = {}
    dimensions: dict[str, float] = {}
    cat_voc: _Vocabulary | None = None
    dim_voc: _Vocabulary | None = None
    for child in el:
        ns, local = _split(child.tag)
        if not _is_ours(ns):
            continue
        cattrs = _attrs(child)
        if local == "category":
            if cat_uri is None:
                raise EmotionError(f"{where}: <category> needs a category-set on the emotion")
            cat_voc = cat_voc or _vocabulary(cat_uri, "category", where)
            raw = cattrs.get("name")
            if raw is None or not raw.strip():
                raise EmotionError(f"{where}: <category> needs a name attribute")
            name = normalize_emotion_name(raw)
            cwhere = f"{where} <category name={raw!r}>"
            if name not in cat_voc.names:
                raise EmotionError(
                    f"{cwhere}: not in vocabulary {cat_voc.id} ({', '.join(cat_voc.names)})"
                )
            if name in categories:
                raise EmotionError(f"{cwhere}: category given twice")
            value = cattrs.get("value")
            categories[name] = 1.0 if value is None else _unit_value(value, f"{cwhere} value")
            if "confidence" in cattrs:
                _unit_value(cattrs["confidence"], f"{cwhere} confidence")
        elif local == "dimension":
            if dim_uri is None:
                raise EmotionError(f"{where}: <dimension> needs a dimension-set on the emotion")
            dim_voc = dim_voc or _vocabulary(dim_uri, "dimension", where)
            raw = cattrs.get("name")
            if raw is None or not raw.strip():
                raise EmotionError(f"{where}: <dimension> needs a name attribute")
            name = raw.strip().lower()
            dwhere = f"{where} <dimension name={raw!r}>"
            if name not in dim_voc.names:
                raise EmotionError(
                    f"{dwhere}: not in vocabulary {dim_voc.id} ({', '.join(dim_voc.names)})"
                )
            if name in dimensions:
                raise EmotionError(f"{dwhere}: dimension given twice")
            dimensions[name] = _dimension_value(child, dwhere)
            if "confidence" in cattrs:
                _unit_value(cattrs["confidence"], f"{dwhere} confidence")
        elif local in ("info", "reference", "appraisal", "action-tendency"):
            continue
        else:
            raise EmotionError(f"{where}: unexpected element <{local}> in an <emotion>")

    e, a = emotions_to_disc(categories) if categories else (0.0, 0.0)
    placed = bool(categories)
    scale = 1.0
    for name, v in dimensions.items():
        assert dim_voc is not None
        axis = dim_voc.axes.get(name, "")
        if axis == "evaluation":
            e, placed = 2.0 * v - 1.0, True
        elif axis == "activation":
            a, placed = 2.0 * v - 1.0, True
        elif axis == "intensity":
            scale = v
    if not placed:
        raise EmotionError(
            f"{where} gives neither a category nor an evaluation/activation dimension, so it "
            "cannot be placed on the activation-evaluation disc"
        )
    e, a = clamp_to_disc(e * scale, a * scale)
    used = [v.id for v in (dim_voc, cat_voc) if v is not None]
    return EmotionRequest(e, a, "emotionml:" + "+".join(used), categories, dimensions)


def parse_emotionml_all(
    data: str | bytes, *, max_bytes: int = DEFAULT_MAX_BYTES
) -> list[EmotionRequest]:
    """Every ``<emotion>`` of an EmotionML document, in document order.

    Raises:
        EmotionError: unsafe or malformed XML, or invalid EmotionML (see the module docstring).
    """
    try:
        root = parse_xml(data, max_bytes=max_bytes)
    except XMLError as e:
        raise EmotionError(f"EmotionML refused: {e}") from None
    ns, local = _split(root.tag)
    if not _is_ours(ns) or local not in ("emotionml", "emotion"):
        raise EmotionError(
            f"root element must be <emotionml> (or <emotion>) in namespace {EMOTIONML_NS}, "
            f"got {root.tag!r}"
        )
    if local == "emotion":
        return [_emotion(root, 0, {})]
    rattrs = _attrs(root)
    version = rattrs.get("version")
    if version is not None and version.strip() != "1.0":
        raise EmotionError(f"<emotionml>: version {version!r} is not supported (1.0)")
    defaults: dict[str, str] = {
        k: rattrs[k] for k in ("category-set", "dimension-set") if k in rattrs
    }
    emotions = [c for c in root if _split(c.tag)[1] == "emotion" and _is_ours(_split(c.tag)[0])]
    for c in root:
        cns, clocal = _split(c.tag)
        if _is_ours(cns) and clocal not in ("emotion", "info", "vocabulary"):
            raise EmotionError(f"<emotionml>: unexpected element <{clocal}>")
    if not emotions:
        raise EmotionError("<emotionml> holds no <emotion>")
    return [_emotion(el, i, defaults) for i, el in enumerate(emotions)]


def parse_emotionml(data: str | bytes, *, max_bytes: int = DEFAULT_MAX_BYTES) -> EmotionRequest:
    """The one ``<emotion>`` of an EmotionML document (several are an error: send one).

    Raises:
        EmotionError: as ``parse_emotionml_all``, or the document holds several emotions.
    """
    found = parse_emotionml_all(data, max_bytes=max_bytes)
    if len(found) != 1:
        raise EmotionError(
            f"the document holds {len(found)} <emotion> elements; an emotion request takes one"
        )
    return found[0]


# --------------------------------------------------------------------------- JSON
def _disc_coordinate(v: object, key: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise EmotionError(f"{key!r} must be a number in [-1, 1], got {_show(v)}")
    x = float(v)
    if not (math.isfinite(x) and -1.0 <= x <= 1.0):
        raise EmotionError(f"{key!r} must lie in [-1, 1], got {v!r}")
    return x


def _show(v: object) -> str:
    s = repr(v)
    return s if len(s) <= 40 else s[:37] + "..."


def parse_emotion_json(obj: Any, *, extra_keys: Collection[str] = ()) -> EmotionRequest:
    """Parse the JSON form (see the module docstring): an object with the keys of
    :func:`parse_emotion_values`.

    Args:
        obj: the decoded JSON object (a ``dict``), or its text (``str`` / ``bytes``).
        extra_keys: keys the caller handles itself (e.g. a smoothing time); they are ignored
            here. Any other unknown key is an error.

    Raises:
        EmotionError: not an object, unknown keys, or as :func:`parse_emotion_values`.
    """
    if isinstance(obj, str | bytes | bytearray):
        try:
            obj = json.loads(obj)
        except (ValueError, UnicodeDecodeError) as err:
            raise EmotionError(f"emotion request is not valid JSON: {err}") from None
    if not isinstance(obj, Mapping):
        raise EmotionError(f"emotion request must be a JSON object, got {type(obj).__name__}")
    unknown = sorted(
        str(k)
        for k in obj
        if k not in ("evaluation", "activation", "emotions") and k not in extra_keys
    )
    if unknown:
        raise EmotionError(
            f"unknown key(s) {unknown} in emotion request; expected 'evaluation' and "
            "'activation', or 'emotions'"
        )
    return parse_emotion_values(obj.get("evaluation"), obj.get("activation"), obj.get("emotions"))


def parse_emotion_values(
    evaluation: object = None, activation: object = None, emotions: object = None
) -> EmotionRequest:
    """The values of the JSON form, None where not given: ``evaluation`` and ``activation``
    together (numbers in [-1, 1], clamped into the unit disc), or ``emotions`` (at most
    ``MAX_EMOTIONS`` names of ``engine.emotion`` -> intensity in [0, 1]; none: neutral).

    The one check of an emotion's values, whichever way they came (a REST body through
    :func:`parse_emotion_json`, an ``emotion`` message on a control socket): the same input
    gets the same error everywhere.

    Raises:
        EmotionError: both or neither form, half a pair, unknown or repeated names, values
            of the wrong type or out of range.
    """
    has_dims = evaluation is not None or activation is not None
    if has_dims and emotions is not None:
        raise EmotionError("give either 'evaluation'/'activation' or 'emotions', not both")
    if has_dims:
        if evaluation is None or activation is None:
            missing = "evaluation" if evaluation is None else "activation"
            raise EmotionError(f"'evaluation' and 'activation' go together; {missing!r} is missing")
        ev = _disc_coordinate(evaluation, "evaluation")
        ac = _disc_coordinate(activation, "activation")
        e, a = clamp_to_disc(ev, ac)
        return EmotionRequest(e, a, "json:dimensions", {}, {"evaluation": ev, "activation": ac})
    if emotions is None:
        raise EmotionError("emotion request needs 'evaluation' and 'activation', or 'emotions'")
    if not isinstance(emotions, Mapping):
        raise EmotionError(
            f"'emotions' must be an object of name -> intensity, got {type(emotions).__name__}"
        )
    if len(emotions) > MAX_EMOTIONS:
        raise EmotionError(
            f"'emotions' may name at most {MAX_EMOTIONS} emotions, got {len(emotions)}"
        )
    categories: dict[str, float] = {}
    for name, value in emotions.items():
        if not isinstance(name, str):
            raise EmotionError(f"emotion names must be strings, got {_show(name)}")
        key = normalize_emotion_name(name)
        if key != NEUTRAL and key not in EMOTION_ANGLES:
            raise EmotionError(
                f"unknown emotion {_show(name)} in 'emotions'; known: "
                f"{', '.join(EMOTION_ANGLES)}, neutral"
            )
        if key in categories:
            raise EmotionError(f"emotion {key!r} is given twice in 'emotions'")
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise EmotionError(
                f"intensity of {_show(name)} must be a number in [0, 1], got {_show(value)}"
            )
        v = float(value)
        if not (math.isfinite(v) and 0.0 <= v <= 1.0):
            raise EmotionError(f"intensity of {_show(name)} must lie in [0, 1], got {value!r}")
        categories[key] = v
    e, a = emotions_to_disc(categories)
    return EmotionRequest(e, a, "json:emotions", categories, {})


def parse_emotion_document(data: Any, *, max_bytes: int = DEFAULT_MAX_BYTES) -> EmotionRequest:
    """Either form: a mapping or JSON text (first non-blank character ``{``) is JSON, anything
    else is EmotionML.

    Raises:
        EmotionError: as the parser chosen.
    """
    if isinstance(data, Mapping):
        return parse_emotion_json(data)
    if isinstance(data, str | bytes | bytearray):
        head = data.lstrip()[:1]
        if head in ("{", b"{"):
            if len(data) > max_bytes:
                raise EmotionError(f"emotion request is {len(data)} bytes, over {max_bytes}")
            return parse_emotion_json(data)
        return parse_emotionml(
            bytes(data) if isinstance(data, bytearray) else data, max_bytes=max_bytes
        )
    raise EmotionError(f"emotion request must be JSON or EmotionML, got {type(data).__name__}")

"""EmotionML 1.0 and JSON emotion requests: golden parses, every error class, safety, fuzz."""

from __future__ import annotations

import json
import math
from typing import Any
from xml.sax.saxutils import quoteattr

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from posecast.engine.core.emotion import BIG6 as BIG6_NAMES
from posecast.engine.core.emotion import EMOTION_ANGLES, emotions_to_disc
from posecast.engine.core.emotion import EVERYDAY as EVERYDAY_NAMES
from posecast.engine.core.emotion import OCC as OCC_NAMES
from posecast.formats.emotionml import (
    EMOTIONML_NS,
    POSECAST_VOCABULARY,
    POSECAST_VOCABULARY_XML,
    EmotionError,
    EmotionRequest,
    parse_emotion_document,
    parse_emotion_json,
    parse_emotionml,
    parse_emotionml_all,
)
from posecast.formats.xmlsafe import parse_xml

VOC = "http://www.w3.org/TR/emotion-voc/xml#"


def doc(body: str, **root: str) -> str:
    root.setdefault("version", "1.0")
    attrs = "".join(f" {k.replace('_', '-')}={quoteattr(v)}" for k, v in root.items())
    return f'<emotionml xmlns="{EMOTIONML_NS}"{attrs}>{body}</emotionml>'


# --------------------------------------------------------------------------- golden
def test_big6_category_with_intensity() -> None:
    r = parse_emotionml(
        doc(
            f'<emotion category-set="{VOC}big6">'
            '<category name="sadness" value="0.6" confidence="0.8"/></emotion>'
        )
    )
    assert r.source == "emotionml:big6"
    assert r.categories == {"sadness": 0.6}
    assert r.point == pytest.approx(emotions_to_disc({"sadness": 0.6}))
    assert math.hypot(*r.point) == pytest.approx(0.6)


def test_category_without_value_is_full_intensity_and_defaults_come_from_the_root() -> None:
    r = parse_emotionml(
        doc(
            '<emotion><category name="fears-confirmed"/></emotion>',
            category_set=f"{VOC}occ-categories",
        )
    )
    assert r.categories == {"fears-confirmed": 1.0}
    assert math.hypot(*r.point) == pytest.approx(1.0)
    assert math.degrees(math.atan2(r.activation, r.evaluation)) % 360 == pytest.approx(
        EMOTION_ANGLES["fears-confirmed"]
    )


def test_everyday_categories_mix() -> None:
    r = parse_emotionml(
        doc(
            f'<emotion category-set="{VOC}everyday-categories">'
            '<category name="relaxed" value="0.5"/><category name="pleased" value="0.5"/>'
            "</emotion>"
        )
    )
    assert r.point == pytest.approx(emotions_to_disc({"relaxed": 0.5, "pleased": 0.5}))
    assert r.evaluation > 0 > r.activation


def test_pad_dimensions_map_to_the_disc() -> None:
    r = parse_emotionml(
        doc(
            f'<emotion dimension-set="{VOC}pad-dimensions">'
            '<dimension name="pleasure" value="0.3"/><dimension name="arousal" value="0.8"/>'
            '<dimension name="dominance" value="0.9"/></emotion>'
        )
    )
    assert r.point == pytest.approx((-0.4, 0.6))
    assert r.dimensions == {"pleasure": 0.3, "arousal": 0.8, "dominance": 0.9}
    assert r.source == "emotionml:pad-dimensions"


def test_fsre_and_dated_vocabulary_uri_and_clamping() -> None:
    uri = "http://www.w3.org/TR/2014/NOTE-emotion-voc-20140401/xml#fsre-dimensions"
    r = parse_emotionml(
        doc(
            f'<emotion dimension-set="{uri}"><dimension name="valence" value="1"/>'
            '<dimension name="arousal" value="1"/><dimension name="potency" value="0.1"/>'
            "</emotion>"
        )
    )
    # (1, 1) is outside the disc: clamped radially
    assert r.point == pytest.approx((math.sqrt(0.5), math.sqrt(0.5)))


def test_posecast_vocabulary_and_its_definition() -> None:
    r = parse_emotionml(
        doc(
            f'<emotion dimension-set="{POSECAST_VOCABULARY}">'
            '<dimension name="evaluation" value="0.25"/><dimension name="activation" value="0.5"/>'
            "</emotion>"
        )
    )
    assert r.point == pytest.approx((-0.5, 0.0))
    root = parse_xml(POSECAST_VOCABULARY_XML)
    items = [el.get("name") for el in root.iter(f"{{{EMOTIONML_NS}}}item")]
    assert root.tag == f"{{{EMOTIONML_NS}}}emotionml" and items == ["activation", "evaluation"]


def test_categories_then_dimension_override_then_intensity() -> None:
    r = parse_emotionml(
        doc(
            f'<emotion category-set="{VOC}big6" dimension-set="{POSECAST_VOCABULARY}">'
            '<category name="anger"/><dimension name="activation" value="0.5"/></emotion>'
        )
    )
    e_anger, _ = emotions_to_disc({"anger": 1.0})
    assert r.point == pytest.approx((e_anger, 0.0))
    r = parse_emotionml(
        doc(
            f'<emotion category-set="{VOC}big6" dimension-set="{VOC}intensity-dimension">'
            '<category name="happiness"/><dimension name="intensity" value="0.4"/></emotion>'
        )
    )
    assert r.point == pytest.approx(emotions_to_disc({"happiness": 0.4}))
    assert r.source == "emotionml:intensity-dimension+big6"


def test_lone_emotion_root_no_namespace_trace_and_ignored_parts() -> None:
    r = parse_emotionml(
        f'<emotion version="1.0" dimension-set="{VOC}pad-dimensions" id="e1">'
        '<info><anything/></info><reference uri="http://example.org/clip.wav" role="expressedBy"/>'
        '<dimension name="arousal"><trace freq="10Hz" samples="0.1 0.4 0.9"/></dimension>'
        '<x:extra xmlns:x="http://example.org/x"/></emotion>'
    )
    assert r.point == pytest.approx((0.0, 0.8))


def test_several_emotions() -> None:
    text = doc(
        '<emotion><category name="joy" value="0.5"/></emotion>'
        '<emotion><category name="distress" value="0.5"/></emotion>',
        category_set=f"{VOC}occ-categories",
    )
    both = parse_emotionml_all(text)
    assert [list(r.categories) for r in both] == [["joy"], ["distress"]]
    with pytest.raises(EmotionError, match="holds 2 <emotion> elements"):
        parse_emotionml(text)


# --------------------------------------------------------------------------- errors
BIG6 = f'category-set="{VOC}big6"'
PAD = f'dimension-set="{VOC}pad-dimensions"'


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("<emotion", "EmotionML refused: not well-formed"),
        ('<bml xmlns="http://www.bml-initiative.org/bml/bml-1.0" id="b"/>', "root element must be"),
        (doc("", version="2.0"), "version '2.0' is not supported"),
        (doc(""), "holds no <emotion>"),
        (doc("<foo/>"), "unexpected element <foo>"),
        (doc('<emotion><category name="anger"/></emotion>'), "needs a category-set"),
        (doc(f'<emotion {BIG6}><category name="joy"/></emotion>'), "not in vocabulary big6"),
        (doc(f'<emotion {BIG6}><category/></emotion>'), "needs a name attribute"),
        (doc(f'<emotion {BIG6}><category name="fear" value="1.2"/></emotion>'),
         r"value must lie in \[0, 1\], got '1.2'"),
        (doc(f'<emotion {BIG6}><category name="fear" value="lots"/></emotion>'),
         "must be a number"),
        (doc(f'<emotion {BIG6}><category name="fear" value="NaN"/></emotion>'), "must be a number"),
        (doc(f'<emotion {BIG6}><category name="fear" confidence="-1"/></emotion>'),
         "confidence must lie"),
        (doc(f'<emotion {BIG6}><category name="fear"/><category name="Fear"/></emotion>'),
         "given twice"),
        (doc(f'<emotion category-set="{VOC}frijda-categories"><category name="x"/></emotion>'),
         "unsupported category-set"),
        (doc('<emotion category-set="#mine"><category name="x"/></emotion>'),
         "unsupported category-set '#mine'"),
        (doc(f'<emotion category-set="{VOC}pad-dimensions"><category name="x"/></emotion>'),
         "is a dimension vocabulary, not a category vocabulary"),
        (doc(f'<emotion {PAD}><dimension name="valence" value="0.5"/></emotion>'),
         "not in vocabulary pad-dimensions"),
        (doc(f'<emotion {PAD}><dimension name="arousal"/></emotion>'), "needs a value attribute"),
        (doc(f'<emotion {PAD}><dimension name="arousal" value="0.2">'
             '<trace samples="0.1"/></dimension></emotion>'), "both a value and a <trace>"),
        (doc(f'<emotion {PAD}><dimension name="arousal"><trace samples="0.1 7"/></dimension>'
             "</emotion>"), "sample 2 must lie"),
        (doc(f'<emotion {PAD}><dimension name="dominance" value="0.9"/></emotion>'),
         "cannot be placed"),
        (doc('<emotion><dimension name="arousal" value="0.9"/></emotion>'),
         "needs a dimension-set"),
        (doc(f'<emotion {PAD} version="0.9"><dimension name="arousal" value="0.9"/></emotion>'),
         "version '0.9'"),
        (doc(f'<emotion {BIG6}><category name="fear"/><bogus/></emotion>'),
         "unexpected element <bogus>"),
    ],
)  # fmt: skip
def test_emotionml_errors(text: str, message: str) -> None:
    with pytest.raises(EmotionError, match=message):
        parse_emotionml(text)


@pytest.mark.parametrize(
    "text",
    [
        # billion laughs
        '<?xml version="1.0"?><!DOCTYPE lolz [<!ENTITY lol "lol">'
        '<!ENTITY lol2 "&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;&lol;">'
        '<!ENTITY lol3 "&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;&lol2;">]>'
        f'<emotionml xmlns="{EMOTIONML_NS}"><emotion><info>&lol3;</info></emotion></emotionml>',
        # external entity (XXE)
        '<?xml version="1.0"?><!DOCTYPE e [<!ENTITY xxe SYSTEM "file:///etc/passwd">]>'
        f'<emotionml xmlns="{EMOTIONML_NS}"><emotion><info>&xxe;</info></emotion></emotionml>',
        # external DTD
        '<!DOCTYPE emotionml SYSTEM "http://example.org/emotionml.dtd">'
        f'<emotionml xmlns="{EMOTIONML_NS}"/>',
    ],
)
def test_unsafe_xml_is_refused(text: str) -> None:
    with pytest.raises(EmotionError, match="refuses document type declarations"):
        parse_emotionml(text)


def test_size_limit() -> None:
    text = doc(f'<emotion {BIG6}><category name="fear"/><info>{"x" * 5000}</info></emotion>')
    assert parse_emotionml(text).categories == {"fear": 1.0}
    with pytest.raises(EmotionError, match="over the limit of 1000"):
        parse_emotionml(text, max_bytes=1000)


# --------------------------------------------------------------------------- JSON
def test_json_forms() -> None:
    r = parse_emotion_json({"evaluation": -0.3, "activation": 0.25})
    assert r == EmotionRequest(
        -0.3, 0.25, "json:dimensions", {}, {"evaluation": -0.3, "activation": 0.25}
    )
    r = parse_emotion_json({"emotions": {"happiness": 0.7, "Happy_For": 0.2}})
    assert r.categories == {"happiness": 0.7, "happy-for": 0.2}
    assert r.point == pytest.approx(emotions_to_disc({"happiness": 0.7, "happy-for": 0.2}))
    r = parse_emotion_json('{"evaluation": 1, "activation": -1}')
    assert math.hypot(*r.point) == pytest.approx(1.0)
    r = parse_emotion_json({"emotions": {}, "tau": 2.0}, extra_keys=("tau",))
    assert r.point == (0.0, 0.0)


@pytest.mark.parametrize(
    ("obj", "message"),
    [
        ([1, 2], "must be a JSON object"),
        ("{not json", "not valid JSON"),
        ({}, "needs 'evaluation' and 'activation', or 'emotions'"),
        ({"evaluation": 0.1}, "'activation' is missing"),
        ({"evaluation": 0.1, "activation": 1.2}, r"'activation' must lie in \[-1, 1\]"),
        ({"evaluation": True, "activation": 0.0}, "must be a number"),
        ({"evaluation": "0.1", "activation": 0.0}, "must be a number"),
        ({"evaluation": 0.1, "activation": 0.0, "emotions": {}}, "not both"),
        ({"evaluation": 0.1, "activation": 0.0, "mood": 1}, r"unknown key\(s\) \['mood'\]"),
        ({"emotions": [["joy", 1]]}, "must be an object of name -> intensity"),
        ({"emotions": {"glee": 0.5}}, "unknown emotion 'glee'"),
        ({"emotions": {"joy": 2}}, r"intensity of 'joy' must lie in \[0, 1\]"),
        ({"emotions": {"joy": None}}, "must be a number"),
        ({"emotions": {"joy": 0.1, "JOY": 0.2}}, "given twice"),
        ({"emotions": {f"x{i}": 0.1 for i in range(33)}}, "at most 32 emotions, got 33"),
        ({"emotions": {"g" * 1000: 0.5}}, r"unknown emotion 'g{36}\.\.\. in"),  # shortened
    ],
)
def test_json_errors(obj: Any, message: str) -> None:
    with pytest.raises(EmotionError, match=message):
        parse_emotion_json(obj)


def test_document_dispatch() -> None:
    assert parse_emotion_document({"evaluation": 0.0, "activation": 0.5}).activation == 0.5
    assert parse_emotion_document(b'  {"emotions": {"fear": 0.5}}').categories == {"fear": 0.5}
    xml = doc(f'<emotion {BIG6}><category name="surprise"/></emotion>')
    assert parse_emotion_document(xml.encode()).categories == {"surprise": 1.0}
    with pytest.raises(EmotionError, match="must be JSON or EmotionML"):
        parse_emotion_document(42)


# --------------------------------------------------------------------------- fuzz
CATEGORY_SETS = {
    f"{VOC}big6": BIG6_NAMES,
    f"{VOC}occ-categories": OCC_NAMES,
    f"{VOC}everyday-categories": EVERYDAY_NAMES,
}
DIMENSION_SETS = {
    f"{VOC}pad-dimensions": ("pleasure", "arousal", "dominance"),
    f"{VOC}fsre-dimensions": ("valence", "potency", "arousal", "unpredictability"),
    f"{VOC}intensity-dimension": ("intensity",),
    POSECAST_VOCABULARY: ("activation", "evaluation"),
}
BAD_VALUES = ["1.5", "-0.1", "abc", "nan", ""]


@st.composite
def emotion_docs(draw: st.DrawFn) -> str:
    """Mostly valid EmotionML, with a few corruptions (wrong names, values, sets, elements)."""

    def maybe(valid: Any, bad: list[Any]) -> Any:
        return draw(st.sampled_from(bad)) if draw(st.integers(0, 24)) == 0 else valid

    emotions = []
    for _ in range(draw(st.integers(1, 3))):
        cat = draw(st.none() | st.sampled_from(sorted(CATEGORY_SETS)))
        dim = draw(st.none() | st.sampled_from(sorted(DIMENSION_SETS)))
        kids = []
        if cat:
            for name in draw(
                st.lists(st.sampled_from(CATEGORY_SETS[cat]), min_size=1, max_size=3, unique=True)
            ):
                value = draw(st.none() | st.floats(0, 1).map(repr))
                name = maybe(name, ["glee", "", "Anger"])
                v = "" if value is None else f" value={quoteattr(maybe(value, BAD_VALUES))}"
                kids.append(f"<category name={quoteattr(name)}{v}/>")
        if dim:
            for name in draw(
                st.lists(st.sampled_from(DIMENSION_SETS[dim]), min_size=1, max_size=4, unique=True)
            ):
                value = maybe(repr(draw(st.floats(0, 1))), BAD_VALUES)
                kids.append(
                    f"<dimension name={quoteattr(maybe(name, ['x']))} value={quoteattr(value)}/>"
                )
        kids.append(maybe("", ["<zzz/>", "<info/>", "<trace/>"]))
        sets = (("category-set", cat), ("dimension-set", dim))
        attrs = "".join(f" {k}={quoteattr(maybe(v, ['#local', '']))}" for k, v in sets if v)
        emotions.append(f"<emotion{attrs}>{''.join(kids)}</emotion>")
    root = draw(st.sampled_from(["emotionml", "emotion"]))
    if root == "emotion":
        return emotions[0].replace("<emotion", f'<emotion xmlns="{EMOTIONML_NS}"', 1)
    return f'<emotionml xmlns="{EMOTIONML_NS}" version="1.0">{"".join(emotions)}</emotionml>'


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(emotion_docs())
def test_fuzz_structured_emotionml(text: str) -> None:
    try:
        found = parse_emotionml_all(text)
    except EmotionError:
        return
    for r in found:
        assert math.hypot(r.evaluation, r.activation) <= 1.0 + 1e-12
        assert all(0.0 <= v <= 1.0 for v in r.categories.values())


VALID = doc(
    f'<emotion {BIG6} dimension-set="{VOC}intensity-dimension"><category name="anger" '
    'value="0.4"/><dimension name="intensity" value="0.9"/></emotion>'
).encode()


@settings(max_examples=300, deadline=None)
@given(
    st.binary(max_size=300)
    | st.lists(
        st.tuples(st.integers(0, len(VALID)), st.binary(max_size=4), st.integers(0, 3)),
        max_size=6,
    )
)
def test_fuzz_raw_bytes_and_mutations(data: Any) -> None:
    if isinstance(data, list):  # mutate a valid document: replace / insert / delete bytes
        buf = bytearray(VALID)
        for pos, ins, drop in data:
            buf[pos : pos + drop] = ins
        data = bytes(buf)
    try:
        parse_emotionml_all(data)
    except EmotionError:
        pass


json_values = st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=True) | st.integers() | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=8), inner, max_size=3)
    ),
    max_leaves=10,
)


@settings(max_examples=300, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(["evaluation", "activation", "emotions", "other"]),
        json_values
        | st.floats(-1.5, 1.5)
        | st.dictionaries(
            st.sampled_from([*sorted(EMOTION_ANGLES)[:8], "glee"]), st.floats(-0.5, 1.5)
        ),
        max_size=3,
    )
)
def test_fuzz_json(obj: dict[str, Any]) -> None:
    try:
        r = parse_emotion_json(obj)
    except EmotionError:
        return
    assert math.hypot(*r.point) <= 1.0 + 1e-12
    json.dumps(r.categories)

"""BML 1.0 in (XML and JSON) and feedback out: golden parses, every error class, safety, fuzz."""

from __future__ import annotations

import json
import math
import re
from typing import Any
from xml.sax.saxutils import quoteattr

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from posecast.formats.bml import (
    BML_NS,
    POSECAST_NS,
    BlockProgress,
    BMLBlock,
    BMLError,
    Composition,
    ConstraintKind,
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
    PredictionFeedback,
    SpeechBehavior,
    SpeechMark,
    Stance,
    SyncPointProgress,
    SyncRef,
    WaitBehavior,
    WarningFeedback,
    WarningType,
    block_to_json,
    feedback_to_json,
    feedback_to_xml,
    normalize_sync_name,
    parse_bml,
    parse_bml_json,
    parse_bml_xml,
    parse_sync_ref,
)
from posecast.formats.xmlsafe import parse_xml

SEVEN = ("start", "ready", "strokeStart", "stroke", "strokeEnd", "relax", "end")

NS = f'xmlns="{BML_NS}"'


def bml(body: str, **attrs: str) -> str:
    attrs.setdefault("id", "bml1")
    a = "".join(f" {k}={quoteattr(v)}" for k, v in attrs.items())
    return f"<bml {NS}{a}>{body}</bml>"


def warning_types(block: BMLBlock) -> list[tuple[str, str]]:
    return [(w.type, w.id) for w in block.warnings]


# --------------------------------------------------------------------------- sync refs
@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("g1:stroke", SyncRef("g1", "stroke")),
        ("g1:stroke+0.2", SyncRef("g1", "stroke", 0.2)),
        ("g1:stroke - 0.5", SyncRef("g1", "stroke", -0.5)),
        ("g1:stroke_start", SyncRef("g1", "strokeStart")),
        ("g1:stroke-start+1", SyncRef("g1", "strokeStart", 1.0)),
        ("g1:STROKE_END", SyncRef("g1", "strokeEnd")),
        ("bml0:g1:relax", SyncRef("g1", "relax", 0.0, "bml0")),
        ("bml1:g1:relax", SyncRef("g1", "relax")),  # this block: the prefix is dropped
        ("h1:stroke:2", SyncRef("h1", "stroke", 0.0, None, 2)),
        ("bml0:h1:stroke:3-0.1", SyncRef("h1", "stroke", -0.1, "bml0", 3)),
        ("s1:w1", SyncRef("s1", "w1")),
        ("my-beh.1:end", SyncRef("my-beh.1", "end")),
        ("1.5", SyncRef(None, None, 1.5)),
        ("+2", SyncRef(None, None, 2.0)),
        (" 0 ", SyncRef(None, None, 0.0)),
        ("1e-3", SyncRef(None, None, 0.001)),
    ],
)
def test_parse_sync_ref(text: str, expected: SyncRef) -> None:
    assert parse_sync_ref(text, block_id="bml1") == expected


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("g1", "bad sync reference 'g1'"),
        ("g1:", "bad sync reference"),
        ("g1:stroke+", "bad sync reference"),
        ("g1:stroke+abc", "bad sync reference"),
        ("g1 stroke", "bad sync reference"),
        ("a:b:c:d:e", "bad sync reference"),
        ("-0.5", "is negative"),
        ("1e9", "over the limit"),
        ("g1:stroke+1e9", "offset over"),
        ("9g:stroke", "behaviour id '9g' is not a valid id"),
        ("a:b:c:x", "repetition 'x' must be an integer"),
        ("h1:stroke:0", "repetition '0' must be an integer >= 1"),
        ("nod1:relax:2", "relax:2 is not a sync point"),
        ("bml0:s1:w1:3", "w1:3 is not a sync point"),
        ("nan", "bad sync reference"),
        ("", "bad sync reference"),
    ],
)
def test_parse_sync_ref_errors(text: str, message: str) -> None:
    with pytest.raises(BMLError, match=message) as info:
        parse_sync_ref(text)
    assert info.value.type == "PARSING_FAILURE"


ident = st.from_regex(r"\A[A-Za-z_][A-Za-z0-9_]{0,6}\Z")


@given(
    st.one_of(
        st.builds(
            SyncRef,
            ident,
            st.sampled_from(["start", "ready", "strokeStart", "stroke", "relax", "end", "w1"]),
            st.floats(-100, 100).map(lambda x: round(x, 3)),
            st.none() | ident.filter(lambda s: s != "bml1"),
            st.integers(1, 5),
        ),
        st.builds(SyncRef, st.none(), st.none(), st.floats(0, 1000)),
    )
)
def test_sync_ref_text_round_trip(ref: SyncRef) -> None:
    if ref.repetition > 1 and ref.sync != "stroke":  # only a stroke is repeated
        ref = SyncRef(ref.behavior_id, "stroke", ref.offset, ref.block_id, ref.repetition)
    assert parse_sync_ref(str(ref), block_id="bml1") == ref


def test_normalize_sync_name() -> None:
    for spelling in ("strokeStart", "stroke_start", "stroke-start", "STROKESTART"):
        assert normalize_sync_name(spelling) == "strokeStart"
    assert normalize_sync_name("attack_peak") == "attackPeak"
    assert normalize_sync_name("w1") == "w1"


# --------------------------------------------------------------------------- golden XML
SMARTBODY = """<?xml version="1.0" encoding="UTF-8"?>
<bml xmlns="http://www.bml-initiative.org/bml/bml-1.0" xmlns:sbm="http://ict.usc.edu"
     id="sb1" characterId="brad">
  <gesture id="g1" lexeme="BEAT" mode="RIGHT_HAND" start="0.5" stroke_start="1.0"
           stroke="g1:stroke_start+0.3" stroke-end="g1:stroke+0.2" sbm:style="mid"/>
  <head id="h1" lexeme="NOD" repetition="2" amount="0.3" stroke_start="g1:stroke_start"/>
  <gaze id="gz1" target="camera" influence="neck" sbm:joint-speed="300" start="0"/>
  <sbm:event id="ev1" message="vrAgentBML brad done"/>
  <locomotion id="f1" target="door" start="g1:stroke"/>
</bml>"""


def test_smartbody_style_block() -> None:
    b = parse_bml_xml(SMARTBODY)
    assert (b.id, b.character_ids, b.composition) == ("sb1", ["brad"], Composition.MERGE)
    g, h, gz = b.behaviors
    assert g == GestureBehavior(
        id="g1",
        lexeme="BEAT",
        mode=HandMode.RIGHT_HAND,
        attrs={"{http://ict.usc.edu}style": "mid"},
        sync={
            "start": SyncRef(None, None, 0.5),
            "strokeStart": SyncRef(None, None, 1.0),
            "stroke": SyncRef("g1", "strokeStart", 0.3),
            "strokeEnd": SyncRef("g1", "stroke", 0.2),
        },
    )
    assert h == HeadBehavior(
        id="h1",
        lexeme="NOD",
        repetition=2,
        amount=0.3,
        sync={"strokeStart": SyncRef("g1", "strokeStart")},
    )
    assert isinstance(gz, GazeBehavior) and gz.influence is GazeInfluence.NECK
    assert gz.type == "gaze" and gz.target == "camera"
    assert warning_types(b) == [
        ("CUSTOM_ATTRIBUTE_NOT_SUPPORTED", "sb1:g1"),
        ("CUSTOM_ATTRIBUTE_NOT_SUPPORTED", "sb1:gz1"),
        ("CUSTOM_BEHAVIOUR_NOT_SUPPORTED", "sb1:ev1"),
        ("BEHAVIOR_TYPE_NOT_SUPPORTED", "sb1:f1"),
    ]
    assert "locomotion" in b.warnings[3].message


SPEECH = f"""<bml {NS} id="bml2" characterId="alice">
  <speech id="s1" start="0.2">
    <text>Nice to   <sync id="w1"/> meet <sync id="w2" time="0.9"/>you,
       <mark name="w3"/>Bob.</text>
    <description priority="1" type="application/ssml+xml"><speak>ignored</speak></description>
  </speech>
  <gesture id="g1" lexeme="OPEN_PALMS" mode="BOTH_HANDS" stroke="s1:w2"/>
  <head id="h1" lexeme="NOD" stroke="s1:w3-0.1"/>
</bml>"""


def test_speech_marks_and_a_gesture_on_a_word() -> None:
    b = parse_bml_xml(SPEECH)
    s = b.behavior("s1")
    assert isinstance(s, SpeechBehavior)
    assert s.text == "Nice to meet you, Bob."
    assert s.text_length == len("Nice to meet you, Bob.")
    assert s.marks == (SpeechMark("w1", 8), SpeechMark("w2", 13, 0.9), SpeechMark("w3", 18))
    assert s.text[s.marks[0].offset :].startswith("meet")
    assert s.text[s.marks[1].offset :].startswith("you")
    assert s.text[s.marks[2].offset :].startswith("Bob")
    assert s.sync_points == ("start", "w1", "w2", "w3", "end")
    assert s.sync == {"start": SyncRef(None, None, 0.2)}
    assert b.behavior("g1").sync == {"stroke": SyncRef("s1", "w2")}
    assert b.behavior("h1").sync == {"stroke": SyncRef("s1", "w3", -0.1)}
    assert b.warnings == []


def test_marks_at_text_edges() -> None:
    b = parse_bml_xml(
        bml('<speech id="s"><text><sync id="a"/> Hello <sync id="b"/></text></speech>')
    )
    s = b.behavior("s")
    assert isinstance(s, SpeechBehavior)
    assert (s.text, [m.offset for m in s.marks]) == ("Hello", [0, 5])


CONSTRAINTS = f"""<bml {NS} id="bml3">
  <gesture id="g1" lexeme="BEAT"/>
  <gesture id="g2" lexeme="BEAT" mode="LEFT_HAND"/>
  <head id="h1" lexeme="SHAKE" repetition="3"/>
  <constraint id="c1">
    <synchronize ref="g1:stroke"><sync ref="g2:stroke"/><sync ref="h1:stroke:2"/></synchronize>
  </constraint>
  <required>
    <pointing id="p1" target="door" mode="RIGHT_HAND"/>
    <constraint id="c2">
      <before ref="p1:start"><sync ref="g1:end+0.5"/></before>
      <after ref="g2:end"><sync ref="p1:stroke"/><sync ref="bml0:g9:end"/></after>
    </constraint>
  </required>
</bml>"""


def test_constraints_and_required() -> None:
    b = parse_bml_xml(CONSTRAINTS)
    assert [c.kind for c in b.constraints] == [
        ConstraintKind.SYNCHRONIZE,
        ConstraintKind.BEFORE,
        ConstraintKind.AFTER,
    ]
    sync, before, after = b.constraints
    assert sync.id == "c1" and not sync.required
    assert sync.ref == SyncRef("g1", "stroke")
    assert sync.targets == (SyncRef("g2", "stroke"), SyncRef("h1", "stroke", 0.0, None, 2))
    assert before.required and before.id == "c2"
    assert before.ref == SyncRef("p1", "start") and before.targets == (SyncRef("g1", "end", 0.5),)
    assert after.targets[1] == SyncRef("g9", "end", 0.0, "bml0")  # another block: kept as is
    p = b.behavior("p1")
    assert p == PointingBehavior(id="p1", target="door", mode=HandMode.RIGHT_HAND, required=True)
    assert [x.required for x in b.behaviors] == [False, False, False, True]


@pytest.mark.parametrize(
    ("given_", "expected"),
    [
        (None, Composition.MERGE),
        ("MERGE", Composition.MERGE),
        ("APPEND", Composition.APPEND),
        ("replace", Composition.REPLACE),
        (" Append ", Composition.APPEND),
    ],
)
def test_compositions(given_: str | None, expected: Composition) -> None:
    extra = {} if given_ is None else {"composition": given_}
    assert parse_bml_xml(bml('<gesture id="g" lexeme="BEAT"/>', **extra)).composition is expected
    obj: dict[str, Any] = {"id": "b", "behaviors": []} | extra
    assert parse_bml_json(obj).composition is expected


def test_multi_character_block() -> None:
    doc = (
        f'<bml {NS} xmlns:posecast="{POSECAST_NS}" id="duo" characterId="alice, bob"'
        ' posecast:characterIds="carol alice" posecast:group="front">'
        '<gesture id="bow" lexeme="BOW"/></bml>'
    )
    b = parse_bml_xml(doc)
    assert b.character_ids == ["alice", "bob", "carol"]
    assert b.attrs == {"posecast:group": "front"}
    assert b.warnings == []
    j = parse_bml_json(
        {
            "id": "duo",
            "characterId": "alice",
            "characterIds": ["bob", "carol"],
            "behaviors": [{"type": "gesture", "id": "bow", "lexeme": "BOW"}],
        }
    )
    assert j.character_ids == ["alice", "bob", "carol"]
    assert parse_bml_xml(bml("")).character_ids == []


def test_every_supported_behaviour() -> None:
    body = """
      <headDirectionShift id="hd" target="bob" start="0"/>
      <gazeShift id="gs" target="bob" offsetAngle="-15" offsetDirection="upleft" end="hd:end"/>
      <posture id="po"><stance type="standing"/><pose part="ARMS" lexeme="ARMS_CROSSED"/>
        <pose lexeme="SAD"/></posture>
      <postureShift id="ps" start="po:relax"><pose part="LEGS" lexeme="LEGS_APART"/></postureShift>
      <wait id="wt" max-wait="2.5"/>
      <wait id="wt2"/>
    """
    b = parse_bml_xml(bml(body))
    hd, gs, po, ps, wt, wt2 = b.behaviors
    assert hd == HeadDirectionShiftBehavior(
        id="hd", target="bob", sync={"start": SyncRef(None, None, 0.0)}
    )
    assert gs == GazeBehavior(
        type="gazeShift",
        id="gs",
        target="bob",
        offset_angle=-15.0,
        offset_direction=OffsetDirection.UPLEFT,
        sync={"end": SyncRef("hd", "end")},
    )
    assert po == PostureBehavior(
        id="po",
        stance=Stance.STANDING,
        poses=(PosePart("ARMS", "ARMS_CROSSED"), PosePart(None, "SAD")),
    )
    assert ps.type == "postureShift" and ps.sync_points == ("start", "end")
    assert isinstance(ps, PostureBehavior) and ps.stance is None
    assert wt == WaitBehavior(id="wt", max_wait=2.5) and wt2 == WaitBehavior(id="wt2")
    assert po.sync_points == ("start", "ready", "relax", "end")


def test_no_namespace_document_reads_the_same() -> None:
    with_ns = parse_bml_xml(SPEECH)
    without = parse_bml_xml(SPEECH.replace(NS, ""))
    assert without == with_ns


def test_references_to_dropped_behaviours() -> None:
    body = """<locomotion id="f1" target="window"/>
      <locomotion id="l1" target="door"/>
      <gesture id="g1" lexeme="BEAT" stroke="f1:attackPeak" end="3"/>
      <constraint id="c1"><synchronize><sync ref="f1:end"/><sync ref="g1:end"/></synchronize>
      </constraint>
      <constraint id="c2"><synchronize><sync ref="f1:end"/><sync ref="g1:end"/>
        <sync ref="l1:start"/><sync ref="g1:start"/></synchronize></constraint>"""
    b = parse_bml_xml(bml(body))
    assert b.behavior("g1").sync == {"end": SyncRef(None, None, 3.0)}
    assert [c.targets for c in b.constraints] == [(SyncRef("g1", "end"), SyncRef("g1", "start"))]
    assert warning_types(b) == [
        ("BEHAVIOR_TYPE_NOT_SUPPORTED", "bml1:f1"),
        ("BEHAVIOR_TYPE_NOT_SUPPORTED", "bml1:l1"),
        ("IMPOSSIBLE_TO_SCHEDULE", "bml1:g1"),
        ("IMPOSSIBLE_TO_SCHEDULE", "bml1:c1"),
        ("IMPOSSIBLE_TO_SCHEDULE", "bml1:c1"),
        ("IMPOSSIBLE_TO_SCHEDULE", "bml1:c2"),
        ("IMPOSSIBLE_TO_SCHEDULE", "bml1:c2"),
    ]


def test_required_unsupported_fails_the_block() -> None:
    with pytest.raises(BMLError, match="required behaviour type is not supported") as info:
        parse_bml_xml(bml('<required><locomotion id="f1" target="door"/></required>'))
    assert info.value.type == "BEHAVIOR_TYPE_NOT_SUPPORTED" and info.value.block_id == "bml1"
    with pytest.raises(BMLError, match="dropped") as info:
        parse_bml_xml(
            bml(
                '<locomotion id="f1" target="door"/><required><gesture id="g" lexeme="B" '
                'start="f1:end"/></required>'
            )
        )
    assert info.value.type == "IMPOSSIBLE_TO_SCHEDULE"
    with pytest.raises(BMLError) as info:
        parse_bml_json({"id": "b", "behaviors": [{"type": "x:y", "id": "c", "required": True}]})
    assert info.value.type == "CUSTOM_BEHAVIOUR_NOT_SUPPORTED"


def test_unknown_elements_inside_behaviours_are_warned() -> None:
    b = parse_bml_xml(bml('<gesture id="g" lexeme="B"><foo/></gesture>'))
    assert warning_types(b) == [("BEHAVIOR_TYPE_NOT_SUPPORTED", "bml1:g")]
    b = parse_bml_xml(bml('<gesture id="g" lexeme="B" amount="2"/>', foo="1"))
    assert warning_types(b) == [
        ("CUSTOM_ATTRIBUTE_NOT_SUPPORTED", "bml1"),
        ("CUSTOM_ATTRIBUTE_NOT_SUPPORTED", "bml1:g"),
    ]
    assert b.behavior("g").attrs == {"amount": "2"}


# --------------------------------------------------------------------------- JSON
def test_json_form_equals_xml_form() -> None:
    obj = {
        "id": "bml2",
        "characterId": "alice",
        "behaviours": [
            {
                "type": "speech",
                "id": "s1",
                "start": 0.2,
                "text": 'Nice to <sync id="w1"/>meet <sync id="w2" time="0.9"/>you, '
                "<mark name='w3'/>Bob.",
            },
            {
                "type": "gesture",
                "id": "g1",
                "lexeme": "OPEN_PALMS",
                "mode": "BOTH_HANDS",
                "stroke": "s1:w2",
            },
            {"type": "head", "id": "h1", "lexeme": "NOD", "stroke": "s1:w3-0.1"},
        ],
    }
    assert parse_bml_json(obj) == parse_bml_xml(SPEECH)
    assert parse_bml_json(json.dumps(obj)) == parse_bml_xml(SPEECH)
    assert parse_bml(json.dumps(obj).encode()) == parse_bml(SPEECH) == parse_bml(obj)


@pytest.mark.parametrize("doc", [SMARTBODY, SPEECH, CONSTRAINTS])
def test_block_to_json_round_trip(doc: str) -> None:
    b = parse_bml_xml(doc)
    j = block_to_json(b)
    back = parse_bml_json(json.loads(json.dumps(j)))
    assert (back.id, back.character_ids, back.composition) == (b.id, b.character_ids, b.composition)
    assert back.behaviors == b.behaviors
    assert back.constraints == b.constraints


def test_json_text_as_a_list_and_posture() -> None:
    b = parse_bml_json(
        {
            "id": "b",
            "behaviors": [
                {
                    "type": "speech",
                    "id": "s",
                    "text": ["Hi ", {"sync": "m", "time": 0.3}, " there"],
                },
                {
                    "type": "posture",
                    "id": "p",
                    "stance": "SITTING",
                    "poses": [{"lexeme": "ARMS_AKIMBO", "part": "ARMS"}],
                },
                {
                    "type": "gesture",
                    "id": "g",
                    "lexeme": "BEAT",
                    "posecast:scale": 1.5,
                    "custom:thing": "x",
                },
            ],
        }
    )
    s, p, g = b.behaviors
    assert isinstance(s, SpeechBehavior) and s.text == "Hi there"
    assert s.marks == (SpeechMark("m", 3, 0.3),)
    assert p == PostureBehavior(
        id="p", stance=Stance.SITTING, poses=(PosePart("ARMS", "ARMS_AKIMBO"),)
    )
    assert g.attrs == {"posecast:scale": "1.5", "custom:thing": "x"}
    assert warning_types(b) == [("CUSTOM_ATTRIBUTE_NOT_SUPPORTED", "b:g")]


def test_json_constraint_entries_sharing_an_id() -> None:
    b = parse_bml_json(
        {
            "id": "b",
            "behaviors": [
                {"type": "gesture", "id": "g", "lexeme": "BEAT"},
                {"type": "head", "id": "h", "lexeme": "NOD"},
            ],
            "constraints": [
                {"id": "c", "type": "synchronize", "syncs": ["g:stroke", "h:stroke"]},
                {
                    "id": "c",
                    "type": "after",
                    "ref": "g:end",
                    "syncs": ["h:start"],
                    "required": True,
                },
            ],
        }
    )
    assert [(c.id, c.kind, c.required) for c in b.constraints] == [
        ("c", ConstraintKind.SYNCHRONIZE, False),
        ("c", ConstraintKind.AFTER, True),
    ]


# --------------------------------------------------------------------------- errors
G = '<gesture id="g1" lexeme="BEAT"/>'


@pytest.mark.parametrize(
    ("doc", "message", "element", "attribute"),
    [
        ("not xml at all", "BML refused: not well-formed", None, None),
        ("<bml", "not well-formed", None, None),
        (f"<speech {NS}/>", "root element must be <bml>", "<speech>", None),
        (
            '<bml xmlns="http://example.org/other" id="b"/>',
            "root element must be <bml>",
            "<bml>",
            None,
        ),
        (f"<bml {NS}/>", "needs an id", "<bml>", "id"),
        (bml("", id="bad id"), "block id 'bad id' is not a valid id", "<bml>", "id"),
        (
            bml('<gesture id="g1"/>'),
            "missing required attribute 'lexeme'",
            "<gesture id='g1'>",
            "lexeme",
        ),
        (bml('<gesture lexeme="BEAT"/>'), "missing required attribute 'id'", "<gesture>", "id"),
        (bml('<gesture id="g1" lexeme=" "/>'), "attribute 'lexeme' is empty", None, "lexeme"),
        (
            bml('<gesture id="g1" lexeme="BEAT" mode="THIRD_HAND"/>'),
            "'mode' is 'THIRD_HAND', not one of LEFT_HAND, RIGHT_HAND, BOTH_HANDS",
            None,
            "mode",
        ),
        (bml('<pointing id="p"/>'), "missing required attribute 'target'", None, "target"),
        (
            bml('<gaze id="z" target="a" influence="KNEES"/>'),
            "'influence' is 'KNEES'",
            None,
            "influence",
        ),
        (
            bml('<gaze id="z" target="a" offsetAngle="400"/>'),
            r"in \[-360, 360\]",
            None,
            "offsetAngle",
        ),
        (
            bml('<head id="h" lexeme="NOD" amount="1.5"/>'),
            r"'amount' must be a number in \[0, 1\]",
            None,
            "amount",
        ),
        (
            bml('<head id="h" lexeme="NOD" repetition="two"/>'),
            "'repetition' must be an integer",
            None,
            "repetition",
        ),
        (bml('<wait id="w" max-wait="-1"/>'), "'max-wait' must be a number", None, "max-wait"),
        (bml('<wait id="w" max-wait="1" maxWait="2"/>'), "max-wait given twice", None, None),
        (
            bml(f'{G}<head id="h" lexeme="NOD" start="g1:"/>'),
            "attribute 'start': bad sync reference",
            "<head id='h'>",
            "start",
        ),
        (bml(f'{G}<head id="h" lexeme="NOD" start="-2"/>'), "is negative", None, "start"),
        (
            bml('<gesture id="g1" lexeme="BEAT" stroke="g9:stroke"/>'),
            "refers to unknown behaviour 'g9' in block 'bml1'",
            "<gesture id='g1'>",
            None,
        ),
        (
            bml('<gesture id="g1" lexeme="BEAT" stroke="bml1:g9:stroke"/>'),
            "unknown behaviour 'g9'",
            None,
            None,
        ),
        (
            bml(f'{G}<speech id="speech1" start="nod1:relax:2"><text>a</text></speech>'),
            "relax:2 is not a sync point",
            "<speech id='speech1'>",
            "start",
        ),
        (bml(G + G), "duplicate id 'g1'", None, "id"),
        (
            bml(
                G + '<constraint id="g1"><synchronize><sync ref="g1:start"/><sync ref="g1:end"/>'
                "</synchronize></constraint>"
            ),
            "duplicate id 'g1'",
            None,
            "id",
        ),
        (bml('<gesture id="g-1" lexeme="B"/>'), "id 'g-1' is not valid", None, "id"),
        (
            bml('<gesture id="g1" lexeme="B" strokeStart="1" stroke_start="2"/>'),
            "sync point 'strokeStart' given twice",
            None,
            "stroke_start",
        ),
        (
            bml(G, composition="APPEND_AFTER"),
            "composition 'APPEND_AFTER' is not MERGE, APPEND or REPLACE",
            "<bml>",
            "composition",
        ),
        (bml('<posture id="p"/>'), "needs a <stance type> or a <pose lexeme>", None, None),
        (
            bml('<posture id="p"><stance type="STANDING"/><stance type="SITTING"/></posture>'),
            "takes one <stance>",
            None,
            None,
        ),
        (
            bml('<posture id="p"><stance type="FLYING"/></posture>'),
            "'stance' is 'FLYING'",
            None,
            "stance",
        ),
        (bml('<posture id="p"><stance/></posture>'), "<stance> needs a type", None, None),
        (bml('<posture id="p"><pose part="ARMS"/></posture>'), "<pose> needs a lexeme", None, None),
        (bml('<speech id="s"/>'), "needs exactly one <text>", None, None),
        (
            bml('<speech id="s"><text>a</text><text>b</text></speech>'),
            "exactly one <text>",
            None,
            None,
        ),
        (
            bml('<speech id="s"><text>a <b>bold</b></text></speech>'),
            "unexpected element <b> in <text>",
            None,
            None,
        ),
        (bml('<speech id="s"><text>a <sync/></text></speech>'), "needs an id", None, None),
        (
            bml('<speech id="s"><text><sync id="w"/><sync id="w"/></text></speech>'),
            "'w' is a duplicate",
            None,
            None,
        ),
        (
            bml('<speech id="s"><text><sync id="end"/></text></speech>'),
            "reserved sync-point name",
            None,
            None,
        ),
        (
            bml('<speech id="s"><text><sync id="w" time="x"/></text></speech>'),
            "time of mark 'w'",
            None,
            None,
        ),
        (
            bml(
                '<speech id="s"><text><sync id="a" time="2"/>'
                '<sync id="b" time="1"/></text></speech>'
            ),
            "before an earlier mark",
            None,
            None,
        ),
        (
            bml(
                G
                + '<constraint id="c"><synchronize><sync ref="g1:end"/></synchronize></constraint>'
            ),
            "needs at least two sync points",
            None,
            None,
        ),
        (
            bml(G + '<constraint id="c"><before><sync ref="g1:end"/></before></constraint>'),
            "<before> needs a ref",
            None,
            "ref",
        ),
        (
            bml(G + '<constraint id="c"><after ref="g1:end"/></constraint>'),
            "needs at least one <sync ref>",
            None,
            None,
        ),
        (
            bml(G + '<constraint id="c"><sometimes/></constraint>'),
            "unexpected element <sometimes>",
            None,
            None,
        ),
        (
            bml(G + '<constraint id="c"></constraint>'),
            "needs a synchronize, before or after",
            None,
            None,
        ),
        (
            bml(G + '<constraint id="c"><before ref="g1:end"><gesture/></before></constraint>'),
            "may only hold <sync ref>",
            None,
            None,
        ),
        (
            bml(G + '<constraint id="c"><before ref="g1:end"><sync/></before></constraint>'),
            "needs a ref attribute",
            None,
            "ref",
        ),
        (
            bml(G + '<constraint><before ref="g1:end"><sync ref="g1::"/></before></constraint>'),
            "bad sync reference",
            None,
            "ref",
        ),
        (bml("<required><required/></required>"), "cannot be nested", None, None),
        (bml(G, characterId="x" * 200), "character id", "<bml>", "characterId"),
    ],
)
def test_bml_errors(doc: str, message: str, element: str | None, attribute: str | None) -> None:
    with pytest.raises(BMLError, match=message) as info:
        parse_bml_xml(doc)
    err = info.value
    assert err.type == "PARSING_FAILURE"
    if element is not None:
        assert err.element == element
    if attribute is not None:
        assert err.attribute == attribute
    fb = err.to_feedback("alice")
    assert fb.type == "PARSING_FAILURE" and fb.description == str(err)


@pytest.mark.parametrize(
    ("body", "dropped", "message"),
    [
        (f'{G}<head id="h" lexeme="NOD" start="g1:attackPeak"/>', "h",
         "attribute 'start' of <head id='h'>: 'g1:attackPeak': 'g1' has no sync point "
         "'attackPeak'"),
        ('<speech id="s"><text>a <sync id="w1"/></text></speech>'
         '<gesture id="g1" lexeme="BEAT" start="s:w2"/>', "g1", "'s' has no sync point 'w2'"),
        ('<speech id="speech1"><text>a</text></speech>'
         '<gesture id="g1" lexeme="BEAT" start="speech1:unknown"/>', "g1",
         "'speech1' has no sync point 'unknown'"),
        ('<head id="h" lexeme="NOD" repetition="2"/><gesture id="g" lexeme="B" '
         'start="h:stroke:3"/>', "g", "asks for repetition 3 but 'h' has 2"),
    ],
)  # fmt: skip
def test_a_reference_to_a_missing_sync_point_drops_its_behaviour(
    body: str, dropped: str, message: str
) -> None:
    """BML 1.0: the behaviour is dropped with a warning naming it (and the attribute), the
    rest of the block is kept; references to the dropped behaviour are ignored; inside
    <required> the block is refused."""
    block = parse_bml_xml(bml(body + '<gesture id="other" lexeme="BEAT" start="1"/>'))
    assert dropped not in block.behavior_ids and "other" in block.behavior_ids
    w = [x for x in block.warnings if x.id == f"bml1:{dropped}"]
    assert len(w) == 1 and w[0].type == "IMPOSSIBLE_TO_SCHEDULE"
    assert message in w[0].message and w[0].message.endswith("; dropped")
    later = parse_bml_xml(bml(body + f'<gesture id="k" lexeme="BEAT" stroke="{dropped}:end"/>'))
    assert later.behavior("k").sync == {}  # the reference to the dropped one is ignored
    assert ("IMPOSSIBLE_TO_SCHEDULE", "bml1:k") in warning_types(later)
    with pytest.raises(BMLError, match="a required behaviour") as info:
        parse_bml_xml(bml(f"<required>{body}</required>"))
    assert info.value.type == "IMPOSSIBLE_TO_SCHEDULE"
    assert info.value.element is not None and f"id='{dropped}'" in info.value.element
    assert info.value.attribute == "start"
    c = parse_bml_xml(bml(G + '<constraint id="c1"><synchronize><sync ref="g1:stroke"/>'
                          '<sync ref="g1:attackPeak"/><sync ref="g1:end"/></synchronize>'
                          '</constraint>'))  # fmt: skip
    assert [str(t) for t in c.constraints[0].targets] == ["g1:stroke", "g1:end"]
    assert ("IMPOSSIBLE_TO_SCHEDULE", "bml1:c1") in warning_types(c)


def test_limits() -> None:
    many = "".join(f'<gesture id="g{i}" lexeme="BEAT"/>' for i in range(20))
    assert len(parse_bml_xml(bml(many), max_behaviors=20).behaviors) == 20
    with pytest.raises(BMLError, match="more than 19 behaviours"):
        parse_bml_xml(bml(many), max_behaviors=19)
    with pytest.raises(BMLError, match="more than 3 behaviours"):  # dropped ones count too
        parse_bml_xml(bml("<locomotion/>" * 4), max_behaviors=3)
    cons = "".join(
        f'<constraint id="c{i}"><synchronize><sync ref="g0:end"/><sync ref="g1:end"/>'
        "</synchronize></constraint>"
        for i in range(3)
    )
    with pytest.raises(BMLError, match="more than 2 constraints"):
        parse_bml_xml(bml(many + cons), max_constraints=2)
    with pytest.raises(BMLError, match="over the limit of 100"):
        parse_bml_xml(bml(many), max_bytes=100)
    with pytest.raises(BMLError, match="over the limit of 100"):
        parse_bml_json(
            json.dumps({"id": "b", "behaviors": [{"type": "gesture"}] * 10}), max_bytes=100
        )
    with pytest.raises(BMLError, match="nested deeper"):
        parse_bml_xml(bml("<a>" * 40 + "</a>" * 40))


@pytest.mark.parametrize(
    ("obj", "message"),
    [
        ([], "must be an object"),
        ("{oops", "not valid JSON"),
        ({"behaviors": []}, "needs an id"),
        ({"id": 5}, "block 'id' must be a string"),
        ({"id": "b", "behaviors": {}}, "'behaviors' must be a list"),
        ({"id": "b", "behaviors": [], "behaviours": []}, "not both"),
        ({"id": "b", "behaviors": [3]}, r"behaviors\[0\] must be an object"),
        ({"id": "b", "behaviors": [{"id": "g"}]}, "needs a 'type' string"),
        ({"id": "b", "behaviors": [{"type": "gesture", "id": 1}]}, "'id' must be a string"),
        (
            {"id": "b", "behaviors": [{"type": "gesture", "id": "g", "required": "yes"}]},
            "'required' must be true or false",
        ),
        (
            {"id": "b", "behaviors": [{"type": "gesture", "id": "g", "lexeme": True}]},
            "must be a string or a number",
        ),
        (
            {"id": "b", "behaviors": [{"type": "gesture", "id": "g", "lexeme": ["A"]}]},
            "must be a string or a number",
        ),
        (
            {
                "id": "b",
                "behaviors": [{"type": "gesture", "id": "g", "lexeme": "A", "start": math.inf}],
            },
            "must be finite",
        ),
        (
            {"id": "b", "behaviors": [{"type": "gesture", "id": "g"}]},
            "missing required key 'lexeme'",
        ),
        (
            {"id": "b", "behaviors": [{"type": "speech", "id": "s", "text": 5}]},
            "text must be a string or a list",
        ),
        (
            {"id": "b", "behaviors": [{"type": "speech", "id": "s", "text": [1]}]},
            r"text\[0\] must be a string",
        ),
        (
            {
                "id": "b",
                "behaviors": [{"type": "speech", "id": "s", "text": [{"sync": "m", "x": 1}]}],
            },
            "takes only 'sync' and 'time'",
        ),
        (
            {"id": "b", "behaviors": [{"type": "posture", "id": "p", "poses": {}}]},
            "'poses' must be a list",
        ),
        (
            {"id": "b", "behaviors": [{"type": "posture", "id": "p", "poses": [{"part": "ARMS"}]}]},
            r"poses\[0\] must be",
        ),
        ({"id": "b", "constraints": [{"type": "never"}]}, "must be synchronize, before or after"),
        (
            {"id": "b", "constraints": [{"type": "before", "when": 1}]},
            r"unknown key\(s\) \['when'\]",
        ),
        (
            {"id": "b", "constraints": [{"type": "before", "syncs": "g:end"}]},
            "'syncs' must be a list",
        ),
        ({"id": "b", "constraints": [{"type": "before", "id": 3}]}, "'id' must be a string"),
        ({"id": "b", "characterIds": "alice"}, "'characterIds' must be a list"),
        ({"id": "b", "characterIds": [1]}, "character ids must be strings"),
        ({"id": "b", "composition": "SOMETIMES"}, "is not MERGE, APPEND or REPLACE"),
        ({"id": "\ud800"}, "not valid Unicode"),
    ],
)
def test_json_errors(obj: Any, message: str) -> None:
    with pytest.raises(BMLError, match=message):
        parse_bml_json(obj)


def test_parse_bml_rejects_other_types() -> None:
    with pytest.raises(BMLError, match="must be XML or JSON"):
        parse_bml(12)


# --------------------------------------------------------------------------- XML safety
@pytest.mark.parametrize(
    "doc",
    [
        # billion laughs
        '<?xml version="1.0"?><!DOCTYPE bml [<!ENTITY a "aaaaaaaaaa">'
        '<!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;"><!ENTITY c "&b;&b;&b;&b;&b;&b;&b;&b;&b;&b;">]>'
        f'<bml {NS} id="b"><speech id="s"><text>&c;</text></speech></bml>',
        # external entity (XXE)
        '<?xml version="1.0"?><!DOCTYPE bml [<!ENTITY x SYSTEM "file:///etc/passwd">]>'
        f'<bml {NS} id="b"><speech id="s"><text>&x;</text></speech></bml>',
        # parameter entity fetching an external DTD
        '<!DOCTYPE bml [<!ENTITY % p SYSTEM "http://example.org/evil.dtd"> %p;]>'
        f'<bml {NS} id="b"/>',
        # external DTD
        f'<!DOCTYPE bml SYSTEM "http://example.org/bml.dtd"><bml {NS} id="b"/>',
        # a bare entity declaration
        f'<!ENTITY x "y"><bml {NS} id="b"/>',
    ],
)
def test_unsafe_xml_is_refused(doc: str) -> None:
    with pytest.raises(BMLError, match="refuse") as info:
        parse_bml_xml(doc)
    assert info.value.type == "PARSING_FAILURE"


def test_undeclared_entities_fail_and_predefined_ones_work() -> None:
    with pytest.raises(BMLError, match="undefined entity"):
        parse_bml_xml(bml('<speech id="s"><text>&nbsp;</text></speech>'))
    b = parse_bml_xml(bml('<speech id="s"><text>Tom &amp; Jerry &#233;&lt;3</text></speech>'))
    s = b.behavior("s")
    assert isinstance(s, SpeechBehavior) and s.text == "Tom & Jerry é<3"


def test_encodings() -> None:
    text = bml('<speech id="s"><text>Grüß Gott</text></speech>')
    for data in (
        text,
        text.encode("utf-8"),
        ('<?xml version="1.0" encoding="UTF-16"?>' + text).encode("utf-16"),
    ):
        s = parse_bml_xml(data).behavior("s")
        assert isinstance(s, SpeechBehavior) and s.text == "Grüß Gott"
    with pytest.raises(BMLError, match=r"cannot decode|not well-formed"):
        parse_bml_xml(b'<?xml version="1.0" encoding="x-nonsense"?><bml id="b"/>')


# --------------------------------------------------------------------------- fuzz
TYPES = {  # type -> required attributes with good values
    "gesture": {"lexeme": "BEAT"},
    "head": {"lexeme": "NOD"},
    "pointing": {"target": "door"},
    "gaze": {"target": "bob"},
    "gazeShift": {"target": "bob"},
    "headDirectionShift": {"target": "bob"},
    "wait": {},
    "posture": {},
    "postureShift": {},
    "speech": {},
}
SYNCS = {
    "gesture": SEVEN,
    "pointing": SEVEN,
    "head": SEVEN,
    "gaze": ("start", "ready", "relax", "end"),
    "posture": ("start", "ready", "relax", "end"),
}
BAD = {
    "id": ["", "9", "g-1", "a b"],
    "lexeme": [""],
    "target": ["  "],
    "mode": ["FOOT"],
    "repetition": ["0", "x"],
    "amount": ["2"],
    "influence": ["BELLY"],
    "offsetAngle": ["1e3"],
    "max-wait": ["-1"],
    "ref": ["g1:", "nan", "-1", "zz:start", "b0:nosuch", "", "1e9"],
}
OPTIONAL = {
    "gesture": {"mode": ["RIGHT_HAND", "left_hand", "BOTH_HANDS"], "target": ["bob"]},
    "head": {"repetition": ["1", "2", "3"], "amount": ["0", "0.5", "1"]},
    "pointing": {"mode": ["RIGHT_HAND"]},
    "gaze": {
        "influence": ["EYES", "NECK"],
        "offsetAngle": ["-20", "15.5"],
        "offsetDirection": ["UP", "downleft"],
    },
    "wait": {"max-wait": ["1", "2.5"]},
}


@st.composite
def bml_docs(draw: st.DrawFn) -> str:
    """Mostly valid BML (so the parser's success paths are explored too), each decision liable
    to be corrupted with a small probability."""
    rnd = draw(st.randoms(use_true_random=False))
    p_bad = draw(st.sampled_from([0.0, 0.02, 0.1]))

    def chance(p: float) -> bool:  # hypothesis's random() favours 0: 0 means "no"
        return rnd.random() > 1.0 - p

    def bad(key: str, good: str) -> str:
        return rnd.choice(BAD[key]) if chance(p_bad) else good

    known: list[tuple[str, tuple[str, ...]]] = []  # (id, sync points) defined so far

    def ref() -> str:
        if not known or chance(0.2):
            return bad("ref", repr(round(rnd.uniform(0, 5), 2)))
        beh, syncs = rnd.choice(known)
        sync = rnd.choice(syncs)
        sync = rnd.choice([sync, sync.replace("Start", "_start").replace("End", "-end")])
        off = rnd.choice(["", "+0.3", " - 0.25", "+1"])
        prefix = rnd.choice(["", "", "bml1:", "bml0:"])
        return bad("ref", f"{prefix}{beh}:{sync}{off}")

    parts = []
    for i in range(rnd.randint(0, 7)):
        roll = rnd.random()
        if roll > 0.9 and known:
            kind = rnd.choice(["synchronize", "before", "after"])
            r = "" if kind == "synchronize" and chance(0.5) else f" ref={quoteattr(ref())}"
            inner = "".join(f"<sync ref={quoteattr(ref())}/>" for _ in range(rnd.randint(1, 3)))
            parts.append(f'<constraint id="c{i}"><{kind}{r}>{inner}</{kind}></constraint>')
            continue
        if roll > 0.82:
            other = rnd.choice(["face", "locomotion", "banana", "x:thing"])
            xmlns = ' xmlns:x="http://example.org/x"' if other.startswith("x:") else ""
            parts.append(f'<{other}{xmlns} id="o{i}" lexeme="SMILE"/>')
            known.append((f"o{i}", ("start", "end")))  # references to it are dropped
            continue
        kind = rnd.choice(sorted(TYPES))
        ident = bad("id", f"b{i}")
        attrs = {"id": ident, **{k: bad(k, v) for k, v in TYPES[kind].items()}}
        for key, values in OPTIONAL.get(kind.replace("Shift", ""), {}).items():
            if chance(0.4):
                attrs[key] = bad(key, rnd.choice(values)) if key in BAD else rnd.choice(values)
        own = SYNCS.get(
            kind.replace("Shift", "") if kind == "gazeShift" else kind, ("start", "end")
        )
        if kind in ("gazeShift", "postureShift", "headDirectionShift"):
            own = ("start", "end")
        for name in rnd.sample(own, rnd.randint(0, min(2, len(own)))):
            attrs[name.replace("Start", "_start")] = ref()
        if chance(p_bad):
            attrs["foo"] = "bar"
        children = ""
        marks: list[str] = []
        if kind == "speech":
            words = []
            for w in range(rnd.randint(0, 5)):
                words.append(rnd.choice(["hello", "you", "&amp;", " there "]))
                if chance(0.5):
                    marks.append(f"m{w}")
                    words.append(f'<sync id="m{w}"/>')
            children = f"<text>{' '.join(words)}</text>"
        elif kind in ("posture", "postureShift"):
            children = rnd.choice(
                [
                    '<stance type="STANDING"/>',
                    '<pose part="ARMS" lexeme="X"/>',
                    '<stance type="sitting"/><pose lexeme="SAD"/>',
                ]
            )
            if chance(p_bad):
                children = rnd.choice(["", "<stance/>", "<pose/>"])
        a = "".join(f" {k}={quoteattr(v)}" for k, v in attrs.items())
        el = f"<{kind}{a}>{children}</{kind}>"
        parts.append(f"<required>{el}</required>" if chance(0.1) else el)
        known.append((ident, (*own, *marks)))
    root = {
        "id": bad("id", "bml1"),
        "composition": "X" if chance(p_bad) else rnd.choice(["MERGE", "APPEND", "replace"]),
        "characterId": rnd.choice(["alice", "alice bob", "a,b,c"]),
    }
    ns = rnd.choice([NS, ""])
    a = "".join(f" {k}={quoteattr(v)}" for k, v in root.items())
    return f"<bml {ns}{a}>{''.join(parts)}</bml>"


def _check_block(b: BMLBlock) -> None:
    ids = [x.id for x in b.behaviors]
    assert len(ids) == len(set(ids))
    by_id = {x.id: x for x in b.behaviors}
    refs = [r for x in b.behaviors for r in x.sync.values()]
    refs += [r for c in b.constraints for r in (*c.targets, *([c.ref] if c.ref else []))]
    for r in refs:
        if r.is_absolute:
            assert 0.0 <= r.offset
        elif r.block_id is None:
            assert r.behavior_id in by_id and r.sync in by_id[r.behavior_id].sync_points
    for w in b.warnings:
        assert w.type in WarningType.__members__
    # the JSON form reads back to the same behaviours and constraints
    back = parse_bml_json(json.loads(json.dumps(block_to_json(b))))
    assert back.behaviors == b.behaviors and back.constraints == b.constraints


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(bml_docs())
def test_fuzz_structured_xml(doc: str) -> None:
    try:
        b = parse_bml_xml(doc)
    except BMLError as e:
        assert e.type in WarningType.__members__
        return
    _check_block(b)


@settings(max_examples=150, deadline=None)
@given(bml_docs())
def test_fuzz_structured_json(doc: str) -> None:
    """The same documents as JSON objects (via the XML reading), mutated key by key."""
    try:
        obj = block_to_json(parse_bml_xml(doc))
    except BMLError:
        return
    for beh in obj["behaviors"]:
        beh["extra:key"] = "x"
    try:
        b = parse_bml_json(obj)
    except BMLError:
        return
    _check_block(b)


VALID = CONSTRAINTS.encode()


@settings(max_examples=300, deadline=None)
@given(
    st.binary(max_size=400)
    | st.lists(
        st.tuples(st.integers(0, len(VALID)), st.binary(max_size=6), st.integers(0, 4)),
        min_size=1,
        max_size=8,
    )
)
def test_fuzz_raw_bytes_and_mutated_documents(data: Any) -> None:
    if isinstance(data, list):
        buf = bytearray(VALID)
        for pos, ins, drop in data:
            buf[pos : pos + drop] = ins
        data = bytes(buf)
    try:
        _check_block(parse_bml_xml(data))
    except BMLError:
        pass


json_values = st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=10),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=15,
)
json_behaviour = st.dictionaries(
    st.sampled_from(
        [
            "type",
            "id",
            "lexeme",
            "start",
            "stroke",
            "text",
            "poses",
            "stance",
            "required",
            "mode",
            "posecast:x",
            "a:b",
        ]
    ),
    st.sampled_from(["gesture", "speech", "posture", "g1", "BEAT", "g1:start", "1"]) | json_values,
    max_size=6,
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.dictionaries(
        st.sampled_from(
            ["id", "characterId", "characterIds", "composition", "behaviors", "constraints", "x"]
        ),
        st.sampled_from(["bml1", "MERGE"]) | st.lists(json_behaviour, max_size=4) | json_values,
        max_size=6,
    )
)
def test_fuzz_json_objects(obj: dict[str, Any]) -> None:
    try:
        b = parse_bml_json(obj)
    except BMLError:
        return
    _check_block(b)


# --------------------------------------------------------------------------- feedback
FB = f'xmlns="{BML_NS}"'
PC = f'xmlns:posecast="{POSECAST_NS}"'


def test_feedback_xml_golden() -> None:
    assert feedback_to_xml(BlockProgress("bml1", "start", "alice", 0.0, 12.5, 375)) == (
        f'<blockProgress {FB} {PC} id="bml1:start" characterId="alice" globalTime="12.5" '
        'posecast:time="0.0" posecast:tick="375"/>'
    )
    assert feedback_to_xml(
        SyncPointProgress("bml1", "g1", "stroke", None, 1.2, 13.7, 411, 1.7e9)
    ) == (
        f'<syncPointProgress {FB} {PC} id="bml1:g1:stroke" time="1.2" globalTime="13.7" '
        'posecast:tick="411" posecast:wallTime="1700000000.0"/>'
    )
    assert feedback_to_xml(
        WarningFeedback("bml1:f1", "BEHAVIOR_TYPE_NOT_SUPPORTED", "a < b & c", "al")
    ) == (
        f'<warningFeedback {FB} id="bml1:f1" type="BEHAVIOR_TYPE_NOT_SUPPORTED" characterId="al">'
        "a &lt; b &amp; c</warningFeedback>"
    )
    pred = PredictionFeedback(
        "bml1",
        "alice",
        {
            "g1": {"start": 0.0, "stroke": 1.0, "end": 2.5},
            "s1": {"start": 0.0, "w2": 1.1, "w1": 0.4, "end": 2.0},
        },
        {"g1": "gesture", "s1": "speech"},
        global_start=12.5,
        global_end=15.0,
        behavior_attrs={"g1": {"lexeme": "BEAT", "mode": "LEFT_HAND"}},
    )
    assert feedback_to_xml(pred) == (
        f'<predictionFeedback {FB} characterId="alice"><bml id="bml1" globalStart="12.5" '
        'globalEnd="15.0"/><gesture id="bml1:g1" lexeme="BEAT" mode="LEFT_HAND" start="0.0" '
        'stroke="1.0" end="2.5"/>'
        '<speech id="bml1:s1" start="0.0" end="2.0"><text><sync id="w1" ref="0.4"/>'
        '<sync id="w2" ref="1.1"/></text></speech></predictionFeedback>'
    )


def test_feedback_json_golden() -> None:
    assert feedback_to_json(BlockProgress("bml1", "end", "alice", 2.5, 15.0, 450)) == {
        "feedback": "blockProgress",
        "id": "bml1:end",
        "blockId": "bml1",
        "kind": "end",
        "characterId": "alice",
        "time": 2.5,
        "globalTime": 15.0,
        "tick": 450,
    }
    assert feedback_to_json(
        SyncPointProgress("bml1", "g1", "relax", None, 2.0, 14.5, 435, 9.5)
    ) == {
        "feedback": "syncPointProgress",
        "id": "bml1:g1:relax",
        "blockId": "bml1",
        "behaviorId": "g1",
        "sync": "relax",
        "time": 2.0,
        "globalTime": 14.5,
        "tick": 435,
        "wallTime": 9.5,
    }
    assert feedback_to_json(WarningFeedback("bml1", "PARSING_FAILURE", "bad")) == {
        "feedback": "warningFeedback",
        "id": "bml1",
        "type": "PARSING_FAILURE",
        "description": "bad",
    }
    pred = PredictionFeedback("bml1", None, {"g1": {"start": 0, "end": 1}}, {"g1": "gesture"})
    assert feedback_to_json(pred) == {
        "feedback": "predictionFeedback",
        "blockId": "bml1",
        "behaviors": {"g1": {"start": 0.0, "end": 1.0}},
        "behaviorTypes": {"g1": "gesture"},
    }
    json.dumps(feedback_to_json(pred))


def test_feedback_xml_reparses_in_the_bml_namespace() -> None:
    lex = {"g1": {"lexeme": "BEAT"}}
    events = [
        BlockProgress("bml1", "start", "alice", 0.0, 1.0, 30),
        SyncPointProgress("bml1", "g1", "strokeStart", "alice", 0.5, 1.5, 45),
        WarningFeedback("bml1:g1", "NO_SUCH_TARGET", "no target 'door'\n\x01", None),
        PredictionFeedback("bml1", "bob", {"g1": {"start": 0.0}}, {"g1": "gesture"}, 1.0, 2.0, lex),
    ]
    tags = ["blockProgress", "syncPointProgress", "warningFeedback", "predictionFeedback"]
    for ev, tag in zip(events, tags, strict=True):
        root = parse_xml(feedback_to_xml(ev))
        assert root.tag == f"{{{BML_NS}}}{tag}"
    root = parse_xml(feedback_to_xml(events[1]))
    assert root.get("id") == "bml1:g1:strokeStart" and root.get(f"{{{POSECAST_NS}}}tick") == "45"
    assert parse_xml(feedback_to_xml(events[2])).text == "no target 'door'\n\ufffd"


@given(st.text(max_size=30), st.text(max_size=30), st.text(max_size=50))
def test_feedback_xml_is_always_well_formed(a: str, b: str, text: str) -> None:
    """Any text survives: XML-special characters escaped, characters XML cannot carry
    replaced by U+FFFD, and what a parser reads back equals what was sent."""

    def clean(t: str) -> str:
        return re.sub("[^\t\n\r\u0020-\ud7ff\ue000-\ufffd\U00010000-\U0010ffff]", "\ufffd", t)

    root = parse_xml(feedback_to_xml(WarningFeedback(a, "PARSING_FAILURE", text, b)))
    assert root.get("id") == clean(a) and root.get("characterId") == clean(b)
    # XML end-of-line handling turns CR and CRLF in text content into LF
    assert (root.text or "") == clean(text).replace("\r\n", "\n").replace("\r", "\n")
    root = parse_xml(feedback_to_xml(SyncPointProgress(a, b, "end", text, 1.0, 2.0, 3)))
    assert root.get("id") == clean(f"{a}:{b}:end") and root.get("characterId") == clean(text)
    root = parse_xml(feedback_to_xml(BlockProgress(a, "start", None, 0.0, 1.0, 0)))
    assert root.get("id") == clean(f"{a}:start") and root.get("characterId") is None


def test_feedback_validation() -> None:
    with pytest.raises(ValueError, match="'start' or 'end'"):
        BlockProgress("b", "middle", None, 0.0, 0.0, 0)
    with pytest.raises(ValueError, match="finite"):
        SyncPointProgress("b", "g", "end", None, math.nan, 0.0, 0)
    with pytest.raises(ValueError, match="tick must be"):
        BlockProgress("b", "end", None, 0.0, 0.0, -1)
    with pytest.raises(ValueError, match="behavior_types"):
        feedback_to_xml(PredictionFeedback("b", None, {"g": {"start": 0.0}}))
    with pytest.raises(ValueError, match="no sync point 'w1'"):
        feedback_to_xml(PredictionFeedback("b", None, {"g": {"w1": 0.0}}, {"g": "gaze"}))
    with pytest.raises(ValueError, match="needs its 'lexeme'"):  # BML 1.0 requires it
        feedback_to_xml(PredictionFeedback("b", None, {"g": {"start": 0.0}}, {"g": "gesture"}))
    with pytest.raises(ValueError, match="no attribute 'lexeme'"):
        feedback_to_xml(PredictionFeedback("b", None, {"g": {"start": 0.0}}, {"g": "gaze"},
                                           behavior_attrs={"g": {"lexeme": "x"}}))  # fmt: skip
    assert 'start="0.00001"' in feedback_to_xml(
        PredictionFeedback("b", None, {"g": {"start": 1e-5}}, {"g": "wait"})
    )  # no exponent
    with pytest.raises(ValueError, match="finite"):
        PredictionFeedback("b", None, {"g": {"start": math.inf}})
    with pytest.raises(TypeError, match="not a BML feedback event"):
        feedback_to_xml("hello")  # type: ignore[arg-type]


def test_warnings_become_feedback() -> None:
    b = parse_bml_xml(SMARTBODY)
    fbs = [w.to_feedback("brad") for w in b.warnings]
    assert fbs[3] == WarningFeedback(
        "sb1:f1", "BEHAVIOR_TYPE_NOT_SUPPORTED", b.warnings[3].message, "brad"
    )
    for fb in fbs:
        assert parse_xml(feedback_to_xml(fb)).get("type") == fb.type


def test_feedback_events_check_their_times() -> None:
    from posecast.engine.core.feedback import BlockEvent, SyncEvent

    ok = BlockEvent("b", "start", None, np.float64(0.5), 2, 3)
    assert ok.time == 0.5 and ok.global_time == 2
    for bad in (float("nan"), float("inf"), True, "1", None, np.int64(1)):
        with pytest.raises(ValueError, match="time must be a finite number of seconds"):
            SyncEvent("b", "g", "stroke", None, bad, 1.0, 3)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="tick must be an integer >= 0"):
        BlockEvent("b", "end", None, 0.0, 1.0, -1)
    with pytest.raises(ValueError, match="blockProgress kind"):
        BlockEvent("b", "middle", None, 0.0, 1.0, 1)

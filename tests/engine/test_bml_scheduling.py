"""BML 1.0 scheduling (issue 16): the time shift, references before the block's start,
self-references, references to missing sync points, <required>, feedback XML a strict BML
1.0 reader accepts, the offline realizer's scene and XML feedback, and a fuzz test that no
BML input makes the realizer raise anything but a BML error.

The documents of ``tests/bml_suite.py`` are scored here too (accepted / rejected / crashed,
required times met within one tick)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from bml_feedback_reader import FeedbackInvalid, read_feedback
from bml_suite import DOCS, score
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from posecast.engine.core.feedback import PredictionEvent, SyncEvent, WarningEvent
from posecast.engine.database.motiondb import SYNC_POINTS, MotionDB
from posecast.engine.gesture.lexicon import Lexicon
from posecast.engine.gesture.realizer import Realizer
from posecast.engine.gesture.schedule import Ref, Relation, Timing, solve
from posecast.engine.idle.library import build_library
from posecast.engine.simulation import Simulation
from posecast.formats.bml import BMLError, parse_bml
from posecast.formats.bmlfeedback import feedback_to_json, feedback_to_xml

NS = 'xmlns="http://www.bml-initiative.org/bml/bml-1.0"'
SEVEN = np.array([0.0, 0.4, 0.5, 0.7, 0.8, 0.9, 1.5])


def _t(i: str, **pins: Ref) -> Timing:
    return Timing(i, SYNC_POINTS, SEVEN, pins=dict(pins))


def _speech(i: str = "s1", marks: tuple[float, ...] = (0.0, 0.5), **pins: Ref) -> Timing:
    names = ("start", *(f"tm{k + 1}" for k in range(len(marks))), "end")
    return Timing(i, names, np.array([0.0, *marks, 1.0]), flexible=False, pins=dict(pins))


def _bml(body: str, bid: str = "bml1", extra: str = "") -> Any:
    return parse_bml(f'<bml {NS} id="{bid}" characterId="alice" {extra}>{body}</bml>')


_SHARED: dict[int, tuple[Any, Lexicon]] = {}


def _world(db: MotionDB, **kw: Any) -> tuple[Simulation, Realizer]:
    if id(db) not in _SHARED:
        _SHARED[id(db)] = (build_library(db), Lexicon(db))
    lib, lexicon = _SHARED[id(db)]
    sim = Simulation(db, seed=1, library=lib)
    sim.add_character("alice")
    r = Realizer(sim, lexicon=lexicon, **kw)
    sim.layers.append(r)
    return sim, r


def _run(sim: Simulation, ticks: int) -> list[Any]:
    events: list[Any] = []
    for _ in range(ticks):
        events += sim.step().events
    return events


# --------------------------------------------------------------------------- 1. time shift
def test_a_group_that_would_start_early_moves_later_as_a_whole() -> None:
    """The gesture's stroke on the speech's first mark (at 0): the preparation (0.7 s)
    would start before the block, so speech and gesture move 0.7 s later together; the
    head with an absolute time is in another group and stays."""
    s = solve([_speech(), _t("g1", stroke=Ref("s1", "tm1")), _t("h1", start=Ref(None, None, 0.2))])
    t = s.times
    assert not s.warnings and not s.dropped
    assert t["g1"]["stroke"] == pytest.approx(t["s1"]["tm1"]) == pytest.approx(0.7)
    assert t["g1"]["start"] == pytest.approx(0.0)  # the earliest sync point at the start
    assert list(t["g1"].values()) == pytest.approx(list(SEVEN))  # natural timing kept
    assert t["h1"]["start"] == pytest.approx(0.2)
    assert s.shifted == pytest.approx({"s1": 0.7, "g1": 0.7})
    # a head ending where the speech starts: the speech starts after the whole head
    s = solve([_speech(), _t("h1", end=Ref("s1", "start"))])
    assert s.times["h1"]["start"] == 0.0 and s.times["s1"]["start"] == pytest.approx(1.5)


def test_the_time_shift_keeps_synchronize_before_and_after() -> None:
    rel = [Relation("synchronize", (Ref("s1", "start"), Ref("g1", "stroke"))),
           Relation("after", (Ref("h1", "start"),), Ref("g1", "end")),
           Relation("before", (Ref("h2", "end"),), Ref("s1", "start"))]  # fmt: skip
    s = solve([_speech(), _t("g1"), _t("h1"), _t("h2")], rel)
    t = s.times
    assert not s.warnings and min(min(v.values()) for v in t.values()) == 0.0
    assert t["g1"]["stroke"] == pytest.approx(t["s1"]["start"])
    assert t["h1"]["start"] >= t["g1"]["end"] - 1e-9
    assert t["h2"]["end"] <= t["s1"]["start"] + 1e-9
    assert not s.broken and not s.unmet


def test_an_anchored_group_does_not_move() -> None:
    """With an absolute time in the group nothing moves: the lead-in is compressed within
    MAX_SPEEDUP (as before), else the behaviour is dropped, never placed before 0."""
    s = solve([_speech(start=Ref(None, None, 0.0), marks=(0.3, 0.5)),
               _t("g1", stroke=Ref("s1", "tm1"))])  # fmt: skip
    assert s.times["g1"]["start"] == 0.0 and s.times["g1"]["stroke"] == pytest.approx(0.3)
    s = solve([_speech(start=Ref(None, None, 0.0)), _t("g1", stroke=Ref("s1", "tm1")),
               _t("h1", stroke=Ref("g1", "stroke"))])  # fmt: skip
    assert s.dropped == ["g1"] and s.times["s1"]["start"] == 0.0
    assert "h1" in s.times and "h1" in s.unmet  # runs without its lost reference
    assert any("needs 0.700 s" in m for _, m in s.warnings)


# --------------------------------------------------------------------------- 2. early refs
def test_a_reference_before_the_block_start_never_gives_a_negative_time() -> None:
    s = solve([_t("g1"), _t("h1", start=Ref("g1", "start", -1.0))])
    assert s.times["h1"]["start"] == 0.0 and s.times["g1"]["start"] == pytest.approx(1.0)
    s = solve([_t("g1", start=Ref(None, None, 0.0)), _t("h1", start=Ref("g1", "start", -1.0))])
    assert s.dropped == ["h1"] and "before the block's start" in s.warnings[0][1]
    s = solve([_t("h1", stroke=Ref(None, None, -2.0))])  # another block's past sync point
    assert s.dropped == ["h1"]
    s = solve([Timing("w", ("start", "end"), np.array([0.0, 1.0]), free=True,
                      pins={"end": Ref(None, None, -0.5)})])  # fmt: skip
    assert s.dropped == ["w"]


def test_early_reference_in_a_running_crowd(starter_db: MotionDB) -> None:
    """Submitted later, the block predicts and reports nothing before its start."""
    sim, r = _world(starter_db)
    r.submit(_bml('<gesture id="g0" lexeme="wave"/>', "bml0"))
    _run(sim, 60)
    res = r.submit(_bml('<gesture id="g1" lexeme="BEAT"/><head id="h1" lexeme="NOD" '
                        'start="g1:start-1"/>'))  # fmt: skip
    assert res.accepted and not res.warnings
    p = res.predictions[0].behaviors
    assert p["h1"]["start"] == 0.0 and p["g1"]["start"] == pytest.approx(1.0)
    events = _run(sim, 120)
    syncs = [e for e in events if isinstance(e, SyncEvent) and e.block_id == "bml1"]
    assert syncs and min(e.tick for e in syncs) == res.start_tick
    assert all(e.time >= 0 for e in syncs)


# --------------------------------------------------------------------------- 3. self refs
def test_self_references_resolve_exactly() -> None:
    s = solve([_t("shake1", start=Ref(None, None, 0.0), end=Ref("shake1", "start", 1.0))])
    assert s.times["shake1"]["end"] == 1.0 and not s.warnings
    s = solve([_t("h1", end=Ref("h1", "start", 2.0))])  # start where it would be: 0
    assert s.times["h1"]["end"] - s.times["h1"]["start"] == pytest.approx(2.0)
    s = solve([_t("g1", stroke=Ref(None, None, 1.0), end=Ref("g1", "stroke", 0.5))])
    assert s.times["g1"]["end"] == pytest.approx(1.5) and s.times["g1"]["stroke"] == 1.0
    s = solve([_t("g1", stroke=Ref("h1", "stroke"), end=Ref("g1", "stroke", 0.4)),
               _t("h1", stroke=Ref(None, None, 2.0))])  # fmt: skip
    assert s.times["g1"]["end"] == pytest.approx(2.4)
    s = solve([_t("h1", start=Ref("h1", "end", -1.0), end=Ref("h1", "start", 1.0))])
    assert s.dropped == ["h1"] and "cycle" in s.warnings[0][1]
    s = solve([_t("h1", start=Ref("h1", "start", 0.5))])
    assert s.dropped == ["h1"] and "from itself" in s.warnings[0][1]


def test_self_reference_in_the_realizer(starter_db: MotionDB) -> None:
    sim, r = _world(starter_db)
    res = r.submit(_bml('<head id="shake1" lexeme="SHAKE" start="0" end="shake1:start+1"/>'))
    assert res.accepted and not res.warnings
    assert res.predictions[0].behaviors["shake1"]["end"] == 1.0
    ends = [e for e in _run(sim, 45) if isinstance(e, SyncEvent) and e.sync == "end"]
    assert ends[0].tick == res.start_tick + 30


# --------------------------------------------------------------------------- 4. bad refs
def test_a_missing_sync_point_drops_the_behaviour_not_the_block(starter_db: MotionDB) -> None:
    """Found by the solver (a repeated stroke the lexicon's gesture does not have) or by
    the parser (a speech mark): the behaviour is dropped with a warning naming it, the
    rest is realized; inside <required> the block is refused."""
    s = solve([_speech(), _t("g1", start=Ref("s1", "unknown")), _t("h1", stroke=Ref("g1", "end"))])
    assert s.dropped == ["g1"] and "h1" in s.times
    assert s.warnings[0][0] == "g1" and "s1 has no sync point 'unknown'" in s.warnings[0][1]
    _, r = _world(starter_db)
    body = ('<pointing id="p1" target="0,0.3,1"/><head id="h1" lexeme="NOD" '
            'stroke="p1:stroke:2"/><head id="h2" lexeme="NOD" start="p1:end"/>')  # fmt: skip
    res = r.submit(_bml(body))
    assert res.accepted and set(res.predictions[0].behaviors) == {"p1", "h2"}
    w = [x for x in res.warnings if x.id == "bml1:h1"]
    assert w and w[0].type == "IMPOSSIBLE_TO_SCHEDULE" and "stroke:2" in w[0].description
    res = r.submit(_bml(body.replace('<head id="h1"', '<required><head id="h1"')
                        .replace('stroke:2"/>', 'stroke:2"/></required>'), "bml2"))  # fmt: skip
    assert not res.accepted and "required behaviour h1" in res.warnings[-1].description
    for bad in ('<head id="nod1" lexeme="NOD"/><speech id="speech1" start="nod1:relax:2">'
                "<text>Hi</text></speech>",):  # fmt: skip
        with pytest.raises(BMLError, match="relax:2 is not a sync point") as info:
            _bml(bad)
        assert info.value.element == "<speech id='speech1'>" and info.value.attribute == "start"


# --------------------------------------------------------------------------- <required>
def test_required_and_the_compositions(starter_db: MotionDB) -> None:
    """A refused block changes nothing: a REPLACE that is refused interrupts nothing, an
    APPEND that is refused is not waited for."""
    _, r = _world(starter_db)
    a = r.submit(_bml('<gesture id="g0" lexeme="wave"/>', "b0"))
    assert a.accepted
    bad = ('<gesture id="g1" lexeme="BEAT" stroke="1"/><gesture id="g2" lexeme="BEAT" '
           'stroke="2"/><required><constraint id="c1"><before ref="g1:stroke"><sync '
           'ref="g2:stroke"/></before></constraint></required>')  # fmt: skip
    for comp in ("REPLACE", "APPEND", "MERGE"):
        res = r.submit(_bml(bad, f"b_{comp}", f'composition="{comp}"'))
        assert not res.accepted and res.start_tick == -1 and not res.predictions
        assert "required constraint c1" in res.warnings[-1].description
    assert r.active_blocks("alice") == ["b0"]
    ok = r.submit(_bml(bad.replace("<required>", "").replace("</required>", ""), "b1",
                       'composition="REPLACE"'))  # fmt: skip
    assert ok.accepted and r.active_blocks("alice") == ["b1"]
    assert any("constraint c1" in w.description for w in ok.warnings)
    res = r.submit(_bml('<required><gesture id="g1" lexeme="juggle"/></required>', "b2"))
    assert not res.accepted and "cannot be created" in res.warnings[-1].description


# --------------------------------------------------------------------------- 5. feedback
def test_every_feedback_kind_passes_the_strict_reader(starter_db: MotionDB) -> None:
    """Every message kind the realizer produces (predictions of every behaviour type,
    block and sync progress, an interrupted end, warnings, a refusal) parses with the
    strict BML 1.0 reader; every reported sync point is in its block's prediction."""
    sim, r = _world(starter_db)
    r.set_point("door", (-3.0, 1.6, 2.0))
    doc = next(d for d in DOCS if d.cls == "feedback" and "every behaviour type" in d.name)
    r.submit(parse_bml(doc.blocks[0][1]))
    r.submit(_bml('<head id="h9" lexeme="NOD"/><gaze id="z9" target="door"/>', "b2",
                  'composition="APPEND"'))  # fmt: skip
    r.submit(_bml('<required><gesture id="g" lexeme="juggle"/></required>', "b3"))
    events = _run(sim, 60)
    r.submit(_bml('<gesture id="g" lexeme="BEAT"/>', "b4", 'composition="REPLACE"'))
    events += _run(sim, 200)
    kinds: dict[str, int] = {}
    predicted: set[str] = set()
    for ev in events:
        kind, info = read_feedback(feedback_to_xml(ev))
        kinds[kind] = kinds.get(kind, 0) + 1
        json.dumps(feedback_to_json(ev))
        if kind == "predictionFeedback":
            predicted |= {f"{b}:{beh}:{s}" for (b, beh), (_, t) in info["behaviours"].items()
                          for s in t}  # fmt: skip
            assert all(v >= 0 for _, t in info["behaviours"].values() for v in t.values())
        elif kind == "syncPointProgress":
            assert f"{info['block']}:{info['behaviour']}:{info['sync']}" in predicted
    assert set(kinds) == {"predictionFeedback", "blockProgress", "syncPointProgress",
                          "warningFeedback"}  # fmt: skip
    assert any(getattr(e, "interrupted", False) for e in events)
    head = [e for e in events if isinstance(e, SyncEvent) and e.behavior_id == "h1"]
    assert [e.sync for e in head].count("stroke") == 1  # repeated strokes not reported
    pred = next(e for e in events if isinstance(e, PredictionEvent) and e.block_id == "bml1")
    assert pred.behavior_attrs["g1"] == {"lexeme": "BEAT", "mode": "LEFT_HAND"}
    assert pred.behavior_attrs["p1"]["target"] == "0,0.3,1"


def test_the_strict_reader_refuses_what_the_reference_parser_refuses() -> None:
    bad = {
        '<predictionFeedback xmlns="{ns}"><gesture id="b:g" start="0.0"/></predictionFeedback>':
            "required attribute 'lexeme'",
        '<predictionFeedback xmlns="{ns}"><head id="b:h" lexeme="NOD" stroke:2="1"/>'
        "</predictionFeedback>": "not well-formed",
        '<predictionFeedback xmlns="{ns}"><gaze id="b:z" stroke="1.0"/></predictionFeedback>':
            "'stroke' is not allowed",
        '<predictionFeedback xmlns="{ns}"><wait id="b:w" start="1e-05"/></predictionFeedback>':
            "plain decimal",
        '<syncPointProgress xmlns="{ns}" id="b:g:relax:2" time="1" globalTime="1"/>':
            "only a stroke",
        '<syncPointProgress xmlns="{ns}" id="b:g:end" globalTime="1"/>': "'time' is missing",
        '<blockProgress xmlns="{ns}" id="b:middle" globalTime="1"/>': "'block:start'",
        '<warningFeedback xmlns="{ns}" id="b" type="OOPS">x</warningFeedback>': "warning type",
        '<warningFeedback xmlns="{ns}" type="PARSING_FAILURE">x</warningFeedback>': "'id'",
        '<blockProgress id="b:start" globalTime="1"/>': "namespace",
    }  # fmt: skip
    for text, why in bad.items():
        with pytest.raises(FeedbackInvalid, match=why):
            read_feedback(text.replace("{ns}", "http://www.bml-initiative.org/bml/bml-1.0"))


# --------------------------------------------------------------------------- the suite
def test_the_issue_16_documents(starter_db: MotionDB) -> None:
    """Every document of ``bml_suite``: the outcome BML 1.0 asks, every required time met
    within one tick, nothing crashed, every message valid and predicted, nothing early."""
    totals, results = score(starter_db)
    print("\nBML scheduling suite:", json.dumps(totals))
    for res in results:
        assert list(res.outcomes) == list(res.expected), (res.name, res.notes)
        assert not res.failures and not res.invalid, (res.name, res.failures, res.invalid)
    assert totals["crashed"] == 0 and totals["required_met"] == totals["required_times"]
    assert totals["feedback_invalid"] == totals["progress_not_predicted"] == 0
    assert totals["progress_before_start"] == 0
    assert {d.cls for d in DOCS} == {"shift", "early", "self", "badref", "feedback", "scene",
                                     "exact"}  # fmt: skip


# --------------------------------------------------------------------------- fuzz
_IDS = ["g1", "g2", "h1", "s1", "w1", "p1"]
_SYNCS = ["start", "ready", "strokeStart", "stroke", "strokeEnd", "relax", "end", "tm1",
          "stroke:2", "nope"]  # fmt: skip
_BEHAVIOURS = {
    "g1": '<gesture id="g1" lexeme="{lex}"{a}/>',
    "g2": '<gesture id="g2" lexeme="{lex}" mode="LEFT_HAND"{a}/>',
    "h1": '<head id="h1" lexeme="NOD" repetition="2"{a}/>',
    "s1": '<speech id="s1"{a}><text><sync id="tm1"/>Hi <sync id="tm2"/>there</text></speech>',
    "w1": '<wait id="w1" max-wait="0.4"{a}/>',
    "p1": '<pointing id="p1" target="0,0.3,1"{a}/>',
}


@st.composite
def _ref(draw: Any, owner: str, chosen: list[str]) -> str:
    if draw(st.booleans()) and draw(st.booleans()):
        return repr(round(draw(st.floats(0, 3)), 2))
    rare = draw(st.integers(0, 9)) == 0  # a reference the parser refuses, or another block
    target = draw(st.sampled_from(["bml0:g1", "zz", "bml0:h1"] if rare else [*chosen, owner]))
    off = round(draw(st.floats(-3, 3)), 2)
    sign = f"{off:+g}" if off else ""
    return f"{target}:{draw(st.sampled_from(_SYNCS))}{sign}"


@st.composite
def _document(draw: Any) -> str:
    chosen = draw(st.lists(st.sampled_from(_IDS), min_size=1, max_size=5, unique=True))
    parts = []
    for b in chosen:
        attrs = ""
        for s in draw(st.lists(st.sampled_from(["start", "stroke", "end", "ready", "relax"]),
                               max_size=2, unique=True)):  # fmt: skip
            attrs += f' {s}="{draw(_ref(b, chosen))}"'
        el = _BEHAVIOURS[b].format(lex=draw(st.sampled_from(["BEAT", "wave", "shake"])), a=attrs)
        parts.append(f"<required>{el}</required>" if draw(st.integers(0, 5)) == 0 else el)
    for k in range(draw(st.integers(0, 2))):
        kind = draw(st.sampled_from(["synchronize", "before", "after"]))
        with_ref = kind != "synchronize" or draw(st.booleans())
        ref = f' ref="{draw(_ref(chosen[-1], chosen))}"' if with_ref else ""
        n = draw(st.integers(1, 3))
        syncs = "".join(f'<sync ref="{draw(_ref(chosen[0], chosen))}"/>' for _ in range(n))
        el = f'<constraint id="c{k}"><{kind}{ref}>{syncs}</{kind}></constraint>'
        parts.append(f"<required>{el}</required>" if draw(st.booleans()) else el)
    comp = draw(st.sampled_from(["MERGE", "APPEND", "REPLACE"]))
    return f'<bml {NS} id="BID" characterId="alice" composition="{comp}">{"".join(parts)}</bml>'


class _Fuzz:
    sim: Simulation
    r: Realizer
    n = 0


@pytest.fixture(scope="module")
def fuzz_world(starter_db: MotionDB) -> _Fuzz:
    f = _Fuzz()
    f.sim, f.r = _world(starter_db)
    f.r.submit(_bml('<gesture id="g1" lexeme="BEAT"/>', "bml0"))
    return f


@settings(
    max_examples=150,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(doc=_document(), ticks=st.integers(0, 20))
def test_no_bml_input_makes_the_realizer_raise(fuzz_world: _Fuzz, doc: str, ticks: int) -> None:
    """Random blocks (early, self and missing references, random offsets, <required>,
    constraints, the three compositions), submitted one after another into one running
    world: parsing raises at most a BMLError, submitting and every tick nothing; every
    prediction and report is at or after its block's start and valid BML 1.0 feedback."""
    f = fuzz_world
    f.n += 1
    try:
        block = parse_bml(doc.replace("BID", f"b{f.n}"))
    except BMLError:
        return
    res = f.r.submit(block)
    for w in res.warnings:
        assert isinstance(w, WarningEvent) and w.description
    for p in res.predictions:
        assert all(0.0 <= t < 1e6 for syncs in p.behaviors.values() for t in syncs.values())
        read_feedback(feedback_to_xml(p))
    for ev in _run(f.sim, ticks):
        kind, _ = read_feedback(feedback_to_xml(ev))
        if kind in ("syncPointProgress", "blockProgress"):
            assert ev.tick >= 0 and ev.time >= 0.0


def test_the_fuzzed_world_runs_out(fuzz_world: _Fuzz) -> None:
    """After the fuzz: every queued block plays out without an error (at most 60 s)."""
    for _ in range(1800):
        for ev in fuzz_world.sim.step().events:
            read_feedback(feedback_to_xml(ev))
        if not fuzz_world.r._blocks:
            break
    assert not fuzz_world.r._blocks


# --------------------------------------------------------------------------- 6. offline tool
def test_posecast_realize_scene_points_and_xml_feedback(tmp_path: Path) -> None:
    from posecast.cli import main

    doc = tmp_path / "a.xml"
    doc.write_text(f'<bml {NS} id="b1" characterId="alice"><gaze id="z1" target="door"/>'
                   '<pointing id="p1" target="lamp" start="1"/><speech id="speech1"><text>'
                   '<sync id="tm1"/>Hi there</text></speech><gesture id="g1" lexeme="BEAT" '
                   'stroke="speech1:tm1"/></bml>')  # fmt: skip
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps({"points": {"door": [-3, 1.6, 2], "lamp": [9, 9, 9]}}))
    fb = tmp_path / "fb.xml"
    rc = main(["realize", "--bml", str(doc), "--scene", str(scene), "--point", "lamp=2,1,1.5",
               "--feedback-format", "xml", "--feedback-out", str(fb)])  # fmt: skip
    assert rc == 0
    lines = fb.read_text().splitlines()
    read = [read_feedback(line) for line in lines]
    assert not [i for k, i in read if k == "warningFeedback"]  # both targets known
    strokes = {(i["behaviour"], i["sync"]): i["time"] for k, i in read
               if k == "syncPointProgress"}  # fmt: skip
    assert strokes[("g1", "stroke")] == strokes[("speech1", "tm1")] > 0
    bad = {
        ("--point", "lamp=1,2"): "expected three numbers",
        ("--point", "lamp=1,2,inf"): "z must be finite",
        ("--point", "a b=1,2,3"): "point name",
        ("--point", "lamp"): "expected NAME=x,y,z",
        ("--scene", str(tmp_path / "none.json")): "cannot read the scene",
    }
    for args, _why in bad.items():
        assert main(["realize", "--bml", str(doc), *args]) == 2
    for content, why in ((b"[1]", "a scene is a JSON object"), (b'{"points": {"d": [1, 2]}}',
                         "three numbers"), (b'{"points": {"d": [1, 2, NaN]}}', "valid JSON"),
                         (b'{"point": {}}', "unknown key"),
                         (b'{"points": {"d": [1, true, 3]}}', "y must be a number")):  # fmt: skip
        scene.write_bytes(content)
        from posecast.formats.scene import SceneError, load_scene

        with pytest.raises(SceneError, match=why):
            load_scene(scene)
        assert main(["realize", "--bml", str(doc), "--scene", str(scene)]) == 2


@pytest.mark.parametrize("kind", ["before", "after", "synchronize"])
def test_a_constraint_on_a_sync_point_the_behaviour_lacks_is_left_out(
    starter_db: MotionDB, kind: str
) -> None:
    # found by the fuzz: ``g1:stroke:2`` of a gesture with one stroke raised KeyError
    sim, r = _world(starter_db)
    res = r.submit(_bml('<gesture id="g1" lexeme="BEAT"/><gesture id="g2" lexeme="BEAT"/>'
                        f'<constraint id="c1"><{kind} ref="g1:stroke:2"><sync ref="g2:stroke"/>'
                        f'</{kind}></constraint>', "bk"))  # fmt: skip
    assert any("no sync point stroke:2" in w.description for w in res.warnings)
    assert {b for p in res.predictions for b in p.behaviors} == {"g1", "g2"}
    for _ in range(90):
        sim.step()

"""The BML realizer: timing, feedback, composition, blending over idle, several characters,
and the Done-when measurements of issue 4 on the real database."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from posecast.engine.core import rotations as R
from posecast.engine.core.feedback import BlockEvent, PredictionEvent, SyncEvent, WarningEvent
from posecast.engine.core.skeleton import LOWER_MASK, UPPER_INDEX
from posecast.engine.database.motiondb import SYNC_POINTS, ClipKind, MotionDB, Posture
from posecast.engine.database.synthetic import build_starter_database
from posecast.engine.gesture.lexicon import Lexicon, effector_speed
from posecast.engine.gesture.realizer import Realizer, stroke_window
from posecast.engine.gesture.schedule import MAX_SPEEDUP, Ref, Relation, Timing, solve
from posecast.engine.idle import quality as Q
from posecast.engine.idle.library import IdleLibrary, build_library
from posecast.engine.simulation import Simulation
from posecast.formats.bml import parse_bml
from posecast.formats.bmlfeedback import feedback_to_json, feedback_to_xml
from posecast.formats.database import load_database

NS = 'xmlns="http://www.bml-initiative.org/bml/bml-1.0" xmlns:posecast="http://posecast.dev/bml"'
SEVEN = np.array([0.0, 0.4, 0.5, 0.6, 0.7, 0.9, 1.5])


def bml(body: str, bid: str = "bml1", chars: str = "alice", extra: str = "") -> Any:
    return parse_bml(f'<bml {NS} id="{bid}" characterId="{chars}" {extra}>{body}</bml>')


_SHARED: dict[int, tuple[IdleLibrary, Lexicon]] = {}


def shared(db: MotionDB) -> tuple[IdleLibrary, Lexicon]:
    """The idle library and gesture lexicon of a database, built once per test session
    (both are read-only after construction)."""
    if id(db) not in _SHARED:
        _SHARED[id(db)] = (build_library(db), Lexicon(db))
    return _SHARED[id(db)]


def make(db: MotionDB, *chars: str, seed: int = 1, **kw: Any) -> tuple[Simulation, Realizer]:
    lib, lexicon = shared(db)
    sim = Simulation(db, seed=seed, library=lib)
    for i, c in enumerate(chars or ("alice",)):
        sim.add_character(c, position=(1.5 * i, 0.0, 0.0))
    r = Realizer(sim, lexicon=lexicon, **kw)
    sim.layers.append(r)
    return sim, r


def run(sim: Simulation, ticks: int) -> tuple[list[Any], list[Any]]:
    events, poses = [], []
    for _ in range(ticks):
        tr = sim.step()
        events += tr.events
        poses.append(tr.poses)
    return events, poses


# --------------------------------------------------------------------------- the solver
def _t(i: str, **pins: Ref) -> Timing:
    return Timing(i, SYNC_POINTS, SEVEN, pins=dict(pins))


def test_solver_natural_shift_and_stretch() -> None:
    s = solve([_t("a")])
    assert list(s.times["a"].values()) == pytest.approx(list(SEVEN))
    s = solve([_t("a", stroke=Ref(None, None, 2.0))])
    assert s.times["a"]["stroke"] == pytest.approx(2.0)
    assert s.times["a"]["start"] == pytest.approx(1.4)  # shifted, natural durations
    s = solve([_t("a", start=Ref(None, None, 0.0), stroke=Ref(None, None, 1.2))])
    t = s.times["a"]
    assert t["ready"] == pytest.approx(0.8) and t["strokeStart"] == pytest.approx(1.0)
    assert t["end"] - t["stroke"] == pytest.approx(0.9)  # after the last pin: natural
    s = solve([_t("a", stroke=Ref(None, None, 0.3))])  # lead-in compressed into [0, 0.3]
    assert s.times["a"]["start"] == pytest.approx(0.0) and not s.warnings
    assert s.times["a"]["ready"] == pytest.approx(0.2)


def test_solver_references_and_constraints() -> None:
    a = _t("a", stroke=Ref(None, None, 1.0))
    b = _t("b", strokeStart=Ref("a", "stroke", 0.25))
    c = _t("c")
    rel = [Relation("synchronize", (Ref("c", "stroke"), Ref("a", "end"))),
           Relation("after", (Ref("d", "start"),), Ref("c", "end"))]  # fmt: skip
    d = Timing("d", ("start", "end"), np.array([0.0, 0.5]))
    s = solve([a, b, c, d], rel)
    assert s.times["b"]["strokeStart"] == pytest.approx(1.25)
    assert s.times["c"]["stroke"] == pytest.approx(s.times["a"]["end"])
    assert s.times["d"]["start"] == pytest.approx(s.times["c"]["end"])
    assert s.end == pytest.approx(s.times["d"]["end"]) and not s.warnings


def test_solver_reports_what_it_cannot_do() -> None:
    back = _t("a", stroke=Ref(None, None, 1.0), strokeStart=Ref(None, None, 1.5))
    fast = _t("b", start=Ref(None, None, 0.0), stroke=Ref(None, None, 0.6 / (2 * MAX_SPEEDUP)))
    cyc1 = _t("c", stroke=Ref("d", "stroke"))
    cyc2 = _t("d", stroke=Ref("c", "start"))
    speech = Timing(
        "s",
        ("start", "w1", "end"),
        np.array([0.0, 0.5, 1.0]),
        flexible=False,
        pins={"start": Ref(None, None, 0.0), "end": Ref(None, None, 3.0)},
    )
    unknown = _t("e", stroke=Ref("nobody", "stroke"))
    s = solve([back, fast, cyc1, cyc2, speech, unknown])
    assert set(s.dropped) == {"a", "b", "c", "d", "s"}
    text = " | ".join(m for _, m in s.warnings)
    assert "run backwards" in text and "times faster" in text and "cycle" in text
    assert "fixed rate" in text and "there is no behaviour nobody" in text
    assert "e" in s.times  # an unknown reference is ignored, the behaviour still runs


# --------------------------------------------------------------------------- feedback
def test_feedback_order_and_forms(starter_db: MotionDB) -> None:
    sim, r = make(starter_db)
    res = r.submit(bml('<gesture id="g1" lexeme="BEAT" stroke="1.0"/><locomotion id="f1" '
                       'target="door"/><gesture id="g2" lexeme="juggle"/>'))  # fmt: skip
    assert res.accepted and res.start_tick == 1
    kinds = {w.type for w in res.warnings}
    assert kinds == {"BEHAVIOR_TYPE_NOT_SUPPORTED", "CANNOT_CREATE_BEHAVIOR"}
    events, _ = run(sim, 90)
    assert isinstance(events[0], PredictionEvent)
    assert events[0].behaviors["g1"]["stroke"] == pytest.approx(1.0)
    assert all(isinstance(e, WarningEvent) for e in events[1:3])
    prog = [e for e in events if isinstance(e, BlockEvent | SyncEvent)]
    names = [e.kind if isinstance(e, BlockEvent) else e.sync for e in prog]
    assert names == ["start", *SYNC_POINTS, "end"]
    stroke = next(e for e in prog if isinstance(e, SyncEvent) and e.sync == "stroke")
    assert stroke.tick == 1 + 30 and stroke.time == pytest.approx(1.0)
    assert stroke.global_time == pytest.approx(31 / 30) and stroke.character_id == "alice"
    for e in events:
        assert feedback_to_xml(e).startswith("<") and feedback_to_json(e)["feedback"]
    assert 'id="bml1:g1:stroke"' in feedback_to_xml(stroke)


def test_nothing_raises_for_bad_requests(starter_db: MotionDB) -> None:
    sim, r = make(starter_db, "alice", "bob")
    res = r.submit(bml('<gesture id="g1" lexeme="BEAT"/>', chars="carol"))
    assert not res.accepted and res.warnings[0].type == "NO_SUCH_TARGET"
    res = r.submit(bml('<gesture id="g1" lexeme="BEAT"/>', chars=""))
    assert not res.accepted  # two characters and none named
    body = (
        '<gesture id="g1" lexeme="BEAT" stroke="0.01" ready="0.0" start="0.0"/>'
        '<head id="h1" lexeme="WINK"/><pointing id="p1" target="nowhere"/>'
        '<posture id="ps"><stance type="SITTING"/></posture>'
        '<gesture id="g3" lexeme="beat" posecast:upperWeight="2" posecast:fade="x"/>'
        '<gesture id="g4" lexeme="beat" posecast:bogus="1" stroke="bml0:g1:stroke"/>'
    )
    res = r.submit(bml(body))
    types = [(w.id, w.type) for w in res.warnings]
    assert ("bml1:g1", "IMPOSSIBLE_TO_SCHEDULE") in types
    assert ("bml1:h1", "CANNOT_CREATE_BEHAVIOR") in types
    assert ("bml1:p1", "NO_SUCH_TARGET") in types
    assert ("bml1:ps", "CANNOT_CREATE_BEHAVIOR") in types
    assert sum(t == ("bml1:g3", "CUSTOM_ATTRIBUTE_NOT_SUPPORTED") for t in types) == 2
    assert ("bml1:g4", "CUSTOM_ATTRIBUTE_NOT_SUPPORTED") in types
    assert ("bml1:g4", "IMPOSSIBLE_TO_SCHEDULE") in types  # unknown block bml0
    assert set(res.predictions[0].behaviors) == {"g3", "g4"}
    run(sim, 5)
    assert r.submit(bml('<gesture id="g1" lexeme="BEAT"/>')).warnings[-1].type == \
        "PARSING_FAILURE"  # fmt: skip  # block id still running


# --------------------------------------------------------------------------- composition
def test_append_replace_and_interrupt(starter_db: MotionDB) -> None:
    sim, r = make(starter_db)
    a = r.submit(bml('<gesture id="g1" lexeme="WAVE"/>', "b1"))
    b = r.submit(bml('<gesture id="g1" lexeme="BEAT"/>', "b2", extra='composition="APPEND"'))
    end_a = a.start_tick + round(a.predictions[0].global_end * 30 - a.start_tick)
    assert b.start_tick == end_a + 1
    assert r.active_blocks("alice") == ["b1", "b2"]
    events, _ = run(sim, 20)
    c = r.submit(bml('<head id="h1" lexeme="NOD"/>', "b3", extra='composition="REPLACE"'))
    assert r.active_blocks("alice") == ["b3"]
    ws = [r.layers.activation(np.array([0]), t)[0] for t in range(21, 40)]
    events, _ = run(sim, 80)
    ends = [e for e in events if isinstance(e, BlockEvent) and e.kind == "end"]
    assert [(e.block_id, e.interrupted) for e in ends][:2] == [("b1", True), ("b2", True)]
    assert ends[0].tick == c.start_tick
    late = [e for e in events if isinstance(e, SyncEvent) and e.block_id in ("b1", "b2")]
    assert not late  # nothing of the interrupted blocks after the interruption
    assert [e.sync for e in events if isinstance(e, SyncEvent)] == list(SYNC_POINTS)
    assert ws[0] > 0.5 and ws[-1] == 0.0 and np.all(np.diff(ws) <= 1e-12)  # a fade, no cut
    assert r.interrupt("b3") is False  # already over


def test_cross_block_references(starter_db: MotionDB) -> None:
    sim, r = make(starter_db)
    r.submit(bml('<gesture id="g1" lexeme="BEAT" stroke="1.0"/>', "b1"))
    run(sim, 10)
    res = r.submit(bml('<head id="h1" lexeme="NOD" stroke="b1:g1:stroke+0.5"/>', "b2"))
    assert not res.warnings
    assert r.schedule_of("b2")["h1"]["stroke"] + (res.start_tick - 1) / 30 == pytest.approx(1.5)


# --------------------------------------------------------------------------- blending
def test_overlay_weights_fades_protection_and_layers(starter_db: MotionDB) -> None:
    sim, r = make(starter_db)
    r.submit(
        bml(
            '<gesture id="g1" lexeme="shrug" posecast:source="procedural" '
            'posecast:protect="l_elbow" posecast:fade="0.2"/>'
            '<head id="h1" lexeme="NOD" start="0.6" posecast:upperWeight="0.5"/>'
        )
    )
    run(sim, 1)
    ov, _ = r(sim, 1 + 18)  # 0.6 s in: both at full weight
    assert ov is not None
    w = ov.weight[0]
    assert np.all(w[LOWER_MASK] == 0.0)
    assert w[sim.db.skeleton.index["l_elbow"]] == pytest.approx(1.0)
    assert w[sim.db.skeleton.index["r_elbow"]] == pytest.approx(0.75)
    ov2, _ = r(sim, 1 + 30)  # the nod at its stroke adds to the shrug's head
    assert ov2 is not None
    rows = np.flatnonzero(r.layers.a["used"])
    x = r.layers.poses(rows, 31.0)
    head = sim.db.skeleton.index["skullbase"]
    nod_row = rows[r.layers.a["additive"][rows]][0]
    shrug_row = rows[~r.layers.a["additive"][rows]][0]
    # g = (w_b g_b + w_a y_a) / max(w_b, w_a) with w = activation * upperWeight
    act = r.layers.activation(np.array([shrug_row, nod_row]), 31.0) * [0.75, 0.5]
    want = x[list(rows).index(shrug_row), head] + \
        x[list(rows).index(nod_row), head] * act[1] / act.max()  # fmt: skip
    np.testing.assert_allclose(ov2.expmap[0, head], want, atol=1e-5)
    # protected joints are not filtered: the shrug's keyed elbow comes through unchanged
    # (the filtered nod, an additive row that does not protect it, may add a trace)
    elbow = sim.db.skeleton.index["l_elbow"]
    g = r.lexicon.gestures[[gg.name for gg in r.lexicon.gestures].index("procedural/shrug")]
    np.testing.assert_allclose(x[list(rows).index(shrug_row), elbow], g.expmap[30, elbow],
                               atol=1e-4)  # fmt: skip
    np.testing.assert_allclose(ov2.expmap[0, elbow], g.expmap[30, elbow], atol=5e-3)


def test_batched_equals_one_by_one(starter_db: MotionDB) -> None:
    names = ["ann", "ben", "cid"]
    blocks = ['<gesture id="g1" lexeme="wave" mode="LEFT_HAND"/>',
              '<gesture id="g1" lexeme="shrug"/><head id="h1" lexeme="SHAKE"/>',
              '<pointing id="p1" target="0,0.3,1"/>']  # fmt: skip
    sim, r = make(starter_db, *names)
    for n, b in zip(names, blocks, strict=True):
        r.submit(bml(b, f"b_{n}", n))
    _, together = run(sim, 45)
    for i, (n, b) in enumerate(zip(names, blocks, strict=True)):
        solo = Simulation(starter_db, seed=1, library=shared(starter_db)[0])
        solo.add_character(n, position=(1.5 * i, 0.0, 0.0))
        rr = Realizer(solo, lexicon=shared(starter_db)[1])
        solo.layers.append(rr)
        rr.submit(bml(b, f"b_{n}", n))
        _, alone = run(solo, 45)
        for p_all, p_one in zip(together, alone, strict=True):
            np.testing.assert_allclose(p_all.expmap[i], p_one.expmap[0], atol=1e-5)


def test_one_row_per_character_fast_path_equals_the_combination(starter_db: MotionDB) -> None:
    """``GestureLayers.sample`` skips the per-character combination when every character
    has one row; a second, zero-weight row on each character forces the combination and
    must not change the overlay (base, filtered, mirrored and additive rows)."""
    from posecast.engine.gesture.layers import RowSpec

    sim, r = make(starter_db, "alice", "bob", "carol")
    r.submit(bml('<gesture id="g1" lexeme="wave" posecast:source="starter"/>', "b1", "alice"))
    r.submit(bml('<gesture id="g1" lexeme="shrug" posecast:source="procedural" '
                 'mode="LEFT_HAND"/>', "b2", "bob"))  # fmt: skip
    r.submit(bml('<head id="h1" lexeme="NOD" repetition="2"/>', "b3", "carol"))
    run(sim, 20)
    lay = r.layers
    fast = lay.sample(sim.tick)
    assert fast is not None and fast.slots.size == 3
    a = lay.a
    for row in np.flatnonzero(a["used"]).tolist():
        lay.add(RowSpec(
            slot=int(a["slot"][row]), knots_t=a["kt"][row], knots_a=a["ka"][row],
            knots_b=a["kb"][row], clip_a=(int(a["off_a"][row]), int(a["len_a"][row]),
                                          float(a["fps_a"][row])),
            clip_b=(int(a["off_b"][row]), int(a["len_b"][row]), float(a["fps_b"][row])),
            alpha=0.0, t_start=float(a["t0"][row]), t_end=float(a["t1"][row]), fade_in=0.0,
            fade_out=0.0, scale=1.0, mode_op=0, filter_scales=None,
            keep=np.zeros(25, bool), priority=np.ones(25, np.float32),
            weight=np.zeros(25, np.float32), additive=bool(a["additive"][row]),
        ))  # fmt: skip
    slow = lay.sample(sim.tick)
    assert slow is not None
    np.testing.assert_array_equal(slow.slots, fast.slots)
    np.testing.assert_allclose(slow.weight, fast.weight, atol=1e-12)
    counted = fast.weight > 0
    np.testing.assert_allclose(slow.expmap[counted], fast.expmap[counted], atol=1e-6)


def test_several_characters_share_sync_points(starter_db: MotionDB) -> None:
    sim, r = make(starter_db, "alice", "bob")
    res = r.submit(bml('<gesture id="g1" lexeme="BOW" posecast:character="alice"/>'
                       '<gesture id="g2" lexeme="BOW" posecast:character="bob" '
                       'stroke="g1:stroke"/>'
                       '<head id="h1" lexeme="NOD" posecast:character="bob" '
                       'stroke="g1:stroke"/>', chars="alice bob"))  # fmt: skip
    assert res.accepted and not res.warnings
    assert {p.character_id for p in res.predictions} == {"alice", "bob"}
    events, _ = run(sim, 120)
    strokes = {(e.character_id, e.behavior_id): e.tick for e in events
               if isinstance(e, SyncEvent) and e.sync == "stroke"}  # fmt: skip
    assert strokes[("alice", "g1")] == strokes[("bob", "g2")] == strokes[("bob", "h1")]
    assert ("alice", "h1") not in strokes


def test_posture_gaze_and_speech(starter_db: MotionDB) -> None:
    sim, r = make(starter_db, "alice", "bob")
    r.set_point("door", (-3.0, 1.6, 2.0))
    slot = sim.get("alice").slot
    res = r.submit(bml(
        '<postureShift id="ps"><stance type="STANDING"/><pose part="LEGS" '
        'lexeme="LEAN_LEFT"/></postureShift>'
        '<posture id="em" start="0.1"><pose lexeme="DEJECTED"/></posture>'
        '<gazeShift id="z1" target="door" influence="SHOULDER"/>'
        '<speech id="s1"><text>Hello there, <sync id="w1"/>general Kenobi.</text></speech>'
        '<gesture id="g1" lexeme="BEAT" stroke="s1:w1"/>'))  # fmt: skip
    assert res.accepted and not res.warnings
    t = res.predictions[0].behaviors
    assert t["s1"]["w1"] == pytest.approx(len("Hello there, ") / 14.0)
    assert t["g1"]["stroke"] == pytest.approx(t["s1"]["w1"])
    run(sim, 20)
    # the idle engine is shifting its weight onto the left foot
    assert int(sim.db.clip_to[int(sim.crowd.cur.clip[slot])]) == int(Posture.LEFT)
    assert sim.crowd.emotion_target[slot][0] < -0.3  # dejected = sad
    ov, _ = r(sim, sim.tick)
    assert ov is not None
    g, _ = _fk(ov.expmap[0])
    face = R.quat_rotate(g[sim.db.skeleton.index["skullbase"]], np.array([0.0, 0.0, 1.0]))
    assert face[0] < -0.2  # turned toward the door on its right (-X)
    run(sim, 140)  # the posture is over and restored; the gaze shift lasts
    assert abs(sim.crowd.emotion_target[slot][0]) < 1e-9
    ov, _ = r(sim, sim.tick)
    assert ov is not None and ov.weight[0].max() > 0.5
    first = r._persistent["alice"]
    r.submit(bml('<gazeShift id="z2" target="bob"/>', "b2"))  # replaces the lasting gaze
    run(sim, 30)
    assert r._persistent["alice"] != first and not r.layers.a["used"][first]


def test_emotion_blends_takes_and_pointing_aims(starter_db: MotionDB) -> None:
    sim, r = make(starter_db, "alice", "bob")
    lx = r.lexicon
    happy = next(g for g in lx.gestures if g.lexeme == "beat" and g.style == "happy")
    normal = next(g for g in lx.gestures if g.lexeme == "beat" and g.style == "normal")
    e = 0.5 * np.array(happy.emotion)
    sim.set_emotion("alice", float(e[0]), float(e[1]), immediate=True)
    r.set_point("lamp", (5.0, 1.2, 1.0))  # to alice's left (+X), ahead
    res = r.submit(
        bml(
            '<gesture id="g1" lexeme="beat" posecast:character="alice"/>'
            '<pointing id="p1" target="lamp" posecast:character="bob" '
            'posecast:upperWeight="1" posecast:filter="off"/>',
            chars="alice bob",
        )
    )
    assert res.accepted and not res.warnings
    rows = np.flatnonzero(r.layers.a["used"])
    slot_a = sim.get("alice").slot
    row = int(rows[r.layers.a["slot"][rows] == slot_a][0])
    assert r.layers.a["alpha"][row] == pytest.approx(0.5, abs=1e-6)
    # natural timing halfway between the neutral and the happy take
    t = res.predictions[0].behaviors["g1"]
    assert t["stroke"] - t["start"] == pytest.approx(0.5 * (normal.sync[3] + happy.sync[3]))
    p = next(pp for pp in res.predictions if pp.character_id == "bob").behaviors["p1"]
    run(sim, int(p["stroke"] * 30) + 1)
    ov, _ = r(sim, sim.tick)
    assert ov is not None
    i = list(ov.slots).index(sim.get("bob").slot)
    _, pos = _fk(ov.expmap[i])
    sk = sim.db.skeleton.index
    arm = pos[sk["l_radiocarpal"]] - pos[sk["l_shoulder"]]
    (bx, _, bz), _ = sim.placement("bob")
    want = np.array([5.0 - bx, 1.2, 1.0 - bz]) - (pos[sk["l_shoulder"]] + [0, 0.95, 0])
    cos = arm @ want / np.linalg.norm(arm) / np.linalg.norm(want)
    assert np.degrees(np.arccos(cos)) < 12.0  # the left arm points at the lamp


def test_combined_gestures_keep_their_own_arms(starter_db: MotionDB) -> None:
    """A right-hand beat (a database clip that holds the left arm at rest) and a
    left-hand procedural wave together: each arm follows its own gesture; a mirrored
    unfiltered gesture drives the mirrored joints."""
    sim, r = make(starter_db)
    r.submit(bml('<gesture id="g1" lexeme="beat" posecast:style="normal"/>'
                 '<gesture id="g2" lexeme="wave" posecast:source="procedural" '
                 'mode="LEFT_HAND" posecast:filter="off"/>'))  # fmt: skip
    run(sim, 27)
    ov, _ = r(sim, sim.tick)
    assert ov is not None
    sk = sim.db.skeleton.index
    rows = np.flatnonzero(r.layers.a["used"])
    x = r.layers.poses(rows, float(sim.tick))
    wave = int(np.flatnonzero(r.layers.a["op"][rows] == 1)[0])  # the mirrored row
    w_wave = r.layers.a["w"][rows[wave]]
    assert w_wave[sk["l_shoulder"]] > 0 and w_wave[sk["r_shoulder"]] == 0
    beat = 1 - wave
    g = ov.expmap[0]
    for j, src in (("l_elbow", wave), ("r_elbow", beat)):
        mine = np.linalg.norm(g[sk[j]] - x[src, sk[j]])
        other = np.linalg.norm(g[sk[j]] - x[1 - src, sk[j]])
        assert mine < 0.2 * other, j  # within a fifth of the way to the other gesture's


def test_realizer_from_a_database_attaches_on_the_first_tick(starter_db: MotionDB) -> None:
    sim = Simulation(starter_db, library=shared(starter_db)[0])
    sim.add_character("solo")
    r = Realizer(starter_db, lexicon=shared(starter_db)[1])
    with pytest.raises(RuntimeError, match="has no simulation"):
        r.submit(bml('<gesture id="g1" lexeme="BEAT"/>', chars="solo"))
    sim.layers.append(r)
    sim.step()
    res = r.submit(bml('<gesture id="g1" lexeme="BEAT"/>', chars=""))  # the only character
    assert res.accepted and res.predictions[0].character_id == "solo"
    assert any(e["lexeme"] == "wave" for e in r.lexicon_entries())
    other = Simulation(starter_db)
    with pytest.raises(ValueError, match="not the realizer's"):
        Realizer(build_starter_database()).attach(other)


def _fk(expmap: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from posecast.engine.core.kinematics import fk_canonical

    q = R.quat_from_expmap(np.asarray(expmap, np.float64))
    q[0] = [1.0, 0.0, 0.0, 0.0]
    return fk_canonical(np.zeros(3), q)


# --------------------------------------------------------------------------- real data
@pytest.fixture(scope="module")
def real(mocap_db: Path) -> MotionDB:
    return load_database(mocap_db)


def _force_take(r: Realizer, i: int) -> None:
    """Make the realizer's next gesture choice pick lexicon entry ``i`` (the take is
    ``rng.integers(1 << 30)`` modulo the number of takes of its style)."""
    g = r.lexicon.gestures[i]
    for _ in range(256):
        state = r.rng.bit_generator.state
        v = int(r.rng.integers(1 << 30))
        r.rng.bit_generator.state = state
        if r.lexicon.select(g.lexeme, style=g.style, source=g.source, variant=v).a == i:
            return
        r.rng.integers(1 << 30)
    raise AssertionError(f"cannot make the realizer pick {g.name}")


def _stroke_offsets(db: MotionDB, t_stroke: float, weight: float, seed: int = 3
                    ) -> tuple[list[float], list[float]]:  # fmt: skip
    """Every take of the lexicon asked to stroke at ``t_stroke`` s, one per character, over
    idle at ``upperWeight=weight``, after 30 ticks of idle.

    The measure: the output's effector speed (``gesture.effector_speed``: the performed
    mode's wrist(s), or the face, relative to the pelvis) over the ticks of the scheduled
    stroke phase (strokeStart to strokeEnd, as predicted), within it the stroke's own
    window (``realizer.stroke_window``: with several strokes, up to the speed minima
    towards its neighbours); the realized stroke is that window's fastest tick. Returns
    per take (lexicon order) the realized minus the asked stroke tick, and the idle's own
    share of that speed: ``(1 - weight)`` times the idle-only twin's largest effector
    speed in the window over the output's stroke speed (idle motion that fast can move
    the peak however the gesture is timed).
    """
    lib, lexicon = shared(db)
    gestures = lexicon.gestures
    sims = [Simulation(db, seed=seed, library=lib) for _ in range(2)]
    for sim in sims:
        for i in range(len(gestures)):
            sim.add_character(f"c{i}", position=(1.5 * (i % 10), 0.0, 1.5 * (i // 10)))
        for _ in range(30):
            sim.step()
    sim, twin = sims
    r = Realizer(sim, lexicon=lexicon)
    sim.layers.append(r)
    rate = sim.tick_rate
    t0 = sim.tick + 1
    for i, g in enumerate(gestures):
        _force_take(r, i)
        res = r.submit(bml(f'<gesture id="g1" lexeme="{g.lexeme}" stroke="{t_stroke}" '
                           f'posecast:source="{g.source}" posecast:style="{g.style}" '
                           f'posecast:upperWeight="{weight}"/>', f"b{i}", f"c{i}"))  # fmt: skip
        assert res.accepted and not res.warnings, (g.name, res.warnings)
        assert res.predictions[0].behaviors["g1"]["stroke"] == pytest.approx(t_stroke)
    end = max(r.schedule_of(f"b{i}")["g1"]["end"] for i in range(len(gestures)))
    n = int(end * rate) + 2
    out = np.stack([sim.step().poses.expmap for _ in range(n)]).astype(np.float64)
    idle = np.stack([twin.step().poses.expmap for _ in range(n)]).astype(np.float64)
    offsets, shares = [], []
    for i, g in enumerate(gestures):
        times = r.schedule_of(f"b{i}")["g1"]
        strokes = np.array([t for k, t in times.items()
                            if k == "stroke" or k.startswith("stroke:")]) * rate  # fmt: skip
        lo = int(np.ceil(times["strokeStart"] * rate - 1e-6))  # out[k] is tick t0 + k
        hi = int(np.floor(times["strokeEnd"] * rate + 1e-6))
        ticks = np.arange(lo, hi + 1, dtype=np.float64)
        v = effector_speed(out[lo : hi + 1, i], rate, g.mode)
        a, b = stroke_window(v, ticks, t_stroke * rate, strokes)
        k = a + int(np.argmax(v[a:b]))
        offsets.append(float(ticks[k] - t_stroke * rate))
        vi = effector_speed(idle[lo : hi + 1, i], rate, g.mode)[a:b]
        shares.append(float((1.0 - weight) * vi.max() / v[k]))
    assert t0 == 31
    return offsets, shares


def test_strokes_land_within_one_tick(real: MotionDB) -> None:
    """Issue 4: asked to stroke at t, a gesture's hand-speed peak in its stroke phase is
    within a tick of t (measure: ``_stroke_offsets``), for every take of every lexeme
    (each motion-capture style, the procedural gestures), at a tick (1.7 s) and between
    two (2.45 s: the best possible is half a tick). The layer alone (upperWeight 1): all
    of them. Over idle at the default 75%, where the idle's own arm motion and posture
    move the hands too, all procedural gestures and at least 95% of the takes; the rest
    (recorded strokes with broad, flat speed lobes, idle moving fast) are printed."""
    gestures = shared(real)[1].gestures
    report = []
    for t_stroke in (1.7, 2.45):
        alone, _ = _stroke_offsets(real, t_stroke, 1.0)
        bad = [(g.name, o) for g, o in zip(gestures, alone, strict=True) if abs(o) > 1.0]
        assert not bad, (t_stroke, bad)
        over, share = _stroke_offsets(real, t_stroke, 0.75)
        late = [(g.name, o, round(s, 2)) for g, o, s in zip(gestures, over, share, strict=True)
                if abs(o) > 1.0]  # fmt: skip
        assert not [x for x in late if x[0].startswith("procedural/")], late
        assert len(late) <= 0.05 * len(gestures), late
        worst = max(abs(o) for o in alone)
        report.append(f"t={t_stroke}: layer alone worst {worst:.1f} ticks; over idle "
                      f"{len(gestures) - len(late)}/{len(gestures)} within a tick, the others "
                      f"(take, ticks, idle share) {late}")  # fmt: skip
        by_lexeme: dict[str, list[float]] = {}
        for g, o in zip(gestures, over, strict=True):
            by_lexeme.setdefault(g.lexeme, []).append(abs(o))
        report.append("  over idle, worst per lexeme: " + ", ".join(
            f"{k} {max(v):.1f}" for k, v in sorted(by_lexeme.items())))  # fmt: skip
    print("\nstroke offsets (realized - asked hand-speed peak, ticks):\n" + "\n".join(report))


def test_strokes_submitted_together_are_aligned_as_one_at_a_time(
    real: MotionDB, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The stroke alignment runs at the next tick for every block submitted since the
    last, in one batch over rows of different gestures and stroke-phase lengths: the
    knots it gives equal those of aligning each block alone, and a row that is gone
    before the tick (its character removed) is not aligned (its row is reused)."""
    lexemes = ["beat", "bye", "byebye", "guide", "call"]  # several need a move here
    chars = [f"c{i}" for i in range(len(lexemes))]
    knots = []
    for one_at_a_time in (False, True):
        sim, r = make(real, *chars, "gone", seed=4)
        run(sim, 20)
        for i, (c, lx) in enumerate(zip(chars, lexemes, strict=True)):
            res = r.submit(bml(f'<gesture id="g1" lexeme="{lx}" stroke="1.2"/>', f"b{i}", c))
            assert res.accepted, res.warnings
            if one_at_a_time:
                r._align_strokes()
        before = r.layers.a["kt"].copy()
        used = np.flatnonzero(r.layers.a["used"])
        assert used.size == len(lexemes)
        run(sim, 1)
        moved = np.flatnonzero((r.layers.a["kt"] != before).any(axis=1))
        assert (moved.size == 0) == one_at_a_time  # batched: moved at the tick
        knots.append(r.layers.a["kt"][used].copy())
    np.testing.assert_allclose(knots[0], knots[1], rtol=0, atol=1e-9)
    # a pending row whose character leaves before the tick is dropped, not aligned
    import posecast.engine.gesture.realizer as realizer_module

    measured: list[int] = []
    real_speed = realizer_module.segment_speed

    def recording(*args: Any, **kw: Any) -> Any:
        measured.append(len(args[3]))  # the number of rows in the batch
        return real_speed(*args, **kw)

    monkeypatch.setattr(realizer_module, "segment_speed", recording)
    r.submit(bml('<gesture id="g1" lexeme="beat" stroke="1.2"/>', "late", "gone"))
    sim.remove_character("gone")
    run(sim, 1)
    assert measured == [] and not r._pending_align
    r.submit(bml('<gesture id="g1" lexeme="beat" stroke="1.2"/>', "late2", "c0"))
    run(sim, 1)
    assert measured and measured[0] == 1  # the recorder sees a batch when there is one


def test_a_character_replaced_between_ticks_gets_none_of_the_old_ones_motion(
    starter_db: MotionDB,
) -> None:
    """A character removed and another added before the next tick (the same number of
    characters; the newcomer takes the freed slot, or even the same id): the old
    character's rows and feedback are dropped, none of its gesture plays on the newcomer."""
    for new_id in ("bob", "alice"):
        sim, r = make(starter_db, "alice", "carol")
        res = r.submit(bml('<gesture id="g1" lexeme="wave" posecast:source="starter"/>',
                           "b1", "alice"))  # fmt: skip
        assert res.accepted
        run(sim, 10)
        slot = sim.get("alice").slot
        assert r.layers.num_rows == 1
        sim.remove_character("alice")
        sim.add_character(new_id)
        assert sim.get(new_id).slot == slot
        events, _ = run(sim, 60)
        assert r.layers.num_rows == 0
        assert not [e for e in events if getattr(e, "character_id", None) == new_id], new_id
        assert r.active_blocks(new_id) == []


def test_an_event_that_raises_loses_none_of_the_others(starter_db: MotionDB) -> None:
    """A failing event handler (here a posture restore) raises out of the realizer; the
    simulation isolates it (a ``layer`` fault, the crowd idles that tick) and the events
    due after it in the same tick still fire, at the next tick."""
    sim, r = make(starter_db, "alice")
    seen: list[int] = []

    def boom(tick: int) -> None:
        raise RuntimeError("restore failed")

    r._push(sim.tick + 1, -1, 0.0, 0, ("restore", boom))
    r._push(sim.tick + 1, -1, 0.0, 1, ("restore", seen.append))
    res = sim.step()
    assert [f.kind for f in res.faults] == ["layer"] and "restore failed" in res.faults[0].detail
    assert not seen
    run(sim, 1)
    assert len(seen) == 1


def test_a_request_changes_the_next_tick(real: MotionDB) -> None:
    """Issue 7: a block submitted between ticks k and k + 1 starts at k + 1, and the pose
    at k + 1 already differs from a twin simulation's without it (the fade-in rises from
    the request, so its first tick carries the gesture); the lower body stays identical."""
    for lexeme, source in (("guide", "mocap"), ("BEAT", "procedural"), ("bow", "mocap")):
        (a, ra), (b, _) = make(real, seed=4), make(real, seed=4)
        run(a, 20)
        run(b, 20)
        res = ra.submit(bml(f'<gesture id="g1" lexeme="{lexeme}" '
                            f'posecast:source="{source}"/>'))  # fmt: skip
        assert res.accepted and res.start_tick == 21
        x, y = a.step(), b.step()
        assert x.tick == 21 and any(isinstance(e, BlockEvent) and e.kind == "start"
                                    for e in x.events)  # fmt: skip
        diff = np.abs(x.poses.expmap[0, UPPER_INDEX] - y.poses.expmap[0, UPPER_INDEX]).max()
        assert diff > 1e-6, (lexeme, diff)
        np.testing.assert_array_equal(x.poses.rotations[0, LOWER_MASK],
                                      y.poses.rotations[0, LOWER_MASK])  # fmt: skip
        # and it is a fade, not a jump: the first tick's change is small
        assert diff < 0.05, (lexeme, diff)


def test_gesture_over_idle_keeps_the_lower_body(real: MotionDB) -> None:
    """Same seed, with and without gestures: the root, the legs and the feet are
    identical (lower-body weight 0; foot IK runs after the blend), the upper body not."""
    plain = Simulation(real, seed=5, library=shared(real)[0])
    plain.add_character("alice")
    sim, r = make(real, seed=5)
    r.submit(
        bml(
            '<gesture id="g1" lexeme="guide"/><gesture id="g2" lexeme="BEAT" '
            'start="g1:end"/><head id="h1" lexeme="NOD" repetition="2" start="1.0"/>'
            '<gaze id="z1" target="1,0,1" influence="WAIST" start="2.0"/>'
        )
    )
    _, a = run(plain, 200)
    _, b = run(sim, 200)
    upper = 0.0
    for pa, pb in zip(a, b, strict=True):
        np.testing.assert_array_equal(pa.root_pos, pb.root_pos)
        np.testing.assert_array_equal(pa.rotations[:, LOWER_MASK], pb.rotations[:, LOWER_MASK])
        np.testing.assert_array_equal(pa.feet, pb.feet)
        upper = max(upper, float(np.abs(pa.expmap[:, UPPER_INDEX] - pb.expmap[:, UPPER_INDEX]
                                        ).max()))  # fmt: skip
    assert upper > 0.3


def test_fades_do_not_pop(real: MotionDB) -> None:
    """Issue 3's measure at every fade (in, out, and an interruption): the largest
    per-frame joint rotation change there is at most 1.5 times the 99.9th percentile of
    per-frame change inside the source idle clips."""
    db = real
    ref = float(np.percentile(Q.source_steps(db), 99.9))
    ref_gesture = float(np.percentile(Q.source_steps(db, (ClipKind.GESTURE,)), 99.9))
    sim, r = make(db, seed=2)
    res = r.submit(bml('<gesture id="g1" lexeme="guide"/>'
                       '<gesture id="g2" lexeme="wave" start="g1:end+0.3"/>'
                       '<gesture id="g3" lexeme="bye" start="g2:end+0.3"/>'
                       '<head id="h1" lexeme="SHAKE" start="g2:stroke"/>', "b1"))  # fmt: skip
    _, poses = run(sim, 360)
    r.submit(bml('<gesture id="g1" lexeme="shrug"/>', "b2"))
    _, more = run(sim, 25)
    r.interrupt("b2")  # cut in the middle of its stroke
    _, rest = run(sim, 30)
    allp = poses + more + rest
    rot = np.stack([p.rotations[0] for p in allp]).astype(np.float64)
    change = np.asarray(R.quat_angle(rot[1:], rot[:-1]).max(axis=-1))  # change[i]: i -> i+1
    fade = 15  # ticks (0.5 s)
    edges = [t for b in res.predictions[0].behaviors.values()
             for t in (b["start"], b["end"])]  # fmt: skip
    ticks = [round(t * 30) for t in edges] + [360, 385]  # b2's start and its interruption
    near = np.zeros(change.size, bool)
    for k in ticks:  # poses index k is tick k + 1
        near[max(k - 2, 0) : min(k + fade + 2, change.size)] = True
        near[max(k - fade - 2, 0) : min(k + 2, change.size)] = True
    worst = float(change[near].max())
    print(f"\nlargest per-frame joint change around {len(ticks)} fades: {np.degrees(worst):.2f} "
          f"deg; 99.9th percentile inside source idle clips {np.degrees(ref):.2f} deg "
          f"(ratio {worst / ref:.2f}), inside gesture clips {np.degrees(ref_gesture):.2f} deg; "
          f"whole run {np.degrees(change.max()):.2f} deg")  # fmt: skip
    assert near.sum() > 100
    assert worst <= 1.5 * ref


# --------------------------------------------------------------------------- offline tool
def test_posecast_realize_writes_bvh_and_feedback(tmp_path: Path) -> None:
    import json

    from posecast.cli import main
    from posecast.formats.bvh import read_bvh

    (tmp_path / "a.xml").write_text(
        f'<bml {NS} id="b1" characterId="alice bob"><gesture id="g1" lexeme="BOW" '
        'stroke="1.0"/><head id="h1" lexeme="NOD" posecast:character="bob" '
        'stroke="g1:stroke"/><locomotion id="f1" target="door"/></bml>'
    )
    (tmp_path / "b.json").write_text(json.dumps(
        {"id": "b2", "characterId": "alice", "composition": "APPEND",
         "behaviors": [{"type": "gesture", "id": "g1", "lexeme": "wave"}]}))  # fmt: skip
    fb = tmp_path / "fb.jsonl"
    rc = main(
        [
            "realize",
            "--database",
            "starter",
            "--bml",
            str(tmp_path / "a.xml"),
            "--bml",
            str(tmp_path / "b.json"),
            "--seed",
            "3",
            "--bvh-out",
            str(tmp_path / "bvh"),
            "--feedback-out",
            str(fb),
        ]
    )
    assert rc == 0
    events = [json.loads(line) for line in fb.read_text().splitlines()]
    kinds = [e["feedback"] for e in events]
    assert kinds.count("predictionFeedback") == 3 and "warningFeedback" in kinds
    strokes = {(e["characterId"], e["behaviorId"]): e["tick"] for e in events
               if e["feedback"] == "syncPointProgress" and e["sync"] == "stroke"
               and e["blockId"] == "b1"}  # fmt: skip
    assert strokes[("alice", "g1")] == strokes[("bob", "g1")] == strokes[("bob", "h1")] == 31
    ends = [e for e in events if e["feedback"] == "blockProgress" and e["kind"] == "end"]
    assert [e["blockId"] for e in ends] == ["b1", "b1", "b2"]
    for c in ("alice", "bob"):
        m = read_bvh(tmp_path / "bvh" / f"{c}.bvh")
        assert m.names[0] == "humanoid_root" and m.num_joints == 25
        assert m.num_frames == events[-1]["tick"] + 30  # one second after the last end
    assert main(["realize", "--bml", str(tmp_path / "missing.xml")]) == 2
    (tmp_path / "bad.xml").write_text("<bml id='x'><gesture/></bml>")
    assert main(["realize", "--bml", str(tmp_path / "bad.xml")]) == 2

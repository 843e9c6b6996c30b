"""BML 1.0 scheduling documents written for issue 16, and a scorer over them.

Each ``Doc`` is one or more blocks (submitted at given times on a fresh simulation of the
starter database), the outcome BML 1.0 asks for each block (accepted / rejected), the
behaviours that must be dropped with a warning, and the *required times*: relations
between sync points (``==``, ``<=``, ``>=``, with offsets) or to a time after a block's
start, as the document's constraints ask. ``score`` runs every document through the
realizer and measures, from the feedback it sends (the ticks of ``syncPointProgress``),
how many blocks were accepted / rejected / crashed, how many required times were met
within one tick, whether every feedback message passes the strict BML 1.0 reader
(``bml_feedback_reader``), whether every reported sync point is one of its block's
prediction, and whether anything was reported before its block started.

``python tests/bml_suite.py`` prints the figures (with ``PYTHONPATH`` set as for the
tests; point it at another checkout's ``server`` to score that one).
"""

from __future__ import annotations

import math
import re
import sys
import traceback
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bml_feedback_reader import FeedbackInvalid, read_feedback

NS = 'xmlns="http://www.bml-initiative.org/bml/bml-1.0"'
RATE = 30.0


def B(bid: str, body: str, extra: str = "", chars: str = "alice") -> str:
    return f'<bml {NS} id="{bid}" characterId="{chars}" {extra}>{body}</bml>'


SPEECH = ('<speech id="speech1"><text><sync id="tm1"/>Hello there, <sync id="tm2"/>how are '
          'you <sync id="tm3"/>today?</text></speech>')  # fmt: skip
SPEECH_AT_0 = SPEECH.replace('<speech id="speech1">', '<speech id="speech1" start="0">')


@dataclass
class Doc:
    """One test document.

    Attributes:
        name: what it tests.
        cls: the class of issue 16 (shift, early, self, badref, feedback, scene, exact).
        blocks: ``(submit time, BML XML)`` in submission order.
        expect: required times: ``(lhs, op, rhs)`` with ``lhs`` ``"block:beh:sync"``,
            ``op`` one of ``==``, ``<=``, ``>=`` and ``rhs`` either such a sync point
            with an optional ``+s`` / ``-s`` offset, or a number of seconds after the
            block's start.
        outcome: per block "accepted" or "rejected".
        dropped: ``"block:beh"`` that must be warned about and not performed.
        points: named scene points for the realizer.
        chars: the characters of the simulation.
    """

    name: str
    cls: str
    blocks: list[tuple[float, str]]
    expect: list[tuple[str, str, str | float]] = field(default_factory=list)
    outcome: tuple[str, ...] = ("accepted",)
    dropped: tuple[str, ...] = ()
    points: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    chars: tuple[str, ...] = ("alice",)


def _one(name: str, cls: str, body: str, expect: list[Any], **kw: Any) -> Doc:
    extra = kw.pop("extra", "")
    at = kw.pop("at", 0.0)
    return Doc(name, cls, [(at, B("bml1", body, extra))], expect, **kw)


DOCS: list[Doc] = [
    # ---------------------------------------------------------------- 1. time shift
    _one("gesture stroke on the speech's first mark", "shift",
         SPEECH + '<gesture id="g1" lexeme="BEAT" stroke="speech1:tm1"/>',
         [("bml1:g1:stroke", "==", "bml1:speech1:tm1")]),
    _one("head ends where the speech starts", "shift",
         SPEECH + '<head id="h1" lexeme="NOD" end="speech1:start"/>',
         [("bml1:h1:end", "==", "bml1:speech1:start")]),
    _one("wave (long preparation) on the second mark", "shift",
         SPEECH + '<gesture id="g1" lexeme="wave" stroke="speech1:tm2"/>',
         [("bml1:g1:stroke", "==", "bml1:speech1:tm2")]),
    _one("a chain reaching further back", "shift",
         SPEECH + '<gesture id="g1" lexeme="BEAT" stroke="speech1:tm1"/>'
         '<head id="h1" lexeme="NOD" stroke="g1:strokeStart-0.5"/>',
         [("bml1:g1:stroke", "==", "bml1:speech1:tm1"),
          ("bml1:h1:stroke", "==", "bml1:g1:strokeStart-0.5")]),
    _one("synchronize with the speech's start", "shift",
         SPEECH + '<gesture id="g1" lexeme="BEAT"/><constraint id="c1"><synchronize>'
         '<sync ref="speech1:start"/><sync ref="g1:stroke"/></synchronize></constraint>',
         [("bml1:g1:stroke", "==", "bml1:speech1:start")]),
    _one("before: the gesture ends before the speech starts", "shift",
         SPEECH + '<gesture id="g1" lexeme="BEAT"/><constraint id="c1"><before '
         'ref="speech1:start"><sync ref="g1:end"/></before></constraint>',
         [("bml1:g1:end", "<=", "bml1:speech1:start")]),
    _one("after, with a shifted group", "shift",
         SPEECH + '<gesture id="g1" lexeme="BEAT" stroke="speech1:tm1"/>'
         '<head id="h1" lexeme="NOD"/><constraint id="c1"><after ref="g1:end">'
         '<sync ref="h1:start"/></after></constraint>',
         [("bml1:g1:stroke", "==", "bml1:speech1:tm1"), ("bml1:h1:start", ">=", "bml1:g1:end")]),
    _one("an unrelated absolute time does not move", "shift",
         SPEECH + '<gesture id="g1" lexeme="BEAT" stroke="speech1:tm1"/>'
         '<gaze id="z1" target="1,0,1" start="0.5"/>',
         [("bml1:g1:stroke", "==", "bml1:speech1:tm1"), ("bml1:z1:start", "==", 0.5)]),
    _one("inside <required>", "shift",
         SPEECH + '<required><gesture id="g1" lexeme="BEAT" stroke="speech1:tm1"/></required>',
         [("bml1:g1:stroke", "==", "bml1:speech1:tm1")]),
    _one("speech pinned at 0: the gesture cannot fit and is dropped", "shift",
         SPEECH_AT_0 + '<gesture id="g1" lexeme="wave" stroke="speech1:tm1"/>'
         '<head id="h1" lexeme="NOD" start="1"/>',
         [("bml1:speech1:start", "==", 0.0), ("bml1:h1:start", "==", 1.0)],
         dropped=("bml1:g1",)),
    _one("speech pinned at 0, the gesture required: refused", "shift",
         SPEECH_AT_0 + '<required><gesture id="g1" lexeme="wave" stroke="speech1:tm1"/>'
         '</required>', [], outcome=("rejected",)),
    Doc("APPEND after a running block", "shift",
        [(0.0, B("bml1", '<gesture id="g0" lexeme="BEAT" stroke="1"/>')),
         (0.2, B("bml2", SPEECH + '<gesture id="g1" lexeme="BEAT" stroke="speech1:tm1"/>',
                 'composition="APPEND"'))],
        [("bml2:g1:stroke", "==", "bml2:speech1:tm1"), ("bml2:g1:start", ">=", "bml1:g0:end")],
        outcome=("accepted", "accepted")),
    Doc("REPLACE a running block", "shift",
        [(0.0, B("bml1", '<gesture id="g0" lexeme="wave"/>')),
         (0.5, B("bml2", SPEECH + '<head id="h1" lexeme="NOD" end="speech1:start"/>',
                 'composition="REPLACE"'))],
        [("bml2:h1:end", "==", "bml2:speech1:start")], outcome=("accepted", "accepted")),
    Doc("MERGE into a running crowd, later", "shift",
        [(0.0, B("bml1", '<gesture id="g0" lexeme="wave"/>')),
         (1.3, B("bml2", SPEECH + '<gesture id="g1" lexeme="BEAT" stroke="speech1:tm1"/>'))],
        [("bml2:g1:stroke", "==", "bml2:speech1:tm1")], outcome=("accepted", "accepted")),
    # ---------------------------------------------------------------- 2. early references
    _one("a reference before the block's start", "early",
         '<gesture id="g1" lexeme="BEAT"/><head id="h1" lexeme="NOD" start="g1:start-1"/>',
         [("bml1:h1:start", "==", "bml1:g1:start-1")]),
    _one("the same, g1 pinned at 0: h1 is dropped", "early",
         '<gesture id="g1" lexeme="BEAT" start="0"/><head id="h1" lexeme="NOD" '
         'start="g1:start-1"/>', [("bml1:g1:start", "==", 0.0)], dropped=("bml1:h1",)),
    Doc("submitted later in a running crowd", "early",
        [(0.0, B("bml0", '<gesture id="g0" lexeme="wave"/>')),
         (2.0, B("bml1", '<gesture id="g1" lexeme="BEAT"/><head id="h1" lexeme="NOD" '
                 'start="g1:start-1"/>'))],
        [("bml1:h1:start", "==", "bml1:g1:start-1")], outcome=("accepted", "accepted")),
    Doc("a reference to another block's past", "early",
        [(0.0, B("bml1", '<gesture id="g1" lexeme="BEAT"/>')),
         (1.0, B("bml2", '<head id="h1" lexeme="NOD" start="bml1:g1:start"/>'
                 '<gesture id="g2" lexeme="BEAT" start="0.5"/>'))],
        [("bml2:g2:start", "==", 0.5)], outcome=("accepted", "accepted"),
        dropped=("bml2:h1",)),
    _one("synchronize with an offset before the start", "early",
         '<gesture id="g1" lexeme="BEAT"/><head id="h1" lexeme="NOD"/><constraint id="c1">'
         '<synchronize ref="g1:start-2"><sync ref="h1:start"/></synchronize></constraint>',
         [("bml1:h1:start", "==", "bml1:g1:start-2")]),
    _one("early reference inside <required>", "early",
         '<gesture id="g1" lexeme="BEAT"/><required><head id="h1" lexeme="NOD" '
         'start="g1:start-1"/></required>', [("bml1:h1:start", "==", "bml1:g1:start-1")]),
    _one("early reference, g1 at 0, required: refused", "early",
         '<gesture id="g1" lexeme="BEAT" start="0"/><required><head id="h1" lexeme="NOD" '
         'start="g1:start-1"/></required>', [], outcome=("rejected",)),
    # ---------------------------------------------------------------- 3. self-references
    _one("end one second after its own start", "self",
         '<head id="shake1" lexeme="SHAKE" start="0" end="shake1:start+1"/>',
         [("bml1:shake1:end", "==", 1.0), ("bml1:shake1:start", "==", 0.0)]),
    _one("end after its own stroke", "self",
         '<gesture id="g1" lexeme="BEAT" stroke="1.0" end="g1:stroke+0.5"/>',
         [("bml1:g1:stroke", "==", 1.0), ("bml1:g1:end", "==", 1.5)]),
    _one("unpinned start, end two seconds later", "self",
         '<head id="h1" lexeme="NOD" end="h1:start+2"/>',
         [("bml1:h1:end", "==", "bml1:h1:start+2")]),
    _one("start one second before its own end", "self",
         '<gesture id="g1" lexeme="BEAT" start="g1:end-1"/>',
         [("bml1:g1:start", "==", "bml1:g1:end-1")]),
    _one("a wait lasting 1.5 s by a synchronize on itself", "self",
         '<wait id="w1" start="0.5"/><gesture id="g1" lexeme="BEAT" start="w1:end"/>'
         '<constraint id="c1"><synchronize><sync ref="w1:start"/><sync ref="w1:end-1.5"/>'
         '</synchronize></constraint>',
         [("bml1:w1:end", "==", 2.0), ("bml1:g1:start", "==", "bml1:w1:end")]),
    _one("self-reference in <required>", "self",
         '<required><head id="shake1" lexeme="SHAKE" start="0.5" end="shake1:start+1"/>'
         '</required>', [("bml1:shake1:end", "==", 1.5)]),
    _one("self-references in a cycle: dropped", "self",
         '<head id="h1" lexeme="NOD" start="h1:end-1" end="h1:start+1"/>'
         '<gesture id="g1" lexeme="BEAT" stroke="0.8"/>', [("bml1:g1:stroke", "==", 0.8)],
         dropped=("bml1:h1",)),
    # ---------------------------------------------------------------- 4. bad references
    _one("a sync point the speech does not have", "badref",
         SPEECH + '<gesture id="g1" lexeme="BEAT" start="speech1:unknown"/>'
         '<head id="h1" lexeme="NOD" stroke="speech1:tm2"/>',
         [("bml1:h1:stroke", "==", "bml1:speech1:tm2")], dropped=("bml1:g1",)),
    _one("the same inside <required>: refused", "badref",
         SPEECH + '<required><gesture id="g1" lexeme="BEAT" start="speech1:unknown"/>'
         '</required>', [], outcome=("rejected",)),
    _one("malformed reference nod1:relax:2: refused", "badref",
         '<head id="nod1" lexeme="NOD" repetition="2"/><speech id="speech1" '
         'start="nod1:relax:2"><text>Hi</text></speech>', [], outcome=("rejected",)),
    _one("a repetition the head does not have", "badref",
         '<head id="h1" lexeme="NOD" repetition="2"/><gesture id="g1" lexeme="BEAT" '
         'stroke="h1:stroke:3"/><gesture id="g2" lexeme="BEAT" start="h1:end"/>',
         [("bml1:g2:start", "==", "bml1:h1:end")], dropped=("bml1:g1",)),
    _one("a repeated stroke the pointing does not have", "badref",
         '<pointing id="p1" target="0,0.3,1"/><head id="h1" lexeme="NOD" '
         'stroke="p1:stroke:2"/><head id="h2" lexeme="SHAKE" start="p1:end"/>',
         [("bml1:h2:start", "==", "bml1:p1:end")], dropped=("bml1:h1",)),
    _one("a constraint member the behaviour does not have", "badref",
         '<gesture id="g1" lexeme="BEAT" stroke="1"/><head id="h1" lexeme="NOD"/>'
         '<constraint id="c1"><synchronize><sync ref="g1:stroke"/><sync ref="h1:stroke"/>'
         '<sync ref="g1:attackPeak"/></synchronize></constraint>',
         [("bml1:h1:stroke", "==", "bml1:g1:stroke")]),
    _one("a reference to a behaviour that cannot be created", "badref",
         '<gesture id="g1" lexeme="juggle"/><head id="h1" lexeme="NOD" stroke="g1:stroke"/>'
         '<gesture id="g2" lexeme="BEAT" stroke="1.2"/>', [("bml1:g2:stroke", "==", 1.2)],
         dropped=("bml1:g1",)),
    # ---------------------------------------------------------------- 5. feedback forms
    _one("every behaviour type in one prediction", "feedback",
         SPEECH + '<gesture id="g1" lexeme="BEAT" mode="LEFT_HAND" stroke="speech1:tm2"/>'
         '<head id="h1" lexeme="NOD" repetition="3" stroke="speech1:tm3"/>'
         '<pointing id="p1" target="0,0.3,1" mode="RIGHT_HAND" start="3"/>'
         '<gaze id="z1" target="0,0,1" start="0.2"/><gazeShift id="z2" target="1,0,1" start="4"/>'
         '<headDirectionShift id="hd" target="-1,0,1" start="5"/>'
         '<posture id="ps" start="0.1"><pose lexeme="DEJECTED"/></posture>'
         '<postureShift id="pz" start="1"><stance type="STANDING"/></postureShift>'
         '<wait id="w1" max-wait="0.5" start="2"/><faceLexeme id="f1" lexeme="smile" '
         'attackPeak="speech1:tm2"/><faceFacs id="f2" au="12" side="LEFT" start="1"/>'
         '<faceShift id="f3" lexeme="RAISE_BROWS" start="2"/><locomotion id="l1" target="door"/>',
         [("bml1:g1:stroke", "==", "bml1:speech1:tm2"), ("bml1:h1:stroke", "==",
                                                          "bml1:speech1:tm3"),
          ("bml1:p1:start", "==", 3.0), ("bml1:w1:end", "==", 2.5),
          ("bml1:f1:attackPeak", "==", "bml1:speech1:tm2"), ("bml1:f2:start", "==", 1.0)],
         dropped=("bml1:l1",)),
    _one("a required behaviour that cannot be created: refused", "feedback",
         '<gesture id="g1" lexeme="BEAT"/><required><gesture id="g2" lexeme="juggle"/>'
         '</required>', [], outcome=("rejected",)),
    _one("a required constraint that cannot be met: refused", "feedback",
         '<gesture id="g1" lexeme="BEAT" stroke="1"/><gesture id="g2" lexeme="BEAT" '
         'stroke="2"/><required><constraint id="c1"><before ref="g1:stroke"><sync '
         'ref="g2:stroke"/></before></constraint></required>', [], outcome=("rejected",)),
    # ---------------------------------------------------------------- 6. scene
    _one("gaze and pointing at named scene points", "scene",
         '<gaze id="z1" target="door" start="0.3"/><pointing id="p1" target="lamp" '
         'stroke="z1:ready"/>', [("bml1:p1:stroke", "==", "bml1:z1:ready"),
                                 ("bml1:z1:start", "==", 0.3)],
         points={"door": (-3.0, 1.6, 2.0), "lamp": (2.0, 1.0, 1.5)}),
    # ---------------------------------------------------------------- what already worked
    _one("absolute times and offsets", "exact",
         '<gesture id="g1" lexeme="BEAT" stroke="1.0"/><head id="h1" lexeme="NOD" '
         'stroke="g1:stroke+0.3"/>',
         [("bml1:g1:stroke", "==", 1.0), ("bml1:h1:stroke", "==", "bml1:g1:stroke+0.3")]),
    _one("speech marks with given times", "exact",
         '<speech id="s1"><text>Hello <sync id="w1" time="0.8"/>world</text></speech>'
         '<gesture id="g1" lexeme="BEAT" stroke="s1:w1" start="0"/>',
         [("bml1:g1:stroke", "==", 0.8), ("bml1:g1:start", "==", 0.0)]),
    _one("synchronize, before and after", "exact",
         '<gesture id="g1" lexeme="BEAT" stroke="2.5"/><head id="h1" lexeme="NOD"/>'
         '<gesture id="g2" lexeme="shrug"/><head id="h2" lexeme="SHAKE"/>'
         '<constraint id="c1"><synchronize ref="g1:stroke"><sync ref="h1:stroke"/>'
         '</synchronize><after ref="g1:end"><sync ref="g2:start"/></after>'
         '<before ref="g1:start"><sync ref="h2:end"/></before></constraint>',
         [("bml1:h1:stroke", "==", "bml1:g1:stroke"), ("bml1:g2:start", ">=", "bml1:g1:end"),
          ("bml1:h2:end", "<=", "bml1:g1:start")]),
    _one("wait", "exact",
         '<wait id="w1" max-wait="1.2"/><gesture id="g1" lexeme="BEAT" start="w1:end"/>',
         [("bml1:g1:start", "==", 1.2)]),
]  # fmt: skip


# --------------------------------------------------------------------------- the scorer
_REF = re.compile(r"^(?P<p>[^+\-]+?)(?P<off>[+-]\d+(?:\.\d+)?)?$")


@dataclass
class DocResult:
    name: str
    cls: str
    outcomes: list[str]  # per block: accepted / rejected / crashed
    expected: tuple[str, ...]
    met: int
    required: int
    failures: list[str]
    notes: list[str]  # why blocks were refused
    feedback: int  # messages
    invalid: list[str]  # strict-reader failures
    unpredicted: list[str]  # progress ids not in the block's prediction
    early: list[str]  # progress before its block's start
    dropped_ok: bool


def _world(db: Any, doc: Doc, shared: dict[str, Any]) -> tuple[Any, Any]:
    from posecast.engine.gesture.lexicon import Lexicon
    from posecast.engine.gesture.realizer import Realizer
    from posecast.engine.idle.library import build_library
    from posecast.engine.simulation import Simulation

    if "lib" not in shared:
        shared["lib"], shared["lexicon"] = build_library(db), Lexicon(db)
    sim = Simulation(db, seed=1, library=shared["lib"])
    for i, c in enumerate(doc.chars):
        sim.add_character(c, position=(1.5 * i, 0.0, 0.0))
    r = Realizer(sim, lexicon=shared["lexicon"])
    for name, pos in doc.points.items():
        r.set_point(name, pos)
    sim.layers.append(r)
    return sim, r


def run_doc(db: Any, doc: Doc, shared: dict[str, Any]) -> DocResult:
    """Realize one document and measure it (see the module docstring)."""
    from posecast.formats.bml import BMLError, parse_bml
    from posecast.formats.bmlfeedback import feedback_to_xml

    sim, r = _world(db, doc, shared)
    outcomes: list[str] = []
    events: list[Any] = []
    failures: list[str] = []
    notes: list[str] = []
    due = sorted(((round(t * RATE), i) for i, (t, _) in enumerate(doc.blocks)))
    outcomes = ["?"] * len(doc.blocks)
    end_tick = 0
    k = 0
    try:
        while sim.tick < 60 * RATE:
            while k < len(due) and due[k][0] <= sim.tick:
                i = due[k][1]
                k += 1
                try:
                    blk = parse_bml(doc.blocks[i][1])
                except BMLError as e:
                    outcomes[i] = "rejected"
                    notes.append(f"block {i} refused by the parser: {e}")
                    continue
                res = r.submit(blk)
                outcomes[i] = "accepted" if res.accepted else "rejected"
                if not res.accepted:
                    notes.append(f"block {i} refused: {res.warnings[-1].description}")
                for p in res.predictions:
                    end_tick = max(end_tick, math.ceil((p.global_end or 0) * RATE) + 2)
            if k == len(due) and sim.tick > end_tick:
                break
            events += sim.step().events
    except Exception as e:  # a crash is what the scorer counts
        outcomes = [o if o != "?" else "crashed" for o in outcomes]
        if "crashed" not in outcomes:
            outcomes[max(i for i, o in enumerate(outcomes) if o == "accepted")] = "crashed"
        failures.append("crash: " + "".join(traceback.format_exception_only(e)).strip())
    starts: dict[str, int] = {}
    ticks: dict[str, int] = {}
    predicted: dict[str, set[str]] = {}
    invalid: list[str] = []
    unpredicted: list[str] = []
    early: list[str] = []
    warned: set[str] = set()
    for ev in events:
        kind = type(ev).__name__
        try:
            read_feedback(feedback_to_xml(ev))
        except (FeedbackInvalid, ValueError) as e:
            invalid.append(f"{kind}: {e}")
        if kind == "BlockEvent" and ev.kind == "start":
            starts[ev.block_id] = ev.tick
        elif kind == "SyncEvent":
            ident = f"{ev.block_id}:{ev.behavior_id}:{ev.sync}"
            ticks.setdefault(ident, ev.tick)
            if ident not in predicted.get(ev.block_id, set()):
                unpredicted.append(ident)
            if ev.tick < starts.get(ev.block_id, -1) or ev.time < 0:
                early.append(ident)
        elif kind == "PredictionEvent":
            predicted.setdefault(ev.block_id, set()).update(
                f"{ev.block_id}:{b}:{s}" for b, syncs in ev.behaviors.items() for s in syncs
            )
        elif kind == "WarningEvent":
            warned.add(ev.id)
    met = 0

    def when(ref: str) -> float | None:
        m = _REF.match(ref)
        assert m is not None, ref
        t = ticks.get(m.group("p"))
        return None if t is None else t + float(m.group("off") or 0.0) * RATE

    for lhs, op, rhs in doc.expect:
        a = when(lhs)
        if isinstance(rhs, str):
            b = when(rhs)
        else:
            blk = lhs.split(":")[0]
            b = None if blk not in starts else starts[blk] + rhs * RATE
        ok = (
            a is not None
            and b is not None
            and (
                abs(a - b) <= 1.0 if op == "==" else (a <= b + 1.0 if op == "<=" else a >= b - 1.0)
            )
        )
        met += ok
        if not ok:
            failures.append(f"{lhs} {op} {rhs}: {a} vs {b} (ticks)")
    dropped_ok = all(d in warned and not any(t.startswith(d + ":") for t in ticks)
                     for d in doc.dropped)  # fmt: skip
    if not dropped_ok:
        failures.append(f"not dropped with a warning: {doc.dropped}")
    return DocResult(doc.name, doc.cls, outcomes, doc.outcome, met, len(doc.expect), failures,
                     notes, len(events), invalid, unpredicted, early, dropped_ok)  # fmt: skip


def score(db: Any, docs: Iterable[Doc] = DOCS) -> tuple[dict[str, Any], list[DocResult]]:
    """Run every document; the totals and the per-document results."""
    shared: dict[str, Any] = {}
    results = [run_doc(db, d, shared) for d in docs]
    blocks = [o for r in results for o in r.outcomes]
    totals = {
        "documents": len(results),
        "blocks": len(blocks),
        "accepted": blocks.count("accepted"),
        "rejected": blocks.count("rejected"),
        "crashed": blocks.count("crashed"),
        "outcome_as_expected": sum(list(r.outcomes) == list(r.expected) for r in results),
        "required_times": sum(r.required for r in results),
        "required_met": sum(r.met for r in results),
        "dropped_as_expected": sum(r.dropped_ok for r in results),
        "feedback_messages": sum(r.feedback for r in results),
        "feedback_invalid": sum(len(r.invalid) for r in results),
        "progress_not_predicted": sum(len(r.unpredicted) for r in results),
        "progress_before_start": sum(len(r.early) for r in results),
    }
    return totals, results


def main() -> None:
    from posecast.engine.database.synthetic import build_starter_database

    verbose = "-v" in sys.argv
    totals, results = score(build_starter_database())
    for r in results:
        bad = (r.failures or r.invalid or r.unpredicted or r.early
               or list(r.outcomes) != list(r.expected))  # fmt: skip
        print(f"{'FAIL' if bad else 'ok  '} [{r.cls}] {r.name}: {'/'.join(r.outcomes)}, "
              f"{r.met}/{r.required} times")  # fmt: skip
        for f in r.failures + r.invalid[:3] + r.unpredicted[:3] + r.early[:3]:
            print("       ", f[:160])
        for f in r.notes if verbose else ():
            print("        (", f[:150], ")")
    print({k: v for k, v in totals.items()})


if __name__ == "__main__":
    main()

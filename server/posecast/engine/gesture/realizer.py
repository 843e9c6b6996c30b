"""The BML realizer: blocks become timed gesture layers over the idle motion, and feedback.

Usage::

    realizer = Realizer(sim)                 # a Simulation (or a MotionDB: attach later)
    sim.layers.append(realizer)              # called every tick: (overlay, feedback events)
    result = realizer.submit(block)          # a parsed block (posecast.formats.bml)
    for ev in sim.step().events: ...         # BlockEvent, SyncEvent, WarningEvent, ...

What each behaviour does, and the ``posecast:`` overrides, are in ``behaviors``; the
interface types (what is read of a block, the feedback events) in ``core.feedback``; timing in
``schedule``; the per-tick sampling and blending (section 5) in ``layers``.

Anything the realizer cannot do becomes ``warningFeedback``, never an exception: the
parser's warnings are passed on, an unknown lexeme or target gives CANNOT_CREATE_BEHAVIOR
/ NO_SUCH_TARGET, timing that cannot be met IMPOSSIBLE_TO_SCHEDULE, a bad ``posecast:``
value CUSTOM_ATTRIBUTE_NOT_SUPPORTED (the default is used), an unknown character
NO_SUCH_TARGET.

Timing and composition
----------------------
A block starts at the next tick (or a later given one), and changes the pose there: a
behaviour's fade-in rises from the tick before its first (``layers``), and ends at its
start when the block leaves room before it (the clip holding its first frame), so the
fade adds no hand speed to an early stroke. Each gesture's stroke phase is aligned so that
its hand-speed peak over idle lands on the scheduled stroke (``Realizer._align_strokes``,
at the next tick, for every block submitted since the last one in one batch).
MERGE runs it alongside others; APPEND starts it after every unfinished block of its
characters has ended; REPLACE interrupts those blocks at its start (each of their layers
fades out over its fade time, their remaining sync points are not sent, their
blockProgress end is, with
``interrupted=True``, at the interruption; a block still waiting to start gets only that
end). ``schedule.solve`` places every sync point (its module docstring has the rules: the
time shift of groups that would start before the block, self-references, dropped
behaviours); a reference to another
block's behaviour (``bml1:g1:stroke``) uses that block's schedule (running, or among the
last ``HISTORY`` finished). A block whose ``<required>`` behaviour cannot be created or
scheduled (or loses a constraint), or whose required constraint is not met, is refused
(``accepted=False``, warnings only; a refused REPLACE interrupts nothing). A sync point is
reported at the first tick at or after its
scheduled time: ``time`` is that tick's time since the block's start, ``global_time`` the
engine time ``tick / tick_rate``, ``wall_time`` is left for the service to fill; repeated
strokes (``stroke:2``...) are scheduled but not reported (they are not in the prediction,
which names only the BML 1.0 sync points). Within a
tick: predictions and warnings of blocks submitted since the last tick come first, then
for each block blockProgress start, its sync points in time order, blockProgress end.

Several characters
------------------
A block with several ``characterIds`` is solved once and each behaviour plays on each
character (or on those its ``posecast:character`` names) at the same times, so two
characters bow on the same beat, or ``<head id="h1" lexeme="NOD"
posecast:character="bob" stroke="g1:stroke"/>`` with ``g1`` on Alice makes Bob nod at
her stroke: references keep the BML syntax, the character goes on the behaviour. Each
character gets its own feedback events (``character_id``). The natural timing comes from
the first character's choice of take; the others are time-warped onto it.

Per tick, Python runs only for events that are due (sync points, starts and ends of
behaviours); the motion of every running behaviour of every character is one batch of
array operations (``layers.GestureLayers.sample``).
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core import rotations as R
from posecast.engine.core.feedback import (
    BehaviorLike,
    BlockEvent,
    BlockLike,
    FeedbackEvent,
    PredictionEvent,
    SubmitResult,
    SyncEvent,
    SyncRefLike,
    WarningEvent,
)
from posecast.engine.core.skeleton import NUM_JOINTS, UPPER_MASK
from posecast.engine.database.motiondb import MotionDB
from posecast.engine.face import speech as face_speech
from posecast.engine.face.layers import LEXEME_LEVELS
from posecast.engine.gesture.behaviors import (
    BehaviorBuilder,
    FacePlan,
    Motion,
    Settings,
    Skip,
    parse_settings,
)
from posecast.engine.gesture.dependent import dependent_joint_mask, dependent_model
from posecast.engine.gesture.layers import GestureLayers, RowSpec
from posecast.engine.gesture.lexicon import (
    OP_MIRROR,
    OP_SYM_FROM_L,
    OP_SYM_FROM_R,
    Gesture,
    Lexicon,
    mode_joint_map,
    segment_speed,
    side_mask,
)
from posecast.engine.gesture.pcafilter import FilterSpec
from posecast.engine.gesture.procedural import KeyedGesture
from posecast.engine.gesture.schedule import Ref, Relation, Timing, solve
from posecast.engine.idle.crowd import Overlay
from posecast.engine.simulation import CharacterInfo, Simulation

# The interface types live in ``feedback``; re-exported here for callers of the realizer.
__all__ = [
    "FADE",
    "SPEECH_RATE",
    "UPPER_WEIGHT",
    "BlockEvent",
    "BlockLike",
    "FeedbackEvent",
    "PredictionEvent",
    "Realizer",
    "SubmitResult",
    "SyncEvent",
    "WarningEvent",
    "stroke_window",
]

#: Default per-request settings (section 5 of the paper).
UPPER_WEIGHT = 0.75
_DEPENDENT = dependent_joint_mask()
FADE = 0.5
#: Speaking rate for speech without mark times, characters per second.
SPEECH_RATE = 14.0
#: Finished blocks kept for references from later blocks.
HISTORY = 256
#: Stroke alignment (``Realizer._align_strokes``): moves of the stroke phase tried, and
#: the predicted peak's distance from the stroke's tick that needs none (ticks).
#: The longest a block may last by default, seconds (``posecast_protocol.limits``).
MAX_BLOCK_SECONDS = 600.0
STROKE_TRIES = 3
STROKE_TOLERANCE = 0.25


@dataclass
class _Plan:
    beh: BehaviorLike
    names: tuple[str, ...]
    natural: NDArray[np.float64]
    flexible: bool
    free: bool
    chars: list[str]
    settings: Settings
    motions: dict[str, Motion]  # per character (overlay behaviours only)
    actions: dict[str, list[tuple[str, Callable[[int], None]]]] = field(default_factory=dict)
    face: FacePlan | None = None  # faceLexeme, faceFacs, faceShift


@dataclass
class _Block:
    id: str
    chars: list[str]
    t0: int
    end_tick: int
    rows: list[int]
    times: dict[str, dict[str, float]]
    status: str = "pending"  # pending | running | done
    interrupted: bool = False
    restores: list[Callable[[int], None]] = field(default_factory=list)
    cancel_tick: int | None = None
    infos: dict[str, CharacterInfo] = field(default_factory=dict)  # the characters, as submitted
    face_rows: list[tuple[int, int]] = field(default_factory=list)  # sim.face.layers handles


class Realizer:
    """BML blocks -> gesture layers and feedback; a ``Simulation`` layer provider.

    Args:
        sim_or_db: the simulation to drive, or a database (``attach`` a simulation later,
            or let the first tick do it).
        lexicon: the gestures (default: the database's gestures plus the procedural ones).
        seed: seeds the choice among several takes of a gesture.
        upper_weight: default upper-body weight of a gesture over idle (0.75).
        fade: default fade-in and fade-out, seconds (0.5).
        filter: default dependent-joint estimator of keyed gestures (default
            ``FilterSpec(mode="regress")``: the learned model of ``dependent``, fitted on
            the database when the realizer is made; ``mode="scale"``: the paper's filter).
        filter_mocap: filter motion-capture gestures too (default: only procedural ones).
        speech_rate: characters per second for speech timing.
        pronunciations: word (lower case) -> ARPAbet phonemes for lip sync (e.g.
            ``posecast.formats.pronunciation.load_cmudict()``); words it lacks, or all
            without it, are spelled by rule (``face.speech.letter_to_sound``).
        max_block_seconds: the longest a block may last, start to end; a longer one is
            refused (``IMPOSSIBLE_TO_SCHEDULE``), so that one request cannot hold a
            character (and the realizer's memory) for days.
    """

    def __init__(
        self,
        sim_or_db: Simulation | MotionDB,
        *,
        lexicon: Lexicon | None = None,
        seed: int = 0,
        upper_weight: float = UPPER_WEIGHT,
        fade: float = FADE,
        filter: FilterSpec | None = None,
        filter_mocap: bool = False,
        speech_rate: float = SPEECH_RATE,
        pronunciations: Mapping[str, Sequence[str]] | None = None,
        max_block_seconds: float = MAX_BLOCK_SECONDS,
    ) -> None:
        if isinstance(sim_or_db, Simulation):
            self.sim: Simulation | None = sim_or_db
            db = sim_or_db.db
        else:
            self.sim = None
            db = sim_or_db
        if not 0.0 <= upper_weight <= 1.0:
            raise ValueError(f"upper_weight must lie in [0, 1], got {upper_weight}")
        if not (fade >= 0 and math.isfinite(fade)):
            raise ValueError(f"fade must be >= 0 seconds, got {fade}")
        if not speech_rate > 0:
            raise ValueError(f"speech_rate must be > 0, got {speech_rate}")
        if not (max_block_seconds > 0 and math.isfinite(max_block_seconds)):
            raise ValueError(f"max_block_seconds must be > 0, got {max_block_seconds}")
        self.max_block_seconds = float(max_block_seconds)
        self.db = db
        self.lexicon = lexicon if lexicon is not None else Lexicon(db)
        self.rng = np.random.default_rng(seed)
        self.upper_weight = float(upper_weight)
        self.fade = float(fade)
        self.filter = filter or FilterSpec(mode="regress")
        self.filter_mocap = bool(filter_mocap)
        self.speech_rate = float(speech_rate)
        self.pronunciations = pronunciations
        self.dependent = dependent_model(db)
        self.layers = GestureLayers(db.pca_upper, dependent=self.dependent)
        self._offsets = [self.layers.bank.add(g.expmap, static=True)
                         for g in self.lexicon.gestures]  # fmt: skip
        self._gesture_ids = {id(g): i for i, g in enumerate(self.lexicon.gestures)}
        self.points: dict[str, tuple[float, float, float]] = {}
        self._blocks: dict[str, _Block] = {}
        self._history: dict[str, _Block] = {}
        # events by tick, (rank, time, sync rank, sequence, payload), and a heap of those ticks;
        # within a tick they fire in that order (status, block start, sync points, end)
        self._due: dict[int, list[tuple[int, float, int, int, tuple[str, Any]]]] = {}
        self._ticks: list[int] = []
        self._seq = 0
        self._outbox: list[FeedbackEvent] = []
        self._persistent: dict[str, int] = {}  # character -> its lasting gaze row
        self._row_block: dict[int, str] = {}
        self._roster = -1  # the simulation's roster_version at the last check
        self._row_char: dict[int, CharacterInfo] = {}  # row -> the character it plays on
        self._builder: BehaviorBuilder | None = None
        self._pending_align: list[tuple[int, Motion, int]] = []  # (row, motion, slot)

    # ------------------------------------------------------------------ public API
    def attach(self, sim: Simulation) -> None:
        """Drive ``sim`` (its database must be the one the realizer was built on)."""
        if sim.db is not self.db:
            raise ValueError("the simulation's database is not the realizer's")
        self.sim = sim

    @property
    def tick_rate(self) -> float:
        return self._require_sim().tick_rate

    def lexicon_entries(self) -> list[dict[str, Any]]:
        """The gesture lexicon as plain data (``gesture.lexicon_entries``)."""
        return self.lexicon.entries()

    def set_point(self, name: str, position: Sequence[float]) -> None:
        """Name a point in the scene (metres, scene frame) for gaze and pointing targets."""
        p = tuple(float(v) for v in position)
        if len(p) != 3 or not all(math.isfinite(v) for v in p):
            raise ValueError(f"position must be 3 finite numbers, got {position!r}")
        if not name or any(c.isspace() for c in name) or "," in name:
            raise ValueError(f"point name {name!r} must be non-empty, without spaces or commas")
        self.points[name] = (p[0], p[1], p[2])

    def remove_point(self, name: str) -> None:
        self.points.pop(name, None)

    def active_blocks(self, char_id: str) -> list[str]:
        """Ids of the unfinished (pending or running) blocks of a character, by start."""
        bl = [b for b in self._blocks.values() if char_id in b.chars and b.status != "done"]
        return [b.id for b in sorted(bl, key=lambda b: (b.t0, b.id))]

    def schedule_of(self, block_id: str) -> dict[str, dict[str, float]]:
        """Scheduled times (seconds after the block's start) of a known block."""
        b = self._blocks.get(block_id) or self._history.get(block_id)
        if b is None:
            raise KeyError(f"no block {block_id!r}")
        return {k: dict(v) for k, v in b.times.items()}

    def snapshot(self) -> dict[str, NDArray[Any]]:
        """The state a restart needs to choose as this realizer would have: its generator
        (the choice among takes). Running blocks are not part of it: the service ends
        them (interrupted) before a snapshot that is meant to be resumed."""
        st = self.rng.bit_generator.state
        words = [int(st["state"]["state"]), int(st["state"]["inc"])]
        halves = [w >> s & 0xFFFFFFFFFFFFFFFF for w in words for s in (64, 0)]
        return {
            "rng": np.array(halves, np.uint64),
            "rng_extra": np.array([int(st["has_uint32"]), int(st["uinteger"])], np.uint64),
        }

    def restore(self, arrays: Mapping[str, NDArray[Any]]) -> None:
        """Take a :meth:`snapshot`'s generator state."""
        w = [int(v) for v in np.asarray(arrays["rng"]).tolist()]
        extra = [int(v) for v in np.asarray(arrays["rng_extra"]).tolist()]
        bg = np.random.PCG64()
        bg.state = {
            "bit_generator": "PCG64",
            "state": {"state": w[0] << 64 | w[1], "inc": w[2] << 64 | w[3]},
            "has_uint32": extra[0],
            "uinteger": extra[1],
        }
        self.rng = np.random.Generator(bg)
        self._builder = None  # it holds the old generator

    def interrupt(self, block_id: str, tick: int | None = None) -> bool:
        """Interrupt a pending or running block at ``tick`` (default the next tick).

        Its layers fade out over their fade time; its unreached sync points are not
        reported; blockProgress end (``interrupted=True``) is sent at ``tick``. Returns
        False if there is no such unfinished block.
        """
        b = self._blocks.get(block_id)
        if b is None or b.status == "done":
            return False
        sim = self._require_sim()
        t = sim.tick + 1 if tick is None else int(tick)
        self._interrupt(b, t)
        return True

    # ------------------------------------------------------------------ the tick
    def __call__(self, sim: Simulation, tick: int) -> tuple[Overlay | None, list[FeedbackEvent]]:
        """The layer provider: align new strokes, run due events, drop finished rows, sample
        the overlay."""
        if self.sim is None:
            self.attach(sim)
        events: list[FeedbackEvent] = list(self._outbox)
        self._outbox.clear()
        if sim.roster_version != self._roster:
            self._drop_missing_characters()
        if self._pending_align:
            self._align_strokes()
        while self._ticks and self._ticks[0] <= tick:
            due = heapq.heappop(self._ticks)
            bucket = self._due.pop(due, None)
            if bucket is None:
                continue
            bucket.sort()  # rank, time, sync rank, then the unique sequence number
            for i, (_, _, _, _, (kind, data)) in enumerate(bucket):
                try:
                    ev = self._fire(kind, data, due)
                except BaseException:
                    # the events after this one are not lost: they fire at the next call
                    rest = bucket[i + 1 :]
                    if rest:
                        if due not in self._due:
                            heapq.heappush(self._ticks, due)
                        self._due.setdefault(due, []).extend(rest)
                    raise
                if ev is not None:
                    events.append(ev)
        for r in self.layers.finished(tick):
            self._remove_row(int(r))
        return self.layers.sample(tick), events

    # ------------------------------------------------------------------ submission
    def submit(self, block: BlockLike, tick: int | None = None,
               character_id: str | None = None) -> SubmitResult:  # fmt: skip
        """Schedule a block (see the module docstring).

        Args:
            block: a parsed block.
            tick: its earliest start (default the next tick).
            character_id: the character when the block names none.

        Returns:
            ``SubmitResult``; never raises for a bad block (only if no simulation is
            attached: RuntimeError).
        """
        sim = self._require_sim()
        bid = str(block.id)
        chars = list(dict.fromkeys(block.character_ids)) or (
            [character_id] if character_id else [])  # fmt: skip
        warns: list[WarningEvent] = []

        def reject(msg: str, kind: str = "CANNOT_CREATE_BEHAVIOR") -> SubmitResult:
            w = WarningEvent(bid, kind, msg, chars[0] if len(chars) == 1 else None)
            self._outbox.append(w)
            return SubmitResult(bid, False, -1, [*warns, w], [])

        if not chars:
            if len(sim.characters) == 1:
                chars = list(sim.characters)
            else:
                return reject("the block names no character (characterId)", "NO_SUCH_TARGET")
        missing = [c for c in chars if c not in sim.characters]
        for c in missing:
            warns.append(WarningEvent(bid, "NO_SUCH_TARGET", f"no character {c!r}", c))
        chars = [c for c in chars if c in sim.characters]
        if not chars:
            self._outbox.extend(warns)
            return SubmitResult(bid, False, -1, warns, [])
        if bid in self._blocks and self._blocks[bid].status != "done":
            return reject(f"a block with id {bid!r} is still running", "PARSING_FAILURE")
        for c in chars:
            warns += [WarningEvent(w.id, str(w.type), w.message, c) for w in block.warnings]

        comp = str(block.composition).upper()
        t0 = sim.tick + 1 if tick is None else max(int(tick), sim.tick + 1)
        if comp == "APPEND":
            ends = [b.end_tick for b in self._blocks.values()
                    if b.status != "done" and set(b.chars) & set(chars)]  # fmt: skip
            t0 = max([t0, *(e + 1 for e in ends)])

        defaults = Settings(self.upper_weight, self.fade, None, self.filter,
                            np.zeros(NUM_JOINTS, bool))  # fmt: skip
        block_settings = parse_settings(block.attrs, defaults, bid, chars, warns)
        plans: list[_Plan] = []
        failed: list[str] = []  # what of <required> cannot be realized
        for beh in block.behaviors:
            try:
                plans.append(self._plan(beh, bid, chars, block_settings, warns))
            except Skip as e:
                for c in chars:
                    warns.append(WarningEvent(f"{bid}:{beh.id}", e.kind, str(e), c))
                if getattr(beh, "required", False):
                    failed.append(f"behaviour {beh.id} cannot be created ({e})")
        lost: set[str] = set()
        timings, relations = self._timings(block, plans, bid, t0, chars, warns, lost)
        sol = solve(timings, relations)
        for beh_id, msg in sol.warnings:
            ident = f"{bid}:{beh_id}" if beh_id else bid
            warns += [WarningEvent(ident, "IMPOSSIBLE_TO_SCHEDULE", msg, c) for c in chars]
        why = {b: m for b, m in sol.warnings}  # (the last word on each behaviour)
        for p in plans:
            if getattr(p.beh, "required", False):
                if p.beh.id not in sol.times:
                    failed.append(f"behaviour {p.beh.id} cannot be scheduled "
                                  f"({why.get(p.beh.id, 'see the warnings')})")  # fmt: skip
                elif p.beh.id in sol.unmet or p.beh.id in lost:
                    failed.append(f"behaviour {p.beh.id} cannot meet all its constraints")
        for k, rel in enumerate(relations):
            if rel.required and (k in sol.broken or f"#{k}" in lost):
                failed.append(f"constraint {rel.id or rel.kind} cannot be met")
        if failed:
            msg = ("required " + "; ".join(dict.fromkeys(failed)) +
                   ": the block is refused (BML 1.0 <required>)")  # fmt: skip
            warns += [WarningEvent(bid, "IMPOSSIBLE_TO_SCHEDULE", msg, c) for c in chars]
            self._outbox.extend(warns)
            return SubmitResult(bid, False, -1, warns, [])
        if not sol.end <= self.max_block_seconds:  # (NaN too)
            msg = (f"the block would last {sol.end:.6g} s, more than the "
                   f"{self.max_block_seconds:g} s a block may: the block is refused")  # fmt: skip
            warns += [WarningEvent(bid, "IMPOSSIBLE_TO_SCHEDULE", msg, c) for c in chars]
            self._outbox.extend(warns)
            return SubmitResult(bid, False, -1, warns, [])
        if comp == "REPLACE":  # (only once the block is accepted)
            for b in list(self._blocks.values()):
                if b.status != "done" and set(b.chars) & set(chars):
                    self._interrupt(b, t0)
        plans = [p for p in plans if p.beh.id in sol.times]
        rate = sim.tick_rate
        end_t = sol.end
        end_tick = t0 + math.ceil(end_t * rate - 1e-9)
        blk = _Block(
            bid, chars, t0, end_tick, [], sol.times, infos={c: sim.characters[c] for c in chars}
        )
        self._history.pop(bid, None)
        self._blocks[bid] = blk
        for p in plans:
            self._instantiate(p, blk, rate)
        types = {p.beh.id: str(p.beh.type) for p in plans}
        attrs = {p.beh.id: _prediction_attrs(p.beh) for p in plans}
        preds = []
        for c in chars:
            mine = {p.beh.id: {n: sol.times[p.beh.id][n] for n in p.names
                               if _reported(str(p.beh.type), n)}
                    for p in plans if c in p.chars}  # fmt: skip
            preds.append(PredictionEvent(bid, c, mine, {k: types[k] for k in mine},
                                         t0 / rate, t0 / rate + end_t,
                                         {k: attrs[k] for k in mine}))  # fmt: skip
        for c in chars:
            self._push(t0, 0, 0.0, 0, ("block", (bid, "start", c)))
            self._push(end_tick, 2, end_t, 0, ("block", (bid, "end", c)))
        self._push(t0, -1, 0.0, 0, ("status", (bid, "running")))
        self._push(end_tick, 3, end_t, 0, ("status", (bid, "done")))
        self._outbox.extend(preds)
        self._outbox.extend(warns)
        return SubmitResult(bid, True, t0, warns, preds)

    # ------------------------------------------------------------------ planning
    def _plan(self, beh: BehaviorLike, bid: str, chars: list[str], block_s: Settings,
              warns: list[WarningEvent]) -> _Plan:  # fmt: skip
        s = parse_settings(beh.attrs, block_s, f"{bid}:{beh.id}", chars, warns)
        bb = self._behaviors()
        mine = chars
        if s.characters is not None:
            unknown = [c for c in s.characters if c not in chars]
            if unknown:
                raise Skip("NO_SUCH_TARGET", f"posecast:character names {unknown}, not "
                            f"characters of the block ({', '.join(chars)})")  # fmt: skip
            mine = [c for c in chars if c in s.characters]
        kind = str(beh.type)
        if kind == "gesture":
            motions = {c: bb.gesture(beh, c, s) for c in mine}
        elif kind == "head":
            motions = {c: bb.head(beh) for c in mine}
        elif kind == "pointing":
            motions = {c: bb.pointing(beh, c, s) for c in mine}
        elif kind in ("gaze", "gazeShift", "headDirectionShift"):
            motions = {c: bb.gaze(beh, c, s) for c in mine}
        elif kind in ("posture", "postureShift"):
            pt = bb.posture(beh, mine)
            return _Plan(beh, pt.names, pt.natural, True, False, mine, s, {}, pt.actions)
        elif kind == "speech":
            names, nat = bb.speech(beh)
            return _Plan(beh, names, nat, False, False, mine, s, {})
        elif kind in ("faceLexeme", "faceFacs", "faceShift"):
            if self._require_sim().face is None:
                raise Skip("CANNOT_CREATE_BEHAVIOR", f"{kind}: faces are off in this simulation")
            fp = bb.face(beh)
            return _Plan(beh, fp.names, fp.natural, True, False, mine, s, {}, face=fp)
        elif kind == "wait":
            mw = getattr(beh, "max_wait", None)
            nat = np.array([0.0, float(mw) if mw is not None else 0.0])
            return _Plan(beh, ("start", "end"), nat, True, True, mine, s, {})
        else:
            raise Skip("BEHAVIOR_TYPE_NOT_SUPPORTED", f"behaviour type {kind!r} is not "
                        "supported")  # fmt: skip
        ref = motions[mine[0]]
        names = ref.names
        if kind in ("gaze",):
            names = ("start", "ready", "relax", "end")
        elif kind in ("gazeShift", "headDirectionShift"):
            names = ("start", "end")
        nat = np.array([ref.natural[ref.names.index(n)] for n in names])
        return _Plan(beh, names, nat, True, False, mine, s, motions)

    def _timings(self, block: BlockLike, plans: list[_Plan], bid: str, t0: int,
                 chars: list[str], warns: list[WarningEvent], lost: set[str]
                 ) -> tuple[list[Timing], list[Relation]]:  # fmt: skip
        """The solver's view of the block. References that cannot be used (to a behaviour
        that was not created, to an unknown block) are warned and left out; a behaviour
        that loses one is added to ``lost``, and a required constraint that loses one as
        ``"#k"`` (k its index in the relations)."""
        rate = self._require_sim().tick_rate
        ok = {p.beh.id for p in plans}

        def conv(r: SyncRefLike, where: str) -> Ref | None:
            if r.behavior_id is None:
                return Ref(None, None, float(r.offset))
            sync = str(r.sync)
            if r.repetition > 1:
                sync = f"{sync}:{r.repetition}"
            if r.block_id is not None and r.block_id != bid:
                other = self._blocks.get(r.block_id) or self._history.get(r.block_id)
                t = None if other is None else other.times.get(r.behavior_id, {}).get(sync)
                if other is None or t is None:
                    warns.extend(WarningEvent(where, "IMPOSSIBLE_TO_SCHEDULE",
                                              f"no scheduled sync point {r.block_id}:"
                                              f"{r.behavior_id}:{sync}; reference ignored", c)
                                 for c in chars)  # fmt: skip
                    return None
                return Ref(None, None, (other.t0 - t0) / rate + t + float(r.offset))
            if r.behavior_id not in ok:
                warns.extend(WarningEvent(where, "IMPOSSIBLE_TO_SCHEDULE",
                                          f"{r.behavior_id} was not created; the reference "
                                          f"{r.behavior_id}:{sync} is ignored", c)
                             for c in chars)  # fmt: skip
                return None
            return Ref(r.behavior_id, sync, float(r.offset))

        timings = []
        for p in plans:
            pins = {}
            for name, r in p.beh.sync.items():
                ref = conv(r, f"{bid}:{p.beh.id}")
                if ref is not None:
                    pins[str(name)] = ref
                else:
                    lost.add(p.beh.id)
            timings.append(Timing(p.beh.id, p.names, p.natural, p.flexible, p.free, pins,
                                  _stiff(p.names)))  # fmt: skip
        relations: list[Relation] = []
        names_of = {p.beh.id: set(p.names) for p in plans}

        def conv_sync(r: SyncRefLike, where: str) -> Ref | None:
            """A constraint's sync point, or None (warned) where its behaviour lacks it."""
            ref = conv(r, where)
            if (
                ref is not None
                and ref.behavior is not None
                and ref.sync not in names_of.get(ref.behavior, ())
            ):
                warns.extend(WarningEvent(where, "IMPOSSIBLE_TO_SCHEDULE",
                                          f"{ref.behavior} has no sync point {ref.sync}; it is "
                                          "left out of the constraint", c)
                             for c in chars)  # fmt: skip
                return None
            return ref

        for c in block.constraints:
            where = f"{bid}:{c.id}" if c.id else bid
            targets = tuple(x for x in (conv_sync(t, where) for t in c.targets) if x is not None)
            ref = conv_sync(c.ref, where) if c.ref is not None else None
            whole = len(targets) == len(c.targets) and (ref is None) == (c.ref is None)
            if not whole and getattr(c, "required", False):
                lost.add(f"#{len(relations)}")
            relations.append(Relation(str(c.kind), targets, ref, c.id or "",
                                      bool(getattr(c, "required", False))))  # fmt: skip
        return timings, relations

    # ------------------------------------------------------------------ instantiation
    def _instantiate(self, p: _Plan, blk: _Block, rate: float) -> None:
        times = blk.times[p.beh.id]
        order = {n: i for i, n in enumerate(p.names)}
        for c in p.chars:
            for name in p.names:
                if not _reported(str(p.beh.type), name):  # not in the prediction
                    continue
                t = times[name]
                tick = blk.t0 + math.ceil(t * rate - 1e-9)
                self._push(tick, 1, t, order[name], ("sync", (blk.id, p.beh.id, name, c)))
            for name, fn in p.actions.get(c, []):
                t = times[name]
                tick = blk.t0 + math.ceil(t * rate - 1e-9)
                self._push(tick, -1, t, order[name], ("action", (blk.id, fn, name)))
                if name == "relax":
                    blk.restores.append(fn)
        for c, m in p.motions.items():
            row = self._add_row(p, m, c, blk, times, rate)
            blk.rows.append(row)
            self._pending_align.append((row, m, self._require_sim().get(c).slot))
        self._instantiate_face(p, blk, times, rate)

    def _instantiate_face(self, p: _Plan, blk: _Block, times: dict[str, float],
                          rate: float) -> None:  # fmt: skip
        """The face rows of a plan: an expression, a speech's mouth track, a gaze's eyes."""
        sim = self._require_sim()
        face = sim.face
        if face is None:
            return
        kind = str(p.beh.type)

        def tick_of(name: str) -> float:
            return blk.t0 + times[name] * rate

        if p.face is not None:
            kt = np.array([tick_of(n) for n in p.face.names])
            levels = np.array((0.0, 1.0) if p.face.persistent else LEXEME_LEVELS)
            for c in p.chars:
                r = face.layers.add_expression(sim.get(c).slot, p.face.target, kt, levels,
                                               persistent=p.face.persistent)  # fmt: skip
                blk.face_rows.append(face.layers.handle(r))
        elif kind == "speech":
            t0, t1 = times["start"], times["end"]
            weights = face_speech.speech_track(p.beh, {n: t - t0 for n, t in times.items()},
                                               t1 - t0, rate, self._lookup)  # fmt: skip
            first = blk.t0 + math.ceil(t0 * rate - 1e-9)
            for c in p.chars:
                r = face.layers.add_track(sim.get(c).slot, weights, first)
                blk.face_rows.append(face.layers.handle(r))
        else:
            for c, m in p.motions.items():
                if m.eyes is None:
                    continue
                e = m.eyes
                if m.persistent:
                    knots = (tick_of("start"), tick_of("end"), np.inf, np.inf)
                else:
                    knots = (tick_of("start"), tick_of("ready"), tick_of("relax"), tick_of("end"))
                r = face.layers.add_gaze(sim.get(c).slot, (e[0], e[1]), (e[2], e[3]), knots,
                                         rate, persistent=m.persistent)  # fmt: skip
                blk.face_rows.append(face.layers.handle(r))

    def _lookup(self, word: str) -> Sequence[str] | None:
        d = self.pronunciations
        return None if d is None else d.get(word)

    def _clip(self, g: Gesture | KeyedGesture, dynamic: bool) -> tuple[int, int, float]:
        if not dynamic:
            i = self._gesture_ids[id(g)]
            return self._offsets[i], int(g.expmap.shape[0]), float(g.fps)
        off = self.layers.bank.add(g.expmap)
        return off, int(g.expmap.shape[0]), float(g.fps)

    def _add_row(self, p: _Plan, m: Motion, char: str, blk: _Block,
                 times: dict[str, float], rate: float) -> int:  # fmt: skip
        sim = self._require_sim()
        slot = sim.get(char).slot
        s = p.settings
        kt = np.array([blk.t0 + times.get(n, np.nan) * rate if n in times else np.nan
                       for n in m.names])  # fmt: skip
        # Knot names the plan does not time (a gaze's strokeStart...) follow the warp of
        # their neighbours: interpolate in natural time.
        known = ~np.isnan(kt)
        if not known.all():
            kt = np.interp(m.natural, m.natural[known], kt[known])
        kt = np.maximum.accumulate(kt)
        ca = self._clip(m.a, m.dynamic)
        cb = ca if m.b is m.a else self._clip(m.b, m.dynamic)
        t_start, t_end = float(kt[0]), float(kt[-1])
        fade = min(s.fade * rate, 0.5 * (t_end - t_start))
        # the fade-in ends at the behaviour's start when the block leaves room before it
        fade_start = t_start - min(fade, max(t_start - blk.t0, 0.0))
        keyed = mode_joint_map(m.mode_op, m.keyed)  # the mask and priorities follow a mirror
        prio = mode_joint_map(m.mode_op, m.priority)
        driven = UPPER_MASK if m.filtered else (keyed & UPPER_MASK)
        w = np.where(driven, s.upper_weight, 0.0)
        keep = s.protect & UPPER_MASK
        w = np.where(keep, 1.0, w)
        if m.drop_side:
            w = np.where(side_mask(m.drop_side), 0.0, w)
        regress = m.filtered and s.spec.mode == "regress"
        filt = s.spec.scales(self.db.pca_upper) if m.filtered and not regress else None
        # the dependent joints the gesture leaves free (not keyed, not protected)
        estimate = (_DEPENDENT & ~keyed & ~keep) if regress else None
        persistent = m.persistent
        if str(p.beh.type) in ("gaze", "gazeShift", "headDirectionShift"):
            old = self._persistent.pop(char, None)
            if old is not None and self.layers.a["used"][old]:
                self.layers.interrupt(old, fade_start, max(fade, 1.0))
        spec = RowSpec(
            slot=slot, knots_t=kt, knots_a=m.clip_a, knots_b=m.clip_b, clip_a=ca, clip_b=cb,
            alpha=m.alpha, t_start=t_start, t_end=t_end, fade_in=fade,
            fade_out=0.0 if persistent else fade, scale=m.scale, mode_op=m.mode_op,
            filter_scales=filt, keep=keep, priority=prio, weight=w.astype(np.float32),
            additive=m.additive, persistent=persistent, fade_start=fade_start,
            estimate=estimate,
        )  # fmt: skip
        row = self.layers.add(spec)
        self._row_block[row] = blk.id
        self._row_char[row] = self._require_sim().get(char)
        if persistent:
            self._persistent[char] = row
        return row

    def _align_strokes(self) -> None:
        """Move the stroke phase of each row made since the last tick so that the hand-speed
        peak of the *blended* output lands on the stroke's tick.

        ``detect_phases`` puts a stroke at the clip's own hand-speed peak, but over idle the
        character performs ``base + w (x - base)`` per joint (``crowd``), and the hand's
        speed under that blend (another arm geometry, part of the idle posture, a fade, a
        compressed preparation next to the stroke phase) can peak elsewhere on a
        flat-topped speed lobe: one to six ticks away for some recorded gestures. So each
        new row is sampled at the integer ticks of its scheduled stroke phase, blended at
        its weights and fade with the character's current pose (``crowd.last_expmap``: the
        idle posture changes little over a stroke), and the speed of the performed mode's
        effectors (``gesture.segment_speed`` over those ticks, in the stroke's own window
        ``stroke_window``: the measure of the stroke-timing test) is searched for its
        peak, ``o`` ticks from the stroke (to a fraction of a tick: the vertex of the
        parabola through the fastest tick and its neighbours, so that a stroke between two
        ticks lands between them). If ``|o| > STROKE_TOLERANCE`` the stroke phase's knots
        (strokeStart .. strokeEnd, extra strokes included) move by ``-o`` ticks, at most
        half the length of the phases before and after it, which are scaled to make room
        (the stroke phase keeps its natural speed), and the phase is measured again: up to
        ``STROKE_TRIES`` moves, the best kept. The feedback keeps the scheduled times.

        It runs at the start of the first tick after the submissions (``__call__``,
        before anything is sampled; no tick has passed, so the pose is the one the
        submission saw), for the rows of every block submitted since the last tick at
        once: one batch of sampling and forward kinematics per try, whatever the number of
        blocks, characters and stroke-phase lengths. What remains is the idle's own motion
        after the submission (a fast idle arm movement, a posture change) on a broad,
        flat-topped lobe.
        """
        lay = self.layers
        items = [(row, m, slot) for row, m, slot in self._pending_align
                 if lay.a["used"][row]
                 and {"strokeStart", "stroke", "strokeEnd"} <= set(m.names)]  # fmt: skip
        self._pending_align = []
        rows_l: list[int] = []
        kts: list[NDArray[np.float64]] = []
        phase: list[tuple[int, int, int]] = []  # strokeStart, stroke, strokeEnd knots
        ticks: list[NDArray[np.float64]] = []
        strokes: list[NDArray[np.float64]] = []
        slots_l: list[int] = []
        modes: list[str] = []
        for row, m, slot in items:
            names = m.names
            i0, ik, i1 = (names.index(x) for x in ("strokeStart", "stroke", "strokeEnd"))
            kt = lay.a["kt"][row, : len(names)].copy()
            tk = np.arange(math.ceil(kt[i0] - 1e-9), math.floor(kt[i1] + 1e-9) + 1,
                           dtype=np.float64)  # fmt: skip
            if tk.size < 3 or lay.stop_tick(row) < tk[0]:  # (interrupted before its stroke)
                continue
            rows_l.append(row)
            kts.append(kt)
            phase.append((i0, ik, i1))
            ticks.append(tk)
            strokes.append(np.array([kt[i] for i, nm in enumerate(names)
                                     if nm == "stroke" or nm.startswith("stroke:")]))  # fmt: skip
            slots_l.append(slot)
            modes.append(_performed_mode(m))
        if not rows_l:
            return
        sim = self._require_sim()
        rows = np.array(rows_l, dtype=np.int64)
        nts = np.array([t.size for t in ticks], dtype=np.int64)
        # the exp maps of the rotations, angles in [0, pi] (the blend's branch)
        last = sim.crowd.last_expmap(np.array(slots_l, dtype=np.int64)).astype(np.float64)
        base_all = R.expmap_from_quat(R.quat_from_expmap(last))

        def offsets(sel: NDArray[np.int64]) -> NDArray[np.float64]:
            """Peak offsets (ticks) of rows ``sel`` (indices into ``rows``), one batch."""
            k = nts[sel]
            rr = np.repeat(rows[sel], k)
            tt = np.concatenate([ticks[q] for q in sel.tolist()])
            x = lay.poses(rr, tt)
            w = (lay.activation(rr, tt)[:, None] * lay.a["w"][rr])[..., None]
            base = np.repeat(base_all[sel], k, axis=0)
            v = segment_speed(base + w * (x - base), sim.tick_rate,
                              [modes[q] for q in sel.tolist()], k)  # fmt: skip
            out = np.empty(sel.size)
            start = 0
            for j, q in enumerate(sel.tolist()):
                vq = v[start : start + k[j]]
                start += int(k[j])
                ts = float(kts[q][phase[q][1]])
                a, b = stroke_window(vq, ticks[q], ts, strokes[q])
                i = a + int(np.argmax(vq[a:b]))
                out[j] = ticks[q][i] - ts + _vertex(vq, i)
            return out

        def shifted(q: int, shift: float) -> NDArray[np.float64]:
            """Row ``q``'s knots with its stroke phase moved by ``shift`` ticks."""
            kt, (i0, _, i1) = kts[q], phase[q]
            new = kt.copy()
            new[i0 : i1 + 1] += shift
            if i0 > 0:  # the phases before: [kt0, kt[i0]] scaled onto [kt0, kt[i0] + shift]
                f = (kt[1:i0] - kt[0]) / max(kt[i0] - kt[0], 1e-12)
                new[1:i0] = kt[0] + f * (new[i0] - kt[0])
            if i1 < kt.size - 1:
                f = (kt[-1] - kt[i1 + 1 : -1]) / max(kt[-1] - kt[i1], 1e-12)
                new[i1 + 1 : -1] = kt[-1] - f * (kt[-1] - new[i1])
            return new

        left = np.array([0.5 * (kt[ph[0]] - kt[0]) for kt, ph in zip(kts, phase, strict=True)])
        right = np.array([0.5 * (kt[-1] - kt[ph[2]]) for kt, ph in zip(kts, phase, strict=True)])
        o = offsets(np.arange(rows.size))
        best = np.abs(o)
        best_shift = np.zeros(rows.size)
        total = np.zeros(rows.size)
        for _ in range(STROKE_TRIES):
            step = np.clip(total - o, -left, right)
            sel = np.flatnonzero((np.abs(o) > STROKE_TOLERANCE) & (np.abs(step - total) > 1e-6))
            if sel.size == 0:
                break
            total[sel] = step[sel]
            for q in sel.tolist():
                lay.a["kt"][rows[q], : kts[q].size] = shifted(q, float(total[q]))
            o = np.full(rows.size, 0.0)
            o[sel] = offsets(sel)
            better = sel[np.abs(o[sel]) < best[sel]]
            best[better] = np.abs(o[better])
            best_shift[better] = total[better]  # rows outside sel have o = 0: settled
        for q in range(rows.size):
            lay.a["kt"][rows[q], : kts[q].size] = (
                shifted(q, float(best_shift[q])) if best_shift[q] else kts[q]
            )

    def _remove_row(self, row: int) -> None:
        self.layers.remove(row)
        self._row_block.pop(row, None)
        self._row_char.pop(row, None)
        if self._pending_align:  # a reused row must not be aligned as the old one
            self._pending_align = [p for p in self._pending_align if p[0] != row]
        for c, r in list(self._persistent.items()):
            if r == row:
                del self._persistent[c]

    # ------------------------------------------------------------------ events
    def _push(self, tick: int, rank: int, t: float, srank: int, payload: tuple[str, Any]) -> None:
        self._seq += 1
        tick = int(tick)
        bucket = self._due.get(tick)
        if bucket is None:
            bucket = self._due[tick] = []
            heapq.heappush(self._ticks, tick)
        bucket.append((rank, float(t), srank, self._seq, payload))

    def _fire(self, kind: str, data: Any, tick: int) -> FeedbackEvent | None:
        rate = self._require_sim().tick_rate
        if kind == "status":
            bid, status = data
            b = self._blocks.get(bid)
            if b is not None and not b.interrupted:
                b.status = status
                if status == "done":
                    self._retire(b)
            return None
        if kind == "restore":  # a held posture's restore on interruption
            data(tick)
            return None
        if kind == "iend":  # the end of an interrupted block
            bid, c, t0 = data
            return BlockEvent(bid, "end", c, (tick - t0) / rate, tick / rate, tick,
                              interrupted=True)  # fmt: skip
        bid = data[0]
        b = self._blocks.get(bid)
        if b is None or (b.cancel_tick is not None and tick >= b.cancel_tick):
            return None
        if kind == "action":
            data[1](tick)
            return None
        if kind == "block":
            _, what, c = data
            if c not in b.chars:  # the character has left
                return None
            return BlockEvent(bid, what, c, (tick - b.t0) / rate, tick / rate, tick)
        _, beh, sync, c = data
        if c not in b.chars:
            return None
        return SyncEvent(bid, beh, sync, c, (tick - b.t0) / rate, tick / rate, tick)

    def _retire(self, b: _Block) -> None:
        b.status = "done"
        self._blocks.pop(b.id, None)
        self._history[b.id] = b
        while len(self._history) > HISTORY:
            self._history.pop(next(iter(self._history)))

    def _interrupt(self, b: _Block, tick: int) -> None:
        rate = self._require_sim().tick_rate
        b.cancel_tick = tick
        b.interrupted = True
        for r in b.rows:
            if self.layers.a["used"][r]:
                s_fade = max(1.0, min(self.fade * rate, self.layers.stop_tick(r) - tick))
                self.layers.interrupt(r, float(tick), s_fade)
        face = self._require_sim().face
        if face is not None:
            for r, use in b.face_rows:
                face.layers.interrupt(r, float(tick), self.fade * rate, use)
        for fn in b.restores:
            self._push(tick, -1, 0.0, 0, ("restore", fn))
        for c in b.chars:  # also for a block that had not started (an APPEND in wait)
            self._push(tick, 2, 0.0, 0, ("iend", (b.id, c, min(b.t0, tick))))
        self._retire(b)
        b.end_tick = min(b.end_tick, tick)

    def _drop_missing_characters(self) -> None:
        """Forget the rows and block characters of characters that left (also those whose
        slot or id another character has taken since)."""
        sim = self._require_sim()
        self._roster = sim.roster_version
        for r, info in list(self._row_char.items()):
            if sim.characters.get(info.id) is not info:
                self._remove_row(r)
        for b in list(self._blocks.values()):
            b.chars = [c for c in b.chars if sim.characters.get(c) is b.infos.get(c)]

    def _behaviors(self) -> BehaviorBuilder:
        sim = self._require_sim()
        if self._builder is None or self._builder.sim is not sim:
            self._builder = BehaviorBuilder(sim, self.lexicon, self.points, self.rng,
                                            self.speech_rate, self.filter_mocap)  # fmt: skip
        return self._builder

    def _require_sim(self) -> Simulation:
        if self.sim is None:
            raise RuntimeError("the realizer has no simulation: Realizer(sim), attach(sim) "
                               "or add it to sim.layers and step once")  # fmt: skip
        return self.sim


#: The sync points BML 1.0 gives faceLexeme and faceFacs: the only ones a prediction and
#: progress feedback report for them (posecast also schedules ready and the stroke phase
#: on faces, so that an expression can peak on a gesture's stroke, and lets blocks refer to
#: them, but a BML 1.0 reader refuses them in feedback).
_BML_FACE_SYNC_POINTS = frozenset(("start", "attackPeak", "relax", "end"))


def _reported(kind: str, name: str) -> bool:
    """Whether feedback reports sync point ``name`` of a behaviour of type ``kind``: not a
    repeated stroke (``stroke:2``...), and for faces only BML 1.0's own sync points."""
    if ":" in name:
        return False
    return kind not in ("faceLexeme", "faceFacs") or name in _BML_FACE_SYNC_POINTS


def stroke_window(speed: NDArray[np.float64], ticks: NDArray[np.float64], stroke: float,
                  strokes: NDArray[np.float64]) -> tuple[int, int]:  # fmt: skip
    """The part ``[a, b)`` of a stroke phase that belongs to one of its strokes.

    ``speed (n,)`` effector speed at ``ticks (n,)`` (the stroke phase, strokeStart to
    strokeEnd), ``stroke`` the stroke's tick, ``strokes`` the ticks of all strokes of the
    behaviour (``stroke``, ``stroke:2``...). With one stroke, the whole phase; with
    several, towards each neighbouring stroke the window ends at the nearest local
    minimum of the speed between the two (the boundary of the stroke's own speed lobe),
    or at the slowest tick between them if the speed has no minimum there.
    """
    n = ticks.size
    low = np.zeros(n, dtype=bool)
    low[1:-1] = (speed[1:-1] <= speed[:-2]) & (speed[1:-1] <= speed[2:])
    a, b = 0, n
    prev = strokes[strokes < stroke - 1e-9]
    nxt = strokes[strokes > stroke + 1e-9]
    if prev.size:
        sel = np.flatnonzero((ticks >= prev.max()) & (ticks <= stroke))
        if sel.size:
            m = sel[low[sel]]
            a = int(m[-1]) if m.size else int(sel[np.argmin(speed[sel])])
    if nxt.size:
        sel = np.flatnonzero((ticks >= stroke) & (ticks <= nxt.min()))
        if sel.size:
            m = sel[low[sel]]
            b = (int(m[0]) if m.size else int(sel[np.argmin(speed[sel])])) + 1
    return a, max(b, a + 1)


def _vertex(v: NDArray[np.float64], i: int) -> float:
    """Sub-sample offset in [-0.5, 0.5] of the vertex of the parabola through ``v[i - 1 :
    i + 2]`` (0 at either end of ``v`` or for a flat top)."""
    if i == 0 or i == v.size - 1:
        return 0.0
    a, b, c = float(v[i - 1]), float(v[i]), float(v[i + 1])
    den = a - 2.0 * b + c
    return min(max(0.5 * (a - c) / den, -0.5), 0.5) if den < -1e-12 else 0.0


def _performed_mode(m: Motion) -> str:
    """The mode a motion is performed in (its effectors), after mirror / symmetrise /
    dropping a side."""
    mode = str(m.a.mode)
    if m.mode_op == OP_MIRROR:
        mode = {"LEFT_HAND": "RIGHT_HAND", "RIGHT_HAND": "LEFT_HAND"}.get(mode, mode)
    elif m.mode_op in (OP_SYM_FROM_L, OP_SYM_FROM_R):
        mode = "BOTH_HANDS"
    if m.drop_side and mode == "BOTH_HANDS":
        mode = "RIGHT_HAND" if m.drop_side == "l" else "LEFT_HAND"
    return mode if mode in ("LEFT_HAND", "RIGHT_HAND", "BOTH_HANDS", "HEAD", "BODY") else "BODY"


#: Behaviour attributes a predictionFeedback repeats (BML 1.0 requires lexeme on gesture
#: and head, target on pointing and headDirectionShift).
PREDICTION_ATTRIBUTES = ("lexeme", "target", "mode", "au")


def _prediction_attrs(beh: BehaviorLike) -> dict[str, str]:
    """The attributes of ``beh`` its prediction carries (``PREDICTION_ATTRIBUTES`` it has)."""
    out = {}
    for k in PREDICTION_ATTRIBUTES:
        v = getattr(beh, k, None)
        if v is not None:
            out[k] = str(v)
    return out


def _stiff(names: tuple[str, ...]) -> tuple[bool, ...] | None:
    """The stroke phase (strokeStart to strokeEnd) keeps its length when a behaviour is
    stretched (``schedule.Timing.stiff``); None when it has no stroke."""
    if "strokeStart" not in names or "strokeEnd" not in names:
        return None
    a, b = names.index("strokeStart"), names.index("strokeEnd")
    return tuple(a <= i < b for i in range(len(names) - 1))

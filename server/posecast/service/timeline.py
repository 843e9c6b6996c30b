"""What each character's motion program did lately (served by ``routes.timeline``:
``GET /v1/characters/{id}/timeline``).

The engine reports its decisions (``Simulation.record_decisions``: rests, balance shifts,
supplemental idles, as ``idle.crowd.Event``) and the realizer its BML feedback with every
tick's output; :class:`Timeline` keeps, on the event loop after each tick, a bounded ring
per character of

* the last ``MAX_DECISIONS`` decisions (tick, kind, clip, resting posture from and to, the
  rest's length, the emotion it was taken with),
* the last ``MAX_BLOCKS`` BML blocks: their behaviours, each sync point as predicted (the
  realizer's predictionFeedback, in seconds after the block's start, and the tick at which
  it is due: the first tick at or after it) and as reached (the tick and time of its
  syncPointProgress), the block's start and end, warnings;

and for every character its emotion (evaluation, activation) sampled at ``EMOTION_HZ`` over
the last ``SECONDS``. Costs: one tuple per decision (a few per second per character), a
few per BML event, and one ``(N, 2)`` float32 copy per sample; nothing per character per
tick. Memory at 1,000 characters: about 4 MB.
"""

from __future__ import annotations

import math
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core.feedback import BlockEvent, PredictionEvent, SyncEvent, WarningEvent
from posecast.engine.database.motiondb import MotionDB, Posture

from .host import TickOutput

#: How far back the timeline reaches, seconds.
SECONDS = 60.0
#: Emotion samples per second.
EMOTION_HZ = 5.0
#: Decisions kept per character (a rest and a shift every few seconds: a minute's worth).
MAX_DECISIONS = 48
#: BML blocks kept per character.
MAX_BLOCKS = 16
#: Warnings kept per block.
MAX_WARNINGS = 8

_POSTURE = {int(p): p.name.lower() for p in Posture}
_KINDS = ("rest", "shift", "supplemental")
_KIND = {k: i for i, k in enumerate(_KINDS)}


@dataclass
class _Sync:
    predicted_time: float | None = None
    predicted_tick: int | None = None
    reached_time: float | None = None
    reached_tick: int | None = None


@dataclass
class _Block:
    block_id: str
    start_tick: int | None = None
    predicted_end_tick: int | None = None
    started_tick: int | None = None
    ended_tick: int | None = None
    interrupted: bool = False
    types: dict[str, str] = field(default_factory=dict)
    what: dict[str, str] = field(default_factory=dict)
    syncs: dict[str, dict[str, _Sync]] = field(default_factory=dict)
    warnings: list[dict[str, str]] = field(default_factory=list)

    def sync(self, behavior: str, name: str) -> _Sync:
        per = self.syncs.setdefault(behavior, {})
        s = per.get(name)
        if s is None:
            s = per[name] = _Sync()
        return s

    def public(self) -> dict[str, Any]:
        behaviours = []
        for beh, syncs in self.syncs.items():
            ordered = sorted(syncs.items(), key=lambda kv: _order(kv[1]))
            points = [
                {
                    "name": name,
                    "predicted_time": s.predicted_time,
                    "predicted_tick": s.predicted_tick,
                    "reached_time": s.reached_time,
                    "reached_tick": s.reached_tick,
                }
                for name, s in ordered
            ]
            behaviours.append(
                {
                    "id": beh,
                    "type": self.types.get(beh),
                    "what": self.what.get(beh),
                    "sync_points": points,
                }
            )
        return {
            "block_id": self.block_id,
            "start_tick": self.start_tick,
            "predicted_end_tick": self.predicted_end_tick,
            "started_tick": self.started_tick,
            "ended_tick": self.ended_tick,
            "interrupted": self.interrupted,
            "behaviors": behaviours,
            "warnings": list(self.warnings),
        }

    def last_tick(self) -> int:
        ticks = [t for t in (self.ended_tick, self.predicted_end_tick, self.start_tick) if t]
        return max(ticks) if ticks else 0


def _order(s: _Sync) -> int:
    t = s.predicted_tick if s.predicted_tick is not None else s.reached_tick
    return 1 << 62 if t is None else t


@dataclass
class _Character:
    decisions: deque[tuple[Any, ...]]
    blocks: OrderedDict[str, _Block] = field(default_factory=OrderedDict)


class Timeline:
    """Recent decisions, BML blocks and emotions of every character (see the module).

    Args:
        db: the motion database (clip names).
        tick_rate: ticks per second.
        seconds: how far back emotions are kept (and the longest window a view asks for).
    """

    def __init__(self, db: MotionDB, tick_rate: float, seconds: float = SECONDS) -> None:
        self.db = db
        self.tick_rate = float(tick_rate)
        self.seconds = float(seconds)
        #: Ticks between two emotion samples (the host's ``emotion_every``).
        self.emotion_every = max(1, round(self.tick_rate / EMOTION_HZ))
        self._chars: dict[str, _Character] = {}
        n = math.ceil(self.seconds * self.tick_rate / self.emotion_every) + 1
        self._samples: deque[tuple[int, NDArray[np.object_], NDArray[np.float32]]] = deque(maxlen=n)
        # what the behaviours of blocks accepted but not yet predicted do, by (id, block)
        self._what: dict[tuple[str, str], dict[str, str]] = {}
        # row of each id in an ids array of the samples (built when a view asks)
        self._rows: list[tuple[NDArray[np.object_], dict[str, int]]] = []
        self.tick = 0

    def _char(self, char_id: str) -> _Character:
        c = self._chars.get(char_id)
        if c is None:
            c = self._chars[char_id] = _Character(deque(maxlen=MAX_DECISIONS))
        return c

    # ------------------------------------------------------------------ recording
    def record(self, out: TickOutput, live: list[Any] | None = None) -> None:
        """Take one tick's output (on the loop, after the tick). ``live``: the character
        table after the tick when it changed (its entries' ids), to forget the characters
        that left and start afresh those that came (an id may be reused)."""
        self.tick = out.tick
        if out.table_delta is not None:
            for e in out.table_delta.added:
                self._chars.pop(e.id, None)
            if out.table_delta.removed and live is not None:
                keep = {e.id for e in live}
                for cid in [c for c in self._chars if c not in keep]:
                    del self._chars[cid]
        for cid, ev in out.decisions:
            self._char(cid).decisions.append(
                (
                    ev.tick,
                    _KIND.get(ev.kind, 0),
                    ev.clip,
                    ev.posture_from,
                    ev.posture_to,
                    ev.rest_ticks,
                    ev.emotion[0],
                    ev.emotion[1],
                    ev.matched,
                )
            )
        for ev in out.events:
            self._feedback(ev)
        if out.emotions is not None:
            self._samples.append((out.tick, out.ids, out.emotions))

    def _feedback(self, ev: Any) -> None:
        cid = getattr(ev, "character_id", None)
        if cid is None:
            return
        rate = self.tick_rate
        if isinstance(ev, PredictionEvent):
            new = self._char(cid)
            pb = new.blocks.pop(ev.block_id, None) or _Block(ev.block_id)
            new.blocks[ev.block_id] = pb
            while len(new.blocks) > MAX_BLOCKS:
                new.blocks.popitem(last=False)
            t0 = round(ev.global_start * rate) if ev.global_start is not None else None
            pb.start_tick = t0
            if ev.global_end is not None:
                pb.predicted_end_tick = math.ceil(ev.global_end * rate - 1e-9)
            pb.types.update(ev.behavior_types)
            pb.what.update(self._what.pop((cid, ev.block_id), {}))
            for beh, syncs in ev.behaviors.items():
                for name, t in syncs.items():
                    s = pb.sync(beh, name)
                    s.predicted_time = float(t)
                    # reported at the first tick at or after its time (the realizer's rule)
                    s.predicted_tick = None if t0 is None else t0 + math.ceil(t * rate - 1e-9)
            return
        ch = self._chars.get(cid)
        if ch is None:
            return
        if isinstance(ev, BlockEvent):
            b = ch.blocks.get(ev.block_id)
            if b is None:
                return
            if ev.kind == "start":
                b.started_tick = ev.tick
            elif ev.kind == "end":
                b.ended_tick = ev.tick
                b.interrupted = bool(ev.interrupted)
        elif isinstance(ev, SyncEvent):
            b = ch.blocks.get(ev.block_id)
            if b is not None:
                s = b.sync(ev.behavior_id, ev.sync)
                s.reached_tick = ev.tick
                s.reached_time = float(ev.time)
        elif isinstance(ev, WarningEvent):
            b = ch.blocks.get(ev.id.split(":")[0])
            if b is not None and len(b.warnings) < MAX_WARNINGS:
                w = {"id": ev.id, "type": str(ev.type), "description": ev.description}
                b.warnings.append(w)

    def note_block(self, block_id: str, chars: list[str], block: Any) -> None:
        """What a block the realizer accepted does, per behaviour: its lexeme (gesture,
        head, ...) or its words (speech); shown with the behaviours once the block's
        prediction comes (``Control.on_accepted``, on the loop before that tick's output)."""
        what: dict[str, str] = {}
        for b in getattr(block, "behaviors", ()):
            lexeme = getattr(b, "lexeme", None)
            text = getattr(b, "text", None)
            if lexeme:
                what[str(b.id)] = str(lexeme)
            elif text:
                words = "".join(t for t in text if isinstance(t, str)).strip()
                what[str(b.id)] = words[:60]
        for c in chars:
            self._what[(c, block_id)] = what
        while len(self._what) > 256:  # never predicted (refused at the tick): forgotten
            self._what.pop(next(iter(self._what)))

    # ------------------------------------------------------------------ reading
    def view(
        self, char_id: str, seconds: float | None = None, now: dict[str, Any] | None = None
    ) -> dict[str, Any]:
        """The timeline of one character over the last ``seconds`` (JSON-ready)."""
        seconds = self.seconds if seconds is None else min(float(seconds), self.seconds)
        since = max(0, self.tick - round(seconds * self.tick_rate))
        ch = self._chars.get(char_id)
        motion: list[dict[str, Any]] = []
        blocks: list[dict[str, Any]] = []
        if ch is not None:
            rows = list(ch.decisions)
            first = 0
            for i, r in enumerate(rows):  # keep the last decision before the window too
                if r[0] < since:
                    first = i
            motion = [self._decision(r) for r in rows[first:]]
            blocks = [b.public() for b in ch.blocks.values() if b.last_tick() >= since]
        return {
            "character": char_id,
            "tick": self.tick,
            "tick_rate": self.tick_rate,
            "since_tick": since,
            "now": now,
            "motion": motion,
            "blocks": blocks,
            "emotion": self._emotions(char_id, since),
        }

    def _decision(self, r: tuple[Any, ...]) -> dict[str, Any]:
        tick, kind, clip, p_from, p_to, rest, e, a, matched = r
        names = self.db.clip_names
        return {
            "tick": tick,
            "kind": _KINDS[kind],
            "clip": clip,
            "clip_name": names[clip] if 0 <= clip < len(names) else None,
            "from": _POSTURE.get(p_from, "none"),
            "to": _POSTURE.get(p_to, "none"),
            "rest_ticks": rest if kind == 0 else None,
            "emotion": {"evaluation": e, "activation": a},
            "matched": matched,
        }

    def _row_map(self, ids: NDArray[np.object_]) -> dict[str, int]:
        for arr, rows in self._rows:
            if arr is ids:
                return rows
        rows = {c: i for i, c in enumerate(ids.tolist())}
        live = {id(s[1]) for s in self._samples}
        self._rows = [*[(a, r) for a, r in self._rows if id(a) in live][-3:], (ids, rows)]
        return rows

    def _emotions(self, char_id: str, since: int) -> dict[str, Any]:
        ticks: list[int] = []
        ev: list[float] = []
        ac: list[float] = []
        for tick, ids, emo in self._samples:
            if tick < since:
                continue
            row = self._row_map(ids).get(char_id)
            if row is None:
                continue
            ticks.append(tick)
            ev.append(round(float(emo[row, 0]), 4))
            ac.append(round(float(emo[row, 1]), 4))
        return {
            "every_ticks": self.emotion_every,
            "ticks": ticks,
            "evaluation": ev,
            "activation": ac,
        }

    def now(self, state: Any) -> dict[str, Any]:
        """A ``Simulation.motion_state`` as JSON."""
        names = self.db.clip_names
        clip = int(state.clip)
        return {
            "phase": state.phase,
            "clip": clip,
            "clip_name": names[clip] if 0 <= clip < len(names) else None,
            "posture": state.posture,
            "next_decision_tick": state.next_decision_tick,
            "emotion": {"evaluation": state.emotion[0], "activation": state.emotion[1]},
            "emotion_target": {
                "evaluation": state.emotion_target[0],
                "activation": state.emotion_target[1],
            },
        }

"""The engine side of the daemon: one ``Simulation``, its character table, and a queue of
requests that take effect at the start of the next tick.

Interface (narrow on purpose, so the engine could run in another process and talk over a
message bus): the API puts *operations* in with :meth:`EngineHost.call` (a function of the
simulation, run in the tick's thread before the step) and gets a future of its result;
the ticker calls :meth:`EngineHost.step` once per tick and gets a :class:`TickOutput`,
plain arrays and events that the fan-out encodes. Nothing else crosses the boundary.

Threads: ``call`` and ``resolve`` run on the event loop; ``step`` may run in a worker
thread, where it applies the queued operations right before advancing the simulation.
The queue between them is a ``deque`` (its ``append`` and ``popleft`` are atomic),
and results are handed back by ``resolve`` on the loop after the step, so a request's
future completes only once the tick it took effect in has been computed.
"""

from __future__ import annotations

import asyncio
import bisect
import heapq
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core.feedback import FeedbackEvent
from posecast.engine.idle.faults import Fault
from posecast.engine.idle.profile import Profile
from posecast.engine.simulation import Simulation
from posecast_protocol.schema import CharacterEntry

T = TypeVar("T")


@dataclass(frozen=True)
class CharacterSpec:
    """A character as the API asks for it (validated at the edge).

    ``position`` metres in the scene, ``heading`` radians about +Y, ``emotion``
    ``(evaluation, activation)`` in the unit disc; ``serial`` tells this creation of the
    id from another one (``durable``: a character deleted and made anew since the last
    engine snapshot is not resumed from it).
    """

    id: str
    name: str
    profile: Profile
    emotion: tuple[float, float] = (0.0, 0.0)
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    heading: float = 0.0
    lod: int = 0
    seed: int | None = None
    serial: str = field(default_factory=lambda: uuid.uuid4().hex[:16])


@dataclass(frozen=True)
class TableDelta:
    """How one tick changed the character table: ``version - 1`` -> ``version``."""

    version: int
    added: tuple[CharacterEntry, ...]
    removed: tuple[int, ...]


@dataclass(frozen=True, eq=False)
class TickOutput:
    """Everything one tick produced, as the fan-out needs it.

    Attributes:
        tick: the engine tick number (the frame number on the wire).
        timestamp: the tick's scheduled time, Unix seconds.
        table_version: version of the character table that ``indices`` refer to.
        indices: ``(N,)`` int64 character-table indices, ascending by engine slot.
        ids: ``(N,)`` object array of character ids, same order.
        root_pos: ``(N, 3)`` float32 root positions in the scene, metres.
        rotations: ``(N, J, 4)`` float32 local joint rotations, w, x, y, z.
        rotations_q16: ``(N, J, 3)`` uint16 the same as q16 words, or None (the engine's
            backend does not pack them).
        events: the tick's feedback events (the realizer's BML feedback), as the engine
            made them.
        table_delta: the table change this tick made, or None.
        step_seconds: wall time of the engine step.
        face_weights: ``(N, 52)`` float32 ARKit weights (a view of the engine's planes),
            or None when faces are off.
        eyes: ``(N, 2, 2)`` float32 eye yaw and pitch, radians, or None.
        valid: ``(N,)`` bool, False for rows fault isolation blanked (sent as invalid),
            or None when every row is valid.
        faults: the characters isolated this tick (``engine.idle.faults.Fault``).
        decisions: the motion programs' decisions of the tick, ``(character id, Event)``
            (``Simulation.record_decisions``; empty when it is off).
        emotions: ``(N, 2)`` float32 (evaluation, activation) of ``ids`` on the ticks that
            sample them (every ``EngineHost.emotion_every`` ticks), else None.
    """

    tick: int
    timestamp: float
    table_version: int
    indices: NDArray[np.int64]
    ids: NDArray[np.object_]
    root_pos: NDArray[np.float32]
    rotations: NDArray[np.float32]
    rotations_q16: NDArray[np.uint16] | None
    events: list[FeedbackEvent]
    table_delta: TableDelta | None
    step_seconds: float
    face_weights: NDArray[np.float32] | None = None
    eyes: NDArray[np.float32] | None = None
    valid: NDArray[np.bool_] | None = None
    faults: list[Fault] = field(default_factory=list)
    decisions: list[Any] = field(default_factory=list)
    emotions: NDArray[np.float32] | None = None


#: Called on the loop, in submission order, when an operation has run: (result, error).
DoneFn = Callable[[Any, BaseException | None], None]


@dataclass
class _Op(Generic[T]):
    fn: Callable[[Simulation], T]
    future: asyncio.Future[T]
    on_done: DoneFn | None = None
    result: Any = None
    error: BaseException | None = None


class EngineStopped(RuntimeError):
    """The engine no longer ticks (the server is shutting down)."""


def entries_after(entries: list[CharacterEntry], delta: TableDelta) -> list[CharacterEntry]:
    """``entries`` (sorted by index) with ``delta`` applied, as a new list: a copy and a
    binary search per change, not a sort of the whole table (a table of 10,000 changes
    every tick while a crowd is created)."""
    out = list(entries)
    for idx in delta.removed:
        i = bisect.bisect_left(out, idx, key=_index)
        if i < len(out) and out[i].index == idx:
            del out[i]
    for e in delta.added:
        i = bisect.bisect_left(out, e.index, key=_index)
        if i < len(out) and out[i].index == e.index:
            out[i] = e
        else:
            out.insert(i, e)
    return out


def _index(e: CharacterEntry) -> int:
    return e.index


@dataclass
class _Table:
    """Character ids <-> table indices (the wire's), with the lowest free index reused."""

    version: int = 0
    index_of: dict[str, int] = field(default_factory=dict)
    names: dict[str, str] = field(default_factory=dict)
    free: list[int] = field(default_factory=list)
    next_index: int = 0
    added: list[CharacterEntry] = field(default_factory=list)
    removed: list[int] = field(default_factory=list)

    def add(self, char_id: str, name: str) -> int:
        idx = heapq.heappop(self.free) if self.free else self.next_index
        if idx == self.next_index:
            self.next_index += 1
        self.index_of[char_id] = idx
        self.names[char_id] = name
        self.added.append(CharacterEntry(idx, char_id, name))
        return idx

    def remove(self, char_id: str) -> int:
        idx = self.index_of.pop(char_id)
        del self.names[char_id]
        heapq.heappush(self.free, idx)
        # An entry added and removed within one tick never reaches a client.
        kept = [e for e in self.added if e.index != idx]
        if len(kept) == len(self.added):
            self.removed.append(idx)
        self.added = kept
        return idx

    def take_delta(self) -> TableDelta | None:
        if not self.added and not self.removed:
            return None
        self.version = (self.version + 1) % 2**32
        delta = TableDelta(self.version, tuple(self.added), tuple(self.removed))
        self.added, self.removed = [], []
        return delta

    def entries(self) -> list[CharacterEntry]:
        return sorted(
            (CharacterEntry(i, c, self.names[c]) for c, i in self.index_of.items()),
            key=lambda e: e.index,
        )


class EngineHost:
    """A ``Simulation`` driven one tick at a time, with requests queued for the next tick.

    Args:
        sim: the simulation (the host owns it from now on: touch it only through ``call``).
    """

    def __init__(self, sim: Simulation) -> None:
        self.sim = sim
        self._queue: deque[_Op[Any]] = deque()
        self._done: deque[_Op[Any]] = deque()
        self._table = _Table()
        self._index_of_slot = np.full(16, -1, dtype=np.int64)
        self._stopped = False
        #: Entries of the table as of the last completed step (read on the loop).
        self.table_entries: list[CharacterEntry] = []
        self.table_version = 0
        self.tick = sim.tick
        #: Sample every character's emotion into ``TickOutput.emotions`` every this many
        #: ticks (0: never).
        self.emotion_every = 0

    # ------------------------------------------------------------------ loop side
    def call(
        self, fn: Callable[[Simulation], T], on_done: DoneFn | None = None
    ) -> asyncio.Future[T]:
        """Run ``fn(sim)`` at the start of the next tick; the future gets its result (or
        its exception) once that tick has been computed. Call from the event loop.

        ``on_done(result, error)`` runs synchronously in :meth:`resolve`, in submission
        order, before the tick's events are routed (acknowledgements then precede the
        feedback they announce).
        """
        fut: asyncio.Future[T] = asyncio.get_running_loop().create_future()
        if self._stopped:
            err = EngineStopped("the engine has stopped")
            if on_done is not None:
                on_done(None, err)
            fut.set_exception(err)
            fut.exception()  # retrieved: callers with on_done need not await it
            return fut
        self._queue.append(_Op(fn, fut, on_done))
        return fut

    def add_character(self, spec: CharacterSpec) -> asyncio.Future[int]:
        """Add a character at the next tick; the future gets its table index."""
        return self.call(lambda sim: self._add(sim, spec))

    def import_character(
        self, arrays: dict[str, Any], advance: Callable[[], int] = lambda: 0
    ) -> asyncio.Future[int]:
        """Add the character of a ``Simulation.export_character`` at the next tick (its
        motion continues, ``advance()`` steps on: called then, in the tick's thread);
        the future gets its table index."""

        def run(sim: Simulation) -> int:
            info = sim.import_character(arrays, advance=advance())
            return self._enter(info.id, info.name, info.slot)

        return self.call(run)

    def import_batch(self, batch: dict[str, Any]) -> asyncio.Future[list[int]]:
        """Add a batch of characters (``simulation.characters_in_snapshot``) at the next
        tick, all or none (``Simulation.import_batch``); the future gets their table
        indices."""

        def run(sim: Simulation) -> list[int]:
            return [self._enter(i.id, i.name, i.slot) for i in sim.import_batch(batch)]

        return self.call(run)

    def remove_character(self, char_id: str) -> asyncio.Future[int]:
        """Remove a character at the next tick; the future gets its former table index."""
        return self.call(lambda sim: self._remove(sim, char_id))

    def resolve(self) -> None:
        """Complete the futures of the operations the last step ran (on the loop)."""
        while self._done:
            op = self._done.popleft()
            if op.on_done is not None:
                op.on_done(op.result, op.error)
            if op.future.done():  # cancelled by a client that went away
                continue
            if op.error is not None:
                op.future.set_exception(op.error)
                if op.on_done is not None:
                    op.future.exception()  # handled by on_done; not an unretrieved error
            else:
                op.future.set_result(op.result)

    def stop(self) -> None:
        """Fail every queued operation with ``EngineStopped`` and accept no more."""
        self._stopped = True
        self.resolve()
        while self._queue:
            op = self._queue.popleft()
            err = EngineStopped("the engine has stopped")
            if op.on_done is not None:
                op.on_done(None, err)
            if not op.future.done():
                op.future.set_exception(err)
                op.future.exception()

    # ------------------------------------------------------------------ tick side
    def _add(self, sim: Simulation, spec: CharacterSpec) -> int:
        info = sim.add_character(
            spec.id,
            spec.profile,
            seed=spec.seed,
            emotion=spec.emotion,
            position=spec.position,
            heading=spec.heading,
            lod=spec.lod,
            name=spec.name,
        )
        info.meta["serial"] = spec.serial
        return self._enter(spec.id, spec.name, info.slot)

    def _enter(self, char_id: str, name: str, slot: int) -> int:
        idx = self._table.add(char_id, name)
        if slot >= self._index_of_slot.size:
            grown = np.full(max(slot + 1, 2 * self._index_of_slot.size), -1, np.int64)
            grown[: self._index_of_slot.size] = self._index_of_slot
            self._index_of_slot = grown
        self._index_of_slot[slot] = idx
        return idx

    def adopt(self) -> None:
        """Enter every character the simulation holds into a new table (after a restore,
        before the ticker starts): indices in slot order, from 0."""
        self._table = _Table()
        self.table_entries = []
        self._index_of_slot = np.full(max(16, self.sim.crowd.capacity), -1, np.int64)
        for info in sorted(self.sim.characters.values(), key=lambda c: c.slot):
            self._enter(info.id, info.name, info.slot)
        self.tick = self.sim.tick

    def index_of(self, char_id: str) -> int | None:
        """The table index of a character entered (None: not in the table)."""
        return self._table.index_of.get(char_id)

    def _remove(self, sim: Simulation, char_id: str) -> int:
        slot = sim.get(char_id).slot
        sim.remove_character(char_id)
        self._index_of_slot[slot] = -1
        return self._table.remove(char_id)

    def step(self, timestamp: float) -> TickOutput:
        """Apply the queued operations, advance one tick, and return its output.

        ``timestamp`` is the tick's scheduled time (Unix seconds). Runs in the tick's
        thread; an operation that raises fails only its own future.
        """
        t0 = time.perf_counter()
        ops: list[_Op[Any]] = []
        while self._queue:
            ops.append(self._queue.popleft())
        try:
            # Between ticks: the simulation's clock still reads the last tick, so what
            # the operations schedule "for the next tick" (a BML block) starts now.
            for op in ops:
                self._run(op)
            res = self.sim.step()
        finally:
            self._done.extend(ops)
        delta = self._table.take_delta()
        every = self.emotion_every
        emotions = None
        if every > 0 and res.tick % every == 0:
            emotions = self.sim.emotions_of(res.poses.slots)
        out = TickOutput(
            tick=res.tick,
            timestamp=timestamp,
            table_version=self._table.version,
            indices=self._index_of_slot[res.poses.slots],
            ids=res.ids,
            root_pos=res.poses.root_pos,
            rotations=res.poses.rotations,
            rotations_q16=res.poses.q16,
            events=res.events,
            table_delta=delta,
            step_seconds=time.perf_counter() - t0,
            face_weights=None if res.face is None else res.face.weights,
            eyes=None if res.face is None else res.face.eyes,
            valid=res.valid,
            faults=res.faults,
            decisions=res.decisions,
            emotions=emotions,
        )
        if delta is not None:
            self.table_entries = entries_after(self.table_entries, delta)
        self.table_version = self._table.version
        self.tick = res.tick
        return out

    def _run(self, op: _Op[Any]) -> None:
        op.error = RuntimeError("the request was cancelled before it ran")
        if op.future.cancelled():  # its client went away: do not apply it
            return
        try:
            op.result = op.fn(self.sim)
            op.error = None
        except Exception as e:  # the request's own failure, reported to its caller
            op.error = e

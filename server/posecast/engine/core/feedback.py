"""The engine's BML interface: what a layer (the gesture realizer) reads of a BML block, and
the feedback events it sends back, which every tick's output carries as they are
(``FeedbackEvent``, ``simulation.TickResult.events``) up to the service.

They live in ``core`` because the tick output (``simulation``) and every wing that
realizes BML (``gesture``) share them. The engine does not import ``posecast.formats`` (it
is pure numpy), so a parsed block is read through the protocols below
(``formats.bmltypes.BMLBlock`` and its behaviours fit them; typed behaviour fields such as
``lexeme`` are read with ``getattr``), and feedback events are the dataclasses below, which
``formats.bmlfeedback`` writes as BML 1.0 XML and JSON (under their BML names:
blockProgress, syncPointProgress, warningFeedback, predictionFeedback). Times are seconds;
``tick`` is the engine tick. Every event checks its fields when it is made (finite times, a
tick >= 0, a known blockProgress kind) and raises ValueError otherwise.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

__all__ = [
    "BehaviorLike",
    "BlockEvent",
    "BlockLike",
    "ConstraintLike",
    "FeedbackEvent",
    "PredictionEvent",
    "SubmitResult",
    "SyncEvent",
    "SyncRefLike",
    "WarningEvent",
    "WarningLike",
]


class SyncRefLike(Protocol):
    """A sync reference (``formats.bmltypes.SyncRef``)."""

    @property
    def behavior_id(self) -> str | None: ...
    @property
    def sync(self) -> str | None: ...
    @property
    def offset(self) -> float: ...
    @property
    def block_id(self) -> str | None: ...
    @property
    def repetition(self) -> int: ...


class BehaviorLike(Protocol):
    """A behaviour (``formats.bmltypes.Behavior`` and subclasses; typed fields such as
    ``lexeme``, and ``required`` (inside ``<required>``), are read with ``getattr``)."""

    @property
    def type(self) -> str: ...
    @property
    def id(self) -> str: ...
    @property
    def attrs(self) -> Mapping[str, str]: ...
    @property
    def sync(self) -> Mapping[str, SyncRefLike]: ...


class ConstraintLike(Protocol):
    """A constraint (``formats.bmltypes.Constraint``; ``required`` is read with
    ``getattr``)."""

    @property
    def kind(self) -> str: ...
    @property
    def targets(self) -> Sequence[SyncRefLike]: ...
    @property
    def ref(self) -> SyncRefLike | None: ...
    @property
    def id(self) -> str | None: ...


class WarningLike(Protocol):
    @property
    def type(self) -> str: ...
    @property
    def id(self) -> str: ...
    @property
    def message(self) -> str: ...


class BlockLike(Protocol):
    """A parsed block (``formats.bmltypes.BMLBlock``)."""

    @property
    def id(self) -> str: ...
    @property
    def character_ids(self) -> Sequence[str]: ...
    @property
    def composition(self) -> str: ...
    @property
    def behaviors(self) -> Sequence[BehaviorLike]: ...
    @property
    def constraints(self) -> Sequence[ConstraintLike]: ...
    @property
    def warnings(self) -> Sequence[WarningLike]: ...
    @property
    def attrs(self) -> Mapping[str, str]: ...


# --------------------------------------------------------------------------- output
def _finite(value: float, what: str) -> float:
    kind = type(value)
    if kind is float or kind is int:  # the realizer's own events: one check
        if math.isfinite(value):
            return float(value)
    elif isinstance(value, int | float) and not isinstance(value, bool) \
            and math.isfinite(value):  # fmt: skip
        return float(value)
    raise ValueError(f"{what} must be a finite number of seconds, got {value!r}")


def _check_progress(time: float, global_time: float, tick: int, wall_time: float | None) -> None:
    _finite(time, "time")
    _finite(global_time, "global_time")
    if isinstance(tick, bool) or not isinstance(tick, int) or tick < 0:
        raise ValueError(f"tick must be an integer >= 0, got {tick!r}")
    if wall_time is not None:
        _finite(wall_time, "wall_time")


@dataclass(frozen=True)
class BlockEvent:
    """blockProgress: a block started or ended.

    Attributes:
        block_id: the block.
        kind: "start" or "end".
        character_id: the character it concerns (None: the only one).
        time: seconds since the block's start (0 at its start).
        global_time: engine time, seconds.
        tick: engine tick number.
        wall_time: POSIX time, seconds, when known (the service fills it in).
        interrupted: an end that came from interrupting the block (BML 1.0 has no form of
            its own for it: the JSON form says ``"interrupted": true``).
    """

    block_id: str
    kind: str
    character_id: str | None
    time: float
    global_time: float
    tick: int
    wall_time: float | None = None
    interrupted: bool = False

    def __post_init__(self) -> None:
        if self.kind not in ("start", "end"):
            raise ValueError(f"blockProgress kind must be 'start' or 'end', got {self.kind!r}")
        _check_progress(self.time, self.global_time, self.tick, self.wall_time)


@dataclass(frozen=True)
class SyncEvent:
    """syncPointProgress of ``block_id:behavior_id:sync``."""

    block_id: str
    behavior_id: str
    sync: str
    character_id: str | None
    time: float
    global_time: float
    tick: int
    wall_time: float | None = None

    def __post_init__(self) -> None:
        _check_progress(self.time, self.global_time, self.tick, self.wall_time)


@dataclass(frozen=True)
class WarningEvent:
    """warningFeedback: ``id`` is ``block`` or ``block:behaviour``; ``type`` a BML type."""

    id: str
    type: str
    description: str
    character_id: str | None = None


@dataclass(frozen=True)
class PredictionEvent:
    """predictionFeedback: scheduled times of a block's behaviours.

    Attributes:
        block_id: the block.
        character_id: the character.
        behaviors: behaviour id -> {sync point or speech mark: seconds after block start}.
        behavior_types: behaviour id -> BML element name ("gesture", "speech", ...);
            required for the XML form, which names each behaviour's element.
        global_start, global_end: the block's predicted start and end, engine time, seconds.
        behavior_attrs: behaviour id -> attributes the XML form repeats on its element
            (``lexeme``, ``target``, ``mode`` as given: BML 1.0 requires ``lexeme`` on
            gesture and head, ``target`` on pointing and headDirectionShift).
    """

    block_id: str
    character_id: str | None
    behaviors: dict[str, dict[str, float]]
    behavior_types: dict[str, str] = field(default_factory=dict)
    global_start: float | None = None
    global_end: float | None = None
    behavior_attrs: dict[str, dict[str, str]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for beh, syncs in self.behaviors.items():
            for name, t in syncs.items():
                _finite(t, f"predicted time of {beh}:{name}")
        for what in ("global_start", "global_end"):
            v = getattr(self, what)
            if v is not None:
                _finite(v, what)


FeedbackEvent = BlockEvent | SyncEvent | WarningEvent | PredictionEvent


@dataclass(frozen=True)
class SubmitResult:
    """What ``submit`` decided.

    Attributes:
        block_id: the block.
        accepted: False when nothing of it will run (every warning says why).
        start_tick: the tick it starts at (``-1`` if not accepted).
        warnings: every warning of the block (also sent as feedback).
        predictions: one per character (also sent as feedback).
    """

    block_id: str
    accepted: bool
    start_tick: int
    warnings: list[WarningEvent]
    predictions: list[PredictionEvent]

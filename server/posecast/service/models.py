"""The REST API's models, split by direction: ``*Create`` / ``*Patch`` come in (strict:
unknown fields are errors), ``*Public`` go out. Validation at the edge only; inside the
service everything is plain dataclasses and arrays."""

from __future__ import annotations

import math
from typing import Annotated, Any

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

CHARACTER_ID_PATTERN = r"^[A-Za-z0-9_][A-Za-z0-9_.:-]{0,127}$"


def _finite(v: float) -> float:
    if not math.isfinite(v):
        raise ValueError("must be a finite number")
    return v


Finite = Annotated[float, AfterValidator(_finite)]
#: A point in the scene, metres: x (left of the default view), y (up), z (forward).
Vec3 = tuple[Finite, Finite, Finite]
CharacterId = Annotated[str, Field(pattern=CHARACTER_ID_PATTERN)]
ProfileIn = Annotated[
    str | dict[str, Any],
    Field(
        description="a preset name (default, calm, restless, fidgety, stoic) or an object of "
        "Profile fields, optionally with 'preset' naming the base",
        examples=["calm", {"preset": "calm", "pause_min": 1.5}],
    ),
]
EmotionIn = Annotated[
    dict[str, Any],
    Field(
        description="{evaluation, activation} in the unit disc, or {emotions: {name: "
        "intensity in [0, 1]}}",
        examples=[{"evaluation": 0.5, "activation": 0.3}, {"emotions": {"happiness": 0.8}}],
    ),
]


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid")


class CharacterCreate(_In):
    """A character to add. Everything is optional."""

    id: CharacterId | None = Field(default=None, description="unique id (default: generated)")
    name: str | None = Field(default=None, min_length=1, max_length=128, description="display name")
    profile: ProfileIn | None = None
    emotion: EmotionIn | None = Field(default=None, description="initial emotion (default neutral)")
    position: Vec3 = Field(
        default=(0.0, 0.0, 0.0), description="root position on the floor, metres"
    )
    heading: Finite = Field(default=0.0, description="facing, radians about +Y (0 faces +Z)")
    lod: int = Field(
        default=0, ge=0, le=3, description="level of detail: 0 full, >= 1 no posture noise"
    )
    seed: int | None = Field(
        default=None,
        ge=0,
        le=2**31 - 1,
        description="random seed (default: from the server seed and id)",
    )


class CharacterPatch(_In):
    """Fields to change; the others stay."""

    name: str | None = Field(default=None, min_length=1, max_length=128)
    profile: ProfileIn | None = None
    position: Vec3 | None = None
    heading: Finite | None = None
    lod: int | None = Field(default=None, ge=0, le=3)


class EmotionPublic(BaseModel):
    evaluation: float
    activation: float


class CharacterPublic(BaseModel):
    """A character as the server holds it (its requested state)."""

    id: str
    name: str
    index: int | None = Field(description="index in the stream's character table")
    profile: dict[str, Any]
    emotion: EmotionPublic
    position: tuple[float, float, float]
    heading: float
    lod: int
    seed: int | None
    created_tick: int
    face: dict[str, Any] | None = Field(
        None,
        description="the face at the last tick: weights (the 52 ARKit blendshapes by name, "
        "0..1) and eyes ([[yaw, pitch] of the left eye, of the right], radians); only in "
        "GET /v1/characters/{id}",
    )


class CharacterList(BaseModel):
    characters: list[CharacterPublic]
    count: int


class EmotionSet(BaseModel):
    """The emotion a character will approach from the next tick."""

    character: str
    evaluation: float
    activation: float
    source: str
    categories: dict[str, float] = Field(default_factory=dict)
    tick: int


class BmlAccepted(BaseModel):
    """A BML block accepted for realization (its feedback comes as it plays)."""

    block_id: str
    characters: list[str]
    start_tick: int = Field(description="the tick (frame number) the block starts at")
    warnings: list[dict[str, Any]]
    predictions: list[dict[str, Any]]


class BlockStatus(BaseModel):
    """What happened to a block so far: its feedback in order."""

    block_id: str
    character: str
    done: bool
    feedback: list[dict[str, Any]]


class Health(BaseModel):
    status: str
    version: str
    protocol: str
    tick_rate: float
    tick: int
    characters: int
    subscribers: int
    stream_connections: int
    control_connections: int
    skipped_ticks: int
    uptime_seconds: float
    database: dict[str, Any]
    bml: bool = Field(description="whether BML realization is available")
    stream_port: int | None = Field(
        default=None,
        description="TCP port of the broadcast pose stream (ws://HOST:PORT/v1/stream, same "
        "protocol as WS /v1/stream, cheaper per subscriber); null when it is off",
    )

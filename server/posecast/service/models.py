"""The REST API's models, split by direction: ``*Create`` / ``*Patch`` come in (strict:
unknown fields are errors), ``*Public`` go out. Validation at the edge only; inside the
service everything is plain dataclasses and arrays."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal, get_args

from pydantic import AfterValidator, BaseModel, ConfigDict, Discriminator, Field, Tag
from typing_extensions import TypedDict

from posecast.engine.idle.profile import MAX_NAME_LENGTH, MAX_PERFORMERS, PRESETS, RANGES
from posecast_protocol.limits import FLOOR_EXTENT, HEIGHT_EXTENT, MAX_HEADING

CHARACTER_ID_PATTERN = r"^[A-Za-z0-9_][A-Za-z0-9_.:-]{0,127}$"
#: Union members are tagged with names starting with this; error paths leave them out.
TAG = "~"


def _finite(v: float) -> float:
    if not math.isfinite(v):
        raise ValueError("must be a finite number")
    return v


def number(lo: float, hi: float, **kw: Any) -> Any:
    """The field of a JSON number (not a boolean, not a string), finite, in ``[lo, hi]``:
    ``Annotated[float, number(lo, hi)]``."""
    return Field(strict=True, ge=lo, le=hi, allow_inf_nan=False, **kw)


def integer(lo: int, hi: int, **kw: Any) -> Any:
    """The field of a JSON integer (not a boolean, a float or a string) in ``lo..hi``:
    ``Annotated[int, integer(lo, hi)]``."""
    return Field(strict=True, ge=lo, le=hi, **kw)


Finite = Annotated[float, AfterValidator(_finite)]
#: Scene coordinates, metres (posecast_protocol.limits): the floor's extent, a height.
FloorCoordinate = Annotated[float, number(-FLOOR_EXTENT, FLOOR_EXTENT)]
Height = Annotated[float, number(-HEIGHT_EXTENT, HEIGHT_EXTENT)]
#: A point in the scene, metres: x (left of the default view), y (up), z (forward).
Vec3 = tuple[FloorCoordinate, Height, FloorCoordinate]
Heading = Annotated[float, number(-MAX_HEADING, MAX_HEADING)]
CharacterId = Annotated[str, Field(pattern=CHARACTER_ID_PATTERN)]
Name = Annotated[str, Field(strict=True, min_length=1, max_length=128)]
PresetName = Literal["default", "acted", "calm", "restless", "fidgety", "stoic"]
assert set(get_args(PresetName)) == set(PRESETS), "PresetName must list engine.idle.profile.PRESETS"


class ProfileFields(TypedDict, total=False):
    """Profile fields (``engine.idle.profile.Profile``), each in its documented range;
    ``preset`` names the base the others change."""

    __pydantic_config__ = ConfigDict(extra="forbid")  # type: ignore[misc]

    preset: PresetName
    name: Annotated[str, Field(strict=True, max_length=MAX_NAME_LENGTH)]
    pause_min: Annotated[float, number(*RANGES["pause_min"], description="minimum rest, seconds")]
    pause_offset: Annotated[
        float, number(*RANGES["pause_offset"], description="maximum extra rest, seconds")
    ]
    alpha: Annotated[float, number(*RANGES["alpha"], description="pause adaptation (equation 2)")]
    beta: Annotated[float, number(*RANGES["beta"], description="pause adaptation (equation 2)")]
    adapt_pause: Annotated[bool, Field(strict=True)]
    noise_amplitude: Annotated[
        float, number(*RANGES["noise_amplitude"], description="posture noise scale")
    ]
    noise_speed: Annotated[
        float, number(*RANGES["noise_speed"], description="posture noise frequency scale")
    ]
    speed: Annotated[float, number(*RANGES["speed"], description="clip playback speed")]
    supplemental_rate: Annotated[
        float, number(*RANGES["supplemental_rate"], description="probability")
    ]
    performers: Annotated[
        list[Annotated[str, Field(strict=True, min_length=1, max_length=MAX_NAME_LENGTH)]],
        Field(max_length=MAX_PERFORMERS),
    ]
    blend_time: Annotated[float, number(*RANGES["blend_time"], description="cross-fade, seconds")]
    emotion_tau: Annotated[
        float, number(*RANGES["emotion_tau"], description="emotion smoothing, seconds")
    ]
    emotional_posture: Annotated[float, number(*RANGES["emotional_posture"], description="weight")]
    sway: Annotated[float, number(*RANGES["sway"], description="pelvis travel of balance shifts")]
    foot_motion: Annotated[
        float, number(*RANGES["foot_motion"], description="planted-foot wander, metres")
    ]
    one_performer: Annotated[bool, Field(strict=True)]
    individuality: Annotated[
        float, number(*RANGES["individuality"], description="spread of per-character traits")
    ]


def _profile_form(v: Any) -> str:
    return TAG + ("preset" if isinstance(v, str) else "fields")


ProfileIn = Annotated[
    Annotated[PresetName, Tag(TAG + "preset")] | Annotated[ProfileFields, Tag(TAG + "fields")],
    Discriminator(_profile_form),
    Field(
        description="a preset name (default, acted, calm, restless, fidgety, stoic) or an "
        "object of Profile fields, optionally with 'preset' naming the base",
        examples=["calm", {"preset": "calm", "pause_min": 1.5}],
    ),
]


class EmotionDisc(TypedDict):
    """A point of the activation-evaluation disc (outside it: projected onto it)."""

    __pydantic_config__ = ConfigDict(extra="forbid")  # type: ignore[misc]

    evaluation: Annotated[float, number(-1.0, 1.0)]
    activation: Annotated[float, number(-1.0, 1.0)]


class EmotionCategories(TypedDict):
    """Named emotions (big6 and others) with intensities."""

    __pydantic_config__ = ConfigDict(extra="forbid")  # type: ignore[misc]

    emotions: Annotated[
        dict[
            Annotated[str, Field(min_length=1, max_length=128)], Annotated[float, number(0.0, 1.0)]
        ],
        Field(max_length=32),
    ]


def _emotion_form(v: Any) -> str:
    return TAG + ("categories" if isinstance(v, dict) and "emotions" in v else "disc")


EmotionIn = Annotated[
    Annotated[EmotionDisc, Tag(TAG + "disc")]
    | Annotated[EmotionCategories, Tag(TAG + "categories")],
    Discriminator(_emotion_form),
    Field(
        description="{evaluation, activation} in [-1, 1] (the unit disc), or {emotions: "
        "{name: intensity in [0, 1]}}",
        examples=[{"evaluation": 0.5, "activation": 0.3}, {"emotions": {"happiness": 0.8}}],
    ),
]


class _In(BaseModel):
    model_config = ConfigDict(extra="forbid")


class CharacterCreate(_In):
    """A character to add. Everything is optional."""

    id: CharacterId | None = Field(default=None, description="unique id (default: generated)")
    name: Name | None = Field(default=None, description="display name")
    profile: ProfileIn | None = None
    emotion: EmotionIn | None = Field(default=None, description="initial emotion (default neutral)")
    position: Vec3 = Field(
        default=(0.0, 0.0, 0.0),
        description=f"root position on the floor, metres (|x|, |z| <= {FLOOR_EXTENT:g}, "
        f"|y| <= {HEIGHT_EXTENT:g})",
    )
    heading: Heading = Field(
        default=0.0, description="facing, radians about +Y (0 faces +Z), within one turn"
    )
    lod: Annotated[int, integer(0, 3)] = Field(
        default=0, description="level of detail: 0 full, >= 1 no posture noise"
    )
    seed: Annotated[int, integer(0, 2**31 - 1)] | None = Field(
        default=None, description="random seed (default: from the server seed and id)"
    )


class CharacterPatch(_In):
    """Fields to change; the others stay."""

    name: Name | None = None
    profile: ProfileIn | None = None
    position: Vec3 | None = None
    heading: Heading | None = None
    lod: Annotated[int, integer(0, 3)] | None = None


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
    status: str = Field(
        description="ok; degraded (ticks failing or characters isolated within the last "
        "10 s: see reasons); shutting_down"
    )
    reasons: list[str] = Field(default_factory=list, description="why it is degraded")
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
    state: dict[str, Any] | None = Field(
        default=None,
        description="the state store: durable (false: --no-state), engine snapshots written, "
        "characters restored at the start and the tick of the snapshot they resumed from",
    )
    role: str | None = Field(
        default=None, description="gateway, on a cluster's gateway (absent: one process)"
    )
    shards: list[dict[str, Any]] | None = Field(
        default=None,
        description="a gateway's engine shards: id, characters, the last tick merged from "
        "it, and whether it is alive (heartbeat within 1.5 s)",
    )

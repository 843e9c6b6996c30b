"""``GET /v1/characters/{id}/timeline``: what a character's motion program did over the
last minute and does now (``service.timeline`` keeps it)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Request
from pydantic import BaseModel, Field

from ..errors import error_responses
from ..timeline import SECONDS
from .deps import State, StreamDep, engine

router = APIRouter(tags=["characters"])


class _Emotion(BaseModel):
    evaluation: float
    activation: float


class MotionNow(BaseModel):
    phase: str = Field(description="rest, shift (a balance shift) or supplemental")
    clip: int = Field(description="the database clip playing (held while resting)")
    clip_name: str | None
    posture: str = Field(description="resting posture: left, right or both (feet)")
    next_decision_tick: int = Field(description="tick at which the program decides again")
    emotion: _Emotion
    emotion_target: _Emotion


class Decision(BaseModel):
    tick: int
    kind: str = Field(description="rest, shift or supplemental")
    clip: int
    clip_name: str | None
    from_: str = Field(alias="from", description="resting posture before")
    to: str = Field(description="resting posture after")
    rest_ticks: int | None = Field(description="length of a rest, ticks")
    emotion: _Emotion = Field(description="the emotion the decision was taken with")
    matched: bool = Field(description="a clip made for that emotion was found")


class SyncPoint(BaseModel):
    name: str
    predicted_time: float | None = Field(description="seconds after the block's start")
    predicted_tick: int | None = Field(description="the tick it is due at")
    reached_time: float | None
    reached_tick: int | None = Field(description="the tick its syncPointProgress came at")


class Behaviour(BaseModel):
    id: str
    type: str | None
    what: str | None = Field(description="its lexeme (gesture, head, ...) or words (speech)")
    sync_points: list[SyncPoint]


class BlockTimeline(BaseModel):
    block_id: str
    start_tick: int | None
    predicted_end_tick: int | None
    started_tick: int | None
    ended_tick: int | None
    interrupted: bool
    behaviors: list[Behaviour]
    warnings: list[dict[str, str]]


class EmotionSeries(BaseModel):
    every_ticks: int
    ticks: list[int]
    evaluation: list[float]
    activation: list[float]


class TimelinePublic(BaseModel):
    """A character's recent motion program (``GET /v1/characters/{id}/timeline``)."""

    character: str
    tick: int = Field(description="the last tick")
    tick_rate: float
    since_tick: int
    now: MotionNow | None
    motion: list[Decision]
    blocks: list[BlockTimeline]
    emotion: EmotionSeries


@router.get(
    "/v1/characters/{char_id}/timeline",
    response_model=TimelinePublic,
    dependencies=[StreamDep],
    responses=error_responses(401, 403, 404, 422, 429, 503),
)
async def get_timeline(
    char_id: str,
    st: State,
    request: Request,
    seconds: Annotated[
        float, Query(gt=0.0, le=SECONDS, description="how far back, seconds")
    ] = SECONDS,
) -> Any:
    """What the character's motion program did over the last ``seconds``: its rests,
    balance shifts and supplemental idles (clip, resting posture from and to), its BML
    blocks (behaviours, sync points as predicted and as reached), its emotion sampled at
    5 Hz, and what it does now (phase, clip, posture, the tick of its next decision).
    Ticks are the stream's frame numbers."""
    if st.cluster is not None:
        return await st.cluster.forward(request, char_id)
    st.roster.get(char_id)
    state = await engine(st.host.call(lambda sim: sim.motion_state(char_id)))
    return st.timeline.view(char_id, seconds, st.timeline.now(state))

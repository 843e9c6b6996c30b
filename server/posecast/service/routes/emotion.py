"""``PUT /v1/characters/{id}/emotion``: the emotion a character approaches (control scope)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request

from ...formats.emotionml import EmotionRequest
from ..errors import error_responses
from ..models import EmotionSet
from .deps import (
    ControlDep,
    State,
    document_body,
    engine,
    json_body,
    media_type,
    unsupported,
)

router = APIRouter()

EMOTIONML_TYPES = ("application/emotionml+xml", "application/xml", "text/xml")

EMOTION_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {
                "schema": {"type": "object"},
                "examples": {
                    "disc": {"value": {"evaluation": 0.6, "activation": 0.4}},
                    "discrete": {"value": {"emotions": {"happiness": 0.8}}},
                },
            },
            "application/emotionml+xml": {"schema": {"type": "string"}},
        },
    }
}


@router.put(
    "/v1/characters/{char_id}/emotion",
    response_model=EmotionSet,
    tags=["behaviour"],
    dependencies=[ControlDep],
    openapi_extra=EMOTION_BODY,
    responses=error_responses(400, 401, 403, 404, 413, 415, 422, 429, 503),
)
async def put_emotion(char_id: str, request: Request, st: State) -> Any:
    """Set the emotion the character approaches (activation-evaluation disc)."""
    if st.cluster is not None:
        return await st.cluster.forward(request, char_id)
    st.roster.get(char_id)
    mt = media_type(request)
    req: EmotionRequest
    if mt == "application/json":
        req = st.control.parse_emotion(await json_body(request, "emotion"), "json")
    elif mt in EMOTIONML_TYPES:
        req = st.control.parse_emotion(await document_body(request, "EmotionML"), "emotionml")
    else:
        raise unsupported(request, ("application/json", "application/emotionml+xml"))
    tick = await engine(st.control.set_emotion(char_id, req))
    return EmotionSet(
        character=char_id,
        evaluation=req.evaluation,
        activation=req.activation,
        source=req.source,
        categories=req.categories,
        tick=tick,
    )

"""``/v1/characters/{id}/bml``: realize a BML block, read its feedback (control scope)."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request

from ..errors import error_responses
from ..models import BlockStatus, BmlAccepted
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
errs = error_responses

XML_TYPES = ("application/xml", "text/xml", "application/bml+xml")

BML_BODY = {
    "requestBody": {
        "required": True,
        "description": "a BML 1.0 block as XML, or its JSON form",
        "content": {
            "application/xml": {
                "schema": {"type": "string"},
                "example": '<bml xmlns="http://www.bml-initiative.org/bml/bml-1.0" id="bml1">'
                '<gesture id="g1" lexeme="wave" mode="RIGHT_HAND"/></bml>',
            },
            "application/json": {
                "schema": {"type": "object"},
                "example": {
                    "id": "bml1",
                    "behaviors": [{"type": "gesture", "id": "g1", "lexeme": "beat"}],
                },
            },
        },
    }
}


@router.post(
    "/v1/characters/{char_id}/bml",
    status_code=202,
    response_model=BmlAccepted,
    tags=["behaviour"],
    dependencies=[ControlDep],
    openapi_extra=BML_BODY,
    responses=errs(400, 401, 403, 404, 413, 415, 422, 429, 503),
)
async def post_bml(char_id: str, request: Request, st: State) -> Any:
    """Realize a BML block on this character (and any other its characterId names).

    Scheduling problems come back as ``warnings`` (BML warningFeedback); the block's
    progress is at ``GET .../bml/{block_id}`` and on a control socket.
    """
    if st.cluster is not None:
        return await st.cluster.forward(request, char_id)
    st.roster.get(char_id)
    mt = media_type(request)
    if mt in XML_TYPES:
        block = st.control.parse_bml(await document_body(request, "BML"), "xml")
    elif mt == "application/json":
        block = st.control.parse_bml(await json_body(request, "BML"), "json")
    else:
        raise unsupported(request, (*XML_TYPES, "application/json"))
    chars = st.control.check_bml(block, char_id)
    return await engine(st.control.submit_bml(block, chars))


@router.get(
    "/v1/characters/{char_id}/bml/{block_id}",
    response_model=BlockStatus,
    tags=["behaviour"],
    dependencies=[ControlDep],
    responses=errs(401, 403, 404, 429),
)
async def get_block(
    char_id: str,
    block_id: str,
    st: State,
    request: Request,
    wait: Annotated[
        float,
        Query(ge=0.0, le=60.0, description="seconds to wait for the block to end (long poll)"),
    ] = 0.0,
) -> Any:
    """The feedback of a block so far; with ``wait``, answer when it ends (or times out)."""
    if st.cluster is not None:
        return await st.cluster.forward(request, char_id, timeout=wait)
    rec = st.control.block(char_id, block_id)
    if wait > 0 and not rec.done:
        loop = asyncio.get_running_loop()
        t_end = loop.time() + wait
        while not rec.done and (left := t_end - loop.time()) > 0:
            try:
                async with asyncio.timeout(left):
                    await rec.changed.wait()
            except TimeoutError:
                break
    return BlockStatus(
        block_id=block_id, character=char_id, done=rec.done, feedback=list(rec.feedback)
    )

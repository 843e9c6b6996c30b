"""``/v1/recordings``: record the stream on the server, follow it, export the take
(``service.recording`` keeps the recordings)."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query, Request, Response

from posecast_protocol.errors import ErrorCode

from ...formats.take import MEDIA_TYPES, TakeError, export_bytes
from ..errors import ApiError, error_responses
from ..recording import MAX_SECONDS, RecordingCreate, RecordingPublic, Recordings
from .deps import ControlDep, State, StreamDep

router = APIRouter(tags=["recordings"])
errs = error_responses


async def recordings_of(request: Request) -> Recordings:
    """The app's :class:`Recordings` (``app.state.recordings``, set by ``create_app``)."""
    recs: Recordings = request.app.state.recordings
    return recs


#: A route parameter that receives the app's recordings.
Recs = Annotated[Recordings, Depends(recordings_of)]


@router.post(
    "/v1/recordings",
    status_code=202,
    response_model=RecordingPublic,
    dependencies=[ControlDep],
    responses=errs(400, 401, 403, 404, 422, 429),
)
async def create(
    body: RecordingCreate, response: Response, st: State, recs: Recs
) -> RecordingPublic:
    """Record characters (or the crowd) for ``seconds`` from the next tick."""
    rec = recs.start(st, body)
    response.headers["Location"] = f"/v1/recordings/{rec.id}"
    return rec.public()


@router.get(
    "/v1/recordings",
    response_model=list[RecordingPublic],
    dependencies=[StreamDep],
    responses=errs(401, 403, 429),
)
def list_recordings(recs: Recs) -> list[Any]:
    return [rec.public() for rec in recs.items.values()]


@router.get(
    "/v1/recordings/{rec_id}",
    response_model=RecordingPublic,
    dependencies=[StreamDep],
    responses=errs(401, 403, 404, 429),
)
async def get_recording(
    rec_id: str,
    recs: Recs,
    wait: Annotated[
        float, Query(ge=0.0, le=MAX_SECONDS + 30, description="seconds to wait for the end")
    ] = 0.0,
) -> Any:
    rec = recs.get(rec_id)
    if wait > 0 and not rec.done.is_set():
        try:
            async with asyncio.timeout(wait):
                await rec.done.wait()
        except TimeoutError:
            pass
    # the recorder's task has finished its bookkeeping once done is set and it returns
    if rec.task is not None and rec.done.is_set() and not rec.task.done():
        await asyncio.sleep(0)
    return rec.public()


@router.get(
    "/v1/recordings/{rec_id}/export",
    dependencies=[StreamDep],
    responses={
        200: {
            "description": "the take as a file",
            "content": {m: {} for m in sorted(set(MEDIA_TYPES.values()))},
        },
        **errs(400, 401, 403, 404, 409, 429),
    },
)
async def export(
    rec_id: str,
    recs: Recs,
    format: Annotated[
        Literal["bvh", "usda", "usdc", "usd", "csv"],
        Query(description="file format (csv: one character's face, beside its BVH)"),
    ] = "usda",
    character: Annotated[
        list[str] | None, Query(description="character id(s); BVH takes exactly one")
    ] = None,
) -> Response:
    """The take as BVH (one character), USD (any; the faces as blendShapes) or CSV (one
    character's face), at the recording's frame rate."""
    rec = recs.get(rec_id)
    if rec.status == "recording":
        raise ApiError(409, ErrorCode.RECORDING_IN_PROGRESS, f"recording {rec_id} is not done yet")
    if rec.status == "failed" and not rec.num_frames:
        raise ApiError(409, ErrorCode.RECORDING_FAILED, rec.error or "the recording failed")
    if format in ("bvh", "csv") and (character is None or len(character) != 1):
        if character is None and len(rec.ids) == 1:
            character = [rec.ids[0]]
        else:
            holds = (
                "BVH holds one skeleton" if format == "bvh" else "a face CSV holds one character"
            )
            raise ApiError(
                400,
                ErrorCode.INVALID_FIELD,
                f"character: {holds}; name exactly one of {', '.join(rec.ids[:10])}",
            )
    try:
        take = rec.take()
        data = await asyncio.to_thread(export_bytes, take, format, character)
    except TakeError as e:
        raise ApiError(400, ErrorCode.INVALID_FIELD, str(e)) from None
    except ImportError as e:
        raise ApiError(501, ErrorCode.USD_UNAVAILABLE, str(e)) from None
    name = rec_id if not character or len(character) != 1 else f"{rec_id}-{character[0]}"
    return Response(
        data,
        media_type=MEDIA_TYPES[format],
        headers={"Content-Disposition": f'attachment; filename="{name}.{format}"'},
    )


@router.post(
    "/v1/recordings/{rec_id}/stop",
    response_model=RecordingPublic,
    dependencies=[ControlDep],
    responses=errs(401, 403, 404, 429),
)
async def stop(rec_id: str, recs: Recs) -> Any:
    """End a recording now; what it recorded stays for export (``stopped`` true)."""
    return (await recs.stop(rec_id)).public()


@router.delete(
    "/v1/recordings/{rec_id}",
    status_code=204,
    dependencies=[ControlDep],
    responses=errs(401, 403, 404, 429),
)
async def delete(rec_id: str, recs: Recs) -> Response:
    """Stop (if running) and forget a recording."""
    await recs.delete(rec_id)
    return Response(status_code=204)

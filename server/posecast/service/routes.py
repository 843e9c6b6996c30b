"""The REST API under ``/v1`` (and ``/metrics``), documented by the OpenAPI page."""

from __future__ import annotations

import asyncio
import json
import math
from collections.abc import Awaitable, Callable
from typing import Annotated, Any, TypeVar

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.responses import PlainTextResponse

from posecast.engine.simulation import Simulation

from ..formats.emotionml import EmotionRequest
from .auth import AuthError, Principal
from .characters import profile_from
from .control import engine_error
from .errors import ApiError, error_responses
from .host import CharacterSpec, EngineStopped
from .models import (
    BlockStatus,
    BmlAccepted,
    CharacterCreate,
    CharacterList,
    CharacterPatch,
    CharacterPublic,
    EmotionSet,
    Health,
)
from .settings import Scope
from .state import ServiceState, database_info

T = TypeVar("T")

#: How long a request waits for the tick that applies it before answering 503.
ENGINE_TIMEOUT = 10.0

XML_TYPES = ("application/xml", "text/xml", "application/bml+xml")
EMOTIONML_TYPES = ("application/emotionml+xml", "application/xml", "text/xml")


def state_of(request: Request) -> ServiceState:
    st: ServiceState = request.app.state.posecast
    return st


State = Annotated[ServiceState, Depends(state_of)]


def need(scope: Scope | None) -> Callable[[Request], Principal]:
    """A dependency: the request's principal, checked for ``scope`` and rate limited."""

    def dep(request: Request) -> Principal:
        st = state_of(request)
        client = request.client.host if request.client else None
        try:
            principal = st.auth.authenticate(request.headers, None, client)
            if scope is not None:
                st.auth.require(principal, scope, f"{request.method} {request.url.path}")
        except AuthError as e:
            raise e.to_api_error() from None
        wait = st.limiter.check(principal.id)
        if wait > 0:
            raise st.limiter.api_error(wait)
        return principal

    return dep


StreamDep = Depends(need(Scope.STREAM))
ControlDep = Depends(need(Scope.CONTROL))
AdminDep = Depends(need(Scope.ADMIN))


async def engine(fut: Awaitable[T]) -> T:
    """Await an engine operation; its failures become REST errors."""
    try:
        async with asyncio.timeout(ENGINE_TIMEOUT):
            return await fut
    except TimeoutError:
        raise ApiError(503, "engine_unavailable", "the engine did not tick in time") from None
    except ApiError:
        raise
    except EngineStopped as e:
        raise ApiError(503, "engine_unavailable", str(e)) from None
    except Exception as e:
        raise engine_error(e) from None


def media_type(request: Request) -> str:
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


async def json_body(request: Request) -> Any:
    raw = await request.body()
    try:
        return json.loads(raw, parse_constant=_no_constant)
    except (ValueError, UnicodeDecodeError) as e:
        raise ApiError(400, "malformed_json", f"invalid JSON: {e}") from None


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not allowed in JSON")


def unsupported(request: Request, allowed: tuple[str, ...]) -> ApiError:
    got = media_type(request) or "none"
    return ApiError(
        415,
        "unsupported_media_type",
        f"Content-Type {got!r} is not accepted here; use one of: {', '.join(allowed)}",
    )


def build_router() -> APIRouter:
    r = APIRouter()
    errs = error_responses

    @r.get("/v1/health", response_model=Health, tags=["server"], summary="Liveness and load")
    def health(st: State) -> dict[str, Any]:
        return st.health()

    # ---------------------------------------------------------------- characters
    @r.get(
        "/v1/characters",
        response_model=CharacterList,
        tags=["characters"],
        dependencies=[StreamDep],
        responses=errs(401, 403, 429),
    )
    def list_characters(st: State) -> CharacterList:
        recs = [rec.public() for rec in st.roster.list()]
        return CharacterList(characters=recs, count=len(recs))

    @r.post(
        "/v1/characters",
        status_code=201,
        response_model=CharacterPublic,
        tags=["characters"],
        dependencies=[AdminDep],
        responses=errs(400, 401, 403, 409, 413, 422, 429),
    )
    async def create_character(body: CharacterCreate, st: State, response: Response) -> Any:
        """Add a character; it appears in the stream from the next tick."""
        profile = profile_from(body.profile)
        emotion = (0.0, 0.0)
        if body.emotion is not None:
            emotion = st.control.parse_emotion(body.emotion, "json").point
        cid = body.id or st.roster.new_id()
        spec = CharacterSpec(
            cid,
            body.name or cid,
            profile,
            emotion,
            body.position,
            body.heading,
            body.lod,
            body.seed,
        )
        rec = st.roster.reserve(spec)
        try:
            rec.index = await engine(st.host.add_character(spec))
        except ApiError:
            st.roster.discard(cid)
            raise
        rec.created_tick = st.host.tick
        response.headers["Location"] = f"/v1/characters/{cid}"
        return rec.public()

    @r.get(
        "/v1/characters/{char_id}",
        response_model=CharacterPublic,
        tags=["characters"],
        dependencies=[StreamDep],
        responses=errs(401, 403, 404, 429),
    )
    def get_character(char_id: str, st: State) -> Any:
        return st.roster.get(char_id).public()

    @r.patch(
        "/v1/characters/{char_id}",
        response_model=CharacterPublic,
        tags=["characters"],
        dependencies=[AdminDep],
        responses=errs(400, 401, 403, 404, 413, 422, 429),
    )
    async def patch_character(char_id: str, body: CharacterPatch, st: State) -> Any:
        """Change profile, level of detail, position or heading (from the next tick)."""
        rec = st.roster.get(char_id)
        changes: dict[str, Any] = {}
        if body.profile is not None:
            changes["profile"] = profile_from(body.profile, rec.spec.profile)
        for name in ("name", "position", "heading", "lod"):
            v = getattr(body, name)
            if v is not None:
                changes[name] = v
        await engine(st.host.call(lambda sim: _apply_patch(sim, char_id, changes)))
        rec.update(**changes)
        return rec.public()

    @r.delete(
        "/v1/characters/{char_id}",
        status_code=204,
        tags=["characters"],
        dependencies=[AdminDep],
        responses=errs(401, 403, 404, 429),
    )
    async def delete_character(char_id: str, st: State) -> Response:
        """Remove a character; it leaves the stream at the next tick."""
        st.roster.get(char_id)
        st.roster.discard(char_id)
        await engine(st.host.remove_character(char_id))
        return Response(status_code=204)

    # ---------------------------------------------------------------- BML
    bml_body = {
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

    @r.post(
        "/v1/characters/{char_id}/bml",
        status_code=202,
        response_model=BmlAccepted,
        tags=["behaviour"],
        dependencies=[ControlDep],
        openapi_extra=bml_body,
        responses=errs(400, 401, 403, 404, 413, 415, 422, 429, 503),
    )
    async def post_bml(char_id: str, request: Request, st: State) -> Any:
        """Realize a BML block on this character (and any other its characterId names).

        Scheduling problems come back as ``warnings`` (BML warningFeedback); the block's
        progress is at ``GET .../bml/{block_id}`` and on a control socket.
        """
        st.roster.get(char_id)
        mt = media_type(request)
        if mt in XML_TYPES:
            block = st.control.parse_bml(await request.body(), "xml")
        elif mt == "application/json":
            block = st.control.parse_bml(await json_body(request), "json")
        else:
            raise unsupported(request, (*XML_TYPES, "application/json"))
        chars = st.control.check_bml(block, char_id)
        return await engine(st.control.submit_bml(block, chars))

    @r.get(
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
        wait: Annotated[
            float,
            Query(ge=0.0, le=60.0, description="seconds to wait for the block to end (long poll)"),
        ] = 0.0,
    ) -> Any:
        """The feedback of a block so far; with ``wait``, answer when it ends (or times out)."""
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

    # ---------------------------------------------------------------- emotion
    emotion_body = {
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

    @r.put(
        "/v1/characters/{char_id}/emotion",
        response_model=EmotionSet,
        tags=["behaviour"],
        dependencies=[ControlDep],
        openapi_extra=emotion_body,
        responses=errs(400, 401, 403, 404, 413, 415, 422, 429, 503),
    )
    async def put_emotion(char_id: str, request: Request, st: State) -> Any:
        """Set the emotion the character approaches (activation-evaluation disc)."""
        st.roster.get(char_id)
        mt = media_type(request)
        req: EmotionRequest
        if mt == "application/json":
            req = st.control.parse_emotion(await json_body(request), "json")
        elif mt in EMOTIONML_TYPES:
            req = st.control.parse_emotion(await request.body(), "emotionml")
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

    # ---------------------------------------------------------------- reference data
    @r.get(
        "/v1/database", tags=["reference"], dependencies=[StreamDep], responses=errs(401, 403, 429)
    )
    def get_database(st: State) -> dict[str, Any]:
        """What the motion database holds."""
        return _finite_json(database_info(st.db))

    @r.get(
        "/v1/lexicon", tags=["reference"], dependencies=[StreamDep], responses=errs(401, 403, 429)
    )
    def get_lexicon(st: State) -> dict[str, Any]:
        """The gesture lexemes with their sync points, styles and modes."""
        entries = st.lexicon.entries()
        return {"lexemes": sorted({e["lexeme"] for e in entries}), "entries": entries}

    @r.get(
        "/v1/skeleton", tags=["reference"], dependencies=[StreamDep], responses=errs(401, 403, 429)
    )
    def get_skeleton(st: State) -> dict[str, Any]:
        """The skeleton every frame refers to (the stream's ``schema`` message)."""
        return st.schema_message

    @r.get(
        "/metrics",
        response_class=PlainTextResponse,
        tags=["server"],
        dependencies=[AdminDep],
        responses=errs(401, 403, 429),
    )
    def metrics(st: State) -> PlainTextResponse:
        """Prometheus text format."""
        return PlainTextResponse(st.metrics.render(), media_type="text/plain; version=0.0.4")

    return r


def _apply_patch(sim: Simulation, char_id: str, changes: dict[str, Any]) -> None:
    sim.get(char_id)
    if "profile" in changes:
        sim.set_profile(char_id, changes["profile"])
    if "lod" in changes:
        sim.set_lod(char_id, changes["lod"])
    if "position" in changes or "heading" in changes:
        sim.set_placement(char_id, changes.get("position"), changes.get("heading"))


def _finite_json(v: Any) -> Any:
    """JSON-safe copy (NaN and infinities become None)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _finite_json(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_finite_json(x) for x in v]
    return v

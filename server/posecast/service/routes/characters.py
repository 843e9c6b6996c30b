"""``/v1/characters``: list, create, read, change and delete the crowd's characters."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response

from posecast.engine.simulation import Simulation

from ..characters import profile_from
from ..errors import ApiError, error_responses
from ..host import CharacterSpec
from ..models import CharacterCreate, CharacterList, CharacterPatch, CharacterPublic
from .deps import AdminDep, State, StreamDep, engine

router = APIRouter()
errs = error_responses


@router.get(
    "/v1/characters",
    response_model=CharacterList,
    tags=["characters"],
    dependencies=[StreamDep],
    responses=errs(401, 403, 429),
)
async def list_characters(st: State) -> Any:
    if st.cluster is not None:
        return await st.cluster.list()
    recs = [rec.public() for rec in st.roster.list()]
    return CharacterList(characters=recs, count=len(recs))


@router.post(
    "/v1/characters",
    status_code=201,
    response_model=CharacterPublic,
    tags=["characters"],
    dependencies=[AdminDep],
    responses=errs(400, 401, 403, 409, 413, 422, 429),
)
async def create_character(
    body: CharacterCreate, st: State, response: Response, request: Request
) -> Any:
    """Add a character; it appears in the stream from the next tick."""
    if st.cluster is not None:
        return await st.cluster.create(request, body.id)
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


@router.get(
    "/v1/characters/{char_id}",
    response_model=CharacterPublic,
    tags=["characters"],
    dependencies=[StreamDep],
    responses=errs(401, 403, 404, 429),
)
async def get_character(char_id: str, st: State, request: Request) -> Any:
    """The character's requested state, and its face at the last tick (``face``)."""
    if st.cluster is not None:
        return await st.cluster.forward(request, char_id)
    pub = st.roster.get(char_id).public()

    def face_of(sim: Simulation) -> Any:
        if sim.face is None or char_id not in sim.characters:
            return None
        return sim.face.of(sim.get(char_id).slot)

    pub.face = await engine(st.host.call(face_of))
    return pub


@router.patch(
    "/v1/characters/{char_id}",
    response_model=CharacterPublic,
    tags=["characters"],
    dependencies=[AdminDep],
    responses=errs(400, 401, 403, 404, 413, 422, 429),
)
async def patch_character(char_id: str, body: CharacterPatch, st: State, request: Request) -> Any:
    """Change profile, level of detail, position or heading (from the next tick)."""
    if st.cluster is not None:
        return await st.cluster.forward(request, char_id)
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


@router.delete(
    "/v1/characters/{char_id}",
    status_code=204,
    tags=["characters"],
    dependencies=[AdminDep],
    responses=errs(401, 403, 404, 429),
)
async def delete_character(char_id: str, st: State, request: Request) -> Response:
    """Remove a character; it leaves the stream at the next tick."""
    if st.cluster is not None:
        forwarded: Response = await st.cluster.forward(request, char_id)
        return forwarded
    st.roster.get(char_id)
    st.roster.discard(char_id)
    await engine(st.host.remove_character(char_id))
    return Response(status_code=204)


def _apply_patch(sim: Simulation, char_id: str, changes: dict[str, Any]) -> None:
    sim.get(char_id)
    if "profile" in changes:
        sim.set_profile(char_id, changes["profile"])
    if "lod" in changes:
        sim.set_lod(char_id, changes["lod"])
    if "position" in changes or "heading" in changes:
        sim.set_placement(char_id, changes.get("position"), changes.get("heading"))

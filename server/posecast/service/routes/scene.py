"""``/v1/scene/points``: named points of the scene, the targets of gaze, pointing and head
direction shifts in BML (``target="stage"``); kept across restarts (``durable``)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Path, Response
from pydantic import BaseModel, ConfigDict, Field

from posecast_protocol.errors import ErrorCode

from ..errors import ApiError, error_responses
from ..models import Vec3
from .deps import ControlDep, State, StreamDep, engine

router = APIRouter()
errs = error_responses

#: Points a server holds.
MAX_POINTS = 1000
#: A point's name: what BML ``target`` attributes refer to (no spaces, no commas).
POINT_NAME = r"^[A-Za-z0-9_][A-Za-z0-9_.:-]{0,127}$"
PointName = Annotated[str, Path(pattern=POINT_NAME, description="the point's name")]


class PointIn(BaseModel):
    """Where a named point is."""

    model_config = ConfigDict(extra="forbid")

    position: Vec3 = Field(description="metres in the scene (x, y up, z)")


class PointPublic(BaseModel):
    name: str
    position: tuple[float, float, float]


@router.get("/v1/scene/points", tags=["behaviour"], dependencies=[StreamDep],
            responses=errs(401, 403, 429))  # fmt: skip
def list_points(st: State) -> dict[str, Any]:
    """The named points, name -> [x, y, z] metres."""
    if st.cluster is not None:
        points = dict(st.cluster.points)
    else:
        points = dict(st.realizer.points) if st.realizer is not None else {}
    return {"points": {k: list(v) for k, v in sorted(points.items())}}


@router.put("/v1/scene/points/{name}", response_model=PointPublic, tags=["behaviour"],
            dependencies=[ControlDep], responses=errs(401, 403, 409, 422, 429, 503))  # fmt: skip
async def put_point(name: PointName, body: PointIn, st: State) -> Any:
    """Name (or move) a point; BML blocks submitted from the next tick may target it."""
    pos = (float(body.position[0]), float(body.position[1]), float(body.position[2]))
    if st.cluster is not None:  # in the cluster's store, then on every shard
        if name not in st.cluster.points and len(st.cluster.points) >= MAX_POINTS:
            raise ApiError(409, ErrorCode.LIMIT_EXCEEDED, f"the scene holds {MAX_POINTS} points")
        await st.cluster.put_point(name, pos)
        return PointPublic(name=name, position=pos)
    realizer = st.realizer
    if realizer is None:
        raise ApiError(503, ErrorCode.BML_UNAVAILABLE, "this server has no BML realizer")
    if name not in realizer.points and len(realizer.points) >= MAX_POINTS:
        raise ApiError(409, ErrorCode.LIMIT_EXCEEDED, f"the scene holds {MAX_POINTS} points")
    st.durable.put("point", name, {"position": list(pos)})  # before it is acknowledged
    await engine(st.host.call(lambda sim: realizer.set_point(name, pos)))
    return PointPublic(name=name, position=pos)


@router.delete("/v1/scene/points/{name}", status_code=204, tags=["behaviour"],
               dependencies=[ControlDep], responses=errs(401, 403, 404, 429))  # fmt: skip
async def delete_point(name: PointName, st: State) -> Response:
    if st.cluster is not None:
        if name not in st.cluster.points:
            raise ApiError(404, ErrorCode.NOT_FOUND, f"no scene point {name!r}")
        await st.cluster.delete_point(name)
        return Response(status_code=204)
    realizer = st.realizer
    if realizer is None or name not in realizer.points:
        raise ApiError(404, ErrorCode.NOT_FOUND, f"no scene point {name!r}")
    st.durable.delete("point", name)
    await engine(st.host.call(lambda sim: realizer.remove_point(name)))
    return Response(status_code=204)

"""``GET /metrics``: the Prometheus text (admin scope)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import PlainTextResponse

from ..errors import error_responses
from .deps import AdminDep, State

router = APIRouter()


@router.get(
    "/metrics",
    response_class=PlainTextResponse,
    tags=["server"],
    dependencies=[AdminDep],
    responses=error_responses(401, 403, 429),
)
def metrics(st: State) -> PlainTextResponse:
    """Prometheus text format."""
    return PlainTextResponse(st.metrics.render(), media_type="text/plain; version=0.0.4")

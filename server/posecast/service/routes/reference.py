"""``/v1/database``, ``/v1/lexicon``, ``/v1/skeleton``: what the server animates with
(stream scope)."""

from __future__ import annotations

import math
from typing import Any

from fastapi import APIRouter

from ..errors import error_responses
from ..state import database_info
from .deps import State, StreamDep

router = APIRouter(tags=["reference"], dependencies=[StreamDep])
errs = error_responses


@router.get("/v1/database", responses=errs(401, 403, 429))
def get_database(st: State) -> dict[str, Any]:
    """What the motion database holds."""
    return {k: _finite_json(v) for k, v in database_info(st.db).items()}


@router.get("/v1/lexicon", responses=errs(401, 403, 429))
def get_lexicon(st: State) -> dict[str, Any]:
    """The gesture lexemes with their sync points, styles and modes."""
    entries = st.lexicon.entries()
    return {"lexemes": sorted({e["lexeme"] for e in entries}), "entries": entries}


@router.get("/v1/skeleton", responses=errs(401, 403, 429))
def get_skeleton(st: State) -> dict[str, Any]:
    """The skeleton every frame refers to (the stream's ``schema`` message)."""
    return st.schema_message


def _finite_json(v: Any) -> Any:
    """JSON-safe copy (NaN and infinities become None)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _finite_json(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_finite_json(x) for x in v]
    return v

"""``GET /v1/whoami``: what the request's key may do, so that a client (the viewer) offers
only that."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends
from pydantic import BaseModel, Field

from ..auth import Principal
from ..errors import error_responses
from ..settings import Scope
from .deps import State, need

router = APIRouter(tags=["server"])

_RANK = {Scope.STREAM: 0, Scope.CONTROL: 1, Scope.ADMIN: 2}


class WhoAmI(BaseModel):
    """The key of the request and what it allows."""

    keys_required: bool = Field(description="whether this server checks API keys")
    principal: str = Field(description="the key's name (a hash prefix, never the key) or address")
    scopes: list[str] = Field(
        description="every scope the key allows (they nest: admin > control > stream)"
    )


@router.get("/v1/whoami", response_model=WhoAmI, responses=error_responses(401, 403, 429))
def whoami(st: State, principal: Annotated[Principal, Depends(need(None))]) -> WhoAmI:
    """The scopes of the request's key (401 without a key, or with an unknown one, when the
    server has keys)."""
    top = max((_RANK[s] for s in principal.scopes), default=-1)
    scopes = [s.value for s in Scope if _RANK[s] <= top]
    return WhoAmI(keys_required=st.auth.enabled, principal=principal.id, scopes=scopes)

"""``GET /v1/health``: liveness and load (no key needed)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from ..models import Health
from .deps import State

router = APIRouter()


@router.get("/v1/health", response_model=Health, tags=["server"], summary="Liveness and load")
def health(st: State) -> dict[str, Any]:
    return st.health()

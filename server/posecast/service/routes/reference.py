"""``/v1/database``, ``/v1/lexicon``, ``/v1/skeleton``, ``/v1/profiles``: what the server
animates with (stream scope)."""

from __future__ import annotations

import math
from typing import Any

from fastapi import APIRouter
from pydantic import BaseModel, Field

from posecast.engine.idle.profile import PRESETS, Profile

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


class ProfilePresets(BaseModel):
    presets: dict[str, dict[str, Any]] = Field(description="preset name -> its profile fields")
    fields: dict[str, str] = Field(description="profile field -> what it means")


#: What each profile field means (from ``Profile``'s documentation).
FIELD_DOCS = {
    "pause_min": "minimum rest between balance shifts, seconds (>= 0)",
    "pause_offset": "maximum extra rest, seconds (>= 0)",
    "alpha": "pause adaptation to activation, equation 2 (>= 1)",
    "beta": "pause adaptation strength, equation 2 (>= 0)",
    "adapt_pause": "adapt the pause to the activation (equation 2)",
    "noise_amplitude": "posture noise, 1 = the spread within resting motion capture (>= 0)",
    "noise_speed": "rhythm of the posture noise (> 0)",
    "speed": "playback speed of clips (> 0)",
    "supplemental_rate": "probability of a supplemental idle after a rest (0..1)",
    "performers": "use only clips of these performers (empty: all)",
    "blend_time": "cross-fade between clips, seconds (>= 0)",
    "emotion_tau": "time constant of emotion smoothing, seconds (>= 0)",
    "emotional_posture": "weight of the emotional resting-posture offsets (0..1)",
    "name": "a label",
}


@router.get("/v1/profiles", response_model=ProfilePresets, responses=errs(401, 403, 429))
def get_profiles() -> ProfilePresets:
    """The profile presets (``profile`` of ``POST /v1/characters`` takes a name, or an object
    of fields with ``preset`` naming the base) and what each field means."""
    return ProfilePresets(
        presets={k: p.to_dict() for k, p in PRESETS.items()},
        fields={f: FIELD_DOCS.get(f, "") for f in Profile().to_dict()},
    )


def _finite_json(v: Any) -> Any:
    """JSON-safe copy (NaN and infinities become None)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _finite_json(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_finite_json(x) for x in v]
    return v

"""The API's view of the characters: what clients asked for, checked and updated on the
event loop at once, while the engine follows at the next tick (``host``).

Keeping this view apart from the simulation lets the API answer (404, 409, listings)
without touching engine state that the tick thread may be changing.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

from posecast.engine.idle.profile import PRESETS, Profile
from posecast_protocol.errors import ErrorCode

from .errors import ApiError
from .host import CharacterSpec
from .models import CharacterPublic, EmotionPublic


def profile_from(value: str | Mapping[str, object] | None, base: Profile | None = None) -> Profile:
    """A ``Profile`` from a preset name or an object of fields (``preset`` names the base).

    Raises ``ApiError`` 422 naming the unknown preset or field.
    """
    if value is None:
        return base or PRESETS["default"]
    if isinstance(value, str):
        if value not in PRESETS:
            raise ApiError(
                422,
                ErrorCode.INVALID_FIELD,
                f"profile: unknown preset {value!r}; presets: {', '.join(PRESETS)}",
            )
        return PRESETS[value]
    fields = dict(value)
    preset = fields.pop("preset", None)
    if preset is not None:
        start = profile_from(str(preset))
    else:
        start = base or PRESETS["default"]
    try:
        return Profile.from_dict({**start.to_dict(), **fields})
    except (TypeError, ValueError) as e:
        raise ApiError(422, ErrorCode.INVALID_FIELD, f"profile: {e}") from None


@dataclass
class CharacterRecord:
    """One character as requested; ``index`` is set once the engine has added it.

    ``on_change`` (set by the roster) is called whenever ``spec`` or ``created_tick``
    changes: the server's store writes the character then (``durable``)."""

    spec: CharacterSpec
    created_tick: int = 0
    index: int | None = None
    on_change: Callable[[CharacterRecord], None] | None = field(
        default=None, repr=False, compare=False
    )

    def __setattr__(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)
        if name in ("spec", "created_tick"):
            hook = getattr(self, "on_change", None)
            if hook is not None:
                hook(self)

    @property
    def id(self) -> str:
        return self.spec.id

    def public(self) -> CharacterPublic:
        s = self.spec
        return CharacterPublic(
            id=s.id,
            name=s.name,
            index=self.index,
            profile=s.profile.to_dict(),
            emotion=EmotionPublic(evaluation=s.emotion[0], activation=s.emotion[1]),
            position=s.position,
            heading=s.heading,
            lod=s.lod,
            seed=s.seed,
            created_tick=self.created_tick,
            face=None,
        )

    def update(self, **changes: Any) -> None:
        self.spec = replace(self.spec, **changes)


class Roster:
    """Characters by id, with the server's character limit.

    ``on_save(rec)`` and ``on_delete(id)`` (the store's, ``durable``) are called when a
    character is reserved or changes, and when it is discarded."""

    def __init__(
        self,
        max_characters: int,
        on_save: Callable[[CharacterRecord], None] | None = None,
        on_delete: Callable[[str], None] | None = None,
    ) -> None:
        self.max_characters = max_characters
        self.records: dict[str, CharacterRecord] = {}
        self._ids = itertools.count(1)
        self.on_save = on_save
        self.on_delete = on_delete

    def __len__(self) -> int:
        return len(self.records)

    def new_id(self) -> str:
        while True:
            cid = f"c{next(self._ids)}"
            if cid not in self.records:
                return cid

    def reserve(self, spec: CharacterSpec) -> CharacterRecord:
        """Hold ``spec.id`` for a character about to be added (409 if taken or full)."""
        if spec.id in self.records:
            raise ApiError(409, ErrorCode.ALREADY_EXISTS, f"a character with id {spec.id!r} exists")
        if len(self.records) >= self.max_characters:
            raise ApiError(
                409,
                ErrorCode.LIMIT_EXCEEDED,
                f"the server holds its maximum of {self.max_characters} characters; delete "
                "one first",
            )
        rec = CharacterRecord(spec)
        self.records[spec.id] = rec
        if self.on_save is not None:
            self.on_save(rec)
            rec.on_change = self.on_save
        return rec

    def adopt(self, rec: CharacterRecord) -> None:
        """Hold a character restored from the store (not written back)."""
        self.records[rec.id] = rec
        rec.on_change = self.on_save

    def get(self, char_id: str) -> CharacterRecord:
        rec = self.records.get(char_id)
        if rec is None:
            raise ApiError(404, ErrorCode.UNKNOWN_CHARACTER, f"no character {char_id!r}")
        return rec

    def discard(self, char_id: str) -> None:
        rec = self.records.pop(char_id, None)
        if rec is not None:
            rec.on_change = None
            if self.on_delete is not None:
                self.on_delete(char_id)

    def list(self) -> list[CharacterRecord]:
        return list(self.records.values())

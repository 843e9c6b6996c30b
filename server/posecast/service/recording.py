"""Recording the stream on the server, and exporting takes: ``/v1/recordings``.

``POST /v1/recordings`` ``{"characters": "all" | [ids], "seconds": S}`` starts a recorder:
a :class:`~.taps.FrameTap` subscribed with exact ``f32`` rotations and the face, kept by a
``formats.take.TakeBuilder`` for S seconds of ticks. ``GET /v1/recordings/{id}`` tells how
far it got (``?wait=`` long-polls until it is done); ``POST /v1/recordings/{id}/stop`` ends it
early, keeping what it recorded; ``GET /v1/recordings/{id}/export
?format=bvh|usda|usdc|usd|csv[&character=ID]`` returns the file (BVH holds one character;
csv is that character's face, ARKit blendshape weights per tick, to go beside the BVH; USD
carries the faces as the animations' blendShapes).
Recordings are bounded: a few at once, the oldest finished one forgotten first, and a
cap on character-frames per take (a take that reaches it ends early and says
``truncated``). They survive restarts (``durable``): each one's metadata is a record of
the state store from its start, and a finished take is written there as a blob (numpy
``.npz``); one still recording when the server stops comes back ``failed``.
"""

from __future__ import annotations

import asyncio
import functools
import io
import itertools
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Discriminator, Field, Tag

from posecast_protocol.errors import ErrorCode, ProtocolError
from posecast_protocol.frames import PoseFrame
from posecast_protocol.schema import CharacterTable

from ..formats.take import MEDIA_TYPES, Take, TakeBuilder
from .durable import Durability
from .errors import ApiError
from .state import ServiceState
from .taps import FrameTap

log = logging.getLogger("posecast.recording")

#: Longest recording, seconds.
MAX_SECONDS = 600.0
#: Character-frames one take may hold (about 410 bytes each: 25 float32 quaternions).
MAX_CHARACTER_FRAMES = 250_000
#: Recordings running at once.
MAX_ACTIVE = 4
#: Recordings kept (finished ones beyond this are forgotten, oldest first).
MAX_KEPT = 16


class RecordingCreate(BaseModel):
    """What to record."""

    model_config = ConfigDict(extra="forbid")

    characters: Annotated[
        Annotated[Literal["all"], Tag("~all")]
        | Annotated[
            list[Annotated[str, Field(min_length=1, max_length=128, strict=True)]], Tag("~ids")
        ],
        Discriminator(lambda v: "~all" if isinstance(v, str) else "~ids"),
    ] = Field(default="all", description='"all", or a list of 1..1000 character ids')
    seconds: float = Field(
        gt=0.0, le=MAX_SECONDS, strict=True, allow_inf_nan=False,
        description="length of the take, seconds",
    )  # fmt: skip
    rate_divisor: int = Field(
        default=1, ge=1, le=120, strict=True, description="record every n-th tick"
    )


class RecordingPublic(BaseModel):
    id: str
    status: Literal["recording", "done", "failed"]
    characters: list[str] = Field(description="ids recorded so far (all of them once done)")
    seconds: float = Field(description="asked length")
    fps: float
    frames: int = Field(description="ticks recorded so far")
    dropped_frames: int = Field(description="ticks missed (their poses are held on export)")
    first_frame: int | None = Field(description="server frame number of the first tick")
    truncated: bool = Field(description="ended early at the character-frame cap")
    stopped: bool = Field(default=False, description="ended early by POST .../stop")
    error: str | None = None
    formats: list[str]
    export: str = Field(description="URL of the export, add ?format=...&character=...")


@dataclass(eq=False)
class Recording:
    id: str
    request: RecordingCreate
    builder: TakeBuilder
    target_frames: int
    tap: FrameTap | None = None
    status: Literal["recording", "done", "failed"] = "recording"
    error: str | None = None
    truncated: bool = False
    stopped: bool = False
    created: float = field(default_factory=time.monotonic)
    done: asyncio.Event = field(default_factory=asyncio.Event)
    task: asyncio.Task[None] | None = None
    _take: Take | None = None
    #: A recording restored from the state store: its public form, and where its take is.
    saved: dict[str, Any] | None = None
    load_take: Callable[[], Take | None] | None = None

    def on_frame(self, frame: PoseFrame, table: CharacterTable) -> None:
        if self.done.is_set():
            return
        ids = table.ids(frame.char_indices)
        for i, c in zip(frame.char_indices.tolist(), ids, strict=True):
            if c is not None and c not in self.builder.names:
                self.builder.names[c] = table.entries[i].name
        self.builder.add(
            frame.frame_number, ids, frame.root_positions, frame.rotations_wxyz(), frame.valid,
            face_weights=frame.face_weights, eyes=frame.eyes,
        )  # fmt: skip
        if self.builder.num_frames >= self.target_frames:
            self.done.set()
        elif self.builder.num_frames * max(1, len(self.builder.ids)) >= MAX_CHARACTER_FRAMES:
            self.truncated = True
            self.done.set()

    @property
    def num_frames(self) -> int:
        return int(self.saved["frames"]) if self.saved is not None else self.builder.num_frames

    @property
    def ids(self) -> list[str]:
        return list(self.saved["characters"]) if self.saved is not None else list(self.builder.ids)

    def take(self) -> Take:
        if self._take is None and self.load_take is not None:
            self._take = self.load_take()
        if self._take is None:
            self._take = self.builder.build()
        return self._take

    def public(self) -> RecordingPublic:
        if self.saved is not None:
            return RecordingPublic(**{**self.saved, "status": self.status, "error": self.error})
        b = self.builder
        return RecordingPublic(
            id=self.id,
            status=self.status,
            characters=list(b.ids),
            seconds=self.request.seconds,
            fps=b.fps,
            frames=b.num_frames,
            dropped_frames=b.dropped,
            first_frame=b.first_frame,
            truncated=self.truncated,
            stopped=self.stopped,
            error=self.error,
            formats=list(MEDIA_TYPES),
            export=f"/v1/recordings/{self.id}/export",
        )


class Recordings:
    """The recordings of one app."""

    def __init__(self) -> None:
        self.items: dict[str, Recording] = {}
        self._ids = itertools.count(1)
        self._durable: Durability | None = None

    def restore(self, st: ServiceState) -> None:
        """Bring back the recordings of the state store (finished ones with their takes;
        one that was recording when the server stopped as ``failed``)."""
        durable = self._durable = st.durable
        records = durable.store.records("recording")
        numbers = [int(k[3:]) for k in records if k.startswith("rec") and k[3:].isdigit()]
        self._ids = itertools.count(max(numbers, default=0) + 1)
        for key, d in records.items():
            try:
                pub = RecordingPublic(**d["public"])
                req = RecordingCreate(**d["request"])
            except (KeyError, TypeError, ValueError) as e:
                log.error("recording %s cannot be restored (%s); dropped", key, e)
                self._drop(key)
                continue
            rec = Recording(key, req, TakeBuilder(pub.fps), 0, saved=pub.model_dump())
            rec.status, rec.error, rec.truncated = pub.status, pub.error, pub.truncated
            if rec.status == "recording":
                rec.status = "failed"
                rec.error = "the server stopped during the recording"
                self._save(rec)
            if d.get("take"):
                rec.load_take = functools.partial(_load_take, durable, f"recording/{key}.npz")
            rec.done.set()
            self.items[key] = rec

    def _save(self, rec: Recording, take: bool = False) -> None:
        if self._durable is None:
            return
        pub = rec.public().model_dump()
        self._durable.put("recording", rec.id, {
            "public": pub, "request": rec.request.model_dump(), "take": bool(
                take or (rec.saved is not None and rec.load_take is not None))})  # fmt: skip

    def _drop(self, rec_id: str) -> None:
        if self._durable is not None:
            self._durable.delete("recording", rec_id)
            self._durable.store.delete_blob(f"recording/{rec_id}.npz")

    def get(self, rec_id: str) -> Recording:
        rec = self.items.get(rec_id)
        if rec is None:
            raise ApiError(404, ErrorCode.UNKNOWN_RECORDING, f"no recording {rec_id!r}")
        return rec

    def start(self, st: ServiceState, req: RecordingCreate) -> Recording:
        active = sum(1 for r in self.items.values() if r.status == "recording")
        if active >= MAX_ACTIVE:
            raise ApiError(
                429,
                ErrorCode.LIMIT_EXCEEDED,
                f"{MAX_ACTIVE} recordings are running; wait for one to end",
            )
        if req.characters == "all":
            selection: Any = "all"
            count = max(1, st.num_characters())
        else:
            if not 1 <= len(req.characters) <= 1000:
                raise ApiError(
                    422, ErrorCode.INVALID_FIELD, "characters: give 1..1000 ids or 'all'"
                )
            for c in req.characters:
                st.require_character(c)  # 404 unknown_character
            selection = tuple(dict.fromkeys(req.characters))
            count = len(selection)
        fps = st.settings.tick_rate / req.rate_divisor
        target = max(1, round(req.seconds * fps))
        if target * count > MAX_CHARACTER_FRAMES:
            raise ApiError(
                422,
                ErrorCode.LIMIT_EXCEEDED,
                f"{count} characters x {target} frames exceeds the {MAX_CHARACTER_FRAMES} "
                "character-frames a recording may hold; record fewer characters or seconds",
            )
        rec_id = f"rec{next(self._ids)}"
        builder = TakeBuilder(
            fps, None if selection == "all" else list(selection), req.rate_divisor
        )
        rec = Recording(rec_id, req, builder, target)
        tap = FrameTap(st, rec.on_frame, selection, rate_divisor=req.rate_divisor,
                       channels=("body", "face"))  # fmt: skip
        try:
            tap.start()
        except ProtocolError as e:
            raise ApiError(404, e.code, e.message) from None
        rec.tap = tap
        self._forget_old()
        self.items[rec_id] = rec
        self._save(rec)
        timeout = req.seconds + 10.0 + 5.0 / fps
        rec.task = st.spawn(self._run(rec, timeout))
        return rec

    async def _run(self, rec: Recording, timeout: float) -> None:
        try:
            try:
                async with asyncio.timeout(timeout):
                    await rec.done.wait()
                rec.status = "done"
            except TimeoutError:
                rec.status = "done" if rec.builder.num_frames else "failed"
                rec.error = "the stream stopped before the take was complete"
                rec.truncated = True
        finally:
            if rec.tap is not None:
                await rec.tap.stop()
            rec.done.set()
            if rec.status == "recording":
                rec.status = "failed"
                rec.error = "the server stopped the recording"
            await self._keep(rec)

    async def _keep(self, rec: Recording) -> None:
        """Write a finished recording to the store: its take first, then its record."""
        if self._durable is None or not self._durable.durable or rec.id not in self.items:
            self._save(rec)
            return
        take = rec.take() if rec.builder.num_frames else None
        if take is not None:
            data = await asyncio.to_thread(_encode_take, take)
            await asyncio.to_thread(self._durable.store.put_blob, f"recording/{rec.id}.npz", data)
        self._save(rec, take=take is not None)

    def _forget_old(self) -> None:
        finished = sorted(
            (r for r in self.items.values() if r.status != "recording"), key=lambda r: r.created
        )
        while len(self.items) >= MAX_KEPT and finished:
            old = finished.pop(0).id
            self.items.pop(old, None)
            self._drop(old)

    async def stop(self, rec_id: str) -> Recording:
        """End a recording now, keeping its frames (a finished one is left as it is)."""
        rec = self.get(rec_id)
        if not rec.done.is_set():
            rec.stopped = True
            rec.done.set()
        if rec.task is not None and not rec.task.done():
            await asyncio.wait({rec.task}, timeout=5.0)  # its tap unsubscribed, status set
        return rec

    async def delete(self, rec_id: str) -> None:
        rec = self.get(rec_id)
        self.items.pop(rec_id, None)
        self._drop(rec_id)
        if rec.task is not None and not rec.task.done():
            rec.task.cancel()
            try:
                await rec.task
            except asyncio.CancelledError:
                pass


def _encode_take(take: Take) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, ids=np.array(take.ids, str), names=np.array(take.names, str),
             fps=np.array(take.fps), first_frame=np.array(take.first_frame),
             root_pos=take.root_pos, rotations=take.rotations, valid=take.valid)  # fmt: skip
    return buf.getvalue()


def _load_take(durable: Durability, name: str) -> Take | None:
    data = durable.store.get_blob(name)
    if data is None:
        return None
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return Take(tuple(str(v) for v in z["ids"].tolist()),
                    tuple(str(v) for v in z["names"].tolist()), float(z["fps"]),
                    int(z["first_frame"]), z["root_pos"], z["rotations"], z["valid"])  # fmt: skip

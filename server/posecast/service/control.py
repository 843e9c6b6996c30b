"""BML and emotion requests, shared by the REST routes and the sockets: parse and check at
the edge, queue for the next tick, route the realizer's feedback back to whoever asked.

Errors are :class:`~.errors.ApiError` with a status for REST; the sockets send the same
code and message in an ``error`` message.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from posecast.engine.core.feedback import BlockEvent, FeedbackEvent, SyncEvent, WarningEvent
from posecast.engine.gesture.lexicon import ALIASES, Lexicon, normalize_lexeme
from posecast.engine.gesture.procedural import HEAD_LEXEMES
from posecast.engine.gesture.realizer import Realizer
from posecast.engine.simulation import Simulation, UnknownCharacter
from posecast_protocol.errors import ErrorCode
from posecast_protocol.server_messages import encode_server_message
from posecast_protocol.server_messages import feedback as feedback_message
from posecast_protocol.wire import Format

from ..formats.bml import (
    BMLBlock,
    BMLError,
    GestureBehavior,
    HeadBehavior,
    feedback_to_json,
    feedback_to_xml,
    parse_bml_json,
    parse_bml_xml,
)
from ..formats.emotionml import (
    EmotionError,
    EmotionRequest,
    parse_emotion_json,
    parse_emotion_values,
    parse_emotionml,
)
from .characters import Roster
from .errors import ApiError
from .host import DoneFn, EngineHost
from .metrics import Metrics

log = logging.getLogger("posecast.control")

#: Blocks whose feedback is kept for ``GET .../bml/{block}`` (oldest forgotten first).
MAX_BLOCK_RECORDS = 10_000


@dataclass
class Listener:
    """A socket that asked for a block's feedback: ``send`` queues a message on it (and
    closes the socket as too slow when its queue is full)."""

    send: Callable[[str | bytes], None]
    fmt: str  # feedback as "json" or also "xml"
    request_id: str | int | None
    wire: Format = "json"  # the connection's control message format
    #: Where the socket lives when not in this process (a cluster shard: the NATS subject
    #: of a gateway's session), kept with a running block so that whoever ends the block
    #: after this process stopped can still tell it (:meth:`Control.interrupted`).
    address: str | None = None

    def route(self) -> list[Any]:
        """The stored form of a remote listener: ``[address, fmt, request id, wire]``."""
        return [self.address, self.fmt, self.request_id, self.wire]


@dataclass
class BlockRecord:
    """A submitted block on one character, and its feedback so far (JSON forms, in order)."""

    character: str
    block_id: str
    tick: int
    feedback: list[dict[str, Any]] = field(default_factory=list)
    done: bool = False
    listeners: list[Listener] = field(default_factory=list)
    changed: asyncio.Event = field(default_factory=asyncio.Event)


class Control:
    """Parses, checks and submits BML and emotion requests; routes feedback.

    Args:
        host: the engine host.
        roster: the API's characters (for unknown-character errors).
        metrics: counters of accepted and rejected blocks.
        lexicon: the gesture lexicon (for unknown-lexeme errors and ``GET /v1/lexicon``).
        realizer: the engine's BML realizer, or None when this build has none.
        max_behaviours: behaviours allowed in one block.
        max_bytes: size of one BML or EmotionML document.
        tick_rate: ticks per second (feedback wall times from tick numbers).
    """

    def __init__(
        self,
        host: EngineHost,
        roster: Roster,
        metrics: Metrics,
        lexicon: Lexicon,
        realizer: Realizer | None,
        max_behaviours: int,
        max_bytes: int,
        tick_rate: float,
    ) -> None:
        self.host = host
        self.roster = roster
        self.metrics = metrics
        self.lexicon = lexicon
        self.lexemes = set(lexicon.lexemes())
        self.realizer = realizer
        self.max_behaviours = max_behaviours
        self.max_bytes = max_bytes
        self.tick_rate = tick_rate
        self.blocks: OrderedDict[tuple[str, str], BlockRecord] = OrderedDict()
        #: character -> the ids of its blocks in ``blocks`` (to forget them with it)
        self._blocks_of: dict[str, set[str]] = {}
        #: Called when a block is accepted on a character, and when it ends there
        #: (``durable``: the blocks running at a crash end as interrupted at the restart).
        #: (``on_block_open`` also gets the block's listeners, for their addresses.)
        self.on_block_open: Callable[[str, str, int, list[Listener]], None] | None = None
        self.on_block_end: Callable[[str, str], None] | None = None
        #: Called on the loop with ``(block id, characters, block)`` for every block the
        #: realizer accepted (the timeline shows what its behaviours do).
        self.on_accepted: list[Callable[[str, list[str], BMLBlock], None]] = []
        #: Sends an encoded message to a listener's address (a cluster shard sets it:
        #: a publication to the gateway session), for :meth:`interrupted`.
        self.send_to: Callable[[str, str | bytes], None] | None = None
        #: Server-clock time of the last tick and its number (feedback times of events
        #: that carry another tick are extrapolated from it).
        self.last_tick = (0, time.time())

    # ------------------------------------------------------------------ BML
    def parse_bml(self, data: str | bytes | Mapping[str, Any], fmt: str) -> BMLBlock:
        """Parse a block given as XML text (``fmt`` "xml") or JSON (text or mapping).

        Raises ``ApiError`` 400 (malformed) or 422 (well-formed but invalid), code
        ``invalid_bml``.
        """
        limits = {"max_behaviors": self.max_behaviours}
        try:
            if fmt == "xml":
                if isinstance(data, Mapping):
                    raise BMLError("BML XML must be text")
                return parse_bml_xml(data, max_bytes=self.max_bytes, **limits)
            return parse_bml_json(data, **limits)
        except BMLError as e:
            if f"more than {self.max_behaviours} behaviours" in str(e):  # the parser's limit
                self.metrics.bml_rejected.inc(1.0, "limit")
                raise BMLRequestError(
                    422,
                    ErrorCode.LIMIT_EXCEEDED,
                    f"{e}: this server allows {self.max_behaviours} behaviours per block",
                    e,
                ) from None
            self.metrics.bml_rejected.inc(1.0, "invalid")
            status = 400 if e.type == "PARSING_FAILURE" else 422
            raise BMLRequestError(status, ErrorCode.INVALID_BML, _bml_message(e), e) from None

    def check_bml(self, block: BMLBlock, char_id: str | None) -> list[str]:
        """The characters a block addresses (the path's, the block's characterId(s)), after
        checking they exist and its lexemes are known. Raises ``ApiError`` 404 / 422."""
        chars = list(dict.fromkeys([*([char_id] if char_id else []), *block.character_ids]))
        if char_id is not None and block.character_ids and char_id not in block.character_ids:
            self.metrics.bml_rejected.inc(1.0, "character")
            raise ApiError(
                422,
                ErrorCode.INVALID_BML,
                f"the block's characterId ({', '.join(block.character_ids)}) does not name "
                f"the character it was sent to ({char_id!r})",
            )
        if not chars:
            self.metrics.bml_rejected.inc(1.0, "character")
            raise ApiError(
                422,
                ErrorCode.INVALID_BML,
                "the block names no character: set characterId or 'character'",
            )
        for c in chars:
            if c not in self.roster.records:
                self.metrics.bml_rejected.inc(1.0, "unknown_character")
                raise ApiError(404, ErrorCode.UNKNOWN_CHARACTER, f"no character {c!r}")
        for b in block.behaviors:
            problem = None
            if isinstance(b, GestureBehavior):
                key = normalize_lexeme(b.lexeme)
                if ALIASES.get(key, key) not in self.lexemes:
                    problem = f"gesture lexeme {b.lexeme!r} is not in the lexicon (known: " + (
                        ", ".join(sorted(self.lexemes)) + ")"
                    )
            elif isinstance(b, HeadBehavior) and b.lexeme.lower() not in HEAD_LEXEMES:
                problem = f"head lexeme {b.lexeme!r} is not known (known: " + (
                    ", ".join(h.upper() for h in HEAD_LEXEMES) + ")"
                )
            if problem is not None:
                self.metrics.bml_rejected.inc(1.0, "unknown_lexeme")
                raise ApiError(422, ErrorCode.UNKNOWN_LEXEME, f"behaviour {b.id!r}: {problem}")
        return chars

    def submit_bml(
        self,
        block: BMLBlock,
        chars: list[str],
        listener: Listener | None = None,
        on_done: DoneFn | None = None,
    ) -> asyncio.Future[dict[str, Any]]:
        """Queue a checked block for the next tick. The result (future and ``on_done``) is
        ``{"block_id", "characters", "start_tick", "warnings", "predictions"}``."""
        if self.realizer is None:
            raise ApiError(503, ErrorCode.BML_UNAVAILABLE, "this server has no BML realizer")
        realizer = self.realizer

        def run(sim: Simulation) -> dict[str, Any]:
            missing = [c for c in chars if c not in sim.characters]
            if missing:
                raise UnknownCharacter(missing[0])
            res = realizer.submit(block, None, character_id=chars[0])
            if not res.accepted:
                raise BlockRefused(block.id, [w.description for w in res.warnings],
                                   list(res.warnings))  # fmt: skip
            return {
                "block_id": res.block_id,
                "characters": chars,
                "start_tick": res.start_tick,
                "warnings": [feedback_to_json(w) for w in res.warnings],
                "predictions": [feedback_to_json(p) for p in res.predictions],
            }

        def done(result: Any, error: BaseException | None) -> None:
            if error is not None:
                self.metrics.bml_rejected.inc(1.0, _reason(error))
            else:
                self.metrics.bml_accepted.inc()
                for c in chars:
                    self._open(c, result["block_id"], result["start_tick"], listener)
                for fn in self.on_accepted:
                    fn(result["block_id"], chars, block)
            if on_done is not None:
                on_done(result, error)

        return self.host.call(run, done)

    def _open(self, char: str, block_id: str, tick: int, listener: Listener | None) -> None:
        rec = BlockRecord(char, block_id, tick)
        if listener is not None:
            rec.listeners.append(listener)
        self.keep(rec)
        if self.on_block_open is not None:
            self.on_block_open(char, block_id, tick, rec.listeners)

    def keep(self, rec: BlockRecord) -> None:
        """Keep ``rec`` for ``GET .../bml/{block}`` (replacing one of the same block; the
        oldest forgotten beyond ``MAX_BLOCK_RECORDS``)."""
        key = (rec.character, rec.block_id)
        self.blocks.pop(key, None)
        self.blocks[key] = rec
        self._blocks_of.setdefault(rec.character, set()).add(rec.block_id)
        while len(self.blocks) > MAX_BLOCK_RECORDS:
            (c, b), _ = self.blocks.popitem(last=False)
            self._unindex(c, b)

    def _unindex(self, char: str, block_id: str) -> None:
        ids = self._blocks_of.get(char)
        if ids is not None:
            ids.discard(block_id)
            if not ids:
                del self._blocks_of[char]

    def forget_character(self, char: str) -> None:
        """Drop the feedback records of a deleted character's blocks (a long poll on one
        returns what it has). Without this, a server with character churn held up to
        ``MAX_BLOCK_RECORDS`` records of characters long gone (~7 KB each)."""
        for block_id in self._blocks_of.pop(char, ()):
            rec = self.blocks.pop((char, block_id), None)
            if rec is not None:
                rec.changed.set()

    def block(self, char: str, block_id: str) -> BlockRecord:
        rec = self.blocks.get((char, block_id))
        if rec is None:
            raise ApiError(
                404, ErrorCode.UNKNOWN_BLOCK, f"no block {block_id!r} was submitted for {char!r}"
            )
        return rec

    # ------------------------------------------------------------------ feedback
    def route(self, events: Sequence[FeedbackEvent], tick: int, timestamp: float) -> None:
        """Store each feedback event with its block and send it to the block's listeners.

        ``timestamp`` is the server-clock time of ``tick``; it becomes the ``wall_time``
        (and the protocol's ``global_time``) of progress events fired at that tick; those
        of other ticks get the time extrapolated from it (:meth:`wall_time`).
        """
        self.last_tick = (tick, timestamp)
        for ev in events:
            if isinstance(ev, BlockEvent | SyncEvent) and ev.wall_time is None:
                ev = dataclasses.replace(ev, wall_time=self.wall_time(ev.tick))
            rec = self._record_of(ev)
            if rec is None:
                continue
            js = feedback_to_json(ev)
            rec.feedback.append(js)
            if isinstance(ev, BlockEvent) and ev.kind == "end":
                rec.done = True
                if self.on_block_end is not None:
                    self.on_block_end(rec.character, rec.block_id)
            rec.changed.set()
            rec.changed = asyncio.Event()
            for ls in rec.listeners:
                ls.send(self._message(ev, js, rec, ls))

    def interrupted(
        self, running: Sequence[Mapping[str, Any]], why: str, tick: int, now: float
    ) -> int:
        """End blocks that ran in a process that stopped (``durable``'s block records:
        ``{"character", "block", "tick", "to"}``, ``to`` the routes of its remote
        listeners, :meth:`Listener.route`) as interrupted: each gets a warning saying
        ``why`` and an interrupted end at ``tick`` (server-clock ``now``), kept for
        ``GET .../bml/{block}`` and sent to the listeners that still can be reached
        (:attr:`send_to`). Returns the number of blocks ended."""
        n = 0
        for d in running:
            char, bid = str(d["character"]), str(d["block"])
            t0 = int(d.get("tick", tick))
            rec = BlockRecord(char, bid, t0)
            warn = WarningEvent(bid, "CANNOT_CREATE_BEHAVIOR", why, char)
            end = BlockEvent(bid, "end", char, max(0.0, (tick - t0) / self.tick_rate),
                             tick / self.tick_rate, tick, now, interrupted=True)  # fmt: skip
            rec.feedback = [feedback_to_json(warn), feedback_to_json(end)]
            rec.done = True
            self.keep(rec)
            n += 1
            send_to = self.send_to
            if send_to is None:
                continue
            for route in d.get("to") or []:
                try:
                    address, fmt, rid, wire = route
                    ls = Listener(lambda m: None, str(fmt), rid, "msgpack" if wire ==
                                  "msgpack" else "json", str(address))  # fmt: skip
                except (TypeError, ValueError):
                    continue
                send_to(str(address), self._message(warn, rec.feedback[0], rec, ls))
                send_to(str(address), self._message(end, rec.feedback[1], rec, ls))
        return n

    def _record_of(self, ev: FeedbackEvent) -> BlockRecord | None:
        block_id = ev.block_id if not isinstance(ev, WarningEvent) else ev.id.split(":")[0]
        if ev.character_id is not None:
            return self.blocks.get((ev.character_id, block_id))
        found = [r for (c, b), r in self.blocks.items() if b == block_id and not r.done]
        return found[-1] if found else None

    def _message(
        self, ev: FeedbackEvent, js: dict[str, Any], rec: BlockRecord, ls: Listener
    ) -> str | bytes:
        kind = js["feedback"]
        if isinstance(ev, BlockEvent | SyncEvent):
            wall = ev.wall_time if ev.wall_time is not None else self.wall_time(ev.tick)
            msg = feedback_message(
                character=rec.character,
                kind=kind,
                id=js["id"],
                time=float(ev.time),
                global_time=wall,
                request_id=ls.request_id,
                xml=feedback_to_xml(ev) if ls.fmt == "xml" else None,
            )
            msg["tick"] = ev.tick
            if isinstance(ev, BlockEvent) and ev.interrupted:
                msg["interrupted"] = True  # (BML 1.0 has no form of its own for it)
        elif isinstance(ev, WarningEvent):
            msg = feedback_message(
                character=rec.character,
                kind=kind,
                id=ev.id,
                request_id=ls.request_id,
                warning_type=str(ev.type),
                message=ev.description,
                xml=feedback_to_xml(ev) if ls.fmt == "xml" else None,
            )
        else:
            msg = feedback_message(
                character=rec.character,
                kind=kind,
                id=rec.block_id,
                request_id=ls.request_id,
                xml=feedback_to_xml(ev) if ls.fmt == "xml" else None,
            )
            msg["prediction"] = js
        return encode_server_message(msg, ls.wire)

    def refusal(
        self, ls: Listener, character: str | None, block_id: str | None, error: BaseException
    ) -> list[str | bytes]:
        """The ``warningFeedback`` messages that answer a refused block on a socket (sent
        before the error): the realizer's warnings, or one made from the error. None for
        failures that are not a refusal of the block (the engine stopped, a bug)."""
        if isinstance(error, BlockRefused) and error.warnings:
            evs = [w for w in error.warnings if isinstance(w, WarningEvent)]
        else:
            wtype = _refusal_type(error)
            if wtype is None:
                return []
            if isinstance(error, BMLRequestError):
                block_id = block_id or error.bml.block_id
            message = error.message if isinstance(error, ApiError) else str(error)
            evs = [WarningEvent(block_id or "", wtype, message, character)]
        rec = BlockRecord(character or "", block_id or "", -1)
        return [self._message(ev, feedback_to_json(ev), rec, ls) for ev in evs]

    def wall_time(self, tick: int) -> float:
        t, stamp = self.last_tick
        return stamp + (tick - t) / self.tick_rate

    # ------------------------------------------------------------------ emotion
    def parse_emotion(self, data: Any, fmt: str) -> EmotionRequest:
        """``fmt`` "json" (a mapping or JSON text, a REST body) or "emotionml" (the text).

        Raises ``ApiError`` 422 ``invalid_emotion``."""
        try:
            if fmt == "emotionml":
                if isinstance(data, Mapping):
                    raise EmotionError("EmotionML must be text")
                return parse_emotionml(data, max_bytes=self.max_bytes)
            return parse_emotion_json(data)
        except EmotionError as e:
            raise ApiError(422, ErrorCode.INVALID_EMOTION, str(e)) from None

    def emotion_values(
        self, evaluation: object, activation: object, emotions: object
    ) -> EmotionRequest:
        """The JSON form's values as a control socket's ``emotion`` message carries them,
        checked as a REST body's are (``formats.emotionml.parse_emotion_values``: the same
        errors). Raises ``ApiError`` 422 ``invalid_emotion``."""
        try:
            return parse_emotion_values(evaluation, activation, emotions)
        except EmotionError as e:
            raise ApiError(422, ErrorCode.INVALID_EMOTION, str(e)) from None

    def set_emotion(
        self, char_id: str, req: EmotionRequest, on_done: DoneFn | None = None
    ) -> asyncio.Future[int]:
        """Queue the emotion for the next tick; the result is the tick it took effect in."""
        rec = self.roster.get(char_id)
        rec.update(emotion=req.point)

        def run(sim: Simulation) -> int:
            sim.set_emotion(char_id, req.evaluation, req.activation)
            return sim.tick + 1

        def done(result: Any, error: BaseException | None) -> None:
            if error is None:
                self.metrics.emotions_set.inc()
            if on_done is not None:
                on_done(result, error)

        return self.host.call(run, done)


class BlockRefused(Exception):
    """The realizer accepted nothing of a block; ``reasons`` are its warnings (``warnings``
    the feedback events)."""

    def __init__(
        self, block_id: str, reasons: list[str], warnings: list[FeedbackEvent] | None = None
    ) -> None:
        super().__init__(f"block {block_id!r} cannot run: " + ("; ".join(reasons) or "refused"))
        self.block_id = block_id
        self.reasons = reasons
        self.warnings = list(warnings or [])


class BMLRequestError(ApiError):
    """A block refused before the realizer saw it (``bml``: the parser's error)."""

    def __init__(self, status: int, code: ErrorCode, message: str, bml: BMLError) -> None:
        super().__init__(status, code, message)
        self.bml = bml


def _refusal_type(e: BaseException) -> str | None:
    """The BML warning type of a refusal (None: not a refusal)."""
    if isinstance(e, BMLRequestError):
        return e.bml.type
    if isinstance(e, BMLError):
        return e.type
    if isinstance(e, UnknownCharacter):
        return "NO_SUCH_TARGET"
    if isinstance(e, BlockRefused):
        return "IMPOSSIBLE_TO_SCHEDULE"
    if isinstance(e, ApiError):
        return {"unknown_character": "NO_SUCH_TARGET", "unknown_lexeme": "CANNOT_CREATE_BEHAVIOR",
                "invalid_bml": "PARSING_FAILURE"}.get(e.code)  # fmt: skip
    return None


def _reason(e: BaseException) -> str:
    if isinstance(e, UnknownCharacter):
        return "unknown_character"
    if isinstance(e, BMLError | BlockRefused):
        return "invalid"
    return "engine"


def _bml_message(e: BMLError) -> str:
    where = ", ".join(x for x in (e.element, e.attribute and f"attribute {e.attribute!r}") if x)
    return f"{e}" + (f" ({where})" if where and where not in str(e) else "")


def engine_error(e: BaseException) -> ApiError:
    """The REST answer to an operation that failed in the engine."""
    if isinstance(e, UnknownCharacter):
        return ApiError(404, ErrorCode.UNKNOWN_CHARACTER, str(e))
    if isinstance(e, BMLError):
        return ApiError(422, ErrorCode.INVALID_BML, _bml_message(e))
    if isinstance(e, BlockRefused):
        return ApiError(422, ErrorCode.INVALID_BML, str(e))
    if isinstance(e, ValueError | KeyError):
        return ApiError(422, ErrorCode.INVALID_REQUEST, str(e))
    from .host import EngineStopped

    if isinstance(e, EngineStopped):
        return ApiError(503, ErrorCode.ENGINE_UNAVAILABLE, str(e))
    log.error("engine operation failed", exc_info=e)
    return ApiError(500, ErrorCode.INTERNAL_ERROR, f"the engine failed: {type(e).__name__}: {e}")

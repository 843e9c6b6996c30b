"""An asyncio client of a posecast server: pose frames as numpy arrays, BML and emotion.

Example::

    async with await connect("http://127.0.0.1:8765", key=None) as client:
        await client.subscribe(characters="all", encoding="q16")
        async for frame in client.frames():
            print(frame.frame_number, frame.ids, frame.rotations.shape)

One WebSocket (``/v1/stream``, or ``/v1/control`` with ``endpoint="control"``) carries
frames, acknowledgements and BML feedback; REST calls (characters, BML, emotion) go
through httpx. A background task reads the socket: frames go into a bounded queue (when
the consumer falls behind, the oldest frames are dropped and counted, like the server
does), everything else updates the client's state or completes a pending request.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import time
from collections import deque
from collections.abc import AsyncIterator, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Literal
from urllib.parse import urlencode, urlsplit, urlunsplit

import httpx
import numpy as np
from numpy.typing import NDArray
from websockets.asyncio.client import ClientConnection
from websockets.asyncio.client import connect as ws_connect
from websockets.exceptions import ConnectionClosed

from posecast_protocol.client_messages import (
    Bml,
    Box,
    CharacterSelection,
    ClientMessage,
    Emotion,
    Ping,
    Region,
    Subscribe,
    Unsubscribe,
    encode_client_message,
)
from posecast_protocol.errors import ProtocolError
from posecast_protocol.frames import (
    Encoding,
    FrameHeader,
    PoseFrame,
    decode_frame,
    read_frame_header,
)
from posecast_protocol.pca import PcaBasis
from posecast_protocol.schema import CharacterTable, Schema
from posecast_protocol.server_messages import parse_server_message
from posecast_protocol.wire import BinaryKind, binary_kind


class ServerError(Exception):
    """The server refused a request: ``code`` (e.g. ``unknown_character``) and ``message``;
    ``status`` is the HTTP status for REST calls (None on the socket)."""

    def __init__(self, code: str, message: str, status: int | None = None) -> None:
        super().__init__(f"{code}: {message}" if status is None else f"{status} {code}: {message}")
        self.code = code
        self.message = message
        self.status = status


class Disconnected(Exception):
    """The socket closed; ``bye`` is the server's last message (code, reason) if any."""

    def __init__(self, message: str, bye: Mapping[str, Any] | None = None) -> None:
        super().__init__(message)
        self.bye = dict(bye) if bye is not None else None


@dataclass(eq=False)
class Frame:
    """One received pose frame; the arrays are decoded on first access.

    Attributes:
        header: the frame header (frame number, timestamp, count ...).
        data: the raw bytes.
        received_at: Unix time the client read it, seconds.
        ids: character ids of the frame's rows (from the character table).
    """

    header: FrameHeader
    data: bytes
    received_at: float
    ids: list[str | None]
    schema: Schema | None = None
    basis: PcaBasis | None = None

    @property
    def frame_number(self) -> int:
        return self.header.frame_number

    @property
    def timestamp(self) -> float:
        """The tick's server time, Unix seconds."""
        return self.header.timestamp

    @property
    def latency(self) -> float:
        """Seconds from the tick to its receipt (same-host clocks, or synchronised ones)."""
        return self.received_at - self.header.timestamp

    @property
    def subscription(self) -> int:
        return self.header.subscription

    @cached_property
    def decoded(self) -> PoseFrame:
        return decode_frame(self.data, pca=self.basis)

    @property
    def indices(self) -> NDArray[np.int64]:
        """``(N,)`` indices into the character table."""
        return self.decoded.char_indices

    @property
    def root_positions(self) -> NDArray[np.float32]:
        """``(N, 3)`` float32 root positions in the scene, metres (Y up)."""
        return self.decoded.root_positions

    @property
    def rotations(self) -> NDArray[np.float32]:
        """``(N, J, 4)`` float32 local joint rotations, **x, y, z, w** (the wire's order)."""
        return self.decoded.rotations

    @property
    def rotations_wxyz(self) -> NDArray[np.float32]:
        """``(N, J, 4)`` float32 local joint rotations, w, x, y, z."""
        return self.decoded.rotations_wxyz()

    @property
    def world_positions(self) -> NDArray[np.float32] | None:
        """``(N, J, 3)`` world joint positions as the server computed them (if asked)."""
        return self.decoded.world_positions

    @property
    def face_weights(self) -> NDArray[np.float32] | None:
        """``(N, 52)`` ARKit blendshape weights (``posecast_protocol.face.ARKIT_NAMES``), when
        the subscription asked for the face."""
        return self.decoded.face_weights

    @property
    def eyes(self) -> NDArray[np.float32] | None:
        """``(N, 2, 2)`` eye (yaw, pitch) radians, with the face."""
        return self.decoded.eyes

    @cached_property
    def fk_positions(self) -> NDArray[np.float64]:
        """``(N, J, 3)`` float64 world joint positions computed here from the schema."""
        if self.schema is None:
            raise RuntimeError("no schema received yet")
        return self.schema.forward_kinematics(self.root_positions, self.rotations)


@dataclass
class BlockFeedback:
    """Feedback of one block on one character, in arrival order."""

    character: str
    block_id: str
    messages: list[dict[str, Any]] = field(default_factory=list)
    done: asyncio.Event = field(default_factory=asyncio.Event)


def _urls(url: str) -> tuple[str, str]:
    """(http base, ws base) of a server URL given as http(s):// or ws(s)://."""
    parts = urlsplit(url)
    scheme = {"http": "ws", "https": "wss", "ws": "ws", "wss": "wss"}.get(parts.scheme)
    if scheme is None or not parts.netloc:
        raise ValueError(f"server URL must be http(s):// or ws(s)://host:port, got {url!r}")
    http_scheme = "https" if scheme == "wss" else "http"
    base = parts.path.rstrip("/")
    return (
        urlunsplit((http_scheme, parts.netloc, base, "", "")),
        urlunsplit((scheme, parts.netloc, base, "", "")),
    )


def _with_port(base: str, port: int) -> str:
    """``base`` (scheme://host[:port]/path) with its port replaced."""
    if not 0 < port < 65536:
        raise ValueError(f"stream_port must be in 1..65535, got {port}")
    parts = urlsplit(base)
    host = parts.hostname or ""
    host = f"[{host}]" if ":" in host else host
    return urlunsplit((parts.scheme, f"{host}:{port}", parts.path, "", ""))


class PosecastClient:
    """A connected client; create it with :func:`connect`.

    Attributes:
        hello: the server's hello message.
        schema: the skeleton (:class:`~posecast_protocol.schema.Schema`).
        table: the character table (index -> id), kept up to date.
        frames_dropped: frames dropped here because the consumer fell behind.
        bye: the server's last message before it closed the socket, if any.
        warnings: the last 256 ``warning`` messages (``frames_dropped``,
            ``character_reset``, ...), oldest first.
    """

    def __init__(
        self,
        http_base: str,
        ws: ClientConnection,
        headers: dict[str, str],
        queue_size: int,
    ) -> None:
        self.http_base = http_base
        self.ws = ws
        self._headers = headers
        self._rest: httpx.AsyncClient | None = None
        self.hello: dict[str, Any] = {}
        self.schema: Schema | None = None
        self.basis: PcaBasis | None = None
        self.table = CharacterTable()
        self.frames_dropped = 0
        self.frames_received = 0
        self.bye: dict[str, Any] | None = None
        self.errors: list[dict[str, Any]] = []
        self.warnings: deque[dict[str, Any]] = deque(maxlen=256)
        self._queue: deque[Frame] = deque(maxlen=queue_size)
        self._frame_ready = asyncio.Event()
        self._pending: dict[str | int, asyncio.Future[dict[str, Any]]] = {}
        self._ids = itertools.count(1)
        self._blocks: dict[tuple[str, str], BlockFeedback] = {}
        self._ready = asyncio.Event()
        self._closed = asyncio.Event()
        self._reader: asyncio.Task[None] | None = None
        self.close_code: int | None = None
        self.close_reason: str | None = None

    @property
    def rest(self) -> httpx.AsyncClient:
        """The HTTP client of the REST calls (made on first use: building one loads the
        TLS trust store, which a pure subscriber never needs)."""
        if self._rest is None:
            self._rest = httpx.AsyncClient(
                base_url=self.http_base, headers=self._headers, timeout=30.0
            )
        return self._rest

    async def __aenter__(self) -> PosecastClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # ------------------------------------------------------------------ reading
    def _start(self) -> None:
        self._reader = asyncio.get_running_loop().create_task(self._read())

    async def _read(self) -> None:
        try:
            async for data in self.ws:
                if isinstance(data, bytes) and binary_kind(data) is BinaryKind.POSE_FRAME:
                    self._on_frame(data)
                else:
                    self._on_message(parse_server_message(data))
        except ConnectionClosed:
            pass
        finally:
            rcvd = self.ws.close_code
            self.close_code = rcvd
            self.close_reason = self.ws.close_reason
            self._closed.set()
            self._frame_ready.set()
            self._ready.set()
            err = Disconnected(f"socket closed ({rcvd} {self.close_reason or ''})", self.bye)
            for fut in self._pending.values():
                if not fut.done():
                    fut.set_exception(err)
            for fb in self._blocks.values():
                fb.done.set()

    def _on_frame(self, data: bytes) -> None:
        now = time.time()
        header = read_frame_header(data)
        self.frames_received += 1
        if len(self._queue) == self._queue.maxlen:
            self.frames_dropped += 1
        indices = np.frombuffer(
            data, dtype="<u4" if header.flags & 1 else "<u2", count=header.count,
            offset=header.header_size,
        )  # fmt: skip
        ids = self.table.ids(indices)
        self._queue.append(Frame(header, data, now, ids, self.schema, self.basis))
        self._frame_ready.set()

    def _on_message(self, msg: dict[str, Any]) -> None:
        kind = msg["type"]
        if kind == "hello":
            self.hello = msg
        elif kind == "schema":
            self.schema = Schema.from_message(msg)
            self._ready.set()
        elif kind == "characters":
            try:
                self.table.apply(msg)
            except ProtocolError:
                self.table = CharacterTable()  # out of step: wait for the next full table
        elif kind == "pca_basis":
            self.basis = PcaBasis.from_message(msg)
        elif kind == "feedback":
            self._on_feedback(msg)
        elif kind == "bye":
            self.bye = msg
        elif kind == "warning":
            self.warnings.append(msg)
        elif kind == "error" and msg.get("request_id") not in self._pending:
            self.errors.append(msg)
        rid = msg.get("request_id") if kind != "pong" else msg.get("id")
        if kind in ("subscribed", "unsubscribed", "ack", "error", "pong") and rid is not None:
            fut = self._pending.pop(rid, None)
            if fut is not None and not fut.done():
                if kind == "error":
                    fut.set_exception(ServerError(msg["code"], msg["message"]))
                else:
                    fut.set_result(msg)

    def _on_feedback(self, msg: dict[str, Any]) -> None:
        block = str(msg.get("id", "")).split(":")[0]
        fb = self._block(str(msg.get("character")), block)
        fb.messages.append(msg)
        if msg.get("kind") == "blockProgress" and str(msg.get("id", "")).endswith(":end"):
            fb.done.set()

    def _block(self, character: str, block_id: str) -> BlockFeedback:
        key = (character, block_id)
        fb = self._blocks.get(key)
        if fb is None:
            fb = self._blocks[key] = BlockFeedback(character, block_id)
        return fb

    # ------------------------------------------------------------------ requests
    async def _request(self, msg: ClientMessage, timeout: float = 10.0) -> dict[str, Any]:
        rid = getattr(msg, "request_id", None) if not isinstance(msg, Ping) else msg.id
        assert rid is not None
        fut: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
        self._pending[rid] = fut
        await self.ws.send(encode_client_message(msg))
        async with asyncio.timeout(timeout):
            return await fut

    def _rid(self) -> str:
        return f"r{next(self._ids)}"

    async def subscribe(
        self,
        characters: CharacterSelection | list[str] = "all",
        encoding: str | Encoding = Encoding.Q16,
        divisor: int = 1,
        k: int | None = None,
        world_positions: bool = False,
        channels: tuple[str, ...] | list[str] = ("body",),
    ) -> dict[str, Any]:
        """Subscribe; returns the server's ``subscribed`` message (its ``subscription``
        number appears in the frames). ``characters``: "all", ids, ``Region`` or ``Box``;
        ``channels``: "body", "face" or both (the face: ``Frame.face_weights``, ``eyes``)."""
        sel: CharacterSelection
        if isinstance(characters, list):
            sel = tuple(characters)
        else:
            sel = characters
        if not (sel == "all" or isinstance(sel, tuple | Region | Box)):
            raise ValueError("characters must be 'all', a list of ids, a Region or a Box")
        chans = tuple(c for c in ("body", "face") if c in channels)
        if not chans or len(chans) != len(set(channels)) or len(channels) != len(set(channels)):
            raise ValueError("channels must name 'body' and/or 'face', each once")
        msg = Subscribe(sel, divisor, Encoding(encoding), k, world_positions, self._rid(),
                        channels=chans)  # fmt: skip
        return await self._request(msg)

    async def unsubscribe(self, subscription: int | None = None) -> dict[str, Any]:
        return await self._request(Unsubscribe(subscription, self._rid()))

    async def ping(self) -> float:
        """Round-trip time to the server over the socket, seconds."""
        t0 = time.perf_counter()
        await self._request(Ping(self._rid(), time.time()))
        return time.perf_counter() - t0

    async def frames(self, timeout: float | None = None) -> AsyncIterator[Frame]:
        """Frames as they arrive; ends when the socket closes (or after ``timeout``
        seconds without a frame, raising TimeoutError)."""
        while True:
            while self._queue:
                yield self._queue.popleft()
            if self._closed.is_set():
                return
            self._frame_ready.clear()
            if timeout is None:
                await self._frame_ready.wait()
            else:
                async with asyncio.timeout(timeout):
                    await self._frame_ready.wait()

    async def next_frame(self, timeout: float = 5.0) -> Frame:
        async for f in self.frames(timeout):
            return f
        raise Disconnected("socket closed", self.bye)

    # ------------------------------------------------------------------ BML, emotion
    async def post_bml(
        self,
        character: str,
        bml: str | Mapping[str, Any],
        *,
        via: str = "rest",
        feedback_format: str = "json",
    ) -> dict[str, Any]:
        """Send a BML block (XML text or its JSON form) to a character.

        ``via="rest"`` posts it (202 answer: block_id, warnings, predictions);
        ``via="socket"`` sends it on the socket (the ``ack``), and its feedback then
        arrives on the socket (:meth:`wait_block`). Raises :class:`ServerError`.
        """
        if via == "socket":
            fmt: Literal["json", "xml"] = "xml" if feedback_format == "xml" else "json"
            if isinstance(bml, str):
                msg = Bml(xml=bml, character=character, feedback_format=fmt, request_id=self._rid())
            else:
                msg = Bml(block=dict(bml), character=character, feedback_format=fmt,
                          request_id=self._rid())  # fmt: skip
            self._block(character, _block_id(bml))
            ack = await self._request(msg)
            return ack
        if via != "rest":
            raise ValueError("via must be 'rest' or 'socket'")
        if isinstance(bml, str):
            r = await self.rest.post(
                f"/v1/characters/{character}/bml",
                content=bml.encode(),
                headers={"content-type": "application/xml"},
            )
        else:
            r = await self.rest.post(f"/v1/characters/{character}/bml", json=dict(bml))
        return _json_or_raise(r)

    async def set_emotion(
        self,
        character: str,
        evaluation: float | None = None,
        activation: float | None = None,
        *,
        emotions: Mapping[str, float] | None = None,
        emotionml: str | None = None,
        via: str = "rest",
    ) -> dict[str, Any]:
        """Set a character's emotion: (evaluation, activation), discrete ``emotions``
        with intensities, or an EmotionML document."""
        if via == "socket":
            msg = Emotion(
                character, evaluation, activation,
                dict(emotions) if emotions is not None else None, emotionml, self._rid(),
            )  # fmt: skip
            return await self._request(msg)
        if emotionml is not None:
            r = await self.rest.put(
                f"/v1/characters/{character}/emotion",
                content=emotionml.encode(),
                headers={"content-type": "application/emotionml+xml"},
            )
        elif emotions is not None:
            r = await self.rest.put(
                f"/v1/characters/{character}/emotion", json={"emotions": dict(emotions)}
            )
        else:
            r = await self.rest.put(
                f"/v1/characters/{character}/emotion",
                json={"evaluation": evaluation, "activation": activation},
            )
        return _json_or_raise(r)

    async def wait_block(
        self, block_id: str, character: str, timeout: float = 30.0
    ) -> list[dict[str, Any]]:
        """Wait until a block ends on a character; returns its feedback in order.

        Blocks sent on this socket are followed there; others are asked of the server
        (``GET /v1/characters/{id}/bml/{block}?wait=``). Raises TimeoutError.
        """
        fb = self._blocks.get((character, block_id))
        if fb is not None:
            async with asyncio.timeout(timeout):
                await fb.done.wait()
            return list(fb.messages)
        t_end = time.monotonic() + timeout
        while True:
            left = t_end - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"block {block_id!r} on {character!r} did not end in time")
            r = await self.rest.get(
                f"/v1/characters/{character}/bml/{block_id}",
                params={"wait": min(left, 20.0)},
                timeout=min(left, 20.0) + 5.0,
            )
            status = _json_or_raise(r)
            if status["done"]:
                return list(status["feedback"])

    # ------------------------------------------------------------------ REST helpers
    async def create_character(self, **fields: Any) -> dict[str, Any]:
        """``POST /v1/characters`` with the given fields (id, name, profile, emotion,
        position, heading, lod, seed)."""
        return _json_or_raise(await self.rest.post("/v1/characters", json=fields))

    async def delete_character(self, character: str) -> None:
        r = await self.rest.delete(f"/v1/characters/{character}")
        if r.status_code != 204:
            _json_or_raise(r)

    async def characters(self) -> list[dict[str, Any]]:
        return list(_json_or_raise(await self.rest.get("/v1/characters"))["characters"])

    async def health(self) -> dict[str, Any]:
        return _json_or_raise(await self.rest.get("/v1/health"))

    async def whoami(self) -> dict[str, Any]:
        """``GET /v1/whoami``: ``{"keys_required", "principal", "scopes"}`` of this client's
        key (every scope it allows: they nest, stream < control < admin)."""
        return _json_or_raise(await self.rest.get("/v1/whoami"))

    async def timeline(self, character: str, seconds: float | None = None) -> dict[str, Any]:
        """``GET /v1/characters/{id}/timeline``: what the character's motion program did
        over the last ``seconds`` (default and most: 60): ``motion`` (rests, balance
        shifts, supplemental idles: tick, kind, clip, resting posture from and to),
        ``blocks`` (BML: behaviours, sync points predicted and reached, in ticks),
        ``emotion`` (evaluation and activation sampled at 5 Hz) and ``now`` (phase, clip,
        posture, the tick of the next decision)."""
        params = {} if seconds is None else {"seconds": seconds}
        r = await self.rest.get(f"/v1/characters/{character}/timeline", params=params)
        return _json_or_raise(r)

    async def close(self) -> None:
        """Close the socket (frames not read yet are discarded) and the HTTP client."""
        if self._reader is not None and not self._reader.done():
            # Stop reading first: a consumer far behind would otherwise process its whole
            # backlog before the closing handshake could complete.
            self._reader.cancel()
            await asyncio.gather(self._reader, return_exceptions=True)
        with contextlib.suppress(Exception):
            await self.ws.close()
        if self._rest is not None:
            await self._rest.aclose()

    async def wait_closed(self, timeout: float = 10.0) -> None:
        async with asyncio.timeout(timeout):
            await self._closed.wait()


def _block_id(bml: str | Mapping[str, Any]) -> str:
    if isinstance(bml, Mapping):
        return str(bml.get("id", ""))
    import xml.etree.ElementTree as ET

    try:
        return ET.fromstring(bml).get("id", "")
    except ET.ParseError:
        return ""


def _json_or_raise(r: httpx.Response) -> dict[str, Any]:
    """The JSON object of a successful answer; ``ServerError`` for an error answer (or an
    answer that is not a JSON object)."""
    try:
        body = r.json()
    except json.JSONDecodeError:
        body = None
    if r.status_code >= 400:
        err = (body or {}).get("error", {}) if isinstance(body, dict) else {}
        raise ServerError(str(err.get("code", "http_error")), str(err.get("message", r.text)),
                          r.status_code)  # fmt: skip
    if not isinstance(body, dict):
        raise ServerError("http_error", f"expected a JSON object, got {r.text[:80]!r}",
                          r.status_code)  # fmt: skip
    return body


async def connect(
    url: str,
    key: str | None = None,
    *,
    endpoint: str = "stream",
    queue_size: int = 256,
    open_timeout: float = 10.0,
    stream_port: int | Literal["auto"] | None = None,
) -> PosecastClient:
    """Connect to a server (``http://host:port``) and wait for its hello and schema.

    Args:
        url: the server's base URL.
        key: an API key (sent as a Bearer header, and as ``?key=`` on the socket).
        endpoint: ``"stream"`` or ``"control"`` (control keys; BML over the socket).
        queue_size: frames kept for a slow consumer before the oldest are dropped.
        stream_port: where the stream socket goes: None, the HTTP port's ``/v1/stream``;
            ``"auto"``, the server's broadcast stream port when it has one (``stream_port``
            of ``GET /v1/health``), else the HTTP port; a number, that port. The protocol
            is the same; REST calls always use ``url``.

    Raises :class:`Disconnected` when the server refuses the socket (its ``bye`` says why).
    """
    if endpoint not in ("stream", "control"):
        raise ValueError("endpoint must be 'stream' or 'control'")
    if stream_port is not None and endpoint != "stream":
        raise ValueError("stream_port applies to endpoint 'stream' only")
    http_base, ws_base = _urls(url)
    headers = {"authorization": f"Bearer {key}"} if key else {}
    if stream_port == "auto":
        async with httpx.AsyncClient(timeout=open_timeout) as http:
            health = _json_or_raise(await http.get(f"{http_base}/v1/health"))
        stream_port = health.get("stream_port")
    if stream_port is not None:
        ws_base = _with_port(ws_base, int(stream_port))
    ws_url = f"{ws_base}/v1/{endpoint}" + (f"?{urlencode({'key': key})}" if key else "")
    ws = await ws_connect(
        ws_url, max_size=None, compression=None, open_timeout=open_timeout, max_queue=64
    )
    client = PosecastClient(http_base, ws, headers, queue_size)
    client._start()
    try:
        async with asyncio.timeout(open_timeout):
            await client._ready.wait()
    except TimeoutError:
        await client.close()
        raise
    if client.schema is None:
        await client.close()
        raise Disconnected(
            f"the server closed the socket: {client.bye or client.errors}", client.bye
        )
    return client

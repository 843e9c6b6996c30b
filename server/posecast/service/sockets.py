"""``WS /v1/stream`` and ``WS /v1/control``: one :class:`Session` per socket.

Both endpoints speak the same protocol (``protocol/SPEC.md``); they differ in the scope a
key needs to connect (``stream`` or ``control``). On connect the server sends ``hello``,
``schema`` and the full ``characters`` table; then each client message gets an answer
(``subscribed``, ``unsubscribed``, ``ack``, ``pong``, or ``error`` with the message's
``request_id``). Subscriptions need the ``stream`` scope, ``bml`` and ``emotion`` the
``control`` scope; BML feedback goes to the socket that sent the block.

The receive loop never waits on the engine: a request is checked at once (errors are
immediate), queued for the next tick, and acknowledged when that tick has run.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import socket
from collections.abc import Mapping
from typing import Any

from starlette.types import ASGIApp, Receive, Scope, Send
from starlette.websockets import WebSocket

from posecast_protocol.client_messages import (
    Bml,
    ClientMessage,
    Emotion,
    Ping,
    Pong,
    Subscribe,
    Unsubscribe,
    parse_client_message,
)
from posecast_protocol.errors import ErrorCode, ProtocolError
from posecast_protocol.frames import Encoding
from posecast_protocol.server_messages import ack, bye, encode_server_message, pong, subscribed
from posecast_protocol.server_messages import error as error_message
from posecast_protocol.server_messages import unsubscribed as unsubscribed_message
from posecast_protocol.wire import Format

from ..formats.emotionml import EmotionRequest
from .auth import AuthError, Principal
from .control import Listener, engine_error
from .errors import ApiError
from .fanout import BroadcastConnection, StreamConnection
from .outbox import Outbox, Overflow
from .sessions import CLOSE_NORMAL, CLOSE_POLICY, SessionKind
from .settings import Scope as KeyScope
from .state import ServiceState

log = logging.getLogger("posecast.sockets")

#: Scope key under which :class:`TransportCapture` leaves the connection's transport.
TRANSPORT_KEY = "posecast.transport"


class TransportCapture:
    """Outermost ASGI wrapper: finds the server's transport of a WebSocket connection.

    ASGI cannot abort a connection, and a peer that stopped reading blocks every send,
    the closing frame included. uvicorn's ``send`` is a bound method of its protocol
    object, whose ``transport`` can be aborted (and given a small send buffer, so that a
    stalled reader is noticed soon). Other servers simply get no transport here and the
    session falls back to a normal close.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "websocket":
            transport = getattr(getattr(send, "__self__", None), "transport", None)
            if transport is not None:
                scope = {**scope, TRANSPORT_KEY: transport}
        await self.app(scope, receive, send)


class WsPeer:
    """An outbox peer writing raw ASGI messages (no per-message state checks)."""

    def __init__(self, ws: WebSocket) -> None:
        self._send = ws.send

    async def send_text(self, data: str) -> None:
        await self._send({"type": "websocket.send", "text": data})

    async def send_bytes(self, data: bytes) -> None:
        await self._send({"type": "websocket.send", "bytes": data})


class SessionBase:
    """What both pose-stream endpoints do with a connection's messages, whatever carries
    them: rate limiting, parsing, subscriptions, ping, BML and emotion, errors.

    Subclasses provide :meth:`send` (queue or write one encoded server message) and
    :meth:`close`; ``conn`` is the connection as the fan-out sees it.
    """

    conn: StreamConnection | BroadcastConnection | None
    #: Where this session is reached from another process (``Listener.address``), if so.
    address: str | None = None

    def __init__(
        self, state: ServiceState, principal: Principal, kind: SessionKind, fmt: Format
    ) -> None:
        self.state = state
        self.fmt: Format = fmt
        self.principal = principal
        self.kind: SessionKind = kind
        self.id = state.sessions.next_id()
        self.conn = None
        #: The message being handled, as it came (a gateway forwards it to a shard).
        self.raw: str | bytes = b""

    def send(self, msg: str | bytes) -> None:
        raise NotImplementedError

    def close(self, code: ErrorCode, reason: str, ws_code: int) -> asyncio.Task[None]:
        raise NotImplementedError

    def send_message(self, msg: dict[str, Any]) -> None:
        """Encode ``msg`` in this connection's format and send it."""
        self.send(self.encode(msg))

    def encode(self, msg: dict[str, Any]) -> str | bytes:
        return encode_server_message(msg, self.fmt)

    def error(self, code: ErrorCode, message: str, request_id: str | int | None) -> None:
        self.state.metrics.errors.inc(1.0, code.value)
        self.send(self.encode(error_message(code, message, request_id)))

    def _set_send_buffer(self, transport: Any) -> None:
        """Set the kernel send buffer of ``transport``'s socket to
        ``limits.stream_send_buffer_bytes`` (0 or no socket: leave it)."""
        size = self.state.settings.limits.stream_send_buffer_bytes
        sock = None if transport is None else transport.get_extra_info("socket")
        if size <= 0 or sock is None:
            return
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, size)
        except (OSError, AttributeError):  # not a TCP socket (tests, other servers)
            pass

    def _detach(self) -> None:
        """Take the connection out of the fan-out (no more frames)."""
        if self.conn is not None:
            self.state.fanout.disconnect(self.conn)

    def receive(self, data: str | bytes) -> None:
        """Handle one client message (text or binary); every failure is answered."""
        lim = self.state.settings.limits
        # Every message costs a token, malformed ones too; the answer still names the
        # message's request id when it can be read.
        wait = self.state.limiter.check(self.principal.id)
        try:
            parsed = parse_client_message(data, max_bytes=lim.max_ws_message_bytes)
        except ProtocolError as e:
            if wait > 0:
                err = self.state.limiter.api_error(wait)
                self.error(err.code, err.message, e.request_id)
            else:
                self.error(e.code, e.message, e.request_id)
            return
        if wait > 0:
            err = self.state.limiter.api_error(wait)
            self.error(err.code, err.message, _rid(parsed))
            return
        self.raw = data
        try:
            self.handle(parsed)
        except ProtocolError as e:
            self.error(e.code, e.message, e.request_id)
        except ApiError as e:
            self.error(e.code, e.message, _rid(parsed))
        except AuthError as e:
            self.error(e.code, e.message, _rid(parsed))

    def handle(self, m: ClientMessage) -> None:
        st = self.state
        if isinstance(m, Subscribe):
            st.auth.require(self.principal, KeyScope.STREAM, "subscribing")
            assert self.conn is not None
            sub = st.fanout.subscribe(self.conn, m)
            if sub.spec.encoding is Encoding.PCA and not self.conn.pca_sent:
                self.send(self.encode(st.basis.to_message()))
                self.conn.pca_sent = True
            req = dataclasses.replace(m, k=sub.spec.k) if sub.spec.k else m
            rate = st.settings.tick_rate / m.rate_divisor
            self.send(self.encode(subscribed(sub.number, req, rate)))
        elif isinstance(m, Unsubscribe):
            assert self.conn is not None
            numbers = st.fanout.unsubscribe(self.conn, m.subscription, m.request_id)
            self.send(self.encode(unsubscribed_message(numbers, m.request_id)))
        elif isinstance(m, Ping):
            self.send(self.encode(pong(st.clock.now(), m.id, m.client_time)))
        elif isinstance(m, Pong):
            pass
        elif isinstance(m, Bml):
            st.auth.require(self.principal, KeyScope.CONTROL, "sending BML")
            if st.cluster is not None:  # a gateway: the owning shard answers
                st.cluster.socket(self, m, self.raw)
            else:
                self._bml(m)
        elif isinstance(m, Emotion):
            st.auth.require(self.principal, KeyScope.CONTROL, "setting emotions")
            if st.cluster is not None:
                st.cluster.socket(self, m, self.raw)
            else:
                self._emotion(m)

    def _bml(self, m: Bml) -> None:
        ctl = self.state.control
        listener = Listener(self.send, m.feedback_format, m.request_id, self.fmt, self.address)
        block_id = None
        try:  # a refused block is answered with BML warningFeedback, then the error
            if m.xml is not None:
                block = ctl.parse_bml(m.xml, "xml")
            else:
                assert m.block is not None
                block = ctl.parse_bml(m.block, "json")
            block_id = block.id
            chars = ctl.check_bml(block, m.character)
        except ApiError as err:
            for fb in ctl.refusal(listener, m.character, block_id, err):
                self.send(fb)
            raise

        def done(result: Any, error: BaseException | None) -> None:
            if error is not None:
                for fb in ctl.refusal(listener, chars[0], block.id, error):
                    self.send(fb)
                e = engine_error(error)
                self.error(e.code, e.message, m.request_id)
                return
            msg = ack(
                m.request_id,
                "bml",
                block=result["block_id"],
                character=chars[0],
                characters=chars,
                start_tick=result["start_tick"],
                warnings=result["warnings"],
                predictions=result["predictions"],
            )
            self.send(self.encode(msg))

        ctl.submit_bml(block, chars, listener, done)

    def _emotion(self, m: Emotion) -> None:
        """As ``PUT /v1/characters/{id}/emotion``: the character, then the emotion (one
        validator for both, so the same input gets the same error)."""
        ctl = self.state.control
        self.state.roster.get(m.character)  # 404 unknown_character
        if m.emotionml is not None:
            req = ctl.parse_emotion(m.emotionml, "emotionml")
        else:
            req = ctl.emotion_values(m.evaluation, m.activation, m.emotions)
        self._emotion_submit(m, req)

    def _emotion_submit(self, m: Emotion, req: EmotionRequest) -> None:
        def done(result: Any, error: BaseException | None) -> None:
            if error is not None:
                e = engine_error(error)
                self.error(e.code, e.message, m.request_id)
                return
            msg = ack(
                m.request_id,
                "emotion",
                character=m.character,
                evaluation=req.evaluation,
                activation=req.activation,
                tick=result,
            )
            self.send(self.encode(msg))

        self.state.control.set_emotion(m.character, req, done)


class Session(SessionBase):
    """One ASGI socket (``/v1/stream`` or ``/v1/control`` on the HTTP port): its outbox,
    its stream connection, its requests."""

    conn: StreamConnection | None

    def __init__(
        self,
        state: ServiceState,
        ws: WebSocket,
        principal: Principal,
        kind: SessionKind,
        fmt: Format,
    ) -> None:
        super().__init__(state, principal, kind, fmt)
        self.ws = ws
        lim = state.settings.limits
        self.outbox = Outbox(WsPeer(ws), max_messages=lim.control_queue_messages)
        self.transport: Any = ws.scope.get(TRANSPORT_KEY)
        self._closing: asyncio.Task[None] | None = None

    # ------------------------------------------------------------------ lifecycle
    async def run(self) -> None:
        st = self.state
        st.sessions.add(self)
        self._tune_socket()
        self.conn = st.fanout.connect(self.outbox, self.fmt)
        self.send(self.encode(st.hello(self.id)))
        self.send(self.encode(st.schema_message))
        self.conn.sync_table()
        self.outbox.start()
        try:
            await self._receive_loop()
        finally:
            if self._closing is None:
                self._detach()
                await self.outbox.stop()
            else:
                await asyncio.shield(self._closing)
            st.sessions.discard(self)

    def _tune_socket(self) -> None:
        self._set_send_buffer(self.transport)

    def close(self, code: ErrorCode, reason: str, ws_code: int) -> asyncio.Task[None]:
        """Close with ``bye`` and a close frame (idempotent; returns the closing task)."""
        if self._closing is None:
            self._closing = asyncio.get_running_loop().create_task(
                self._close(code, reason, ws_code)
            )
        return self._closing

    async def _close(self, code: ErrorCode, reason: str, ws_code: int) -> None:
        self._detach()
        slow = code is ErrorCode.TOO_SLOW
        if not slow:
            await self.outbox.flush(timeout=1.0)
        await self.outbox.stop()
        # A stalled peer gets as long as the drop limit to read what is queued and the bye.
        wait = max(2.0, self.state.settings.limits.slow_subscriber_seconds) if slow else 2.0
        try:
            async with asyncio.timeout(wait):
                msg = self.encode(bye(code, reason))
                peer = WsPeer(self.ws)
                await (peer.send_text(msg) if isinstance(msg, str) else peer.send_bytes(msg))
                # The close reason repeats the bye code (SPEC.md, 1).
                await self.ws.send(
                    {"type": "websocket.close", "code": ws_code, "reason": code.value}
                )
        except TimeoutError:
            if self.transport is not None:
                self.transport.abort()
        except Exception:  # the peer is gone already
            pass

    def send(self, msg: str | bytes) -> None:
        try:
            self.outbox.send(msg)
        except Overflow:
            self.state.metrics.subscribers_dropped.inc(1.0, "queue_overflow")
            self.close(
                ErrorCode.TOO_SLOW,
                f"more than {self.outbox.max_messages} messages are waiting: the client is "
                "not reading",
                CLOSE_POLICY,
            )

    # ------------------------------------------------------------------ receiving
    async def _receive_loop(self) -> None:
        while True:
            msg = await self.ws.receive()
            if msg["type"] == "websocket.disconnect":
                return
            data = msg.get("text")
            if data is None:
                data = msg.get("bytes")
            if data is None or self._closing is not None:
                continue
            self.receive(data)


def _rid(m: ClientMessage) -> str | int | None:
    return getattr(m, "request_id", None) if not isinstance(m, Ping | Pong) else m.id


@dataclasses.dataclass(frozen=True)
class Refusal:
    """Why a socket is refused: the ``error`` code and message, and the ``bye`` code."""

    code: ErrorCode
    message: str
    bye_code: ErrorCode

    def messages(self, fmt: Format) -> list[str | bytes]:
        """The ``error`` and ``bye`` messages to send before closing."""
        return [
            encode_server_message(m, fmt)
            for m in (error_message(self.code, self.message), bye(self.bye_code, self.message))
        ]

    @property
    def close_code(self) -> int:
        return CLOSE_NORMAL if self.bye_code is ErrorCode.SHUTTING_DOWN else CLOSE_POLICY


def admit(
    state: ServiceState,
    kind: SessionKind,
    headers: Mapping[str, str],
    query: Mapping[str, str],
    client: str | None,
    client_port: int | None = None,
) -> tuple[Principal, Format] | tuple[Refusal, Format]:
    """Check a new socket of either endpoint (``kind`` "stream" or "control"): the
    ``format`` query parameter, the key and its scope, shutdown, the connection limit.
    Returns the principal and the control-message format, or the refusal."""
    fmt_arg = query.get("format", "json")
    fmt: Format = "msgpack" if fmt_arg == "msgpack" else "json"
    if fmt_arg not in ("json", "msgpack"):
        msg = f"the query parameter format must be 'json' or 'msgpack', got {fmt_arg[:40]!r}"
        return Refusal(ErrorCode.INVALID_FIELD, msg, ErrorCode.POLICY), fmt
    scope = KeyScope.STREAM if kind == "stream" else KeyScope.CONTROL
    try:
        principal = state.auth.authenticate(headers, query.get("key"), client, client_port)
        state.auth.require(principal, scope, f"/v1/{kind}")
    except AuthError as e:
        code = {401: ErrorCode.UNAUTHORIZED, 429: ErrorCode.RATE_LIMITED}.get(
            e.status, ErrorCode.FORBIDDEN
        )
        return Refusal(e.code, e.message, code), fmt
    if state.closing:
        return Refusal(
            ErrorCode.SHUTTING_DOWN, "the server is shutting down", ErrorCode.SHUTTING_DOWN
        ), fmt
    limit = state.settings.limits.max_stream_connections
    if len(state.sessions) >= limit:
        msg = f"the server holds its maximum of {limit} sockets; try again later"
        return Refusal(ErrorCode.LIMIT_EXCEEDED, msg, ErrorCode.LIMIT_EXCEEDED), fmt
    return principal, fmt


async def serve_socket(state: ServiceState, ws: WebSocket, kind: SessionKind) -> None:
    """Authenticate, accept, and run a session until the socket closes."""
    client = ws.client.host if ws.client else None
    port = ws.client.port if ws.client else None
    principal, fmt = admit(state, kind, ws.headers, ws.query_params, client, port)
    await ws.accept()
    if isinstance(principal, Refusal):
        state.metrics.errors.inc(1.0, principal.code.value)
        for data in principal.messages(fmt):
            await (ws.send_text(data) if isinstance(data, str) else ws.send_bytes(data))
        await ws.close(principal.close_code, principal.bye_code.value)
        return
    await Session(state, ws, principal, kind, fmt).run()

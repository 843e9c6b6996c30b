"""The app factory: ``create_app(settings)`` gives a fresh FastAPI app with its own state.

The lifespan loads the database (unless one is given), builds the :class:`ServiceState`,
adds the demo crowd, starts the ticker; on shutdown every socket gets ``bye`` and a
close frame before the ticker stops.
"""

from __future__ import annotations

import asyncio
import gc
import inspect
import json
import logging
import socket
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager

from fastapi import FastAPI, WebSocket
from starlette.middleware.cors import CORSMiddleware
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from posecast.engine.database.motiondb import MotionDB
from posecast_protocol.errors import ErrorCode

from .. import __version__
from ..formats.database import open_database
from .broadcast import PATH, BroadcastServer, bind_stream_socket, event_loop_name
from .demo import start_demo
from .errors import ApiError, error_body, install_error_handlers
from .memory import keep_collections_short
from .metrics import Metrics
from .origins import OriginPolicy
from .recording import Recordings
from .routes import ROUTERS
from .settings import Settings
from .sockets import TransportCapture, serve_socket
from .state import ServiceState
from .store import StateStore, open_store
from .viewer import install_docs, install_viewer
from .vmc_sender import VmcSenders

log = logging.getLogger("posecast.service")

DESCRIPTION = """\
posecast streams the joint poses of a crowd of virtual humans at a fixed rate and takes
BML and emotions from dialogue managers.

* REST (this page): characters, BML blocks, emotions, reference data, health, metrics.
* `WS /v1/stream`: pose frames (binary, see `protocol/SPEC.md`) for the characters a
  subscriber selects, at the tick rate or a divisor of it.
* `WS /v1/control`: BML and emotions in, acknowledgements and BML feedback out.
* `ws://HOST:STREAM_PORT/v1/stream` (the port is `stream_port` in `/v1/health`): the same
  pose stream, served by a broadcast loop that carries many more subscribers.

Authentication (when the server has API keys): `Authorization: Bearer KEY` or
`X-API-Key: KEY` (WebSockets may use `?key=KEY`). Scopes: `stream` < `control` < `admin`.
Errors are `{"error": {"code": ..., "message": ...}}`.
"""


class BodyTooLarge(ApiError):
    def __init__(self, limit: int) -> None:
        super().__init__(
            413, ErrorCode.BODY_TOO_LARGE, f"request bodies are limited to {limit} bytes"
        )


class HttpGuard:
    """Pure ASGI: refuses requests and WebSocket handshakes whose Host or Origin header the
    server does not answer (:mod:`.origins`, 403), bodies over the limit (before reading
    them when Content-Length says so, else as they stream in), and counts answers by
    method and status."""

    def __init__(
        self, app: ASGIApp, limit: int, metrics: Metrics, origins: OriginPolicy | None = None
    ) -> None:
        self.app = app
        self.limit = limit
        self.metrics = metrics
        self.origins = origins

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        if self.origins is not None:
            host = origin = None
            for name, value in scope["headers"]:
                if name == b"host":
                    host = value.decode("latin-1")
                elif name == b"origin":
                    origin = value.decode("latin-1")
            why = self.origins.check(host, origin, scope.get("scheme", "http"))
            if why is not None:
                await self._forbid(scope, send, why)
                return
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        method = scope["method"]
        status = {"code": 500}

        async def counting_send(msg: Message) -> None:
            if msg["type"] == "http.response.start":
                status["code"] = msg["status"]
            await send(msg)

        for name, value in scope["headers"]:
            if name == b"content-length":
                try:
                    too_big = int(value) > self.limit
                except ValueError:
                    too_big = False
                if too_big:
                    await self._refuse(counting_send)
                    self.metrics.requests.inc(1.0, method, "413")
                    return
        seen = 0

        async def limited_receive() -> Message:
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.limit:
                    raise BodyTooLarge(self.limit)
            return msg

        try:
            await self.app(scope, limited_receive, counting_send)
        finally:
            self.metrics.requests.inc(1.0, method, str(status["code"]))

    async def _forbid(self, scope: Scope, send: Send, why: str) -> None:
        self.metrics.errors.inc(1.0, ErrorCode.FORBIDDEN.value)
        body = json.dumps(error_body(ErrorCode.FORBIDDEN, why)).encode()
        headers = [(b"content-type", b"application/json"),
                   (b"content-length", str(len(body)).encode())]  # fmt: skip
        if scope["type"] == "http":
            self.metrics.requests.inc(1.0, scope["method"], "403")
            await send({"type": "http.response.start", "status": 403, "headers": headers})
            await send({"type": "http.response.body", "body": body})
        elif "websocket.http.response" in scope.get("extensions", {}):
            # refused before the handshake completes: a plain HTTP 403 with the reason
            await send({"type": "websocket.http.response.start", "status": 403,
                        "headers": headers})  # fmt: skip
            await send({"type": "websocket.http.response.body", "body": body})
        else:
            await send({"type": "websocket.close", "code": 1008, "reason": "forbidden"})

    async def _refuse(self, send: Send) -> None:
        code = ErrorCode.BODY_TOO_LARGE
        self.metrics.errors.inc(1.0, code.value)
        body = json.dumps(
            error_body(code, f"request bodies are limited to {self.limit} bytes")
        ).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


def create_app(
    settings: Settings | None = None,
    database: MotionDB | None = None,
    stream_socket: socket.socket | None = None,
    store: StateStore | None = None,
    configure: Callable[[ServiceState], Awaitable[None] | None] | None = None,
) -> FastAPI:
    """A new app; ``database`` (already loaded) saves loading ``settings.database``;
    ``stream_socket`` (listening) is where the broadcast stream serves (default: bound by
    the lifespan as ``settings.stream_port`` says, see :mod:`.broadcast`); ``store`` is
    where its state survives restarts (default: opened by the lifespan as
    ``settings.state_dir`` and ``settings.state`` say, see :mod:`.durable`); ``configure``
    is called with the new state before it restores and starts (a cluster's shard and
    gateway put their ticker and hooks in, ``service.cluster``)."""
    settings = settings or Settings()
    metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        db = database if database is not None else open_database(settings.database)
        st_store = store if store is not None else open_store(settings.state_dir, settings.state)
        state = ServiceState(settings, db, metrics, st_store)
        app.state.posecast = state
        if configure is not None:
            done = configure(state)
            if inspect.isawaitable(done):
                await done
        warm = await asyncio.to_thread(state.warm_up)
        log.info("engine warmed up in %.2f s", warm)
        state.durable.restore(state)  # what the last run left (before the first tick)
        state.start()
        state.durable.start(state)
        state.spawn(keep_collections_short(state.num_characters, settings.gc_freeze_every))
        sock = stream_socket if stream_socket is not None else bind_stream_socket(settings)
        stream = BroadcastServer(state, sock, origins) if sock is not None else None
        if stream is not None:
            origins.add_ports([stream.port])
            await stream.start()
            log.info(
                "broadcast stream on port %d%s (event loop %s)",
                stream.port,
                PATH,
                event_loop_name(),
            )
        if settings.demo:  # into a new state only: after that, the demo crowd is its own
            await start_demo(
                state, settings.demo, gestures=settings.demo_gestures,
                add=not state.durable.resumed,
            )  # fmt: skip
        await app.state.vmc.start_configured(state)
        await app.state.vmc.restore(state)
        app.state.recordings.restore(state)
        # What exists now (database tables, idle library, lexicon, the demo crowd) lives as
        # long as the server: out of the collector's scans, a full pass no longer stalls the
        # tick (~50 ms for 10,000 characters' objects, BENCHMARKS.md).
        gc.collect()
        gc.freeze()
        log.info(
            "posecast %s: %d Hz, database of %d frames%s, %s engine backend",
            __version__,
            int(settings.tick_rate),
            db.num_frames,
            " (built-in, synthetic)" if db.synthetic else "",
            state.sim.crowd.backend,
        )
        try:
            yield
        finally:
            await app.state.vmc.stop_all()
            await state.stop()
            if stream is not None:
                await stream.stop()

    app = FastAPI(
        title="posecast",
        version=__version__,
        description=DESCRIPTION,
        lifespan=lifespan,
        docs_url=None,  # served by install_docs from local assets (no CDN)
        redoc_url=None,
        openapi_tags=[
            {"name": "characters", "description": "The crowd."},
            {"name": "behaviour", "description": "BML and emotion."},
            {"name": "reference", "description": "Skeleton, database and gesture lexicon."},
            {"name": "server", "description": "Health and metrics."},
        ],
    )
    install_error_handlers(app, metrics)
    app.state.recordings = Recordings()
    app.state.vmc = VmcSenders()
    for router in ROUTERS:
        app.include_router(router)
    install_viewer(app)
    install_docs(app)

    @app.websocket("/v1/stream")
    async def stream(ws: WebSocket) -> None:
        await serve_socket(app.state.posecast, ws, "stream")

    @app.websocket("/v1/control")
    async def control(ws: WebSocket) -> None:
        await serve_socket(app.state.posecast, ws, "control")

    origins = OriginPolicy(settings)
    app.state.origins = origins
    if settings.allowed_origins:  # CORS answers for the pages allowed (preflights too)
        app.add_middleware(
            CORSMiddleware,
            allow_origins=["*"] if "*" in settings.allowed_origins else settings.allowed_origins,
            allow_methods=["GET", "POST", "PUT", "PATCH", "DELETE"],
            allow_headers=["Authorization", "X-API-Key", "Content-Type"],
            expose_headers=["Location", "Retry-After"],
            max_age=600,
        )
    app.add_middleware(
        HttpGuard, limit=settings.limits.max_body_bytes, metrics=metrics, origins=origins
    )
    app.add_middleware(TransportCapture)
    return app

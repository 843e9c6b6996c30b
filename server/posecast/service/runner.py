"""Running the app under uvicorn, with a shutdown that says goodbye.

uvicorn's own shutdown closes WebSockets with code 1012 and no reason *before* the app's
lifespan ends; :class:`PosecastServer` first lets the app send every socket a ``bye``
message and a close frame (1001, "shutting_down: ..."), then hands over to uvicorn.
The listening socket is bound here, so ``--port 0`` works and the chosen port is printed.
"""

from __future__ import annotations

import logging
import signal
import socket
import sys
from typing import Any

import uvicorn
from fastapi import FastAPI

from .app import create_app
from .broadcast import PATH, bind_stream_socket, event_loop_name
from .cluster.bus import BusOptions
from .connections import ConnectionGuard, automatic_cap, guarded_protocol, raise_open_files
from .logs import install_redaction
from .settings import Settings, SettingsError, check_bind
from .store import StoreError, open_store

log = logging.getLogger("posecast.service")

#: The line printed once the server accepts connections (tools parse it).
READY_LINE = "posecast: listening on {url}"
#: Printed just before it when the broadcast stream listens.
STREAM_LINE = "posecast: broadcast stream on {url} ({loop})"


class PosecastServer(uvicorn.Server):
    """uvicorn's server, with a graceful goodbye to every socket and a ready line."""

    def __init__(
        self, config: uvicorn.Config, app: FastAPI, url: str, stream_url: str | None = None
    ) -> None:
        super().__init__(config)
        self.posecast_app = app
        self.url = url
        self.stream_url = stream_url

    async def startup(self, sockets: list[socket.socket] | None = None) -> None:
        await super().startup(sockets)
        if self.started:
            if self.stream_url is not None:
                line = STREAM_LINE.format(url=self.stream_url, loop=event_loop_name())
                print(line, flush=True)
            print(READY_LINE.format(url=self.url), flush=True)

    async def shutdown(self, sockets: list[socket.socket] | None = None) -> None:
        state = getattr(self.posecast_app.state, "posecast", None)
        if state is not None:
            # gestures faded out, the ticker stopped, the last engine snapshot written:
            # the state after the last frame the sockets get (service.durable)
            try:
                await state.durable.shutdown(state)
            except Exception:
                log.exception("the state could not be saved at shutdown")
            await state.close_sessions("server shutting down")
        await super().shutdown(sockets)


def bind(host: str, port: int) -> socket.socket:
    """A listening TCP socket on ``host:port`` (port 0: any free port)."""
    infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    family, kind, proto, _, addr = infos[0]
    sock = socket.socket(family, kind, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(addr)
    sock.listen(2048)
    sock.set_inheritable(True)
    return sock


def build_server(
    settings: Settings, cluster: BusOptions | None = None, **uvicorn_options: Any
) -> tuple[PosecastServer, socket.socket]:
    """The server and its bound socket (raises ``SettingsError`` for a refused bind);
    with ``cluster``, a gateway of that cluster (``service.cluster.gateway``: no engine,
    no state of its own)."""
    check_bind(settings)
    install_redaction()  # no API key reaches a log line of this process from now on
    lim = settings.limits
    cap = lim.max_connections or automatic_cap(raise_open_files())
    guard = ConnectionGuard(cap, lim.header_timeout_seconds)
    try:
        store = open_store(settings.state_dir, settings.state and cluster is None)
    except StoreError as e:
        raise SettingsError(str(e)) from None
    try:
        stream_sock = bind_stream_socket(settings)
    except ValueError as e:
        store.close()
        raise SettingsError(str(e)) from None
    try:
        sock = bind(settings.host, settings.port)
    except OSError:
        store.close()
        if stream_sock is not None:
            stream_sock.close()
        raise
    if cluster is not None:
        from .cluster.gateway import gateway_app

        app, _gw = gateway_app(settings, cluster, stream_socket=stream_sock, store=store)
    else:
        app = create_app(settings, stream_socket=stream_sock, store=store)
    app.state.connections = guard
    host, port = sock.getsockname()[:2]
    app.state.origins.add_ports([port])
    shown = f"[{host}]" if ":" in host else host
    stream_url = None
    if stream_sock is not None:
        stream_url = f"ws://{shown}:{stream_sock.getsockname()[1]}{PATH}"
    config = uvicorn.Config(
        app,
        log_level=settings.log_level,
        lifespan="on",
        loop="auto",  # uvloop when installed (uvicorn[standard]); the broadcast stream shares it
        ws="websockets-sansio",
        # Larger than our own limit, so that an oversized message gets a precise error
        # from the protocol layer instead of a bare 1009 close.
        ws_max_size=4 * settings.limits.max_ws_message_bytes,
        ws_per_message_deflate=False,  # pose frames are raw arrays: compression costs CPU
        timeout_graceful_shutdown=5,
        http=guarded_protocol(guard),  # header timeout and connection cap
        timeout_keep_alive=lim.keep_alive_seconds,
        # no uvicorn-level cap (it answers 503 to everyone, health included): the guard
        # closes idle connections instead
        **uvicorn_options,
    )
    return PosecastServer(config, app, f"http://{shown}:{port}", stream_url), sock


def run(settings: Settings, cluster: BusOptions | None = None) -> int:
    """Serve until SIGINT/SIGTERM; returns the exit code (0 after a graceful shutdown).
    With ``cluster``: a gateway of that cluster."""
    server, sock = build_server(settings, cluster)
    # uvicorn re-raises the signal it caught once it has shut down; with this handler a
    # SIGTERM then ends the process normally instead of killing it.
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: None)
    try:
        server.run(sockets=[sock])
    finally:
        sock.close()
        signal.signal(signal.SIGTERM, previous)
    return 0 if server.started else 1


def main() -> None:  # pragma: no cover - convenience for ``python -m``
    sys.exit(run(Settings()))

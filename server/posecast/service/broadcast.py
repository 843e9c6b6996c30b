"""The broadcast pose stream: ``ws://HOST:STREAM_PORT/v1/stream``, served by the
``websockets`` library's own asyncio server in the app's process and event loop (uvloop
under ``posecast serve``), beside uvicorn's HTTP port.

It speaks exactly the protocol of ``WS /v1/stream`` (``protocol/SPEC.md``): the same
``hello``, ``schema``, ``characters``, ``subscribe`` / ``unsubscribe`` / ``ping``, BML and
emotion with a control key, the same authentication (header or ``?key=``), ``format``
parameter, limits and errors; its subscriptions join the same fan-out groups, so its
frames are byte for byte the ASGI endpoint's. What differs is the cost: uvicorn hands
every message through an ASGI ``send`` coroutine per connection, while here each tick's
frame of a group is framed once and written to every member's transport in one loop
(:meth:`~.fanout.Fanout._broadcast_frame`), which is what lets one process carry about a
thousand subscribers at 60 Hz. There is no per-connection queue: a connection holding
more than ``limits.stream_write_limit_bytes`` unsent bytes skips frames (counted, warned
with ``warning`` ``frames_dropped``), and after ``limits.slow_subscriber_seconds`` of
skipped frames in a row it is closed with ``bye`` ``too_slow`` and close code 1008.

The port: ``settings.stream_port`` (unset: the HTTP port + 1, or any free port when the
HTTP port is 0; 0: any free port; -1: off). It is announced as ``stream_port`` in
``hello`` and ``GET /v1/health``.
"""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import socket
from urllib.parse import parse_qsl, urlsplit

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from posecast_protocol.errors import ErrorCode
from posecast_protocol.server_messages import bye
from posecast_protocol.wire import Format

from .. import __version__
from .auth import Principal
from .errors import error_body
from .fanout import BroadcastConnection
from .origins import OriginPolicy
from .settings import Settings
from .sockets import Refusal, SessionBase, admit
from .state import ServiceState

log = logging.getLogger("posecast.broadcast")

#: The one path the broadcast port serves.
PATH = "/v1/stream"
#: Pending connections the listening socket queues (as uvicorn's default).
LISTEN_BACKLOG = 2048


def stream_port_for(settings: Settings) -> int | None:
    """The port to bind for the broadcast stream (0: any free port), None when off.

    Raises ValueError when the default (HTTP port + 1) does not exist.
    """
    p = settings.stream_port
    if p is None:
        if settings.port == 0:
            return 0
        if settings.port == 65535:
            raise ValueError(
                "port 65535 has no next port for the broadcast stream: set stream_port"
            )
        return settings.port + 1
    return None if p < 0 else p


def bind_stream_socket(settings: Settings) -> socket.socket | None:
    """A listening socket for the broadcast stream on ``settings.host``, None when off."""
    port = stream_port_for(settings)
    if port is None:
        return None
    infos = socket.getaddrinfo(
        settings.host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
    )
    family, kind, proto, _, addr = infos[0]
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(addr)
        sock.listen(LISTEN_BACKLOG)
    except OSError as e:
        sock.close()
        raise OSError(e.errno, f"broadcast stream port {port}: {e.strerror}") from None
    return sock


class BroadcastSession(SessionBase):
    """One connection of the broadcast port: requests as on ``/v1/stream``; frames are
    written by the fan-out, control messages at once (:meth:`send`)."""

    conn: BroadcastConnection | None

    def __init__(
        self, state: ServiceState, ws: ServerConnection, principal: Principal, fmt: Format
    ) -> None:
        super().__init__(state, principal, "stream", fmt)
        self.ws = ws
        self._closing: asyncio.Task[None] | None = None

    def send(self, msg: str | bytes) -> None:
        if self.conn is not None and self._closing is None:
            self.conn.write(msg)

    async def run(self) -> None:
        st = self.state
        st.sessions.add(self)
        self._tune_socket()
        self.conn = st.fanout.connect_broadcast(self.ws, self.fmt)
        self.send(self.encode(st.hello(self.id)))
        self.send(self.encode(st.schema_message))
        self.conn.sync_table()
        try:
            async for data in self.ws:
                if self._closing is None:
                    self.receive(data)
        except ConnectionClosed:
            pass
        finally:
            if self._closing is None:
                self._detach()
            else:
                await asyncio.shield(self._closing)
            st.sessions.discard(self)

    def _tune_socket(self) -> None:
        self._set_send_buffer(self.ws.transport)

    def close(self, code: ErrorCode, reason: str, ws_code: int) -> asyncio.Task[None]:
        """Close with ``bye`` and a close frame (idempotent; returns the closing task)."""
        if self._closing is None:
            if self.conn is not None:  # the bye goes after everything written so far
                self.conn.write(self.encode(bye(code, reason)))
            self._closing = asyncio.get_running_loop().create_task(self._close(code, ws_code))
        return self._closing

    async def _close(self, code: ErrorCode, ws_code: int) -> None:
        self._detach()
        slow = code is ErrorCode.TOO_SLOW
        # A stalled peer gets as long as the drop limit to read what is queued and the bye.
        wait = max(2.0, self.state.settings.limits.slow_subscriber_seconds) if slow else 2.0
        try:
            async with asyncio.timeout(wait):
                await self.ws.close(ws_code, code.value)  # the reason repeats the bye code
        except TimeoutError:
            self.ws.transport.abort()
        except Exception:  # the peer is gone already
            pass


def _check_request(
    origins: OriginPolicy | None, connection: ServerConnection, request: Request
) -> Response | None:
    """404 for another path; 403 for a Host or Origin the server does not answer
    (:mod:`.origins`), before the handshake."""
    path = urlsplit(request.path).path
    if path != PATH:
        return connection.respond(404, f"the broadcast stream port serves {PATH} only\n")
    if origins is not None:
        why = origins.check(request.headers.get("Host"), request.headers.get("Origin"))
        if why is not None:
            body = json.dumps(error_body(ErrorCode.FORBIDDEN, why))
            response = connection.respond(403, body)
            del response.headers["Content-Type"]  # a multi-dict: replace, not add
            response.headers["Content-Type"] = "application/json"
            return response
    return None


class BroadcastServer:
    """The ``websockets`` server of the broadcast stream, on a socket bound beforehand."""

    def __init__(
        self, state: ServiceState, sock: socket.socket, origins: OriginPolicy | None = None
    ) -> None:
        self.state = state
        self.sock = sock
        self.origins = origins
        self.port = int(sock.getsockname()[1])
        self.server: Server | None = None

    async def start(self) -> None:
        lim = self.state.settings.limits
        self.server = await serve(
            self._handle,
            sock=self.sock,
            process_request=functools.partial(_check_request, self.origins),
            open_timeout=lim.header_timeout_seconds,  # slow or half-open handshakes
            compression=None,  # pose frames are raw arrays: compression costs CPU
            # Larger than our own limit, so that an oversized message gets a precise error
            # from the protocol layer instead of a bare 1009 close (as on the HTTP port).
            max_size=4 * lim.max_ws_message_bytes,
            write_limit=lim.stream_write_limit_bytes,
            server_header=f"posecast/{__version__}",
            logger=log,
            # create_server listens again, with a backlog of 100 unless told: a thousand
            # subscribers connecting at once would overflow it (dropped SYNs, resets).
            backlog=LISTEN_BACKLOG,
        )
        self.state.stream_port = self.port

    async def stop(self) -> None:
        self.state.stream_port = None
        if self.server is not None:
            self.server.close(close_connections=True)
            await self.server.wait_closed()

    async def _handle(self, ws: ServerConnection) -> None:
        st = self.state
        query = dict(parse_qsl(urlsplit(ws.request.path if ws.request else "").query))
        client = ws.remote_address[0] if ws.remote_address else None
        headers = ws.request.headers if ws.request else {}
        port = int(ws.remote_address[1]) if ws.remote_address else None
        principal, fmt = admit(st, "stream", headers, query, client, port)
        if isinstance(principal, Refusal):
            st.metrics.errors.inc(1.0, principal.code.value)
            for data in principal.messages(fmt):
                await ws.send(data)
            await ws.close(principal.close_code, principal.bye_code.value)
            return
        await BroadcastSession(st, ws, principal, fmt).run()


def event_loop_name() -> str:
    """The running event loop's class, e.g. ``uvloop.Loop`` (for the log)."""
    loop = asyncio.get_running_loop()
    return f"{type(loop).__module__.split('.')[0]}.{type(loop).__name__}"

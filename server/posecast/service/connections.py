"""The HTTP port's connections: a header timeout and a connection cap, so that slow,
idle or half-open connections cannot take the server's sockets from real clients.

uvicorn closes keep-alive connections that stay idle between requests, but it waits for
a request's headers for ever: a client that opens connections and sends a few header
bytes (or nothing) holds a file descriptor each, and at the process's open-file limit
the server accepts nothing more, ``/v1/health`` included. :func:`guarded_protocol`
gives uvicorn's HTTP protocol class with two rules added:

* **header timeout**: a connection must have sent a complete request head within
  ``header_timeout`` seconds of opening, and again of each answer it got, or it is
  closed (a request being answered, a long poll or a WebSocket are never cut);
* **connection cap**: when the port holds ``max_connections`` connections (WebSockets
  included), a new one makes the server close the longest-open connection that has no
  request in progress (idle or still sending its head); when every connection is busy,
  the new one is closed at once.

The cap defaults to three quarters of the process's open-file limit (less a reserve for
the database, the state store and the broadcast port), which :func:`raise_open_files`
first raises to its hard maximum.
"""

from __future__ import annotations

import asyncio
import logging
import resource
from typing import Any

from uvicorn.protocols.http.auto import AutoHTTPProtocol

log = logging.getLogger("posecast.connections")

#: File descriptors kept free of HTTP connections (database, store, logs, listeners).
FD_RESERVE = 64


def raise_open_files() -> int:
    """Raise this process's open-file limit to its hard maximum; returns the soft limit."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = hard if hard != resource.RLIM_INFINITY else max(soft, 1 << 16)
    if soft != resource.RLIM_INFINITY and soft < target:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (ValueError, OSError):  # not allowed here: keep the soft limit
            pass
    return int(soft) if soft != resource.RLIM_INFINITY else 1 << 16


def automatic_cap(open_files: int) -> int:
    """The default ``max_connections`` for an open-file limit."""
    return max(32, (open_files - FD_RESERVE) * 3 // 4)


class ConnectionGuard:
    """The HTTP connections of one server, oldest first, and the two rules."""

    def __init__(self, max_connections: int, header_timeout: float) -> None:
        self.max_connections = max_connections
        self.header_timeout = header_timeout
        self.http: dict[Any, None] = {}  # protocol objects, in opening order
        self.evicted = 0
        self.timed_out = 0
        self.refused = 0

    def opened(self, proto: Any, open_now: int) -> bool:
        """Register a new connection (``open_now`` on the port, itself included); returns
        False when it must be closed at once (every other connection is busy)."""
        self.http[proto] = None
        if open_now <= self.max_connections:
            return True
        for old in self.http:
            if old is not proto and not _busy(old):
                self.evicted += 1
                self.forget(old)
                old.transport.close()
                return True
        self.refused += 1
        self.forget(proto)
        return False

    def forget(self, proto: Any) -> None:
        self.http.pop(proto, None)


def _busy(proto: Any) -> bool:
    """A request of ``proto`` is being answered (its head is complete)."""
    cycle = getattr(proto, "cycle", None)
    return cycle is not None and not cycle.response_complete


def guarded_protocol(guard: ConnectionGuard) -> type[asyncio.Protocol]:
    """uvicorn's HTTP protocol class (httptools or h11) with ``guard``'s rules."""

    class GuardedHTTPProtocol(AutoHTTPProtocol):  # type: ignore[misc, valid-type]
        _head_timer: asyncio.TimerHandle | None = None

        def connection_made(self, transport: asyncio.Transport) -> None:
            super().connection_made(transport)
            if not guard.opened(self, len(self.connections)):
                transport.abort()
                return
            self._arm()

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm()
            guard.forget(self)
            super().connection_lost(exc)

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing():
                self._arm()  # the next request's head is due within the timeout too

        def handle_websocket_upgrade(self, *args: Any) -> None:
            self._disarm()
            guard.forget(self)  # a socket now: never evicted, capped by its own limit
            super().handle_websocket_upgrade(*args)

        def _arm(self) -> None:
            self._disarm()
            self._head_timer = self.loop.call_later(guard.header_timeout, self._head_late)

        def _disarm(self) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _head_late(self) -> None:
            self._head_timer = None
            if not _busy(self) and not self.transport.is_closing():
                guard.timed_out += 1
                guard.forget(self)
                self.transport.close()

    return GuardedHTTPProtocol

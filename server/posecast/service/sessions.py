"""The open sockets of one app: a registry the state owns and the sessions join.

``ServiceState`` needs to count, find and close the sessions (health, metrics, dropping a
slow subscriber, shutdown) without knowing how a session reads and writes its socket;
``sockets.Session`` and ``broadcast.BroadcastSession`` add themselves when they start and
leave when they end. The registry sees a session only through :class:`Session`, so it
imports neither module (no import cycle between the state and the sockets).
"""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from typing import Any, Literal, Protocol

from posecast_protocol.errors import ErrorCode

#: Which endpoint a session serves: the pose stream or the control socket.
SessionKind = Literal["stream", "control"]

#: WebSocket close codes (SPEC.md, 1): normal shutdown, policy violation.
CLOSE_NORMAL = 1000
CLOSE_POLICY = 1008


class Session(Protocol):
    """What the registry needs of a session."""

    @property
    def id(self) -> str: ...
    @property
    def kind(self) -> SessionKind: ...
    @property
    def conn(self) -> object | None:
        """The session's connection as the fan-out knows it (None before it connects)."""
        ...

    def close(self, code: ErrorCode, reason: str, ws_code: int) -> asyncio.Task[None]:
        """Send ``bye`` and a close frame (idempotent); the task that does it."""
        ...

    def send_message(self, msg: dict[str, Any]) -> None:
        """Queue one server message (encoded as the session's format)."""
        ...


class SessionRegistry:
    """The sessions of one app, and the ids they are given (``s-1``, ``s-2``, ...)."""

    def __init__(self) -> None:
        self._items: set[Session] = set()
        self._ids = 0

    def next_id(self) -> str:
        self._ids += 1
        return f"s-{self._ids}"

    def add(self, session: Session) -> None:
        self._items.add(session)

    def discard(self, session: Session) -> None:
        self._items.discard(session)

    def __len__(self) -> int:
        return len(self._items)

    def __iter__(self) -> Iterator[Session]:
        return iter(list(self._items))

    def count(self, kind: SessionKind) -> int:
        """Open sessions of one endpoint kind."""
        return sum(1 for s in self._items if s.kind == kind)

    def of_connection(self, conn: object) -> Session | None:
        """The session whose fan-out connection is ``conn``, if it is open."""
        for s in self._items:
            if s.conn is conn:
                return s
        return None

    def notify(self, msg: dict[str, Any]) -> None:
        """Send ``msg`` (a server message, e.g. a ``warning``) to every open session."""
        for s in list(self._items):
            s.send_message(msg)

    async def close_all(self, code: ErrorCode, reason: str, ws_code: int) -> None:
        """Close every session (``bye`` ``code``, close frame ``ws_code``) and wait."""
        sessions = list(self._items)
        if sessions:
            await asyncio.gather(
                *(s.close(code, reason, ws_code) for s in sessions), return_exceptions=True
            )

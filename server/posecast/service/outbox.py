"""One connection's outgoing side: a queue of control messages, one-slot frame buffers,
and the task that sends them.

The tick never waits on a client: it puts each frame into the subscription's single
slot (replacing, and counting, a frame that was not sent yet) and wakes the sender task.
The sender writes control messages first, then the slots' frames. A connection whose
sender has made no progress for ``stall_seconds`` while it had something to send is
reported stalled; the owner then closes it.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import deque
from collections.abc import Awaitable, Callable, Sequence
from typing import Protocol

log = logging.getLogger("posecast.outbox")


class Peer(Protocol):
    """Where an outbox writes: a WebSocket, or a test double."""

    async def send_text(self, data: str) -> None: ...

    async def send_bytes(self, data: bytes) -> None: ...


class Overflow(Exception):
    """More control messages are queued than the limit allows."""


#: Hook run by the sender right before a frame goes out (e.g. to bring the peer's copy
#: of the character table to the frame's version); returns messages to send first.
BeforeFrame = Callable[[int], Sequence[str | bytes]]


class Outbox:
    """The outgoing queue and sender task of one connection.

    Args:
        peer: the connection.
        max_messages: limit on queued control messages (``Overflow`` beyond it).
        before_frame: called with a frame's table version before the frame is sent.
        on_sent: called with the byte length and the tick timestamp of each frame sent.
        clock: monotonic seconds.
    """

    def __init__(
        self,
        peer: Peer,
        max_messages: int = 10_000,
        before_frame: BeforeFrame | None = None,
        on_sent: Callable[[int, float], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.peer = peer
        self.max_messages = max_messages
        self.before_frame = before_frame
        self.on_sent = on_sent
        self.clock = clock
        self.messages: deque[str | bytes] = deque()
        self.slots: dict[int, tuple[bytes, int, float]] = {}
        self.frames_dropped = 0
        self.frames_sent = 0
        self.idle = True
        self.progress_at = clock()
        self.closed = False
        self._wake = asyncio.Event()
        self._task: asyncio.Task[None] | None = None

    # ------------------------------------------------------------------ producers
    def send(self, msg: str | bytes) -> None:
        """Queue a control message (text JSON or binary msgpack)."""
        if self.closed:
            return
        if len(self.messages) >= self.max_messages:
            raise Overflow(f"more than {self.max_messages} messages wait to be sent")
        self.messages.append(msg)
        self._kick()

    def put_frame(self, slot: int, frame: bytes, table_version: int, stamp: float = 0.0) -> bool:
        """Put the newest frame of subscription ``slot`` (of table ``table_version``, tick
        time ``stamp``); False if it replaced an unsent one."""
        if self.closed:
            return True
        fresh = slot not in self.slots
        if not fresh:
            self.frames_dropped += 1
        self.slots[slot] = (frame, table_version, stamp)
        self._kick()
        return fresh

    def drop_slot(self, slot: int) -> None:
        self.slots.pop(slot, None)

    def stalled(self, stall_seconds: float) -> bool:
        """True if data has waited ``stall_seconds`` without a single send completing."""
        return not self.idle and self.clock() - self.progress_at > stall_seconds

    def _kick(self) -> None:
        if self.idle:
            self.idle = False
            self.progress_at = self.clock()
        self._wake.set()

    # ------------------------------------------------------------------ sender
    def start(self) -> asyncio.Task[None]:
        self._task = asyncio.get_running_loop().create_task(self._run())
        return self._task

    async def stop(self) -> None:
        """Stop sending (unsent data is discarded)."""
        self.closed = True
        if self._task is not None and not self._task.done():
            self._task.cancel()
        if self._task is not None:
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            except Exception:  # the peer failed on its own; nothing more to send anyway
                pass

    async def flush(self, timeout: float) -> bool:
        """Wait until everything queued has been sent; False on timeout."""
        t_end = self.clock() + timeout
        while not self.idle and not self.closed:
            if self.clock() > t_end or (self._task is not None and self._task.done()):
                return False
            await asyncio.sleep(0.01)
        return True

    async def _emit(self, send: Awaitable[None]) -> None:
        await send
        self.progress_at = self.clock()

    async def _run(self) -> None:
        peer = self.peer
        while not self.closed:
            await self._wake.wait()
            self._wake.clear()
            while (self.messages or self.slots) and not self.closed:
                while self.messages:
                    msg = self.messages.popleft()
                    if isinstance(msg, str):
                        await self._emit(peer.send_text(msg))
                    else:
                        await self._emit(peer.send_bytes(msg))
                for slot in list(self.slots):
                    item = self.slots.pop(slot, None)
                    if item is None:
                        continue
                    frame, version, stamp = item
                    if self.before_frame is not None:
                        for m in self.before_frame(version):
                            if isinstance(m, str):
                                await self._emit(peer.send_text(m))
                            else:
                                await self._emit(peer.send_bytes(m))
                    await self._emit(peer.send_bytes(frame))
                    self.frames_sent += 1
                    if self.on_sent is not None:
                        self.on_sent(len(frame), stamp)
                    if self.messages:
                        break  # control messages (errors, acks) go before more frames
            if not self._wake.is_set():
                self.idle = True

"""In-process subscribers of the fan-out: recorders and VMC senders see the stream exactly
as a WebSocket client does (same frames, same character table), without a socket.

A :class:`FrameTap` registers a connection with the fan-out through an :class:`Outbox`
whose peer decodes what it is sent: ``characters`` messages keep a
``posecast_protocol.CharacterTable``, pose frames are decoded and handed to the tap's
``on_frame``. The outbox's sender task runs the callback, never the tick: a slow callback
costs the tap frames (counted in ``dropped``), not the other subscribers. Because it uses
only the fan-out's public interface, the same code would work against a fan-out fed from
a message bus in another process.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

from posecast_protocol.client_messages import CharacterSelection, Subscribe
from posecast_protocol.frames import Encoding, PoseFrame, decode_frame
from posecast_protocol.schema import CharacterTable
from posecast_protocol.server_messages import parse_server_message

from .fanout import StreamConnection, Subscription
from .outbox import Outbox

if TYPE_CHECKING:
    from .state import ServiceState

log = logging.getLogger("posecast.taps")

#: Called by the tap's sender task with each decoded frame and the table it refers to.
FrameFn = Callable[[PoseFrame, CharacterTable], None]


@dataclass
class _Peer:
    tap: FrameTap

    async def send_text(self, data: str) -> None:
        self.tap.on_message(data)

    async def send_bytes(self, data: bytes) -> None:
        self.tap.on_bytes(data)


class FrameTap:
    """A subscription of the fan-out that calls ``on_frame`` with every decoded frame.

    Args:
        state: the service.
        on_frame: ``(frame, table)``; exceptions are logged and counted, the tap goes on.
        characters: the selection (as in ``subscribe``).
        encoding: ``f32`` (exact float32 rotations) by default.
        rate_divisor: every n-th tick.
    """

    def __init__(
        self,
        state: ServiceState,
        on_frame: FrameFn,
        characters: CharacterSelection = "all",
        encoding: Encoding = Encoding.F32,
        rate_divisor: int = 1,
        channels: tuple[str, ...] = ("body",),
    ) -> None:
        self.state = state
        self.on_frame = on_frame
        self.request = Subscribe(
            characters=characters, encoding=encoding, rate_divisor=rate_divisor,
            channels=channels,
        )  # fmt: skip
        self.table = CharacterTable()
        self.outbox = Outbox(_Peer(self))
        self.conn: StreamConnection | None = None
        self.subscription: Subscription | None = None
        self.frames = 0
        self.failures = 0

    @property
    def dropped(self) -> int:
        """Frames the fan-out replaced before the tap's sender had taken them."""
        return self.outbox.frames_dropped

    def start(self) -> None:
        """Connect and subscribe (raises the fan-out's ``ProtocolError``, e.g. for unknown
        character ids)."""
        fanout = self.state.fanout
        self.conn = fanout.connect(self.outbox, "json")
        try:
            self.subscription = fanout.subscribe(self.conn, self.request)
        except Exception:
            fanout.disconnect(self.conn)
            self.conn = None
            raise
        self.conn.sync_table()
        self.outbox.start()

    async def stop(self) -> None:
        if self.conn is not None:
            self.state.fanout.disconnect(self.conn)
            self.conn = None
        await self.outbox.stop()

    # ------------------------------------------------------------------ the peer side
    def on_message(self, data: str) -> None:
        msg = parse_server_message(data)
        if msg["type"] == "characters":
            self.table.apply(msg)

    def on_bytes(self, data: bytes) -> None:
        frame = decode_frame(data)
        self.frames += 1
        try:
            self.on_frame(frame, self.table)
        except Exception:
            self.failures += 1
            log.exception("frame tap callback failed on frame %d", frame.frame_number)

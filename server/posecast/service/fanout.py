"""Fan-out: one encoded pose frame per distinct subscription, handed to every subscriber.

Subscriptions asking for the same thing (character selection, encoding, k, world
positions, rate divisor) form a *group*; each tick the group's frame is encoded once and
put into each member's one-slot buffer (:class:`~.outbox.Outbox`). Only the 2-byte
subscription number in the header differs between members; it is patched into a copy
for members whose number is not 0. A subscriber whose sender has not completed a send for
``slow_seconds`` while frames waited is closed with ``bye`` ``too_slow``.

The fan-out keeps its own copy of the character table, fed by the ``TableDelta`` of each
:class:`~.host.TickOutput`, and brings each connection's copy to the version of a frame
before the frame goes out (deltas from a bounded history, else the whole table). Its input
is only ``TickOutput``: it could run in another process, fed from a message bus.

Connections of the broadcast stream port (:mod:`.broadcast`) are
:class:`BroadcastConnection` objects in the same groups. They have no sender task and no
slots: each tick the group's frame is framed once as a WebSocket message (server frames
are unmasked and no extension is negotiated, so the bytes are the same for every
connection) and written to every member's transport at once, as ``websockets.broadcast``
does, minus its per-connection framing. A member holding more than ``write_limit`` unsent
bytes is skipped (a dropped frame, counted per connection; the client gets a
``frames_dropped`` warning when skipping starts, then at most once a second); skipped
without a break for ``slow_seconds``, it is closed with ``bye`` ``too_slow``. Control
messages (table deltas, answers) are never skipped.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from websockets.asyncio.server import broadcast
from websockets.frames import Frame as WsFrame
from websockets.frames import Opcode
from websockets.protocol import State as WsState

from posecast.engine.core.kinematics import fk_canonical
from posecast_protocol.client_messages import Box, CharacterSelection, Region, Subscribe
from posecast_protocol.errors import ErrorCode, ProtocolError
from posecast_protocol.frames import HEADER_SIZE, Encoding, encode_frame
from posecast_protocol.pca import PcaBasis
from posecast_protocol.schema import CharacterEntry, characters_delta, characters_full
from posecast_protocol.server_messages import encode_server_message, warning
from posecast_protocol.wire import Format

from .host import TableDelta, TickOutput
from .metrics import Metrics
from .outbox import Outbox

log = logging.getLogger("posecast.fanout")

#: Byte offset of the uint16 subscription number in the frame header (its last field).
SUBSCRIPTION_OFFSET = HEADER_SIZE - 2
#: ``Group.hold`` of a group that has had its first frame.
RELEASED = -(1 << 62)
#: Table deltas kept for connections that fall behind.
TABLE_HISTORY = 512


@dataclass(frozen=True)
class StreamSpec:
    """What the bytes of a frame depend on (besides the tick), hence a group's key."""

    selection: CharacterSelection
    encoding: Encoding
    k: int
    world_positions: bool
    rate_divisor: int
    channels: tuple[str, ...] = ("body",)

    @classmethod
    def of(cls, sub: Subscribe, basis: PcaBasis | None) -> StreamSpec:
        k = 0
        if sub.encoding is Encoding.PCA:
            if basis is None:
                raise ProtocolError(
                    ErrorCode.INVALID_FIELD,
                    "subscribe.encoding 'pca' is not available on this server",
                    sub.request_id,
                )
            k = basis.num_components if sub.k is None else sub.k
            if k > basis.num_components:
                raise ProtocolError(
                    ErrorCode.INVALID_FIELD,
                    f"subscribe.k must be at most {basis.num_components} (the server's PCA "
                    f"basis), got {k}",
                    sub.request_id,
                )
        return cls(sub.characters, sub.encoding, k, sub.world_positions, sub.rate_divisor,
                   sub.channels)  # fmt: skip


class TableMirror:
    """The fan-out's copy of the character table, with a bounded history of deltas."""

    def __init__(self, entries: Iterable[CharacterEntry] = (), version: int = 0) -> None:
        self.entries: dict[int, CharacterEntry] = {e.index: e for e in entries}
        self.by_id: dict[str, int] = {e.id: e.index for e in self.entries.values()}
        self.version = version
        self.history: deque[TableDelta] = deque(maxlen=TABLE_HISTORY)
        self._full: dict[Format, tuple[int, str | bytes]] = {}
        self._deltas: dict[tuple[int, Format], str | bytes] = {}

    def apply(self, delta: TableDelta) -> None:
        for i in delta.removed:
            e = self.entries.pop(i, None)
            if e is not None:
                self.by_id.pop(e.id, None)
        for e in delta.added:
            self.entries[e.index] = e
            self.by_id[e.id] = e.index
        self.version = delta.version
        self.history.append(delta)
        if len(self._deltas) > 2 * TABLE_HISTORY:
            self._deltas.clear()

    def full_message(self, fmt: Format = "json") -> str | bytes:
        cached = self._full.get(fmt)
        if cached is None or cached[0] != self.version:
            entries = sorted(self.entries.values(), key=lambda e: e.index)
            cached = (
                self.version,
                encode_server_message(characters_full(self.version, entries), fmt),
            )
            self._full[fmt] = cached
        return cached[1]

    def catch_up(
        self, have: int | None, want: int, fmt: Format = "json"
    ) -> list[str | bytes] | None:
        """Messages taking a peer from version ``have`` to ``want`` (``want`` <= current),
        or None when the history does not reach back (send the full table instead)."""
        if have == want:
            return []
        if have is None or not self.history:
            return None
        first = self.history[0].version
        steps = (want - have) % 2**32
        start = (have + 1 - first) % 2**32
        if steps > len(self.history) or start + steps > len(self.history):
            return None
        out = []
        for j in range(start, start + steps):
            d = self.history[j]
            msg = self._deltas.get((d.version, fmt))
            if msg is None:
                msg = encode_server_message(characters_delta(d.version, d.added, d.removed), fmt)
                self._deltas[(d.version, fmt)] = msg
            out.append(msg)
        return out


@dataclass(eq=False)
class Subscription:
    """One subscription of one connection."""

    conn: StreamConnection | BroadcastConnection
    number: int
    spec: StreamSpec
    request: Subscribe


@dataclass(eq=False)
class Peer:
    """What the fan-out keeps of every pose-stream connection, on either endpoint.

    Attributes:
        mirror: the fan-out's character table.
        fmt: the format of its control messages.
        subscriptions: its subscriptions by number.
        table_version: the table version the peer holds (None: none sent yet).
        pca_sent: the PCA basis was sent.
        closing: why it is being closed, once it is.
    """

    mirror: TableMirror
    fmt: Format = "json"
    subscriptions: dict[int, Subscription] = field(default_factory=dict)
    table_version: int | None = None
    pca_sent: bool = False
    closing: str | None = None


@dataclass(eq=False)
class StreamConnection(Peer):
    """A ``/v1/stream`` socket as the fan-out sees it (``outbox``: its send queue)."""

    outbox: Outbox = field(kw_only=True)

    def before_frame(self, version: int) -> list[str | bytes]:
        """Messages that bring the peer's table to ``version`` (run by the sender)."""
        have = self.table_version
        if have == version:
            return []
        if have is not None and 0 < (have - version) % 2**32 < 2**31:
            return []  # the peer already holds a newer table; the frame says which it used
        msgs = self.mirror.catch_up(have, version, self.fmt)
        if msgs is None:  # new peer, or the history does not reach back: the whole table
            msgs = [self.mirror.full_message(self.fmt)]
            self.table_version = self.mirror.version
        else:
            self.table_version = version
        return msgs

    def sync_table(self) -> None:
        """Queue the messages bringing the peer's table up to date (after a change)."""
        if self.table_version == self.mirror.version:
            return
        for m in self.before_frame(self.mirror.version):
            self.outbox.send(m)


@dataclass(eq=False)
class BroadcastConnection(Peer):
    """A connection of the broadcast stream port as the fan-out sees it.

    Attributes:
        ws: the ``websockets`` server connection.
        frames_sent, frames_dropped: frames written, frames skipped (write buffer full).
        skipping_since: server-clock time of the first skip of the current run of skips.
    """

    ws: Any = field(kw_only=True)
    frames_sent: int = 0
    frames_dropped: int = 0
    skipping_since: float | None = None
    warned_at: float = -math.inf
    dropped_warned: int = 0

    def write(self, msg: str | bytes) -> None:
        """Write a control message now (never skipped; a closed connection ignores it)."""
        broadcast((self.ws,), msg)

    def sync_table(self) -> None:
        """Bring the peer's table to the fan-out's version (deltas, else the full table)."""
        want = self.mirror.version
        if self.table_version == want:
            return
        msgs = self.mirror.catch_up(self.table_version, want, self.fmt)
        for m in msgs if msgs is not None else [self.mirror.full_message(self.fmt)]:
            self.write(m)
        self.table_version = want


@dataclass(eq=False)
class Group:
    spec: StreamSpec
    members: list[Subscription] = field(default_factory=list)
    #: Broadcast members by subscription number (each number gets its own frame bytes).
    receivers: dict[int, list[BroadcastConnection]] = field(default_factory=dict)
    ids_version: int = -1
    id_indices: NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, np.int64))
    #: A cluster gateway's wish number that must be in place before this group's first
    #: frame (None: not set; ``RELEASED`` once it had one; see :meth:`Fanout.publish`).
    hold: int | None = None


#: Called to close a connection: (connection, bye code, reason).
DropFn = Callable[[StreamConnection | BroadcastConnection, ErrorCode, str], None]


class Fanout:
    """All stream connections and their subscriptions; :meth:`publish` once per tick.

    Args:
        metrics: counters of frames encoded, sent and dropped.
        basis: the PCA basis of the ``pca`` encoding (None: not offered).
        slow_seconds: a connection whose sender made no progress this long is dropped.
        max_subscriptions: per connection.
        drop: called to close a connection (the WebSocket layer does the closing).
        entries, version: the character table to start from.
        clock: the server clock (seconds, as frame timestamps), for the send-delay metric
            and the broadcast connections' skip times.
        write_limit: unsent bytes above which a broadcast connection skips a frame.
    """

    def __init__(
        self,
        metrics: Metrics,
        basis: PcaBasis | None,
        slow_seconds: float,
        max_subscriptions: int,
        drop: DropFn,
        entries: Iterable[CharacterEntry] = (),
        version: int = 0,
        clock: Callable[[], float] | None = None,
        write_limit: int = 64 * 1024,
    ) -> None:
        self.metrics = metrics
        self.write_limit = write_limit
        self.broadcast_connections: set[BroadcastConnection] = set()
        self.clock = clock
        self.basis = basis
        self.slow_seconds = slow_seconds
        self.max_subscriptions = max_subscriptions
        self.drop = drop
        self.mirror = TableMirror(entries, version)
        self.connections: set[StreamConnection] = set()
        self.groups: dict[StreamSpec, Group] = {}
        self.publish_seconds = 0.0
        #: Called after a subscription began or ended (a cluster gateway's hook).
        self.on_change: Callable[[], None] | None = None

    # ------------------------------------------------------------------ connections
    def connect(self, outbox: Outbox, fmt: Format = "json") -> StreamConnection:
        """Register a connection writing through ``outbox`` (control messages in ``fmt``);
        its table starts unknown (the first frame, or
        :meth:`StreamConnection.sync_table`, sends the whole table)."""
        conn = StreamConnection(self.mirror, fmt, outbox=outbox)
        outbox.before_frame = conn.before_frame
        outbox.on_sent = self._on_sent
        self.connections.add(conn)
        self._count_connections()
        return conn

    def connect_broadcast(self, ws: Any, fmt: Format = "json") -> BroadcastConnection:
        """Register a connection of the broadcast port (``ws``: a ``websockets`` server
        connection); its table starts unknown (:meth:`BroadcastConnection.sync_table`)."""
        conn = BroadcastConnection(self.mirror, fmt, ws=ws)
        self.broadcast_connections.add(conn)
        self._count_connections()
        return conn

    def _count_connections(self) -> None:
        self.metrics.stream_connections.set(len(self.connections) + len(self.broadcast_connections))

    def _on_sent(self, nbytes: int, stamp: float) -> None:
        self.metrics.frames_sent.inc()
        self.metrics.frame_bytes_sent.inc(nbytes)
        if self.clock is not None:
            self.metrics.send_delay.observe(self.clock() - stamp)

    def disconnect(self, conn: StreamConnection | BroadcastConnection) -> None:
        for sub in list(conn.subscriptions.values()):
            self._leave(sub)
        conn.subscriptions.clear()
        if isinstance(conn, BroadcastConnection):
            self.broadcast_connections.discard(conn)
        else:
            self.connections.discard(conn)
        self._count_connections()
        self._count_subscribers()
        if self.on_change is not None:
            self.on_change()

    @property
    def num_subscribers(self) -> int:
        return sum(
            len(g.members) + sum(len(r) for r in g.receivers.values()) for g in self.groups.values()
        )

    def _count_subscribers(self) -> None:
        self.metrics.subscribers.set(self.num_subscribers)

    # ------------------------------------------------------------------ subscriptions
    def subscribe(
        self, conn: StreamConnection | BroadcastConnection, req: Subscribe
    ) -> Subscription:
        """Add a subscription; raises ``ProtocolError`` (limit, unknown ids, pca)."""
        if len(conn.subscriptions) >= self.max_subscriptions:
            raise ProtocolError(
                ErrorCode.TOO_MANY_SUBSCRIPTIONS,
                f"a connection may hold {self.max_subscriptions} subscriptions; unsubscribe "
                "one first",
                req.request_id,
            )
        spec = StreamSpec.of(req, self.basis)
        if isinstance(spec.selection, tuple):
            unknown = [c for c in spec.selection if c not in self.mirror.by_id]
            if unknown:
                shown = ", ".join(repr(c) for c in unknown[:5])
                more = f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""
                raise ProtocolError(
                    ErrorCode.UNKNOWN_CHARACTER,
                    f"subscribe.characters names unknown character(s) {shown}{more}",
                    req.request_id,
                )
        number = next(i for i in range(len(conn.subscriptions) + 1) if i not in conn.subscriptions)
        sub = Subscription(conn, number, spec, req)
        conn.subscriptions[number] = sub
        group = self.groups.get(spec)
        if group is None:
            group = self.groups[spec] = Group(spec)
        if isinstance(conn, BroadcastConnection):
            group.receivers.setdefault(number, []).append(conn)
        else:
            group.members.append(sub)
        self._count_subscribers()
        if self.on_change is not None:
            self.on_change()
        return sub

    def unsubscribe(
        self,
        conn: StreamConnection | BroadcastConnection,
        number: int | None,
        request_id: str | int | None = None,
    ) -> list[int]:
        """End one subscription (or all when ``number`` is None); returns their numbers."""
        if number is None:
            numbers = sorted(conn.subscriptions)
        elif number in conn.subscriptions:
            numbers = [number]
        else:
            raise ProtocolError(
                ErrorCode.UNKNOWN_SUBSCRIPTION,
                f"unsubscribe.subscription {number} is not one of this connection's "
                f"({', '.join(map(str, sorted(conn.subscriptions))) or 'none'})",
                request_id,
            )
        for n in numbers:
            self._leave(conn.subscriptions.pop(n))
        self._count_subscribers()
        if self.on_change is not None:
            self.on_change()
        return numbers

    def _leave(self, sub: Subscription) -> None:
        conn = sub.conn
        group = self.groups.get(sub.spec)
        if isinstance(conn, BroadcastConnection):
            if group is not None:
                r = group.receivers.get(sub.number, [])
                r[:] = [c for c in r if c is not conn]
                if not r:
                    group.receivers.pop(sub.number, None)
        else:
            conn.outbox.drop_slot(sub.number)
            if group is not None:
                group.members = [m for m in group.members if m is not sub]
        if group is not None and not group.members and not group.receivers:
            del self.groups[sub.spec]

    # ------------------------------------------------------------------ per tick
    def publish(self, out: TickOutput, covered: int | None = None) -> None:
        """Encode this tick's frame for every due group and hand it to the members;
        ``covered``: a cluster gateway's wish number that every shard of this tick had
        applied (a group held for a later one skips this tick)."""
        t0 = time.perf_counter()
        if out.table_delta is not None:
            self.mirror.apply(out.table_delta)
            for conn in self.connections:
                if not conn.subscriptions:  # subscribers catch up before their next frame
                    conn.sync_table()
            self._sync_broadcast()
        rows_of: NDArray[np.int64] | None = None
        world: NDArray[np.float32] | None = None
        for group in list(self.groups.values()):
            spec = group.spec
            if out.tick % spec.rate_divisor:
                continue
            if covered is not None and group.hold is not None:
                if group.hold > covered:
                    continue
                group.hold = RELEASED  # (never held again: a shard that forgot this
                # gateway's wish meanwhile sends what the others want, as a late one would)
            sel = spec.selection
            rows: NDArray[np.int64] | slice
            if sel == "all":
                rows = slice(None)
            elif isinstance(sel, tuple):
                if rows_of is None:
                    rows_of = _rows_of(out.indices)
                rows = self._id_rows(group, rows_of)
            else:
                rows = _area_rows(sel, out.root_pos)
            words = out.rotations_q16 if spec.encoding is Encoding.Q16 else None
            wp = None
            face = "face" in spec.channels and out.face_weights is not None
            if spec.world_positions and "body" in spec.channels:
                if world is None:
                    world = fk_canonical(out.root_pos, out.rotations)[1].astype(np.float32)
                wp = world[rows]
            frame = encode_frame(
                out.tick,
                out.timestamp,
                out.table_version,
                out.indices[rows],
                out.root_pos[rows],
                out.rotations[rows],
                spec.encoding,
                rotations_q16=words[rows] if words is not None else None,
                pca=self.basis if spec.encoding is Encoding.PCA else None,
                k=spec.k or None,
                world_positions=wp,
                face_weights=out.face_weights[rows] if face else None,  # type: ignore[index]
                eyes=out.eyes[rows] if face and out.eyes is not None else None,
                body="body" in spec.channels or not face,
                valid=out.valid[rows] if out.valid is not None else None,
            )
            self.metrics.frames_encoded.inc()
            patched: dict[int, bytes] = {0: frame}
            for sub in group.members:
                data = patched.get(sub.number)
                if data is None:
                    buf = bytearray(frame)
                    struct.pack_into("<H", buf, SUBSCRIPTION_OFFSET, sub.number)
                    data = patched[sub.number] = bytes(buf)
                assert isinstance(sub.conn, StreamConnection)
                if not sub.conn.outbox.put_frame(
                    sub.number, data, out.table_version, out.timestamp
                ):
                    self.metrics.frames_dropped.inc()
            for number, conns in list(group.receivers.items()):
                data = patched.get(number)
                if data is None:
                    buf = bytearray(frame)
                    struct.pack_into("<H", buf, SUBSCRIPTION_OFFSET, number)
                    data = patched[number] = bytes(buf)
                self._broadcast_frame(conns, data, out.timestamp)
        self._check_slow()
        self.publish_seconds = time.perf_counter() - t0

    def _sync_broadcast(self) -> None:
        """Send the table change to every broadcast connection (one write of the same
        message per connection holding the same version), before any frame of it."""
        want = self.mirror.version
        by_have: dict[tuple[int | None, Format], list[BroadcastConnection]] = {}
        for c in self.broadcast_connections:
            if c.table_version != want:
                by_have.setdefault((c.table_version, c.fmt), []).append(c)
        for (have, fmt), conns in by_have.items():
            msgs = self.mirror.catch_up(have, want, fmt)
            for m in msgs if msgs is not None else [self.mirror.full_message(fmt)]:
                broadcast([c.ws for c in conns], m)
            for c in conns:
                c.table_version = want

    def _broadcast_frame(self, conns: list[BroadcastConnection], data: bytes, stamp: float) -> None:
        """Write one frame to every connection that can take it (see the module doc)."""
        wire = WsFrame(Opcode.BINARY, data).serialize(mask=False, extensions=[])
        limit = self.write_limit
        now = self.clock() if self.clock is not None else time.time()
        sent = dropped = 0
        slow: list[BroadcastConnection] = []
        is_open = WsState.OPEN
        for c in conns:
            ws = c.ws
            if ws.protocol.state is not is_open:
                continue  # closing: its session ends it
            transport = ws.transport
            if transport.get_write_buffer_size() > limit:
                dropped += 1
                c.frames_dropped += 1
                if c.skipping_since is None:
                    c.skipping_since = now
                elif now - c.skipping_since > self.slow_seconds:
                    slow.append(c)
                    continue
                if now - c.warned_at >= 1.0:
                    self._warn_dropped(c, now)
                continue
            transport.write(wire)
            c.frames_sent += 1
            c.skipping_since = None
            sent += 1
        if sent:
            self.metrics.frames_sent.inc(sent)
            self.metrics.frame_bytes_sent.inc(sent * len(data))
            self.metrics.send_delay.observe(now - stamp)
        if dropped:
            self.metrics.frames_dropped.inc(dropped)
        for c in slow:
            if c.closing is None:
                c.closing = "too_slow"
                self.metrics.subscribers_dropped.inc(1.0, "too_slow")
                self.drop(
                    c,
                    ErrorCode.TOO_SLOW,
                    f"frames were skipped for {self.slow_seconds:g} s without a break: the "
                    "subscriber is not reading (or its network is too slow for its "
                    "subscriptions)",
                )
                self.disconnect(c)

    def _warn_dropped(self, c: BroadcastConnection, now: float) -> None:
        n = c.frames_dropped - c.dropped_warned
        c.warned_at = now
        c.dropped_warned = c.frames_dropped
        msg = warning(
            ErrorCode.FRAMES_DROPPED,
            f"{n} frame(s) not sent since the last warning ({c.frames_dropped} in all): more "
            f"than {self.write_limit} bytes wait to be sent to this client; it is closed "
            f"after {self.slow_seconds:g} s of skipped frames",
        )
        c.write(encode_server_message(msg, c.fmt))

    def _id_rows(self, group: Group, rows_of: NDArray[np.int64]) -> NDArray[np.int64]:
        sel = group.spec.selection
        assert isinstance(sel, tuple)
        if group.ids_version != self.mirror.version:
            idx = [self.mirror.by_id[c] for c in sel if c in self.mirror.by_id]
            group.id_indices = np.array(sorted(set(idx)), dtype=np.int64)
            group.ids_version = self.mirror.version
        ix = group.id_indices
        ix = ix[ix < rows_of.size]
        r = rows_of[ix]
        return r[r >= 0]

    def _check_slow(self) -> None:
        for conn in list(self.connections):
            if conn.closing is None and conn.outbox.stalled(self.slow_seconds):
                conn.closing = "too_slow"
                self.metrics.subscribers_dropped.inc(1.0, "too_slow")
                self.drop(
                    conn,
                    ErrorCode.TOO_SLOW,
                    f"no frame could be sent for {self.slow_seconds:g} s: the subscriber is "
                    "not reading (or its network is too slow for its subscriptions)",
                )
                self.disconnect(conn)

    def stats(self) -> dict[str, Any]:
        return {
            "connections": len(self.connections) + len(self.broadcast_connections),
            "subscribers": self.num_subscribers,
            "groups": len(self.groups),
        }


def _rows_of(indices: NDArray[np.int64]) -> NDArray[np.int64]:
    """``rows[i]`` = the row of table index i in this tick's arrays, -1 if absent."""
    size = int(indices.max()) + 1 if indices.size else 0
    rows = np.full(size, -1, dtype=np.int64)
    rows[indices] = np.arange(indices.size)
    return rows


def _area_rows(sel: Region | Box, root: NDArray[np.float32]) -> NDArray[np.int64]:
    x = root[:, 0].astype(np.float64)
    z = root[:, 2].astype(np.float64)
    if isinstance(sel, Region):
        mask = (x - sel.x) ** 2 + (z - sel.z) ** 2 <= sel.radius**2
    else:
        mask = (x >= sel.min_x) & (x <= sel.max_x) & (z >= sel.min_z) & (z <= sel.max_z)
    return np.flatnonzero(mask)

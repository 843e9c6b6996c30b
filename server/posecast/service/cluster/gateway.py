"""A gateway: ``posecast serve --nats URL --role gateway``.

The single process's app (REST API, both sockets, the broadcast port, the viewer) whose
engine is the cluster: its :class:`~posecast.service.state.ServiceState` never steps its
own simulation. Instead:

* **Routing.** The character routes and the control socket's BML and emotion messages go
  to the shard that owns the character (the directory, watched into memory) by
  request-reply; the shard's answer (status, body, errors included) is returned as it
  is, except ``index``, which becomes this gateway's table index. A create places the
  character first: ``create`` of its directory key (fails if the key exists, so two
  gateways never place one id twice) on the alive shard with the fewest characters; a
  create the shard refuses removes the entry again. Ids left out are ``c<n>`` from a
  counter in ``P-cluster`` (compare-and-swap). ``GET /v1/characters`` is answered from
  the directory.
* **Merging.** Every shard's tick parts for this gateway (``P.tick.*.i.<token>``, the
  subject of its wish's token, shared with the gateways that want the same;
  ``P.tick.*.<gateway>`` from a shard of a version without tokens) are collected per
  cluster tick;
  a tick is merged when every alive shard's parts are in, or half a tick after its first
  part arrived (the shards missing are counted late). A part of a tick already merged is
  kept aside (counted late): a late shard's newest tick that came whole stands in for it
  in the next tick it misses, if at most ``STAND_IN_TICKS`` older (a shard that is always
  a little more than half a tick behind, being slower or further away, shows its
  characters a tick behind instead of never); else its characters are absent from that
  frame. Ticks merge in order. The merged tick goes to the unchanged fan-out as one
  ``TickOutput``: one frame-number sequence (the cluster tick), one character table
  (this gateway's indices, mapped from each shard's), so subscriptions, selections by
  id, region or box, both sockets and the broadcast port work across shards as on one
  process.
* **Interest.** The gateway tells the shards which characters its subscriptions select
  (``P.want``, :func:`.bus.interest_of`) when that changes and every
  ``HEARTBEAT_SECONDS``; the shards publish to each gateway only the rows it wants. A new
  subscription's frames wait until every shard of a tick has applied the interest that
  holds it (its echo of this gateway's sequence number in part 0), usually one tick.
* **Fencing.** A shard's rows count only while the directory names it as the owner of
  the character; when a character moves (failover), the old shard's rows are dropped from
  then on even if it still publishes. A shard whose table version jumps (a part lost, a
  restart) is asked for its whole table and its rows are dropped until it answers.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
import uuid
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import msgpack
import numpy as np
from fastapi import Request, Response
from numpy.typing import NDArray

from posecast.engine.core.skeleton import CANONICAL
from posecast_protocol.client_messages import Bml, Emotion
from posecast_protocol.errors import ErrorCode
from posecast_protocol.frames import Encoding
from posecast_protocol.quaternions import pack_wxyz, unpack_smallest_three, wxyz_from_xyzw

from ..control import Listener
from ..errors import ApiError
from ..host import TickOutput, _Table, entries_after
from ..metrics import Counter, Histogram, Metrics, _fmt, _labels, _Metric
from ..settings import Settings
from ..ticker import Ticker
from .bus import (
    DEAD_AFTER,
    HEARTBEAT_SECONDS,
    BusOptions,
    Part,
    decode_part,
    dumps,
    id_of,
    interest_of,
    interest_token,
    join,
    key_of,
    loads,
    watch_kv,
)

if TYPE_CHECKING:
    from ..sockets import SessionBase
    from ..state import ServiceState

log = logging.getLogger("posecast.cluster.gateway")

#: Seconds over which a character moved between shards cross-fades from its old copy.
CROSS_FADE_SECONDS = 0.3
#: A shard's last tick that came whole but late stands in for it in a merged tick at most
#: this many ticks younger (its characters that much behind, rather than absent).
STAND_IN_TICKS = 2
#: Seconds a forwarded request waits for the shard (beyond a long poll's own wait).
REQUEST_TIMEOUT = 15.0
#: Bucket bounds of the merge's stages, seconds (1 ms .. 1 s; finest around one tick).
STAGE_BUCKETS = (0.001, 0.002, 0.005, 0.01, 0.015, 0.02, 0.025, 0.033, 0.04, 0.05, 0.065,
                 0.08, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0)  # fmt: skip
#: Headers of a shard's answer passed on (the rest are the gateway's own).
PASSED_HEADERS = ("content-type", "location", "retry-after", "www-authenticate")


def _store_error(e: Exception) -> ApiError:
    return ApiError(
        503, ErrorCode.ENGINE_UNAVAILABLE, f"the cluster's store did not answer: {type(e).__name__}"
    )


def _beat_age(beat: Any) -> float:
    """Seconds since a heartbeat was written (its ``t``, Unix time: the machines' clocks are
    synchronized for the cluster clock anyway); 0 when it does not say."""
    try:
        t = float(beat["t"])
    except (KeyError, TypeError, ValueError):
        return 0.0
    return max(0.0, time.time() - t) if math.isfinite(t) else 0.0


#: ``covered`` of a tick with no shard that selects rows (nothing is missing from it).
_ALL_APPLIED = 2**62


class ShardGauge(_Metric):
    """A gauge per shard, read from a function at render time."""

    kind = "gauge"

    def __init__(self, name: str, help: str, fn: Any) -> None:
        super().__init__(name, help, ("shard",))
        self.fn = fn

    def samples(self) -> list[str]:
        return [
            f"{self.name}{_labels(self.label_names, (k,))} {_fmt(v)}"
            for k, v in sorted(self.fn().items())
        ]


@dataclass
class ShardView:
    """What the gateway knows of one shard's table and ticks."""

    id: str
    gen: str | None = None
    version: int | None = None
    resyncing: bool = False
    #: This gateway's index of each of the shard's table indices (-1: none, or fenced).
    g_of_local: NDArray[np.int64] = field(default_factory=lambda: np.full(64, -1, np.int64))
    ids: dict[int, tuple[str, str]] = field(default_factory=dict)  # local -> (id, name)
    local_of: dict[str, int] = field(default_factory=dict)  # id -> local
    last_tick: int | None = None
    seen: float = -math.inf  # monotonic time of its last heartbeat
    info: dict[str, Any] = field(default_factory=dict)

    def set_global(self, local: int, g: int) -> None:
        if local >= self.g_of_local.size:
            grown = np.full(max(local + 1, 2 * self.g_of_local.size), -1, np.int64)
            grown[: self.g_of_local.size] = self.g_of_local
            self.g_of_local = grown
        self.g_of_local[local] = g


class GatewayTicker(Ticker):
    """The gateway's "ticker": merges the shards' ticks as they arrive (see the module
    docstring) and hands each merged tick to the fan-out."""

    def __init__(self, gw: Gateway, metrics: Metrics) -> None:
        super().__init__(gw.clock.rate, self._unused, metrics)
        self.gw = gw

    async def _unused(self, stamp: float) -> None:  # pragma: no cover - never called
        raise AssertionError

    async def run(self) -> None:
        await self.gw.merge_loop(self._stop)


class Gateway:
    """The cluster side of one gateway process (see the module docstring)."""

    def __init__(self, settings: Settings, opts: BusOptions, gateway_id: str | None = None) -> None:
        self.settings = settings
        self.opts = opts
        self.id = gateway_id or uuid.uuid4().hex[:8]
        self.shards: dict[str, ShardView] = {}
        #: The directory as last watched: character id -> (revision, value).
        self.directory: dict[str, tuple[int, dict[str, Any]]] = {}
        self.table = _Table()
        #: Which shard's copy of a character is in this gateway's table: id -> shard.
        self.owner_in_table: dict[str, str] = {}
        self.pending: dict[int, dict[str, list[Part | None]]] = {}
        self.first_seen: dict[int, float] = {}
        #: Per pending tick: the Unix time its last part so far arrived.
        self.last_seen: dict[int, float] = {}
        self.last_merged: int | None = None
        #: Per shard: the parts of its newest tick that came after that tick was merged
        #: (``tick``, parts): whole, it stands in for the shard in a later tick it misses.
        self.late: dict[str, tuple[int, list[Part | None]]] = {}
        #: Per (shard, tick): the subject this gateway takes that tick's parts from (the
        #: one whose part 0 echoes this gateway; while its interest changes it listens on
        #: two, and the old one may carry the tick for other gateways too).
        self._source: dict[tuple[str, int], str] = {}
        #: Token -> the subscription (a task giving it) of ``P.tick.*.i.<token>``: the
        #: current wish's, and the one before it until every shard has echoed the new
        #: wish; the current token and the wish sequence number it came with.
        self._tick_subs: dict[str, asyncio.Future[Any]] = {}
        self._token: str | None = None
        self._token_seq = 0
        self._wake = asyncio.Event()
        self._tasks: set[asyncio.Task[Any]] = set()
        self.st: ServiceState | None = None
        self.sessions: dict[str, SessionBase] = {}
        self._placing: dict[str, int] = {}
        #: What this gateway last told the shards it wants (``P.want``: face, float
        #: rotations, interest), or None; the sequence number of that wish (it grows
        #: with every change, from the start time in ms so that a restart does not
        #: reuse one).
        self.told: tuple[bool, bool, Any] | None = None
        self.wish_seq = int(time.time() * 1000)
        self._wants: tuple[tuple[Any, ...] | None, tuple[bool, bool, Any]] = (
            None,
            (False, False, "all"),
        )
        #: Characters whose frames cross-fade from the shard they left (rebalancing):
        #: id -> [that shard, its table index there, frames faded so far].
        self.fading: dict[str, list[Any]] = {}
        #: The scene's named points (bucket ``P-points``, watched): name -> (x, y, z).
        self.points: dict[str, tuple[float, float, float]] = {}
        self._metrics()

    def _metrics(self) -> None:
        self.m_parts = Counter(
            "posecast_cluster_parts_total", "Tick parts received, by shard.", ("shard",)
        )
        self.m_rows = Counter(
            "posecast_cluster_rows_total",
            "Character rows received in tick parts, by shard (the shards send only the rows "
            "some gateway's subscribers select).",
            ("shard",),
        )
        self.m_part_bytes = Counter(
            "posecast_cluster_part_bytes_total",
            "Bytes of tick parts received (message payloads), by shard.",
            ("shard",),
        )
        self.m_foreign = Counter(
            "posecast_cluster_foreign_parts_total",
            "Tick parts received for other gateways (on the subject of this gateway's "
            "previous interest, left once every shard has applied the new one), by shard.",
            ("shard",),
        )
        self.m_late_parts = Counter(
            "posecast_cluster_late_parts_total",
            "Tick parts that came after their tick was merged (dropped), by shard.",
            ("shard",),
        )
        self.m_late = Counter(
            "posecast_cluster_late_shards_total",
            "Ticks merged without this shard's own parts (it was more than half a tick "
            "late), by shard.",
            ("shard",),
        )
        self.m_stand_in = Counter(
            "posecast_cluster_stand_in_ticks_total",
            "Of those, ticks in which the shard's last late tick stood in for it (its "
            "characters one or two ticks behind rather than absent), by shard.",
            ("shard",),
        )
        self.m_fenced = Counter(
            "posecast_cluster_fenced_rows_total",
            "Rows dropped because their shard does not own the character (failover) or its "
            "table is being resynchronized, by shard.",
            ("shard",),
        )
        self.m_forwarded = Counter(
            "posecast_cluster_requests_total",
            "Requests forwarded to shards, by shard and outcome.",
            ("shard", "outcome"),
        )
        self.m_merge = Histogram(
            "posecast_cluster_merge_delay_seconds",
            "From a tick's scheduled time to its merge on this gateway.",
            STAGE_BUCKETS,
        )
        self.m_ready = Histogram(
            "posecast_cluster_shard_ready_seconds",
            "From a tick's scheduled time to the publication of its slowest merged shard's "
            "parts (that shard's start lateness, engine step and hand-over).",
            STAGE_BUCKETS,
        )
        self.m_bus = Histogram(
            "posecast_cluster_bus_delay_seconds",
            "From the publication of a tick's slowest merged shard's parts to the tick's "
            "merge on this gateway: what the bus and the merge add.",
            STAGE_BUCKETS,
        )
        self.m_arrival = Histogram(
            "posecast_cluster_part_arrival_seconds",
            "From a tick's scheduled time to the arrival on this gateway of its last part.",
            STAGE_BUCKETS,
        )
        self.m_chars = ShardGauge(
            "posecast_cluster_shard_characters",
            "Characters per shard (as the directory places them).",
            lambda: {s.id: float(self.counts().get(s.id, 0)) for s in self.shards.values()},
        )
        self.m_step = ShardGauge(
            "posecast_cluster_shard_step_seconds",
            "The shard's median engine step over its last 90 ticks (its heartbeat).",
            lambda: {
                s.id: float(s.info["step_p50"])
                for s in self.shards.values()
                if s.info.get("step_p50") is not None
            },
        )
        self.m_skipped = ShardGauge(
            "posecast_cluster_shard_skipped_ticks",
            "Ticks the shard skipped since it started, being late (its heartbeat).",
            lambda: {s.id: float(s.info.get("skipped", 0)) for s in self.shards.values()},
        )
        self.m_claimed = ShardGauge(
            "posecast_cluster_shard_claimed_characters",
            "Characters the shard took over from stopped shards since it started.",
            lambda: {s.id: float(s.info.get("claimed", 0)) for s in self.shards.values()},
        )
        self.m_claimed_saved = ShardGauge(
            "posecast_cluster_shard_claimed_from_snapshot",
            "Of the characters the shard took over, those resumed from the stopped shard's "
            "engine snapshot (the rest started afresh from their spec).",
            lambda: {s.id: float(s.info.get("claimed_saved", 0)) for s in self.shards.values()},
        )
        self.m_interrupted = ShardGauge(
            "posecast_cluster_shard_interrupted_blocks",
            "BML blocks that ran on a stopped shard, ended by this shard as interrupted when "
            "it took their characters over (their senders told).",
            lambda: {
                s.id: float(s.info.get("interrupted_blocks", 0)) for s in self.shards.values()
            },
        )
        self.m_alive = ShardGauge(
            "posecast_cluster_shard_alive",
            "1 if the shard's heartbeat is recent.",
            lambda: {s.id: float(self._alive(s)) for s in self.shards.values()},
        )

    # ------------------------------------------------------------------ start, stop
    async def connect(self) -> None:
        """Reach NATS, open the buckets, read the clock."""
        self._restart_shards = asyncio.Event()
        self._restart_dir = asyncio.Event()
        self._lost_at = time.monotonic()
        self.nc, b, self.clock = await join(
            self.opts,
            f"posecast-gateway-{self.id}",
            self.settings.tick_rate,
            self._reconnected,
            self._disconnected,
        )
        self.kv_dir, self.kv_shards, self.kv_cluster = b["directory"], b["shards"], b["cluster"]
        self.kv_points = b["points"]

    async def configure(self, st: ServiceState) -> None:
        """``create_app``'s hook: this gateway becomes the state's engine."""
        await self.connect()
        if abs(self.clock.rate - st.settings.tick_rate) > 1e-9:
            raise ValueError(
                f"the cluster ticks at {self.clock.rate:g} Hz: start the gateway "
                f"with --tick-rate {self.clock.rate:g}"
            )
        self.st = st
        st.cluster = self
        st.ticker = GatewayTicker(self, st.metrics)
        st.fanout.on_change = self._groups_changed
        m = st.metrics
        m.all.extend(
            [
                self.m_parts,
                self.m_part_bytes,
                self.m_rows,
                self.m_late_parts,
                self.m_late,
                self.m_stand_in,
                self.m_fenced,
                self.m_forwarded,
                self.m_merge,
                self.m_ready,
                self.m_arrival,
                self.m_bus,
                self.m_chars,
                self.m_alive,
                self.m_step,
                self.m_skipped,
                self.m_claimed,
                self.m_claimed_saved,
                self.m_interrupted,
            ]
        )
        m.characters.fn = lambda: float(len(self.directory))
        await self._start_watches()
        if self.settings.demo:
            self._spawn(self._demo(self.settings.demo))

    def _spawn(self, coro: Any) -> None:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._done)

    def _done(self, task: asyncio.Task[Any]) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.error("gateway %s: task failed", self.id, exc_info=task.exception())

    async def _start_watches(self) -> None:
        # (every shard's ticks for this gateway, from shards of a version without tokens)
        await self._subscribe_ticks(self.opts.subject("tick", "*", self.id))
        await self.nc.subscribe(self.opts.subject("gw", self.id, "s", "*"), cb=self._on_reply)
        self._spawn(self._watch_shards())
        self._spawn(self._watch_directory())
        self._restart_points = asyncio.Event()
        self._spawn(
            watch_kv(
                self.kv_points, self._points_snapshot, self._point_update, self._restart_points
            )
        )
        self._spawn(self._tell_wants())

    # ------------------------------------------------------------------ wishes
    def wants(self) -> tuple[bool, bool, Any]:
        """(face, float, interest): whether one of this gateway's subscriptions takes
        the face channel, whether one needs float rotations (f32 or pca frames, world
        positions) that the gateway otherwise decodes from the bus's q16 words, and the
        characters they select (:func:`.bus.interest_of`)."""
        specs = tuple(self.st.fanout.groups) if self.st is not None else ()
        if specs == self._wants[0]:  # (asked every tick: the same groups, the same wishes)
            return self._wants[1]
        face = f32 = False
        for spec in specs:
            face = face or "face" in spec.channels
            f32 = f32 or spec.encoding is not Encoding.Q16 or spec.world_positions
        wants = (face, f32, interest_of(spec.selection for spec in specs))
        self._wants = (specs, wants)
        return wants

    def _tell(self, wants: tuple[bool, bool, Any]) -> None:
        """Publish the wish ``wants`` on ``P.want`` (a new sequence number if it changed),
        after subscribing to its token's tick subject (on the server before any shard reads
        the wish)."""
        if wants != self.told:
            self.wish_seq += 1
            self.told = wants
        token = interest_token(*wants)
        if token != self._token:
            self._token, self._token_seq = token, self.wish_seq
        sub = self._tick_subs.get(token)
        if sub is None:
            sub = self._tick_subs[token] = asyncio.ensure_future(
                self._subscribe_ticks(self.opts.subject("tick", "*", "i", token))
            )
        msg = dumps({"gw": self.id, "face": wants[0], "f32": wants[1], "sel": wants[2],
                     "n": self.wish_seq, "to": token})  # fmt: skip
        self._spawn(self._say(token, sub, msg))

    async def _subscribe_ticks(self, subject: str) -> Any:
        """A subscription of tick parts on ``subject`` (a queue deep enough for a few
        seconds of every shard's parts while the loop is busy)."""
        return await self.nc.subscribe(
            subject, cb=self._on_part, pending_msgs_limit=100_000, pending_bytes_limit=1 << 30
        )

    async def _say(self, token: str, sub: asyncio.Future[Any], msg: bytes) -> None:
        try:
            await asyncio.shield(sub)
        except Exception as e:
            if self._tick_subs.get(token) is sub:
                del self._tick_subs[token]  # (the next wish subscribes again)
            log.warning("gateway %s: cannot subscribe to its ticks: %s", self.id, e)
            return
        await self.nc.publish(self.opts.subject("want"), msg)

    def _leave_old_subjects(self) -> None:
        """Unsubscribe from the tick subjects of the wishes before the current one (every
        shard of the tick just merged has echoed the current one)."""

        def leave(task: asyncio.Future[Any]) -> None:
            if not task.cancelled() and task.exception() is None:
                self._spawn(task.result().unsubscribe())

        for token in [t for t in self._tick_subs if t != self._token]:
            self._tick_subs.pop(token).add_done_callback(leave)

    def _groups_changed(self) -> None:
        """A subscription began or ended: tell the shards at once if the wishes changed,
        and hold the frames of a new group until the shards have applied them."""
        if self.st is None:
            return
        wants = self.wants()
        if wants != self.told:
            try:
                asyncio.get_running_loop()
            except RuntimeError:  # (the loop is gone: the gateway is stopping)
                return
            self._tell(wants)
        for group in self.st.fanout.groups.values():
            if group.hold is None:
                group.hold = self.wish_seq

    async def _tell_wants(self) -> None:
        """Say what this gateway wants every ``HEARTBEAT_SECONDS`` (``_merge`` also says
        it at once when it changes)."""
        while True:
            self._tell(self.wants())
            await asyncio.sleep(HEARTBEAT_SECONDS)

    async def close(self) -> None:
        for t in list(self._tasks):
            t.cancel()
        try:
            await self.nc.drain()
        except Exception:
            pass

    # ------------------------------------------------------------------ watches
    async def _watch_shards(self) -> None:
        await watch_kv(
            self.kv_shards, self._shards_snapshot, self._shard_update, self._restart_shards
        )

    def _shards_snapshot(self, snap: dict[str, Any]) -> None:
        now = time.monotonic()
        for sv in self.shards.values():
            if sv.id not in snap:
                sv.seen = -math.inf
        for k, (v, _rev) in snap.items():
            sv = self._shard(k)
            if sv.seen == -math.inf:  # (taken as seen when it beat: a dead shard's last
                sv.seen = now - _beat_age(v)  # entry, read back after NATS restarted, is old)
            sv.info = v

    def _shard_update(self, key: str, value: Any, rev: int) -> None:
        sv = self._shard(key)
        if value is None:
            sv.seen = -math.inf
        else:
            sv.seen = time.monotonic()
            sv.info = value

    async def _disconnected(self) -> None:
        self._lost_at = time.monotonic()

    async def _reconnected(self) -> None:
        """Back on NATS after a break: watch again; the shards' silence was ours."""
        now = time.monotonic()
        for sv in self.shards.values():
            if sv.seen > self._lost_at - DEAD_AFTER:  # alive when the connection broke
                sv.seen = now
        self._restart_shards.set()
        self._restart_dir.set()
        self._restart_points.set()
        log.warning("gateway %s: reconnected to NATS", self.id)

    def _shard(self, sid: str) -> ShardView:
        sv = self.shards.get(sid)
        if sv is None:
            sv = self.shards[sid] = ShardView(sid)
        return sv

    def _alive(self, sv: ShardView) -> bool:
        return time.monotonic() - sv.seen < DEAD_AFTER

    def alive(self) -> list[str]:
        return sorted(s.id for s in self.shards.values() if self._alive(s))

    async def _watch_directory(self) -> None:
        await watch_kv(self.kv_dir, self._dir_snapshot, self._dir_update, self._restart_dir)

    def _dir_snapshot(self, snap: dict[str, Any]) -> None:
        new = {id_of(k): (rev, v) for k, (v, rev) in snap.items()}
        for cid in set(self.directory) - set(new):
            self._dir_update(key_of(cid), None, 0)
        for cid, (rev, v) in new.items():
            self._dir_update(key_of(cid), v, rev)

    def _dir_update(self, key: str, value: Any, rev: int) -> None:
        cid = id_of(key)
        if value is None:
            self.directory.pop(cid, None)
            return
        self.directory[cid] = (rev, value)
        self._placed(cid, str(value.get("shard")))

    def counts(self) -> dict[str, int]:
        """Characters per shard, as the directory places them."""
        out: dict[str, int] = {}
        for _rev, v in self.directory.values():
            s = str(v.get("shard"))
            out[s] = out.get(s, 0) + 1
        return out

    # ------------------------------------------------------------------ scene points
    def _points_snapshot(self, snap: dict[str, Any]) -> None:
        self.points = {}
        for k, (v, _rev) in snap.items():
            self._point_update(k, v, 0)

    def _point_update(self, key: str, value: Any, rev: int) -> None:
        name = id_of(key)
        if value is None:
            self.points.pop(name, None)
        else:
            p = value["position"]
            self.points[name] = (float(p[0]), float(p[1]), float(p[2]))

    async def put_point(self, name: str, pos: tuple[float, float, float]) -> None:
        """Name or move a scene point: in ``P-points`` (for shards that start later), then
        on every alive shard (request-reply), so that a block sent after the answer may
        target it."""
        try:
            await self.kv_points.put(key_of(name), dumps({"position": list(pos)}))
        except Exception as e:
            raise _store_error(e) from None
        self.points[name] = pos
        await self._tell_point({"name": name, "position": list(pos)})

    async def delete_point(self, name: str) -> None:
        try:
            await self.kv_points.delete(key_of(name))
        except Exception as e:
            raise _store_error(e) from None
        self.points.pop(name, None)
        await self._tell_point({"name": name, "position": None})

    async def _tell_point(self, msg: dict[str, Any]) -> None:
        data = dumps(msg)

        async def one(sid: str) -> None:
            try:
                await self.nc.request(self.opts.subject("shard", sid, "point"), data, timeout=5.0)
            except Exception as e:  # (it reads the bucket when it is back)
                log.warning("gateway %s: scene point to shard %s: %s", self.id, sid, e)

        await asyncio.gather(*(one(s) for s in self.alive()))

    def require(self, cid: str) -> None:
        """404 ``unknown_character`` unless the directory has ``cid`` (created)."""
        d = self.directory.get(cid)
        if d is None or d[1].get("spec") is None:
            raise ApiError(404, ErrorCode.UNKNOWN_CHARACTER, f"no character {cid!r}")

    def num_characters(self) -> int:
        return sum(1 for _rev, v in self.directory.values() if v.get("spec") is not None)

    def owner(self, cid: str) -> str | None:
        d = self.directory.get(cid)
        return None if d is None else str(d[1].get("shard"))

    # ------------------------------------------------------------------ the table
    def _placed(self, cid: str, shard: str) -> None:
        """The directory says ``shard`` owns ``cid``: fence another shard's copy, and let
        the owner's copy in if this gateway has seen it."""
        held = self.owner_in_table.get(cid)
        if held is not None and held != shard:
            # fence the old shard's copy; the character keeps its index (no table change
            # for the clients) and has no row until the new owner's copy is seen
            sv = self.shards[held]
            local = sv.local_of.get(cid)
            if local is not None:
                sv.set_global(local, -1)
        sv2 = self.shards.get(shard)
        if held != shard and sv2 is not None and cid in sv2.local_of and not sv2.resyncing:
            self._admit(sv2, sv2.local_of[cid], cid, sv2.ids[sv2.local_of[cid]][1])

    def _admit(self, sv: ShardView, local: int, cid: str, name: str) -> None:
        owner = self.owner(cid)
        if owner is not None and owner != sv.id:
            sv.set_global(local, -1)  # fenced: the directory names another shard
            return
        held = self.owner_in_table.get(cid)
        g = self.table.index_of.get(cid)
        if held is not None and held != sv.id:
            # moved here (rebalancing, failover), or the directory is not seen yet (the
            # newest copy wins): the old copy is fenced, the index stays, and while the
            # old shard still sends its copy the frames cross-fade from it (_cross_fade)
            other = self.shards[held]
            if cid in other.local_of:
                other.set_global(other.local_of[cid], -1)
                d = self.directory.get(cid)
                if d is not None and d[1].get("moved_from") == held:  # handed over: fade
                    self.fading[cid] = [held, other.local_of[cid], 0]
            if g is not None and self.table.names.get(cid) != name:
                self.table.remove(cid)
                g = None
        elif held == sv.id:  # the same shard again (a new creation of the id)
            self.table.remove(cid)
            g = None
        if g is None:
            g = self.table.add(cid, name)
        self.owner_in_table[cid] = sv.id
        sv.set_global(local, g)

    def _shard_add(self, sv: ShardView, local: int, cid: str, name: str) -> None:
        sv.ids[local] = (cid, name)
        sv.local_of[cid] = local
        self._admit(sv, local, cid, name)

    def _shard_remove(self, sv: ShardView, local: int) -> None:
        got = sv.ids.pop(local, None)
        if local < sv.g_of_local.size:
            sv.g_of_local[local] = -1
        if got is None:
            return
        cid = got[0]
        if sv.local_of.get(cid) == local:
            del sv.local_of[cid]
        if self.owner_in_table.get(cid) == sv.id:
            self.table.remove(cid)
            del self.owner_in_table[cid]

    def _shard_reset(self, sv: ShardView) -> None:
        for local in list(sv.ids):
            self._shard_remove(sv, local)
        sv.g_of_local[:] = -1

    async def _resync(self, sv: ShardView) -> None:
        """Ask a shard for its whole table and take it as its state."""
        try:
            r = await self.nc.request(self.opts.subject("shard", sv.id, "table"), b"", timeout=2.0)
            t = msgpack.unpackb(r.data, raw=False)
        except Exception as e:
            log.warning("gateway %s: table of shard %s: %s", self.id, sv.id, e)
            sv.resyncing = False  # the next part tries again
            sv.version = None
            return
        self._shard_reset(sv)
        for idx, cid, name in t["e"]:
            self._shard_add(sv, int(idx), str(cid), str(name))
        sv.version = int(t["v"])
        sv.gen = str(t["g"])
        sv.resyncing = False

    # ------------------------------------------------------------------ merging
    async def _on_part(self, msg: Any) -> None:
        try:
            part = decode_part(msg.data)
        except ValueError as e:
            log.warning("gateway %s: %s", self.id, e)
            return
        if not self._for_us(msg.subject, part):
            self.m_foreign.inc(1.0, part.shard)
            return
        self.m_parts.inc(1.0, part.shard)
        self.m_part_bytes.inc(float(len(msg.data)), part.shard)
        self.m_rows.inc(float(part.arrays["indices"].shape[0]), part.shard)
        sv = self._shard(part.shard)
        if sv.seen > -math.inf:  # its parts say it lives as well as its heartbeats do (and
            sv.seen = max(sv.seen, time.monotonic())  # reach this loop sooner when busy)
        if self.last_merged is not None and part.tick <= self.last_merged:
            self.m_late_parts.inc(1.0, part.shard)
            if part.part == 0 and part.delta is not None:
                self._follow(self._shard(part.shard), part)  # its rows are late, not its delta
            kept = self.late.get(part.shard)
            if kept is None or kept[0] < part.tick or len(kept[1]) != part.parts:
                if kept is not None and kept[0] > part.tick:
                    return  # (an older tick than the one kept)
                kept = self.late[part.shard] = (part.tick, [None] * part.parts)
            if part.part < len(kept[1]):
                kept[1][part.part] = part
            return
        slots = self.pending.setdefault(part.tick, {})
        have = slots.get(part.shard)
        if have is None or len(have) != part.parts:
            have = slots[part.shard] = [None] * part.parts
        if part.part < len(have):
            have[part.part] = part
        self.first_seen.setdefault(part.tick, time.monotonic())
        self.last_seen[part.tick] = time.time()
        self._wake.set()

    def _for_us(self, subject: str, part: Part) -> bool:
        """Whether ``part``, received on ``subject``, is of the parts this gateway takes for
        its tick: part 0 when it echoes this gateway (or echoes none: a shard of a version
        without echoes), which picks its subject; a later part when it came on that."""
        key = (part.shard, part.tick)
        if part.part == 0:
            if part.echo is not None and self.id not in part.echo:
                return False  # (published for other gateways)
            self._source[key] = subject
            return True
        return self._source.get(key) == subject

    def _complete(self, tick: int) -> bool:
        slots = self.pending.get(tick, {})
        for sid in self.alive():
            parts = slots.get(sid)
            if parts is None or any(p is None for p in parts):
                return False
        return True

    async def merge_loop(self, stop: asyncio.Event) -> None:
        half = 0.5 / self.clock.rate
        while not stop.is_set():
            timeout = half
            if self.pending:
                oldest = min(self.pending)
                timeout = max(0.0, self.first_seen[oldest] + half - time.monotonic())
            try:
                await asyncio.wait_for(self._wake.wait(), timeout)
            except TimeoutError:
                pass
            self._wake.clear()
            now = time.monotonic()
            for tick in sorted(self.pending):
                if not self._complete(tick) and now < self.first_seen[tick] + half:
                    break
                try:
                    self._merge(tick)
                except Exception as e:
                    self.ticker_failed(tick, e)

    def ticker_failed(self, tick: int, e: Exception) -> None:
        assert self.st is not None
        self.st.ticker._failed(tick, e)

    def _merge(self, tick: int) -> None:
        st = self.st
        assert st is not None
        slots = self.pending.pop(tick)
        self.first_seen.pop(tick, None)
        arrived = self.last_seen.pop(tick, math.nan)
        self.last_merged = tick
        if len(self._source) > 64 * max(1, len(self.shards)):
            old = tick - STAND_IN_TICKS - 8
            self._source = {k: v for k, v in self._source.items() if k[1] > old}
        for sid in self.alive():
            if sid not in slots or any(p is None for p in slots[sid]):
                self.m_late.inc(1.0, sid)
                kept = self.late.pop(sid, None)
                last = self._shard(sid).last_tick
                if (kept is not None and tick - kept[0] <= STAND_IN_TICKS
                        and (last is None or kept[0] > last)  # (never a step back in time)
                        and all(p is not None for p in kept[1])):  # fmt: skip
                    slots[sid] = kept[1]  # its last tick, late but whole, stands in
                    self.m_stand_in.inc(1.0, sid)
        stamp = self.clock.time_of(tick)
        step = 0.0
        ready = -math.inf
        covered = _ALL_APPLIED  # this gateway's latest wish every shard here applied
        taken: list[tuple[Part, NDArray[np.int64], NDArray[np.bool_] | None]] = []
        for sid in sorted(slots):
            parts = slots[sid]
            sv = self._shard(sid)
            if any(p is None for p in parts):  # incomplete: counted late above (when alive)
                if parts[0] is not None:
                    self._follow(sv, parts[0])  # its table change still counts
                continue
            p0 = parts[0]
            assert p0 is not None
            if not self._follow(sv, p0):
                for p in parts:
                    assert p is not None
                    self.m_fenced.inc(float(p.arrays["indices"].shape[0]), sid)
                continue
            if p0.echo is not None:
                covered = min(covered, p0.echo.get(self.id, -1))
            sv.last_tick = p0.tick
            step = max(step, p0.step_seconds)
            ready = max(ready, p0.published)
            gl = sv.g_of_local
            for p in parts:
                assert p is not None
                local = p.arrays["indices"]
                if local.size == 0:
                    continue
                g = np.where(local < gl.size, gl[np.minimum(local, gl.size - 1)], -1)
                mask = g >= 0
                dropped = int(g.size - np.count_nonzero(mask))
                if dropped:
                    self.m_fenced.inc(float(dropped), sid)
                    taken.append((p, g[mask], mask))
                else:  # every row: copied without a mask
                    taken.append((p, g, None))
        self._groups_changed()
        f32 = self.wants()[1]
        delta = self.table.take_delta()
        out = _merged(tick, stamp, self.table.version, delta, taken, step, f32)
        if self.fading:
            self._cross_fade(out, slots)
        if delta is not None:
            st.host.table_entries = entries_after(st.host.table_entries, delta)
        st.host.table_version = self.table.version
        st.host.tick = tick
        now = time.time()
        self.m_merge.observe(max(0.0, now - stamp))
        if ready > -math.inf:
            self.m_ready.observe(max(0.0, ready - stamp))
            self.m_arrival.observe(max(0.0, arrived - stamp))
            self.m_bus.observe(max(0.0, now - ready))
        st.metrics.ticks.inc()
        st.control.last_tick = (tick, stamp)
        st.fanout.publish(out, covered)
        if len(self._tick_subs) > 1 and self._token_seq <= covered < _ALL_APPLIED:
            self._leave_old_subjects()

    def _cross_fade(self, out: TickOutput, parts: dict[str, list[Part | None]]) -> None:
        """Blend the rows of characters that just moved between shards by rebalancing (the
        directory entry says ``moved_from``; a failover's fenced copy is never used) with
        the old shard's copy (which it keeps stepping for ``MOVE_GRACE`` s), over
        ``CROSS_FADE_SECONDS``: normally the copies agree (the state moved whole) and this
        changes nothing; when a shard skipped ticks during the move they are a step or two
        apart, and the blend hides that. Ends early when the old copy stops coming."""
        frames = max(1, round(CROSS_FADE_SECONDS * self.clock.rate))
        words = out.rotations_q16
        assert words is not None  # (a merged tick always has them)
        for cid, state in list(self.fading.items()):
            old, local, k = state
            g = self.table.index_of.get(cid)
            if g is None or k >= frames:
                del self.fading[cid]
                continue
            row = np.flatnonzero(out.indices == g)
            src = None
            for p in parts.get(old) or []:
                if p is None:
                    continue
                hit = np.flatnonzero(p.arrays["indices"] == local)
                if hit.size:
                    src = (p, int(hit[0]))
                    break
            if src is None or row.size == 0:
                if src is None:
                    del self.fading[cid]
                continue
            state[2] = k + 1
            w = (k + 1) / (frames + 1)
            w = w * w * (3.0 - 2.0 * w)  # weight of the new copy, easing in and out
            p, i = src
            r = int(row[0])
            qa = wxyz_from_xyzw(unpack_smallest_three(p.arrays["rotations_q16"][i : i + 1]))
            qb = wxyz_from_xyzw(unpack_smallest_three(words[r : r + 1]))
            qa = np.where(np.sum(qa * qb, axis=-1, keepdims=True) < 0.0, -qa, qa)
            q = (1.0 - w) * qa + w * qb
            q /= np.linalg.norm(q, axis=-1, keepdims=True)
            words[r] = pack_wxyz(q[0].astype(np.float32))
            if out.rotations.flags.writeable:
                out.rotations[r] = q[0]
            pa = p.arrays["root_pos"][i]
            out.root_pos[r] = (1.0 - w) * pa + w * out.root_pos[r]

    def _follow(self, sv: ShardView, p0: Part) -> bool:
        """Bring the shard's view up to its part 0 (table delta); False: its rows cannot
        be mapped now (a gap: its table is being fetched)."""
        if sv.resyncing:
            return False
        if sv.gen != p0.gen or sv.version is None:
            sv.resyncing = True
            self._spawn(self._resync(sv))
            return False
        d = p0.delta
        if d is not None:
            dv = int(d["version"])
            if dv == (sv.version + 1) % 2**32:
                for idx in d["removed"]:
                    self._shard_remove(sv, int(idx))
                for idx, cid, name in d["added"]:
                    self._shard_add(sv, int(idx), str(cid), str(name))
                sv.version = dv
            elif not 0 <= (sv.version - dv) % 2**32 < 2**31:  # ahead of us: a gap
                sv.resyncing = True
                self._spawn(self._resync(sv))
                return False
        tv = p0.table_version
        if tv != sv.version and 0 < (tv - sv.version) % 2**32 < 2**31:
            # ahead of us with no delta to take us there (the part that had it came too
            # late or incomplete and its delta was missed): fetch the whole table
            sv.resyncing = True
            self._spawn(self._resync(sv))
            return False
        return tv == sv.version

    # ------------------------------------------------------------------ REST routing
    async def forward(self, request: Request, char_id: str, timeout: float = 0.0) -> Response:
        """Send this request to the shard owning ``char_id``; its answer, unchanged but
        for ``index``. 404 as the single process when no shard has the character."""
        shard = self.owner(char_id)
        if shard is None or self.directory[char_id][1].get("spec") is None:
            raise ApiError(404, ErrorCode.UNKNOWN_CHARACTER, f"no character {char_id!r}")
        body = await request.body()
        path = request.url.path + (f"?{request.url.query}" if request.url.query else "")
        status, headers, content = await self._request(
            shard, request.method, path, request.headers.get("content-type"), body, timeout
        )
        return self._response(status, headers, content)

    async def _request(
        self,
        shard: str,
        method: str,
        path: str,
        content_type: str | None,
        body: bytes,
        timeout: float = 0.0,
    ) -> tuple[int, list[tuple[str, str]], bytes]:
        msg = {
            "m": method,
            "p": path,
            "b": body,
            "h": [["content-type", content_type]] if content_type else [],
        }
        try:
            r = await self.nc.request(
                self.opts.subject("shard", shard, "http"),
                msgpack.packb(msg, use_bin_type=True),
                timeout=REQUEST_TIMEOUT + timeout,
            )
        except Exception as e:
            self.m_forwarded.inc(1.0, shard, "unavailable")
            raise ApiError(
                503,
                ErrorCode.ENGINE_UNAVAILABLE,
                f"engine shard {shard!r} did not answer ({type(e).__name__})",
            ) from None
        out = msgpack.unpackb(r.data, raw=False)
        self.m_forwarded.inc(1.0, shard, str(out["s"]))
        return int(out["s"]), [(str(k), str(v)) for k, v in out["h"]], bytes(out["b"])

    def _response(self, status: int, headers: list[tuple[str, str]], content: bytes) -> Response:
        kept = {k: v for k, v in headers if k.lower() in PASSED_HEADERS}
        if status < 300 and kept.get("content-type", "").startswith("application/json"):
            content = self._reindex(content)
        kept.pop("content-length", None)
        return Response(content=content, status_code=status, headers=kept)

    def _reindex(self, content: bytes) -> bytes:
        """A shard's character (or list) with this gateway's table indices."""
        try:
            d = json.loads(content)
        except ValueError:
            return content
        items = d.get("characters") if isinstance(d, dict) else None
        targets = items if isinstance(items, list) else [d] if isinstance(d, dict) else []
        changed = False
        for c in targets:
            if isinstance(c, dict) and "index" in c and "id" in c:
                c["index"] = self.table.index_of.get(str(c["id"]))
                changed = True
        return json.dumps(d, separators=(",", ":")).encode() if changed else content

    async def create(self, request: Request, char_id: str | None) -> Response:
        """``POST /v1/characters`` (body already checked by the route): place, forward."""
        body = json.loads(await request.body())
        return self._response(*await self.create_json(body, char_id))

    async def create_json(
        self, body: dict[str, Any], char_id: str | None
    ) -> tuple[int, list[tuple[str, str]], bytes]:
        """Place a character (``body``: a ``CharacterCreate``'s JSON) and create it on its
        shard: the shard's status, headers and body."""
        import nats.js.errors as jse

        alive = self.alive()
        if not alive:
            raise ApiError(503, ErrorCode.ENGINE_UNAVAILABLE, "no engine shard is alive")
        limit = self.settings.limits.max_characters
        if len(self.directory) + sum(self._placing.values()) >= limit:
            raise ApiError(
                409,
                ErrorCode.LIMIT_EXCEEDED,
                f"the cluster holds its maximum of {limit} characters (the gateways' "
                "max_characters limit); delete one first",
            )
        cid = char_id or await self._new_id()
        body["id"] = cid
        counts = self.counts()
        shard = min(alive, key=lambda s: (counts.get(s, 0) + self._placing.get(s, 0), s))
        key = key_of(cid)
        self._placing[shard] = self._placing.get(shard, 0) + 1  # (creates in flight count)
        try:
            rev = await self.kv_dir.create(key, dumps({"shard": shard, "spec": None}))
        except jse.KeyWrongLastSequenceError:
            raise ApiError(
                409, ErrorCode.ALREADY_EXISTS, f"a character with id {cid!r} exists"
            ) from None
        finally:
            self._placing[shard] -= 1
        if cid not in self.directory:  # counted at once (the watch confirms it later)
            self.directory[cid] = (rev, {"shard": shard, "spec": None})
        try:
            status, headers, content = await self._request(
                shard, "POST", "/v1/characters", "application/json", json.dumps(body).encode()
            )
        except ApiError:
            await self._unplace(key, rev)
            raise
        if status != 201:
            await self._unplace(key, rev)
        else:
            await self._wait_index(cid)
        return status, headers, content

    async def _demo(self, n: int) -> None:
        """``--demo N`` on a gateway: the demo crowd, once, into an empty cluster (as one
        process adds it into a new state only; no scheduled gestures)."""
        from ..demo import demo_crowd

        while not self.alive():
            await asyncio.sleep(0.2)
        await asyncio.sleep(DEAD_AFTER)  # the directory as it is, and every shard known
        if self.directory:
            return
        for d in demo_crowd(n, self.settings.seed):
            s = d.spec
            body = {"id": s.id, "name": s.name, "profile": s.profile.to_dict(),
                    "emotion": {"evaluation": s.emotion[0], "activation": s.emotion[1]},
                    "position": list(s.position), "heading": s.heading}  # fmt: skip
            try:
                await self.create_json(body, s.id)
            except ApiError as e:
                if e.code != ErrorCode.ALREADY_EXISTS:  # (another gateway's demo: fine)
                    log.warning("gateway %s: demo character %s: %s", self.id, s.id, e)

    async def _unplace(self, key: str, rev: int) -> None:
        d = self.directory.get(id_of(key))
        if d is not None and d[0] == rev:
            del self.directory[id_of(key)]
        try:
            await self.kv_dir.delete(key, last=rev)
        except Exception:
            pass  # the shard wrote it after all (it owns the entry now)

    async def _wait_index(self, cid: str, timeout: float = 1.0) -> None:
        t_end = time.monotonic() + timeout
        while cid not in self.table.index_of and time.monotonic() < t_end:
            await asyncio.sleep(0.25 / self.clock.rate)

    async def _new_id(self) -> str:
        import nats.js.errors as jse

        while True:
            try:
                e = await self.kv_cluster.get("ids")
                n, rev = int(loads(e.value)) + 1, e.revision
            except jse.KeyNotFoundError:
                n, rev = 1, 0
            try:
                if rev:
                    await self.kv_cluster.update("ids", dumps(n), last=rev)
                else:
                    await self.kv_cluster.create("ids", dumps(n))
            except jse.KeyWrongLastSequenceError:
                continue
            cid = f"c{n}"
            if cid not in self.directory:
                return cid

    async def list(self) -> Response:
        """``GET /v1/characters``: from the directory, whose entries hold each character's
        durable spec as its shard last wrote it (no shard is asked: a list of thousands
        would not fit one NATS message)."""
        from ..characters import CharacterRecord
        from ..durable import spec_of

        chars: list[dict[str, Any]] = []
        for _rev, v in list(self.directory.values()):
            d = v.get("spec")
            if d is None:
                continue
            try:
                rec = CharacterRecord(spec_of(d), int(d.get("created_tick", 0)))
            except (KeyError, TypeError, ValueError) as e:
                log.warning("gateway %s: a directory entry that is not a character: %s", self.id, e)
                continue
            rec.index = self.table.index_of.get(rec.id)
            chars.append(rec.public().model_dump(mode="json"))
        chars.sort(key=lambda c: (c["index"] is None, c["index"] or 0, c["id"]))
        return Response(
            json.dumps({"characters": chars, "count": len(chars)}).encode(),
            200,
            media_type="application/json",
        )

    # ------------------------------------------------------------------ sockets
    def socket(self, session: SessionBase, m: Bml | Emotion, raw: str | bytes) -> None:
        """A control socket's BML or emotion message: to the owning shard, whose answers
        and feedback come back to this session (:meth:`_on_reply`)."""
        st = self.st
        assert st is not None
        char = m.character
        block_id = None
        if isinstance(m, Bml) and char is None:
            listener = Listener(session.send, m.feedback_format, m.request_id, session.fmt)
            try:
                block = st.control.parse_bml(
                    m.xml if m.xml is not None else m.block or {},
                    "xml" if m.xml is not None else "json",
                )
                block_id = block.id
                char = block.character_ids[0] if block.character_ids else None
                if char is None:
                    raise ApiError(
                        422,
                        ErrorCode.INVALID_BML,
                        "the block names no character: set characterId or 'character'",
                    )
            except ApiError as err:
                for fb in st.control.refusal(listener, None, block_id, err):
                    session.send(fb)
                raise
        assert char is not None
        shard = self.owner(char)
        if shard is None:
            unknown = ApiError(404, ErrorCode.UNKNOWN_CHARACTER, f"no character {char!r}")
            if isinstance(m, Bml):
                listener = Listener(session.send, m.feedback_format, m.request_id, session.fmt)
                for fb in st.control.refusal(listener, char, block_id, unknown):
                    session.send(fb)
            raise unknown
        self.sessions[session.id] = session
        data = {"gw": self.id, "sid": session.id, "fmt": session.fmt, "d": raw, "c": char}
        self._spawn(
            self.nc.publish(
                self.opts.subject("shard", shard, "socket"), msgpack.packb(data, use_bin_type=True)
            )
        )

    async def _on_reply(self, msg: Any) -> None:
        sid = msg.subject.rsplit(".", 1)[-1]
        session = self.sessions.get(sid)
        if session is None:
            return
        if self.st is not None and session not in set(self.st.sessions):
            del self.sessions[sid]  # closed
            return
        if session.fmt == "msgpack":
            session.send(msg.data)
            return
        try:
            session.send(msg.data.decode())
        except UnicodeDecodeError as e:  # (a shard sends JSON text: never seen)
            log.warning("gateway %s: a reply for session %s that is not UTF-8: %s", self.id, sid, e)

    # ------------------------------------------------------------------ health
    def health(self) -> dict[str, Any]:
        counts = self.counts()
        shards = [
            {
                "id": s.id,
                "characters": counts.get(s.id, 0),
                "tick": s.last_tick,
                "alive": self._alive(s),
            }
            for s in sorted(self.shards.values(), key=lambda s: s.id)
        ]
        out: dict[str, Any] = {
            "role": "gateway",
            "shards": shards,
            "characters": len(self.directory),
        }
        if not any(s["alive"] for s in shards):
            out["status"] = "degraded"
            out["reasons"] = ["no engine shard is alive"]
        return out


def _merged(
    tick: int,
    stamp: float,
    version: int,
    delta: Any,
    taken: list[tuple[Part, NDArray[np.int64], NDArray[np.bool_] | None]],
    step: float,
    f32: bool,
) -> TickOutput:
    """The ``TickOutput`` of the merged rows: each part's kept rows (``keep`` None: all)
    with their gateway indices ``g``, copied once into arrays allocated for the tick (one
    slice assignment per part and array, no loop over characters). ``rotations``, when
    ``f32`` (a subscription needs float rotations) or some row is invalid (the encoder
    then packs from floats): each part's float32 rotations when the shard sent them, else
    decoded from its q16 words; otherwise a read-only broadcast identity that a q16
    frame never reads (its words are used). ``valid``: None when every row is valid (a
    part without it: all its rows). ``ids`` is not filled: the fan-out does not read
    it."""
    nj = len(CANONICAL.names)
    n = sum(int(g.shape[0]) for _, g, _ in taken)
    has = {k: all(k in p.arrays for p, _, _ in taken) for k in ("face_weights", "eyes")}
    shapes: dict[str, tuple[tuple[int, ...], Any]] = {
        "root_pos": ((3,), np.float32),
        "rotations_q16": ((nj, 3), np.uint16),
        "face_weights": ((52,), np.float32),
        "eyes": ((2, 2), np.float32),
    }
    names = [k for k in shapes if k in ("root_pos", "rotations_q16") or (taken and has[k])]
    arr = {k: np.empty((n, *shapes[k][0]), shapes[k][1]) for k in names}
    indices = np.empty(n, np.int64)
    valid: NDArray[np.bool_] | None = None
    if any("valid" in p.arrays for p, _, _ in taken):  # a shard's rows without: all valid
        valid = np.ones(n, np.bool_)
    spans = []
    at = 0
    for p, g, keep in taken:
        m = int(g.shape[0])
        indices[at : at + m] = g
        for k in names:
            src = p.arrays[k]
            arr[k][at : at + m] = src if keep is None else src[keep]
        if valid is not None and "valid" in p.arrays:
            valid[at : at + m] = p.arrays["valid"] if keep is None else p.arrays["valid"][keep]
        spans.append((p, keep, at, at + m))
        at += m
    words = arr["rotations_q16"]
    if valid is not None and bool(valid.all()):
        valid = None
    rotations: NDArray[np.float32]
    if f32 or valid is not None:  # float rotations read: the shards' own, else decoded
        rotations = np.empty((n, nj, 4), np.float32)
        for p, keep, lo, hi in spans:
            fl = p.arrays.get("rotations")
            if fl is None:
                rotations[lo:hi] = wxyz_from_xyzw(unpack_smallest_three(words[lo:hi]))
            else:
                rotations[lo:hi] = fl if keep is None else fl[keep]
    else:
        rotations = np.broadcast_to(np.array([1.0, 0.0, 0.0, 0.0], np.float32), (n, nj, 4))
    return TickOutput(
        tick=tick,
        timestamp=stamp,
        table_version=version,
        indices=indices,
        ids=np.empty(n, dtype=object),
        root_pos=arr["root_pos"],
        rotations=rotations,
        rotations_q16=words,
        events=[],
        table_delta=delta,
        step_seconds=step,
        face_weights=arr.get("face_weights"),
        eyes=arr.get("eyes"),
        valid=valid,
    )


def gateway_app(settings: Settings, opts: BusOptions, **kw: Any) -> tuple[Any, Gateway]:
    """A gateway's app (``create_app`` with the gateway wired in: it connects in the
    app's lifespan) and its gateway."""
    from ..app import create_app

    gw = Gateway(settings, opts)
    s = settings.model_copy(update={"demo": 0, "vmc": []})
    return create_app(s, configure=gw.configure, **kw), gw

"""An engine shard: ``posecast serve --nats URL --role engine [--shard-id ID]``.

The shard runs the single process's app (``create_app``: engine host, roster, control,
realizer, durability) without an HTTP listener; NATS is its only way in and out:

* ``P.shard.<id>.http`` (request-reply): a gateway's HTTP request (method, path, query,
  content type, body), answered by the shard's own app through an in-process ASGI call:
  status, headers and body come back as the single process would send them, errors
  included;
* ``P.shard.<id>.socket``: a control-socket message (BML, emotion) of a gateway session;
  a :class:`RemoteSession` runs it as the single process's socket does, and its acks,
  errors and BML feedback go to ``P.gw.<gateway>.s.<session>``;
* ``P.shard.<id>.table`` (request-reply): the shard's whole character table;
* ``P.tick.<id>.i.<token>``: each tick's output for the gateways whose wishes share the
  token (:func:`.bus.encode_parts`, published once for all of them), labelled with the
  cluster tick (:class:`.ticker.ClusterTicker`): the rows of the characters that their
  subscribers select (``P.want``'s interest, :meth:`rows_for`), with q16 rotation words
  always, the face, eyes and float32 rotations when they want them or, for the floats, on
  a tick with rows blanked by fault isolation (:meth:`audiences`; a gateway of a version
  without a token gets them on ``P.tick.<id>.<gateway>``).

Its state store is :class:`.store.NatsStore`: the characters it owns in the directory
(compare-and-swap), its snapshot in the object store. It heartbeats in ``P-shards``
every 0.3 s, watches the other shards' heartbeats and the directory, and when a shard has
been silent for 1.5 s it claims that shard's characters (rendezvous hashing picks one
survivor per character; the claim is a compare-and-swap of the directory entry, so two
survivors never both win) and resumes them from that shard's last engine snapshot (each
one's whole state, ``Simulation.export_character`` of the snapshot restored on a scratch
simulation, then the directory's newer spec applied), or adds them from their durable spec
(profile, emotion, position, heading, level of detail, seed, name) when the snapshot does
not hold them. A character whose entry names another
shard (it was claimed while this shard was unreachable) is removed here at once.

**Rebalancing** (README "Running a cluster"): a shard above its share of the cluster's
characters hands some, at most ``rebalance_rate`` a second, to the emptiest shard, each
whole: its engine state (``Simulation.export_character``, between two ticks) goes to
``P.shard.<id>.adopt``; the receiver steps it on alone for the cluster ticks the transfer
took (``import_character(advance=...)``), adds it, publishes one tick with it, then takes
the directory entry by compare-and-swap on the revision the sender read (undone if that
fails). The sender refuses changes to it meanwhile (503, retry) and keeps stepping it for
``MOVE_GRACE`` s after the entry moved, so that every gateway reads the new owner (and
moves the character's table index to the new owner's row) before the old table drops it.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import math
import signal
import sys
import time
import uuid
from collections import Counter, deque
from dataclasses import dataclass
from typing import Any
from urllib.parse import unquote

import msgpack
import numpy as np
from numpy.typing import NDArray

from posecast.engine.idle.persist import take
from posecast.engine.simulation import characters_in_snapshot
from posecast_protocol.client_messages import parse_client_message
from posecast_protocol.errors import ErrorCode, ProtocolError
from posecast_protocol.quaternions import pack_wxyz
from posecast_protocol.wire import Format

from ..app import create_app
from ..auth import AuthError, Principal
from ..characters import CharacterRecord
from ..control import BlockRecord
from ..durable import SNAPSHOT_BLOB, decode_snapshot, reconcile_character, spec_of
from ..errors import ApiError
from ..host import TickOutput
from ..settings import Scope, Settings
from ..sockets import SessionBase
from ..state import ServiceState
from .bus import (
    BEATS_LATE,
    BREAK_GRACE_MAX,
    DEAD_AFTER,
    HEARTBEAT_SECONDS,
    BusOptions,
    check_gateway_id,
    check_interest,
    check_token,
    dumps,
    encode_parts,
    id_of,
    interest_indices,
    interest_mask,
    join,
    key_of,
    loads,
    watch_kv,
)
from .store import CALL_TIMEOUT, NatsStore
from .ticker import ClusterTicker, tick_of

log = logging.getLogger("posecast.cluster.shard")

#: The principal of requests a gateway forwards (it checked the key and scope already).
GATEWAY_PRINCIPAL = Principal("gateway", frozenset(Scope))
#: Seconds between two passes of the claim loop.
CLAIM_SECONDS = 0.25
#: Seconds between two passes of the rebalancing loop.
REBALANCE_SECONDS = 1.0
#: Default characters a shard hands over per second while it holds more than its share.
REBALANCE_RATE = 20.0
#: Seconds a shard keeps stepping (unseen: the gateways fence it) a character it handed
#: over, so that every gateway reads the directory's new owner before its table drops it.
MOVE_GRACE = 0.5
#: Directory claims (compare-and-swap) and additions from a spec in flight at once.
CLAIMS_IN_FLIGHT = 64
#: Claimed characters resumed from a snapshot at once, before one step (``import_batch``
#: into a 2,500-character crowd: 17 ms for 250, 7 for 100; BENCHMARKS.md). (Resuming
#: while the claims go on was slower: both are the loop's and the tick's Python.)
RESUME_PER_TICK = 250
#: Seconds a handover may take, from the export to the new owner's answer.
MOVE_TIMEOUT = 5.0


class Lifespan:
    """Drive an ASGI app's lifespan (startup, shutdown) without a server."""

    def __init__(self, app: Any) -> None:
        self.app = app
        self._in: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
        self._out: asyncio.Queue[dict[str, Any]] = asyncio.Queue()
        self._task: asyncio.Task[None] | None = None

    async def _wait(self, kind: str) -> None:
        assert self._task is not None
        get = asyncio.ensure_future(self._out.get())
        done, _ = await asyncio.wait({get, self._task}, return_when=asyncio.FIRST_COMPLETED)
        if get not in done:
            get.cancel()
            self._task.result()  # raises what the app raised
            raise RuntimeError(f"the app ended during its {kind}")
        msg = get.result()
        if msg["type"].endswith(".failed"):
            raise RuntimeError(f"the app's {kind} failed: {msg.get('message', '')}")

    async def start(self) -> None:
        scope = {"type": "lifespan", "asgi": {"version": "3.0"}, "state": {}}
        self._task = asyncio.get_running_loop().create_task(
            self.app(scope, self._in.get, self._out.put)
        )
        await self._in.put({"type": "lifespan.startup"})
        await self._wait("startup")

    async def stop(self) -> None:
        if self._task is None or self._task.done():
            return
        await self._in.put({"type": "lifespan.shutdown"})
        await self._wait("shutdown")
        await self._task


async def asgi_request(
    app: Any, method: str, target: str, headers: list[tuple[str, str]], body: bytes
) -> tuple[int, list[tuple[str, str]], bytes]:
    """One HTTP request to an ASGI ``app`` in this process, as a loopback client's:
    ``target`` is the path with its query; returns status, headers and body. An exception
    of the app propagates. (What httpx's ``ASGITransport`` does, without a client's
    cookies, URL merging and per-request library probing: a forwarded request is on every
    shard's hot path.)"""
    path, _, query = target.partition("?")
    raw = [(k.lower().encode("latin-1"), v.encode("latin-1")) for k, v in headers]
    names = {k for k, _v in raw}
    if b"host" not in names:
        raw.append((b"host", b"127.0.0.1"))
    if body and b"content-length" not in names:
        raw.append((b"content-length", str(len(body)).encode()))
    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": method.upper(),
        "headers": raw,
        "scheme": "http",
        "path": unquote(path),
        "raw_path": path.encode("latin-1", "replace"),
        "query_string": query.encode("latin-1", "replace"),
        "server": ("127.0.0.1", 80),
        "client": ("127.0.0.1", 0),
        "root_path": "",
    }
    sent = False
    done = asyncio.Event()
    status = 500
    out_headers: list[tuple[str, str]] = []
    chunks: list[bytes] = []

    async def receive() -> dict[str, Any]:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        await done.wait()
        return {"type": "http.disconnect"}

    async def send(message: dict[str, Any]) -> None:
        nonlocal status, out_headers
        if message["type"] == "http.response.start":
            status = int(message["status"])
            out_headers = [(k.decode("latin-1"), v.decode("latin-1"))
                           for k, v in message.get("headers", [])]  # fmt: skip
        elif message["type"] == "http.response.body":
            if message.get("body") and method.upper() != "HEAD":
                chunks.append(bytes(message["body"]))
            if not message.get("more_body", False):
                done.set()

    try:
        await app(scope, receive, send)
    finally:
        done.set()
    return status, out_headers, b"".join(chunks)


class RemoteSession(SessionBase):
    """A gateway's control-socket session as seen by the shard that owns the character:
    its messages run here as on a local socket; what it sends goes back over NATS."""

    conn = None

    def __init__(
        self, shard: Shard, st: ServiceState, gateway: str, session: str, fmt: Format
    ) -> None:
        super().__init__(st, GATEWAY_PRINCIPAL, "control", fmt)
        self.shard = shard
        self.subject = self.address = shard.opts.subject("gw", gateway, "s", session)

    def send(self, msg: str | bytes) -> None:
        data = msg.encode() if isinstance(msg, str) else msg
        self.shard.publish(self.subject, data)

    def close(self, code: ErrorCode, reason: str, ws_code: int) -> asyncio.Task[None]:
        return asyncio.get_running_loop().create_task(asyncio.sleep(0))

    def run(self, data: str | bytes, busy: str | None = None) -> None:
        """Handle one client message (parsed again here: the gateway only read its
        character), answering every failure as the single process does; ``busy``: refuse
        it with that message (its character is being handed to another shard)."""
        lim = self.state.settings.limits
        try:
            parsed = parse_client_message(data, max_bytes=lim.max_ws_message_bytes)
        except ProtocolError as e:
            self.error(e.code, e.message, e.request_id)
            return
        rid = getattr(parsed, "request_id", None)
        if busy is not None:
            self.error(ErrorCode.ENGINE_UNAVAILABLE, busy, rid)
            return
        try:
            self.handle(parsed)
        except ProtocolError as e:
            self.error(e.code, e.message, e.request_id)
        except (ApiError, AuthError) as e:
            self.error(e.code, e.message, rid)


@dataclass
class Peer:
    """Another shard as this one sees it (its heartbeat)."""

    id: str
    seen: float  # monotonic time of its last heartbeat
    info: dict[str, Any]


def encode_state(arrays: dict[str, Any]) -> dict[str, list[Any]]:
    """One character's state (``Simulation.export_character``) for the bus: name ->
    ``[dtype, shape, raw bytes]`` (5.7 KB and 0.24 ms to decode, where the ``.npz`` of
    the engine snapshots took 33 KB and 9 ms: a move is one of these)."""
    out = {}
    for k, v in arrays.items():
        a = np.asarray(v)
        if not a.flags.c_contiguous:  # (not ascontiguousarray: it makes 0-d arrays 1-d)
            a = a.copy(order="C")
        out[k] = [a.dtype.str, list(a.shape), a.tobytes()]
    return out


def decode_state(d: Any) -> dict[str, Any]:
    """The arrays of :func:`encode_state` (ValueError if it is not one: numbers, bools
    and text only)."""
    if not isinstance(d, dict):
        raise ValueError("a character's state is a map of arrays")
    out = {}
    for k, item in d.items():
        dt, shape, raw = item
        dtype = np.dtype(str(dt))
        if dtype.kind not in "biufU":
            raise ValueError(f"array {k!r}: dtype {dtype} is not allowed")
        out[str(k)] = np.frombuffer(bytes(raw), dtype=dtype).reshape(tuple(int(x) for x in shape))
    return out


@dataclass(frozen=True)
class Wish:
    """A gateway's latest wish (``P.want``): when it came (monotonic seconds), whether its
    subscriptions take the face channel or need float rotations, its interest
    (``.bus.interest_of``; None from a gateway of a version without one: every row, on
    the shared subject ``P.tick.<shard>``), its sequence number, the interest's key (its
    JSON), and the token of the subject it takes its ticks on (``.bus.interest_token``;
    None from a gateway of a version without one: ``P.tick.<shard>.<gateway>``)."""

    at: float
    face: bool
    f32: bool
    sel: Any
    seq: int
    key: str
    to: str | None = None


def rendezvous(char_id: str, shards: list[str]) -> str:
    """The shard of ``shards`` that takes over ``char_id`` (highest hash wins: when a
    shard leaves, only its characters move)."""
    return max(
        shards, key=lambda s: hashlib.blake2b(f"{s}/{char_id}".encode(), digest_size=8).digest()
    )


class Shard:
    """One engine shard process (see the module docstring).

    Args:
        settings: the server's settings (``tick_rate`` is the cluster's if the clock
            exists already; the HTTP and broadcast ports are not used).
        opts: how to reach NATS.
        shard_id: this shard's id (default: a random one).
        database: an already loaded motion database (tests), else ``settings.database``.
    """

    def __init__(
        self,
        settings: Settings,
        opts: BusOptions,
        shard_id: str | None = None,
        database: Any = None,
        rebalance_rate: float = REBALANCE_RATE,
    ) -> None:
        if not (math.isfinite(rebalance_rate) and rebalance_rate >= 0):
            raise ValueError(f"rebalance_rate must be >= 0, got {rebalance_rate}")
        self.rebalance_rate = rebalance_rate
        self.settings = settings
        self.opts = opts
        self.id = shard_id or uuid.uuid4().hex[:8]
        self.gen = uuid.uuid4().hex[:8]
        self.database = database
        self.peers: dict[str, Peer] = {}
        #: The directory as last watched: character id -> (revision, value).
        self.directory: dict[str, tuple[int, dict[str, Any]]] = {}
        #: Its entries per owning shard (kept with it: the loops read it, not the whole
        #: directory, several times a second).
        self.owners: Counter[str] = Counter()
        self.claimed = 0
        self.claimed_saved = 0  # (of those: from the stopped shard's snapshot)
        self.interrupted_blocks = 0  # BML blocks of claimed characters ended as interrupted
        #: The last takeover of a stopped shard's characters, stage by stage (seconds
        #: from the stopped shard's last heartbeat; the heartbeat reports it).
        self.takeover: dict[str, Any] | None = None
        self._last_beat: dict[str, float] = {}  # stopped shard -> wall time of its last beat
        self.lost = 0
        #: Directory entries this shard wrote naming itself: id -> (revision, entry).
        self._own_rev: dict[str, tuple[int, dict[str, Any]]] = {}
        self.started = time.monotonic()
        #: Monotonic time before which this shard judges no other shard dead: its start, or
        #: the end of a silence of its own (:meth:`_silence_was_ours`), plus a grace.
        self.judge_after = self.started + DEAD_AFTER
        #: The store's last break in this shard's heartbeats already taken into account.
        self._beat_break: tuple[float, float] | None = None
        #: Times this shard's silence was its own (a break in its heartbeats, or in its
        #: connection) and it timed the others' silence afresh.
        self.breaks = 0
        self.st: ServiceState | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self._claiming: set[str] = set()
        #: The engine step of the last 90 ticks, seconds (the heartbeat reports the median).
        self.steps: deque[float] = deque(maxlen=90)
        #: What the gateways want (``.bus``): gateway id -> its latest wish.
        self.wishes: dict[str, Wish] = {}
        #: Per interest (its key): the table version and the table indices it names by id.
        self._interest_ids: dict[str, tuple[int, NDArray[np.int64] | None]] = {}
        #: Characters being handed over (inputs refused meanwhile), and those handed
        #: over whose directory entry names the new owner: id -> that shard.
        self.moving: set[str] = set()
        self.moved_out: dict[str, str] = {}
        self.moved = 0  # characters handed to other shards
        self.adopted = 0  # characters taken from other shards (rebalancing)
        #: The cluster tick of the last step and a wake-up for each one.
        self.last_tick: int | None = None
        self._stepped = asyncio.Event()

    # ------------------------------------------------------------------ wiring
    def publish(self, subject: str, data: bytes) -> None:
        self._spawn(self.nc.publish(subject, data))

    def _spawn(self, coro: Any) -> asyncio.Task[Any]:
        task = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._done)
        return task

    def _done(self, task: asyncio.Task[Any]) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.error("shard %s: task failed", self.id, exc_info=task.exception())

    def _configure(self, st: ServiceState) -> None:
        self.st = st
        st.ticker = ClusterTicker(self.clock, st._tick, st.metrics)
        st.tick_sinks.append(self._publish_tick)
        st.control.send_to = lambda address, m: self.publish(
            address, m.encode() if isinstance(m, str) else m
        )

    def wants(self) -> tuple[bool, bool]:
        """(face, float): whether some gateway said, less than ``DEAD_AFTER`` s ago, that
        one of its subscriptions takes the face channel, or needs float rotations (the
        wishes of gateways silent for longer are forgotten)."""
        now = time.monotonic()
        for gw, w in list(self.wishes.items()):
            if now - w.at > DEAD_AFTER:
                del self.wishes[gw]
        ws = self.wishes.values()
        return any(w.face for w in ws), any(w.f32 for w in ws)

    def audiences(self) -> list[tuple[Wish, list[str]]]:
        """The live gateways grouped by what they want (face, float, interest, the subject
        they take it on): one wish of each group and the group's gateway ids (call after
        :meth:`wants`)."""
        groups: dict[tuple[bool, bool, str, str | None], tuple[Wish, list[str]]] = {}
        for gw, w in self.wishes.items():
            groups.setdefault((w.face, w.f32, w.key, w.to), (w, []))[1].append(gw)
        return list(groups.values())

    def rows_for(self, wish: Wish, out: TickOutput) -> NDArray[np.bool_] | None:
        """The rows of ``out`` that ``wish``'s interest selects, or None for all (it wants
        all, or has no interest: an older gateway). The ids' table indices are looked up
        again only when the table changes."""
        host = self.st.host if self.st is not None else None
        if wish.sel is None or wish.sel == "all" or host is None:
            return None
        have = self._interest_ids.get(wish.key)
        if have is None or have[0] != host.table_version:
            have = (host.table_version, interest_indices(wish.sel, host.index_of))
            self._interest_ids[wish.key] = have
        if have[1] is None:
            return None
        return interest_mask(wish.sel, out.indices, out.root_pos, have[1])

    async def _on_want(self, msg: Any) -> None:
        try:
            d = loads(msg.data)
            gw, face, f32 = d["gw"], d["face"], d["f32"]
            # (a gateway of a version without interest wants every row, on P.tick.<shard>)
            sel = check_interest(d["sel"]) if "sel" in d else None
            seq = d.get("n", 0)
            to = check_token(d["to"]) if "to" in d else None
            if not (isinstance(gw, str) and type(face) is bool and type(f32) is bool):
                raise ValueError("gw must be a string, face and f32 booleans")
            if type(seq) is not int:
                raise ValueError("n must be an integer")
            check_gateway_id(gw)
        except (ValueError, KeyError, TypeError, IndexError) as e:
            log.warning("shard %s: a wish that is not one: %s", self.id, e)
            return
        had = self.wishes.get(gw)
        if had is not None and seq < had.seq:
            return  # an older wish that came late
        key = "legacy" if sel is None else json.dumps(sel, sort_keys=True)
        self.wishes[gw] = Wish(time.monotonic(), face, f32, sel, seq, key, to)

    def _publish_tick(self, out: TickOutput) -> None:
        """Publish this tick to every gateway that wants it, each group of gateways that
        want the same encoded and published once (``P.tick.<id>.i.<token>``): its rows,
        with the face and float rotations when it wants them (floats also on a tick with
        rows blanked by fault isolation: q16 frames are then packed from them)."""
        self.steps.append(out.step_seconds)
        tick = tick_of(self.clock, out.timestamp)
        self.last_tick = tick
        self._stepped.set()
        d = out.table_delta
        delta = None
        if d is not None:
            delta = {
                "version": d.version,
                "added": [[e.index, e.id, e.name] for e in d.added],
                "removed": list(d.removed),
            }
        words = out.rotations_q16
        if words is None:  # (the engine's backend did not pack them)
            words = pack_wxyz(out.rotations).reshape(*out.rotations.shape[:2], 3)
        self.wants()
        blanked = out.valid is not None and not bool(out.valid.all())
        used: set[str] = set()
        for wish, gws in self.audiences():
            f32 = wish.f32 or blanked
            arrays: dict[str, NDArray[Any] | None] = {
                "indices": out.indices,
                "root_pos": out.root_pos,
                "rotations_q16": words,
                "rotations": out.rotations if f32 else None,
                "face_weights": out.face_weights if wish.face else None,
                "eyes": out.eyes if wish.face else None,
                "valid": out.valid,
            }
            used.add(wish.key)
            rows = self.rows_for(wish, out)
            if rows is not None:
                arrays = {k: None if a is None else a[rows] for k, a in arrays.items()}
            parts = encode_parts(
                self.id,
                self.gen,
                tick,
                out.timestamp,
                out.table_version,
                delta,
                arrays,
                out.step_seconds,
                self.nc.max_payload,
                echo={gw: self.wishes[gw].seq for gw in gws},
            )
            if wish.sel is None:
                subjects = [self.opts.subject("tick", self.id)]
            elif wish.to is not None:
                subjects = [self.opts.subject("tick", self.id, "i", wish.to)]
            else:
                subjects = [self.opts.subject("tick", self.id, gw) for gw in gws]
            for subject in subjects:
                for p in parts:
                    self.publish(subject, p)
        for key in [k for k in self._interest_ids if k not in used]:
            del self._interest_ids[key]

    # ------------------------------------------------------------------ run
    async def run(self, stop: asyncio.Event | None = None) -> None:
        """Serve until ``stop`` is set (default: SIGINT or SIGTERM)."""
        stop = stop or _signal_event()
        self._restart_shards = asyncio.Event()
        self._restart_dir = asyncio.Event()
        self._lost_at = time.monotonic()
        self.nc, b, self.clock = await join(
            self.opts,
            f"posecast-shard-{self.id}",
            self.settings.tick_rate,
            self._reconnected,
            self._disconnected,
        )
        self.kv_dir, self.kv_shards, self.kv_points = b["directory"], b["shards"], b["points"]
        self._restart_points = asyncio.Event()
        settings = self.settings.model_copy(
            update={
                "tick_rate": self.clock.rate,
                "stream_port": -1,
                "demo": 0,
                "vmc": [],
                # keys and scopes are checked at the gateways; the shard is reached
                # only through NATS (whose own credentials guard it)
                "api_keys": {},
                "host": "127.0.0.1",
                "allowed_hosts": [],
                "allowed_origins": [],
                "limits": self.settings.limits.model_copy(
                    update={"requests_per_second": 0.0}  # (the gateways limit)
                ),
            }
        )
        self.store = store = await asyncio.to_thread(NatsStore, self.opts, self.id)
        self.app = create_app(settings, self.database, store=store, configure=self._configure)
        self.life = Lifespan(self.app)
        await self.life.start()
        assert self.st is not None
        subs = [
            await self.nc.subscribe(self.opts.subject("shard", self.id, "http"), cb=self._on_http),
            await self.nc.subscribe(
                self.opts.subject("shard", self.id, "socket"), cb=self._on_socket
            ),
            await self.nc.subscribe(
                self.opts.subject("shard", self.id, "table"), cb=self._on_table
            ),
            await self.nc.subscribe(
                self.opts.subject("shard", self.id, "adopt"), cb=self._on_adopt
            ),
            await self.nc.subscribe(
                self.opts.subject("shard", self.id, "point"), cb=self._on_point
            ),
            await self.nc.subscribe(self.opts.subject("want"), cb=self._on_want),
        ]
        # heartbeats from the store's thread: a tick or a burst of requests that holds
        # this loop for a while is no death (the gateways count late ticks instead)
        self.store.heartbeat(self._beat, HEARTBEAT_SECONDS)
        loops = [
            self._spawn(self._watch_shards()),
            self._spawn(self._watch_directory()),
            self._spawn(self._claims()),
            self._spawn(self._rebalance()),
            self._spawn(
                watch_kv(self.kv_points, self._points_snapshot, self._point_update,
                         self._restart_points)
            ),
        ]  # fmt: skip
        print(
            f"posecast: engine shard {self.id} on {self.opts.url} "
            f"(prefix {self.opts.prefix}, {self.clock.rate:g} Hz)",
            flush=True,
        )
        try:
            await stop.wait()
        finally:
            for t in loops:
                t.cancel()
            # every step that needs NATS is bounded: a shard stopped while NATS is away
            # still exits (what it could not save is what a kill -9 would have lost)
            for s in subs:
                await _bounded(s.unsubscribe(), 1.0)
            st = self.st
            try:
                await asyncio.wait_for(st.durable.shutdown(st), 15.0)
            except Exception:
                log.exception("the state could not be saved at shutdown")
            await self.life.stop()
            # a clean stop hands the characters over at once
            await _bounded(self.kv_shards.delete(self.id), 2.0)
            if not await _bounded(self.nc.drain(), 5.0):
                await _bounded(self.nc.close(), 2.0)

    # ------------------------------------------------------------------ requests
    async def _on_http(self, msg: Any) -> None:
        self._spawn(self._http(msg))

    def _busy(self, cid: str | None) -> str | None:
        """Why a change to ``cid`` is refused now (None: it is not)."""
        if cid is None or (cid not in self.moving and cid not in self.moved_out):
            return None
        return (f"character {cid!r} is being moved to another engine shard; send the "
                "request again")  # fmt: skip

    async def _http(self, msg: Any) -> None:
        try:
            req = msgpack.unpackb(msg.data, raw=False)
            path = str(req["p"])
            busy = None
            if str(req["m"]) != "GET" and path.startswith("/v1/characters/"):
                busy = self._busy(path.split("?")[0].split("/")[3])
            if busy is not None:
                body = json.dumps(
                    {"error": {"code": ErrorCode.ENGINE_UNAVAILABLE.value, "message": busy}}
                ).encode()
                out = {"s": 503, "h": [["content-type", "application/json"],
                                       ["retry-after", "1"]], "b": body}  # fmt: skip
                await msg.respond(msgpack.packb(out, use_bin_type=True))
                return
            headers = [(str(k), str(v)) for k, v in req.get("h", [])]
            status, rh, content = await asgi_request(
                self.app, str(req["m"]), path, headers, bytes(req.get("b") or b"")
            )
            if str(req["m"]) != "GET":
                await self._stored()
            out = {"s": status, "h": [[k, v] for k, v in rh], "b": content}
        except Exception as e:
            log.exception("shard %s: a forwarded request failed", self.id)
            body = json.dumps(
                {"error": {"code": "internal_error", "message": f"the shard failed: {e}"}}
            ).encode()
            out = {"s": 500, "h": [["content-type", "application/json"]], "b": body}
        await msg.respond(msgpack.packb(out, use_bin_type=True))

    async def _stored(self) -> None:
        """Wait (at most the store's call timeout) until the record writes queued so far
        are made: the store writes behind, and an answer means the change is stored."""
        try:
            await asyncio.wait_for(asyncio.wrap_future(self.store.barrier()), CALL_TIMEOUT)
        except TimeoutError:
            log.warning("shard %s: %d record writes not confirmed in %g s", self.id,
                        self.store.pending(), CALL_TIMEOUT)  # fmt: skip

    async def _on_socket(self, msg: Any) -> None:
        assert self.st is not None
        try:
            m = msgpack.unpackb(msg.data, raw=False)
            fmt: Format = "msgpack" if m["fmt"] == "msgpack" else "json"
            data = m["d"]
            sess = RemoteSession(self, self.st, str(m["gw"]), str(m["sid"]), fmt)
            char = m.get("c")
        except Exception as e:
            log.warning("shard %s: a malformed socket message: %s", self.id, e)
            return
        sess.run(data, self._busy(None if char is None else str(char)))

    async def _on_table(self, msg: Any) -> None:
        assert self.st is not None
        host = self.st.host
        entries = [[e.index, e.id, e.name] for e in host.table_entries]
        await msg.respond(
            msgpack.packb({"v": host.table_version, "e": entries, "g": self.gen}, use_bin_type=True)
        )

    # ------------------------------------------------------------------ scene points
    def _set_point(self, name: str, pos: Any) -> asyncio.Future[Any] | None:
        """Name, move (``pos`` [x, y, z]) or remove (None) a scene point in this shard's
        realizer, at the next tick (the gateways keep them in ``P-points``)."""
        st = self.st
        realizer = None if st is None else st.realizer
        if st is None or realizer is None:
            return None
        if pos is None:
            return st.host.call(
                lambda sim: realizer.remove_point(name) if name in realizer.points else None
            )
        p = (float(pos[0]), float(pos[1]), float(pos[2]))
        return st.host.call(lambda sim: realizer.set_point(name, p))

    def _points_snapshot(self, snap: dict[str, Any]) -> None:
        st = self.st
        if st is not None and st.realizer is not None:
            for name in set(st.realizer.points) - {id_of(k) for k in snap}:
                self._set_point(name, None)
        for k, (v, _rev) in snap.items():
            self._set_point(id_of(k), v["position"])

    def _point_update(self, key: str, value: Any, rev: int) -> None:
        self._set_point(id_of(key), None if value is None else value["position"])

    async def _on_point(self, msg: Any) -> None:
        try:
            d = loads(msg.data)
            fut = self._set_point(str(d["name"]), d["position"])
            if fut is not None:
                await fut
        except Exception as e:
            log.warning("shard %s: a scene point that is not one: %s", self.id, e)
        await msg.respond(b"")

    # ------------------------------------------------------------------ liveness
    def _beat(self) -> bytes:
        """This shard's heartbeat (called in the store's thread: reads plain values)."""
        st = self.st
        assert st is not None
        steps = list(self.steps)
        return dumps(
            {
                "id": self.id,
                "gen": self.gen,
                "characters": len(st.roster.records),
                "tick": getattr(st.ticker, "tick", 0),
                "t": time.time(),
                "claimed": self.claimed,
                "claimed_saved": self.claimed_saved,
                "lost": self.lost,
                "breaks": self.breaks,
                "step_p50": float(np.median(steps)) if steps else None,
                "skipped": st.ticker.skipped,
                "moved": self.moved,
                "adopted": self.adopted,
                "interrupted_blocks": self.interrupted_blocks,
                "takeover": self.takeover,
            }
        )

    async def _watch_shards(self) -> None:
        await watch_kv(
            self.kv_shards, self._shards_snapshot, self._shard_update, self._restart_shards
        )

    def _shards_snapshot(self, snap: dict[str, Any]) -> None:
        now = time.monotonic()
        self.peers = {
            k: Peer(k, self.peers[k].seen if k in self.peers else now, v)
            for k, (v, _rev) in snap.items()
        }

    def _shard_update(self, key: str, value: Any, rev: int) -> None:
        if value is None:
            self.peers.pop(key, None)
        else:
            self.peers[key] = Peer(key, time.monotonic(), value)
            self._last_beat.pop(key, None)  # (alive: a later stop is timed from then)

    async def _disconnected(self) -> None:
        self._lost_at = time.monotonic()

    async def _reconnected(self) -> None:
        """Back on NATS after a break: watch again, and judge nobody dead on silence that
        was ours."""
        self._silence_was_ours(self._lost_at)
        self._restart_shards.set()
        self._restart_dir.set()
        self._restart_points.set()
        log.warning("shard %s: reconnected to NATS, %.1f s after the connection was taken for "
                    "lost", self.id, time.monotonic() - self._lost_at)  # fmt: skip

    def _silence_was_ours(self, since: float) -> None:
        """This shard heard nothing from NATS (or NATS nothing from it) from monotonic time
        ``since`` to now: the shards alive then are timed from now, and no claim is made
        for ``DEAD_AFTER`` plus as long as the silence, up to ``BREAK_GRACE_MAX`` (the
        others, silenced too, may take that long to get through again)."""
        now = time.monotonic()
        self.started = now
        self.judge_after = max(
            self.judge_after, now + DEAD_AFTER + min(max(now - since, 0.0), BREAK_GRACE_MAX)
        )
        self.breaks += 1
        for p in self.peers.values():
            if p.seen > since - DEAD_AFTER:  # alive when the silence began
                p.seen = now

    def _beats_late(self) -> bool:
        """Whether this shard's own heartbeats are not getting through (it may be cut off
        from NATS: the others' silence would be its own); after such a break, once they
        get through again, the others are timed afresh (:meth:`_silence_was_ours`)."""
        store = self.store
        if time.monotonic() - store.beat_taken > BEATS_LATE:
            return True
        brk = store.beat_break
        if brk is not None and brk != self._beat_break:
            self._beat_break = brk
            log.warning("shard %s: its heartbeats did not get through for %.1f s; the other "
                        "shards are timed afresh", self.id, brk[1] - brk[0])  # fmt: skip
            self._silence_was_ours(brk[0])
            return True
        return False

    def owner_of(self, cid: str) -> str | None:
        """The shard the directory (as last watched) names for ``cid``."""
        d = self.directory.get(cid)
        return None if d is None else d[1].get("shard")

    def alive(self) -> list[str]:
        now = time.monotonic()
        return sorted({p.id for p in self.peers.values() if now - p.seen < DEAD_AFTER} | {self.id})

    async def _watch_directory(self) -> None:
        await watch_kv(self.kv_dir, self._dir_snapshot, self._dir_update, self._restart_dir)

    def _took(self, cid: str, rev: int, entry: dict[str, Any]) -> None:
        """This shard wrote ``cid``'s entry naming itself at revision ``rev`` (a claim, an
        adoption): a directory read begun before that (a watch's snapshot after a break)
        must neither fence it nor name its old owner."""
        self._own_rev[cid] = (int(rev), entry)

    def _dir_snapshot(self, snap: dict[str, Any]) -> None:
        self.directory = {id_of(k): (rev, v) for k, (v, rev) in snap.items()}
        for cid, (rev, entry) in list(self._own_rev.items()):
            have = self.directory.get(cid)
            if have is not None and have[0] < rev:
                self.directory[cid] = (rev, entry)  # (the snapshot read it before our write)
            else:
                del self._own_rev[cid]  # (the snapshot has it, or something newer)
        self.owners = Counter(str(v.get("shard")) for _rev, v in self.directory.values())
        for cid, (_rev, v) in list(self.directory.items()):
            if v.get("shard") != self.id:
                self._fence(cid)

    def _dir_update(self, key: str, value: Any, rev: int) -> None:
        cid = id_of(key)
        own = self._own_rev.get(cid)
        if own is not None:
            if rev < own[0]:
                return  # older than this shard's own write of it: a late delivery
            del self._own_rev[cid]
        old = self.directory.get(cid)
        if old is not None:
            self.owners[str(old[1].get("shard"))] -= 1
        if value is None:
            self.directory.pop(cid, None)
            return
        self.directory[cid] = (rev, value)
        owner = value.get("shard")
        self.owners[str(owner)] += 1
        if owner != self.id:
            if self.moved_out.get(cid) == owner:  # handed over: the gateways read it first
                asyncio.get_running_loop().call_later(MOVE_GRACE, self._handed_over, cid)
            else:
                self._fence(cid)

    def _handed_over(self, cid: str) -> None:
        if self.moved_out.pop(cid, None) is not None:
            self._drop(cid)

    def _fence(self, cid: str) -> None:
        """Another shard owns ``cid`` now: remove it here without touching the store."""
        self.moved_out.pop(cid, None)
        if self._drop(cid):
            self.lost += 1
            log.warning(
                "shard %s: character %r is placed on another shard now; removed here",
                self.id,
                cid,
            )

    def _drop(self, cid: str) -> bool:
        """Remove ``cid`` from this shard's roster and engine, not from the store (the
        directory entry is another shard's); False if it was not here."""
        st = self.st
        if st is None or cid not in st.roster.records:
            return False
        rec = st.roster.records.pop(cid)
        rec.on_change = None
        st.host.remove_character(cid)
        return True

    # ------------------------------------------------------------------ failover
    async def _claims(self) -> None:
        while True:
            t0 = time.monotonic()
            await asyncio.sleep(CLAIM_SECONDS)
            if time.monotonic() - t0 > CLAIM_SECONDS + 0.3:
                # this loop was held (a long tick, a burst of requests): heartbeats may be
                # waiting in the watch's queue; judge nobody on what it has not read yet
                continue
            if self._beats_late() or time.monotonic() < self.judge_after:
                continue  # first learn who is alive
            try:
                await self._claim_pass()
            except Exception:
                log.exception("shard %s: claiming failed", self.id)

    async def _confirm_dead(self, shards: set[str]) -> set[str]:
        """Of ``shards``, whose heartbeats this shard has not read for ``DEAD_AFTER`` s,
        those whose heartbeat entry, read afresh, is gone or older than that: a busy loop
        that read its watch late judges nobody dead."""
        import nats.js.errors as jse

        dead = set()
        now = time.time()
        for sid in shards:
            try:
                e = await self.kv_shards.get(sid)
                info = loads(e.value) if e.value else {}
            except jse.KeyNotFoundError:
                dead.add(sid)
                continue
            except Exception:
                continue  # cannot tell now: the next pass
            if not info or now - float(info.get("t", 0.0)) > DEAD_AFTER:
                dead.add(sid)
                self._last_beat[sid] = float(info.get("t", now)) if info else now
            else:
                self.peers[sid] = Peer(sid, time.monotonic(), info)
        return dead

    async def _claim_pass(self) -> None:
        alive = self.alive()
        silent = {o for o, n in self.owners.items() if n > 0 and o not in alive}
        if not silent:
            return
        dead = await self._confirm_dead(silent)
        alive = self.alive()
        mine = []
        for cid, (rev, value) in list(self.directory.items()):
            owner = value.get("shard")
            if owner == self.id or owner not in dead or owner in alive or cid in self._claiming:
                continue
            if rendezvous(cid, alive) == self.id:
                mine.append((cid, rev, value))
        by_owner: dict[str, list[tuple[str, int, dict[str, Any]]]] = {}
        for cid, rev, value in mine:
            by_owner.setdefault(str(value.get("shard")), []).append((cid, rev, value))
            self._claiming.add(cid)
        try:
            for owner, items in by_owner.items():
                await self._claim_from(owner, items)
        finally:
            for cid, _rev, _value in mine:
                self._claiming.discard(cid)

    async def _claim_from(self, owner: str, items: list[tuple[str, int, dict[str, Any]]]) -> None:
        """Take ``items`` (id, directory revision, entry) of stopped shard ``owner``: each
        entry by compare-and-swap (``CLAIMS_IN_FLIGHT`` at once) while its snapshot is
        read, then the characters won from their states in that snapshot
        (``RESUME_PER_TICK`` a tick; their motion goes on from there, changes made after
        the snapshot applied), the rest from their spec."""
        t_beat = self._last_beat.get(owner, time.time())
        times = {"confirmed": time.time() - t_beat}
        gate = asyncio.Semaphore(CLAIMS_IN_FLIGHT)

        async def claim(cid: str, rev: int, value: dict[str, Any]) -> dict[str, Any] | None:
            async with gate:
                return await self._claim(cid, rev, value)

        async def claims() -> list[dict[str, Any] | None]:
            won = await asyncio.gather(*(claim(*it) for it in items))
            times["claimed"] = time.time() - t_beat
            return won

        blocks = self._spawn(self._running_blocks(owner))  # (read while the others go on)
        won, saved = await asyncio.gather(
            claims(), self._saved_states(owner, [cid for cid, _r, _v in items], times, t_beat)
        )
        specs = [spec for spec in won if spec is not None]
        if specs:  # (before they enter: no block of theirs here yet)
            self._end_blocks(owner, await blocks, {str(d["id"]) for d in specs})
        resumable: list[tuple[dict[str, Any], int]] = []
        if saved is not None:
            row_of = {c: i for i, c in enumerate(saved["sim.ids"].tolist())}
            serials = saved["sim.serials"].tolist()
            for spec in specs:
                i = row_of.get(str(spec["id"]))
                if i is not None and str(serials[i]) == str(spec.get("serial")):
                    resumable.append((spec, i))  # (the same character: not made anew)
        resumed = await self._resume(saved, resumable)
        times["resumed"] = time.time() - t_beat
        self.claimed_saved += len(resumed)
        fresh = [d for d in specs if str(d["id"]) not in resumed]

        async def add(d: dict[str, Any]) -> bool:
            async with gate:
                return await self._add_from_spec(d)

        added = sum(await asyncio.gather(*(add(d) for d in fresh)))
        times["added"] = time.time() - t_beat
        self.claimed += len(resumed) + added
        if specs:
            self._note_takeover(owner, t_beat, len(items), len(specs), len(resumed), added,
                                times)  # fmt: skip
            log.info("shard %s: took over %d characters from shard %r (%d from its snapshot, "
                     "%d from their spec); seconds after its last heartbeat: %s", self.id,
                     len(resumed) + added, owner, len(resumed), added,
                     ", ".join(f"{k} {v:.2f}" for k, v in times.items()))  # fmt: skip

    def _note_takeover(
        self, owner: str, t_beat: float, items: int, won: int, saved: int, added: int,
        times: dict[str, float],
    ) -> None:  # fmt: skip
        """Record a claim pass in :attr:`takeover`; the passes of one stop (the same last
        heartbeat: a claim lost to a stale revision is won by a later pass) add up, each
        stage's time the last pass's (the first's for ``confirmed``)."""
        t = self.takeover
        sec = {k: round(v, 3) for k, v in times.items()}
        if t is not None and t["from"] == owner and t.get("beat") == t_beat:
            sec = {k: (min if k == "confirmed" else max)(v, t["seconds"].get(k, v))
                   for k, v in sec.items()}  # fmt: skip
            items, won = items + t["characters"], won + t["won"]
            saved, added = saved + t["from_snapshot"], added + t["from_spec"]
        self.takeover = {"from": owner, "beat": t_beat, "characters": items, "won": won,
                         "from_snapshot": saved, "from_spec": added, "seconds": sec}  # fmt: skip

    async def _running_blocks(self, owner: str) -> dict[str, dict[str, Any]]:
        """Stopped shard ``owner``'s records of the BML blocks that ran on it (none when
        they cannot be read: said in the log)."""
        try:
            return await asyncio.to_thread(self.store.records, "block", owner)
        except Exception as e:
            log.warning("shard %s: the blocks that ran on shard %s cannot be read (%s: %s); "
                        "they are not ended", self.id, owner, type(e).__name__, e)  # fmt: skip
            return {}

    def _end_blocks(self, owner: str, running: dict[str, dict[str, Any]], cids: set[str]) -> None:
        """End the blocks of ``running`` (``owner``'s records) that ran on ``cids`` as
        interrupted here: ``GET .../bml/{block}`` shows it, and the gateway sessions that
        sent them are told (a warning, then the end). Called before the characters enter
        this shard (no new block on them yet). Their records are then deleted: ``owner``,
        started again, does not end them a second time."""
        st = self.st
        assert st is not None
        mine = {k: d for k, d in running.items() if str(d.get("character")) in cids}
        if not mine:
            return
        n = st.control.interrupted(
            list(mine.values()), f"engine shard {owner} stopped while this block ran; it was "
            "interrupted", self.last_tick or 0, st.clock.now(),
        )  # fmt: skip
        self.interrupted_blocks += n
        log.info("shard %s: %d BML blocks that ran on shard %r ended as interrupted", self.id,
                 n, owner)  # fmt: skip

        async def forget() -> None:
            try:
                await asyncio.to_thread(self.store.forget, "block", list(mine), owner)
            except Exception as e:
                log.warning("shard %s: the records of %d blocks of shard %s stay (%s: %s)",
                            self.id, len(mine), owner, type(e).__name__, e)  # fmt: skip

        self._spawn(forget())

    async def _saved_states(
        self, owner: str, cids: list[str], times: dict[str, float], t0: float
    ) -> dict[str, Any] | None:
        """The engine states of ``cids`` in stopped shard ``owner``'s last snapshot (its
        blob in the object store, read in a worker thread without restoring it:
        ``simulation.characters_in_snapshot``), checked against this shard's engine; None
        when it has no snapshot or the snapshot does not fit. Notes in ``times`` when the
        blob was read and when its states were taken (seconds after ``t0``)."""
        st = self.st
        assert st is not None
        sim = st.sim
        try:
            blob = await asyncio.to_thread(self.store.get_blob, SNAPSHOT_BLOB, owner)
            times["snapshot_read"] = time.time() - t0
        except Exception as e:
            log.warning("shard %s: shard %s's snapshot cannot be read (%s: %s)", self.id, owner,
                        type(e).__name__, e)  # fmt: skip
            return None
        if blob is None:
            return None

        def extract() -> dict[str, Any]:
            batch = characters_in_snapshot(decode_snapshot(blob), cids)
            sim.check_batch(batch)
            return batch

        try:
            out = await asyncio.to_thread(extract)
            times["snapshot_states"] = time.time() - t0
            return out
        except Exception as e:  # (another database or format, a damaged blob)
            log.warning("shard %s: shard %s's snapshot cannot be used (%s: %s); its characters "
                        "start afresh", self.id, owner, type(e).__name__, e)  # fmt: skip
            return None

    async def _claim(self, cid: str, rev: int, value: dict[str, Any]) -> dict[str, Any] | None:
        """The directory entry of ``cid`` (a stopped shard's) by compare-and-swap on
        revision ``rev``: its spec if this shard won it (None: another survivor or its
        owner was first, or it was placed but never created and is dropped)."""
        import nats.js.errors as jse

        spec = value.get("spec")
        key = key_of(cid)
        try:
            if spec is None:  # placed but never created (its shard died first): drop it
                await self.kv_dir.delete(key, last=rev)
                return None
            entry = {"shard": self.id, "spec": spec}
            self._took(cid, await self.kv_dir.update(key, dumps(entry), last=rev), entry)
        except jse.KeyWrongLastSequenceError:
            return None
        return dict(spec)

    async def _add_from_spec(self, spec: dict[str, Any]) -> bool:
        """Add a claimed character afresh from its durable spec (as a create would); one
        still here (the copy this shard keeps stepping for a while after handing it over,
        to a shard that then stopped) is this shard's again, as it is."""
        st = self.st
        if st is not None and str(spec["id"]) in st.roster.records:
            self.moved_out.pop(str(spec["id"]), None)
            return True
        body = {
            "id": spec["id"],
            "name": spec["name"],
            "profile": spec["profile"],
            "emotion": {"evaluation": spec["emotion"][0], "activation": spec["emotion"][1]},
            "position": spec["position"],
            "heading": spec["heading"],
            "lod": spec["lod"],
            "seed": spec.get("seed"),
        }
        status, _h, content = await asgi_request(
            self.app, "POST", "/v1/characters", [("content-type", "application/json")],
            json.dumps(body).encode(),
        )  # fmt: skip
        if status != 201:
            log.error("shard %s: claimed character %r could not be added: %s %s", self.id,
                      spec["id"], status, content[:300])  # fmt: skip
            return False
        return True

    async def _resume(
        self, saved: dict[str, Any] | None, items: list[tuple[dict[str, Any], int]]
    ) -> set[str]:
        """Add claimed characters from their snapshot states (``(spec, row of saved)``
        pairs), ``RESUME_PER_TICK`` at once before a step (``Simulation.import_batch``),
        each then made to say what its record says; the ids added (the others could not
        be: they start from their spec)."""
        out: set[str] = set()
        if saved is None:
            return out
        for i in range(0, len(items), RESUME_PER_TICK):
            out |= await self._resume_some(saved, items[i : i + RESUME_PER_TICK])
        return out

    async def _resume_some(
        self, saved: dict[str, Any], items: list[tuple[dict[str, Any], int]]
    ) -> set[str]:
        st = self.st
        assert st is not None
        ok = []
        for spec_d, row in items:
            try:
                ok.append((spec_d, spec_of(spec_d), row))
            except (KeyError, TypeError, ValueError, IndexError):
                continue
        if not ok:
            return set()
        specs = [spec for _d, spec, _r in ok]

        def reconcile(sim: Any) -> None:
            for spec in specs:
                try:
                    reconcile_character(sim, spec)
                except Exception as e:
                    log.warning("shard %s: resumed character %r kept its snapshot's state "
                                "(%s: %s)", self.id, spec.id, type(e).__name__, e)  # fmt: skip

        # (queued together: the import and the reconciliation run before the same step)
        fut = st.host.import_batch(take(saved, np.array([r for _d, _s, r in ok], np.int64)))
        then = st.host.call(reconcile)
        try:
            indices = await fut
        except Exception as e:  # one that does not fit: each alone, the rest still resume
            then.cancel()
            if len(ok) == 1:
                log.warning("shard %s: character %r cannot resume from its snapshot (%s: %s)",
                            self.id, ok[0][1].id, type(e).__name__, e)  # fmt: skip
                return set()
            out: set[str] = set()
            for spec_d, _spec, row in ok:
                out |= await self._resume_some(saved, [(spec_d, row)])
            return out
        await then
        for (spec_d, spec, _row), index in zip(ok, indices, strict=True):
            st.roster.adopt(CharacterRecord(spec, int(spec_d.get("created_tick", 0)), index))
        return {spec.id for _d, spec, _r in ok}

    # ------------------------------------------------------------------ rebalancing
    async def _rebalance(self) -> None:
        """Every ``REBALANCE_SECONDS``: while this shard holds more than its share of the
        cluster's characters (the directory's count over the alive shards, rounded up), hand
        some, at most ``rebalance_rate`` a second, to the shard that holds the fewest (below
        its share): a new shard fills up gradually, and nothing moves back and forth."""
        while True:
            await asyncio.sleep(REBALANCE_SECONDS)
            if self.rebalance_rate <= 0 or time.monotonic() - self.started < 2 * DEAD_AFTER:
                continue
            try:
                await self._rebalance_pass()
            except Exception:
                log.exception("shard %s: rebalancing failed", self.id)

    async def _rebalance_pass(self) -> None:
        alive = self.alive()
        if len(alive) < 2 or self.st is None:
            return
        counts = {s: max(0, self.owners.get(s, 0)) for s in alive}  # (creates in flight too)
        share = math.ceil(sum(counts.values()) / len(alive))
        per_pass = max(1, round(self.rebalance_rate * REBALANCE_SECONDS))
        budget = min(counts[self.id] - share, per_pass)
        if budget <= 0:
            return
        mine = [c for c in self.st.roster.records if self.owner_of(c) == self.id]
        busy = self.moving | set(self.moved_out) | self._claiming
        t0 = time.monotonic()
        for cid in sorted(mine):
            if budget <= 0 or time.monotonic() - t0 > REBALANCE_SECONDS:
                break
            target = min((s for s in alive if s != self.id), key=lambda s: (counts[s], s))
            if counts[target] >= share:
                break
            if cid in busy:
                continue
            if await self._move(cid, target):
                counts[target] += 1
                counts[self.id] -= 1
                budget -= 1

    async def _move(self, cid: str, target: str) -> bool:
        """Hand ``cid`` to shard ``target`` (see the module docstring); False if it could
        not move now (a gesture plays on it, it changed meanwhile, the target refused)."""
        st = self.st
        assert st is not None
        got = self.directory.get(cid)
        if got is None or got[1].get("spec") is None or got[1].get("shard") != self.id:
            return False
        rev, value = got
        realizer = st.realizer

        def export(sim: Any) -> tuple[dict[str, Any], int] | None:
            if cid not in sim.characters or not sim.movable(cid):
                return None
            if realizer is not None:
                lay = realizer.layers.a
                if realizer.active_blocks(cid) or bool(
                    (lay["used"] & (lay["slot"] == sim.get(cid).slot)).any()
                ):
                    return None  # a gesture plays: later
            return sim.export_character(cid), -1 if self.last_tick is None else self.last_tick

        self.moving.add(cid)
        try:
            out = await st.host.call(export)
            if out is None:
                return False
            arrays, tick = out
            blocks = [[r.block_id, r.tick, r.feedback] for (c, _b), r in st.control.blocks.items()
                      if c == cid and r.done]  # fmt: skip
            payload = msgpack.packb(
                {"id": cid, "rev": rev, "spec": value["spec"], "from": self.id, "tick": tick,
                 "state": encode_state(arrays), "blocks": blocks},
                use_bin_type=True,
            )  # fmt: skip
            self.moved_out[cid] = target  # (the directory may name it before the answer comes)
            try:
                r = await self.nc.request(
                    self.opts.subject("shard", target, "adopt"), payload, timeout=MOVE_TIMEOUT
                )
                ans = loads(r.data)
            except Exception as e:
                ans = {"ok": False, "why": f"{type(e).__name__}: {e}"}
            if ans.get("ok"):
                self.moved += 1
                log.info("shard %s: handed character %r to shard %s", self.id, cid, target)
                return True
            if self.owner_of(cid) != target:
                self.moved_out.pop(cid, None)
            log.info("shard %s: character %r stays (shard %s: %s)", self.id, cid, target,
                     ans.get("why"))  # fmt: skip
            return False
        finally:
            self.moving.discard(cid)

    async def _on_adopt(self, msg: Any) -> None:
        self._spawn(self._adopt(msg))

    async def _adopt(self, msg: Any) -> None:
        try:
            ok, why = await self._take(msgpack.unpackb(msg.data, raw=False))
        except Exception as e:
            log.exception("shard %s: a character handed over could not be taken", self.id)
            ok, why = False, f"{type(e).__name__}: {e}"
        await msg.respond(dumps({"ok": ok, "why": why}))

    async def _take(self, m: dict[str, Any]) -> tuple[bool, str]:
        """Take a character another shard hands over: its state into the engine, then the
        directory entry (compare-and-swap on the revision the sender read) once a tick with
        it has been published; on a lost swap it is removed again."""
        import nats.js.errors as jse

        st = self.st
        assert st is not None
        cid, rev, spec_d, tick = str(m["id"]), int(m["rev"]), dict(m["spec"]), int(m["tick"])
        if cid in st.roster.records:
            return False, "the character is here already"
        if len(st.roster.records) >= st.roster.max_characters:
            return False, "this shard holds its maximum of characters"
        spec = spec_of(spec_d)
        arrays = decode_state(m["state"])

        def advance() -> int:  # (in the tick's thread: the cluster ticks since the export)
            return 0 if self.last_tick is None or tick < 0 else max(0, self.last_tick - tick)

        index = await st.host.import_character(arrays, advance)
        rec = CharacterRecord(spec, int(spec_d.get("created_tick", 0)), index)
        st.roster.adopt(rec)
        for bid, t, feedback in m.get("blocks") or []:
            b = BlockRecord(cid, str(bid), int(t))
            b.feedback = list(feedback)
            b.done = True
            st.control.keep(b)
        self._stepped.clear()
        try:  # a tick with it out first: the gateways then have its row when the entry moves
            await asyncio.wait_for(self._stepped.wait(), MOVE_TIMEOUT / 2)
        except TimeoutError:
            pass
        try:
            entry = {"shard": self.id, "spec": spec_d, "moved_from": m.get("from")}
            self._took(cid, await self.kv_dir.update(key_of(cid), dumps(entry), last=rev), entry)
        except jse.KeyWrongLastSequenceError:
            self._drop(cid)
            st.control.forget_character(cid)
            return False, "the character changed while it was handed over"
        self.adopted += 1
        log.info("shard %s: took character %r from shard %s", self.id, cid, m.get("from"))
        return True, ""


async def _bounded(aw: Any, seconds: float) -> bool:
    """Await ``aw`` for at most ``seconds``; False if it failed or took longer."""
    try:
        await asyncio.wait_for(aw, seconds)
        return True
    except Exception:
        return False


def _signal_event() -> asyncio.Event:
    ev = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, ev.set)
    return ev


def run_shard(
    settings: Settings,
    opts: BusOptions,
    shard_id: str | None,
    rebalance_rate: float = REBALANCE_RATE,
) -> int:
    """``posecast serve --role engine``: run a shard until SIGINT/SIGTERM."""
    try:
        import uvloop

        uvloop.install()
    except ImportError:
        pass
    try:
        asyncio.run(Shard(settings, opts, shard_id, rebalance_rate=rebalance_rate).run())
    except ConnectionError as e:
        print(f"posecast serve: error: {e}", file=sys.stderr)
        return 2
    return 0

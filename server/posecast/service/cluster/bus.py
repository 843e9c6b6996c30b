"""What every process of a cluster shares: how to reach NATS, the subject and bucket names
under one prefix, the keys of the character directory, the clock, and the wire form of one
shard's tick output (msgpack maps of raw little-endian arrays, split in parts).

Subjects (``P`` is the prefix, default ``posecast``):

==============================  ===========================================================
``P.tick.<shard>.i.<token>``    a shard's tick output for the gateways that want the same
                                (:func:`interest_token`), one message per part: published
                                once, whatever the number of such gateways (nats-server
                                copies it to each)
``P.tick.<shard>.<gateway>``    the same for one gateway of a version without a token
                                (``P.tick.<shard>``: without interest)
``P.shard.<shard>.http``        request-reply: an HTTP request for the shard's API
``P.shard.<shard>.socket``      a control-socket message (BML, emotion) for the shard
``P.shard.<shard>.table``       request-reply: the shard's whole character table
``P.gw.<gateway>.s.<session>``  a shard's answers and feedback for one gateway session
``P.want``                      each gateway's wishes, every ``HEARTBEAT_SECONDS`` and when
                                they change: whether one of its subscriptions takes the face
                                channel, or needs float rotations, and its interest (below)
==============================  ===========================================================

**Interest.** A gateway's wish also says which characters its subscribers select
(:func:`interest_of`): ``"all"``, or the union of the ids and the areas (regions, boxes)
they name. A shard publishes to each live gateway (one whose wish is less than
``DEAD_AFTER`` s old) only the rows it wants (:func:`interest_mask`: an id named, or a
root within an area widened by ``AREA_MARGIN``), with the face and float rotations only
if it wants them; gateways that want the same get the same bytes, encoded and published
once, on the subject of their wish's token. Each wish carries a sequence number that
grows with every change; a shard echoes the latest of each gateway it published the tick
for in its part 0, and a gateway holds a new subscription's frames until every shard of
the tick has echoed the wish that holds it (so a subscriber's first frame has all it
selected, as from one process). A gateway whose wish changes subscribes to the new
token's subject before it tells the shards, and leaves the old one once every shard has
echoed the new wish; meanwhile it takes a tick's parts from the subject whose part 0
echoes it (the old subject may still carry that tick for other gateways).

What a tick part carries per character: its shard table index (int64, 8 bytes), root
position (3 float32, 12), rotations as the protocol's q16 smallest-three words (25 joints x
3 uint16, 150; ``posecast_protocol.quaternions.pack_wxyz``, the codec of q16 frames) and
the valid flag (1): 171 bytes. Only to a gateway that wants them (``P.want``; a shard
drops a gateway's wish ``DEAD_AFTER`` seconds after its last one): the face as the
protocol quantizes it (52 u8 weights and 2 x 2 i8 eye angles, 56 bytes: a gateway's face
channel is byte for byte one process's; its VMC senders get the weights in steps of
1/255), and the engine's float32 rotations (25 x 4 float32, 400) for f32 and pca frames
and world positions, which are then exactly the single process's. When a shard's part of
a tick lacks them (a shard that did not know the wish yet), a gateway decodes its float
rotations from the q16 words (each component within 1.5 / (16383 * sqrt 2) = 6.5e-5 of
the engine's, up to the sign of the whole quaternion: three are rounded to half a step,
the largest is recomputed).

JetStream buckets: ``P-directory`` (KV: character -> owning shard and durable spec),
``P-shards`` (KV: each shard's heartbeat), ``P-cluster`` (KV: the clock's epoch and
rate, the id counter), ``P-state`` (KV: each shard's other records), ``P-blobs`` (object
store: each shard's engine snapshot).
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import logging
import math
import re
import ssl
import time
from collections.abc import Awaitable, Callable, Iterable
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np
from numpy.typing import NDArray

from posecast_protocol.face import EYE_STEP

#: Largest part of a tick message we publish, as a fraction of the server's max_payload
#: (the rest is headroom for the map's keys and the subject).
PART_FRACTION = 0.9
#: Seconds without a heartbeat after which a shard is taken for dead.
DEAD_AFTER = 1.5
#: Bytes nats-py reads from its socket at once and buffers before it pauses reading (its
#: default is 32 KiB): a tick part of up to ~0.9 MB then comes in a few reads rather than
#: some 27 turns of a busy event loop (``posecast bench bus`` measures both).
READ_BUFFER_BYTES = 1 << 20
#: Seconds a process tries to reach NATS at its start before it gives up.
CONNECT_SECONDS = 15.0
#: Seconds between a process's pings of NATS, and how many may go unanswered before it
#: takes its connection for dead and opens another (nats-py's defaults, 120 s and 2, leave
#: a connection silenced by a network partition to TCP's retransmission back-off; a new
#: one works at once: a shard cut off for 15 s was alive again 0.2 s after its network
#: came back, 1.1 s with the defaults, ``tests/service/test_cluster_network.py``).
PING_SECONDS = 2.0
MAX_PINGS_OUT = 2
#: Seconds between two heartbeats of a shard.
HEARTBEAT_SECONDS = 0.3
#: Seconds without a heartbeat of its own taken by NATS after which a shard counts the
#: silence as its own (it may be the one cut off): it judges nobody dead meanwhile, and
#: once its heartbeats get through again it times the others' silence from then.
BEATS_LATE = 3 * HEARTBEAT_SECONDS
#: After a silence of its own of B seconds, a shard judges nobody dead for
#: ``DEAD_AFTER + min(B, BREAK_GRACE_MAX)`` s: the others were likely silenced as long, and
#: a connection silenced for B s can be left by TCP's retransmission back-off up to about B s
#: more after the network returns, until the pings open a new one (at most
#: ``PING_SECONDS * (MAX_PINGS_OUT + 1)`` s into the silence). With ``DEAD_AFTER`` alone, one
#: shard back 0.5 s after NATS returned took every character of another that was back 3 s
#: after (``tests/service/test_cluster_network.py``, NATS cut off for 4 s, once in CI).
BREAK_GRACE_MAX = PING_SECONDS * (MAX_PINGS_OUT + 1)
#: Above this many ids (or areas) selected on a gateway, its interest is "all".
MAX_INTEREST_IDS = 4096
MAX_INTEREST_AREAS = 256
#: Metres an area of interest is widened by at the shard (the gateway selects exactly).
AREA_MARGIN = 0.5

log = logging.getLogger("posecast.cluster")

_PREFIX_RE = re.compile(r"^[A-Za-z0-9_-]{1,32}$")
_SHARD_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def check_prefix(prefix: str) -> str:
    if not _PREFIX_RE.match(prefix):
        raise ValueError(f"--nats-prefix must be 1-32 letters, digits, - or _ (got {prefix!r})")
    return prefix


def check_gateway_id(gateway: str) -> str:
    """A gateway id as it goes in subjects (ValueError if it cannot)."""
    if not _SHARD_RE.match(gateway):
        raise ValueError(f"a gateway id must be 1-64 letters, digits, - or _ (got {gateway!r})")
    return gateway


_TOKEN_RE = re.compile(r"^[0-9a-f]{24}$")


def interest_token(face: bool, f32: bool, sel: Any) -> str:
    """The subject token of a wish (face channel, float rotations, interest as
    :func:`interest_of` makes it): 24 hex digits of the SHA-256 of its canonical JSON, the
    same for every gateway that wants the same."""
    blob = json.dumps([bool(face), bool(f32), sel], sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:24]


def check_token(token: Any) -> str:
    """A wish's token as :func:`interest_token` makes it (ValueError if it is not one)."""
    if not isinstance(token, str) or not _TOKEN_RE.match(token):
        raise ValueError(f"a wish's token must be 24 hex digits (got {token!r})")
    return token


def check_shard_id(shard: str) -> str:
    if not _SHARD_RE.match(shard):
        raise ValueError(f"--shard-id must be 1-64 letters, digits, - or _ (got {shard!r})")
    return shard


@dataclass(frozen=True)
class BusOptions:
    """How to reach NATS and where in it this cluster lives.

    Attributes:
        url: one server URL or several, comma-separated (``nats://``, ``tls://``).
        creds: a NATS credentials file (JWT and NKey seed), or None.
        prefix: first token of every subject and bucket name.
        tls_ca: a CA file to verify the server with (``tls://`` URLs), or None.
    """

    url: str
    creds: str | None = None
    prefix: str = "posecast"
    tls_ca: str | None = None

    def subject(self, *tokens: str) -> str:
        return ".".join((self.prefix, *tokens))

    def bucket(self, name: str) -> str:
        return f"{self.prefix}-{name}"

    async def connect(self, name: str, **options: Any) -> Any:
        """A nats-py client connected with these options (``name`` shows in the server's
        monitoring), reconnecting for ever."""
        import nats
        import nats.aio.client

        # (a module constant of nats-py, read at each connection and each read)
        nats.aio.client.DEFAULT_BUFFER_SIZE = max(
            nats.aio.client.DEFAULT_BUFFER_SIZE,
            READ_BUFFER_BYTES,
        )
        last: list[BaseException] = []
        refused = asyncio.Event()  # the server said no to our credentials: do not retry
        passed_cb = options.pop("error_cb", None)

        async def error_cb(e: BaseException) -> None:  # (kept for a failed first connection)
            if not refused.is_set():  # (a refusal outranks the resets that follow it)
                last[:] = [e]
            if _is_refusal(e) and len(kw["servers"]) == 1:  # (another server may say yes)
                refused.set()
            if passed_cb is not None:
                await passed_cb(e)

        kw: dict[str, Any] = {
            "servers": [u.strip() for u in self.url.split(",") if u.strip()],
            "name": name,
            "max_reconnect_attempts": -1,
            "reconnect_time_wait": 0.5,
            "allow_reconnect": True,
            "ping_interval": PING_SECONDS,
            "max_outstanding_pings": MAX_PINGS_OUT,
            "error_cb": error_cb,
            **options,
        }
        if self.creds:
            try:
                import nkeys  # noqa: F401  (nats-py signs the server's nonce with it)
            except ImportError:
                raise ConnectionError(
                    "--nats-creds needs the nkeys package: pip install 'posecast[cluster]'"
                ) from None
            kw["user_credentials"] = self.creds
        if self.tls_ca or any(u.strip().startswith("tls://") for u in self.url.split(",")):
            ctx = ssl.create_default_context(cafile=self.tls_ca)
            kw["tls"] = ctx
        # nats-py retries the first connection for ever, as every later one: stop after
        # CONNECT_SECONDS, or at once when the server refuses the credentials
        connecting = asyncio.ensure_future(nats.connect(**kw))
        told = asyncio.ensure_future(refused.wait())
        gave_up = True
        try:
            await asyncio.wait((connecting, told), timeout=CONNECT_SECONDS,
                               return_when=asyncio.FIRST_COMPLETED)  # fmt: skip
            gave_up = not connecting.done()
        finally:
            told.cancel()
            if gave_up:  # (given up, or our caller cancelled)
                connecting.cancel()
        if not gave_up:
            return connecting.result()
        with contextlib.suppress(asyncio.CancelledError):
            late = await connecting  # (connected as it was cancelled: not ours to keep)
            await late.close()
        why = f"; last error: {type(last[0]).__name__}: {last[0]}" if last else ""
        if refused.is_set():
            raise ConnectionError(f"NATS at {self.url} refused the connection{why}")
        raise ConnectionError(
            f"NATS at {self.url} cannot be reached (tried for {CONNECT_SECONDS:g} s{why})"
        )


def _is_refusal(e: BaseException) -> bool:
    """Whether a connection error is the server refusing who we are (no retry mends it)."""
    import nats.errors

    text = str(e).lower()
    return isinstance(e, nats.errors.AuthorizationError) or "authorization" in text


async def buckets(js: Any, opts: BusOptions) -> dict[str, Any]:
    """The cluster's KV buckets and object store, created when missing (file storage)."""
    from nats.js.api import KeyValueConfig, ObjectStoreConfig, StorageType

    out: dict[str, Any] = {}
    names = ("directory", "shards", "cluster", "state", "points")
    for name, history in ((n, 1) for n in names):
        bucket = opts.bucket(name)
        try:
            out[name] = await js.key_value(bucket)
        except Exception:
            out[name] = await js.create_key_value(
                KeyValueConfig(bucket=bucket, history=history, storage=StorageType.FILE)
            )
    bucket = opts.bucket("blobs")
    try:
        out["blobs"] = await js.object_store(bucket)
    except Exception:
        out["blobs"] = await js.create_object_store(
            bucket, ObjectStoreConfig(bucket=bucket, storage=StorageType.FILE)
        )
    return out


# ---------------------------------------------------------------------- keys
def key_of(char_id: str) -> str:
    """The directory key of a character id (ids may hold ``:`` and ``.``, which KV keys
    cannot or should not: they become ``=3A`` and ``=2E``)."""
    return char_id.replace(":", "=3A").replace(".", "=2E")


def id_of(key: str) -> str:
    return key.replace("=2E", ".").replace("=3A", ":")


def dumps(value: Any) -> bytes:
    return json.dumps(value, allow_nan=False, separators=(",", ":"), sort_keys=True).encode()


def loads(data: bytes) -> Any:
    return json.loads(data)


# ---------------------------------------------------------------------- the clock
@dataclass(frozen=True)
class ClusterClock:
    """One clock for every shard: tick ``n`` is due at ``epoch + n / rate`` (Unix
    seconds; the machines' clocks are assumed NTP-synchronized)."""

    epoch: float
    rate: float

    def tick_at(self, t: float) -> int:
        """``floor((t - epoch) * rate)``: the tick due last at time ``t``."""
        return math.floor((t - self.epoch) * self.rate + 1e-9)

    def time_of(self, tick: int) -> float:
        return self.epoch + tick / self.rate


async def cluster_clock(kv: Any, rate: float) -> ClusterClock:
    """The clock in the ``cluster`` bucket, written by the first process to ask (its own
    time and ``rate``; later processes read it: a process started with another
    ``--tick-rate`` follows the cluster's)."""
    import nats.js.errors as jse

    try:
        await kv.create("clock", dumps({"epoch": time.time(), "rate": rate}))
    except jse.KeyWrongLastSequenceError:
        pass
    d = loads((await kv.get("clock")).value)
    epoch, r = float(d["epoch"]), float(d["rate"])
    if not (math.isfinite(epoch) and math.isfinite(r) and 1.0 <= r <= 120.0):
        raise ValueError(f"the cluster clock in NATS is not valid: {d!r}")
    return ClusterClock(epoch, r)


async def join(
    opts: BusOptions,
    name: str,
    rate: float,
    reconnected_cb: Callable[[], Awaitable[None]],
    disconnected_cb: Callable[[], Awaitable[None]],
) -> tuple[Any, dict[str, Any], ClusterClock]:
    """What a shard or gateway does first: connect to NATS as ``name`` (the callbacks run
    after each reconnection and disconnection), open the buckets (:func:`buckets`) and
    read the clock (:func:`cluster_clock`, ``rate`` if this process is the first).
    Returns ``(client, buckets, clock)``."""
    nc = await opts.connect(name, reconnected_cb=reconnected_cb, disconnected_cb=disconnected_cb)
    js = nc.jetstream(timeout=10.0)
    b = await buckets(js, opts)
    return nc, b, await cluster_clock(b["cluster"], rate)


# ---------------------------------------------------------------------- tick parts
_ARRAYS = ("indices", "root_pos", "rotations_q16", "rotations", "face_weights", "eyes", "valid")
_DTYPES = {
    "indices": np.int64,
    "root_pos": np.float32,
    "rotations_q16": np.uint16,
    "rotations": np.float32,
    "face_weights": np.float32,  # (read from a shard of a version without face_u8)
    "eyes": np.float32,
    "valid": np.bool_,
    "face_u8": np.uint8,
    "eyes_i8": np.int8,
}
#: The face as it travels on the bus: the protocol's own quantization (u8 weights, i8 eye
#: angles in steps of ``EYE_STEP``), so that a gateway's frames carry the very bytes one
#: process sends; a part holds ``face_u8`` and ``eyes_i8``, decoded to float32 again.
_FACE_ON_BUS = {"face_weights": "face_u8", "eyes": "eyes_i8"}
_FACE_STEP = {"face_u8": np.float32(1.0 / 255.0), "eyes_i8": np.float32(EYE_STEP)}


def _quantize_face(k: str, v: NDArray[Any]) -> NDArray[Any]:
    """``face_weights`` (n, 52) in [0, 1] -> u8 of ``v * 255``; ``eyes`` (n, 2, 2)
    radians -> i8 steps of ``EYE_STEP`` (as ``posecast_protocol.encode_frame`` does; a
    value that is not finite, of a row fault isolation blanked, is 0)."""
    f: NDArray[np.float32] = np.nan_to_num(
        np.asarray(v, np.float32), nan=0.0, posinf=0.0, neginf=0.0
    )
    if k == "face_weights":
        q = np.rint(np.clip(f, 0.0, 1.0) * 255.0)
        return np.asarray(q, np.uint8)
    q = np.clip(np.rint(f / EYE_STEP), -127, 127)
    return np.asarray(q, np.int8)


@dataclass(frozen=True, eq=False)
class Part:
    """One part of one shard's tick output (rows ``[first, first + n)`` of its arrays).

    Attributes:
        shard: the shard's id; ``gen``: its process generation (a restarted shard of the
            same id has another one).
        tick: the cluster tick; ``stamp``: its scheduled time, Unix seconds.
        part, parts: this part's number and how many the tick has.
        table_version: the shard's table version that ``indices`` refer to.
        delta: the shard's table change of this tick (``version``, ``added`` as
            ``[index, id, name]`` rows, ``removed`` indices), on part 0 only, or None.
        arrays: ``indices`` (n,) int64 shard table indices, ``root_pos`` (n, 3) float32
            metres, ``rotations_q16`` (n, J, 3) uint16 q16 words of the rotations, and
            when the shard sends them ``rotations`` (n, J, 4) float32 w, x, y, z,
            ``face_weights`` (n, 52) float32, ``eyes`` (n, 2, 2) float32 radians,
            ``valid`` (n,) bool.
        step_seconds: the shard's engine step, seconds.
        published: when the shard encoded the tick's parts, Unix seconds (its lateness,
            step and hand-over after ``stamp``).
        echo: on part 0, each gateway's latest interest sequence number that the shard
            had applied to this tick's rows (None: from a shard that publishes every row).
    """

    shard: str
    gen: str
    tick: int
    stamp: float
    part: int
    parts: int
    table_version: int
    delta: dict[str, Any] | None
    arrays: dict[str, NDArray[Any]]
    step_seconds: float
    published: float
    echo: dict[str, int] | None = None


def interest_of(selections: Iterable[Any]) -> Any:
    """A gateway's interest from its subscriptions' selections (``"all"``, a tuple of ids,
    a ``Region`` or a ``Box``): ``"all"`` when one of them is (or there are more than
    ``MAX_INTEREST_IDS`` ids or ``MAX_INTEREST_AREAS`` areas), else ``{"ids": sorted ids,
    "areas": [["r", x, z, radius] | ["b", min_x, min_z, max_x, max_z], ...]}`` (metres)."""
    ids: set[str] = set()
    areas: set[tuple[Any, ...]] = set()
    for sel in selections:
        if sel == "all":
            return "all"
        if isinstance(sel, tuple):
            ids.update(sel)
        elif hasattr(sel, "radius"):
            areas.add(("r", float(sel.x), float(sel.z), float(sel.radius)))
        else:
            areas.add(("b", float(sel.min_x), float(sel.min_z), float(sel.max_x), float(sel.max_z)))
    if len(ids) > MAX_INTEREST_IDS or len(areas) > MAX_INTEREST_AREAS:
        return "all"
    return {"ids": sorted(ids), "areas": [list(a) for a in sorted(areas)]}


def check_interest(sel: Any) -> Any:
    """A wish's interest as :func:`interest_of` makes it (ValueError if it is not one;
    every number finite)."""
    if sel == "all":
        return sel
    if not isinstance(sel, dict) or set(sel) != {"ids", "areas"}:
        raise ValueError("an interest is 'all' or {ids, areas}")
    ids, areas = sel["ids"], sel["areas"]
    if not isinstance(ids, list) or not all(isinstance(c, str) for c in ids):
        raise ValueError("interest ids must be a list of strings")
    if not isinstance(areas, list):
        raise ValueError("interest areas must be a list")
    if len(ids) > MAX_INTEREST_IDS or len(areas) > MAX_INTEREST_AREAS:
        raise ValueError("an interest names more ids or areas than a gateway sends")
    for a in areas:
        kind = a[0] if isinstance(a, list) and a and isinstance(a[0], str) else ""
        if {"r": 4, "b": 5}.get(kind) != len(a):
            raise ValueError(f"not an area of interest: {a!r}")
        if not all(isinstance(v, int | float) and math.isfinite(v) for v in a[1:]):
            raise ValueError(f"an area of interest with a number that is not finite: {a!r}")
    return sel


def interest_indices(sel: Any, index_of: Callable[[str], int | None]) -> NDArray[np.int64] | None:
    """The table indices of the characters that interest ``sel`` names by id, on a shard
    whose ``index_of`` gives a character's index there (None: another shard's); None
    when ``sel`` is ``"all"``."""
    if sel == "all":
        return None
    wanted = [i for i in map(index_of, sel["ids"]) if i is not None]
    return np.unique(np.asarray(wanted, dtype=np.int64))


def interest_mask(
    sel: Any,
    indices: NDArray[np.int64],
    root_pos: NDArray[np.float32],
    wanted: NDArray[np.int64],
) -> NDArray[np.bool_]:
    """The rows of a shard's tick that interest ``sel`` (not ``"all"``) selects, as a mask
    over its ``indices`` (n,) int64 table indices and ``root_pos`` (n, 3) float32 metres:
    those of ``wanted`` (:func:`interest_indices`), and those whose root is in one of its
    areas, widened by ``AREA_MARGIN``."""
    want = np.isin(indices, wanted) if wanted.size else np.zeros(indices.shape[0], np.bool_)
    if sel["areas"]:
        x = root_pos[:, 0].astype(np.float64)
        z = root_pos[:, 2].astype(np.float64)
        m = AREA_MARGIN
        for a in sel["areas"]:
            if a[0] == "r":
                want |= (x - a[1]) ** 2 + (z - a[2]) ** 2 <= (a[3] + m) ** 2
            else:
                want |= (x >= a[1] - m) & (x <= a[3] + m) & (z >= a[2] - m) & (z <= a[4] + m)
    return want


def encode_parts(
    shard: str,
    gen: str,
    tick: int,
    stamp: float,
    table_version: int,
    delta: dict[str, Any] | None,
    arrays: dict[str, NDArray[Any] | None],
    step_seconds: float,
    max_bytes: int,
    published: float | None = None,
    echo: dict[str, int] | None = None,
) -> list[bytes]:
    """One shard's tick as messages of at most ``max_bytes`` (rows split evenly; at least
    one part, even with no rows); ``published`` (Unix seconds) defaults to now; ``echo``:
    each gateway's latest interest sequence number, on part 0."""
    published = time.time() if published is None else published
    present: dict[str, NDArray[Any]] = {
        _FACE_ON_BUS[k] if k in _FACE_ON_BUS else k: (
            _quantize_face(k, v) if k in _FACE_ON_BUS else np.ascontiguousarray(v, _DTYPES[k])
        )
        for k, v in arrays.items()
        if v is not None
    }
    n = int(present["indices"].shape[0])
    row_bytes = sum(a[:1].nbytes if a.shape[0] else a.dtype.itemsize for a in present.values())
    per = max(1, int(max_bytes * PART_FRACTION - 4096) // max(1, row_bytes))
    parts = max(1, math.ceil(n / per))
    out = []
    for p in range(parts):
        lo, hi = p * per, min(n, (p + 1) * per)
        msg = {
            "s": shard,
            "g": gen,
            "t": tick,
            "ts": stamp,
            "p": p,
            "np": parts,
            "v": table_version,
            "d": delta if p == 0 else None,
            "w": echo if p == 0 else None,
            "st": step_seconds,
            "pt": published,
            "a": {k: [a.shape[1:], a[lo:hi].tobytes()] for k, a in present.items()},
        }
        out.append(msgpack.packb(msg, use_bin_type=True))
    return out


def _echo(w: Any) -> dict[str, int] | None:
    if w is None:
        return None
    if not isinstance(w, dict):
        raise ValueError("a part's interest echo must be a map")
    if not all(type(v) is int for v in w.values()):
        raise ValueError("a part's interest echo maps gateways to integers")
    return {str(k): v for k, v in w.items()}


def decode_part(data: bytes) -> Part:
    """A part from its message (ValueError if it is not one)."""
    try:
        m = msgpack.unpackb(data, raw=False)
        arrays: dict[str, NDArray[Any]] = {}
        for k, (shape, raw) in m["a"].items():
            if k not in _DTYPES:
                continue
            flat: NDArray[Any] = np.frombuffer(raw, dtype=_DTYPES[k])
            a = flat.reshape((-1, *[int(s) for s in shape]))
            if k in _FACE_STEP:  # (the face, quantized on the bus: float32 again)
                k, a = ("face_weights" if k == "face_u8" else "eyes"), a * _FACE_STEP[k]
            arrays[k] = a
        return Part(
            str(m["s"]),
            str(m["g"]),
            int(m["t"]),
            float(m["ts"]),
            int(m["p"]),
            int(m["np"]),
            int(m["v"]),
            m["d"],
            arrays,
            float(m["st"]),
            float(m["pt"]),
            _echo(m.get("w")),
        )
    except (KeyError, TypeError, ValueError, AttributeError, OverflowError,
            msgpack.UnpackException) as e:  # fmt: skip
        raise ValueError(f"not a tick part: {e}") from None


async def watch_kv(
    kv: Any,
    on_snapshot: Callable[[dict[str, Any]], None],
    on_update: Callable[[str, Any | None, int], None],
    restart: asyncio.Event,
) -> None:
    """Mirror a KV bucket for ever: ``on_snapshot({key: (value, revision)})`` with every
    live entry when a watch starts, then ``on_update(key, value or None for a delete,
    revision)`` per change. The watch starts again when ``restart`` is set (after a
    reconnection to NATS, whose restart may end a watch without a word)."""
    while True:
        restart.clear()
        try:
            w = await kv.watchall()
        except Exception as e:
            log.warning("watch of %s: %s; trying again", getattr(kv, "_name", "?"), e)
            await asyncio.sleep(0.5)
            continue
        try:
            snapshot: dict[str, Any] = {}
            got: asyncio.Task[Any] | None = None
            initial = True
            while not restart.is_set():
                got = asyncio.ensure_future(w.updates(timeout=3600.0))
                stop = asyncio.ensure_future(restart.wait())
                done, _ = await asyncio.wait({got, stop}, return_when=asyncio.FIRST_COMPLETED)
                stop.cancel()
                if got not in done:
                    got.cancel()
                    break
                entry = got.result()
                if entry is None:
                    if initial:
                        initial = False
                        on_snapshot(snapshot)
                    continue
                deleted = entry.operation in ("DEL", "PURGE") or not entry.value
                value = None if deleted else loads(entry.value)
                if initial:
                    if deleted:
                        snapshot.pop(entry.key, None)
                    else:
                        snapshot[entry.key] = (value, entry.revision)
                    if entry.delta == 0:
                        initial = False
                        on_snapshot(snapshot)
                else:
                    on_update(entry.key, value, entry.revision)
        except asyncio.CancelledError:
            raise
        except Exception as e:
            log.warning("watch of %s ended: %s; starting again", getattr(kv, "_name", "?"), e)
            await asyncio.sleep(0.2)
        finally:
            try:
                await w.stop()
            except Exception:
                pass

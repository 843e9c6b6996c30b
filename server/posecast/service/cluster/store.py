"""The :class:`~posecast.service.store.StateStore` of an engine shard, on JetStream.

``character`` records are the shard's entries of the character directory (bucket
``P-directory``, key :func:`~.bus.key_of` of the id, value ``{"shard", "spec"}``), written
with compare-and-swap: a shard only ever writes an entry it owns (the revision it read is
the one it replaces), so a shard that lost a character to another (failover) cannot write
it back. Other kinds go to bucket ``P-state`` under ``<shard>.<kind>.<hex of key>``; blobs
(the engine snapshot) to the object store ``P-blobs`` as ``<shard>/<name>``.

The store runs its own NATS connection on a private event loop in a thread. Reads and blobs
are synchronous (each call waits for its round trip, ~0.2-1 ms on loopback; the service
calls them at start and from its snapshot thread). Record writes (``put``, ``delete``) are
**written behind**: the call queues the write and returns at once, so a burst of creates
or emotion changes never holds the shard's event loop for round trips. The writes of one
key are made in order and coalesce while queued (the newest value wins); writes of
different keys run concurrently. :meth:`NatsStore.barrier` is a future that is done once
every write queued before it has been made; a shard awaits it before it answers a request
(so an answer still means its change is stored), and reads and :meth:`NatsStore.close`
wait for the queue first. A write that fails for NATS (a timeout, a reconnection) is
retried until it succeeds or a newer write of its key replaces it; one refused for
placement (:class:`PlacementLost`: another shard owns the character now) is dropped.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import threading
import time
from collections.abc import Callable, Coroutine, Mapping
from typing import Any, TypeVar

from ..store import StoreError
from .bus import BEATS_LATE, BusOptions, buckets, dumps, id_of, key_of, loads

T = TypeVar("T")

log = logging.getLogger("posecast.cluster.store")

#: A blob's chunks, as a fraction of the server's payload limit (headroom for headers).
BLOB_CHUNK_FRACTION = 0.9
#: Seconds one store call waits for NATS before it fails.
CALL_TIMEOUT = 10.0
#: Record writes in flight at once (different keys).
WRITES_IN_FLIGHT = 64
#: Seconds before a write that failed for NATS is tried again (doubling up to 2 s).
RETRY_SECONDS = 0.05

#: A queued record write: ("put", value) or ("delete", None).
_Op = tuple[str, dict[str, Any] | None]
#: A barrier: the generation it waits for per (kind, key), and its future.
_Barrier = tuple[dict[tuple[str, str], int], concurrent.futures.Future[None]]


class PlacementLost(StoreError):
    """The directory says another shard owns the character now (failover): this shard
    must not write it."""


class NatsStore:
    """Records and blobs of shard ``shard`` in JetStream (see the module docstring)."""

    durable = True

    def __init__(self, opts: BusOptions, shard: str) -> None:
        self.opts = opts
        self.shard = shard
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(
            target=self._loop.run_forever, name="posecast-store", daemon=True
        )
        # the write-behind queue (touched on the store's loop only): per (kind, key) the
        # newest op not yet started, the keys being written, each key's generation (ops
        # queued so far), and the barriers waiting (the generation each needs per key)
        self._queued: dict[tuple[str, str], _Op] = {}
        self._writing: set[tuple[str, str]] = set()
        self._gen: dict[tuple[str, str], int] = {}
        self._barriers: list[
            tuple[dict[tuple[str, str], int], concurrent.futures.Future[None]]
        ] = []
        #: Writes dropped (refused for placement) and retried (NATS), since the start.
        self.dropped = 0
        self.retried = 0
        #: Monotonic time of the last heartbeat NATS took (acknowledged), and the last
        #: break in them (the last taken before it, the first after), if any: read from
        #: the shard's loop, written here (each a single assignment).
        self.beat_taken = time.monotonic()
        self.beat_break: tuple[float, float] | None = None
        self._thread.start()
        try:
            self._call(self._open())
        except Exception as e:
            self._stop_loop()
            raise StoreError(f"NATS at {opts.url}: {type(e).__name__}: {e}") from None

    async def _open(self) -> None:
        self._nc = await self.opts.connect(f"posecast-store-{self.shard}")
        self._js = self._nc.jetstream(timeout=CALL_TIMEOUT)
        b = await buckets(self._js, self.opts)
        self._dir, self._state, self._blobs = b["directory"], b["state"], b["blobs"]
        self._shards = b["shards"]
        self._beating: asyncio.Task[None] | None = None

    def heartbeat(self, payload: Callable[[], bytes], seconds: float) -> None:
        """Put ``payload()`` as this shard's heartbeat now and every ``seconds``, from the
        store's thread, until :meth:`close`."""
        first = payload()
        self._call(self._shards.put(self.shard, first))
        self.beat_taken = time.monotonic()

        async def beat() -> None:
            while True:
                await asyncio.sleep(seconds)
                try:
                    await self._shards.put(self.shard, payload())
                    now = time.monotonic()
                    if now - self.beat_taken > BEATS_LATE:
                        self.beat_break = (self.beat_taken, now)
                    self.beat_taken = now
                except asyncio.CancelledError:
                    raise
                except Exception as e:  # NATS reconnecting: the next one
                    log.warning("shard %s: heartbeat failed: %s", self.shard, e)

        def start() -> None:
            self._beating = self._loop.create_task(beat())

        self._loop.call_soon_threadsafe(start)

    def _call(self, coro: Coroutine[Any, Any, T]) -> T:
        fut = asyncio.run_coroutine_threadsafe(coro, self._loop)
        return fut.result(CALL_TIMEOUT + 1.0)

    # ------------------------------------------------------------------ records
    def _state_key(self, kind: str, key: str, shard: str | None = None) -> str:
        return f"{shard or self.shard}.{kind}.{key.encode().hex() or '-'}"

    def put(self, kind: str, key: str, value: Mapping[str, Any]) -> None:
        """Queue the write of record ``(kind, key)`` (returns at once; see the module)."""
        self._loop.call_soon_threadsafe(self._enqueue, kind, key, ("put", dict(value)))

    def delete(self, kind: str, key: str) -> None:
        """Queue the deletion of record ``(kind, key)`` (returns at once)."""
        self._loop.call_soon_threadsafe(self._enqueue, kind, key, ("delete", None))

    def barrier(self) -> concurrent.futures.Future[None]:
        """A future done once every write queued before this call has been made (or
        dropped for placement); await it with :func:`asyncio.wrap_future`."""
        fut: concurrent.futures.Future[None] = concurrent.futures.Future()
        self._loop.call_soon_threadsafe(self._add_barrier, fut)
        return fut

    def flush(self) -> None:
        """Wait until every write queued so far has been made."""
        self.barrier().result(CALL_TIMEOUT + 1.0)

    def pending(self) -> int:
        """Record writes queued or in flight (approximate from another thread)."""
        return len(self._queued) + len(self._writing)

    # (the store's loop from here on)
    def _enqueue(self, kind: str, key: str, op: _Op) -> None:
        k = (kind, key)
        self._gen[k] = self._gen.get(k, 0) + 1
        self._queued[k] = op  # (a queued op of the key is replaced: the newest wins)
        self._start()

    def _add_barrier(self, fut: concurrent.futures.Future[None]) -> None:
        wait = {k: self._gen[k] for k in (*self._queued, *self._writing)}
        if wait:
            self._barriers.append((wait, fut))
        elif not fut.done():
            fut.set_result(None)

    def _start(self) -> None:
        for k in list(self._queued):
            if len(self._writing) >= WRITES_IN_FLIGHT:
                return
            if k in self._writing:
                continue  # (its write in flight first: one key's writes stay in order)
            op = self._queued.pop(k)
            self._writing.add(k)
            self._loop.create_task(self._write(k, op, self._gen[k]))

    async def _write(self, k: tuple[str, str], op: _Op, gen: int) -> None:
        kind, key = k
        delay = RETRY_SECONDS
        superseded = False
        while True:
            try:
                if kind == "character":
                    if op[0] == "put":
                        assert op[1] is not None
                        await self._put_character(key, op[1])
                    else:
                        await self._delete_character(key)
                elif op[0] == "put":
                    await self._state.put(self._state_key(kind, key), dumps(op[1]))
                else:
                    await self._state.delete(self._state_key(kind, key))
                break
            except PlacementLost as e:
                self.dropped += 1
                log.info("shard %s: a write dropped: %s", self.shard, e)
                break
            except Exception as e:
                if k in self._queued:  # a newer write of the key replaces this one
                    superseded = True
                    break
                self.retried += 1
                log.warning("shard %s: writing %s %r failed (%s: %s); again in %.2f s",
                            self.shard, kind, key, type(e).__name__, e, delay)  # fmt: skip
                await asyncio.sleep(delay)
                delay = min(2.0, 2 * delay)
        self._writing.discard(k)
        if not superseded:  # (else the newer write settles the barriers waiting on it)
            if k not in self._queued:  # (no write of it left: forget its counter)
                self._gen.pop(k, None)
            self._settle(k, gen)
        self._start()

    def _settle(self, k: tuple[str, str], gen: int) -> None:
        keep = []
        for wait, fut in self._barriers:
            if wait.get(k, gen + 1) <= gen:
                del wait[k]
            if wait:
                keep.append((wait, fut))
            elif not fut.done():
                fut.set_result(None)
        self._barriers = keep

    async def _put_character(self, char_id: str, spec: dict[str, Any]) -> None:
        import nats.js.errors as jse

        key = key_of(char_id)
        try:
            entry = await self._dir.get(key)
        except jse.KeyNotFoundError:  # (deleted keys too)
            await self._dir.create(key, dumps({"shard": self.shard, "spec": spec}))
            return
        owner = loads(entry.value).get("shard")
        if owner != self.shard:
            raise PlacementLost(f"character {char_id!r} is placed on shard {owner!r} now")
        try:
            await self._dir.update(
                key, dumps({"shard": self.shard, "spec": spec}), last=entry.revision
            )
        except jse.KeyWrongLastSequenceError:
            raise PlacementLost(f"character {char_id!r} changed owner while written") from None

    async def _delete_character(self, char_id: str) -> None:
        import nats.js.errors as jse

        key = key_of(char_id)
        try:
            entry = await self._dir.get(key)
        except jse.KeyNotFoundError:
            return
        if loads(entry.value).get("shard") != self.shard:
            return  # not ours (any more): not ours to delete
        try:
            await self._dir.delete(key, last=entry.revision)
        except jse.KeyWrongLastSequenceError:
            pass

    def records(self, kind: str, shard: str | None = None) -> dict[str, dict[str, Any]]:
        """This shard's records of ``kind``, or (``shard``) a stopped shard's."""
        if shard is None or shard == self.shard:
            self.flush()  # (what was written before is read back)
        return self._call(self._records(kind, shard or self.shard))

    def forget(self, kind: str, keys: list[str], shard: str) -> None:
        """Delete records ``keys`` of ``kind`` of stopped shard ``shard`` now (taken over:
        that shard, started again, must not act on them again)."""

        async def run() -> None:
            gate = asyncio.Semaphore(64)

            async def one(key: str) -> None:
                async with gate:
                    await self._state.delete(self._state_key(kind, key, shard))

            await asyncio.gather(*(one(k) for k in keys))

        self._call(run())

    async def _records(self, kind: str, shard: str) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        if kind == "character":
            for key, value, _rev in await scan(self._dir):
                if value.get("shard") == shard and value.get("spec") is not None:
                    out[id_of(key)] = value["spec"]
            return out
        prefix = f"{shard}.{kind}."
        for key, value, _rev in await scan(self._state, prefix + ">"):
            raw = key[len(prefix) :]
            out[bytes.fromhex("" if raw == "-" else raw).decode()] = value
        return out

    # ------------------------------------------------------------------ blobs
    def put_blob(self, name: str, data: bytes) -> None:
        """Store blob ``name`` of this shard, in chunks of ``BLOB_CHUNK_FRACTION`` of the
        server's payload limit (nats-py's default 128 KiB made a 16 MB snapshot 128
        acknowledged publishes, 99 ms of this thread's time; 18 chunks of ~0.9 MB take a
        fraction of that: BENCHMARKS.md)."""
        self._call(self._put_blob(f"{self.shard}/{name}", data))

    async def _put_blob(self, name: str, data: bytes) -> None:
        import nats.js.api as api

        chunk = max(128 * 1024, int(self._nc.max_payload * BLOB_CHUNK_FRACTION))
        meta = api.ObjectMeta(name=name, options=api.ObjectMetaOptions(max_chunk_size=chunk))
        await self._blobs.put(name, data, meta=meta)

    def get_blob(self, name: str, shard: str | None = None) -> bytes | None:
        """Blob ``name`` of this shard, or of shard ``shard`` (a stopped one's snapshot)."""
        return self._call(self._get_blob(f"{shard or self.shard}/{name}"))

    async def _get_blob(self, name: str) -> bytes | None:
        import nats.js.errors as jse

        try:
            return await read_object(self._js, self._blobs, self.opts.bucket("blobs"), name)
        except (jse.ObjectNotFoundError, jse.ObjectDeletedError, jse.NotFoundError):
            return None

    def delete_blob(self, name: str) -> None:
        self._call(self._delete_blob(f"{self.shard}/{name}"))

    async def _delete_blob(self, name: str) -> None:
        import nats.js.errors as jse

        try:
            await self._blobs.delete(name)
        except (jse.ObjectNotFoundError, jse.ObjectDeletedError, jse.NotFoundError):
            pass

    def close(self) -> None:
        if self._beating is not None:
            self._loop.call_soon_threadsafe(self._beating.cancel)
        try:
            self.flush()
        except Exception:
            log.warning("shard %s: %d record writes not made at close", self.shard,
                        self.pending())  # fmt: skip
        try:
            self._call(self._nc.drain())
        except Exception:
            pass
        self._stop_loop()

    def _stop_loop(self) -> None:
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5.0)
        if not self._thread.is_alive():
            self._loop.close()


async def read_object(js: Any, store: Any, bucket: str, name: str) -> bytes:
    """Object ``name`` of object store ``store`` (bucket ``bucket``), its chunks read by a
    pull consumer and checked against the object's SHA-256 digest.

    nats-py's own ``get`` reads them through a push consumer with flow control that
    stalls about 0.25 s every 2-3 MB (an 8 MB engine snapshot took 0.52 s, 0.04 s so;
    ``tests/service/test_cluster_store.py``). Raises nats-py's not-found errors as its
    ``get`` does, ``ValueError`` for a digest that does not match."""
    import base64
    import hashlib

    from nats.js.api import AckPolicy, ConsumerConfig, DeliverPolicy

    info = await store.get_info(name)
    if info.is_link():
        raise ValueError(f"object {name!r} is a link")
    if not info.nuid:
        raise ValueError(f"object {name!r} has no chunks' id")
    size = int(info.size or 0)
    if size == 0:
        return b""
    chunks = int(info.chunks or 0)
    config = ConsumerConfig(
        ack_policy=AckPolicy.NONE,
        deliver_policy=DeliverPolicy.ALL,
        inactive_threshold=CALL_TIMEOUT,
    )
    sub = await js.pull_subscribe(
        f"$O.{bucket}.C.{info.nuid}", stream=f"OBJ_{bucket}", config=config
    )
    parts: list[bytes] = []
    digest = hashlib.sha256()
    try:
        while len(parts) < chunks:
            for msg in await sub.fetch(batch=min(256, chunks - len(parts)), timeout=CALL_TIMEOUT):
                parts.append(msg.data)
                digest.update(msg.data)
    finally:
        await sub.unsubscribe()
        with contextlib.suppress(Exception):  # (else it stays for inactive_threshold)
            await js.delete_consumer(f"OBJ_{bucket}", sub._consumer)
    data = b"".join(parts)
    want = str(info.digest or "").split("=", 1)[-1]
    sha = base64.urlsafe_b64decode(want + "=" * (-len(want) % 4))
    if len(data) != size or digest.digest() != sha:
        raise ValueError(f"object {name!r} does not match its size or digest")
    return data


#: Seconds ``scan`` waits for more entries once it has its end, when the last count said
#: more were pending.
END_GRACE = 0.25
END_GRACE_MAX = 2.0


async def last_revision(kv: Any, keys: str = ">") -> int:
    """The stream sequence of the last message of KV bucket ``kv`` among ``keys`` (a put,
    or a delete marker), 0 when there is none: every entry live now has at most this
    revision, or a newer one of its key comes after it."""
    import nats.js.errors

    try:
        msg = await kv._js.get_last_msg(kv._stream, f"{kv._pre}{keys}")
    except nats.js.errors.NotFoundError:
        return 0
    return int(msg.seq)


async def scan(kv: Any, keys: str = ">") -> list[tuple[str, Any, int]]:
    """Every live entry of a KV bucket matching ``keys``: ``(key, JSON value, revision)``.

    Its end is the bucket's last message among ``keys`` when the scan begins
    (:func:`last_revision`): entries come in stream order, so once one of at least that
    revision has come (a delete marker included: deletes are read, then left out), every
    entry live at the start has come, or a newer one of its key; the scan then reads on
    while ``delta`` says more are pending (entries written meanwhile). Neither the
    watcher's "nothing stored" marker nor ``delta`` is trusted alone: under load nats-py's
    ordered consumer delivers an entry again with another count (seen: one entry three
    times, its ``delta`` down to 0, before the bucket's other keys had come), and sends
    the marker before entries it has not handed over yet. An entry that came again
    counts once (its newest revision)."""
    import nats.errors

    end = await last_revision(kv, keys)
    if end == 0:
        return []
    w = await kv.watch(keys)
    got: dict[str, Any] = {}
    reached = done = False
    again = 0
    t_done = 0.0
    try:
        while True:
            try:
                e = await w.updates(timeout=END_GRACE if reached else CALL_TIMEOUT)
            except (TimeoutError, nats.errors.TimeoutError):
                if reached:
                    break  # (nothing more came)
                raise
            if e is None:
                continue
            had = got.get(e.key)
            if had is not None and had.revision >= e.revision:
                again += 1  # (the counts that follow are off)
                continue
            got[e.key] = e
            reached = reached or e.revision >= end
            if reached and e.delta == 0:
                if not again:
                    break
                # an entry came again, so this count may be one short: read on until
                # nothing new comes for END_GRACE (at most END_GRACE_MAX)
                if not done:
                    done, t_done = True, time.monotonic()
                if time.monotonic() - t_done > END_GRACE_MAX:
                    break
    finally:
        await w.stop()
    return [(k, loads(e.value), e.revision) for k, e in got.items()
            if e.value and e.operation not in ("DEL", "PURGE")]  # fmt: skip

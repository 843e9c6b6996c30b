"""The :class:`~posecast.service.store.StateStore` of an engine shard, on JetStream.

``character`` records are the shard's entries of the character directory (bucket
``P-directory``, key :func:`~.bus.key_of` of the id, value ``{"shard", "spec"}``), written
with compare-and-swap: a shard only ever writes an entry it owns (the revision it read is
the one it replaces), so a shard that lost a character to another (failover) cannot write
it back. Other kinds go to bucket ``P-state`` under ``<shard>.<kind>.<hex of key>``; blobs
(the engine snapshot) to the object store ``P-blobs`` as ``<shard>/<name>``.

The interface is synchronous (the service calls it on its event loop, as it calls SQLite):
the store runs its own NATS connection on a private event loop in a thread and each call
waits for its round trip (~0.2-1 ms on loopback).
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import Callable, Coroutine, Mapping
from typing import Any, TypeVar

from ..store import StoreError
from .bus import BusOptions, buckets, dumps, id_of, key_of, loads

T = TypeVar("T")

log = logging.getLogger("posecast.cluster.store")

#: Seconds one store call waits for NATS before it fails.
CALL_TIMEOUT = 10.0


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

        async def beat() -> None:
            while True:
                await asyncio.sleep(seconds)
                try:
                    await self._shards.put(self.shard, payload())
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
    def _state_key(self, kind: str, key: str) -> str:
        return f"{self.shard}.{kind}.{key.encode().hex() or '-'}"

    def put(self, kind: str, key: str, value: Mapping[str, Any]) -> None:
        if kind == "character":
            self._call(self._put_character(key, dict(value)))
        else:
            self._call(self._state.put(self._state_key(kind, key), dumps(dict(value))))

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

    def delete(self, kind: str, key: str) -> None:
        if kind == "character":
            self._call(self._delete_character(key))
        else:
            self._call(self._state.delete(self._state_key(kind, key)))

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

    def records(self, kind: str) -> dict[str, dict[str, Any]]:
        return self._call(self._records(kind))

    async def _records(self, kind: str) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        if kind == "character":
            for key, value, _rev in await scan(self._dir):
                if value.get("shard") == self.shard and value.get("spec") is not None:
                    out[id_of(key)] = value["spec"]
            return out
        prefix = f"{self.shard}.{kind}."
        for key, value, _rev in await scan(self._state, prefix + ">"):
            raw = key[len(prefix) :]
            out[bytes.fromhex("" if raw == "-" else raw).decode()] = value
        return out

    # ------------------------------------------------------------------ blobs
    def put_blob(self, name: str, data: bytes) -> None:
        self._call(self._blobs.put(f"{self.shard}/{name}", data))

    def get_blob(self, name: str) -> bytes | None:
        return self._call(self._get_blob(f"{self.shard}/{name}"))

    async def _get_blob(self, name: str) -> bytes | None:
        import nats.js.errors as jse

        try:
            res = await self._blobs.get(name)
        except (jse.ObjectNotFoundError, jse.ObjectDeletedError, jse.NotFoundError):
            return None
        data: bytes | None = res.data
        return data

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
            self._call(self._nc.drain())
        except Exception:
            pass
        self._stop_loop()

    def _stop_loop(self) -> None:
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5.0)
        if not self._thread.is_alive():
            self._loop.close()


async def scan(kv: Any, keys: str = ">") -> list[tuple[str, Any, int]]:
    """Every live entry of a KV bucket matching ``keys``: ``(key, JSON value, revision)``."""
    w = await kv.watch(keys, ignore_deletes=True)
    out = []
    try:
        while True:
            e = await w.updates(timeout=CALL_TIMEOUT)
            if e is None:  # the watcher's marker: no more stored entries
                break
            if e.value:
                out.append((e.key, loads(e.value), e.revision))
            if e.delta == 0:
                break
    finally:
        await w.stop()
    return out

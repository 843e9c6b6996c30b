"""A shard's state store (``cluster.store.NatsStore``) on a real nats-server: its record
writes go behind (a call returns at once, never holding the caller's loop for a round
trip), in order per key, coalesced while queued; a barrier waits for what was queued
before it; reads and ``close`` see every write made before them; a write for a character
another shard owns now is dropped, never written; a write that NATS refuses while it is
away is made once it is back (the client holds it, or the store tries again)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from cluster_support import NatsServer

from posecast.service.cluster.bus import BusOptions, dumps, key_of, loads
from posecast.service.cluster.store import CALL_TIMEOUT, NatsStore

pytestmark = pytest.mark.server

#: A nats-server and a shard's store on it.
Bus = tuple[NatsServer, NatsStore]


@pytest.fixture
def bus(tmp_path: Path) -> Iterator[Bus]:
    """A fresh nats-server and shard ``s1``'s store on it."""
    nats = NatsServer(tmp_path / "js", tmp_path / "nats.log")
    store = NatsStore(BusOptions(nats.url), "s1")
    try:
        yield nats, store
    finally:
        store.close()
        nats.stop()


def _entry(store: NatsStore, char_id: str) -> dict[str, Any] | None:
    async def get() -> dict[str, Any] | None:
        import nats.js.errors as jse

        try:
            e = await store._dir.get(key_of(char_id))
        except jse.KeyNotFoundError:
            return None
        out: dict[str, Any] = loads(e.value)
        return out

    return store._call(get())


def test_writes_go_behind_in_order_and_a_barrier_waits_for_them(bus: Bus) -> None:
    _nats, store = bus
    # 300 changes of one character and 200 other records: the calls return at once
    t0 = time.perf_counter()
    for i in range(300):
        store.put("character", "a", {"id": "a", "n": i})
    for i in range(200):
        store.put("block", f"b{i}", {"n": i})
    queued_ms = 1e3 * (time.perf_counter() - t0)
    assert queued_ms < 0.2 * 500, queued_ms  # (well under a round trip each)
    store.barrier().result(CALL_TIMEOUT)
    assert store.pending() == 0
    got = _entry(store, "a")
    assert got == {"shard": "s1", "spec": {"id": "a", "n": 299}}  # the newest won
    blocks = store.records("block")
    assert len(blocks) == 200 and all(blocks[f"b{i}"] == {"n": i} for i in range(200))
    # a put then a delete of one key, queued back to back: the delete is last
    store.put("block", "b7", {"n": "again"})
    store.delete("block", "b7")
    store.put("character", "z", {"id": "z"})
    store.delete("character", "z")
    assert "b7" not in store.records("block")  # (a read waits for the queue)
    assert _entry(store, "z") is None
    # a barrier with nothing queued is done at once
    store.barrier().result(1.0)


def test_a_barrier_awaited_on_a_loop_does_not_hold_it(bus: Bus) -> None:
    _nats, store = bus

    async def run() -> tuple[int, float]:  # (loop iterations meanwhile, median put)
        ticks = 0
        stop = asyncio.Event()

        async def ticker() -> None:
            nonlocal ticks
            while not stop.is_set():
                ticks += 1
                await asyncio.sleep(0.001)

        t = asyncio.create_task(ticker())
        await asyncio.sleep(0.01)
        took = []
        for i in range(400):
            t0 = time.perf_counter()
            store.put("character", f"c{i}", {"id": f"c{i}"})
            took.append(time.perf_counter() - t0)
        before = ticks
        await asyncio.wrap_future(store.barrier())
        stop.set()
        await t
        return ticks - before, sorted(took)[len(took) // 2]

    ran, median = asyncio.run(run())
    assert ran > 0  # the loop went on while the writes were made
    assert median < 0.001, median  # (a round trip on loopback is 0.2-1 ms, two per put)
    assert len(store.records("character")) == 400


def test_a_write_for_a_character_placed_elsewhere_is_dropped(bus: Bus) -> None:
    _nats, store = bus
    store.put("character", "m", {"id": "m", "v": 1})
    store.flush()

    async def take() -> None:  # another shard claims "m" (compare-and-swap)
        e = await store._dir.get(key_of("m"))
        await store._dir.update(key_of("m"), dumps({"shard": "s2", "spec": {"id": "m"}}),
                                last=e.revision)  # fmt: skip

    store._call(take())
    store.put("character", "m", {"id": "m", "v": 2})
    store.delete("character", "m")
    store.flush()
    assert _entry(store, "m") == {"shard": "s2", "spec": {"id": "m"}}  # untouched
    assert store.dropped == 1
    assert store.records("character") == {}  # none of this shard's


def test_writes_made_while_nats_is_away_land_when_it_is_back(bus: Bus) -> None:
    nats, store = bus
    store.put("character", "early", {"id": "early"})
    store.flush()
    nats.stop()
    time.sleep(0.3)
    t0 = time.perf_counter()
    store.put("character", "late", {"id": "late"})
    store.put("block", "k", {"n": 1})
    assert time.perf_counter() - t0 < 0.5  # queued, not waited for (a wait takes seconds)
    barrier = store.barrier()
    time.sleep(1.0)
    assert not barrier.done() and store.pending() == 2
    nats.start()
    barrier.result(60.0)
    assert set(store.records("character")) == {"early", "late"}
    assert store.records("block") == {"k": {"n": 1}}


def test_blobs_and_another_shards_records(bus: Bus) -> None:
    """A snapshot-sized blob (8 MB: many flow-control windows of nats-py's own reader)
    comes back whole, this shard's and, by name, another's; a missing one is None. A
    stopped shard's records are read and forgotten by the shard that takes over."""
    nats, store = bus
    other = NatsStore(BusOptions(nats.url), "s2")
    try:
        data = bytes(range(256)) * (8_000_000 // 256) + b"tail"
        other.put_blob("engine/snapshot.npz", data)
        store.put_blob("engine/snapshot.npz", b"mine")
        t0 = time.perf_counter()
        assert store.get_blob("engine/snapshot.npz", "s2") == data
        took = time.perf_counter() - t0
        assert store.get_blob("engine/snapshot.npz") == b"mine"
        assert store.get_blob("engine/snapshot.npz", "s3") is None
        store.put_blob("empty", b"")
        assert store.get_blob("empty") == b""
        assert took < 5.0, took
        other.put("block", "a\x1fb1", {"character": "a", "block": "b1"})
        other.put("block", "c\x1fb2", {"character": "c", "block": "b2"})
        other.flush()
        got = store.records("block", "s2")
        assert set(got) == {"a\x1fb1", "c\x1fb2"} and store.records("block") == {}
        store.forget("block", ["a\x1fb1"], "s2")
        assert set(other.records("block")) == {"c\x1fb2"}
    finally:
        other.close()

"""A shard further away: its link to NATS goes through a proxy that delays every byte by
``DELAY`` seconds each way (as a shard in another data centre would be), so its tick
parts reach the gateway more than half a tick after the near shard's, every tick. Each
tick is then merged without its own parts (counted late); its newest tick that came whole
stands in for it, and every frame still holds its characters, a tick behind (before the
stand-in, none did)."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from cluster_support import ClusterProcess, NatsServer, free_port, wait_until

from posecast_client import connect

pytestmark = pytest.mark.server

ADMIN = "latency-admin-key-01"
H = {"X-API-Key": ADMIN}
#: Seconds each direction of the far shard's link is delayed (30 Hz: half a tick is 16.7 ms).
DELAY = 0.025


class DelayProxy:
    """A TCP proxy on loopback port :attr:`port` to ``127.0.0.1:upstream`` that delivers
    every chunk ``delay`` seconds after it came, in order, each way (its own thread)."""

    def __init__(self, upstream: int, delay: float) -> None:
        self.upstream, self.delay = upstream, delay
        self.port = free_port()
        self.loop = asyncio.new_event_loop()
        started = threading.Event()
        self.thread = threading.Thread(target=self._run, args=(started,), daemon=True)
        self.thread.start()
        assert started.wait(10)

    def _run(self, started: threading.Event) -> None:
        asyncio.set_event_loop(self.loop)
        self.server = self.loop.run_until_complete(
            asyncio.start_server(self._serve, "127.0.0.1", self.port)
        )
        started.set()
        self.loop.run_forever()

    async def _serve(self, r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        try:
            ur, uw = await asyncio.open_connection("127.0.0.1", self.upstream)
        except OSError:
            w.close()
            return
        await asyncio.gather(self._pump(r, uw), self._pump(ur, w), return_exceptions=True)

    async def _pump(self, r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        q: asyncio.Queue[tuple[float, bytes]] = asyncio.Queue()

        async def deliver() -> None:
            while True:
                due, data = await q.get()
                if not data:
                    break
                await asyncio.sleep(max(0.0, due - time.monotonic()))
                w.write(data)
                await w.drain()
            w.close()

        sender = asyncio.create_task(deliver())
        try:
            while data := await r.read(1 << 16):
                q.put_nowait((time.monotonic() + self.delay, data))
        finally:
            q.put_nowait((0.0, b""))
            try:
                await sender
            finally:
                w.close()

    def close(self) -> None:
        async def shut() -> None:
            self.server.close()
            tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            await self.server.wait_closed()

        asyncio.run_coroutine_threadsafe(shut(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)
        self.loop.close()


class Far:
    def __init__(self, root: Path, db: Path) -> None:
        self.nats = NatsServer(root / "js", root / "nats.log")
        self.proxy = DelayProxy(self.nats.port, DELAY)
        far_url = f"nats://127.0.0.1:{self.proxy.port}"
        common = ["--database", str(db), "--log-level", "warning", "--api-key", f"{ADMIN}=admin"]
        self.procs = []
        for sid, url in (("near", self.nats.url), ("far", far_url)):
            p = ClusterProcess([*common, "--nats", url, "--role", "engine", "--shard-id", sid],
                               root / f"{sid}.log")  # fmt: skip
            self.procs.append(p)
            p.ready()
        gw = [*common, "--nats", self.nats.url, "--role", "gateway", "--port", "0",
              "--stream-port", "-1"]  # fmt: skip
        self.gw = ClusterProcess(gw, root / "gw.log")
        self.procs.append(self.gw)

    def close(self) -> None:
        for p in self.procs:
            p.stop()
        self.proxy.close()
        self.nats.stop()


@pytest.fixture(scope="module")
def far(tmp_path_factory: pytest.TempPathFactory, starter_db_file: Path) -> Iterator[Far]:
    c = Far(tmp_path_factory.mktemp("far"), starter_db_file)
    try:
        yield c
    finally:
        c.close()


def _metric(text: str, name: str, shard: str) -> float:
    prefix = f'{name}{{shard="{shard}"}} '
    return sum(float(x[len(prefix) :]) for x in text.splitlines() if x.startswith(prefix))


def test_a_far_shard_is_a_tick_behind_not_absent(far: Far) -> None:
    url = far.gw.url
    health = lambda: httpx.get(f"{url}/v1/health", headers=H, timeout=10).json()  # noqa: E731
    wait_until(lambda: sorted(s["id"] for s in health()["shards"] if s["alive"]) == ["far", "near"],
          60.0, "both shards alive")  # fmt: skip
    ids = [f"l{i}" for i in range(8)]
    with httpx.Client(headers=H, timeout=30) as h:
        for i, c in enumerate(ids):
            r = h.post(f"{url}/v1/characters", json={"id": c, "position": [2.0 * i, 0, 0]})
            assert r.status_code == 201, r.text
    wait_until(lambda: all(s["characters"] == 4 for s in health()["shards"]), 30.0, "4 on each")
    before = httpx.get(f"{url}/metrics", headers=H, timeout=10).text

    async def frames() -> list[Any]:
        client = await connect(url, ADMIN)
        out = []
        try:
            await client.subscribe("all")
            t_end = time.monotonic() + 4.0
            async for f in client.frames(timeout=10.0):
                out.append(f)
                if time.monotonic() > t_end:
                    break
        finally:
            await client.close()
        return out

    got = asyncio.run(frames())[15:]  # (from a second in: the subscription settled)
    after = httpx.get(f"{url}/metrics", headers=H, timeout=10).text

    def grew(name: str, shard: str) -> float:
        return _metric(after, name, shard) - _metric(before, name, shard)

    late = {s: grew("posecast_cluster_late_shards_total", s) for s in ("near", "far")}
    stood = grew("posecast_cluster_stand_in_ticks_total", "far")
    # the far shard was late for most ticks (the test's premise), the near one hardly
    assert late["far"] > 0.5 * len(got) and late["near"] < 0.2 * len(got), (late, len(got))
    assert stood > 0.8 * late["far"], (stood, late)
    # and yet the frames hold every character (a busy machine may miss one now and then)
    full = sum(1 for f in got if sorted(x for x in f.ids if x) == ids)
    assert len(got) >= 60 and full >= 0.9 * len(got), (full, len(got), late, stood)

"""A real nats-server (JetStream, a temporary store, a free loopback port) and posecast
cluster processes (engine shards, gateways) for the cluster tests."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from serve_process import ServeProcess, terminate

#: Seconds a process of the cluster may take to start (the test machine is shared).
START_SECONDS = 300.0


def nats_server_binary() -> str:
    """The nats-server binary; without one the tests skip, or fail when ``CI`` is set
    (``.ci/run`` installs it from Debian)."""
    found = shutil.which("nats-server") or (
        "/usr/sbin/nats-server" if os.path.exists("/usr/sbin/nats-server") else None
    )
    if found is None:
        if os.environ.get("CI"):
            pytest.fail("nats-server is not installed (apt-get install nats-server)")
        pytest.skip("nats-server is not installed")
    return found


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class NatsServer:
    """``nats-server -js`` on 127.0.0.1:``port`` with its store in ``store``."""

    def __init__(
        self, store: Path, log: Path, port: int | None = None, extra: list[str] | None = None
    ) -> None:
        self.binary = nats_server_binary()
        self.extra = list(extra or [])
        self.store = store
        self.log_path = log
        self.port = port or free_port()
        self.url = f"nats://127.0.0.1:{self.port}"
        self.proc: subprocess.Popen[bytes] | None = None
        self.start()

    def start(self) -> None:
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            [
                *(self.binary, "-js", "-sd", str(self.store), "-a", "127.0.0.1"),
                *("-p", str(self.port), *self.extra),
            ],
            stdout=self._log,
            stderr=subprocess.STDOUT,
        )
        t_end = time.monotonic() + 20.0
        while time.monotonic() < t_end:
            try:
                with socket.create_connection(("127.0.0.1", self.port), 0.5):
                    return
            except OSError:
                if self.proc.poll() is not None:
                    break
                time.sleep(0.05)
        self._log.close()
        pytest.fail(f"nats-server did not start:\n{self.log_path.read_text(errors='replace')}")

    def stop(self) -> None:
        if self.proc is not None:
            terminate(self.proc, 15.0)
        self._log.close()


class ClusterProcess(ServeProcess):
    """One ``posecast serve --nats ... --role ...`` subprocess (``wait_for`` and ``url``
    wait up to ``START_SECONDS``)."""

    def __init__(
        self,
        args: list[str],
        log: Path,
        env: dict[str, str] | None = None,
        prefix: list[str] | None = None,
    ) -> None:
        super().__init__(args, log, env, start_seconds=START_SECONDS, prefix=prefix)

    def ready(self) -> None:
        self.wait_for(r"posecast: engine shard \S+ on")

    def stop(self, timeout: float = 20.0) -> int:
        return super().stop(timeout)


def read_bucket(nats_url: str, name: str) -> dict[str, Any]:
    """Every live entry of KV bucket ``name`` on the NATS at ``nats_url``: key -> JSON
    value (read as the cluster reads it, ``store.scan``: nats-py's ``keys()`` may miss
    entries under load; JetStream may be busy a moment after a restart or a break)."""
    import asyncio

    import nats

    from posecast.service.cluster.store import scan

    async def read() -> dict[str, Any]:
        nc = await nats.connect(nats_url)
        try:
            for attempt in range(10):
                try:
                    kv = await nc.jetstream().key_value(name)
                    return {k: v for k, v, _rev in await scan(kv)}
                except Exception:
                    if attempt == 9:
                        raise
                    await asyncio.sleep(0.5)
            raise AssertionError("unreachable")
        finally:
            await nc.close()

    return asyncio.run(read())


def read_keys(nats_url: str, name: str, keys: list[str]) -> dict[str, Any]:
    """The entries ``keys`` of KV bucket ``name`` (key -> JSON value; a key without one is
    left out), each read by itself: exact while other keys are written (a scan of a bucket
    written 3 times a second once missed one of its keys, under CI's load)."""
    import asyncio

    import nats
    import nats.js.errors

    from posecast.service.cluster.bus import loads

    async def read() -> dict[str, Any]:
        nc = await nats.connect(nats_url)
        try:
            kv = await nc.jetstream().key_value(name)
            out = {}
            for k in keys:
                try:
                    e = await kv.get(k)
                except nats.js.errors.KeyNotFoundError:
                    continue
                if e.value:
                    out[k] = loads(e.value)
            return out
        finally:
            await nc.close()

    return asyncio.run(read())


async def first_frames(url: str, key: str, n: int, timeout: float = 20.0, **sub: Any) -> list[Any]:
    """The first ``n`` frames of a client of the gateway at ``url`` (API key ``key``)
    subscribed with ``sub`` (``posecast_client``'s ``subscribe`` arguments); a frame that
    takes longer than ``timeout`` s ends it early."""
    from posecast_client import connect

    client = await connect(url, key)
    out: list[Any] = []
    try:
        await client.subscribe(**sub)
        async for f in client.frames(timeout=timeout):
            out.append(f)
            if len(out) >= n:
                break
    finally:
        await client.close()
    return out


def wait_until(cond: Callable[[], object], seconds: float, what: str) -> float:
    """Seconds until ``cond()`` is true (an HTTP error counts as not yet: a process may be
    starting); fails the test after ``seconds``."""
    import httpx

    t0 = time.monotonic()
    while True:
        try:
            if cond():
                return time.monotonic() - t0
        except httpx.HTTPError:
            pass
        if time.monotonic() - t0 > seconds:
            pytest.fail(f"not within {seconds} s: {what}")
        time.sleep(0.1)


def frame_ids_with(url: str, char_id: str, seconds: float = 20.0) -> list[str | None]:
    """The ids of the first frame of ``url``'s stream (every character) that holds
    ``char_id`` (empty if none came within ``seconds``)."""
    import asyncio

    from posecast_client import connect

    async def run() -> list[str | None]:
        client = await connect(url)
        try:
            await client.subscribe(characters="all")
            async for f in client.frames(timeout=seconds):
                if char_id in f.ids:
                    return f.ids
        finally:
            await client.close()
        return []

    return asyncio.run(run())


def shard_and_gateway(
    common: list[str], shard_id: str, root: Path, procs: list[ClusterProcess]
) -> ClusterProcess:
    """Start an engine shard ``shard_id`` and a gateway (``common``: the flags of both),
    appended to ``procs``; returns the gateway once its health lists the shard alive."""
    import httpx

    shard = ClusterProcess([*common, "--role", "engine", "--shard-id", shard_id],
                           root / "shard.log")  # fmt: skip
    procs.append(shard)
    shard.ready()
    gw = ClusterProcess([*common, "--role", "gateway", "--port", "0", "--stream-port", "-1"],
                        root / "gw.log")  # fmt: skip
    procs.append(gw)
    shards: list[dict[str, object]] = []
    for _ in range(300):
        shards = httpx.get(f"{gw.url}/v1/health", timeout=30).json()["shards"]
        if any(s["id"] == shard_id and s["alive"] for s in shards):
            return gw
        time.sleep(0.1)
    pytest.fail(f"shard {shard_id} never showed alive: {shards}")


def stages_in_order(sec: dict[str, float]) -> None:
    """A takeover's stages (seconds after the stopped shard's last heartbeat) in their
    order: its snapshot read, then its states taken, while its entries are claimed; then
    the characters resumed, then those added from their specs."""
    first = sec["confirmed"]
    assert first >= 1.5, sec  # (DEAD_AFTER)
    assert first <= sec.get("snapshot_read", first) <= sec.get("snapshot_states", first + 99)
    assert first <= sec["claimed"] <= sec["resumed"] <= sec["added"], sec
    assert sec.get("snapshot_states", first) <= sec["resumed"], sec

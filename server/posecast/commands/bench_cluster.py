"""``posecast bench cluster``: a cluster on this machine, measured (BENCHMARKS.md).

For 1 and then 2 engine shard processes (each a fresh nats-server with JetStream on a
temporary store, the shards, one gateway, all on loopback): ``--characters`` characters
per shard are created through the gateway, then for ``--seconds``:

* **budget**: each shard's engine step (median of its last 90 ticks, from its
  heartbeat); characters per tick budget = characters / step x tick period, summed over
  the shards; the 2-shard figure over the 1-shard one is the scaling;
* **merge latency**: a subscriber on the gateway (``q16``, a selection of 8 characters
  from every shard: the gateway merges every shard's whole tick before it can send any
  part of it) records each frame's receipt minus the tick's scheduled time: p50, p99;
  ticks skipped by the shards, late shards and late parts (the gateway's counters);
* **bus bytes**: the tick parts' payload bytes the gateway received over the measured
  seconds, per frame and character, and per second; the 1-minute load at the end.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


def register(bs: Any) -> None:
    q = bs.add_parser("cluster", help="a NATS cluster on this machine: 1 vs 2 engine shards")
    q.add_argument("--characters", type=int, default=5000, help="characters per shard")
    q.add_argument("--seconds", type=float, default=15.0, help="measured seconds per setup")
    q.add_argument("--shards", default="1,2", help="shard counts to measure (default 1,2)")
    q.add_argument("--database", default=None, help="database file (default: built-in)")
    q.add_argument("--nats-server", default=None, help="nats-server binary (default: PATH)")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(func=run)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Proc:
    def __init__(self, args: list[str], log: Path) -> None:
        self.log = log
        self._f = open(log, "wb")
        self.p = subprocess.Popen(args, stdout=self._f, stderr=subprocess.STDOUT)

    def wait_for(self, pattern: str, seconds: float = 600.0) -> str:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            m = re.search(pattern, self.log.read_text(errors="replace"))
            if m:
                return m.group(1) if m.groups() else m.group(0)
            if self.p.poll() is not None:
                raise RuntimeError(f"{self.p.args!r} exited:\n{self.log.read_text()[-3000:]}")
            time.sleep(0.1)
        raise RuntimeError(f"{self.p.args!r} did not start:\n{self.log.read_text()[-3000:]}")

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(30)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
        self._f.close()


async def _heartbeats(url: str) -> dict[str, dict[str, Any]]:
    import nats

    nc = await nats.connect(url)
    try:
        kv = await nc.jetstream().key_value("posecast-shards")
        out = {}
        for k in await kv.keys():
            out[k] = json.loads((await kv.get(k)).value or b"{}")
        return out
    finally:
        await nc.close()


async def _create(url: str, n: int, offset: int) -> list[str]:
    import httpx

    ids = [f"b{offset + i}" for i in range(n)]
    sem = asyncio.Semaphore(32)
    async with httpx.AsyncClient(timeout=60) as h:

        async def one(i: int, cid: str) -> None:
            body = {"id": cid, "position": [float(i % 100), 0.0, float(i // 100)]}
            async with sem:
                r = await h.post(f"{url}/v1/characters", json=body)
            if r.status_code != 201:
                raise RuntimeError(f"create {cid}: {r.status_code} {r.text[:200]}")

        await asyncio.gather(*(one(i, c) for i, c in enumerate(ids)))
    return ids


async def _latency(url: str, ids: list[str], seconds: float) -> list[float]:
    from posecast_client import connect

    client = await connect(url)
    lat: list[float] = []
    try:
        await client.subscribe(characters=ids, encoding="q16")
        t_end = time.monotonic() + seconds
        async for f in client.frames(timeout=10.0):
            lat.append(float(f.latency))
            if time.monotonic() > t_end:
                break
    finally:
        await client.close()
    return lat


def _metric(text: str, name: str) -> float:
    return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines() if line.startswith(name))


def _setup(shards: int, args: argparse.Namespace, binary: str, root: Path) -> dict[str, Any]:
    import httpx

    port = _free_port()
    url = f"nats://127.0.0.1:{port}"
    procs: list[_Proc] = []
    db = ["--database", args.database] if args.database else []
    try:
        procs.append(
            _Proc(
                [
                    binary,
                    "-js",
                    "-sd",
                    str(root / f"js{shards}"),
                    "-a",
                    "127.0.0.1",
                    "-p",
                    str(port),
                ],
                root / f"nats{shards}.log",
            )
        )
        time.sleep(0.5)
        cmd = [sys.executable, "-m", "posecast.cli", "serve", *db, "--nats", url]
        for i in range(shards):
            procs.append(
                _Proc(
                    [*cmd, "--role", "engine", "--shard-id", f"s{i + 1}"],
                    root / f"s{shards}-{i + 1}.log",
                )
            )
        for p in procs[1:]:
            p.wait_for(r"posecast: engine shard")
        gw = _Proc(
            [
                *cmd,
                "--role",
                "gateway",
                "--port",
                "0",
                "--stream-port",
                "-1",
                "--log-level",
                "warning",
            ],
            root / f"g{shards}.log",
        )
        procs.append(gw)
        http = gw.wait_for(r"posecast: listening on (http://\S+)")
        t0 = time.monotonic()
        while True:
            health = httpx.get(f"{http}/v1/health", timeout=60).json()
            if sum(1 for s in health["shards"] if s["alive"]) >= shards:
                break
            if time.monotonic() - t0 > 60:
                raise RuntimeError("the shards never showed alive")
            time.sleep(0.2)
        t0 = time.perf_counter()
        made = asyncio.run(_create(http, args.characters * shards, 0))
        create_s = time.perf_counter() - t0
        time.sleep(3.0)  # the steps settle (every character entered, caches warm)
        m0 = httpx.get(f"{http}/metrics", timeout=60).text
        hb0 = asyncio.run(_heartbeats(url))
        d = set(made)
        sel = made[:: max(1, len(made) // 8)][:8]
        lat = np.asarray(asyncio.run(_latency(http, sel, args.seconds)))
        hb = asyncio.run(_heartbeats(url))
        m1 = httpx.get(f"{http}/metrics", timeout=60).text
        period = 1.0 / 30.0
        steps = {k: v["step_p50"] for k, v in hb.items()}
        budget = sum(
            v["characters"] / v["step_p50"] * period for v in hb.values() if v.get("step_p50")
        )
        ticks = max(1, lat.size)
        part_bytes = _metric(m1, "posecast_cluster_part_bytes_total") - _metric(
            m0, "posecast_cluster_part_bytes_total"
        )
        return {
            "shards": shards,
            "load_1min": round(os.getloadavg()[0], 2),
            "bus_bytes_per_character_tick": round(part_bytes / ticks / max(1, len(d)), 1),
            "bus_mb_per_second": round(part_bytes / args.seconds / 1e6, 2),
            "characters": len(d),
            "create_seconds": round(create_s, 2),
            "step_p50_ms": {k: round(1e3 * v, 2) for k, v in steps.items() if v},
            "budget_characters_per_tick": int(budget),
            "frames": int(lat.size),
            "latency_p50_ms": round(1e3 * float(np.percentile(lat, 50)), 1) if lat.size else None,
            "latency_p99_ms": round(1e3 * float(np.percentile(lat, 99)), 1) if lat.size else None,
            "skipped_ticks": {k: v["skipped"] - hb0.get(k, v)["skipped"] for k, v in hb.items()},
            "late_shards": _metric(m1, "posecast_cluster_late_shards_total")
            - _metric(m0, "posecast_cluster_late_shards_total"),
            "late_parts": _metric(m1, "posecast_cluster_late_parts_total")
            - _metric(m0, "posecast_cluster_late_parts_total"),
            "parts_per_tick": round(
                (
                    _metric(m1, "posecast_cluster_parts_total")
                    - _metric(m0, "posecast_cluster_parts_total")
                )
                / max(1, lat.size),
                2,
            ),
        }
    finally:
        for p in reversed(procs):
            p.stop()


def run(args: argparse.Namespace) -> int:
    binary = args.nats_server or shutil.which("nats-server") or "/usr/sbin/nats-server"
    if not os.path.exists(binary):
        print("posecast bench cluster: nats-server not found (--nats-server)", file=sys.stderr)
        return 2
    out: dict[str, Any] = {
        "machine": {"cpus": os.cpu_count(), "load": os.getloadavg()},
        "setups": [],
    }
    with tempfile.TemporaryDirectory(prefix="posecast-bench-cluster-") as tmp:
        for n in (int(x) for x in args.shards.split(",")):
            r = _setup(n, args, binary, Path(tmp))
            out["setups"].append(r)
            if not args.json:
                print(json.dumps(r), flush=True)
    s = out["setups"]
    if len(s) >= 2 and s[0]["budget_characters_per_tick"]:
        out["scaling"] = round(
            s[1]["budget_characters_per_tick"] / s[0]["budget_characters_per_tick"], 2
        )
    out["machine"]["load_after"] = os.getloadavg()
    print(json.dumps(out))
    return 0

"""``posecast bench cluster``: a cluster on this machine, measured (BENCHMARKS.md).

For 1 and then 2 engine shard processes (each a fresh nats-server with JetStream on a
temporary store, the shards, one gateway, all on loopback): ``--characters`` characters
per shard are created through the gateway, then (``SETTLE_SECONDS`` later: each process
has made its last garbage-collector freeze of the new crowd, ``service.memory``, a
stall of tens of ms that comes once after every 1,000 characters created) for
``--seconds``:

* **budget**: each shard's engine step (median of its last 90 ticks, from its
  heartbeat); characters per tick budget = characters / step x tick period, summed over
  the shards; the 2-shard figure over the 1-shard one is the scaling;
* **merge latency**: a subscriber on the gateway (``q16``, ``--select`` characters spread
  over every shard, default 8, or ``all``: the shards publish only the rows some gateway
  selects, and the gateway merges every shard's part of a tick before it sends any of it)
  records each frame's receipt minus the tick's scheduled time: p50, p99;
  ticks skipped by the shards, late shards and late parts (the gateway's counters);
  and where that time goes, from the gateway's histograms (p50/p99 as the upper bound of
  their bucket): ``shard_ready``, the scheduled time to the publication of the tick's
  slowest merged shard (its start lateness, step and hand-over), ``last_part_arrived``,
  to the arrival of the tick's last part on the gateway (the bus), and ``merged``, to
  the merge (the wait for late shards, the gateway's loop); ``bus_added``, per tick from
  the slowest merged shard's publication to the merge (what the bus and the merge add to
  the engine's own time); the rest is the fan-out and the subscriber;
* **bus bytes**: the tick parts' payload bytes the gateway received over the measured
  seconds, per frame and character, and per second, and the rows per tick; the 1-minute
  load at the end.

With ``--gateways 1,2`` it measures subscribers at 60 Hz through 1 and then 2 gateways
instead (BENCHMARKS.md, "Subscribers at 60 Hz, 1 vs 2 gateways"). For each gateway count
G: a fresh nats-server, ONE engine shard and G gateways, all at ``--tick-rate 60``
(gateways: ``--port 0 --stream-port -1``); ``--characters`` characters (default 20) are
created through the first gateway under the load generator's names (``load-00000`` ...),
and once every gateway's table holds them all, ``--subscribers`` subscribers (default 400)
are split evenly over the G gateways, each share run by ``posecast_client.loadgen`` as
``posecast loadtest --no-create -D 0`` would (``--processes`` subscriber processes per
gateway; q16, every character, HTTP ``/v1/stream``). The G loads open **one** measured
window of ``--seconds`` (every client of every gateway set up first). Over that window:

* per gateway: the tick rate it merged (ticks/s), frames/s per subscriber (mean, min),
  frames delivered (frames the subscribers counted, per second), frame latency p50/p99
  (receipt minus the tick's time), frames it sent and skipped (``/metrics``:
  ``posecast_frames_sent_total``, ``posecast_frames_dropped_total``), its **CPU seconds**
  (user + system, psutil, read at the window's start and end) and so its share of a core,
  and **frames sent per CPU-second** (1e6 / that = the per-frame fan-out cost in us, the
  gateway's whole work included: merging the shard's parts, encoding, writing);
* per setup: the sums, the shard's and nats-server's CPU seconds, the shard's skipped
  ticks, the client processes' CPU seconds (set-up included), the 1-minute load at the
  end; and the **capacity** in frames/s: the sum over the gateways of frames per
  CPU-second x min(1, ``--cores-per-gateway``), the analogue of the engine's budget (what
  each gateway process, one asyncio loop that can use at most one core, would carry with
  ``--cores-per-gateway`` cores of its own, default 1: its own core or machine), assuming
  its cost per frame stays what it was here (part of a gateway's work is per tick, not
  per frame: merging the shards' parts; with few subscribers per gateway that share
  makes the figure low, so it is a lower bound where the gateways are not busy);
* across setups (each over the first): **delivered scaling**, frames delivered per second
  (what this machine gave: here the gateways share 2 cores with the shard, nats-server and
  the client processes), and **capacity scaling**, the capacities' ratio (what separate
  cores would give).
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
import threading
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np

from posecast.service.memory import CHECK_SECONDS

#: Seconds between the last create and the measured window (see ``_setup``).
SETTLE_SECONDS = CHECK_SECONDS + 3.0
#: The flags of a gateway (after ``serve --nats URL``): any free HTTP port, no broadcast port.
GATEWAY = ["--role", "gateway", "--port", "0", "--stream-port", "-1", "--log-level", "warning"]


def register(bs: Any) -> None:
    q = bs.add_parser(
        "cluster",
        help="a NATS cluster on this machine: 1 vs 2 engine shards, or (--gateways) "
        "subscribers at 60 Hz through 1 vs 2 gateways",
    )
    q.add_argument("--characters", type=int, default=None,
                   help="characters per shard (default 5000); with --gateways: characters "
                   "of the one shard (default 20)")  # fmt: skip
    q.add_argument("--seconds", type=float, default=15.0, help="measured seconds per setup")
    q.add_argument("--shards", default=None, help="shard counts to measure (default 1,2)")
    q.add_argument("--gateways", default=None,
                   help="gateway counts to measure instead (e.g. 1,2): one shard at 60 Hz, "
                   "subscribers split over the gateways")  # fmt: skip
    q.add_argument("--subscribers", type=int, default=400,
                   help="with --gateways: subscribers in all, split evenly over the gateways "
                   "(default 400)")  # fmt: skip
    q.add_argument("--processes", type=int, default=None,
                   help="with --gateways: subscriber processes per gateway (default: as "
                   "posecast loadtest, the CPU count, at most 8)")  # fmt: skip
    q.add_argument("--cores-per-gateway", type=float, default=1.0,
                   help="with --gateways: cores each gateway would have for the capacity "
                   "figure (default 1)")  # fmt: skip
    q.add_argument("--emotion-rate", type=float, default=0.0,
                   help="with --shards: emotion changes per second sent through the gateway "
                   "during the measured window (REST, spread over the characters; default "
                   "0)")  # fmt: skip
    q.add_argument("--snapshot-seconds", type=float, default=5.0,
                   help="with --shards: the shards' seconds between engine snapshots "
                   "(default 5, the server's; 0: none while measured)")  # fmt: skip
    q.add_argument("--select", default="8",
                   help="with --shards: what the latency subscriber selects, N characters "
                   "spread over the shards (default 8) or 'all'")  # fmt: skip
    q.add_argument("--database", default=None, help="database file (default: built-in)")
    q.add_argument("--nats-server", default=None, help="nats-server binary (default: PATH)")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(func=run)


def register_bus(bs: Any) -> None:
    q = bs.add_parser(
        "bus",
        help="NATS transit of tick-sized messages to a busy subscriber: nats-py's default "
        "read buffer against posecast's",
    )
    q.add_argument("--seconds", type=float, default=12.0, help="measured seconds per variant")
    q.add_argument("--bytes", type=int, default=850_000, help="message size (a tick part)")
    q.add_argument("--rate", type=float, default=30.0, help="messages per second")
    q.add_argument("--nats-server", default=None, help="nats-server binary (default: PATH)")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(func=run_bus)


def register_failover(bs: Any) -> None:
    q = bs.add_parser(
        "failover",
        help="kill -9 of an engine shard: seconds until its characters are back, stage by "
        "stage; from its snapshot, against (--baseline) from their specs",
    )
    q.add_argument("--characters", type=int, default=2500, help="characters per shard")
    q.add_argument("--shards", type=int, default=2, help="engine shards (the last is killed)")
    q.add_argument("--snapshot-seconds", type=float, default=2.0,
                   help="the shards' snapshot interval (default 2)")  # fmt: skip
    q.add_argument("--runs", type=int, default=1, help="kills measured (a fresh cluster each)")
    q.add_argument("--baseline", action="store_true",
                   help="also each run without snapshots (the survivors add the killed "
                   "shard's characters from their specs)")  # fmt: skip
    q.add_argument("--database", default=None, help="database file (default: built-in)")
    q.add_argument("--nats-server", default=None, help="nats-server binary (default: PATH)")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(func=run_failover)


#: The subscriber's other work in ``bench bus``: busy this many ms of every ``BUSY_EVERY``
#: (a gateway's loop also encodes and sends frames, answers HTTP, reads heartbeats).
BUSY_MS, BUSY_EVERY_MS = 2.0, 5.0


def _bus_publish(url: str, seconds: float, size: int, rate: float) -> None:
    async def run() -> None:
        import nats

        nc = await nats.connect(url)
        payload = os.urandom(size)
        t_end = time.time() + seconds
        while time.time() < t_end:
            await nc.publish(
                "bench.bus", json.dumps({"t": time.time()}).encode().ljust(64) + payload
            )
            await asyncio.sleep(1.0 / rate)
        await nc.flush()
        await nc.close()

    asyncio.run(run())


def _bus_subscribe(url: str, seconds: float, buffer: int, out: Any) -> None:
    async def run() -> list[float]:
        import nats
        import nats.aio.client

        nats.aio.client.DEFAULT_BUFFER_SIZE = buffer
        nc = await nats.connect(url)
        got: list[float] = []

        async def cb(msg: Any) -> None:
            got.append(time.time() - float(json.loads(msg.data[:64])["t"]))

        await nc.subscribe("bench.bus", cb=cb)
        await nc.flush()
        out.put(("ready", None))
        t_end = time.monotonic() + seconds + 1.0
        while time.monotonic() < t_end:  # the loop's other work
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < BUSY_MS / 1e3:
                pass
            await asyncio.sleep((BUSY_EVERY_MS - BUSY_MS) / 1e3)
        await nc.close()
        return got

    out.put(("done", asyncio.run(run())))


def run_bus(args: argparse.Namespace) -> int:
    """For nats-py's default read buffer and then posecast's (``bus.READ_BUFFER_BYTES``):
    a subscriber process whose event loop is busy ``BUSY_MS`` of every ``BUSY_EVERY_MS``
    receives ``--rate`` messages a second of ``--bytes`` from a publisher process through
    a fresh nats-server on loopback, for ``--seconds``; each message's transit (receipt
    minus the publisher's clock in it, same host) p50/p90/p99, the first second left out."""
    import multiprocessing

    from ..service.cluster.bus import READ_BUFFER_BYTES

    if not (0 < args.seconds <= 3600 and 1 <= args.bytes <= 8_000_000 and 0 < args.rate <= 1000):
        print("posecast bench bus: error: --seconds in (0, 3600], --bytes in 1..8000000, "
              "--rate in (0, 1000]", file=sys.stderr)  # fmt: skip
        return 2
    binary = _binary(args)
    if binary is None:
        return 2
    ctx = multiprocessing.get_context("spawn")
    variants = []
    procs: list[_Proc] = []
    with tempfile.TemporaryDirectory(prefix="posecast-bench-bus-") as tmp:
        try:
            url = _nats(binary, Path(tmp), "bus", procs)
            for buffer in (32768, READ_BUFFER_BYTES):
                q = ctx.Queue()
                sub = ctx.Process(target=_bus_subscribe, args=(url, args.seconds, buffer, q))
                sub.start()
                assert q.get(timeout=60)[0] == "ready"
                pub = ctx.Process(target=_bus_publish,
                                  args=(url, args.seconds, args.bytes, args.rate))  # fmt: skip
                pub.start()
                pub.join(args.seconds + 60)
                _done, got = q.get(timeout=args.seconds + 60)
                sub.join(30)
                ms = 1e3 * np.asarray(got[int(args.rate) :], np.float64)
                row: dict[str, Any] = {"read_buffer_bytes": buffer, "messages": int(ms.size)}
                for p in (50, 90, 99):
                    row[f"p{p}_ms"] = round(float(np.percentile(ms, p)), 2) if ms.size else None
                variants.append(row)
                if not args.json:
                    print(json.dumps(row), flush=True)
        finally:
            for pr in procs:
                pr.stop()
    out: dict[str, Any] = {
        "benchmark": "bus",
        "machine": {"cpus": os.cpu_count(), "load": os.getloadavg()},
        "message_bytes": args.bytes,
        "rate": args.rate,
        "subscriber_busy": f"{BUSY_MS:g} ms of every {BUSY_EVERY_MS:g} ms",
        "variants": variants,
    }
    a, b = variants[0].get("p99_ms"), variants[1].get("p99_ms")
    if a and b:
        out["p99_default_over_posecast"] = round(a / b, 2)
    print(json.dumps(out))
    return 0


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

    from ..service.cluster.store import scan

    nc = await nats.connect(url)
    try:
        kv = await nc.jetstream().key_value("posecast-shards")
        return {k: v for k, v, _rev in await scan(kv)}  # (keys() may miss some under load)
    finally:
        await nc.close()


async def _create(url: str, ids: list[str]) -> list[str]:
    import httpx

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


async def _latency(url: str, ids: list[str] | Literal["all"], seconds: float) -> list[float]:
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


async def _emotions(url: str, ids: list[str], seconds: float, rate: float) -> list[float]:
    """``rate`` emotion changes a second (``PUT .../emotion``, the characters in turn) for
    ``seconds``, each on its own request; their latencies, seconds."""
    import httpx

    took: list[float] = []
    if rate <= 0:
        return took
    async with httpx.AsyncClient(timeout=60) as h:

        async def one(i: int) -> None:
            t0 = time.perf_counter()
            body = {"evaluation": 0.3, "activation": (i % 10) / 10 - 0.5}
            target = f"{url}/v1/characters/{ids[i % len(ids)]}/emotion"
            for attempt in range(3):  # (a kept-alive connection the server just closed)
                try:
                    r = await h.put(target, json=body)
                    break
                except (httpx.ReadError, httpx.RemoteProtocolError):
                    if attempt == 2:
                        raise
            if r.status_code != 200:
                raise RuntimeError(f"emotion: {r.status_code} {r.text[:200]}")
            took.append(time.perf_counter() - t0)

        tasks: list[asyncio.Task[None]] = []
        t0 = time.perf_counter()
        while (now := time.perf_counter() - t0) < seconds:
            while len(tasks) < now * rate:
                tasks.append(asyncio.create_task(one(len(tasks))))
            await asyncio.sleep(0.002)
        await asyncio.gather(*tasks)
    return took


async def _window(
    url: str, sel: list[str] | Literal["all"], ids: list[str], seconds: float, rate: float
) -> tuple[list[float], list[float]]:
    """The subscriber's frame latencies and the emotion changes' latencies, at once."""
    lat, took = await asyncio.gather(
        _latency(url, sel, seconds), _emotions(url, ids, seconds, rate)
    )
    return lat, took


def _metric(text: str, name: str) -> float:
    return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines() if line.startswith(name))


def _buckets(text: str, name: str) -> list[tuple[float, float]]:
    """A histogram's cumulative buckets on a ``/metrics`` page: (upper bound, count)."""
    out = []
    for m in re.finditer(rf'^{name}_bucket{{le="([^"]+)"}} (\S+)$', text, re.M):
        out.append((float(m.group(1).replace("+Inf", "inf")), float(m.group(2))))
    return out


def _stage_ms(m0: str, m1: str, name: str) -> dict[str, float | None]:
    """p50 and p99 (ms, the upper bound of the bucket that holds them) of a gateway
    histogram's observations between two ``/metrics`` pages."""
    b0, b1 = dict(_buckets(m0, name)), _buckets(m1, name)
    counts = [(le, c - b0.get(le, 0.0)) for le, c in b1]
    total = counts[-1][1] if counts else 0.0
    out: dict[str, float | None] = {}
    for q in (50, 99):
        le = next((le for le, c in counts if total and c >= q / 100 * total), None)
        out[f"p{q}"] = None if le is None else round(1e3 * le, 1)
    return out


#: The gateway's histograms of a tick's stages, from its scheduled time (``/metrics``).
STAGES = {
    "shard_ready": "posecast_cluster_shard_ready_seconds",
    "last_part_arrived": "posecast_cluster_part_arrival_seconds",
    "merged": "posecast_cluster_merge_delay_seconds",
    "bus_added": "posecast_cluster_bus_delay_seconds",
}


#: NATS URL -> the address of that nats-server's monitoring port (``/connz``).
_MONITOR: dict[str, str] = {}


def _nats(binary: str, root: Path, tag: str, procs: list[_Proc]) -> str:
    """Start nats-server (JetStream, its store under ``root``, loopback, a free port, its
    monitoring on another), append it to ``procs``; returns its URL once it accepts
    connections."""
    port, mport = _free_port(), _free_port()
    store = root / f"js-{tag}"
    nats = _Proc(
        [binary, "-js", "-sd", str(store), "-a", "127.0.0.1", "-p", str(port), "-m", str(mport)],
        root / f"nats-{tag}.log",
    )
    _MONITOR[f"nats://127.0.0.1:{port}"] = f"http://127.0.0.1:{mport}"
    procs.append(nats)
    t_end = time.monotonic() + 20.0
    while True:
        try:
            with socket.create_connection(("127.0.0.1", port), 0.5):
                return f"nats://127.0.0.1:{port}"
        except OSError as e:
            if nats.p.poll() is not None or time.monotonic() > t_end:
                log = nats.log.read_text()[-3000:]
                raise RuntimeError(f"nats-server did not start:\n{log}") from e
            time.sleep(0.05)


def _serve(args: argparse.Namespace, url: str) -> list[str]:
    db = ["--database", args.database] if args.database else []
    return [sys.executable, "-m", "posecast.cli", "serve", *db, "--nats", url]


def _setup(shards: int, args: argparse.Namespace, binary: str, root: Path) -> dict[str, Any]:
    import httpx

    procs: list[_Proc] = []
    try:
        url = _nats(binary, root, f"s{shards}", procs)
        cmd = _serve(args, url)
        for i in range(shards):
            procs.append(
                _Proc(
                    [
                        *cmd,
                        "--role",
                        "engine",
                        "--shard-id",
                        f"s{i + 1}",
                        "--snapshot-seconds",
                        f"{args.snapshot_seconds:g}",
                    ],
                    root / f"s{shards}-{i + 1}.log",
                )
            )
        for p in procs[1:]:
            p.wait_for(r"posecast: engine shard")
        gw = _Proc([*cmd, *GATEWAY], root / f"g{shards}.log")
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
        made = asyncio.run(_create(http, [f"b{i}" for i in range(args.characters * shards)]))
        create_s = time.perf_counter() - t0
        # the steps settle (every character entered, caches warm), and each process has
        # made its last freeze of the new crowd (service.memory: one full collection, tens
        # of ms, within CHECK_SECONDS of the change) before the window
        time.sleep(SETTLE_SECONDS)
        m0 = httpx.get(f"{http}/metrics", timeout=60).text
        hb0 = asyncio.run(_heartbeats(url))
        d = set(made)
        k = 0 if args.select == "all" else min(len(made), int(args.select))
        sel: list[str] | Literal["all"] = made[:: max(1, len(made) // k)][:k] if k else "all"
        names = ["nats", *(f"s{i + 1}" for i in range(shards)), "gateway"]
        pids = dict(zip(names, (p.p.pid for p in procs), strict=True))
        cpu0, mach0 = {k: _cpu_seconds(v) for k, v in pids.items()}, _machine()
        got, took = asyncio.run(_window(http, sel, made, args.seconds, args.emotion_rate))
        lat, puts = np.asarray(got), np.asarray(took)
        cpu1, mach1 = {k: _cpu_seconds(v) for k, v in pids.items()}, _machine()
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
            "machine_cpu": _machine_shares(mach0, mach1),
            "cpu_cores": {k: round((cpu1[k] - cpu0[k]) / args.seconds, 3) for k in cpu0},
            "bus_bytes_per_character_tick": round(part_bytes / ticks / max(1, len(d)), 1),
            "bus_mb_per_second": round(part_bytes / args.seconds / 1e6, 2),
            "bus_rows_per_tick": round(
                (
                    _metric(m1, "posecast_cluster_rows_total")
                    - _metric(m0, "posecast_cluster_rows_total")
                )
                / ticks,
                1,
            ),
            "selected": len(d) if sel == "all" else len(sel),
            "characters": len(d),
            "create_seconds": round(create_s, 2),
            "step_p50_ms": {k: round(1e3 * v, 2) for k, v in steps.items() if v},
            "budget_characters_per_tick": int(budget),
            "frames": int(lat.size),
            "latency_p50_ms": round(1e3 * float(np.percentile(lat, 50)), 1) if lat.size else None,
            "latency_p99_ms": round(1e3 * float(np.percentile(lat, 99)), 1) if lat.size else None,
            "stages_ms": {k: _stage_ms(m0, m1, v) for k, v in STAGES.items()},
            "emotion_changes": int(puts.size),
            "emotion_p50_ms": round(1e3 * float(np.percentile(puts, 50)), 1) if puts.size else None,
            "emotion_p99_ms": round(1e3 * float(np.percentile(puts, 99)), 1) if puts.size else None,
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


def _machine() -> list[int]:
    """The machine's CPU time so far, jiffies: user, nice, system, idle, iowait, irq,
    softirq, steal (``/proc/stat``; empty where there is none)."""
    try:
        with open("/proc/stat") as f:
            return [int(x) for x in f.readline().split()[1:9]]
    except (OSError, ValueError):
        return []


def _machine_shares(a: list[int], b: list[int]) -> dict[str, float] | None:
    """Shares of the machine's CPU time between two :func:`_machine` readings: busy
    (user, nice, system, irq, softirq), idle (idle, iowait) and steal (taken by the
    hypervisor for other guests: a shared host)."""
    if len(a) < 8 or len(b) < 8:
        return None
    d = [y - x for x, y in zip(a, b, strict=True)]
    total = max(1, sum(d))
    busy = d[0] + d[1] + d[2] + d[5] + d[6]
    return {"busy": round(busy / total, 3), "idle": round((d[3] + d[4]) / total, 3),
            "steal": round(d[7] / total, 3)}  # fmt: skip


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (psutil)."""
    import psutil

    t = psutil.Process(pid).cpu_times()
    return float(t.user + t.system)


def _wait_ready(urls: list[str], characters: int, seconds: float = 120.0) -> None:
    """Wait until every gateway of ``urls`` sees an alive shard and ``characters``
    characters in its directory."""
    import httpx

    t_end = time.monotonic() + seconds
    for u in urls:
        while True:
            h = httpx.get(f"{u}/v1/health", timeout=60).json()
            if any(s["alive"] for s in h["shards"]) and h["characters"] >= characters:
                break
            if time.monotonic() > t_end:
                raise RuntimeError(f"gateway {u}: no alive shard or not every character: {h}")
            time.sleep(0.2)


def _loads(cfgs: list[Any], seconds: float, pids: dict[str, int], url: str) -> dict[str, Any]:
    """Run ``run_load(cfg)`` for every config at once (threads) with one common measured
    window; returns the results and, read at the window's start and end, the CPU seconds
    of the processes ``pids`` (name -> pid) and the shards' heartbeats (NATS ``url``)."""
    from posecast_client.loadgen import LEAD, run_load

    opened = threading.Event()
    at: list[float] = []

    def action() -> None:
        at.append(time.time() + LEAD)
        opened.set()

    barrier = threading.Barrier(len(cfgs), action=action)

    def start() -> float:
        barrier.wait(timeout=max(c.setup_timeout for c in cfgs))
        return at[0]

    results: list[Any] = [None] * len(cfgs)
    failures: list[BaseException] = []

    def one(i: int) -> None:
        try:
            results[i] = run_load(cfgs[i], start)
        except BaseException as e:  # (reported below, after the other threads ended)
            failures.append(e)
            barrier.abort()

    threads = [threading.Thread(target=one, args=(i,), daemon=True) for i in range(len(cfgs))]
    for t in threads:
        t.start()
    while not opened.wait(0.2):
        if not any(t.is_alive() for t in threads):
            break
    cpu0: dict[str, float] = {}
    cpu1: dict[str, float] = {}
    hb0: dict[str, dict[str, Any]] = {}
    hb1: dict[str, dict[str, Any]] = {}
    mach0: list[int] = []
    bytes0: dict[str, tuple[int, int]] = {}
    bytes1: dict[str, tuple[int, int]] = {}
    mach1: list[int] = []
    if opened.is_set():
        time.sleep(max(0.0, at[0] - time.time()))
        cpu0 = {k: _cpu_seconds(v) for k, v in pids.items()}
        mach0 = _machine()
        bytes0 = _connection_bytes(url)
        hb0 = asyncio.run(_heartbeats(url))
        time.sleep(max(0.0, at[0] + seconds - time.time()))
        cpu1 = {k: _cpu_seconds(v) for k, v in pids.items()}
        mach1 = _machine()
        bytes1 = _connection_bytes(url)
        hb1 = asyncio.run(_heartbeats(url))
    for t in threads:
        t.join()
    if failures:
        raise RuntimeError(f"a load did not run: {failures[0]}") from failures[0]
    return {
        "results": results,
        "cpu_seconds": {k: cpu1[k] - cpu0[k] for k in cpu0},
        "skipped_ticks": {k: v["skipped"] - hb0.get(k, v)["skipped"] for k, v in hb1.items()},
        "load_1min": os.getloadavg()[0],
        "machine_cpu": _machine_shares(mach0, mach1),
        "bus": _bus_rates(bytes0, bytes1, seconds),
    }


def _connection_bytes(url: str) -> dict[str, tuple[int, int]]:
    """Per client connection of the nats-server at ``url`` (by its name, e.g.
    ``posecast-shard-s1``): the bytes NATS has received from it and sent to it so far
    (its monitoring's ``/connz``); empty when that cannot be read."""
    import httpx

    mon = _MONITOR.get(url)
    if mon is None:
        return {}
    try:
        conns = httpx.get(f"{mon}/connz?limit=1024", timeout=5.0).json()["connections"]
    except (httpx.HTTPError, ValueError, KeyError):
        return {}
    out: dict[str, tuple[int, int]] = {}
    for c in conns:
        name = str(c.get("name", ""))
        a, b = out.get(name, (0, 0))
        out[name] = (a + int(c.get("in_bytes", 0)), b + int(c.get("out_bytes", 0)))
    return out


def _bus_rates(
    b0: dict[str, tuple[int, int]], b1: dict[str, tuple[int, int]], seconds: float
) -> dict[str, float | None]:
    """MB/s NATS received from the shards and sent to the gateways between two
    :func:`_connection_bytes` readings (None when NATS's monitoring was not read)."""
    if not b0 or not b1:
        return {"shards_to_nats_mb_s": None, "nats_to_gateways_mb_s": None}

    def rate(prefix: str, i: int) -> float:
        n = sum(v[i] - b0.get(k, (0, 0))[i] for k, v in b1.items() if k.startswith(prefix))
        return round(n / seconds / 1e6, 2)

    return {"shards_to_nats_mb_s": rate("posecast-shard-", 0),
            "nats_to_gateways_mb_s": rate("posecast-gateway-", 1)}  # fmt: skip


def _r(x: float | None, nd: int = 2) -> float | None:
    return None if x is None else round(float(x), nd)


def _gateway_setup(
    gateways: int, args: argparse.Namespace, binary: str, root: Path
) -> dict[str, Any]:
    """One shard at 60 Hz, ``gateways`` gateways, the subscribers split over them (see
    the module docstring); returns the setup's figures."""
    from posecast_client.loadgen import LoadConfig, character_ids, default_processes

    procs: list[_Proc] = []
    try:
        url = _nats(binary, root, f"g{gateways}", procs)
        cmd = [*_serve(args, url), "--tick-rate", "60"]
        shard = _Proc([*cmd, "--role", "engine", "--shard-id", "s1"], root / f"g{gateways}-s1.log")
        procs.append(shard)
        shard.wait_for(r"posecast: engine shard")
        gws = [
            _Proc([*cmd, *GATEWAY], root / f"g{gateways}-gw{i + 1}.log") for i in range(gateways)
        ]
        procs.extend(gws)
        urls = [g.wait_for(r"posecast: listening on (http://\S+)") for g in gws]
        _wait_ready(urls[:1], 0)
        asyncio.run(_create(urls[0], character_ids(args.characters)))
        _wait_ready(urls, args.characters)
        per = [
            args.subscribers // gateways + (1 if i < args.subscribers % gateways else 0)
            for i in range(gateways)
        ]
        cfgs = [
            LoadConfig(
                url=u,
                characters=args.characters,
                subscribers=n,
                dialogue_managers=0,
                seconds=args.seconds,
                processes=args.processes or default_processes(),
                encoding="q16",
                create=False,
                seed=i,
            )
            for i, (u, n) in enumerate(zip(urls, per, strict=True))
        ]
        for c in cfgs:
            c.check()
        pids = {f"gw{i + 1}": g.p.pid for i, g in enumerate(gws)}
        pids |= {"shard": shard.p.pid, "nats": procs[0].p.pid}
        run = _loads(cfgs, args.seconds, pids, url)
    finally:
        for p in reversed(procs):
            p.stop()
    cores = min(1.0, args.cores_per_gateway)
    out_g = []
    for i, r in enumerate(run["results"]):
        cpu = run["cpu_seconds"][f"gw{i + 1}"]
        sent = float(r.server.get("frames_sent_total", 0.0))
        frames = int(r.latency_ms.get("count", 0))
        out_g.append(
            {
                "gateway": f"gw{i + 1}",
                "subscribers": per[i],
                "subscribers_connected": r.subscribers_connected,
                "tick_rate": _r(r.tick_rate_achieved),
                "frames_delivered": frames,
                "frames_delivered_per_second": _r(frames / args.seconds, 1),
                "frames_per_second_per_subscriber": {
                    k: _r(r.frames_per_second_per_subscriber[k]) for k in ("mean", "min")
                },
                "latency_p50_ms": _r(r.latency_ms.get("p50"), 1),
                "latency_p99_ms": _r(r.latency_ms.get("p99"), 1),
                "frames_sent": int(sent),
                "frames_skipped": int(r.server.get("frames_dropped_total", 0.0)),
                "cpu_seconds": _r(cpu, 3),
                "cpu_share": _r(cpu / args.seconds, 3),
                "frames_per_cpu_second": _r(sent / cpu, 1) if cpu > 0 else None,
                "cpu_us_per_frame": _r(1e6 * cpu / sent, 2) if sent > 0 else None,
                "errors": len(r.errors),
                "first_errors": r.errors[:3],
            }
        )
    delivered = sum(g["frames_delivered"] for g in out_g) / args.seconds
    connected = sum(g["subscribers_connected"] for g in out_g)
    rates = [g["tick_rate"] for g in out_g if g["tick_rate"] is not None]
    return {
        "gateways": gateways,
        "characters": args.characters,
        "subscribers": args.subscribers,
        "seconds": args.seconds,
        "tick_rate": _r(sum(rates) / len(rates)) if rates else None,
        "frames_delivered_per_second": _r(delivered, 1),
        "frames_per_second_per_subscriber": _r(delivered / connected) if connected else None,
        "latency_p50_ms": [g["latency_p50_ms"] for g in out_g],
        "latency_p99_ms": [g["latency_p99_ms"] for g in out_g],
        "capacity_frames_per_second": _r(
            sum(cores * (g["frames_per_cpu_second"] or 0.0) for g in out_g), 1
        ),
        "cores_per_gateway": cores,
        "per_gateway": out_g,
        "shard_cpu_seconds": _r(run["cpu_seconds"]["shard"], 3),
        "shard_skipped_ticks": run["skipped_ticks"],
        "nats_cpu_seconds": _r(run["cpu_seconds"]["nats"], 3),
        **run["bus"],
        "clients_cpu_seconds": _r(sum(r.clients_cpu_seconds for r in run["results"])),
        "load_1min": _r(run["load_1min"]),
        "machine_cpu": run["machine_cpu"],
    }


def _counts(text: str, what: str) -> list[int]:
    try:
        out = [int(x) for x in text.split(",")]
    except ValueError:
        raise ValueError(f"--{what} takes counts like 1,2, not {text!r}") from None
    if not out or min(out) < 1:
        raise ValueError(f"--{what}: every count must be >= 1, got {text!r}")
    return out


def _run_gateways(args: argparse.Namespace) -> int:
    try:
        counts = _counts(args.gateways, "gateways")
        if args.shards is not None:
            raise ValueError("--shards and --gateways are two benchmarks: give one")
        if args.emotion_rate:
            raise ValueError("--emotion-rate goes with --shards, not --gateways")
        args.characters = 20 if args.characters is None else args.characters
        if not 1 <= args.characters <= 100_000:
            raise ValueError(f"--characters must be in 1..100000, got {args.characters}")
        if args.subscribers < max(counts):
            raise ValueError(f"--subscribers must be >= the gateways ({max(counts)})")
        if not 0 < args.seconds <= 3600:
            raise ValueError(f"--seconds must be in (0, 3600], got {args.seconds}")
        if args.processes is not None and not 1 <= args.processes <= 64:
            raise ValueError(f"--processes must be in 1..64, got {args.processes}")
        if not (np.isfinite(args.cores_per_gateway) and args.cores_per_gateway > 0):
            raise ValueError(f"--cores-per-gateway must be > 0, got {args.cores_per_gateway}")
    except ValueError as e:
        print(f"posecast bench cluster: error: {e}", file=sys.stderr)
        return 2
    binary = _binary(args)
    if binary is None:
        return 2
    out: dict[str, Any] = {
        "benchmark": "gateways",
        "machine": {"cpus": os.cpu_count(), "load": os.getloadavg()},
        "setups": [],
    }
    with tempfile.TemporaryDirectory(prefix="posecast-bench-gateways-") as tmp:
        for g in counts:
            r = _gateway_setup(g, args, binary, Path(tmp))
            out["setups"].append(r)
            if not args.json:
                print(json.dumps(r), flush=True)
    s = out["setups"]
    for r in s[1:]:
        for key, name in (("frames_delivered_per_second", "delivered_scaling"),
                          ("capacity_frames_per_second", "capacity_scaling")):  # fmt: skip
            r[name] = _r(r[key] / s[0][key]) if s[0][key] else None
    if len(s) >= 2:
        out["delivered_scaling"] = s[-1]["delivered_scaling"]
        out["capacity_scaling"] = s[-1]["capacity_scaling"]
    out["machine"]["load_after"] = os.getloadavg()
    print(json.dumps(out))
    return 0


def _binary(args: argparse.Namespace) -> str | None:
    """The nats-server binary (``--nats-server``, else PATH), or None (said on stderr)."""
    binary = args.nats_server or shutil.which("nats-server") or "/usr/sbin/nats-server"
    if not os.path.exists(binary):
        print("posecast bench cluster: nats-server not found (--nats-server)", file=sys.stderr)
        return None
    return str(binary)


def run(args: argparse.Namespace) -> int:
    if args.gateways is not None:
        return _run_gateways(args)
    try:
        counts = _counts(args.shards or "1,2", "shards")
        args.characters = 5000 if args.characters is None else args.characters
        if not 1 <= args.characters <= 100_000:
            raise ValueError(f"--characters must be in 1..100000, got {args.characters}")
        if not 0 < args.seconds <= 3600:
            raise ValueError(f"--seconds must be in (0, 3600], got {args.seconds}")
        if not 0 <= args.emotion_rate <= 10_000:  # (NaN fails too)
            raise ValueError(f"--emotion-rate must be in [0, 10000], got {args.emotion_rate}")
        if not 0 <= args.snapshot_seconds <= 3600:  # (NaN fails too)
            raise ValueError(f"--snapshot-seconds must be in [0, 3600], got "
                             f"{args.snapshot_seconds}")  # fmt: skip
        if args.select != "all" and not (args.select.isdigit() and int(args.select) >= 1):
            raise ValueError(f"--select must be 'all' or a count >= 1, got {args.select!r}")
    except ValueError as e:
        print(f"posecast bench cluster: error: {e}", file=sys.stderr)
        return 2
    binary = _binary(args)
    if binary is None:
        return 2
    out: dict[str, Any] = {
        "machine": {"cpus": os.cpu_count(), "load": os.getloadavg()},
        "setups": [],
    }
    with tempfile.TemporaryDirectory(prefix="posecast-bench-cluster-") as tmp:
        for n in counts:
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


async def _kill_and_watch(url: str, kill: Any, seconds: float) -> dict[str, Any]:
    """Subscribe to every character on gateway ``url`` (q16), call ``kill()`` at the first
    frame, and follow the frames: when the first one lacks characters, when all are back
    (seconds after the kill), the fewest rows seen."""
    from posecast_client import connect

    client = await connect(url)
    out: dict[str, Any] = {"gap_after_s": None, "all_back_after_s": None}
    try:
        await client.subscribe(characters="all", encoding="q16")
        t_kill: float | None = None
        full = fewest = 10**9
        async for f in client.frames(timeout=30.0):
            n = sum(1 for i in f.ids if i is not None)
            if t_kill is None:
                kill()
                t_kill, full = time.monotonic(), n
                continue
            fewest = min(fewest, n)
            if n < full and out["gap_after_s"] is None:
                out["gap_after_s"] = round(time.monotonic() - t_kill, 3)
            if fewest < full and n >= full:
                out["all_back_after_s"] = round(time.monotonic() - t_kill, 3)
                break
            if time.monotonic() - t_kill > seconds:
                break
        out.update(characters=full, fewest_rows=fewest)
    finally:
        await client.close()
    return out


def _failover_once(
    args: argparse.Namespace, binary: str, root: Path, tag: str, snapshots: bool
) -> dict[str, Any]:
    import httpx

    procs: list[_Proc] = []
    try:
        url = _nats(binary, root, tag, procs)
        cmd = _serve(args, url)
        every = str(args.snapshot_seconds if snapshots else 0)
        shards = [f"s{i + 1}" for i in range(args.shards)]
        for sid in shards:
            engine = [*cmd, "--role", "engine", "--shard-id", sid, "--snapshot-seconds", every]
            procs.append(_Proc(engine, root / f"{tag}-{sid}.log"))
        for p in procs[1:]:
            p.wait_for(r"posecast: engine shard")
        gw = _Proc([*cmd, *GATEWAY], root / f"{tag}-g.log")
        procs.append(gw)
        http = gw.wait_for(r"posecast: listening on (http://\S+)")
        t0 = time.monotonic()
        while sum(1 for s in httpx.get(f"{http}/v1/health", timeout=60).json()["shards"]
                  if s["alive"]) < args.shards:  # fmt: skip
            if time.monotonic() - t0 > 60:
                raise RuntimeError("the shards never showed alive")
            time.sleep(0.2)
        n = args.characters * args.shards
        asyncio.run(_create(http, [f"b{i}" for i in range(n)]))
        _wait_ready([http], n)
        # at least one snapshot with every character, and the steps settled
        time.sleep((args.snapshot_seconds if snapshots else 0.0) + 3.0)
        hb0 = asyncio.run(_heartbeats(url))
        victim = procs[args.shards]  # (after nats-server: the last shard)
        held = int(hb0[shards[-1]]["characters"])
        watched = asyncio.run(_kill_and_watch(http, victim.p.kill, 120.0))
        t_end = time.monotonic() + 30.0
        took: dict[str, Any] = {}
        while time.monotonic() < t_end:  # the survivors' heartbeats report their takeovers
            hb = asyncio.run(_heartbeats(url))
            took = {k: hb[k].get("takeover") for k in shards[:-1] if hb[k].get("takeover")}
            if sum(t["won"] for t in took.values()) >= held:
                break
            time.sleep(0.3)
        return {
            "snapshots": snapshots,
            "killed_shard_characters": held,
            **watched,
            "takeovers": took,
            "skipped_ticks": {k: hb[k]["skipped"] - hb0[k]["skipped"] for k in shards[:-1]},
            "load_1min": round(os.getloadavg()[0], 2),
        }
    finally:
        for p in reversed(procs):
            p.stop()


def run_failover(args: argparse.Namespace) -> int:
    """``posecast bench failover``: a cluster of ``--shards`` shards with ``--characters``
    each and one gateway (a fresh nats-server each run); a subscriber of every character
    on the gateway; the last shard killed (SIGKILL) at its first frame. Per run: when the
    first frame lacks the killed shard's characters and when every one is back (seconds
    after the kill), and each survivor's own account of its takeover (its heartbeat:
    seconds after the killed shard's last heartbeat until it was confirmed dead, its
    snapshot read, the states taken from it, the directory entries claimed, the characters
    resumed and added), ticks the survivors skipped. ``--baseline``: the same without snapshots
    (each character from its spec, as before snapshots were used)."""
    try:
        if not 1 <= args.characters <= 100_000:
            raise ValueError(f"--characters must be in 1..100000, got {args.characters}")
        if not 2 <= args.shards <= 8:
            raise ValueError(f"--shards must be in 2..8, got {args.shards}")
        if not 0.5 <= args.snapshot_seconds <= 60:  # (NaN fails too)
            raise ValueError(f"--snapshot-seconds must be in [0.5, 60], got "
                             f"{args.snapshot_seconds}")  # fmt: skip
        if not 1 <= args.runs <= 50:
            raise ValueError(f"--runs must be in 1..50, got {args.runs}")
    except ValueError as e:
        print(f"posecast bench failover: error: {e}", file=sys.stderr)
        return 2
    binary = _binary(args)
    if binary is None:
        return 2
    out: dict[str, Any] = {"benchmark": "failover", "characters_per_shard": args.characters,
                           "shards": args.shards, "snapshot_seconds": args.snapshot_seconds,
                           "machine": {"cpus": os.cpu_count(), "load": os.getloadavg()},
                           "runs": []}  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="posecast-bench-failover-") as tmp:
        for i in range(args.runs):
            for snapshots in (True, False) if args.baseline else (True,):
                tag = f"r{i}{'s' if snapshots else 'f'}"
                r = _failover_once(args, binary, Path(tmp), tag, snapshots)
                out["runs"].append(r)
                if not args.json:
                    print(json.dumps(r), flush=True)
    for snapshots in (True, False):
        back = [r["all_back_after_s"] for r in out["runs"] if r["snapshots"] == snapshots]
        if back and None not in back:
            key = "from_snapshot" if snapshots else "from_spec"
            out[f"all_back_after_s_{key}"] = {"min": min(back), "median": float(np.median(back)),
                                              "max": max(back)}  # fmt: skip
    out["machine"]["load_after"] = os.getloadavg()
    print(json.dumps(out))
    return 0

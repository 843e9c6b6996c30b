"""The pose stream of a real ``posecast serve`` under load: frames at the tick rate for every
subscriber, a stalled subscriber dropped without slowing the others, selections, the
character table, encodings, and a graceful shutdown."""

from __future__ import annotations

import asyncio
import json
import os
import socket
import time
import uuid
from typing import Any

import httpx
import numpy as np
import pytest
from conftest import ADMIN_KEY, STREAM_KEY, STRICT_KEYS, RunningServer
from websockets.asyncio.client import connect as ws_connect
from websockets.client import ClientProtocol
from websockets.exceptions import ConnectionClosed
from websockets.frames import Frame as WsFrame
from websockets.frames import Opcode
from websockets.protocol import State
from websockets.uri import parse_uri

from posecast.engine.idle.profile import PRESETS
from posecast_client import Box, Region, connect
from posecast_protocol import decode_frame, parse_server_message
from posecast_protocol.wire import BinaryKind, binary_kind

#: Seconds the load test streams (the issue's figure is 30; CI runs 10).
LOAD_SECONDS = float(os.environ.get("POSECAST_TEST_LOAD_SECONDS", "10"))
LOAD_CHARACTERS = 100
LOAD_SUBSCRIBERS = 50


def _h(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


async def _create(url: str, key: str, specs: list[dict[str, Any]]) -> None:
    limits = httpx.Limits(max_connections=16)
    async with httpx.AsyncClient(
        base_url=url, headers=_h(key), limits=limits, timeout=httpx.Timeout(30.0, pool=None)
    ) as c:
        rs = await asyncio.gather(*(c.post("/v1/characters", json=s) for s in specs))
    bad = [r.text for r in rs if r.status_code != 201]
    assert not bad, bad[:3]


async def _delete(url: str, key: str, ids: list[str]) -> None:
    limits = httpx.Limits(max_connections=16)
    async with httpx.AsyncClient(
        base_url=url, headers=_h(key), limits=limits, timeout=httpx.Timeout(30.0, pool=None)
    ) as c:
        await asyncio.gather(*(c.delete(f"/v1/characters/{i}") for i in ids))


def _metrics(url: str, key: str | None) -> dict[str, float]:
    text = httpx.get(f"{url}/metrics", headers=_h(key) if key else {}).text
    out = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            name, value = line.rsplit(" ", 1)
            out[name] = float(value)
    return out


def _histogram_quantile(m: dict[str, float], name: str, q: float, since: dict[str, float]) -> float:
    """Upper bucket bound holding quantile q of the observations made after ``since``."""
    buckets = sorted(
        (float(k.split('le="')[1].rstrip('"}')), v - since.get(k, 0.0))
        for k, v in m.items()
        if k.startswith(f"{name}_bucket")
    )
    total = buckets[-1][1]
    for bound, count in buckets:
        if count >= q * total:
            return bound
    return float("inf")


def test_load_100_characters_50_subscribers(service: RunningServer, record_property: Any) -> None:
    """Every subscriber receives every frame, consecutively, at the tick rate; latency
    from the tick's scheduled time to receipt is reported."""
    url = service.url
    tag = uuid.uuid4().hex[:6]
    ids = [f"load{tag}-{i:03d}" for i in range(LOAD_CHARACTERS)]
    specs = [
        {
            "id": c,
            "profile": ["default", "calm", "restless", "fidgety", "stoic"][i % 5],
            "position": [float(i % 10), 0.0, float(i // 10)],
            "emotion": {"evaluation": float(np.cos(i)) * 0.7, "activation": float(np.sin(i)) * 0.7},
        }
        for i, c in enumerate(ids)
    ]

    async def run() -> tuple[list[dict[str, Any]], dict[str, float], dict[str, float]]:
        await _create(url, ADMIN_KEY, specs)
        clients = await asyncio.gather(
            *(connect(url, STREAM_KEY, queue_size=4096) for _ in range(LOAD_SUBSCRIBERS))
        )
        await asyncio.gather(*(c.subscribe(characters=ids) for c in clients))
        before = _metrics(url, ADMIN_KEY)
        stats: list[dict[str, Any]] = [
            {"numbers": [], "latency": [], "received": [], "counts": set()} for _ in clients
        ]

        async def consume(i: int) -> None:
            st = stats[i]
            async for f in clients[i].frames():
                st["numbers"].append(f.frame_number)
                st["latency"].append(f.latency)
                st["received"].append(f.received_at)
                st["counts"].add(f.header.count)

        tasks = [asyncio.create_task(consume(i)) for i in range(len(clients))]
        t0 = time.monotonic()
        await asyncio.sleep(LOAD_SECONDS)
        elapsed = time.monotonic() - t0
        after = _metrics(url, ADMIN_KEY)
        for c in clients:
            await c.close()
        await asyncio.gather(*tasks, return_exceptions=True)
        await _delete(url, ADMIN_KEY, ids)
        for st in stats:
            st["elapsed"] = elapsed
        return stats, before, after

    stats, before, after = asyncio.run(run())
    rate = 30.0
    lat = np.concatenate([np.asarray(s["latency"]) for s in stats]) * 1e3
    achieved = []
    for s in stats:
        n = np.asarray(s["numbers"])
        assert n.size >= 0.7 * rate * s["elapsed"], (n.size, s["elapsed"])
        # (0.7: on a shared 2-vCPU machine 221 of 300 arrived once; the rate is the benchmarks')
        gaps = np.flatnonzero(np.diff(n) != 1)
        assert gaps.size == 0, f"frame numbers not consecutive: {n[gaps[:5]]} -> {n[gaps[:5] + 1]}"
        assert s["counts"] == {LOAD_CHARACTERS}
        t = np.asarray(s["received"])
        achieved.append((n.size - 1) / (t[-1] - t[0]))
    figures = {
        "subscribers": len(stats),
        "characters": LOAD_CHARACTERS,
        "seconds": round(stats[0]["elapsed"], 2),
        "frames_per_subscriber_per_s": round(float(np.mean(achieved)), 2),
        "latency_p50_ms": round(float(np.percentile(lat, 50)), 2),
        "latency_p99_ms": round(float(np.percentile(lat, 99)), 2),
        "latency_max_ms": round(float(lat.max()), 2),
        "ticks_skipped": after["posecast_ticks_skipped_total"]
        - before["posecast_ticks_skipped_total"],
        "frames_dropped": after["posecast_frames_dropped_total"]
        - before["posecast_frames_dropped_total"],
        "tick_lateness_p99_ms_bound": 1e3
        * _histogram_quantile(after, "posecast_tick_lateness_seconds", 0.99, before),
        "tick_duration_p99_ms_bound": 1e3
        * _histogram_quantile(after, "posecast_tick_duration_seconds", 0.99, before),
        "frames_encoded_per_tick": (
            after["posecast_frames_encoded_total"] - before["posecast_frames_encoded_total"]
        )
        / max(1.0, after["posecast_ticks_total"] - before["posecast_ticks_total"]),
    }
    ticks = after["posecast_ticks_total"] - before["posecast_ticks_total"]
    server_rate = ticks / stats[0]["elapsed"]
    figures["server_ticks_per_s"] = round(server_rate, 2)
    figures["send_delay_p99_ms_bound"] = 1e3 * _histogram_quantile(
        after, "posecast_frame_send_delay_seconds", 0.99, before
    )
    record_property("load", json.dumps(figures))
    print("\nload test:", json.dumps(figures))
    # Every subscriber received every tick the server ran (no gaps, above) at its pace;
    # the server kept (nearly) 30 Hz: skipped deadlines are counted, never made up (0.7, as
    # above: 25.4 Hz once on a loaded CI host, the 50 clients on the same 2 vCPUs).
    assert server_rate >= 0.7 * rate, figures
    assert figures["frames_per_subscriber_per_s"] >= 0.95 * server_rate, figures
    assert figures["frames_per_subscriber_per_s"] <= 1.05 * rate, figures
    assert figures["frames_dropped"] == 0, figures
    # The 50 identical subscriptions form one group: one encoding per tick.
    assert figures["frames_encoded_per_tick"] < 1.5, figures


class RawSubscriber:
    """A WebSocket client on a plain blocking socket (websockets' sans-I/O protocol), so
    that "stops reading" means exactly that: nothing reads the socket until ``read_all``.
    Its receive buffer is small (16 KiB), so the server notices the stall soon."""

    def __init__(self, url: str, path: str) -> None:
        host, port = url.removeprefix("http://").rsplit(":", 1)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16384)
        self.sock.settimeout(10.0)
        self.sock.connect((host, int(port)))
        self.proto = ClientProtocol(parse_uri(f"ws://{host}:{port}{path}"), max_size=None)
        self.proto.send_request(self.proto.connect())
        self._flush()
        self.messages: list[str | bytes] = []
        while self.proto.handshake_exc is None and self.proto.state is State.CONNECTING:
            self._feed(self.sock.recv(65536))
        assert self.proto.handshake_exc is None, self.proto.handshake_exc

    def _flush(self) -> None:
        for chunk in self.proto.data_to_send():
            if chunk:
                self.sock.sendall(chunk)

    def _feed(self, data: bytes) -> None:
        if data:
            self.proto.receive_data(data)
        else:
            self.proto.receive_eof()
        for ev in self.proto.events_received():
            if isinstance(ev, WsFrame) and ev.opcode is Opcode.TEXT:
                self.messages.append(ev.data.decode())
            elif isinstance(ev, WsFrame) and ev.opcode is Opcode.BINARY:
                self.messages.append(bytes(ev.data))
        self._flush()

    def send(self, msg: dict[str, Any]) -> None:
        self.proto.send_text(json.dumps(msg).encode())
        self._flush()

    def read_for(self, seconds: float) -> None:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            self._feed(self.sock.recv(65536))

    def read_all(self) -> None:
        """Read until the server closes the connection (or 10 s pass without data)."""
        while self.proto.state is not State.CLOSED:
            try:
                data = self.sock.recv(65536)
            except (TimeoutError, ConnectionResetError):
                break
            self._feed(data)
            if not data:
                break
        self.sock.close()


def test_stalled_subscriber_is_dropped_and_slows_nobody(strict_service: RunningServer) -> None:
    url = strict_service.url
    key = STRICT_KEYS["stream"]
    ids = [f"slow{uuid.uuid4().hex[:4]}-{i}" for i in range(20)]

    async def run() -> dict[str, Any]:
        await _create(url, key, [{"id": c, "position": [i * 0.8, 0, 0]} for i, c in enumerate(ids)])
        healthy = await connect(url, key)
        await healthy.subscribe(characters=ids, encoding="f32")
        stalled = await asyncio.to_thread(RawSubscriber, url, f"/v1/stream?key={key}")
        request = {
            "type": "subscribe",
            "request_id": "s",
            "characters": ids,
            "encoding": "f32",
            "world_positions": True,
        }
        await asyncio.to_thread(stalled.send, request)
        numbers: list[int] = []
        lat: list[float] = []

        async def consume() -> None:
            async for f in healthy.frames():
                numbers.append(f.frame_number)
                lat.append(f.latency)

        task = asyncio.create_task(consume())
        await asyncio.to_thread(stalled.read_for, 0.5)
        m_start = await asyncio.to_thread(_metrics, url, key)
        await asyncio.to_thread(stalled.read_for, 1.5)
        # From now on nothing reads the stalled socket.
        n_before = len(lat)
        m0 = await asyncio.to_thread(_metrics, url, key)
        t_stop = time.monotonic()
        dropped_at = None
        health: dict[str, Any] = {}
        while time.monotonic() - t_stop < 20.0:
            await asyncio.sleep(0.1)
            health = await asyncio.to_thread(lambda: httpx.get(f"{url}/v1/health").json())
            if health["subscribers"] == 1:
                dropped_at = time.monotonic() - t_stop
                break
        m1 = await asyncio.to_thread(_metrics, url, key)
        assert dropped_at is not None, "the stalled subscriber was never dropped"
        # Resume reading: buffered frames, then bye (too_slow) and a 1008 close.
        await asyncio.to_thread(stalled.read_all)
        task.cancel()
        await healthy.close()
        await _delete(url, key, ids)
        texts = [parse_server_message(x) for x in stalled.messages if isinstance(x, str)]
        rcvd = stalled.proto.close_rcvd
        return {
            "numbers": numbers,
            "lat": lat,
            "n_before": n_before,
            "dropped_at": dropped_at,
            "bye": next((t for t in texts if t["type"] == "bye"), None),
            "close": (rcvd.code, rcvd.reason) if rcvd is not None else None,
            "kinds": [t["type"] for t in texts],
            "frames_read": sum(isinstance(x, bytes) for x in stalled.messages),
            "m_start": m_start,
            "m0": m0,
            "m1": m1,
            "health": health,
        }

    r = asyncio.run(run())
    # Dropped after the 1.5 s limit (plus the time the socket buffers took to fill).
    assert 1.5 <= r["dropped_at"] < 10.0, r["dropped_at"]
    assert r["bye"] is not None and r["bye"]["code"] == "too_slow", r["kinds"][-5:]
    assert "1.5 s" in r["bye"]["reason"]
    assert r["close"] == (1008, "too_slow")
    name = 'posecast_subscribers_dropped_total{reason="too_slow"}'
    assert r["m1"].get(name, 0.0) == r["m0"].get(name, 0.0) + 1
    assert r["health"]["subscribers"] == 1
    # The healthy subscriber missed nothing, and the tick kept its pace.
    n = np.asarray(r["numbers"])
    assert np.all(np.diff(n) == 1), n[np.flatnonzero(np.diff(n) != 1)[:5]]
    lat = np.asarray(r["lat"]) * 1e3
    before, during = lat[: r["n_before"]], lat[r["n_before"] :]
    assert during.size > 30
    assert np.median(during) < np.median(before) + 20.0, (np.median(before), np.median(during))

    def mean(name: str, a: dict[str, float], b: dict[str, float]) -> float:
        name = f"posecast_{name}_seconds"
        return (b[f"{name}_sum"] - a[f"{name}_sum"]) / (b[f"{name}_count"] - a[f"{name}_count"])

    # The tick neither started later nor took longer while the subscriber was stalled. A tick
    # that waited on the stalled socket would take up to the 1.5 s limit; the bounds leave room
    # for a loaded 2-core host (the test polls health meanwhile), where means moved by 1.5x.
    late_before = mean("tick_lateness", r["m_start"], r["m0"]) * 1e3
    late_during = mean("tick_lateness", r["m0"], r["m1"]) * 1e3
    dur_before = mean("tick_duration", r["m_start"], r["m0"]) * 1e3
    dur_during = mean("tick_duration", r["m0"], r["m1"]) * 1e3
    assert late_during < 2.0 * late_before + 5.0, (late_before, late_during)
    assert dur_during < 2.0 * dur_before + 5.0, (dur_before, dur_during)
    skipped = r["m1"]["posecast_ticks_skipped_total"] - r["m0"]["posecast_ticks_skipped_total"]
    ticks = r["m1"]["posecast_ticks_total"] - r["m0"]["posecast_ticks_total"]
    print(
        f"\nstalled subscriber dropped {r['dropped_at']:.2f} s after it stopped reading; "
        f"healthy subscriber latency p50 {np.median(before):.1f} ms before, "
        f"{np.median(during):.1f} ms during; tick lateness mean {late_before:.2f} ms before, "
        f"{late_during:.2f} ms during; tick duration mean {dur_before:.2f} / {dur_during:.2f} ms; "
        f"{skipped:g} of {ticks + skipped:g} deadlines skipped during the stall"
    )


def test_selections_table_and_encodings(service: RunningServer) -> None:
    url = service.url
    tag = uuid.uuid4().hex[:6]
    near = [f"sel{tag}-{i}" for i in range(3)]
    far = f"sel{tag}-far"
    # 3 m apart, and seeds whose roots stay within 0.15 m of their places for 10 s (on the
    # starter database a root may stray 1.5 m in 4 s, out of a region or into another's)
    specs = [{"id": c, "position": [100.0 + 3.0 * i, 0.0, 50.0], "seed": 101 + i}
             for i, c in enumerate(near)]  # fmt: skip
    specs.append({"id": far, "position": [-100.0, 0.0, -50.0]})

    async def run() -> dict[str, Any]:
        await _create(url, ADMIN_KEY, specs)
        c = await connect(url, STREAM_KEY)
        try:
            s_ids = await c.subscribe(
                characters=[near[0], far], encoding="f32", world_positions=True
            )
            s_reg = await c.subscribe(characters=Region(103.0, 50.0, 1.0), divisor=3)
            s_box = await c.subscribe(characters=Box(95.0, 45.0, 110.0, 55.0), encoding="pca")
            s_all = await c.subscribe(characters="all", encoding="q16", divisor=2)
            got: dict[int, list[Any]] = {0: [], 1: [], 2: [], 3: []}
            async with asyncio.timeout(30):
                async for f in c.frames():
                    got[f.subscription].append(f)
                    if all(len(v) >= 6 for v in got.values()):
                        break
            # A new character appears in the table (a delta) before the frames that use it.
            newcomer = f"sel{tag}-new"
            v0 = c.table.version
            await _create(
                url, ADMIN_KEY, [{"id": newcomer, "position": [103.0, 0, 50.0], "seed": 104}]
            )
            seen_new = None
            async with asyncio.timeout(30):  # a loaded machine
                async for f in c.frames():
                    if f.subscription == 1 and newcomer in f.ids:
                        seen_new = f
                        break
            v1 = c.table.version
            await _delete(url, ADMIN_KEY, [newcomer])
            gone = None
            async with asyncio.timeout(30):  # a loaded machine
                async for f in c.frames():
                    if f.subscription == 1 and f.header.table_version > v1:
                        gone = f
                        break
            await c.unsubscribe()
        finally:  # a timeout must not leave the socket to a later test
            await c.close()
        await _delete(url, ADMIN_KEY, [*near, far])
        return {
            "subs": (s_ids, s_reg, s_box, s_all),
            "got": got,
            "seen_new": seen_new,
            "gone": gone,
            "v0": v0,
            "v1": v1,
            "newcomer": newcomer,
        }

    r = asyncio.run(run())
    _, s_reg, s_box, s_all = r["subs"]
    assert [s["subscription"] for s in r["subs"]] == [0, 1, 2, 3]
    assert s_reg["frame_rate"] == 10.0 and s_box["k"] >= 1 and s_all["rate_divisor"] == 2
    got = r["got"]
    for f in got[0]:
        assert set(f.ids) == {near[0], far} and f.header.encoding.value == "f32"
        # The client's forward kinematics equals the server's (f32 rotations; a few ulps).
        np.testing.assert_allclose(f.fk_positions, f.world_positions, rtol=1e-6, atol=2e-5)
    for f in got[1]:
        assert f.frame_number % 3 == 0 and f.ids == [near[1]]
        x, z = f.root_positions[:, 0], f.root_positions[:, 2]
        assert np.all(np.hypot(x - 103.0, z - 50.0) <= 1.0)
    for f in got[2]:
        assert set(f.ids) == set(near) and f.rotations.shape == (3, 25, 4)
    numbers = [f.frame_number for f in got[3]]
    assert all(n % 2 == 0 for n in numbers) and np.all(np.diff(numbers) == 2)
    assert r["seen_new"] is not None and r["v1"] == (r["v0"] + 1) % 2**32
    assert r["newcomer"] not in r["gone"].ids


def test_frames_match_across_encodings(service: RunningServer) -> None:
    """q16 and pca frames of one tick decode close to its f32 frame."""
    url = service.url
    ids = [f"enc{uuid.uuid4().hex[:6]}-{i}" for i in range(4)]

    async def run() -> dict[int, dict[int, Any]]:
        await _create(url, ADMIN_KEY, [{"id": c, "position": [i, 0, 0]} for i, c in enumerate(ids)])
        c = await connect(url, STREAM_KEY)
        for enc in ("f32", "q16", "pca"):
            await c.subscribe(characters=ids, encoding=enc)
        by_tick: dict[int, dict[int, Any]] = {}
        async with asyncio.timeout(10):
            async for f in c.frames():
                by_tick.setdefault(f.frame_number, {})[f.subscription] = f
                if sum(len(v) == 3 for v in by_tick.values()) >= 5:
                    break
        await c.close()
        await _delete(url, ADMIN_KEY, ids)
        return {t: v for t, v in by_tick.items() if len(v) == 3}

    ticks = asyncio.run(run())
    for group in ticks.values():
        ref = group[0].fk_positions
        assert np.abs(group[1].fk_positions - ref).max() < 1e-3  # q16: < 1 mm
        # pca k=20: coarse. Measured over 150 ticks after the characters are created: mean
        # 0.011 m, p99 0.08 m, the largest joint error 0.20-0.40 m in the first ticks (they
        # start in a pose the basis fits less well; 0.402 once in CI), 0.06 m five seconds
        # later
        err = np.abs(group[2].fk_positions - ref)
        assert err.mean() < 0.05 and err.max() < 0.6, (err.mean(), err.max())
        assert len(group[2].data) < len(group[1].data) < len(group[0].data)


def test_msgpack_connection(service: RunningServer) -> None:
    """``?format=msgpack``: every server control message arrives as a msgpack map."""

    async def run() -> list[Any]:
        ws_url = (
            service.url.replace("http://", "ws://") + f"/v1/stream?key={STREAM_KEY}&format=msgpack"
        )
        out = []
        async with ws_connect(ws_url) as ws:
            for _ in range(3):
                out.append(await ws.recv())
            import msgpack

            await ws.send(
                msgpack.packb({"type": "subscribe", "request_id": 7, "characters": "all"})
            )
            while True:
                data = await ws.recv()
                out.append(data)
                if binary_kind(data) is BinaryKind.POSE_FRAME:
                    break
        return out

    msgs = asyncio.run(run())
    assert all(isinstance(m, bytes) for m in msgs)
    types = [parse_server_message(m)["type"] for m in msgs[:-1]]
    assert types[:3] == ["hello", "schema", "characters"] and "subscribed" in types
    sub = next(
        parse_server_message(m)
        for m in msgs
        if binary_kind(m) is BinaryKind.MSGPACK and parse_server_message(m)["type"] == "subscribed"
    )
    assert sub["request_id"] == 7
    assert decode_frame(msgs[-1]).frame_number > 0


def test_demo_crowd_and_graceful_shutdown(serve: Any) -> None:
    """``--demo``: 12 characters with different profiles and emotions, spread on the floor,
    some gesturing on a schedule; on SIGTERM every socket gets ``bye`` and a 1000 close."""
    srv = serve("--tick-rate", "20", "--demo")

    async def run() -> dict[str, Any]:
        c = await connect(srv.url)
        crowd = await c.characters()
        await c.subscribe()
        frame = await c.next_frame()
        ws_url = srv.url.replace("http://", "ws://") + "/v1/control"
        ctl = await ws_connect(ws_url)
        await ctl.recv()  # hello
        t_end = time.monotonic() + 8.0
        accepted = 0.0
        while time.monotonic() < t_end and accepted < 2:
            await asyncio.sleep(0.5)
            m = await asyncio.to_thread(_metrics, srv.url, None)
            accepted = m["posecast_bml_accepted_total"]
        code = await asyncio.to_thread(srv.stop)
        await c.wait_closed()
        last = None
        try:
            async for msg in ctl:
                last = parse_server_message(msg)
        except ConnectionClosed:
            pass
        await ctl.close()
        await c.close()
        return {
            "crowd": crowd,
            "frame": frame,
            "accepted": accepted,
            "bye": c.bye,
            "close": (c.close_code, c.close_reason),
            "ctl": (last, ctl.close_code),
            "code": code,
        }

    r = asyncio.run(run())
    crowd = r["crowd"]
    assert len(crowd) == 12 and r["frame"].header.count == 12
    assert len({c["profile"]["name"] for c in crowd}) == len(PRESETS)  # profiles cycle
    emotions = {(c["emotion"]["evaluation"], c["emotion"]["activation"]) for c in crowd}
    assert len(emotions) == 12 and all(e * e + a * a <= 1.0 for e, a in emotions)
    xz = np.array([[c["position"][0], c["position"][2]] for c in crowd])
    d = np.linalg.norm(xz[:, None] - xz[None], axis=-1) + np.eye(12) * 9
    assert d.min() >= 1.0  # nobody stands in anybody's way
    assert r["accepted"] >= 2  # the demo gestures on its own
    assert r["code"] == 0
    assert r["bye"] == {"type": "bye", "code": "shutting_down", "reason": "server shutting down"}
    assert r["close"] == (1000, "shutting_down")
    last, ctl_code = r["ctl"]
    assert last is not None and last["type"] == "bye" and ctl_code == 1000


@pytest.mark.parametrize("path", ["/v1/stream", "/v1/control"])
def test_socket_auth(service: RunningServer, path: str) -> None:
    async def attempt(query: str) -> tuple[list[dict[str, Any]], int | None, str | None]:
        ws_url = service.url.replace("http://", "ws://") + path + query
        msgs = []
        async with ws_connect(ws_url) as ws:
            try:
                async for m in ws:
                    msgs.append(parse_server_message(m))
            except ConnectionClosed:
                pass
            return msgs, ws.close_code, ws.close_reason

    for query, code in (("", "unauthorized"), ("?key=wrong-key-12345", "unauthorized")):
        msgs, close_code, reason = asyncio.run(attempt(query))
        assert [m["type"] for m in msgs] == ["error", "bye"]
        assert msgs[0]["code"] == code and msgs[1]["code"] == code
        assert close_code == 1008 and reason == code
    if path == "/v1/control":
        msgs, close_code, reason = asyncio.run(attempt(f"?key={STREAM_KEY}"))
        assert msgs[0]["code"] == "forbidden" and "control" in msgs[0]["message"]
        assert close_code == 1008 and reason == "forbidden"

"""The broadcast stream port of a real ``posecast serve`` (``service/broadcast.py``): found
through ``/v1/health`` and ``hello``, it speaks the protocol of ``WS /v1/stream`` on the HTTP
port, with byte-identical frames and the same errors; a subscriber that stops reading is
skipped, warned and closed without slowing the others; the port setting and shutdown."""

from __future__ import annotations

import asyncio
import json
import time
import uuid
from typing import Any

import httpx
import msgpack
import numpy as np
import pytest
from conftest import ADMIN_KEY, CONTROL_KEY, STREAM_KEY, STRICT_KEYS, RunningServer
from test_service_stream import RawSubscriber, _create, _delete, _metrics
from websockets.asyncio.client import connect as ws_connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from posecast.service.broadcast import stream_port_for
from posecast.service.metrics import Metrics
from posecast.service.settings import Settings
from posecast.service.ticker import Ticker
from posecast_client import Region, connect
from posecast_protocol import parse_server_message


def _stream_port(srv: RunningServer) -> int:
    port = httpx.get(f"{srv.url}/v1/health").json()["stream_port"]
    assert isinstance(port, int) and port > 0
    return port


def _ws(srv: RunningServer, port: int, query: str = "") -> str:
    host = srv.url.removeprefix("http://").rsplit(":", 1)[0]
    return f"ws://{host}:{port}/v1/stream{query}"


def test_stream_port_setting() -> None:
    assert stream_port_for(Settings(port=8765)) == 8766  # default: the next port
    assert stream_port_for(Settings(port=0)) == 0  # any free port, like the HTTP one
    assert stream_port_for(Settings(port=8765, stream_port=0)) == 0
    assert stream_port_for(Settings(port=8765, stream_port=9100)) == 9100
    assert stream_port_for(Settings(port=8765, stream_port=-1)) is None  # off
    with pytest.raises(ValueError, match="no next port"):
        stream_port_for(Settings(port=65535))
    with pytest.raises(ValueError, match="stream_port"):
        Settings(stream_port=-2)


def test_a_late_ticker_still_lets_the_loop_run() -> None:
    """Every tick blocks for two periods (an overloaded step): the ticker is always late,
    yet the loop still serves other tasks between ticks (handshakes, reads, HTTP), so a
    thousand subscribers can connect to a server that is behind."""
    metrics = Metrics()
    ticks: list[float] = []
    holder: list[Ticker] = []

    async def tick(stamp: float) -> None:
        ticks.append(stamp)
        time.sleep(0.02)
        if len(ticks) >= 30:
            holder[0]._stop.set()  # ends the ticker even if nothing else ever runs

    async def run() -> int:
        t = Ticker(100.0, tick, metrics, stamp=lambda m: m)
        holder.append(t)
        t.start()
        beats = 0
        while not t._stop.is_set():
            await asyncio.sleep(0)
            beats += 1
        await t.stop()
        return beats

    beats = asyncio.run(run())
    assert len(ticks) == 30 and metrics.ticks_skipped.get() >= 25
    assert beats >= 28, beats  # another task ran between (nearly) every two ticks


def test_frames_identical_to_the_http_ports(service: RunningServer) -> None:
    """One client on each endpoint with the same subscriptions: the same messages, and
    for every tick both received, the same frame bytes (one encoding serves both)."""
    url = service.url
    port = _stream_port(service)
    tag = uuid.uuid4().hex[:6]
    ids = [f"bc{tag}-{i}" for i in range(4)]
    # 6 m apart, and seeds whose roots stay within 0.15 m of their places for 10 s (on the
    # starter database a root may stray 1.5 m in 4 s: a random one left a 0.6 m region)
    specs = [{"id": c, "position": [200.0 + 6.0 * i, 0.0, 30.0], "seed": 101 + i}
             for i, c in enumerate(ids)]  # fmt: skip

    async def run() -> dict[str, Any]:
        await _create(url, ADMIN_KEY, specs)
        http = await connect(url, STREAM_KEY, queue_size=4096)
        fast = await connect(url, STREAM_KEY, queue_size=4096, stream_port="auto")
        subs: dict[str, list[dict[str, Any]]] = {"http": [], "fast": []}
        for name, c in (("http", http), ("fast", fast)):
            subs[name].append(await c.subscribe(characters=ids, encoding="q16"))
            subs[name].append(
                await c.subscribe(characters=ids[:2], encoding="f32", world_positions=True)
            )
            subs[name].append(await c.subscribe(characters=Region(206.0, 30.0, 1.0), divisor=3))
        got: dict[str, dict[tuple[int, int], Any]] = {"http": {}, "fast": {}}

        async def consume(name: str, c: Any) -> None:
            async for f in c.frames():
                got[name][(f.subscription, f.frame_number)] = f

        tasks = [asyncio.create_task(consume(n, c)) for n, c in (("http", http), ("fast", fast))]
        await asyncio.sleep(2.5)
        for t in tasks:
            t.cancel()
        out = {
            "subs": subs,
            "got": got,
            "hello": (http.hello, fast.hello),
            "tables": (http.table.entries, fast.table.entries),
            "fast_ws_port": fast.ws.remote_address[1],
        }
        await http.close()
        await fast.close()
        await _delete(url, ADMIN_KEY, ids)
        return out

    r = asyncio.run(run())
    assert r["fast_ws_port"] == port
    h_http, h_fast = r["hello"]
    assert h_http["stream_port"] == h_fast["stream_port"] == port
    strip = ("session", "server_time", "frame")
    assert {k: v for k, v in h_http.items() if k not in strip} == {
        k: v for k, v in h_fast.items() if k not in strip
    }
    assert r["tables"][0] == r["tables"][1]
    for a, b in zip(r["subs"]["http"], r["subs"]["fast"], strict=True):
        assert a == b  # the same subscribed answers (numbers 0, 1, 2)
    http_frames, fast_frames = r["got"]["http"], r["got"]["fast"]
    common = sorted(set(http_frames) & set(fast_frames))
    by_sub = {s: [k for k in common if k[0] == s] for s in (0, 1, 2)}
    assert len(by_sub[0]) >= 30 and len(by_sub[1]) >= 30 and len(by_sub[2]) >= 8, by_sub
    for k in common:
        assert http_frames[k].data == fast_frames[k].data, k
    # the region's frames hold ids[1] alone (its root where that tick's frame of all has it)
    for s, n in by_sub[2]:
        got = fast_frames[(s, n)].ids
        full = fast_frames.get((0, n))
        where = None
        if full is not None and ids[1] in full.ids:
            where = full.root_positions[full.ids.index(ids[1])].tolist()
        assert n % 3 == 0 and got == [ids[1]], (n, got, where)
    fast_nums = sorted(n for s, n in fast_frames if s == 0)
    assert np.all(np.diff(fast_nums) == 1)  # every tick, in order
    f = fast_frames[by_sub[1][-1]]
    assert f.header.subscription == 1 and len(f.ids) == 2
    # (float32 forward kinematics against float32 world positions: a few units in the last
    # place, 1.5e-5 m each at 200 m from the origin)
    np.testing.assert_allclose(f.fk_positions, f.world_positions, rtol=1e-6, atol=2e-5)


async def _exchange(ws_url: str, sends: list[Any], n_answers: int) -> list[Any]:
    """Connect, read hello/schema/characters, send each message, collect answers (not
    frames) until ``n_answers`` arrived."""
    out: list[Any] = []
    async with ws_connect(ws_url, max_size=None) as ws:
        for _ in range(3):
            await ws.recv()
        for m in sends:
            await ws.send(m)
        async with asyncio.timeout(10):
            while len(out) < n_answers:
                data = await ws.recv()
                if isinstance(data, bytes) and data[:2] == b"PC":
                    continue
                out.append(parse_server_message(data))
    return out


def test_same_answers_and_errors_as_the_http_port(service: RunningServer) -> None:
    port = _stream_port(service)
    http_url = service.url.replace("http://", "ws://") + f"/v1/stream?key={STREAM_KEY}"
    fast_url = _ws(service, port, f"?key={STREAM_KEY}")
    sends: list[Any] = [
        "{bad",
        b"\x01\x02",
        json.dumps({"type": "subscribe", "request_id": "u", "characters": ["nobody-xyz"]}),
        json.dumps({"type": "subscribe", "request_id": "d", "rate_divisor": 0}),
        json.dumps({"type": "subscribe", "request_id": "e", "encoding": "png"}),
        json.dumps({"type": "subscribe", "request_id": "k", "encoding": "pca", "k": 999}),
        json.dumps({"type": "unsubscribe", "request_id": "n", "subscription": 7}),
        json.dumps({"type": "teleport", "request_id": "t"}),
        json.dumps({"type": "ping", "id": "p", "client_time": 1.5}),
        json.dumps({"type": "bml", "request_id": "b", "character": "x", "block": {"id": "b"}}),
        *[json.dumps({"type": "subscribe", "request_id": f"s{i}"}) for i in range(5)],
        "x" * 70_000,
    ]

    def comparable(m: dict[str, Any]) -> dict[str, Any]:
        return {k: v for k, v in m.items() if k != "server_time"}

    a = [comparable(m) for m in asyncio.run(_exchange(http_url, sends, len(sends)))]
    b = [comparable(m) for m in asyncio.run(_exchange(fast_url, sends, len(sends)))]
    assert a == b
    codes = [m.get("code") for m in b]
    assert codes[:8] == [
        "malformed_json", "malformed_msgpack", "unknown_character", "invalid_field",
        "invalid_field", "invalid_field", "unknown_subscription", "unknown_type",
    ], codes  # fmt: skip
    assert [m.get("request_id") for m in b[2:8]] == ["u", "d", "e", "k", "n", "t"]
    assert b[8]["type"] == "pong" and b[8]["id"] == "p" and b[8]["client_time"] == 1.5
    assert b[9]["code"] == "forbidden" and "control" in b[9]["message"]  # a stream key
    kinds = [m["type"] for m in b[10:15]]
    assert kinds == ["subscribed"] * 4 + ["error"] and b[14]["code"] == "too_many_subscriptions"
    assert b[15]["code"] == "message_too_large"  # over the server's 64 KiB


@pytest.mark.parametrize(
    ("query", "code"),
    [
        ("", "unauthorized"),
        ("?key=wrong-key-12345", "unauthorized"),
        (f"?key={STREAM_KEY}&format=xml", "invalid_field"),
    ],
)
def test_refused_sockets(service: RunningServer, query: str, code: str) -> None:
    port = _stream_port(service)

    async def attempt() -> tuple[list[dict[str, Any]], int | None, str | None]:
        msgs = []
        async with ws_connect(_ws(service, port, query)) as ws:
            try:
                async for m in ws:
                    msgs.append(parse_server_message(m))
            except ConnectionClosed:
                pass
            return msgs, ws.close_code, ws.close_reason

    msgs, close_code, reason = asyncio.run(attempt())
    assert [m["type"] for m in msgs] == ["error", "bye"]
    assert msgs[0]["code"] == code
    assert close_code == 1008 and reason == msgs[1]["code"]


def test_other_paths_404_and_msgpack_and_control_scope(service: RunningServer) -> None:
    port = _stream_port(service)
    host = service.url.removeprefix("http://").rsplit(":", 1)[0]

    async def run() -> tuple[int, list[Any], list[Any]]:
        try:
            async with ws_connect(f"ws://{host}:{port}/v1/control"):
                status = 101
        except InvalidStatus as e:
            status = e.response.status_code
        raw = []
        async with ws_connect(_ws(service, port, f"?key={STREAM_KEY}&format=msgpack")) as ws:
            for _ in range(3):
                raw.append(await ws.recv())
            await ws.send(msgpack.packb({"type": "ping", "id": 9}))
            raw.append(await ws.recv())
        emotion = {"type": "emotion", "request_id": "e", "character": "nobody-xyz",
                   "evaluation": 0.1, "activation": 0.1}  # fmt: skip
        ctl = await _exchange(_ws(service, port, f"?key={CONTROL_KEY}"), [json.dumps(emotion)], 1)
        return status, raw, ctl

    status, raw, ctl = asyncio.run(run())
    assert status == 404
    assert all(isinstance(m, bytes) for m in raw)
    types = [parse_server_message(m)["type"] for m in raw]
    assert types == ["hello", "schema", "characters", "pong"]
    assert ctl[0]["code"] == "unknown_character" and ctl[0]["request_id"] == "e"


def test_stalled_subscriber_is_skipped_warned_and_closed(strict_service: RunningServer) -> None:
    """A broadcast subscriber that stops reading: frames skipped (counted, warned), closed
    with bye too_slow after the 1.5 s limit; a healthy subscriber misses nothing."""
    url = strict_service.url
    port = _stream_port(strict_service)
    key = STRICT_KEYS["stream"]
    ids = [f"bslow{uuid.uuid4().hex[:4]}-{i}" for i in range(20)]

    async def run() -> dict[str, Any]:
        await _create(url, key, [{"id": c, "position": [i * 0.8, 0, 0]} for i, c in enumerate(ids)])
        healthy = await connect(url, key, stream_port=port)
        await healthy.subscribe(characters=ids, encoding="f32")
        stalled = await asyncio.to_thread(
            RawSubscriber, f"http://127.0.0.1:{port}", f"/v1/stream?key={key}"
        )
        request = {"type": "subscribe", "request_id": "s", "characters": ids,
                   "encoding": "f32", "world_positions": True}  # fmt: skip
        await asyncio.to_thread(stalled.send, request)
        numbers: list[int] = []

        async def consume() -> None:
            async for f in healthy.frames():
                numbers.append(f.frame_number)

        task = asyncio.create_task(consume())
        await asyncio.to_thread(stalled.read_for, 1.0)
        m0 = await asyncio.to_thread(_metrics, url, key)
        t_stop = time.monotonic()  # from now on nothing reads the stalled socket
        dropped_at = None
        while time.monotonic() - t_stop < 20.0:
            await asyncio.sleep(0.1)
            health = await asyncio.to_thread(lambda: httpx.get(f"{url}/v1/health").json())
            if health["subscribers"] == 1:
                dropped_at = time.monotonic() - t_stop
                break
        m1 = await asyncio.to_thread(_metrics, url, key)
        assert dropped_at is not None, "the stalled subscriber was never dropped"
        await asyncio.to_thread(stalled.read_all)
        task.cancel()
        await healthy.close()
        await _delete(url, key, ids)
        texts = [parse_server_message(x) for x in stalled.messages if isinstance(x, str)]
        rcvd = stalled.proto.close_rcvd
        return {"numbers": numbers, "dropped_at": dropped_at, "texts": texts, "m0": m0,
                "m1": m1, "close": (rcvd.code, rcvd.reason) if rcvd is not None else None,
                "frames_read": sum(isinstance(x, bytes) for x in stalled.messages)}  # fmt: skip

    r = asyncio.run(run())
    assert 1.5 <= r["dropped_at"] < 10.0, r["dropped_at"]
    warnings = [t for t in r["texts"] if t["type"] == "warning"]
    assert warnings and warnings[0]["code"] == "frames_dropped", [t["type"] for t in r["texts"]]
    assert "bytes wait to be sent" in warnings[0]["message"]
    bye = r["texts"][-1]
    assert bye["type"] == "bye" and bye["code"] == "too_slow" and "1.5 s" in bye["reason"]
    assert r["close"] == (1008, "too_slow")
    name = 'posecast_subscribers_dropped_total{reason="too_slow"}'
    assert r["m1"].get(name, 0.0) == r["m0"].get(name, 0.0) + 1
    assert r["m1"]["posecast_frames_dropped_total"] > r["m0"]["posecast_frames_dropped_total"]
    n = np.asarray(r["numbers"])
    assert n.size > 60 and np.all(np.diff(n) == 1), n[np.flatnonzero(np.diff(n) != 1)[:5]]


def test_off_and_graceful_shutdown(serve: Any) -> None:
    """``--stream-port -1``: no port announced, clients fall back to the HTTP port, the
    load generator refuses --broadcast; on SIGTERM broadcast sockets get bye and 1000."""
    off = serve("--stream-port", "-1", "--tick-rate", "20")
    on = serve("--tick-rate", "20")

    async def run() -> dict[str, Any]:
        c_off = await connect(off.url, stream_port="auto")
        health = await c_off.health()
        await c_off.subscribe()
        frame = await c_off.next_frame()
        await c_off.close()
        c_on = await connect(on.url, stream_port="auto")
        await c_on.subscribe()
        await c_on.next_frame()
        on_port = c_on.ws.remote_address[1]
        code = await asyncio.to_thread(on.stop)
        await c_on.wait_closed()
        await c_on.close()
        return {"health": health, "hello": c_off.hello, "frame": frame, "code": code,
                "bye": c_on.bye, "close": (c_on.close_code, c_on.close_reason),
                "on_port": on_port}  # fmt: skip

    r = asyncio.run(run())
    assert r["health"]["stream_port"] is None and "stream_port" not in r["hello"]
    assert r["frame"].frame_number > 0
    assert r["on_port"] != int(on.url.rsplit(":", 1)[1])
    assert r["code"] == 0
    assert r["bye"] == {"type": "bye", "code": "shutting_down", "reason": "server shutting down"}
    assert r["close"] == (1000, "shutting_down")
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "posecast.cli", "loadtest", "--url", off.url,
                           "--broadcast", "--seconds", "1", "-S", "1", "-D", "0"],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert done.returncode == 2 and "no broadcast stream" in done.stderr, done.stderr

"""Issue 18: a cluster on a real nats-server (JetStream, temporary store, free loopback
port): two engine shards and two gateways as ``posecast serve`` processes. Placement,
routing of every operation, merged frames over real WebSockets, selections across
shards, BML feedback over a gateway's control socket, a stalled subscriber, then the
failures: a gateway killed, a shard killed (kill -9: its characters resume on the other
within 3 s, from its last snapshot, frame for frame), nats-server restarted on its store.

The tests of this module share one cluster and run in order (the failures come last).
"""

from __future__ import annotations

import asyncio
import itertools
import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from cluster_support import (
    ClusterProcess,
    NatsServer,
    first_frames,
    read_bucket,
    stages_in_order,
)
from websockets.asyncio.client import connect as ws_connect

from posecast.service.cluster.bus import id_of
from posecast_client import Box, Region, connect

pytestmark = pytest.mark.server

ADMIN = "cluster-admin-key-01"
STREAM = "cluster-stream-key-1"
H = {"X-API-Key": ADMIN}
XML = '<bml id="{b}"><gesture id="g1" lexeme="beat"/></bml>'


class Cluster:
    def __init__(self, root: Path, db: Path) -> None:
        self.root = root
        self.nats = NatsServer(root / "js", root / "nats.log")
        keys = ["--api-key", f"{ADMIN}=admin", "--api-key", f"{STREAM}=stream"]
        # (the shards get the keys too, as from a shared environment: they ignore them)
        common = ["--database", str(db), "--nats", self.nats.url, "--log-level", "warning",
                  *keys]  # fmt: skip
        self.common = common
        self.shards: dict[str, ClusterProcess] = {}
        for s in ("s1", "s2"):
            self.add_shard(s)
        for sh in self.shards.values():  # the clock and buckets exist before the gateways
            sh.ready()
        self.gateways = [
            ClusterProcess([*common, "--role", "gateway", "--port", "0", "--stream-port", "0",
                            *(["--demo", "3"] if i == 1 else []),
                            "--slow-subscriber-seconds", "1.5",
                            "--stream-send-buffer-bytes", "65536"], root / f"g{i}.log")
            for i in (1, 2)
        ]  # fmt: skip
        self.urls = [g.url for g in self.gateways]

    def add_shard(self, s: str) -> ClusterProcess:
        p = ClusterProcess([*self.common, "--role", "engine", "--shard-id", s,
                            "--snapshot-seconds", "1"], self.root / f"{s}.log")  # fmt: skip
        self.shards[s] = p
        return p

    def close(self) -> None:
        for p in [*self.gateways, *self.shards.values()]:
            p.stop()
        self.nats.stop()


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory, starter_db_file: Path) -> Iterator[Cluster]:
    c = Cluster(tmp_path_factory.mktemp("cluster"), starter_db_file)
    try:
        _wait(lambda: all(s["alive"] for s in _health(c.urls[0])["shards"])
              and len(_health(c.urls[0])["shards"]) == 2, 30.0, "both shards alive")  # fmt: skip
        # g1's --demo crowd: 3 characters, once (only into an empty cluster)
        _wait(lambda: _health(c.urls[1])["characters"] == 3, 30.0, "the demo crowd")
        yield c
    finally:
        c.close()


def _health(url: str) -> dict[str, Any]:
    return httpx.get(f"{url}/v1/health", timeout=10).json()  # type: ignore[no-any-return]


def _wait(cond: Any, seconds: float, what: str) -> float:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > seconds:
            pytest.fail(f"not within {seconds} s: {what}")
        time.sleep(0.05)
    return time.monotonic() - t0


def _owners(url: str) -> dict[str, str]:
    """Character -> shard, from each shard's own list (through the gateway)."""
    out = {}
    for c in httpx.get(f"{url}/v1/characters", headers=H, timeout=20).json()["characters"]:
        out[c["id"]] = c
    return out


def _directory(c: Cluster) -> dict[str, str]:
    """The directory as NATS holds it: character id -> shard."""
    return {id_of(k): v["shard"] for k, v in _bucket(c, "posecast-directory").items()}


def _heartbeats(c: Cluster) -> dict[str, dict[str, Any]]:
    """Each shard's heartbeat as NATS holds it."""
    return _bucket(c, "posecast-shards")


def _bucket(c: Cluster, name: str) -> dict[str, Any]:
    """Every live entry of KV bucket ``name``: key -> JSON value."""
    return read_bucket(c.nats.url, name)


async def _frames(url: str, n: int, **sub: Any) -> list[Any]:
    return await first_frames(url, STREAM, n, **sub)


# ---------------------------------------------------------------------- placement
def test_placement_never_twice_and_spread(cluster: Cluster) -> None:
    g1, g2 = cluster.urls
    ids = [f"p{i}" for i in range(10)]

    async def race() -> list[tuple[str, int]]:
        async with httpx.AsyncClient(headers=H, timeout=30) as h:
            reqs = []
            for i, cid in enumerate(ids):  # each id asked of both gateways at once
                body = {"id": cid, "position": [float(i), 0.0, 0.0], "name": f"P {i}"}
                reqs += [h.post(f"{g}/v1/characters", json=body) for g in (g1, g2)]
            rs = await asyncio.gather(*reqs)
        return [(r.json().get("id") or r.json()["error"]["code"], r.status_code) for r in rs]

    got = asyncio.run(race())
    for i, cid in enumerate(ids):
        pair = sorted(s for _, s in got[2 * i : 2 * i + 2])
        assert pair == [201, 409], (cid, got[2 * i : 2 * i + 2])
    d = _directory(cluster)
    assert set(ids) <= set(d)
    spread = {s: sum(1 for c in ids if d[c] == s) for s in ("s1", "s2")}
    assert min(spread.values()) >= 3, spread  # placed on the shard with fewer characters
    # ids left out come from one counter: no two gateways give the same
    made = [httpx.post(f"{g}/v1/characters", headers=H, json={}, timeout=30).json()["id"]
            for g in (g1, g2, g1, g2)]  # fmt: skip
    assert len(set(made)) == 4 and all(m.startswith("c") for m in made), made
    h = _health(g2)
    assert h["role"] == "gateway" and h["characters"] == 14 + 3
    assert {s["id"] for s in h["shards"]} == {"s1", "s2"}
    assert all(s["alive"] and s["tick"] is not None for s in h["shards"])
    assert sum(s["characters"] for s in h["shards"]) == 14 + 3
    assert {c for c in _directory(cluster) if c.startswith("demo")} == {
        "demo01",
        "demo02",
        "demo03",
    }


# ---------------------------------------------------------------------- routing
def test_routing_of_every_operation(cluster: Cluster) -> None:
    g1, g2 = cluster.urls
    d = _directory(cluster)
    a = next(c for c in sorted(d) if d[c] == "s1" and c.startswith("p"))
    b = next(c for c in sorted(d) if d[c] == "s2" and c.startswith("p"))
    with httpx.Client(headers=H, timeout=30) as h:
        for cid in (a, b):
            r = h.get(f"{g2}/v1/characters/{cid}")
            assert r.status_code == 200 and r.json()["id"] == cid
            assert r.json()["index"] is not None
            r = h.patch(f"{g1}/v1/characters/{cid}", json={"position": [5.0, 0.0, 5.0],
                                                          "name": f"moved {cid}"})  # fmt: skip
            assert r.status_code == 200 and r.json()["position"] == [5.0, 0.0, 5.0]
            assert h.get(f"{g2}/v1/characters/{cid}").json()["name"] == f"moved {cid}"
            r = h.put(f"{g2}/v1/characters/{cid}/emotion",
                      json={"evaluation": 0.5, "activation": -0.25})  # fmt: skip
            assert r.status_code == 200 and r.json()["evaluation"] == 0.5, r.text
            r = h.post(f"{g1}/v1/characters/{cid}/bml", content=XML.format(b=f"b{cid}"),
                       headers={"content-type": "application/xml"})  # fmt: skip
            assert r.status_code == 202 and r.json()["block_id"] == f"b{cid}", r.text
            r = h.get(f"{g2}/v1/characters/{cid}/bml/b{cid}", params={"wait": 15})
            assert r.status_code == 200 and r.json()["done"], r.text
            kinds = [f["feedback"] for f in r.json()["feedback"]]
            assert "blockProgress" in kinds or "predictionFeedback" in kinds, kinds
            r = h.get(f"{g1}/v1/characters/{cid}/timeline", params={"seconds": 5})
            assert r.status_code == 200 and r.json()["character"] == cid
            assert any(bl["block_id"] == f"b{cid}" for bl in r.json()["blocks"]), r.json()
        # the shard's errors come back as they are
        r = h.put(f"{g1}/v1/characters/{a}/emotion", json={"evaluation": 5, "activation": 0})
        assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_emotion"
        assert "'evaluation' must lie in [-1, 1], got 5" in r.json()["error"]["message"]
        r = h.post(f"{g1}/v1/characters/{b}/bml", content=XML.format(b="x").replace(
            "beat", "nosuchlexeme"), headers={"content-type": "application/xml"})  # fmt: skip
        assert r.status_code == 422 and r.json()["error"]["code"] == "unknown_lexeme", r.text
        r = h.get(f"{g1}/v1/characters/{b}/bml/nosuchblock")
        assert r.status_code == 404 and r.json()["error"]["code"] == "unknown_block"
        r = h.get(f"{g1}/v1/characters/nobody")
        assert r.status_code == 404 and r.json()["error"] == {
            "code": "unknown_character", "message": "no character 'nobody'"}  # fmt: skip
        r = h.post(f"{g2}/v1/characters", json={"id": "bad", "profile": "nosuchpreset"})
        assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_field"
        assert "bad" not in _directory(cluster)  # a refused create leaves no placement
        # keys and scopes are the gateway's
        r = httpx.post(f"{g1}/v1/characters", json={}, headers={"X-API-Key": STREAM})
        assert r.status_code == 403 and r.json()["error"]["code"] == "forbidden"
        assert httpx.get(f"{g1}/v1/characters/{a}").status_code == 401
        # delete, on the owner, through either gateway
        r = h.post(f"{g1}/v1/characters", json={"id": "gone"})
        assert r.status_code == 201
        assert h.delete(f"{g2}/v1/characters/gone").status_code == 204
        assert h.get(f"{g1}/v1/characters/gone").status_code == 404
        assert "gone" not in _directory(cluster)


def test_scene_points_vmc_and_recordings_on_a_gateway(cluster: Cluster) -> None:
    """Scene points are the cluster's (every shard's realizer knows them); VMC senders and
    recordings are a gateway's own, fed by its merged frames, across shards."""
    import socket

    g1, g2 = cluster.urls
    d = _directory(cluster)
    a = next(c for c in sorted(d) if d[c] == "s1")
    b = next(c for c in sorted(d) if d[c] == "s2")
    with httpx.Client(headers=H, timeout=30) as h:
        r = h.put(f"{g1}/v1/scene/points/stage", json={"position": [1.0, 1.6, 2.5]})
        assert r.status_code == 200 and r.json()["position"] == [1.0, 1.6, 2.5], r.text
        assert h.get(f"{g2}/v1/scene/points").json() == {"points": {"stage": [1.0, 1.6, 2.5]}}
        for cid in (a, b):  # both shards' realizers know the target at once
            r = h.post(f"{g2}/v1/characters/{cid}/bml", json={"id": f"look-{cid}", "behaviors": [
                {"type": "gaze", "id": "g", "target": "stage"}]})  # fmt: skip
            assert r.status_code == 202 and not r.json()["warnings"], r.text
        r = h.put(f"{g1}/v1/scene/points/stage", json={"position": [1.0, "x", 2.5]})
        assert r.status_code == 422
        assert h.delete(f"{g2}/v1/scene/points/stage").status_code == 204
        assert h.delete(f"{g2}/v1/scene/points/stage").status_code == 404
        assert h.get(f"{g1}/v1/scene/points").json() == {"points": {}}
        r = h.post(f"{g1}/v1/characters/{b}/bml", json={"id": "look-gone", "behaviors": [
            {"type": "gaze", "id": "g", "target": "stage"}]})  # fmt: skip
        assert r.status_code == 422 or r.json()["warnings"], r.text  # the target is gone

        # a VMC sender on a gateway streams a character of either shard
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as udp:
            udp.bind(("127.0.0.1", 0))
            udp.settimeout(10.0)
            port = udp.getsockname()[1]
            r = h.post(f"{g1}/v1/vmc", json={"host": "127.0.0.1", "port": port, "character": b})
            assert r.status_code == 201, r.text
            sender = r.json()["id"]
            packet = udp.recv(65536)
            assert b"/VMC/Ext/Bone/Pos" in packet or b"#bundle" in packet, packet[:64]
            assert h.delete(f"{g1}/v1/vmc/{sender}").status_code == 204
        r = h.post(f"{g1}/v1/vmc", json={"host": "127.0.0.1", "port": 9, "character": "nobody"})
        assert r.status_code == 404 and r.json()["error"]["code"] == "unknown_character"

        # a recording on a gateway holds characters of both shards, frame for frame
        r = h.post(f"{g2}/v1/recordings", json={"characters": [a, b], "seconds": 1.0})
        assert r.status_code == 202, r.text
        rec = r.json()
        done = h.get(f"{g2}/v1/recordings/{rec['id']}", params={"wait": 15}).json()
        assert done["status"] == "done" and done["frames"] == 30, done
        assert done["characters"] == [a, b]
        r = h.get(f"{g2}/v1/recordings/{rec['id']}/export", params={"format": "bvh",
                                                                   "character": b})  # fmt: skip
        assert r.status_code == 200 and r.text.startswith("HIERARCHY"), r.text[:200]
        # (b's poses from its first to its last in the take: a tick merged while its shard
        # was late twice running, at an end, lacks it: a CI run exported fewer than 30)
        frames = int(r.text.split("Frames:")[1].split()[0])
        assert 28 <= frames <= 30, frames
        r = h.post(f"{g2}/v1/recordings", json={"characters": ["nobody"], "seconds": 1.0})
        assert r.status_code == 404


# ---------------------------------------------------------------------- frames
def test_merged_frames_over_websocket(cluster: Cluster) -> None:
    g1, g2 = cluster.urls
    listed = _owners(g1)
    d = _directory(cluster)
    frames = asyncio.run(_frames(g2, 60, characters="all", encoding="f32"))
    nums = np.array([f.frame_number for f in frames])
    assert np.all(np.diff(nums) >= 1), nums  # one increasing sequence
    assert np.mean(np.diff(nums) == 1) > 0.9, nums  # and (nearly) every tick
    last = frames[-1]
    assert set(last.ids) == set(listed), (sorted(last.ids), sorted(listed))
    assert {d[c] for c in last.ids} == {"s1", "s2"}  # rows of both shards in one frame
    # the broadcast port carries the same merged frames
    frames_b = asyncio.run(_frames(g2.rsplit(":", 1)[0] + ":" + str(
        _health(g2)["stream_port"]), 5, characters="all"))  # fmt: skip
    assert set(frames_b[-1].ids) == set(listed)
    # both gateways number the same tick alike (one clock)
    f1 = asyncio.run(_frames(g1, 3, characters="all", encoding="f32"))
    assert abs(f1[-1].frame_number - frames[-1].frame_number) < 30 * 60
    pos = {c: p for c, p in zip(f1[-1].ids, f1[-1].root_positions, strict=True)}
    for cid, c in listed.items():
        assert np.allclose(pos[cid][[0, 2]], np.array(c["position"])[[0, 2]], atol=1.0), cid
    # the shards put the face on the bus only once a gateway has a face subscriber; the
    # gateway holds the subscription's frames until they do: every frame has it
    ff = asyncio.run(_frames(g1, 45, characters="all", channels=("body", "face")))
    with_face = [f.face_weights is not None for f in ff]
    assert all(with_face), with_face
    assert ff[-1].face_weights.shape == (len(ff[-1].ids), 52)


def _selected(frames: list[Any], want: list[str]) -> None:
    """Every frame holds only characters of ``want``, and one holds them all (a frame
    merged while a shard was late lacks that shard's: the machine is shared)."""
    assert all(set(f.ids) <= set(want) for f in frames), ([f.ids for f in frames], want)
    assert max((sorted(f.ids) for f in frames), key=len) == sorted(want), (
        [f.ids for f in frames], want)  # fmt: skip


def test_selection_across_shards(cluster: Cluster) -> None:
    g1, _ = cluster.urls
    d = _directory(cluster)
    a = next(c for c in sorted(d) if d[c] == "s1" and c.startswith("p"))
    b = next(c for c in sorted(d) if d[c] == "s2" and c.startswith("p"))
    got = asyncio.run(_frames(g1, 5, characters=[a, b], encoding="f32"))
    _selected(got, [a, b])
    # p0..p9 stand at x = i (those not moved); a region and a box across both shards
    placed = {c: p for c, p in _owners(g1).items()}
    near = sorted(c for c, v in placed.items()
                  if (v["position"][0] - 2.0) ** 2 + v["position"][2] ** 2 <= 2.6**2)  # fmt: skip
    assert {d[c] for c in near} == {"s1", "s2"}, (near, d)
    got = asyncio.run(_frames(g1, 5, characters=Region(2.0, 0.0, 2.6)))
    _selected(got, near)
    inbox = sorted(c for c, v in placed.items()
                   if 0.5 <= v["position"][0] <= 6.5 and -1 <= v["position"][2] <= 1)  # fmt: skip
    got = asyncio.run(_frames(g1, 5, characters=Box(0.5, -1.0, 6.5, 1.0)))
    _selected(got, inbox)
    assert {d[c] for c in inbox} == {"s1", "s2"}


def _rows_per_tick(urls: list[str], seconds: float = 1.5) -> list[dict[str, float]]:
    """Rows per tick part that each gateway received from each shard over ``seconds``."""

    def counts(url: str) -> dict[str, tuple[float, float]]:
        text = httpx.get(f"{url}/metrics", headers=H, timeout=10).text
        v = {x.rsplit(" ", 1)[0]: float(x.rsplit(" ", 1)[1])
             for x in text.splitlines() if x.startswith("posecast_cluster_")}  # fmt: skip
        return {s: (v.get(f'posecast_cluster_rows_total{{shard="{s}"}}', 0.0),
                    v.get(f'posecast_cluster_parts_total{{shard="{s}"}}', 0.0))
                for s in ("s1", "s2")}  # fmt: skip

    a = [counts(u) for u in urls]
    time.sleep(seconds)
    b = [counts(u) for u in urls]
    return [{s: (y[s][0] - x[s][0]) / max(1.0, y[s][1] - x[s][1]) for s in x}
            for x, y in zip(a, b, strict=True)]  # fmt: skip


def test_shards_publish_only_the_rows_gateways_select(cluster: Cluster) -> None:
    """Interest: each gateway receives from each shard the rows its own subscribers select:
    none without a subscriber, one row of that shard for a subscriber of one character,
    every row for one of all; the other gateway meanwhile none. A new subscription's first
    frame already has what it selected."""
    g1, g2 = cluster.urls
    d = _directory(cluster)
    a = next(c for c in sorted(d) if d[c] == "s1")
    on = {s: sum(1 for v in d.values() if v == s) for s in ("s1", "s2")}

    async def while_subscribed(**sub: Any) -> tuple[list[dict[str, float]], list[Any]]:
        client = await connect(g1, STREAM)
        frames: list[Any] = []
        try:
            await client.subscribe(**sub)
            async for fr in client.frames(timeout=20.0):
                frames.append(fr)
                break
            rows = await asyncio.to_thread(_rows_per_tick, [g1, g2])
        finally:
            await client.close()
        return rows, frames

    time.sleep(0.5)  # (the last test's subscribers are gone: their gateways said so)
    idle = _rows_per_tick([g1, g2])
    (one, other_one), first = asyncio.run(while_subscribed(characters=[a]))
    (every, other_all), first_all = asyncio.run(while_subscribed(characters="all"))
    none = {"s1": 0.0, "s2": 0.0}
    assert idle == [none, none], idle
    assert one == {"s1": 1.0, "s2": 0.0}, one
    assert every["s1"] >= on["s1"] - 0.5 and every["s2"] >= on["s2"] - 0.5, (every, on)
    assert other_one == none and other_all == none, (other_one, other_all)
    assert first[0].ids == [a]
    # (each shard whose part came in time has all its rows in the first frame)
    by = {s: {c for c in d if d[c] == s} for s in ("s1", "s2")}
    got = set(first_all[0].ids)
    assert got in (by["s1"] | by["s2"], by["s1"], by["s2"]), (sorted(got), by)


def test_feedback_routed_to_the_asking_socket(cluster: Cluster) -> None:
    g2 = cluster.urls[1]
    d = _directory(cluster)
    targets = [next(c for c in sorted(d) if d[c] == s and c.startswith("p")) for s in ("s1", "s2")]

    async def run(url: str) -> list[dict[str, Any]]:
        ws_url = url.replace("http://", "ws://") + f"/v1/control?key={ADMIN}"
        got: list[dict[str, Any]] = []
        async with ws_connect(ws_url) as ws:
            for i, cid in enumerate(targets):
                await ws.send(json.dumps({"type": "bml", "character": cid, "request_id": i,
                                          "xml": XML.format(b=f"fb{i}")}))  # fmt: skip
            await ws.send(json.dumps({"type": "emotion", "character": targets[1],
                                      "evaluation": 0.3, "activation": 0.1,
                                      "request_id": "e"}))  # fmt: skip
            await ws.send(json.dumps({"type": "bml", "character": "nobody", "request_id": "x",
                                      "xml": XML.format(b="fbx")}))  # fmt: skip
            t_end = time.monotonic() + 30
            ends = set()
            while len(ends) < 2 and time.monotonic() < t_end:
                m = json.loads(await asyncio.wait_for(ws.recv(), 30))
                got.append(m)
                if m["type"] == "feedback" and m.get("kind") == "blockProgress" and \
                        m["id"].endswith(":end"):  # fmt: skip
                    ends.add(m["character"])
        return got

    got = asyncio.run(run(g2))
    acks = {m["request_id"]: m for m in got if m["type"] == "ack"}
    assert acks[0]["of"] == "bml" and acks[0]["character"] == targets[0]
    assert acks[1]["character"] == targets[1] and acks["e"]["of"] == "emotion"
    fb = [m for m in got if m["type"] == "feedback" and m["request_id"] != "x"]
    assert {m["character"] for m in fb} == set(targets), fb
    # a block for no known character: refused as on one process (warning, then error)
    refusal = [m for m in got if m["type"] == "feedback" and m["request_id"] == "x"]
    assert refusal and refusal[0]["kind"] == "warningFeedback"
    assert {m["request_id"] for m in fb} >= {0, 1}
    err = next(m for m in got if m["type"] == "error")
    assert err["request_id"] == "x" and err["code"] == "unknown_character"


def test_stalled_subscriber_slows_nobody(cluster: Cluster) -> None:
    from test_service_stream import RawSubscriber

    g1, _ = cluster.urls

    async def run() -> dict[str, Any]:
        healthy = await connect(g1, STREAM)
        await healthy.subscribe("all", encoding="f32")
        stalled = await asyncio.to_thread(RawSubscriber, g1, f"/v1/stream?key={STREAM}")
        await asyncio.to_thread(
            stalled.send,
            {"type": "subscribe", "request_id": "s", "encoding": "f32", "world_positions": True},
        )
        numbers: list[int] = []

        async def consume() -> None:
            async for f in healthy.frames():
                numbers.append(f.frame_number)

        task = asyncio.create_task(consume())
        await asyncio.to_thread(stalled.read_for, 0.5)
        t0 = time.monotonic()
        n0 = len(numbers)
        dropped = None
        while time.monotonic() - t0 < 20:
            await asyncio.sleep(0.1)
            h = await asyncio.to_thread(_health, g1)
            if h["subscribers"] == 1:
                dropped = time.monotonic() - t0
                break
        await asyncio.sleep(1.0)
        elapsed = time.monotonic() - t0
        task.cancel()
        await healthy.close()
        await asyncio.to_thread(stalled.read_all)
        return {"dropped": dropped, "numbers": numbers[n0:], "elapsed": elapsed}

    r = asyncio.run(run())
    assert r["dropped"] is not None and r["dropped"] >= 1.5, r["dropped"]
    n = np.asarray(r["numbers"])
    # the healthy subscriber kept getting (nearly) every tick while the other stalled
    assert len(n) >= 0.8 * 30 * r["elapsed"], (len(n), r["elapsed"])
    assert np.all(np.diff(n) >= 1)


def test_gateway_stops_at_once_on_sigterm(cluster: Cluster) -> None:
    # A gateway has no engine: its shutdown must not wait for one to drain gestures
    # (it once hung there until SIGKILL)
    # (and its character limit is the cluster's: here, the characters there are now)
    full = len(_directory(cluster))
    gw = ClusterProcess([*cluster.common, "--role", "gateway", "--port", "0",
                         "--stream-port", "-1", "--max-characters", str(full)],
                        cluster.root / "g-term.log")  # fmt: skip
    try:
        assert "shards" in _health(gw.url)
        _wait(lambda: _health(gw.url)["characters"] == full, 10.0, "the directory read")
        r = httpx.post(f"{gw.url}/v1/characters", json={"id": "one-too-many"}, headers=H)
        assert r.status_code == 409 and r.json()["error"]["code"] == "limit_exceeded", r.text
        assert f"maximum of {full} characters" in r.json()["error"]["message"]
        assert "one-too-many" not in _directory(cluster)
        t0 = time.monotonic()
        assert gw.stop(timeout=30.0) == 0, gw.log()
        assert time.monotonic() - t0 < 10.0, gw.log()
    finally:
        gw.kill()


# ---------------------------------------------------------------------- failures
def test_gateway_loss_costs_only_its_connections(cluster: Cluster) -> None:
    g1, g2 = cluster.urls

    async def run() -> tuple[list[int], int]:
        client = await connect(g1, STREAM)
        await client.subscribe("all")
        nums: list[int] = []

        async def consume() -> None:
            async for f in client.frames():
                nums.append(f.frame_number)

        task = asyncio.create_task(consume())
        await asyncio.sleep(1.0)
        cluster.gateways[1].kill()  # kill -9 of the other gateway
        n_kill = len(nums)
        await asyncio.sleep(2.0)
        task.cancel()
        await client.close()
        return nums, n_kill

    nums, n_kill = asyncio.run(run())
    after = np.asarray(nums[n_kill:])
    assert len(after) >= 0.8 * 60 and np.all(np.diff(after) >= 1), after
    with httpx.Client(headers=H, timeout=30) as h:
        assert h.post(f"{g1}/v1/characters", json={"id": "after-gw"}).status_code == 201
        assert h.get(f"{g1}/v1/characters/after-gw").status_code == 200
    with pytest.raises(httpx.TransportError):
        httpx.get(f"{g2}/v1/health", timeout=2)


def _snapshot_of(c: Cluster, shard: str) -> bytes:
    """A shard's engine snapshot as the object store holds it."""
    import nats

    async def read() -> bytes:
        nc = await nats.connect(c.nats.url)
        try:
            obs = await nc.jetstream().object_store("posecast-blobs")
            return bytes((await obs.get(f"{shard}/engine/snapshot.npz")).data or b"")
        finally:
            await nc.close()

    return asyncio.run(read())


def _continuations(db_file: Path, blob: bytes, ids: list[str], steps: int) -> list[Any]:
    """What the characters ``ids`` of an engine snapshot do in its next ``steps`` steps:
    per step, id -> ``(J, 4)`` w, x, y, z rotations (the snapshot restored here)."""
    from posecast.engine.simulation import Simulation
    from posecast.formats.database import load_database
    from posecast.service.durable import decode_snapshot

    arrays = decode_snapshot(blob)
    sim = Simulation(load_database(db_file), tick_rate=30.0, seed=int(arrays["sim.seed"]),
                     backend="numpy")  # fmt: skip
    sim.restore(arrays)
    out = []
    for _ in range(steps):
        res = sim.step()
        row = {str(c): i for i, c in enumerate(res.ids)}
        out.append({c: np.asarray(res.poses.rotations[row[c]]) for c in ids})
    return out


def test_shard_kill_9_failover_within_3_seconds(cluster: Cluster, starter_db_file: Path) -> None:
    g1 = cluster.urls[0]
    before = _directory(cluster)
    moved = sorted(c for c in before if before[c] == "s2")
    assert moved
    specs = _owners(g1)
    # a BML block runs on one of them, sent over a control socket (its gesture 20 s
    # later: the motion until then is the snapshot's own)
    long_xml = '<bml id="lost"><gesture id="g1" lexeme="beat" start="20"/></bml>'
    told: list[dict[str, Any]] = []

    async def run() -> tuple[float, list[Any]]:
        ws = await ws_connect(g1.replace("http://", "ws://") + f"/v1/control?key={ADMIN}")
        await ws.send(json.dumps({"type": "bml", "character": moved[0], "request_id": "L",
                                  "xml": long_xml}))  # fmt: skip
        while not any(m.get("id") == "lost:start" for m in told):
            told.append(json.loads(await asyncio.wait_for(ws.recv(), 20)))

        async def listen() -> None:
            while not any(m.get("id") == "lost:end" for m in told):
                told.append(json.loads(await ws.recv()))

        listening = asyncio.create_task(listen())
        client = await connect(g1, STREAM)
        await client.subscribe("all", encoding="f32")
        frames: list[Any] = []
        t_kill = 0.0
        resumed = None

        async def consume() -> None:
            nonlocal resumed
            async for f in client.frames():
                frames.append(f)
                if t_kill and resumed is None and set(moved) <= set(f.ids):
                    if time.monotonic() - t_kill > 0.1 and len(frames) > 1:
                        resumed = time.monotonic() - t_kill

        task = asyncio.create_task(consume())
        await asyncio.sleep(1.0)
        cluster.shards["s2"].kill()
        t_kill = time.monotonic()
        gap_seen = False
        while time.monotonic() - t_kill < 15:
            await asyncio.sleep(0.05)
            if frames and not set(moved) <= set(frames[-1].ids):
                gap_seen = True
            if gap_seen and resumed is not None:
                await asyncio.sleep(0.5)  # (frames after the takeover, to compare)
                break
        task.cancel()
        await client.close()
        try:
            await asyncio.wait_for(listening, 10)
        finally:
            await ws.close()
        assert gap_seen, "the killed shard's characters never left the frames"
        assert resumed is not None, "the killed shard's characters never came back"
        return resumed, frames

    resumed, frames_seen = asyncio.run(run())
    assert resumed < 3.0, resumed
    # the block that ran on the dead shard ends, interrupted, told to the socket that sent
    # it (a warning that says why, then the end) and kept for GET on the new owner
    fb = [m for m in told if m["type"] == "feedback" and m["request_id"] == "L"]
    kinds = [(m["kind"], m["id"]) for m in fb]
    assert kinds[-2:] == [("warningFeedback", "lost"), ("blockProgress", "lost:end")], kinds
    assert fb[-1]["interrupted"] is True and "engine shard s2 stopped" in fb[-2]["message"]
    got = httpx.get(f"{g1}/v1/characters/{moved[0]}/bml/lost", headers=H, timeout=10).json()
    assert got["done"] is True and got["feedback"][-1]["id"] == "lost:end", got
    _wait(lambda: _heartbeats(cluster)["s1"].get("takeover") is not None, 5.0, "the takeover")
    beats = _heartbeats(cluster)
    assert beats["s1"]["interrupted_blocks"] == 1
    took = beats["s1"]["takeover"]  # its stages after s2's last heartbeat
    assert took["from"] == "s2" and took["from_snapshot"] == len(moved), took
    sec = took["seconds"]
    assert set(sec) == {"confirmed", "snapshot_read", "snapshot_states", "claimed", "resumed",
                        "added"}, sec  # fmt: skip
    stages_in_order(sec)
    assert 1.5 <= sec["confirmed"] < sec["added"] < 4.5, sec  # (the frames said < 3 s)
    # each resumed from the dead shard's last snapshot: the first frames with it again are
    # that snapshot's continuation, step for step (a start from its spec would not be)
    blob = _snapshot_of(cluster, "s2")
    assert len(blob) > 1000
    later = _continuations(starter_db_file, blob, moved, 90)
    gap = max(i for i, f in enumerate(frames_seen) if not set(moved) <= set(f.ids))
    back = frames_seen[gap + 1 : gap + 4]
    assert len(back) == 3, "too few frames after the takeover"
    firsts = []
    for f in back:
        rot = f.rotations_wxyz
        errs = [max(float(_angles(p[c], rot[f.ids.index(c)]).max()) for c in moved)
                for p in later]  # fmt: skip
        k = int(np.argmin(errs))
        firsts.append(k)
        assert errs[k] < 2e-3, (k, errs[k], sorted(errs)[:3])
    assert firsts == sorted(firsts) and len(set(firsts)) == len(firsts), firsts
    after = _directory(cluster)
    assert all(after[c] == "s1" for c in moved)
    now = _owners(g1)
    for c in moved:  # and its spec as it was
        for k in ("name", "position", "heading", "lod", "profile", "emotion", "created_tick"):
            assert now[c][k] == specs[c][k], (c, k)
    h = _health(g1)
    dead = next(s for s in h["shards"] if s["id"] == "s2")
    assert dead["alive"] is False and dead["characters"] == 0
    metrics = httpx.get(f"{g1}/metrics", headers=H).text
    assert 'posecast_cluster_shard_alive{shard="s2"} 0' in metrics
    assert 'posecast_cluster_shard_characters{shard="s1"}' in metrics
    claimed = [
        x
        for x in metrics.splitlines()
        if x.startswith('posecast_cluster_shard_claimed_characters{shard="s1"}')
    ]
    _wait(lambda: float(httpx.get(f"{g1}/metrics", headers=H).text.split(
        'posecast_cluster_shard_claimed_characters{shard="s1"} ')[1].split()[0]) >= len(moved),
        5.0, "the heartbeat counts the claims")  # fmt: skip
    _wait(lambda: float(httpx.get(f"{g1}/metrics", headers=H).text.split(
        'posecast_cluster_shard_claimed_from_snapshot{shard="s1"} ')[1].split()[0])
        >= len(moved), 5.0, "every claim from the snapshot")  # fmt: skip
    assert claimed and 'posecast_cluster_shard_step_seconds{shard="s1"}' in metrics


def _angles(q0: Any, q1: Any) -> Any:
    """``(..., J)`` radians between unit quaternions ``q0, q1 (..., J, 4)``."""
    d = np.abs(np.sum(np.asarray(q0, np.float64) * np.asarray(q1, np.float64), axis=-1))
    return 2.0 * np.arccos(np.clip(d, 0.0, 1.0))


def test_a_new_shard_fills_up_without_a_jump_then_sigterm_hands_over(
    cluster: Cluster,
) -> None:
    """A shard joins: characters move to it gradually (rebalancing), each keeps its table
    index and its motion goes on without a jump (its whole state moves); then the old
    shard stops (SIGTERM) and hands the rest over."""
    g1 = cluster.urls[0]  # (g2 was killed)
    with httpx.Client(headers=H, timeout=30) as h:
        for i in range(14):
            assert h.post(f"{g1}/v1/characters", json={"id": f"rb{i:02d}"}).status_code == 201
        # a finished block's feedback moves with its character
        r = h.post(f"{g1}/v1/characters/rb00/bml", content=XML.format(b="before-move"),
                   headers={"content-type": "application/xml"})  # fmt: skip
        assert r.status_code == 202, r.text
        r = h.get(f"{g1}/v1/characters/rb00/bml/before-move", params={"wait": 15})
        assert r.json()["done"], r.text
        feedback_before = r.json()["feedback"]
    before = _directory(cluster)
    assert set(before.values()) == {"s1"}, before  # (s2 was killed)
    n = len(before)

    # both watch until 8 s after s3 is up (its start takes longer on a busy machine)
    deadline = [time.monotonic() + 90.0]

    async def watch() -> list[Any]:
        client = await connect(g1, STREAM)
        frames: list[Any] = []
        try:
            await client.subscribe("all", encoding="f32")
            async for f in client.frames(timeout=10.0):
                frames.append((f.ids, f.indices.copy(), f.rotations.copy(),
                               f.root_positions.copy(), f.frame_number))  # fmt: skip
                if time.monotonic() > deadline[0]:
                    break
        finally:
            await client.close()
        return frames

    order: list[str] = []  # the characters as the directory names s3 their owner

    async def follow() -> None:
        import nats

        nc = await nats.connect(cluster.nats.url)
        try:
            kv = await nc.jetstream().key_value("posecast-directory")
            w = await kv.watch(">", include_history=False)
            while time.monotonic() < deadline[0]:
                try:
                    e = await w.updates(timeout=0.5)
                except Exception:
                    continue
                if e is not None and e.value and json.loads(e.value)["shard"] == "s3":
                    cid = e.key.replace("=2E", ".").replace("=3A", ":")
                    if cid not in order:
                        order.append(cid)
            await w.stop()
        finally:
            await nc.close()

    async def run() -> list[Any]:
        task = asyncio.create_task(watch())
        dir_task = asyncio.create_task(follow())
        await asyncio.sleep(1.0)
        await asyncio.to_thread(lambda: cluster.add_shard("s3").ready())
        deadline[0] = time.monotonic() + 8.0
        await dir_task
        return await task

    frames = asyncio.run(run())
    after = _directory(cluster)
    moved = sorted(c for c in after if after[c] == "s3" and before.get(c) == "s1")
    assert len(moved) >= n // 2 - 1, (len(moved), n, after)  # about half, gradually
    assert sum(1 for v in after.values() if v == "s1") >= n // 2 - 1
    assert order[: len(moved)] and set(order) >= set(moved), (order, moved)
    stayed = sorted(c for c in after if after[c] == "s1" and before.get(c) == "s1")
    # no frame without a character but for a shard late for that tick (its characters
    # all absent): where s1's are all in, the absent ones are those on s3 then, which
    # are the first k to move, for some k
    prefixes = [set(order[:k]) for k in range(len(order) + 1)]
    for ids, _idx, _r, _p, fn in frames[5:]:
        absent = set(before) - set(ids)
        if absent & set(stayed):
            continue  # s1 late for this tick (a new process starting shares 2 cores)
        assert absent in prefixes, (fn, sorted(absent), order)
    # every character at one index throughout: no table change for the clients
    index = {c: {int(i) for ids, idx, *_ in frames for c2, i in zip(ids, idx, strict=True)
                 if c2 == c} for c in moved}  # fmt: skip
    assert all(len(v) == 1 for v in index.values()), index

    # no jump: a jump is a step (the largest joint turn, or root move, from one frame to
    # the next) far above the character's steps just before and after it; a move restarted
    # from its spec would make one, a move a few ticks out of step is spread by the
    # cross-fade. (A shard skipping a tick doubles its characters' steps: no spike.)
    def spikes(c: str) -> list[tuple[int, float, float]]:
        seq = []
        for (ia, _x, ra, pa, fa), (ib, _y, rb, pb, fb) in itertools.pairwise(frames):
            if fb == fa + 1 and c in ia and c in ib:
                i, j = ia.index(c), ib.index(c)
                seq.append((fb, float(_angles(ra[i], rb[j]).max()),
                            float(np.abs(pa[i] - pb[j]).max())))  # fmt: skip
        out = []
        for k in range(2, len(seq) - 2):
            near = seq[k - 2 : k] + seq[k + 1 : k + 3]
            if not all(near[n + 1][0] == near[n][0] + 1 for n in (0, 2)):
                continue
            for col, floor in ((1, 0.03), (2, 0.005)):
                ref = max(x[col] for x in near)
                if seq[k][col] > floor and seq[k][col] > 3.0 * ref:
                    out.append((seq[k][0], seq[k][1], seq[k][2]))
        return out

    jumps = {c: spikes(c) for c in moved}
    assert not any(jumps.values()), {c: v for c, v in jumps.items() if v}
    with httpx.Client(headers=H, timeout=30) as h:
        if "rb00" in moved:  # its feedback came along
            r = h.get(f"{g1}/v1/characters/rb00/bml/before-move")
            assert r.status_code == 200 and r.json()["feedback"] == feedback_before
        c = moved[0]
        r = h.post(f"{g1}/v1/characters/{c}/bml", content=XML.format(b="after-move"),
                   headers={"content-type": "application/xml"})  # fmt: skip
        assert r.status_code == 202, r.text
        r = h.get(f"{g1}/v1/characters/{c}/bml/after-move", params={"wait": 15})
        assert r.json()["done"], r.text
        r = h.put(f"{g1}/v1/characters/{c}/emotion", json={"evaluation": 0.3, "activation": 0})
        assert r.status_code == 200, r.text
    hb = {s["id"]: s for s in _health(g1)["shards"]}
    assert hb["s3"]["alive"] and hb["s3"]["characters"] == len(moved) + 0
    with httpx.Client(headers=H, timeout=30) as h:  # new characters go to the emptiest shard
        assert h.post(f"{g1}/v1/characters", json={"id": "on-s3"}).status_code == 201
    before = _directory(cluster)
    t0 = time.monotonic()
    assert cluster.shards["s1"].stop() == 0  # SIGTERM: a clean stop
    took = _wait(lambda: set(_directory(cluster).values()) == {"s3"}, 10.0, "s1 handed over")
    # (the entries move first, each character a tick or so later: its import)
    _wait(lambda: set(asyncio.run(_frames(g1, 2, characters="all"))[-1].ids) == set(before),
          2.0, "every character in the frames")  # fmt: skip
    assert time.monotonic() - t0 < 30.0 and took < 3.0, took


def test_nats_restart_keeps_the_store(cluster: Cluster) -> None:
    g1 = cluster.urls[0]
    before = _directory(cluster)
    cluster.nats.stop()
    time.sleep(1.0)
    cluster.nats.start()  # same port, same store directory
    # (JetStream recovers its streams from the store a moment after the port opens)
    _wait(lambda: _directory(cluster) == before, 15.0, "the directory read back whole")
    # the processes reconnect: frames flow again with every character, and writes work
    _wait(lambda: all(s["alive"] for s in _health(g1)["shards"] if s["id"] == "s3"),
          20.0, "shard s3 alive again")  # fmt: skip
    frames = asyncio.run(_frames(g1, 10, characters="all"))
    assert set(frames[-1].ids) == set(before), (
        _health(g1)["shards"],
        [
            x
            for x in httpx.get(f"{g1}/metrics", headers=H).text.splitlines()
            if x.startswith("posecast_cluster")
        ],
    )
    with httpx.Client(headers=H, timeout=30) as h:
        r = h.post(f"{g1}/v1/characters", json={"id": "after-nats"})
        assert r.status_code == 201, (r.text, _health(g1))
        r = h.put(f"{g1}/v1/characters/after-nats/emotion",
                  json={"evaluation": 0.1, "activation": 0.1})  # fmt: skip
        assert r.status_code == 200


def test_shard_restarts_as_itself_from_its_snapshot(cluster: Cluster) -> None:
    """The last shard stops (SIGTERM: nobody to hand over to) and starts again under its
    id: its characters (directory) and its engine snapshot (object store) bring the crowd
    back where it was: the first frame after the restart is one tick on from the last one
    before the stop."""
    import nats

    g1 = cluster.urls[0]
    before = _directory(cluster)
    assert set(before.values()) == {"s3"}

    async def snapshot_blob() -> int:
        nc = await nats.connect(cluster.nats.url)
        try:
            obs = await nc.jetstream().object_store("posecast-blobs")
            return len((await obs.get("s3/engine/snapshot.npz")).data or b"")
        finally:
            await nc.close()

    async def run() -> list[Any]:
        client = await connect(g1, STREAM)
        await client.subscribe("all", encoding="f32")
        frames: list[Any] = []

        async def consume() -> None:
            async for f in client.frames(timeout=300.0):
                if f.ids:
                    frames.append((f.frame_number, list(f.ids), f.rotations.copy()))

        task = asyncio.create_task(consume())
        await asyncio.sleep(1.0)
        assert await asyncio.to_thread(cluster.shards["s3"].stop) == 0
        n_stop = len(frames)
        assert await asyncio.to_thread(_directory, cluster) == before  # nobody took them
        assert await snapshot_blob() > 1000
        assert (await asyncio.to_thread(_health, g1))["status"] == "degraded"
        await asyncio.to_thread(lambda: cluster.add_shard("s3").ready())
        t0 = time.monotonic()
        while len(frames) < n_stop + 5 and time.monotonic() - t0 < 60:
            await asyncio.sleep(0.1)
        task.cancel()
        await client.close()
        return [frames[n_stop - 1], *frames[n_stop : n_stop + 5]]

    last, *after = asyncio.run(run())
    assert after, "no frames after the restart"
    first = after[0]
    assert set(first[1]) == set(before) and first[0] > last[0]
    rot_last = dict(zip(last[1], last[2], strict=True))
    rot_first = dict(zip(first[1], first[2], strict=True))
    # quaternions (x, y, z, w) of every joint (the same sign: no flip within one tick)
    step = np.array([float(np.abs(rot_first[c] - rot_last[c]).max()) for c in before])
    # (0.03: 0.022 once on a loaded CI host, where the last frame seen before the stop and
    # the stop's snapshot can be a tick or two apart)
    assert float(np.median(step)) < 0.03, np.sort(step)

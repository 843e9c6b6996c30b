"""``docker/compose.cluster.yml`` across hosts, and what only a network does to it.

Every service of the compose file runs on a host of its own (:class:`netns.Network`: a
network namespace each, on one bridge; service names resolve as on Docker's network),
with its command, environment, bind addresses and ports as the compose file and the
image give them: nothing is rewritten but the paths of the volumes. The test, outside,
reaches the gateways at their hosts' addresses, as a client reaches the published ports.

Then hosts are cut off (their packets dropped, their connections left open and silent, as
in a network partition) and put back: an engine shard (the others take its characters
within 3 s; back, it is fenced: it drops them, and no frame shows one twice),
a gateway (the other's subscribers see nothing of it; back, it serves again) and NATS
itself (nobody is judged dead for a silence that was everybody's, even when one shard
gets through again later than the others)."""

from __future__ import annotations

import asyncio
import json
import os
import re
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from cluster_support import (
    ClusterProcess,
    first_frames,
    nats_server_binary,
    read_bucket,
    read_keys,
    wait_until,
)
from compose_support import compose_services, container_port, dockerfile, interpolate
from netns import Network
from serve_process import READY, terminate

from posecast.service.cluster.bus import id_of
from posecast_client import connect

pytestmark = pytest.mark.server

KEY = "network-test-admin-key"
H = {"X-API-Key": KEY}
OUTSIDE = {"POSECAST_API_KEYS": json.dumps({KEY: ["admin"]})}
#: Seconds within which the survivors must stream a lost shard's characters (the issue's).
RESUME_SECONDS = 3.0


class Hosts:
    """The compose file's services, each on its host of ``net``."""

    def __init__(self, root: Path) -> None:
        self.services = compose_services()
        self.net = net = Network(list(self.services))
        self.root = root
        entry, image_env = dockerfile()
        assert entry == ["posecast"], entry
        # nats: its own command; its volume a directory here
        s = self.services["nats"]
        vols = {}
        for v in s.get("volumes", []):
            src, dst = str(v).split(":")[:2]
            vols[dst] = str(root / "volumes" / src)
            os.makedirs(vols[dst], exist_ok=True)
        self.nats_log = open(root / "nats.log", "wb")
        self.nats_cmd = [*net.prefix("nats"), nats_server_binary(),
                         *(vols.get(a, a) for a in s["command"])]  # fmt: skip
        self.nats = subprocess.Popen(self.nats_cmd, stdout=self.nats_log, stderr=subprocess.STDOUT)
        self.nats_url = f"nats://{net.address['nats']}:4222"
        self._wait_port(net.address["nats"], 4222)
        self.procs: dict[str, ClusterProcess] = {}
        for name, svc in self.services.items():
            if "build" not in svc:
                continue
            env = dict(image_env)
            env.update(
                {k: interpolate(str(v), OUTSIDE) for k, v in svc.get("environment", {}).items()}
            )
            # the container's own paths (its volume, its caches) under this test's directory
            env = {k: str(root / name) + v if v.startswith("/var/") else v for k, v in env.items()}
            cmd = [str(a) for a in svc["command"]]
            assert cmd[0] == "serve", cmd
            self.procs[name] = ClusterProcess(
                cmd[1:], root / f"{name}.log", env=env, prefix=net.prefix(name)
            )
        self.gateways = sorted(n for n in self.procs if "gateway" in n)
        self.engines = sorted(n for n in self.procs if "engine" in n)
        #: gateway -> its URL from outside: its host's address, the port it listens on
        self.urls = {}
        for g in self.gateways:
            port = re.search(r":(\d+)$", self.procs[g].wait_for(READY).group(1))
            assert port, self.procs[g].log()
            self.urls[g] = f"http://{net.address[g]}:{port.group(1)}"

    @staticmethod
    def _wait_port(host: str, port: int) -> None:
        t_end = time.monotonic() + 20
        while True:
            try:
                with socket.create_connection((host, port), 0.5):
                    return
            except OSError:
                if time.monotonic() > t_end:
                    raise
                time.sleep(0.05)

    def bucket(self, name: str) -> dict[str, Any]:
        """Every live entry of KV bucket ``name``, read from outside."""
        return read_bucket(self.nats_url, name)

    def directory(self) -> dict[str, str]:
        """Character id -> the shard the directory names."""
        return {id_of(k): v["shard"] for k, v in self.bucket("posecast-directory").items()}

    def beats(self) -> dict[str, Any]:
        """Each shard's last heartbeat (every engine's, read by key)."""
        return read_keys(self.nats_url, "posecast-shards", self.engines)

    def close(self) -> None:
        for p in self.procs.values():
            p.stop()
        terminate(self.nats, 15.0)
        self.nats_log.close()
        self.net.close()


@pytest.fixture(scope="module")
def hosts(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Hosts]:
    h = Hosts(tmp_path_factory.mktemp("hosts"))
    try:
        yield h
    finally:
        h.close()


def _health(url: str) -> dict[str, Any]:
    return httpx.get(f"{url}/v1/health", headers=H, timeout=10).json()  # type: ignore[no-any-return]


def _alive(url: str) -> list[str]:
    return sorted(s["id"] for s in _health(url)["shards"] if s["alive"])


def _n_demo(hosts: Hosts) -> int:
    first = [str(a) for a in hosts.services[hosts.gateways[0]]["command"]]
    return int(first[first.index("--demo") + 1])


def _settled(hosts: Hosts) -> None:
    """Both gateways see every shard alive and the whole demo crowd, placed on them all."""
    for g in hosts.gateways:
        wait_until(lambda u=hosts.urls[g]: _alive(u) == hosts.engines, 60.0, f"{g}: shards alive")
    g1 = hosts.urls[hosts.gateways[0]]
    wait_until(lambda: _health(g1)["characters"] == _n_demo(hosts), 60.0, "the demo crowd")
    wait_until(lambda: all(s["characters"] > 0 for s in _health(g1)["shards"]), 60.0, "spread")


class Watch:
    """A subscriber of every character on ``url``, in the background: each frame's receipt
    time (monotonic), ids and root positions."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.frames: list[tuple[float, list[str | None], Any]] = []

    async def run(self, stop: asyncio.Event) -> None:
        client = await connect(self.url, KEY)
        try:
            await client.subscribe("all")
            async for f in client.frames():
                self.frames.append((time.monotonic(), list(f.ids), np.array(f.root_positions)))
                if stop.is_set():
                    break
        finally:
            await client.close()


def test_the_hosts_are_apart(hosts: Hosts) -> None:
    """(What the tests below rest on.) A service reaches another by its name and the
    container port, and a host cut off reaches nobody."""
    probe = "import socket,sys; socket.create_connection(('nats', 4222), 1); print('ok')"
    run = [*hosts.net.prefix(hosts.gateways[1]), sys.executable, "-c", probe]
    assert subprocess.run(run, capture_output=True, text=True, timeout=30).stdout == "ok\n"
    hosts.net.cut(hosts.gateways[1])
    try:
        r = subprocess.run(run, capture_output=True, text=True, timeout=30)
        assert r.returncode != 0 and "timed out" in r.stderr, r
    finally:
        hosts.net.heal(hosts.gateways[1])


def test_the_compose_cluster_runs_across_hosts(hosts: Hosts) -> None:
    assert len(hosts.gateways) == 2 and len(hosts.engines) == 2, hosts.procs
    _settled(hosts)
    n_demo = _n_demo(hosts)
    for g, url in hosts.urls.items():
        h = _health(url)
        # the broadcast port the hello names is one the service's ports publish
        published = [container_port(p) for p in hosts.services[g]["ports"]]
        assert h["stream_port"] in published and h["tick_rate"] == 30.0, h

        async def frames(port: Any, url: str = url) -> list[Any]:
            client = await connect(url, KEY, stream_port=port)
            out = []
            try:
                await client.subscribe("all")
                async for f in client.frames(timeout=10.0):
                    out.append(f)
                    if len(out) >= 15:
                        break
            finally:
                await client.close()
            return out

        for port in (None, "auto"):  # the HTTP port's /v1/stream, the broadcast port
            got = asyncio.run(frames(port))
            assert len(got) == 15
            fullest = max((f.ids for f in got), key=len)
            assert len(fullest) == n_demo, (g, port, [len(f.ids) for f in got])


def test_a_cut_off_shard_is_replaced_then_fenced_when_it_returns(hosts: Hosts) -> None:
    _settled(hosts)
    g1 = hosts.urls[hosts.gateways[0]]
    lost_shard, survivor = hosts.engines[1], hosts.engines[0]
    before = hosts.directory()
    moved = sorted(c for c, s in before.items() if s == lost_shard)
    assert moved and len(before) == _n_demo(hosts)
    lost_before = int(hosts.beats()[lost_shard].get("lost", 0))
    watch = Watch(g1)
    marks: dict[str, float] = {}
    taken: dict[str, str] = {}  # the directory while the shard is cut off
    answers: list[Any] = []

    async def run() -> None:
        stop = asyncio.Event()
        task = asyncio.create_task(watch.run(stop))
        await asyncio.sleep(1.5)
        marks["cut"] = time.monotonic()
        hosts.net.cut(lost_shard)
        # the survivors take its characters: they are back in the frames
        t_end = marks["cut"] + 15
        while "resumed" not in marks and time.monotonic() < t_end:
            await asyncio.sleep(0.02)
            gone = [f for f in watch.frames if f[0] > marks["cut"] and not set(moved) <= set(f[1])]
            if gone:
                back = [f for f in watch.frames if f[0] > gone[-1][0]]
                if back:
                    marks["resumed"] = back[0][0]
        # while it is cut off, its characters answer on the survivor: an emotion and a
        # BML block through the gateway, the block's feedback to its end
        answers.extend(await asyncio.to_thread(_operate, g1, moved[0]))
        await asyncio.sleep(1.0)  # (the cut lasts on after the takeover)
        taken.update(await asyncio.to_thread(hosts.directory))
        marks["heal"] = time.monotonic()
        hosts.net.heal(lost_shard)
        await asyncio.to_thread(
            wait_until, lambda: lost_shard in _alive(g1), 30.0, f"{lost_shard} alive again"
        )
        marks["back"] = time.monotonic()
        await asyncio.sleep(4.0)  # frames while the returned shard catches up
        stop.set()
        await asyncio.wait_for(task, 10)

    asyncio.run(run())
    print({k: round(v - marks["cut"], 3) for k, v in marks.items()})
    assert "resumed" in marks, "the cut-off shard's characters never came back in the frames"
    resumed = marks["resumed"] - marks["cut"]
    assert resumed < RESUME_SECONDS, resumed
    (emotion, block) = answers
    assert emotion.status_code == 200 and emotion.json()["evaluation"] == 0.5, emotion.text
    assert block.status_code == 200 and block.json()["done"] is True, block.text
    # the survivor took them; back, the returned shard dropped every one (fenced), and
    # gets some back by rebalancing
    assert sorted(taken) == sorted(before)
    assert all(taken[c] == survivor for c in moved), taken
    assert sorted(hosts.directory()) == sorted(before)
    wait_until(lambda: int(hosts.beats()[lost_shard]["lost"]) >= lost_before + len(moved), 20.0,
          f"{lost_shard} drops the characters it lost")  # fmt: skip

    def agree() -> bool:
        """Each shard steps what the directory places on it (the returned shard gets some
        back by rebalancing: a character moving is on both for a moment)."""
        beats, d = hosts.beats(), hosts.directory()
        return all(beats[s]["characters"] == sum(v == s for v in d.values()) for s in beats)

    wait_until(agree, 60.0, "each shard steps what the directory places on it")
    # no frame, before the cut or after the return, shows a character twice or jumping
    # (a fenced copy's stale state would be one in another place)
    late = [f for f in watch.frames if f[0] > marks["heal"]]
    assert len(late) > 60, len(late)
    for _t, ids, _pos in watch.frames:
        assert len(ids) == len(set(ids)), ids
    track = [f for f in watch.frames if set(moved) <= set(f[1]) and f[0] > marks["resumed"]]
    for c in moved:
        pos = np.array([p[ids.index(c)] for _t, ids, p in track])
        step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
        k = int(np.argmax(step))
        # a row of another character would be a metre or more off (the demo
        # stands 1.3 m apart). (A CI run once saw one step of 0.059 m among steps of
        # 1 mm, its cause not found: the message says when, against the cut and the return)
        when = {m: round(track[k + 1][0] - v, 3) for m, v in marks.items()}
        assert step[k] < 0.3, (c, c == moved[0], float(step[k]), when)


def _operate(url: str, cid: str) -> list[httpx.Response]:
    """Set ``cid``'s emotion, run a BML beat on it and wait for its end, through ``url``:
    the answers of the emotion and of the block's long poll."""
    xml = f'<bml id="cut-{cid}"><gesture id="g1" lexeme="beat"/></bml>'
    with httpx.Client(headers=H, timeout=30) as h:
        emotion = h.put(f"{url}/v1/characters/{cid}/emotion",
                        json={"evaluation": 0.5, "activation": -0.25})  # fmt: skip
        r = h.post(f"{url}/v1/characters/{cid}/bml", content=xml,
                   headers={"content-type": "application/xml"})  # fmt: skip
        assert r.status_code == 202, r.text
        block = h.get(f"{url}/v1/characters/{cid}/bml/cut-{cid}", params={"wait": 15})
    return [emotion, block]


def test_a_cut_off_gateway_costs_the_other_nothing_and_serves_again(hosts: Hosts) -> None:
    _settled(hosts)
    g1, g2 = (hosts.urls[g] for g in hosts.gateways)
    watch = Watch(g1)
    marks: dict[str, float] = {}

    async def run() -> None:
        stop = asyncio.Event()
        task = asyncio.create_task(watch.run(stop))
        await asyncio.sleep(1.0)
        marks["cut"] = time.monotonic()
        hosts.net.cut(hosts.gateways[1])
        await asyncio.sleep(4.0)
        marks["heal"] = time.monotonic()
        hosts.net.heal(hosts.gateways[1])
        await asyncio.sleep(1.0)
        stop.set()
        await asyncio.wait_for(task, 10)

    asyncio.run(run())
    during = [t for t, _i, _p in watch.frames if marks["cut"] <= t <= marks["heal"]]
    assert len(during) >= 0.7 * 30 * 4, len(during)  # the other gateway's stream went on
    gaps = np.diff([marks["cut"], *during, marks["heal"]])
    assert gaps.max() < 0.5, float(gaps.max())
    # back, it serves again: both shards alive, and frames of the whole crowd
    wait_until(lambda: _alive(g2) == hosts.engines, 30.0, "the gateway sees the shards again")

    got = asyncio.run(_first_frames(g2, 10))
    assert len(got) == 10 and max(len(f.ids) for f in got) == _n_demo(hosts)


@pytest.mark.parametrize("late", [0.0, 2.5], ids=["together", "one-shard-back-later"])
def test_nats_cut_off_judges_nobody_dead(hosts: Hosts, late: float) -> None:
    """All of them lose NATS at once for longer than a shard may be silent: back, every
    character is where it was (no false failover) and the frames go on; also when one
    shard gets through again ``late`` s after the others (as a connection left to TCP's
    back-off does: once in CI, the first shard back took the other's characters)."""
    _settled(hosts)
    before = hosts.directory()
    claimed = {s: int(v.get("claimed", 0)) for s, v in hosts.beats().items()}
    slow = hosts.engines[0]
    hosts.net.cut("nats")
    time.sleep(4.0)
    if late:
        hosts.net.cut(slow)
    hosts.net.heal("nats")
    if late:
        time.sleep(late)
        hosts.net.heal(slow)
    g1 = hosts.urls[hosts.gateways[0]]
    wait_until(lambda: _alive(g1) == hosts.engines, 60.0, "the shards alive again")
    time.sleep(3.0)  # (time for a wrong claim to happen)
    beats = hosts.beats()
    said = {e: re.findall(r".*(?:NATS|heartbeats).*", hosts.procs[e].log()) for e in hosts.engines}
    why = {e: (beats.get(e, {}).get("breaks"), beats.get(e, {}).get("takeover"), said[e])
           for e in hosts.engines}  # fmt: skip
    now = hosts.directory()
    moved = {c: (before.get(c), now.get(c)) for c in before.keys() | now.keys()
             if before.get(c) != now.get(c)}  # fmt: skip
    assert not moved, (moved, why)
    after = {s: int(v.get("claimed", 0)) for s, v in beats.items()}
    assert after == claimed, (claimed, after, why)

    got = asyncio.run(_first_frames(g1, 10))
    assert len(got) == 10 and max(len(f.ids) for f in got) == _n_demo(hosts)


async def _first_frames(url: str, n: int) -> list[Any]:
    """The first ``n`` frames of a subscriber of every character on ``url``."""
    return await first_frames(url, KEY, n, timeout=10.0, characters="all")

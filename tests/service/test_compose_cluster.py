"""``docker/compose.cluster.yml`` without Docker (no engine runs here): every posecast
service's command, after the image's ENTRYPOINT and with the image's and the service's
environment (``docker/Dockerfile``'s last stage, then the compose file's, interpolated),
runs as a local process; a local nats-server stands in for the ``nats`` service with that
service's own command. What a container network gives is rewritten: the service names
(``nats:4222``) become 127.0.0.1, the bind address 0.0.0.0 becomes 127.0.0.1, the
container ports (the services' ``ports`` and the numbers in their commands and
environment) move to free ones by one offset (so ``port + 1``, the default broadcast port,
stays the next one), volumes become temporary directories. Then the cluster must answer
``/v1/health`` on both gateways with the 2 shards alive, spread the first gateway's demo
crowd over both shards, list each gateway's broadcast port where its ``ports`` publish it,
and stream merged frames through both gateways."""

from __future__ import annotations

import asyncio
import json
import os
import re
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from cluster_support import ClusterProcess, nats_server_binary, wait_until
from compose_support import compose_services, container_port, dockerfile, interpolate
from serve_process import terminate

from posecast_client import connect

pytestmark = pytest.mark.server

KEY = "compose-test-admin-key"
H = {"X-API-Key": KEY}
#: The environment the compose file asks for (its own comment's example).
OUTSIDE = {"POSECAST_API_KEYS": json.dumps({KEY: ["admin"]})}


def _free_run(n: int) -> int:
    """A base port such that base .. base + n - 1 are all free on loopback now."""
    for _ in range(200):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            base = int(s.getsockname()[1])
        if base + n > 65535:
            continue
        socks = []
        try:
            for i in range(n):
                t = socket.socket()
                socks.append(t)
                t.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            continue
        finally:
            for t in socks:
                t.close()
    raise RuntimeError("no run of free ports")


class Plan:
    """The compose file turned into local processes (see the module docstring)."""

    def __init__(self, root: Path) -> None:
        self.services: dict[str, Any] = compose_services()
        self.root = root
        entry, self.image_env = dockerfile()
        assert entry and entry[0] == "posecast", entry
        # the image's console script is this checkout's CLI
        self.entry = [sys.executable, "-m", "posecast.cli", *entry[1:]]
        self.posecast = {n: s for n, s in self.services.items() if "build" in s}
        others = set(self.services) - set(self.posecast)
        assert others == {"nats"}, others
        ports = sorted({container_port(p) for s in self.posecast.values()
                        for p in s.get("ports", [])})  # fmt: skip
        base = _free_run(ports[-1] - ports[0] + 1)
        #: container port -> local port
        self.ports = {p: base + p - ports[0] for p in ports}
        self.nats_port = _free_run(1)
        self.nats_names = {"nats": self.nats_port}

    def _rewrite(self, arg: str) -> str:
        for name, port in self.nats_names.items():
            arg = re.sub(rf"(?<![\w.-]){re.escape(name)}:4222\b", f"127.0.0.1:{port}", arg)
        if arg.isdigit() and int(arg) in self.ports:
            return str(self.ports[int(arg)])
        return "127.0.0.1" if arg == "0.0.0.0" else arg

    def nats_command(self) -> list[str]:
        s = self.services["nats"]
        vols = {}
        for v in s.get("volumes", []):
            src, dst = str(v).split(":")[:2]
            vols[dst] = str(self.root / "volumes" / src)
            os.makedirs(vols[dst], exist_ok=True)
        out = []
        for a in s["command"]:
            a = vols.get(a, a)
            if a.isdigit():  # a port of the container (the monitoring port): a free one
                a = str(_free_run(1))
            out.append(a)
        return [nats_server_binary(), *out, "-a", "127.0.0.1", "-p", str(self.nats_port)]

    def service(self, name: str) -> tuple[list[str], dict[str, str]]:
        """The command of posecast service ``name`` and the environment it adds."""
        s = self.posecast[name]
        env = dict(self.image_env)
        env.update({k: interpolate(str(v), OUTSIDE) for k, v in s.get("environment", {}).items()})
        env = {k: self._rewrite(v) if k.startswith("POSECAST_") else v for k, v in env.items()}
        # the image's volume of this container
        env["POSECAST_STATE_DIR"] = str(self.root / name / "state")
        # the container's other paths (its numba cache) under this test's directory too
        env = {k: str(self.root / name) + v if v.startswith("/var/") else v
               for k, v in env.items()}  # fmt: skip
        cmd = list(s.get("entrypoint") or self.entry)
        return [*cmd, *(self._rewrite(str(a)) for a in s["command"])], env


class Cluster:
    def __init__(self, root: Path) -> None:
        self.plan = plan = Plan(root)
        self.nats_log = open(root / "nats.log", "wb")
        self.nats = subprocess.Popen(plan.nats_command(), stdout=self.nats_log,
                                     stderr=subprocess.STDOUT)  # fmt: skip
        self.procs: dict[str, ClusterProcess] = {}
        for name in plan.posecast:  # (at once, as compose starts them after nats)
            cmd, env = plan.service(name)
            assert cmd[:3] == [sys.executable, "-m", "posecast.cli"] and cmd[3] == "serve"
            self.procs[name] = ClusterProcess(cmd[4:], root / f"{name}.log", env=env)

    def close(self) -> None:
        for p in self.procs.values():
            p.stop()
        terminate(self.nats, 15.0)
        self.nats_log.close()


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cluster]:
    c = Cluster(tmp_path_factory.mktemp("compose"))
    try:
        yield c
    finally:
        c.close()


def _health(url: str) -> dict[str, Any]:
    return httpx.get(f"{url}/v1/health", headers=H, timeout=10).json()  # type: ignore[no-any-return]


def test_interpolation() -> None:
    assert interpolate('${A:?set A, e.g. {"K": ["x"]}}', {"A": "v"}) == "v"
    assert interpolate("${B:-30}", {}) == "30" and interpolate("$${B}", {"B": "1"}) == "${B}"
    with pytest.raises(ValueError, match="needs A"):
        interpolate('${A:?set A, e.g. {"K": ["x"]}}', {})


def test_the_compose_cluster_runs(cluster: Cluster) -> None:
    gws = sorted(n for n in cluster.procs if "gateway" in n)
    engines = sorted(n for n in cluster.procs if "engine" in n)
    assert len(gws) == 2 and len(engines) == 2, cluster.procs
    urls = {n: cluster.procs[n].url for n in gws}
    for n, url in urls.items():
        wait_until(lambda u=url: sorted(s["id"] for s in _health(u)["shards"] if s["alive"])
              == engines, 45.0, f"{n}: both shards alive")  # fmt: skip
        # the broadcast port is where the service's ports publish it
        published = [container_port(p) for p in cluster.plan.posecast[n]["ports"]]
        assert _health(url)["stream_port"] in [cluster.plan.ports[p] for p in published]
        assert _health(url)["tick_rate"] == 30.0
    # the first gateway's --demo crowd, placed over both shards
    first = cluster.plan.posecast[gws[0]]["command"]
    n_demo = int(first[first.index("--demo") + 1])
    g1 = urls[gws[0]]
    wait_until(lambda: _health(g1)["characters"] == n_demo, 30.0, "the demo crowd")
    wait_until(lambda: all(s["characters"] > 0 for s in _health(g1)["shards"]), 10.0, "spread")

    async def frames(url: str, port: Any) -> list[Any]:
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

    for url in urls.values():
        for port in (None, "auto"):  # the HTTP port's /v1/stream, the broadcast port
            got = asyncio.run(frames(url, port))
            assert len(got) == 15
            # (a frame merged while a shard was late lacks its characters: take the fullest)
            fullest = max((f.ids for f in got), key=len)
            assert len(fullest) == n_demo, (url, port, [len(f.ids) for f in got])

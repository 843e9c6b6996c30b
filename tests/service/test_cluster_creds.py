"""A cluster on a nats-server in operator mode (decentralized JWT authentication): the
shard and the gateway given ``--nats-creds`` (a user's JWT and NKey seed) reach each
other over JetStream, and characters are created and streamed; a process without the
credentials, or with a missing file, stops at its start with an error that says why."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from cluster_support import (
    ClusterProcess,
    NatsServer,
    frame_ids_with,
    free_port,
    shard_and_gateway,
)
from nats_jwt import operator_setup

pytestmark = pytest.mark.server


def test_a_cluster_with_a_credentials_file(tmp_path: Path, starter_db_file: Path) -> None:
    port = free_port()
    conf, creds = operator_setup(tmp_path, port)
    nats = NatsServer(tmp_path / "js", tmp_path / "nats.log", port=port, extra=["-c", str(conf)])
    common = ["--database", str(starter_db_file), "--nats", nats.url, "--log-level", "warning"]
    with_creds = [*common, "--nats-creds", str(creds)]
    procs: list[ClusterProcess] = []
    try:
        gw = shard_and_gateway(with_creds, "j1", tmp_path, procs)
        with httpx.Client(timeout=30) as h:
            r = h.post(f"{gw.url}/v1/characters", json={"id": "with-creds"})
            assert r.status_code == 201, r.text

        assert "with-creds" in frame_ids_with(gw.url, "with-creds")

        # without credentials, and with a file that is not there: a clear error at start
        for extra, said in (([], "uthoriz"), (["--nats-creds", str(tmp_path / "none.creds")],
                                                "No such file")):  # fmt: skip
            r2 = subprocess.run(
                [sys.executable, "-m", "posecast.cli", "serve", *common, *extra, "--role",
                 "engine", "--shard-id", "j2"],
                capture_output=True, text=True, timeout=120,
            )  # fmt: skip
            assert r2.returncode != 0
            assert said in r2.stderr + r2.stdout, (r2.stdout + r2.stderr)[-2000:]
    finally:
        for p in reversed(procs):
            p.stop()
        nats.stop()

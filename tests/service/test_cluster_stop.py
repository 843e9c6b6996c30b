"""An engine shard stopped (SIGTERM) while NATS is away still exits, cleanly and soon:
every step of its shutdown that needs NATS is bounded."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from cluster_support import ClusterProcess, NatsServer

pytestmark = pytest.mark.server


def test_a_shard_stops_on_sigterm_while_nats_is_gone(tmp_path: Path, starter_db_file: Path) -> None:
    nats = NatsServer(tmp_path / "js", tmp_path / "nats.log")
    shard = ClusterProcess(["--database", str(starter_db_file), "--nats", nats.url, "--role",
                            "engine", "--shard-id", "lonely", "--log-level", "warning"],
                           tmp_path / "shard.log")  # fmt: skip
    try:
        shard.ready()
        nats.stop()
        time.sleep(0.5)
        t0 = time.monotonic()
        code = shard.stop(timeout=60.0)
        took = time.monotonic() - t0
        assert code == 0, shard.log()
        assert took < 45.0, (took, shard.log())
    finally:
        shard.kill()
        nats.stop()

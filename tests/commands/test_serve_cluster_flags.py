"""``posecast serve``'s cluster flags are checked before anything starts: each wrong
combination or value exits 2 with a message naming the flag."""

from __future__ import annotations

import pytest

from posecast.cli import main


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--role", "engine"], "need --nats"),
        (["--rebalance-rate", "3"], "need --nats"),
        (["--nats", "nats://127.0.0.1:1"], "--nats needs --role engine or --role gateway"),
        (["--nats", "nats://127.0.0.1:1", "--role", "gateway", "--shard-id", "s1"],
         "--shard-id is for --role engine"),
        (["--nats", "nats://127.0.0.1:1", "--role", "gateway", "--rebalance-rate", "3"],
         "--rebalance-rate is for --role engine"),
        (["--nats", "nats://127.0.0.1:1", "--role", "engine", "--rebalance-rate", "nan"],
         "--rebalance-rate must be in [0, 10000], got nan"),
        (["--nats", "nats://127.0.0.1:1", "--role", "engine", "--rebalance-rate", "-1"],
         "--rebalance-rate must be in [0, 10000], got -1"),
        (["--nats", "nats://127.0.0.1:1", "--role", "engine", "--rebalance-rate", "1e39"],
         "--rebalance-rate must be in [0, 10000]"),
    ],
)  # fmt: skip
def test_wrong_cluster_flags_exit_2(
    argv: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["serve", *argv]) == 2
    err = capsys.readouterr().err
    assert "posecast serve: error:" in err and message in err, err

"""``posecast bench soak``: a short run against a server it starts itself (issue 17)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from posecast.cli import main

pytestmark = pytest.mark.server


def test_a_short_soak_reports_memory_latency_and_no_errors(
    starter_db_file: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rc = main(["bench", "soak", "--minutes", "0.3", "--warmup", "5", "--sample-seconds", "3",
               "--characters", "20", "--churn", "3", "--subscribers", "3",
               "--dialogue-managers", "2", "--database", str(starter_db_file),
               "--json"])  # fmt: skip
    out = json.loads(capsys.readouterr().out)
    assert rc == 0, out["errors"]
    assert out["errors"] == {} and out["server_exit_code"] == 0
    c = out["counts"]
    # every kind of traffic happened while measured (the churn is paced: a loaded 2-core CI
    # machine does fewer than the 54 asked for)
    assert c["created"] >= 10 and c["deleted"] >= 10, c
    assert c["bml_acked"] > 10 and c["emotion_acked"] > 10 and c["frames"] > 100, c
    assert c["subscriptions"] >= 3, c
    assert out["rss_mib"]["start"] > 50 and out["rss_mib"]["end"] > 50
    assert out["rest_ms"]["n"] > 20 and out["frame_latency_ms"]["n"] > 20
    assert out["server"]["ticks_failed"] == 0 and out["server"]["ticks"] > 150
    assert len([s for s in out["samples"] if s["measuring"]]) >= 3


def test_soak_refuses_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "soak", "--minutes", "0"]) == 2
    assert "must be > 0" in capsys.readouterr().err

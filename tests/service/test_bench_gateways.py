"""``posecast bench cluster`` (``--shards 1,2`` and ``--gateways 1,2``) on a real
nats-server, tiny: the JSON has its fields, frames went out through every gateway, every
figure is finite. It checks no
speed (the lead measures on a quiet machine, BENCHMARKS.md)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from cluster_support import nats_server_binary, stages_in_order

from posecast.cli import main

SETUP_FIELDS = {
    "gateways", "characters", "subscribers", "seconds", "tick_rate",
    "frames_delivered_per_second", "frames_per_second_per_subscriber", "latency_p50_ms",
    "latency_p99_ms", "capacity_frames_per_second", "cores_per_gateway", "per_gateway",
    "shard_cpu_seconds", "shard_skipped_ticks", "nats_cpu_seconds", "clients_cpu_seconds",
    "load_1min", "shards_to_nats_mb_s", "nats_to_gateways_mb_s",
}  # fmt: skip
GATEWAY_FIELDS = {
    "gateway", "subscribers", "subscribers_connected", "tick_rate", "frames_delivered",
    "frames_delivered_per_second", "frames_per_second_per_subscriber", "latency_p50_ms",
    "latency_p99_ms", "frames_sent", "frames_skipped", "cpu_seconds", "cpu_share",
    "frames_per_cpu_second", "cpu_us_per_frame", "errors", "first_errors",
}  # fmt: skip


def _numbers(x: Any) -> list[float]:
    if isinstance(x, bool) or x is None or isinstance(x, str):
        return []
    if isinstance(x, int | float):
        return [float(x)]
    if isinstance(x, dict):
        return [v for y in x.values() for v in _numbers(y)]
    return [v for y in x for v in _numbers(y)]


@pytest.mark.server
def test_gateways_json(starter_db_file: Path) -> None:
    binary = nats_server_binary()
    r = subprocess.run(
        [sys.executable, "-m", "posecast.cli", "bench", "cluster", "--gateways", "1,2",
         "--characters", "4", "--subscribers", "6", "--seconds", "2", "--processes", "1",
         "--database", str(starter_db_file), "--nats-server", binary, "--json"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-4000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["benchmark"] == "gateways"
    assert [s["gateways"] for s in out["setups"]] == [1, 2]
    for s in out["setups"]:
        assert SETUP_FIELDS <= set(s), SETUP_FIELDS - set(s)
        assert s["characters"] == 4 and s["subscribers"] == 6
        assert len(s["per_gateway"]) == s["gateways"]
        assert sum(g["subscribers"] for g in s["per_gateway"]) == 6
        assert s["tick_rate"] > 0 and s["frames_delivered_per_second"] > 0
        assert s["capacity_frames_per_second"] > 0
        # (NATS's own count of the bytes its clients sent and got)
        assert s["shards_to_nats_mb_s"] > 0 and s["nats_to_gateways_mb_s"] > 0
        for g in s["per_gateway"]:
            assert GATEWAY_FIELDS <= set(g), GATEWAY_FIELDS - set(g)
            assert g["errors"] == 0, g["first_errors"]
            # frames went out through this gateway, to every one of its subscribers
            assert g["subscribers_connected"] == g["subscribers"]
            assert g["frames_delivered"] > 0 and g["frames_sent"] > 0
            assert g["cpu_seconds"] > 0 and g["frames_per_cpu_second"] > 0
            assert g["latency_p50_ms"] is not None and g["latency_p99_ms"] >= 0
    assert "delivered_scaling" in out and "capacity_scaling" in out
    assert out["delivered_scaling"] > 0 and out["capacity_scaling"] > 0
    nums = _numbers(out)
    assert nums and all(math.isfinite(v) for v in nums)


SHARD_FIELDS = {
    "shards", "characters", "create_seconds", "step_p50_ms", "budget_characters_per_tick",
    "frames", "latency_p50_ms", "latency_p99_ms", "stages_ms", "skipped_ticks", "late_shards",
    "late_parts", "parts_per_tick", "bus_bytes_per_character_tick", "cpu_cores",
    "emotion_changes", "emotion_p50_ms", "emotion_p99_ms", "bus_rows_per_tick", "selected",
}  # fmt: skip


@pytest.mark.server
def test_shards_json(starter_db_file: Path) -> None:
    """``--shards 1,2``, tiny: every setup has its figures, and the tick's stages come in
    order (each tick's slowest shard published it before its last part arrived, before
    its merge)."""
    binary = nats_server_binary()
    r = subprocess.run(
        [sys.executable, "-m", "posecast.cli", "bench", "cluster", "--shards", "1,2",
         "--characters", "6", "--seconds", "2", "--emotion-rate", "10",
         "--database", str(starter_db_file),
         "--nats-server", binary, "--json"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-4000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert [s["shards"] for s in out["setups"]] == [1, 2]
    for s in out["setups"]:
        assert SHARD_FIELDS <= set(s), SHARD_FIELDS - set(s)
        assert s["characters"] == 6 * s["shards"] and s["frames"] > 10
        # 10 emotion changes a second for 2 s went through the gateway meanwhile
        assert 15 <= s["emotion_changes"] <= 21 and 0 < s["emotion_p50_ms"] <= s["emotion_p99_ms"]
        assert len(s["step_p50_ms"]) == s["shards"] and s["budget_characters_per_tick"] > 0
        # the shards sent only the rows of the 8 characters selected (6 of 6 with one shard)
        assert s["selected"] == min(8, s["characters"])
        assert 0.8 * s["selected"] <= s["bus_rows_per_tick"] <= s["selected"] + 1, s
        st = s["stages_ms"]
        assert set(st) == {"shard_ready", "last_part_arrived", "merged", "bus_added"}
        for q in ("p50", "p99"):
            got = [st[k][q] for k in ("shard_ready", "last_part_arrived", "merged")]
            assert all(v is not None and v > 0 for v in got), st
            assert got == sorted(got), st
            assert 0 < st["bus_added"][q] <= st["merged"][q], st
    nums = _numbers(out)
    assert nums and all(math.isfinite(v) for v in nums)


@pytest.mark.parametrize(
    ("argv", "said"),
    [
        (["--gateways", "0"], "every count must be >= 1"),
        (["--gateways", "1,x"], "takes counts like 1,2"),
        (["--gateways", "1,2", "--shards", "1"], "give one"),
        (["--gateways", "1,2", "--subscribers", "1"], "--subscribers must be >="),
        (["--gateways", "1", "--seconds", "nan"], "--seconds must be in"),
        (["--gateways", "1", "--cores-per-gateway", "inf"], "--cores-per-gateway"),
        (["--gateways", "1", "--characters", "0"], "--characters must be in"),
        (["--gateways", "1", "--emotion-rate", "5"], "--emotion-rate goes with --shards"),
        (["--shards", "0"], "every count must be >= 1"),
        (["--shards", "1", "--emotion-rate", "nan"], "--emotion-rate must be in"),
        (["--shards", "1", "--seconds", "-1"], "--seconds must be in"),
        (["--shards", "1", "--characters", "0"], "--characters must be in"),
        (["--shards", "1", "--select", "some"], "--select must be 'all' or a count"),
        (["--shards", "1", "--select", "0"], "--select must be 'all' or a count"),
    ],
)
def test_bad_arguments(argv: list[str], said: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "cluster", *argv]) == 2
    assert said in capsys.readouterr().err


@pytest.mark.server
def test_failover_json(starter_db_file: Path) -> None:
    """``bench failover``, tiny, with its baseline: the killed shard's characters leave
    the frames and all come back, from the snapshot in one run and from their specs in
    the other, and the survivor's stages come in order."""

    binary = nats_server_binary()
    r = subprocess.run(
        [sys.executable, "-m", "posecast.cli", "bench", "failover", "--characters", "5",
         "--snapshot-seconds", "1", "--baseline", "--database", str(starter_db_file),
         "--nats-server", binary, "--json"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-4000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["benchmark"] == "failover" and [x["snapshots"] for x in out["runs"]] == [True, False]
    for run in out["runs"]:
        held = run["killed_shard_characters"]
        assert held > 0 and run["characters"] == 10 and run["fewest_rows"] <= 10 - held, run
        assert 0 < run["gap_after_s"] <= run["all_back_after_s"] < 10, run
        took = run["takeovers"]["s1"]
        assert took["from"] == "s2" and took["won"] == held, took
        assert (took["from_snapshot"], took["from_spec"]) == ((held, 0) if run["snapshots"]
                                                              else (0, held)), took  # fmt: skip
        stages_in_order(took["seconds"])
        assert ("snapshot_states" in took["seconds"]) == run["snapshots"], took
    assert {"all_back_after_s_from_snapshot", "all_back_after_s_from_spec"} <= set(out)
    nums = _numbers(out)
    assert nums and all(math.isfinite(v) for v in nums)


@pytest.mark.server
def test_bus_json() -> None:
    """``bench bus``, tiny: both read buffers measured, every message counted, in order."""
    binary = nats_server_binary()
    r = subprocess.run(
        [sys.executable, "-m", "posecast.cli", "bench", "bus", "--seconds", "2", "--rate", "20",
         "--bytes", "200000", "--nats-server", binary, "--json"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-4000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["benchmark"] == "bus" and out["message_bytes"] == 200000
    assert [v["read_buffer_bytes"] for v in out["variants"]] == [32768, 1 << 20]
    for v in out["variants"]:
        assert 15 <= v["messages"] <= 41, v  # (2 s at 20/s, the first second left out)
        assert 0 < v["p50_ms"] <= v["p90_ms"] <= v["p99_ms"], v
    nums = _numbers(out)
    assert all(math.isfinite(x) for x in nums)

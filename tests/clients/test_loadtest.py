"""``posecast loadtest`` against a real ``posecast serve`` (20 characters, 5 subscribers,
5 s): the report's shape and consistency, the window opening once every client is set
up, targets, and refused configurations."""

from __future__ import annotations

import json
import subprocess
import sys
from typing import Any

import pytest

from posecast_client.loadgen import LoadConfig, check_loopback, missed_targets, run_load


@pytest.fixture(scope="module")
def load_server(serve: Any) -> Any:
    return serve("--tick-rate", "30")


@pytest.fixture(scope="module")
def report(load_server: Any) -> tuple[dict[str, Any], int]:
    srv = load_server
    cmd = [sys.executable, "-m", "posecast.cli", "loadtest", "--url", srv.url,
           "--characters", "20", "--subscribers", "5", "--select", "0", "--processes", "2",
           "--dialogue-managers", "1", "--bml-rate", "2", "--emotion-rate", "1",
           "--seconds", "5", "--server-pid", str(srv.proc.pid), "--target-fps", "1",
           "--json"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.stdout, done.stderr
    return json.loads(done.stdout), done.returncode


def test_every_subscriber_gets_the_stream(report: tuple[dict[str, Any], int]) -> None:
    r, code = report
    assert code == 0, r["targets"]
    assert r["errors"] == []
    assert r["subscribers_connected"] == 5
    assert r["tick_rate_expected"] == 30
    assert 20 < r["tick_rate_achieved"] <= 31
    fps = r["frames_per_second_per_subscriber"]
    assert 0 < fps["min"] <= fps["mean"] <= fps["max"] <= 31
    # the window opened once every client was set up: each subscriber received frames
    # from its start, at the tick rate
    assert r["clients_ready"] == 5 + 1 and r["clients_gave_up"] == 0
    assert 0 < r["setup_s"] < 60 and r["config"]["setup_timeout"] == 120
    assert r["first_frame_after_s"]["max"] < 0.5
    assert fps["min"] >= 0.8 * r["tick_rate_achieved"]
    lat = r["latency_ms"]
    assert lat["count"] >= 5 * 5 * 20
    assert 0 < lat["p50"] <= lat["p99"] <= lat["max"]
    assert r["dropped_frames"] >= 0 and r["frame_gaps"] <= r["dropped_frames"]
    # 20 characters of q16: header + 20 * (index + root + 25 rotations of 6 bytes)
    assert 20 * (25 * 6 + 12) < r["bytes_per_frame"] < 20 * 212


def test_dialogue_managers_get_feedback(report: tuple[dict[str, Any], int]) -> None:
    bml = report[0]["bml"]
    assert bml["sent"] >= 8 and bml["emotions_sent"] >= 4
    assert bml["acknowledged"] == bml["sent"]
    assert bml["emotions_acknowledged"] == bml["emotions_sent"]
    assert bml["starts"] >= bml["sent"] - 2  # the last blocks may start after the run
    assert bml["strokes"] >= 1
    assert 0 < bml["to_start_ms"]["p50"] < bml["to_stroke_ms"]["p50"]


def test_server_cpu_and_memory(report: tuple[dict[str, Any], int]) -> None:
    srv = report[0]["server"]
    assert srv["cpu_percent_mean"] > 0 and srv["rss_mib_peak"] > 10
    assert srv["frames_sent_total"] >= 5 * 20 * 5 * 0.8


def test_targets_are_checked(report: tuple[dict[str, Any], int]) -> None:
    from posecast_client.loadgen import LoadResult

    r = LoadResult(**{k: v for k, v in report[0].items() if k != "targets"})
    assert missed_targets(r, target_fps=1.0, target_p99_ms=1e6) == []
    missed = missed_targets(r, target_fps=1000.0, target_p99_ms=1e-6)
    assert len(missed) == 2 and "frames per second" in missed[0] and "p99" in missed[1]


def test_broadcast_port(load_server: Any) -> None:
    """``--broadcast``: the subscribers read the broadcast stream port; every one gets
    (nearly) every frame, and the server counts what they count."""
    srv = load_server
    cmd = [sys.executable, "-m", "posecast.cli", "loadtest", "--url", srv.url, "--broadcast",
           "--characters", "10", "--subscribers", "20", "--processes", "1",
           "--dialogue-managers", "0", "--seconds", "4", "--server-pid", str(srv.proc.pid),
           "--json"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.stdout, done.stderr
    r = json.loads(done.stdout)
    assert r["errors"] == [] and r["subscribers_connected"] == 20
    assert r["config"]["broadcast"] is True
    fps = r["frames_per_second_per_subscriber"]
    assert 0.8 * r["tick_rate_achieved"] <= fps["min"] <= fps["max"] <= 31
    assert r["latency_ms"]["count"] >= 20 * 4 * 20
    assert 10 * (25 * 6 + 12) < r["bytes_per_frame"] < 10 * 212
    # the subscribers received what the server sent in the window (its metrics are read a
    # few ticks off the window's edges)
    sent = r["server"]["frames_sent_total"]
    assert abs(r["latency_ms"]["count"] + r["dropped_frames"] - sent) <= 0.1 * sent, (r, sent)


def test_a_set_up_that_does_not_finish_fails_clearly(load_server: Any) -> None:
    """No client process can start and connect in 50 ms: exit 2 naming what was ready,
    and the characters created for the run are gone."""
    import httpx

    srv = load_server
    cmd = [sys.executable, "-m", "posecast.cli", "loadtest", "--url", srv.url,
           "--characters", "3", "--subscribers", "2", "--processes", "1",
           "--dialogue-managers", "1", "--seconds", "1", "--setup-timeout", "0.05"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, (done.stdout, done.stderr)
    assert "not set up within 0.05 s: 0 of 3 ready (2 subscribers, 1 dialogue managers)" in (
        done.stderr
    ), done.stderr
    listed = httpx.get(srv.url + "/v1/characters", timeout=30).json()
    assert not [c for c in listed["characters"] if c["id"].startswith("load-")]


def test_clients_that_give_up_do_not_hold_the_window(load_server: Any) -> None:
    """Subscribers refused by the server (characters that do not exist) give up during
    the set-up: the window opens at once and their errors are reported."""
    cmd = [sys.executable, "-m", "posecast.cli", "loadtest", "--url", load_server.url,
           "--characters", "3", "--select", "2", "--no-create", "--subscribers", "2",
           "--processes", "1", "--dialogue-managers", "0", "--seconds", "1", "--json"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    r = json.loads(done.stdout)
    assert r["clients_ready"] == 0 and r["clients_gave_up"] == 2 and r["setup_s"] < 60
    assert r["subscribers_connected"] == 0 and len(r["errors"]) == 2
    assert all("while subscribing" in e and "unknown_character" in e for e in r["errors"])


def test_loopback_only_and_bad_configs() -> None:
    check_loopback("http://127.0.0.1:8765")
    check_loopback("http://localhost:1")
    check_loopback("http://[::1]:80")
    for url in ("http://10.0.0.1:8765", "http://example.com", "http://192.168.1.2"):
        with pytest.raises(ValueError, match="only targets loopback"):
            check_loopback(url)
    with pytest.raises(ValueError, match="select must be"):
        LoadConfig("http://127.0.0.1:1", characters=5, select=6).check()
    with pytest.raises(ValueError, match="seconds must be"):
        run_load(LoadConfig("http://127.0.0.1:1", seconds=0))
    with pytest.raises(ValueError, match="setup_timeout must be"):
        LoadConfig("http://127.0.0.1:1", setup_timeout=0).check()
    done = subprocess.run([sys.executable, "-m", "posecast.cli", "loadtest", "--url",
                           "http://10.1.2.3:80", "--seconds", "1"], capture_output=True,
                          text=True, timeout=60)  # fmt: skip
    assert done.returncode == 2 and "loopback" in done.stderr
    import socket

    with socket.socket() as sock:  # a free port nobody listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    done = subprocess.run([sys.executable, "-m", "posecast.cli", "loadtest", "--url",
                           f"http://127.0.0.1:{port}", "--seconds", "1"], capture_output=True,
                          text=True, timeout=60)  # fmt: skip
    assert done.returncode == 2 and "cannot reach" in done.stderr, done.stderr

"""``posecast bench``: the shape and consistency of its results (never a time limit)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from posecast.cli import main
from posecast.commands.bench import pipeline_counts, summary_table


def _positive(x: Any) -> bool:
    return isinstance(x, int | float) and x > 0


@pytest.fixture(scope="module")
def all_results(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("bench")
    code = main(["bench", "all", "--quick", "--sizes", "1,12", "--seconds", "0.1",
                 "--database", "starter", "--out", str(out)])  # fmt: skip
    assert code == 0
    return json.loads((out / "latest.json").read_text()), out


def test_engine_json_has_the_headline_figures(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["bench", "engine", "--characters", "10", "--seconds", "0.1", "--database",
                 "starter", "--baseline-characters", "4", "--json"])  # fmt: skip
    assert code == 0
    r = json.loads(capsys.readouterr().out)
    assert r["characters"] == 10
    for key in ("us_per_character_tick", "baseline_us_per_character_tick",
                "bound_us_per_character_tick", "memory_bound_us_per_character_tick"):  # fmt: skip
        assert _positive(r[key]), key
    assert r["us_per_character_tick"] == r["full"]["us"]
    assert r["baseline"]["characters"] == 4
    assert r["speedup_vs_baseline"] == pytest.approx(
        r["baseline_us_per_character_tick"] / r["us_per_character_tick"]
    )
    b = r["bound"]
    assert r["bound_us_per_character_tick"] == pytest.approx(
        b["flops"] / (b["sgemm_gflops_1_thread"] * 1e9) * 1e6
    )
    assert b["flops"] == pytest.approx(sum(b["flops_by_stage"].values()))
    for mode in ("idle", "gesture", "full"):
        m = r[mode]
        assert _positive(m["us"]) and _positive(m["cpu_us"]) and m["ticks"] >= 6
        assert m["tick_ms"] == pytest.approx(m["us"] * 10 / 1000)
    assert r["gesture"]["gesturing"] == 3 and r["gesture"]["blocks_submitted"] >= 0
    assert r["frame_bytes"] > 10 * 100  # ten characters of q16 rotations
    f = r["face"]
    assert _positive(f["us"]) and _positive(f["baseline"]["us"]) and f["ticks"] >= 6
    assert 4 < f["bytes_per_character_frame"] <= 4 + 52 + 1
    assert 0 < f["shapes_sent"] <= 52 and _positive(f["encode_us_per_character"])
    assert r["machine"]["cpu_count"] >= 1 and "load_average" in r["machine"]


def test_bench_all_writes_results_and_a_summary(
    all_results: tuple[dict[str, Any], Path],
) -> None:
    r, out = all_results
    assert [e["characters"] for e in r["engine"]] == [1, 12]
    assert (out / "summary.md").read_text().startswith("Machine:")
    assert len(list(out.glob("bench-*.json"))) == 1
    assert "| 12 |" in summary_table(r)
    for e in r["engine"]:
        assert _positive(e["us_per_character_tick"]) and _positive(e["distance_to_bound"])


def test_encodings_meet_the_byte_targets(all_results: tuple[dict[str, Any], Path]) -> None:
    enc = all_results[0]["encode"]
    for name in ("q16", "f32", "pca"):
        assert _positive(enc[name]["us_per_character"])
    # issue 7: <= 212 bytes per character-frame by default, <= 60 with the PCA codec
    assert enc["q16"]["bytes_per_character_frame"] <= 212
    assert enc["pca"]["bytes_per_character_frame"] <= 60
    assert enc["f32"]["bytes_per_character_frame"] > enc["q16"]["bytes_per_character_frame"]


def test_bml_request_latency(all_results: tuple[dict[str, Any], Path]) -> None:
    bml = all_results[0]["bml"]
    # The block starts at the next tick, and its gesture's fade-in (rising from the request)
    # already changes the pose there.
    assert bml["block_start_ticks"] == [1] * bml["trials"]
    assert bml["first_affected_frame_ticks"] == [1] * bml["trials"]
    assert len(bml["stroke_ticks"]) == bml["trials"]
    for got, want in zip(bml["stroke_ticks"], bml["scheduled_stroke_ticks"], strict=True):
        # the stroke is scheduled ``want`` ticks after the block's start (one tick after
        # the request) and reported at the first tick at or after it
        assert 0 <= got - (want + 1) <= 1.05


def test_memory_and_database_load(all_results: tuple[dict[str, Any], Path]) -> None:
    r = all_results[0]
    assert _positive(r["memory"]["traced_bytes_per_character"])
    assert r["memory"]["characters"] == 1000
    assert _positive(r["dbload"]["library_s"]) and _positive(r["dbload"]["build_s"])
    assert r["dbload"]["frames"] > 0


def test_loopback_send_floor(all_results: tuple[dict[str, Any], Path],
                             capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    """``bench send``: every tick one send per connection (or a would-block), the CPU per
    send measured; in ``bench all`` (100 connections when quick) and on its own."""
    r = all_results[0]["send"]
    assert r["connections"] == 100 and r["ticks"] >= 30
    assert r["sends"] >= r["ticks"] * 100 * 0.9  # the reader keeps up with 100
    assert r["bytes_received"] == r["bytes_sent"] >= r["sends"] * 1000  # all of it arrived
    assert _positive(r["cpu_us_per_send"]) and _positive(r["achieved_hz"])
    assert "loopback send:" in (all_results[1] / "summary.md").read_text()
    code = main(["bench", "send", "--connections", "3", "--rate", "50", "--seconds", "0.3",
                 "--json"])  # fmt: skip
    assert code == 0
    one = json.loads(capsys.readouterr().out)
    assert one["connections"] == 3 and one["bytes_received"] == one["bytes_sent"] > 0
    assert main(["bench", "send", "--connections", "0"]) == 2
    assert "must be positive" in capsys.readouterr().err
    import resource

    hard = resource.getrlimit(resource.RLIMIT_NOFILE)[1]
    if hard != resource.RLIM_INFINITY:  # more connections than files allowed: said, not raised
        assert main(["bench", "send", "--connections", str(hard + 1), "--seconds", "0.1"]) == 1
        assert "open files" in capsys.readouterr().err


def test_pipeline_counts_grow_with_the_work() -> None:
    base = pipeline_counts(13, 12, fading=0.0)
    assert base["flops_by_stage"]["matmul"] == 2 * 25 * 78
    more = pipeline_counts(13, 12, fading=0.5, gesturing=0.3)
    assert more["flops"] > base["flops"] and more["bytes"] > base["bytes"]
    assert pipeline_counts(0, 12)["flops"] < base["flops"]


def test_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "engine", "--characters", "0", "--database", "starter"]) == 2
    assert "--characters must be >= 1" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="no database file"):
        main(["bench", "bound", "--database", "/nonexistent/x.db"])


def test_the_backend_flag_reaches_the_simulation(capsys: pytest.CaptureFixture[str]) -> None:
    # the numpy reference has no vector width: --no-numba-wide does not touch numba's target
    code = main(["bench", "engine", "--characters", "3", "--seconds", "0.05", "--database",
                 "starter", "--baseline-characters", "2", "--no-gesture", "--backend", "numpy",
                 "--no-numba-wide", "--json"])  # fmt: skip
    assert code == 0
    r = json.loads(capsys.readouterr().out)
    assert r["backend"] == "numpy" and r["baseline"]["backend"] == "numpy"

"""``posecast simulate``: offline idle simulation to BVH and a JSON summary."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from posecast.cli import main
from posecast.engine.core.skeleton import CANONICAL
from posecast.formats.bvh import read_bvh


def test_simulate_writes_one_bvh_per_character_and_a_summary(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "bvh"
    rc = main(["simulate", "--database", "starter", "--characters", "3", "--seconds", "20",
               "--seed", "5",
               "--emotion", "0.2,0.6", "--profile", "restless", "--bvh-out", str(out),
               "--json"])  # fmt: skip
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["characters"] == 3 and summary["shifts"] > 0
    assert summary["mean_pause_s"] > 0 and summary["clips_used"]
    files = sorted(out.glob("*.bvh"))
    assert len(files) == 3
    m = read_bvh(files[0], units="m")
    assert m.names == list(CANONICAL.names) and m.num_frames == 600
    assert m.fps == pytest.approx(30.0)
    # The character is alive: its joints move over the 20 seconds.
    assert np.abs(m.rotations - m.rotations[:1]).max() > 0.01


def test_simulate_is_deterministic(capsys: pytest.CaptureFixture[str]) -> None:
    args = ["simulate", "--database", "starter", "--characters", "2", "--seconds", "15",
            "--seed", "9", "--json"]  # fmt: skip
    assert main(args) == 0
    first = capsys.readouterr().out
    assert main(args) == 0
    assert capsys.readouterr().out == first


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--emotion", "2,x"], "--emotion must be"),
        (["--characters", "0"], "--characters must be >= 1"),
        (["--profile", "sleepy"], "--profile must be a preset"),
        (["--profile", '{"alpha": 0.2}'], "alpha must be >= 1"),
        (["--database", "/nonexistent/x.db"], "x.db"),
        # issue 17, finding 8: huge, infinite and NaN numbers end in a precise error (not a
        # 335 GiB allocation or a traceback); emotions outside the disc are refused
        (["--seconds", "1e9"], "--seconds must be > 0 and <= 3600"),
        (["--seconds", "inf"], "--seconds must be > 0 and <= 3600"),
        (["--seconds", "nan"], "--seconds must be > 0 and <= 3600"),
        (["--characters", "1000", "--seconds", "3600"], "character-ticks"),
        (["--tick-rate", "1e9"], "--tick-rate must lie in [1, 120]"),
        (["--emotion", "nan,0"], "--emotion must be two finite numbers"),
        (["--emotion", "inf,0"], "--emotion must be two finite numbers"),
        (["--emotion", "5,5"], "activation-evaluation disc"),
        (["--emotion", "0.1,0.2,0.3"], "--emotion must be"),
        (["--lod", "9"], "--lod must be 0..3"),
        # issue 17, findings 1 and 3: NaN, huge values and wrong types in profiles
        (["--profile", '{"speed": NaN}'], "speed must be a finite number"),
        (["--profile", '{"noise_amplitude": 1e300}'], "noise_amplitude must be <= 10"),
        (["--profile", '{"pause_min": true}'], "pause_min must be a number"),
        (["--profile", '{"performers": [1, 2, {"a": 1}]}'], "performers[0] must be a name"),
        (["--profile", '{"preset": "sleepy"}'], "--profile preset must be one of"),
    ],
)
def test_simulate_rejects_bad_input(
    args: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["simulate", "--database", "starter", "--seconds", "1", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("posecast simulate: error:") and message in err

"""The default idle against real people waiting (issue 14): ``posecast simulate`` of the
default profile at neutral emotion, measured by ``posecast evaluate idle`` beside the
ReActIdle "genuine" recordings (people waiting, unaware). The calibration was fitted on
them (``posecast evaluate calibrate``, leave-one-out check in BENCHMARKS.md); these seeds
were not used by the fit."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from posecast.cli import main
from posecast.engine.idle.quality import STATISTIC_KEYS

#: Statistics whose median must lie within a factor of two of real people's median.
NEAR_MEDIAN = ("sway_cm", "shifts_per_min", "head_cm", "wrist_cm", "neck_head_deg_s",
               "tempo_hz", "foot_cm_s")  # fmt: skip


def _simulate(out: Path, *args: str) -> Path:
    argv = ["simulate", "--characters", "24", "--seconds", "120", "--seed", "4242",
            "--bvh-out", str(out), *args]  # fmt: skip
    assert main(argv) == 0
    return out


def _evaluate(capsys: pytest.CaptureFixture[str], files: Path, ref: Path) -> dict[str, Any]:
    capsys.readouterr()
    assert main(["evaluate", "idle", str(files), "--reference", str(ref), "--json"]) == 0
    return json.loads(capsys.readouterr().out)  # type: ignore[no-any-return]


@pytest.fixture(scope="module")
def default_crowd(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """24 characters of the default profile at neutral emotion, 2 minutes each, on the
    built-in database (ReActIdle and ACCAD, from ../shared/mocap)."""
    return _simulate(tmp_path_factory.mktemp("default") / "bvh")


def test_the_default_idle_is_within_real_people(
    default_crowd: Path, mocap_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    res = _evaluate(capsys, default_crowd, mocap_dir / "reactidle" / "genuine")
    ours, real, cmp = res["files"], res["reference"], res["comparison"]
    for key in STATISTIC_KEYS:
        m, r = ours["summary"][key]["median"], real["summary"][key]
        print(f"{key:16} ours {m:8.3f}  real {r['p10']:.3f} / {r['median']:.3f} / {r['p90']:.3f}")
        # period_s is the lag of a weak peak: reported, not a property to match; frozen
        # frames and pops are faults, bounded from above below (real takes have a few frozen
        # frame pairs from the BVH's rounding: fewer is not worse)
        if key not in ("period_s", "frozen_share", "pops_per_min"):
            assert cmp[key]["inside"], (key, m, r)
    for key in NEAR_MEDIAN:
        assert 0.5 <= cmp[key]["ratio"] <= 2.0, (key, cmp[key]["ratio"])
    # nothing real people lack: no beat, no frozen frames, no pops
    assert ours["summary"]["periodicity"]["median"] <= real["summary"]["periodicity"]["p90"]
    assert ours["summary"]["frozen_share"]["max"] == 0.0
    assert ours["summary"]["pops_per_min"]["median"] <= 0.5
    # characters differ as people do: the busiest sways several times the stillest
    assert ours["sway_ratio"] >= 3.0


def test_on_the_whole_collection(mocap_db: Path, mocap_dir: Path, tmp_path: Path,
                                 capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    """The database of all of ../shared/mocap (Bandai's gestures and emotional rests too):
    the default stays within real people for the amplitudes, speeds and rates."""
    out = _simulate(tmp_path / "bvh", "--database", str(mocap_db))
    res = _evaluate(capsys, out, mocap_dir / "reactidle" / "genuine")
    for key in NEAR_MEDIAN:
        assert res["comparison"][key]["inside"], key
    assert res["files"]["summary"]["periodicity"]["median"] < 0.4


def test_the_acted_preset_is_livelier(
    default_crowd: Path, mocap_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    acted = _simulate(tmp_path / "acted", "--profile", "acted")
    res = _evaluate(capsys, acted, mocap_dir / "reactidle" / "acted")
    calm = _evaluate(capsys, default_crowd, mocap_dir / "reactidle" / "genuine")
    for key in ("sway_cm", "head_cm", "shifts_per_min", "wrist_cm", "neck_head_deg_s"):
        assert res["comparison"][key]["inside"], key
    # livelier: more sway and head motion (acted people shift no more often than others)
    for key, factor in (("sway_cm", 1.3), ("head_cm", 1.1)):
        assert (res["files"]["summary"][key]["median"]
                > factor * calm["files"]["summary"][key]["median"]), key  # fmt: skip


def test_emotion_still_modulates(capsys: pytest.CaptureFixture[str]) -> None:
    """Higher activation: shorter pauses (equation 2) and more shifts."""
    out = {}
    for a in ("-0.8", "0.8"):
        capsys.readouterr()
        assert main(["simulate", "--characters", "12", "--seconds", "120", "--seed", "77",
                     "--emotion", f"0,{a}", "--json"]) == 0  # fmt: skip
        out[a] = json.loads(capsys.readouterr().out)
    assert out["0.8"]["mean_pause_s"] < 0.6 * out["-0.8"]["mean_pause_s"]
    assert out["0.8"]["shifts_per_minute"] > 1.3 * out["-0.8"]["shifts_per_minute"]

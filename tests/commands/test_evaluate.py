"""``posecast evaluate idle``: idle statistics of BVH files, beside a reference set."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from posecast.cli import main
from posecast.engine.idle.quality import STATISTIC_KEYS


@pytest.fixture(scope="module")
def simulated(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three characters of the synthetic starter database, 30 s each, as BVH."""
    out = tmp_path_factory.mktemp("evaluate") / "bvh"
    args = ["simulate", "--database", "starter", "--characters", "3", "--seconds", "30",
            "--seed", "3", "--bvh-out", str(out)]  # fmt: skip
    assert main(args) == 0
    return out


def _run(capsys: pytest.CaptureFixture[str], *args: str) -> dict:  # type: ignore[type-arg]
    assert main(["evaluate", "idle", *args, "--json"]) == 0
    return json.loads(capsys.readouterr().out)  # type: ignore[no-any-return]


def test_json_contract(simulated: Path, capsys: pytest.CaptureFixture[str]) -> None:
    res = _run(capsys, str(simulated))
    assert res["reference"] is None and res["comparison"] is None
    files = res["files"]
    assert [t["name"] for t in files["takes"]] == [f"character_00{i}.bvh" for i in range(3)]
    for t in files["takes"]:
        assert t["reference_pose"] == "canonical" and t["seconds"] == pytest.approx(30.0)
        assert set(STATISTIC_KEYS) <= set(t)
        # alive: the starter's crowd sways, shifts and moves its head; nothing is frozen
        assert t["sway_cm"] > 0.1 and t["head_cm"] > 0.1 and t["frozen_share"] < 0.05
    assert set(files["summary"]) == set(STATISTIC_KEYS)
    s = files["summary"]["sway_cm"]
    assert s["min"] <= s["p10"] <= s["median"] <= s["p90"] <= s["max"]
    assert files["sway_ratio"] >= 1.0


def test_beside_a_reference(simulated: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Against itself every median is inside and the ratios are 1; windows split takes."""
    one = str(simulated / "character_000.bvh")
    res = _run(capsys, str(simulated), "--reference", str(simulated))
    assert all(res["comparison"][k]["inside"] for k in STATISTIC_KEYS)
    ratios = [res["comparison"][k]["ratio"] for k in STATISTIC_KEYS]
    assert all(r is None or r == pytest.approx(1.0) for r in ratios)
    win = _run(capsys, one, "--window", "10")
    assert [t["name"] for t in win["files"]["takes"]] == [
        "character_000.bvh@0-10s",
        "character_000.bvh@10-20s",
        "character_000.bvh@20-30s",
    ]
    assert main(["evaluate", "idle", one, "--reference", one]) == 0
    text = capsys.readouterr().out
    assert "pelvis lateral sway" in text and "inside" in text and "pops" in text


def test_recorded_bvh_is_retargeted(mocap_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A ReActIdle recording is retargeted against its family's reference pose (the one
    ``db build`` uses), an ACCAD one against ACCAD's."""
    res = _run(capsys, str(mocap_dir / "reactidle/genuine/003_genuine.bvh"),
               str(mocap_dir / "accad-female1/Female1_A01_Stand.bvh"))  # fmt: skip
    refs = [t["reference_pose"] for t in res["files"]["takes"]]
    assert refs == ["reactidle/acted/010_acted.bvh", "accad-female1/Female1_A01_Stand.bvh"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["/nonexistent/x.bvh"], "no such file"),
        (["{empty}"], "no motion files"),
        (["{one}", "--window", "1"], "--window must be at least 2"),
        (["{one}", "--window", "40"], "shorter"),
        (["{broken}"], "broken.bvh"),
    ],
)
def test_bad_input_is_one_line(
    simulated: Path, tmp_path: Path, args: list[str], message: str,
    capsys: pytest.CaptureFixture[str],
) -> None:  # fmt: skip
    (tmp_path / "empty").mkdir()
    (tmp_path / "broken.bvh").write_text("HIERARCHY\nROOT x {\n")
    subst = {"{empty}": str(tmp_path / "empty"), "{one}": str(simulated / "character_000.bvh"),
             "{broken}": str(tmp_path / "broken.bvh")}  # fmt: skip
    assert main(["evaluate", "idle", *[subst.get(a, a) for a in args]]) == 1
    err = capsys.readouterr().err
    assert err.startswith("posecast evaluate: error:") and message in err
    assert len(err.strip().splitlines()) == 1

"""``posecast evaluate naturalize`` through ``posecast.cli.main``: a folder of gestures
(written from the built-in database's), a database file, and bad arguments."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from posecast.cli import main
from posecast.engine.database.motiondb import ClipKind, MotionDB
from posecast.formats.bvh import write_bvh


@pytest.fixture(scope="module")
def gesture_folder(tmp_path_factory: pytest.TempPathFactory, starter_db: MotionDB) -> Path:
    """Six of the built-in database's gesture clips as BVH files named lexeme_style_n."""
    sk = starter_db.skeleton
    out = tmp_path_factory.mktemp("gestures") / "capture"
    out.mkdir()
    picked: dict[str, int] = {}
    for c in starter_db.clips_of_kind(ClipKind.GESTURE):
        lex, style = starter_db.clip_lexemes[c], starter_db.clip_styles[c] or "normal"
        if picked.get(lex, 0) >= 2 or (len(picked) >= 3 and lex not in picked):
            continue
        picked[lex] = picked.get(lex, 0) + 1
        s, e = int(starter_db.clip_start[c]), int(starter_db.clip_stop[c])
        write_bvh(out / f"{lex}_{style}_{picked[lex]}.bvh", list(sk.names), sk.parents,
                  sk.offsets, sk.end_offsets, starter_db.fps, starter_db.root_pos[s:e],
                  starter_db.rotations[s:e])  # fmt: skip
    assert len(list(out.glob("*.bvh"))) == 6
    return out


def test_a_folder_of_gestures(gesture_folder: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = main(["evaluate", "naturalize", str(gesture_folder.parent), "--gestures", "--pattern",
               r"^(?P<lexeme>[a-z]+)_(?P<style>[a-z-]+)_\d+\.bvh$", "--json",
               "--workers", "1"])  # fmt: skip
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["candidates"] == ["neutral", "regress", "scale", "map"]
    lex = [f for f in out["folds"] if f["by"] == "lexeme"]
    assert len(lex) == 3 and all(f["clips"] == 2 for f in lex)
    for f in out["folds"]:
        c = f["candidates"]
        assert c["neutral"]["gain"] == 0.0 and c["neutral"]["error_deg"] > 0
        assert set(c["regress"]["per_joint_deg"]) == {
            "vl5", "vl1", "vt10", "vt6", "vt1", "vc4", "vc2",
            "l_sternoclavicular", "r_sternoclavicular"}  # fmt: skip
        assert c["regress"]["keyed_moved_max_deg"] < 1e-6
        assert c["map"]["keyed_moved_max_deg"] < 1e-6
    assert set(out["summary"]["regress"]) >= {"lexeme", "keyed_moved_max_deg"}
    # the text table, one file per lexeme (the default pattern: the stem)
    rc = main(["evaluate", "naturalize", str(gesture_folder), "--gestures", "--by", "lexeme",
               "--candidates", "regress", "--per-joint", "--workers", "1"])  # fmt: skip
    assert rc == 0
    text = capsys.readouterr().out
    assert "held-out lexeme" in text and "regress" in text and "vc2" in text
    assert text.count("_normal_") + text.count("_happy_") + text.count("_sad_") >= 1
    # the realizer's case: relative to the family's rest posture, no family given
    rc = main(["evaluate", "naturalize", str(gesture_folder), "--gestures", "--by", "lexeme",
               "--candidates", "regress", "--at-rest", "--json", "--workers", "1"])  # fmt: skip
    assert rc == 0
    rest = json.loads(capsys.readouterr().out)
    assert rest["at_rest"] is True and len(rest["folds"]) == 6
    assert all(f["candidates"]["regress"]["keyed_moved_max_deg"] < 1e-6 for f in rest["folds"])


def test_a_database_tested_on_another_capture(
    gesture_folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    db = tmp_path / "starter.db"
    assert main(["db", "build", "--starter", "-o", str(db)]) == 0
    capsys.readouterr()
    rc = main(["evaluate", "naturalize", str(gesture_folder), "--gestures", "--database",
               str(db), "--by", "lexeme", "--json", "--workers", "1"])  # fmt: skip
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["protocol"] == f"fitted on {db}" and len(out["folds"]) == 6


@pytest.mark.parametrize(
    ("args", "msg"),
    [
        (["--by", "take"], "--by takes lexeme, style or both"),
        (["--candidates", "regress,oracle"], "unknown candidate(s) oracle"),
        (["--pattern", "x"], "--pattern needs --gestures"),
        (["--gestures", "--pattern", "(?P<style>x)"], "--pattern needs a named group 'lexeme'"),
        (["--gestures", "--pattern", "(unclosed"], "--pattern: missing )"),
        ([], "no gesture clips in SOURCE"),  # no manifest: long idles
    ],
)
def test_bad_arguments(
    args: list[str], msg: str, gesture_folder: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["evaluate", "naturalize", str(gesture_folder), *args, "--workers", "1"]) == 1
    err = capsys.readouterr().err
    assert msg in err, err


def test_evaluate_without_a_subcommand_prints_help(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate"]) == 2
    assert "naturalize" in capsys.readouterr().out.split("positional arguments")[-1]


def test_on_the_real_database(mocap_db: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from posecast.engine.gesture.dependent_eval import evaluate, folds
    from posecast.formats.database import load_database

    assert main(["evaluate", "naturalize", str(mocap_db), "--by", "lexeme", "--candidates",
                 "regress", "--json"]) == 0  # fmt: skip
    out = json.loads(capsys.readouterr().out)
    db = load_database(mocap_db)
    want = evaluate(db, folds(db, ("lexeme",)), ("neutral", "regress"))
    got = {f["held_out"]: f["candidates"]["regress"]["error_deg"] for f in out["folds"]}
    assert got == {r.fold.name: round(r.error("regress"), 4) for r in want}
    gains = [f["candidates"]["regress"]["gain"] for f in out["folds"]]
    assert np.min(gains) >= 0.2  # issue 15's target on every held-out lexeme (measured 21-56%)

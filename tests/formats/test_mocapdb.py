"""The motion database built from ../shared/mocap, the manifest, and ``posecast db``.

The full build runs once per session (``mocap_db`` in conftest.py, shared with the idle
engine's tests) and is checked against the Done-when figures of the foundation issue.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from posecast.cli import main
from posecast.engine.core.emotion import STYLES
from posecast.engine.core.skeleton import CANONICAL, UPPER_BODY
from posecast.engine.database.build import fk_positions
from posecast.engine.database.motiondb import ClipKind, Posture
from posecast.formats.database import load_database
from posecast.formats.mocapdb import (
    BuildError,
    ManifestError,
    build_database,
    committed_manifest_path,
    discover_bvh,
    load_manifest,
    select_manifest,
)

J = CANONICAL.index
PAIRS = ("left->right", "left->both", "right->left", "right->both", "both->left", "both->right")


def _info(path: Path, capsys: pytest.CaptureFixture[str]) -> dict[str, Any]:
    assert main(["db", "info", str(path), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


# ------------------------------------------------------------------------ the full build


def test_full_build_meets_the_done_when_figures(
    mocap_db_build: tuple[Path, float], capsys: pytest.CaptureFixture[str]
) -> None:
    path, seconds = mocap_db_build
    info = _info(path, capsys)
    print(f"build {seconds:.1f} s; transitions {info['transitions']}; "
          f"upper PCA 20: {info['pca']['upper']['cumulative']['20']:.4f}")  # fmt: skip
    assert seconds < 120.0
    assert info["synthetic"] is False
    assert info["fps"] == 30.0
    assert info["skeleton"]["joints"] == list(CANONICAL.names)
    assert info["skeleton"]["parents"] == [int(p) for p in CANONICAL.parents]
    assert info["skeleton"]["upper_body"] == list(UPPER_BODY)
    assert set(info["transitions"]) == set(PAIRS)
    assert all(info["transitions"][p] >= 1 for p in PAIRS)
    assert sum(info["transitions"].values()) >= 30
    rich = {k: v for k, v in info["gestures"].items() if len(v) >= 5}
    assert len(rich) >= 4, info["gestures"]
    assert {"bow", "bye", "byebye", "guide"} <= set(rich)
    upper = info["pca"]["upper"]["explained_variance_ratio"]
    assert len(upper) == 48 and len(info["pca"]["full"]["explained_variance_ratio"]) == 78
    assert sum(upper[:20]) >= 0.9
    assert info["supplemental"].get("look_around", 0) >= 1


def test_every_bvh_file_is_parsed(mocap_db: Path, mocap_dir: Path) -> None:
    db = load_database(mocap_db)
    assert db.meta["files_parsed"] == len(discover_bvh([mocap_dir]))
    used = set(db.meta["sources"])
    assert any(s.startswith("reactidle/") for s in used)
    assert any(s.startswith("accad-female1/") for s in used)
    assert any(s.startswith("bandai-namco/") for s in used)
    assert not any(s.startswith("cmu/") for s in used)  # retargeting tests only
    assert all(f.get("warnings") == [] for f in db.meta["files"]), [
        f for f in db.meta["files"] if f.get("warnings")
    ]


def test_load_is_fast_and_read_only(mocap_db: Path) -> None:
    t0 = time.perf_counter()
    db = load_database(mocap_db)
    elapsed = time.perf_counter() - t0
    print(f"load {elapsed * 1000:.1f} ms, {mocap_db.stat().st_size / 1e6:.1f} MB")
    assert elapsed < 1.0
    assert not db.rotations.flags.writeable and not db.clip_start.flags.writeable


def test_rests_keep_their_feet_and_transitions_one_foot(mocap_db: Path) -> None:
    """After resampling to 30 Hz and placement, as the engine will see them."""
    db = load_database(mocap_db)
    pos = fk_positions(db.root_pos, db.rotations)
    feet = [J["l_talocrural"], J["r_talocrural"]]
    worst_rest, worst_shift = 0.0, 0.0
    for c in db.clips_of_kind(ClipKind.REST):
        s, e = int(db.clip_start[c]), int(db.clip_stop[c])
        move = float(np.linalg.norm(pos[s:e, feet] - pos[s, feet], axis=-1).max())
        worst_rest = max(worst_rest, move)
        assert move < 0.01, (db.clip_names[c], move)
        assert db.contacts[s:e].mean() > 0.9, db.clip_names[c]
    for c in db.clips_of_kind(ClipKind.TRANSITION):
        s, e = int(db.clip_start[c]), int(db.clip_stop[c])
        slide = float(np.linalg.norm(pos[s:e, feet] - pos[s, feet], axis=-1).max(axis=0).min())
        worst_shift = max(worst_shift, slide)
        assert slide < 0.03, (db.clip_names[c], slide)
    print(f"largest foot movement: rest {worst_rest * 100:.2f} cm, "
          f"planted foot in a shift {worst_shift * 100:.2f} cm")  # fmt: skip


def test_annotations_reach_the_clips(mocap_db: Path) -> None:
    db = load_database(mocap_db)
    kind = np.asarray(db.clip_kind)
    for c in np.flatnonzero(kind == int(ClipKind.GESTURE)):
        style = db.clip_styles[c]
        assert style in STYLES
        iv = STYLES[style].interval
        np.testing.assert_allclose(db.clip_emotion_end[c], [iv.e_min, iv.e_max, iv.a_min, iv.a_max])
        sync = db.clip_sync[c]
        assert np.all(sync >= 0) and np.all(np.diff(sync) >= 0), db.clip_names[c]
        assert sync[-1] < db.clip_length(int(c))
        assert db.clip_modes[c] in ("", "left", "right", "both")
    # bye is a one-handed wave, byebye a two-handed one (found from the wrists)
    modes = {lex: [db.clip_modes[c] for c in np.flatnonzero(kind == int(ClipKind.GESTURE))
                   if db.clip_lexemes[c] == lex] for lex in ("bye", "byebye")}  # fmt: skip
    assert modes["bye"].count("right") >= 10 and modes["byebye"].count("both") >= 10
    # emotional resting postures from the Bandai styles' standing starts and ends
    rests = np.flatnonzero(kind == int(ClipKind.REST))
    emotional = {db.clip_styles[c] for c in rests if db.clip_styles[c]}
    assert len(emotional) >= 10 and {"normal", "sad", "happy"} <= emotional
    # balance shifts are placed on the disc from how they were performed
    # (engine.shift_emotion); those whose box holds the centre form the neutral set
    trans = np.flatnonzero(kind == int(ClipKind.TRANSITION))
    iv = np.asarray(db.clip_emotion_end[trans])
    holds_centre = (iv[:, 0] <= 0) & (iv[:, 1] >= 0) & (iv[:, 2] <= 0) & (iv[:, 3] >= 0)
    np.testing.assert_array_equal(db.clip_neutral[trans], holds_centre)
    assert 0.2 < holds_centre.mean() < 0.9
    assert iv[:, 2].min() < -0.5 and iv[:, 3].max() > 0.5  # brisk and sluggish shifts
    assert db.meta["shift_emotion"]["annotated"] == trans.size
    assert all(db.clip_from[c] != db.clip_to[c] for c in trans)
    assert all(db.clip_from[c] == db.clip_to[c] != int(Posture.NONE) for c in rests)
    assert np.all(db.clip_source_time[trans, 1] > db.clip_source_time[trans, 0])


def test_db_info_human_readable(mocap_db: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["db", "info", str(mocap_db)]) == 0
    out = capsys.readouterr().out
    assert "motion capture" in out and "left->" not in out
    assert "upper (48)" in out and "from\\to" in out


# ------------------------------------------------------------------------ manifest


def test_committed_manifest_matches_the_collection(mocap_dir: Path) -> None:
    man = load_manifest(committed_manifest_path())
    files = [p for p, _ in discover_bvh([mocap_dir])]
    for rule in man.rules:
        assert any(rule.matches(f) is not False for f in files), f"rule {rule.glob} matches nothing"
    for fam in man.families.values():
        assert fam.reference is not None and (mocap_dir / fam.reference).is_file(), fam
    kinds = {man.rule_for(f)[0].kind for f in files}
    assert kinds == {"idle", "gesture", "gestures", "supplemental", "exclude"}
    rule, groups = man.rule_for(mocap_dir / "bandai-namco/dataset-1/data/dataset-1_bye_sad_001.bvh")
    assert rule.kind == "gesture" and groups == {"lexeme": "bye", "style": "sad", "take": "001"}
    walk = man.rule_for(mocap_dir / "bandai-namco/dataset-1/data/dataset-1_walk_sad_001.bvh")[0]
    assert walk.kind == "exclude"
    # the committed manifest is picked automatically for its folders, not for others
    assert select_manifest(files[:1], None).name == "shared-mocap"
    assert select_manifest([Path("/elsewhere/take1.bvh")], None).name == "generic"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("version = 2", "version must be 1"),
        ("version = 1\n[[rules]]\nglob = 'x'\nkind = 'dance'", "kind must be one of"),
        ("version = 1\n[[rules]]\nkind = 'idle'", "'glob' .* is required"),
        ("version = 1\n[[rules]]\nglob = 'x'\nkind = 'idle'\ncolour = 1", "unknown key"),
        ("version = 1\n[[rules]]\nglob = 'x'\nkind = 'idle'\nemotion = 'ecstatic'", "emotion"),
        ("version = 1\n[[rules]]\nglob = 'x'\nkind = 'idle'\nemotion = [0.5, 0.1, 0, 1]",
         "emotion must be"),
        ("version = 1\n[[rules]]\nglob = 'x'\nkind = 'idle'\nfamily = 'nope'", "unknown family"),
        ("version = 1\n[[rules]]\nglob = 'x'\nkind = 'idle'\npattern = '('", "bad pattern"),
        ("version = 1\n[segment]\nsmoothness = 3", r"\[segment\]"),
        ("version = ", "not valid TOML"),
    ],
)  # fmt: skip
def test_bad_manifests(tmp_path: Path, text: str, message: str) -> None:
    p = tmp_path / "m.toml"
    p.write_text(text)
    with pytest.raises(ManifestError, match=message):
        load_manifest(p)


# ------------------------------------------------------------------------ smaller builds


def test_generic_build_of_unannotated_files(
    tmp_path: Path, mocap_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A folder the committed manifest does not know: every file is a standing idle."""
    own = tmp_path / "my-recordings"
    own.mkdir()
    for name in ("007_genuine.bvh", "002_genuine.bvh"):
        os.symlink(mocap_dir / "reactidle" / "genuine" / name, own / name)
    out = tmp_path / "own.db"
    assert main(["db", "build", str(own), "-o", str(out), "--no-progress"]) == 0
    assert "wrote" in capsys.readouterr().out
    info = _info(out, capsys)
    assert info["build"]["manifest"] == "generic"
    assert info["transitions_total"] >= 10 and info["kinds"]["gesture"] == 0
    db = load_database(out)
    assert set(db.clip_sources) == {"007_genuine.bvh", "002_genuine.bvh"}
    trans = db.clip_kind == int(ClipKind.TRANSITION)
    full = np.all(db.clip_emotion_end == np.array([-1, 1, -1, 1], dtype=np.float32), axis=1)
    assert full[~trans].all()  # rests: the whole disc
    assert not full[trans].any()  # shifts: kinematic boxes (engine.shift_emotion)


def test_worker_count_does_not_change_the_result(mocap_dir: Path) -> None:
    bandai = mocap_dir / "bandai-namco" / "dataset-1" / "data"
    src = [
        mocap_dir / "reactidle" / "genuine" / "003_genuine.bvh",
        bandai / "dataset-1_bye_sad_001.bvh",
        bandai / "dataset-1_walk_sad_001.bvh",
    ]
    one = build_database(src, progress=False, workers=1)
    two = build_database(src, progress=False, workers=2)
    assert one.clip_names == two.clip_names
    for name, arr in one.arrays().items():
        np.testing.assert_array_equal(arr, two.arrays()[name], err_msg=name)
    assert one.meta["files_parsed"] == 3 and one.meta["excluded"] == ["dataset-1_walk_sad_001.bvh"]
    assert "dataset-1_bye_sad_001#gesture" in one.clip_names


# ------------------------------------------------------------------------ CLI errors


def _build_error(args: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    assert main(["db", "build", *args]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0, err  # one line
    assert err.startswith("posecast db build: error: ")
    return err


def test_build_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "x.db")
    err = _build_error([str(tmp_path / "nowhere"), "-o", out], capsys)
    assert "nowhere: no such file or directory" in err
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("no motion here")
    assert "no motion files (.bvh, .usd" in _build_error([str(empty), "-o", out], capsys)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "broken.bvh").write_text("HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0\n}\n")
    err = _build_error([str(bad), "-o", out], capsys)
    assert "broken.bvh:" in err
    assert ":5:" in err or ":4:" in err
    assert "give at least one SOURCE" in _build_error(["-o", out], capsys)
    man = tmp_path / "m.toml"
    man.write_text("version = 3")
    assert "version must be 1" in _build_error([str(bad), "-o", out, "--manifest", str(man)],
                                               capsys)  # fmt: skip
    assert not Path(out).exists()


def test_build_starter_and_info_without_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "starter.db"
    assert main(["db", "build", "--starter", "-o", str(out)]) == 0
    capsys.readouterr()
    from_file = _info(out, capsys)
    assert main(["db", "info", "--starter", "--json"]) == 0
    starter = json.loads(capsys.readouterr().out)
    assert starter["synthetic"] is True and from_file["synthetic"] is True
    assert starter["path"] is None
    assert {k: v for k, v in starter.items() if k != "path"} == {
        k: v for k, v in from_file.items() if k != "path"
    }
    assert main(["db", "info", "--starter"]) == 0
    assert "synthetic" in capsys.readouterr().out
    # without FILE: the built-in database, real motion capture
    assert main(["db", "info", "--json"]) == 0
    builtin = json.loads(capsys.readouterr().out)
    assert builtin["synthetic"] is False and builtin["path"] is None
    assert main(["db", "info"]) == 0
    assert "<built-in>  [motion capture]" in capsys.readouterr().out
    assert main(["db", "info", str(tmp_path / "none.db")]) == 1
    assert "posecast db info: error:" in capsys.readouterr().err
    with pytest.raises(BuildError, match="no SOURCE"):
        discover_bvh([])

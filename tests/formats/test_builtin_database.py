"""The built-in database: real motion capture from ReActIdle and ACCAD only, compact,
shipped with its licences, the default of every command; the starter stays available."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from posecast.cli import main
from posecast.engine.core import rotations as R
from posecast.engine.database.motiondb import ClipKind
from posecast.formats.database import (
    DatabaseError,
    builtin_database_path,
    load_database,
    open_database,
    save_database,
)

REPO = Path(__file__).resolve().parents[2]


def test_the_builtin_database_is_real_compact_and_redistributable() -> None:
    path = builtin_database_path()
    assert path.is_file() and path.stat().st_size <= 10_000_000
    db = open_database()
    assert db.synthetic is False
    families = {s.split("/", 1)[0] for s in db.clip_sources}
    assert families == {"reactidle", "accad-female1"}  # never Bandai Namco's, never CMU's
    kind = np.asarray(db.clip_kind)
    assert (kind == int(ClipKind.TRANSITION)).sum() >= 100
    assert "conversation" in set(db.clip_lexemes) and (kind == int(ClipKind.SUPPLEMENTAL)).any()
    assert db.meta["repairs"]["joint_frames"] > 0 and db.meta["built_by"].endswith("build-default")
    # nothing of the machine it was built on
    assert "build_seconds" not in db.meta and "manifest_path" not in db.meta
    lic = path.parent / "licenses"
    assert "MIT License" in (lic / "ReActIdle-LICENSE.txt").read_text()
    assert "ACCAD, The Ohio State University" in (lic / "ACCAD-LICENSE.txt").read_text()
    credits = (lic / "CREDITS.txt").read_text()
    assert "ACCAD, The Ohio State University" in credits and "CC BY 3.0" in credits
    readme = (REPO / "README.md").read_text()
    assert "ACCAD, The Ohio State University" in readme and "ReActIdle" in readme


def test_it_ships_in_the_wheel() -> None:
    """The package-data globs of pyproject.toml match the database and its licences."""
    data = tomllib.loads((REPO / "pyproject.toml").read_text())
    globs = data["tool"]["setuptools"]["package-data"]["posecast"]
    pkg = REPO / "server" / "posecast"
    shipped = {p for g in globs for p in pkg.glob(g)}
    path = builtin_database_path()
    assert path in shipped
    assert set((path.parent / "licenses").glob("*.txt")) <= shipped


def test_info_without_a_file_is_the_builtin(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["db", "info", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["synthetic"] is False and info["path"] is None
    assert set(info["performers"]) >= {"accad-female1", "reactidle-007"}
    assert main(["db", "info", "--starter", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["synthetic"] is True
    assert open_database("starter").synthetic is True


def test_compact_files_round_trip(starter_db, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """Without rotations (derived again from the exp maps), gzip-compressed, the same
    bytes for the same database; a damaged one is a precise error."""
    a, b = tmp_path / "a.db.gz", tmp_path / "b.db.gz"
    save_database(starter_db, a, compact=True)
    save_database(starter_db, b, compact=True)
    assert a.read_bytes() == b.read_bytes()
    plain = tmp_path / "plain.db"
    save_database(starter_db, plain)
    assert a.stat().st_size < 0.6 * plain.stat().st_size
    back = load_database(a)
    for name in ("root_pos", "expmap", "contacts", "clip_start", "clip_kind"):
        np.testing.assert_array_equal(getattr(back, name), getattr(starter_db, name))
    assert not back.rotations.flags.writeable and not back.expmap.flags.writeable
    ang = R.quat_angle(np.asarray(back.rotations, np.float64),
                       np.asarray(starter_db.rotations, np.float64))  # fmt: skip
    assert ang.max() < 1e-3
    assert back.clip_names == starter_db.clip_names and back.meta == starter_db.meta
    bad = tmp_path / "bad.db.gz"
    bad.write_bytes(a.read_bytes()[:1000])
    with pytest.raises(DatabaseError, match=r"bad\.db\.gz"):
        load_database(bad)


def test_build_default_is_reproducible(mocap_dir: Path, tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:  # fmt: skip
    """``posecast db build-default`` rebuilds the committed file byte for byte."""
    out = tmp_path / "default.db.gz"
    assert main(["db", "build-default", "--mocap", str(mocap_dir), "-o", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    assert out.read_bytes() == builtin_database_path().read_bytes()
    for name in ("ReActIdle-LICENSE.txt", "ACCAD-LICENSE.txt", "CREDITS.txt"):
        assert (tmp_path / "licenses" / name).read_text() == (
            builtin_database_path().parent / "licenses" / name
        ).read_text()
    assert main(["db", "build-default", "--mocap", str(tmp_path / "none")]) == 1
    assert "no such directory" in capsys.readouterr().err

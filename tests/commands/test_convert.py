"""``posecast convert``: through ``posecast.cli.main``."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from posecast.cli import main
from posecast.engine.core import rotations as R
from posecast.engine.core.skeleton import CANONICAL, REST_ROOT_HEIGHT
from posecast.formats.bvh import read_bvh, write_bvh
from posecast.formats.retarget import retarget

STAND = "accad-female1/Female1_A01_Stand.bvh"
BOW = "bandai-namco/dataset-1/data/dataset-1_bow_normal_001.bvh"


def _err_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_one_input_one_file(mocap_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "stand.bvh"
    assert main(["convert", str(mocap_dir / STAND), "-o", str(out), "--order", "xyz"]) == 0
    m = read_bvh(out)
    assert m.names == list(CANONICAL.names) and m.scale == 1.0
    assert m.channels[1] == ["Xrotation", "Yrotation", "Zrotation"]
    want = retarget(read_bvh(mocap_dir / STAND))
    assert m.num_frames == want.num_frames and m.fps == want.fps
    assert float(np.max(R.quat_angle(m.rotations, want.rotations))) < 1e-3
    np.testing.assert_allclose(m.root_positions, want.root_pos, atol=1e-5)


def test_several_inputs_into_a_folder(
    mocap_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "converted"
    assert main(["convert", str(mocap_dir / STAND), str(mocap_dir / BOW), "-o", str(out)]) == 0
    written = sorted(p.name for p in out.iterdir())
    assert written == ["Female1_A01_Stand.bvh", "dataset-1_bow_normal_001.bvh"]
    report = capsys.readouterr().out
    assert "profile accad" in report and "profile bandai" in report
    # a converted file converts again onto itself (H-Anim names, metres)
    again = tmp_path / "again.bvh"
    assert main(["convert", str(out / written[0]), "-o", str(again)]) == 0
    assert "already on the canonical skeleton: copied exactly" in capsys.readouterr().out
    np.testing.assert_array_equal(read_bvh(again).rotations.shape, read_bvh(out / written[0])
                                  .rotations.shape)  # fmt: skip


def _canonical_file(path: Path, locals_q: np.ndarray, root: np.ndarray, root_offset: float) -> None:
    offsets = np.array(CANONICAL.offsets)
    offsets[0] = (0.0, root_offset, 0.0)
    write_bvh(path, list(CANONICAL.names), CANONICAL.parents, offsets, CANONICAL.end_offsets,
              30.0, root, locals_q)  # fmt: skip


@pytest.mark.parametrize("root_offset", [0.0, REST_ROOT_HEIGHT])
def test_a_canonical_file_converts_onto_itself_exactly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], root_offset: float
) -> None:
    """Frame 0 with raised, twisted arms and a turned root (no standing reference): every
    rotation, the root's twist included, and the root translation come back as written."""
    rng = np.random.default_rng(4)
    t = np.linspace(0, 1, 40)[:, None, None]
    q = R.quat_from_expmap(rng.normal(0, 0.8, (1, 25, 3)) + t * rng.normal(0, 0.5, (1, 25, 3)))
    root = np.stack([np.linspace(2, 3, 40), 0.9 + 0.02 * np.sin(np.arange(40)),
                     np.full(40, -1.5)], 1)  # fmt: skip
    src, out = tmp_path / "canonical.bvh", tmp_path / "out.bvh"
    _canonical_file(src, q, root, root_offset)
    assert main(["convert", str(src), "-o", str(out)]) == 0
    assert "copied exactly" in capsys.readouterr().out
    a, b = read_bvh(src), read_bvh(out)
    assert b.names == list(CANONICAL.names)
    assert float(np.degrees(R.quat_angle(a.rotations, b.rotations)).max()) < 0.01
    assert float(np.degrees(R.quat_angle(q, b.rotations)).max()) < 0.01
    np.testing.assert_allclose(b.root_positions, root, atol=2e-6)


def test_simulate_output_converts_onto_itself_exactly(tmp_path: Path) -> None:
    sim = tmp_path / "sim"
    assert main(["simulate", "--characters", "2", "--seconds", "8", "--seed", "3",
                 "--bvh-out", str(sim)]) == 0  # fmt: skip
    for f in sorted(sim.glob("*.bvh")):
        out = tmp_path / f"conv_{f.name}"
        assert main(["convert", str(f), "-o", str(out)]) == 0
        a, b = read_bvh(f), read_bvh(out)
        err = np.degrees(R.quat_angle(a.rotations, b.rotations))
        assert float(err.max()) < 0.01, (f.name, float(err.max()))
        np.testing.assert_allclose(b.root_positions, a.root_positions, atol=2e-6)


def test_one_input_into_a_folder_given_with_a_slash(mocap_dir: Path, tmp_path: Path) -> None:
    assert main(["convert", str(mocap_dir / STAND), "-o", f"{tmp_path}/new/"]) == 0
    assert (tmp_path / "new" / "Female1_A01_Stand.bvh").is_file()


@pytest.mark.parametrize(
    ("make", "args", "match"),
    [
        ("truncated", ["-o", "{tmp}/x.bvh"], r"^posecast convert: error: bad\.bvh:\d+: expected"),
        ("missing", ["-o", "{tmp}/x.bvh"], r"^posecast convert: error: .*nope\.bvh: No such file"),
        ("ok", ["-o", "{tmp}/x.txt"], r"error: output file .*x\.txt' must end in \.bvh"),
        ("ok", ["--units", "furlong", "-o", "{tmp}/x.bvh"], r"error: --units must be auto"),
        ("ok", ["--units", "-1", "-o", "{tmp}/x.bvh"], r"error: --units must be a positive"),
        ("nohuman", ["-o", "{tmp}/x.bvh"], r"error: bad\.bvh: profile 'hanim' maps no legs"),
        ("clash", ["-o", "{tmp}/out/"], r"error: .* and .* would both write .*bad\.bvh$"),
    ],
)
def test_bad_input_exits_nonzero_with_one_line(
    make: str,
    args: list[str],
    match: str,
    mocap_dir: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    src = tmp_path / "bad.bvh"
    real = (mocap_dir / STAND).read_text()
    inputs = [str(src)]
    if make == "truncated":
        src.write_text(real[:2000])
    elif make == "missing":
        inputs = [str(tmp_path / "nope.bvh")]
    elif make == "nohuman":
        src.write_text(_CHAIN)
    else:
        src.write_text(real)
        if make == "clash":
            (tmp_path / "sub").mkdir()
            (tmp_path / "sub" / "bad.bvh").write_text(real)
            inputs.append(str(tmp_path / "sub" / "bad.bvh"))
    argv = ["convert", *inputs, *(a.replace("{tmp}", str(tmp_path)) for a in args)]
    assert main(argv) == 1
    line = _err_line(capsys)
    assert re.search(match, line), line
    assert not (tmp_path / "x.bvh").exists()


_CHAIN = """HIERARCHY
ROOT a
{
	OFFSET 0 0 0
	CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
	JOINT b
	{
		OFFSET 0 1 0
		CHANNELS 3 Zrotation Xrotation Yrotation
		End Site
		{
			OFFSET 0 1 0
		}
	}
}
MOTION
Frames: 1
Frame Time: 0.0333333
0 0 0 0 0 0 0 0 0
"""


def test_names_no_profile_knows_convert_by_structure(
    mocap_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """ACCAD's skeleton with its hips and thighs renamed: no profile maps the legs, the
    structure does, and the result is the original's."""
    src = tmp_path / "renamed.bvh"
    src.write_text((mocap_dir / STAND).read_text().replace("Hips", "Pelvis")
                   .replace("UpLeg", "Thigh"))  # fmt: skip
    assert main(["convert", str(src), "-o", str(tmp_path / "r.bvh")]) == 0
    assert "mapped by the structure" in capsys.readouterr().out
    want = retarget(read_bvh(mocap_dir / STAND))
    got = read_bvh(tmp_path / "r.bvh")
    assert float(np.degrees(R.quat_angle(got.rotations, want.rotations)).max()) < 0.01


def test_frame_count_mismatch_is_a_warning_not_an_error(
    mocap_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = tmp_path / "short.bvh"
    src.write_text((mocap_dir / STAND).read_text().replace("Frames:\t91", "Frames:\t95"))
    assert main(["convert", str(src), "-o", str(tmp_path / "o.bvh")]) == 0
    err = capsys.readouterr().err
    assert "warning: short.bvh: the header says Frames: 95 but 91 frame rows follow" in err


def test_refuses_to_overwrite_its_input(
    mocap_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = tmp_path / "a.bvh"
    src.write_text((mocap_dir / STAND).read_text())
    assert main(["convert", str(src), "-o", str(tmp_path)]) == 1
    assert "would overwrite its input" in _err_line(capsys)


def test_shared_reference(
    mocap_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    crouch = mocap_dir / "accad-female1" / "Female1_B25_CrouchToWalk.bvh"
    ref = f"{mocap_dir / STAND}:10"
    assert main(["convert", str(crouch), "-o", str(tmp_path / "c.bvh"), "--reference", ref]) == 0
    m = read_bvh(crouch)
    want = retarget(m, reference=(read_bvh(mocap_dir / STAND), 10))
    got = read_bvh(tmp_path / "c.bvh")
    assert float(np.max(R.quat_angle(got.rotations, want.rotations))) < 1e-3
    capsys.readouterr()
    bad = ["convert", str(crouch), "-o", str(tmp_path / "d.bvh"), "--reference", ref[:-3] + ":999"]
    assert main(bad) == 1
    assert "reference frame 999 is outside Female1_A01_Stand.bvh's 91 frames" in _err_line(capsys)
    assert main([*bad[:-1], str(mocap_dir / BOW)]) == 1
    assert "has a different skeleton" in _err_line(capsys)

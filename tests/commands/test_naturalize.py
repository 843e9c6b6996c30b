"""``posecast naturalize`` through ``posecast.cli.main``: exact round trips and modes that
cannot do anything (the built-in database: no motion capture needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from posecast.cli import main
from posecast.engine.core import rotations as R
from posecast.engine.core.skeleton import CANONICAL, LOWER_MASK
from posecast.engine.gesture.dependent import DEPENDENT_JOINTS
from posecast.engine.gesture.pcafilter import joint_mask
from posecast.formats.bvh import read_bvh, write_bvh

TRUNK = joint_mask("vl5 vl1 vt10 vt6 vt1 vc4 vc2 l_sternoclavicular r_sternoclavicular")


def _write(path: Path, q: np.ndarray) -> None:
    root = np.tile([0.3, 0.93, -0.2], (q.shape[0], 1))
    write_bvh(path, list(CANONICAL.names), CANONICAL.parents, CANONICAL.offsets,
              CANONICAL.end_offsets, 30.0, root, q)  # fmt: skip


def _keyed(frames: int = 30, seed: int = 1) -> np.ndarray:
    """Arms and head keyed (frame 0 raised and twisted, not a rest pose), trunk neutral."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, frames)[:, None, None]
    e = rng.normal(0, 0.7, (1, 25, 3)) + t * rng.normal(0, 0.4, (1, 25, 3))
    e = np.broadcast_to(e, (frames, 25, 3)).copy()
    e[:, TRUNK] = 0.0
    e[:, LOWER_MASK] = 0.0
    return np.asarray(R.quat_from_expmap(e))


def _out_rotations(path: Path) -> np.ndarray:
    m = read_bvh(path)
    return m.rotations[:, [m.names.index(n) for n in CANONICAL.names]]


@pytest.mark.parametrize("mode", ["regress", "scale", "map"])
def test_kept_joints_stay_exactly_as_given(tmp_path: Path, mode: str) -> None:
    q = _keyed()
    src, out = tmp_path / "keyed.bvh", tmp_path / "out.bvh"
    _write(src, q)
    keep = joint_mask("l_shoulder r_elbow skullbase")
    assert main(["naturalize", str(src), "-o", str(out), "--mode", mode,
                 "--keep", "l_shoulder,r_elbow,skullbase"]) == 0  # fmt: skip
    d = np.degrees(R.quat_angle(_out_rotations(out), q))
    assert float(d[:, keep].max()) < 1e-3 and float(d[:, LOWER_MASK].max()) < 1e-3
    if mode != "scale":  # every joint it does not estimate is held exactly
        assert float(d[:, ~TRUNK].max()) < 1e-3
    assert float(d[:, TRUNK].max()) > 0.1
    np.testing.assert_allclose(read_bvh(out).root_positions, np.tile([0.3, 0.93, -0.2], (30, 1)),
                               atol=2e-6)  # fmt: skip


def test_a_mode_with_nothing_to_do_fails_or_warns(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rng = np.random.default_rng(3)
    full = R.quat_from_expmap(rng.normal(0, 0.3, (20, 25, 3)))  # every joint animated
    src, out = tmp_path / "full.bvh", tmp_path / "out.bvh"
    _write(src, full)
    for mode in ("regress", "map"):
        assert main(["naturalize", str(src), "-o", str(out), "--mode", mode]) == 2
        err = capsys.readouterr().err
        assert "nothing to estimate: the input animates every dependent joint" in err
        assert not out.exists()
    upper = " ".join(CANONICAL.names[9:])
    assert main(["naturalize", str(src), "-o", str(out), "--mode", "scale", "--keep",
                 upper]) == 2  # fmt: skip
    assert "nothing to filter: --keep protects every upper-body joint" in capsys.readouterr().err
    # a filter that keeps every component changes nothing: said, not silent
    assert main(["naturalize", str(src), "-o", str(out), "--mode", "scale",
                 "--filter-start", "48"]) == 0  # fmt: skip
    assert "warning: the output is the input" in capsys.readouterr().err


def test_regress_estimates_free_joints_only_and_checks_its_options(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    q = _keyed()
    src, out = tmp_path / "keyed.bvh", tmp_path / "out.bvh"
    _write(src, q)
    assert main(["naturalize", str(src), "-o", str(out), "--free", "vc4 vc2"]) == 0
    assert "learned estimate of vc4 vc2" in capsys.readouterr().err
    d = np.degrees(R.quat_angle(_out_rotations(out), q))
    free = joint_mask("vc4 vc2")
    assert float(d[:, ~free].max()) < 1e-3 and float(d[:, free].max()) > 0.01
    for bad, msg in (
        (["--free", "l_elbow"], "--mode regress estimates vl5"),
        (["--free", "vl5", "--mode", "scale"], "--free needs --mode regress or map"),
        (["--family", "synthetic", "--mode", "map"], "--family needs --mode regress"),
        (["--family", "nobody"], "--family 'nobody' is not a family of the database"),
        (["--style", "sad"], "--style needs --family"),
        (
            ["--family", "synthetic", "--style", "calm", "--database", "starter"],
            "--style 'calm': the database has no rest posture of synthetic in that style "
            "(styles: angry, happy, normal, proud, sad, tired)",
        ),
    ):
        assert main(["naturalize", str(src), "-o", str(out), *bad]) == 2, bad
        assert msg in capsys.readouterr().err, bad
    assert (
        main(
            [
                "naturalize",
                str(src),
                "-o",
                str(out),
                "--family",
                "synthetic",
                "--database",
                "starter",
            ]
        )
        == 0
    )  # the procedural database's family
    assert "rest posture of synthetic" in capsys.readouterr().err
    args = ["--family", "synthetic", "--style", "sad", "--database", "starter"]
    assert main(["naturalize", str(src), "-o", str(out), *args]) == 0
    assert "rest posture of synthetic in style sad" in capsys.readouterr().err
    d = np.degrees(R.quat_angle(_out_rotations(out), q))
    dep = joint_mask(" ".join(DEPENDENT_JOINTS))
    assert float(d[:, ~dep].max()) < 1e-3 and float(d[:, dep].max()) > 0.01

"""USD export and import (formats.usd, formats.take): usd-core reads our files back with the
same joint world positions; real BVH clips converted to centimetres and Z up, with a
shuffled animation joint order, import back to the same motion and go into a database."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")  # usd-core is in the dev extra: present in CI

from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt  # noqa: E402

from posecast.engine.core import rotations as R  # noqa: E402
from posecast.engine.core.kinematics import (  # noqa: E402
    canonical_end_positions,
    fk_canonical,
    forward_kinematics,
)
from posecast.engine.core.skeleton import CANONICAL  # noqa: E402
from posecast.engine.database.build import ClipData, assemble  # noqa: E402
from posecast.engine.database.motiondb import ClipKind  # noqa: E402
from posecast.formats.bvh import read_bvh  # noqa: E402
from posecast.formats.retarget import retarget  # noqa: E402
from posecast.formats.take import Take, export_take  # noqa: E402
from posecast.formats.usd import (  # noqa: E402
    UsdError,
    bvh_animation,
    list_usd_skeletons,
    read_usd_animation,
    read_usd_motion,
    world_positions_from_usd,
    write_usd,
)

BANDAI = "bandai-namco/dataset-1/data/dataset-1_bye_happy_001.bvh"
ACCAD = "accad-female1/Female1_A02_Sway.bvh"


def _take_from_clips(mocap_dir: Path) -> Take:
    """Two real clips retargeted onto the canonical skeleton, side by side, 2 s each."""
    a = retarget(read_bvh(mocap_dir / BANDAI))
    b = retarget(read_bvh(mocap_dir / ACCAD))
    f = 60
    root = np.stack([a.root_pos[:f], b.root_pos[:f] + np.float32([1.5, 0.0, 0.0])], axis=1)
    rot = np.stack([a.rotations[:f], b.rotations[:f]], axis=1)
    valid = np.ones((f, 2), bool)
    valid[50:, 1] = False  # the second character leaves: its range ends at row 50
    return Take(("bye", "sway"), ("Bye happy", "Sway"), 30.0, 1000, root, rot, valid)


def test_quatf_numpy_layout_is_xyzw() -> None:
    """The convention write_usd relies on: Vt.QuatfArray's buffer is x, y, z, w."""
    q = Vt.QuatfArray.FromNumpy(np.array([[0.1, 0.2, 0.3, 0.9]], dtype=np.float32))[0]
    assert q == Gf.Quatf(0.9, 0.1, 0.2, 0.3)


@pytest.mark.parametrize("suffix", [".usda", ".usdc", ".usd"])
def test_export_world_positions_match_ours(mocap_dir: Path, tmp_path: Path, suffix: str) -> None:
    take = _take_from_clips(mocap_dir)
    path = tmp_path / f"take{suffix}"
    export_take(take, path)
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert stage.GetTimeCodesPerSecond() == 30.0
    assert sorted(list_usd_skeletons(path)) == ["/Recording/bye/Skel", "/Recording/sway/Skel"]
    skel = UsdSkel.Skeleton(stage.GetPrimAtPath("/Recording/bye/Skel"))
    joints = [str(t) for t in skel.GetJointsAttr().Get()]
    assert joints[:3] == ["humanoid_root", "humanoid_root/l_hip", "humanoid_root/l_hip/l_knee"]
    assert len(joints) == 25 + 5  # the joints and the bone tips (head, hands, toes)
    anim = UsdSkel.Animation(stage.GetPrimAtPath("/Recording/bye/Skel/Anim"))
    for attr in (anim.GetTranslationsAttr(), anim.GetRotationsAttr(), anim.GetScalesAttr()):
        assert attr.GetNumTimeSamples() == 60

    g, p = fk_canonical(take.root_pos.astype(np.float64), take.rotations.astype(np.float64))
    tips = canonical_end_positions(g, p)
    frames = np.array([0, 17, 49])
    for col, name in enumerate(take.ids):
        paths, usd_pos = world_positions_from_usd(path, f"/Recording/{name}/Skel", frames)
        leaf = [p_.rsplit("/", 1)[-1] for p_ in paths]
        ours = np.concatenate([p[frames, col], tips[frames, col]], axis=1)
        # tips come after the 25 joints in ``ours``: 25 + the index of the joint they end
        order = [
            CANONICAL.index[n] if n in CANONICAL.index else 25 + CANONICAL.index[n[:-4]]
            for n in leaf
        ]
        err = np.linalg.norm(usd_pos - ours[:, order], axis=-1)
        assert err.max() < 2e-5, (name, err.max())  # float32 samples in USD
    # the second character's samples stop where its poses stopped
    sway = UsdSkel.Animation(stage.GetPrimAtPath("/Recording/sway/Skel/Anim"))
    assert sway.GetRotationsAttr().GetTimeSamples()[-1] == 49.0


def test_export_reads_back_into_the_same_local_motion(mocap_dir: Path, tmp_path: Path) -> None:
    take = _take_from_clips(mocap_dir)
    path = tmp_path / "take.usdc"
    export_take(take, path, ["bye"])
    anim = read_usd_animation(path)
    assert anim.names == CANONICAL.names
    np.testing.assert_array_equal(anim.parents, CANONICAL.parents)
    np.testing.assert_allclose(anim.end_offsets, CANONICAL.end_offsets, atol=1e-7)
    assert anim.fps == 30.0
    np.testing.assert_allclose(anim.root_pos, take.root_pos[:, 0], atol=1e-6)
    dots = np.abs(np.sum(anim.rotations * take.rotations[:, 0], axis=-1))
    assert np.all(dots > 1 - 1e-6)


def _shuffled(n: int, seed: int) -> list[int]:
    return [int(i) for i in np.random.default_rng(seed).permutation(n)]


@pytest.mark.parametrize("clip", [BANDAI, ACCAD])
def test_import_centimetres_z_up_any_joint_order(
    mocap_dir: Path, tmp_path: Path, clip: str
) -> None:
    """A real clip written as a Z-up, centimetre USD file with the animation's joints in a
    random order imports to the clip we read from BVH, and retargets identically."""
    motion = read_bvh(mocap_dir / clip)
    motion_short = bvh_animation(motion)
    n_usd = motion.num_joints + int(motion.has_end.sum())
    path = tmp_path / "user.usda"
    write_usd(
        path,
        [motion_short],
        meters_per_unit=0.01,
        up_axis="Z",
        animation_joint_order=_shuffled(n_usd, 7),
    )
    text = path.read_text()
    assert "metersPerUnit = 0.01" in text and 'upAxis = "Z"' in text
    # the file really is Z up: the root's height is along +Z, in centimetres
    stage = Usd.Stage.Open(str(path))
    anim_prim = next(p for p in stage.Traverse() if p.IsA(UsdSkel.Animation))
    t0 = np.asarray(UsdSkel.Animation(anim_prim).GetTranslationsAttr().Get(0))
    joints = [str(j) for j in UsdSkel.Animation(anim_prim).GetJointsAttr().Get()]
    root_row = next(i for i, j in enumerate(joints) if "/" not in j)
    assert t0[root_row, 2] == pytest.approx(100 * motion.root_positions[0, 1], rel=1e-5)

    back = read_usd_motion(path)
    assert back.names == motion.names
    np.testing.assert_array_equal(back.parents, motion.parents)
    np.testing.assert_array_equal(back.has_end, motion.has_end)
    np.testing.assert_allclose(back.end_offsets, motion.end_offsets, atol=1e-6)
    assert back.fps == motion.fps
    assert back.num_frames == motion.num_frames
    _, p_src = forward_kinematics(
        motion.parents, motion.positions, motion.root_positions, motion.rotations
    )
    _, p_usd = forward_kinematics(back.parents, back.positions, back.root_positions, back.rotations)
    assert np.abs(p_usd - p_src).max() < 1e-5  # float32 in the file

    want = retarget(motion)
    got = retarget(back)
    assert got.mapping == want.mapping and got.profile == want.profile
    _, pw = fk_canonical(want.root_pos.astype(np.float64), want.rotations.astype(np.float64))
    _, pg = fk_canonical(got.root_pos.astype(np.float64), got.rotations.astype(np.float64))
    assert np.abs(pg - pw).max() < 1e-4


def test_usd_clip_goes_into_a_database(mocap_dir: Path, tmp_path: Path) -> None:
    motion = read_bvh(mocap_dir / BANDAI)
    path = tmp_path / "bye.usdc"
    write_usd(path, [bvh_animation(motion)], meters_per_unit=0.01, up_axis="Z")
    res = retarget(read_usd_motion(path))
    clip = ClipData(
        name="bye_happy#usd",
        source=path.name,
        performer="bandai",
        kind=ClipKind.GESTURE,
        root_pos=res.root_pos,
        rotations=res.rotations,
        fps=res.fps,
        lexeme="bye",
        style="happy",
    )
    db = assemble([clip])
    assert db.num_clips == 1
    assert db.num_frames == round(motion.num_frames * 30.0 / motion.fps)
    assert db.clip_lexemes[0] == "bye"


def test_db_build_reads_usd_files(mocap_dir: Path, tmp_path: Path) -> None:
    """`posecast db build` takes USD files beside BVH: a long idle recording written as a
    centimetre, Z-up USD file is segmented into rests and balance shifts like its BVH."""
    from posecast.cli import main
    from posecast.formats.database import load_database

    bvh = mocap_dir / "reactidle" / "genuine" / "007_genuine.bvh"
    own = tmp_path / "recordings"
    own.mkdir()
    write_usd(own / "idle.usdc", [bvh_animation(read_bvh(bvh))], meters_per_unit=0.01,
              up_axis="Z")  # fmt: skip
    out, ref = tmp_path / "usd.db", tmp_path / "bvh.db"
    assert main(["db", "build", str(own), "-o", str(out), "--no-progress"]) == 0
    assert main(["db", "build", str(bvh), "-o", str(ref), "--no-progress"]) == 0
    db, db_ref = load_database(out), load_database(ref)
    assert set(db.clip_sources) == {"idle.usdc"}
    # The same segmentation up to float32 rounding in the file (thresholds may flip a
    # frame or a short rest).
    for kind in (ClipKind.TRANSITION, ClipKind.REST):
        n = int((np.asarray(db.clip_kind) == int(kind)).sum())
        n_ref = int((np.asarray(db_ref.clip_kind) == int(kind)).sum())
        assert n >= 5 and abs(n - n_ref) <= max(2, 0.1 * n_ref), (kind, n, n_ref)
    assert abs(db.num_frames - db_ref.num_frames) <= 0.02 * db_ref.num_frames
    (own / "broken.usda").write_text("#usda 1.0\n(\n")
    assert main(["db", "build", str(own), "-o", str(out), "--no-progress"]) != 0


def test_prim_transform_instead_of_up_axis(mocap_dir: Path, tmp_path: Path) -> None:
    """A Y-up stage whose skeleton prim is rotated -90 degrees about X (how some tools put
    Z-up data in a Y-up scene) imports like the Z-up file."""
    motion = read_bvh(mocap_dir / BANDAI)
    path = tmp_path / "zdata.usda"
    write_usd(path, [bvh_animation(motion)], meters_per_unit=0.01, up_axis="Z")
    stage = Usd.Stage.Open(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    skel = next(p for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton))
    UsdGeom.Xformable(skel).AddRotateXOp().Set(-90.0)
    stage.GetRootLayer().Save()
    back = read_usd_motion(path)
    _, p_src = forward_kinematics(
        motion.parents, motion.positions, motion.root_positions, motion.rotations
    )
    _, p_usd = forward_kinematics(back.parents, back.positions, back.root_positions, back.rotations)
    assert np.abs(p_usd - p_src).max() < 1e-5


def test_import_errors(mocap_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(UsdError, match="no such file"):
        read_usd_animation(tmp_path / "missing.usda")
    bad = tmp_path / "bad.usda"
    bad.write_text("#usda 1.0\n(\n this is not usd\n")
    with pytest.raises(UsdError, match="not a USD file"):
        read_usd_animation(bad)
    empty = tmp_path / "empty.usda"
    Usd.Stage.CreateNew(str(empty)).Save()
    with pytest.raises(UsdError, match="no Skeleton prim"):
        read_usd_animation(empty)

    take = _take_from_clips(mocap_dir)
    two = tmp_path / "two.usda"
    export_take(take, two)
    with pytest.raises(UsdError, match="2 animated skeletons; pick one"):
        read_usd_animation(two)
    assert read_usd_animation(two, "sway").num_frames == 50
    with pytest.raises(UsdError, match="no single Skeleton 'nobody'"):
        read_usd_animation(two, "nobody")

    scaled = tmp_path / "scaled.usda"
    export_take(take, scaled, ["bye"])
    stage = Usd.Stage.Open(str(scaled))
    anim = UsdSkel.Animation(stage.GetPrimAtPath("/Recording/bye/Skel/Anim"))
    s = np.ones((30, 3), dtype=np.float16)
    s[3] = 2.0
    anim.GetScalesAttr().Set(Vt.Vec3hArray.FromNumpy(s), 5.0)
    stage.GetRootLayer().Save()
    with pytest.raises(UsdError, match="is scaled at time 5"):
        read_usd_animation(scaled)

    unbound = tmp_path / "unbound.usda"
    stage = Usd.Stage.CreateNew(str(unbound))
    sk = UsdSkel.Skeleton.Define(stage, Sdf.Path("/Skel"))
    sk.CreateJointsAttr(Vt.TokenArray(["a", "a/b"]))
    stage.Save()
    with pytest.raises(UsdError, match="no Skeleton has a SkelAnimation bound"):
        read_usd_animation(unbound)


def test_write_errors(mocap_dir: Path, tmp_path: Path) -> None:
    anim = bvh_animation(read_bvh(mocap_dir / BANDAI))
    with pytest.raises(ValueError, match=r"ends in \.usda, \.usdc or \.usd"):
        write_usd(tmp_path / "x.fbx", [anim])
    with pytest.raises(ValueError, match="up_axis must be 'Y' or 'Z'"):
        write_usd(tmp_path / "x.usda", [anim], up_axis="X")
    with pytest.raises(ValueError, match="no animations"):
        write_usd(tmp_path / "x.usda", [])
    with pytest.raises(ValueError, match="permutation"):
        write_usd(tmp_path / "x.usda", [anim], animation_joint_order=[0, 0, 1])


def test_rotation_constant_maps_z_up_to_y_up() -> None:
    from posecast.formats.usd import _Z_TO_Y

    np.testing.assert_allclose(R.quat_rotate(_Z_TO_Y, [0.0, 0.0, 1.0]), [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R.quat_rotate(_Z_TO_Y, [0.0, 1.0, 0.0]), [0, 0, -1], atol=1e-12)

"""formats/bonemap.py: mapping skeletons no profile names from their structure, bone maps,
and their use by retarget, ``posecast convert`` and ``posecast db build``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from posecast.cli import main
from posecast.engine.core import rotations as R
from posecast.engine.core.skeleton import resolve_aliases
from posecast.formats.bonemap import (
    BoneMapError,
    load_bone_map,
    save_bone_map,
    validate_bone_map,
)
from posecast.formats.bvh import BVHMotion, read_bvh, write_bvh
from posecast.formats.retarget import RetargetError, bone_direction_errors, retarget

# The 19-joint naming of the issue: LeftShoulder is the upper arm, LeftCollar the clavicle.
# (name, parent, offset in metres in a T-pose: Y up, facing +Z, left +X)
NINETEEN: list[tuple[str, str | None, tuple[float, float, float]]] = [
    ("Hips", None, (0.0, 0.0, 0.0)),
    ("Chest", "Hips", (0.0, 0.12, -0.01)),
    ("Chest2", "Chest", (0.0, 0.25, 0.0)),
    ("Neck", "Chest2", (0.0, 0.16, 0.01)),
    ("Head", "Neck", (0.0, 0.1, 0.01)),
    ("LeftCollar", "Chest2", (0.03, 0.12, 0.02)),
    ("LeftShoulder", "LeftCollar", (0.16, 0.0, -0.01)),
    ("LeftElbow", "LeftShoulder", (0.29, 0.0, 0.0)),
    ("LeftWrist", "LeftElbow", (0.25, 0.0, 0.0)),
    ("RightCollar", "Chest2", (-0.03, 0.12, 0.02)),
    ("RightShoulder", "RightCollar", (-0.16, 0.0, -0.01)),
    ("RightElbow", "RightShoulder", (-0.29, 0.0, 0.0)),
    ("RightWrist", "RightElbow", (-0.25, 0.0, 0.0)),
    ("LeftHip", "Hips", (0.1, -0.05, 0.0)),
    ("LeftKnee", "LeftHip", (0.0, -0.44, 0.01)),
    ("LeftAnkle", "LeftKnee", (0.0, -0.42, -0.02)),
    ("RightHip", "Hips", (-0.1, -0.05, 0.0)),
    ("RightKnee", "RightHip", (0.0, -0.44, 0.01)),
    ("RightAnkle", "RightKnee", (0.0, -0.42, -0.02)),
]
ENDS = {"Head": (0.0, 0.2, 0.02), "LeftWrist": (0.09, 0.0, 0.0), "RightWrist": (-0.09, 0.0, 0.0),
        "LeftAnkle": (0.0, -0.06, 0.15), "RightAnkle": (0.0, -0.06, 0.15)}  # fmt: skip
WANT19 = {
    "Hips": "humanoid_root", "Chest": "vl5", "Chest2": "vt1", "Neck": "vc4",
    "Head": "skullbase", "LeftCollar": "l_sternoclavicular", "LeftShoulder": "l_shoulder",
    "LeftElbow": "l_elbow", "LeftWrist": "l_radiocarpal", "RightCollar": "r_sternoclavicular",
    "RightShoulder": "r_shoulder", "RightElbow": "r_elbow", "RightWrist": "r_radiocarpal",
    "LeftHip": "l_hip", "LeftKnee": "l_knee", "LeftAnkle": "l_talocrural",
    "RightHip": "r_hip", "RightKnee": "r_knee", "RightAnkle": "r_talocrural",
}  # fmt: skip
#: A rig where Shoulder is the upper arm on the chest (no clavicle), Mixamo's legs.
UPPER_ARM_SHOULDER: list[tuple[str, str | None, tuple[float, float, float]]] = [
    ("Hips", None, (0.0, 0.0, 0.0)),
    ("Spine", "Hips", (0.0, 0.1, 0.0)),
    ("Spine1", "Spine", (0.0, 0.12, 0.0)),
    ("Spine2", "Spine1", (0.0, 0.14, 0.0)),
    ("Neck", "Spine2", (0.0, 0.16, 0.0)),
    ("Head", "Neck", (0.0, 0.1, 0.0)),
    ("HeadTop_End", "Head", (0.0, 0.18, 0.0)),
    ("LeftShoulder", "Spine2", (0.18, 0.12, 0.0)),
    ("LeftForeArm", "LeftShoulder", (0.28, 0.0, 0.0)),
    ("LeftHand", "LeftForeArm", (0.25, 0.0, 0.0)),
    ("RightShoulder", "Spine2", (-0.18, 0.12, 0.0)),
    ("RightForeArm", "RightShoulder", (-0.28, 0.0, 0.0)),
    ("RightHand", "RightForeArm", (-0.25, 0.0, 0.0)),
    ("LeftUpLeg", "Hips", (0.09, -0.06, 0.0)),
    ("LeftLeg", "LeftUpLeg", (0.0, -0.42, 0.0)),
    ("LeftFoot", "LeftLeg", (0.0, -0.4, 0.0)),
    ("LeftToeBase", "LeftFoot", (0.0, -0.05, 0.12)),
    ("RightUpLeg", "Hips", (-0.09, -0.06, 0.0)),
    ("RightLeg", "RightUpLeg", (0.0, -0.42, 0.0)),
    ("RightFoot", "RightLeg", (0.0, -0.4, 0.0)),
    ("RightToeBase", "RightFoot", (0.0, -0.05, 0.12)),
]
UA_ENDS = {"HeadTop_End": (0.0, 0.0, 0.0), "LeftHand": (0.08, 0.0, 0.0),
           "RightHand": (-0.08, 0.0, 0.0), "LeftToeBase": (0.0, 0.0, 0.05),
           "RightToeBase": (0.0, 0.0, 0.05)}  # fmt: skip
_PAIRS = (("shoulder", "elbow"), ("elbow", "radiocarpal"), ("hip", "knee"), ("knee", "talocrural"))
LIMB_BONES = [f"{s}_{a}->{s}_{b}" for s in "lr" for a, b in _PAIRS]


def _write(path: Path, spec: list[tuple[str, str | None, tuple[float, float, float]]],
           ends: dict[str, tuple[float, float, float]], *, frames: int = 40, seed: int = 0,
           orients: bool = False, rename: dict[str, str] | None = None) -> Path:  # fmt: skip
    """A small BVH of ``spec``: frame 0 is the rest pose (a T-pose), then smooth random
    motion of every joint; ``orients`` turns every bone frame (so that the rest pose's
    bones no longer lie along the axes, like Bandai's), then frame 0 stands with arms
    down; ``rename`` changes names after the fact."""
    names = [n for n, _, _ in spec]
    parents = np.array([-1 if p is None else names.index(p) for _, p, _ in spec])
    off = np.array([o for _, _, o in spec], dtype=np.float64)
    end = np.array([ends.get(n, (0.0, 0.0, 0.0)) for n in names], dtype=np.float64)
    nj = len(names)
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, frames)[:, None, None]
    loc = R.quat_from_expmap(t * rng.normal(0, 0.6, (1, nj, 3))
                             + 0.2 * np.sin(5 * t) * rng.normal(0, 1, (1, nj, 3)))  # fmt: skip
    if orients:  # G_s = G * C: the same motion in other bone frames, frame 0 arms down
        down = {n: R.quat_from_axis_angle([0.0, 0.0, 1.0], (-1.3 if "Left" in n else 1.3))
                for n in names if n.endswith("Shoulder")}  # fmt: skip
        for n, q in down.items():
            loc[:, names.index(n)] = R.quat_mul(q, loc[:, names.index(n)])
        c = R.quat_from_expmap(rng.normal(0, 1.5, (nj, 3)))
        c_par = np.concatenate([R.quat_identity((1,)), c[parents[1:]]])
        loc = R.quat_mul(R.quat_mul(R.quat_conj(c_par), loc), c)
        off = R.quat_rotate(R.quat_conj(c_par), off)
        end = R.quat_rotate(R.quat_conj(c), end)
    root = np.stack([np.linspace(0, 0.3, frames), np.full(frames, 0.95), np.zeros(frames)], 1)
    if rename:
        names = [rename.get(n, n) for n in names]
    write_bvh(path, names, parents, off, end, 30.0, root, loc)
    return path


def _limb_errors(path: Path, **kw: object) -> dict[str, float]:
    m = read_bvh(path, units="m")
    res = retarget(m, **kw)  # type: ignore[arg-type]
    checks = {b.name: float(b.degrees.max()) for b in bone_direction_errors(m, res)}
    return {k: checks[k] for k in LIMB_BONES + [f"{s}_radiocarpal->tip" for s in "lr"]
            if k in checks}  # fmt: skip


@pytest.mark.parametrize("orients", [False, True])
def test_the_19_joint_naming_converts_by_structure(tmp_path: Path, orients: bool) -> None:
    """No profile maps it (and Unity's would take LeftShoulder for the clavicle): the
    structure does, every limb bone within 2 degrees of its source over the motion."""
    f = _write(tmp_path / "nineteen.bvh", NINETEEN, ENDS, orients=orients)
    m = read_bvh(f, units="m")
    assert resolve_aliases(m.names, "unity").get("LeftShoulder") == "l_sternoclavicular"
    res = retarget(m)
    assert res.profile == "structure" and "maps no legs" in res.note
    assert res.mapping == WANT19
    errs = _limb_errors(f)
    assert len(errs) >= 10
    assert max(errs.values()) < 2.0, errs


def test_unknown_names_and_swapped_names_take_their_sides_from_geometry(tmp_path: Path) -> None:
    anon = {n: f"j{i:02d}" for i, (n, _, _) in enumerate(NINETEEN)}
    f = _write(tmp_path / "anon.bvh", NINETEEN, ENDS, rename=anon)
    res = retarget(read_bvh(f, units="m"))
    assert res.profile == "structure"
    assert res.mapping == {anon[k]: v for k, v in WANT19.items()}
    assert max(_limb_errors(f).values()) < 2.0
    # names that lie about the side: the geometry decides (the names are hints)
    swap = {n: n.replace("Left", "Tmp").replace("Right", "Left").replace("Tmp", "Right")
            for n, _, _ in NINETEEN}  # fmt: skip
    g = _write(tmp_path / "swapped.bvh", NINETEEN, ENDS, rename=swap)
    res = retarget(read_bvh(g, units="m"))
    assert res.mapping["RightShoulder"] == "l_shoulder" and res.mapping["LeftHip"] == "r_hip"


def test_a_rig_whose_shoulder_is_the_upper_arm(tmp_path: Path) -> None:
    f = _write(tmp_path / "ua.bvh", UPPER_ARM_SHOULDER, UA_ENDS)
    m = read_bvh(f, units="m")
    assert resolve_aliases(m.names, "mixamo")["LeftShoulder"] == "l_sternoclavicular"
    res = retarget(m)
    assert res.profile == "structure"
    assert "LeftShoulder" in res.note  # the names disagreed with the structure
    want = {"LeftShoulder": "l_shoulder", "LeftForeArm": "l_elbow", "LeftHand": "l_radiocarpal",
            "Spine": "vl5", "Spine1": "vt10", "Spine2": "vt1", "Neck": "vc4",
            "Head": "skullbase", "LeftToeBase": "l_metatarsophalangeal"}  # fmt: skip
    assert {k: res.mapping.get(k) for k in want} == want
    assert "HeadTop_End" not in res.mapping and "l_sternoclavicular" not in res.mapping.values()
    errs = _limb_errors(f)
    assert max(errs.values()) < 2.0, errs
    # forcing the names reproduces the old mistake: the upper arm taken for a clavicle
    assert retarget(m, profile="mixamo").mapping["LeftShoulder"] == "l_sternoclavicular"


def test_structure_errors(tmp_path: Path) -> None:
    blind = {n: f"j{i:02d}" for i, (n, _, _) in enumerate(NINETEEN)}
    no_feet = {k: v for k, v in ENDS.items() if "Ankle" not in k}
    f = _write(tmp_path / "blind.bvh", NINETEEN, no_feet, rename=blind)
    with pytest.raises(RetargetError, match="cannot tell the left leg from the right"):
        retarget(read_bvh(f, units="m"))
    one_arm = [j for j in NINETEEN if not j[0].startswith("Right") or "Hip" in j[0]
               or "Knee" in j[0] or "Ankle" in j[0]]  # fmt: skip
    g = _write(tmp_path / "one_arm.bvh", one_arm, ENDS)
    with pytest.raises(RetargetError, match="no arms: no joint of the spine"):
        retarget(read_bvh(g, units="m"), profile="structure")


def test_bone_maps_round_trip_and_are_checked(tmp_path: Path) -> None:
    path = tmp_path / "map.toml"
    save_bone_map(path, WANT19, "nineteen.bvh", "structure")
    assert load_bone_map(path) == WANT19
    assert "# from nineteen.bvh (structure)" in path.read_text()
    assert validate_bone_map({"a": "l_wrist"}) == {"a": "l_radiocarpal"}  # H-Anim 1.1
    bad = {
        'version = 1\n[joints]\nHips = "pelvis"\n': "Hips = 'pelvis': not a canonical joint",
        'version = 1\n[joints]\nA = "vl5"\nB = "vl5"\n': "A and B are both mapped to vl5",
        "version = 1\n": "a [joints] table",
        'version = 2\n[joints]\nA = "vl5"\n': "version must be 1",
        "[joints\n": "not valid TOML",
        "version = 1\n[joints]\n": "maps no joint",
    }
    for text, msg in bad.items():
        path.write_text(text)
        with pytest.raises(BoneMapError, match=msg.replace("[", r"\[").replace("(", r"\(")):
            load_bone_map(path)
    with pytest.raises(BoneMapError, match="No such file"):
        load_bone_map(tmp_path / "none.toml")


def test_retarget_with_a_bone_map(tmp_path: Path) -> None:
    f = _write(tmp_path / "nineteen.bvh", NINETEEN, ENDS)
    m = read_bvh(f, units="m")
    auto = retarget(m)
    given = retarget(m, bone_map=WANT19)
    assert given.profile == "bone-map" and given.mapping == WANT19
    np.testing.assert_array_equal(given.rotations, auto.rotations)
    # a map of other choices is obeyed: without the collars, the clavicles are split
    no_collar = {k: v for k, v in WANT19.items() if "Collar" not in k}
    assert "LeftCollar" not in retarget(m, bone_map=no_collar).mapping
    with pytest.raises(RetargetError, match="names joints the skeleton does not have: Pelvis"):
        retarget(m, bone_map={"Pelvis": "humanoid_root"})
    with pytest.raises(RetargetError, match="the bone-map maps no l_hip"):
        retarget(m, bone_map={"Hips": "humanoid_root", "Chest": "vl5"})
    swapped = {**WANT19, "LeftCollar": "r_sternoclavicular", "RightCollar": "l_sternoclavicular"}
    with pytest.raises(RetargetError, match=r"LeftShoulder \(l_shoulder\) is not below"):
        retarget(m, bone_map=swapped)  # the hierarchy is checked


def test_convert_saves_and_takes_a_bone_map(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = _write(tmp_path / "nineteen.bvh", NINETEEN, ENDS)
    saved = tmp_path / "saved.toml"
    assert main(["convert", str(f), "-o", str(tmp_path / "a.bvh"), "--units", "m",
                 "--save-bone-map", str(saved)]) == 0  # fmt: skip
    assert "mapped by the structure, 19 joints" in capsys.readouterr().out
    assert load_bone_map(saved) == WANT19
    # edit it: no collars (the clavicles then share the chest-to-shoulder turn); obeyed
    edited = tmp_path / "edited.toml"
    edited.write_text("".join(line + "\n" for line in saved.read_text().splitlines()
                              if "Collar" not in line))  # fmt: skip
    assert main(["convert", str(f), "-o", str(tmp_path / "b.bvh"), "--units", "m",
                 "--bone-map", str(edited)]) == 0  # fmt: skip
    assert "mapped by the bone-map" in capsys.readouterr().out
    a, b = read_bvh(tmp_path / "a.bvh"), read_bvh(tmp_path / "b.bvh")
    assert float(R.quat_angle(a.rotations, b.rotations).max()) > 0.1
    assert main(["convert", str(f), "-o", str(tmp_path / "c.bvh"), "--bone-map", str(edited),
                 "--profile", "unity"]) == 1  # fmt: skip
    assert "give --bone-map or --profile, not both" in capsys.readouterr().err
    assert main(["convert", str(f), "-o", str(tmp_path / "c.bvh"), "--bone-map",
                 str(tmp_path / "none.toml")]) == 1  # fmt: skip
    assert "--bone-map: " in capsys.readouterr().err


def test_db_build_takes_a_bone_map(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from posecast.formats.database import load_database

    folder = tmp_path / "capture"
    folder.mkdir()
    f = _write(folder / "nineteen.bvh", NINETEEN, ENDS, frames=90)
    manifest = tmp_path / "m.toml"
    manifest.write_text('version = 1\nname = "t"\ndefault_kind = "gesture"\n[[rules]]\n'
                        'glob = "*.bvh"\nkind = "gesture"\nlexeme = "wave"\n'
                        'emotion = "normal"\n')  # fmt: skip
    no_collar = {k: v for k, v in WANT19.items() if "Collar" not in k}
    bm = tmp_path / "map.toml"
    save_bone_map(bm, no_collar)
    out = tmp_path / "db.db"
    assert (
        main(
            [
                "db",
                "build",
                str(folder),
                "--manifest",
                str(manifest),
                "--bone-map",
                str(bm),
                "-o",
                str(out),
                "--workers",
                "1",
                "--no-progress",
                "--no-clean",
            ]
        )
        == 0
    )  # fmt: skip  (the mapping alone, not the cleaning)
    db = load_database(out)
    want = retarget(read_bvh(f), bone_map=no_collar).rotations
    got = np.asarray(db.rotations[: want.shape[0]])
    # the placement turns the root only; every other joint is as retargeted with the map
    assert float(R.quat_angle(got[:, 1:], want[:, 1:]).max()) < 1e-4
    plain = retarget(read_bvh(f)).rotations
    assert float(R.quat_angle(got[:, 1:], plain[:, 1:]).max()) > 0.1
    bad = tmp_path / "bad.toml"
    bad.write_text("[joints\n")
    assert main(["db", "build", str(folder), "--bone-map", str(bad), "-o", str(out)]) == 1
    assert "not valid TOML" in capsys.readouterr().err


def test_the_structure_agrees_with_every_shipped_family(mocap_dir: Path) -> None:
    """On every BVH file of ../shared/mocap (four skeletons, standing, walking, lying,
    cartwheels) the structure alone gives the mapping the name profiles give, so the
    automatic choice keeps the profiles there."""
    from posecast.engine.core.skeleton import detect_profile

    files = sorted(mocap_dir.rglob("*.bvh"))
    assert len(files) > 200
    for f in files:
        full = read_bvh(f)
        m = BVHMotion(**{**full.__dict__, "positions": full.positions[:2],
                         "rotations": full.rotations[:2]})  # fmt: skip
        res = retarget(m)
        assert res.profile == detect_profile(m.names) and res.note == "", f.name
        struct = retarget(m, profile="structure")
        assert struct.mapping == resolve_aliases(m.names, res.profile), f.name

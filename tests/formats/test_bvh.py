"""formats/bvh.py: parser features, precise errors, every real file, fuzzing, writer."""

from __future__ import annotations

import io
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from posecast.engine.core import rotations as R
from posecast.engine.core.skeleton import CANONICAL
from posecast.formats.bvh import (
    CMU_UNIT,
    BVHError,
    BVHMotion,
    BVHWarning,
    estimate_scale,
    parse_bvh,
    read_bvh,
    write_bvh,
)

MOCAP = Path(__file__).resolve().parents[2].parent / "shared" / "mocap"
REAL_FILES = sorted(MOCAP.rglob("*.bvh")) if MOCAP.is_dir() else []
SETS = ("accad-female1", "bandai-namco", "cmu", "reactidle")

SIMPLE = """HIERARCHY
ROOT Hips
{
  OFFSET 0 90 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Chest
  {
    OFFSET 0 20 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 30 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
1 90 2 10 20 30 0 0 0
1.5 91 2 -10 190 370 45 0 0
"""


def parse(text: str, **kw: Any) -> BVHMotion:
    return parse_bvh(text, "t.bvh", **kw)


def _same_rotation(a: Any, b: Any, tol: float = 1e-9) -> bool:
    return bool(np.all(np.abs(np.sum(np.asarray(a) * np.asarray(b), axis=-1)) > 1 - tol))


# --------------------------------------------------------------------------- features


def test_simple_file_in_metres_and_quaternions() -> None:
    m = parse(SIMPLE, units="cm")
    assert m.names == ["Hips", "Chest"] and m.parents.tolist() == [-1, 0]
    assert m.channels[0][:3] == ["Xposition", "Yposition", "Zposition"]
    assert m.fps == 30.0 and m.num_frames == 2 and m.scale == 0.01 and m.source == "t.bvh"
    np.testing.assert_allclose(m.offsets, [[0, 0.9, 0], [0, 0.2, 0]])
    np.testing.assert_allclose(m.end_offsets, [[0, 0, 0], [0, 0.3, 0]])
    assert m.has_end.tolist() == [False, True]
    np.testing.assert_allclose(m.root_positions, [[0.01, 0.9, 0.02], [0.015, 0.91, 0.02]])
    np.testing.assert_allclose(m.positions[:, 1], [[0, 0.2, 0], [0, 0.2, 0]])
    want = R.quat_from_euler(np.deg2rad([[10.0, 20, 30], [-10, 190, 370]]), "ZXY")
    np.testing.assert_allclose(m.rotations[:, 0], want, atol=1e-12)
    np.testing.assert_allclose(m.rotations[:, 1, 0], [1.0, np.cos(np.deg2rad(22.5))])


def test_angles_past_180_degrees_are_the_same_rotations() -> None:
    m = parse(SIMPLE)
    wrapped = R.quat_from_euler(np.deg2rad([-10.0, -170, 10]), "ZXY")
    # (-10, 190, 370) is (-10, -170, 10) up to whole turns: the same rotation
    assert _same_rotation(m.rotations[1, 0], wrapped)


def test_rotation_order_comes_from_the_channel_list_even_after_positions() -> None:
    text = SIMPLE.replace(
        "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation",
        "CHANNELS 6 Yrotation Xposition Zrotation Yposition Xrotation Zposition",
    )
    m = parse(text, units="m")
    # row 0: Yrot=1 Xpos=90 Zrot=2 Ypos=10 Xrot=20 Zpos=30
    np.testing.assert_allclose(m.root_positions[0], [90, 10, 30])
    want = R.quat_from_euler(np.deg2rad([1.0, 2.0, 20.0]), "YZX")
    np.testing.assert_allclose(m.rotations[0, 0], want, atol=1e-12)


def test_crlf_tabs_and_braces_on_the_joint_line_parse_the_same() -> None:
    base = parse(SIMPLE)
    variants = [
        SIMPLE.replace("\n", "\r\n"),
        SIMPLE.replace("  ", "\t"),
        SIMPLE.replace("ROOT Hips\n{", "ROOT Hips {").replace("JOINT Chest\n  {", "JOINT Chest {"),
        SIMPLE.replace("End Site\n    {", "End Site {"),
        "\ufeff" + SIMPLE.replace("Frames: 2", "Frames:2").replace("Time: 0.", "Time:0."),
        SIMPLE.replace("1.5 91", "\n\n1.5   91") + "\n\n",
    ]
    for text in variants:
        m = parse(text)
        assert m.names == base.names
        np.testing.assert_array_equal(m.positions, base.positions)
        np.testing.assert_array_equal(m.rotations, base.rotations)
        np.testing.assert_array_equal(m.end_offsets, base.end_offsets)


def test_six_channel_joints_take_translations_from_their_channels() -> None:
    text = SIMPLE.replace(
        "CHANNELS 3 Zrotation Xrotation Yrotation",
        "CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation",
    ).replace("10 20 30 0 0 0\n", "10 20 30 0 21 1 0 0 0\n")
    text = text.replace("370 45 0 0\n", "370 0 19 -1 45 0 0\n")
    m = parse(text, units="cm")
    np.testing.assert_allclose(m.positions[:, 1], [[0, 0.21, 0.01], [0, 0.19, -0.01]])
    np.testing.assert_allclose(m.offsets[1], [0, 0.2, 0])


def test_partial_and_empty_channel_lists() -> None:
    text = SIMPLE.replace("CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 1 Xrotation")
    text = text.replace("10 20 30 0 0 0\n", "10 20 30 90\n").replace("370 45 0 0\n", "370 0\n")
    m = parse(text)
    np.testing.assert_allclose(m.rotations[0, 1], R.quat_from_euler([np.pi / 2, 0, 0], "XYZ"))
    text0 = SIMPLE.replace("CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 0")
    text0 = text0.replace(" 0 0 0\n", "\n").replace(" 45 0 0\n", "\n")
    m0 = parse(text0)
    np.testing.assert_array_equal(m0.rotations[:, 1], [[1, 0, 0, 0], [1, 0, 0, 0]])


@pytest.mark.parametrize(("frames", "rows"), [(5, 2), (1, 2)])
def test_frame_count_mismatch_warns_and_uses_the_rows_present(frames: int, rows: int) -> None:
    text = SIMPLE.replace("Frames: 2", f"Frames: {frames}")
    with pytest.warns(BVHWarning, match=rf"t\.bvh: the header says Frames: {frames} but 2 frame"):
        m = parse(text)
    assert m.num_frames == rows


def test_no_frames() -> None:
    text = SIMPLE.split("1 90 2")[0].replace("Frames: 2", "Frames: 0")
    m = parse(text)
    assert m.positions.shape == (0, 2, 3) and m.rotations.shape == (0, 2, 4)


@pytest.mark.parametrize(
    ("frame_time", "fps"), [("0.0333333", 30.0), ("0.041667", 24.0), (".0083333", 120.0),
                            ("0.04", 25.0), ("0.0123", 1 / 0.0123)],
)  # fmt: skip
def test_fps_snaps_rounded_frame_times(frame_time: str, fps: float) -> None:
    assert parse(SIMPLE.replace("0.0333333", frame_time)).fps == pytest.approx(fps, rel=1e-12)


def test_units() -> None:
    assert parse(SIMPLE, units="cm").offsets[1, 1] == pytest.approx(0.2)
    assert parse(SIMPLE, units=0.5).offsets[1, 1] == pytest.approx(10.0)
    assert parse(SIMPLE, units="inch").scale == 0.0254
    assert parse(SIMPLE, units="cmu").scale == CMU_UNIT
    with pytest.raises(ValueError, match="units must be 'auto'"):
        parse(SIMPLE, units="furlong")
    with pytest.raises(ValueError, match="must be positive and finite"):
        parse(SIMPLE, units=-1.0)


def test_auto_units_from_skeleton_size() -> None:
    # The canonical skeleton (1.77 m tall) in metres, centimetres, millimetres, inches
    # and CMU units is recognised as such.
    par, off, end = CANONICAL.parents, CANONICAL.offsets, CANONICAL.end_offsets
    for factor in (1.0, 0.01, 0.001, 0.0254, CMU_UNIT):
        assert estimate_scale(par, off / factor, end / factor) == factor
    # A 1.2 m child and a 2.2 m adult in centimetres stay centimetres.
    for height in (1.2 / 1.77, 2.2 / 1.77):
        assert estimate_scale(par, off * height * 100, end * height * 100) == 0.01
    assert estimate_scale(np.array([-1]), np.zeros((1, 3)), np.zeros((1, 3))) == 1.0


# --------------------------------------------------------------------------- errors


def _lines(text: str) -> list[str]:
    return text.split("\n")


MALFORMED: list[tuple[str, str, str]] = [
    ("empty", "", r"^t\.bvh:1: expected 'HIERARCHY' at the start of the file, got end of file$"),
    (
        "garbage",
        "\x89PNG\r\n\x1a\nIHDR",
        r"^t\.bvh:1: expected 'HIERARCHY' at the start of the file, got '\\x89PNG'$",
    ),
    (
        "missing brace",
        SIMPLE.replace("JOINT Chest\n  {", "JOINT Chest"),
        r"^t\.bvh:7: expected '\{' after JOINT name, got 'OFFSET'$",
    ),
    (
        "joint name with a space",
        SIMPLE.replace("JOINT Chest", "JOINT Upper Chest"),
        r"^t\.bvh:6: expected '\{' after JOINT name, got 'Chest'$",
    ),
    (
        "truncated hierarchy",
        SIMPLE[: SIMPLE.index("    End Site")],
        r"^t\.bvh:10: unexpected end of file in joint 'Chest': expected '\}'$",
    ),
    (
        "missing MOTION",
        SIMPLE[: SIMPLE.index("MOTION")],
        r"^t\.bvh:16: expected 'MOTION' after the hierarchy, got end of file$",
    ),
    (
        "second ROOT",
        SIMPLE.replace("MOTION", "ROOT Other\n{\n}\nMOTION"),
        r"^t\.bvh:16: expected 'MOTION', got a second ROOT \(one skeleton per file\)$",
    ),
    (
        "non-numeric value",
        SIMPLE.replace("1.5 91 2", "1.5 9l 2"),
        r"^t\.bvh:20: expected a finite number in the frame row, got '9l'$",
    ),
    (
        "nan value",
        SIMPLE.replace("1 90 2", "1 nan 2"),
        r"^t\.bvh:19: expected a finite number in the frame row, got 'nan'$",
    ),
    (
        "short row",
        SIMPLE.replace("45 0 0\n", "45 0\n"),
        r"^t\.bvh:20: expected 9 values per frame row \(the CHANNELS total\), got 8$",
    ),
    (
        "long row",
        SIMPLE.replace("1 90 2 10", "1 90 2 7 10"),
        r"^t\.bvh:19: expected 9 values per frame row \(the CHANNELS total\), got 10$",
    ),
    (
        "unknown channel",
        SIMPLE.replace("Xrotation Yrotation\n  JOINT", "Wrotation Yrotation\n  JOINT"),
        r"^t\.bvh:5: expected a channel name \(Xposition \.\.\. Zrotation\) in joint 'Hips', "
        r"got 'Wrotation'$",
    ),
    (
        "too few channel names",
        SIMPLE.replace("CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 3 Zrotation"),
        r"^t\.bvh:10: expected a channel name \(Xposition \.\.\. Zrotation\) in joint 'Chest', "
        r"got 'End'$",
    ),
    (
        "duplicate channel",
        SIMPLE.replace("CHANNELS 3 Zrotation Xrotation Yrotation", "CHANNELS 3 Zrotation X Z"),
        r"^t\.bvh:9: expected a channel name .* got 'X'$",
    ),
    (
        "repeated channel",
        SIMPLE.replace("Zrotation Xrotation Yrotation\n    End", "Zrotation Zrotation Y\n    End"),
        r"^t\.bvh:9: duplicate channel 'Zrotation' in joint 'Chest'$",
    ),
    (
        "too many channels",
        SIMPLE.replace("CHANNELS 3", "CHANNELS 7"),
        r"^t\.bvh:9: expected at most 6 CHANNELS in 'Chest', got 7$",
    ),
    (
        "channel count not an integer",
        SIMPLE.replace("CHANNELS 3", "CHANNELS three"),
        r"^t\.bvh:9: expected a non-negative integer for the CHANNELS count of 'Chest', "
        r"got 'three'$",
    ),
    (
        "duplicate joint name",
        SIMPLE.replace("JOINT Chest", "JOINT Hips"),
        r"^t\.bvh:6: duplicate joint name 'Hips'$",
    ),
    (
        "bad offset",
        SIMPLE.replace("OFFSET 0 20 0", "OFFSET 0 twenty 0"),
        r"^t\.bvh:8: expected a number for OFFSET y of 'Chest', got 'twenty'$",
    ),
    (
        "missing offset",
        SIMPLE.replace("    OFFSET 0 20 0\n", ""),
        r"^t\.bvh:13: joint 'Chest' \(line 6\) has no OFFSET$",
    ),
    (
        "second offset",
        SIMPLE.replace("OFFSET 0 20 0", "OFFSET 0 20 0 OFFSET 1 2 3"),
        r"^t\.bvh:8: second OFFSET in joint 'Chest'$",
    ),
    (
        "stray token",
        SIMPLE.replace("    End Site", "    Site End"),
        r"^t\.bvh:10: expected OFFSET, CHANNELS, JOINT, End Site or '\}' in joint 'Chest', "
        r"got 'Site'$",
    ),
    (
        "End Site without its brace",  # the joint's brace closes it; MOTION lands in Hips
        SIMPLE.replace("      OFFSET 0 30 0\n    }", "      OFFSET 0 30 0\n"),
        r"^t\.bvh:16: expected OFFSET, CHANNELS, JOINT, End Site or '\}' in joint 'Hips', "
        r"got 'MOTION'$",
    ),
    (
        "missing Frames",
        SIMPLE.replace("Frames: 2\n", ""),
        r"^t\.bvh:17: expected 'Frames:' after MOTION, got 'Frame'$",
    ),
    (
        "Frames not an integer",
        SIMPLE.replace("Frames: 2", "Frames: 2.5"),
        r"^t\.bvh:17: expected a non-negative integer for Frames, got '2\.5'$",
    ),
    (
        "zero Frame Time",
        SIMPLE.replace("0.0333333", "0"),
        r"^t\.bvh:18: expected a positive Frame Time, got 0$",
    ),
    (
        "data on the Frame Time line",
        SIMPLE.replace("0.0333333\n", "0.0333333 1 90\n"),
        r"^t\.bvh:18: expected the end of the Frame Time line, got '1'$",
    ),
    (
        "NUL byte",
        SIMPLE.replace("Chest", "Ch\x00est", 1),
        r"^t\.bvh:6: expected text, got a NUL byte \(binary file\?\)$",
    ),
]


@pytest.mark.parametrize(
    ("text", "match"), [m[1:] for m in MALFORMED], ids=[m[0] for m in MALFORMED]
)
def test_malformed_files_raise_bvherror_naming_file_line_and_expectation(
    text: str, match: str
) -> None:
    with pytest.raises(BVHError, match=match):
        parse(text)


def test_read_bvh_names_the_file_and_survives_binary(tmp_path: Path) -> None:
    p = tmp_path / "walk.bvh"
    p.write_bytes(SIMPLE.replace("JOINT Chest\n  {", "JOINT Chest").encode())
    with pytest.raises(
        BVHError, match=r"^walk\.bvh:7: expected '\{' after JOINT name, got 'OFFSET'"
    ):
        read_bvh(p)
    p.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(BVHError, match=r"^walk\.bvh:1: expected text, got a NUL byte"):
        read_bvh(p)
    p.write_bytes(b"\xff\xfeH\xe9llo")  # not UTF-8: decoded as Latin-1, then rejected
    with pytest.raises(BVHError, match=r"^walk\.bvh:1: expected 'HIERARCHY'"):
        read_bvh(p)
    assert isinstance(BVHError("x"), ValueError)


# --------------------------------------------------------------------------- fuzzing


def _parse_only_documented(data: str | bytes) -> None:
    """Parse; anything but BVHError (and BVHWarning) escaping is a bug."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.simplefilter("ignore", BVHWarning)
        try:
            if isinstance(data, bytes):
                from posecast.formats.bvh import _decode

                text = _decode(data)
            else:
                text = data
            m = parse_bvh(text, "fuzz.bvh")
        except BVHError as e:
            assert str(e).startswith("fuzz.bvh:")
            return
    assert m.rotations.shape == (m.num_frames, m.num_joints, 4)
    assert np.all(np.isfinite(m.rotations))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=400))
def test_fuzz_random_bytes(data: bytes) -> None:
    _parse_only_documented(data)
    _parse_only_documented(b"HIERARCHY\nROOT a\n{\n" + data)


_TOKENS = st.sampled_from(
    ["{", "}", "JOINT", "End", "Site", "OFFSET", "CHANNELS", "3", "6", "-1", "1e999", "nan",
     "Xrotation", "Zposition", "MOTION", "Frames:", "Frame", "Time:", "ROOT", "\n", "\r\n",
     "\t", " ", "0.5", "x", "\x00", "Hips"]
)  # fmt: skip


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    cut=st.integers(0, len(SIMPLE)),
    length=st.integers(0, 40),
    insert=st.lists(_TOKENS, max_size=6),
)
def test_fuzz_mutated_valid_file(cut: int, length: int, insert: list[str]) -> None:
    text = SIMPLE[:cut] + " ".join(insert) + SIMPLE[cut + length :]
    _parse_only_documented(text)


@pytest.fixture(scope="module")
def real_header(mocap_dir: Path) -> str:
    """The Bandai file's hierarchy plus three frame rows (6 channels on every joint)."""
    f = next((mocap_dir / "bandai-namco").rglob("*.bvh"))
    text = f.read_text()
    head, rows = text.split("Frame Time:", 1)
    return head + "Frame Time:" + "\n".join(rows.split("\n")[:4]) + "\n"


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
          HealthCheck.function_scoped_fixture])  # fmt: skip
@given(data=st.data())
def test_fuzz_mutated_real_file(real_header: str, data: st.DataObject) -> None:
    n = len(real_header)
    cut = data.draw(st.integers(0, n))
    length = data.draw(st.integers(0, 60))
    insert = data.draw(st.lists(_TOKENS, max_size=4))
    _parse_only_documented(real_header[:cut] + " ".join(insert) + real_header[cut + length :])


# --------------------------------------------------------------------------- real files


def test_all_four_sets_are_present(mocap_dir: Path) -> None:
    files = sorted(mocap_dir.rglob("*.bvh"))
    assert len(files) >= 270
    for s in SETS:
        assert any(s in f.parts for f in files), s


_EXPECT = {  # set -> (unit factor, fps, joints)
    "accad-female1": (0.01, 30.0, 22),
    "bandai-namco": (0.01, 30.0, 22),
    "cmu": (CMU_UNIT, 120.0, 31),
    "reactidle": (1.0, 24.0, 19),
}


@pytest.mark.parametrize("path", REAL_FILES, ids=[str(p.relative_to(MOCAP)) for p in REAL_FILES])
def test_every_real_file_parses(mocap_dir: Path, path: Path) -> None:
    m = read_bvh(path)  # a BVHWarning would fail the test: all real counts are right
    family = path.relative_to(mocap_dir).parts[0]
    scale, fps, joints = _EXPECT[family]
    assert (m.scale, m.fps, m.num_joints) == (scale, fps, joints)
    assert m.num_frames > 10
    assert m.positions.shape == (m.num_frames, joints, 3)
    assert np.all(np.isfinite(m.rotations)) and np.all(np.isfinite(m.positions))
    np.testing.assert_allclose(np.linalg.norm(m.rotations, axis=-1), 1.0, atol=1e-12)
    # a person in metres: the longest bone below the root's children is a thigh or shin
    deep = m.parents > 0
    assert 0.25 < np.linalg.norm(m.offsets[deep], axis=-1).max() < 0.6


def test_largest_file_parses_well_under_a_second(mocap_dir: Path) -> None:
    big = max(mocap_dir.rglob("*.bvh"), key=lambda p: p.stat().st_size)
    read_bvh(big)  # warm caches
    t = time.perf_counter()
    m = read_bvh(big)
    elapsed = time.perf_counter() - t
    assert m.num_frames > 3000 and sum(len(c) for c in m.channels) > 100
    assert elapsed < 1.0, f"{big.name}: {elapsed:.3f} s"  # ~0.1 s on an idle machine


def test_cmu_height_is_plausible(mocap_dir: Path) -> None:
    m = read_bvh(mocap_dir / "cmu" / "01_01.bvh")
    leg = sum(np.linalg.norm(m.offsets[m.index(n)]) for n in ("LeftLeg", "LeftFoot"))
    assert 0.75 < leg < 0.95  # hip to ankle, metres


# --------------------------------------------------------------------------- writer


def _random_motion(rng: np.random.Generator, frames: int) -> tuple[np.ndarray, np.ndarray]:
    q = R.quat_from_expmap(rng.normal(0.0, 1.2, (frames, CANONICAL.num_joints, 3)))
    root = rng.normal(0.0, 0.5, (frames, 3))
    return root, q


@pytest.mark.parametrize("order", R.EULER_ORDERS)
def test_write_read_round_trip(order: str) -> None:
    rng = np.random.default_rng(7)
    root, q = _random_motion(rng, 12)
    buf = io.StringIO()
    write_bvh(buf, list(CANONICAL.names), CANONICAL.parents, CANONICAL.offsets,
              CANONICAL.end_offsets, 30.0, root, q, order=order)  # fmt: skip
    m = parse_bvh(buf.getvalue(), "rt.bvh", units="m")
    assert m.names == list(CANONICAL.names)
    np.testing.assert_array_equal(m.parents, CANONICAL.parents)
    assert m.fps == 30.0
    assert m.channels[0] == [
        "Xposition",
        "Yposition",
        "Zposition",
        *(a + "rotation" for a in order),
    ]
    assert all(c == [a + "rotation" for a in order] for c in m.channels[1:])
    np.testing.assert_allclose(m.offsets[1:], CANONICAL.offsets[1:], atol=1e-6)
    leaves = [j for j in range(25) if not CANONICAL.children(j)]
    np.testing.assert_allclose(m.end_offsets[leaves], CANONICAL.end_offsets[leaves], atol=1e-6)
    np.testing.assert_allclose(m.root_positions, root, atol=1e-6)
    assert np.max(R.quat_angle(m.rotations, q)) < 1e-5


def test_writer_orders_joints_depth_first_and_unwraps_angles(tmp_path: Path) -> None:
    # joints given as [root, b, a, child-of-a]: written depth first, read back by name
    names = ["root", "b", "a", "a2"]
    parents = np.array([-1, 0, 0, 2])
    offsets = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0.2, 0]])
    angles = np.linspace(0, 3 * np.pi, 40)  # a steady spin through +-180 degrees
    q = np.tile(R.quat_identity((1, 4)), (40, 1, 1))
    q[:, 2] = R.quat_from_axis_angle(np.array([0.0, 1.0, 0.0]), angles)
    path = tmp_path / "spin.bvh"
    write_bvh(path, names, parents, offsets, np.zeros((4, 3)), 24, np.zeros((40, 3)), q)
    m = read_bvh(path, units="m")
    assert m.names == ["root", "b", "a", "a2"]
    order = [m.names.index(n) for n in names]
    assert np.max(R.quat_angle(m.rotations[:, order], q)) < 1e-5
    text = path.read_text().split("Frame Time:")[1].split("\n")[1:41]
    rows = np.array([[float(v) for v in r.split()] for r in text])
    assert np.max(np.abs(np.diff(rows, axis=0))) < 20.0  # no 360-degree jumps


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"order": "XXZ"}, r"order must be one of"),
        ({"names": ["a"] * 25}, r"joint names must be unique"),
        ({"names": ["a b", *CANONICAL.names[1:]]}, r"must be one token"),
        ({"rotations": np.zeros((3, 24, 4))}, r"rotations must have shape \(F, 25, 4\)"),
        ({"root_pos": np.zeros((2, 3))}, r"root_pos must have shape \(3, 3\)"),
        ({"fps": 0.0}, r"fps must be positive"),
        ({"parents": np.arange(25) - 1}, None),
        ({"parents": np.array([-1, 5, *range(1, 24)])}, r"parents\[1\] = 5 must lie in \[0, 1\)"),
    ],
)
def test_writer_argument_errors(kwargs: dict[str, Any], match: str | None) -> None:
    args: dict[str, Any] = {
        "path_or_file": io.StringIO(),
        "names": list(CANONICAL.names),
        "parents": CANONICAL.parents,
        "offsets": CANONICAL.offsets,
        "end_offsets": CANONICAL.end_offsets,
        "fps": 30.0,
        "root_pos": np.zeros((3, 3)),
        "rotations": R.quat_identity((3, 25)),
    }
    args.update(kwargs)
    if match is None:  # a chain is a valid tree
        write_bvh(**args)
        return
    with pytest.raises(ValueError, match=match):
        write_bvh(**args)

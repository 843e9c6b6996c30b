"""The wire protocol: golden vectors both ways, round trips, fuzz, sizes, real motion."""

from __future__ import annotations

import importlib.util
import json
import math
import struct
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from posecast_protocol import (
    BinaryKind,
    Bml,
    Box,
    CharacterTable,
    Emotion,
    Encoding,
    ErrorCode,
    PcaBasis,
    Ping,
    PoseFrame,
    ProtocolError,
    Region,
    Schema,
    Subscribe,
    Unsubscribe,
    binary_kind,
    decode_frame,
    encode_client_message,
    encode_frame,
    encode_pose_frame,
    encode_server_message,
    frame_nbytes,
    parse_client_message,
    parse_server_message,
    read_frame_header,
)
from posecast_protocol import quaternions as quat
from posecast_protocol.frames import frame_layout

VECTORS = Path(__file__).resolve().parents[2] / "protocol" / "vectors"
MANIFEST = json.loads((VECTORS / "MANIFEST.json").read_text())
BASIS = PcaBasis.from_message(json.loads((VECTORS / "server_pca_basis.json").read_text()))
#: Bound on the rotation angle between a q16-coded quaternion and its input (SPEC.md).
Q16_MAX_ANGLE = 1.5e-4


def _ids(e: dict[str, Any]) -> str:
    return str(e["name"])


def angle(a: Any, b: Any) -> np.ndarray:
    """Rotation angle (radians) between x, y, z, w quaternions, ``(...)``."""
    d = quat.mul(np.asarray(a, float) * [-1, -1, -1, 1], np.asarray(b, float))
    return 2 * np.arctan2(np.linalg.norm(d[..., :3], axis=-1), np.abs(d[..., 3]))


def unit_quats(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    q = rng.normal(size=(*shape, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


# ---------------------------------------------------------------------------------------
# Golden vectors


def test_manifest_lists_every_file() -> None:
    listed = {e["file"] for e in MANIFEST} | {e["decoded"] for e in MANIFEST}
    on_disk = {p.name for p in VECTORS.iterdir() if p.suffix in (".json", ".bin")}
    assert on_disk - {"MANIFEST.json"} == listed
    kinds = {e["kind"] for e in MANIFEST}
    assert kinds == {"pose_frame", "control_json", "control_msgpack"}
    assert {e["decoded"]["encoding"] for e in _frames()} == {"q16", "f32", "pca"}


def _frames() -> list[dict[str, Any]]:
    return [
        {**e, "decoded": json.loads((VECTORS / e["decoded"]).read_text())}
        for e in MANIFEST
        if e["kind"] == "pose_frame"
    ]


@pytest.mark.parametrize("entry", MANIFEST, ids=_ids)
def test_vector_decodes_to_its_content(entry: dict[str, Any]) -> None:
    raw = (VECTORS / entry["file"]).read_bytes()
    want = json.loads((VECTORS / entry["decoded"]).read_text())
    if entry["kind"] == "pose_frame":
        assert binary_kind(raw) is BinaryKind.POSE_FRAME
        assert decode_frame(raw, pca=BASIS).to_dict() == want
    elif entry["direction"] == "client_to_server":
        data = raw if entry["kind"] == "control_msgpack" else raw.decode()
        assert parse_client_message(data).to_dict() == want
    else:
        data = raw if entry["kind"] == "control_msgpack" else raw.decode()
        assert parse_server_message(data) == want


@pytest.mark.parametrize("entry", MANIFEST, ids=_ids)
def test_vector_encodes_byte_for_byte(entry: dict[str, Any]) -> None:
    raw = (VECTORS / entry["file"]).read_bytes()
    decoded = json.loads((VECTORS / entry["decoded"]).read_text())
    fmt = "msgpack" if entry["kind"] == "control_msgpack" else "json"
    if entry["kind"] == "pose_frame":
        out: str | bytes = encode_pose_frame(PoseFrame.from_dict(decoded))
    elif entry["direction"] == "client_to_server":
        msg = parse_client_message(json.dumps(decoded))
        out = encode_client_message(msg, "msgpack" if fmt == "msgpack" else "json")
    else:
        out = encode_server_message(decoded, "msgpack" if fmt == "msgpack" else "json")
    assert (out.encode() if isinstance(out, str) else out) == raw


def test_vectors_are_reproduced_by_their_script(tmp_path: Path) -> None:
    spec = importlib.util.spec_from_file_location("make_vectors", VECTORS / "make_vectors.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.main([str(tmp_path)]) == 0
    made = sorted(p.name for p in tmp_path.iterdir())
    assert made == sorted(p.name for p in VECTORS.iterdir() if p.suffix in (".json", ".bin"))
    for name in made:
        if name.startswith("frame_pca."):
            continue  # compared below: the one vector made by float32 arithmetic
        assert (tmp_path / name).read_bytes() == (VECTORS / name).read_bytes(), name
    _assert_same_pca_frame(tmp_path, VECTORS)


def _assert_same_pca_frame(made: Path, committed: Path) -> None:
    """The PCA frame is projected from poses in float32 (BLAS products, numpy's SIMD
    arctan2), whose last bit differs between machines (an AVX2 host's scales differ in the
    last bit from an AVX-512 host's), so its regenerated bytes may differ only there: every
    byte outside the scales and coefficients is the same, a scale is within 4 float32 ulps,
    a quantized coefficient within one step; the decoded file agrees to float32 precision."""
    a, b = (made / "frame_pca.bin").read_bytes(), (committed / "frame_pca.bin").read_bytes()
    d = json.loads((committed / "frame_pca.decoded.json").read_text())
    n, k = len(d["char_indices"]), d["k"]
    lay = frame_layout(n, d["joints"], "pca", k, a[7])  # byte 7: the flags
    assert len(a) == len(b) == lay["total"][1]
    s0, s1 = lay["scales"][0], lay["scales"][0] + lay["scales"][1]
    c0, c1 = lay["coefficients"][0], lay["coefficients"][0] + lay["coefficients"][1]
    assert a[:s0] == b[:s0] and a[s1:c0] == b[s1:c0] and a[c1:] == b[c1:]
    np.testing.assert_array_max_ulp(
        np.frombuffer(a[s0:s1], "<f4"), np.frombuffer(b[s0:s1], "<f4"), 4
    )
    qa, qb = (np.frombuffer(x[c0:c1], "<i2").astype(int) for x in (a, b))
    assert np.abs(qa - qb).max() <= 1
    # decoded: float32 precision where the quantized coefficients agree, else one step
    step = float(np.frombuffer(b[s0:s1], "<f4").max()) / 32767.0
    tol = 1e-6 if np.array_equal(qa, qb) else 2.0 * step + 1e-6
    da = json.loads((made / "frame_pca.decoded.json").read_text())
    assert da.keys() == d.keys()
    for key, want in d.items():
        if isinstance(want, list) and key != "char_indices" and key != "valid":
            np.testing.assert_allclose(np.asarray(da[key], float), np.asarray(want, float),
                                       rtol=1e-5, atol=tol, err_msg=key)  # fmt: skip
        else:
            assert da[key] == want, key


def test_vector_frames_carry_what_the_spec_says() -> None:
    frames = {e["name"]: e["decoded"] for e in _frames()}
    q16 = frames["frame_q16"]
    assert q16["valid"] == [True, False, True]
    assert q16["root_positions"][1] == [0.0, 0.0, 0.0]
    assert q16["rotations_xyzw"][1] == [[0.0, 0.0, 0.0, 1.0]] * 25
    world = frames["frame_q16_world"]
    sch = Schema.from_message(json.loads((VECTORS / "server_schema.json").read_text()))
    fk = sch.forward_kinematics(world["root_positions"], world["rotations_xyzw"])
    # world positions were computed from the exact rotations; q16 keeps them within 1 mm
    assert np.abs(fk - np.asarray(world["world_positions"])).max() < 1e-3
    raw = (VECTORS / "frame_q16_index_u32.bin").read_bytes()
    assert raw[7] & 0x01 and frames["frame_q16_index_u32"]["char_indices"] == [70000, 3]


# ---------------------------------------------------------------------------------------
# Pose frames: round trips


@settings(max_examples=60, deadline=None)
@given(
    q=hnp.arrays(np.float64, (3, 7, 4), elements=st.floats(-1, 1, width=32)),
    seed=st.integers(0, 2**32 - 1),
)
def test_q16_error_is_within_the_stated_bound(q: np.ndarray, seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(n > 1e-3, q / np.where(n > 0, n, 1), unit_quats(rng, (3, 7)))
    data = encode_frame(5, 1.0, 2, [4, 1, 9], rng.normal(size=(3, 3)), q, "q16")
    f = decode_frame(data)
    assert angle(quat.xyzw_from_wxyz(q), f.rotations).max() <= Q16_MAX_ANGLE
    # smallest-three keeps the largest component positive; otherwise q and -q agree
    assert np.allclose(np.abs(np.sum(f.rotations * quat.xyzw_from_wxyz(q), -1)), 1, atol=1e-7)


def test_q16_edge_quaternions() -> None:
    # ties between components, +-1 components, 180 degree turns (w = 0), negative w
    h = math.sqrt(0.5)
    q = np.array(
        [
            [1, 0, 0, 0], [-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1],
            [0.5, 0.5, 0.5, 0.5], [0.5, -0.5, -0.5, 0.5], [h, 0, h, 0], [0, h, -h, 0],
            [-h, 0, 0, h],
        ]
    )  # fmt: skip
    f = decode_frame(encode_frame(0, 0.0, 0, [0], np.zeros((1, 3)), q[None], "q16"))
    assert angle(quat.xyzw_from_wxyz(q), f.rotations[0]).max() <= Q16_MAX_ANGLE
    assert np.array_equal(f.rotations[0, 0], [0, 0, 0, 1])  # identity is exact


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(0, 40),
    j=st.integers(1, 30),
    frame=st.integers(0, 2**64 - 1),
    table=st.integers(0, 2**32 - 1),
    sub=st.integers(0, 0xFFFF),
    ts=st.floats(-1e12, 1e12),
    big=st.booleans(),
    seed=st.integers(0, 2**32 - 1),
)
def test_f32_frames_round_trip_exactly(
    n: int, j: int, frame: int, table: int, sub: int, ts: float, big: bool, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, 2**32 if big else 2**16, size=n)
    q = unit_quats(rng, (n, j)).astype(np.float32)
    root = rng.normal(size=(n, 3)).astype(np.float32)
    valid = rng.random(n) < 0.8
    world = rng.normal(size=(n, j, 3)).astype(np.float32) if big else None
    data = encode_frame(frame, ts, table, idx, root, q, "f32", valid=valid,
                        world_positions=world, subscription=sub)  # fmt: skip
    assert len(data) == frame_nbytes(n, j, "f32", world_positions=big,
                                     index_u32=bool(n and idx.max() > 0xFFFF))  # fmt: skip
    f = decode_frame(data)
    assert (f.frame_number, f.timestamp, f.table_version, f.subscription) == (frame, ts, table, sub)
    assert f.encoding is Encoding.F32 and f.num_joints == j and f.num_characters == n
    assert np.array_equal(f.char_indices, idx) and np.array_equal(f.valid, valid)
    assert np.array_equal(f.rotations_wxyz()[valid], q[valid])
    assert np.array_equal(f.root_positions[valid], root[valid])
    assert np.all(f.rotations[~valid] == [0, 0, 0, 1]) and np.all(f.root_positions[~valid] == 0)
    if world is not None:
        assert f.world_positions is not None
        assert np.array_equal(f.world_positions[valid], world[valid])
    else:
        assert f.world_positions is None


@pytest.fixture(scope="module")
def full_basis() -> PcaBasis:
    """A basis with all 3 J components: pca is then lossless up to quantization."""
    rng = np.random.default_rng(7)
    return PcaBasis.fit(unit_quats(rng, (200, 25)), 75, basis_id=42)


@settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 30))
def test_pca_with_every_component_is_exact_up_to_quantization(
    full_basis: PcaBasis, seed: int, n: int
) -> None:
    rng = np.random.default_rng(seed)
    q = unit_quats(rng, (n, 25))
    f = decode_frame(encode_frame(1, 0.0, 0, np.arange(n), np.zeros((n, 3)), q, "pca",
                                  pca=full_basis), pca=full_basis)  # fmt: skip
    # 15-bit coefficients of ranges up to ~2 pi plus the 1e-4 rad heading step
    assert angle(quat.xyzw_from_wxyz(q), f.rotations).max() < 2e-3


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 20), k=st.integers(1, 12))
def test_pca_frames_decode_to_the_basis_reconstruction(seed: int, n: int, k: int) -> None:
    rng = np.random.default_rng(seed)
    q = unit_quats(rng, (n, 25))
    data = encode_frame(1, 0.0, 0, np.arange(n), np.zeros((n, 3)), q, "pca", pca=BASIS, k=k)
    assert len(data) == frame_nbytes(n, 25, "pca", k)
    f = decode_frame(data, pca=BASIS)
    assert f.pca_coefficients is not None and f.root_heading is not None
    assert f.pca_coefficients.shape == (n, k) and f.basis_id == BASIS.basis_id
    # the heading is the root's, to within its 16-bit step
    dh = f.root_heading - quat.yaw(quat.xyzw_from_wxyz(q[:, 0]))
    assert np.abs(np.angle(np.exp(1j * dh))).max() <= math.pi / 32768 + 1e-6
    # the coefficients are the projection, to within half a quantization step
    x = BASIS.mean + (f.pca_coefficients.astype(float) @ BASIS.components[:k])
    q2 = quat.xyzw_from_wxyz(q)
    from posecast_protocol.pca import heading_free_features

    proj = BASIS.project(heading_free_features(q2, f.root_heading.astype(float)), k)
    step = np.abs(proj).max(axis=0) / 32767
    assert np.all(np.abs(proj - f.pca_coefficients) <= 0.5 * step + 1e-5)
    from posecast_protocol.pca import poses_from_features

    want = poses_from_features(x, f.root_heading.astype(float))
    assert angle(want, f.rotations).max() < 1e-5


def test_pca_budget_and_errors() -> None:
    rng = np.random.default_rng(3)
    q = unit_quats(rng, (2, 25))
    with pytest.raises(ValueError, match="needs a PcaBasis"):
        encode_frame(0, 0.0, 0, [0, 1], np.zeros((2, 3)), q, "pca")
    with pytest.raises(ValueError, match=r"k must be in 1\.\.12"):
        encode_frame(0, 0.0, 0, [0, 1], np.zeros((2, 3)), q, "pca", pca=BASIS, k=13)
    data = encode_frame(0, 0.0, 0, [0, 1], np.zeros((2, 3)), q, "pca", pca=BASIS)
    with pytest.raises(ProtocolError, match="needs PCA basis 3") as e:
        decode_frame(data)
    assert e.value.code is ErrorCode.PCA_BASIS_MISSING
    other = PcaBasis(4, BASIS.mean, BASIS.components)
    with pytest.raises(ProtocolError, match="needs PCA basis 3, got basis 4"):
        decode_frame(data, pca=other)


def test_bytes_per_character_frame_meet_the_targets() -> None:
    # issue 7: <= 212 bytes per character-frame by default (q16), <= 60 with pca (k = 20)
    for n in (10, 100, 1000):
        assert frame_nbytes(n, 25, "q16") / n <= 212
    for n in (32, 100, 1000, 10000):
        assert frame_nbytes(n, 25, "pca", k=20) / n <= 60
    rng = np.random.default_rng(0)
    q = unit_quats(rng, (100, 25))
    basis = PcaBasis.fit(unit_quats(rng, (100, 25)), 20)
    assert len(encode_frame(0, 0.0, 0, np.arange(100), np.zeros((100, 3)), q)) / 100 <= 212
    pca = encode_frame(0, 0.0, 0, np.arange(100), np.zeros((100, 3)), q, "pca", pca=basis)
    assert len(pca) / 100 <= 60


def test_batched_equals_one_by_one() -> None:
    rng = np.random.default_rng(11)
    q = unit_quats(rng, (6, 25))
    root = rng.normal(size=(6, 3))
    for enc in ("q16", "f32"):
        whole = decode_frame(encode_frame(0, 0.0, 0, np.arange(6), root, q, enc))
        for i in range(6):
            one = decode_frame(encode_frame(0, 0.0, 0, [i], root[i : i + 1], q[i : i + 1], enc))
            assert np.array_equal(one.rotations[0], whole.rotations[i])
            assert np.array_equal(one.root_positions[0], whole.root_positions[i])


def test_empty_frames_of_every_encoding() -> None:
    for enc in ("q16", "f32", "pca"):
        data = encode_frame(3, 1.5, 2, [], np.zeros((0, 3)), np.zeros((0, 25, 4)), enc,
                            pca=BASIS, k=4)  # fmt: skip
        f = decode_frame(data, pca=BASIS)
        assert f.num_characters == 0 and f.rotations.shape == (0, 25, 4)
        assert len(data) == frame_nbytes(0, 25, enc, 4 if enc == "pca" else 0)


def test_encoder_rejects_bad_arrays_precisely() -> None:
    q = unit_quats(np.random.default_rng(0), (2, 25))
    z = np.zeros((2, 3))
    with pytest.raises(ValueError, match=r"rotations_wxyz must have shape \(2, J, 4\)"):
        encode_frame(0, 0.0, 0, [0, 1], z, q[:, :, :3])
    with pytest.raises(ValueError, match=r"root_positions must have shape \(2, 3\)"):
        encode_frame(0, 0.0, 0, [0, 1], z[:1], q)
    with pytest.raises(ValueError, match=r"char_indices must have shape \(N,\)"):
        encode_frame(0, 0.0, 0, [[0, 1]], z, q)
    bad = q.copy()
    bad[1, 3, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite values for valid characters"):
        encode_frame(0, 0.0, 0, [0, 1], z, bad)
    # a character marked invalid may hold anything
    f = decode_frame(encode_frame(0, 0.0, 0, [0, 1], z, bad, valid=[True, False]))
    assert f.valid.tolist() == [True, False]
    with pytest.raises(ValueError, match="frame_number must lie in"):
        encode_frame(-1, 0.0, 0, [0, 1], z, q)
    with pytest.raises(ValueError, match="char_indices must lie in"):
        encode_frame(0, 0.0, 0, [0, 2**32], z, q)
    with pytest.raises(ValueError, match="char_indices must be integers, got dtype float64"):
        encode_frame(0, 0.0, 0, [0.0, 1.5], z, q)
    with pytest.raises(ValueError, match="timestamp must be finite"):
        encode_frame(0, math.nan, 0, [0, 1], z, q)


# ---------------------------------------------------------------------------------------
# Pose frames: malformed input


def _q16_frame() -> bytes:
    return (VECTORS / "frame_q16.bin").read_bytes()


@pytest.mark.parametrize(
    ("mutate", "code", "match"),
    [
        (lambda b: b[:39], ErrorCode.MALFORMED_FRAME, "at least 40 bytes, got 39"),
        (lambda b: b"PX" + b[2:], ErrorCode.MALFORMED_FRAME, "not a pose frame"),
        (lambda b: b[:3] + b"\x02" + b[4:], ErrorCode.UNSUPPORTED_VERSION, "major version 2"),
        (lambda b: b[:6] + b"\x07" + b[7:], ErrorCode.MALFORMED_FRAME, "unknown encoding code 7"),
        (lambda b: b[:-1], ErrorCode.MALFORMED_FRAME, "needs 540 bytes, got 539"),
        (lambda b: b[:4] + b"\x26\x00" + b[6:], ErrorCode.MALFORMED_FRAME, "header size"),
        (lambda b: b[:34] + b"\x05\x00" + b[36:], ErrorCode.MALFORMED_FRAME, "k must be > 0"),
        (
            lambda b: b[:16] + struct.pack("<d", math.inf) + b[24:],
            ErrorCode.MALFORMED_FRAME,
            "timestamp",
        ),
    ],
)
def test_malformed_frames_get_precise_errors(mutate: Any, code: ErrorCode, match: str) -> None:
    with pytest.raises(ProtocolError, match=match) as e:
        decode_frame(mutate(_q16_frame()))
    assert e.value.code is code


def test_longer_frames_and_unknown_flags_are_accepted() -> None:
    """Forward compatibility: a later minor version may append sections and set flags."""
    raw = _q16_frame()
    want = decode_frame(raw).to_dict()
    assert decode_frame(raw + b"\x00" * 16).to_dict() == want
    assert decode_frame(raw[:7] + bytes([raw[7] | 0x80]) + raw[8:]).to_dict() == want
    # a longer header shifts every section by its extra length
    hdr = bytearray(raw[:40])
    hdr[4:6] = (44).to_bytes(2, "little")
    assert decode_frame(bytes(hdr) + b"\xff" * 4 + raw[40:]).to_dict() == want
    assert read_frame_header(raw).count == 3


@settings(max_examples=300, deadline=None)
@given(data=st.binary(max_size=600))
def test_fuzz_random_bytes_into_decode_frame(data: bytes) -> None:
    for blob in (data, b"PC\x01\x01" + data):
        try:
            decode_frame(blob, pca=BASIS)
        except ProtocolError:
            pass


@settings(max_examples=300, deadline=None)
@given(
    name=st.sampled_from([e["file"] for e in MANIFEST if e["kind"] == "pose_frame"]),
    pos=st.integers(0, 10_000),
    value=st.integers(0, 255),
    cut=st.integers(0, 10_000),
)
def test_fuzz_mutated_vector_frames(name: str, pos: int, value: int, cut: int) -> None:
    raw = bytearray((VECTORS / name).read_bytes())
    raw[pos % len(raw)] = value
    try:
        decode_frame(bytes(raw[: len(raw) - cut % 8]), pca=BASIS)
    except ProtocolError:
        pass


# ---------------------------------------------------------------------------------------
# Control messages


def _client_messages() -> st.SearchStrategy[Any]:
    ids = st.text(st.characters(codec="utf-8"), min_size=1, max_size=20)
    rid = st.none() | ids | st.integers(-(2**63), 2**63 - 1)
    num = st.floats(-1e6, 1e6)
    floor = st.floats(-1e3, 1e3)  # the floor's extent (posecast_protocol.limits)
    sel = st.one_of(
        st.just("all"),
        st.lists(ids, min_size=1, max_size=5).map(tuple),
        st.builds(Region, floor, floor, st.floats(0, 1e3)),
        st.builds(lambda a, b, c, d: Box(min(a, c), min(b, d), max(a, c), max(b, d)), floor,
                  floor, floor, floor),
    )  # fmt: skip
    sub = st.builds(
        lambda s, d, e, k, w, r: Subscribe(s, d, e, k if e is Encoding.PCA else None, w, r),
        sel, st.integers(1, 120), st.sampled_from(Encoding), st.none() | st.integers(1, 75),
        st.booleans(), rid,
    )  # fmt: skip
    unit = st.floats(-1, 1)
    return st.one_of(
        sub,
        st.builds(Unsubscribe, st.none() | st.integers(0, 0xFFFF), rid),
        st.builds(Ping, rid, st.none() | num),
        st.builds(Bml, xml=ids, character=st.none() | ids, request_id=rid),
        st.builds(Emotion, ids, evaluation=unit, activation=unit, request_id=rid),
        st.builds(Emotion, ids, emotions=st.dictionaries(ids, st.floats(0, 1), min_size=1,
                                                         max_size=4), request_id=rid),
    )  # fmt: skip


@settings(max_examples=200, deadline=None)
@given(msg=_client_messages(), fmt=st.sampled_from(["json", "msgpack"]))
def test_client_messages_round_trip(msg: Any, fmt: str) -> None:
    wire = encode_client_message(msg, "json" if fmt == "json" else "msgpack")
    assert isinstance(wire, str if fmt == "json" else bytes)
    assert parse_client_message(wire) == msg


def test_defaults_are_filled_in() -> None:
    m = parse_client_message('{"type":"subscribe"}')
    assert m == Subscribe("all", 1, Encoding.Q16, None, False, None)
    m = parse_client_message('{"type":"subscribe","encoding":"pca","x-future":1}')
    assert isinstance(m, Subscribe) and m.encoding is Encoding.PCA and m.k is None


@pytest.mark.parametrize(
    ("text", "code", "match"),
    [
        ("{", ErrorCode.MALFORMED_JSON, "invalid JSON"),
        ('{"type":"ping","client_time":NaN}', ErrorCode.MALFORMED_JSON, "NaN is not allowed"),
        ("[" * 100_000 + "]" * 100_000, ErrorCode.MALFORMED_JSON, "nested too deeply"),
        ('{"a":' * 40 + "1" + "}" * 40, ErrorCode.INVALID_FIELD, "nested deeper than 32"),
        ("[1,2]", ErrorCode.NOT_AN_OBJECT, "must be a JSON object"),
        ('{"request_id":"r1"}', ErrorCode.MISSING_FIELD, "message.type is required"),
        ('{"type":5}', ErrorCode.INVALID_FIELD, "message.type must be a string"),
        ('{"type":"dance"}', ErrorCode.UNKNOWN_TYPE, "unknown message type 'dance'"),
        ('{"type":"subscribe","encoding":"h264"}', ErrorCode.INVALID_FIELD,
         "subscribe.encoding must be one of 'f32', 'q16', 'pca', got 'h264'"),
        ('{"type":"subscribe","k":8}', ErrorCode.INVALID_FIELD,
         "subscribe.k applies only to encoding 'pca', not 'q16'"),
        ('{"type":"subscribe","rate_divisor":0}', ErrorCode.INVALID_FIELD,
         r"subscribe.rate_divisor must be an integer in 1..120, got 0"),
        ('{"type":"subscribe","rate_divisor":true}', ErrorCode.INVALID_FIELD,
         "rate_divisor must be an integer"),
        ('{"type":"subscribe","characters":[]}', ErrorCode.INVALID_FIELD,
         "must list 1..10000 ids, got 0"),
        ('{"type":"subscribe","characters":["a",3]}', ErrorCode.INVALID_FIELD,
         r"subscribe.characters\[1\] must be an id"),
        ('{"type":"subscribe","characters":{"region":{"x":0,"z":0,"radius":-1}}}',
         ErrorCode.INVALID_FIELD, r"region.radius must lie in \[0, 4000\], got -1"),
        ('{"type":"subscribe","characters":{"region":{"x":0,"radius":1}}}',
         ErrorCode.MISSING_FIELD, "subscribe.characters.region.z is required"),
        ('{"type":"subscribe","characters":{"box":{"min_x":1,"min_z":0,"max_x":0,"max_z":1}}}',
         ErrorCode.INVALID_FIELD, "min_x <= max_x"),
        ('{"type":"subscribe","characters":"some"}', ErrorCode.INVALID_FIELD,
         'must be "all", a list of ids'),
        ('{"type":"unsubscribe","subscription":-1}', ErrorCode.INVALID_FIELD,
         "unsubscribe.subscription must be an integer in 0..65535"),
        ('{"type":"bml","request_id":"r9"}', ErrorCode.MISSING_FIELD,
         "exactly one of the two is required"),
        ('{"type":"bml","xml":"<bml/>","block":{}}', ErrorCode.MISSING_FIELD,
         "exactly one of the two"),
        ('{"type":"bml","block":[1]}', ErrorCode.INVALID_FIELD, "bml.block must be an object"),
        ('{"type":"bml","xml":""}', ErrorCode.INVALID_FIELD, "bml.xml must be a non-empty string"),
        ('{"type":"emotion","evaluation":0.5}', ErrorCode.MISSING_FIELD,
         "emotion.character is required"),
        ('{"type":"emotion","character":"a"}', ErrorCode.MISSING_FIELD, "one form is required"),
        ('{"type":"emotion","character":"a","evaluation":0,"activation":0,"emotionml":"x"}',
         ErrorCode.INVALID_FIELD, "emotion.emotionml and emotion.evaluation exclude each other"),
        ('{"type":"emotion","character":"a","emotionml":7}', ErrorCode.INVALID_FIELD,
         "emotion.emotionml must be a non-empty string"),
        ('{"type":"ping","id":[1]}', ErrorCode.INVALID_FIELD, "ping.id must be a string"),
        ('{"type":"ping","request_id":' + str(2**70) + "}", ErrorCode.INVALID_FIELD,
         "message.request_id must be a string"),
        ('{"type":"ping","client_time":1' + "0" * 400 + "}", ErrorCode.INVALID_FIELD,
         "ping.client_time must be a finite number"),
    ],
)  # fmt: skip
def test_bad_client_messages_get_precise_errors(text: str, code: ErrorCode, match: str) -> None:
    with pytest.raises(ProtocolError, match=match) as e:
        parse_client_message(text)
    assert e.value.code is code


def test_emotion_values_are_carried_as_sent() -> None:
    """The codec checks the envelope of an ``emotion`` message; its values are the server's
    to check (one emotion validator for REST and sockets, SPEC.md 5.2)."""
    m = parse_client_message('{"type":"emotion","character":"a","evaluation":2,"activation":0}')
    assert m == Emotion("a", evaluation=2, activation=0)
    m = parse_client_message('{"type":"emotion","character":"a","emotions":{"joy":1.5}}')
    assert m == Emotion("a", emotions={"joy": 1.5})
    assert parse_client_message('{"type":"emotion","character":"a","evaluation":0}') == Emotion(
        "a", evaluation=0
    )


def test_errors_carry_the_request_id() -> None:
    with pytest.raises(ProtocolError) as e:
        parse_client_message('{"type":"subscribe","request_id":"r7","encoding":"x"}')
    assert e.value.request_id == "r7"
    assert e.value.to_message() == {
        "type": "error",
        "code": "invalid_field",
        "message": e.value.message,
        "request_id": "r7",
    }


def test_msgpack_envelope_errors() -> None:
    with pytest.raises(ProtocolError, match=r"must be a msgpack map .* got 0x93") as e:
        parse_client_message(msgpack.packb([1, 2, 3]))
    assert e.value.code is ErrorCode.MALFORMED_MSGPACK
    with pytest.raises(ProtocolError, match="got an empty message"):
        parse_client_message(b"")
    with pytest.raises(ProtocolError, match="invalid msgpack"):
        parse_client_message(b"\x81\xa4type")  # truncated
    with pytest.raises(ProtocolError, match="JSON cannot hold"):
        parse_client_message(msgpack.packb({"type": "ping", "id": b"\x00"}))
    with pytest.raises(ProtocolError, match="limited to 100 bytes") as e:
        parse_client_message(msgpack.packb({"type": "ping", "pad": "x" * 200}), max_bytes=100)
    assert e.value.code is ErrorCode.MESSAGE_TOO_LARGE
    with pytest.raises(ProtocolError, match="limited to 100 bytes"):
        parse_client_message('{"type":"ping","pad":"' + "é" * 60 + '"}', max_bytes=100)


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4),
    max_leaves=8,
)


@settings(max_examples=150, deadline=None)
@given(
    obj=st.dictionaries(
        st.sampled_from(
            ["type", "request_id", "characters", "encoding", "k", "rate_divisor", "xml",
             "block", "character", "evaluation", "activation", "emotions", "id",
             "subscription", "world_positions", "emotionml", "feedback_format"]
        ),
        json_values,
    ),
    mtype=st.sampled_from(["subscribe", "unsubscribe", "ping", "pong", "bml", "emotion"]),
)  # fmt: skip
def test_fuzz_structured_client_messages(obj: dict[str, Any], mtype: str) -> None:
    if "type" not in obj or obj["type"] is None:
        obj["type"] = mtype
    wires: list[str | bytes] = [json.dumps(obj)]
    try:
        wires.append(msgpack.packb(obj))
    except OverflowError:  # integers beyond 64 bits exist in JSON only
        pass
    for wire in wires:
        try:
            msg = parse_client_message(wire)
        except ProtocolError:
            continue
        assert parse_client_message(encode_client_message(msg)) == msg


@settings(max_examples=400, deadline=None)
@given(data=st.binary(max_size=200) | st.text(max_size=200))
def test_fuzz_random_input_into_parsers(data: bytes | str) -> None:
    for parse in (parse_client_message, parse_server_message):
        try:
            parse(data)
        except ProtocolError:
            pass
    if isinstance(data, bytes):
        try:
            parse_client_message(b"\x80" + data)
        except ProtocolError:
            pass


def test_server_messages_and_tables() -> None:
    full = json.loads((VECTORS / "server_characters_full.json").read_text())
    delta = json.loads((VECTORS / "server_characters_delta.json").read_text())
    table = CharacterTable()
    with pytest.raises(ProtocolError, match="does not follow None"):
        table.apply(delta)
    table.apply(full)
    assert table.version == 7 and table.ids([0, 1, 2]) == ["ann", "bob", None]
    table.apply(delta)
    assert table.version == 8 and table.ids([0, 1, 2]) == ["ann", None, "cy"]
    with pytest.raises(ProtocolError, match="delta to version 8 does not follow 8"):
        table.apply(delta)
    with pytest.raises(ValueError, match="string 'type'"):
        encode_server_message({"code": 1})
    with pytest.raises(ValueError, match="not JSON-like"):
        encode_server_message({"type": "x", "v": {1, 2}})
    # unknown types and fields reach the client untouched, for it to ignore
    assert parse_server_message('{"type":"future","x":1}') == {"type": "future", "x": 1}
    sch = Schema.from_message(json.loads((VECTORS / "server_schema.json").read_text()))
    assert sch.num_joints == 25 and sch.joints[0] == "humanoid_root"
    with pytest.raises(ProtocolError, match="bad schema message"):
        Schema.from_message({"type": "schema", "joints": ["a"]})
    msg = BASIS.to_message()
    assert PcaBasis.from_message(msg).components.tobytes() == BASIS.components.tobytes()
    with pytest.raises(ProtocolError, match=r"pca_basis.mean must hold 75 float32"):
        PcaBasis.from_message({**msg, "mean": "AAAA"})


def test_schema_matches_the_engine_skeleton_and_its_kinematics() -> None:
    from posecast.engine.core.kinematics import fk_canonical
    from posecast.engine.core.skeleton import CANONICAL

    sch = Schema.from_message(json.loads((VECTORS / "server_schema.json").read_text()))
    assert sch.joints == CANONICAL.names
    assert np.array_equal(sch.parents, CANONICAL.parents)
    assert np.array_equal(sch.offsets, CANONICAL.offsets)
    rng = np.random.default_rng(5)
    q = unit_quats(rng, (4, 25))
    root = rng.normal(size=(4, 3))
    _, want = fk_canonical(root, q)
    got = sch.forward_kinematics(root, quat.xyzw_from_wxyz(q))
    assert np.allclose(got, want, atol=1e-9)


# ---------------------------------------------------------------------------------------
# Real motion capture


def test_codecs_on_real_motion_capture(mocap_dir: Path) -> None:
    """ACCAD idle and conversation-gesture clips, retargeted. q16 keeps every joint within
    1 mm of the exact pose. pca (k = 20) is lossy: with a basis fitted on the motion being
    streamed, as the server fits it on its database, joints stay within a few cm (the
    figures are in SPEC.md)."""
    from posecast.engine.core.skeleton import CANONICAL, REST_ROOT_HEIGHT
    from posecast.formats.bvh import read_bvh
    from posecast.formats.retarget import retarget

    acc = mocap_dir / "accad-female1"
    names = ("Female1_A02_Sway.bvh", "Female1_D2_Wait.bvh", "Female1_D3_ConversationGestures.bvh")
    clips = [retarget(read_bvh(acc / f)) for f in names]
    basis = PcaBasis.fit(np.concatenate([c.rotations[::2] for c in clips]), 32)
    talk = clips[2]
    q = talk.rotations[1::3].astype(np.float64)  # every frame a character of one crowd frame
    root = talk.root_pos[1::3]
    sch = Schema(CANONICAL.names, CANONICAL.parents, CANONICAL.offsets, CANONICAL.end_offsets,
                 REST_ROOT_HEIGHT)  # fmt: skip
    n = q.shape[0]
    exact = sch.forward_kinematics(root, quat.xyzw_from_wxyz(q))
    err = {}
    for enc in ("q16", "f32", "pca"):
        data = encode_frame(9, 0.0, 1, np.arange(n), root, q, enc, pca=basis, k=20)
        f = decode_frame(data, pca=basis)
        fk = sch.forward_kinematics(f.root_positions, f.rotations)
        err[enc] = np.linalg.norm(fk - exact, axis=-1)
        assert len(data) / n <= {"q16": 212, "f32": 420, "pca": 60}[enc]
    assert err["f32"].max() < 1e-5
    assert err["q16"].max() < 1e-3
    print(
        {
            e: (float(np.mean(v)), float(np.percentile(v, 99)), float(v.max()))
            for e, v in err.items()
        }
    )
    assert np.mean(err["pca"]) < 0.03 and np.percentile(err["pca"], 99) < 0.12


#: Every number a client message carries: (a valid message, the path of one number in it).
CLIENT_NUMBERS: list[tuple[dict[str, Any], tuple[str, ...], str]] = [
    ({"type": "subscribe", "rate_divisor": 2}, ("rate_divisor",), "subscribe.rate_divisor"),
    ({"type": "subscribe", "encoding": "pca", "k": 8}, ("k",), "subscribe.k"),
    *[
        ({"type": "subscribe", "characters": {"region": {"x": 0, "z": 0, "radius": 1}}},
         ("characters", "region", n), f"subscribe.characters.region.{n}")
        for n in ("x", "z", "radius")
    ],
    *[
        ({"type": "subscribe",
          "characters": {"box": {"min_x": -1, "min_z": -1, "max_x": 1, "max_z": 1}}},
         ("characters", "box", n), f"subscribe.characters.box.{n}")
        for n in ("min_x", "min_z", "max_x", "max_z")
    ],
    ({"type": "unsubscribe", "subscription": 1}, ("subscription",), "unsubscribe.subscription"),
    ({"type": "ping", "id": 1, "client_time": 5.0}, ("client_time",), "ping.client_time"),
    ({"type": "pong", "id": 1, "server_time": 5.0}, ("server_time",), "pong.server_time"),
]  # fmt: skip
# (an emotion's values are checked by the server, formats.emotionml.parse_emotion_values,
# as for REST bodies: tests/service/test_hardening.py walks them on a real socket)
#: What a hostile client puts where a number goes.
BAD_NUMBERS: list[Any] = [math.nan, math.inf, -math.inf, 1e39, -1e39, 2**63 - 1, "1", True,
                          [1], {"a": 1}]  # fmt: skip


@pytest.mark.parametrize(("msg", "path", "name"), CLIENT_NUMBERS)
@pytest.mark.parametrize("bad", BAD_NUMBERS, ids=repr)
def test_every_number_of_every_client_message_is_checked(
    msg: dict[str, Any], path: tuple[str, ...], name: str, bad: Any
) -> None:
    """Issue 17: NaN, infinities, 1e39 and wrong types in any numeric field of any client
    message are refused with ``invalid_field`` naming the field (msgpack carries NaN and
    infinities, which JSON text cannot)."""
    parse_client_message(msgpack.packb(msg))  # the message itself is valid
    bad_msg = json.loads(json.dumps(msg))
    node = bad_msg
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = bad
    with pytest.raises(ProtocolError) as e:
        parse_client_message(msgpack.packb(bad_msg))
    assert e.value.code is ErrorCode.INVALID_FIELD
    # named as type.field (or message.field by the envelope's check of non-finite values)
    assert name.split(".", 1)[1] in e.value.message

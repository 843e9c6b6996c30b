"""The blocked q16 packer (``pack_wxyz``, ``pack_planes``) gives the general branch-free
packer's words bit for bit, on engine poses from the real database and on edge cases."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from posecast_protocol import decode_frame, encode_frame
from posecast_protocol import quaternions as quat


def _reference(q: np.ndarray) -> np.ndarray:
    """The general packer on the whole array at once (no short path, no blocks)."""
    return quat._pack_general(quat.planes_from_wxyz(q))


def _unit(rng: np.random.Generator, shape: tuple[int, ...], w_weight: float = 1.0) -> np.ndarray:
    q = rng.normal(size=(*shape, 4)) * [w_weight, 1.0, 1.0, 1.0]
    return (q / np.linalg.norm(q, axis=-1, keepdims=True)).astype(np.float32)


@pytest.mark.parametrize("w_weight", [1.0, 4.0, 50.0])
def test_pack_wxyz_equals_the_general_packer(w_weight: float) -> None:
    rng = np.random.default_rng(int(w_weight))
    # more than one block, a partial last block, mostly-w and mixed blocks
    q = _unit(rng, (quat.PACK_BLOCK * 2 + 777,), w_weight)
    ref = _reference(q)
    np.testing.assert_array_equal(quat.pack_wxyz(q), ref)
    np.testing.assert_array_equal(quat.pack_planes(quat.planes_from_wxyz(q)), ref)
    np.testing.assert_array_equal(quat.pack_wxyz(q.astype(np.float64)), ref)
    np.testing.assert_array_equal(quat.pack_wxyz(-q), _reference(-q))
    out = np.zeros((q.shape[0], 3), np.uint16)
    assert quat.pack_wxyz(q, out=out) is out
    np.testing.assert_array_equal(out, ref)


def test_pack_wxyz_edge_quaternions_and_rounding_ties() -> None:
    h = math.sqrt(0.5)
    edge = np.array(
        [
            [1, 0, 0, 0], [-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1],
            [0.5, 0.5, 0.5, 0.5], [0.5, -0.5, -0.5, 0.5], [-0.5, 0.5, -0.5, 0.5],
            [h, 0, h, 0], [0, h, -h, 0], [-h, 0, 0, h], [h, -h, 0, 0], [-0.0, -0.0, 1, -0.0],
            [0, 0, 0, 0], [-0.0, 0, 0, 0],
        ],
        np.float32,
    )  # fmt: skip
    np.testing.assert_array_equal(quat.pack_wxyz(edge), _reference(edge))
    # components exactly half a quantization step apart (round half to even), w largest
    v = (np.arange(-16383, 16383) + 0.5) / (quat.Q16_STEPS * np.sqrt(2.0))
    for lead in (0.8, -0.8):
        q = np.stack([np.full_like(v, lead), v, 0.5 * v, -0.3 * v], axis=1).astype(np.float32)
        np.testing.assert_array_equal(quat.pack_wxyz(q), _reference(q))
    assert quat.pack_wxyz(np.zeros((0, 4), np.float32)).shape == (0, 3)
    with pytest.raises(ValueError, match=r"out must be a C-contiguous \(2, 3\) uint16 array"):
        quat.pack_wxyz(edge[:2], out=np.zeros((2, 3), np.int32))


def test_engine_poses_pack_and_round_trip(mocap_db: Path) -> None:
    """Poses of a crowd on the real database: same words, and the q16 frame decodes
    within the format's bound."""
    from posecast.engine.idle.crowd import Crowd
    from posecast.formats.database import load_database

    crowd = Crowd(load_database(mocap_db))
    for i in range(40):
        crowd.add(i, heading=0.4 * i)
    poses = [crowd.step(t) for t in range(1, 61)][-1]
    q = poses.rotations
    np.testing.assert_array_equal(quat.pack_wxyz(q), _reference(q))
    data = encode_frame(60, 2.0, 1, poses.slots, poses.root_pos, q)
    f = decode_frame(data)
    dots = np.abs(np.sum(f.rotations * quat.xyzw_from_wxyz(q), axis=-1))
    assert dots.min() > math.cos(1e-3)


def test_encode_frame_finite_check_without_warnings() -> None:
    q = np.tile(np.array([1, 0, 0, 0], np.float32), (2, 3, 1))
    big = np.full((2, 3), 3e38, np.float32)  # finite, but its sum overflows
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        data = encode_frame(1, 0.0, 0, [0, 1], big, q)
    np.testing.assert_array_equal(decode_frame(data).root_positions, big)
    bad = big.copy()
    bad[1, 2] = np.inf
    with pytest.raises(ValueError, match="root_positions holds non-finite values"):
        encode_frame(1, 0.0, 0, [0, 1], bad, q)
    # an invalid character may hold anything
    encode_frame(1, 0.0, 0, [0, 1], bad, q, valid=[True, False])


def test_encode_frame_takes_prepacked_words() -> None:
    rng = np.random.default_rng(4)
    q = _unit(rng, (5, 3))
    root = rng.normal(size=(5, 3)).astype(np.float32)
    words = quat.pack_wxyz(q).reshape(5, 3, 3)
    assert encode_frame(1, 0.0, 0, np.arange(5), root, q, rotations_q16=words) == \
        encode_frame(1, 0.0, 0, np.arange(5), root, q)  # fmt: skip
    # the words are written as given (a compiled packer's), not recomputed
    other = np.zeros_like(words)
    f = decode_frame(encode_frame(1, 0.0, 0, np.arange(5), root, q, rotations_q16=other))
    np.testing.assert_array_equal(f.rotations[..., 0], 0.0)
    # an invalid character is sent as the identity: the words are packed again
    valid = [True, False, True, True, True]
    assert encode_frame(1, 0.0, 0, np.arange(5), root, q, valid=valid, rotations_q16=other) \
        == encode_frame(1, 0.0, 0, np.arange(5), root, q, valid=valid)  # fmt: skip
    with pytest.raises(ValueError, match=r"rotations_q16 must have shape \(5, 3, 3\)"):
        encode_frame(1, 0.0, 0, np.arange(5), root, q, rotations_q16=words[:4])
    with pytest.raises(ValueError, match="rotations_q16 must be uint16, got dtype int32"):
        encode_frame(1, 0.0, 0, np.arange(5), root, q, rotations_q16=words.astype(np.int32))
    bad = q.copy()
    bad[2, 1, 0] = np.nan  # the rotations are still checked
    with pytest.raises(ValueError, match="rotations_wxyz holds non-finite values"):
        encode_frame(1, 0.0, 0, np.arange(5), root, bad, rotations_q16=words)

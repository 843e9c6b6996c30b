"""The face channel of pose frames (SPEC.md 4.5) and ``subscribe.channels``."""

from __future__ import annotations

import numpy as np
import pytest

from posecast.engine.face.units import ARKIT_NAMES as ENGINE_NAMES
from posecast_protocol import ProtocolError, decode_frame, encode_frame, frame_nbytes
from posecast_protocol import parse_client_message as parse
from posecast_protocol.face import ARKIT_NAMES, EYE_STEP


def _frame(n: int, rng: np.random.Generator, shapes: list[int]) -> tuple[bytes, np.ndarray]:
    w = np.zeros((n, 52))
    w[:, shapes] = rng.uniform(0.0, 1.0, size=(n, len(shapes)))
    q = np.zeros((n, 25, 4))
    q[..., 0] = 1.0
    eyes = rng.uniform(-0.5, 0.5, size=(n, 2, 2))
    data = encode_frame(1, 2.0, 0, np.arange(n), np.zeros((n, 3)), q, face_weights=w, eyes=eyes)
    return data, w


def test_the_wire_table_is_the_engines() -> None:
    assert ENGINE_NAMES == ARKIT_NAMES and len(set(ARKIT_NAMES)) == 52


def test_weights_and_eyes_round_trip_within_half_a_step() -> None:
    rng = np.random.default_rng(1)
    data, w = _frame(7, rng, [0, 7, 17, 43, 51])
    f = decode_frame(data)
    assert f.face_weights is not None and f.eyes is not None and f.body
    assert np.abs(f.face_weights - w).max() <= 0.5 / 255 + 1e-7
    # the planes layout (the transpose of (52, N)) encodes the same bytes
    q = np.zeros((7, 25, 4))
    q[..., 0] = 1.0
    again = encode_frame(1, 2.0, 0, np.arange(7), np.zeros((7, 3)), q,
                         face_weights=np.ascontiguousarray(w.T).T, eyes=f.eyes)  # fmt: skip
    assert again == data


def test_only_the_shapes_in_use_travel() -> None:
    rng = np.random.default_rng(2)
    data, _ = _frame(100, rng, [0, 7, 17])
    body = frame_nbytes(100, 25, "q16")
    assert len(data) == body + 8 + 4 * 100 + 3 * 100
    assert len(data) == frame_nbytes(100, 25, "q16", face_shapes=3)


def test_face_alone_and_invalid_characters() -> None:
    w = np.full((3, 52), 0.5)
    data = encode_frame(5, 1.0, 0, [0, 1, 2], None, None, face_weights=w, body=False,
                        valid=[True, False, True], eyes=np.full((3, 2, 2), 0.1))  # fmt: skip
    f = decode_frame(data)
    assert not f.body and f.rotations.shape == (3, 0, 4) and f.face_weights is not None
    assert f.face_weights[1].max() == 0.0 and f.face_weights[0].min() == pytest.approx(128 / 255)
    assert f.eyes is not None and f.eyes[0, 0, 0] == pytest.approx(round(0.1 / EYE_STEP) * EYE_STEP)
    with pytest.raises(ValueError, match="face_weights"):
        encode_frame(5, 1.0, 0, [0], None, None, body=False)
    with pytest.raises(ProtocolError) as e:
        decode_frame(data[:-1])
    assert e.value.code == "malformed_frame"


def test_subscribe_channels() -> None:
    s = parse('{"type": "subscribe", "channels": ["face", "body"]}')
    assert s.channels == ("body", "face") and s.face and s.body  # type: ignore[union-attr]
    assert parse('{"type": "subscribe"}').channels == ("body",)  # type: ignore[union-attr]
    for bad in ("[]", '["body", "body"]', '["hands"]', '"face"'):
        with pytest.raises(ProtocolError, match=r"subscribe\.channels") as e:
            parse(f'{{"type": "subscribe", "channels": {bad}}}')
        assert e.value.code == "invalid_field"

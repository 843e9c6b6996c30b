"""Regenerate the golden vectors of protocol/vectors (deterministic: fixed seed).

Run from the repository root: ``.venv/bin/python protocol/vectors/make_vectors.py``.
Each vector is ``NAME.json`` (a text message) or ``NAME.bin`` (a binary message: a pose
frame or a msgpack control message) plus ``NAME.decoded.json``, its decoded content;
``MANIFEST.json`` lists them. The script checks that every vector decodes to its
decoded content and re-encodes byte for byte before writing anything.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from posecast.engine.core.skeleton import CANONICAL, REST_ROOT_HEIGHT
from posecast_protocol import (
    Bml,
    Box,
    CharacterEntry,
    Emotion,
    Encoding,
    ErrorCode,
    PcaBasis,
    Ping,
    PoseFrame,
    Region,
    Schema,
    Subscribe,
    Unsubscribe,
    characters_delta,
    characters_full,
    decode_frame,
    encode_client_message,
    encode_frame,
    encode_pose_frame,
    encode_server_message,
    parse_client_message,
    parse_server_message,
)
from posecast_protocol import quaternions as quat
from posecast_protocol import server_messages as sm
from posecast_protocol.pca import poses_from_features
from posecast_protocol.wire import Format

HERE = Path(__file__).resolve().parent
SEED = 20050601
T0 = 1_765_000_000.0  # a fixed Unix time for the timestamps


def schema() -> Schema:
    return Schema(
        CANONICAL.names,
        CANONICAL.parents,
        CANONICAL.offsets,
        CANONICAL.end_offsets,
        REST_ROOT_HEIGHT,
    )


def poses(rng: np.random.Generator, n: int, headings: list[float]) -> np.ndarray:
    """``(n, J, 4)`` w, x, y, z: small random joint rotations, the given root headings."""
    feats = rng.normal(scale=0.25, size=(n, 3 * CANONICAL.num_joints))
    feats[:, :3] *= 0.2  # the root mostly upright
    return quat.wxyz_from_xyzw(poses_from_features(feats, np.asarray(headings)))


def frame_vectors(rng: np.random.Generator, sch: Schema, basis: PcaBasis) -> dict[str, bytes]:
    out: dict[str, bytes] = {}
    j = sch.num_joints

    def roots(n: int) -> np.ndarray:
        r = rng.uniform(-5.0, 5.0, size=(n, 3))
        r[:, 1] = REST_ROOT_HEIGHT + rng.normal(scale=0.01, size=n)
        return r

    q = poses(rng, 3, [0.3, np.pi, -2.0])
    out["frame_q16"] = encode_frame(
        120, T0 + 4.0, 7, [0, 2, 5], roots(3), q, "q16", valid=[True, False, True]
    )
    q = poses(rng, 2, [1.0, -0.5])
    out["frame_f32"] = encode_frame(121, T0 + 4.0 + 1 / 30, 7, [1, 4], roots(2), q, "f32")
    q = poses(rng, 2, [0.0, 2.5])
    r = roots(2)
    world = sch.forward_kinematics(r, quat.xyzw_from_wxyz(q))
    out["frame_q16_world"] = encode_frame(
        122, T0 + 4.0 + 2 / 30, 8, [0, 3], r, q, "q16", world_positions=world, subscription=1
    )
    q = poses(rng, 2, [-1.0, 0.7])
    out["frame_q16_index_u32"] = encode_frame(123, T0 + 4.1, 9, [70_000, 3], roots(2), q, "q16")
    q = poses(rng, 4, [0.1, -3.0, 1.5, 3.1])
    out["frame_pca"] = encode_frame(
        124,
        T0 + 4.2,
        9,
        [0, 1, 2, 3],
        roots(4),
        q,
        "pca",
        pca=basis,
        k=8,
        valid=[True, True, False, True],
    )
    q = poses(rng, 3, [0.2, -1.2, 2.0])
    face = np.zeros((3, 52))
    face[:, [0, 7]] = rng.uniform(0.0, 1.0, size=(3, 2))  # eyeBlink
    face[:, 17] = [0.6, 0.0, 0.25]  # jawOpen
    face[:, 43] = rng.uniform(0.0, 0.5, size=3)  # browInnerUp
    face[1, 23:25] = 0.9  # mouthSmile
    eyes = rng.uniform(-0.4, 0.4, size=(3, 2, 2))
    out["frame_q16_face"] = encode_frame(
        126, T0 + 4.4, 9, [0, 2, 5], roots(3), q, "q16", valid=[True, True, False],
        face_weights=face, eyes=eyes, subscription=2,
    )  # fmt: skip
    face2 = np.zeros((2, 52))
    face2[0, 51] = 0.5  # tongueOut
    face2[1, [18, 31, 32]] = [0.3, 0.7, 1.0]  # mouthClose, mouthRoll*
    out["frame_face_only"] = encode_frame(
        127, T0 + 4.5, 9, [1, 4], None, None, face_weights=face2,
        eyes=rng.uniform(-0.2, 0.2, size=(2, 2, 2)), body=False,
    )  # fmt: skip
    out["frame_empty"] = encode_frame(
        125, T0 + 4.3, 9, np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, j, 4)), "q16"
    )
    return out


def server_vectors(sch: Schema, basis: PcaBasis) -> dict[str, dict[str, Any]]:
    chars = [CharacterEntry(0, "ann", "Ann"), CharacterEntry(1, "bob", "Bob")]
    return {
        "server_hello": sm.hello(
            server_name="posecast",
            server_version="0.1.0",
            tick_rate=30.0,
            server_time=T0,
            frame=120,
            session="s-1",
            limits={"max_message_bytes": 1 << 20, "max_subscriptions": 8},
        ),
        "server_schema": sch.to_message(),
        "server_characters_full": characters_full(7, chars),
        "server_characters_delta": characters_delta(8, [CharacterEntry(2, "cy", "Cy")], [1]),
        "server_subscribed": sm.subscribed(
            0, Subscribe("all", 2, Encoding.PCA, 8, request_id="r1"), 15.0
        ),
        "server_unsubscribed": sm.unsubscribed([0], "r2"),
        "server_ack": sm.ack("r3", "bml", block="bml1", character="ann"),
        "server_error": sm.error(ErrorCode.UNKNOWN_CHARACTER, "no character 'zed'", "r4"),
        "server_warning": sm.warning(
            ErrorCode.FRAMES_DROPPED,
            "3 frame(s) not sent since the last warning (3 in all): more than 65536 bytes "
            "wait to be sent to this client; it is closed after 5 s of skipped frames",
        ),
        "server_feedback": sm.feedback(
            character="ann",
            kind="syncPointProgress",
            id="bml1:beh1:stroke",
            time=0.8,
            global_time=T0 + 5.0,
            request_id="r3",
        ),
        "server_pong": sm.pong(T0 + 5.5, id=3, client_time=T0 + 5.49),
        "server_bye": sm.bye(ErrorCode.SHUTTING_DOWN, "server shutting down"),
        "server_pca_basis": basis.to_message(),
        "server_characters_full_msgpack": characters_full(7, chars),
    }


def client_vectors() -> dict[str, Any]:
    xml = (
        '<bml xmlns="http://www.bml-initiative.org/bml/bml-1.0" id="bml1" characterId="ann">'
        '<gesture id="beh1" lexeme="BEAT" mode="RIGHT_HAND"/></bml>'
    )
    return {
        "client_subscribe_all": Subscribe(request_id="r1"),
        "client_subscribe_ids": Subscribe(("ann", "bob"), 2, Encoding.F32, request_id=5),
        "client_subscribe_region": Subscribe(
            Region(1.5, -2.0, 4.0), 1, Encoding.PCA, 8, world_positions=True, request_id="r2"
        ),
        "client_subscribe_box": Subscribe(Box(-5.0, -5.0, 5.0, 5.0)),
        "client_subscribe_face": Subscribe(("ann",), channels=("body", "face"), request_id="f1"),
        "client_unsubscribe": Unsubscribe(0, "r6"),
        "client_ping": Ping(3, T0 + 5.49),
        "client_bml_xml": Bml(xml=xml, request_id="r3"),
        "client_bml_block_msgpack": Bml(
            block={"id": "bml2", "behaviors": [{"type": "head", "lexeme": "NOD"}]},
            character="bob",
            feedback_format="xml",
            request_id="r7",
        ),
        "client_emotion_disc": Emotion("ann", evaluation=0.6, activation=-0.2, request_id="r8"),
        "client_emotion_categories_msgpack": Emotion(
            "bob", emotions={"happiness": 0.7, "surprise": 0.2}, request_id="r9"
        ),
    }


def _pretty(d: dict[str, Any]) -> str:
    """One top-level key per line, each value compact: small and still diffable."""
    rows = [f" {json.dumps(k)}: {json.dumps(v, separators=(',', ':'))}" for k, v in d.items()]
    return "{\n" + ",\n".join(rows) + "\n}\n"


def main(argv: list[str] | None = None) -> int:
    """Write the vectors into ``argv[0]`` (default: this script's folder)."""
    args = sys.argv[1:] if argv is None else argv
    out_dir = Path(args[0]) if args else HERE
    rng = np.random.default_rng(SEED)
    sch = schema()
    basis = PcaBasis.fit(poses(rng, 300, list(rng.uniform(-np.pi, np.pi, 300))), 12, basis_id=3)
    files: dict[str, bytes] = {}
    manifest: list[dict[str, Any]] = []

    def add(name: str, wire: str | bytes, decoded: Any, kind: str, direction: str) -> None:
        ext = ".json" if isinstance(wire, str) else ".bin"
        files[name + ext] = wire.encode() if isinstance(wire, str) else wire
        files[name + ".decoded.json"] = _pretty(decoded).encode()
        entry = {"name": name, "file": name + ext, "decoded": name + ".decoded.json"}
        entry.update(kind=kind, direction=direction)
        if kind == "pose_frame" and decoded["encoding"] == "pca":
            entry["basis"] = "server_pca_basis.decoded.json"
        manifest.append(entry)

    for name, msg in server_vectors(sch, basis).items():
        fmt: Format = "msgpack" if name.endswith("_msgpack") else "json"
        wire = encode_server_message(msg, fmt)
        assert parse_server_message(wire) == msg
        add(name, wire, msg, "control_" + fmt, "server_to_client")
    for name, cmsg in client_vectors().items():
        fmt2: Format = "msgpack" if name.endswith("_msgpack") else "json"
        wire = encode_client_message(cmsg, fmt2)
        assert parse_client_message(wire) == cmsg, name
        add(name, wire, cmsg.to_dict(), "control_" + fmt2, "client_to_server")
    for name, data in frame_vectors(rng, sch, basis).items():
        frame = decode_frame(data, pca=basis)
        again = encode_pose_frame(PoseFrame.from_dict(json.loads(json.dumps(frame.to_dict()))))
        assert again == data, f"{name} does not re-encode byte for byte"
        add(name, data, frame.to_dict(), "pose_frame", "server_to_client")
    files["MANIFEST.json"] = (json.dumps(manifest, indent=1) + "\n").encode()
    out_dir.mkdir(parents=True, exist_ok=True)
    for old in [*out_dir.glob("*.json"), *out_dir.glob("*.bin")]:
        old.unlink()
    for fname, content in files.items():
        (out_dir / fname).write_bytes(content)
    print(f"wrote {len(files)} files to {out_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

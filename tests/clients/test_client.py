"""The Python client: its forward kinematics on real motion, URL handling, errors, its
frame queue, and the example scripts against a real server."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np
import pytest
from conftest import ADMIN_KEY, CONTROL_KEY, REPO_ROOT, STREAM_KEY, RunningServer

from posecast.engine.core.kinematics import fk_canonical
from posecast.engine.core.skeleton import CANONICAL
from posecast.formats.bvh import read_bvh
from posecast.formats.retarget import retarget
from posecast_client import Disconnected, Frame, ServerError, connect
from posecast_client.client import _urls
from posecast_protocol import Encoding, decode_frame, encode_frame, read_frame_header
from posecast_protocol.quaternions import xyzw_from_wxyz
from posecast_protocol.schema import Schema

#: The stream's skeleton as a client receives it (the ``schema`` message).
SCHEMA = Schema(CANONICAL.names, CANONICAL.parents, CANONICAL.offsets, CANONICAL.end_offsets, 0.9)

EXAMPLES = REPO_ROOT / "clients" / "python" / "examples"


@pytest.fixture(scope="module")
def real_motion(mocap_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """ACCAD Female1 conversation gestures (D3) on the canonical skeleton, every 4th frame:
    root positions (F, 3) and local rotations (F, 25, 4) w, x, y, z."""
    res = retarget(read_bvh(mocap_dir / "accad-female1" / "Female1_D3_ConversationGestures.bvh"))
    return res.root_pos[::4].astype(np.float64), res.rotations[::4].astype(np.float64)


def test_client_fk_matches_the_engine_on_real_motion(real_motion: tuple) -> None:
    root, q_wxyz = real_motion
    _, want = fk_canonical(root, q_wxyz)
    got = SCHEMA.forward_kinematics(root, xyzw_from_wxyz(q_wxyz))
    np.testing.assert_allclose(got, want, atol=1e-9)
    # Through the wire (q16, the default encoding): within a millimetre everywhere.
    frame = decode_frame(encode_frame(7, 0.0, 0, np.arange(root.shape[0]), root, q_wxyz))
    wire = SCHEMA.forward_kinematics(frame.root_positions, frame.rotations)
    err = np.linalg.norm(wire - want, axis=-1)
    assert err.max() < 1e-3, err.max()
    # A client's frame computes the same from the schema it was sent.
    data = encode_frame(7, 0.0, 0, np.arange(5), root[:5], q_wxyz[:5], encoding=Encoding.F32)
    f = Frame(read_frame_header(data), data, 0.0, [None] * 5, SCHEMA)
    np.testing.assert_allclose(f.fk_positions, want[:5], atol=1e-5)


def test_client_fk_checks_shapes() -> None:
    with pytest.raises(ValueError, match=r"offsets and end_offsets \(25, 3\)"):
        Schema(CANONICAL.names, CANONICAL.parents, np.zeros((24, 3)), CANONICAL.end_offsets, 0.9)
    with pytest.raises(ValueError, match=r"rotations \(N, 25, 4\)"):
        SCHEMA.forward_kinematics(np.zeros((2, 3)), np.zeros((1, 25, 4)))


def test_client_does_not_import_the_engine() -> None:
    code = (
        "import sys, posecast_client, posecast_client.client; "
        "print(any(m == 'posecast' or m.startswith('posecast.') for m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_urls() -> None:
    assert _urls("http://h:1") == ("http://h:1", "ws://h:1")
    assert _urls("https://h:1/base/") == ("https://h:1/base", "wss://h:1/base")
    assert _urls("ws://h:2") == ("http://h:2", "ws://h:2")
    with pytest.raises(ValueError, match="http"):
        _urls("ftp://h:1")


def test_errors_and_refusals(service: RunningServer) -> None:
    async def run() -> None:
        with pytest.raises(Disconnected) as info:
            await connect(service.url, "not-the-key-0000")
        assert info.value.bye is not None and info.value.bye["code"] == "unauthorized"
        c = await connect(service.url, CONTROL_KEY, endpoint="control")
        with pytest.raises(ServerError) as e1:
            await c.post_bml("nobody-here", {"id": "b1", "behaviors": []})
        assert e1.value.status == 404 and e1.value.code == "unknown_character"
        with pytest.raises(ServerError) as e2:
            await c.set_emotion("nobody-here", 0.1, 0.1, via="socket")
        assert e2.value.status is None and e2.value.code == "unknown_character"
        with pytest.raises(ServerError) as e3:
            await c.subscribe(characters=["nobody-here"])
        assert e3.value.code == "unknown_character"
        assert await c.ping() < 1.0
        await c.close()

    asyncio.run(run())


def test_slow_consumer_drops_oldest_frames(service: RunningServer) -> None:
    async def run() -> tuple[int, int, list[int]]:
        c = await connect(service.url, STREAM_KEY, queue_size=3)
        await c.subscribe()
        await asyncio.sleep(0.6)  # ~18 frames arrive; 3 are kept
        kept = []
        for _ in range(3):
            kept.append((await c.next_frame()).frame_number)
        dropped, received = c.frames_dropped, c.frames_received
        await c.close()
        return dropped, received, kept

    dropped, received, kept = asyncio.run(run())
    assert received >= 10 and dropped >= received - 3 - 2
    assert kept == sorted(kept) and kept[-1] - kept[0] == 2  # the newest, in order


def test_examples_run(service: RunningServer) -> None:
    cid = f"dm{uuid.uuid4().hex[:6]}"
    py = sys.executable
    dm = subprocess.run(
        [
            py,
            str(EXAMPLES / "dialogue_manager.py"),
            service.url,
            "--key",
            ADMIN_KEY,
            "--character",
            cid,
            "--every",
            "2.5",
            "--count",
            "2",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert dm.returncode == 0, dm.stderr
    out = dm.stdout
    assert f"created {cid}" in out and "dm1: beat accepted" in out and "dm2: wave accepted" in out
    assert "syncPointProgress  dm1:g1:stroke" in out and "dm2:end" in out
    stats = subprocess.run(
        [
            py,
            str(EXAMPLES / "subscriber_stats.py"),
            service.url,
            "--key",
            STREAM_KEY,
            "--seconds",
            "2",
            "--characters",
            cid,
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert stats.returncode == 0, stats.stderr
    s = json.loads(stats.stdout)
    assert s["frames"] >= 45 and s["gaps"] == 0 and s["latency_p50_ms"] < 200
    import httpx

    httpx.delete(f"{service.url}/v1/characters/{cid}", headers={"X-API-Key": ADMIN_KEY})


def test_whoami_and_timeline(service: RunningServer) -> None:
    async def run() -> tuple[dict, dict]:
        c = await connect(service.url, STREAM_KEY)
        try:
            admin = await connect(service.url, ADMIN_KEY)
            cid = (await admin.create_character(profile="restless"))["id"]
            me = await c.whoami()
            tl = await c.timeline(cid, seconds=5)
            with pytest.raises(ServerError) as e:
                await c.timeline("nobody-here")
            assert e.value.status == 404 and e.value.code == "unknown_character"
            await admin.delete_character(cid)
            await admin.close()
            return me, tl
        finally:
            await c.close()

    me, tl = asyncio.run(run())
    assert me["scopes"] == ["stream"] and me["keys_required"]
    assert tl["now"]["phase"] == "rest" and tl["since_tick"] == max(0, tl["tick"] - 150)
    assert tl["now"]["next_decision_tick"] > tl["tick"] - 1

"""VMC output: OSC bundles decoded by a real OSC implementation (python-osc), from the
encoder and from a running ``posecast serve --vmc``, equal the stream's poses after the
documented axis conversion (Unity: left-handed, x mirrored)."""

from __future__ import annotations

import asyncio
import socket
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from conftest import RunningServer
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_message import OscMessage

from posecast.engine.core import rotations as R
from posecast.engine.core.kinematics import fk_canonical
from posecast.engine.core.skeleton import CANONICAL, HUMAN_BODY_BONES
from posecast.formats.bvh import read_bvh
from posecast.formats.retarget import retarget
from posecast.formats.vmc_messages import (
    VMC_BONES,
    encode_vmc_frame,
    to_unity_positions,
    to_unity_quaternions,
)
from posecast_client import connect
from posecast_protocol.face import ARKIT_NAMES

#: Unity's humanoid hierarchy (HumanBodyBones parents), as Unity's Avatar defines it.
UNITY_PARENT = {
    "Hips": None, "Spine": "Hips", "Chest": "Spine", "UpperChest": "Chest",
    "Neck": "UpperChest", "Head": "Neck",
    "LeftShoulder": "UpperChest", "LeftUpperArm": "LeftShoulder",
    "LeftLowerArm": "LeftUpperArm", "LeftHand": "LeftLowerArm",
    "RightShoulder": "UpperChest", "RightUpperArm": "RightShoulder",
    "RightLowerArm": "RightUpperArm", "RightHand": "RightLowerArm",
    "LeftUpperLeg": "Hips", "LeftLowerLeg": "LeftUpperLeg", "LeftFoot": "LeftLowerLeg",
    "LeftToes": "LeftFoot",
    "RightUpperLeg": "Hips", "RightLowerLeg": "RightUpperLeg", "RightFoot": "RightLowerLeg",
    "RightToes": "RightFoot",
}  # fmt: skip
JOINT_OF = {v: k for k, v in HUMAN_BODY_BONES.items()}


def _from_unity(px: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """The documented conversion back: position (-x, y, z); quaternion x, y, z, w ->
    posecast w, x, y, z with y and z negated."""
    p = np.array(px[:3]) * [-1.0, 1.0, 1.0]
    qx, qy, qz, qw = px[3:]
    return p, np.array([qw, qx, -qy, -qz])


def _world_from_vmc(msgs: list[OscMessage]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Chain the received local bone transforms (converted back) into world ones."""
    local = {m.params[0]: _from_unity(list(m.params[1:])) for m in msgs}
    world: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def get(name: str) -> tuple[np.ndarray, np.ndarray]:
        if name not in world:
            p, q = local[name]
            parent = UNITY_PARENT[name]
            if parent is None:
                world[name] = (p, q)
            else:
                pp, pq = get(parent)
                world[name] = (pp + R.quat_rotate(pq, p), R.quat_mul(pq, q))
        return world[name]

    for name in local:
        get(name)
    return world


def _check_world(world: dict[str, Any], root: np.ndarray, rot: np.ndarray) -> float:
    g, p = fk_canonical(root.astype(np.float64), rot.astype(np.float64))
    worst = 0.0
    for name, (wp, wq) in world.items():
        j = CANONICAL.index[JOINT_OF[name]]
        worst = max(worst, float(np.linalg.norm(wp - p[j])))
        # same rotation: q or -q, to float32 precision (arccos-based angles are too coarse)
        assert min(np.abs(wq - g[j]).max(), np.abs(wq + g[j]).max()) < 1e-5, name
    return worst


def test_unity_conversion_is_the_yz_mirror() -> None:
    """M R(q) v == R(q_unity) M v for M = diag(-1, 1, 1): the conversion maps a posecast
    rotation onto the same motion in Unity's mirrored coordinates."""
    rng = np.random.default_rng(3)
    q = R.quat_normalize(rng.normal(size=(200, 4)))
    v = rng.normal(size=(200, 3))
    qu = to_unity_quaternions(q)  # x, y, z, w
    lhs = to_unity_positions(R.quat_rotate(q, v))
    rhs = R.quat_rotate(qu[:, [3, 0, 1, 2]], to_unity_positions(v))
    np.testing.assert_allclose(lhs, rhs, atol=1e-12)
    np.testing.assert_allclose(to_unity_positions([[0.1, 0.2, 0.3]]), [[-0.1, 0.2, 0.3]])


def test_bundles_of_a_real_pose_decode_to_it(mocap_dir: Path) -> None:
    res = retarget(read_bvh(mocap_dir / "accad-female1" / "Female1_D3_ConversationGestures.bvh"))
    root, rot = res.root_pos[400], res.rotations[400]
    bundles = encode_vmc_frame(13.5, root, rot, timestamp=1_765_000_000.25)
    assert all(len(b) <= 1400 for b in bundles) and len(bundles) == 2
    msgs: list[OscMessage] = []
    for b in bundles:
        bundle = OscBundle(b)
        assert abs(bundle.timestamp - 1_765_000_000.25) < 1e-6
        msgs.extend(bundle)  # type: ignore[arg-type]
    addrs = [m.address for m in msgs]
    assert addrs[:3] == ["/VMC/Ext/OK", "/VMC/Ext/T", "/VMC/Ext/Root/Pos"]
    assert msgs[0].params == [1] and msgs[1].params == [13.5]
    assert msgs[2].params == ["root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    bones = [m for m in msgs if m.address == "/VMC/Ext/Bone/Pos"]
    assert sorted(m.params[0] for m in bones) == sorted(UNITY_PARENT)
    assert [b.name for b in VMC_BONES] == [m.params[0] for m in bones]
    worst = _check_world(_world_from_vmc(bones), root, rot)
    assert worst < 1e-5  # float32 in OSC


@pytest.fixture(scope="module")
def vmc_receiver() -> Any:
    """A UDP socket on a free loopback port: (socket, port)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.2)
    yield s, s.getsockname()[1]
    s.close()


@pytest.fixture(scope="module")
def vmc_server(serve, vmc_receiver: Any) -> RunningServer:  # type: ignore[no-untyped-def]
    return serve("--demo", "2", "--vmc", f"127.0.0.1:{vmc_receiver[1]}:demo01")  # type: ignore[no-any-return]


def _receive(
    sock: socket.socket, seconds: float, stop: threading.Event | None = None
) -> list[bytes]:
    """Datagrams for ``seconds``, or until 0.3 s after ``stop`` is set."""
    out = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        if stop is not None and stop.is_set():
            t_end = min(t_end, time.monotonic() + 0.3)  # the last datagrams in flight
        try:
            out.append(sock.recv(65536))
        except TimeoutError:
            continue
    return out


def test_server_sends_the_streamed_pose(vmc_server: RunningServer, vmc_receiver: Any) -> None:
    url = vmc_server.url
    sock = vmc_receiver[0]

    async def stream() -> dict[float, tuple[int, np.ndarray, np.ndarray]]:
        out = {}
        client = await connect(url)
        try:
            await client.subscribe(["demo01"], encoding="f32")
            # 60 frames (2 s at 30 Hz; longer on a loaded machine, at most 20 s)
            t_end = time.monotonic() + 20.0
            async for fr in client.frames(timeout=5.0):
                d = fr.decoded
                out[d.timestamp] = (d.frame_number, d.root_positions[0], d.rotations_wxyz()[0])
                if len(out) >= 60 or time.monotonic() > t_end:
                    break
        finally:
            await client.close()
        return out

    async def main() -> tuple[dict[float, Any], list[bytes]]:
        stop = threading.Event()
        recv = asyncio.create_task(asyncio.to_thread(_receive, sock, 25.0, stop))
        try:
            frames = await stream()
        finally:
            stop.set()
        return frames, await recv

    _ = vmc_server.url
    frames, packets = asyncio.run(main())
    by_tag: dict[float, list[OscMessage]] = {}
    for pkt in packets:
        b = OscBundle(pkt)
        by_tag.setdefault(round(b.timestamp, 4), []).extend(b)  # type: ignore[arg-type]
    stamps = {round(t, 4): t for t in frames}
    matched = 0
    worst = 0.0
    for tag, msgs in by_tag.items():
        if tag not in stamps or len(msgs) != 3 + 22 + 52 + 1:
            continue
        # the face: every ARKit blendshape by name, then Apply
        blends = [m for m in msgs if m.address == "/VMC/Ext/Blend/Val"]
        assert [m.params[0] for m in blends] == list(ARKIT_NAMES)
        assert all(0.0 <= m.params[1] <= 1.0 for m in blends)
        assert msgs[-1].address == "/VMC/Ext/Blend/Apply"
        number, root, rot = frames[stamps[tag]]
        t = next(m for m in msgs if m.address == "/VMC/Ext/T").params[0]
        assert t == pytest.approx(number / 30.0, rel=1e-6)
        bones = [m for m in msgs if m.address == "/VMC/Ext/Bone/Pos"]
        worst = max(worst, _check_world(_world_from_vmc(bones), root, rot))
        matched += 1
    assert matched >= 40, (matched, len(by_tag), len(frames))
    assert worst < 1e-5

    with httpx.Client(base_url=url, timeout=10.0) as c:
        listed = c.get("/v1/vmc").json()
        assert [s["character"] for s in listed] == ["demo01"] and listed[0]["frames_sent"] > 40
        r = c.post("/v1/vmc", json={"host": "192.0.2.1", "port": 39539, "character": "demo02"})
        assert r.status_code == 422 and "not a loopback address" in r.text
        r = c.post("/v1/vmc", json={"port": 39539, "character": "nobody"})
        assert r.status_code == 404
        for s in listed:
            assert c.delete(f"/v1/vmc/{s['id']}").status_code == 204
        assert c.get("/v1/vmc").json() == []
        assert c.delete("/v1/vmc/vmc99").status_code == 404
    time.sleep(0.3)
    _receive(sock, 0.2)  # drain what was in flight
    assert _receive(sock, 0.5) == []


def test_bad_vmc_targets(capsys: pytest.CaptureFixture[str]) -> None:
    from posecast.cli import main

    for target, message in (
        ("nonsense", "expected HOST:PORT:CHARACTER"),
        ("127.0.0.1:port:demo01", "is not a number"),
        ("127.0.0.1:70000:demo01", "1..65535"),
        ("192.0.2.1:39539:demo01", "not a loopback address"),
    ):
        assert main(["serve", "--vmc", target]) == 2
        assert message in capsys.readouterr().err

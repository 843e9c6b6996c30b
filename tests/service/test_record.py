"""Recording against a real ``posecast serve``: the server's ``/v1/recordings`` and the client
CLI ``posecast record`` give BVH and USD files whose joint positions are the stream's."""

from __future__ import annotations

import asyncio
import subprocess
import sys
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from conftest import RunningServer

from posecast.engine.core.kinematics import fk_canonical, forward_kinematics
from posecast.engine.core.skeleton import CANONICAL
from posecast.formats.bvh import read_bvh
from posecast_client import connect

pytest.importorskip("pxr")


@pytest.fixture(scope="module")
def demo_server(serve) -> RunningServer:  # type: ignore[no-untyped-def]
    """A server with a demo crowd of 3 (one of them gesturing), no API keys."""
    return serve("--demo", "3")  # type: ignore[no-any-return]


async def _stream_frames(url: str, stop: asyncio.Event) -> dict[int, dict[str, Any]]:
    """Exact (f32) frames by frame number: ids, root and wxyz rotations."""
    out: dict[int, dict[str, Any]] = {}
    client = await connect(url)
    try:
        await client.subscribe("all", encoding="f32")
        async for fr in client.frames(timeout=10.0):
            d = fr.decoded
            out[d.frame_number] = {
                "ids": list(fr.ids),
                "root": d.root_positions.copy(),
                "rot": d.rotations_wxyz().copy(),
            }
            if stop.is_set():
                break
    finally:
        await client.close()
    return out


def _stream_positions(frames: dict[int, dict[str, Any]], numbers: list[int], cid: str) -> Any:
    root = np.stack([frames[n]["root"][frames[n]["ids"].index(cid)] for n in numbers])
    rot = np.stack([frames[n]["rot"][frames[n]["ids"].index(cid)] for n in numbers])
    return fk_canonical(root.astype(np.float64), rot.astype(np.float64))[1]


def test_server_recording_exports_the_stream(demo_server: RunningServer, tmp_path: Path) -> None:
    from posecast.formats.usd import world_positions_from_usd

    url = demo_server.url

    async def main() -> tuple[dict[str, Any], dict[int, dict[str, Any]], dict[str, bytes]]:
        stop = asyncio.Event()
        task = asyncio.create_task(_stream_frames(url, stop))
        await asyncio.sleep(0.5)
        async with httpx.AsyncClient(base_url=url, timeout=30.0) as c:
            r = await c.post(
                "/v1/recordings", json={"characters": ["demo01", "demo02"], "seconds": 1.0}
            )
            assert r.status_code == 202, r.text
            rec = r.json()
            assert r.headers["location"] == f"/v1/recordings/{rec['id']}"
            early = await c.get(f"/v1/recordings/{rec['id']}/export", params={"format": "usda"})
            assert early.status_code == 409
            assert early.json()["error"]["code"] == "recording_in_progress"
            done = (await c.get(f"/v1/recordings/{rec['id']}", params={"wait": 10})).json()
            files = {}
            for fmt, params in (
                ("usda", {}),
                ("usdc", {}),
                ("bvh", {"character": "demo02"}),
            ):
                r = await c.get(
                    f"/v1/recordings/{rec['id']}/export", params={"format": fmt, **params}
                )
                assert r.status_code == 200, r.text
                files[fmt] = r.content
            r = await c.get(f"/v1/recordings/{rec['id']}/export", params={"format": "bvh"})
            assert r.status_code == 400 and "BVH holds one skeleton" in r.text
        await asyncio.sleep(0.2)
        stop.set()
        return done, await task, files

    done, frames, files = asyncio.run(main())
    assert done["status"] == "done" and done["frames"] == 30 and done["fps"] == 30.0
    assert done["dropped_frames"] == 0 and done["characters"] == ["demo01", "demo02"]
    first = done["first_frame"]
    numbers = list(range(first, first + 30))
    assert all(n in frames for n in numbers), "the test's own subscriber missed frames"

    for fmt in ("usda", "usdc"):
        path = tmp_path / f"take.{fmt}"
        path.write_bytes(files[fmt])
        for cid in ("demo01", "demo02"):
            paths, usd_pos = world_positions_from_usd(path, f"/Recording/{cid}/Skel", [0, 29])
            want = _stream_positions(frames, [numbers[0], numbers[-1]], cid)
            joint = [p.rsplit("/", 1)[-1] for p in paths]
            cols = [i for i, n in enumerate(joint) if n in CANONICAL.index]
            order = [CANONICAL.index[joint[i]] for i in cols]
            err = np.abs(usd_pos[:, cols] - want[:, order]).max()
            assert err < 2e-5, (fmt, cid, err)

    bvh = tmp_path / "take.bvh"
    bvh.write_bytes(files["bvh"])
    m = read_bvh(bvh)
    assert m.names == list(CANONICAL.names) and m.num_frames == 30 and m.fps == 30.0
    _, pos = forward_kinematics(m.parents, m.positions, m.root_positions, m.rotations)
    want = _stream_positions(frames, numbers, "demo02")
    assert np.abs(pos - want).max() < 1e-4


def test_recording_errors(demo_server: RunningServer) -> None:
    url = demo_server.url
    with httpx.Client(base_url=url, timeout=10.0) as c:
        r = c.post("/v1/recordings", json={"characters": ["nobody"], "seconds": 1})
        assert r.status_code == 404 and r.json()["error"]["code"] == "unknown_character"
        r = c.post("/v1/recordings", json={"characters": "all", "seconds": 0})
        assert r.status_code == 422 and "seconds" in r.json()["error"]["message"]
        r = c.post("/v1/recordings", json={"characters": "all", "seconds": 1, "fps": 3})
        assert r.status_code == 422
        r = c.get("/v1/recordings/rec999")
        assert r.status_code == 404 and r.json()["error"]["code"] == "unknown_recording"
        r = c.post("/v1/recordings", json={"characters": "all", "seconds": 0.2})
        assert r.status_code == 202
        rid = r.json()["id"]
        assert c.get(f"/v1/recordings/{rid}", params={"wait": 5}).json()["status"] == "done"
        r = c.get(f"/v1/recordings/{rid}/export", params={"format": "fbx"})
        assert r.status_code == 422
        assert c.delete(f"/v1/recordings/{rid}").status_code == 204
        assert c.get(f"/v1/recordings/{rid}").status_code == 404


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "posecast.cli", "record", *args],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def test_record_cli_writes_bvh_and_usd(demo_server: RunningServer, tmp_path: Path) -> None:
    from pxr import Usd, UsdSkel

    url = demo_server.url
    out = tmp_path / "one.bvh"
    p = _cli("--url", url, "--character", "demo03", "--seconds", "0.5", "-o", str(out))
    assert p.returncode == 0, p.stderr
    assert "15 frames" in p.stdout
    m = read_bvh(out)
    assert m.num_frames == 15 and m.fps == 30.0 and m.names == list(CANONICAL.names)
    # standing on the floor, in metres: the root about 0.9 m up
    assert 0.7 < float(np.median(m.root_positions[:, 1])) < 1.1

    out = tmp_path / "crowd.usdc"
    p = _cli("--url", url, "--seconds", "0.5", "--divisor", "3", "-o", str(out))
    assert p.returncode == 0, p.stderr
    stage = Usd.Stage.Open(str(out))
    assert stage.GetTimeCodesPerSecond() == 10.0
    skels = sorted(str(q.GetPath()) for q in stage.Traverse() if q.IsA(UsdSkel.Skeleton))
    assert skels == [f"/Recording/demo0{i}/Skel" for i in (1, 2, 3)]


def test_record_cli_errors(
    demo_server: RunningServer, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from posecast.cli import main

    url = demo_server.url
    cases = [
        (["--seconds", "1", "-o", str(tmp_path / "x.fbx")], "suffix"),
        (["--seconds", "1", "-o", str(tmp_path / "x.bvh")], "exactly one --character"),
        (["--character", "ghost", "--seconds", "1", "-o", str(tmp_path / "g.usda")], "ghost"),
        (["--character", "demo01", "--seconds", "0", "-o", str(tmp_path / "z.bvh")], "--seconds"),
    ]
    for args, message in cases:
        assert main(["record", "--url", url, *args]) == 1
        assert message in capsys.readouterr().err
    assert not any(tmp_path.iterdir())

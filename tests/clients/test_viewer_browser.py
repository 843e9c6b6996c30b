"""The browser viewer in headless Chromium against a real ``posecast serve``.

The page (built by ``make web``) streams the demo crowd; the joint world positions it
computes (codec.js: q16 decoding and forward kinematics) match the server's own forward
kinematics (a Python subscriber asking for ``f32`` frames with world positions) within
1 mm, frame by frame; clicking a character selects it, a gesture button's BML gets its
ack and feedback in the log, the emotion disc sets the emotion on the server; three.js's
BVHLoader loads a BVH exported by ``/v1/recordings`` to the positions our BVH reader
gives; the BML box's speech and faceLexeme move the drawn face's mouth and brows. The
screenshots are left in ``test-artifacts/viewer.png`` and ``viewer-face.png``.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import subprocess
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from conftest import REPO_ROOT, RunningServer
from websockets.asyncio.client import connect as ws_connect

from posecast.engine.core.kinematics import forward_kinematics
from posecast.formats.bvh import read_bvh
from posecast.service.viewer import (
    DOCS_NOT_BUILT,
    NOT_BUILT,
    STATIC_DIR,
    install_docs,
    install_viewer,
    viewer_built,
)
from posecast_protocol import decode_frame, parse_server_message
from posecast_protocol.schema import CharacterTable

WEB = REPO_ROOT / "clients" / "web"
ARTIFACTS = REPO_ROOT / "test-artifacts"
CHROMIUM = "/usr/bin/chromium"


def _need(ok: bool, why: str) -> None:
    """Missing tools fail under CI (env CI set) and skip elsewhere."""
    if not ok:
        if os.environ.get("CI"):
            pytest.fail(why)
        pytest.skip(why)


@pytest.fixture(scope="module")
def built_viewer() -> Path:
    node = shutil.which("node")
    _need(node is not None, "node is required for the browser test")
    _need(
        (WEB / "node_modules" / "playwright-core").is_dir()
        and (WEB / "node_modules" / "three").is_dir(),
        "clients/web/node_modules is missing: run `make web` (npm ci)",
    )
    assert node is not None
    # build from the current sources (a few file copies, well under a second)
    subprocess.run([node, str(WEB / "build.mjs")], check=True, capture_output=True, timeout=60)
    assert viewer_built(STATIC_DIR)
    return STATIC_DIR


@pytest.fixture(scope="module")
def viewer_server(serve, built_viewer: Path) -> RunningServer:  # type: ignore[no-untyped-def]
    return serve("--demo", "6")  # type: ignore[no-any-return]


async def _server_frames(url: str, stop: asyncio.Event) -> dict[int, dict[str, Any]]:
    """Every frame of the stream in f32 with the server's world positions, by number."""
    out: dict[int, dict[str, Any]] = {}
    table = CharacterTable()
    ws_url = url.replace("http://", "ws://") + "/v1/stream"
    async with ws_connect(ws_url, max_size=None) as ws:
        await ws.send(json.dumps({"type": "subscribe", "encoding": "f32", "world_positions": True}))
        while not stop.is_set():
            try:
                data = await asyncio.wait_for(ws.recv(), 1.0)
            except TimeoutError:
                continue
            if isinstance(data, bytes) and data[:1] == b"P":
                fr = decode_frame(data)
                out[fr.frame_number] = {
                    "ids": table.ids(fr.char_indices),
                    "world": fr.world_positions,
                }
            else:
                msg = parse_server_message(data)
                if msg["type"] == "characters":
                    table.apply(msg)
    return out


def _run_page(options: dict[str, Any], script: str = "viewer.mjs") -> dict[str, Any]:
    proc = subprocess.run(
        ["node", str(WEB / "e2e" / script), json.dumps(options)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        cwd=WEB,
    )
    lines = proc.stdout.strip().splitlines()
    assert lines, f"the browser driver printed nothing:\n{proc.stderr[-3000:]}"
    report: dict[str, Any] = json.loads(lines[-1])
    assert report["ok"], report.get("error", "") + "\n" + proc.stderr[-2000:]
    return report


@pytest.mark.browser
def test_viewer_in_chromium(viewer_server: RunningServer, record_property: Any) -> None:
    _need(Path(CHROMIUM).is_file(), f"{CHROMIUM} is missing: apt-get install chromium")
    url = viewer_server.url
    ARTIFACTS.mkdir(exist_ok=True)
    shot = ARTIFACTS / "viewer.png"
    shot.unlink(missing_ok=True)
    with httpx.Client(base_url=url, timeout=30.0) as c:
        page = c.get("/")
        assert page.status_code == 200 and "importmap" in page.text
        three = c.get("/static/vendor/three/three.module.js")
        assert three.status_code == 200 and "javascript" in three.headers["content-type"]
        r = c.post("/v1/recordings", json={"characters": ["demo02"], "seconds": 1.0})
        assert r.status_code == 202, r.text
        rec = c.get(f"/v1/recordings/{r.json()['id']}", params={"wait": 10}).json()
        assert rec["status"] == "done", rec
        bvh_path = f"/v1/recordings/{rec['id']}/export?format=bvh&character=demo02"
        bvh_text = c.get(bvh_path).text

    async def main() -> tuple[dict[str, Any], dict[int, dict[str, Any]]]:
        stop = asyncio.Event()
        task = asyncio.create_task(_server_frames(url, stop))
        await asyncio.sleep(0.3)
        report = await asyncio.to_thread(
            _run_page,
            {
                "url": url + "/",
                "screenshot": str(shot),
                "faceShot": str(ARTIFACTS / "viewer-face.png"),
                "character": "demo03",
                "lexeme": "wave",
                "bvh": bvh_path,
                "bvhFrames": [0, 14, 29],
            },
        )
        stop.set()
        return report, await task

    report, frames = asyncio.run(main())
    errors = [m for m in report["console"] if "GL Driver Message" not in m]
    assert not errors, errors

    # 1. joint world positions computed in the page = the server's forward kinematics
    worst = 0.0
    for snap in report["snapshots"]:
        server = frames.get(snap["frameNumber"])
        assert server is not None, f"frame {snap['frameNumber']} not seen by the test"
        j = snap["joints"]
        page_pos = np.array(snap["positions"]).reshape(len(snap["ids"]), j, 3)
        assert sorted(snap["ids"]) == sorted(i for i in server["ids"] if i is not None)
        rows = [server["ids"].index(i) for i in snap["ids"]]
        err = np.linalg.norm(page_pos - server["world"][rows], axis=-1)
        worst = max(worst, float(err.max()))
    record_property("page_vs_server_fk_max_mm", round(1000 * worst, 4))
    assert worst < 1e-3, f"page FK differs from the server's by {1000 * worst:.3f} mm"

    # 2. picking, gesture feedback in the log, emotion set through the disc
    assert report["steps"]["picked"]["selected"] == "demo03"
    log = [e["text"] for e in report["log"]]
    assert any("web1 gesture wave" in t for t in log)
    assert any("block web1 accepted" in t for t in log)
    for fb in (
        "blockProgress web1:start",
        "syncPointProgress web1:b1:stroke",
        "blockProgress web1:end",
    ):
        assert any(fb in t for t in log), (fb, log)
    order = [next(i for i, t in enumerate(log) if s in t) for s in ("web1:start", "web1:end")]
    assert order[0] < order[1]
    ev, act = report["emotion"]
    assert abs(ev - 0.7) < 0.02 and abs(act - 0.5) < 0.02
    with httpx.Client(base_url=url) as c:
        emo = c.get("/v1/characters/demo03").json()["emotion"]
    assert abs(emo["evaluation"] - ev) < 1e-6 and abs(emo["activation"] - act) < 1e-6

    # 3. three.js's BVHLoader reads our BVH export to the positions our reader gives
    bvh_file = ARTIFACTS / "viewer-demo02.bvh"
    bvh_file.write_text(bvh_text)
    m = read_bvh(bvh_file)
    _, pos = forward_kinematics(m.parents, m.positions, m.root_positions, m.rotations)
    b = report["bvh"]
    assert b["names"] == m.names and b["keyframes"] == m.num_frames == 30
    three_pos = np.array(b["positions"])
    bvh_err = float(np.abs(three_pos - pos[b["frames"]]).max())
    record_property("bvhloader_vs_ours_max_mm", round(1000 * bvh_err, 5))
    assert bvh_err < 1e-3

    # 4. the screenshot
    png = shot.read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    record_property("page_stats", report["stats"])

    # 5. the BML box's speech and faceLexeme: the drawn face speaks and raises its brows
    faces = report["faces"]
    assert len(faces) >= 8  # sampled in the page; software WebGL on a busy machine is slow
    assert max(f["jawOpen"] for f in faces) > 0.25
    assert max(f["brow"] for f in faces) > 0.4
    assert report.get("faceShot") and Path(report["faceShot"]).read_bytes()[:4] == b"\x89PNG"


@pytest.mark.browser
def test_api_docs_render_with_the_network_cut_off(viewer_server: RunningServer) -> None:
    _need(Path(CHROMIUM).is_file(), f"{CHROMIUM} is missing: apt-get install chromium")
    ARTIFACTS.mkdir(exist_ok=True)
    shot = ARTIFACTS / "docs.png"
    report = _run_page({"url": viewer_server.url + "/docs", "screenshot": str(shot)}, "docs.mjs")
    assert report["blocked"] == [], report["blocked"]  # nothing outside the server was asked for
    assert "/static/vendor/swagger-ui/swagger-ui-bundle.js" in report["requests"]
    assert "/openapi.json" in report["requests"]
    assert report["title"].startswith("posecast")
    assert "/v1/characters" in report["operations"] and "/v1/health" in report["operations"]
    assert not report["console"], report["console"]
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_docs_explain_a_missing_build(tmp_path: Path) -> None:
    from fastapi import FastAPI

    app = FastAPI(docs_url=None)
    install_docs(app, tmp_path)

    async def get() -> httpx.Response:
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://viewer") as c:
            return await c.get("/docs")

    r = asyncio.run(get())
    assert r.status_code == 503
    assert "make web" in r.text and str(tmp_path) in r.text
    assert DOCS_NOT_BUILT.split("\n")[0] in r.text


def test_root_explains_a_missing_build(tmp_path: Path) -> None:
    from fastapi import FastAPI

    app = FastAPI()
    install_viewer(app, tmp_path)

    async def get() -> httpx.Response:
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://viewer") as c:
            return await c.get("/")

    r = asyncio.run(get())
    assert r.status_code == 503
    assert "make web" in r.text and str(tmp_path) in r.text
    assert NOT_BUILT.split("\n")[0] in r.text

"""The browser viewer in headless Chromium against a real ``posecast serve``.

The page (built by ``make web``) streams the demo crowd; the joint world positions it
computes (codec.js: q16 decoding and forward kinematics) match the server's own forward
kinematics (a Python subscriber asking for ``f32`` frames with world positions) within
1 mm, frame by frame; clicking a character selects it, a gesture button's BML gets its
ack and feedback in the log, the emotion disc sets the emotion on the server; three.js's
BVHLoader loads a BVH exported by ``/v1/recordings`` to the positions our BVH reader
gives; the BML box's speech and faceLexeme move the drawn face's mouth and brows. The
screenshots are left in ``test-artifacts/viewer.png`` and ``viewer-face.png``.

The control room (``e2e/controlroom.mjs``): on a server with API keys the page asks for a
key, refuses a wrong one, disables with their reasons what a stream-only key may not do,
takes an admin key once from the URL and removes it; a character added by clicking the
floor stands where the click was; an edit and a delete reach the server; a recording made
and stopped from the page downloads as a BVH our reader parses and as USD; a gesture's
sync points are drawn on the timeline at the ticks its feedback reports; labels never
overlap and every ring is inside the view; an unreachable server gets a banner; 1,000
characters keep the page drawing with level of detail (figures in ``test-artifacts``).
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import shutil
import socket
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


def _run_page(
    options: dict[str, Any], script: str = "viewer.mjs", timeout: float = 120.0
) -> dict[str, Any]:
    proc = subprocess.run(
        ["node", str(WEB / "e2e" / script), json.dumps(options)],
        capture_output=True,
        text=True,
        timeout=timeout,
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


# ------------------------------------------------------------------------ the control room
ADMIN_KEY = "admin-key-of-the-browser-test"
VIEW_KEY = "stream-key-of-the-browser-test"


@pytest.fixture(scope="module")
def keyed_server(serve, built_viewer: Path) -> RunningServer:  # type: ignore[no-untyped-def]
    # the default demo crowd (12 in two rows: its back row's labels used to collide)
    return serve(  # type: ignore[no-any-return]
        "--demo", "--api-key", f"{ADMIN_KEY}=admin", "--api-key", f"{VIEW_KEY}=stream"
    )


def _inside(box: dict[str, float], stage: dict[str, float]) -> bool:
    return (
        box["left"] >= stage["left"]
        and box["right"] <= stage["right"]
        and box["top"] >= stage["top"]
        and box["bottom"] <= stage["bottom"]
    )


def _no_page_errors(report: dict[str, Any], allowed: tuple[str, ...] = ()) -> None:
    errors = [
        m
        for m in report["console"]
        if "GL Driver Message" not in m and not any(a in m for a in allowed)
    ]
    assert not errors, errors


@pytest.mark.browser
def test_control_room_with_keys(keyed_server: RunningServer, record_property: Any) -> None:
    _need(Path(CHROMIUM).is_file(), f"{CHROMIUM} is missing: apt-get install chromium")
    ARTIFACTS.mkdir(exist_ok=True)
    url = keyed_server.url
    floor = {"x": 2.0, "z": 1.8}
    r = _run_page(
        {
            "scenario": "keys",
            "url": url + "/",
            "streamKey": VIEW_KEY,
            "adminKey": ADMIN_KEY,
            "wrongKey": "not-a-key",
            "floor": floor,
            "gestureCharacter": "demo03",
            "deleteCharacter": "demo06",
            "artifacts": str(ARTIFACTS),
            "timeoutMs": 60000,
        },
        "controlroom.mjs",
        timeout=500.0,
    )
    # The page's first look-ups without a key, and with the wrong one, are answered 401
    # (that is how it knows); a timeline poll of the deleted character in flight while it
    # was deleted may be answered 404. Nothing else fails.
    _no_page_errors(r, ("status of 401", "status of 404"))
    for h in r["http"]:
        assert (h["status"], h["url"]) in {
            (401, f"{url}/v1/whoami"), (404, f"{url}/v1/characters/demo06/timeline")
        }, h  # fmt: skip
    assert sum(h["status"] == 401 for h in r["http"]) == 2
    steps = r["steps"]
    assert "needs an API key" in steps["prompted"]["text"]
    assert "not known to this server" in steps["wrong key"]["error"]

    # 1. a stream-only key: stored for the session only, never in the URL; what it may not
    # do is disabled with the scope it needs; no control socket retried in a loop
    sk = r["streamKey"]
    assert "key" not in sk["url"].split("?", 1)[-1] and VIEW_KEY not in sk["url"]
    assert sk["stored"] == VIEW_KEY
    assert sk["access"]["scopes"] == ["stream"] and sk["access"]["keysRequired"]
    for name, scope in (("gesture", "control"), ("bml", "control"), ("record", "control"),
                        ("add", "admin"), ("edit", "admin")):  # fmt: skip
        gate = sk["gates"][name]
        assert gate["disabled"], name
        assert f"scope '{scope}'" in gate["title"] and "this key has: stream" in gate["title"]
    assert sk["gates"]["disc"]["denied"] and "scope 'control'" in sk["gates"]["disc"]["title"]
    assert sk["controlStatus"] == "off"
    assert not [e for e in sk["log"] if "forbidden" in e["text"]]

    # 2. an admin key given once in the URL: kept, and the URL rewritten without it
    ak = r["adminKey"]
    assert ADMIN_KEY not in ak["url"] and "key=" not in ak["url"]
    assert ak["stored"] == ADMIN_KEY
    assert ak["access"]["scopes"] == ["stream", "control", "admin"]
    assert ak["controlStatus"] == "open"

    # 3. the layout: no two labels overlap, every ring is inside the view (also after a
    # zoom and Reset view)
    for lay in (r["layout"], r["reset"]):
        assert lay["overlaps"] == []
        assert lay["labels"] >= 10
        outside = [b["id"] for b in lay["rings"] if not _inside(b, lay["stage"])]
        assert outside == [], outside

    # 4. a character added by clicking the floor stands where the click was
    c = r["created"]
    assert abs(c["form"]["x"] - floor["x"]) < 0.05 and abs(c["form"]["z"] - floor["z"]) < 0.05
    headers = {"Authorization": f"Bearer {ADMIN_KEY}"}
    with httpx.Client(base_url=url, headers=headers, timeout=30.0) as http:
        zoe = http.get(f"/v1/characters/{c['id']}").json()
        assert zoe["name"] == "Zoe B"  # then renamed
        assert zoe["position"] == [c["form"]["x"], 0.0, c["form"]["z"]]
        assert abs(zoe["heading"] - (-np.pi / 4)) < 1e-6  # edited from 90 to -45 degrees
        assert zoe["lod"] == 1
        assert zoe["profile"]["name"] == "calm" and zoe["profile"]["supplemental_rate"] == 0.5
        assert c["editForm"] == {
            "name": "Zoe", "heading": "90", "preset": "calm", "lod": "1", "supplemental": "0.5"
        }  # fmt: skip
        root = c["root"]
        offset = math.hypot(root["x"] - floor["x"], root["z"] - floor["z"])
        record_property("placed_root_offset_m", round(offset, 3))
        assert offset < 0.3  # the hips sway over the placement
        # 5. deleted from the page
        assert http.get("/v1/characters/demo06").status_code == 404
        # 6. the recordings: one to its end, one stopped early
        recs = {x["id"]: x for x in http.get("/v1/recordings").json()}
        block = http.get("/v1/characters/demo03/bml/web1").json()
    take = recs[r["recording"]["take"]]
    assert take["status"] == "done" and take["frames"] == 45 and not take["stopped"]
    stopped = [x for x in recs.values() if x["stopped"]]
    assert len(stopped) == 1 and stopped[0]["status"] == "done"
    assert 0 < stopped[0]["frames"] < 60 * 30
    assert any("stopped after" in t for t in r["recording"]["stopped"])
    bvh = read_bvh(r["recording"]["bvh"]["path"])
    assert bvh.num_frames == 45 and len(bvh.names) == 25
    assert r["recording"]["bvh"]["name"] == f"{take['id']}-{c['id']}.bvh"
    usd = Path(r["recording"]["usd"]["path"]).read_text()
    assert usd.startswith("#usda") and "SkelAnimation" in usd

    # 7. the gesture's sync points on the timeline at the ticks the feedback reports
    tl = r["timeline"]
    fb = {f["id"]: f["tick"] for f in tl["feedback"] if f["kind"] == "syncPointProgress"}
    assert fb, tl["feedback"]
    rest = {f["id"]: f["tick"] for f in block["feedback"] if f["feedback"] == "syncPointProgress"}
    assert rest == fb  # the control socket's feedback = the REST record of the block
    marks = tl["marks"]
    reached = {f"web1:{m['behavior']}:{m['sync']}": m for m in marks if m["kind"] == "reached"}
    assert set(reached) == set(fb)
    box = tl["canvas"]
    for sync_id, tick in fb.items():
        m = reached[sync_id]
        assert m["tick"] == tick, (sync_id, m, tick)
        assert abs(m["x"] - m["xOf"]) < 0.5 and 0 <= m["x"] <= box["right"] - box["left"]
    predicted = [m for m in tl["marks"] if m["kind"] == "predicted"]
    assert {f"web1:{m['behavior']}:{m['sync']}" for m in predicted} >= set(fb)
    assert [(b["id"], b["what"]) for b in tl["block"]["behaviors"]] == [("b1", "wave")]
    starts = [f["tick"] for f in tl["feedback"] if f["kind"] == "blockProgress"]
    assert tl["block"]["started_tick"] == min(starts) and tl["block"]["ended_tick"] == max(starts)
    # predicted and reached agree within the realizer's tick rounding of its plan
    for b in tl["block"]["behaviors"]:
        for sp in b["sync_points"]:
            assert sp["reached_tick"] is not None and sp["predicted_tick"] is not None
            assert abs(sp["reached_tick"] - sp["predicted_tick"]) <= 1, sp
    assert tl["motion"] and tl["now"]["phase"] in ("rest", "shift", "supplemental")
    assert tl["emotion"] > 10

    # 8. follow selected: the camera's target went to the character
    f = r["follow"]
    assert math.hypot(f["target"][0] - f["root"]["x"], f["target"][2] - f["root"]["z"]) < 0.3
    for name in ("prompt", "streamKey", "crowd", "placing", "recording", "timeline"):
        assert Path(r["shots"][name]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name


@pytest.mark.browser
def test_unreachable_server_says_so(built_viewer: Path) -> None:
    _need(Path(CHROMIUM).is_file(), f"{CHROMIUM} is missing: apt-get install chromium")
    ARTIFACTS.mkdir(exist_ok=True)
    with socket.socket() as s:  # a port where nothing listens
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    r = _run_page(
        {
            "scenario": "unreachable",
            "url": f"http://127.0.0.1:{port}/",
            "static": str(built_viewer),
            "artifacts": str(ARTIFACTS),
        },
        "controlroom.mjs",
    )
    assert "cannot be reached" in r["banner"] and f"127.0.0.1:{port}" in r["banner"]
    assert r["status"] == "unreachable"
    assert Path(r["shots"]["unreachable"]).is_file()


@pytest.mark.browser
def test_a_thousand_characters(serve, built_viewer: Path, record_property: Any) -> None:  # type: ignore[no-untyped-def]
    _need(Path(CHROMIUM).is_file(), f"{CHROMIUM} is missing: apt-get install chromium")
    ARTIFACTS.mkdir(exist_ok=True)
    srv = serve("--demo", "1000")
    r = _run_page(
        {"scenario": "crowd", "url": srv.url + "/", "artifacts": str(ARTIFACTS), "seconds": 8,
         "timeoutMs": 120000},
        "controlroom.mjs",
        timeout=400.0,
    )  # fmt: skip
    srv.stop()
    _no_page_errors(r)
    perf = r["perf"]
    record_property("thousand_render_fps", round(perf["renderFps"], 2))
    record_property("thousand_stream_fps", round(perf["streamFps"], 2))
    record_property("thousand_js_ms_median", perf["jsMedianMs"])
    record_property("thousand_js_ms_p90", perf["jsP90Ms"])
    record_property("thousand_lod", perf["lod"])
    assert perf["count"] == 1000
    lod = perf["lod"]
    assert lod["near"] <= 40 and lod["near"] + lod["far"] + lod["hidden"] == 1000
    assert lod["far"] >= 500  # the framed crowd is mostly drawn as lines
    assert perf["drawCalls"] <= 20  # one per kind of part, whatever the crowd's size
    assert perf["frames"] >= 4 and perf["renderFps"] > 0.4
    # what the page itself spends per frame (the rest is SwiftShader's rasterizing on a CPU)
    assert perf["jsMedianMs"] < 60, perf
    assert r["layout"]["overlaps"] == [] and r["layout"]["labels"] > 10
    assert r["farPick"]["selected"] == r["farPick"]["id"], r["farPick"]


@pytest.mark.browser
def test_the_page_carries_on_when_the_server_is_back(serve, built_viewer: Path) -> None:  # type: ignore[no-untyped-def]
    _need(Path(CHROMIUM).is_file(), f"{CHROMIUM} is missing: apt-get install chromium")
    ARTIFACTS.mkdir(exist_ok=True)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    flags = ("--demo", "3", "--port", str(port), "--stream-port", "-1")
    first = serve(*flags)
    url = first.url
    opts = {"scenario": "recovery", "url": url + "/", "artifacts": str(ARTIFACTS)}
    proc = subprocess.Popen(
        ["node", str(WEB / "e2e" / "controlroom.mjs"), json.dumps(opts)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=WEB,
    )
    assert proc.stdin is not None and proc.stdout is not None
    try:
        events = []
        for answer in ("stop", "start"):
            line = proc.stdout.readline()
            assert line, proc.stderr.read() if proc.stderr else ""
            events.append(json.loads(line))
            if "event" not in events[-1]:
                break  # the report: it failed
            if answer == "stop":
                first.stop()
            else:
                second = serve(*flags)
                assert second.url == url
            proc.stdin.write(answer + "\n")
            proc.stdin.flush()
        out, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
    report = json.loads((out.strip().splitlines() or [events[-1]])[-1] if out else "{}")
    assert [e.get("event") for e in events] == ["streaming", "banner"], (events, err[-2000:])
    assert report["ok"], report.get("error")
    assert (
        "cannot be reached" in report["down"]["banner"]
        and report["down"]["status"] == "unreachable"
    )
    up = report["up"]
    assert up["banner"] is True and up["status"] == "streaming"
    assert up["selected"] == up["before"]["selected"]
    assert up["controlStatus"] == "open"

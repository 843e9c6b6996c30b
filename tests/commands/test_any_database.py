"""Every database ``posecast db build`` writes runs: ``simulate`` and ``serve`` on databases
built from one folder, one file, one clip, supplemental idles only, gestures only, USD
input and the whole real collection (issue 14, point 3: a database of one's own recordings
used to crash the crowd when it had no emotional styles)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from posecast.cli import main
from posecast.engine.database.motiondb import ClipKind
from posecast.engine.idle.crowd import Crowd
from posecast.formats.bvh import read_bvh
from posecast.formats.database import load_database

ACCAD = "accad-female1"

#: name -> (sources relative to ../shared/mocap, what the database lacks)
SHAPES: dict[str, tuple[tuple[str, ...], str]] = {
    "folder": (("reactidle/acted",), "no styles, gestures or supplementals"),
    "file": (("reactidle/genuine/003_genuine.bvh",), "one resting posture, no transitions"),
    "clip": ((f"{ACCAD}/Female1_A01_Stand.bvh",), "a single REST clip"),
    "supplemental": ((f"{ACCAD}/Female1_A04_Look.bvh",), "supplemental idles only"),
    "gestures": ((f"{ACCAD}/Female1_D3_ConversationGestures.bvh",), "gestures only"),
    "usd": (("usd:reactidle/genuine/007_genuine.bvh",), "a USD recording"),
}


def _build(mocap: Path, out_dir: Path, name: str) -> Path:
    sources = []
    for s in SHAPES[name][0]:
        if s.startswith("usd:"):
            from posecast.formats.usd import bvh_animation, write_usd

            own = out_dir / f"{name}-sources"
            own.mkdir(exist_ok=True)
            anim = bvh_animation(read_bvh(mocap / s[4:]))
            write_usd(own / "idle.usdc", [anim], meters_per_unit=0.01, up_axis="Z")
            sources.append(str(own))
        else:
            sources.append(str(mocap / s))
    out = out_dir / f"{name}.db"
    args = ["db", "build", *sources, "-o", str(out), "--no-progress", "--workers", "1"]
    assert main(args) == 0
    return out


@pytest.fixture(scope="module")
def shapes(mocap_dir: Path, mocap_db: Path, tmp_path_factory: pytest.TempPathFactory
           ) -> dict[str, Path]:  # fmt: skip
    out = tmp_path_factory.mktemp("shapes")
    built = {name: _build(mocap_dir, out, name) for name in SHAPES}
    built["real"] = mocap_db
    return built


def test_the_shapes_are_what_they_claim(shapes: dict[str, Path]) -> None:
    def kinds(name: str) -> dict[str, int]:
        k = np.asarray(load_database(shapes[name]).clip_kind)
        return {c.name.lower(): int((k == int(c)).sum()) for c in ClipKind}

    folder = kinds("folder")
    assert folder["transition"] > 10 and folder["gesture"] == folder["supplemental"] == 0
    assert not any(load_database(shapes["folder"]).clip_styles)
    file = load_database(shapes["file"])
    assert kinds("file")["transition"] == 0 and len(set(np.asarray(file.clip_from))) == 1
    assert kinds("clip") == {**{k: 0 for k in kinds("clip")}, "rest": 1}
    sup = kinds("supplemental")
    assert sup["supplemental"] > 0 and sup["rest"] == sup["transition"] == 0
    ges = kinds("gestures")
    assert ges["gesture"] > 0 and ges["rest"] == ges["transition"] == ges["supplemental"] == 0
    assert set(load_database(shapes["usd"]).clip_sources) == {"idle.usdc"}


@pytest.mark.parametrize("name", [*SHAPES, "real"])
@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_every_shape_simulates(shapes: dict[str, Path], name: str, backend: str) -> None:
    """A crowd of three lives for 40 s at three emotions: finite poses, on the floor,
    moving (posture noise at least), no decision ever fails."""
    db = load_database(shapes[name])
    crowd = Crowd(db, tick_rate=24.0, backend=backend, record_events=True)
    for i, emo in enumerate([(0.0, -0.8), (0.0, 0.0), (0.3, 0.8)]):
        crowd.add(i, emotion=emo, position=(1.5 * i, 0.0, 0.0))
    first = None
    for t in range(1, 40 * 24 + 1):
        p = crowd.step(t)
        assert np.isfinite(p.rotations).all() and np.isfinite(p.root_pos).all()
        if first is None:
            first = p.rotations.copy()
    assert first is not None
    assert np.abs(p.rotations - first).max() > 0.005
    feet_y = p.feet[:, :, 1]
    assert (feet_y > -0.05).all() and (feet_y < 0.3).all()
    assert any(e.kind == "rest" for e in crowd.events)


@pytest.mark.parametrize("name", [*SHAPES, "real"])
def test_every_shape_runs_the_simulate_command(
    shapes: dict[str, Path], name: str, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["simulate", "--database", str(shapes[name]), "--characters", "2", "--seconds",
            "20", "--json"]  # fmt: skip
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["characters"] == 2


def _wait_done(c: httpx.Client, cid: str, block: str) -> dict[str, Any]:
    status = c.get(f"/v1/characters/{cid}/bml/{block}", params={"wait": 20}).json()
    assert status["done"] is True, status
    return status  # type: ignore[no-any-return]


def test_every_shape_serves(serve: Any, shapes: dict[str, Path]) -> None:
    """``posecast serve --database FILE --demo 3`` for every shape (all servers start
    together): the tick advances, a gesture (from the database or the procedural lexicon)
    and a head nod run to their end, and the log holds no error."""
    servers = {name: serve("--database", str(path), "--demo", "3") for name, path in shapes.items()}
    for name, srv in servers.items():
        with httpx.Client(base_url=srv.url, timeout=30.0) as c:
            h0 = c.get("/v1/health").json()
            assert h0["status"] == "ok" and h0["characters"] == 3, (name, h0)
            lexemes = set(c.get("/v1/lexicon").json()["lexemes"])
            lexeme = "conversation" if "conversation" in lexemes else "beat"
            block = {"id": f"g-{name}", "behaviors": [
                {"type": "gesture", "id": "g1", "lexeme": lexeme},
                {"type": "head", "id": "h1", "lexeme": "NOD", "start": "g1:end"},
            ]}  # fmt: skip
            r = c.post("/v1/characters/demo01/bml", json=block)
            assert r.status_code == 202, (name, r.text)
            _wait_done(c, "demo01", f"g-{name}")
            time.sleep(0.5)
            h1 = c.get("/v1/health").json()
            assert h1["tick"] > h0["tick"], name
        log = srv.log()
        assert "Traceback" not in log and "ERROR" not in log, (name, log[-2000:])

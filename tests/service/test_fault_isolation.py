"""Issue 17, finding 2: one character that goes bad (here made non-finite on purpose, since
no request can do it any more) is reset with a warning and a metric while every other
character keeps streaming; ticks that fail are counted and make ``/v1/health`` say
``degraded`` with the reason, and the crowd streams again when they stop failing.

The server runs in this process (uvicorn, real sockets) so that the test can reach into
its engine to break it."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from posecast.service import state as state_module
from posecast.service.runner import build_server
from posecast.service.settings import Settings
from posecast_client import connect

pytestmark = pytest.mark.server


def _metric(text: str, name: str) -> float:
    total = 0.0
    for line in text.splitlines():
        if line.startswith(name) and line[len(name)] in " {":
            total += float(line.rsplit(" ", 1)[1])
    return total


async def _frames_for(client: Any, seconds: float) -> list[Any]:
    out = []
    t_end = time.monotonic() + seconds
    async for fr in client.frames(timeout=5.0):
        out.append(fr)
        if time.monotonic() > t_end:
            break
    return out


def test_a_broken_character_is_reset_and_failing_ticks_degrade_health(
    starter_db_file: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(state_module, "FAULT_WINDOW", 2.0)  # degraded for 2 s after a fault
    settings = Settings(port=0, stream_port=-1, database=starter_db_file, state=False,
                        log_level="warning")  # fmt: skip

    async def run() -> None:
        server, sock = build_server(settings)
        task = asyncio.create_task(server.serve(sockets=[sock]))
        while not server.started:
            await asyncio.sleep(0.05)
        url = f"http://127.0.0.1:{sock.getsockname()[1]}"
        st = server.posecast_app.state.posecast
        http = httpx.AsyncClient(base_url=url, timeout=10.0)
        try:
            for i in range(6):
                r = await http.post("/v1/characters", json={"id": f"c{i}",
                                    "position": [i * 1.0, 0.0, 0.0]})  # fmt: skip
                assert r.status_code == 201
            client = await connect(url)
            await client.subscribe("all", encoding="q16")
            await _frames_for(client, 0.5)
            assert (await http.get("/v1/health")).json()["status"] == "ok"

            # one character's state goes bad between two ticks
            def poison(sim: Any) -> None:
                sim.crowd.position[sim.get("c2").slot] = np.nan
                sim.crowd.cur.clip[sim.get("c2").slot] = 10**9  # would read outside the db

            await st.host.call(poison)
            frames = await _frames_for(client, 1.0)
            assert len(frames) >= 20  # the stream went on (30 Hz)
            invalid = [(f.frame_number, [i for i, v in zip(f.ids, f.decoded.valid,
                        strict=True) if not v]) for f in frames]  # fmt: skip
            assert all(set(bad) <= {"c2"} for _, bad in invalid)
            assert sum(1 for _, bad in invalid if bad) <= 1  # invalid for one tick at most
            last = frames[-1].decoded
            assert last.valid.all() and np.isfinite(last.root_positions).all()
            warn = [w for w in client.warnings if w.get("code") == "character_reset"]
            assert warn and warn[0]["character"] == "c2", list(client.warnings)
            h = (await http.get("/v1/health")).json()
            assert h["status"] == "degraded", h
            assert any("c2" in r for r in h["reasons"]), h
            m = (await http.get("/metrics")).text
            assert _metric(m, "posecast_characters_isolated_total") >= 1

            # then the engine step itself fails, every tick, for a second
            crowd = st.sim.crowd
            real_step = crowd.step

            def broken(*a: Any, **k: Any) -> Any:
                raise RuntimeError("injected step failure")

            monkeypatch.setattr(crowd, "step", broken)
            await asyncio.sleep(1.0)
            h = (await http.get("/v1/health")).json()
            assert h["status"] == "degraded"
            assert any("injected step failure" in r for r in h["reasons"]), h
            failed = _metric((await http.get("/metrics")).text, "posecast_ticks_failed_total")
            assert failed >= 15
            monkeypatch.setattr(crowd, "step", real_step)
            frames = await _frames_for(client, 0.5)
            assert len(frames) >= 10
            await asyncio.sleep(2.5)
            h = (await http.get("/v1/health")).json()
            assert h["status"] == "ok" and h["reasons"] == [], h
            await client.close()
        finally:
            await http.aclose()
            server.should_exit = True
            await task
            sock.close()

    asyncio.run(run())

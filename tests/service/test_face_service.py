"""The face over a real server: a dialogue manager's speech and faceLexeme move the mouth and
brows in the stream's face channel, and ``GET /v1/characters/{id}`` shows the weights."""

from __future__ import annotations

import asyncio
import time
import uuid
from typing import Any

import httpx
import numpy as np
from conftest import ADMIN_KEY, STREAM_KEY, RunningServer

from posecast_client import connect
from posecast_protocol.face import ARKIT_NAMES

NS = "http://www.bml-initiative.org/bml/bml-1.0"
J = {n: i for i, n in enumerate(ARKIT_NAMES)}


def test_speech_and_face_lexeme_reach_the_stream(service: RunningServer) -> None:
    url = service.url
    cid = f"face{uuid.uuid4().hex[:6]}"
    h = {"Authorization": f"Bearer {ADMIN_KEY}"}
    with httpx.Client(base_url=url, headers=h, timeout=20.0) as c:
        assert c.post("/v1/characters", json={"id": cid}).status_code == 201

    async def run() -> tuple[list[Any], list[Any], dict[str, Any]]:
        client = await connect(url, STREAM_KEY)
        both, alone = [], []
        try:
            await client.subscribe([cid], encoding="f32", channels=("body", "face"))
            await client.subscribe([cid], channels=["face"])
            xml = (f'<bml xmlns="{NS}" id="talk1" characterId="{cid}"><speech id="s1">'
                   '<text>Hello there, <sync id="w1"/>how are you today?</text></speech>'
                   '<faceLexeme id="f1" lexeme="RAISE_BROWS" amount="0.9" stroke="s1:w1"/>'
                   '</bml>')  # fmt: skip
            async with httpx.AsyncClient(base_url=url, headers=h, timeout=20.0) as hc:
                r = await hc.post(f"/v1/characters/{cid}/bml", content=xml,
                                  headers={"Content-Type": "application/xml"})  # fmt: skip
                assert r.status_code in (200, 202), r.text
            t_end = time.monotonic() + 3.5
            async for f in client.frames(timeout=8.0):
                (both if f.subscription == 0 else alone).append(f)
                if time.monotonic() > t_end:
                    break
            async with httpx.AsyncClient(base_url=url, headers=h, timeout=20.0) as hc:
                pub = (await hc.get(f"/v1/characters/{cid}")).json()
        finally:
            await client.close()
        return both, alone, pub

    both, alone, pub = asyncio.run(run())
    with httpx.Client(base_url=url, headers=h, timeout=20.0) as c:
        c.delete(f"/v1/characters/{cid}")
    assert len(both) > 30 and len(alone) > 30
    w = np.stack([f.face_weights[0] for f in both])
    assert both[0].rotations.shape == (1, 25, 4)
    assert w[:, J["jawOpen"]].max() > 0.25  # the mouth speaks
    assert w[:, J["browOuterUpLeft"]].max() > 0.5  # the brows rise at the stroke
    assert all(not f.decoded.body and f.face_weights is not None for f in alone)
    assert set(pub["face"]["weights"]) == set(ARKIT_NAMES)
    assert len(pub["face"]["eyes"]) == 2

"""The timeline of the motion program (``service.timeline``): the engine's decisions and
the realizer's BML feedback kept per character, bounded, and what
``GET /v1/characters/{id}/timeline``, ``GET /v1/whoami``, ``GET /v1/profiles`` and
``POST /v1/recordings/{id}/stop`` answer on a real server.

The engine-side checks run the real simulation and realizer on the starter database: the
decisions recorded must be the motion program's own (each rest ends exactly when the
next clip starts, postures chain), and the sync points on the timeline must be those the
feedback reported, at the same ticks.
"""

from __future__ import annotations

import itertools
import math
import time
from typing import Any

import httpx
import numpy as np
import pytest
from conftest import ADMIN_KEY, CONTROL_KEY, STREAM_KEY, RunningServer

from posecast.engine.gesture.realizer import PredictionEvent, Realizer, SyncEvent
from posecast.engine.idle.profile import PRESETS
from posecast.engine.simulation import Simulation
from posecast.formats.bml import parse_bml_json
from posecast.service.host import CharacterSpec, EngineHost
from posecast.service.timeline import MAX_BLOCKS, MAX_DECISIONS, Timeline

RATE = 30.0


class Rig:
    """A simulation with the realizer, an engine host and a timeline, stepped by hand."""

    def __init__(self, db: Any, n: int = 4) -> None:
        self.sim = Simulation(db, tick_rate=RATE, seed=3)
        self.realizer = Realizer(self.sim)
        self.sim.layers.append(self.realizer)
        self.host = EngineHost(self.sim)
        self.timeline = Timeline(db, RATE)
        self.sim.record_decisions = True
        self.host.emotion_every = self.timeline.emotion_every
        self.events: list[Any] = []
        for i in range(n):
            self.add(f"c{i}", PRESETS[list(PRESETS)[i % len(PRESETS)]])

    def add(self, cid: str, profile: Any = None) -> None:
        self.host._add(self.sim, CharacterSpec(cid, cid, profile or PRESETS["restless"]))

    def step(self, ticks: int) -> None:
        for _ in range(ticks):
            out = self.host.step(0.0)
            self.events += out.events
            self.timeline.record(out, self.host.table_entries if out.table_delta else None)


def test_decisions_are_the_motion_programs(starter_db: Any) -> None:
    rig = Rig(starter_db, 4)
    rig.step(int(40 * RATE))
    for cid in ("c0", "c1", "c2", "c3"):
        v = rig.timeline.view(cid)
        m = v["motion"]
        assert len(m) >= 6, cid
        kinds = [x["kind"] for x in m]
        # rests and clips alternate; a rest's length is exactly the wait for the next clip
        for a, b in itertools.pairwise(m):
            assert (a["kind"] == "rest") != (b["kind"] == "rest"), kinds
            if a["kind"] == "rest":
                assert b["tick"] == a["tick"] + a["rest_ticks"]
                assert a["from"] == a["to"]
                if b["kind"] == "shift":
                    assert b["from"] == a["to"]  # a shift leaves the posture rested in
            elif b["kind"] == "rest" and a["kind"] == "shift":
                assert b["to"] == a["to"]  # and the next rest is in the one it reached
        for x in m:
            assert x["clip_name"] == starter_db.clip_names[x["clip"]]
            assert x["from"] in ("left", "right", "both") and x["to"] in ("left", "right", "both")
        now = v["now"] or rig.timeline.now(rig.sim.motion_state(cid))
        assert now["next_decision_tick"] > v["tick"] - 1
        assert now["phase"] in ("rest", "shift", "supplemental")
        if m[-1]["kind"] == "rest":
            assert now["phase"] == "rest"
            assert now["next_decision_tick"] == m[-1]["tick"] + m[-1]["rest_ticks"]
        else:
            assert now["phase"] == m[-1]["kind"] and now["clip"] == m[-1]["clip"]


def test_sync_points_at_the_ticks_of_the_feedback(starter_db: Any) -> None:
    rig = Rig(starter_db, 2)
    rig.step(5)
    block = parse_bml_json(
        {
            "id": "t1",
            "behaviors": [
                {"type": "gesture", "id": "g1", "lexeme": "beat"},
                {"type": "head", "id": "h1", "lexeme": "NOD", "start": "g1:stroke"},
            ],
        }
    )
    res = rig.realizer.submit(block, None, character_id="c1")
    assert res.accepted
    rig.step(int(6 * RATE))
    v = rig.timeline.view("c1")
    (b,) = [x for x in v["blocks"] if x["block_id"] == "t1"]
    syncs = {
        f"{ev.behavior_id}:{ev.sync}": ev.tick
        for ev in rig.events
        if isinstance(ev, SyncEvent) and ev.block_id == "t1"
    }
    (pred,) = [e for e in rig.events if isinstance(e, PredictionEvent) and e.block_id == "t1"]
    t0 = round(pred.global_start * RATE)
    assert b["start_tick"] == t0 == res.start_tick
    got = {}
    for beh in b["behaviors"]:
        assert beh["type"] == {"g1": "gesture", "h1": "head"}[beh["id"]]
        for sp in beh["sync_points"]:
            got[f"{beh['id']}:{sp['name']}"] = sp["reached_tick"]
            t = pred.behaviors[beh["id"]][sp["name"]]
            assert sp["predicted_time"] == t
            assert sp["predicted_tick"] == t0 + math.ceil(t * RATE - 1e-9)
            assert abs(sp["reached_tick"] - sp["predicted_tick"]) <= 1
    assert got == syncs
    assert b["started_tick"] == t0 and b["ended_tick"] == b["predicted_end_tick"]
    assert not b["interrupted"]
    assert rig.timeline.view("c0")["blocks"] == []  # only the character it ran on


def test_emotion_series_and_bounds(starter_db: Any) -> None:
    rig = Rig(starter_db, 1)
    rig.step(10)
    rig.sim.set_emotion("c0", 0.8, -0.4)
    rig.step(int(70 * RATE))
    v = rig.timeline.view("c0")
    e = v["emotion"]
    every = rig.timeline.emotion_every
    assert every == 6 and e["every_ticks"] == every
    assert np.all(np.diff(e["ticks"]) == every)
    assert e["ticks"][0] >= v["tick"] - 60 * RATE and e["ticks"][-1] >= v["tick"] - every
    assert len(e["ticks"]) == len(e["evaluation"]) == len(e["activation"]) <= 60 * 5 + 1
    assert abs(e["evaluation"][-1] - 0.8) < 1e-3 and abs(e["activation"][-1] + 0.4) < 1e-3
    short = rig.timeline.view("c0", seconds=10)
    assert short["since_tick"] == v["tick"] - 300
    assert all(t >= short["since_tick"] for t in short["emotion"]["ticks"])
    assert all(m["tick"] >= short["since_tick"] for m in short["motion"][1:])
    # the rings are bounded: decisions and blocks
    for i in range(MAX_BLOCKS + 4):
        nod = [{"type": "head", "id": "h", "lexeme": "NOD"}]
        blk = parse_bml_json({"id": f"b{i}", "behaviors": nod})
        rig.realizer.submit(blk, None, character_id="c0")
        rig.step(3)
    rig.step(int(3 * RATE))
    ch = rig.timeline._chars["c0"]
    assert len(ch.blocks) == MAX_BLOCKS and "b0" not in ch.blocks
    assert ch.decisions.maxlen == MAX_DECISIONS


def test_characters_that_leave_are_forgotten(starter_db: Any) -> None:
    rig = Rig(starter_db, 2)
    rig.step(int(15 * RATE))
    assert rig.timeline.view("c1")["motion"]
    rig.host._remove(rig.sim, "c1")
    rig.step(1)
    assert "c1" not in rig.timeline._chars
    rig.add("c1")  # the id again: a new character, no history
    rig.step(1)
    assert rig.timeline.view("c1")["motion"] == []
    assert rig.timeline.view("c0")["motion"]


def test_recording_decisions_costs_nothing_when_off(starter_db: Any) -> None:
    sim = Simulation(starter_db, tick_rate=RATE, seed=3)
    sim.add_character("a")
    for _ in range(int(20 * RATE)):
        assert sim.step().decisions == []
    assert sim.crowd.events == []
    sim.record_decisions = True
    got = [d for _ in range(int(20 * RATE)) for d in sim.step().decisions]
    assert got and all(cid == "a" for cid, _ in got)
    assert sim.crowd.events == []  # handed out each tick, never piling up


# ------------------------------------------------------------------------ over REST
def _h(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def test_timeline_endpoint(service: RunningServer) -> None:
    with httpx.Client(base_url=service.url, headers=_h(ADMIN_KEY), timeout=20.0) as c:
        r = c.post("/v1/characters", json={"profile": "restless", "position": [30.0, 0, 30.0]})
        assert r.status_code == 201, r.text
        cid = r.json()["id"]
        ack = c.post(
            f"/v1/characters/{cid}/bml",
            json={"id": "tl1", "behaviors": [{"type": "gesture", "id": "g", "lexeme": "beat"}]},
        )
        assert ack.status_code == 202, ack.text
        done = c.get(f"/v1/characters/{cid}/bml/tl1", params={"wait": 15}).json()
        assert done["done"]
        t_end = time.monotonic() + 20
        while time.monotonic() < t_end:
            tl = c.get(f"/v1/characters/{cid}/timeline", headers=_h(STREAM_KEY)).json()
            if tl["motion"]:
                break
            time.sleep(0.5)
        assert tl["character"] == cid and tl["tick_rate"] == 30.0
        assert tl["motion"] and tl["now"]["phase"] in ("rest", "shift", "supplemental")
        (b,) = tl["blocks"]
        reached = {
            f"{beh['id']}:{sp['name']}": sp["reached_tick"]
            for beh in b["behaviors"]
            for sp in beh["sync_points"]
        }
        fed = {
            f["id"].split(":", 1)[1]: f["tick"]
            for f in done["feedback"]
            if f["feedback"] == "syncPointProgress"
        }
        assert reached == fed
        assert b["start_tick"] == ack.json()["start_tick"]
        behaviours = [(x["id"], x["type"], x["what"]) for x in b["behaviors"]]
        assert behaviours == [("g", "gesture", "beat")]
        assert len(tl["emotion"]["ticks"]) > 5
        # errors
        missing = c.get("/v1/characters/nobody/timeline")
        assert missing.status_code == 404 and missing.json()["error"]["code"] == "unknown_character"
        for bad in ("0", "61", "nan", "x"):
            r = c.get(f"/v1/characters/{cid}/timeline", params={"seconds": bad})
            assert r.status_code == 422, (bad, r.text)
        assert httpx.get(f"{service.url}/v1/characters/{cid}/timeline").status_code == 401
        c.delete(f"/v1/characters/{cid}")


def test_whoami_and_profiles(service: RunningServer) -> None:
    url = service.url
    for key, scopes in (
        (STREAM_KEY, ["stream"]),
        (CONTROL_KEY, ["stream", "control"]),
        (ADMIN_KEY, ["stream", "control", "admin"]),
    ):
        me = httpx.get(f"{url}/v1/whoami", headers=_h(key)).json()
        assert me["keys_required"] is True and me["scopes"] == scopes
        assert me["principal"].startswith("key:") and key not in me["principal"]
    no = httpx.get(f"{url}/v1/whoami")
    assert no.status_code == 401 and no.json()["error"]["code"] == "unauthorized"
    wrong = httpx.get(f"{url}/v1/whoami", headers=_h("not-a-key"))
    assert wrong.status_code == 401 and "not known" in wrong.json()["error"]["message"]
    p = httpx.get(f"{url}/v1/profiles", headers=_h(STREAM_KEY)).json()
    assert set(p["presets"]) == set(PRESETS)
    assert p["presets"]["calm"] == PRESETS["calm"].to_dict()
    assert set(p["fields"]) == set(PRESETS["default"].to_dict()) and p["fields"]["pause_min"]


def test_recording_stopped_early_keeps_its_frames(service: RunningServer) -> None:
    with httpx.Client(base_url=service.url, headers=_h(CONTROL_KEY), timeout=20.0) as c:
        cid = httpx.post(f"{service.url}/v1/characters", headers=_h(ADMIN_KEY), json={}).json()[
            "id"
        ]
        rec = c.post("/v1/recordings", json={"characters": [cid], "seconds": 60}).json()
        time.sleep(1.0)
        stopped = c.post(f"/v1/recordings/{rec['id']}/stop")
        assert stopped.status_code == 200, stopped.text
        s = stopped.json()
        assert s["status"] == "done" and s["stopped"] and 5 < s["frames"] < 60 * 30
        frames = s["frames"]
        time.sleep(0.3)
        again = c.post(f"/v1/recordings/{rec['id']}/stop").json()  # idempotent
        assert again["frames"] == frames
        bvh = c.get(f"/v1/recordings/{rec['id']}/export", params={"format": "bvh"})
        assert bvh.status_code == 200 and f"Frames: {frames}" in bvh.text
        assert c.post("/v1/recordings/nope/stop").status_code == 404
        denied = httpx.post(f"{service.url}/v1/recordings/{rec['id']}/stop", headers=_h(STREAM_KEY))
        assert denied.status_code == 403
        c.delete(f"/v1/recordings/{rec['id']}")
        httpx.delete(f"{service.url}/v1/characters/{cid}", headers=_h(ADMIN_KEY))


@pytest.mark.parametrize("seconds", [1.0, 60.0])
def test_view_window(starter_db: Any, seconds: float) -> None:
    tl = Timeline(starter_db, RATE)
    v = tl.view("nobody", seconds)
    assert v["motion"] == [] and v["blocks"] == [] and v["emotion"]["ticks"] == []
    assert v["since_tick"] == 0 and v["now"] is None

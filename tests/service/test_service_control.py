"""BML and emotion against a real ``posecast serve``: a gesture posted over REST or the
control socket shows in the stream within one tick of its scheduled start and its feedback
arrives in order; every bad socket message gets a precise error and changes nothing."""

from __future__ import annotations

import asyncio
import itertools
import json
import uuid
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import httpx
import msgpack
import numpy as np
from conftest import ADMIN_KEY, CONTROL_KEY, STREAM_KEY, STRICT_KEYS, RunningServer
from websockets.asyncio.client import connect as ws_connect

from posecast.engine.core.skeleton import UPPER_INDEX
from posecast_client import connect
from posecast_protocol import parse_server_message

BML_NS = "http://www.bml-initiative.org/bml/bml-1.0"
SEVEN = ["start", "ready", "strokeStart", "stroke", "strokeEnd", "relax", "end"]
#: Twins differ by less than this (f32 frames; in practice they are bit-identical) until
#: one of them gestures; the gesture's fade-in starts at weight 0 on its start tick.
DIVERGED = 1e-6


def _h(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def _create(url: str, specs: list[dict[str, Any]]) -> None:
    with httpx.Client(base_url=url, headers=_h(ADMIN_KEY), timeout=20.0) as c:
        for s in specs:
            r = c.post("/v1/characters", json=s)
            assert r.status_code == 201, r.text


def _delete(url: str, ids: list[str]) -> None:
    with httpx.Client(base_url=url, headers=_h(ADMIN_KEY), timeout=20.0) as c:
        for i in ids:
            c.delete(f"/v1/characters/{i}")


def _create_twins(url: str, pair: tuple[str, str], position: list[float]) -> None:
    """Create two characters with one seed in one tick (retrying when they land in two)."""

    async def both() -> list[dict[str, Any]]:
        async with httpx.AsyncClient(base_url=url, headers=_h(ADMIN_KEY)) as c:
            rs = await asyncio.gather(
                *(
                    c.post(
                        "/v1/characters",
                        json={
                            "id": cid,
                            "seed": 4242,
                            "profile": "calm",
                            "position": [position[0] + 3 * k, 0.0, position[2]],
                        },
                    )
                    for k, cid in enumerate(pair)
                )
            )
        assert all(r.status_code == 201 for r in rs), [r.text for r in rs]
        return [r.json() for r in rs]

    for _ in range(5):
        made = asyncio.run(both())
        if made[0]["created_tick"] == made[1]["created_tick"]:
            return
        _delete(url, list(pair))
    raise AssertionError("could not create twins within one tick")


def _first_divergence(frames: list[Any], a: str, b: str, after: int) -> int | None:
    """First frame number > ``after - 5`` where a's upper body leaves its twin b's."""
    for f in frames:
        if f.frame_number < after - 5:
            continue
        ia, ib = f.ids.index(a), f.ids.index(b)
        q = f.rotations
        d = np.abs(q[ia, UPPER_INDEX] - q[ib, UPPER_INDEX]).max()
        if d > DIVERGED:
            return int(f.frame_number)
    return None


def _check_order(feedback: list[dict[str, Any]], block: str, beh: str) -> list[int]:
    """Feedback (JSON forms) in the BML order; returns the ticks of the seven sync points."""
    kinds = [f["feedback"] for f in feedback]
    assert kinds[0] == "predictionFeedback", kinds
    assert feedback[1]["feedback"] == "blockProgress" and feedback[1]["kind"] == "start"
    assert feedback[-1]["feedback"] == "blockProgress" and feedback[-1]["kind"] == "end"
    syncs = [f for f in feedback if f["feedback"] == "syncPointProgress"]
    assert [s["sync"] for s in syncs] == SEVEN and all(s["behaviorId"] == beh for s in syncs)
    ticks = [s["tick"] for s in syncs]
    assert ticks == sorted(ticks) and feedback[1]["tick"] == ticks[0]
    assert feedback[-1]["tick"] >= ticks[-1]
    assert all(f.get("blockId", block) == block for f in feedback)
    return ticks


def test_gesture_shows_in_stream_within_a_tick_and_feedback_is_ordered(
    service: RunningServer, record_property: Any
) -> None:
    url = service.url
    tag = uuid.uuid4().hex[:6]
    rest_a, rest_b, sock_a, sock_b = (f"twin{tag}-{n}" for n in ("ra", "rb", "sa", "sb"))
    # Twins: same seed, profile, emotion and heading, created in the same tick, so their
    # local rotations agree tick by tick until one of them gestures.
    pairs = ((rest_a, rest_b), (sock_a, sock_b))
    for i, pair in enumerate(pairs):
        _create_twins(url, pair, [20.0 + 6 * i, 0.0, 20.0])

    async def run() -> dict[str, Any]:
        client = await connect(url, CONTROL_KEY, endpoint="control", queue_size=10_000)
        await client.subscribe(characters=[rest_a, rest_b, sock_a, sock_b], encoding="f32")
        frames = []
        async with asyncio.timeout(10):
            async for f in client.frames():
                frames.append(f)
                if len(frames) >= 10:
                    break
        twin_gap = max(
            float(np.abs(f.rotations[f.ids.index(x)] - f.rotations[f.ids.index(y)]).max())
            for f in frames
            for x, y in ((rest_a, rest_b), (sock_a, sock_b))
        )
        xml = f'<bml xmlns="{BML_NS}" id="wave1"><gesture id="g1" lexeme="wave"/></bml>'
        rest_ack = await client.post_bml(rest_a, xml)
        block = {
            "id": "beat1",
            "behaviors": [{"type": "gesture", "id": "g1", "lexeme": "beat", "mode": "RIGHT_HAND"}],
        }
        sock_ack = await client.post_bml(sock_a, block, via="socket", feedback_format="xml")
        waits = asyncio.gather(
            client.wait_block("wave1", rest_a, timeout=20),
            client.wait_block("beat1", sock_a, timeout=20),
        )
        collector_done = asyncio.Event()

        async def collect() -> None:
            async for f in client.frames():
                frames.append(f)
                if collector_done.is_set():
                    return

        task = asyncio.create_task(collect())
        rest_fb, sock_fb = await waits
        collector_done.set()
        await asyncio.wait_for(task, 5)
        await client.close()
        return {
            "frames": frames,
            "rest_ack": rest_ack,
            "sock_ack": sock_ack,
            "rest_fb": rest_fb,
            "sock_fb": sock_fb,
            "twin_gap": twin_gap,
        }

    try:
        r = asyncio.run(run())
    finally:
        _delete(url, [rest_a, rest_b, sock_a, sock_b])
    assert r["twin_gap"] < DIVERGED, "twins must move alike before the gesture"
    # REST: the 202 answer names the start tick; the feedback follows the BML order.
    rest_start = r["rest_ack"]["start_tick"]
    rest_ticks = _check_order(r["rest_fb"], "wave1", "g1")
    assert rest_ticks[0] == rest_start
    # Socket: ack first, then feedback messages in order, each also as BML 1.0 XML.
    ack = r["sock_ack"]
    assert ack["type"] == "ack" and ack["of"] == "bml" and ack["block"] == "beat1"
    sock_start = ack["start_tick"]
    msgs = r["sock_fb"]
    assert [m["kind"] for m in msgs][:2] == ["predictionFeedback", "blockProgress"]
    syncs = [m for m in msgs if m["kind"] == "syncPointProgress"]
    assert [m["id"] for m in syncs] == [f"beat1:g1:{s}" for s in SEVEN]
    assert msgs[-1]["kind"] == "blockProgress" and msgs[-1]["id"] == "beat1:end"
    assert [m["tick"] for m in syncs] == sorted(m["tick"] for m in syncs)
    assert syncs[0]["tick"] == sock_start
    for m in msgs:
        assert m["character"] == sock_a and m["request_id"] == ack["request_id"]
        el = ET.fromstring(m["xml"])
        assert el.tag.startswith(f"{{{BML_NS}}}")
    assert all(b["global_time"] <= a["global_time"] for b, a in itertools.pairwise(syncs))
    # In the stream: the gesturing twin leaves its sibling within one tick of the start.
    frames = r["frames"]
    numbers = [f.frame_number for f in frames]
    assert np.all(np.diff(numbers) == 1)
    first_rest = _first_divergence(frames, rest_a, rest_b, rest_start)
    first_sock = _first_divergence(frames, sock_a, sock_b, sock_start)
    assert first_rest is not None and 0 <= first_rest - rest_start <= 1, (first_rest, rest_start)
    assert first_sock is not None and 0 <= first_sock - sock_start <= 1, (first_sock, sock_start)
    figures = {
        "rest_start": rest_start,
        "rest_first_frame": first_rest,
        "socket_start": sock_start,
        "socket_first_frame": first_sock,
        "rest_stroke_tick": rest_ticks[3],
        "socket_stroke_tick": syncs[3]["tick"],
    }
    record_property("bml", json.dumps(figures))
    print("\nBML to stream:", json.dumps(figures))


async def _recv_until(ws: Any, pred: Any, timeout: float = 10.0) -> dict[str, Any]:
    async with asyncio.timeout(timeout):
        while True:
            data = await ws.recv()
            if isinstance(data, bytes) and data[:1] == b"P":
                continue
            msg = parse_server_message(data)
            if pred(msg):
                return msg


def test_every_bad_socket_message_gets_a_precise_error(service: RunningServer) -> None:
    url = service.url
    tag = uuid.uuid4().hex[:6]
    target, bystander = f"sock{tag}-t", f"sock{tag}-b"
    _create(
        url, [{"id": target, "emotion": {"evaluation": 0.2, "activation": 0.1}}, {"id": bystander}]
    )
    ws_base = url.replace("http://", "ws://")

    def accepted() -> float:
        text = httpx.get(f"{url}/metrics", headers=_h(ADMIN_KEY)).text
        return float(
            next(
                ln.split()[1]
                for ln in text.splitlines()
                if ln.startswith("posecast_bml_accepted_total ")
            )
        )

    before = httpx.get(f"{url}/v1/characters/{target}", headers=_h(ADMIN_KEY)).json()
    before.pop("face")  # live output, not requested state
    n_accepted = accepted()
    big = json.dumps({"type": "ping", "id": "big", "pad": "x" * 70_000})
    bml = lambda rid, **kw: json.dumps({"type": "bml", "request_id": rid, **kw})  # noqa: E731
    emo = lambda rid, **kw: json.dumps({"type": "emotion", "request_id": rid, **kw})  # noqa: E731
    cases: list[tuple[str | bytes, str | None, str, str]] = [
        ("{nope", None, "malformed_json", "JSON"),
        (b"\x81\xa4typ", None, "malformed_msgpack", "msgpack"),
        (b"\x00\x01\x02", None, "malformed_msgpack", "0x00"),
        ("[1, 2]", None, "not_an_object", "object"),
        (big, None, "message_too_large", "65536"),
        (json.dumps({"type": "dance", "request_id": "r1"}), "r1", "unknown_type", "dance"),
        (emo("r2"), "r2", "missing_field", "character"),
        (msgpack.packb({"type": "emotion", "request_id": "r3", "character": target,
                        "evaluation": 3.0, "activation": 0.0}), "r3", "invalid_emotion",
         "evaluation"),
        (emo("r4", character=target, emotions={"glee-ish": 0.5}), "r4", "invalid_emotion",
         "glee-ish"),
        (emo("r5", character=target, emotionml="<emotionml><emotion>"), "r5", "invalid_emotion",
         "XML"),
        (emo("r6", character="nobody", evaluation=0.1, activation=0.1), "r6",
         "unknown_character", "nobody"),
        (bml("r7", character=target, xml="<bml id='x'><gesture"), "r7", "invalid_bml", "XML"),
        (bml("r8", character="nobody", block={"id": "b", "behaviors": []}), "r8",
         "unknown_character", "nobody"),
        (bml("r9", character=target, block={"id": "b", "behaviors": [{"type": "gesture",
             "id": "g1", "lexeme": "moonwalk"}]}), "r9", "unknown_lexeme", "moonwalk"),
        (bml("r10", character=target, xml="<bml id='b'/>", block={"id": "b"}), "r10",
         "missing_field", "exactly one"),
        (json.dumps({"type": "subscribe", "request_id": "r11", "characters": ["nobody"]}), "r11",
         "unknown_character", "nobody"),
        (json.dumps({"type": "subscribe", "request_id": "r12", "rate_divisor": 0}), "r12",
         "invalid_field", "rate_divisor"),
        (json.dumps({"type": "unsubscribe", "request_id": "r13", "subscription": 9}), "r13",
         "unknown_subscription", "9"),
    ]  # fmt: skip

    async def run() -> tuple[list[dict[str, Any]], list[int], dict[str, Any], dict[str, Any]]:
        watcher = await connect(url, STREAM_KEY)
        await watcher.subscribe(characters=[bystander])
        numbers: list[int] = []

        async def watch() -> None:
            async for f in watcher.frames():
                numbers.append(f.frame_number)

        wt = asyncio.create_task(watch())
        answers = []
        async with ws_connect(f"{ws_base}/v1/control?key={CONTROL_KEY}", max_size=None) as ws:
            await _recv_until(ws, lambda m: m["type"] == "schema")
            for data, _rid, _, _ in cases:
                await ws.send(data)
                answers.append(await _recv_until(ws, lambda m: m["type"] == "error"))
            # Over the subscription limit (4 on this server).
            for i in range(4):
                await ws.send(
                    json.dumps(
                        {
                            "type": "subscribe",
                            "request_id": f"s{i}",
                            "characters": [bystander],
                            "rate_divisor": 30,
                        }
                    )
                )
                await _recv_until(ws, lambda m: m["type"] == "subscribed")
            await ws.send(json.dumps({"type": "subscribe", "request_id": "s4"}))
            too_many = await _recv_until(ws, lambda m: m["type"] == "error")
            await ws.send(json.dumps({"type": "ping", "id": "alive", "client_time": 1.5}))
            pong = await _recv_until(ws, lambda m: m["type"] == "pong")
        # A stream key may not send BML, even on a socket it may open.
        async with ws_connect(f"{ws_base}/v1/stream?key={STREAM_KEY}") as ws:
            await _recv_until(ws, lambda m: m["type"] == "characters")
            await ws.send(bml("f1", character=target, block={"id": "b", "behaviors": []}))
            forbidden = await _recv_until(ws, lambda m: m["type"] == "error")
        await asyncio.sleep(0.5)
        wt.cancel()
        await watcher.close()
        return answers, numbers, {"too_many": too_many, "forbidden": forbidden}, pong

    try:
        answers, numbers, extra, pong = asyncio.run(run())
        after = httpx.get(f"{url}/v1/characters/{target}", headers=_h(ADMIN_KEY)).json()
        after.pop("face")
        n_after = accepted()
    finally:
        _delete(url, [target, bystander])
    for (_, rid, code, word), ans in zip(cases, answers, strict=True):
        assert ans["code"] == code, (code, ans)
        assert ans.get("request_id") == rid, (rid, ans)
        assert word.lower() in ans["message"].lower(), (word, ans)
    assert extra["too_many"]["code"] == "too_many_subscriptions"
    assert extra["too_many"]["request_id"] == "s4" and "4" in extra["too_many"]["message"]
    assert extra["forbidden"]["code"] == "forbidden" and extra["forbidden"]["request_id"] == "f1"
    assert pong["id"] == "alive" and pong["client_time"] == 1.5
    # Nothing changed, and the bystander kept ticking all along.
    assert after == before and n_after == n_accepted
    n = np.asarray(numbers)
    assert n.size > 10 and np.all(np.diff(n) == 1)


def test_emotion_over_the_socket(service: RunningServer) -> None:
    url = service.url
    cid = f"emo{uuid.uuid4().hex[:6]}"
    _create(url, [{"id": cid}])

    async def run() -> list[dict[str, Any]]:
        c = await connect(url, CONTROL_KEY, endpoint="control")
        out = [
            await c.set_emotion(cid, 0.5, 0.5, via="socket"),
            await c.set_emotion(cid, emotions={"fear": 1.0}, via="socket"),
        ]
        await c.close()
        return out

    try:
        a, b = asyncio.run(run())
        now = httpx.get(f"{url}/v1/characters/{cid}", headers=_h(ADMIN_KEY)).json()
    finally:
        _delete(url, [cid])
    assert a["of"] == "emotion" and a["evaluation"] == 0.5 and a["tick"] > 0
    assert b["evaluation"] < 0 < b["activation"] and b["tick"] >= a["tick"]
    assert now["emotion"] == {"evaluation": b["evaluation"], "activation": b["activation"]}


def test_emotion_errors_are_the_same_on_rest_and_the_socket(service: RunningServer) -> None:
    """One emotion validator: the same bad values get the same code and message from
    ``PUT /v1/characters/{id}/emotion`` and from an ``emotion`` message."""
    url = service.url
    cid = f"emoerr{uuid.uuid4().hex[:6]}"
    _create(url, [{"id": cid}])
    bodies: list[dict[str, Any]] = [
        {"evaluation": 2.0, "activation": 0.0},
        {"evaluation": 0.5},
        {"activation": "high"},
        {"evaluation": 0.1, "activation": 0.1, "emotions": {"joy": 0.5}},
        {"emotions": {"glee-ish": 0.5}},
        {"emotions": {"joy": 1.5}},
        {"emotions": {"joy": True}},
        {"emotions": [1, 2]},
        {"emotions": {f"e{i}": 0.1 for i in range(40)}},
    ]

    async def run() -> list[dict[str, Any]]:
        out = []
        async with ws_connect(f"{url.replace('http', 'ws')}/v1/control?key={CONTROL_KEY}") as ws:
            await _recv_until(ws, lambda m: m["type"] == "schema")
            for i, body in enumerate(bodies):
                await ws.send(json.dumps({"type": "emotion", "request_id": i, "character": cid,
                                          **body}))  # fmt: skip
                out.append(await _recv_until(ws, lambda m: m["type"] in ("error", "ack")))
        return out

    try:
        with httpx.Client(base_url=url, headers=_h(CONTROL_KEY), timeout=20.0) as c:
            rest = [c.put(f"/v1/characters/{cid}/emotion", json=b) for b in bodies]
        socket = asyncio.run(run())
    finally:
        _delete(url, [cid])
    for body, r, s in zip(bodies, rest, socket, strict=True):
        assert r.status_code == 422, (body, r.text)
        err = r.json()["error"]
        assert err["code"] == "invalid_emotion", (body, err)
        assert s["type"] == "error" and (s["code"], s["message"]) == (err["code"], err["message"])


def test_socket_rate_limit(strict_service: RunningServer) -> None:
    """40 messages per second (burst 40) on the strict server: a burst of 100 pings
    gets about 40 pongs and rate_limited errors for the rest, each naming its ping."""
    key = STRICT_KEYS["ws"]

    async def run() -> list[dict[str, Any]]:
        url = strict_service.url.replace("http://", "ws://") + f"/v1/control?key={key}"
        async with ws_connect(url) as ws:
            await _recv_until(ws, lambda m: m["type"] == "hello")
            for i in range(100):
                await ws.send(json.dumps({"type": "ping", "id": i}))
            return [
                await _recv_until(ws, lambda m: m["type"] in ("pong", "error")) for _ in range(100)
            ]

    answers = asyncio.run(run())
    pongs = [a for a in answers if a["type"] == "pong"]
    errors = [a for a in answers if a["type"] == "error"]
    assert 40 <= len(pongs) <= 50 and len(errors) == 100 - len(pongs)
    assert all(e["code"] == "rate_limited" and "40" in e["message"] for e in errors)
    assert sorted(a.get("id", a.get("request_id")) for a in answers) == list(range(100))


def test_real_database_bow(serve: Any, mocap_db: Path) -> None:
    """On the database built from ../shared/mocap: the Bandai bow, posted over the control
    socket to one of two twins, plays with its feedback in order, and around its stroke
    that twin's upper body is turned well away from its sibling's, which stayed idle."""
    srv = serve("--database", str(mocap_db))
    a, b = "bower", "twin"
    _create_twins(srv.url, (a, b), [0.0, 0.0, 0.0])

    async def run() -> dict[str, Any]:
        c = await connect(srv.url, endpoint="control", queue_size=10_000)
        info = (await c.rest.get("/v1/database")).json()
        lexicon = (await c.rest.get("/v1/lexicon")).json()
        await c.subscribe(characters=[a, b], encoding="f32")
        xml = (
            f'<bml xmlns="{BML_NS}" xmlns:posecast="http://posecast.dev/bml" id="bow1">'
            '<gesture id="g1" lexeme="bow" posecast:source="mocap"/></bml>'
        )
        ack = await c.post_bml(a, xml, via="socket")
        frames = []
        done = asyncio.create_task(c.wait_block("bow1", a, timeout=30))
        while not done.done():
            try:
                frames.append(await c.next_frame(timeout=5))
            except TimeoutError:
                break
        feedback = await done
        await c.close()
        return {"info": info, "lexicon": lexicon, "ack": ack, "frames": frames, "fb": feedback}

    r = asyncio.run(run())
    assert r["info"]["synthetic"] is False and r["info"]["frames"] > 10_000
    assert {"bow", "bye", "guide", "respond"} <= set(r["info"]["gesture_lexemes"])
    assert any(e["lexeme"] == "bow" and e["source"] == "mocap" for e in r["lexicon"]["entries"])
    assert r["ack"]["warnings"] == []
    syncs = [m for m in r["fb"] if m["kind"] == "syncPointProgress"]
    assert [m["id"].split(":")[-1] for m in syncs] == SEVEN
    assert r["fb"][-1]["id"] == "bow1:end"
    tick = {m["id"].split(":")[-1]: m["tick"] for m in syncs}

    def apart(f: Any) -> float:
        """Largest angle (radians) between the twins' local upper-body rotations."""
        qa, qb = f.rotations[f.ids.index(a), UPPER_INDEX], f.rotations[f.ids.index(b), UPPER_INDEX]
        dot = np.clip(np.abs(np.sum(qa * qb, axis=-1)), 0.0, 1.0)
        return float(np.max(2.0 * np.arccos(dot)))

    by_tick = {f.frame_number: apart(f) for f in r["frames"]}
    assert np.all(np.diff(sorted(by_tick)) == 1)
    # nothing changes before the block's first tick, which already carries the bow (the
    # first frame received may be that tick)
    assert max((v for t, v in by_tick.items() if t < tick["start"]), default=0.0) < 1e-3
    assert by_tick.get(tick["start"], 1.0) > 1e-6
    stroke = max(by_tick[t] for t in range(tick["strokeStart"], tick["strokeEnd"] + 1))
    assert stroke > 0.15, stroke  # > 8.6 degrees in some upper-body joint at the stroke


def test_a_refused_block_is_answered_with_bml_warning_feedback(service: RunningServer) -> None:
    """BML 1.0 answers a block it cannot realize with warningFeedback: on the control
    socket each refusal (malformed, an unknown lexeme, a <required> behaviour that cannot
    be scheduled) sends its warningFeedback (as XML when asked, valid for a strict BML
    reader) before the error, with the request id."""
    from bml_feedback_reader import read_feedback

    url = service.url
    cid = f"ref{uuid.uuid4().hex[:6]}"
    _create(url, [{"id": cid}])
    ws_base = url.replace("http://", "ws://")
    req = ('<bml xmlns="http://www.bml-initiative.org/bml/bml-1.0" id="q3"><gesture id="g0" '
           'lexeme="beat" start="0"/><required><head id="h1" lexeme="NOD" start="g0:start-1"/>'
           "</required></bml>")  # fmt: skip
    cases = [
        ("r1", {"xml": "<bml id='q1'><gesture"}, "PARSING_FAILURE", "", "invalid_bml"),
        ("r2", {"block": {"id": "q2", "behaviors": [{"type": "gesture", "id": "g1",
                                                      "lexeme": "moonwalk"}]}},
         "CANNOT_CREATE_BEHAVIOR", "q2", "unknown_lexeme"),
        ("r3", {"xml": req}, "IMPOSSIBLE_TO_SCHEDULE", "q3", "invalid_bml"),
    ]  # fmt: skip

    async def run() -> list[tuple[list[dict[str, Any]], dict[str, Any]]]:
        out = []
        async with ws_connect(f"{ws_base}/v1/control?key={CONTROL_KEY}") as ws:
            await _recv_until(ws, lambda m: m["type"] == "schema")
            for rid, body, *_ in cases:
                await ws.send(json.dumps({"type": "bml", "request_id": rid, "character": cid,
                                          "feedback_format": "xml", **body}))  # fmt: skip
                got: list[dict[str, Any]] = []
                while True:
                    m = await _recv_until(ws, lambda m: m["type"] in ("feedback", "error"))
                    if m["type"] == "error":
                        break
                    got.append(m)
                out.append((got, m))
        return out

    try:
        answers = asyncio.run(run())
    finally:
        _delete(url, [cid])
    for (rid, _, wtype, block, code), (fbs, err) in zip(cases, answers, strict=True):
        assert err["code"] == code and err["request_id"] == rid, err
        assert fbs, f"{rid}: no warningFeedback before the error"
        for fb in fbs:
            assert fb["kind"] == "warningFeedback" and fb["request_id"] == rid
            assert fb["character"] == cid and fb["id"].split(":")[0] == block
            kind, info = read_feedback(fb["xml"])
            assert kind == "warningFeedback" and info["type"] == fb["warning_type"]
        assert wtype in {fb["warning_type"] for fb in fbs}, (rid, fbs)
    assert "required behaviour h1" in answers[2][0][-1]["message"]

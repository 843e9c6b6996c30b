"""The REST API of a real ``posecast serve``: characters, BML, emotion, reference data,
auth and scopes, limits, and a precise error for every bad input class."""

from __future__ import annotations

import asyncio
import uuid
from typing import Any

import httpx
import pytest
from conftest import ADMIN_KEY, CONTROL_KEY, STREAM_KEY, STRICT_KEYS, RunningServer

BML_NS = "http://www.bml-initiative.org/bml/bml-1.0"


def _h(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


def _uid(prefix: str) -> str:
    return f"{prefix}-{uuid.uuid4().hex[:8]}"


@pytest.fixture(scope="module")
def api(service: RunningServer) -> httpx.Client:
    with httpx.Client(base_url=service.url, headers=_h(ADMIN_KEY), timeout=20.0) as c:
        yield c


def _error(r: httpx.Response, status: int, code: str) -> str:
    assert r.status_code == status, (r.status_code, r.text)
    body = r.json()
    assert set(body) == {"error"}, body
    assert body["error"]["code"] == code, body
    msg = body["error"]["message"]
    assert isinstance(msg, str) and len(msg) > 10
    return msg


def test_health_is_public(service: RunningServer) -> None:
    r = httpx.get(f"{service.url}/v1/health")
    assert r.status_code == 200
    h = r.json()
    assert h["status"] == "ok" and h["tick_rate"] == 30.0 and h["protocol"] == "1.0"
    assert h["tick"] > 0 and h["bml"] is True
    assert {"characters", "subscribers", "skipped_ticks", "uptime_seconds"} <= set(h)


def test_character_lifecycle(api: httpx.Client) -> None:
    cid = _uid("life")
    r = api.post(
        "/v1/characters",
        json={
            "id": cid,
            "name": "Life",
            "profile": "calm",
            "emotion": {"evaluation": 0.5, "activation": -0.2},
            "position": [1.5, 0.0, -2.0],
            "heading": 0.7,
            "lod": 1,
        },
    )
    assert r.status_code == 201, r.text
    assert r.headers["location"] == f"/v1/characters/{cid}"
    c = r.json()
    assert c["id"] == cid and c["name"] == "Life" and c["profile"]["name"] == "calm"
    assert c["position"] == [1.5, 0.0, -2.0] and c["heading"] == 0.7 and c["lod"] == 1
    assert c["emotion"] == {"evaluation": 0.5, "activation": -0.2}
    assert isinstance(c["index"], int)
    got = api.get(f"/v1/characters/{cid}").json()
    assert _requested(got) == _requested(c) and c["face"] is None  # POST has no face yet
    assert (
        set(got["face"]["weights"]) >= {"jawOpen", "eyeBlinkLeft"} and len(got["face"]["eyes"]) == 2
    )
    assert cid in [x["id"] for x in api.get("/v1/characters").json()["characters"]]

    r = api.patch(
        f"/v1/characters/{cid}",
        json={"position": [0.0, 0.0, 3.0], "lod": 0, "profile": {"pause_min": 0.5}},
    )
    assert r.status_code == 200, r.text
    c2 = r.json()
    assert c2["position"] == [0.0, 0.0, 3.0] and c2["lod"] == 0
    assert c2["profile"]["pause_min"] == 0.5 and c2["profile"]["name"] == "calm"

    r = api.put(f"/v1/characters/{cid}/emotion", json={"emotions": {"sadness": 0.9}})
    assert r.status_code == 200, r.text
    e = r.json()
    assert e["evaluation"] < -0.3 and e["source"] == "json:emotions"
    assert api.get(f"/v1/characters/{cid}").json()["emotion"]["evaluation"] == e["evaluation"]

    assert api.delete(f"/v1/characters/{cid}").status_code == 204
    _error(api.get(f"/v1/characters/{cid}"), 404, "unknown_character")
    _error(api.delete(f"/v1/characters/{cid}"), 404, "unknown_character")


def test_generated_id_and_duplicates(api: httpx.Client) -> None:
    r = api.post("/v1/characters", json={})
    assert r.status_code == 201
    cid = r.json()["id"]
    msg = _error(api.post("/v1/characters", json={"id": cid}), 409, "already_exists")
    assert cid in msg
    api.delete(f"/v1/characters/{cid}")


def test_emotionml_and_bml_xml(api: httpx.Client) -> None:
    cid = _uid("xml")
    api.post("/v1/characters", json={"id": cid})
    doc = (
        '<emotionml xmlns="http://www.w3.org/2009/10/emotionml" version="1.0" '
        'dimension-set="http://www.w3.org/TR/emotion-voc/xml#pad-dimensions">'
        '<emotion><dimension name="pleasure" value="0.9"/><dimension name="arousal" '
        'value="0.8"/></emotion></emotionml>'
    )
    r = api.put(
        f"/v1/characters/{cid}/emotion",
        content=doc,
        headers={"content-type": "application/emotionml+xml"},
    )
    assert r.status_code == 200, r.text
    assert r.json()["evaluation"] == pytest.approx(0.8 / (0.8**2 + 0.6**2) ** 0.5 * 0.8, abs=0.2)
    bml = f'<bml xmlns="{BML_NS}" id="x1"><gesture id="g1" lexeme="beat"/></bml>'
    r = api.post(
        f"/v1/characters/{cid}/bml", content=bml, headers={"content-type": "application/xml"}
    )
    assert r.status_code == 202, r.text
    acc = r.json()
    assert acc["block_id"] == "x1" and acc["characters"] == [cid] and acc["warnings"] == []
    (pred,) = acc["predictions"]
    assert pred["feedback"] == "predictionFeedback" and "g1" in pred["behaviors"]
    syncs = pred["behaviors"]["g1"]
    assert syncs["start"] < syncs["stroke"] < syncs["end"]
    # An unsupported behaviour is a BML warning, not an error.
    bml2 = (
        f'<bml xmlns="{BML_NS}" id="x2"><locomotion id="f1" target="door"/>'
        '<head id="h1" lexeme="NOD"/></bml>'
    )
    r = api.post(f"/v1/characters/{cid}/bml", content=bml2, headers={"content-type": "text/xml"})
    assert r.status_code == 202, r.text
    (w,) = r.json()["warnings"]
    assert w["type"] == "BEHAVIOR_TYPE_NOT_SUPPORTED" and "locomotion" in w["description"]
    status = api.get(f"/v1/characters/{cid}/bml/x1", params={"wait": 10}).json()
    assert status["done"] is True
    kinds = [f["feedback"] for f in status["feedback"]]
    assert kinds[0] == "predictionFeedback" and kinds[-1] == "blockProgress"
    api.delete(f"/v1/characters/{cid}")


def test_a_deleted_characters_block_records_go_with_it(api: httpx.Client) -> None:
    """The feedback of a deleted character's blocks is forgotten (a soak with character
    churn kept 10,000 of them, 72 MiB); a character created again under the same id has
    none of its predecessor's blocks."""
    cid = _uid("gone")
    assert api.post("/v1/characters", json={"id": cid}).status_code == 201
    bml = f'<bml xmlns="{BML_NS}" id="old1"><head id="h1" lexeme="NOD"/></bml>'
    r = api.post(f"/v1/characters/{cid}/bml", content=bml, headers={"content-type": "text/xml"})
    assert r.status_code == 202, r.text
    assert api.get(f"/v1/characters/{cid}/bml/old1").status_code == 200
    assert api.delete(f"/v1/characters/{cid}").status_code == 204
    assert api.post("/v1/characters", json={"id": cid}).status_code == 201
    _error(api.get(f"/v1/characters/{cid}/bml/old1"), 404, "unknown_block")
    api.delete(f"/v1/characters/{cid}")


def test_reference_data(service: RunningServer) -> None:
    with httpx.Client(base_url=service.url, headers=_h(STREAM_KEY)) as c:
        sk = c.get("/v1/skeleton").json()
        assert sk["type"] == "schema" and len(sk["joints"]) == 25 and sk["units"] == "m"
        assert sk["quaternion_order"] == "xyzw" and sk["axes"]["up"] == "+Y"
        db = c.get("/v1/database").json()
        assert db["frames"] > 1000 and db["synthetic"] is True and db["joints"] == 25
        lx = c.get("/v1/lexicon").json()
        assert {"wave", "beat", "nod", "bow"} <= set(lx["lexemes"])
        e = next(e for e in lx["entries"] if e["lexeme"] == "wave")
        assert list(e["sync_points"])[:7] == [
            "start",
            "ready",
            "strokeStart",
            "stroke",
            "strokeEnd",
            "relax",
            "end",
        ]
        doc = c.get("/openapi.json").json()
        paths = doc["paths"]
        assert {
            "/v1/characters",
            "/v1/characters/{char_id}",
            "/v1/characters/{char_id}/bml",
            "/v1/characters/{char_id}/emotion",
            "/v1/health",
            "/metrics",
        } <= set(paths)
        assert (
            "application/xml"
            in paths["/v1/characters/{char_id}/bml"]["post"]["requestBody"]["content"]
        )
        schemas = doc["components"]["schemas"]
        assert {"CharacterCreate", "CharacterPublic", "CharacterPatch"} <= set(schemas)


def test_metrics(api: httpx.Client) -> None:
    text = api.get("/metrics").text
    for name in (
        "posecast_tick_duration_seconds_bucket",
        "posecast_tick_lateness_seconds_count",
        "posecast_ticks_skipped_total",
        "posecast_characters",
        "posecast_subscribers",
        "posecast_frames_sent_total",
        "posecast_frames_dropped_total",
        "posecast_bml_accepted_total",
        "posecast_gc_full_collections",
    ):
        assert name in text, name
    frozen = next(float(line.split()[1]) for line in text.splitlines()
                  if line.startswith("posecast_gc_frozen_objects "))  # fmt: skip
    assert frozen > 10_000  # the start-up's objects are out of the collector's scans
    assert "# TYPE posecast_tick_duration_seconds histogram" in text


def test_auth_and_scopes(service: RunningServer) -> None:
    url = service.url
    msg = _error(httpx.get(f"{url}/v1/characters"), 401, "unauthorized")
    assert "Authorization: Bearer" in msg
    r = httpx.get(f"{url}/v1/characters")
    assert r.headers["www-authenticate"].startswith("Bearer")
    _error(httpx.get(f"{url}/v1/characters", headers=_h("not-a-real-key-123")), 401, "unauthorized")
    assert httpx.get(f"{url}/v1/characters", headers={"X-API-Key": STREAM_KEY}).status_code == 200
    msg = _error(
        httpx.post(f"{url}/v1/characters", json={}, headers=_h(STREAM_KEY)), 403, "forbidden"
    )
    assert "admin" in msg and "stream" in msg
    _error(httpx.post(f"{url}/v1/characters", json={}, headers=_h(CONTROL_KEY)), 403, "forbidden")
    _error(httpx.get(f"{url}/metrics", headers=_h(CONTROL_KEY)), 403, "forbidden")
    _error(
        httpx.put(f"{url}/v1/characters/x/emotion", json={}, headers=_h(STREAM_KEY)),
        403,
        "forbidden",
    )


def test_rate_limit(strict_service: RunningServer) -> None:
    """40 requests per second, burst 40: a burst of 150 gets about 40 + 40 * elapsed
    answers and 429 for the rest, with Retry-After; other keys are not affected."""
    import time

    async def burst() -> tuple[list[int], float, httpx.Response]:
        limits = httpx.Limits(max_connections=8)
        timeout = httpx.Timeout(30.0, pool=None)
        async with httpx.AsyncClient(
            base_url=strict_service.url,
            headers=_h(STRICT_KEYS["rate"]),
            limits=limits,
            timeout=timeout,
        ) as c:
            t0 = time.monotonic()
            rs = await asyncio.gather(*(c.get("/v1/skeleton") for _ in range(150)))
            elapsed = time.monotonic() - t0
            last = await c.get("/v1/skeleton")
            return [r.status_code for r in rs], elapsed, last

    codes, elapsed, last = asyncio.run(burst())
    ok = codes.count(200)
    assert set(codes) == {200, 429}
    assert 40 <= ok <= 40 + 40 * elapsed + 2, (ok, elapsed)
    if last.status_code == 429:
        msg = _error(last, 429, "rate_limited")
        assert "40 requests per second" in msg and int(last.headers["retry-after"]) >= 1
    other = httpx.get(f"{strict_service.url}/v1/skeleton", headers=_h(STRICT_KEYS["limits"]))
    assert other.status_code == 200


def test_not_found_and_methods(api: httpx.Client) -> None:
    _error(api.get("/v1/nothing"), 404, "not_found")
    _error(api.put("/v1/health"), 405, "method_not_allowed")


def _requested(c: dict[str, Any]) -> dict[str, Any]:
    """A character's requested state: its GET without the live ``face``."""
    return {k: v for k, v in c.items() if k != "face"}


def _snapshot(api: httpx.Client, ids: list[str]) -> dict[str, Any]:
    return {c: _requested(api.get(f"/v1/characters/{c}").json()) for c in ids}


def _metric(api: httpx.Client, name: str) -> float:
    for line in api.get("/metrics").text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    raise AssertionError(f"no metric {name}")


def test_every_bad_rest_input_gets_a_precise_error_and_changes_nothing(
    api: httpx.Client, service: RunningServer
) -> None:
    cid = _uid("bad")
    other = _uid("bystander")
    api.post("/v1/characters", json={"id": cid, "emotion": {"evaluation": 0.1, "activation": 0.2}})
    api.post("/v1/characters", json={"id": other})
    before = _snapshot(api, [cid, other])
    count = api.get("/v1/characters").json()["count"]
    accepted = _metric(api, "posecast_bml_accepted_total")
    tick0 = api.get("/v1/health").json()["tick"]
    bml = f"/v1/characters/{cid}/bml"
    xml = {"content-type": "application/xml"}
    emo = f"/v1/characters/{cid}/emotion"
    cases: list[tuple[httpx.Response, int, str, str]] = [
        # malformed JSON
        (api.post("/v1/characters", content=b'{"id": "x",', headers={"content-type":
         "application/json"}), 400, "malformed_json", "JSON"),
        (api.post(bml, content=b"{nope", headers={"content-type": "application/json"}),
         400, "malformed_json", "JSON"),
        (api.put(emo, content=b"[1,", headers={"content-type": "application/json"}), 400,
         "malformed_json", "JSON"),
        (api.post("/v1/characters", content=b'{"heading": NaN}', headers={"content-type":
         "application/json"}), 422, "invalid_field", "finite"),
        # invalid fields
        (api.post("/v1/characters", json={"position": [1, 2]}), 422, "invalid_field", "position"),
        (api.post("/v1/characters", json={"lod": 9}), 422, "invalid_field", "lod"),
        (api.post("/v1/characters", json={"colour": "red"}), 422, "invalid_field", "colour"),
        (api.post("/v1/characters", json={"id": "bad id!"}), 422, "invalid_field", "id"),
        (api.post("/v1/characters", json={"profile": "grumpy"}), 422, "invalid_field", "grumpy"),
        (api.post("/v1/characters", json={"profile": {"alpha": 0.5}}), 422, "invalid_field",
         "alpha"),
        (api.patch(f"/v1/characters/{cid}", json={"heading": "north"}), 422, "invalid_field",
         "heading"),
        # malformed BML
        (api.post(bml, content=b"<bml id='b1'><gesture", headers=xml), 400, "invalid_bml", "XML"),
        (api.post(bml, content=f'<bml xmlns="{BML_NS}"><gesture id="g" lexeme="beat"/></bml>',
                  headers=xml), 400, "invalid_bml", "id"),
        (api.post(bml, content=b'<!DOCTYPE bml [<!ENTITY x "y">]><bml id="b1">&x;</bml>',
                  headers=xml), 400, "invalid_bml", "DTD"),
        (api.post(bml, json={"id": "b1", "behaviors": [{"type": "gesture", "id": "g1",
                  "lexeme": "beat", "stroke": "g9:stroke"}]}), 400, "invalid_bml", "g9"),
        (api.post(bml, json={"id": "b1", "characterId": other, "behaviors": []}), 422,
         "invalid_bml", other),
        (api.post(bml, json={"id": "b1", "behaviors": [{"type": "gesture", "id": f"g{i}",
                  "lexeme": "beat"} for i in range(65)]}), 422, "limit_exceeded", "64"),
        # unknown character, unknown lexeme
        (api.post("/v1/characters/nobody-here/bml", content=b"<bml id='b'/>", headers=xml), 404,
         "unknown_character", "nobody-here"),
        (api.put("/v1/characters/nobody-here/emotion", json={"evaluation": 0, "activation": 0}),
         404, "unknown_character", "nobody-here"),
        (api.patch("/v1/characters/nobody-here", json={"lod": 1}), 404, "unknown_character",
         "nobody-here"),
        (api.post(bml, json={"id": "b1", "behaviors": [{"type": "gesture", "id": "g1",
                  "lexeme": "moonwalk"}]}), 422, "unknown_lexeme", "moonwalk"),
        (api.post(bml, json={"id": "b1", "behaviors": [{"type": "head", "id": "h1",
                  "lexeme": "WOBBLE"}]}), 422, "unknown_lexeme", "WOBBLE"),
        # malformed emotion, EmotionML
        (api.put(emo, json={"evaluation": 2.0, "activation": 0}), 422, "invalid_emotion",
         "evaluation"),
        (api.put(emo, json={"emotions": {"glee-ish": 0.5}}), 422, "invalid_emotion", "glee-ish"),
        (api.put(emo, json={"evaluation": 0.5}), 422, "invalid_emotion", "activation"),
        (api.put(emo, content=b"<emotionml><emotion>", headers={"content-type":
         "application/emotionml+xml"}), 422, "invalid_emotion", "XML"),
        (api.put(emo, content=b'<emotionml xmlns="http://www.w3.org/2009/10/emotionml" '
                 b'version="1.0"><emotion><category name="joy"/></emotion></emotionml>',
                 headers={"content-type": "application/emotionml+xml"}), 422,
         "invalid_emotion", "category-set"),
        # wrong content type
        (api.post(bml, content=b"wave", headers={"content-type": "text/plain"}), 415,
         "unsupported_media_type", "text/plain"),
        (api.put(emo, content=b"x", headers={"content-type": "image/png"}), 415,
         "unsupported_media_type", "image/png"),
        # oversized bodies (64 KiB limit): announced, and streamed without a length
        (api.post(bml, content=b"<bml>" + b" " * 70_000 + b"</bml>", headers=xml), 413,
         "body_too_large", "65536"),
        (api.post(bml, content=(b"x" * 1000 for _ in range(80)), headers=xml), 413,
         "body_too_large", "65536"),
    ]  # fmt: skip
    for r, status, code, word in cases:
        msg = _error(r, status, code)
        assert word.lower() in msg.lower(), (code, word, msg)
    # Nothing changed: same characters, same state, no block accepted; the clock went on.
    assert api.get("/v1/characters").json()["count"] == count
    assert _snapshot(api, [cid, other]) == before
    assert _metric(api, "posecast_bml_accepted_total") == accepted
    assert api.get("/v1/health").json()["tick"] > tick0
    for c in (cid, other):
        api.delete(f"/v1/characters/{c}")


def test_character_limit(strict_service: RunningServer) -> None:
    headers = _h(STRICT_KEYS["limits"])
    with httpx.Client(base_url=strict_service.url, headers=headers, timeout=20.0) as c:
        have = c.get("/v1/characters").json()["count"]
        made = []
        for i in range(30 - have):
            r = c.post("/v1/characters", json={"id": f"lim{i}"})
            assert r.status_code == 201, r.text
            made.append(f"lim{i}")
        msg = _error(c.post("/v1/characters", json={"id": "one-too-many"}), 409, "limit_exceeded")
        assert "30" in msg
        for m in made:
            assert c.delete(f"/v1/characters/{m}").status_code == 204


def test_refused_settings(capsys: pytest.CaptureFixture[str]) -> None:
    from posecast.cli import main

    cases = [
        (["--host", "0.0.0.0"], ["refusing to listen on 0.0.0.0", "--insecure-bind"]),
        (["--tick-rate", "500"], ["tick_rate", "120"]),
        (["--api-key", "short=control"], ["16 characters"]),
        (["--api-key", "longenoughkey-0001=root"], ["scopes", "admin"]),
        (["--max-body-bytes", "10"], ["max_body_bytes", "1024"]),
        (["--config", "/nonexistent/posecast.toml"], ["does not exist"]),
    ]
    for flags, words in cases:
        assert main(["serve", "--port", "0", *flags]) == 2, flags
        err = capsys.readouterr().err
        for w in words:
            assert w in err, (flags, err)

"""Issue 17, hardening: every number from outside finite and in range, every request model
walked with hostile values, against a real ``posecast serve``."""

from __future__ import annotations

import json
import math
import uuid
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from conftest import ADMIN_KEY, RunningServer


def _h(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


@pytest.fixture(scope="module")
def api(service: RunningServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=service.url, headers=_h(ADMIN_KEY), timeout=20.0) as c:
        yield c


# --------------------------------------------------------------------------- the walker
#: What a hostile client puts where each JSON type goes (JSON text: NaN and Infinity are
#: Python's json extensions, which the server's parser accepts and must then refuse).
NUMBER_ATTACKS: list[Any] = [math.nan, math.inf, -math.inf, 1e39, -1e39, 1e300, "1", True,
                             [1], {"a": 1}]  # fmt: skip
INTEGER_ATTACKS: list[Any] = [*NUMBER_ATTACKS, 1.5, 2**70]
STRING_ATTACKS: list[Any] = [5, 1.5, math.nan, True, [1], {"a": 1}]
BOOLEAN_ATTACKS: list[Any] = [1, 0.0, math.nan, "true", [True], {"a": 1}]
ARRAY_ATTACKS: list[Any] = [5, math.nan, "x", True, {"a": 1}]
OBJECT_ATTACKS: list[Any] = [5, math.inf, "x", True, [1]]


def _resolve(schema: dict[str, Any], defs: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in schema:
        schema = defs[schema["$ref"].rsplit("/", 1)[1]]
    return schema


def attacks(schema: dict[str, Any], defs: dict[str, Any], path: tuple[Any, ...] = ()
            ) -> Iterator[tuple[tuple[Any, ...], Any]]:  # fmt: skip
    """Every (path, hostile value) of a JSON schema: each field of each object (nested),
    each item of each tuple and list, each value of each map, every alternative of a union
    (``null`` aside), with the attacks of its type."""
    schema = _resolve(schema, defs)
    alts = schema.get("anyOf") or schema.get("oneOf")
    if alts:
        for alt in alts:
            if _resolve(alt, defs).get("type") != "null":
                yield from attacks(alt, defs, path)
        return
    kind = schema.get("type")
    if "enum" in schema or "const" in schema:
        yield path, "no-such-choice"
        yield path, 5
        return
    if kind == "number":
        for v in NUMBER_ATTACKS:
            yield path, v
    elif kind == "integer":
        for v in INTEGER_ATTACKS:
            yield path, v
    elif kind == "string":
        for v in STRING_ATTACKS:
            yield path, v
        if "maxLength" in schema:
            yield path, "x" * (schema["maxLength"] + 1)
    elif kind == "boolean":
        for v in BOOLEAN_ATTACKS:
            yield path, v
    elif kind == "array":
        for v in ARRAY_ATTACKS:
            yield path, v
        for i, item in enumerate(schema.get("prefixItems", [])):
            yield from attacks(item, defs, (*path, i))
        if "items" in schema and schema["items"] is not False:
            yield from attacks(schema["items"], defs, (*path, 0))
    elif kind == "object" or "properties" in schema:
        for v in OBJECT_ATTACKS:
            yield path, v
        for name, prop in schema.get("properties", {}).items():
            yield from attacks(prop, defs, (*path, name))
        extra = schema.get("additionalProperties")
        if isinstance(extra, dict):
            yield from attacks(extra, defs, (*path, "joy"))


def _put(base: Any, path: tuple[Any, ...], value: Any, schema: dict[str, Any],
         defs: dict[str, Any]) -> Any:  # fmt: skip
    """A copy of ``base`` with ``value`` at ``path`` (containers created on the way, as the
    schema at each step says: an object, a list, or a tuple of its length)."""
    if not path:
        return value
    key, rest = path[0], path[1:]
    sub = _child(schema, key, defs, base)
    if isinstance(key, int):
        lst = list(base) if isinstance(base, list) else [_example(sub, defs)] * (key + 1)
        if isinstance(base, list) and len(lst) <= key:
            lst += [lst[-1] if lst else _example(sub, defs)] * (key + 1 - len(lst))
        lst[key] = _put(lst[key], rest, value, sub, defs)
        return lst
    obj = dict(base) if isinstance(base, dict) else {}
    obj[key] = _put(obj.get(key, _example(sub, defs)), rest, value, sub, defs)
    return obj


def _child(schema: dict[str, Any], key: Any, defs: dict[str, Any], base: Any) -> dict[str, Any]:
    schema = _resolve(schema, defs)
    for alt in schema.get("anyOf") or schema.get("oneOf") or []:
        alt = _resolve(alt, defs)
        if isinstance(key, int) and alt.get("type") == "array":
            return _child(alt, key, defs, base)
        if isinstance(key, str) and (
            key in alt.get("properties", {}) or isinstance(alt.get("additionalProperties"), dict)
        ):
            return _child(alt, key, defs, base)  # fmt: skip
    if isinstance(key, int):
        prefix = schema.get("prefixItems")
        return _resolve(prefix[key] if prefix else schema.get("items", {}), defs)
    props = schema.get("properties", {})
    if key in props:
        return _resolve(props[key], defs)
    extra = schema.get("additionalProperties")
    return _resolve(extra, defs) if isinstance(extra, dict) else {}


def _example(schema: dict[str, Any], defs: dict[str, Any]) -> Any:
    """A valid value of ``schema`` to build containers around an attack."""
    schema = _resolve(schema, defs)
    for alt in schema.get("anyOf") or schema.get("oneOf") or []:
        if _resolve(alt, defs).get("type") not in (None, "null", "string"):
            return _example(alt, defs)
    kind = schema.get("type")
    if kind == "array":
        prefix = schema.get("prefixItems")
        return [_example(p, defs) for p in prefix] if prefix else []
    if kind == "number" or kind == "integer":
        lo = schema.get("minimum", schema.get("exclusiveMinimum", 0))
        return max(lo, 0) if schema.get("maximum", 1) >= 0 else lo
    if kind == "string":
        return "x"
    if kind == "boolean":
        return True
    return {}


def _dotted(path: tuple[Any, ...]) -> str:
    return ".".join(str(p) for p in path)


#: A valid body of each request model (the walker changes one field of it at a time).
def _base_bodies(cid: str) -> dict[str, Any]:
    return {
        "CharacterCreate": {"id": f"{cid}-never"},
        "CharacterPatch": {},
        "RecordingCreate": {"characters": [cid], "seconds": 0.5},
        "VmcTargetIn": {"host": "127.0.0.1", "port": 39999, "character": cid},
        "PointIn": {"position": [1.0, 1.5, 2.0]},
    }


def test_every_field_of_every_request_model_refuses_hostile_values(
    api: httpx.Client,
) -> None:
    """Issue 17, findings 1 to 3: every JSON body of the REST API, walked field by field
    (its OpenAPI schema) with NaN, infinities, 1e39, 1e300 and wrong types, is answered
    422 ``invalid_field`` naming the field; nothing is created and the crowd keeps
    streaming (the tick advances, health stays ok)."""
    cid = f"walk-{uuid.uuid4().hex[:6]}"
    assert api.post("/v1/characters", json={"id": cid}).status_code == 201
    spec = api.get("/openapi.json").json()
    defs = spec["components"]["schemas"]
    bases = _base_bodies(cid)
    count = api.get("/v1/characters").json()["count"]
    tick0 = api.get("/v1/health").json()["tick"]
    walked: set[str] = set()
    tried = 0
    for route, ops in spec["paths"].items():
        for method, op in ops.items():
            content = op.get("requestBody", {}).get("content", {})
            ref = content.get("application/json", {}).get("schema", {}).get("$ref")
            if ref is None:
                continue  # BML and emotion bodies: documents, checked by their parsers
            model = ref.rsplit("/", 1)[1]
            assert model in bases, f"{method} {route}: add a valid {model} body to the walker"
            walked.add(model)
            url = route.replace("{char_id}", cid).replace("{name}", "walk-point")
            assert "{" not in url, url
            for path, bad in attacks(defs[model], defs):
                body = _put(bases[model], path, bad, defs[model], defs)
                text = json.dumps(body, allow_nan=True)
                r = api.request(method.upper(), url, content=text,
                                headers={"content-type": "application/json"})  # fmt: skip
                tried += 1
                where = f"{method.upper()} {route} {_dotted(path)} = {str(bad)[:30]}"
                assert r.status_code == 422, (where, r.status_code, r.text[:300])
                err = r.json()["error"]
                assert err["code"] == "invalid_field", (where, err)
                assert _dotted(path) in err["message"], (where, err["message"])
    assert walked == set(bases), walked
    assert tried > 500, tried
    assert api.get("/v1/characters").json()["count"] == count
    health = api.get("/v1/health").json()
    assert health["status"] == "ok" and health["tick"] > tick0
    api.delete(f"/v1/characters/{cid}")


# --------------------------------------------------------------------------- security
SECRET = "s3cret-log-test-key-000001"
WRONG = "wrong-log-test-key-0000001"


@pytest.fixture(scope="module")
def keyed(serve: Any) -> RunningServer:
    """A server with one admin key, logging at info (uvicorn's access log on)."""
    srv: RunningServer = serve("--api-key", f"{SECRET}=admin", "--log-level", "info",
                               "--auth-failure-burst", "10", "--auth-failures-per-second",
                               "2")  # fmt: skip
    return srv


@pytest.fixture(scope="module")
def open_server(serve: Any) -> RunningServer:
    """A loopback server without keys: 10 open files per... (see the tests), 5 requests
    per second per client, a 3 s header timeout, at most 600 open files."""
    srv: RunningServer = serve("--requests-per-second", "5", "--request-burst", "5",
                               "--header-timeout-seconds", "3", nofile=600)  # fmt: skip
    return srv


def _ws_url(url: str, path: str, port: int | None = None) -> str:
    base = url.replace("http://", "ws://")
    if port is not None:
        base = base.rsplit(":", 1)[0] + f":{port}"
    return base + path


def test_api_keys_never_reach_the_log(keyed: RunningServer) -> None:
    """Issue 17, finding 4: ``?key=`` (how browsers and the viewer send keys) was written in
    plain text by the access log for every page and socket."""
    import asyncio

    from websockets.asyncio.client import connect

    url = keyed.url
    stream_port = httpx.get(f"{url}/v1/health").json()["stream_port"]
    for k in (SECRET, WRONG):
        httpx.get(f"{url}/v1/characters", params={"key": k})
        httpx.get(f"{url}/v1/skeleton", headers={"Authorization": f"Bearer {k}"})
        httpx.get(f"{url}/", params={"key": k, "x": "1"})

    async def sockets() -> None:
        for k in (SECRET, WRONG):
            for u in (_ws_url(url, f"/v1/stream?key={k}"),
                      _ws_url(url, f"/v1/control?format=json&key={k}"),
                      _ws_url(url, f"/v1/stream?key={k}", stream_port)):  # fmt: skip
                async with connect(u) as ws:
                    await ws.recv()

    asyncio.run(sockets())
    import time

    time.sleep(0.5)
    log = keyed.log()
    assert "GET /v1/characters?key=***" in log, log[-2000:]
    assert "/v1/stream?key=***" in log and "WebSocket" in log
    assert SECRET not in log and WRONG not in log


def test_web_pages_of_other_origins_and_foreign_host_names_are_refused(
    open_server: RunningServer,
) -> None:
    """Issue 17, finding 5: without keys any page the user visited could open /v1/control
    (cross-site WebSocket hijacking), and DNS rebinding (Host: evil.example) created
    characters."""
    import asyncio

    from websockets.asyncio.client import connect
    from websockets.exceptions import InvalidStatus

    url = open_server.url
    port = int(url.rsplit(":", 1)[1])
    stream_port = httpx.get(f"{url}/v1/health").json()["stream_port"]
    count = httpx.get(f"{url}/v1/characters").json()["count"]
    r = httpx.post(f"{url}/v1/characters", json={"id": "rebound"},
                   headers={"Host": f"evil.example:{port}"})  # fmt: skip
    assert r.status_code == 403 and r.json()["error"]["code"] == "forbidden"
    assert "evil.example" in r.json()["error"]["message"]
    r = httpx.post(f"{url}/v1/characters", json={"id": "cross"},
                   headers={"Origin": "http://evil.example"})  # fmt: skip
    assert r.status_code == 403 and "evil.example" in r.json()["error"]["message"]
    assert "access-control-allow-origin" not in r.headers
    assert httpx.get(f"{url}/v1/characters").json()["count"] == count

    async def handshakes() -> dict[str, int | str]:
        out: dict[str, int | str] = {}
        cases = {
            "control, evil origin": (_ws_url(url, "/v1/control"), "http://evil.example"),
            "stream, evil origin": (_ws_url(url, "/v1/stream"), "http://evil.example"),
            "null origin": (_ws_url(url, "/v1/control"), "null"),
            "broadcast, evil origin": (_ws_url(url, "/v1/stream", stream_port),
                                       "http://evil.example"),
            "same origin": (_ws_url(url, "/v1/control"), f"http://127.0.0.1:{port}"),
            "localhost origin": (_ws_url(url, "/v1/control").replace("127.0.0.1", "localhost"),
                                 f"http://localhost:{port}"),
            "broadcast, the page's origin": (_ws_url(url, "/v1/stream", stream_port),
                                             f"http://127.0.0.1:{port}"),
            "no origin (a program)": (_ws_url(url, "/v1/control"), None),
        }  # fmt: skip
        for name, (u, origin) in cases.items():
            try:
                async with connect(u, origin=origin) as ws:  # type: ignore[arg-type]
                    hello = json.loads(await ws.recv())
                    out[name] = hello["type"]
            except InvalidStatus as e:
                out[name] = e.response.status_code
        return out

    got = asyncio.run(handshakes())
    assert got == {
        "control, evil origin": 403, "stream, evil origin": 403, "null origin": 403,
        "broadcast, evil origin": 403, "same origin": "hello", "localhost origin": "hello",
        "broadcast, the page's origin": "hello", "no origin (a program)": "hello",
    }, got  # fmt: skip


def test_allowed_origins_get_cors_answers(serve: Any) -> None:
    srv: RunningServer = serve("--allowed-origin", "https://app.example")
    r = httpx.options(f"{srv.url}/v1/characters", headers={
        "Origin": "https://app.example", "Access-Control-Request-Method": "POST",
        "Access-Control-Request-Headers": "content-type"})  # fmt: skip
    assert r.status_code == 200
    assert r.headers["access-control-allow-origin"] == "https://app.example"
    r = httpx.get(f"{srv.url}/v1/characters", headers={"Origin": "https://app.example"})
    assert r.status_code == 200
    assert r.headers["access-control-allow-origin"] == "https://app.example"
    r = httpx.get(f"{srv.url}/v1/characters", headers={"Origin": "https://other.example"})
    assert r.status_code == 403
    srv.stop()


def test_slow_and_idle_connections_do_not_starve_health(open_server: RunningServer) -> None:
    """Issue 17, finding 6: connections with partial headers stayed open for good, and at
    the open-file limit /v1/health answered nothing. Here the server may open 600 files;
    1,000 connections (half idle, half sending a partial request) are held open while
    health is asked again and again; after the 3 s header timeout the server has closed
    the slow ones."""
    import socket
    import time

    url = open_server.url
    host, port = url.rsplit("/", 1)[1].rsplit(":", 1)
    assert httpx.get(f"{url}/v1/health").status_code == 200
    socks: list[socket.socket] = []
    try:
        for i in range(1000):
            s = socket.create_connection((host, int(port)), timeout=5)
            if i % 2:
                s.sendall(b"GET /v1/health HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
            socks.append(s)
        t0 = time.monotonic()
        for _ in range(5):
            t = time.monotonic()
            r = httpx.get(f"{url}/v1/health", timeout=5.0)
            assert r.status_code == 200 and r.json()["status"] in ("ok", "degraded")
            assert time.monotonic() - t < 2.0
        time.sleep(max(0.0, 4.5 - (time.monotonic() - t0)))
        closed = 0
        for s in socks:  # closed by the server: reading gives EOF (or a reset)
            s.settimeout(0.01)
            try:
                closed += s.recv(1) == b""
            except TimeoutError:
                pass
            except OSError:
                closed += 1
        assert closed >= 990, closed
    finally:
        for s in socks:
            s.close()
    assert httpx.get(f"{url}/v1/health").status_code == 200


def test_failed_authentications_are_rate_limited(keyed: RunningServer) -> None:
    """Issue 17, finding 7: 2,000 wrong keys in 6 s were all answered 401. Now an address
    gets 10 failures at once and 2 a second: then 429 for every request needing a key,
    the right one included (so a guess cannot be told apart), until it refills."""
    import time

    url = keyed.url
    codes = []
    with httpx.Client(base_url=url) as c:
        for i in range(200):
            codes.append(c.get("/v1/characters", headers=_h(f"guess-number-{i:012d}")).status_code)
        assert codes[:10] == [401] * 10 and codes.count(429) >= 180, codes
        r = c.get("/v1/characters", headers=_h(SECRET))
        assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1
        assert "failed authentications" in r.json()["error"]["message"]
        assert c.get("/v1/health").status_code == 200  # needs no key
        time.sleep(1.2)
        assert c.get("/v1/characters", headers=_h(SECRET)).status_code == 200


def test_loopback_clients_without_keys_have_their_own_rate_buckets(
    open_server: RunningServer,
) -> None:
    """Issue 17, finding 7: without keys every loopback client shared one bucket, so one
    flooding client locked out the others. 5 requests per second per connection here."""
    url = open_server.url
    with httpx.Client(base_url=url) as flood, httpx.Client(base_url=url) as other:
        codes = [flood.get("/v1/skeleton").status_code for _ in range(30)]
        assert codes.count(429) >= 20, codes
        assert other.get("/v1/skeleton").status_code == 200


@pytest.mark.parametrize("key", ["short-key-15chr", "x" * 8])
def test_short_api_keys_are_refused(key: str, capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 17, finding 7: keys of 8 characters were accepted; 16 is the minimum."""
    from posecast.cli import main

    assert main(["serve", "--port", "0", "--api-key", f"{key}=admin"]) == 2
    assert "at least 16 characters" in capsys.readouterr().err


def test_every_number_of_the_socket_messages_refuses_hostile_values(
    service: RunningServer,
) -> None:
    """Issue 17: the same on the control socket (msgpack carries NaN and infinities): each
    numeric field of ``subscribe``, ``ping`` and ``emotion`` messages, set to NaN,
    infinities, 1e39, a string, a boolean or an object, is answered ``error`` naming the
    field, and the character does not change."""
    import asyncio

    import msgpack
    from conftest import CONTROL_KEY
    from websockets.asyncio.client import connect as ws_connect

    cid = f"sock-{uuid.uuid4().hex[:6]}"
    httpx.post(f"{service.url}/v1/characters", json={"id": cid}, headers=_h(ADMIN_KEY))
    cases: list[tuple[dict[str, Any], tuple[str, ...], str]] = [
        ({"type": "subscribe", "characters": {"region": {"x": 0, "z": 0, "radius": 1}}},
         ("characters", "region", "x"), "region.x"),
        ({"type": "subscribe", "characters": {"region": {"x": 0, "z": 0, "radius": 1}}},
         ("characters", "region", "radius"), "region.radius"),
        ({"type": "subscribe", "characters": {"box": {"min_x": -1, "min_z": -1, "max_x": 1,
          "max_z": 1}}}, ("characters", "box", "max_z"), "box.max_z"),
        ({"type": "subscribe", "rate_divisor": 2}, ("rate_divisor",), "rate_divisor"),
        ({"type": "ping", "id": 1, "client_time": 1.0}, ("client_time",), "client_time"),
        ({"type": "emotion", "character": cid, "evaluation": 0.1, "activation": 0.2},
         ("evaluation",), "evaluation"),
        ({"type": "emotion", "character": cid, "evaluation": 0.1, "activation": 0.2},
         ("activation",), "activation"),
        ({"type": "emotion", "character": cid, "emotions": {"happiness": 0.5}},
         ("emotions", "happiness"), "happiness"),
    ]  # fmt: skip
    bad_values: list[Any] = [math.nan, math.inf, -math.inf, 1e39, "1", True, {"a": 1}]

    async def run() -> list[tuple[str, Any, dict[str, Any]]]:
        out = []
        url = _ws_url(service.url, f"/v1/control?key={CONTROL_KEY}")
        async with ws_connect(url) as ws:
            for _ in range(3):  # hello, schema, characters
                await ws.recv()
            n = 0
            for msg, path, name in cases:
                for bad in bad_values:
                    n += 1
                    m = json.loads(json.dumps(msg))
                    node = m
                    for k in path[:-1]:
                        node = node[k]
                    node[path[-1]] = bad
                    m["request_id"] = n
                    await ws.send(msgpack.packb(m))
                    while True:  # (an answer without the request id fails after 10 s)
                        ans = json.loads(await asyncio.wait_for(ws.recv(), 10.0))
                        if ans.get("request_id") == n or ans.get("id") == n:
                            break
                    out.append((name, bad, ans))
        return out

    before = httpx.get(f"{service.url}/v1/characters/{cid}", headers=_h(ADMIN_KEY)).json()
    for name, bad, ans in asyncio.run(run()):
        assert ans["type"] == "error", (name, bad, ans)
        assert ans["code"] in ("invalid_field", "invalid_emotion"), (name, bad, ans)
        assert name in ans["message"], (name, bad, ans["message"])
    after = httpx.get(f"{service.url}/v1/characters/{cid}", headers=_h(ADMIN_KEY)).json()
    # the face is live animation (blinks, micro-motion), not state a message could change
    before.pop("face", None)
    after.pop("face", None)
    assert after == before


def test_the_requests_that_used_to_break_the_server_are_refused(serve: Any) -> None:
    """Issue 17, findings 1, 2 and 8, the requests as the issue gives them: NaN speed
    (the process segfaulted ~5 s later), 1e39 and 1e300 positions, headings and noise
    (every subscriber got 0 frames/s), deeply nested JSON (500 and a traceback), 300 KiB
    of BML (REST took 900 KiB where the socket caps 256 KiB), an 11-day block. Each gets
    a precise 4xx; afterwards the server still streams at its rate and is healthy."""
    import asyncio

    from posecast_client import connect

    open_server: RunningServer = serve()  # default limits: 1 MiB bodies, 100 requests/s
    url = open_server.url
    nan_body = b'{"id": "x", "profile": {"speed": NaN}}'
    deep = b"[" * 100_000 + b"]" * 100_000
    nested = b'{"a":' * 40 + b"1" + b"}" * 40
    xml = b'<bml xmlns="http://www.bml-initiative.org/bml/bml-1.0" id="big">' + (
        b"<!-- padding -->" * 20_000) + b'<gesture id="g" lexeme="beat"/></bml>'  # fmt: skip
    json_h = {"content-type": "application/json"}
    with httpx.Client(base_url=url, timeout=20.0) as c:
        assert c.post("/v1/characters", json={"id": "victim"}).status_code == 201
        cases = [
            (c.post("/v1/characters", content=nan_body, headers=json_h), 422, "profile.speed"),
            (c.patch("/v1/characters/victim", content=b'{"profile": {"speed": NaN}}',
                     headers=json_h), 422, "profile.speed"),
            (c.post("/v1/characters", json={"id": "a", "position": [1e39, 0, 0]}), 422,
             "position.0"),
            (c.post("/v1/characters", json={"id": "a", "position": [0, 1e300, 0]}), 422,
             "position.1"),
            (c.post("/v1/characters", json={"id": "a", "heading": 1e300}), 422, "heading"),
            (c.post("/v1/characters", json={"id": "a", "profile": {"noise_amplitude": 1e300}}),
             422, "profile.noise_amplitude"),
            (c.post("/v1/characters", json={"id": "a", "profile": {"performers": [1, 2,
             {"a": 1}]}}), 422, "profile.performers.0"),
            (c.post("/v1/characters", json={"id": "a", "profile": {"blend_time": True}}), 422,
             "profile.blend_time"),
            (c.post("/v1/characters/victim/bml", content=deep, headers=json_h), 400,
             "nested too deeply"),
            (c.put("/v1/characters/victim/emotion", content=deep, headers=json_h), 400,
             "nested too deeply"),
            (c.post("/v1/characters", content=deep, headers=json_h), 400, "nested too deeply"),
            (c.post("/v1/characters/victim/bml", content=nested, headers=json_h), 422,
             "deeper than 32"),
            (c.post("/v1/characters/victim/bml", content=xml,
                    headers={"content-type": "application/xml"}), 413, "262144"),
            (c.post("/v1/characters/victim/bml", json={"id": "days", "behaviors": [
                {"type": "wait", "id": "w", "max-wait": 11 * 86400}]}), 422, "600 s"),
        ]  # fmt: skip
        for r, status, word in cases:
            assert r.status_code == status, (word, r.status_code, r.text[:300])
            assert word in r.json()["error"]["message"], (word, r.json())
        names = [ch["id"] for ch in c.get("/v1/characters").json()["characters"]]
        assert names == ["victim"]

    async def stream() -> int:
        client = await connect(url)
        await client.subscribe("all", encoding="q16")
        n = 0
        t_end = time.monotonic() + 6.0  # the segfault came ~5 s after the request
        async for _ in client.frames(timeout=5.0):
            n += 1
            if time.monotonic() > t_end:
                break
        await client.close()
        return n

    import time

    assert asyncio.run(stream()) >= 0.8 * 30 * 6
    h = httpx.get(f"{url}/v1/health").json()
    assert h["status"] == "ok", h
    assert open_server.proc.poll() is None
    assert "Traceback" not in open_server.log()
    open_server.stop()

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
            url = route.replace("{char_id}", cid)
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

"""Units of issue 17's hardening: the state store, log redaction, the Origin and Host rules,
the failed-authentication limit."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest

from posecast.service.auth import Authenticator, AuthError
from posecast.service.logs import install_redaction, redact
from posecast.service.origins import OriginPolicy, split_host
from posecast.service.settings import Scope, Settings
from posecast.service.store import MemoryStore, SqliteStore, StateStore, StoreError


@pytest.mark.parametrize("kind", ["sqlite", "memory"])
def test_store_records_and_blobs(kind: str, tmp_path: Path) -> None:
    store: StateStore = SqliteStore(tmp_path / "s") if kind == "sqlite" else MemoryStore()
    assert isinstance(store, StateStore)
    for k in ("b", "a", "c"):
        store.put("character", k, {"id": k, "x": [1.5, 2]})
    store.put("character", "b", {"id": "b", "x": [3]})  # replaced in place
    store.put("point", "a", {"p": 1})
    store.delete("character", "c")
    store.delete("character", "nobody")
    recs = store.records("character")
    assert list(recs) == ["b", "a"] and recs["b"] == {"id": "b", "x": [3]}
    assert store.records("point") == {"a": {"p": 1}} and store.records("none") == {}
    with pytest.raises(ValueError):
        store.put("character", "n", {"v": float("nan")})  # JSON has no NaN
    store.put_blob("engine/snapshot.npz", b"1" * 1000)
    store.put_blob("engine/snapshot.npz", b"2")
    assert store.get_blob("engine/snapshot.npz") == b"2" and store.get_blob("x") is None
    store.delete_blob("engine/snapshot.npz")
    assert store.get_blob("engine/snapshot.npz") is None
    for bad in ("../escape", "/abs", "a//b", ""):
        with pytest.raises(ValueError):
            store.put_blob(bad, b"x")
    store.close()


def test_sqlite_store_persists_locks_and_cleans_up(tmp_path: Path) -> None:
    d = tmp_path / "state"
    a = SqliteStore(d)
    a.put("meta", "server", {"n": 1})
    with pytest.raises(StoreError, match="in use by another posecast server"):
        SqliteStore(d)
    (d / "blobs" / "engine").mkdir(parents=True)
    (d / "blobs" / "engine" / ".snapshot.npz.1.2.tmp").write_bytes(b"half")
    a.close()
    b = SqliteStore(d)
    assert b.records("meta") == {"server": {"n": 1}}
    assert not list((d / "blobs").rglob("*.tmp"))
    b.close()
    (tmp_path / "file").write_text("x")
    with pytest.raises(StoreError, match="state directory"):
        SqliteStore(tmp_path / "file" / "state")


def test_keys_are_redacted_from_every_log_record(caplog: pytest.LogCaptureFixture) -> None:
    assert redact("GET /v1/stream?format=json&key=abcdefghijklmnop1 HTTP/1.1") == (
        "GET /v1/stream?format=json&key=*** HTTP/1.1")  # fmt: skip
    assert redact("Authorization: Bearer s3cret-s3cret-1") == "Authorization: Bearer ***"
    assert redact("{'x-api-key': 's3cret'}") == "{'x-api-key': '***'}"
    assert redact("keyframes: 3") == "keyframes: 3"
    install_redaction()
    log = logging.getLogger("posecast.test")
    with caplog.at_level(logging.INFO, "posecast.test"):
        log.info('%s - "%s %s HTTP/%s" %d', "127.0.0.1:5", "GET", "/?key=topsecret-0000001",
                 "1.1", 200)  # fmt: skip
        try:
            raise ValueError("bad url ws://h/v1/control?key=topsecret-0000002")
        except ValueError:
            log.exception("failed")
    text = caplog.text + "".join(r.exc_text or "" for r in caplog.records)
    assert "topsecret" not in text and "key=***" in text


def test_origin_and_host_rules() -> None:
    assert split_host("[::1]:8765") == ("::1", 8765) and split_host("LocalHost") == (
        "localhost", None)  # fmt: skip
    p = OriginPolicy(Settings())
    p.add_ports([8765, 8766])
    ok = [
        ("127.0.0.1:8765", None),
        ("localhost:8765", "http://localhost:8765"),
        ("127.0.0.1:8766", "http://127.0.0.1:8765"),
        ("[::1]:8765", "http://[::1]:8765"),
    ]
    for host, origin in ok:
        assert p.check(host, origin) is None, (host, origin)
    bad = [("evil.example:8765", None), ("127.0.0.1:8765", "http://evil.example"),
           ("127.0.0.1:8765", "null"), ("127.0.0.1:8765", "http://127.0.0.1:9999"),
           ("127.0.0.1:8765", "http://localhost:8765"), (None, None)]  # fmt: skip
    for host, origin in bad:
        assert p.check(host, origin) is not None, (host, origin)
    keyed = OriginPolicy(Settings(api_keys={"k" * 16: [Scope.ADMIN]},
                                  allowed_origins=["https://App.Example:443"]))  # fmt: skip
    assert keyed.check("anything.example", None) is None  # with keys: any host name
    assert keyed.check("h", "https://app.example") is None
    assert keyed.check("h", "https://other.example") is not None
    assert OriginPolicy(Settings(allowed_origins=["*"])).check("localhost", "http://x") is None
    with pytest.raises(ValueError, match="scheme://host"):
        Settings(allowed_origins=["app.example"])


def test_failed_authentications_are_limited_per_address() -> None:
    now = [0.0]
    s = Settings(api_keys={"right-key-000000001": [Scope.STREAM]},
                 limits={"auth_failure_burst": 3, "auth_failures_per_second": 0.5})  # fmt: skip
    a = Authenticator(s, clock=lambda: now[0])
    for _ in range(3):
        with pytest.raises(AuthError) as e:
            a.authenticate({"x-api-key": "wrong-key-00000001"}, None, "10.0.0.1")
        assert e.value.status == 401
    for key in ("wrong-key-00000001", "right-key-000000001"):  # locked: the right key too
        with pytest.raises(AuthError) as e:
            a.authenticate({"x-api-key": key}, None, "10.0.0.1")
        assert e.value.status == 429 and e.value.to_api_error().headers["Retry-After"] == "2"
    assert a.authenticate({"x-api-key": "right-key-000000001"}, None, "10.0.0.2")  # another
    now[0] = 2.0  # one failure's worth refilled
    assert a.authenticate({"x-api-key": "right-key-000000001"}, None, "10.0.0.1")
    open_server = Authenticator(Settings())
    ids = {open_server.authenticate({}, None, "127.0.0.1", port).id for port in (5, 6)}
    assert len(ids) == 2  # loopback without keys: one rate bucket per connection

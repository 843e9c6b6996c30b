"""The daemon's parts in isolation: ticker pacing, engine host, fan-out, outbox, auth,
rate limits, settings and metrics (no sockets; a real starter database)."""

from __future__ import annotations

import asyncio
import json
import struct
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from posecast.engine.idle.profile import PRESETS
from posecast.engine.simulation import Simulation, UnknownCharacter
from posecast.service.auth import Authenticator, AuthError, Principal, RateLimiter
from posecast.service.fanout import SUBSCRIPTION_OFFSET, Fanout, TableMirror
from posecast.service.host import CharacterSpec, EngineHost, EngineStopped, TableDelta
from posecast.service.metrics import Histogram, Metrics
from posecast.service.outbox import Outbox, Overflow
from posecast.service.settings import Scope, Settings, SettingsError, check_bind, load_settings
from posecast.service.ticker import Ticker
from posecast_protocol import CharacterTable, ErrorCode, ProtocolError, Subscribe, decode_frame
from posecast_protocol.client_messages import Region
from posecast_protocol.schema import CharacterEntry


# --------------------------------------------------------------------------- ticker
def test_ticker_keeps_absolute_deadlines_and_skips_without_bursting() -> None:
    """100 Hz for 0.6 s; every 10th tick takes 35 ms (3.5 periods). Each tick runs for its
    own deadline on the grid start + n / rate, never before it and less than a period
    after it; the deadlines a slow tick overran are skipped and counted, never run in a
    burst (no two ticks for one deadline)."""
    metrics = Metrics()
    starts: list[float] = []
    deadlines: list[float] = []

    async def tick(deadline: float) -> None:
        starts.append(time.monotonic())
        deadlines.append(deadline)
        if len(starts) % 10 == 0:
            time.sleep(0.035)  # a slow tick blocks the loop, as a heavy step would

    async def run() -> Ticker:
        t = Ticker(100.0, tick, metrics, stamp=lambda m: m)
        t.start()
        await asyncio.sleep(0.6)
        await t.stop()
        return t

    t = asyncio.run(run())
    s, d = np.asarray(starts), np.asarray(deadlines)
    steps = np.diff(d) / 0.01
    assert np.allclose(steps, np.round(steps), atol=1e-6) and np.all(np.round(steps) >= 1)
    assert np.all(s >= d - 1e-6) and np.all(s - d < 0.01 + 1e-3)
    slow = np.arange(9, s.size - 1, 10)
    # A 35 ms tick ends 25 ms after the next deadline: two are skipped, the third runs.
    assert np.all(np.round(steps[slow]) >= 3), steps[slow]
    assert t.skipped == int(np.sum(np.round(steps) - 1)) == metrics.ticks_skipped.get()
    assert t.skipped >= 2 * len(slow)
    # Drift-free: ticks + skipped deadlines account for the elapsed time.
    assert abs((s.size + t.skipped) - 0.6 * 100) <= 3
    assert metrics.tick_lateness.count == s.size


def test_ticker_survives_a_failing_tick() -> None:
    calls = []

    async def tick(stamp: float) -> None:
        calls.append(stamp)
        if len(calls) == 2:
            raise RuntimeError("boom")

    async def run() -> Ticker:
        t = Ticker(50.0, tick, Metrics())
        t.start()
        await asyncio.sleep(0.2)
        await t.stop()
        return t

    t = asyncio.run(run())
    assert t.failures == 1 and len(calls) >= 6
    assert np.all(np.diff(calls) > 0)


# --------------------------------------------------------------------------- host
@pytest.fixture(scope="module")
def sim_factory(starter_db_file: Path) -> Any:
    from posecast.formats.database import load_database

    db = load_database(starter_db_file)
    from posecast.engine.idle.library import build_library

    lib = build_library(db)
    return lambda: Simulation(db, 30.0, seed=1, library=lib)


def _spec(cid: str, **kw: Any) -> CharacterSpec:
    return CharacterSpec(cid, cid.upper(), PRESETS["calm"], **kw)


def test_host_applies_requests_at_the_next_tick_in_order(sim_factory: Any) -> None:
    async def run() -> dict[str, Any]:
        host = EngineHost(sim_factory())
        fa = host.add_character(_spec("a", position=(1.0, 0.0, 2.0)))
        fb = host.add_character(_spec("b"))
        seen = []
        host.call(lambda sim: seen.append(sorted(sim.characters)), lambda r, e: seen.append("cb"))
        assert not fa.done()  # nothing happens before the tick
        out1 = host.step(100.0)
        host.resolve()
        ia, ib = fa.result(), fb.result()
        frm = host.remove_character("a")
        fc = host.add_character(_spec("c"))
        bad = host.call(lambda sim: sim.get("nobody"))
        out2 = host.step(100.033)
        host.resolve()
        return {
            "out1": out1,
            "out2": out2,
            "ia": ia,
            "ib": ib,
            "seen": seen,
            "removed": frm.result(),
            "ic": fc.result(),
            "bad": bad,
            "host": host,
        }

    r = asyncio.run(run())
    o1, o2 = r["out1"], r["out2"]
    assert r["seen"] == [["a", "b"], "cb"]
    assert (r["ia"], r["ib"]) == (0, 1) and list(o1.ids) == ["a", "b"]
    assert o1.table_delta == TableDelta(
        1, (CharacterEntry(0, "a", "A"), CharacterEntry(1, "b", "B")), ()
    )
    np.testing.assert_allclose(o1.root_pos[0, [0, 2]], [1.0, 2.0], atol=0.3)
    assert o1.rotations.shape == (2, 25, 4) and o1.rotations.dtype == np.float32
    # The freed index 0 is reused by the next character, in the same delta.
    assert r["removed"] == 0 and r["ic"] == 0
    assert o2.table_delta == TableDelta(2, (CharacterEntry(0, "c", "C"),), (0,))
    assert sorted(zip(o2.indices.tolist(), o2.ids.tolist(), strict=True)) == [(0, "c"), (1, "b")]
    assert o2.tick == o1.tick + 1 and o2.timestamp == 100.033
    with pytest.raises(UnknownCharacter):
        r["bad"].result()


def test_host_stop_fails_pending_requests(sim_factory: Any) -> None:
    async def run() -> tuple[Any, Any]:
        host = EngineHost(sim_factory())
        pending = host.add_character(_spec("x"))
        host.stop()
        later = host.call(lambda sim: 1)
        return pending, later

    pending, later = asyncio.run(run())
    for f in (pending, later):
        with pytest.raises(EngineStopped):
            f.result()


# --------------------------------------------------------------------------- feedback
def test_control_routes_the_engine_events_as_they_are(sim_factory: Any) -> None:
    """The realizer's events reach the block record and the listening socket without being
    copied into other types: every field survives (an interrupted end stays interrupted),
    progress gets the server-clock wall time of its tick."""
    from posecast.engine.core.feedback import BlockEvent, PredictionEvent, WarningEvent
    from posecast.engine.gesture.lexicon import Lexicon
    from posecast.service.characters import Roster
    from posecast.service.control import Control, Listener

    sim = sim_factory()
    ctl = Control(EngineHost(sim), Roster(10), Metrics(), Lexicon(sim.db), None, 64, 1 << 16,
                  30.0)  # fmt: skip
    sent: list[str | bytes] = []
    ctl._open("alice", "b1", 5, Listener(sent.append, "xml", "r1"))
    warning = WarningEvent("b1:g1", "IMPOSSIBLE_TO_SCHEDULE", "too late", "alice")
    prediction = PredictionEvent("b1", "alice", {"g1": {"start": 0.0, "end": 1.0}},
                                 {"g1": "gesture"}, 1.0, 2.0,
                                 {"g1": {"lexeme": "BEAT"}})  # fmt: skip
    ended = BlockEvent("b1", "end", "alice", 1.0, 2.0, 7, interrupted=True)
    started = BlockEvent("b1", "start", "alice", 0.0, 1.0, 5)
    ctl.route([started, warning, prediction, ended], 7, 100.0)
    rec = ctl.block("alice", "b1")
    start, warn, pred, end = rec.feedback
    assert rec.done and end["interrupted"] is True and "interrupted" not in start
    assert start["wallTime"] == pytest.approx(100.0 - 2 / 30) and end["wallTime"] == 100.0
    assert warn == {"feedback": "warningFeedback", "id": "b1:g1", "characterId": "alice",
                    "type": "IMPOSSIBLE_TO_SCHEDULE", "description": "too late"}  # fmt: skip
    assert pred["behaviorTypes"] == {"g1": "gesture"} and pred["globalEnd"] == 2.0
    msgs = [json.loads(m) for m in sent]
    assert [m["kind"] for m in msgs] == ["blockProgress", "warningFeedback",
                                         "predictionFeedback", "blockProgress"]  # fmt: skip
    assert msgs[3]["global_time"] == 100.0 and msgs[3]["tick"] == 7
    assert msgs[3]["request_id"] == "r1" and msgs[3]["xml"].startswith("<blockProgress")


# --------------------------------------------------------------------------- fan-out
class _Peer:
    def __init__(self) -> None:
        self.sent: list[str | bytes] = []
        self.block = asyncio.Event()
        self.block.set()

    async def send_text(self, data: str) -> None:
        await self.block.wait()
        self.sent.append(data)

    async def send_bytes(self, data: bytes) -> None:
        await self.block.wait()
        self.sent.append(data)


def test_fanout_encodes_once_per_group_and_patches_subscription_numbers(sim_factory: Any) -> None:
    async def run() -> dict[str, Any]:
        host = EngineHost(sim_factory())
        for i in range(5):
            host.add_character(_spec(f"c{i}", position=(float(i), 0.0, 0.0)))
        out = host.step(10.0)
        host.resolve()
        m = Metrics()
        drops: list[Any] = []
        fan = Fanout(m, None, 5.0, 4, lambda c, code, msg: drops.append((c, code)))
        peers = [_Peer() for _ in range(3)]
        conns = [fan.connect(Outbox(p)) for p in peers]
        for c in conns:
            c.outbox.start()
        fan.subscribe(conns[0], Subscribe())  # number 0
        fan.subscribe(conns[1], Subscribe(characters=Region(1.0, 0.0, 0.5)))  # number 0
        fan.subscribe(conns[1], Subscribe())  # number 1, same group as conns[0]'s
        fan.subscribe(conns[2], Subscribe(rate_divisor=2))
        with pytest.raises(ProtocolError) as e:
            fan.subscribe(conns[2], Subscribe(characters=("c1", "ghost"), request_id="q"))
        fan.publish(out)
        await asyncio.sleep(0.05)
        return {"m": m, "peers": peers, "err": e.value, "out": out, "fan": fan, "conns": conns}

    r = asyncio.run(run())
    m, peers, out = r["m"], r["peers"], r["out"]
    assert r["err"].code is ErrorCode.UNKNOWN_CHARACTER and "ghost" in r["err"].message
    assert r["err"].request_id == "q"
    groups_due = 2 + (out.tick % 2 == 0)
    assert m.frames_encoded.get() == groups_due and len(r["fan"].groups) == 3
    frames0 = [d for d in peers[0].sent if isinstance(d, bytes)]
    frames1 = [d for d in peers[1].sent if isinstance(d, bytes)]
    # Each peer got the character table first, then its frames.
    assert isinstance(peers[0].sent[0], str) and '"full":true' in peers[0].sent[0]
    (f0,) = frames0
    by_sub = {struct.unpack_from("<H", d, SUBSCRIPTION_OFFSET)[0]: d for d in frames1}
    assert set(by_sub) == {0, 1}
    assert by_sub[1][:SUBSCRIPTION_OFFSET] == f0[:SUBSCRIPTION_OFFSET]
    assert by_sub[1][SUBSCRIPTION_OFFSET + 2 :] == f0[SUBSCRIPTION_OFFSET + 2 :]
    region = decode_frame(by_sub[0])
    table = CharacterTable()
    import json

    table.apply(json.loads(peers[1].sent[0]))
    assert table.ids(region.char_indices) == ["c1"]
    assert decode_frame(f0).num_characters == 5


def test_fanout_holds_a_new_group_until_its_wish_is_covered(sim_factory: Any) -> None:
    """A cluster gateway's hold: a group waits for the tick whose shards applied its wish
    number, then has every frame (held never again); without ``covered`` (one process)
    nothing is held; ``on_change`` is called when a subscription begins or ends."""

    async def run() -> tuple[list[int], int]:
        host = EngineHost(sim_factory())
        host.add_character(_spec("c0"))
        host.step(10.0)
        m = Metrics()
        fan = Fanout(m, None, 5.0, 4, lambda c, code, msg: None)
        changed: list[int] = []
        fan.on_change = lambda: changed.append(len(fan.groups))
        peer = _Peer()
        conn = fan.connect(Outbox(peer))
        conn.outbox.start()
        fan.subscribe(conn, Subscribe())
        (group,) = fan.groups.values()
        group.hold = 5
        got = []
        for t, covered in enumerate((4, 5, -1, None)):
            out = host.step(10.0 + t)
            before = m.frames_encoded.get()
            fan.publish(out, covered)
            got.append(int(m.frames_encoded.get() - before))
        fan.unsubscribe(conn, None)
        await conn.outbox.stop()
        return got, len(changed)

    got, changes = asyncio.run(run())
    assert got == [0, 1, 1, 1] and changes == 2


def test_outbox_one_slot_and_stall_detection() -> None:
    async def run() -> dict[str, Any]:
        peer = _Peer()
        peer.block.clear()  # the peer stops reading
        box = Outbox(peer, max_messages=3)
        box.start()
        fresh = [box.put_frame(0, bytes([0]) * 10, 0)]
        await asyncio.sleep(0.01)  # the sender takes it and blocks on the peer
        fresh += [box.put_frame(0, bytes([i]) * 10, 0) for i in range(1, 5)]
        await asyncio.sleep(0.05)
        stalled_early = box.stalled(1.0)
        await asyncio.sleep(0.1)
        stalled_late = box.stalled(0.1)
        box.send("a")
        box.send("b")
        box.send("c")
        with pytest.raises(Overflow):
            box.send("d")
        peer.block.set()
        await asyncio.sleep(0.05)
        await box.stop()
        return {
            "fresh": fresh,
            "sent": peer.sent,
            "dropped": box.frames_dropped,
            "early": stalled_early,
            "late": stalled_late,
        }

    r = asyncio.run(run())
    # The first frame went to the (blocked) peer; later ones replaced each other in the slot.
    assert r["fresh"] == [True, True, False, False, False] and r["dropped"] == 3
    assert r["sent"] == [bytes([0]) * 10, "a", "b", "c", bytes([4]) * 10]
    assert not r["early"] and r["late"]


def test_table_mirror_catches_up_with_deltas_or_the_full_table() -> None:
    mirror = TableMirror()
    for v in range(1, 601):
        mirror.apply(TableDelta(v, (CharacterEntry(v % 50, f"c{v}", ""),), ((v - 1) % 50,)))
    msgs = mirror.catch_up(598, 600)
    assert msgs is not None and len(msgs) == 2
    assert mirror.catch_up(10, 600) is None  # older than the history: send the full table
    t = CharacterTable()
    import json

    t.apply(json.loads(mirror.full_message()))
    assert t.version == 600 and t.ids([600 % 50]) == ["c600"]


# --------------------------------------------------------------------------- auth
def test_keys_scopes_and_loopback() -> None:
    s = Settings(api_keys={"k-stream-00000001": [Scope.STREAM], "k-admin-000000001": [Scope.ADMIN]})
    a = Authenticator(s)
    p = a.authenticate({"authorization": "Bearer k-stream-00000001"}, None, "10.0.0.9")
    assert p.allows(Scope.STREAM) and not p.allows(Scope.CONTROL)
    assert a.authenticate({"x-api-key": "k-admin-000000001"}, None, None).allows(Scope.CONTROL)
    assert a.authenticate({}, "k-stream-00000001", None).id == p.id and "k-stream" not in p.id
    with pytest.raises(AuthError, match="API key is required") as e:
        a.authenticate({}, None, "127.0.0.1")
    assert e.value.status == 401
    with pytest.raises(AuthError, match="not known"):
        a.authenticate({"authorization": "Bearer k-stream-00000002"}, None, None)
    with pytest.raises(AuthError, match="scope 'admin'") as e2:
        Authenticator.require(p, Scope.ADMIN, "creating characters")
    assert e2.value.status == 403
    open_server = Authenticator(Settings())
    assert open_server.authenticate({}, None, "::1").allows(Scope.ADMIN)
    with pytest.raises(AuthError, match="loopback"):
        open_server.authenticate({}, None, "192.168.1.20")
    insecure = Authenticator(Settings(insecure_bind=True))
    assert isinstance(insecure.authenticate({}, None, "192.168.1.20"), Principal)


def test_rate_limiter_token_bucket() -> None:
    now = [0.0]
    rl = RateLimiter(10.0, 5, clock=lambda: now[0])
    assert [rl.check("k") for _ in range(5)] == [0.0] * 5
    wait = rl.check("k")
    assert wait == pytest.approx(0.1)
    assert rl.check("other") == 0.0
    now[0] = 0.35  # 3.5 tokens refilled
    assert [rl.check("k") == 0.0 for _ in range(4)] == [True, True, True, False]
    assert RateLimiter(0.0, 1).check("k") == 0.0  # unlimited
    err = rl.api_error(0.2)
    assert err.status == 429 and err.headers["Retry-After"] == "1"


def test_rate_limiter_with_a_clock_read_before_anothers() -> None:
    """Two threads: one read the clock, another stored a later time, then the first one
    looks at the bucket. It refills nothing (it once took a negative refill: at a high
    rate, a millisecond's difference emptied the bucket of a million)."""
    now = [1.0]
    rl = RateLimiter(1e9, 1_000_000, clock=lambda: now[0])
    assert rl.check("k") == 0.0
    now[0] = 0.999  # (read before the other's 1.0)
    assert rl.check("k") == 0.0 and rl.wait("k") == 0.0
    now[0] = 1.0
    assert all(rl.check("k") == 0.0 for _ in range(100))


# --------------------------------------------------------------------------- settings
def test_settings_sources_and_priority(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = tmp_path / "posecast.toml"
    cfg.write_text(
        "tick_rate = 60\nseed = 3\n[limits]\nmax_body_bytes = 4096\n"
        'max_characters = 50\n[api_keys]\n"file-key-00000001" = ["stream"]\n'
    )
    monkeypatch.setenv("POSECAST_SEED", "7")
    monkeypatch.setenv("POSECAST_LIMITS__MAX_CHARACTERS", "60")
    s = load_settings(cfg, port=9000, limits={"slow_subscriber_seconds": 2.0})
    assert s.tick_rate == 60 and s.seed == 7 and s.port == 9000
    assert s.limits.max_body_bytes == 4096 and s.limits.max_characters == 60
    assert s.limits.slow_subscriber_seconds == 2.0
    assert s.api_keys == {"file-key-00000001": [Scope.STREAM]}
    cfg.write_text("tick_rte = 60\n")
    with pytest.raises(ValueError, match="tick_rte"):
        load_settings(cfg)
    with pytest.raises(SettingsError, match="does not exist"):
        load_settings(tmp_path / "missing.toml")


def test_engine_backend_and_vector_width_come_from_the_settings(
    starter_db_file: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """POSECAST_ENGINE_BACKEND / POSECAST_NUMBA_WIDE (or the serve flags) reach the crowd
    through Settings and the Simulation's parameters (the engine reads no environment)."""
    import argparse

    from posecast.commands import serve as serve_command
    from posecast.engine.idle.kernels import target
    from posecast.formats.database import load_database
    from posecast.service.state import ServiceState

    db = load_database(starter_db_file)
    default = ServiceState(Settings(), db)
    assert default.sim.crowd.backend == "numba"  # auto, with numba installed
    assert target.wide_vectors() == ("+avx512f" in _host_features())
    default._executor.shutdown()
    monkeypatch.setenv("POSECAST_ENGINE_BACKEND", "numpy")
    monkeypatch.setenv("POSECAST_NUMBA_WIDE", "0")
    s = Settings()
    assert s.engine_backend == "numpy" and s.numba_wide is False
    st = ServiceState(s, db)
    assert st.sim.crowd.backend == "numpy" and st.sim.crowd.wide_vectors is False
    st._executor.shutdown()
    with pytest.raises(ValueError, match="engine_backend"):
        Settings(engine_backend="gpu")
    parser = argparse.ArgumentParser()
    serve_command.register(parser.add_subparsers())
    args = parser.parse_args(["serve", "--engine-backend", "numba", "--no-numba-wide"])
    assert serve_command.overrides_from(args) == {"engine_backend": "numba", "numba_wide": False}
    assert "numba_wide" not in serve_command.overrides_from(parser.parse_args(["serve"]))


def _host_features() -> list[str]:
    from llvmlite import binding as ll

    return str(ll.get_host_cpu_features().flatten()).split(",")


def test_wide_vectors_off_in_the_settings_is_respected(starter_db_file: Path) -> None:
    """In a fresh process (numba fixes its compile target once per process), Settings with
    numba_wide false give a numba crowd compiled without the 512-bit preference."""
    import os
    import subprocess
    import sys

    code = (
        "import json, sys, numba\n"
        "from posecast.engine.idle.kernels import target\n"
        "from posecast.formats.database import load_database\n"
        "from posecast.service.settings import Settings\n"
        "from posecast.service.state import ServiceState\n"
        "st = ServiceState(Settings(), load_database(sys.argv[1]))\n"
        "print(json.dumps([st.sim.crowd.backend, target.wide_vectors(),\n"
        "                  numba.config.CPU_FEATURES]))\n"
        "st._executor.shutdown()\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CPU_FEATURES"}
    out = subprocess.run(
        [sys.executable, "-c", code, str(starter_db_file)],
        env={**env, "POSECAST_NUMBA_WIDE": "0"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout) == ["numba", False, None]


def test_bind_rule() -> None:
    check_bind(Settings(host="127.0.0.1"))
    check_bind(Settings(host="localhost"))
    check_bind(Settings(host="0.0.0.0", api_keys={"some-key-00000001": [Scope.ADMIN]}))
    check_bind(Settings(host="0.0.0.0", insecure_bind=True))
    with pytest.raises(SettingsError, match=r"refusing to listen on 0\.0\.0\.0"):
        check_bind(Settings(host="0.0.0.0"))


# --------------------------------------------------------------------------- metrics
def test_prometheus_text() -> None:
    m = Metrics()
    m.ticks.inc(3)
    m.bml_rejected.inc(1.0, "unknown_lexeme")
    m.characters.fn = lambda: 12.0
    h = Histogram("x_seconds", "help", (0.1, 1.0))
    for v in (0.05, 0.5, 0.5, 5.0):
        h.observe(v)
    assert h.samples() == [
        'x_seconds_bucket{le="0.1"} 1',
        'x_seconds_bucket{le="1"} 3',
        'x_seconds_bucket{le="+Inf"} 4',
        "x_seconds_sum 6.05",
        "x_seconds_count 4",
    ]
    text = m.render()
    assert "posecast_ticks_total 3\n" in text and "posecast_characters 12\n" in text
    assert 'posecast_bml_rejected_total{reason="unknown_lexeme"} 1\n' in text
    assert "# TYPE posecast_tick_lateness_seconds histogram" in text

"""Issue 18, without NATS: the wire form of a shard's tick (parts below the payload limit),
the cluster clock, directory keys, rendezvous hashing, and the gateway's merge (one table,
one sequence), fencing of a shard that lost a character, late and incomplete shards."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import time
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from posecast.service.cluster.bus import (
    BusOptions,
    ClusterClock,
    decode_part,
    encode_parts,
    id_of,
    interest_token,
    key_of,
)
from posecast.service.cluster.gateway import Gateway
from posecast.service.cluster.shard import Shard, rendezvous
from posecast.service.cluster.ticker import tick_of
from posecast.service.settings import Settings
from posecast_protocol.quaternions import pack_wxyz

J = 25


def _rotations(n: int) -> np.ndarray:
    """``(n, J, 4)`` float32 unit quaternions w, x, y, z (seeded by n)."""
    rot = np.random.default_rng(n).normal(size=(n, J, 4))
    return (rot / np.linalg.norm(rot, axis=-1, keepdims=True)).astype(np.float32)


def _arrays(n: int, x0: float = 0.0, idx0: int = 0) -> dict[str, Any]:
    rot = _rotations(n)
    return {
        "indices": np.arange(idx0, idx0 + n, dtype=np.int64),
        "root_pos": np.column_stack([x0 + np.arange(n), np.zeros(n), np.zeros(n)]).astype(
            np.float32
        ),
        "rotations_q16": pack_wxyz(rot).reshape(n, J, 3),
        "face_weights": None,
        "eyes": None,
        "valid": None,
    }


def test_parts_split_below_the_limit_and_round_trip() -> None:
    a = _arrays(1000)
    limit = 64 * 1024
    msgs = encode_parts("s1", "g", 7, 1.25, 3, {"version": 3, "added": [], "removed": []}, a,
                        0.002, limit)  # fmt: skip
    assert len(msgs) > 1 and all(len(m) <= limit for m in msgs)
    parts = [decode_part(m) for m in msgs]
    assert [p.part for p in parts] == list(range(len(msgs)))
    assert parts[0].delta is not None and all(p.delta is None for p in parts[1:])
    words = np.concatenate([p.arrays["rotations_q16"] for p in parts])
    assert words.dtype == np.uint16 and np.array_equal(words, a["rotations_q16"])
    # 8 + 12 + 150 + (valid) bytes a character: what a shard sends without faces
    row = sum(v[:1].nbytes for v in parts[0].arrays.values())
    assert row == 8 + 12 + 25 * 6, row
    assert np.array_equal(np.concatenate([p.arrays["indices"] for p in parts]), a["indices"])
    empty = encode_parts("s1", "g", 8, 1.3, 3, None, _arrays(0), 0.0, limit)
    assert len(empty) == 1 and decode_part(empty[0]).arrays["indices"].shape == (0,)
    with pytest.raises(ValueError, match="not a tick part"):
        decode_part(b"\x93\x01\x02\x03")


def test_the_face_travels_quantized_as_the_protocol_sends_it() -> None:
    """A part carries the face as the wire does (u8 weights, i8 eye steps: 56 bytes a
    character, not 224 as float32); decoded to float32 again, the frame a gateway encodes
    from it is byte for byte the one encoded from the engine's own floats, rows blanked by
    fault isolation (NaN) included."""
    import posecast_protocol as pp

    n = 40
    rng = np.random.default_rng(3)
    a = _arrays(n)
    face = rng.uniform(-0.2, 1.2, (n, 52)).astype(np.float32)  # (clipped to [0, 1] on the wire)
    face[:, 10:20] = 0.0  # (shapes nobody uses: not in the frame's mask)
    eyes = rng.uniform(-1.3, 1.3, (n, 2, 2)).astype(np.float32)  # (beyond +-63.5 deg: clipped)
    valid = np.ones(n, np.bool_)
    valid[[3, 17]] = False
    face[3], eyes[17] = np.nan, np.inf
    a.update(face_weights=face, eyes=eyes, valid=valid)
    (msg,) = encode_parts("s1", "g", 7, 1.25, 3, None, a, 0.0, 1 << 20)
    p = decode_part(msg)
    assert p.arrays["face_weights"].dtype == np.float32 and p.arrays["eyes"].dtype == np.float32
    plain = dict(a, face_weights=None, eyes=None)
    extra = len(msg) - len(encode_parts("s1", "g", 7, 1.25, 3, None, plain, 0.0, 1 << 20)[0])
    assert extra < n * (52 + 4) + 64, extra  # (plus the two arrays' keys and shapes)

    def frame(fw: Any, ey: Any) -> bytes:
        rot = np.zeros((n, J, 4), np.float32)
        rot[..., 0] = 1.0
        return pp.encode_frame(1, 1.25, 3, a["indices"].astype(np.uint16), a["root_pos"], rot,
                               valid=valid, face_weights=fw, eyes=ey)  # fmt: skip

    assert frame(p.arrays["face_weights"], p.arrays["eyes"]) == frame(face, eyes)
    # a shard of a version before this sent the face as float32: still read as it was
    import msgpack

    m = msgpack.unpackb(msg, raw=False)
    del m["a"]["face_u8"], m["a"]["eyes_i8"]
    m["a"]["face_weights"] = [[52], face.tobytes()]
    old = decode_part(msgpack.packb(m, use_bin_type=True))
    assert np.array_equal(old.arrays["face_weights"], face, equal_nan=True)
    assert "eyes" not in old.arrays


def test_clock_keys_rendezvous_and_options() -> None:
    c = ClusterClock(1000.0, 30.0)
    assert c.tick_at(1000.0) == 0 and c.tick_at(1000.0 + 10 / 30) == 10
    assert c.tick_at(1000.0 + 10 / 30 - 1e-6) == 9
    assert tick_of(c, c.time_of(12345)) == 12345
    for cid in ("a", "with:colon", "dot.ted", "x-y_z"):
        assert id_of(key_of(cid)) == cid
        assert ":" not in key_of(cid) and "." not in key_of(cid)
    shards = ["s1", "s2", "s3"]
    ids = [f"c{i}" for i in range(300)]
    first = {c: rendezvous(c, shards) for c in ids}
    assert min(sum(1 for v in first.values() if v == s) for s in shards) > 60
    second = {c: rendezvous(c, ["s1", "s3"]) for c in ids}  # s2 left: only its move
    assert all(second[c] == first[c] for c in ids if first[c] != "s2")
    o = BusOptions("nats://127.0.0.1:4222", prefix="px")
    assert o.subject("tick", "s1") == "px.tick.s1" and o.bucket("directory") == "px-directory"


class _Msg:
    def __init__(self, data: bytes, subject: str = "posecast.tick.s.gwtest") -> None:
        self.data = data
        self.subject = subject


def _gateway(groups: Any = ()) -> tuple[Gateway, list[Any]]:
    """A gateway without NATS; ``groups``: the fan-out's subscription specs. What it
    publishes (its wishes) is in ``gw.sent``."""
    gw = Gateway(Settings(), BusOptions("nats://127.0.0.1:1"), "gwtest")
    gw.clock = ClusterClock(time.time() - 100.0, 30.0)
    told: list[Any] = []

    async def publish(subject: str, data: bytes) -> None:
        told.append((subject, json.loads(data)))

    async def subscribe(subject: str, **kw: Any) -> Any:
        told.append(("SUB", subject))

        async def unsubscribe() -> None:
            told.append(("UNSUB", subject))

        return SimpleNamespace(unsubscribe=unsubscribe)

    gw.nc = SimpleNamespace(publish=publish, subscribe=subscribe)
    gw.sent = told  # type: ignore[attr-defined]
    published: list[Any] = []
    counter = SimpleNamespace(inc=lambda *a: None)
    gw.st = SimpleNamespace(  # type: ignore[assignment]
        host=SimpleNamespace(table_entries=[], table_version=0, tick=0),
        metrics=SimpleNamespace(ticks=counter),
        control=SimpleNamespace(last_tick=(0, 0.0)),
        fanout=SimpleNamespace(
            publish=lambda out, covered=None: published.append(out),
            groups={g: SimpleNamespace(hold=None) for g in groups},
        ),
    )
    for s in ("s1", "s2"):
        sv = gw._shard(s)
        sv.gen, sv.version, sv.seen = "g", 0, time.monotonic() + 3600
    return gw, published


async def _feed(gw: Gateway, shard: str, tick: int, version: int, delta: Any, arrays: Any,
                max_bytes: int = 1 << 20) -> None:  # fmt: skip
    for m in encode_parts(shard, "g", tick, 0.0, version, delta, arrays, 0.0, max_bytes):
        await gw._on_part(_Msg(m))


def test_merge_one_table_fencing_and_late_shards() -> None:
    async def run() -> None:
        gw, out = _gateway()
        gw._dir_update(key_of("a"), {"shard": "s1", "spec": {}}, 1)
        gw._dir_update(key_of("b"), {"shard": "s2", "spec": {}}, 2)
        add_a = {"version": 1, "added": [[0, "a", "A"]], "removed": []}
        add_b = {"version": 1, "added": [[0, "b", "B"]], "removed": []}
        await _feed(gw, "s1", 10, 1, add_a, _arrays(1, 0.0))
        await _feed(gw, "s2", 10, 1, add_b, _arrays(1, 50.0))
        assert gw._complete(10)
        gw._merge(10)
        o = out[-1]
        assert o.tick == 10 and sorted(o.indices.tolist()) == [0, 1]
        assert o.table_delta is not None and {e.id for e in o.table_delta.added} == {"a", "b"}
        pos = {gw.table.entries()[int(i)].id: float(p[0])
               for i, p in zip(o.indices, o.root_pos, strict=True)}  # fmt: skip
        assert pos == {"a": 0.0, "b": 50.0}
        # failover: "a" now belongs to s2; s1 (cut off, still alive) goes on publishing it
        gw._dir_update(key_of("a"), {"shard": "s2", "spec": {}}, 3)
        await _feed(gw, "s1", 11, 1, None, _arrays(1, 0.0))
        add_a2 = {"version": 2, "added": [[1, "a", "A"]], "removed": []}
        both = _arrays(2, 50.0)
        await _feed(gw, "s2", 11, 2, add_a2, both)
        gw._merge(11)
        o = out[-1]
        ids = {gw.table.entries()[[e.index for e in gw.table.entries()].index(int(i))].id:
               float(p[0]) for i, p in zip(o.indices, o.root_pos, strict=True)}  # fmt: skip
        assert ids == {"b": 50.0, "a": 51.0}  # s1's row of "a" was dropped
        assert gw.m_fenced.get("s1") == 1.0
        assert gw.owner_in_table["a"] == "s2"
        # a part of a tick already merged is dropped and counted
        await _feed(gw, "s1", 11, 1, None, _arrays(1, 0.0))
        assert gw.m_late_parts.get("s1") == 1.0
        # s2 sends only one of its two parts: the tick merges without it (late)
        await _feed(gw, "s1", 12, 1, None, _arrays(1, 0.0))
        msgs = encode_parts("s2", "g", 12, 0.0, 2, None, both, 0.0, 4800)
        assert len(msgs) == 2
        await gw._on_part(_Msg(msgs[0]))
        assert not gw._complete(12)
        gw._merge(12)
        assert gw.m_late.get("s2") == 1.0
        assert len(out[-1].indices) == 0  # s1 owns nothing now; s2 was incomplete
        # a gap in a shard's table versions: its rows wait for its whole table
        asked: list[str] = []

        async def resync(sv: Any) -> None:
            asked.append(sv.id)

        gw._resync = resync  # type: ignore[method-assign]
        await _feed(gw, "s2", 13, 5, {"version": 5, "added": [], "removed": []}, both)
        await _feed(gw, "s1", 13, 1, None, _arrays(0))
        gw._merge(13)
        await asyncio.sleep(0)
        assert asked == ["s2"] and len(out[-1].indices) == 0
        assert [o.tick for o in out] == [10, 11, 12, 13]


def test_the_gateway_measures_where_a_ticks_time_goes() -> None:
    async def run() -> None:
        gw, out = _gateway()
        gw._dir_update(key_of("a"), {"shard": "s1", "spec": {}}, 1)
        gw._dir_update(key_of("b"), {"shard": "s2", "spec": {}}, 2)
        tick = gw.clock.tick_at(time.time()) - 1  # (its time 33-67 ms ago)
        stamp = gw.clock.time_of(tick)
        for sid, cid, late in (("s1", "a", 0.004), ("s2", "b", 0.019)):
            delta = {"version": 1, "added": [[0, cid, cid]], "removed": []}
            for m in encode_parts(sid, "g", tick, stamp, 1, delta, _arrays(1), 0.01, 1 << 20,
                                  published=stamp + late):  # fmt: skip
                await gw._on_part(_Msg(m))
        arrived = time.time()
        gw._merge(tick)
        merged = time.time()
        assert len(out[-1].indices) == 2
        # the slowest shard's publication, its last part's arrival, the merge: one each
        assert gw.m_ready.count == gw.m_arrival.count == gw.m_bus.count == gw.m_merge.count == 1
        assert gw.m_ready.sum == pytest.approx(0.019, abs=1e-5)
        assert 0.0 <= gw.m_arrival.sum <= arrived - stamp + 1e-6
        assert gw.m_bus.sum == pytest.approx(gw.m_merge.sum - 0.019, abs=1e-3)
        assert gw.m_bus.sum <= merged - stamp - 0.019 + 1e-6
        assert "posecast_cluster_bus_delay_seconds_count 1" in "\n".join(gw.m_bus.samples())

    asyncio.run(run())


def test_a_late_part_still_brings_its_table_change() -> None:
    """Under load, the part carrying a shard's table change may come after its tick was
    merged (or its tick be incomplete): the change still counts, so the shard's later rows
    map (a gateway once stayed without a shard's characters for good that way)."""

    async def run() -> None:
        gw, out = _gateway()
        asked: list[str] = []

        async def resync(sv: Any) -> None:
            asked.append(sv.id)

        gw._resync = resync  # type: ignore[method-assign]
        gw._dir_update(key_of("a"), {"shard": "s1", "spec": {}}, 1)
        await _feed(gw, "s2", 20, 0, None, _arrays(0))
        gw._merge(20)
        # tick 20's part of s1, with "a" added, arrives after tick 20 was merged
        await _feed(gw, "s1", 20, 1, {"version": 1, "added": [[0, "a", "A"]], "removed": []},
                    _arrays(1, 7.0))  # fmt: skip
        assert gw.m_late_parts.get("s1") == 1.0
        await _feed(gw, "s1", 21, 1, None, _arrays(1, 7.0))
        await _feed(gw, "s2", 21, 0, None, _arrays(0))
        gw._merge(21)
        assert len(out[-1].indices) == 1 and float(out[-1].root_pos[0, 0]) == 7.0
        # a version jump with no delta at all: the whole table is fetched
        await _feed(gw, "s1", 22, 3, None, _arrays(1, 7.0))
        await _feed(gw, "s2", 22, 0, None, _arrays(0))
        gw._merge(22)
        await asyncio.sleep(0)
        assert asked == ["s1"] and len(out[-1].indices) == 0

    asyncio.run(run())

    asyncio.run(run())


def test_q16_on_the_bus_and_the_rest_only_when_wanted() -> None:
    """The bus carries q16 words; a gateway says which of face and float rotations its
    subscriptions need, the shards add them while some gateway wants them; until they
    come, float rotations (f32 and pca frames, world positions) are decoded from the
    words within the q16 bound of the engine's."""
    from posecast.service.fanout import StreamSpec
    from posecast_protocol.frames import Encoding

    q16 = StreamSpec("all", Encoding.Q16, 0, False, 1)
    f32 = StreamSpec("all", Encoding.F32, 0, False, 1)
    world = StreamSpec("all", Encoding.Q16, 0, True, 1)
    face = StreamSpec("all", Encoding.Q16, 0, False, 1, ("body", "face"))
    n = 300
    ref = _rotations(n)
    add = {"version": 1, "added": [[i, f"c{i}", ""] for i in range(n)], "removed": []}
    cases = [
        ((q16,), False, False),
        ((f32,), False, True),
        ((world,), False, True),
        ((f32,), True, True),
        ((q16, face), False, False),
    ]
    for groups, floats_sent, decoded in cases:
        a = _arrays(n)
        if floats_sent:
            a["rotations"] = ref

        async def run(groups: Any = groups, a: Any = a) -> Any:
            gw, out = _gateway(groups)
            for i in range(n):
                gw._dir_update(key_of(f"c{i}"), {"shard": "s1", "spec": {}}, i + 1)
            gw.shards.pop("s2")
            await _feed(gw, "s1", 5, 1, add, a)
            gw._merge(5)
            await asyncio.sleep(0)
            return gw, out[-1]

        gw, o = asyncio.run(run())
        assert np.array_equal(o.rotations_q16, a["rotations_q16"])  # the words, as sent
        want = {"face": any("face" in g.channels for g in groups), "f32": decoded, "sel": "all"}
        subject, told = gw.sent[-1]
        token = interest_token(want["face"], want["f32"], want["sel"])
        assert subject == "posecast.want" and told == {"gw": "gwtest", "n": gw.wish_seq,
                                                       "to": token, **want}  # fmt: skip
        assert ("SUB", f"posecast.tick.*.i.{token}") in gw.sent  # (before the wish)
        assert gw.sent.index(("SUB", f"posecast.tick.*.i.{token}")) < len(gw.sent) - 1
        if floats_sent:
            assert np.array_equal(o.rotations, ref)  # the engine's own floats
        elif decoded:
            got = o.rotations.astype(np.float64)
            sign = np.sign(np.sum(ref * got, axis=-1, keepdims=True))
            err = np.abs(got * sign - ref).max()
            # three components rounded (half a step each), the largest recomputed from them
            assert 0.0 < err <= 1.5 / (16383 * np.sqrt(2.0)) + 1e-6, err
        else:  # no subscription reads float rotations: none decoded
            assert o.rotations.shape == (n, J, 4) and o.rotations.strides[0] == 0
    # a shard adds what some gateway wants, and stops when it says it does not or falls
    # silent for DEAD_AFTER seconds
    sh = Shard(Settings(), BusOptions("nats://127.0.0.1:1"), "s1")
    assert sh.wants() == (False, False)
    for m in (b'{"gw": "g1", "face": true, "f32": false}',
              b'{"gw": "g2", "face": false, "f32": true}',
              b'{"gw": "g3", "face": false, "f32": false}', b"not json", b'{"gw": 1}'):  # fmt: skip
        asyncio.run(sh._on_want(_Msg(m)))
    assert sh.wants() == (True, True)
    asyncio.run(sh._on_want(_Msg(b'{"gw": "g1", "face": false, "f32": false}')))
    assert sh.wants() == (False, True)
    sh.wishes["g2"] = dataclasses.replace(sh.wishes["g2"], at=sh.wishes["g2"].at - 10.0)
    assert sh.wants() == (False, False) and set(sh.wishes) == {"g1", "g3"}


def test_a_blanked_row_of_one_shard_keeps_the_others_valid() -> None:
    """One shard's tick has a row blanked by fault isolation (it sends ``valid`` and its
    float rotations), the other's has none (no ``valid``, q16 only): the merged tick marks
    only that row invalid, with each shard's rows' own floats or decoded words."""

    async def run() -> Any:
        gw, out = _gateway()
        gw._dir_update(key_of("a"), {"shard": "s1", "spec": {}}, 1)
        gw._dir_update(key_of("b"), {"shard": "s1", "spec": {}}, 2)
        gw._dir_update(key_of("c"), {"shard": "s2", "spec": {}}, 3)
        one = _arrays(2)
        one["valid"] = np.array([True, False])
        one["rotations"] = _rotations(2)
        two = _arrays(1, 10.0)
        await _feed(gw, "s1", 3, 1, {"version": 1, "added": [[0, "a", ""], [1, "b", ""]],
                                     "removed": []}, one)  # fmt: skip
        await _feed(gw, "s2", 3, 1, {"version": 1, "added": [[0, "c", ""]], "removed": []}, two)
        gw._merge(3)
        return gw, out[-1]

    gw, o = asyncio.run(run())
    ids = [gw.table.entries()[int(i)].id for i in o.indices]
    assert dict(zip(ids, o.valid.tolist(), strict=True)) == {"a": True, "b": False, "c": True}
    rows = {c: k for k, c in enumerate(ids)}
    assert np.array_equal(o.rotations[rows["a"]], _rotations(2)[0])  # the shard's floats
    got, ref = o.rotations[rows["c"]].astype(np.float64), _rotations(1)[0].astype(np.float64)
    sign = np.sign(np.sum(got * ref, axis=-1, keepdims=True))
    assert np.abs(got * sign - ref).max() <= 1.5 / (16383 * np.sqrt(2.0)) + 1e-6  # decoded


def test_a_handed_over_character_cross_fades_and_keeps_its_index() -> None:
    """Rebalancing: "a" moves from s1 to s2 (the entry says ``moved_from``): its table
    index stays, and its rows ease from s1's copy to s2's over ``CROSS_FADE_SECONDS``;
    a failover's fenced copy (no ``moved_from``) is never blended."""
    from posecast.service.cluster.gateway import CROSS_FADE_SECONDS

    async def run() -> None:
        gw, out = _gateway()
        gw._dir_update(key_of("a"), {"shard": "s1", "spec": {}}, 1)
        await _feed(gw, "s1", 10, 1, {"version": 1, "added": [[0, "a", "A"]], "removed": []},
                    _arrays(1, 0.0))  # fmt: skip
        await _feed(gw, "s2", 10, 0, None, _arrays(0))
        gw._merge(10)
        index = gw.table.index_of["a"]
        # s2 adopts "a" (its copy at x = 10) before the directory names it: fenced
        await _feed(gw, "s1", 11, 1, None, _arrays(1, 0.0))
        await _feed(gw, "s2", 11, 1, {"version": 1, "added": [[0, "a", "A"]], "removed": []},
                    _arrays(1, 10.0))  # fmt: skip
        gw._merge(11)
        assert float(out[-1].root_pos[0][0]) == 0.0  # s1's row only
        gw._dir_update(key_of("a"), {"shard": "s2", "spec": {}, "moved_from": "s1"}, 2)
        xs = []
        frames = round(CROSS_FADE_SECONDS * 30.0)
        for t in range(12, 12 + frames + 3):
            await _feed(gw, "s1", t, 1, None, _arrays(1, 0.0))
            await _feed(gw, "s2", t, 1, None, _arrays(1, 10.0))
            gw._merge(t)
            o = out[-1]
            assert o.indices.tolist() == [index] and o.table_delta is None
            xs.append(float(o.root_pos[0][0]))
        assert all(0.0 < x < 10.0 for x in xs[:frames]), xs
        assert xs == sorted(xs) and xs[-3:] == [10.0, 10.0, 10.0], xs
        assert gw.table.index_of["a"] == index and "a" not in gw.fading
        # the rotations end as s2's, bit for bit
        np.testing.assert_array_equal(out[-1].rotations_q16, _arrays(1, 10.0)["rotations_q16"])
        # a failover: s1 (cut off) still sends "b"; s2's copy replaces it at once
        gw._dir_update(key_of("b"), {"shard": "s1", "spec": {}}, 3)
        t = 12 + frames + 3
        await _feed(gw, "s1", t, 2, {"version": 2, "added": [[1, "b", "B"]], "removed": []},
                    _arrays(2, 0.0))  # fmt: skip
        await _feed(gw, "s2", t, 1, None, _arrays(1, 10.0))
        gw._merge(t)
        gw._dir_update(key_of("b"), {"shard": "s2", "spec": {}}, 4)
        await _feed(gw, "s1", t + 1, 2, None, _arrays(2, 0.0))
        both = _arrays(2, 10.0)
        await _feed(gw, "s2", t + 1, 2, {"version": 2, "added": [[1, "b", "B"]], "removed": []},
                    both)  # fmt: skip
        gw._merge(t + 1)
        assert "b" not in gw.fading
        rows = dict(zip(out[-1].indices.tolist(), out[-1].root_pos[:, 0].tolist(), strict=True))
        assert rows[gw.table.index_of["b"]] == 11.0  # s2's own row, not a blend

    asyncio.run(run())


def test_a_character_being_handed_over_refuses_changes() -> None:
    """While a character moves (and for the grace after), its shard answers changes with
    503 and Retry-After, reads as usual; the others are not touched."""
    import msgpack

    sh = Shard(Settings(), BusOptions("nats://127.0.0.1:1"), "s1")
    sh.moving.add("m1")
    sh.moved_out["m2"] = "s2"
    assert sh._busy("m1") and sh._busy("m2") and sh._busy("other") is None
    assert sh._busy(None) is None
    answers: list[Any] = []

    class Req:
        def __init__(self, method: str, path: str) -> None:
            self.data = msgpack.packb({"m": method, "p": path, "b": b"", "h": []})

        async def respond(self, data: bytes) -> None:
            answers.append(msgpack.unpackb(data, raw=False))

    asyncio.run(sh._http(Req("PUT", "/v1/characters/m1/emotion")))
    a = answers[-1]
    assert a["s"] == 503 and ["retry-after", "1"] in a["h"]
    body = json.loads(a["b"])
    assert body["error"]["code"] == "engine_unavailable" and "'m1'" in body["error"]["message"]
    asyncio.run(sh._http(Req("POST", "/v1/characters/m2/bml?x=1")))
    assert answers[-1]["s"] == 503
    with pytest.raises(ValueError, match="rebalance_rate"):
        Shard(Settings(), BusOptions("nats://127.0.0.1:1"), "s1", rebalance_rate=float("nan"))


def test_a_characters_state_round_trips_on_the_bus(starter_db: Any) -> None:
    import msgpack

    from posecast.engine.simulation import Simulation
    from posecast.service.cluster.shard import decode_state, encode_state

    sim = Simulation(starter_db)
    sim.add_character("x", name="Ex")
    for _ in range(3):
        sim.step()
    state = sim.export_character("x")
    wire = msgpack.packb(encode_state(state), use_bin_type=True)
    back = decode_state(msgpack.unpackb(wire, raw=False))
    assert back.keys() == state.keys()
    for k, v in state.items():
        assert back[k].dtype == v.dtype and back[k].shape == v.shape, k
        np.testing.assert_array_equal(back[k], v, err_msg=k)
    other = Simulation(starter_db)
    assert other.import_character(back).name == "Ex"
    with pytest.raises(ValueError, match="not allowed"):
        decode_state({"a": ["|O", [1], b"\0" * 8]})
    with pytest.raises(ValueError):
        decode_state({"a": ["<f4", [3], b"\0" * 8]})  # 8 bytes are not 3 floats
    with pytest.raises(ValueError):
        decode_state([1, 2])


def test_a_forwarded_request_reaches_the_shards_app_as_a_clients_would() -> None:
    """``shard.asgi_request``: method, decoded path, query, headers and body reach the
    app; its status, headers and body come back; an exception of the app propagates."""
    from starlette.applications import Starlette
    from starlette.responses import JSONResponse
    from starlette.routing import Route

    from posecast.service.cluster.shard import asgi_request

    async def thing(request: Any) -> JSONResponse:
        body = await request.body()
        return JSONResponse({"name": request.path_params["name"], "q": dict(request.query_params),
                             "body": body.decode(), "type": request.headers.get("content-type"),
                             "host": request.headers.get("host"), "method": request.method},
                            status_code=207, headers={"x-echo": "1"})  # fmt: skip

    async def boom(request: Any) -> None:
        raise RuntimeError("the app failed")

    app = Starlette(routes=[Route("/v1/things/{name}", thing, methods=["GET", "PUT"]),
                            Route("/boom", boom)])  # fmt: skip

    async def run() -> None:
        status, headers, body = await asgi_request(
            app, "put", "/v1/things/a%20b?wait=15&x=%C3%A9", [("Content-Type", "text/plain")],
            b"hello",
        )  # fmt: skip
        assert status == 207 and ("x-echo", "1") in headers
        want = {"name": "a b", "q": {"wait": "15", "x": "é"}, "body": "hello",
                "type": "text/plain", "host": "127.0.0.1", "method": "PUT"}  # fmt: skip
        assert json.loads(body) == want
        status, _h, body = await asgi_request(app, "GET", "/nowhere", [], b"")
        assert status == 404 and b"Not Found" in body
        with pytest.raises(RuntimeError, match="the app failed"):
            await asgi_request(app, "GET", "/boom", [], b"")

    asyncio.run(run())


def test_the_claim_passes_of_one_stop_add_up() -> None:
    """A takeover's passes (a claim lost to a stale revision is won by a later pass) add
    up in the heartbeat's ``takeover``: counts summed, each stage the last pass's (the
    first confirmation's); another stop starts afresh."""
    sh = Shard(Settings(), BusOptions("nats://127.0.0.1:1"), "s1")
    sh._note_takeover("s2", 100.0, 9, 7, 6, 1, {"confirmed": 1.6, "claimed": 2.0, "added": 2.4})
    sh._note_takeover("s2", 100.0, 2, 2, 0, 2, {"confirmed": 1.9, "claimed": 2.2, "added": 2.8})
    t = sh.takeover
    assert t is not None
    assert (t["characters"], t["won"], t["from_snapshot"], t["from_spec"]) == (11, 9, 6, 3)
    assert t["seconds"] == {"confirmed": 1.6, "claimed": 2.2, "added": 2.8}
    sh._note_takeover("s2", 200.0, 3, 3, 3, 0, {"confirmed": 1.7, "claimed": 1.9, "added": 2.0})
    assert sh.takeover is not None and sh.takeover["won"] == 3
    assert sh.takeover["seconds"]["added"] == 2.0


def test_interest_what_a_gateway_selects_and_what_a_shard_sends() -> None:
    """A gateway's interest is the union of its subscriptions' selections ("all" wins, and
    too many ids is "all"); a shard sends the rows some live gateway's interest holds (an
    id, a root in an area widened by AREA_MARGIN), every row while one wants all or none
    has told it; a wish that is not one is refused whole."""
    from posecast.service.cluster.bus import (
        AREA_MARGIN,
        MAX_INTEREST_IDS,
        check_interest,
        interest_indices,
        interest_mask,
        interest_of,
    )
    from posecast_protocol.client_messages import Box, Region

    assert interest_of([]) == {"ids": [], "areas": []}
    sel = interest_of([("b", "a"), ("a",), Region(1.0, 2.0, 3.0), Box(0.0, 0.0, 1.0, 1.0)])
    assert sel == {"ids": ["a", "b"], "areas": [["b", 0.0, 0.0, 1.0, 1.0], ["r", 1.0, 2.0, 3.0]]}
    assert interest_of([("a",), "all"]) == "all"
    assert interest_of([tuple(f"c{i}" for i in range(MAX_INTEREST_IDS + 1))]) == "all"
    assert check_interest(json.loads(json.dumps(sel))) == sel
    for bad in ({"ids": [1], "areas": []}, {"ids": [], "areas": [["r", 1.0, 2.0]]},
                {"ids": [], "areas": [["r", 1.0, float("nan"), 3.0]]}, {"ids": []},
                {"ids": [], "areas": [[["r"], 1.0, 2.0, 3.0]]}, "some"):  # fmt: skip
        with pytest.raises(ValueError):
            check_interest(bad)

    index = {"a": 3, "b": 7}
    indices = np.array([3, 5, 7, 9], dtype=np.int64)
    root = np.array(
        [[0, 0, 0], [10, 0, 0], [20, 0, 0], [30 + AREA_MARGIN - 0.01, 0, 5]], np.float32
    )
    both = {"ids": ["b", "elsewhere"], "areas": [["r", 30.0, 5.0, 0.0]]}
    ix = interest_indices(both, index.get)
    assert ix is not None and ix.tolist() == [7]
    assert interest_mask(both, indices, root, ix).tolist() == [False, False, True, True]
    box = {"ids": [], "areas": [["b", 9.0, -1.0, 11.0, 1.0]]}
    mask = interest_mask(box, indices, root, np.zeros(0, np.int64))
    assert mask.tolist() == [False, True, False, False]
    assert interest_indices("all", index.get) is None

    # a shard publishes to each gateway what it wants, once per group of gateways alike
    sh = Shard(Settings(), BusOptions("nats://127.0.0.1:1"), "s1")
    sh.st = SimpleNamespace(  # type: ignore[assignment]
        host=SimpleNamespace(index_of=index.get, table_version=1)
    )
    sent: list[tuple[str, bytes]] = []
    sh.publish = lambda subject, data: sent.append((subject, data))  # type: ignore[method-assign]
    sh.nc = SimpleNamespace(max_payload=1 << 20)
    sh.clock = ClusterClock(0.0, 30.0)
    n = indices.size
    out = SimpleNamespace(
        indices=indices, root_pos=root, rotations=_rotations(n),
        rotations_q16=pack_wxyz(_rotations(n)).reshape(n, J, 3),
        face_weights=np.zeros((n, 52), np.float32), eyes=np.zeros((n, 2, 2), np.float32),
        valid=None, timestamp=10.0, table_delta=None, table_version=1, step_seconds=0.005,
    )  # fmt: skip
    sh._publish_tick(out)  # type: ignore[arg-type]
    assert sent == []  # no gateway has said anything: nobody to send to
    for m in (b'{"gw": "g1", "face": false, "f32": false, "sel": {"ids": ["a"], "areas": []},'
              b' "n": 5}',
              b'{"gw": "g2", "face": true, "f32": false, "sel": "all", "n": 1}',
              b'{"gw": "g3", "face": false, "f32": false, "sel": {"ids": ["a"], "areas": []},'
              b' "n": 2}',
              b'{"gw": "g1", "face": false, "f32": false, "sel": "all", "n": 4}',  # older: ignored
              b'{"gw": "g4", "face": false, "f32": false, "sel": {"ids": 5, "areas": []}}',
              b'{"gw": "g.5", "face": false, "f32": false, "sel": "all"}',  # not a subject token
              b'{"gw": "g6", "face": false, "f32": true}',  # no "sel": an older gateway
              ):  # fmt: skip
        asyncio.run(sh._on_want(_Msg(m)))
    assert set(sh.wishes) == {"g1", "g2", "g3", "g6"}
    sh._publish_tick(out)  # type: ignore[arg-type]
    got = {subject: decode_part(data) for subject, data in sent}
    assert set(got) == {"posecast.tick.s1.g1", "posecast.tick.s1.g2", "posecast.tick.s1.g3",
                        "posecast.tick.s1"}  # fmt: skip
    assert dict(sent)["posecast.tick.s1.g1"] == dict(sent)["posecast.tick.s1.g3"]  # encoded once
    g1, g2, old = got["posecast.tick.s1.g1"], got["posecast.tick.s1.g2"], got["posecast.tick.s1"]
    assert g1.arrays["indices"].tolist() == [3] and set(g1.arrays) == {
        "indices", "root_pos", "rotations_q16"}  # fmt: skip
    assert g1.echo == {"g1": 5, "g3": 2} and g2.echo == {"g2": 1}
    assert g2.arrays["indices"].tolist() == indices.tolist() and "face_weights" in g2.arrays
    assert "rotations" in old.arrays and "face_weights" not in old.arrays
    assert sh.rows_for(sh.wishes["g2"], out) is None  # type: ignore[arg-type]
    # gateways that give their wish's token share one subject: one publication for all
    sent.clear()
    sh.wishes.clear()
    tok = interest_token(False, False, "all")
    for gw_id, n_seq in (("g7", 3), ("g8", 9)):
        m = {"gw": gw_id, "face": False, "f32": False, "sel": "all", "n": n_seq, "to": tok}
        asyncio.run(sh._on_want(_Msg(json.dumps(m).encode())))
    for bad in ("x" * 24, tok.upper(), 5, tok + "0"):  # not a token: the wish is dropped
        m = {"gw": "g9", "face": False, "f32": False, "sel": "all", "to": bad}
        asyncio.run(sh._on_want(_Msg(json.dumps(m).encode())))
    assert set(sh.wishes) == {"g7", "g8"}
    sh._publish_tick(out)  # type: ignore[arg-type]
    assert [subject for subject, _d in sent] == [f"posecast.tick.s1.i.{tok}"]
    assert decode_part(sent[0][1]).echo == {"g7": 3, "g8": 9}


def test_a_new_subscription_waits_for_the_shards_to_apply_its_interest() -> None:
    """A gateway holds a new group's frames until every shard of a tick echoes the wish
    that holds it; a shard that does not echo (it sends every row) does not hold it."""
    from posecast.service.fanout import StreamSpec
    from posecast_protocol.frames import Encoding

    async def run() -> list[Any]:
        gw, _ = _gateway()
        calls: list[Any] = []
        group = SimpleNamespace(hold=None)
        spec = StreamSpec(("c0",), Encoding.Q16, 0, False, 1)
        gw.st.fanout = SimpleNamespace(  # type: ignore[union-attr]
            publish=lambda o, covered=None: calls.append(covered), groups={spec: group}
        )
        gw._dir_update(key_of("c0"), {"shard": "s1", "spec": {}}, 1)
        seq0 = gw.wish_seq
        gw._groups_changed()
        await asyncio.sleep(0)
        assert gw.wish_seq == seq0 + 1 and group.hold == gw.wish_seq
        assert gw.sent[-1][1]["sel"] == {"ids": ["c0"], "areas": []}
        add = {"version": 1, "added": [[0, "c0", ""]], "removed": []}
        # each tick: (s1's echo, s2's echo); None: no echo (a shard that sends every row)
        echoes = {30: (seq0, seq0 + 1), 31: (seq0 + 1, None), 32: (seq0 + 1, seq0 + 1)}
        for tick, (e1, e2) in echoes.items():
            d = add if tick == 30 else None
            for m in encode_parts("s1", "g", tick, 0.0, 1, d, _arrays(1), 0.0, 1 << 20,
                                  echo={"gwtest": e1}):  # fmt: skip
                await gw._on_part(_Msg(m))
            for m in encode_parts("s2", "g", tick, 0.0, 0, None, _arrays(0), 0.0, 1 << 20,
                                  echo=None if e2 is None else {"gwtest": e2}):  # fmt: skip
                await gw._on_part(_Msg(m))
            gw._merge(tick)
        return calls, group.hold  # type: ignore[return-value]

    calls, hold = asyncio.run(run())
    # tick 30: s1 had not applied it (held); 31: s1 had, s2 sends every row; 32: both had
    assert calls[0] < hold and calls[1] >= hold and calls[2] >= hold, (calls, hold)


def test_a_gateway_changing_its_interest_takes_each_tick_from_one_subject() -> None:
    """Its wish changes: it subscribes to the new token's subject before telling the
    shards; until every shard echoes the new wish it listens on both, taking each tick's
    parts from the subject whose part 0 echoes it (the old subject still carries the tick
    for another gateway: counted foreign, not merged twice), then leaves the old one."""
    from posecast.service.fanout import StreamSpec
    from posecast_protocol.frames import Encoding

    async def run() -> None:
        gw, published = _gateway()
        gw.shards.pop("s2")
        group = SimpleNamespace(hold=None)
        gw.st.fanout.groups = {}  # type: ignore[union-attr]
        gw._tell(gw.wants())  # its first subject
        for _ in range(3):
            await asyncio.sleep(0)
        assert gw.told is not None
        old = interest_token(*gw.told)  # (no subscription yet: no character)
        assert gw.sent[0] == ("SUB", f"posecast.tick.*.i.{old}")
        assert gw.sent[1][1]["to"] == old
        seq_old = gw.wish_seq
        spec = StreamSpec(("c0",), Encoding.Q16, 0, False, 1)
        gw.st.fanout.groups = {spec: group}  # type: ignore[union-attr]
        gw._groups_changed()
        for _ in range(3):
            await asyncio.sleep(0)
        new = interest_token(False, False, {"ids": ["c0"], "areas": []})
        assert gw.sent[2] == ("SUB", f"posecast.tick.*.i.{new}") and gw.sent[3][1]["to"] == new
        seq_new = gw.wish_seq
        old_s, new_s = f"posecast.tick.s1.i.{old}", f"posecast.tick.s1.i.{new}"
        gw._dir_update(key_of("c0"), {"shard": "s1", "spec": {}}, 1)
        gw._dir_update(key_of("c1"), {"shard": "s1", "spec": {}}, 2)
        add = {"version": 1, "added": [[0, "c0", ""], [1, "c1", ""]], "removed": []}

        async def feed(tick: int, subject: str, echo: dict[str, int], n: int,
                       d: Any = None) -> None:  # fmt: skip
            # (small parts: a tick in several)
            for m in encode_parts("s1", "g", tick, 0.0, 1, d, _arrays(n), 0.0, 600,
                                  echo=echo):  # fmt: skip
                await gw._on_part(_Msg(m, subject))

        # tick 40: s1 has not applied the new wish: the old subject, echoing the old seq
        await feed(40, old_s, {"gwtest": seq_old, "other": 1}, 2, add)
        gw._merge(40)
        assert published[-1].indices.size == 2
        # tick 41: s1 has; the old subject carries it on for another gateway
        await feed(41, new_s, {"gwtest": seq_new}, 1)
        await feed(41, old_s, {"other": 1}, 2)
        assert gw.m_foreign.get("s1") > 1  # (every part of it)
        gw._merge(41)
        assert published[-1].indices.tolist() == [0]  # the new subject's, once
        for _ in range(3):
            await asyncio.sleep(0)
        assert ("UNSUB", f"posecast.tick.*.i.{old}") in gw.sent
        assert set(gw._tick_subs) == {new}

    asyncio.run(run())


_ANY = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=6),
    lambda inner: (
        st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=5), inner, max_size=4)
    ),
    max_leaves=24,
)
_AREA = st.lists(st.sampled_from(["r", "b", "x"]) | st.floats() | st.integers(-9, 9), max_size=6)
_SEL = st.sampled_from(["all", "some"]) | _ANY | st.fixed_dictionaries(
    {"ids": st.lists(st.text(max_size=4) | st.integers(), max_size=4),
     "areas": st.lists(_AREA, max_size=4)})  # fmt: skip


_TOKEN = st.sampled_from([interest_token(False, False, "all"), "0" * 23]) | _ANY


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=6) | st.integers(), st.booleans(), _ANY, _SEL, st.floats() | _ANY,
       _TOKEN)  # fmt: skip
def test_a_wish_from_the_bus_fuzzed(
    gw: Any, face: bool, f32: Any, sel: Any, n: Any, to: Any
) -> None:
    """Whatever a wish on ``P.want`` holds, the shard keeps it whole or drops it with a
    warning, and the rows it then sends are a mask (or all) without an exception."""
    sh = Shard(Settings(), BusOptions("nats://127.0.0.1:1"), "s1")
    index = {"a": 0, "b": 1}
    sh.st = SimpleNamespace(  # type: ignore[assignment]
        host=SimpleNamespace(index_of=index.get, table_version=1)
    )
    msg = {"gw": gw, "face": face, "f32": f32, "sel": sel, "n": n, "to": to}
    try:
        data = json.dumps(msg, allow_nan=True).encode()
    except (TypeError, ValueError):
        return
    asyncio.run(sh._on_want(_Msg(data)))
    sh.wants()
    out = SimpleNamespace(
        indices=np.array([0, 1, 2], np.int64),
        root_pos=np.zeros((3, 3), np.float32),
    )
    for wish, gws in sh.audiences():
        assert gws and all(sh.wishes[g] == wish or sh.wishes[g].key == wish.key for g in gws)
        assert wish.to is None or (len(wish.to) == 24 and int(wish.to, 16) >= 0)
        mask = sh.rows_for(wish, out)  # type: ignore[arg-type]
        assert mask is None or (mask.dtype == np.bool_ and mask.shape == (3,))


@settings(max_examples=300, deadline=None)
@given(
    st.dictionaries(
        st.sampled_from(["s", "g", "t", "ts", "p", "np", "v", "d", "w", "st", "pt", "a", "x"]),
        st.floats() | _ANY,
        max_size=13,
    ),
    st.lists(st.tuples(st.integers(0, 4000), st.integers(0, 255)), max_size=4),
)
def test_tick_part_decoder_fuzzed(fields: dict[str, Any], flips: list[tuple[int, int]]) -> None:
    """A forged or damaged tick part decodes or is a ValueError (the gateway logs and drops
    it), never another exception."""
    import msgpack

    good = encode_parts("s1", "g", 7, 1.25, 3, None, _arrays(3), 0.002, 1 << 20, echo={"g": 1})[0]
    m = msgpack.unpackb(good, raw=False)
    m.update(fields)
    try:
        blob = bytearray(msgpack.packb(m, use_bin_type=True))
    except OverflowError:  # (an integer msgpack cannot carry: no such message exists)
        return
    for at, value in flips:
        blob[at % len(blob)] = value
    try:
        decode_part(bytes(blob))
    except ValueError:
        pass


def test_a_stale_heartbeat_read_back_is_not_a_live_shard() -> None:
    """A shard's heartbeat entry that the gateway reads afresh (its start, a watch restarted
    after NATS came back) counts from when it was written: a dead shard's old entry does
    not make it alive (a create was once placed on a shard killed minutes before)."""
    gw, _ = _gateway()
    now = time.time()
    beats = {"old": now - 120.0, "new": now - 0.1, "odd": "x", "s1": now, "s2": now}
    gw._shards_snapshot({k: ({"t": t}, i) for i, (k, t) in enumerate(beats.items())})
    assert gw.alive() == ["new", "odd", "s1", "s2"]


def test_a_shard_whose_own_heartbeats_stall_judges_nobody_dead() -> None:
    """While NATS has not taken this shard's own heartbeat for ``BEATS_LATE`` s it makes
    no claim (it may be the one cut off); once they get through again, the shards that
    were alive when its silence began are timed from then, and nobody is judged dead for
    as long again as the silence lasted, up to ``BREAK_GRACE_MAX`` (the others may be back
    later: the real partition, ``test_cluster_network.test_nats_cut_off_judges_nobody_dead``)."""
    from posecast.service.cluster.bus import BEATS_LATE, BREAK_GRACE_MAX, DEAD_AFTER
    from posecast.service.cluster.shard import Peer

    sh = Shard(Settings(), BusOptions("nats://127.0.0.1:1"), "s1")
    now = time.monotonic()
    sh.store = SimpleNamespace(beat_taken=now, beat_break=None)  # type: ignore[assignment]
    sh.started = sh.judge_after = now - 10
    sh.peers = {"s2": Peer("s2", now - 0.2, {}), "gone": Peer("gone", now - 30, {})}
    assert not sh._beats_late()
    sh.store.beat_taken = now - BEATS_LATE - 0.1  # stalled: no claims
    assert sh._beats_late() and sh.breaks == 0
    # 5 s later they get through again; s2 was silent all along, as this shard was
    sh.peers["s2"].seen = now - 5
    sh.store.beat_taken, sh.store.beat_break = now, (now - 5.1, now)
    assert sh._beats_late() and sh.breaks == 1  # (this pass still makes none)
    assert sh.peers["s2"].seen >= now and sh.peers["gone"].seen == now - 30
    assert sh.alive() == ["s1", "s2"]
    # no claim before the others, silenced as long, had as long to get through again
    assert sh.judge_after - now == pytest.approx(DEAD_AFTER + 5.1, abs=0.1)
    assert not sh._beats_late() and sh.breaks == 1  # (one break, counted once)
    # a long silence: the pings open a new connection at most BREAK_GRACE_MAX s into it
    sh.store.beat_break = (now - 60.0, now)
    assert sh._beats_late() and sh.breaks == 2
    assert sh.judge_after - now == pytest.approx(DEAD_AFTER + BREAK_GRACE_MAX, abs=0.1)


def test_a_late_shards_last_tick_stands_in_for_it() -> None:
    """A shard always a little more than half a tick behind (slower, or further away) has
    each tick merged without it: its newest tick that came whole, late, stands in for it
    in the next tick it misses (its characters a tick behind rather than never there),
    once, and not when older than ``STAND_IN_TICKS``; incomplete, it does not."""
    from posecast.service.cluster.gateway import STAND_IN_TICKS

    async def run() -> None:
        gw, out = _gateway()
        gw._dir_update(key_of("a"), {"shard": "s1", "spec": {}}, 1)
        gw._dir_update(key_of("b"), {"shard": "s2", "spec": {}}, 2)
        add_a = {"version": 1, "added": [[0, "a", "A"]], "removed": []}
        add_b = {"version": 1, "added": [[0, "b", "B"]], "removed": []}
        await _feed(gw, "s1", 10, 1, add_a, _arrays(1, 0.0))
        gw._merge(10)  # without s2
        await _feed(gw, "s2", 10, 1, add_b, _arrays(1, 50.0))  # s2's tick 10, late
        assert gw.m_late_parts.get("s2") == 1.0
        xs = []
        for t in range(11, 15):
            await _feed(gw, "s1", t, 1, None, _arrays(1, float(t)))
            gw._merge(t)  # s2's tick t comes after it (late), as in every tick
            o = out[-1]
            ids = {gw.table.entries()[[e.index for e in gw.table.entries()].index(int(i))].id:
                   float(p[0]) for i, p in zip(o.indices, o.root_pos, strict=True)}  # fmt: skip
            xs.append(ids)
            await _feed(gw, "s2", t, 1, None, _arrays(1, 50.0 + t))
        # every merged tick has "b", from s2's tick before it
        assert xs == [{"a": 11.0, "b": 50.0}, {"a": 12.0, "b": 61.0}, {"a": 13.0, "b": 62.0},
                      {"a": 14.0, "b": 63.0}]  # fmt: skip
        assert gw.m_late.get("s2") == 5.0 and gw.m_stand_in.get("s2") == 4.0
        assert _health_tick(gw, "s2") == 13
        # its kept tick 14 stands in once: the next tick it misses as well has no "b"
        await _feed(gw, "s1", 15, 1, None, _arrays(1, 15.0))
        gw._merge(15)
        await _feed(gw, "s1", 16, 1, None, _arrays(1, 16.0))
        gw._merge(16)
        assert len(out[-2].indices) == 2 and len(out[-1].indices) == 1
        # too old (s2 on time in between, then missing again), or not whole: no stand-in
        await _feed(gw, "s2", 16, 1, None, _arrays(1, 66.0))  # (late: kept)
        last = 17 + STAND_IN_TICKS
        for t in range(17, last):
            await _feed(gw, "s1", t, 1, None, _arrays(1, float(t)))
            await _feed(gw, "s2", t, 1, None, _arrays(1, 50.0 + t))
            gw._merge(t)
            assert len(out[-1].indices) == 2
        await _feed(gw, "s1", last, 1, None, _arrays(1, 0.0))
        gw._merge(last)
        assert len(out[-1].indices) == 1, "a tick more than STAND_IN_TICKS old stood in"
        msgs = encode_parts("s2", "g", last, 0.0, 1, None, _arrays(2, 0.0), 0.0, 4800)
        assert len(msgs) == 2
        await gw._on_part(_Msg(msgs[0]))  # one of its two parts, late
        await _feed(gw, "s1", last + 1, 1, None, _arrays(1, 0.0))
        gw._merge(last + 1)
        assert len(out[-1].indices) == 1
        assert gw.m_stand_in.get("s2") == 5.0
        # a kept tick older than the shard's last merged one never stands in (a step back)
        t = last + 2
        await _feed(gw, "s1", t, 1, None, _arrays(1, 0.0))
        gw._merge(t)
        await _feed(gw, "s2", t, 1, None, _arrays(1, 0.0))  # late: kept
        await _feed(gw, "s1", t + 1, 1, None, _arrays(1, 0.0))
        await _feed(gw, "s2", t + 1, 1, None, _arrays(1, 0.0))  # on time
        gw._merge(t + 1)
        assert len(out[-1].indices) == 2
        await _feed(gw, "s1", t + 2, 1, None, _arrays(1, 0.0))
        gw._merge(t + 2)
        assert len(out[-1].indices) == 1 and gw.m_stand_in.get("s2") == 5.0

    asyncio.run(run())


def _health_tick(gw: Gateway, sid: str) -> int | None:
    return next(s["tick"] for s in gw.health()["shards"] if s["id"] == sid)


def test_a_directory_read_older_than_a_shards_own_write_fences_nothing() -> None:
    """After a break, a shard's directory watch starts again with a snapshot read key by
    key; a character it claimed or adopted meanwhile may be read at the revision before
    its own write. That older entry neither fences it nor names its old owner, and a late
    update older than its write is ignored (a partition test once lost a character so)."""
    sh = Shard(Settings(), BusOptions("nats://127.0.0.1:1"), "s1")
    fenced: list[str] = []
    sh._fence = fenced.append  # type: ignore[method-assign]
    mine = {"shard": "s1", "spec": None}
    sh._took("a", 10, mine)
    sh._dir_snapshot({key_of("a"): ({"shard": "s2", "spec": None}, 7),
                      key_of("b"): ({"shard": "s2", "spec": None}, 8)})  # fmt: skip
    assert fenced == ["b"] and sh.owner_of("a") == "s1" and sh.owners["s1"] == 1
    sh._dir_update(key_of("a"), {"shard": "s2", "spec": None}, 9)  # older than ours
    assert fenced == ["b"] and sh.owner_of("a") == "s1"
    sh._dir_update(key_of("a"), {"shard": "s2", "spec": None}, 12)  # newer: it moved on
    assert fenced == ["b", "a"] and sh.owner_of("a") == "s2" and not sh._own_rev


def test_a_scan_reads_every_key_when_the_watcher_delivers_one_again() -> None:
    """nats-py's watcher, under load, once delivered an entry again with another pending
    count, so that a later entry said 0 pending before the bucket's last key had come (a
    heartbeat scan then missed a shard; 5 scans of 400 under CPU load, none of 600 since).
    The scan ends at the bucket's last revision as read first, counts an entry that came
    again once, and then reads on until nothing new comes; deletes are left out."""
    from posecast.service.cluster import store

    def entry(key: str, delta: int, rev: int, op: str | None = None) -> Any:
        value = b"" if op else json.dumps({"k": key}).encode()
        return SimpleNamespace(key=key, delta=delta, revision=rev, operation=op, value=value)

    class Watcher:
        def __init__(self, entries: list[Any]) -> None:
            self.entries = list(entries)

        async def updates(self, timeout: float) -> Any:
            if not self.entries:
                raise TimeoutError
            return self.entries.pop(0)

        async def stop(self) -> None:
            pass

    class KV:
        _stream, _pre = "KV_b", "$KV.b."

        def __init__(self, last: int, entries: list[Any]) -> None:
            async def get_last_msg(stream: str, subject: str) -> Any:
                return SimpleNamespace(seq=last)

            self._js = SimpleNamespace(get_last_msg=get_last_msg)
            self.entries = entries

        async def watch(self, keys: str) -> Watcher:
            return Watcher(self.entries)

    seen = [entry("e3", 2, 104), None, entry("e3", 1, 104), entry("e2", 0, 105),
            entry("e1", 0, 106), entry("gone", 0, 107, "DEL")]  # fmt: skip
    got = asyncio.run(store.scan(KV(104, seen)))
    assert sorted(k for k, _v, _r in got) == ["e1", "e2", "e3"]
    assert {k: r for k, _v, r in got} == {"e1": 106, "e2": 105, "e3": 104}
    # without an entry again, the count is trusted: the scan ends at 0 pending
    plain = [entry("e3", 1, 104), entry("e2", 0, 105), entry("late", 0, 200)]
    assert [k for k, _v, _r in asyncio.run(store.scan(KV(105, plain)))] == ["e3", "e2"]

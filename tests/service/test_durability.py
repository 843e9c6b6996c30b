"""Issue 17, finding 9: state survives a restart of a real ``posecast serve``, by SIGTERM
(the crowd resumes where it was, bit for bit) and by ``kill -9`` (no acknowledged change
lost, at most the last snapshot interval of motion state)."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from conftest import RunningServer
from hypothesis import given, settings
from hypothesis import strategies as st

from posecast.engine.gesture.realizer import Realizer
from posecast.engine.simulation import Simulation
from posecast.formats.database import open_database
from posecast.service.durable import SNAPSHOT_BLOB, decode_snapshot, encode_snapshot
from posecast_client import connect

PRESETS = ["default", "calm", "restless", "fidgety", "stoic"]


def _body(i: int) -> dict[str, Any]:
    return {
        "id": f"p{i:02d}",
        "name": f"Person {i}",
        "profile": {"preset": PRESETS[i % 5], "pause_min": 0.5 + 0.1 * i, "speed": 1.1},
        "emotion": {"evaluation": round(0.8 * np.cos(i), 3),
                    "activation": round(0.8 * np.sin(i), 3)},
        "position": [float(i % 7) * 1.3 - 4.0, 0.0, float(i // 7) * 1.3 - 4.0],
        "heading": round(0.1 * i - 2.0, 3),
        "lod": i % 2,
    }  # fmt: skip


def _public(c: dict[str, Any]) -> dict[str, Any]:
    """What must survive of a character (the table index and creation tick may differ)."""
    return {k: v for k, v in c.items() if k not in ("index", "created_tick")}


def _characters(url: str) -> dict[str, dict[str, Any]]:
    return {c["id"]: _public(c) for c in httpx.get(f"{url}/v1/characters").json()["characters"]}


async def _frames_until_bye(url: str, started: asyncio.Event) -> dict[int, Any]:
    """f32 frames by number (exact float32 poses) until the server closes the socket."""
    out: dict[int, Any] = {}
    client = await connect(url)
    try:
        await client.subscribe("all", encoding="f32")
        started.set()
        async for fr in client.frames(timeout=20.0):
            d = fr.decoded
            out[d.frame_number] = (list(fr.ids), d.root_positions.copy(), d.rotations_wxyz().copy())
    except Exception:
        pass
    finally:
        await client.close()
    return out


async def _some_frames(url: str, n: int) -> dict[int, Any]:
    out: dict[int, Any] = {}
    client = await connect(url)
    try:
        await client.subscribe("all", encoding="f32")
        async for fr in client.frames(timeout=20.0):
            d = fr.decoded
            out[d.frame_number] = (list(fr.ids), d.root_positions.copy(), d.rotations_wxyz().copy())
            if len(out) >= n:
                break
    finally:
        await client.close()
    return out


def _reference(db_file: Path, blob: bytes) -> Simulation:
    """The server's engine rebuilt in this process from its snapshot blob."""
    sim = Simulation(open_database(db_file), tick_rate=30.0, seed=0)
    sim.layers.append(Realizer(sim))
    sim.restore(decode_snapshot(blob))
    return sim


def test_sigterm_resumes_the_crowd_where_it_was(
    serve: Any, tmp_path: Path, starter_db_file: Path
) -> None:
    state = tmp_path / "state"
    a: RunningServer = serve("--state-dir", str(state), "--snapshot-seconds", "1")
    url = a.url
    with httpx.Client(base_url=url, timeout=20.0) as c:
        for i in range(50):
            assert c.post("/v1/characters", json=_body(i)).status_code == 201
        for i in range(0, 50, 5):
            assert c.put(f"/v1/characters/p{i:02d}/emotion",
                         json={"emotions": {"happiness": 0.7}}).status_code == 200  # fmt: skip
            assert c.patch(f"/v1/characters/p{i + 1:02d}",
                           json={"profile": "stoic", "lod": 0}).status_code == 200  # fmt: skip
        assert c.delete("/v1/characters/p49").status_code == 204
        before = _characters(url)
    assert len(before) == 49

    async def stop_while_streaming() -> tuple[dict[int, Any], list[dict[str, Any]]]:
        started = asyncio.Event()
        task = asyncio.create_task(_frames_until_bye(url, started))
        await started.wait()
        # a gesture running at the stop is faded out, interrupted, before the snapshot:
        # its sender hears so before the socket closes
        ctl = await connect(url, endpoint="control")
        await ctl.post_bml("p03", {"id": "long", "behaviors": [
            {"type": "gesture", "id": "g", "lexeme": "beat"},
            {"type": "wait", "id": "w", "max-wait": 30.0}]}, via="socket")  # fmt: skip
        await asyncio.sleep(1.5)
        stopping = asyncio.create_task(asyncio.to_thread(a.stop))
        feedback = await ctl.wait_block("long", "p03", timeout=20.0)
        await ctl.close()
        assert await stopping == 0
        return await task, feedback

    frames_a, feedback = asyncio.run(stop_while_streaming())
    end = [f for f in feedback if f.get("kind") == "blockProgress" and f.get("id") == "long:end"]
    assert end and end[0].get("interrupted") is True, feedback
    assert frames_a
    last = max(frames_a)
    blob = (state / "blobs" / SNAPSHOT_BLOB).read_bytes()
    ref = _reference(starter_db_file, blob)
    # the snapshot is the state after the last frame streamed: its poses are that frame's
    assert ref.tick == last
    ids, root, rot = frames_a[last]
    p = ref.crowd.last_poses
    assert p is not None and p.tick == last
    order = [ref.characters[c].slot for c in ids]
    rows = np.searchsorted(p.slots, order)
    np.testing.assert_array_equal(p.root_pos[rows], root)
    np.testing.assert_array_equal(p.rotations[rows], rot)

    b: RunningServer = serve("--state-dir", str(state), "--snapshot-seconds", "1")
    assert _characters(b.url) == before  # every character, as it was asked to be
    frames_b = asyncio.run(_some_frames(b.url, 20))
    # the same future: the restored engine, stepped in this process, gives the frames the
    # restarted server streams, bit for bit
    first = min(frames_b)
    assert first > last
    by_tick = {}
    while ref.tick < max(frames_b):
        res = ref.step()
        by_tick[res.tick] = res
    for n, (ids, root, rot) in frames_b.items():
        res = by_tick[n]
        rows = np.searchsorted(res.poses.slots, [ref.characters[c].slot for c in ids])
        np.testing.assert_array_equal(res.poses.root_pos[rows], root, err_msg=str(n))
        np.testing.assert_array_equal(res.poses.rotations[rows], rot, err_msg=str(n))
    b.stop()


def test_kill9_loses_no_acknowledged_change(serve: Any, tmp_path: Path) -> None:
    state = tmp_path / "state"
    a: RunningServer = serve("--state-dir", str(state), "--snapshot-seconds", "1")
    url = a.url
    with httpx.Client(base_url=url, timeout=20.0) as c:
        for i in range(30):
            assert c.post("/v1/characters", json=_body(i)).status_code == 201
        time.sleep(2.5)  # a snapshot with the 30 of them
        tick_snap = c.get("/v1/health").json()["tick"]
        # changes after the last snapshot, each acknowledged
        for i in range(30, 35):
            assert c.post("/v1/characters", json=_body(i)).status_code == 201
        for i in (2, 7, 11):
            assert c.delete(f"/v1/characters/p{i:02d}").status_code == 204
        assert c.post("/v1/characters", json={**_body(40), "id": "p07"}).status_code == 201
        for i in (1, 3, 5, 8):
            r = c.patch(f"/v1/characters/p{i:02d}", json={
                "profile": {"preset": "fidgety", "noise_amplitude": 0.3},
                "position": [9.0, 0.5, -9.0], "heading": -1.25, "lod": 3,
                "name": f"Changed {i}"})  # fmt: skip
            assert r.status_code == 200, r.text
        for i in (4, 6, 9, 12):
            emo = {"evaluation": -0.6, "activation": 0.45}
            assert c.put(f"/v1/characters/p{i:02d}/emotion", json=emo).status_code == 200

        async def socket_emotions() -> None:
            client = await connect(url, endpoint="control")
            try:
                for i in (13, 14):
                    await client.set_emotion(f"p{i:02d}", 0.25, -0.75, via="socket")
            finally:
                await client.close()

        asyncio.run(socket_emotions())
        r = c.post("/v1/characters/p15/bml", json={"id": "crash", "behaviors": [
            {"type": "gesture", "id": "g", "lexeme": "beat"},
            {"type": "wait", "id": "w", "max-wait": 60.0}]})  # fmt: skip
        assert r.status_code == 202, r.text
        before = _characters(url)
        tick_kill = c.get("/v1/health").json()["tick"]
    assert a.kill() == -9

    b: RunningServer = serve("--state-dir", str(state), "--snapshot-seconds", "1")
    after = _characters(b.url)
    assert after == before, json.dumps(
        {k: (before.get(k), after.get(k)) for k in set(before) | set(after)
         if before.get(k) != after.get(k)}, indent=1)  # fmt: skip
    # the motion state came back from the last snapshot: at most one snapshot interval
    # (1 s here, 30 ticks; 2.5 s allowed for a loaded machine) before the kill
    h = httpx.get(f"{b.url}/v1/health").json()
    assert h["status"] in ("ok", "degraded")
    restored = h["state"]["restored_from_tick"]
    assert tick_snap <= restored <= tick_kill and tick_kill - restored <= 75, (
        tick_snap, restored, tick_kill)  # fmt: skip
    blk = httpx.get(f"{b.url}/v1/characters/p15/bml/crash").json()
    assert blk["done"] is True
    kinds = [(f["feedback"], f.get("interrupted")) for f in blk["feedback"]]
    assert ("blockProgress", True) in kinds and any(
        "restarted" in f.get("description", "") for f in blk["feedback"]), blk  # fmt: skip
    b.stop()


def test_demo_ids_do_not_come_back_in_their_initial_state(serve: Any, tmp_path: Path) -> None:
    state = tmp_path / "state"
    a: RunningServer = serve("--state-dir", str(state), "--demo", "4", "--no-demo-gestures")
    with httpx.Client(base_url=a.url, timeout=20.0) as c:
        assert c.delete("/v1/characters/demo02").status_code == 204
        assert c.put("/v1/characters/demo01/emotion",
                     json={"evaluation": -0.9, "activation": 0.1}).status_code == 200  # fmt: skip
        before = _characters(a.url)
    a.stop()
    b: RunningServer = serve("--state-dir", str(state), "--demo", "4", "--no-demo-gestures")
    after = _characters(b.url)
    assert "demo02" not in after and after == before
    assert after["demo01"]["emotion"] == {"evaluation": -0.9, "activation": 0.1}
    b.stop()


def test_no_state_keeps_nothing(serve: Any, tmp_path: Path) -> None:
    a: RunningServer = serve("--no-state")
    httpx.post(f"{a.url}/v1/characters", json={"id": "gone"})
    a.stop()
    b: RunningServer = serve("--no-state")
    assert httpx.get(f"{b.url}/v1/characters").json()["count"] == 0
    b.stop()


def test_one_state_directory_one_server(serve: Any, tmp_path: Path) -> None:
    state = tmp_path / "state"
    a: RunningServer = serve("--state-dir", str(state))
    a.url  # noqa: B018 - listening, and holding the state directory
    b: RunningServer = serve("--state-dir", str(state))
    assert b.proc.wait(60) == 2
    assert "in use by another posecast server" in b.log()
    a.stop()


@pytest.mark.parametrize("flag", ["--state-dir"])
def test_an_unusable_state_directory_is_a_clear_error(
    flag: str, serve: Any, tmp_path: Path
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    b: RunningServer = serve(flag, str(blocker / "state"))
    assert b.proc.wait(60) == 2
    assert "state directory" in b.log()


def test_scene_points_vmc_targets_and_recordings_survive(serve: Any, tmp_path: Path) -> None:
    """Scene points, VMC targets added over REST and finished recordings (with their take)
    come back after SIGTERM; a recording still running at a kill -9 comes back failed."""
    state = tmp_path / "state"
    a: RunningServer = serve("--state-dir", str(state))
    with httpx.Client(base_url=a.url, timeout=30.0) as c:
        assert c.post("/v1/characters", json={"id": "rec-me"}).status_code == 201
        r = c.put("/v1/scene/points/stage", json={"position": [1.0, 1.6, 2.5]})
        assert r.status_code == 200, r.text
        r = c.post("/v1/vmc", json={"host": "127.0.0.1", "port": 39981, "character": "rec-me"})
        assert r.status_code == 201, r.text
        vmc_id = r.json()["id"]
        rec = c.post("/v1/recordings", json={"characters": ["rec-me"], "seconds": 0.5}).json()
        done = c.get(f"/v1/recordings/{rec['id']}", params={"wait": 10}).json()
        assert done["status"] == "done" and done["frames"] == 15
        bvh = c.get(f"/v1/recordings/{rec['id']}/export", params={"format": "bvh"}).text
    assert a.stop() == 0

    b: RunningServer = serve("--state-dir", str(state))
    with httpx.Client(base_url=b.url, timeout=30.0) as c:
        assert c.get("/v1/scene/points").json() == {"points": {"stage": [1.0, 1.6, 2.5]}}
        senders = c.get("/v1/vmc").json()
        assert [(s["id"], s["port"], s["character"]) for s in senders] == [
            (vmc_id, 39981, "rec-me")]  # fmt: skip
        again = c.get(f"/v1/recordings/{rec['id']}").json()
        assert {k: again[k] for k in ("status", "frames", "characters", "first_frame")} == {
            k: done[k] for k in ("status", "frames", "characters", "first_frame")}  # fmt: skip
        assert c.get(f"/v1/recordings/{rec['id']}/export",
                     params={"format": "bvh"}).text == bvh  # fmt: skip
        # a gaze at the restored point is scheduled (the realizer knows the target)
        r = c.post("/v1/characters/rec-me/bml", json={"id": "look", "behaviors": [
            {"type": "gaze", "id": "g", "target": "stage"}]})  # fmt: skip
        assert r.status_code == 202 and not r.json()["warnings"], r.text
        long = c.post("/v1/recordings", json={"characters": ["rec-me"], "seconds": 30}).json()
        time.sleep(1.0)
    assert b.kill() == -9

    c2: RunningServer = serve("--state-dir", str(state))
    with httpx.Client(base_url=c2.url, timeout=30.0) as c:
        failed = c.get(f"/v1/recordings/{long['id']}").json()
        assert failed["status"] == "failed" and "stopped" in failed["error"]
        assert c.get(f"/v1/recordings/{rec['id']}").json()["status"] == "done"
        assert c.delete(f"/v1/vmc/{vmc_id}").status_code == 204
        assert c.delete(f"/v1/recordings/{rec['id']}").status_code == 204
    c2.stop()
    d: RunningServer = serve("--state-dir", str(state))
    with httpx.Client(base_url=d.url, timeout=30.0) as c:
        assert c.get("/v1/vmc").json() == []
        assert c.get(f"/v1/recordings/{rec['id']}").status_code == 404
    d.stop()


def test_a_damaged_snapshot_costs_the_motion_only(serve: Any, tmp_path: Path) -> None:
    """A snapshot that cannot be read (damaged, or of another database) is ignored: the
    characters come back from their records, starting afresh."""
    state = tmp_path / "state"
    a: RunningServer = serve("--state-dir", str(state))
    httpx.post(f"{a.url}/v1/characters", json=_body(1))
    before = _characters(a.url)
    assert a.stop() == 0
    (state / "blobs" / SNAPSHOT_BLOB).write_bytes(b"PK\x03\x04 not a zip at all")
    b: RunningServer = serve("--state-dir", str(state))
    assert _characters(b.url) == before
    h = httpx.get(f"{b.url}/v1/health").json()
    assert h["status"] == "ok" and h["state"]["restored_from_tick"] is None
    assert "engine snapshot cannot be used" in b.log()
    b.stop()


def test_snapshot_blob_round_trip_old_format_and_damage() -> None:
    """Every kind of array a snapshot holds comes back equal, writable and aligned; an
    older ``.npz`` snapshot still reads; a cut or forged blob is a ValueError."""
    import io

    arrays = {
        "f": np.arange(12, dtype=np.float32).reshape(3, 4),
        "i": np.array(7, np.int64),
        "b": np.array([True, False, True]),
        "u": np.array(["a", "bcd", ""], dtype=str),
        "e": np.zeros((0, 25), np.float64),
        "s": np.arange(10, dtype=np.int16)[::2],  # not contiguous
    }
    blob = encode_snapshot(arrays)
    back = decode_snapshot(blob)
    assert list(back) == list(arrays)
    for k, v in arrays.items():
        assert back[k].dtype == v.dtype and back[k].shape == v.shape, k
        assert np.array_equal(back[k], v) and back[k].flags.writeable, k
        assert back[k].ctypes.data % back[k].dtype.alignment == 0, k
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    old = decode_snapshot(buf.getvalue())
    assert all(np.array_equal(old[k], v) for k, v in arrays.items())
    for bad in (blob[:-3], blob[:12], blob[:14] + b"{" + blob[15:]):
        with pytest.raises(ValueError):
            decode_snapshot(bad)
    with pytest.raises(ValueError, match="Python objects"):
        encode_snapshot({"o": np.array([{}], dtype=object)})


def _snapshot_blob() -> bytes:
    return encode_snapshot({"f": np.arange(6, dtype=np.float32).reshape(2, 3),
                            "u": np.array(["ab", "c"]), "t": np.array(3, np.int64)})  # fmt: skip


@settings(max_examples=300, deadline=None)
@given(
    st.lists(st.tuples(st.integers(0, 400), st.integers(0, 255)), max_size=6),
    st.integers(0, 400),
)
def test_snapshot_decoder_fuzzed_bytes(flips: list[tuple[int, int]], cut: int) -> None:
    """A damaged snapshot blob (bytes changed, cut short) decodes or is a ValueError."""
    blob = bytearray(_snapshot_blob())
    for at, value in flips:
        blob[at % len(blob)] = value
    try:
        decode_snapshot(bytes(blob[: len(blob) - cut % len(blob)]))
    except ValueError:
        pass


_JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=5), inner, max_size=4)
    ),
    max_leaves=20,
)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.text(max_size=6), st.text(max_size=12), _JSON, _JSON, _JSON),
                max_size=4))  # fmt: skip
def test_snapshot_decoder_fuzzed_headers(entries: list[tuple[Any, ...]]) -> None:
    """Forged headers ([name, dtype, shape, offset, nbytes] of any JSON) are a ValueError,
    never another exception or a read outside the blob."""
    from posecast.service.durable import SNAPSHOT_MAGIC

    head = json.dumps([list(e) for e in entries]).encode()
    blob = SNAPSHOT_MAGIC + len(head).to_bytes(8, "little") + head + bytes(64)
    try:
        out = decode_snapshot(blob)
    except ValueError:
        return
    assert all(a.nbytes <= 64 for a in out.values())

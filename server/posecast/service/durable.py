"""What the server keeps across restarts, on a :class:`~.store.StateStore`.

**Records, on every accepted change** (before the change is acknowledged): each
character's spec (name, profile, emotion, position, heading, level of detail, seed, and
the serial of its creation), scene points, VMC targets, recordings (their metadata, and
a finished take as a blob) and the BML blocks accepted but not yet ended.

**An engine snapshot every** ``snapshot_seconds`` (``Simulation.snapshot``: every motion
program, generator state and cache, the tick), taken in the tick's thread between two
steps and written by a worker thread as one blob (:func:`encode_snapshot`: the raw arrays
after a JSON header; older ``.npz`` snapshots still read).

**On start** (:meth:`Durability.restore`): the snapshot's engine state is restored (the
crowd resumes where it was), then reconciled with the records, which are newer: a
character created since the snapshot is added afresh, one deleted since is removed, one
changed since gets its recorded profile, emotion (its target: it eases there),
placement and level of detail. Blocks that were running end with feedback saying they
were interrupted by the restart.

**On SIGTERM** (:meth:`Durability.shutdown`, before the sockets are closed): running
gestures are interrupted and faded out (their listeners get the interrupted ends), the
ticker stops, and a last snapshot is taken of the state after the last tick streamed:
the restarted server's first frame is the tick after it, computed from exactly that
state. After ``kill -9`` the motion state of at most the last snapshot interval is
lost (frame numbers resume from the snapshot's tick), never a record.
"""

from __future__ import annotations

import asyncio
import io
import json
import logging
import math
import time
import uuid
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from posecast.engine.idle.profile import Profile
from posecast.engine.simulation import Simulation

from .host import CharacterSpec, EngineHost
from .store import StateStore

if TYPE_CHECKING:
    from posecast.engine.gesture.realizer import Realizer

    from .characters import CharacterRecord, Roster
    from .clock import ServerClock
    from .control import Control, Listener
    from .settings import Settings
    from .ticker import Ticker


class ServiceState(Protocol):
    """The parts of ``state.ServiceState`` that durability reads and drives (a protocol, so
    that this module does not import ``state``, which owns it)."""

    clock: ServerClock
    #: The cluster this process is a gateway of, or None (``service.cluster.gateway``).
    cluster: Any
    control: Control
    host: EngineHost
    realizer: Realizer | None
    roster: Roster
    settings: Settings
    sim: Simulation
    ticker: Ticker

    def spawn(self, coro: Any) -> asyncio.Task[Any]: ...


log = logging.getLogger("posecast.durable")

#: Blob of the engine snapshot (its name kept from the ``.npz`` format, so that a state
#: store written before reads on).
SNAPSHOT_BLOB = "engine/snapshot.npz"
#: Longest a shutdown waits for interrupted gestures to fade out, seconds.
DRAIN_SECONDS = 2.0


def new_serial() -> str:
    """A fresh creation serial: tells two characters of one id apart across a restart."""
    return uuid.uuid4().hex[:16]


def spec_record(rec: CharacterRecord) -> dict[str, Any]:
    """The JSON record of a character (``character`` kind)."""
    s = rec.spec
    return {
        "id": s.id,
        "name": s.name,
        "profile": s.profile.to_dict(),
        "emotion": list(s.emotion),
        "position": list(s.position),
        "heading": s.heading,
        "lod": s.lod,
        "seed": s.seed,
        "serial": s.serial,
        "created_tick": rec.created_tick,
    }


def spec_of(d: dict[str, Any]) -> CharacterSpec:
    """The spec of a ``character`` record (ValueError if it cannot be one)."""
    e, p = d["emotion"], d["position"]
    return CharacterSpec(
        id=str(d["id"]),
        name=str(d["name"]),
        profile=Profile.from_dict(d["profile"]),
        emotion=(float(e[0]), float(e[1])),
        position=(float(p[0]), float(p[1]), float(p[2])),
        heading=float(d["heading"]),
        lod=int(d["lod"]),
        seed=None if d.get("seed") is None else int(d["seed"]),
        serial=str(d.get("serial") or new_serial()),
    )


#: The first bytes of an engine snapshot (then a little-endian u64 header length, the
#: JSON header ``[[name, dtype, shape, offset, nbytes], ...]`` and the arrays' raw bytes,
#: each at an offset from the end of the header that is a multiple of 16).
SNAPSHOT_MAGIC = b"\x93PCSNAP1"


def encode_snapshot(arrays: dict[str, Any]) -> bytes:
    """The arrays (numeric, bool or fixed-width text; no objects) as one blob: their raw
    bytes after a JSON header. It replaced ``np.savez`` (a zip with a CRC per array: 33
    ms of CPU for a 5,000-character crowd's 16 MB, against about 5 ms)."""
    header = []
    chunks: list[Any] = []
    offset = 0
    for name, value in arrays.items():
        a = np.asarray(value)
        a = a if a.flags.c_contiguous else a.copy()  # (ascontiguousarray makes 0-d 1-d)
        if a.dtype.hasobject:
            raise ValueError(f"snapshot array {name!r} holds Python objects")
        pad = -offset % 16
        if pad:
            chunks.append(bytes(pad))
            offset += pad
        header.append([name, a.dtype.str, list(a.shape), offset, a.nbytes])
        chunks.append(a.reshape(-1).view(np.uint8).data if a.size else b"")
        offset += a.nbytes
    head = json.dumps(header).encode()
    return b"".join([SNAPSHOT_MAGIC, len(head).to_bytes(8, "little"), head, *chunks])


def decode_snapshot(data: bytes) -> dict[str, Any]:
    """The arrays of :func:`encode_snapshot` (copies, writable), or of an older ``.npz``
    snapshot; ValueError if ``data`` is neither (or is cut short)."""
    if not data.startswith(SNAPSHOT_MAGIC):
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    start = len(SNAPSHOT_MAGIC) + 8
    n = int.from_bytes(data[len(SNAPSHOT_MAGIC) : start], "little")
    try:
        header = json.loads(data[start : start + n])
    except ValueError as e:
        raise ValueError(f"a snapshot whose header is not JSON: {e}") from None
    base = start + n
    if not isinstance(header, list) or n > len(data) - start:
        raise ValueError("a snapshot cut short in its header")
    out: dict[str, Any] = {}
    for entry in header:
        try:
            name, dtype, shape, offset, nbytes = entry
            # (np.dtype parses some strings as Python: "," is a SyntaxError)
            dt = np.dtype(str(dtype))
            ok = all(type(v) is int and v >= 0 for v in (*shape, offset, nbytes))
        except Exception:
            raise ValueError(f"not a snapshot array: {str(entry)[:80]}") from None
        if not ok or dt.hasobject or base + offset + nbytes > len(data):
            raise ValueError(f"snapshot array {name!r} is cut short or not an array")
        count = math.prod(shape)
        if count * dt.itemsize != nbytes or (count and not dt.itemsize):
            raise ValueError(f"snapshot array {name!r}: {nbytes} bytes for shape {shape}")
        a = np.frombuffer(data, dt, count, base + offset) if count else np.zeros(0, dt)
        out[str(name)] = a.reshape(shape).copy()
    return out


class Durability:
    """The store of one server and what goes in and out of it.

    Args:
        store: where (``SqliteStore`` in the state directory, or ``MemoryStore``).
        snapshot_seconds: seconds between engine snapshots (0: none but the last one).
        clock: monotonic seconds (tests).
    """

    def __init__(
        self,
        store: StateStore,
        snapshot_seconds: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.store = store
        self.snapshot_seconds = snapshot_seconds
        self.clock = clock
        #: What the start found: the state existed before (the demo crowd is not added
        #: again), characters restored, from a snapshot of which tick, blocks ended.
        self.resumed = False
        self.restored_characters = 0
        self.snapshot_tick: int | None = None
        self.interrupted_blocks = 0
        self.snapshots_written = 0
        self.last_snapshot_at: float | None = None
        self.last_snapshot_bytes = 0
        self.draining = False
        self._task: asyncio.Task[None] | None = None
        self._blocks: dict[str, set[str]] = {}  # character -> keys of its running blocks

    @property
    def durable(self) -> bool:
        return bool(self.store.durable)

    # ------------------------------------------------------------------ records
    def character_saved(self, rec: CharacterRecord) -> None:
        self.store.put("character", rec.spec.id, spec_record(rec))

    def character_deleted(self, char_id: str) -> None:
        self.store.delete("character", char_id)
        for key in self._blocks.pop(char_id, ()):  # its blocks end with it
            self.store.delete("block", key)

    def block_started(
        self, char: str, block_id: str, tick: int, listeners: Sequence[Listener] = ()
    ) -> None:
        """Record a running block, with the routes of its listeners outside this process
        (a gateway's sessions: told of its interrupted end if this process stops)."""
        key = f"{char}\x1f{block_id}"
        to = [ls.route() for ls in listeners if ls.address is not None]
        d: dict[str, Any] = {"character": char, "block": block_id, "tick": tick}
        if to:
            d["to"] = to
        self.store.put("block", key, d)
        self._blocks.setdefault(char, set()).add(key)

    def block_ended(self, char: str, block_id: str) -> None:
        key = f"{char}\x1f{block_id}"
        keys = self._blocks.get(char)
        if keys is not None and key in keys:
            keys.discard(key)
            if not keys:
                del self._blocks[char]
            self.store.delete("block", key)

    def put(self, kind: str, key: str, value: dict[str, Any]) -> None:
        self.store.put(kind, key, value)

    def delete(self, kind: str, key: str) -> None:
        self.store.delete(kind, key)

    # ------------------------------------------------------------------ start
    def restore(self, st: ServiceState) -> None:
        """Bring back what the store holds (before the ticker starts; see the module
        docstring). Marks the state as existing from now on."""
        store = self.store
        self.resumed = bool(store.records("meta").get("server"))
        records = store.records("character")
        specs: dict[str, CharacterSpec] = {}
        created: dict[str, int] = {}
        for key, d in records.items():
            try:
                specs[key] = spec_of(d)
                created[key] = int(d.get("created_tick", 0))
            except (KeyError, TypeError, ValueError, IndexError) as e:
                log.error("state: character %r cannot be restored (%s); dropped", key, e)
                store.delete("character", key)
        sim = st.sim
        blob = store.get_blob(SNAPSHOT_BLOB)
        if blob is not None:
            try:
                arrays = decode_snapshot(blob)
                # tried on a scratch simulation first: a snapshot that does not fit (another
                # database, tick rate or format; a damaged file) leaves the engine as it is
                sim.blank().restore(arrays)
                sim.restore(arrays)
                self.snapshot_tick = sim.tick
            except Exception as e:  # (SnapshotError, a bad zip, a missing array, ...)
                log.warning("state: the engine snapshot cannot be used (%s: %s); characters "
                            "start afresh", type(e).__name__, e)  # fmt: skip
        self._reconcile(sim, specs)
        st.host.adopt()
        for cid, spec in specs.items():
            from .characters import CharacterRecord

            rec = CharacterRecord(spec, created.get(cid, 0), st.host.index_of(cid))
            st.roster.adopt(rec)
        self.restored_characters = len(specs)
        self._end_blocks(st)
        if st.realizer is not None:
            for name, d in store.records("point").items():
                try:
                    st.realizer.set_point(name, d["position"])
                except (KeyError, ValueError, TypeError) as e:
                    log.error("state: scene point %r cannot be restored (%s); dropped", name, e)
                    store.delete("point", name)
        store.put("meta", "server", {"first_start": store.records("meta").get(
            "server", {}).get("first_start", time.time()), "last_start": time.time()})  # fmt: skip
        if specs or self.snapshot_tick is not None:
            log.info("state: %d characters restored%s", len(specs),
                     f" (engine snapshot of tick {self.snapshot_tick})"
                     if self.snapshot_tick is not None else "")  # fmt: skip

    def _reconcile(self, sim: Simulation, specs: dict[str, CharacterSpec]) -> None:
        """Make the simulation hold exactly the characters of ``specs``, as they say."""
        for cid, info in list(sim.characters.items()):
            spec = specs.get(cid)
            if spec is None or info.meta.get("serial") != spec.serial:
                sim.remove_character(cid)  # deleted (or made anew) after the snapshot
        for cid, spec in specs.items():
            if cid not in sim.characters:
                info = sim.add_character(cid, spec.profile, seed=spec.seed, emotion=spec.emotion,
                                         position=spec.position, heading=spec.heading,
                                         lod=spec.lod, name=spec.name)  # fmt: skip
                info.meta["serial"] = spec.serial
                continue
            reconcile_character(sim, spec)

    def _end_blocks(self, st: ServiceState) -> None:
        """Blocks that ran when the server stopped: each ends, interrupted, with a
        warning saying why (``GET .../bml/{block}`` shows it; a gateway's session that
        sent it is told)."""
        running = self.store.records("block")
        for key in running:
            self.store.delete("block", key)
        self.interrupted_blocks += st.control.interrupted(
            list(running.values()), "the server restarted while this block ran; it was "
            "interrupted", st.sim.tick, st.clock.now(),
        )  # fmt: skip
        if self.interrupted_blocks:
            log.info("state: %d BML blocks were running at the stop: ended as interrupted",
                     self.interrupted_blocks)  # fmt: skip

    # ------------------------------------------------------------------ snapshots
    def start(self, st: ServiceState) -> None:
        """Start the periodic snapshots (after the ticker)."""
        if self.durable and self.snapshot_seconds > 0:
            self._task = st.spawn(self._loop(st))

    async def _loop(self, st: ServiceState) -> None:
        while True:
            await asyncio.sleep(self.snapshot_seconds)
            try:
                await self.snapshot(st)
            except asyncio.CancelledError:
                raise
            except Exception:  # a full disk must not stop the server: try again later
                log.exception("state: the engine snapshot could not be written")

    async def snapshot(self, st: ServiceState) -> None:
        """Copy the engine state between two ticks (``Simulation.capture``), then build
        the arrays and write them in a worker thread."""
        finish = await st.host.call(lambda sim: sim.capture())
        await asyncio.to_thread(self._write, finish)

    def _write(self, finish: Callable[[], dict[str, Any]]) -> None:
        data = encode_snapshot(finish())
        self.store.put_blob(SNAPSHOT_BLOB, data)
        self.snapshots_written += 1
        self.last_snapshot_at = self.clock()
        self.last_snapshot_bytes = len(data)

    # ------------------------------------------------------------------ stop
    async def shutdown(self, st: ServiceState) -> None:
        """SIGTERM: fade out running gestures, stop the ticker, write the last snapshot
        (see the module docstring). Call before the sockets are closed."""
        self.draining = True
        if self._task is not None:
            self._task.cancel()
        # a cluster gateway has no engine of its own (its host never ticks, so a call to
        # it would wait for good): its gestures fade out on the shards
        realizer = st.realizer if st.cluster is None else None
        t_end = self.clock() + DRAIN_SECONDS
        try:
            while realizer is not None and self.clock() < t_end:
                left = await st.host.call(lambda sim: _interrupt_all(sim, realizer))
                if left == 0:
                    break
        except Exception as e:  # the engine stopped already
            log.warning("state: gestures could not be drained (%s)", e)
        await st.ticker.stop()
        if self.durable:
            finish = st.sim.capture()  # the ticker has stopped: no step runs meanwhile
            await asyncio.to_thread(self._write, finish)
            log.info("state: engine snapshot of tick %d written (%d bytes)", st.sim.tick,
                     self.last_snapshot_bytes)  # fmt: skip

    def close(self) -> None:
        self.store.close()


def reconcile_character(sim: Simulation, spec: CharacterSpec) -> None:
    """Make character ``spec.id`` of ``sim`` (restored from a snapshot) say what its
    record says: profile, emotion, placement, level of detail and name changed after the
    snapshot are the record's (the records are newer)."""
    cid = spec.id
    info = sim.get(cid)
    if info.profile != spec.profile:
        sim.set_profile(cid, spec.profile)
    slot = info.slot
    target = sim.crowd.emotion_target[slot]
    if (float(target[0]), float(target[1])) != spec.emotion:
        sim.set_emotion(cid, *spec.emotion)
    if sim.placement(cid) != (spec.position, spec.heading):
        sim.set_placement(cid, spec.position, spec.heading)
    if int(sim.crowd.lod[slot]) != spec.lod:
        sim.set_lod(cid, spec.lod)
    info.name = spec.name


def _interrupt_all(sim: Simulation, realizer: Any) -> int:
    """Interrupt every unfinished block; returns the gesture rows still playing."""
    for cid in list(sim.characters):
        for bid in realizer.active_blocks(cid):
            realizer.interrupt(bid)
    return int(realizer.layers.num_rows)

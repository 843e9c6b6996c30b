"""The engine's front door: named characters over a ``Crowd``, one ``step`` per tick.

``Simulation`` owns the tick counter (the engine's only clock), maps character ids to
crowd slots, and steps the whole crowd once per tick: what changes between two steps shows
in the next step's output (the service queues its requests for that moment, ``host``). It
is pure: no sockets, no asyncio, no wall clock. The service layer calls it from its ticker;
offline tools call it in a loop.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core.feedback import FeedbackEvent
from posecast.engine.database.motiondb import MotionDB, Posture
from posecast.engine.face.model import Face, FaceParams, Faces
from posecast.engine.idle import faults as F
from posecast.engine.idle.crowd import Crowd, Event, Overlay, Phase, Poses
from posecast.engine.idle.faults import Fault
from posecast.engine.idle.library import IdleLibrary, build_library
from posecast.engine.idle.profile import Profile


class UnknownCharacter(KeyError):
    """No character has that id."""

    def __str__(self) -> str:
        return f"unknown character {self.args[0]!r}"


@dataclass
class CharacterInfo:
    """What the engine knows of a character besides its motion state."""

    id: str
    slot: int
    seed: int
    profile: Profile
    name: str = ""
    created_tick: int = 0
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass
class TickResult:
    """The output of one tick: poses of every character and the events it produced."""

    tick: int
    poses: Poses
    ids: NDArray[np.object_]  # (N,) character ids, in the order of poses.slots (read-only)
    events: list[FeedbackEvent]  # the layers' BML feedback, in the order they fired
    face: Faces | None = None  # the faces of the same characters (None: faces are off)
    #: ``(N,)`` bool, False for rows blanked by fault isolation (None: every row valid).
    valid: NDArray[np.bool_] | None = None
    #: The characters isolated this tick (``engine.idle.faults``).
    faults: list[Fault] = field(default_factory=list)
    #: The motion programs' decisions of this tick, ``(character id, Event)`` in slot
    #: order, when ``Simulation.record_decisions`` is on (else empty).
    decisions: list[tuple[str, Event]] = field(default_factory=list)


@dataclass(frozen=True)
class MotionState:
    """What a character's motion program is doing now (``Simulation.motion_state``).

    Attributes:
        phase: ``"rest"``, ``"shift"`` (a balance shift) or ``"supplemental"``.
        clip: the database clip playing (held at its last frame while resting).
        posture: the resting posture the character stands in (``"left"``, ``"right"``,
            ``"both"``: where its weight is; during a shift, the one it leaves).
        next_decision_tick: the tick at which the rest or the clip ends and the program
            decides again.
        emotion: ``(evaluation, activation)`` now (smoothed towards ``emotion_target``).
        emotion_target: the emotion last asked for.
    """

    phase: str
    clip: int
    posture: str
    next_decision_tick: int
    emotion: tuple[float, float]
    emotion_target: tuple[float, float]


#: A layer provider: called each tick with (simulation, tick) and returning an Overlay
#: (or None) plus the feedback events it produced. The gesture realizer is one.
LayerProvider = Callable[["Simulation", int], tuple[Overlay | None, list[FeedbackEvent]]]


def _header(arrays: dict[str, NDArray[Any]]) -> tuple[str, str, int, int, str, int]:
    """``(id, name, seed, creation tick, serial, tick)`` of an ``export_character``
    (SnapshotError if it is not one)."""
    from posecast.engine.idle.persist import SnapshotError

    try:
        return (
            str(np.asarray(arrays["sim.id"])),
            str(np.asarray(arrays["sim.name"])),
            int(np.asarray(arrays["sim.seed"])),
            int(np.asarray(arrays["sim.created"])),
            str(np.asarray(arrays["sim.serial"])),
            int(np.asarray(arrays["sim.tick"])),
        )
    except (KeyError, TypeError, ValueError) as e:
        raise SnapshotError(f"not a character's state: {e}") from None


def characters_in_snapshot(
    arrays: dict[str, NDArray[Any]], ids: list[str] | None = None
) -> dict[str, NDArray[Any]]:
    """The characters ``ids`` (default: all) of a :meth:`Simulation.snapshot`, read from
    its arrays without restoring it, as one batch for :meth:`Simulation.import_batch`:
    ``crowd.*`` (``persist.rows_of_snapshot``), ``sim.ids``, ``sim.names``,
    ``sim.seeds``, ``sim.created``, ``sim.serials`` and ``sim.tick`` (the snapshot's,
    per character), one row per character, in the snapshot's slot order. Ids it does not
    hold are left out (``sim.ids`` says which came).

    Raises:
        engine.idle.persist.SnapshotError: missing or malformed arrays.
    """
    from posecast.engine.idle import persist

    try:
        all_ids = [str(v) for v in np.asarray(arrays["sim.ids"]).tolist()]
        slots = np.asarray(arrays["sim.slots"], np.int64)
        tick = int(np.asarray(arrays["sim.tick"]))
        cols = {k: np.asarray(arrays[f"sim.{k}"]) for k in ("names", "seeds", "created")}
        serials = np.asarray(arrays.get("sim.serials", np.array([""] * len(all_ids))))
    except (KeyError, TypeError, ValueError) as e:
        raise persist.SnapshotError(f"not a simulation's snapshot: {e}") from None
    if slots.shape != (len(all_ids),):
        raise persist.SnapshotError("the snapshot's ids and slots do not match")
    rows = np.arange(len(all_ids))
    if ids is not None:
        want = set(ids)
        rows = np.array([i for i, c in enumerate(all_ids) if c in want], np.int64)
    order = rows[np.argsort(slots[rows], kind="stable")]
    crowd = {k[6:]: v for k, v in arrays.items() if k.startswith("crowd.")}
    out = {f"crowd.{k}": v for k, v in persist.rows_of_snapshot(crowd, slots[order]).items()}
    out.update({
        "sim.ids": np.array([all_ids[i] for i in order.tolist()], dtype=str),
        "sim.names": cols["names"][order],
        "sim.seeds": cols["seeds"][order],
        "sim.created": cols["created"][order],
        "sim.serials": serials[order],
        "sim.tick": np.full(order.size, tick, np.int64),
    })  # fmt: skip
    return out


class Simulation:
    """Characters by id, stepped together.

    Args:
        db: the shared motion database.
        tick_rate: ticks per second.
        seed: the simulation's seed; each character's generator derives from it and the
            character's id unless a seed is given for that character.
        library: derived tables of ``db`` (shared when several simulations use one db).
        backend: the crowd's pose pipeline, ``"auto"``, ``"numpy"`` or ``"numba"``
            (``idle.kernels.backend``); the faces' too.
        wide_vectors: 512-bit vectors for the compiled pipeline on AVX-512 CPUs.
        capacity: character slots allocated at first (doubled whenever full).
        faces: animate faces (``face.model.Face``, stepped after the body; ``TickResult.
            face``).
    """

    def __init__(self, db: MotionDB, tick_rate: float = 30.0, seed: int = 0,
                 library: IdleLibrary | None = None, *, backend: str = "auto",
                 wide_vectors: bool = True, capacity: int = 16,
                 faces: bool = True) -> None:  # fmt: skip
        self.db = db
        self.tick_rate = float(tick_rate)
        self.seed = int(seed)
        self.library = library or build_library(db)
        self.crowd = Crowd(db, tick_rate=self.tick_rate, library=self.library, capacity=capacity,
                           backend=backend, wide_vectors=wide_vectors)  # fmt: skip
        self._face_args = (backend, wide_vectors)
        self.face: Face | None = (Face(self.tick_rate, capacity=capacity, backend=backend,
                                       wide_vectors=wide_vectors)
                                  if faces else None)  # fmt: skip
        self.tick = 0
        self.characters: dict[str, CharacterInfo] = {}
        #: Counts additions and removals of characters (a slot may be reused by another).
        self.roster_version = 0
        self._slot_ids: dict[int, str] = {}
        self._ids_by_slot = np.empty(0, dtype=object)
        # the last tick's ids and slots: reused while no character came or went
        self._ids: tuple[NDArray[np.int64], NDArray[np.object_]] | None = None
        self.layers: list[LayerProvider] = []
        #: A one-character simulation that steps an imported character on (``_advance``).
        self._scratch: Simulation | None = None

    @property
    def record_decisions(self) -> bool:
        """Return each tick's decisions in ``TickResult.decisions`` (off by default; costs
        one small object per decision, a few per second per character, nothing per tick)."""
        return self.crowd.record_events

    @record_decisions.setter
    def record_decisions(self, on: bool) -> None:
        self.crowd.record_events = bool(on)
        self.crowd.events = []

    # ------------------------------------------------------------------ characters
    def character_seed(self, char_id: str) -> int:
        """Deterministic per-character seed from the simulation seed and the id."""
        return (self.seed * 1_000_003 + zlib.crc32(char_id.encode())) & 0x7FFFFFFF

    def add_character(
        self,
        char_id: str,
        profile: Profile | None = None,
        *,
        seed: int | None = None,
        emotion: tuple[float, float] = (0.0, 0.0),
        position: tuple[float, float, float] = (0.0, 0.0, 0.0),
        heading: float = 0.0,
        lod: int = 0,
        name: str = "",
        face: FaceParams | None = None,
    ) -> CharacterInfo:
        """Add a character now (it appears in the next tick's output); ``face``: its face
        settings (default ``FaceParams()``, the asymmetry drawn from its seed)."""
        if char_id in self.characters:
            raise ValueError(f"character {char_id!r} already exists")
        s = self.character_seed(char_id) if seed is None else int(seed)
        prof = profile or Profile()
        slot = self.crowd.add(s, prof, emotion=emotion, position=position, heading=heading,
                              lod=lod, tick=self.tick)  # fmt: skip
        if self.face is not None:
            self.face.add(slot, s, self.tick, face)
        info = CharacterInfo(char_id, slot, s, prof, name or char_id, self.tick)
        self._enter(info)
        return info

    def _enter(self, info: CharacterInfo) -> None:
        self.characters[info.id] = info
        self._slot_ids[info.slot] = info.id
        if self._ids_by_slot.size < self.crowd.capacity:
            grown = np.empty(self.crowd.capacity, dtype=object)
            grown[: self._ids_by_slot.size] = self._ids_by_slot
            self._ids_by_slot = grown
        self._ids_by_slot[info.slot] = info.id
        self._ids = None
        self.roster_version += 1

    def get(self, char_id: str) -> CharacterInfo:
        try:
            return self.characters[char_id]
        except KeyError:
            raise UnknownCharacter(char_id) from None

    def remove_character(self, char_id: str) -> None:
        info = self.get(char_id)
        self.crowd.remove(info.slot)
        if self.face is not None:
            self.face.remove(info.slot)
        del self.characters[char_id]
        del self._slot_ids[info.slot]
        self._ids_by_slot[info.slot] = None
        self._ids = None
        self.roster_version += 1

    def id_of_slot(self, slot: int) -> str:
        return self._slot_ids[slot]

    def set_emotion(self, char_id: str, evaluation: float, activation: float,
                    immediate: bool = False) -> None:  # fmt: skip
        self.crowd.set_emotion(self.get(char_id).slot, evaluation, activation,
                               immediate=immediate)  # fmt: skip

    def emotion(self, char_id: str) -> tuple[float, float]:
        e = self.crowd.emotion[self.get(char_id).slot]
        return float(e[0]), float(e[1])

    def set_face(self, char_id: str, params: FaceParams) -> None:
        """Change a character's face settings (expressiveness, asymmetry, blink rate).

        Raises:
            ValueError: a setting out of range; RuntimeError: faces are off.
        """
        if self.face is None:
            raise RuntimeError("faces are off in this simulation (Simulation(faces=False))")
        self.face.set_params(self.get(char_id).slot, params)

    def motion_state(self, char_id: str) -> MotionState:
        """The character's motion program now: phase, clip, posture, next decision."""
        c, s = self.crowd, self.get(char_id).slot
        e, t = c.emotion[s], c.emotion_target[s]
        return MotionState(
            Phase(int(c.phase[s])).name.lower(),
            int(c.cur.clip[s]),
            Posture(int(c.category[s])).name.lower(),
            int(c.next_event[s]),
            (float(e[0]), float(e[1])),
            (float(t[0]), float(t[1])),
        )

    def emotions_of(self, slots: NDArray[np.int64]) -> NDArray[np.float32]:
        """``(N, 2)`` float32 copy of the current (evaluation, activation) of ``slots (N,)``."""
        return self.crowd.emotion[slots].astype(np.float32)

    def set_profile(self, char_id: str, profile: Profile) -> None:
        info = self.get(char_id)
        self.crowd.set_profile(info.slot, profile)
        info.profile = profile

    def set_lod(self, char_id: str, lod: int) -> None:
        self.crowd.set_lod(self.get(char_id).slot, lod)

    def set_placement(self, char_id: str, position: tuple[float, float, float] | None = None,
                      heading: float | None = None) -> None:  # fmt: skip
        self.crowd.set_placement(self.get(char_id).slot, position, heading)

    def placement(self, char_id: str) -> tuple[tuple[float, float, float], float]:
        s = self.get(char_id).slot
        p = self.crowd.position[s]
        return (float(p[0]), float(p[1]), float(p[2])), float(self.crowd.heading[s])

    # ------------------------------------------------------------------ snapshots
    def snapshot(self) -> dict[str, NDArray[Any]]:
        """The engine's whole state as new arrays: the crowd's (``Crowd.snapshot``:
        motion programs, generators, caches, last poses), the tick, the characters (id,
        slot, seed, name, creation tick, ``meta["serial"]``, by slot) and the state of
        every layer provider that has a ``snapshot()`` of its own (``layer.<i>.<name>``).
        Between two steps only (the service takes it in the tick's thread)."""
        return self.capture()()

    def capture(self) -> Callable[[], dict[str, NDArray[Any]]]:
        """:meth:`snapshot` in two halves: the state is copied now (between two steps),
        and the returned function builds the arrays from the copies (in another thread:
        the per-character text arrays of 10,000 characters take tens of milliseconds)."""
        crowd = self.crowd.capture()
        infos = list(self.characters.values())  # (a character's id, slot, seed never change)
        head = {
            "sim.tick": np.array(self.tick, np.int64),
            "sim.seed": np.array(self.seed, np.int64),
            "sim.roster_version": np.array(self.roster_version, np.int64),
        }
        for i, layer in enumerate(self.layers):
            snap = getattr(layer, "snapshot", None)
            if callable(snap):
                head.update({f"layer.{i}.{k}": v for k, v in snap().items()})

        def finish() -> dict[str, NDArray[Any]]:
            infos.sort(key=lambda c: c.slot)
            rows = [(c.id, c.name, c.seed, c.created_tick, str(c.meta.get("serial", "")))
                    for c in infos]  # fmt: skip
            cols = list(zip(*rows, strict=True)) if rows else [(), (), (), (), ()]
            return {
                **{f"crowd.{k}": v for k, v in crowd().items()},
                **head,
                "sim.slots": np.array([c.slot for c in infos], np.int64),
                "sim.ids": np.array(cols[0], dtype=str),
                "sim.names": np.array(cols[1], dtype=str),
                "sim.seeds": np.array(cols[2], np.int64),
                "sim.created": np.array(cols[3], np.int64),
                "sim.serials": np.array(cols[4], dtype=str),
            }

        return finish

    def restore(self, arrays: dict[str, NDArray[Any]]) -> None:
        """Take the state of a :meth:`snapshot` taken on a simulation of the same database
        and tick rate (its layers in the same order): from the next step on, it ticks as
        the snapshotted one would have, bit for bit. Characters added before are replaced.

        Raises:
            engine.idle.persist.SnapshotError: the arrays do not fit this simulation.
        """
        from posecast.engine.idle.persist import SnapshotError

        crowd = {k[6:]: v for k, v in arrays.items() if k.startswith("crowd.")}
        self.crowd.restore(crowd)
        ids = [str(v) for v in np.asarray(arrays["sim.ids"]).tolist()]
        names = [str(v) for v in np.asarray(arrays["sim.names"]).tolist()]
        slots = np.asarray(arrays["sim.slots"]).tolist()
        seeds = np.asarray(arrays["sim.seeds"]).tolist()
        created = np.asarray(arrays["sim.created"]).tolist()
        serials = [str(v) for v in np.asarray(arrays.get("sim.serials", [""] * len(ids))).tolist()]
        if sorted(slots) != np.flatnonzero(self.crowd.active).tolist():
            raise SnapshotError("the snapshot's characters do not match its active slots")
        self.tick = int(arrays["sim.tick"])
        self.roster_version = int(arrays["sim.roster_version"]) + 1  # layers look again
        self.characters = {}
        self._slot_ids = {}
        self._ids_by_slot = np.empty(self.crowd.capacity, dtype=object)
        for cid, name, slot, seed, tick, serial in zip(ids, names, slots, seeds, created, serials,
                                                       strict=True):  # fmt: skip
            prof = self.crowd.profiles[slot]
            assert prof is not None
            info = CharacterInfo(cid, int(slot), int(seed), prof, name, int(tick))
            if serial:
                info.meta["serial"] = serial
            self.characters[cid] = info
            self._slot_ids[int(slot)] = cid
            self._ids_by_slot[int(slot)] = cid
        self._ids = None
        if self.face is not None:
            # Faces are not part of the snapshot: each restored character gets a fresh face
            # (its seed's, at the restored tick), sized to the restored crowd.
            backend, wide = self._face_args
            self.face = Face(self.tick_rate, capacity=self.crowd.capacity, backend=backend,
                             wide_vectors=wide)  # fmt: skip
            for info in self.characters.values():
                self.face.add(info.slot, info.seed, self.tick)
        for i, layer in enumerate(self.layers):
            fn = getattr(layer, "restore", None)
            prefix = f"layer.{i}."
            part = {k[len(prefix) :]: v for k, v in arrays.items() if k.startswith(prefix)}
            if callable(fn) and part:
                fn(part)

    # ------------------------------------------------------------------ moving one
    def movable(self, char_id: str) -> bool:
        """True if the character's whole state is in :meth:`export_character`: no face
        layer (a BML face behaviour) plays on it. (Gesture layers are the realizer's:
        the service asks it too.)"""
        slot = self.get(char_id).slot
        return self.face is None or self.face.layers.rows_of(slot).size == 0

    def export_character(self, char_id: str) -> dict[str, NDArray[Any]]:
        """One character's whole state as arrays, between two steps: its motion program,
        generators, caches and last pose (``crowd.*``, ``Crowd.export_slot``), its face
        (``face.*``), its id, name, seed, creation tick and serial, and this
        simulation's tick (``sim.tick``). :meth:`import_character` into a simulation of
        the same database and tick rate continues it from the next step on."""
        info = self.get(char_id)
        out = {f"crowd.{k}": v for k, v in self.crowd.export_slot(info.slot).items()}
        if self.face is not None:
            out.update({f"face.{k}": v for k, v in self.face.export_slot(info.slot).items()})
        out.update({
            "sim.tick": np.array(self.tick, np.int64),
            "sim.id": np.array(info.id),
            "sim.name": np.array(info.name),
            "sim.seed": np.array(info.seed, np.int64),
            "sim.created": np.array(info.created_tick, np.int64),
            "sim.serial": np.array(str(info.meta.get("serial", ""))),
        })  # fmt: skip
        return out

    def import_character(self, arrays: dict[str, NDArray[Any]], advance: int = 0) -> CharacterInfo:
        """Add the character of an :meth:`export_character` (taken from another process's
        simulation, say): its next step here is the one that would have followed the
        export ``advance`` steps later (``advance >= 0``: it steps alone that many times
        first, on a scratch simulation), whatever this simulation's tick.

        Raises:
            ValueError: the id exists here, ``advance < 0``;
            engine.idle.persist.SnapshotError: another database, tick rate or format.
        """
        if advance < 0:
            raise ValueError(f"advance must be >= 0, got {advance}")
        if advance:
            _header(arrays)  # (a state that is not one fails before it steps)
            arrays = self._advance(arrays, advance)
        return self.import_characters([arrays])[0]

    def import_characters(self, states: list[dict[str, NDArray[Any]]]) -> list[CharacterInfo]:
        """:meth:`import_character` of several characters (``advance`` 0), at the cost of
        about one: every state is checked before any is added (one that does not fit, or
        an id that exists here or twice, raises and adds none), and their last poses join
        the crowd's in one insertion. A failover resumes a stopped shard's characters so.

        Raises:
            ValueError: an id exists here or comes twice;
            engine.idle.persist.SnapshotError: another database, tick rate or format.
        """
        from posecast.engine.idle import persist

        if not states:
            return []
        heads = [_header(a) for a in states]
        crowd = persist.stack(
            self.crowd, [{k[6:]: v for k, v in a.items() if k.startswith("crowd.")} for a in states]
        )
        faces = [{k[5:]: v for k, v in a.items() if k.startswith("face.")} for a in states]
        ids, names, seeds, created, serials, ticks = (list(c) for c in zip(*heads, strict=True))
        return self._import(crowd, ids, names, seeds, created, serials, ticks, faces)

    def import_batch(self, batch: dict[str, NDArray[Any]]) -> list[CharacterInfo]:
        """:meth:`import_characters` of a batch (:func:`characters_in_snapshot`: a stopped
        process's characters read from its snapshot), all or none; each gets a fresh face
        (a snapshot holds none, as :meth:`restore` gives)."""
        from posecast.engine.idle.persist import SnapshotError

        try:
            ids = [str(v) for v in np.asarray(batch["sim.ids"]).tolist()]
            names = [str(v) for v in np.asarray(batch["sim.names"]).tolist()]
            seeds = [int(v) for v in np.asarray(batch["sim.seeds"]).tolist()]
            created = [int(v) for v in np.asarray(batch["sim.created"]).tolist()]
            serials = [str(v) for v in np.asarray(batch["sim.serials"]).tolist()]
            ticks = [int(v) for v in np.asarray(batch["sim.tick"]).tolist()]
        except (KeyError, TypeError, ValueError) as e:
            raise SnapshotError(f"not a batch of characters: {e}") from None
        crowd = {k[6:]: v for k, v in batch.items() if k.startswith("crowd.")}
        return self._import(crowd, ids, names, seeds, created, serials, ticks, None)

    def check_batch(self, batch: dict[str, NDArray[Any]]) -> None:
        """Raise ``SnapshotError`` (saying why) unless :meth:`import_batch` of ``batch``
        fits this simulation's database, tick rate and format (ids aside: they are
        checked at the import). Safe from another thread while this one steps. Keeps
        the characters' profiles it built in the batch (``crowd.profile.objects``, one
        per row), so that the import, in the tick, does not build them again."""
        from posecast.engine.idle import persist

        _n, _rows, profiles = persist.check_batch(
            self.crowd, {k[6:]: v for k, v in batch.items() if k.startswith("crowd.")}
        )
        objects = np.empty(len(profiles), dtype=object)
        objects[:] = profiles
        batch["crowd.profile.objects"] = objects

    def _import(
        self,
        crowd: dict[str, NDArray[Any]],
        ids: list[str],
        names: list[str],
        seeds: list[int],
        created: list[int],
        serials: list[str],
        ticks: list[int],
        faces: list[dict[str, NDArray[Any]]] | None,
    ) -> list[CharacterInfo]:
        for cid in ids:
            if cid in self.characters:
                raise ValueError(f"character {cid!r} already exists")
        if len(set(ids)) != len(ids):
            raise ValueError("a character comes twice")
        slots = self.crowd.import_batch(crowd, self.tick)
        out = []
        for i, slot in enumerate(slots):
            if self.face is not None:
                try:
                    if faces is None:
                        raise KeyError("no face")
                    self.face.import_slot(slot, faces[i], self.tick - ticks[i])
                except (KeyError, ValueError):  # exported without a face: a new one
                    self.face.add(slot, seeds[i], self.tick)
            prof = self.crowd.profiles[slot]
            assert prof is not None
            info = CharacterInfo(ids[i], slot, seeds[i], prof, names[i], created[i])
            if serials[i]:
                info.meta["serial"] = serials[i]
            self._enter(info)
            out.append(info)
        return out

    def blank(self) -> Simulation:
        """An empty simulation on this one's database, tick rate, seed and idle library
        (numpy backend: for trying or reading a snapshot, not for ticking a crowd)."""
        return Simulation(self.db, tick_rate=self.tick_rate, seed=self.seed,
                          library=self.library, backend="numpy")  # fmt: skip

    def _advance(self, arrays: dict[str, NDArray[Any]], n: int) -> dict[str, NDArray[Any]]:
        """The character of ``arrays`` stepped alone ``n`` times (on a scratch simulation
        kept for the next time), exported again."""
        scratch = self._scratch
        if scratch is None:
            backend, wide = self._face_args
            scratch = Simulation(self.db, self.tick_rate, self.seed, self.library,
                                 backend=backend, wide_vectors=wide, capacity=1,
                                 faces=self.face is not None)  # fmt: skip
            self._scratch = scratch
        scratch.tick = int(np.asarray(arrays["sim.tick"]))
        scratch.crowd.last_poses = None
        info = scratch.import_character(arrays)
        try:
            for _ in range(n):
                scratch.step()
            return scratch.export_character(info.id)
        finally:
            scratch.remove_character(info.id)

    # ------------------------------------------------------------------ ticking
    def step(self) -> TickResult:
        """Advance one tick and return every character's pose and the tick's events.

        Faults are isolated (``engine.idle.faults``): a character whose motion state or
        pose is not finite is reset (``TickResult.faults``, its row invalid this tick), a
        non-finite gesture overlay row is dropped, and a layer provider that raises
        contributes nothing this tick; every other character steps as usual.
        """
        self.tick += 1
        events: list[FeedbackEvent] = []
        overlays: list[Overlay] = []
        faults: list[Fault] = []
        for provider in self.layers:
            try:
                ov, ev = provider(self, self.tick)
            except Exception as e:  # one layer's failure: the crowd idles this tick
                name = getattr(provider, "__qualname__", type(provider).__name__)
                faults.append(Fault(-1, "layer", f"{name} raised {type(e).__name__}: {e}"))
                continue
            events.extend(ev)
            if ov is not None and ov.slots.size:
                overlays.append(ov)
        overlay = _merge_overlays(overlays)
        crowd = self.crowd
        if overlay is not None:
            bad_ov = F.overlay_faults(overlay)
            if bad_ov.any():
                for s in overlay.slots[bad_ov].tolist():
                    faults.append(Fault(s, "overlay", "gesture overlay not finite (dropped)"))
                keep = ~bad_ov
                overlay = Overlay(overlay.slots[keep], overlay.expmap[keep], overlay.weight[keep])
        idx = crowd.slots()
        bad = F.state_faults(crowd, idx)
        if bad.any():  # reset before the kernels read outside the database
            slots = idx[bad]
            faults.extend(Fault(s, "state", "motion state not finite or out of range (reset)")
                          for s in slots.tolist())  # fmt: skip
            F.reset_slots(crowd, slots, self.tick - 1)
        poses = crowd.step(self.tick, overlay)
        valid = None
        bad_rows = F.pose_faults(poses)
        if bad_rows.any():
            rows = np.flatnonzero(bad_rows)
            slots = poses.slots[rows]
            F.blank_rows(poses, rows, crowd.position[slots])
            faults.extend(Fault(s, "pose", "pose not finite (invalid this tick, reset)")
                          for s in slots.tolist())  # fmt: skip
            F.reset_slots(crowd, slots, self.tick)
            valid = ~bad_rows
        if faults:
            faults = [f if f.slot < 0 else replace(f, character=self._slot_ids.get(f.slot))
                      for f in faults]  # fmt: skip
        faces = None
        if self.face is not None:
            faces = self.face.step(self.tick, poses.slots, crowd.emotion)
        decisions: list[tuple[str, Event]] = []
        if self.crowd.record_events and self.crowd.events:
            drained, self.crowd.events = self.crowd.events, []
            ids = self._slot_ids
            decisions = [(ids[ev.slot], ev) for ev in drained]
        return TickResult(self.tick, poses, self._ids_of(poses.slots), events, faces, valid,
                          faults, decisions)  # fmt: skip

    def _ids_of(self, slots: NDArray[np.int64]) -> NDArray[np.object_]:
        """``(N,)`` read-only object array, the ids of the characters in ``slots (N,)``;
        the last tick's array while the slots and their ids are unchanged (copying 10,000
        references costs ~0.1 ms a tick)."""
        last = self._ids
        if last is not None and (last[0] is slots or np.array_equal(last[0], slots)):
            return last[1]
        n = slots.size
        dense = n == 0 or int(slots[-1]) == n - 1  # slots 0 .. n - 1: copy a slice
        ids = self._ids_by_slot[:n].copy() if dense else self._ids_by_slot[slots]
        ids.setflags(write=False)
        self._ids = (slots if not slots.flags.writeable else slots.copy(), ids)
        return ids


def _merge_overlays(overlays: list[Overlay]) -> Overlay | None:
    if not overlays:
        return None
    if len(overlays) == 1:
        return overlays[0]
    slots = np.concatenate([o.slots for o in overlays])
    order = np.argsort(slots, kind="stable")
    slots = slots[order]
    if np.unique(slots).size != slots.size:
        raise ValueError("two layer providers drive the same character in one tick")
    return Overlay(
        slots,
        np.concatenate([o.expmap for o in overlays])[order],
        np.concatenate([o.weight for o in overlays])[order],
    )

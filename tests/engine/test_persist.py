"""Engine snapshots (issue 17): a simulation's state as arrays, restored into a fresh one
built on the same database, ticks on bit for bit as the original would have."""

from __future__ import annotations

import io
from typing import Any

import numpy as np
import pytest

from posecast.engine.database.motiondb import MotionDB
from posecast.engine.gesture.lexicon import Lexicon
from posecast.engine.gesture.realizer import Realizer
from posecast.engine.idle import persist
from posecast.engine.idle.crowd import Crowd
from posecast.engine.idle.library import IdleLibrary, build_library
from posecast.engine.idle.persist import SnapshotError
from posecast.engine.idle.profile import PRESETS, Profile
from posecast.engine.simulation import Simulation
from posecast.formats.bml import parse_bml_json


@pytest.fixture(scope="module")
def lib(starter_db: MotionDB) -> IdleLibrary:
    return build_library(starter_db)


@pytest.fixture(scope="module")
def lexicon(starter_db: MotionDB) -> Lexicon:
    return Lexicon(starter_db)


def test_every_per_slot_array_of_the_crowd_is_in_the_snapshot(
    starter_db: MotionDB, lib: IdleLibrary
) -> None:
    """A per-slot array added to ``Crowd`` later must be added to ``persist`` too."""
    crowd = Crowd(starter_db, library=lib, capacity=37)  # a size no table of the db has
    assert crowd.capacity == 37
    per_slot = {n for n, v in vars(crowd).items()
                if isinstance(v, np.ndarray) and v.shape[:1] == (37,)}  # fmt: skip
    assert per_slot <= set(persist.SLOT_ARRAYS) | set(persist.DERIVED), (
        per_slot - set(persist.SLOT_ARRAYS) - set(persist.DERIVED))  # fmt: skip
    tables = {n for n, v in vars(crowd).items() if hasattr(v, "__dataclass_fields__")
              and all(isinstance(getattr(v, f), np.ndarray) for f in v.__dataclass_fields__)
              and v.__dataclass_fields__ and
              getattr(v, next(iter(v.__dataclass_fields__))).shape[:1] == (37,)}  # fmt: skip
    assert tables == set(persist.SLOT_TABLES), tables
    lists = {n for n, v in vars(crowd).items() if isinstance(v, list) and len(v) == 37}
    assert lists == {"profiles", "clip_masks"}, lists  # profiles kept, masks derived


def _world(db: MotionDB, lib: IdleLibrary, lexicon: Lexicon) -> tuple[Simulation, Realizer]:
    sim = Simulation(db, library=lib, seed=11)
    r = Realizer(sim, lexicon=lexicon, seed=5)
    sim.layers.append(r)
    return sim, r


def _inputs(sim: Simulation, r: Realizer, tick: int) -> None:
    """The same requests, at the same ticks, for the original and the restored run."""
    if tick == 0:
        presets = list(PRESETS.values())
        for i in range(9):
            prof = presets[i % len(presets)]
            if i == 4:
                prof = prof.updated(performers=("synthetic",), speed=1.3)
            sim.add_character(f"c{i}", prof, emotion=(0.1 * i - 0.4, 0.3), lod=i % 2,
                              position=(i * 1.2, 0.0, -1.0), heading=0.2 * i)  # fmt: skip
    if tick == 25:
        sim.remove_character("c3")  # a free slot in the middle
    if tick in (30, 130):
        sim.set_emotion("c1", 0.8, 0.5)
        sim.set_profile("c2", Profile(pause_min=0.5, pause_offset=1.0, emotion_tau=0.3))
    if tick in (60, 160):
        for c, lex in (("c0", "beat"), ("c5", "nod")):
            kind = "head" if lex == "nod" else "gesture"
            r.submit(parse_bml_json({"id": f"b{tick}{c}", "characterId": c, "behaviors": [
                {"type": kind, "id": "x", "lexeme": lex}]}))  # fmt: skip
    if tick == 140:
        sim.add_character("late", emotion=(-0.5, -0.5))
        sim.set_placement("c6", (3.0, 0.0, 4.0), 1.0)


def test_a_restored_simulation_ticks_on_bit_for_bit(
    starter_db: MotionDB, lib: IdleLibrary, lexicon: Lexicon
) -> None:
    a, ra = _world(starter_db, lib, lexicon)
    for t in range(120):
        _inputs(a, ra, t)
        a.step()
    snap = a.snapshot()
    # through bytes, as the service stores it
    buf = io.BytesIO()
    np.savez(buf, **snap)
    loaded = dict(np.load(io.BytesIO(buf.getvalue()), allow_pickle=False))
    b, rb = _world(starter_db, lib, lexicon)
    b.add_character("someone-else")  # replaced by the restore
    b.restore(loaded)
    assert b.tick == a.tick and sorted(b.characters) == sorted(a.characters)
    assert {c: i.slot for c, i in b.characters.items()} == {
        c: i.slot for c, i in a.characters.items()}  # fmt: skip
    for t in range(120, 320):
        _inputs(a, ra, t)
        _inputs(b, rb, t)
        x, y = a.step(), b.step()
        assert x.tick == y.tick
        np.testing.assert_array_equal(x.poses.slots, y.poses.slots)
        np.testing.assert_array_equal(x.poses.rotations, y.poses.rotations, err_msg=str(t))
        np.testing.assert_array_equal(x.poses.root_pos, y.poses.root_pos)
        assert list(x.ids) == list(y.ids)
        assert [repr(e) for e in x.events] == [repr(e) for e in y.events]
    # and the motion programs are the same, array for array
    for k, v in a.crowd.snapshot().items():
        np.testing.assert_array_equal(v, b.crowd.snapshot()[k], err_msg=k)


def test_a_snapshot_is_refused_by_another_engine(starter_db: MotionDB, lib: IdleLibrary) -> None:
    a = Simulation(starter_db, library=lib)
    a.add_character("x")
    a.step()
    snap = a.snapshot()
    other = Simulation(starter_db, library=lib, tick_rate=60.0)
    with pytest.raises(SnapshotError, match="30 Hz"):
        other.restore(snap)
    bad: dict[str, Any] = {**snap, "crowd.version": np.array(99)}
    with pytest.raises(SnapshotError, match="format 99"):
        Simulation(starter_db, library=lib).restore(bad)
    bad = {**snap, "crowd.num_clips": np.array(1)}
    with pytest.raises(SnapshotError, match="another motion database"):
        Simulation(starter_db, library=lib).restore(bad)


def test_every_profile_field_is_in_the_snapshot() -> None:
    """A Profile field added later must be kept by ``persist`` too (as a per-slot
    parameter or a text field)."""
    from dataclasses import fields

    assert {f.name for f in fields(Profile)} == set(persist.NUMBER_FIELDS) | set(
        persist.TEXT_FIELDS)  # fmt: skip

"""One character moved between simulations (a cluster rebalancing it onto another shard):
``Simulation.export_character`` on one, ``import_character`` on another whose clock reads
another tick, and the character moves on as if it had never left."""

from __future__ import annotations

import io
from typing import Any

import numpy as np
import pytest

from posecast.engine.database.motiondb import MotionDB
from posecast.engine.idle.library import IdleLibrary, build_library
from posecast.engine.idle.persist import SnapshotError
from posecast.engine.idle.profile import PRESETS
from posecast.engine.simulation import Simulation


@pytest.fixture(scope="module")
def lib(starter_db: MotionDB) -> IdleLibrary:
    return build_library(starter_db)


def _crowd(db: MotionDB, lib: IdleLibrary, ids: list[str], seed: int) -> Simulation:
    sim = Simulation(db, library=lib, seed=seed)
    presets = list(PRESETS.values())
    for i, cid in enumerate(ids):
        sim.add_character(cid, presets[i % len(presets)], emotion=(0.2 * i - 0.3, 0.4),
                          position=(1.5 * i, 0.0, 0.0), heading=0.3 * i, lod=i % 2)  # fmt: skip
    return sim


def _through_bytes(arrays: dict[str, Any]) -> dict[str, Any]:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return dict(np.load(io.BytesIO(buf.getvalue()), allow_pickle=False))


def _row(res: Any, cid: str) -> tuple[Any, Any]:
    at = list(res.ids).index(cid)
    return res.poses.rotations[at], res.poses.root_pos[at]


@pytest.mark.parametrize("advance", [0, 3])
def test_a_moved_character_moves_on_as_if_it_never_left(
    starter_db: MotionDB, lib: IdleLibrary, advance: int
) -> None:
    a = _crowd(starter_db, lib, ["a0", "mover", "a2", "a3"], seed=3)
    b = _crowd(starter_db, lib, ["b0", "b1"], seed=4)
    for _ in range(90):
        a.step()
    for _ in range(17):  # b's clock reads another tick
        b.step()
    state = _through_bytes(a.export_character("mover"))
    for _ in range(advance):  # the time the state takes to travel: a steps on
        a.step()
    info = b.import_character(state, advance=advance)
    assert info.id == "mover" and "mover" in b.characters
    assert b.characters["mover"].name == a.characters["mover"].name
    worst_rot = worst_root = 0.0
    for t in range(240):  # 8 s: several rests, balance shifts and noise
        x, y = a.step(), b.step()
        ra, pa = _row(x, "mover")
        rb, pb = _row(y, "mover")
        worst_rot = max(worst_rot, float(np.abs(ra - rb).max()))
        worst_root = max(worst_root, float(np.abs(pa - pb).max()))
        ma, mb = a.motion_state("mover"), b.motion_state("mover")
        assert (ma.phase, ma.clip, ma.posture) == (mb.phase, mb.clip, mb.posture), t
        # the next decision as many ticks ahead (each on its own simulation's clock)
        assert ma.next_decision_tick - a.tick == mb.next_decision_tick - b.tick, t
    # the same motion up to float rounding of the shifted noise phases
    assert worst_rot < 1e-4 and worst_root < 1e-5, (worst_rot, worst_root)
    # and the others on b were not disturbed: b0, b1 as on a run without the import
    c = _crowd(starter_db, lib, ["b0", "b1"], seed=4)
    for _ in range(17 + 240):
        z = c.step()
    y_ids = list(y.ids)
    for cid in ("b0", "b1"):
        np.testing.assert_array_equal(
            y.poses.rotations[y_ids.index(cid)], z.poses.rotations[list(z.ids).index(cid)]
        )


def test_the_face_moves_with_it(starter_db: MotionDB, lib: IdleLibrary) -> None:
    a = _crowd(starter_db, lib, ["a0", "mover"], seed=3)
    b = _crowd(starter_db, lib, ["b0"], seed=4)
    for _ in range(61):
        a.step()
    for _ in range(5):
        b.step()
    b.import_character(a.export_character("mover"))
    worst = 0.0
    for _ in range(300):  # blinks and saccades at the same ticks
        x, y = a.step(), b.step()
        assert x.face is not None and y.face is not None
        fa = x.face.planes[:, list(x.ids).index("mover")]
        fb = y.face.planes[:, list(y.ids).index("mover")]
        worst = max(worst, float(np.abs(fa - fb).max()))
        ea = x.face.eyes[list(x.ids).index("mover")]
        eb = y.face.eyes[list(y.ids).index("mover")]
        worst = max(worst, float(np.abs(ea - eb).max()))
    assert worst < 1e-4, worst


def test_a_state_that_does_not_fit_is_refused(starter_db: MotionDB, lib: IdleLibrary) -> None:
    a = _crowd(starter_db, lib, ["x"], seed=1)
    a.step()
    state = a.export_character("x")
    b = _crowd(starter_db, lib, ["x"], seed=2)
    with pytest.raises(ValueError, match="already exists"):
        b.import_character(state)
    other = Simulation(starter_db, library=lib, tick_rate=60.0)
    with pytest.raises(SnapshotError, match="Hz"):
        other.import_character(state)
    broken = {k: v for k, v in state.items() if k != "crowd.phase"}
    with pytest.raises(SnapshotError, match="phase"):
        other2 = Simulation(starter_db, library=lib)
        other2.import_character(broken)
    with pytest.raises(SnapshotError):
        Simulation(starter_db, library=lib).import_character({"sim.id": np.array("y")})
    with pytest.raises(ValueError, match="advance"):
        Simulation(starter_db, library=lib).import_character(state, advance=-1)


def test_every_per_slot_array_of_a_face_moves() -> None:
    """A per-slot array added to ``Face`` later must be added to ``Face.SLOT_ARRAYS``."""
    from posecast.engine.face.model import Face

    face = Face(capacity=37)
    per_slot = {n for n, v in vars(face).items() if isinstance(v, np.ndarray)
                and (v.shape[:1] == (37,) or (v.ndim == 2 and v.shape[1] == 37))}  # fmt: skip
    assert per_slot - {"active", "seen"} == set(Face.SLOT_ARRAYS), per_slot


def test_several_move_at_once_as_each_alone(starter_db: MotionDB, lib: IdleLibrary) -> None:
    """``import_characters`` (a failover resuming a stopped shard's characters) gives, frame
    for frame, what importing them one by one gives; all or none are added."""
    ids = [f"m{i}" for i in range(6)]
    a = _crowd(starter_db, lib, ids, seed=3)
    for _ in range(70):
        a.step()
    states = [_through_bytes(a.export_character(c)) for c in ids]
    one = _crowd(starter_db, lib, ["b0", "b1", "b2"], seed=4)
    many = _crowd(starter_db, lib, ["b0", "b1", "b2"], seed=4)
    for _ in range(11):
        one.step()
        many.step()
    for sim in (one, many):  # a slot freed since the last step (its last pose row stale)
        sim.remove_character("b1")
    for s in states:
        one.import_character(s)
    infos = many.import_characters(states)
    assert [i.id for i in infos] == ids
    assert [i.slot for i in infos] == [one.characters[c].slot for c in ids]
    for _ in range(150):
        x, y = one.step(), many.step()
        assert list(x.ids) == list(y.ids)
        np.testing.assert_array_equal(x.poses.rotations, y.poses.rotations)
        np.testing.assert_array_equal(x.poses.root_pos, y.poses.root_pos)
        assert x.face is not None and y.face is not None
        np.testing.assert_array_equal(x.face.planes, y.face.planes)
    # all or none: one state that does not fit, or an id twice, adds nothing
    fresh = _crowd(starter_db, lib, ["c0"], seed=5)
    fresh.step()
    broken = {k: v for k, v in states[2].items() if k != "crowd.phase"}
    with pytest.raises(SnapshotError, match="phase"):
        fresh.import_characters([states[0], states[1], broken])
    with pytest.raises(ValueError, match="twice"):
        fresh.import_characters([states[0], states[0]])
    assert list(fresh.characters) == ["c0"] and int(fresh.crowd.active.sum()) == 1
    assert fresh.step().ids.tolist() == ["c0"]


def test_characters_read_from_a_snapshot_as_restored_and_exported(
    starter_db: MotionDB, lib: IdleLibrary
) -> None:
    """A failover's shortcut: ``characters_in_snapshot`` reads the characters of a
    snapshot without restoring it, and ``import_batch`` (whole or in parts, ``take``)
    gives, frame for frame, what restoring it on a scratch simulation, exporting each and
    ``import_characters`` gives; ids it does not hold are left out; a batch that does
    not fit adds nothing."""
    from posecast.engine.idle.persist import take
    from posecast.engine.simulation import characters_in_snapshot

    ids = [f"m{i}" for i in range(8)]
    a = _crowd(starter_db, lib, ids, seed=6)
    for _ in range(40):
        a.step()
    a.remove_character("m2")  # (a free slot in the snapshot)
    a.add_character("late", position=(9.0, 0.0, 1.0))  # (added after the last step: no pose)
    blob = _through_bytes(a.snapshot())
    want = ["m7", "m0", "late", "m3", "m5", "gone"]

    scratch = a.blank()
    scratch.restore(blob)
    states = [scratch.export_character(c) for c in want if c in scratch.characters]
    batch = characters_in_snapshot(blob, want)
    assert batch["sim.ids"].tolist() == ["m0", "late", "m3", "m5", "m7"]  # (by slot: m2's)

    sims = [_crowd(starter_db, lib, ["b0", "b1", "b2"], seed=7) for _ in range(3)]
    for sim in sims:
        for _ in range(13):
            sim.step()
        sim.remove_character("b1")
    by_export = {c: s for c, s in zip([c for c in want if c in scratch.characters], states,
                                      strict=True)}  # fmt: skip
    sims[0].import_characters([by_export[c] for c in batch["sim.ids"].tolist()])
    sims[1].check_batch(batch)  # (as a failover checks it: its profiles kept for the import)
    assert len(batch["crowd.profile.objects"]) == 5
    sims[1].import_batch(batch)
    sims[2].import_batch(take(batch, [0, 1]))
    sims[2].import_batch(take(batch, np.array([False, False, True, True, True])))
    for sim in sims[1:]:
        assert {c: i.slot for c, i in sim.characters.items()} == {
            c: i.slot for c, i in sims[0].characters.items()
        }
        assert sim.characters["late"].name == sims[0].characters["late"].name
    for _ in range(120):
        x, *ys = (sim.step() for sim in sims)
        for y in ys:
            assert list(x.ids) == list(y.ids)
            np.testing.assert_array_equal(x.poses.rotations, y.poses.rotations)
            np.testing.assert_array_equal(x.poses.root_pos, y.poses.root_pos)

    fresh = _crowd(starter_db, lib, ["c0"], seed=8)
    broken = {k: v for k, v in batch.items() if k != "crowd.phase"}
    with pytest.raises(SnapshotError, match="phase"):
        fresh.import_batch(broken)
    with pytest.raises(ValueError, match="already exists"):
        fresh.import_batch(characters_in_snapshot(_through_bytes(_crowd(
            starter_db, lib, ["c0"], seed=9).snapshot())))  # fmt: skip
    other = Simulation(starter_db, library=lib, tick_rate=60.0)
    with pytest.raises(SnapshotError, match="Hz"):
        other.import_batch(batch)
    assert list(fresh.characters) == ["c0"] and int(fresh.crowd.active.sum()) == 1

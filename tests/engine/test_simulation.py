"""The engine's front door: character ids over the crowd's slots, tick by tick."""

from __future__ import annotations

import numpy as np
import pytest

from posecast.engine.database.motiondb import MotionDB
from posecast.engine.idle.library import IdleLibrary, build_library
from posecast.engine.simulation import Simulation


@pytest.fixture(scope="module")
def lib(starter_db: MotionDB) -> IdleLibrary:
    return build_library(starter_db)


def test_tick_ids_follow_the_slots_and_are_reused_while_unchanged(
    starter_db: MotionDB, lib: IdleLibrary
) -> None:
    sim = Simulation(starter_db, library=lib)
    for cid in ("a", "b", "c", "d"):
        sim.add_character(cid)
    r1, r2 = sim.step(), sim.step()
    assert list(r1.ids) == ["a", "b", "c", "d"]
    assert r2.ids is r1.ids and not r1.ids.flags.writeable
    sim.remove_character("b")  # slots 0, 2, 3: gathered
    r3 = sim.step()
    assert list(r3.poses.slots) == [0, 2, 3] and list(r3.ids) == ["a", "c", "d"]
    assert list(r1.ids) == ["a", "b", "c", "d"]  # an earlier tick's ids stay as they were
    # the same slots with another character in one of them: new ids
    sim.remove_character("c")
    sim.add_character("e")
    sim.add_character("f")
    r4 = sim.step()
    assert list(r4.poses.slots) == [0, 1, 2, 3] and list(r4.ids) == ["a", "e", "f", "d"]
    assert sim.step().ids is r4.ids
    # slots changed behind the simulation's back (the crowd used directly) are noticed
    sim.crowd.remove(3)
    r5 = sim.step()
    np.testing.assert_array_equal(r5.poses.slots, [0, 1, 2])
    assert list(r5.ids) == ["a", "e", "f"]

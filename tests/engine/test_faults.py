"""Fault isolation in the batched tick (issue 17, finding 2): a character whose state or
pose is not finite is reset, with a fault reported, and every other character steps
exactly as it would have."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from posecast.engine.database.motiondb import MotionDB
from posecast.engine.idle.crowd import Overlay
from posecast.engine.idle.library import IdleLibrary, build_library
from posecast.engine.idle.profile import Profile
from posecast.engine.simulation import Simulation

IDS = [f"c{i}" for i in range(6)]


@pytest.fixture(scope="module")
def lib(starter_db: MotionDB) -> IdleLibrary:
    return build_library(starter_db)


def _sim(db: MotionDB, lib: IdleLibrary) -> Simulation:
    sim = Simulation(db, library=lib, seed=3)
    for i, c in enumerate(IDS):
        sim.add_character(c, emotion=(0.3, -0.2 * i / 6), position=(i * 1.0, 0.0, 0.0),
                          heading=0.1 * i)  # fmt: skip
    for _ in range(40):
        sim.step()
    return sim


BREAKS = {
    "position NaN": lambda c, s: c.position.__setitem__(s, np.nan),
    "heading inf": lambda c, s: c.heading.__setitem__(s, np.inf),
    "clip outside the database": lambda c, s: c.cur.clip.__setitem__(s, 10**9),
    "negative clip": lambda c, s: c.prev.clip.__setitem__(s, -5),
    "alignment 1e300 (overflows float32)": lambda c, s: c.cur.off.__setitem__(s, 1e300),
    "rate NaN": lambda c, s: c.cur.rate.__setitem__(s, np.nan),
    "feet NaN": lambda c, s: c.feet.last.__setitem__(s, np.nan),
    "emotion NaN": lambda c, s: c.emotion.__setitem__(s, np.nan),
    "noise phase inf": lambda c, s: c.noise_phase.__setitem__(s, np.inf),
}


@pytest.mark.parametrize("name", list(BREAKS))
def test_a_broken_character_is_reset_and_the_others_step_as_before(
    name: str, starter_db: MotionDB, lib: IdleLibrary
) -> None:
    ref, sim = _sim(starter_db, lib), _sim(starter_db, lib)
    victim = sim.get("c2").slot
    BREAKS[name](sim.crowd, victim)
    for t in range(60):
        a, b = ref.step(), sim.step()
        assert np.isfinite(b.poses.root_pos).all() and np.isfinite(b.poses.rotations).all()
        others = np.flatnonzero(b.poses.slots != victim)
        np.testing.assert_array_equal(a.poses.rotations[others], b.poses.rotations[others])
        np.testing.assert_array_equal(a.poses.root_pos[others], b.poses.root_pos[others])
        if t == 0:
            assert [(f.character, f.kind) for f in b.faults] in (
                [("c2", "state")], [("c2", "pose")])  # fmt: skip
            if b.faults[0].kind == "pose":
                assert b.valid is not None and list(b.valid) == [s != victim for s in
                                                                 b.poses.slots]  # fmt: skip
        else:
            assert b.faults == [] and b.valid is None, (t, b.faults)
    # the reset character is alive again: it moves, where it was asked to stand
    row = int(np.flatnonzero(sim.step().poses.slots == victim)[0])
    assert np.isfinite(sim.crowd.position[victim]).all()
    assert abs(float(sim.crowd.last_poses.root_pos[row, 0]) - 2.0) < 1.0 or name == (
        "position NaN")  # fmt: skip


def test_a_non_finite_overlay_row_is_dropped(starter_db: MotionDB, lib: IdleLibrary) -> None:
    ref, sim = _sim(starter_db, lib), _sim(starter_db, lib)
    j = sim.crowd.db.expmap.shape[1]
    victim = sim.get("c4").slot

    def bad_layer(s: Simulation, tick: int) -> tuple[Overlay | None, list[Any]]:
        ex = np.full((1, j, 3), np.nan, np.float32)
        return Overlay(np.array([victim], np.int64), ex, np.ones((1, j), np.float32)), []

    sim.layers.append(bad_layer)
    for _ in range(5):
        a, b = ref.step(), sim.step()
        assert [(f.character, f.kind) for f in b.faults] == [("c4", "overlay")]
        np.testing.assert_array_equal(a.poses.rotations, b.poses.rotations)


def test_a_layer_that_raises_costs_its_overlay_only(starter_db: MotionDB, lib: IdleLibrary) -> None:
    ref, sim = _sim(starter_db, lib), _sim(starter_db, lib)

    def broken(s: Simulation, tick: int) -> tuple[Overlay | None, list[Any]]:
        raise ZeroDivisionError("boom")

    sim.layers.append(broken)
    a, b = ref.step(), sim.step()
    assert len(b.faults) == 1 and b.faults[0].kind == "layer" and "boom" in b.faults[0].detail
    np.testing.assert_array_equal(a.poses.rotations, b.poses.rotations)


def test_profiles_that_used_to_crash_the_engine_are_refused() -> None:
    # issue 17, finding 1: speed NaN reached the crowd and the kernels read outside the
    # database (a segmentation fault); finding 2: noise_amplitude 1e300 made every pose NaN
    for kw in ({"speed": float("nan")}, {"noise_amplitude": 1e300}, {"pause_min": float("inf")},
               {"blend_time": float("nan")}, {"performers": ("a", 2)}):  # fmt: skip
        with pytest.raises(ValueError):
            Profile(**kw)  # type: ignore[arg-type]

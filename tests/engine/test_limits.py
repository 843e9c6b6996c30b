"""Issue 17, finding 8: the longest block a realizer takes (an 11-day block was accepted)."""

from __future__ import annotations

import pytest

from posecast.engine.database.motiondb import MotionDB
from posecast.engine.gesture import realizer as realizer_module
from posecast.engine.gesture.realizer import Realizer
from posecast.engine.simulation import Simulation
from posecast.formats.bml import parse_bml_json
from posecast_protocol import limits


def test_the_protocol_announces_the_realizers_limit() -> None:
    assert realizer_module.MAX_BLOCK_SECONDS == limits.MAX_BLOCK_SECONDS


@pytest.mark.parametrize(
    ("behaviour", "accepted"),
    [
        ({"type": "wait", "id": "w", "max-wait": 11 * 86400.0}, False),
        ({"type": "wait", "id": "w", "max-wait": 601.0}, False),
        ({"type": "wait", "id": "w", "max-wait": 500.0}, True),
        ({"type": "gesture", "id": "g", "lexeme": "beat", "start": 1e6}, False),
    ],
)
def test_blocks_longer_than_the_limit_are_refused(
    behaviour: dict[str, object], accepted: bool, starter_db: MotionDB
) -> None:
    sim = Simulation(starter_db)
    sim.add_character("a")
    r = Realizer(sim)
    sim.layers.append(r)
    res = r.submit(parse_bml_json({"id": "b1", "characterId": "a", "behaviors": [behaviour]}))
    assert res.accepted is accepted, res.warnings
    if not accepted:
        assert any("more than the 600 s a block may" in w.description for w in res.warnings)

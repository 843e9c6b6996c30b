"""The character table kept after each tick's delta (``host.entries_after``) is the table
sorted afresh, whatever the additions, removals and reused indices."""

from __future__ import annotations

import numpy as np

from posecast.service.host import _Table, entries_after


def test_entries_after_each_delta_are_the_whole_table() -> None:
    rng = np.random.default_rng(7)
    table = _Table()
    kept: list = []
    live: list[str] = []
    serial = 0
    for _tick in range(400):
        for _ in range(int(rng.integers(0, 6))):
            if live and rng.random() < 0.45:
                cid = live.pop(int(rng.integers(len(live))))
                table.remove(cid)
            else:
                serial += 1
                cid = f"c{serial}"
                table.add(cid, f"name {serial}")
                live.append(cid)
        if live and rng.random() < 0.1:  # added and removed within one tick
            cid = live.pop()
            table.remove(cid)
        delta = table.take_delta()
        if delta is not None:
            kept = entries_after(kept, delta)
        assert kept == table.entries()
    assert len(kept) == len(live) > 0

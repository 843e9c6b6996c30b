"""``service.memory``: the objects alive are frozen out of full collections after the
warm-up and after every N characters that came or went, never with N = 0."""

from __future__ import annotations

import asyncio
import gc

import pytest

from posecast.service import memory


def test_freezes_after_the_warm_up_and_every_n_characters(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(memory, "WARMUP_SECONDS", 0.01)
    monkeypatch.setattr(memory, "CHECK_SECONDS", 0.01)
    calls: list[int] = []
    n = [0]
    monkeypatch.setattr(memory, "freeze", lambda: calls.append(n[0]) or 0.0)

    async def run(every: int) -> None:
        task = asyncio.create_task(memory.keep_collections_short(lambda: n[0], every))
        await asyncio.sleep(0.1)
        for value in (3, 6, 9, 10, 0):  # 6 and 0 are 5 or more from the last freeze
            n[0] = value
            await asyncio.sleep(0.1)
        task.cancel()
        try:
            await task
        except asyncio.CancelledError:
            pass

    asyncio.run(run(5))
    assert calls == [0, 6, 0], calls  # the warm-up, then each change of 5 or more
    calls.clear()
    asyncio.run(run(0))
    assert calls == []


def test_freeze_moves_the_objects_alive_out_of_collections() -> None:
    keep = [{"x": i} for i in range(1000)]
    try:
        took = memory.freeze()
        assert took >= 0.0 and gc.get_freeze_count() >= len(keep)
    finally:
        gc.unfreeze()

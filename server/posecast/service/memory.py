"""Short garbage collections in a long-running server.

CPython's full (generation 2) collection walks every tracked container. In a server
process that is the database's tables, the web framework, the compiled kernels' objects,
and per character its record, spec, profile and directory entry: measured here (py-spy
and ``gc.callbacks``, 2 engine shards x 5,000 characters and a gateway on 2 vCPUs) each
full collection held the GIL for 130-260 ms, six ticks at 30 Hz, in the shards and the
gateway alike: the shards skipped those ticks and the frames came that much later.

:func:`keep_collections_short` runs one full collection and then ``gc.freeze()`` (the
objects alive move to the permanent generation, which collections do not walk; they are
still freed by reference counting) a few seconds after the warm-up, and again whenever
the number of characters has changed by ``every`` since the last time. The cost: one
full collection at those moments, and cyclic garbage made of objects that were alive
at a freeze is never collected (long-lived server state holds few cycles; the soak
benchmark watches the memory).
"""

from __future__ import annotations

import asyncio
import gc
import logging
import time
from collections.abc import Callable

log = logging.getLogger("posecast.memory")

#: Seconds after the start before the first freeze (the first ticks allocate caches).
WARMUP_SECONDS = 5.0
#: Seconds between two looks at the number of characters.
CHECK_SECONDS = 10.0


def freeze() -> float:
    """One full collection, then every object alive to the permanent generation;
    returns the seconds it took."""
    t0 = time.perf_counter()
    gc.collect()
    gc.freeze()
    return time.perf_counter() - t0


async def keep_collections_short(count: Callable[[], int], every: int) -> None:
    """Freeze after the warm-up and after every ``every`` characters that came or went
    (``count()``: the characters now); ``every`` 0: never."""
    if every <= 0:
        return
    await asyncio.sleep(WARMUP_SECONDS)
    last: int | None = None
    while True:
        n = count()
        if last is None or abs(n - last) >= every:
            took = freeze()
            log.info(
                "memory: %d objects frozen out of full collections (%d characters; %.0f ms)",
                gc.get_freeze_count(),
                n,
                1e3 * took,
            )
            last = n
        await asyncio.sleep(CHECK_SECONDS)

"""The ticker of an engine shard: the same as the single process's (``service.ticker``),
but its deadlines are the cluster's clock (tick ``n`` due at ``epoch + n / rate``, Unix
seconds), so every shard computes tick ``n`` at the same moment and labels its output
with ``n``. A shard that falls behind skips to the newest due tick (counted), as the
single process does; its engine then advances one step for several cluster ticks.
"""

from __future__ import annotations

import math
import time

from ..metrics import Metrics
from ..ticker import Ticker, TickFn
from .bus import ClusterClock


class ClusterTicker(Ticker):
    """Run ``tick_fn(stamp)`` at the cluster's tick deadlines until :meth:`stop`
    (``stamp``: the tick's scheduled Unix time; :attr:`tick`: the last tick run)."""

    def __init__(self, clock: ClusterClock, tick_fn: TickFn, metrics: Metrics) -> None:
        super().__init__(clock.rate, tick_fn, metrics)
        self.cluster_clock = clock
        self.tick = clock.tick_at(time.time())

    async def run(self) -> None:
        cc = self.cluster_clock
        n = cc.tick_at(time.time()) + 1
        while not self._stop.is_set():
            deadline = cc.time_of(n)
            if await self.wait_until(deadline, time.time):
                break
            now = time.time()
            due = cc.tick_at(now)
            if due > n:  # late by a whole tick or more: run the newest due one
                self.skipped += due - n
                self.metrics.ticks_skipped.inc(due - n)
                n = due
                deadline = cc.time_of(n)
            self.tick = n
            await self.run_tick(n, now - deadline, deadline)
            n += 1


def tick_of(clock: ClusterClock, stamp: float) -> int:
    """The cluster tick whose scheduled time is ``stamp``."""
    return math.floor((stamp - clock.epoch) * clock.rate + 0.5)

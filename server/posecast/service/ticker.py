"""The fixed-rate clock of the daemon.

Deadlines are absolute on the monotonic clock: tick n is due at ``start + n * period``,
so sleeping late never accumulates drift (aiortc's pacing, not uvicorn's sleep loop).
When a tick starts a whole period or more after its deadline, the deadlines that passed
are skipped and counted: the ticker runs the newest due tick at once and never bursts to
catch up. Skipped deadlines do not advance the engine: frame numbers stay consecutive and
the animation runs slower than real time while the machine is overloaded. A late tick still
yields to the event loop once before it runs, so sockets and HTTP are served in between.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Awaitable, Callable

from .metrics import Metrics

log = logging.getLogger("posecast.ticker")

#: Called once per tick with the tick's scheduled time (Unix seconds).
TickFn = Callable[[float], Awaitable[None]]
#: Seconds between two log lines about failing ticks (a failure every tick would
#: otherwise write a traceback 30 times a second).
LOG_INTERVAL = 10.0


class Ticker:
    """Run ``tick_fn`` at ``rate`` Hz until :meth:`stop`.

    Args:
        rate: ticks per second.
        tick_fn: the tick's work; an exception it raises is counted
            (``posecast_ticks_failed_total``) and logged (the first with its traceback,
            then one summary line per ``LOG_INTERVAL`` while failures go on), and the
            ticker goes on with the next deadline.
        metrics: where lateness, durations and skipped ticks go.
        clock: the monotonic clock (seconds), injectable for tests.
        stamp: converts a reading of ``clock`` to the server clock (Unix seconds).
    """

    def __init__(
        self,
        rate: float,
        tick_fn: TickFn,
        metrics: Metrics,
        clock: Callable[[], float] = time.monotonic,
        stamp: Callable[[float], float] | None = None,
    ) -> None:
        if not rate > 0:
            raise ValueError(f"rate must be > 0 Hz, got {rate}")
        self.period = 1.0 / rate
        self.tick_fn = tick_fn
        self.metrics = metrics
        self.clock = clock
        self.stamp = stamp or (lambda m: time.time() - (clock() - m))
        self.deadline_index = 0
        self.skipped = 0
        self.failures = 0
        #: Monotonic time and description of the last failed tick (None: none yet).
        self.last_failure: tuple[float, str] | None = None
        self._logged_at = -math.inf
        self._unlogged = 0
        self._stop = asyncio.Event()
        self._task: asyncio.Task[None] | None = None

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self.run(), name="posecast-ticker")

    async def stop(self) -> None:
        self._stop.set()
        if self._task is not None:
            await self._task

    def _failed(self, n: int, e: Exception) -> None:
        self.failures += 1
        self.metrics.ticks_failed.inc()
        now = self.clock()
        self.last_failure = (now, f"{type(e).__name__}: {e}"[:300])
        if now - self._logged_at >= LOG_INTERVAL:
            if self._unlogged:
                log.error("tick %d failed (%d more failures since the last report): %s",
                          n, self._unlogged, self.last_failure[1])  # fmt: skip
            else:
                log.exception("tick %d failed", n)
            self._logged_at = now
            self._unlogged = 0
        else:
            self._unlogged += 1

    def failing_since(self, window: float) -> str | None:
        """The last failure's description if a tick failed within ``window`` seconds."""
        if self.last_failure is None or self.clock() - self.last_failure[0] > window:
            return None
        return self.last_failure[1]

    async def wait_until(self, deadline: float, clock: Callable[[], float]) -> bool:
        """Wait until ``deadline`` (seconds on ``clock``) or :meth:`stop`, whichever comes
        first; returns True when stopped. Late (the deadline passed), it still lets the
        loop run once (accept connections, read sockets, answer HTTP) before the tick, or
        a ticker that stays behind would hold the loop for good (the tick itself does not
        suspend)."""
        delay = deadline - clock()
        if delay > 0:
            try:
                await asyncio.wait_for(self._stop.wait(), delay)
                return True
            except TimeoutError:
                return False
        await asyncio.sleep(0)
        return self._stop.is_set()

    async def run_tick(self, n: int, late: float, stamp: float) -> None:
        """Run tick ``n``, ``late`` seconds after its deadline, as ``tick_fn(stamp)``
        (``stamp``: its scheduled Unix time), counting its lateness, duration and failure;
        :attr:`deadline_index` becomes ``n + 1``."""
        self.metrics.tick_lateness.observe(max(0.0, late))
        t0 = time.perf_counter()
        try:
            await self.tick_fn(stamp)
        except Exception as e:
            self._failed(n, e)
        self.metrics.tick_duration.observe(time.perf_counter() - t0)
        self.metrics.ticks.inc()
        self.deadline_index = n + 1

    async def run(self) -> None:
        period = self.period
        start = self.clock()
        n = 0
        while not self._stop.is_set():
            deadline = start + n * period
            if await self.wait_until(deadline, self.clock):
                break
            now = self.clock()
            behind = math.floor((now - deadline) / period)
            if behind >= 1:
                n += behind
                deadline += behind * period
                self.skipped += behind
                self.metrics.ticks_skipped.inc(behind)
            # the tick's time: its deadline
            await self.run_tick(n, now - deadline, self.stamp(deadline))
            n += 1

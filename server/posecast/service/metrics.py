"""Counters, gauges and histograms in the Prometheus text exposition format (version 0.0.4).

Small on purpose (no client library): each metric is a name, a help text and values per
label set. Values are updated from the event loop and the tick thread; each value has a
single writer, so plain float updates suffice under the GIL.
"""

from __future__ import annotations

import bisect
import gc
import math
from collections.abc import Callable, Iterable, Sequence

LabelValues = tuple[str, ...]


def _fmt(v: float) -> str:
    if math.isinf(v):
        return "+Inf" if v > 0 else "-Inf"
    if v == int(v) and abs(v) < 1e15:
        return str(int(v))
    return repr(float(v))


def _escape(v: str) -> str:
    return v.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _labels(names: Sequence[str], values: LabelValues, extra: str = "") -> str:
    parts = [f'{n}="{_escape(v)}"' for n, v in zip(names, values, strict=True)]
    if extra:
        parts.append(extra)
    return "{" + ",".join(parts) + "}" if parts else ""


class _Metric:
    kind = "untyped"

    def __init__(self, name: str, help: str, labels: Sequence[str] = ()) -> None:
        self.name = name
        self.help = help
        self.label_names = tuple(labels)

    def _key(self, labels: Sequence[str]) -> LabelValues:
        if len(labels) != len(self.label_names):
            raise ValueError(f"{self.name} takes labels {self.label_names}, got {tuple(labels)}")
        return tuple(str(v) for v in labels)

    def header(self) -> list[str]:
        return [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} {self.kind}"]

    def samples(self) -> list[str]:
        raise NotImplementedError


class Counter(_Metric):
    """A monotonically increasing count (name should end in ``_total``)."""

    kind = "counter"

    def __init__(self, name: str, help: str, labels: Sequence[str] = ()) -> None:
        super().__init__(name, help, labels)
        self.values: dict[LabelValues, float] = {} if labels else {(): 0.0}

    def inc(self, amount: float = 1.0, *labels: str) -> None:
        k = self._key(labels)
        self.values[k] = self.values.get(k, 0.0) + amount

    def get(self, *labels: str) -> float:
        return self.values.get(self._key(labels), 0.0)

    def samples(self) -> list[str]:
        return [
            f"{self.name}{_labels(self.label_names, k)} {_fmt(v)}"
            for k, v in sorted(self.values.items())
        ]


class Gauge(_Metric):
    """A value that goes up and down; either set, or read from a callback at scrape time."""

    kind = "gauge"

    def __init__(self, name: str, help: str, fn: Callable[[], float] | None = None) -> None:
        super().__init__(name, help)
        self.value = 0.0
        self.fn = fn

    def set(self, v: float) -> None:
        self.value = float(v)

    def get(self) -> float:
        return float(self.fn()) if self.fn is not None else self.value

    def samples(self) -> list[str]:
        return [f"{self.name} {_fmt(self.get())}"]


class Histogram(_Metric):
    """Observations counted into cumulative buckets, with their sum and count."""

    kind = "histogram"

    def __init__(self, name: str, help: str, buckets: Iterable[float]) -> None:
        super().__init__(name, help)
        self.bounds = sorted(float(b) for b in buckets)
        self.counts = [0] * (len(self.bounds) + 1)  # the last one is +Inf
        self.sum = 0.0
        self.count = 0

    def observe(self, v: float) -> None:
        self.counts[bisect.bisect_left(self.bounds, v)] += 1
        self.sum += v
        self.count += 1

    def quantile(self, q: float) -> float:
        """Upper bound of the bucket holding quantile ``q`` (for logs and tests)."""
        if self.count == 0:
            return math.nan
        target = q * self.count
        acc = 0
        for bound, c in zip([*self.bounds, math.inf], self.counts, strict=True):
            acc += c
            if acc >= target:
                return bound
        return math.inf

    def samples(self) -> list[str]:
        out = []
        acc = 0
        for bound, c in zip([*self.bounds, math.inf], self.counts, strict=True):
            acc += c
            out.append(f'{self.name}_bucket{{le="{_fmt(bound)}"}} {acc}')
        out.append(f"{self.name}_sum {_fmt(self.sum)}")
        out.append(f"{self.name}_count {self.count}")
        return out


#: Bucket bounds for durations within a tick, seconds (50 us .. 1 s).
TICK_BUCKETS = (5e-5, 1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2, 2e-2, 3.3e-2, 5e-2, 0.1, 0.25, 1.0)


class Metrics:
    """Every metric of the daemon; ``render()`` gives the ``/metrics`` page."""

    def __init__(self) -> None:
        self.tick_duration = Histogram(
            "posecast_tick_duration_seconds",
            "Wall time of one tick: engine step, encoding and hand-over to subscribers.",
            TICK_BUCKETS,
        )
        self.step_duration = Histogram(
            "posecast_step_duration_seconds", "Wall time of the engine step alone.", TICK_BUCKETS
        )
        self.tick_lateness = Histogram(
            "posecast_tick_lateness_seconds",
            "How late each tick started after its deadline on the monotonic clock.",
            TICK_BUCKETS,
        )
        self.ticks = Counter("posecast_ticks_total", "Ticks run.")
        self.ticks_skipped = Counter(
            "posecast_ticks_skipped_total", "Ticks skipped because the ticker was late."
        )
        self.ticks_failed = Counter(
            "posecast_ticks_failed_total",
            "Ticks whose engine step raised (no frame was sent for them).",
        )
        self.characters_isolated = Counter(
            "posecast_characters_isolated_total",
            "Characters isolated by the tick's fault checks, by kind: state and pose "
            "(reset), overlay (gesture dropped for a tick), layer (a layer raised).",
            ("kind",),
        )
        self.characters = Gauge("posecast_characters", "Characters on the server.")
        self.subscribers = Gauge("posecast_subscribers", "Active stream subscriptions.")
        self.stream_connections = Gauge("posecast_stream_connections", "Open /v1/stream sockets.")
        self.control_connections = Gauge(
            "posecast_control_connections", "Open /v1/control sockets."
        )
        self.frames_encoded = Counter(
            "posecast_frames_encoded_total", "Pose frames encoded (once per subscriber group)."
        )
        self.frames_sent = Counter("posecast_frames_sent_total", "Pose frames sent.")
        self.frame_bytes_sent = Counter("posecast_frame_bytes_sent_total", "Pose frame bytes sent.")
        self.send_delay = Histogram(
            "posecast_frame_send_delay_seconds",
            "From a tick's scheduled time to its frame's hand-over to the socket, per frame sent.",
            TICK_BUCKETS,
        )
        self.frames_dropped = Counter(
            "posecast_frames_dropped_total",
            "Pose frames replaced in a subscriber's one-slot buffer before it was sent.",
        )
        self.subscribers_dropped = Counter(
            "posecast_subscribers_dropped_total", "Connections the server closed.", ("reason",)
        )
        self.bml_accepted = Counter("posecast_bml_accepted_total", "BML blocks accepted.")
        self.bml_rejected = Counter(
            "posecast_bml_rejected_total", "BML blocks rejected.", ("reason",)
        )
        self.emotions_set = Counter("posecast_emotions_set_total", "Emotion requests applied.")
        self.requests = Counter(
            "posecast_http_requests_total", "REST requests answered.", ("method", "status")
        )
        self.errors = Counter(
            "posecast_errors_total", "Error answers (REST and sockets).", ("code",)
        )
        self.gc_frozen = Gauge(
            "posecast_gc_frozen_objects",
            "Objects the start-up took out of the garbage collector's scans (gc.freeze).",
            gc.get_freeze_count,
        )
        self.gc_full_passes = Gauge(
            "posecast_gc_full_collections",
            "Full (generation 2) passes of the garbage collector since the process started.",
            lambda: gc.get_stats()[2]["collections"],
        )
        self.all: list[_Metric] = [v for v in vars(self).values() if isinstance(v, _Metric)]

    def render(self) -> str:
        lines: list[str] = []
        for m in self.all:
            lines.extend(m.header())
            lines.extend(m.samples())
        return "\n".join(lines) + "\n"

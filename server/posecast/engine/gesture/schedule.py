"""The timing solver of a BML block: sync-point constraints to times, in seconds.

Each behaviour has named sync points in time order with *natural* times (its own timing
from its start: a gesture's phases, a speech's marks at the speaking rate). Constraints
pin sync points: to an absolute time (seconds after the block's start), to another
behaviour's sync point plus an offset, or to a time already known from another block.
``synchronize`` puts several sync points at one time; ``before`` / ``after`` order them.

Method (``solve``):

1. ``synchronize`` becomes pins: its anchor is an absolute (or other-block) time if it has
   one, else the first member whose behaviour is pinned by something else, else its first
   member; every other member is pinned to the anchor. A member that is pinned already
   keeps its pin and the group is checked afterwards.
2. Behaviours are solved in dependency order (a behaviour after those its pins refer to,
   and after the reference side of any before/after it is a target of; ties in document
   order). A cycle makes its behaviours impossible to schedule.
3. Placing one behaviour: no pins: it starts at the block's start with its natural timing.
   Pins (in sync order, times non-decreasing, or it is impossible): a *flexible* behaviour
   (gesture, head, pointing, gaze, posture) is time-warped piecewise linearly: between two
   pinned sync points its natural timing is scaled to fit, before the first and after the
   last it keeps its natural durations (shifted). A phase of zero natural length between
   two pins becomes a hold, the sync points inside it spread evenly. If that would start
   the behaviour before the block, the phases before the first pin are compressed into
   ``[0, pin]``. A rigid behaviour (speech: it speaks at its rate) is only shifted, so all
   its pins must agree. A ``wait`` takes any duration.
4. No phase may play more than ``MAX_SPEEDUP`` times faster than its natural timing.
5. ``before`` / ``after``: a behaviour with no pins of its own is shifted (later for after,
   earlier for before, never before the block's start) to satisfy the constraints whose
   target it is; a pinned behaviour is only checked.

Failures never raise: each becomes a message in ``Solution.warnings`` (the realizer sends
them as IMPOSSIBLE_TO_SCHEDULE), and behaviours that cannot be placed are listed in
``Solution.dropped``; a broken pin or relation is ignored where the behaviour can still
run without it.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

__all__ = ["MAX_SPEEDUP", "Ref", "Relation", "Solution", "Timing", "place", "solve"]

#: A phase may be played at most this many times faster than its natural timing.
MAX_SPEEDUP = 4.0
_EPS = 1e-9
_TOL = 1e-6


@dataclass(frozen=True)
class Ref:
    """A point in time.

    Attributes:
        behavior: a behaviour id of this block, or None for a time.
        sync: its sync point name (``"stroke"``, ``"stroke:2"``, a speech mark).
        offset: seconds added; for ``behavior=None`` the time itself (seconds after the
            block's start, may be negative for another block's past sync point).
    """

    behavior: str | None
    sync: str | None = None
    offset: float = 0.0

    def __str__(self) -> str:
        if self.behavior is None:
            return f"{self.offset:g}"
        off = f"{self.offset:+g}" if self.offset else ""
        return f"{self.behavior}:{self.sync}{off}"


@dataclass
class Timing:
    """One behaviour to place.

    Attributes:
        id: behaviour id.
        names: its sync point names in time order.
        natural: ``(n,)`` float64 natural times from its start, seconds, non-decreasing.
        flexible: phases may be stretched (False: only shifted, e.g. speech).
        free: any duration (``wait``): start and end are placed independently.
        pins: sync name -> where it must be.
        stiff: ``(n - 1,)`` bool per segment between consecutive sync points: a segment
            that keeps its natural length while elastic ones can absorb a change (a
            gesture's stroke); None: all elastic.
    """

    id: str
    names: tuple[str, ...]
    natural: NDArray[np.float64]
    flexible: bool = True
    free: bool = False
    pins: dict[str, Ref] = field(default_factory=dict)
    stiff: tuple[bool, ...] | None = None

    def __post_init__(self) -> None:
        if self.stiff is not None and len(self.stiff) != len(self.names) - 1:
            raise ValueError(f"{self.id}: stiff needs one flag per segment")
        n = np.asarray(self.natural, dtype=np.float64)
        v = n.tolist() if n.ndim == 1 else None  # (plain floats: checked without numpy calls)
        if v is None or len(v) != len(self.names) or not all(map(math.isfinite, v)):
            raise ValueError(f"{self.id}: natural must be ({len(self.names)},) finite seconds")
        if any(b < a - _EPS for a, b in itertools.pairwise(v)):
            raise ValueError(f"{self.id}: natural times must be non-decreasing, got {n}")
        self.natural = n


@dataclass(frozen=True)
class Relation:
    """A constraint: ``kind`` "synchronize" (all ``targets`` and ``ref`` at one time),
    "before" (each target at or before ``ref``) or "after" (at or after ``ref``)."""

    kind: str
    targets: tuple[Ref, ...]
    ref: Ref | None = None
    id: str = ""


@dataclass
class Solution:
    """Solved times: ``times[behaviour][sync]`` in seconds after the block's start."""

    times: dict[str, dict[str, float]]
    warnings: list[tuple[str, str]]  # (behaviour id or "", message)
    dropped: list[str]

    @property
    def end(self) -> float:
        """The block's end: the latest end of a placed behaviour (0 if none)."""
        ends = [max(t.values()) for t in self.times.values() if t]
        return max(ends, default=0.0)


class _Impossible(Exception):
    pass


def place(timing: Timing, pins: dict[int, float], max_speedup: float = MAX_SPEEDUP
          ) -> NDArray[np.float64]:  # fmt: skip
    """Times ``(n,)`` of one behaviour's sync points given pinned indices -> seconds.

    Raises ``_Impossible`` (internal) with a message when the pins cannot be met.
    """
    n = timing.natural
    if not pins:
        return n - n[0]
    idx = sorted(pins)
    val = np.array([pins[i] for i in idx])
    if np.any(np.diff(val) < -_TOL):
        order = ", ".join(f"{timing.names[i]}={pins[i]:.3f}" for i in idx)
        raise _Impossible(f"its sync points would run backwards ({order})")
    if timing.free:
        out = n - n[0] + val[0] - (n[idx[0]] - n[0])
        if len(idx) > 1:
            out = np.interp(np.arange(n.size), idx, val)
        return out
    if not timing.flexible:
        shift = val - n[idx]
        if np.ptp(shift) > _TOL:
            raise _Impossible("it cannot be stretched (it speaks at a fixed rate) but its pins "
                              "ask for a different duration")  # fmt: skip
        out = n + shift[0]
        if out[0] < -_TOL:
            raise _Impossible(f"it would have to start {-out[0]:.3f} s before the block")
        return out
    seg = np.diff(n)
    stiff = np.zeros(seg.size, bool) if timing.stiff is None else np.asarray(timing.stiff)
    i0 = idx[0]
    d = seg.copy()
    for (a, ta), (b, tb) in zip(zip(idx, val, strict=True), zip(idx[1:], val[1:], strict=True),
                                strict=False):  # fmt: skip
        d[a:b] = _fit(timing, a, b, seg[a:b], stiff[a:b], tb - ta, max_speedup)
    start = val[0] - seg[:i0].sum()
    if start < -_TOL:  # compress the lead-in into [0, first pin]
        d[:i0] = _fit(timing, 0, i0, seg[:i0], stiff[:i0], val[0], max_speedup,
                      lead_in=True)  # fmt: skip
        start = 0.0
    out = np.concatenate([[start], start + np.cumsum(d)])
    out[i0:] += val[0] - out[i0]  # exact at the first pin despite rounding
    return np.maximum.accumulate(out)


def _fit(
    timing: Timing, a: int, b: int, seg: NDArray[np.float64], stiff: NDArray[np.bool_],
    total: float, max_speedup: float, lead_in: bool = False,
) -> NDArray[np.float64]:  # fmt: skip
    """New durations of the natural segments ``seg`` (sync points a..b) summing to ``total``.

    Elastic segments (preparation, holds, retraction) take the change first, so a
    gesture's stroke keeps its own dynamics; the stroke itself is scaled only when the
    elastic ones alone would have to play over ``max_speedup`` times faster. Zero-length
    elastic segments (a hold that was not there) share added time evenly.
    """
    span = float(seg.sum())
    total = max(float(total), 0.0)
    if seg.size == 0:
        return seg
    rigid = float(seg[stiff].sum())
    elastic = ~stiff
    out = None
    if elastic.any() and total >= rigid - _TOL:
        e_span = span - rigid
        if e_span > _EPS:
            f = (total - rigid) / e_span
            if f * max_speedup >= 1.0 - _TOL:
                out = np.where(elastic, seg * f, seg)
        elif total > rigid:
            out = np.where(elastic, (total - rigid) / elastic.sum(), seg)
        else:
            out = seg.copy()
    if out is None:
        if span <= _EPS:
            out = np.full(seg.size, total / seg.size)
        else:
            out = seg * (total / span)
    fast = np.flatnonzero((seg > _EPS) & (out * max_speedup < seg - _TOL))
    if fast.size:
        k = int(fast[0])
        what = (f"{timing.names[a]} to {timing.names[b]} needs {span:.3f} s but only "
                f"{total:.3f} s are left after the block's start") if lead_in else (
                f"{timing.names[a + k]} to {timing.names[a + k + 1]} would take "
                f"{out[k]:.3f} s instead of {seg[k]:.3f} s")  # fmt: skip
        raise _Impossible(f"{what} (over {max_speedup:g} times faster)")
    return out


def _anchor(members: Sequence[Ref], pinned: dict[str, dict[str, Ref]]) -> Ref:
    for m in members:
        if m.behavior is None:
            return m
    for m in members:
        if m.behavior is not None and pinned.get(m.behavior):
            return m
    return members[0]


def _order(timings: Sequence[Timing], deps: dict[str, set[str]]) -> tuple[list[str], list[str]]:
    """Kahn's algorithm, ties in document order; returns (order, behaviours on cycles)."""
    ids = [t.id for t in timings]
    pending = {i: {d for d in deps[i] if d in deps and d != i} for i in ids}
    order: list[str] = []
    while True:
        ready = [i for i in ids if i in pending and not pending[i]]
        if not ready:
            break
        i = ready[0]
        order.append(i)
        del pending[i]
        for rest in pending.values():
            rest.discard(i)
    return order, [i for i in ids if i in pending]


def solve(
    timings: Sequence[Timing], relations: Sequence[Relation] = (),
    max_speedup: float = MAX_SPEEDUP,
) -> Solution:  # fmt: skip
    """Place every behaviour (see the module docstring). Never raises on bad timing."""
    by_id = {t.id: t for t in timings}
    pins: dict[str, dict[str, Ref]] = {t.id: dict(t.pins) for t in timings}
    warnings: list[tuple[str, str]] = []
    checks: list[tuple[Ref, Ref, str]] = []

    def known(r: Ref, what: str) -> bool:
        if r.behavior is None:
            return True
        t = by_id.get(r.behavior)
        if t is None or r.sync not in t.names:
            warnings.append((r.behavior or "", f"{what}: no sync point {r}"))
            return False
        return True

    for b in list(pins):  # drop pins to unknown sync points
        for s, r in list(pins[b].items()):
            if s not in by_id[b].names or not known(r, f"{b}:{s}"):
                del pins[b][s]
    for rel in relations:
        if rel.kind != "synchronize":
            continue
        members = [m for m in ((rel.ref,) if rel.ref else ()) + rel.targets
                   if known(m, f"constraint {rel.id or 'synchronize'}")]  # fmt: skip
        if len(members) < 2:
            continue
        anchor = _anchor(members, pins)
        for m in members:
            if m is anchor:
                continue
            if m.behavior is None or (m.sync or "") in pins[m.behavior]:
                checks.append((m, anchor, rel.id))
            else:
                assert m.sync is not None
                pins[m.behavior][m.sync] = Ref(anchor.behavior, anchor.sync,
                                               anchor.offset - m.offset)  # fmt: skip
    ordering = [r for r in relations if r.kind in ("before", "after") and r.ref is not None]
    deps: dict[str, set[str]] = {t.id: {r.behavior for r in pins[t.id].values()
                                        if r.behavior is not None} for t in timings}  # fmt: skip
    for rel in ordering:
        assert rel.ref is not None
        if rel.ref.behavior is not None:
            for tg in rel.targets:
                if tg.behavior is not None and tg.behavior in deps:
                    deps[tg.behavior].add(rel.ref.behavior)
    order, cyclic = _order(timings, deps)
    dropped = list(cyclic)
    for b in cyclic:
        warnings.append((b, "its sync points depend on each other in a cycle"))
    times: dict[str, dict[str, float]] = {}

    def at(r: Ref) -> float | None:
        if r.behavior is None:
            return r.offset
        t = times.get(r.behavior)
        return None if t is None else t[r.sync or ""] + r.offset

    for b in order:
        tm = by_id[b]
        resolved: dict[int, float] = {}
        for s, r in pins[b].items():
            v = at(r)
            if v is None:
                warnings.append((b, f"{b}:{s} refers to {r}, which could not be scheduled"))
                continue
            resolved[tm.names.index(s)] = v
        try:
            out = place(tm, resolved, max_speedup)
        except _Impossible as e:
            warnings.append((b, f"{b} cannot be scheduled: {e}"))
            dropped.append(b)
            continue
        out = _apply_order(b, tm, out, bool(resolved), ordering, at, warnings)
        times[b] = {n: float(v) for n, v in zip(tm.names, out, strict=True)}
    for m, anchor, rid in checks:
        tm_, ta = at(m), at(anchor)
        if tm_ is not None and ta is not None and abs(tm_ - ta) > _TOL:
            warnings.append((m.behavior or "", f"constraint {rid or 'synchronize'}: {m} is at "
                             f"{tm_:.3f} s but {anchor} at {ta:.3f} s"))  # fmt: skip
    return Solution(times, warnings, dropped)


def _apply_order(
    b: str, tm: Timing, out: NDArray[np.float64], pinned: bool, ordering: Sequence[Relation],
    at: Callable[[Ref], float | None], warnings: list[tuple[str, str]],
) -> NDArray[np.float64]:  # fmt: skip
    lo, hi = -np.inf, np.inf  # allowed shift interval
    rules = []
    for rel in ordering:
        assert rel.ref is not None
        tref = at(rel.ref)
        for tg in rel.targets:
            if tg.behavior != b or tref is None:
                continue
            t = out[tm.names.index(tg.sync or "")] + tg.offset
            rules.append((rel, tg, tref))
            if rel.kind == "after":
                lo = max(lo, tref - t)
            else:
                hi = min(hi, tref - t)
    if not rules:
        return out
    shift = 0.0
    if not pinned:
        shift = min(max(0.0, lo), hi)
        shift = max(shift, -float(out[0]))  # never before the block's start
    out = out + shift
    for rel, tg, tref in rules:
        t = out[tm.names.index(tg.sync or "")] + tg.offset
        if (rel.kind == "after" and t < tref - _TOL) or (rel.kind == "before" and t > tref + _TOL):
            warnings.append((b, f"constraint {rel.id or rel.kind}: {tg} at {t:.3f} s cannot be "
                             f"{rel.kind} {rel.ref} at {tref:.3f} s"))  # fmt: skip
    return out

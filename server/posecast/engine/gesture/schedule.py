"""The timing solver of a BML block: sync-point constraints to times, in seconds.

Each behaviour has named sync points in time order with *natural* times (its own timing
from its start: a gesture's phases, a speech's marks at the speaking rate). Constraints
pin sync points: to an absolute time (seconds after the block's start), to another
behaviour's sync point plus an offset (its own included: ``end="h1:start+1"``), or to a
time already known from another block. ``synchronize`` puts several sync points at one
time; ``before`` / ``after`` order them.

Method (``solve``):

1. References are checked: a pin to a sync point that its (known) target behaviour does
   not have drops the behaviour holding it; a pin to a behaviour that is not there is
   ignored (the behaviour runs without it). ``synchronize`` becomes pins: its anchor is
   an absolute (or other-block) time if it has one, else the first member whose
   behaviour is pinned by something else, else its first member; every other member is
   pinned to the anchor. A member that is pinned already keeps its pin and the group is
   checked afterwards.
2. *Groups*: behaviours linked by any constraint (a pin to another behaviour, a
   synchronize, a before / after) form a group. A group is *anchored* if any of its
   constraints names an absolute time (a number, or another block's sync point).
3. Behaviours are solved in dependency order (a behaviour after those its pins refer to,
   and after the reference side of any before/after it is a target of; ties in document
   order). A cycle makes its behaviours impossible to schedule.
4. Placing one behaviour: no pins: it starts at its group's start (0 s) with its natural
   timing. Pins (in sync order, times non-decreasing, or it is impossible): a
   *flexible* behaviour (gesture, head, pointing, gaze, posture) is time-warped
   piecewise linearly: between two pinned sync points its natural timing is scaled to
   fit, before the first and after the last it keeps its natural durations (shifted). A
   phase of zero natural length between two pins becomes a hold, the sync points inside
   it spread evenly. A rigid behaviour (speech: it speaks at its rate) is only shifted,
   so all its pins must agree. A ``wait`` takes any duration. Pins to the behaviour's own
   sync points (self-references) take the time of the point they name: pinned, or where
   the behaviour's other pins put it.
5. No phase may play more than ``MAX_SPEEDUP`` times faster than its natural timing.
6. ``before`` / ``after``: a behaviour with no pins of its own is shifted (later for
   after, earlier for before) to satisfy the constraints whose target it is; a pinned
   behaviour is only checked.
7. *Time shift*: in a group that is not anchored, sync points may come out before the
   block's start (a gesture whose stroke is tied to a speech's first word needs its
   preparation before it); the whole group is then moved later by the largest such lead,
   so that its earliest sync point is at the block's start and every constraint between
   its behaviours still holds. Other groups do not move. In an anchored group nothing
   moves: a behaviour whose phases before its first pin would start before the block
   has them compressed into ``[0, pin]`` (within ``MAX_SPEEDUP``), and one that would
   still have a sync point before the block's start cannot be scheduled. Unpinned
   behaviours there are never shifted (by before / after) before the block's start.

Failures never raise: each becomes a message in ``Solution.warnings`` (the realizer sends
them as IMPOSSIBLE_TO_SCHEDULE), behaviours that cannot be placed are listed in
``Solution.dropped``, behaviours placed without one of their constraints in
``Solution.unmet``, and constraints not met in ``Solution.broken``; a broken pin or
relation is ignored where the behaviour can still run without it. Every time of a
solution is finite and >= 0.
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
    "before" (each target at or before ``ref``) or "after" (at or after ``ref``).
    ``required``: inside ``<required>`` (the realizer refuses the block if it is not met)."""

    kind: str
    targets: tuple[Ref, ...]
    ref: Ref | None = None
    id: str = ""
    required: bool = False


@dataclass
class Solution:
    """Solved times: ``times[behaviour][sync]`` in seconds after the block's start (>= 0).

    Attributes:
        times: the placed behaviours.
        warnings: ``(behaviour id or "", message)`` for everything not done as asked.
        dropped: behaviours that could not be placed.
        unmet: placed behaviours that run without one of their constraints.
        broken: indices (into the relations given) of constraints not met.
        shifted: behaviour -> seconds its group was moved later by the time shift.
    """

    times: dict[str, dict[str, float]]
    warnings: list[tuple[str, str]]
    dropped: list[str]
    unmet: set[str] = field(default_factory=set)
    broken: set[int] = field(default_factory=set)
    shifted: dict[str, float] = field(default_factory=dict)

    @property
    def end(self) -> float:
        """The block's end: the latest end of a placed behaviour (0 if none)."""
        ends = [max(t.values()) for t in self.times.values() if t]
        return max(ends, default=0.0)


class _Impossible(Exception):
    pass


def place(timing: Timing, pins: dict[int, float], max_speedup: float = MAX_SPEEDUP,
          *, start: float = 0.0, early: bool = False) -> NDArray[np.float64]:  # fmt: skip
    """Times ``(n,)`` of one behaviour's sync points given pinned indices -> seconds.

    Args:
        start: where an unpinned behaviour starts (its group's start).
        early: sync points may fall before 0 (a group that the time shift moves later);
            False: the lead-in before the first pin is compressed into ``[0, pin]`` and a
            sync point before 0 is impossible.

    Raises ``_Impossible`` (internal) with a message when the pins cannot be met.
    """
    n = timing.natural
    if not pins:
        return n - n[0] + start
    idx = sorted(pins)
    val = np.array([pins[i] for i in idx])
    if np.any(np.diff(val) < -_TOL):
        order = ", ".join(f"{timing.names[i]}={pins[i]:.3f}" for i in idx)
        raise _Impossible(f"its sync points would run backwards ({order})")
    if not early and val[0] < -_TOL:
        raise _Impossible(f"{timing.names[idx[0]]} would be at {val[0]:.3f} s, before the "
                          "block's start")  # fmt: skip
    if timing.free:
        out = n - n[0] + val[0] - (n[idx[0]] - n[0])
        if len(idx) > 1:
            out = np.interp(np.arange(n.size), idx, val)
        return _check_start(timing, out, early)
    if not timing.flexible:
        shift = val - n[idx]
        if np.ptp(shift) > _TOL:
            raise _Impossible("it cannot be stretched (it speaks at a fixed rate) but its pins "
                              "ask for a different duration")  # fmt: skip
        return _check_start(timing, n + shift[0], early)
    seg = np.diff(n)
    stiff = np.zeros(seg.size, bool) if timing.stiff is None else np.asarray(timing.stiff)
    i0 = idx[0]
    d = seg.copy()
    for (a, ta), (b, tb) in zip(zip(idx, val, strict=True), zip(idx[1:], val[1:], strict=True),
                                strict=False):  # fmt: skip
        d[a:b] = _fit(timing, a, b, seg[a:b], stiff[a:b], tb - ta, max_speedup)
    first = val[0] - seg[:i0].sum()
    if first < -_TOL and not early:  # compress the lead-in into [0, first pin]
        d[:i0] = _fit(timing, 0, i0, seg[:i0], stiff[:i0], val[0], max_speedup,
                      lead_in=True)  # fmt: skip
        first = 0.0
    out = np.concatenate([[first], first + np.cumsum(d)])
    out[i0:] += val[0] - out[i0]  # exact at the first pin despite rounding
    return np.maximum.accumulate(out)


def _check_start(timing: Timing, out: NDArray[np.float64], early: bool) -> NDArray[np.float64]:
    if not early and out[0] < -_TOL:
        raise _Impossible(f"it would have to start {-out[0]:.3f} s before the block")
    return out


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


class _Groups:
    """Union-find over behaviour ids; a group is anchored when one of its constraints
    names an absolute time."""

    def __init__(self, ids: Sequence[str]) -> None:
        self.parent = {i: i for i in ids}
        self.anchored: set[str] = set()

    def find(self, i: str) -> str:
        while self.parent[i] != i:
            self.parent[i] = self.parent[self.parent[i]]
            i = self.parent[i]
        return i

    def link(self, refs: Sequence[Ref]) -> None:
        """Put the behaviours of ``refs`` in one group (anchored if one is a time)."""
        ids = [r.behavior for r in refs if r.behavior is not None and r.behavior in self.parent]
        absolute = any(r.behavior is None for r in refs)
        if not ids:
            return
        root = self.find(ids[0])
        for i in ids[1:]:
            other = self.find(i)
            if other != root:
                self.parent[other] = root
                if other in self.anchored:
                    self.anchored.add(root)
        if absolute:
            self.anchored.add(root)

    def is_anchored(self, i: str) -> bool:
        return self.find(i) in self.anchored


def solve(
    timings: Sequence[Timing], relations: Sequence[Relation] = (),
    max_speedup: float = MAX_SPEEDUP,
) -> Solution:  # fmt: skip
    """Place every behaviour (see the module docstring). Never raises on bad timing."""
    by_id = {t.id: t for t in timings}
    pins: dict[str, dict[str, Ref]] = {t.id: dict(t.pins) for t in timings}
    warnings: list[tuple[str, str]] = []
    unmet: set[str] = set()
    broken: set[int] = set()
    pre_dropped: list[str] = []
    checks: list[tuple[Ref, Ref, str, int]] = []

    def missing(r: Ref) -> str | None:
        """Why ``r`` names a sync point that its (known) behaviour does not have."""
        t = by_id.get(r.behavior or "")
        if t is None or r.sync in t.names:
            return None
        return (f"{r.behavior} has no sync point {r.sync!r} (it has "
                f"{', '.join(t.names)})")  # fmt: skip

    for b in list(pins):  # 1. check the pins
        for s, r in list(pins[b].items()):
            if s not in by_id[b].names:
                warnings.append((b, f"{b} has no sync point {s!r} to pin; {b}:{s}={r} ignored"))
                unmet.add(b)
                del pins[b][s]
            elif r.behavior is not None and r.behavior not in by_id:
                warnings.append((b, f"{b}:{s} refers to {r}: there is no behaviour "
                                 f"{r.behavior}; the reference is ignored"))  # fmt: skip
                unmet.add(b)
                del pins[b][s]
            elif (why := missing(r)) is not None:
                warnings.append((b, f"{b}:{s} refers to {r}, but {why}; {b} is dropped"))
                pre_dropped.append(b)
                break
    for k, rel in enumerate(relations):
        for m in ((rel.ref,) if rel.ref else ()) + rel.targets:
            why = None if m.behavior is None else (
                "there is no behaviour " + m.behavior if m.behavior not in by_id
                else missing(m))  # fmt: skip
            if why is not None:
                warnings.append((m.behavior or "", f"constraint {rel.id or rel.kind}: {m}: "
                                 f"{why}; that sync point is left out"))  # fmt: skip
                broken.add(k)
    gone = set(pre_dropped)

    def usable(m: Ref) -> bool:
        return m.behavior is None or (m.behavior in by_id and missing(m) is None)

    for k, rel in enumerate(relations):
        if rel.kind != "synchronize":
            continue
        members = [m for m in ((rel.ref,) if rel.ref else ()) + rel.targets if usable(m)]
        if any(m.behavior in gone for m in members):
            broken.add(k)
            members = [m for m in members if m.behavior not in gone]
        if len(members) < 2:
            continue
        anchor = _anchor(members, pins)
        for m in members:
            if m is anchor:
                continue
            if m.behavior is None or (m.sync or "") in pins[m.behavior]:
                checks.append((m, anchor, rel.id, k))
            else:
                assert m.sync is not None
                pins[m.behavior][m.sync] = Ref(anchor.behavior, anchor.sync,
                                               anchor.offset - m.offset)  # fmt: skip
    ordering = [(k, r) for k, r in enumerate(relations)
                if r.kind in ("before", "after") and r.ref is not None]  # fmt: skip
    # 2. groups
    groups = _Groups([t.id for t in timings])
    for b, ps in pins.items():
        for r in ps.values():
            if b not in gone and r.behavior not in gone:
                groups.link([Ref(b), r])
    for rel in relations:
        groups.link([m for m in ((rel.ref,) if rel.ref else ()) + rel.targets
                     if usable(m) and m.behavior not in gone])  # fmt: skip
    # 3. order
    deps: dict[str, set[str]] = {t.id: {r.behavior for r in pins[t.id].values()
                                        if r.behavior is not None} for t in timings}  # fmt: skip
    for _, rel in ordering:
        assert rel.ref is not None
        if rel.ref.behavior is not None:
            for tg in rel.targets:
                if tg.behavior is not None and tg.behavior in deps:
                    deps[tg.behavior].add(rel.ref.behavior)
    order, cyclic = _order(timings, deps)
    cycle_warnings = [(b, "its sync points depend on each other in a cycle") for b in cyclic
                      if b not in gone]  # fmt: skip

    def run(base: dict[str, float]) -> tuple[dict[str, dict[str, float]], list[tuple[str, str]],
                                               list[str], set[str], set[int]]:  # fmt: skip
        """4-6. Place every behaviour, each group starting at ``base[group]``."""
        times: dict[str, dict[str, float]] = {}
        warns: list[tuple[str, str]] = []
        dropped = [b for b in by_id if b in gone or b in cyclic]
        lost: set[str] = set()
        unmet_k: set[int] = set()

        def at(r: Ref) -> float | None:
            if r.behavior is None:
                return r.offset
            t = times.get(r.behavior)
            return None if t is None else t[r.sync or ""] + r.offset

        for b in order:
            if b in gone:
                continue
            tm = by_id[b]
            early = not groups.is_anchored(b)
            start = base.get(groups.find(b), 0.0)
            resolved: dict[int, float] = {}
            own: dict[str, Ref] = {}
            for s, r in pins[b].items():
                if r.behavior == b:
                    own[s] = r
                    continue
                v = at(r)
                if v is None:
                    warns.append((b, f"{b}:{s} refers to {r}, which could not be scheduled; "
                                  "the reference is ignored"))  # fmt: skip
                    lost.add(b)
                    continue
                resolved[tm.names.index(s)] = v
            try:
                if own:
                    _resolve_own(tm, resolved, own, max_speedup, start, early)
                out = place(tm, resolved, max_speedup, start=start, early=early)
            except _Impossible as e:
                warns.append((b, f"{b} cannot be scheduled: {e}"))
                dropped.append(b)
                continue
            out = _apply_order(b, tm, out, bool(resolved), ordering, at, warns, lost, unmet_k,
                               early)  # fmt: skip
            times[b] = {n: float(v) for n, v in zip(tm.names, out, strict=True)}
        for k, rel in enumerate(relations):  # a constraint on a dropped behaviour is not met
            if any(m.behavior in dropped for m in ((rel.ref,) if rel.ref else ()) + rel.targets):
                unmet_k.add(k)
        for m, anchor, rid, k in checks:
            tm_, ta = at(m), at(anchor)
            if tm_ is not None and ta is not None and abs(tm_ - ta) > _TOL:
                warns.append((m.behavior or "", f"constraint {rid or 'synchronize'}: {m} is "
                              f"at {tm_:.3f} s but {anchor} at {ta:.3f} s"))  # fmt: skip
                unmet_k.add(k)
                if m.behavior is not None:
                    lost.add(m.behavior)
        return times, warns, dropped, lost, unmet_k

    times, warns, dropped, lost, unmet_k = run({})
    # 7. the time shift of groups that are not anchored
    lead: dict[str, float] = {}
    for b, t in times.items():
        g = groups.find(b)
        if g not in groups.anchored and t:
            lead[g] = min(lead.get(g, 0.0), min(t.values()))
    base = {g: -v for g, v in lead.items() if v < -_TOL}
    shifted: dict[str, float] = {}
    if base:
        times, warns, dropped, lost, unmet_k = run(base)
        shifted = {b: base[groups.find(b)] for b in times if groups.find(b) in base}
    for t in times.values():  # rounding: nothing before the block's start
        for name, v in t.items():
            if v < 0.0:
                t[name] = 0.0
    return Solution(times, warnings + cycle_warnings + warns, dropped, unmet | lost,
                    broken | unmet_k, shifted)  # fmt: skip


def _resolve_own(tm: Timing, resolved: dict[int, float], own: dict[str, Ref],
                 max_speedup: float, start: float, early: bool) -> None:  # fmt: skip
    """Add the pins of ``tm`` that refer to its own sync points to ``resolved`` (in place).

    A self-reference takes the time of the sync point it names: that point's pin, or,
    when it has none, the time the behaviour's other pins give it (which it then keeps).
    Raises ``_Impossible`` for a sync point pinned to itself with an offset, or pins that
    name each other in a cycle.
    """
    names = tm.names
    pending = dict(own)
    while pending:
        done = False
        for s, r in list(pending.items()):
            if r.sync == s:
                if abs(r.offset) > _TOL:
                    raise _Impossible(f"{s} cannot be {r.offset:+g} s from itself")
                del pending[s]
                done = True
                continue
            j = names.index(r.sync or "")
            if r.sync not in pending and j in resolved:
                resolved[names.index(s)] = resolved[j] + r.offset
                del pending[s]
                done = True
        if done:
            continue
        ready = [r for r in pending.values() if r.sync not in pending]
        if not ready:
            cycle = ", ".join(f"{s}={r}" for s, r in pending.items())
            raise _Impossible(f"its own sync points refer to each other in a cycle ({cycle})")
        j = names.index(ready[0].sync or "")
        resolved[j] = float(place(tm, resolved, max_speedup, start=start, early=early)[j])


def _apply_order(
    b: str, tm: Timing, out: NDArray[np.float64], pinned: bool,
    ordering: Sequence[tuple[int, Relation]], at: Callable[[Ref], float | None],
    warnings: list[tuple[str, str]], lost: set[str], unmet: set[int], early: bool,
) -> NDArray[np.float64]:  # fmt: skip
    lo, hi = -np.inf, np.inf  # allowed shift interval
    rules = []
    for k, rel in ordering:
        assert rel.ref is not None
        tref = at(rel.ref)
        for tg in rel.targets:
            if tg.behavior != b or (tg.sync or "") not in tm.names:
                continue
            if tref is None:
                warnings.append((b, f"constraint {rel.id or rel.kind}: {rel.ref} could not be "
                                 f"scheduled; {tg} is not kept {rel.kind} it"))  # fmt: skip
                lost.add(b)
                unmet.add(k)
                continue
            t = out[tm.names.index(tg.sync or "")] + tg.offset
            rules.append((k, rel, tg, tref))
            if rel.kind == "after":
                lo = max(lo, tref - t)
            else:
                hi = min(hi, tref - t)
    if not rules:
        return out
    shift = 0.0
    if not pinned:
        shift = min(max(0.0, lo), hi)
        if not early:
            shift = max(shift, -float(out[0]))  # never before the block's start
    out = out + shift
    for k, rel, tg, tref in rules:
        t = out[tm.names.index(tg.sync or "")] + tg.offset
        if (rel.kind == "after" and t < tref - _TOL) or (rel.kind == "before" and t > tref + _TOL):
            warnings.append((b, f"constraint {rel.id or rel.kind}: {tg} at {t:.3f} s cannot be "
                             f"{rel.kind} {rel.ref} at {tref:.3f} s"))  # fmt: skip
            lost.add(b)
            unmet.add(k)
    return out

"""Automatic annotation of gesture and supplemental clips from their kinematics.

The database manifest says *what* a clip is (a Bandai "bye" in the "sad" style); this
module finds *where* in it things happen, from joint positions of the canonical skeleton
(``(F, 25, 3)``, metres, Y up) and, for the head, global rotations (``(F, 25, 4)``):

* ``activity``: how far the hands (relative to their shoulders) and the top of the head
  (relative to the pelvis) have moved from their place in a reference frame, metres; so
  swaying, stepping or a bow's hanging arms do not count as hand motion.
* ``gesture_sync``: the seven BML sync points from the activity curve ``d(t)`` with
  maximum ``D``: ``start``/``end`` where ``d`` first rises above / last falls below
  ``0.1 D``; ``ready``/``relax`` at ``0.5 D``; ``strokeStart``/``strokeEnd`` at ``0.7 D``;
  ``stroke`` at the maximum. So ``start <= ready <= strokeStart <= stroke <= strokeEnd
  <= relax <= end`` always holds.
* ``gesture_mode``: which hand(s) do it: ``""`` when neither wrist travels 10 cm (a bow,
  a nod; see the function for how travel is measured), ``"both"`` when the lesser wrist
  travels at least half as far as the other, else ``"left"`` or ``"right"``.
* ``standing_ends``: the still standing frames at the start and the end of a clip, where
  the hands and the head stay within ``threshold`` (8 cm) of their first (last) frame
  and the feet within ``foot_tol`` (8 mm); at most ``max_s`` (1 s) long, dropped if
  shorter than ``min_s`` (0.3 s).
* ``episodes``: runs of an activity signal above ``high``, widened while it stays above
  ``low``, merged across short gaps: gestures in a long conversation recording (hands)
  or glances in a look-around recording (``head_turn``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core import rotations as R
from posecast.engine.core.skeleton import CANONICAL, NUM_JOINTS
from posecast.engine.database.motiondb import SYNC_POINTS

_J = CANONICAL.index
WRISTS = (_J["l_radiocarpal"], _J["r_radiocarpal"])
SHOULDERS = (_J["l_shoulder"], _J["r_shoulder"])
HEAD = _J["skullbase"]
CHEST = _J["vt1"]
FEET = (
    _J["l_talocrural"],
    _J["r_talocrural"],
    _J["l_metatarsophalangeal"],
    _J["r_metatarsophalangeal"],
)


def _check(positions: NDArray[Any]) -> NDArray[np.float64]:
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (NUM_JOINTS, 3) or p.shape[0] < 1:
        raise ValueError(f"positions must have shape (F >= 1, {NUM_JOINTS}, 3), got {p.shape}")
    return p


def effector_offsets(
    positions: NDArray[Any], global_quats: NDArray[Any] | None = None
) -> NDArray[np.float64]:
    """``(F, 3, 3)`` metres: each wrist relative to its shoulder, and the head relative
    to the pelvis.

    Relative to the shoulder (a translation, no rotation), a hanging arm stays put when
    the torso bends, so a bow does not count as a hand gesture. The head point is the
    top of the head (skull base plus its bone tip) when ``global_quats (F, 25, 4)`` are
    given, else the skull base itself (which barely moves in a nod).
    """
    p = _check(positions)
    head = p[:, HEAD]
    if global_quats is not None:
        g = np.asarray(global_quats, dtype=np.float64)
        head = head + R.quat_rotate(g[:, HEAD], CANONICAL.end_offsets[HEAD])
    return np.stack(
        [p[:, WRISTS[0]] - p[:, SHOULDERS[0]], p[:, WRISTS[1]] - p[:, SHOULDERS[1]],
         head - p[:, 0]], axis=1,
    )  # fmt: skip


def activity(
    positions: NDArray[Any], global_quats: NDArray[Any] | None = None, reference: int = 0
) -> NDArray[np.float64]:
    """``(F,)`` largest distance of a wrist or the head from its place at ``reference``, m
    (``effector_offsets``)."""
    e = effector_offsets(positions, global_quats)
    return np.asarray(np.linalg.norm(e - e[reference], axis=-1).max(axis=1), dtype=np.float64)


def gesture_sync(
    positions: NDArray[Any], global_quats: NDArray[Any] | None = None
) -> tuple[float, ...]:
    """Frame offsets of the seven ``SYNC_POINTS`` of a gesture clip (module docstring).

    Returns ``len(SYNC_POINTS)`` floats; all -1 when nothing moves.
    """
    d = activity(positions, global_quats, 0)
    top = float(d.max())
    if top < 1e-3:
        return (-1.0,) * len(SYNC_POINTS)

    def first(level: float) -> int:
        return int(np.argmax(d >= level * top))

    def last(level: float) -> int:
        return int(d.shape[0] - 1 - np.argmax(d[::-1] >= level * top))

    peak = int(np.argmax(d))
    pts = [first(0.1), first(0.5), first(0.7), peak, last(0.7), last(0.5), last(0.1)]
    return tuple(float(v) for v in np.maximum.accumulate(np.array(pts)))


def gesture_mode(
    positions: NDArray[Any], global_quats: NDArray[Any] | None = None, min_travel: float = 0.1
) -> str:
    """``"left"``, ``"right"``, ``"both"`` or ``""`` (no hands) for a gesture clip.

    A wrist's travel is its largest distance from where it was at the first frame,
    relative to its shoulder. With ``global_quats (F, 25, 4)`` it is also measured in
    the chest's (``vt1``) rotating frame and the smaller of the two counts: arms hanging
    in a bow stay put relative to the shoulders, arms held at the sides stay put in the
    chest's frame, and neither is a hand gesture; a wave moves in both.
    """
    p = _check(positions)
    e = effector_offsets(p)[:, :2]
    travel = np.linalg.norm(e - e[0], axis=-1).max(axis=0)  # (2,) left, right
    if global_quats is not None:
        g = np.asarray(global_quats, dtype=np.float64)
        inv = R.quat_conj(g[:, CHEST])[:, None]
        local = np.asarray(R.quat_rotate(inv, e), dtype=np.float64)
        travel = np.minimum(travel, np.linalg.norm(local - local[0], axis=-1).max(axis=0))
    hi = float(travel.max())
    if hi < min_travel:
        return ""
    if float(travel.min()) >= 0.5 * hi:
        return "both"
    return "left" if travel[0] > travel[1] else "right"


def standing_ends(
    positions: NDArray[Any],
    fps: float,
    global_quats: NDArray[Any] | None = None,
    threshold: float = 0.08,
    max_s: float = 1.0,
    min_s: float = 0.3,
    foot_tol: float = 0.008,
) -> tuple[tuple[int, int] | None, tuple[int, int] | None]:
    """Half-open frame ranges of the still standing start and end of a clip (or None).

    ``global_quats (F, 25, 4)``, if given, let the top of the head count (see
    ``effector_offsets``).
    """
    p = _check(positions)
    g = None if global_quats is None else np.asarray(global_quats, dtype=np.float64)
    f = p.shape[0]
    cap = max(1, round(max_s * fps))
    need = max(2, round(min_s * fps))
    feet = p[:, list(FEET)]

    def still_prefix(order: NDArray[np.int64]) -> int:
        e = effector_offsets(p[order], None if g is None else g[order])
        moved = np.linalg.norm(e - e[0], axis=-1).max(axis=1) > threshold
        ft = feet[order]
        moved |= np.linalg.norm(ft - ft[0], axis=-1).max(axis=1) > foot_tol
        n = int(np.argmax(moved)) if moved.any() else order.shape[0]
        return min(n, cap)

    idx = np.arange(f)
    n0 = still_prefix(idx)
    n1 = still_prefix(idx[::-1].copy())
    start = (0, n0) if n0 >= need else None
    end = (f - n1, f) if n1 >= need and f - n1 >= n0 else None
    return start, end


def head_turn(global_quats: NDArray[Any], reference: int = 0) -> NDArray[np.float64]:
    """``(F,)`` angle (radians) of the head's rotation relative to the pelvis, measured
    from its value at frame ``reference``; ``global_quats (F, 25, 4)`` from FK."""
    g = np.asarray(global_quats, dtype=np.float64)
    rel = R.quat_mul(R.quat_conj(g[:, 0]), g[:, HEAD])
    return np.asarray(R.quat_angle(rel[reference], rel), dtype=np.float64)


def episodes(
    signal: NDArray[Any],
    fps: float,
    high: float,
    low: float,
    min_s: float = 0.8,
    merge_s: float = 0.5,
    pad_s: float = 0.25,
) -> list[tuple[int, int]]:
    """Active stretches ``(start, stop)`` (half-open frames) of a signal ``(F,)``.

    A stretch is a run above ``high``, widened to the surrounding run above ``low``,
    merged with the next one when the gap is under ``merge_s``, padded by ``pad_s``
    each side (within the signal) and kept if at least ``min_s`` long.
    """
    x = np.asarray(signal, dtype=np.float64)
    f = x.shape[0]
    above_low = np.concatenate([[False], x > low, [False]])
    d = np.diff(above_low.astype(np.int8))
    starts, stops = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    runs = [(int(s), int(e)) for s, e in zip(starts, stops, strict=True) if np.any(x[s:e] > high)]
    merged: list[list[int]] = []
    gap = merge_s * fps
    for s, e in runs:
        if merged and s - merged[-1][1] < gap:
            merged[-1][1] = e
        else:
            merged.append([s, e])
    pad = round(pad_s * fps)
    out = []
    for s, e in merged:
        s2, e2 = max(0, s - pad), min(f, e + pad)
        if e2 - s2 >= min_s * fps:
            out.append((s2, e2))
    return out

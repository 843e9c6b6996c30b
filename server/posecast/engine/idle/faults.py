"""Fault isolation for the batched tick: find the characters whose state or pose is not
usable, with array operations over every slot at once, so that one bad character is reset
instead of stopping the crowd.

Validation at the edge keeps non-finite numbers out; these checks are the second line,
for what slips through (a bug, an extreme but valid combination). Each tick
(``Simulation.step``):

* before the pose pipeline, :func:`state_faults` checks every active slot's motion program
  (track clips within the database, positions, rates, alignments, feet, emotion, noise
  phases finite): a slot that fails would make the compiled kernels read outside the
  database (a segmentation fault) or fill its row with NaN, so it is reset first;
* :func:`overlay_faults` drops gesture overlay rows holding non-finite values (the
  character idles meanwhile);
* after it, :func:`pose_faults` checks every output row (root position and rotations
  finite): a bad row is blanked (identity rotations, the root at the character's
  position) and marked invalid for that tick (the frame's validity bit), and the slot is
  reset for the next one.

The checks cost one summing pass over each per-slot array while nothing is wrong (NaN
and infinities survive a sum; no per-character Python, no gathers); only when a sum is
not finite are the rows looked at, and only the rare faulted slots handled one by one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from posecast.engine.idle.crowd import Crowd, Overlay, Poses


@dataclass(frozen=True)
class Fault:
    """One character isolated at one tick.

    Attributes:
        slot: its crowd slot.
        kind: ``"state"`` (its motion program was unusable before the step; reset),
            ``"pose"`` (its output row was not finite; blanked, marked invalid and reset),
            ``"overlay"`` (its gesture overlay was not finite; dropped this tick) or
            ``"layer"`` (a layer provider raised; ``slot`` is -1, every character idles
            this tick).
        detail: what was wrong, for logs and error events.
        character: its id (filled in by the simulation; None for a ``layer`` fault).
    """

    slot: int
    kind: str
    detail: str
    character: str | None = None


def _rows_finite(a: NDArray[Any]) -> NDArray[np.bool_]:
    """``(n,)`` True where every value of row ``i`` of ``a (n, ...)`` is finite."""
    if a.ndim == 1:
        return np.isfinite(a)
    return np.isfinite(a.reshape(a.shape[0], -1)).all(axis=1)


def _all_finite(arrays: list[NDArray[Any]]) -> bool:
    """Whether every value of ``arrays`` is finite, in one summing pass over each (no
    temporaries): NaN and infinities survive a sum. A sum can also overflow with finite
    values (1e300 + 1e300): then the caller looks row by row, which finds nothing."""
    with np.errstate(over="ignore", invalid="ignore"):
        return all(bool(np.isfinite(np.sum(a))) for a in arrays)


def _state_floats(crowd: Crowd) -> list[NDArray[Any]]:
    fs = crowd.feet
    out: list[NDArray[Any]] = []
    for tr in (crowd.cur, crowd.prev):
        out += [tr.pos0, tr.yaw, tr.rate, tr.off]
    return [*out, crowd.heading, crowd.position, fs.lock, fs.last, fs.weight, fs.last_root_yaw,
            crowd.emotion, crowd.emotion_target, crowd.noise_phase]  # fmt: skip


def state_faults(crowd: Crowd, idx: NDArray[np.int64]) -> NDArray[np.bool_]:
    """``(n,)`` True where the motion state of slot ``idx[i]`` (active slots, ``(n,)``)
    cannot be stepped: a track's clip outside the database, a rate negative or not
    finite, or any float of its program, placement, feet, emotion or noise not finite.

    The usual answer (nothing wrong) costs one pass over each per-slot array (every
    slot, active or not, so no gathers); only then are the rows of ``idx`` looked at."""
    n_clips = crowd.frames.clip_start.shape[0]
    bad = np.zeros(idx.size, bool)
    if not idx.size:
        return bad
    cur, prev = crowd.cur, crowd.prev
    if (
        _all_finite(_state_floats(crowd))
        and min(int(cur.clip.min()), int(prev.clip.min())) >= 0
        and max(int(cur.clip.max()), int(prev.clip.max())) < n_clips
        and min(float(cur.rate.min()), float(prev.rate.min())) >= 0.0
        and int(crowd.blend_ticks.min()) >= 0
    ):
        return bad
    for tr in (cur, prev):
        clip = tr.clip[idx]
        bad |= (clip < 0) | (clip >= n_clips) | ~(tr.rate[idx] >= 0.0)
    bad |= crowd.blend_ticks[idx] < 0
    for a in _state_floats(crowd):
        bad |= ~_rows_finite(a[idx])
    return bad


def overlay_faults(overlay: Overlay) -> NDArray[np.bool_]:
    """``(M,)`` True where overlay row ``i`` holds a non-finite exp map or weight."""
    if _all_finite([overlay.expmap, overlay.weight]):
        return np.zeros(overlay.slots.size, bool)
    return ~(_rows_finite(overlay.expmap) & _rows_finite(overlay.weight))


def pose_faults(poses: Poses) -> NDArray[np.bool_]:
    """``(N,)`` True where an output row's root position or rotations are not finite
    (one summing pass over each output when they all are)."""
    if _all_finite([poses.root_pos, poses.rotations]):
        return np.zeros(poses.slots.size, bool)
    return ~(_rows_finite(poses.root_pos) & _rows_finite(poses.rotations))


def blank_rows(poses: Poses, rows: NDArray[np.int64], position: NDArray[np.float64]) -> None:
    """Overwrite ``rows (m,)`` of ``poses`` in place with a finite placeholder: identity
    rotations (w = 1), zero exp maps, the root and feet at ``position (m, 3)`` metres
    (zero where it is not finite itself). The rows go out marked invalid."""
    pos = np.where(np.isfinite(position), position, 0.0).astype(np.float32)
    poses.root_pos[rows] = pos
    poses.rotations[rows] = 0.0
    poses.rotations[rows, :, 0] = 1.0
    poses.expmap[rows] = 0.0
    poses.feet[rows] = pos[:, None, :]
    # q16 words are left as they are: an encoder sends invalid rows as identity rotations


def reset_slots(crowd: Crowd, slots: NDArray[np.int64], tick: int) -> None:
    """Start the characters in ``slots`` afresh at ``tick``, as when they were added:
    resting at the end of a balance shift, with their profile, level of detail and
    (where finite) placement and emotion; each keeps drawing from its own generator
    where it left off, so a reset is as deterministic as the rest of the tick."""
    for s in slots.tolist():
        rng = crowd.streams.generator(s)
        for name in ("position", "emotion", "emotion_target", "noise_phase"):
            row = getattr(crowd, name)[s]
            if not np.isfinite(row).all():
                row[...] = 0.0
        if not np.isfinite(crowd.heading[s]):
            crowd.heading[s] = 0.0
        if not np.isfinite(crowd.noise_phase[s]).all() or not crowd.noise_phase[s].any():
            crowd.noise_phase[s] = rng.uniform(0.0, 1.0e4, size=crowd.noise_phase.shape[1])
        crowd.style_emotion[s] = np.nan  # style weights recomputed at the next step
        crowd.last_clip[s] = -1
        crowd.forced_target[s] = -1
        crowd._unsettle(s)
        crowd._start_initial_rest(s, tick, rng)
    crowd._relayout()

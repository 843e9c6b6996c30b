"""Automatic segmentation of long standing-idle recordings into rests and balance shifts.

The paper segmented its recordings by hand (section 3.2.1); this does it from the body's
mechanics. A standing person's weight is on the foot their **centre of mass** (COM) is
over. Per frame:

1. ``centre_of_mass``: the mass-weighted mean of body-segment centres from the joint
   positions (segment masses after de Leva 1996: head 6.9%, trunk 43.5%, upper arm 2.7%,
   forearm 1.6%, hand 0.6%, thigh 14.2%, shank 4.3%, foot 1.4%).
2. ``lateral_ratio``: the COM's horizontal position projected on the line from the right
   ankle to the left ankle, normalised: 0 = over the right ankle, 1 = over the left one,
   0.5 = midway. It is smoothed with a centred moving average (``smooth_s``).
3. **Centre.** Physically "both feet" is 0.5. People differ (an asymmetric stance, a
   skeleton whose ankle joints are not mid-foot), so each recording's centre is the
   midpoint of its ratio range (10th and 90th percentiles, assuming a person shifts both
   ways over a minute or more), but clamped to ``centre_range`` = [0.35, 0.65]: the
   "both" zone may move by at most 15% of the stance width from the physical midpoint,
   so someone who only ever leans on the right leg is labelled "right", not "both".
4. ``classify``: a hysteresis state machine on ``x = ratio - centre``: it switches to
   LEFT when ``x > side_enter`` (0.15), to RIGHT when ``x < -side_enter``, to BOTH when
   ``|x| < both_enter`` (0.07), and otherwise keeps its state; so a ratio wobbling on a
   threshold never flickers between classes.
5. **Rests**: runs of one class that are *still*: smoothed ratio speed below
   ``max_ratio_speed`` (0.3 stance widths per second), COM speed below ``max_com_speed``
   (4 cm/s), and both feet planted; runs are then cut where a foot moves, so that within
   a rest each ankle stays within ``foot_tol`` (1 cm) of its mean; pieces shorter than
   ``min_rest_s`` (0.5 s) are dropped.
6. **Transitions**: between two consecutive rests of *different* classes, the frames from
   ``margin_s`` (0.2 s) before the first rest ends to ``margin_s`` after the second one
   starts (never more than half of either rest), if that is at most ``max_transition_s``
   (5 s) long and at least one foot stays planted over it (moves less than
   ``max_planted_slide``, 3 cm): a shuffle of both feet is not a balance shift.

All arrays in metres, Y up, frames at the recording's rate; pure numpy.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core.skeleton import CANONICAL, NUM_JOINTS
from posecast.engine.database.motiondb import ClipKind, Posture

_J = CANONICAL.index
ANKLES = (_J["l_talocrural"], _J["r_talocrural"])
TOES = (_J["l_metatarsophalangeal"], _J["r_metatarsophalangeal"])


def _segment_table() -> tuple[NDArray[np.float64], float]:
    """``(25, 25)`` weights W with COM = W-weighted sum of joint positions / total."""
    w = np.zeros((NUM_JOINTS, NUM_JOINTS))

    def seg(mass: float, *joints: str) -> None:
        # a segment's centre: the mean of the joints listed
        for j in joints:
            w[0, _J[j]] += mass / len(joints)

    seg(6.9, "skullbase")  # the head's centre is a few cm above it: close enough
    seg(43.5, "humanoid_root", "vl5", "vl1", "vt10", "vt6", "vt1", "vc4")
    for s in "lr":
        seg(2.7, f"{s}_shoulder", f"{s}_elbow")
        seg(1.6, f"{s}_elbow", f"{s}_radiocarpal")
        seg(0.6, f"{s}_radiocarpal")
        seg(14.2, f"{s}_hip", f"{s}_knee")
        seg(4.3, f"{s}_knee", f"{s}_talocrural")
        seg(1.4, f"{s}_talocrural", f"{s}_metatarsophalangeal")
    total = float(w[0].sum())
    return w[0] / total, total


_COM_WEIGHTS, _COM_TOTAL = _segment_table()
_COM_WEIGHTS.setflags(write=False)


def centre_of_mass(positions: NDArray[np.floating]) -> NDArray[np.float64]:
    """Approximate whole-body centre of mass ``(..., 3)`` from joint positions ``(..., 25, 3)``.

    Segment centres are the midpoints of their end joints (the trunk: the mean of the
    spine joints; the head and hands: the skull base and wrist joints); masses as in the
    module docstring.
    """
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim < 2 or p.shape[-2:] != (NUM_JOINTS, 3):
        raise ValueError(f"positions must have shape (..., {NUM_JOINTS}, 3), got {p.shape}")
    return np.einsum("j,...jk->...k", _COM_WEIGHTS, p)


def lateral_ratio(positions: NDArray[np.floating]) -> NDArray[np.float64]:
    """Where the COM sits between the ankles, ``(...,)``: 0 right ankle, 1 left ankle.

    Horizontal (x, z) projection of the COM on the right-to-left ankle line, divided by
    the ankles' horizontal distance. Values outside [0, 1] mean the COM is beyond a foot.
    """
    p = np.asarray(positions, dtype=np.float64)
    com = centre_of_mass(p)[..., [0, 2]]
    left = p[..., ANKLES[0], :][..., [0, 2]]
    right = p[..., ANKLES[1], :][..., [0, 2]]
    d = left - right
    dd = np.maximum(np.sum(d * d, axis=-1), 1e-8)
    return np.asarray(np.sum((com - right) * d, axis=-1) / dd, dtype=np.float64)


def moving_average(x: NDArray[np.floating], n: int) -> NDArray[np.float64]:
    """Centred moving average of ``x (F, ...)`` over ``n`` frames along axis 0 (edges shrink)."""
    a = np.asarray(x, dtype=np.float64)
    if n <= 1 or a.shape[0] < 2:
        return a.copy()
    h = n // 2
    c = np.concatenate([np.zeros((1, *a.shape[1:])), np.cumsum(a, axis=0)])
    i = np.arange(a.shape[0])
    lo = np.maximum(i - h, 0)
    hi = np.minimum(i + h + 1, a.shape[0])
    shape = (-1,) + (1,) * (a.ndim - 1)
    return np.asarray((c[hi] - c[lo]) / (hi - lo).reshape(shape), dtype=np.float64)


@dataclass(frozen=True)
class SegmentParams:
    """Thresholds of ``segment_idle`` (see the module docstring for what each does)."""

    smooth_s: float = 0.4
    side_enter: float = 0.15
    both_enter: float = 0.07
    centre_range: tuple[float, float] = (0.35, 0.65)
    centre_percentiles: tuple[float, float] = (10.0, 90.0)
    max_ratio_speed: float = 0.3
    max_com_speed: float = 0.04
    foot_speed: float = 0.05
    foot_tol: float = 0.0045
    side_hold: float = 0.1
    both_hold: float = 0.1
    min_shift: float = 0.15
    min_rest_s: float = 0.5
    margin_s: float = 0.2
    max_transition_s: float = 5.0
    max_planted_slide: float = 0.03


@dataclass(frozen=True)
class Segment:
    """A piece of a recording: frames ``start:stop`` (half-open) at the recording's rate."""

    kind: ClipKind
    start: int
    stop: int
    from_posture: Posture
    to_posture: Posture

    @property
    def length(self) -> int:
        return self.stop - self.start


@dataclass(frozen=True)
class Segmentation:
    """Result of ``segment_idle``.

    Attributes:
        ratio: ``(F,)`` smoothed lateral COM ratio.
        state: ``(F,)`` int8 hysteresis class per frame (``Posture`` values).
        still: ``(F,)`` bool, frames that may belong to a rest.
        centre: the recording's "both feet" ratio.
        rests, transitions: the segments found, in time order.
        rejected: counts of candidate transitions dropped, by reason.
    """

    ratio: NDArray[np.float64]
    state: NDArray[np.int8]
    still: NDArray[np.bool_]
    centre: float
    rests: list[Segment]
    transitions: list[Segment]
    rejected: dict[str, int] = field(default_factory=dict)

    def counts(self) -> dict[str, int]:
        """Transitions per ordered pair, keyed ``"left->right"`` etc. (all six present)."""
        out = {f"{a.label}->{b.label}": 0 for a in _CATS for b in _CATS if a != b}
        for t in self.transitions:
            out[f"{t.from_posture.label}->{t.to_posture.label}"] += 1
        return out


_CATS = (Posture.LEFT, Posture.RIGHT, Posture.BOTH)


def recording_centre(ratio: NDArray[np.floating], params: SegmentParams) -> float:
    """The "both feet" ratio of one recording (module docstring, step 3)."""
    lo, hi = np.percentile(np.asarray(ratio, dtype=np.float64), params.centre_percentiles)
    return float(np.clip(0.5 * (lo + hi), *params.centre_range))


def rest_category(
    positions: NDArray[np.floating], centre: float = 0.5, params: SegmentParams | None = None
) -> Posture:
    """Resting category of a short still stretch ``(F, 25, 3)`` (no recording statistics).

    Its mean lateral ratio ``x = ratio - centre``: LEFT above ``side_hold``, RIGHT below
    ``-side_hold``, BOTH in between (the nearest category: a short clip cannot be
    ambiguous).
    """
    prm = params or SegmentParams()
    x = float(np.mean(lateral_ratio(positions))) - centre
    if x > prm.side_hold:
        return Posture.LEFT
    if x < -prm.side_hold:
        return Posture.RIGHT
    return Posture.BOTH


def classify(ratio: NDArray[np.floating], centre: float, params: SegmentParams) -> NDArray[np.int8]:
    """Hysteresis classes ``(F,)`` int8 (``Posture``) of a smoothed ratio ``(F,)``.

    Frames before the first decisive one take the first decisive class (BOTH if none).
    """
    x = np.asarray(ratio, dtype=np.float64) - centre
    # Decisive frames set the state; all others keep it (hold the last decisive value).
    decisive = np.full(x.shape, -1, dtype=np.int8)
    decisive[x > params.side_enter] = Posture.LEFT
    decisive[x < -params.side_enter] = Posture.RIGHT
    decisive[np.abs(x) < params.both_enter] = Posture.BOTH
    idx = np.where(decisive >= 0, np.arange(x.shape[0]), -1)
    last = np.maximum.accumulate(idx) if idx.size else idx
    first = int(np.argmax(idx >= 0)) if np.any(idx >= 0) else -1
    if first < 0:
        return np.full(x.shape, Posture.BOTH, dtype=np.int8)
    last = np.where(last < 0, first, last)
    return decisive[last]


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """Half-open ``(start, stop)`` of each run of True in ``mask``."""
    m = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def _split_still_feet(
    feet: NDArray[np.float64], s: int, e: int, tol: float, min_len: int
) -> list[tuple[int, int]]:
    """Cut ``s:e`` into pieces in which every ankle stays within ``tol`` of its mean."""
    if e - s < min_len:
        return []
    seg = feet[s:e]  # (n, 2, 3)
    dev = np.linalg.norm(seg - seg.mean(axis=0), axis=-1).max()
    if dev <= tol:
        return [(s, e)]
    # cut where the feet move fastest, and recurse on both sides
    speed = np.linalg.norm(np.diff(seg, axis=0), axis=-1).max(axis=-1)
    k = s + 1 + int(np.argmax(speed))
    return [
        *_split_still_feet(feet, s, k, tol, min_len),
        *_split_still_feet(feet, k, e, tol, min_len),
    ]


def segment_idle(
    positions: NDArray[np.floating], fps: float, params: SegmentParams | None = None
) -> Segmentation:
    """Rests and balance shifts of one standing recording.

    Args:
        positions: ``(F, 25, 3)`` world joint positions of the canonical skeleton, metres,
            Y up, floor at y = 0 (only horizontal motion is used, so the floor may be off).
        fps: frames per second of ``positions``.
        params: thresholds (defaults ``SegmentParams()``).

    Returns:
        A ``Segmentation``; REST segments have ``from_posture == to_posture``.
    """
    prm = params or SegmentParams()
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 3 or p.shape[1:] != (NUM_JOINTS, 3):
        raise ValueError(f"positions must have shape (F, {NUM_JOINTS}, 3), got {p.shape}")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    f = p.shape[0]
    win = max(1, round(prm.smooth_s * fps))
    ratio = moving_average(lateral_ratio(p), win)
    centre = recording_centre(ratio, prm) if f else 0.5
    state = classify(ratio, centre, prm)

    feet = p[:, list(ANKLES)]  # (F, 2, 3)
    foot_points = p[:, list(ANKLES + TOES)]  # (F, 4, 3): ankles and toes
    if f >= 2:
        ratio_speed = np.abs(np.gradient(ratio)) * fps
        com = moving_average(centre_of_mass(p)[:, [0, 2]], win)
        com_speed = np.linalg.norm(np.gradient(com, axis=0), axis=-1) * fps
        foot_v = moving_average(np.linalg.norm(np.gradient(feet, axis=0), axis=-1) * fps, win)
    else:
        ratio_speed = com_speed = np.zeros(f)
        foot_v = np.zeros((f, 2))
    still = (
        (ratio_speed < prm.max_ratio_speed)
        & (com_speed < prm.max_com_speed)
        & np.all(foot_v < prm.foot_speed, axis=1)
    )

    min_len = max(2, round(prm.min_rest_s * fps))
    rests: list[Segment] = []
    change = np.flatnonzero(np.diff(state) != 0) + 1
    bounds = np.concatenate([[0], change, [f]]).astype(np.int64)
    x = ratio - centre
    rejected = {"rest_ambiguous": 0, "too_long": 0, "too_small": 0, "feet_moved": 0}
    for a, b in itertools.pairwise(bounds):
        cat = Posture(int(state[a]))
        for s, e in _runs(still[a:b]):
            for s2, e2 in _split_still_feet(foot_points, a + s, a + e, prm.foot_tol, min_len):
                m = float(x[s2:e2].mean())
                held = (
                    m > prm.side_hold
                    if cat == Posture.LEFT
                    else m < -prm.side_hold
                    if cat == Posture.RIGHT
                    else abs(m) < prm.both_hold
                )
                if held:
                    rests.append(Segment(ClipKind.REST, s2, e2, cat, cat))
                else:
                    rejected["rest_ambiguous"] += 1

    transitions: list[Segment] = []
    margin = round(prm.margin_s * fps)
    for r0, r1 in itertools.pairwise(rests):
        if r0.to_posture == r1.from_posture:
            continue
        shift = float(x[r1.start : r1.stop].mean() - x[r0.start : r0.stop].mean())
        if abs(shift) < prm.min_shift or (
            np.sign(shift)
            != np.sign(
                int(r1.to_posture == Posture.LEFT)
                - int(r1.to_posture == Posture.RIGHT)
                - int(r0.to_posture == Posture.LEFT)
                + int(r0.to_posture == Posture.RIGHT)
            )
        ):
            rejected["too_small"] += 1
            continue
        s = r0.stop - min(margin, r0.length // 2)
        e = r1.start + min(margin, r1.length // 2)
        if e - s > prm.max_transition_s * fps:
            rejected["too_long"] += 1
            continue
        seg = feet[s:e]
        travel = np.linalg.norm(seg - seg[0], axis=-1).max(axis=0)  # (2,) per foot
        if travel.min() > prm.max_planted_slide:
            rejected["feet_moved"] += 1
            continue
        transitions.append(Segment(ClipKind.TRANSITION, s, e, r0.to_posture, r1.from_posture))
    return Segmentation(ratio, state, still, centre, rests, transitions, rejected)

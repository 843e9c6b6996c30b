"""Measures of synthesized motion: pops, foot sliding, posture variation.

Used by the tests that hold the idle engine to the paper's claims and by the benchmark
that reports them. ``record`` runs a crowd and keeps, per tick, only what the measures
need, so ten minutes of twenty characters fit in a few megabytes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core import rotations as R
from posecast.engine.core.ik import LEG_JOINTS, leg_fk
from posecast.engine.database.motiondb import ClipKind, MotionDB
from posecast.engine.database.pca import full_posture_vectors
from posecast.engine.idle.crowd import Crowd, Event, Phase

#: Clip kinds the idle engine plays.
IDLE_KINDS = (ClipKind.REST, ClipKind.TRANSITION, ClipKind.SUPPLEMENTAL)


@dataclass
class Recording:
    """What ``record`` kept of a simulation (T ticks, N characters).

    Attributes:
        step: ``(T, N)`` float32, largest local joint rotation change of each character
            from the previous tick, radians (0 on the first tick).
        feet: ``(T, N, 2, 3)`` float32 left/right ankle positions in the scene, metres.
        phase: ``(T, N)`` int8, ``crowd.Phase`` of each character at each tick.
        pcs: ``(T, N, K)`` float32 full-body PC coefficients of each character's pose in
            character space (root relative to its position at the tick of recording).
        events: the crowd's decisions.
        first_tick: tick number of row 0.
        slots: ``(N,)`` int64 the slot of each column.
    """

    step: NDArray[np.float32]
    feet: NDArray[np.float32]
    phase: NDArray[np.int8]
    pcs: NDArray[np.float32]
    events: list[Event]
    first_tick: int
    slots: NDArray[np.int64] | None = None


def record(crowd: Crowd, ticks: int, start: int = 1, pcs: int = 10) -> Recording:
    """Step ``crowd`` for ``ticks`` ticks from ``start`` and keep the measures' inputs."""
    crowd.record_events = True
    n = crowd.num_characters
    step = np.zeros((ticks, n), np.float32)
    feet = np.zeros((ticks, n, 2, 3), np.float32)
    phase = np.zeros((ticks, n), np.int8)
    coef = np.zeros((ticks, n, pcs), np.float32)
    comps = np.asarray(crowd.db.pca_full.components[:pcs], np.float64)
    mean = np.asarray(crowd.db.pca_full.mean, np.float64)
    prev: NDArray[Any] | None = None
    for t in range(ticks):
        p = crowd.step(start + t)
        if prev is not None:
            step[t] = R.quat_angle(prev, p.rotations).max(axis=1)
        prev = p.rotations
        feet[t] = p.feet
        phase[t] = crowd.phase[p.slots]
        # Character space: remove the scene placement from the root.
        root = p.root_pos.astype(np.float64) - crowd.position[p.slots]
        vec = np.concatenate([root, p.expmap.reshape(n, -1).astype(np.float64)], axis=1)
        coef[t] = (vec - mean) @ comps.T
    return Recording(step, feet, phase, coef, list(crowd.events), start, crowd.slots())


def junction_steps(rec: Recording, crowd: Crowd, slots: NDArray[np.int64]) -> NDArray[np.float32]:
    """Per-tick rotation changes within the cross-fade after every clip start."""
    row = {int(s): i for i, s in enumerate(slots)}
    out = []
    for e in rec.events:
        if e.kind == "rest" or e.slot not in row:
            continue
        t0 = e.tick - rec.first_tick
        t1 = t0 + int(crowd.blend_ticks[e.slot]) + 2
        out.append(rec.step[max(t0, 1) : min(t1, rec.step.shape[0]), row[e.slot]])
    return np.concatenate(out) if out else np.zeros(0, np.float32)


def source_steps(db: MotionDB, kinds: tuple[ClipKind, ...] = IDLE_KINDS) -> NDArray[np.float32]:
    """Largest local joint rotation change between consecutive frames inside source clips.

    One value per frame pair (max over joints), at the database frame rate, radians.
    """
    vals = []
    for c in np.flatnonzero(np.isin(db.clip_kind, [int(k) for k in kinds])):
        s, e = int(db.clip_start[c]), int(db.clip_stop[c])
        if e - s >= 2:
            q = np.asarray(db.rotations[s:e], np.float64)
            vals.append(R.quat_angle(q[:-1], q[1:]).max(axis=1))
    return np.concatenate(vals).astype(np.float32)


def _segments(phase: NDArray[np.int8], value: int) -> list[tuple[int, int]]:
    """Half-open [start, stop) runs where ``phase == value`` in one character's column."""
    on = np.concatenate([[False], phase == value, [False]])
    d = np.diff(on.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def rest_foot_motion(rec: Recording, skip: int = 0) -> NDArray[np.float64]:
    """For every rest of every character, how far each foot moved from its place, metres.

    Returns ``(R,)``: the largest displacement of either ankle from its position at the
    rest's first tick (after ``skip`` ticks) over the rest.
    """
    out = []
    for i in range(rec.phase.shape[1]):
        for a, b in _segments(rec.phase[:, i], int(Phase.REST)):
            a = a + skip
            if b - a < 2:
                continue
            f = rec.feet[a:b, i].astype(np.float64)
            out.append(float(np.linalg.norm(f - f[0], axis=-1).max()))
    return np.array(out)


def shift_foot_slide(rec: Recording, db: MotionDB) -> NDArray[np.float64]:
    """For every balance shift: the slide of each foot planted throughout its source clip.

    A foot counts as planted when the database marks it in contact on every frame of the
    clip. Returns ``(S,)`` largest horizontal displacement from the shift's first tick,
    metres.
    """
    out = []
    for i in range(rec.phase.shape[1]):
        slot = None if rec.slots is None else int(rec.slots[i])
        for a, b in _segments(rec.phase[:, i], int(Phase.SHIFT)):
            ev = [e for e in rec.events
                  if e.kind == "shift" and e.tick - rec.first_tick == a
                  and (slot is None or e.slot == slot)]  # fmt: skip
            if not ev:
                continue
            c = ev[0].clip
            s, e = int(db.clip_start[c]), int(db.clip_stop[c])
            planted = np.asarray(db.contacts[s:e]).all(axis=0)
            f = rec.feet[a:b, i][:, planted][..., [0, 2]].astype(np.float64)
            if f.size:
                out.append(float(np.linalg.norm(f - f[0], axis=-1).max()))
    return np.array(out)


def source_shift_slide(db: MotionDB) -> NDArray[np.float64]:
    """The same measure as ``shift_foot_slide`` on the source transition clips themselves."""
    out = []
    for c in np.flatnonzero(db.clip_kind == int(ClipKind.TRANSITION)):
        s, e = int(db.clip_start[c]), int(db.clip_stop[c])
        planted = np.asarray(db.contacts[s:e]).all(axis=0)
        if not planted.any():
            continue
        rot = np.asarray(db.rotations[s:e], np.float64)
        _, pos = leg_fk(np.asarray(db.root_pos[s:e], np.float64), rot[:, 0], rot[:, LEG_JOINTS])
        f = pos[:, planted, 2][..., [0, 2]]
        out.append(float(np.linalg.norm(f - f[0], axis=-1).max()))
    return np.array(out)


def source_rest_foot_motion(db: MotionDB) -> NDArray[np.float64]:
    """Largest ankle displacement within each source REST clip, metres."""
    out = []
    for c in np.flatnonzero(db.clip_kind == int(ClipKind.REST)):
        s, e = int(db.clip_start[c]), int(db.clip_stop[c])
        rot = np.asarray(db.rotations[s:e], np.float64)
        _, pos = leg_fk(np.asarray(db.root_pos[s:e], np.float64), rot[:, 0], rot[:, LEG_JOINTS])
        f = pos[:, :, 2]
        out.append(float(np.linalg.norm(f - f[0], axis=-1).max()))
    return np.array(out)


def within_rest_pc_spread(rec: Recording) -> NDArray[np.float64]:
    """Pooled within-rest standard deviation of each recorded PC, ``(K,)``."""
    sq = np.zeros(rec.pcs.shape[2])
    n = 0
    for i in range(rec.phase.shape[1]):
        for a, b in _segments(rec.phase[:, i], int(Phase.REST)):
            if b - a < 3:
                continue
            x = rec.pcs[a:b, i].astype(np.float64)
            sq += ((x - x.mean(axis=0)) ** 2).sum(axis=0)
            n += b - a - 1
    return np.sqrt(sq / max(n, 1))


def source_rest_pc_spread(db: MotionDB, k: int = 10) -> NDArray[np.float64]:
    """Pooled within-clip standard deviation of the first ``k`` PCs in source REST clips."""
    comps = np.asarray(db.pca_full.components[:k], np.float64)
    sq = np.zeros(k)
    n = 0
    for c in np.flatnonzero(db.clip_kind == int(ClipKind.REST)):
        s, e = int(db.clip_start[c]), int(db.clip_stop[c])
        if e - s < 3:
            continue
        v = full_posture_vectors(np.asarray(db.root_pos[s:e]), np.asarray(db.expmap[s:e]))
        x = (np.asarray(v, np.float64) - db.pca_full.mean) @ comps.T
        sq += ((x - x.mean(axis=0)) ** 2).sum(axis=0)
        n += e - s - 1
    return np.sqrt(sq / max(n, 1))


# --------------------------------------------------------------------------- idle statistics
# How much and how a standing person moves, per *take* (one recording, or one simulated
# character), on the canonical skeleton: what ``posecast evaluate idle`` reports for
# generated and recorded motion side by side. Every measure is documented in
# ``STATISTICS``; all positions come from forward kinematics of the canonical skeleton,
# in the take's *heading frame* (turned about +Y so that the mean root heading faces +Z:
# +X is the person's left, so "lateral" is X).

#: Lateral centre-of-mass movement that counts as a weight shift (an excursion), metres.
SHIFT_EXCURSION = 0.01
#: A pop: a joint's angular speed over this (deg/s) ...
POP_SPEED = 60.0
#: ... and over this many times the mean of its speeds two frames before and after.
POP_RATIO = 3.0
#: A frame pair is frozen when no joint turns more than this (radians) and the root
#: moves less than ``FROZEN_MOVE`` (metres).
FROZEN_TURN = 1e-5
FROZEN_MOVE = 1e-6
#: Smoothing of the lateral centre of mass before excursions are counted, seconds.
SHIFT_SMOOTH_S = 0.25
#: Smoothing of the ankles before their speed is taken (marker jitter is not a step), s.
FOOT_SMOOTH_S = 0.5
#: Time step of angular speeds of the neck and head, seconds (robust to the frame rate).
ANGULAR_STEP_S = 0.125
#: Band of the head-velocity spectrum whose median frequency is the tempo, Hz.
TEMPO_BAND = (0.05, 3.0)
#: Longest lag searched for the secondary autocorrelation peak, seconds (at most half
#: the take).
MAX_PERIOD_S = 60.0


@dataclass(frozen=True)
class Statistic:
    """One idle statistic: its key, a label, its unit and how it is computed."""

    key: str
    label: str
    unit: str
    doc: str


#: The per-take statistics of ``take_statistics``, in report order.
STATISTICS: tuple[Statistic, ...] = (
    Statistic("sway_cm", "pelvis lateral sway", "cm",
              "std of the root's lateral position after a linear detrend"),
    Statistic("shifts_per_min", "weight shifts", "/min",
              "lateral centre-of-mass excursions over 1 cm (reversals of the smoothed "
              "lateral COM by more than 1 cm from its last extreme) per minute"),
    Statistic("head_cm", "head amplitude", "cm",
              "3-D std of the skull base position after a linear detrend"),
    Statistic("wrist_cm", "wrist amplitude (rel. pelvis)", "cm",
              "3-D std of each wrist's position minus the root's, after a linear detrend, "
              "mean of both wrists"),
    Statistic("neck_head_deg_s", "neck+head angular speed", "deg/s",
              "median angular speed of the skull relative to the upper chest (vt1), over "
              "steps of 0.125 s"),
    Statistic("tempo_hz", "micro-motion tempo", "Hz",
              "median frequency of the head velocity's power spectrum in 0.05-3 Hz"),
    Statistic("periodicity", "periodicity", "",
              "highest autocorrelation of the detrended lateral COM after its first zero "
              "crossing (lags up to 60 s or half the take): the secondary peak"),
    Statistic("period_s", "period of that peak", "s", "the lag of the secondary peak"),
    Statistic("foot_cm_s", "foot micro-motion", "cm/s",
              "mean horizontal speed of the ankles smoothed over 0.5 s, mean of both feet"),
    Statistic("frozen_share", "frozen frames", "",
              "share of frame pairs in which no joint turns more than 1e-5 rad and the "
              "root moves less than 1 um"),
    Statistic("pops_per_min", "pops", "/min",
              "isolated spikes per minute: a joint's local angular speed over 60 deg/s "
              "and over 3x the mean of its speeds two frames before and two after "
              "(adjacent frames of one joint count once)"),
)  # fmt: skip
STATISTIC_KEYS = tuple(s.key for s in STATISTICS)
#: The statistic of a set of takes: the busiest take's sway over the stillest one's.
SWAY_RATIO = Statistic("sway_ratio", "busiest / stillest sway", "x",
                       "largest over smallest pelvis sway among the takes")  # fmt: skip


def _detrend(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """``x (F, ...)`` minus its least-squares line along axis 0."""
    f = x.shape[0]
    if f < 2:
        return x - x.mean(axis=0)
    t = np.arange(f, dtype=np.float64)
    t -= t.mean()
    flat = x.reshape(f, -1)
    slope = (t @ (flat - flat.mean(axis=0))) / float(t @ t)
    out = flat - flat.mean(axis=0) - t[:, None] * slope[None, :]
    return out.reshape(x.shape)


def _std3(x: NDArray[np.float64]) -> float:
    """3-D standard deviation of ``x (F, 3)`` after a linear detrend, metres."""
    d = _detrend(x)
    return float(np.sqrt(np.mean(np.sum(d * d, axis=-1))))


def excursions(x: NDArray[np.float64], threshold: float) -> int:
    """The legs of a zig-zag of ``x (F,)`` with hysteresis ``threshold``: how many times
    it moves more than ``threshold`` away from its last extreme, in the direction
    opposite to the previous leg (noise smaller than the threshold never counts)."""
    count = 0
    direction = 0  # +1 rising, -1 falling, 0 not yet moved
    v0 = float(x[0]) if len(x) else 0.0
    lo = hi = ext = v0
    for v in np.asarray(x, np.float64).tolist():
        if direction == 0:
            lo, hi = min(lo, v), max(hi, v)
            if v - lo > threshold or hi - v > threshold:
                direction = 1 if v - lo > threshold else -1
                ext = v
                count += 1
        elif direction * (v - ext) >= 0:
            ext = v
        elif abs(v - ext) > threshold:
            direction, ext = -direction, v
            count += 1
    return count


def pop_frames(rotations: NDArray[Any], fps: float) -> NDArray[np.bool_]:
    """``(F,)`` bool, frames where some joint below the root pops (``STATISTICS``: speed
    over ``POP_SPEED`` and ``POP_RATIO`` times the mean of its speeds two frames before
    and two after), from local rotations ``(F, J, 4)``."""
    q = np.asarray(rotations, np.float64)[:, 1:]
    f = q.shape[0]
    out = np.zeros(f, bool)
    if f < 6:
        return out
    w = np.degrees(R.quat_angle(q[:-1], q[1:])) * fps  # (F - 1, J - 1): into frame t + 1
    nb = (w[:-4] + w[1:-3] + w[3:-1] + w[4:]) / 4.0
    mid = w[2:-2]
    pop = (mid > POP_SPEED) & (mid > POP_RATIO * nb)  # (F - 5, J - 1)
    # one event per run of adjacent frames of one joint
    start = pop & ~np.concatenate([np.zeros((1, pop.shape[1]), bool), pop[:-1]])
    out[3:-2] = start.any(axis=1)
    return out


def _secondary_peak(x: NDArray[np.float64], fps: float) -> tuple[float, float]:
    """``(peak, lag_s)``: the highest autocorrelation of ``x (F,)`` (detrended) after its
    first zero crossing, lags up to ``MAX_PERIOD_S`` or half the take; (0, 0) if none."""
    d = _detrend(np.asarray(x, np.float64)[:, None])[:, 0]
    f = d.size
    var = float(d @ d)
    if f < 8 or var <= 0:
        return 0.0, 0.0
    n = 1 << int(np.ceil(np.log2(2 * f)))
    spec = np.fft.rfft(d, n)
    acf = np.fft.irfft(spec * np.conj(spec), n)[:f] / var
    top = min(f // 2, int(MAX_PERIOD_S * fps))
    below = np.flatnonzero(acf[1:top] < 0)
    if below.size == 0:
        return 0.0, 0.0
    a = int(below[0]) + 1
    k = a + int(np.argmax(acf[a:top]))
    return float(acf[k]), k / fps


def _tempo(head: NDArray[np.float64], fps: float) -> float:
    """Median frequency (Hz) of the head velocity's power in ``TEMPO_BAND`` (Welch: 20 s
    Hann segments, half overlapping)."""
    v = np.diff(_detrend(head), axis=0) * fps
    f = v.shape[0]
    seg = min(f, round(20.0 * fps))
    if seg < 8:
        return 0.0
    win = np.hanning(seg)
    step = max(1, seg // 2)
    power = np.zeros(seg // 2 + 1)
    for a in range(0, f - seg + 1, step):
        s = v[a : a + seg] - v[a : a + seg].mean(axis=0)
        power += (np.abs(np.fft.rfft(s * win[:, None], axis=0)) ** 2).sum(axis=1)
    freq = np.fft.rfftfreq(seg, 1.0 / fps)
    band = (freq >= TEMPO_BAND[0]) & (freq <= TEMPO_BAND[1])
    p = power[band]
    if not band.any() or p.sum() <= 0:
        return 0.0
    # the frequency where the cumulative power reaches half, interpolated within its
    # bin (each bin's power spread evenly over it), so that the tempo is not stepped
    f = freq[band]
    df = float(freq[1] - freq[0])
    c = np.cumsum(p)
    k = int(np.searchsorted(c, 0.5 * c[-1]))
    before = float(c[k - 1]) if k else 0.0
    share = (0.5 * float(c[-1]) - before) / float(p[k])
    return float(f[k] - 0.5 * df + share * df)


def heading_frame(root_pos: NDArray[Any], rotations: NDArray[Any]
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:  # fmt: skip
    """Global rotations ``(F, J, 4)`` and joint positions ``(F, J, 3)`` (metres) of a
    canonical take, turned about +Y so that its mean root heading faces +Z."""
    from posecast.engine.core.kinematics import fk_canonical

    root = np.asarray(root_pos, np.float64)
    rot = R.quat_normalize(np.asarray(rotations, np.float64))
    yaw = R.quat_yaw(rot[:, 0])
    mean_yaw = float(np.arctan2(np.sin(yaw).mean(), np.cos(yaw).mean()))
    turn = R.quat_from_yaw(np.array(-mean_yaw))
    rot = rot.copy()
    rot[:, 0] = R.quat_mul(turn, rot[:, 0])
    g, pos = fk_canonical(R.quat_rotate(turn, root), rot)
    return np.asarray(g, np.float64), np.asarray(pos, np.float64)


def take_statistics(root_pos: NDArray[Any], rotations: NDArray[Any], fps: float
                    ) -> dict[str, float]:  # fmt: skip
    """The ``STATISTICS`` of one take (a recording or one simulated character).

    Args:
        root_pos: ``(F, 3)`` root positions, metres, Y up (F >= 2).
        rotations: ``(F, 25, 4)`` local rotations of the canonical skeleton (w, x, y, z).
        fps: frames per second.

    Returns:
        ``{key: value}`` for every key of ``STATISTIC_KEYS`` (finite floats), plus
        ``seconds`` (the take's length).

    Raises:
        ValueError: fewer than two frames, wrong shapes, a non-finite value or frame rate.
    """
    from posecast.engine.core.skeleton import CANONICAL
    from posecast.engine.database.segment import centre_of_mass, moving_average

    root = np.asarray(root_pos, np.float64)
    rot = np.asarray(rotations, np.float64)
    if root.ndim != 2 or root.shape[1] != 3 or rot.shape != (root.shape[0], 25, 4):
        raise ValueError(f"a take needs root (F, 3) and rotations (F, 25, 4), got "
                         f"{root.shape} and {rot.shape}")  # fmt: skip
    if root.shape[0] < 2:
        raise ValueError("a take needs at least two frames")
    if not (np.isfinite(root).all() and np.isfinite(rot).all()):
        raise ValueError("a take must be finite")
    if not (np.isfinite(fps) and 1.0 <= fps <= 1000.0):
        raise ValueError(f"fps must be in [1, 1000], got {fps}")
    j = CANONICAL.index
    f = root.shape[0]
    minutes = f / fps / 60.0
    g, pos = heading_frame(root, rot)
    com = centre_of_mass(pos)
    pelvis = pos[:, 0]
    head = pos[:, j["skullbase"]]
    wrists = [pos[:, j[f"{s}_radiocarpal"]] - pelvis for s in "lr"]
    neck = R.quat_mul(R.quat_conj(g[:, j["vt1"]]), g[:, j["skullbase"]])
    k = max(1, round(ANGULAR_STEP_S * fps))
    ang = (np.degrees(R.quat_angle(neck[:-k], neck[k:])) * fps / k
           if f > k else np.zeros(1))  # fmt: skip
    lateral = moving_average(com[:, 0], max(1, round(SHIFT_SMOOTH_S * fps)))
    feet = moving_average(pos[:, [j["l_talocrural"], j["r_talocrural"]]][..., [0, 2]],
                          max(1, round(FOOT_SMOOTH_S * fps)))  # fmt: skip
    foot_speed = np.linalg.norm(np.diff(feet, axis=0), axis=-1) * fps  # (F - 1, 2)
    turn = R.quat_angle(rot[:-1], rot[1:]).max(axis=1)
    move = np.linalg.norm(np.diff(root, axis=0), axis=-1)
    peak, lag = _secondary_peak(com[:, 0], fps)
    out = {
        "sway_cm": 100.0 * float(np.std(_detrend(pelvis[:, :1]))),
        "shifts_per_min": excursions(lateral, SHIFT_EXCURSION) / minutes,
        "head_cm": 100.0 * _std3(head),
        "wrist_cm": 100.0 * float(np.mean([_std3(w) for w in wrists])),
        "neck_head_deg_s": float(np.median(ang)),
        "tempo_hz": _tempo(head, fps),
        "periodicity": peak,
        "period_s": lag,
        "foot_cm_s": 100.0 * float(foot_speed.mean()),
        "frozen_share": float(np.mean((turn < FROZEN_TURN) & (move < FROZEN_MOVE))),
        "pops_per_min": float(pop_frames(rot, fps).sum()) / minutes,
        "seconds": f / fps,
    }
    return out


def percentiles(values: Any) -> dict[str, float]:
    """``{"p10", "median", "p90", "min", "max"}`` of a sequence of numbers."""
    v = np.asarray(list(values), np.float64)
    if v.size == 0:
        return {k: float("nan") for k in ("p10", "median", "p90", "min", "max")}
    p10, med, p90 = np.percentile(v, [10.0, 50.0, 90.0])
    return {"p10": float(p10), "median": float(med), "p90": float(p90),
            "min": float(v.min()), "max": float(v.max())}  # fmt: skip


def sway_ratio(takes: list[dict[str, float]]) -> float:
    """Largest over smallest ``sway_cm`` among ``takes`` (1 for a single take)."""
    s = np.array([t["sway_cm"] for t in takes], np.float64)
    if s.size == 0:
        return float("nan")
    return float(s.max() / max(float(s.min()), 1e-9))


def simulate_takes(
    db: MotionDB,
    characters: int,
    seconds: float,
    *,
    tick_rate: float = 30.0,
    emotion: tuple[float, float] = (0.0, 0.0),
    profile: Any = None,
    seed: int = 0,
    library: Any = None,
    backend: str = "auto",
    trait_spread: dict[str, float] | None = None,
) -> list[tuple[NDArray[np.float32], NDArray[np.float32]]]:
    """Simulate ``characters`` characters (seeds ``seed + i``, spaced 2 m apart, one
    ``profile`` or one per character) for ``seconds`` at ``tick_rate`` and return each
    one's take ``(root_pos (T, 3), rotations (T, 25, 4))`` in the scene, float32, as
    ``posecast simulate --bvh-out`` writes it; ``take_statistics`` measures it."""
    crowd = Crowd(db, tick_rate=tick_rate, library=library, backend=backend,
                  trait_spread=trait_spread)  # fmt: skip
    profiles = profile if isinstance(profile, list | tuple) else [profile] * characters
    for i in range(characters):
        crowd.add(seed + i, profiles[i], emotion=emotion, position=(2.0 * i, 0.0, 0.0))
    ticks = round(seconds * tick_rate)
    root = np.zeros((ticks, characters, 3), np.float32)
    rot = np.zeros((ticks, characters, 25, 4), np.float32)
    for t in range(ticks):
        p = crowd.step(t + 1)
        root[t] = p.root_pos
        rot[t] = p.rotations
    return [(root[:, i], rot[:, i]) for i in range(characters)]

"""Calibrating the idle engine to real people: a response surface, inverted.

The engine's idle has six per-character *knobs* (``calibration.TRAITS``): ``sway``,
``pause`` (a factor on ``BASE``'s ``pause_min`` and ``pause_offset``), ``noise_amplitude``,
``noise_speed``, ``foot_motion`` and ``speed`` (of the clips). How the statistics of
``quality.STATISTICS`` answer them depends on the database, so it is measured, never
assumed:

1. ``design``: simulate ``n`` characters of one crowd, each with its own knobs drawn
   log-uniformly over ``DESIGN_RANGE`` (``individuality`` 0, ``BASE`` otherwise), for
   ``seconds``, and measure each character's take. No real recording is involved.
2. ``fit_response``: per statistic ``X`` of ``FIT_STATS``, the least-squares plane
   ``log(X + EPS[X]) = c + b . log(knobs)`` over the design, and its residual spread
   (what the knobs do not explain: which performer, which clips, chance).
3. ``solve``: given real takes (e.g. ReActIdle's genuine recordings), the knobs'
   log-means ``m`` that bring every fitted statistic nearest the real log-median (least
   squares over ``FIT_STATS``, within ``DESIGN_RANGE``), and each knob's log-spread from
   its ``PRIMARY`` statistic: the real spread (the median absolute deviation of the
   logs, as a standard deviation: robust to one person who walks about) not already
   explained by the residual, over the plane's slope, ``sqrt(max(s_real^2 -
   s_resid^2, 0)) / |b|``.

The result, a ``Calibration``, is a profile (``BASE`` with the knobs at ``exp(m)``,
``individuality`` 1) and a trait spread for ``Crowd(trait_spread=...)``. ``posecast
evaluate calibrate`` runs the three steps and the leave-one-out check (fit on all real
takes but one, measure against the one left out, for each); the committed default
profile and ``calibration.TRAIT_SPREAD`` are its fit on all genuine recordings.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.database.motiondb import MotionDB
from posecast.engine.idle import quality as Q
from posecast.engine.idle.calibration import (
    BASE_BLEND,
    BASE_PAUSE,
    BASE_SUPPLEMENTAL,
    TRAITS,
)
from posecast.engine.idle.profile import Profile

#: The statistics the knobs are fitted on (log scale).
FIT_STATS = ("sway_cm", "shifts_per_min", "head_cm", "wrist_cm", "neck_head_deg_s",
             "tempo_hz", "foot_cm_s")  # fmt: skip
#: Added before taking logs, so that a statistic of zero stays finite.
EPS = {"sway_cm": 0.05, "shifts_per_min": 0.5, "head_cm": 0.05, "wrist_cm": 0.05,
       "neck_head_deg_s": 0.1, "tempo_hz": 0.02, "foot_cm_s": 0.02}  # fmt: skip
#: The statistic that sets each knob's spread among characters.
PRIMARY = {"sway": "sway_cm", "pause": "shifts_per_min", "noise_amplitude": "neck_head_deg_s",
           "noise_speed": "neck_head_deg_s", "foot_motion": "foot_cm_s",
           "speed": "tempo_hz"}  # fmt: skip
#: Range of each knob in the design (and of the solution), as a factor on ``BASE`` (the
#: foot motion in metres).
DESIGN_RANGE = {"sway": (0.05, 1.2), "pause": (0.3, 4.0), "noise_amplitude": (0.5, 10.0),
                "noise_speed": (0.05, 1.0), "foot_motion": (0.0008, 0.012),
                "speed": (0.6, 1.2)}  # fmt: skip
#: Weight of the pull toward the design's centre in ``solve`` (log units squared).
RIDGE = 0.05
#: Share of the observed miss that one ``refine`` round corrects.
DAMPING = 0.6
#: Largest spread a fit may give each trait (log units): people differ by tens of times
#: in how much they sway, but a character playing its clips at three times the speed of
#: another, or whose noise runs at twice its tempo, no longer looks like a person (the
#: real spread of the statistic such a knob answers has other causes too).
MAX_SPREAD = {"sway": 0.8, "pause": 0.6, "noise_amplitude": 0.5, "noise_speed": 0.3,
              "foot_motion": 0.3, "speed": 0.15}  # fmt: skip
#: The profile the knobs apply to: each character one performer; a short minimum rest
#: and a long offset, so that rests vary as people's do (a uniform pause in [p_m, p_m +
#: p_o] with p_o = 10 p_m: its coefficient of variation is 0.48, not the 0.29 of 2 s +
#: 4 s, which made the weight shifts come on a beat); seldom a supplemental idle; and
#: cross-fades of 1.5 s between idle clips: a 0.5 s fade from the pose held in a rest
#: into the next clip's first frame moved the head in bursts at about 1 Hz (the median
#: frequency of its velocity was 0.5-0.65 Hz, real people's 0.15-0.3 Hz; 1.5 s: 0.15-0.2).
BASE = Profile(name="base", pause_min=BASE_PAUSE[0], pause_offset=BASE_PAUSE[1],
               supplemental_rate=BASE_SUPPLEMENTAL, one_performer=True, blend_time=BASE_BLEND,
               noise_amplitude=1.0, noise_speed=1.0, speed=1.0, sway=1.0, foot_motion=0.0,
               individuality=0.0)  # fmt: skip
#: The engine before calibration (its default profile until then): the baseline every
#: calibration is compared with, in the same run.
BASELINE = Profile(name="baseline", pause_min=2.0, pause_offset=4.0, noise_amplitude=1.0,
                   noise_speed=1.0, speed=1.0, supplemental_rate=0.15, blend_time=0.5,
                   sway=1.0, foot_motion=0.0, one_performer=False, individuality=0.0)  # fmt: skip


def knob_profile(knobs: dict[str, float], base: Profile = BASE, **changes: Any) -> Profile:
    """``base`` with the knobs ``{trait: value}`` applied (pause: a factor on both pause
    parameters; the others: the value of the profile field of that name)."""
    p = knobs["pause"]
    return base.updated(pause_min=base.pause_min * p, pause_offset=base.pause_offset * p,
                        sway=knobs["sway"], noise_amplitude=knobs["noise_amplitude"],
                        noise_speed=knobs["noise_speed"], foot_motion=knobs["foot_motion"],
                        speed=knobs["speed"], **changes)  # fmt: skip


@dataclass(frozen=True)
class Design:
    """A design run: ``knobs (n, K)`` (columns ``TRAITS``) and each character's take
    statistics."""

    knobs: NDArray[np.float64]
    stats: list[dict[str, float]]


def design(
    db: MotionDB, n: int = 40, seconds: float = 120.0, seed: int = 1000, tick_rate: float = 30.0,
    library: Any = None, base: Profile = BASE,
) -> Design:  # fmt: skip
    """Step 1 (module docstring): ``n`` characters with log-uniform knobs, measured."""
    rng = np.random.default_rng(seed)
    lo = np.log([DESIGN_RANGE[t][0] for t in TRAITS])
    hi = np.log([DESIGN_RANGE[t][1] for t in TRAITS])
    # a Latin hypercube: every knob covers its range evenly
    u = (np.argsort(rng.random((len(TRAITS), n)), axis=1).T + rng.random((n, len(TRAITS)))) / n
    knobs = np.exp(lo + u * (hi - lo))
    profiles = [knob_profile(dict(zip(TRAITS, k.tolist(), strict=True)), base) for k in knobs]
    takes = Q.simulate_takes(db, n, seconds, tick_rate=tick_rate, profile=profiles,
                             seed=seed, library=library)  # fmt: skip
    stats = [Q.take_statistics(r, q, tick_rate) for r, q in takes]
    return Design(knobs, stats)


def _log_stats(stats: list[dict[str, float]]) -> NDArray[np.float64]:
    return np.log(np.array([[s[k] + EPS[k] for k in FIT_STATS] for s in stats], np.float64))


@dataclass(frozen=True)
class Response:
    """The fitted planes: ``coef (S, 1 + K)`` (intercept, then the slopes on the log
    knobs, rows ``FIT_STATS``) and ``resid (S,)`` their residual standard deviations."""

    coef: NDArray[np.float64]
    resid: NDArray[np.float64]

    def predict(self, log_knobs: NDArray[Any]) -> NDArray[np.float64]:
        """``(..., S)`` predicted log statistics of ``log_knobs (..., K)``."""
        x = np.asarray(log_knobs, np.float64)
        return np.asarray(self.coef[:, 0] + x @ self.coef[:, 1:].T, np.float64)


def fit_response(d: Design) -> Response:
    """Step 2 (module docstring)."""
    x = np.concatenate([np.ones((d.knobs.shape[0], 1)), np.log(d.knobs)], axis=1)
    y = _log_stats(d.stats)
    coef, *_ = np.linalg.lstsq(x, y, rcond=None)
    resid = y - x @ coef
    dof = max(x.shape[0] - x.shape[1], 1)
    return Response(coef.T.copy(), np.sqrt((resid**2).sum(axis=0) / dof))


@dataclass(frozen=True)
class Calibration:
    """A fit: ``knobs`` (the characters' typical values), ``spread`` (their log-spread,
    for ``Crowd(trait_spread=...)``), ``profile`` (``BASE`` with the knobs, individuality
    1), and the real ``targets`` (log-mean, log-std per statistic) it was fitted to."""

    knobs: dict[str, float]
    spread: dict[str, float]
    profile: Profile
    targets: dict[str, tuple[float, float]]

    def to_dict(self) -> dict[str, Any]:
        return {"knobs": self.knobs, "spread": self.spread, "profile": self.profile.to_dict(),
                "targets": {k: list(v) for k, v in self.targets.items()}}  # fmt: skip


def solve(resp: Response, real: list[dict[str, float]], base: Profile = BASE,
          name: str = "calibrated", offset: NDArray[Any] | None = None) -> Calibration:  # fmt: skip
    """Step 3 (module docstring): the knobs for the real takes ``real`` (at least two);
    ``offset (S,)`` corrects the planes' intercepts (``refine``)."""
    if len(real) < 2:
        raise ValueError("a calibration needs at least two real takes")
    if offset is not None:
        resp = Response(resp.coef.copy(), resp.resid)
        resp.coef[:, 0] += offset
    y = _log_stats(real)
    # robust: the median, and the median absolute deviation as a standard deviation (a
    # person who walks about while waiting moves the mean and the spread of five)
    mu = np.median(y, axis=0)
    sd = 1.4826 * np.median(np.abs(y - mu), axis=0)
    a, c = resp.coef[:, 1:], resp.coef[:, 0]
    lo = np.log([DESIGN_RANGE[t][0] for t in TRAITS])
    hi = np.log([DESIGN_RANGE[t][1] for t in TRAITS])
    # ridge least squares toward the design's centre (the planes' slopes are partly
    # collinear: without it two knobs can run to opposite bounds for a small gain);
    # knobs that end past a bound are held there and the others solved again
    centre = (lo + hi) / 2
    free = np.ones(len(TRAITS), bool)
    m = centre.copy()
    for _ in range(len(TRAITS) + 1):
        rhs = mu - c - a[:, ~free] @ m[~free]
        af = a[:, free]
        lhs = af.T @ af + RIDGE * np.eye(int(free.sum()))
        m[free] = np.linalg.solve(lhs, af.T @ rhs + RIDGE * centre[free])
        out = free & ((m < lo) | (m > hi))
        m = np.clip(m, lo, hi)
        if not out.any():
            break
        free &= ~out
    spread = {}
    for k, t in enumerate(TRAITS):
        i = FIT_STATS.index(PRIMARY[t])
        slope = abs(float(a[i, k]))
        extra = max(float(sd[i]) ** 2 - float(resp.resid[i]) ** 2, 0.0)
        spread[t] = float(min(np.sqrt(extra) / slope, MAX_SPREAD[t])) if slope > 1e-3 else 0.0
    knobs = {t: float(np.exp(m[k])) for k, t in enumerate(TRAITS)}
    prof = knob_profile(knobs, base, name=name, individuality=1.0)
    targets = {s: (float(mu[i]), float(sd[i])) for i, s in enumerate(FIT_STATS)}
    return Calibration(knobs, spread, prof, targets)


def check(db: MotionDB, cal: Calibration, n: int = 12, seconds: float = 120.0, seed: int = 500,
          tick_rate: float = 30.0, library: Any = None) -> list[dict[str, float]]:  # fmt: skip
    """The take statistics of ``n`` characters of ``cal.profile`` (with its spread)."""
    takes = Q.simulate_takes(db, n, seconds, tick_rate=tick_rate, profile=cal.profile,
                             seed=seed, library=library,
                             trait_spread=cal.spread or None)  # fmt: skip
    return [Q.take_statistics(r, q, tick_rate) for r, q in takes]


def refine(db: MotionDB, resp: Response, real: list[dict[str, float]], rounds: int = 3,
           base: Profile = BASE, name: str = "calibrated", library: Any = None,
           n: int = 12, seconds: float = 120.0, seed: int = 500) -> Calibration:  # fmt: skip
    """``solve``, then ``rounds`` corrections: simulate the solution (``check``, seeds
    other than the design's), move each plane's intercept by how far its statistic's
    log-median missed the plane's prediction, solve again (the planes are a linear
    model of a non-linear engine; this corrects it where the solution lies)."""
    offset = np.zeros(len(FIT_STATS))
    cal = solve(resp, real, base, name)
    for r in range(rounds):
        got = np.median(_log_stats(check(db, cal, n, seconds, seed + 97 * r, library=library)),
                        axis=0)  # fmt: skip
        log_knobs = np.log([cal.knobs[t] for t in TRAITS])
        offset = offset + DAMPING * (got - (resp.predict(log_knobs) + offset))
        cal = solve(resp, real, base, name, offset)
    return cal

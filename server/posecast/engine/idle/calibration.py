"""How much real people differ while they wait: the spread of the per-character traits.

A character's *traits* scale six parameters of its profile: ``sway`` (the pelvis's
sideways travel in balance shifts), ``pause`` (``pause_min`` and ``pause_offset``
together: how often it shifts), ``noise_amplitude`` and ``noise_speed`` (its small posture
variations), ``foot_motion`` (its planted feet's wander) and ``speed`` (how fast it plays
its clips). Each character draws one
standard normal ``z`` per trait from its seed (``character_draws``), once; its parameter is
the profile's value times ``exp(profile.individuality * TRAIT_SPREAD[trait] * z)``.

``TRAIT_SPREAD`` is the log-standard deviation of each trait among real people, fitted to
the ReActIdle "genuine" recordings (people waiting, unaware of being recorded) by ``posecast
evaluate calibrate`` (``commands/evaluate.py``): see BENCHMARKS.md for the fit and its
leave-one-out check.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

#: The traits, in the order of the draws of ``character_draws``.
TRAITS = ("sway", "pause", "noise_amplitude", "noise_speed", "foot_motion", "speed")
#: Log-standard deviation of each trait among real people (see the module docstring):
#: ``posecast evaluate calibrate ../shared/mocap/reactidle/genuine --leave-one-out
#: --design 60 --characters 16`` on the built-in database (``benchmarks/reference/
#: idle-calibrate-genuine-loo.json``): the median of the five leave-one-out fits' spreads
#: (each capped by ``fit.MAX_SPREAD``; the feet's at 0.3 since: the real spread of foot
#: micro-motion without the person who walks about is about that, and 0.5 let the
#: busiest feet creep 4 cm in a shift).
TRAIT_SPREAD: dict[str, float] = {
    "sway": 0.8,
    "pause": 0.6,
    "noise_amplitude": 0.5,
    "noise_speed": 0.3,
    "foot_motion": 0.3,
    "speed": 0.0,
}
#: The shape every calibrated profile shares (``fit.BASE``): pauses of ``pause`` times
#: ``BASE_PAUSE`` (p_m, p_o) seconds, cross-fades between idle clips of ``BASE_BLEND``
#: seconds, supplemental idles after ``BASE_SUPPLEMENTAL`` of the rests, each character
#: one performer.
BASE_PAUSE = (0.5, 5.0)
BASE_BLEND = 1.5
BASE_SUPPLEMENTAL = 0.05
#: The default profile's knobs: the median of the five leave-one-out fits of the same
#: run (each on four genuine recordings, a database without the fifth person). One fit
#: on all five (in the file too: sway 0.070, pause 1.70, noise 3.22 x 0.215, foot 4.9 mm,
#: speed 0.94) missed the real medians by up to 45% in its own check: with five people,
#: the median of five fits is the steadier estimate.
GENUINE_KNOBS: dict[str, float] = {
    "sway": 0.128,
    "pause": 1.33,
    "noise_amplitude": 2.79,
    "noise_speed": 0.197,
    "foot_motion": 0.0044,
    "speed": 1.02,
}
#: The lively "acted" preset's knobs: the same fit on the twelve acted recordings
#: (``benchmarks/reference/idle-calibrate-acted.json``).
ACTED_KNOBS: dict[str, float] = {
    "sway": 0.474,
    "pause": 1.58,
    "noise_amplitude": 1.55,
    "noise_speed": 0.291,
    "foot_motion": 0.0071,
    "speed": 0.94,
}
#: Second seed word of the traits' generator (``np.random.default_rng([seed, TRAIT_STREAM])``),
#: so that drawing them leaves the character's own generator (its decisions) as it was.
TRAIT_STREAM = 0x7EA175
#: Draws are clipped to this many standard deviations.
MAX_Z = 2.5


def character_draws(seed: int) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """What the character seeded ``seed`` draws once, from its traits' generator: ``z
    (len(TRAITS),)`` standard normals clipped to ``MAX_Z``, its feet's wander phases
    ``(4,)`` and a uniform number in [0, 1) that picks its own performer."""
    g = np.random.default_rng([int(seed) & 0xFFFFFFFFFFFFFFFF, TRAIT_STREAM])
    z = np.clip(g.standard_normal(len(TRAITS)), -MAX_Z, MAX_Z)
    return z, g.uniform(0.0, 1.0e4, size=4), float(g.random())


def trait_factors(z: NDArray[Any], individuality: float,
                  spread: dict[str, float] | None = None) -> dict[str, float]:  # fmt: skip
    """``{trait: factor}``: ``exp(individuality * spread[trait] * z[k])`` per trait."""
    sp = TRAIT_SPREAD if spread is None else spread
    return {t: float(np.exp(individuality * sp[t] * float(z[k]))) for k, t in enumerate(TRAITS)}

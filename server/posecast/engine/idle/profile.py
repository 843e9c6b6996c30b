"""Character profiles: the individual parameters of a character's idle behaviour.

The defaults are the calibration to people waiting unaware of being recorded
(``calibration.GENUINE_KNOBS``: ReActIdle's genuine recordings, ``posecast evaluate
calibrate``); ``PRESETS["acted"]`` is the same fit to the acted recordings, livelier;
the other presets are variations of the default.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

import numpy as np

from posecast.engine.idle.calibration import (
    ACTED_KNOBS,
    BASE_BLEND,
    BASE_PAUSE,
    BASE_SUPPLEMENTAL,
    GENUINE_KNOBS,
)

#: The documented range of every numeric field, inclusive (``[lo, hi]``): a profile
#: outside them is refused with ValueError naming the field. Besides the paper's own
#: constraints (alpha >= 1, beta >= 0, rates in [0, 1]), the bounds keep every derived
#: quantity finite and of a sensible size: a rest of at most 20 minutes, clips played
#: between 1/20 and 10 times their recorded speed.
RANGES: dict[str, tuple[float, float]] = {
    "pause_min": (0.0, 600.0),
    "pause_offset": (0.0, 600.0),
    "alpha": (1.0, 100.0),
    "beta": (0.0, 100.0),
    "noise_amplitude": (0.0, 10.0),
    "noise_speed": (0.01, 10.0),
    "speed": (0.05, 10.0),
    "supplemental_rate": (0.0, 1.0),
    "blend_time": (0.0, 60.0),
    "emotion_tau": (0.0, 3600.0),
    "emotional_posture": (0.0, 1.0),
    "sway": (0.0, 3.0),
    "foot_motion": (0.0, 0.05),
    "individuality": (0.0, 3.0),
}
#: Longest ``name`` and performer name; most performers one profile may name.
MAX_NAME_LENGTH = 128
MAX_PERFORMERS = 64
_RANGE_TEXT = {"alpha": "equation 2; ", "beta": "equation 2; "}


def _show(v: Any) -> str:
    s = type(v).__name__ if isinstance(v, dict | list | tuple) else repr(v)
    return s if len(s) <= 40 else s[:37] + "..."


_G = GENUINE_KNOBS


@dataclass(frozen=True)
class Profile:
    """What makes one character's idle motion its own (section 3 of the paper).

    Attributes:
        name: a label.
        pause_min: p_m, the minimum rest between balance shifts, seconds.
        pause_offset: p_o, the maximum extra rest, seconds; a rest lasts a uniform random
            time in [p_m, p_m + p_o'] (equation 2 gives p_o').
        alpha, beta: the pause adaptation of equation 2, p_o' = (alpha - e_a) * beta * p_o,
            with alpha >= 1 and beta >= 0 (paper defaults 1 and 1).
        adapt_pause: apply equation 2; when False (e.g. while speaking) p_o is used as is.
        noise_amplitude: scale of the Perlin posture variations, 1 = the spread of each
            principal component within resting motion capture; 0 switches them off.
        noise_speed: scale of the noise frequencies (1 = default rhythm).
        speed: playback speed of clips (1 = as recorded).
        supplemental_rate: probability that a rest is followed by a supplemental idle
            motion (touching the face, looking around) instead of a balance shift.
        performers: if not empty, use only clips recorded by these performers.
        blend_time: cross-fade between clips, seconds.
        emotion_tau: time constant of emotion smoothing, seconds (0 = jump).
        emotional_posture: weight of the emotional resting-posture offsets (0..1).
        sway: scale of the pelvis's sideways travel in balance shifts (1 = as the clips
            were recorded; the legs follow by IK, the feet stay planted).
        foot_motion: standard deviation of the slow wander of each planted foot, metres
            (people's planted feet are never quite still: 0 locks them).
        one_performer: each character keeps to the clips of one performer (drawn from its
            seed among those who recorded balance shifts), as a person stays one person;
            ignored when ``performers`` is given.
        individuality: how much characters sharing this profile differ from each other:
            each character's sway, pauses, noise amplitude and tempo, foot motion and speed are
            this profile's values times ``exp(individuality * spread * z)``, ``z`` a
            standard normal drawn once per character from its seed, ``spread`` the
            spread of real people (``calibration.TRAIT_SPREAD``); 0 makes them alike.
    """

    name: str = "default"
    pause_min: float = round(BASE_PAUSE[0] * _G["pause"], 3)
    pause_offset: float = round(BASE_PAUSE[1] * _G["pause"], 3)
    alpha: float = 1.0
    beta: float = 1.0
    adapt_pause: bool = True
    noise_amplitude: float = _G["noise_amplitude"]
    noise_speed: float = _G["noise_speed"]
    speed: float = _G["speed"]
    supplemental_rate: float = BASE_SUPPLEMENTAL
    performers: tuple[str, ...] = ()
    blend_time: float = BASE_BLEND
    emotion_tau: float = 1.0
    emotional_posture: float = 1.0
    sway: float = _G["sway"]
    foot_motion: float = _G["foot_motion"]
    one_performer: bool = True
    individuality: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or len(self.name) > MAX_NAME_LENGTH:
            raise ValueError(f"name must be a string of at most {MAX_NAME_LENGTH} characters")
        if not isinstance(self.adapt_pause, bool | np.bool_):
            raise ValueError(f"adapt_pause must be true or false, got {_show(self.adapt_pause)}")
        for name, (lo, hi) in RANGES.items():
            v = getattr(self, name)
            if isinstance(v, bool | np.bool_) or not isinstance(v, int | float | np.number):
                raise ValueError(f"{name} must be a number, got {_show(v)}")
            try:
                ok = math.isfinite(v)
            except OverflowError:  # an integer beyond float range
                ok = False
            if not ok:
                raise ValueError(f"{name} must be a finite number, got {_show(v)}")
            if not lo <= v <= hi:
                bound = f">= {lo:g}" if v < lo else f"<= {hi:g}"
                raise ValueError(f"{name} must be {bound} ({_RANGE_TEXT.get(name, '')}range "
                                 f"[{lo:g}, {hi:g}]), got {v:g}")  # fmt: skip
            object.__setattr__(self, name, float(v))
        perf = self.performers
        if isinstance(perf, str) or not isinstance(perf, tuple | list):
            raise ValueError(f"performers must be a list of names, got {_show(perf)}")
        if len(perf) > MAX_PERFORMERS:
            raise ValueError(f"performers must list at most {MAX_PERFORMERS} names")
        for i, who in enumerate(perf):
            if not isinstance(who, str) or not 0 < len(who) <= MAX_NAME_LENGTH:
                raise ValueError(
                    f"performers[{i}] must be a name of 1..{MAX_NAME_LENGTH} characters, "
                    f"got {_show(who)}"
                )
        object.__setattr__(self, "performers", tuple(perf))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["performers"] = list(self.performers)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Profile:
        """Build from a mapping; unknown keys raise ValueError naming them."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown profile field(s): {', '.join(unknown)}")
        return cls(**d)

    def updated(self, **changes: Any) -> Profile:
        return replace(self, **changes)


def _varied(
    name: str,
    pause: float = 1.0,
    noise: float = 1.0,
    sway: float = 1.0,
    base: Profile | None = None,
    **changes: Any,
) -> Profile:
    """``base`` (the default) with its pauses, noise amplitude and sway scaled."""
    b = base or Profile()
    return b.updated(name=name, pause_min=round(b.pause_min * pause, 3),
                     pause_offset=round(b.pause_offset * pause, 3),
                     noise_amplitude=round(b.noise_amplitude * noise, 3),
                     sway=round(b.sway * sway, 3), **changes)  # fmt: skip


_A = ACTED_KNOBS
#: Named presets, so that a demo crowd and API users can pick distinct individuals. Every
#: preset has ``individuality`` 1: characters sharing one still differ as people do.
PRESETS: dict[str, Profile] = {
    "default": Profile(),
    "acted": Profile(name="acted", pause_min=round(BASE_PAUSE[0] * _A["pause"], 3),
                     pause_offset=round(BASE_PAUSE[1] * _A["pause"], 3),
                     noise_amplitude=_A["noise_amplitude"], noise_speed=_A["noise_speed"],
                     speed=_A["speed"], sway=_A["sway"], foot_motion=_A["foot_motion"]),
    "calm": _varied("calm", pause=1.5, noise=0.8, sway=0.8, supplemental_rate=0.02),
    "restless": _varied("restless", pause=0.5, noise=1.3, sway=2.0, speed=0.8,
                        supplemental_rate=0.15),
    "fidgety": _varied("fidgety", pause=0.6, noise=1.5, noise_speed=0.35,
                       supplemental_rate=0.3),
    "stoic": _varied("stoic", pause=2.0, noise=0.6, sway=0.6, supplemental_rate=0.0),
}  # fmt: skip

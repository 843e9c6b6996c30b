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

from posecast.engine.idle.calibration import (
    ACTED_KNOBS,
    BASE_BLEND,
    BASE_PAUSE,
    BASE_SUPPLEMENTAL,
    GENUINE_KNOBS,
)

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
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float | int) and not isinstance(v, bool) and not math.isfinite(v):
                raise ValueError(f"{f.name} must be a finite number, got {v!r}")
        if self.pause_min < 0 or self.pause_offset < 0:
            raise ValueError("pause_min and pause_offset must be >= 0 seconds")
        if self.alpha < 1:
            raise ValueError(f"alpha must be >= 1 (equation 2), got {self.alpha}")
        if self.beta < 0:
            raise ValueError(f"beta must be >= 0 (equation 2), got {self.beta}")
        if not 0 <= self.supplemental_rate <= 1:
            raise ValueError("supplemental_rate must lie in [0, 1]")
        if self.speed <= 0 or self.noise_speed <= 0:
            raise ValueError("speed and noise_speed must be > 0")
        if self.noise_amplitude < 0:
            raise ValueError("noise_amplitude must be >= 0")
        if self.blend_time < 0 or self.emotion_tau < 0:
            raise ValueError("blend_time and emotion_tau must be >= 0 seconds")
        if not 0 <= self.emotional_posture <= 1:
            raise ValueError("emotional_posture must lie in [0, 1]")
        if not 0 <= self.sway <= 3:
            raise ValueError(f"sway must lie in [0, 3], got {self.sway}")
        if not 0 <= self.foot_motion <= 0.05:
            raise ValueError(f"foot_motion must lie in [0, 0.05] metres, got {self.foot_motion}")
        if not 0 <= self.individuality <= 3:
            raise ValueError(f"individuality must lie in [0, 3], got {self.individuality}")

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
        d = dict(d)
        if "performers" in d:
            d["performers"] = tuple(d["performers"])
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

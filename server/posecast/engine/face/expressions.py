"""Emotional expressions on the activation-evaluation disc, and the BML face lexicon.

Prototypes
----------
Each prototype is a set of action units with FACS intensities (A..E = 0.2 .. 1.0) placed at
an angle of the disc (``core.emotion``: degrees counter-clockwise from +evaluation).

Ekman's six, at the angles of ``core.emotion.EMOTION_ANGLES``, with the AU combinations of
EMFACS (Friesen & Ekman 1983, *EMFACS-7: Emotional Facial Action Coding System*), as
tabulated in the FACS Investigator's Guide (Ekman, Friesen & Hager 2002) and the
prototype tables that cite them (e.g. Cohn, Ambadar & Ekman 2007, "Observer-based
measurement of facial expression with the Facial Action Coding System"). Where the source
gives no intensity the AU is at D (0.8)::

    emotion     angle   AUs (EMFACS)                      intensities used
    happiness    32.2   6 + 12                            6D 12D
    surprise     59.2   1 + 2 + 5B + 26                   1D 2D 5B 26D
    anger       130.8   4 + 5 + 7 + 23                    4D 5C 7C 23D
    fear        136.8   1 + 2 + 4 + 5 + 7 + 20 + 26       1D 2C 4C 5D 7B 20D 26C
    disgust     149.7   9 + 15 + 16                       9D 15C 16C
    sadness     203.2   1 + 4 + 15                        1D 4C 15D

(In anger and fear, 5 and 7 together are the glaring / tense lids of the prototypes; their
lower intensities are ours, so the two do not cancel into nothing.)

The disc's other reference directions (Russell 1980) have no EMFACS prototype; ours, each
made of AUs the neighbouring prototypes or the named state are described with::

    direction    angle  AUs                 why
    pleasure       0.0  6B 12C              a mild Duchenne smile (the 6 + 12 of happiness, weaker)
    arousal       90.0  1B 2B 5C            attention: raised brows, widened eyes (between
                                            surprise and fear's upper face)
    sleepiness   270.0  43C 1A              drooping lids: eyelid closure is the established
                                            sign of drowsiness (PERCLOS; Dinges & Grace 1998)
    relaxation   315.0  12A 43A             a slight smile, lowered lids

Blending: a character at ``(e, a) = r (cos t, sin t)`` shows ``r`` times the linear
interpolation in angle between the two prototypes whose angles bracket ``t``
(``prototype_weights``), so each emotion word of ``core.emotion`` at intensity 1 shows its
prototype exactly, and the centre of the disc is the neutral face. Each character then
scales the result by its *expressiveness* and its left and right sides by ``1 +/- asymmetry``
(``model``; spontaneous expressions are more intense on the left side of the face: Sackeim,
Gur & Saucy 1978, "Emotions are expressed more intensely on the left side of the face").

Lexicon
-------
``FACE_LEXEMES``: the BML 1.0 ``faceLexeme`` lexicon with the AUs the BML 1.0 standard gives
for each (OBLIQUE_BROWS = AU1, RAISE_BROWS = AU1 + AU2, LOWER_BROWS = AU4, RAISE_MOUTH_CORNERS
= AU12, LOWER_MOUTH_CORNERS = AU15, OPEN_MOUTH = AU26/27, OPEN_LIPS = AU25, WIDEN_EYES = AU5,
CLOSE_EYES = AU43, and their LEFT / RIGHT variants on one side), plus posecast's extensions:
SMILE (6 + 12), FROWN (4 + 7: the knitted brows), BLINK (45), WINK_LEFT / WINK_RIGHT (46 on
one side), and each prototype of Ekman's six by an adjective (HAPPY, SURPRISED, ANGRY,
AFRAID, DISGUSTED, SAD). A lexeme's AUs are at E (1.0); BML's ``amount`` scales them.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core.emotion import EMOTION_ANGLES
from posecast.engine.face.units import NUM_AU, NUM_SHAPES, au_vector, to_arkit

__all__ = [
    "FACE_LEXEMES",
    "PROTOTYPES",
    "PROTOTYPE_ANGLES",
    "PROTOTYPE_ARKIT",
    "PROTOTYPE_AU",
    "lexeme_au",
    "prototype_weights",
]

_A, _B, _C, _D, _E = 0.2, 0.4, 0.6, 0.8, 1.0

#: name -> (angle in degrees, {AU: intensity}); see the module docstring.
PROTOTYPES: Mapping[str, tuple[float, Mapping[int, float]]] = MappingProxyType({
    "pleasure": (0.0, {6: _B, 12: _C}),
    "happiness": (EMOTION_ANGLES["happiness"], {6: _D, 12: _D}),
    "surprise": (EMOTION_ANGLES["surprise"], {1: _D, 2: _D, 5: _B, 26: _D}),
    "arousal": (90.0, {1: _B, 2: _B, 5: _C}),
    "anger": (EMOTION_ANGLES["anger"], {4: _D, 5: _C, 7: _C, 23: _D}),
    "fear": (EMOTION_ANGLES["fear"], {1: _D, 2: _C, 4: _C, 5: _D, 7: _B, 20: _D, 26: _C}),
    "disgust": (EMOTION_ANGLES["disgust"], {9: _D, 15: _C, 16: _C}),
    "sadness": (EMOTION_ANGLES["sadness"], {1: _D, 4: _C, 15: _D}),
    "sleepiness": (270.0, {43: _C, 1: _A}),
    "relaxation": (315.0, {12: _A, 43: _A}),
})  # fmt: skip
_ORDER = sorted(PROTOTYPES, key=lambda k: PROTOTYPES[k][0])
#: ``(P,)`` float64 prototype angles in degrees, ascending; ``PROTOTYPE_AU`` ``(P, 2A)``
#: float32 their AU vectors; ``PROTOTYPE_ARKIT`` ``(P, 52)`` float32 mapped.
PROTOTYPE_NAMES: tuple[str, ...] = tuple(_ORDER)
PROTOTYPE_ANGLES: NDArray[np.float64] = np.array([PROTOTYPES[k][0] for k in _ORDER])
PROTOTYPE_AU: NDArray[np.float32] = np.stack([au_vector(PROTOTYPES[k][1]) for k in _ORDER])
PROTOTYPE_ARKIT: NDArray[np.float32] = to_arkit(PROTOTYPE_AU)
for _a in (PROTOTYPE_ANGLES, PROTOTYPE_AU, PROTOTYPE_ARKIT):
    _a.setflags(write=False)
assert PROTOTYPE_AU.shape[1] == 2 * NUM_AU and PROTOTYPE_ARKIT.shape[1] == NUM_SHAPES


def prototype_weights(emotion: NDArray[np.floating]) -> NDArray[np.float32]:
    """``(n, P)`` float32 weights of the prototypes (``PROTOTYPE_NAMES`` order) for
    ``emotion (n, 2)`` points ``(e, a)`` of the disc: radius times the angular
    interpolation between the two bracketing prototypes (at most two non-zero per row)."""
    e = np.asarray(emotion, np.float64).reshape(-1, 2)
    r = np.minimum(np.hypot(e[:, 0], e[:, 1]), 1.0)
    t = np.degrees(np.arctan2(e[:, 1], e[:, 0])) % 360.0
    ang = PROTOTYPE_ANGLES
    p = ang.size
    hi = np.searchsorted(ang, t, side="right") % p  # the prototype after t (wrapping)
    lo = (hi - 1) % p
    span = (ang[hi] - ang[lo]) % 360.0
    f = np.where(span > 0, ((t - ang[lo]) % 360.0) / np.where(span > 0, span, 1.0), 0.0)
    out = np.zeros((e.shape[0], p), np.float32)
    rows = np.arange(e.shape[0])
    np.add.at(out, (rows, lo), (r * (1.0 - f)).astype(np.float32))
    np.add.at(out, (rows, hi), (r * f).astype(np.float32))
    return out


def _lexicon() -> dict[str, tuple[Mapping[int, float], str]]:
    lex: dict[str, tuple[Mapping[int, float], str]] = {
        "OBLIQUE_BROWS": ({1: _E}, "BOTH"),
        "RAISE_BROWS": ({1: _E, 2: _E}, "BOTH"),
        "RAISE_LEFT_BROW": ({1: _E, 2: _E}, "LEFT"),
        "RAISE_RIGHT_BROW": ({1: _E, 2: _E}, "RIGHT"),
        "LOWER_BROWS": ({4: _E}, "BOTH"),
        "LOWER_LEFT_BROW": ({4: _E}, "LEFT"),
        "LOWER_RIGHT_BROW": ({4: _E}, "RIGHT"),
        "LOWER_MOUTH_CORNERS": ({15: _E}, "BOTH"),
        "LOWER_LEFT_MOUTH_CORNER": ({15: _E}, "LEFT"),
        "LOWER_RIGHT_MOUTH_CORNER": ({15: _E}, "RIGHT"),
        "RAISE_MOUTH_CORNERS": ({12: _E}, "BOTH"),
        "RAISE_LEFT_MOUTH_CORNER": ({12: _E}, "LEFT"),
        "RAISE_RIGHT_MOUTH_CORNER": ({12: _E}, "RIGHT"),
        "OPEN_MOUTH": ({26: _E, 27: _B}, "BOTH"),
        "OPEN_LIPS": ({25: _E}, "BOTH"),
        "WIDEN_EYES": ({5: _E}, "BOTH"),
        "CLOSE_EYES": ({43: _E}, "BOTH"),
        # posecast extensions
        "SMILE": ({6: _D, 12: _E}, "BOTH"),
        "FROWN": ({4: _E, 7: _B}, "BOTH"),
        "BLINK": ({45: _E}, "BOTH"),
        "WINK_LEFT": ({46: _E}, "LEFT"),
        "WINK_RIGHT": ({46: _E}, "RIGHT"),
    }
    adjectives = (("HAPPY", "happiness"), ("SURPRISED", "surprise"), ("ANGRY", "anger"),
                  ("AFRAID", "fear"), ("DISGUSTED", "disgust"), ("SAD", "sadness"))  # fmt: skip
    for adj, name in adjectives:
        lex[adj] = (PROTOTYPES[name][1], "BOTH")
    return lex


#: lexeme -> ({AU: intensity}, side); see the module docstring.
FACE_LEXEMES: Mapping[str, tuple[Mapping[int, float], str]] = MappingProxyType(_lexicon())


def lexeme_au(lexeme: str, amount: float) -> NDArray[np.float32]:
    """``(2A,)`` float32 AU intensities of a face lexeme (case-insensitive, ``-`` and spaces
    read as ``_``) at ``amount`` in [0, 1].

    Raises:
        ValueError: an unknown lexeme (the message lists the known ones) or amount.
    """
    key = lexeme.strip().upper().replace("-", "_").replace(" ", "_")
    if key not in FACE_LEXEMES:
        raise ValueError(f"face lexeme {lexeme!r} is unknown; known: {', '.join(FACE_LEXEMES)}")
    if not 0.0 <= amount <= 1.0:
        raise ValueError(f"amount must lie in [0, 1], got {amount!r}")
    units, side = FACE_LEXEMES[key]
    return au_vector(units, side) * np.float32(amount)

"""FACS action units, the 52 ARKit blendshapes, and the linear map between them.

The internal representation of a face is a vector of action-unit intensities in [0, 1]
(FACS: Ekman, Friesen & Hager 2002, *Facial Action Coding System*; intensity letters
A..E read as 0.2, 0.4, 0.6, 0.8, 1.0), one value per AU and side: ``(2A,)`` float32, the
``A`` AUs of the character's left side, then those of its right side (``AU_INDEX``).
The output set is Apple ARKit's 52 ``ARFaceAnchor.BlendShapeLocation`` names in the order
of ``ARKIT_NAMES`` (the column order Live Link Face writes), weights in [0, 1]. "Left" is
always the character's own left.

The map is linear, ``weights = clip(au @ AU_TO_ARKIT, 0, 1)`` with ``AU_TO_ARKIT`` of shape
``(2A, 52)``, so anything specified in AUs (prototypes, lexemes, faceFacs, visemes) is
mapped once when it is created and the tick blends blendshape weights. Table (AU, FACS
name: ARKit shapes and gains; a sided shape takes the AU of its own side, a shape without
sides, e.g. ``jawOpen``, half of each side)::

    AU  name                      ARKit shapes
     1  inner brow raiser         browInnerUp 1.0
     2  outer brow raiser         browOuterUp{L,R} 1.0
     4  brow lowerer              browDown{L,R} 1.0
     5  upper lid raiser          eyeWide{L,R} 1.0
     6  cheek raiser              cheekSquint{L,R} 1.0, eyeSquint{L,R} 0.4
     7  lid tightener             eyeSquint{L,R} 1.0
     8  lips toward each other    mouthClose 1.0
     9  nose wrinkler             noseSneer{L,R} 1.0, mouthUpperUp{L,R} 0.3
    10  upper lip raiser          mouthUpperUp{L,R} 1.0
    12  lip corner puller         mouthSmile{L,R} 1.0
    14  dimpler                   mouthDimple{L,R} 1.0
    15  lip corner depressor      mouthFrown{L,R} 1.0
    16  lower lip depressor       mouthLowerDown{L,R} 1.0
    17  chin raiser               mouthShrugLower 1.0, mouthShrugUpper 0.4
    18  lip pucker                mouthPucker 1.0
    19  tongue show               tongueOut 1.0
    20  lip stretcher             mouthStretch{L,R} 1.0
    22  lip funneler              mouthFunnel 1.0
    23  lip tightener             mouthPress{L,R} 0.5, mouthRollUpper 0.25, mouthRollLower 0.25
    24  lip pressor               mouthPress{L,R} 1.0
    25  lips part                 mouthLowerDown{L,R} 0.3, mouthUpperUp{L,R} 0.2, jawOpen 0.05
    26  jaw drop                  jawOpen 0.6
    27  mouth stretch             jawOpen 1.0, mouthStretch{L,R} 0.3
    28  lip suck                  mouthRollLower 1.0, mouthRollUpper 1.0
    29  jaw thrust                jawForward 1.0
    30  jaw sideways              jaw{Left,Right} 1.0, mouth{Left,Right} 0.3 (the side moved to)
    34  puff                      cheekPuff 1.0
    43  eyes closed               eyeBlink{L,R} 1.0
    45  blink                     eyeBlink{L,R} 1.0
    46  wink                      eyeBlink{L,R} 1.0 (FACS codes it on one side)

The eight ``eyeLook*`` shapes are not AUs: they follow the eye rotations (``model``).
Gains are ours, chosen so that each AU at intensity E (1.0) drives its principal shape to
1 and combinations stay below saturation in the prototypes; the assignment of AUs to shapes
follows Apple's description of each blendshape.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "ARKIT_INDEX",
    "ARKIT_NAMES",
    "AUS",
    "AU_INDEX",
    "AU_NAMES",
    "AU_TO_ARKIT",
    "EYE_LOOK",
    "NUM_AU",
    "NUM_SHAPES",
    "au_vector",
    "to_arkit",
]

#: The 52 ARKit blendshapes, in Live Link Face's column order.
ARKIT_NAMES: tuple[str, ...] = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft",
    "eyeSquintLeft", "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight",
    "eyeLookOutRight", "eyeLookUpRight", "eyeSquintRight", "eyeWideRight", "jawForward",
    "jawLeft", "jawRight", "jawOpen", "mouthClose", "mouthFunnel", "mouthPucker", "mouthLeft",
    "mouthRight", "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight",
    "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthPressLeft",
    "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
    "mouthUpperUpRight", "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft",
    "browOuterUpRight", "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft",
    "noseSneerRight", "tongueOut",
)  # fmt: skip
NUM_SHAPES = len(ARKIT_NAMES)
assert NUM_SHAPES == 52
ARKIT_INDEX: Mapping[str, int] = MappingProxyType({n: i for i, n in enumerate(ARKIT_NAMES)})
#: Indices of the eye-direction shapes: (down, in, out, up) of the left, then the right eye.
EYE_LOOK: tuple[int, ...] = tuple(
    ARKIT_INDEX[f"eyeLook{d}{s}"] for s in ("Left", "Right") for d in ("Down", "In", "Out", "Up")
)

#: AU number -> (FACS 2002 name, [(ARKit shape without side, gain)]); see the table above.
AUS: Mapping[int, tuple[str, tuple[tuple[str, float], ...]]] = MappingProxyType({
    1: ("inner brow raiser", (("browInnerUp", 1.0),)),
    2: ("outer brow raiser", (("browOuterUp", 1.0),)),
    4: ("brow lowerer", (("browDown", 1.0),)),
    5: ("upper lid raiser", (("eyeWide", 1.0),)),
    6: ("cheek raiser", (("cheekSquint", 1.0), ("eyeSquint", 0.4))),
    7: ("lid tightener", (("eyeSquint", 1.0),)),
    8: ("lips toward each other", (("mouthClose", 1.0),)),
    9: ("nose wrinkler", (("noseSneer", 1.0), ("mouthUpperUp", 0.3))),
    10: ("upper lip raiser", (("mouthUpperUp", 1.0),)),
    12: ("lip corner puller", (("mouthSmile", 1.0),)),
    14: ("dimpler", (("mouthDimple", 1.0),)),
    15: ("lip corner depressor", (("mouthFrown", 1.0),)),
    16: ("lower lip depressor", (("mouthLowerDown", 1.0),)),
    17: ("chin raiser", (("mouthShrugLower", 1.0), ("mouthShrugUpper", 0.4))),
    18: ("lip pucker", (("mouthPucker", 1.0),)),
    19: ("tongue show", (("tongueOut", 1.0),)),
    20: ("lip stretcher", (("mouthStretch", 1.0),)),
    22: ("lip funneler", (("mouthFunnel", 1.0),)),
    23: ("lip tightener", (("mouthPress", 0.5), ("mouthRollUpper", 0.25),
                           ("mouthRollLower", 0.25))),
    24: ("lip pressor", (("mouthPress", 1.0),)),
    25: ("lips part", (("mouthLowerDown", 0.3), ("mouthUpperUp", 0.2), ("jawOpen", 0.05))),
    26: ("jaw drop", (("jawOpen", 0.6),)),
    27: ("mouth stretch", (("jawOpen", 1.0), ("mouthStretch", 0.3))),
    28: ("lip suck", (("mouthRollLower", 1.0), ("mouthRollUpper", 1.0))),
    29: ("jaw thrust", (("jawForward", 1.0),)),
    30: ("jaw sideways", (("jaw", 1.0), ("mouth", 0.3))),
    34: ("puff", (("cheekPuff", 1.0),)),
    43: ("eyes closed", (("eyeBlink", 1.0),)),
    45: ("blink", (("eyeBlink", 1.0),)),
    46: ("wink", (("eyeBlink", 1.0),)),
})  # fmt: skip
AU_NAMES: tuple[int, ...] = tuple(AUS)
NUM_AU = len(AU_NAMES)
#: AU number -> its column on the left side (the right side's is ``NUM_AU`` more).
AU_INDEX: Mapping[int, int] = MappingProxyType({au: i for i, au in enumerate(AU_NAMES)})


def _matrix() -> NDArray[np.float32]:
    m = np.zeros((2 * NUM_AU, NUM_SHAPES), np.float32)
    for au, (_, shapes) in AUS.items():
        i = AU_INDEX[au]
        for base, gain in shapes:
            for side, s in enumerate(("Left", "Right")):
                row = i + side * NUM_AU
                if base + s in ARKIT_INDEX:
                    m[row, ARKIT_INDEX[base + s]] += gain
                else:
                    m[row, ARKIT_INDEX[base]] += 0.5 * gain
    m.setflags(write=False)
    return m


#: ``(2A, 52)`` float32: AU intensities (left side, then right) -> ARKit weights.
AU_TO_ARKIT: NDArray[np.float32] = _matrix()


def au_vector(units: Mapping[int, float], side: str = "BOTH") -> NDArray[np.float32]:
    """``(2A,)`` float32 AU intensities from ``{AU: intensity}`` on ``side`` (``LEFT``,
    ``RIGHT`` or ``BOTH``).

    Raises:
        ValueError: an AU posecast does not animate, an intensity outside [0, 1], an
            unknown side.
    """
    s = side.upper()
    if s not in ("LEFT", "RIGHT", "BOTH"):
        raise ValueError(f"side must be LEFT, RIGHT or BOTH, got {side!r}")
    out = np.zeros(2 * NUM_AU, np.float32)
    for au, v in units.items():
        if au not in AU_INDEX:
            raise ValueError(f"AU {au} is not one posecast animates; known: "
                             f"{', '.join(str(a) for a in AU_NAMES)}")  # fmt: skip
        if not 0.0 <= float(v) <= 1.0:
            raise ValueError(f"AU {au} intensity must lie in [0, 1], got {v!r}")
        i = AU_INDEX[au]
        if s in ("LEFT", "BOTH"):
            out[i] = v
        if s in ("RIGHT", "BOTH"):
            out[i + NUM_AU] = v
    return out


def to_arkit(au: NDArray[np.floating]) -> NDArray[np.float32]:
    """``(..., 2A)`` AU intensities -> ``(..., 52)`` float32 ARKit weights (not clipped:
    the tick clips the sum of everything)."""
    return np.asarray(au, np.float32) @ AU_TO_ARKIT

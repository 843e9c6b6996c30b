"""The face channel's tables: the 52 ARKit blendshapes in wire order, and its quantization.

A face travels as ARKit blendshape weights in [0, 1] quantized to u8 (``v / 255``) for the
shapes the frame's mask names, and two eye rotations (yaw, pitch) per character as i8 in
steps of ``EYE_STEP`` radians (SPEC.md 4.5). The order of ``ARKIT_NAMES`` is the wire's:
bit i of the mask is shape i.
"""

from __future__ import annotations

import math

__all__ = ["ARKIT_NAMES", "EYE_STEP", "NUM_SHAPES"]

#: The 52 ARKit blendshapes, in wire order (Live Link Face's column order).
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
#: Eye angle step, radians (half a degree; i8 covers +-63.5 degrees).
EYE_STEP = math.pi / 360.0

"""The data the pose pipeline reads and writes (shared by the numpy reference and the
compiled backend), its constants, and the ``Backend`` record."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core.skeleton import NUM_JOINTS
from posecast.engine.core.slots import SlotArrays

#: Characters per chunk of the pose pipeline (temporaries of a chunk fit in L2).
CHUNK = 1024
#: Seconds for the foot-plant IK weight to go from 0 to 1 (and back on release).
IK_RAMP = 0.3
#: Planted feet are kept within this share of the leg's length from the hip, by lowering
#: the pelvis if need be.
MAX_REACH = 0.995
#: A planted foot whose animated position strays farther than this (metres) re-plants.
RELOCK_DISTANCE = 0.25
#: The first joint a track's ``sway`` scales (``vl5``: the upper body, 3 exp-map numbers
#: each): the legs are left to the foot IK, and scaling a hip flexed by a bend (the end
#: of a shift where the person leans forward) lifts the feet off the floor beyond it.
SWAY_FIRST_JOINT = 9
#: Width of the kernel that interpolates emotional resting postures on the disc.
STYLE_SIGMA = 0.35

BACKENDS = ("auto", "numpy", "numba")


@dataclass
class Tracks(SlotArrays):
    """One motion track per slot (see ``crowd``): a clip played from ``pos0`` at ``t0``.

    Attributes (``C`` = capacity):
        clip: ``(C,)`` int64 clip index.
        pos0: ``(C,)`` float64 frames from the clip's start at tick ``t0``.
        t0: ``(C,)`` int64.
        rate: ``(C,)`` float64 frames per tick.
        yaw: ``(C,)`` float64 clip -> character space rotation about +Y, radians.
        off: ``(C, 3)`` float64 clip -> character space translation, metres.
        sway: ``(C,)`` float64 the character's sway, 1 = as recorded: the scale of the
            root's horizontal position in clip space (about the clip's mean feet
            midpoint) and of the upper body's departure from ``State.pose_ref``
            (joints from ``SWAY_FIRST_JOINT``).
    """

    clip: NDArray[np.int64]
    pos0: NDArray[np.float64]
    t0: NDArray[np.int64]
    rate: NDArray[np.float64]
    yaw: NDArray[np.float64]
    off: NDArray[np.float64]
    sway: NDArray[np.float64]

    @classmethod
    def empty(cls, n: int) -> Tracks:
        return cls(
            np.zeros(n, np.int64), np.zeros(n), np.zeros(n, np.int64), np.zeros(n),
            np.zeros(n), np.zeros((n, 3)), np.ones(n),
        )  # fmt: skip


@dataclass
class FootState(SlotArrays):
    """Foot planting state per slot.

    Attributes:
        lock: ``(C, 2, 3)`` float64 planted ankle targets (left, right), character space.
        locked: ``(C, 2)`` bool.
        weight: ``(C, 2)`` float64 IK weight in [0, 1].
        last: ``(C, 2, 3)`` float64 ankle positions of the last output, character space.
        last_root_yaw: ``(C,)`` float64 character-space root heading of the last output.
    """

    lock: NDArray[np.float64]
    locked: NDArray[np.bool_]
    weight: NDArray[np.float64]
    last: NDArray[np.float64]
    last_root_yaw: NDArray[np.float64]

    @classmethod
    def empty(cls, n: int) -> FootState:
        return cls(np.zeros((n, 2, 3)), np.zeros((n, 2), bool), np.zeros((n, 2)),
                   np.zeros((n, 2, 3)), np.zeros(n))  # fmt: skip


@dataclass
class State:
    """What ``pose_chunk`` reads and updates of the crowd, by slot (capacity ``C``).

    ``blend_start``/``blend_ticks`` ``(C,)`` int64 (cross-fade start tick and length);
    ``heading`` ``(C,)`` float64 radians; ``position`` ``(C, 3)`` float64 metres;
    ``pose_ref`` ``(C, J, 3)`` float32 exp maps: the pose a track's ``sway`` scales the
    joints below the root about (the character's performer's mean resting pose).
    """

    cur: Tracks
    prev: Tracks
    blend_start: NDArray[np.int64]
    blend_ticks: NDArray[np.int64]
    heading: NDArray[np.float64]
    position: NDArray[np.float64]
    feet: FootState
    pose_ref: NDArray[np.float32]


@dataclass(frozen=True)
class Frames:
    """The database arrays the pipeline samples (plain read-only ndarrays, no memmaps).

    ``expmap (F, J, 3)`` float32; ``root_pos (F, 3)`` float32; ``contacts (F, 2)`` bool;
    ``clip_start``/``clip_stop`` ``(clips,)`` int64.
    """

    expmap: NDArray[np.float32]
    root_pos: NDArray[np.float32]
    contacts: NDArray[np.bool_]
    clip_start: NDArray[np.int64]
    clip_stop: NDArray[np.int64]


@dataclass
class Output:
    """The outputs of a tick (or chunk views of them), float32.

    ``root_pos (n, 3)``, ``rotations (n, J, 4)``, ``expmap (n, J, 3)``, ``feet (n, 2, 3)``:
    as in ``crowd.Poses``; ``q16 (n, J, 3)`` uint16 or None: ``rotations`` as q16 words
    (protocol SPEC 4.3), written by backends that pack (``Backend.packs_q16``).
    """

    root_pos: NDArray[np.float32]
    rotations: NDArray[np.float32]
    expmap: NDArray[np.float32]
    feet: NDArray[np.float32]
    q16: NDArray[np.uint16] | None = None

    @classmethod
    def empty(cls, n: int, q16: bool = False) -> Output:
        return cls(
            np.empty((n, 3), np.float32), np.empty((n, NUM_JOINTS, 4), np.float32),
            np.empty((n, NUM_JOINTS, 3), np.float32), np.empty((n, 2, 3), np.float32),
            np.empty((n, NUM_JOINTS, 3), np.uint16) if q16 else None,
        )  # fmt: skip

    def rows(self, a: int, b: int) -> Output:
        return Output(self.root_pos[a:b], self.rotations[a:b], self.expmap[a:b], self.feet[a:b],
                      None if self.q16 is None else self.q16[a:b])  # fmt: skip


@dataclass(frozen=True)
class OverlayRows:
    """A gesture overlay mapped onto the rows of a tick.

    ``row (n,)`` int64: index into ``expmap``/``weight`` of the overlay entry of each row
    of the tick, -1 where none; ``expmap (M, J, 3)`` and ``weight (M, J)`` float32.
    """

    row: NDArray[np.int64]
    expmap: NDArray[np.float32]
    weight: NDArray[np.float32]


@dataclass(frozen=True)
class Backend:
    """A pose pipeline implementation: ``name`` and its ``pose_chunk`` and
    ``noise_coefficients`` (same signatures as this module's); ``packs_q16``: its
    ``pose_chunk`` fills ``Output.q16`` when the output has it."""

    name: str
    pose_chunk: Callable[..., None]
    noise_coefficients: Callable[..., None]
    packs_q16: bool = False

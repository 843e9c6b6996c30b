"""The shared, read-only motion database: concatenated frame arrays plus clip tables.

Holden's layout: every clip's frames are concatenated into one set of arrays, and a clip
table says where each clip starts and stops. Characters refer to frames by index and never
copy motion data, so one database serves any number of characters.

Databases are made by ``engine.dbbuild.assemble`` (from annotated clips), which every
builder goes through: ``formats.mocapdb.build_database`` (BVH folders and a manifest,
``posecast db build``) and ``engine.synthetic.build_starter_database`` (the built-in,
procedural one). Conventions of the stored frames (see ``dbbuild``): one frame rate
(30 Hz), the canonical skeleton, floor at y = 0, and each clip in its *own* frame: facing
+Z on average, with the mean midpoint between its ankles at x = z = 0, so the root's
horizontal position says where the pelvis is over the feet (weight left or right).

The file format, ``save_database`` and ``load_database`` live in ``posecast.formats.database``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core.skeleton import CANONICAL, Skeleton


class ClipKind(IntEnum):
    """What a clip is for."""

    REST = 0  #: a resting posture held between shifts
    TRANSITION = 1  #: a balance shift from one resting category to another
    GESTURE = 2  #: a communicative gesture (lexeme)
    SUPPLEMENTAL = 3  #: a supplemental idle motion (touch face, look around, ...)
    OTHER = 4  #: kept for PCA or reference only (locomotion, ...)


class Posture(IntEnum):
    """Resting-posture categories of a standing character (section 3.2.1)."""

    NONE = -1
    LEFT = 0  #: weight on the left foot
    RIGHT = 1  #: weight on the right foot
    BOTH = 2  #: weight on both feet

    @property
    def label(self) -> str:
        return self.name.lower()


#: The full activation-evaluation disc as an interval ``[e_min, e_max, a_min, a_max]``.
FULL_DISC = (-1.0, 1.0, -1.0, 1.0)

#: Names of the seven BML sync points in order; ``clip_sync`` columns follow it.
SYNC_POINTS = ("start", "ready", "strokeStart", "stroke", "strokeEnd", "relax", "end")


@dataclass(frozen=True)
class PCAModel:
    """A principal-component basis of posture vectors.

    Attributes:
        mean: ``(D,)`` float32, the mean posture vector.
        components: ``(K, D)`` float32, orthonormal rows, ordered by decreasing variance.
        explained_variance: ``(K,)`` float32, variance of the data along each component.
        explained_variance_ratio: ``(K,)`` float32, share of the total variance.
    """

    mean: NDArray[np.float32]
    components: NDArray[np.float32]
    explained_variance: NDArray[np.float32]
    explained_variance_ratio: NDArray[np.float32]

    @property
    def dim(self) -> int:
        return int(self.components.shape[1])

    @property
    def num_components(self) -> int:
        return int(self.components.shape[0])

    def project(self, x: NDArray[Any]) -> NDArray[np.float32]:
        """Posture vectors ``(..., D)`` to PC coefficients ``(..., K)``."""
        return ((x - self.mean) @ self.components.T).astype(np.float32)

    def reconstruct(self, c: NDArray[Any]) -> NDArray[np.float32]:
        """PC coefficients ``(..., K)`` to posture vectors ``(..., D)``."""
        return (c @ self.components + self.mean).astype(np.float32)


@dataclass
class MotionDB:
    """Frames of all clips, retargeted onto the canonical skeleton, plus clip tables.

    Frame arrays (F frames in all, J = 25 joints):
        root_pos: ``(F, 3)`` float32, root (humanoid_root) position, metres, Y up, in
            the clip's own frame (floor y = 0, feet midpoint at x = z = 0 on average).
        rotations: ``(F, J, 4)`` float32, local joint rotations, quaternions w, x, y, z.
        expmap: ``(F, J, 3)`` float32, the same rotations as exponential maps, radians,
            continuous within each clip (no 2*pi jumps).
        contacts: ``(F, 2)`` bool, left/right foot planted (low foot speed and height).

    Clip table (C clips), each row describing frames ``clip_start[c]:clip_stop[c]``:
        clip_kind: ``(C,)`` int8, a ``ClipKind``.
        clip_from, clip_to: ``(C,)`` int8, ``Posture`` at the clip's start and end.
        clip_emotion_start, clip_emotion_end: ``(C, 4)`` float32 emotion intervals
            ``[e_min, e_max, a_min, a_max]`` on the activation-evaluation disc at the
            clip's start and end (section 3.3.1).
        clip_neutral: ``(C,)`` bool, member of the neutral fallback set.
        clip_sync: ``(C, 7)`` float32, frame offsets of the seven sync points from the
            clip's start (``SYNC_POINTS`` order), -1 where unknown.
        clip_names, clip_sources, clip_performers, clip_lexemes, clip_styles, clip_modes:
            per-clip strings (lexeme/style/mode are "" where they do not apply).
        clip_source_time: ``(C, 2)`` float32, ``[start, stop)`` of the clip in its source
            recording, seconds (-1 where unknown, e.g. synthetic clips), so anyone can
            find the segment in the original file.

    Models:
        pca_full: PCA of the 78-dim posture vectors.
        pca_upper: PCA of the 48-dim upper-body vectors (exp maps of the upper joints).
        rest_pc_std: ``(K_full,)`` float32, spread of each full-body PC in resting frames,
            the amplitude of the posture-variation noise.
    """

    fps: float
    root_pos: NDArray[np.float32]
    rotations: NDArray[np.float32]
    expmap: NDArray[np.float32]
    contacts: NDArray[np.bool_]
    clip_start: NDArray[np.int64]
    clip_stop: NDArray[np.int64]
    clip_kind: NDArray[np.int8]
    clip_from: NDArray[np.int8]
    clip_to: NDArray[np.int8]
    clip_emotion_start: NDArray[np.float32]
    clip_emotion_end: NDArray[np.float32]
    clip_neutral: NDArray[np.bool_]
    clip_sync: NDArray[np.float32]
    clip_names: list[str]
    clip_sources: list[str]
    clip_performers: list[str]
    clip_lexemes: list[str]
    clip_styles: list[str]
    clip_modes: list[str]
    pca_full: PCAModel
    pca_upper: PCAModel
    rest_pc_std: NDArray[np.float32]
    synthetic: bool = False
    meta: dict[str, Any] = field(default_factory=dict)
    skeleton: Skeleton = CANONICAL
    clip_source_time: NDArray[np.float32] = field(
        default_factory=lambda: np.zeros((0, 2), dtype=np.float32)
    )

    def __post_init__(self) -> None:
        # Built without source times (older callers, tests): all unknown.
        if self.clip_source_time.shape[0] == 0 and self.num_clips > 0:
            self.clip_source_time = np.full((self.num_clips, 2), -1.0, dtype=np.float32)

    # ------------------------------------------------------------------ properties
    @property
    def num_frames(self) -> int:
        return int(self.root_pos.shape[0])

    @property
    def num_clips(self) -> int:
        return int(self.clip_start.shape[0])

    def clip_length(self, c: int) -> int:
        return int(self.clip_stop[c] - self.clip_start[c])

    def clips_of_kind(self, kind: ClipKind) -> NDArray[np.int64]:
        return np.flatnonzero(self.clip_kind == int(kind))

    def freeze(self) -> MotionDB:
        """Mark every array read-only (in place) and return self."""
        for name, arr in self.arrays().items():
            del name
            arr.setflags(write=False)
        return self

    # ------------------------------------------------------------------ storage
    ARRAY_FIELDS = (
        "root_pos", "rotations", "expmap", "contacts", "clip_start", "clip_stop",
        "clip_kind", "clip_from", "clip_to", "clip_emotion_start", "clip_emotion_end",
        "clip_neutral", "clip_sync", "rest_pc_std", "clip_source_time",
    )  # fmt: skip
    #: Arrays every database has (``clip_source_time`` came later: optional on load).
    REQUIRED_ARRAYS = ARRAY_FIELDS[:-1]
    STRING_FIELDS = (
        "clip_names", "clip_sources", "clip_performers", "clip_lexemes", "clip_styles",
        "clip_modes",
    )  # fmt: skip

    def arrays(self) -> dict[str, NDArray[Any]]:
        out: dict[str, NDArray[Any]] = {n: getattr(self, n) for n in self.ARRAY_FIELDS}
        for prefix, model in (("pca_full", self.pca_full), ("pca_upper", self.pca_upper)):
            out[f"{prefix}.mean"] = model.mean
            out[f"{prefix}.components"] = model.components
            out[f"{prefix}.explained_variance"] = model.explained_variance
            out[f"{prefix}.explained_variance_ratio"] = model.explained_variance_ratio
        return out

"""Recorded takes of the pose stream, and their export to BVH and USD.

A :class:`Take` is what a recorder kept of the stream: for every tick from the first to
the last it saw, each recorded character's root position and local joint rotations on
the canonical skeleton (``skeleton.CANONICAL``), and whether the character had a pose
that tick. :class:`TakeBuilder` collects it frame by frame (from the server's fan-out or
from a client's WebSocket), frame numbers telling where ticks were missed.

Export: ``export_take(take, path)`` picks the format from the suffix: ``.bvh`` (one
character: BVH holds one skeleton; metres, root with 6 channels, ZXY Euler), ``.usda``,
``.usdc``, ``.usd`` (any number of characters, ``formats.usd.write_usd``; needs usd-core).
``.csv`` (one character's face: a row per tick, ``frame,time`` then the 52 ARKit blendshape
weights by name and the eyes' yaw and pitch in radians, ``leftEyeYaw, leftEyePitch,
rightEyeYaw, rightEyePitch``; the file to put beside the BVH). USD takes the face too, as
the ``blendShapes`` / ``blendShapeWeights`` of each ``SkelAnimation``, when it was recorded.

Ticks a character missed inside its range (dropped frames) hold its previous pose; its
range runs from the first to the last tick it had a pose in, and in USD its samples start
at that tick's time code (frame 0 = the take's first tick).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import numpy as np
from numpy.typing import ArrayLike, NDArray

from posecast.engine.core.skeleton import CANONICAL, REST_ROOT_HEIGHT

from .bvh import write_bvh

__all__ = [
    "FORMATS",
    "Take",
    "TakeBuilder",
    "TakeError",
    "character_range",
    "export_bytes",
    "export_take",
    "format_of",
]

#: Export formats by file suffix.
FORMATS: dict[str, str] = {".bvh": "bvh", ".usda": "usda", ".usdc": "usdc", ".usd": "usd",
                           ".csv": "csv"}  # fmt: skip
#: Media types of the formats (``GET /v1/recordings/{id}/export``).
MEDIA_TYPES: dict[str, str] = {
    "bvh": "application/x-bvh",
    "usda": "model/vnd.usda",
    "usdc": "model/vnd.usd",
    "usd": "model/vnd.usd",
    "csv": "text/csv",
}
_J = CANONICAL.num_joints


class TakeError(ValueError):
    """A take cannot be exported as asked (the message says why)."""


@dataclass(frozen=True)
class Take:
    """Recorded poses of some characters over consecutive ticks.

    Attributes:
        ids: the N character ids.
        names: their display names (N).
        fps: ticks per second of the recording (the server's tick rate over the rate
            divisor).
        first_frame: the server frame number of row 0.
        root_pos: ``(F, N, 3)`` float32, metres, root positions in the scene (Y up).
        rotations: ``(F, N, 25, 4)`` float32, local unit quaternions w, x, y, z.
        valid: ``(F, N)`` bool, whether the character had a pose that tick.
        face: ``(F, N, 52)`` float32 ARKit weights (``engine.face.units.ARKIT_NAMES``), or
            None when the face was not recorded.
        eyes: ``(F, N, 2, 2)`` float32 eye (yaw, pitch) radians, with ``face``.
    """

    ids: tuple[str, ...]
    names: tuple[str, ...]
    fps: float
    first_frame: int
    root_pos: NDArray[np.float32]
    rotations: NDArray[np.float32]
    valid: NDArray[np.bool_]
    face: NDArray[np.float32] | None = None
    eyes: NDArray[np.float32] | None = None

    def __post_init__(self) -> None:
        n = len(self.ids)
        f = self.root_pos.shape[0] if self.root_pos.ndim == 3 else -1
        if len(self.names) != n:
            raise ValueError(f"names must have {n} entries, got {len(self.names)}")
        if self.root_pos.shape != (f, n, 3):
            raise ValueError(f"root_pos must be (F, {n}, 3), got {self.root_pos.shape}")
        if self.rotations.shape != (f, n, _J, 4):
            raise ValueError(f"rotations must be ({f}, {n}, {_J}, 4), got {self.rotations.shape}")
        if self.valid.shape != (f, n):
            raise ValueError(f"valid must be ({f}, {n}), got {self.valid.shape}")
        if not self.fps > 0:
            raise ValueError(f"fps must be positive, got {self.fps}")

    @property
    def num_frames(self) -> int:
        return int(self.root_pos.shape[0])

    @property
    def seconds(self) -> float:
        return self.num_frames / self.fps

    def column(self, character: str) -> int:
        try:
            return self.ids.index(character)
        except ValueError:
            raise TakeError(
                f"character {character!r} is not in this take ({', '.join(self.ids[:10])})"
            ) from None


def character_range(take: Take, col: int) -> tuple[int, int]:
    """``(start, stop)`` rows of the first and one past the last tick with a pose of
    character column ``col``; raises TakeError if it has none."""
    rows = np.flatnonzero(take.valid[:, col])
    if rows.size == 0:
        raise TakeError(f"character {take.ids[col]!r} has no pose in this take")
    return int(rows[0]), int(rows[-1]) + 1


def _held(take: Take, col: int) -> tuple[int, NDArray[np.float64], NDArray[np.float64]]:
    """Start row, root ``(F, 3)`` and rotations ``(F, 25, 4)`` of one character over its
    range, each missed tick holding the pose before it."""
    s, e = character_range(take, col)
    valid = take.valid[s:e, col]
    # index of the last valid row at or before each row (row 0 is valid)
    last = np.maximum.accumulate(np.where(valid, np.arange(e - s), 0))
    root = take.root_pos[s:e, col][last].astype(np.float64)
    rot = take.rotations[s:e, col][last].astype(np.float64)
    return s, root, rot


def _held_face(take: Take, col: int) -> tuple[int, NDArray[np.float32], NDArray[np.float32]]:
    """Start row, face ``(F, 52)`` and eyes ``(F, 2, 2)`` of one character over its range
    (missed ticks hold); TakeError when the take has no face."""
    if take.face is None or take.eyes is None:
        raise TakeError("this take has no face (it was recorded without the face channel)")
    s, e = character_range(take, col)
    last = np.maximum.accumulate(np.where(take.valid[s:e, col], np.arange(e - s), 0))
    return s, take.face[s:e, col][last], take.eyes[s:e, col][last]


def _csv(take: Take, character: str | None, out: IO[str]) -> None:
    from posecast.engine.face.units import ARKIT_NAMES

    if character is None:
        if len(take.ids) != 1:
            raise TakeError(f"a face CSV holds one character: choose one of the take's "
                            f"{len(take.ids)}")  # fmt: skip
        character = take.ids[0]
    s, face, eyes = _held_face(take, take.column(character))
    out.write(",".join(["frame", "time", *ARKIT_NAMES, "leftEyeYaw", "leftEyePitch",
                        "rightEyeYaw", "rightEyePitch"]) + "\n")  # fmt: skip
    for f in range(face.shape[0]):
        vals = [f"{v:.4f}" for v in face[f].tolist()] + [f"{v:.5f}" for v in
                                                          eyes[f].reshape(-1).tolist()]  # fmt: skip
        out.write(f"{take.first_frame + s + f},{(s + f) / take.fps:.6f}," + ",".join(vals) + "\n")


def format_of(path: str | os.PathLike[str]) -> str:
    """The export format of a file name's suffix; TakeError for others."""
    suffix = Path(path).suffix.lower()
    if suffix not in FORMATS:
        raise TakeError(
            f"{Path(path).name}: the format comes from the suffix, one of "
            f"{', '.join(FORMATS)}; got {suffix or 'none'!r}"
        )
    return FORMATS[suffix]


def _bvh(take: Take, character: str | None, out: IO[str]) -> None:
    if character is None:
        if len(take.ids) != 1:
            raise TakeError(
                f"BVH holds one skeleton: choose one of the take's {len(take.ids)} characters"
            )
        character = take.ids[0]
    _, root, rot = _held(take, take.column(character))
    write_bvh(
        out,
        CANONICAL.names,
        CANONICAL.parents,
        CANONICAL.offsets,
        CANONICAL.end_offsets,
        take.fps,
        root,
        rot,
        order="ZXY",
    )


def _usd(take: Take, characters: Sequence[str] | None, path: Path) -> None:
    from . import usd  # pxr only when USD is asked for

    cols = range(len(take.ids)) if characters is None else [take.column(c) for c in characters]
    anims = []
    rest_t = CANONICAL.offsets.copy()
    rest_t[0] = (0.0, REST_ROOT_HEIGHT, 0.0)
    rest_q = np.tile([1.0, 0.0, 0.0, 0.0], (_J, 1))
    has_end = np.linalg.norm(CANONICAL.end_offsets, axis=-1) > 0
    for c in cols:
        s, root, rot = _held(take, c)
        tr = np.broadcast_to(CANONICAL.offsets, (root.shape[0], _J, 3)).copy()
        tr[:, 0] = root
        face = None if take.face is None else _held_face(take, c)[1]
        anims.append(
            usd.SkelAnimationData(
                names=CANONICAL.names,
                parents=CANONICAL.parents,
                rest_translations=rest_t,
                rest_rotations=rest_q,
                fps=take.fps,
                translations=tr,
                rotations=rot,
                end_offsets=CANONICAL.end_offsets.copy(),
                has_end=has_end,
                prim_name=take.ids[c],
                display_name=take.names[c],
                start=float(s),
                source=f"posecast character {take.ids[c]}",
                blend_weights=face,
            )
        )
    usd.write_usd(path, anims)


def export_take(
    take: Take, path: str | os.PathLike[str], characters: Sequence[str] | None = None
) -> None:
    """Write ``take`` to ``path`` in the format of its suffix (see the module docstring).

    ``characters``: the ids to write (default all; BVH needs exactly one, or a take of
    one character). Raises TakeError (format, characters) or ``formats.usd.UsdError``.
    """
    fmt = format_of(path)
    if fmt in ("bvh", "csv"):
        if characters is not None and len(characters) != 1:
            raise TakeError(f"{fmt.upper()} holds one character, got {len(characters)}")
        with open(path, "w", encoding="utf-8", newline="\n") as f:
            (_bvh if fmt == "bvh" else _csv)(take, characters[0] if characters else None, f)
    else:
        _usd(take, characters, Path(path))


def export_bytes(take: Take, fmt: str, characters: Sequence[str] | None = None) -> bytes:
    """The file ``export_take`` would write for format ``fmt`` (bvh, usda, usdc, usd)."""
    if fmt not in MEDIA_TYPES:
        raise TakeError(f"format must be one of {', '.join(MEDIA_TYPES)}, got {fmt!r}")
    with tempfile.TemporaryDirectory(prefix="posecast-export-") as d:
        path = Path(d) / f"take.{fmt}"
        export_take(take, path, characters)
        return path.read_bytes()


class TakeBuilder:
    """Collects frames of the stream into a :class:`Take`.

    Args:
        fps: frames per second of what is recorded (tick rate / rate divisor).
        characters: the ids to keep (None: every character seen, in order of appearance).
        rate_divisor: frame numbers advance by this much per recorded frame.
    """

    def __init__(
        self, fps: float, characters: Sequence[str] | None = None, rate_divisor: int = 1
    ) -> None:
        self.fps = float(fps)
        self.divisor = int(rate_divisor)
        self.fixed = characters is not None
        self.ids: list[str] = list(characters or [])
        self.names: dict[str, str] = {}
        self._col = {c: i for i, c in enumerate(self.ids)}
        self._frames: list[int] = []
        self._rows: list[tuple[NDArray[np.int64], NDArray[np.float32], NDArray[np.float32]]] = []
        self._faces: dict[int, tuple[NDArray[np.float32], NDArray[np.float32]]] = {}
        self.dropped = 0

    @property
    def first_frame(self) -> int | None:
        """Frame number of the first frame added (None before any)."""
        return self._frames[0] if self._frames else None

    @property
    def num_frames(self) -> int:
        """Rows the take will have (received frames plus the missed ones between them)."""
        if not self._frames:
            return 0
        return (self._frames[-1] - self._frames[0]) // self.divisor + 1

    def add(
        self,
        frame_number: int,
        ids: Sequence[str | None],
        root_pos: ArrayLike,
        rotations_wxyz: ArrayLike,
        valid: ArrayLike | None = None,
        face_weights: ArrayLike | None = None,
        eyes: ArrayLike | None = None,
    ) -> None:
        """Add one frame: ``ids`` (N) of its characters (None for unknown ones, skipped),
        ``root_pos (N, 3)`` metres, ``rotations_wxyz (N, 25, 4)``, ``valid (N,)``, and
        when the face is recorded ``face_weights (N, 52)`` and ``eyes (N, 2, 2)``.

        Frames must come in increasing frame-number order (others are ignored)."""
        if self._frames and frame_number <= self._frames[-1]:
            return
        root = np.asarray(root_pos, dtype=np.float32)
        rot = np.asarray(rotations_wxyz, dtype=np.float32)
        ok = np.ones(len(ids), bool) if valid is None else np.asarray(valid, dtype=bool)
        cols = []
        rows = []
        for i, c in enumerate(ids):
            if c is None or not ok[i]:
                continue
            col = self._col.get(c)
            if col is None:
                if self.fixed:
                    continue
                col = self._col[c] = len(self.ids)
                self.ids.append(c)
            cols.append(col)
            rows.append(i)
        if self._frames:
            self.dropped += (frame_number - self._frames[-1]) // self.divisor - 1
        self._frames.append(frame_number)
        r = np.array(rows, dtype=np.int64)
        self._rows.append((np.array(cols, dtype=np.int64), root[r], rot[r]))
        if face_weights is not None:
            fw = np.asarray(face_weights, np.float32)[r]
            ey = np.zeros((r.size, 2, 2), np.float32) if eyes is None else \
                np.asarray(eyes, np.float32)[r]  # fmt: skip
            self._faces[len(self._rows) - 1] = (fw, ey)

    def build(self) -> Take:
        """The take so far; TakeError if no frame was added."""
        if not self._frames:
            raise TakeError("no frames were recorded")
        f, n = self.num_frames, len(self.ids)
        root = np.zeros((f, n, 3), np.float32)
        rot = np.zeros((f, n, _J, 4), np.float32)
        rot[..., 0] = 1.0
        valid = np.zeros((f, n), bool)
        face = np.zeros((f, n, 52), np.float32) if self._faces else None
        eyes = np.zeros((f, n, 2, 2), np.float32) if self._faces else None
        first = self._frames[0]
        for k, (number, (cols, r, q)) in enumerate(zip(self._frames, self._rows, strict=True)):
            row = (number - first) // self.divisor
            root[row, cols] = r
            rot[row, cols] = q
            valid[row, cols] = True
            got = self._faces.get(k)
            if got is not None and face is not None and eyes is not None:
                face[row, cols], eyes[row, cols] = got
        return Take(
            ids=tuple(self.ids),
            names=tuple(self.names.get(c, c) for c in self.ids),
            fps=self.fps,
            first_frame=first,
            root_pos=root,
            rotations=rot,
            valid=valid,
            face=face,
            eyes=eyes,
        )

"""Binary pose frames: one WebSocket binary message per tick and subscription.

Layout (SPEC.md, "Pose frames", has the byte tables): a 40-byte little-endian header,
then sections that each start at a 4-byte aligned offset (zero padding between them):

1. character indices, ``N`` x uint16 (uint32 when flag bit 0 is set);
2. validity bitmask, ``ceil(N / 8)`` bytes, bit ``i % 8`` of byte ``i // 8`` for character i;
3. root positions, ``(N, 3)`` float32 metres;
4. rotations, by encoding: ``f32`` ``(N, J, 4)`` float32 x, y, z, w; ``q16`` ``(N, J, 3)``
   uint16 smallest-three words; ``pca`` ``k`` float32 scales, ``N`` int16 headings and
   ``(N, k)`` int16 coefficients;
5. world joint positions ``(N, J, 3)`` float32 metres, when flag bit 1 is set;
6. the face, when flag bit 2 is set: a shape mask (two uint32), ``(N, 2, 2)`` int8 eye yaw
   and pitch, ``(N, M)`` uint8 weights of the M shapes the mask names (``face``).

Flag bit 3: the frame has no body (sections 3-5 absent; a subscription of the face alone).

The engine's quaternions are w, x, y, z; the wire's are x, y, z, w. :func:`encode_frame`
takes w, x, y, z; :class:`PoseFrame` holds x, y, z, w (``rotations_wxyz()`` converts).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import quaternions as quat
from .errors import ErrorCode, ProtocolError
from .face import EYE_STEP, NUM_SHAPES
from .pca import PcaBasis

MAGIC = b"PC"
KIND_POSE_FRAME = 1
FRAME_VERSION = 1
HEADER_SIZE = 40
#: Byte offset of the u16 subscription number: a fan-out that shares one encoded frame
#: among subscriptions patches these two bytes per connection.
SUBSCRIPTION_OFFSET = 38
FLAG_INDEX_U32 = 0x01
FLAG_WORLD_POSITIONS = 0x02
FLAG_FACE = 0x04
FLAG_NO_BODY = 0x08
_HEADER = struct.Struct("<2sBBHBBQdIIHHHH")
assert _HEADER.size == HEADER_SIZE
_I16_MAX = 32767


class Encoding(StrEnum):
    """Rotation encodings; the value is the name used in ``subscribe`` messages."""

    F32 = "f32"
    Q16 = "q16"
    PCA = "pca"

    @property
    def code(self) -> int:
        """The byte written at header offset 6."""
        return _CODES[self]


_CODES = {Encoding.F32: 0, Encoding.Q16: 1, Encoding.PCA: 2}
_BY_CODE = {v: k for k, v in _CODES.items()}


@dataclass(frozen=True)
class FrameHeader:
    """The fixed header of a pose frame (SPEC.md, "Frame header")."""

    header_size: int
    encoding: Encoding
    flags: int
    frame_number: int
    timestamp: float
    table_version: int
    count: int
    joints: int
    k: int
    basis_id: int
    subscription: int


@dataclass(frozen=True, eq=False)
class PoseFrame:
    """A decoded pose frame of N characters with J joints.

    Attributes:
        frame_number: the server's tick number (uint64).
        timestamp: the tick's server time, Unix seconds (SPEC.md, "Clocks").
        table_version: version of the character table the indices refer to.
        subscription: the subscription (per connection) this frame belongs to.
        encoding: how the rotations travelled.
        char_indices: ``(N,)`` int64, indices into the character table.
        valid: ``(N,)`` bool, False where a character has no valid pose this tick (its
            payload is then meaningless).
        root_positions: ``(N, 3)`` float32, root joint positions in the world, metres.
        rotations: ``(N, J, 4)`` float32 local joint rotations, **x, y, z, w**.
        world_positions: ``(N, J, 3)`` float32 world joint positions in metres, or None
            when the subscription did not ask for them.
        basis_id: the PCA basis of a ``pca`` frame (0 otherwise).
        pca_coefficients: ``(N, k)`` float32 dequantized coefficients (``pca`` only).
        root_heading: ``(N,)`` float32 root heading about +Y, radians (``pca`` only).
        face_weights: ``(N, 52)`` float32 ARKit weights (``face.ARKIT_NAMES`` order),
            dequantized (multiples of 1/255; 0 for shapes the frame left out), or None.
        eyes: ``(N, 2, 2)`` float32 left and right eye (yaw, pitch) radians in the head
            (yaw + toward the character's left, pitch + up), or None.
        body: False for a frame of the face alone (``root_positions`` then zeros and
            ``rotations`` of shape ``(N, 0, 4)``).
    """

    frame_number: int
    timestamp: float
    table_version: int
    subscription: int
    encoding: Encoding
    char_indices: NDArray[np.int64]
    valid: NDArray[np.bool_]
    root_positions: NDArray[np.float32]
    rotations: NDArray[np.float32]
    world_positions: NDArray[np.float32] | None = None
    basis_id: int = 0
    pca_coefficients: NDArray[np.float32] | None = None
    root_heading: NDArray[np.float32] | None = None
    face_weights: NDArray[np.float32] | None = None
    eyes: NDArray[np.float32] | None = None
    body: bool = True

    @property
    def num_characters(self) -> int:
        return int(self.char_indices.shape[0])

    @property
    def num_joints(self) -> int:
        return int(self.rotations.shape[1])

    def rotations_wxyz(self) -> NDArray[np.float32]:
        """The rotations ``(N, J, 4)`` float32 in w, x, y, z order (the engine's)."""
        return np.ascontiguousarray(quat.wxyz_from_xyzw(self.rotations))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready content (the golden vectors' ``*.decoded.json``)."""
        d: dict[str, Any] = {
            "kind": "pose_frame",
            "frame_number": self.frame_number,
            "timestamp": self.timestamp,
            "table_version": self.table_version,
            "subscription": self.subscription,
            "encoding": self.encoding.value,
            "joints": self.num_joints,
            "char_indices": self.char_indices.tolist(),
            "valid": self.valid.tolist(),
        }
        if self.body:
            d["root_positions"] = self.root_positions.tolist()
            d["rotations_xyzw"] = self.rotations.tolist()
        else:
            d["body"] = False
        if self.face_weights is not None and self.eyes is not None:
            d["face_weights"] = self.face_weights.tolist()
            d["eyes"] = self.eyes.tolist()
        if self.world_positions is not None:
            d["world_positions"] = self.world_positions.tolist()
        if self.pca_coefficients is not None and self.root_heading is not None:
            d["basis_id"] = self.basis_id
            d["k"] = int(self.pca_coefficients.shape[1])
            d["pca_coefficients"] = self.pca_coefficients.tolist()
            d["root_heading"] = self.root_heading.tolist()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PoseFrame:
        """Inverse of :meth:`to_dict`."""
        n = len(d["char_indices"])
        j = int(d["joints"])
        wp = d.get("world_positions")
        pc = d.get("pca_coefficients")
        rh = d.get("root_heading")
        fw = d.get("face_weights")
        ey = d.get("eyes")
        body = bool(d.get("body", True))
        return cls(
            frame_number=int(d["frame_number"]),
            timestamp=float(d["timestamp"]),
            table_version=int(d["table_version"]),
            subscription=int(d["subscription"]),
            encoding=Encoding(d["encoding"]),
            char_indices=np.asarray(d["char_indices"], dtype=np.int64).reshape(n),
            valid=np.asarray(d["valid"], dtype=bool).reshape(n),
            root_positions=np.asarray(d["root_positions"], dtype=np.float32).reshape(n, 3)
            if body
            else np.zeros((n, 3), np.float32),
            rotations=np.asarray(d["rotations_xyzw"], dtype=np.float32).reshape(n, j, 4)
            if body
            else np.zeros((n, 0, 4), np.float32),
            world_positions=None if wp is None else np.asarray(wp, np.float32).reshape(n, j, 3),
            basis_id=int(d.get("basis_id", 0)),
            pca_coefficients=None if pc is None else np.asarray(pc, np.float32).reshape(n, d["k"]),
            root_heading=None if rh is None else np.asarray(rh, np.float32).reshape(n),
            face_weights=None if fw is None else np.asarray(fw, np.float32).reshape(n, NUM_SHAPES),
            eyes=None if ey is None else np.asarray(ey, np.float32).reshape(n, 2, 2),
            body=body,
        )


def _pad4(n: int) -> int:
    return (n + 3) & ~3


def frame_layout(
    count: int,
    joints: int,
    encoding: Encoding | str,
    k: int = 0,
    flags: int = 0,
    face_shapes: int = 0,
) -> dict[str, tuple[int, int]]:
    """Byte ranges ``{section: (offset, size)}`` of a frame; ``"total"`` is its length.

    Sections: ``indices``, ``valid``, then (unless flag bit 3) ``root``, ``rotations``
    (f32, q16) or ``scales``, ``heading``, ``coefficients`` (pca), ``world`` (flag bit 1),
    then (flag bit 2) ``face_mask``, ``eyes``, ``face`` (``face_shapes`` = M per character).
    """
    enc = Encoding(encoding)
    out: dict[str, tuple[int, int]] = {}
    off = HEADER_SIZE

    def add(name: str, size: int) -> None:
        nonlocal off
        out[name] = (off, size)
        off = _pad4(off + size)

    add("indices", count * (4 if flags & FLAG_INDEX_U32 else 2))
    add("valid", (count + 7) // 8)
    if not flags & FLAG_NO_BODY:
        add("root", count * 12)
        if enc is Encoding.F32:
            add("rotations", count * joints * 16)
        elif enc is Encoding.Q16:
            add("rotations", count * joints * 6)
        else:
            add("scales", 4 * k)
            add("heading", 2 * count)
            add("coefficients", 2 * count * k)
        if flags & FLAG_WORLD_POSITIONS:
            add("world", count * joints * 12)
    if flags & FLAG_FACE:
        add("face_mask", 8)
        add("eyes", 4 * count)
        add("face", count * face_shapes)
    out["total"] = (0, off)
    return out


def frame_nbytes(
    count: int,
    joints: int,
    encoding: Encoding | str,
    k: int = 0,
    world_positions: bool = False,
    index_u32: bool = False,
    face_shapes: int | None = None,
    body: bool = True,
) -> int:
    """Length in bytes of a frame of ``count`` characters with ``joints`` joints; with
    ``face_shapes`` (M, 0..52) the face channel of M shapes; ``body=False`` the face alone."""
    flags = (FLAG_WORLD_POSITIONS if world_positions else 0) | (FLAG_INDEX_U32 if index_u32 else 0)
    if face_shapes is not None:
        flags |= FLAG_FACE
    if not body:
        flags |= FLAG_NO_BODY
    return frame_layout(count, joints, encoding, k, flags, face_shapes or 0)["total"][1]


def _as(a: ArrayLike, shape: tuple[int, ...], name: str, dtype: Any = None) -> NDArray[Any]:
    arr = np.asarray(a, dtype=dtype)
    if arr.shape != shape:
        want = "(" + ", ".join(str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    return arr


def encode_frame(
    frame_number: int,
    timestamp: float,
    table_version: int,
    char_indices: ArrayLike,
    root_positions: ArrayLike | None,
    rotations_wxyz: ArrayLike | None,
    encoding: Encoding | str = Encoding.Q16,
    *,
    pca: PcaBasis | None = None,
    k: int | None = None,
    valid: ArrayLike | None = None,
    world_positions: ArrayLike | None = None,
    subscription: int = 0,
    rotations_q16: ArrayLike | None = None,
    face_weights: ArrayLike | None = None,
    eyes: ArrayLike | None = None,
    body: bool = True,
) -> bytes:
    """Encode one pose frame of N characters (SPEC.md, "Pose frames").

    Args:
        frame_number: tick number, 0 .. 2**64 - 1.
        timestamp: the tick's server time, Unix seconds (float64).
        table_version: character table version, 0 .. 2**32 - 1.
        char_indices: ``(N,)`` integer indices into the character table.
        root_positions: ``(N, 3)`` root positions in the world, metres (None without body).
        rotations_wxyz: ``(N, J, 4)`` local joint rotations, unit quaternions in the
            engine's **w, x, y, z** order (the root's is its world orientation); None
            without body.
        encoding: ``"q16"`` (default), ``"f32"`` or ``"pca"``.
        pca: the basis, required for ``"pca"``; its joint count must be J.
        k: number of PCA coefficients sent (1 .. K, default K); ``"pca"`` only.
        valid: ``(N,)`` bool, False where a character has no valid pose (default all
            valid); such characters are sent as zero positions and identity rotations.
        world_positions: ``(N, J, 3)`` world joint positions in metres, sent when given.
        subscription: the subscription number written in the header (0..65535).
        rotations_q16: ``(N, J, 3)`` uint16, ``rotations_wxyz`` already packed as q16
            words (what :func:`quaternions.pack_wxyz` gives, e.g. from a compiled packer);
            ``"q16"`` only. Written as they are (not checked against the rotations, which
            are still checked for finite values); ignored when some character is not
            valid (the rotations are packed then).
        face_weights: ``(N, 52)`` ARKit weights (``face.ARKIT_NAMES`` order), clipped to
            [0, 1] and sent as u8 (the face channel, SPEC.md 4.5); any memory layout (the
            transpose of ``(52, N)`` component planes is read as fast).
        eyes: ``(N, 2, 2)`` eye (yaw, pitch) radians, sent with the face (default zeros).
        body: False sends the face alone (``face_weights`` required; the rotations and
            positions are not read).

    Returns:
        The frame's bytes. Raises ``ValueError`` for wrong shapes, out-of-range header
        values or non-finite values in valid characters.
    """
    enc = Encoding(encoding)
    idx = np.asarray(char_indices)
    if idx.ndim != 1:
        raise ValueError(f"char_indices must have shape (N,), got {idx.shape}")
    n = idx.shape[0]
    ok = np.ones(n, dtype=bool) if valid is None else _as(valid, (n,), "valid", bool)
    bad = ~ok
    any_bad = bool(bad.any())
    sections: dict[str, NDArray[Any] | _Q16Rotations] = {}
    face_m = 0
    if face_weights is not None:
        face_m = _face_sections(sections, face_weights, eyes, ok, any_bad, n)
    elif not body:
        raise ValueError("a frame without the body needs face_weights")
    if not body:
        return _pack(frame_number, timestamp, table_version, subscription, enc, idx, ok, 0, 0,
                     0, sections, face_m)  # fmt: skip
    if rotations_wxyz is None or root_positions is None:
        raise ValueError("a frame with the body needs root_positions and rotations_wxyz")
    q = np.asarray(rotations_wxyz)
    if q.ndim != 3 or q.shape[0] != n or q.shape[2] != 4:
        raise ValueError(f"rotations_wxyz must have shape ({n}, J, 4), got {q.shape}")
    j = q.shape[1]
    root = _as(root_positions, (n, 3), "root_positions")
    wp = None if world_positions is None else _as(world_positions, (n, j, 3), "world_positions")
    for name, arr in (("root_positions", root), ("rotations_wxyz", q), ("world_positions", wp)):
        # the whole-array sum is finite when every value is (one pass, no temporary); only
        # when it is not (a non-finite value, or an overflow) look at valid rows alone
        if arr is None:
            continue
        with np.errstate(over="ignore", invalid="ignore"):
            total = np.sum(arr)
        if not np.isfinite(total) and not np.isfinite(arr[ok]).all():
            raise ValueError(f"{name} holds non-finite values for valid characters")
    if any_bad:
        root = np.where(ok[:, None], root, 0.0)
        q = np.where(ok[:, None, None], q, np.array([1.0, 0.0, 0.0, 0.0]))
        if wp is not None:
            wp = np.where(ok[:, None, None], wp, 0.0)
    sections["root"] = root
    kk = 0
    basis_id = 0
    if enc is Encoding.F32:
        sections["rotations"] = q  # reordered to x, y, z, w by _pack
    elif enc is Encoding.Q16 and rotations_q16 is not None and not any_bad:
        words = _as(rotations_q16, (n, j, 3), "rotations_q16")
        if words.dtype != np.uint16:
            raise ValueError(f"rotations_q16 must be uint16, got dtype {words.dtype}")
        sections["rotations"] = words
    elif enc is Encoding.Q16:
        sections["rotations"] = _Q16Rotations(q)  # packed straight into the frame buffer
    else:
        planes = quat.planes_from_wxyz(q)  # (4, N * J) float32 x, y, z, w
        if pca is None:
            raise ValueError("encoding 'pca' needs a PcaBasis (pca=...)")
        if pca.num_joints != j:
            raise ValueError(f"the PCA basis has {pca.num_joints} joints, the poses have {j}")
        kk = pca.num_components if k is None else int(k)
        if not 1 <= kk <= pca.num_components:
            raise ValueError(f"k must be in 1..{pca.num_components}, got {kk}")
        basis_id = pca.basis_id
        p3 = planes.reshape(4, n, j)
        root_q = p3[:, :, 0].T.astype(np.float64)  # (N, 4) x, y, z, w
        heading_q = _quantize_heading(quat.yaw(root_q))
        heading = heading_q.astype(np.float64) * (np.pi / 32768.0)
        p3[:, :, 0] = quat.mul(quat.from_yaw(-heading), root_q).T
        coeffs = pca.project_planes(quat.expmap_planes(planes).reshape(3, n, j), kk)
        if any_bad:
            coeffs[bad] = 0.0
            heading_q[bad] = 0
        sections.update(_pca_sections(coeffs, heading_q))
    if wp is not None:
        sections["world"] = wp
    return _pack(
        frame_number,
        timestamp,
        table_version,
        subscription,
        enc,
        idx,
        ok,
        j,
        kk,
        basis_id,
        sections,
        face_m,
    )


def _face_sections(sections: dict[str, Any], face_weights: ArrayLike, eyes: ArrayLike | None,
                   ok: NDArray[np.bool_], any_bad: bool, n: int) -> int:  # fmt: skip
    """Put the face sections (mask, eyes, weights) into ``sections``; returns M."""
    fw = _as(face_weights, (n, NUM_SHAPES), "face_weights")
    ey = np.zeros((n, 2, 2)) if eyes is None else _as(eyes, (n, 2, 2), "eyes")
    for name, arr in (("face_weights", fw), ("eyes", ey)):
        with np.errstate(over="ignore", invalid="ignore"):
            total = np.sum(arr)
        if not np.isfinite(total) and not np.isfinite(arr[ok]).all():
            raise ValueError(f"{name} holds non-finite values for valid characters")
    w = np.clip(fw, 0.0, 1.0) if not any_bad else np.where(ok[:, None], np.clip(fw, 0.0, 1.0), 0)
    qf = np.rint(w * 255.0).astype(np.uint8)
    present = qf.T.any(axis=1)  # (52,): shapes some character has
    e = ey if not any_bad else np.where(ok[:, None, None], ey, 0.0)
    with np.errstate(invalid="ignore"):
        eq = np.clip(np.rint(e / EYE_STEP), -127, 127).astype(np.int8)
    bits = sum(1 << i for i in np.flatnonzero(present).tolist())
    sections["face_mask"] = np.array([bits & 0xFFFFFFFF, bits >> 32], "<u4")
    sections["eyes"] = eq
    sections["face"] = np.ascontiguousarray(qf[:, present])
    return int(present.sum())


@dataclass(frozen=True)
class _Q16Rotations:
    """The q16 rotation section before packing: ``q (N, J, 4)`` w, x, y, z."""

    q: NDArray[Any]


def encode_pose_frame(frame: PoseFrame) -> bytes:
    """Encode a decoded :class:`PoseFrame` again; for every golden vector the bytes equal
    the original. A ``pca`` frame is written from its ``pca_coefficients`` and
    ``root_heading`` (its ``rotations`` are not read)."""
    if frame.encoding is not Encoding.PCA or not frame.body:
        return encode_frame(
            frame.frame_number,
            frame.timestamp,
            frame.table_version,
            frame.char_indices,
            frame.root_positions,
            frame.rotations_wxyz(),
            frame.encoding,
            valid=frame.valid,
            world_positions=frame.world_positions,
            subscription=frame.subscription,
            face_weights=frame.face_weights,
            eyes=frame.eyes,
            body=frame.body,
        )
    if frame.pca_coefficients is None or frame.root_heading is None:
        raise ValueError("a pca PoseFrame needs pca_coefficients and root_heading")
    ok = frame.valid
    sections: dict[str, NDArray[Any] | _Q16Rotations] = {
        "root": np.where(ok[:, None], frame.root_positions, 0.0).astype("<f4")
    }
    face_m = 0
    if frame.face_weights is not None:
        face_m = _face_sections(sections, frame.face_weights, frame.eyes, ok, bool((~ok).any()),
                                frame.num_characters)  # fmt: skip
    coeffs = np.where(ok[:, None], frame.pca_coefficients.astype(np.float64), 0.0)
    heading_q = np.where(ok, _quantize_heading(frame.root_heading.astype(np.float64)), 0)
    sections.update(_pca_sections(coeffs, heading_q.astype(np.int16)))
    if frame.world_positions is not None:
        sections["world"] = frame.world_positions.astype("<f4")
    return _pack(
        frame.frame_number,
        frame.timestamp,
        frame.table_version,
        frame.subscription,
        Encoding.PCA,
        frame.char_indices,
        ok,
        frame.num_joints,
        frame.pca_coefficients.shape[1],
        frame.basis_id,
        sections,
        face_m,
    )


def _quantize_heading(h: NDArray[np.float64]) -> NDArray[np.int16]:
    """Heading radians -> int16 with a step of pi / 32768 (pi wraps to -32768)."""
    v = np.rint(h * (32768.0 / np.pi)).astype(np.int64)
    return (((v + 32768) % 65536) - 32768).astype(np.int16)


def _pca_sections(
    coeffs: NDArray[np.floating[Any]], heading_q: NDArray[np.int16]
) -> dict[str, Any]:
    """Per-frame scales (max |c| per coefficient) and int16 coefficients ``c / s * 32767``."""
    scales = np.abs(coeffs).max(axis=0, initial=0.0).astype(np.float32)
    safe = np.where(scales > 0, scales, 1.0).astype(np.float64)
    cq = np.clip(np.rint(coeffs / safe * _I16_MAX), -_I16_MAX, _I16_MAX)
    return {
        "scales": scales.astype("<f4"),
        "heading": heading_q.astype("<i2"),
        "coefficients": cq.astype("<i2"),
    }


def _pack(
    frame_number: int,
    timestamp: float,
    table_version: int,
    subscription: int,
    enc: Encoding,
    idx: NDArray[Any],
    ok: NDArray[np.bool_],
    joints: int,
    k: int,
    basis_id: int,
    sections: dict[str, NDArray[Any] | _Q16Rotations],
    face_shapes: int = 0,
) -> bytes:
    """Write header and sections into one buffer; each array is cast as it is copied."""
    n = idx.shape[0]
    if n and idx.dtype.kind not in "iu":
        raise ValueError(f"char_indices must be integers, got dtype {idx.dtype}")
    if n and (idx.min() < 0 or idx.max() > 0xFFFFFFFF):
        raise ValueError("char_indices must lie in 0 .. 2**32 - 1")
    flags = FLAG_INDEX_U32 if n and idx.max() > 0xFFFF else 0
    if "world" in sections:
        flags |= FLAG_WORLD_POSITIONS
    if "face" in sections:
        flags |= FLAG_FACE
    if "root" not in sections:
        flags |= FLAG_NO_BODY
    checks = (
        ("frame_number", frame_number, 2**64 - 1),
        ("table_version", table_version, 2**32 - 1),
        ("count", n, 2**32 - 1),
        ("joints", joints, 0xFFFF),
        ("subscription", subscription, 0xFFFF),
    )
    for name, v, hi in checks:
        if not 0 <= v <= hi:
            raise ValueError(f"{name} must lie in 0..{hi}, got {v}")
    if not np.isfinite(timestamp):
        raise ValueError(f"timestamp must be finite, got {timestamp}")
    sections["indices"] = idx
    sections["valid"] = np.packbits(ok, bitorder="little")
    layout = frame_layout(n, joints, enc, k, flags, face_shapes)
    out = bytearray(layout["total"][1])
    _HEADER.pack_into(
        out,
        0,
        MAGIC,
        KIND_POSE_FRAME,
        FRAME_VERSION,
        HEADER_SIZE,
        enc.code,
        flags,
        frame_number,
        float(timestamp),
        table_version,
        n,
        joints,
        k,
        basis_id,
        subscription,
    )
    buf = np.frombuffer(out, dtype=np.uint8)
    for name, arr in sections.items():
        off, size = layout[name]
        dtype = _DTYPES[name]
        if name == "indices" and flags & FLAG_INDEX_U32:
            dtype = "<u4"
        elif name == "rotations" and enc is Encoding.F32:
            dtype = "<f4"
        dest = buf[off : off + size].view(dtype)
        if isinstance(arr, _Q16Rotations):
            quat.pack_wxyz(arr.q, out=dest.reshape(-1, 3))
        elif name == "rotations" and enc is Encoding.F32:
            # arr is (N, J, 4) w, x, y, z: reorder to x, y, z, w while casting
            d4 = dest.reshape(arr.shape)
            d4[..., :3] = arr[..., 1:]
            d4[..., 3] = arr[..., 0]
        else:
            dest[...] = arr.reshape(-1)
    return bytes(out)


_DTYPES = {
    "indices": "<u2",
    "valid": "u1",
    "root": "<f4",
    "rotations": "<u2",
    "scales": "<f4",
    "heading": "<i2",
    "coefficients": "<i2",
    "world": "<f4",
    "face_mask": "<u4",
    "eyes": "i1",
    "face": "u1",
}


def read_frame_header(data: bytes | bytearray | memoryview) -> FrameHeader:
    """Read and check the header of a pose frame; raises :class:`ProtocolError`."""
    if len(data) < HEADER_SIZE:
        raise ProtocolError(
            ErrorCode.MALFORMED_FRAME,
            f"a pose frame has at least {HEADER_SIZE} bytes, got {len(data)}",
        )
    (magic, kind, version, hsize, enc, flags, frame, ts, table, n, j, k, basis, sub) = (
        _HEADER.unpack_from(data, 0)
    )
    if magic != MAGIC or kind != KIND_POSE_FRAME:
        raise ProtocolError(
            ErrorCode.MALFORMED_FRAME,
            f"not a pose frame: bytes 0..2 must be 50 43 01, got {bytes(data[:3]).hex(' ')}",
        )
    if version != FRAME_VERSION:
        raise ProtocolError(
            ErrorCode.UNSUPPORTED_VERSION,
            f"pose frame major version {version}, this decoder reads {FRAME_VERSION}",
        )
    if hsize < HEADER_SIZE or hsize % 4:
        raise ProtocolError(
            ErrorCode.MALFORMED_FRAME, f"header size must be a multiple of 4 >= 40, got {hsize}"
        )
    if enc not in _BY_CODE:
        raise ProtocolError(ErrorCode.MALFORMED_FRAME, f"unknown encoding code {enc}")
    encoding = _BY_CODE[enc]
    if (encoding is Encoding.PCA) != (k > 0):
        raise ProtocolError(
            ErrorCode.MALFORMED_FRAME, f"k must be > 0 exactly for pca frames, got k={k}"
        )
    if not np.isfinite(ts):
        raise ProtocolError(ErrorCode.MALFORMED_FRAME, "timestamp is not finite")
    return FrameHeader(hsize, encoding, flags, frame, ts, table, n, j, k, basis, sub)


def decode_frame(data: bytes | bytearray | memoryview, pca: PcaBasis | None = None) -> PoseFrame:
    """Decode a pose frame (SPEC.md, "Pose frames").

    ``pca`` is the basis announced by the ``pca_basis`` message whose id the frame names;
    it is needed for ``pca`` frames only. Trailing bytes after the known sections (a later
    minor version's) and unknown flag bits are ignored. Raises :class:`ProtocolError` and
    nothing else.
    """
    h = read_frame_header(data)
    n, j, k = h.count, h.joints, h.k
    shift = h.header_size - HEADER_SIZE
    face_m = 0
    if h.flags & FLAG_FACE:  # M, the count of shapes, is in the mask: read it first
        off, _ = frame_layout(n, j, h.encoding, k, h.flags)["face_mask"]
        if len(data) < off + shift + 8:
            raise ProtocolError(ErrorCode.MALFORMED_FRAME,
                                f"a frame with a face needs at least {off + shift + 8} bytes, "
                                f"got {len(data)}")  # fmt: skip
        lo, hi = struct.unpack_from("<II", data, off + shift)
        face_m = lo.bit_count() + hi.bit_count()
    layout = frame_layout(n, j, h.encoding, k, h.flags, face_m)
    total = layout["total"][1] + shift
    if len(data) < total:
        raise ProtocolError(
            ErrorCode.MALFORMED_FRAME,
            f"a {h.encoding.value} frame of {n} characters and {j} joints"
            f"{f' (k={k})' if k else ''} needs {total} bytes, got {len(data)}",
        )
    buf = memoryview(data)

    def arr(name: str, dtype: str, shape: tuple[int, ...]) -> NDArray[Any]:
        off, size = layout[name]
        a: NDArray[Any] = np.frombuffer(buf[off + shift : off + shift + size], dtype=dtype)
        return a.reshape(shape)

    idx = arr("indices", "<u4" if h.flags & FLAG_INDEX_U32 else "<u2", (n,)).astype(np.int64)
    valid = np.unpackbits(arr("valid", "u1", (-1,)), count=n, bitorder="little").astype(bool)
    coeffs: NDArray[np.float32] | None = None
    heading: NDArray[np.float32] | None = None
    world = None
    body = not h.flags & FLAG_NO_BODY
    if not body:
        root = np.zeros((n, 3), np.float32)
        rot = np.zeros((n, 0, 4), np.float32)
    else:
        root = arr("root", "<f4", (n, 3)).astype(np.float32)
        if h.encoding is Encoding.F32:
            rot = arr("rotations", "<f4", (n, j, 4)).astype(np.float32)
        elif h.encoding is Encoding.Q16:
            rot = quat.unpack_smallest_three(arr("rotations", "<u2", (n, j, 3))).astype(
                np.float32)  # fmt: skip
        else:
            if pca is None or pca.basis_id != h.basis_id:
                raise ProtocolError(
                    ErrorCode.PCA_BASIS_MISSING,
                    f"this pca frame needs PCA basis {h.basis_id}"
                    + ("" if pca is None else f", got basis {pca.basis_id}"),
                )
            if pca.num_joints != j or pca.num_components < k:
                raise ProtocolError(
                    ErrorCode.MALFORMED_FRAME,
                    f"frame has {j} joints and k={k}; basis {pca.basis_id} has "
                    f"{pca.num_joints} joints and {pca.num_components} components",
                )
            scales = arr("scales", "<f4", (k,)).astype(np.float64)
            if not np.isfinite(scales).all():
                raise ProtocolError(ErrorCode.MALFORMED_FRAME, "pca scales are not finite")
            h64 = arr("heading", "<i2", (n,)).astype(np.float64) * (np.pi / 32768.0)
            c64 = arr("coefficients", "<i2", (n, k)).astype(np.float64) * (scales / _I16_MAX)
            coeffs = c64.astype(np.float32)
            heading = h64.astype(np.float32)
            rot = pca.reconstruct(coeffs, h64).astype(np.float32)
        if h.flags & FLAG_WORLD_POSITIONS:
            world = arr("world", "<f4", (n, j, 3)).astype(np.float32)
    face_w: NDArray[np.float32] | None = None
    eyes: NDArray[np.float32] | None = None
    if h.flags & FLAG_FACE:
        lo, hi = (int(v) for v in arr("face_mask", "<u4", (2,)))
        bits = lo | hi << 32
        cols = [i for i in range(64) if bits >> i & 1]
        q = arr("face", "u1", (n, face_m))
        face_w = np.zeros((n, NUM_SHAPES), np.float32)
        keep = [c < NUM_SHAPES for c in cols]  # shapes of a later minor version: ignored
        face_w[:, [c for c in cols if c < NUM_SHAPES]] = q[:, keep].astype(np.float32) / 255.0
        eyes = (arr("eyes", "i1", (n, 2, 2)).astype(np.float64) * EYE_STEP).astype(np.float32)
    return PoseFrame(
        frame_number=h.frame_number,
        timestamp=h.timestamp,
        table_version=h.table_version,
        subscription=h.subscription,
        encoding=h.encoding,
        char_indices=idx,
        valid=valid,
        root_positions=root,
        rotations=rot,
        world_positions=world,
        basis_id=h.basis_id,
        pca_coefficients=coeffs,
        root_heading=heading,
        face_weights=face_w,
        eyes=eyes,
        body=body,
    )

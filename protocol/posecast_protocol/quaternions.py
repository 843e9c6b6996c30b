"""Quaternion helpers of the wire codecs, batched over leading axes.

Every quaternion in this module is ``[..., 4]`` in **x, y, z, w** order, the wire's order
(three.js, glTF, Unity, USD's memory layout). Products are Hamilton products, ``a * b``
meaning "apply b, then a"; exponential maps are axis * angle in radians. All maths is
float64; callers cast the results.

The engine keeps w, x, y, z; :func:`xyzw_from_wxyz` and :func:`wxyz_from_xyzw` convert.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

F64 = NDArray[np.float64]

#: Quantization of a smallest-three component: stored value s in [-16383, 16383]
#: represents s / (16383 * sqrt(2)), i.e. [-1/sqrt(2), 1/sqrt(2)].
Q16_STEPS = 16383
_Q16_SCALE = Q16_STEPS * np.sqrt(2.0)
_Q16_SCALE_F32 = np.float32(_Q16_SCALE)


def xyzw_from_wxyz(q: ArrayLike) -> NDArray[Any]:
    """Reorder ``(..., 4)`` quaternions from w, x, y, z to x, y, z, w (same dtype)."""
    return np.roll(np.asarray(q), -1, axis=-1)


def wxyz_from_xyzw(q: ArrayLike) -> NDArray[Any]:
    """Reorder ``(..., 4)`` quaternions from x, y, z, w to w, x, y, z (same dtype)."""
    return np.roll(np.asarray(q), 1, axis=-1)


def normalize(q: ArrayLike) -> F64:
    """Unit quaternions ``(..., 4)`` float64; a zero quaternion becomes the identity."""
    a = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(a, axis=-1, keepdims=True)
    out: F64 = a / np.where(n > 0.0, n, 1.0)
    out[..., 3] = np.where(n[..., 0] > 0.0, out[..., 3], 1.0)
    return out


def mul(a: ArrayLike, b: ArrayLike) -> F64:
    """Hamilton product ``a * b`` of x, y, z, w quaternions; broadcasts, ``(..., 4)``."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def yaw(q: ArrayLike) -> F64:
    """Heading about +Y in radians, ``(...)``: where the rotated +Z axis points.

    ``atan2(f_x, f_z)`` of ``f = R(q) (0, 0, 1)``; 0 when ``f`` is vertical.
    """
    a = np.asarray(q, dtype=np.float64)
    x, y, z, w = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    fx = 2.0 * (x * z + w * y)
    fz = 1.0 - 2.0 * (x * x + y * y)
    angle: F64 = np.arctan2(fx, fz)
    return angle


def from_yaw(angle: ArrayLike) -> F64:
    """Rotations by ``angle (...)`` radians about +Y, ``(..., 4)`` x, y, z, w."""
    half = 0.5 * np.asarray(angle, dtype=np.float64)
    q = np.zeros((*half.shape, 4))
    q[..., 1] = np.sin(half)
    q[..., 3] = np.cos(half)
    return q


def from_expmap(r: ArrayLike) -> F64:
    """Exponential maps ``(..., 3)`` (axis * radians) to unit quaternions ``(..., 4)``."""
    r = np.asarray(r, dtype=np.float64)
    flat = r.reshape(-1, 3)
    x, y, z = flat[:, 0], flat[:, 1], flat[:, 2]
    theta = np.sqrt(x * x + y * y + z * z)
    half = 0.5 * theta
    # sin(theta/2) / theta = sinc(theta / (2 pi)) / 2, well-defined at 0
    k = 0.5 * np.sinc(half * (1.0 / np.pi))
    q = np.empty((flat.shape[0], 4))
    q[:, 0] = x * k
    q[:, 1] = y * k
    q[:, 2] = z * k
    q[:, 3] = np.cos(half)
    return q.reshape(*r.shape[:-1], 4)


def to_expmap(q: ArrayLike) -> F64:
    """Unit quaternions ``(..., 4)`` to exponential maps ``(..., 3)``, angle in [0, pi]."""
    q = np.asarray(q, dtype=np.float64)
    q = np.where(q[..., 3:] < 0.0, -q, q)
    s = np.linalg.norm(q[..., :3], axis=-1)
    w = q[..., 3]
    small = s < 1e-6
    # theta / sin(theta / 2); near zero it tends to 2 / w
    k = np.where(small, 2.0 / np.maximum(w, 1e-12), 2.0 * np.arctan2(s, w) / np.where(small, 1, s))
    return q[..., :3] * k[..., None]


def planes_from_wxyz(q: ArrayLike) -> NDArray[np.float32]:
    """Component planes ``(4, M)`` float32 x, y, z, w of quaternions ``(..., 4)`` w, x, y, z.

    The encoders' kernels work on planes: numpy is several times faster on four contiguous
    rows than on a trailing axis of length 4.
    """
    f = np.asarray(q).reshape(-1, 4)
    p = np.empty((4, f.shape[0]), dtype=np.float32)
    p[0], p[1], p[2], p[3] = f[:, 1], f[:, 2], f[:, 3], f[:, 0]
    return p


#: Most quaternions per block of the q16 packer: a block's planes and temporaries stay in
#: the CPU's L2 cache (blocks are of equal size, see ``_block_size``).
PACK_BLOCK = 16384
#: ``t = v + _ROUND2_MAGIC`` (float32, ``|v| < 2**23``) rounds ``v`` to the nearest even
#: integer, i.e. ``2 * rint(v / 2)`` with ties to even as ``np.rint``: float32 values in
#: [2**24, 2**25) are spaced 2 apart. ``t - _ROUND2_MAGIC + 32768`` is then exact.
_ROUND2_MAGIC = np.float32(1.5 * 2**24)
_WORD_OFFSET = np.float32(_ROUND2_MAGIC - 32768)


def pack_planes(p: NDArray[np.float32]) -> NDArray[np.uint16]:
    """Smallest-three words ``(M, 3)`` uint16 of unit quaternions given as planes ``(4, M)``.

    The format is :func:`pack_smallest_three`'s. Inputs must be unit quaternions; they are
    not renormalized. Runs block by block (``PACK_BLOCK``), see :func:`pack_wxyz`.
    """
    m = p.shape[1]
    out = np.empty((m, 3), dtype=np.uint16)
    bs = _block_size(m)
    rest = [a + _pack_block(p[3, a : a + bs], p[:3, a : a + bs], out[a : a + bs])
            for a in range(0, m, bs)]  # fmt: skip
    idx = np.concatenate(rest) if rest else np.zeros(0, np.int64)
    if idx.size:
        out[idx] = _pack_general(np.take(p, idx, axis=1))
    return out


def pack_wxyz(q: ArrayLike, out: NDArray[np.uint16] | None = None) -> NDArray[np.uint16]:
    """Smallest-three words ``(M, 3)`` uint16 of unit quaternions ``(..., 4)`` in the
    engine's **w, x, y, z** order (``M`` = all but the last axis), cast to float32;
    written into ``out (M, 3)`` if given (e.g. a view of a frame buffer).

    The same words as ``pack_planes(planes_from_wxyz(q))``, bit for bit, faster: blocks of
    ``PACK_BLOCK`` quaternions are turned into planes and packed while they are in cache
    by a short path that is exact where ``|w|`` is the largest component (most joint
    rotations: any turn of less than 90 degrees); the other quaternions of the whole
    array then go through the general branch-free packer at once.
    """
    f = np.asarray(q).reshape(-1, 4)
    m = f.shape[0]
    if out is None:
        out = np.empty((m, 3), dtype=np.uint16)
    elif (out.shape != (m, 3) or out.dtype.kind != "u" or out.dtype.itemsize != 2
          or not out.flags.c_contiguous):  # fmt: skip
        raise ValueError(f"out must be a C-contiguous ({m}, 3) uint16 array, got "
                         f"{out.shape} {out.dtype}")  # fmt: skip
    bs = _block_size(m)
    planes = np.empty((4, bs), dtype=np.float32)  # w, x, y, z
    rest = []
    for a in range(0, m, bs):
        b = min(a + bs, m)
        p = planes[:, : b - a]
        np.copyto(p, f[a:b].T)
        rest.append(a + _pack_block(p[0], p[1:], out[a:b]))
    idx = np.concatenate(rest) if rest else np.zeros(0, np.int64)
    if idx.size:
        # gather and scatter whole quaternions and word triples as single items
        fc = np.ascontiguousarray(f)
        sub = _items(fc)[idx].view(fc.dtype).reshape(-1, 4)
        _items(out)[idx] = _items(_pack_general(planes_from_wxyz(sub)))
    return out


def _items(a: NDArray[Any]) -> NDArray[Any]:
    """``(M,)`` view of a C-contiguous ``(M, k)`` array, one opaque item per row."""
    return a.view(np.dtype((np.void, a.shape[1] * a.itemsize))).reshape(-1)


def _block_size(m: int) -> int:
    """Quaternions per block for ``m`` in all: the fewest blocks of at most ``PACK_BLOCK``,
    of equal size (no small last block: every block costs a few dozen numpy calls)."""
    blocks = max(1, -(-m // PACK_BLOCK))
    return max(1, -(-m // blocks))


_SIGN_BIT = np.uint32(0x80000000)
_SCALE2_BITS = (2.0 * _Q16_SCALE_F32).view(np.uint32)


def _pack_block(
    w: NDArray[np.float32], xyz: NDArray[np.float32], out: NDArray[np.uint16]
) -> NDArray[np.int64]:
    """Pack quaternions given as a plane ``w (m,)`` and planes ``xyz (3, m)`` into ``out
    (m, 3)`` where ``|w|`` is strictly the largest component; returns the indices of the
    other quaternions (their words in ``out`` are not valid yet: see
    :func:`_pack_general`).

    With the index i = 3 (bits 0 and 1 set) the kept components are x, y, z as they are:
    ``2 * scale`` with w's sign makes w positive (and doubles, exactly), adding
    ``_ROUND2_MAGIC`` rounds, subtracting ``_WORD_OFFSET`` offsets (all exact), then the
    index bits are added to words 0 and 1.
    """
    a = np.abs(xyz)
    big = np.maximum(a[0], a[1])
    np.maximum(big, a[2], out=big)
    rest = np.flatnonzero(np.abs(w) <= big)
    bits = np.bitwise_and(w.view(np.uint32), _SIGN_BIT, out=big.view(np.uint32))
    bits |= _SCALE2_BITS
    t = np.multiply(xyz, bits.view(np.float32), out=a)
    t += _ROUND2_MAGIC
    t -= _WORD_OFFSET
    t[:2] += 1.0
    if 4 * rest.size > w.shape[0]:  # mostly other quaternions: pack the whole block
        out[:] = _pack_general(np.concatenate([xyz, w[None]]))
        return rest[:0]
    words = t.astype(np.uint16)  # exact: integers in [0, 65535]
    for k in range(3):
        out[:, k] = words[k]
    return rest


def _pack_general(p: NDArray[np.float32]) -> NDArray[np.uint16]:
    """Smallest-three words ``(M, 3)`` of planes ``(4, M)``, any largest component.

    Branch-free (masked copies) and in place: about 40 passes over M float32.
    """
    x, y, z, w = p
    a = np.abs(p)
    ax, ay, az, aw = a
    hi01 = ay > ax  # i in {0, 1}: is it 1?  (ties go to the lower index)
    hi23 = aw > az
    v01 = np.maximum(ax, ay)
    v23 = np.maximum(az, aw, out=az)
    top = v23 > v01  # i in {2, 3}
    b0 = hi01 ^ (top & (hi01 ^ hi23))  # bit 0 of i
    # selections are copies (a blend u + keep * (v - u) would round: v's exact value is
    # what the format quantizes)
    big = ax
    np.copyto(big, x)
    np.copyto(big, y, where=hi01)
    np.copyto(ay, z)
    np.copyto(ay, w, where=hi23)
    np.copyto(big, ay, where=top)  # q_i, signed
    s = np.multiply(np.signbit(big), -2.0 * _Q16_SCALE_F32, out=aw)
    s += _Q16_SCALE_F32  # Q16 scale times the sign that makes q_i positive
    out = np.empty((p.shape[1], 3), dtype=np.uint16)
    c = v01
    # kept components: (y|x) where i == 0, (z|y) where i < 2, (w|z) where i < 3
    for k, (u, v, keep, bit) in enumerate(
        ((x, y, ~(b0 | top), b0), (y, z, ~top, top), (z, w, ~(b0 & top), None))
    ):
        np.copyto(c, u)
        np.copyto(c, v, where=keep)
        c *= s
        np.rint(c, out=c)
        c *= 2.0
        c += 32768.0
        if bit is not None:
            c += bit
        out[:, k] = c
    return out


def pack_smallest_three(q: ArrayLike) -> NDArray[np.uint16]:
    """Quantize unit quaternions ``(..., 4)`` x, y, z, w to ``(..., 3)`` uint16 words.

    Smallest-three: drop the component of largest magnitude (index i, ties to the lowest),
    flip the sign so it is positive, store the other three (in x, y, z, w order) as
    ``s = round(v * 16383 * sqrt(2))`` offset by 16384 in the upper 15 bits of each word;
    bit 0 of word 0 and word 1 hold bits 0 and 1 of i; bit 0 of word 2 is zero.
    """
    q = np.asarray(q)
    return pack_planes(planes_from_wxyz(np.roll(q, 1, axis=-1))).reshape(*q.shape[:-1], 3)


def expmap_planes(p: NDArray[np.float32]) -> NDArray[np.float32]:
    """Exponential maps ``(3, M)`` float32 (angle in [0, pi]) of unit-quaternion planes."""
    x, y, z, w = p
    s = np.sqrt(x * x + y * y + z * z)
    theta = np.arctan2(s, np.abs(w))
    theta *= 2.0
    # theta / sin(theta/2) -> 2 / w as s -> 0, which atan2(s, w) / s gives by itself
    np.maximum(s, np.float32(1e-30), out=s)
    theta /= s
    theta *= np.float32(1.0) - np.float32(2.0) * np.signbit(w)  # q and -q: take the w >= 0 one
    out: NDArray[np.float32] = p[:3] * theta
    return out


def unpack_smallest_three(words: ArrayLike) -> F64:
    """Inverse of :func:`pack_smallest_three`: ``(..., 3)`` uint16 -> ``(..., 4)`` float64.

    The dropped component is ``sqrt(max(0, 1 - |rest|^2))``; words never produced by the
    encoder still decode (possibly to a non-unit quaternion), never raise. Branch-free on
    component planes, like the encoder.
    """
    w = np.asarray(words)
    flat = w.reshape(-1, 3)
    w0, w1, w2 = (flat[:, c].astype(np.int32) for c in range(3))
    i = (w0 & 1) | ((w1 & 1) << 1)
    a, b, c = (((x >> 1) - 16384) / _Q16_SCALE for x in (w0, w1, w2))
    big = np.sqrt(np.maximum(0.0, 1.0 - (a * a + b * b + c * c)))
    e0, e1, e2, e3 = (i == 0), (i == 1), (i == 2), (i == 3)
    q = np.empty((flat.shape[0], 4))
    # kept components fill the places other than i, in order
    q[:, 0] = a + e0 * (big - a)
    q[:, 1] = b + e0 * (a - b) + e1 * (big - b)
    q[:, 2] = c + (e0 | e1) * (b - c) + e2 * (big - c)
    q[:, 3] = c + e3 * (big - c)
    return q.reshape(*w.shape[:-1], 4)


def rotate(q: ArrayLike, v: ArrayLike) -> F64:
    """Rotate vectors ``v (..., 3)`` by unit quaternions ``q (..., 4)`` x, y, z, w."""
    qa = np.asarray(q, dtype=np.float64)
    va = np.asarray(v, dtype=np.float64)
    u = qa[..., :3]
    t = 2.0 * np.cross(u, va)
    out: F64 = va + qa[..., 3:] * t + np.cross(u, t)
    return out

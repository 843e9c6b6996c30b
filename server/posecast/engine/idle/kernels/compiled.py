"""The per-tick pose pipeline compiled with numba, vectorized across characters.

The same stages as the numpy reference (``kernels.pose_chunk``, whose docstring lists them),
arranged so that the arithmetic runs in SIMD registers, several characters (or joints) per
instruction. ``pose_chunk`` takes at most ``ROWS`` characters at a time (it splits bigger
chunks). The exp maps and rotations are built in place in the outputs (``o_exp``,
``o_rot``: float32, as the reference keeps them); other intermediates live in per-thread
scratch arrays reused between calls:

1. *gather* (a loop over characters): each track's two database frames are lerped into the
   character's exp map row of ``o_exp``; roots, track yaws and the root joint's exp map go
   to structure-of-arrays rows ``T`` (one row per quantity, characters along it).
   Cross-fading characters (about one in ten) are listed, and their previous track
   sampled into ``PE`` (float64) and the ``T`` rows after the current ones;
2. *tracks* (vectorized over the tracks): clip -> character space, the root joint's yaw;
3. *fade* (vectorized over every joint of every fading character): slerp and the exp map
   nearest the incoming clip's;
4. offsets, posture noise and the gesture overlay (per character, 3 J-wide loops);
5. exp maps -> quaternions, ``o_exp`` -> ``o_rot`` (vectorized over every joint of the
   chunk, float32 arithmetic);
6. legs, in blocks of ``BLOCK`` characters: a gather into structure-of-arrays rows ``S``,
   three vectorized loops (forward kinematics and foot planting; two-joint IK of both legs;
   the scene and the outputs), a scatter of the leg joints, the root and the foot state;
   then the block's rotations as q16 words (``o_q16``, exactly the protocol's packer).

The vectorized loops are branch-free (both sides computed, then selected), call no libm
function (sines and cosines: fdlibm's kernels after a Cody-Waite reduction; arc tangents:
Cephes' rational function; ``exp``: a Remez polynomial times a power of two) and inline all
their helpers (``forceinline``), so that LLVM vectorizes them (4 float64 lanes, AVX2/AVX-512
``ymm`` registers). The track and leg stages read and write only rows of one scratch array,
at compile-time constant distances (no run-time alias checks), whose stride is 64 bytes off
a multiple of 4 KiB (no cache-set conflicts). Arithmetic is float64 (loads from the float32
database and exp maps, stores to float32 outputs); the exp-map lerp and offsets are
float32, as in the reference.

Model constants (``ik.SOFT_REACH``, ``ik.POLE_FORWARD``, the leg joints and their offsets,
``kernels.MAX_REACH``, ``RELOCK_DISTANCE``, ``IK_RAMP``) and the number of joints are passed
to the compiled code at every call, never frozen into it: numba's on-disk cache
(``cache=True``, next to this module) only notices changes to this file, so a constant
compiled in would survive a change of its source.

Import this module only through ``kernels.backend("numba", wide_vectors=...)``: it needs
numba (the ``fast`` extra), and the vector width (``target``) is chosen before it is
imported (its default, wide vectors on, applies if nobody chose).
"""

from __future__ import annotations

import math
import threading
from typing import Any

import numba as nb
import numpy as np
from llvmlite import ir
from numba.core import types
from numpy.typing import NDArray

from posecast.engine.core import ik as _ik
from posecast.engine.core.skeleton import NUM_JOINTS
from posecast.engine.idle.kernels import target
from posecast.engine.idle.kernels import types as K

#: Characters per call of the compiled chunk (``pose_chunk`` splits bigger chunks).
ROWS = 1024
#: The first exp-map number a track's sway scales (``K.SWAY_FIRST_JOINT``'s).
_SWAY_K = 3 * K.SWAY_FIRST_JOINT
#: Characters per block of the leg stage (its rows, ~0.3 MB, stay in L2).
BLOCK = 256

_TWO_PI = 2.0 * math.pi
_PIO2_HI = 1.57079632673412561417e00
_PIO2_LO = 6.07710050650619224932e-11
_TWO_OVER_PI = 6.36619772367581382433e-01
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_INV_LN2 = 1.44269504088896338700e00


# numba fixes its compile target at the first decoration below: the vector width first
if not target.configured():
    target.configure()

_FLAGS = {"contract", "arcp", "nsz"}  # fused multiply-adds, no reassociation, NaN-safe
_jit = nb.njit(cache=True, nogil=True, error_model="numpy", fastmath=_FLAGS)
# helpers of the vectorized loops: always inlined (by LLVM) into them
_inline = nb.njit(cache=True, nogil=True, error_model="numpy", fastmath=_FLAGS,
                  forceinline=True)  # fmt: skip


# --------------------------------------------------------------------------- scalar maths
@nb.extending.intrinsic
def _bits_to_float(typingctx: Any, bits: Any) -> Any:
    """The float64 whose bit pattern is the int64 ``bits`` (a no-op in registers)."""
    if not isinstance(bits, types.Integer):
        return None
    sig = types.float64(bits)

    def codegen(context: Any, builder: Any, signature: Any, args: Any) -> Any:
        return builder.bitcast(args[0], ir.DoubleType())

    return sig, codegen


@_inline
def _exp_neg(x: float) -> float:
    """``exp(x)`` for ``x`` in [-700, 0] (clamped there), branch-free: fdlibm's reduction
    and Remez polynomial, then the power of two built from its bits."""
    x = min(max(x, -700.0), 0.0)
    k = np.rint(x * _INV_LN2)
    hi = x - k * _LN2_HI
    lo = k * _LN2_LO
    r = hi - lo
    t = r * r
    c = r - t * (
        1.66666666666666019037e-01
        + t * (-2.77777777770155933842e-03
               + t * (6.61375632143793436117e-05
                      + t * (-1.65339022054652515390e-06
                             + t * 4.13813679705723846039e-08)))
    )  # fmt: skip
    y = 1.0 - ((lo - (r * c) / (2.0 - c)) - hi)
    return y * _bits_to_float((np.int64(k) + 1023) << 52)  # type: ignore[call-arg]


@_inline
def _sin_cos(x: float) -> tuple[float, float]:
    """sin and cos of ``x`` (float64, |x| up to ~1e5), branch-free."""
    k = np.rint(x * _TWO_OVER_PI)
    r = (x - k * _PIO2_HI) - k * _PIO2_LO
    z = r * r
    s = r + r * z * (
        -1.66666666666666324348e-01
        + z * (8.33333333332248946124e-03
               + z * (-1.98412698298579493134e-04
                      + z * (2.75573137070700676789e-06
                             + z * (-2.50507602534068634195e-08
                                    + z * 1.58969099521155010221e-10))))
    )  # fmt: skip
    c = 1.0 - 0.5 * z + z * z * (
        4.16666666666666019037e-02
        + z * (-1.38888888888741095749e-03
               + z * (2.48015872894767294178e-05
                      + z * (-2.75573143513906633035e-07
                             + z * (2.08757232129817482790e-09
                                    + z * -1.13596475577881948265e-11))))
    )  # fmt: skip
    return _quadrant(np.int64(k), s, c)  # type: ignore[arg-type]


@_inline
def _quadrant(q: int, s: Any, c: Any) -> tuple[Any, Any]:
    """sin and cos of ``x = q pi / 2 + r`` from ``s = sin r`` and ``c = cos r``: quadrant
    ``q`` mod 4 swaps them on odd ``q``, negates the sine for 2, 3 and the cosine for 1, 2
    (branch-free selects; float64 or float32)."""
    sn = c if q & 1 else s
    cs = s if q & 1 else c
    sn = -sn if q & 2 else sn
    cs = -cs if (q + 1) & 2 else cs
    return sn, cs


@_inline
def _atan2_pos(y: float, x: float) -> float:
    """atan2(y, x) for y >= 0, x >= 0 (not both 0): Cephes' atan after reducing y / x to
    at most 0.66 (a rational function, one division, no libm call; float64-accurate)."""
    big = y > 2.41421356237309504880 * x
    mid = y > 0.66 * x
    num = -x if big else (y - x if mid else y)
    den = y if big else (y + x if mid else x)
    base = 1.5707963267948966 if big else (0.7853981633974483 if mid else 0.0)
    more = 6.123233995736765886130e-17 if big else (3.061616997868382943065e-17 if mid else 0.0)
    u = num / den
    z = u * u
    p = (((-8.750608600031904122785e-1 * z - 1.615753718733365076637e1) * z
          - 7.500855792314704667340e1) * z - 1.228866684490136173410e2) * z \
        - 6.485021904942025371773e1  # fmt: skip
    q = ((((z + 2.485846490142306297962e1) * z + 1.650270098316988542046e2) * z
          + 4.328810604912902668951e2) * z + 4.853903996359136964868e2) * z \
        + 1.945506571482613964144e2  # fmt: skip
    return base + (u * z * p / q + u + more)


@_inline
def _atan2(y: float, x: float) -> float:
    """atan2 in all quadrants from ``_atan2_pos``, branch-free (libm's results, signed
    zeros included)."""
    ay, ax = abs(y), abs(x)
    a = _atan2_pos(ay, ax)
    a = 0.0 if (ay == 0.0) & (ax == 0.0) else a
    a = math.pi - a if math.copysign(1.0, x) < 0.0 else a
    return math.copysign(a, y)


@_inline
def _quat_from_expmap(rx: float, ry: float, rz: float) -> tuple[float, float, float, float]:
    t2 = rx * rx + ry * ry + rz * rz
    th = math.sqrt(t2)
    sn, cs = _sin_cos(0.5 * th)
    k = sn / th
    k = 0.5 - t2 / 48.0 if th < 1e-4 else k
    return cs, rx * k, ry * k, rz * k


@_inline
def _expmap_from_quat(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    neg = w < 0.0
    w, x, y, z = (-w if neg else w), (-x if neg else x), (-y if neg else y), (-z if neg else z)
    w = min(w, 1.0)
    s = math.sqrt(x * x + y * y + z * z)
    k = 2.0 * _atan2_pos(s, w) / s
    k = 2.0 / max(w, 1e-12) if s < 1e-6 else k
    return x * k, y * k, z * k


@_inline
def _qmul(
    aw: float, ax: float, ay: float, az: float, bw: float, bx: float, by: float, bz: float
) -> tuple[float, float, float, float]:
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


@_inline
def _qrot(
    w: float, x: float, y: float, z: float, vx: float, vy: float, vz: float
) -> tuple[float, float, float]:
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (
        vx + w * tx + (y * tz - z * ty),
        vy + w * ty + (z * tx - x * tz),
        vz + w * tz + (x * ty - y * tx),
    )


@_inline
def _arc(
    ux: float, uy: float, uz: float, vx: float, vy: float, vz: float, iu: float, iv: float
) -> tuple[float, float, float, float]:
    """The shortest arc from ``u`` to ``v`` (``rotations.quat_between``) given ``1 / |u|``
    and ``1 / |v|``; opposite vectors: a half turn about an axis perpendicular to ``u``.
    Branch-free."""
    ux, uy, uz = ux * iu, uy * iu, uz * iu
    vx, vy, vz = vx * iv, vy * iv, vz * iv
    d = ux * vx + uy * vy + uz * vz
    cx = uy * vz - uz * vy
    cy = uz * vx - ux * vz
    cz = ux * vy - uy * vx
    opp = (d < 0) & (cx * cx + cy * cy + cz * cz < 2.220446049250313e-16)
    w = 1.0 + d
    n = w * w + cx * cx + cy * cy + cz * cz
    k = 1.0 / math.sqrt(n)
    k = 0.0 if n == 0.0 else k
    w, cx, cy, cz = w * k, cx * k, cy * k, cz * k
    w = 1.0 if n == 0.0 else w
    # opposite: u x (1, 0, 0), or u x (0, 1, 0) when u is along x
    ax, ay, az = 0.0, uz, -uy
    alt = math.sqrt(ay * ay + az * az) < 1e-6
    ax, ay, az = (-uz if alt else ax), (0.0 if alt else ay), (ux if alt else az)
    na = 1.0 / math.sqrt(ax * ax + ay * ay + az * az)
    return (0.0 if opp else w), (ax * na if opp else cx), (ay * na if opp else cy), \
        (az * na if opp else cz)  # fmt: skip


# --------------------------------------------------------------------------- stage 1
@_inline
def _sample_track(
    expmap: NDArray[np.float32], root_pos: NDArray[np.float32], contacts: NDArray[np.bool_],
    clip_start: NDArray[np.int64], clip_stop: NDArray[np.int64],
    clip: int, pos0: float, t0: int, rate: float, sway: float, tick: int,
    ref: NDArray[np.float32], s: int,
    e: NDArray[Any], eo: int, T: NDArray[np.float64], t: int,
) -> tuple[bool, bool]:  # fmt: skip
    """One track: exp maps into ``e[eo : eo + 3 J]`` (float32 or float64: the lerp and
    the sway are float32, as the reference's; the upper body scaled by ``sway``
    about row ``s`` of ``ref (C, 3J)``), the clip-space root (its horizontal position
    times ``sway``) and the root joint's exp map into track row ``t`` of ``T``; returns
    the foot contacts."""
    ne = expmap.shape[1]
    start = clip_start[clip]
    length = clip_stop[clip] - start - 1
    pos = min(max(pos0 + rate * (tick - t0), 0.0), float(length))
    i0 = np.int64(math.floor(pos))
    a = pos - i0
    f0 = start + i0
    f1 = start + min(i0 + 1, length)
    af = np.float32(a)
    sf = np.float32(sway)
    for k in range(ne):
        x0 = expmap[f0, k]
        x = x0 + af * (expmap[f1, k] - x0)
        if k >= _SWAY_K:
            x = ref[s, k] + sf * (x - ref[s, k])
        e[eo + k] = x
    fc = f0 if a < 0.5 else f1
    for c in range(3):
        r0 = np.float64(root_pos[f0, c])
        r = r0 + a * (root_pos[f1, c] - r0)
        T[(_T_R + c) * _LT + t] = r if c == 1 else sway * r
        T[(_T_E + c) * _LT + t] = e[eo + c]
    return contacts[fc, 0], contacts[fc, 1]


# T: rows of the track stage, stride _LT (current tracks 0 .. m-1, previous m .. m+f-1)
_LT = 2 * ROWS + 8  # (see _B)
_T_R, _T_YAW, _T_OFF, _T_E = 0, 3, 4, 7
_T_ROWS = 10


# --------------------------------------------------------------------------- stage 2
@_jit
def _tracks(T: NDArray[np.float64], n: int) -> None:
    """Tracks ``0 .. n-1`` of ``T``: the root into character space (yaw about +Y, then the
    offset), the root joint's exp map turned by the yaw (rounded to float32, as the
    reference stores it)."""
    for t in range(n):
        yaw = T[_T_YAW * _LT + t]
        rx, ry, rz = T[_T_R * _LT + t], T[(_T_R + 1) * _LT + t], T[(_T_R + 2) * _LT + t]
        sy, cy = _sin_cos(yaw)
        T[_T_R * _LT + t] = cy * rx + sy * rz + T[_T_OFF * _LT + t]
        T[(_T_R + 1) * _LT + t] = ry + T[(_T_OFF + 1) * _LT + t]
        T[(_T_R + 2) * _LT + t] = -sy * rx + cy * rz + T[(_T_OFF + 2) * _LT + t]
        qw, qx, qy, qz = _quat_from_expmap(T[_T_E * _LT + t], T[(_T_E + 1) * _LT + t],
                                           T[(_T_E + 2) * _LT + t])  # fmt: skip
        hy, hw = _sin_cos(0.5 * yaw)
        qw, qx, qy, qz = _qmul(hw, 0.0, hy, 0.0, qw, qx, qy, qz)
        ex, ey, ez = _expmap_from_quat(qw, qx, qy, qz)
        T[_T_E * _LT + t] = np.float64(np.float32(ex))
        T[(_T_E + 1) * _LT + t] = np.float64(np.float32(ey))
        T[(_T_E + 2) * _LT + t] = np.float64(np.float32(ez))


# --------------------------------------------------------------------------- stage 3
@_jit
def _fade(pe: NDArray[np.float64], ce: NDArray[np.float64], wj: NDArray[np.float64],
          n: int) -> None:  # fmt: skip
    """Joints ``0 .. n-1`` (flat): slerp from exp maps ``pe (3 n,)`` to ``ce (3 n,)`` by
    ``wj (n,)``; the result, as the exp map nearest ``ce``'s, replaces ``ce``."""
    for k in range(n):
        aw, ax, ay, az = _quat_from_expmap(pe[3 * k], pe[3 * k + 1], pe[3 * k + 2])
        ref0, ref1, ref2 = ce[3 * k], ce[3 * k + 1], ce[3 * k + 2]
        bw, bx, by, bz = _quat_from_expmap(ref0, ref1, ref2)
        w = wj[k]
        d = aw * bw + ax * bx + ay * by + az * bz
        sg = -1.0 if d < 0 else 1.0
        bw, bx, by, bz = bw * sg, bx * sg, by * sg, bz * sg
        d = min(abs(d), 1.0)
        st = math.sqrt((1.0 - d) * (1.0 + d))  # sin(theta), theta = acos(d) in [0, pi/2]
        theta = _atan2_pos(st, d)
        inv = 1.0 / st
        wa = _sin_cos((1.0 - w) * theta)[0] * inv
        wb = _sin_cos(w * theta)[0] * inv
        small = st < 1e-6
        wa = 1.0 - w if small else wa
        wb = w if small else wb
        qw, qx, qy, qz = wa * aw + wb * bw, wa * ax + wb * bx, wa * ay + wb * by, wa * az + wb * bz
        # (unit already: the slerp of unit quaternions; the reference's renormalisation
        # moves it by an ulp.) Its exp map (``_expmap_from_quat``), keeping the angle
        # ``th`` and the axis ``u`` for the nearest equivalent below.
        neg = qw < 0.0
        qw, qx, qy, qz = (-qw if neg else qw), (-qx if neg else qx), (-qy if neg else qy), \
            (-qz if neg else qz)  # fmt: skip
        qw = min(qw, 1.0)
        sx = math.sqrt(qx * qx + qy * qy + qz * qz)
        th = 2.0 * _atan2_pos(sx, qw)
        isx = 1.0 / sx
        kf = th * isx
        kf = 2.0 / max(qw, 1e-12) if sx < 1e-6 else kf
        rx, ry, rz = qx * kf, qy * kf, qz * kf
        # nearest equivalent of r to the incoming clip's exp map
        turn = th > 1e-9
        ux, uy, uz = qx * isx, qy * isx, qz * isx
        dbest = (rx - ref0) ** 2 + (ry - ref1) ** 2 + (rz - ref2) ** 2
        t = th - _TWO_PI
        cx, cy, cz = ux * t, uy * t, uz * t
        dd = (cx - ref0) ** 2 + (cy - ref1) ** 2 + (cz - ref2) ** 2
        better = turn & (dd < dbest)
        rx, ry, rz = (cx if better else rx), (cy if better else ry), (cz if better else rz)
        dbest = dd if better else dbest
        t = th + _TWO_PI
        cx, cy, cz = ux * t, uy * t, uz * t
        dd = (cx - ref0) ** 2 + (cy - ref1) ** 2 + (cz - ref2) ** 2
        better = turn & (dd < dbest)
        ce[3 * k] = cx if better else rx
        ce[3 * k + 1] = cy if better else ry
        ce[3 * k + 2] = cz if better else rz


# --------------------------------------------------------------------------- stage 5
# pi / 2 in three float32 parts (Cephes' DP1..3 times 2): k * part is exact for |k| < 2**15
_PIO2_1F = np.float32(1.5703125)
_PIO2_2F = np.float32(4.837512969970703125e-4)
_PIO2_3F = np.float32(7.54978995489188216e-8)
_TWO_OVER_PI_F = np.float32(_TWO_OVER_PI)


@_inline
def _sin_cos_f32(x: np.float32) -> tuple[np.float32, np.float32]:
    """sin and cos of a float32 ``x`` (|x| up to ~100), branch-free, float32 arithmetic:
    Cody-Waite reduction by pi / 2 in three parts, then Cephes' ``sinf``/``cosf``
    polynomials (within ~2 ulp of float32)."""
    f = np.float32
    k = np.rint(x * _TWO_OVER_PI_F)
    r = ((x - k * _PIO2_1F) - k * _PIO2_2F) - k * _PIO2_3F
    z = r * r
    s = r + r * z * (f(-1.6666654611e-1) + z * (f(8.3321608736e-3) + z * f(-1.9515295891e-4)))
    c = f(1.0) - f(0.5) * z + z * z * (f(4.166664568298827e-2)
                                       + z * (f(-1.388731625493765e-3)
                                              + z * f(2.443315711809948e-5)))  # fmt: skip
    return _quadrant(np.int32(k), s, c)  # type: ignore[arg-type]


@_jit
def _quats(e: NDArray[np.float32], q: NDArray[np.float32]) -> None:
    """Exp maps ``e (3 m,)`` float32 -> quaternions ``q (4 m,)`` float32, flat; float32
    arithmetic (16 lanes of AVX-512; within ~5e-7 of the float64 result, the outputs'
    precision); a loop that vectorizes."""
    f = np.float32
    for k in range(e.size // 3):
        rx, ry, rz = e[3 * k], e[3 * k + 1], e[3 * k + 2]
        t2 = rx * rx + ry * ry + rz * rz
        th = f(math.sqrt(t2))
        sn, cs = _sin_cos_f32(f(0.5) * th)
        g = sn / th
        g = f(0.5) - t2 / f(48.0) if th < f(1e-3) else g
        q[4 * k] = cs
        q[4 * k + 1] = rx * g
        q[4 * k + 2] = ry * g
        q[4 * k + 3] = rz * g


# --------------------------------------------------------------------------- stage 6
# S: rows of the leg stage, stride BLOCK. Legs l = 0, 1; joints k = hip, knee, ankle.
_B = BLOCK + 8  # row stride: 64 bytes off a multiple of 4 KiB (no cache-set conflicts)
_S_Q0 = 0  # 4: the root joint's local (= global) rotation
_S_LQ = 4  # 24, l*12 + k*4 + c: leg local rotations (the IK's result replaces them)
_S_RT = 28  # 3: the root position (character space; the pelvis drop applies)
_S_LOCK = 31  # 6, l*3 + c: planted ankle targets
_S_LOCKED = 37  # 2: 1.0 where locked
_S_WGT = 39  # 2: IK weights
_S_LAST = 41  # 6: the ankles of the last output
_S_CON = 47  # 2: 1.0 where the foot touches the ground
_S_HEAD = 49  # 1: scene heading
_S_POS = 50  # 3: scene position
_S_LP = 53  # 18, l*9 + k*3 + c: joint positions
_S_LG = 71  # 24, l*12 + k*4 + c: joint global rotations
_S_ANYW = 95  # 1: 1.0 where any leg has a weight (the legs are solved)
_S_ANK = 96  # 6: the ankles shown (f_last)
_S_YAW = 102  # 1: character-space root heading
_S_OROOT = 103  # 3: scene root position
_S_OQ0 = 106  # 4: scene root rotation
_S_OFEET = 110  # 6: scene ankle positions
_S_OEXP = 116  # 18, l*9 + k*3 + c: leg exp maps
_S_ROWS = 134


@_inline
def _fk_joint(
    S: NDArray[np.float64], i: int, jk: int, pw: float, px: float, py: float, pz: float,
    ox: float, oy: float, oz: float, vx: float, vy: float, vz: float,
) -> tuple[float, float, float, float, float, float, float]:  # fmt: skip
    """One joint ``jk = leg * 3 + k`` of a leg's forward kinematics, block row ``i``:
    from its parent's global rotation ``p`` and position ``o`` and its offset ``v``, its
    position and global rotation (into rows ``_S_LP``/``_S_LG``, and returned)."""
    vx, vy, vz = _qrot(pw, px, py, pz, vx, vy, vz)
    ox, oy, oz = ox + vx, oy + vy, oz + vz
    r = _S_LP + jk * 3
    S[r * _B + i], S[(r + 1) * _B + i], S[(r + 2) * _B + i] = ox, oy, oz
    r = _S_LQ + jk * 4
    pw, px, py, pz = _qmul(pw, px, py, pz, S[r * _B + i], S[(r + 1) * _B + i],
                           S[(r + 2) * _B + i], S[(r + 3) * _B + i])  # fmt: skip
    r = _S_LG + jk * 4
    S[r * _B + i], S[(r + 1) * _B + i], S[(r + 2) * _B + i], S[(r + 3) * _B + i] = \
        pw, px, py, pz  # fmt: skip
    return pw, px, py, pz, ox, oy, oz


@_inline
def _plant_leg(S: NDArray[np.float64], i: int, leg: int, relock: float, ramp: float,
               max_reach: float) -> tuple[float, float]:  # fmt: skip
    """Foot planting of one leg: lock, weight; returns (weight, the pelvis drop it needs)."""
    a = _S_LP + leg * 9 + 6
    ax, ay, az = S[a * _B + i], S[(a + 1) * _B + i], S[(a + 2) * _B + i]
    lk = _S_LOCK + leg * 3
    lx, ly, lz = S[lk * _B + i], S[(lk + 1) * _B + i], S[(lk + 2) * _B + i]
    dx, dy, dz = ax - lx, ay - ly, az - lz
    stray = math.sqrt(dx * dx + dy * dy + dz * dz) > relock
    contact = S[(_S_CON + leg) * _B + i] > 0.5
    new = contact & ((S[(_S_LOCKED + leg) * _B + i] < 0.5) | stray)
    la = _S_LAST + leg * 3
    lx = S[la * _B + i] if new else lx
    ly = S[(la + 1) * _B + i] if new else ly
    lz = S[(la + 2) * _B + i] if new else lz
    S[lk * _B + i], S[(lk + 1) * _B + i], S[(lk + 2) * _B + i] = lx, ly, lz
    S[(_S_LOCKED + leg) * _B + i] = S[(_S_CON + leg) * _B + i]
    w0 = S[(_S_WGT + leg) * _B + i]
    wl = w0 + (ramp if contact else -ramp)
    wl = min(max(wl, 0.0), 1.0)
    if new and w0 > 0.0:  # planted again while being released: it stays where it is
        wl = 1.0
    S[(_S_WGT + leg) * _B + i] = wl
    # the ankle shown when the legs are not solved
    S[(_S_ANK + leg * 3) * _B + i] = ax
    S[(_S_ANK + leg * 3 + 1) * _B + i] = ay
    S[(_S_ANK + leg * 3 + 2) * _B + i] = az
    # pelvis drop where the planted foot would need a (nearly) straight leg
    h, kn = _S_LP + leg * 9, _S_LP + leg * 9 + 3
    hx, hy, hz = S[h * _B + i], S[(h + 1) * _B + i], S[(h + 2) * _B + i]
    kx, ky, kz = S[kn * _B + i], S[(kn + 1) * _B + i], S[(kn + 2) * _B + i]
    tx, ty, tz = ax + wl * (lx - ax), ay + wl * (ly - ay), az + wl * (lz - az)
    l1 = math.sqrt((kx - hx) ** 2 + (ky - hy) ** 2 + (kz - hz) ** 2)
    l2 = math.sqrt((ax - kx) ** 2 + (ay - ky) ** 2 + (az - kz) ** 2)
    reach = max_reach * (l1 + l2)
    dx, dy, dz = tx - hx, ty - hy, tz - hz
    need = -dy - math.sqrt(max(reach * reach - (dx * dx + dz * dz), 0.0))
    return wl, need


@_jit
def _legs_fk_plant(S: NDArray[np.float64], n: int, P: NDArray[np.float64]) -> None:
    """Rows ``0 .. n-1`` of ``S``: leg forward kinematics, locks, weights, pelvis drop."""
    relock, ramp, max_reach = P[_P_RELOCK], P[_P_RAMP], P[_P_MAX_REACH]
    o = _P_OFF
    h0x, h0y, h0z, k0x, k0y, k0z, a0x, a0y, a0z = P[o], P[o + 1], P[o + 2], P[o + 3], \
        P[o + 4], P[o + 5], P[o + 6], P[o + 7], P[o + 8]  # fmt: skip
    o = _P_OFF + 9
    h1x, h1y, h1z, k1x, k1y, k1z, a1x, a1y, a1z = P[o], P[o + 1], P[o + 2], P[o + 3], \
        P[o + 4], P[o + 5], P[o + 6], P[o + 7], P[o + 8]  # fmt: skip
    for i in range(n):
        w, x, y, z = S[_S_Q0 * _B + i], S[(_S_Q0 + 1) * _B + i], S[(_S_Q0 + 2) * _B + i], \
            S[(_S_Q0 + 3) * _B + i]  # fmt: skip
        rx, ry, rz = S[_S_RT * _B + i], S[(_S_RT + 1) * _B + i], S[(_S_RT + 2) * _B + i]
        g = _fk_joint(S, i, 0, w, x, y, z, rx, ry, rz, h0x, h0y, h0z)
        g = _fk_joint(S, i, 1, g[0], g[1], g[2], g[3], g[4], g[5], g[6], k0x, k0y, k0z)
        g = _fk_joint(S, i, 2, g[0], g[1], g[2], g[3], g[4], g[5], g[6], a0x, a0y, a0z)
        g = _fk_joint(S, i, 3, w, x, y, z, rx, ry, rz, h1x, h1y, h1z)
        g = _fk_joint(S, i, 4, g[0], g[1], g[2], g[3], g[4], g[5], g[6], k1x, k1y, k1z)
        g = _fk_joint(S, i, 5, g[0], g[1], g[2], g[3], g[4], g[5], g[6], a1x, a1y, a1z)
        w0, need0 = _plant_leg(S, i, 0, relock, ramp, max_reach)
        w1, need1 = _plant_leg(S, i, 1, relock, ramp, max_reach)
        anyw = (w0 > 0) | (w1 > 0)
        S[_S_ANYW * _B + i] = 1.0 if anyw else 0.0
        drop = max(max(need0, need1), 0.0)
        drop = drop if anyw else 0.0
        S[(_S_RT + 1) * _B + i] -= drop
        S[(_S_LP + 1) * _B + i] -= drop
        S[(_S_LP + 4) * _B + i] -= drop
        S[(_S_LP + 7) * _B + i] -= drop
        S[(_S_LP + 10) * _B + i] -= drop
        S[(_S_LP + 13) * _B + i] -= drop
        S[(_S_LP + 16) * _B + i] -= drop


@_inline
def _ik_leg(S: NDArray[np.float64], i: int, leg: int, soft_reach: float,
            pole_forward: float) -> None:  # fmt: skip
    """Two-joint IK of one leg of block row ``i`` (``ik.solve_legs``), where the legs are
    solved: new local rotations into rows ``_S_LQ``, the new ankle into ``_S_ANK``."""
    eps = 1e-6
    p = _S_LP + leg * 9
    ax, ay, az = S[p * _B + i], S[(p + 1) * _B + i], S[(p + 2) * _B + i]
    bx, by, bz = S[(p + 3) * _B + i], S[(p + 4) * _B + i], S[(p + 5) * _B + i]
    cx, cy, cz = S[(p + 6) * _B + i], S[(p + 7) * _B + i], S[(p + 8) * _B + i]
    lk = _S_LOCK + leg * 3
    wl = S[(_S_WGT + leg) * _B + i]
    tx = cx + wl * (S[lk * _B + i] - cx)
    ty = cy + wl * (S[(lk + 1) * _B + i] - cy)
    tz = cz + wl * (S[(lk + 2) * _B + i] - cz)
    abx, aby, abz = bx - ax, by - ay, bz - az
    cbx, cby, cbz = cx - bx, cy - by, cz - bz
    lab = math.sqrt(abx * abx + aby * aby + abz * abz)
    lcb = math.sqrt(cbx * cbx + cby * cby + cbz * cbz)
    reach = lab + lcb
    dvx, dvy, dvz = tx - ax, ty - ay, tz - az
    d = max(math.sqrt(dvx * dvx + dvy * dvy + dvz * dvz), eps)
    soft = soft_reach * reach
    span = max(reach - soft, eps)
    lat = soft + span * (1.0 - _exp_neg(-(d - soft) / span))
    lat = lat if d > soft else d
    lat = min(max(lat, abs(lab - lcb) + eps), reach - eps)
    inv_d = 1.0 / d
    dhx, dhy, dhz = dvx * inv_d, dvy * inv_d, dvz * inv_d
    ca = min(max((lab * lab + lat * lat - lcb * lcb) / (2.0 * lab * lat), -1.0), 1.0)
    sa = math.sqrt(1.0 - ca * ca)
    # pole: the animated knee's offset from the hip-target line, reflected forward
    g = _S_LG + leg * 12
    g0w, g0x, g0y, g0z = S[g * _B + i], S[(g + 1) * _B + i], S[(g + 2) * _B + i], \
        S[(g + 3) * _B + i]  # fmt: skip
    fx, fy, fz = _qrot(g0w, g0x, g0y, g0z, 0.0, 0.0, 1.0)
    k = fx * dhx + fy * dhy + fz * dhz
    fx, fy, fz = fx - k * dhx, fy - k * dhy, fz - k * dhz
    n = 1.0 / max(math.sqrt(fx * fx + fy * fy + fz * fz), 1e-12)
    fx, fy, fz = fx * n, fy * n, fz * n
    k = abx * dhx + aby * dhy + abz * dhz
    ox, oy, oz = abx - k * dhx, aby - k * dhy, abz - k * dhz
    back = ox * fx + oy * fy + oz * fz
    back = 2.0 * back if back < 0 else 0.0
    ox, oy, oz = ox - back * fx, oy - back * fy, oz - back * fz
    px = ox + pole_forward * lab * fx
    py = oy + pole_forward * lab * fy
    pz = oz + pole_forward * lab * fz
    n = 1.0 / max(math.sqrt(px * px + py * py + pz * pz), 1e-12)
    px, py, pz = px * n, py * n, pz * n
    bnx = ax + lab * (ca * dhx + sa * px)
    bny = ay + lab * (ca * dhy + sa * py)
    bnz = az + lab * (ca * dhz + sa * pz)
    cnx, cny, cnz = ax + lat * dhx, ay + lat * dhy, az + lat * dhz
    # Both bones keep their lengths: the arcs' vectors are normalised by them.
    ia, ic = 1.0 / max(lab, 1e-12), 1.0 / max(lcb, 1e-12)
    hw, hx, hy, hz = _arc(abx, aby, abz, bnx - ax, bny - ay, bnz - az, ia, ia)
    vx, vy, vz = _qrot(hw, hx, hy, hz, cbx, cby, cbz)
    kw, kx, ky, kz = _arc(vx, vy, vz, cnx - bnx, cny - bny, cnz - bnz, ic, ic)
    # new globals: hip = q_hip * a_g; knee = q_knee * (q_hip * b_g)
    hgw, hgx, hgy, hgz = _qmul(hw, hx, hy, hz, g0w, g0x, g0y, g0z)
    tw, tx_, ty_, tz_ = _qmul(hw, hx, hy, hz, S[(g + 4) * _B + i], S[(g + 5) * _B + i],
                              S[(g + 6) * _B + i], S[(g + 7) * _B + i])  # fmt: skip
    kgw, kgx, kgy, kgz = _qmul(kw, kx, ky, kz, tw, tx_, ty_, tz_)
    rw, rx, ry, rz = S[_S_Q0 * _B + i], S[(_S_Q0 + 1) * _B + i], S[(_S_Q0 + 2) * _B + i], \
        S[(_S_Q0 + 3) * _B + i]  # fmt: skip
    solve = S[_S_ANYW * _B + i] > 0.5
    q = _S_LQ + leg * 12
    a0, a1, a2, a3 = _qmul(rw, -rx, -ry, -rz, hgw, hgx, hgy, hgz)
    S[q * _B + i] = a0 if solve else S[q * _B + i]
    S[(q + 1) * _B + i] = a1 if solve else S[(q + 1) * _B + i]
    S[(q + 2) * _B + i] = a2 if solve else S[(q + 2) * _B + i]
    S[(q + 3) * _B + i] = a3 if solve else S[(q + 3) * _B + i]
    a0, a1, a2, a3 = _qmul(hgw, -hgx, -hgy, -hgz, kgw, kgx, kgy, kgz)
    S[(q + 4) * _B + i] = a0 if solve else S[(q + 4) * _B + i]
    S[(q + 5) * _B + i] = a1 if solve else S[(q + 5) * _B + i]
    S[(q + 6) * _B + i] = a2 if solve else S[(q + 6) * _B + i]
    S[(q + 7) * _B + i] = a3 if solve else S[(q + 7) * _B + i]
    a0, a1, a2, a3 = _qmul(kgw, -kgx, -kgy, -kgz, S[(g + 8) * _B + i], S[(g + 9) * _B + i],
                           S[(g + 10) * _B + i], S[(g + 11) * _B + i])  # fmt: skip
    S[(q + 8) * _B + i] = a0 if solve else S[(q + 8) * _B + i]
    S[(q + 9) * _B + i] = a1 if solve else S[(q + 9) * _B + i]
    S[(q + 10) * _B + i] = a2 if solve else S[(q + 10) * _B + i]
    S[(q + 11) * _B + i] = a3 if solve else S[(q + 11) * _B + i]
    an = _S_ANK + leg * 3
    S[an * _B + i] = cnx if solve else S[an * _B + i]
    S[(an + 1) * _B + i] = cny if solve else S[(an + 1) * _B + i]
    S[(an + 2) * _B + i] = cnz if solve else S[(an + 2) * _B + i]


@_jit
def _legs_ik(S: NDArray[np.float64], n: int, P: NDArray[np.float64]) -> None:
    """Rows ``0 .. n-1`` of ``S``: two-joint IK of both legs where the legs are solved."""
    soft_reach, pole_forward = P[_P_SOFT_REACH], P[_P_POLE_FORWARD]
    for i in range(n):
        _ik_leg(S, i, 0, soft_reach, pole_forward)
        _ik_leg(S, i, 1, soft_reach, pole_forward)


@_jit
def _legs_out(S: NDArray[np.float64], n: int) -> None:
    """Rows ``0 .. n-1`` of ``S``: root heading, the scene placement, leg exp maps."""
    for i in range(n):
        w0, x0, y0, z0 = S[_S_Q0 * _B + i], S[(_S_Q0 + 1) * _B + i], \
            S[(_S_Q0 + 2) * _B + i], S[(_S_Q0 + 3) * _B + i]  # fmt: skip
        fx, _, fz = _qrot(w0, x0, y0, z0, 0.0, 0.0, 1.0)
        S[_S_YAW * _B + i] = _atan2(fx, fz)
        h = S[_S_HEAD * _B + i]
        px, py, pz = S[_S_POS * _B + i], S[(_S_POS + 1) * _B + i], S[(_S_POS + 2) * _B + i]
        sh, ch = _sin_cos(h)
        rx, ry, rz = S[_S_RT * _B + i], S[(_S_RT + 1) * _B + i], S[(_S_RT + 2) * _B + i]
        S[_S_OROOT * _B + i] = ch * rx + sh * rz + px
        S[(_S_OROOT + 1) * _B + i] = ry + py
        S[(_S_OROOT + 2) * _B + i] = -sh * rx + ch * rz + pz
        hy, hw = _sin_cos(0.5 * h)
        a0, a1, a2, a3 = _qmul(hw, 0.0, hy, 0.0, w0, x0, y0, z0)
        S[_S_OQ0 * _B + i], S[(_S_OQ0 + 1) * _B + i] = a0, a1
        S[(_S_OQ0 + 2) * _B + i], S[(_S_OQ0 + 3) * _B + i] = a2, a3
        _foot_out(S, i, 0, ch, sh, px, py, pz)
        _foot_out(S, i, 1, ch, sh, px, py, pz)
        _leg_exp(S, i, 0)
        _leg_exp(S, i, 1)
        _leg_exp(S, i, 2)
        _leg_exp(S, i, 3)
        _leg_exp(S, i, 4)
        _leg_exp(S, i, 5)


@_inline
def _foot_out(S: NDArray[np.float64], i: int, leg: int, ch: float, sh: float, px: float,
              py: float, pz: float) -> None:  # fmt: skip
    """Scene position of one ankle of block row ``i`` (heading cos/sin, position)."""
    a = _S_ANK + 3 * leg
    ax, ay, az = S[a * _B + i], S[(a + 1) * _B + i], S[(a + 2) * _B + i]
    o = _S_OFEET + 3 * leg
    S[o * _B + i] = ch * ax + sh * az + px
    S[(o + 1) * _B + i] = ay + py
    S[(o + 2) * _B + i] = -sh * ax + ch * az + pz


@_inline
def _leg_exp(S: NDArray[np.float64], i: int, r: int) -> None:
    """Exp map of leg joint ``r = leg * 3 + k`` of block row ``i``."""
    q = _S_LQ + 4 * r
    ex, ey, ez = _expmap_from_quat(S[q * _B + i], S[(q + 1) * _B + i], S[(q + 2) * _B + i],
                                   S[(q + 3) * _B + i])  # fmt: skip
    o = _S_OEXP + 3 * r
    S[o * _B + i], S[(o + 1) * _B + i], S[(o + 2) * _B + i] = ex, ey, ez


# P: the model constants, passed at every call (see the module docstring)
_P_SOFT_REACH, _P_POLE_FORWARD, _P_MAX_REACH, _P_RELOCK, _P_RAMP, _P_OFF = 0, 1, 2, 3, 4, 5
_P_SIZE = 5 + 18


# --------------------------------------------------------------------------- q16 words
_Q16_SCALE_F64 = float(np.float32(16383 * math.sqrt(2.0)))  # posecast_protocol.quaternions


@nb.njit(cache=True, nogil=True, error_model="numpy")  # no fastmath: exact float32 rounding
def _pack_q16(q: NDArray[np.float32], o: NDArray[np.uint16], r0: int, r1: int) -> None:
    """Smallest-three words (protocol SPEC 4.3) of rows ``r0 .. r1-1`` of the unit
    quaternions ``q (n, 4 J)`` float32 w, x, y, z into ``o (n, 3 J)``: bit for bit the
    words of ``posecast_protocol.quaternions.pack_wxyz``. The largest magnitude (ties to
    the lowest index of x, y, z, w) is dropped, the sign making it positive applied to the
    other three, each stored as ``2 rint(v * 16383 sqrt 2) + 32768`` (float32 arithmetic)
    plus the index bits (bit 0 of i in word 0, bit 1 in word 1)."""
    s_pos = np.float32(_Q16_SCALE_F64)
    s_neg = np.float32(-_Q16_SCALE_F64)
    two, off, one, zero = np.float32(2.0), np.float32(32768.0), np.float32(1.0), np.float32(0.0)
    for r in range(r0, r1):
        for k in range(q.shape[1] // 4):
            w, x, y, z = q[r, 4 * k], q[r, 4 * k + 1], q[r, 4 * k + 2], q[r, 4 * k + 3]
            ax, ay, az, aw = abs(x), abs(y), abs(z), abs(w)
            hi01 = ay > ax
            hi23 = aw > az
            top = max(az, aw) > max(ax, ay)
            b0 = hi23 if top else hi01
            big = (w if hi23 else z) if top else (y if hi01 else x)
            s = s_neg if math.copysign(one, big) < zero else s_pos
            # kept components: (y|x) where i == 0, (z|y) where i < 2, (w|z) where i < 3
            u0 = x if (b0 | top) else y
            u1 = y if top else z
            u2 = z if (b0 & top) else w
            o[r, 3 * k] = np.uint16(two * np.rint(u0 * s) + off + (one if b0 else zero))
            o[r, 3 * k + 1] = np.uint16(two * np.rint(u1 * s) + off + (one if top else zero))
            o[r, 3 * k + 2] = np.uint16(two * np.rint(u2 * s) + off)


def pack_q16(q: NDArray[Any]) -> NDArray[np.uint16]:
    """``(n, J, 4)`` w, x, y, z unit quaternions (cast to float32) -> ``(n, J, 3)`` uint16
    q16 words, as the pose kernel writes them into ``Output.q16``."""
    f = np.ascontiguousarray(q, np.float32)
    n, j = f.shape[0], f.shape[1]
    out = np.empty((n, j, 3), np.uint16)
    _pack_q16(f.reshape(n, 4 * j), out.reshape(n, 3 * j), 0, n)
    return out


# --------------------------------------------------------------------------- the chunk
@_jit
def _pose_chunk(
    # database (expmap (F, 3J))
    expmap: NDArray[np.float32], root_pos: NDArray[np.float32], contacts: NDArray[np.bool_],
    clip_start: NDArray[np.int64], clip_stop: NDArray[np.int64],
    # tracks
    c_clip: NDArray[np.int64], c_pos0: NDArray[np.float64], c_t0: NDArray[np.int64],
    c_rate: NDArray[np.float64], c_yaw: NDArray[np.float64], c_off: NDArray[np.float64],
    c_sway: NDArray[np.float64],
    p_clip: NDArray[np.int64], p_pos0: NDArray[np.float64], p_t0: NDArray[np.int64],
    p_rate: NDArray[np.float64], p_yaw: NDArray[np.float64], p_off: NDArray[np.float64],
    p_sway: NDArray[np.float64],
    blend_start: NDArray[np.int64], blend_ticks: NDArray[np.int64],
    heading: NDArray[np.float64], position: NDArray[np.float64], pose_ref: NDArray[np.float32],
    # feet
    f_lock: NDArray[np.float64], f_locked: NDArray[np.bool_], f_weight: NDArray[np.float64],
    f_last: NDArray[np.float64], f_yaw: NDArray[np.float64],
    # this tick; ov_exp (M, 3J)
    slots: NDArray[np.int64], tick: int, delta: NDArray[np.float32],
    ov_row: NDArray[np.int64], ov_exp: NDArray[np.float32], ov_w: NDArray[np.float32],
    # model constants and leg joints
    P: NDArray[np.float64], legs: NDArray[np.int64],
    # outputs (o_rot (n, 4J), o_exp (n, 3J), o_q16 (n, 3J))
    o_root: NDArray[np.float32], o_rot: NDArray[np.float32], o_exp: NDArray[np.float32],
    o_feet: NDArray[np.float32], o_q16: NDArray[np.uint16],
    # scratch (see _scratch)
    T: NDArray[np.float64], PE: NDArray[np.float64], CE: NDArray[np.float64],
    WJ: NDArray[np.float64], FI: NDArray[np.int64], FW: NDArray[np.float64],
    CON: NDArray[np.bool_],
    S: NDArray[np.float64],
) -> None:  # fmt: skip
    m = slots.size
    nj = expmap.shape[1] // 3
    ne = 3 * nj
    # 1. sample the tracks into the exp map outputs; list the cross-fading characters
    nf = 0
    for i in range(m):
        s = slots[i]
        c0, c1 = _sample_track(expmap, root_pos, contacts, clip_start, clip_stop, c_clip[s],
                               c_pos0[s], c_t0[s], c_rate[s], c_sway[s], tick, pose_ref, s,
                               o_exp[i], 0, T, i)  # fmt: skip
        T[_T_YAW * _LT + i] = c_yaw[s]
        for c in range(3):
            T[(_T_OFF + c) * _LT + i] = c_off[s, c]
        prog = (tick - blend_start[s]) / max(blend_ticks[s], 1)
        if prog < 1.0:
            t = m + nf
            p0, p1 = _sample_track(expmap, root_pos, contacts, clip_start, clip_stop,
                                   p_clip[s], p_pos0[s], p_t0[s], p_rate[s], p_sway[s], tick,
                                   pose_ref, s, PE, nf * ne, T, t)  # fmt: skip
            T[_T_YAW * _LT + t] = p_yaw[s]
            for c in range(3):
                T[(_T_OFF + c) * _LT + t] = p_off[s, c]
            x = min(max(prog, 0.0), 1.0)
            FW[nf] = x * x * (3.0 - 2.0 * x)
            FI[nf] = i
            nf += 1
            c0, c1 = c0 and p0, c1 and p1
        CON[i, 0], CON[i, 1] = c0, c1
    # 2. tracks into character space
    _tracks(T, m + nf)
    for i in range(m):
        for c in range(3):
            o_exp[i, c] = T[(_T_E + c) * _LT + i]
    for f in range(nf):
        i, w, t = FI[f], FW[f], m + f
        for c in range(3):
            PE[f * ne + c] = T[(_T_E + c) * _LT + t]
            r = T[(_T_R + c) * _LT + t]
            T[(_T_R + c) * _LT + i] = r + w * (T[(_T_R + c) * _LT + i] - r)
        wf = np.float64(np.float32(w))  # the reference fades in float32
        for j in range(nj):
            WJ[f * nj + j] = wf
        for k in range(ne):
            CE[f * ne + k] = o_exp[i, k]
    # 3. cross-fades
    if nf:
        _fade(PE, CE, WJ, nf * nj)
        for f in range(nf):
            i = FI[f]
            for k in range(ne):
                o_exp[i, k] = CE[f * ne + k]
    # 4. offsets and noise, the gesture overlay
    for i in range(m):
        for c in range(3):
            T[(_T_R + c) * _LT + i] += delta[i, c]
        r = ov_row[i]
        if r < 0:
            for k in range(ne):
                o_exp[i, k] += delta[i, 3 + k]
        else:
            for j in range(nj):
                wj = ov_w[r, j]
                for c in range(3):
                    k = 3 * j + c
                    x = o_exp[i, k] + delta[i, 3 + k]
                    o_exp[i, k] = x + wj * (ov_exp[r, k] - x)
    # 5. exp maps -> quaternions
    _quats(o_exp.reshape(m * ne), o_rot.reshape(m * 4 * nj))
    # 6. legs, feet, the scene, block by block
    for b0 in range(0, m, BLOCK):
        n = min(BLOCK, m - b0)
        for i in range(n):
            ii = b0 + i
            s = slots[ii]
            for c in range(4):
                S[(_S_Q0 + c) * _B + i] = o_rot[ii, c]
            for leg in range(2):
                for k in range(3):
                    jq = 4 * legs[leg, k]
                    for c in range(4):
                        S[(_S_LQ + 12 * leg + 4 * k + c) * _B + i] = o_rot[ii, jq + c]
                for c in range(3):
                    S[(_S_LOCK + 3 * leg + c) * _B + i] = f_lock[s, leg, c]
                    S[(_S_LAST + 3 * leg + c) * _B + i] = f_last[s, leg, c]
                S[(_S_LOCKED + leg) * _B + i] = 1.0 if f_locked[s, leg] else 0.0
                S[(_S_WGT + leg) * _B + i] = f_weight[s, leg]
                S[(_S_CON + leg) * _B + i] = 1.0 if CON[ii, leg] else 0.0
            for c in range(3):
                S[(_S_RT + c) * _B + i] = T[(_T_R + c) * _LT + ii]
                S[(_S_POS + c) * _B + i] = position[s, c]
            S[_S_HEAD * _B + i] = heading[s]
        _legs_fk_plant(S, n, P)
        _legs_ik(S, n, P)
        _legs_out(S, n)
        for i in range(n):
            ii = b0 + i
            s = slots[ii]
            for c in range(4):
                o_rot[ii, c] = S[(_S_OQ0 + c) * _B + i]
            for leg in range(2):
                for k in range(3):
                    jq = 4 * legs[leg, k]
                    for c in range(4):
                        o_rot[ii, jq + c] = S[(_S_LQ + 12 * leg + 4 * k + c) * _B + i]
                    je = 3 * legs[leg, k]
                    for c in range(3):
                        o_exp[ii, je + c] = S[(_S_OEXP + 9 * leg + 3 * k + c) * _B + i]
                for c in range(3):
                    f_lock[s, leg, c] = S[(_S_LOCK + 3 * leg + c) * _B + i]
                    f_last[s, leg, c] = S[(_S_ANK + 3 * leg + c) * _B + i]
                    o_feet[ii, leg, c] = S[(_S_OFEET + 3 * leg + c) * _B + i]
                f_locked[s, leg] = S[(_S_LOCKED + leg) * _B + i] > 0.5
                f_weight[s, leg] = S[(_S_WGT + leg) * _B + i]
            for c in range(3):
                o_root[ii, c] = S[(_S_OROOT + c) * _B + i]
            f_yaw[s] = S[_S_YAW * _B + i]
        _pack_q16(o_rot, o_q16, b0, b0 + n)


# --------------------------------------------------------------------------- noise
# The noise: numba-level inlining (not only LLVM's), so that the loop vectorizes as one
# body; no fast-math flags: no fused multiply-adds, the reference's roundings exactly.
_inline_ir = nb.njit(cache=True, nogil=True, error_model="numpy", inline="always")
_jit_exact = nb.njit(cache=True, nogil=True, error_model="numpy")


@_inline_ir
def _gradient(i: int) -> float:
    """``noise._hash_gradient`` of one lattice point (splitmix64 finaliser; the top 53
    bits are exact as an int64, whose conversion vectorizes)."""
    z = np.uint64(i) + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return np.float64(np.int64(z >> np.uint64(11))) * (2.0 / 2.0**53) - 1.0


@_inline_ir
def _perlin(x: float) -> float:
    i0 = math.floor(x)
    f = x - i0
    i = np.int64(i0)
    fade = f * f * f * (f * (f * 6.0 - 15.0) + 10.0)
    g0, g1 = _gradient(i), _gradient(i + 1)  # type: ignore[arg-type]
    return (1.0 - fade) * (g0 * f) + fade * (g1 * (f - 1.0))


@_jit_exact
def _noise(
    t: float, freq: NDArray[np.float32], speed: NDArray[np.float64],
    phase: NDArray[np.float64], amp: NDArray[np.float64], out: NDArray[np.float32],
    X: NDArray[np.float64],
) -> None:  # fmt: skip
    """``out (n, K)``: two octaves of Perlin noise per character and component (see
    ``noise.fractal1d``): ``t * freq * speed`` into the scratch ``X (>= n K,)``, then one
    flat loop over every (character, component) that vectorizes (the hash is 64-bit
    integer arithmetic: AVX-512's ``vpmullq``). Bit for bit the numpy reference's values."""
    n, kn = out.shape
    of = out.ravel()
    pf = phase.ravel()
    af = amp.ravel()
    for i in range(n):
        for k in range(kn):
            X[i * kn + k] = t * np.float64(freq[k]) * speed[i]
    for m in range(n * kn):
        x = X[m] + pf[m]
        v = _perlin(x) + 0.5 * _perlin(x * 2.0 + 1013.0)
        of[m] = v * af[m]


def noise_coefficients(
    t: float,
    freq: NDArray[Any],
    speed: NDArray[np.float64],
    phase: NDArray[np.float64],
    amp: NDArray[np.float64],
    out: NDArray[np.float32],
) -> None:
    """``kernels.noise_coefficients``, compiled."""
    if out.size == 0:
        return
    x = getattr(_local, "noise", None)
    if x is None or x.size < out.size:
        x = _local.noise = np.empty(max(out.size, ROWS * out.shape[1]))
    o = out if out.flags.c_contiguous else np.empty(out.shape, np.float32)
    _noise(float(t), np.ascontiguousarray(freq, np.float32), np.ascontiguousarray(speed),
           np.ascontiguousarray(phase), np.ascontiguousarray(amp), o, x)  # fmt: skip
    if o is not out:
        out[...] = o


# --------------------------------------------------------------------------- entry point
def model_constants(dt: float) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """The constants the compiled pipeline reads, as they are now: ``P (_P_SIZE,)``
    float64 (soft reach, pole lean, maximum reach, relock distance in metres, the IK weight
    step of a tick of ``dt`` seconds, then the leg offsets ``(2, 3, 3)`` in metres) and
    the leg joints ``(2, 3)`` int64."""
    p = np.empty(_P_SIZE)
    p[_P_SOFT_REACH] = _ik.SOFT_REACH
    p[_P_POLE_FORWARD] = _ik.POLE_FORWARD
    p[_P_MAX_REACH] = K.MAX_REACH
    p[_P_RELOCK] = K.RELOCK_DISTANCE
    p[_P_RAMP] = dt / K.IK_RAMP
    p[_P_OFF:] = np.asarray(_ik._OFF, np.float64).reshape(-1)
    return p, np.ascontiguousarray(_ik.LEG_JOINTS, np.int64)


def _flat(a: NDArray[Any]) -> NDArray[Any]:
    """A view of ``a (n, ...)`` as ``(n, -1)``; never a copy (raises if one is needed)."""
    v = a.view()
    v.shape = (a.shape[0], -1)
    return v


def pose_chunk(
    st: K.State,
    fr: K.Frames,
    slots: NDArray[np.int64],
    tick: int,
    dt: float,
    delta: NDArray[np.float32],
    ov: K.OverlayRows | None,
    out: K.Output,
) -> None:
    """``kernels.pose_chunk``, compiled (same arguments, same results within float32)."""
    n = slots.size
    if n == 0:
        return
    if ov is None:
        row, g, w = _NO_ROW, _NO_EXP, _NO_W
    else:
        row, g, w = ov.row, _flat(ov.expmap), ov.weight
    c, p, f = st.cur, st.prev, st.feet
    consts, legs = model_constants(float(dt))
    delta = np.ascontiguousarray(delta, np.float32)
    expmap = _flat(fr.expmap)
    o_rot, o_exp = _flat(out.rotations), _flat(out.expmap)
    o_q16 = _flat(out.q16) if out.q16 is not None else _no_q16(n)
    scratch = _scratch(expmap.shape[1] // 3)
    for a in range(0, n, ROWS):
        b = min(a + ROWS, n)
        _pose_chunk(
            expmap, fr.root_pos, fr.contacts, fr.clip_start, fr.clip_stop,
            c.clip, c.pos0, c.t0, c.rate, c.yaw, c.off, c.sway,
            p.clip, p.pos0, p.t0, p.rate, p.yaw, p.off, p.sway,
            st.blend_start, st.blend_ticks, st.heading, st.position, _flat(st.pose_ref),
            f.lock, f.locked, f.weight, f.last, f.last_root_yaw,
            slots[a:b], int(tick), delta[a:b], _NO_ROW[: b - a] if ov is None else row[a:b],
            g, w, consts, legs,
            out.root_pos[a:b], o_rot[a:b], o_exp[a:b], out.feet[a:b], o_q16[a:b], *scratch,
        )  # fmt: skip


_local = threading.local()


def _scratch(nj: int) -> tuple[NDArray[Any], ...]:
    """Per-thread scratch arrays for ``ROWS`` characters of ``nj`` joints, kept between
    calls (no allocation, no page faults in the tick)."""
    buf = getattr(_local, "buf", None)
    if buf is None or buf[1].size != ROWS * 3 * nj:
        ne = 3 * nj
        buf = (
            np.zeros(_T_ROWS * _LT), np.zeros(ROWS * ne), np.zeros(ROWS * ne), np.zeros(ROWS * nj),
            np.zeros(ROWS, np.int64), np.zeros(ROWS), np.zeros((ROWS, 2), np.bool_),
            np.zeros(_S_ROWS * _B),
        )  # fmt: skip
        _local.buf = buf
    return buf


def _no_q16(n: int) -> NDArray[np.uint16]:
    """Scratch q16 words of ``n`` rows (an ``Output`` without ``q16``)."""
    buf = getattr(_local, "q16", None)
    if buf is None or buf.shape[0] < n:
        buf = _local.q16 = np.empty((max(n, ROWS), 3 * NUM_JOINTS), np.uint16)
    return buf[:n]


_NO_ROW = np.full(ROWS, -1, np.int64)
_NO_EXP = np.zeros((1, 3 * NUM_JOINTS), np.float32)
_NO_W = np.zeros((1, NUM_JOINTS), np.float32)


def _warm_up() -> None:
    """Compile (or load from numba's cache) every kernel for the argument types the crowd
    passes, on a one-character dummy, so that no tick ever waits for the compiler."""
    nj = NUM_JOINTS
    frames = K.Frames(
        np.zeros((2, nj, 3), np.float32), np.zeros((2, 3), np.float32),
        np.ones((2, 2), np.bool_), np.zeros(1, np.int64), np.full(1, 2, np.int64),
    )  # fmt: skip
    for a in (frames.expmap, frames.root_pos, frames.contacts, frames.clip_start,
              frames.clip_stop):  # fmt: skip
        a.setflags(write=False)
    st = K.State(K.Tracks.empty(1), K.Tracks.empty(1), np.zeros(1, np.int64),
                 np.ones(1, np.int64), np.zeros(1), np.zeros((1, 3)),
                 K.FootState.empty(1), np.zeros((1, nj, 3), np.float32))  # fmt: skip
    st.blend_start[0] = 1  # a cross-fade runs: compile that path too
    slots = np.zeros(1, np.int64)
    delta = np.zeros((1, 3 + 3 * nj), np.float32)
    ov = K.OverlayRows(np.zeros(1, np.int64), np.zeros((1, nj, 3), np.float32),
                       np.zeros((1, nj), np.float32))  # fmt: skip
    for o in (None, ov):
        pose_chunk(st, frames, slots, 1, 1.0 / 30.0, delta, o, K.Output.empty(1))
    noise = np.zeros((1, 2), np.float32)
    noise_coefficients(0.0, np.ones(2, np.float32), np.ones(1), np.zeros((1, 2)),
                       np.ones((1, 2)), noise)  # fmt: skip


_warm_up()
BACKEND = K.Backend("numba", pose_chunk, noise_coefficients, packs_q16=True)

"""The VMC (virtual motion capture) messages of a pose: a character's pose as OSC bundles,
as VTuber tools (VSeeFace, VirtualMotionCapture, Warudo, EVMC4U in Unity) receive them over
UDP (``service.vmc_sender`` sends them).

Per frame: ``/VMC/Ext/OK 1`` (model loaded), ``/VMC/Ext/T`` (time, float seconds),
``/VMC/Ext/Root/Pos "root" px py pz qx qy qz qw`` and one ``/VMC/Ext/Bone/Pos name px py
pz qx qy qz qw`` per Unity ``HumanBodyBones`` bone (``skeleton.HUMAN_BODY_BONES``: 22
bones), each *local to its parent bone*, packed into OSC bundles of at most
``max_packet`` bytes (all with the frame's time tag), so that none is fragmented.

Bones, parents and transforms. The canonical skeleton has joints Unity's humanoid lacks
(``vl1``, ``vt6``, ``vc2``): a bone's parent is its nearest canonical ancestor that is a
Unity bone, and its local transform is the composition of the canonical local transforms
in between (computed from world transforms: ``q = inv(G[parent]) G[bone]``, ``p =
inv(G[parent]) (P[bone] - P[parent])``). ``Hips`` is local to the root, which VMC puts at
the origin with no rotation (``/VMC/Ext/Root/Pos`` is the identity), so ``Hips`` carries
the character's world position and orientation in the scene.

Axes: posecast is right-handed, +Y up, a character faces +Z and its left is +X. Unity is
left-handed, +Y up, +Z forward, +X to the right, so a humanoid facing +Z has its left at
-X: the same body is posecast's mirrored in the YZ plane, ``M = diag(-1, 1, 1)``.

* positions: ``p_unity = M p = (-x, y, z)``;
* rotations: a rotation matrix becomes ``M R M``. For a rotation of angle a about the unit
  axis u, ``M R(u, a) M = R(M u, -a)`` (a mirror reverses the sense of rotation), whose
  quaternion is ``(cos(a/2), -sin(a/2) M u) = (w, x, -y, -z)`` for ``q = (w, x, y, z)``.
  Unity's ``Quaternion`` uses the same algebra (its matrix of ``(x, y, z, w)`` is the
  usual one) on its left-handed coordinates, so the numbers sent are ``(qx, -qy, -qz,
  qw)`` in VMC's ``x, y, z, w`` order.

Both are involutions: a receiver converting back applies the same sign flips.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from posecast.engine.core import rotations as R
from posecast.engine.core.kinematics import fk_canonical
from posecast.engine.core.skeleton import CANONICAL, HUMAN_BODY_BONES
from posecast.engine.face.units import ARKIT_NAMES

__all__ = [
    "NTP_EPOCH_OFFSET",
    "VMC_BONES",
    "VmcBone",
    "encode_vmc_frame",
    "ntp_timetag",
    "osc_bundle",
    "osc_message",
    "to_unity_positions",
    "to_unity_quaternions",
    "vmc_bone_transforms",
]

#: Seconds from the NTP epoch (1900) to the Unix epoch (1970): OSC time tags are NTP.
NTP_EPOCH_OFFSET = 2_208_988_800
#: Bundle size that fits an Ethernet MTU after IP and UDP headers.
DEFAULT_MAX_PACKET = 1400
#: Sign flips of the posecast -> Unity conversion (module docstring): position (x, y, z)
#: and quaternion (x, y, z, w).
POSITION_SIGNS = np.array([-1.0, 1.0, 1.0])
QUATERNION_SIGNS_XYZW = np.array([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class VmcBone:
    """One Unity humanoid bone: its name, canonical joint and parent bone (-1: the root)."""

    name: str
    joint: int
    parent: int


def _bones() -> tuple[VmcBone, ...]:
    joints = sorted(CANONICAL.index[j] for j in HUMAN_BODY_BONES)
    pos = {j: i for i, j in enumerate(joints)}
    out = []
    for j in joints:
        p = int(CANONICAL.parents[j])
        while p >= 0 and p not in pos:
            p = int(CANONICAL.parents[p])
        out.append(VmcBone(HUMAN_BODY_BONES[CANONICAL.names[j]], j, pos[p] if p >= 0 else -1))
    return tuple(out)


#: The 22 bones sent, parents first (canonical joint order).
VMC_BONES: tuple[VmcBone, ...] = _bones()
_JOINTS = np.array([b.joint for b in VMC_BONES], dtype=np.int64)
_PARENT_JOINTS = np.array(
    [VMC_BONES[b.parent].joint if b.parent >= 0 else -1 for b in VMC_BONES], dtype=np.int64
)


def to_unity_positions(p: ArrayLike) -> NDArray[np.float64]:
    """``(..., 3)`` posecast positions -> Unity's (``(-x, y, z)``)."""
    return np.asarray(p, dtype=np.float64) * POSITION_SIGNS


def to_unity_quaternions(q_wxyz: ArrayLike) -> NDArray[np.float64]:
    """``(..., 4)`` posecast quaternions w, x, y, z -> Unity's, x, y, z, w order
    (``(x, -y, -z, w)``)."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    return q[..., [1, 2, 3, 0]] * QUATERNION_SIGNS_XYZW


def vmc_bone_transforms(
    root_pos: ArrayLike, rotations_wxyz: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Local transforms of the VMC bones in posecast's axes, batched.

    Args:
        root_pos: ``(..., 3)`` metres, the root joint's world position.
        rotations_wxyz: ``(..., 25, 4)`` local rotations of the canonical joints.

    Returns:
        ``positions (..., 22, 3)`` metres and ``rotations (..., 22, 4)`` w, x, y, z of each
        bone relative to its parent bone (``Hips``: to the world), in ``VMC_BONES`` order.
    """
    g, p = fk_canonical(np.asarray(root_pos, np.float64), np.asarray(rotations_wxyz, np.float64))
    gj, pj = g[..., _JOINTS, :], p[..., _JOINTS, :]
    has = _PARENT_JOINTS >= 0
    par = np.where(has, _PARENT_JOINTS, 0)
    gp = np.where(has[:, None], g[..., par, :], np.array([1.0, 0.0, 0.0, 0.0]))
    pp = np.where(has[:, None], p[..., par, :], 0.0)
    inv = R.quat_conj(gp)
    local_q = R.quat_normalize(R.quat_mul(inv, gj))
    local_p = R.quat_rotate(inv, pj - pp)
    return np.asarray(local_p, np.float64), np.asarray(local_q, np.float64)


# ---------------------------------------------------------------------------------------
# OSC 1.0 encoding (big-endian, 4-byte aligned)


def _pad(b: bytes) -> bytes:
    return b + b"\0" * (4 - len(b) % 4)


def _osc_string(s: str) -> bytes:
    return _pad(s.encode("utf-8"))


def osc_message(address: str, *args: str | float | int) -> bytes:
    """An OSC message: strings (``s``), Python floats (``f``, float32) and ints (``i``)."""
    tags = ","
    payload = b""
    for a in args:
        if isinstance(a, str):
            tags += "s"
            payload += _osc_string(a)
        elif isinstance(a, bool | int) and not isinstance(a, float):
            tags += "i"
            payload += struct.pack(">i", int(a))
        else:
            tags += "f"
            payload += struct.pack(">f", float(a))
    return _osc_string(address) + _osc_string(tags) + payload


def ntp_timetag(unix_seconds: float) -> int:
    """OSC time tag (64-bit NTP: seconds since 1900 in the high word, fraction low)."""
    t = unix_seconds + NTP_EPOCH_OFFSET
    sec = int(t)
    frac = int((t - sec) * 2**32) & 0xFFFFFFFF
    return (sec << 32) | frac


def osc_bundle(elements: Sequence[bytes], timetag: int = 1) -> bytes:
    """An OSC bundle of messages (``timetag`` 1 means "immediately")."""
    out = [b"#bundle\0", struct.pack(">Q", timetag)]
    for e in elements:
        out.append(struct.pack(">i", len(e)))
        out.append(e)
    return b"".join(out)


def encode_vmc_frame(
    time_seconds: float,
    root_pos: ArrayLike,
    rotations_wxyz: ArrayLike,
    timestamp: float | None = None,
    max_packet: int = DEFAULT_MAX_PACKET,
    blendshapes: ArrayLike | None = None,
) -> list[bytes]:
    """One character's frame as VMC OSC bundles (see the module docstring); with
    ``blendshapes`` ``(52,)`` ARKit weights (``engine.face.units.ARKIT_NAMES`` order), one
    ``/VMC/Ext/Blend/Val name weight`` per shape, then ``/VMC/Ext/Blend/Apply``.

    Args:
        time_seconds: the ``/VMC/Ext/T`` value (seconds; posecast sends frame / tick rate).
        root_pos: ``(3,)`` metres; rotations_wxyz: ``(25, 4)``, the stream's pose.
        timestamp: Unix seconds of the bundles' time tag (None: "immediately").
        max_packet: largest bundle, bytes (each bundle holds whole messages).
    """
    pos, rot = vmc_bone_transforms(root_pos, rotations_wxyz)
    up = to_unity_positions(pos).astype(np.float32).tolist()
    uq = to_unity_quaternions(rot).astype(np.float32).tolist()
    msgs = [
        osc_message("/VMC/Ext/OK", 1),
        osc_message("/VMC/Ext/T", float(time_seconds)),
        osc_message("/VMC/Ext/Root/Pos", "root", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0),
    ]
    for b, p, q in zip(VMC_BONES, up, uq, strict=True):
        msgs.append(osc_message("/VMC/Ext/Bone/Pos", b.name, *p, *q))
    if blendshapes is not None:
        w = np.asarray(blendshapes, np.float32).reshape(-1)
        if w.shape != (len(ARKIT_NAMES),) or not np.isfinite(w).all():
            raise ValueError(f"blendshapes must be ({len(ARKIT_NAMES)},) finite weights")
        for name, v in zip(ARKIT_NAMES, w.tolist(), strict=True):
            msgs.append(osc_message("/VMC/Ext/Blend/Val", name, float(v)))
        msgs.append(osc_message("/VMC/Ext/Blend/Apply"))
    tag = 1 if timestamp is None else ntp_timetag(timestamp)
    bundles: list[bytes] = []
    cur: list[bytes] = []
    size = 16
    for m in msgs:
        if cur and size + 4 + len(m) > max_packet:
            bundles.append(osc_bundle(cur, tag))
            cur, size = [], 16
        cur.append(m)
        size += 4 + len(m)
    bundles.append(osc_bundle(cur, tag))
    return bundles

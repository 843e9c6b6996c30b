"""OpenUSD skeletal animation (UsdSkel) out and in: the only module that imports ``pxr``.

**Export** (``write_usd``): one ``SkelRoot`` per character under a root ``Xform`` (the
stage's default prim), holding a ``Skeleton`` (``joints`` as paths such as
``humanoid_root/vl5/vl1``, ``jointNames``, local ``restTransforms``, world-space
``bindTransforms``) and a ``SkelAnimation`` (``joints``, ``translations`` float3,
``rotations`` quatf, ``scales`` half3, one time sample per frame), bound to the skeleton
with ``UsdSkel.BindingAPI(skel).CreateAnimationSourceRel()``. Time codes count frames
(``timeCodesPerSecond`` = ``framesPerSecond`` = the frame rate). The stage says
``metersPerUnit`` and ``upAxis``: posecast writes metres and Y up (``write_usd`` can also
write centimetres and Z up, as some tools do, to test importers). Bone tips (BVH End
Sites, the canonical skeleton's head top, hands and toes) become leaf joints named
``<joint>_end`` with constant transforms, so that viewers draw whole bones.

USD matrices act on row vectors (translation in the last row); ``Vt.QuatfArray``'s numpy
buffer is x, y, z, w while ``Gf.Quatf(w, x, y, z)`` takes w first. posecast keeps w, x, y,
z and column vectors (``engine.rotations``): every conversion is here.

**Import** (``read_usd_animation``): a skeleton's animation from any USD file: the
animation's joint order may differ from the skeleton's (and cover only some joints: the
others hold their rest transform), lengths in any ``metersPerUnit`` (the USD fallback when
unauthored is centimetres), ``upAxis`` Y or Z, and the Skeleton prim's own transform
(e.g. a ``rotateX`` of -90 degrees exported by a Z-up tool) is applied to the root.
``usd_motion`` turns the result into a ``formats.bvh.BVHMotion`` so that it goes through
``formats.retarget.retarget`` and into a database exactly like a BVH clip.
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from posecast.engine.core import rotations as R
from posecast.engine.core.kinematics import check_parents

from .bvh import BVHMotion

try:
    from pxr import Sdf, Tf, Usd, UsdGeom, UsdSkel, Vt
except ImportError as e:  # pragma: no cover - usd-core is an optional extra
    raise ImportError(
        "USD support needs usd-core: pip install 'posecast[usd]' (or usd-core)"
    ) from e

__all__ = [
    "END_SUFFIXES",
    "SkelAnimationData",
    "UsdError",
    "bvh_animation",
    "list_usd_skeletons",
    "read_usd_animation",
    "read_usd_motion",
    "usd_motion",
    "world_positions_from_usd",
    "write_usd",
]

#: Leaf joints whose names end like this (case-insensitive) are bone tips (BVH End Sites)
#: on import: Blender and Maya exports use ``_end``, 3ds Max ``Nub``.
END_SUFFIXES = ("_end", "end", "_nub", "nub", "_tip")
#: Suffix given to bone-tip joints on export.
END_SUFFIX = "_end"
#: Largest deviation from 1 of a joint scale that import accepts (scales are not applied).
SCALE_TOLERANCE = 1e-3
#: Frames whose time codes differ from a uniform grid by more than this share of a frame
#: make import resample the animation onto the grid (USD interpolates between samples).
GRID_TOLERANCE = 1e-6

_IDENT = re.compile(r"[^A-Za-z0-9_]")
#: Rotation taking Z-up coordinates to Y-up ones: -90 degrees about +X ((x, y, z) -> (x, z, -y)).
_Z_TO_Y = np.array([np.sqrt(0.5), -np.sqrt(0.5), 0.0, 0.0])


class UsdError(ValueError):
    """A USD file that cannot be read as a skeletal animation (the message says why)."""


@dataclass(frozen=True)
class SkelAnimationData:
    """One skeleton and its animation, in metres, Y up, local transforms per joint.

    Attributes:
        names: J joint names, parents before children.
        parents: ``(J,)`` int64, parent index, -1 for the root.
        rest_translations: ``(J, 3)`` float64, metres, local rest translation of each
            joint in its parent's frame (the root's: in the world).
        rest_rotations: ``(J, 4)`` float64, local rest rotations w, x, y, z.
        fps: frames per second.
        translations: ``(F, J, 3)`` float64, metres, local translation per frame (the
            root's is its world position).
        rotations: ``(F, J, 4)`` float64, local unit quaternions w, x, y, z per frame.
        end_offsets: ``(J, 3)`` float64, metres, bone tip below each joint in its own frame
            (0 where there is none).
        has_end: ``(J,)`` bool, whether the joint has a bone tip.
        prim_name: name of the character's prim (export), or the Skeleton's path (import).
        display_name: a human-readable name ("" if none).
        start: time code of frame 0 (export).
        source: where it came from (a file name).
        blend_weights: ``(F, 52)`` ARKit blendshape weights per frame (export: written as
            the SkelAnimation's ``blendShapes`` / ``blendShapeWeights``), or None.
    """

    names: tuple[str, ...]
    parents: NDArray[np.int64]
    rest_translations: NDArray[np.float64]
    rest_rotations: NDArray[np.float64]
    fps: float
    translations: NDArray[np.float64]
    rotations: NDArray[np.float64]
    end_offsets: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
    has_end: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))
    prim_name: str = "character"
    display_name: str = ""
    start: float = 0.0
    source: str = ""
    blend_weights: NDArray[np.float32] | None = None

    def __post_init__(self) -> None:
        nj = len(self.names)
        par = check_parents(self.parents)
        object.__setattr__(self, "parents", par)
        if par.shape != (nj,):
            raise ValueError(f"parents must have shape ({nj},), got {par.shape}")
        if len(set(self.names)) != nj:
            raise ValueError("joint names must be unique")
        shapes = {
            "rest_translations": (self.rest_translations, (nj, 3)),
            "rest_rotations": (self.rest_rotations, (nj, 4)),
        }
        for name, (a, shape) in shapes.items():
            if np.shape(a) != shape:
                raise ValueError(f"{name} must have shape {shape}, got {np.shape(a)}")
        nf = np.shape(self.rotations)[0] if np.ndim(self.rotations) == 3 else -1
        if np.shape(self.rotations) != (nf, nj, 4) or nf < 1:
            raise ValueError(
                f"rotations must have shape (F >= 1, {nj}, 4), got {np.shape(self.rotations)}"
            )
        if np.shape(self.translations) != (nf, nj, 3):
            raise ValueError(
                f"translations must have shape ({nf}, {nj}, 3), got {np.shape(self.translations)}"
            )
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"fps must be positive, got {self.fps!r}")
        if np.size(self.end_offsets) == 0:
            object.__setattr__(self, "end_offsets", np.zeros((nj, 3)))
        if np.size(self.has_end) == 0:
            object.__setattr__(self, "has_end", np.linalg.norm(self.end_offsets, axis=-1) > 0.0)
        if np.shape(self.end_offsets) != (nj, 3) or np.shape(self.has_end) != (nj,):
            raise ValueError(f"end_offsets must be ({nj}, 3) and has_end ({nj},)")

    @property
    def num_frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def num_joints(self) -> int:
        return len(self.names)

    @property
    def root_pos(self) -> NDArray[np.float64]:
        """``(F, 3)`` float64, metres: the root joint's world position per frame."""
        return self.translations[:, 0]


# ---------------------------------------------------------------------------------------
# Matrices: posecast (column vectors, w x y z) <-> USD (row vectors)


def _usd_matrices(t: NDArray[Any], q: NDArray[Any]) -> NDArray[np.float64]:
    """``(..., 4, 4)`` USD matrices (row vectors) of translations ``(..., 3)`` and
    rotations ``(..., 4)`` w, x, y, z."""
    m = np.zeros((*np.shape(t)[:-1], 4, 4))
    m[..., :3, :3] = np.swapaxes(R.matrix_from_quat(q), -1, -2)
    m[..., 3, :3] = t
    m[..., 3, 3] = 1.0
    return m


def _from_usd_matrices(m: NDArray[Any]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Translations ``(..., 3)`` and rotations ``(..., 4)`` (w, x, y, z; scale removed) of
    USD matrices ``(..., 4, 4)``."""
    m = np.asarray(m, dtype=np.float64)
    rot = np.swapaxes(m[..., :3, :3], -1, -2)
    rot = rot / np.linalg.norm(rot, axis=-2, keepdims=True)
    q = np.asarray(R.quat_normalize(R.quat_from_matrix(rot)), dtype=np.float64)
    return m[..., 3, :3].copy(), q


def _world_matrices(parents: NDArray[np.int64], local: NDArray[Any]) -> NDArray[np.float64]:
    """World-space USD matrices ``(J, 4, 4)`` of local ones (row vectors: L_j * W_parent)."""
    w = np.array(local, dtype=np.float64)
    for j in range(1, len(parents)):  # the kinematic chain, once per skeleton
        w[j] = local[j] @ w[parents[j]]
    return w


def _prim_name(raw: str, taken: set[str]) -> str:
    name = _IDENT.sub("_", raw) or "_"
    if name[0].isdigit():
        name = "_" + name
    base, k = name, 1
    while name in taken:
        k += 1
        name = f"{base}_{k}"
    taken.add(name)
    return name


def _joint_paths(names: Sequence[str], parents: NDArray[np.int64]) -> list[str]:
    taken: set[str] = set()
    elems = [_prim_name(n, taken) for n in names]
    paths: list[str] = []
    for j, e in enumerate(elems):
        paths.append(e if parents[j] < 0 else f"{paths[parents[j]]}/{e}")
    return paths


def _with_tips(a: SkelAnimationData) -> tuple[list[str], NDArray[np.int64], list[int]]:
    """Joint names and parents with a ``<name>_end`` leaf per bone tip, and the joints that
    got one."""
    tips = [int(j) for j in np.flatnonzero(a.has_end)]
    names = list(a.names) + [a.names[j] + END_SUFFIX for j in tips]
    parents = np.concatenate([a.parents, np.array(tips, dtype=np.int64)])
    return names, parents, tips


def _topological(names: list[str], parents: NDArray[np.int64]) -> NDArray[np.int64]:
    """A depth-first order of the joints (USD wants parents before children, and the tips
    next to their joints reads best)."""
    children: list[list[int]] = [[] for _ in names]
    for j in range(1, len(names)):
        children[int(parents[j])].append(j)
    order: list[int] = []
    stack = [0]
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children[j]))
    return np.array(order, dtype=np.int64)


# ---------------------------------------------------------------------------------------
# Writing


def write_usd(
    path: str | os.PathLike[str],
    animations: Sequence[SkelAnimationData],
    *,
    meters_per_unit: float = 1.0,
    up_axis: str = "Y",
    root_name: str = "Recording",
    animation_joint_order: Sequence[int] | None = None,
) -> None:
    """Write skeletal animations as a USD stage (``.usda`` text, ``.usdc`` or ``.usd``
    binary crate, from the suffix).

    Args:
        path: the file.
        animations: one per character (metres, Y up); their ``fps`` must agree. A
            character's samples run from time code ``start`` to ``start + F - 1``.
        meters_per_unit: the file's length unit (1 = metres, 0.01 = centimetres):
            lengths are divided by it.
        up_axis: ``"Y"`` or ``"Z"``; for Z the roots are turned +90 degrees about +X
            ((x, y, z) -> (x, -z, y)), as a Z-up tool would store them.
        root_name: name of the default prim holding the characters.
        animation_joint_order: a permutation of the J + tips joints giving the order of the
            ``SkelAnimation``'s ``joints`` (default: the Skeleton's order); importers must
            remap it (a test of theirs).

    Raises:
        ValueError: no animations, different frame rates, a bad unit, axis or permutation.
        UsdError: USD could not write the file.
    """
    if not animations:
        raise ValueError("no animations to write")
    fps = float(animations[0].fps)
    if any(abs(a.fps - fps) > 1e-9 * fps for a in animations):
        raise ValueError(f"animations must share one frame rate, got {[a.fps for a in animations]}")
    if not (np.isfinite(meters_per_unit) and meters_per_unit > 0):
        raise ValueError(f"meters_per_unit must be positive, got {meters_per_unit!r}")
    up = up_axis.upper()
    if up not in ("Y", "Z"):
        raise ValueError(f"up_axis must be 'Y' or 'Z', got {up_axis!r}")
    p = Path(path)
    if p.suffix.lower() not in (".usda", ".usdc", ".usd"):
        raise ValueError(f"{p.name}: a USD file name ends in .usda, .usdc or .usd")
    try:
        stage = Usd.Stage.CreateInMemory()
        UsdGeom.SetStageMetersPerUnit(stage, meters_per_unit)
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if up == "Z" else UsdGeom.Tokens.y)
        stage.SetTimeCodesPerSecond(fps)
        stage.SetFramesPerSecond(fps)
        start = min(a.start for a in animations)
        stage.SetStartTimeCode(start)
        stage.SetEndTimeCode(max(a.start + a.num_frames - 1 for a in animations))
        root = UsdGeom.Xform.Define(stage, Sdf.Path("/" + _prim_name(root_name, set())))
        stage.SetDefaultPrim(root.GetPrim())
        taken: set[str] = set()
        for a in animations:
            _write_one(stage, root.GetPath(), a, taken, meters_per_unit, up, animation_joint_order)
        stage.GetRootLayer().Export(str(p))
    except Tf.ErrorException as e:
        raise UsdError(f"{p.name}: USD could not write the stage: {e}") from e


def _write_one(
    stage: Any,
    parent: Any,
    a: SkelAnimationData,
    taken: set[str],
    mpu: float,
    up: str,
    perm: Sequence[int] | None,
) -> None:
    names, parents, tips = _with_tips(a)
    order = _topological(names, parents)
    inv = np.empty_like(order)
    inv[order] = np.arange(order.size)
    names = [names[j] for j in order]
    parents = np.array([-1 if parents[j] < 0 else inv[parents[j]] for j in order], np.int64)
    nf = a.num_frames
    tip_t = a.end_offsets[tips]
    ident = np.tile([1.0, 0.0, 0.0, 0.0], (len(tips), 1))
    rest_t = np.concatenate([a.rest_translations, tip_t])[order] / mpu
    rest_q = np.concatenate([a.rest_rotations, ident])[order]
    tr = np.concatenate([a.translations, np.broadcast_to(tip_t, (nf, len(tips), 3))], axis=1)
    rot = np.concatenate([a.rotations, np.broadcast_to(ident, (nf, len(tips), 4))], axis=1)
    tr = tr[:, order] / mpu
    rot = rot[:, order]
    if up == "Z":  # the root as a Z-up tool stores it
        to_z = R.quat_conj(_Z_TO_Y)
        tr[:, 0] = R.quat_rotate(to_z, tr[:, 0])
        rot[:, 0] = R.quat_mul(to_z, rot[:, 0])
        rest_t[0] = R.quat_rotate(to_z, rest_t[0])
        rest_q[0] = R.quat_mul(to_z, rest_q[0])
    paths = _joint_paths(names, parents)
    rest = _usd_matrices(rest_t, rest_q)
    bind = _world_matrices(parents, rest)

    root = UsdSkel.Root.Define(stage, parent.AppendChild(_prim_name(a.prim_name, taken)))
    if a.display_name:
        root.GetPrim().SetDisplayName(a.display_name)
    skel = UsdSkel.Skeleton.Define(stage, root.GetPath().AppendChild("Skel"))
    skel.CreateJointsAttr(Vt.TokenArray(paths))
    skel.CreateJointNamesAttr(Vt.TokenArray(names))
    skel.CreateRestTransformsAttr(Vt.Matrix4dArray.FromNumpy(rest))
    skel.CreateBindTransformsAttr(Vt.Matrix4dArray.FromNumpy(bind))
    anim = UsdSkel.Animation.Define(stage, skel.GetPath().AppendChild("Anim"))
    if perm is None:
        aperm = np.arange(len(names))
    else:
        aperm = np.asarray(perm, dtype=np.int64)
        if sorted(aperm.tolist()) != list(range(len(names))):
            raise ValueError(f"animation_joint_order must be a permutation of {len(names)} joints")
    anim.CreateJointsAttr(Vt.TokenArray([paths[j] for j in aperm]))
    t_attr = anim.CreateTranslationsAttr()
    r_attr = anim.CreateRotationsAttr()
    s_attr = anim.CreateScalesAttr()
    # x, y, z, w is the numpy layout of Vt.QuatfArray (Gf.Quatf's constructor is w-first)
    xyzw = np.ascontiguousarray(rot[:, aperm][..., [1, 2, 3, 0]], dtype=np.float32)
    tf32 = np.ascontiguousarray(tr[:, aperm], dtype=np.float32)
    ones = Vt.Vec3hArray.FromNumpy(np.ones((len(names), 3), dtype=np.float16))
    for f in range(nf):  # USD takes one array per time sample
        t = Usd.TimeCode(a.start + f)
        t_attr.Set(Vt.Vec3fArray.FromNumpy(tf32[f]), t)
        r_attr.Set(Vt.QuatfArray.FromNumpy(xyzw[f]), t)
        s_attr.Set(ones, t)
    if a.blend_weights is not None:
        from posecast.engine.face.units import ARKIT_NAMES

        bw = np.ascontiguousarray(a.blend_weights, dtype=np.float32)
        if bw.shape != (nf, len(ARKIT_NAMES)):
            raise ValueError(f"blend_weights must be ({nf}, {len(ARKIT_NAMES)}), got {bw.shape}")
        anim.CreateBlendShapesAttr(Vt.TokenArray(list(ARKIT_NAMES)))
        w_attr = anim.CreateBlendShapeWeightsAttr()
        for f in range(nf):
            w_attr.Set(Vt.FloatArray.FromNumpy(bw[f]), Usd.TimeCode(a.start + f))
    binding = UsdSkel.BindingAPI.Apply(skel.GetPrim())
    binding.CreateAnimationSourceRel().SetTargets([anim.GetPath()])
    root.GetPrim().SetCustomDataByKey("posecast:source", a.source or a.prim_name)


# ---------------------------------------------------------------------------------------
# Reading


def _open(path: str | os.PathLike[str]) -> Any:
    p = Path(path)
    if not p.is_file():
        raise UsdError(f"{p}: no such file")
    try:
        stage = Usd.Stage.Open(str(p))
    except Tf.ErrorException as e:
        raise UsdError(f"{p.name}: not a USD file USD can open: {str(e).strip()[:300]}") from e
    if stage is None:
        raise UsdError(f"{p.name}: not a USD file USD can open")
    return stage


def list_usd_skeletons(path: str | os.PathLike[str]) -> list[str]:
    """Paths of the ``Skeleton`` prims of a USD file that have a bound ``SkelAnimation``."""
    stage = _open(path)
    out = []
    for prim in stage.Traverse():
        if prim.IsA(UsdSkel.Skeleton):
            q = UsdSkel.Cache().GetSkelQuery(UsdSkel.Skeleton(prim))
            if q and q.GetAnimQuery():
                out.append(str(prim.GetPath()))
    return out


def _pick_skeleton(stage: Any, name: str, skeleton: str | None) -> Any:
    skels = [p for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton)]
    if skeleton is not None:
        prim = stage.GetPrimAtPath(skeleton) if skeleton.startswith("/") else None
        if prim is None or not prim.IsValid():
            matches = [
                p for p in skels if p.GetName() == skeleton or p.GetParent().GetName() == skeleton
            ]
            if len(matches) != 1:
                known = ", ".join(str(p.GetPath()) for p in skels[:10]) or "none"
                raise UsdError(f"{name}: no single Skeleton {skeleton!r} (skeletons: {known})")
            prim = matches[0]
        if not prim.IsA(UsdSkel.Skeleton):
            raise UsdError(f"{name}: {skeleton} is not a Skeleton prim")
        return UsdSkel.Skeleton(prim)
    animated = [
        p
        for p in skels
        if (q := UsdSkel.Cache().GetSkelQuery(UsdSkel.Skeleton(p))) and q.GetAnimQuery()
    ]
    if not skels:
        raise UsdError(f"{name}: the stage has no Skeleton prim")
    if not animated:
        raise UsdError(
            f"{name}: no Skeleton has a SkelAnimation bound (skel:animationSource); "
            f"skeletons: {', '.join(str(p.GetPath()) for p in skels[:10])}"
        )
    if len(animated) > 1:
        raise UsdError(
            f"{name}: {len(animated)} animated skeletons; pick one with skeleton= "
            f"({', '.join(str(p.GetPath()) for p in animated[:10])})"
        )
    return UsdSkel.Skeleton(animated[0])


def _uniform_transform(m: NDArray[np.float64], name: str) -> tuple[float, Any, Any]:
    """Uniform scale, rotation (w, x, y, z) and translation of a USD matrix (row vectors)."""
    lin = m[:3, :3]
    scales = np.linalg.norm(lin, axis=1)
    s = float(scales.mean())
    if not s > 0 or np.max(np.abs(scales - s)) > SCALE_TOLERANCE * s:
        raise UsdError(
            f"{name}: the Skeleton prim's transform has a non-uniform scale "
            f"{scales.round(6).tolist()}; only uniform scales are supported"
        )
    rot = lin / s
    if np.linalg.det(rot) < 0:
        raise UsdError(f"{name}: the Skeleton prim's transform mirrors (negative determinant)")
    _, q = _from_usd_matrices(np.block([[rot, np.zeros((3, 1))], [np.zeros((1, 3)), 1.0]]))
    return s, q, m[3, :3].copy()


def read_usd_animation(
    path: str | os.PathLike[str],
    skeleton: str | None = None,
    *,
    meters_per_unit: float | None = None,
) -> SkelAnimationData:
    """Read one skeleton's animation from a USD file, into metres and Y up.

    Args:
        path: a ``.usda``, ``.usdc``, ``.usd`` or ``.usdz`` file.
        skeleton: the Skeleton's prim path, or its name or its parent's name (default: the
            one skeleton that has a bound animation).
        meters_per_unit: overrides the stage's ``metersPerUnit``.

    Returns:
        ``SkelAnimationData`` in the Skeleton's joint order (parents first), bone tips
        (leaf joints named ``*_end``, ``*End``, ``*_Nub``, ``*_tip``) moved to
        ``end_offsets``; frames on a uniform grid at ``timeCodesPerSecond /
        (time codes per sample)`` fps.

    Raises:
        UsdError: the file does not open, has no (or several) animated skeletons, invalid
            topology, joint scales other than 1, or a non-uniformly scaled Skeleton prim.
    """
    name = Path(path).name
    stage = _open(path)
    skel = _pick_skeleton(stage, name, skeleton)
    query = UsdSkel.Cache().GetSkelQuery(skel)
    if not query:
        raise UsdError(f"{name}: {skel.GetPath()} is not a valid skeleton")
    topo = query.GetTopology()
    ok, why = topo.Validate()
    if not ok:
        raise UsdError(f"{name}: {skel.GetPath()}: invalid joint topology: {why}")
    paths = [str(t) for t in query.GetJointOrder()]
    nj = len(paths)
    if nj == 0:
        raise UsdError(f"{name}: {skel.GetPath()} has no joints")
    parents = np.array(topo.GetParentIndices(), dtype=np.int64)
    roots = np.flatnonzero(parents < 0)
    if roots.tolist() != [0]:
        raise UsdError(
            f"{name}: {skel.GetPath()} must have exactly one root joint, first "
            f"(roots: {[paths[i] for i in roots[:5]]})"
        )
    joint_names = skel.GetJointNamesAttr().Get()
    names = (
        [str(n) for n in joint_names]
        if joint_names is not None and len(joint_names) == nj
        else [p.rsplit("/", 1)[-1] for p in paths]
    )
    if len(set(names)) != nj:
        names = [p.replace("/", "|") for p in paths]  # unique by construction

    rest_m = skel.GetRestTransformsAttr().Get()
    if rest_m is not None and len(rest_m) == nj:
        rest_local = np.array(rest_m, dtype=np.float64).reshape(nj, 4, 4)
    else:
        bind = skel.GetBindTransformsAttr().Get()
        if bind is None or len(bind) != nj:
            raise UsdError(
                f"{name}: {skel.GetPath()} has neither restTransforms nor "
                "bindTransforms for every joint"
            )
        world = np.array(bind, dtype=np.float64).reshape(nj, 4, 4)
        rest_local = world.copy()
        rest_local[1:] = world[1:] @ np.linalg.inv(world[parents[1:]])
    rest_t, rest_q = _from_usd_matrices(rest_local)

    anim_query = query.GetAnimQuery()
    anim_paths = [str(t) for t in anim_query.GetJointOrder()]
    index = {p: i for i, p in enumerate(paths)}
    src = np.array([index.get(p, -1) for p in anim_paths], dtype=np.int64)
    keep = src >= 0
    times = list(anim_query.GetJointTransformTimeSamples())
    tcps = float(stage.GetTimeCodesPerSecond())
    if len(times) <= 1:
        grid = [Usd.TimeCode(times[0]) if times else Usd.TimeCode.Default()]
        fps = tcps
    else:
        t = np.array(times, dtype=np.float64)
        step = float(np.min(np.diff(t)))
        count = round((t[-1] - t[0]) / step) + 1
        uniform = t[0] + step * np.arange(count)
        if t.size != count or np.max(np.abs(t - uniform[: t.size])) > GRID_TOLERANCE * step:
            t = uniform  # resample: USD interpolates (slerp for quaternions)
        grid = [Usd.TimeCode(float(x)) for x in t]
        fps = tcps / step

    nf = len(grid)
    tr = np.broadcast_to(rest_t, (nf, nj, 3)).copy()
    rot = np.broadcast_to(rest_q, (nf, nj, 4)).copy()
    for f, tc in enumerate(grid):  # USD evaluates one time at a time
        comps = anim_query.ComputeJointLocalTransformComponents(tc)
        if not comps or len(comps[0]) != len(anim_paths):
            raise UsdError(
                f"{name}: the SkelAnimation of {skel.GetPath()} lacks translations, "
                "rotations or scales at some time (all three are needed)"
            )
        t3, q4, s3 = (np.asarray(c, dtype=np.float64) for c in comps)
        if np.any(np.abs(s3[keep] - 1.0) > SCALE_TOLERANCE):
            bad = anim_paths[int(np.flatnonzero(np.any(np.abs(s3 - 1.0) > SCALE_TOLERANCE, -1))[0])]
            raise UsdError(
                f"{name}: joint {bad} is scaled at time {tc.GetValue()}; joint "
                "scales other than 1 are not supported"
            )
        tr[f, src[keep]] = t3[keep]
        rot[f, src[keep]] = q4[keep][:, [3, 0, 1, 2]]  # x, y, z, w -> w, x, y, z

    mpu = UsdGeom.GetStageMetersPerUnit(stage) if meters_per_unit is None else meters_per_unit
    if not (np.isfinite(mpu) and mpu > 0):
        raise UsdError(f"{name}: metersPerUnit must be positive, got {mpu!r}")
    xf = UsdGeom.Xformable(skel.GetPrim()).ComputeLocalToWorldTransform(grid[0])
    s, wq, wt = _uniform_transform(np.array(xf, dtype=np.float64), name)
    tr *= mpu * s
    rest_t = rest_t * (mpu * s)
    tr[:, 0] = R.quat_rotate(wq, tr[:, 0]) + wt * mpu
    rot[:, 0] = R.quat_mul(wq, rot[:, 0])
    rest_t[0] = R.quat_rotate(wq, rest_t[0]) + wt * mpu
    rest_q[0] = R.quat_mul(wq, rest_q[0])
    if str(UsdGeom.GetStageUpAxis(stage)) == "Z":
        tr[:, 0] = R.quat_rotate(_Z_TO_Y, tr[:, 0])
        rot[:, 0] = R.quat_mul(_Z_TO_Y, rot[:, 0])
        rest_t[0] = R.quat_rotate(_Z_TO_Y, rest_t[0])
        rest_q[0] = R.quat_mul(_Z_TO_Y, rest_q[0])
    rot = np.asarray(R.quat_normalize(rot), dtype=np.float64)
    return _split_tips(names, parents, rest_t, rest_q, tr, rot, fps, str(skel.GetPath()), name)


def _is_tip(name: str) -> bool:
    low = name.lower()
    return any(low.endswith(s) and len(low) > len(s) for s in END_SUFFIXES)


def _split_tips(
    names: list[str],
    parents: NDArray[np.int64],
    rest_t: NDArray[np.float64],
    rest_q: NDArray[np.float64],
    tr: NDArray[np.float64],
    rot: NDArray[np.float64],
    fps: float,
    prim: str,
    source: str,
) -> SkelAnimationData:
    """Move bone-tip leaves (one per parent at most) into ``end_offsets``."""
    nj = len(names)
    child_count = np.bincount(parents[1:], minlength=nj)
    tip = np.array([j > 0 and child_count[j] == 0 and _is_tip(names[j]) for j in range(nj)])
    seen: set[int] = set()
    for j in np.flatnonzero(tip):  # a second tip under one joint stays a joint
        if int(parents[j]) in seen:
            tip[j] = False
        seen.add(int(parents[j]))
    keep = np.flatnonzero(~tip)
    new_index = np.full(nj, -1, dtype=np.int64)
    new_index[keep] = np.arange(keep.size)
    end = np.zeros((keep.size, 3))
    has_end = np.zeros(keep.size, dtype=bool)
    for j in np.flatnonzero(tip):
        p = new_index[parents[j]]
        end[p] = rest_t[j]
        has_end[p] = True
    par = np.array([-1 if parents[j] < 0 else new_index[parents[j]] for j in keep], np.int64)
    return SkelAnimationData(
        names=tuple(names[j] for j in keep),
        parents=par,
        rest_translations=rest_t[keep],
        rest_rotations=rest_q[keep],
        fps=float(fps),
        translations=tr[:, keep],
        rotations=rot[:, keep],
        end_offsets=end,
        has_end=has_end,
        prim_name=prim,
        source=source,
    )


def usd_motion(anim: SkelAnimationData) -> BVHMotion:
    """The animation as a ``BVHMotion`` (offsets = rest translations, positions = local
    translations, rotations = local rotations), ready for ``formats.retarget.retarget``.

    Joint names are made unique tokens (whitespace and braces become ``_``), as BVH's."""
    names = [re.sub(r"[\s{}]", "_", n) for n in anim.names]
    channels = [
        ["Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation"]
        for _ in names
    ]
    return BVHMotion(
        names=names,
        parents=anim.parents.copy(),
        offsets=anim.rest_translations.copy(),
        end_offsets=anim.end_offsets.copy(),
        has_end=anim.has_end.copy(),
        channels=channels,
        fps=anim.fps,
        positions=anim.translations.copy(),
        rotations=anim.rotations.copy(),
        source=anim.source,
        scale=1.0,
    )


def bvh_animation(motion: BVHMotion, prim_name: str | None = None) -> SkelAnimationData:
    """A ``BVHMotion`` as USD data: rest translations = OFFSETs, identity rest rotations,
    per-frame local translations and rotations as read, End Sites as bone tips."""
    nj = motion.num_joints
    return SkelAnimationData(
        names=tuple(motion.names),
        parents=motion.parents,
        rest_translations=motion.offsets.copy(),
        rest_rotations=np.tile([1.0, 0.0, 0.0, 0.0], (nj, 1)),
        fps=motion.fps,
        translations=motion.positions.copy(),
        rotations=motion.rotations.copy(),
        end_offsets=motion.end_offsets.copy(),
        has_end=motion.has_end.copy(),
        prim_name=prim_name or Path(motion.source).stem,
        source=motion.source,
    )


def read_usd_motion(
    path: str | os.PathLike[str],
    skeleton: str | None = None,
    *,
    meters_per_unit: float | None = None,
) -> BVHMotion:
    """``usd_motion(read_usd_animation(...))``: a USD clip in the form BVH clips take."""
    return usd_motion(read_usd_animation(path, skeleton, meters_per_unit=meters_per_unit))


def world_positions_from_usd(
    path: str | os.PathLike[str], skeleton: str, times: ArrayLike
) -> tuple[list[str], NDArray[np.float64]]:
    """Joint world positions as usd-core itself computes them (``UsdSkel.SkeletonQuery.
    ComputeJointWorldTransforms``), in file units, for checking exports.

    Returns the joint paths ``(J,)`` and positions ``(T, J, 3)`` float64 at ``times``
    (time codes)."""
    stage = _open(path)
    skel = _pick_skeleton(stage, Path(path).name, skeleton)
    query = UsdSkel.Cache().GetSkelQuery(skel)
    out = []
    for t in np.asarray(times, dtype=np.float64).reshape(-1):
        xf_cache = UsdGeom.XformCache(Usd.TimeCode(float(t)))
        m = np.array(query.ComputeJointWorldTransforms(xf_cache), dtype=np.float64)
        out.append(m.reshape(-1, 4, 4)[:, 3, :3])
    return [str(p) for p in query.GetJointOrder()], np.stack(out)

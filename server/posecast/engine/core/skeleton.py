"""The canonical H-Anim skeleton every clip is retargeted onto, and joint aliases.

Axes: Y up, the character faces +Z in its rest pose, its left is +X (H-Anim's frame).
Lengths in metres. The rest pose is the H-Anim neutral posture: standing, arms hanging
down at the sides; in it every joint's local rotation is the identity.

A *posture* is 25 joint rotations (exponential maps) plus the root translation:
``posture_vector`` lays it out as ``[root_pos (3), expmap (25 * 3)]`` = 78 floats, the
paper's vector. The upper body is the 16 joints from ``vl5`` up (48 floats), the
paper's upper-body PCA space; the lower body is the root and the legs.

Joint aliases map the names of other skeletons onto ours. Names alone are ambiguous
("Spine" is the lowest spine joint of a Unity or Bandai skeleton but the middle one of
ACCAD's and CMU's), so aliases come in *profiles*, one per skeleton family; ``detect_profile``
picks the profile that knows most of a skeleton's joint names.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

_SPEC: tuple[tuple[str, int, tuple[float, float, float]], ...] = (
    ("humanoid_root", -1, (0.0, 0.0, 0.0)),
    ("l_hip", 0, (0.09, -0.06, 0.0)),
    ("l_knee", 1, (0.0, -0.42, 0.0)),
    ("l_talocrural", 2, (0.0, -0.40, 0.0)),
    ("l_metatarsophalangeal", 3, (0.0, -0.05, 0.12)),
    ("r_hip", 0, (-0.09, -0.06, 0.0)),
    ("r_knee", 5, (0.0, -0.42, 0.0)),
    ("r_talocrural", 6, (0.0, -0.40, 0.0)),
    ("r_metatarsophalangeal", 7, (0.0, -0.05, 0.12)),
    ("vl5", 0, (0.0, 0.06, 0.0)),
    ("vl1", 9, (0.0, 0.10, 0.0)),
    ("vt10", 10, (0.0, 0.10, 0.0)),
    ("vt6", 11, (0.0, 0.10, 0.0)),
    ("vt1", 12, (0.0, 0.10, 0.0)),
    ("vc4", 13, (0.0, 0.08, 0.0)),
    ("vc2", 14, (0.0, 0.05, 0.0)),
    ("skullbase", 15, (0.0, 0.05, 0.0)),
    ("l_sternoclavicular", 13, (0.02, 0.04, 0.0)),
    ("l_shoulder", 17, (0.15, 0.0, 0.0)),
    ("l_elbow", 18, (0.0, -0.28, 0.0)),
    ("l_radiocarpal", 19, (0.0, -0.26, 0.0)),
    ("r_sternoclavicular", 13, (-0.02, 0.04, 0.0)),
    ("r_shoulder", 21, (-0.15, 0.0, 0.0)),
    ("r_elbow", 22, (0.0, -0.28, 0.0)),
    ("r_radiocarpal", 23, (0.0, -0.26, 0.0)),
)

#: Offsets of the end sites below the leaf joints (bone tips), metres.
_END_SITES: dict[str, tuple[float, float, float]] = {
    "skullbase": (0.0, 0.18, 0.0),
    "l_radiocarpal": (0.0, -0.09, 0.0),
    "r_radiocarpal": (0.0, -0.09, 0.0),
    "l_metatarsophalangeal": (0.0, 0.0, 0.06),
    "r_metatarsophalangeal": (0.0, 0.0, 0.06),
}

#: Height of the root above the floor in the rest pose, metres.
REST_ROOT_HEIGHT = 0.95


@dataclass(frozen=True)
class Skeleton:
    """A kinematic tree in topological order (every parent before its children).

    Attributes:
        names: joint names, length J.
        parents: ``(J,)`` int, parent index, -1 for the root.
        offsets: ``(J, 3)`` float64, rest offset of each joint from its parent, metres,
            in the parent's frame (the root's is 0: the root translation places it).
        end_offsets: ``(J, 3)`` float64, offset of the bone tip for leaf joints, 0 elsewhere.
    """

    names: tuple[str, ...]
    parents: NDArray[np.int64]
    offsets: NDArray[np.float64]
    end_offsets: NDArray[np.float64]
    index: dict[str, int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "index", {n: i for i, n in enumerate(self.names)})
        for i, p in enumerate(self.parents):
            if p >= i:
                raise ValueError(f"joint {self.names[i]!r} comes before its parent")
        for a in (self.parents, self.offsets, self.end_offsets):
            a.setflags(write=False)

    @property
    def num_joints(self) -> int:
        return len(self.names)

    def children(self, j: int) -> list[int]:
        return [i for i, p in enumerate(self.parents) if p == j]

    def mask(self, names: Iterable[str]) -> NDArray[np.bool_]:
        """Boolean ``(J,)`` mask of the named joints; unknown names raise KeyError."""
        m = np.zeros(self.num_joints, dtype=bool)
        for n in names:
            m[self.index[n]] = True
        return m

    def rest_positions(self) -> NDArray[np.float64]:
        """World positions ``(J, 3)`` of the joints in the rest pose, root at the origin."""
        pos = np.zeros((self.num_joints, 3))
        for j, p in enumerate(self.parents):
            if p >= 0:
                pos[j] = pos[p] + self.offsets[j]
        return pos

    def to_dict(self) -> dict[str, Any]:
        return {
            "joints": list(self.names),
            "parents": [int(p) for p in self.parents],
            "offsets": self.offsets.tolist(),
            "end_offsets": self.end_offsets.tolist(),
        }


def _build() -> Skeleton:
    names = tuple(n for n, _, _ in _SPEC)
    parents = np.array([p for _, p, _ in _SPEC], dtype=np.int64)
    offsets = np.array([o for _, _, o in _SPEC], dtype=np.float64)
    ends = np.zeros_like(offsets)
    for n, o in _END_SITES.items():
        ends[names.index(n)] = o
    return Skeleton(names, parents, offsets, ends)


CANONICAL = _build()
NUM_JOINTS = CANONICAL.num_joints  # 25
POSTURE_DIM = 3 + 3 * NUM_JOINTS  # 78

#: Joints of the lower body: the root and the legs. Idle motion drives them 100%.
LOWER_BODY: tuple[str, ...] = CANONICAL.names[:9]
#: Joints of the upper body: spine, neck, head, shoulder girdles and arms (16 joints).
UPPER_BODY: tuple[str, ...] = CANONICAL.names[9:]
UPPER_MASK = CANONICAL.mask(UPPER_BODY)
LOWER_MASK = ~UPPER_MASK
UPPER_DIM = 3 * len(UPPER_BODY)  # 48
UPPER_INDEX = np.flatnonzero(UPPER_MASK)

#: Left/right partner of each joint (itself for the midline), for mirroring.
MIRROR_INDEX = np.array(
    [
        CANONICAL.index[
            ("r_" + n[2:]) if n.startswith("l_") else ("l_" + n[2:]) if n.startswith("r_") else n
        ]
        for n in CANONICAL.names
    ],
    dtype=np.int64,
)

for _a in (UPPER_MASK, LOWER_MASK, UPPER_INDEX, MIRROR_INDEX):
    _a.setflags(write=False)


def posture_vector(root_pos: NDArray[Any], expmaps: NDArray[Any]) -> NDArray[Any]:
    """Pack ``root_pos (..., 3)`` and ``expmaps (..., J, 3)`` into ``(..., 3 + 3J)``."""
    lead = expmaps.shape[:-2]
    return np.concatenate([root_pos, expmaps.reshape(*lead, -1)], axis=-1)


# ---------------------------------------------------------------------------------------
# Alias profiles: source joint name -> canonical joint name. A source joint absent from a
# profile is ignored (its rotation still carries its children through forward kinematics).

_LIMBS_UNITY = {
    "LeftShoulder": "l_sternoclavicular", "LeftUpperArm": "l_shoulder",
    "LeftLowerArm": "l_elbow", "LeftHand": "l_radiocarpal",
    "RightShoulder": "r_sternoclavicular", "RightUpperArm": "r_shoulder",
    "RightLowerArm": "r_elbow", "RightHand": "r_radiocarpal",
    "LeftUpperLeg": "l_hip", "LeftLowerLeg": "l_knee", "LeftFoot": "l_talocrural",
    "LeftToes": "l_metatarsophalangeal",
    "RightUpperLeg": "r_hip", "RightLowerLeg": "r_knee", "RightFoot": "r_talocrural",
    "RightToes": "r_metatarsophalangeal",
}  # fmt: skip

_LIMBS_MIXAMO = {
    "LeftShoulder": "l_sternoclavicular", "LeftArm": "l_shoulder",
    "LeftForeArm": "l_elbow", "LeftHand": "l_radiocarpal",
    "RightShoulder": "r_sternoclavicular", "RightArm": "r_shoulder",
    "RightForeArm": "r_elbow", "RightHand": "r_radiocarpal",
    "LeftUpLeg": "l_hip", "LeftLeg": "l_knee", "LeftFoot": "l_talocrural",
    "LeftToeBase": "l_metatarsophalangeal",
    "RightUpLeg": "r_hip", "RightLeg": "r_knee", "RightFoot": "r_talocrural",
    "RightToeBase": "r_metatarsophalangeal",
}  # fmt: skip

PROFILES: dict[str, dict[str, str]] = {
    # H-Anim 2.0 names map to themselves; H-Anim 1.1 spellings beside them.
    "hanim": {
        **{n: n for n in CANONICAL.names},
        "HumanoidRoot": "humanoid_root",
        "l_ankle": "l_talocrural",
        "r_ankle": "r_talocrural",
        "l_wrist": "l_radiocarpal",
        "r_wrist": "r_radiocarpal",
        "l_metatarsal": "l_metatarsophalangeal",
        "r_metatarsal": "r_metatarsophalangeal",
    },
    # Unity HumanBodyBones (also VMC, Godot). UpperChest is optional in Unity; when it is
    # missing, Chest is the branch joint: see resolve_aliases.
    "unity": {
        "Hips": "humanoid_root",
        "Spine": "vl5",
        "Chest": "vt10",
        "UpperChest": "vt1",
        "Neck": "vc4",
        "Head": "skullbase",
        **_LIMBS_UNITY,
    },
    "mixamo": {
        "Hips": "humanoid_root",
        "Spine": "vl5",
        "Spine1": "vt10",
        "Spine2": "vt1",
        "Neck": "vc4",
        "Head": "skullbase",
        **_LIMBS_MIXAMO,
    },
    # ACCAD (MoCap Female1): ToSpine is the lumbar joint, Spine1 carries neck and arms.
    "accad": {
        "Hips": "humanoid_root",
        "ToSpine": "vl5",
        "Spine": "vt10",
        "Spine1": "vt1",
        "Neck": "vc4",
        "Head": "skullbase",
        **_LIMBS_MIXAMO,
    },
    # CMU (31 joints): LHipJoint/RHipJoint, fingers and thumbs are ignored.
    "cmu": {
        "Hips": "humanoid_root",
        "LowerBack": "vl5",
        "Spine": "vt10",
        "Spine1": "vt1",
        "Neck": "vc4",
        "Neck1": "vc2",
        "Head": "skullbase",
        **_LIMBS_MIXAMO,
    },
    # Bandai Namco Research dataset-1: joint_Root is a static ground joint.
    "bandai": {
        "Hips": "humanoid_root",
        "Spine": "vl5",
        "Chest": "vt1",
        "Neck": "vc4",
        "Head": "skullbase",
        "Shoulder_L": "l_sternoclavicular",
        "UpperArm_L": "l_shoulder",
        "LowerArm_L": "l_elbow",
        "Hand_L": "l_radiocarpal",
        "Shoulder_R": "r_sternoclavicular",
        "UpperArm_R": "r_shoulder",
        "LowerArm_R": "r_elbow",
        "Hand_R": "r_radiocarpal",
        "UpperLeg_L": "l_hip",
        "LowerLeg_L": "l_knee",
        "Foot_L": "l_talocrural",
        "Toes_L": "l_metatarsophalangeal",
        "UpperLeg_R": "r_hip",
        "LowerLeg_R": "r_knee",
        "Foot_R": "r_talocrural",
        "Toes_R": "r_metatarsophalangeal",
    },
    # ReActIdle (Rigify-like): no hands, no toes.
    "rigify": {
        "pelvis": "humanoid_root",
        "spine": "vl5",
        "spine.001": "vt1",
        "neck": "vc4",
        "face": "skullbase",
        "head": "skullbase",
        "shoulder.L": "l_sternoclavicular",
        "upper_arm.L": "l_shoulder",
        "forearm.L": "l_elbow",
        "hand.L": "l_radiocarpal",
        "shoulder.R": "r_sternoclavicular",
        "upper_arm.R": "r_shoulder",
        "forearm.R": "r_elbow",
        "hand.R": "r_radiocarpal",
        "thigh.L": "l_hip",
        "shin.L": "l_knee",
        "foot.L": "l_talocrural",
        "toe.L": "l_metatarsophalangeal",
        "thigh.R": "r_hip",
        "shin.R": "r_knee",
        "foot.R": "r_talocrural",
        "toe.R": "r_metatarsophalangeal",
    },
}

#: Names that identify a profile on their own (tie-breakers for detect_profile).
_MARKERS: dict[str, tuple[str, ...]] = {
    "accad": ("ToSpine",),
    "cmu": ("LowerBack", "LHipJoint"),
    "bandai": ("joint_Root", "UpperArm_L"),
    "rigify": ("spine.001", "upper_arm.L"),
    "mixamo": ("Spine2",),
    "unity": ("LeftUpperArm", "UpperChest"),
    "hanim": ("humanoid_root", "HumanoidRoot"),
}


def strip_namespace(name: str) -> str:
    """``"mixamorig:LeftArm"`` -> ``"LeftArm"``; ``"Armature|Hips"`` -> ``"Hips"``."""
    for sep in (":", "|"):
        if sep in name:
            name = name.rsplit(sep, 1)[1]
    return name


def detect_profile(joint_names: Sequence[str]) -> str:
    """Name of the alias profile that maps most of ``joint_names``; markers break ties."""
    names = {strip_namespace(n) for n in joint_names}
    best, best_score = "hanim", -1.0
    for prof, table in PROFILES.items():
        score = float(sum(1 for n in names if n in table))
        score += 0.5 * sum(1 for m in _MARKERS.get(prof, ()) if m in names)
        if score > best_score:
            best, best_score = prof, score
    return best


def resolve_aliases(joint_names: Sequence[str], profile: str | None = None) -> dict[str, str]:
    """Map source joint names to canonical names with ``profile`` (detected if None).

    Returns ``{source_name: canonical_name}`` for the source joints we use; each canonical
    joint appears at most once (the first source joint in ``joint_names`` order wins).
    """
    prof = profile or detect_profile(joint_names)
    if prof not in PROFILES:
        raise KeyError(f"unknown skeleton profile {prof!r}; known: {sorted(PROFILES)}")
    table = dict(PROFILES[prof])
    stripped = [strip_namespace(n) for n in joint_names]
    if prof == "unity" and "UpperChest" not in stripped:
        table["Chest"] = "vt1"
    out: dict[str, str] = {}
    taken: set[str] = set()
    for raw, n in zip(joint_names, stripped, strict=True):
        c = table.get(n)
        if c is not None and c not in taken:
            out[raw] = c
            taken.add(c)
    return out


#: Unity HumanBodyBones name of each canonical joint (VMC output), where one exists.
HUMAN_BODY_BONES: dict[str, str] = {
    "humanoid_root": "Hips", "vl5": "Spine", "vt10": "Chest", "vt1": "UpperChest",
    "vc4": "Neck", "skullbase": "Head",
    **{v: k for k, v in _LIMBS_UNITY.items()},
}  # fmt: skip

"""Which source joint is which canonical joint: from the skeleton's structure, or a bone map.

Joint names are hints, not facts: ``LeftShoulder`` is the clavicle of a Unity or Mixamo
rig and the upper arm of others, ``Spine`` the lowest spine joint of one family and the
middle one of another. ``infer_mapping`` reads the mapping from the skeleton itself:

1. **Pelvis**: from the BVH root down through single-child joints (Bandai's static
   ``joint_Root`` above its hips) to the first joint with three or more child branches.
2. **Legs**: the longest mirrored pair of the pelvis's branches (the same number of
   joints, total bone lengths within ``PAIR_TOLERANCE``; ReActIdle's pelvis also carries
   a pair of one-joint markers); the **spine** is the largest other branch. Along each
   leg's path to its farthest end (the toes) the thigh and shin are the two longest
   consecutive bones: hip, knee, ankle; the next joint, if any, is the toe.
3. **Arms**: walking up the spine through single-child joints, the first joint with a
   mirrored pair of branches carries the arms (the *chest*, ``vt1``); the largest other
   branch is the neck, followed to its end: its joints are ``vc4``, ``vc2`` (first and
   last below the head) and the head (``skullbase``; a last joint named like an end
   marker, ``HeadTop_End``, is skipped). In each arm the *wrist* is found from the hand
   end (past a single chain of finger joints or markers, whose bones are shorter than
   35% of the arm's longest): the first joint whose children branch (fingers); else the
   last joint, unless its
   End Site is as long as a forearm (at least ``ELBOW_TIP_RATIO`` of the bone before it:
   ReActIdle's arms end at the forearm, whose End Site is the hand), when it is the
   elbow and there is no wrist. The elbow is the wrist's parent, the shoulder (upper
   arm) the elbow's parent, and a joint between the shoulder and the chest is the
   clavicle. The spine joints from the pelvis to the chest map onto ``vl5 .. vt1``
   spread evenly (first to ``vl5``, last to ``vt1``).
4. **Left and right** from the side: up is from the pelvis to the head, forward the
   feet's direction (ankle to toe, or to the foot's End Site), left = up x forward (the
   canonical frame: Y up, +Z forward, +X left); each pair's hips and shoulders are put
   on their side. This is read in the rest pose (the OFFSETs) when it stands (both legs
   within 30 degrees of straight down from the hips) with its feet pointing forward (a
   T-pose, our own skeleton), else in the first frame (Bandai's rest pose has
   every bone along +X; its clips start standing), and a pair counts only when it lies
   across the body (its separation at most ~70 degrees from the left axis). Only when
   neither pose tells do the names decide (the words ``Left``/``L`` and ``Right``/``R``:
   ``LeftArm``, ``shoulder.L``, ``UpperArm_R``, ``LHipJoint``).

``choose_mapping`` (what ``retarget`` uses): a name profile (``skeleton.PROFILES``,
detected) is kept when it maps both legs and agrees with the structure on every limb
joint and the root that both map (every shipped family: the profiles were tuned on
them); when it maps no legs or disagrees (a ``LeftShoulder`` that is an upper arm), the
structure decides. A *bone map* (``load_bone_map``: a TOML table ``source = canonical``,
written by ``save_bone_map`` or by hand) replaces both.
"""

from __future__ import annotations

import json
import os
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core.skeleton import (
    CANONICAL,
    PROFILES,
    detect_profile,
    resolve_aliases,
    strip_namespace,
)

__all__ = [
    "BoneMapError",
    "MappingChoice",
    "StructureError",
    "choose_mapping",
    "infer_mapping",
    "load_bone_map",
    "save_bone_map",
    "validate_bone_map",
]

#: Two branches are a mirrored pair when their total bone lengths agree within this share.
PAIR_TOLERANCE = 0.1
#: A last arm joint whose End Site is at least this share of the bone before it is an
#: elbow (its End Site is the wrist), not a wrist.
ELBOW_TIP_RATIO = 0.6
#: The feet give a forward direction when its horizontal part is this share of the foot.
MIN_FORWARD_SHARE = 0.3
_SPINE = ("vl5", "vl1", "vt10", "vt6", "vt1")
_LIMB_ROLES = ("hip", "knee", "talocrural", "metatarsophalangeal", "sternoclavicular",
               "shoulder", "elbow", "radiocarpal")  # fmt: skip
#: Names of tip markers (a joint that only marks where a bone ends).
_END_NAME = re.compile(r"(end|top|nub|tip|site)$", re.IGNORECASE)
#: Words of a joint name: "LeftUpLeg" -> Left Up Leg, "shoulder.L" -> shoulder L,
#: "LHipJoint" -> L Hip Joint.
_WORD = re.compile(r"[A-Z]+(?=[A-Z][a-z])|[A-Z]?[a-z]+|[A-Z]+|\d+")
#: A finger or marker joint: its bone is shorter than this share of the arm's longest.
_FINGER_SHARE = 0.35


class StructureError(ValueError):
    """The skeleton's structure does not show a humanoid (the message says what is missing)."""


class BoneMapError(ValueError):
    """A bad bone map file or table (the message says what is wrong)."""


@dataclass(frozen=True)
class MappingChoice:
    """The mapping ``retarget`` uses and where it came from.

    Attributes:
        mapping: source joint name -> canonical joint name.
        how: ``"bone-map"``, ``"structure"`` or the name profile (``"bandai"``, ...).
        note: why the structure was preferred, or "" (e.g. the names disagreed).
    """

    mapping: dict[str, str]
    how: str
    note: str = ""


def _children(parents: NDArray[np.int64]) -> list[list[int]]:
    kids: list[list[int]] = [[] for _ in range(len(parents))]
    for j, p in enumerate(parents):
        if p >= 0:
            kids[int(p)].append(j)
    return kids


def _side_hint(name: str) -> int:
    """+1 for a left name, -1 for a right one, 0 when the name does not say."""
    words = {w.lower() for w in _WORD.findall(strip_namespace(name))}
    return int(bool(words & {"left", "l"})) - int(bool(words & {"right", "r"}))


def infer_mapping(
    names: Sequence[str],
    parents: NDArray[np.int64],
    positions: NDArray[np.float64],
    tips: NDArray[np.float64],
    has_end: NDArray[np.bool_],
    rest: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
) -> dict[str, str]:
    """The mapping from the skeleton's structure (module docstring).

    Args:
        names: J source joint names.
        parents: ``(J,)`` parent indices, -1 for the root, topological order.
        positions: ``(J, 3)`` world joint positions in one frame (metres).
        tips: ``(J, 3)`` world End Site positions in that frame (rows without one: any).
        has_end: ``(J,)`` whether each joint has an End Site.
        rest: optional ``(positions, tips)`` of the skeleton's rest pose (its OFFSETs):
            the sides are read there first when it shows the feet pointing forward
            (a T-pose, our own skeleton), since a first frame may be any pose.

    Returns:
        ``{source name: canonical name}``.

    Raises:
        StructureError: no pelvis, legs, arms or neck can be found, or left from right.
    """
    par = np.asarray(parents, dtype=np.int64)
    pos = np.asarray(positions, dtype=np.float64)
    tip = np.asarray(tips, dtype=np.float64)
    ends = np.asarray(has_end, dtype=bool)
    nj = len(par)
    kids = _children(par)
    size = float(np.ptp(pos, axis=0).max()) if nj > 1 else 0.0
    eps = 1e-3 * max(size, 1e-9)
    end_len = np.where(ends, np.linalg.norm(tip - pos, axis=-1), 0.0)

    def bone(j: int, child: int | None) -> float:
        """Length of j's bone toward ``child`` (or its End Site)."""
        if child is None:
            return float(end_len[j])
        return float(np.linalg.norm(pos[child] - pos[j]))

    sub_cache: dict[int, list[int]] = {}

    def subtree(j: int) -> list[int]:
        if j not in sub_cache:
            out = [j]
            for k in kids[j]:
                out += subtree(k)
            sub_cache[j] = out
        return sub_cache[j]

    def total_length(j: int) -> float:
        """Bone lengths of the branch hanging from j, its link to its parent included."""
        s = subtree(j)
        return float(sum(np.linalg.norm(pos[k] - pos[par[k]]) for k in s) + end_len[s].sum())

    def extremities(j: int) -> NDArray[np.float64]:
        """World positions of every joint and End Site of the branch at j."""
        s = subtree(j)
        pts = [pos[s]]
        e = [k for k in s if ends[k]]
        if e:
            pts.append(tip[e])
        return np.concatenate(pts)

    def pairs(cands: list[int]) -> list[tuple[int, int]]:
        out = []
        for i, a in enumerate(cands):
            for b in cands[i + 1 :]:
                la, lb = total_length(a), total_length(b)
                if (len(subtree(a)) == len(subtree(b)) and max(la, lb) > eps
                        and abs(la - lb) <= PAIR_TOLERANCE * max(la, lb)):  # fmt: skip
                    out.append((a, b))
        return out

    # 1. pelvis
    pelvis = 0
    while len(kids[pelvis]) == 1:
        pelvis = kids[pelvis][0]
    if len(kids[pelvis]) < 3:
        raise StructureError(
            f"no pelvis: no joint below {names[0]} branches into two legs and a spine "
            f"({names[pelvis]} has {len(kids[pelvis])} child joint(s))"
        )
    # 2. legs: the longest mirrored pair, the spine the largest other branch
    leg_pairs = pairs(kids[pelvis])
    if not leg_pairs:
        raise StructureError(f"no legs: no two branches of {names[pelvis]} mirror each other")
    legs = max(leg_pairs, key=lambda p: total_length(p[0]))
    trunk = [k for k in kids[pelvis] if k not in legs]
    spine0 = max(trunk, key=lambda k: len(subtree(k)))

    # 3. the spine up to the branch that carries a mirrored pair: the arms
    spine = [spine0]
    arms: tuple[int, int] | None = None
    neck0: int | None = None
    j = spine0
    while True:
        ch = kids[j]
        if not ch:
            break
        if len(ch) == 1:
            j = ch[0]
            spine.append(j)
            continue
        arm_pairs = pairs(ch)
        if arm_pairs:
            arms = max(arm_pairs, key=lambda p: total_length(p[0]))
            others = [k for k in ch if k not in arms]
            neck0 = max(others, key=lambda k: len(subtree(k))) if others else None
            break
        j = max(ch, key=lambda k: len(subtree(k)))  # a side branch (a prop): go on up
        spine.append(j)
    if arms is None:
        raise StructureError(f"no arms: no joint of the spine from {names[spine0]} carries "
                             "two branches that mirror each other")  # fmt: skip
    if neck0 is None:
        raise StructureError(f"no neck: {names[spine[-1]]} carries the arms and nothing else")
    neck = [neck0]
    while kids[neck[-1]]:
        neck.append(max(kids[neck[-1]], key=lambda k: len(subtree(k))))
    if len(neck) > 1 and not kids[neck[-1]] and _END_NAME.search(strip_namespace(
            names[neck[-1]])):  # fmt: skip
        neck.pop()  # HeadTop_End: a marker of the head's top, not a joint of its own

    def leg_chain(root: int) -> tuple[int, int, int, int | None]:
        path = [root]
        while kids[path[-1]]:  # toward the end farthest from the hip: the toes

            def reach(k: int) -> float:
                return float(np.linalg.norm(extremities(k) - pos[root], axis=-1).max())

            path.append(max(kids[path[-1]], key=reach))
        if len(path) < 3:
            raise StructureError(f"the leg from {names[root]} has fewer than 3 joints")
        nxt: list[int | None] = [*path[1:], None]
        lens = [bone(a, b) for a, b in zip(path, nxt, strict=True)]
        i = max(range(len(path) - 2), key=lambda k: lens[k] + lens[k + 1])
        toe = path[i + 3] if i + 3 < len(path) else None
        if toe is not None and _END_NAME.search(strip_namespace(names[toe])) and not kids[toe]:
            toe = None
        return path[i], path[i + 1], path[i + 2], toe

    def arm_chain(root: int) -> tuple[int | None, int, int, int | None]:
        path = [root]
        while len(kids[path[-1]]) == 1:
            path.append(kids[path[-1]][0])
        # a single chain of finger joints or end markers past the hand: not the arm
        links = [float(np.linalg.norm(pos[k] - pos[par[k]])) for k in path]
        longest = max(links[1:], default=0.0)
        while len(path) > 3 and links[-1] < _FINGER_SHARE * longest:
            path.pop()
            links.pop()
        last = path[-1]
        if kids[last]:  # fingers branch here: the wrist
            wrist: int | None = last
        elif (len(path) >= 2 and ends[last]
              and end_len[last] >= ELBOW_TIP_RATIO * bone(path[-2], last)):  # fmt: skip
            wrist = None  # the End Site is the hand: the last joint is the elbow
        else:
            wrist = last
        elbow_i = len(path) - (2 if wrist is not None else 1)
        if elbow_i < 1:
            raise StructureError(f"the arm from {names[root]} has no upper arm and forearm")
        clav = path[elbow_i - 2] if elbow_i >= 2 else None
        return clav, path[elbow_i - 1], path[elbow_i], wrist

    leg_roles = [leg_chain(k) for k in legs]
    arm_roles = [arm_chain(k) for k in arms]

    # 4. left and right: in the rest pose if it shows the feet forward, else this frame
    head = neck[-1]

    def left_axis_of(p: NDArray[np.float64], t: NDArray[np.float64], standing: bool
                     ) -> NDArray[np.float64] | None:  # fmt: skip
        up = p[head] - p[pelvis]
        if np.linalg.norm(up) <= eps:
            return None
        up = up / np.linalg.norm(up)
        if standing:  # only a pose whose legs hang below the hips tells the sides
            for hip, _, ankle, _ in leg_roles:
                leg = p[ankle] - p[hip]
                if float(leg @ up) > -np.cos(np.radians(30.0)) * float(np.linalg.norm(leg)):
                    return None
        fwd = np.zeros(3)
        foot_len = 0.0
        for _, _, ankle, toe in leg_roles:
            if toe is not None:
                v = p[toe] - p[ankle]
            elif ends[ankle]:
                v = t[ankle] - p[ankle]
            else:
                continue
            fwd += v
            foot_len += float(np.linalg.norm(v))
        flat = fwd - up * float(fwd @ up)
        if foot_len > eps and np.linalg.norm(flat) >= MIN_FORWARD_SHARE * foot_len:
            return np.asarray(np.cross(up, flat / np.linalg.norm(flat)))
        return None

    frames = ([(*rest, True)] if rest is not None else []) + [(pos, tip, False)]
    axes = [(p, a) for p, t, st in frames if (a := left_axis_of(p, t, st)) is not None]

    def order(branches: tuple[int, int], at: tuple[int, int], what: str) -> tuple[int, int]:
        """(0, 1) if ``branches[0]`` is the left one, else (1, 0): the joints ``at`` (one
        per branch) are put on their side, or else the names of the branches decide."""
        for p, axis in axes:
            d = float((p[at[0]] - p[at[1]]) @ axis)
            if abs(d) > 0.3 * float(np.linalg.norm(p[at[0]] - p[at[1]])) and abs(d) > eps:
                return (0, 1) if d > 0 else (1, 0)
        h = [sum(_side_hint(names[k]) for k in subtree(b)) for b in branches]
        if h[0] != h[1]:
            return (0, 1) if h[0] > h[1] else (1, 0)
        raise StructureError(f"cannot tell the left {what} from the right: the feet give no "
                             "forward direction and the names no side")  # fmt: skip

    lo = order(legs, (leg_roles[0][0], leg_roles[1][0]), "leg")
    ao = order(arms, (arm_roles[0][1], arm_roles[1][1]), "arm")

    out: dict[int, str] = {pelvis: "humanoid_root"}
    for side, i in zip("lr", lo, strict=True):
        hip, knee, ankle, toe = leg_roles[i]
        out.update({hip: f"{side}_hip", knee: f"{side}_knee", ankle: f"{side}_talocrural"})
        if toe is not None:
            out[toe] = f"{side}_metatarsophalangeal"
    for side, i in zip("lr", ao, strict=True):
        clav, shoulder, elbow, wrist = arm_roles[i]
        out.update({shoulder: f"{side}_shoulder", elbow: f"{side}_elbow"})
        if clav is not None:
            out[clav] = f"{side}_sternoclavicular"
        if wrist is not None:
            out[wrist] = f"{side}_radiocarpal"
    m = len(spine)
    k = min(m, len(_SPINE))
    if k == 1:
        out.setdefault(spine[-1], "vt1")
    else:  # first to vl5, last to vt1, the others spread evenly between
        for i in range(k):
            out.setdefault(spine[round(i * (m - 1) / (k - 1))], _SPINE[round(i * 4 / (k - 1))])
    below_head = neck[:-1]
    if below_head:
        out[below_head[0]] = "vc4"
        if len(below_head) > 1:
            out[below_head[-1]] = "vc2"
    out[head] = "skullbase"
    if len(set(out.values())) != len(out):
        raise StructureError("two source joints took one canonical role")
    return {names[j]: c for j, c in sorted(out.items())}


def _roles_agree(names_map: Mapping[str, str], struct: Mapping[str, str]) -> str:
    """ "" when the name profile agrees with the structure on the root and the limbs, else
    the first disagreement."""
    limb = {"humanoid_root"} | {f"{s}_{r}" for s in "lr" for r in _LIMB_ROLES}
    inv_s = {c: s for s, c in struct.items()}
    for src, c in names_map.items():
        s_role = struct.get(src)
        if c in limb and c in inv_s and inv_s[c] != src:
            return f"the names make {src} the {c}, its structure {inv_s[c]}"
        if s_role is not None and s_role in limb and s_role != c:
            return f"the names make {src} the {c}, its structure the {s_role}"
    return ""


def _has_legs(mapping: Mapping[str, str]) -> bool:
    have = set(mapping.values())
    need = {"humanoid_root"} | {f"{s}_{r}" for s in "lr" for r in ("hip", "knee", "talocrural")}
    return need <= have


def choose_mapping(
    names: Sequence[str],
    parents: NDArray[np.int64],
    positions: NDArray[np.float64],
    tips: NDArray[np.float64],
    has_end: NDArray[np.bool_],
    profile: str | None = None,
    bone_map: Mapping[str, str] | None = None,
    rest: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
) -> MappingChoice:
    """The mapping to retarget with (module docstring).

    ``profile``: a ``skeleton.PROFILES`` name (names decide), ``"structure"`` (the
    structure decides), or None (automatic). ``bone_map`` overrides everything; it is
    checked with ``validate_bone_map``. ``rest``: see ``infer_mapping``.

    Raises:
        BoneMapError: a bone map naming joints the skeleton does not have.
        StructureError: neither the names nor the structure give a skeleton with legs.
        KeyError: an unknown profile name.
    """
    if bone_map is not None:
        bm = validate_bone_map(bone_map)
        missing = [s for s in bm if s not in names]
        if missing:
            raise BoneMapError(f"the bone map names joints the skeleton does not have: "
                               f"{', '.join(missing[:6])}")  # fmt: skip
        return MappingChoice(dict(bm), "bone-map")
    if profile is not None and profile != "structure" and profile not in PROFILES:
        raise KeyError(f"unknown skeleton profile {profile!r}; known: {sorted(PROFILES)}")
    struct: dict[str, str] | None = None
    why = ""
    try:
        struct = infer_mapping(names, parents, positions, tips, has_end, rest)
    except StructureError as e:
        why = str(e)
    if profile == "structure":
        if struct is None:
            raise StructureError(why)
        return MappingChoice(struct, "structure")
    prof = profile or detect_profile(names)
    by_name = resolve_aliases(names, prof)
    if profile is not None or struct is None:
        if profile is None and not _has_legs(by_name):
            raise StructureError(
                f"profile {prof!r} maps no legs ({', '.join(list(names)[:6])}, ...) and the "
                f"structure does not help: {why}"
            )
        return MappingChoice(by_name, prof)
    if _has_legs(by_name):
        clash = _roles_agree(by_name, struct)
        if not clash:
            return MappingChoice(by_name, prof)
        return MappingChoice(struct, "structure", clash)
    return MappingChoice(struct, "structure", f"profile {prof!r} maps no legs")


# ---------------------------------------------------------------------------- files


def _canonical_name(name: str) -> str | None:
    return PROFILES["hanim"].get(name)


def validate_bone_map(table: Mapping[str, str]) -> dict[str, str]:
    """``{source: canonical}`` with canonical (or H-Anim 1.1) names, each at most once.

    Returns the table with canonical names. Raises ``BoneMapError``.
    """
    out: dict[str, str] = {}
    seen: dict[str, str] = {}
    for src, dst in table.items():
        if not isinstance(src, str) or not isinstance(dst, str) or not src:
            raise BoneMapError(f"bone map entries are names (text), got {src!r} = {dst!r}")
        c = _canonical_name(dst)
        if c is None:
            raise BoneMapError(f"{src} = {dst!r}: not a canonical joint; expected one of "
                               f"{', '.join(CANONICAL.names)}")  # fmt: skip
        if c in seen:
            raise BoneMapError(f"{seen[c]} and {src} are both mapped to {c}")
        seen[c] = src
        out[src] = c
    if not out:
        raise BoneMapError("the bone map maps no joint")
    return out


def load_bone_map(path: str | os.PathLike[str]) -> dict[str, str]:
    """Read a bone map: TOML with ``version = 1`` and a ``[joints]`` table of
    ``"source name" = "canonical name"``. Raises ``BoneMapError`` (one line)."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            data = tomllib.load(f)
    except OSError as e:
        raise BoneMapError(f"{p}: {e.strerror or e}") from e
    except tomllib.TOMLDecodeError as e:
        raise BoneMapError(f"{p}: not valid TOML ({e})") from e
    if data.get("version", 1) != 1:
        raise BoneMapError(f"{p}: version must be 1, got {data.get('version')!r}")
    joints = data.get("joints")
    if not isinstance(joints, dict):
        raise BoneMapError(f'{p}: a [joints] table of "source" = "canonical" is required')
    try:
        return validate_bone_map(joints)
    except BoneMapError as e:
        raise BoneMapError(f"{p}: {e}") from None


def save_bone_map(path: str | os.PathLike[str], mapping: Mapping[str, str],
                  source: str = "", how: str = "") -> None:  # fmt: skip
    """Write ``mapping`` as a bone map file that ``load_bone_map`` reads back."""
    bm = validate_bone_map(mapping)
    order = {n: i for i, n in enumerate(CANONICAL.names)}
    lines = ["# posecast bone map: source joint = canonical joint (posecast convert --bone-map)"]
    if source:
        lines.append(f"# from {source}" + (f" ({how})" if how else ""))
    lines += ["version = 1", "", "[joints]"]
    for src, dst in sorted(bm.items(), key=lambda kv: order[kv[1]]):
        lines.append(f"{json.dumps(src)} = {json.dumps(dst)}")
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")

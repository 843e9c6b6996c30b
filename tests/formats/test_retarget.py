"""formats/retarget.py: ground truth on synthetic skeletons, invariances, real data."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from posecast.engine.core import rotations as R
from posecast.engine.core.kinematics import (
    canonical_end_positions,
    fk_canonical,
    forward_kinematics,
)
from posecast.engine.core.skeleton import CANONICAL
from posecast.formats.bvh import BVHMotion, read_bvh
from posecast.formats.retarget import (
    RetargetError,
    bone_direction_errors,
    retarget,
)

I = CANONICAL.index
NC = CANONICAL.num_joints


def _angle(a: np.ndarray, b: np.ndarray | None = None) -> np.ndarray:
    """Rotation angle of ``a`` (or ``a^-1 b``) in radians, accurate near 0 (unlike arccos(w))."""
    q = np.asarray(a, np.float64)
    if b is not None:
        q = R.quat_mul(R.quat_conj(q), np.asarray(b, np.float64))
    return np.asarray(2 * np.arctan2(np.linalg.norm(q[..., 1:], axis=-1), np.abs(q[..., 0])))


#: ~20 clips covering every set: standing starts, gestures, locomotion, lying, T-pose.
SAMPLE = (
    "reactidle/acted/001_acted.bvh",
    "reactidle/acted/003_acted.bvh",
    "reactidle/genuine/003_genuine.bvh",
    "reactidle/genuine/008_genuine.bvh",
    "accad-female1/Female1_A01_Stand.bvh",
    "accad-female1/Female1_A02_Sway.bvh",
    "accad-female1/Female1_D2_Wait.bvh",
    "accad-female1/Female1_D3_ConversationGestures.bvh",
    "accad-female1/Female1_B03_Walk1.bvh",
    "accad-female1/Female1_A09_LieT2.bvh",
    "accad-female1/Female1_D6_CartWheel.bvh",
    "bandai-namco/dataset-1/data/dataset-1_bow_normal_001.bvh",
    "bandai-namco/dataset-1/data/dataset-1_bye_happy_001.bvh",
    "bandai-namco/dataset-1/data/dataset-1_guide_sad_001.bvh",
    "bandai-namco/dataset-1/data/dataset-1_byebye_proud_001.bvh",
    "bandai-namco/dataset-1/data/dataset-1_respond_normal_001.bvh",
    "bandai-namco/dataset-1/data/dataset-1_dash_childish_001.bvh",
    "bandai-namco/dataset-1/data/dataset-1_dance-short_normal_001.bvh",
    "bandai-namco/dataset-1/data/dataset-1_walk-left_tired_001.bvh",
    "cmu/01_01.bvh",
)
#: Clips whose first frame is a person standing upright (for the facing check).
STANDING = {s for s in SAMPLE if "reactidle" in s or "A01" in s or "A02" in s or "D2" in s
            or any(g in s for g in ("_bow_", "_bye_", "_guide_", "_respond_"))}  # fmt: skip


# --------------------------------------------------------------------------- synthetic


def _random_locals(rng: np.random.Generator, frames: int, spread: float) -> np.ndarray:
    """``(F, 25, 4)`` smooth random local rotations, frame 0 the rest pose (identity)."""
    t = np.linspace(0.0, 1.0, frames)[:, None, None]
    axes = rng.normal(size=(1, NC, 3))
    wobble = rng.normal(size=(1, NC, 3))
    r = spread * (t * axes + 0.3 * np.sin(6 * t) * wobble)
    return np.asarray(R.quat_from_expmap(r))


def _as_source(locals_c: np.ndarray, root: np.ndarray, orients: np.ndarray) -> BVHMotion:
    """The canonical motion as a BVH with other bone frames ("joint orients" C_j).

    A source joint's frame is the canonical one turned by C_j: G_s = G_c * C_j, so the
    local rotations become inv(C_parent) L C_j and offsets inv(C_parent) * offset. The
    rest pose of this source has no bone along the canonical directions (like Bandai's).
    """
    par = CANONICAL.parents
    c_par = np.concatenate([R.quat_identity((1,)), orients[par[1:]]])
    loc = R.quat_mul(R.quat_mul(R.quat_conj(c_par), locals_c), orients)
    off = R.quat_rotate(R.quat_conj(c_par), CANONICAL.offsets)
    end = R.quat_rotate(R.quat_conj(orients), CANONICAL.end_offsets)
    pos = np.broadcast_to(off, (len(root), NC, 3)).copy()
    pos[:, 0] = root
    return BVHMotion(
        names=list(CANONICAL.names), parents=par.copy(), offsets=off, end_offsets=end,
        has_end=np.array([not CANONICAL.children(j) for j in range(NC)]),
        channels=[["Xrotation", "Yrotation", "Zrotation"]] * NC, fps=30.0,
        positions=pos, rotations=loc, source="synthetic.bvh", scale=1.0,
    )  # fmt: skip


def test_recovers_the_canonical_motion_from_a_reoriented_skeleton() -> None:
    rng = np.random.default_rng(11)
    truth = _random_locals(rng, 40, 1.0)
    root = np.stack([np.linspace(0, 1, 40), 0.95 + 0.05 * np.sin(np.arange(40)), np.zeros(40)], 1)
    orients = R.quat_from_expmap(rng.normal(0, 1.5, (NC, 3)))
    src = _as_source(truth, root, orients)
    res = retarget(src)
    assert res.profile == "hanim" and res.scale == pytest.approx(1.0) and not res.exact
    assert res.rotations.dtype == np.float32 and res.root_pos.dtype == np.float32
    err = _angle(res.rotations.astype(np.float64), truth)
    assert float(err.max()) < 1e-5
    np.testing.assert_allclose(res.root_pos[:, [0, 2]], root[:, [0, 2]], atol=1e-6)
    lift = res.root_pos[:, 1] - root[:, 1]
    np.testing.assert_allclose(lift, lift[0], atol=1e-6)  # only the floor offset differs


def test_a_canonical_source_is_copied_exactly() -> None:
    """Our own skeleton needs no correspondence: whatever frame 0 is (here raised, twisted
    arms and a turned root), the rotations come back as given and the root unlifted; at
    other proportions the root is scaled by the leg ratio; a bone turned by more than the
    tolerance makes it another skeleton."""
    rng = np.random.default_rng(12)
    truth = R.quat_from_expmap(rng.normal(0, 0.9, (30, NC, 3)))
    root = np.stack([np.linspace(1, 2, 30), np.full(30, 0.5), np.zeros(30)], 1)
    src = _as_source(truth, root, R.quat_identity((NC,)))
    res = retarget(src)
    assert res.exact and res.scale == 1.0 and res.profile == "hanim"
    assert float(_angle(res.rotations.astype(np.float64), truth).max()) < 1e-6
    np.testing.assert_allclose(res.root_pos, root, atol=1e-6)
    big = BVHMotion(**{**src.__dict__, "offsets": 1.3 * src.offsets,
                       "positions": 1.3 * src.positions})  # fmt: skip
    res = retarget(big)
    assert res.exact and res.scale == pytest.approx(1 / 1.3)
    np.testing.assert_allclose(res.root_pos, root, atol=1e-6)
    assert float(_angle(res.rotations.astype(np.float64), truth).max()) < 1e-6
    bent = src.offsets.copy()
    bent[I["l_elbow"]] = R.quat_rotate(R.quat_from_expmap([0.0, 0.0, np.radians(3)]),
                                       bent[I["l_elbow"]])  # fmt: skip
    pos = np.broadcast_to(bent, src.positions.shape).copy()
    pos[:, 0] = root
    assert not retarget(BVHMotion(**{**src.__dict__, "offsets": bent, "positions": pos})).exact
    moving = src.positions.copy()
    moving[5:, I["vt6"], 1] += 0.01  # an animated translation below the root
    assert not retarget(BVHMotion(**{**src.__dict__, "positions": moving})).exact


def test_joint_orients_do_not_change_the_result_on_real_data(mocap_dir: Path) -> None:
    """Re-expressing a real skeleton's bone frames (what Maya's joint orients do)."""
    for rel in ("accad-female1/Female1_D3_ConversationGestures.bvh", "cmu/01_01.bvh"):
        m = read_bvh(mocap_dir / rel)
        m = _slice(m, 0, 400)
        rng = np.random.default_rng(5)
        c = R.quat_from_expmap(rng.normal(0, 2.0, (m.num_joints, 3)))
        c_par = np.concatenate([R.quat_identity((1,)), c[m.parents[1:]]])
        turned = BVHMotion(
            names=m.names, parents=m.parents, offsets=R.quat_rotate(R.quat_conj(c_par), m.offsets),
            end_offsets=R.quat_rotate(R.quat_conj(c), m.end_offsets), has_end=m.has_end,
            channels=m.channels, fps=m.fps,
            positions=np.concatenate([m.positions[:, :1], R.quat_rotate(
                R.quat_conj(c_par[1:]), m.positions[:, 1:])], axis=1),
            rotations=R.quat_mul(R.quat_mul(R.quat_conj(c_par), m.rotations), c),
            source=m.source, scale=m.scale,
        )  # fmt: skip
        a, b = retarget(m), retarget(turned)
        assert float(_angle(a.rotations, b.rotations).max()) < 2e-3  # float32 output
        np.testing.assert_allclose(a.root_pos, b.root_pos, atol=1e-5)


def _reduced_source(rng: np.random.Generator, frames: int) -> tuple[BVHMotion, list[str]]:
    """A ReActIdle-like skeleton: 2 spine joints, no vc2, no hands, no toes."""
    keep = [n for n in CANONICAL.names if n not in ("vl1", "vt10", "vt6", "vc2")]
    keep = [n for n in keep if "radiocarpal" not in n and "metatarso" not in n]
    rest = CANONICAL.rest_positions()
    idx = [I[n] for n in keep]
    parents = []
    for n in keep:
        p = int(CANONICAL.parents[I[n]])
        while p >= 0 and CANONICAL.names[p] not in keep:
            p = int(CANONICAL.parents[p])
        parents.append(keep.index(CANONICAL.names[p]) if p >= 0 else -1)
    par = np.array(parents)
    off = np.zeros((len(keep), 3))
    off[1:] = rest[idx[1:]] - rest[[idx[p] for p in par[1:]]]
    end = np.zeros_like(off)
    for k, n in enumerate(keep):  # bone tips where the canonical chain continues
        kids = [c for c in CANONICAL.children(I[n]) if CANONICAL.names[c] not in keep]
        if n.endswith(("elbow", "talocrural")):
            end[k] = CANONICAL.offsets[kids[0]]
        elif n == "skullbase":
            end[k] = CANONICAL.end_offsets[I[n]]
    q = R.quat_from_expmap(rng.normal(0, 0.5, (frames, len(keep), 3)))
    q[0] = R.quat_identity((len(keep),))
    pos = np.broadcast_to(off, (frames, len(keep), 3)).copy()
    pos[:, 0] = [0.0, 0.95, 0.0]
    m = BVHMotion(
        names=keep, parents=par, offsets=off, end_offsets=end, has_end=np.any(end != 0, 1),
        channels=[["Zrotation", "Xrotation", "Yrotation"]] * len(keep), fps=24.0,
        positions=pos, rotations=q, source="reduced.bvh", scale=1.0,
    )  # fmt: skip
    return m, keep


def test_missing_spine_and_neck_joints_share_the_bend_evenly() -> None:
    m, keep = _reduced_source(np.random.default_rng(2), 30)
    res = retarget(m, profile="hanim")
    loc = res.rotations.astype(np.float64)
    # vl5 -> vl1 -> vt10 -> vt6 -> vt1: the four locals below vl5 are one rotation q
    for a, b in (("vl1", "vt10"), ("vt10", "vt6"), ("vt6", "vt1")):
        assert float(_angle(loc[:, I[a]], loc[:, I[b]]).max()) < 1e-4
    assert float(_angle(loc[:, I["vc2"]], loc[:, I["skullbase"]]).max()) < 1e-4
    # unmapped ends keep local identity
    for n in ("l_radiocarpal", "r_radiocarpal", "l_metatarsophalangeal"):
        assert float(_angle(loc[:, I[n]]).max()) < 1e-6
    # the chest and head keep the source's global orientation (rest = reference here)
    gc, _ = fk_canonical(res.root_pos.astype(np.float64), loc)
    gs, _ = forward_kinematics(m.parents, m.positions, m.root_positions, m.rotations)
    for n in ("vt1", "skullbase", "l_elbow", "r_knee"):
        assert float(_angle(gc[:, I[n]], gs[:, keep.index(n)]).max()) < 1e-4
    # every chord, tip and bone follows its source bone
    checks = {b.name: b for b in bone_direction_errors(m, res)}
    for name in ("vl5->vt1", "vc4->skullbase", "l_elbow->tip", "l_talocrural->tip"):
        assert checks[name].kind in ("chain", "end")
        assert float(checks[name].degrees.max()) < 0.05, name


# --------------------------------------------------------------------------- real data


def _slice(m: BVHMotion, a: int, b: int) -> BVHMotion:
    return BVHMotion(
        names=m.names, parents=m.parents, offsets=m.offsets, end_offsets=m.end_offsets,
        has_end=m.has_end, channels=m.channels, fps=m.fps, positions=m.positions[a:b],
        rotations=m.rotations[a:b], source=m.source, scale=m.scale,
    )  # fmt: skip


@pytest.fixture(scope="module")
def sample(mocap_dir: Path) -> dict[str, tuple[BVHMotion, object]]:
    out: dict[str, tuple[BVHMotion, object]] = {}
    for rel in SAMPLE:
        m = _slice(read_bvh(mocap_dir / rel), 0, 1200)  # 50 s of ReActIdle, 10 s of CMU
        out[rel] = (m, retarget(m))
    return out


_PROFILE = {"reactidle": "rigify", "accad-female1": "accad", "bandai-namco": "bandai",
            "cmu": "cmu"}  # fmt: skip


@pytest.mark.parametrize("rel", SAMPLE)
def test_bone_directions_match_the_source(rel: str, sample: dict) -> None:
    m, res = sample[rel]
    assert res.profile == _PROFILE[rel.split("/")[0]]
    assert res.rotations.shape == (m.num_frames, NC, 4) and res.root_pos.shape == (m.num_frames, 3)
    assert np.all(np.isfinite(res.rotations)) and np.all(np.isfinite(res.root_pos))
    checks = bone_direction_errors(m, res)
    exact = [c for c in checks if c.kind != "branch"]
    branch = [c for c in checks if c.kind == "branch"]
    assert len(exact) >= 12 and len(branch) >= 2  # CMU: chest children sit on the chest
    for c in exact:  # chains, chords and tips follow their source bone
        assert float(c.degrees.max()) < 0.5, (c.name, c.source, float(c.degrees.max()))
    for c in branch:  # root/chest to several children: a constant best-fit offset
        drift = np.abs(c.degrees - c.degrees[0])
        assert float(np.percentile(drift, 99)) < 5.0, c.name
        assert float(drift.max()) < 12.0, c.name


@pytest.mark.parametrize("rel", sorted(STANDING))
def test_standing_reference_faces_where_the_feet_point(rel: str, sample: dict) -> None:
    """Independent of the mapping's own geometry: heading from the toes, up from gravity."""
    m, res = sample[rel]
    gs, ps = forward_kinematics(m.parents, m.positions[:1], m.root_positions[:1], m.rotations[:1])
    tips = ps + R.quat_rotate(gs, m.end_offsets)
    inv = {c: m.index(s) for s, c in res.mapping.items()}
    fwd = np.zeros(3)
    for s in "lr":
        a = inv[f"{s}_talocrural"]
        toe = inv.get(f"{s}_metatarsophalangeal")
        fwd += (ps[0, toe] if toe is not None else tips[0, a]) - ps[0, a]
    gc, pc = fk_canonical(res.root_pos[:1].astype(np.float64), res.rotations[:1].astype(np.float64))
    heading = float(R.quat_yaw(gc[0, 0]))
    d_yaw = np.degrees(np.angle(np.exp(1j * (heading - np.arctan2(fwd[0], fwd[2])))))
    assert abs(d_yaw) < 30.0
    up = R.quat_rotate(gc[0, 0], np.array([0.0, 1.0, 0.0]))
    assert up[1] > np.cos(np.radians(30.0))
    # left is left: the canonical left hand and foot are on the source's left side
    side = np.cross(np.array([0.0, 1.0, 0.0]), fwd)  # +X when facing +Z
    for s, sign in (("l", 1.0), ("r", -1.0)):
        assert sign * np.dot(pc[0, I[f"{s}_elbow"]] - pc[0, 0], side) > 0
        assert sign * np.dot(ps[0, inv[f"{s}_elbow"]] - ps[0, inv["humanoid_root"]], side) > 0


@pytest.mark.parametrize("rel", SAMPLE)
def test_feet_on_the_floor_and_limbs_where_the_source_has_them(rel: str, sample: dict) -> None:
    m, res = sample[rel]
    gc, pc = fk_canonical(res.root_pos.astype(np.float64), res.rotations.astype(np.float64))
    tc = canonical_end_positions(gc, pc)
    gs, ps = forward_kinematics(m.parents, m.positions, m.root_positions, m.rotations)
    ts = ps + R.quat_rotate(gs, m.end_offsets)
    inv = {c: m.index(s) for s, c in res.mapping.items()}
    feet = [f"{s}_{n}" for s in "lr" for n in ("talocrural", "metatarsophalangeal")]
    can_low = np.minimum(
        pc[:, [I[f] for f in feet], 1].min(1), tc[:, [I[f] for f in feet], 1].min(1)
    )
    sf = [inv[f] for f in feet if f in inv]
    src_low = res.scale * np.minimum(ps[:, sf, 1].min(1), ts[:, sf, 1].min(1))
    # the source's floor need not be y = 0 (ReActIdle's is at -0.67 m): its own 1st percentile
    src_low -= np.percentile(src_low, 1.0)
    # the feet leave and touch the floor with the source's (other foot shapes: centimetres)
    assert float(np.abs(can_low - src_low).max()) < 0.06
    assert abs(float(np.percentile(can_low, 1.0))) < 1e-6
    for n, tol in (("l_talocrural", 0.1), ("r_talocrural", 0.1), ("l_elbow", 0.3),
                   ("r_elbow", 0.3), ("skullbase", 0.3)):  # fmt: skip
        can = pc[:, I[n]] - pc[:, 0]
        src = res.scale * (ps[:, inv[n]] - ps[:, inv["humanoid_root"]])
        # legs are scaled to match; spine and shoulder proportions differ by up to 0.25 m
        assert float(np.percentile(np.linalg.norm(can - src, axis=-1), 99)) < tol, n


def test_family_reference_is_shared(mocap_dir: Path) -> None:
    data = mocap_dir / "bandai-namco" / "dataset-1" / "data"
    ref = read_bvh(data / "dataset-1_bow_normal_001.bvh")
    other = read_bvh(data / "dataset-1_bye_sad_001.bvh")
    own = retarget(ref)
    shared_self = retarget(ref, reference=(ref, 0))
    np.testing.assert_array_equal(own.rotations, shared_self.rotations)
    shared = retarget(other, reference=(ref, 0))
    for c in bone_direction_errors(other, shared, reference=(ref, 0)):
        if c.kind != "branch":
            assert float(c.degrees.max()) < 0.5, c.name
    # a shared reference differs from the clip's own first frame, but not by much
    alone = retarget(other)
    assert 0 < float(_angle(alone.rotations[0], shared.rotations[0]).max()) < np.pi


def test_retarget_is_fast_enough(mocap_dir: Path) -> None:
    big = read_bvh(mocap_dir / "reactidle" / "acted" / "003_acted.bvh")
    t = time.perf_counter()
    retarget(big)
    assert time.perf_counter() - t < 3.0  # ~0.3 s on an idle machine for 3,883 frames


# --------------------------------------------------------------------------- errors


def _tiny(names: list[str], parents: list[int], frames: int = 3) -> BVHMotion:
    n = len(names)
    off = np.tile([[0.0, 0.2, 0.0]], (n, 1))
    off[0] = 0
    return BVHMotion(
        names=names, parents=np.array(parents), offsets=off, end_offsets=np.zeros((n, 3)),
        has_end=np.zeros(n, bool), channels=[[] for _ in names], fps=30.0,
        positions=np.broadcast_to(off, (frames, n, 3)).copy(),
        rotations=R.quat_identity((frames, n)), source="tiny.bvh", scale=1.0,
    )  # fmt: skip


def test_errors() -> None:
    with pytest.raises(
        RetargetError,
        match=r"tiny\.bvh: profile 'hanim' maps no legs .*"
        r"the structure does not help: no pelvis",
    ):
        retarget(_tiny(["a", "b"], [-1, 0]))
    with pytest.raises(RetargetError, match=r"tiny\.bvh: no joint maps to humanoid_root"):
        retarget(_tiny(["a", "b"], [-1, 0]), profile="hanim")
    with pytest.raises(RetargetError, match=r"unknown skeleton profile 'nope'"):
        retarget(_tiny(["a", "b"], [-1, 0]), profile="nope")
    with pytest.raises(RetargetError, match=r"tiny\.bvh: the motion has no frames"):
        retarget(_tiny(["Hips", "b"], [-1, 0], frames=0))
    legless = _tiny(["Hips", "Spine", "LeftUpLeg"], [-1, 0, 0])
    with pytest.raises(RetargetError, match=r"maps no l_hip, l_knee and l_talocrural: both legs"):
        retarget(legless, profile="mixamo")
    names = ["Hips", "LeftUpLeg", "LeftLeg", "LeftFoot", "RightUpLeg", "RightLeg", "RightFoot",
             "Spine"]  # fmt: skip
    ok = _tiny(names, [-1, 0, 1, 2, 0, 4, 5, 0])
    with pytest.raises(RetargetError, match=r"reference frame 9 is outside tiny\.bvh's 3 frames"):
        retarget(ok, reference=(ok, 9))
    with pytest.raises(RetargetError, match=r"the reference tiny\.bvh has a different skeleton"):
        retarget(ok, reference=(legless, 0))
    # LeftLeg hangs from the hips, not from LeftUpLeg: the chain cannot be followed
    crossed = _tiny(names, [-1, 0, 0, 2, 0, 4, 5, 0])
    with pytest.raises(RetargetError, match=r"LeftLeg \(l_knee\) is not below LeftUpLeg"):
        retarget(crossed, profile="mixamo")
    assert isinstance(RetargetError("x"), ValueError)

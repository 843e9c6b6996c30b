"""Assembling a MotionDB from annotated clips: resampling, placement, exp maps, contacts, PCA.

``assemble`` is the one place where clips of any origin (retargeted motion capture, the
procedural starter set) become the shared database, so every database is prepared the
same way:

1. **Resample** each clip to the database rate (30 Hz by default): linear interpolation
   of the root, slerp of the joint rotations; sync-point frames are rescaled.
   **Ease-out**: a clip whose last frame the idle engine holds (REST, TRANSITION,
   SUPPLEMENTAL) and which still moves at its end (a joint faster than ``EASE_SPEED``
   or the root faster than ``EASE_ROOT_SPEED`` over its last step: a shift cut while an
   arm still swings) decelerates into its last frame instead of stopping dead: its last
   ``EASE_S`` seconds of frames are played over twice that time at a speed falling
   linearly from 1 to 0 (same last pose; the clip grows by ``EASE_S``), so that the rest
   that holds the pose does not start with a jolt (a pop by ``posecast evaluate``'s
   measure).
2. **Placement.** Each *source recording* (clips sharing ``ClipData.source``) gets one
   floor height: the median over its frames of the lower foot's sole height (ankle height
   minus its rest height 0.07 m, or toe height minus 0.02 m, whichever is lower), so
   ``root_pos[:, 1]`` is metres above the floor. Each *clip* is then turned about +Y so
   that its mean root heading faces +Z, and shifted so that the mean midpoint between its
   two ankles is at x = z = 0. Absolute world x, z and heading say where a person stood
   in the studio, not how; the root's offset from the feet does say how (weight on the
   left foot puts the pelvis over it), and the idle engine re-anchors clips at every
   junction anyway.
3. **Exp maps**, continuous within each clip: hemisphere-fixed quaternions
   (``rotations.quat_fix``), ``expmap_from_quat``, then ``expmap_unwrap`` along time.
4. **Foot contacts** from forward kinematics of the canonical skeleton: a foot is planted
   when its sole is within ``CONTACT_HEIGHT`` of the floor and its lower point (ankle or
   toe) moves slower than ``CONTACT_SPEED`` horizontally.
5. **PCA** of the 78-dim full posture (``pca.full_posture_vectors`` with the clip origin
   of step 2, i.e. the root's x, z relative to the feet), fitted on every frame of every
   *standing* clip: REST, TRANSITION, GESTURE and SUPPLEMENTAL (OTHER clips, e.g.
   locomotion kept for reference, are not fitted). The 48-dim **upper-body** PCA is the
   basis of the gesture filter (``pcafilter``), which the paper asks to be
   "representative for general motions that are expressed by humans during
   communication": it is fitted on the GESTURE frames only, weighted so that every
   *source family* (the first component of ``ClipData.source``: ``bandai-namco``,
   ``accad-female1``, ...) counts the same in all (``upper_pca_weights``). Without any
   GESTURE clip it falls back to all standing frames, equally weighted. Measured on
   ``../shared/mocap``: against the all-standing fit (dominated by ReActIdle's idle
   frames) keyed postures stand out 4x instead of 1.4x in energy above PC 20, and
   adding idle frames back (5-20% of the weight) only blurs that (and the held-out
   recovery of dependent joints): see ``tests/engine/test_pcafilter.py``.
6. ``rest_pc_std``: the spread of each full-body PC *within* resting motion: the pooled
   within-clip standard deviation over REST clips (each clip about its own mean, so the
   differences between performers' or emotions' resting postures do not count as
   "small posture variation"); TRANSITION clips stand in when there are no REST clips.
   The spread over all pooled rest frames is kept in ``meta["rest_pc_std_pooled"]``.

Everything is deterministic: the same clips in the same order give the same bytes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core import rotations as R
from posecast.engine.core.kinematics import fk_canonical
from posecast.engine.core.skeleton import CANONICAL, NUM_JOINTS
from posecast.engine.database.motiondb import (
    FULL_DISC,
    SYNC_POINTS,
    ClipKind,
    MotionDB,
    PCAModel,
    Posture,
)
from posecast.engine.database.pca import fit_pca, full_posture_vectors, upper_body_vectors

#: Default database frame rate, Hz.
DB_FPS = 30.0
#: A planted foot's sole lies within this height of the floor, metres.
CONTACT_HEIGHT = 0.05
#: ... and its lower point moves slower than this horizontally, m/s.
CONTACT_SPEED = 0.15
#: Rest heights above the floor of the ankle and toe joints of the canonical skeleton, m.
ANKLE_HEIGHT = 0.07
TOE_HEIGHT = 0.02

_J = CANONICAL.index
FOOT_JOINTS = np.array(
    [
        [_J["l_talocrural"], _J["l_metatarsophalangeal"]],
        [_J["r_talocrural"], _J["r_metatarsophalangeal"]],
    ],
    dtype=np.int64,
)
FOOT_JOINTS.setflags(write=False)

#: Every clip's own origin after placement (the feet midpoint); see ``_place_clip``.
_ORIGIN = np.zeros(3)

#: Ease-out of clips held at their end (module docstring, step 1): seconds of source ...
EASE_S = 0.25
#: ... applied where the last step turns a joint faster than this (deg/s) ...
EASE_SPEED = 20.0
#: ... or moves the root faster than this (m/s).
EASE_ROOT_SPEED = 0.05
#: Kinds of clip the idle engine holds at their last frame.
HELD_KINDS = (ClipKind.REST, ClipKind.TRANSITION, ClipKind.SUPPLEMENTAL)

#: Kinds of clip whose frames the posture PCA is fitted on.
STANDING_KINDS = (ClipKind.REST, ClipKind.TRANSITION, ClipKind.GESTURE, ClipKind.SUPPLEMENTAL)


@dataclass
class ClipData:
    """One annotated clip on the canonical skeleton, before assembly.

    Attributes:
        name: unique clip name, e.g. ``"reactidle/001_acted#rest03"``.
        source: the recording it comes from (a path relative to the source root, or a
            synthetic tag); clips with the same source share one floor height.
        performer: who performed it (``""`` if unknown).
        kind: what the clip is for.
        from_posture, to_posture: resting category at the start and at the end
            (``Posture.NONE`` where it does not apply).
        emotion_start, emotion_end: intervals ``[e_min, e_max, a_min, a_max]`` on the
            activation-evaluation disc at the clip's start and end.
        neutral: member of the neutral fallback set of balance shifts.
        lexeme, style, mode: gesture lexeme (or supplemental action), style label (e.g. a
            Bandai style) and mode (``"left"``, ``"right"``, ``"both"``, ``""``).
        sync: ``(7,)`` frame offsets from the clip start of the ``SYNC_POINTS`` at the
            clip's own ``fps``, -1 where unknown.
        root_pos: ``(F, 3)`` root position, metres, Y up.
        rotations: ``(F, 25, 4)`` local quaternions w, x, y, z of the canonical joints.
        fps: frame rate of ``root_pos``/``rotations``, Hz.
        source_time: ``(start, stop)`` of the clip in its source recording, seconds
            (-1, -1 if unknown).
    """

    name: str
    source: str
    performer: str
    kind: ClipKind
    root_pos: NDArray[Any]
    rotations: NDArray[Any]
    fps: float
    from_posture: Posture = Posture.NONE
    to_posture: Posture = Posture.NONE
    emotion_start: tuple[float, float, float, float] = FULL_DISC
    emotion_end: tuple[float, float, float, float] = FULL_DISC
    neutral: bool = False
    lexeme: str = ""
    style: str = ""
    mode: str = ""
    sync: tuple[float, ...] = field(default_factory=lambda: (-1.0,) * len(SYNC_POINTS))
    source_time: tuple[float, float] = (-1.0, -1.0)

    def __post_init__(self) -> None:
        f = self.root_pos.shape[0] if self.root_pos.ndim == 2 else -1
        if self.root_pos.shape != (f, 3) or f < 2:
            raise ValueError(
                f"clip {self.name!r}: root_pos must be (F >= 2, 3), got {self.root_pos.shape}"
            )
        if self.rotations.shape != (f, NUM_JOINTS, 4):
            raise ValueError(
                f"clip {self.name!r}: rotations must be ({f}, {NUM_JOINTS}, 4), "
                f"got {self.rotations.shape}"
            )
        if not self.fps > 0:
            raise ValueError(f"clip {self.name!r}: fps must be positive, got {self.fps}")
        if len(self.sync) != len(SYNC_POINTS):
            raise ValueError(f"clip {self.name!r}: sync needs {len(SYNC_POINTS)} entries")
        for iv in (self.emotion_start, self.emotion_end):
            if len(iv) != 4 or iv[0] > iv[1] or iv[2] > iv[3]:
                raise ValueError(f"clip {self.name!r}: bad emotion interval {iv}")

    @property
    def num_frames(self) -> int:
        return int(self.root_pos.shape[0])


# ---------------------------------------------------------------------------- kinematics


def fk_positions(root_pos: NDArray[Any], rotations: NDArray[Any]) -> NDArray[np.float64]:
    """World joint positions ``(..., 25, 3)`` float64 of the canonical skeleton, metres.

    ``root_pos (..., 3)``, ``rotations (..., 25, 4)`` local quaternions w, x, y, z.
    """
    _, pos = fk_canonical(
        np.asarray(root_pos, dtype=np.float64), np.asarray(rotations, dtype=np.float64)
    )
    return np.asarray(pos, dtype=np.float64)


def sole_heights(positions: NDArray[Any]) -> NDArray[np.float64]:
    """``(..., 2)`` height of each foot's sole (left, right) above y = 0, metres.

    The lower of "ankle minus its rest height" and "toe minus its rest height", from
    joint positions ``(..., 25, 3)``.
    """
    y = np.asarray(positions, dtype=np.float64)[..., FOOT_JOINTS, 1]  # (..., 2, 2)
    return np.minimum(y[..., 0] - ANKLE_HEIGHT, y[..., 1] - TOE_HEIGHT)


def foot_contacts(positions: NDArray[Any], fps: float) -> NDArray[np.bool_]:
    """``(F, 2)`` left/right foot planted, from joint positions ``(F, 25, 3)`` (floor y=0)."""
    pos = np.asarray(positions, dtype=np.float64)
    feet = pos[:, FOOT_JOINTS]  # (F, 2, 2, 3)
    vel = np.gradient(feet[..., [0, 2]], axis=0) * fps if len(pos) > 1 else feet[..., [0, 2]] * 0
    speed = np.min(np.linalg.norm(vel, axis=-1), axis=-1)  # (F, 2)
    return (sole_heights(pos) < CONTACT_HEIGHT) & (speed < CONTACT_SPEED)


# ---------------------------------------------------------------------------- steps


def _f64(a: NDArray[Any]) -> NDArray[np.float64]:
    return np.asarray(a, dtype=np.float64)


def resample(
    root_pos: NDArray[Any], rotations: NDArray[Any], fps_in: float, fps_out: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Resample ``root_pos (F, 3)`` and ``rotations (F, J, 4)`` from ``fps_in`` to ``fps_out``.

    Output frame k is at time ``k / fps_out``; there are ``floor((F - 1) * fps_out /
    fps_in) + 1`` of them (the last one never extrapolates). Root: linear; rotations: slerp.
    """
    root = np.array(root_pos, dtype=np.float64)  # a copy: callers' arrays stay untouched
    rot = _f64(R.quat_fix(np.asarray(rotations, dtype=np.float64), axis=0))
    f = root.shape[0]
    if abs(fps_in - fps_out) < 1e-9:
        return root, rot
    n = int(np.floor((f - 1) * fps_out / fps_in + 1e-9)) + 1
    t = np.arange(n) * (fps_in / fps_out)
    i0 = np.minimum(np.floor(t).astype(np.int64), f - 1)
    i1 = np.minimum(i0 + 1, f - 1)
    a = t - i0
    root_out = root[i0] + (root[i1] - root[i0]) * a[:, None]
    rot_out = _f64(R.quat_slerp(rot[i0], rot[i1], a[:, None]))
    return root_out, rot_out


def ease_out(
    root_pos: NDArray[np.float64], rotations: NDArray[np.float64], fps: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A clip that still moves at its end, decelerating into its last frame (module
    docstring, step 1): ``root_pos (F, 3)``, ``rotations (F, J, 4)`` at ``fps``; the last
    ``K = EASE_S * fps`` steps become ``2K`` steps at source positions ``s + i - i^2 /
    (4K)``. Clips that end still (or are shorter than ``2K + 1`` frames) are returned
    as they are."""
    f = root_pos.shape[0]
    k = max(1, round(EASE_S * fps))
    if f < 2 * k + 1:
        return root_pos, rotations
    turn = float(np.degrees(R.quat_angle(rotations[-2], rotations[-1]).max())) * fps
    move = float(np.linalg.norm(root_pos[-1] - root_pos[-2])) * fps
    if turn <= EASE_SPEED and move <= EASE_ROOT_SPEED:
        return root_pos, rotations
    s = f - 1 - k
    i = np.arange(2 * k + 1, dtype=np.float64)
    p = s + i - i * i / (4.0 * k)
    i0 = np.minimum(np.floor(p).astype(np.int64), f - 1)
    i1 = np.minimum(i0 + 1, f - 1)
    a = p - i0
    root = root_pos[i0] + (root_pos[i1] - root_pos[i0]) * a[:, None]
    rot = _f64(R.quat_slerp(rotations[i0], rotations[i1], a[:, None]))
    return np.concatenate([root_pos[:s], root]), np.concatenate([rotations[:s], rot])


#: A joint track whose exp maps stay within this angle (radians) and move less than
#: ``_SAFE_STEP`` per frame cannot meet a 2*pi ambiguity: unwrapping leaves it unchanged.
_SAFE_ANGLE = 2.0
_SAFE_STEP = 1.0


def _unwrap_many(quats: list[NDArray[np.float64]]) -> list[NDArray[np.float64]]:
    """Continuous exp maps ``(F, J, 3)`` of several clips' rotations ``(F, J, 4)``.

    Hemisphere-fixed quaternions to principal exp maps, then ``expmap_unwrap`` along time
    for the joint tracks that need it (any angle above ``_SAFE_ANGLE`` or step above
    ``_SAFE_STEP``; for the others it is the identity). ``expmap_unwrap`` walks frame by
    frame, so those tracks are batched: sorted by length, a batch grows while its padded
    size stays within three times its real size, and costs one walk over its longest.
    """
    out = [_f64(R.expmap_from_quat(R.quat_fix(q, axis=0))) for q in quats]
    tracks: list[tuple[int, int]] = []
    for c, e in enumerate(out):
        ang = np.linalg.norm(e, axis=-1).max(axis=0)
        step = np.linalg.norm(np.diff(e, axis=0), axis=-1).max(axis=0) if len(e) > 1 else ang * 0
        tracks.extend(
            (c, int(j)) for j in np.flatnonzero((ang > _SAFE_ANGLE) | (step > _SAFE_STEP))
        )
    tracks.sort(key=lambda cj: out[cj[0]].shape[0])
    batches: list[list[tuple[int, int]]] = []
    real = 0
    for cj in tracks:
        n = out[cj[0]].shape[0]
        if batches and (len(batches[-1]) + 1) * n <= 3 * (real + n):
            batches[-1].append(cj)
            real += n
        else:
            batches.append([cj])
            real = n
    for batch in batches:
        t = max(out[c].shape[0] for c, _ in batch)
        padded = np.empty((t, len(batch), 3))
        for k, (c, j) in enumerate(batch):
            e = out[c][:, j]
            padded[: e.shape[0], k] = e
            padded[e.shape[0] :, k] = e[-1]
        u = R.expmap_unwrap(padded, axis=0)
        for k, (c, j) in enumerate(batch):
            out[c][:, j] = u[: out[c].shape[0], k]
    return out


def _place_clip(
    root: NDArray[np.float64], rot: NDArray[np.float64], positions: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Turn a clip about +Y to face +Z on average; put its mean feet midpoint at x = z = 0.

    ``positions (F, 25, 3)`` are the clip's FK joint positions; they are moved along, so
    the returned ``(root, rotations, positions)`` agree without another FK pass.
    """
    yaw = R.quat_yaw(rot[:, 0])
    mean_yaw = float(np.arctan2(np.sin(yaw).mean(), np.cos(yaw).mean()))
    turn = R.quat_from_yaw(np.array(-mean_yaw))
    mid = positions[:, FOOT_JOINTS[:, 0]].mean(axis=(0, 1))
    centre = _f64(R.quat_rotate(turn, mid))
    centre[1] = 0.0
    root_out = _f64(R.quat_rotate(turn, root)) - centre
    pos_out = _f64(R.quat_rotate(turn, positions)) - centre
    rot_out = rot.copy()
    rot_out[:, 0] = R.quat_mul(turn, rot[:, 0])
    return root_out, rot_out, pos_out


def _within_std(x: NDArray[np.float64], bounds: list[tuple[int, int]]) -> NDArray[np.float64]:
    """Pooled within-segment standard deviation of the columns of ``x (n, K)``."""
    sq = np.zeros(x.shape[1])
    dof = 0
    for s, e in bounds:
        if e - s >= 2:
            seg = x[s:e]
            sq += np.sum((seg - seg.mean(axis=0)) ** 2, axis=0)
            dof += e - s - 1
    return np.sqrt(sq / max(dof, 1))


def assemble(
    clips: Sequence[ClipData],
    fps: float = DB_FPS,
    synthetic: bool = False,
    meta: dict[str, Any] | None = None,
) -> MotionDB:
    """Build a frozen ``MotionDB`` from annotated clips (see the module docstring).

    Args:
        clips: at least one clip; names must be unique.
        fps: the database frame rate, Hz.
        synthetic: mark the database as generated rather than recorded.
        meta: JSON-serialisable extra information stored with the database
            (``"synthetic"`` is set to ``synthetic``).

    Raises:
        ValueError: no clips, duplicate names, no standing clips to fit the PCA on, or
            non-finite motion.
    """
    if not clips:
        raise ValueError("no clips to assemble")
    names = [c.name for c in clips]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"duplicate clip names: {dup[:5]}")

    # 1. resample
    roots: list[NDArray[np.float64]] = []
    rots: list[NDArray[np.float64]] = []
    for c in clips:
        if not (np.all(np.isfinite(c.root_pos)) and np.all(np.isfinite(c.rotations))):
            raise ValueError(f"clip {c.name!r}: non-finite motion")
        root, rot = resample(c.root_pos, R.quat_normalize(np.asarray(c.rotations)), c.fps, fps)
        if c.kind in HELD_KINDS:
            root, rot = ease_out(root, rot, fps)
        roots.append(root)
        rots.append(rot)

    # 2. placement: floor per source, heading and horizontal centre per clip. One FK pass
    # over all frames at once (frames are independent), then split per clip.
    lengths = np.array([r.shape[0] for r in roots], dtype=np.int64)
    stops = np.cumsum(lengths)
    starts = stops - lengths
    pos_all = fk_positions(np.concatenate(roots), np.concatenate(rots))
    positions = [pos_all[s:e] for s, e in zip(starts, stops, strict=True)]
    by_source: dict[str, list[int]] = {}
    for i, c in enumerate(clips):
        by_source.setdefault(c.source, []).append(i)
    for idx in by_source.values():
        low = np.concatenate([sole_heights(positions[i]).min(axis=-1) for i in idx])
        floor = float(np.median(low))
        for i in idx:
            roots[i][:, 1] -= floor
            positions[i][..., 1] -= floor
    for i in range(len(clips)):
        roots[i], rots[i], positions[i] = _place_clip(roots[i], rots[i], positions[i])

    # 3. exp maps; 4. contacts
    expmaps = _unwrap_many(rots)
    contacts = [foot_contacts(p, fps) for p in positions]

    root_all = np.concatenate(roots).astype(np.float32)
    rot_all = np.concatenate(rots).astype(np.float32)
    exp_all = np.concatenate(expmaps).astype(np.float32)
    contact_all = np.concatenate(contacts)

    kind = np.array([int(c.kind) for c in clips], dtype=np.int8)
    standing = np.isin(kind, [int(k) for k in STANDING_KINDS])
    if not standing.any():
        raise ValueError("no standing clips (REST, TRANSITION, GESTURE, SUPPLEMENTAL) for PCA")

    # 5. PCA on standing clips
    full_vecs = [
        full_posture_vectors(roots[i], expmaps[i], _ORIGIN)
        for i in range(len(clips))
        if standing[i]
    ]
    x_full = np.concatenate(full_vecs)
    pca_full = fit_pca(x_full)
    w_upper = upper_pca_weights(kind, [c.source for c in clips], lengths)
    fitted = np.flatnonzero(w_upper > 0)
    x_upper = upper_body_vectors(np.concatenate([expmaps[i] for i in fitted]))
    pca_upper = fit_pca(x_upper, weights=np.repeat(w_upper[fitted], lengths[fitted]))

    # 6. spread of the full-body PCs within resting motion
    rest_std, pooled = _rest_spread(clips, roots, expmaps, pca_full)

    sync = np.array(
        [[s * fps / c.fps if s >= 0 else -1.0 for s in c.sync] for c in clips], dtype=np.float32
    )
    meta_out = dict(meta or {})
    meta_out["synthetic"] = bool(synthetic)
    meta_out["rest_pc_std_pooled"] = [float(v) for v in pooled]
    meta_out["pca_fitted_on"] = [k.name for k in STANDING_KINDS]
    gestures_fitted = bool(np.any(kind[fitted] == int(ClipKind.GESTURE)))
    meta_out["pca_upper_fitted_on"] = (
        ["GESTURE"] if gestures_fitted else [k.name for k in STANDING_KINDS]
    )
    meta_out["pca_upper_families"] = sorted({source_family(clips[int(i)].source) for i in fitted})
    db = MotionDB(
        fps=float(fps),
        root_pos=root_all,
        rotations=rot_all,
        expmap=exp_all,
        contacts=contact_all,
        clip_start=starts,
        clip_stop=stops,
        clip_kind=kind,
        clip_from=np.array([int(c.from_posture) for c in clips], dtype=np.int8),
        clip_to=np.array([int(c.to_posture) for c in clips], dtype=np.int8),
        clip_emotion_start=np.array([c.emotion_start for c in clips], dtype=np.float32),
        clip_emotion_end=np.array([c.emotion_end for c in clips], dtype=np.float32),
        clip_neutral=np.array([c.neutral for c in clips], dtype=bool),
        clip_sync=sync,
        clip_names=names,
        clip_sources=[c.source for c in clips],
        clip_performers=[c.performer for c in clips],
        clip_lexemes=[c.lexeme for c in clips],
        clip_styles=[c.style for c in clips],
        clip_modes=[c.mode for c in clips],
        pca_full=pca_full,
        pca_upper=pca_upper,
        rest_pc_std=rest_std.astype(np.float32),
        synthetic=bool(synthetic),
        meta=meta_out,
        clip_source_time=np.array([c.source_time for c in clips], dtype=np.float32),
    )
    return db.freeze()


#: Resting clips that stand for a recording's micro-motion (``representative_rests``): per
#: recording and resting posture, this many of the longest ...
REPRESENTATIVE_RESTS = 2
#: ... each its first this many seconds.
REPRESENTATIVE_REST_S = 4.0


def representative_rests(
    kind: NDArray[Any], source: Sequence[str], posture: NDArray[Any], seconds: NDArray[Any]
) -> NDArray[np.int64]:
    """The REST clips that stand for each idle recording's small posture variations:
    among the recordings that also hold balance shifts (TRANSITION clips; a gesture
    file's standing ends are posture, not idle), per recording and resting posture the
    ``REPRESENTATIVE_RESTS`` longest (ties: the earlier clip). Without any such
    recording (no REST clip shares a source with a TRANSITION clip: the procedural
    starter database names each clip its own source), every REST clip. ``kind``,
    ``posture`` (``clip_from``), ``seconds``: ``(C,)`` per clip; ``source`` the C clips'
    sources. Returns clip indices, ascending.

    The compact built-in database keeps exactly these (their first
    ``REPRESENTATIVE_REST_S`` seconds) and the idle library measures posture noise on
    them, so that both give one noise amplitude for the same recordings.
    """
    k = np.asarray(kind)
    rest = np.flatnonzero(k == int(ClipKind.REST))
    idle_sources = {source[i] for i in np.flatnonzero(k == int(ClipKind.TRANSITION)).tolist()}
    if not idle_sources:
        return rest
    groups: dict[tuple[str, int], list[int]] = {}
    for i in rest.tolist():
        if source[i] in idle_sources:
            groups.setdefault((source[i], int(posture[i])), []).append(i)
    sec = np.asarray(seconds, np.float64)
    keep = [i for g in groups.values()
            for i in sorted(g, key=lambda c: (-sec[c], c))[:REPRESENTATIVE_RESTS]]  # fmt: skip
    if not keep:
        return rest
    return np.array(sorted(keep), np.int64)


def compact_rests(clips: Sequence[ClipData]) -> list[ClipData]:
    """``clips`` with only the ``representative_rests`` among their REST clips, each cut
    to its first ``REPRESENTATIVE_REST_S`` seconds (the compact built-in database: the
    engine plays transitions, supplemental idles and gestures; rests only give posture
    noise, resting poses and the PCA)."""
    kind = np.array([int(c.kind) for c in clips])
    posture = np.array([int(c.from_posture) for c in clips])
    seconds = np.array([c.num_frames / c.fps for c in clips])
    keep = set(representative_rests(kind, [c.source for c in clips], posture, seconds).tolist())
    out = []
    for i, c in enumerate(clips):
        if c.kind != ClipKind.REST:
            out.append(c)
        elif i in keep:
            n = min(c.num_frames, max(2, round(REPRESENTATIVE_REST_S * c.fps)))
            t0 = c.source_time[0]
            stop = t0 + n / c.fps if t0 >= 0 else c.source_time[1]
            out.append(dataclasses.replace(c, root_pos=c.root_pos[:n], rotations=c.rotations[:n],
                                           source_time=(t0, stop)))  # fmt: skip
    return out


def source_family(source: str) -> str:
    """The source family of a clip: the first component of its ``source`` path."""
    return source.replace("\\", "/").split("/", 1)[0]


def upper_pca_weights(
    kind: NDArray[np.integer[Any]], sources: Sequence[str], lengths: NDArray[np.integer[Any]]
) -> NDArray[np.float64]:
    """Per-frame weight of each clip in the upper-body PCA fit (module docstring, step 5).

    Args:
        kind: ``(C,)`` ``ClipKind`` of each clip.
        sources: the C clips' ``ClipData.source``.
        lengths: ``(C,)`` frames per clip (after resampling).

    Returns:
        ``(C,)`` float64 weight of each *frame* of each clip, summing to 1 over all frames:
        GESTURE clips share the weight equally per source family (within a family, per
        frame), every other clip gets 0; with no GESTURE clip, all standing clips (REST,
        TRANSITION, SUPPLEMENTAL) get equal per-frame weights.
    """
    k = np.asarray(kind)
    n = np.asarray(lengths, dtype=np.float64)
    if k.shape != n.shape or len(sources) != k.shape[0]:
        raise ValueError("kind, sources and lengths must have one entry per clip")
    gesture = (k == int(ClipKind.GESTURE)) & (n > 0)
    if not gesture.any():
        standing = np.isin(k, [int(s) for s in STANDING_KINDS]) & (n > 0)
        return np.where(standing, 1.0 / max(float(n[standing].sum()), 1.0), 0.0)
    fam = np.array([source_family(s) for s in sources], dtype=object)
    w = np.zeros(k.shape[0])
    families = sorted(set(fam[gesture]))
    for f in families:
        sel = gesture & (fam == f)
        w[sel] = 1.0 / (len(families) * float(n[sel].sum()))
    return w


def _rest_spread(
    clips: Sequence[ClipData],
    roots: list[NDArray[np.float64]],
    expmaps: list[NDArray[np.float64]],
    pca_full: PCAModel,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Within-clip and pooled std of the full-body PCs over REST (else TRANSITION) clips."""
    kinds = [c.kind for c in clips]
    chosen = [i for i, k in enumerate(kinds) if k == ClipKind.REST]
    if not chosen:
        chosen = [i for i, k in enumerate(kinds) if k == ClipKind.TRANSITION]
    if not chosen:
        chosen = [i for i, k in enumerate(kinds) if k in STANDING_KINDS]
    comps = pca_full.components.astype(np.float64)
    mean = pca_full.mean.astype(np.float64)
    proj = [(full_posture_vectors(roots[i], expmaps[i], _ORIGIN) - mean) @ comps.T for i in chosen]
    bounds: list[tuple[int, int]] = []
    at = 0
    for p in proj:
        bounds.append((at, at + p.shape[0]))
        at += p.shape[0]
    x = np.concatenate(proj)
    return _within_std(x, bounds), x.std(axis=0, ddof=1) if x.shape[0] > 1 else x[0] * 0

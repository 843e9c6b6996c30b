"""Cleaning source motion at database build: isolated spikes out, real fast motion kept.

Optical motion capture has capture noise that a database should not pass on to every
character that plays it: a marker swapped or lost for a frame turns a joint for one
frame and back (a *spike*), or jerks it in one frame step between two otherwise calm
stretches. The ACCAD recordings carry dozens per minute (elbows, shoulders, neck,
clavicles, knees); ReActIdle and Bandai almost none. The measure is the one ``posecast
evaluate idle`` reports (``engine.idle.quality.pop_frames``): a joint's angular speed
into a frame over ``POP_SPEED`` (60 deg/s) and over ``POP_RATIO`` (3) times the mean of
its speeds two frames before and two after. Real fast motion (a gesture's stroke, a
quick glance) is fast over several frames, so it never meets the ratio; a spike does.

``despike`` repairs, per joint track (local rotations, and the root's translation by the
same rule on its speed with ``ROOT_SPEED`` in place of ``POP_SPEED``):

1. find the flagged steps (the measure above with a margin, ``REPAIR_SPEED`` and
   ``REPAIR_RATIO``, at the source's own frame rate), and the *hitches*: a step that
   nearly stops inside fast motion going on the same way (a frame that ran ahead and
   waits: the same spike seen from the other side; a real reversal, the turn of a wave
   or a nod, is not one);
2. re-interpolate both frames of every flagged step, and every frame between two flagged
   steps less than ``MAX_RUN`` frames apart, along the great arc (slerp) between the
   good frames on either side; in a longer run (a cluster of jerks, not one spike) each
   flagged step's two frames are re-interpolated on their own, so that the motion
   around them is kept;
3. repeat until nothing is flagged (at most ``MAX_PASSES`` passes): a repair can leave a
   smaller step beside it.

Then, in a jittery recording (more than ``JITTER_SPIKES_PER_MIN`` flagged steps per minute:
every ACCAD file, 60-370; ReActIdle's and Bandai's have 0-8), ``smooth`` takes out
frame-to-frame *jitter* (marker noise that turns a joint by a degree or so back and forth
every frame): a Gaussian low-pass of
``JITTER_SIGMA`` (0.7) source frames over every joint's rotation (a weighted mean of its
neighbours' rotations relative to it, in the tangent space) and the root's translation.
At 30 Hz it keeps 96% of 2 Hz and 91% of 3 Hz motion (real movement: a gesture's peak
wrist speed drops by about 1%, ``tests/engine/test_clean.py``) and removes more than
half of what lies above 10 Hz; without it, playing a jittery clip at a tick rate other
than its own (24 Hz ticks of a 30 Hz clip) aliases the jitter into pops.

The report says how many joint-frames were re-interpolated, per joint, how many flagged
steps were left, and the smoothing applied.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core import rotations as R
from posecast.engine.core.skeleton import CANONICAL

#: The measure: a pop is a joint turning faster than this into a frame, deg/s ...
POP_SPEED = 60.0
#: ... and faster than this many times the mean of its speeds two steps before and two
#: after (``engine.idle.quality.pop_frames`` uses the same two numbers).
POP_RATIO = 3.0
#: The repair flags steps with a margin below the measure (speed over ``REPAIR_SPEED``,
#: ratio over ``REPAIR_RATIO``), so that what the engine adds at playback (posture
#: noise, cross-fades, another tick rate) cannot lift a step left just under it over it.
REPAIR_SPEED = 40.0
REPAIR_RATIO = 2.5
#: The root translation's counterpart of ``REPAIR_SPEED``, m/s.
ROOT_SPEED = 0.2
#: Longest run of frames re-interpolated as one spike, frames.
MAX_RUN = 6
#: Passes of find-and-repair.
MAX_PASSES = 6
#: Width (standard deviation) of the jitter low-pass, source frames.
JITTER_SIGMA = 0.7
#: A recording is jittery, and low-passed, with more flagged steps than this per minute.
JITTER_SPIKES_PER_MIN = 20.0


@dataclass
class Repairs:
    """What ``despike`` did to one recording.

    Attributes:
        frames: ``F``, frames of the recording.
        joint_frames: joint-frames re-interpolated in all (root translation included).
        joints: ``{joint name: joint-frames}`` (``"root_translation"`` for the root's
            position), only joints that were repaired.
        spikes: flagged steps found on the first pass.
        left: flagged steps left after the last pass.
        passes: passes run.
        smoothing: the jitter low-pass's width, source frames (0: none).
    """

    frames: int = 0
    joint_frames: int = 0
    joints: dict[str, int] = field(default_factory=dict)
    spikes: int = 0
    left: int = 0
    passes: int = 0
    smoothing: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"frames": self.frames, "joint_frames": self.joint_frames,
                "joints": dict(sorted(self.joints.items())), "spikes": self.spikes,
                "left": self.left, "passes": self.passes,
                "smoothing": self.smoothing}  # fmt: skip


def _f64(a: Any) -> NDArray[np.float64]:
    return np.asarray(a, dtype=np.float64)


def _flags(speed: NDArray[np.float64], limit: float, ratio: float = REPAIR_RATIO
           ) -> NDArray[np.bool_]:  # fmt: skip
    """``(F - 1, K)`` bool: step ``i`` (frame ``i`` to ``i + 1``) of each of ``K`` tracks
    is a spike, from ``speed (F - 1, K)`` (the rule of the module docstring)."""
    out = np.zeros(speed.shape, bool)
    if speed.shape[0] < 5:
        return out
    nb = (speed[:-4] + speed[1:-3] + speed[3:-1] + speed[4:]) / 4.0
    mid = speed[2:-2]
    out[2:-2] = (mid > limit) & (mid > ratio * nb)
    return out


def _hitches(vel: NDArray[np.float64], speed: NDArray[np.float64], limit: float,
             ratio: float = REPAIR_RATIO) -> NDArray[np.bool_]:  # fmt: skip
    """``(F - 1, K)`` bool: step ``i`` of each track is a *hitch*, a stall inside fast
    motion that goes on the same way (a frame that ran ahead, then waits): the steps on
    either side both faster than ``limit``, its own speed under the slower of them over
    ``ratio``, and those two steps within 60 degrees of one direction (a real reversal,
    the turn of a wave or a nod, points them apart). ``vel (F - 1, K, 3)`` the steps as
    vectors, ``speed (F - 1, K)`` their speeds."""
    out = np.zeros(speed.shape, bool)
    if speed.shape[0] < 3:
        return out
    before, after = vel[:-2], vel[2:]
    dot = np.sum(before * after, axis=-1)
    same = dot > 0.5 * np.linalg.norm(before, axis=-1) * np.linalg.norm(after, axis=-1)
    slower = np.minimum(speed[:-2], speed[2:])
    out[1:-1] = (slower > limit) & (speed[1:-1] * ratio < slower) & same
    return out


def _all_flags(root: NDArray[np.float64], rot: NDArray[np.float64], fps: float
               ) -> NDArray[np.bool_]:  # fmt: skip
    """``(F - 1, J + 1)`` bool: the spikes and hitches of every joint, then the root's
    translation."""
    vel = _f64(R.expmap_from_quat(R.quat_mul(R.quat_conj(rot[:-1]), rot[1:])))  # (F - 1, J, 3)
    w = np.degrees(np.linalg.norm(vel, axis=-1)) * fps
    dv = np.diff(root, axis=0)[:, None, :]
    v = np.linalg.norm(dv, axis=-1) * fps
    joints = _flags(w, REPAIR_SPEED) | _hitches(vel, w, REPAIR_SPEED)
    trans = _flags(v, ROOT_SPEED) | _hitches(dv, v, ROOT_SPEED)
    return np.concatenate([joints, trans], axis=1)


def _runs(bad: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """Half-open ``[a, b)`` runs of True in ``bad (F,)``."""
    d = np.diff(np.concatenate([[0], bad.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(),
                    strict=True))  # fmt: skip


def _frames_to_repair(flag: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """``(F,)`` frames to re-interpolate from one track's flagged steps ``(F - 1,)``: both
    ends of each, and the frames between flagged steps fewer than ``MAX_RUN`` apart."""
    f = flag.shape[0] + 1
    bad = np.zeros(f, bool)
    steps = np.flatnonzero(flag)
    bad[steps] = True
    bad[steps + 1] = True
    for a, b in zip(steps[:-1].tolist(), steps[1:].tolist(), strict=True):
        if b - a < MAX_RUN:
            bad[a : b + 1] = True
    return bad


def despike(
    root_pos: NDArray[Any], rotations: NDArray[Any], fps: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], Repairs]:
    """Repair isolated spikes of a recording (module docstring).

    Args:
        root_pos: ``(F, 3)`` root translation, metres.
        rotations: ``(F, J, 4)`` local rotations (w, x, y, z) of the canonical joints.
        fps: frames per second of the recording.

    Returns:
        ``(root_pos, rotations, repairs)``: float64 copies, repaired, and the report.
    """
    root = np.array(root_pos, dtype=np.float64)
    rot = _f64(R.quat_fix(R.quat_normalize(np.asarray(rotations, dtype=np.float64)), axis=0))
    f, nj = rot.shape[:2]
    rep = Repairs(frames=f)
    names = [*CANONICAL.names[:nj], "root_translation"]
    counts = np.zeros(nj + 1, np.int64)
    if f < 6:
        return root, rot, rep
    for p in range(MAX_PASSES):
        flags = _all_flags(root, rot, fps)
        n = int(flags.sum())
        if p == 0:
            rep.spikes = n
        rep.passes = p + 1
        if n == 0:
            rep.left = 0
            break
        changed = 0
        for k in np.flatnonzero(flags.any(axis=0)).tolist():
            bad = _frames_to_repair(flags[:, k])
            spans = []
            for a, b in _runs(bad):
                if b - a <= MAX_RUN:
                    spans.append((a, b))
                else:  # a cluster of jerks: each flagged step's two frames on their own
                    steps = np.flatnonzero(flags[a : b - 1, k]) + a
                    spans.extend((i, i + 2) for i in steps.tolist())
            for a, b in spans:
                if a == 0 or b >= f:
                    continue  # no good frame on one side
                t = (np.arange(a, b) - (a - 1)) / float(b - (a - 1))
                if k < nj:
                    rot[a:b, k] = R.quat_slerp(rot[a - 1, k], rot[b, k], t)
                else:
                    root[a:b] = root[a - 1] + t[:, None] * (root[b] - root[a - 1])
                counts[k] += b - a
                changed += b - a
        rep.left = n
        if changed == 0:
            break
    else:
        rep.left = int(_all_flags(root, rot, fps).sum())
    rep.joint_frames = int(counts.sum())
    rep.joints = {names[k]: int(c) for k, c in enumerate(counts.tolist()) if c}
    return root, _f64(R.quat_normalize(rot)), rep


def smooth(
    root_pos: NDArray[Any], rotations: NDArray[Any], sigma: float = JITTER_SIGMA
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The jitter low-pass of the module docstring: ``root_pos (F, 3)`` and ``rotations
    (F, J, 4)`` (w, x, y, z) filtered with a Gaussian of ``sigma`` frames (edges repeat
    the end frames); each rotation moves by the weighted mean of its neighbours' offsets
    from it (exponential maps of ``q_t^-1 q_{t+k}``), so any rotation, however large,
    is filtered the same way. Returns float64 copies."""
    root = np.array(root_pos, dtype=np.float64)
    rot = _f64(R.quat_fix(R.quat_normalize(np.asarray(rotations, dtype=np.float64)), axis=0))
    f = rot.shape[0]
    if sigma <= 0 or f < 3:
        return root, rot
    r = max(1, int(np.ceil(3.0 * sigma)))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    idx = np.clip(np.arange(f)[:, None] + np.arange(-r, r + 1)[None, :], 0, f - 1)  # (F, K)
    root_out = np.einsum("k,fkc->fc", k, root[idx])
    conj = R.quat_conj(rot)
    tangent = np.zeros((*rot.shape[:2], 3))
    for i in range(2 * r + 1):
        if i == r:
            continue
        tangent += k[i] * R.expmap_from_quat(R.quat_mul(conj, rot[idx[:, i]]))
    return _f64(root_out), _f64(R.quat_normalize(R.quat_mul(rot, R.quat_from_expmap(tangent))))


def clean_motion(
    root_pos: NDArray[Any], rotations: NDArray[Any], fps: float, sigma: float = JITTER_SIGMA
) -> tuple[NDArray[np.float64], NDArray[np.float64], Repairs]:
    """``despike``, then ``smooth`` (``sigma`` source frames) where the recording is
    jittery (more than ``JITTER_SPIKES_PER_MIN`` flagged steps per minute on the first
    pass: all of ACCAD's; ReActIdle's and Bandai's are clean, and a low-pass, however
    gentle, would move which of two nearly equal speed peaks of a gesture is its
    stroke): what ``db build`` does to every recording before it is cut. Returns
    float64 copies and the report."""
    root, rot, rep = despike(root_pos, rotations, fps)
    minutes = max(rep.frames / fps / 60.0, 1e-9)
    if rep.spikes / minutes > JITTER_SPIKES_PER_MIN:
        root, rot = smooth(root, rot, sigma)
        rep.smoothing = float(sigma)
    return root, rot, rep

"""Emotion intervals for balance shifts, read from how each shift was performed.

Long idle recordings (ReActIdle, ACCAD) carry no emotion labels, yet their balance shifts
differ in exactly the two qualities the activation-evaluation disc describes: some are
brisk, some sluggish (activation), and some end in an upright, open posture while others
sink into a slump (evaluation). Rather than mark every shift "neutral", we place each one
on the disc from its kinematics, so that the idle engine's emotional selection (section
3.3.1) has real, differently performed shifts to choose from:

* **activation** from the shift's vigour: the peak horizontal speed of the root during
  the shift divided by the lateral distance it covers (1/s, a duration-free brisk-ness),
  ranked among all shifts and spread uniformly over ``[-ACT_RANGE, ACT_RANGE]``;
* **evaluation** from the end posture's uprightness: the height of the neck (vc4) above
  the root relative to the canonical rest height, minus the forward lean of the head,
  ranked and spread over ``[-EVAL_RANGE, EVAL_RANGE]``.

Each shift's *target* interval is a box of half-widths ``ACT_HALF`` x ``EVAL_HALF`` around
its point (clipped to [-1, 1]); its *start* interval is the same box around the point of
the shift's start posture. Shifts whose box contains the disc's centre form the neutral
fallback set. Evaluations beyond ``EVAL_RANGE + EVAL_HALF`` lie outside every box: there the
neutral set is used, as the paper prescribes, and the emotional resting postures (Bandai
styles) carry the emotion.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from posecast.engine.core.kinematics import fk_canonical
from posecast.engine.core.skeleton import CANONICAL
from posecast.engine.database.motiondb import ClipKind, MotionDB

ACT_RANGE = 0.8
EVAL_RANGE = 0.45
ACT_HALF = 0.45
EVAL_HALF = 0.45

_ROOT = CANONICAL.index["humanoid_root"]
_NECK = CANONICAL.index["vc4"]
_HEAD = CANONICAL.index["skullbase"]


def _rank_spread(x: NDArray[Any], half_range: float) -> NDArray[np.float64]:
    """Ranks of ``x`` mapped uniformly onto ``[-half_range, half_range]``."""
    n = x.size
    if n == 1:
        return np.zeros(1)
    order = np.argsort(np.argsort(x, kind="stable"), kind="stable")
    return (order / (n - 1) * 2.0 - 1.0) * half_range


def _uprightness(pos: NDArray[Any]) -> float:
    """Neck height above the root minus the head's forward lean, metres (one frame)."""
    neck = pos[_NECK] - pos[_ROOT]
    head = pos[_HEAD] - pos[_NECK]
    return float(neck[1] - max(head[2], 0.0))


def shift_features(db: MotionDB, clips: NDArray[np.int64]) -> NDArray[np.float64]:
    """``(n, 4)`` per transition: vigour (1/s), uprightness at start and end (m), lateral m."""
    out = np.zeros((clips.size, 4))
    for i, c in enumerate(clips):
        s, e = int(db.clip_start[c]), int(db.clip_stop[c])
        root = np.asarray(db.root_pos[s:e, [0, 2]], np.float64)
        speed = np.linalg.norm(np.diff(root, axis=0), axis=1) * db.fps if e - s > 1 else [0.0]
        travel = float(np.linalg.norm(root[-1] - root[0])) + 0.01
        _, pos = fk_canonical(
            np.asarray(db.root_pos[[s, e - 1]], np.float64),
            np.asarray(db.rotations[[s, e - 1]], np.float64),
        )
        out[i] = [float(np.max(speed)) / travel, _uprightness(pos[0]), _uprightness(pos[1]),
                  travel]  # fmt: skip
    return out


def annotate_shift_emotions(db: MotionDB, only_neutral: bool = True) -> int:
    """Give the database's balance shifts kinematic emotion intervals (in place).

    Only transitions whose current target interval is the whole disc or contains its
    centre (unlabelled or "normal" data) are re-annotated when ``only_neutral``; shifts
    that came with an explicit emotional label keep it. Returns how many were annotated.
    Call before ``MotionDB.freeze``/``save``.
    """
    trans = np.flatnonzero(np.asarray(db.clip_kind) == int(ClipKind.TRANSITION))
    if trans.size == 0:
        return 0
    if only_neutral:
        iv = np.asarray(db.clip_emotion_end[trans])
        central = (iv[:, 0] <= 0) & (iv[:, 1] >= 0) & (iv[:, 2] <= 0) & (iv[:, 3] >= 0)
        trans = trans[central]
    if trans.size < 3:
        return 0
    f = shift_features(db, trans)
    act = _rank_spread(f[:, 0], ACT_RANGE)
    ev_start = _rank_spread(f[:, 1], EVAL_RANGE)
    ev_end = _rank_spread(f[:, 2], EVAL_RANGE)

    def box(e: NDArray[Any], a: NDArray[Any]) -> NDArray[np.float32]:
        return np.clip(
            np.stack([e - EVAL_HALF, e + EVAL_HALF, a - ACT_HALF, a + ACT_HALF], axis=1),
            -1.0, 1.0,
        ).astype(np.float32)  # fmt: skip

    end = box(ev_end, act)
    start = box(ev_start, act)
    emo_end = np.array(db.clip_emotion_end, copy=True)
    emo_start = np.array(db.clip_emotion_start, copy=True)
    neutral = np.array(db.clip_neutral, copy=True)
    emo_end[trans] = end
    emo_start[trans] = start
    neutral[trans] = (end[:, 0] <= 0) & (end[:, 1] >= 0) & (end[:, 2] <= 0) & (end[:, 3] >= 0)
    db.clip_emotion_end = emo_end
    db.clip_emotion_start = emo_start
    db.clip_neutral = neutral
    db.meta["shift_emotion"] = {
        "method": "kinematic: activation from vigour rank, evaluation from uprightness rank",
        "act_range": ACT_RANGE, "eval_range": EVAL_RANGE,
        "act_half": ACT_HALF, "eval_half": EVAL_HALF, "annotated": int(trans.size),
    }  # fmt: skip
    return int(trans.size)

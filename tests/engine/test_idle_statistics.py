"""The idle statistics of ``engine.idle.quality`` (what ``posecast evaluate idle``
reports) on takes whose answers are known: a still pose, a sinusoidal sway, a spike."""

from __future__ import annotations

import numpy as np
import pytest

from posecast.engine.core import rotations as R
from posecast.engine.core.skeleton import CANONICAL, REST_ROOT_HEIGHT
from posecast.engine.idle import quality as Q

FPS = 30.0


def _still(seconds: float = 60.0, fps: float = FPS) -> tuple[np.ndarray, np.ndarray]:
    f = round(seconds * fps)
    root = np.zeros((f, 3))
    root[:, 1] = REST_ROOT_HEIGHT
    rot = np.zeros((f, 25, 4))
    rot[..., 0] = 1.0
    return root, rot


def test_every_statistic_is_documented_and_reported() -> None:
    root, rot = _still()
    s = Q.take_statistics(root, rot, FPS)
    assert set(s) == {*Q.STATISTIC_KEYS, "seconds"}
    assert all(np.isfinite(v) for v in s.values())
    assert all(st.doc and st.label for st in Q.STATISTICS)


def test_a_still_pose_is_frozen_and_nothing_else() -> None:
    s = Q.take_statistics(*_still(), FPS)
    assert s["frozen_share"] == 1.0 and s["seconds"] == pytest.approx(60.0)
    for key in ("sway_cm", "head_cm", "wrist_cm", "neck_head_deg_s", "foot_cm_s",
                "shifts_per_min", "pops_per_min", "periodicity"):  # fmt: skip
        assert s[key] == pytest.approx(0.0, abs=1e-9), key


def test_sinusoidal_sway() -> None:
    """A pelvis swaying 2 cm sideways (amplitude) every 10 s: sway std 2/sqrt(2) cm, 12
    excursions per minute (two legs per period), a strong secondary autocorrelation peak
    at 10 s, no frozen frames; a drift is detrended away."""
    root, rot = _still(120.0)
    t = np.arange(root.shape[0]) / FPS
    root[:, 0] = 0.02 * np.sin(2 * np.pi * t / 10.0) + 0.001 * t  # + 1 mm/s drift
    s = Q.take_statistics(root, rot, FPS)
    assert s["sway_cm"] == pytest.approx(2.0 / np.sqrt(2.0), rel=0.02)
    assert s["shifts_per_min"] == pytest.approx(12.0, abs=0.6)
    assert s["periodicity"] > 0.9 and s["period_s"] == pytest.approx(10.0, abs=0.2)
    assert s["head_cm"] == pytest.approx(s["sway_cm"], rel=0.02)  # the body moves as one
    assert s["frozen_share"] == 0.0 and s["pops_per_min"] == 0.0
    # an excursion of 0.8 cm is under the threshold of 1 cm
    root[:, 0] = 0.004 * np.sin(2 * np.pi * t / 10.0)
    assert Q.take_statistics(root, rot, FPS)["shifts_per_min"] == 0.0


def test_statistics_do_not_depend_on_where_the_person_faces() -> None:
    root, rot = _still(60.0)
    t = np.arange(root.shape[0]) / FPS
    root[:, 0] = 0.015 * np.sin(2 * np.pi * t / 7.0)
    j = CANONICAL.index["skullbase"]
    rot[:, j] = R.quat_from_expmap(np.stack([0.1 * np.sin(t), 0.05 * np.cos(0.7 * t),
                                             0 * t], axis=-1))  # fmt: skip
    a = Q.take_statistics(root, rot, FPS)
    turn = R.quat_from_yaw(np.array(1.2))
    rot2 = rot.copy()
    rot2[:, 0] = R.quat_mul(turn, rot[:, 0])
    b = Q.take_statistics(R.quat_rotate(turn, root) + np.array([3.0, 0.0, -1.0]), rot2, FPS)
    for k in Q.STATISTIC_KEYS:
        assert b[k] == pytest.approx(a[k], rel=1e-6, abs=1e-9), k
    assert a["neck_head_deg_s"] > 1.0 and a["tempo_hz"] > 0


def test_excursions_are_a_zig_zag_with_hysteresis() -> None:
    x = np.array([0.0, 0.5, 1.5, 1.2, 2.0, 0.5, 0.9, 0.2, 3.0])
    # up to 2.0 (one leg), down to 0.2 (two), up to 3.0 (three); 1.5 -> 1.2 and 0.5 ->
    # 0.9 are under the threshold
    assert Q.excursions(x, 1.0) == 3
    rng = np.random.default_rng(0)
    assert Q.excursions(0.3 * rng.uniform(size=1000), 1.0) == 0


@pytest.mark.parametrize("fps", [24.0, 30.0, 60.0])
def test_a_single_frame_spike_pops_once_a_fast_gesture_never(fps: float) -> None:
    root, rot = _still(20.0, fps)
    t = np.arange(root.shape[0]) / fps
    e = CANONICAL.index["l_elbow"]
    # a fast, smooth elbow swing: 1.2 rad at up to ~400 deg/s
    rot[:, e] = R.quat_from_expmap(np.stack([0.6 - 0.6 * np.cos(2 * np.pi * t), 0 * t, 0 * t], -1))
    assert not Q.pop_frames(rot, fps).any()
    # one frame of the neck jumps 0.2 rad and comes back
    n = CANONICAL.index["vc4"]
    k = root.shape[0] // 2
    rot[k, n] = R.quat_from_expmap(np.array([0.0, 0.2, 0.0]))
    pops = Q.pop_frames(rot, fps)
    assert pops.sum() == 1 and abs(int(np.flatnonzero(pops)[0]) - k) <= 1
    assert Q.take_statistics(root, rot, fps)["pops_per_min"] == pytest.approx(3.0)


def test_foot_motion_and_sway_ratio() -> None:
    root, rot = _still(60.0)
    t = np.arange(root.shape[0]) / FPS
    # the whole body glides 1 cm/s forwards: so do the feet
    root[:, 2] = 0.01 * t
    s = Q.take_statistics(root, rot, FPS)
    assert s["foot_cm_s"] == pytest.approx(1.0, rel=0.02)
    assert Q.sway_ratio([{"sway_cm": 0.5}, {"sway_cm": 2.0}, {"sway_cm": 1.0}]) == 4.0
    p = Q.percentiles([1.0, 2.0, 3.0])
    assert p["median"] == 2.0 and p["min"] == 1.0 and p["max"] == 3.0


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda r, q: (r[:1], q[:1]), "at least two frames"),
        (lambda r, q: (r, q[:, :24]), "rotations (F, 25, 4)"),
        (lambda r, q: (r * np.nan, q), "finite"),
    ],
)
def test_bad_takes_are_refused(change, message: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        Q.take_statistics(*change(*_still(5.0)), FPS)
    with pytest.raises(ValueError, match="fps"):
        Q.take_statistics(*_still(5.0), 0.0)

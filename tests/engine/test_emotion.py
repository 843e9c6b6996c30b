"""The emotion state model: disc clamping, discrete-emotion mapping, pause law, smoothing."""

from __future__ import annotations

import itertools
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from posecast.engine.core import emotion as em
from posecast.engine.core.emotion import (
    BIG6,
    EMOTION_ANGLES,
    EVERYDAY,
    OCC,
    STYLE_NAMES,
    STYLES,
    EmotionInterval,
    clamp_to_disc,
    emotion_direction,
    emotions_to_disc,
    emotions_to_disc_batch,
    intervals_contain,
    nearest_style,
    pause_offset,
    smooth_emotion,
)

finite = st.floats(-10.0, 10.0, allow_nan=False)
unit = st.floats(0.0, 1.0)


# --------------------------------------------------------------------------- the table
def _doc_table() -> dict[str, float]:
    assert em.__doc__ is not None
    rows = re.findall(r"^    ([a-z-]+) +(\d+\.\d) ", em.__doc__, flags=re.M)
    return {name: float(angle) for name, angle in rows}


def test_docstring_table_lists_every_placement_at_its_angle() -> None:
    table = _doc_table()
    assert set(table) == set(EMOTION_ANGLES)
    for name, angle in table.items():
        assert round(EMOTION_ANGLES[name], 1) == pytest.approx(angle), name


def test_every_vocabulary_word_is_placed() -> None:
    assert len(BIG6) == 6 and len(OCC) == 22 and len(EVERYDAY) == 17
    for name in (*BIG6, *OCC, *EVERYDAY, "liking", "disliking"):
        assert name in EMOTION_ANGLES


def test_angles_follow_the_circumplex_quadrants() -> None:
    positive = ("happiness", "joy", "hope", "pride", "admiration", "relief", "satisfaction",
                "gratitude", "love", "pleased", "relaxed", "excited", "surprise")  # fmt: skip
    negative = ("anger", "fear", "sadness", "disgust", "distress", "shame", "hate",
                "reproach", "resentment", "bored", "worried")  # fmt: skip
    active = ("anger", "fear", "surprise", "hate", "excited", "happiness", "gratification")
    passive = ("sadness", "bored", "relaxed", "relief", "satisfaction", "distress")
    for n in positive:
        assert emotion_direction(n)[0] > 0, n
    for n in negative:
        assert emotion_direction(n)[0] < 0, n
    for n in active:
        assert emotion_direction(n)[1] > 0, n
    for n in passive:
        assert emotion_direction(n)[1] < 0, n
    # anchors of Russell's circle
    assert EMOTION_ANGLES["pleased"] == 0.0
    assert EMOTION_ANGLES["excited"] == 45.0
    assert EMOTION_ANGLES["relaxed"] == 315.0


def test_names_are_normalised_and_synonyms_share_angles() -> None:
    assert emotion_direction("Happy_For") == emotion_direction("happy-for")
    assert emotion_direction("FEARS confirmed") == emotion_direction("fears-confirmed")
    assert emotion_direction("happy") == emotion_direction("happiness")
    assert emotion_direction("afraid") == emotion_direction("fear")
    assert emotion_direction("neutral") == (0.0, 0.0)
    with pytest.raises(ValueError, match="unknown emotion 'glee'"):
        emotion_direction("glee")


# --------------------------------------------------------------------------- mapping
def test_one_emotion_lands_at_its_angle_with_radius_the_intensity() -> None:
    e, a = emotions_to_disc({"anger": 0.6})
    assert math.hypot(e, a) == pytest.approx(0.6)
    assert math.degrees(math.atan2(a, e)) % 360 == pytest.approx(EMOTION_ANGLES["anger"])


def test_emotions_combine_as_a_weighted_vector_sum_clamped() -> None:
    # pleased (0 deg) and excited (45 deg): the sum, well inside the disc
    e, a = emotions_to_disc({"pleased": 0.4, "excited": 0.4})
    c = math.cos(math.radians(45))
    assert (e, a) == pytest.approx((0.4 + 0.4 * c, 0.4 * c))
    # opposite directions cancel
    e, a = emotions_to_disc({"pleased": 0.5, "happiness": 0.0, "sadness": 0.0})
    assert (e, a) == pytest.approx((0.5, 0.0))
    e, a = emotions_to_disc({"joy": 0.7, "gratitude": 0.7})  # same angle, sum 1.4 -> rim
    assert math.hypot(e, a) == pytest.approx(1.0)
    assert math.atan2(a, e) == pytest.approx(math.radians(EMOTION_ANGLES["joy"]))
    assert emotions_to_disc({}) == (0.0, 0.0)
    assert emotions_to_disc({"neutral": 1.0}) == (0.0, 0.0)


@pytest.mark.parametrize(
    ("emotions", "message"),
    [
        ({"glee": 0.5}, "unknown emotion 'glee'"),
        ({"joy": 1.5}, r"intensity of 'joy' must lie in \[0, 1\]"),
        ({"joy": -0.1}, r"must lie in \[0, 1\]"),
        ({"joy": float("nan")}, r"must lie in \[0, 1\]"),
        ({"joy": True}, "must be a number"),
        ({"joy": "0.5"}, "must be a number"),
        ({"happy_for": 0.1, "happy-for": 0.2}, "given twice"),
    ],
)
def test_emotion_mapping_errors(emotions: dict[str, float], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        emotions_to_disc(emotions)


def test_batch_mapping_equals_one_by_one() -> None:
    rng = np.random.default_rng(7)
    names = ["happiness", "sadness", "anger", "hope", "relief", "neutral"]
    w = rng.uniform(0.0, 1.0, size=(200, len(names))) * (rng.random((200, len(names))) < 0.4)
    batch = emotions_to_disc_batch(names, w)
    assert batch.shape == (200, 2)
    one = np.array([emotions_to_disc(dict(zip(names, row, strict=True))) for row in w])
    np.testing.assert_allclose(batch, one, atol=1e-12)
    with pytest.raises(ValueError, match=r"shape \(N, 6\)"):
        emotions_to_disc_batch(names, w[:, :3])
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        emotions_to_disc_batch(names, w + 1.0)


# --------------------------------------------------------------------------- clamping
@given(st.lists(st.tuples(finite, finite), min_size=1, max_size=50))
def test_clamp_properties(pts: list[tuple[float, float]]) -> None:
    p = np.array(pts)
    out = clamp_to_disc(p)
    r_in = np.hypot(p[:, 0], p[:, 1])
    r_out = np.hypot(out[:, 0], out[:, 1])
    assert np.all(r_out <= 1.0 + 1e-12)
    assert np.all(np.abs(out) <= 1.0 + 1e-12)
    inside = r_in <= 1.0
    np.testing.assert_array_equal(out[inside], p[inside])
    outside = ~inside
    np.testing.assert_allclose(r_out[outside], 1.0)
    # the angle is kept
    np.testing.assert_allclose(out[outside] * r_in[outside, None], p[outside], atol=1e-9)
    np.testing.assert_allclose(clamp_to_disc(out), out)  # idempotent
    # the scalar form agrees with the array form
    e, a = clamp_to_disc(float(p[0, 0]), float(p[0, 1]))
    assert isinstance(e, float) and isinstance(a, float)
    assert (e, a) == pytest.approx(tuple(out[0]))
    ee, aa = clamp_to_disc(p[:, 0], p[:, 1])
    np.testing.assert_allclose(np.stack([ee, aa], axis=-1), out)


def test_clamp_errors() -> None:
    with pytest.raises(ValueError, match="finite"):
        clamp_to_disc(float("nan"), 0.0)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 2\)"):
        clamp_to_disc(np.zeros((4, 3)))


# --------------------------------------------------------------------------- pause law
def test_pause_offset_equation_2_defaults() -> None:
    # alpha = beta = 1: full activation removes the offset, full passivity doubles it
    assert pause_offset(4.0, -1.0) == pytest.approx(8.0)
    assert pause_offset(4.0, 0.0) == pytest.approx(4.0)
    assert pause_offset(4.0, 1.0) == pytest.approx(0.0)
    assert pause_offset(4.0, 0.5, alpha=2.0, beta=0.5) == pytest.approx((2.0 - 0.5) * 0.5 * 4.0)
    assert isinstance(pause_offset(1.0, 0.2), float)


@given(
    st.lists(
        st.tuples(st.floats(0, 30), st.floats(-1, 1), st.floats(1, 5), st.floats(0, 5)),
        min_size=1,
        max_size=40,
    )
)
def test_pause_offset_properties(rows: list[tuple[float, float, float, float]]) -> None:
    po, ea, al, be = (np.array(c) for c in zip(*rows, strict=True))
    out = pause_offset(po, ea, al, be)
    assert out.shape == po.shape
    np.testing.assert_allclose(out, (al - ea) * be * po)
    assert np.all(out >= 0.0)
    # more activation, shorter pauses
    higher = pause_offset(po, np.minimum(ea + 0.1, 1.0), al, be)
    assert np.all(higher <= out + 1e-12)


def test_pause_offset_mean_rest_follows_the_law() -> None:
    """The rest drawn from [p_m, p_m + p_o'] averages p_m + p_o'/2 for e_a = -1, 0, 1."""
    rng = np.random.default_rng(3)
    p_m, p_o = 2.0, 4.0
    ea = np.repeat([-1.0, 0.0, 1.0], 20_000)
    rests = p_m + rng.uniform(0.0, 1.0, ea.shape) * pause_offset(np.full(ea.shape, p_o), ea)
    for level, expect in ((-1.0, p_m + 4.0), (0.0, p_m + 2.0), (1.0, p_m)):
        assert rests[ea == level].mean() == pytest.approx(expect, rel=0.05)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((1.0, 0.0, 0.9, 1.0), "alpha must be >= 1"),
        ((1.0, 0.0, 1.0, -0.1), "beta must be >= 0"),
        ((-1.0, 0.0), "p_o must be >= 0"),
        ((1.0, 1.5), r"e_a must lie in \[-1, 1\]"),
        ((1.0, float("nan")), "finite"),
        ((np.ones(3), np.zeros(3), np.array([1.0, 0.5, 1.0])), "alpha must be >= 1"),
    ],
)
def test_pause_offset_errors(args: tuple[Any, ...], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        pause_offset(*args)


# --------------------------------------------------------------------------- smoothing
def test_smoothing_is_exponential_and_per_character() -> None:
    cur = np.zeros((3, 2))
    tgt = np.array([[1.0, 0.0], [0.0, -1.0], [0.6, 0.6]])
    out = smooth_emotion(cur, tgt, dt=0.5, tau=np.array([0.5, 1.0, 0.0]))
    np.testing.assert_allclose(out[0], tgt[0] * (1 - math.exp(-1)))
    np.testing.assert_allclose(out[1], tgt[1] * (1 - math.exp(-0.5)))
    np.testing.assert_allclose(out[2], tgt[2])  # tau 0 jumps
    np.testing.assert_allclose(smooth_emotion(tgt, tgt, 0.1, 1.0), tgt)
    single = smooth_emotion(np.array([0.2, 0.1]), np.array([-0.5, 0.5]), 0.1, 2.0)
    assert single.shape == (2,)


@given(
    st.tuples(st.floats(-0.7, 0.7), st.floats(-0.7, 0.7)),
    st.tuples(st.floats(-0.7, 0.7), st.floats(-0.7, 0.7)),
    st.floats(0.0, 2.0), st.floats(0.0, 2.0), st.floats(0.01, 5.0),
)  # fmt: skip
def test_smoothing_composes_and_stays_on_the_segment(
    c: tuple[float, float], t: tuple[float, float], dt1: float, dt2: float, tau: float
) -> None:
    cur, tgt = np.array([c]), np.array([t])
    two = smooth_emotion(smooth_emotion(cur, tgt, dt1, tau), tgt, dt2, tau)
    one = smooth_emotion(cur, tgt, dt1 + dt2, tau)
    np.testing.assert_allclose(two, one, atol=1e-12)
    # never overshoots: the distance to the target only shrinks
    assert np.linalg.norm(one - tgt) <= np.linalg.norm(cur - tgt) + 1e-12
    assert np.linalg.norm(one) <= 1.0


def test_smoothing_errors() -> None:
    z = np.zeros((2, 2))
    with pytest.raises(ValueError, match=r"must both have shape \(N, 2\)"):
        smooth_emotion(z, np.zeros((3, 2)), 0.1, 1.0)
    with pytest.raises(ValueError, match="dt must be"):
        smooth_emotion(z, z, -0.1, 1.0)
    with pytest.raises(ValueError, match="tau must be finite"):
        smooth_emotion(z, z, 0.1, -1.0)
    with pytest.raises(ValueError, match=r"tau must be a scalar or have shape \(N,\)"):
        smooth_emotion(z, z, 0.1, np.ones(3))


# --------------------------------------------------------------------------- intervals
def test_interval_contains_vectorised_and_inclusive() -> None:
    iv = EmotionInterval(-0.2, 0.4, 0.0, 0.5)
    pts = np.array([[0.0, 0.2], [-0.2, 0.0], [0.4, 0.5], [0.41, 0.2], [0.0, -0.01]])
    np.testing.assert_array_equal(iv.contains(pts), [True, True, True, False, False])
    assert iv.contains(np.array([0.0, 0.2])) is True
    assert iv.contains((0.5, 0.5)) is False
    np.testing.assert_array_equal(iv.as_array(), np.float32([-0.2, 0.4, 0.0, 0.5]))
    back = EmotionInterval.from_array(iv.as_array())
    assert (back.e_min, back.e_max, back.a_min, back.a_max) == pytest.approx((-0.2, 0.4, 0.0, 0.5))
    assert iv.center == pytest.approx((0.1, 0.25))
    assert EmotionInterval.around(0.95, 0.0, 0.1) == EmotionInterval(0.85, 1.0, -0.1, 0.1)


def test_intervals_contain_equals_per_interval_contains() -> None:
    rng = np.random.default_rng(11)
    lo = rng.uniform(-1, 0.5, size=(30, 2))
    hi = np.minimum(lo + rng.uniform(0.05, 0.6, size=(30, 2)), 1.0)
    table = np.stack([lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1]], axis=1)
    pts = clamp_to_disc(rng.uniform(-1, 1, size=(500, 2)))
    got = intervals_contain(table, pts)
    assert got.shape == (500, 30)
    for c in range(30):
        np.testing.assert_array_equal(got[:, c], EmotionInterval.from_array(table[c]).contains(pts))


@pytest.mark.parametrize(
    ("bounds", "message"),
    [((0.5, 0.1, 0.0, 0.1), "e_min <= e_max"), ((0.0, 1.5, 0.0, 0.1), r"\[-1, 1\]"),
     ((0.0, 0.1, 0.3, 0.2), "a_min <= a_max"), ((0.0, float("nan"), 0.0, 0.1), r"\[-1, 1\]")],
)  # fmt: skip
def test_interval_errors(bounds: tuple[float, float, float, float], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        EmotionInterval(*bounds)


# --------------------------------------------------------------------------- styles
def test_styles_cover_the_bandai_styles(mocap_dir: Path) -> None:
    cfg = mocap_dir / "bandai-namco" / "dataset-1" / "cfg" / "style_label.txt"
    labels = [ln.strip().removeprefix("dataset-1_") for ln in cfg.read_text().splitlines()]
    labelled = {s for s in labels if s}
    # the file lists styles and nothing else
    in_files = {p.name.split("_")[2] for p in (cfg.parent.parent / "data").glob("*.bvh")}
    assert labelled == set(STYLE_NAMES)
    assert in_files <= set(STYLE_NAMES)


def test_style_placements_are_consistent() -> None:
    for s in STYLES.values():
        e, a = s.point
        assert math.hypot(e, a) <= 1.0
        assert s.interval.contains(s.point)
    for x, y in itertools.combinations(STYLES.values(), 2):
        assert not x.interval.overlaps(y.interval), (x.name, y.name)
    assert STYLES["normal"].point == (0.0, 0.0)
    assert STYLES["happy"].point[0] > 0.5
    assert STYLES["sad"].point[0] < -0.5 and STYLES["sad"].point[1] < 0
    assert STYLES["angry"].point[0] < 0 < STYLES["angry"].point[1]
    assert STYLES["tired"].point[1] < -0.5 and STYLES["active"].point[1] > 0.5


def test_nearest_style() -> None:
    pts = np.array([s.point for s in STYLES.values()])
    np.testing.assert_array_equal(nearest_style(pts), np.arange(len(STYLE_NAMES)))
    emotions = np.array(
        [emotions_to_disc({"sadness": 0.9}), emotions_to_disc({"anger": 0.8}),
         emotions_to_disc({"happiness": 0.7}), (0.02, -0.03)]
    )  # fmt: skip
    got = [STYLE_NAMES[i] for i in nearest_style(emotions)]
    assert got == ["sad", "angry", "happy", "normal"]
    few = ["normal", "sad"]
    assert [few[i] for i in nearest_style(emotions, few)] == ["sad", "normal", "normal", "normal"]
    with pytest.raises(ValueError, match="unknown style"):
        nearest_style(emotions, ["grumpy"])


@settings(max_examples=50)
@given(st.dictionaries(st.sampled_from(sorted(EMOTION_ANGLES)), unit, max_size=6))
def test_any_mix_of_emotions_lands_in_the_disc(mix: dict[str, float]) -> None:
    e, a = emotions_to_disc(mix)
    assert math.hypot(e, a) <= 1.0 + 1e-12

"""The face: prototypes, BML face behaviours, lip sync, blinks, eyes, batching."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from posecast.engine.core.emotion import emotion_direction
from posecast.engine.database.motiondb import MotionDB
from posecast.engine.face.expressions import PROTOTYPE_ARKIT, PROTOTYPE_NAMES, prototype_weights
from posecast.engine.face.model import BLINK_RATE_REST, Face, FaceParams
from posecast.engine.face.speech import (
    VISEME_TARGETS,
    VISEMES,
    char_times,
    letter_to_sound,
    segments_from_text,
)
from posecast.engine.face.units import ARKIT_INDEX, AU_TO_ARKIT, NUM_AU
from posecast.engine.gesture.realizer import Realizer
from posecast.engine.simulation import Simulation
from posecast.formats.bml import parse_bml
from posecast.formats.pronunciation import load_cmudict

NS = 'xmlns="http://www.bml-initiative.org/bml/bml-1.0"'
J = ARKIT_INDEX


def bml(body: str, bid: str = "b1") -> object:
    return parse_bml(f'<bml {NS} id="{bid}" characterId="ann">{body}</bml>')


def make(db: MotionDB, **kw: object) -> tuple[Simulation, Realizer]:
    sim = Simulation(db, seed=3)
    sim.add_character("ann", face=FaceParams(asymmetry=0.0))
    r = Realizer(sim, pronunciations=load_cmudict(), **kw)  # type: ignore[arg-type]
    sim.layers.append(r)
    return sim, r


def test_the_map_covers_all_52_shapes() -> None:
    assert AU_TO_ARKIT.shape == (2 * NUM_AU, 52)
    reached = AU_TO_ARKIT.any(axis=0)
    eye_look = [i for n, i in J.items() if n.startswith("eyeLook")]
    assert reached.sum() == 52 - len(eye_look) and not reached[eye_look].any()


@pytest.mark.parametrize("name", ["happiness", "surprise", "anger", "fear", "disgust", "sadness"])
def test_an_emotion_shows_its_prototype_within_its_smoothing_time(starter_db: MotionDB,
                                                                   name: str) -> None:  # fmt: skip
    sim, _ = make(starter_db)
    sim.face.noise_amp[:] = 0.0  # type: ignore[union-attr]
    e, a = emotion_direction(name)
    sim.set_emotion("ann", e, a)
    tau = sim.get("ann").profile.emotion_tau
    want = PROTOTYPE_ARKIT[PROTOTYPE_NAMES.index(name)]
    mouth = [i for n, i in J.items() if not n.startswith(("eyeLook", "eyeBlink"))]
    # after three time constants the emotion is 95% there, and so is its face
    for _ in range(math.ceil(3 * tau * sim.tick_rate)):
        f = sim.step().face
    assert f is not None
    got = f.planes[mouth, 0]
    w = want[mouth]
    assert np.abs(got - 0.95 * w).max() < 0.06
    # it is this prototype's face, not another's
    dist = np.abs(PROTOTYPE_ARKIT[:, mouth] - got[None, :]).sum(axis=1)
    assert PROTOTYPE_NAMES[int(np.argmin(dist))] == name
    assert prototype_weights(np.array([[e, a]]))[0].max() == pytest.approx(1.0, abs=1e-6)


def test_a_face_lexeme_peaks_at_its_stroke(starter_db: MotionDB) -> None:
    sim, r = make(starter_db)
    sim.face.noise_amp[:] = 0.0  # type: ignore[union-attr]
    res = r.submit(bml('<faceLexeme id="f1" lexeme="RAISE_BROWS" amount="0.9" start="0.2" '
                       'stroke="1.1" end="2.5"/>'))  # fmt: skip
    assert res.accepted and not res.warnings
    brow = []
    for _ in range(110):
        out = sim.step()
        assert out.face is not None
        brow.append((out.tick, float(out.face.planes[J["browOuterUpLeft"], 0])))
    ticks, v = np.array(brow).T
    stroke_tick = res.start_tick + 1.1 * sim.tick_rate
    assert abs(ticks[np.argmax(v)] - stroke_tick) <= 1.0
    assert v.max() == pytest.approx(0.9, abs=0.02)
    assert v[ticks < res.start_tick + 0.2 * sim.tick_rate].max() < 0.01  # not before start
    assert v[ticks > res.start_tick + 2.5 * sim.tick_rate + 1].max() < 0.01  # gone after end


def _speech_run(sim: Simulation, r: Realizer, xml: str, ticks: int
                ) -> tuple[np.ndarray, np.ndarray, dict[str, float], int]:  # fmt: skip
    res = r.submit(bml(xml))
    assert res.accepted, res.warnings
    rows = []
    tk = []
    for _ in range(ticks):
        out = sim.step()
        assert out.face is not None
        rows.append(out.face.planes[:, 0].copy())
        tk.append(out.tick)
    return np.array(tk), np.array(rows), r.schedule_of("b1")["s1"], res.start_tick


def test_speech_moves_the_jaw_only_while_speaking_in_phoneme_order(starter_db: MotionDB) -> None:
    sim, r = make(starter_db)
    tk, w, times, t0 = _speech_run(sim, r, '<speech id="s1" start="0.5"><text>Bob saw a '
                                   'big map</text></speech>', 120)  # fmt: skip
    rate = sim.tick_rate
    start, end = t0 + times["start"] * rate, t0 + times["end"] * rate
    jaw = w[:, J["jawOpen"]]
    outside = (tk < start - 1e-9) | (tk > end + 1)
    assert jaw[outside].max() == 0.0
    assert jaw[~outside].max() > 0.3
    # the visemes in the order of the phonemes: from each segment to the next of another
    # viseme, the mouth moves from nearer the first's target to nearer the second's
    text = "Bob saw a big map"
    dur = times["end"] - times["start"]
    segs = segments_from_text(text, char_times(len(text), [(0, 0.0), (len(text), dur)]),
                              load_cmudict().get)  # fmt: skip
    assert [sg.viseme for sg in segs] == ["PP", "aa", "PP", "SS", "oh", "aa", "PP", "ih",
                                          "kk", "PP", "aa", "PP"]  # fmt: skip
    mouth = [i for n, i in J.items() if n.startswith(("jaw", "mouth", "tongue"))]

    def at(t: float) -> np.ndarray:
        return w[int(np.argmin(np.abs(tk - (start + t * rate))))][mouth]

    vi = {v: i for i, v in enumerate(VISEMES)}
    checked = 0
    for s0, s1 in itertools.pairwise(segs):
        a_, b_ = VISEME_TARGETS[vi[s0.viseme]][mouth], VISEME_TARGETS[vi[s1.viseme]][mouth]
        if s0.viseme == s1.viseme or "kk" in (s0.viseme, s1.viseme):
            continue  # kk borrows its neighbours' lips
        m0, m1 = at(0.5 * (s0.start + s0.end)), at(0.5 * (s1.start + s1.end))
        assert np.abs(m0 - a_).sum() < np.abs(m1 - a_).sum(), (s0, s1)
        assert np.abs(m1 - b_).sum() < np.abs(m0 - b_).sum(), (s0, s1)
        checked += 1
    assert checked >= 8


def test_tts_visemes_drive_the_mouth_at_their_times(starter_db: MotionDB) -> None:
    sim, r = make(starter_db)
    vis = '[{"time": 0, "viseme": "sil"}, {"time": 0.3, "viseme": "aa"}, ' \
          '{"time": 0.6, "viseme": "PP"}, {"time": 0.9, "viseme": "sil"}]'  # fmt: skip
    tk, w, times, t0 = _speech_run(sim, r, f'<speech id="s1"><text>ah ma</text><posecast:visemes '
                                   f'xmlns:posecast="http://posecast.dev/bml">{vis}'
                                   '</posecast:visemes></speech>', 60)  # fmt: skip
    assert times["end"] == pytest.approx(0.9)
    t = (tk - t0) / sim.tick_rate
    jaw = w[:, J["jawOpen"]]
    assert jaw[(t > 0.4) & (t < 0.5)].min() > 0.3  # aa
    assert jaw[(t > 0.70) & (t < 0.8)].max() < jaw[(t > 0.4) & (t < 0.5)].min()  # PP closes
    assert w[(t > 0.70) & (t < 0.8), J["mouthPressLeft"]].min() > 0.2
    assert jaw[t > 1.0].max() == 0.0


def test_blinks_occur_at_the_published_rate() -> None:
    n = 200
    face = Face(30.0, capacity=n, backend="numpy")
    for s in range(n):
        face.add(s, 1000 + s)
    slots = np.arange(n)
    emo = np.zeros((n, 2))
    closed = np.zeros(n, bool)
    count = 0
    minutes = 2.0
    for tick in range(1, int(minutes * 60 * 30) + 1):
        lid = face.step(tick, slots, emo).planes[J["eyeBlinkLeft"]] > 0.5
        count += int((lid & ~closed).sum())
        closed = lid
    rate = count / n / minutes
    assert rate == pytest.approx(BLINK_RATE_REST, rel=0.08)


def test_activation_raises_the_blink_rate() -> None:
    n = 100
    rates = []
    for a in (-0.8, 0.8):
        face = Face(30.0, capacity=n, backend="numpy")
        for s in range(n):
            face.add(s, s)
        emo = np.tile([0.0, a], (n, 1))
        before = face.next_blink.copy()
        starts = 0
        for tick in range(1, 1801):
            face.step(tick, np.arange(n), emo)
        starts = int((face.blink_start > 0).sum())
        rates.append((face.next_blink - before).mean())
        assert starts == n
    assert rates[0] > rates[1]  # calm characters blink less often


def test_bad_face_bml_gets_precise_warnings(starter_db: MotionDB) -> None:
    _sim, r = make(starter_db)
    res = r.submit(bml('<faceLexeme id="f1" lexeme="GRIN_WIDELY"/><faceFacs id="f2" au="3"/>'
                       '<faceFacs id="f3" au="12" side="LEFT" amount="0.4"/>'))  # fmt: skip
    assert res.accepted
    by = {w.id: w for w in res.warnings}
    assert set(by) == {"b1:f1", "b1:f2"}
    assert by["b1:f1"].type == "CANNOT_CREATE_BEHAVIOR"
    assert "'GRIN_WIDELY' is unknown" in by["b1:f1"].description
    assert "RAISE_BROWS" in by["b1:f1"].description
    assert "AU 3 is not one posecast animates" in by["b1:f2"].description
    with pytest.raises(ValueError, match=r"'amount' must be a number in \[0, 1\]"):
        bml('<faceLexeme id="f1" lexeme="SMILE" amount="2"/>')
    with pytest.raises(ValueError, match="side' is 'UP', not one of LEFT, RIGHT, BOTH"):
        bml('<faceFacs id="f1" au="12" side="UP"/>')
    with pytest.raises(ValueError, match="viseme 'zz' is unknown"):
        bml('<speech id="s1"><text>a</text><posecast:visemes xmlns:posecast='
            '"http://posecast.dev/bml">[{"time": 0, "viseme": "zz"}]</posecast:visemes>'
            '</speech>')  # fmt: skip


def test_a_face_shift_lasts_until_the_next(starter_db: MotionDB) -> None:
    sim, r = make(starter_db)
    sim.face.noise_amp[:] = 0.0  # type: ignore[union-attr]
    r.submit(bml('<faceShift id="f1" lexeme="SMILE" amount="0.8"/>'))
    for _ in range(150):
        f = sim.step().face
    assert f is not None and f.planes[J["mouthSmileLeft"], 0] > 0.7
    r.submit(bml('<faceShift id="f1" au="4" amount="0.6"/>', "b2"))
    for _ in range(60):
        f = sim.step().face
    assert f is not None and f.planes[J["mouthSmileLeft"], 0] < 0.05
    assert f.planes[J["browDownLeft"], 0] > 0.5


def test_eyes_follow_a_gaze_target(starter_db: MotionDB) -> None:
    sim, r = make(starter_db)
    r.set_point("door", (3.0, 1.6, 3.0))  # to the character's left, ahead
    r.submit(bml('<gaze id="g1" target="door" influence="EYES"/>'))
    yaws = [float(sim.step().face.eyes[0, 0, 0]) for _ in range(20)]  # type: ignore[union-attr]
    assert max(yaws) > math.radians(15)


def test_batched_faces_equal_one_by_one() -> None:
    n = 6
    emo = np.random.default_rng(0).uniform(-0.7, 0.7, (n, 2))
    crowd = Face(30.0, backend="numpy")
    for s in range(n):
        crowd.add(s, 50 + s)
    singles = [Face(30.0, backend="numpy") for _ in range(n)]
    for s, f in enumerate(singles):
        f.add(0, 50 + s)
    for tick in range(1, 200):
        all_ = crowd.step(tick, np.arange(n), emo)
        for s, f in enumerate(singles):
            one = f.step(tick, np.zeros(1, np.int64), emo[s : s + 1])
            np.testing.assert_allclose(one.planes[:, 0], all_.planes[:, s], atol=1e-6)
            np.testing.assert_allclose(one.eyes[0], all_.eyes[s], atol=1e-6)


def test_letter_to_sound_spells_unknown_words() -> None:
    assert letter_to_sound("blick") == ("B", "L", "IH", "K")
    assert letter_to_sound("shine") == ("SH", "AY", "N")
    assert letter_to_sound("phone") == ("F", "OW", "N")
    assert letter_to_sound("thing") == ("TH", "IH", "NG")


def test_the_compiled_composition_equals_numpy() -> None:
    pytest.importorskip("numba")
    n = 300
    rng = np.random.default_rng(5)
    emo = rng.uniform(-0.8, 0.8, (n, 2))
    faces = [Face(30.0, backend=b) for b in ("numpy", "numba")]
    for f in faces:
        for s in range(n):
            f.add(s, 7 + s)
        f.layers.add_gaze(3, (0.3, -0.2), (0.1, 0.0), (5.0, 10.0, 40.0, 50.0), 30.0)
    slots = np.arange(n)
    sub = slots[::3]  # also a tick of non-contiguous slots
    for tick in range(1, 120):
        sel = slots if tick % 2 else sub
        a, b = (f.step(tick, sel, emo) for f in faces)
        # the two backends' Perlin noise agrees to float32 rounding, the rest exactly
        np.testing.assert_allclose(a.planes, b.planes, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(a.eyes, b.eyes)


def test_expressiveness_scales_and_asymmetry_tilts_the_expression(starter_db: MotionDB) -> None:
    sim, _ = make(starter_db)
    sim.face.noise_amp[:] = 0.0  # type: ignore[union-attr]
    e, a = emotion_direction("happiness")
    sim.set_emotion("ann", e, a, immediate=True)
    smile = J["mouthSmileLeft"], J["mouthSmileRight"]

    def now() -> np.ndarray:
        f = sim.step().face
        assert f is not None
        return f.planes[list(smile), 0]

    full = now()
    sim.set_face("ann", FaceParams(expressiveness=0.5, asymmetry=0.0))
    half = now()
    np.testing.assert_allclose(half, 0.5 * full, atol=1e-6)
    sim.set_face("ann", FaceParams(expressiveness=0.5, asymmetry=0.2))
    left, right = now()
    assert left == pytest.approx(1.2 * half[0], abs=1e-6)
    assert right == pytest.approx(0.8 * half[1], abs=1e-6)
    with pytest.raises(ValueError, match="expressiveness must lie in"):
        sim.set_face("ann", FaceParams(expressiveness=3.0))

"""Recorded faces: the take keeps them, CSV beside BVH, USD blendShapes."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import pytest

from posecast.engine.face.units import ARKIT_NAMES
from posecast.formats.take import TakeBuilder, TakeError, export_bytes, export_take


def _take(face: bool = True):  # type: ignore[no-untyped-def]
    b = TakeBuilder(30.0, ["ann", "bob"])
    rng = np.random.default_rng(0)
    q = np.zeros((2, 25, 4), np.float32)
    q[..., 0] = 1.0
    faces = []
    for f in range(10):
        w = rng.uniform(0, 1, (2, 52)).astype(np.float32)
        e = rng.uniform(-0.3, 0.3, (2, 2, 2)).astype(np.float32)
        faces.append(w)
        if f == 4:
            continue  # a dropped tick: held
        b.add(100 + f, ["ann", "bob"], np.zeros((2, 3)), q, face_weights=w if face else None,
              eyes=e if face else None)  # fmt: skip
    return b.build(), faces


def test_csv_holds_one_characters_face_per_tick(tmp_path: Path) -> None:
    take, faces = _take()
    text = export_bytes(take, "csv", ["bob"]).decode()
    rows = list(csv.reader(io.StringIO(text)))
    assert rows[0][:2] == ["frame", "time"] and rows[0][2:54] == list(ARKIT_NAMES)
    assert rows[0][54:] == ["leftEyeYaw", "leftEyePitch", "rightEyeYaw", "rightEyePitch"]
    assert len(rows) == 1 + 10 and rows[1][0] == "100" and rows[-1][0] == "109"
    got = np.array([[float(v) for v in r[2:54]] for r in rows[1:]])
    np.testing.assert_allclose(got[3], faces[3][1], atol=1e-4)
    np.testing.assert_allclose(got[4], faces[3][1], atol=1e-4)  # the dropped tick holds
    export_take(take, tmp_path / "bob.csv", ["bob"])
    assert (tmp_path / "bob.csv").read_text().startswith("frame,time,eyeBlinkLeft")
    with pytest.raises(TakeError, match="one character"):
        export_bytes(take, "csv")
    bare, _ = _take(face=False)
    with pytest.raises(TakeError, match="no face"):
        export_bytes(bare, "csv", ["ann"])


def test_usd_animations_carry_the_blendshapes(tmp_path: Path) -> None:
    pytest.importorskip("pxr")
    from pxr import Usd, UsdSkel

    take, faces = _take()
    path = tmp_path / "t.usda"
    export_take(take, path)
    stage = Usd.Stage.Open(str(path))
    anims = [UsdSkel.Animation(p) for p in stage.Traverse() if p.IsA(UsdSkel.Animation)]
    assert len(anims) == 2
    a = anims[0]
    assert list(a.GetBlendShapesAttr().Get()) == list(ARKIT_NAMES)
    w = np.array(a.GetBlendShapeWeightsAttr().Get(Usd.TimeCode(2)))
    np.testing.assert_allclose(w, faces[2][0], atol=1e-6)

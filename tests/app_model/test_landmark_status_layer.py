"""A result's 'missing' landmarks (issue 21, item 4) are not edited, so never saved as 'defined'."""

from __future__ import annotations

import json

import numpy as np

from atlasseg.app.model.landmarks import LandmarkLayer
from atlasseg.core.io.markups import LandmarkSet, read_landmarks, write_landmarks


def test_missing_landmarks_stay_out_of_the_editor(tmp_path):
    pts = np.arange(9.0).reshape(3, 3)
    result = LandmarkSet(pts, ("nasion", "prosthion", "bregma"), status=("defined", "missing", "defined"))
    path = write_landmarks(result, tmp_path / "result.mrk.json")
    layer = LandmarkLayer.load(path)
    assert layer.labels == ["nasion", "bregma"]
    np.testing.assert_array_equal(layer.points, pts[[0, 2]])
    saved = layer.save(tmp_path / "edited.mrk.json")
    cps = json.loads(saved.read_text())["markups"][0]["controlPoints"]
    assert [(cp["label"], cp["positionStatus"]) for cp in cps] == [
        ("nasion", "defined"),
        ("bregma", "defined"),
    ]
    assert read_landmarks(saved).labels == ("nasion", "bregma")

"""The stage views' frames (app.model.frames): large meshes get a coarse preview made on the
worker, a recoloured patient shares its preview's geometry, a moved atlas reuses its clustering."""

from __future__ import annotations

import numpy as np

from atlasseg.app.model import review
from atlasseg.app.model.frames import PREVIEW_FACES, PREVIEW_MIN_FACES, input_frames, stage_frames
from atlasseg.core.runs.pipeline import StageResult
from tests.helpers import labelled_ball


def _result(stage, atlas_points, labels):
    return StageResult(stage=stage, atlas_points=atlas_points, labels=labels, info={})


def test_large_meshes_get_previews_small_ones_do_not():
    big = labelled_ball(n_theta=120, n_phi=200)  # ~48k triangles
    small = labelled_ball(n_theta=20, n_phi=30)
    assert len(big.faces) > PREVIEW_MIN_FACES > len(small.faces)
    inputs = input_frames(big, small)
    a, p = inputs.meshes["atlas"], inputs.meshes["patient"]
    assert p.preview is None and p.clustering is None
    prev = a.preview
    assert prev is not None and prev.preview is None
    assert 0.75 * PREVIEW_FACES <= len(prev.faces) <= 1.33 * PREVIEW_FACES
    # preview colours are the label colours of its source vertices; normals are unit and outward
    np.testing.assert_array_equal(prev.rgba, a.rgba[a.clustering.source])
    np.testing.assert_allclose(np.linalg.norm(prev.normals, axis=1), 1.0, atol=1e-5)
    assert np.mean(np.sum(prev.normals * prev.points, axis=1) > 0) > 0.99


def test_stage_frames_reuse_the_inputs_clustering():
    big = labelled_ball(n_theta=120, n_phi=200)
    inputs = input_frames(big, big)
    a, p = inputs.meshes["atlas"], inputs.meshes["patient"]
    moved = big.points * 1.1 + [3.0, 0.0, -1.0]
    labels = np.where(big.points[:, 0] > 0, 1, 2).astype(np.int32)
    rigid = stage_frames(_result("rigid", moved, labels), inputs)
    at, lab = rigid.meshes["atlas@rigid"], rigid.meshes["labels@rigid"]
    assert at.clustering is a.clustering
    np.testing.assert_allclose(at.preview.points, a.clustering.positions(moved))
    np.testing.assert_array_equal(at.preview.faces, a.preview.faces)
    # the patient recoloured: the very arrays of its geometry (the view only writes colours)
    assert lab.points is p.points and lab.preview.points is p.preview.points
    assert lab.preview.faces is p.preview.faces
    np.testing.assert_array_equal(lab.rgba, review.label_rgba(big, labels))
    np.testing.assert_array_equal(lab.preview.rgba, lab.rgba[p.clustering.source])

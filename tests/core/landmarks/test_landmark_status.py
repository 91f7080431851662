"""Landmarks only where the anatomy is (issue 21, item 4): Slicer's 'missing' status for a
landmark whose bones are absent or that is off the patient surface; never 'defined' there."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from atlasseg.core.geometry import median_edge_length
from atlasseg.core.io import read_mesh
from atlasseg.core.io.markups import LandmarkError, LandmarkSet, read_landmarks, write_landmarks
from atlasseg.core.landmarks import (
    OFF_SURFACE_SPACINGS,
    atlas_anchors,
    attach_landmarks,
    closest_on_surface,
    evaluate_landmarks,
    project_landmarks,
)
from atlasseg.core.mesh import LabelledMesh, LabelTable
from atlasseg.core.runs.pipeline import segment
from atlasseg.core.runs.validate import _remove_vertices
from tests.helpers import RESOURCES

NO_JAWS = ("mandible", "lower teeth", "upper teeth")


def _grid(n=21, h=1.0):
    """A flat (n x n) vertex grid in z = 0 with spacing ``h``: (points, faces)."""
    x, y = np.meshgrid(np.arange(n) * h, np.arange(n) * h, indexing="ij")
    pts = np.column_stack([x.ravel(), y.ravel(), np.zeros(n * n)])
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = (
        idx[:-1, :-1].ravel(),
        idx[1:, :-1].ravel(),
        idx[:-1, 1:].ravel(),
        idx[1:, 1:].ravel(),
    )
    return pts, np.vstack([np.column_stack([a, b, c]), np.column_stack([b, d, c])])


def _infradentale(atlas: LabelledMesh) -> np.ndarray:
    """A point where the mandible meets the lower teeth at the front (most anterior, -y in LPS)."""
    ids = {lab.name: lab.id for lab in atlas.table}
    mand = atlas.points[atlas.labels == ids["mandible"]]
    teeth = atlas.points[atlas.labels == ids["lower teeth"]]
    from scipy.spatial import cKDTree

    d, _ = cKDTree(teeth).query(mand)
    near = mand[d < 2 * median_edge_length(atlas.points, atlas.faces)]
    return near[np.argmin(near[:, 1])]


@pytest.fixture(scope="module")
def no_jaws_run():
    """The bundled atlas, with an infradentale added to its landmarks, on a patient made from it
    without mandible and teeth, rotated 25 deg, scaled 1.1 and moved."""
    atlas = read_mesh(RESOURCES / "skull_atlas.vtp")
    lms = read_landmarks(RESOURCES / "skull_atlas.mrk.json")
    lms = LandmarkSet(
        np.vstack([lms.points, _infradentale(atlas)]),
        lms.labels + ("infradentale",),
        coordinate_system=lms.coordinate_system,
    )
    anchors = attach_landmarks(atlas.points, atlas.faces, lms, labels=atlas.labels)
    gone = [lab.id for lab in atlas.table if lab.name in NO_JAWS]
    used, faces = _remove_vertices(atlas.points, atlas.faces, ~np.isin(atlas.labels, gone))
    rot = Rotation.from_rotvec([0.2, -0.3, 0.25]).as_matrix()
    pts = 1.1 * atlas.points[used] @ rot.T + np.array([40.0, -15.0, 7.0])
    patient = LabelledMesh(pts, faces, None, has_labels=False)
    result = segment(atlas, patient, landmarks=anchors)
    return atlas, anchors, patient, result, gone


@pytest.mark.slow
def test_landmarks_on_absent_bones_are_missing(no_jaws_run):
    _atlas, anchors, _patient, result, gone = no_jaws_run
    assert set(gone) <= set(result.absent_labels)
    lm = result.landmarks
    on_gone = {lab for lab, bones in zip(anchors.landmarks.labels, anchors.bones) if set(bones) & set(gone)}
    assert {"prosthion", "infradentale"} <= on_gone
    assert set(lm.missing) == on_gone
    for i, label in enumerate(lm.landmarks.labels):
        if label in on_gone:
            assert lm.landmarks.status[i] == "missing"
            assert "anchoring bone absent on the patient" in lm.reasons[i]
    assert "teeth" in lm.reasons[lm.landmarks.labels.index("prosthion")]
    assert "mandible" in lm.reasons[lm.landmarks.labels.index("infradentale")]
    # the report and the warnings say which and why
    report = lm.to_dict()
    assert {m["label"] for m in report["missing"]} == on_gone
    assert report["defined"] == len(lm.landmarks) - len(on_gone)
    assert any("prosthion" in w and "missing" in w for w in result.warnings)


@pytest.mark.slow
def test_every_defined_landmark_is_on_the_surface(no_jaws_run):
    _, _, patient, result, _ = no_jaws_run
    lm = result.landmarks
    ok = lm.landmarks.defined
    assert ok.sum() >= 14
    spacing = median_edge_length(patient.points, patient.faces)
    _, _, dist = closest_on_surface(patient.points, patient.faces, lm.landmarks.points[ok])
    assert dist.max() < 1e-6 * spacing
    assert lm.projection_distance[ok].max() <= OFF_SURFACE_SPACINGS * spacing


def test_landmark_pushed_off_the_surface_is_missing_with_the_reason():
    pts, faces = _grid(h=2.0)
    h = median_edge_length(pts, faces)
    lms = LandmarkSet(np.zeros((4, 3)), ("on", "near", "just within", "off"))
    positions = np.array([[10.0, 10.0, 0.0], [12.0, 14.0, 1.0 * h], [20.0, 20.0, -1.99 * h], [8.0, 16.0, 5.0 * h]])
    out = project_landmarks(lms, positions, pts, faces)
    assert out.landmarks.status == ("defined", "defined", "defined", "missing")
    assert out.missing == ("off",)
    assert "vertex spacings" in out.reasons[3] and "5.0" in out.reasons[3]
    assert out.reasons[:3] == ("", "", "")
    np.testing.assert_allclose(out.landmarks.points[:, 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(out.projection_distance, [0, h, 1.99 * h, 5 * h], atol=1e-9)
    # a stricter limit makes the 1.99 h one missing too
    strict = project_landmarks(lms, positions, pts, faces, max_spacings=1.5)
    assert strict.missing == ("just within", "off")


def test_without_bones_marks_and_names():
    pts, faces = _grid()
    lms = LandmarkSet(np.zeros((3, 3)), ("a", "b", "c"))
    out = project_landmarks(lms, np.array([[1.0, 1, 0], [2, 2, 0], [3, 3, 9]]), pts, faces, bones=((1,), (2, 3), (4,)))
    table = LabelTable.default_for(range(1, 5))
    marked = out.without_bones([3, 4], table)
    assert marked.landmarks.status == ("defined", "missing", "missing")
    assert marked.reasons[1] == "anchoring bone absent on the patient: label 3"
    assert marked.reasons[2].startswith("9 from the patient surface") and marked.reasons[2].endswith("label 4")
    assert out.without_bones([]) is out
    assert "2 of 3 landmarks not placed" in marked.note() and out.without_bones([1]).note().startswith("2 of 3")
    assert project_landmarks(lms, np.array([[1.0, 1, 0]] * 3), pts, faces).note() == ""


def test_anchoring_bones_of_the_bundled_atlas():
    atlas = read_mesh(RESOURCES / "skull_atlas.vtp")
    anchors = atlas_anchors(atlas, RESOURCES / "skull_atlas.vtp")
    ids = {lab.name: lab.id for lab in atlas.table}
    bones = dict(zip(anchors.landmarks.labels, anchors.bones))
    assert ids["upper teeth"] in bones["prosthion"]
    assert {ids["left maxilla"], ids["right maxilla"]} <= set(bones["prosthion"])
    assert bones["bregma"] and ids["frontal bone"] in bones["bregma"]
    assert all(ids["mandible"] not in b for b in anchors.bones)
    # without the labels there are no bones, and nothing is marked
    plain = attach_landmarks(atlas.points, atlas.faces, anchors.landmarks)
    assert plain.bones == ()
    with pytest.raises(LandmarkError, match="labels"):
        attach_landmarks(atlas.points, atlas.faces, anchors.landmarks, labels=atlas.labels[:-1])


def test_missing_atlas_landmarks_are_not_anchored():
    pts, faces = _grid()
    lms = LandmarkSet(np.array([[1.0, 1, 0], [2, 2, 0]]), ("a", "b"), status=("defined", "missing"))
    anchors = attach_landmarks(pts, faces, lms)
    assert anchors.landmarks.labels == ("a",)
    assert any("not defined" in w and "'b'" in w for w in anchors.warnings)


@pytest.mark.slow
def test_mrk_json_round_trip_keeps_the_status(tmp_path, no_jaws_run):
    lm = no_jaws_run[3].landmarks
    path = write_landmarks(lm.landmarks, tmp_path / "out.mrk.json")
    cps = json.loads(path.read_text())["markups"][0]["controlPoints"]
    assert [cp["positionStatus"] for cp in cps] == list(lm.landmarks.status)
    assert {cp["label"] for cp in cps if cp["positionStatus"] == "missing"} == set(lm.missing)
    back = read_landmarks(path)
    assert back.status == lm.landmarks.status and back.labels == lm.landmarks.labels
    np.testing.assert_allclose(back.points, lm.landmarks.points, atol=1e-6)
    # formats without a status leave the missing points out rather than write them as defined
    fcsv = read_landmarks(write_landmarks(lm.landmarks, tmp_path / "out.fcsv"))
    assert fcsv.labels == tuple(lab for lab in lm.landmarks.labels if lab not in lm.missing)


def test_slicer_missing_point_without_position_is_skipped(tmp_path):
    doc = {
        "@schema": "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
        "Resources/Schema/markups-schema-v1.0.3.json#",
        "markups": [
            {
                "type": "Fiducial",
                "coordinateSystem": "LPS",
                "controlPoints": [
                    {"label": "a", "position": [1, 2, 3], "positionStatus": "defined"},
                    {"label": "b", "position": "", "positionStatus": "missing"},
                    {"label": "c", "position": [4, 5, 6], "positionStatus": "missing"},
                    {"label": "d", "position": [7, 8, 9], "positionStatus": "preview"},
                ],
            }
        ],
    }
    path = tmp_path / "s.mrk.json"
    path.write_text(json.dumps(doc))
    back = read_landmarks(path)
    assert back.labels == ("a", "c") and back.status == ("defined", "missing")
    with pytest.raises(LandmarkError, match="positionStatus"):
        LandmarkSet(np.zeros((1, 3)), ("a",), status=("placed",))


def test_evaluation_skips_missing_landmarks_and_counts_them():
    rng = np.random.default_rng(3)
    truth = LandmarkSet(rng.normal(size=(5, 3)) * 10, ("a", "b", "c", "d", "e"))
    shift = rng.normal(size=(5, 3))
    shift[1] = shift[3] = 100.0  # the missing ones are far off: they must not count
    pred = LandmarkSet(
        truth.points + shift,
        truth.labels,
        status=("defined", "missing", "defined", "missing", "defined"),
    )
    ev = evaluate_landmarks(pred, truth)
    assert ev.labels == ("a", "c", "e") and ev.missing == ("b", "d")
    np.testing.assert_allclose(ev.errors, np.linalg.norm(shift[[0, 2, 4]], axis=1))
    s = ev.summary()
    assert s["missing_skipped"] == 2 and s["missing"] == ["b", "d"] and s["n"] == 3
    assert s["unmatched_pred"] == [] and s["unmatched_truth"] == []
    # matched by order (no labels) the same pairs are skipped
    by_order = evaluate_landmarks(
        LandmarkSet(pred.points, ("",) * 5, status=pred.status),
        LandmarkSet(truth.points, ("",) * 5),
    )
    assert by_order.matched_by == "order" and by_order.missing == ("2", "4")
    np.testing.assert_allclose(by_order.errors, ev.errors)
    from atlasseg.core.cli.landmarks import format_landmark_errors

    assert "skipped: 2 missing (not placed) (b, d)" in format_landmark_errors(ev)
    with pytest.raises(LandmarkError, match="all 5 matched landmark"):
        evaluate_landmarks(pred.with_status(("missing",) * 5), truth)


@pytest.mark.slow
def test_fused_landmarks_on_absent_bones_are_missing(no_jaws_run):
    from atlasseg.core.runs.fusion import FusionParams, segment_multi
    from atlasseg.core.runs.validate import perturbed_atlases

    atlas, anchors, patient, _, _gone = no_jaws_run
    other = perturbed_atlases(atlas, 1, amplitude=0.02, seed=9)[0]
    members = [
        ("a", atlas, anchors),
        (
            "b",
            other,
            attach_landmarks(other.points, other.faces, anchors.landmarks, labels=other.labels),
        ),
    ]
    fused = segment_multi(members, patient, fusion=FusionParams(workers=1)).landmarks
    assert {"prosthion", "infradentale"} <= set(fused.missing)
    assert "anchoring bone absent" in fused.reasons[fused.landmarks.labels.index("prosthion")]
    ok = fused.landmarks.defined
    _, _, dist = closest_on_surface(patient.points, patient.faces, fused.landmarks.points[ok])
    assert ok.sum() >= 13 and dist.max() < 1e-6

"""The local landmark refinement (atlasseg.core.landmarks.refine_landmarks).

The known local warp: a sphere carrying six Gaussian bumps (the "atlas") and the same
sphere, tessellated differently, whose bumps are each slid along the surface by a known
amount in its own direction (the "patient"). The atlas landmarks sit on the bump apexes; the
atlas is handed over as if the global warp had missed the local slides. The refined landmark
must reach the slid apex; the unrefined one stays where it was.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from atlasseg.core.errors import ConfigError
from atlasseg.core.geometry import median_edge_length
from atlasseg.core.io.markups import LandmarkSet, read_landmarks
from atlasseg.core.landmarks import (
    NO_REFINE,
    LandmarkRefineParams,
    attach_landmarks,
    closest_on_surface,
    refine_landmarks,
    transfer_landmarks,
)
from atlasseg.core.runs.validate import retessellate
from tests.helpers import RESOURCES

RADIUS = 10.0
BUMP_HEIGHT = 1.0
BUMP_SIGMA = 1.0
#: the slide of each bump along the sphere (arc length at the apex: 0.05 rad * 11)
SLIDE_ANGLE = 0.05
DIRECTIONS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1.0]])


def _sphere(rotation: np.ndarray):
    import pyvista as pv

    s = pv.Icosphere(radius=RADIUS, nsub=5)  # 10k vertices, edges of 0.38
    return np.asarray(s.points) @ rotation.T, np.asarray(s.faces).reshape(-1, 4)[:, 1:].astype(np.int64)


def _bumped(points: np.ndarray, centres: np.ndarray) -> np.ndarray:
    u = points / np.linalg.norm(points, axis=1, keepdims=True)
    r = np.full(len(u), RADIUS)
    for c in centres:
        r += BUMP_HEIGHT * np.exp(-0.5 * (np.linalg.norm(RADIUS * (u - c), axis=1) / BUMP_SIGMA) ** 2)
    return u * r[:, None]


@pytest.fixture(scope="module")
def slid_bumps():
    """(atlas points, faces, patient points, faces, atlas landmarks, true patient landmarks)."""
    rng = np.random.default_rng(7)
    slid = []
    for d in DIRECTIONS:
        t = np.cross(d, rng.normal(size=3))
        axis = np.cross(d, t / np.linalg.norm(t))
        slid.append(Rotation.from_rotvec(SLIDE_ANGLE * axis / np.linalg.norm(axis)).apply(d))
    a_pts, a_faces = _sphere(np.eye(3))
    p_pts, p_faces = _sphere(Rotation.random(random_state=3).as_matrix())  # another tessellation
    apex = RADIUS + BUMP_HEIGHT
    return (
        _bumped(a_pts, DIRECTIONS),
        a_faces,
        _bumped(p_pts, np.array(slid)),
        p_faces,
        apex * DIRECTIONS,
        apex * np.array(slid),
    )


@pytest.mark.parametrize("winding", ["same", "reversed"])
def test_a_slid_feature_is_recovered(slid_bumps, winding):
    atlas, a_faces, patient, p_faces, lm, truth = slid_bumps
    if winding == "reversed":
        p_faces = p_faces[:, ::-1]
    spacing = median_edge_length(patient, p_faces)
    slide = np.linalg.norm(truth - lm, axis=1)
    assert np.all(slide > 1.3 * spacing)  # the slide is well above the tessellation
    _, plain, _ = closest_on_surface(patient, p_faces, lm)
    assert np.all(np.linalg.norm(plain - truth, axis=1) > 0.9 * slide)  # closest point does not find it
    ref = refine_landmarks(lm, atlas, a_faces, patient, p_faces)
    assert ref.refined.all()
    _, on_surface, _ = closest_on_surface(patient, p_faces, ref.positions)
    err = np.linalg.norm(on_surface - truth, axis=1)
    assert err.max() < 0.25 * spacing, err / spacing  # measured: below 0.13 edge lengths
    np.testing.assert_allclose(ref.shift, slide, atol=0.3 * spacing)


def test_the_same_patch_on_the_patient_stays_put(slid_bumps):
    """Identity: the atlas as the patient (same mesh): nothing moves."""
    atlas, faces, _, _, lm, _ = slid_bumps
    ref = refine_landmarks(lm, atlas, faces, atlas, faces)
    assert ref.refined.all()
    np.testing.assert_allclose(ref.positions, lm, atol=1e-9)


def test_identity_on_the_skull_and_on_a_new_tessellation(small_atlas):
    lms = read_landmarks(RESOURCES / "skull_atlas.mrk.json")
    anchors = attach_landmarks(small_atlas.points, small_atlas.faces, lms)
    on_atlas = anchors.positions(small_atlas.points, small_atlas.faces)
    same = transfer_landmarks(anchors, small_atlas.points, small_atlas.faces, small_atlas.points, small_atlas.faces)
    assert same.extra["refinement"]["applied"] and same.extra["refinement"]["refined"] >= len(lms) - 2
    np.testing.assert_allclose(same.landmarks.points, on_atlas, atol=1e-9 * anchors.spacing)
    # the same surface, re-triangulated: the refinement must not wander off (measured: 0.3 edges at most)
    pts, faces = retessellate(small_atlas, 8000, seed=5)
    out = transfer_landmarks(anchors, small_atlas.points, small_atlas.faces, pts, faces)
    assert np.linalg.norm(out.landmarks.points - on_atlas, axis=1).max() < 0.5 * anchors.spacing


def test_a_region_missing_on_the_patient_keeps_the_unrefined_position(slid_bumps):
    atlas, a_faces, patient, p_faces, lm, truth = slid_bumps
    gone = np.linalg.norm(patient - truth[0], axis=1) < 2.5  # the patient lacks bump 0
    faces = p_faces[~gone[p_faces].any(axis=1)]
    ref = refine_landmarks(lm, atlas, a_faces, patient, faces)
    assert not ref.refined[0] and ref.shift[0] == 0.0
    np.testing.assert_array_equal(ref.positions[0], lm[0])
    assert ref.refined[1:].all()
    assert ref.overlap[0] < LandmarkRefineParams().min_overlap <= ref.overlap[1:].min()


def test_transfer_reports_whether_it_refined(slid_bumps):
    atlas, faces, patient, p_faces, lm, truth = slid_bumps
    anchors = attach_landmarks(atlas, faces, LandmarkSet(lm, tuple(f"b{i}" for i in range(len(lm)))))
    on = transfer_landmarks(anchors, atlas, faces, patient, p_faces)
    off = transfer_landmarks(anchors, atlas, faces, patient, p_faces, refine=NO_REFINE)
    none = transfer_landmarks(anchors, atlas, faces, patient, p_faces, refine=None)
    assert on.extra["refinement"]["applied"] and on.extra["refinement"]["refined"] == len(lm)
    assert off.extra["refinement"] == {"applied": False} == none.extra["refinement"]
    np.testing.assert_array_equal(off.landmarks.points, none.landmarks.points)
    assert all("refine_shift" in row for row in on.rows()) and "refine_shift" not in off.rows()[0]
    d_on = np.linalg.norm(on.landmarks.points - truth, axis=1)
    d_off = np.linalg.norm(off.landmarks.points - truth, axis=1)
    assert d_on.max() < 0.25 * d_off.min()


@pytest.mark.parametrize(
    "key,value",
    [
        ("radius", 0.0),
        ("iterations", 2.5),
        ("huber", -1.0),
        ("min_overlap", 1.5),
        ("symmetric", float("nan")),
    ],
)
def test_bad_parameters_name_the_key(key, value):
    with pytest.raises(ConfigError, match=key):
        LandmarkRefineParams(**{key: value})
    assert not NO_REFINE.enabled and LandmarkRefineParams().enabled


def test_every_numeric_parameter_has_a_finite_range_in_its_metadata():
    """The ranges live in the fields' metadata (check_fields): each bound passes, just past it
    is a ConfigError "landmark refine <key> must be ..., got ..."; so are NaN and a bool."""
    from dataclasses import fields

    from atlasseg.core.fields import field_meta

    meta = field_meta(LandmarkRefineParams)
    numeric = [f for f in fields(LandmarkRefineParams) if f.type in ("int", "float")]
    assert len(numeric) == len(fields(LandmarkRefineParams)) - 1  # all but `enabled`
    for f in numeric:
        lo, hi = meta[f.name]["range"]
        assert np.isfinite(lo) and np.isfinite(hi) and lo < hi, f.name
        assert getattr(LandmarkRefineParams(**{f.name: lo}), f.name) == lo
        assert getattr(LandmarkRefineParams(**{f.name: hi}), f.name) == hi
        step = 1 if f.type == "int" else 1e-6 * (hi - lo)
        for bad in (lo - step, hi + step, float("nan"), True):
            with pytest.raises(ConfigError) as info:
                LandmarkRefineParams(**{f.name: bad})
            assert str(info.value).startswith(f"landmark refine {f.name} must be "), str(info.value)
            assert str(info.value).endswith(f", got {bad!r}")
    with pytest.raises(ConfigError, match="landmark refine enabled must be true or false"):
        LandmarkRefineParams(enabled=1)


@pytest.mark.slow
def test_each_atlas_of_a_fusion_is_refined_before_fusing(small_atlas):
    """iter_run_atlas refines its landmarks on the patient (the fusion's input); on a synthetic
    patient with truth through the true deformation the refinement does not lose accuracy."""
    from atlasseg.core.progress import run_to_end
    from atlasseg.core.runs.fusion import fuse_landmarks, iter_run_atlas
    from atlasseg.core.runs.validate import CaseSpec, landmark_truth, make_case

    lms = read_landmarks(RESOURCES / "skull_atlas.mrk.json")
    anchors = attach_landmarks(small_atlas.points, small_atlas.faces, lms)
    case = make_case(small_atlas, CaseSpec(seed=3, deform=0.08, patient_points=8000))
    patient = case.patient
    run = run_to_end(iter_run_atlas("a", small_atlas, patient, None, anchors, keep_warped=True))
    warped = run.warped_points
    plain = anchors.positions(warped, small_atlas.faces)
    expected = refine_landmarks(
        plain,
        warped,
        small_atlas.faces,
        patient.points,
        patient.faces,
        normals=anchors.normals(warped, small_atlas.faces),
    )
    assert expected.refined.sum() >= len(lms) - 2
    np.testing.assert_allclose(run.landmarks_warped, expected.positions)
    truth = landmark_truth(case, anchors, small_atlas)

    def error(positions):
        _, on_surface, _ = closest_on_surface(patient.points, patient.faces, positions)
        return np.linalg.norm(on_surface - truth, axis=1).mean()

    # the warp is already within 0.1 edge lengths here: the refinement stays within its noise
    # floor (measured +0.06 edges at worst over seeds 3-5, with min_radius_edges 5; without
    # that floor on this coarse atlas, +0.3)
    assert error(run.landmarks_warped) < error(plain) + 0.1 * anchors.spacing * case.scale
    fused = fuse_landmarks([run], np.ones((1, patient.n_points)), patient, lms, refined=True)
    assert fused.extra["refinement"]["applied"]


def test_a_given_patient_tree_gives_the_same_refinement(slid_bumps):
    """The pipeline hands the elastic stage's KD-tree of the patient to the refinement."""
    from atlasseg.core.geometry import surface_tree
    from atlasseg.core.io.markups import LandmarkError

    atlas, a_faces, patient, p_faces, lm, _ = slid_bumps
    plain = refine_landmarks(lm, atlas, a_faces, patient, p_faces)
    given = refine_landmarks(lm, atlas, a_faces, patient, p_faces, patient_tree=surface_tree(patient))
    np.testing.assert_array_equal(plain.positions, given.positions)
    with pytest.raises(LandmarkError, match="KD-tree holds"):
        refine_landmarks(lm, atlas, a_faces, patient, p_faces, patient_tree=surface_tree(atlas[:-5]))

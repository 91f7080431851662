"""The global search on partial scans (issue 21): the largest piece of a cluttered target,
the part search that puts the target's centroid at several points of the source, and the
up-front decision that skips it for a target that looks whole."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from atlasseg.core.progress import run_to_end
from atlasseg.core.registration.rigid import RigidParams
from atlasseg.core.registration.rigid.global_search import looks_whole, principal_rotations, search_poses, shape_gap
from atlasseg.core.registration.rigid.icp import prepare
from atlasseg.core.registration.rigid.matching import largest_piece
from atlasseg.core.registration.rigid.verdict import inlier_fractions
from atlasseg.core.runs.validate import smooth_deformation
from tests.helpers import bundled_atlas, decimated_atlas, submesh
from tests.verdict_cases import (
    BASE_SPECS,
    FACE_BONES,
    RIGHT_ERROR,
    WRONG_ERROR,
    _patient,
    ids,
    registered,
    variants,
)


def _two_pieces(n_a: int, n_b: int):
    """Two strips of triangles, ``n_a`` and ``n_b`` vertices (even counts), apart in x."""
    pts, faces, base = [], [], 0
    for n, x0 in ((n_a, 0.0), (n_b, 100.0)):
        k = n // 2
        xs = x0 + np.arange(k, dtype=np.float64)
        pts.append(np.c_[np.r_[xs, xs], np.r_[np.zeros(k), np.ones(k)], np.zeros(n)])
        i = np.arange(k - 1) + base
        faces.append(np.r_[np.c_[i, i + 1, i + k], np.c_[i + 1, i + k + 1, i + k]])
        base += n
    return np.concatenate(pts), np.concatenate(faces).astype(np.int64)


def test_largest_piece_is_cut_out_only_when_the_rest_is_large():
    pts, faces = _two_pieces(140, 60)
    piece = largest_piece(pts, faces, 0.9)
    assert piece is not None
    p, f = piece
    np.testing.assert_array_equal(p, pts[:140])
    assert f.min() == 0 and f.max() == 139 and len(f) == 2 * 69
    # the piece holds 70% of the vertices: not cut out when 70% is enough, nor without faces
    assert largest_piece(pts, faces, 0.7) is None
    assert largest_piece(pts, faces, 0.0) is None
    assert largest_piece(pts, None, 0.9) is None


@pytest.fixture(scope="module")
def atlas():
    return bundled_atlas()


@pytest.mark.slow
@pytest.mark.parametrize(
    ("part", "seed", "limit"),
    [
        # the pose closest on the whole skull is the truth; a face alone (deformed) is best
        # fitted a little off it, far from the wrong fits
        # one seed of each in make test; the other (15-25 s each) in make test-full, and in
        # the verdict's case set (tests/verdict_cases.py) with both seeds
        pytest.param("face only", 0, WRONG_ERROR, marks=pytest.mark.full),
        ("face only", 1, WRONG_ERROR),
        ("cut at the maxilla, bars and plate", 0, RIGHT_ERROR),
        pytest.param("cut at the maxilla, bars and plate", 1, RIGHT_ERROR, marks=pytest.mark.full),
    ],
)
def test_partial_scans_land_right(atlas, part, seed, limit):
    """Face only, and cut at the maxilla with a head holder's bars and a plate (a third of
    the scan): the search once landed 1.3-3 patient radii off on these."""
    p = variants(atlas, _patient(atlas, BASE_SPECS[seed]), [part])[0]
    case = registered(atlas, p, "found pose", RigidParams())
    assert case.error < limit and not case.failed, (case.error, case.message)


@pytest.fixture(scope="module")
def small_atlas(atlas):
    return decimated_atlas(atlas, 15000)


def _posed(atlas, points: np.ndarray, pose: str) -> np.ndarray:
    """``points`` (of the atlas) deformed (8% of the atlas's RMS radius) and moved: in mm at
    one pose, or in metres at another."""
    rot, scale, shift = {
        "mm": (Rotation.from_euler("xyz", [150.0, -40.0, 70.0], degrees=True), 1.0, [30.0, -20.0, 400.0]),
        "metres": (Rotation.from_euler("zyx", [-100.0, 65.0, 20.0], degrees=True), 1e-3, [0.1, 0.2, -0.05]),
    }[pose]
    moved = smooth_deformation(atlas.points, 0.08, seed=11)(points)
    return scale * rot.apply(moved) + np.asarray(shift)


def _principal_best(atlas, points: np.ndarray, faces: np.ndarray):
    """The problem of the atlas against ``points`` and the best of its principal-axis poses."""
    prob = prepare(atlas.points, points, RigidParams(), atlas.faces, faces)[0]
    starts = [(R, 1.0) for R in principal_rotations(prob)]
    best, _ = run_to_end(search_poses(prob, starts, 0.0, 0.45, "principal-axis pose"))
    return prob, best


@pytest.mark.slow
@pytest.mark.parametrize("pose", ["mm", "metres"])
def test_a_whole_skull_looks_whole_and_a_cut_one_does_not(small_atlas, pose):
    """The up-front decision that skips the part search: the whole skull looks whole; the
    face alone and the lower half do not (their shape, and the principal-axis poses, which
    put the centroids together at the RMS-radius scale, cover little of them)."""
    search = RigidParams().search
    z = small_atlas.points[:, 2]
    cut = {
        "face only": np.isin(small_atlas.labels, ids(small_atlas, FACE_BONES)),
        "lower half": z <= np.median(z),
    }
    whole = _principal_best(small_atlas, _posed(small_atlas, small_atlas.points, pose), small_atlas.faces)
    assert shape_gap(whole[0]) < search.whole_shape and looks_whole(*whole)
    for name, keep in cut.items():
        part = submesh(small_atlas, keep)
        prob, best = _principal_best(small_atlas, _posed(small_atlas, part.points, pose), part.faces)
        # both signals tell, each on its own: the shape, and the coverage of the target
        coverage = inlier_fractions(prob, best, "medium")[1][0]
        assert shape_gap(prob) > search.whole_shape and coverage < search.whole_coverage, (
            name,
            shape_gap(prob),
            coverage,
        )
        assert not looks_whole(prob, best)

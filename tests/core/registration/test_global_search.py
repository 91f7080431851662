"""The global search on partial scans (issue 21): the largest piece of a cluttered target,
and the part search that puts the target's centroid at several points of the source."""

from __future__ import annotations

import numpy as np
import pytest

from atlasseg.core.registration.rigid import RigidParams
from atlasseg.core.registration.rigid.matching import largest_piece
from tests.helpers import bundled_atlas
from tests.verdict_cases import BASE_SPECS, RIGHT_ERROR, WRONG_ERROR, _patient, registered, variants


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

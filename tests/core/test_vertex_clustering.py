"""The preview's vertex clustering (core.vertex_clustering): about the asked-for triangle count,
on the surface, the orientation kept, and one clustering serving a moved copy."""

from __future__ import annotations

import numpy as np
import pytest

from atlasseg.core.geometry import signed_volume
from atlasseg.core.vertex_clustering import cluster_vertices
from tests.helpers import labelled_ball


@pytest.fixture(scope="module")
def ball():
    return labelled_ball(n_theta=150, n_phi=200, scale=10.0)  # ~60k triangles, radius 10


@pytest.mark.parametrize("target", [2_000, 8_000, 20_000])
def test_about_the_asked_triangle_count_on_the_surface(ball, target):
    c = cluster_vertices(ball.points, ball.faces, target)
    assert 0.75 * target <= len(c.faces) <= 1.33 * target
    pts = c.positions(ball.points)
    r = np.linalg.norm(pts, axis=1)
    cube = np.sqrt(2.0 * 4 * np.pi * 100 / target)  # the cube size the target asks for
    assert np.all(np.abs(r - 10.0) < cube)  # every coarse vertex within one cube of the sphere
    assert c.counts.sum() == ball.n_points and np.all(np.bincount(c.cluster) == c.counts)
    # the representative vertex of each cluster is one of its members
    np.testing.assert_array_equal(c.cluster[c.source], np.arange(c.n_points))


def test_orientation_kept_and_no_degenerate_or_repeated_triangles(ball):
    c = cluster_vertices(ball.points, ball.faces, 5_000)
    pts = c.positions(ball.points)
    f = c.faces
    assert np.all((f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2]))
    assert len(np.unique(np.sort(f, axis=1), axis=0)) == len(f)
    # outward-facing like the input: the enclosed volume keeps its sign, near the sphere's
    v0, v1 = signed_volume(ball.points, ball.faces), signed_volume(pts, f)
    assert np.sign(v0) == np.sign(v1) and abs(v1 / v0 - 1) < 0.1


def test_a_moved_copy_uses_the_same_clustering(ball):
    rng = np.random.default_rng(3)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    moved = ball.points @ q.T * 1.7 + np.array([5.0, -2.0, 30.0])
    c = cluster_vertices(ball.points, ball.faces, 4_000)
    np.testing.assert_allclose(c.positions(moved), c.positions(ball.points) @ q.T * 1.7 + [5.0, -2.0, 30.0], atol=1e-9)


def test_empty_surface_refused():
    with pytest.raises(ValueError, match="empty"):
        cluster_vertices(np.zeros((0, 3)), np.zeros((0, 3), int), 100)


def test_outward_oriented_tells_when_back_faces_can_be_skipped(ball):
    from atlasseg.core.geometry import outward_oriented

    f = ball.faces
    assert outward_oriented(ball.points, f)
    c = cluster_vertices(ball.points, f, 5_000)  # the preview of a closed outward surface
    assert outward_oriented(c.positions(ball.points), c.faces)
    assert not outward_oriented(ball.points, f[:, ::-1])  # all inward
    rng = np.random.default_rng(5)
    mixed = f.copy()
    flip = rng.random(len(f)) < 0.02  # 2 % of the triangles wound the other way
    mixed[flip] = mixed[flip][:, ::-1]
    assert not outward_oriented(ball.points, mixed)
    # an open cap (the upper half: a skull cut below) outward, and in any units and place
    top = f[np.all(ball.points[f][:, :, 2] > 0.0, axis=1)]
    assert outward_oriented(ball.points * 1e-3 + 500.0, top)
    assert not outward_oriented(ball.points, top[:, ::-1])
    assert not outward_oriented(ball.points, np.zeros((0, 3), dtype=np.int64))

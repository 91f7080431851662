"""core.paint: region growing (the paper's Algorithm 1), brush, fill, stop rules."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra, shortest_path

from atlasseg.core.graph import adjacency
from atlasseg.core.labels import paint
from tests.helpers import atlas_bones


def grid(nx=30, ny=20, spacing=1.0, z=0.0):
    xs, ys = np.meshgrid(np.arange(nx) * spacing, np.arange(ny) * spacing, indexing="ij")
    pts = np.c_[xs.ravel(), ys.ravel(), np.full(nx * ny, z)]
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = (
        idx[:-1, :-1].ravel(),
        idx[1:, :-1].ravel(),
        idx[1:, 1:].ravel(),
        idx[:-1, 1:].ravel(),
    )
    faces = np.r_[np.c_[a, b, c], np.c_[a, c, d]]
    return pts, faces


def reference_bfs(adj, seed, count, enterable=None):
    """A plain FIFO-queue BFS visiting neighbours in CSR order."""
    order, seen, q = [seed], {seed}, deque([seed])
    while q and len(order) < count:
        v = q.popleft()
        for u in adj.indices[adj.indptr[v] : adj.indptr[v + 1]]:
            u = int(u)
            if u in seen or (enterable is not None and not enterable[u]):
                continue
            seen.add(u)
            order.append(u)
            q.append(u)
            if len(order) >= count:
                break
    return np.array(order)


def is_connected(adj, idx):
    sub = adj[idx][:, idx]
    return connected_components(sub, directed=False)[0] == 1


@pytest.fixture(scope="module")
def bone(bundled_atlas):
    """The left parietal bone of the bundled atlas: a real thin bone (~6.8k vertices, mm)."""
    m = atlas_bones(bundled_atlas, ["left parietal bone"])
    return m.points, m.faces, adjacency(m.faces, m.n_points, m.points)


@pytest.mark.parametrize("n", [0, 1, 7, 100, 2500])
def test_flood_n_neighbours_is_exact_bfs_prefix(bone, rng, n):
    pts, _faces, adj = bone
    seed = int(rng.integers(len(pts)))
    idx = paint.grow_region(adj, seed, n_neighbours=n)
    assert len(idx) == n + 1
    assert idx[0] == seed
    assert len(np.unique(idx)) == n + 1
    assert is_connected(adj, idx)
    np.testing.assert_array_equal(idx, reference_bfs(adj, seed, n + 1))


def test_flood_takes_the_closest_vertices_in_graph_order(bone):
    _pts, _faces, adj = bone
    idx = paint.grow_region(adj, 10, n_neighbours=300)
    hops = shortest_path(adj, unweighted=True, indices=10)
    inside = hops[idx].max()
    # every vertex strictly closer than the last ring reached is included
    assert set(np.flatnonzero(hops < inside)) <= set(idx.tolist())


def test_rings_match_hop_distance():
    pts, faces = grid()
    adj = adjacency(faces, len(pts), pts)
    hops = shortest_path(adj, unweighted=True, indices=250)
    for k in (0, 1, 3, 6):
        idx = paint.grow_region(adj, 250, rings=k)
        assert set(idx.tolist()) == set(np.flatnonzero(hops <= k).tolist())


def test_radius_matches_dijkstra(bone, rng):
    pts, _faces, adj = bone
    for seed in rng.integers(len(pts), size=3):
        d = dijkstra(adj, indices=int(seed))
        idx = paint.grow_region(adj, int(seed), radius=6.0, points=pts)
        np.testing.assert_array_equal(idx, np.flatnonzero(d <= 6.0))


def test_stop_at_labels_and_locked():
    pts, faces = grid()
    adj = adjacency(faces, len(pts), pts)
    labels = np.zeros(len(pts), np.int32)
    wall = np.arange(len(pts)).reshape(30, 20)[15]
    labels[wall] = 3
    seed = int(np.arange(len(pts)).reshape(30, 20)[5, 10])
    idx = paint.grow_region(adj, seed, n_neighbours=500, labels=labels, value=1, stop_at_labels=True)
    assert not np.isin(idx, wall).any()
    assert len(idx) == 15 * 20  # the whole side, and no more
    idx = paint.grow_region(adj, seed, n_neighbours=500, labels=labels, locked=[3])
    assert not np.isin(idx, wall).any()
    # painting the wall's own label may grow through it
    idx = paint.grow_region(adj, seed, n_neighbours=500, labels=labels, value=3, stop_at_labels=True)
    assert np.isin(idx, wall).any()
    assert paint.grow_region(adj, int(wall[0]), n_neighbours=5, labels=labels, locked=[3]).size == 0


def test_crease_stops_growth_on_a_box():
    import pyvista as pv

    box = pv.Box(level=6).triangulate().clean()
    pts = np.asarray(box.points)
    faces = box.faces.reshape(-1, 4)[:, 1:]
    adj = adjacency(faces, len(pts), pts)
    cm = paint.crease_mask(adj, pts, faces, 45.0)
    assert cm.any()
    # symmetric: entry (i, j) is a crease iff (j, i) is
    m = sp.csr_matrix((cm.astype(float), adj.indices, adj.indptr), shape=adj.shape)
    assert abs(m - m.T).sum() == 0
    top = int(np.argmin(np.linalg.norm(pts - [0, 0, 1], axis=1)))
    idx = paint.grow_region(adj, top, n_neighbours=10_000, crease_mask=cm)
    assert np.allclose(pts[idx, 2], 1.0)  # never leaves the top face
    # all of the top face, except possibly its 4 corners (reachable only along the crease)
    assert len(idx) >= int(np.isclose(pts[:, 2], 1.0).sum()) - 4
    for kw in ({"rings": 100}, {"radius": 10.0, "points": pts}):
        assert np.allclose(pts[paint.grow_region(adj, top, crease_mask=cm, **kw), 2], 1.0)
    filled = paint.fill_connected(adj, np.zeros(len(pts), np.int32), top, crease_mask=cm)
    assert np.allclose(pts[filled, 2], 1.0)
    free = paint.grow_region(adj, top, n_neighbours=10_000)
    assert len(free) == len(pts)


def test_dihedral_angles_of_flat_grid_are_zero():
    pts, faces = grid(6, 5)
    e, ang = paint.dihedral_angles(pts, faces)
    assert len(e) > 0 and np.allclose(ang, 0.0, atol=1e-6)


def test_brush_never_jumps_through_a_thin_wall():
    a_pts, a_faces = grid(40, 40, 0.5, z=0.0)
    b_pts, b_faces = grid(40, 40, 0.5, z=1.0)  # a parallel sheet 1 mm away
    pts = np.r_[a_pts, b_pts]
    faces = np.r_[a_faces, b_faces + len(a_pts)]
    adj = adjacency(faces, len(pts), pts)
    centre = int(np.argmin(np.linalg.norm(pts - [10, 10, 0], axis=1)))
    idx = paint.brush(pts, adj, centre, 4.0)
    assert np.all(pts[idx, 2] == 0.0)
    assert np.all(np.linalg.norm(pts[idx] - pts[centre], axis=1) <= 4.0 + 1e-9)
    # a Euclidean ball of the same radius would have taken the far sheet too
    assert (np.linalg.norm(b_pts - pts[centre], axis=1) <= 4.0).sum() > 100


def test_front_facing_mask_limits_a_flood(bone):
    pts, faces, adj = bone
    normals = paint.vertex_normals(pts, faces)
    view = np.array([0.0, -1.0, 0.0])
    ff = paint.front_facing_mask(normals, view)
    assert 0 < ff.sum() < len(pts)
    seed = int(np.flatnonzero(ff)[0])
    idx = paint.grow_region(adj, seed, n_neighbours=3000, allowed_mask=ff)
    assert ff[idx].all()
    cam = pts.mean(axis=0) + [0, 500.0, 0]
    persp = paint.front_facing_mask(normals, points=pts, camera_position=cam)
    assert persp.shape == ff.shape
    sub = paint.front_facing_mask(normals, points=pts, camera_position=cam, indices=np.arange(5))
    np.testing.assert_array_equal(sub, persp[:5])


def test_fill_connected_stops_at_labelled_border():
    pts, faces = grid()
    adj = adjacency(faces, len(pts), pts)
    labels = np.zeros(len(pts), np.int32)
    ids = np.arange(len(pts)).reshape(30, 20)
    labels[ids[12]] = 2
    idx = paint.fill_connected(adj, labels, int(ids[3, 3]))
    np.testing.assert_array_equal(idx, np.sort(ids[:12].ravel()))
    idx = paint.fill_connected(adj, labels, int(ids[12, 0]))
    np.testing.assert_array_equal(idx, np.sort(ids[12]))


def test_bad_arguments_raise_value_error(bone):
    _pts, _faces, adj = bone
    with pytest.raises(ValueError):
        paint.grow_region(adj, -1, n_neighbours=3)
    with pytest.raises(ValueError):
        paint.grow_region(adj, 0, n_neighbours=3, rings=2)
    with pytest.raises(ValueError):
        paint.grow_region(adj, 0)
    with pytest.raises(ValueError):
        paint.grow_region(adj, 0, radius=2.0)  # no points
    with pytest.raises(ValueError):
        paint.grow_region(adj, 0, n_neighbours=3, allowed_mask=np.ones(3, bool))
    with pytest.raises(ValueError):
        paint.grow_region(adj, 0, n_neighbours=-2)


def test_adjacency_equals_a_coo_build_from_the_edges(bone):
    import scipy.sparse as sp

    from atlasseg.core.graph import edges

    pts, faces, adj = bone
    e = edges(faces)
    w = np.maximum(np.linalg.norm(pts[e[:, 0]] - pts[e[:, 1]], axis=1), 1e-12)
    ref = sp.csr_matrix(
        (np.r_[w, w], (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
        shape=(len(pts), len(pts)),
    )
    ref.sort_indices()
    np.testing.assert_array_equal(adj.indptr, ref.indptr)
    np.testing.assert_array_equal(adj.indices, ref.indices)
    np.testing.assert_allclose(adj.data, ref.data, rtol=1e-12)
    ones = adjacency(faces, len(pts))
    assert (ones.data == 1).all() and ones.nnz == adj.nnz


def test_brush_is_round_and_does_not_wrap_round_a_rim():
    # a thin folded plate: two sheets 1 mm apart joined along x = 20 (a rim)
    a_pts, a_faces = grid(41, 21, 0.5, z=0.0)
    b_pts, b_faces = grid(41, 21, 0.5, z=1.0)
    pts = np.r_[a_pts, b_pts]
    faces = [a_faces, b_faces + len(a_pts)]
    ia = np.arange(len(a_pts)).reshape(41, 21)[-1]
    ib = ia + len(a_pts)
    faces.append(np.c_[ia[:-1], ia[1:], ib[1:]])
    faces.append(np.c_[ia[:-1], ib[1:], ib[:-1]])
    faces = np.concatenate(faces)
    adj = adjacency(faces, len(pts), pts)
    centre = int(np.argmin(np.linalg.norm(pts - [15, 5, 0], axis=1)))
    idx = paint.brush(pts, adj, centre, 4.0)
    assert np.all(pts[idx, 2] == 0.0)  # the far sheet is 1 mm away but 11 mm round the rim
    # round: every vertex of the sheet within the radius is in the dab
    d = np.linalg.norm(a_pts - pts[centre], axis=1)
    assert set(np.flatnonzero(d <= 4.0)) == set(idx.tolist())

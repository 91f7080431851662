"""A coarse copy of a surface by vertex clustering: the preview the GUI draws while a run goes on.

The vertices are binned into a regular grid of cubes; each occupied cube becomes one vertex (the
mean of its members) and each triangle whose corners fall in three different cubes is kept, its
orientation unchanged. The cube size is chosen from the surface area so that the copy has about
the number of triangles asked for. Pure numpy (foundation layer), so it runs on a worker thread
where VTK's decimation filters may not.

Shapes: points (n, 3) float64, faces (m, 3) int64.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: the cube size is corrected this many times at most to come near the asked-for triangle count
_TRIES = 3


@dataclass(frozen=True, eq=False)
class Clustering:
    """Which cube each vertex fell into, and the coarse triangles.

    Attributes
    ----------
    cluster : (n,) int64, the coarse vertex of each input vertex
    faces : (k, 3) int64, the coarse triangles (indices into the coarse vertices)
    source : (c,) int64, per coarse vertex the input vertex nearest to its cube's mean (copy
        per-vertex values such as colours from it: ``values[source]``)
    counts : (c,) int64, input vertices per coarse vertex
    """

    cluster: np.ndarray
    faces: np.ndarray
    source: np.ndarray
    counts: np.ndarray

    @property
    def n_points(self) -> int:
        return len(self.counts)

    def positions(self, points: np.ndarray) -> np.ndarray:
        """(c, 3) float64: the coarse vertices for ``points`` (n, 3), each its members' mean.

        The same clustering serves a moved copy of the surface (a registered atlas) as well.
        """
        pts = np.asarray(points, dtype=np.float64)
        out = np.empty((self.n_points, 3))
        for d in range(3):
            out[:, d] = np.bincount(self.cluster, weights=pts[:, d], minlength=self.n_points)
        return out / self.counts[:, None]


def _surface_area(points: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]
    return 0.5 * float(np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())


def _cluster_once(points: np.ndarray, faces: np.ndarray, size: float) -> Clustering:
    cells = np.floor((points - points.min(axis=0)) / size).astype(np.int64)
    span = cells.max(axis=0) + 1
    key = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
    _, cluster = np.unique(key, return_inverse=True)
    cluster = cluster.ravel().astype(np.int64)
    counts = np.bincount(cluster)
    c = len(counts)
    f = cluster[faces]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[keep]
    # one triangle per set of three coarse vertices (the first one met keeps its orientation)
    s = np.sort(f, axis=1)
    tri_key = (s[:, 0] * c + s[:, 1]) * c + s[:, 2] if c < 2_000_000 else None
    if tri_key is not None:
        _, first = np.unique(tri_key, return_index=True)
    else:  # too many coarse vertices for one int64 key: rows compared instead
        _, first = np.unique(s, axis=0, return_index=True)
    f = f[np.sort(first)]
    mean = np.empty((c, 3))
    for d in range(3):
        mean[:, d] = np.bincount(cluster, weights=points[:, d], minlength=c)
    mean /= counts[:, None]
    # the member nearest to the mean: sort by (cluster, distance), take each cluster's first
    d2 = ((points - mean[cluster]) ** 2).sum(axis=1)
    order = np.lexsort((d2, cluster))
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    return Clustering(cluster, f.astype(np.int64), order[starts].astype(np.int64), counts.astype(np.int64))


def cluster_vertices(points: np.ndarray, faces: np.ndarray, target_faces: int) -> Clustering:
    """A :class:`Clustering` of the surface with about ``target_faces`` triangles.

    Parameters
    ----------
    points : (n, 3) float
    faces : (m, 3) int
    target_faces : int
        Wanted coarse triangle count (kept within about a third of it; a surface with fewer
        triangles than this is still clustered, at the cube size that would give it).

    Returns
    -------
    Clustering
        ``positions(points)`` gives the coarse vertices, ``faces`` the coarse triangles.
    """
    pts = np.asarray(points, dtype=np.float64)
    tri = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(pts) == 0 or len(tri) == 0:
        raise ValueError("cannot cluster an empty surface")
    target = max(int(target_faces), 1)
    area = _surface_area(pts, tri)
    extent = float(np.ptp(pts, axis=0).max()) or 1.0
    # a clustered surface has about two triangles per occupied cube of side `size`
    size = float(np.sqrt(2.0 * area / target)) if area > 0 else extent / np.sqrt(target)
    best = last = _cluster_once(pts, tri, max(size, 1e-12 * extent))
    for _ in range(_TRIES - 1):
        ratio = len(last.faces) / target
        if 0.75 <= ratio <= 1.33 or len(last.faces) == 0:
            break
        size *= float(np.sqrt(ratio))  # the size the last try's count asks for
        last = _cluster_once(pts, tri, max(size, 1e-12 * extent))
        if abs(len(last.faces) - target) < abs(len(best.faces) - target):
            best = last
    return best

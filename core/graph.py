"""The vertex graph of a triangle mesh: adjacency, edge lengths, connected components."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from atlasseg.core.geometry import vertex_areas  # also re-exported: graph.vertex_areas is public


def unique_ints(values: np.ndarray) -> np.ndarray:
    """Sorted unique values of an integer array, by sort and neighbour comparison.

    ``np.unique`` on many distinct int64 values hashes them and was 100x slower than this
    (6.6 s against 0.04 s for 3.9M keys with numpy 2.4).
    """
    v = np.sort(np.asarray(values).ravel())
    if v.size == 0:
        return v
    keep = np.empty(v.size, dtype=bool)
    keep[0] = True
    np.not_equal(v[1:], v[:-1], out=keep[1:])
    return v[keep]


def edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges of a triangle mesh.

    Parameters
    ----------
    faces : (m, 3) int
        Triangles.

    Returns
    -------
    (e, 2) int64
        Each edge once, with ``edges[:, 0] < edges[:, 1]``.
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if faces.size == 0:  # e.g. the faces of a label that has none
        return np.zeros((0, 2), dtype=np.int64)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e.sort(axis=1)
    # unique rows through a single int64 key: faster than np.unique(axis=0)
    n = int(faces.max()) + 1
    key = unique_ints(e[:, 0] * n + e[:, 1])
    return np.stack([key // n, key % n], axis=1)


def adjacency(faces: np.ndarray, n_points: int, points: np.ndarray | None = None) -> sp.csr_matrix:
    """Symmetric vertex adjacency as CSR, with sorted indices.

    The directed edge keys ``i * n + j`` are sorted once (row-major CSR order) and
    deduplicated by a neighbour comparison, and the CSR arrays are built directly: several
    times faster than a COO build with ``np.unique`` on a 300k-vertex mesh (the editor's
    "open in <= 3 s").

    Parameters
    ----------
    faces : (m, 3) int
    n_points : int
    points : (n, 3) float, optional
        If given, the weights are Euclidean edge lengths (floored at 1e-12 so no edge
        vanishes); otherwise all ones.

    Returns
    -------
    (n, n) scipy.sparse.csr_matrix of float64
    """
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n = int(n_points)
    a, b, c = f[:, 0], f[:, 1], f[:, 2]
    key = unique_ints(np.concatenate([a * n + b, b * n + c, c * n + a, b * n + a, c * n + b, a * n + c]))
    rows, cols = np.divmod(key, n)
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=n), out=indptr[1:])
    if points is None:
        data = np.ones(key.size, dtype=np.float64)
    else:
        p = np.asarray(points, dtype=np.float64)
        d = p[rows] - p[cols]
        data = np.maximum(np.sqrt(np.einsum("ij,ij->i", d, d)), 1e-12)
    idx_dtype = np.int32 if n < 2**31 - 1 else np.int64
    return sp.csr_matrix((data, cols.astype(idx_dtype), indptr.astype(idx_dtype)), shape=(n, n))


def components(faces: np.ndarray, n_points: int) -> tuple[int, np.ndarray]:
    """Connected components of the vertex graph.

    Two edges per face connect its three corners, so the graph is built from those alone
    (a third of the full adjacency's work; components are numbered by their lowest vertex).

    Returns
    -------
    count : int
        Number of components (isolated vertices count as their own).
    comp : (n,) int32
        Component index per vertex.
    """
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n = int(n_points)
    rows = np.concatenate([f[:, 0], f[:, 1]])
    cols = np.concatenate([f[:, 1], f[:, 2]])
    graph = sp.coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n, n)).tocsr()
    count, comp = connected_components(graph, directed=False)
    return int(count), comp.astype(np.int32)


def component_sizes(faces: np.ndarray, n_points: int) -> np.ndarray:
    """(n,) int64 vertex count of the connected component each vertex is in."""
    _, comp = components(faces, n_points)
    return np.bincount(comp)[comp]


def label_areas(points: np.ndarray, faces: np.ndarray, labels: np.ndarray) -> dict[int, float]:
    """Surface area per label id (vertex-area weighted)."""
    va = vertex_areas(points, faces)
    ids = np.unique(labels)
    sums = np.bincount(np.searchsorted(ids, labels), weights=va, minlength=len(ids))
    return {int(i): float(s) for i, s in zip(ids, sums)}

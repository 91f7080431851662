"""What the matching uses: the vertices left after the specks, the paired points of one
matching direction, and the trimming of correspondences.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from atlasseg.core.geometry import smooth_normals, vertex_normals
from atlasseg.core.graph import component_sizes, components


def matching_vertices(points: np.ndarray, faces: np.ndarray | None, fraction: float) -> np.ndarray:
    """(n,) bool: the vertices used for matching, those of connected components with at
    least ``fraction`` of the ``n`` vertices (specks and loose fragments are left out).

    Without faces, or with ``fraction`` 0, every vertex is used. A mesh that falls apart
    into small pieces only (under half of its vertices would be kept) keeps all of them.

    Parameters
    ----------
    points : (n, 3) float
    faces : (m, 3) int or None
    fraction : float in [0, 0.5]
    """
    n = len(points)
    if faces is None or fraction <= 0 or not len(faces):
        return np.ones(n, dtype=bool)
    keep = component_sizes(faces, n) >= fraction * n
    return keep if keep.sum() >= 0.5 * n else np.ones(n, dtype=bool)


def matching_cloud(
    points: np.ndarray,
    faces: np.ndarray | None,
    normals: np.ndarray | None,
    speck_fraction: float,
    normal_passes: int,
):
    """One mesh as the matching sees it: its vertices without the specks, their normals
    and how many were kept.

    Parameters
    ----------
    points : (n, 3) float64
    faces : (m, 3) int64 or None
    normals : (n, 3) float or None
        Known unit vertex normals (else from the faces).
    speck_fraction : float
        Components under this fraction of the vertices are left out
        (:func:`atlasseg.core.registration.rigid.matching_vertices`).
    normal_passes : int
        One-ring smoothing passes over the vertex normals.

    Returns
    -------
    cloud : (k, 3) float64, contiguous
    normals : (k, 3) float64 or None (no faces: normals are estimated where needed)
    kept : int
        k, the number of vertices kept.
    """
    keep = matching_vertices(points, faces, float(speck_fraction))
    cloud = points if keep.all() else np.ascontiguousarray(points[keep])
    if faces is None:
        return cloud, None, int(keep.sum())
    n = vertex_normals(points, faces) if normals is None else normals
    n = smooth_normals(n, faces, int(normal_passes))
    return cloud, n[keep], int(keep.sum())


@dataclass
class Pairs:
    """One matching direction: paired points, distances (target units), the searched
    cloud's vertex spacing, and the vertex indices of both ends (for their normals)."""

    src: np.ndarray
    dst: np.ndarray
    d: np.ndarray
    gap: float
    i_src: np.ndarray
    i_dst: np.ndarray


def keep_batch(d: np.ndarray, fraction: float, cutoff: np.ndarray, max_distance: float | None) -> np.ndarray:
    """(K, n) bool: per row, the ``fraction`` closest distances that are within ``cutoff``
    (K,) and ``max_distance``."""
    n = d.shape[1]
    k = max(3, math.ceil(fraction * n))
    keep = d <= cutoff[:, None]
    if k < n:
        keep &= d <= np.partition(d, k - 1, axis=1)[:, k - 1 : k]
    if max_distance is not None:
        keep &= d <= float(max_distance)
    return keep


def largest_piece(points: np.ndarray, faces: np.ndarray | None, fraction: float):
    """The largest connected piece of a mesh as (points (k, 3), faces (f, 3)) when it holds
    under ``fraction`` of the ``n`` vertices (the rest: objects that are not the main one,
    such as a head holder or a table), else None (also without faces or with ``fraction`` 0).

    Parameters
    ----------
    points : (n, 3) float
    faces : (m, 3) int or None
    fraction : float in [0, 1]
    """
    if faces is None or fraction <= 0 or not len(faces):
        return None
    _, comp = components(faces, len(points))
    sizes = np.bincount(comp)
    big = int(np.argmax(sizes))
    if sizes[big] >= fraction * len(points) or sizes[big] < 4:
        return None
    keep = comp == big
    new = np.cumsum(keep) - 1
    return np.ascontiguousarray(points[keep]), new[faces[keep[faces].all(axis=1)]]

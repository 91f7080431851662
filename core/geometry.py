"""Geometry on vertex arrays shared by every algorithm: normals, edge lengths, robust cutoffs.

One home for each of these ideas (foundation layer: numpy only, no other atlasseg import
but errors). Shapes: points (n, 3) float64, faces (m, 3) int64.
"""

from __future__ import annotations

import numpy as np

from atlasseg.core.errors import AtlassegError

#: Scales a median absolute deviation to a standard deviation for normal data.
MAD_TO_SIGMA = 1.4826


def check_points(points, name: str = "points", *, error: type[Exception] = AtlassegError) -> np.ndarray:
    """``points`` as a finite (n, 3) float64 array, or ``error`` naming ``name``.

    Parameters
    ----------
    points : array-like (n, 3)
    name : str
        Used in the message ("atlas points must be ...").
    error : exception class raised on bad input (default AtlassegError)
    """
    try:
        pts = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise error(f"{name} are not numeric: {exc}") from None
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise error(f"{name} must be an (n, 3) array, got shape {pts.shape}")
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        raise error(f"{name}: {int((~finite).sum())} vertices have NaN or infinite coordinates "
                    f"(first at index {int(np.flatnonzero(~finite)[0])})")
    return pts


def face_normals(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m, 3) face normals scaled by twice the face area (not unit length)."""
    p = np.asarray(points, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    return np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])


def _accumulate(faces: np.ndarray, per_face: np.ndarray, n: int) -> np.ndarray:
    flat = faces.ravel()
    return np.stack(
        [np.bincount(flat, weights=np.repeat(per_face[:, a], 3), minlength=n) for a in range(3)],
        axis=1,
    )


def _unit(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    return np.divide(v, norm, out=np.zeros_like(v), where=norm > 0)


def vertex_normals(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n, 3) unit vertex normals: the area-weighted mean of the faces around each vertex.

    A vertex on no face gets (0, 0, 0).

    Parameters
    ----------
    points : (n, 3) float
    faces : (m, 3) int
    """
    f = np.asarray(faces, dtype=np.int64)
    return _unit(_accumulate(f, face_normals(points, f), len(points)))


def smooth_normals(normals: np.ndarray, faces: np.ndarray, passes: int) -> np.ndarray:
    """(n, 3) unit normals averaged ``passes`` times over the one-ring faces of each vertex."""
    f = np.asarray(faces, dtype=np.int64)
    out = np.asarray(normals, dtype=np.float64)
    for _ in range(int(passes)):
        out = _unit(_accumulate(f, out[f].sum(axis=1), len(out)))
    return out


def median_edge_length(points: np.ndarray, faces: np.ndarray, max_faces: int = 200_000) -> float:
    """Median length of one edge per face, on at most ``max_faces`` evenly strided faces."""
    f = np.asarray(faces, dtype=np.int64)
    if not len(f):
        return 0.0
    f = f[:: max(1, len(f) // max_faces)]
    p = np.asarray(points, dtype=np.float64)
    return float(np.median(np.linalg.norm(p[f[:, 0]] - p[f[:, 1]], axis=1)))


def robust_cutoff(values: np.ndarray, k: float) -> float:
    """``median + k * 1.4826 * MAD`` of ``values`` (k robust standard deviations); 0 if empty."""
    v = np.asarray(values, dtype=np.float64)
    if not v.size:
        return 0.0
    med = float(np.median(v))
    mad = float(np.median(np.abs(v - med)))
    return med + float(k) * MAD_TO_SIGMA * mad

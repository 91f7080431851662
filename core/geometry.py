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


def check_normals(normals, points: np.ndarray, name: str, per: str, *,
                  error: type[Exception] = AtlassegError) -> np.ndarray:
    """``normals`` as finite (n, 3) float64, one per row of ``points`` (n, 3), or ``error``
    ("<name> must be one (3,) vector per <per>")."""
    out = check_points(normals, name, error=error)
    if out.shape != np.shape(points):
        raise error(f"{name} must be one (3,) vector per {per}")
    return out


def face_normals(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m, 3) face normals scaled by twice the face area (not unit length).

    The cross product is written out per component into one output (twice as fast as
    ``np.cross`` on a 2M-vertex mesh, the same values)."""
    p = np.asarray(points, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    a = p[f[:, 0]]
    b = p[f[:, 1]]
    c = p[f[:, 2]]
    b -= a
    c -= a
    out = a  # reused: a is not needed any more
    for i, (j, k) in enumerate(((1, 2), (2, 0), (0, 1))):
        col = b[:, j] * c[:, k]
        col -= b[:, k] * c[:, j]
        out[:, i] = col
    return out


def corner_sum(faces: np.ndarray, per_face: np.ndarray, n: int) -> np.ndarray:
    """(n,) sum over each vertex's faces of ``per_face`` (m,): one bincount per corner."""
    w = np.ascontiguousarray(per_face, dtype=np.float64)
    total = np.bincount(faces[:, 0], weights=w, minlength=n)
    total += np.bincount(faces[:, 1], weights=w, minlength=n)
    total += np.bincount(faces[:, 2], weights=w, minlength=n)
    return total


def _accumulate(faces: np.ndarray, per_face: np.ndarray, n: int) -> np.ndarray:
    """(n, 3) sum over each vertex's faces of the (m, 3) ``per_face`` vectors."""
    out = np.empty((n, 3))
    for a in range(3):
        out[:, a] = corner_sum(faces, per_face[:, a], n)
    return out


def _unit(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    return np.divide(v, norm, out=np.zeros_like(v), where=norm > 0)


def vertex_normals(points: np.ndarray, faces: np.ndarray, face_normals_: np.ndarray | None = None
                   ) -> np.ndarray:
    """(n, 3) unit vertex normals: the area-weighted mean of the faces around each vertex.

    A vertex on no face gets (0, 0, 0).

    Parameters
    ----------
    points : (n, 3) float
    faces : (m, 3) int
    face_normals_ : (m, 3) float, optional
        :func:`face_normals` of this mesh, if already computed.
    """
    f = np.asarray(faces, dtype=np.int64)
    fn = face_normals(points, f) if face_normals_ is None else face_normals_
    return _unit(_accumulate(f, fn, len(points)))


def smooth_normals(normals: np.ndarray, faces: np.ndarray, passes: int) -> np.ndarray:
    """(n, 3) unit normals averaged ``passes`` times over the one-ring faces of each vertex."""
    f = np.asarray(faces, dtype=np.int64)
    out = np.asarray(normals, dtype=np.float64)
    for _ in range(int(passes)):
        per_face = out[f[:, 0]]  # three (m, 3) gathers: no (m, 3, 3) temporary
        per_face += out[f[:, 1]]
        per_face += out[f[:, 2]]
        out = _unit(_accumulate(f, per_face, len(out)))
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

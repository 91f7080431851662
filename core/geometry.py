"""Geometry on vertex arrays shared by every algorithm: normals, edge lengths, robust cutoffs.

One home for each of these ideas (foundation layer: numpy, and scipy.sparse for the
face-vertex incidence; no other atlasseg import but errors). Shapes: points (n, 3)
float64, faces (m, 3) int64.
"""

from __future__ import annotations

from dataclasses import dataclass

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
        raise error(
            f"{name}: {int((~finite).sum())} vertices have NaN or infinite coordinates "
            f"(first at index {int(np.flatnonzero(~finite)[0])})"
        )
    return pts


def check_normals(
    normals, points: np.ndarray, name: str, per: str, *, error: type[Exception] = AtlassegError
) -> np.ndarray:
    """``normals`` as finite (n, 3) float64, one per row of ``points`` (n, 3), or ``error``
    ("<name> must be one (3,) vector per <per>")."""
    out = check_points(normals, name, error=error)
    if out.shape != np.shape(points):
        raise error(f"{name} must be one (3,) vector per {per}")
    return out


def check_faces(
    faces,
    n_points: int,
    name: str = "faces",
    *,
    allow_empty: bool = True,
    error: type[Exception] = AtlassegError,
) -> np.ndarray:
    """``faces`` as an (m, 3) int64 array of indices into ``n_points`` vertices, or ``error``.

    The one face check of every algorithm (rigid, elastic, transfer). An empty array, or one
    of shape (0,), gives an empty (0, 3) array unless ``allow_empty`` is False.

    Parameters
    ----------
    faces : array-like (m, 3) of integers
    n_points : int
        Number of vertices the indices refer to.
    name : str
        Used in the message ("patient faces must be ...").
    error : exception class raised on bad input (default AtlassegError)
    """
    try:
        f = np.asarray(faces)
    except (TypeError, ValueError) as exc:
        raise error(f"{name} are not integer indices: {exc}") from None
    if f.size == 0:
        if not allow_empty:
            raise error(f"{name}: the mesh has no faces")
        return np.empty((0, 3), dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise error(f"{name} must be an (m, 3) array, got shape {f.shape}")
    if not (
        np.issubdtype(f.dtype, np.integer)
        or (np.issubdtype(f.dtype, np.floating) and np.isfinite(f).all() and np.array_equal(f, np.round(f)))
    ):
        raise error(f"{name} are not integer indices (dtype {f.dtype})")
    f = f.astype(np.int64, copy=False)
    lo, hi = int(f.min()), int(f.max())
    if lo < 0 or hi >= n_points:
        raise error(f"{name} index vertices outside 0..{n_points - 1} (found {lo if lo < 0 else hi})")
    return f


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


def incidence(faces: np.ndarray, n: int):
    """(m, n) sparse face-vertex incidence (CSR, ones): row ``i`` has a 1 at each corner of
    face ``i``. ``M @ x`` gathers per face the sum of its corners' values, ``M.T @ y``
    scatters per-face values onto their corners (a single pass in C; on a 650k-vertex
    mesh 3-5x faster than per-corner gathers and bincounts)."""
    import scipy.sparse as sp

    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    itype = np.int32 if max(int(n), f.size) < 2**31 - 1 else np.int64
    return sp.csr_matrix(
        (np.ones(f.size), f.ravel().astype(itype), np.arange(0, f.size + 1, 3, dtype=itype)),
        shape=(len(f), int(n)),
    )


def corner_sum(faces: np.ndarray, per_face: np.ndarray, n: int, inc=None) -> np.ndarray:
    """(n,) or (n, c): the sum over each vertex's faces of ``per_face`` (m,) or (m, c)
    (``inc``: this mesh's :func:`incidence`, if already built)."""
    inc = incidence(faces, n) if inc is None else inc
    return np.asarray(inc.T @ np.asarray(per_face, dtype=np.float64))


def _unit(v: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    return np.divide(v, norm, out=np.zeros_like(v), where=norm > 0)


def vertex_normals(
    points: np.ndarray, faces: np.ndarray, face_normals_: np.ndarray | None = None, inc=None
) -> np.ndarray:
    """(n, 3) unit vertex normals: the area-weighted mean of the faces around each vertex.

    A vertex on no face gets (0, 0, 0).

    Parameters
    ----------
    points : (n, 3) float
    faces : (m, 3) int
    face_normals_ : (m, 3) float, optional
        :func:`face_normals` of this mesh, if already computed.
    inc : this mesh's :func:`incidence`, optional
    """
    f = np.asarray(faces, dtype=np.int64)
    fn = face_normals(points, f) if face_normals_ is None else face_normals_
    return _unit(corner_sum(f, fn, len(points), inc))


def smooth_normals(normals: np.ndarray, faces: np.ndarray, passes: int) -> np.ndarray:
    """(n, 3) unit normals averaged ``passes`` times over the one-ring faces of each vertex."""
    out = np.asarray(normals, dtype=np.float64)
    if int(passes) <= 0:
        return out
    inc = incidence(faces, len(out))
    for _ in range(int(passes)):
        out = _unit(inc.T @ (inc @ out))  # corners -> faces -> corners
    return out


def surface_tree(points: np.ndarray):
    """A ``scipy.spatial.cKDTree`` over a mesh's vertices for near-surface nearest-neighbour
    queries: sliding-midpoint splits without node compaction build 2-3x faster than the
    defaults (650k vertices: 0.20 -> 0.09 s) and answer such queries as fast or faster
    (measured on the mouse CT surfaces). A tree queried by far more points than it holds
    (a label vote over every patient vertex) is better built with the defaults."""
    from scipy.spatial import cKDTree

    return cKDTree(points, balanced_tree=False, compact_nodes=False)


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


def vertex_areas(
    points: np.ndarray, faces: np.ndarray, face_normals_: np.ndarray | None = None, inc=None
) -> np.ndarray:
    """(n,) float64 one third of the area of the faces around each vertex
    (``face_normals_`` (m, 3): the mesh's :func:`face_normals`, ``inc`` its
    :func:`incidence`, if already computed)."""
    f = np.asarray(faces, dtype=np.int64)
    fn = face_normals(points, f) if face_normals_ is None else face_normals_
    a = np.sqrt(np.einsum("ij,ij->i", fn, fn)) / 6.0  # a third of each face's area
    return corner_sum(f, a, len(points), inc)


def signed_volume(
    points: np.ndarray,
    faces: np.ndarray,
    chunk: int = 500_000,
    face_normals_: np.ndarray | None = None,
) -> float:
    """Six times the signed volume of the mesh, ``sum (p0 - m) . ((p1 - m) x (p2 - m))``
    over the faces (``m`` the mean first corner; positive for outward-facing triangles).

    The triple products are written out per axis, ``chunk`` faces at a time: ~3x faster
    than ``np.cross`` on a 2M-vertex mesh and without its (m, 3) temporaries. With the
    mesh's :func:`~atlasseg.core.geometry.face_normals` given, the same sum is
    ``sum (p0 - m) . n`` (``(p1 - p0) x (p2 - p0)`` differs from the product above by
    terms orthogonal to ``p0 - m``).
    """
    pts = np.asarray(points, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if not len(f):
        return 0.0
    m = pts[f[:, 0]].mean(axis=0)
    total = 0.0
    for start in range(0, len(f), chunk):
        a = pts[f[start : start + chunk, 0]] - m
        if face_normals_ is not None:
            total += float(np.einsum("ij,ij->", a, face_normals_[start : start + chunk]))
            continue
        b, c = (pts[f[start : start + chunk, j]] - m for j in (1, 2))
        total += float(
            np.sum(
                a[:, 0] * (b[:, 1] * c[:, 2] - b[:, 2] * c[:, 1])
                + a[:, 1] * (b[:, 2] * c[:, 0] - b[:, 0] * c[:, 2])
                + a[:, 2] * (b[:, 0] * c[:, 1] - b[:, 1] * c[:, 0])
            )
        )
    return total


def outward_oriented(
    points: np.ndarray,
    faces: np.ndarray,
    face_normals_: np.ndarray | None = None,
    normals: np.ndarray | None = None,
    tol: float = 0.005,
) -> bool:
    """Whether every triangle faces outward: at most a share ``tol`` of the triangles face
    against the vertex normals at their corners (as one wound the other way from its
    neighbours does), and the signed volume (:func:`signed_volume`) is positive. Then no
    back face is in view from outside a closed surface, and none needs drawing.

    Parameters
    ----------
    points : (n, 3) float
    faces : (m, 3) int
    face_normals_ : (m, 3) the mesh's :func:`face_normals`, if already computed
    normals : (n, 3) its :func:`vertex_normals`, if already computed
    tol : the share of triangles allowed to disagree (knife-edge creases)
    """
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if not len(f):
        return False
    fn = face_normals(points, f) if face_normals_ is None else face_normals_
    vn = vertex_normals(points, f, fn) if normals is None else normals
    against = np.einsum("ij,ij->i", fn, vn[f[:, 0]] + vn[f[:, 1]] + vn[f[:, 2]]) < 0.0
    return bool(np.count_nonzero(against) <= tol * len(f)) and signed_volume(points, f, face_normals_=fn) > 0.0


@dataclass(frozen=True, eq=False)
class SurfaceGeometry:
    """A surface's per-vertex geometry, computed once from its face normals and shared by
    the stages that need it: unit vertex normals ``normals`` (n, 3), vertex areas ``areas``
    (n,) and six times the signed volume ``volume``."""

    normals: np.ndarray
    areas: np.ndarray
    volume: float

    @classmethod
    def of(cls, points: np.ndarray, faces: np.ndarray) -> SurfaceGeometry:
        fn = face_normals(points, faces)
        inc = incidence(faces, len(points))
        return cls(
            vertex_normals(points, faces, fn, inc),
            vertex_areas(points, faces, fn, inc),
            signed_volume(points, faces, face_normals_=fn),
        )

    def check(self, n: int) -> SurfaceGeometry:
        """Itself if it describes ``n`` vertices, else an AtlassegError."""
        if self.normals.shape != (n, 3) or self.areas.shape != (n,):
            raise AtlassegError(f"the given surface geometry is for {len(self.normals)} vertices, the mesh has {n}")
        return self

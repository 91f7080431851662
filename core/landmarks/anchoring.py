"""Landmarks anchored to a surface: the triangle and barycentric weights of each one.

:func:`attach_landmarks` anchors each atlas landmark to the atlas surface: the triangle of
its closest surface point and that point's barycentric coordinates. The distance to the
surface is kept; beyond ``warn_spacings`` median edge lengths a warning is given, beyond
``max_spacings`` it is a :class:`~atlasseg.core.io.markups.LandmarkError` (the landmark is
not on this surface at all: wrong file or wrong frame). The anchors
(:class:`SurfaceAnchors`) give the landmarks' positions and normals on any mesh with the
same faces, such as the warped atlas.

With the atlas's labels, each landmark also gets its *anchoring bones*: the labels of the
atlas vertices within ``BONE_SPACINGS`` median edge lengths of its anchor point (and of its
anchor triangle's corners). A landmark whose anchoring bone is absent on a patient is not
placed there (:meth:`atlasseg.core.landmarks.transfer.LandmarkTransfer.without_bones`).
Only ``defined`` landmarks are anchored (a ``missing`` one has no position to anchor).

Shapes: points (n, 3) float64, faces (m, 3) int64.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from atlasseg.core.geometry import check_points, median_edge_length, vertex_normals
from atlasseg.core.io.markups import LandmarkError, LandmarkSet

#: Attachment distance (in median edge lengths of the atlas) that gives a warning.
WARN_SPACINGS = 3.0
#: Attachment distance (in median edge lengths) that is an error: not on this surface.
MAX_SPACINGS = 25.0
#: Radius (in median edge lengths of the atlas) around an anchor whose labels are its bones.
BONE_SPACINGS = 2.0


def closest_on_surface(
    points: np.ndarray, faces: np.ndarray, queries: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest surface point of each query (exact, VTK's static cell locator).

    Parameters
    ----------
    points : (n, 3) float
    faces : (m, 3) int
    queries : (k, 3) float

    Returns
    -------
    triangle : (k,) int64 index into ``faces``
    closest : (k, 3) float64
    distance : (k,) float64
    """
    from vtkmodules.vtkCommonCore import reference
    from vtkmodules.vtkCommonDataModel import vtkGenericCell, vtkStaticCellLocator

    from atlasseg.core.polydata import triangles_polydata
    from atlasseg.core.threads import vtk_smp

    pts = np.ascontiguousarray(points, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    q = np.asarray(queries, dtype=np.float64).reshape(-1, 3)
    if not len(f):
        raise LandmarkError("the surface has no triangles to attach landmarks to")
    poly = triangles_polydata(pts, f)
    vtk_smp()
    loc = vtkStaticCellLocator()
    loc.SetDataSet(poly)
    # a few queries: coarser buckets build faster (650k vertices, 2 threads: 0.25 -> 0.17 s)
    loc.SetNumberOfCellsPerNode(100)
    loc.BuildLocator()
    tri = np.empty(len(q), dtype=np.int64)
    closest = np.empty((len(q), 3))
    dist = np.empty(len(q))
    cell = vtkGenericCell()
    cid, sub, d2 = reference(0), reference(0), reference(0.0)
    out = [0.0, 0.0, 0.0]
    for i, x in enumerate(q):
        # the stubs type VTK's by-reference outputs as plain int/float, not vtk reference
        loc.FindClosestPoint(x.tolist(), out, cell, cid, sub, d2)  # type: ignore[call-overload]
        tri[i] = int(cid)
        closest[i] = out
        dist[i] = np.sqrt(float(d2))  # type: ignore[arg-type]  # reference has __float__; its stub omits it
    return tri, closest, dist


def barycentric(points: np.ndarray, faces: np.ndarray, triangle: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(k, 3) barycentric coordinates of points ``x`` (k, 3) in triangles ``faces[triangle]``.

    The points are projected onto each triangle's plane; coordinates are clipped to the
    triangle and renormalised (a closest point is on the triangle up to rounding).
    """
    f = np.asarray(faces, dtype=np.int64)[triangle]
    a, b, c = points[f[:, 0]], points[f[:, 1]], points[f[:, 2]]
    v0, v1, v2 = b - a, c - a, x - a
    d00 = (v0 * v0).sum(1)
    d01 = (v0 * v1).sum(1)
    d11 = (v1 * v1).sum(1)
    d20 = (v2 * v0).sum(1)
    d21 = (v2 * v1).sum(1)
    den = d00 * d11 - d01 * d01
    safe = np.where(np.abs(den) > 0, den, 1.0)
    v = np.where(np.abs(den) > 0, (d11 * d20 - d01 * d21) / safe, 1 / 3)
    w = np.where(np.abs(den) > 0, (d00 * d21 - d01 * d20) / safe, 1 / 3)
    bary = np.clip(np.stack([1.0 - v - w, v, w], axis=1), 0.0, None)
    return bary / bary.sum(axis=1, keepdims=True)


@dataclass(frozen=True, eq=False)
class SurfaceAnchors:
    """Landmarks anchored to a triangle mesh.

    Attributes
    ----------
    landmarks : LandmarkSet
        The original landmarks (names, ids, coordinate system, positions).
    triangle : (k,) int64
        Index of the triangle of each landmark's closest surface point.
    bary : (k, 3) float64
        Barycentric coordinates of that point in its triangle (rows sum to 1).
    distance : (k,) float64
        Distance from each landmark to the surface (mesh units).
    spacing : float
        Median edge length of the surface.
    warnings : tuple of str
    bones : tuple of k tuples of int
        The anchoring bones (label ids) of each landmark; empty without the atlas's labels.
    """

    landmarks: LandmarkSet
    triangle: np.ndarray
    bary: np.ndarray
    distance: np.ndarray
    spacing: float
    warnings: tuple[str, ...] = ()
    bones: tuple[tuple[int, ...], ...] = ()

    def __len__(self) -> int:
        return len(self.triangle)

    def positions(self, points: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """(k, 3) anchor positions on a mesh with the same faces and moved ``points``."""
        f = np.asarray(faces, dtype=np.int64)[self.triangle]
        p = np.asarray(points, dtype=np.float64)
        return np.einsum("kj,kjd->kd", self.bary, p[f])

    def normals(self, points: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """(k, 3) unit surface normals at the anchors on a mesh with the same faces and moved
        ``points``: the vertex normals of each anchor triangle, barycentrically interpolated."""
        f = np.asarray(faces, dtype=np.int64)
        n = np.einsum("kj,kjd->kd", self.bary, vertex_normals(points, f)[f[self.triangle]])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    def to_dict(self) -> dict:
        return {
            "landmarks": len(self),
            "spacing": float(self.spacing),
            "max_attach_distance": float(self.distance.max()) if len(self) else 0.0,
            "warnings": list(self.warnings),
        }


def anchoring_bones(
    points: np.ndarray,
    faces: np.ndarray,
    labels: np.ndarray,
    triangle: np.ndarray,
    anchor: np.ndarray,
    radius: float,
) -> tuple[tuple[int, ...], ...]:
    """The labels (> 0) of the vertices within ``radius`` of each ``anchor`` (k, 3) and of
    the corners of its ``triangle`` (k,): one sorted tuple of label ids per anchor.

    Parameters
    ----------
    points : (n, 3) float, faces : (m, 3) int, labels : (n,) int
    """
    lab = np.asarray(labels)
    corners = np.asarray(faces, dtype=np.int64)[triangle]
    near = cKDTree(points).query_ball_point(anchor, r=radius)
    out = []
    for i, idx in enumerate(near):
        ids = np.unique(lab[np.concatenate([np.asarray(idx, dtype=np.int64), corners[i]])])
        out.append(tuple(int(v) for v in ids if v > 0))
    return tuple(out)


def attach_landmarks(
    points: np.ndarray,
    faces: np.ndarray,
    landmarks: LandmarkSet,
    *,
    warn_spacings: float = WARN_SPACINGS,
    max_spacings: float = MAX_SPACINGS,
    name: str = "atlas",
    labels: np.ndarray | None = None,
) -> SurfaceAnchors:
    """Anchor ``landmarks`` to the surface (``points`` (n, 3), ``faces`` (m, 3)).

    ``labels`` (n,) int, keyword-only: the surface's labels, for each landmark's anchoring
    bones (:func:`anchoring_bones` within ``BONE_SPACINGS`` edge lengths). Landmarks that
    are not ``defined`` are left out, with a warning.

    Raises
    ------
    LandmarkError
        No landmarks, or a landmark more than ``max_spacings`` edge lengths from the surface.
    """
    pts = check_points(points, f"{name} points", error=LandmarkError)
    if labels is not None and np.shape(labels) != (len(pts),):
        raise LandmarkError(f"{name}: {np.size(labels)} labels for {len(pts)} points")
    notes = []
    if len(landmarks) and not landmarks.defined.all():
        skipped = [lab for lab, ok in zip(landmarks.labels, landmarks.defined) if not ok]
        notes.append(
            f"{len(skipped)} landmark(s) of the {name} are not defined and are left out: "
            + ", ".join(repr(lab) for lab in skipped[:5])
        )
        landmarks = landmarks.only_defined()
    if len(landmarks) == 0:
        raise LandmarkError(f"no landmarks to attach to the {name}")
    spacing = median_edge_length(pts, faces) or 1.0
    tri, closest, dist = closest_on_surface(pts, faces, landmarks.points)
    far = np.flatnonzero(dist > max_spacings * spacing)
    if len(far):
        i = int(far[np.argmax(dist[far])])
        raise LandmarkError(
            f"landmark {landmarks.labels[i]!r} is {dist[i]:.4g} from the {name} surface "
            f"({dist[i] / spacing:.0f} vertex spacings): not a landmark of this mesh (wrong file or "
            f"coordinate system?)"
        )
    warn = np.flatnonzero(dist > warn_spacings * spacing)
    if len(warn):
        names = ", ".join(f"{landmarks.labels[i]!r} ({dist[i]:.3g})" for i in warn[:5])
        notes.append(
            f"{len(warn)} landmark(s) more than {warn_spacings:g} vertex spacings from the {name} surface: {names}"
        )
    bary = barycentric(pts, faces, tri, closest)
    bones = () if labels is None else anchoring_bones(pts, faces, labels, tri, closest, BONE_SPACINGS * spacing)
    return SurfaceAnchors(landmarks, tri, bary, dist, float(spacing), tuple(notes), bones)


def atlas_anchors(atlas, atlas_path=None, landmarks_path=None, *, name: str | None = None) -> SurfaceAnchors | None:
    """The landmarks of an atlas, anchored to it: ``landmarks_path`` if given, else the
    ``<atlas stem>.mrk.json`` beside ``atlas_path`` if there is one, else None.

    Parameters
    ----------
    atlas : LabelledMesh
    atlas_path, landmarks_path : path-like or None
    """
    from atlasseg.core.io.markups import landmark_sidecar, read_landmarks

    path = landmarks_path
    if path is None and atlas_path is not None:
        path = landmark_sidecar(atlas_path)
    if path is None:
        return None
    return attach_landmarks(
        atlas.points,
        atlas.faces,
        read_landmarks(path),
        name=name or (f"atlas {atlas_path}" if atlas_path else "atlas"),
        labels=atlas.labels if atlas.has_labels else None,
    )

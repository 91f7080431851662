"""Landmarks on surfaces: attach to the atlas, carry through the warp, evaluate.

* :func:`attach_landmarks` anchors each atlas landmark to the atlas surface: the triangle of
  its closest surface point and that point's barycentric coordinates. The distance to the
  surface is kept; beyond ``warn_spacings`` median edge lengths a warning is given, beyond
  ``max_spacings`` it is a :class:`~atlasseg.core.io.markups.LandmarkError` (the landmark is
  not on this surface at all: wrong file or wrong frame).
* :func:`transfer_landmarks` moves the anchors with the warped atlas vertices (the same
  triangle and the same barycentric weights, so the rigid + elastic warp carries them
  exactly as it carries the surface), refines each one locally
  (:func:`refine_landmarks`), then puts it onto the patient surface by closest point.
* :func:`refine_landmarks` is the landmark-aware last step. The global warp is smooth, so
  it leaves each landmark slid a little along the surface (the warped atlas lies on the
  patient, the error is tangential). Per landmark, the warped atlas patch around it (radius
  ``radius`` x the RMS radius of the warped atlas, at least ``min_radius_edges`` atlas edge
  lengths, the side facing as the landmark's normal) is fitted to the patient by a robust
  symmetric ICP: point-to-plane residuals atlas patch -> patient and patient patch -> atlas
  patch (Huber, one patient edge), a rigid motion about the landmark. The landmark moves by
  that motion's translation: the local shape (ridges, bumps, corners) slides it to where the
  patient has the same shape. A landmark keeps its unrefined position when the fit does not
  hold: too small a share of the patch with a counterpart (the region is missing on the
  patient), or a shift beyond ``max_shift`` patch radii. (Mouse micro-CT, A_J onto 4
  strains: 0.301 -> 0.25 mm; see ``benchmarks/bench_landmarks.py``.)
* :func:`evaluate_landmarks` compares predicted with true landmarks: mean, median, 90th
  percentile and max error, per-landmark rows; matched by label, or by order when the
  files have no usable labels.

Shapes: points (n, 3) float64, faces (m, 3) int64.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from atlasseg.core.fields import check_ranges, param_field
from atlasseg.core.geometry import (
    check_normals,
    check_points,
    median_edge_length,
    surface_tree,
    vertex_normals,
)
from atlasseg.core.io.markups import LandmarkError, LandmarkSet

#: Attachment distance (in median edge lengths of the atlas) that gives a warning.
WARN_SPACINGS = 3.0
#: Attachment distance (in median edge lengths) that is an error: not on this surface.
MAX_SPACINGS = 25.0


def closest_on_surface(points: np.ndarray, faces: np.ndarray, queries: np.ndarray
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
        loc.FindClosestPoint(x.tolist(), out, cell, cid, sub, d2)
        tri[i] = int(cid)
        closest[i] = out
        dist[i] = np.sqrt(float(d2))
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
    """

    landmarks: LandmarkSet
    triangle: np.ndarray
    bary: np.ndarray
    distance: np.ndarray
    spacing: float
    warnings: tuple[str, ...] = ()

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
        return {"landmarks": len(self), "spacing": float(self.spacing),
                "max_attach_distance": float(self.distance.max()) if len(self) else 0.0,
                "warnings": list(self.warnings)}


def attach_landmarks(points: np.ndarray, faces: np.ndarray, landmarks: LandmarkSet, *,
                     warn_spacings: float = WARN_SPACINGS, max_spacings: float = MAX_SPACINGS,
                     name: str = "atlas") -> SurfaceAnchors:
    """Anchor ``landmarks`` to the surface (``points`` (n, 3), ``faces`` (m, 3)).

    Raises
    ------
    LandmarkError
        No landmarks, or a landmark more than ``max_spacings`` edge lengths from the surface.
    """
    pts = check_points(points, f"{name} points", error=LandmarkError)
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
            f"coordinate system?)")
    notes = []
    warn = np.flatnonzero(dist > warn_spacings * spacing)
    if len(warn):
        names = ", ".join(f"{landmarks.labels[i]!r} ({dist[i]:.3g})" for i in warn[:5])
        notes.append(f"{len(warn)} landmark(s) more than {warn_spacings:g} vertex spacings from the {name} "
                     f"surface: {names}")
    bary = barycentric(pts, faces, tri, closest)
    return SurfaceAnchors(landmarks, tri, bary, dist, float(spacing), tuple(notes))


# ---------------------------------------------------------------------------------------
# local refinement
# ---------------------------------------------------------------------------------------
#: (low, high, integer) of each numeric field of LandmarkRefineParams
_REFINE_RANGES = {"radius": (1e-4, 1.0, False), "min_radius_edges": (0.0, 1000.0, False),
                  "iterations": (1, 100, True), "symmetric": (0.0, 100.0, False),
                  "point_weight": (0.0, 100.0, False), "huber": (1e-3, 1e3, False),
                  "min_normal_dot": (-1.0, 1.0, False), "max_patch_points": (10, 100_000, True),
                  "min_overlap": (0.0, 1.0, False), "max_shift": (0.0, 10.0, False)}


@dataclass(frozen=True)
class LandmarkRefineParams:
    """Options of the local landmark refinement (:func:`refine_landmarks`).

    Sizes are relative to the meshes (the RMS radius of the warped atlas, the patient's
    median edge length), so the defaults hold at any scale and tessellation.
    Bad values raise :class:`~atlasseg.core.errors.ConfigError` naming the key.
    """

    enabled: bool = param_field(True, "refine each transferred landmark by a local fit of the warped "
                                "atlas patch around it to the patient")
    radius: float = param_field(0.15, "patch radius around each landmark", "RMS radius of the atlas")
    min_radius_edges: float = param_field(5.0, "the patch radius is at least this many atlas edge lengths "
                                          "(enough vertices to carry a shape on a coarse atlas)", "edges")
    iterations: int = param_field(10, "ICP iterations of each local fit")
    symmetric: float = param_field(1.0, "weight of the patient -> atlas residuals beside the atlas -> "
                                   "patient ones (0 = one-sided)")
    point_weight: float = param_field(0.0, "weight of a point-to-point term (closest vertex) beside "
                                      "point-to-plane; it holds a patch in place, against the slide "
                                      "the fit is there to find")
    huber: float = param_field(1.0, "Huber threshold of the residuals", "patient edge lengths")
    min_normal_dot: float = param_field(0.3, "a pair counts only if its normals agree at least this much",
                                        "cosine")
    max_patch_points: int = param_field(400, "patch points per landmark and side at most (evenly "
                                        "subsampled)", "points")
    min_overlap: float = param_field(0.5, "keep the unrefined position when a smaller share of the patch "
                                     "has a counterpart on the patient (region missing)", "fraction")
    max_shift: float = param_field(1.5, "keep the unrefined position when the fit moves the landmark "
                                   "farther than this", "patch radii")

    def __post_init__(self) -> None:
        from atlasseg.core.errors import ConfigError

        if not isinstance(self.enabled, bool):
            raise ConfigError(f"landmark refine enabled must be true or false, got {self.enabled!r}")
        check_ranges(self, "landmark refine ", _REFINE_RANGES)


#: No refinement (``transfer_landmarks(..., refine=NO_REFINE)``).
NO_REFINE = LandmarkRefineParams(enabled=False)


@dataclass(frozen=True, eq=False)
class LandmarkRefinement:
    """Result of :func:`refine_landmarks`.

    Attributes
    ----------
    positions : (k, 3) float64
        Refined positions (the input where ``refined`` is False).
    shift : (k,) float64
        Distance each landmark moved (0 where not refined).
    refined : (k,) bool
        Whether the local fit held (enough overlap, shift within bounds).
    overlap : (k,) float64
        Share of the atlas patch with a counterpart on the patient after the fit.
    radius : float
        The patch radius used (mesh units).
    """

    positions: np.ndarray
    shift: np.ndarray
    refined: np.ndarray
    overlap: np.ndarray
    radius: float

    def to_dict(self) -> dict:
        k = len(self.shift)
        return {"applied": True, "refined": int(self.refined.sum()), "of": k, "radius": float(self.radius),
                "mean_shift": float(self.shift.mean()) if k else 0.0,
                "max_shift": float(self.shift.max()) if k else 0.0}


def _group_sum(values: np.ndarray, owner: np.ndarray, k: int) -> np.ndarray:
    """Sum of the rows of ``values`` (m, ...) per group ``owner`` (m,) in [0, k)."""
    import scipy.sparse as sp

    m = len(owner)
    g = sp.csr_matrix((np.ones(m), (owner, np.arange(m))), shape=(k, m))
    return np.asarray(g @ values.reshape(m, -1)).reshape((k,) + values.shape[1:])


def _ball(tree: cKDTree, centers: np.ndarray, r: float, normals: np.ndarray, facing: np.ndarray,
          cap: int) -> tuple[np.ndarray, np.ndarray]:
    """(owner, index) of the tree points within ``r`` of each centre whose normal faces as
    ``facing`` (k, 3), at most ``cap`` per centre (evenly strided, deterministic)."""
    owners, idxs = [], []
    for i, lst in enumerate(tree.query_ball_point(centers, r)):
        idx = np.sort(np.asarray(lst, dtype=np.int64))
        idx = idx[normals[idx] @ facing[i] > 0.0]
        if len(idx) > cap:
            idx = idx[np.linspace(0, len(idx) - 1, cap).round().astype(np.int64)]
        owners.append(np.full(len(idx), i, dtype=np.int64))
        idxs.append(idx)
    return np.concatenate(owners), np.concatenate(idxs)


def _skew(x: np.ndarray) -> np.ndarray:
    """(m, 3, 3) cross-product matrices: ``_skew(x) @ v == cross(x, v)``."""
    s = np.zeros((len(x), 3, 3))
    s[:, 0, 1], s[:, 0, 2], s[:, 1, 2] = -x[:, 2], x[:, 1], -x[:, 0]
    s[:, 1, 0], s[:, 2, 0], s[:, 2, 1] = x[:, 2], -x[:, 1], x[:, 0]
    return s


def _rotations(omega: np.ndarray) -> np.ndarray:
    """(k, 3, 3) rotation matrices of the rotation vectors ``omega`` (k, 3) (Rodrigues)."""
    th = np.linalg.norm(omega, axis=1)
    K = _skew(omega / np.maximum(th, 1e-300)[:, None])
    return np.eye(3) + np.sin(th)[:, None, None] * K + (1.0 - np.cos(th))[:, None, None] * (K @ K)


def _solve(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    """(k, 6) solutions of the (k, 6, 6) symmetric systems ``H x = g``: least squares (no step
    along an unconstrained direction); a system with non-finite entries gets no step."""
    ok = np.isfinite(H).all(axis=(1, 2)) & np.isfinite(g).all(axis=1)
    x = np.zeros(g.shape)
    if ok.any():
        x[ok] = np.einsum("kij,kj->ki", np.linalg.pinv(H[ok], rcond=1e-12, hermitian=True), g[ok])
    return x


def _huber(res: np.ndarray, s: float) -> np.ndarray:
    a = np.abs(res)
    return np.where(a <= s, 1.0, s / np.maximum(a, 1e-300))


def refine_landmarks(positions: np.ndarray, warped_atlas_points: np.ndarray, atlas_faces: np.ndarray,
                     patient_points: np.ndarray, patient_faces: np.ndarray,
                     params: LandmarkRefineParams = LandmarkRefineParams(), *,
                     normals: np.ndarray | None = None,
                     patient_normals: np.ndarray | None = None,
                     patient_tree=None) -> LandmarkRefinement:
    """Refine landmarks on the warped atlas by a local fit of the atlas around each one.

    See the module docstring. Per landmark ``L``, the warped atlas vertices within
    ``r = max(params.radius * RMS radius, params.min_radius_edges * atlas edge)`` whose
    normals face as the landmark's (the near side of a thin bone) are Gaussian-weighted
    (sigma ``r / 2``) and fitted to the patient by iteratively reweighted Gauss-Newton steps
    of a rigid motion about ``L``: point-to-plane residuals to the closest patient vertex
    (its normal), the patient vertices near ``L`` to their closest patch point (weight
    ``params.symmetric``) and optionally a point-to-point term (``params.point_weight``, off
    by default); Huber weights at ``params.huber`` patient edges; pairs whose normals
    disagree are left out. ``L`` moves by the motion's translation. All landmarks are
    solved together (vectorised; one KD-tree query per side and iteration).

    Parameters
    ----------
    positions : (k, 3) float
        The landmarks on the warped atlas (``SurfaceAnchors.positions``).
    warped_atlas_points : (n_atlas, 3) float ; atlas_faces : (m_atlas, 3) int
    patient_points : (n_patient, 3) float ; patient_faces : (m_patient, 3) int
    params : LandmarkRefineParams
    normals : (k, 3) float, optional, keyword-only
        The landmarks' surface normals on the warped atlas (``SurfaceAnchors.normals``);
        by default the normal of each landmark's nearest warped atlas vertex.
    patient_normals : (n_patient, 3) float, optional, keyword-only
        The patient's unit vertex normals if already computed (``SegmentResult
        .patient_normals``); by default from its faces.
    patient_tree : scipy.spatial.cKDTree, optional, keyword-only
        A KD-tree of ``patient_points`` if already built (the elastic stage's), checked by
        its size.

    Returns
    -------
    LandmarkRefinement
    """
    pos = check_points(positions, "landmarks to refine", error=LandmarkError)
    W = check_points(warped_atlas_points, "warped atlas points", error=LandmarkError)
    P = check_points(patient_points, "patient points", error=LandmarkError)
    k = len(pos)
    rms = float(np.sqrt(((W - W.mean(axis=0)) ** 2).sum(axis=1).mean())) if len(W) else 0.0
    r = max(params.radius * rms, params.min_radius_edges * median_edge_length(W, atlas_faces))
    unrefined = LandmarkRefinement(pos.copy(), np.zeros(k), np.zeros(k, dtype=bool), np.zeros(k), r)
    if not params.enabled or k == 0 or r <= 0 or len(P) < 3:
        return unrefined
    na = vertex_normals(W, atlas_faces)
    npn = (vertex_normals(P, patient_faces) if patient_normals is None
           else check_normals(patient_normals, P, "patient normals", "patient point", error=LandmarkError))
    spacing = median_edge_length(P, patient_faces) or r / 10.0
    if patient_tree is not None and patient_tree.n != len(P):
        raise LandmarkError(f"the given patient KD-tree holds {patient_tree.n} points, the "
                            f"patient {len(P)}")
    ptree, atree = patient_tree or surface_tree(P), surface_tree(W)
    sample = np.arange(0, len(W), max(1, len(W) // 2000))
    if np.median((na[sample] * npn[ptree.query(W[sample])[1]]).sum(axis=1)) < 0:
        npn = -npn  # the meshes are wound the other way round
    if normals is None:
        nl = na[atree.query(pos)[1]]
    else:
        nl = np.asarray(normals, dtype=np.float64).reshape(k, 3)
        nl = nl / np.maximum(np.linalg.norm(nl, axis=1, keepdims=True), 1e-300)
    owner, idx = _ball(atree, pos, r, na, nl, params.max_patch_points)
    if not len(idx):
        return unrefined
    X0, N0 = W[idx] - pos[owner], na[idx]
    wg = np.exp(-0.5 * (np.linalg.norm(X0, axis=1) / (0.5 * r)) ** 2)
    huber = params.huber * spacing
    c_min = params.min_normal_dot
    R = np.tile(np.eye(3), (k, 1, 1))
    t = np.zeros((k, 3))  # landmark-centred motion: x -> pos + t + R (x - pos)
    eye = np.eye(3)
    for _ in range(int(params.iterations)):
        Xc = np.einsum("mij,mj->mi", R[owner], X0)  # lever arms about the current landmark
        N = np.einsum("mij,mj->mi", R[owner], N0)
        _, j = ptree.query(Xc + t[owner] + pos[owner])
        q, n = P[j] - pos[owner] - t[owner], npn[j]
        res = ((Xc - q) * n).sum(axis=1)
        w = _huber(res, huber) * ((N * n).sum(axis=1) > c_min) * wg
        J = np.concatenate([np.cross(Xc, n), n], axis=1)  # d res / d (omega, dt)
        H = J[:, :, None] * J[:, None, :] * w[:, None, None]
        g = -J * (w * res)[:, None]
        if params.point_weight > 0:
            Jp = np.concatenate([-_skew(Xc), np.broadcast_to(eye, (len(Xc), 3, 3))], axis=2)  # (m, 3, 6)
            wp = params.point_weight * w
            H = H + np.einsum("mri,mrj,m->mij", Jp, Jp, wp)
            g = g - np.einsum("mri,mr,m->mi", Jp, Xc - q, wp)
        HH, gg = _group_sum(H, owner, k), _group_sum(g, owner, k)
        if params.symmetric > 0:
            nr = np.einsum("kij,kj->ki", R, nl)
            po, pidx = _ball(ptree, pos + t, r, npn, nr, params.max_patch_points)
            if len(pidx):
                Y = P[pidx] - pos[po] - t[po]
                # closest patch point of the same landmark: one tree, landmarks set apart along x
                gap = 4.0 * r + 4.0 * float(np.abs(t).max(initial=0.0))
                shift_a = np.zeros((len(Xc), 3))
                shift_a[:, 0] = gap * owner
                shift_p = np.zeros((len(Y), 3))
                shift_p[:, 0] = gap * po
                _, jj = cKDTree(Xc + shift_a).query(Y + shift_p)
                same = owner[jj] == po
                Xm, nm = Xc[jj], N[jj]
                res2 = ((Xm - Y) * nm).sum(axis=1)
                wy = np.exp(-0.5 * (np.linalg.norm(Y, axis=1) / (0.5 * r)) ** 2)
                w2 = (params.symmetric * _huber(res2, huber) * ((nm * npn[pidx]).sum(axis=1) > c_min)
                      * wy * same)
                J2 = np.concatenate([np.cross(Xm, nm), nm], axis=1)
                HH += _group_sum(J2[:, :, None] * J2[:, None, :] * w2[:, None, None], po, k)
                gg += _group_sum(-J2 * (w2 * res2)[:, None], po, k)
        wsum = np.bincount(owner, weights=w, minlength=k)
        damp = 1e-6 * np.maximum(wsum, 1e-12)  # keeps an unconstrained patch still
        reg = np.zeros((k, 6, 6))
        reg[:, :3, :3] = (damp * r * r)[:, None, None] * eye
        reg[:, 3:, 3:] = damp[:, None, None] * eye
        step = _solve(HH + reg, gg)
        R = _rotations(step[:, :3]) @ R
        t = t + step[:, 3:]
    # overlap after the fit: share (Gaussian-weighted) of the patch with a counterpart
    Xc = np.einsum("mij,mj->mi", R[owner], X0)
    N = np.einsum("mij,mj->mi", R[owner], N0)
    d, j = ptree.query(Xc + t[owner] + pos[owner])
    hit = (d <= 3.0 * huber + 2.0 * spacing) & ((N * npn[j]).sum(axis=1) > c_min)
    overlap = np.bincount(owner, weights=wg * hit, minlength=k) / np.maximum(
        np.bincount(owner, weights=wg, minlength=k), 1e-300)
    count = np.bincount(owner, minlength=k)
    move = np.linalg.norm(t, axis=1)
    ok = (count >= 6) & (overlap >= params.min_overlap) & (move <= params.max_shift * r) & np.isfinite(move)
    out = pos.copy()
    out[ok] += t[ok]
    return LandmarkRefinement(out, np.where(ok, move, 0.0), ok, overlap, r)


@dataclass(frozen=True, eq=False)
class LandmarkTransfer:
    """Landmarks carried onto a patient.

    Attributes
    ----------
    landmarks : LandmarkSet
        Names of the atlas landmarks at their positions on the patient surface.
    warped : (k, 3) float64
        Positions on the warped atlas (after the local refinement, if any), before projection.
    projection_distance : (k,) float64
        Distance from ``warped`` to the patient surface.
    spread : (k,) float64 or None
        With several atlases: RMS distance of the per-atlas predictions from the fused one.
    extra : dict
        Figures for the report (per-atlas predictions, the refinement, ...).
    refine_shift : (k,) float64 or None
        How far the local refinement moved each landmark (0: kept unrefined); None: not run.
    """

    landmarks: LandmarkSet
    warped: np.ndarray
    projection_distance: np.ndarray
    spread: np.ndarray | None = None
    extra: dict = field(default_factory=dict)
    refine_shift: np.ndarray | None = None

    def rows(self) -> list[dict]:
        out = []
        for i, label in enumerate(self.landmarks.labels):
            row = {"label": label, "position": [float(v) for v in self.landmarks.points[i]],
                   "projection_distance": float(self.projection_distance[i])}
            if self.spread is not None:
                row["spread"] = float(self.spread[i])
            if self.refine_shift is not None:
                row["refine_shift"] = float(self.refine_shift[i])
            out.append(row)
        return out

    def to_dict(self) -> dict:
        d = {"landmarks": len(self.landmarks), "coordinate_system": self.landmarks.coordinate_system,
             "mean_projection_distance": float(self.projection_distance.mean()),
             "max_projection_distance": float(self.projection_distance.max()), "per_landmark": self.rows()}
        if self.spread is not None:
            d["mean_spread"] = float(self.spread.mean())
        d.update(self.extra)
        return d


def project_landmarks(landmarks: LandmarkSet, positions: np.ndarray, patient_points: np.ndarray,
                      patient_faces: np.ndarray, *, spread: np.ndarray | None = None,
                      extra: dict | None = None, refine_shift: np.ndarray | None = None) -> LandmarkTransfer:
    """Put ``positions`` (k, 3) onto the patient surface by closest point."""
    positions = check_points(positions, "transferred landmarks", error=LandmarkError)
    _, closest, dist = closest_on_surface(patient_points, patient_faces, positions)
    return LandmarkTransfer(landmarks.with_points(closest), positions, dist, spread, dict(extra or {}),
                            refine_shift)


def transfer_landmarks(anchors: SurfaceAnchors, warped_atlas_points: np.ndarray, atlas_faces: np.ndarray,
                       patient_points: np.ndarray, patient_faces: np.ndarray, *,
                       refine: LandmarkRefineParams | None = LandmarkRefineParams(),
                       patient_normals: np.ndarray | None = None,
                       patient_tree=None) -> LandmarkTransfer:
    """Carry anchored atlas landmarks through the warp onto the patient.

    Parameters
    ----------
    anchors : SurfaceAnchors on the atlas
    warped_atlas_points : (n_atlas, 3)
        The atlas vertices after the rigid + elastic warp (``SegmentResult.stages["labels"]
        .atlas_points``), in the patient frame.
    atlas_faces : (m_atlas, 3)
    patient_points : (n_patient, 3), patient_faces : (m_patient, 3)
    refine : LandmarkRefineParams or None, keyword-only
        The local refinement (:func:`refine_landmarks`, on by default); None or
        :data:`NO_REFINE`: the anchors go straight from the warped atlas to the surface.
        ``extra["refinement"]`` says which (``applied``, how many refined, mean shift).
    patient_normals : (n_patient, 3) float, optional, keyword-only
        The patient's vertex normals if already computed (``SegmentResult.patient_normals``).
    patient_tree : scipy.spatial.cKDTree, optional, keyword-only
        A KD-tree of ``patient_points`` if already built (for the refinement).
    """
    warped = anchors.positions(warped_atlas_points, atlas_faces)
    if refine is None or not refine.enabled:
        return project_landmarks(anchors.landmarks, warped, patient_points, patient_faces,
                                 extra={"refinement": {"applied": False}})
    ref = refine_landmarks(warped, warped_atlas_points, atlas_faces, patient_points, patient_faces, refine,
                           normals=anchors.normals(warped_atlas_points, atlas_faces),
                           patient_normals=patient_normals, patient_tree=patient_tree)
    return project_landmarks(anchors.landmarks, ref.positions, patient_points, patient_faces,
                             extra={"refinement": ref.to_dict()}, refine_shift=ref.shift)


# ---------------------------------------------------------------------------------------
# evaluation
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class LandmarkErrors:
    """Errors of predicted landmarks against truth.

    Attributes
    ----------
    labels : tuple of str   matched landmark names (truth's)
    errors : (k,) float64   Euclidean distance per matched landmark
    matched_by : "label" or "order"
    unmatched_pred, unmatched_truth : tuple of str
    """

    labels: tuple[str, ...]
    errors: np.ndarray
    matched_by: str
    unmatched_pred: tuple[str, ...] = ()
    unmatched_truth: tuple[str, ...] = ()
    vectors: np.ndarray | None = None

    @property
    def mean(self) -> float:
        return float(self.errors.mean())

    @property
    def median(self) -> float:
        return float(np.median(self.errors))

    @property
    def p90(self) -> float:
        return float(np.percentile(self.errors, 90))

    @property
    def max(self) -> float:
        return float(self.errors.max())

    def summary(self) -> dict:
        return {"n": len(self.errors), "matched_by": self.matched_by, "mean": self.mean, "median": self.median,
                "p90": self.p90, "max": self.max, "unmatched_pred": list(self.unmatched_pred),
                "unmatched_truth": list(self.unmatched_truth)}


def _usable_labels(s: LandmarkSet) -> bool:
    return all(s.labels) and len(set(s.labels)) == len(s.labels)


def evaluate_landmarks(pred: LandmarkSet, truth: LandmarkSet) -> LandmarkErrors:
    """Match ``pred`` to ``truth`` by label (or by order) and measure the distances.

    Labels are used when both sets have non-empty, unique labels that share at least one
    name; otherwise the sets are matched by order and must have the same length.

    Raises
    ------
    LandmarkError
        Nothing to match (no shared label and different counts).
    """
    if len(pred) == 0 or len(truth) == 0:
        raise LandmarkError("no landmarks to evaluate")
    if _usable_labels(pred) and _usable_labels(truth) and set(pred.labels) & set(truth.labels):
        p_idx = {lab: i for i, lab in enumerate(pred.labels)}
        names = tuple(lab for lab in truth.labels if lab in p_idx)
        ti = np.array([truth.labels.index(n) for n in names])
        pi = np.array([p_idx[n] for n in names])
        vec = pred.points[pi] - truth.points[ti]
        return LandmarkErrors(names, np.linalg.norm(vec, axis=1), "label",
                              tuple(lab for lab in pred.labels if lab not in set(names)),
                              tuple(lab for lab in truth.labels if lab not in p_idx), vec)
    if len(pred) != len(truth):
        raise LandmarkError(f"cannot match landmarks: no shared labels and {len(pred)} predicted vs "
                            f"{len(truth)} true points")
    vec = pred.points - truth.points
    names = tuple(lab or str(i + 1) for i, lab in enumerate(truth.labels))
    return LandmarkErrors(names, np.linalg.norm(vec, axis=1), "order", vectors=vec)


def atlas_anchors(atlas, atlas_path=None, landmarks_path=None, *, name: str | None = None
                  ) -> SurfaceAnchors | None:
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
    return attach_landmarks(atlas.points, atlas.faces, read_landmarks(path),
                            name=name or (f"atlas {atlas_path}" if atlas_path else "atlas"))


def landmarks_output_path(output):
    """``<OUT stem>.mrk.json`` beside a mesh output ``OUT``."""
    from pathlib import Path

    p = Path(output)
    return p.with_name((p.name[: -len(p.suffix)] if p.suffix else p.name) + ".mrk.json")

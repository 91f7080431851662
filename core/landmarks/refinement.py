"""The landmark-aware last step: a local fit of the warped atlas around each landmark.

The global warp is smooth, so it leaves each landmark slid a little along the surface (the
warped atlas lies on the patient, the error is tangential). Per landmark, the warped atlas
patch around it (radius ``radius`` x the RMS radius of the warped atlas, at least
``min_radius_edges`` atlas edge lengths, the side facing as the landmark's normal) is fitted
to the patient by a robust symmetric ICP: point-to-plane residuals atlas patch -> patient and
patient patch -> atlas patch (Huber, one patient edge), a rigid motion about the landmark.
The landmark moves by that motion's translation: the local shape (ridges, bumps, corners)
slides it to where the patient has the same shape. A landmark keeps its unrefined position
when the fit does not hold: too small a share of the patch with a counterpart (the region is
missing on the patient), or a shift beyond ``max_shift`` patch radii. (Mouse micro-CT, A_J
onto 4 strains: 0.301 -> 0.25 mm; see ``benchmarks/bench_landmarks.py``.)

Steps of :func:`refine_landmarks`: the patch radius (:func:`_patch_radius`), the two
surfaces' normals wound alike (:func:`_surface_normals`), the patches
(:func:`_local_problem`), Gauss-Newton steps of all landmarks' motions together
(:func:`_fit_motions`: :func:`_atlas_side` and :func:`_patient_side` terms), then the
overlap and shift test of each fit (:func:`_accept`).

Shapes: points (n, 3) float64, faces (m, 3) int64.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from atlasseg.core.errors import ConfigError
from atlasseg.core.fields import check_fields, param_field
from atlasseg.core.geometry import (
    check_normals,
    check_points,
    median_edge_length,
    surface_tree,
    vertex_normals,
)
from atlasseg.core.io.markups import LandmarkError


@dataclass(frozen=True)
class LandmarkRefineParams:
    """Options of the local landmark refinement (:func:`refine_landmarks`).

    Sizes are relative to the meshes (the RMS radius of the warped atlas, the patient's
    median edge length), so the defaults hold at any scale and tessellation. Each field's
    help, unit and range are in its metadata; bad values raise
    :class:`~atlasseg.core.errors.ConfigError` naming the key.
    """

    enabled: bool = param_field(
        True,
        "refine each transferred landmark by a local fit of the warped atlas patch around it to the patient",
    )
    radius: float = param_field(0.15, "patch radius around each landmark", "RMS radius of the atlas", range=(1e-4, 1.0))
    min_radius_edges: float = param_field(
        5.0,
        "the patch radius is at least this many atlas edge lengths "
        "(enough vertices to carry a shape on a coarse atlas)",
        "edges",
        range=(0.0, 1000.0),
    )
    iterations: int = param_field(10, "ICP iterations of each local fit", range=(1, 100))
    symmetric: float = param_field(
        1.0,
        "weight of the patient -> atlas residuals beside the atlas -> patient ones (0 = one-sided)",
        range=(0.0, 100.0),
    )
    point_weight: float = param_field(
        0.0,
        "weight of a point-to-point term (closest vertex) beside "
        "point-to-plane; it holds a patch in place, against the slide "
        "the fit is there to find",
        range=(0.0, 100.0),
    )
    huber: float = param_field(1.0, "Huber threshold of the residuals", "patient edge lengths", range=(1e-3, 1e3))
    min_normal_dot: float = param_field(
        0.3,
        "a pair counts only if its normals agree at least this much",
        "cosine",
        range=(-1.0, 1.0),
    )
    max_patch_points: int = param_field(
        400,
        "patch points per landmark and side at most (evenly subsampled)",
        "points",
        range=(10, 100_000),
    )
    min_overlap: float = param_field(
        0.5,
        "keep the unrefined position when a smaller share of the patch "
        "has a counterpart on the patient (region missing)",
        "fraction",
        range=(0.0, 1.0),
    )
    max_shift: float = param_field(
        1.5,
        "keep the unrefined position when the fit moves the landmark farther than this",
        "patch radii",
        range=(0.0, 10.0),
    )

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"landmark refine enabled must be true or false, got {self.enabled!r}")
        check_fields(self, "landmark refine ")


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
        return {
            "applied": True,
            "refined": int(self.refined.sum()),
            "of": k,
            "radius": float(self.radius),
            "mean_shift": float(self.shift.mean()) if k else 0.0,
            "max_shift": float(self.shift.max()) if k else 0.0,
        }


def _group_sum(values: np.ndarray, owner: np.ndarray, k: int) -> np.ndarray:
    """Sum of the rows of ``values`` (m, ...) per group ``owner`` (m,) in [0, k)."""
    import scipy.sparse as sp

    m = len(owner)
    g = sp.csr_matrix((np.ones(m), (owner, np.arange(m))), shape=(k, m))
    return np.asarray(g @ values.reshape(m, -1)).reshape((k,) + values.shape[1:])


def _ball(
    tree: cKDTree, centers: np.ndarray, r: float, normals: np.ndarray, facing: np.ndarray, cap: int
) -> tuple[np.ndarray, np.ndarray]:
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


def refine_landmarks(
    positions: np.ndarray,
    warped_atlas_points: np.ndarray,
    atlas_faces: np.ndarray,
    patient_points: np.ndarray,
    patient_faces: np.ndarray,
    params: LandmarkRefineParams = LandmarkRefineParams(),
    *,
    normals: np.ndarray | None = None,
    patient_normals: np.ndarray | None = None,
    patient_tree=None,
) -> LandmarkRefinement:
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
    r = _patch_radius(W, atlas_faces, params)
    unrefined = LandmarkRefinement(pos.copy(), np.zeros(k), np.zeros(k, dtype=bool), np.zeros(k), r)
    if not params.enabled or k == 0 or r <= 0 or len(P) < 3:
        return unrefined
    fit = _local_problem(
        pos,
        W,
        atlas_faces,
        P,
        patient_faces,
        params,
        r,
        normals=normals,
        patient_normals=patient_normals,
        patient_tree=patient_tree,
    )
    if fit is None:
        return unrefined
    R, t = _fit_motions(fit)
    return _accept(fit, R, t)


@dataclass(frozen=True, eq=False)
class _LocalFit:
    """What the local fits of all landmarks share (:func:`_local_problem`).

    Attributes
    ----------
    pos : (k, 3) float64        the landmarks before the fit
    facing : (k, 3) float64     their unit normals on the warped atlas
    patient : (n_patient, 3) float64
    patient_normals : (n_patient, 3) float64   wound as the atlas's
    patient_tree : cKDTree of ``patient``
    owner : (m,) int64          the landmark of each atlas patch point
    lever : (m, 3) float64      patch points minus their landmark
    normals : (m, 3) float64    their unit normals
    weight : (m,) float64       Gaussian weights (sigma r / 2) of the patch points
    r : float                   patch radius (mesh units)
    huber : float               Huber threshold (mesh units)
    spacing : float             patient median edge length
    params : LandmarkRefineParams
    """

    pos: np.ndarray
    facing: np.ndarray
    patient: np.ndarray
    patient_normals: np.ndarray
    patient_tree: cKDTree
    owner: np.ndarray
    lever: np.ndarray
    normals: np.ndarray
    weight: np.ndarray
    r: float
    huber: float
    spacing: float
    params: LandmarkRefineParams


def _patch_radius(W: np.ndarray, atlas_faces: np.ndarray, params: LandmarkRefineParams) -> float:
    """``max(params.radius * RMS radius, params.min_radius_edges * median edge)`` of the
    warped atlas ``W`` (n_atlas, 3)."""
    rms = float(np.sqrt(((W - W.mean(axis=0)) ** 2).sum(axis=1).mean())) if len(W) else 0.0
    return max(params.radius * rms, params.min_radius_edges * median_edge_length(W, atlas_faces))


def _surface_normals(
    W: np.ndarray,
    atlas_faces: np.ndarray,
    P: np.ndarray,
    patient_faces: np.ndarray,
    patient_normals,
    patient_tree,
):
    """(atlas vertex normals (n_atlas, 3), patient vertex normals (n_patient, 3) wound as the
    atlas's, KD-tree of ``P``, KD-tree of ``W``); a given tree is checked by its size."""
    na = vertex_normals(W, atlas_faces)
    npn = (
        vertex_normals(P, patient_faces)
        if patient_normals is None
        else check_normals(patient_normals, P, "patient normals", "patient point", error=LandmarkError)
    )
    if patient_tree is not None and patient_tree.n != len(P):
        raise LandmarkError(f"the given patient KD-tree holds {patient_tree.n} points, the patient {len(P)}")
    ptree, atree = patient_tree or surface_tree(P), surface_tree(W)
    sample = np.arange(0, len(W), max(1, len(W) // 2000))
    if np.median((na[sample] * npn[ptree.query(W[sample])[1]]).sum(axis=1)) < 0:
        npn = -npn  # the meshes are wound the other way round
    return na, npn, ptree, atree


def _landmark_normals(pos: np.ndarray, normals, na: np.ndarray, atree: cKDTree) -> np.ndarray:
    """(k, 3) unit normals of the landmarks: ``normals`` normalised, or by default the normal
    ``na`` of each landmark's nearest warped atlas vertex."""
    if normals is None:
        return na[atree.query(pos)[1]]
    nl = np.asarray(normals, dtype=np.float64).reshape(len(pos), 3)
    return nl / np.maximum(np.linalg.norm(nl, axis=1, keepdims=True), 1e-300)


def _local_problem(
    pos: np.ndarray,
    W: np.ndarray,
    atlas_faces: np.ndarray,
    P: np.ndarray,
    patient_faces: np.ndarray,
    params: LandmarkRefineParams,
    r: float,
    *,
    normals,
    patient_normals,
    patient_tree,
) -> _LocalFit | None:
    """The atlas patch of every landmark and what the fits need; None when no patch has a
    point."""
    na, npn, ptree, atree = _surface_normals(W, atlas_faces, P, patient_faces, patient_normals, patient_tree)
    spacing = median_edge_length(P, patient_faces) or r / 10.0
    nl = _landmark_normals(pos, normals, na, atree)
    owner, idx = _ball(atree, pos, r, na, nl, params.max_patch_points)
    if not len(idx):
        return None
    X0 = W[idx] - pos[owner]
    wg = np.exp(-0.5 * (np.linalg.norm(X0, axis=1) / (0.5 * r)) ** 2)
    return _LocalFit(pos, nl, P, npn, ptree, owner, X0, na[idx], wg, r, params.huber * spacing, spacing, params)


def _atlas_side(fit: _LocalFit, Xc: np.ndarray, N: np.ndarray, t: np.ndarray):
    """Gauss-Newton terms of the atlas patch -> patient residuals, the patch's lever arms
    ``Xc`` (m, 3) and normals ``N`` (m, 3) rotated, the landmarks moved by ``t`` (k, 3):
    (H (k, 6, 6), g (k, 6), weights (m,))."""
    owner, pos, k = fit.owner, fit.pos, len(fit.pos)
    _, j = fit.patient_tree.query(Xc + t[owner] + pos[owner])
    q, n = fit.patient[j] - pos[owner] - t[owner], fit.patient_normals[j]
    res = ((Xc - q) * n).sum(axis=1)
    w = _huber(res, fit.huber) * ((N * n).sum(axis=1) > fit.params.min_normal_dot) * fit.weight
    J = np.concatenate([np.cross(Xc, n), n], axis=1)  # d res / d (omega, dt)
    H = J[:, :, None] * J[:, None, :] * w[:, None, None]
    g = -J * (w * res)[:, None]
    if fit.params.point_weight > 0:
        eye = np.eye(3)
        Jp = np.concatenate([-_skew(Xc), np.broadcast_to(eye, (len(Xc), 3, 3))], axis=2)  # (m, 3, 6)
        wp = fit.params.point_weight * w
        H = H + np.einsum("mri,mrj,m->mij", Jp, Jp, wp)
        g = g - np.einsum("mri,mr,m->mi", Jp, Xc - q, wp)
    return _group_sum(H, owner, k), _group_sum(g, owner, k), w


def _patient_side(
    fit: _LocalFit,
    R: np.ndarray,
    t: np.ndarray,
    Xc: np.ndarray,
    N: np.ndarray,
    HH: np.ndarray,
    gg: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """``HH`` (k, 6, 6) and ``gg`` (k, 6) plus the patient patch -> atlas patch terms (weight
    ``params.symmetric``) under the motions ``R`` (k, 3, 3), ``t`` (k, 3), given the rotated
    lever arms ``Xc`` (m, 3) and normals ``N`` (m, 3) of the atlas patch."""
    owner, pos, r, k = fit.owner, fit.pos, fit.r, len(fit.pos)
    P, npn = fit.patient, fit.patient_normals
    nr = np.einsum("kij,kj->ki", R, fit.facing)
    po, pidx = _ball(fit.patient_tree, pos + t, r, npn, nr, fit.params.max_patch_points)
    if not len(pidx):
        return HH, gg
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
    w2 = (
        fit.params.symmetric
        * _huber(res2, fit.huber)
        * ((nm * npn[pidx]).sum(axis=1) > fit.params.min_normal_dot)
        * wy
        * same
    )
    J2 = np.concatenate([np.cross(Xm, nm), nm], axis=1)
    HH += _group_sum(J2[:, :, None] * J2[:, None, :] * w2[:, None, None], po, k)
    gg += _group_sum(-J2 * (w2 * res2)[:, None], po, k)
    return HH, gg


def _fit_motions(fit: _LocalFit) -> tuple[np.ndarray, np.ndarray]:
    """The landmark-centred motions ``x -> pos + t + R (x - pos)`` of all landmarks after
    ``params.iterations`` Gauss-Newton steps: (R (k, 3, 3), t (k, 3))."""
    k, r = len(fit.pos), fit.r
    R = np.tile(np.eye(3), (k, 1, 1))
    t = np.zeros((k, 3))
    eye = np.eye(3)
    for _ in range(int(fit.params.iterations)):
        Xc = np.einsum("mij,mj->mi", R[fit.owner], fit.lever)  # lever arms about the landmark
        N = np.einsum("mij,mj->mi", R[fit.owner], fit.normals)
        HH, gg, w = _atlas_side(fit, Xc, N, t)
        if fit.params.symmetric > 0:
            HH, gg = _patient_side(fit, R, t, Xc, N, HH, gg)
        wsum = np.bincount(fit.owner, weights=w, minlength=k)
        damp = 1e-6 * np.maximum(wsum, 1e-12)  # keeps an unconstrained patch still
        reg = np.zeros((k, 6, 6))
        reg[:, :3, :3] = (damp * r * r)[:, None, None] * eye
        reg[:, 3:, 3:] = damp[:, None, None] * eye
        step = _solve(HH + reg, gg)
        R = _rotations(step[:, :3]) @ R
        t = t + step[:, 3:]
    return R, t


def _accept(fit: _LocalFit, R: np.ndarray, t: np.ndarray) -> LandmarkRefinement:
    """The refinement: each landmark moved by ``t`` (k, 3) where its fit holds (a patch of at
    least 6 points, overlap at least ``params.min_overlap``, a shift within
    ``params.max_shift`` patch radii)."""
    owner, k, wg = fit.owner, len(fit.pos), fit.weight
    # overlap after the fit: share (Gaussian-weighted) of the patch with a counterpart
    Xc = np.einsum("mij,mj->mi", R[owner], fit.lever)
    N = np.einsum("mij,mj->mi", R[owner], fit.normals)
    d, j = fit.patient_tree.query(Xc + t[owner] + fit.pos[owner])
    hit = (d <= 3.0 * fit.huber + 2.0 * fit.spacing) & (
        (N * fit.patient_normals[j]).sum(axis=1) > fit.params.min_normal_dot
    )
    overlap = np.bincount(owner, weights=wg * hit, minlength=k) / np.maximum(
        np.bincount(owner, weights=wg, minlength=k), 1e-300
    )
    count = np.bincount(owner, minlength=k)
    move = np.linalg.norm(t, axis=1)
    ok = (count >= 6) & (overlap >= fit.params.min_overlap) & (move <= fit.params.max_shift * fit.r) & np.isfinite(move)
    out = fit.pos.copy()
    out[ok] += t[ok]
    return LandmarkRefinement(out, np.where(ok, move, 0.0), ok, overlap, fit.r)

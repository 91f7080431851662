"""The *not skull* class: patient surface with no counterpart on the registered atlas.

A CT holds more than the skull: head-holder bars, the table, a cradle, electrodes, the
cervical vertebrae, the hyoid, stray pieces. None of them has a counterpart on the atlas,
so they are far from the registered (rigidly aligned or warped) atlas, and they get label
:data:`OTHER` (0, named ``"other"``) instead of the label of whatever bone is nearest.

The decision, :func:`not_skull_mask`, on the distance ``d`` of every patient vertex to the
nearest labelled atlas vertex:

1. **Far.** A vertex is far when ``d`` is beyond :func:`far_cutoff`: the larger of
   ``edge_factor`` median patient edge lengths and ``median + mad_factor * 1.4826 * MAD``
   of ``d``, the median and MAD taken twice (the second time over the vertices within the
   first cutoff, so that a large object does not widen the skull's spread).
2. **Components.** A connected component of the patient mesh whose area is at least
   ``component_share`` far is other as a whole (a holder, the table, a vertebra, a stray
   piece: their parts that come near the skull included).
3. **Regions.** Inside the remaining components, a connected region of vertices beyond
   ``grow_factor`` x the cutoff is other when at least ``region_min_share`` of the patient's
   area in it is far (an object fused to the skull by the threshold). A cropped skull's
   edge is not far (the atlas has a counterpart there), so it keeps its labels.

:func:`matching_mask` uses step 2 alone after the rigid stage, so that such surface is
kept out of the elastic matching and the rigid refinement.

The options are :class:`~atlasseg.core.labels.transfer_params.NotSkullParams` (the
``transfer.not_skull`` section).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from atlasseg.core.geometry import median_edge_length, robust_cutoff
from atlasseg.core.graph import adjacency, vertex_areas
from atlasseg.core.labels.transfer_params import NotSkullParams
from atlasseg.core.mesh import OTHER_NAME, UNLABELLED
from atlasseg.core.threads import kdtree_workers

#: the label of patient surface that is not skull (kept in meshes, label maps, reports);
#: its name is :data:`atlasseg.core.mesh.OTHER_NAME`
OTHER = UNLABELLED
__all__ = [
    "OTHER",
    "OTHER_NAME",
    "NotSkull",
    "far_components",
    "far_cutoff",
    "far_regions",
    "kept_part",
    "matching_mask",
    "not_skull_mask",
]


@dataclass(frozen=True, eq=False)
class NotSkull:
    """The not-skull decision.

    Attributes
    ----------
    mask : (n,) bool
        Patient vertices that are not skull (label :data:`OTHER`).
    cutoff : float
        The far cutoff used (patient units).
    n_components : int
        Whole connected components found not skull.
    n_regions : int
        Far regions inside other components found not skull.
    """

    mask: np.ndarray
    cutoff: float
    n_components: int = 0
    n_regions: int = 0

    def __repr__(self) -> str:
        return (
            f"NotSkull(n={int(self.mask.sum())} of {len(self.mask)}, cutoff={self.cutoff:.4g}, "
            f"components={self.n_components}, regions={self.n_regions})"
        )


def far_cutoff(
    distance: np.ndarray,
    points: np.ndarray,
    faces: np.ndarray,
    params: NotSkullParams = NotSkullParams(),
) -> float:
    """The distance beyond which a patient vertex is far from the atlas (step 1).

    Parameters
    ----------
    distance : (n,) float
        Distance of every patient vertex to the nearest labelled atlas vertex.
    points : (n, 3) float
    faces : (m, 3) int
        The patient (for the median edge length).
    params : NotSkullParams

    Returns
    -------
    float > 0
    """
    d = np.asarray(distance, dtype=np.float64)
    d = d[np.isfinite(d)]
    first = robust_cutoff(d, params.mad_factor)
    second = robust_cutoff(d[d <= first], params.mad_factor) if d.size else 0.0
    edge = params.edge_factor * median_edge_length(points, faces) if len(faces) else 0.0
    return max(second, edge, 1e-12)


def _components(graph: sp.csr_matrix, keep: np.ndarray | None = None) -> tuple[int, np.ndarray]:
    """(count, (n,) component index) of ``graph``, restricted to ``keep`` vertices
    (the others each alone) when given."""
    if keep is not None:
        g = graph.tocoo()
        both = keep[g.row] & keep[g.col]
        graph = sp.csr_matrix((np.ones(int(both.sum())), (g.row[both], g.col[both])), shape=graph.shape)
    return connected_components(graph, directed=False)


def far_components(
    far: np.ndarray, graph: sp.csr_matrix, areas: np.ndarray, min_share: float
) -> tuple[np.ndarray, int]:
    """Components of the patient mostly far from the atlas (step 2).

    Parameters
    ----------
    far : (n,) bool
        Vertices beyond the far cutoff.
    graph : (n, n) scipy.sparse.csr_matrix
        Vertex adjacency of the patient.
    areas : (n,) float
        Vertex areas (one third of the faces around each vertex).
    min_share : float
        A component is not skull when at least this share of its area is far.

    Returns
    -------
    mask : (n,) bool
        Vertices of such components.
    count : int
        How many components.
    """
    ncomp, comp = _components(graph)
    w = np.maximum(np.asarray(areas, dtype=np.float64), 1e-30)
    share = np.bincount(comp, weights=w * far, minlength=ncomp) / np.bincount(comp, weights=w, minlength=ncomp)
    bad = share >= min_share
    return bad[comp], int(bad.sum())


def far_regions(
    distance: np.ndarray,
    cutoff: float,
    graph: sp.csr_matrix,
    areas: np.ndarray,
    params: NotSkullParams,
) -> tuple[np.ndarray, int]:
    """Large far regions inside components that are mostly skull (step 3, a hysteresis).

    Parameters
    ----------
    distance : (n,) float
        Distance to the nearest labelled atlas vertex.
    cutoff : float
        :func:`far_cutoff`.
    graph : (n, n) scipy.sparse.csr_matrix
    areas : (n,) float
    params : NotSkullParams
        ``grow_factor`` (regions grow through vertices beyond ``grow_factor * cutoff``) and
        ``region_min_share`` (their far area as a share of the patient's area).

    Returns
    -------
    mask : (n,) bool, count : int
    """
    d = np.asarray(distance, dtype=np.float64)
    grow = d > params.grow_factor * cutoff
    if not grow.any():
        return np.zeros(len(d), dtype=bool), 0
    _, comp = _components(graph, grow)
    w = np.asarray(areas, dtype=np.float64)
    far_area = np.bincount(comp[grow], weights=w[grow] * (d[grow] > cutoff), minlength=comp.max() + 1)
    bad = far_area >= params.region_min_share * max(float(w.sum()), 1e-30)
    mask = grow & bad[comp]
    return mask, int(np.count_nonzero(bad))


def not_skull_mask(
    distance: np.ndarray,
    points: np.ndarray,
    faces: np.ndarray,
    *,
    params: NotSkullParams = NotSkullParams(),
    graph: sp.csr_matrix | None = None,
    areas: np.ndarray | None = None,
) -> NotSkull:
    """Patient vertices without a counterpart on the registered atlas (module docstring).

    Parameters
    ----------
    distance : (n,) float
        Distance of every patient vertex to the nearest labelled registered-atlas vertex.
    points : (n, 3) float
    faces : (m, 3) int
        The patient.
    params : NotSkullParams
    graph : (n, n) scipy.sparse.csr_matrix, optional
        :func:`~atlasseg.core.graph.adjacency` of ``faces``, if already made.
    areas : (n,) float, optional
        :func:`~atlasseg.core.graph.vertex_areas` of the patient, if already computed.

    Returns
    -------
    NotSkull (an empty mask when ``params.enabled`` is false or the patient has no faces)
    """
    d = np.asarray(distance, dtype=np.float64)
    n = len(d)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if not params.enabled or not faces.size or n == 0:
        return NotSkull(np.zeros(n, dtype=bool), 0.0)
    cutoff = far_cutoff(d, points, faces, params)
    far = d > cutoff
    if not far.any():
        return NotSkull(np.zeros(n, dtype=bool), cutoff)
    graph = adjacency(faces, n) if graph is None else graph
    areas = vertex_areas(np.asarray(points, dtype=np.float64), faces) if areas is None else areas
    whole, n_comp = far_components(far, graph, areas, params.component_share)
    regions, n_reg = far_regions(np.where(whole, 0.0, d), cutoff, graph, areas, params)
    mask = whole | regions
    if mask.all():  # nothing would be skull: the registration failed, not the scan
        return NotSkull(np.zeros(n, dtype=bool), cutoff)
    return NotSkull(mask, cutoff, n_comp, n_reg)


def matching_mask(
    atlas_points: np.ndarray,
    patient_points: np.ndarray,
    patient_faces: np.ndarray,
    *,
    params: NotSkullParams = NotSkullParams(),
    graph: sp.csr_matrix | None = None,
    areas: np.ndarray | None = None,
) -> np.ndarray:
    """(n,) bool: the patient vertices kept for matching after the rigid stage: all but the
    connected components mostly far from the rigidly aligned atlas (step 2 alone).

    Parameters
    ----------
    atlas_points : (s, 3) float
        The atlas after the rigid stage (its labelled vertices, or all of them).
    patient_points : (n, 3) float
    patient_faces : (m, 3) int
    params : NotSkullParams
    graph, areas : optional, as in :func:`not_skull_mask`

    Returns
    -------
    (n,) bool, all true when ``params.enabled`` is false or nothing is far.
    """
    tgt = np.asarray(patient_points, dtype=np.float64)
    faces = np.asarray(patient_faces, dtype=np.int64).reshape(-1, 3)
    n = len(tgt)
    if not params.enabled or not faces.size or n == 0:
        return np.ones(n, dtype=bool)
    d, _ = cKDTree(np.asarray(atlas_points, dtype=np.float64)).query(tgt, workers=kdtree_workers(n))
    far = d > far_cutoff(d, tgt, faces, params)
    if not far.any():
        return np.ones(n, dtype=bool)
    graph = adjacency(faces, n) if graph is None else graph
    areas = vertex_areas(tgt, faces) if areas is None else areas
    whole, _ = far_components(far, graph, areas, params.component_share)
    return ~whole if not whole.all() else np.ones(n, dtype=bool)


def kept_part(points: np.ndarray, faces: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ``keep`` vertices of a mesh and the faces among them, renumbered.

    Parameters
    ----------
    points : (n, 3) float
    faces : (m, 3) int
    keep : (n,) bool
        E.g. :func:`matching_mask`.

    Returns
    -------
    points : (k, 3) float64, the kept vertices in their order
    faces : (f, 3) int64, the faces whose three vertices are kept, in the kept numbering
    """
    keep = np.asarray(keep, dtype=bool)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    index = np.cumsum(keep) - 1
    return (
        np.asarray(points, dtype=np.float64)[keep],
        index[faces[keep[faces].all(axis=1)]].astype(np.int64),
    )

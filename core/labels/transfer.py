"""Label transfer from the warped atlas to the patient: nearest neighbour ("FNN"), cleanup.

Steps of :func:`transfer_labels`
--------------------------------
1. **Vote.** Each patient vertex takes the label of its nearest labelled atlas vertex (the
   paper's FNN, ``k=1``) or the inverse-distance weighted vote of its ``k`` nearest
   (``k>1``). Atlas vertices with label 0 are never donors.
2. **Uncertain.** A vertex farther than the cutoff from every donor is *uncertain* (the
   atlas has nothing there: a part the atlas lacks, or a poor warp). ``max_distance=None``
   picks the cutoff automatically as ``max(cutoff.edge_factor * median edge length of the
   patient, median(d) + cutoff.mad_factor * 1.4826 * MAD(d))`` (4 and 5 by default) over
   the donor distances ``d``, i.e. well beyond both the mesh resolution and the typical
   registration residual. **Inner surfaces** (``inner.enabled``, when the donors' normals
   are given): a vertex *behind* its donor's surface (inside the warped atlas's bone, as a
   CT surface's inner cortex is, or an ossicle) at most ``inner.max_depth`` deep is not
   uncertain: it takes its donor's label.
3. **Fill** (``fill=True``). Uncertain vertices take the label of the geodesically closest
   confident vertex: a multi-source Dijkstra over the patient's edge graph. A connected
   component with no confident vertex keeps its nearest-donor label, so no vertex is left 0.
4. **Islands** (``min_island_size``). Connected same-label patches smaller than the
   threshold are relabelled from their surroundings (the same geodesic fill), except the
   largest patch of each label, which is always kept so a label never disappears.
   ``0`` = automatic: ``max(10, n // 2000)`` vertices (0.05 % of the patient); ``-1`` = off.
5. **Confidence** in [0, 1] and its *uncertain* flag, "likely wrong"
   (:func:`atlasseg.core.labels.confidence.label_confidence`): the donors' vote share times
   the neighbours' agreement times the label margin along the surface, in a scale made from
   the fit itself (the atlas's vertex spacing and the fit's noise). The distance from the
   atlas is no term of it: real anatomy unlike the atlas is not flagged.
6. **Not skull** (``not_skull``): patient surface with no counterpart on the warped atlas
   (:func:`atlasseg.core.labels.not_skull.not_skull_mask`: holders, the table, a cradle,
   vertebrae, stray pieces) gets label 0, "other" (``other`` in the result), takes no part
   in the cutoff, the fill and the islands, and has confidence 1.

Atlas labels listed in ``exclude`` (ids) are no donors: :func:`absent_labels` finds the
labels without a patient counterpart (a mandible missing from a cranium) from the
coverage of the warped atlas by the patient (:func:`label_coverage`).

``cleanup=False`` is the paper's plain FNN: step 1 only; nothing is changed, but uncertain
vertices are still counted in ``n_uncertain``.

The options (:class:`~atlasseg.core.labels.transfer_params.TransferParams` and its
sub-sections) live in :mod:`atlasseg.core.labels.transfer_params` and are re-exported here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from atlasseg.core.errors import MeshValidationError
from atlasseg.core.geometry import check_faces, median_edge_length, robust_cutoff
from atlasseg.core.graph import adjacency, vertex_areas
from atlasseg.core.labels.confidence import fit_residual, label_confidence
from atlasseg.core.labels.not_skull import OTHER, OTHER_NAME, not_skull_mask  # noqa: F401 (re-exported)
from atlasseg.core.labels.transfer_params import (  # noqa: F401  (re-exported)
    AbsentParams,
    ConfidenceParams,
    CutoffParams,
    InnerParams,
    NotSkullParams,
    TransferParams,
)
from atlasseg.core.threads import kdtree_workers


@dataclass(frozen=True, eq=False)
class TransferResult:
    """Labels on the patient plus per-vertex confidence and donor distance.

    Attributes
    ----------
    labels : (n,) int32
        > 0 everywhere when ``fill`` and ``cleanup`` (unless the atlas has no labels).
    confidence : (n,) float32 in [0, 1]
    distance : (n,) float32
        Distance to the nearest labelled warped-atlas vertex (target units).
    n_uncertain : int
        Vertices beyond the cutoff (before filling), inner surfaces excepted.
    n_filled : int
        Vertices labelled by propagation (uncertain ones, plus island vertices).
    n_islands_removed : int
        Same-label islands relabelled.
    cutoff : float
        The distance cutoff used.
    n_unlabelled : int
        Vertices left with label 0.
    n_inner : int
        Vertices beyond the cutoff but behind their donor's surface (inner surfaces).
    nearest : (n,) int32
        The plain nearest-donor labels (step 1, before any cleanup).
    other : (n,) bool
        Vertices of the *not skull* class (label :data:`~atlasseg.core.labels.not_skull.OTHER`,
        0, "other"): surface with no counterpart on the warped atlas.
    """

    labels: np.ndarray
    confidence: np.ndarray
    distance: np.ndarray
    n_uncertain: int
    n_filled: int
    n_islands_removed: int
    cutoff: float = 0.0
    n_unlabelled: int = 0
    n_inner: int = 0
    nearest: np.ndarray | None = None
    other: np.ndarray | None = None

    @property
    def n_other(self) -> int:
        """Vertices labelled 0 as not skull ("other")."""
        return int(np.count_nonzero(self.other)) if self.other is not None else 0

    def __repr__(self) -> str:
        return (
            f"TransferResult(n={len(self.labels)}, uncertain={self.n_uncertain}, "
            f"inner={self.n_inner}, filled={self.n_filled}, "
            f"islands_removed={self.n_islands_removed}, unlabelled={self.n_unlabelled}, "
            f"other={self.n_other})"
        )

    def to_dict(self) -> dict:
        """JSON-ready summary (no per-vertex arrays)."""
        ids, counts = np.unique(self.labels, return_counts=True)
        return {
            "n_vertices": int(len(self.labels)),
            "n_uncertain": int(self.n_uncertain),
            "n_inner": int(self.n_inner),
            "n_filled": int(self.n_filled),
            "n_islands_removed": int(self.n_islands_removed),
            "n_unlabelled": int(self.n_unlabelled),
            "n_other": self.n_other,
            "other_share": round(self.n_other / max(len(self.labels), 1), 6),
            "cutoff": float(self.cutoff),
            "mean_confidence": float(self.confidence.mean()) if len(self.confidence) else 0.0,
            "label_counts": {int(i): int(c) for i, c in zip(ids, counts)},
        }


def _geodesic_fill(
    edges: tuple[np.ndarray, np.ndarray], points: np.ndarray, labels: np.ndarray, todo: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Give each ``todo`` vertex the label of the geodesically closest non-``todo`` vertex.

    Dijkstra runs only on the edges touching ``todo`` vertices (multi-source, seeded from
    their labelled neighbours). Returns (new labels, mask of vertices still unreached).
    """
    labels = labels.copy()
    if not todo.any():
        return labels, np.zeros(len(labels), dtype=bool)
    row, col = edges
    keep = todo[row] | todo[col]
    r, c = row[keep], col[keep]
    w = np.linalg.norm(points[r] - points[c], axis=1)
    w = np.maximum(w, 1e-12)
    sub_nodes = np.unique(np.concatenate([r, c]))
    local = np.full(len(labels), -1, dtype=np.int64)
    local[sub_nodes] = np.arange(len(sub_nodes))
    sub = sp.csr_matrix((w, (local[r], local[c])), shape=(len(sub_nodes),) * 2)
    seeds = sub_nodes[~todo[sub_nodes] & (labels[sub_nodes] > 0)]
    if len(seeds) == 0:
        return labels, todo.copy()
    _, _, src = dijkstra(sub, directed=False, indices=local[seeds], min_only=True, return_predecessors=True)
    reached = src >= 0
    nodes = sub_nodes[reached]
    fill_nodes = todo[nodes]
    labels[nodes[fill_nodes]] = labels[sub_nodes[src[reached][fill_nodes]]]
    unreached = todo.copy()
    unreached[nodes[fill_nodes]] = False
    return labels, unreached


def _islands(graph: sp.csr_matrix, rows: np.ndarray, labels: np.ndarray, min_size: int) -> tuple[np.ndarray, int]:
    """Mask of vertices in small same-label islands (not the largest of their label)."""
    g = graph.copy()
    g.data = (labels[rows] == labels[graph.indices]).astype(np.float64)
    g.eliminate_zeros()
    ncomp, comp = connected_components(g, directed=False)
    sizes = np.bincount(comp, minlength=ncomp)
    comp_label = np.zeros(ncomp, dtype=np.int64)
    comp_label[comp] = labels
    # the largest component of each label survives whatever its size
    order = np.lexsort((-sizes, comp_label))
    first = np.ones(ncomp, dtype=bool)
    first[1:] = comp_label[order[1:]] != comp_label[order[:-1]]
    largest = np.zeros(ncomp, dtype=bool)
    largest[order[first]] = True
    # isolated vertices have no neighbour to take a label from: never islands
    has_edge = np.zeros(ncomp, dtype=bool)
    has_edge[comp[np.diff(graph.indptr) > 0]] = True
    small = (sizes < min_size) & ~largest & (comp_label > 0) & has_edge
    return small[comp], int(small.sum())


def nearest_labels(
    source_points: np.ndarray,
    source_labels: np.ndarray,
    target_points: np.ndarray,
    tree: cKDTree | None = None,
    *,
    eps: float = 0.0,
) -> np.ndarray:
    """Plain FNN: each target point takes the label of its nearest labelled source point.

    Parameters
    ----------
    source_points : (s, 3) float
    source_labels : (s,) int
    target_points : (n, 3) float
    eps : float
        Approximate search: the neighbour found is within (1 + eps) times the nearest
        distance. Used for the unregistered stage, whose far-apart clouds make exact
        KD-tree queries slow.

    Returns
    -------
    (n,) int32
    """
    keep = source_labels > 0
    pts = source_points[keep] if not keep.all() else source_points
    labs = source_labels[keep] if not keep.all() else source_labels
    if tree is None:
        tree = cKDTree(pts)
    _, idx = tree.query(target_points, eps=eps, workers=kdtree_workers(len(target_points)))
    return np.asarray(labs[idx], dtype=np.int32)


def donor_query(source_points, source_labels, target_points) -> tuple[np.ndarray, np.ndarray]:
    """The nearest labelled source point of every target point, for sharing one search
    between :func:`label_coverage` and :func:`transfer_labels` (their ``nearest=``).

    Returns
    -------
    dist : (n,) float64
        Distance to the nearest source point with label > 0.
    donor : (n,) int64
        Its index into ``source_points`` (not into the labelled subset).
    """
    lab = np.asarray(source_labels)
    donors = np.flatnonzero(lab > 0)
    tgt = np.asarray(target_points, dtype=np.float64)
    if not len(donors) or not len(tgt):
        return np.full(len(tgt), np.inf), np.zeros(len(tgt), dtype=np.int64)
    d, j = cKDTree(np.asarray(source_points, dtype=np.float64)[donors]).query(tgt, workers=kdtree_workers(len(tgt)))
    return d, donors[j]


def label_coverage(
    atlas_points,
    atlas_labels,
    atlas_normals,
    patient_points,
    patient_faces,
    patient_normals,
    *,
    params: AbsentParams = AbsentParams(),
    atlas_faces=None,
    nearest=None,
    patient_areas=None,
) -> dict[int, float]:
    """Per atlas label, how much of it the patient has: claimed patient area / label area.

    Each patient vertex claims the label of its nearest labelled warped-atlas vertex when
    that vertex is within the robust cutoff (``median + params.mad_factor * 1.4826 * MAD``
    of those distances) and their normals agree (cosine > ``params.normal_agreement``).
    A label's coverage is the patient area (one third of the faces around each claiming
    vertex) over the label's area on the warped atlas, so it does not depend on the two
    meshes' vertex densities. A structure missing from the patient claims almost nothing
    (the lower teeth of a cranium face the upper teeth, their normals opposed).

    Parameters
    ----------
    atlas_points : (s, 3) float
        Warped atlas vertices.
    atlas_labels : (s,) int
    atlas_normals, patient_normals : (s, 3), (n, 3) float
        Outward unit vertex normals.
    patient_points : (n, 3) float
    patient_faces : (m, 3) int
    atlas_faces : (f, 3) int, optional
        For the atlas areas (else every atlas vertex weighs the patient's mean area).
    nearest : (dist (n,), donor (n,)), optional
        :func:`donor_query` of these points, if already done.
    patient_areas : (n,) float, optional
        :func:`~atlasseg.core.graph.vertex_areas` of the patient, if already computed.

    Returns
    -------
    {label id: coverage >= 0} for every label > 0 of the atlas (about 1 when all there).
    """
    pts = np.asarray(atlas_points, dtype=np.float64)
    lab = np.asarray(atlas_labels)
    tgt = np.asarray(patient_points, dtype=np.float64)
    donors = np.flatnonzero(lab > 0)
    if not len(donors) or not len(tgt):
        return {}
    if nearest is None:
        nearest = donor_query(pts, lab, tgt)
    d, dj = nearest
    j = np.searchsorted(donors, dj)  # the donor's rank among the labelled vertices
    dots = np.einsum("ij,ij->i", np.asarray(patient_normals), np.asarray(atlas_normals)[dj])
    if np.median(dots) < 0:
        dots = -dots  # one of the two meshes is oriented inward
    ok = dots > params.normal_agreement
    cut = robust_cutoff(d[ok], params.mad_factor) if ok.any() else 0.0
    claim = ok & (d <= cut)
    p_area = vertex_areas(tgt, patient_faces) if patient_areas is None else np.asarray(patient_areas)
    a_area = vertex_areas(pts, atlas_faces) if atlas_faces is not None else np.full(len(pts), p_area.mean())
    size = int(lab.max()) + 1
    claimed = np.bincount(lab[donors[j[claim]]], weights=p_area[claim], minlength=size)
    total = np.bincount(lab[donors], weights=a_area[donors], minlength=size)
    return {int(i): float(claimed[i] / total[i]) if total[i] > 0 else 0.0 for i in np.unique(lab[donors])}


def absent_labels(coverage: dict[int, float], params: AbsentParams = AbsentParams(), groups=()) -> tuple[int, ...]:
    """The labels whose coverage (:func:`label_coverage`) is below ``params.min_coverage``,
    closed under the atlas's structure ``groups`` (:func:`atlasseg.core.labels.groups.close_absent`:
    no mandible, no lower teeth), in id order; none when ``params.enabled`` is false. A
    label never goes absent when all would."""
    from atlasseg.core.labels.groups import close_absent

    if not params.enabled:
        return ()
    gone = close_absent((i for i, c in coverage.items() if c < params.min_coverage), groups)
    return gone if len(set(coverage) - set(gone)) else ()


def _check_transfer_inputs(source_points, source_labels, target_points, target_faces):
    src = np.asarray(source_points, dtype=np.float64)
    lab = np.asarray(source_labels)
    tgt = np.asarray(target_points, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3:
        raise MeshValidationError(f"source points must be (s, 3), got {src.shape}")
    if lab.shape != (len(src),):
        raise MeshValidationError(f"source labels must have one value per source point ({len(src)}), got {lab.shape}")
    if tgt.ndim != 2 or tgt.shape[1] != 3:
        raise MeshValidationError(f"target points must be (n, 3), got {tgt.shape}")
    faces = check_faces(target_faces, len(tgt), "target faces", error=MeshValidationError)
    return src, lab, tgt, faces


def _vote(tree: cKDTree, donor_labels: np.ndarray, tgt: np.ndarray, k: int):
    """Step 1: (labels (n,), vote share (n,), donor distances (n, k), donor indices (n, k))."""
    n = len(tgt)
    dist, idx = tree.query(tgt, k=k, workers=kdtree_workers(n))
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
    cand = donor_labels[idx]  # (n, k)
    if k == 1:
        return cand[:, 0].copy(), np.ones(n), dist, idx
    scale = max(float(np.median(dist[:, 0])), 1e-12)
    w = 1.0 / (dist + 1e-3 * scale)
    # score of each candidate label = total weight of the donors carrying it
    score = np.empty_like(w)
    for j in range(k):
        score[:, j] = np.where(cand == cand[:, j : j + 1], w, 0.0).sum(axis=1)
    best = np.argmax(score, axis=1)
    rows = np.arange(n)
    return cand[rows, best], score[rows, best] / w.sum(axis=1), dist, idx


def _auto_cutoff(d0: np.ndarray, tgt: np.ndarray, faces: np.ndarray, p: TransferParams) -> float:
    """Step 2's distance cutoff (module docstring)."""
    if p.max_distance is not None:
        return float(p.max_distance)
    edge = p.cutoff.edge_factor * median_edge_length(tgt, faces) if faces.size else 0.0
    return max(edge, robust_cutoff(d0, p.cutoff.mad_factor), 1e-12)


def _inner(
    offset: np.ndarray,
    donor_normals: np.ndarray,
    beyond: np.ndarray,
    tgt: np.ndarray,
    p: InnerParams,
) -> np.ndarray:
    """(n,) mask of the inner-surface vertices among ``beyond``.

    ``offset`` (n, 3) is patient vertex minus its donor; a vertex is inner when it lies
    behind the donor's surface (negative offset along the donor's outward normal), at
    most ``p.max_depth`` times the patient's RMS radius deep."""
    along = np.einsum("ij,ij->i", offset, donor_normals)
    centred = tgt - tgt.mean(axis=0)
    depth = p.max_depth * float(np.sqrt(np.mean(np.einsum("ij,ij->i", centred, centred))))
    return beyond & (along < 0) & (-along <= depth)


def _cleanup(graph, tgt, faces, labels, uncertain, p: TransferParams):
    """Steps 3-4: fill uncertain vertices and relabel small islands (geodesically).

    Returns (labels, n_filled, n_islands)."""
    n = len(labels)
    rows = np.repeat(np.arange(n, dtype=np.int32), np.diff(graph.indptr))
    edges = (rows, graph.indices)
    n_filled = n_islands = 0
    if p.fill and uncertain.any():
        # a component with no confident vertex keeps its nearest-donor label
        labels, unreached = _geodesic_fill(edges, tgt, labels, uncertain)
        n_filled += int((uncertain & ~unreached).sum())
    elif not p.fill:
        labels = labels.copy()
        labels[uncertain] = 0
    min_size = int(p.min_island_size)
    if min_size == 0:
        min_size = max(10, n // 2000)
    if min_size > 0 and faces.size:
        small, n_islands = _islands(graph, rows, labels, min_size)
        if n_islands:
            labels, unreached = _geodesic_fill(edges, tgt, labels, small)
            n_filled += int((small & ~unreached).sum())
    return labels, n_filled, n_islands


def _empty_result(n: int) -> TransferResult:
    return TransferResult(
        labels=np.zeros(n, dtype=np.int32),
        confidence=np.zeros(n, dtype=np.float32),
        distance=np.full(n, np.inf, dtype=np.float32),
        n_uncertain=n,
        n_filled=0,
        n_islands_removed=0,
        cutoff=0.0,
        n_unlabelled=n,
        nearest=np.zeros(n, dtype=np.int32),
    )


def patient_graph(faces, n: int) -> sp.csr_matrix:
    """(n, n) CSR vertex adjacency of the patient's ``faces`` (m, 3), the graph of the
    transfer's fill, islands and agreement (empty without faces)."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    return adjacency(faces, n) if faces.size else sp.csr_matrix((n, n))


def transfer_labels(
    source_points,
    source_labels,
    target_points,
    target_faces,
    *,
    params: TransferParams = TransferParams(),
    source_normals=None,
    exclude=(),
    nearest=None,
    graph=None,
) -> TransferResult:
    """Transfer per-vertex labels from the warped atlas onto the patient mesh.

    Parameters
    ----------
    source_points : (s, 3) float
        Warped atlas vertices.
    source_labels : (s,) int
        Their labels; 0 = unlabelled (never a donor).
    target_points : (n, 3) float
        Patient vertices.
    target_faces : (m, 3) int
        Patient triangles (the graph for fill and islands).
    params : TransferParams
    source_normals : (s, 3) float, optional
        Outward unit normals of the warped atlas; enable the inner-surface rule.
    exclude : iterable of int
        Atlas label ids that are no donors (absent or excluded labels).
    nearest : (dist (n,), donor (n,)), optional
        :func:`donor_query` of these points (every label > 0 a donor), if already done;
        used when it is the search step 1 needs (``k=1``, nothing excluded).
    graph : (n, n) scipy.sparse.csr_matrix, optional
        :func:`~atlasseg.core.graph.adjacency` of ``target_faces``, if already made (it
        depends on the patient only: the pipeline makes it while the registration runs).

    Returns
    -------
    TransferResult
    """
    src, lab, tgt, faces = _check_transfer_inputs(source_points, source_labels, target_points, target_faces)
    p = params
    n = len(tgt)
    donors = np.flatnonzero((lab > 0) & ~np.isin(lab, np.asarray(list(exclude), dtype=np.int64)))
    if len(donors) == 0 or n == 0:
        return _empty_result(n)
    graph = _checked_graph(graph, faces, n)
    labels, share, dist, idx = _first_vote(src, lab, tgt, donors, min(int(p.k), len(donors)), nearest)
    nearest_labels_ = labels.astype(np.int32)
    d0 = dist[:, 0]
    if nearest is None and len(donors) < np.count_nonzero(lab > 0):
        nearest = donor_query(src, lab, tgt)  # not skull: far from every labelled vertex
    other = not_skull_mask(
        d0 if nearest is None else np.asarray(nearest[0]),
        tgt,
        faces,
        params=p.not_skull,
        graph=graph,
    ).mask
    cutoff = _auto_cutoff(d0[~other] if other.any() else d0, tgt, faces, p)
    uncertain = (d0 > cutoff) & ~other
    n_inner = 0
    if source_normals is not None and p.inner.enabled and uncertain.any():
        nrm = np.asarray(source_normals, dtype=np.float64)[donors[idx[:, 0]]]
        inner = _inner(tgt - src[donors[idx[:, 0]]], nrm, uncertain, tgt, p.inner)
        n_inner = int(inner.sum())
        uncertain &= ~inner
    n_uncertain = int(uncertain.sum())
    if other.any():
        labels = np.where(other, OTHER, labels)
    n_filled = n_islands = 0
    if p.cleanup:
        labels, n_filled, n_islands = _cleanup(graph, tgt, faces, labels, uncertain, p)
    residual = fit_residual(tgt, src, donors[idx[:, 0]], source_normals, d0)
    confidence = label_confidence(
        graph, src[donors], lab[donors], tgt, labels, share, residual, other, params=p.confidence
    )
    labels = labels.astype(np.int32)
    return TransferResult(
        labels=labels,
        confidence=confidence.astype(np.float32),
        distance=d0.astype(np.float32),
        n_uncertain=n_uncertain,
        n_filled=n_filled,
        n_islands_removed=n_islands,
        cutoff=float(cutoff),
        n_unlabelled=int(np.count_nonzero((labels == 0) & ~other)),
        n_inner=n_inner,
        nearest=nearest_labels_,
        other=other,
    )


def _checked_graph(graph, faces: np.ndarray, n: int) -> sp.csr_matrix:
    """The patient's vertex graph: ``graph`` checked against ``n``, or made from ``faces``."""
    if graph is None:
        return patient_graph(faces, n)
    if graph.shape != (n, n):
        raise MeshValidationError(
            f"the given vertex graph is {graph.shape[0]}x{graph.shape[1]}, the patient has {n} vertices"
        )
    return graph


def _first_vote(src, lab, tgt, donors, k: int, nearest):
    """Step 1 on the ``donors`` (indices into ``src``): (labels (n,), vote share (n,), donor
    distances (n, k), donor ranks (n, k)); reuses ``nearest`` (:func:`donor_query`) when it
    is the same search (``k=1``, every labelled vertex a donor)."""
    if nearest is not None and k == 1 and len(donors) == np.count_nonzero(lab > 0):
        d_n, j_n = nearest
        idx = np.searchsorted(donors, j_n)[:, None]
        return lab[j_n].astype(np.int32), np.ones(len(tgt)), np.asarray(d_n)[:, None], idx
    return _vote(cKDTree(src[donors]), lab[donors].astype(np.int32), tgt, k)

"""Label transfer from the warped atlas to the patient: nearest neighbour ("FNN"), cleanup.

Steps of :func:`transfer_labels`
--------------------------------
1. **Vote.** Each patient vertex takes the label of its nearest labelled atlas vertex (the
   paper's FNN, ``k=1``) or the inverse-distance weighted vote of its ``k`` nearest
   (``k>1``). Atlas vertices with label 0 are never donors.
2. **Uncertain.** A vertex farther than the cutoff from every donor is *uncertain* (the
   atlas has nothing there: a part the atlas lacks, or a poor warp). ``max_distance=None``
   picks the cutoff automatically as
   ``max(4 * median edge length of the patient, median(d) + 5 * 1.4826 * MAD(d))`` over
   the donor distances ``d``, i.e. well beyond both the mesh resolution and the typical
   registration residual.
3. **Fill** (``fill=True``). Uncertain vertices take the label of the geodesically closest
   confident vertex: a multi-source Dijkstra over the patient's edge graph. A connected
   component with no confident vertex keeps its nearest-donor label, so no vertex is left 0.
4. **Islands** (``min_island_size``). Connected same-label patches smaller than the
   threshold are relabelled from their surroundings (the same geodesic fill), except the
   largest patch of each label, which is always kept so a label never disappears.
   ``0`` = automatic: ``max(10, n // 2000)`` vertices (0.05 % of the patient); ``<0`` = off.
5. **Confidence** in [0, 1]: ``(1 - d / cutoff)`` clipped to [0, 1] (0 for uncertain and
   filled vertices) times the neighbourhood agreement: the vote share of the winning label
   among the ``k`` donors (1 when ``k=1``) times the fraction of the vertex's mesh
   neighbours that carry the same final label.

``cleanup=False`` is the paper's plain FNN: step 1 only; nothing is changed, but uncertain
vertices are still counted in ``n_uncertain``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from atlasseg.core.errors import MeshValidationError


@dataclass(frozen=True)
class TransferParams:
    """Options of the label transfer (see the module docstring for each step).

    Attributes
    ----------
    k : int
        1 = the paper's FNN; >1 = inverse-distance weighted k-NN vote.
    max_distance : float or None
        Donor distance beyond which a vertex is uncertain (target units); None = automatic.
    fill : bool
        Fill uncertain vertices by geodesic propagation over the patient mesh.
    min_island_size : int
        Same-label islands smaller than this are relabelled; 0 = auto, < 0 = off.
    cleanup : bool
        False = plain FNN (no fill, no island removal); counts are still reported.
    """

    k: int = 1
    max_distance: float | None = None
    fill: bool = True
    min_island_size: int = 0
    cleanup: bool = True

    def __post_init__(self) -> None:
        if int(self.k) < 1:
            raise MeshValidationError(f"transfer k must be >= 1, got {self.k}")
        if self.max_distance is not None and not self.max_distance > 0:
            raise MeshValidationError(f"transfer max_distance must be > 0, got {self.max_distance}")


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
        Vertices beyond the cutoff (before filling).
    n_filled : int
        Vertices labelled by propagation (uncertain ones, plus island vertices).
    n_islands_removed : int
        Same-label islands relabelled.
    cutoff : float
        The distance cutoff used.
    """

    labels: np.ndarray
    confidence: np.ndarray
    distance: np.ndarray
    n_uncertain: int
    n_filled: int
    n_islands_removed: int
    cutoff: float = 0.0
    n_unlabelled: int = 0

    def __repr__(self) -> str:
        return (
            f"TransferResult(n={len(self.labels)}, uncertain={self.n_uncertain}, "
            f"filled={self.n_filled}, islands_removed={self.n_islands_removed}, "
            f"unlabelled={self.n_unlabelled})"
        )

    def to_dict(self) -> dict:
        """JSON-ready summary (no per-vertex arrays)."""
        ids, counts = np.unique(self.labels, return_counts=True)
        return {
            "n_vertices": int(len(self.labels)),
            "n_uncertain": int(self.n_uncertain),
            "n_filled": int(self.n_filled),
            "n_islands_removed": int(self.n_islands_removed),
            "n_unlabelled": int(self.n_unlabelled),
            "cutoff": float(self.cutoff),
            "mean_confidence": float(self.confidence.mean()) if len(self.confidence) else 0.0,
            "label_counts": {int(i): int(c) for i, c in zip(ids, counts)},
        }


def _edge_graph(faces: np.ndarray, n: int) -> sp.csr_matrix:
    """Vertex graph from the three half-edges of every triangle (unit weights).

    On a consistently oriented closed surface every edge appears once in each direction,
    so this is the symmetric adjacency; elsewhere a boundary edge may appear in one
    direction only, which is harmless because every graph search here runs with
    ``directed=False``. Built without ``np.unique`` (slow at 650k vertices).
    """
    f = faces
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2]]).astype(np.int32)
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0]]).astype(np.int32)
    g = sp.csr_matrix((np.ones(len(rows), dtype=np.float64), (rows, cols)), shape=(n, n))
    g.sum_duplicates()
    g.data[:] = 1.0
    return g


def _median_edge(points: np.ndarray, faces: np.ndarray, rng_size: int = 200000) -> float:
    f = faces[:: max(1, len(faces) // rng_size)]
    e = np.linalg.norm(points[f[:, 0]] - points[f[:, 1]], axis=1)
    return float(np.median(e)) if len(e) else 0.0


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
    _, _, src = dijkstra(
        sub, directed=False, indices=local[seeds], min_only=True, return_predecessors=True
    )
    reached = src >= 0
    nodes = sub_nodes[reached]
    fill_nodes = todo[nodes]
    labels[nodes[fill_nodes]] = labels[sub_nodes[src[reached][fill_nodes]]]
    unreached = todo.copy()
    unreached[nodes[fill_nodes]] = False
    return labels, unreached


def _islands(
    graph: sp.csr_matrix, rows: np.ndarray, labels: np.ndarray, min_size: int
) -> tuple[np.ndarray, int]:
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


def transfer_labels(
    source_points,
    source_labels,
    target_points,
    target_faces,
    *,
    params: TransferParams = TransferParams(),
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

    Returns
    -------
    TransferResult
    """
    src = np.asarray(source_points, dtype=np.float64)
    lab = np.asarray(source_labels)
    tgt = np.asarray(target_points, dtype=np.float64)
    faces = np.asarray(target_faces)
    if src.ndim != 2 or src.shape[1] != 3:
        raise MeshValidationError(f"source points must be (s, 3), got {src.shape}")
    if lab.shape != (len(src),):
        raise MeshValidationError(
            f"source labels must have one value per source point ({len(src)}), got {lab.shape}"
        )
    if tgt.ndim != 2 or tgt.shape[1] != 3:
        raise MeshValidationError(f"target points must be (n, 3), got {tgt.shape}")
    n = len(tgt)
    if faces.size and (faces.ndim != 2 or faces.shape[1] != 3):
        raise MeshValidationError(f"target faces must be (m, 3), got {faces.shape}")
    faces = faces.reshape(-1, 3).astype(np.int64, copy=False)
    if faces.size and (faces.min() < 0 or faces.max() >= n):
        raise MeshValidationError("target faces index outside the target points")
    p = params

    donors = np.flatnonzero(lab > 0)
    if len(donors) == 0 or n == 0:
        return TransferResult(
            labels=np.zeros(n, dtype=np.int32),
            confidence=np.zeros(n, dtype=np.float32),
            distance=np.full(n, np.inf, dtype=np.float32),
            n_uncertain=n, n_filled=0, n_islands_removed=0, cutoff=0.0, n_unlabelled=n,
        )
    d_lab = lab[donors].astype(np.int32)
    tree = cKDTree(src[donors])
    k = min(int(p.k), len(donors))
    dist, idx = tree.query(tgt, k=k, workers=-1)
    if k == 1:
        dist = dist[:, None]
        idx = idx[:, None]
    cand = d_lab[idx]  # (n, k)
    if k == 1:
        labels = cand[:, 0].copy()
        share = np.ones(n)
    else:
        scale = max(float(np.median(dist[:, 0])), 1e-12)
        w = 1.0 / (dist + 1e-3 * scale)
        # score of each candidate label = total weight of the donors carrying it
        score = np.empty_like(w)
        for j in range(k):
            score[:, j] = np.where(cand == cand[:, j : j + 1], w, 0.0).sum(axis=1)
        best = np.argmax(score, axis=1)
        labels = cand[np.arange(n), best]
        share = score[np.arange(n), best] / w.sum(axis=1)
    d0 = dist[:, 0]

    if p.max_distance is not None:
        cutoff = float(p.max_distance)
    else:
        med = float(np.median(d0))
        mad = float(np.median(np.abs(d0 - med)))
        cutoff = max(4.0 * _median_edge(tgt, faces) if faces.size else 0.0, med + 5 * 1.4826 * mad)
        cutoff = max(cutoff, 1e-12)
    uncertain = d0 > cutoff
    n_uncertain = int(uncertain.sum())
    dist_score = np.clip(1.0 - d0 / cutoff, 0.0, 1.0)

    n_filled = 0
    n_islands = 0
    graph = _edge_graph(faces, n) if faces.size else sp.csr_matrix((n, n))
    rows = np.repeat(np.arange(n, dtype=np.int32), np.diff(graph.indptr))
    edges = (rows, graph.indices)
    if p.cleanup:
        if p.fill and n_uncertain:
            filled, unreached = _geodesic_fill(edges, tgt, labels, uncertain)
            # a component with no confident vertex keeps its nearest-donor label
            labels = filled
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
                dist_score[small & ~unreached] = 0.0
        dist_score[uncertain] = 0.0

    # neighbourhood agreement on the mesh: fraction of neighbours with the same label
    if graph.nnz:
        same = (labels[rows] == labels[graph.indices]).astype(np.float64)
        deg = np.diff(graph.indptr).astype(np.float64)
        agree = np.bincount(rows, weights=same, minlength=n) / np.maximum(deg, 1.0)
        agree[deg == 0] = 1.0
    else:
        agree = np.ones(n)
    confidence = np.clip(dist_score * share * agree, 0.0, 1.0).astype(np.float32)
    labels = labels.astype(np.int32)
    return TransferResult(
        labels=labels,
        confidence=confidence,
        distance=d0.astype(np.float32),
        n_uncertain=n_uncertain,
        n_filled=n_filled,
        n_islands_removed=n_islands,
        cutoff=float(cutoff),
        n_unlabelled=int(np.count_nonzero(labels == 0)),
    )

"""The confidence of transferred labels and its *uncertain* flag: "likely wrong".

:func:`label_confidence` is step 5 of :func:`atlasseg.core.labels.transfer.transfer_labels`.
A patient vertex's confidence in [0, 1] is the product of

* the vote share of its label among the donors (1 for the paper's nearest neighbour);
* the **agreement**: the fraction of its mesh neighbours with the same final label;
* the **label margin**: how far, *along the surface*, the nearest atlas vertex of another
  label lies past the nearest atlas vertex of its own. With ``a`` and ``b`` the distances to
  those two it is ``sqrt(b^2 - a^2)``: the offset along the surface when both lie on it and
  the vertex sits ``a`` off it. It is taken over a scale made from the fit itself,
  ``confidence.margin_factor`` (0.8) x the atlas's vertex spacing on the patient (the median
  distance between neighbouring donors: the finest a label boundary is drawn) plus
  ``confidence.noise_factor`` (2) x the fit's noise (:func:`fit_residual`'s median change
  from a vertex to its mesh neighbours' mean), and clipped to [0, 1]. A vertex whose label is
  not its nearest donor's (filled or relabelled by the cleanup) has margin 0.

Confidence below ``confidence.flag_below`` (0.3) is the *uncertain* flag. The distance from
the warped atlas is no term: where a real patient's anatomy differs from the atlas it lies
off the warped atlas smoothly, its labels are right and it is not flagged (the plain gap
``b - a`` shrinks as ``a`` grows and did flag it). Scatter of the patient about the atlas
from one vertex to the next moves the nearest donor along the surface, and widens the band.
The scale follows the atlas and the fit, not the units or the patient's mesh density.

Figures (validation cases of :mod:`atlasseg.core.runs.validate` with known truth, and the
bundled sample patient, a right fit of a real skull) are in
:class:`~atlasseg.core.labels.transfer_params.ConfidenceParams`.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from atlasseg.core.labels.transfer_params import ConfidenceParams
from atlasseg.core.threads import kdtree_workers


def label_confidence(
    graph,
    donor_points,
    donor_labels,
    target_points,
    labels,
    share,
    residual,
    other,
    *,
    params: ConfidenceParams = ConfidenceParams(),
) -> np.ndarray:
    """Per-vertex confidence of the transferred labels (module docstring).

    Parameters
    ----------
    graph : (n, n) scipy.sparse.csr_matrix
        The patient's vertex adjacency (:func:`atlasseg.core.labels.transfer.patient_graph`).
    donor_points : (s, 3) float
        The warped atlas vertices that give labels.
    donor_labels : (s,) int
    target_points : (n, 3) float
        Patient vertices.
    labels : (n,) int
        Their final labels.
    share : (n,) float
        The vote share of the winning label among the donors (1 for plain FNN).
    residual : (n,) float
        :func:`fit_residual`.
    other : (n,) bool
        The not-skull class: confidence 1 (far from all of the atlas: certain).
    params : ConfidenceParams

    Returns
    -------
    (n,) float in [0, 1]; below ``params.flag_below`` is the *uncertain* flag.
    """
    tgt = np.asarray(target_points, dtype=np.float64)
    if params.margin_factor == 0:
        margin = np.ones(len(tgt))
    else:
        tree = cKDTree(donor_points)
        scale = params.margin_factor * _spacing(tree, donor_points)
        scale += params.noise_factor * _roughness(graph, residual, other)
        margin = _margin_score(tree, donor_labels, tgt, labels, scale, params.neighbours)
    confidence = share * _agreement(graph, labels) * margin
    return np.where(other, 1.0, np.clip(confidence, 0.0, 1.0))


def fit_residual(tgt, src, nearest, source_normals, d0) -> np.ndarray:
    """(n,) each patient vertex's signed offset from its nearest donor along that donor's
    outward normal, or the donor distance ``d0`` (n,) without normals.

    ``tgt`` (n, 3) patient vertices, ``src`` (s, 3) the warped atlas, ``nearest`` (n,) the
    index into ``src`` of each vertex's nearest donor, ``source_normals`` (s, 3) or None."""
    if source_normals is None:
        return np.asarray(d0, dtype=np.float64)
    normals = np.asarray(source_normals, dtype=np.float64)[nearest]
    return np.einsum("ij,ij->i", tgt - src[nearest], normals)


def _spacing(tree: cKDTree, points: np.ndarray) -> float:
    """The median distance from each of ``points`` (the donors, in the tree) to its nearest
    other one: the atlas's vertex spacing on the patient, the finest a label boundary is drawn."""
    if len(points) < 2:
        return 0.0
    d, _ = tree.query(points, k=2, workers=kdtree_workers(len(points)))
    return float(np.median(d[:, 1]))


def _roughness(graph, residual: np.ndarray, other: np.ndarray) -> float:
    """The fit's noise: the median over the skull vertices of how much the ``residual`` (n,)
    of a vertex differs from the mean of its mesh neighbours'. Scatter of the patient about
    the warped atlas from one vertex to the next moves the nearest donor along the surface;
    a smooth shape difference (real anatomy unlike the atlas) does not, and is left out. 0
    without faces."""
    deg = np.diff(graph.indptr)
    use = (deg > 0) & ~other
    if not use.any():
        return 0.0
    rows = np.repeat(np.arange(len(residual)), deg)
    mean = np.bincount(rows, weights=residual[graph.indices], minlength=len(residual)) / np.maximum(deg, 1)
    return float(np.median(np.abs(residual - mean)[use]))


def _margin_score(tree: cKDTree, donor_labels, tgt, labels, scale: float, neighbours: int) -> np.ndarray:
    """(n,) in [0, 1]: the distance along the surface from a vertex to the nearest donor of
    another label, past the nearest donor of its own, over ``scale``. With ``a`` and ``b`` the
    distances to those two donors it is ``sqrt(b^2 - a^2)``: the offset along the surface when
    both donors lie on it and the vertex sits ``a`` off it, so a vertex far off the warped
    atlas (real anatomy that differs from it) is not taken for one at a label boundary. 0 when
    its own label is not among the ``neighbours`` nearest donors or is farther than another
    (a filled or relabelled vertex), 1 when no other label is among them."""
    k = min(int(neighbours), tree.n)
    dist, idx = tree.query(tgt, k=k, workers=kdtree_workers(len(tgt)))
    dist, idx = dist.reshape(len(tgt), k), idx.reshape(len(tgt), k)
    same = donor_labels[idx] == labels[:, None]
    own = np.where(same, dist, np.inf).min(axis=1)
    another = np.where(~same, dist, np.inf).min(axis=1)
    with np.errstate(invalid="ignore"):
        along = np.sqrt(np.maximum(another**2 - own**2, 0.0))
    along = np.where(np.isnan(along), 0.0, along)  # inf - inf: neither side found
    return np.clip(along / max(scale, 1e-12), 0.0, 1.0)


def _agreement(graph, labels: np.ndarray) -> np.ndarray:
    """(n,) fraction of each vertex's mesh neighbours with its label (1 if it has none)."""
    n = len(labels)
    if not graph.nnz:
        return np.ones(n)
    rows = np.repeat(np.arange(n, dtype=np.int32), np.diff(graph.indptr))
    same = (labels[rows] == labels[graph.indices]).astype(np.float64)
    deg = np.diff(graph.indptr).astype(np.float64)
    agree = np.bincount(rows, weights=same, minlength=n) / np.maximum(deg, 1.0)
    agree[deg == 0] = 1.0
    return agree

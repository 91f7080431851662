"""Segmentation accuracy: vertex accuracy, per-label Dice and mean boundary error."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from atlasseg.core.errors import AtlassegError
from atlasseg.core.graph import edges, vertex_areas
from atlasseg.core.mesh import LabelledMesh, LabelTable


@dataclass(frozen=True)
class Evaluation:
    """Agreement of a predicted labelling with the truth on the same vertices.

    Attributes
    ----------
    accuracy : float
        Fraction of vertices with the true label (area-weighted if ``area_weighted``).
    dice : dict of label id -> float
        2|P∩T| / (|P|+|T|) per label present in either.
    mean_dice : float
        Mean of ``dice`` over the labels present in the truth.
    boundary_error : float
        Mean symmetric distance between the predicted and true label boundaries (the
        midpoints of label-changing edges), in mesh units; 0 when neither has a boundary.
    n_wrong : int
    wrong : (n,) bool
    """

    accuracy: float
    dice: dict[int, float]
    mean_dice: float
    boundary_error: float
    n_wrong: int
    wrong: np.ndarray = field(repr=False)
    names: dict[int, str] = field(default_factory=dict, repr=False)

    def to_dict(self) -> dict:
        return {
            "accuracy": round(self.accuracy, 6),
            "mean_dice": round(self.mean_dice, 6),
            "boundary_error": round(self.boundary_error, 6),
            "n_wrong": self.n_wrong,
            "dice": {str(k): round(v, 6) for k, v in sorted(self.dice.items())},
            "names": {str(k): v for k, v in sorted(self.names.items())},
        }


def boundary_vertices(faces: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(n,) bool: vertices with at least one neighbour of a different label."""
    e = edges(faces)
    diff = labels[e[:, 0]] != labels[e[:, 1]]
    out = np.zeros(len(labels), dtype=bool)
    out[e[diff, 0]] = True
    out[e[diff, 1]] = True
    return out


def boundary_points(points: np.ndarray, faces: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(b, 3) midpoints of the edges whose two vertices carry different labels."""
    e = edges(faces)
    e = e[labels[e[:, 0]] != labels[e[:, 1]]]
    return 0.5 * (points[e[:, 0]] + points[e[:, 1]])


def evaluate_labels(
    points: np.ndarray,
    faces: np.ndarray,
    predicted: np.ndarray,
    truth: np.ndarray,
    *,
    table: LabelTable | None = None,
    area_weighted: bool = False,
) -> Evaluation:
    """Compare two labellings of the same mesh.

    Parameters
    ----------
    points : (n, 3) float
    faces : (m, 3) int
    predicted, truth : (n,) int
    """
    predicted = np.asarray(predicted)
    truth = np.asarray(truth)
    if predicted.shape != truth.shape or predicted.shape[0] != len(points):
        raise AtlassegError(
            f"predicted and true labels must cover the same {len(points)} vertices "
            f"(got {predicted.shape[0]} and {truth.shape[0]})"
        )
    wrong = predicted != truth
    weights = vertex_areas(points, faces) if area_weighted else np.ones(len(points))
    accuracy = 1.0 - float(weights[wrong].sum() / max(weights.sum(), 1e-300))
    dice = {}
    for lid in np.union1d(np.unique(predicted), np.unique(truth)):
        if lid == 0:
            continue
        p = predicted == lid
        t = truth == lid
        denom = p.sum() + t.sum()
        dice[int(lid)] = float(2.0 * np.count_nonzero(p & t) / denom) if denom else 1.0
    truth_ids = [int(i) for i in np.unique(truth) if i != 0]
    mean_dice = float(np.mean([dice[i] for i in truth_ids])) if truth_ids else float("nan")
    bp = boundary_points(points, faces, predicted)
    bt = boundary_points(points, faces, truth)
    if len(bp) and len(bt):
        d1, _ = cKDTree(bt).query(bp, workers=-1)
        d2, _ = cKDTree(bp).query(bt, workers=-1)
        boundary_error = float(0.5 * (d1.mean() + d2.mean()))
    elif len(bp) or len(bt):
        boundary_error = float("inf")
    else:
        boundary_error = 0.0
    names = {i: (table.name_of(i) if table is not None else f"label {i}") for i in dice}
    return Evaluation(accuracy, dice, mean_dice, boundary_error, int(wrong.sum()), wrong, names)


def evaluate_meshes(predicted: LabelledMesh, truth: LabelledMesh) -> Evaluation:
    """Compare two labelled meshes. Same vertex count: vertex by vertex. Otherwise each
    predicted vertex is compared with the label of the nearest truth vertex."""
    if not truth.has_labels:
        raise AtlassegError("the truth mesh has no 'label' array")
    pred_labels, truth_labels = predicted.labels, truth.labels
    assert pred_labels is not None and truth_labels is not None  # a LabelledMesh always holds labels
    if predicted.n_points != truth.n_points:
        _, idx = cKDTree(truth.points).query(predicted.points, workers=-1)
        truth_labels = truth_labels[idx]
    return evaluate_labels(
        predicted.points,
        predicted.faces,
        pred_labels,
        truth_labels,
        table=truth.table if len(truth.table) else predicted.table,
    )


def format_evaluation(ev: Evaluation) -> str:
    """A readable table of an evaluation."""
    lines = [
        f"accuracy        {ev.accuracy:.4f}  ({ev.n_wrong} wrong vertices)",
        f"mean Dice       {ev.mean_dice:.4f}",
        f"boundary error  {ev.boundary_error:.4f} (mesh units)",
        "",
        f"{'id':>4}  {'name':<36} {'Dice':>7}",
    ]
    for lid, d in sorted(ev.dice.items()):
        lines.append(f"{lid:>4}  {ev.names.get(lid, str(lid)):<36} {d:7.4f}")
    return "\n".join(lines)

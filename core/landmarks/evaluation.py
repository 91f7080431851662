"""Predicted landmarks against true ones: per-landmark errors and their summary.

:func:`evaluate_landmarks` compares predicted with true landmarks: mean, median, 90th
percentile and max error, per-landmark rows; matched by label, or by order when the files
have no usable labels. Landmarks that are not ``defined`` (``missing``: not placed, see
:mod:`atlasseg.core.landmarks.transfer`) are not measured; ``missing`` names them and the
summary counts them.

Shapes: points (k, 3) float64.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from atlasseg.core.io.markups import LandmarkError, LandmarkSet


@dataclass(frozen=True, eq=False)
class LandmarkErrors:
    """Errors of predicted landmarks against truth.

    Attributes
    ----------
    labels : tuple of str   matched landmark names (truth's)
    errors : (k,) float64   Euclidean distance per matched landmark
    matched_by : "label" or "order"
    unmatched_pred, unmatched_truth : tuple of str
    vectors : (k, 3) float64 or None   predicted minus true position per matched landmark
    missing : tuple of str   landmarks skipped because one side's is not ``defined``
    """

    labels: tuple[str, ...]
    errors: np.ndarray
    matched_by: str
    unmatched_pred: tuple[str, ...] = ()
    unmatched_truth: tuple[str, ...] = ()
    vectors: np.ndarray | None = None
    missing: tuple[str, ...] = ()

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
        return {
            "n": len(self.errors),
            "matched_by": self.matched_by,
            "mean": self.mean,
            "median": self.median,
            "p90": self.p90,
            "max": self.max,
            "unmatched_pred": list(self.unmatched_pred),
            "unmatched_truth": list(self.unmatched_truth),
            "missing_skipped": len(self.missing),
            "missing": list(self.missing),
        }


def _usable_labels(s: LandmarkSet) -> bool:
    return all(s.labels) and len(set(s.labels)) == len(s.labels)


def evaluate_landmarks(pred: LandmarkSet, truth: LandmarkSet) -> LandmarkErrors:
    """Match ``pred`` to ``truth`` by label (or by order) and measure the distances.

    Labels are used when both sets have non-empty, unique labels that share at least one
    name; otherwise the sets are matched by order and must have the same length. A pair
    whose predicted or true landmark is not ``defined`` is skipped and named in ``missing``.

    Raises
    ------
    LandmarkError
        Nothing to match (no shared label and different counts), or every matched pair
        skipped.
    """
    if len(pred) == 0 or len(truth) == 0:
        raise LandmarkError("no landmarks to evaluate")
    if _usable_labels(pred) and _usable_labels(truth) and set(pred.labels) & set(truth.labels):
        p_idx = {lab: i for i, lab in enumerate(pred.labels)}
        t_idx = {lab: i for i, lab in enumerate(truth.labels)}
        shared = [lab for lab in truth.labels if lab in p_idx]
        missing = tuple(n for n in shared if not (pred.defined[p_idx[n]] and truth.defined[t_idx[n]]))
        names = tuple(n for n in shared if n not in missing)
        _check_left(names, missing)
        ti = np.array([t_idx[n] for n in names])
        pi = np.array([p_idx[n] for n in names])
        vec = pred.points[pi] - truth.points[ti]
        return LandmarkErrors(
            names,
            np.linalg.norm(vec, axis=1),
            "label",
            tuple(lab for lab in pred.labels if lab not in t_idx),
            tuple(lab for lab in truth.labels if lab not in p_idx),
            vec,
            missing,
        )
    if len(pred) != len(truth):
        raise LandmarkError(
            f"cannot match landmarks: no shared labels and {len(pred)} predicted vs {len(truth)} true points"
        )
    labels = tuple(lab or str(i + 1) for i, lab in enumerate(truth.labels))
    keep = pred.defined & truth.defined
    missing = tuple(lab for lab, ok in zip(labels, keep) if not ok)
    names = tuple(lab for lab, ok in zip(labels, keep) if ok)
    _check_left(names, missing)
    vec = pred.points[keep] - truth.points[keep]
    return LandmarkErrors(names, np.linalg.norm(vec, axis=1), "order", vectors=vec, missing=missing)


def _check_left(names, missing) -> None:
    if not names:
        raise LandmarkError(f"no landmarks to evaluate: all {len(missing)} matched landmark(s) are missing")

"""core.evaluate: vertex accuracy, per-label Dice and boundary error on known label maps."""

import numpy as np
import pytest

from atlasseg.core.errors import AtlassegError
from atlasseg.core.runs.evaluate import boundary_vertices, evaluate_labels


def _grid(n=20):
    xs, ys = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    pts = np.stack([xs.ravel(), ys.ravel(), np.zeros(n * n)], axis=1)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            faces += [(a, a + 1, a + n), (a + 1, a + n + 1, a + n)]
    return pts, np.array(faces)


def test_perfect_and_shifted_boundary():
    pts, faces = _grid()
    truth = np.where(pts[:, 0] < 10, 1, 2)
    ev = evaluate_labels(pts, faces, truth, truth)
    assert ev.accuracy == 1.0 and ev.mean_dice == 1.0 and ev.boundary_error == 0.0
    shifted = np.where(pts[:, 0] < 12, 1, 2)  # boundary moved by two columns
    ev = evaluate_labels(pts, faces, shifted, truth)
    assert ev.n_wrong == 2 * 20
    assert ev.accuracy == pytest.approx(1 - 40 / 400)
    assert ev.dice[1] == pytest.approx(2 * 200 / (240 + 200))
    assert ev.boundary_error == pytest.approx(2.0)


def test_boundary_vertices():
    pts, faces = _grid(4)
    labels = np.where(pts[:, 0] < 2, 1, 2)
    b = boundary_vertices(faces, labels)
    assert set(np.flatnonzero(b)) == set(np.flatnonzero((pts[:, 0] == 1) | (pts[:, 0] == 2)))


def test_mismatched_sizes():
    pts, faces = _grid(4)
    with pytest.raises(AtlassegError):
        evaluate_labels(pts, faces, np.ones(16), np.ones(15))

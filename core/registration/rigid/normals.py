"""Unit normals of the two clouds for the pose check: vertex normals of a mesh, or
principal-component normals of a cloud's nearest points, computed where first needed.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from atlasseg.core.threads import kdtree_workers


def pca_normals(points: np.ndarray, tree: cKDTree, idx: np.ndarray, k: int) -> np.ndarray:
    """(len(idx), 3) unit normals: the least-variance axis of each point's k neighbours."""
    _, nb = tree.query(points[idx], k=min(k, len(points)), workers=kdtree_workers(len(idx)))
    c = points[nb] - points[nb].mean(axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("mki,mkj->mij", c, c))
    return vecs[:, :, 0]


class Normals:
    """Unit normals of a cloud: its vertex normals (given faces), or principal-component
    normals of the nearest neighbours, computed when first needed. Only mesh normals
    (``oriented``) have a meaningful orientation."""

    def __init__(self, points: np.ndarray, tree: cKDTree, normals: np.ndarray | None, k: int):
        self.points, self.tree, self.k = points, tree, k
        self.values = normals if normals is not None else np.full(points.shape, np.nan)
        #: the normals come from the mesh (their orientation means something)
        self.oriented = normals is not None

    def at(self, idx: np.ndarray) -> np.ndarray:
        """(len(idx), 3) unit normals at the vertex indices ``idx`` (k,)."""
        out = self.values[idx]
        missing = np.isnan(out[:, 0])
        if missing.any():
            todo = np.unique(idx[missing])
            self.values[todo] = pca_normals(self.points, self.tree, todo, self.k)
            out = self.values[idx]
        return out

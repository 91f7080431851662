"""Test helpers: small derived meshes (kept out of conftest so tests can import them)."""

from __future__ import annotations

import numpy as np

from atlasseg.core.mesh import LabelledMesh


def decimated_atlas(atlas: LabelledMesh, target_points: int) -> LabelledMesh:
    """Decimate ``atlas`` to about ``target_points`` vertices, labels by nearest old vertex."""
    import pyvista as pv
    from scipy.spatial import cKDTree

    poly = pv.PolyData(atlas.points, np.hstack([np.full((atlas.n_faces, 1), 3), atlas.faces]).ravel())
    reduction = max(0.0, 1.0 - target_points / atlas.n_points)
    small = poly.decimate(reduction) if reduction > 0 else poly
    pts = np.asarray(small.points, dtype=np.float64)
    faces = small.faces.reshape(-1, 4)[:, 1:]
    _, idx = cKDTree(atlas.points).query(pts)
    return LabelledMesh(pts, faces, atlas.labels[idx], atlas.table)

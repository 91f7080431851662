"""Test helpers: paths and small derived meshes (kept out of conftest so tests can import them).

Tests import shared code from here, never from another test module or from conftest.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from atlasseg.core.mesh import LabelledMesh

#: the repository (the checkout holding core/, app/, resources/, tests/)
ROOT = Path(__file__).resolve().parents[1]
RESOURCES = ROOT / "resources"
#: tests/data: small fixtures stored in the repository
DATA = ROOT / "tests" / "data"
#: ../shared/data (or $ATLASSEG_SHARED/data): large public data sets; tests that need them are
#: marked ``shared_data`` and skip, with that reason, when it is missing
SHARED = Path(os.environ.get("ATLASSEG_SHARED", ROOT.parent / "shared")) / "data"
PARTS_DIR = SHARED / "bodyparts3d-skull"
YAHOO_DIR = SHARED / "yahoo-skull"
MOUSE_DIR = SHARED / "mouse-ct"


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

"""Polygon lists to triangles, shared by the text and PLY readers."""

from __future__ import annotations

import numpy as np

from atlasseg.core.errors import MeshValidationError


def triangulate_polys(polys) -> np.ndarray:
    """Fan-triangulate polygons given as (m, k) array or list of index arrays."""
    if isinstance(polys, np.ndarray) and polys.ndim == 2:
        polys = polys.astype(np.int64)
        if polys.shape[1] == 3:
            return polys
        return np.concatenate([polys[:, [0, i, i + 1]] for i in range(1, polys.shape[1] - 1)])
    tris = []
    for poly in polys:
        poly = np.asarray(poly, dtype=np.int64)
        if len(poly) < 3:
            continue
        for i in range(1, len(poly) - 1):
            tris.append((poly[0], poly[i], poly[i + 1]))
    if not tris:
        raise MeshValidationError(
            "mesh has no faces with three or more corners (a point cloud?); a triangle surface is needed"
        )
    return np.array(tris, dtype=np.int64)

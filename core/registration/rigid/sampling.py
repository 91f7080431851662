"""The clouds the rigid stage works on: the input check, spatially even subsamples and the
typical vertex spacing.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from atlasseg.core.errors import RegistrationError
from atlasseg.core.geometry import check_points


def validate_cloud(points, name: str) -> np.ndarray:
    """``points`` as a contiguous (n, 3) float64 array, or :class:`atlasseg.core.errors.RegistrationError` when
    they are not finite (n, 3) numbers, fewer than 4, all at one point or (nearly)
    collinear (the rotation would be undefined)."""
    pts = check_points(points, f"{name} points", error=RegistrationError)
    if len(pts) < 4:
        raise RegistrationError(f"{name} has {len(pts)} points; rigid registration needs >= 4")
    centred = pts - pts.mean(axis=0)
    sv = np.linalg.svd(centred[:: max(1, len(pts) // 20000)], compute_uv=False)
    if sv[0] <= 1e-12 * max(1.0, float(np.abs(pts).max())):
        raise RegistrationError(f"{name} points all coincide: nothing to register")
    if sv[1] <= 1e-6 * sv[0]:
        raise RegistrationError(f"{name} points are (nearly) collinear: the rotation is undefined")
    return np.ascontiguousarray(pts)


def subsample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of about ``n`` spatially even points: one random point per occupied voxel."""
    total = len(points)
    if total <= n:
        return np.arange(total)
    pool = rng.permutation(total)[: min(total, 8 * n)]
    p = points[pool]
    lo = p.min(axis=0)
    ext = np.maximum(p.max(axis=0) - lo, 1e-12)
    # surfaces fill voxels ~ area / h^2: start from the bounding-box area guess
    area = 2.0 * (ext[0] * ext[1] + ext[1] * ext[2] + ext[0] * ext[2])
    h = math.sqrt(area / n) * 0.5
    first = np.arange(len(p))
    for _ in range(10):
        cells = np.floor((p - lo) / h).astype(np.int64)
        dims = cells.max(axis=0) + 1
        keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
        _, first = np.unique(keys, return_index=True)
        m = len(first)
        if n <= m <= 1.25 * n:
            break
        h *= math.sqrt(m / (1.1 * n)) if m > 0 else 0.5
    chosen = pool[first]
    if len(chosen) > n:
        chosen = rng.choice(chosen, n, replace=False)
    elif len(chosen) < n:
        rest = np.setdiff1d(pool, chosen, assume_unique=True)
        chosen = np.concatenate([chosen, rng.choice(rest, n - len(chosen), replace=False)])
    return np.sort(chosen)


def vertex_spacing(tree: cKDTree, rng: np.random.Generator, n: int = 500) -> float:
    """Median distance from a vertex to its nearest other vertex (on a random subset)."""
    data = tree.data
    idx = rng.choice(len(data), min(n, len(data)), replace=False)
    d, _ = tree.query(data[idx], k=2)
    gaps = d[:, 1]
    gaps = gaps[gaps > 0]
    return float(np.median(gaps)) if len(gaps) else 0.0

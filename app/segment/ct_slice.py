"""One CT slice plane with the label map overlaid, as a triangle mesh for a Viewport.

Qt-free. :func:`slice_mesh` turns slice ``k`` of a scan (a :class:`~atlasseg.core.volumes.reading.Volume`)
into a grid of voxel-centre points in the scan's LPS mm (oblique directions included), two
triangles per voxel square, coloured by the CT value (a bone window) with the label map's
colours blended over the labelled voxels.
"""

from __future__ import annotations

import numpy as np

from atlasseg.core.mesh import LabelTable, palette_color

#: the slice grid has at most this many points along each in-plane axis
MAX_DIM = 256
#: label colour weight over the grey CT value
OVERLAY_ALPHA = 0.55


def grey_window(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """(...) uint8 grey levels of ``values`` in the window [lo, hi]."""
    span = max(float(hi - lo), 1e-9)
    return np.clip((np.asarray(values, dtype=np.float64) - lo) / span * 255.0, 0, 255).astype(np.uint8)


def ct_window(volume) -> tuple[float, float]:
    """A display window: HU soft tissue to bone, else the 1st-99th percentile."""
    if volume.units == "HU":
        return -200.0, 1500.0
    sample = np.asarray(volume.array).ravel()[:: max(1, volume.array.size // 1_000_000)]
    lo, hi = np.percentile(sample, [1, 99])
    return float(lo), float(hi if hi > lo else lo + 1)


def slice_mesh(
    volume,
    labels: np.ndarray | None,
    k: int,
    table: LabelTable | None = None,
    *,
    max_dim: int = MAX_DIM,
    alpha: float = OVERLAY_ALPHA,
):
    """Slice ``k`` (along the scan's third axis) as (points (p, 3), faces (f, 3), rgba (p, 4)).

    Parameters
    ----------
    volume : Volume, array (nk, nj, ni)
    labels : (nk, nj, ni) int or None, the label map on the same grid
    k : int, clipped to [0, nk - 1]
    """
    nk, nj, ni = volume.array.shape
    k = int(np.clip(k, 0, nk - 1))
    step = max(1, int(np.ceil(max(ni, nj) / max_dim)))
    jj = np.arange(0, nj, step)
    ii = np.arange(0, ni, step)
    jg, ig = np.meshgrid(jj, ii, indexing="ij")
    ijk = np.stack([ig.ravel(), jg.ravel(), np.full(ig.size, k)], axis=1).astype(np.float64)
    points = volume.world(ijk)
    lo, hi = ct_window(volume)
    g = grey_window(volume.array[k][np.ix_(jj, ii)], lo, hi).ravel()
    rgba = np.empty((len(points), 4), dtype=np.uint8)
    rgba[:, :3] = g[:, None]
    rgba[:, 3] = 255
    if labels is not None:
        lab = np.asarray(labels)[k][np.ix_(jj, ii)].ravel()
        for lid in np.unique(lab):
            if lid == 0:
                continue
            entry = table.get(int(lid)) if table is not None else None
            col = np.array(entry.color if entry is not None else palette_color(int(lid)), dtype=np.float64)
            sel = lab == lid
            rgba[sel, :3] = np.clip((1 - alpha) * rgba[sel, :3] + alpha * col, 0, 255).astype(np.uint8)
    nj2, ni2 = len(jj), len(ii)
    idx = np.arange(nj2 * ni2).reshape(nj2, ni2)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]).astype(np.int64)
    return points, faces, rgba

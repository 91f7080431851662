"""Label maps on a scan's grid, and atlases from label maps.

:func:`labelmap_from_surface` gives every bone voxel (the :class:`~atlasseg.core.volumes.surface.BoneSurface`
mask: above the threshold, in the kept components) the label of the nearest labelled vertex
of the segmented patient surface, on exactly the scan's grid (size, spacing, origin,
direction). :func:`iter_atlas_from_labelmap` goes the other way: a labelled surface mesh from
a segmented CT (a Slicer segmentation or a label volume), for users whose atlas is a
segmented scan.
"""

from __future__ import annotations

from collections.abc import Generator

import numpy as np

from atlasseg.core.mesh import LabelledMesh, LabelTable
from atlasseg.core.progress import Progress
from atlasseg.core.volumes.reading import Volume, VolumeError

_CHUNK = 1 << 20


def labelmap_from_surface(volume: Volume, mask: np.ndarray, mesh: LabelledMesh) -> Volume:
    """Label each voxel of ``mask`` by the nearest labelled vertex of ``mesh``.

    Parameters
    ----------
    volume : the scan (its grid is used; the values are not).
    mask : (nk, nj, ni) bool, the bone voxels.
    mesh : labelled surface in the scan's LPS millimetres. A voxel nearest a vertex of
        label 0 (the not-skull class "other": a holder, the table, a vertebra) stays 0.

    Returns
    -------
    Volume of the same grid: uint8 (uint16 above 255 labels) ids, 0 outside ``mask``.
    """
    from scipy.spatial import cKDTree

    mask = np.asarray(mask, dtype=bool)
    if mask.shape != volume.array.shape:
        raise VolumeError(f"bone mask shape {mask.shape} is not the volume's {volume.array.shape}")
    labelled = mesh.labels > 0
    if not labelled.any():
        raise VolumeError("the segmented surface has no labelled vertex; no label map to write")
    top = int(mesh.labels.max())
    dtype = np.uint8 if top < 256 else np.uint16 if top < 65536 else np.int32
    out = np.zeros(mask.shape, dtype=dtype)
    # nearest neighbours in index space are nearest in mm only for isotropic voxels: query
    # in millimetres (the vertices go to the scan's axes once, the voxels need no rotation)
    m = volume.ijk_to_lps
    local = (mesh.points - m[:3, 3]) @ volume.direction  # mm along i, j, k
    tree = cKDTree(local)
    labs = mesh.labels
    flat = np.flatnonzero(mask.ravel())
    ni, nj, _ = volume.size
    res = out.reshape(-1)
    for start in range(0, len(flat), _CHUNK):
        idx = flat[start : start + _CHUNK]
        k, rem = np.divmod(idx, ni * nj)
        j, i = np.divmod(rem, ni)
        q = np.stack([i, j, k], axis=1) * volume.spacing
        _, nn = tree.query(q, workers=-1)
        res[idx] = labs[nn]
    return volume.with_array(out, units="label")


def labelmap_accuracy(pred: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Agreement of two label maps on one grid.

    Returns ``accuracy`` (fraction of voxels bone in both with the same label), ``overlap``
    (Dice of the two bone masks) and ``voxels`` (bone in both)."""
    pred, truth = np.asarray(pred), np.asarray(truth)
    both = (pred > 0) & (truth > 0)
    n = int(both.sum())
    acc = float((pred[both] == truth[both]).mean()) if n else 0.0
    a, b = int((pred > 0).sum()), int((truth > 0).sum())
    return {"accuracy": acc, "overlap": 2.0 * n / max(a + b, 1), "voxels": float(n)}


def iter_atlas_from_labelmap(
    labelmap: Volume, table: LabelTable, *, target_points: int = 60_000, smooth_iterations: int = 20
) -> Generator[Progress, None, LabelledMesh]:
    """A labelled atlas surface from a label map: the surface of all labelled voxels
    (flying edges on the blurred union, smoothed, decimated), each vertex labelled by the
    nearest labelled voxel. Yields Progress; returns the LabelledMesh in LPS mm."""
    from scipy import ndimage
    from scipy.spatial import cKDTree

    from atlasseg.core.volumes.surface import SurfaceParams, iter_bone_surface

    labels = np.asarray(labelmap.array)
    if not (labels > 0).any():
        raise VolumeError(f"{labelmap.source or 'the label map'}: no labelled voxel")
    yield Progress("atlas", 0.0, "surface of the labelled voxels")
    union = ndimage.gaussian_filter((labels > 0).astype(np.float32), 0.7)
    surf = yield from iter_bone_surface(
        labelmap.with_array(union, units="raw"),
        SurfaceParams(
            threshold=0.5,
            min_component_fraction=0.0,
            smooth_iterations=smooth_iterations,
            target_points=target_points,
        ),
    )
    del union
    yield Progress("atlas", 0.7, "labelling the vertices by the nearest labelled voxel")
    inner = ndimage.binary_erosion(labels > 0)
    shell = np.flatnonzero(((labels > 0) & ~inner).ravel())
    ni, nj, _ = labelmap.size
    k, rem = np.divmod(shell, ni * nj)
    j, i = np.divmod(rem, ni)
    tree = cKDTree(labelmap.world(np.stack([i, j, k], axis=1)))
    _, nn = tree.query(surf.mesh.points, workers=-1)
    vertex_labels = labels.ravel()[shell[nn]].astype(np.int32)
    present = set(int(v) for v in np.unique(vertex_labels)) - {0}
    table = LabelTable(tuple(lab for lab in table.completed_for(present, warn=False) if lab.id in present))
    yield Progress("atlas", 1.0, f"atlas: {surf.mesh.n_points} vertices, {len(present)} labels")
    return surf.mesh.with_labels(vertex_labels, table)


def atlas_from_labelmap(labelmap: Volume, table: LabelTable, on_event=None, **kw) -> LabelledMesh:
    """Blocking :func:`iter_atlas_from_labelmap`."""
    from atlasseg.core.progress import run_to_end

    return run_to_end(iter_atlas_from_labelmap(labelmap, table, **kw), on_event)

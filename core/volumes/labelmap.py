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
from atlasseg.core.volumes.volume import bone_box

#: slices of the scan labelled at a time (bounds the memory of the voxel lists)
_SLAB = 64
#: edges (voxels) of the blocks tried in turn: a block whose voxels all have nearest
#: vertices of one label gets it without a query per voxel (:func:`_uniform_blocks`)
_BLOCKS = (8, 4)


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

    Notes
    -----
    The result is exactly that of a nearest-vertex query per voxel, in millimetres. Most
    voxels are labelled by blocks instead (:data:`_BLOCKS`): every vertex that can be the
    nearest one of a voxel of a block lies within ``d + 2 r`` of the block's centre (``d``
    the centre's nearest-vertex distance, ``r`` the block's half-diagonal), so when the
    vertices that near all have one label, so do the block's voxels. On the 512 x 512 x 300
    synthetic CT, blocks of 8 and then 4 voxels label 72 % of the 2.4 million bone voxels
    (with 26 queries per block: all vertices, then each label's), which takes the label map
    from 3.2 to about 2 CPU seconds.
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
    labs = np.asarray(mesh.labels)
    trees = (cKDTree(local), {int(v): cKDTree(local[labs == v]) for v in np.unique(labs)})
    box = bone_box(mask)
    k0, k1 = box[0].start or 0, box[0].stop or mask.shape[0]
    j0, i0 = box[1].start or 0, box[2].start or 0
    for lo in range(k0 - k0 % _SLAB, k1, _SLAB):  # slabs on whole blocks
        cut = (slice(max(lo, k0), min(lo + _SLAB, k1)), box[1], box[2])
        sub = mask[cut]
        if sub.any():
            corner = np.array([i0, j0, cut[0].start])
            found = _nearest_labels(sub, corner, volume.spacing, trees, labs)
            np.copyto(out[cut], found, casting="unsafe", where=sub)
    return volume.with_array(out, units="label")


def _nearest_labels(sub: np.ndarray, corner: np.ndarray, spacing: np.ndarray, trees, labs: np.ndarray) -> np.ndarray:
    """(sk, sj, si) integers: the label of the nearest vertex of each voxel of the bool
    (sk, sj, si) ``sub`` (anything elsewhere); ``sub``'s voxel (0, 0, 0) is the scan's voxel
    ``corner`` (i, j, k). By :func:`_uniform_blocks` first, then a query per voxel left."""
    from atlasseg.core.threads import kdtree_workers

    found = _uniform_blocks(sub, _BLOCKS[0], corner, spacing, trees, labs)
    todo = sub & (found < 0)
    for edge in _BLOCKS[1:]:
        got = _uniform_blocks(todo, edge, corner, spacing, trees, labs)
        hit = todo & (got >= 0)
        np.copyto(found, got, where=hit)
        todo &= ~hit
    k, j, i = np.nonzero(todo)
    if len(k):
        ijk = np.stack([i, j, k], axis=1) + corner
        _, nn = trees[0].query(ijk * spacing, workers=kdtree_workers(len(k)))
        found[k, j, i] = labs[nn]
    return found


def _uniform_blocks(sub: np.ndarray, edge: int, corner: np.ndarray, spacing: np.ndarray, trees, labs) -> np.ndarray:
    """(sk, sj, si) int16 (int32 for labels from 2^15): for the voxels of the bool ``sub``
    (placed as in :func:`_nearest_labels`), the label of their block of ``edge``^3 voxels
    when all its voxels have nearest vertices of one label, -1 elsewhere.

    ``trees`` is (the tree of all vertices, {label: the tree of its vertices}), in mm along
    i, j, k. A voxel ``x`` of a block of centre ``c`` and half-diagonal ``r`` has its nearest
    vertex within ``|x - c| + d <= r + d`` of ``x`` (``d`` = ``c``'s nearest distance), so
    within ``d + 2 r`` of ``c``; when no vertex of another label is that near, the nearest
    vertex of every voxel of the block has ``c``'s label."""
    from atlasseg.core.threads import kdtree_workers

    pad = [(0, -n % edge) for n in sub.shape]
    nb = [(n + p) // edge for n, (_, p) in zip(sub.shape, pad)]
    occupied = np.pad(sub, pad).reshape(nb[0], edge, nb[1], edge, nb[2], edge).any(axis=(1, 3, 5))
    bk, bj, bi = np.nonzero(occupied)
    centres = (np.stack([bi, bj, bk], axis=1) * edge + corner + (edge - 1) / 2.0) * spacing
    half = 0.5 * (edge - 1) * float(np.linalg.norm(spacing))
    workers = kdtree_workers(len(centres))
    dist, nn = trees[0].query(centres, workers=workers)
    label = labs[nn]
    reach = (dist + 2.0 * half) * (1.0 + 1e-9) + 1e-9  # a hair more: rounding never decides
    alone = np.ones(len(centres), dtype=bool)
    for value, tree in trees[1].items():
        other, _ = tree.query(centres, distance_upper_bound=float(reach.max()) * 1.001, workers=workers)
        alone &= (label == value) | (other > reach)
    grid = np.full(occupied.shape, -1, dtype=np.int16 if labs.max() < 2**15 else np.int32)
    grid[bk, bj, bi] = np.where(alone, label, -1)
    grid = grid.repeat(edge, axis=0).repeat(edge, axis=1).repeat(edge, axis=2)  # back to voxels
    return grid[: sub.shape[0], : sub.shape[1], : sub.shape[2]]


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

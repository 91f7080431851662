"""A synthetic head CT with voxel-level bone labels, built from the bundled atlas.

The atlas skull (a closed surface in mm, 24 labelled bones) is rotated by a known rotation
and voxelised on a grid whose direction cosines are oblique: bone 1200 HU, soft tissue 40 HU
(the ellipsoid of the skull's bounding box in the atlas frame, and 5 mm around the bone),
air -1000 HU, then a Gaussian
partial-volume blur and Gaussian noise (seeded). Every bone voxel's true label is the label
of the nearest atlas vertex, so a label map can be scored voxel by voxel.

:func:`write_dicom_series` writes a volume as a DICOM CT series (one file per slice, in
shuffled file order, with the oblique orientation in Image Orientation/Position (Patient)).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from atlasseg.core.mesh import LabelledMesh, LabelTable
from atlasseg.core.volumes.reading import Volume

BONE_HU, TISSUE_HU, AIR_HU = 1200, 40, -1000


def rotation(angles_deg) -> np.ndarray:
    """(3, 3) proper rotation Rz(c) @ Ry(b) @ Rx(a) from degrees (a, b, c)."""
    a, b, c = np.radians(angles_deg)
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return rz @ ry @ rx


@dataclass(frozen=True, eq=False)
class SyntheticCT:
    """volume : int16 HU scan; truth : uint8 label map on the same grid; table : bone names;
    skull : the rotated atlas surface in the scan's LPS mm (labelled); rotation : (3, 3) applied
    to the atlas; centre : (3,) the point it was rotated about; clutter : bool (nk, nj, ni) mask
    of bone-HU objects that are not skull (:func:`add_clutter`), or None."""

    volume: Volume
    truth: Volume
    table: LabelTable
    skull: LabelledMesh
    rotation: np.ndarray
    centre: np.ndarray
    clutter: np.ndarray | None = None


def voxelise(mesh: LabelledMesh, volume_like: Volume) -> np.ndarray:
    """(nk, nj, ni) bool: voxel centres inside the closed surface ``mesh`` (LPS mm)."""
    import vtk
    from vtk.util.numpy_support import vtk_to_numpy

    ijk = volume_like.index(mesh.points)
    poly = mesh.with_points(ijk).to_pyvista()
    ni, nj, nk = volume_like.size
    stencil = vtk.vtkPolyDataToImageStencil()
    stencil.SetInputData(poly)
    stencil.SetOutputOrigin(0.0, 0.0, 0.0)
    stencil.SetOutputSpacing(1.0, 1.0, 1.0)
    stencil.SetOutputWholeExtent(0, ni - 1, 0, nj - 1, 0, nk - 1)
    stencil.SetTolerance(0.0)
    to_img = vtk.vtkImageStencilToImage()
    to_img.SetInputConnection(stencil.GetOutputPort())
    to_img.SetInsideValue(1)
    to_img.SetOutsideValue(0)
    to_img.SetOutputScalarTypeToUnsignedChar()
    to_img.Update()
    arr = vtk_to_numpy(to_img.GetOutput().GetPointData().GetScalars())
    return arr.reshape(nk, nj, ni).astype(bool)


def make_synthetic_ct(
    *,
    spacing: float | tuple[float, float, float] = 2.0,
    size: tuple[int, int, int] | None = None,
    angles=(12.0, -8.0, 20.0),
    direction_angles=(-10.0, 15.0, 5.0),
    blur: float = 0.6,
    noise: float = 20.0,
    seed: int = 0,
) -> SyntheticCT:
    """Build the synthetic CT.

    Parameters
    ----------
    spacing : voxel size in mm, isotropic or (3,) along i, j, k (e.g. (0.8, 0.8, 5.0): thick slices).
    size : (ni, nj, nk) voxels; default: the field of view 300 x 300 x 250 mm.
    angles : rotation (degrees, see :func:`rotation`) of the atlas skull in the world.
    direction_angles : rotation giving the grid's oblique direction cosines.
    blur : partial-volume Gaussian sigma in voxels; noise : HU standard deviation.
    """
    from scipy import ndimage
    from scipy.spatial import cKDTree

    from atlasseg.core.bundled import default_atlas
    from atlasseg.core.io import read_mesh

    atlas = read_mesh(default_atlas(), require_labels=True)
    if size is None:
        size = tuple(int(round(v / s)) for v, s in zip((300.0, 300.0, 250.0), np.broadcast_to(spacing, 3)))
    ni, nj, nk = size
    rot = rotation(angles)
    centre = atlas.points.mean(axis=0)
    skull = atlas.with_points((atlas.points - centre) @ rot.T + centre)
    direction = rotation(direction_angles)
    half = (np.array(size, dtype=np.float64) - 1) / 2 * np.asarray(spacing)
    origin = centre - direction @ half  # the grid's centre is the skull's centre
    grid = Volume(
        np.zeros((nk, nj, ni), dtype=np.int16),
        np.broadcast_to(spacing, 3),
        origin,
        direction,
        units="HU",
        source="synthetic CT",
        modality="CT",
    )
    bone = voxelise(skull, grid)
    # soft tissue: the head, an ellipsoid around the skull (in the atlas frame), plus a few mm
    # around the bone
    tissue = ndimage.binary_dilation(bone, iterations=max(1, int(round(5.0 / np.max(spacing)))))
    lo, hi = atlas.points.min(axis=0), atlas.points.max(axis=0)
    mid, semi = (lo + hi) / 2, (hi - lo) / 2
    plane = np.stack(np.meshgrid(np.arange(ni), np.arange(nj), indexing="xy"), axis=-1).reshape(-1, 2)
    for kk in range(nk):  # slab by slab: no (n, 3) array of every voxel centre
        w = grid.world(np.column_stack([plane, np.full(len(plane), kk)]))
        a = (w - centre) @ rot + centre  # back to the atlas frame
        inside = (((a - mid) / semi) ** 2).sum(axis=1) <= 1.0
        tissue[kk] |= inside.reshape(nj, ni)
    hu = np.full(bone.shape, AIR_HU, dtype=np.float32)
    hu[tissue] = TISSUE_HU
    hu[bone] = BONE_HU
    del tissue
    if blur > 0:
        hu = ndimage.gaussian_filter(hu, blur)
    rng = np.random.default_rng(seed)
    hu += rng.normal(0.0, noise, hu.shape).astype(np.float32)
    volume = grid.with_array(np.clip(np.round(hu), -1024, 3071).astype(np.int16))
    del hu
    # ground truth: each bone voxel takes the label of the nearest atlas vertex
    flat = np.flatnonzero(bone.ravel())
    k, rem = np.divmod(flat, ni * nj)
    j, i = np.divmod(rem, ni)
    _, nn = cKDTree(skull.points).query(grid.world(np.stack([i, j, k], axis=1)), workers=-1)
    truth = np.zeros(bone.shape, dtype=np.uint8)
    truth.reshape(-1)[flat] = skull.labels[nn]
    return SyntheticCT(volume, grid.with_array(truth, units="label"), atlas.table, skull, rot, centre)


#: the non-skull objects :func:`add_clutter` can put into a synthetic CT
CLUTTER_KINDS = ("holder", "table", "cradle", "vertebrae")


def _clutter_masks(a: np.ndarray) -> dict[str, np.ndarray]:
    """Bool (n,) per kind for points ``a`` (n, 3) in the atlas frame (LPS mm: -y anterior,
    +z superior; the bundled atlas's occiput is at y ~ 2, its vertex at z ~ 1638)."""
    x, y, z = a[:, 0], a[:, 1], a[:, 2]
    out = {}
    # head-holder bars: two rods (radius 4 mm) beside the temples, running front to back
    bars = np.zeros(len(a), dtype=bool)
    for side in (-1.0, 1.0):
        bars |= ((x - side * 86.0) ** 2 + (z - 1545.0) ** 2 <= 4.0**2) & (y > -130) & (y < 15)
    out["holder"] = bars
    # a curved table under the back of the head (the patient lies supine), 6 mm thick
    top = 32.0 + x**2 / 600.0
    out["table"] = (y >= top) & (y <= top + 6.0) & (np.abs(x) <= 140.0)
    # a cradle: the posterior half of a cylindrical shell around the head (axis along z)
    r = np.hypot(x, y + 70.0)
    out["cradle"] = (r >= 88.0) & (r <= 92.0) & (y > -40.0) & (z > 1470.0) & (z < 1600.0)
    # C1-C3: a ring and two bodies with arches, stacked below the foramen magnum
    vert = np.zeros(len(a), dtype=bool)
    for zc, ring in ((1474.0, True), (1454.0, False), (1434.0, False)):
        slab = np.abs(z - zc) <= 6.0
        rr = np.hypot(x, y + 40.0)
        vert |= slab & (rr >= 13.0) & (rr <= 18.0)  # the arch (ring)
        if not ring:
            vert |= slab & (np.hypot(x, y + 62.0) <= 9.0)  # the body, in front of the canal
    out["vertebrae"] = vert
    return out


def add_clutter(ct: SyntheticCT, kinds=CLUTTER_KINDS, *, gap_mm: float = 3.0, seed: int = 0) -> SyntheticCT:
    """``ct`` with bone-HU objects that are not skull: a head holder's bars, a curved table,
    a cradle and the C1-C3 vertebrae (any subset of :data:`CLUTTER_KINDS`).

    The objects are placed in the atlas frame and carried by the scan's known rotation, kept
    ``gap_mm`` from the bone, blurred and noised like the rest; ``clutter`` is their voxel
    mask (the truth label map keeps them 0)."""
    from scipy import ndimage

    unknown = set(kinds) - set(CLUTTER_KINDS)
    if unknown:
        raise ValueError(f"unknown clutter kinds {sorted(unknown)}")
    vol = ct.volume
    ni, nj, nk = vol.size
    plane = np.stack(np.meshgrid(np.arange(ni), np.arange(nj), indexing="xy"), axis=-1).reshape(-1, 2)
    mask = np.zeros((nk, nj, ni), dtype=bool)
    for kk in range(nk):
        w = vol.world(np.column_stack([plane, np.full(len(plane), kk)]))
        a = (w - ct.centre) @ ct.rotation + ct.centre
        masks = _clutter_masks(a)
        for kind in kinds:
            mask[kk] |= masks[kind].reshape(nj, ni)
    bone = ct.truth.array > 0
    near = ndimage.binary_dilation(bone, iterations=max(1, int(round(gap_mm / vol.spacing.min()))))
    mask &= ~near
    hu = ndimage.gaussian_filter(mask.astype(np.float32), 0.6) * (BONE_HU - AIR_HU)
    noise = np.random.default_rng(seed + 1).normal(0.0, 20.0, hu.shape).astype(np.float32)
    add = np.where(hu > 1.0, hu + noise, 0.0)
    arr = np.clip(vol.array.astype(np.float32) + add, -1024, 3071)
    arr = np.where(mask, np.maximum(arr, BONE_HU - 100), arr)
    from dataclasses import replace

    return replace(ct, volume=vol.with_array(np.round(arr).astype(np.int16)), clutter=mask)


def write_dicom_series(
    volume: Volume,
    folder: str | os.PathLike,
    *,
    series_uid: str | None = None,
    description: str = "synthetic CT",
    seed: int = 0,
) -> list[Path]:
    """Write ``volume`` (int16 HU) as a DICOM CT series, one file per slice with shuffled
    file names (so the reader must sort by position). Returns the files."""
    import time

    import SimpleITK as sitk

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    d = volume.direction  # columns: i, j, k directions
    uid = series_uid or "1.2.826.0.1.3680043.2.1125." + str(abs(hash((description, seed))) % 10**12)
    now_d, now_t = time.strftime("%Y%m%d"), time.strftime("%H%M%S")
    iop = "\\".join(f"{v:.10f}" for v in (*d[:, 0], *d[:, 1]))
    common = [
        ("0008|0031", now_t),
        ("0008|0021", now_d),
        ("0008|0060", "CT"),
        ("0020|000e", uid),
        ("0020|000d", uid + ".1"),
        ("0020|0052", uid + ".2"),
        ("0008|103e", description),
        ("0020|0037", iop),
        ("0018|0050", f"{volume.spacing[2]:.6f}"),
        ("0028|1052", "0"),
        ("0028|1053", "1"),
    ]
    writer = sitk.ImageFileWriter()
    writer.KeepOriginalImageUIDOn()
    order = np.random.default_rng(seed).permutation(volume.size[2])
    files = []
    for name_no, k in enumerate(order):
        sl = volume.array[k]  # (nj, ni)
        s2 = sitk.GetImageFromArray(sl[np.newaxis])  # a one-slice 3-D image keeps the geometry
        s2.SetSpacing([float(v) for v in volume.spacing])
        s2.SetDirection([float(v) for v in d.ravel()])
        s2.SetOrigin([float(v) for v in volume.world(np.array([[0.0, 0.0, float(k)]]))[0]])
        s2 = sitk.Cast(s2, sitk.sitkInt16)
        for tag, value in common:
            s2.SetMetaData(tag, value)
        pos = volume.world(np.array([[0.0, 0.0, float(k)]]))[0]
        s2.SetMetaData("0020|0032", "\\".join(f"{v:.6f}" for v in pos))
        s2.SetMetaData("0020|0013", str(int(k) + 1))
        s2.SetMetaData("0008|0018", f"{uid}.{int(k) + 100}")
        path = folder / f"IM{name_no:05d}.dcm"
        writer.SetFileName(str(path))
        writer.Execute(s2)
        files.append(path)
    return files


# ---------------------------------------------------------------------------------------
# small phantoms: smooth balls on an oblique, anisotropic grid
# ---------------------------------------------------------------------------------------
BALL_SPACING = np.array([0.8, 1.1, 1.4])
BALL_DIRECTION = rotation((25.0, 10.0, -40.0))
BALL_ORIGIN = np.array([-30.0, 12.0, 100.0])


def balls(
    centres_mm,
    radii_mm,
    *,
    shape=(40, 50, 60),
    inside=1000.0,
    outside=-1000.0,
    noise=0.0,
    dtype=np.int16,
    seed=0,
) -> Volume:
    """Smooth balls (a 1-mm linear ramp at the rim) on an oblique, anisotropic grid; centres
    and radii in LPS mm."""
    grid = Volume(np.zeros(shape, dtype=dtype), BALL_SPACING, BALL_ORIGIN, BALL_DIRECTION)
    nk, nj, ni = shape
    k, j, i = np.meshgrid(np.arange(nk), np.arange(nj), np.arange(ni), indexing="ij")
    world = grid.world(np.stack([i.ravel(), j.ravel(), k.ravel()], axis=1))
    frac = np.zeros(len(world))
    for c, r in zip(centres_mm, radii_mm):
        d = np.linalg.norm(world - np.asarray(c), axis=1)
        frac = np.maximum(frac, np.clip(r + 0.5 - d, 0.0, 1.0))  # 0.5 at the radius
    vals = outside + (inside - outside) * frac
    vals += np.random.default_rng(seed).normal(0.0, noise, vals.shape) if noise else 0.0
    return grid.with_array(vals.reshape(shape).astype(dtype), units="HU" if outside < -500 else "raw")


def centre_of_grid(vol: Volume) -> np.ndarray:
    return vol.world(np.array([[(s - 1) / 2 for s in vol.size]]))[0]

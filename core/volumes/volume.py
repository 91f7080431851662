"""The scan record: :class:`Volume` (voxels on their own grid, LPS mm) and its errors.

Frame and array order
---------------------
A :class:`Volume` keeps the scan's own grid exactly. ``array`` is indexed ``[k, j, i]`` (C
order, ``i`` fastest: the order of SimpleITK's ``GetArrayFromImage`` and of VTK image data).
``spacing`` and ``origin`` are given along ``(i, j, k)``; column ``d`` of ``direction`` is the
unit LPS direction of index axis ``d``. The voxel centre ``(i, j, k)`` lies at::

    origin + direction @ (spacing * (i, j, k))      (LPS millimetres, as DICOM and Slicer)

NIfTI stores RAS; SimpleITK converts it to LPS on reading and back on writing.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from atlasseg.core.errors import AtlassegError

#: Bytes per voxel the scan-to-label-map run needs besides the raw voxels (masks, component
#: labels, the flying-edges copy and the label map); used by the memory guard.
WORKING_BYTES_PER_VOXEL = 14


class VolumeReadError(AtlassegError):
    """A scan is missing, not a 3-D image, ambiguous (several DICOM series) or too large."""


class VolumeError(AtlassegError, ValueError):
    """A scan cannot be turned into a bone surface or a label map (threshold, empty mask)."""


# ---------------------------------------------------------------------------------------
# the volume record
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Volume:
    """A 3-D scan on its own grid.

    Attributes
    ----------
    array : (nk, nj, ni) ndarray
        Voxel values (Hounsfield units for CT), ``i`` fastest.
    spacing : (3,) float64
        Voxel size in mm along i, j, k.
    origin : (3,) float64
        LPS position (mm) of the centre of voxel (0, 0, 0).
    direction : (3, 3) float64
        Column d is the unit LPS direction of index axis d (orthonormal, may be oblique).
    units : str
        ``"HU"`` when the values are Hounsfield units, else ``"raw"``.
    source, series_uid, modality : str
        Where the scan came from (file or folder, DICOM series UID and modality if any).
    geometry : SliceGeometry or None
        For a DICOM series, what its slice headers said and what the reading did about it
        (:class:`atlasseg.core.volumes.dicom.SliceGeometry`: tilt, slice distances, gaps,
        the grid resampled onto); None for a volume file.
    notes : tuple of str
        What the reading reports besides the voxels (resampling done, ITK warnings), one
        sentence each, for the run report and stderr.
    dicom_files : tuple of str
        For a DICOM series, its slice files in slice order (the source a DICOM
        Segmentation references: :func:`atlasseg.core.volumes.dicom_seg.write_dicom_seg`);
        empty for a volume file.
    """

    array: np.ndarray
    spacing: np.ndarray
    origin: np.ndarray
    direction: np.ndarray = field(default_factory=lambda: np.eye(3))
    units: str = "raw"
    source: str = ""
    series_uid: str = ""
    modality: str = ""
    geometry: Any = None
    notes: tuple[str, ...] = ()
    dicom_files: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        arr = np.asarray(self.array)
        if arr.ndim != 3:
            raise VolumeReadError(f"{self.source or 'volume'}: a {arr.ndim}-D image, not a 3-D volume")
        spacing = np.asarray(self.spacing, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(spacing)) or np.any(spacing <= 0):
            raise VolumeReadError(f"{self.source or 'volume'}: voxel spacing must be positive, got {spacing}")
        object.__setattr__(self, "array", arr)
        object.__setattr__(self, "spacing", spacing)
        object.__setattr__(self, "origin", np.asarray(self.origin, dtype=np.float64).reshape(3))
        object.__setattr__(self, "direction", np.asarray(self.direction, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "notes", tuple(str(n) for n in self.notes))
        object.__setattr__(self, "dicom_files", tuple(str(f) for f in self.dicom_files))

    def __repr__(self) -> str:
        ni, nj, nk = self.size
        return (
            f"Volume(size={ni}x{nj}x{nk}, spacing={tuple(np.round(self.spacing, 4))}, "
            f"dtype={self.array.dtype}, units={self.units})"
        )

    @property
    def size(self) -> tuple[int, int, int]:
        """(ni, nj, nk): voxels along i, j, k."""
        nk, nj, ni = self.array.shape
        return int(ni), int(nj), int(nk)

    @property
    def ijk_to_lps(self) -> np.ndarray:
        """(4, 4) affine from voxel index (i, j, k, 1) to LPS millimetres."""
        m = np.eye(4)
        m[:3, :3] = self.direction * self.spacing[None, :]
        m[:3, 3] = self.origin
        return m

    def world(self, ijk: np.ndarray) -> np.ndarray:
        """(n, 3) LPS positions of (n, 3) (continuous) voxel indices (i, j, k)."""
        ijk = np.asarray(ijk, dtype=np.float64).reshape(-1, 3)
        m = self.ijk_to_lps
        return ijk @ m[:3, :3].T + m[:3, 3]

    def index(self, lps: np.ndarray) -> np.ndarray:
        """(n, 3) continuous voxel indices (i, j, k) of (n, 3) LPS positions."""
        lps = np.asarray(lps, dtype=np.float64).reshape(-1, 3)
        m = self.ijk_to_lps
        return np.linalg.solve(m[:3, :3], (lps - m[:3, 3]).T).T

    def with_array(self, array: np.ndarray, **changes) -> Volume:
        """The same grid with other voxel values (e.g. a label map)."""
        array = np.asarray(array)
        if array.shape != self.array.shape:
            raise VolumeError(f"array shape {array.shape} is not the volume's {self.array.shape}")
        kw = dict(
            spacing=self.spacing,
            origin=self.origin,
            direction=self.direction,
            units=self.units,
            source=self.source,
            series_uid=self.series_uid,
            modality=self.modality,
            geometry=self.geometry,
            notes=self.notes,
            dicom_files=self.dicom_files,
        )
        kw.update(changes)
        return Volume(array, **kw)

    def same_grid(self, other: Volume) -> bool:
        """True when ``other`` has exactly this size, spacing, origin and direction."""
        return (
            self.array.shape == other.array.shape
            and np.array_equal(self.spacing, other.spacing)
            and np.array_equal(self.origin, other.origin)
            and np.array_equal(self.direction, other.direction)
        )

    def value_range(self) -> tuple[float, float]:
        return float(self.array.min()), float(self.array.max())

    def to_sitk(self):
        """A SimpleITK image with this grid (the array is copied)."""
        import SimpleITK as sitk

        img = sitk.GetImageFromArray(np.ascontiguousarray(self.array))
        img.SetSpacing([float(v) for v in self.spacing])
        img.SetOrigin([float(v) for v in self.origin])
        img.SetDirection([float(v) for v in self.direction.ravel()])
        return img


def bone_box(mask: np.ndarray, margin: int = 0) -> tuple[slice, slice, slice]:
    """The (k, j, i) slices of the bounding box of ``mask``'s (nk, nj, ni) True voxels, grown
    by ``margin`` voxels on each side and clipped to the array (the whole array when none)."""
    mask = np.asarray(mask)
    if not mask.any():
        return (slice(None),) * 3
    plane = mask.any(axis=0)  # (nj, ni): one pass over the volume, then small arrays
    hits = (np.flatnonzero(mask.any(axis=(1, 2))), np.flatnonzero(plane.any(axis=1)), np.flatnonzero(plane.any(axis=0)))
    return tuple(slice(max(int(h[0]) - margin, 0), min(int(h[-1]) + 1 + margin, n)) for h, n in zip(hits, mask.shape))  # type: ignore[return-value]


def from_sitk(
    img,
    *,
    units: str | None = None,
    source: str = "",
    series_uid: str = "",
    modality: str = "",
    geometry=None,
    notes=(),
) -> Volume:
    """A :class:`Volume` from a 3-D scalar SimpleITK image (units guessed if not given)."""
    import SimpleITK as sitk

    if img.GetDimension() != 3:
        raise VolumeReadError(f"{source or 'image'}: a {img.GetDimension()}-D image, not a 3-D volume")
    if img.GetNumberOfComponentsPerPixel() != 1:
        raise VolumeReadError(
            f"{source or 'image'}: {img.GetNumberOfComponentsPerPixel()} values per "
            "voxel (colour or vector image); a scan has one"
        )
    arr = sitk.GetArrayFromImage(img)
    vol = Volume(
        arr,
        np.array(img.GetSpacing()),
        np.array(img.GetOrigin()),
        np.array(img.GetDirection()).reshape(3, 3),
        source=source,
        series_uid=series_uid,
        modality=modality,
        geometry=geometry,
        notes=notes,
    )
    return vol if units is None else vol.with_array(vol.array, units=units)


def guess_units(array: np.ndarray, modality: str = "") -> str:
    """``"HU"`` for CT: DICOM modality CT, or signed values reaching air (<= -500) and bone
    (>= 200); anything else (e.g. uint8 micro-CT) is ``"raw"``."""
    if modality.upper() == "CT":
        return "HU"
    if array.dtype.kind in "iuf" and array.dtype.kind != "u":
        lo, hi = float(array.min()), float(array.max())
        if lo <= -500 and hi >= 200:
            return "HU"
    return "raw"

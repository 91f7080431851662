"""Reading scans (DICOM series, NIfTI, NRRD, MetaImage); the names of the scan package.

Volume files go through SimpleITK after :func:`atlasseg.core.volumes.checks.check_volume_file`
has checked that they hold what their header promises. A DICOM folder goes through
:mod:`atlasseg.core.volumes.dicom` (series discovery and choice, per-slice headers) and
:mod:`atlasseg.core.volumes.dicom_grid` (tilt, slice distances, gaps, resampling). SimpleITK
applies the rescale slope and intercept (so CT comes out in Hounsfield units) and keeps
spacing, origin and the direction cosines, oblique ones included. The record and its frame
are described in :mod:`atlasseg.core.volumes.volume`; label map files are in
:mod:`atlasseg.core.volumes.labelmap_files`. Every name stays importable from here.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np

from atlasseg.core.mesh import LabelTable
from atlasseg.core.volumes.checks import check_volume_file, itk_messages, lost_data
from atlasseg.core.volumes.checks import first_line as _first_line
from atlasseg.core.volumes.dicom import (  # noqa: F401 - the package's names, importable from here
    SeriesInfo,
    SliceGeometry,
    choose_series,
    is_dicomdir,
    list_dicom_series,
)
from atlasseg.core.volumes.dicom_enhanced import frames_nbytes
from atlasseg.core.volumes.dicom_grid import DicomGeometryWarning, read_dicom_series  # noqa: F401
from atlasseg.core.volumes.labelmap_files import (  # noqa: F401
    LABELMAP_FORMATS,
    check_labelmap_output,
    has_segments,
    labelmap_format,
    labelmap_sidecar,
    read_seg_nrrd,
    write_labelmap,
)
from atlasseg.core.volumes.volume import (  # noqa: F401
    Volume,
    VolumeError,
    VolumeReadError,
    from_sitk,
    guess_units,
)

VOLUME_FORMATS = (".nii.gz", ".nii", ".nrrd", ".nhdr", ".mha", ".mhd")

#: Bytes per voxel the scan-to-label-map run needs besides the raw voxels (masks, component
#: labels, the flying-edges copy and the label map); used by the memory guard.
WORKING_BYTES_PER_VOXEL = 14


def is_volume_path(path: str | os.PathLike) -> bool:
    """True for a folder (a DICOM series) or a file with a volume extension."""
    p = Path(path)
    name = p.name.lower()
    return p.is_dir() or any(name.endswith(ext) for ext in VOLUME_FORMATS) or name.endswith(".dcm") or is_dicomdir(p)


def volume_stem(path: str | os.PathLike) -> str:
    """The name of a scan without its volume extension (``ct.nii.gz`` -> ``ct``)."""
    name = Path(path).name
    for ext in (".seg.nrrd",) + VOLUME_FORMATS + (".dcm",):
        if name.lower().endswith(ext):
            return name[: -len(ext)]
    return name


def available_memory() -> int:
    """Bytes of memory available to a new allocation (MemAvailable), or a large number."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 1 << 40


def check_memory(
    source,
    size,
    bytes_per_voxel: int,
    downsample: int = 1,
    limit: int | None = None,
    *,
    raw_bytes: int | None = None,
) -> None:
    """Raise :class:`VolumeReadError` before any allocation if the run would not fit.

    ``size`` is the volume's (ni, nj, nk); the read holds ``raw_bytes`` (default: ``size``'s
    voxels times ``bytes_per_voxel``), the run :data:`WORKING_BYTES_PER_VOXEL` a voxel after
    ``downsample``."""
    n = int(np.prod([int(v) for v in size]))
    raw = n * bytes_per_voxel if raw_bytes is None else int(raw_bytes)
    need = raw + n * WORKING_BYTES_PER_VOXEL // max(int(downsample), 1) ** 3
    limit = available_memory() if limit is None else int(limit)
    if need > limit:
        dims = " x ".join(str(int(v)) for v in size)
        hint = int(np.ceil(((n * WORKING_BYTES_PER_VOXEL) / max(limit - raw, 1)) ** (1 / 3)))
        tip = (
            f"; try --downsample {max(hint, 2)}"
            if raw < limit
            else "; even its raw voxels do not fit, crop the scan first"
        )
        raise VolumeReadError(
            f"{source}: a {dims} volume needs about {need / 2**30:.1f} GB but only "
            f"{limit / 2**30:.1f} GB of memory is available{tip}"
        )


def read_volume(
    path: str | os.PathLike,
    *,
    series: str | None = None,
    downsample: int = 1,
    memory_limit: int | None = None,
    allow_gaps: bool = False,
) -> Volume:
    """Read a scan: a DICOM series folder or a NIfTI, NRRD or MetaImage file.

    Parameters
    ----------
    path : a folder of DICOM files, a DICOMDIR file, or a ``.nii``/``.nii.gz``/``.nrrd``/``.nhdr``/
        ``.mha``/``.mhd`` file (a single ``.dcm`` file reads the series it belongs to).
    series : DICOM series UID to read when the folder holds several (default: the largest
        that can be a scan; localizers, secondary captures, dose reports, RGB images and
        series of fewer than :data:`atlasseg.core.volumes.dicom.MIN_SLICES` slices never are).
    downsample : int >= 1
        Average blocks of ``downsample``^3 voxels right after reading (for scans too large
        for memory at full resolution).
    memory_limit : bytes the run may use (default: the system's available memory); the
        check happens before the voxels are read.
    allow_gaps : interpolate across more than two missing DICOM slices in a row instead of
        refusing the series.

    Returns
    -------
    Volume with the scan's grid (a DICOM series with gantry tilt, variable slice distances
    or missing slices resampled onto a regular one, said in ``geometry`` and ``notes``),
    values as stored after DICOM rescale (HU for CT).
    """
    import SimpleITK as sitk

    path = Path(path)
    downsample = int(downsample)
    if downsample < 1:
        raise VolumeReadError(f"--downsample must be an integer >= 1, got {downsample}")
    if not path.exists():
        raise VolumeReadError(f"{path}: no such file or folder")
    one_file = None
    if path.is_file() and path.name.lower().endswith(".dcm"):
        path, one_file = path.parent, path.resolve()
    geometry, notes, modality, uid, files = None, (), "", "", ()
    if path.is_dir() or is_dicomdir(path):
        info = _choose(path, series, one_file)
        uid, modality, geometry, files = info.uid, info.modality, info.geometry, info.files
        raw = _frames_nbytes(info)
        check_memory(path, geometry.grid_size, 4 if geometry.resampled else 2, downsample, memory_limit, raw_bytes=raw)
        img, notes = read_dicom_series(path, info, allow_gaps=allow_gaps)
    else:
        img, notes = _read_file(path, downsample, memory_limit)
    if img.GetDimension() != 3:
        raise VolumeReadError(f"{path}: a {img.GetDimension()}-D image, not a 3-D volume")
    if downsample > 1:
        img = sitk.BinShrink(img, [downsample] * 3)
    vol = from_sitk(img, source=str(path), series_uid=uid, modality=modality, geometry=geometry, notes=notes)
    return vol.with_array(vol.array, units=guess_units(vol.array, modality), dicom_files=files)


def _frames_nbytes(info: SeriesInfo) -> int | None:
    """Bytes the read of a multi-frame series holds (its decoded frames, their rescaled
    dtype, the resampled grid: :func:`atlasseg.core.volumes.dicom_enhanced.frames_nbytes`);
    None for single-frame slices."""
    heads = info.headers
    if not heads or not heads[0].frame or info.geometry is None:
        return None
    return frames_nbytes(heads, info.geometry.grid_size if info.geometry.resampled else None)


def _choose(folder: Path, series: str | None, one_file: Path | None) -> SeriesInfo:
    found = list_dicom_series(folder)
    if one_file is not None and series is None:  # the series this file belongs to
        series = next((s.uid for s in found if one_file in {Path(f).resolve() for f in s.files}), None)
    info = choose_series(found, folder, series, file=one_file)
    if info.size[2] < 2:
        raise VolumeReadError(f"{folder}: DICOM series {info.uid} has a single slice: a 2-D image, not a volume")
    return info


def _read_file(path: Path, downsample: int, memory_limit: int | None):
    """(SimpleITK image, notes) of a volume file, checked before and while ITK reads it."""
    import SimpleITK as sitk

    if path.stat().st_size == 0:
        raise VolumeReadError(f"{path}: file is empty")
    name = path.name.lower()
    if not any(name.endswith(ext) for ext in VOLUME_FORMATS):
        raise VolumeReadError(f"{path}: unknown volume format; use a DICOM folder or " + ", ".join(VOLUME_FORMATS))
    check_volume_file(path)
    reader = sitk.ImageFileReader()
    reader.SetFileName(str(path))
    with itk_messages() as messages:
        try:
            reader.ReadImageInformation()
        except RuntimeError as exc:
            raise VolumeReadError(f"{path}: cannot read: {_first_line(exc)}") from None
    size = reader.GetSize()
    if reader.GetDimension() < 3 or sum(1 for s in size[:3] if s > 1) < 3:
        raise VolumeReadError(f"{path}: a 2-D image ({' x '.join(map(str, size))}), not a 3-D volume")
    if reader.GetDimension() > 3:
        raise VolumeReadError(f"{path}: a {reader.GetDimension()}-D image; atlasseg reads 3-D scans")
    if reader.GetNumberOfComponents() != 1:
        raise VolumeReadError(
            f"{path}: {reader.GetNumberOfComponents()} values per voxel (colour or vector image); a scan has one"
        )
    check_memory(path, size, _pixel_bytes(reader), downsample, memory_limit)
    with itk_messages() as more:
        try:
            img = reader.Execute()
        except RuntimeError as exc:
            raise VolumeReadError(f"{path}: cannot read: {_first_line(exc)}") from None
    messages += more
    bad = lost_data(messages)
    if bad is not None:
        raise VolumeReadError(f"{path}: lost data on reading: {bad}")
    return img, tuple(f"{path}: {m}" for m in messages)


def read_labelmap(path: str | os.PathLike, *, names: str | os.PathLike | None = None) -> tuple[Volume, LabelTable]:
    """Read a label map: a Slicer ``.seg.nrrd`` (names, colours and label values from its
    segments; overlapping layers get new ids) or any integer volume (names from ``names``, a
    ``.ctbl`` beside the file, or defaults)."""
    from atlasseg.core.errors import MeshWriteError
    from atlasseg.core.io import read_color_table

    path = Path(path)
    if not path.exists():
        raise VolumeReadError(f"{path}: no such file or folder")
    table = None
    if path.is_file() and path.name.lower().endswith(".nrrd") and has_segments(path):
        vol, table = read_seg_nrrd(path)
    else:
        vol = read_volume(path)
        if vol.array.dtype.kind not in "iu":
            arr = vol.array
            if not np.all(arr == np.round(arr)):
                raise VolumeReadError(f"{path}: not a label map (the values are not integers)")
            vol = vol.with_array(arr.astype(np.int32))
        if vol.array.min() < 0:
            raise VolumeReadError(f"{path}: not a label map (negative values)")
    if names is not None:
        table = read_color_table(names)
    elif table is None:
        side = None
        with contextlib.suppress(MeshWriteError):
            side = labelmap_sidecar(path) if not path.is_dir() else None
        table = read_color_table(side) if side is not None and side.exists() else LabelTable()
    present = set(int(v) for v in np.unique(vol.array)) - {0}
    return vol, table.completed_for(present, warn=False)


def _pixel_bytes(reader) -> int:
    import SimpleITK as sitk

    bytes_of = {
        sitk.sitkUInt8: 1,
        sitk.sitkInt8: 1,
        sitk.sitkUInt16: 2,
        sitk.sitkInt16: 2,
        sitk.sitkUInt32: 4,
        sitk.sitkInt32: 4,
        sitk.sitkFloat32: 4,
        sitk.sitkFloat64: 8,
        sitk.sitkUInt64: 8,
        sitk.sitkInt64: 8,
    }
    return bytes_of.get(reader.GetPixelID(), 8) * max(reader.GetNumberOfComponents(), 1)

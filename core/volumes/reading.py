"""Reading scans (DICOM series, NIfTI, NRRD, MetaImage) and writing label maps.

Everything goes through SimpleITK, which sorts DICOM slices by position, applies the rescale
slope and intercept (so CT comes out in Hounsfield units) and keeps spacing, origin and the
direction cosines, oblique ones included.

Frame and array order
---------------------
A :class:`Volume` keeps the scan's own grid exactly. ``array`` is indexed ``[k, j, i]`` (C
order, ``i`` fastest: the order of SimpleITK's ``GetArrayFromImage`` and of VTK image data).
``spacing`` and ``origin`` are given along ``(i, j, k)``; column ``d`` of ``direction`` is the
unit LPS direction of index axis ``d``. The voxel centre ``(i, j, k)`` lies at::

    origin + direction @ (spacing * (i, j, k))      (LPS millimetres, as DICOM and Slicer)

NIfTI stores RAS; SimpleITK converts it to LPS on reading and back on writing.

Label maps
----------
``.seg.nrrd``: a 3D Slicer segmentation (one layer, ``Segment<N>_Name/_Color/_LabelValue``
keys, written with ``slicerio``); ``.nii.gz`` / ``.nii`` plus a ``.ctbl`` colour table beside
it; ``.nrrd`` (a plain label volume, also with a ``.ctbl``). Every write is atomic: the file is
written in a temporary folder beside the target and renamed over it when complete.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from atlasseg.core.errors import AtlassegError, MeshWriteError
from atlasseg.core.mesh import LabelTable

VOLUME_FORMATS = (".nii.gz", ".nii", ".nrrd", ".nhdr", ".mha", ".mhd")
LABELMAP_FORMATS = (".seg.nrrd", ".nii.gz", ".nii", ".nrrd")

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
    """

    array: np.ndarray
    spacing: np.ndarray
    origin: np.ndarray
    direction: np.ndarray = field(default_factory=lambda: np.eye(3))
    units: str = "raw"
    source: str = ""
    series_uid: str = ""
    modality: str = ""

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

    def __repr__(self) -> str:
        ni, nj, nk = self.size
        return (f"Volume(size={ni}x{nj}x{nk}, spacing={tuple(np.round(self.spacing, 4))}, "
                f"dtype={self.array.dtype}, units={self.units})")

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

    def with_array(self, array: np.ndarray, **changes) -> "Volume":
        """The same grid with other voxel values (e.g. a label map)."""
        array = np.asarray(array)
        if array.shape != self.array.shape:
            raise VolumeError(f"array shape {array.shape} is not the volume's {self.array.shape}")
        kw = dict(spacing=self.spacing, origin=self.origin, direction=self.direction, units=self.units,
                  source=self.source, series_uid=self.series_uid, modality=self.modality)
        kw.update(changes)
        return Volume(array, **kw)

    def same_grid(self, other: "Volume") -> bool:
        """True when ``other`` has exactly this size, spacing, origin and direction."""
        return (self.array.shape == other.array.shape and np.array_equal(self.spacing, other.spacing)
                and np.array_equal(self.origin, other.origin)
                and np.array_equal(self.direction, other.direction))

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


def from_sitk(img, *, units: str | None = None, source: str = "", series_uid: str = "",
              modality: str = "") -> Volume:
    """A :class:`Volume` from a 3-D scalar SimpleITK image (units guessed if not given)."""
    import SimpleITK as sitk

    if img.GetDimension() != 3:
        raise VolumeReadError(f"{source or 'image'}: a {img.GetDimension()}-D image, not a 3-D volume")
    if img.GetNumberOfComponentsPerPixel() != 1:
        raise VolumeReadError(f"{source or 'image'}: {img.GetNumberOfComponentsPerPixel()} values per "
                              "voxel (colour or vector image); a scan has one")
    arr = sitk.GetArrayFromImage(img)
    vol = Volume(arr, np.array(img.GetSpacing()), np.array(img.GetOrigin()),
                 np.array(img.GetDirection()).reshape(3, 3), source=source, series_uid=series_uid,
                 modality=modality)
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


# ---------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------
def is_volume_path(path: str | os.PathLike) -> bool:
    """True for a folder (a DICOM series) or a file with a volume extension."""
    p = Path(path)
    name = p.name.lower()
    return p.is_dir() or any(name.endswith(ext) for ext in VOLUME_FORMATS) or name.endswith(".dcm")


def volume_stem(path: str | os.PathLike) -> str:
    """The name of a scan without its volume extension (``ct.nii.gz`` -> ``ct``)."""
    name = Path(path).name
    for ext in (".seg.nrrd",) + VOLUME_FORMATS + (".dcm",):
        if name.lower().endswith(ext):
            return name[: -len(ext)]
    return name


@dataclass(frozen=True)
class SeriesInfo:
    """One DICOM series of a folder: UID, file count, size (i, j, k), modality, description."""

    uid: str
    files: tuple[str, ...]
    size: tuple[int, int, int]
    modality: str = ""
    description: str = ""

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.size))


def _quiet_sitk():
    import SimpleITK as sitk

    sitk.ProcessObject.SetGlobalWarningDisplay(False)
    return sitk


def list_dicom_series(folder: str | os.PathLike) -> list[SeriesInfo]:
    """Every DICOM series in ``folder`` (not its subfolders), largest first."""
    sitk = _quiet_sitk()
    folder = Path(folder)
    if not folder.is_dir():
        raise VolumeReadError(f"{folder}: no such folder")
    try:
        uids = sitk.ImageSeriesReader.GetGDCMSeriesIDs(str(folder))
    except RuntimeError:
        uids = ()
    out = []
    for uid in uids:
        files = tuple(sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(folder), uid))
        if not files:
            continue
        reader = sitk.ImageFileReader()
        reader.SetFileName(files[0])
        try:
            reader.ReadImageInformation()
        except RuntimeError:
            continue
        sx, sy = reader.GetSize()[:2]

        def tag(key: str) -> str:
            return reader.GetMetaData(key).strip() if reader.HasMetaDataKey(key) else ""

        out.append(SeriesInfo(uid, files, (int(sx), int(sy), len(files)), tag("0008|0060"), tag("0008|103e")))
    out.sort(key=lambda s: -s.n_voxels)
    return out


def choose_series(series: list[SeriesInfo], folder, uid: str | None = None) -> SeriesInfo:
    """The series named by ``uid``, or the largest one; several of the largest size need a UID."""
    if not series:
        raise VolumeReadError(f"{folder}: no DICOM series found in this folder (not a DICOM folder?)")
    if uid is not None:
        for s in series:
            if s.uid == uid:
                return s
        raise VolumeReadError(f"{folder}: no DICOM series {uid}; it has "
                              + ", ".join(s.uid for s in series))
    ties = [s for s in series if s.n_voxels == series[0].n_voxels]
    if len(ties) > 1:
        raise VolumeReadError(
            f"{folder}: {len(ties)} DICOM series of the same size ({' x '.join(map(str, ties[0].size))}); "
            f"choose one with --series UID: {', '.join(s.uid for s in ties)}")
    return series[0]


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


def check_memory(source, size, bytes_per_voxel: int, downsample: int = 1,
                 limit: int | None = None) -> None:
    """Raise :class:`VolumeReadError` before any allocation if the run would not fit."""
    n = int(np.prod([int(v) for v in size]))
    need = n * bytes_per_voxel + n * WORKING_BYTES_PER_VOXEL // max(int(downsample), 1) ** 3
    limit = available_memory() if limit is None else int(limit)
    if need > limit:
        dims = " x ".join(str(int(v)) for v in size)
        hint = int(np.ceil(((n * WORKING_BYTES_PER_VOXEL) / max(limit - n * bytes_per_voxel, 1)) ** (1 / 3)))
        tip = (f"; try --downsample {max(hint, 2)}" if n * bytes_per_voxel < limit
               else "; even its raw voxels do not fit, crop the scan first")
        raise VolumeReadError(
            f"{source}: a {dims} volume needs about {need / 2**30:.1f} GB but only "
            f"{limit / 2**30:.1f} GB of memory is available{tip}")


def read_volume(path: str | os.PathLike, *, series: str | None = None, downsample: int = 1,
                memory_limit: int | None = None) -> Volume:
    """Read a scan: a DICOM series folder or a NIfTI, NRRD or MetaImage file.

    Parameters
    ----------
    path : a folder of DICOM files, or a ``.nii``/``.nii.gz``/``.nrrd``/``.nhdr``/``.mha``/``.mhd``
        file (a single ``.dcm`` file reads the series it belongs to).
    series : DICOM series UID to read when the folder holds several (default: the largest).
    downsample : int >= 1
        Average blocks of ``downsample``^3 voxels right after reading (for scans too large
        for memory at full resolution).
    memory_limit : bytes the run may use (default: the system's available memory); the
        check happens before the voxels are read.

    Returns
    -------
    Volume with the scan's grid, values as stored after DICOM rescale (HU for CT).
    """
    sitk = _quiet_sitk()
    path = Path(path)
    downsample = int(downsample)
    if downsample < 1:
        raise VolumeReadError(f"--downsample must be an integer >= 1, got {downsample}")
    if not path.exists():
        raise VolumeReadError(f"{path}: no such file or folder")
    one_file = None
    if path.is_file() and path.name.lower().endswith(".dcm"):
        path, one_file = path.parent, path.resolve()
    modality, uid = "", ""
    if path.is_dir():
        found = list_dicom_series(path)
        if one_file is not None and series is None:  # the series this file belongs to
            series = next((s.uid for s in found if one_file in {Path(f).resolve() for f in s.files}), None)
        info = choose_series(found, path, series)
        uid, modality = info.uid, info.modality
        if len(info.files) < 2:
            raise VolumeReadError(f"{path}: DICOM series {uid} has a single slice: a 2-D image, not a volume")
        first = sitk.ImageFileReader()
        first.SetFileName(info.files[0])
        first.ReadImageInformation()
        check_memory(path, info.size, _pixel_bytes(first), downsample, memory_limit)
        reader = sitk.ImageSeriesReader()
        reader.SetFileNames(list(info.files))
        try:
            img = reader.Execute()
        except RuntimeError as exc:
            raise VolumeReadError(f"{path}: cannot read DICOM series {uid}: {_first_line(exc)}") from None
    else:
        if path.stat().st_size == 0:
            raise VolumeReadError(f"{path}: file is empty")
        name = path.name.lower()
        if not any(name.endswith(ext) for ext in VOLUME_FORMATS):
            raise VolumeReadError(f"{path}: unknown volume format; use a DICOM folder or "
                                  + ", ".join(VOLUME_FORMATS))
        reader = sitk.ImageFileReader()
        reader.SetFileName(str(path))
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
            raise VolumeReadError(f"{path}: {reader.GetNumberOfComponents()} values per voxel (colour "
                                  "or vector image); a scan has one")
        check_memory(path, size, _pixel_bytes(reader), downsample, memory_limit)
        try:
            img = reader.Execute()
        except RuntimeError as exc:
            raise VolumeReadError(f"{path}: cannot read: {_first_line(exc)}") from None
    if img.GetDimension() != 3:
        raise VolumeReadError(f"{path}: a {img.GetDimension()}-D image, not a 3-D volume")
    if downsample > 1:
        img = sitk.BinShrink(img, [downsample] * 3)
    vol = from_sitk(img, source=str(path), series_uid=uid, modality=modality)
    return vol.with_array(vol.array, units=guess_units(vol.array, modality))


def _pixel_bytes(reader) -> int:
    import SimpleITK as sitk

    bytes_of = {sitk.sitkUInt8: 1, sitk.sitkInt8: 1, sitk.sitkUInt16: 2, sitk.sitkInt16: 2,
                sitk.sitkUInt32: 4, sitk.sitkInt32: 4, sitk.sitkFloat32: 4, sitk.sitkFloat64: 8,
                sitk.sitkUInt64: 8, sitk.sitkInt64: 8}
    return bytes_of.get(reader.GetPixelID(), 8) * max(reader.GetNumberOfComponents(), 1)


def _first_line(exc: BaseException) -> str:
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    for ln in lines:  # ITK messages: "... Description: <the reason>"
        if "Description:" in ln:
            return ln.split("Description:", 1)[1].strip()
    return lines[-1] if lines else type(exc).__name__


# ---------------------------------------------------------------------------------------
# label maps
# ---------------------------------------------------------------------------------------
def labelmap_format(path: str | os.PathLike) -> str:
    """The label-map format of ``path`` (one of :data:`LABELMAP_FORMATS`) or an error."""
    name = Path(path).name.lower()
    for ext in LABELMAP_FORMATS:
        if name.endswith(ext):
            return ext
    raise MeshWriteError(f"cannot write {path}: unknown label-map format; use "
                         + ", ".join(LABELMAP_FORMATS))


def labelmap_sidecar(path: str | os.PathLike) -> Path | None:
    """The ``.ctbl`` written beside a ``.nii.gz``/``.nii``/``.nrrd`` label map (None for .seg.nrrd)."""
    ext = labelmap_format(path)
    if ext == ".seg.nrrd":
        return None
    path = Path(path)
    return path.with_name(path.name[: -len(ext)] + ".ctbl")


def check_labelmap_output(path: str | os.PathLike) -> None:
    """Refuse, before any work, a label-map path of unknown format or not writable."""
    from atlasseg.core.io import check_writable

    labelmap_format(path)
    check_writable(path)
    side = labelmap_sidecar(path)
    if side is not None:
        check_writable(side)


@contextlib.contextmanager
def _atomic_named(path: Path) -> Iterator[Path]:
    """Yield ``tmpdir/<path.name>`` beside ``path`` (writers see the real name and extension);
    rename it over ``path`` when the block succeeds, remove it otherwise."""
    from atlasseg.core.io import check_writable

    path = check_writable(path)
    tmpdir = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmpdir", dir=path.parent))
    tmp = tmpdir / path.name
    try:
        yield tmp
        if not tmp.exists() or tmp.stat().st_size == 0:
            raise MeshWriteError(f"cannot write {path}: the writer produced no data")
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        with contextlib.suppress(OSError):
            mode = path.stat().st_mode & 0o777 if path.exists() else 0o666 & ~_umask()
            os.chmod(tmp, mode)
        os.replace(tmp, path)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _label_dtype(labels: np.ndarray) -> np.dtype:
    top = int(labels.max()) if labels.size else 0
    return np.dtype(np.uint8) if top < 256 else np.dtype(np.uint16) if top < 65536 else np.dtype(np.int32)


def write_labelmap(labelmap: Volume, table: LabelTable, path: str | os.PathLike) -> Path:
    """Write a label map (a :class:`Volume` of integer labels, 0 = background) atomically.

    ``.seg.nrrd`` is a Slicer segmentation: one segment per label of ``table`` present in the
    map (``Segment<N>_Name``, ``_Color`` (0-1 floats), ``_LabelValue`` = the label id,
    ``_Layer`` 0, ``_Extent``). ``.nii.gz``/``.nii``/``.nrrd`` hold the label ids with a
    Slicer ``.ctbl`` beside them. The grid (size, spacing, origin, direction) is kept exactly.
    """
    import SimpleITK as sitk

    from atlasseg.core.io import write_color_table

    path = Path(path)
    ext = labelmap_format(path)
    labels = np.asarray(labelmap.array)
    if labels.dtype.kind not in "iu":
        raise MeshWriteError(f"cannot write {path}: label maps hold integers, got {labels.dtype}")
    if labels.size and labels.min() < 0:
        raise MeshWriteError(f"cannot write {path}: label ids must be >= 0")
    labels = labels.astype(_label_dtype(labels), copy=False)
    present = set(int(v) for v in np.unique(labels)) - {0}
    table = table.completed_for(present, warn=False)
    try:
        if ext == ".seg.nrrd":
            _write_seg_nrrd(labelmap.with_array(labels), table, present, path)
        else:
            with _atomic_named(path) as tmp:
                img = labelmap.with_array(labels).to_sitk()
                sitk.WriteImage(img, str(tmp), True)
            write_color_table(LabelTable(tuple(lab for lab in table if lab.id in present)),
                              labelmap_sidecar(path))
    except RuntimeError as exc:
        raise MeshWriteError(f"cannot write {path}: {_first_line(exc)}") from None
    except OSError as exc:
        raise MeshWriteError(f"cannot write {path}: {exc.strerror or exc}") from None
    return path


def _write_seg_nrrd(labelmap: Volume, table: LabelTable, present: set[int], path: Path) -> None:
    import slicerio
    from scipy import ndimage

    labels = labelmap.array
    boxes = ndimage.find_objects(labels)
    segments = []
    for lab in table:
        if lab.id not in present:
            continue
        box = boxes[lab.id - 1]  # slices along (k, j, i)
        kz, jy, ix = box
        segments.append({
            "id": f"Segment_{lab.id}",
            "name": lab.name,
            "color": [round(c / 255.0, 6) for c in lab.color],
            "labelValue": int(lab.id),
            "layer": 0,
            "extent": [ix.start, ix.stop - 1, jy.start, jy.stop - 1, kz.start, kz.stop - 1],
            "nameAutoGenerated": False,
            "colorAutoGenerated": False,
        })
    seg = {
        "voxels": labels.transpose(2, 1, 0),  # (i, j, k), written in Fortran order
        "ijkToLPS": labelmap.ijk_to_lps,
        "segments": segments,
        "containedRepresentationNames": ["Binary labelmap"],
        "masterRepresentation": "Binary labelmap",
    }
    with _atomic_named(path) as tmp:
        slicerio.write_segmentation(str(tmp), seg, compression_level=1)


def read_labelmap(path: str | os.PathLike, *, names: str | os.PathLike | None = None) -> tuple[Volume, LabelTable]:
    """Read a label map: a Slicer ``.seg.nrrd`` (names, colours and label values from its
    segments; overlapping layers get new ids) or any integer volume (names from ``names``, a
    ``.ctbl`` beside the file, or defaults)."""
    from atlasseg.core.io import read_color_table

    path = Path(path)
    if not path.exists():
        raise VolumeReadError(f"{path}: no such file or folder")
    table = None
    if path.is_file() and path.name.lower().endswith(".nrrd") and _has_segments(path):
        vol, table = _read_seg_nrrd(path)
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


def _has_segments(path: Path) -> bool:
    with open(path, "rb") as fh:
        head = fh.read(65536)
    return b"Segment0_" in head


def _read_seg_nrrd(path: Path) -> tuple[Volume, LabelTable]:
    import slicerio

    from atlasseg.core.mesh import Label

    try:
        seg = slicerio.read_segmentation(str(path))
    except Exception as exc:  # slicerio/pynrrd raise many types on corrupt files
        raise VolumeReadError(f"{path}: cannot read the segmentation: {exc}") from None
    vox = np.asarray(seg["voxels"])
    m = np.asarray(seg["ijkToLPS"], dtype=np.float64)
    cols = m[:3, :3]
    spacing = np.linalg.norm(cols, axis=0)
    layers = vox if vox.ndim == 4 else vox[np.newaxis]
    shape = layers.shape[1:]  # (i, j, k)
    out = np.zeros(shape, dtype=np.int32)
    labels = []
    segments = seg.get("segments", [])
    multi = layers.shape[0] > 1
    for n, s in enumerate(segments):
        value = int(s.get("labelValue", n + 1))
        layer = int(s.get("layer", 0))
        lid = n + 1 if multi else value
        out[layers[layer] == value] = lid
        color = tuple(int(round(255 * float(c))) for c in s.get("color", (0.5, 0.5, 0.5))[:3])
        labels.append(Label(lid, s.get("name") or f"segment {lid}", color))
    vol = Volume(out.transpose(2, 1, 0), spacing, m[:3, 3], cols / spacing[None, :], source=str(path))
    return vol, LabelTable(tuple(labels))

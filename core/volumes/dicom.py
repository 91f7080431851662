"""DICOM series: finding them in a folder, checking their slice geometry, reading them.

The slices of a series are not a volume until their geometry is checked (as dcm2niix does,
``console/nii_dicom_batch.cpp``). Every slice's header is read with pydicom: its
ImagePositionPatient (IPP), ImageOrientationPatient (IOP), size and pixel spacing.

* The slices are sorted by the distance of their IPP along the slice normal ``n = row x col``.
* **Gantry tilt**: the IPPs step along a line that is not ``n`` (each slice is shifted in its
  own plane). The tilt is the angle between that line and ``n``.
* **Variable slice distance**: the distances between neighbours along ``n`` differ (e.g. 4 mm,
  then 7 mm).
* **Gaps**: a distance more than 1.5x the median of its neighbours' (up to 3 on each side) is
  a missing slice; ``round(distance / that median) - 1`` slices are missing there. Up to
  :data:`MAX_INTERPOLATED_GAP` in a row are interpolated with a warning; more are refused
  unless ``allow_gaps``.

When any of these is present the slices are resampled onto a regular grid in LPS mm: axes
``(row, col, n)``, the in-plane spacing kept, the slice spacing the median distance, the
in-plane field the union of all slices' footprints. Each output voxel's point is projected
along ``n`` onto the two slices around it, sampled bilinearly in each (the shift of a tilted
slice is applied there) and blended linearly by its distance to them. What was found and done
is a :class:`SliceGeometry`, kept on the :class:`~atlasseg.core.volumes.volume.Volume`.

Series that are not the scan (localizers/scouts, secondary captures, dose reports and other
non-image objects, RGB images, multi-frame objects without per-frame geometry and series of
fewer than :data:`MIN_SLICES` slices) are listed but never chosen. An enhanced (multi-frame)
CT file is read frame by frame (:mod:`atlasseg.core.volumes.dicom_enhanced`): each frame is a
slice record like a single-frame file's, and each multi-frame instance of a series is listed
as a series of its own (same UID), the largest chosen.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from atlasseg.core.volumes.volume import VolumeReadError

MIN_SLICES = 5
MAX_INTERPOLATED_GAP = 2
GAP_FACTOR = 1.5
#: in-plane shift (mm) of a slice, and spread of the distances (fraction of the median),
#: below which the series counts as regular (the rounding of IPP strings)
SHIFT_TOL_MM = 0.01
DISTANCE_TOL = 0.01
_DUPLICATE_MM = 1e-3
_NEIGHBOURS = 3

TRANSFER_SYNTAXES = {
    "1.2.840.10008.1.2": "Implicit VR Little Endian",
    "1.2.840.10008.1.2.1": "Explicit VR Little Endian",
    "1.2.840.10008.1.2.2": "Explicit VR Big Endian",
    "1.2.840.10008.1.2.1.99": "Deflated Explicit VR Little Endian",
    "1.2.840.10008.1.2.4.50": "JPEG Baseline",
    "1.2.840.10008.1.2.4.51": "JPEG Extended",
    "1.2.840.10008.1.2.4.57": "JPEG Lossless",
    "1.2.840.10008.1.2.4.70": "JPEG Lossless SV1",
    "1.2.840.10008.1.2.4.80": "JPEG-LS Lossless",
    "1.2.840.10008.1.2.4.81": "JPEG-LS Near-Lossless",
    "1.2.840.10008.1.2.4.90": "JPEG 2000 Lossless",
    "1.2.840.10008.1.2.4.91": "JPEG 2000",
    "1.2.840.10008.1.2.4.201": "HTJ2K Lossless",
    "1.2.840.10008.1.2.4.203": "HTJ2K",
    "1.2.840.10008.1.2.4.110": "JPEG XL Lossless",
    "1.2.840.10008.1.2.4.111": "JPEG XL JPEG Recompression",
    "1.2.840.10008.1.2.4.112": "JPEG XL",
    "1.2.840.10008.1.2.5": "RLE Lossless",
}
NATIVE_SYNTAXES = frozenset(list(TRANSFER_SYNTAXES)[:4])
_NOT_IMAGE_SOP = {
    "1.2.840.10008.5.1.4.1.1.7": "secondary capture",
    "1.2.840.10008.5.1.4.1.1.7.1": "secondary capture",
    "1.2.840.10008.5.1.4.1.1.7.2": "secondary capture",
    "1.2.840.10008.5.1.4.1.1.7.3": "secondary capture",
    "1.2.840.10008.5.1.4.1.1.7.4": "secondary capture",
    "1.2.840.10008.5.1.4.1.1.481.2": "RT dose",
    "1.2.840.10008.5.1.4.1.1.104.1": "encapsulated PDF",
    "1.2.840.10008.5.1.4.1.1.66.4": "segmentation",
}
_NOT_IMAGE_MODALITY = {
    "SR": "structured report",
    "RTDOSE": "RT dose",
    "RTSTRUCT": "RT structure set",
    "PR": "presentation state",
    "KO": "key object",
    "SEG": "segmentation",
    "REG": "registration",
    "DOC": "document",
}


# ---------------------------------------------------------------------------------------
# records
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SliceHeader:
    """What one DICOM file says about its slice (positions in LPS mm)."""

    file: str
    series_uid: str
    position: tuple[float, ...] | None
    orientation: tuple[float, ...] | None
    rows: int
    columns: int
    pixel_spacing: tuple[float, float]  # (between rows, between columns) as DICOM orders them
    samples: int = 1
    frames: int = 1
    image_type: tuple[str, ...] = ()
    sop_class: str = ""
    transfer_syntax: str = ""
    modality: str = ""
    description: str = ""
    frame: int = 0  # 1-based frame number of a multi-frame file's frame; 0 for a single-frame file
    instance: str = ""  # a multi-frame frame's instance: its ConcatenationUID, or its file
    rescale: tuple[float, float] | None = None  # (slope, intercept) a frame applies itself
    #: (BitsAllocated, BitsStored, PixelRepresentation) as the file's header gives them
    pixel_format: tuple[int, int, int] | None = None

    @property
    def where(self) -> str:
        """The file, and the frame number for a frame of a multi-frame file."""
        return f"{self.file} (frame {self.frame})" if self.frame else self.file


@dataclass(frozen=True)
class Gap:
    """Missing slices between sorted slices ``after`` and ``after + 1`` (``files``: theirs,
    with the frame numbers in a multi-frame file)."""

    after: int
    missing: int
    distance: float
    expected: float
    files: tuple[str, str]


@dataclass(frozen=True)
class SliceGeometry:
    """The geometry of a DICOM series and what reading it did.

    ``tilt_deg`` is the gantry tilt (0 when the positions step along the slice normal);
    ``distances`` the distances (mm) between sorted neighbours along the normal;
    ``resampled`` whether the slices were put on a new regular grid, ``grid_size``
    (ni, nj, nk) and ``grid_spacing`` (mm along i, j, k) that grid (or the stored one).
    """

    n_slices: int
    tilt_deg: float
    distances: tuple[float, ...]
    median_distance: float
    gaps: tuple[Gap, ...] = ()
    resampled: bool = False
    grid_size: tuple[int, int, int] = (0, 0, 0)
    grid_spacing: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def distinct_distances(self) -> list[tuple[float, int]]:
        """(distance rounded to 0.01 mm, how many) pairs, in the order first met."""
        out: dict[float, int] = {}
        for d in self.distances:
            key = round(float(d), 2)
            out[key] = out.get(key, 0) + 1
        return list(out.items())

    @property
    def variable(self) -> bool:
        d = np.asarray(self.distances)
        return bool(d.size and d.max() - d.min() > max(SHIFT_TOL_MM, DISTANCE_TOL * self.median_distance))

    @property
    def tilted(self) -> bool:
        return self.tilt_deg > 0.01

    def describe(self) -> str:
        """One line: the tilt, the slice distances, the gaps and the grid used."""
        dist = ", ".join(f"{d:g} mm" + (f" x{n}" if n > 1 else "") for d, n in self.distinct_distances)
        parts = [
            f"{self.n_slices} slices",
            f"gantry tilt {self.tilt_deg:.2f} deg",
            f"slice distances {dist}",
        ]
        for g in self.gaps:
            parts.append(
                f"{g.missing} missing slice{'s' if g.missing > 1 else ''} after slice {g.after + 1} "
                f"({g.distance:.3g} mm where {g.expected:.3g} mm was expected)"
            )
        grid = " x ".join(map(str, self.grid_size)) + " at " + " x ".join(f"{s:.4g}" for s in self.grid_spacing) + " mm"
        parts.append(("resampled onto a regular " + grid) if self.resampled else "regular grid " + grid)
        return "; ".join(parts)

    def as_dict(self) -> dict:
        return {
            "slices": self.n_slices,
            "tilt_deg": round(self.tilt_deg, 4),
            "slice_distances_mm": [d for d, _ in self.distinct_distances],
            "median_distance_mm": round(self.median_distance, 4),
            "gaps": [
                {
                    "after_slice": g.after + 1,
                    "missing": g.missing,
                    "distance_mm": round(g.distance, 4),
                    "files": list(g.files),
                }
                for g in self.gaps
            ],
            "resampled": self.resampled,
            "grid_size": list(self.grid_size),
            "grid_spacing_mm": [round(s, 6) for s in self.grid_spacing],
        }


@dataclass(frozen=True)
class SeriesInfo:
    """One DICOM series of a folder.

    ``files`` are sorted along the slice normal when the geometry could be worked out (a
    multi-frame instance's file, or its concatenation's files, once each); ``size`` is
    (columns, rows, slices); ``excluded`` says why the series is never chosen
    as the scan (empty for a candidate); ``problem`` why it cannot be read as a volume;
    ``geometry`` the slice geometry (None when ``problem`` is set or it is excluded);
    ``headers`` the slices' (or frames') headers, sorted like ``files``.
    """

    uid: str
    files: tuple[str, ...]
    size: tuple[int, int, int]
    modality: str = ""
    description: str = ""
    excluded: str = ""
    problem: str = ""
    geometry: SliceGeometry | None = field(default=None, compare=False)
    transfer_syntax: str = ""
    headers: tuple[SliceHeader, ...] = field(default=(), compare=False, repr=False)

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.size))


# ---------------------------------------------------------------------------------------
# headers
# ---------------------------------------------------------------------------------------
def _floats(value, n: int) -> tuple[float, ...] | None:
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        return None
    return out if len(out) == n and all(np.isfinite(out)) else None


def read_header(path: str | os.PathLike) -> SliceHeader | None:
    """The header of one DICOM file (pixels not read; its first frame's for a multi-frame file),
    or None for a file that is not DICOM.

    A file that starts like DICOM (or ends in ``.dcm``) but cannot be parsed, or whose pixel
    data is shorter than its header says, raises :class:`VolumeReadError` naming it."""
    heads = read_headers(path)
    return heads[0] if heads else None


def read_headers(path: str | os.PathLike) -> list[SliceHeader] | None:
    """The slice records of one DICOM file: one for a single-frame file, one per frame for an
    enhanced multi-frame file (:func:`atlasseg.core.volumes.dicom_enhanced.frame_headers`);
    None for a file that is not DICOM. Damaged files raise as :func:`read_header` says."""
    import pydicom
    from pydicom.errors import InvalidDicomError

    path = Path(path)
    try:
        ds = pydicom.dcmread(path, defer_size=1024)
    except InvalidDicomError:
        if _looks_like_dicom(path):
            raise VolumeReadError(f"{path}: unreadable DICOM slice (not a valid DICOM file)") from None
        return None
    except Exception as exc:  # noqa: BLE001 - pydicom raises many types on damaged files
        if not _looks_like_dicom(path):
            return None
        raise VolumeReadError(f"{path}: unreadable DICOM slice ({type(exc).__name__}: {exc})") from None
    from atlasseg.core.volumes.dicom_enhanced import frame_headers, has_frame_geometry

    try:
        head = _header_of(path, ds)
        return frame_headers(ds, head) if has_frame_geometry(ds) else [head]
    except (AttributeError, TypeError, ValueError, KeyError) as exc:
        raise VolumeReadError(f"{path}: unreadable DICOM slice ({exc})") from None


def _looks_like_dicom(path: Path) -> bool:
    if path.name.lower().endswith(".dcm"):
        return True
    with open(path, "rb") as fh:
        head = fh.read(132)
    return head[128:132] == b"DICM"


def _header_of(path: Path, ds) -> SliceHeader:
    from atlasseg.core.volumes.dicom_enhanced import pixel_format

    meta = getattr(ds, "file_meta", None)
    syntax = str(getattr(meta, "TransferSyntaxUID", "") or "1.2.840.10008.1.2")
    spacing = _floats(ds.get("PixelSpacing"), 2) or (1.0, 1.0)
    rows, cols = int(ds.get("Rows") or 0), int(ds.get("Columns") or 0)
    samples = int(ds.get("SamplesPerPixel") or 1)
    frames = int(ds.get("NumberOfFrames") or 1)
    image_type = tuple(str(v).upper() for v in (ds.get("ImageType") or ()))
    raw = ds.get_item(0x7FE00010, keep_deferred=True)
    if rows and cols and raw is None and not ds.get("FloatPixelData"):
        raise VolumeReadError(f"{path}: unreadable DICOM slice (no pixel data)")
    if raw is not None and syntax in NATIVE_SYNTAXES:
        need = rows * cols * samples * frames * int(ds.get("BitsAllocated") or 16) // 8
        length = getattr(raw, "length", None)
        if length is None:
            length = len(raw.value or b"")
        tell = getattr(raw, "value_tell", None)
        if length < need or (tell is not None and tell + min(length, need) > path.stat().st_size):
            raise VolumeReadError(
                f"{path}: unreadable DICOM slice (its pixel data is cut short: "
                f"{rows} x {cols} pixels need {need} bytes)"
            )
    return SliceHeader(
        file=str(path),
        series_uid=str(ds.get("SeriesInstanceUID") or ""),
        position=_floats(ds.get("ImagePositionPatient"), 3),
        orientation=_floats(ds.get("ImageOrientationPatient"), 6),
        rows=rows,
        columns=cols,
        pixel_spacing=(float(spacing[0]), float(spacing[1])),
        samples=samples,
        frames=frames,
        image_type=image_type,
        sop_class=str(ds.get("SOPClassUID") or ""),
        transfer_syntax=syntax,
        modality=str(ds.get("Modality") or "").strip(),
        description=str(ds.get("SeriesDescription") or "").strip(),
        pixel_format=pixel_format(ds),
    )


def syntax_name(uid: str) -> str:
    """The transfer syntax's name (its UID if unknown)."""
    return TRANSFER_SYNTAXES.get(uid, uid)


def _is_localizer(head: SliceHeader) -> bool:
    return "LOCALIZER" in head.image_type or "SCOUT" in head.image_type


def not_the_volume(first: SliceHeader, n_files: int) -> str:
    """Why a series is never chosen as the scan ('' for a candidate)."""
    if _is_localizer(first):
        return "localizer"
    if first.sop_class in _NOT_IMAGE_SOP:
        return _NOT_IMAGE_SOP[first.sop_class]
    if first.sop_class.startswith("1.2.840.10008.5.1.4.1.1.88."):
        return "structured report"
    if first.modality.upper() in _NOT_IMAGE_MODALITY:
        return _NOT_IMAGE_MODALITY[first.modality.upper()]
    if "dose report" in first.description.lower() or "DOSE_INFO" in first.image_type:
        return "dose report"
    if not (first.rows and first.columns):
        return "no image"
    if first.samples != 1:
        return f"colour image ({first.samples} samples per pixel)"
    if first.frames > 1 and not first.frame:
        return f"multi-frame object ({first.frames} frames without per-frame positions)"
    if n_files < MIN_SLICES:
        return f"{n_files} slice{'s' if n_files > 1 else ''} only"
    return ""


# ---------------------------------------------------------------------------------------
# slice geometry
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class GridPlan:
    """How the sorted slices map onto the output grid.

    ``order`` (n,) sorts the headers along the normal; ``s`` (n,) their distances along it
    from the first sorted slice, ``u``, ``v`` (n,) their in-plane shifts along the row and
    column directions (mm); ``axes`` (3, 3) columns row, col, normal; ``origin`` (3,) the LPS
    point of output voxel (0, 0, 0); ``corner`` (2,) its (u, v); ``pixel`` (2,) mm between
    columns and between rows.
    """

    order: np.ndarray
    geometry: SliceGeometry
    s: np.ndarray
    u: np.ndarray
    v: np.ndarray
    axes: np.ndarray
    origin: np.ndarray
    corner: np.ndarray
    pixel: np.ndarray
    files: tuple[str, ...]


def _check_alike(heads: list[SliceHeader]) -> None:
    """Every slice placed, of the series' usual size, orientation and pixel spacing (the
    values most slices have); the odd slice is named."""
    from collections import Counter

    for h in heads:
        if h.position is None or h.orientation is None:
            what = "PlanePositionSequence/PlaneOrientationSequence" if h.frame else "ImagePositionPatient/Orientation"
            raise VolumeReadError(f"{h.where}: no {what}; the slice cannot be placed")
    size = Counter((h.columns, h.rows) for h in heads).most_common(1)[0][0]
    iop = Counter(tuple(np.round(h.orientation, 3)) for h in heads).most_common(1)[0][0]
    pixel = Counter(tuple(np.round(h.pixel_spacing, 4)) for h in heads).most_common(1)[0][0]
    for h in heads:
        if (h.columns, h.rows) != size:
            raise VolumeReadError(
                f"{h.where}: slices of different sizes in one series ({h.columns} x "
                f"{h.rows}; the others are {size[0]} x {size[1]})"
            )
        if not np.allclose(h.orientation, iop, atol=2e-3):
            raise VolumeReadError(
                f"{h.where}: several orientations in one series (this slice's "
                "ImageOrientationPatient differs from the others')"
            )
        if not np.allclose(h.pixel_spacing, pixel, rtol=1e-3):
            raise VolumeReadError(f"{h.where}: pixel spacing {h.pixel_spacing} differs from the others' {pixel}")


def _gaps(d: np.ndarray, files: list[str]) -> tuple[Gap, ...]:
    out = []
    for k in range(len(d)):
        near = np.concatenate([d[max(k - _NEIGHBOURS, 0) : k], d[k + 1 : k + 1 + _NEIGHBOURS]])
        expected = float(np.median(near)) if near.size else float(d[k])
        if d[k] > GAP_FACTOR * expected:
            missing = max(int(round(d[k] / expected)) - 1, 1)
            out.append(Gap(k, missing, float(d[k]), expected, (files[k], files[k + 1])))
    return tuple(out)


def plan_grid(heads: list[SliceHeader]) -> GridPlan:
    """Sort, check and measure the slices of one series; the grid it is read onto.

    Raises :class:`VolumeReadError` naming the slice for missing positions, several
    orientations, different sizes or pixel spacings, and two slices at one position."""
    _check_alike(heads)
    iop = np.mean([h.orientation for h in heads], axis=0)
    row, col = iop[:3] / np.linalg.norm(iop[:3]), iop[3:] / np.linalg.norm(iop[3:])
    normal = np.cross(row, col)
    normal /= np.linalg.norm(normal)
    pos = np.array([h.position for h in heads])
    order = np.argsort(pos @ normal, kind="stable")
    pos = pos[order]
    files = [heads[i].file for i in order]
    names = [heads[i].where for i in order]
    rel = pos - pos[0]
    s, u, v = rel @ normal, rel @ row, rel @ col
    d = np.diff(s)
    for k in np.flatnonzero(d < _DUPLICATE_MM):
        raise VolumeReadError(
            f"{names[k + 1]}: two slices at the same position in one series (this one and {Path(names[k]).name})"
        )
    median = float(np.median(d))
    t2 = float(s @ s)
    tilt = float(np.degrees(np.arctan(np.hypot(u @ s, v @ s) / t2))) if t2 > 0 else 0.0
    gaps = _gaps(d, names)
    shifted = float(np.max(np.hypot(u, v))) > SHIFT_TOL_MM
    variable = float(d.max() - d.min()) > max(SHIFT_TOL_MM, DISTANCE_TOL * median)
    pixel = np.array([heads[0].pixel_spacing[1], heads[0].pixel_spacing[0]])  # along i (row dir), j
    cols, rows = heads[0].columns, heads[0].rows
    resample = shifted or variable or bool(gaps)
    if resample:
        lo = np.array([u.min(), v.min()])
        hi = np.array([u.max() + (cols - 1) * pixel[0], v.max() + (rows - 1) * pixel[1]])
        ni, nj = (np.ceil((hi - lo) / pixel - 1e-6).astype(int) + 1).tolist()
        nk = int(round(float(s[-1]) / median)) + 1
    else:
        lo, (ni, nj, nk) = np.zeros(2), (cols, rows, len(heads))
    size, step = (int(ni), int(nj), int(nk)), (float(pixel[0]), float(pixel[1]), median)
    geometry = SliceGeometry(len(heads), tilt, tuple(float(x) for x in d), median, gaps, resample, size, step)
    origin = pos[0] + lo[0] * row + lo[1] * col
    axes = np.stack([row, col, normal], axis=1)
    return GridPlan(order, geometry, s, u, v, axes, origin, lo, pixel, tuple(files))


def slice_geometry(heads: list[SliceHeader]) -> tuple[np.ndarray, SliceGeometry]:
    """(order (n,), :class:`SliceGeometry`) of one series' headers (see :func:`plan_grid`)."""
    plan = plan_grid(heads)
    return plan.order, plan.geometry


# ---------------------------------------------------------------------------------------
# series of a folder
# ---------------------------------------------------------------------------------------
def is_dicomdir(path: str | os.PathLike) -> bool:
    """True for a DICOMDIR file (a DICOM media index naming the files of its series)."""
    path = Path(path)
    return path.is_file() and path.name.upper() == "DICOMDIR"


def dicomdir_files(path: str | os.PathLike) -> list[Path]:
    """The image files a DICOMDIR names (they must lie in its folder or below it)."""
    import pydicom

    path = Path(path)
    try:
        records = list(pydicom.dcmread(path).DirectoryRecordSequence)
    except Exception as exc:  # noqa: BLE001 - pydicom raises many types on damaged indexes
        raise VolumeReadError(f"{path}: unreadable DICOMDIR ({type(exc).__name__}: {exc})") from None
    root = path.parent.resolve()
    out = []
    for rec in records:
        parts = rec.get("ReferencedFileID")
        if not parts or str(rec.get("DirectoryRecordType", "")).upper() != "IMAGE":
            continue
        parts = [parts] if isinstance(parts, str) else list(parts)
        file = root.joinpath(*[str(p) for p in parts]).resolve()
        if root not in file.parents:
            raise VolumeReadError(f"{path}: names {'/'.join(parts)} outside its own folder; refused")
        out.append(file)
    return out


def folder_headers(folder: str | os.PathLike) -> dict[str, list[SliceHeader]]:
    """The slice headers of every DICOM file in ``folder`` (not its subfolders), or of every
    file a DICOMDIR names, by series UID. A file that is DICOM but unreadable raises
    :class:`VolumeReadError` naming it."""
    folder = Path(folder)
    if is_dicomdir(folder):
        files = dicomdir_files(folder)
    elif folder.is_dir():
        files = [
            Path(e.path)
            for e in sorted(os.scandir(folder), key=lambda e: e.name)
            if e.is_file() and not e.name.startswith(".") and e.name.upper() != "DICOMDIR"
        ]
    else:
        raise VolumeReadError(f"{folder}: no such folder")
    out: dict[str, list[SliceHeader]] = {}
    for file in files:
        heads = read_headers(file)
        if heads:
            out.setdefault(heads[0].series_uid, []).extend(heads)
    return out


def list_dicom_series(folder: str | os.PathLike) -> list[SeriesInfo]:
    """Every DICOM series in ``folder`` (not its subfolders) or named by a DICOMDIR file:
    candidates for the scan first, largest first; each with its slice geometry or the reason
    it cannot be the scan. Localizer images stored in the same series as the axial slices
    are listed apart (same UID, excluded), and so is each multi-frame instance (a file, or
    the files of a concatenation)."""
    groups = []
    for uid, heads in folder_headers(folder).items():
        scouts = [h for h in heads if _is_localizer(h)]
        rest = [h for h in heads if not _is_localizer(h) and not h.frame]
        frames: dict[str, list[SliceHeader]] = {}
        for h in heads:
            if h.frame and not _is_localizer(h):
                frames.setdefault(h.instance, []).append(h)
        groups += [(uid, part) for part in (rest, scouts, *frames.values()) if part]
    out = []
    for uid, heads in groups:
        first = heads[0]
        excluded = not_the_volume(first, len(heads))
        geometry, problem = None, ""
        if first.frame:
            from atlasseg.core.volumes.dicom_enhanced import describe_instance

            first = replace(first, description=f"{first.description} ({describe_instance(heads)})".lstrip())
        if not excluded:
            try:
                order, geometry = slice_geometry(heads)
                heads = [heads[i] for i in order]
            except VolumeReadError as exc:
                problem = str(exc)
        files, size = tuple(dict.fromkeys(h.file for h in heads)), (first.columns, first.rows, len(heads))
        what = (first.modality, first.description, excluded, problem, geometry, first.transfer_syntax)
        out.append(SeriesInfo(uid, files, size, *what, tuple(heads)))
    out.sort(key=lambda s: (bool(s.excluded), -s.n_voxels, s.uid))
    return out


def _refuse_ties(folder, ties: list[SeriesInfo]) -> None:
    if len(ties) < 2:
        return
    size = " x ".join(map(str, ties[0].size))
    if len({s.uid for s in ties}) == 1:  # several multi-frame instances of one series
        raise VolumeReadError(
            f"{folder}: DICOM series {ties[0].uid} holds {len(ties)} multi-frame images of the same size ({size}): "
            f"name the file to read instead of the folder: {', '.join(Path(s.files[0]).name for s in ties)}"
        )
    raise VolumeReadError(
        f"{folder}: {len(ties)} DICOM series of the same size ({size}); "
        f"choose one with --series UID: {', '.join(s.uid for s in ties)}"
    )


def choose_series(series: list[SeriesInfo], folder, uid: str | None = None, *, file=None) -> SeriesInfo:
    """The series named by ``uid``, or the largest one that can be the scan; several of the
    largest size need a UID. ``file`` (one of its files) names a multi-frame instance, which a
    series holding several of the same size needs. A series whose slices do not make a volume
    is refused."""
    if not series:
        raise VolumeReadError(f"{folder}: no DICOM series found in this folder (not a DICOM folder?)")
    if file is not None:
        hit = [s for s in series if Path(file).resolve() in {Path(f).resolve() for f in s.files}]
        if hit and hit[0].headers and hit[0].headers[0].frame and uid in (None, hit[0].uid):
            series, uid = hit[:1], hit[0].uid
    if uid is not None:
        pool = [s for s in series if s.uid == uid]
        if not pool:
            raise VolumeReadError(f"{folder}: no DICOM series {uid}; it has " + ", ".join(s.uid for s in series))
        chosen = pool[0]
        if chosen.excluded:
            raise VolumeReadError(f"{folder}: DICOM series {uid} is not a scan volume ({chosen.excluded})")
        _refuse_ties(folder, [s for s in pool if not s.excluded and s.n_voxels == chosen.n_voxels])
    else:
        candidates = [s for s in series if not s.excluded]
        if not candidates:
            why = "; ".join(f"{s.uid}: {s.excluded}" for s in series)
            raise VolumeReadError(f"{folder}: no DICOM series is a scan volume ({why})")
        _refuse_ties(folder, [s for s in candidates if s.n_voxels == candidates[0].n_voxels])
        chosen = candidates[0]
    if chosen.problem:
        raise VolumeReadError(chosen.problem)
    return chosen

"""Enhanced (multi-frame) CT: one DICOM file holding every slice of a scan as its frames.

Newer scanners write Enhanced CT Image Storage (``1.2.840.10008.5.1.4.1.1.2.1``) or, after
conversion, Legacy Converted Enhanced CT (``...2.2``): one instance with ``NumberOfFrames``
frames whose geometry is in functional groups, per frame in the
PerFrameFunctionalGroupsSequence or for all frames in the SharedFunctionalGroupsSequence (a
per-frame value wins):

* PlanePositionSequence > ImagePositionPatient, PlaneOrientationSequence >
  ImageOrientationPatient: where the frame lies;
* PixelMeasuresSequence > PixelSpacing (its SliceThickness is not needed: the slice
  distances come from the positions, as for single-frame slices);
* PixelValueTransformationSequence > RescaleSlope, RescaleIntercept: stored value -> HU.

:func:`frame_headers` turns each frame into the same
:class:`~atlasseg.core.volumes.dicom.SliceHeader` record a single-frame slice gives, so
:func:`atlasseg.core.volumes.dicom.plan_grid` sorts the frames along the slice normal (not by
frame number) and checks tilt, slice distances, gaps and orientations as for any series.
:func:`read_frames` decodes the frames (pydicom; GDCM through SimpleITK for the compressed
syntaxes pydicom has no decoder for here, e.g. JPEG lossless and JPEG 2000) and applies each
frame's rescale. :func:`frames_nbytes` counts, before any pixel is read, the bytes of the
arrays that reading holds: the memory guard of
:func:`atlasseg.core.volumes.reading.read_volume` uses it.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from atlasseg.core.volumes.volume import VolumeReadError

ENHANCED_SOP = {
    "1.2.840.10008.5.1.4.1.1.2.1": "Enhanced CT",
    "1.2.840.10008.5.1.4.1.1.2.2": "Legacy Converted Enhanced CT",
}
#: what GDCM is told the stripped copy of a frame stack is (no rescale, no functional groups)
_PLAIN_MULTIFRAME_SOP = "1.2.840.10008.5.1.4.1.1.7.3"  # multi-frame grayscale word SC


def has_frame_geometry(ds) -> bool:
    """True for a multi-frame dataset whose frames carry functional groups (enhanced CT/MR and
    their legacy-converted forms); other multi-frame objects have no per-frame position."""
    return int(ds.get("NumberOfFrames") or 1) > 1 and (
        "PerFrameFunctionalGroupsSequence" in ds or "SharedFunctionalGroupsSequence" in ds
    )


def _item(group, sequence: str):
    seq = group.get(sequence) if group is not None else None
    return seq[0] if seq else None


def _value(groups, sequence: str, keyword: str):
    """``keyword`` of ``sequence``'s item in the first of ``groups`` (per-frame, shared) that has it."""
    for group in groups:
        item = _item(group, sequence)
        if item is not None and item.get(keyword) not in (None, ""):
            return item.get(keyword)
    return None


def _floats(value, n: int) -> tuple[float, ...] | None:  # as dicom's (which imports this module)
    try:
        out = tuple(float(v) for v in value)
    except (TypeError, ValueError):
        return None
    return out if len(out) == n and all(np.isfinite(out)) else None


def frame_headers(ds, base) -> list:
    """One :class:`~atlasseg.core.volumes.dicom.SliceHeader` per frame of enhanced dataset ``ds``.

    ``base`` is the header of the file (its size, syntax, SOP class...). Each frame's record
    has ``frame`` (1-based frame number), its position (None when its functional groups give
    none) and orientation (theirs, or the dataset's ImageOrientationPatient), its pixel
    spacing and its ``rescale`` (slope, intercept; the dataset's, or 1 and 0, when its groups
    give none). Returns a list of ``NumberOfFrames`` records, in frame order."""
    n = int(ds.get("NumberOfFrames") or 1)
    shared = _item(ds, "SharedFunctionalGroupsSequence")
    per = list(ds.get("PerFrameFunctionalGroupsSequence") or [])
    if per and len(per) != n:
        raise VolumeReadError(
            f"{base.file}: {len(per)} items in PerFrameFunctionalGroupsSequence for {n} frames; "
            "the frames cannot be placed"
        )
    top_iop = _floats(ds.get("ImageOrientationPatient"), 6)
    top_rescale = (float(ds.get("RescaleSlope") or 1.0), float(ds.get("RescaleIntercept") or 0.0))
    instance = str(ds.get("ConcatenationUID") or "") or base.file
    out = []
    for f in range(n):
        groups = (per[f] if per else None, shared)
        spacing = _floats(_value(groups, "PixelMeasuresSequence", "PixelSpacing"), 2)
        slope = _value(groups, "PixelValueTransformationSequence", "RescaleSlope")
        intercept = _value(groups, "PixelValueTransformationSequence", "RescaleIntercept")
        out.append(
            dataclasses.replace(
                base,
                position=_floats(_value(groups, "PlanePositionSequence", "ImagePositionPatient"), 3),
                orientation=_floats(_value(groups, "PlaneOrientationSequence", "ImageOrientationPatient"), 6)
                or top_iop,
                pixel_spacing=spacing or base.pixel_spacing,
                frame=f + 1,
                instance=instance,
                rescale=(
                    float(slope) if slope is not None else top_rescale[0],
                    float(intercept) if intercept is not None else top_rescale[1],
                ),
            )
        )
    return out


def describe_instance(heads) -> str:
    """'Enhanced CT, CT0001.dcm' (or 'Enhanced CT, 2 files of a concatenation') for a listing."""
    files = sorted({h.file for h in heads})
    kind = ENHANCED_SOP.get(heads[0].sop_class, "multi-frame")
    return f"{kind}, " + (Path(files[0]).name if len(files) == 1 else f"{len(files)} files of a concatenation")


# ---------------------------------------------------------------------------------------
# pixels
# ---------------------------------------------------------------------------------------
def _decode_pydicom(ds):
    """(frames, rows, cols) stored values by pydicom, or None when it has no decoder for the syntax."""
    from pydicom.pixels import get_decoder

    syntax = ds.file_meta.TransferSyntaxUID
    try:
        if not get_decoder(syntax).is_available:
            return None
    except NotImplementedError:
        return None
    return ds.pixel_array


def _decode_gdcm(path: Path, ds):
    """(frames, rows, cols) stored values decoded by GDCM (SimpleITK) from a copy of the pixel
    data without functional groups or rescale (so GDCM applies none)."""
    import tempfile

    import SimpleITK as sitk
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import UID

    from atlasseg.core.volumes.checks import first_line, itk_messages, lost_data

    plain = Dataset()
    plain.file_meta = FileMetaDataset()
    plain.file_meta.TransferSyntaxUID = ds.file_meta.TransferSyntaxUID
    plain.file_meta.MediaStorageSOPClassUID = UID(_PLAIN_MULTIFRAME_SOP)
    plain.file_meta.MediaStorageSOPInstanceUID = UID(str(ds.SOPInstanceUID))
    plain.SOPClassUID, plain.SOPInstanceUID = _PLAIN_MULTIFRAME_SOP, str(ds.SOPInstanceUID)
    for key in (
        "Rows",
        "Columns",
        "NumberOfFrames",
        "SamplesPerPixel",
        "PhotometricInterpretation",
        "BitsAllocated",
        "BitsStored",
        "HighBit",
        "PixelRepresentation",
    ):
        setattr(plain, key, ds[key].value)
    plain["PixelData"] = ds["PixelData"]
    with tempfile.TemporaryDirectory(prefix="atlasseg-frames-") as tmp:
        copy = Path(tmp) / "frames.dcm"
        plain.save_as(copy, enforce_file_format=True)
        with itk_messages() as messages:
            try:
                img = sitk.ReadImage(str(copy), imageIO="GDCMImageIO")
            except RuntimeError as exc:
                raise VolumeReadError(f"{path}: {first_line(exc)}") from None
    bad = lost_data(messages)
    if bad is not None:
        raise VolumeReadError(f"{path}: lost data on decoding: {bad}")
    arr = sitk.GetArrayFromImage(img)
    return arr.reshape(-1, *arr.shape[-2:])


def _stored_frames(path: str | os.PathLike, syntax_name: str) -> np.ndarray:
    """(frames, rows, cols) stored values of one multi-frame file; refused in one line naming
    the transfer syntax when neither pydicom nor GDCM can decode it."""
    import pydicom

    path = Path(path)
    how = f"{path}: cannot decode its {syntax_name} pixel data"
    try:
        ds = pydicom.dcmread(path)
        arr = _decode_pydicom(ds)
        if arr is None:
            arr = _decode_gdcm(path, ds)
    except VolumeReadError as exc:
        raise VolumeReadError(f"{how} ({str(exc).removeprefix(f'{path}: ')})") from None
    except Exception as exc:  # noqa: BLE001 - pydicom's decoders raise many types on damaged data
        why = " ".join(str(exc).split())  # pydicom's decoder messages run over several lines
        raise VolumeReadError(f"{how} ({type(exc).__name__}: {why[:300]})") from None
    n, rows, cols = int(ds.get("NumberOfFrames") or 1), int(ds.Rows), int(ds.Columns)
    arr = np.asarray(arr)
    if arr.size != n * rows * cols:
        raise VolumeReadError(f"{path}: decoded {arr.size} pixels where {n} frames of {rows} x {cols} were expected")
    return arr.reshape(n, rows, cols)


def _frames_dtype(heads, stored_range: Callable[[], tuple[int, int]]) -> np.dtype:
    """The dtype of :func:`read_frames`' result for the frames ``heads`` (their rescale) whose
    stored values lie in ``stored_range()`` (lo, hi; asked only for integer rescales): int16
    (or int32) when every slope is 1, every intercept an integer and the rescaled values fit,
    float32 otherwise."""
    slope = np.array([h.rescale[0] for h in heads])
    intercept = np.array([h.rescale[1] for h in heads])
    if not (np.all(slope == 1.0) and np.all(intercept == np.round(intercept))):
        return np.dtype(np.float32)
    lo, hi = stored_range()
    lo, hi = lo + int(intercept.min()), hi + int(intercept.max())
    small = np.iinfo(np.int16).min <= lo and hi <= np.iinfo(np.int16).max
    return np.dtype(np.int16 if small else np.int32)


def read_frames(heads, syntax_name: str) -> np.ndarray:
    """(n, rows, cols) frames of ``heads`` (records of :func:`frame_headers`, in the order
    wanted), each rescaled by its own slope and intercept.

    The result is int16 (or int32) when every slope is 1 and every intercept an integer and
    the values fit, float32 otherwise. It is filled frame by frame, so the decoded files and
    the result are the only full-size arrays (:func:`frames_nbytes` counts them)."""
    stored: dict[str, np.ndarray] = {}
    for h in heads:
        if h.file not in stored:
            stored[h.file] = _stored_frames(h.file, syntax_name)
    slope = np.array([h.rescale[0] for h in heads])
    intercept = np.array([h.rescale[1] for h in heads])
    dtype = _frames_dtype(
        heads, lambda: (min(int(a.min()) for a in stored.values()), max(int(a.max()) for a in stored.values()))
    )
    first = stored[heads[0].file]
    out = np.empty((len(heads), *first.shape[1:]), dtype=dtype)
    for n, h in enumerate(heads):
        frame = stored[h.file][h.frame - 1]
        if dtype.kind == "f":
            out[n] = frame.astype(np.float32) * np.float32(slope[n]) + np.float32(intercept[n])
        else:
            out[n] = frame.astype(np.int32) + int(intercept[n])
    return out


def pixel_format(ds) -> tuple[int, int, int]:
    """(BitsAllocated, BitsStored, PixelRepresentation) of dataset ``ds`` (16, as allocated,
    unsigned when it says nothing)."""
    allocated = int(ds.get("BitsAllocated") or 16)
    return allocated, int(ds.get("BitsStored") or allocated), int(ds.get("PixelRepresentation") or 0)


def _pixel_format(head) -> tuple[int, int, int]:
    """(BitsAllocated, BitsStored, PixelRepresentation) of a frame's file: from its record
    (:func:`atlasseg.core.volumes.dicom.read_headers` keeps them), else from the file's header."""
    if head.pixel_format is not None:
        return head.pixel_format
    import pydicom
    from pydicom.errors import InvalidDicomError

    tags = ["BitsAllocated", "BitsStored", "PixelRepresentation"]
    try:
        ds = pydicom.dcmread(head.file, stop_before_pixels=True, specific_tags=tags)
    except (OSError, ValueError, InvalidDicomError) as exc:
        raise VolumeReadError(f"{head.file}: cannot read its header again ({exc})") from None
    return pixel_format(ds)


def frames_nbytes(heads, grid_size=None) -> int:
    """Bytes of the full-size arrays that reading the frames ``heads`` holds (the records of
    :func:`frame_headers`, with their ``rescale``), counted from the headers alone.

    These are the decoded frames of every file (BitsAllocated / 8 bytes a pixel, all of a
    file's frames), the rescaled frames of :func:`read_frames` (float32, 4 bytes a voxel,
    when a slope is not 1 or an intercept not an integer; else int16, or int32 when the
    stored bit depth and the intercepts could overflow int16: the data may still fit, so
    this is at most what is allocated) and, with ``grid_size`` (ni, nj, nk) of a resampled
    grid, that grid in the same dtype
    (:func:`atlasseg.core.volumes.dicom_grid.resample_slices`)."""
    files = {h.file: h for h in heads}
    formats = {f: _pixel_format(h) for f, h in files.items()}
    stored = sum(h.frames * h.rows * h.columns * max(formats[f][0] // 8, 1) for f, h in files.items())
    lo = min(-(2 ** (bits - 1)) if signed else 0 for _, bits, signed in formats.values())
    hi = max(2 ** (bits - 1) - 1 if signed else 2**bits - 1 for _, bits, signed in formats.values())
    itemsize = _frames_dtype(heads, lambda: (lo, hi)).itemsize
    voxels = len(heads) * heads[0].rows * heads[0].columns
    if grid_size is not None:
        voxels += int(np.prod([int(v) for v in grid_size]))
    return int(stored + voxels * itemsize)

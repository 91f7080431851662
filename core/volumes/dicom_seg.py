"""DICOM in, DICOM out: a label map written as a DICOM Segmentation object (highdicom).

When the scan came from a DICOM series, :func:`write_dicom_seg` writes the label map on the
scan's grid as a binary DICOM Segmentation (SEG) instance that references the source series:
its patient, study and frame of reference, and every source slice's SOP instance in the
Referenced Series Sequence. It carries one segment per bone present in the label map (labels
> 0), numbered 1, 2, ... in label-id order, each with the
bone's name as Segment Label, the colour of the label table as its Recommended Display
CIELab Value, and the SNOMED CT concepts Anatomical Structure / Bone. The frames are the
label map's planes (its own grid: a tilted or variably spaced series read onto a regular
grid gives the geometry of that grid, in the source's frame of reference), so Slicer's DICOM
module and PACS viewers show it over the CT. Frames without any voxel of a segment are
omitted, as the standard allows.

Label 0, the not-skull class "other" (the table's entry 0 of a segmentation result,
:attr:`atlasseg.core.mesh.LabelTable.other`), is no segment: DICOM SEG numbers its segments
from 1 and a pixel of no segment is background, so those voxels stay 0 there, as in the
label map. A viewer shows them as the CT underneath.

highdicom is an optional dependency (``pip install 'atlasseg[dicom]'``);
:func:`require_highdicom` refuses in one line without it.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from atlasseg.core.errors import AtlassegError
from atlasseg.core.mesh import LabelTable
from atlasseg.core.volumes.volume import Volume

#: what a SEG's segments are (SNOMED CT codes, as Slicer's terminology for bones)
CATEGORY = ("91723000", "SCT", "Anatomical Structure")
PROPERTY = ("272673000", "SCT", "Bone")
SERIES_DESCRIPTION = "atlasseg bone labels"


class DicomSegError(AtlassegError):
    """A DICOM Segmentation cannot be written (no DICOM source, highdicom missing)."""


def require_highdicom():
    """The highdicom module, or :class:`DicomSegError` in one line saying how to install it."""
    try:
        import highdicom
    except ImportError:
        raise DicomSegError(
            "--dicom-seg needs highdicom, which is not installed: "
            "pip install 'atlasseg[dicom]' (or pip install highdicom)"
        ) from None
    return highdicom


#: patient and study attributes a SEG copies from its source (type 2: present, may be empty)
_COPIED = (
    "PatientName",
    "PatientID",
    "PatientBirthDate",
    "PatientSex",
    "StudyDate",
    "StudyTime",
    "StudyID",
    "AccessionNumber",
    "ReferringPhysicianName",
)


def check_dicom_seg_output(patient, path) -> None:
    """Refuse, before any work, ``--dicom-seg path`` when ``patient`` is not a DICOM series
    (a folder, a DICOMDIR or a ``.dcm`` file), highdicom is missing, ``path`` cannot be
    written or lies in the series' own folder (:func:`check_outside_series`)."""
    from atlasseg.core.io import check_writable
    from atlasseg.core.volumes.dicom import is_dicomdir

    p = Path(patient)
    if not (p.is_dir() or is_dicomdir(p) or p.name.lower().endswith(".dcm")):
        raise DicomSegError(
            f"--dicom-seg needs a scan read from a DICOM series as PATIENT (a DICOM folder, "
            f"DICOMDIR or .dcm file), not {patient}"
        )
    require_highdicom()
    check_writable(path)
    if not is_dicomdir(p):  # a DICOMDIR lists its files: other files beside it are not read
        check_outside_series(path, p if p.is_dir() else p.parent)


def check_outside_series(path: str | os.PathLike, series_folder: str | os.PathLike) -> None:
    """Refuse a DICOM Segmentation ``path`` in ``series_folder``, the folder of its source
    series: a DICOM reader that takes a folder as one series, and the next ``atlasseg`` run on
    that folder, would find the SEG among the slices."""
    folder = Path(series_folder).resolve()
    if Path(path).resolve().parent == folder:
        raise DicomSegError(
            f"{path}: inside the folder of its own source series ({folder}); "
            "a DICOM reader would take it for part of the series: choose another folder"
        )


def check_dicom_seg_source(volume: Volume) -> None:
    """Refuse, before the run, a scan whose series a DICOM Segmentation cannot reference: not
    read from DICOM, or a multi-frame image in several files (a concatenation). One header is
    read."""
    import pydicom

    files = tuple(volume.dicom_files)
    if not files:
        raise DicomSegError(
            f"{volume.source or 'the scan'}: --dicom-seg needs a scan read from a DICOM series; this one is not"
        )
    if len(files) > 1:
        try:
            first = pydicom.dcmread(files[0], stop_before_pixels=True)
        except Exception as exc:  # noqa: BLE001 - pydicom raises many types on damaged files
            raise DicomSegError(f"{files[0]}: cannot read the source slice for --dicom-seg ({exc})") from None
        if int(first.get("NumberOfFrames") or 1) > 1:
            raise DicomSegError(f"{files[0]}: --dicom-seg cannot reference a multi-frame image in {len(files)} files")


def source_datasets(files, slice_thickness: float) -> list:
    """The source slices' headers (pydicom datasets, pixels not read), in ``files``' order;
    patient and study attributes a scanner left out are added empty (the SEG must carry
    them), and a missing SliceThickness is ``slice_thickness`` (mm)."""
    import pydicom

    out = []
    for f in files:
        try:
            ds = pydicom.dcmread(f, stop_before_pixels=True)
        except Exception as exc:  # noqa: BLE001 - pydicom raises many types on damaged files
            raise DicomSegError(
                f"{f}: cannot read the source slice for --dicom-seg ({type(exc).__name__}: {exc})"
            ) from None
        for key in _COPIED:
            if key not in ds:
                setattr(ds, key, "")
        if ds.get("SliceThickness") in (None, ""):
            ds.SliceThickness = f"{slice_thickness:.6g}"
        if not ds.get("FrameOfReferenceUID") or not ds.get("StudyInstanceUID"):
            raise DicomSegError(
                f"{f}: no FrameOfReferenceUID or StudyInstanceUID; a DICOM Segmentation cannot reference it"
            )
        out.append(ds)
    return out


def hd_volume(labelmap: Volume, frame_of_reference_uid: str, values: np.ndarray):
    """A highdicom Volume of ``values`` (nk, nj, ni) on ``labelmap``'s grid: its affine maps
    the array index (k, j, i) to LPS mm (highdicom's order: slice, row, column)."""
    import highdicom as hd

    m = labelmap.ijk_to_lps
    affine = np.eye(4)
    affine[:3, :3] = m[:3, [2, 1, 0]]
    affine[:3, 3] = m[:3, 3]
    return hd.Volume(values, affine, coordinate_system="PATIENT", frame_of_reference_uid=frame_of_reference_uid)


def segment_descriptions(ids, table: LabelTable) -> list:
    """One highdicom SegmentDescription per label id (numbered 1, 2, ...): the label's name,
    its colour as CIELab, the bone concepts, algorithm atlasseg (automatic)."""
    import highdicom as hd
    from pydicom.sr.codedict import codes
    from pydicom.sr.coding import Code

    from atlasseg.core import __version__

    algorithm = hd.AlgorithmIdentificationSequence(
        name="atlasseg", version=str(__version__), family=codes.cid7162.DeformableModels
    )
    out = []
    for number, label_id in enumerate(ids, start=1):
        lab = table.get(int(label_id))
        name = lab.name if lab is not None else f"label {int(label_id)}"
        rgb = lab.color if lab is not None else (200, 200, 200)
        out.append(
            hd.seg.SegmentDescription(
                segment_number=number,
                segment_label=name[:64],
                segmented_property_category=Code(*CATEGORY),
                segmented_property_type=Code(*PROPERTY),
                algorithm_type=hd.seg.SegmentAlgorithmTypeValues.AUTOMATIC,
                algorithm_identification=algorithm,
                display_color=hd.color.CIELabColor.from_rgb(*(int(c) for c in rgb)),
            )
        )
    return out


def write_dicom_seg(
    labelmap: Volume,
    table: LabelTable,
    path: str | os.PathLike,
    *,
    source_files=None,
    series_description: str = SERIES_DESCRIPTION,
) -> Path:
    """Write ``labelmap`` as a DICOM Segmentation referencing its source series.

    Parameters
    ----------
    labelmap : Volume of (nk, nj, ni) integer label ids on the scan's grid (0 = background),
        e.g. from :func:`atlasseg.core.volumes.labelmap.labelmap_from_surface`.
    table : names and colours of the label ids (its entry 0, "other", gives no segment).
    path : the ``.dcm`` file to write (written atomically).
    source_files : the source series' files (default: ``labelmap.dicom_files``, which
        :func:`atlasseg.core.volumes.reading.read_volume` keeps for a DICOM series).
    series_description : the SEG series' description.

    Returns
    -------
    The path written. Raises :class:`DicomSegError` when the scan is not from DICOM, the
    label map is empty, or highdicom is missing.
    """
    hd = require_highdicom()
    from atlasseg.core import __version__
    from atlasseg.core.io.atomic import atomic_write

    files = tuple(source_files if source_files is not None else labelmap.dicom_files)
    if not files:
        raise DicomSegError(
            f"{labelmap.source or 'the scan'}: --dicom-seg needs a scan read from a DICOM series; this one is not"
        )
    arr = np.asarray(labelmap.array)
    ids = np.array(sorted(int(v) for v in np.unique(arr) if v > 0), dtype=np.int64)
    if not ids.size:
        raise DicomSegError("the label map has no labelled voxel; no DICOM Segmentation to write")
    sources = source_datasets(files, float(labelmap.spacing[2]))
    # one enhanced (multi-frame) source: highdicom references its frames (ReferencedFrameNumber)
    if len(sources) > 1 and any(int(ds.get("NumberOfFrames") or 1) > 1 for ds in sources):
        raise DicomSegError(f"{files[0]}: --dicom-seg cannot reference a multi-frame image in {len(files)} files")
    first = sources[0]
    lut = np.zeros(int(ids.max()) + 1, dtype=np.uint8 if ids.size < 256 else np.uint16)
    lut[ids] = np.arange(1, ids.size + 1)
    numbers = lut[np.where(arr > 0, arr, 0)]  # label id -> segment number
    volume = hd_volume(labelmap, str(first.FrameOfReferenceUID), numbers)
    series_number = int(first.get("SeriesNumber") or 0) + 1000
    seg = hd.seg.Segmentation(
        source_images=sources,
        pixel_array=volume,
        segmentation_type=hd.seg.SegmentationTypeValues.BINARY,
        segment_descriptions=segment_descriptions(ids, table),
        series_instance_uid=hd.UID(),
        series_number=series_number,
        sop_instance_uid=hd.UID(),
        instance_number=1,
        manufacturer="atlasseg",
        manufacturer_model_name="atlasseg",
        software_versions=str(__version__),
        device_serial_number="0",
        series_description=series_description[:64],
        content_label="BONES",
        content_description="bone labels by atlas registration",
        omit_empty_frames=True,
    )
    path = Path(path)
    with atomic_write(path) as tmp:
        seg.save_as(tmp)
    return path

"""Label map files: writing label volumes on a scan's grid, and reading Slicer segmentations
(:func:`atlasseg.core.volumes.reading.read_labelmap` reads every label map format).

``.seg.nrrd``: a 3D Slicer segmentation (one layer, ``Segment<N>_Name/_Color/_LabelValue``
keys, written with ``slicerio``); ``.nii.gz`` / ``.nii`` plus a ``.ctbl`` colour table beside
it; ``.nrrd`` (a plain label volume, also with a ``.ctbl``). Every write is atomic: the file is
written in a temporary folder beside the target and renamed over it when complete.

Label 0, the not-skull class "other": its voxels stay 0 (bone voxels nearest the not-skull
surface, like everything outside the bone). When the table has its entry 0
(:attr:`atlasseg.core.mesh.LabelTable.other`, a segmentation result), the ``.ctbl`` sidecar
names it ``0 other`` (alpha 0: it is the background too), and a ``.seg.nrrd`` keeps it in
its header as ``atlasseg_other_name``, ``atlasseg_other_color`` and, when known,
``atlasseg_other_voxels`` (the bone voxels labelled other) rather than as a segment: a
Slicer segment of label value 0 would be the whole background.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from atlasseg.core.errors import MeshWriteError
from atlasseg.core.mesh import OTHER_COLOR, UNLABELLED, Label, LabelTable
from atlasseg.core.volumes.checks import first_line as _first_line
from atlasseg.core.volumes.volume import Volume, VolumeReadError, bone_box

LABELMAP_FORMATS = (".seg.nrrd", ".nii.gz", ".nii", ".nrrd")


def labelmap_format(path: str | os.PathLike) -> str:
    """The label-map format of ``path`` (one of :data:`LABELMAP_FORMATS`) or an error."""
    name = Path(path).name.lower()
    for ext in LABELMAP_FORMATS:
        if name.endswith(ext):
            return ext
    raise MeshWriteError(f"cannot write {path}: unknown label-map format; use " + ", ".join(LABELMAP_FORMATS))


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


def write_labelmap(
    labelmap: Volume, table: LabelTable, path: str | os.PathLike, *, other_voxels: int | None = None
) -> Path:
    """Write a label map (a :class:`Volume` of integer labels, 0 = other / background) atomically.

    ``.seg.nrrd`` is a Slicer segmentation: one segment per bone of ``table`` present in the
    map (``Segment<N>_Name``, ``_Color`` (0-1 floats), ``_LabelValue`` = the label id,
    ``_Layer`` 0, ``_Extent``). ``.nii.gz``/``.nii``/``.nrrd`` hold the label ids with a
    Slicer ``.ctbl`` beside them. The grid (size, spacing, origin, direction) is kept exactly.
    ``table``'s entry 0 ("other"), if any, and ``other_voxels`` (the bone voxels labelled
    other) are kept as the module notes say; 0 voxels are never a segment.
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
    box = bone_box(labels > 0)  # bone is a third of a clinical scan: look for labels there only
    present = set(int(v) for v in np.unique(labels[box])) - {0}
    table = table.completed_for(present, warn=False)
    try:
        if ext == ".seg.nrrd":
            _write_seg_nrrd(labelmap.with_array(labels), table, present, path, other_voxels, box)
        else:
            with _atomic_named(path) as tmp:
                img = labelmap.with_array(labels).to_sitk()
                sitk.WriteImage(img, str(tmp), True)
            kept = LabelTable(tuple(lab for lab in table if lab.id in present), table.other)
            write_color_table(kept, labelmap_sidecar(path), other_alpha=0)
    except RuntimeError as exc:
        raise MeshWriteError(f"cannot write {path}: {_first_line(exc)}") from None
    except OSError as exc:
        raise MeshWriteError(f"cannot write {path}: {exc.strerror or exc}") from None
    return path


def _write_seg_nrrd(
    labelmap: Volume, table: LabelTable, present: set[int], path: Path, other_voxels: int | None, box
) -> None:
    import slicerio
    from scipy import ndimage

    labels = labelmap.array
    corner = [b.start or 0 for b in box]  # the labels' bounding box, where they are looked for
    boxes = [
        None if b is None else tuple(slice(s.start + c, s.stop + c) for s, c in zip(b, corner))
        for b in ndimage.find_objects(labels[box])
    ]
    segments = []
    for lab in table:
        if lab.id not in present:
            continue
        box = boxes[lab.id - 1]  # slices along (k, j, i)
        kz, jy, ix = box
        segments.append(
            {
                "id": f"Segment_{lab.id}",
                "name": lab.name,
                "color": [round(c / 255.0, 6) for c in lab.color],
                "labelValue": int(lab.id),
                "layer": 0,
                "extent": [ix.start, ix.stop - 1, jy.start, jy.stop - 1, kz.start, kz.stop - 1],
                "nameAutoGenerated": False,
                "colorAutoGenerated": False,
            }
        )
    seg = {
        "voxels": labels.transpose(2, 1, 0),  # (i, j, k), written in Fortran order
        "ijkToLPS": labelmap.ijk_to_lps,
        "segments": segments,
        "containedRepresentationNames": ["Binary labelmap"],
        "masterRepresentation": "Binary labelmap",
        **_other_fields(table, other_voxels),
    }
    with _atomic_named(path) as tmp:
        slicerio.write_segmentation(str(tmp), seg, compression_level=1)


def _other_fields(table: LabelTable, other_voxels: int | None) -> dict[str, str]:
    """The ``.seg.nrrd`` header fields of ``table``'s entry 0 (none without one)."""
    if table.other is None:
        return {}
    out = {
        "atlasseg_other_name": table.other.name,
        "atlasseg_other_color": " ".join(f"{c / 255.0:.6g}" for c in table.other.color),
    }
    if other_voxels is not None:
        out["atlasseg_other_voxels"] = str(int(other_voxels))
    return out


def _other_from_fields(seg: dict) -> tuple[Label | None, int | None]:
    """The entry 0 and its voxel count from a read ``.seg.nrrd``'s fields (see
    :func:`_other_fields`); (None, None) when it has none or they do not parse."""
    name = seg.get("atlasseg_other_name")
    if not isinstance(name, str) or not name.strip():
        return None, None
    try:
        rgb = [int(round(255 * min(max(float(c), 0.0), 1.0))) for c in str(seg.get("atlasseg_other_color", "")).split()]
        voxels = seg.get("atlasseg_other_voxels")
        count = int(voxels) if voxels is not None else None
    except ValueError:
        return None, None
    color = (rgb[0], rgb[1], rgb[2]) if len(rgb) == 3 else OTHER_COLOR
    return LabelTable.other_label(name.strip(), color), count


def seg_nrrd_other_voxels(path: str | os.PathLike) -> int | None:
    """The bone voxels a ``.seg.nrrd`` says are label 0, "other" (None if it does not say)."""
    import slicerio

    try:
        seg = slicerio.read_segmentation(str(path), skip_voxels=True)
    except Exception as exc:  # noqa: BLE001 - slicerio/pynrrd raise many types on corrupt files
        raise VolumeReadError(f"{path}: cannot read the segmentation: {exc}") from None
    return _other_from_fields(seg)[1]


def has_segments(path: Path) -> bool:
    with open(path, "rb") as fh:
        head = fh.read(65536)
    return b"Segment0_" in head


def read_seg_nrrd(path: Path) -> tuple[Volume, LabelTable]:
    import slicerio

    from atlasseg.core.mesh import Label

    try:
        seg = slicerio.read_segmentation(str(path))
    except Exception as exc:  # noqa: BLE001 - slicerio/pynrrd raise many types on corrupt files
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
        if value == UNLABELLED:
            continue  # a segment of label value 0 is the background, never a bone
        layer = int(s.get("layer", 0))
        lid = n + 1 if multi else value
        out[layers[layer] == value] = lid
        color = tuple(int(round(255 * float(c))) for c in s.get("color", (0.5, 0.5, 0.5))[:3])
        labels.append(Label(lid, s.get("name") or f"segment {lid}", color))
    vol = Volume(out.transpose(2, 1, 0), spacing, m[:3, 3], cols / spacing[None, :], source=str(path))
    return vol, LabelTable(tuple(labels), _other_from_fields(seg)[0])

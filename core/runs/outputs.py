"""Writing a run's outputs in one order: labelled mesh, stage files, then the report; and
the per-label parts of a labelled mesh (one STL per label).

Label 0, "other" (not skull): the labelled mesh and its ``.ctbl`` keep it as the table's
entry 0; the label map leaves its voxels 0 and names 0 "other" (with the count of bone
voxels labelled other: :func:`write_scan_labelmap`); a DICOM Segmentation leaves them 0 too
(background: DICOM SEG segments are numbered from 1); the per-label STLs hold a part
``00_other.stl`` when the mesh's table has entry 0 (a result) and some faces are other, so
that what was left out of the bones can be checked; an atlas's unpainted faces are no part.

A report on disk therefore means everything before it is complete (batch resume relies on
this). Every file is written atomically.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # numpy and the mesh load when used: ``atlasseg batch --help`` stays light
    import numpy as np

    from atlasseg.core.mesh import LabelledMesh


def build_report(result, *, atlas_path, patient_path, output) -> dict[str, Any]:
    """The ``segment`` report of ``result`` plus the file names (the CLI's contract);
    ``atlas_path`` is one path, or a list of them for a fused result."""
    report = result.report()
    report["atlas"] = [str(p) for p in atlas_path] if isinstance(atlas_path, (list, tuple)) else str(atlas_path)
    report["patient_file"] = str(patient_path)
    report["output"] = str(output)
    return report


def write_outputs(
    result,
    output,
    report: dict | None = None,
    report_path=None,
    before_report: Callable[[], Any] | None = None,
) -> None:
    """Write the labelled mesh (with its ``.ctbl``), then ``before_report()``, then the
    report, each atomically: a report on disk means everything before it is complete."""
    from atlasseg.core.io import write_mesh, write_text_atomic

    write_mesh(result.mesh, output, color_table=True)
    if before_report is not None:
        before_report()
    if report_path is not None and report is not None:
        write_text_atomic(report_path, json.dumps(report, indent=2) + "\n")


def scan_report(volume, surface, labelmap_path=None) -> dict[str, Any]:
    """The ``scan`` entry of a report when the patient was a scan: its grid, the threshold,
    the bone voxels, the label map written (if any) and, for a DICOM series, its slice
    geometry (tilt, distances, gaps, the grid it was resampled onto) and the reading's notes."""
    import numpy as np

    out = {
        "size": list(volume.size),
        "spacing": [float(v) for v in volume.spacing],
        "origin": [float(v) for v in volume.origin],
        "direction": [float(v) for v in volume.direction.ravel()],
        "units": volume.units,
        "threshold": float(surface.threshold),
        "threshold_method": surface.method,
        "bone_voxels": int(np.count_nonzero(surface.mask)),
        "components_kept": list(surface.components),
        "frame": "LPS mm",
    }
    if volume.series_uid:
        out["series_uid"] = volume.series_uid
    if getattr(volume, "geometry", None) is not None:
        out["dicom_geometry"] = volume.geometry.as_dict()
    if getattr(volume, "notes", ()):
        out["reading_notes"] = list(volume.notes)
    if labelmap_path is not None:
        out["labelmap"] = str(labelmap_path)
    return out


def write_scan_labelmap(scan, mesh, path, *, dicom_seg=None) -> int:
    """Label the bone voxels of ``scan`` = (Volume, BoneSurface) by the segmented surface
    ``mesh`` and write the label map to ``path`` (if not None) and as a DICOM Segmentation
    to ``dicom_seg`` (if not None; :func:`atlasseg.core.volumes.dicom_seg.write_dicom_seg`),
    atomically.

    Returns the bone voxels labelled 0, "other" (nearest a not-skull vertex); a
    ``.seg.nrrd`` keeps that count in its header
    (:func:`atlasseg.core.volumes.labelmap_files.seg_nrrd_other_voxels`).
    """
    import numpy as np

    from atlasseg.core.volumes.labelmap import labelmap_from_surface
    from atlasseg.core.volumes.reading import write_labelmap

    volume, surface = scan
    labelmap = labelmap_from_surface(volume, surface.mask, mesh)
    other_voxels = int(np.count_nonzero(np.asarray(surface.mask, dtype=bool) & (labelmap.array == 0)))
    if path is not None:
        write_labelmap(labelmap, mesh.table, path, other_voxels=other_voxels)
    if dicom_seg is not None:
        from atlasseg.core.volumes.dicom_seg import write_dicom_seg

        write_dicom_seg(labelmap, mesh.table, dicom_seg)
    return other_voxels


def face_labels(faces: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(m,) label of each of the (m, 3) ``faces``: the majority of its corners' (n,)
    ``labels`` (the first corner on a 3-way tie).

    Every face belongs to exactly one label, so the per-label parts tile the surface.
    """
    import numpy as np

    lab = np.asarray(labels)[np.asarray(faces)]
    out = lab[:, 0].copy()
    take1 = (lab[:, 1] == lab[:, 2]) & (lab[:, 0] != lab[:, 1])
    out[take1] = lab[take1, 1]
    return out


def label_part(mesh: LabelledMesh, label_id: int, flabels: np.ndarray | None = None) -> LabelledMesh | None:
    """The faces of ``label_id`` (by :func:`face_labels`, or the given (m,) ``flabels``) as a
    compact mesh with only the vertices they use; None if the label owns no face."""
    import numpy as np

    from atlasseg.core.mesh import LabelledMesh, LabelTable

    if flabels is None:
        flabels = face_labels(mesh.faces, mesh.labels)
    faces = mesh.faces[flabels == label_id]
    if not len(faces):
        return None
    used, inverse = np.unique(faces.ravel(), return_inverse=True)
    lab = mesh.table.get(label_id)
    table = LabelTable((lab,)) if lab is not None else LabelTable()
    return LabelledMesh(
        mesh.points[used],
        inverse.reshape(-1, 3),
        np.full(len(used), label_id, dtype=np.int32),
        table,
    )


def safe_name(text: str) -> str:
    """A file-name-safe version of a label name (keeps letters of any script)."""
    s = re.sub(r"[^\w\-]+", "_", text.strip(), flags=re.UNICODE).strip("_")
    return s[:60] or "label"


def part_file_name(label_id: int, name: str, prefix: str = "") -> str:
    """The file name of one label's STL: ``<prefix><id>_<name>.stl`` (the id on 2 digits)."""
    return f"{prefix}{label_id:02d}_{safe_name(name)}.stl"


def part_file_names(meshes, prefix: str = "") -> list[str]:
    """Every per-label STL name the labels of the ``meshes``' tables can give (a superset of
    what :func:`write_label_parts` writes for a result labelled from them: its bones and
    ``00_other.stl``)."""
    from atlasseg.core.mesh import OTHER_NAME, UNLABELLED

    names = {part_file_name(lab.id, lab.name, prefix) for m in meshes for lab in m.table.entries}
    return sorted(names | {part_file_name(UNLABELLED, OTHER_NAME, prefix)})


def write_label_parts(mesh: LabelledMesh, folder, *, prefix: str = "") -> dict[int, Path]:
    """One binary STL per label owning faces of ``mesh``, ``<prefix><id>_<name>.stl`` in
    ``folder`` (made if missing, not its parents), each written atomically.

    Every path is checked before any file is written. Faces of label 0 are the part
    ``<prefix>00_other.stl`` when ``mesh.table`` has entry 0 (a segmentation result: the
    not-skull surface, kept so it can be checked) and are not exported otherwise (an
    atlas's unpainted faces). Returns {label id: path}, by id.
    """
    import numpy as np

    from atlasseg.core.errors import MeshWriteError
    from atlasseg.core.io import check_writable, write_mesh

    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise MeshWriteError(f"cannot export to {folder}: not a directory")
    flabels = face_labels(mesh.faces, mesh.labels)
    ids = [int(i) for i in np.unique(flabels) if i != 0 or mesh.table.other is not None]
    paths = {lid: folder / part_file_name(lid, mesh.table.name_of(lid), prefix) for lid in ids}
    if not folder.exists():
        check_writable(folder)
        try:
            folder.mkdir()
        except OSError as exc:
            raise MeshWriteError(f"cannot make {folder}: {exc.strerror or exc}") from None
    for p in paths.values():  # fail before writing anything
        check_writable(p)
    return {lid: write_mesh(label_part(mesh, lid, flabels), paths[lid]) for lid in ids}

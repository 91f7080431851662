"""Writing a (corrected) segmentation result: mesh + colour table, one STL per label, reports.

Qt-free. Every file goes through ``core.io``'s atomic writers, so a failed export leaves no
half-written file behind; failures raise :class:`core.errors.MeshWriteError`.
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from atlasseg.app.model.review import label_rows
from atlasseg.core.errors import MeshWriteError
from atlasseg.core.io import write_mesh, write_text_atomic
from atlasseg.core.mesh import LabelledMesh
from atlasseg.core.runs.evaluate import Evaluation
from atlasseg.core.runs.output_guard import check_outputs, inputs_of
from atlasseg.core.runs.outputs import (  # noqa: F401
    face_labels,
    label_part,
    part_file_names,
    safe_name,
    write_label_parts,
)


def save_result(mesh: LabelledMesh, path: str | Path, *, inputs=()) -> list[Path]:
    """Write the labelled patient (VTP/PLY/VTK) and its Slicer colour table beside it;
    refused (OutputCollision) when either lands on one of the run's ``inputs`` (paths, with
    the files read beside them)."""
    path = Path(path)
    if path.suffix.lower() not in (".vtp", ".ply", ".vtk"):
        raise MeshWriteError(f"cannot write {path}: save a result as .vtp, .ply or .vtk")
    check_outputs(inputs_of(*inputs), [("result", path), ("colour table", path.with_suffix(".ctbl"))])
    write_mesh(mesh, path, color_table=True)
    out = [path]
    if mesh.table.entries:  # write_mesh writes it for "other" alone too
        out.append(path.with_suffix(".ctbl"))
    return out


def export_label_stls(mesh: LabelledMesh, directory: str | Path, *, prefix: str = "", inputs=()) -> dict[int, Path]:
    """One binary STL per label owning faces, named ``<prefix><id>_<name>.stl``
    into an existing ``directory`` (:func:`atlasseg.core.runs.outputs.write_label_parts`).
    Returns {label id: path}."""
    if not Path(directory).is_dir():
        raise MeshWriteError(f"cannot export to {directory}: not a directory")
    check_outputs(inputs_of(*inputs), [("STL", Path(directory) / n) for n in part_file_names([mesh], prefix)])
    return write_label_parts(mesh, directory, prefix=prefix)


def report_dict(
    mesh: LabelledMesh,
    base_report: dict[str, Any] | None = None,
    evaluation: Evaluation | None = None,
    **extra: Any,
) -> dict[str, Any]:
    """The run's JSON report (``SegmentResult.report()``) updated for the current labels.

    ``labels`` lists vertex counts and areas of the (possibly corrected) labels;
    ``evaluation`` is added when a ground truth was compared.
    """
    rep = dict(base_report or {"atlasseg_report": 1})
    rows = label_rows(mesh, mesh.labels, evaluation)
    rep["labels"] = [
        {
            "id": r.id,
            "name": r.name,
            "vertices": r.vertices,
            "area": round(r.area, 6),
            **({"dice": round(r.dice, 6)} if r.dice is not None else {}),
        }
        for r in rows
        if r.id != 0
    ]
    rep["unlabelled_vertices"] = int(np.count_nonzero(mesh.labels == 0))
    rep["patient"] = {"points": mesh.n_points, "faces": mesh.n_faces}
    if evaluation is not None:
        rep["evaluation"] = evaluation.to_dict()
    rep.update(extra)
    return rep


def report_csv(mesh: LabelledMesh, evaluation: Evaluation | None = None) -> str:
    """Per-label CSV: id, name, vertices, area (and dice with a ground truth)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    head = ["id", "name", "vertices", "area"] + (["dice"] if evaluation is not None else [])
    w.writerow(head)
    for r in label_rows(mesh, mesh.labels, evaluation):
        row = [r.id, r.name, r.vertices, f"{r.area:.6g}"]
        if evaluation is not None:
            row.append("" if r.dice is None else f"{r.dice:.6f}")
        w.writerow(row)
    return buf.getvalue()


def write_report(
    path: str | Path,
    mesh: LabelledMesh,
    base_report: dict[str, Any] | None = None,
    evaluation: Evaluation | None = None,
    *,
    inputs=(),
    **extra: Any,
) -> Path:
    """Write the report as JSON (``.json``) or the per-label table as CSV (``.csv``)."""
    path = Path(path)
    check_outputs(inputs_of(*inputs), [("report", path)])
    suffix = path.suffix.lower()
    if suffix == ".json":
        text = json.dumps(report_dict(mesh, base_report, evaluation, **extra), indent=2, ensure_ascii=False) + "\n"
    elif suffix == ".csv":
        text = report_csv(mesh, evaluation)
    else:
        raise MeshWriteError(f"cannot write {path}: a report is .json or .csv")
    write_text_atomic(path, text)
    return path

"""``read_mesh`` / ``write_mesh``: the format comes from the extension."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from atlasseg.core.errors import (
    MeshReadError,
    MeshValidationError,
    MeshWriteError,
    MissingLabelsError,
)
from atlasseg.core.io.atomic import (
    check_readable,
    check_writable,
    write_bytes_atomic,
    write_text_atomic,
)
from atlasseg.core.io.color_tables import color_table_sidecar, read_color_table, write_color_table
from atlasseg.core.io.off_obj import check_off_written, off_text, read_obj, read_off
from atlasseg.core.io.ply import check_ply_written, ply_bytes, read_ply
from atlasseg.core.io.stl import check_stl_written, read_stl, stl_bytes
from atlasseg.core.io.vtk_formats import read_vtk_file, write_vtk
from atlasseg.core.mesh import MAX_COORDINATE, LabelledMesh, LabelTable, check_table_names

READ_FORMATS = (".stl", ".ply", ".obj", ".vtk", ".vtp", ".off")
WRITE_FORMATS = (".vtp", ".vtk", ".ply", ".stl", ".off")
#: the written formats that keep labels and the label table (STL and OFF are geometry only)
LABEL_FORMATS = (".vtp", ".vtk", ".ply")


def read_mesh(path: str | os.PathLike, *, require_labels: bool = False) -> LabelledMesh:
    """Read a triangle surface with its labels, if it has any.

    Parameters
    ----------
    path : path to an STL, PLY, OBJ, VTK, VTP or OFF file.
    require_labels : bool
        Raise :class:`MissingLabelsError` if the file has no ``label`` array (atlases).

    Returns
    -------
    LabelledMesh
        ``has_labels`` tells whether the file carried labels.

    Raises
    ------
    MeshReadError, MeshValidationError, MissingLabelsError
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in READ_FORMATS:
        raise MeshReadError(
            f"{path}: unknown mesh format {suffix or '(no extension)'!r}; supported: {', '.join(READ_FORMATS)}"
        )
    check_readable(path)
    reader = {
        ".stl": read_stl,
        ".ply": read_ply,
        ".off": read_off,
        ".obj": read_obj,
        ".vtk": read_vtk_file,
        ".vtp": read_vtk_file,
    }[suffix]
    try:
        points, faces, labels, table, pdata, *units = reader(path)  # units: VTP, VTK, PLY
    except MeshReadError:
        raise
    except MeshValidationError as exc:
        if str(exc).startswith(str(path)):
            raise
        raise MeshValidationError(f"{path}: {exc}") from None
    except OSError as exc:
        raise MeshReadError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except (ValueError, LookupError, TypeError, OverflowError, UnicodeDecodeError, EOFError) as exc:
        raise MeshReadError(f"{path}: corrupt or unreadable {suffix[1:].upper()} file ({exc})") from None
    _check_coordinates(points, path)
    if table is None:
        sidecar = color_table_sidecar(path)
        try:
            table = read_color_table(sidecar) if sidecar is not None else LabelTable()
        except MeshReadError as exc:
            if sidecar is None or sidecar.suffix.lower() == ".ctbl":
                raise
            # a .txt beside the mesh may be any note (README, licence): not a colour table
            warnings.warn(f"ignored {sidecar}: not a colour table ({exc})", UserWarning, stacklevel=2)
            table = LabelTable()
    has_labels = labels is not None
    if require_labels and not has_labels:
        raise MissingLabelsError(
            f"{path}: no per-vertex 'label' array, so it cannot serve as an atlas; paint one "
            "in atlasseg-gui or build one with 'atlasseg atlas-from-parts'"
        )
    try:
        mesh = LabelledMesh(
            points,
            faces,
            labels,
            table,
            pdata,
            has_labels=has_labels,
            units=units[0] if units else "",
        )
    except MeshValidationError as exc:
        raise MeshValidationError(f"{path}: {exc}") from None
    return mesh


def _check_coordinates(points, path: Path) -> None:
    """Refuse coordinates beyond :data:`atlasseg.core.mesh.MAX_COORDINATE` (NaN and
    infinities are refused by :class:`atlasseg.core.mesh.LabelledMesh`)."""
    try:
        pts = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        return  # not numbers: LabelledMesh says so
    if pts.ndim != 2 or not pts.size:
        return
    with np.errstate(invalid="ignore"):
        big = np.isfinite(pts) & (np.abs(pts) > MAX_COORDINATE)
    if big.any():
        row, col = (int(v[0]) for v in np.nonzero(big))
        raise MeshReadError(
            f"{path}: vertex {row} has a coordinate of {pts[row, col]:.3g}, beyond "
            f"+-{MAX_COORDINATE:.0e} (corrupt file, or wrong units?)"
        )


def write_mesh(mesh: LabelledMesh, path: str | os.PathLike, *, color_table: bool | None = None) -> Path:
    """Write ``mesh`` atomically; the format comes from the extension.

    Parameters
    ----------
    mesh : LabelledMesh
    path : target path ending in .vtp, .vtk, .ply, .stl or .off
    color_table : bool, optional
        Also write a Slicer ``.ctbl`` sidecar. Default: True for PLY (whose label names
        would otherwise live only in header comments), False otherwise. It is written when
        the table has any entry, so a result whose only entry is label 0 "other"
        (:attr:`atlasseg.core.mesh.LabelTable.other`) still gets ``0 other R G B 255``; a
        table with no entry at all gets none.

    Returns
    -------
    Path of the written file.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in WRITE_FORMATS:
        raise MeshWriteError(
            f"cannot write {path}: unknown output format {suffix or '(no extension)'!r}; "
            f"supported: {', '.join(WRITE_FORMATS)}"
        )
    check_writable(path)
    if suffix in LABEL_FORMATS or color_table:
        check_table_names(mesh.table, f"cannot write {path}", error=MeshWriteError)
    if color_table is None:
        color_table = suffix == ".ply"
    try:
        if suffix in (".vtp", ".vtk"):
            write_vtk(mesh, path)
        elif suffix == ".ply":
            write_bytes_atomic(path, ply_bytes(mesh), check=lambda tmp: check_ply_written(tmp, mesh))
        elif suffix == ".stl":
            write_bytes_atomic(path, stl_bytes(mesh), check=lambda tmp: check_stl_written(tmp, mesh))
        else:
            write_text_atomic(path, off_text(mesh), check=lambda tmp: check_off_written(tmp, mesh))
    except OSError as exc:
        raise MeshWriteError(f"cannot write {path}: {exc.strerror or exc}") from None
    if color_table and mesh.table.entries:  # entries, not len(): "other" alone is written too
        write_color_table(mesh.table, path.with_suffix(".ctbl"))
    return path

"""VTK legacy (.vtk) and XML PolyData (.vtp): the label contract's arrays; VTK's messages
captured per call and turned into errors (:func:`vtk_messages`)."""

from __future__ import annotations

import contextlib
import re
import threading
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from atlasseg.core.errors import MeshReadError, MeshValidationError, MeshWriteError
from atlasseg.core.io.atomic import atomic_write
from atlasseg.core.io.vtk_legacy_checks import check_legacy_structure
from atlasseg.core.io.vtp_strings import check_vtp_strings
from atlasseg.core.mesh import LabelledMesh, LabelTable, check_name, normalize_units

_CAPTURE_LOCK = threading.RLock()
_VTK_STRING = 13  # vtkmodules.util.vtkConstants.VTK_STRING


def _message_text(obj, message) -> str:
    """``"<class>: <text>"`` of an observed VTK message (its ``In file, line`` part dropped)."""
    text = " ".join(
        ln.strip()
        for ln in str(message or "").splitlines()
        if ln.strip() and not ln.strip().startswith(("ERROR: In", "Warning: In"))
    )
    text = re.sub(r"^(vtk\w+) \(0x[0-9a-f]+\): ", "", text)
    return f"{obj.GetClassName()}: {text or 'failed'}"


class VTKMessages:
    """The errors and warnings VTK raised during one call, collected instead of printed.

    Observers on the algorithm and its executive catch what those objects report; a string
    output window (in place of the process's own for the duration of the call, under a
    lock, then restored) catches what inner objects report (the legacy reader's inner
    readers, the XML parser) and VTK's generic warnings ("Error reading binary data!").
    Nothing is muted globally: the previous output window and log level come back after.
    """

    def __init__(self) -> None:
        self.errors: list[str] = []
        self.warnings: list[str] = []

    def observe(self, algo) -> None:
        """Collect ``algo``'s and its executive's ErrorEvent and WarningEvent."""
        for obj in (algo, algo.GetExecutive()):
            obj.AddObserver("ErrorEvent", self._on_error)
            obj.AddObserver("WarningEvent", self._on_warning)

    def _on_error(self, obj, event, message=None) -> None:  # VTK observer signature
        self.errors.append(_message_text(obj, message))

    def _on_warning(self, obj, event, message=None) -> None:
        self.warnings.append(_message_text(obj, message))

    # what vtkmodules.util.misc.calldata_type(VTK_STRING) sets: the observer gets the message
    # text (set by hand, so that importing this module does not import VTK)
    _on_error.CallDataType = _VTK_STRING  # type: ignore[attr-defined]
    _on_warning.CallDataType = _VTK_STRING  # type: ignore[attr-defined]

    def add_text(self, text: str) -> None:
        """Sort the output window's text into errors and warnings (data loss is an error)."""
        for block in re.split(r"\n\s*\n", text):
            lines = [ln.strip() for ln in block.strip().splitlines() if ln.strip()]
            if not lines:
                continue
            head = lines[0]
            body = " ".join(ln for ln in lines[1:] if not ln.startswith("In ")) or head
            body = re.sub(r"^(vtk\w+) \(0x[0-9a-f]+\): ", r"\1: ", body)
            if head.upper().startswith("ERROR") or re.search(r"error|premature|truncat|unexpected", body, re.I):
                self.errors.append(body)
            else:
                self.warnings.append(body)

    def first(self) -> str:
        return (self.errors or self.warnings or ["failed"])[0]


@contextlib.contextmanager
def vtk_messages() -> Iterator[VTKMessages]:
    """Capture VTK's messages for one call (see :class:`VTKMessages`)."""
    from vtkmodules.vtkCommonCore import vtkLogger, vtkOutputWindow, vtkStringOutputWindow

    found = VTKMessages()
    with _CAPTURE_LOCK:
        window = vtkStringOutputWindow()
        window.SetDisplayModeToNever()
        prev_window = vtkOutputWindow.GetInstance()
        prev_level = vtkLogger.GetCurrentVerbosityCutoff()
        vtkOutputWindow.SetInstance(window)
        vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_OFF)
        try:
            yield found
        finally:
            vtkOutputWindow.SetInstance(prev_window)
            vtkLogger.SetStderrVerbosity(prev_level)
            found.add_text(window.GetOutput() or "")


def _legacy_reader(path: Path, head: bytes):
    """The legacy reader for the dataset the header names (PolyData or UnstructuredGrid),
    so that its own errors reach our observers (the generic reader's inner reader has none)."""
    from vtkmodules.vtkIOLegacy import vtkPolyDataReader, vtkUnstructuredGridReader

    m = re.search(rb"^\s*DATASET\s+(\w+)", head, re.M | re.I)
    kind = m.group(1).upper() if m else b""
    if kind == b"POLYDATA":
        return vtkPolyDataReader()
    if kind == b"UNSTRUCTURED_GRID":
        return vtkUnstructuredGridReader()
    what = kind.decode("ascii", "replace").lower() or "no DATASET line"
    raise MeshValidationError(f"{path}: holds {what}, not a triangle surface (POLYDATA)")


#: counts a VTP header declares (Piece sizes, array tuples and components)
_VTP_COUNT = re.compile(rb'\bNumberOf\w+="(\d+)"')
#: a VTP's compressed blocks may hold far more than their bytes (zlib up to ~1000:1)
_VTP_RATIO = 1000
#: the counts of a legacy file's keyword lines (POINTS n type, POLYGONS m k, CELLS m k, ...)
_LEGACY_COUNT = re.compile(
    rb"^(?:POINTS|VERTICES|LINES|POLYGONS|TRIANGLE_STRIPS|CELLS|CELL_TYPES|"
    rb"POINT_DATA|CELL_DATA|OFFSETS|CONNECTIVITY)[ \t]+(\d+)(?:[ \t]+(\d+))?",
    re.M,
)


def _check_declared_counts(path: Path, text: bytes, size: int, pattern: re.Pattern, ratio: int) -> None:
    """Refuse a header count that the file's ``size`` bytes cannot hold (VTK would try to
    allocate it first: ``std::bad_alloc`` aborts the process). Every declared value needs
    at least a byte, or 1/``ratio`` of one when compressed."""
    limit = ratio * size + 1000
    for m in pattern.finditer(text):
        for value in m.groups():
            if value is not None and int(value) > limit:
                raise MeshReadError(
                    f"{path}: corrupt {path.suffix[1:].upper()} file: the header declares "
                    f"{int(value)} values in a file of {size} bytes"
                )


def _vtp_counts(head: bytes) -> tuple[int, int] | None:
    """(points, polys + strips) the first ``<Piece>`` of a VTP header declares, or None."""
    m = re.search(rb"<Piece\b[^>]*>", head)
    if m is None:
        return None
    attrs = dict(re.findall(rb'(\w+)="([^"]*)"', m.group(0)))
    try:
        return (
            int(attrs.get(b"NumberOfPoints", b"0")),
            int(attrs.get(b"NumberOfPolys", b"0")) + int(attrs.get(b"NumberOfStrips", b"0")),
        )
    except ValueError:
        return None


def _read_dataset(path: Path, *, warn: bool = True):
    """Run the reader of ``path`` under :func:`vtk_messages`: its output data object, or
    :class:`MeshReadError` on any error VTK reported (its warnings become Python warnings
    naming the file when ``warn``)."""
    suffix = path.suffix.lower()
    with open(path, "rb") as fh:
        head = fh.read(4096)
    if suffix == ".vtp":
        if b"<VTKFile" not in head[:256] and b"<?xml" not in head[:256]:
            raise MeshReadError(f"{path}: not a VTP (XML) file")
        data = path.read_bytes()
        cut = data.find(b"<AppendedData")
        _check_declared_counts(path, data if cut < 0 else data[:cut], len(data), _VTP_COUNT, _VTP_RATIO)
        check_vtp_strings(path, data)  # before VTK trusts their counts
        from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

        reader = vtkXMLPolyDataReader()
    else:
        if not head.startswith(b"# vtk DataFile"):
            raise MeshReadError(f"{path}: not a legacy VTK file (no '# vtk DataFile' header)")
        reader = _legacy_reader(path, head[:1024])
        data = path.read_bytes()
        keyword_lines = check_legacy_structure(path, data)
        _check_declared_counts(path, keyword_lines, len(data), _LEGACY_COUNT, 1)
    with vtk_messages() as found:
        found.observe(reader)
        reader.SetFileName(str(path))
        reader.Update()
    kind = suffix[1:].upper()
    if found.errors:
        raise MeshReadError(f"{path}: corrupt or truncated {kind} file ({found.first()})")
    for text in found.warnings if warn else ():
        warnings.warn(f"{path}: VTK: {text}", UserWarning, stacklevel=4)
    output = reader.GetOutputDataObject(0)
    if output is None:
        raise MeshReadError(f"{path}: corrupt or unreadable {kind} file")
    declared = _vtp_counts(head) if suffix == ".vtp" else None
    if declared is not None and declared != (
        output.GetNumberOfPoints(),
        output.GetNumberOfPolys() + output.GetNumberOfStrips(),
    ):
        raise MeshReadError(
            f"{path}: inconsistent VTP file: the header declares {declared[0]} points and "
            f"{declared[1]} polygons, the data holds {output.GetNumberOfPoints()} and "
            f"{output.GetNumberOfPolys() + output.GetNumberOfStrips()}"
        )
    return output


def read_vtk_file(path: Path):
    """Read a legacy VTK or XML VTP file: ``(points, faces, labels, table, point_data, units)``.

    Any error VTK reports, on the reader or an inner object, refuses the file; so do a VTP
    whose data does not hold what its header declares, and cell indices outside the points.
    """
    from vtkmodules.vtkCommonDataModel import vtkPolyData, vtkUnstructuredGrid

    output = _read_dataset(path)
    suffix = path.suffix.lower()
    if not isinstance(output, (vtkPolyData, vtkUnstructuredGrid)) or output.GetNumberOfPoints() == 0:
        if getattr(output, "GetNumberOfPoints", lambda: 0)() == 0:
            raise MeshReadError(f"{path}: file holds no points (corrupt or empty {suffix[1:].upper()})")
        raise MeshValidationError(f"{path}: holds a {output.GetClassName()}, not a triangle surface (PolyData)")
    _check_cell_ids(output, path)
    if isinstance(output, vtkUnstructuredGrid):
        output = _surface_of_grid(output, path)
    return _from_polydata(output, path)


def _check_cell_ids(data, path: Path) -> None:
    """Refuse cells whose point ids lie outside the points (a bit flip in an index) before
    any VTK filter walks them."""
    from vtkmodules.util.numpy_support import vtk_to_numpy

    n = data.GetNumberOfPoints()
    cells = (
        [data.GetCells()]
        if hasattr(data, "GetCells") and not hasattr(data, "GetPolys")
        else [data.GetVerts(), data.GetLines(), data.GetPolys(), data.GetStrips()]
    )
    for arr in cells:
        if arr is None or arr.GetNumberOfCells() == 0:
            continue
        ids = vtk_to_numpy(arr.GetConnectivityArray())
        if ids.size and (int(ids.min()) < 0 or int(ids.max()) >= n):
            bad = int(ids.max()) if int(ids.max()) >= n else int(ids.min())
            raise MeshReadError(f"{path}: corrupt file: a cell refers to point {bad}, outside 0..{n - 1}")


def _surface_of_grid(grid, path: Path):
    """The 2-D cells of an unstructured grid as PolyData on the grid's own points (order kept)."""
    from vtkmodules import vtkCommonDataModel as _dm
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkFiltersGeometry import vtkDataSetSurfaceFilter

    from atlasseg.core.polydata import polydata_points, polydata_triangles, triangles_polydata

    # vtkCellTypes.GetDimension is deprecated since VTK 9.6
    utils = getattr(_dm, "vtkCellTypeUtilities", _dm.vtkCellTypes)
    types = grid.GetCellTypesArray()
    dims = {utils.GetDimension(int(t)) for t in np.unique(vtk_to_numpy(types))} if types else set()
    if 3 in dims:
        raise MeshValidationError(
            f"{path}: holds a volume mesh (3-D cells), not a surface; extract its boundary surface first"
        )
    # the surface filter renumbers the points: map its triangles back onto the file's
    # points so the vertex order (and every point array) stays as in the file
    extract = vtkDataSetSurfaceFilter()
    extract.SetInputData(grid)
    extract.PassThroughPointIdsOn()
    with vtk_messages() as found:
        found.observe(extract)
        extract.Update()
    if found.errors:
        raise MeshReadError(f"{path}: cannot extract the surface of the grid ({found.first()})")
    surf = extract.GetOutput()
    orig = vtk_to_numpy(surf.GetPointData().GetArray(extract.GetOriginalPointIdsName())).astype(np.int64)
    out = triangles_polydata(polydata_points(grid), orig[polydata_triangles(surf)])
    out.GetPointData().ShallowCopy(grid.GetPointData())
    out.GetFieldData().ShallowCopy(grid.GetFieldData())
    return out


def _from_polydata(poly, path: Path):
    """(points, faces, labels, table, point_data, units) of a ``vtkPolyData``: its polygons
    and strips as triangles; vertices and lines are ignored (the point set and order
    unchanged). ``units`` is the field string array ``units`` (or ``length_unit``), else ""."""
    from atlasseg.core.polydata import data_arrays, polydata_points, polydata_triangles

    if poly.GetNumberOfPolys() + poly.GetNumberOfStrips() == 0:
        raise MeshValidationError(f"{path}: mesh has no faces (a point cloud or lines?); a triangle surface is needed")
    faces = polydata_triangles(poly)
    points = polydata_points(poly)
    arrays = data_arrays(poly.GetPointData())
    labels = None
    if "label" in arrays:
        labels = arrays["label"]
        if isinstance(labels, list) or labels.ndim != 1:
            raise MeshValidationError(f"{path}: 'label' array must have one component")
    pdata = {
        key: arr
        for key, arr in arrays.items()
        if key != "label"
        and not key.startswith("vtk")
        and key != "Normals"
        and isinstance(arr, np.ndarray)
        and arr.dtype.kind in "fiub"
    }
    table = None
    fd = data_arrays(poly.GetFieldData())
    if "label_ids" in fd and isinstance(fd["label_ids"], np.ndarray):
        ids = fd["label_ids"].astype(np.int64).ravel()
        names = fd.get("label_names")
        names = [str(s) for s in np.asarray(names).ravel()] if names is not None else [f"label {i}" for i in ids]
        for i, name in zip(ids, names):
            check_name(name, f"{path}: label_names entry of label {i}", error=MeshReadError)
        colors = fd.get("label_colors")
        colors = np.asarray(colors).reshape(-1, 3) if colors is not None else None
        table = LabelTable.from_arrays(ids, names, colors)
    units = next((fd[k] for k in ("units", "length_unit") if k in fd), None)
    units = normalize_units(np.asarray(units).ravel()[0]) if units is not None and np.size(units) else ""
    return points, faces, labels, table, pdata, units


def _labelled_polydata(mesh: LabelledMesh):
    """The ``vtkPolyData`` of ``mesh``: point arrays ``label`` (when it has labels) and its
    point data; field arrays ``label_ids``, ``label_names`` (UTF-8), ``label_colors`` and,
    when known, ``units`` (one string)."""
    from atlasseg.core.polydata import add_field_array, add_point_array, triangles_polydata

    poly = triangles_polydata(mesh.points, mesh.faces)
    if mesh.has_labels:
        add_point_array(poly, "label", mesh.labels)
    for key, arr in mesh.point_data.items():
        add_point_array(poly, key, arr)
    entries = mesh.table.entries  # entry 0 ("other") of a result first
    if entries:
        add_field_array(poly, "label_ids", np.array([lab.id for lab in entries], dtype=np.int32))
        add_field_array(poly, "label_names", [lab.name for lab in entries])
        add_field_array(poly, "label_colors", np.array([lab.color for lab in entries], dtype=np.uint8))
    if mesh.units:
        add_field_array(poly, "units", [mesh.units])
    return poly


def write_vtk(mesh: LabelledMesh, path: Path) -> None:
    """Write ``mesh`` as VTP (raw appended, LZ4) or binary legacy VTK, atomically.

    VTK's errors become a :class:`MeshWriteError`, and before the rename the file is read
    back: it must hold the mesh's points and triangles (a short write never gets the name).
    """
    from vtkmodules.vtkIOLegacy import vtkPolyDataWriter
    from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter

    poly = _labelled_polydata(mesh)
    with atomic_write(path, check=lambda tmp: _check_written(tmp, path, mesh)) as tmp:
        if path.suffix.lower() == ".vtp":
            writer = vtkXMLPolyDataWriter()
            # raw (not base64) appended data, LZ4-compressed: at 120k vertices 0.02 s to write
            # and 0.02 s to read against 0.19 / 0.06 s for base64 zlib level 1, at about the
            # same size; every VTK since 8.0 reads it (3D Slicer, ParaView >= 5.5)
            writer.SetDataModeToAppended()
            writer.EncodeAppendedDataOff()
            writer.SetCompressorTypeToLZ4()
        else:
            writer = vtkPolyDataWriter()
            writer.SetFileTypeToBinary()
        writer.SetFileName(str(tmp))
        writer.SetInputData(poly)
        with vtk_messages() as found:  # the error becomes our one-line message instead
            found.observe(writer)
            ok = writer.Write() == 1
        if not ok or found.errors:
            raise MeshWriteError(f"cannot write {path}: VTK writer failed (disk full?)")


def _check_written(tmp: Path, path: Path, mesh: LabelledMesh) -> None:
    """Read ``tmp`` back: :class:`MeshWriteError` unless it holds ``mesh``'s point and
    triangle counts without a VTK error (a truncated or short-written file)."""
    try:
        out = _read_dataset(tmp, warn=False)
    except (MeshReadError, MeshValidationError):
        raise MeshWriteError(
            f"cannot write {path}: the written file does not read back (short write: disk full?)"
        ) from None
    got = (out.GetNumberOfPoints(), out.GetNumberOfPolys())
    if got != (mesh.n_points, mesh.n_faces):
        raise MeshWriteError(
            f"cannot write {path}: the written file holds {got[0]} points and "
            f"{got[1]} triangles instead of {mesh.n_points} and {mesh.n_faces}"
        )

"""VTK legacy (.vtk) and XML PolyData (.vtp): the label contract's arrays, VTK kept quiet."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from atlasseg.core.errors import MeshReadError, MeshValidationError, MeshWriteError
from atlasseg.core.io.atomic import atomic_write
from atlasseg.core.mesh import LabelledMesh, LabelTable


class _VTKErrors:
    """Collects ErrorEvents from a VTK algorithm instead of printing them."""

    def __init__(self) -> None:
        self.messages: list[str] = []

    def __call__(self, obj, event, *args) -> None:  # VTK observer signature
        self.messages.append(event)

    def attach(self, algo) -> None:
        algo.AddObserver("ErrorEvent", self)
        algo.AddObserver("WarningEvent", lambda *a: None)


def read_vtk_file(path: Path):
    """Read a legacy VTK or XML VTP file: ``(points, faces, labels, table, point_data)``."""
    suffix = path.suffix.lower()
    if suffix == ".vtp":
        with open(path, "rb") as fh:
            head = fh.read(256)
        if b"<VTKFile" not in head and b"<?xml" not in head:
            raise MeshReadError(f"{path}: not a VTP (XML) file")
        from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

        reader = vtkXMLPolyDataReader()
    elif suffix == ".vtk":
        with open(path, "rb") as fh:
            head = fh.read(64)
        if not head.startswith(b"# vtk DataFile"):
            raise MeshReadError(f"{path}: not a legacy VTK file (no '# vtk DataFile' header)")
        from vtkmodules.vtkIOLegacy import vtkGenericDataObjectReader

        reader = vtkGenericDataObjectReader()
    else:  # the OBJ reader's module alone costs ~20 ms to import: only when needed
        from vtkmodules.vtkIOGeometry import vtkOBJReader

        reader = vtkOBJReader()
    errors = _VTKErrors()
    errors.attach(reader)
    reader.SetFileName(str(path))
    from vtkmodules.vtkCommonCore import vtkObject

    prev = vtkObject.GetGlobalWarningDisplay()
    vtkObject.GlobalWarningDisplayOff()
    try:
        reader.Update()
    finally:
        vtkObject.SetGlobalWarningDisplay(prev)
    output = reader.GetOutputDataObject(0)
    if errors.messages or output is None:
        raise MeshReadError(f"{path}: corrupt or unreadable {suffix[1:].upper()} file")
    from vtkmodules.vtkCommonDataModel import vtkPolyData, vtkUnstructuredGrid

    if not isinstance(output, (vtkPolyData, vtkUnstructuredGrid)) or output.GetNumberOfPoints() == 0:
        if getattr(output, "GetNumberOfPoints", lambda: 0)() == 0:
            raise MeshReadError(f"{path}: file holds no points (corrupt or empty {suffix[1:].upper()})")
        raise MeshValidationError(
            f"{path}: holds a {output.GetClassName()}, not a triangle surface (PolyData)"
        )
    if isinstance(output, vtkUnstructuredGrid):
        output = _surface_of_grid(output, path)
    return _from_polydata(output, path)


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
            f"{path}: holds a volume mesh (3-D cells), not a surface; extract its "
            "boundary surface first"
        )
    # the surface filter renumbers the points: map its triangles back onto the file's
    # points so the vertex order (and every point array) stays as in the file
    extract = vtkDataSetSurfaceFilter()
    extract.SetInputData(grid)
    extract.PassThroughPointIdsOn()
    extract.Update()
    surf = extract.GetOutput()
    orig = vtk_to_numpy(surf.GetPointData().GetArray(extract.GetOriginalPointIdsName())).astype(np.int64)
    out = triangles_polydata(polydata_points(grid), orig[polydata_triangles(surf)])
    out.GetPointData().ShallowCopy(grid.GetPointData())
    out.GetFieldData().ShallowCopy(grid.GetFieldData())
    return out


def _from_polydata(poly, path: Path):
    """(points, faces, labels, table, point_data) of a ``vtkPolyData``: its polygons and
    strips as triangles; vertices and lines are ignored (the point set and order unchanged)."""
    from atlasseg.core.polydata import data_arrays, polydata_points, polydata_triangles

    if poly.GetNumberOfPolys() + poly.GetNumberOfStrips() == 0:
        raise MeshValidationError(
            f"{path}: mesh has no faces (a point cloud or lines?); a triangle surface is needed"
        )
    faces = polydata_triangles(poly)
    points = polydata_points(poly)
    arrays = data_arrays(poly.GetPointData())
    labels = None
    if "label" in arrays:
        labels = arrays["label"]
        if isinstance(labels, list) or labels.ndim != 1:
            raise MeshValidationError(f"{path}: 'label' array must have one component")
    pdata = {key: arr for key, arr in arrays.items()
             if key != "label" and not key.startswith("vtk") and key != "Normals"
             and isinstance(arr, np.ndarray) and arr.dtype.kind in "fiub"}
    table = None
    fd = data_arrays(poly.GetFieldData())
    if "label_ids" in fd and isinstance(fd["label_ids"], np.ndarray):
        ids = fd["label_ids"].astype(np.int64).ravel()
        names = fd.get("label_names")
        names = [str(s) for s in np.asarray(names).ravel()] if names is not None else [
            f"label {i}" for i in ids
        ]
        colors = fd.get("label_colors")
        colors = np.asarray(colors).reshape(-1, 3) if colors is not None else None
        table = LabelTable.from_arrays(ids, names, colors)
    return points, faces, labels, table, pdata


def _labelled_polydata(mesh: LabelledMesh):
    """The ``vtkPolyData`` of ``mesh``: point arrays ``label`` (when it has labels) and its
    point data; field arrays ``label_ids``, ``label_names`` (UTF-8) and ``label_colors``."""
    from atlasseg.core.polydata import add_field_array, add_point_array, triangles_polydata

    poly = triangles_polydata(mesh.points, mesh.faces)
    if mesh.has_labels:
        add_point_array(poly, "label", mesh.labels)
    for key, arr in mesh.point_data.items():
        add_point_array(poly, key, arr)
    table = mesh.table
    if len(table):
        add_field_array(poly, "label_ids", table.ids.astype(np.int32))
        add_field_array(poly, "label_names", list(table.names))
        add_field_array(poly, "label_colors", table.colors.astype(np.uint8))
    return poly


def write_vtk(mesh: LabelledMesh, path: Path) -> None:
    from vtkmodules.vtkIOLegacy import vtkPolyDataWriter
    from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter

    poly = _labelled_polydata(mesh)
    with atomic_write(path) as tmp:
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
        errors = _VTKErrors()
        errors.attach(writer)
        from vtkmodules.vtkCommonCore import vtkObject

        prev = vtkObject.GetGlobalWarningDisplay()
        vtkObject.GlobalWarningDisplayOff()  # the error becomes our one-line message instead
        try:
            ok = writer.Write() == 1
        finally:
            vtkObject.SetGlobalWarningDisplay(prev)
        if not ok or errors.messages:
            raise MeshWriteError(f"cannot write {path}: VTK writer failed (disk full?)")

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
    import pyvista as pv
    from vtkmodules.vtkIOGeometry import vtkOBJReader
    from vtkmodules.vtkIOLegacy import vtkGenericDataObjectReader
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    suffix = path.suffix.lower()
    if suffix == ".vtp":
        with open(path, "rb") as fh:
            head = fh.read(256)
        if b"<VTKFile" not in head and b"<?xml" not in head:
            raise MeshReadError(f"{path}: not a VTP (XML) file")
        reader = vtkXMLPolyDataReader()
    elif suffix == ".vtk":
        with open(path, "rb") as fh:
            head = fh.read(64)
        if not head.startswith(b"# vtk DataFile"):
            raise MeshReadError(f"{path}: not a legacy VTK file (no '# vtk DataFile' header)")
        reader = vtkGenericDataObjectReader()
    else:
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
    poly = pv.wrap(output)
    if poly is None or poly.n_points == 0:
        raise MeshReadError(f"{path}: file holds no points (corrupt or empty {suffix[1:].upper()})")
    if not isinstance(poly, pv.PolyData):
        if not isinstance(poly, pv.UnstructuredGrid):
            raise MeshValidationError(
                f"{path}: holds a {type(poly).__name__}, not a triangle surface (PolyData)"
            )
        poly = _surface_of_grid(poly, path)
    return _from_polydata(poly, path)


def _surface_of_grid(grid, path: Path):
    """The 2-D cells of an unstructured grid as PolyData on the grid's own points (order kept)."""
    import pyvista as pv
    from vtkmodules import vtkCommonDataModel as _dm

    # vtkCellTypes.GetDimension is deprecated since VTK 9.6
    utils = getattr(_dm, "vtkCellTypeUtilities", _dm.vtkCellTypes)
    dims = {utils.GetDimension(int(t)) for t in np.unique(grid.celltypes)}
    if 3 in dims:
        raise MeshValidationError(
            f"{path}: holds a volume mesh (3-D cells), not a surface; extract its "
            "boundary surface first"
        )
    # extract_surface renumbers the points: map its triangles back onto the file's
    # points so the vertex order (and every point array) stays as in the file
    from vtkmodules.vtkFiltersGeometry import vtkDataSetSurfaceFilter

    extract = vtkDataSetSurfaceFilter()  # not pyvista's: it warns about a changing default
    extract.SetInputData(grid)
    extract.PassThroughPointIdsOn()
    extract.Update()
    surf = pv.wrap(extract.GetOutput()).triangulate()
    orig = np.asarray(surf.point_data[extract.GetOriginalPointIdsName()], dtype=np.int64)
    if surf.GetNumberOfPolys():
        tri = orig[surf.faces.reshape(-1, 4)[:, 1:]]
        cells = np.hstack([np.full((len(tri), 1), 3, dtype=np.int64), tri]).ravel()
        out = pv.PolyData(np.asarray(grid.points), cells)
    else:  # no 2-D cells: a point cloud (or lines), reported by the caller
        out = pv.PolyData(np.asarray(grid.points))
    out.GetPointData().ShallowCopy(grid.GetPointData())
    out.GetFieldData().ShallowCopy(grid.GetFieldData())
    return out


def _from_polydata(poly, path: Path):
    if poly.n_cells == 0 or poly.GetNumberOfPolys() + poly.GetNumberOfStrips() == 0:
        raise MeshValidationError(
            f"{path}: mesh has no faces (a point cloud or lines?); a triangle surface is needed"
        )
    if poly.GetNumberOfLines() or poly.GetNumberOfVerts():
        # keep only the surface cells; the point set (and order) is unchanged
        from vtkmodules.vtkCommonDataModel import vtkPolyData

        clean = vtkPolyData()
        clean.SetPoints(poly.GetPoints())
        clean.SetPolys(poly.GetPolys())
        clean.SetStrips(poly.GetStrips())
        clean.GetPointData().ShallowCopy(poly.GetPointData())
        clean.GetFieldData().ShallowCopy(poly.GetFieldData())
        import pyvista as pv

        poly = pv.wrap(clean)
    if not poly.is_all_triangles:
        poly = poly.triangulate()
    faces = poly.faces.reshape(-1, 4)[:, 1:].astype(np.int64)
    points = np.asarray(poly.points, dtype=np.float64)
    labels = None
    if "label" in poly.point_data:
        labels = np.asarray(poly.point_data["label"])
        if labels.ndim != 1:
            raise MeshValidationError(f"{path}: 'label' array must have one component")
    pdata = {}
    for key in poly.point_data.keys():
        if key in ("label",) or key.startswith("vtk") or key == "Normals":
            continue
        arr = np.asarray(poly.point_data[key])
        if arr.dtype.kind in "fiub":
            pdata[key] = arr.copy()
    table = None
    fd = poly.field_data
    if "label_ids" in fd:
        ids = np.asarray(fd["label_ids"]).astype(np.int64).ravel()
        names = [str(s) for s in np.asarray(fd["label_names"]).ravel()] if "label_names" in fd else [
            f"label {i}" for i in ids
        ]
        colors = np.asarray(fd["label_colors"]).reshape(-1, 3) if "label_colors" in fd else None
        table = LabelTable.from_arrays(ids, names, colors)
    return points, faces, labels, table, pdata


def _labelled_polydata(mesh: LabelledMesh):
    import pyvista as pv

    poly = mesh.to_pyvista()
    if not mesh.has_labels:
        del poly.point_data["label"]
    table = mesh.table
    if len(table):
        poly.field_data["label_ids"] = table.ids.astype(np.int32)
        # a vtkStringArray built by hand: pyvista refuses non-ASCII strings; VTK stores UTF-8
        from vtkmodules.vtkCommonCore import vtkStringArray

        names = vtkStringArray()
        names.SetName("label_names")
        names.SetNumberOfValues(len(table))
        for i, name in enumerate(table.names):
            names.SetValue(i, name)
        poly.GetFieldData().AddArray(names)
        poly.field_data["label_colors"] = table.colors.astype(np.uint8)
    assert isinstance(poly, pv.PolyData)
    return poly


def write_vtk(mesh: LabelledMesh, path: Path) -> None:
    from vtkmodules.vtkIOLegacy import vtkPolyDataWriter
    from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter

    poly = _labelled_polydata(mesh)
    with atomic_write(path) as tmp:
        if path.suffix.lower() == ".vtp":
            writer = vtkXMLPolyDataWriter()
            writer.SetDataModeToAppended()
            writer.SetCompressorTypeToZLib()
            # level 1: ~1.7x faster than VTK's default 5 on a labelled 650k mesh, 1% larger
            writer.GetCompressor().SetCompressionLevel(1)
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

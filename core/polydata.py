"""numpy arrays <-> ``vtkPolyData``, with VTK's own modules only.

The headless paths (reading, writing, closest points) use these instead of pyvista: pyvista
costs about 0.1 s of import and a copy per wrap, for nothing the CLI needs.
"""

from __future__ import annotations

import numpy as np


def triangles_polydata(points: np.ndarray, faces: np.ndarray):
    """A ``vtkPolyData`` of triangles on ``points``.

    Parameters
    ----------
    points : (n, 3) float
        Kept as float32 where that is lossless, else float64.
    faces : (m, 3) int
        Vertex indices.
    """
    from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray
    from vtkmodules.vtkCommonCore import vtkPoints
    from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData

    pts = np.asarray(points)
    p32 = pts.astype(np.float32)
    pts = p32 if np.array_equal(p32, pts) else np.ascontiguousarray(pts, dtype=np.float64)
    vpts = vtkPoints()
    vpts.SetData(numpy_to_vtk(pts, deep=True))
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    offsets = np.arange(0, 3 * len(f) + 1, 3, dtype=np.int64)
    cells = vtkCellArray()
    cells.SetData(
        numpy_to_vtkIdTypeArray(offsets, deep=True),
        numpy_to_vtkIdTypeArray(np.ascontiguousarray(f).ravel(), deep=True),
    )
    poly = vtkPolyData()
    poly.SetPoints(vpts)
    poly.SetPolys(cells)
    return poly


def add_point_array(poly, name: str, values: np.ndarray) -> None:
    """Attach ``values`` (n,) or (n, c) to ``poly``'s point data under ``name`` (a copy)."""
    from vtkmodules.util.numpy_support import numpy_to_vtk

    arr = numpy_to_vtk(np.ascontiguousarray(values), deep=True)
    arr.SetName(name)
    poly.GetPointData().AddArray(arr)


def add_field_array(poly, name: str, values) -> None:
    """Attach a numeric array, or a list of ``str`` (a ``vtkStringArray``, UTF-8), to the
    field data."""
    if isinstance(values, (list, tuple)) and all(isinstance(v, str) for v in values):
        from vtkmodules.vtkCommonCore import vtkStringArray

        arr = vtkStringArray()
        arr.SetName(name)
        arr.SetNumberOfValues(len(values))
        for i, v in enumerate(values):
            arr.SetValue(i, v)
        poly.GetFieldData().AddArray(arr)
        return
    from vtkmodules.util.numpy_support import numpy_to_vtk

    arr = numpy_to_vtk(np.ascontiguousarray(values), deep=True)
    arr.SetName(name)
    poly.GetFieldData().AddArray(arr)


def polydata_points(poly) -> np.ndarray:
    """(n, 3) float64 copy of the points (empty for no points)."""
    from vtkmodules.util.numpy_support import vtk_to_numpy

    vpts = poly.GetPoints()
    if vpts is None or vpts.GetNumberOfPoints() == 0:
        return np.empty((0, 3))
    return np.array(vtk_to_numpy(vpts.GetData()), dtype=np.float64).reshape(-1, 3)


def polydata_triangles(poly) -> np.ndarray:
    """(m, 3) int64 triangles of the polygons and strips (others are split by VTK's
    triangle filter; vertices and lines are ignored). Point ids are unchanged."""
    from vtkmodules.util.numpy_support import vtk_to_numpy

    polys = poly.GetPolys()
    if not poly.GetNumberOfStrips() and polys.IsHomogeneous() == 3:
        return np.array(vtk_to_numpy(polys.GetConnectivityArray()), dtype=np.int64).reshape(-1, 3)
    from vtkmodules.vtkCommonDataModel import vtkPolyData
    from vtkmodules.vtkFiltersCore import vtkTriangleFilter

    surf = vtkPolyData()
    surf.SetPoints(poly.GetPoints())
    surf.SetPolys(polys)
    surf.SetStrips(poly.GetStrips())
    tri = vtkTriangleFilter()
    tri.PassVertsOff()
    tri.PassLinesOff()
    tri.SetInputData(surf)
    tri.Update()
    out = tri.GetOutput().GetPolys()
    if out.GetNumberOfCells() == 0:
        return np.empty((0, 3), dtype=np.int64)
    return np.array(vtk_to_numpy(out.GetConnectivityArray()), dtype=np.int64).reshape(-1, 3)


def data_arrays(data) -> dict[str, np.ndarray | list[str]]:
    """The named arrays of a ``vtkPointData``/``vtkFieldData``: numeric ones as numpy copies,
    string arrays as lists of ``str``; other kinds are skipped."""
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkCommonCore import vtkDataArray, vtkStringArray

    out: dict[str, np.ndarray | list[str]] = {}
    for i in range(data.GetNumberOfArrays()):
        arr = data.GetAbstractArray(i)
        name = arr.GetName() if arr is not None else None
        if not name or name in out:
            continue
        if isinstance(arr, vtkDataArray):
            out[name] = np.array(vtk_to_numpy(arr))
        elif isinstance(arr, vtkStringArray):
            out[name] = [arr.GetValue(j) for j in range(arr.GetNumberOfValues())]
    return out

"""Length units and default tool sizes of an open mesh (Qt-free).

A mesh file rarely says its unit. atlasseg treats a mesh as millimetres only when it knows:
the bundled atlas (BodyParts3D, mm), or a VTK/VTP file whose field data has a string array
``units`` (or ``length_unit``) saying ``mm``. Anything else is in its own, arbitrary units
(the bundled sample patient is ~14 units across) and sizes are shown as "units".
Tool sizes default to :data:`SIZE_FRACTION` of the mesh's bounding-box diagonal, so a mesh
in any unit is painted the same way.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

MM = "mm"
ARBITRARY = "units"
SIZE_FRACTION = 0.02  # brush, flood radius: 2 % of the diagonal


def diagonal(points: np.ndarray) -> float:
    """Length of the axis-aligned bounding box diagonal of (n, 3) ``points`` (> 0)."""
    pts = np.asarray(points, dtype=float)
    return float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0))) or 1.0


def default_size(points: np.ndarray) -> float:
    """The default brush / geodesic radius: ~2 % of the diagonal, rounded to 2 digits."""
    d = diagonal(points) * SIZE_FRACTION
    return float(f"{d:.2g}")


def _field_units(path: Path) -> str | None:
    try:
        if path.suffix.lower() == ".vtp":
            from vtkmodules.vtkIOXML import vtkXMLPolyDataReader as Reader
        elif path.suffix.lower() == ".vtk":
            from vtkmodules.vtkIOLegacy import vtkPolyDataReader as Reader
        else:
            return None
        r = Reader()
        r.SetFileName(str(path))
        r.Update()
        fd = r.GetOutput().GetFieldData()
        for name in ("units", "length_unit"):
            arr = fd.GetAbstractArray(name)
            if arr is not None and arr.GetNumberOfValues():
                return str(arr.GetVariantValue(0).ToString()).strip().lower()
    except Exception:  # noqa: BLE001 - a unit hint is optional; the mesh itself was read fine
        return None
    return None


def file_units(path: str | Path | None) -> str:
    """``"mm"`` if the file is known to be in millimetres, else ``"units"``."""
    if path is None:
        return ARBITRARY
    path = Path(path)
    try:
        from atlasseg.core.bundled import default_atlas

        if path.resolve() == Path(default_atlas()).resolve():
            return MM
    except Exception:  # noqa: BLE001 - no bundled data: nothing is known
        pass
    if path.suffix.lower() in (".vtp", ".vtk") and path.stat().st_size < 200_000_000:
        u = _field_units(path)
        if u in ("mm", "millimeter", "millimetre", "millimeters", "millimetres"):
            return MM
    return ARBITRARY


def area_unit(units: str) -> str:
    return f"{units}²"

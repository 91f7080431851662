"""Length units and default tool sizes of an open mesh (Qt-free).

A mesh file rarely says its unit. atlasseg treats a mesh as millimetres only when it knows:
the bundled atlas (BodyParts3D, mm), or a file whose reader found the unit
(:attr:`atlasseg.core.mesh.LabelledMesh.units`: VTK/VTP field data ``units``, a PLY
``comment units mm``; every writer stores it again). Anything else is in its own, arbitrary units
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


def file_units(path: str | Path | None, mesh_units: str = "") -> str:
    """The unit of a mesh read from ``path``: ``mesh_units`` as its reader found it in the
    file (:attr:`atlasseg.core.mesh.LabelledMesh.units`; VTP/VTK field data, a PLY header
    comment), ``"mm"`` for the bundled atlas, else ``"units"``."""
    if mesh_units:
        return mesh_units
    if path is None:
        return ARBITRARY
    try:
        from atlasseg.core.bundled import default_atlas

        if Path(path).resolve() == Path(default_atlas()).resolve():
            return MM
    except Exception:  # noqa: BLE001 - no bundled data: nothing is known
        pass
    return ARBITRARY


def saved_units(units: str) -> str:
    """What a writer stores for a document in ``units``: "" (unknown) for :data:`ARBITRARY`."""
    return "" if units == ARBITRARY else units


def area_unit(units: str) -> str:
    return f"{units}²"

"""The bundled atlas as a reference picture: the bone being painted highlighted, seen from the
editor's camera direction (the paper's painters worked beside 2-D reference pictures).

:class:`ReferenceAtlas` keeps one small off-screen render window with the bundled atlas and
renders a picture on request (``image(label_name, direction, up)``). The label is matched to
the bundled atlas by name (exact, else the paper's groups, else a shared anatomical word).
"""

from __future__ import annotations

import re

import numpy as np

from atlasseg.app.model.document import PAPER_GROUPS

HIGHLIGHT = (255, 60, 200)
OTHERS = (205, 205, 200)
_GENERIC = {"bone", "bones", "left", "right", "and", "the", "of", "upper", "lower"}


def match_labels(name: str, table) -> list[int]:
    """Ids of the labels of ``table`` that the label called ``name`` stands for."""
    n = name.strip().lower()
    if not n:
        return []
    exact = [int(lab.id) for lab in table if lab.name.lower() == n]
    if exact:
        return exact
    for group, keys in PAPER_GROUPS:
        if group == n or " + " in n:
            parts = keys if group == n else [p.strip() for p in n.split(" + ")]
            ids = [int(lab.id) for lab in table if any(k in lab.name.lower() for k in parts)]
            if ids:
                return ids
    words = {w for w in re.findall(r"[a-z]+", n) if w not in _GENERIC and len(w) > 3}
    return [int(lab.id) for lab in table if words & {w for w in re.findall(r"[a-z]+", lab.name.lower())}]


class ReferenceAtlas:
    """Off-screen pictures of the bundled atlas (created lazily, closed with :meth:`close`)."""

    def __init__(self, size=(360, 300)) -> None:
        self.size = size
        self._plotter = None
        self._mesh = None
        self._rgba = None

    @property
    def mesh(self):
        if self._mesh is None:
            from atlasseg.core.bundled import default_atlas
            from atlasseg.core.io import read_mesh

            self._mesh = read_mesh(default_atlas())
        return self._mesh

    def _setup(self) -> None:
        import pyvista as pv
        from vtkmodules.util.numpy_support import numpy_to_vtk, vtk_to_numpy
        from vtkmodules.vtkRenderingCore import vtkActor, vtkPolyDataMapper

        mesh = self.mesh
        # no multisampling (with software GL it multiplies the cost of the render several
        # times, on the GUI thread after each camera move): FXAA smooths the edges instead
        p = pv.Plotter(off_screen=True, window_size=list(self.size))
        p.render_window.SetMultiSamples(0)
        p.enable_anti_aliasing("fxaa")
        p.set_background((0.16, 0.17, 0.20))
        poly = mesh.to_pyvista()
        poly.compute_normals(inplace=True, cell_normals=False, split_vertices=False)
        rgba = np.full((mesh.n_points, 4), 255, dtype=np.uint8)
        rgba[:, :3] = OTHERS
        arr = numpy_to_vtk(rgba, deep=True)
        arr.SetName("rgba")
        poly.GetPointData().SetScalars(arr)
        mapper = vtkPolyDataMapper()
        mapper.SetInputData(poly)
        mapper.SetColorModeToDirectScalars()
        mapper.SetScalarModeToUsePointData()
        actor = vtkActor()
        actor.SetMapper(mapper)
        actor.GetProperty().SetInterpolationToPhong()
        p.renderer.AddActor(actor)
        self._rgba = vtk_to_numpy(poly.GetPointData().GetScalars())
        self._poly = poly
        self._plotter = p

    def image(self, label_name: str, direction, up) -> np.ndarray:
        """(h, w, 3) uint8 picture with the label ``label_name`` highlighted."""
        if self._plotter is None:
            self._setup()
        mesh = self.mesh
        ids = match_labels(label_name, mesh.table)
        self._rgba[:, :3] = OTHERS
        if ids:
            self._rgba[np.isin(mesh.labels, ids), :3] = HIGHLIGHT
        self._poly.GetPointData().GetScalars().Modified()
        p = self._plotter
        d = np.asarray(direction, dtype=float)
        d = d / (np.linalg.norm(d) or 1.0)
        lo, hi = mesh.points.min(axis=0), mesh.points.max(axis=0)
        c = (lo + hi) / 2
        cam = p.renderer.GetActiveCamera()
        cam.SetFocalPoint(*c)
        cam.SetPosition(*(c - d * np.linalg.norm(hi - lo) * 2))
        cam.SetViewUp(*[float(x) for x in up])
        p.renderer.ResetCamera()
        p.renderer.camera.is_set = True  # pyvista must not put back its default view
        p.renderer.ResetCameraClippingRange()
        p.render_window.Render()  # (pyvista's render() skips a plotter never shown)
        from vtkmodules.util.numpy_support import vtk_to_numpy
        from vtkmodules.vtkRenderingCore import vtkWindowToImageFilter

        grab = vtkWindowToImageFilter()
        grab.SetInput(p.render_window)
        grab.SetInputBufferTypeToRGB()
        grab.ReadFrontBufferOff()
        grab.ShouldRerenderOff()  # the frame just rendered, not a second render
        grab.Update()
        img = grab.GetOutput()
        w, h, _ = img.GetDimensions()
        arr = vtk_to_numpy(img.GetPointData().GetScalars()).reshape(h, w, 3)
        return np.ascontiguousarray(arr[::-1])

    def close(self) -> None:
        if self._plotter is not None:
            self._plotter.close()
            self._plotter = None

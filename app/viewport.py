"""The 3-D viewport: the only code in atlasseg that creates or updates VTK actors.

Each shown mesh has a string key (``"atlas"``, ``"patient"``, ...). Its actor carries a
per-vertex RGBA uint8 array that painting updates **in place** (a numpy view on the VTK
array, then ``Modified()``), followed by a single render: no actor rebuild on the hot path.
Picking uses a :class:`vtkCellPicker` with a static cell locator per mesh (built once), and
takes the nearest corner of the picked triangle.

**Fluid without a GPU.** The level of detail follows the measured frame time: when a full
frame of the meshes took more than :data:`LOD_FRAME_MS` (software GL, a shared CPU), a mesh of
more than :data:`LOD_MIN_FACES` triangles gets a decimated proxy (about :data:`LOD_FACES`
triangles, built on first use, each proxy vertex coloured like its nearest mesh vertex). While
the camera moves or a stroke is in progress (:meth:`Viewport.interaction`), the proxy is drawn
instead of the mesh; the full mesh comes back when the interaction ends. Software GL spends
most of a frame on per-fragment lighting, so meanwhile only the first light of the light kit
is on. When proxy frames overran :data:`FRAME_BUDGET_MS`, the next proxy is built smaller, down
to :data:`LOD_MIN_PROXY` triangles. Picks during that time cast the ray against the full mesh's
locator, so they stay exact.

**One render per action.** Every method that changes what is drawn takes ``render=``; a
caller that changes several things renders once (or uses :meth:`Viewport.hold`). A click that
the camera control also sees is drawn by the click; the camera control's release render is
skipped (:meth:`Viewport.skip_camera_render`). Cell locators for picking are built on the first
pick, not when a mesh is shown (views that are never picked never pay for one), and
``show_mesh`` takes precomputed vertex normals (prepared off the GUI thread).
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass

import numpy as np
import pyvista as pv
from PySide6 import QtCore, QtWidgets
from pyvistaqt import QtInteractor
from vtkmodules.util.numpy_support import numpy_to_vtk, vtk_to_numpy
from vtkmodules.vtkCommonCore import mutable, vtkCommand, vtkIdTypeArray, vtkLookupTable
from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkStaticCellLocator
from vtkmodules.vtkRenderingAnnotation import vtkScalarBarActor
from vtkmodules.vtkRenderingCore import vtkActor, vtkCellPicker, vtkPolyDataMapper

BACKGROUND = (0.16, 0.17, 0.20)
LOD_FRAME_MS = 40.0  # a full frame slower than this: the proxies are drawn while interacting
LOD_MIN_FACES = 80_000  # meshes above this may get a proxy (smaller ones render fast enough)
LOD_FACES = 50_000  # target size of the proxy
LOD_MIN_PROXY = 15_000  # the adaptive proxy never gets smaller than this
FRAME_BUDGET_MS = 50.0  # 20 frames/s while interacting
#: A render deferred "to the next turn" waits this long: longer than one 20 ms heartbeat, so
#: the input, repaints and timers that came due during the render before it are served first
#: (a 1 ms timer that comes due during that render is served first, and chains the two).
NEXT_TURN_MS = 25


@dataclass
class _Proxy:
    poly: pv.PolyData
    actor: object
    rgba: np.ndarray  # (k, 4) uint8 view onto the proxy's VTK scalars
    source: np.ndarray  # (k,) the mesh vertex each proxy vertex copies its colour from


def decimate(points: np.ndarray, faces: np.ndarray, target: int = LOD_FACES):
    """(points (k, 3), faces (f, 3), source (k,)): a ~``target``-triangle proxy of the surface
    (vtkQuadricClustering) and, per proxy vertex, its nearest original vertex."""
    from scipy.spatial import cKDTree
    from vtkmodules.vtkFiltersCore import vtkQuadricClustering

    poly = pv.PolyData()
    poly.points = np.asarray(points, dtype=np.float64)
    poly.SetPolys(_cells(np.asarray(faces, dtype=np.int64)))
    ext = np.ptp(points, axis=0)
    ext = np.maximum(ext, ext.max() * 1e-3)
    div = 100.0
    out = None
    for _ in range(3):
        dims = np.maximum(2, np.round(div * ext / ext.max())).astype(int)
        qc = vtkQuadricClustering()
        qc.SetInputData(poly)
        qc.SetNumberOfDivisions(*[int(d) for d in dims])
        qc.AutoAdjustNumberOfDivisionsOff()
        qc.Update()
        out = pv.wrap(qc.GetOutput())
        n = out.n_cells
        if n == 0 or abs(n - target) < 0.2 * target:
            break
        div *= float(np.sqrt(target / max(n, 1)))
    pts = np.asarray(out.points, dtype=np.float64)
    tri = out.faces.reshape(-1, 4)[:, 1:] if out.n_cells else np.zeros((0, 3), dtype=np.int64)
    _d, src = cKDTree(points).query(pts)
    return pts, np.asarray(tri, dtype=np.int64), np.asarray(src, dtype=np.int64)


@dataclass
class Pick:
    """What is under a screen position: the mesh key, vertex, cell and world point."""

    key: str
    vertex: int
    cell: int
    position: np.ndarray  # (3,) world coordinates (mesh frame)


@dataclass
class _Shown:
    poly: pv.PolyData
    actor: object
    rgba: np.ndarray  # (n, 4) uint8 view onto the VTK scalars
    faces: np.ndarray  # (m, 3) all faces
    visible_faces: np.ndarray  # (k,) indices of the faces currently drawn
    locator: vtkStaticCellLocator | None  # built on the first pick (:meth:`Viewport._locator`)
    offset: np.ndarray  # (3,) display translation of the actor
    visible: bool = True  # shown (and pickable), whether the mesh or its proxy is drawn
    proxy: _Proxy | None = None


def _cells(faces: np.ndarray) -> vtkCellArray:
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    offsets = np.arange(0, 3 * len(faces) + 1, 3, dtype=np.int64)
    ca = vtkCellArray()
    off = numpy_to_vtk(offsets, deep=True, array_type=vtkIdTypeArray().GetDataType())
    conn = numpy_to_vtk(faces.ravel(), deep=True, array_type=vtkIdTypeArray().GetDataType())
    ca.SetData(off, conn)
    return ca


def _rgba_actor(points: np.ndarray, faces: np.ndarray, rgba: np.ndarray, normals: np.ndarray | None = None):
    """(PolyData, actor) of a triangle mesh coloured by per-vertex ``rgba`` (n, 4) uint8.

    The PolyData has triangles only and an "rgba" scalar array that a numpy view may update in
    place; the actor's mapper draws those colours directly. ``normals`` (n, 3) are used as the
    vertex normals when given (else VTK computes them here).
    """
    # no vertex cells: ``pv.PolyData(points)`` adds one per point, and the picker's cell
    # ids would then count them before the triangles (every pick off by n_points)
    poly = pv.PolyData()
    poly.points = np.asarray(points, dtype=np.float64)
    poly.SetPolys(_cells(faces))
    arr = numpy_to_vtk(np.ascontiguousarray(rgba, dtype=np.uint8), deep=True)
    arr.SetName("rgba")
    poly.GetPointData().SetScalars(arr)
    if normals is not None:
        nrm = numpy_to_vtk(np.ascontiguousarray(normals, dtype=np.float32), deep=True)
        nrm.SetName("Normals")
        poly.GetPointData().SetNormals(nrm)
    else:
        poly.compute_normals(
            inplace=True,
            cell_normals=False,
            split_vertices=False,
            auto_orient_normals=False,
            consistent_normals=False,
        )
    poly.GetPointData().SetActiveScalars("rgba")
    # a plain vtkPolyDataMapper: no per-update geometry filter copy (vtkDataSetMapper has one)
    mapper = vtkPolyDataMapper()
    mapper.SetInputData(poly)
    mapper.SetColorModeToDirectScalars()
    mapper.SetScalarModeToUsePointData()
    mapper.ScalarVisibilityOn()
    mapper.SetStatic(False)
    actor = vtkActor()
    actor.SetMapper(mapper)
    return poly, actor


class Viewport(QtCore.QObject):
    """Wraps a pyvistaqt :class:`QtInteractor` and owns every actor in it."""

    def __init__(self, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(parent)
        # no multisampling: on software GL (llvmpipe) it multiplies the cost of every render
        # with Qt's "offscreen" platform (no display) VTK must render off screen as well
        offscreen = QtWidgets.QApplication.platformName() == "offscreen"
        self.plotter = QtInteractor(parent, auto_update=False, multi_samples=0, off_screen=offscreen)
        self.plotter.set_background(BACKGROUND)
        self.plotter.setAcceptDrops(False)  # drops go to the main window
        self.plotter.installEventFilter(self)  # Show: the render kept while hidden
        self._stale = False  # a render was asked for while the view was not on screen
        self.widget: QtWidgets.QWidget = self.plotter
        self._meshes: dict[str, _Shown] = {}
        self._picker = vtkCellPicker()
        self._picker.SetTolerance(1e-5)
        self._picker.PickFromListOn()
        self._ring = None
        self._bar = None  # vtkScalarBarActor, made on first use
        #: point / label / line overlays: name -> (mesh key, [actors])
        self._overlays: dict[str, tuple[str, list[str]]] = {}
        self._closed = False
        self._hold = 0
        self._pending = False
        self._lod = 0  # interaction depth: > 0 draws the proxies
        self.lod_enabled = True
        self._lod_drawn = False  # a proxy was rendered during this interaction
        #: proxy size; halved (down to LOD_MIN_PROXY) when a proxy frame overran the budget
        self.lod_faces = LOD_FACES
        self._lights_off: list = []  # lights switched off while interacting
        self._lod_frame_ms: list[float] = []
        #: wall time of the last full (not proxy) frame, ms: decides the level of detail
        self.frame_ms = 0.0
        self.render_count = 0  # full-mesh renders so far
        # any render draws the proxy while interacting, also one this class did not ask for (the
        # paint that comes with the focus on a press): the interaction's end then owes a full frame
        self.plotter.render_window.AddObserver(vtkCommand.StartEvent, self._on_window_render)

    # -- meshes ---------------------------------------------------------------------------
    def show_mesh(
        self,
        key: str,
        points: np.ndarray,
        faces: np.ndarray,
        colors: np.ndarray | None = None,
        opacity: float = 1.0,
        *,
        offset=(0.0, 0.0, 0.0),
        reset_camera: bool = True,
        render: bool = True,
        normals: np.ndarray | None = None,
    ) -> None:
        """Show (or replace) mesh ``key`` with per-vertex ``colors`` (n, 3|4) uint8 and
        optional precomputed vertex ``normals`` (n, 3)."""
        self.remove(key, render=False)
        n = len(points)
        faces = np.asarray(faces, dtype=np.int64)
        rgba = np.full((n, 4), 255, dtype=np.uint8)
        if colors is not None:
            c = np.asarray(colors, dtype=np.uint8)
            rgba[:, : c.shape[1]] = c
        else:
            rgba[:, :3] = 200
        poly, actor = _rgba_actor(points, faces, rgba, normals)
        prop = actor.GetProperty()
        prop.SetInterpolationToPhong()
        prop.SetSpecular(0.15)
        prop.SetSpecularPower(20)
        prop.SetOpacity(float(opacity))
        self.plotter.renderer.AddActor(actor)
        view = vtk_to_numpy(poly.GetPointData().GetArray("rgba"))  # shares memory with VTK
        actor.SetPosition(*[float(v) for v in offset])
        self._meshes[key] = _Shown(
            poly, actor, view, faces, np.arange(len(faces)), None, np.asarray(offset, dtype=float)
        )
        self._update_pick_list()
        if reset_camera:
            self._reset_camera()
        if render:
            self.render()

    def keys(self) -> list[str]:
        return list(self._meshes)

    def has(self, key: str) -> bool:
        return key in self._meshes

    def remove(self, key: str, *, render: bool = True) -> None:
        shown = self._meshes.pop(key, None)
        if shown is not None:
            self.plotter.renderer.RemoveActor(shown.actor)
            self._drop_proxy(shown)
            self._update_pick_list()
            if render:
                self.render()

    def colors_view(self, key: str) -> np.ndarray:
        """(n, 4) uint8 RGBA array shared with VTK (write, then :meth:`mark_modified`)."""
        return self._meshes[key].rgba

    def update_colors(
        self,
        key: str,
        colors: np.ndarray,
        indices: np.ndarray | None = None,
        *,
        render: bool = True,
    ) -> None:
        """Write RGBA ``colors`` (k, 4) at ``indices`` (or all) in place, then render once."""
        shown = self._meshes[key]
        if indices is None:
            shown.rgba[:] = colors
        else:
            shown.rgba[indices] = colors
        self.mark_modified(key, render=render)

    def mark_modified(self, key: str, *, render: bool = True) -> None:
        shown = self._meshes[key]
        shown.poly.GetPointData().GetScalars().Modified()
        if shown.proxy is not None and self._lod:
            shown.proxy.rgba[:] = shown.rgba[shown.proxy.source]
            shown.proxy.poly.GetPointData().GetScalars().Modified()
        if render:
            self.render()

    def set_visible_faces(self, key: str, face_mask: np.ndarray | None, *, render: bool = True) -> None:
        """Draw only the faces where ``face_mask`` is True (None: all); vertex ids keep."""
        shown = self._meshes[key]
        idx = np.arange(len(shown.faces)) if face_mask is None else np.flatnonzero(face_mask)
        if idx.size == shown.visible_faces.size and np.array_equal(idx, shown.visible_faces):
            return
        shown.visible_faces = idx
        self._drop_proxy(shown)  # rebuilt from the faces now drawn on next use
        shown.poly.SetPolys(_cells(shown.faces[idx]))
        shown.poly.Modified()
        shown.locator = None  # rebuilt on the next pick
        self._update_pick_list()
        if render:
            self.render()

    def set_opacity(self, key: str, opacity: float, *, render: bool = True) -> None:
        self._meshes[key].actor.GetProperty().SetOpacity(float(opacity))
        if render:
            self.render()

    def set_lit(self, key: str, lit: bool, *, render: bool = True) -> None:
        """Shade mesh ``key`` by the lights (True) or show its colours as they are (False:
        a CT slice, whose grey levels are data)."""
        self._meshes[key].actor.GetProperty().SetLighting(bool(lit))
        if render:
            self.render()

    def set_mesh_visible(self, key: str, visible: bool, *, render: bool = True) -> None:
        shown = self._meshes[key]
        shown.visible = bool(visible)
        lod = bool(self._lod) and shown.proxy is not None
        shown.actor.SetVisibility(shown.visible and not lod)
        if shown.proxy is not None:
            shown.proxy.actor.SetVisibility(shown.visible and lod)
        self._update_pick_list()
        self._sync_overlays(key, shown.visible)
        if render:
            self.render()

    def offset(self, key: str) -> np.ndarray:
        return self._meshes[key].offset

    def _update_pick_list(self) -> None:
        self._picker.InitializePickList()
        for shown in self._meshes.values():
            if shown.actor.GetVisibility():
                self._picker.AddPickList(shown.actor)

    @staticmethod
    def _locator(shown: _Shown) -> vtkStaticCellLocator:
        """The mesh's cell locator, built on first use."""
        if shown.locator is None:
            shown.locator = vtkStaticCellLocator()
            shown.locator.SetDataSet(shown.poly)
            shown.locator.BuildLocator()
        return shown.locator

    # -- level of detail while interacting ------------------------------------------------
    def wants_proxy(self) -> bool:
        """True when the next interaction draws proxies: the last full frame was slower than
        :data:`LOD_FRAME_MS` and some mesh is big enough to have one."""
        return (
            self.lod_enabled
            and self.frame_ms > LOD_FRAME_MS
            and any(len(m.visible_faces) > LOD_MIN_FACES for m in self._meshes.values())
        )

    def _proxy(self, shown: _Shown) -> _Proxy | None:
        if shown.proxy is None and len(shown.visible_faces) > LOD_MIN_FACES:
            pts, tri, src = decimate(np.asarray(shown.poly.points), shown.faces[shown.visible_faces], self.lod_faces)
            poly, actor = _rgba_actor(pts, tri, shown.rgba[src])
            actor.SetProperty(shown.actor.GetProperty())
            actor.SetPosition(*shown.actor.GetPosition())
            actor.SetPickable(False)
            actor.SetVisibility(False)
            self.plotter.renderer.AddActor(actor)
            shown.proxy = _Proxy(poly, actor, vtk_to_numpy(poly.GetPointData().GetArray("rgba")), src)
        return shown.proxy

    def _drop_proxy(self, shown: _Shown) -> None:
        if shown.proxy is not None:
            self.plotter.renderer.RemoveActor(shown.proxy.actor)
            shown.proxy = None

    @property
    def interacting(self) -> bool:
        return self._lod > 0

    def begin_interaction(self) -> None:
        """Draw the proxies from now on (camera moving, stroke in progress); nests."""
        self._lod += 1
        if self._lod == 1 and self.wants_proxy():
            # software GL is bound by per-fragment lighting: one light instead of the light kit's five
            lights = self.plotter.renderer.GetLights()
            lights.InitTraversal()
            items = [lights.GetNextItem() for _ in range(lights.GetNumberOfItems())]
            self._lights_off = [lt for lt in items[1:] if lt.GetSwitch()]
            for lt in self._lights_off:
                lt.SwitchOff()
            for shown in self._meshes.values():
                proxy = self._proxy(shown)
                if proxy is not None:
                    proxy.rgba[:] = shown.rgba[proxy.source]
                    proxy.poly.GetPointData().GetScalars().Modified()
                    proxy.actor.SetPosition(*shown.actor.GetPosition())
                    proxy.actor.SetVisibility(shown.visible)
                    shown.actor.SetVisibility(False)

    def end_interaction(self, *, render: bool = True) -> bool:
        """Back to the full meshes (rendered once) when the last interaction ends. Returns
        True when a proxy had been drawn and ``render`` was False: the caller owes a render."""
        if self._lod == 0:
            return False
        owed = False
        self._lod -= 1
        if self._lod == 0:
            changed = bool(self._lights_off)
            for lt in self._lights_off:
                lt.SwitchOn()
            self._lights_off = []
            for shown in self._meshes.values():
                if shown.proxy is not None:
                    shown.proxy.actor.SetVisibility(False)
                    shown.actor.SetVisibility(shown.visible)
                    changed = True
            if changed and self._lod_drawn:
                if render:
                    self.render()
                else:
                    owed = True
            self._lod_drawn = False
            self._adapt_proxy()
        return owed

    def _adapt_proxy(self) -> None:
        """Slow machine (software GL, shared CPU): a smaller proxy for the next interaction,
        sized from the median proxy frame time of this one."""
        times, self._lod_frame_ms = self._lod_frame_ms, []
        if len(times) < 3:
            return
        med = float(np.median(times))
        if med > FRAME_BUDGET_MS and self.lod_faces > LOD_MIN_PROXY:
            self.lod_faces = int(max(LOD_MIN_PROXY, self.lod_faces * FRAME_BUDGET_MS / med))
            for shown in self._meshes.values():
                self._drop_proxy(shown)

    @contextlib.contextmanager
    def interaction(self):
        """``with viewport.interaction():`` draws the proxies inside the block."""
        self.begin_interaction()
        try:
            yield
        finally:
            self.end_interaction()

    def set_backface_culling(self, key: str, on: bool) -> None:
        """Draw only the front faces of mesh ``key`` (no render)."""
        if key in self._meshes:
            self._meshes[key].actor.GetProperty().SetBackfaceCulling(bool(on))

    # -- rendering and camera -----------------------------------------------------------
    def render(self) -> None:
        """Render now, or once at the end of an enclosing :meth:`hold`, or (the view is not
        on screen: another workspace or tab) when it is shown."""
        if self._closed:
            return
        if self._hold:
            self._pending = True
            return
        if not self.plotter.isVisible():
            self._stale = True
            return
        self._stale = False
        self._render_now()

    def eventFilter(self, obj, ev) -> bool:  # noqa: N802 - Qt API
        if ev.type() == QtCore.QEvent.Type.Show and self._stale:
            if QtWidgets.QApplication.platformName() == "offscreen":
                QtCore.QTimer.singleShot(0, self.render)
            else:  # the paint that shows the widget renders the scene (pyvistaqt's paintGL
                self._stale = False  # renders on every paint a render did not ask for)
        return False

    def _proxy_shown(self) -> bool:
        """An interaction is on and a proxy is drawn in place of its mesh."""
        shown = (m.proxy is not None and m.proxy.actor.GetVisibility() for m in self._meshes.values())
        return bool(self._lod) and any(shown)

    def _render_now(self) -> None:
        if self._proxy_shown():
            self._lod_drawn = True
            t0 = time.perf_counter()
            self.plotter._render_now()
            self._lod_frame_ms.append((time.perf_counter() - t0) * 1000)
            return
        t0 = time.perf_counter()
        self.plotter._render_now()
        self.frame_ms = (time.perf_counter() - t0) * 1000
        self.render_count += 1

    def _on_window_render(self, *_args) -> None:
        if self._proxy_shown():
            self._lod_drawn = True

    def skip_camera_render(self) -> None:
        """The camera control's next render (the one its button release always makes) is
        skipped: the action of that release has drawn the frame already. Renders again
        from the next turn of the event loop."""
        iren = self.plotter.render_window.GetInteractor()
        if iren is None or self._closed or not iren.GetEnableRender():
            return
        iren.EnableRenderOff()

        def restore() -> None:
            if not self._closed:
                iren.EnableRenderOn()

        QtCore.QTimer.singleShot(0, restore)

    @contextlib.contextmanager
    def hold(self):
        """Coalesce every render requested inside the block into one at its end."""
        self._hold += 1
        try:
            yield
        finally:
            self._hold -= 1
            if not self._hold and self._pending:
                self._pending = False
                self.render()

    def _reset_camera(self) -> None:
        ren = self.plotter.renderer
        ren.ResetCamera()
        ren.ResetCameraClippingRange()
        self.plotter.renderer.camera.is_set = True  # pyvista must not reset it again

    def reset_camera(self) -> None:
        self._reset_camera()
        self.render()

    def set_view(self, direction, up, *, reset: bool = True) -> None:
        """Look along ``-direction`` (pyvista's view vector: from the focus to the camera)
        with ``up``, the meshes framed when ``reset``; no render."""
        cam = self.camera
        focal = np.array(cam.GetFocalPoint(), dtype=float)
        dist = float(np.linalg.norm(np.array(cam.GetPosition(), dtype=float) - focal)) or 1.0
        d = np.asarray(direction, dtype=float)
        cam.SetPosition(*(focal + d / (np.linalg.norm(d) or 1.0) * dist))
        cam.SetViewUp(*[float(x) for x in up])
        if reset:
            self._reset_camera()

    def view_preset(self, name: str, *, render: bool = True) -> None:
        """'front', 'back', 'left', 'right', 'top', 'bottom' or 'iso' (skull frame: -y anterior)."""
        p = self.plotter
        vector, up = {
            "front": ((0, -1, 0), (0, 0, 1)),
            "back": ((0, 1, 0), (0, 0, 1)),
            "left": ((1, 0, 0), (0, 0, 1)),
            "right": ((-1, 0, 0), (0, 0, 1)),
            "top": ((0, 0, 1), (0, 1, 0)),
            "bottom": ((0, 0, -1), (0, -1, 0)),
            "iso": ((1, -1, 0.6), (0, 0, 1)),
        }[name]
        cam = p.renderer.GetActiveCamera()
        focal = np.array(cam.GetFocalPoint(), dtype=float)
        dist = float(np.linalg.norm(np.array(cam.GetPosition()) - focal)) or 1.0
        v = np.asarray(vector, dtype=float)
        cam.SetPosition(*(focal + v / np.linalg.norm(v) * dist))
        cam.SetViewUp(*up)
        self._reset_camera()
        if render:
            self.render()

    def camera_position(self, key: str | None = None) -> np.ndarray:
        """(3,) camera position, in the frame of mesh ``key`` if given."""
        pos = np.array(self.camera.GetPosition(), dtype=float)
        if key is not None and key in self._meshes:
            pos = pos - self._meshes[key].offset
        return pos

    def view_direction(self) -> np.ndarray:
        cam = self.camera
        d = np.array(cam.GetFocalPoint(), dtype=float) - np.array(cam.GetPosition(), dtype=float)
        return d / (np.linalg.norm(d) or 1.0)

    def is_parallel(self) -> bool:
        return bool(self.camera.GetParallelProjection())

    @property
    def camera(self):
        """The vtkCamera (without pyvista's reset-on-first-access)."""
        return self.plotter.renderer.GetActiveCamera()

    # -- picking --------------------------------------------------------------------------
    def display_coords(self, x: float, y: float) -> tuple[float, float]:
        """Qt widget coordinates (logical px, y down) to VTK display coordinates."""
        ratio = self.plotter.devicePixelRatioF()
        h_device = self.plotter.render_window.GetSize()[1]
        return x * ratio, h_device - 1 - y * ratio

    def pick(self, x: float, y: float) -> Pick | None:
        """The mesh vertex under widget position (x, y), or None over the background."""
        if not self._meshes or self._closed:
            return None
        dx, dy = self.display_coords(x, y)
        if any(s.proxy is not None and s.proxy.actor.GetVisibility() for s in self._meshes.values()):
            return self._ray_pick(dx, dy)
        renderer = self.plotter.renderer
        # use the locators built once per mesh
        self._picker.RemoveAllLocators()
        for shown in self._meshes.values():
            if shown.actor.GetVisibility():
                self._picker.AddLocator(self._locator(shown))
        if not self._picker.Pick(dx, dy, 0, renderer):
            return None
        actor = self._picker.GetActor()
        cell = int(self._picker.GetCellId())
        for key, shown in self._meshes.items():
            if shown.actor is actor and 0 <= cell < len(shown.visible_faces):
                face_id = int(shown.visible_faces[cell])
                pos = np.array(self._picker.GetPickPosition()) - shown.offset
                corners = shown.faces[face_id]
                pts = shown.poly.points[corners]
                vertex = int(corners[np.argmin(np.linalg.norm(pts - pos, axis=1))])
                return Pick(key, vertex, face_id, pos)
        return None

    def _ray_pick(self, dx: float, dy: float) -> Pick | None:
        """The first surface along the view ray through display (dx, dy), from the meshes'
        full-resolution locators (used while proxies are drawn)."""
        ren = self.plotter.renderer
        ends = []
        for z in (0.0, 1.0):
            ren.SetDisplayPoint(dx, dy, z)
            ren.DisplayToWorld()
            w = np.array(ren.GetWorldPoint(), dtype=float)
            ends.append(w[:3] / (w[3] or 1.0))
        best = None
        for key, shown in self._meshes.items():
            if not shown.visible:
                continue
            a, b = ends[0] - shown.offset, ends[1] - shown.offset
            t, sub, cell = mutable(0.0), mutable(0), mutable(0)
            x, pc = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
            hit = self._locator(shown).IntersectWithLine(a, b, 0.0, t, x, pc, sub, cell)
            if hit and 0 <= int(cell) < len(shown.visible_faces):
                if best is None or float(t) < best[0]:
                    best = (float(t), key, int(cell), np.array(x, dtype=float))
        if best is None:
            return None
        _t, key, cell, pos = best
        shown = self._meshes[key]
        face_id = int(shown.visible_faces[cell])
        corners = shown.faces[face_id]
        vertex = int(corners[np.argmin(np.linalg.norm(shown.poly.points[corners] - pos, axis=1))])
        return Pick(key, vertex, face_id, pos)

    def world_to_display(self, key: str, points: np.ndarray) -> np.ndarray:
        """(k, 3) mesh-frame points to (k, 3) VTK display x, y and z-buffer depth."""
        renderer = self.plotter.renderer
        pts = np.asarray(points, dtype=float) + self._meshes[key].offset
        m = renderer.GetActiveCamera().GetCompositeProjectionTransformMatrix(renderer.GetTiledAspectRatio(), -1, 1)
        mat = np.array([[m.GetElement(i, j) for j in range(4)] for i in range(4)])
        h = np.c_[pts, np.ones(len(pts))] @ mat.T
        ndc = h[:, :3] / h[:, 3:4]
        w, hh = self.plotter.render_window.GetSize()
        vx0, vy0, vx1, vy1 = renderer.GetViewport()
        x = (ndc[:, 0] + 1) / 2 * (vx1 - vx0) * w + vx0 * w
        y = (ndc[:, 1] + 1) / 2 * (vy1 - vy0) * hh + vy0 * hh
        z = (ndc[:, 2] + 1) / 2
        return np.c_[x, y, z]

    def depth_visible(self, key: str, indices: np.ndarray, points: np.ndarray, tolerance: float = 2e-3) -> np.ndarray:
        """(k,) bool: which of the vertices pass the z-buffer test (nothing in front)."""
        if len(indices) == 0:
            return np.zeros(0, dtype=bool)
        rw = self.plotter.render_window
        w, h = rw.GetSize()
        disp = self.world_to_display(key, points[indices])
        xi = np.clip(np.round(disp[:, 0]).astype(int), 0, w - 1)
        yi = np.clip(np.round(disp[:, 1]).astype(int), 0, h - 1)
        x0, x1, y0, y1 = xi.min(), xi.max(), yi.min(), yi.max()
        from vtkmodules.vtkCommonCore import vtkFloatArray

        buf = vtkFloatArray()
        rw.GetZbufferData(int(x0), int(y0), int(x1), int(y1), buf)
        z = vtk_to_numpy(buf).reshape(y1 - y0 + 1, x1 - x0 + 1)
        # the vertex is visible if nothing is clearly in front of it in a 3x3 neighbourhood
        zz = z[(yi - y0), (xi - x0)]
        for dy in (-1, 1):
            for dx in (-1, 1):
                zz = np.maximum(zz, z[np.clip(yi - y0 + dy, 0, y1 - y0), np.clip(xi - x0 + dx, 0, x1 - x0)])
        inside = (disp[:, 0] >= 0) & (disp[:, 0] < w) & (disp[:, 1] >= 0) & (disp[:, 1] < h)
        return inside & (disp[:, 2] <= zz + tolerance)

    # -- overlays (landmarks, error vectors) --------------------------------------------
    def show_markers(
        self,
        name: str,
        key: str,
        points: np.ndarray,
        labels=None,
        *,
        color=(1.0, 0.85, 0.1),
        size: float = 12.0,
        lines: np.ndarray | None = None,
        line_color=(1.0, 0.3, 0.3),
        render: bool = True,
    ) -> None:
        """Points (k, 3) in mesh ``key``'s frame drawn as spheres, with text ``labels`` (k) and
        optional ``lines`` (s, 2, 3) segments; not pickable; shown while the mesh is."""
        self.remove_markers(name, render=False)
        if self._closed:
            return
        off = self._meshes[key].offset if key in self._meshes else np.zeros(3)
        pts = np.asarray(points, dtype=float).reshape(-1, 3) + off
        actors: list = []
        if len(pts):
            a = self.plotter.add_mesh(
                pv.PolyData(pts),
                color=color,
                point_size=size,
                render_points_as_spheres=True,
                name=f"{name}:pts",
                pickable=False,
                reset_camera=False,
                render=False,
                lighting=False,
            )
            a.SetPickable(False)
            actors.append(a)
            if labels is not None and len(labels):
                actors.append(
                    self.plotter.add_point_labels(
                        pts,
                        [str(t) for t in labels],
                        show_points=False,
                        name=f"{name}:labels",
                        font_size=12,
                        shape_opacity=0.45,
                        always_visible=True,
                        reset_camera=False,
                        render=False,
                        pickable=False,
                    )
                )
        if lines is not None and len(lines):
            seg = np.asarray(lines, dtype=float).reshape(-1, 2, 3) + off
            poly = pv.PolyData(seg.reshape(-1, 3))
            n = len(seg)
            poly.lines = np.c_[np.full(n, 2), np.arange(0, 2 * n, 2), np.arange(1, 2 * n, 2)].ravel()
            a = self.plotter.add_mesh(
                poly,
                color=line_color,
                line_width=3,
                name=f"{name}:lines",
                pickable=False,
                reset_camera=False,
                render=False,
                lighting=False,
            )
            a.SetPickable(False)
            actors.append(a)
        self._overlays[name] = (key, actors)
        visible = key not in self._meshes or self._meshes[key].visible
        for a in actors:
            a.SetVisibility(visible)
        if render:
            self.render()

    def remove_markers(self, name: str, *, render: bool = True) -> None:
        key_names = self._overlays.pop(name, None)
        if key_names is None or self._closed:
            return
        for a in key_names[1]:
            self.plotter.remove_actor(a, render=False)
        if render:
            self.render()

    def has_markers(self, name: str) -> bool:
        return name in self._overlays

    def _sync_overlays(self, key: str, visible: bool) -> None:
        for k, actors in self._overlays.values():
            if k == key:
                for a in actors:
                    a.SetVisibility(visible)

    # -- scalar bar (a colour legend) -----------------------------------------------------------------------
    def show_scalar_bar(self, title: str, colors: np.ndarray, vmin: float, vmax: float, *, render: bool = True) -> None:
        """A vertical scalar bar of ``colors`` ((k, 3) uint8) from ``vmin`` to ``vmax``."""
        lut = vtkLookupTable()
        lut.SetNumberOfTableValues(len(colors))
        for i, c in enumerate(np.asarray(colors, dtype=float) / 255.0):
            lut.SetTableValue(i, float(c[0]), float(c[1]), float(c[2]), 1.0)
        lut.SetRange(float(vmin), float(vmax) if vmax > vmin else float(vmin) + 1e-9)
        lut.Build()
        if self._bar is None:
            bar = vtkScalarBarActor()
            bar.SetOrientationToVertical()
            bar.SetPosition(0.9, 0.12)
            bar.SetPosition2(0.08, 0.76)
            bar.SetBarRatio(0.35)
            bar.SetNumberOfLabels(5)
            bar.SetLabelFormat("%.3g")
            bar.SetUnconstrainedFontSize(True)
            for prop in (bar.GetTitleTextProperty(), bar.GetLabelTextProperty()):
                prop.SetFontSize(12)
                prop.SetColor(1, 1, 1)
                prop.ShadowOff()
                prop.ItalicOff()
                prop.BoldOff()
            self.plotter.renderer.AddViewProp(bar)
            self._bar = bar
        self._bar.SetLookupTable(lut)
        self._bar.SetTitle(title)
        self._bar.SetVisibility(True)
        if render:
            self.render()

    def hide_scalar_bar(self, *, render: bool = True) -> None:
        if self._bar is not None and self._bar.GetVisibility():
            self._bar.SetVisibility(False)
            if render:
                self.render()

    @property
    def scalar_bar_visible(self) -> bool:
        return bool(self._bar is not None and self._bar.GetVisibility())

    # -- brush preview ring ---------------------------------------------------------------
    def show_ring(
        self,
        key: str,
        center: np.ndarray,
        normal: np.ndarray,
        radius: float,
        color=(1.0, 1.0, 1.0),
        *,
        render: bool = True,
    ) -> None:
        """A circle of ``radius`` mm on the surface tangent plane at ``center``."""
        off = self._meshes[key].offset if key in self._meshes else 0.0
        n = np.asarray(normal, dtype=float)
        if not np.isfinite(n).all() or np.linalg.norm(n) < 1e-9:
            n = -self.view_direction()
        c = np.asarray(center, dtype=float) + off + n * 0.05 * max(radius, 0.1)
        disc = pv.Polygon(center=c, radius=max(float(radius), 1e-3), normal=n, n_sides=48)
        if self._ring is None:
            self._ring_poly = disc.extract_all_edges()
            self._ring = self.plotter.add_mesh(
                self._ring_poly,
                color=color,
                line_width=2,
                name="__brush_ring",
                pickable=False,
                reset_camera=False,
                lighting=False,
                render=False,
            )
            self._ring.SetPickable(False)
        else:
            self._ring_poly.copy_from(disc.extract_all_edges())
            self._ring.SetVisibility(True)
        if render:
            self.render()

    def hide_ring(self, *, render: bool = True) -> None:
        if self._ring is not None and self._ring.GetVisibility():
            self._ring.SetVisibility(False)
            if render:
                self.render()

    # -- images and teardown ------------------------------------------------------------
    def screenshot(self) -> np.ndarray:
        """(h, w, 3) uint8 image of the current view (rendered now, even when not on screen)."""
        if not self._closed:
            self._render_now()
        return np.asarray(self.plotter.screenshot(return_img=True))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._lod = 0
        self._meshes.clear()
        self._ring = None
        self._bar = None
        self.plotter.close()

"""The landmarks layer in the window: atlas landmarks placed, dragged, renamed and deleted,
undoable and saved beside the atlas; the transferred landmarks on a result, with their errors.

The edits themselves are :class:`app.model.landmarks.LandmarkLayer` calls (Qt-free).
:class:`LandmarkTool` turns mouse events on the 3-D view into layer edits while the
*Landmark* tool is chosen: a click on the surface places a landmark at the picked surface
point; a press near a landmark (on screen) that is visible there drags it along the surface,
one undo step per drag. Whether a landmark is visible is a ray cast (:class:`Occlusion`): from
the eye to the landmark, through the drawn faces of its mesh. Hidden landmarks are drawn faded
and without their names; the toolbar's *Landmarks* toggle shows or hides them all.
:class:`LandmarksPanel` is the dock: the table (label, position and, with a truth
file, the error), Rename by editing the label cell, Delete, Save, Load truth.
:func:`install` wires them into the main window.
"""

from __future__ import annotations

import weakref
from collections.abc import Callable
from pathlib import Path

import numpy as np
from PySide6 import QtCore, QtWidgets

from atlasseg.app.model.landmarks import LandmarkLayer
from atlasseg.app.model.units import diagonal
from atlasseg.core.errors import AtlassegError
from atlasseg.core.io.markups import LandmarkSet

#: a press within this many logical pixels of a landmark's projection grabs it
GRAB_PX = 10.0
CLICK_SLOP = 4
ATLAS_MARKERS = "landmarks:atlas"
RESULT_MARKERS = "landmarks:result"
HIDDEN_SUFFIX = ":hidden"  # the markers of the landmarks behind the surface (faded, no names)
HIDDEN_COLOR = (0.55, 0.52, 0.42)
#: a surface closer than this fraction of the mesh diagonal to a landmark does not hide it
#: (the landmark's own neighbourhood, a landmark slightly under a decimated surface)
OCCLUSION_MARGIN = 0.01
VISIBILITY_DELAY_MS = 60  # after the camera moved: which landmarks are hidden, once
LOCATORS_KEPT = 3  # the atlas, the patient, the result
LANDMARK_FILTER = "3D Slicer markups (*.mrk.json);;Slicer fiducials (*.fcsv);;CSV (*.csv)"


class Occlusion:
    """Ray casts against the drawn faces of a document's mesh (a VTK cell locator per mesh,
    kept for the last :data:`LOCATORS_KEPT` documents and rebuilt only when the document's
    hidden labels change which faces are drawn)."""

    def __init__(self) -> None:
        # [(weak ref to the document, face key, locator, its polydata, the mesh diagonal)]
        self._cache: list[tuple] = []

    @staticmethod
    def _build(points: np.ndarray, faces: np.ndarray):
        from vtkmodules.util.numpy_support import numpy_to_vtk
        from vtkmodules.vtkCommonCore import vtkIdTypeArray, vtkPoints
        from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData, vtkStaticCellLocator

        pts = vtkPoints()
        pts.SetData(numpy_to_vtk(np.ascontiguousarray(points, dtype=np.float64), deep=True))
        id_type = vtkIdTypeArray().GetDataType()
        cells = vtkCellArray()
        cells.SetData(
            numpy_to_vtk(np.arange(0, 3 * len(faces) + 1, 3, dtype=np.int64), deep=True, array_type=id_type),
            numpy_to_vtk(np.ascontiguousarray(faces, dtype=np.int64).ravel(), deep=True, array_type=id_type),
        )
        poly = vtkPolyData()
        poly.SetPoints(pts)
        poly.SetPolys(cells)
        loc = vtkStaticCellLocator()
        loc.SetDataSet(poly)
        loc.BuildLocator()
        return loc, poly

    def locator_for(self, doc):
        """(locator, diagonal) of ``doc``'s drawn faces."""
        faces, key = doc.faces, None
        if doc.view.hidden:
            keep = ~np.isin(doc.labels, list(doc.view.hidden))[faces].any(axis=1)
            faces, key = faces[keep], hash(np.packbits(keep).tobytes())
        self._cache = [e for e in self._cache if e[0]() is not None]
        for i, (ref, k, loc, _poly, diag) in enumerate(self._cache):
            if ref() is doc:
                if k == key:
                    return loc, diag
                del self._cache[i]
                break
        loc, poly = self._build(doc.points, faces)
        self._cache = [(weakref.ref(doc), key, loc, poly, diagonal(doc.points))] + self._cache[: LOCATORS_KEPT - 1]
        return loc, self._cache[0][4]

    def visible(self, doc, points: np.ndarray, eye: np.ndarray | None, direction: np.ndarray) -> np.ndarray:
        """(k,) bool: no drawn face of ``doc``'s mesh lies between each of ``points`` (k, 3)
        and the eye, short of :data:`OCCLUSION_MARGIN` of the diagonal before the point.

        ``eye`` (3,) is the camera position (perspective) or None for a parallel projection
        along the unit ``direction`` (3,), all in the mesh's frame.
        """
        from vtkmodules.vtkCommonCore import mutable

        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        out = np.ones(len(pts), dtype=bool)
        if not len(pts) or not len(doc.faces):
            return out
        loc, diag = self.locator_for(doc)
        margin = OCCLUSION_MARGIN * diag
        for i, p in enumerate(pts):
            a = eye if eye is not None else p - direction * 2.0 * diag
            ray = p - a
            length = float(np.linalg.norm(ray))
            if length <= margin:
                continue
            b = p - ray / length * margin
            t, sub, cell = mutable(0.0), mutable(0), mutable(0)
            x, pc = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
            out[i] = not loc.IntersectWithLine(a, b, 0.0, t, x, pc, sub, cell)
        return out


class LandmarkTool(QtCore.QObject):
    """Mouse events on the viewport → landmark edits, while the ``landmark`` tool is chosen.

    Installed after :class:`~app.tools.PaintTools` so it sees the events first; it consumes
    only the presses, moves and releases of a landmark drag (a click that places a landmark
    goes on to the paint tools, which ignore it, so the camera bookkeeping stays paired).
    """

    placed = QtCore.Signal(int)
    status = QtCore.Signal(str)

    def __init__(
        self,
        window,
        layer_for: Callable[[str], LandmarkLayer | None],
        visible: Callable[[str, np.ndarray], np.ndarray],
        shown: Callable[[], bool],
    ) -> None:
        super().__init__(window)
        self.window = window
        self.layer_for = layer_for
        self.visible = visible
        self.shown = shown
        self._press: QtCore.QPointF | None = None
        self._drag: tuple[str, int] | None = None
        window.viewport.widget.installEventFilter(self)

    @property
    def active(self) -> bool:
        return self.window.tools.tool == "landmark"

    def _layer(self):
        key = self.window.workspace.active_key
        layer = self.layer_for(key) if key else None
        return key, layer

    def grab(self, x: float, y: float) -> int | None:
        """The nearest landmark of the active layer that projects within :data:`GRAB_PX` of
        (x, y) and is visible there (none behind the surface); None if there is none."""
        key, layer = self._layer()
        vp = self.window.viewport
        if layer is None or not len(layer) or not vp.has(key) or not self.shown():
            return None
        d = vp.world_to_display(key, layer.points)
        ratio = vp.plotter.devicePixelRatioF()
        h = vp.plotter.render_window.GetSize()[1]
        xy = np.c_[d[:, 0] / ratio, (h - 1 - d[:, 1]) / ratio]
        dist = np.hypot(xy[:, 0] - x, xy[:, 1] - y)
        near = np.flatnonzero((dist <= GRAB_PX) & (d[:, 2] > 0) & (d[:, 2] < 1))
        if not len(near):
            return None
        near = near[np.argsort(dist[near], kind="stable")]
        seen = near[self.visible(key, layer.points[near])]
        if not len(seen):
            self.status.emit(f"'{layer.labels[near[0]]}' is behind the surface here: turn the view to move it")
            return None
        return int(seen[0])

    def place(self, x: float, y: float) -> int | None:
        """Place a landmark at the surface point under (x, y) on the active layer's mesh;
        when nothing is placed, the status bar says why."""
        key, layer = self._layer()
        if layer is None:
            self.status.emit("landmarks go on the atlas: make the atlas the edited mesh")
            return None
        if not self.shown():
            self.status.emit("landmarks are hidden: show them (toolbar ▸ Landmarks) to place one")
            return None
        pick = self.window.viewport.pick(x, y)
        if pick is None or pick.key != key:
            self.status.emit("nothing under the cursor: click on the surface to place a landmark")
            return None
        i = layer.add(pick.position)
        self.placed.emit(i)
        self.status.emit(f"placed {layer.labels[i]}")
        return i

    def eventFilter(self, obj, ev) -> bool:  # noqa: N802 - Qt API
        if not self.active:
            return False
        E = QtCore.QEvent.Type
        et = ev.type()
        left = QtCore.Qt.MouseButton.LeftButton
        if et == E.MouseButtonPress and ev.button() == left:
            pos = ev.position()
            self._press = pos
            i = self.grab(pos.x(), pos.y())
            if i is not None:
                key, layer = self._layer()
                layer.begin_move(i)
                self._drag = (key, i)
                return True
            return False
        if et == E.MouseMove and self._drag is not None:
            key, i = self._drag
            pos = ev.position()
            pick = self.window.viewport.pick(pos.x(), pos.y())
            layer = self.layer_for(key)
            if pick is not None and pick.key == key and layer is not None:
                layer.move_to(i, pick.position)  # along the surface: always a surface point
            return True
        if et == E.MouseButtonRelease and ev.button() == left:
            press, self._press = self._press, None
            if self._drag is not None:
                key, _i = self._drag
                self._drag = None
                layer = self.layer_for(key)
                if layer is not None:
                    layer.end_move()
                return True
            pos = ev.position()
            if press is not None and abs(pos.x() - press.x()) + abs(pos.y() - press.y()) <= CLICK_SLOP:
                self.place(pos.x(), pos.y())
            return False
        return False


class LandmarksPanel(QtWidgets.QWidget):
    """The landmark table: atlas landmarks (editable) or a result's transferred ones."""

    rename_requested = QtCore.Signal(int, str)
    delete_requested = QtCore.Signal(int)
    save_requested = QtCore.Signal()
    load_truth_requested = QtCore.Signal()

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        self.title = QtWidgets.QLabel("")
        self.title.setWordWrap(True)
        self.table = QtWidgets.QTableWidget(0, 5)
        self.table.setHorizontalHeaderLabels(["label", "x", "y", "z", "error"])
        self.table.horizontalHeader().setStretchLastSection(True)
        self.table.setSelectionBehavior(QtWidgets.QAbstractItemView.SelectionBehavior.SelectRows)
        self.table.itemChanged.connect(self._item_changed)
        self.table.setToolTip(
            "The landmarks: double-click a label to rename it (undoable); with a truth "
            "file, the error of each transferred landmark"
        )
        self.delete_button = QtWidgets.QPushButton("Delete")
        self.delete_button.setToolTip("Delete the selected landmark (undoable)")
        self.delete_button.clicked.connect(self._delete)
        self.save_button = QtWidgets.QPushButton("Save")
        self.save_button.setToolTip(
            "Save the atlas with its landmarks (<atlas stem>.mrk.json beside it; as File ▸ Save)"
        )
        self.save_button.clicked.connect(self.save_requested)
        self.truth_button = QtWidgets.QPushButton("Load truth…")
        self.truth_button.setToolTip("The patient's true landmarks: error vectors and the error column")
        self.truth_button.clicked.connect(self.load_truth_requested)
        self.summary = QtWidgets.QLabel("")
        self.summary.setWordWrap(True)
        row = QtWidgets.QHBoxLayout()
        for b in (self.delete_button, self.save_button, self.truth_button):
            row.addWidget(b)
        lay = QtWidgets.QVBoxLayout(self)
        lay.addWidget(self.title)
        lay.addWidget(self.table, 1)
        lay.addLayout(row)
        lay.addWidget(self.summary)
        self.editable = False
        self._filling = False

    def show_rows(self, title: str, labels, points, errors=None, *, editable: bool) -> None:
        self.editable = editable
        self.title.setText(title)
        self._filling = True
        try:
            self.table.setRowCount(len(labels))
            err = dict(errors or {})
            for r, (lab, p) in enumerate(zip(labels, points)):
                cells = [str(lab)] + [f"{v:.2f}" for v in p] + [f"{err[lab]:.3f}" if lab in err else ""]
                for c, text in enumerate(cells):
                    item = QtWidgets.QTableWidgetItem(text)
                    flags = QtCore.Qt.ItemFlag.ItemIsSelectable | QtCore.Qt.ItemFlag.ItemIsEnabled
                    if c == 0 and editable:
                        flags |= QtCore.Qt.ItemFlag.ItemIsEditable
                    item.setFlags(flags)
                    self.table.setItem(r, c, item)
        finally:
            self._filling = False
        self.table.setColumnHidden(4, not errors)
        self.delete_button.setEnabled(editable)
        self.save_button.setEnabled(editable)
        self.truth_button.setEnabled(not editable)
        if errors:
            e = np.array(list(err.values()))
            self.summary.setText(f"{len(e)} matched: mean {e.mean():.3f}, median {np.median(e):.3f}, max {e.max():.3f}")
        else:
            self.summary.setText("")

    def error_of(self, row: int) -> str:
        item = self.table.item(row, 4)
        return item.text() if item is not None else ""

    def _item_changed(self, item) -> None:
        if not self._filling and self.editable and item.column() == 0:
            self.rename_requested.emit(item.row(), item.text())

    def _delete(self) -> None:
        rows = sorted({i.row() for i in self.table.selectedIndexes()})
        if rows:
            self.delete_requested.emit(rows[0])


class Landmarks(QtCore.QObject):
    """The window's landmarks: the atlas layer (editable, saved beside the atlas) and the
    result's transferred landmarks (shown with labels; errors against a truth file)."""

    def __init__(self, window) -> None:
        super().__init__(window)
        self.window = window
        self._none = LandmarkLayer()  # no atlas open: an empty, detached layer
        self._atlas_doc = None
        self._results = None
        self._held: Callable[[], bool] = lambda: False  # see follow_results
        self.panel = LandmarksPanel()
        window.add_dock(
            "landmarks",
            "Landmarks",
            self.panel,
            QtCore.Qt.DockWidgetArea.RightDockWidgetArea,
            has_content=window.has_document,
        )
        self.occlusion = Occlusion()
        self.shown = True
        self._hidden_now: dict[str, np.ndarray] = {}  # marker set -> the hidden mask drawn
        self.tool = LandmarkTool(window, self.layer_for, self.visible, lambda: self.shown)
        self.toggle_action = window.add_action(
            window.menu("&View"),
            "Landmarks",
            self.set_shown,
            toolbar=True,
            checkable=True,
            tip="Show or hide the landmarks and their names",
        )
        self.toggle_action.setChecked(True)
        self._vis_timer = QtCore.QTimer(self)
        self._vis_timer.setSingleShot(True)
        self._vis_timer.setInterval(VISIBILITY_DELAY_MS)
        self._vis_timer.timeout.connect(self.update_visibility)
        self._camera_mtime = -1
        window.viewport.plotter.renderer.AddObserver("EndEvent", self._after_render)
        self.tool.status.connect(lambda m: window.statusBar().showMessage(m, 4000))
        self.panel.rename_requested.connect(lambda i, t: self.atlas.rename(i, t) or self.refresh())
        self.panel.delete_requested.connect(lambda i: self.atlas.delete(i))
        self.panel.save_requested.connect(self.save)
        self.panel.load_truth_requested.connect(self.choose_truth)
        window.document_changed.connect(self._on_document_changed)

    # -- the layers -------------------------------------------------------------------------
    @property
    def atlas(self) -> LandmarkLayer:
        """The atlas document's landmarks (part of the document: its history, its dirty mark)."""
        doc = self.window.documents.get("atlas")
        return doc.landmarks if doc is not None else self._none

    def layer_for(self, key: str) -> LandmarkLayer | None:
        return self.atlas if key == "atlas" and "atlas" in self.window.documents else None

    def atlas_landmarks(self) -> LandmarkSet | None:
        """The editor's atlas landmarks (for a run with the editor's atlas), or None."""
        return self.atlas.to_set() if len(self.atlas) else None

    def _on_layer(self, what: str) -> None:
        self.draw_atlas(render=True)
        if what != "moving":
            self.refresh()
            self.window._update_title()

    # -- visibility -------------------------------------------------------------------------
    def visible(self, key: str, points: np.ndarray) -> np.ndarray:
        """(k,) bool: which of ``points`` (k, 3, mesh ``key``'s frame) the eye sees (no drawn
        face of that mesh in front; :class:`Occlusion`)."""
        vp = self.window.viewport
        doc = self.window.documents.get(key)
        if doc is None or not vp.has(key):
            return np.ones(len(points), dtype=bool)
        eye = None if vp.is_parallel() else vp.camera_position(key)
        return self.occlusion.visible(doc, points, eye, vp.view_direction())

    def set_shown(self, shown: bool) -> None:
        """Show or hide every landmark and its name (the toolbar's *Landmarks* toggle)."""
        self.shown = bool(shown)
        if self.toggle_action.isChecked() != self.shown:
            self.toggle_action.setChecked(self.shown)
        self.draw_atlas(render=False)
        self.draw_result(render=False)
        self.window.viewport.render()

    def _after_render(self, *_args) -> None:
        """After a render: if the camera moved, find the hidden landmarks again (soon, once)."""
        vp = self.window.viewport
        if vp._closed or not self._hidden_now:
            return
        mtime = vp.camera.GetMTime()
        if mtime != self._camera_mtime:
            self._camera_mtime = mtime
            self._vis_timer.start()

    def update_visibility(self, *, render: bool = True) -> None:
        """Redraw the markers whose hidden set changed since they were drawn (one render, or
        none when ``render`` is False: after code set the camera, before that render)."""
        if self.window.viewport._closed:
            return
        self._camera_mtime = self.window.viewport.camera.GetMTime()
        changed = False
        if ATLAS_MARKERS in self._hidden_now and len(self.atlas):
            if not np.array_equal(self._hidden_now[ATLAS_MARKERS], ~self.visible("atlas", self.atlas.points)):
                self.draw_atlas(render=False)
                changed = True
        lm = self.result_landmarks()
        if RESULT_MARKERS in self._hidden_now and lm is not None:
            if not np.array_equal(self._hidden_now[RESULT_MARKERS], ~self.visible("result", lm.landmarks.points)):
                self.draw_result(render=False)
                changed = True
        if changed and render:
            self.window.viewport.render()

    def _draw(self, name: str, key: str, points, labels, *, render: bool, **style) -> None:
        """The visible landmarks with their names, the hidden ones faded without names."""
        vp = self.window.viewport
        if not self.shown or not vp.has(key):
            self._hidden_now.pop(name, None)
            vp.remove_markers(name + HIDDEN_SUFFIX, render=False)
            vp.remove_markers(name, render=render)
            return
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        hidden = ~self.visible(key, pts)
        self._hidden_now[name] = hidden
        vp.show_markers(
            name,
            key,
            pts[~hidden],
            [lab for lab, h in zip(labels, hidden) if not h],
            render=False,
            **style,
        )
        if hidden.any():
            vp.show_markers(
                name + HIDDEN_SUFFIX,
                key,
                pts[hidden],
                None,
                color=HIDDEN_COLOR,
                size=7.0,
                render=False,
            )
        else:
            vp.remove_markers(name + HIDDEN_SUFFIX, render=False)
        if render:
            vp.render()

    def draw_atlas(self, *, render: bool = True) -> None:
        if "atlas" not in self.window.documents:
            self._draw(ATLAS_MARKERS, "", (), (), render=render)
            return
        self._draw(ATLAS_MARKERS, "atlas", self.atlas.points, self.atlas.labels, render=render)

    def _on_document_changed(self, key: str, what: str) -> None:
        if key == "atlas" and what == "loaded":
            doc = self.window.documents.get("atlas")
            if doc is not self._atlas_doc:
                self._atlas_doc = doc
                doc.landmarks.listeners[:] = [self._on_layer]
                self._on_layer("loaded")
                if doc.landmark_error:
                    self.window.show_error(doc.landmark_error, title="Cannot read the atlas landmarks")
        if key == "result" and what == "loaded" and not self._held():
            self.draw_result()
        if what in ("loaded", "saved"):
            self.refresh()

    # -- the result -------------------------------------------------------------------------
    def follow_results(self, controller, *, held: Callable[[], bool] = lambda: False) -> None:
        """Show the transferred landmarks of ``controller``'s runs (the segment workflow's
        :class:`~app.segment.controller.SegmentController`) on the result.

        While ``held()`` is true, a result that is loaded is not drawn at once: its owner frames
        it and then calls :meth:`draw_result`, so which landmarks are hidden is found once, for
        the camera they are seen from.
        """
        self._results = controller
        self._held = held

    def prepare(self, key: str) -> None:
        """Build the ray-cast structure of document ``key``'s drawn faces now (:class:`Occlusion`),
        so that the next draw of its landmarks only casts the rays."""
        doc = self.window.documents.get(key)
        if doc is not None and len(doc.faces):
            self.occlusion.locator_for(doc)

    def _controller(self):
        return self._results

    def result_landmarks(self):
        c = self._controller()
        return c.run.landmarks if c is not None and c.run is not None else None

    def draw_result(self, *, render: bool = True) -> None:
        vp = self.window.viewport
        lm = self.result_landmarks()
        if lm is None or not vp.has("result"):
            self._draw(RESULT_MARKERS, "", (), (), render=render)
            return
        errs = self._controller().landmark_errors
        lines = None
        if errs is not None and errs.vectors is not None:
            truth = self._controller().landmark_truth
            t_idx = {lab: i for i, lab in enumerate(truth.labels)}
            if errs.matched_by == "label":
                starts = np.array([truth.points[t_idx[n]] for n in errs.labels]).reshape(-1, 3)
            else:
                starts = truth.points
            lines = np.stack([starts, starts + errs.vectors], axis=1)
        self._draw(
            RESULT_MARKERS,
            "result",
            lm.landmarks.points,
            lm.landmarks.labels,
            color=(0.2, 1.0, 0.5),
            lines=lines,
            render=render,
        )

    def choose_truth(self) -> None:
        start = str(self.window.settings.value("last_dir", "", type=str) or Path.cwd())
        path, _ = QtWidgets.QFileDialog.getOpenFileName(
            self.window, "Load true landmarks", start, f"{LANDMARK_FILTER};;All files (*)"
        )
        if path:
            self.load_truth(path)

    def load_truth(self, path) -> bool:
        c = self._controller()
        if c is None or self.result_landmarks() is None:
            self.window.show_error(
                "no transferred landmarks yet: run a segmentation with an atlas that has landmarks",
                title="Cannot load the true landmarks",
            )
            return False
        try:
            c.load_landmark_truth(path)
        except AtlassegError as exc:
            self.window.show_error(str(exc), title="Cannot load the true landmarks")
            return False
        self.draw_result()
        self.refresh()
        return True

    # -- the panel --------------------------------------------------------------------------
    def refresh(self) -> None:
        key = self.window.workspace.active_key
        if key == "result" and self.result_landmarks() is not None:
            lm = self.result_landmarks().landmarks
            errs = self._controller().landmark_errors
            errors = dict(zip(errs.labels, errs.errors.tolist())) if errs is not None else None
            self.panel.show_rows(
                f"{len(lm)} landmarks transferred onto the patient",
                lm.labels,
                lm.points,
                errors,
                editable=False,
            )
            return
        name = self.atlas.path.name if self.atlas.path else "not saved yet"
        dirty = " (unsaved)" if self.atlas.dirty and len(self.atlas) else ""
        self.panel.show_rows(
            f"atlas landmarks: {len(self.atlas)} · {name}{dirty} — Landmark tool (K): "
            "click the surface to place, drag one to move",
            self.atlas.labels,
            self.atlas.points,
            None,
            editable="atlas" in self.window.documents,
        )

    def save(self) -> bool:
        """Save the atlas with its landmarks (they are part of the document: File ▸ Save)."""
        if "atlas" not in self.window.documents:
            return False
        self.window.set_active("atlas")
        if not self.window.save():
            return False
        self.window.statusBar().showMessage(
            f"saved the atlas with {len(self.atlas)} landmarks ({self.atlas.path.name if self.atlas.path else ''})",
            5000,
        )
        return True


def install(window) -> Landmarks:
    existing = getattr(window, "landmarks", None)
    if isinstance(existing, Landmarks):
        return existing
    lm = Landmarks(window)
    window.landmarks = lm
    return lm

"""The main window of atlasseg-gui: actions, menus, docks; wiring only.

Architecture (app/)
-------------------
``model/`` (Qt-free, tested without Qt in ``tests/app_model``)
    :class:`~app.model.document.Document`: one open mesh (geometry, the live ``labels`` array,
    label table, undo history, path, dirty flag); :class:`~app.model.document.Workspace` holds
    several documents by key (``"atlas"``, ``"patient"``, ``"result"``) and says
    which one is *active* (receives edits). ``landmarks.py``: the editable landmark layer;
    ``review.py`` / ``export.py``: a result's review maps and files; ``units.py``.
``viewport.py``
    :class:`~app.viewport.Viewport`, the only code that touches VTK actors.
    ``show_mesh(key, points, faces, colors, opacity, offset=...)`` shows any number of
    meshes side by side; ``update_colors(key, rgba, indices)`` recolours in place;
    ``pick(x, y)`` returns a :class:`~app.viewport.Pick` (key, vertex, cell, position).
``tools.py``
    :class:`~app.tools.PaintTools`: mouse events on the viewport → ``core.labels.paint`` →
    ``Document.paint``.
``panels/``
    label table, history, reference images (+ the bundled atlas with the painted bone lit,
    ``reference_atlas.py``), tool options (each ``set_document(doc)`` +
    ``on_document_changed(what, indices)``).
``workspaces.py``
    Edit atlas / Segment / Review: a central page and a dock column each, the dock layout
    saved per workspace; docks with nothing to show hidden. ``start_panel.py``: the first
    screen. ``model/units.py``: mm only when the file says so; sizes at 2 % of the diagonal.
    ``help.py``: the F1 page and its pictures.
``autosave.py``
    recovery files and the autosave timer.
``volume_open.py``
    a scan (volume file or DICOM folder) → threshold dialog → its bone surface as the patient
    document (``doc.scan`` keeps the Volume and BoneSurface for the label map).
``landmarks.py``
    the landmarks layer: the Landmark tool (place / drag a visible landmark on the surface),
    the Landmarks dock (rename, delete, save, truth errors), the show / hide toggle. The
    landmarks are part of the atlas document (``doc.landmarks``): its history, its unsaved
    mark, its autosave, and ``<atlas stem>.mrk.json`` written with it.

Extension points (used by the segmentation workflow)
----------------------------------------------------
* ``MainWindow.add_dock(name, title, widget, area, has_content=...)`` adds a dock (its
  toggle goes into the View menu and its geometry into the remembered window layout); the
  dock's ``has_content()`` says when it has something to show (else it is hidden).
* ``MainWindow.add_viewports(source)``: ``source()`` lists more 3-D views (the stage
  viewer's) for screenshots and the render settings.
* ``MainWindow.sample_inputs_chosen`` (signal: atlas path, patient path) fires when the
  start panel asks to segment the bundled sample; the workflow takes them as its inputs.
* ``MainWindow.add_central_page(name, widget)`` adds a central page (the workflow's
  ``"stages"``); ``switch_workspace("edit" | "segment" | "review")`` changes the task layout.
* The 3-D view shows only the active document, framed in its own units (``set_active``).
* ``MainWindow.menu(title)`` returns (creating if needed) a top-level menu, inserted
  before Help; ``MainWindow.add_action(menu, text, slot, shortcut=..., toolbar=...)``.
* ``MainWindow.set_document(key, doc, offset=None)`` shows any Document (e.g. a
  segmentation result) under a key; ``MainWindow.documents`` / ``workspace`` give access;
  ``MainWindow.set_active(key)`` picks which one the tools edit.
* ``MainWindow.document_changed`` (signal: key, what) fires after every edit, undo, redo,
  table change or load, so a stage viewer can follow.
* ``MainWindow.set_saver(key, saver)``: File ▸ Save, Save as and Save in the question on
  close call ``saver(ask)`` for that document (the result is saved its own way; ``ask``: a
  path must be chosen, for Save as and a document with no writable file of its own), which
  reports a save with ``document_saved(key, path, message)``. Save dialogs start at
  ``save_start(name)`` (in ``start_dir()``): never in the installed resources folder. Open
  dialogs start in the last folder used (``remember_dir``), which is never that folder either.
* ``app.__main__.build_parser()`` returns the argparse parser; new options (``--run``,
  ``--stage``) can be added there and handled after the window is built in ``main``
  through ``STARTUP_HOOKS`` (callables ``hook(window, args)``).
"""

from __future__ import annotations

import os
import weakref
from collections.abc import Callable
from pathlib import Path

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

from atlasseg.app.autosave import Autosaver, Recovery
from atlasseg.app.model.document import Document, Workspace
from atlasseg.app.model.units import default_size, diagonal
from atlasseg.app.panels.history import HistoryPanel
from atlasseg.app.panels.label_table import LabelTablePanel
from atlasseg.app.panels.reference_images import ReferenceImagesPanel
from atlasseg.app.panels.tool_options import ToolOptionsPanel
from atlasseg.app.start_panel import StartPanel
from atlasseg.app.tools import TOOL_HELP, TOOL_TITLES, TOOLS, PaintTools, tool_shortcuts
from atlasseg.app.viewport import Viewport
from atlasseg.app.workspaces import ORDER, WORKSPACES, WorkspaceManager
from atlasseg.core.bundled import resource_path
from atlasseg.core.errors import AtlassegError
from atlasseg.core.io import COLOR_TABLE_FORMATS, READ_FORMATS
from atlasseg.core.volumes.reading import VOLUME_FORMATS, is_volume_path

ICONS = resource_path("icons")
#: the installed package's own data: a save dialog never proposes a folder in it
RESOURCES_DIR = resource_path("")
MAX_RECENT = 10
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
MESH_FILTER = "Meshes ({})".format(" ".join(f"*{s}" for s in READ_FORMATS))
#: a DICOM series opens from any of its .dcm files (or its DICOMDIR): they are listed too
SCAN_FILTER = "Scans ({} *.dcm DICOMDIR)".format(" ".join(f"*{s}" for s in VOLUME_FORMATS))
OPEN_FILTER = "Meshes and scans ({} *.dcm DICOMDIR)".format(" ".join(f"*{s}" for s in READ_FORMATS + VOLUME_FORMATS))
SAVE_FILTER = "VTK PolyData (*.vtp);;PLY (*.ply);;Legacy VTK (*.vtk)"


def icon(name: str) -> QtGui.QIcon:
    path = ICONS / f"{name}.svg"
    return QtGui.QIcon(str(path)) if path.exists() else QtGui.QIcon()


class MainWindow(QtWidgets.QMainWindow):
    """The atlas editor window.

    Parameters
    ----------
    settings : QSettings, optional
        Where the window layout and recent files live (tests pass an INI file).
    recovery_dir : path, optional
        Where autosave recovery files go.
    interactive : bool
        False suppresses modal questions (screenshot mode): errors go to ``self.errors``.
    """

    document_changed = QtCore.Signal(str, str)  # key, what
    sample_inputs_chosen = QtCore.Signal(object, object)  # atlas path, patient path

    def __init__(
        self,
        settings: QtCore.QSettings | None = None,
        recovery_dir=None,
        *,
        interactive: bool = True,
        autosave_ms: int | None = None,
    ) -> None:
        super().__init__()
        self.settings = settings or QtCore.QSettings("atlasseg", "atlasseg-gui")
        self.interactive = interactive
        self.errors: list[str] = []
        self.setWindowTitle("atlasseg")
        self.setWindowIcon(icon("app"))
        self.setAcceptDrops(True)
        self.resize(1400, 900)
        self.workspace = Workspace()
        self._menus: dict[str, QtWidgets.QMenu] = {}
        self._docks: dict[str, QtWidgets.QDockWidget] = {}
        self._dock_content: dict[str, Callable[[], bool]] = {}
        self._viewport_sources: list[Callable[[], list]] = []
        self._listeners: dict[str, Callable] = {}
        #: {document key: saver(ask) -> bool} for documents saved their own way (the result)
        self._savers: dict[str, Callable[[bool], bool]] = {}

        self.viewport = Viewport(self)
        self.start_panel = StartPanel()
        self.pages = QtWidgets.QStackedWidget()
        self.pages.setObjectName("central_pages")
        self._pages: dict[str, QtWidgets.QWidget] = {}
        self.add_central_page("start", self.start_panel)
        self.add_central_page("view", self.viewport.widget)
        self.add_central_page("blank", QtWidgets.QWidget())  # shown while workspaces switch
        self.setCentralWidget(self.pages)
        # The 3-D views (QOpenGLWidgets) are all in the central pages, which get a native
        # window of their own: Qt then recomposes the GL views only when something in there
        # changes, and a repaint of a panel, the progress bar or the status line flushes just
        # its own pixels (with software GL a recomposition of the whole window costs 15-25 ms).
        self.pages.setAttribute(QtCore.Qt.WidgetAttribute.WA_DontCreateNativeAncestors)
        self.pages.setAttribute(QtCore.Qt.WidgetAttribute.WA_NativeWindow)
        self.tools = PaintTools(self.viewport, self._active_pair, self._current_label)
        self._ref_timer = QtCore.QTimer(self)
        self._ref_timer.setSingleShot(True)
        self._ref_timer.setInterval(400)
        self._ref_timer.timeout.connect(self._update_reference)
        from vtkmodules.vtkCommonCore import vtkCommand

        self.viewport.camera.AddObserver(vtkCommand.ModifiedEvent, lambda *_a: self._ref_timer.start())
        # per open document (gone with it): brush and flood radius; its current label when
        # another document was bound
        self._sizes: weakref.WeakKeyDictionary[Document, tuple[float, float]] = weakref.WeakKeyDictionary()
        self._chosen_labels: weakref.WeakKeyDictionary[Document, int] = weakref.WeakKeyDictionary()
        self._sized_doc: Document | None = None

        # panels
        self.labels_panel = LabelTablePanel()
        self.labels_panel.propose_path = self.save_start
        self.history_panel = HistoryPanel()
        self.options_panel = ToolOptionsPanel(self.tools.settings)
        self.images_panel = ReferenceImagesPanel()
        right = QtCore.Qt.DockWidgetArea.RightDockWidgetArea
        self.add_dock("labels", "Labels", self.labels_panel, right, has_content=self.has_document)
        self.add_dock(
            "tool_options",
            "Tool options",
            self.options_panel,
            right,
            scroll=True,
            has_content=self.has_document,
        )
        self.add_dock("history", "History", self.history_panel, right, has_content=self.has_document)
        self.add_dock(
            "reference_images",
            "Images",
            self.images_panel,
            right,
            has_content=lambda: (
                bool(self.images_panel.paths) or (self.has_document() and self.images_panel.has_reference_atlas())
            ),
        )
        self.tabifyDockWidget(self._docks["tool_options"], self._docks["history"])
        self.tabifyDockWidget(self._docks["tool_options"], self._docks["reference_images"])
        self._docks["tool_options"].raise_()
        self.workspaces = WorkspaceManager(self)

        # status bar
        self.hover_label = QtWidgets.QLabel("")
        self.counts_label = QtWidgets.QLabel("")
        self.statusBar().addWidget(self.hover_label, 1)
        self.statusBar().addPermanentWidget(self.counts_label)

        self._build_actions()
        self._connect()
        from atlasseg.app import landmarks

        landmarks.install(self)  # the Landmarks dock and the Landmark tool's mouse handling

        self.recovery = Recovery(Path(recovery_dir) if recovery_dir else _default_recovery_dir())
        self.autosaver = Autosaver(
            self.recovery,
            lambda: self.workspace.docs,
            self,
            **({"interval_ms": autosave_ms} if autosave_ms else {}),
        )
        self.autosaver.failed.connect(lambda m: self.statusBar().showMessage(m, 5000))
        self._restore_layout()
        self._update_title()
        self._update_counts()
        self._update_swatch()

    # ------------------------------------------------------------------ extension points
    def add_dock(
        self,
        name: str,
        title: str,
        widget: QtWidgets.QWidget,
        area=QtCore.Qt.DockWidgetArea.RightDockWidgetArea,
        *,
        scroll: bool = False,
        has_content: Callable[[], bool] | None = None,
    ) -> QtWidgets.QDockWidget:
        """Add a dock panel; its toggle appears in View ▸ Panels.

        ``scroll=True`` wraps a tall widget in a scroll area so the dock may shrink.
        ``has_content()`` is False while the dock has nothing to show: the workspaces hide
        it then (default: always something to show).
        """
        dock = QtWidgets.QDockWidget(title, self)
        dock.setObjectName(f"dock_{name}")
        if scroll:
            area_widget = QtWidgets.QScrollArea()
            area_widget.setWidgetResizable(True)
            area_widget.setFrameShape(QtWidgets.QFrame.Shape.NoFrame)
            area_widget.setWidget(widget)
            dock.setWidget(area_widget)
        else:
            dock.setWidget(widget)
        self.addDockWidget(area, dock)
        self._docks[name] = dock
        if has_content is not None:
            self._dock_content[name] = has_content
        if "panels" in self._menus:
            self._menus["panels"].addAction(dock.toggleViewAction())
        return dock

    def dock(self, name: str) -> QtWidgets.QDockWidget:
        return self._docks[name]

    def add_central_page(self, name: str, widget: QtWidgets.QWidget) -> None:
        """A page of the central area (``"start"``, ``"view"``, the workflow's ``"stages"``)."""
        self._pages[name] = widget
        self.pages.addWidget(widget)

    def has_page(self, name: str) -> bool:
        return name in self._pages

    def show_page(self, name: str) -> None:
        """Show central page ``name``; the 3-D view yields to the start panel while empty."""
        if name == "view" and self.doc is None:
            name = "start"
        self.pages.setCurrentWidget(self._pages[name])
        self.start_panel.set_recent(self._recent())

    @property
    def page(self) -> str:
        w = self.pages.currentWidget()
        return next((k for k, v in self._pages.items() if v is w), "")

    def switch_workspace(self, name: str) -> None:
        """Edit atlas (``"edit"``), Segment (``"segment"``) or Review (``"review"``)."""
        self.workspaces.switch(name)
        if name == "review" and "result" in self.workspace.docs:
            self.set_active("result")
        elif name == "edit" and "atlas" in self.workspace.docs and self.workspace.active_key != "atlas":
            self.set_active("atlas")

    def add_viewports(self, source: Callable[[], list]) -> None:
        """Register ``source()``, a list of more 3-D views (see :meth:`extra_viewports`)."""
        self._viewport_sources.append(source)

    def extra_viewports(self) -> list:
        """Other 3-D views in the window (the stage viewer's), for screenshots."""
        return [vp for source in self._viewport_sources for vp in source()]

    def has_document(self) -> bool:
        return self.doc is not None

    def has_result(self) -> bool:
        return "result" in self.workspace.docs

    def dock_has_content(self, name: str) -> bool:
        """False for a dock with nothing to show (it is then hidden): the dock's own
        ``has_content`` given to :meth:`add_dock`."""
        test = self._dock_content.get(name)
        return bool(test()) if test is not None else True

    def menu(self, title: str) -> QtWidgets.QMenu:
        """The top-level menu ``title`` (created before Help if missing)."""
        key = title.replace("&", "").lower()
        if key in self._menus:
            return self._menus[key]
        bar = self.menuBar()
        help_menu = self._menus.get("help")
        m = QtWidgets.QMenu(title, self)
        if help_menu is not None:
            bar.insertMenu(help_menu.menuAction(), m)
        else:
            bar.addMenu(m)
        self._menus[key] = m
        return m

    def add_action(
        self,
        menu: QtWidgets.QMenu | None,
        text: str,
        slot,
        *,
        shortcut=None,
        icon_name: str | None = None,
        toolbar: bool = False,
        checkable: bool = False,
        tip: str = "",
    ) -> QtGui.QAction:
        act = QtGui.QAction(text, self)
        if icon_name:
            act.setIcon(icon(icon_name))
        if shortcut is not None:
            seqs = shortcut if isinstance(shortcut, (list, tuple)) else [shortcut]
            act.setShortcuts([QtGui.QKeySequence(s) for s in seqs])
        act.setCheckable(checkable)
        act.setStatusTip(tip or text.replace("&", "").replace("…", ""))
        act.triggered.connect(slot)
        if menu is not None:
            menu.addAction(act)
        if toolbar:
            self.toolbar.addAction(act)
        self.addAction(act)  # shortcuts work whatever has focus
        return act

    @property
    def documents(self) -> dict[str, Document]:
        return self.workspace.docs

    @property
    def doc(self) -> Document | None:
        """The active document."""
        return self.workspace.active

    def set_document(self, key: str, doc: Document, *, offset=None, opacity: float = 1.0) -> None:
        """Show ``doc`` under ``key`` (replacing any previous one) and wire it up."""
        old = self.workspace.get(key)
        if old is not None and key in self._listeners:
            old.listeners.remove(self._listeners.pop(key))
        self.workspace.set(key, doc)
        if offset is None:
            offset = (0.0, 0.0, 0.0)
        shown = key == self.workspace.active_key
        self.viewport.show_mesh(
            key,
            doc.points,
            doc.faces,
            doc.colors(),
            opacity,
            offset=offset,
            reset_camera=False,
            render=False,
            normals=doc.normals,
        )
        # one mesh per view, framed in its own units: never another mesh at a foreign scale
        self.viewport.set_mesh_visible(key, shown, render=False)
        if shown:
            self._frame(key)
        self._apply_hidden(key, doc, render=False)
        listener = lambda what, idx, key=key: self._on_doc_changed(key, what, idx)  # noqa: E731
        doc.listeners.append(listener)
        self._listeners[key] = listener
        if key == self.workspace.active_key:
            self._bind_panels()
        else:  # a document opened beside the active one is listed in Edit ▸ Edit mesh too
            self._fill_active_menu()
        self.tools.invalidate()
        self.viewport.render()
        self._update_title()
        self._update_counts()
        self.document_changed.emit(key, "loaded")

    def set_active(self, key: str) -> None:
        """Edit (and show, framed in the 3-D view) document ``key``; the others are hidden."""
        if key not in self.workspace.docs:
            return
        changed = (
            key != self.workspace.active_key
            or not self.viewport.has(key)
            or not self.viewport._meshes[key].actor.GetVisibility()
        )
        self.workspace.active_key = key
        if changed and self.viewport.has(key):
            for k in self.viewport.keys():
                self.viewport.set_mesh_visible(k, k == key, render=False)
            self._frame(key)
            self.tools.invalidate()
            self.viewport.render()
        self._bind_panels()
        self._update_title()
        self._update_counts()
        if self.page == "start":
            self.show_page("view")
        self.workspaces.update_visibility()
        lm = getattr(self, "landmarks", None)
        if lm is not None:
            lm.refresh()

    def _frame(self, key: str) -> None:
        """Reset the camera onto mesh ``key`` alone (iso view), without rendering."""
        vp = self.viewport
        if not vp.has(key):
            return
        actor = vp._meshes[key].actor
        ren = vp.plotter.renderer
        vp.view_preset("iso", render=False)
        ren.ResetCamera(actor.GetBounds())
        ren.ResetCameraClippingRange()
        ren.camera.is_set = True

    # ------------------------------------------------------------------ actions and menus
    def _build_actions(self) -> None:
        self.toolbar = QtWidgets.QToolBar("Main", self)
        self.toolbar.setObjectName("toolbar_main")
        self.toolbar.setIconSize(QtCore.QSize(24, 24))
        self.addToolBar(self.toolbar)
        self.toolbar.addWidget(self.workspaces.bar)
        self.toolbar.addSeparator()
        for name in ("file", "edit", "tools", "view"):
            self.menu("&" + name.capitalize())
        m_help = QtWidgets.QMenu("&Help", self)
        self.menuBar().addMenu(m_help)
        self._menus["help"] = m_help

        f = self._menus["file"]
        self.open_action = self.add_action(
            f,
            "&Open…",
            self.choose_open,
            shortcut=QtGui.QKeySequence.StandardKey.Open,
            icon_name="open",
            toolbar=True,
            tip="Open a mesh or an atlas",
        )
        self.add_action(
            f,
            "Open &patient…",
            lambda: self.choose_open("patient"),
            tip="Open a patient mesh or scan beside the atlas",
        )
        self.add_action(
            f,
            "Open a &CT scan…",
            self.choose_scan,
            shortcut="Ctrl+Shift+O",
            tip="Segment a patient's CT: a .nii, .nii.gz, .nrrd or .mha file opens as the patient",
        )
        self.add_action(
            f,
            "Open &DICOM folder…",
            self.choose_dicom,
            tip="Open a CT/CBCT DICOM series as the patient (a threshold dialog builds its bone surface)",
        )
        self.recent_menu = f.addMenu("Open &recent")
        self.save_action = self.add_action(
            f,
            "&Save",
            self.save,
            shortcut=QtGui.QKeySequence.StandardKey.Save,
            icon_name="save",
            toolbar=True,
        )
        self.add_action(f, "Save &as…", self.save_as, shortcut="Ctrl+Shift+S")
        f.addSeparator()
        self.add_action(f, "&Import colour table…", lambda: self.labels_panel.import_table())
        self.add_action(f, "&Export colour table…", lambda: self.labels_panel.export_table())
        self.add_action(f, "Save &screenshot…", self.choose_screenshot)
        f.addSeparator()
        self.add_action(f, "&Quit", self.close, shortcut=QtGui.QKeySequence.StandardKey.Quit)

        e = self._menus["edit"]
        self.toolbar.addSeparator()
        self.undo_action = self.add_action(e, "&Undo", self.undo, shortcut="Ctrl+Z", icon_name="undo", toolbar=True)
        self.redo_action = self.add_action(
            e,
            "&Redo",
            self.redo,
            shortcut=["Ctrl+Shift+Z", "Ctrl+Y"],
            icon_name="redo",
            toolbar=True,
        )
        e.addSeparator()
        self.add_action(e, "Add &label", lambda: self.labels_panel.add_label(), shortcut="Ctrl+L")
        self.add_action(e, "Add default &skull labels", lambda: self.labels_panel.add_defaults())
        self.add_action(
            e,
            "Group into the paper's &6 groups",
            self.apply_paper_groups,
            tip="Merge the bones into the paper's 6 groups (each group can be split again)",
        )

        t = self._menus["tools"]
        self.toolbar.addSeparator()
        self.tool_group = QtGui.QActionGroup(self)
        self.tool_actions: dict[str, QtGui.QAction] = {}
        keys = tool_shortcuts()
        for name in TOOLS:
            act = self.add_action(
                t,
                TOOL_TITLES[name],
                lambda _=False, n=name: self.tools.set_tool(n),
                shortcut=keys[name],
                icon_name=name,
                toolbar=True,
                checkable=True,
                tip=f"{TOOL_TITLES[name]} ({keys[name].toString()})",
            )
            act.setToolTip(f"<b>{TOOL_TITLES[name]}</b> ({keys[name].toString()})<br>{TOOL_HELP[name]}")
            self.tool_group.addAction(act)
            self.tool_actions[name] = act
        self.tool_actions[self.tools.tool].setChecked(True)
        # the label being painted, always in sight
        self.toolbar.addSeparator()
        self.swatch = QtWidgets.QToolButton()
        self.swatch.setObjectName("active_label_swatch")
        self.swatch.setToolButtonStyle(QtCore.Qt.ToolButtonStyle.ToolButtonTextBesideIcon)
        self.swatch.setToolTip("The label being painted (1-9 pick the first nine; I picks one from the mesh)")
        self.swatch.clicked.connect(lambda: self.switch_workspace("edit"))
        self.toolbar.addWidget(self.swatch)
        t.addSeparator()
        self.add_action(t, "Smaller brush", lambda: self._resize_brush(1 / 1.25), shortcut="[")
        self.add_action(t, "Larger brush", lambda: self._resize_brush(1.25), shortcut="]")
        t.addSeparator()
        for i in range(9):
            self.add_action(
                None,
                f"Label {i + 1}",
                lambda _=False, i=i: self.labels_panel.select_index(i),
                shortcut=str(i + 1),
            )

        v = self._menus["view"]
        self.add_action(v, "&Reset camera", self.viewport.reset_camera, shortcut="R")
        presets = v.addMenu("Camera &preset")
        for name in ("front", "back", "left", "right", "top", "bottom", "iso"):
            self.add_action(presets, name.capitalize(), lambda _=False, n=name: self._view_preset(n))
        self.active_menu = v.addMenu("&Edit mesh")
        v.addSeparator()
        ws = v.addMenu("&Workspace")
        for name in ORDER:
            self.add_action(
                ws,
                WORKSPACES[name].title,
                lambda _=False, n=name: self.switch_workspace(n),
                shortcut=WORKSPACES[name].shortcut,
                tip=WORKSPACES[name].tip,
            )
        ws.addSeparator()
        self.add_action(
            ws,
            "Reset this layout",
            lambda: self.workspaces.reset(),
            tip="Forget this workspace's saved dock sizes",
        )
        self._menus["panels"] = v.addMenu("&Panels")
        for dock in self._docks.values():
            self._menus["panels"].addAction(dock.toggleViewAction())
        self.add_action(v, "Add reference &image…", self.images_panel.choose)

        self.add_action(m_help, "atlasseg &help", self.show_help, shortcut="F1")
        self.add_action(m_help, "&About", self.show_about)
        self._refresh_recent()

    def _connect(self) -> None:
        self.labels_panel.current_label_changed.connect(self._on_current_label)
        self.labels_panel.view_changed.connect(self._on_view_changed)
        self.labels_panel.error.connect(self.show_error)
        self.labels_panel.about_to_change_many.connect(lambda _what: self.autosave_now())
        self.images_panel.error.connect(self.show_error)
        self.images_panel.images_changed.connect(lambda p: self.settings.setValue("reference_images", p))
        self.tools.status.connect(lambda m: self.statusBar().showMessage(m, 4000))
        self.start_panel.open_atlas.connect(self.choose_open)
        self.start_panel.paint_new.connect(self.choose_paint_new)
        self.start_panel.segment_sample.connect(self.segment_sample)
        self.start_panel.open_recent.connect(lambda p: self.open_file(p))
        self.start_panel.open_scan.connect(self.choose_scan)
        self.start_panel.open_dicom.connect(self.choose_dicom)
        self.tools.hovered.connect(self._on_hover)
        self.tools.label_picked.connect(self._on_label_picked)
        self.tools.tool_changed.connect(self._on_tool_changed)
        self.options_panel.changed.connect(self.tools.invalidate)

    # ------------------------------------------------------------------ files
    def choose_open(self, key: str = "atlas") -> None:
        key = key if isinstance(key, str) else "atlas"
        start = self.settings.value("last_dir", "", type=str)
        path, _ = QtWidgets.QFileDialog.getOpenFileName(
            self,
            "Open patient" if key == "patient" else "Open mesh, atlas or scan",
            start,
            f"{OPEN_FILTER};;{MESH_FILTER};;{SCAN_FILTER};;All files (*)",
        )
        if path:
            # a scan's bone surface is unlabelled: it is a patient (Paint new atlas can still take one)
            self.open_file(path, "patient" if is_volume_path(path) else key)

    def choose_scan(self) -> None:
        """Open a CT scan (or a mesh) as the patient: File ▸ Open a CT scan and the start screen."""
        path, _ = QtWidgets.QFileDialog.getOpenFileName(
            self, "Open a CT scan", self.start_dir(), f"{SCAN_FILTER};;{OPEN_FILTER};;All files (*)"
        )
        if path:
            self.open_file(path, "patient")

    def start_dir(self, near: str | os.PathLike | None = None) -> str:
        """The folder a file dialog starts in: ``near``'s folder, else the last folder opened
        from or saved to, else the working directory, else the home directory; never a folder
        of the installed package's resources (the bundled atlas and sample are opened from
        there: Enter in a save dialog would write into the install), nor the working directory
        when it is inside the package."""
        last = self.settings.value("last_dir", "", type=str)
        for folder in (Path(near).parent if near else None, Path(last) if last else None):
            if folder is not None and folder.is_dir() and not in_resources(folder):
                return str(folder)
        cwd = Path.cwd()
        return str(Path.home() if _inside(cwd, RESOURCES_DIR.parent) else cwd)

    def save_start(self, name: str, near: str | os.PathLike | None = None) -> str:
        """The path a save dialog proposes: ``name`` in :meth:`start_dir`."""
        return str(Path(self.start_dir(near)) / name)

    def remember_dir(self, path: str | os.PathLike) -> None:
        """``path``'s folder is where the next dialog starts (not when it is in the resources)."""
        if not in_resources(path):
            self.settings.setValue("last_dir", str(Path(path).parent))

    def set_saver(self, key: str, saver: Callable[[bool], bool]) -> None:
        """Save the document ``key`` with ``saver(ask)`` instead of as an atlas (File ▸ Save,
        Save as and the question on close): ``ask`` True when a path must be chosen (Save as,
        or a document without a writable file of its own, see :meth:`save`). The saver reports
        a successful save with :meth:`document_saved`."""
        self._savers[key] = saver

    def document_saved(self, key: str, path: Path, message: str) -> None:
        """The document ``key`` was written to ``path`` (it is clean): the title, the recent
        files, the next dialog's folder and the autosave follow."""
        self.autosaver.forget(key)
        self._add_recent(path)
        self.remember_dir(path)
        self.statusBar().showMessage(message, 5000)
        self._update_title()
        self.document_changed.emit(key, "saved")

    def choose_dicom(self) -> None:
        """Open a DICOM series folder as the patient."""
        start = self.settings.value("last_dir", "", type=str)
        folder = QtWidgets.QFileDialog.getExistingDirectory(self, "Open a DICOM folder", start)
        if folder:
            self.open_file(folder, "patient")

    def scan_surface(self, path: Path):
        """(Volume, BoneSurface) of the scan at ``path``, or None if cancelled: the threshold
        dialog; without ``interactive`` (tests, screenshots) the suggested threshold."""
        from atlasseg.app import volume_open

        if self.interactive:
            return volume_open.open_volume_dialog(self, path)
        from atlasseg.core.volumes.reading import read_volume

        volume = read_volume(path)
        model = volume_open.VolumePreview(volume)
        return volume, model.full(model.suggested)

    def _open_scan(self, path: Path) -> Document | None:
        """The scan's bone surface as a document (its Volume and BoneSurface in ``doc.scan``)."""
        got = self.scan_surface(path)
        if got is None:
            return None
        volume, surf = got
        doc = Document(surf.mesh, path)
        doc.scan = (volume, surf)
        doc.units = "mm"
        return doc

    def open_file(self, path: str | os.PathLike, key: str = "atlas") -> bool:
        """Open a mesh; on failure show the one-line reason and keep the current work."""
        path = Path(path)
        old = self.workspace.get(key)
        try:
            # a file that cannot be read is said so before any question about unsaved work
            doc = None if is_volume_path(path) else Document.open(path)
            if doc is None and not path.exists():
                raise AtlassegError(f"{path}: no such file or folder")
            if doc is None and path.is_file() and (path.stat().st_size == 0 or not os.access(path, os.R_OK)):
                raise AtlassegError(f"{path}: empty or not readable")
            if old is not None and old.dirty:
                self.autosave_now()  # before a risky operation
                if not self._confirm_discard([old], f"Open {path.name}"):
                    return False
            if doc is None:
                doc = self._open_scan(path)
                if doc is None:
                    return False
        except AtlassegError as exc:
            self.show_error(str(exc), title="Cannot open file")
            return False
        except MemoryError:
            self.show_error(f"{path}: not enough memory to open this mesh", title="Cannot open file")
            return False
        self.autosaver.forget(key)
        self.set_document(key, doc)
        if key == "atlas" or self.workspace.active_key == key or doc.scan is not None:
            self.set_active(key)
        _ = doc.adjacency, doc.normals  # once per mesh, so the first click is as fast as the rest
        self._add_recent(path)
        self.remember_dir(path)
        self.statusBar().showMessage(f"opened {path} ({doc.n_points} vertices, {len(doc.table)} labels)", 5000)
        return True

    def choose_paint_new(self) -> None:
        """Open a bare mesh to paint a new atlas (the default skull labels are added)."""
        start = self.settings.value("last_dir", "", type=str)
        path, _ = QtWidgets.QFileDialog.getOpenFileName(
            self, "Paint a new atlas on a mesh", start, f"{MESH_FILTER};;All files (*)"
        )
        if path:
            self.paint_new(path)

    def paint_new(self, path) -> bool:
        if not self.open_file(path, "atlas"):
            return False
        if not len(self.doc.table):
            self.doc.add_default_skull_labels()
            self.labels_panel.select_index(0)
        self.switch_workspace("edit")
        return True

    def segment_sample(self) -> None:
        """The bundled atlas and sample patient as the inputs, in the Segment workspace."""
        from atlasseg.core.bundled import default_atlas, sample_patient

        if "atlas" not in self.workspace.docs:
            self.open_file(default_atlas(), "atlas")
        self.open_file(sample_patient(), "patient")
        self.sample_inputs_chosen.emit(default_atlas(), sample_patient())

    def apply_paper_groups(self) -> None:
        doc = self.doc
        if doc is None:
            return
        self.autosave_now()
        n = doc.apply_paper_groups()
        self.statusBar().showMessage(f"{n} merged groups, {len(doc.table)} labels (split one: select it, Split)", 5000)

    def save(self) -> bool:
        doc = self.doc
        if doc is None:
            return False
        # a new name is asked for a document never saved, not in a mesh format we write, or
        # bundled (a bundled file is never overwritten without asking)
        ask = doc.path is None or doc.path.suffix.lower() not in (".vtp", ".ply", ".vtk") or in_resources(doc.path)
        saver = self._savers.get(self.workspace.active_key)
        if saver is not None:
            return saver(ask)
        if ask:
            return self.save_as()
        return self._save_to(doc, doc.path)

    def save_as(self) -> bool:
        doc = self.doc
        if doc is None:
            return False
        saver = self._savers.get(self.workspace.active_key)
        if saver is not None:
            return saver(True)
        name = doc.path.with_suffix(".vtp").name if doc.path else "atlas.vtp"
        start = self.save_start(name, near=doc.path)
        path, flt = QtWidgets.QFileDialog.getSaveFileName(self, "Save atlas as", start, SAVE_FILTER)
        if not path:
            return False
        p = Path(path)
        if p.suffix.lower() not in (".vtp", ".ply", ".vtk"):
            p = p.with_suffix(".ply" if "PLY" in flt else ".vtk" if "Legacy" in flt else ".vtp")
        return self._save_to(doc, p)

    def _save_to(self, doc: Document, path: Path) -> bool:
        try:
            self._check_not_an_input(doc, path)
            doc.save(path)
        except AtlassegError as exc:
            self.show_error(
                f"{exc}\nNothing was lost: your work is still open; choose File ▸ Save as… to save it elsewhere.",
                title="Cannot save",
            )
            return False
        key = next((k for k, d in self.workspace.docs.items() if d is doc), None)
        message = f"saved {path} (+ {path.with_suffix('.ctbl').name})"
        if key:
            self.document_saved(key, path, message)
        else:
            self._add_recent(path)
            self.statusBar().showMessage(message, 5000)
            self._update_title()
        return True

    def _check_not_an_input(self, doc: Document, path: Path) -> None:
        """Refuse (OutputCollision) a save of ``doc`` whose mesh, colour table or landmarks
        would land on the file of another open document or a file read beside it."""
        from atlasseg.app.model.landmarks import sidecar_path
        from atlasseg.core.runs.output_guard import check_outputs, inputs_of, same_file

        own = doc.path if doc.path is not None and Path(doc.path).exists() else None
        others = [
            d.path
            for d in self.workspace.docs.values()
            if d is not doc and d.path is not None and not (own is not None and same_file(d.path, own))
        ]
        outputs = [("mesh", path), ("colour table", path.with_suffix(".ctbl")), ("landmarks", sidecar_path(path))]
        check_outputs(inputs_of(*others), outputs)

    def _add_recent(self, path: Path) -> None:
        resolved = str(Path(path).resolve())  # entries are stored resolved, so compared resolved
        recent = [p for p in self._recent() if p != resolved]
        recent.insert(0, resolved)
        self.settings.setValue("recent_files", recent[:MAX_RECENT])
        self._refresh_recent()

    def _recent(self) -> list[str]:
        val = self.settings.value("recent_files", [])
        if isinstance(val, str):
            val = [val]
        return [str(v) for v in (val or [])]

    def _refresh_recent(self) -> None:
        self.recent_menu.clear()
        for p in self._recent():
            act = self.recent_menu.addAction(p)
            act.triggered.connect(lambda _=False, p=p: self.open_file(p))
        self.recent_menu.setEnabled(bool(self._recent()))

    # drag and drop
    def dragEnterEvent(self, ev: QtGui.QDragEnterEvent) -> None:  # noqa: N802
        if any(self._droppable(u) for u in ev.mimeData().urls()):
            ev.acceptProposedAction()

    def dropEvent(self, ev: QtGui.QDropEvent) -> None:  # noqa: N802
        self.open_dropped([u.toLocalFile() for u in ev.mimeData().urls()])
        ev.acceptProposedAction()

    @staticmethod
    def _droppable(url: QtCore.QUrl) -> bool:
        suf = Path(url.toLocalFile()).suffix.lower()
        return url.isLocalFile() and (
            suf in READ_FORMATS + IMAGE_SUFFIXES + COLOR_TABLE_FORMATS or is_volume_path(url.toLocalFile())
        )

    def open_dropped(self, paths) -> None:
        """Meshes open (the first as the atlas), a scan (file or DICOM folder) as the patient,
        pictures become reference images."""
        meshes = [p for p in paths if Path(p).suffix.lower() in READ_FORMATS]
        scans = [p for p in paths if is_volume_path(p)]
        if scans and not meshes:
            self.open_file(scans[0], "patient")
        for p in paths:
            suf = Path(p).suffix.lower()
            if suf in IMAGE_SUFFIXES:
                self.images_panel.add_image(p)
                self._docks["reference_images"].show()
                self._docks["reference_images"].raise_()
            elif suf in COLOR_TABLE_FORMATS and self.doc is not None:
                try:
                    self.doc.import_table(p)
                except AtlassegError as exc:
                    self.show_error(str(exc))
        if meshes:
            self.open_file(meshes[0])
        scans = [p for p in paths if Path(p).suffix.lower() not in READ_FORMATS and is_volume_path(p)]
        if scans:
            self.open_file(scans[0], "patient")

    # ------------------------------------------------------------------ edits
    def undo(self) -> None:
        """Undo the active document's last step (a label, table or landmark edit, any tool)."""
        if self.doc is not None and self.doc.undo() is None:
            self.statusBar().showMessage("nothing to undo", 2000)

    def redo(self) -> None:
        if self.doc is not None and self.doc.redo() is None:
            self.statusBar().showMessage("nothing to redo", 2000)

    def _resize_brush(self, factor: float) -> None:
        s = self.tools.settings
        doc = self.doc
        diag = diagonal(doc.points) if doc is not None else 300.0
        s.brush_radius_mm = float(np.clip(s.brush_radius_mm * factor, diag * 1e-4, diag * 0.5))
        s.n_neighbours = int(np.clip(round(s.n_neighbours * factor), 1, 1_000_000))
        self.options_panel.refresh()
        unit = doc.units if doc is not None else ""
        self.statusBar().showMessage(f"brush {s.brush_radius_mm:.3g} {unit}, flood N = {s.n_neighbours}", 2000)

    def _view_preset(self, name: str) -> None:
        self.viewport.view_preset(name)
        self.tools.invalidate()

    # ------------------------------------------------------------------ document → view
    def _active_pair(self):
        return self.workspace.active_key, self.workspace.active

    def _current_label(self) -> int:
        return self.labels_panel.current_label

    def _bind_panels(self) -> None:
        doc = self.doc
        self._bind_sizes(doc)
        # the document already bound stays bound: its listeners keep both panels current, and
        # binding it again would redraw the table and pick its first bone as the current label
        if self.labels_panel.doc is not doc:
            prev = self.labels_panel.doc
            if prev is not None:  # each document keeps the bone chosen on it
                self._chosen_labels[prev] = self.labels_panel.current_label
            self.labels_panel.set_document(doc)
            if doc is not None and doc in self._chosen_labels:
                self.labels_panel.set_current_label(self._chosen_labels[doc])  # nothing when no longer a bone
        if self.history_panel.doc is not doc:
            self.history_panel.set_document(doc)
        self._fill_active_menu()
        self._update_swatch()

    def _fill_active_menu(self) -> None:
        """Edit ▸ Edit mesh: one checkable entry per open document, the active one checked."""
        self.active_menu.clear()
        group = QtGui.QActionGroup(self.active_menu)
        for key in self.workspace.docs:
            act = self.active_menu.addAction(key.capitalize())
            act.setCheckable(True)
            act.setChecked(key == self.workspace.active_key)
            act.triggered.connect(lambda _=False, k=key: self.set_active(k))
            group.addAction(act)

    def _bind_sizes(self, doc: Document | None) -> None:
        """Brush and flood radius per document, in its units (default ~2 % of its diagonal)."""
        s = self.tools.settings
        prev = self._sized_doc
        if prev is doc:
            return
        if prev is not None:
            self._sizes[prev] = (s.brush_radius_mm, s.radius_mm)
        self._sized_doc = doc
        if doc is None:
            return
        size = default_size(doc.points)
        s.brush_radius_mm, s.radius_mm = self._sizes.get(doc, (size, size))
        self.options_panel.set_units(doc.units, diagonal(doc.points))

    def _on_doc_changed(self, key: str, what: str, indices) -> None:
        doc = self.workspace.get(key)
        if doc is None or not self.viewport.has(key):
            return
        if what == "labels" and indices is not None:
            if len(indices):
                lut = doc.rgba_lut()
                self.viewport.update_colors(key, lut[doc.labels[indices]], indices)
                if doc.view.hidden:
                    self._apply_hidden(key, doc)
        elif what == "table":
            self._update_swatch()
            self.viewport.update_colors(key, doc.colors(), None, render=False)
            self._apply_hidden(key, doc, render=False)
            self.viewport.render()
            self.tools.invalidate()
        if doc is self.doc:
            self.labels_panel.on_document_changed(what, indices)
            self.history_panel.on_document_changed(what, indices)
            self._update_counts()  # O(n) count_nonzero: well under a millisecond
        self._update_title()
        self.document_changed.emit(key, what)

    def _apply_hidden(self, key: str, doc: Document, *, render: bool = True) -> None:
        if doc.view.hidden:
            hidden_v = np.isin(doc.labels, list(doc.view.hidden))
            mask = ~hidden_v[doc.faces].any(axis=1)
        else:
            mask = None
        self.viewport.set_visible_faces(key, mask, render=render)

    def _on_view_changed(self) -> None:
        key, doc = self._active_pair()
        if doc is None:
            return
        self.viewport.update_colors(key, doc.colors(), None, render=False)
        self._apply_hidden(key, doc, render=False)
        self.viewport.render()
        self.tools.invalidate()

    def _on_current_label(self, label_id: int) -> None:
        doc = self.doc
        self._update_swatch()
        if doc is not None and label_id:
            self.statusBar().showMessage(f"painting with {doc.table.name_of(label_id)}", 2000)
        self._update_reference()

    def _update_reference(self) -> None:
        """The reference panel: the bundled atlas, the current label lit, from this camera."""
        if self.viewport._closed:
            return
        doc, lid = self.doc, self.labels_panel.current_label
        name = doc.table.name_of(lid) if doc is not None and lid else ""
        self.images_panel.show_label(lid, name, self.viewport.view_direction(), self.viewport.camera.GetViewUp())

    def _update_swatch(self) -> None:
        doc = self.doc
        lid = self.labels_panel.current_label
        lab = doc.table.get(lid) if doc is not None and lid else None
        pix = QtGui.QPixmap(18, 18)
        pix.fill(QtGui.QColor(*lab.color) if lab is not None else QtGui.QColor(0, 0, 0, 0))
        self.swatch.setIcon(QtGui.QIcon(pix))
        self.swatch.setText(f"{lab.id}: {lab.name}" if lab is not None else "no label")

    def _on_label_picked(self, label_id: int) -> None:
        if label_id:
            self.labels_panel.set_current_label(label_id)

    def _on_tool_changed(self, tool: str) -> None:
        act = self.tool_actions.get(tool)
        if act is not None and not act.isChecked():
            act.setChecked(True)
        self.options_panel.refresh()
        self._update_title()

    def _on_hover(self, pick) -> None:
        if pick is None:
            self.hover_label.setText("")
            return
        doc = self.workspace.get(pick.key)
        if doc is None:
            return
        lid = int(doc.labels[pick.vertex])
        x, y, z = doc.points[pick.vertex]
        self.hover_label.setText(
            f"{pick.key}: vertex {pick.vertex} ({x:.4g}, {y:.4g}, {z:.4g} {doc.units}) · "
            f"label {lid} {doc.table.name_of(lid)}"
        )

    def _update_counts(self) -> None:
        doc = self.doc
        if doc is None:
            self.counts_label.setText("no mesh")
            return
        n = doc.n_points
        lab = int(np.count_nonzero(doc.labels))
        key = self.workspace.active_key
        self.counts_label.setText(
            f"{key}: {n} vertices · {doc.mesh.n_faces} faces · {len(doc.table)} labels · "
            f"{lab / max(n, 1):.1%} labelled · {doc.units}"
        )

    def _update_title(self) -> None:
        doc = self.doc
        name = doc.name if doc is not None else "no mesh"
        dirty = doc is not None and doc.dirty
        self.setWindowModified(dirty)
        self.setWindowTitle(f"{name}[*] — atlasseg")
        if hasattr(self, "undo_action"):
            h = doc.history if doc is not None else None  # (a History with no steps is falsy)
            self.undo_action.setEnabled(h is not None and h.can_undo)
            self.redo_action.setEnabled(h is not None and h.can_redo)
            self.undo_action.setText(f"&Undo {h.undo_name}" if h is not None and h.undo_name else "&Undo")
            self.redo_action.setText(f"&Redo {h.redo_name}" if h is not None and h.redo_name else "&Redo")
            self.save_action.setEnabled(doc is not None)

    # ------------------------------------------------------------------ dialogs
    def show_error(self, message: str, title: str = "atlasseg") -> None:
        self.errors.append(message)
        self.statusBar().showMessage(message.splitlines()[0], 8000)
        if self.interactive:
            QtWidgets.QMessageBox.warning(self, title, message)

    def show_help(self) -> None:
        dlg = QtWidgets.QDialog(self)
        dlg.setWindowTitle("atlasseg help")
        text = QtWidgets.QTextBrowser(dlg)
        from atlasseg.app.help import help_dir, help_html

        text.setSearchPaths([str(help_dir())])
        text.setHtml(help_html())
        buttons = QtWidgets.QDialogButtonBox(QtWidgets.QDialogButtonBox.StandardButton.Close)
        buttons.rejected.connect(dlg.reject)
        lay = QtWidgets.QVBoxLayout(dlg)
        lay.addWidget(text)
        lay.addWidget(buttons)
        dlg.resize(820, 720)
        self.help_dialog = dlg
        dlg.show()

    def show_about(self) -> None:
        import atlasseg.core

        QtWidgets.QMessageBox.about(
            self,
            "About atlasseg",
            f"atlasseg {atlasseg.core.__version__}: atlas editor and atlas-based segmenter for triangle "
            "meshes. Sample skull data: BodyParts3D, (c) The Database Center for Life Science, "
            "CC BY-SA 2.1 JP.",
        )

    def choose_screenshot(self) -> None:
        path, _ = QtWidgets.QFileDialog.getSaveFileName(
            self, "Save screenshot", self.save_start("atlasseg.png"), "PNG (*.png)"
        )
        if path:
            self.save_screenshot(path)

    def save_screenshot(self, path: str | os.PathLike) -> Path:
        """A PNG of the whole window, with the 3-D view composited in."""
        path = Path(path)
        if self._ref_timer.isActive():
            self._ref_timer.stop()
            self._update_reference()
        self.images_panel.render_pending()
        QtWidgets.QApplication.processEvents()
        self.viewport.render()
        pix = self.grab()
        painter = QtGui.QPainter(pix)
        for vp in [self.viewport] + list(self.extra_viewports()):
            widget = vp.widget
            if vp._closed or not widget.isVisible() or widget.width() < 2:
                continue
            img = vp.screenshot()
            h, w = img.shape[:2]
            qimg = QtGui.QImage(np.ascontiguousarray(img).data, w, h, 3 * w, QtGui.QImage.Format.Format_RGB888).copy()
            top_left = widget.mapTo(self, QtCore.QPoint(0, 0))
            target = QtCore.QRectF(top_left.x(), top_left.y(), widget.width(), widget.height())
            painter.drawImage(target, qimg, QtCore.QRectF(0, 0, w, h))
        painter.end()
        if not pix.save(str(path), "PNG"):
            raise OSError(f"cannot write {path}")
        return path

    def _confirm_discard(self, docs, action: str) -> bool:
        """Ask Save / Discard / Cancel for unsaved docs; True to go on."""
        if not docs:
            return True
        if not self.interactive:
            return True
        names = ", ".join(d.name for d in docs)
        box = QtWidgets.QMessageBox(self)
        box.setIcon(QtWidgets.QMessageBox.Icon.Warning)
        box.setWindowTitle(action)
        box.setText(f"{names} has unsaved changes.")
        box.setInformativeText("Save them first?")
        box.setStandardButtons(
            QtWidgets.QMessageBox.StandardButton.Save
            | QtWidgets.QMessageBox.StandardButton.Discard
            | QtWidgets.QMessageBox.StandardButton.Cancel
        )
        box.setDefaultButton(QtWidgets.QMessageBox.StandardButton.Save)
        answer = box.exec()
        if answer == QtWidgets.QMessageBox.StandardButton.Cancel:
            return False
        if answer == QtWidgets.QMessageBox.StandardButton.Save:
            for d in docs:
                key = next(k for k, v in self.workspace.docs.items() if v is d)
                self.set_active(key)
                if not self.save():
                    return False
        return True

    # ------------------------------------------------------------------ recovery
    def autosave_now(self) -> None:
        """Write recovery files now (before risky operations)."""
        self.autosaver.save_now(force=True)

    def offer_recovery(self) -> list[str]:
        """Ask about leftover recovery files; returns the keys recovered."""
        pending = self.recovery.pending()
        if not pending:
            return []
        text = "\n".join(f"• {p.describe()}" for p in pending)
        answer = QtWidgets.QMessageBox.question(
            self,
            "Recover unsaved work?",
            f"atlasseg did not shut down cleanly. Recover this unsaved work?\n\n{text}",
            QtWidgets.QMessageBox.StandardButton.Yes | QtWidgets.QMessageBox.StandardButton.No,
            QtWidgets.QMessageBox.StandardButton.Yes,
        )
        if answer != QtWidgets.QMessageBox.StandardButton.Yes:
            self.recovery.discard()
            return []
        keys = []
        for info in pending:
            try:
                doc = self.recovery.load(info)
            except AtlassegError as exc:
                self.show_error(str(exc), title="Cannot recover")
                continue
            self.set_document(info.key, doc)
            keys.append(info.key)
        if keys:  # shown in its 3-D view, as an opened file is (not left behind the start screen)
            self.set_active("atlas" if "atlas" in keys else keys[0])
        self._update_title()
        return keys

    # ------------------------------------------------------------------ layout and closing
    def _restore_layout(self) -> None:
        """Window geometry, then the last workspace with its own remembered dock sizes."""
        geom = self.settings.value("geometry")
        if geom is not None:
            self.restoreGeometry(geom)
        self.images_panel.set_images(self.settings.value("reference_images", []) or [])
        self.workspaces.switch("edit", save=False)

    def restore_workspace(self) -> None:
        """Re-apply the remembered workspace (after the workflow added its docks and page)."""
        name = str(self.settings.value("workspace", "edit") or "edit")
        if name == "review" and not self.has_result():
            name = "edit"
        self.workspaces.switch(name if name in WORKSPACES else "edit", save=False)

    def save_layout(self) -> None:
        self.settings.setValue("geometry", self.saveGeometry())
        self.workspaces.save()
        self.settings.setValue("workspace", self.workspaces.current or "edit")
        self.settings.sync()

    def closeEvent(self, ev: QtGui.QCloseEvent) -> None:  # noqa: N802
        if self.tools._dragging:
            self.tools.end_drag()
        dirty = self.workspace.dirty_docs()
        if dirty:
            self.autosaver.save_now(force=True)
            if not self._confirm_discard(dirty, "Close atlasseg"):
                ev.ignore()
                return
        self.save_layout()
        self.autosaver.stop()
        self.recovery.discard()  # a clean exit: nothing to recover
        self._ref_timer.stop()
        self.images_panel.close_reference()
        self.viewport.close()
        ev.accept()


def _inside(path: str | os.PathLike, folder: Path) -> bool:
    return Path(path).resolve().is_relative_to(folder.resolve())


def in_resources(path: str | os.PathLike) -> bool:
    """``path`` is in the installed package's resources (the bundled atlas, sample, icons)."""
    return _inside(path, RESOURCES_DIR)


def _default_recovery_dir() -> Path:
    base = QtCore.QStandardPaths.writableLocation(QtCore.QStandardPaths.StandardLocation.AppDataLocation)
    return Path(base or Path.home() / ".atlasseg") / "recovery"

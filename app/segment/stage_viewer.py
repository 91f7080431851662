"""The stage viewer: the pipeline's stages, the no-registration / rigid-only labels, the
ICP and TPS figures, and linked side-by-side atlas and patient views.

Tabs ``Input`` / ``Rigid`` / ``Elastic`` / ``Labels`` choose what the stage view shows:

input
    the atlas (label colours) and, beside it, the patient (grey), each framed in its own view;
rigid
    the patient with the rigidly aligned atlas laid over it (opacity slider);
elastic
    the patient with the warped atlas laid over it;
labels
    the patient coloured by the transferred labels, or by the review mode (confidence,
    distance, uncertain or wrong vertices, a focused label).

Beside it, the patient labelled by plain nearest-neighbour transfer with no registration
and with rigid registration only (the paper's Figures 6c and 5c). The second tab shows the
atlas and the patient side by side with linked cameras. The widget only displays: it reads
the controller's run and document and the review state it is given.

**Progressive:** while a run is going, each stage is drawn as soon as it finishes
(:meth:`StageViewer.on_frames`, fed by ``SegmentController.stage_frames``) from the meshes,
colours and normals the worker prepared (:mod:`app.model.frames`): the GUI thread only hands
them to VTK. While the run goes on the views draw the meshes' coarse previews (about 20k
triangles, made on the worker), so a render costs a fraction of a full one; the full meshes
replace them when the run has ended. The last stage waits LAST_STAGE_DELAY_MS and is not drawn
if the run has ended by then (the window switches to Review at once). Each update renders each
view on screen once; views not on screen render when shown
(:class:`app.segment.views.SegmentViewport`), and the compare view renders on the next turn of
the event loop, so the window never waits for two renders in a row.
"""

from __future__ import annotations

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

from atlasseg.app.model import review
from atlasseg.app.model.frames import PATIENT_GREY, MeshFrame, grey, mesh_frame
from atlasseg.app.segment.figures import DEFINITIONS, format_info
from atlasseg.app.segment.views import CameraLink, SegmentViewport
from atlasseg.app.viewport import NEXT_TURN_MS
from atlasseg.core.runs.pipeline import STAGES

__all__ = ["PATIENT_GREY", "StageViewer", "format_info", "grey"]
#: the atlas frame's view: left-lateral-anterior, +z up (as core.render's anatomical view)
ATLAS_VIEW = (1.0, -0.8, 0.35)
ATLAS_UP = (0.0, 0.0, 1.0)
FOCUS_ALPHA = 60  # alpha of the vertices outside a focused label
ATLAS_TINT = (200, 200, 200)
STAGE_TITLES = {"input": "Input", "rigid": "Rigid", "elastic": "Elastic", "labels": "Labels"}
#: how long the last stage of a run waits before it is drawn (see :meth:`StageViewer.on_stage`)
LAST_STAGE_DELAY_MS = 300
STAGE_CAPTIONS = {
    "input": "input: the atlas (labels), each mesh framed in its own view",
    "rigid": "rigid: atlas aligned onto the patient (ICP)",
    "elastic": "elastic: warped atlas on the patient (TPS)",
    "labels": "labels: the patient coloured by the transferred labels",
}


def _same(a, b) -> bool:
    """Two (atlas, patient) pairs of the very same mesh objects."""
    return a is not None and b is not None and a[0] is b[0] and a[1] is b[1]


class StageViewer(QtWidgets.QWidget):
    """Shows one stage of the controller's last run (see the module docstring)."""

    stage_changed = QtCore.Signal(str)

    def __init__(self, controller, parent=None) -> None:
        super().__init__(parent)
        self.controller = controller
        self.stage = "input"
        self.opacity = 0.6
        self.color_mode = "labels"
        self.focus_label: int | None = None
        self._shown_run = None
        self._shown_stage = None

        self.stage_tabs = QtWidgets.QTabBar()
        for s in STAGES:
            self.stage_tabs.addTab(STAGE_TITLES[s])
            self.stage_tabs.setTabToolTip(self.stage_tabs.count() - 1, STAGE_CAPTIONS[s])
        self.stage_tabs.currentChanged.connect(lambda i: self.set_stage(STAGES[i]))
        self.opacity_slider = QtWidgets.QSlider(QtCore.Qt.Orientation.Horizontal)
        self.opacity_slider.setRange(0, 100)
        self.opacity_slider.setValue(int(self.opacity * 100))
        self.opacity_slider.setToolTip("Opacity of the atlas laid over the patient (rigid, elastic)")
        self.opacity_slider.valueChanged.connect(lambda v: self.set_opacity(v / 100.0))
        top = QtWidgets.QHBoxLayout()
        top.addWidget(self.stage_tabs, 1)
        top.addWidget(QtWidgets.QLabel("atlas opacity"))
        top.addWidget(self.opacity_slider)
        # a scan patient: one CT slice with the label map over it (Labels stage)
        self.slice_box = QtWidgets.QCheckBox("CT slice")
        self.slice_box.setToolTip(
            "Labels stage of a scan patient: one slice of the CT with the label map overlaid, in place in the 3-D view"
        )
        self.slice_box.toggled.connect(lambda _on: self._slice_changed())
        self.slice_slider = QtWidgets.QSlider(QtCore.Qt.Orientation.Horizontal)
        self.slice_slider.setToolTip("Which slice of the scan (along its third axis)")
        self.slice_slider.valueChanged.connect(lambda _v: self._slice_changed())
        top.addWidget(self.slice_box)
        top.addWidget(self.slice_slider)
        self._labelmap = None  # (run, (nk, nj, ni) labels) of the last slice drawn
        self.slice_box.setVisible(False)
        self.slice_slider.setVisible(False)

        self.view = SegmentViewport(self)
        self.compare_view = SegmentViewport(self, title="left: no registration · right: rigid only")
        self.info = QtWidgets.QLabel(format_info(None))
        self.info.setWordWrap(True)
        self.info.setTextFormat(QtCore.Qt.TextFormat.RichText)
        self.info.setAlignment(QtCore.Qt.AlignmentFlag.AlignTop)
        self.info.setTextInteractionFlags(
            QtCore.Qt.TextInteractionFlag.TextSelectableByMouse | QtCore.Qt.TextInteractionFlag.LinksAccessibleByMouse
        )
        self.info.linkHovered.connect(self._figure_hovered)
        self._hovered_figure = ""
        self.info.installEventFilter(self)  # the figure's definition stays (not the box's tooltip)
        info_scroll = QtWidgets.QScrollArea()
        info_scroll.setWidgetResizable(True)
        info_scroll.setWidget(self.info)
        #: the run's figures: the workflow shows them in the Segment panel, beside Run
        self.info_box = info_scroll
        split = QtWidgets.QSplitter(QtCore.Qt.Orientation.Horizontal)
        split.addWidget(self.view.widget)
        split.addWidget(self.compare_view.widget)
        split.setStretchFactor(0, 3)
        split.setStretchFactor(1, 2)
        stages_page = QtWidgets.QWidget()
        sl = QtWidgets.QVBoxLayout(stages_page)
        sl.setContentsMargins(0, 0, 0, 0)
        sl.addLayout(top)
        sl.addWidget(split, 1)

        self.atlas_view = SegmentViewport(self, title="atlas")
        self.patient_view = SegmentViewport(self, title="patient")
        self.link = CameraLink(self.atlas_view, self.patient_view)
        self.link_box = QtWidgets.QCheckBox("link cameras")
        self.link_box.setChecked(True)
        self.link_box.toggled.connect(self._link_toggled)
        pair = QtWidgets.QSplitter(QtCore.Qt.Orientation.Horizontal)
        pair.addWidget(self.atlas_view.widget)
        pair.addWidget(self.patient_view.widget)
        pair_page = QtWidgets.QWidget()
        pl = QtWidgets.QVBoxLayout(pair_page)
        pl.setContentsMargins(0, 0, 0, 0)
        pl.addWidget(self.link_box)
        pl.addWidget(pair, 1)

        self.pages = QtWidgets.QTabWidget()
        self.pages.setDocumentMode(True)
        self.pages.addTab(stages_page, "Stages")
        self.pages.addTab(pair_page, "Atlas ↔ patient")
        self.pages.currentChanged.connect(lambda _i: self.refresh())
        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.addWidget(self.pages)
        self._inputs = None  # (atlas, patient) shown before any run
        self.partial: dict = {}  # stage -> StageResult of the run in progress
        #: name -> MeshFrame (app.model.frames) of the meshes drawn, prepared on the worker
        #: during a run or here the first time they are drawn; for ``_frames_of``
        self._frames: dict[str, MeshFrame] = {}
        self._frames_of = None  # the (atlas, patient) the frames were made for
        self._pair_dirty = True
        self._compare_pending = False
        self._drawn: dict = {}  # (view id, key) -> (points, faces) shown there (see _show)
        #: a run is going: the views draw the frames' previews (app.model.frames)
        self.previewing = False

    def showEvent(self, ev) -> None:  # noqa: N802
        """Shown (the Segment workspace): frame the stage again at the views' real size, with
        the full meshes of a run that ended while the views were hidden (:meth:`end_run`)."""
        super().showEvent(ev)
        QtCore.QTimer.singleShot(0, self._reframe)

    def _reframe(self) -> None:
        if self.isVisible() and not self.view._closed:
            if self._deferred:
                self.refresh(force=True)
            else:
                self.refresh_stage(force=True)

    # -- state ---------------------------------------------------------------------------
    def viewports(self) -> list[SegmentViewport]:
        return [self.view, self.compare_view, self.atlas_view, self.patient_view]

    def set_stage(self, stage: str) -> None:
        if stage not in STAGES:
            raise ValueError(f"stage must be one of {', '.join(STAGES)}, got {stage!r}")
        if self.stage_tabs.currentIndex() != STAGES.index(stage):
            with QtCore.QSignalBlocker(self.stage_tabs):
                self.stage_tabs.setCurrentIndex(STAGES.index(stage))
        if stage == self.stage and self._shown_stage == stage:
            return
        self.stage = stage
        self.pages.setCurrentIndex(0)
        self.refresh_stage()
        self.stage_changed.emit(stage)

    def set_opacity(self, opacity: float) -> None:
        self.opacity = float(min(max(opacity, 0.0), 1.0))
        with QtCore.QSignalBlocker(self.opacity_slider):
            self.opacity_slider.setValue(round(self.opacity * 100))
        if self.view.has("atlas") and self.stage in ("rigid", "elastic"):
            self.view.set_opacity("atlas", self.opacity)

    def set_inputs(self, atlas, patient) -> None:
        """Meshes to show in the input stage before any run (and while one is going)."""
        self._inputs = (atlas, patient)
        if self.controller.run is None or self.partial:
            self.refresh(force=True)

    def begin_run(self) -> None:
        """A run starts: forget the partial stages of any earlier one; draw previews."""
        self.partial = {}
        self.previewing = True
        for v in self.viewports():  # the previews' translucent atlas is culled to one layer
            v.set_order_independent(False)

    def on_frames(self, frames) -> None:
        """The worker's prepared meshes (``app.model.frames.StageFrames``): the inputs'
        (kept for the stages to come) or a finished stage's (drawn now)."""
        if frames.result is None:
            self._inputs = (frames.atlas, frames.patient)
            self._frames, self._frames_of = dict(frames.meshes), self._inputs
            return
        if _same(self._frames_of, self._inputs):
            self._frames.update(frames.meshes)
        self.on_stage(frames.result)

    def _frame(self, name: str, make) -> MeshFrame:
        """The frame ``name`` of the meshes now shown: prepared, or made by ``make()`` (and kept)."""
        meshes = self._meshes()
        if not _same(self._frames_of, meshes):
            self._frames, self._frames_of = {}, meshes
        if name not in self._frames:
            self._frames[name] = make()
        return self._frames[name]

    def _show(
        self,
        v: SegmentViewport,
        key: str,
        frame: MeshFrame,
        opacity: float = 1.0,
        *,
        points=None,
        rgba=None,
        offset=(0.0, 0.0, 0.0),
    ) -> None:
        """Hand ``frame`` (its preview during a run) to VTK in view ``v`` (no render). The same
        mesh shown under the same key again (the patient from stage to stage) keeps its actor:
        only its colours and opacity are written, the geometry is not handed over again."""
        preview = self.previewing and frame.preview is not None and points is None and rgba is None
        if preview:
            frame = frame.preview
        pts = frame.points if points is None else points
        colors = frame.rgba if rgba is None else rgba
        same = self._drawn.get((id(v), key))
        if (
            v.has(key)
            and same is not None
            and same[0] is pts
            and same[1] is frame.faces
            and np.array_equal(v.offset(key), offset)
        ):
            v.update_colors(key, colors, None, render=False)
            v.set_opacity(key, opacity, render=False)
            v.set_mesh_visible(key, True, render=False)
        else:
            v.show_mesh(
                key,
                pts,
                frame.faces,
                colors,
                opacity,
                offset=offset,
                reset_camera=False,
                render=False,
                normals=frame.normals,
            )
            self._drawn[(id(v), key)] = (pts, frame.faces)
        # a preview of a mesh whose triangles all face outward: its back faces are not drawn,
        # which about halves the render with software GL (the full meshes draw both sides)
        v.set_backface_culling(key, preview and frame.outward)

    @staticmethod
    def _hide_all(v: SegmentViewport) -> None:
        """Before a redraw: every mesh hidden (:meth:`_show` shows what it reuses)."""
        for key in v.keys():
            v.set_mesh_visible(key, False, render=False)

    @staticmethod
    def _drop_hidden(v: SegmentViewport) -> None:
        """After a redraw: the meshes it did not show again go (hidden: the image is the same)."""
        for key in [k for k in v.keys() if not v._meshes[k].visible]:
            v.remove(key, render=False)

    def _atlas_frame(self) -> MeshFrame:
        atlas = self._meshes()[0]
        return self._frame("atlas", lambda: mesh_frame(atlas.points, atlas.faces, review.label_rgba(atlas)))

    def _patient_frame(self) -> MeshFrame:
        patient = self._meshes()[1]
        return self._frame("patient", lambda: mesh_frame(patient.points, patient.faces, grey(patient.n_points)))

    def on_stage(self, stage_result) -> None:
        """A stage of the running pipeline finished: show it. During a run a stage is drawn
        after :data:`~app.viewport.NEXT_TURN_MS`, and only if no later stage came meanwhile
        (a stage that ended right after it, such as a fast label transfer after the spline,
        supersedes it: one render instead of two). The last stage waits
        :data:`LAST_STAGE_DELAY_MS`, and is drawn only if the run is still going then: a run
        that has ended by then switches the window to Review at once, which would hide a
        preview drawn just before (a scan's label map, still to come, takes longer)."""
        if self._inputs is None:
            return
        self.partial[stage_result.stage] = stage_result
        if self.previewing:
            delay = LAST_STAGE_DELAY_MS if stage_result.stage == STAGES[-1] else NEXT_TURN_MS
            QtCore.QTimer.singleShot(delay, self, lambda: self._show_if_running(stage_result))
            return
        self._show_stage_now(stage_result.stage)

    def _show_if_running(self, stage_result) -> None:
        """Draw ``stage_result`` if the run still goes on and it is the newest stage."""
        newest = max(self.partial, key=STAGES.index, default=None)
        if not self.previewing or self.partial.get(stage_result.stage) is not stage_result:
            return
        if newest == stage_result.stage and not (newest == "input" and self._inputs_on_screen()):
            self._show_stage_now(stage_result.stage)

    def _inputs_on_screen(self) -> bool:
        """The views show the input stage of the run's inputs already, in full (drawn before
        the run: drawing them again as previews would only coarsen them, at a render each)."""
        if self._shown_stage != "input" or self.stage != "input":
            return False
        atlas, patient = self._meshes()
        for v, key, mesh in ((self.view, "atlas", atlas), (self.compare_view, "patient", patient)):
            drawn = self._drawn.get((id(v), key))
            if mesh is None or drawn is None or not v.has(key) or not v._meshes[key].visible:
                return False
            if not (np.array_equal(drawn[0], mesh.points) and np.array_equal(drawn[1], mesh.faces)):
                return False
        return True

    def _show_stage_now(self, stage: str) -> None:
        self._shown_stage = None
        self.stage = stage
        with QtCore.QSignalBlocker(self.stage_tabs):
            self.stage_tabs.setCurrentIndex(STAGES.index(self.stage))
        self.pages.setCurrentIndex(0)
        self.refresh_stage(force=True)
        self.stage_changed.emit(self.stage)

    def end_run(self, *, draw: bool = True) -> None:
        """The run ended (finished, failed or cancelled): back to the last finished run, in
        full meshes (drawn now, or when ``draw`` is False by the next :meth:`refresh`: at the
        latest when the views are shown again)."""
        self.partial = {}
        self.previewing = False
        for v in self.viewports():  # the full meshes overlap themselves
            v.set_order_independent(True)
        self._deferred = not draw
        if draw:
            self.refresh(force=True)
        else:  # the run's figures and the CT-slice controls now; the meshes at the next refresh
            self._sync_slice_controls(self.controller.run)
            self.show_info()

    def _stages(self) -> dict:
        if self.partial:
            return self.partial
        run = self.controller.run
        return run.stages if run is not None else {}

    def set_color_mode(self, mode: str, focus_label: int | None = None) -> None:
        if mode not in review.COLOR_MODES:
            raise ValueError(f"colour mode must be one of {review.COLOR_MODES}")
        self.color_mode = mode
        self.focus_label = focus_label
        if self.stage == "labels":
            self.update_label_colors()

    def _link_toggled(self, on: bool) -> None:
        self.link.enabled = on
        if on:
            self.link.sync(0)

    # -- drawing -------------------------------------------------------------------------
    #: the run ended and its full meshes wait for the next :meth:`refresh` (nothing is drawn)
    _deferred = False
    #: what the compare view shows (see :meth:`_draw_compare`)
    _compare_key = None

    def refresh(self, *, force: bool = False) -> None:
        """Redraw everything for the controller's current run."""
        self._deferred = False
        run = self.controller.run
        new_run = run is not self._shown_run
        if new_run or force:
            self._shown_run = run
            self._shown_stage = None
            self._sync_slice_controls(run)
            self.show_info()
            self._pair_dirty = True
        if self._pair_dirty and self.pages.currentIndex() == 1:
            self._draw_pair()
        self.refresh_stage(force=new_run or force)

    def info_units(self) -> str:
        """The unit of the run's patient coordinates ("mm"), "" when the file does not say."""
        from atlasseg.app.model.units import ARBITRARY, file_units

        run = self.controller.run
        if run is None:
            return ""
        if run.scan is not None:
            return "mm"
        unit = file_units(self.controller.patient_path, getattr(run.patient, "units", "") or "")
        return "" if unit == ARBITRARY else unit

    def _input_units(self, patient) -> str:
        """The unit of the input ``patient`` (LabelledMesh): "mm" for a scan's surface or a file
        that says so, "" when nothing says."""
        from atlasseg.app.model.units import ARBITRARY, file_units

        if self.controller.patient_scan is not None:  # the patient shown is that scan's surface
            return "mm"
        unit = file_units(self.controller.patient_path, getattr(patient, "units", "") or "")
        return "" if unit == ARBITRARY else unit

    def show_info(self) -> None:
        """The run's figures in the info box (names as links: hover for the definition)."""
        self.info.setText(format_info(self.controller.run, self.controller.uncertain_threshold, self.info_units()))

    def _figure_hovered(self, link: str) -> None:
        key = link[4:] if link.startswith("tip:") else ""
        self._hovered_figure = key if key in DEFINITIONS else ""
        if self._hovered_figure:
            QtWidgets.QToolTip.showText(QtGui.QCursor.pos(), self.figure_tip(), self.info)
        else:
            QtWidgets.QToolTip.hideText()

    def figure_tip(self) -> str:
        """The definition of the figure under the cursor ("" when none)."""
        if not self._hovered_figure:
            return ""
        name, text = DEFINITIONS[self._hovered_figure]
        return f"<b>{name}</b>: {text}"

    def eventFilter(self, obj, event) -> bool:  # noqa: N802 - Qt's name
        # the tooltip event of a hovered figure's name: its definition. Left to the parents, it
        # reached the info box's own tooltip ("hover over a figure's name..."), which replaced
        # the definition ~0.7 s after it appeared
        if obj is self.info and event.type() == QtCore.QEvent.Type.ToolTip and self._hovered_figure:
            QtWidgets.QToolTip.showText(event.globalPos(), self.figure_tip(), self.info)
            return True
        return super().eventFilter(obj, event)

    def _meshes(self):
        run = self.controller.run
        if run is not None and not self.partial:
            return run.atlas, run.patient
        return self._inputs or (None, None)

    def refresh_stage(self, *, force: bool = False) -> None:
        """Draw the current stage in the stage view (one render) and, beside it, the compare
        view (one render, on the next turn of the event loop)."""
        if self._shown_stage == self.stage and not force:
            return
        try:
            self._hide_all(self.view)
            self._refresh_stage()
        finally:
            self._drop_hidden(self.view)

    def _refresh_stage(self) -> None:
        atlas, patient = self._meshes()
        v = self.view
        v.hide_scalar_bar(render=False)
        self._shown_stage = self.stage
        stages = self._stages()
        if atlas is None or patient is None:
            v.set_title("no atlas / patient", render=True)
            return
        stage = self.stage
        self._schedule_compare()
        p = self._patient_frame()
        if stage not in stages and stage != "input":
            what = "running…" if self.controller.running else "run the segmentation first"
            v.set_title(f"{STAGE_CAPTIONS[stage]} — {what}")
            self._show(v, "patient", p)
            self._patient_camera(v, patient)
            return
        v.set_title(STAGE_CAPTIONS[stage])
        if stage == "input":
            # side by side, each framed in its own view (never one at the other's scale)
            self._show(v, "atlas", self._atlas_frame())
            v.set_view(ATLAS_VIEW, ATLAS_UP)
            v.render()
        elif stage in ("rigid", "elastic"):
            a = self._atlas_frame()
            pts = stages[stage].atlas_points
            moved = self._frame(f"atlas@{stage}", lambda: mesh_frame(pts, a.faces, a.rgba))
            self._show(v, "patient", p)
            self._show(v, "atlas", moved, self.opacity)
            self._patient_camera(v, patient)
        else:
            if self.partial:
                labels = stages["labels"].patient_labels
                lf = self._frame(
                    "labels@labels",
                    lambda: MeshFrame(p.points, p.faces, review.label_rgba(atlas, labels), p.normals),
                )
                self._show(v, "patient", lf)
            else:
                self._show(v, "patient", p)  # coloured in place by the review mode just below
            self.update_label_colors(render=False)
            if self.slice_box.isChecked():
                self.draw_slice(render=False)
            self._patient_camera(v, patient)

    def _schedule_compare(self) -> None:
        """The compare view follows after :data:`~app.viewport.NEXT_TURN_MS` (its own render)."""
        if not self._compare_pending:
            self._compare_pending = True
            QtCore.QTimer.singleShot(NEXT_TURN_MS, self._draw_compare_now)  # the window answers first

    def _draw_compare_now(self) -> None:
        self._compare_pending = False
        if self.compare_view._closed or self._deferred:
            return
        atlas, patient = self._meshes()
        if atlas is None or patient is None:
            return
        if self.stage == "input":
            self._draw_input_patient(patient)
        else:
            self._draw_compare()

    # -- the CT slice (a scan patient) -------------------------------------------------------
    def _sync_slice_controls(self, run) -> None:
        scan = run.scan if run is not None else None
        self._labelmap = None
        self.slice_box.setVisible(scan is not None)
        self.slice_slider.setVisible(scan is not None)
        if scan is not None:
            nk = scan[0].array.shape[0]
            with QtCore.QSignalBlocker(self.slice_slider):
                self.slice_slider.setRange(0, nk - 1)
                self.slice_slider.setValue(nk // 2)

    def _slice_changed(self) -> None:
        if self.stage != "labels" and self.slice_box.isChecked():
            self.set_stage("labels")
            return
        self.draw_slice()

    def slice_labels(self, *, refresh: bool = False):
        """The label map of the current (corrected) result on the scan grid, cached per run."""
        run = self.controller.run
        if run is None or run.scan is None:
            return None
        if refresh or self._labelmap is None or self._labelmap[0] is not run:
            from atlasseg.core.volumes.labelmap import labelmap_from_surface

            volume, surf = run.scan
            mesh = self.controller.result_mesh()
            self._labelmap = (run, np.asarray(labelmap_from_surface(volume, surf.mask, mesh).array))
        return self._labelmap[1]

    def draw_slice(self, *, render: bool = True) -> None:
        """Show (or remove) the CT slice with the label map in the Labels stage view."""
        from atlasseg.app.segment.ct_slice import slice_mesh

        v = self.view
        run = self.controller.run
        if not self.slice_box.isChecked() or run is None or run.scan is None or self.stage != "labels":
            if v.has("ct_slice"):
                v.remove("ct_slice", render=render)
            return
        labels = self.slice_labels(refresh=not v.has("ct_slice"))
        doc = self.controller.document
        table = doc.table if doc is not None else run.result.mesh.table
        pts, faces, rgba = slice_mesh(run.scan[0], labels, self.slice_slider.value(), table)
        v.show_mesh("ct_slice", pts, faces, rgba, 1.0, reset_camera=False, render=False)
        v.set_lit("ct_slice", False, render=False)  # the CT's grey levels as they are
        if render:
            v.render()

    def _draw_input_patient(self, patient) -> None:
        """The input stage's second view: the patient alone, framed, in grey (one render)."""
        v = self.compare_view
        self._compare_key = None
        self._hide_all(v)
        unit = self._input_units(patient)
        v.set_title(f"patient, as loaded ({unit or 'its own units'})")
        self._show(v, "patient", self._patient_frame())
        v.set_view(ATLAS_VIEW, ATLAS_UP)
        self._drop_hidden(v)
        v.render()

    def patient_view_vectors(self) -> tuple[np.ndarray, np.ndarray]:
        """(view direction, up) in the patient frame: the atlas view turned by the ICP rotation,
        so every stage shows the skull from the same anatomical side."""
        d, up = np.asarray(ATLAS_VIEW, float), np.asarray(ATLAS_UP, float)
        r = self._rotation()
        return r @ d, r @ up

    def _patient_camera(self, v: SegmentViewport, patient) -> None:
        d, up = self.patient_view_vectors()
        v.set_view(d, up, reset=False)
        lo, hi = patient.bounds()
        v.focus_bounds((lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]), render=False)
        v.plotter.renderer.GetActiveCamera().Zoom(1.15)
        v.plotter.renderer.ResetCameraClippingRange()
        v.render()

    def label_colors(self) -> tuple[np.ndarray, tuple | None]:
        """(rgba, scalar bar spec or None) of the labels stage in the current colour mode."""
        ctl = self.controller
        doc, run = ctl.document, ctl.run
        mesh = run.result.mesh
        labels = doc.labels if doc is not None else mesh.labels
        base = review.label_rgba(mesh.with_labels(labels, doc.table if doc is not None else mesh.table))
        mode = self.color_mode
        bar = None
        if mode == "confidence":
            conf = mesh.point_data["confidence"]
            rgba = review.scalar_rgba(conf, 0.0, 1.0, "viridis")
            bar = ("confidence", review.ramp("viridis", 64), 0.0, 1.0)
        elif mode == "distance":
            dist = np.asarray(mesh.point_data["distance"], dtype=float)
            vmax = float(np.percentile(dist, 99)) if len(dist) else 1.0
            rgba = review.scalar_rgba(dist, 0.0, vmax, "inferno")
            bar = ("distance", review.ramp("inferno", 64), 0.0, vmax)
        elif mode == "uncertain":
            rgba = review.highlight_rgba(
                base, review.uncertain_mask(mesh.point_data["confidence"], ctl.uncertain_threshold)
            )
        elif mode == "wrong" and ctl.evaluation is not None:
            rgba = review.highlight_rgba(base, ctl.evaluation.wrong)
        else:
            rgba = base
        if self.focus_label is not None:
            # the focused label as it is; the rest dimmed and see-through, so a bone inside
            # the skull (sphenoid, ethmoid) shows
            mask = labels == self.focus_label
            rgba = rgba.copy()
            rgba[~mask, :3] = (0.3 * rgba[~mask, :3] + 0.7 * np.array(review.DIM)).astype(np.uint8)
            rgba[~mask, 3] = FOCUS_ALPHA
        return rgba, bar

    def update_label_colors(self, *, render: bool = True) -> None:
        """Recolour the labels stage in place (after an edit or a review-mode change)."""
        if self.stage != "labels" or self.controller.run is None or not self.view.has("patient") or self.partial:
            return
        rgba, bar = self.label_colors()
        title = (
            STAGE_CAPTIONS["labels"]
            if self.color_mode == "labels"
            else f"labels stage: {review.MODE_TITLES[self.color_mode].lower()}"
        )
        if self.focus_label is not None and self.controller.document is not None:
            title += f" · focus: {self.controller.document.table.name_of(self.focus_label)}"
        self.view.set_title(title)
        self.view.update_colors("patient", rgba, None, render=False)
        if bar is None:
            self.view.hide_scalar_bar(render=False)
        else:
            self.view.show_scalar_bar(*bar, render=False)
        if render:
            self.view.render()
        if self.pages.currentIndex() == 1:
            self._draw_pair()

    def focus(self, label_id: int | None) -> None:
        """Show the labels stage with ``label_id`` highlighted and the camera on it."""
        self.focus_label = label_id
        self.set_stage("labels")
        self.update_label_colors(render=False)
        run = self.controller.run
        if run is not None and label_id is not None and self.controller.document is not None:
            bounds = review.focus_bounds(run.patient.points, self.controller.document.labels == label_id)
            if bounds is not None:
                self.view.focus_bounds(bounds, render=False)
        self.view.render()

    def _draw_compare(self) -> None:
        v = self.compare_view
        stages = self._stages()
        atlas, p = self._meshes()
        # it shows the input and rigid stages only: a later stage of the same run leaves it as
        # it is (no render), and so does a second call for the same meshes
        # the objects themselves, compared by identity (an id() of a freed object can recur)
        key = (stages.get("input"), stages.get("rigid"), atlas, p)
        last = self._compare_key
        if (
            last is not None
            and last[4] == self.previewing
            and all(a is b for a, b in zip(key, last[:4]))
            and "rigid" in stages
            and v.keys()
        ):
            return
        self._compare_key = (*key, self.previewing)
        self._hide_all(v)
        v.set_title("left: no registration · right: rigid only")
        if p is None or "rigid" not in stages or "input" not in stages:
            self._drop_hidden(v)
            v.render()
            return
        pf = self._patient_frame()
        d, up = self.patient_view_vectors()
        side = np.cross(up, d)  # screen-right (pyvista view vectors point at the camera)
        side /= np.linalg.norm(side) or 1.0
        ext = np.abs((p.points - p.points.mean(axis=0)) @ side)
        dx = 2.3 * float(ext.max())
        for i, stage in enumerate(("input", "rigid")):
            labels = stages[stage].patient_labels
            f = self._frame(
                f"labels@{stage}",
                lambda labels=labels: MeshFrame(pf.points, pf.faces, review.label_rgba(atlas, labels), pf.normals),
            )
            self._show(v, f"patient_{stage}", f, offset=tuple(i * dx * side))
        self._drop_hidden(v)
        v.set_view(d, up)
        v.render()

    def _draw_pair(self) -> None:
        """The linked atlas and patient views (drawn when their tab is shown)."""
        atlas, patient = self._meshes()
        if atlas is None or patient is None:
            return
        self._pair_dirty = False
        self._show(self.atlas_view, "atlas", self._atlas_frame())
        run = self.controller.run
        colors = None
        if run is not None and self.controller.document is not None:
            doc = self.controller.document
            colors = review.label_rgba(run.result.mesh.with_labels(doc.labels, doc.table))
        self._show(self.patient_view, "patient", self._patient_frame(), rgba=colors)
        self.link.set_frame(0, atlas.points)
        self.link.set_frame(1, patient.points)
        self.link.rotation = self._rotation()
        self.atlas_view.set_view(ATLAS_VIEW, ATLAS_UP)
        self.atlas_view.render()
        self.link.sync(0)

    def _rotation(self) -> np.ndarray:
        rigid = self._stages().get("rigid")
        if rigid is None or "matrix" not in rigid.info:
            return np.eye(3)
        m = np.asarray(rigid.info["matrix"], dtype=float)[:3, :3]
        return m / (np.cbrt(abs(np.linalg.det(m))) or 1.0)

    def close_views(self) -> None:
        self.link.close()
        for v in self.viewports():
            v.close()

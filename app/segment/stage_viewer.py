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
(:meth:`StageViewer.on_stage`, fed by ``SegmentController.stage_result``) from the inputs
read at the start (:meth:`StageViewer.set_inputs`) and the stage's own record.
"""

from __future__ import annotations

import numpy as np
from PySide6 import QtCore, QtWidgets

from atlasseg.app.model import review
from atlasseg.app.segment.views import CameraLink, SegmentViewport
from atlasseg.core.runs.pipeline import STAGES

PATIENT_GREY = (205, 200, 190)
#: the atlas frame's view: left-lateral-anterior, +z up (as core.render's anatomical view)
ATLAS_VIEW = (1.0, -0.8, 0.35)
ATLAS_UP = (0.0, 0.0, 1.0)
FOCUS_ALPHA = 60  # alpha of the vertices outside a focused label
ATLAS_TINT = (200, 200, 200)
STAGE_TITLES = {"input": "Input", "rigid": "Rigid", "elastic": "Elastic", "labels": "Labels"}
STAGE_CAPTIONS = {
    "input": "input: the atlas (labels), each mesh framed in its own view",
    "rigid": "rigid: atlas aligned onto the patient (ICP)",
    "elastic": "elastic: warped atlas on the patient (TPS)",
    "labels": "labels: the patient coloured by the transferred labels",
}


def grey(n: int, color=PATIENT_GREY) -> np.ndarray:
    out = np.full((n, 4), 255, dtype=np.uint8)
    out[:, :3] = color
    return out


def format_info(run, threshold: float = 0.3) -> str:
    """HTML of the ICP / TPS / transfer figures and stage times of ``run`` (uncertain: label
    confidence below ``threshold``, as in Review)."""
    if run is None:
        return "<i>No run yet. Choose the atlas and the patient and press Run.</i>"
    res = run.result
    r = res.rigid.to_dict()
    t = res.timings
    rows = [("atlas / patient",
             f"{run.atlas_name} ({run.atlas.n_points} v) / {run.patient_name} ({run.patient.n_points} v)"),
            ("ICP RMS", f"{r.get('rms', float('nan')):.4g}"),
            ("ICP scale", f"{r.get('scale', float('nan')):.5g}"),
            ("ICP iterations",
             f"{r.get('iterations', '?')}" + ("" if r.get("converged", True) else " (not converged)")),
            ("ICP inliers", f"{r.get('inlier_fraction', float('nan')):.1%}")]
    if r.get("failed"):
        rows.append(("ICP", f"<span style='color:#e06060'>{r.get('message', 'failed')}</span>"))
    if res.elastic is not None:
        e = res.elastic.to_dict()
        rows += [("TPS RMS", f"{e.get('rms_before', float('nan')):.4g} → {e.get('rms_after', float('nan')):.4g}"),
                 ("TPS control points", f"{e.get('n_control', '?')}"),
                 ("TPS kernel / rounds", f"{e.get('kernel', '?')} / {e.get('rounds', '?')}")]
    else:
        rows.append(("TPS", "skipped"))
    tr = res.transfer.to_dict()
    conf = res.mesh.point_data.get("confidence")
    if conf is not None:
        rows.append(("uncertain", review.uncertain_text(conf, threshold)))
    rows += [("far from the atlas / refilled", f"{tr.get('n_uncertain', 0)} / {tr.get('n_filled', 0)} vertices"),
             ("mean confidence", f"{tr.get('mean_confidence', float('nan')):.3f}")]
    times = " · ".join(f"{s} {t[s]:.2f} s" for s in STAGES if s in t)
    rows.append(("stage times", times + (f" · total {t['total']:.2f} s" if "total" in t else "")))
    body = "".join(f"<tr><td><b>{k}</b></td><td>{v}</td></tr>" for k, v in rows)
    warn = "".join(f"<li>{w}</li>" for w in res.warnings)
    return f"<table cellspacing=2>{body}</table>" + (f"<ul style='color:#c08020'>{warn}</ul>" if warn else "")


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
        self.slice_box.setToolTip("Labels stage of a scan patient: one slice of the CT with the label map "
                                  "overlaid, in place in the 3-D view")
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
        self.info.setTextInteractionFlags(QtCore.Qt.TextInteractionFlag.TextSelectableByMouse)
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

    def showEvent(self, ev) -> None:  # noqa: N802
        """Shown (the Segment workspace): frame the stage again at the views' real size."""
        super().showEvent(ev)
        QtCore.QTimer.singleShot(0, self._reframe)

    def _reframe(self) -> None:
        if self.isVisible() and not self.view._closed:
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
        """A run starts: forget the partial stages of any earlier one."""
        self.partial = {}

    def on_stage(self, stage_result) -> None:
        """A stage of the running pipeline finished: show it now."""
        if self._inputs is None:
            return
        self.partial[stage_result.stage] = stage_result
        self._shown_stage = None
        self.stage = stage_result.stage
        with QtCore.QSignalBlocker(self.stage_tabs):
            self.stage_tabs.setCurrentIndex(STAGES.index(self.stage))
        self.pages.setCurrentIndex(0)
        self.refresh_stage(force=True)
        self.stage_changed.emit(self.stage)

    def end_run(self) -> None:
        """The run ended (finished, failed or cancelled): back to the last finished run."""
        self.partial = {}
        self.refresh(force=True)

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
    def refresh(self, *, force: bool = False) -> None:
        """Redraw everything for the controller's current run."""
        run = self.controller.run
        new_run = run is not self._shown_run
        if new_run or force:
            self._shown_run = run
            self._shown_stage = None
            self._sync_slice_controls(run)
            self.info.setText(format_info(run, self.controller.uncertain_threshold))
            self._draw_pair()
        self.refresh_stage(force=new_run or force)

    def _meshes(self):
        run = self.controller.run
        if run is not None and not self.partial:
            return run.atlas, run.patient
        return self._inputs or (None, None)

    def refresh_stage(self, *, force: bool = False) -> None:
        if self._shown_stage == self.stage and not force:
            return
        atlas, patient = self._meshes()
        v = self.view
        for key in list(v.keys()):
            v.remove(key, render=False)
        v.hide_scalar_bar(render=False)
        self._shown_stage = self.stage
        stages = self._stages()
        if atlas is None or patient is None:
            v.set_title("no atlas / patient", render=True)
            return
        stage = self.stage
        if stage != "input":
            self._draw_compare()
        if stage not in stages and stage != "input":
            what = "running…" if self.controller.running else "run the segmentation first"
            v.set_title(f"{STAGE_CAPTIONS[stage]} — {what}")
            v.show_mesh("patient", patient.points, patient.faces, grey(patient.n_points), reset_camera=False)
            self._patient_camera(v, patient)
            return
        v.set_title(STAGE_CAPTIONS[stage])
        if stage == "input":
            # side by side, each framed in its own view (never one at the other's scale)
            v.show_mesh("atlas", atlas.points, atlas.faces, review.label_rgba(atlas), 1.0, reset_camera=False)
            v.plotter.view_vector(ATLAS_VIEW, ATLAS_UP)
            v.reset_camera()
            self._draw_input_patient(patient)
        elif stage in ("rigid", "elastic"):
            pts = stages[stage].atlas_points
            v.show_mesh("patient", patient.points, patient.faces, grey(patient.n_points), 1.0, reset_camera=False)
            v.show_mesh("atlas", pts, atlas.faces, review.label_rgba(atlas), self.opacity, reset_camera=False)
            self._patient_camera(v, patient)
        else:
            v.show_mesh("patient", patient.points, patient.faces, None, 1.0, reset_camera=False)
            self._patient_camera(v, patient)
            if self.partial:
                v.update_colors("patient", review.label_rgba(atlas, stages["labels"].patient_labels), None,
                                render=False)
            self.update_label_colors(render=False)
            if self.slice_box.isChecked():
                self.draw_slice(render=False)
            v.render()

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
        if render:
            v.render()

    def _draw_input_patient(self, patient) -> None:
        """The input stage's second view: the patient alone, framed, in grey."""
        v = self.compare_view
        for key in list(v.keys()):
            v.remove(key, render=False)
        v.set_title("patient, as loaded (its own units)")
        v.show_mesh("patient", patient.points, patient.faces, grey(patient.n_points), reset_camera=False)
        v.plotter.view_vector(ATLAS_VIEW, ATLAS_UP)
        v.reset_camera()

    def patient_view_vectors(self) -> tuple[np.ndarray, np.ndarray]:
        """(view direction, up) in the patient frame: the atlas view turned by the ICP rotation,
        so every stage shows the skull from the same anatomical side."""
        d, up = np.asarray(ATLAS_VIEW, float), np.asarray(ATLAS_UP, float)
        r = self._rotation()
        return r @ d, r @ up

    def _patient_camera(self, v: SegmentViewport, patient) -> None:
        d, up = self.patient_view_vectors()
        v.plotter.view_vector(d, up)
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
            rgba = review.highlight_rgba(base, review.uncertain_mask(mesh.point_data["confidence"],
                                                                     ctl.uncertain_threshold))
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
        title = STAGE_CAPTIONS["labels"] if self.color_mode == "labels" else \
            f"labels stage: {review.MODE_TITLES[self.color_mode].lower()}"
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
        for key in list(v.keys()):
            v.remove(key, render=False)
        v.set_title("left: no registration · right: rigid only")
        stages = self._stages()
        atlas, p = self._meshes()
        if p is None or "rigid" not in stages or "input" not in stages:
            v.render()
            return
        mesh = atlas
        d, up = self.patient_view_vectors()
        side = np.cross(up, d)  # screen-right (pyvista view vectors point at the camera)
        side /= np.linalg.norm(side) or 1.0
        ext = np.abs((p.points - p.points.mean(axis=0)) @ side)
        dx = 2.3 * float(ext.max())
        for i, stage in enumerate(("input", "rigid")):
            labels = stages[stage].patient_labels
            v.show_mesh(f"patient_{stage}", p.points, p.faces, review.label_rgba(mesh, labels), 1.0,
                        offset=tuple(i * dx * side), reset_camera=False)
        v.plotter.view_vector(d, up)
        v.reset_camera()

    def _draw_pair(self) -> None:
        atlas, patient = self._meshes()
        if atlas is None or patient is None:
            return
        self.atlas_view.show_mesh("atlas", atlas.points, atlas.faces, review.label_rgba(atlas), reset_camera=False)
        run = self.controller.run
        if run is not None and self.controller.document is not None:
            doc = self.controller.document
            colors = review.label_rgba(run.result.mesh.with_labels(doc.labels, doc.table))
        else:
            colors = grey(patient.n_points)
        self.patient_view.show_mesh("patient", patient.points, patient.faces, colors, reset_camera=False)
        self.link.set_frame(0, atlas.points)
        self.link.set_frame(1, patient.points)
        self.link.rotation = self._rotation()
        self.atlas_view.plotter.view_vector(ATLAS_VIEW, ATLAS_UP)
        self.atlas_view.reset_camera()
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

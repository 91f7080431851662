"""Wiring of the segmentation workflow into the editor's :class:`~app.main_window.MainWindow`.

``install(window)`` adds a *Segment* menu, two docks (Segment: inputs, parameters, run;
Review: colour modes, label table, ground truth, export) and the stage viewer as the central
page of the Segment workspace, through the window's extension points (``add_dock``,
``add_central_page``, ``menu``, ``add_action``, ``set_document``, ``set_active``,
``document_changed``). The stage viewer fills in each stage as the run finishes it. A
finished run becomes the editable document ``"result"``, shown alone and framed in the main
3-D view of the Review workspace: the editor's paint tools, undo and history correct it
there, and the stage viewer and the review table follow its edits.
"""

from __future__ import annotations

import functools
from pathlib import Path

from PySide6 import QtCore, QtWidgets

from atlasseg.app.model.units import file_units as units_of
from atlasseg.app.segment.controller import SegmentController
from atlasseg.app.segment.review_panel import ReviewPanel
from atlasseg.app.segment.run_panel import MESH_FILTER, RunPanel
from atlasseg.app.segment.stage_viewer import StageViewer
from atlasseg.app.segment.worker import ThreadRunner
from atlasseg.app.viewport import NEXT_TURN_MS
from atlasseg.core.errors import AtlassegError

RESULT_KEY = "result"


class SegmentWorkflow(QtCore.QObject):
    """The Segment menu, docks and their wiring for one main window."""

    def __init__(self, window) -> None:
        super().__init__(window)
        self.window = window
        self.controller = SegmentController(self)
        #: the label map and DICOM SEG exports, written on a worker thread (one at a time)
        self.exports = ThreadRunner(self)
        self.controller.atlas_provider = self._editor_atlas
        self.controller.landmarks_provider = self._editor_landmarks
        self.run_panel = RunPanel(self.controller)
        self.run_panel.params_panel.propose_path = window.save_start
        # a parameters file refused (unknown key, not JSON, unwritable) is said in a dialog
        self.run_panel.params_panel.error.connect(lambda message: self._error(message, "Parameters"))
        self.stage_viewer = StageViewer(self.controller)
        self.review_panel = ReviewPanel(self.controller)
        right = QtCore.Qt.DockWidgetArea.RightDockWidgetArea
        self.segment_dock = window.add_dock("segment", "Segment", self.run_panel, right)
        self.review_dock = window.add_dock("review", "Review", self.review_panel, right, has_content=window.has_result)
        window.add_central_page("stages", self.stage_viewer)
        window.add_viewports(self.stage_viewer.viewports)
        window.landmarks.follow_results(self.controller, held=lambda: self.finishing)
        window.sample_inputs_chosen.connect(self.use_inputs)
        window.set_saver(RESULT_KEY, self.save_document)
        self.run_panel.add_info(self.stage_viewer.info_box)
        self._build_menu()
        self.review_panel.add_result_buttons(self.result_actions)
        self._refresh_timer = QtCore.QTimer(self)
        self._refresh_timer.setSingleShot(True)
        self._refresh_timer.setInterval(120)
        self._refresh_timer.timeout.connect(self._refresh_after_edit)
        self._reeval_pending = False
        atlas = window.documents.get("atlas")
        #: the editor's atlas file, when last opened or saved: a Save as moves the run's atlas along
        self._editor_atlas_file = getattr(atlas, "path", None)

        c = self.controller
        c.run_finished.connect(self._on_finished)
        c.run_failed.connect(self._on_failed)
        c.run_cancelled.connect(lambda: window.statusBar().showMessage("segmentation cancelled; nothing changed", 5000))
        c.running_changed.connect(self._on_running)
        c.stage_frames.connect(self.stage_viewer.on_frames)
        c.evaluation_changed.connect(self._on_evaluation)
        self.review_panel.mode_changed.connect(self._on_mode)
        self.review_panel.focus_requested.connect(self.focus_label)
        self.review_panel.threshold_changed.connect(self._on_threshold)
        self.review_panel.load_truth_requested.connect(self.choose_truth)
        self.review_panel.clear_truth_requested.connect(lambda: c.set_truth(None))
        window.document_changed.connect(self._on_document_changed)
        self.run_panel.set_editor_atlas_available("atlas" in window.documents)
        self.run_panel.confirm_start = self._confirm_new_run
        self.run_panel.scan_chosen.connect(self._open_scan_patient)
        self.review_panel.stages_requested.connect(lambda: self.show_stage(self.stage_viewer.stage))
        window.restore_workspace()  # the workspaces now have all their docks and pages

    # -- menu -------------------------------------------------------------------------------
    def _build_menu(self) -> None:
        w = self.window
        m = w.menu("&Segment")
        self.run_action = w.add_action(
            m,
            "&Run segmentation",
            self.run_panel.run,
            shortcut="F5",
            tip="Segment the patient with the atlas (ICP, TPS, label transfer)",
        )
        self.cancel_action = w.add_action(
            m,
            "&Cancel",
            self.controller.cancel,
            shortcut="Shift+F5",
            tip="Stop the run; the previous result stays (Shift+F5)",
        )
        self.cancel_action.setEnabled(False)
        m.addSeparator()
        stages = m.addMenu("Show &stage")
        for i, s in enumerate(("input", "rigid", "elastic", "labels")):
            w.add_action(
                stages,
                s.capitalize(),
                lambda _=False, s=s: self.show_stage(s),
                shortcut=f"Alt+{i + 1}",
            )
        m.addSeparator()
        w.add_action(m, "Load &ground truth…", self.choose_truth)
        self.result_actions = [
            w.add_action(
                m,
                "Save &result…",
                self.choose_save_result,
                tip="Write the corrected result (.vtp, .ply or .vtk) with its colour table (.ctbl)",
            ),
            w.add_action(
                m,
                "Export &STL per label…",
                self.choose_export_stls,
                tip="One STL file per label into a folder (for printing or other tools)",
            ),
            w.add_action(
                m,
                "Write re&port…",
                self.choose_report,
                tip="The run's report as JSON, or the per-label table (vertices, area, Dice) as CSV",
            ),
            w.add_action(
                m,
                "&Use result as atlas",
                self.use_as_atlas,
                tip="Open the corrected result as the atlas in the editor",
            ),
        ]
        for a in self.result_actions:
            a.setEnabled(False)
        x = w.menu("E&xport")
        self.labelmap_action = w.add_action(
            x,
            "&Label map…",
            self.choose_labelmap,
            tip="The labels on the scan's voxel grid: .seg.nrrd for 3D Slicer, .nii.gz or .nrrd with a .ctbl",
        )
        self.labelmap_action.setEnabled(False)
        self.dicom_seg_action = w.add_action(
            x,
            "&DICOM Segmentation…",
            self.choose_dicom_seg,
            tip="The labels as a DICOM SEG object over the scan's DICOM series (PACS viewers, Slicer's DICOM module)",
        )
        self.dicom_seg_action.setEnabled(False)
        x.addAction(self.result_actions[0])
        x.addAction(self.result_actions[1])

    # -- actions ----------------------------------------------------------------------------
    def run(self) -> bool:
        self.run_panel.run()
        return self.controller.running

    def show_stage(self, stage: str) -> None:
        """The Segment workspace with ``stage`` in the stage viewer."""
        self.window.switch_workspace("segment")
        self.stage_viewer.set_stage(stage)

    def _confirm_new_run(self) -> bool:
        """A new result replaces the current one: ask first if it has unsaved corrections."""
        doc = self.controller.document
        if doc is None or not doc.dirty or not self.window.interactive:
            return True
        answer = QtWidgets.QMessageBox.question(
            self.window,
            "Run the segmentation again?",
            f"{doc.name} has corrections that are not saved. A new run replaces the result. Go on?",
        )
        return answer == QtWidgets.QMessageBox.StandardButton.Yes

    def _read_inputs(self):
        """(atlas, patient) meshes of the chosen inputs; raises AtlassegError or OSError."""
        from atlasseg.core.io import read_mesh

        atlas, _name = self.controller.atlas_source()
        if not hasattr(atlas, "points"):
            atlas = read_mesh(atlas, require_labels=True)
        return atlas, self.controller.patient_input()

    def use_inputs(self, atlas_path, patient_path) -> None:
        """Take ``atlas_path`` and ``patient_path`` as the run's inputs, show them in the
        input stage and switch to the Segment workspace (the start panel's sample)."""
        self.controller.set_atlas_path(atlas_path)
        self.controller.set_patient_path(patient_path)
        self.run_panel.sync_from_controller()
        self.show_input_preview()
        self.window.switch_workspace("segment")
        self.window.statusBar().showMessage("press Run (F5) to segment the sample patient", 8000)

    def scan_opened(self) -> None:
        """A CT was opened as the patient: the Segment workspace, the scan's bone surface as
        the patient and the default atlas (unless another atlas file or the editor's is in
        use), both shown in the input stage, Run one key away."""
        from atlasseg.core.bundled import default_atlas

        c = self.controller
        if not c.use_editor_atlas and not Path(c.atlas_path).is_file():
            c.set_atlas_path(default_atlas())
            self.run_panel.sync_from_controller()
        self.window.switch_workspace("segment")
        if self.show_input_preview():
            self.window.statusBar().showMessage(
                f"{Path(c.patient_path).name}: its bone surface is the patient, {Path(c.atlas_path).name} the "
                "atlas; press Run (F5) to segment",
                8000,
            )

    def show_input_preview(self) -> bool:
        """Read the chosen atlas and patient and show them in the input stage."""
        try:
            atlas, patient = self._read_inputs()
        except AtlassegError as exc:
            self._error(str(exc), "Cannot open the inputs")
            return False
        self.stage_viewer.set_inputs(atlas, patient)
        return True

    def layout_for_screenshot(self) -> None:
        """Show the stage viewer (the Segment workspace's central page), rendered."""
        self.window.switch_workspace("segment")
        QtWidgets.QApplication.processEvents()
        for v in self.stage_viewer.viewports():
            v.render()

    def focus_label(self, label_id: int) -> None:
        """Highlight a label in the stage viewer and frame it in the Review 3-D view."""
        lid = None if label_id < 0 else int(label_id)
        self.stage_viewer.focus(lid)
        w = self.window
        doc = self.controller.document
        if doc is not None and w.documents.get(RESULT_KEY) is doc and w.viewport.has(RESULT_KEY):
            from atlasseg.app.model import review

            bounds = review.focus_bounds(doc.points, doc.labels == lid) if lid is not None else None
            ren = w.viewport.plotter.renderer
            if bounds is not None:
                ren.ResetCamera(*[float(b) for b in bounds])
            else:
                ren.ResetCamera(w.viewport._meshes[RESULT_KEY].actor.GetBounds())
            ren.ResetCameraClippingRange()
            w.tools.invalidate()
            w.viewport.render()

    def _error(self, message: str, title: str = "Segmentation") -> None:
        self.window.show_error(message, title=title)

    def _ask_path(self, title: str, start: str, flt: str, save: bool = True) -> str:
        dlg = QtWidgets.QFileDialog.getSaveFileName if save else QtWidgets.QFileDialog.getOpenFileName
        path, _ = dlg(self.window, title, start, flt)
        return path

    def _start_dir(self) -> str:
        return self.window.start_dir()

    def _output_start(self, suffix: str) -> str:
        """Where an export of the run starts: ``<patient><suffix>`` in :meth:`_start_dir`; for
        a scan read from a DICOM series, named after its folder (not after one slice file,
        ``IM0001.dcm_labels``) and beside that folder rather than in it (the series folder is
        an input, often an exported CD or PACS folder: nothing is added to it)."""
        run = self.controller.run
        start = Path(self._start_dir())
        series = self.controller.series_folder()
        if series is not None:
            name = series.name
            if start.resolve().is_relative_to(series.resolve()):
                start = series.parent
        else:
            name = Path(run.patient_name).name if run else "result"
            double = next((e for e in (".nii.gz", ".seg.nrrd") if name.lower().endswith(e)), "")
            name = name[: -len(double)] if double else Path(name).stem
        return str(start / f"{name}{suffix}")

    def choose_truth(self) -> None:
        path = self._ask_path("Load ground truth", self._start_dir(), f"{MESH_FILTER};;All files (*)", save=False)
        if path:
            try:
                self.controller.load_truth(path)
            except AtlassegError as exc:
                self._error(str(exc), "Cannot load the ground truth")

    def choose_save_result(self) -> bool:
        """Ask where to save the result (its file's name once saved, else ``<patient>_labels.vtp``)."""
        doc = self.controller.document
        if doc is not None and doc.path is not None:
            start = self.window.save_start(Path(doc.path).name, near=doc.path)
        else:
            start = self._output_start("_labels.vtp")
        path = self._ask_path(
            "Save segmentation result", start, "VTK PolyData (*.vtp);;PLY (*.ply);;Legacy VTK (*.vtk)"
        )
        return bool(path) and self.save_result(path)

    def save_document(self, ask: bool) -> bool:
        """File ▸ Save (``ask`` False: again to the result's file, which the window found
        writable), Save as and Save in the question on close: the result's own save."""
        doc = self.controller.document
        if ask or doc is None or doc.path is None:
            return self.choose_save_result()
        return self.save_result(doc.path)

    def save_result(self, path) -> bool:
        """Write the result and its colour table to ``path``, and the run's transferred
        landmarks to ``<stem>.mrk.json`` beside it (as ``atlasseg segment`` does); the document
        takes that path and is clean (errors in a dialog; nothing written on an output that
        would land on an input)."""
        from atlasseg.core.io.markups import write_landmarks
        from atlasseg.core.landmarks import landmarks_output_path
        from atlasseg.core.runs.output_guard import check_outputs, inputs_of

        c = self.controller
        moved = c.run.landmarks if c.run is not None else None
        try:
            if moved is not None:
                side = landmarks_output_path(path)
                check_outputs(inputs_of(*c.input_files()), [("result", Path(path)), ("landmarks", side)])
            paths = c.save_result(path)
            if moved is not None:
                paths.append(write_landmarks(moved.landmarks, side))
        except AtlassegError as exc:
            self._error(str(exc), "Cannot save the result")
            return False
        if self.window.documents.get(RESULT_KEY) is self.controller.document:
            self.window.document_saved(RESULT_KEY, Path(path), "saved " + ", ".join(str(p) for p in paths))
        else:
            self.window.statusBar().showMessage("saved " + ", ".join(str(p) for p in paths), 5000)
        return True

    LABELMAP_FILTER = "3D Slicer segmentation (*.seg.nrrd);;NIfTI label map (*.nii.gz);;NRRD label map (*.nrrd)"

    def choose_labelmap(self) -> None:
        path, flt = QtWidgets.QFileDialog.getSaveFileName(
            self.window,
            "Export label map",
            self._output_start("_labels.seg.nrrd"),
            self.LABELMAP_FILTER,
        )
        if path:
            low = path.lower()
            if not low.endswith((".seg.nrrd", ".nii.gz", ".nrrd")):
                path += ".nii.gz" if "NIfTI" in flt else ".nrrd" if "NRRD label" in flt else ".seg.nrrd"
            self._export_in_background("label map", self.controller.labelmap_job, path)

    # -- exports on a worker thread ---------------------------------------------------------
    def _export_in_background(self, what: str, job, path) -> bool:
        """Check an export to ``path`` now (``job(path)``, errors in a dialog), then write it on
        a worker thread: labelling a CT's voxels takes seconds, and the window answers
        meanwhile. The status bar says when it is written; a failure gets a dialog."""
        if self.exports.running:
            self._error(f"{self._export_what} is still being written: wait for it", f"Cannot write the {what}")
            return False
        try:
            write = job(path)
        except AtlassegError as exc:
            self._error(str(exc), f"Cannot write the {what}")
            return False

        write = _within_memory(write, what, path)

        def make():
            yield from ()  # a generator: what the worker drives
            return write()

        self._export_what = what
        self.exports.start(make, self._connect_export)
        self.window.statusBar().showMessage(f"writing the {what} to {path}…")
        return True

    _export_what = ""

    def _connect_export(self, worker) -> None:
        worker.finished.connect(self._export_written)
        worker.failed.connect(self._export_failed)

    @QtCore.Slot(object)
    def _export_written(self, path) -> None:
        self.window.statusBar().showMessage(f"wrote {path}", 5000)

    @QtCore.Slot(str)
    def _export_failed(self, message: str) -> None:
        self.window.statusBar().clearMessage()
        self._error(message, f"Cannot write the {self._export_what}")

    def write_labelmap(self, path) -> bool:
        """Write the result's label map on the scan's grid, here and now; errors in a dialog."""
        return self._write_now("label map", self.controller.labelmap_job, path)

    def _write_now(self, what: str, job, path) -> bool:
        """Check and write an export to ``path`` (``job(path)()``) on this thread, with a wait
        cursor; errors in a dialog."""
        QtWidgets.QApplication.setOverrideCursor(QtCore.Qt.CursorShape.WaitCursor)
        try:
            out = _within_memory(job(path), what, path)()
        except AtlassegError as exc:
            self._error(str(exc), f"Cannot write the {what}")
            return False
        finally:
            QtWidgets.QApplication.restoreOverrideCursor()
        self.window.statusBar().showMessage(f"wrote {out}", 5000)
        return True

    def choose_dicom_seg(self) -> None:
        path, _flt = QtWidgets.QFileDialog.getSaveFileName(
            self.window, "Export DICOM Segmentation", self._output_start("_seg.dcm"), "DICOM Segmentation (*.dcm)"
        )
        if path:
            path = path if path.lower().endswith(".dcm") else path + ".dcm"
            self._export_in_background("DICOM Segmentation", self.controller.dicom_seg_job, path)

    def write_dicom_seg(self, path) -> bool:
        """Write the result's labels as a DICOM Segmentation over the scan's series, here and
        now; errors in a dialog."""
        return self._write_now("DICOM Segmentation", self.controller.dicom_seg_job, path)

    def choose_export_stls(self) -> None:
        d = QtWidgets.QFileDialog.getExistingDirectory(
            self.window, "Export one STL per label", str(Path(self._output_start("")).parent)
        )
        if d:
            try:
                out = self.controller.export_stls(d)
            except AtlassegError as exc:
                self._error(str(exc), "Cannot export")
                return
            self.window.statusBar().showMessage(f"wrote {len(out)} STL files to {d}", 5000)

    def choose_report(self) -> None:
        path = self._ask_path(
            "Write report",
            str(Path(self._output_start("")).parent / "report.json"),
            "JSON report (*.json);;CSV per label (*.csv)",
        )
        if path:
            try:
                self.controller.write_report(path)
            except AtlassegError as exc:
                self._error(str(exc), "Cannot write the report")
                return
            self.window.statusBar().showMessage(f"wrote {path}", 5000)

    def use_as_atlas(self) -> None:
        """Open the corrected result as the editor's atlas (the segmentation atlas follows)."""
        try:
            doc = self.controller.atlas_from_result()
        except AtlassegError as exc:
            self._error(str(exc))
            return
        old = self.window.documents.get("atlas")
        if old is not None and old.dirty and self.window.interactive:
            answer = QtWidgets.QMessageBox.question(
                self.window,
                "Use result as atlas",
                f"The open atlas {old.name} has unsaved changes. Replace it anyway?",
            )
            if answer != QtWidgets.QMessageBox.StandardButton.Yes:
                return
        self.window.set_document("atlas", doc)
        self.window.switch_workspace("edit")
        self.window.set_active("atlas")
        self.run_panel.set_editor_atlas_available(True)
        self.run_panel.editor_atlas.setChecked(True)
        self.window.statusBar().showMessage("the corrected result is now the atlas (unsaved)", 5000)

    def _open_scan_patient(self, path: str) -> None:
        """A scan typed or browsed in the Segment dock: open it (threshold dialog) as the patient."""
        if not self.window.open_file(path, "patient"):
            self.run_panel.sync_from_controller()  # back to the patient in use

    def _editor_landmarks(self):
        """The editor's atlas landmarks (unsaved edits included) when the run's atlas is the
        editor's (or its file); otherwise None: the atlas file's sidecar is read."""
        lm = getattr(self.window, "landmarks", None)
        doc = self.window.documents.get("atlas")
        if lm is None or doc is None:
            return None
        c = self.controller
        same = c.use_editor_atlas or (doc.path is not None and Path(doc.path).resolve() == Path(c.atlas_path).resolve())
        return lm.atlas_landmarks() if same else None

    def _follow_saved_atlas(self) -> None:
        """The editor's atlas was saved, maybe under a new name (Save as): when the run's atlas
        was its file, the run's atlas is the file just written (a path chosen by hand stays)."""
        doc = self.window.documents.get("atlas")
        old, new = self._editor_atlas_file, getattr(doc, "path", None)
        self._editor_atlas_file = new
        c = self.controller
        if old is None or new is None or c.use_editor_atlas or not c.atlas_path:
            return
        if Path(c.atlas_path).resolve() == Path(old).resolve() != Path(new).resolve():
            c.set_atlas_path(new)
            self.run_panel.sync_from_controller()

    def _editor_atlas(self):
        doc = self.window.documents.get("atlas")
        return doc.to_mesh() if doc is not None else None

    # -- controller -> window -------------------------------------------------------------
    def _on_running(self, running: bool) -> None:
        self.run_action.setEnabled(not running)
        self.cancel_action.setEnabled(running)
        if running:
            self.stage_viewer.begin_run()  # the worker sends the inputs it reads (stage_frames)
        elif self.stage_viewer.partial and not self.finishing:  # failed or cancelled
            self.stage_viewer.end_run()  # (a finished run's views end in _end_run_views)

    def _on_threshold(self, _value: float) -> None:
        self.stage_viewer.show_info()
        self.stage_viewer.update_label_colors()
        self._color_result_view()

    def _on_finished(self) -> None:
        doc = self.controller.document
        w = self.window
        run = self.controller.run
        doc.units = "mm" if run.scan is not None else units_of(self.controller.patient_path)
        # finishing: the result's landmarks are drawn once it is framed (_frame_result)
        self.finishing = True
        w.set_document(RESULT_KEY, doc)
        for a in self.result_actions:
            a.setEnabled(True)
        self.labelmap_action.setEnabled(run.scan is not None)
        self.dicom_seg_action.setEnabled(self.controller.series_folder() is not None)
        # then, a step per turn of the event loop (the window answers in between): the run's
        # figures, the landmarks' ray-cast structure, the result framed, the switch to Review
        QtCore.QTimer.singleShot(NEXT_TURN_MS, self._end_run_views)

    def _end_run_views(self) -> None:
        """The stage views leave the run and the panels show its figures (a step of its end).

        The stage views get the full meshes after the switch to Review (they are hidden then,
        and render when shown again): no full-mesh renders while the run ends.
        """
        if self._closed:
            return
        self.stage_viewer.end_run(draw=False)
        self.review_panel.refresh()
        # the result framed (with its landmarks) before it is shown: one render, when shown
        steps = (self._prepare_result, self._show_result, self._frame_result, self._switch_to_review)
        QtCore.QTimer.singleShot(NEXT_TURN_MS, functools.partial(self._end_steps, steps))

    #: True from a run's end until its result is shown in the Review workspace
    finishing = False

    def _result_still_current(self) -> bool:
        """The run's result is still the window's result document (nothing replaced it)."""
        if self._closed:
            return False
        run = self.controller.run
        if run is None or self.window.documents.get(RESULT_KEY) is not self.controller.document:
            self.stage_viewer.refresh()
            return False
        return True

    def _end_steps(self, steps) -> None:
        """The run's end, the rest of it: ``steps[0]`` now, the others one per
        :data:`~app.viewport.NEXT_TURN_MS` (the window answers in between), each only while the
        run's result is still the window's result document; :attr:`finishing` ends with them."""
        if not self._result_still_current():
            self.finishing = False
            return
        step, rest = steps[0], steps[1:]
        if not rest:
            self.finishing = False
        step()
        if rest:
            QtCore.QTimer.singleShot(NEXT_TURN_MS, functools.partial(self._end_steps, rest))

    def _prepare_result(self) -> None:
        """The result's landmarks get their ray-cast structure."""
        lm = getattr(self.window, "landmarks", None)
        if lm is not None and self.controller.run.landmarks is not None:
            lm.prepare(RESULT_KEY)

    def _show_result(self) -> None:
        """The result becomes the active document (its render waits for the switch)."""
        self.window.set_active(RESULT_KEY)

    def _switch_to_review(self) -> None:
        w, run = self.window, self.controller.run
        w.switch_workspace("review")  # the result, framed alone in the 3-D view, takes paint
        # (the stage views, hidden now, get the full meshes when they are shown again)
        w.statusBar().showMessage(
            f"segmented {run.patient_name}: surface gap after alignment {run.result.rigid.rms:.3g}, "
            f"size ratio {run.result.rigid.scale:.3f}, "
            f"{run.result.timings.get('total', 0):.1f} s",
            8000,
        )

    def _frame_result(self) -> None:
        """The result seen from the atlas's side (the ICP rotation), filling the 3-D view."""
        vp = self.window.viewport
        if not vp.has(RESULT_KEY):
            return
        d, up = self.stage_viewer.patient_view_vectors()
        vp.set_view(d, up, reset=False)
        ren = vp.plotter.renderer
        ren.ResetCamera(vp._meshes[RESULT_KEY].actor.GetBounds())
        ren.GetActiveCamera().Zoom(1.2)
        ren.ResetCameraClippingRange()
        ren.camera.is_set = True
        self.window.tools.invalidate()
        lm = getattr(self.window, "landmarks", None)
        if lm is not None:  # the landmarks (which are hidden, for this camera) in the same render
            if self.finishing:  # not drawn yet (follow_results' held)
                lm.draw_result(render=False)
            lm.update_visibility(render=False)  # and the camera they were found for
        vp.render()

    def _on_failed(self, message: str) -> None:
        self._error(message, "Segmentation failed")

    _truth_seen = None

    def _on_evaluation(self) -> None:
        self.review_panel.refresh()
        lm = getattr(self.window, "landmarks", None)
        if lm is not None:
            lm.draw_result()
            lm.refresh()
        truth = self.controller.truth
        if self.controller.evaluation is not None and truth is not self._truth_seen:
            self.review_panel.set_mode("wrong")  # a new truth: show where it disagrees
        self._truth_seen = truth
        self.stage_viewer.update_label_colors()
        self._color_result_view()

    def _on_mode(self, mode: str) -> None:
        if self.stage_viewer.stage != "labels":
            self.stage_viewer.set_stage("labels")
        self.stage_viewer.set_color_mode(mode, self.stage_viewer.focus_label)
        self._color_result_view()

    def _color_result_view(self) -> None:
        """The Review 3-D view shows the colour mode too (labels: the document's colours)."""
        w = self.window
        doc = self.controller.document
        if doc is None or w.documents.get(RESULT_KEY) is not doc or not w.viewport.has(RESULT_KEY):
            return
        sv = self.stage_viewer
        bar = None
        if sv.color_mode == "labels" or self.controller.run is None:
            rgba = doc.colors()
        else:
            focus, sv.focus_label = sv.focus_label, None
            try:
                rgba, bar = sv.label_colors()
            finally:
                sv.focus_label = focus
        if bar is None:  # the colour legend of a confidence or distance map
            w.viewport.hide_scalar_bar(render=False)
        else:
            w.viewport.show_scalar_bar(*bar, render=False)
        w.viewport.update_colors(RESULT_KEY, rgba, None)

    def _on_document_changed(self, key: str, what: str) -> None:
        if key == "atlas":
            self.run_panel.set_editor_atlas_available(True)
        if key == "atlas" and what == "saved":
            self._follow_saved_atlas()
        if key in ("atlas", "patient") and what == "loaded":
            doc = self.window.documents.get(key)
            path = getattr(doc, "path", None)
            if key == "atlas":
                self._editor_atlas_file = path
            if path is not None and Path(path).exists():  # File ▸ Open also picks the input
                if key == "atlas":
                    if doc.mesh.has_labels:
                        self.controller.set_atlas_path(path)
                        with QtCore.QSignalBlocker(self.run_panel.editor_atlas):
                            self.run_panel.editor_atlas.setChecked(False)
                        self.run_panel.atlas_row.setEnabled(True)
                elif doc.scan is not None:
                    self.controller.set_patient_scan(path, doc.mesh, doc.scan)
                else:
                    self.controller.set_patient_path(path)
                self.run_panel.sync_from_controller()
                if key == "patient" and doc.scan is not None:
                    QtCore.QTimer.singleShot(0, self.scan_opened)  # after the window's open_file
        if key != RESULT_KEY or self.window.documents.get(key) is not self.controller.document:
            return
        if what in ("labels", "table", "committed"):
            self._reeval_pending = self._reeval_pending or what != "labels"
            self._refresh_timer.start()  # coalesce a brush stroke's many updates

    def _refresh_after_edit(self) -> None:
        if self.controller.truth is not None:
            self.controller.reevaluate()  # emits evaluation_changed -> panels refresh
        else:
            self.review_panel.refresh()
            self.stage_viewer.update_label_colors()
        if self.stage_viewer.color_mode != "labels":
            self._color_result_view()
        self._reeval_pending = False

    def refresh_now(self) -> None:
        """Apply pending edit refreshes immediately (tests, screenshots)."""
        if self._refresh_timer.isActive():
            self._refresh_timer.stop()
            self._refresh_after_edit()

    def eventFilter(self, obj, ev) -> bool:  # noqa: N802 - overrides Qt's method
        """On the window's close: let it decide, then stop the run and close our viewports."""
        if obj is self.window and ev.type() == QtCore.QEvent.Type.Close and not self._closed:
            self.window.closeEvent(ev)
            if ev.isAccepted():
                self.close()
            return True
        return False

    _closed = False

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.controller.cancel()
        self.controller.wait(30000)
        self.exports.wait(60000)  # an export being written is finished, not cut off
        self.stage_viewer.close_views()


def _within_memory(write, what: str, path):
    """``write`` with a MemoryError said as an AtlassegError about the export of ``what``."""

    def guarded():
        try:
            return write()
        except MemoryError:
            raise AtlassegError(f"{path}: not enough memory to write the {what}") from None

    return guarded


def install(window) -> SegmentWorkflow:
    """Add the segmentation workflow to ``window`` (once); returns it as ``window.segment``."""
    existing = getattr(window, "segment", None)
    if isinstance(existing, SegmentWorkflow):
        return existing
    wf = SegmentWorkflow(window)
    window.segment = wf
    window.installEventFilter(wf)
    return wf

"""The segmentation workflow's logic: inputs, parameters, the run, the result, the truth.

:class:`SegmentController` has no widgets. It reads the inputs and runs
``core.runs.pipeline.iter_segment`` on a worker thread (:mod:`app.segment.worker`), keeps the
last *successful* result (a failed or cancelled run leaves it untouched), turns it into an
editable :class:`app.model.document.Document` and compares it with a ground truth. The panels
and the window wiring only call it and listen to its signals.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from PySide6 import QtCore

from atlasseg.app.model import export, review
from atlasseg.app.model.document import Document
from atlasseg.app.model.frames import StageFrames
from atlasseg.app.model.run_state import (
    DEFAULT_ATLAS,
    DEFAULT_PATIENT,
    STAGE_WEIGHTS,
    Run,
    _run_generator,
    _run_multi_generator,
    _with_document,
    overall_fraction,
)
from atlasseg.app.segment.worker import GeneratorWorker, ThreadRunner
from atlasseg.core.errors import AtlassegError
from atlasseg.core.io import read_mesh
from atlasseg.core.mesh import LabelledMesh
from atlasseg.core.progress import Progress
from atlasseg.core.runs.evaluate import Evaluation
from atlasseg.core.runs.params import SegmentParams

__all__ = ["DEFAULT_ATLAS", "DEFAULT_PATIENT", "STAGE_WEIGHTS", "Run", "SegmentController", "overall_fraction"]


class SegmentController(QtCore.QObject):
    """Inputs → worker run → result document → review.

    Signals
    -------
    running_changed(bool)
    progress(float overall, str stage, str message)
    stage_reached(str)          a stage of the current run has finished
    stage_result(StageResult)   the same, with the stage's record (drawn at once)
    stage_frames(StageFrames)   what the stage views draw, prepared on the worker: the
                                inputs' (stage "inputs", before the first stage), then each
                                stage's, emitted just before its ``stage_result``
    run_finished()              a run succeeded: ``run`` and ``document`` are new
    run_failed(str)             one-line reason; the previous result is kept
    run_cancelled()             the previous result is kept
    evaluation_changed()        a ground truth was loaded / cleared or re-compared
    """

    running_changed = QtCore.Signal(bool)
    progress = QtCore.Signal(float, str, str)
    stage_reached = QtCore.Signal(str)
    stage_result = QtCore.Signal(object)  # the StageResult itself (progressive stage views)
    stage_frames = QtCore.Signal(object)  # app.model.frames.StageFrames
    run_finished = QtCore.Signal()
    run_failed = QtCore.Signal(str)
    run_cancelled = QtCore.Signal()
    evaluation_changed = QtCore.Signal()

    def __init__(self, parent: QtCore.QObject | None = None) -> None:
        super().__init__(parent)
        self.atlas_path: Path = DEFAULT_ATLAS
        self.patient_path: Path = DEFAULT_PATIENT
        #: when set, a callable returning the atlas to use instead of ``atlas_path``
        #: (the atlas open in the editor, with its unsaved edits)
        self.atlas_provider: Callable[[], LabelledMesh | None] | None = None
        self.use_editor_atlas = False
        #: more atlases (paths) for a fused run (core.fusion); empty: one atlas
        self.extra_atlases: list[Path] = []
        #: the patient mesh when it is not a file to read (a scan's bone surface) and its scan
        self.patient_mesh: LabelledMesh | None = None
        self.patient_scan = None
        #: a callable returning the editor's atlas landmarks (a LandmarkSet) or None
        self.landmarks_provider: Callable[[], Any] | None = None
        self.landmark_truth = None  # LandmarkSet
        self.landmark_errors = None  # core.landmarks.LandmarkErrors
        self.params = SegmentParams()
        self.run: Run | None = None
        self.document: Document | None = None
        self.truth: LabelledMesh | None = None
        self.truth_path: Path | None = None
        self.evaluation: Evaluation | None = None
        self.uncertain_threshold = 0.3
        self.last_error: str | None = None
        self.runner = ThreadRunner(self)
        self._pending_stages: list[str] = []
        self._worker: GeneratorWorker | None = None

    # -- inputs -----------------------------------------------------------------------------
    def set_atlas_path(self, path: str | Path) -> None:
        self.atlas_path = Path(path)
        self.use_editor_atlas = False

    def set_patient_path(self, path: str | Path) -> None:
        self.patient_path = Path(path)
        self.patient_mesh = self.patient_scan = None

    def set_patient_scan(self, path: str | Path, mesh: LabelledMesh, scan) -> None:
        """A scan as the patient: its bone surface ``mesh`` and ``scan`` = (Volume, BoneSurface)."""
        self.patient_path = Path(path)
        self.patient_mesh, self.patient_scan = mesh, scan

    def patient_input(self) -> LabelledMesh:
        """The patient surface (read from ``patient_path`` unless it is a scan's surface)."""
        return self.patient_mesh if self.patient_mesh is not None else read_mesh(self.patient_path)

    def patient_display_name(self) -> str:
        """The patient as a run names it: its file's name; for a scan read from a DICOM series
        of several files, the series folder's name (not the one slice or DICOMDIR opened)."""
        path = Path(self.patient_path)
        files = self.patient_scan[0].dicom_files if self.patient_scan is not None else ()
        if len(files) > 1 and not path.is_dir():
            return Path(files[0]).parent.name if path.name.lower() != "dicomdir" else path.parent.name
        return path.name

    def atlas_paths(self) -> list:
        """Every atlas of the run: the main one, then :attr:`extra_atlases`."""
        return [self.atlas_source()[0]] + [Path(p) for p in self.extra_atlases]

    def set_params(self, params: SegmentParams) -> None:
        self.params = params

    def atlas_source(self):
        if self.use_editor_atlas and self.atlas_provider is not None:
            mesh = self.atlas_provider()
            if mesh is not None:
                return mesh, "editor atlas"
        return self.atlas_path, Path(self.atlas_path).name

    # -- running ----------------------------------------------------------------------------
    @property
    def running(self) -> bool:
        return self.runner.running

    def start(self) -> bool:
        """Start a run on the worker thread; False (and ``run_failed``) if it cannot start."""
        if self.running:
            return False
        try:
            atlas_src, atlas_name = self.atlas_source()
            patient_src = Path(self.patient_path)
            sources = [atlas_src] + [Path(p) for p in self.extra_atlases]
            for src in sources:
                if not isinstance(src, LabelledMesh) and not Path(src).exists():
                    raise AtlassegError(f"{src}: no such atlas file")
            if self.patient_mesh is None and not patient_src.exists():
                raise AtlassegError(f"{patient_src}: no such patient file")
            landmarks = self.landmarks_provider() if self.landmarks_provider is not None else None
        except AtlassegError as exc:
            self._fail(str(exc))
            return False
        params = self.params
        self._pending_stages = []
        patient_in = self.patient_mesh if self.patient_mesh is not None else patient_src
        self._scan = self.patient_scan
        patient_name = self.patient_display_name()
        doc_name = f"{Path(patient_name).stem if patient_name == patient_src.name else patient_name} (segmented)"
        if len(sources) > 1:
            self._names = (f"{len(sources)} atlases (fused)", patient_name)
            self._atlas_names = tuple(Path(s).name if not isinstance(s, LabelledMesh) else atlas_name for s in sources)

            def make():
                return _with_document(_run_multi_generator(sources, patient_in, params), doc_name)
        else:
            self._names = (atlas_name, patient_name)
            self._atlas_names = (atlas_name,)

            def make():
                return _with_document(_run_generator(atlas_src, patient_in, params, landmarks), doc_name)

        def connect(worker: GeneratorWorker) -> None:
            worker.progress.connect(self._on_progress)
            worker.stage.connect(self._on_stage)
            worker.finished.connect(self._on_finished)
            worker.failed.connect(self._on_failed)
            worker.cancelled.connect(self._on_cancelled)
            worker.done.connect(self._on_done)

        self._worker = self.runner.start(make, connect)
        self.running_changed.emit(True)
        self.progress.emit(0.0, "input", "starting")
        return True

    def cancel(self) -> None:
        """Ask the run to stop at its next step; the previous result stays."""
        self.runner.cancel()

    def wait(self, ms: int = 60000) -> bool:
        return self.runner.wait(ms)

    @QtCore.Slot(object)
    def _on_progress(self, p: Progress) -> None:
        self.progress.emit(overall_fraction(p.stage, p.fraction), p.stage, p.message)

    @QtCore.Slot(object)
    def _on_stage(self, s) -> None:
        if isinstance(s, StageFrames):
            self.stage_frames.emit(s)
            if s.result is None:  # the inputs, read on the worker
                return
            s = s.result
        self._pending_stages.append(s.stage)
        self.stage_result.emit(s)
        self.progress.emit(overall_fraction(s.stage, 1.0), s.stage, f"{s.stage} done")
        self.stage_reached.emit(s.stage)

    @QtCore.Slot(object)
    def _on_finished(self, value: Any) -> None:
        atlas, patient, result, landmarks, *made = value
        self.run = Run(
            atlas,
            patient,
            result,
            *self._names,
            stages_seen=list(self._pending_stages),
            scan=self._scan,
            landmarks=landmarks,
            atlas_names=self._atlas_names,
        )
        self._reevaluate_landmarks()
        self.document = made[0] if made else Document(result.mesh, name=f"{Path(self._names[1]).stem} (segmented)")
        self.last_error = None
        self._reevaluate()
        self.run_finished.emit()

    def _fail(self, message: str) -> None:
        self.last_error = message
        self.run_failed.emit(message)

    @QtCore.Slot(str)
    def _on_failed(self, message: str) -> None:
        self._fail(message)

    @QtCore.Slot()
    def _on_cancelled(self) -> None:
        self.run_cancelled.emit()

    @QtCore.Slot()
    def _on_done(self) -> None:
        self._worker = None
        self.running_changed.emit(False)

    # -- the result -------------------------------------------------------------------------
    def result_mesh(self) -> LabelledMesh | None:
        """The (possibly corrected) labelled patient."""
        return self.document.to_mesh() if self.document is not None else None

    def stage_labels(self, stage: str) -> np.ndarray | None:
        if self.run is None or stage not in self.run.stages:
            return None
        if stage == "labels" and self.document is not None:
            return self.document.labels
        return self.run.stages[stage].patient_labels

    # -- ground truth -----------------------------------------------------------------------
    def load_truth(self, path: str | Path) -> Evaluation | None:
        """Read a labelled mesh of the patient; raises AtlassegError (truth unchanged)."""
        mesh = read_mesh(path, require_labels=True)
        self.truth, self.truth_path = mesh, Path(path)
        self._reevaluate()
        self.evaluation_changed.emit()
        return self.evaluation

    def set_truth(self, mesh: LabelledMesh | None) -> None:
        self.truth = mesh
        self.truth_path = None
        self._reevaluate()
        self.evaluation_changed.emit()

    def reevaluate(self) -> None:
        """Compare again (after corrections)."""
        self._reevaluate()
        self.evaluation_changed.emit()

    def _reevaluate(self) -> None:
        mesh = self.result_mesh()
        if self.truth is None or mesh is None:
            self.evaluation = None
            return
        try:
            self.evaluation = review.compare(mesh, self.truth)
        except AtlassegError as exc:
            self.evaluation = None
            self._fail(f"cannot compare with the ground truth: {exc}")

    # -- export -----------------------------------------------------------------------------
    def _need_result(self) -> LabelledMesh:
        mesh = self.result_mesh()
        if mesh is None:
            raise AtlassegError("no segmentation result yet: run the segmentation first")
        return mesh

    def save_result(self, path: str | Path) -> list[Path]:
        paths = export.save_result(self._need_result(), path, inputs=self.input_files())
        if self.document is not None:
            self.document.path = Path(path)
            self.document.name = Path(path).name
            self.document.history.mark_clean()
        return paths

    def export_stls(self, directory: str | Path, prefix: str = "") -> dict[int, Path]:
        return export.export_label_stls(self._need_result(), directory, prefix=prefix, inputs=self.input_files())

    def write_report(self, path: str | Path) -> Path:
        mesh = self._need_result()
        base = self.run.result.report() if self.run is not None else None
        extra = {}
        if self.run is not None:
            extra = {
                "atlas": self.run.atlas_name,
                "patient_file": self.run.patient_name,
                "corrected_vertices": int(np.count_nonzero(mesh.labels != self.run.result.mesh.labels)),
            }
        return export.write_report(path, mesh, base, self.evaluation, inputs=self.input_files(), **extra)

    def input_files(self) -> list[Path]:
        """The files the run reads (atlases, patient, ground truth): no export may land on them."""
        return [
            Path(p) for p in (self.atlas_path, *self.extra_atlases, self.patient_path, self.truth_path) if p is not None
        ]

    def series_folder(self) -> Path | None:
        """The folder of the DICOM series the last run's scan was read from, or None."""
        scan = self.run.scan if self.run is not None else None
        return Path(scan[0].dicom_files[0]).parent if scan is not None and scan[0].dicom_files else None

    def labelmap_job(self, path: str | Path) -> Callable[[], Path]:
        """Check a label map export to ``path`` now (``.seg.nrrd``, ``.nii.gz``, ``.nrrd``; raises
        AtlassegError without a scan patient, on a bad name or on an input); the function
        returned labels the scan's voxels by the (corrected) result as it is now and writes the
        file atomically: numpy and file I/O only, for a worker thread."""
        from atlasseg.core.runs.output_guard import check_outputs, inputs_of
        from atlasseg.core.runs.outputs import write_scan_labelmap
        from atlasseg.core.volumes.labelmap_files import labelmap_sidecar
        from atlasseg.core.volumes.reading import check_labelmap_output

        mesh = self._need_result()  # a copy of the labels: edits meanwhile do not reach it
        if self.run is None or self.run.scan is None:
            raise AtlassegError(
                "the patient of this result is not a scan: a label map needs a scan "
                "(File ▸ Open a .nii/.nrrd/.mha or a DICOM folder as the patient)"
            )
        check_labelmap_output(path)
        side = labelmap_sidecar(path)
        check_outputs(
            inputs_of(*self.input_files()),
            [("label map", path)] + ([("label map colour table", side)] if side else []),
        )
        scan = self.run.scan

        def write() -> Path:
            write_scan_labelmap(scan, mesh, path)
            return Path(path)

        return write

    def dicom_seg_job(self, path: str | Path) -> Callable[[], Path]:
        """Check a DICOM Segmentation export to ``path`` now (raises AtlassegError when the
        patient is not a scan read from DICOM, highdicom is missing, or ``path`` is an input or
        lies in the series' own folder); the function returned writes the labels of the result
        as it is now as a SEG that references the scan's source series
        (:func:`atlasseg.core.volumes.dicom_seg.write_dicom_seg`, atomic): for a worker thread."""
        from atlasseg.core.io import check_writable
        from atlasseg.core.runs.output_guard import check_outputs, inputs_of
        from atlasseg.core.runs.outputs import write_scan_labelmap
        from atlasseg.core.volumes.dicom_seg import check_dicom_seg_source, check_outside_series, require_highdicom

        mesh = self._need_result()
        series = self.series_folder()
        if series is None:
            raise AtlassegError(
                "a DICOM Segmentation needs a scan read from a DICOM series as the patient "
                "(File ▸ Open a CT scan…: a DICOM folder, DICOMDIR or .dcm file)"
            )
        scan = self.run.scan
        check_dicom_seg_source(scan[0])
        require_highdicom()
        check_writable(path)
        check_outside_series(path, series)
        check_outputs(inputs_of(*self.input_files()), [("DICOM Segmentation", path)])

        def write() -> Path:
            write_scan_labelmap(scan, mesh, None, dicom_seg=path)
            return Path(path)

        return write

    # -- landmarks ----------------------------------------------------------------------------
    def load_landmark_truth(self, path: str | Path):
        """Read the patient's true landmarks and compare (raises AtlassegError)."""
        from atlasseg.core.io.markups import read_landmarks

        self.landmark_truth = read_landmarks(path)
        self._reevaluate_landmarks()
        self.evaluation_changed.emit()
        return self.landmark_errors

    def _reevaluate_landmarks(self) -> None:
        from atlasseg.core.landmarks import evaluate_landmarks

        lm = self.run.landmarks if self.run is not None else None
        if lm is None or self.landmark_truth is None:
            self.landmark_errors = None
            return
        try:
            self.landmark_errors = evaluate_landmarks(lm.landmarks, self.landmark_truth)
        except AtlassegError as exc:  # a truth of other landmarks: no table, say why
            self.landmark_errors = None
            self.last_error = f"cannot compare the landmarks with the truth: {exc}"

    def atlas_from_result(self) -> Document:
        """A new editor document of the corrected result, to use as an atlas."""
        mesh = self._need_result()
        mesh = LabelledMesh(mesh.points, mesh.faces, mesh.labels, mesh.table)  # labels and table only
        return Document(mesh, name=f"atlas from {self.document.name if self.document else 'result'}")

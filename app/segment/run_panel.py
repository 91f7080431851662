"""The Segment panel: atlas and patient, the parameters, Run / Cancel and the progress bar."""

from __future__ import annotations

from pathlib import Path

from PySide6 import QtCore, QtWidgets

from atlasseg.app.segment.figures import plain_progress
from atlasseg.app.segment.params_panel import ParamsPanel
from atlasseg.core.errors import AtlassegError
from atlasseg.core.io import READ_FORMATS
from atlasseg.core.volumes.reading import VOLUME_FORMATS, is_volume_path

MESH_FILTER = "Meshes ({})".format(" ".join(f"*{s}" for s in READ_FORMATS))
PROGRESS_MS = 500  # the progress bar and status line change at most this often (a repaint outside
# the 3-D views' native window costs a few ms; inside one window with them it recomposed them all)
SCAN_FILTER = "Meshes and scans ({})".format(" ".join(f"*{s}" for s in READ_FORMATS + VOLUME_FORMATS))


class PathRow(QtWidgets.QWidget):
    """A file path with a Browse button; ``path_chosen(str)`` on a change."""

    path_chosen = QtCore.Signal(str)

    def __init__(self, path: str, title: str, parent=None, *, file_filter: str = MESH_FILTER) -> None:
        super().__init__(parent)
        self.title = title
        self.file_filter = file_filter
        self.edit = QtWidgets.QLineEdit(str(path))
        self.edit.editingFinished.connect(lambda: self.path_chosen.emit(self.edit.text()))
        browse = QtWidgets.QPushButton("…")
        browse.setToolTip(f"Choose the {title}")
        browse.setFixedWidth(28)
        browse.clicked.connect(self.browse)
        lay = QtWidgets.QHBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.addWidget(self.edit, 1)
        lay.addWidget(browse)

    def set_path(self, path) -> None:
        with QtCore.QSignalBlocker(self.edit):
            self.edit.setText(str(path))

    def browse(self) -> None:
        start = str(Path(self.edit.text()).parent)
        path, _ = QtWidgets.QFileDialog.getOpenFileName(
            self, f"Choose the {self.title}", start, f"{self.file_filter};;All files (*)"
        )
        if path:
            self.set_path(path)
            self.path_chosen.emit(path)


class LazyProgressBar(QtWidgets.QProgressBar):
    """A progress bar whose new value is painted with the next repaint of the window.

    ``QProgressBar.setValue`` repaints at once; had the GL views no native window of their
    own (``app.main_window``), that would recompose them on the GUI thread (tens of ms with
    software GL) for every new value.
    Here the value is kept and the bar only asks for an update, so it is painted together
    with whatever else changed in that turn of the event loop.
    """

    def __init__(self, parent: QtWidgets.QWidget | None = None) -> None:
        super().__init__(parent)
        self._value = 0

    def setValue(self, value: int) -> None:  # noqa: N802 - Qt API
        value = min(max(int(value), self.minimum()), self.maximum())
        if value != self._value:
            self._value = value
            self.update()

    def value(self) -> int:
        return self._value

    def text(self) -> str:
        span = self.maximum() - self.minimum()
        pct = round(100 * (self._value - self.minimum()) / span) if span > 0 else 0
        return self.format().replace("%p", str(pct)).replace("%v", str(self._value)).replace("%m", str(span))

    def paintEvent(self, _event) -> None:  # noqa: N802 - Qt API
        opt = QtWidgets.QStyleOptionProgressBar()
        self.initStyleOption(opt)
        opt.progress = self._value
        opt.text = self.text()
        painter = QtWidgets.QStylePainter(self)
        painter.drawControl(QtWidgets.QStyle.ControlElement.CE_ProgressBar, opt)
        painter.end()


class RunPanel(QtWidgets.QWidget):
    """Inputs, parameters and the run controls of a :class:`SegmentController`."""

    def __init__(self, controller, parent=None) -> None:
        super().__init__(parent)
        self.controller = controller
        self.atlas_row = PathRow(controller.atlas_path, "atlas")
        self.atlas_row.setToolTip("A labelled atlas mesh (default: the bundled skull atlas)")
        self.atlas_row.path_chosen.connect(self._atlas_chosen)
        self.editor_atlas = QtWidgets.QCheckBox("use the atlas open in the editor")
        self.editor_atlas.setToolTip("Segment with the editor's atlas, including unsaved edits")
        self.editor_atlas.toggled.connect(self._editor_atlas_toggled)
        self.more_atlases = QtWidgets.QListWidget()
        self.more_atlases.setObjectName("more_atlases")
        self.more_atlases.setToolTip(
            "More atlases: with several, each is registered on its own and the "
            "labels are voted per vertex, the landmarks fused (multi-atlas)"
        )
        self.more_atlases.setMaximumHeight(80)
        self.add_atlas_button = QtWidgets.QPushButton("Add atlas…")
        self.add_atlas_button.setToolTip("Add an atlas: several atlases are fused")
        self.add_atlas_button.clicked.connect(self.choose_more_atlases)
        self.remove_atlas_button = QtWidgets.QPushButton("Remove")
        self.remove_atlas_button.setToolTip("Remove the selected extra atlas")
        self.remove_atlas_button.clicked.connect(self.remove_selected_atlas)
        more = QtWidgets.QWidget()
        more_lay = QtWidgets.QVBoxLayout(more)
        more_lay.setContentsMargins(0, 0, 0, 0)
        more_lay.addWidget(self.more_atlases)
        more_buttons = QtWidgets.QHBoxLayout()
        more_buttons.addWidget(self.add_atlas_button)
        more_buttons.addWidget(self.remove_atlas_button)
        more_lay.addLayout(more_buttons)
        self.fusion_note = QtWidgets.QLabel("")
        self.fusion_note.setWordWrap(True)
        more_lay.addWidget(self.fusion_note)
        self.patient_row = PathRow(controller.patient_path, "patient", file_filter=SCAN_FILTER)
        self.patient_row.setToolTip(
            "The patient surface mesh, or a scan (.nii/.nrrd/.mha or a DICOM folder: "
            "its bone surface) (default: the bundled sample patient)"
        )
        self.patient_row.path_chosen.connect(self._patient_chosen)

        self.params_panel = ParamsPanel(controller.params)
        self.params_panel.params_changed.connect(controller.set_params)
        self.params_panel.params_changed.connect(self._mirror_preset)

        self.run_button = QtWidgets.QPushButton("Run")
        self.run_button.setToolTip("Segment the patient with the atlas (F5)")
        self.run_button.clicked.connect(self.run)
        self.cancel_button = QtWidgets.QPushButton("Cancel")
        self.cancel_button.setToolTip("Stop the run at its next step; the previous result stays (Shift+F5)")
        self.cancel_button.setEnabled(False)
        self.cancel_button.clicked.connect(controller.cancel)
        self.progress = LazyProgressBar()
        self.progress.setRange(0, 1000)
        # the bar repaints lazily, with whatever else changes in that turn of the event loop
        # (LazyProgressBar), and the latest value is applied at most every PROGRESS_MS
        self._progress_latest: tuple | None = None
        self._progress_timer = QtCore.QTimer(self)
        self._progress_timer.setSingleShot(True)
        self._progress_timer.setInterval(PROGRESS_MS)
        self._progress_timer.timeout.connect(self._apply_progress)
        self.progress.setValue(0)
        self.progress.setTextVisible(True)
        self.progress.setFormat("idle")
        self.progress.setToolTip("Progress of the run (input, rigid, elastic, labels)")
        self.advanced = QtWidgets.QToolButton()
        self.advanced.setObjectName("advanced_toggle")
        self.advanced.setText("Advanced parameters")
        self.advanced.setCheckable(True)
        self.advanced.setToolButtonStyle(QtCore.Qt.ToolButtonStyle.ToolButtonTextBesideIcon)
        self.advanced.setArrowType(QtCore.Qt.ArrowType.RightArrow)
        self.advanced.setToolTip("Show every parameter of the run (the defaults suit most skulls)")
        self.advanced.toggled.connect(self.set_advanced)
        self.preset = QtWidgets.QComboBox()
        from atlasseg.core.runs.params import PRESETS

        self.preset.addItems(list(PRESETS))
        self.preset.setToolTip("default: atlasseg's choice; paper: the paper's settings; fast: a quick look")
        self.preset.currentTextChanged.connect(self._preset)
        self.status = QtWidgets.QLabel("")
        self.status.setWordWrap(True)

        form = QtWidgets.QFormLayout()
        form.addRow("atlas", self.atlas_row)
        form.addRow("", self.editor_atlas)
        form.addRow("more atlases", more)
        form.addRow("patient", self.patient_row)
        form.addRow("preset", self.preset)
        buttons = QtWidgets.QHBoxLayout()
        buttons.addWidget(self.run_button, 1)
        buttons.addWidget(self.cancel_button)
        lay = QtWidgets.QVBoxLayout(self)
        lay.addLayout(form)
        lay.addLayout(buttons)
        lay.addWidget(self.progress)
        lay.addWidget(self.status)
        lay.addWidget(self.advanced)
        lay.addWidget(self.params_panel, 1)
        self.stretch = QtWidgets.QWidget()
        lay.addWidget(self.stretch, 1)
        self.set_advanced(False)
        self.set_more_atlases(controller.extra_atlases)

        controller.running_changed.connect(self._running)
        controller.progress.connect(self._progress)
        controller.run_finished.connect(self._finished)
        controller.run_failed.connect(self._failed)
        controller.run_cancelled.connect(self._cancelled)

    def add_info(self, widget: QtWidgets.QWidget) -> None:
        """The run's figures (ICP, TPS, uncertain vertices, times), under the progress bar."""
        widget.setToolTip("The last run's figures: hover over a figure's name for what it means")
        widget.setMinimumHeight(120)
        self.layout().insertWidget(self.layout().indexOf(self.advanced), widget, 2)
        self.info_widget = widget

    def set_advanced(self, on: bool) -> None:
        """Fold the full parameter form away (off) or show it (on)."""
        with QtCore.QSignalBlocker(self.advanced):
            self.advanced.setChecked(on)
        self.advanced.setArrowType(QtCore.Qt.ArrowType.DownArrow if on else QtCore.Qt.ArrowType.RightArrow)
        self.params_panel.setVisible(on)
        info = getattr(self, "info_widget", None)
        self.stretch.setVisible(not on and info is None)
        if info is not None:  # the parameters get the room when they are open
            info.setMaximumHeight(150 if on else 16777215)

    def _mirror_preset(self, params) -> None:
        name = getattr(params, "preset", None)
        if isinstance(name, str) and self.preset.findText(name) >= 0:
            with QtCore.QSignalBlocker(self.preset):
                self.preset.setCurrentText(name)

    def _preset(self, name: str) -> None:
        ed = self.params_panel.editors.get("preset")
        if ed is not None and ed.value() != name:
            ed.set_value(name)
            self.params_panel._preset_chosen()

    # -- several atlases --------------------------------------------------------------------
    def set_more_atlases(self, paths) -> None:
        """The extra atlases (paths) of a fused run; none: a single-atlas run."""
        self.controller.extra_atlases = [Path(p) for p in paths]
        self.more_atlases.clear()
        for p in self.controller.extra_atlases:
            self.more_atlases.addItem(str(p))
        self.remove_atlas_button.setEnabled(bool(self.controller.extra_atlases))
        n = 1 + len(self.controller.extra_atlases)
        self.fusion_note.setText(f"{n} atlases: labels voted per vertex, landmarks fused" if n > 1 else "")

    def add_atlas(self, path) -> None:
        self.set_more_atlases(self.controller.extra_atlases + [Path(path)])

    def remove_selected_atlas(self) -> None:
        row = self.more_atlases.currentRow()
        paths = list(self.controller.extra_atlases)
        if 0 <= row < len(paths):
            del paths[row]
            self.set_more_atlases(paths)

    def choose_more_atlases(self) -> None:
        start = str(Path(self.atlas_row.edit.text()).parent)
        paths, _ = QtWidgets.QFileDialog.getOpenFileNames(self, "Add atlases", start, f"{MESH_FILTER};;All files (*)")
        if paths:
            self.set_more_atlases(self.controller.extra_atlases + [Path(p) for p in paths])

    #: a scan was chosen as the patient: the window opens it (threshold dialog) as the patient
    scan_chosen = QtCore.Signal(str)

    def _patient_chosen(self, path: str) -> None:
        if path and is_volume_path(path):
            self.scan_chosen.emit(path)
        else:
            self.controller.set_patient_path(path)

    def set_editor_atlas_available(self, available: bool) -> None:
        self.editor_atlas.setEnabled(available)
        if not available and self.editor_atlas.isChecked():
            self.editor_atlas.setChecked(False)

    def _atlas_chosen(self, path: str) -> None:
        self.controller.set_atlas_path(path)
        with QtCore.QSignalBlocker(self.editor_atlas):
            self.editor_atlas.setChecked(False)

    def _editor_atlas_toggled(self, on: bool) -> None:
        self.controller.use_editor_atlas = on
        self.atlas_row.setEnabled(not on)

    def sync_from_controller(self) -> None:
        self.atlas_row.set_path(self.controller.atlas_path)
        self.patient_row.set_path(self.controller.patient_path)

    #: called before a run starts; False stops it (the workflow asks about unsaved corrections)
    confirm_start = staticmethod(lambda: True)

    def run(self) -> None:
        if self.controller.running or not self.confirm_start():
            return
        try:
            self.controller.set_params(self.params_panel.params())
        except AtlassegError as exc:  # ConfigError from a bad editor value
            self.controller.run_failed.emit(str(exc))
            return
        self.controller.start()

    # -- controller -> view ---------------------------------------------------------------
    def _running(self, running: bool) -> None:
        self.run_button.setEnabled(not running)
        self.cancel_button.setEnabled(running)
        self.params_panel.setEnabled(not running)
        if running:
            self.status.setText("running…")

    def _progress(self, fraction: float, stage: str, message: str) -> None:
        self._progress_latest = (fraction, stage, message)
        if not self._progress_timer.isActive():  # at once, then at most every PROGRESS_MS
            self._apply_progress()
            self._progress_timer.start()

    def _apply_progress(self) -> None:
        if self._progress_latest is None:
            return
        fraction, stage, message = self._progress_latest
        self._progress_latest = None
        self.progress.setFormat(f"{stage}: %p%")
        self.progress.setValue(round(1000 * fraction))
        if message:
            self.status.setText(f"{stage}: {plain_progress(message)}")

    def flush_progress(self) -> None:
        """Apply the latest progress now (the run ended)."""
        self._progress_timer.stop()
        self._apply_progress()

    def _finished(self) -> None:
        self.flush_progress()
        run = self.controller.run
        self.progress.setValue(1000)
        self.progress.setFormat("done")
        t = run.result.timings.get("total", 0.0) if run else 0.0
        self.status.setText(f"segmented {run.patient_name} with {run.atlas_name} in {t:.1f} s" if run else "")

    def _failed(self, message: str) -> None:
        self.flush_progress()
        self.progress.setValue(0)
        self.progress.setFormat("failed")
        self.status.setText(
            f"<span style='color:#d04040'>failed: {message}</span>"
            + (" — the previous result is kept" if self.controller.run else "")
        )

    def _cancelled(self) -> None:
        self.flush_progress()
        self.progress.setValue(0)
        self.progress.setFormat("cancelled")
        self.status.setText("cancelled" + (" — the previous result is kept" if self.controller.run else ""))

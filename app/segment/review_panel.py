"""The review panel: colour mode, uncertain threshold, per-label table, ground-truth comparison.

Thin: it mirrors the controller (``run``, ``document``, ``evaluation``) and emits what the user
asked for; the stage viewer draws it. Rows are refreshed with signals blocked.
"""

from __future__ import annotations

from PySide6 import QtCore, QtGui, QtWidgets

from atlasseg.app.model import review
from atlasseg.app.panels.label_table import ShortNameDelegate

COLUMNS = ["", "Id", "Name", "Vertices", "Area", "Dice"]
COLUMN_TIPS = [
    "Colour",
    "Label id",
    "Label name (click: focus on it)",
    "Vertices with this label",
    "Surface area, in the mesh's units squared",
    "Dice overlap with the ground truth",
]


def swatch(color, size: int = 12) -> QtGui.QIcon:
    pix = QtGui.QPixmap(size, size)
    pix.fill(QtGui.QColor(*color))
    return QtGui.QIcon(pix)


class ReviewPanel(QtWidgets.QWidget):
    """Review a result: colour modes, the label table and the comparison with a truth."""

    mode_changed = QtCore.Signal(str)
    focus_requested = QtCore.Signal(int)  # label id, or -1 to clear
    threshold_changed = QtCore.Signal(float)
    load_truth_requested = QtCore.Signal()
    clear_truth_requested = QtCore.Signal()
    stages_requested = QtCore.Signal()

    def __init__(self, controller, parent=None) -> None:
        super().__init__(parent)
        self.controller = controller
        self.rows: list[review.LabelRow] = []

        self.mode = QtWidgets.QComboBox()
        for m in review.COLOR_MODES:
            self.mode.addItem(review.MODE_TITLES[m], m)
        self.mode.setToolTip("How the Labels stage colours the patient")
        self.mode.currentIndexChanged.connect(lambda _i: self.mode_changed.emit(self.mode.currentData()))
        self.threshold = QtWidgets.QDoubleSpinBox()
        self.threshold.setRange(0.0, 1.0)
        self.threshold.setSingleStep(0.05)
        self.threshold.setDecimals(2)
        self.threshold.setValue(controller.uncertain_threshold)
        self.threshold.setToolTip("Vertices whose label confidence is below this are uncertain")
        self.threshold.valueChanged.connect(self._threshold)
        self.uncertain_label = QtWidgets.QLabel("")

        form = QtWidgets.QFormLayout()
        form.addRow("colour by", self.mode)
        row = QtWidgets.QHBoxLayout()
        row.addWidget(self.threshold)
        row.addWidget(self.uncertain_label, 1)
        form.addRow("uncertain below", row)

        self.table = QtWidgets.QTableWidget(0, len(COLUMNS))
        self.table.setHorizontalHeaderLabels(COLUMNS)
        self.table.verticalHeader().setVisible(False)
        self.table.setEditTriggers(QtWidgets.QAbstractItemView.EditTrigger.NoEditTriggers)
        self.table.setSelectionBehavior(QtWidgets.QAbstractItemView.SelectionBehavior.SelectRows)
        self.table.setSelectionMode(QtWidgets.QAbstractItemView.SelectionMode.SingleSelection)
        for c, tip in enumerate(COLUMN_TIPS):
            self.table.horizontalHeaderItem(c).setToolTip(tip)
        self.table.setToolTip("Click a label to focus on it")
        hdr = self.table.horizontalHeader()
        # names never cut: each column fits its content (short names, "R temporal"; the full
        # name in the tooltip), the table scrolls sideways in a narrow dock
        for c in range(len(COLUMNS)):
            hdr.setSectionResizeMode(c, QtWidgets.QHeaderView.ResizeMode.ResizeToContents)
        hdr.setStretchLastSection(True)
        self.table.setItemDelegateForColumn(2, ShortNameDelegate(self.table))
        self.table.setHorizontalScrollMode(QtWidgets.QAbstractItemView.ScrollMode.ScrollPerPixel)
        self.table.cellClicked.connect(self._clicked)
        self.clear_focus = QtWidgets.QPushButton("Show all")
        self.clear_focus.setToolTip("Clear the label focus")
        self.clear_focus.clicked.connect(self._clear_focus)

        self.truth_label = QtWidgets.QLabel("no ground truth")
        self.truth_label.setWordWrap(True)
        self.load_truth = QtWidgets.QPushButton("Load ground truth…")
        self.load_truth.setToolTip("A labelled mesh of the same patient: accuracy, per-label Dice, wrong vertices")
        self.load_truth.clicked.connect(self.load_truth_requested)
        self.clear_truth = QtWidgets.QPushButton("Clear")
        self.clear_truth.setToolTip("Forget the ground truth")
        self.clear_truth.clicked.connect(self.clear_truth_requested)
        truth_row = QtWidgets.QHBoxLayout()
        truth_row.addWidget(self.load_truth)
        truth_row.addWidget(self.clear_truth)

        self.stages_button = QtWidgets.QPushButton("Stages…")
        self.stages_button.setToolTip("The run's stages: input, rigid, elastic, labels (Alt+1 … Alt+4)")
        self.stages_button.clicked.connect(self.stages_requested)
        focus_row = QtWidgets.QHBoxLayout()
        focus_row.addWidget(self.clear_focus)
        focus_row.addWidget(self.stages_button)
        self.hint = QtWidgets.QLabel(
            "Correct the result in the 3-D view with the paint tools (B, F, E); every edit can be undone (Ctrl+Z)."
        )
        self.hint.setWordWrap(True)
        self.export_row = QtWidgets.QGridLayout()

        lay = QtWidgets.QVBoxLayout(self)
        lay.addLayout(form)
        lay.addWidget(self.table, 1)
        lay.addLayout(focus_row)
        lay.addWidget(self.truth_label)
        lay.addLayout(truth_row)
        lay.addWidget(self.hint)
        lay.addLayout(self.export_row)
        self.refresh()

    def add_result_buttons(self, actions) -> None:
        """Buttons for the result actions (save, export, report, use as atlas)."""
        for i, act in enumerate(actions):
            b = QtWidgets.QToolButton()
            b.setDefaultAction(act)
            b.setToolButtonStyle(QtCore.Qt.ToolButtonStyle.ToolButtonTextOnly)
            b.setSizePolicy(QtWidgets.QSizePolicy.Policy.Expanding, QtWidgets.QSizePolicy.Policy.Fixed)
            b.setToolTip(act.statusTip())
            self.export_row.addWidget(b, i // 2, i % 2)

    # -- controller -> view ---------------------------------------------------------------
    def refresh(self) -> None:
        ctl = self.controller
        doc, run, ev = ctl.document, ctl.run, ctl.evaluation
        enabled = doc is not None and run is not None
        for w in (self.mode, self.threshold, self.table, self.clear_focus, self.load_truth):
            w.setEnabled(enabled)
        self.clear_truth.setEnabled(ctl.truth is not None)
        if not enabled:
            self.rows = []
            self.table.setRowCount(0)
            self.uncertain_label.setText("")
            self.truth_label.setText("no result yet")
            return
        units = getattr(doc, "units", "units")
        self.table.horizontalHeaderItem(4).setText(f"Area {units}²")
        mesh = run.result.mesh.with_labels(doc.labels, doc.table)
        self.rows = review.label_rows(mesh, doc.labels, ev, areas=doc.vertex_areas)
        self.uncertain_label.setText(
            review.uncertain_text(run.result.mesh.point_data["confidence"], ctl.uncertain_threshold)
        )
        self.uncertain_label.setToolTip("Uncertain: " + review.UNCERTAIN_DEFINITION + "; the run info counts the same")
        with QtCore.QSignalBlocker(self.table):
            self.table.setRowCount(len(self.rows))
            for i, r in enumerate(self.rows):
                items = [
                    QtWidgets.QTableWidgetItem(swatch(r.color), ""),
                    _num(r.id),
                    QtWidgets.QTableWidgetItem(r.name),
                    _num(r.vertices),
                    _num(round(r.area, 4)),
                    _num(round(r.dice, 4)) if r.dice is not None else QtWidgets.QTableWidgetItem(""),
                ]
                items[2].setToolTip(f"{r.name} (click: focus on it)")
                for c, it in enumerate(items):
                    it.setData(QtCore.Qt.ItemDataRole.UserRole, r.id)
                    self.table.setItem(i, c, it)
        self.table.setColumnHidden(5, ev is None)
        self._offer_wrong(ev is not None)
        if ev is None:
            self.truth_label.setText("no ground truth" if ctl.truth is None else "ground truth does not match")
        else:
            name = ctl.truth_path.name if ctl.truth_path else "ground truth"
            self.truth_label.setText(
                f"vs. {name}: accuracy <b>{ev.accuracy:.2%}</b>, mean Dice "
                f"<b>{ev.mean_dice:.3f}</b>, {ev.n_wrong} wrong vertices"
            )

    def _offer_wrong(self, has_truth: bool) -> None:
        """'Wrong vertices' needs a ground truth: without one it is greyed (it showed the labels
        under its name), and chosen before the truth was cleared it goes back to the labels."""
        i = self.mode.findData("wrong")
        if i < 0:
            return
        self.mode.model().item(i).setEnabled(has_truth)
        tip = "" if has_truth else "needs a ground truth: Load ground truth…"
        self.mode.setItemData(i, tip, QtCore.Qt.ItemDataRole.ToolTipRole)
        if not has_truth and self.mode.currentIndex() == i:
            self.set_mode("labels")

    def set_mode(self, mode: str) -> None:
        i = self.mode.findData(mode)
        if i >= 0:
            self.mode.setCurrentIndex(i)

    def row_of(self, label_id: int) -> int:
        return next((i for i, r in enumerate(self.rows) if r.id == label_id), -1)

    # -- view -> controller ---------------------------------------------------------------
    def _clicked(self, row: int, _col: int) -> None:
        if 0 <= row < len(self.rows):
            self.focus_requested.emit(self.rows[row].id)

    def _clear_focus(self) -> None:
        self.table.clearSelection()
        self.focus_requested.emit(-1)

    def _threshold(self, value: float) -> None:
        self.controller.uncertain_threshold = float(value)
        self.threshold_changed.emit(float(value))
        self.refresh()


def _num(value) -> QtWidgets.QTableWidgetItem:
    it = QtWidgets.QTableWidgetItem()
    it.setData(QtCore.Qt.ItemDataRole.DisplayRole, value)
    it.setTextAlignment(QtCore.Qt.AlignmentFlag.AlignRight | QtCore.Qt.AlignmentFlag.AlignVCenter)
    return it

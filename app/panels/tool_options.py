"""Tool options: region-growing extent, brush radius, stop rules, visibility rules.

Lengths are in the open mesh's own units (``mm`` only when the file says so); the ranges and
steps follow the mesh's size (:meth:`ToolOptionsPanel.set_units`). Only the rows the current
tool uses are shown (:data:`TOOL_ROWS`); a tool without options says so.
"""

from __future__ import annotations

import numpy as np
from PySide6 import QtCore, QtWidgets

from atlasseg.app.tools import TOOL_TITLES, ToolSettings

#: the option rows each tool reads (app.tools.PaintTools): the others are hidden
_MASKS = ("creases", "front", "visible")  # the crease stop and the visibility rules
TOOL_ROWS: dict[str, tuple[str, ...]] = {
    "flood": ("mode", "n", "rings", "radius", "stop_labels", *_MASKS),
    "brush": ("brush", *_MASKS),
    "erase": ("brush", *_MASKS),
    "fill": _MASKS,
}


class _FieldsScroll(QtWidgets.QScrollArea):
    """Scrolls the fields when the dock is short, and asks for the height of all of them
    (a plain scroll area asks for less: the dock layout then gave the space to the label
    table above and cut the last fields at 1400 x 900)."""

    def sizeHint(self) -> QtCore.QSize:  # noqa: N802 - Qt API
        inner = self.widget()
        if inner is None:
            return super().sizeHint()
        frame = 2 * self.frameWidth()
        return QtCore.QSize(inner.sizeHint().width() + frame, inner.sizeHint().height() + frame)


class ToolOptionsPanel(QtWidgets.QWidget):
    """Edits a :class:`ToolSettings` in place; emits ``changed`` after every edit."""

    changed = QtCore.Signal()

    def __init__(self, settings: ToolSettings, parent=None) -> None:
        super().__init__(parent)
        self.settings = settings
        self.tool_label = QtWidgets.QLabel()
        self.mode = QtWidgets.QComboBox()
        self.mode.addItems(["N neighbours", "Rings", "Geodesic radius"])
        self.n = QtWidgets.QSpinBox()
        self.n.setRange(0, 1_000_000)
        self.n.setSuffix(" vertices")
        self.rings = QtWidgets.QSpinBox()
        self.rings.setRange(0, 1000)
        self.radius = QtWidgets.QDoubleSpinBox()
        self.radius.setRange(0.0, 500.0)
        self.radius.setSuffix(" mm")
        self.brush = QtWidgets.QDoubleSpinBox()
        self.brush.setRange(0.1, 100.0)
        self.brush.setSingleStep(0.5)
        self.brush.setSuffix(" mm")
        self.stop_labels = QtWidgets.QCheckBox("Stop at other labels")
        self.stop_creases = QtWidgets.QCheckBox("Stop at creases over")
        self.crease = QtWidgets.QDoubleSpinBox()
        self.crease.setRange(1.0, 179.0)
        self.crease.setSuffix("°")
        self.front = QtWidgets.QCheckBox("Front-facing vertices only")
        self.visible = QtWidgets.QCheckBox("Visible vertices only (depth test)")
        self.units = "mm"
        tips = {
            self.mode: "How far a flood grows from the clicked vertex (F: flood tool)",
            self.n: "Flood: the clicked vertex and this many nearest neighbours over the surface "
            "([ / ] smaller / larger)",
            self.rings: "Flood: this many rings of mesh neighbours around the clicked vertex",
            self.radius: "Flood: every vertex within this distance along the surface (geodesic)",
            self.brush: "Brush and eraser radius along the surface (B, E; [ / ] smaller / larger)",
            self.stop_labels: "A flood stays inside unlabelled vertices and its own label",
            self.stop_creases: "Never cross an edge whose faces bend by more than the angle",
            self.crease: "Crease angle between neighbouring faces",
            self.front: "Paint only vertices whose normal faces the camera",
            self.visible: "Paint only vertices not hidden behind other parts (z-buffer test)",
        }
        for w, tip in tips.items():
            w.setToolTip(tip)
        self.no_options = QtWidgets.QLabel("This tool has no options.")
        self.no_options.setWordWrap(True)
        # the fields scroll when the dock is short (a small window): the Labels dock above
        # keeps its rows
        inner = QtWidgets.QWidget()
        scroll = _FieldsScroll()
        scroll.setWidgetResizable(True)
        scroll.setFrameShape(QtWidgets.QFrame.Shape.NoFrame)
        scroll.setWidget(inner)
        # not expanding: a taller window gives its height to the label table above
        scroll.setSizePolicy(QtWidgets.QSizePolicy.Policy.Preferred, QtWidgets.QSizePolicy.Policy.Preferred)
        outer = QtWidgets.QVBoxLayout(self)
        outer.setContentsMargins(0, 0, 0, 0)
        outer.addWidget(scroll)
        self.form = form = QtWidgets.QFormLayout(inner)
        form.addRow(self.tool_label)
        form.addRow(self.no_options)
        form.addRow("Flood extent", self.mode)
        form.addRow("Neighbours N", self.n)
        form.addRow("Rings", self.rings)
        form.addRow("Radius", self.radius)
        form.addRow("Brush radius", self.brush)
        crease_row = QtWidgets.QHBoxLayout()
        crease_row.addWidget(self.stop_creases)
        crease_row.addWidget(self.crease)
        form.addRow(self.stop_labels)
        form.addRow(crease_row)
        form.addRow(self.front)
        form.addRow(self.visible)
        #: row name -> the widget or layout of that form row
        self._rows = {
            "mode": self.mode,
            "n": self.n,
            "rings": self.rings,
            "radius": self.radius,
            "brush": self.brush,
            "stop_labels": self.stop_labels,
            "creases": crease_row,
            "front": self.front,
            "visible": self.visible,
        }
        self.refresh()
        self.mode.currentIndexChanged.connect(self._edited)
        for w in (self.n, self.rings, self.radius, self.brush, self.crease):
            w.valueChanged.connect(self._edited)
        for w in (self.stop_labels, self.stop_creases, self.front, self.visible):
            w.toggled.connect(self._edited)

    def set_units(self, units: str, diagonal: float) -> None:
        """Show lengths in ``units``; ranges and steps scaled to a mesh of that ``diagonal``."""
        self.units = units
        decimals = max(0, min(6, 3 - int(np.floor(np.log10(max(diagonal, 1e-9) * 0.02)))))
        for w in (self.radius, self.brush):
            w.blockSignals(True)
            w.setSuffix(f" {units}")
            w.setDecimals(decimals)
            w.setSingleStep(float(f"{diagonal * 0.005:.1g}"))
            w.setRange(diagonal * 1e-4 if w is self.brush else 0.0, diagonal * 0.5)
            w.blockSignals(False)
        self.refresh()

    def refresh(self) -> None:
        """Mirror the settings into the widgets without feeding back."""
        s = self.settings
        widgets = (
            self.mode,
            self.n,
            self.rings,
            self.radius,
            self.brush,
            self.crease,
            self.stop_labels,
            self.stop_creases,
            self.front,
            self.visible,
        )
        for w in widgets:
            w.blockSignals(True)
        self.tool_label.setText(f"<b>{TOOL_TITLES.get(s.tool, s.tool)}</b>")
        self.mode.setCurrentIndex(("neighbours", "rings", "radius").index(s.grow_mode))
        self.n.setValue(s.n_neighbours)
        self.rings.setValue(s.rings)
        self.radius.setValue(s.radius_mm)
        self.brush.setValue(s.brush_radius_mm)
        self.crease.setValue(s.crease_angle_deg)
        self.stop_labels.setChecked(s.stop_at_labels)
        self.stop_creases.setChecked(s.stop_at_creases)
        self.front.setChecked(s.front_only)
        self.visible.setChecked(s.visible_only)
        for w in widgets:
            w.blockSignals(False)
        self._enable()
        shown = TOOL_ROWS.get(s.tool, ())
        for name, row in self._rows.items():
            self.form.setRowVisible(row, name in shown)
        self.form.setRowVisible(self.no_options, not shown)

    def _enable(self) -> None:
        m = self.settings.grow_mode
        self.n.setEnabled(m == "neighbours")
        self.rings.setEnabled(m == "rings")
        self.radius.setEnabled(m == "radius")
        self.crease.setEnabled(self.settings.stop_at_creases)

    def _edited(self, *_):
        s = self.settings
        s.grow_mode = ("neighbours", "rings", "radius")[self.mode.currentIndex()]
        s.n_neighbours = self.n.value()
        s.rings = self.rings.value()
        s.radius_mm = self.radius.value()
        s.brush_radius_mm = self.brush.value()
        s.crease_angle_deg = self.crease.value()
        s.stop_at_labels = self.stop_labels.isChecked()
        s.stop_at_creases = self.stop_creases.isChecked()
        s.front_only = self.front.isChecked()
        s.visible_only = self.visible.isChecked()
        self._enable()
        self.changed.emit()

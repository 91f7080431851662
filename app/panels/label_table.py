"""The label table panel: add, rename, recolour, delete, show/hide, lock, opacity, stats.

Thin: every edit is a :class:`app.model.document.Document` method (undoable); the widget only
mirrors the document, with signals blocked while it refreshes (no feedback loops).

Every column is in view in the default dock column (27 % of a 1400 px window): the name
column stretches to take what the other columns leave and elides a name that is still too
long ("L inferior nasal co…"), whose tooltip is always the full name; the other columns are
as wide as their contents (compact headers, an opacity box without arrows, areas of 100 and
more without decimals), so nothing scrolls sideways. Names are shown short
(:func:`short_label_name`: "R temporal" for "right temporal bone"). Editing a name edits the
full name.

Label 0: a segmentation result's table has the entry 0 "other" (not skull;
:attr:`atlasseg.core.mesh.LabelTable.other`). It is the first row, "other (not skull)", with
its counts, and can be shown, hidden, locked and faded like a bone, but it is no paint label
(it cannot be selected, renamed or deleted). An atlas's table has no such row: its label 0
is unpainted, counted in the summary line.
"""

from __future__ import annotations

import re
from pathlib import Path

from PySide6 import QtCore, QtGui, QtWidgets

from atlasseg.core.errors import AtlassegError

COL_COLOR, COL_NAME, COL_ID, COL_SHOW, COL_LOCK, COL_OPACITY, COL_COUNT, COL_AREA = range(8)
HEADERS = ["", "Name", "Id", "Show", "Lock", "Opacity", "Verts", "Area\nmm²"]  # "Verts": as Blender says
#: the columns whose header is an icon (the header's tooltip names it): checkboxes and a box
ICON_HEADERS = {COL_SHOW: "eye", COL_LOCK: "lock", COL_OPACITY: "opacity"}
#: the narrowest the stretching name column gets (px): a short name's first letters
MIN_NAME_WIDTH = 48
#: how the first row names label 0 of a result's table, and what its tooltip says
OTHER_SUFFIX = " (not skull)"
OTHER_TIP = (
    "Label 0, other: surface with no counterpart on the atlas (a head holder, the table, "
    "vertebrae, stray pieces). It is never a bone; its voxels stay 0 in the label map."
)


def area_text(area: float) -> str:
    """An area as the table shows it: one decimal below 100, none from 100 on."""
    return f"{area:.1f}" if area < 100 else f"{area:.0f}"


_SIDE = re.compile(r"\b(left|right)\s+", re.IGNORECASE)


def short_label_name(name: str) -> str:
    """The name as the tables show it: the side as L / R in front, without a trailing "bone"
    ("right temporal bone" -> "R temporal"; "frontal bone" -> "frontal"; others unchanged)."""
    side = ""
    m = _SIDE.search(name)
    if m:
        side = "L " if m.group(1).lower() == "left" else "R "
        name = name[: m.start()] + name[m.end() :]
    if name.lower().endswith(" bone") and len(name) > 5:
        name = name[:-5]
    return (side + name.strip()) or name


class ShortNameDelegate(QtWidgets.QStyledItemDelegate):
    """Shows a label name short (:func:`short_label_name`); the editor gets the full name."""

    def displayText(self, value, locale) -> str:  # noqa: N802 - Qt API
        return short_label_name(str(value))


def header_icon(kind: str, color: QtGui.QColor, size: int = 14) -> QtGui.QIcon:
    """A small line icon for a column header: ``"eye"`` (show), ``"lock"`` or ``"opacity"``."""
    pix = QtGui.QPixmap(size, size)
    pix.fill(QtCore.Qt.GlobalColor.transparent)
    p = QtGui.QPainter(pix)
    p.setRenderHint(QtGui.QPainter.RenderHint.Antialiasing)
    p.setPen(QtGui.QPen(color, 1.4))
    s = float(size)
    if kind == "eye":
        path = QtGui.QPainterPath()
        path.moveTo(1, s / 2)
        path.quadTo(s / 2, s * 0.05, s - 1, s / 2)
        path.quadTo(s / 2, s * 0.95, 1, s / 2)
        p.drawPath(path)
        p.setBrush(color)
        p.drawEllipse(QtCore.QPointF(s / 2, s / 2), s * 0.17, s * 0.17)
    elif kind == "lock":
        p.drawArc(QtCore.QRectF(s * 0.28, s * 0.08, s * 0.44, s * 0.6), 0, 180 * 16)
        p.drawLine(QtCore.QPointF(s * 0.28, s * 0.38), QtCore.QPointF(s * 0.28, s * 0.5))
        p.drawLine(QtCore.QPointF(s * 0.72, s * 0.38), QtCore.QPointF(s * 0.72, s * 0.5))
        p.setBrush(color)
        p.drawRect(QtCore.QRectF(s * 0.18, s * 0.5, s * 0.64, s * 0.44))
    else:  # opacity: a square, its left half filled
        p.drawRect(QtCore.QRectF(1.5, 1.5, s - 3, s - 3))
        p.setBrush(color)
        p.drawRect(QtCore.QRectF(1.5, 1.5, (s - 3) / 2, s - 3))
    p.end()
    return QtGui.QIcon(pix)


def swatch(color, size: int = 14) -> QtGui.QIcon:
    pix = QtGui.QPixmap(size, size)
    pix.fill(QtGui.QColor(*color))
    return QtGui.QIcon(pix)


#: the label table never shows fewer rows than this
MIN_ROWS = 5


class LabelTablePanel(QtWidgets.QWidget):
    """Shows the active document's label table; the selected row is the paint label."""

    current_label_changed = QtCore.Signal(int)
    view_changed = QtCore.Signal()  # hidden / locked / opacity changed
    about_to_change_many = QtCore.Signal(str)  # before a merge, split or delete (autosave)
    error = QtCore.Signal(str)
    #: ``propose(name, near) -> path`` a save dialog starts at (the window's, away from the resources)
    propose_path = None

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        self.doc = None
        self._current = 0
        self.table = QtWidgets.QTableWidget(0, len(HEADERS))
        self.table.setHorizontalHeaderLabels(HEADERS)
        ink = self.palette().color(QtGui.QPalette.ColorRole.WindowText)
        for col, kind in ICON_HEADERS.items():  # icons, not words: the dock column is narrow
            item = self.table.horizontalHeaderItem(col)
            item.setText("")
            item.setIcon(header_icon(kind, ink))
        self.table.verticalHeader().setVisible(False)
        self.table.setSelectionBehavior(QtWidgets.QAbstractItemView.SelectionBehavior.SelectRows)
        self.table.setSelectionMode(QtWidgets.QAbstractItemView.SelectionMode.ExtendedSelection)
        self.table.setEditTriggers(
            QtWidgets.QAbstractItemView.EditTrigger.DoubleClicked
            | QtWidgets.QAbstractItemView.EditTrigger.EditKeyPressed
        )
        hdr = self.table.horizontalHeader()
        # the name stretches (elided, full name in the tooltip); the rest as wide as their contents
        for c in range(len(HEADERS)):
            mode = QtWidgets.QHeaderView.ResizeMode
            hdr.setSectionResizeMode(c, mode.Stretch if c == COL_NAME else mode.ResizeToContents)
        hdr.setStretchLastSection(False)
        hdr.setMinimumSectionSize(16)
        # at least MIN_ROWS rows in view however short the window (a 900 x 600 window gave
        # the docks below the space and left one row): the tool options scroll instead
        rows = MIN_ROWS * self.table.verticalHeader().defaultSectionSize()
        self.table.setMinimumHeight(hdr.sizeHint().height() + rows + 2 * self.table.frameWidth())
        self.table.setTextElideMode(QtCore.Qt.TextElideMode.ElideRight)
        self.table.setWordWrap(False)
        self.table.setItemDelegateForColumn(COL_NAME, ShortNameDelegate(self.table))
        self.table.setHorizontalScrollMode(QtWidgets.QAbstractItemView.ScrollMode.ScrollPerPixel)
        self.table.setHorizontalScrollBarPolicy(QtCore.Qt.ScrollBarPolicy.ScrollBarAsNeeded)
        for col, tip in (
            (COL_COLOR, "Label colour (double-click to change)"),
            (COL_NAME, "Double-click to rename"),
            (COL_ID, "Label id, as saved in the mesh's label array"),
            (COL_SHOW, "Show: show or hide the label's vertices"),
            (COL_LOCK, "Lock: locked labels are never painted over"),
            (COL_OPACITY, "Opacity of the label's vertices (0-1)"),
            (COL_COUNT, "Verts: the vertices with this label"),
        ):
            self.table.horizontalHeaderItem(col).setToolTip(tip)
        self.table.setToolTip("The selected row is the label you paint with (1-9 pick the first nine)")
        self.table.itemChanged.connect(self._item_changed)
        self.table.itemSelectionChanged.connect(self._selection_changed)
        self.table.cellDoubleClicked.connect(self._double_clicked)

        def button(text, slot, tip=""):
            b = QtWidgets.QPushButton(text)
            b.setToolTip(tip)
            b.clicked.connect(slot)
            return b

        self.add_button = button("Add", self.add_label, "Add a new label")
        self.delete_button = button("Delete", self.delete_selected, "Delete the selected labels")
        self.color_button = button("Colour…", self.choose_color, "Recolour the current label")
        self.merge_button = button("Merge", self.merge_selected, "Merge the selected labels into a group")
        self.split_button = button("Split", self.split_current, "Split a merged group again")
        self.defaults_button = button("Skull bones", self.add_defaults, "Add the default skull-bone labels")
        self.import_button = button("Import…", self.import_table, "Import a Slicer colour table")
        self.export_button = button("Export…", self.export_table, "Export a Slicer colour table")
        grid = QtWidgets.QGridLayout()
        for i, b in enumerate(
            [
                self.add_button,
                self.delete_button,
                self.color_button,
                self.merge_button,
                self.split_button,
                self.defaults_button,
                self.import_button,
                self.export_button,
            ]
        ):
            grid.addWidget(b, i // 4, i % 4)
        self.summary = QtWidgets.QLabel("")
        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addWidget(self.table)
        lay.addLayout(grid)
        lay.addWidget(self.summary)
        self._stats_timer = QtCore.QTimer(self)
        self._stats_timer.setSingleShot(True)
        self._stats_timer.setInterval(150)
        self._stats_timer.timeout.connect(self.refresh_stats)
        self._refresh_buttons()

    # -- model binding --------------------------------------------------------------------
    def set_document(self, doc) -> None:
        self.doc = doc
        self._current = 0
        units = getattr(doc, "units", "mm") if doc is not None else "mm"
        self.table.horizontalHeaderItem(COL_AREA).setText(f"Area\n{units}²")  # two lines: narrower
        self.table.horizontalHeaderItem(COL_AREA).setToolTip(f"Surface area of each label, in {units}²")
        self.refresh()
        if doc is not None and len(doc.table):
            self.set_current_label(int(doc.table.ids[0]))

    def on_document_changed(self, what: str, _indices) -> None:
        if what in ("table", "saved"):
            self.refresh()
        elif what in ("labels", "committed"):
            if not self._stats_timer.isActive():
                self._stats_timer.start()

    @property
    def current_label(self) -> int:
        return self._current

    def set_current_label(self, label_id: int) -> None:
        if not self._is_bone(label_id):  # label 0 ("other" of a result) is no paint label
            return
        row = self._row_of(label_id)
        if row is None:
            return
        self.table.selectRow(row)
        self._set_current(label_id)

    def select_index(self, i: int) -> None:
        """Make the i-th label (0-based, table order) current (the 1-9 shortcuts)."""
        if self.doc is not None and 0 <= i < len(self.doc.table):
            self.set_current_label(int(self.doc.table.ids[i]))

    def _set_current(self, label_id: int) -> None:
        if label_id != self._current:
            self._current = label_id
            self.current_label_changed.emit(label_id)
        self._refresh_buttons()

    def _is_bone(self, label_id: int) -> bool:
        """Whether ``label_id`` is a paint label of the document (a bone: id > 0 in its table)."""
        return self.doc is not None and int(label_id) > 0 and int(label_id) in self.doc.table

    def _row_of(self, label_id: int):
        for r in range(self.table.rowCount()):
            it = self.table.item(r, COL_ID)
            if it is not None and int(it.text()) == int(label_id):
                return r
        return None

    def selected_ids(self) -> list[int]:
        """The selected bones' ids (never 0: the "other" row of a result is no paint label)."""
        rows = sorted({i.row() for i in self.table.selectedIndexes()})
        ids = [int(self.table.item(r, COL_ID).text()) for r in rows if self.table.item(r, COL_ID)]
        return [i for i in ids if i != 0]

    # -- refresh ----------------------------------------------------------------------------
    def refresh(self) -> None:
        doc = self.doc
        self.table.blockSignals(True)
        selected = set(self.selected_ids())
        self.table.setRowCount(0)
        if doc is None:
            self.table.blockSignals(False)
            self._refresh_buttons()
            return
        stats = doc.label_stats()
        rows = doc.table.entries  # a result's "other" (label 0) first, then the bones
        self.table.setRowCount(len(rows))
        for r, lab in enumerate(rows):
            self._fill_row(r, lab, stats.get(lab.id, (0, 0.0)))
        for lid in selected:
            row = self._row_of(lid)
            if row is not None:
                self.table.selectRow(row)
        self.table.blockSignals(False)
        if not self._is_bone(self._current):
            self._current = 0
            if len(doc.table):
                self.set_current_label(int(doc.table.ids[0]))
            else:
                self.current_label_changed.emit(0)
        else:
            row = self._row_of(self._current)
            if row is not None and not self.selected_ids():
                with QtCore.QSignalBlocker(self.table):
                    self.table.selectRow(row)
        self._refresh_summary(stats)
        self._refresh_buttons()

    def _fill_row(self, r: int, lab, stat: tuple[int, float]) -> None:
        """Row ``r`` for ``lab``: the "other" entry (id 0) is not selectable nor editable."""
        doc = self.doc
        flags = QtCore.Qt.ItemFlag
        other = lab.id == 0
        enabled = flags.ItemIsEnabled if other else flags.ItemIsEnabled | flags.ItemIsSelectable
        it = QtWidgets.QTableWidgetItem()
        it.setIcon(swatch(lab.color))
        it.setFlags(enabled)
        it.setToolTip(OTHER_TIP if other else "double-click to change the colour")
        self.table.setItem(r, COL_COLOR, it)
        it = QtWidgets.QTableWidgetItem(lab.name + OTHER_SUFFIX if other else lab.name)
        if other:
            it.setFlags(enabled)
            it.setToolTip(f"{lab.name}{OTHER_SUFFIX}\n{OTHER_TIP}")
        else:
            it.setToolTip(f"{lab.name} (double-click to rename)")
        self.table.setItem(r, COL_NAME, it)
        it = QtWidgets.QTableWidgetItem(str(lab.id))
        it.setFlags(enabled)
        self.table.setItem(r, COL_ID, it)
        for col, on in ((COL_SHOW, lab.id not in doc.view.hidden), (COL_LOCK, lab.id in doc.view.locked)):
            it = QtWidgets.QTableWidgetItem()
            it.setFlags(enabled | flags.ItemIsUserCheckable)
            it.setCheckState(QtCore.Qt.CheckState.Checked if on else QtCore.Qt.CheckState.Unchecked)
            self.table.setItem(r, col, it)
        spin = QtWidgets.QDoubleSpinBox()
        spin.setRange(0.0, 1.0)
        spin.setSingleStep(0.1)
        spin.setDecimals(2)
        spin.setButtonSymbols(QtWidgets.QAbstractSpinBox.ButtonSymbols.NoButtons)  # arrow keys and wheel step it
        spin.setFrame(False)
        spin.setFixedWidth(spin.fontMetrics().horizontalAdvance("0.00") + 8)
        spin.setAlignment(QtCore.Qt.AlignmentFlag.AlignRight | QtCore.Qt.AlignmentFlag.AlignVCenter)
        spin.setToolTip("Opacity of the label's vertices (0-1; arrow keys or the wheel step it)")
        spin.setValue(doc.view.opacity.get(lab.id, 1.0))
        spin.valueChanged.connect(lambda v, lid=lab.id: self.set_opacity(lid, v))
        self.table.setCellWidget(r, COL_OPACITY, spin)
        count, area = stat
        for col, text in ((COL_COUNT, f"{count}"), (COL_AREA, area_text(area))):
            it = QtWidgets.QTableWidgetItem(text)
            it.setFlags(enabled)
            it.setTextAlignment(QtCore.Qt.AlignmentFlag.AlignRight | QtCore.Qt.AlignmentFlag.AlignVCenter)
            self.table.setItem(r, col, it)

    def refresh_stats(self) -> None:
        doc = self.doc
        if doc is None:
            return
        stats = doc.label_stats()
        with QtCore.QSignalBlocker(self.table):
            for r in range(self.table.rowCount()):
                lid = int(self.table.item(r, COL_ID).text())
                count, area = stats.get(lid, (0, 0.0))
                self.table.item(r, COL_COUNT).setText(f"{count}")
                self.table.item(r, COL_AREA).setText(area_text(area))
        self._refresh_summary(stats)

    def _refresh_summary(self, stats) -> None:
        if self.doc is None:
            self.summary.setText("")
            return
        n = self.doc.n_points
        un = stats.get(0, (0, 0.0))[0]
        text = f"{len(self.doc.table)} labels · {n - un}/{n} vertices labelled ({(n - un) / max(n, 1):.1%})"
        if self.doc.table.other is not None:  # a result: label 0 is the not-skull class
            text = f"{len(self.doc.table)} bones · {n - un}/{n} vertices a bone, {un} other ({un / max(n, 1):.1%})"
        self.summary.setText(text)

    def _refresh_buttons(self) -> None:
        has = self.doc is not None
        cur = has and self._is_bone(self._current)
        for b in (self.add_button, self.defaults_button, self.import_button, self.export_button):
            b.setEnabled(has)
        self.delete_button.setEnabled(cur)
        self.color_button.setEnabled(cur)
        self.merge_button.setEnabled(has and len(self.selected_ids()) >= 2)
        self.split_button.setEnabled(cur and self.doc.can_split(self._current))

    # -- reactions --------------------------------------------------------------------------
    def _selection_changed(self) -> None:
        ids = self.selected_ids()
        if ids:
            cur = self.table.currentRow()
            item = self.table.item(cur, COL_ID) if cur >= 0 else None
            lid = int(item.text()) if item is not None and int(item.text()) in ids else ids[0]
            self._set_current(lid)
        self._refresh_buttons()

    def _item_changed(self, item: QtWidgets.QTableWidgetItem) -> None:
        if self.doc is None:
            return
        lid = int(self.table.item(item.row(), COL_ID).text())
        col = item.column()
        if col == COL_NAME:
            self.doc.rename_label(lid, item.text())
        elif col == COL_SHOW:
            on = item.checkState() == QtCore.Qt.CheckState.Checked
            (self.doc.view.hidden.discard if on else self.doc.view.hidden.add)(lid)
            self.view_changed.emit()
        elif col == COL_LOCK:
            on = item.checkState() == QtCore.Qt.CheckState.Checked
            (self.doc.view.locked.add if on else self.doc.view.locked.discard)(lid)
            self.view_changed.emit()

    def _double_clicked(self, row: int, col: int) -> None:
        if col == COL_COLOR:
            self.choose_color()

    def set_hidden(self, label_id: int, hidden: bool) -> None:
        row = self._row_of(label_id)
        if row is not None:
            self.table.item(row, COL_SHOW).setCheckState(
                QtCore.Qt.CheckState.Unchecked if hidden else QtCore.Qt.CheckState.Checked
            )

    def set_locked(self, label_id: int, locked: bool) -> None:
        row = self._row_of(label_id)
        if row is not None:
            self.table.item(row, COL_LOCK).setCheckState(
                QtCore.Qt.CheckState.Checked if locked else QtCore.Qt.CheckState.Unchecked
            )

    def set_opacity(self, label_id: int, value: float) -> None:
        if self.doc is None:
            return
        if value >= 0.999:
            self.doc.view.opacity.pop(label_id, None)
        else:
            self.doc.view.opacity[label_id] = float(value)
        self.view_changed.emit()

    # -- buttons ------------------------------------------------------------------------------
    def add_label(self, name: str | None = None) -> int:
        if self.doc is None:
            return 0
        lab = self.doc.add_label(name if isinstance(name, str) else None)
        self.set_current_label(lab.id)
        return lab.id

    def add_defaults(self) -> None:
        if self.doc is not None:
            self.doc.add_default_skull_labels()

    def delete_selected(self) -> None:
        if self.doc is None:
            return
        self.about_to_change_many.emit("delete labels")
        for lid in self.selected_ids() or [self._current]:
            self.doc.delete_label(lid)
        self.view_changed.emit()

    def choose_color(self) -> None:
        if not self._is_bone(self._current):
            return
        lab = self.doc.table.get(self._current)
        col = QtWidgets.QColorDialog.getColor(QtGui.QColor(*lab.color), self, f"Colour of {lab.name}")
        if col.isValid():
            self.doc.recolor_label(lab.id, (col.red(), col.green(), col.blue()))

    def merge_selected(self) -> None:
        if self.doc is None:
            return
        ids = self.selected_ids()
        self.about_to_change_many.emit("merge labels")
        group = self.doc.merge_labels(ids)
        if group is not None:
            self.set_current_label(group.id)

    def split_current(self) -> None:
        if self.doc is not None:
            self.about_to_change_many.emit("split a group")
            self.doc.split_label(self._current)

    def import_table(self) -> None:
        if self.doc is None:
            return
        path, _ = QtWidgets.QFileDialog.getOpenFileName(
            self, "Import colour table", "", "Slicer colour table (*.ctbl *.txt)"
        )
        if path:
            try:
                self.doc.import_table(path)
            except AtlassegError as exc:
                self.error.emit(str(exc))

    def export_table(self) -> None:
        if self.doc is None:
            return
        start = str(self.doc.path.with_suffix(".ctbl")) if self.doc.path else "labels.ctbl"
        if self.propose_path is not None:
            start = self.propose_path(Path(start).name, self.doc.path)
        path, _ = QtWidgets.QFileDialog.getSaveFileName(
            self, "Export colour table", start, "Slicer colour table (*.ctbl *.txt)"
        )
        if path:
            if not Path(path).suffix:
                path += ".ctbl"
            try:
                self.doc.export_table(path)
            except AtlassegError as exc:
                self.error.emit(str(exc))

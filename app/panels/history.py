"""The history panel: every undo step by name; click a row to go back or forward to it."""

from __future__ import annotations

from PySide6 import QtCore, QtGui, QtWidgets


class HistoryPanel(QtWidgets.QWidget):
    """Lists the active document's steps: applied ones, then (greyed) undone ones."""

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        self.doc = None
        self.list = QtWidgets.QListWidget()
        self.list.itemClicked.connect(self._clicked)
        self.undo_button = QtWidgets.QPushButton("Undo")
        self.redo_button = QtWidgets.QPushButton("Redo")
        self.undo_button.setToolTip("Undo the last step (Ctrl+Z)")
        self.redo_button.setToolTip("Redo the step undone last (Ctrl+Shift+Z)")
        self.undo_button.clicked.connect(lambda: self.doc and self.doc.undo())
        self.redo_button.clicked.connect(lambda: self.doc and self.doc.redo())
        row = QtWidgets.QHBoxLayout()
        row.addWidget(self.undo_button)
        row.addWidget(self.redo_button)
        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addWidget(self.list)
        lay.addLayout(row)
        self.refresh()

    def set_document(self, doc) -> None:
        self.doc = doc
        self.refresh()

    def on_document_changed(self, what: str, _indices) -> None:
        if what != "labels" or not (self.doc and self.doc.history.in_stroke):
            self.refresh()

    def refresh(self) -> None:
        with QtCore.QSignalBlocker(self.list):
            self.list.clear()
            doc = self.doc
            if doc is None:
                self.undo_button.setEnabled(False)
                self.redo_button.setEnabled(False)
                return
            hist = doc.history
            first = QtWidgets.QListWidgetItem(f"Opened {doc.name}")
            first.setData(QtCore.Qt.ItemDataRole.UserRole, 0)
            self.list.addItem(first)
            done = hist.undo_steps
            for i, step in enumerate(done, 1):
                it = QtWidgets.QListWidgetItem(step.name)
                it.setData(QtCore.Qt.ItemDataRole.UserRole, i)
                self.list.addItem(it)
            grey = QtGui.QBrush(QtGui.QColor(140, 140, 140))
            for j, step in enumerate(hist.redo_steps, 1):
                it = QtWidgets.QListWidgetItem(step.name)
                it.setForeground(grey)
                it.setData(QtCore.Qt.ItemDataRole.UserRole, len(done) + j)
                self.list.addItem(it)
            self.list.setCurrentRow(len(done))
            self.undo_button.setEnabled(hist.can_undo)
            self.redo_button.setEnabled(hist.can_redo)
            self.undo_button.setToolTip(f"Undo {hist.undo_name or 'the last step'} (Ctrl+Z)")
            self.redo_button.setToolTip(f"Redo {hist.redo_name or 'the step undone last'} (Ctrl+Shift+Z)")

    def _clicked(self, item: QtWidgets.QListWidgetItem) -> None:
        """Undo or redo until the clicked step is the last applied one."""
        if self.doc is None:
            return
        target = int(item.data(QtCore.Qt.ItemDataRole.UserRole))
        hist = self.doc.history
        while len(hist) > target and hist.can_undo:
            self.doc.undo()
        while len(hist) < target and hist.can_redo:
            self.doc.redo()
        self.refresh()

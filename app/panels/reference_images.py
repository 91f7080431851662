"""Reference images: 2-D pictures (PNG/JPG) to paint by, shown beside the viewport."""

from __future__ import annotations

from pathlib import Path

from PySide6 import QtCore, QtGui, QtWidgets

IMAGE_FILTER = "Images (*.png *.jpg *.jpeg *.bmp)"


class _ImageView(QtWidgets.QLabel):
    """A picture that scales with the panel, keeping its aspect ratio."""

    def __init__(self, pixmap: QtGui.QPixmap, path: str) -> None:
        super().__init__()
        self._pixmap = pixmap
        self.path = path
        self.setToolTip(path)
        self.setAlignment(QtCore.Qt.AlignmentFlag.AlignCenter)
        self.setMinimumSize(80, 60)
        self.setSizePolicy(QtWidgets.QSizePolicy.Policy.Ignored, QtWidgets.QSizePolicy.Policy.Preferred)
        self._rescale()

    def resizeEvent(self, ev) -> None:  # noqa: N802
        self._rescale()
        super().resizeEvent(ev)

    def _rescale(self) -> None:
        w = max(self.width(), 80)
        scaled = self._pixmap.scaledToWidth(w, QtCore.Qt.TransformationMode.SmoothTransformation)
        self.setPixmap(scaled)
        self.setMinimumHeight(min(scaled.height(), 600))


class ReferenceImagesPanel(QtWidgets.QWidget):
    """A scrolling column of reference pictures with Add / Remove."""

    images_changed = QtCore.Signal(list)
    error = QtCore.Signal(str)

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        self._views: list[_ImageView] = []
        self.column = QtWidgets.QVBoxLayout()
        self.column.addStretch(1)
        inner = QtWidgets.QWidget()
        inner.setLayout(self.column)
        self.scroll = QtWidgets.QScrollArea()
        self.scroll.setWidgetResizable(True)
        self.scroll.setWidget(inner)
        self.list = QtWidgets.QListWidget()
        self.list.setMaximumHeight(70)
        add = QtWidgets.QPushButton("Add…")
        add.clicked.connect(self.choose)
        remove = QtWidgets.QPushButton("Remove")
        remove.clicked.connect(self.remove_selected)
        row = QtWidgets.QHBoxLayout()
        row.addWidget(add)
        row.addWidget(remove)
        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addWidget(self.scroll, 1)
        lay.addWidget(self.list)
        lay.addLayout(row)

    @property
    def paths(self) -> list[str]:
        return [v.path for v in self._views]

    def choose(self) -> None:
        paths, _ = QtWidgets.QFileDialog.getOpenFileNames(self, "Add reference images", "", IMAGE_FILTER)
        for p in paths:
            self.add_image(p)

    def add_image(self, path: str | Path) -> bool:
        path = str(path)
        if path in self.paths:
            return True
        pix = QtGui.QPixmap(path)
        if pix.isNull():
            self.error.emit(f"{path}: not a readable PNG/JPG image")
            return False
        view = _ImageView(pix, path)
        self._views.append(view)
        self.column.insertWidget(self.column.count() - 1, view)
        self.list.addItem(Path(path).name)
        self.images_changed.emit(self.paths)
        return True

    def remove_selected(self) -> None:
        row = self.list.currentRow()
        if 0 <= row < len(self._views):
            view = self._views.pop(row)
            self.column.removeWidget(view)
            view.deleteLater()
            self.list.takeItem(row)
            self.images_changed.emit(self.paths)

    def set_images(self, paths) -> None:
        for p in list(paths or []):
            if Path(p).is_file():
                self.add_image(p)

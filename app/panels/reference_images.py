"""Reference images: 2-D pictures (PNG/JPG) to paint by, shown beside the viewport.

At the top, the bundled atlas with the label being painted highlighted, from the editor's
current camera direction (:mod:`app.panels.reference_atlas`); rendered only while the panel
is visible. Below it, the user's own pictures.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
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
        self._ref = None  # ReferenceAtlas, made on first use
        self._want: tuple | None = None  # (label name, direction, up) to show
        self._shown: tuple | None = None
        self.atlas_picture = QtWidgets.QLabel("")
        self.atlas_picture.setObjectName("reference_atlas")
        self.atlas_picture.setAlignment(QtCore.Qt.AlignmentFlag.AlignCenter)
        self.atlas_picture.setMinimumHeight(60)  # small windows: the Labels dock keeps its rows
        self.atlas_picture.setSizePolicy(QtWidgets.QSizePolicy.Policy.Ignored, QtWidgets.QSizePolicy.Policy.Preferred)
        self.atlas_picture.setToolTip(
            "The bundled atlas with the label being painted highlighted, from the 3-D view's direction"
        )
        self.atlas_caption = QtWidgets.QLabel("")
        self.atlas_caption.setAlignment(QtCore.Qt.AlignmentFlag.AlignCenter)
        self._timer = QtCore.QTimer(self)
        self._timer.setSingleShot(True)
        self._timer.setInterval(250)
        self._timer.timeout.connect(self._render_atlas)
        self.column = QtWidgets.QVBoxLayout()
        self.column.addStretch(1)
        inner = QtWidgets.QWidget()
        inner.setLayout(self.column)
        self.scroll = QtWidgets.QScrollArea()
        self.scroll.setWidgetResizable(True)
        self.scroll.setWidget(inner)
        self.scroll.setMinimumHeight(24)
        self.list = QtWidgets.QListWidget()
        self.list.setMinimumHeight(40)
        self.list.setMaximumHeight(70)
        self.list.setToolTip("Your reference pictures")
        add = QtWidgets.QPushButton("Add…")
        add.setToolTip("Add your own reference pictures (PNG/JPG; or drop them on the window)")
        add.clicked.connect(self.choose)
        remove = QtWidgets.QPushButton("Remove")
        remove.setToolTip("Remove the selected picture")
        remove.clicked.connect(self.remove_selected)
        row = QtWidgets.QHBoxLayout()
        row.addWidget(add)
        row.addWidget(remove)
        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.addWidget(self.atlas_picture)
        lay.addWidget(self.atlas_caption)
        lay.addWidget(self.scroll, 1)
        lay.addWidget(self.list)
        lay.addLayout(row)

    # -- the bundled atlas, highlighted -------------------------------------------------------
    @staticmethod
    def has_reference_atlas() -> bool:
        try:
            from atlasseg.core.bundled import default_atlas

            return default_atlas().exists()
        except Exception:  # noqa: BLE001 - no bundled data installed
            return False

    def show_label(self, label_id: int, name: str, direction, up) -> None:
        """Highlight ``name`` on the bundled atlas, seen along ``direction`` (when visible)."""
        self._want = (
            name,
            tuple(np.round(np.asarray(direction, float), 2)),
            tuple(np.round(np.asarray(up, float), 2)),
        )
        if self.isVisible() and self._want != self._shown:
            self._timer.start()

    def showEvent(self, ev) -> None:  # noqa: N802
        super().showEvent(ev)
        if self._want is not None and self._want != self._shown:
            self._timer.start()

    def _render_atlas(self) -> None:
        if self._want is None or not self.has_reference_atlas():
            return
        name, d, up = self._want
        from atlasseg.app.panels.reference_atlas import ReferenceAtlas

        if self._ref is None:
            self._ref = ReferenceAtlas()
        img = np.ascontiguousarray(self._ref.image(name, d, up))
        h, w = img.shape[:2]
        qimg = QtGui.QImage(img.data, w, h, 3 * w, QtGui.QImage.Format.Format_RGB888).copy()
        pix = QtGui.QPixmap.fromImage(qimg)
        width = max(self.atlas_picture.width(), 120)
        self.atlas_picture.setPixmap(
            pix.scaledToWidth(min(width, w * 2), QtCore.Qt.TransformationMode.SmoothTransformation)
        )
        self.atlas_caption.setText(f"bundled atlas: <b>{name}</b>" if name else "bundled atlas")
        self._shown = self._want

    def render_pending(self) -> None:
        """Draw a pending reference picture now (screenshots)."""
        if self._timer.isActive():
            self._timer.stop()
            self._render_atlas()

    def close_reference(self) -> None:
        self._timer.stop()
        if self._ref is not None:
            self._ref.close()
            self._ref = None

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

"""Opening a scan in the GUI: a threshold dialog with a live bone-surface preview.

:class:`VolumePreview` is the Qt-free logic (a block-averaged copy of the scan for previews,
the surface at a threshold, the full surface at the end). :class:`VolumeOpenDialog` shows
the scan's grid and value range, a threshold slider (with a spin box) that redraws the
preview surface while dragging (throttled), and builds the full-resolution
:class:`~atlasseg.core.volumes.surface.BoneSurface` when accepted; ``dialog.surface`` holds it
(its ``mesh`` is the LabelledMesh the rest of the GUI uses, in the scan's LPS mm).

:func:`open_volume_dialog` reads the scan (one-line errors in a message box) and runs the
dialog; it returns (Volume, BoneSurface), or None when cancelled.
"""

from __future__ import annotations

import math
import os

import numpy as np
from PySide6 import QtCore, QtWidgets

from atlasseg.core.errors import AtlassegError
from atlasseg.core.volumes.reading import Volume
from atlasseg.core.volumes.surface import (
    BoneSurface,
    SurfaceParams,
    bone_surface,
    suggest_threshold,
)

#: the preview grid has at most this many voxels along its longest axis
PREVIEW_MAX_DIM = 96
#: preview surfaces are decimated to about this many vertices
PREVIEW_POINTS = 30_000
_SLIDER_STEPS = 1000


def block_mean(volume: Volume, factor: int) -> Volume:
    """``volume`` with ``factor``^3 voxel blocks averaged (float32); the frame is kept: the
    new voxel (0, 0, 0) sits at the centre of the old block (0..factor-1)^3."""
    if factor <= 1:
        return volume
    arr = volume.array
    nk, nj, ni = (s // factor for s in arr.shape)
    a = arr[: nk * factor, : nj * factor, : ni * factor].astype(np.float32)
    a = a.reshape(nk, factor, nj, factor, ni, factor).mean(axis=(1, 3, 5))
    origin = volume.world(np.full((1, 3), (factor - 1) / 2.0))[0]
    return Volume(
        a,
        volume.spacing * factor,
        origin,
        volume.direction,
        units=volume.units,
        source=volume.source,
        series_uid=volume.series_uid,
        modality=volume.modality,
    )


class VolumePreview:
    """Qt-free: the preview volume and the surfaces of ``volume`` at any threshold."""

    def __init__(self, volume: Volume, *, max_dim: int = PREVIEW_MAX_DIM) -> None:
        self.volume = volume
        self.factor = max(1, math.ceil(max(volume.size) / max_dim))
        self.small = block_mean(volume, self.factor)
        self.value_range = volume.value_range()
        self.suggested, self.method = suggest_threshold(volume)

    def preview(self, threshold: float):
        """(mesh or None, message): the preview surface at ``threshold``."""
        try:
            surf = bone_surface(self.small, threshold=float(threshold), target_points=PREVIEW_POINTS)
        except AtlassegError as exc:
            return None, str(exc)
        return surf.mesh, (
            f"preview ({self.factor}x coarser): {surf.mesh.n_points} vertices, "
            f"{surf.components[0]} of {surf.components[1]} components kept"
        )

    def full(self, threshold: float, params: SurfaceParams | None = None) -> BoneSurface:
        """The full-resolution surface at ``threshold``."""
        from dataclasses import replace

        return bone_surface(self.volume, replace(params or SurfaceParams(), threshold=float(threshold)))


class VolumeOpenDialog(QtWidgets.QDialog):
    """Threshold slider + live preview; ``surface`` is the full BoneSurface once accepted."""

    def __init__(
        self,
        volume: Volume,
        parent: QtWidgets.QWidget | None = None,
        *,
        params: SurfaceParams | None = None,
    ) -> None:
        super().__init__(parent)
        from atlasseg.app.viewport import Viewport

        self.setWindowTitle(f"Open scan: {os.path.basename(volume.source) or 'volume'}")
        self.model = VolumePreview(volume)
        self.params = params or SurfaceParams()
        self.surface: BoneSurface | None = None
        self._preview_ok = False
        lo, hi = self.model.value_range
        self._lo, self._hi = lo, hi if hi > lo else lo + 1.0
        ni, nj, nk = volume.size
        unit = " HU" if volume.units == "HU" else ""
        info = QtWidgets.QLabel(
            f"{ni} x {nj} x {nk} voxels, {' x '.join(f'{s:.3g}' for s in volume.spacing)} mm; values "
            f"{lo:g} to {hi:g}{unit} ({'Hounsfield units' if volume.units == 'HU' else 'not HU'}); "
            f"suggested bone threshold {self.model.suggested:g}{unit} ({self.model.method})"
        )
        info.setWordWrap(True)
        # how the scan was read (a gantry tilt or uneven slices resampled onto a regular grid):
        # said here, not only in the terminal's warning
        prefix = f"{volume.source}: "
        notes = [n[len(prefix) :] if n.startswith(prefix) else n for n in volume.notes]
        self.notes = QtWidgets.QLabel("\n".join(notes))
        self.notes.setWordWrap(True)
        self.notes.setVisible(bool(notes))
        self.notes.setStyleSheet("color: #a05a00")
        self.slider = QtWidgets.QSlider(QtCore.Qt.Orientation.Horizontal)
        self.slider.setRange(0, _SLIDER_STEPS)
        self.spin = QtWidgets.QDoubleSpinBox()
        self.spin.setRange(self._lo, self._hi)
        self.spin.setDecimals(1 if volume.array.dtype.kind == "f" else 0)
        self.spin.setSuffix(unit)
        self.status = QtWidgets.QLabel("")
        self.status.setWordWrap(True)
        self.viewport = Viewport(self)
        self.viewport.widget.setMinimumSize(420, 320)
        self.buttons = QtWidgets.QDialogButtonBox(
            QtWidgets.QDialogButtonBox.StandardButton.Ok | QtWidgets.QDialogButtonBox.StandardButton.Cancel
        )
        self.buttons.button(QtWidgets.QDialogButtonBox.StandardButton.Ok).setText("Build surface")
        self.buttons.accepted.connect(self.accept)
        self.buttons.rejected.connect(self.reject)
        row = QtWidgets.QHBoxLayout()
        row.addWidget(QtWidgets.QLabel("Threshold"))
        row.addWidget(self.slider, 1)
        row.addWidget(self.spin)
        lay = QtWidgets.QVBoxLayout(self)
        lay.addWidget(info)
        lay.addWidget(self.notes)
        lay.addLayout(row)
        lay.addWidget(self.viewport.widget, 1)
        lay.addWidget(self.status)
        lay.addWidget(self.buttons)
        # redraw at most every 120 ms while dragging
        self._timer = QtCore.QTimer(self)
        self._timer.setSingleShot(True)
        self._timer.setInterval(120)
        self._timer.timeout.connect(self.update_preview)
        self.slider.valueChanged.connect(self._slider_moved)
        self.spin.valueChanged.connect(self._spin_changed)
        self.set_threshold(self.params.threshold if self.params.threshold is not None else self.model.suggested)
        self.update_preview()

    # -- model <-> widgets (signals blocked while mirroring: no feedback loop) ----------------
    @property
    def threshold(self) -> float:
        return float(self.spin.value())

    def set_threshold(self, value: float) -> None:
        value = float(min(max(value, self._lo), self._hi))
        with QtCore.QSignalBlocker(self.spin):
            self.spin.setValue(value)
        with QtCore.QSignalBlocker(self.slider):
            self.slider.setValue(round((value - self._lo) / (self._hi - self._lo) * _SLIDER_STEPS))
        self._timer.start()

    def _slider_moved(self, pos: int) -> None:
        value = self._lo + (self._hi - self._lo) * pos / _SLIDER_STEPS
        with QtCore.QSignalBlocker(self.spin):
            self.spin.setValue(value)
        self._timer.start()

    def _spin_changed(self, value: float) -> None:
        self.set_threshold(value)

    def update_preview(self) -> None:
        """Draw the preview surface at the current threshold (or say why there is none)."""
        self._timer.stop()
        mesh, message = self.model.preview(self.threshold)
        self._preview_ok = mesh is not None
        self.status.setText(message)
        self.buttons.button(QtWidgets.QDialogButtonBox.StandardButton.Ok).setEnabled(self._preview_ok)
        if mesh is None:
            self.viewport.remove("preview")
        else:
            self.viewport.show_mesh("preview", mesh.points, mesh.faces)

    def accept(self) -> None:
        self.update_preview()
        if not self._preview_ok:
            return
        QtWidgets.QApplication.setOverrideCursor(QtCore.Qt.CursorShape.WaitCursor)
        try:
            self.surface = self.model.full(self.threshold, self.params)
        except AtlassegError as exc:
            self.status.setText(str(exc))
            return
        finally:
            QtWidgets.QApplication.restoreOverrideCursor()
        super().accept()

    def done(self, result: int) -> None:
        self._timer.stop()
        self.viewport.close()
        super().done(result)


def open_volume_dialog(parent, path, *, series: str | None = None) -> tuple[Volume, BoneSurface] | None:
    """Read the scan at ``path`` and run :class:`VolumeOpenDialog`; (Volume, BoneSurface), or
    None if cancelled or unreadable (the one-line reason is shown)."""
    from atlasseg.core.volumes.reading import read_volume

    try:
        volume = read_volume(path, series=series)
    except AtlassegError as exc:
        QtWidgets.QMessageBox.warning(parent, "Cannot open scan", str(exc))
        return None
    dialog = VolumeOpenDialog(volume, parent)
    if dialog.exec() != QtWidgets.QDialog.DialogCode.Accepted or dialog.surface is None:
        return None
    return volume, dialog.surface

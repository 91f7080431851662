"""Retake the README's GUI screenshots (1400x900 window, bundled data):

    xvfb-run -a -s "-screen 0 1600x1000x24" .venv/bin/python docs/make_screenshots.py [OUT_DIR]

gui_start.png (no file), gui_edit.png (Edit atlas), gui_segment.png (Segment, after a fast
run, elastic stage), gui_review.png (Review: the result, coloured by confidence),
gui_stroke.png (a brush stroke sent as real mouse events, the cursor path drawn over it) and
gui_ct.png (the CT path: a synthetic CT of the bundled skull opened as the patient, which
lands in Segment with the default atlas; after a fast run, the Labels stage: its bone surface
coloured by the transferred labels).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets


def _window(app, tmp):
    from atlasseg.app.main_window import MainWindow
    from atlasseg.app.segment import install

    settings = QtCore.QSettings(str(Path(tmp) / "s.ini"), QtCore.QSettings.Format.IniFormat)
    win = MainWindow(settings, recovery_dir=Path(tmp) / "rec", interactive=False)
    wf = install(win)
    win.resize(1400, 900)
    win.show()
    for _ in range(10):
        app.processEvents()
    return win, wf


def _settle(app, ms=60):
    loop = QtCore.QEventLoop()
    QtCore.QTimer.singleShot(ms, loop.quit)
    loop.exec()
    app.processEvents()


def _send(widget, kind, pos, held=QtCore.Qt.MouseButton.LeftButton):
    types = {
        "press": QtCore.QEvent.Type.MouseButtonPress,
        "move": QtCore.QEvent.Type.MouseMove,
        "release": QtCore.QEvent.Type.MouseButtonRelease,
    }
    nob = QtCore.Qt.MouseButton.NoButton
    button = nob if kind == "move" else QtCore.Qt.MouseButton.LeftButton
    ev = QtGui.QMouseEvent(
        types[kind],
        pos,
        widget.mapToGlobal(pos),
        button,
        nob if kind == "release" else held,
        QtCore.Qt.KeyboardModifier.NoModifier,
    )
    QtWidgets.QApplication.sendEvent(widget, ev)


def main(out: Path) -> None:
    from atlasseg.core.bundled import default_atlas, sample_patient
    from atlasseg.core.runs.params import preset_params

    out.mkdir(parents=True, exist_ok=True)
    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication([])
    tmp = tempfile.mkdtemp(prefix="atlasseg-shots-")
    win, wf = _window(app, tmp)
    win.save_screenshot(out / "gui_start.png")

    # Edit atlas, then a stroke with the cursor path drawn over it
    win.open_file(default_atlas())
    win.viewport.view_preset("left")
    win.tools.invalidate()
    _settle(app)
    win.save_screenshot(out / "gui_edit.png")
    doc = win.doc
    win.labels_panel.set_current_label(int(doc.table.ids[-3]))  # a colour that stands out
    win.tools.set_tool("brush")
    w = win.viewport.widget
    cx, cy = w.width() * 0.42, w.height() * 0.32
    path = [QtCore.QPointF(cx + 160 * t, cy + 50 * np.sin(t * 5.0)) for t in np.linspace(0, 1, 40)]
    _send(w, "press", path[0])
    for p in path[1:]:
        _send(w, "move", p)
        _settle(app, 25)
    _send(w, "release", path[-1])
    _settle(app)
    # the ring at the end of the stroke, as the user sees it while painting
    _send(w, "move", path[-1], held=QtCore.Qt.MouseButton.NoButton)
    _settle(app)
    shot = out / "gui_stroke.png"
    win.save_screenshot(shot)
    img = QtGui.QImage(str(shot))
    painter = QtGui.QPainter(img)
    painter.setRenderHint(QtGui.QPainter.RenderHint.Antialiasing)
    pen = QtGui.QPen(QtGui.QColor(255, 255, 0), 2, QtCore.Qt.PenStyle.DashLine)
    painter.setPen(pen)
    origin = w.mapTo(win, QtCore.QPoint(0, 0))
    poly = QtGui.QPolygonF([QtCore.QPointF(p.x() + origin.x(), p.y() + origin.y()) for p in path])
    painter.drawPolyline(poly)
    painter.end()
    img.save(str(shot))
    doc.undo()

    # Segment: the sample, a fast run, the elastic stage
    wf.controller.set_patient_path(sample_patient())
    win.open_file(sample_patient(), "patient")
    wf.run_panel.sync_from_controller()
    wf.run_panel.params_panel.set_params(preset_params("fast"))
    loop = QtCore.QEventLoop()
    wf.controller.running_changed.connect(lambda running: None if running else loop.quit())
    wf.controller.start()
    loop.exec()
    _settle(app)
    win.segment.review_panel.set_mode("confidence")
    _settle(app)
    win.save_screenshot(out / "gui_review.png")
    wf.show_stage("elastic")
    _settle(app, 200)
    win.save_screenshot(out / "gui_segment.png")
    win.close()
    app.processEvents()
    _ct_path(app, out, tmp)


def _ct_path(app, out: Path, tmp) -> None:
    """gui_ct.png: a CT opened as the patient, segmented, the Labels stage."""
    import SimpleITK as sitk

    from atlasseg.core.runs.params import preset_params

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from tests.synthetic_ct import make_synthetic_ct

    ct = make_synthetic_ct(spacing=2.5, seed=3)
    path = Path(tmp) / "synthetic_head.nii.gz"
    sitk.WriteImage(ct.volume.to_sitk(), str(path))
    (Path(tmp) / "ct").mkdir(exist_ok=True)
    win, wf = _window(app, Path(tmp) / "ct")
    assert win.open_file(path, "patient")  # (non-interactive: the suggested bone threshold)
    _settle(app, 200)
    assert win.workspaces.current == "segment", win.workspaces.current
    wf.run_panel.params_panel.set_params(preset_params("fast"))
    loop = QtCore.QEventLoop()
    wf.controller.running_changed.connect(lambda running: None if running else loop.quit())
    wf.run_panel.run_button.click()
    loop.exec()
    _settle(app, 200)
    wf.show_stage("labels")  # the CT's bone surface coloured by the transferred labels
    _settle(app, 300)
    win.save_screenshot(out / "gui_ct.png")
    win.close()
    app.processEvents()


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).resolve().parent)

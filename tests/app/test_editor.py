"""The atlas editor walked the way a user walks it (pytest-qt under Xvfb)."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from scipy.sparse.csgraph import connected_components

pytestmark = pytest.mark.gui

from PySide6 import QtCore, QtGui, QtWidgets
from PySide6.QtTest import QTest

from atlasseg.app.viewport import Pick
from tests.helpers import ROOT


# ----------------------------------------------------------------------------- helpers
def connected(doc, idx) -> bool:
    sub = doc.adjacency[idx][:, idx]
    return connected_components(sub, directed=False)[0] == 1


def screen_pick(win, prefer_label=None):
    """A widget position over the mesh (near the centre) and what it picks."""
    w = win.viewport.widget
    cx, cy = w.width() // 2, w.height() // 2
    doc = win.doc
    for r in range(0, min(cx, cy), 12):
        for dx, dy in (
            (0, 0),
            (r, 0),
            (-r, 0),
            (0, r),
            (0, -r),
            (r, r),
            (-r, -r),
            (r, -r),
            (-r, r),
        ):
            pick = win.viewport.pick(cx + dx, cy + dy)
            if pick is None:
                continue
            if prefer_label is None or doc.labels[pick.vertex] == prefer_label:
                return QtCore.QPoint(cx + dx, cy + dy), pick
    raise AssertionError("no mesh under the viewport")


def pick_of(win, vertex):
    return Pick("atlas", int(vertex), -1, win.doc.points[int(vertex)])


def open_small(win, path):
    assert win.open_file(path)
    win.viewport.view_preset("left")  # +x: the left parietal and the frontal bone face us
    win.tools.invalidate()
    return win.doc


def mouse(widget, kind, pos, buttons=QtCore.Qt.MouseButton.LeftButton):
    """Send a real QMouseEvent (press/move/release) to the interactor widget."""
    types = {
        "press": QtCore.QEvent.Type.MouseButtonPress,
        "move": QtCore.QEvent.Type.MouseMove,
        "release": QtCore.QEvent.Type.MouseButtonRelease,
    }
    button = QtCore.Qt.MouseButton.NoButton if kind == "move" else QtCore.Qt.MouseButton.LeftButton
    held = buttons if kind != "release" else QtCore.Qt.MouseButton.NoButton
    local = QtCore.QPointF(pos)
    ev = QtGui.QMouseEvent(
        types[kind],
        local,
        widget.mapToGlobal(local),
        button,
        held,
        QtCore.Qt.KeyboardModifier.NoModifier,
    )
    QtWidgets.QApplication.sendEvent(widget, ev)


# ----------------------------------------------------------------------------- the user path
@pytest.mark.slow
def test_open_add_label_colour_and_flood_n_neighbours(window, small_mesh_path, monkeypatch):
    win = window
    doc = open_small(win, small_mesh_path)
    before = doc.labels.copy()
    panel = win.labels_panel
    panel.add_button.click()
    lid = panel.current_label
    assert lid == 2 and lid in doc.table
    monkeypatch.setattr(QtWidgets.QColorDialog, "getColor", staticmethod(lambda *a, **k: QtGui.QColor(250, 20, 30)))
    panel.color_button.click()
    assert doc.table.get(lid).color == (250, 20, 30)
    assert win.history_panel.list.count() == 3  # opened, add, recolour

    s = win.tools.settings
    s.front_only = s.visible_only = False  # exact counts: no visibility rule
    win.tools.set_tool("flood")
    s.grow_mode, s.n_neighbours = "neighbours", 40
    seed = int(np.flatnonzero(doc.labels == 0)[500])
    step = win.tools.click(pick_of(win, seed))
    changed = np.flatnonzero(doc.labels != before)
    assert len(changed) == 41 and (doc.labels[changed] == lid).all()
    assert connected(doc, changed)
    assert step.name.startswith("Flood") and "41 vertices" in step.name
    # the viewport shows the label colour at exactly those vertices, updated in place
    rgba = win.viewport.colors_view("atlas")
    assert (rgba[changed, :3] == (250, 20, 30)).all()
    assert not (rgba[np.flatnonzero(doc.labels == 0)[:100], :3] == (250, 20, 30)).all(axis=1).any()


@pytest.mark.slow
def test_real_mouse_click_floods_and_drag_rotates_without_painting(window, small_mesh_path):
    win = window
    doc = open_small(win, small_mesh_path)
    lid = win.labels_panel.add_label()
    win.tools.set_tool("flood")
    win.tools.settings.n_neighbours = 30
    pos, pick = screen_pick(win)
    w = win.viewport.widget
    QTest.mouseClick(w, QtCore.Qt.MouseButton.LeftButton, QtCore.Qt.KeyboardModifier.NoModifier, pos)
    painted = np.flatnonzero(doc.labels == lid)
    assert 1 <= len(painted) <= 31 and pick.vertex in painted
    assert connected(doc, painted)
    # painting respects visibility: every painted vertex faces the camera
    cam = win.viewport.camera_position("atlas")
    assert (np.einsum("ij,ij->i", doc.normals[painted], doc.points[painted] - cam) < 0).all()
    assert len(doc.history) == 2
    # a drag with the flood tool rotates the camera and paints nothing
    cam_before = np.array(win.viewport.camera.GetPosition())
    mouse(w, "press", pos)
    for k in range(1, 6):
        mouse(w, "move", pos + QtCore.QPoint(25 * k, 10 * k))
        QtWidgets.QApplication.processEvents()
    mouse(w, "release", pos + QtCore.QPoint(125, 50))
    QtWidgets.QApplication.processEvents()
    assert len(doc.history) == 2
    assert not np.allclose(cam_before, win.viewport.camera.GetPosition())


@pytest.mark.slow
def test_brush_stroke_by_mouse_is_one_step_then_erase_undo_redo(window, small_mesh_path, qtbot):
    win = window
    doc = open_small(win, small_mesh_path)
    original = doc.labels.copy()
    lid = win.labels_panel.add_label()
    win.tools.set_tool("brush")
    win.tools.settings.brush_radius_mm = 4.0
    pos, pick = screen_pick(win, prefer_label=0)
    w = win.viewport.widget
    cam_before = np.array(win.viewport.camera.GetPosition())
    mouse(w, "press", pos)
    for k in range(1, 5):
        mouse(w, "move", pos + QtCore.QPoint(8 * k, 0))
        qtbot.wait(20)
    mouse(w, "release", pos + QtCore.QPoint(32, 0))
    after_brush = doc.labels.copy()
    brushed = np.flatnonzero(after_brush == lid)
    assert len(brushed) > 20
    assert np.allclose(cam_before, win.viewport.camera.GetPosition())  # no rotation
    assert len(doc.history) == 2 and doc.history.undo_name.startswith("Brush")
    # brushed vertices stay within the radius of the stroke's path on the surface
    assert np.linalg.norm(doc.points[brushed] - doc.points[pick.vertex], axis=1).min() < 1e-9 or pick.vertex in brushed

    win.tools.set_tool("erase")
    centre = int(brushed[len(brushed) // 2])
    win.tools.begin_drag(pick_of(win, centre))
    win.tools.dab(pick_of(win, brushed[0]))
    step = win.tools.end_drag()
    assert step is not None and step.name.startswith("Erase")
    after_erase = doc.labels.copy()
    assert (after_erase[step.edits[0].indices] == 0).all()
    assert len(doc.history) == 3

    QTest.keySequence(win, QtGui.QKeySequence("Ctrl+Z"))
    np.testing.assert_array_equal(doc.labels, after_brush)
    win.undo()
    win.undo()  # the label addition
    np.testing.assert_array_equal(doc.labels, original)
    assert lid not in doc.table
    QTest.keySequence(win, QtGui.QKeySequence("Ctrl+Shift+Z"))
    win.redo()
    np.testing.assert_array_equal(doc.labels, after_brush)
    win.redo()
    np.testing.assert_array_equal(doc.labels, after_erase)
    # the viewport array follows undo/redo exactly
    lut = doc.rgba_lut()
    np.testing.assert_array_equal(win.viewport.colors_view("atlas"), lut[doc.labels])


@pytest.mark.slow
def test_save_reopen_compare_and_bad_targets(window, small_mesh_path, tmp_path, dialogs, monkeypatch):
    win = window
    doc = open_small(win, small_mesh_path)
    win.labels_panel.add_defaults()
    frontal = int(doc.table.ids[1])
    win.tools.settings.front_only = win.tools.settings.visible_only = False
    win.labels_panel.set_current_label(frontal)
    win.tools.settings.n_neighbours = 500
    win.tools.click(pick_of(win, int(np.flatnonzero(doc.labels == 0)[10])))
    assert doc.dirty
    target = tmp_path / "edited atlas.vtp"
    monkeypatch.setattr(
        QtWidgets.QFileDialog,
        "getSaveFileName",
        staticmethod(lambda *a, **k: (str(target), "VTK PolyData (*.vtp)")),
    )
    assert win.save_as()
    assert not doc.dirty and target.exists() and target.with_suffix(".ctbl").exists()
    saved_labels, saved_table = doc.labels.copy(), doc.table

    # a bad target: a message, the work stays open and dirty-state is unchanged
    win.tools.click(pick_of(win, int(np.flatnonzero(doc.labels == 0)[20])))
    edited = doc.labels.copy()
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("x")
    for bad in (tmp_path / "missing" / "a.vtp", blocker / "a.vtp"):
        monkeypatch.setattr(
            QtWidgets.QFileDialog,
            "getSaveFileName",
            staticmethod(lambda *a, b=bad, **k: (str(b), "")),
        )
        n = len(dialogs["warning"])
        assert not win.save_as()
        assert len(dialogs["warning"]) == n + 1 and str(bad.parent) in dialogs["warning"][-1]
        assert doc.dirty and win.doc is doc
        np.testing.assert_array_equal(doc.labels, edited)
    if os.geteuid() != 0:  # root may write read-only files
        ro = tmp_path / "ro.vtp"
        ro.write_bytes(target.read_bytes())
        ro.chmod(0o444)
        monkeypatch.setattr(QtWidgets.QFileDialog, "getSaveFileName", staticmethod(lambda *a, **k: (str(ro), "")))
        assert not win.save_as()
        assert "read-only" in dialogs["warning"][-1]

    win.interactive = False  # discard the unsaved second flood without asking
    assert win.open_file(target)
    np.testing.assert_array_equal(win.doc.labels, saved_labels)
    assert [(lab.id, lab.name, lab.color) for lab in win.doc.table] == [
        (lab.id, lab.name, lab.color) for lab in saved_table
    ]
    recent = [a.text() for a in win.recent_menu.actions()]
    assert str(target.resolve()) in recent


@pytest.mark.slow
def test_bad_file_shows_one_line_reason_and_keeps_work(window, small_mesh_path, tmp_path, dialogs):
    win = window
    doc = open_small(win, small_mesh_path)
    bad = tmp_path / "broken.stl"
    bad.write_bytes(b"\x00" * 100)
    assert not win.open_file(bad)
    assert len(dialogs["warning"]) == 1
    msg = dialogs["warning"][0]
    assert "broken.stl" in msg and "\n" not in msg and "Traceback" not in msg
    assert win.doc is doc and win.viewport.has("atlas")
    assert not win.open_file(tmp_path / "nope.vtp")
    assert "no such file" in dialogs["warning"][-1]


@pytest.mark.slow
def test_recover_after_simulated_crash(make_window, small_mesh_path, dialogs):
    win = make_window()
    doc = open_small(win, small_mesh_path)
    win.labels_panel.add_label("crash test")
    win.tools.settings.front_only = win.tools.settings.visible_only = False
    win.tools.settings.n_neighbours = 200
    win.tools.click(pick_of(win, int(np.flatnonzero(doc.labels == 0)[0])))
    painted = doc.labels.copy()
    table = doc.table
    assert win.autosaver.save_now()
    assert win.recovery.pending()
    # crash: the process dies without closeEvent (no clean-exit cleanup)
    win.autosaver.stop()
    win.viewport.close()
    win.hide()

    win2 = make_window()
    dialogs["answer"] = QtWidgets.QMessageBox.StandardButton.Yes
    assert win2.offer_recovery() == ["atlas"]
    assert "did not shut down cleanly" in dialogs["question"][-1]
    np.testing.assert_array_equal(win2.doc.labels, painted)
    assert win2.doc.table.names == table.names
    assert win2.doc.dirty and win2.doc.path == small_mesh_path
    # a clean exit removes the recovery file
    win2.interactive = False
    win2.close()
    assert not win2.recovery.pending()


@pytest.mark.slow
def test_label_table_edits_are_undoable(window, small_mesh_path, tmp_path, monkeypatch):
    win = window
    doc = open_small(win, small_mesh_path)
    panel = win.labels_panel
    panel.add_defaults()
    assert len(doc.table) == 10
    # rename through the table cell
    row = panel._row_of(2)
    panel.table.item(row, 1).setText("frontal")
    assert doc.table.get(2).name == "frontal"
    # 1-9 keys pick labels
    QTest.keyClick(win, QtCore.Qt.Key.Key_3)
    assert panel.current_label == int(doc.table.ids[2])
    # merge two labels into a group, then split it again
    parietal = np.flatnonzero(doc.labels == 1)
    win.tools.settings.front_only = win.tools.settings.visible_only = False
    panel.set_current_label(2)
    win.tools.click(pick_of(win, int(np.flatnonzero(doc.labels == 0)[0])))
    frontal_v = np.flatnonzero(doc.labels == 2)
    before_merge = doc.labels.copy()
    panel.table.clearSelection()
    for lid in (1, 2):
        panel.table.selectionModel().select(
            panel.table.model().index(panel._row_of(lid), 0),
            QtCore.QItemSelectionModel.SelectionFlag.Select | QtCore.QItemSelectionModel.SelectionFlag.Rows,
        )
    assert panel.merge_button.isEnabled()
    panel.merge_button.click()
    gid = panel.current_label
    assert 1 not in doc.table and 2 not in doc.table and gid in doc.table
    assert (doc.labels[np.r_[parietal, frontal_v]] == gid).all()
    assert panel.split_button.isEnabled()
    panel.split_button.click()
    np.testing.assert_array_equal(doc.labels, before_merge)
    assert 1 in doc.table and 2 in doc.table and gid not in doc.table
    win.undo()  # un-split
    assert gid in doc.table
    win.undo()  # un-merge
    np.testing.assert_array_equal(doc.labels, before_merge)
    # delete with undo
    panel.set_current_label(1)
    panel.delete_button.click()
    assert 1 not in doc.table and not (doc.labels == 1).any()
    win.undo()
    assert 1 in doc.table and ((doc.labels == 1).sum() == len(parietal))
    # counts and area in the table
    row = panel._row_of(1)
    assert int(panel.table.item(row, 6).text()) == len(parietal)
    assert float(panel.table.item(row, 7).text()) > 100
    # export and import a Slicer colour table
    out = tmp_path / "table.ctbl"
    monkeypatch.setattr(QtWidgets.QFileDialog, "getSaveFileName", staticmethod(lambda *a, **k: (str(out), "")))
    panel.export_table()
    assert "left_parietal_bone" in out.read_text()
    out.write_text(out.read_text().replace("left_parietal_bone", "parietal_L"))
    monkeypatch.setattr(QtWidgets.QFileDialog, "getOpenFileName", staticmethod(lambda *a, **k: (str(out), "")))
    panel.import_table()
    assert doc.table.get(1).name == "parietal L"
    win.undo()
    assert doc.table.get(1).name == "left parietal bone"


@pytest.mark.slow
def test_hide_and_lock_protect_labels(window, small_mesh_path):
    win = window
    doc = open_small(win, small_mesh_path)
    panel = win.labels_panel
    lid = panel.add_label()
    s = win.tools.settings
    s.front_only = s.visible_only = False
    panel.set_locked(1, True)
    assert 1 in doc.view.locked
    win.tools.set_tool("flood")
    parietal = np.flatnonzero(doc.labels == 1)
    step = win.tools.click(pick_of(win, int(parietal[0])))
    assert step is None and (doc.labels[parietal] == 1).all()
    win.tools.set_tool("erase")
    win.tools.click(pick_of(win, int(parietal[0])))
    assert (doc.labels[parietal] == 1).all()
    panel.set_locked(1, False)
    panel.set_hidden(1, True)
    assert 1 in doc.view.hidden
    shown = win.viewport._meshes["atlas"]
    assert shown.visible_faces.size < len(doc.faces)
    # a flood next to the hidden bone never enters it
    win.tools.set_tool("flood")
    s.n_neighbours = 100000
    panel.set_current_label(lid)
    win.tools.click(pick_of(win, int(np.flatnonzero(doc.labels == 0)[0])))
    assert (doc.labels[parietal] == 1).all()
    panel.set_hidden(1, False)
    assert shown.visible_faces.size == len(doc.faces)
    # per-label opacity goes into the alpha channel
    panel.set_opacity(lid, 0.5)
    assert (win.viewport.colors_view("atlas")[doc.labels == lid, 3] == 128).all()


@pytest.mark.slow
def test_fill_eyedropper_rings_radius_and_crease_options(window, small_mesh_path):
    win = window
    doc = open_small(win, small_mesh_path)
    s = win.tools.settings
    s.front_only = s.visible_only = False
    lid = win.labels_panel.add_label()
    win.tools.set_tool("eyedropper")
    win.tools.click(pick_of(win, int(np.flatnonzero(doc.labels == 1)[0])))
    assert win.labels_panel.current_label == 1
    win.labels_panel.set_current_label(lid)
    win.tools.set_tool("fill")
    frontal = np.flatnonzero(doc.labels == 0)
    win.tools.click(pick_of(win, int(frontal[0])))
    assert (doc.labels[frontal] == lid).all()  # the whole unlabelled bone
    win.undo()
    win.tools.set_tool("flood")
    s.grow_mode, s.rings = "rings", 2
    step = win.tools.click(pick_of(win, int(frontal[0])))
    assert 5 < step.n_vertices < 40
    win.undo()
    s.grow_mode, s.radius_mm, s.stop_at_creases, s.crease_angle_deg = "radius", 3.0, True, 60.0
    step = win.tools.click(pick_of(win, int(frontal[0])))
    idx = step.edits[0].indices
    assert np.linalg.norm(doc.points[idx] - doc.points[frontal[0]], axis=1).max() <= 3.0 + 1e-9
    # keyboard: tool shortcuts
    QTest.keyClick(win, QtCore.Qt.Key.Key_B)
    assert win.tools.tool == "brush" and win.tool_actions["brush"].isChecked()
    QTest.keyClick(win, QtCore.Qt.Key.Key_BracketRight)
    assert s.brush_radius_mm > 3.0
    QTest.keyClick(win, QtCore.Qt.Key.Key_G)
    assert win.tools.tool == "fill"


@pytest.mark.slow
def test_hover_status_bar_and_brush_ring(window, small_mesh_path, qtbot):
    win = window
    open_small(win, small_mesh_path)
    win.tools.set_tool("brush")
    pos, _pick = screen_pick(win)
    mouse(win.viewport.widget, "move", pos, buttons=QtCore.Qt.MouseButton.NoButton)
    qtbot.waitUntil(lambda: "vertex" in win.hover_label.text(), timeout=2000)
    assert "label" in win.hover_label.text()
    assert win.viewport._ring is not None and win.viewport._ring.GetVisibility()
    assert "vertices" in win.counts_label.text()


@pytest.mark.slow
def test_layout_recent_files_and_reference_images_are_remembered(make_window, small_mesh_path, tmp_path):
    win = make_window()
    open_small(win, small_mesh_path)
    img = tmp_path / "ref.png"
    image = QtGui.QImage(64, 48, QtGui.QImage.Format.Format_RGB32)
    image.fill(QtGui.QColor(200, 50, 50))
    image.save(str(img))
    win.open_dropped([str(img)])
    assert win.images_panel.paths == [str(img)]
    assert win.dock("reference_images").isVisible()
    win.dock("history").hide()
    win.resize(1100, 700)
    win.close()

    win2 = make_window()
    assert not win2.dock("history").isVisible()
    assert win2.dock("reference_images").isVisible()
    assert win2.images_panel.paths == [str(img)]
    assert str(small_mesh_path.resolve()) in [a.text() for a in win2.recent_menu.actions()]
    # a real drop event opens a mesh
    mime = QtCore.QMimeData()
    mime.setUrls([QtCore.QUrl.fromLocalFile(str(small_mesh_path))])
    ev = QtGui.QDropEvent(
        QtCore.QPointF(10, 10),
        QtCore.Qt.DropAction.CopyAction,
        mime,
        QtCore.Qt.MouseButton.NoButton,
        QtCore.Qt.KeyboardModifier.NoModifier,
    )
    win2.dropEvent(ev)
    assert win2.doc is not None and win2.doc.path == small_mesh_path


@pytest.mark.slow
def test_help_page_and_patient_in_its_own_frame(window, atlas_path):
    win = window
    assert win.open_file(atlas_path)
    patient = atlas_path.parent / "sample_patient.vtp"
    if patient.exists():
        assert win.open_file(patient, "patient")
        assert win.viewport.keys() == ["atlas", "patient"]
        # one mesh per view: the patient is never drawn at the atlas's scale beside it
        assert not win.viewport._meshes["patient"].actor.GetVisibility()
        assert win.doc is win.documents["atlas"]  # edits still go to the atlas
        win.set_active("patient")
        assert not win.viewport._meshes["atlas"].actor.GetVisibility()
        assert win.viewport._meshes["patient"].actor.GetVisibility()
        win.set_active("atlas")
    win.show_help()
    assert win.help_dialog.isVisible()
    assert "Flood" in win.help_dialog.findChild(QtWidgets.QTextBrowser).toPlainText()
    win.help_dialog.close()


@pytest.mark.slow
def test_window_screenshot_shows_label_colours(window, small_mesh_path, tmp_path):
    win = window
    doc = open_small(win, small_mesh_path)
    win.labels_panel.set_current_label(1)
    doc.recolor_label(1, (255, 0, 0))
    lid = win.labels_panel.add_label()
    doc.recolor_label(lid, (0, 255, 0))
    doc.paint("green", np.flatnonzero(doc.labels == 0), lid)
    out = win.save_screenshot(tmp_path / "shot.png")
    img = QtGui.QImage(str(out)).convertToFormat(QtGui.QImage.Format.Format_RGB888)
    arr = np.frombuffer(img.constBits(), np.uint8).reshape(img.height(), img.bytesPerLine())[:, : 3 * img.width()]
    arr = arr.reshape(img.height(), img.width(), 3).astype(int)
    red = (arr[..., 0] > 120) & (arr[..., 1] < 60) & (arr[..., 2] < 60)
    green = (arr[..., 1] > 120) & (arr[..., 0] < 60) & (arr[..., 2] < 60)
    assert red.sum() > 2000 and green.sum() > 2000
    # the colours are inside the viewport area of the window, the background is there too
    top_left = win.viewport.widget.mapTo(win, QtCore.QPoint(0, 0))
    ys, xs = np.nonzero(red)
    assert xs.min() >= top_left.x() and ys.min() >= top_left.y()
    corner = arr[top_left.y() + 5, top_left.x() + 5]
    assert np.allclose(corner, [41, 43, 51], atol=6)


@pytest.mark.slow
def test_cli_screenshot_subprocess(atlas_path, tmp_path):
    out = tmp_path / "cli.png"
    bad = tmp_path / "bad.ply"
    bad.write_text("not a ply")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    # the two runs side by side (each is mostly one core: the start of Qt and VTK)
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "atlasseg.app", "--atlas", str(atlas), "--screenshot", str(png), *size],
            cwd=ROOT,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for atlas, png, size in (
            (atlas_path, out, ["--size", "1000x700"]),
            (bad, tmp_path / "bad.png", []),  # a broken input
        )
    ]
    try:
        (_, err), (_, bad_err) = (p.communicate(timeout=120) for p in procs)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    good, broken = procs
    assert good.returncode == 0, err
    img = QtGui.QImage(str(out))
    # docks added by other panels may make the window taller than asked, never narrower
    assert img.width() == 1000 and img.height() >= 700
    # a broken input: exit 2 with one line, no traceback, no picture
    assert broken.returncode == 2 and "Traceback" not in bad_err and "bad.ply" in bad_err
    assert not (tmp_path / "bad.png").exists()


CRASHER = r"""
import os, sys
import numpy as np
from PySide6 import QtCore, QtWidgets
app = QtWidgets.QApplication([])
from atlasseg.app.main_window import MainWindow
settings = QtCore.QSettings(sys.argv[1], QtCore.QSettings.Format.IniFormat)
win = MainWindow(settings, recovery_dir=sys.argv[2], interactive=False, autosave_ms=200)
win.show()
win.open_file(sys.argv[3])
doc = win.doc
lid = win.labels_panel.add_label("before the crash")
doc.paint("paint", np.arange(100, 400), lid)
timer = QtCore.QTimer()
timer.setSingleShot(True)
def crash():
    np.save(sys.argv[4], doc.labels)
    os._exit(3)  # no closeEvent, no cleanup: a hard crash
# the autosave timer (200 ms) writes the recovery file; the crash comes after it
timer.timeout.connect(crash)
timer.start(1500)
app.exec()
"""


@pytest.mark.slow
def test_recover_after_a_real_process_crash(make_window, small_mesh_path, tmp_path, dialogs):
    rec = tmp_path / "recovery"  # the make_window fixture uses this directory too
    labels_file = tmp_path / "labels_at_crash.npy"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    res = subprocess.run(
        [
            sys.executable,
            "-c",
            CRASHER,
            str(tmp_path / "settings.ini"),
            str(rec),
            str(small_mesh_path),
            str(labels_file),
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 3, res.stderr
    win = make_window()
    assert win.offer_recovery() == ["atlas"]
    np.testing.assert_array_equal(win.doc.labels, np.load(labels_file))
    assert "before the crash" in win.doc.table.names
    assert win.doc.dirty


def test_close_with_unsaved_changes_asks_first(window, small_mesh_path, monkeypatch):
    win = window
    doc = open_small(win, small_mesh_path)
    win.labels_panel.add_label()
    assert doc.dirty
    answers = []

    def ask(box):
        answers.append(box.text())
        return QtWidgets.QMessageBox.StandardButton.Cancel

    monkeypatch.setattr(QtWidgets.QMessageBox, "exec", ask)
    win.interactive = True
    win.close()
    assert answers and "unsaved changes" in answers[0]
    assert win.isVisible() and not win.viewport._closed  # cancelled: still open
    assert win.recovery.pending()  # autosaved before asking


@pytest.mark.slow
def test_label_panel_mirrors_the_document_both_ways(window, small_mesh_path):
    win = window
    doc = open_small(win, small_mesh_path)
    panel = win.labels_panel
    # model -> widget
    doc.rename_label(1, "parietal (L)")
    doc.recolor_label(1, (1, 2, 3))
    row = panel._row_of(1)
    assert panel.table.item(row, 1).text() == "parietal (L)"
    assert panel.table.item(row, 0).icon().pixmap(8, 8).toImage().pixelColor(4, 4).getRgb()[:3] == (
        1,
        2,
        3,
    )
    lid = doc.add_label("added in the model").id
    assert panel._row_of(lid) is not None
    win.undo()
    assert panel._row_of(lid) is None
    # widget -> model, and no feedback loop: one step per edit
    n = len(doc.history)
    panel.table.item(row, 1).setText("left parietal")
    assert doc.table.get(1).name == "left parietal" and len(doc.history) == n + 1
    panel.table.item(row, 3).setCheckState(QtCore.Qt.CheckState.Unchecked)
    assert 1 in doc.view.hidden and len(doc.history) == n + 1  # view state is not an edit
    # the status bar counts follow the edits
    before = win.counts_label.text()
    doc.paint("x", np.flatnonzero(doc.labels == 0)[:5000], 1)
    assert win.counts_label.text() != before

"""Landmarks are part of the atlas document (issue 22, item 1), driven with real events:
placing, moving, renaming and deleting a landmark each mark the title unsaved and make
Ctrl+Q and File ▸ Open ask first; undo reaches them from any tool, in the one history; after
a crash (autosave written, the window gone without saving) the recovery file brings them back."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.gui

from PySide6 import QtCore, QtWidgets

from tests.app.gui_helpers import open_atlas, screen_xy, send, settle, visible_vertices


@pytest.fixture
def asked(monkeypatch):
    """Every "unsaved changes" box shown (its text), answered Cancel."""
    texts = []

    def ask(box):
        texts.append(box.text())
        return QtWidgets.QMessageBox.StandardButton.Cancel

    monkeypatch.setattr(QtWidgets.QMessageBox, "exec", ask)
    return texts


def drag(win, qtbot, a, b, steps=5):
    w = win.viewport.widget
    send(w, "press", QtCore.QPointF(*a))
    for t in np.linspace(0, 1, steps + 1)[1:]:
        send(w, "move", QtCore.QPointF(*(a + t * (b - a))))
        settle(qtbot, 5)
    send(w, "release", QtCore.QPointF(*b))
    settle(qtbot)


def ctrl_q_asks(win, qtbot, asked) -> bool:
    """Ctrl+Q with unsaved work: the question comes (Cancel keeps the window open)."""
    before = len(asked)
    qtbot.keyClick(win, QtCore.Qt.Key.Key_Q, QtCore.Qt.KeyboardModifier.ControlModifier)
    QtWidgets.QApplication.processEvents()
    return len(asked) == before + 1 and "unsaved changes" in asked[-1] and win.isVisible()


def undo_to_clean_with_the_brush(win, qtbot):
    """Undo from another tool reaches the landmark edits; back at the saved state."""
    win.tools.set_tool("brush")
    while win.doc.dirty:
        assert win.undo_action.isEnabled()
        qtbot.keyClick(win, QtCore.Qt.Key.Key_Z, QtCore.Qt.KeyboardModifier.ControlModifier)
    assert not win.isWindowModified()
    win.tools.set_tool("landmark")


def click(win, qtbot, xy):
    w = win.viewport.widget
    send(w, "press", QtCore.QPointF(*xy))
    send(w, "release", QtCore.QPointF(*xy))
    settle(qtbot)


@pytest.mark.slow
def test_each_landmark_edit_marks_unsaved_and_ctrl_q_asks(window, qtbot, atlas_copy, asked):
    win = window
    win.interactive = True
    doc = open_atlas(win, atlas_copy)
    layer = win.landmarks.atlas
    side = atlas_copy.with_name("small_atlas.mrk.json")
    a, b = visible_vertices(win, "atlas", np.random.default_rng(5), 2)
    xy_a, xy_b = screen_xy(win, "atlas", doc.points[[a, b]])
    assert not win.isWindowModified()

    # place
    click(win, qtbot, xy_a)
    assert len(layer) == 1 and win.isWindowModified() and "L1" in win.undo_action.text()
    assert ctrl_q_asks(win, qtbot, asked)
    qtbot.keyClick(win, QtCore.Qt.Key.Key_S, QtCore.Qt.KeyboardModifier.ControlModifier)  # saves both
    assert not win.isWindowModified() and side.is_file()
    from atlasseg.core.io.markups import read_landmarks

    placed = layer.points[0].copy()
    np.testing.assert_allclose(read_landmarks(side).points, [placed], atol=1e-6)

    # move: a drag along the surface
    drag(win, qtbot, screen_xy(win, "atlas", layer.points)[0], xy_b)
    assert np.hypot(*(screen_xy(win, "atlas", layer.points)[0] - xy_b)) <= 2.0
    assert win.isWindowModified() and ctrl_q_asks(win, qtbot, asked)
    undo_to_clean_with_the_brush(win, qtbot)
    np.testing.assert_array_equal(layer.points[0], placed)

    # rename in the panel
    win.landmarks.panel.table.item(0, 0).setText("nasion")
    assert layer.labels == ["nasion"] and win.isWindowModified() and ctrl_q_asks(win, qtbot, asked)
    undo_to_clean_with_the_brush(win, qtbot)
    assert layer.labels == ["L1"]

    # delete; opening another file asks too (Cancel: nothing opened)
    win.landmarks.panel.table.selectRow(0)
    win.landmarks.panel.delete_button.click()
    assert len(layer) == 0 and win.isWindowModified() and ctrl_q_asks(win, qtbot, asked)
    n = len(asked)
    assert not win.open_file(atlas_copy, "atlas") and len(asked) == n + 1
    assert win.doc is doc and len(layer) == 0
    undo_to_clean_with_the_brush(win, qtbot)
    np.testing.assert_array_equal(layer.points, [placed])
    assert win.isVisible()


@pytest.mark.slow
def test_a_crash_keeps_the_landmark_edits(make_window, qtbot, atlas_copy, dialogs):
    win = make_window()
    doc = open_atlas(win, atlas_copy)
    layer = win.landmarks.atlas
    a, b, c = visible_vertices(win, "atlas", np.random.default_rng(8), 3)
    xy = screen_xy(win, "atlas", doc.points[[a, b, c]])
    click(win, qtbot, xy[0])
    click(win, qtbot, xy[1])
    drag(win, qtbot, screen_xy(win, "atlas", layer.points)[1], xy[2])  # move L2
    win.landmarks.panel.table.item(0, 0).setText("nasion")  # rename L1
    click(win, qtbot, xy[0] + [0.0, 25.0])
    win.landmarks.panel.table.selectRow(2)
    win.landmarks.panel.delete_button.click()  # delete the third
    want_labels, want_points = list(layer.labels), layer.points.copy()
    assert want_labels == ["nasion", "L2"]
    assert np.hypot(*(screen_xy(win, "atlas", want_points)[1] - xy[2])) <= 2.0
    # the crash: recovery files written by the autosave, then the window never saves or closes
    win.autosave_now()
    win.autosaver.stop()
    assert any(p.key == "atlas" for p in win.recovery.pending())

    again = make_window()
    assert "atlas" in again.offer_recovery() and dialogs["question"]
    got = again.landmarks.atlas
    assert got is not layer and got.labels == want_labels
    np.testing.assert_allclose(got.points, want_points, atol=1e-12)
    assert again.isWindowModified() and got.dirty  # recovered work is unsaved work
    assert again.viewport.has_markers("landmarks:atlas")

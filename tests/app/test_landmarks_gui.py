"""The landmarks layer with real mouse events: the Landmark tool places a landmark under the
cursor (within 2 px) on the surface, drags it along the surface, undo / redo step through
the named landmark edits, rename and delete in the panel are undoable, Save writes
``<atlas stem>.mrk.json`` beside the atlas and reopening the atlas reads it back."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.gui

from PySide6 import QtCore

from tests.app.gui_helpers import open_atlas, screen_xy, send, settle, visible_vertices

PIXEL_TOL = 2.0


def click(win, qtbot, xy):
    w = win.viewport.widget
    pos = QtCore.QPointF(*xy)
    send(w, "press", pos)
    send(w, "release", pos)
    settle(qtbot)


@pytest.mark.slow
def test_place_drag_undo_rename_delete_save_reopen(window, qtbot, atlas_copy):
    win = window
    doc = open_atlas(win, atlas_copy)
    layer = win.landmarks.atlas
    assert len(layer) == 0 and win.dock_has_content("landmarks")
    rng = np.random.default_rng(3)
    a, b = visible_vertices(win, "atlas", rng, 2)
    xy_a, xy_b = screen_xy(win, "atlas", doc.points[[a, b]])

    # place: the new landmark projects under the cursor and lies on the surface
    click(win, qtbot, xy_a)
    assert len(layer) == 1 and layer.labels == ["L1"]
    got = screen_xy(win, "atlas", layer.points)[0]
    assert np.hypot(*(got - xy_a)) <= PIXEL_TOL
    assert np.linalg.norm(layer.points[0] - doc.points[a]) < 3 * np.median(
        np.linalg.norm(doc.points[doc.faces[:, 0]] - doc.points[doc.faces[:, 1]], axis=1)
    )
    assert win.viewport.has_markers("landmarks:atlas")
    first = layer.points[0].copy()

    # drag it to b, along the surface: one step
    w = win.viewport.widget
    send(w, "press", QtCore.QPointF(*got))
    for t in np.linspace(0, 1, 6)[1:]:
        send(w, "move", QtCore.QPointF(*(got + t * (xy_b - got))))
        settle(qtbot, 5)
    send(w, "release", QtCore.QPointF(*xy_b))
    settle(qtbot)
    moved = screen_xy(win, "atlas", layer.points)[0]
    assert len(layer) == 1 and np.hypot(*(moved - xy_b)) <= PIXEL_TOL
    assert layer.undo_name == "Move landmark 'L1'"
    assert win.undo_action.isEnabled() and "Move landmark" in win.undo_action.text()

    # undo: back to where it was placed, then gone; redo brings it back
    win.undo_action.trigger()
    assert np.allclose(layer.points[0], first)
    win.undo_action.trigger()
    assert len(layer) == 0
    win.redo_action.trigger()
    assert len(layer) == 1 and np.allclose(layer.points[0], first)
    assert doc.history.undo_name == "Place landmark 'L1'"  # one history: the document's

    # rename in the table, delete, undo the delete
    panel = win.landmarks.panel
    assert panel.table.rowCount() == 1
    panel.table.item(0, 0).setText("nasion")
    assert layer.labels == ["nasion"] and layer.undo_name.startswith("Rename")
    panel.table.selectRow(0)
    panel.delete_button.click()
    assert len(layer) == 0 and panel.table.rowCount() == 0
    win.undo_action.trigger()
    assert layer.labels == ["nasion"] and np.allclose(layer.points[0], first)

    # save beside the atlas; reopen reads it back
    assert layer.dirty
    panel.save_button.click()
    side = atlas_copy.with_name("small_atlas.mrk.json")
    assert side.is_file() and not layer.dirty
    win.open_file(side.with_name("small_atlas.vtp"), "atlas")  # a fresh document
    again = win.landmarks.atlas
    assert again is not layer and again.labels == ["nasion"]
    assert np.allclose(again.points, first, atol=1e-6)
    assert panel.table.item(0, 0).text() == "nasion"


@pytest.mark.slow
def test_click_off_the_surface_places_nothing(window, qtbot, atlas_copy):
    win = window
    open_atlas(win, atlas_copy)
    click(win, qtbot, (5.0, 5.0))  # the background corner
    assert len(win.landmarks.atlas) == 0


@pytest.mark.slow
def test_bundled_atlas_landmarks_are_shown(window):
    from atlasseg.core.bundled import default_atlas
    from atlasseg.core.io.markups import landmark_sidecar, read_landmarks

    side = landmark_sidecar(default_atlas())
    assert side is not None, "the bundled atlas ships its landmarks: resources/skull_atlas.mrk.json"
    want = read_landmarks(side)
    assert len(want) >= 3
    assert window.open_file(default_atlas(), "atlas")
    layer = window.landmarks.atlas
    assert layer.labels == list(want.labels) and np.allclose(layer.points, want.points)
    assert window.viewport.has_markers("landmarks:atlas")
    table = window.landmarks.panel.table
    assert table.rowCount() == len(want) and not layer.dirty
    assert [table.item(r, 0).text() for r in range(table.rowCount())] == list(want.labels)
    assert table.item(0, 1).text() == f"{want.points[0, 0]:.2f}"
    assert "skull_atlas.mrk.json" in window.landmarks.panel.title.text()

"""Landmark picking with depth (issue 22, item 2), with real mouse events on the bundled atlas
and its 16 landmarks: in each of the 6 standard views, a 30 px drag that starts over a
landmark hidden behind the bone moves nothing (the camera turns instead, and the status bar
says why), a drag over a visible one moves it; hidden landmarks are drawn apart, without their
names; the toolbar toggle hides and shows them all; a click that places nothing says why.

Which landmarks are hidden is decided here from the z-buffer (the landmarks' own markers
switched off): a landmark is hidden when the bone seen at its pixel, and at the 8 around it,
is more than 5 mm nearer to the eye; visible when the bone seen at its pixel is within 1.5 mm
of it. Landmarks in between are not judged."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.gui

from PySide6 import QtCore, QtWidgets

from tests.app.gui_helpers import screen_xy, send, settle

VIEWS = ("front", "back", "left", "right", "top", "bottom")
DRAG_PX = 30.0
HIDDEN_MM, VISIBLE_MM = 5.0, 1.5


def open_bundled(win):
    from atlasseg.core.bundled import default_atlas

    assert win.open_file(default_atlas(), "atlas")
    # no reference render at each camera change (~1 s each with software GL); hidden after
    # the open, which shows the dock again now that it has something to show
    win.dock("reference_images").hide()
    QtWidgets.QApplication.processEvents()
    assert not win.images_panel.isVisible()
    win.tools.set_tool("landmark")
    return win.workspace.get("atlas")


def set_view(win, qtbot, name):
    win.viewport.view_preset(name)
    win.tools.invalidate()
    # the markers follow the camera VISIBILITY_DELAY_MS after the render that moved it
    qtbot.waitUntil(lambda: not win.landmarks._vis_timer.isActive(), timeout=5000)
    QtWidgets.QApplication.processEvents()


def camera_state(vp):
    cam = vp.camera
    return (cam.GetPosition(), cam.GetFocalPoint(), cam.GetViewUp(), cam.GetViewAngle(), cam.GetParallelScale())


def surface_depths(win, points):
    """(k,) distance from the eye to the landmark minus that to the bone drawn at its pixel,
    the smallest over the 3 x 3 pixels around it, and the same at the pixel itself."""
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkCommonCore import vtkFloatArray

    vp = win.viewport
    win.landmarks.set_shown(False)
    vp.render()
    rw, ren = vp.plotter.render_window, vp.plotter.renderer
    wd, hd = rw.GetSize()
    buf = vtkFloatArray()
    rw.GetZbufferData(0, 0, wd - 1, hd - 1, buf)
    z = vtk_to_numpy(buf).reshape(hd, wd)
    win.landmarks.set_shown(True)
    eye = np.array(vp.camera.GetPosition())
    world = np.asarray(points) + vp.offset("atlas")
    disp = vp.world_to_display("atlas", points)
    lead_min, lead_mid = [], []
    for p, (x, y, _d) in zip(world, disp):
        xi, yi = int(round(x)), int(round(y))
        leads = []
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                xx, yy = np.clip(xi + dx, 0, wd - 1), np.clip(yi + dy, 0, hd - 1)
                if z[yy, xx] >= 1.0:  # background: nothing in front
                    leads.append(-np.inf)
                    continue
                ren.SetDisplayPoint(float(xx), float(yy), float(z[yy, xx]))
                ren.DisplayToWorld()
                w = np.array(ren.GetWorldPoint())
                s = w[:3] / w[3]
                leads.append(np.linalg.norm(p - eye) - np.linalg.norm(s - eye))
        lead_min.append(min(leads))
        lead_mid.append(leads[4])
    return np.array(lead_min), np.array(lead_mid)


def drag(win, qtbot, start, end, steps=3):
    w = win.viewport.widget
    send(w, "press", QtCore.QPointF(*start))
    for t in np.linspace(0, 1, steps + 1)[1:]:
        send(w, "move", QtCore.QPointF(*(start + t * (end - start))))
        settle(qtbot, 5)
    send(w, "release", QtCore.QPointF(*end))
    settle(qtbot)


@pytest.mark.slow
def test_a_grab_takes_only_a_visible_landmark_in_six_views(window, qtbot):
    from atlasseg.app.landmarks import GRAB_PX

    win = window
    doc = open_bundled(win)
    layer = win.landmarks.atlas
    assert len(layer) == 16
    vp = win.viewport
    w, h = vp.widget.width(), vp.widget.height()
    centre = np.array([w / 2, h / 2])
    tried = {"hidden": 0, "visible": 0}
    for view in VIEWS:
        set_view(win, qtbot, view)
        seen_from = camera_state(vp)
        lead_min, lead_mid = surface_depths(win, layer.points)
        xy = screen_xy(win, "atlas", layer.points)
        inside = (xy[:, 0] > 40) & (xy[:, 0] < w - 40) & (xy[:, 1] > 40) & (xy[:, 1] < h - 40)
        hidden = inside & (lead_min > HIDDEN_MM)
        visible = inside & (np.abs(lead_mid) < VISIBLE_MM)
        # the markers: the hidden ones apart and without names, the visible ones with them
        drawn_hidden = win.landmarks._hidden_now["landmarks:atlas"]
        assert not (drawn_hidden & visible).any(), f"{view}: a visible landmark drawn as hidden"
        assert (drawn_hidden[hidden]).all(), f"{view}: a hidden landmark drawn with its name"
        assert vp.has_markers("landmarks:atlas:hidden") == bool(drawn_hidden.any())
        for i in range(len(layer)):
            others = np.delete(np.arange(len(layer)), i)
            crowded = (np.hypot(*(xy[others] - xy[i]).T) < GRAB_PX + 4).any()
            if crowded or not (hidden[i] or visible[i]):
                continue
            before = layer.points.copy()
            n_steps = len(doc.history)
            toward = centre - xy[i]
            end = xy[i] + toward / (np.linalg.norm(toward) or 1.0) * DRAG_PX
            drag(win, qtbot, xy[i], end)
            if hidden[i]:
                tried["hidden"] += 1
                assert np.array_equal(layer.points, before), f"{view}: hidden {layer.labels[i]} was grabbed"
                assert len(doc.history) == n_steps
                set_view(win, qtbot, view)  # the drag turned the camera
            else:
                tried["visible"] += 1
                moved = np.linalg.norm(layer.points - before, axis=1)
                assert moved[i] > 1.0 and np.count_nonzero(moved) == 1, f"{view}: {layer.labels[i]} not moved"
                assert doc.history.undo_name == f"Move landmark '{layer.labels[i]}'"
                win.undo()
                assert np.array_equal(layer.points, before)
                if camera_state(vp) != seen_from:  # (a landmark's drag leaves the camera alone)
                    set_view(win, qtbot, view)
    # every view sees some landmarks and hides others: both kinds were tried many times
    assert tried["hidden"] >= 20 and tried["visible"] >= 15, tried
    assert not doc.dirty


@pytest.mark.slow
def test_a_press_over_a_hidden_landmark_says_why(window, qtbot):
    win = window
    open_bundled(win)
    layer = win.landmarks.atlas
    set_view(win, qtbot, "front")
    lead_min, _ = surface_depths(win, layer.points)
    i = layer.labels.index("lambda")  # at the back of the skull
    assert lead_min[i] > 50.0
    xy = screen_xy(win, "atlas", layer.points[[i]])[0]
    before = layer.points.copy()
    drag(win, qtbot, xy, xy + [0.0, DRAG_PX])
    assert np.array_equal(layer.points, before)
    assert "'lambda' is behind the surface" in win.statusBar().currentMessage()


@pytest.mark.slow
def test_toggle_and_clicks_that_place_nothing(window, qtbot, case_files):
    win = window
    open_bundled(win)
    layer = win.landmarks.atlas
    vp = win.viewport
    set_view(win, qtbot, "left")
    act = win.landmarks.toggle_action
    assert act.isCheckable() and act.isChecked() and act in win.toolbar.actions()
    act.trigger()  # hide: no markers, no names
    assert not vp.has_markers("landmarks:atlas") and not vp.has_markers("landmarks:atlas:hidden")
    centre = QtCore.QPointF(vp.widget.width() / 2, vp.widget.height() / 2)
    assert vp.pick(centre.x(), centre.y()) is not None
    n = len(layer)
    for kind in ("press", "release"):
        send(vp.widget, kind, centre)
    settle(qtbot)
    assert len(layer) == n and "landmarks are hidden" in win.statusBar().currentMessage()
    act.trigger()  # shown again
    assert vp.has_markers("landmarks:atlas")
    # the background: nothing under the cursor
    for kind in ("press", "release"):
        send(vp.widget, kind, QtCore.QPointF(5.0, 5.0))
    settle(qtbot)
    assert len(layer) == n and "nothing under the cursor" in win.statusBar().currentMessage()
    # the patient edited: landmarks go on the atlas
    assert win.open_file(case_files["patient"], "patient")
    win.set_active("patient")
    win.tools.set_tool("landmark")
    centre = QtCore.QPointF(vp.widget.width() / 2, vp.widget.height() / 2)
    for kind in ("press", "release"):
        send(vp.widget, kind, centre)
    settle(qtbot)
    assert len(layer) == n and "landmarks go on the atlas" in win.statusBar().currentMessage()

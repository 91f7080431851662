"""Every paint tool acts under the cursor: real mouse events at vertices' screen projections.

Each test projects visible mesh vertices to the screen, sends press / move / release events
through the interactor widget at the default window size (1400x900) and checks the result
where the user sees it: the picked vertex is under the cursor (that vertex, or one projecting
within 2 px), the flood contains it, a stroke paints only within the brush radius of the
cursor path, the eraser removes it, the eyedropper reports that label and the ring is centred
on the cursor. Covered: the bundled atlas (mm), a segmented result in its own units (the
sample patient, ~14 units across) and, in a subprocess, a device pixel ratio of 2.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.gui

from PySide6 import QtCore, QtWidgets

from tests.app.gui_helpers import NOBUTTON, screen_xy, send, settle, visible_vertices
from tests.helpers import ROOT

PIXEL_TOL = 2.0  # logical px


def hover_pick(win, qtbot, pos: QtCore.QPointF):
    """Move the mouse (no button) to ``pos`` and return what the tools picked there."""
    with qtbot.waitSignal(win.tools.hovered, timeout=2000) as blocker:
        send(win.viewport.widget, "move", pos, held=NOBUTTON)
    return blocker.args[0]


def under_cursor(win, key, vertex: int, cursor: np.ndarray) -> bool:
    xy = screen_xy(win, key, win.workspace.get(key).points[[vertex]])[0]
    return float(np.hypot(*(xy - cursor))) <= PIXEL_TOL


def open_at_default_size(win, path, key="atlas"):
    win.resize(1400, 900)
    QtWidgets.QApplication.processEvents()
    assert win.open_file(path, key)
    # no render of the reference atlas at each new label (~1 s each with software GL)
    win.dock("reference_images").hide()
    QtWidgets.QApplication.processEvents()
    assert not win.images_panel.isVisible()
    win.viewport.view_preset("left")
    win.viewport.reset_camera()
    win.tools.invalidate()
    return win.workspace.get(key)


@pytest.fixture
def segmented_result(tmp_path, sample_segmented):
    """The sample patient in its own units, labelled by the bundled atlas (a real run)."""
    from atlasseg.core.io import write_mesh

    path = tmp_path / "segmented.vtp"
    write_mesh(sample_segmented.mesh, path)
    return path


def check_every_tool(win, qtbot, key: str, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    doc = win.workspace.get(key)
    w = win.viewport.widget
    report = {}

    # 1. hover picks: the vertex under the cursor, within 2 px
    targets = visible_vertices(win, key, rng, 60)
    xy = screen_xy(win, key, doc.points[targets])
    misses, dists = [], []
    for v, p in zip(targets, xy):
        pick = hover_pick(win, qtbot, QtCore.QPointF(*p))
        assert pick is not None, f"nothing picked at the projection of vertex {v}"
        assert pick.key == key
        d = float(np.hypot(*(screen_xy(win, key, doc.points[[pick.vertex]])[0] - p)))
        dists.append(d)
        if pick.vertex != v and d > PIXEL_TOL:
            misses.append((int(v), pick.vertex, d))
    assert not misses, f"{len(misses)} of {len(targets)} picks off the cursor: {misses[:5]}"
    report["median_px"] = float(np.median(dists))

    # 2. flood: a click floods a region containing the vertex under the cursor
    win.tools.set_tool("flood")
    win.tools.settings.grow_mode = "neighbours"
    win.tools.settings.n_neighbours = 200
    lid = win.labels_panel.add_label()
    v = int(targets[0])
    p = QtCore.QPointF(*xy[0])
    before = doc.labels.copy()
    send(w, "press", p)
    send(w, "release", p)
    settle(qtbot)
    flooded = np.flatnonzero((doc.labels == lid) & (before != lid))
    assert 150 <= len(flooded) <= 201
    assert v in flooded or any(under_cursor(win, key, int(u), xy[0]) for u in flooded)

    # 3. brush: a stroke paints only within the brush radius of the cursor path
    win.tools.set_tool("brush")
    lid2 = win.labels_panel.add_label()
    radius = win.tools.settings.brush_radius_mm
    a, b = xy[1], xy[1] + np.array([60.0, 25.0])
    path = np.array([a + (b - a) * t for t in np.linspace(0, 1, 13)])
    before = doc.labels.copy()
    send(w, "press", QtCore.QPointF(*path[0]))
    for q in path[1:]:
        send(w, "move", QtCore.QPointF(*q))
        settle(qtbot, 25)
    send(w, "release", QtCore.QPointF(*path[-1]))
    settle(qtbot)
    painted = np.flatnonzero((doc.labels == lid2) & (before != lid2))
    assert len(painted) > 0, "the stroke painted nothing"
    # the radius in px at the stroke's depth: project a world-space offset of one radius
    vp = win.viewport
    right = np.cross(vp.view_direction(), np.array(vp.camera.GetViewUp()))
    right /= np.linalg.norm(right)
    pts = doc.points[painted]
    pxy = screen_xy(win, key, pts)
    r_px = np.linalg.norm(screen_xy(win, key, pts + radius * right) - pxy, axis=1)
    seg = b - a
    t = np.clip(((pxy - a) @ seg) / (seg @ seg), 0, 1)
    off_path = np.linalg.norm(pxy - (a + t[:, None] * seg), axis=1)
    report["stroke_max_px"], report["radius_px"] = float(off_path.max()), float(r_px.max())
    worst = int(np.argmax(off_path - r_px))
    assert (off_path <= 1.1 * r_px + PIXEL_TOL).all(), (off_path[worst], r_px[worst])
    assert np.median(off_path) <= 0.75 * np.median(r_px)

    # 4. eraser: the same stroke removes what the brush painted
    win.tools.set_tool("erase")
    send(w, "press", QtCore.QPointF(*path[0]))
    for q in path[1:]:
        send(w, "move", QtCore.QPointF(*q))
        settle(qtbot, 25)
    send(w, "release", QtCore.QPointF(*path[-1]))
    settle(qtbot)
    assert (doc.labels[painted] == 0).mean() >= 0.95

    # 5. eyedropper: reports the label of the vertex under the cursor
    win.tools.set_tool("eyedropper")
    for v, p in zip(targets[5:15], xy[5:15]):
        pos = QtCore.QPointF(*p)
        with qtbot.waitSignal(win.tools.label_picked, timeout=2000) as blocker:
            send(w, "press", pos)
            send(w, "release", pos)
        got = blocker.args[0]
        ok = got == doc.labels[v]
        if not ok:  # a neighbour under the cursor with another label
            near = doc.adjacency[v].indices
            ok = any(doc.labels[u] == got and under_cursor(win, key, int(u), p) for u in near)
        assert ok, f"eyedropper said {got} over vertex {v} (label {doc.labels[v]})"

    # 6. the brush ring is drawn around the cursor
    win.tools.set_tool("brush")
    p = xy[20]
    hover_pick(win, qtbot, QtCore.QPointF(*p))
    ring = vp._ring_poly.points - vp.offset(key)
    centre_xy = screen_xy(win, key, ring).mean(axis=0)
    assert np.hypot(*(centre_xy - p)) <= 3 * PIXEL_TOL
    return report


@pytest.mark.slow
def test_atlas_every_tool_acts_under_the_cursor(window, qtbot, default_atlas_path):
    open_at_default_size(window, default_atlas_path)
    check_every_tool(window, qtbot, "atlas", seed=1)


@pytest.mark.slow
def test_segmented_result_in_own_units_every_tool_under_the_cursor(window, qtbot, segmented_result):
    doc = open_at_default_size(window, segmented_result)
    lo, hi = doc.mesh.bounds()
    assert float(np.linalg.norm(hi - lo)) < 100  # its own units, not mm
    check_every_tool(window, qtbot, "atlas", seed=2)


@pytest.mark.slow
def test_device_pixel_ratio_2(tmp_path):
    """The atlas test again in a fresh process with QT_SCALE_FACTOR=2."""
    env = dict(os.environ, QT_SCALE_FACTOR="2", ATLASSEG_PICK_DPR2="1")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            f"{__file__}::test_atlas_at_ratio_2_in_subprocess",
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=280,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert "1 passed" in proc.stdout


@pytest.mark.skipif(
    os.environ.get("ATLASSEG_PICK_DPR2") != "1",
    reason="runs only inside test_device_pixel_ratio_2's subprocess",
)
def test_atlas_at_ratio_2_in_subprocess(window, qtbot, default_atlas_path):
    assert window.viewport.plotter.devicePixelRatioF() == 2.0
    open_at_default_size(window, default_atlas_path)
    check_every_tool(window, qtbot, "atlas", seed=3)

"""One render per action (issue 22, item 4): a flood click, a brush dab and the end of a stroke,
sent as real mouse events, each make exactly one render of the window (counted through the
render window's vtkCommand.RenderEvent). The level of detail follows the measured frame time."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.gui

from PySide6 import QtCore
from vtkmodules.vtkCommonCore import vtkCommand

from tests.app.gui_helpers import screen_xy, send, settle, visible_vertices


class RenderCounter:
    """Counts the renders of ``viewport``'s render window."""

    def __init__(self, viewport) -> None:
        self.window = viewport.plotter.render_window
        self.count = 0
        self._tag = self.window.AddObserver(vtkCommand.RenderEvent, self._seen)

    def _seen(self, *_args) -> None:
        self.count += 1

    def take(self) -> int:
        n, self.count = self.count, 0
        return n

    def close(self) -> None:
        self.window.RemoveObserver(self._tag)


@pytest.fixture
def editor(window, small_mesh_path, qtbot):
    win = window
    assert win.open_file(small_mesh_path)
    win.viewport.view_preset("left")
    win.tools.invalidate()
    settle(qtbot, 100)
    counter = RenderCounter(win.viewport)
    yield win, counter
    counter.close()


def _spots(win, count: int, seed: int) -> list[QtCore.QPointF]:
    rng = np.random.default_rng(seed)
    doc = win.doc
    verts = visible_vertices(win, "atlas", rng, count)
    return [QtCore.QPointF(*xy) for xy in screen_xy(win, "atlas", doc.points[verts])]


@pytest.mark.slow
@pytest.mark.parametrize("slow", [False, True])
def test_flood_click_renders_once(editor, qtbot, monkeypatch, slow):
    """Also when frames are slow: the press shows the proxy, the click renders the full mesh once."""
    import atlasseg.app.viewport as viewport

    win, counter = editor
    doc = win.doc
    if slow:
        monkeypatch.setattr(viewport, "LOD_MIN_FACES", 1000)
        monkeypatch.setattr(viewport, "LOD_FRAME_MS", -1.0)
        win.viewport.lod_faces = 4000
    lid = win.labels_panel.add_label()
    win.tools.set_tool("flood")
    win.tools.settings.n_neighbours = 40
    spots = _spots(win, 4, seed=3)  # (this renders: before the count starts)
    settle(qtbot, 60)
    counter.take()
    for k, pos in enumerate(spots):
        before = np.count_nonzero(doc.labels == lid)
        send(win.viewport.widget, "press", pos)
        send(win.viewport.widget, "release", pos, held=QtCore.Qt.MouseButton.NoButton)
        settle(qtbot, 60)  # the camera control's deferred work and any timers
        assert np.count_nonzero(doc.labels == lid) > before, f"click {k} painted nothing"
        assert counter.take() == 1, f"click {k}"
        assert win.viewport._meshes["atlas"].actor.GetVisibility()  # the full mesh, not the proxy
    # a click on the background paints nothing and draws nothing new
    corner = QtCore.QPointF(3, 3)
    send(win.viewport.widget, "press", corner)
    send(win.viewport.widget, "release", corner, held=QtCore.Qt.MouseButton.NoButton)
    settle(qtbot, 60)
    assert counter.take() <= 1


@pytest.mark.slow
@pytest.mark.parametrize("slow", [False, True])
def test_brush_dab_and_stroke_end_render_once(editor, qtbot, monkeypatch, slow):
    """Each dab renders once; the stroke's end renders once when the stroke drew the proxy
    (the full mesh comes back), and not at all when the last dab's frame is already final."""
    import atlasseg.app.viewport as viewport

    win, counter = editor
    doc = win.doc
    if slow:  # frames measured slow: the stroke draws the proxy
        monkeypatch.setattr(viewport, "LOD_MIN_FACES", 1000)
        monkeypatch.setattr(viewport, "LOD_FRAME_MS", -1.0)
        win.viewport.lod_faces = 4000
    lid = win.labels_panel.add_label()
    win.tools.set_tool("brush")
    win.tools.settings.brush_radius_mm = 3.0
    a, b, c = _spots(win, 3, seed=5)
    w = win.viewport.widget
    settle(qtbot, 60)
    counter.take()
    send(w, "press", a)
    settle(qtbot, 60)
    assert counter.take() == 1  # the first dab
    n0 = np.count_nonzero(doc.labels == lid)
    for pos in (b, c):
        send(w, "move", pos)
        settle(qtbot, 60)  # one coalesced move: its dabs, the recolour and the ring
        assert counter.take() == 1
    assert np.count_nonzero(doc.labels == lid) > n0
    send(w, "release", c, held=QtCore.Qt.MouseButton.NoButton)
    settle(qtbot, 60)
    assert counter.take() == (1 if slow else 0)  # the stroke's end
    assert win.viewport._meshes["atlas"].actor.GetVisibility()
    assert len(doc.history) >= 2 and doc.history.undo_name.startswith("Brush")


@pytest.mark.slow
def test_level_of_detail_follows_frame_time(editor, qtbot, monkeypatch):
    """A fast frame: the full mesh is drawn while the camera moves; a slow one: the proxy."""
    import atlasseg.app.viewport as viewport

    win, _counter = editor
    vp = win.viewport
    monkeypatch.setattr(viewport, "LOD_MIN_FACES", 1000)  # the two bones count as big enough
    vp.lod_faces = 4000
    vp.frame_ms = 5.0
    vp.begin_interaction()
    assert vp._meshes["atlas"].actor.GetVisibility() and vp._meshes["atlas"].proxy is None
    vp.end_interaction()
    vp.frame_ms = 10 * viewport.LOD_FRAME_MS
    vp.begin_interaction()
    shown = vp._meshes["atlas"]
    assert shown.proxy is not None and shown.proxy.actor.GetVisibility() and not shown.actor.GetVisibility()
    vp.end_interaction()
    # and the measured figure is the last full render's wall time
    vp.render()
    assert 0.0 < vp.frame_ms < 60_000

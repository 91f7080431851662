"""Bugs found by exploratory XTest sessions on the running GUI, each checked where the user
sees it. The sessions' steps are in each test's docstring."""

from __future__ import annotations

from pathlib import Path

import pytest

pytestmark = pytest.mark.gui

from PySide6 import QtCore
from vtkmodules.vtkCommonCore import vtkCommand

from tests.app.gui_helpers import send, settle


@pytest.fixture
def editor(window, small_mesh_path, qtbot):
    win = window
    assert win.open_file(small_mesh_path)
    win.viewport.view_preset("left")
    settle(qtbot, 100)
    return win


@pytest.mark.slow
def test_click_after_a_repaint_leaves_the_full_mesh_on_screen(editor, qtbot, monkeypatch):
    """Steps (XTest, bundled atlas, software GL so frames are slow): click a row of the label
    table, then click the 3-D view's background. The press gives the view the focus and Qt
    repaints it while the press already shows the light proxy; the click paints nothing, so
    nothing rendered again: the skull stayed dark (one light) and full of decimation holes
    until the camera moved. The frame left on screen must be the full mesh."""
    import atlasseg.app.viewport as viewport

    win = editor
    vp = win.viewport
    monkeypatch.setattr(viewport, "LOD_MIN_FACES", 1000)  # the two bones get a proxy
    monkeypatch.setattr(viewport, "LOD_FRAME_MS", -1.0)  # every frame counts as slow
    vp.lod_faces = 4000
    win.tools.set_tool("flood")
    shown = vp._meshes["atlas"]
    frames: list[bool] = []  # per render of the window: was the full mesh drawn (not the proxy)?
    tag = vp.plotter.render_window.AddObserver(
        vtkCommand.StartEvent, lambda *_: frames.append(bool(shown.actor.GetVisibility()))
    )
    try:
        corner = QtCore.QPointF(3, 3)  # the background: the click paints nothing
        send(vp.widget, "press", corner)
        vp.plotter.repaint()  # the paint that comes with the focus (pyvistaqt renders in paintEvent)
        assert frames and not frames[-1]  # the proxy is on screen now
        send(vp.widget, "release", corner, held=QtCore.Qt.MouseButton.NoButton)
        settle(qtbot, 60)
    finally:
        vp.plotter.render_window.RemoveObserver(tag)
    assert shown.actor.GetVisibility() and not shown.proxy.actor.GetVisibility()
    assert frames[-1], "the proxy frame (dark, holed) was left on screen"


@pytest.mark.slow
def test_flood_after_a_proxy_frame_uses_the_full_meshs_depth(window, qtbot, monkeypatch):
    """Steps (XTest, bundled atlas, software GL): click a label row, then flood-click the
    skull. The press's focus repaint draws the light proxy before the release, and the
    flood took its visibility (depth test) from that frame: about 2 % of the visible
    vertices judged wrong. The flood must be the one the full mesh's frame gives."""
    import numpy as np

    import atlasseg.app.viewport as viewport
    from atlasseg.core.bundled import default_atlas
    from tests.app.gui_helpers import screen_xy, visible_vertices

    win = window
    assert win.open_file(default_atlas(), "atlas")
    win.resize(1400, 900)
    vp, tools = win.viewport, win.tools
    monkeypatch.setattr(viewport, "LOD_FRAME_MS", -1.0)  # every frame counts as slow
    vp.view_preset("left")
    settle(qtbot, 100)
    tools.set_tool("flood")
    tools.settings.n_neighbours = 3000
    key, doc = tools.active()
    v = int(visible_vertices(win, key, np.random.default_rng(5), 1)[0])
    label = next(int(i) for i in doc.table.ids if int(i) != int(doc.labels[v]))
    win.labels_panel.set_current_label(label)
    tools.invalidate()
    expected = np.sort(tools.flood_indices(key, doc, v, label))  # from the full mesh's frame
    tools.invalidate()  # as after any camera or view change: nothing cached
    shown = vp._meshes[key]
    pos = QtCore.QPointF(*screen_xy(win, key, doc.points[[v]])[0])
    before = doc.labels.copy()
    send(vp.widget, "press", pos)
    vp.plotter.repaint()  # the focus repaint: the proxy is drawn now
    assert shown.proxy is not None and shown.proxy.actor.GetVisibility()
    send(vp.widget, "release", pos, held=QtCore.Qt.MouseButton.NoButton)
    settle(qtbot, 60)
    painted = np.flatnonzero(doc.labels != before)
    assert doc.labels[v] == label and len(painted) > 1000
    np.testing.assert_array_equal(painted, expected[before[expected] != label])


def test_workspace_tabs_pick_the_document_like_the_menu(make_window, qtbot, small_mesh_path):
    """Steps (XTest): run the sample (the window goes to Review), click the Segment tab, then
    the "Edit atlas" tab. The title still read "sample_patient (segmented)", the label table
    and the paint tools were the result's, and Undo was greyed out with the atlas's edits
    pending: the tab bar switched the layout only, while View > Workspace also picks the
    workspace's document (the atlas in Edit atlas, the result in Review)."""
    from PySide6 import QtWidgets

    from atlasseg.app.model.document import Document
    from atlasseg.app.segment import install
    from atlasseg.core.io import read_mesh

    win = make_window()
    install(win)
    win.resize(1400, 900)
    QtWidgets.QApplication.processEvents()
    assert win.open_file(small_mesh_path)
    atlas_name = win.doc.name
    win.set_document("result", Document(read_mesh(small_mesh_path), name="patient (segmented)"))
    win.workspaces.update_visibility()
    bar = win.workspaces.bar

    def click_tab(title: str) -> None:
        i = next(i for i in range(bar.count()) if bar.tabText(i) == title)
        assert bar.isTabEnabled(i), title
        qtbot.mouseClick(bar, QtCore.Qt.MouseButton.LeftButton, pos=bar.tabRect(i).center())
        settle(qtbot)

    click_tab("Review")
    assert win.workspaces.current == "review"
    assert win.windowTitle().startswith("patient (segmented)")
    click_tab("Segment")
    click_tab("Edit atlas")
    assert win.workspaces.current == "edit"
    assert win.windowTitle().startswith(atlas_name), win.windowTitle()
    assert win.workspace.active_key == "atlas"


def test_recent_files_list_a_file_once(make_window, small_mesh_path, monkeypatch):
    """Steps: open the same atlas as ``atlasseg-gui --atlas resources/x.vtp`` (a relative path,
    as from a shell) on several days. The start screen's recent list and File > Open recent
    showed it once per opening (the old entry, stored resolved, was compared with the path as
    typed), pushing the other recent files out."""
    win = make_window()
    monkeypatch.chdir(small_mesh_path.parent.parent)
    relative = small_mesh_path.relative_to(small_mesh_path.parent.parent)
    for path in (small_mesh_path, relative, relative):
        assert win.open_file(path)
    texts = [a.text() for a in win.recent_menu.actions()]
    assert texts.count(str(small_mesh_path.resolve())) == 1, texts
    win.show_page("start")
    items = [win.start_panel.recent.item(i).text() for i in range(win.start_panel.recent.count())]
    assert sum(small_mesh_path.name in t for t in items) == 1, items


@pytest.mark.slow
def test_recovered_atlas_is_shown_not_the_start_screen(make_window, small_mesh_path, dialogs):
    """Steps (XTest): edit an atlas, the app dies, start ``atlasseg-gui`` again, answer Yes to
    "Recover this unsaved work?". The title read "my_atlas.vtp*" and the status bar counted its
    vertices, but the window stayed on the start screen, with no 3-D view and no label table,
    until some file was opened. The recovered atlas must be on screen, in its 3-D view."""
    from PySide6 import QtWidgets

    win = make_window()
    assert win.open_file(small_mesh_path)
    win.labels_panel.add_label("after the crash")
    assert win.doc.dirty and win.autosaver.save_now()
    win.autosaver.stop()  # the crash: no closeEvent
    win.viewport.close()
    win.hide()

    again = make_window()
    assert again.page == "start"
    dialogs["answer"] = QtWidgets.QMessageBox.StandardButton.Yes
    assert again.offer_recovery() == ["atlas"]
    assert again.windowTitle().startswith(small_mesh_path.name)
    assert again.page == "view", again.page
    assert again.viewport._meshes["atlas"].actor.GetVisibility()
    assert again.dock("labels").isVisible()
    assert "after the crash" in again.doc.table.names


def test_segment_atlas_follows_save_as_of_the_editors_atlas(make_window, small_mesh_path, tmp_path, monkeypatch):
    """Steps (XTest, ``atlasseg-gui --atlas default``): paint the atlas, File > Save as
    /tmp/xt/my_atlas.vtp (the title now names it), then Segment > Run. The Segment dock's
    atlas field still named the file the editor had opened before, so the run segmented with
    it and without the edits just saved. After a Save as of that atlas the field names the new
    file; an atlas chosen in the field by hand is left alone."""
    import shutil

    from PySide6 import QtWidgets

    from atlasseg.app.segment import install

    src = tmp_path / "opened.vtp"
    shutil.copy(small_mesh_path, src)
    win = make_window()
    wf = install(win)
    assert win.open_file(src)
    row = wf.run_panel.atlas_row.edit
    assert row.text() == str(src)
    win.labels_panel.add_label("painted today")
    mine = tmp_path / "mine.vtp"
    monkeypatch.setattr(QtWidgets.QFileDialog, "getSaveFileName", lambda *a, **k: (str(mine), ""))
    assert win.save_as()
    assert win.windowTitle().startswith("mine.vtp")
    assert row.text() == str(mine)
    assert Path(wf.controller.atlas_path) == mine
    # an atlas chosen by hand in the Segment dock stays chosen when the editor's is saved elsewhere
    row.setText(str(src))  # typed in the field
    row.editingFinished.emit()
    assert Path(wf.controller.atlas_path) == src
    monkeypatch.setattr(QtWidgets.QFileDialog, "getSaveFileName", lambda *a, **k: (str(tmp_path / "third.vtp"), ""))
    assert win.save_as()
    assert row.text() == str(src)

"""The GUI a clinician opens (issue 13): workspaces, the first screen, sizes in the mesh's own
units, feedback, help, merge groups in the atlas file, progressive stages, correction in
Review, the reference atlas. Driven as a user would (buttons, real mouse events) at the
default 1400x900 window, checked where the user sees it."""

from __future__ import annotations

import itertools
import re
import time

import numpy as np
import pytest

pytestmark = pytest.mark.gui

from PySide6 import QtCore, QtGui, QtWidgets

from tests.app.gui_helpers import (
    run_and_wait,
    screen_xy,
    send,
    settle,
    small_params,
    visible_vertices,
)
from tests.helpers import RESOURCES

ATLAS = RESOURCES / "skull_atlas.vtp"
PATIENT = RESOURCES / "sample_patient.vtp"
needs_bundled = pytest.mark.skipif(not (ATLAS.exists() and PATIENT.exists()), reason="bundled data missing")


@pytest.fixture
def gui(make_window, qtbot):
    """A 1400x900 window with the segmentation workflow, as ``atlasseg-gui`` builds it."""
    from atlasseg.app.segment import install

    def make():
        win = make_window()
        wf = install(win)
        win.resize(1400, 900)
        QtWidgets.QApplication.processEvents()
        return win, wf

    return make


def view_share(win) -> float:
    """Share of the window's area taken by the visible 3-D views of the central page."""
    QtWidgets.QApplication.processEvents()
    views = [win.viewport] + list(win.extra_viewports())
    area = sum(
        v.widget.width() * v.widget.height() for v in views if v.widget.isVisible() and win.pages.isAncestorOf(v.widget)
    )
    return area / (win.width() * win.height())


def visible_docks(win) -> set[str]:
    return {k for k, d in win._docks.items() if d.isVisible()}


# ----------------------------------------------------------------------------- workspaces
@pytest.mark.slow
@needs_bundled
def test_start_panel_then_each_workspace_gives_the_view_60_percent(gui, qtbot, tmp_path):
    win, wf = gui()
    # the first screen: what to do, no dead dark view, empty docks hidden
    assert win.page == "start" and win.start_panel.isVisible()
    for b in (
        win.start_panel.open_button,
        win.start_panel.paint_button,
        win.start_panel.sample_button,
    ):
        assert b.isVisible() and b.toolTip()
    assert not ({"labels", "tool_options", "history", "review"} & visible_docks(win))
    assert not win.workspaces.bar.isTabEnabled(2)  # Review: nothing to review yet
    # segment the sample: the bundled inputs, side by side, each framed in its own view
    win.start_panel.sample_button.click()
    qtbot.waitUntil(lambda: win.workspaces.current == "segment", timeout=5000)
    sv = wf.stage_viewer
    qtbot.wait(100)  # the stage views are framed again at their shown size
    assert win.page == "stages" and sv.stage == "input"
    assert sv.view.keys() == ["atlas"] and sv.compare_view.keys() == ["patient"]
    for view, key, mesh in (
        (sv.view, "atlas", win.documents["atlas"]),
        (sv.compare_view, "patient", win.documents["patient"]),
    ):
        view.render()
        d = view.world_to_display(key, mesh.points[::50])
        w, h = view.plotter.render_window.GetSize()
        # framed: the mesh spans at least half the view one way, and fits inside it
        span = max(np.ptp(d[:, 0]) / w, np.ptp(d[:, 1]) / h)
        assert 0.5 < span <= 1.0, (key, span)
    shares = {"segment": view_share(win)}
    assert win.workspaces.current == "segment" and "segment" in visible_docks(win)
    # the main view never draws the patient at the atlas's scale: one mesh, framed
    win.switch_workspace("edit")
    assert win.page == "view" and win.doc is win.documents["atlas"]
    vp = win.viewport
    assert [k for k in vp.keys() if vp._meshes[k].actor.GetVisibility()] == ["atlas"]
    assert {"labels", "tool_options"} <= visible_docks(win)
    assert not win.dock("labels").visibleRegion().isEmpty()  # the label table is raised
    shares["edit"] = view_share(win)
    assert shares["edit"] >= 0.60 and shares["segment"] >= 0.60, shares  # (Review: next test)


@pytest.mark.slow
def test_review_workspace_result_fills_its_view_and_takes_paint(gui, qtbot, case_files):
    """After a run the result is alone and framed in the 3-D view of Review; a brush stroke
    (real mouse events) corrects it there, in its own units, and undo takes it back."""
    win, wf = gui()
    assert win.open_file(case_files["atlas"])
    wf.controller.set_atlas_path(case_files["atlas"])
    wf.controller.set_patient_path(case_files["patient"])
    run_and_wait(qtbot, wf, small_params())
    assert win.workspaces.current == "review" and win.page == "view"
    assert view_share(win) >= 0.60
    assert "review" in visible_docks(win) and "segment" not in visible_docks(win)
    doc = win.doc
    assert doc is wf.controller.document and win.workspace.active_key == "result"
    vp = win.viewport
    assert [k for k in vp.keys() if vp._meshes[k].actor.GetVisibility()] == ["result"]
    # sizes in the result's own units: ~2 % of its diagonal, shown as "units" (not mm)
    diag = float(np.linalg.norm(np.ptp(doc.points, axis=0)))
    assert doc.units == "units"
    assert win.tools.settings.brush_radius_mm == pytest.approx(0.02 * diag, rel=0.06)
    assert win.options_panel.brush.suffix() == " units"
    assert wf.review_panel.table.horizontalHeaderItem(4).text() == "Area units²"
    assert "result:" in win.counts_label.text()  # the counts follow the active document
    # framed: the result spans most of the view
    xy = screen_xy(win, "result", doc.points)
    w, h = vp.widget.width(), vp.widget.height()
    assert max(np.ptp(xy[:, 0]) / w, np.ptp(xy[:, 1]) / h) > 0.5
    # correct: a brush stroke across the result with another label
    rng = np.random.default_rng(3)
    tv = visible_vertices(win, "result", rng, 15)
    start = tv[0]
    lid = next(int(i) for i in doc.table.ids if i != doc.labels[start])
    win.labels_panel.set_current_label(lid)
    win.tools.set_tool("brush")
    p0 = screen_xy(win, "result", doc.points[[start]])[0]
    before = doc.labels.copy()
    path = [QtCore.QPointF(p0[0] + dx, p0[1]) for dx in range(0, 30, 5)]
    send(vp.widget, "press", path[0])
    for p in path[1:]:
        send(vp.widget, "move", p)
        settle(qtbot, 25)
    send(vp.widget, "release", path[-1])
    settle(qtbot)
    changed = np.flatnonzero(doc.labels != before)
    assert len(changed) > 0 and np.all(doc.labels[changed] == lid) and start in changed
    assert len(changed) < 0.2 * doc.n_points  # a stroke, not a flood of the patient
    assert doc.undo() is not None
    np.testing.assert_array_equal(doc.labels, before)


@pytest.mark.slow
def test_progressive_stage_views(gui, qtbot, case_files):
    """Each stage is drawn in the stage viewer before the run ends, NEXT_TURN_MS after it came,
    unless the next stage came first (then only the newer is drawn); the last waits
    (stage_viewer.LAST_STAGE_DELAY_MS): this run ends first, and the window goes to Review
    (tests/app/test_never_frozen.py draws it when the run goes on)."""
    from atlasseg.core.runs.pipeline import STAGES

    _win, wf = gui()
    ctl, sv = wf.controller, wf.stage_viewer
    ctl.set_atlas_path(case_files["atlas"])
    ctl.set_patient_path(case_files["patient"])
    wf.show_stage("input")
    came, drawn = [], []
    ctl.stage_result.connect(lambda s: came.append((s.stage, time.perf_counter(), ctl.run is None)))

    def record(*_a):  # each render of the stage view during the run: what the user sees
        if ctl.running:
            shown = sorted(k for k in sv.view.keys() if sv.view._meshes[k].visible)
            if shown:  # (not the title "no atlas / patient" of the views shown first)
                drawn.append((sv.stage, shown, time.perf_counter()))

    sv.view.plotter.render_window.AddObserver("EndEvent", record)
    run_and_wait(qtbot, wf, small_params())
    assert [c[0] for c in came] == list(STAGES) and all(c[2] for c in came)  # before the run's end
    stages = [d[0] for d in drawn]
    assert stages == sorted(set(stages), key=STAGES.index), stages  # in order, each once
    assert "labels" not in stages
    for stage, keys, _t in drawn:
        assert keys == (["atlas"] if stage == "input" else ["atlas", "patient"]), (stage, keys)
    for (stage, t, _), (_nxt, t_next, _) in itertools.pairwise(came):
        if stage not in stages:  # superseded: the next stage came about as soon as it did
            assert t_next - t < 1.0, (stage, t_next - t)
        else:  # drawn after it came, not before
            assert next(d[2] for d in drawn if d[0] == stage) > t
    assert not sv.partial  # the finished run replaced the partial views


@pytest.mark.slow
def test_layouts_remembered_per_workspace(gui, qtbot, small_mesh_path):
    win, _wf = gui()
    assert win.open_file(small_mesh_path)
    labels = win.dock("labels")
    win.resizeDocks([labels], [520], QtCore.Qt.Orientation.Horizontal)
    QtWidgets.QApplication.processEvents()
    edit_width = labels.width()
    win.switch_workspace("segment")
    seg = win.dock("segment")
    win.resizeDocks([seg], [330], QtCore.Qt.Orientation.Horizontal)
    QtWidgets.QApplication.processEvents()
    seg_width = seg.width()
    assert abs(seg_width - edit_width) > 60
    win.switch_workspace("edit")
    QtWidgets.QApplication.processEvents()
    assert abs(labels.width() - edit_width) <= 8
    win.switch_workspace("segment")
    QtWidgets.QApplication.processEvents()
    assert abs(seg.width() - seg_width) <= 8
    win.close()
    # a new window: the same workspace, the same sizes
    win2, _wf2 = gui()
    QtWidgets.QApplication.processEvents()
    assert win2.workspaces.current == "segment"
    assert abs(win2.dock("segment").width() - seg_width) <= 8


@pytest.mark.slow
@needs_bundled
def test_each_document_keeps_its_chosen_bone(gui, qtbot):
    """A bone chosen by a click in the label table stays the current label (selected in the
    table, named on the swatch) while the user visits the Segment workspace, makes the
    patient the active document from the Active menu and comes back to the atlas."""
    from atlasseg.app.model.document import Document
    from atlasseg.app.panels.label_table import COL_ID, COL_NAME
    from atlasseg.core.io import read_mesh

    win, _wf = gui()
    assert win.open_file(ATLAS)
    win.switch_workspace("edit")
    settle(qtbot)
    table = win.labels_panel.table
    rect = table.visualRect(table.model().index(3, COL_NAME))
    qtbot.mouseClick(table.viewport(), QtCore.Qt.MouseButton.LeftButton, pos=rect.center())
    chosen = win.labels_panel.current_label
    assert chosen == int(table.item(3, COL_ID).text()) and chosen != int(win.doc.table.ids[0])
    win.set_document("patient", Document(read_mesh(PATIENT), name="patient"))

    def choose(text: str) -> None:
        act = next(a for a in win.active_menu.actions() if a.text() == text)
        act.trigger()
        settle(qtbot)

    choose("Patient")
    assert win.workspace.active_key == "patient"
    for ws in ("segment", "edit"):  # the Edit workspace brings the atlas back
        win.switch_workspace(ws)
        settle(qtbot)
    assert win.workspace.active_key == "atlas"
    choose("Patient")
    choose("Atlas")
    assert win.labels_panel.current_label == chosen
    assert win.labels_panel.selected_ids() == [chosen]
    assert win.doc.table.name_of(chosen) in win.swatch.text()


# ----------------------------------------------------------------------------- feedback
def test_click_on_nothing_says_so_and_swatch_shows_the_label(window, qtbot, small_mesh_path):
    win = window
    assert win.open_file(small_mesh_path)
    win.resize(1400, 900)
    QtWidgets.QApplication.processEvents()
    lid = int(win.doc.table.ids[0])
    win.labels_panel.set_current_label(lid)
    assert win.doc.table.name_of(lid) in win.swatch.text()
    for tool in ("flood", "brush"):
        win.tools.set_tool(tool)
        win.statusBar().clearMessage()
        corner = QtCore.QPointF(5, 5)  # the background
        assert win.viewport.pick(5, 5) is None
        before = win.doc.labels.copy()
        send(win.viewport.widget, "press", corner)
        send(win.viewport.widget, "release", corner)
        settle(qtbot)
        assert "nothing under the cursor" in win.statusBar().currentMessage(), tool
        np.testing.assert_array_equal(win.doc.labels, before)


@pytest.mark.slow
def test_tool_options_show_what_the_tool_uses(window, qtbot, small_mesh_path):
    """Each tool key shows in Tool options only the fields that tool reads: the flood its
    extent and stop rules, the brush its radius, the landmark tool none (it says so)."""
    from PySide6.QtTest import QTest

    win = window
    assert win.open_file(small_mesh_path)
    win.resize(1400, 900)
    win.dock("tool_options").show()
    win.dock("tool_options").raise_()
    settle(qtbot)
    p = win.options_panel
    fields = {"N": p.n, "brush radius": p.brush, "stop at labels": p.stop_labels, "front only": p.front}
    expect = {
        QtCore.Qt.Key.Key_F: ({"N", "stop at labels", "front only"}, "Flood"),
        QtCore.Qt.Key.Key_B: ({"brush radius", "front only"}, "Brush"),
        QtCore.Qt.Key.Key_E: ({"brush radius", "front only"}, "Eraser"),
        QtCore.Qt.Key.Key_K: (set(), "Landmark"),
        QtCore.Qt.Key.Key_I: (set(), "Eyedropper"),
    }
    for key, (shown, title) in expect.items():
        QTest.keyClick(win, key)
        settle(qtbot)
        assert title in p.tool_label.text()
        assert {name for name, w in fields.items() if w.isVisible()} == shown, title
        assert p.no_options.isVisible() == (not shown), title


@pytest.mark.slow
def test_status_line_names_the_label_a_flood_just_painted(window, qtbot, small_mesh_path):
    """The cursor rests on a vertex (the status line names its label); a flood click there
    with another label: the status line names the new one, without moving the mouse."""
    win = window
    assert win.open_file(small_mesh_path)
    win.resize(1400, 900)
    settle(qtbot)
    doc, key = win.doc, win.workspace.active_key
    v = int(visible_vertices(win, key, np.random.default_rng(3), 1)[0])
    pos = QtCore.QPointF(*screen_xy(win, key, doc.points[[v]])[0])
    send(win.viewport.widget, "move", pos)
    settle(qtbot)
    before = int(doc.labels[v])
    assert f"label {before} {doc.table.name_of(before)}" in win.hover_label.text()
    other = next(int(i) for i in doc.table.ids if int(i) != before)
    win.labels_panel.set_current_label(other)
    win.tools.set_tool("flood")
    send(win.viewport.widget, "press", pos)
    send(win.viewport.widget, "release", pos)
    settle(qtbot)
    assert int(doc.labels[v]) == other
    assert f"label {other} {doc.table.name_of(other)}" in win.hover_label.text()


def _all_fields(root: QtWidgets.QWidget):
    kinds = (
        QtWidgets.QAbstractButton,
        QtWidgets.QAbstractSpinBox,
        QtWidgets.QComboBox,
        QtWidgets.QLineEdit,
        QtWidgets.QSlider,
    )
    for w in root.findChildren(QtWidgets.QWidget):
        if (
            isinstance(w, kinds)
            and w.isVisibleTo(root)
            and not isinstance(w.parent(), (QtWidgets.QAbstractSpinBox, QtWidgets.QComboBox))
        ):
            if type(w).__name__ in ("QDockWidgetTitleButton", "QToolBarExtension"):
                continue
            yield w


def _tip(w: QtWidgets.QWidget) -> str:
    p = w
    while p is not None:  # a field's tooltip may sit on its editor row
        if p.toolTip():
            return p.toolTip()
        if isinstance(p, QtWidgets.QDockWidget):
            break
        p = p.parentWidget()
    return ""


def _plain(tip: str) -> str:
    return re.sub(r"<[^>]+>", " ", tip).replace("&gt;", ">").replace("&lt;", "<").replace("&amp;", "&")


def test_tooltips_on_every_tool_and_field(gui, small_mesh_path):
    """Every field says what it does: a sentence of its own, not an echo of its caption."""
    win, wf = gui()
    assert win.open_file(small_mesh_path)
    wf.run_panel.set_advanced(True)
    bad = []
    for name, dock in win._docks.items():
        for w in _all_fields(dock.widget()):
            text = getattr(w, "text", lambda: "")()
            words = _plain(_tip(w)).split()
            if len(words) < 3 or " ".join(words).lower() == str(text).replace("&", "").lower():
                bad.append(f"{name}: {type(w).__name__} {text!r}: {' '.join(words)!r}")
    assert not bad, bad
    # a few the user relies on, word for word
    assert "undoable" in win.landmarks.panel.delete_button.toolTip()
    assert ".mrk.json" in win.landmarks.panel.save_button.toolTip()
    from atlasseg.core.runs.params import SegmentParams, field_help

    samples = wf.run_panel.params_panel.editors["rigid.n_samples"]
    assert field_help(SegmentParams)["rigid.n_samples"]["help"] in _plain(samples.toolTip())
    for name, act in win.tool_actions.items():  # tools: what they do and their shortcut
        assert act.shortcut().toString() in act.toolTip() and len(act.toolTip()) > 40, name
    assert "Shift+F5" in wf.run_panel.cancel_button.toolTip()


@pytest.mark.slow
@needs_bundled
def test_units_help_and_reference_atlas(window, qtbot):
    win = window
    assert win.open_file(ATLAS)
    doc = win.doc
    assert doc.units == "mm" and win.options_panel.brush.suffix() == " mm"
    assert win.labels_panel.table.horizontalHeaderItem(7).text().split() == ["Area", "mm²"]  # on two lines
    diag = float(np.linalg.norm(np.ptp(doc.points, axis=0)))
    assert win.tools.settings.brush_radius_mm == pytest.approx(0.02 * diag, rel=0.06)
    # F1: the workflow in five steps, a picture each
    win.show_help()
    browser = win.help_dialog.findChild(QtWidgets.QTextBrowser)
    text = browser.toPlainText()
    for step in (
        "1. Paint",
        "2. Check the coverage",
        "3. Segment",
        "4. Review",
        "5. Correct and export",
    ):
        assert step in text
    from atlasseg.app.help import STEPS, help_dir

    for name, *_ in STEPS:
        img = QtGui.QImage(str(help_dir() / name))
        assert not img.isNull() and img.width() >= 300
    win.help_dialog.close()
    # the reference panel: the bundled atlas with the painted bone lit, from the camera's side
    from atlasseg.app.panels.reference_atlas import ReferenceAtlas

    ref = ReferenceAtlas(size=(200, 160))
    try:
        lit = {}
        for side, d in (("front", (0, 1, 0)), ("back", (0, -1, 0))):  # -y is anterior
            img = ref.image("frontal bone", d, (0, 0, 1)).astype(int)
            r, g, b = img[..., 0], img[..., 1], img[..., 2]  # shaded magenta
            lit[side] = int(((r > 120) & (r - g > 80) & (b - g > 50)).sum())
        assert lit["front"] > 1500 and lit["front"] > 5 * lit["back"], lit
    finally:
        ref.close()
    dock = win.dock("reference_images")
    dock.show()
    dock.raise_()
    win.labels_panel.set_current_label(int(doc.table.ids[0]))
    qtbot.waitUntil(
        lambda: (
            win.images_panel.atlas_picture.pixmap() is not None and not win.images_panel.atlas_picture.pixmap().isNull()
        ),
        timeout=5000,
    )
    assert doc.table.name_of(int(doc.table.ids[0])) in win.images_panel.atlas_caption.text()


# ----------------------------------------------------------------------------- merge groups
@pytest.mark.slow
@needs_bundled
def test_paper_groups_survive_save_and_reopen(make_window, tmp_path):
    win = make_window()
    assert win.open_file(ATLAS)
    doc = win.doc
    original = doc.labels.copy()
    names = {lab.id: lab.name for lab in doc.table}
    win.apply_paper_groups()
    assert len(doc.table) == 6
    assert win.labels_panel.table.rowCount() == 6
    path = tmp_path / "grouped.vtp"
    assert win._save_to(doc, path)
    win.close()
    win2 = make_window()
    assert win2.open_file(path)
    doc2 = win2.doc
    assert [lab.name for lab in doc2.table] == [lab.name for lab in doc.table]
    panel = win2.labels_panel
    for gid in [int(i) for i in doc2.table.ids]:
        if doc2.can_split(gid):
            panel.set_current_label(gid)
            panel.split_current()
    np.testing.assert_array_equal(doc2.labels, original)
    assert {lab.id: lab.name for lab in doc2.table} == names


# ----------------------------------------------------------------------------- level of detail
@pytest.mark.slow
def test_proxy_while_interacting_picks_stay_exact(window, qtbot, small_mesh_path, monkeypatch):
    """While the camera moves or a stroke runs, a decimated proxy is drawn; picks still hit the
    full mesh exactly, and the full mesh is back when the interaction ends."""
    import atlasseg.app.viewport as viewport

    monkeypatch.setattr(viewport, "LOD_MIN_FACES", 1000)  # the 2-bone mesh counts as big
    monkeypatch.setattr(viewport, "LOD_FRAME_MS", -1.0)  # and every frame as slow
    win = window
    assert win.open_file(small_mesh_path)
    win.resize(1400, 900)
    QtWidgets.QApplication.processEvents()
    vp, doc = win.viewport, win.doc
    vp.lod_faces = 4000
    vp.render()
    w, h = vp.widget.width(), vp.widget.height()
    spots = [(w * fx, h * fy) for fx in np.linspace(0.3, 0.7, 6) for fy in np.linspace(0.3, 0.7, 6)]
    before = [vp.pick(x, y) for x, y in spots]
    assert sum(p is not None for p in before) > 10
    shown = vp._meshes["atlas"]
    # a camera drag through the widget: press starts it, release ends it
    centre = QtCore.QPointF(5, 5)
    send(vp.widget, "press", centre)
    assert vp.interacting and shown.proxy is not None
    assert shown.proxy.actor.GetVisibility() and not shown.actor.GetVisibility()
    assert 0.5 * 4000 < shown.proxy.poly.n_cells < 2 * 4000 < doc.mesh.n_faces
    during = [vp.pick(x, y) for x, y in spots]
    for a, b in zip(before, during):
        assert (a is None) == (b is None)
        if a is not None:
            assert (a.vertex, a.cell) == (b.vertex, b.cell)
    # the proxy takes the mesh's colours (each proxy vertex from its nearest vertex)
    np.testing.assert_array_equal(shown.proxy.rgba, shown.rgba[shown.proxy.source])
    send(vp.widget, "release", centre)
    settle(qtbot)
    assert not vp.interacting and shown.actor.GetVisibility() and not shown.proxy.actor.GetVisibility()

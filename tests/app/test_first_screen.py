"""A first screen for every user (issue 22, item 6), driven through the real widgets: the start
panel opens a CT (button, dropped file, dropped DICOM folder) into the Segment workspace with the
scan as the patient and the default atlas; empty docks are hidden; label names and dock tabs
are not cut at 1400x900; the run's figures have plain names with definitions and "inliers" is
one number; a file that cannot be read is refused before any question about unsaved work."""

from __future__ import annotations

import re

import numpy as np
import pytest

pytestmark = pytest.mark.gui

from PySide6 import QtCore, QtWidgets
from PySide6.QtTest import QTest

from tests.app.gui_helpers import run_and_wait, small_params
from tests.synthetic_ct import balls, centre_of_grid, write_dicom_series

LEFT = QtCore.Qt.MouseButton.LeftButton


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    """Two fused balls as a .nii.gz and as a DICOM folder."""
    import SimpleITK as sitk

    c = centre_of_grid(balls([[0, 0, 0]], [1]))
    vol = balls([c + [-4, 0, 0], c + [6, 0, 0]], [8.0, 6.0], noise=20.0)
    d = tmp_path_factory.mktemp("ct")
    path = d / "head.nii.gz"
    sitk.WriteImage(vol.to_sitk(), str(path))
    write_dicom_series(vol, d / "dicom")
    return {"nii": path, "dicom": d / "dicom"}


@pytest.fixture
def app_window(make_window):
    from atlasseg.app.segment import install

    win = make_window(interactive=False)
    wf = install(win)
    win.resize(1400, 900)
    QtWidgets.QApplication.processEvents()
    yield win, wf
    win.close()


def _drop(win, widget, path) -> None:
    """A real drag-enter and drop of ``path`` over ``widget`` (delivered to the window, as Qt
    does: the start panel leaves drops to it)."""
    from PySide6 import QtGui

    mime = QtCore.QMimeData()
    mime.setUrls([QtCore.QUrl.fromLocalFile(str(path))])
    pos = QtCore.QPointF(widget.mapTo(win, widget.rect().center()))
    actions = QtCore.Qt.DropAction.CopyAction
    enter = QtGui.QDragEnterEvent(pos.toPoint(), actions, mime, LEFT, QtCore.Qt.KeyboardModifier.NoModifier)
    QtWidgets.QApplication.sendEvent(win, enter)
    assert enter.isAccepted(), f"{path.name} not accepted as a drop"
    drop = QtGui.QDropEvent(pos, actions, mime, LEFT, QtCore.Qt.KeyboardModifier.NoModifier)
    QtWidgets.QApplication.sendEvent(win, drop)


def _assert_scan_in_segment(win, wf, qtbot, path) -> None:
    from atlasseg.core.bundled import default_atlas

    ctl = wf.controller
    qtbot.waitUntil(lambda: win.workspaces.current == "segment", timeout=10_000)
    assert ctl.patient_scan is not None and ctl.patient_path == path
    assert ctl.patient_mesh is win.documents["patient"].mesh
    assert ctl.atlas_path == default_atlas() and not ctl.use_editor_atlas
    atlas, patient = wf.stage_viewer._inputs
    assert patient is ctl.patient_mesh and atlas.n_points > 10_000  # the bundled atlas, shown
    assert wf.stage_viewer.view.has("atlas")


@pytest.mark.slow
def test_start_panel_opens_a_ct_into_segment(app_window, qtbot, scans, monkeypatch):
    win, wf = app_window
    panel = win.start_panel
    assert panel.scan_button.isVisible() and "CT" in panel.scan_button.text()
    monkeypatch.setattr(
        QtWidgets.QFileDialog,
        "getOpenFileName",
        staticmethod(lambda *a, **k: (str(scans["nii"]), "")),
    )
    QTest.mouseClick(panel.scan_button, LEFT)
    _assert_scan_in_segment(win, wf, qtbot, scans["nii"])


@pytest.mark.slow
@pytest.mark.parametrize("what", ["nii", "dicom"])
def test_drop_a_scan_or_dicom_folder_on_the_start_panel(app_window, qtbot, scans, what):
    win, wf = app_window
    _drop(win, win.start_panel, scans[what])
    _assert_scan_in_segment(win, wf, qtbot, scans[what])


def test_start_screen_hides_empty_docks(app_window):
    win, _wf = app_window
    shown = [k for k, d in win._docks.items() if d.isVisible()]
    assert shown == [], f"empty docks on the start screen: {shown}"


def _cut_tabs(win) -> list[str]:
    """Titles of the window's dock tabs (and the stage tabs) that are cut."""
    out = []
    for bar in win.findChildren(QtWidgets.QTabBar):
        if not bar.isVisible() or bar is win.workspaces.bar:
            continue
        docks = isinstance(bar.parent(), QtWidgets.QMainWindow)
        fm = bar.fontMetrics()
        for i in range(bar.count()):
            text = bar.tabText(i)
            rect = bar.tabRect(i)
            # elided, or (scroll buttons) not wholly inside the bar
            if (
                "…" in text
                or fm.horizontalAdvance(text) > rect.width() - 8
                or rect.right() > bar.width()
                or rect.left() < 0
            ):
                out.append(text)
            if docks:
                assert bar.tabToolTip(i) == text
    return out


@pytest.mark.slow
def test_label_names_and_dock_tabs_are_not_cut(app_window, atlas_path):
    """At 1400x900 every label name fits its column (short names, full tooltip) and every dock
    tab shows its full title."""
    from atlasseg.app.panels.label_table import COL_NAME, short_label_name

    win, _wf = app_window
    assert win.open_file(atlas_path)
    win.switch_workspace("edit")
    QtWidgets.QApplication.processEvents()
    table = win.labels_panel.table
    fm = table.fontMetrics()
    # Qt elides an item's text when it is wider than the cell less the text margins
    pad = 2 * (table.style().pixelMetric(QtWidgets.QStyle.PixelMetric.PM_FocusFrameHMargin, None, table) + 1)
    width = table.columnWidth(COL_NAME)
    assert table.columnViewportPosition(COL_NAME) + width <= table.viewport().width()
    sides = set()
    for r in range(table.rowCount()):
        item = table.item(r, COL_NAME)
        shown = short_label_name(item.text())
        assert fm.horizontalAdvance(shown) + pad <= width, f"{shown!r} cut in a {width}px column"
        assert item.text() in item.toolTip()
        sides.add(shown[:2])
    assert {"L ", "R "} <= sides  # left and right told apart
    assert short_label_name("right temporal bone") == "R temporal"
    assert short_label_name("left inferior nasal concha") == "L inferior nasal concha"
    assert short_label_name("vomer") == "vomer"
    for name in ("edit", "segment"):
        win.switch_workspace(name)
        QtWidgets.QApplication.processEvents()
        assert _cut_tabs(win) == [], name


@pytest.mark.slow
def test_run_figures_are_named_and_inliers_is_one_number(app_window, qtbot, case_files):
    from atlasseg.app.segment.figures import DEFINITIONS, run_figures

    _win, wf = app_window
    ctl = wf.controller
    ctl.set_atlas_path(case_files["atlas"])
    ctl.set_patient_path(case_files["patient"])
    wf.run_panel.sync_from_controller()
    wf.show_stage("input")
    statuses = []
    ctl.progress.connect(lambda _f, stage, msg: statuses.append((stage, msg)))
    wf.run_panel.status.setText("")
    run = run_and_wait(qtbot, wf, small_params())
    figures = {f.key: f for f in run_figures(run, ctl.uncertain_threshold)}
    for f in figures.values():
        assert f.name and len(f.definition) > 30
    text = wf.stage_viewer.info.text()
    for key in figures:  # every figure's name is a link whose hover shows its definition
        assert f"tip:{key}" in text and DEFINITIONS[key][0] in text
    # the rigid stage's status line and the info box give the same inliers figure
    said = [m for s, m in statuses if "inliers" in m]
    assert said, statuses
    status_pct = int(re.search(r"(\d+)% inliers", said[-1]).group(1))
    assert figures["inliers"].value == f"{status_pct}%"
    assert "inliers" not in figures["trimmed"].name
    # no fitting jargon in what the panel shows
    from atlasseg.app.segment.figures import plain_progress

    for _s, m in statuses:
        assert "cutoff" not in plain_progress(m) and "smoothing" not in plain_progress(m), m
    for jargon in ("refilled", "TPS kernel", "far from the atlas /", "ICP "):
        assert jargon not in text, jargon
    # hovering a figure's name shows its definition
    wf.stage_viewer._figure_hovered("tip:inliers")
    assert QtWidgets.QToolTip.isVisible() and "counterpart" in QtWidgets.QToolTip.text()


@pytest.mark.slow
def test_unreadable_file_refused_before_the_unsaved_question(
    app_window, small_mesh_path, tmp_path, monkeypatch, dialogs
):
    win, _wf = app_window
    assert win.open_file(small_mesh_path)
    doc = win.doc
    lid = win.labels_panel.add_label()
    doc.paint("test", np.arange(10), lid)
    assert doc.dirty
    asked = []
    monkeypatch.setattr(win, "_confirm_discard", lambda docs, action: asked.append(action) or True)
    bad = tmp_path / "broken.vtp"
    bad.write_bytes(b"<VTKFile>not really</VTKFile>")
    n_errors = len(win.errors)
    for path in (bad, tmp_path / "missing.stl", tmp_path / "missing.nii.gz"):
        assert not win.open_file(path)
        assert asked == [], f"asked about unsaved changes before refusing {path.name}"
    assert win.doc is doc and doc.dirty
    said = win.errors[n_errors:]
    assert [n for n, m in zip(("broken.vtp", "missing.stl", "missing.nii.gz"), said) if n in m] == [
        "broken.vtp",
        "missing.stl",
        "missing.nii.gz",
    ], said
    assert win.open_file(small_mesh_path)  # a readable file: now the question comes
    assert asked == [f"Open {small_mesh_path.name}"]

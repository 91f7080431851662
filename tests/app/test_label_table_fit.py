"""The label table at 1400x900 (issue 22, item 6): every column is in view without scrolling
sideways, the name column stretches and a name too long for it is elided with the full name
in its tooltip; a segmentation result's label 0 is the row "other (not skull)" (issue 21,
item 2), counted, and no paint label."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.gui

from PySide6 import QtCore, QtWidgets

from atlasseg.app.panels.label_table import (
    COL_AREA,
    COL_COUNT,
    COL_ID,
    COL_NAME,
    OTHER_SUFFIX,
    area_text,
    short_label_name,
)

LONG = "left inferior nasal concha of a rather long and exact anatomical description"


@pytest.fixture
def wide_window(make_window):
    win = make_window(interactive=False)
    win.resize(1400, 900)
    QtWidgets.QApplication.processEvents()
    return win


def _open(win, path):
    assert win.open_file(path)
    win.switch_workspace("edit")
    for _ in range(5):
        QtWidgets.QApplication.processEvents()
    return win.labels_panel.table


def _assert_all_columns_in_view(table) -> None:
    """Every column's right edge inside the viewport, no sideways scrolling, and the name
    column wider than the narrowest the panel allows."""
    vw = table.viewport().width()
    assert table.horizontalScrollBar().maximum() == 0
    for col in range(table.columnCount()):
        right = table.columnViewportPosition(col) + table.columnWidth(col)
        assert table.columnViewportPosition(col) >= 0 and right <= vw, (col, right, vw)
    assert table.columnWidth(COL_NAME) >= 100, table.columnWidth(COL_NAME)
    # the numeric columns are as wide as their contents: no number is cut
    fm = table.fontMetrics()
    for col in (COL_ID, COL_COUNT, COL_AREA):
        widest = max(fm.horizontalAdvance(table.item(r, col).text()) for r in range(table.rowCount()))
        assert widest <= table.columnWidth(col), col


def _names_fit_or_elide_with_tooltip(table) -> tuple[int, int]:
    """(names shown whole, names elided); an elided name's tooltip holds the full name."""
    fm = table.fontMetrics()
    pad = 2 * (table.style().pixelMetric(QtWidgets.QStyle.PixelMetric.PM_FocusFrameHMargin, None, table) + 1)
    width = table.columnWidth(COL_NAME)
    whole = elided = 0
    for r in range(table.rowCount()):
        item = table.item(r, COL_NAME)
        shown = short_label_name(item.text())
        assert item.text() in item.toolTip()
        if fm.horizontalAdvance(shown) + pad <= width:
            whole += 1
        else:
            elided += 1
            assert table.textElideMode() == QtCore.Qt.TextElideMode.ElideRight
    return whole, elided


@pytest.mark.slow
def test_at_1400x900_every_column_is_in_view_and_names_are_whole(wide_window, atlas_path):
    table = _open(wide_window, atlas_path)
    assert wide_window.width() == 1400 and wide_window.height() == 900
    _assert_all_columns_in_view(table)
    whole, elided = _names_fit_or_elide_with_tooltip(table)
    assert whole == table.rowCount() == 24 and elided == 0  # the bundled atlas's names all fit


def test_a_long_name_is_elided_with_its_tooltip(wide_window, small_mesh_path):
    win = wide_window
    table = _open(win, small_mesh_path)
    lid = win.labels_panel.add_label(LONG)
    QtWidgets.QApplication.processEvents()
    _assert_all_columns_in_view(table)
    whole, elided = _names_fit_or_elide_with_tooltip(table)
    assert elided == 1 and whole == table.rowCount() - 1
    item = table.item(win.labels_panel._row_of(lid), COL_NAME)
    assert LONG in item.toolTip()


def test_result_shows_other_first_and_paints_bones_only(wide_window, small_mesh_path, tmp_path):
    from atlasseg.core.io import read_mesh, write_mesh

    mesh = read_mesh(small_mesh_path)
    labels = mesh.labels.copy()
    rng = np.random.default_rng(3)
    labels[rng.choice(mesh.n_points, 500, replace=False)] = 0
    result = write_mesh(mesh.with_labels(labels, mesh.table.with_other()), tmp_path / "result.vtp")
    win = wide_window
    table = _open(win, result)
    panel = win.labels_panel
    n_other = int(np.count_nonzero(labels == 0))
    assert table.item(0, COL_ID).text() == "0"
    assert table.item(0, COL_NAME).text() == "other" + OTHER_SUFFIX
    assert "never a bone" in table.item(0, COL_NAME).toolTip()
    assert table.item(0, COL_COUNT).text() == str(n_other)
    assert not (table.item(0, COL_NAME).flags() & QtCore.Qt.ItemFlag.ItemIsSelectable)
    assert table.rowCount() == len(panel.doc.table) + 1
    assert panel.current_label > 0  # a bone, never "other"
    panel.set_current_label(0)
    assert panel.current_label > 0
    table.selectAll()
    assert 0 not in panel.selected_ids()
    assert f"{n_other} other" in panel.summary.text()
    _assert_all_columns_in_view(table)
    # the "other" row hides label 0 like a bone
    table.item(0, 3).setCheckState(QtCore.Qt.CheckState.Unchecked)
    assert 0 in panel.doc.view.hidden


def test_area_text_is_short():
    assert area_text(12.345) == "12.3" and area_text(34878.4) == "34878" and area_text(99.96) == "100.0"


@pytest.mark.slow
def test_a_small_window_keeps_five_rows_of_labels(make_window, atlas_path):
    """At 900x600 the Labels dock keeps five whole rows in view; the tool options below
    scroll instead, and the window is not forced taller than asked."""
    from atlasseg.app.panels.label_table import MIN_ROWS

    win = make_window(interactive=False)
    win.resize(900, 600)
    _open(win, atlas_path)
    win.resize(900, 600)
    for _ in range(10):
        QtWidgets.QApplication.processEvents()
    table = win.labels_panel.table
    assert win.dock("labels").isVisible() and table.isVisible()
    assert table.viewport().height() >= MIN_ROWS * table.rowHeight(0)
    assert win.height() <= 640
    # the Tool options tab, in front below: its fields do not fit, and scroll
    assert win.options_panel.isVisible()
    scroll = win.options_panel.findChild(QtWidgets.QScrollArea)
    assert scroll.verticalScrollBar().maximum() > 0


@pytest.mark.slow
def test_at_1400x900_the_tool_options_fit_below_the_labels(qtbot, tmp_path, atlas_path):
    """As atlasseg-gui starts: a 1400x900 window on the start screen (the dock column
    hidden), then a first atlas shows every dock of the column at once. The tool options
    below the labels show all their fields, none scrolled away (Qt shared the height anew
    by the docks' hints and left them a third of it)."""
    from PySide6 import QtCore

    from atlasseg.app.main_window import MainWindow
    from atlasseg.app.segment import install

    settings = QtCore.QSettings(str(tmp_path / "s.ini"), QtCore.QSettings.Format.IniFormat)
    win = MainWindow(settings, recovery_dir=tmp_path / "rec", interactive=False)
    try:
        install(win)
        win.resize(1400, 900)
        win.show()
        qtbot.waitExposed(win)
        assert win.open_file(atlas_path)
        for _ in range(10):
            QtWidgets.QApplication.processEvents()
        scroll = win.options_panel.findChild(QtWidgets.QScrollArea)
        assert win.options_panel.isVisible() and win.options_panel.visible.isVisible()
        assert scroll.verticalScrollBar().maximum() == 0
        table = win.labels_panel.table
        assert table.viewport().height() >= 8 * table.rowHeight(0)
    finally:
        win.close()

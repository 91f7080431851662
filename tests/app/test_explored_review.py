"""Bugs found by the second XTest session (real X input on the running GUI): the CT path, the
Segment parameters panel, bad input. Each test checks what the user sees."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

pytestmark = pytest.mark.gui

from PySide6 import QtWidgets

from tests.helpers import ROOT


def test_save_parameters_never_proposes_the_package(make_window, monkeypatch, away, tmp_path):
    """Advanced parameters > Save... proposed a bare 'params.json': Enter wrote it into the working
    directory, here the package. It now starts where the window's other save dialogs do (home
    here), and next time in the folder the parameters were saved to."""
    from atlasseg.app.segment import install

    win = make_window()
    wf = install(win)
    panel = wf.run_panel.params_panel
    asked = []
    answers = [tmp_path / "mine" / "p.json", ""]
    (tmp_path / "mine").mkdir()

    def ask(parent, title, start, *a, **k):
        asked.append((title, start))
        return (str(answers.pop(0)), "")

    monkeypatch.setattr(QtWidgets.QFileDialog, "getSaveFileName", staticmethod(ask))
    panel.save_button.click()
    title, start = asked[0]
    assert title == "Save parameters"
    assert Path(start).is_absolute() and not Path(start).resolve().is_relative_to(ROOT.resolve())
    assert Path(start) == away / "params.json"
    assert (tmp_path / "mine" / "p.json").is_file()
    panel.save_button.click()  # the next one starts beside the file just written
    assert Path(asked[1][1]) == tmp_path / "mine" / "params.json"


@pytest.mark.parametrize(
    ("text", "said"),
    [('{"seed": 3, "bogus": 1}', "unknown parameter 'bogus'"), ('{"seed": ', "not valid JSON")],
)
def test_a_refused_parameters_file_is_said(make_window, dialogs, monkeypatch, tmp_path, text, said):
    """Advanced parameters > Load... of a file with an unknown key (or not JSON) did nothing at all:
    the panel's error signal was connected to nothing. The one-line reason is now in a dialog and
    the status bar, and the parameters stay as they were."""
    from atlasseg.app.segment import install

    win = make_window()
    wf = install(win)
    panel = wf.run_panel.params_panel
    path = tmp_path / "p.json"
    path.write_text(text)
    monkeypatch.setattr(QtWidgets.QFileDialog, "getOpenFileName", staticmethod(lambda *a, **k: (str(path), "")))
    panel.load_button.click()
    assert len(dialogs["warning"]) == 1 and said in dialogs["warning"][0] and str(path) in dialogs["warning"][0]
    assert said in win.statusBar().currentMessage()
    assert panel.editors["seed"].value() == 0 and wf.controller.params.seed == 0


def test_a_tilted_series_says_it_was_resampled_in_the_dialog(qtbot, monkeypatch, tmp_path):
    """A 15-degree gantry-tilted DICOM series is resampled onto a regular grid when read: the
    threshold dialog said only the new grid, the tilt and the resampling were in a warning on
    the terminal. The dialog now shows them."""
    from atlasseg.app import volume_open
    from tests.core.volumes.dicom_writer import tilted_positions, write_series

    pos, iop = tilted_positions([2.0] * 12, 15.0)
    write_series(tmp_path / "tilted", pos, iop, rows=32, cols=32, tilt_deg=15.0)
    seen = {}

    def exec_(dialog):
        seen["notes"] = dialog.notes.text() if dialog.notes.isVisibleTo(dialog) else ""
        return QtWidgets.QDialog.DialogCode.Rejected

    monkeypatch.setattr(volume_open.VolumeOpenDialog, "exec", exec_)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert volume_open.open_volume_dialog(None, tmp_path / "tilted") is None
    assert "gantry tilt 15.00 deg" in seen["notes"] and "resampled" in seen["notes"]
    assert str(tmp_path) not in seen["notes"]  # the folder is in the title already


def test_a_regular_series_has_no_note(qtbot, monkeypatch, tmp_path):
    from atlasseg.app import volume_open
    from tests.core.volumes.dicom_writer import tilted_positions, write_series

    pos, iop = tilted_positions([2.0] * 6, 0.0)
    write_series(tmp_path / "axial", pos, iop, rows=24, cols=24)
    seen = {}

    def exec_(dialog):
        seen["visible"] = dialog.notes.isVisibleTo(dialog)
        return QtWidgets.QDialog.DialogCode.Rejected

    monkeypatch.setattr(volume_open.VolumeOpenDialog, "exec", exec_)
    volume_open.open_volume_dialog(None, tmp_path / "axial")
    assert seen == {"visible": False}


@pytest.mark.slow
def test_a_dicom_series_patient_exports_beside_its_folder(make_window, qtbot, monkeypatch, tmp_path):
    """File > Open a CT scan listed no .dcm file (the Scans filter had none), and after a run on
    a series opened from one of its files Export > Label map proposed
    <series>/IM00000.dcm_labels.seg.nrrd: Enter wrote into the DICOM folder, named after one
    slice. The filter lists .dcm files; the exports are named after the series' folder and
    start beside it, and the folder is left as it was."""
    import numpy as np

    from atlasseg.app.segment import install
    from atlasseg.core.io import write_mesh
    from atlasseg.core.mesh import Label, LabelTable
    from atlasseg.core.volumes.surface import bone_surface
    from tests.app.gui_helpers import small_params
    from tests.synthetic_ct import balls, centre_of_grid, write_dicom_series

    c = centre_of_grid(balls([[0, 0, 0]], [1], shape=(20, 28, 28)))
    vol = balls([c + [-4, 0, 0], c + [5, 0, 0]], [7.0, 5.0], shape=(20, 28, 28))
    series = tmp_path / "cd" / "head"
    write_dicom_series(vol, series)
    listed = sorted(p.name for p in series.iterdir())
    m = bone_surface(vol).mesh
    lab = np.where(m.points[:, 0] > c[0], 2, 1).astype(np.int32)
    table = LabelTable((Label(1, "left", (230, 60, 60)), Label(2, "right", (60, 60, 230))))
    atlas = tmp_path / "atlas" / "balls.vtp"
    atlas.parent.mkdir()
    write_mesh(m.with_labels(lab, table), atlas, color_table=True)

    win = make_window(interactive=False)
    wf = install(win)
    filters = []

    def ask_open(parent, title, start, flt, *a, **k):
        filters.append(flt)
        return str(series / listed[0]), ""

    monkeypatch.setattr(QtWidgets.QFileDialog, "getOpenFileName", staticmethod(ask_open))
    menu = win.menuBar().actions()[0].menu()
    next(a for a in menu.actions() if a.text().replace("&", "") == "Open a CT scan…").trigger()
    assert "*.dcm" in filters[0].split(";;")[0]  # the scans filter lists the series' files
    assert win.documents["patient"].scan is not None
    ctl = wf.controller
    ctl.set_atlas_path(atlas)
    wf.run_panel.params_panel.set_params(small_params())
    with qtbot.waitSignal(ctl.run_finished, timeout=120_000):
        wf.run_panel.run_button.click()
    qtbot.waitUntil(lambda: not ctl.running and not wf.finishing, timeout=10_000)

    asked = []

    def ask_save(parent, title, start, *a, **k):
        asked.append((title, start))
        return (start if title == "Export label map" else "", "")

    monkeypatch.setattr(QtWidgets.QFileDialog, "getSaveFileName", staticmethod(ask_save))
    wf.labelmap_action.trigger()
    wf.choose_save_result()
    wf.choose_report()
    proposed = dict(asked)
    assert Path(proposed["Export label map"]) == tmp_path / "cd" / "head_labels.seg.nrrd"
    assert Path(proposed["Save segmentation result"]) == tmp_path / "cd" / "head_labels.vtp"
    assert Path(proposed["Write report"]).parent == tmp_path / "cd"
    qtbot.waitUntil(lambda: not wf.exports.running, timeout=60_000)  # written on a worker
    assert (tmp_path / "cd" / "head_labels.seg.nrrd").is_file()  # Enter in the dialog wrote it there
    assert sorted(p.name for p in series.iterdir()) == listed  # nothing added to the series


@pytest.mark.slow
def test_wrong_vertices_needs_a_ground_truth(make_window, qtbot, case_files):
    """Review > colour by offered 'Wrong vertices (vs. truth)' without a ground truth: chosen, the
    combo named it while the view kept the label colours. It is greyed (with a tooltip saying
    why) until a truth is loaded, and clearing the truth while it is shown goes back to Labels."""
    from PySide6 import QtCore

    from atlasseg.app.segment import install
    from tests.app.gui_helpers import run_and_wait, small_params

    win = make_window()
    wf = install(win)
    wf.controller.set_atlas_path(case_files["atlas"])
    wf.controller.set_patient_path(case_files["patient"])
    wf.run_panel.sync_from_controller()
    run_and_wait(qtbot, wf, small_params())
    combo = wf.review_panel.mode
    i = combo.findData("wrong")
    assert combo.isEnabled() and not combo.model().item(i).isEnabled()
    assert "ground truth" in combo.itemData(i, QtCore.Qt.ItemDataRole.ToolTipRole)
    wf.controller.load_truth(case_files["truth"])
    assert combo.model().item(i).isEnabled() and combo.currentData() == "wrong"
    assert wf.stage_viewer.color_mode == "wrong"
    wf.review_panel.clear_truth.click()
    assert not combo.model().item(i).isEnabled()
    assert combo.currentData() == "labels" and wf.stage_viewer.color_mode == "labels"


def test_a_figures_definition_stays_under_the_cursor(make_window, qtbot):
    """Hovering a run figure's name (Segment panel) showed its definition, then ~0.7 s later the
    tooltip event reached the figures box, whose own tooltip ('The last run's figures: hover over
    a figure's name...') replaced it. The definition is now what the tooltip event shows."""
    from PySide6 import QtCore, QtGui

    from atlasseg.app.segment import install
    from atlasseg.app.segment.figures import DEFINITIONS

    win = make_window()
    wf = install(win)
    win.show()
    info = wf.stage_viewer.info
    qtbot.waitExposed(win)
    key = next(iter(DEFINITIONS))
    name, text = DEFINITIONS[key]
    info.linkHovered.emit(f"tip:{key}")
    pos = QtCore.QPoint(5, 5)
    event = QtGui.QHelpEvent(QtCore.QEvent.Type.ToolTip, pos, info.mapToGlobal(pos))
    QtWidgets.QApplication.sendEvent(info, event)
    assert name in QtWidgets.QToolTip.text() and text in QtWidgets.QToolTip.text()
    info.linkHovered.emit("")  # off the names: the box's own tooltip again
    QtWidgets.QApplication.sendEvent(info, QtGui.QHelpEvent(QtCore.QEvent.Type.ToolTip, pos, info.mapToGlobal(pos)))
    assert "The last run's figures" in QtWidgets.QToolTip.text()

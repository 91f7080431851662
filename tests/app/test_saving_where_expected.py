"""Saving where the user expects (found with XTest): the result is saved its own way from the
question on close and from File ▸ Save, and stays saved (its name in the title, no *, Ctrl+S
writes it again without asking); save dialogs never propose the installed package's resources
folder (the bundled atlas and sample are opened from there); an atlas is never saved over the
file of another open document; File ▸ Open a CT scan opens a scan as the patient."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.gui

from PySide6 import QtWidgets

from atlasseg.core.io import read_color_table, read_mesh
from atlasseg.core.io.markups import read_landmarks
from tests.app.gui_helpers import run_and_wait, small_params
from tests.helpers import RESOURCES

SAVE = QtWidgets.QMessageBox.StandardButton.Save


class SaveDialogs:
    """Records each save dialog's (title, proposed path) and answers with the next path given."""

    def __init__(self, monkeypatch) -> None:
        self.asked: list[tuple[str, str]] = []
        self.answers: list[Path] = []
        monkeypatch.setattr(QtWidgets.QFileDialog, "getSaveFileName", staticmethod(self._ask))

    def _ask(self, parent, title, start, *a, **k):
        self.asked.append((title, start))
        return (str(self.answers.pop(0)) if self.answers else "", "")


@pytest.fixture
def save_dialogs(monkeypatch):
    return SaveDialogs(monkeypatch)


@pytest.fixture
def atlas_with_landmarks(case_files, tmp_path):
    """The small atlas with 4 landmarks beside it (they are carried onto the result)."""
    import shutil

    from atlasseg.core.io.markups import LandmarkSet, write_landmarks

    p = tmp_path / "atlas" / "small_atlas.vtp"
    p.parent.mkdir()
    shutil.copy(case_files["atlas"], p)
    pts = read_mesh(p).points[np.random.default_rng(0).choice(2000, 4, replace=False)]
    write_landmarks(LandmarkSet(pts, ("a", "b", "c", "d")), p.with_name("small_atlas.mrk.json"))
    return p


@pytest.fixture
def result(make_window, qtbot, case_files, atlas_with_landmarks):
    """(window, workflow) with a finished run on the small case, the result edited in Review."""
    from atlasseg.app.segment import install

    win = make_window()
    wf = install(win)
    wf.controller.set_atlas_path(atlas_with_landmarks)
    wf.controller.set_patient_path(case_files["patient"])
    wf.run_panel.sync_from_controller()
    run_and_wait(qtbot, wf, small_params())
    doc = win.documents["result"]
    assert win.workspace.active_key == "result"
    doc.paint("fix", np.arange(40), int(doc.table.ids[0]))
    assert win.isWindowModified()
    yield win, wf, doc
    win.interactive = False
    win.close()


def _same_labels_on_disk(path: Path, doc) -> None:
    back = read_mesh(path)
    np.testing.assert_array_equal(back.labels, doc.labels)
    assert [e.name for e in read_color_table(path.with_suffix(".ctbl"))] == list(doc.table.names)


@pytest.mark.slow
def test_close_saves_the_result_its_own_way(result, save_dialogs, monkeypatch, tmp_path):
    """Quit with an edited result, answer Save: the result's own dialog, proposing
    <patient>_labels.vtp; the result and its colour table are written; the window closes."""
    win, wf, doc = result
    monkeypatch.setattr(QtWidgets.QMessageBox, "exec", lambda self: SAVE)
    out = tmp_path / "mine_labels.vtp"
    save_dialogs.answers.append(out)
    assert win.close()
    assert [t for t, _ in save_dialogs.asked] == ["Save segmentation result"]
    assert Path(save_dialogs.asked[0][1]).name == "patient_labels.vtp"
    _same_labels_on_disk(out, doc)
    moved = read_landmarks(tmp_path / "mine_labels.mrk.json")  # the transferred landmarks beside it
    assert moved.labels == ("a", "b", "c", "d")
    np.testing.assert_allclose(moved.points, wf.controller.run.landmarks.landmarks.points, atol=1e-6)
    assert wf._closed and win.viewport._closed


@pytest.mark.slow
def test_a_saved_result_stays_saved_and_ctrl_s_saves_it_again(result, save_dialogs, qtbot, tmp_path):
    """Export ▸ Save result: the title names the file without *; after another edit Ctrl+S
    writes the same file again without a dialog."""
    win, wf, doc = result
    out = tmp_path / "fixed_labels.vtp"
    save_dialogs.answers.append(out)
    wf.result_actions[0].trigger()  # Export ▸ Save result…
    assert len(save_dialogs.asked) == 1
    assert win.windowTitle().startswith("fixed_labels.vtp") and not win.isWindowModified()
    assert doc.path == out and not doc.dirty
    _same_labels_on_disk(out, doc)
    doc.paint("fix again", np.arange(40, 90), int(doc.table.ids[1]))
    assert win.isWindowModified()
    win.save_action.trigger()  # Ctrl+S
    assert len(save_dialogs.asked) == 1, "Ctrl+S asked again"
    assert not win.isWindowModified()
    _same_labels_on_disk(out, doc)
    # Save as asks again, proposing the file's own name in its folder
    win.save_as()
    assert save_dialogs.asked[1] == ("Save segmentation result", str(out))


@pytest.mark.slow
def test_save_dialogs_never_propose_the_resources(window, save_dialogs, away, tmp_path):
    """The bundled atlas open: Save as, the colour table export and the screenshot propose the
    home directory (the working directory is inside the package), with the file's own name;
    after a save elsewhere, that folder."""
    window.open_file(RESOURCES / "skull_atlas.vtp")
    window.save_as()
    window.labels_panel.export_table()
    window.choose_screenshot()
    assert [(t, Path(s)) for t, s in save_dialogs.asked] == [
        ("Save atlas as", away / "skull_atlas.vtp"),
        ("Export colour table", away / "skull_atlas.ctbl"),
        ("Save screenshot", away / "atlasseg.png"),
    ]
    # Ctrl+S on the bundled atlas asks (it is not written into the install)
    mine = tmp_path / "work" / "my_atlas.vtp"
    mine.parent.mkdir()
    save_dialogs.answers.append(mine)
    assert window.save()
    assert save_dialogs.asked[-1] == ("Save atlas as", str(away / "skull_atlas.vtp"))
    assert mine.is_file() and window.doc.path == mine
    window.open_file(RESOURCES / "sample_patient.vtp", "patient")
    window.set_active("patient")
    window.save_as()
    assert save_dialogs.asked[-1] == ("Save atlas as", str(mine.parent / "sample_patient.vtp"))


def test_the_working_directory_outside_the_package_is_proposed(window, save_dialogs, away, monkeypatch, tmp_path):
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    window.open_file(RESOURCES / "skull_atlas.vtp")
    window.save_as()
    assert save_dialogs.asked == [("Save atlas as", str(cwd / "skull_atlas.vtp"))]


def test_an_atlas_is_not_saved_over_another_open_file(window, save_dialogs, small_mesh_path, tmp_path):
    """Save as onto the patient's file is refused in a dialog; the patient file is unchanged."""
    import shutil

    patient = tmp_path / "patient.vtp"
    shutil.copy(small_mesh_path, patient)
    before = patient.read_bytes()
    window.open_file(RESOURCES / "skull_atlas.vtp")
    window.open_file(patient, "patient")
    window.set_active("atlas")
    window.doc.paint("edit", np.arange(10), int(window.doc.table.ids[0]))
    save_dialogs.answers.append(patient)
    assert not window.save_as()
    assert patient.read_bytes() == before
    assert f"{patient} would overwrite the input" in window.errors[-1]
    assert window.isWindowModified()


@pytest.mark.slow
def test_file_menu_opens_a_ct_scan(window, monkeypatch, tmp_path):
    """File ▸ Open a CT scan… asks for a scan, and the file chosen opens as the patient."""
    import SimpleITK as sitk

    from tests.synthetic_ct import balls, centre_of_grid

    c = centre_of_grid(balls([[0, 0, 0]], [1]))
    path = tmp_path / "head.nii.gz"
    sitk.WriteImage(balls([c], [8.0]).to_sitk(), str(path))
    asked = []

    def ask(parent, title, start, flt, *a, **k):
        asked.append((title, flt))
        return str(path), ""

    monkeypatch.setattr(QtWidgets.QFileDialog, "getOpenFileName", staticmethod(ask))
    window.interactive = False  # the threshold dialog takes its suggested threshold
    menu = window.menuBar().actions()[0].menu()
    action = next(a for a in menu.actions() if a.text().replace("&", "") == "Open a CT scan…")
    action.trigger()
    assert asked and asked[0][0] == "Open a CT scan" and asked[0][1].startswith("Scans (")
    patient = window.documents["patient"]
    assert patient.path == path and patient.scan is not None

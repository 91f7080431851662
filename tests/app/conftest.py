"""GUI fixtures: an isolated main window (own settings and recovery dir) and sample meshes."""

from __future__ import annotations

import gc

import numpy as np
import pytest

from tests.conftest import PARTS_DIR, RESOURCES

pytest.importorskip("PySide6")
pytest.importorskip("pyvistaqt")


def _parts_atlas():
    """A ~30k-vertex two-bone atlas (left parietal labelled, frontal unlabelled)."""
    from atlasseg.core.io import read_mesh
    from atlasseg.core.mesh import LabelledMesh, LabelTable

    a = read_mesh(PARTS_DIR / "FMA52789.stl")
    b = read_mesh(PARTS_DIR / "FMA52734.stl")
    pts = np.r_[a.points, b.points]
    faces = np.r_[a.faces, b.faces + a.n_points]
    labels = np.r_[np.full(a.n_points, 1, np.int32), np.zeros(b.n_points, np.int32)]
    table = LabelTable.from_arrays([1], ["left parietal bone"], [(40, 90, 230)])
    return LabelledMesh(pts, faces, labels, table)


@pytest.fixture(scope="session")
def atlas_path(tmp_path_factory):
    """The bundled atlas if it is there, else one built from two BodyParts3D bones."""
    bundled = RESOURCES / "skull_atlas.vtp"
    if bundled.exists():
        return bundled
    if not PARTS_DIR.exists():
        pytest.skip("neither resources/skull_atlas.vtp nor the shared data are available")
    from atlasseg.core.io import write_mesh

    path = tmp_path_factory.mktemp("atlas") / "parts_atlas.vtp"
    write_mesh(_parts_atlas(), path)
    return path


@pytest.fixture(scope="session")
def small_mesh_path(tmp_path_factory):
    """A fast two-bone mesh for the editing tests (always built from the shared data)."""
    if not PARTS_DIR.exists():
        pytest.skip("shared data not available")
    from atlasseg.core.io import write_mesh

    path = tmp_path_factory.mktemp("small") / "two_bones.vtp"
    write_mesh(_parts_atlas(), path)
    return path


@pytest.fixture
def dialogs(monkeypatch):
    """Record (instead of show) message boxes; answers can be set per test."""
    from PySide6 import QtWidgets

    log = {"warning": [], "question": [], "answer": QtWidgets.QMessageBox.StandardButton.Yes}

    def warning(parent, title, text, *a, **k):
        log["warning"].append(text)
        return QtWidgets.QMessageBox.StandardButton.Ok

    def question(parent, title, text, *a, **k):
        log["question"].append(text)
        return log["answer"]

    monkeypatch.setattr(QtWidgets.QMessageBox, "warning", staticmethod(warning))
    monkeypatch.setattr(QtWidgets.QMessageBox, "critical", staticmethod(warning))
    monkeypatch.setattr(QtWidgets.QMessageBox, "question", staticmethod(question))
    # a "save changes?" box would block a test run: answer Discard
    monkeypatch.setattr(QtWidgets.QMessageBox, "exec",
                        lambda self: QtWidgets.QMessageBox.StandardButton.Discard)
    return log


@pytest.fixture
def make_window(qtbot, tmp_path, dialogs):
    """Factory for main windows sharing one settings file and recovery dir; all are closed
    at teardown and their QtInteractors must be finalised (no leaks)."""
    from PySide6 import QtCore

    from atlasseg.app.main_window import MainWindow

    made = []
    settings_path = tmp_path / "settings.ini"
    recovery = tmp_path / "recovery"

    def make(**kw):
        settings = QtCore.QSettings(str(settings_path), QtCore.QSettings.Format.IniFormat)
        win = MainWindow(settings, recovery_dir=recovery, **kw)
        win.resize(1000, 700)
        win.show()
        qtbot.waitExposed(win)
        win.activateWindow()  # shortcuts need the active window (no window manager here)
        qtbot.waitUntil(win.isActiveWindow, timeout=3000)
        made.append(win)
        return win

    yield make
    for win in made:
        win.interactive = False  # no "save changes?" question at teardown
        if not win.viewport._closed:
            win.close()
        plotter = win.viewport.plotter
        assert win.viewport._closed
        assert getattr(plotter, "_closed", True), "QtInteractor left open"
        assert getattr(plotter, "_RenderWindow", None) is None
    made.clear()
    gc.collect()


@pytest.fixture
def window(make_window):
    return make_window()

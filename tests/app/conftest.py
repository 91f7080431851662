"""GUI fixtures: an isolated main window (own settings and recovery dir) and sample meshes."""

from __future__ import annotations

import gc

import pytest

from tests.helpers import RESOURCES, ROOT, two_bone_atlas

pytest.importorskip("PySide6")
pytest.importorskip("pyvistaqt")

from tests.app.gui_helpers import atlas_copy, case_files  # noqa: F401 - fixtures for every GUI test

#: modules whose windows make their own reference renderer: the never-frozen test times the
#: GUI thread's stalls, the first picture's setup included
OWN_REFERENCE_ATLAS = ("tests/app/test_never_frozen.py",)


@pytest.fixture(scope="session")
def shared_reference_atlas():
    """One off-screen renderer of the reference panel's picture for every window of the
    session. Each window made its own on its first reference picture (the bundled atlas
    read, drawn off-screen, its shaders compiled: 2-5 s with software GL, in most editor
    tests). The pictures are the same: each ``image()`` sets the colours and the camera
    afresh. A window's close leaves it open; the session closes it at the end. A
    ReferenceAtlas a test makes itself is its own."""
    from atlasseg.app.panels import reference_images
    from atlasseg.app.panels.reference_atlas import ReferenceAtlas

    class SessionReferenceAtlas(ReferenceAtlas):
        def close(self) -> None:  # a window closing: kept for the next window
            pass

    shared = SessionReferenceAtlas()
    state = {"on": True}
    panel_init = reference_images.ReferenceImagesPanel.__init__

    def init(self, *args, **kwargs):
        panel_init(self, *args, **kwargs)
        if state["on"]:
            self._ref = shared

    patch = pytest.MonkeyPatch()
    patch.setattr(reference_images.ReferenceImagesPanel, "__init__", init)
    yield state
    patch.undo()
    ReferenceAtlas.close(shared)


@pytest.fixture(autouse=True)
def _reference_atlas_of_the_session(request, shared_reference_atlas):
    """The shared reference renderer for this test's windows, but in OWN_REFERENCE_ATLAS."""
    own = request.node.nodeid.startswith(OWN_REFERENCE_ATLAS)
    shared_reference_atlas["on"] = not own
    yield
    shared_reference_atlas["on"] = True


@pytest.fixture(scope="session")
def atlas_path():
    """The bundled atlas."""
    path = RESOURCES / "skull_atlas.vtp"
    assert path.exists(), "resources/skull_atlas.vtp missing: run make resources"
    return path


@pytest.fixture(scope="session")
def small_mesh_path(tmp_path_factory):
    """A fast two-bone mesh for the editing tests: the bundled atlas's left parietal bone
    (labelled 1) and frontal bone (unlabelled), ~15k vertices (tests.helpers.two_bone_atlas)."""
    from atlasseg.core.io import write_mesh

    path = tmp_path_factory.mktemp("small") / "two_bones.vtp"
    write_mesh(two_bone_atlas(), path)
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
    monkeypatch.setattr(QtWidgets.QMessageBox, "exec", lambda self: QtWidgets.QMessageBox.StandardButton.Discard)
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


@pytest.fixture
def away(monkeypatch, tmp_path):
    """The home directory in tmp_path, the working directory the repository (inside the package)."""
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.chdir(ROOT)
    return home

"""Helpers of the GUI tests: real mouse events, screen projections, a small segmentation case.

Shared by several test modules (tests import helpers from here, never from each other).
``case_files`` is a fixture; tests/app/conftest.py makes it available to every GUI test.
"""

from __future__ import annotations

import numpy as np
import pytest
from PySide6 import QtCore, QtGui, QtWidgets

from atlasseg.core.io import read_mesh, write_mesh
from atlasseg.core.mesh import LabelledMesh
from atlasseg.core.runs.params import SegmentParams, preset_params
from tests.helpers import RESOURCES

LEFT = QtCore.Qt.MouseButton.LeftButton
NOBUTTON = QtCore.Qt.MouseButton.NoButton
RUN_TIMEOUT = 120_000  # ms for one segmentation run in the GUI


def send(widget, kind: str, pos: QtCore.QPointF, held=LEFT) -> None:
    """One real QMouseEvent through the widget's event filters, then let timers run."""
    types = {
        "press": QtCore.QEvent.Type.MouseButtonPress,
        "move": QtCore.QEvent.Type.MouseMove,
        "release": QtCore.QEvent.Type.MouseButtonRelease,
    }
    button = NOBUTTON if kind == "move" else LEFT
    buttons = NOBUTTON if kind == "release" else held
    ev = QtGui.QMouseEvent(
        types[kind],
        pos,
        widget.mapToGlobal(pos),
        button,
        buttons,
        QtCore.Qt.KeyboardModifier.NoModifier,
    )
    QtWidgets.QApplication.sendEvent(widget, ev)


def settle(qtbot, ms: int = 40) -> None:
    qtbot.wait(ms)  # the tools coalesce moves on a 15 ms timer


def screen_xy(win, key: str, points: np.ndarray) -> np.ndarray:
    """(k, 2) logical widget coordinates (y down) of mesh-frame ``points``."""
    vp = win.viewport
    disp = vp.world_to_display(key, points)
    ratio = vp.plotter.devicePixelRatioF()
    h_dev = vp.plotter.render_window.GetSize()[1]
    return np.c_[disp[:, 0] / ratio, (h_dev - 1 - disp[:, 1]) / ratio]


def visible_vertices(win, key: str, rng, count: int, margin: int = 40) -> np.ndarray:
    """``count`` random vertices that face the camera, pass the depth test and lie inside."""
    vp = win.viewport
    doc = win.workspace.get(key)
    vp.render()
    xy = screen_xy(win, key, doc.points)
    w, h = vp.widget.width(), vp.widget.height()
    inside = (xy[:, 0] > margin) & (xy[:, 0] < w - margin) & (xy[:, 1] > margin) & (xy[:, 1] < h - margin)
    to_cam = vp.camera_position(key) - doc.points
    facing = np.einsum("ij,ij->i", doc.normals, to_cam) > 0.3 * np.linalg.norm(to_cam, axis=1)
    cand = np.flatnonzero(inside & facing)
    # clearly visible: the z-buffer in a 7x7 device-pixel window around the projection is
    # the vertex's own depth (no silhouette or other surface within a few pixels)
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkCommonCore import vtkFloatArray

    rw = vp.plotter.render_window
    wd, hd = rw.GetSize()
    buf = vtkFloatArray()
    rw.GetZbufferData(0, 0, wd - 1, hd - 1, buf)
    z = vtk_to_numpy(buf).reshape(hd, wd)
    disp = vp.world_to_display(key, doc.points[cand])
    xi, yi = np.round(disp[:, 0]).astype(int), np.round(disp[:, 1]).astype(int)
    ok = np.abs(z[yi, xi] - disp[:, 2]) < 5e-4
    for dy in range(-3, 4):
        for dx in range(-3, 4):
            zz = z[np.clip(yi + dy, 0, hd - 1), np.clip(xi + dx, 0, wd - 1)]
            ok &= np.abs(zz - disp[:, 2]) < 2e-3
    cand = cand[ok]
    assert len(cand) >= count, f"only {len(cand)} visible vertices"
    return rng.choice(cand, size=count, replace=False)


@pytest.fixture(scope="module")
def case_files(tmp_path_factory):
    """A ~2.5k-vertex atlas, a synthetic ~3k-vertex patient and its truth, as files."""
    from atlasseg.core.runs.validate import CaseSpec, make_case
    from tests.helpers import decimated_atlas

    atlas = decimated_atlas(read_mesh(RESOURCES / "skull_atlas.vtp", require_labels=True), 2500)
    case = make_case(atlas, CaseSpec(seed=4, patient_points=3000, deform=0.04))
    d = tmp_path_factory.mktemp("segcase")
    paths = {"atlas": d / "atlas.vtp", "patient": d / "patient.vtp", "truth": d / "truth.vtp"}
    write_mesh(atlas, paths["atlas"])
    write_mesh(case.patient, paths["patient"])
    write_mesh(
        LabelledMesh(case.patient.points, case.patient.faces, case.truth, atlas.table),
        paths["truth"],
    )
    return paths


def small_params(seed: int = 1) -> SegmentParams:
    p = preset_params("fast")
    data = p.to_dict()
    data["rigid"]["n_samples"] = 800
    data["elastic"]["n_control"] = 300
    data["seed"] = seed
    return SegmentParams.from_dict(data, base=SegmentParams())


def run_and_wait(qtbot, wf, params=None):
    ctl = wf.controller
    if params is not None:
        wf.run_panel.params_panel.set_params(params)
    stages = []
    ctl.stage_reached.connect(stages.append)
    # each listed signal fires once per run, in this order (stage_reached fires per stage)
    with qtbot.waitSignals(
        [ctl.running_changed, ctl.run_finished],
        order="strict",
        timeout=RUN_TIMEOUT,
        check_params_cbs=[lambda running: running, None],
    ):
        wf.run_panel.run_button.click()
    assert stages == ["input", "rigid", "elastic", "labels"]
    qtbot.waitUntil(lambda: not ctl.running and not wf.finishing, timeout=10_000)
    assert ctl.last_error is None
    return ctl.run


@pytest.fixture
def atlas_copy(case_files, tmp_path):
    """The small test atlas in a folder of its own (its landmarks get saved beside it)."""
    import shutil

    p = tmp_path / "small_atlas.vtp"
    shutil.copy(case_files["atlas"], p)
    return p


def open_atlas(win, path):
    """Open ``path`` as the atlas at 1400x900, seen from the left, with the Landmark tool on;
    returns the atlas workspace."""
    win.resize(1400, 900)
    QtWidgets.QApplication.processEvents()
    assert win.open_file(path, "atlas")
    win.viewport.view_preset("left")
    win.viewport.reset_camera()
    win.tools.invalidate()
    win.tools.set_tool("landmark")
    return win.workspace.get("atlas")

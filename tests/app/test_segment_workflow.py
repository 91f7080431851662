"""The Segment workflow walked through the GUI (pytest-qt under Xvfb): run, cancel, fail,
stage views, review, correct + undo, export. Most tests use a small synthetic case; one runs
the bundled atlas and patient and checks the labels against the headless CLI."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

pytestmark = pytest.mark.gui

from PySide6 import QtWidgets

from atlasseg.core.io import read_color_table, read_mesh
from atlasseg.core.progress import Progress
from atlasseg.core.runs.params import preset_params
from tests.app.gui_helpers import RUN_TIMEOUT, run_and_wait, small_params
from tests.helpers import RESOURCES, ROOT, distinctive, label_pixels


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture
def seg(make_window):
    """(window, workflow) with the Segment workflow installed."""
    from atlasseg.app.segment import install

    win = make_window()
    wf = install(win)
    win.resize(1500, 950)
    wf.layout_for_screenshot()  # a big stage view for the pixel probes
    yield win, wf
    win.interactive = False
    win.close()
    assert wf._closed and all(v._closed for v in wf.stage_viewer.viewports()), "stage viewports left open"


@pytest.fixture
def done(seg, qtbot, case_files):
    """A window with a finished run on the small case."""
    win, wf = seg
    wf.controller.set_atlas_path(case_files["atlas"])
    wf.controller.set_patient_path(case_files["patient"])
    wf.run_panel.sync_from_controller()
    run_and_wait(qtbot, wf, small_params())
    return win, wf


# ----------------------------------------------------------------------------- pixel probes
def probe_labels(view, table, labels, need: int = 3, min_px: int = 80):
    ids = distinctive(table, labels)
    img = view.screenshot()
    found = label_pixels(img, [table.get(i).color for i in ids])
    seen = [ids[k] for k, c in found.items() if c >= min_px]
    if len(seen) < need:
        from PySide6 import QtGui

        h, w = img.shape[:2]
        QtGui.QImage(np.ascontiguousarray(img[..., :3]).data, w, h, 3 * w, QtGui.QImage.Format.Format_RGB888).save(
            "/tmp/probe_failed.png"
        )
    assert len(seen) >= need, f"label colours on screen: {found} of {ids}"
    return img


# ----------------------------------------------------------------------------- tests
@pytest.mark.slow
def test_bundled_run_matches_cli(seg, qtbot, tmp_path):
    """Run the bundled atlas and patient through the GUI; every vertex is labelled and the
    labels are the headless CLI's for the same parameters and seed."""
    win, wf = seg
    ctl = wf.controller
    assert ctl.atlas_path == RESOURCES / "skull_atlas.vtp"  # the defaults
    assert ctl.patient_path == RESOURCES / "sample_patient.vtp"
    wf.run_panel.params_panel.set_params(preset_params("fast"))
    seed = 7
    wf.run_panel.params_panel.editors["seed"].w.setValue(seed)  # through the form
    assert wf.run_panel.params_panel.params().seed == seed
    cfg = wf.run_panel.params_panel.save(tmp_path / "params.json")
    # the headless CLI on the same inputs, parameters and seed, run meanwhile on another core
    out = tmp_path / "cli.vtp"
    cli = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "atlasseg",
            "segment",
            str(RESOURCES / "skull_atlas.vtp"),
            str(RESOURCES / "sample_patient.vtp"),
            "-o",
            str(out),
            "--config",
            str(cfg),
            "--seed",
            str(seed),
            "-q",
        ],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        events = []
        ctl.progress.connect(lambda f, s, m: events.append(f))
        run = run_and_wait(qtbot, wf)
        assert events and min(events) >= 0.0 and max(events) == pytest.approx(1.0)
        assert wf.run_panel.progress.value() == wf.run_panel.progress.maximum()
        doc = win.documents["result"]
        assert doc is ctl.document and win.workspace.active_key == "result"
        # every vertex labelled, but for the "not skull" class (0: surface with no atlas counterpart)
        assert doc.n_points == run.patient.n_points and np.mean(doc.labels > 0) > 0.9
        assert run.stages_seen == ["input", "rigid", "elastic", "labels"]
        _stdout, stderr = cli.communicate(timeout=300)
    finally:
        if cli.poll() is None:
            cli.kill()
            cli.communicate()
    assert cli.returncode == 0, stderr
    np.testing.assert_array_equal(read_mesh(out).labels, doc.labels)


@pytest.mark.slow
def test_small_run_views_and_stages(done, qtbot):
    """Every stage view renders with the label colours; the info shows the ICP/TPS figures."""
    _win, wf = done
    sv = wf.stage_viewer
    run = wf.controller.run
    atlas = run.atlas
    text = sv.info.text()
    for word in (
        "surface gap after alignment",
        "size ratio",
        "alignment steps",
        "surface gap after warping",
        "time per stage",
    ):
        assert word in text
    sv.set_opacity(1.0)
    for stage in ("input", "rigid", "elastic", "labels"):
        wf.show_stage(stage)
        assert sv.stage == stage
        assert sv.stage_tabs.currentIndex() == ("input", "rigid", "elastic", "labels").index(stage)
        qtbot.wait(10)
        if stage == "labels":
            probe_labels(sv.view, atlas.table, wf.controller.document.labels)
        elif stage == "input":  # as loaded: the atlas and the patient far apart, small
            probe_labels(sv.view, atlas.table, atlas.labels, need=2, min_px=8)
        else:
            probe_labels(sv.view, atlas.table, atlas.labels)
    # the stage tabs drive the same switch
    sv.stage_tabs.setCurrentIndex(1)
    assert sv.stage == "rigid"
    # beside it: no registration and rigid only, as label colours
    probe_labels(sv.compare_view, atlas.table, run.stages["rigid"].patient_labels, need=2)
    # linked side-by-side views
    sv.pages.setCurrentIndex(1)
    qtbot.wait(10)
    probe_labels(sv.atlas_view, atlas.table, atlas.labels)
    probe_labels(sv.patient_view, atlas.table, wf.controller.document.labels)
    cam_a = sv.atlas_view.plotter.renderer.GetActiveCamera()
    cam_p = sv.patient_view.plotter.renderer.GetActiveCamera()
    cam_a.Azimuth(40)
    cam_a.Modified()
    rot = sv.link.rotation
    da = np.subtract(cam_a.GetPosition(), cam_a.GetFocalPoint())
    dp = np.subtract(cam_p.GetPosition(), cam_p.GetFocalPoint())
    cos = np.dot(rot @ da, dp) / np.linalg.norm(da) / np.linalg.norm(dp)
    assert cos > 0.999  # the patient camera followed


@pytest.mark.slow
def test_review_modes_focus_and_truth(done, qtbot, case_files):
    _win, wf = done
    ctl, sv, rp = wf.controller, wf.stage_viewer, wf.review_panel
    doc = ctl.document
    # the per-label table: counts and areas of the result
    rows = {r.id: r for r in rp.rows}
    for lid, n in zip(*np.unique(doc.labels, return_counts=True)):
        assert rows[int(lid)].vertices == n
    assert sum(r.area for r in rp.rows) == pytest.approx(doc.vertex_areas.sum())
    assert rp.table.rowCount() == len(rp.rows)
    # colour by confidence / distance: scalar bar shown, viridis colours on screen
    for mode in ("confidence", "distance"):
        rp.set_mode(mode)
        assert sv.stage == "labels" and sv.color_mode == mode and sv.view.scalar_bar_visible
        assert _win.viewport.scalar_bar_visible  # the Review 3-D view has the legend too
    rp.set_mode("labels")
    assert not sv.view.scalar_bar_visible and not _win.viewport.scalar_bar_visible
    # uncertain vertices highlighted in magenta
    rp.threshold.setValue(0.6)
    rp.set_mode("uncertain")
    from atlasseg.app.model import review

    conf = ctl.run.result.mesh.point_data["confidence"]
    n_unc = int((conf < 0.6).sum())
    rgba = sv.view.colors_view("patient")
    assert np.count_nonzero(np.all(rgba[:, :3] == review.HIGHLIGHT, axis=1)) == n_unc
    # clicking a row focuses that label
    big = max((r for r in rp.rows if r.id), key=lambda r: r.vertices)
    row = rp.row_of(big.id)
    rp.table.cellClicked.emit(row, 2)
    assert sv.focus_label == big.id
    fp = np.array(sv.view.plotter.renderer.GetActiveCamera().GetFocalPoint())
    sel = ctl.run.patient.points[doc.labels == big.id]
    lo, hi = sel.min(0), sel.max(0)
    assert np.all(fp >= lo - 1e-6) and np.all(fp <= hi + 1e-6)
    rp.clear_focus.click()
    assert sv.focus_label is None
    # ground truth: accuracy, Dice, wrong vertices highlighted
    ev = ctl.load_truth(case_files["truth"])
    truth = read_mesh(case_files["truth"])
    assert ev.accuracy == pytest.approx(np.mean(doc.labels == truth.labels))
    assert ev.accuracy > 0.6
    assert sv.color_mode == "wrong"
    rgba = sv.view.colors_view("patient")
    assert np.count_nonzero(np.all(rgba[:, :3] == review.HIGHLIGHT, axis=1)) == ev.n_wrong
    assert not rp.table.isColumnHidden(5) and "accuracy" in rp.truth_label.text()
    assert {r.id for r in rp.rows if r.dice is not None} >= {int(i) for i in np.unique(truth.labels) if i}


@pytest.mark.slow
def test_correct_and_undo(done, qtbot, case_files):
    """The editor's tools paint the result; undo restores it; the views follow."""
    from atlasseg.app.viewport import Pick

    win, wf = done
    ctl = wf.controller
    doc = win.documents["result"]
    before = doc.labels.copy()
    ctl.load_truth(case_files["truth"])
    acc0 = ctl.evaluation.accuracy
    counts = {r.id: r.vertices for r in wf.review_panel.rows}
    # flood from a vertex of one label with another label
    v = int(np.flatnonzero(doc.labels == np.bincount(doc.labels).argmax())[0])
    other = next(int(i) for i in doc.table.ids if i != doc.labels[v])
    win.tools.settings.front_only = False
    win.tools.settings.visible_only = False
    win.tools.settings.n_neighbours = 40
    win.tools.set_tool("flood")
    win.labels_panel.set_current_label(other)
    step = win.tools.click(Pick("result", v, -1, doc.points[v]))
    assert step is not None
    changed = np.flatnonzero(doc.labels != before)
    assert len(changed) and np.all(doc.labels[changed] == other)
    wf.refresh_now()
    assert wf.review_panel.rows[wf.review_panel.row_of(other)].vertices == counts[other] + len(changed)
    wf.show_stage("labels")
    wf.review_panel.set_mode("labels")
    rgba = wf.stage_viewer.view.colors_view("patient")
    assert np.all(rgba[changed, :3] == doc.table.get(other).color)  # the stage view followed
    truth = read_mesh(case_files["truth"]).labels
    assert ctl.evaluation.accuracy == pytest.approx(np.mean(doc.labels == truth))  # re-compared
    # the corrected mesh is what gets saved
    assert np.array_equal(ctl.result_mesh().labels, doc.labels)
    win.undo()
    np.testing.assert_array_equal(doc.labels, before)
    wf.refresh_now()
    assert {r.id: r.vertices for r in wf.review_panel.rows} == counts
    assert ctl.evaluation.accuracy == pytest.approx(acc0)
    rgba = wf.stage_viewer.view.colors_view("patient")
    assert np.all(rgba[changed, :3] == np.array([doc.table.get(int(i)).color for i in before[changed]]))
    win.redo()
    assert np.all(doc.labels[changed] == other)


@pytest.mark.slow
def test_export_and_read_back(done, tmp_path):
    _win, wf = done
    ctl = wf.controller
    doc = ctl.document
    doc.paint("fix", np.arange(30), int(doc.table.ids[0]))  # a correction is exported too
    mesh = ctl.result_mesh()
    for suffix in (".vtp", ".ply"):
        path = tmp_path / f"result{suffix}"
        assert wf.save_result(path)
        back = read_mesh(path)
        np.testing.assert_array_equal(back.labels, mesh.labels)
        np.testing.assert_allclose(back.points, mesh.points, rtol=0, atol=1e-6)
        assert back.table.names == mesh.table.names
        ctbl = read_color_table(path.with_suffix(".ctbl"))
        assert [(lab.id, lab.name, lab.color) for lab in ctbl] == [(lab.id, lab.name, lab.color) for lab in mesh.table]
    assert not doc.dirty  # saved
    # one STL per label; together they tile the surface
    out = ctl.export_stls(tmp_path)
    from atlasseg.app.model.export import face_labels

    fl = face_labels(mesh.faces, mesh.labels)
    assert set(out) == {int(i) for i in np.unique(fl) if i}
    total = 0
    for lid, path in out.items():
        part = read_mesh(path)
        assert part.n_faces == np.count_nonzero(fl == lid)
        total += part.n_faces
        assert path.name.startswith(f"{lid:02d}_")
    assert total == mesh.n_faces
    # reports
    rep = json.loads(ctl.write_report(tmp_path / "report.json").read_text(encoding="utf-8"))
    got = {r["id"]: r["vertices"] for r in rep["labels"]}
    want = {int(i): int(c) for i, c in zip(*np.unique(mesh.labels, return_counts=True)) if i}
    assert {k: v for k, v in got.items() if v} == want
    assert rep["corrected_vertices"] == int(np.count_nonzero(mesh.labels != ctl.run.result.mesh.labels))
    assert rep["rigid"]["rms"] == pytest.approx(ctl.run.result.rigid.rms)
    csv_lines = ctl.write_report(tmp_path / "report.csv").read_text(encoding="utf-8").splitlines()
    assert csv_lines[0] == "id,name,vertices,area"
    assert len(csv_lines) - 1 == len(wf.review_panel.rows)
    # no half-written files left behind
    assert not list(tmp_path.glob(".*tmp*"))


@pytest.mark.slow
def test_use_as_atlas(done):
    win, wf = done
    doc = wf.controller.document
    doc.paint("fix", np.arange(10), int(doc.table.ids[1]))
    wf.use_as_atlas()
    atlas = win.documents["atlas"]
    assert atlas is not doc and win.workspace.active_key == "atlas"
    np.testing.assert_array_equal(atlas.labels, doc.labels)
    assert wf.controller.use_editor_atlas
    assert wf.controller.atlas_source()[1] == "editor atlas"


@pytest.mark.slow
def test_cancel_keeps_previous_state(done, qtbot, monkeypatch):
    """Cancel mid-run (between the rigid and the elastic stage): nothing changes."""
    import atlasseg.app.model.run_state as run_state_mod  # the worker's generators live there

    win, wf = done
    ctl = wf.controller
    run0, doc0, labels0 = ctl.run, ctl.document, ctl.document.labels.copy()
    closed = []
    real = run_state_mod.iter_segment

    def slow(atlas, patient, params, **kwargs):
        gen = real(atlas, patient, params, **kwargs)
        try:
            for item in gen:
                yield item
                if getattr(item, "stage", None) == "rigid" and not isinstance(item, Progress):
                    t0 = time.monotonic()
                    while time.monotonic() - t0 < 20:  # keep yielding until cancelled
                        yield Progress("elastic", 0.0, "waiting")
                        time.sleep(0.005)
        except GeneratorExit:
            closed.append(True)
            gen.close()
            raise
        raise AssertionError("not cancelled")

    monkeypatch.setattr(run_state_mod, "iter_segment", slow)
    ctl.stage_reached.connect(lambda s: ctl.cancel() if s == "rigid" else None)
    with qtbot.waitSignals([ctl.running_changed, ctl.run_cancelled], order="strict", timeout=RUN_TIMEOUT):
        assert ctl.start()
    qtbot.waitUntil(lambda: not ctl.running and not wf.finishing, timeout=10_000)
    assert closed == [True]  # the generator was closed
    assert ctl.run is run0 and ctl.document is doc0 and win.documents["result"] is doc0
    np.testing.assert_array_equal(doc0.labels, labels0)
    assert wf.stage_viewer._shown_run is run0
    assert wf.run_panel.run_button.isEnabled() and not wf.run_panel.cancel_button.isEnabled()
    assert "cancelled" in wf.run_panel.progress.format()


@pytest.mark.slow
def test_failed_run_shows_reason_keeps_result(done, qtbot, tmp_path):
    """A patient that is not a surface: the reason is shown, the previous result is kept."""
    win, wf = done
    ctl = wf.controller
    run0, doc0 = ctl.run, ctl.document
    bad = tmp_path / "cloud.ply"
    pts = np.random.default_rng(0).normal(size=(50, 3))
    bad.write_bytes(
        b"ply\nformat ascii 1.0\nelement vertex 50\nproperty float x\nproperty float y\n"
        b"property float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n"
        + "".join(f"{x} {y} {z}\n" for x, y, z in pts).encode()
    )
    ctl.set_patient_path(bad)
    n_err = len(win.errors)
    messages = []
    ctl.run_failed.connect(messages.append)
    with qtbot.waitSignals([ctl.running_changed, ctl.run_failed], order="strict", timeout=RUN_TIMEOUT):
        assert ctl.start()
    qtbot.waitUntil(lambda: not ctl.running and not wf.finishing, timeout=10_000)
    (message,) = messages
    assert "cloud.ply" in message and "\n" not in message
    assert len(win.errors) == n_err + 1 and win.errors[-1] == message
    assert ctl.run is run0 and ctl.document is doc0 and win.documents["result"] is doc0
    assert "previous result is kept" in wf.run_panel.status.text()
    # a missing file fails before starting
    ctl.set_patient_path(tmp_path / "nope.vtp")
    assert not ctl.start() and "no such" in win.errors[-1]


@pytest.mark.slow
def test_editor_files_become_the_inputs(seg, case_files, qtbot):
    """File ▸ Open in the editor picks the segmentation inputs; Stage ▸ Input previews them."""
    win, wf = seg
    assert win.open_file(case_files["atlas"], "atlas")
    assert win.open_file(case_files["patient"], "patient")
    ctl = wf.controller
    assert ctl.atlas_path == case_files["atlas"] and ctl.patient_path == case_files["patient"]
    assert wf.run_panel.patient_row.edit.text() == str(case_files["patient"])
    assert wf.show_input_preview()
    wf.show_stage("input")
    atlas = read_mesh(case_files["atlas"])
    probe_labels(wf.stage_viewer.view, atlas.table, atlas.labels, need=2, min_px=8)
    # before a run the other stages say so and show the patient
    wf.show_stage("rigid")
    assert wf.stage_viewer.view.keys() == ["patient"]


@pytest.mark.slow
def test_closing_the_window_mid_run_stops_the_worker(seg, qtbot, case_files, monkeypatch):
    import atlasseg.app.model.run_state as run_state_mod  # the worker's generators live there

    win, wf = seg
    ctl = wf.controller
    ctl.set_atlas_path(case_files["atlas"])
    ctl.set_patient_path(case_files["patient"])

    def endless(atlas, patient, params, **kwargs):
        yield Progress("input", 0.0, "start")
        while True:
            yield Progress("rigid", 0.1, "busy")
            time.sleep(0.005)

    monkeypatch.setattr(run_state_mod, "iter_segment", endless)
    with qtbot.waitSignal(ctl.progress, timeout=10_000):
        assert ctl.start()
    threads = list(ctl.runner._alive)
    win.interactive = False
    win.close()
    assert wf._closed and all(t.isFinished() for t in threads)


@pytest.mark.slow
def test_rerun_asks_before_dropping_corrections(done, dialogs, qtbot):
    win, wf = done
    ctl = wf.controller
    doc = ctl.document
    doc.paint("fix", np.arange(20), int(doc.table.ids[2]))
    dialogs["answer"] = QtWidgets.QMessageBox.StandardButton.No
    wf.run_panel.run_button.click()
    assert dialogs["question"] and not ctl.running and ctl.document is doc
    dialogs["answer"] = QtWidgets.QMessageBox.StandardButton.Yes
    with qtbot.waitSignal(ctl.run_finished, timeout=RUN_TIMEOUT):
        wf.run_panel.run_button.click()
    qtbot.waitUntil(lambda: not ctl.running and not wf.finishing, timeout=10_000)
    assert ctl.document is not doc and win.documents["result"] is ctl.document and not ctl.document.dirty

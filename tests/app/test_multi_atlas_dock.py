"""Several atlases in the Segment dock: Add / Remove keep the list, and a run with more than
one atlas goes through core.fusion (the arguments are checked; the run is real, in-process)
and comes back as the result document with the fused labels and the atlases' landmarks
transferred and fused; with a truth file the per-landmark errors appear in the table."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.gui

from tests.app.gui_helpers import small_params


@pytest.fixture
def seg(make_window):
    from atlasseg.app.segment import install

    win = make_window(interactive=False)
    wf = install(win)
    yield win, wf
    win.close()


@pytest.mark.slow
def test_several_atlases_reach_fusion(seg, qtbot, case_files, tmp_path, monkeypatch):
    import atlasseg.core.runs.fusion as fusion
    from atlasseg.core.io import read_mesh, write_mesh
    from atlasseg.core.io.markups import LandmarkSet, write_landmarks

    win, wf = seg
    atlas = read_mesh(case_files["atlas"], require_labels=True)
    paths = []
    rng = np.random.default_rng(0)
    idx = rng.choice(atlas.n_points, 4, replace=False)
    for i, s in enumerate((1.0, 1.02)):
        p = tmp_path / f"atlas{i}.vtp"
        pts = (atlas.points - atlas.points.mean(0)) * s + atlas.points.mean(0)
        write_mesh(atlas.with_points(pts), p, color_table=True)
        # the same 4 vertices as landmarks on each atlas (sidecars)
        write_landmarks(LandmarkSet(pts[idx], ("a", "b", "c", "d")), p.with_name(f"atlas{i}.mrk.json"))
        paths.append(p)

    seen = {}
    real = fusion.iter_segment_multi

    def spy(atlases, patient, params=None, fus=None, **kw):
        seen["names"] = [a[0] for a in atlases]
        seen["anchors"] = [a[2] is not None for a in atlases]
        seen["patient_points"] = patient.n_points
        seen["seed"] = params.seed
        return (yield from real(atlases, patient, params, fusion.FusionParams(workers=1), **kw))

    monkeypatch.setattr(fusion, "iter_segment_multi", spy)
    ctl = wf.controller
    ctl.set_atlas_path(paths[0])
    ctl.set_patient_path(case_files["patient"])
    rp = wf.run_panel
    rp.add_atlas(paths[1])
    rp.add_atlas(case_files["atlas"])
    assert rp.more_atlases.count() == 2
    rp.more_atlases.setCurrentRow(1)
    rp.remove_atlas_button.click()
    assert ctl.extra_atlases == [paths[1]] and "2 atlases" in rp.fusion_note.text()
    rp.sync_from_controller()
    rp.params_panel.set_params(small_params(seed=5))
    with qtbot.waitSignal(ctl.run_finished, timeout=180_000):
        rp.run_button.click()
    qtbot.waitUntil(lambda: not ctl.running and not wf.finishing, timeout=10_000)
    assert seen == {
        "names": ["atlas0", "atlas1"],
        "anchors": [True, True],
        "patient_points": read_mesh(case_files["patient"]).n_points,
        "seed": 5,
    }
    run = ctl.run
    assert run.atlas_names == ("atlas0.vtp", "atlas1.vtp")
    fused = run.result.fusion
    assert set(fused.used) <= {"atlas0", "atlas1"} and fused.used
    doc = win.documents["result"]
    assert np.array_equal(doc.labels, run.result.mesh.labels)
    truth = read_mesh(case_files["truth"], require_labels=True)
    assert np.mean(doc.labels == truth.labels) > 0.8
    # the fused landmarks, drawn on the result with their labels
    assert run.landmarks is not None and run.landmarks.landmarks.labels == ("a", "b", "c", "d")
    assert win.viewport.has_markers("landmarks:result")
    # a truth file: the error table
    tpath = tmp_path / "truth.mrk.json"
    true_pts = run.landmarks.landmarks.points + [[0.0, 0.0, 0.5]]
    write_landmarks(LandmarkSet(true_pts, ("a", "b", "c", "d")), tpath)
    win.set_active("result")
    assert win.landmarks.load_truth(tpath)
    panel = win.landmarks.panel
    assert panel.table.rowCount() == 4 and not panel.table.isColumnHidden(4)
    assert [float(panel.error_of(r)) for r in range(4)] == pytest.approx([0.5] * 4, abs=1e-3)
    assert "mean 0.500" in panel.summary.text()

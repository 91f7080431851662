"""A scan as the patient in the GUI: File > Open of a small synthetic volume gives the bone
surface as the patient document (its Volume kept), a run segments it, and Export > Label map
writes the labels on exactly the scan's grid (.seg.nrrd and .nii.gz), errors in a dialog."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.gui

from tests.app.gui_helpers import small_params
from tests.synthetic_ct import balls, centre_of_grid


def status(win) -> str:
    return win.statusBar().currentMessage()


def same_grid(a, b) -> bool:
    """The same voxel grid to float precision (the files store 6-9 digits)."""
    return (
        a.size == b.size
        and np.allclose(a.spacing, b.spacing, atol=1e-6)
        and np.allclose(a.origin, b.origin, atol=1e-5)
        and np.allclose(a.direction, b.direction, atol=1e-6)
    )


@pytest.fixture(scope="module")
def scan_files(tmp_path_factory):
    """Two fused balls (0.8 x 1.1 x 1.4 mm voxels, oblique) as a .nii.gz, and an atlas: the
    same bone surface labelled left / right of a plane."""
    import SimpleITK as sitk

    from atlasseg.core.io import write_mesh
    from atlasseg.core.io.markups import LandmarkSet, write_landmarks
    from atlasseg.core.mesh import Label, LabelTable
    from atlasseg.core.volumes.surface import bone_surface

    c = centre_of_grid(balls([[0, 0, 0]], [1]))
    vol = balls([c + [-4, 0, 0], c + [6, 0, 0]], [8.0, 6.0], noise=20.0)
    d = tmp_path_factory.mktemp("scan")
    path = d / "head.nii.gz"
    sitk.WriteImage(vol.to_sitk(), str(path))
    m = bone_surface(vol).mesh
    lab = np.where(m.points[:, 0] > c[0] + 1, 2, 1).astype(np.int32)
    table = LabelTable((Label(1, "left ball", (230, 60, 60)), Label(2, "right ball", (60, 60, 230))))
    write_mesh(m.with_labels(lab, table), d / "balls_atlas.vtp", color_table=True)
    lm = LandmarkSet(m.points[[0, m.n_points // 2]], ("p", "q"))
    write_landmarks(lm, d / "balls_atlas.mrk.json")  # the atlas's sidecar landmarks
    return {"scan": path, "atlas": d / "balls_atlas.vtp", "centre": c, "landmarks": lm}


@pytest.fixture
def seg(make_window):
    from atlasseg.app.segment import install

    win = make_window(interactive=False)
    wf = install(win)
    yield win, wf
    win.close()


@pytest.mark.slow
def test_open_scan_segment_and_export_labelmap(seg, qtbot, scan_files, tmp_path, dialogs):
    from atlasseg.core.volumes.reading import read_labelmap, read_volume

    win, wf = seg
    # a scan chosen in the Segment dock's patient row opens as the patient document
    wf.run_panel.patient_row.path_chosen.emit(str(scan_files["scan"]))
    doc = win.documents["patient"]
    volume, surf = doc.scan
    assert doc.units == "mm" and doc.n_points == surf.mesh.n_points > 500
    # the surface is in the scan's LPS mm: the balls' rims (radius 8 around c - 4 x)
    r = np.linalg.norm(doc.points - (scan_files["centre"] + [-4, 0, 0]), axis=1)
    assert np.isclose(np.percentile(r, 5), 8.0, atol=1.0)
    ctl = wf.controller
    assert ctl.patient_scan is doc.scan and ctl.patient_mesh is doc.mesh  # the Segment dock took it
    ctl.set_atlas_path(scan_files["atlas"])
    wf.show_stage("input")  # the input stage names the scan's unit: LPS millimetres
    qtbot.waitUntil(lambda: wf.stage_viewer.compare_view.title == "patient, as loaded (mm)", timeout=10_000)
    wf.run_panel.params_panel.set_params(small_params())
    with qtbot.waitSignal(ctl.run_finished, timeout=120_000):
        wf.run_panel.run_button.click()
    qtbot.waitUntil(lambda: not ctl.running and not wf.finishing, timeout=10_000)
    assert ctl.run.scan is doc.scan and wf.labelmap_action.isEnabled()
    assert not wf.dicom_seg_action.isEnabled()  # a NIfTI scan: no DICOM series to reference
    # the atlas sidecar's landmarks came through the run onto the patient (here the same surface)
    lm = ctl.run.landmarks
    assert lm is not None and lm.landmarks.labels == ("p", "q")
    from atlasseg.core.io import read_mesh
    from atlasseg.core.landmarks import attach_landmarks, transfer_landmarks

    atlas = read_mesh(scan_files["atlas"], require_labels=True)
    want = transfer_landmarks(
        attach_landmarks(atlas.points, atlas.faces, scan_files["landmarks"]),
        ctl.run.result.stages["labels"].atlas_points,
        atlas.faces,
        doc.points,
        doc.faces,
    )
    assert np.allclose(lm.landmarks.points, want.landmarks.points)  # the core transfer, on this run
    # the balls are nearly round: the fast test registration may slide a little along them
    assert np.linalg.norm(lm.landmarks.points - scan_files["landmarks"].points, axis=1).max() < 3.0
    assert win.viewport.has_markers("landmarks:result")

    for name in ("head_labels.seg.nrrd", "head_labels.nii.gz"):
        out = tmp_path / name
        assert wf.write_labelmap(out), dialogs["warning"]
        lm, table = read_labelmap(out)
        assert same_grid(lm, volume), name  # size, spacing, origin, direction of the input
        assert {t.name for t in table} >= {"left ball", "right ball"}
        labels = np.asarray(lm.array)
        assert set(np.unique(labels[surf.mask])) <= {1, 2} and not labels[~surf.mask].any()
        # the voxels left of the plane are mostly the left ball
        world = lm.world(np.argwhere(surf.mask)[:, ::-1].astype(float))
        left = world[:, 0] < scan_files["centre"][0] - 3
        assert np.mean(labels[surf.mask][left] == 1) > 0.95
    assert same_grid(read_volume(scan_files["scan"]), volume)

    # the stage viewer: one CT slice with the label map overlaid, on the scan's plane k
    sv = wf.stage_viewer
    assert sv.slice_box.isVisibleTo(sv)
    sv.set_stage("labels")
    k = volume.size[2] // 2
    sv.slice_slider.setValue(k)
    sv.slice_box.setChecked(True)
    assert sv.view.has("ct_slice")
    shown = sv.view._meshes["ct_slice"]
    pts = np.asarray(shown.poly.points)
    ijk = volume.index(pts)
    assert np.allclose(ijk[:, 2], k, atol=1e-6) and len(pts) == volume.size[0] * volume.size[1]
    labels = sv.slice_labels()[k].ravel()
    rgba = np.asarray(shown.rgba)
    left, right = [np.array(ctl.document.table.get(i).color, dtype=float) for i in (1, 2)]
    for lid, col in ((1, left), (2, right)):
        sel = labels == lid
        assert sel.any()
        # blended towards the label's colour: nearer it than to the other label's
        other = right if lid == 1 else left
        assert (
            np.mean(np.linalg.norm(rgba[sel, :3] - col, axis=1) < np.linalg.norm(rgba[sel, :3] - other, axis=1)) > 0.99
        )
    assert (rgba[labels == 0, 0] == rgba[labels == 0, 1]).all()  # unlabelled: grey
    sv.slice_box.setChecked(False)
    assert not sv.view.has("ct_slice")

    # a bad file name: one line in a dialog, nothing written
    assert not wf.write_labelmap(tmp_path / "labels.txt")
    assert dialogs["warning"] or win.errors
    assert not (tmp_path / "labels.txt").exists()


@pytest.mark.slow
def test_dicom_series_patient_exports_a_dicom_seg(seg, qtbot, scan_files, tmp_path, dialogs, monkeypatch):
    """Export ▸ DICOM Segmentation… after a run on a DICOM series (opened from one of its
    slices): a SEG that references every slice of the series and holds the label map's voxels;
    never written into the series folder. The run is named after the series."""
    import highdicom as hd
    import pydicom

    from atlasseg.core.volumes.reading import read_labelmap, read_volume
    from tests.synthetic_ct import write_dicom_series

    win, wf = seg
    files = write_dicom_series(read_volume(scan_files["scan"]), tmp_path / "series")
    wf.run_panel.patient_row.path_chosen.emit(str(files[0]))  # one slice: its whole series
    ctl = wf.controller
    assert ctl.patient_scan is not None and len(ctl.patient_scan[0].dicom_files) == len(files)
    ctl.set_atlas_path(scan_files["atlas"])
    wf.run_panel.params_panel.set_params(small_params())
    with qtbot.waitSignal(ctl.run_finished, timeout=120_000):
        wf.run_panel.run_button.click()
    qtbot.waitUntil(lambda: not ctl.running and not wf.finishing, timeout=10_000)
    assert wf.dicom_seg_action.isEnabled()
    # the run is named after the series, not after the slice opened
    assert ctl.run.patient_name == "series" and win.documents["result"].name == "series (segmented)"
    # the dialog proposes a name after the series, beside its folder (not in it)
    assert wf._output_start("_seg.dcm") == str(tmp_path / "series_seg.dcm")
    before = sorted(p.name for p in (tmp_path / "series").iterdir())
    assert not wf.write_dicom_seg(tmp_path / "series" / "seg.dcm")  # among the slices: refused
    assert "inside the folder of its own source series" in win.errors[-1]
    assert sorted(p.name for p in (tmp_path / "series").iterdir()) == before
    # the menu's dialog: it proposes <series>_seg.dcm beside the series; ".dcm" is added
    from PySide6 import QtWidgets

    asked = []

    def save_dialog(_parent, _title, start, _filter):
        asked.append(start)
        return str(tmp_path / "series_seg"), _filter

    monkeypatch.setattr(QtWidgets.QFileDialog, "getSaveFileName", staticmethod(save_dialog))
    wf.dicom_seg_action.trigger()
    out = tmp_path / "series_seg.dcm"
    # written on a worker: the menu returns at once, the window answers meanwhile
    assert asked == [str(out)] and wf.exports.running and "writing the DICOM Segmentation" in status(win)
    qtbot.waitUntil(lambda: not wf.exports.running, timeout=60_000)
    assert out.is_file() and status(win) == f"wrote {out}", win.errors
    # a second export while one is written is refused in one line
    wf.dicom_seg_action.trigger()
    wf.dicom_seg_action.trigger()
    assert "still being written" in win.errors[-1]
    qtbot.waitUntil(lambda: not wf.exports.running, timeout=60_000)
    assert wf.write_labelmap(tmp_path / "map.nii.gz")
    labelmap, _table = read_labelmap(tmp_path / "map.nii.gz")
    ds = pydicom.dcmread(out)
    src = [pydicom.dcmread(f, stop_before_pixels=True) for f in files]
    assert ds.Modality == "SEG" and ds.StudyInstanceUID == src[0].StudyInstanceUID
    refs = {r.ReferencedSOPInstanceUID for r in ds.ReferencedSeriesSequence[0].ReferencedInstanceSequence}
    assert refs == {s.SOPInstanceUID for s in src}
    assert [s.SegmentLabel for s in ds.SegmentSequence] == ["left ball", "right ball"]
    # the segments' voxels are the label map's (segment n = the n-th label present)
    back = hd.seg.segread(out).get_volume(combine_segments=True, relabel=False)
    assert int(np.count_nonzero(np.asarray(back.array))) == int(np.count_nonzero(labelmap.array))
    for n, lid in enumerate((1, 2), start=1):
        assert int(np.count_nonzero(np.asarray(back.array) == n)) == int(np.count_nonzero(labelmap.array == lid))


def test_labelmap_needs_a_scan_patient(seg, tmp_path):
    win, wf = seg
    assert not wf.labelmap_action.isEnabled() and not wf.dicom_seg_action.isEnabled()
    assert not wf.write_labelmap(tmp_path / "x.seg.nrrd")
    assert "run the segmentation first" in win.errors[-1]
    assert not wf.write_dicom_seg(tmp_path / "x.dcm")
    assert "run the segmentation first" in win.errors[-1] and not (tmp_path / "x.dcm").exists()


@pytest.mark.slow
def test_open_dicom_folder_as_the_patient(make_window, tmp_path):
    """File > Open DICOM folder… (here open_file on the folder): the same surface in the same
    LPS mm as the NIfTI path."""
    from atlasseg.core.volumes.surface import bone_surface
    from tests.synthetic_ct import write_dicom_series

    c = centre_of_grid(balls([[0, 0, 0]], [1], shape=(12, 24, 24)))
    vol = balls([c], [7.0], shape=(12, 24, 24))
    folder = tmp_path / "series"
    write_dicom_series(vol, folder)
    win = make_window(interactive=False)
    assert win.open_file(folder, "patient")
    doc = win.documents["patient"]
    assert doc.scan is not None and doc.units == "mm" and win.workspace.active_key == "patient"
    assert same_grid(doc.scan[0], vol)
    ref = bone_surface(vol).mesh
    assert abs(doc.n_points - ref.n_points) <= 0.02 * ref.n_points
    assert np.allclose(doc.points.mean(axis=0), ref.points.mean(axis=0), atol=0.05)
    win.close()

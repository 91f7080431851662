"""DICOM in, DICOM out (core.volumes.dicom_seg): a label map of a DICOM series written as a
DICOM Segmentation and read back with pydicom and highdicom."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from atlasseg.core.volumes.dicom_seg import DicomSegError, write_dicom_seg
from atlasseg.core.volumes.reading import DicomGeometryWarning, read_volume
from tests.core.volumes.dicom_writer import tilted_positions, write_series
from tests.core.volumes.seg_checks import TABLE, frames_on_grid
from tests.core.volumes.seg_checks import labelled as _labelled

pydicom = pytest.importorskip("pydicom")
hd = pytest.importorskip("highdicom")


def _series(folder, steps, tilt: float):
    pos, iop = tilted_positions(steps, tilt)
    files = write_series(folder, pos, iop, rows=48, cols=64, tilt_deg=tilt)
    return files


@pytest.mark.parametrize(
    "steps, tilt",
    [([2.0] * 29, 0.0), ([1.0] * 6 + [2.0] * 6 + [4.0] * 5 + [7.0] * 4, 18.0)],
    ids=["regular", "tilted-variable"],
)
@pytest.mark.slow
def test_seg_references_the_series_and_holds_the_label_map(tmp_path, steps, tilt):
    files = _series(tmp_path / "ct", steps, tilt)
    with pytest.warns(DicomGeometryWarning) if tilt else _NoWarning():
        vol = read_volume(tmp_path / "ct")
    assert len(vol.dicom_files) == len(files)
    labelmap = _labelled(vol)
    out = write_dicom_seg(labelmap, TABLE, tmp_path / "bones.seg.dcm")
    ds = pydicom.dcmread(out)
    src = [pydicom.dcmread(f, stop_before_pixels=True) for f in files]
    assert ds.Modality == "SEG" and ds.SOPClassUID == "1.2.840.10008.5.1.4.1.1.66.4"
    assert ds.SegmentationType == "BINARY"
    assert ds.FrameOfReferenceUID == src[0].FrameOfReferenceUID
    assert ds.StudyInstanceUID == src[0].StudyInstanceUID and ds.PatientID == src[0].PatientID
    # the source series and every one of its slices are referenced
    (ref,) = ds.ReferencedSeriesSequence
    assert ref.SeriesInstanceUID == src[0].SeriesInstanceUID
    assert {r.ReferencedSOPInstanceUID for r in ref.ReferencedInstanceSequence} == {s.SOPInstanceUID for s in src}
    # one segment per label present, in label order, with its name and colour
    assert [s.SegmentLabel for s in ds.SegmentSequence] == ["frontal", "parietal left"]
    assert [int(s.SegmentNumber) for s in ds.SegmentSequence] == [1, 2]
    for s, rgb in zip(ds.SegmentSequence, [(230, 200, 160), (40, 120, 220)]):
        lab = hd.color.CIELabColor.from_dicom_value(tuple(s.RecommendedDisplayCIELabValue))
        assert np.allclose(lab.to_rgb(), rgb, atol=1)
        assert s.SegmentedPropertyTypeCodeSequence[0].CodeMeaning == "Bone"
    # the frames: read back as a volume on the label map's grid, voxel for voxel
    expect = np.select([labelmap.array == 3, labelmap.array == 7], [1, 2], 0)
    assert np.array_equal(frames_on_grid(out, labelmap), expect)
    nk = labelmap.array.shape[0]
    # every frame with a voxel of a segment is stored (empty ones are left out)
    per_seg = [(expect == n).reshape(nk, -1).any(axis=1).sum() for n in (1, 2)]
    assert int(ds.NumberOfFrames) == sum(per_seg)


class _NoWarning:
    def __enter__(self):
        import warnings

        self._ctx = warnings.catch_warnings()
        self._ctx.__enter__()
        warnings.simplefilter("error", DicomGeometryWarning)

    def __exit__(self, *exc):
        return self._ctx.__exit__(*exc)


def test_a_scan_not_from_dicom_and_an_empty_map_are_refused(tmp_path):
    from tests.synthetic_ct import balls, centre_of_grid

    g = balls([[0, 0, 0]], [1])
    vol = balls([centre_of_grid(g)], [8.0])
    lab = vol.with_array((vol.array > 0).astype(np.uint8), units="label")
    with pytest.raises(DicomSegError, match="needs a scan read from a DICOM series; this one is not"):
        write_dicom_seg(lab, TABLE, tmp_path / "x.dcm")
    files = _series(tmp_path / "ct", [2.0] * 29, 0.0)
    dvol = read_volume(tmp_path / "ct")
    with pytest.raises(DicomSegError, match="no labelled voxel"):
        write_dicom_seg(dvol.with_array(np.zeros(dvol.array.shape, np.uint8)), TABLE, tmp_path / "x.dcm")
    assert not (tmp_path / "x.dcm").exists() and len(files) == 30


def test_missing_highdicom_is_one_line(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "highdicom", None)
    _series(tmp_path / "ct", [2.0] * 29, 0.0)
    vol = read_volume(tmp_path / "ct")
    with pytest.raises(DicomSegError) as info:
        write_dicom_seg(_labelled(vol), TABLE, tmp_path / "x.dcm")
    msg = str(info.value)
    assert "\n" not in msg and "pip install 'atlasseg[dicom]'" in msg
    assert not (tmp_path / "x.dcm").exists()


@pytest.mark.slow
def test_segment_dicom_seg_over_the_ct(tmp_path):
    """``atlasseg segment default DICOM_FOLDER --dicom-seg OUT.dcm``: the bones of the label
    map, named as in its colour table, over the source series."""
    import json

    from atlasseg.core.volumes.reading import read_labelmap
    from tests.helpers import run_cli
    from tests.synthetic_ct import make_synthetic_ct, write_dicom_series

    ct = make_synthetic_ct(spacing=2.5, seed=1)
    files = write_dicom_series(ct.volume, tmp_path / "ct")
    out = tmp_path / "bones.seg.dcm"
    proc = run_cli(
        "segment",
        "default",
        tmp_path / "ct",
        "-o",
        tmp_path / "p.vtp",
        "--labelmap",
        tmp_path / "map.nii.gz",
        "--dicom-seg",
        out,
        "--report",
        tmp_path / "r.json",
        "-q",
    )
    assert proc.returncode in (0, 3), proc.stderr  # 3: the verdict failed, every output written
    labelmap, table = read_labelmap(tmp_path / "map.nii.gz")
    present = sorted(int(v) for v in np.unique(labelmap.array) if v > 0)
    ds = pydicom.dcmread(out)
    assert [s.SegmentLabel for s in ds.SegmentSequence] == [table.name_of(i) for i in present]
    assert len(present) > 10
    refs = {r.ReferencedSOPInstanceUID for r in ds.ReferencedSeriesSequence[0].ReferencedInstanceSequence}
    assert refs == {pydicom.dcmread(f, stop_before_pixels=True).SOPInstanceUID for f in files}
    lut = np.zeros(max(present) + 1, dtype=np.uint16)
    lut[present] = np.arange(1, len(present) + 1)
    assert np.array_equal(frames_on_grid(out, labelmap), lut[labelmap.array])
    assert json.loads((tmp_path / "r.json").read_text())["scan"]["dicom_seg"] == str(out)


@pytest.mark.slow
def test_segment_dicom_seg_is_refused_before_any_work_without_a_dicom_scan(tmp_path):
    import SimpleITK as sitk

    from tests.helpers import ROOT, assert_one_line_error, run_cli
    from tests.synthetic_ct import balls, centre_of_grid

    g = balls([[0, 0, 0]], [1])
    sitk.WriteImage(balls([centre_of_grid(g)], [8.0]).to_sitk(), str(tmp_path / "ball.nii.gz"))
    proc = run_cli(
        "segment",
        "default",
        tmp_path / "ball.nii.gz",
        "-o",
        tmp_path / "p.vtp",
        "--dicom-seg",
        tmp_path / "s.dcm",
    )
    assert_one_line_error(proc, "--dicom-seg needs a scan read from a DICOM series", "ball.nii.gz")
    mesh = ROOT / "resources" / "sample_patient.vtp"
    proc = run_cli("segment", "default", mesh, "-o", tmp_path / "p.vtp", "--dicom-seg", tmp_path / "s.dcm")
    assert_one_line_error(proc, "--dicom-seg needs a scan read from a DICOM series")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ball.nii.gz"]


def test_segment_dicom_seg_into_the_series_folder_is_refused(tmp_path):
    """A SEG written among the slices it references would be read as part of the series by
    the next reader of that folder: refused in one line before any work, nothing written."""
    from tests.helpers import assert_one_line_error, run_cli
    from tests.synthetic_ct import balls, centre_of_grid, write_dicom_series

    g = balls([[0, 0, 0]], [1], shape=(8, 16, 16))
    files = write_dicom_series(balls([centre_of_grid(g)], [5.0], shape=(8, 16, 16)), tmp_path / "ct")
    before = sorted(p.name for p in (tmp_path / "ct").iterdir())
    for patient in (tmp_path / "ct", files[0]):  # the folder, or one of its slices
        proc = run_cli(
            "segment", "default", patient, "-o", tmp_path / "p.vtp", "--dicom-seg", tmp_path / "ct" / "seg.dcm"
        )
        assert_one_line_error(proc, "inside the folder of its own source series", "seg.dcm")
    assert sorted(p.name for p in (tmp_path / "ct").iterdir()) == before
    assert not (tmp_path / "p.vtp").exists()

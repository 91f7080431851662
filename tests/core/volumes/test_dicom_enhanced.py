"""Enhanced (multi-frame) CT (core.volumes.dicom_enhanced through core.volumes.dicom and
dicom_grid): one file holding every slice as a frame, its geometry in functional groups,
read like the same ball written as a classic single-frame series."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from atlasseg.core.volumes.reading import DicomGeometryWarning, VolumeReadError, list_dicom_series, read_volume
from tests.core.volumes.dicom_writer import ball_hu, slice_points, surface_error, tilted_positions, write_series
from tests.helpers import assert_one_line_error
from tests.helpers import run_cli as run

pydicom = pytest.importorskip("pydicom")
sitk = pytest.importorskip("SimpleITK")

ENHANCED_CT = "1.2.840.10008.5.1.4.1.1.2.1"
MIXED = [1.0] * 6 + [2.0] * 6 + [4.0] * 5 + [7.0] * 4  # 22 slices over 66 mm
UID = "1.2.826.0.1.3680043.9.7.2"


def _seq(**values):
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence

    item = Dataset()
    for key, value in values.items():
        setattr(item, key, value)
    return Sequence([item])


def enhanced_dataset(positions, iop, *, rows=48, cols=48, pixel=(1.0, 1.0), series_uid=UID, seed=0, **kw):
    """An Enhanced CT dataset of the ball sampled at ``positions`` (n, 3) with orientation
    ``iop`` (6,) (or one per frame, (n, 6), written per frame): the frames stored in a seeded
    shuffled order, values HU + 1024 (unsigned) with a shared rescale intercept of -1024, or
    with ``per_frame_rescale`` every other frame stored twice as large with slope 0.5 in its
    own group. ``drop_position`` (a frame index) leaves that frame without a plane position;
    ``frames`` picks and orders the slices stored (default: all, shuffled)."""
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.sequence import Sequence
    from pydicom.uid import ExplicitVRLittleEndian

    n = len(positions)
    iops = np.broadcast_to(np.asarray(iop, dtype=np.float64), (n, 6))
    stored_order = kw.get("frames", np.random.default_rng(seed).permutation(n))
    sop_uid = f"{series_uid}.{kw.get('instance', 1)}"
    ds = Dataset()
    ds.file_meta = FileMetaDataset()
    ds.file_meta.MediaStorageSOPClassUID, ds.file_meta.MediaStorageSOPInstanceUID = ENHANCED_CT, sop_uid
    ds.file_meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds.SOPClassUID, ds.SOPInstanceUID, ds.Modality = ENHANCED_CT, sop_uid, "CT"
    ds.ImageType = ["ORIGINAL", "PRIMARY", "AXIAL", "NONE"]
    ds.PatientName, ds.PatientID, ds.SeriesDescription = "Phantom^Ball", "P1", "enhanced phantom"
    ds.StudyInstanceUID, ds.SeriesInstanceUID = series_uid + ".0", series_uid
    ds.FrameOfReferenceUID = series_uid + ".9"
    ds.StudyDate, ds.StudyTime, ds.StudyID, ds.SeriesNumber, ds.InstanceNumber = "20260101", "120000", "1", 1, 1
    ds.Rows, ds.Columns, ds.NumberOfFrames = rows, cols, len(stored_order)
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
    shared = Dataset()
    shared.PixelMeasuresSequence = _seq(PixelSpacing=[f"{v:g}" for v in pixel], SliceThickness="1")
    if np.ndim(iop) == 1:
        shared.PlaneOrientationSequence = _seq(ImageOrientationPatient=[f"{v:.8f}" for v in iop])
    if not kw.get("per_frame_rescale"):
        shared.PixelValueTransformationSequence = _seq(RescaleIntercept="-1024", RescaleSlope="1", RescaleType="HU")
    ds.SharedFunctionalGroupsSequence = Sequence([shared])
    per, planes = [], []
    for f, k in enumerate(stored_order):
        hu = ball_hu(slice_points(positions[k], iops[k], rows, cols, pixel)).reshape(rows, cols)
        scale = 2 if kw.get("per_frame_rescale") and f % 2 else 1
        planes.append(((hu.astype(np.int32) + 1024) * scale).astype(np.uint16))
        item = Dataset()
        item.FrameContentSequence = _seq(
            StackID="1", InStackPositionNumber=int(k) + 1, DimensionIndexValues=[int(k) + 1]
        )
        if f != kw.get("drop_position"):
            item.PlanePositionSequence = _seq(ImagePositionPatient=[f"{v:.6f}" for v in positions[k]])
        if np.ndim(iop) == 2:
            item.PlaneOrientationSequence = _seq(ImageOrientationPatient=[f"{v:.8f}" for v in iops[k]])
        if kw.get("per_frame_rescale"):
            item.PixelValueTransformationSequence = _seq(
                RescaleIntercept="-1024", RescaleSlope=f"{1 / scale:g}", RescaleType="HU"
            )
        per.append(item)
    ds.PerFrameFunctionalGroupsSequence = Sequence(per)
    ds.PixelData = np.stack(planes).astype("<u2").tobytes()
    return ds


def write_enhanced(path, positions, iop, **kw):
    """Write :func:`enhanced_dataset` to ``path``; returns the path."""
    path.parent.mkdir(parents=True, exist_ok=True)
    enhanced_dataset(positions, iop, **kw).save_as(path, enforce_file_format=True)
    return path


def _compress(src, dst, how: str):
    """``src`` with its frames compressed: RLE by pydicom (decoded by pydicom), JPEG lossless
    SV1 by GDCM through SimpleITK (decoded by GDCM: pydicom has no decoder for it here)."""
    ds = pydicom.dcmread(src)
    dst.parent.mkdir(parents=True, exist_ok=True)
    if how == "RLE":
        from pydicom.uid import RLELossless

        ds.compress(RLELossless)
    else:
        stack = ds.pixel_array.reshape(int(ds.NumberOfFrames), ds.Rows, ds.Columns)
        writer = sitk.ImageFileWriter()
        writer.SetImageIO("GDCMImageIO")
        writer.SetFileName(str(dst.with_suffix(".tmp.dcm")))
        writer.SetUseCompression(True)
        writer.SetCompressor(how)
        writer.Execute(sitk.GetImageFromArray(stack))
        packed = pydicom.dcmread(dst.with_suffix(".tmp.dcm"))
        dst.with_suffix(".tmp.dcm").unlink()
        ds.file_meta.TransferSyntaxUID = packed.file_meta.TransferSyntaxUID
        ds["PixelData"] = packed["PixelData"]
    ds.save_as(dst, enforce_file_format=True)
    return dst


def _read(folder, resampled: bool, **kw):
    if not resampled:
        return read_volume(folder, **kw)
    with pytest.warns(DicomGeometryWarning):
        return read_volume(folder, **kw)


def _pair(tmp_path, steps, tilt, **kw):
    """(enhanced volume, classic volume) of the same ball, slices and geometry."""
    pos, iop = tilted_positions(steps, tilt)
    write_enhanced(tmp_path / "enh" / "CT.dcm", pos, iop, seed=int(tilt) + len(steps), **kw)
    write_series(tmp_path / "classic", pos, iop, rows=48, cols=48, tilt_deg=tilt, series_uid="1.2.3.77")
    resampled = tilt != 0.0 or steps is MIXED
    return _read(tmp_path / "enh", resampled), _read(tmp_path / "classic", resampled)


@pytest.mark.parametrize("tilt", [0.0, 18.0])
@pytest.mark.parametrize("steps", [[2.0] * 29, MIXED], ids=["even", "uneven"])
def test_enhanced_ct_reads_like_the_same_series_of_single_frames(tmp_path, steps, tilt):
    enh, classic = _pair(tmp_path, steps, tilt)
    geo = enh.geometry
    assert geo.n_slices == len(steps) + 1 and geo.tilt_deg == pytest.approx(tilt, abs=0.01)
    assert geo.distances == pytest.approx(classic.geometry.distances, abs=1e-6)
    assert geo.resampled == (tilt != 0.0 or steps is MIXED) and not geo.gaps
    # the frames were stored shuffled: read in slice order, on the classic series' grid
    assert enh.size == classic.size and np.allclose(enh.ijk_to_lps, classic.ijk_to_lps, atol=1e-5)
    assert enh.array.dtype == np.int16 and np.array_equal(enh.array, classic.array)
    err = surface_error(enh)
    assert err.size > 500 and np.median(err) <= 0.5, np.median(err)
    assert enh.dicom_files == (str(tmp_path / "enh" / "CT.dcm"),) and enh.units == "HU"


@pytest.mark.slow
def test_bone_surface_of_a_tilted_uneven_enhanced_ct_is_the_classic_one(tmp_path):
    from scipy.spatial import cKDTree

    from atlasseg.core.volumes.surface import bone_surface

    enh, classic = _pair(tmp_path, MIXED, 18.0)
    a = bone_surface(enh, threshold=300.0, target_points=0).mesh.points
    b = bone_surface(classic, threshold=300.0, target_points=0).mesh.points
    assert len(a) > 1000
    assert np.median(cKDTree(b).query(a)[0]) <= 0.5 and np.median(cKDTree(a).query(b)[0]) <= 0.5


def test_per_frame_orientation_and_rescale_groups_are_read(tmp_path):
    """Orientation and rescale in each frame's own group (not the shared one); slopes differ
    from frame to frame, so the values come out as float32, equal to the classic HU."""
    pos, iop = tilted_positions([2.0] * 19, 18.0)
    write_enhanced(tmp_path / "enh" / "CT.dcm", pos, np.tile(iop, (20, 1)), per_frame_rescale=True, seed=3)
    write_series(tmp_path / "classic", pos, iop, rows=48, cols=48, tilt_deg=18.0)
    enh, classic = _read(tmp_path / "enh", True), _read(tmp_path / "classic", True)
    assert enh.array.dtype == np.float32
    assert np.allclose(enh.ijk_to_lps, classic.ijk_to_lps, atol=1e-5)
    assert np.abs(enh.array - classic.array).max() <= 0.5  # the classic path rounds to int16


@pytest.mark.parametrize("how, syntax", [("RLE", "1.2.840.10008.1.2.5"), ("JPEG", "1.2.840.10008.1.2.4.70")])
def test_compressed_enhanced_ct_reads_like_the_uncompressed_file(tmp_path, how, syntax):
    pos, iop = tilted_positions(MIXED, 18.0)
    raw = write_enhanced(tmp_path / "raw" / "CT.dcm", pos, iop, seed=4)
    _compress(raw, tmp_path / how / "CT.dcm", how)
    (info,) = list_dicom_series(tmp_path / how)
    assert info.transfer_syntax == syntax and info.size == (48, 48, 22)
    a, b = _read(tmp_path / "raw", True), _read(tmp_path / how, True)
    assert np.array_equal(a.array, b.array) and np.allclose(a.ijk_to_lps, b.ijk_to_lps)


def test_undecodable_frames_are_refused_naming_the_syntax(tmp_path):
    pos, iop = tilted_positions([2.0] * 9, 0.0)
    packed = _compress(write_enhanced(tmp_path / "raw" / "CT.dcm", pos, iop), tmp_path / "bad" / "CT.dcm", "JPEG")
    ds = pydicom.dcmread(packed)
    ds.file_meta.TransferSyntaxUID = "1.2.840.10008.1.2.4.81"  # JPEG data called JPEG-LS near-lossless
    ds.save_as(packed)
    with pytest.raises(VolumeReadError) as exc:
        read_volume(tmp_path / "bad")
    msg = str(exc.value)
    assert "\n" not in msg and "JPEG-LS Near-Lossless pixel data" in msg and "CT.dcm" in msg


def _cli_refuses(tmp_path, folder, *needles):
    """``info`` and ``segment`` exit 2 with one line naming ``needles``; segment writes nothing."""
    assert_one_line_error(run("info", folder), *needles)
    out = tmp_path / "out"
    out.mkdir()
    proc = run("segment", "default", folder, "-o", out / "p.vtp", "--labelmap", out / "m.nii.gz", "-q")
    assert_one_line_error(proc, *needles)
    assert not any(out.iterdir())


@pytest.mark.slow
def test_frames_of_several_orientations_are_refused(tmp_path):
    pos, iop = tilted_positions([2.0] * 19, 0.0)
    iops = np.tile(iop, (20, 1))
    iops[7] = [0, 1, 0, 0, 0, -1]
    write_enhanced(tmp_path / "enh" / "CT.dcm", pos, iops, frames=np.arange(20))
    with pytest.raises(VolumeReadError) as exc:
        read_volume(tmp_path / "enh")
    msg = str(exc.value)
    assert "\n" not in msg and "CT.dcm (frame 8): several orientations in one series" in msg
    _cli_refuses(tmp_path, tmp_path / "enh", "CT.dcm (frame 8)", "several orientations")


@pytest.mark.slow
def test_a_frame_without_plane_position_is_refused(tmp_path):
    pos, iop = tilted_positions([2.0] * 19, 0.0)
    write_enhanced(tmp_path / "enh" / "CT.dcm", pos, iop, drop_position=4)
    with pytest.raises(VolumeReadError, match=r"CT\.dcm \(frame 5\): no PlanePositionSequence"):
        read_volume(tmp_path / "enh")
    _cli_refuses(tmp_path, tmp_path / "enh", "CT.dcm (frame 5)", "no PlanePositionSequence")


@pytest.mark.slow
def test_info_lists_the_enhanced_series_with_its_tilt_and_distances(tmp_path):
    pos, iop = tilted_positions(MIXED, 18.0)
    write_enhanced(tmp_path / "enh" / "CT.dcm", pos, iop)
    proc = run("info", tmp_path / "enh")
    assert proc.returncode == 0, proc.stderr
    assert "gantry tilt 18.00 deg" in proc.stdout and "slice distances 0.95 mm x6, 1.9 mm x6" in proc.stdout
    assert "(Enhanced CT, CT.dcm)" in proc.stdout and "22 slices" in proc.stdout
    proc = run("info", tmp_path / "enh", "--json")
    (entry,) = json.loads(proc.stdout)["series"]
    assert entry["geometry"]["tilt_deg"] == pytest.approx(18.0, abs=0.01) and entry["size"] == [48, 48, 22]


@pytest.mark.slow
def test_several_multi_frame_files_in_one_series(tmp_path):
    """The volume among smaller stacks is chosen; two of the same size are refused until
    one file is given as PATIENT."""
    pos, iop = tilted_positions([2.0] * 29, 0.0)
    folder = tmp_path / "s"
    write_enhanced(folder / "VOL.dcm", pos, iop, instance=1)
    write_enhanced(folder / "PART.dcm", pos[10:18] + [0, 0, 0.5], iop, instance=2)
    vol = read_volume(folder)
    assert vol.dicom_files == (str(folder / "VOL.dcm"),) and vol.size[2] == 30
    listing = list_dicom_series(folder)
    assert [s.size[2] for s in listing] == [30, 8] and {s.uid for s in listing} == {UID}
    write_enhanced(folder / "TWIN.dcm", pos + [0, 0, 0.5], iop, instance=3)
    with pytest.raises(VolumeReadError) as exc:
        read_volume(folder)
    msg = str(exc.value)
    assert "holds 2 multi-frame images of the same size (48 x 48 x 30)" in msg
    assert "name the file to read instead of the folder: TWIN.dcm, VOL.dcm" in msg and "\n" not in msg
    text = run("info", folder).stdout  # lists the three and says why it stops
    assert (
        "Enhanced CT, TWIN.dcm" in text
        and "Enhanced CT, PART.dcm" in text
        and "holds 2 multi-frame images of the same size" in text
    )
    twin = read_volume(folder / "TWIN.dcm")
    assert twin.dicom_files == (str(folder / "TWIN.dcm"),)
    assert np.allclose(twin.origin, vol.origin + [0, 0, 0.5])


def _concatenation(folder, pos, iop):
    """The ball's frames split over two files of one concatenation (frames shuffled)."""
    order = np.random.default_rng(5).permutation(len(pos))
    half = len(pos) // 2
    for part, frames in enumerate((order[:half], order[half:])):
        ds = enhanced_dataset(pos, iop, frames=frames, instance=part + 1)
        ds.ConcatenationUID, ds.InConcatenationNumber = UID + ".5", part + 1
        ds.ConcatenationFrameOffsetNumber, ds.InConcatenationTotalNumber = [0, half][part], 2
        folder.mkdir(parents=True, exist_ok=True)
        ds.save_as(folder / f"P{part}.dcm", enforce_file_format=True)


def test_a_concatenation_over_two_files_is_one_volume(tmp_path):
    pos, iop = tilted_positions([2.0] * 29, 18.0)
    _concatenation(tmp_path / "cat", pos, iop)
    write_enhanced(tmp_path / "one" / "CT.dcm", pos, iop)
    (info,) = list_dicom_series(tmp_path / "cat")
    assert info.size == (48, 48, 30) and "2 files of a concatenation" in info.description
    a, b = _read(tmp_path / "cat", True), _read(tmp_path / "one", True)
    assert np.array_equal(a.array, b.array) and len(a.dicom_files) == 2


@pytest.mark.slow
def test_dicom_seg_of_an_enhanced_ct_references_its_frames(tmp_path):
    """The SEG references the one multi-frame instance, each of its frames the source frame
    in the same plane (ReferencedFrameNumber); a concatenation is refused in one line."""
    hd = pytest.importorskip("highdicom")
    from atlasseg.core.volumes.dicom_seg import DicomSegError, write_dicom_seg
    from tests.core.volumes.seg_checks import TABLE, frames_on_grid
    from tests.core.volumes.seg_checks import labelled as _labelled

    pos, iop = tilted_positions([2.0] * 29, 0.0)
    src = write_enhanced(tmp_path / "enh" / "CT.dcm", pos, iop)
    labelmap = _labelled(read_volume(tmp_path / "enh"))
    out = write_dicom_seg(labelmap, TABLE, tmp_path / "bones.seg.dcm")
    ds, source = pydicom.dcmread(out), pydicom.dcmread(src, stop_before_pixels=True)
    (ref,) = ds.ReferencedSeriesSequence
    assert [r.ReferencedSOPInstanceUID for r in ref.ReferencedInstanceSequence] == [source.SOPInstanceUID]
    where = {
        int(f + 1): np.array(item.PlanePositionSequence[0].ImagePositionPatient, float)
        for f, item in enumerate(source.PerFrameFunctionalGroupsSequence)
    }
    for item in ds.PerFrameFunctionalGroupsSequence:
        (used,) = item.DerivationImageSequence[0].SourceImageSequence
        assert used.ReferencedSOPInstanceUID == source.SOPInstanceUID
        at = np.array(item.PlanePositionSequence[0].ImagePositionPatient, float)
        assert np.allclose(where[int(used.ReferencedFrameNumber)], at, atol=1e-3)
    expect = np.select([labelmap.array == 3, labelmap.array == 7], [1, 2], 0)
    assert np.array_equal(frames_on_grid(out, labelmap), expect) and hd.seg.segread(out).number_of_segments == 2
    _concatenation(tmp_path / "cat", *tilted_positions([2.0] * 29, 0.0))
    with pytest.raises(DicomSegError, match="multi-frame image in 2 files") as exc:
        write_dicom_seg(_labelled(read_volume(tmp_path / "cat")), TABLE, tmp_path / "cat.seg.dcm")
    assert "\n" not in str(exc.value) and not (tmp_path / "cat.seg.dcm").exists()


def test_a_multi_frame_object_without_frame_geometry_is_never_chosen(tmp_path):
    pos, iop = tilted_positions([2.0] * 9, 0.0)
    ds = enhanced_dataset(pos, iop)
    del ds.PerFrameFunctionalGroupsSequence, ds.SharedFunctionalGroupsSequence
    ds.SOPClassUID = ds.file_meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.2"  # CT Image
    (tmp_path / "mf").mkdir()
    ds.save_as(tmp_path / "mf" / "MF.dcm", enforce_file_format=True)
    (info,) = list_dicom_series(tmp_path / "mf")
    assert info.excluded == "multi-frame object (10 frames without per-frame positions)"
    with pytest.raises(VolumeReadError, match="no DICOM series is a scan volume"):
        read_volume(tmp_path / "mf")


def test_legacy_converted_enhanced_ct_is_read_too(tmp_path):
    pos, iop = tilted_positions([2.0] * 19, 18.0)
    ds = enhanced_dataset(pos, iop)
    ds.SOPClassUID = ds.file_meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.2.2"
    (tmp_path / "legacy").mkdir()
    ds.save_as(tmp_path / "legacy" / "L.dcm", enforce_file_format=True)
    write_enhanced(tmp_path / "enh" / "CT.dcm", pos, iop)
    (info,) = list_dicom_series(tmp_path / "legacy")
    assert info.description.endswith("(Legacy Converted Enhanced CT, L.dcm)") and not info.excluded
    a, b = _read(tmp_path / "legacy", True), _read(tmp_path / "enh", True)
    assert np.array_equal(a.array, b.array) and np.allclose(a.ijk_to_lps, b.ijk_to_lps)


def test_missing_frames_are_gaps_named_by_frame(tmp_path):
    """Three slices missing from the frames: refused naming the frames around the gap,
    interpolated with --allow-gaps like a single-frame series."""
    pos, iop = tilted_positions([2.0] * 39, 0.0)
    keep = np.array([k for k in range(40) if not 17 <= k < 20])
    write_enhanced(tmp_path / "enh" / "CT.dcm", pos[keep], iop, frames=np.arange(37))
    with pytest.raises(VolumeReadError) as exc:
        read_volume(tmp_path / "enh")
    msg = str(exc.value)
    assert "3 slices missing between CT.dcm (frame 17) and CT.dcm (frame 18)" in msg and "--allow-gaps" in msg
    vol = _read(tmp_path / "enh", True, allow_gaps=True)
    assert vol.geometry.gaps[0].missing == 3 and vol.size[2] == 40
    assert np.median(surface_error(vol)) <= 0.5


@pytest.mark.slow
def test_segment_refuses_dicom_seg_of_a_concatenation_before_the_run(tmp_path):
    """``segment --dicom-seg`` on a multi-frame image in two files: one line, status 2, before
    the run, and nothing written."""
    from tests.helpers import assert_one_line_error, run_cli

    _concatenation(tmp_path / "cat", *tilted_positions([2.0] * 29, 0.0))
    out = tmp_path / "out"
    out.mkdir()
    proc = run_cli("segment", "default", tmp_path / "cat", "-o", out / "r.vtp", "--dicom-seg", out / "r.seg.dcm", "-q")
    assert proc.returncode == 2, proc.stderr
    assert_one_line_error(proc, "multi-frame image in 2 files")
    assert "rigid" not in proc.stderr and not any(out.iterdir())


@pytest.mark.parametrize(
    "tilt, kw, dtype",
    [
        (0.0, {"per_frame_rescale": True}, np.float32),
        (18.0, {"per_frame_rescale": True}, np.float32),  # resampled: the grid counts too
        (0.0, {"bits_stored": 12}, np.int16),
    ],
    ids=["float32", "float32-resampled", "int16"],
)
def test_memory_estimate_is_the_bytes_of_the_arrays_the_read_holds(tmp_path, tilt, kw, dtype):
    """The guard before reading counts the decoded frames, the rescaled frames in their real
    dtype (float32 for per-frame slopes: 4 bytes a voxel, not 2) and the resampled grid; a
    limit one byte short of it refuses the file before any pixel is read, the limit itself reads."""
    from atlasseg.core.volumes.dicom import syntax_name
    from atlasseg.core.volumes.dicom_enhanced import _stored_frames, frames_nbytes, read_frames
    from atlasseg.core.volumes.reading import WORKING_BYTES_PER_VOXEL, _frames_nbytes

    pos, iop = tilted_positions([2.0] * 11, tilt)
    ds = enhanced_dataset(pos, iop, per_frame_rescale=kw.get("per_frame_rescale", False), seed=5)
    if "bits_stored" in kw:
        ds.BitsStored, ds.HighBit = kw["bits_stored"], kw["bits_stored"] - 1
    (tmp_path / "enh").mkdir()
    ds.save_as(tmp_path / "enh" / "CT.dcm", enforce_file_format=True)
    (info,) = list_dicom_series(tmp_path / "enh")
    stored = _stored_frames(info.files[0], syntax_name(info.transfer_syntax))
    frames = read_frames(list(info.headers), syntax_name(info.transfer_syntax))
    vol = _read(tmp_path / "enh", tilt != 0.0)
    assert frames.dtype == dtype and vol.array.dtype == dtype and info.geometry.resampled == (tilt != 0.0)
    real = stored.nbytes + frames.nbytes + (vol.array.nbytes if tilt else 0)
    assert _frames_nbytes(info) == real
    assert frames_nbytes(info.headers) == stored.nbytes + frames.nbytes
    if dtype == np.float32:
        assert real == (2 + 4) * frames.size + (4 * vol.array.size if tilt else 0)
    need = real + int(np.prod(info.geometry.grid_size)) * WORKING_BYTES_PER_VOXEL
    with pytest.raises(VolumeReadError, match="needs about"):
        read_volume(tmp_path / "enh", memory_limit=need - 1)
    assert np.array_equal(_read(tmp_path / "enh", tilt != 0.0, memory_limit=need).array, vol.array)


def test_memory_estimate_of_integer_frames_is_bounded_by_their_bit_depth(tmp_path):
    """16 stored bits and an intercept of -1024 could overflow int16: the estimate counts
    int32 frames, at most what is allocated (this ball's values fit int16)."""
    from atlasseg.core.volumes.dicom import syntax_name
    from atlasseg.core.volumes.dicom_enhanced import _stored_frames, frames_nbytes, read_frames

    pos, iop = tilted_positions([2.0] * 11, 0.0)
    write_enhanced(tmp_path / "enh" / "CT.dcm", pos, iop, seed=5)
    (info,) = list_dicom_series(tmp_path / "enh")
    stored = _stored_frames(info.files[0], syntax_name(info.transfer_syntax))
    frames = read_frames(list(info.headers), syntax_name(info.transfer_syntax))
    assert frames.dtype == np.int16
    assert frames_nbytes(info.headers) == stored.nbytes + 2 * frames.nbytes
    # the estimate comes from the records: the header is not read again (a file moved away
    # since the listing changes nothing), and a record without its pixel format reads it
    assert {h.pixel_format for h in info.headers} == {(16, 16, 0)}  # unsigned 16-bit
    (tmp_path / "enh" / "CT.dcm").rename(tmp_path / "moved.dcm")
    assert frames_nbytes(info.headers) == stored.nbytes + 2 * frames.nbytes
    bare = [dataclasses.replace(h, file=str(tmp_path / "moved.dcm"), pixel_format=None) for h in info.headers]
    assert frames_nbytes(bare) == stored.nbytes + 2 * frames.nbytes

"""DICOM series with gantry tilt, variable slice distances, gaps and objects that are not
the scan (core.volumes.dicom, core.volumes.dicom_grid), against a ball of known geometry."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from atlasseg.core.volumes.reading import (
    DicomGeometryWarning,
    VolumeReadError,
    list_dicom_series,
    read_volume,
)
from tests.core.volumes.dicom_writer import (
    CENTRE,
    SECONDARY_CAPTURE,
    ball_hu,
    centroid,
    slice_points,
    surface_error,
    tilted_positions,
    write_series,
    write_slice,
)
from tests.helpers import run_cli as run

pytest.importorskip("pydicom")
sitk = pytest.importorskip("SimpleITK")

MIXED = [1.0] * 6 + [2.0] * 6 + [4.0] * 5 + [7.0] * 4  # 22 slices over 66 mm; median 2 mm


def _one_line(exc: BaseException) -> str:
    msg = str(exc)
    assert msg and "\n" not in msg and "Traceback" not in msg
    return msg


def _read(folder, **kw):
    with pytest.warns(DicomGeometryWarning) as caught:
        vol = read_volume(folder, **kw)
    return vol, [str(w.message) for w in caught]


def _naive(files):
    """What SimpleITK's series reader alone makes of the files (one spacing, no shear)."""
    from atlasseg.core.volumes.reading import from_sitk

    reader = sitk.ImageSeriesReader()
    reader.SetFileNames(sitk.ImageSeriesReader.GetGDCMSeriesFileNames(str(files[0].parent)))
    sitk.ProcessObject.SetGlobalWarningDisplay(False)
    try:
        return from_sitk(reader.Execute())
    finally:
        sitk.ProcessObject.SetGlobalWarningDisplay(True)


@pytest.mark.parametrize("tilt", [-25.0, 0.0, 18.0, 30.0])
def test_gantry_tilt_is_corrected_onto_the_true_geometry(tmp_path, tilt):
    pos, iop = tilted_positions([2.0] * 39, tilt)
    files = write_series(tmp_path / "s", pos, iop, tilt_deg=tilt, seed=int(tilt) + 40)
    if tilt == 0.0:
        vol, lines = read_volume(tmp_path / "s"), []
    else:
        vol, lines = _read(tmp_path / "s")
    geo = vol.geometry
    assert geo.tilt_deg == pytest.approx(abs(tilt), abs=0.01)
    assert geo.resampled == (tilt != 0.0) and not geo.gaps
    step = 2.0 * np.cos(np.radians(tilt))  # the table moves 2 mm; the slices are 2 cos(t) apart
    assert geo.median_distance == pytest.approx(step, abs=1e-4)
    assert np.allclose(vol.spacing, [1.0, 1.0, step], atol=1e-4)
    assert np.allclose(vol.direction[:, 1], iop[3:], atol=1e-6)  # axes of the slices kept
    err = surface_error(vol)
    assert err.size > 500 and np.median(err) <= 0.5, np.median(err)
    assert np.linalg.norm(centroid(vol) - CENTRE) <= 0.5
    if tilt != 0.0:  # said on the volume and as a warning; the naive reading is centimetres off
        assert f"gantry tilt {abs(tilt):.2f} deg" in lines[0] and "resampled onto a regular" in lines[0]
        assert lines[0] in vol.notes
        naive = _naive(files)
        assert np.linalg.norm(centroid(naive) - CENTRE) > 5.0 or np.median(surface_error(naive)) > 2.0


def test_tilted_series_with_mixed_slice_distances(tmp_path):
    pos, iop = tilted_positions(MIXED, 18.0, origin=(-29.5, 2.0, 8.0))
    write_series(tmp_path / "s", pos, iop, tilt_deg=18.0, seed=5)
    vol, lines = _read(tmp_path / "s")
    geo = vol.geometry
    c = np.cos(np.radians(18.0))
    assert [d for d, _ in geo.distinct_distances] == [round(x * c, 2) for x in (1.0, 2.0, 4.0, 7.0)]
    assert [n for _, n in geo.distinct_distances] == [6, 6, 5, 4]
    assert not geo.gaps and geo.variable and geo.tilted
    assert vol.spacing[2] == pytest.approx(2.0 * c, abs=1e-4)
    assert vol.size[2] == int(round(66.0 / 2.0)) + 1
    assert "slice distances 0.95 mm x6, 1.9 mm x6, 3.8 mm x5, 6.66 mm x4" in lines[0]
    err = surface_error(vol)
    assert np.median(err) <= 0.5, np.median(err)
    assert np.linalg.norm(centroid(vol) - CENTRE) <= 0.5


def test_variable_distances_without_tilt_keep_the_grid_axes(tmp_path):
    pos, iop = tilted_positions(MIXED, 0.0, origin=(-29.5, 2.0, 8.0))
    files = write_series(tmp_path / "s", pos, iop, seed=6)
    vol, _ = _read(tmp_path / "s")
    assert vol.geometry.tilt_deg == pytest.approx(0.0, abs=1e-6) and vol.geometry.resampled
    assert np.allclose(vol.direction, np.eye(3), atol=1e-7) and vol.size[:2] == (64, 64)
    assert np.allclose(vol.origin, pos[0], atol=1e-6)
    # where an output plane is an input slice, the voxels are that slice's exactly
    first = sitk.GetArrayFromImage(sitk.ReadImage(str(files[0])))[0]
    assert np.array_equal(vol.array[0], first)
    assert np.median(surface_error(vol)) <= 0.5
    assert np.median(surface_error(_naive(files))) > 2.0  # one spacing for all: stretched


@pytest.mark.parametrize("missing", [1, 2])
def test_one_or_two_missing_slices_are_interpolated_with_a_warning(tmp_path, missing):
    pos, iop = tilted_positions([2.0] * 39, 0.0)
    keep = [k for k in range(40) if not 17 <= k < 17 + missing]
    write_series(tmp_path / "s", pos[keep], iop, seed=7)
    vol, lines = _read(tmp_path / "s")
    (gap,) = vol.geometry.gaps
    assert gap.after == 16 and gap.missing == missing
    assert gap.distance == pytest.approx(2.0 * (missing + 1)) and gap.expected == pytest.approx(2.0)
    assert f"{missing} missing slice" in lines[0] and "after slice 17" in lines[0]
    assert vol.size[2] == 40 and vol.spacing[2] == pytest.approx(2.0)
    assert np.median(surface_error(vol)) <= 0.5


@pytest.mark.slow
def test_three_missing_slices_are_refused_unless_allowed(tmp_path):
    pos, iop = tilted_positions([2.0] * 39, 0.0)
    keep = [k for k in range(40) if not 17 <= k < 20]
    files = write_series(tmp_path / "s", pos[keep], iop, seed=8)
    with pytest.raises(VolumeReadError) as exc:
        read_volume(tmp_path / "s")
    msg = _one_line(exc.value)
    assert "3 slices missing between" in msg and files[16].name in msg and files[17].name in msg
    assert "--allow-gaps" in msg
    vol, _ = _read(tmp_path / "s", allow_gaps=True)
    assert vol.geometry.gaps[0].missing == 3 and vol.size[2] == 40
    assert np.median(surface_error(vol)) <= 0.5
    # the CLI: info refuses with status 2 and one line, --allow-gaps reads it
    proc = run("info", tmp_path / "s")
    assert proc.returncode == 2 and "3 slices missing" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    proc = run("info", tmp_path / "s", "--allow-gaps")
    assert proc.returncode == 0, proc.stderr
    assert "3 missing slices after slice 17" in proc.stdout


def _scan_folder(tmp_path):
    pos, iop = tilted_positions([2.0] * 39, 18.0)
    write_series(tmp_path / "f", pos, iop, tilt_deg=18.0, series_uid="1.2.3.10", seed=9)
    return tmp_path / "f", pos, iop


@pytest.mark.slow
def test_localizers_captures_rgb_and_short_series_are_never_chosen(tmp_path):
    folder, _, _ = _scan_folder(tmp_path)
    big = np.zeros((256, 256), dtype=np.int16)
    side = [0.0, 1.0, 0.0, 0.0, 0.0, -1.0]  # a sagittal scout, far larger than the scan
    for n in range(3):
        write_slice(
            folder / f"LOC{n}.dcm",
            big,
            position=(n, 0, 0),
            iop=side,
            series_uid="1.2.3.20",
            number=n + 1,
            image_type=("ORIGINAL", "PRIMARY", "LOCALIZER"),
        )
    for n in range(8):
        write_slice(
            folder / f"SC{n}.dcm",
            np.zeros((300, 300, 3), np.uint8),
            position=(0, 0, n),
            iop=(1, 0, 0, 0, 1, 0),
            series_uid="1.2.3.30",
            number=n + 1,
            sop_class=SECONDARY_CAPTURE,
            modality="OT",
            description="Dose Report",
        )
    for n in range(3):
        write_slice(
            folder / f"TH{n}.dcm",
            big,
            position=(0, 0, 10 * n),
            iop=(1, 0, 0, 0, 1, 0),
            series_uid="1.2.3.40",
            number=n + 1,
        )
    series = {s.uid: s for s in list_dicom_series(folder)}
    assert series["1.2.3.20"].excluded == "localizer"
    assert series["1.2.3.30"].excluded == "secondary capture"
    assert series["1.2.3.40"].excluded == "3 slices only"
    assert not series["1.2.3.10"].excluded and series["1.2.3.10"].geometry.tilted
    assert list_dicom_series(folder)[0].uid == "1.2.3.10"  # the candidate first
    with pytest.warns(DicomGeometryWarning):
        assert read_volume(folder).series_uid == "1.2.3.10"
    with pytest.raises(VolumeReadError, match=r"not a scan volume \(localizer"):
        read_volume(folder, series="1.2.3.20")
    proc = run("info", folder, "--json")
    assert proc.returncode == 0, proc.stderr
    listing = {s["uid"]: s for s in json.loads(proc.stdout)["series"]}
    assert listing["1.2.3.30"]["excluded"] == "secondary capture"
    assert listing["1.2.3.10"]["geometry"]["tilt_deg"] == pytest.approx(18.0, abs=0.01)
    text = run("info", folder).stdout
    assert "gantry tilt 18.00 deg" in text and "not the scan: localizer" in text


def test_localizer_images_inside_the_scan_series_are_set_apart(tmp_path):
    folder, _, _ = _scan_folder(tmp_path)
    for n in range(2):  # same series UID, another orientation: would be "several orientations"
        write_slice(
            folder / f"LOC{n}.dcm",
            np.zeros((64, 64), np.int16),
            position=(n, 0, 0),
            iop=(0, 1, 0, 0, 0, -1),
            series_uid="1.2.3.10",
            number=90 + n,
            image_type=("ORIGINAL", "PRIMARY", "LOCALIZER"),
        )
    scan, scouts = list_dicom_series(folder)
    assert scan.uid == scouts.uid == "1.2.3.10" and scouts.excluded == "localizer"
    assert scan.size[2] == 40 and not scan.problem and scouts.size[2] == 2
    with pytest.warns(DicomGeometryWarning):
        vol = read_volume(folder, series="1.2.3.10")
    assert np.median(surface_error(vol)) <= 0.5


def test_rgb_series_is_never_chosen(tmp_path):
    for n in range(6):
        write_slice(
            tmp_path / f"C{n}.dcm",
            np.zeros((16, 16, 3), np.uint8),
            position=(0, 0, n),
            iop=(1, 0, 0, 0, 1, 0),
            series_uid="1.2.3.50",
            number=n + 1,
        )
    (only,) = list_dicom_series(tmp_path)
    assert only.excluded.startswith("colour image (3 samples")
    with pytest.raises(VolumeReadError, match="no DICOM series is a scan volume"):
        read_volume(tmp_path)


def test_duplicate_positions_are_refused_naming_the_slice(tmp_path):
    folder, pos, iop = _scan_folder(tmp_path)
    pix = ball_hu(slice_points(pos[12], iop, 64, 64)).reshape(64, 64)
    write_slice(folder / "DUP.dcm", pix, position=pos[12], iop=iop, series_uid="1.2.3.10", number=99)
    with pytest.raises(VolumeReadError) as exc:
        read_volume(folder)
    msg = _one_line(exc.value)
    assert "two slices at the same position" in msg and "DUP.dcm" in msg


def test_several_orientations_or_sizes_in_one_series_are_refused(tmp_path):
    folder, pos, iop = _scan_folder(tmp_path)
    odd = tmp_path / "odd"
    shutil.copytree(folder, odd)
    write_slice(
        odd / "ROT.dcm",
        np.zeros((64, 64), np.int16),
        position=pos[5] + 0.5,
        iop=(0, 1, 0, 0, 0, -1),
        series_uid="1.2.3.10",
        number=98,
    )
    with pytest.raises(VolumeReadError, match=r"ROT\.dcm: several orientations in one series"):
        read_volume(odd)
    write_slice(
        folder / "BIG.dcm",
        np.zeros((80, 64), np.int16),
        position=pos[5] + 0.5 * np.cross(iop[:3], iop[3:]),
        iop=iop,
        series_uid="1.2.3.10",
        number=97,
    )
    with pytest.raises(VolumeReadError, match=r"BIG\.dcm: slices of different sizes in one series \(64 x 80"):
        read_volume(folder)


@pytest.mark.parametrize("damage", ["truncated", "garbage"])
def test_an_unreadable_slice_is_refused_by_name(tmp_path, damage):
    pos, iop = tilted_positions([2.0] * 39, 0.0)
    files = write_series(tmp_path / "s", pos, iop, seed=10)
    data = files[20].read_bytes()
    files[20].write_bytes(data[: len(data) - 3000] if damage == "truncated" else b"\x00" * 128 + b"garbage" * 50)
    with pytest.raises(VolumeReadError) as exc:
        read_volume(tmp_path / "s")
    msg = _one_line(exc.value)
    assert msg.startswith(str(files[20])) and "unreadable DICOM slice" in msg
    assert run("info", tmp_path / "s").returncode == 2


def _compressed_copy(files, folder, how: str):
    """Copy a series with its pixels compressed: RLE by pydicom, JPEG lossless (process 14
    SV1) and JPEG 2000 lossless by GDCM through SimpleITK."""
    import pydicom
    from pydicom.uid import RLELossless

    folder.mkdir()
    for f in files:
        if how == "RLE":
            ds = pydicom.dcmread(f)
            ds.compress(RLELossless)
            ds.save_as(folder / f.name)
            continue
        reader = sitk.ImageFileReader()
        reader.SetFileName(str(f))
        img = reader.Execute()
        writer = sitk.ImageFileWriter()
        writer.KeepOriginalImageUIDOn()
        writer.SetImageIO("GDCMImageIO")
        writer.SetFileName(str(folder / f.name))
        writer.SetUseCompression(True)
        writer.SetCompressor(how)
        writer.Execute(img)
    return sorted(folder.iterdir())


@pytest.mark.parametrize(
    "how, syntax",
    [
        ("RLE", "1.2.840.10008.1.2.5"),
        ("JPEG", "1.2.840.10008.1.2.4.70"),
        ("JPEG2000", "1.2.840.10008.1.2.4.90"),
    ],
)
def test_compressed_copies_read_like_the_original(tmp_path, how, syntax):
    pos, iop = tilted_positions([2.0] * 11, 30.0)
    files = write_series(tmp_path / "raw", pos, iop, rows=32, cols=32, tilt_deg=30.0, seed=11)
    _compressed_copy(files, tmp_path / how, how)
    (info,) = list_dicom_series(tmp_path / how)
    assert info.transfer_syntax == syntax
    raw, _ = _read(tmp_path / "raw")
    packed, _ = _read(tmp_path / how)
    assert np.array_equal(raw.array, packed.array) and np.allclose(raw.ijk_to_lps, packed.ijk_to_lps)


def test_pixel_data_the_stack_cannot_decode_is_refused_naming_the_syntax(tmp_path):
    pos, iop = tilted_positions([2.0] * 7, 0.0)
    files = write_series(tmp_path / "raw", pos, iop, rows=16, cols=16)
    for f in _compressed_copy(files, tmp_path / "mislabelled", "JPEG"):  # JPEG data called JPEG-LS
        data = f.read_bytes()
        assert data.count(b"1.2.840.10008.1.2.4.70") == 1
        f.write_bytes(data.replace(b"1.2.840.10008.1.2.4.70", b"1.2.840.10008.1.2.4.81"))
    with pytest.raises(VolumeReadError) as exc:
        read_volume(tmp_path / "mislabelled")
    assert "(JPEG-LS Near-Lossless pixel data)" in _one_line(exc.value)


def test_shear_correction_agrees_with_dcm2niix(tmp_path):
    """dcm2niix's tilt-corrected output (``*_Tilt_1.nii.gz``) has the same grid and, voxel for
    voxel, the same content. (Its header places that grid some 20 mm away along z from where
    the slices' positions put it; dcm2niix itself asks to validate its tilt correction. Ours
    is checked against the analytic ball above.)"""
    dcm2niix = pytest.importorskip("dcm2niix")
    import subprocess

    pos, iop = tilted_positions([2.0] * 39, 18.0)
    write_series(tmp_path / "s", pos, iop, tilt_deg=-18.0, seed=12)
    (tmp_path / "out").mkdir()
    proc = subprocess.run(
        [
            str(dcm2niix.bin),
            "-z",
            "y",
            "-f",
            "ball",
            "-o",
            str(tmp_path / "out"),
            str(tmp_path / "s"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "gantry tilt of -18 degrees" in proc.stdout
    ref = read_volume(tmp_path / "out" / "ball_Tilt_1.nii.gz")
    ours, _ = _read(tmp_path / "s")
    assert ref.size == ours.size and np.allclose(ref.spacing, ours.spacing, atol=1e-3)
    flip = [
        slice(None, None, -1) if ref.direction[a, a] * ours.direction[a, a] < 0 else slice(None) for a in (2, 1, 0)
    ]  # array axes k, j, i
    theirs = ref.array[tuple(flip)].astype(np.float64)
    assert np.mean(np.abs(theirs - ours.array)) < 15.0  # HU, on a +-1000 HU ramp of 100 HU/mm
    ball = ours.array > 0
    assert np.mean(ball != (theirs > 0)) < 0.01


def test_resampling_is_the_same_on_one_thread_and_several():
    from atlasseg.core.threads import limit_threads
    from atlasseg.core.volumes.dicom import GridPlan, SliceGeometry
    from atlasseg.core.volumes.dicom_grid import resample_slices

    n, rows, cols = 50, 256, 256
    stack = np.random.default_rng(13).integers(-1000, 2000, (n, rows, cols)).astype(np.int16)
    t = np.radians(18.5)
    s = np.cumsum([0.0] + [2.0 * np.cos(t)] * 25 + [3.0 * np.cos(t)] * 24)
    v = s * np.tan(t)
    nj = int(np.ceil(v.max() / 0.7 + rows - 1)) + 1
    step = float(np.median(np.diff(s)))
    nk = int(round(s[-1] / step)) + 1
    geo = SliceGeometry(n, 18.5, tuple(np.diff(s)), step, (), True, (cols, nj, nk), (0.7, 0.7, step))
    plan = GridPlan(
        np.arange(n),
        geo,
        s,
        np.zeros(n),
        v,
        np.eye(3),
        np.zeros(3),
        np.zeros(2),
        np.array([0.7, 0.7]),
        (),
    )
    assert cols * nj * nk > 4_000_000  # large enough to be split
    with limit_threads(1):
        one = resample_slices(stack, plan)
    with limit_threads(2):
        two = resample_slices(stack, plan)
    assert np.array_equal(one, two)
    assert np.array_equal(one[0, :rows], stack[0])  # the first slice is on the grid as it was


@pytest.mark.slow
def test_a_dicomdir_reads_the_series_it_names(tmp_path):
    from pydicom.fileset import FileSet

    pos, iop = tilted_positions([2.0] * 11, 18.0)
    files = write_series(tmp_path / "raw", pos, iop, rows=32, cols=32, tilt_deg=18.0, series_uid="1.2.3.60")
    fs = FileSet()
    for f in files:
        fs.add(f)
    fs.write(tmp_path / "media")
    fs._stage["t"].cleanup()  # pydicom's FileSet leaves its staging folder to the GC otherwise
    dicomdir = tmp_path / "media" / "DICOMDIR"
    assert dicomdir.is_file() and not any((tmp_path / "media").glob("*.dcm"))  # files in subfolders
    (info,) = list_dicom_series(dicomdir)
    assert info.uid == "1.2.3.60" and info.geometry.tilt_deg == pytest.approx(18.0, abs=0.01)
    raw, _ = _read(tmp_path / "raw")
    media, _ = _read(dicomdir)
    assert np.array_equal(raw.array, media.array) and np.allclose(raw.ijk_to_lps, media.ijk_to_lps)
    proc = run("info", dicomdir)
    assert proc.returncode == 0, proc.stderr
    assert "gantry tilt 18.00 deg" in proc.stdout


def test_bone_surface_of_a_tilted_variable_series_is_the_true_ball_and_the_report_says_how(
    tmp_path,
):
    from atlasseg.core.runs.outputs import scan_report
    from atlasseg.core.volumes.surface import bone_surface

    pos, iop = tilted_positions(MIXED, 18.0, origin=(-29.5, 2.0, 8.0))
    files = write_series(tmp_path / "s", pos, iop, tilt_deg=18.0, seed=14)
    vol, lines = _read(tmp_path / "s")
    surf = bone_surface(vol, threshold=300.0, target_points=0)  # 300 HU: 3 mm inside the ball
    err = np.abs(np.linalg.norm(surf.mesh.points - CENTRE, axis=1) - (16.0 - 3.0))
    assert np.median(err) <= 0.5, np.median(err)
    naive = bone_surface(_naive(files), threshold=300.0, target_points=0)
    assert np.median(np.abs(np.linalg.norm(naive.mesh.points - CENTRE, axis=1) - 13.0)) > 2.0
    report = scan_report(vol, surf)
    assert report["dicom_geometry"]["tilt_deg"] == pytest.approx(18.0, abs=0.01)
    assert report["dicom_geometry"]["resampled"] and report["dicom_geometry"]["gaps"] == []
    assert report["reading_notes"] == lines


def test_batch_allow_gaps_reaches_the_scan_reader(tmp_path):
    """``batch --allow-gaps``: the option travels with the scan options to the worker, which
    reads a series with three missing slices instead of failing the case."""
    import argparse

    from atlasseg.core.cli.batch import scan_options_from_args
    from atlasseg.core.runs.batch_cases import Case
    from atlasseg.core.runs.batch_worker import _read_patient

    pos, iop = tilted_positions([2.0] * 39, 0.0)
    write_series(tmp_path / "s", pos[[k for k in range(40) if not 17 <= k < 20]], iop, seed=8)

    def case(allow: bool) -> Case:
        args = argparse.Namespace(
            threshold=0.0,
            series=None,
            downsample=1,
            smooth=0,
            surface_points=None,
            allow_gaps=allow,
        )
        opts = scan_options_from_args(args)
        assert opts["allow_gaps"] is allow
        return Case("s", tmp_path / "s", tmp_path / "s.vtp", tmp_path / "s.json", scan=tuple(opts.items()))

    with pytest.raises(VolumeReadError, match="3 slices missing between"):
        _read_patient(case(False))
    with pytest.warns(DicomGeometryWarning, match="3 missing slices after slice 17"):
        mesh, (vol, surf) = _read_patient(case(True))
    assert vol.geometry.gaps[0].missing == 3 and vol.size[2] == 40
    assert mesh.n_points > 1000 and surf.threshold == 0.0

"""Reading scans (NIfTI, NRRD, MetaImage, DICOM) and writing label maps (core.io.volumes)."""

from __future__ import annotations

import numpy as np
import pytest

from atlasseg.core.errors import MeshWriteError
from atlasseg.core.mesh import Label, LabelTable
from atlasseg.core.volumes.reading import (
    Volume,
    VolumeReadError,
    list_dicom_series,
    read_labelmap,
    read_volume,
    write_labelmap,
)
from tests.helpers import assert_one_line_error
from tests.helpers import run_cli as run
from tests.synthetic_ct import rotation, write_dicom_series

sitk = pytest.importorskip("SimpleITK")

SPACING = np.array([0.7, 0.9, 1.3])
ORIGIN = np.array([10.5, -20.25, 30.0])
DIRECTION = rotation((20.0, -35.0, 50.0))  # oblique


@pytest.fixture
def small_volume() -> Volume:
    """11 x 9 x 7 voxels (i, j, k), every value distinct, oblique and anisotropic."""
    arr = (np.arange(7 * 9 * 11, dtype=np.int16) - 300).reshape(7, 9, 11)
    return Volume(arr, SPACING, ORIGIN, DIRECTION, units="raw")


def test_volume_affine_maps_indices_to_lps(small_volume):
    ijk = np.array([[0, 0, 0], [1, 0, 0], [0, 0, 1], [10, 8, 6]], dtype=float)
    world = small_volume.world(ijk)
    assert np.allclose(world[0], ORIGIN)
    assert np.allclose(world[1] - world[0], DIRECTION[:, 0] * SPACING[0])
    assert np.allclose(world[2] - world[0], DIRECTION[:, 2] * SPACING[2])
    assert np.allclose(small_volume.index(world), ijk)


@pytest.mark.parametrize("ext", [".nii.gz", ".nii", ".nrrd", ".nhdr", ".mha", ".mhd"])
def test_each_format_keeps_values_spacing_origin_and_oblique_direction(small_volume, tmp_path, ext):
    path = tmp_path / f"scan{ext}"
    sitk.WriteImage(small_volume.to_sitk(), str(path))
    vol = read_volume(path)
    assert vol.size == (11, 9, 7)
    assert np.array_equal(vol.array, small_volume.array)
    tol = 1e-5 if ext.startswith(".nii") else 1e-9  # NIfTI stores the affine in float32
    assert np.allclose(vol.spacing, SPACING, atol=tol)
    assert np.allclose(vol.origin, ORIGIN, atol=tol * 100)
    assert np.allclose(vol.direction, DIRECTION, atol=tol)
    corner = np.array([[10, 8, 6]])
    assert np.allclose(vol.world(corner), small_volume.world(corner), atol=1e-3)


def test_nifti_orientation_agrees_with_nibabel(small_volume, tmp_path):
    """An independent reader: nibabel's RAS affine is our LPS affine with x and y negated."""
    nib = pytest.importorskip("nibabel")
    path = tmp_path / "scan.nii.gz"
    sitk.WriteImage(small_volume.to_sitk(), str(path))
    img = nib.load(str(path))
    lps_to_ras = np.diag([-1.0, -1.0, 1.0, 1.0])
    assert np.allclose(img.affine, lps_to_ras @ read_volume(path).ijk_to_lps, atol=1e-4)
    data = np.asarray(img.dataobj)  # indexed [i, j, k]
    assert data[3, 5, 2] == small_volume.array[2, 5, 3]


def test_nrrd_orientation_agrees_with_pynrrd(small_volume, tmp_path):
    nrrd = pytest.importorskip("nrrd")
    path = tmp_path / "scan.nrrd"
    sitk.WriteImage(small_volume.to_sitk(), str(path))
    data, header = nrrd.read(str(path))  # [i, j, k], LPS
    assert header["space"] == "left-posterior-superior"
    assert np.allclose(np.asarray(header["space directions"]).T, DIRECTION * SPACING, atol=1e-9)
    assert np.allclose(header["space origin"], ORIGIN)
    assert data[3, 5, 2] == read_volume(path).array[2, 5, 3]


def test_dicom_series_in_shuffled_files_reads_like_the_nifti(small_volume, tmp_path):
    ct = small_volume.with_array(small_volume.array * 3, units="HU")
    files = write_dicom_series(ct, tmp_path / "dicom", seed=3)
    assert len(files) == 7
    sitk.WriteImage(ct.to_sitk(), str(tmp_path / "ct.nii.gz"))
    dcm = read_volume(tmp_path / "dicom")
    nii = read_volume(tmp_path / "ct.nii.gz")
    assert dcm.modality == "CT" and dcm.units == "HU" and dcm.series_uid
    assert np.array_equal(dcm.array, nii.array)  # slice order recovered from the positions
    probe = np.array([[0, 0, 0], [10, 0, 0], [0, 8, 6], [7, 3, 5]])
    assert np.allclose(dcm.world(probe), nii.world(probe), atol=1e-4)
    assert np.allclose(dcm.direction, DIRECTION, atol=1e-6)
    # one file of the series names the series too
    assert np.array_equal(read_volume(files[0]).array, dcm.array)


@pytest.mark.slow
def test_several_series_largest_or_by_uid_or_ambiguous(small_volume, tmp_path):
    ct = small_volume.with_array(small_volume.array, units="HU")
    folder = tmp_path / "study"
    write_dicom_series(ct, folder / "a", series_uid="1.2.3.1")
    write_dicom_series(ct.with_array(ct.array + 1), folder / "b", series_uid="1.2.3.2")
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for sub in ("a", "b"):
        for f in (folder / sub).iterdir():
            f.rename(mixed / f"{sub}_{f.name}")
    series = list_dicom_series(mixed)
    assert sorted(s.uid for s in series) == ["1.2.3.1", "1.2.3.2"]
    with pytest.raises(VolumeReadError, match="--series"):
        read_volume(mixed)
    assert np.array_equal(read_volume(mixed, series="1.2.3.2").array, ct.array + 1)
    assert read_volume(sorted(mixed.glob("b_*"))[0]).series_uid == "1.2.3.2"  # the file's own series
    with pytest.raises(VolumeReadError, match=r"no DICOM series 9\.9"):
        read_volume(mixed, series="9.9")
    proc = run("info", mixed)  # lists both and says how to choose
    assert proc.returncode == 0, proc.stderr
    assert "1.2.3.1" in proc.stdout and "1.2.3.2" in proc.stdout and "--series" in proc.stdout
    proc = run("segment", "default", mixed, "-o", tmp_path / "out.vtp")
    assert_one_line_error(proc, "--series")
    assert not (tmp_path / "out.vtp").exists()
    # a larger series is chosen without asking
    big = Volume(np.concatenate([ct.array, ct.array]), SPACING, ORIGIN, DIRECTION, units="HU")
    write_dicom_series(big, mixed, series_uid="1.2.3.3")
    assert read_volume(mixed).series_uid == "1.2.3.3"


@pytest.mark.slow
def test_info_prints_grid_values_units_and_threshold(small_volume, tmp_path):
    ct = small_volume.with_array((small_volume.array * 4).astype(np.int16))  # -1200 .. 1568
    path = tmp_path / "ct.nrrd"
    sitk.WriteImage(ct.to_sitk(), str(path))
    proc = run("info", path)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "11 x 9 x 7" in out and "0.7 x 0.9 x 1.3 mm" in out
    assert "(10.5, -20.25, 30) mm, LPS" in out
    assert "-1200 to 1568" in out and "HU" in out and "300 HU suggested" in out
    proc = run("info", path, "--json")
    import json

    info = json.loads(proc.stdout)
    assert np.allclose(np.array(info["direction"]), DIRECTION)
    assert info["units"] == "HU" and info["suggested_threshold"] == 300


def test_downsample_averages_blocks_and_keeps_the_frame(small_volume, tmp_path):
    path = tmp_path / "scan.mha"
    vol = small_volume.with_array(small_volume.array.astype(np.float32))
    sitk.WriteImage(vol.to_sitk(), str(path))
    half = read_volume(path, downsample=2)
    assert half.size == (5, 4, 3)
    assert np.allclose(half.spacing, 2 * SPACING)
    # voxel (0,0,0) of the result is the mean of the block (0..1)^3, at the block's centre
    assert np.isclose(half.array[0, 0, 0], vol.array[:2, :2, :2].mean())
    assert np.allclose(half.world([[0, 0, 0]]), vol.world([[0.5, 0.5, 0.5]]), atol=1e-6)


# ---------------------------------------------------------------------------------------
# bad input: one line, exit 2, nothing written
# ---------------------------------------------------------------------------------------
@pytest.mark.slow
def test_folder_without_dicom(tmp_path):
    folder = tmp_path / "notdicom"
    folder.mkdir()
    (folder / "readme.txt").write_text("hello\n")
    with pytest.raises(VolumeReadError, match="no DICOM series"):
        read_volume(folder)
    out = tmp_path / "out.vtp"
    assert_one_line_error(
        run("segment", "default", folder, "-o", out, "--labelmap", tmp_path / "m.nii.gz"),
        "no DICOM series",
    )
    assert_one_line_error(run("info", folder), "no DICOM series")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notdicom"]


@pytest.mark.slow
def test_two_d_image(tmp_path):
    path = tmp_path / "slice.nrrd"
    sitk.WriteImage(sitk.GetImageFromArray(np.zeros((20, 30), dtype=np.int16)), str(path))
    with pytest.raises(VolumeReadError, match="2-D image"):
        read_volume(path)
    assert_one_line_error(run("info", path), "2-D image")
    one = tmp_path / "one_slice.nii.gz"
    sitk.WriteImage(sitk.GetImageFromArray(np.zeros((1, 20, 30), dtype=np.int16)), str(one))
    assert_one_line_error(run("segment", "default", one, "-o", tmp_path / "o.vtp"), "2-D image")
    assert not (tmp_path / "o.vtp").exists()


@pytest.mark.slow
def test_volume_too_large_is_refused_before_reading(tmp_path):
    (tmp_path / "huge.raw").write_bytes(b"\0" * 16)
    header = (
        "NRRD0004\ntype: short\ndimension: 3\nspace: left-posterior-superior\n"
        "sizes: 20000 20000 20000\nspace directions: (1,0,0) (0,1,0) (0,0,1)\n"
        "kinds: domain domain domain\nendian: little\nencoding: raw\n"
        "space origin: (0,0,0)\ndata file: huge.raw\n"
    )
    path = tmp_path / "huge.nhdr"
    path.write_text(header)
    proc = run("segment", "default", path, "-o", tmp_path / "o.vtp", "--labelmap", tmp_path / "o.seg.nrrd")
    assert_one_line_error(proc, "20000 x 20000 x 20000", "GB")
    assert not (tmp_path / "o.vtp").exists() and not (tmp_path / "o.seg.nrrd").exists()
    # a scan that fits in raw form but not for the whole run suggests --downsample
    small = tmp_path / "small.nrrd"
    sitk.WriteImage(sitk.GetImageFromArray(np.zeros((40, 40, 40), dtype=np.int16)), str(small))
    with pytest.raises(VolumeReadError, match="--downsample"):
        read_volume(small, memory_limit=40**3 * 6)
    assert read_volume(small, memory_limit=40**3 * 6, downsample=2).size == (20, 20, 20)


def test_missing_and_unknown_files(tmp_path):
    with pytest.raises(VolumeReadError, match="no such file"):
        read_volume(tmp_path / "nope.nii.gz")
    bad = tmp_path / "bad.nii.gz"
    bad.write_bytes(b"not a nifti at all" * 10)
    with pytest.raises(VolumeReadError, match="cannot read"):
        read_volume(bad)


# ---------------------------------------------------------------------------------------
# label maps
# ---------------------------------------------------------------------------------------
TABLE = LabelTable(
    (
        Label(1, "frontal bone", (70, 110, 200)),
        Label(2, "mandible", (200, 60, 60)),
        Label(7, "nasal bone", (20, 200, 20)),
    )
)


@pytest.fixture
def labelmap(small_volume) -> Volume:
    lab = np.zeros(small_volume.array.shape, dtype=np.uint8)
    lab[1:3, 2:5, 3:9] = 1
    lab[4:6, 1:8, 1:4] = 2
    lab[6, 8, 10] = 7
    return small_volume.with_array(lab, units="label")


def test_seg_nrrd_is_a_slicer_segmentation(labelmap, tmp_path):
    slicerio = pytest.importorskip("slicerio")
    path = tmp_path / "bones.seg.nrrd"
    write_labelmap(labelmap, TABLE, path)
    seg = slicerio.read_segmentation(str(path))
    assert np.allclose(seg["ijkToLPS"], labelmap.ijk_to_lps)
    assert np.array_equal(seg["voxels"], labelmap.array.transpose(2, 1, 0))
    got = {s["labelValue"]: (s["name"], tuple(round(255 * c) for c in s["color"])) for s in seg["segments"]}
    assert got == {
        1: ("frontal bone", (70, 110, 200)),
        2: ("mandible", (200, 60, 60)),
        7: ("nasal bone", (20, 200, 20)),
    }
    ext = {s["labelValue"]: s["extent"] for s in seg["segments"]}
    assert ext[1] == [3, 8, 2, 4, 1, 2] and ext[7] == [10, 10, 8, 8, 6, 6]  # i, j, k ranges
    vol, table = read_labelmap(path)  # and back
    assert vol.same_grid(labelmap) or np.allclose(vol.ijk_to_lps, labelmap.ijk_to_lps)
    assert np.array_equal(vol.array, labelmap.array)
    assert [(lab.id, lab.name, lab.color) for lab in table] == [(lab.id, lab.name, lab.color) for lab in TABLE]
    assert [p.name for p in tmp_path.iterdir()] == ["bones.seg.nrrd"]  # no temporaries left


def test_nifti_labelmap_has_the_affine_and_a_ctbl(labelmap, tmp_path):
    nib = pytest.importorskip("nibabel")
    path = tmp_path / "bones.nii.gz"
    write_labelmap(labelmap, TABLE, path)
    img = nib.load(str(path))
    assert np.allclose(img.affine, np.diag([-1.0, -1.0, 1.0, 1.0]) @ labelmap.ijk_to_lps, atol=1e-4)
    assert np.array_equal(np.asarray(img.dataobj), labelmap.array.transpose(2, 1, 0))
    assert (tmp_path / "bones.ctbl").exists()
    vol, table = read_labelmap(path)
    assert table.name_of(2) == "mandible" and table.get(7).color == (20, 200, 20)
    assert np.array_equal(vol.array, labelmap.array)


def test_nrrd_labelmap_round_trip_and_names_option(labelmap, tmp_path):
    from atlasseg.core.io import write_color_table

    path = tmp_path / "bones.nrrd"
    write_labelmap(labelmap, TABLE, path)
    (tmp_path / "bones.ctbl").unlink()
    vol, table = read_labelmap(path)
    assert np.array_equal(vol.array, labelmap.array) and table.name_of(2) == "label 2"
    names = tmp_path / "names.ctbl"
    write_color_table(TABLE, names)
    _, table = read_labelmap(path, names=names)
    assert table.name_of(2) == "mandible"


def test_labelmap_write_errors_leave_nothing(labelmap, tmp_path):
    with pytest.raises(MeshWriteError, match="unknown label-map format"):
        write_labelmap(labelmap, TABLE, tmp_path / "bones.png")
    with pytest.raises(MeshWriteError, match="does not exist"):
        write_labelmap(labelmap, TABLE, tmp_path / "missing" / "bones.seg.nrrd")
    with pytest.raises(MeshWriteError, match="integers"):
        write_labelmap(labelmap.with_array(labelmap.array.astype(float)), TABLE, tmp_path / "b.nrrd")
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------------------
# corrupt volume files (core.volumes.checks)
# ---------------------------------------------------------------------------------------
@pytest.fixture
def ramp_volume() -> Volume:
    arr = np.random.default_rng(4).integers(-1000, 2000, size=(30, 24, 20)).astype(np.int16)
    return Volume(arr, SPACING, ORIGIN, DIRECTION)


def _one_line(exc: BaseException) -> str:
    msg = str(exc)
    assert msg and "\n" not in msg
    return msg


@pytest.mark.parametrize("keep", [0.3, 0.6, 0.95])
def test_truncated_nii_gz_is_refused(ramp_volume, tmp_path, keep):
    good = tmp_path / "ct.nii.gz"
    sitk.WriteImage(ramp_volume.to_sitk(), str(good), True)
    assert np.array_equal(read_volume(good).array, ramp_volume.array)
    data = good.read_bytes()
    cut = tmp_path / "cut.nii.gz"
    cut.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(VolumeReadError) as exc:
        read_volume(cut)
    assert _one_line(exc.value).startswith(f"{cut}: truncated: the gzip stream ends")
    proc = run("info", cut)
    assert proc.returncode == 2 and "truncated" in proc.stderr and not proc.stdout


def test_corrupt_gzip_data_is_refused(ramp_volume, tmp_path):
    path = tmp_path / "ct.nii.gz"
    sitk.WriteImage(ramp_volume.to_sitk(), str(path), True)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(VolumeReadError, match=r"corrupt gzip data|truncated"):
        read_volume(path)


@pytest.mark.parametrize("gz", [False, True])
def test_nifti_payload_shorter_than_its_header_is_refused(ramp_volume, tmp_path, gz):
    import gzip

    full = tmp_path / "full.nii"
    sitk.WriteImage(ramp_volume.to_sitk(), str(full))
    raw = full.read_bytes()
    short = raw[: len(raw) - 2 * 20 * 24 * 3]  # the last three slices missing
    path = tmp_path / ("short.nii.gz" if gz else "short.nii")
    path.write_bytes(gzip.compress(short) if gz else short)
    with pytest.raises(VolumeReadError) as exc:
        read_volume(path)
    msg = _one_line(exc.value)
    assert f"promises {20 * 24 * 30} voxels" in msg and f"holds {len(short)} bytes" in msg


def test_mhd_data_file_outside_its_folder_is_refused(ramp_volume, tmp_path):
    (tmp_path / "scans").mkdir()
    good = tmp_path / "scans" / "ct.mhd"
    sitk.WriteImage(ramp_volume.to_sitk(), str(good))
    assert read_volume(good).size == (20, 24, 30)
    raw = next((tmp_path / "scans").glob("ct.*raw"))
    outside = tmp_path / "secret.raw"
    outside.write_bytes(raw.read_bytes())
    text = good.read_text().replace(f"ElementDataFile = {raw.name}", "ElementDataFile = ../secret.raw")
    evil = tmp_path / "scans" / "evil.mhd"
    evil.write_text(text)
    with pytest.raises(VolumeReadError, match="lies outside the header's folder"):
        read_volume(evil)
    # and a raw file shorter than the header's size
    raw.write_bytes(raw.read_bytes()[:1000])
    with pytest.raises(VolumeReadError, match=r"truncated: its data file ct\..*raw holds 1000 bytes"):
        read_volume(good)


@pytest.mark.parametrize("ext, compress", [(".mha", False), (".mha", True), (".nrrd", False), (".nrrd", True)])
def test_truncated_mha_and_nrrd_are_refused(ramp_volume, tmp_path, ext, compress):
    good = tmp_path / f"ct{ext}"
    sitk.WriteImage(ramp_volume.to_sitk(), str(good), compress)
    assert np.array_equal(read_volume(good).array, ramp_volume.array)
    data = good.read_bytes()
    cut = tmp_path / f"cut{ext}"
    cut.write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(VolumeReadError) as exc:
        read_volume(cut)
    msg = _one_line(exc.value)
    assert msg.startswith(f"{cut}: truncated") or "expected" in msg or "fread got only" in msg, msg


def test_itk_messages_are_captured_per_call_not_muted(tmp_path):
    from atlasseg.core.volumes.checks import itk_messages
    from tests.core.volumes.dicom_writer import tilted_positions, write_series

    pos, iop = tilted_positions([2.0] * 9 + [6.0] + [2.0] * 5, 0.0)
    files = write_series(tmp_path / "gap", pos, iop, rows=16, cols=16)
    before = sitk.ProcessObject.GetGlobalWarningDisplay()
    reader = sitk.ImageSeriesReader()
    reader.SetFileNames([str(f) for f in files])
    with itk_messages() as messages:
        reader.Execute()
    assert any("non uniform sampling" in m.lower() for m in messages)  # ITK's warning, caught
    assert sitk.ProcessObject.GetGlobalWarningDisplay() == before  # restored, never muted
    with itk_messages() as quiet:
        sitk.Cast(sitk.GetImageFromArray(np.zeros((4, 5, 6), np.float32)), sitk.sitkInt16)
    assert quiet == []

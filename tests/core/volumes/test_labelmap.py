"""Label maps on the scan grid (core.labelmap) and the scan path of the CLI, end to end on the
synthetic CT (tests/synthetic_ct.py: the bundled atlas voxelised with a known rotation on an
oblique grid, so every bone voxel has a true label)."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from atlasseg.core.io import read_mesh, write_color_table
from atlasseg.core.mesh import LabelTable
from atlasseg.core.volumes.labelmap import (
    atlas_from_labelmap,
    labelmap_accuracy,
    labelmap_from_surface,
)
from atlasseg.core.volumes.reading import VolumeError, read_labelmap, read_volume, write_labelmap
from atlasseg.core.volumes.surface import bone_surface
from tests.helpers import assert_one_line_error, run_cli
from tests.synthetic_ct import balls, centre_of_grid, make_synthetic_ct

sitk = pytest.importorskip("SimpleITK")


def run(*args) -> subprocess.CompletedProcess:
    return run_cli(*args, timeout=300)


@pytest.fixture(scope="module")
def ct_files(tmp_path_factory):
    """The synthetic CT at 2 mm (150 x 150 x 125) as NIfTI, with its true label map."""
    ct = make_synthetic_ct(spacing=2.0, seed=4)
    d = tmp_path_factory.mktemp("ct")
    sitk.WriteImage(ct.volume.to_sitk(), str(d / "ct.nii.gz"))
    return ct, d / "ct.nii.gz"


def test_labelmap_takes_the_nearest_labelled_vertex_on_the_same_grid():
    g = balls([[0, 0, 0]], [1])
    c = centre_of_grid(g)
    a, b = c - 10 * g.direction[:, 0], c + 10 * g.direction[:, 0]
    vol = balls([a, b], [6.0, 6.0])
    surf = bone_surface(vol, threshold=0.0)
    lab = np.where(
        np.linalg.norm(surf.mesh.points - a, axis=1) < np.linalg.norm(surf.mesh.points - b, axis=1),
        1,
        2,
    )
    lab[:5] = 0  # "other" (not skull): the voxels nearest these vertices stay 0
    mesh = surf.mesh.with_labels(lab, LabelTable.default_for([1, 2]))
    lm = labelmap_from_surface(vol, surf.mask, mesh)
    assert lm.same_grid(vol) and lm.array.dtype == np.uint8
    assert not (lm.array[~surf.mask]).any()
    k, j, i = np.nonzero(surf.mask)
    world = vol.world(np.stack([i, j, k], axis=1))
    expect = np.where(np.linalg.norm(world - a, axis=1) < np.linalg.norm(world - b, axis=1), 1, 2)
    from scipy.spatial import cKDTree

    other = cKDTree(mesh.points).query(world)[1] < 5
    assert other.any() and not other.all()
    expect[other] = 0
    assert np.array_equal(lm.array[surf.mask], expect)
    with pytest.raises(VolumeError, match="no labelled vertex"):
        labelmap_from_surface(vol, surf.mask, surf.mesh)


@pytest.mark.parametrize("seeds", [2, 5, 12])
def test_labelmap_by_blocks_is_the_per_voxel_nearest_vertex(seeds):
    """A thick shell whose surface is cut into ``seeds`` labels (and some label 0): the label
    map, mostly filled by whole blocks, equals a nearest-vertex query for every voxel."""
    from scipy.spatial import cKDTree

    from atlasseg.core.volumes import labelmap as lm_module

    g = balls([[0, 0, 0]], [1])
    c = centre_of_grid(g)
    outer, inner = balls([c], [17.0]), balls([c], [10.0])
    vol = outer.with_array(np.minimum(outer.array, -inner.array))  # a shell 7 mm thick
    surf = bone_surface(vol, threshold=0.0)
    rng = np.random.default_rng(seeds)
    centres = surf.mesh.points[rng.choice(surf.mesh.n_points, seeds, replace=False)]
    lab = cKDTree(centres).query(surf.mesh.points)[1] + 1
    lab[lab == 2] = 0  # one region is "other"
    mesh = surf.mesh.with_labels(lab, LabelTable.default_for(sorted(set(lab.tolist()) - {0})))
    got = labelmap_from_surface(vol, surf.mask, mesh).array
    k, j, i = np.nonzero(surf.mask)
    local = (mesh.points - vol.origin) @ vol.direction
    nearest = cKDTree(local).query(np.stack([i, j, k], axis=1) * vol.spacing)[1]
    expect = np.zeros_like(got)
    expect[k, j, i] = lab[nearest]
    assert np.array_equal(got, expect)
    # the blocks did label most of it (the rest went voxel by voxel)
    labs = np.asarray(mesh.labels)
    trees = (cKDTree(local), {int(v): cKDTree(local[labs == v]) for v in np.unique(labs)})
    by_block = lm_module._uniform_blocks(surf.mask, 4, np.zeros(3, dtype=int), vol.spacing, trees, labs)
    share = float((by_block[surf.mask] >= 0).mean())
    assert share > (0.4 if seeds == 2 else 0.02), share


def test_a_block_with_a_corner_nearer_another_label_is_not_one_label():
    """The block test's reach is the centre's distance plus twice the half-diagonal: vertex
    B is nearest to the block's corner voxel, yet farther from the centre than the centre's
    nearest vertex A plus one half-diagonal."""
    from scipy.spatial import cKDTree

    from atlasseg.core.mesh import LabelledMesh
    from atlasseg.core.volumes import labelmap as lm_module
    from atlasseg.core.volumes.volume import Volume

    centre, half = np.full(3, 1.5), 1.5 * np.sqrt(3.0)  # a block of 4 x 4 x 4 voxels at 1 mm
    a = centre + [0.0, 0.0, 3.0]
    b = -4.9 * np.ones(3) / np.sqrt(3.0)  # 4.9 mm from voxel (0, 0, 0); A is 4.97 mm from it
    assert np.linalg.norm(a) > 4.9 and 3.0 + half < np.linalg.norm(b - centre) < 3.0 + 2 * half
    points = np.array([a, b, [60.0, 60.0, 60.0]])
    mesh = LabelledMesh(points, np.array([[0, 1, 2]]), np.array([1, 2, 1]), LabelTable.default_for([1, 2]))
    trees = (cKDTree(points), {1: cKDTree(points[[0, 2]]), 2: cKDTree(points[[1]])})
    block = lm_module._uniform_blocks(np.ones((4, 4, 4), bool), 4, np.zeros(3, int), np.ones(3), trees, mesh.labels)
    assert block[0, 0, 0] == -1  # not all A: voxel (0, 0, 0) is B's
    vol = Volume(np.zeros((4, 4, 4), np.int16), np.ones(3), np.zeros(3))
    lm = labelmap_from_surface(vol, np.ones((4, 4, 4), bool), mesh).array
    assert lm[0, 0, 0] == 2 and lm[3, 3, 3] == 1


def test_accuracy_measure():
    truth = np.array([0, 1, 1, 2, 2, 0])
    pred = np.array([1, 1, 2, 2, 0, 0])
    m = labelmap_accuracy(pred, truth)
    assert m["accuracy"] == pytest.approx(2 / 3) and m["overlap"] == pytest.approx(2 * 3 / 8)


@pytest.mark.slow
def test_segment_scan_writes_an_accurate_slicer_labelmap_on_the_scan_grid(ct_files, tmp_path):
    slicerio = pytest.importorskip("slicerio")
    ct, path = ct_files
    out, lm, rep = tmp_path / "ct.vtp", tmp_path / "ct.seg.nrrd", tmp_path / "ct.json"
    proc = run("segment", "default", path, "-o", out, "--labelmap", lm, "--report", rep, "-q")
    assert proc.returncode == 0, proc.stderr
    seg = slicerio.read_segmentation(str(lm))
    assert np.allclose(seg["ijkToLPS"], read_volume(path).ijk_to_lps)  # exactly the input grid
    assert seg["voxels"].shape == ct.volume.size
    pred = seg["voxels"].transpose(2, 1, 0)
    score = labelmap_accuracy(pred, ct.truth.array)
    assert score["accuracy"] >= 0.95, score
    assert score["overlap"] >= 0.8, score
    atlas_names = {lab.id: lab.name for lab in ct.table}
    names = {s["labelValue"]: s["name"] for s in seg["segments"]}
    assert len(names) >= 20 and all(atlas_names[v] == n for v, n in names.items())
    # the surface is in the scan's LPS mm: it lies on the true (rotated) skull
    from scipy.spatial import cKDTree

    mesh = read_mesh(out)
    d, _ = cKDTree(ct.skull.points).query(mesh.points)
    assert np.median(d) < 0.75 * 2.0  # within a fraction of a voxel (300 HU is below the mid-value)
    report = json.loads(rep.read_text())
    assert report["scan"]["labelmap"] == str(lm) and report["scan"]["threshold"] == 300
    assert report["scan"]["units"] == "HU" and report["scan"]["size"] == list(ct.volume.size)


@pytest.mark.slow
def test_atlas_from_labelmap_cli(ct_files, tmp_path):
    ct, _ = ct_files
    seg = tmp_path / "truth.seg.nrrd"
    write_labelmap(ct.truth, ct.table, seg)
    atlas_path = tmp_path / "atlas.vtp"
    proc = run("atlas-from-labelmap", seg, "-o", atlas_path, "--target-points", "20000", "-q")
    assert proc.returncode == 0, proc.stderr
    atlas = read_mesh(atlas_path, require_labels=True)
    assert 15000 <= atlas.n_points <= 21000
    assert {lab.name for lab in atlas.table} <= {lab.name for lab in ct.table}
    assert len(atlas.table) >= 20 and atlas.labelled_fraction == 1.0
    from scipy.spatial import cKDTree

    d, nn = cKDTree(ct.skull.points).query(atlas.points)
    assert np.median(d) < 1.5
    assert (ct.skull.labels[nn] == atlas.labels).mean() > 0.85
    # a plain label volume with --names
    nii = tmp_path / "truth.nii.gz"
    write_labelmap(ct.truth, ct.table, nii)
    (tmp_path / "truth.ctbl").unlink()
    names = tmp_path / "bones.ctbl"
    write_color_table(ct.table, names)
    vol, table = read_labelmap(nii, names=names)
    mesh = atlas_from_labelmap(vol, table, target_points=8000, smooth_iterations=5)
    assert {lab.name for lab in mesh.table} <= {lab.name for lab in ct.table}


@pytest.mark.slow
def test_scan_bad_input_one_line_and_nothing_written(ct_files, tmp_path):
    _, path = ct_files
    out, lm = tmp_path / "o.vtp", tmp_path / "o.seg.nrrd"
    proc = run("segment", "default", path, "-o", out, "--labelmap", lm, "--threshold", "5000", "-q")
    assert_one_line_error(proc, "no voxel reaches the threshold 5000 HU", "values -1024 to", "try --threshold 300")
    proc = run("segment", "default", path, "-o", out, "--labelmap", lm, "--threshold", "-3000", "-q")
    assert_one_line_error(proc, "takes 100.0% of the volume")
    proc = run("segment", "default", path, "-o", out, "--labelmap", tmp_path / "o.png")
    assert_one_line_error(proc, "unknown label-map format")
    proc = run("segment", "default", "default", "-o", out, "--labelmap", lm)
    assert_one_line_error(proc, "--labelmap needs a scan")
    proc = run("segment", "default", "default", "-o", out, "--threshold", "300", "--downsample", "2")
    assert_one_line_error(proc, "--threshold, --downsample: for a scan as PATIENT")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_batch_of_a_volume_file_and_a_dicom_folder_writes_labelmaps_and_resumes(tmp_path):
    slicerio = pytest.importorskip("slicerio")
    from tests.synthetic_ct import write_dicom_series

    ct = make_synthetic_ct(spacing=4.0, seed=5)
    scans = tmp_path / "scans"
    scans.mkdir()
    sitk.WriteImage(ct.volume.to_sitk(), str(scans / "nifti_case.nii.gz"))
    write_dicom_series(ct.volume, scans / "dicom_case")
    out = tmp_path / "out"
    args = (
        "batch",
        "default",
        scans / "*",
        "-o",
        out,
        "--workers",
        "1",
        "--no-montage",
        "--no-elastic",
        "--labelmap-format",
        ".seg.nrrd",
        "-q",
    )
    proc = run(*args)
    assert proc.returncode == 0, proc.stderr
    maps = {}
    for name in ("nifti_case", "dicom_case"):
        assert (out / f"{name}.vtp").exists()
        report = json.loads((out / f"{name}.report.json").read_text())
        assert report["status"] == "ok" and report["scan"]["labelmap"].endswith(f"{name}.seg.nrrd")
        seg = slicerio.read_segmentation(str(out / f"{name}.seg.nrrd"))
        assert np.allclose(seg["ijkToLPS"], ct.volume.ijk_to_lps, atol=1e-5)
        maps[name] = seg["voxels"]
    same = (maps["nifti_case"] == maps["dicom_case"]).mean()
    assert same > 0.999  # the DICOM path gives the NIfTI path's result
    proc = run(*args, "--resume")
    assert proc.returncode == 0 and "2 skipped" in proc.stdout, proc.stdout + proc.stderr
    proc = run(*args[:-1], "--resume", "--threshold", "400", "-q")  # other scan options: run again
    assert proc.returncode == 0 and "2 ok" in proc.stdout, proc.stdout + proc.stderr

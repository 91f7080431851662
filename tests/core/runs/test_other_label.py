"""Label 0, the not-skull class "other", as a real entry of a segmentation result (issue 21,
item 2): the result's label table, the mesh files (.vtp/.vtk/.ply + .ctbl), the label map
(.seg.nrrd, .nii.gz + .ctbl), the per-label STLs, the report and DICOM SEG (voxels 0 there);
an atlas's table keeps no entry 0 and an atlas without labels is still refused."""

from __future__ import annotations

import numpy as np
import pytest

from atlasseg.core.errors import MeshValidationError, MissingLabelsError
from atlasseg.core.io import color_table_text, read_color_table, read_mesh, write_color_table, write_mesh
from atlasseg.core.mesh import OTHER_COLOR, OTHER_NAME, Label, LabelledMesh, LabelTable
from atlasseg.core.runs.outputs import part_file_names, write_label_parts, write_scan_labelmap
from atlasseg.core.volumes.labelmap_files import seg_nrrd_other_voxels
from atlasseg.core.volumes.reading import read_labelmap
from atlasseg.core.volumes.surface import bone_surface
from tests.synthetic_ct import balls, centre_of_grid

BONES = LabelTable.from_arrays([1, 2], ["left parietal bone", "frontal bone"], [(200, 40, 40), (40, 200, 40)])


@pytest.fixture(scope="module")
def scan_result():
    """(volume, bone surface, result mesh): three balls on the oblique test grid, the first two
    bones 1 and 2, the third (an object: a holder) label 0, "other"."""
    g = balls([[0, 0, 0]], [1])
    c = centre_of_grid(g)
    centres = [c - 12 * g.direction[:, 0], c + 12 * g.direction[:, 0], c + 14 * g.direction[:, 1]]
    vol = balls(centres, [6.0, 6.0, 4.0])
    surf = bone_surface(vol, threshold=0.0)
    d = np.stack([np.linalg.norm(surf.mesh.points - x, axis=1) for x in centres], axis=1)
    labels = np.array([1, 2, 0])[np.argmin(d, axis=1)].astype(np.int32)
    mesh = surf.mesh.with_labels(labels, BONES.with_other())
    assert 0 < np.count_nonzero(labels == 0) < len(labels) // 2
    return vol, surf, mesh


def test_entry_zero_is_kept_apart_from_the_bones():
    table = BONES.with_other()
    assert table.other == Label(0, OTHER_NAME, OTHER_COLOR)
    assert 0 in table and table.get(0).name == "other" and table.name_of(0) == "other"
    assert [lab.id for lab in table.entries] == [0, 1, 2]
    assert list(table.ids) == [1, 2] and len(table) == 2 and [lab.id for lab in table] == [1, 2]
    # edits keep it; a table built with id 0 among its labels puts it apart
    assert table.with_label(Label(3, "vomer", (1, 2, 3))).other == table.other
    assert table.without(2).other == table.other and table.completed_for([7], warn=False).other == table.other
    assert table.without(0) == BONES == table.without_other()
    assert LabelTable.from_arrays([0, 1, 2], ["other", *BONES.names], [OTHER_COLOR, *BONES.colors]) == table
    with pytest.raises(MeshValidationError, match="duplicate"):
        LabelTable((Label(0, "other", OTHER_COLOR),), Label(0, "x", (0, 0, 0)))
    with pytest.raises(MeshValidationError, match="id 0"):
        LabelTable((), Label(4, "x", (0, 0, 0)))
    # its colour is the colour of label 0
    assert tuple(table.colors_of(np.array([0, 1]))[0]) == OTHER_COLOR
    recoloured = table.with_other(Label(0, "other", (9, 9, 9)))
    assert tuple(recoloured.colors_of(np.array([0]))[0]) == (9, 9, 9)


def test_color_table_writes_and_reads_zero_other(tmp_path):
    text = color_table_text(BONES.with_other())
    assert "0 other 200 200 200 255" in text.splitlines() and "Background" not in text
    assert "0 Background 0 0 0 0" in color_table_text(BONES).splitlines()  # an atlas's table
    back = read_color_table(write_color_table(BONES.with_other(), tmp_path / "r.ctbl"))
    assert back == BONES.with_other() and list(back.ids) == [1, 2]
    assert read_color_table(write_color_table(BONES, tmp_path / "a.ctbl")).other is None
    # Slicer's background line is still skipped; "other" in any case is entry 0, never a bone
    (tmp_path / "s.ctbl").write_text("0 Background 0 0 0 0\n1 frontal 1 2 3 255\n", encoding="utf-8")
    assert read_color_table(tmp_path / "s.ctbl").other is None
    (tmp_path / "o.ctbl").write_text("0 Other 5 6 7 0\n1 frontal 1 2 3 255\n", encoding="utf-8")
    t = read_color_table(tmp_path / "o.ctbl")
    assert t.other == Label(0, "Other", (5, 6, 7)) and list(t.ids) == [1]


@pytest.mark.parametrize("suffix", [".vtp", ".vtk", ".ply"])
def test_result_mesh_round_trips_entry_zero_with_its_count(scan_result, tmp_path, suffix):
    _, _, mesh = scan_result
    path = write_mesh(mesh, tmp_path / f"result{suffix}", color_table=True)
    side = read_color_table(path.with_suffix(".ctbl"))
    assert side.other is not None and side.other.name == "other"
    back = read_mesh(path)
    assert back.table == mesh.table and back.table.get(0).name == "other"
    assert back.label_counts()[0] == int(np.count_nonzero(mesh.labels == 0))
    assert list(back.table.ids) == [1, 2]  # not a bone


def test_result_labelmap_keeps_zero_other_with_its_count(scan_result, tmp_path):
    vol, surf, mesh = scan_result
    seg, nii = tmp_path / "r.seg.nrrd", tmp_path / "r.nii.gz"
    n = write_scan_labelmap((vol, surf), mesh, seg)
    write_scan_labelmap((vol, surf), mesh, nii)
    lm, table = read_labelmap(seg)
    assert table.other is not None and table.other.name == "other" and table.other.color == OTHER_COLOR
    assert list(table.ids) == [1, 2]
    # the other voxels stay 0: the count is the bone voxels that are 0 in the map
    assert n > 0 and n == int(np.count_nonzero(surf.mask & (lm.array == 0)))
    assert seg_nrrd_other_voxels(seg) == n
    slicerio = pytest.importorskip("slicerio")
    names = [s["name"] for s in slicerio.read_segmentation(str(seg), skip_voxels=True)["segments"]]
    assert names == BONES.names  # no segment of label value 0 (it would be the whole background)
    lm2, table2 = read_labelmap(nii)
    assert np.array_equal(lm2.array, lm.array) and table2 == table
    line = [x for x in (tmp_path / "r.ctbl").read_text().splitlines() if x.startswith("0 ")]
    assert line == ["0 other 200 200 200 0"]  # transparent: 0 is the background too


def test_labelmap_of_an_atlas_table_has_no_entry_zero(scan_result, tmp_path):
    vol, surf, mesh = scan_result
    seg = tmp_path / "a.seg.nrrd"
    write_scan_labelmap((vol, surf), mesh.with_labels(mesh.labels, BONES), seg)
    assert read_labelmap(seg)[1].other is None and seg_nrrd_other_voxels(seg) is None


def test_label_parts_write_other_for_a_result_only(scan_result, tmp_path):
    _, _, mesh = scan_result
    parts = write_label_parts(mesh, tmp_path / "r")
    assert sorted(p.name for p in parts.values()) == [
        "00_other.stl",
        "01_left_parietal_bone.stl",
        "02_frontal_bone.stl",
    ]
    assert {p.name for p in parts.values()} <= set(part_file_names([mesh]))
    atlas_parts = write_label_parts(mesh.with_labels(mesh.labels, BONES), tmp_path / "a")
    assert sorted(atlas_parts) == [1, 2]  # an atlas's unpainted faces are no part
    assert "00_other.stl" in part_file_names([mesh.with_labels(mesh.labels, BONES)])


def test_dicom_seg_leaves_other_as_background(scan_result):
    pytest.importorskip("highdicom")
    from atlasseg.core.volumes.dicom_seg import segment_descriptions

    _, _, mesh = scan_result
    descs = segment_descriptions([1, 2], mesh.table)
    assert [d.SegmentLabel for d in descs] == BONES.names and [d.SegmentNumber for d in descs] == [1, 2]


def test_atlas_without_labels_is_still_refused(scan_result):
    from atlasseg.core.runs.pipeline import check_inputs

    _, _, mesh = scan_result
    no_array = LabelledMesh(mesh.points, mesh.faces)
    all_other = mesh.with_labels(np.zeros(mesh.n_points, dtype=np.int32), LabelTable().with_other())
    for atlas in (no_array, all_other):
        with pytest.raises(MissingLabelsError):
            check_inputs(atlas, mesh)


@pytest.mark.slow
def test_segment_of_a_ct_with_a_holder_writes_other_everywhere(tmp_path):
    """End to end: ``segment`` of the synthetic CT with a head holder writes the result as
    .vtp + .ctbl + .seg.nrrd + per-label STLs; read back, each has entry 0 "other" with the
    report's count."""
    import json

    sitk = pytest.importorskip("SimpleITK")
    from tests.helpers import run_cli
    from tests.synthetic_ct import add_clutter, make_synthetic_ct

    ct = add_clutter(make_synthetic_ct(spacing=2.5), ("holder",))  # at 3 mm the bars fall below the kept size
    scan = tmp_path / "ct.nii.gz"
    sitk.WriteImage(ct.volume.to_sitk(), str(scan))
    out, seg, rep, parts = tmp_path / "r.vtp", tmp_path / "r.seg.nrrd", tmp_path / "r.json", tmp_path / "parts"
    args = ("segment", "default", scan, "-o", out, "--labelmap", seg, "--report", rep, "--per-label-stl", parts)
    proc = run_cli(*args, "-q", timeout=600)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(rep.read_text())
    n_other = report["other"]["vertices"]
    assert n_other > 0 and report["other"]["name"] == "other"
    assert {"id": 0, "name": "other", "vertices": n_other} in report["labels"]
    mesh = read_mesh(out)
    assert mesh.table.get(0).name == "other" and mesh.label_counts()[0] == n_other
    assert 0 not in mesh.table.ids and read_color_table(out.with_suffix(".ctbl")).other.name == "other"
    lm, table = read_labelmap(seg)
    assert table.other.name == "other" and 0 not in table.ids
    n_vox = seg_nrrd_other_voxels(seg)
    assert n_vox > 0 and np.mean(lm.array[ct.clutter] == 0) >= 0.95
    assert (parts / "00_other.stl").exists()

"""Review computations and the export of a (corrected) result."""

from __future__ import annotations

import csv
import io
import json

import numpy as np
import pytest

from atlasseg.app.model import export, review
from atlasseg.core.errors import MeshWriteError
from atlasseg.core.io import read_mesh


def test_ramp_and_scalar_colours_follow_the_map():
    lut = review.ramp("viridis", 9)
    np.testing.assert_array_equal(lut, review.VIRIDIS.astype(np.uint8))
    rgba = review.scalar_rgba(np.array([0.0, 1.0, np.nan, 5.0]), 0.0, 1.0)
    assert tuple(rgba[0, :3]) == tuple(review.VIRIDIS[0]) and tuple(rgba[1, :3]) == tuple(review.VIRIDIS[-1])
    assert tuple(rgba[2]) == tuple(rgba[0])  # NaN shows as the low end
    assert tuple(rgba[3]) == tuple(rgba[1])  # clipped
    assert (rgba[:, 3] == 255).all()


def test_uncertain_mask_and_text():
    conf = np.array([0.1, 0.5, 0.49, 0.9])
    np.testing.assert_array_equal(review.uncertain_mask(conf, 0.5), [True, False, True, False])
    assert review.uncertain_text(conf, 0.5) == "2 vertices (50.0%) with confidence < 0.50"


def test_highlight_dims_the_rest(grid_mesh):
    base = review.label_rgba(grid_mesh)
    assert tuple(base[0, :3]) == (200, 30, 30)
    mask = np.zeros(grid_mesh.n_points, dtype=bool)
    mask[5] = True
    out = review.highlight_rgba(base, mask)
    assert tuple(out[5, :3]) == review.HIGHLIGHT
    assert tuple(out[0, :3]) == (128, 69, 72)  # 0.35 * (200, 30, 30) + 0.65 * DIM (90, 90, 95)


def test_label_rows_count_vertices_and_area(grid_mesh):
    labels = grid_mesh.labels.copy()
    labels[:3] = 0
    rows = review.label_rows(grid_mesh, labels)
    assert [(r.id, r.name, r.vertices) for r in rows] == [
        (0, "unlabelled", 3),
        (1, "left", 33),
        (2, "right", 45),
    ]
    assert sum(r.area for r in rows) == pytest.approx(64.0)


def test_focus_bounds_pads_the_masked_points(grid_mesh):
    mask = grid_mesh.labels == 1
    lo_x, hi_x, lo_y, hi_y, _lo_z, _hi_z = review.focus_bounds(grid_mesh.points, mask, pad=0.0)
    assert (lo_x, hi_x) == pytest.approx((0.0, 3.0), abs=1e-5) and (lo_y, hi_y) == pytest.approx((0.0, 8.0), abs=1e-5)
    assert review.focus_bounds(grid_mesh.points, np.zeros(grid_mesh.n_points, bool)) is None


def test_compare_finds_the_wrong_vertices(grid_mesh):
    result = grid_mesh.with_labels(np.where(np.arange(grid_mesh.n_points) < 9, 2, grid_mesh.labels))
    ev = review.compare(result, grid_mesh)
    assert ev.n_wrong == 9 and np.flatnonzero(ev.wrong).tolist() == list(range(9))
    assert ev.dice[1] == pytest.approx(2 * 27 / (27 + 36))


def test_face_labels_take_the_majority_of_the_corners():
    faces = np.array([[0, 1, 2], [1, 2, 3], [3, 4, 5]])
    labels = np.array([1, 2, 2, 3, 3, 4])
    np.testing.assert_array_equal(export.face_labels(faces, labels), [2, 2, 3])


def test_label_stls_tile_the_surface(grid_mesh, tmp_path):
    paths = export.export_label_stls(grid_mesh, tmp_path, prefix="case_")
    assert sorted(p.name for p in paths.values()) == ["case_01_left.stl", "case_02_right.stl"]
    parts = {lid: read_mesh(p) for lid, p in paths.items()}
    assert sum(m.n_faces for m in parts.values()) == grid_mesh.n_faces


def test_label_stls_need_a_directory(grid_mesh, tmp_path):
    with pytest.raises(MeshWriteError, match="not a directory"):
        export.export_label_stls(grid_mesh, tmp_path / "missing")


def test_save_result_writes_mesh_and_colour_table(grid_mesh, tmp_path):
    out = export.save_result(grid_mesh, tmp_path / "r.vtp")
    assert out == [tmp_path / "r.vtp", tmp_path / "r.ctbl"]
    np.testing.assert_array_equal(read_mesh(out[0]).labels, grid_mesh.labels)
    with pytest.raises(MeshWriteError, match=r"\.vtp, \.ply or \.vtk"):
        export.save_result(grid_mesh, tmp_path / "r.stl")


def test_reports_in_json_and_csv(grid_mesh, tmp_path):
    truth = grid_mesh
    result = grid_mesh.with_labels(np.where(np.arange(grid_mesh.n_points) < 9, 2, grid_mesh.labels))
    ev = review.compare(result, truth)
    rep = json.loads(
        export.write_report(tmp_path / "r.json", result, {"atlasseg_report": 1, "x": 1}, ev, note="n").read_text(
            encoding="utf-8"
        )
    )
    assert rep["x"] == 1 and rep["note"] == "n" and rep["unlabelled_vertices"] == 0
    assert [(d["id"], d["vertices"]) for d in rep["labels"]] == [(1, 27), (2, 54)]
    assert rep["evaluation"]["n_wrong"] == 9
    rows = list(
        csv.reader(
            io.StringIO(export.write_report(tmp_path / "r.csv", result, evaluation=ev).read_text(encoding="utf-8"))
        )
    )
    assert rows[0] == ["id", "name", "vertices", "area", "dice"]
    assert rows[1][:3] == ["1", "left", "27"] and float(rows[1][4]) == pytest.approx(ev.dice[1], abs=1e-6)
    with pytest.raises(MeshWriteError, match=r"json or .csv"):
        export.write_report(tmp_path / "r.txt", result)

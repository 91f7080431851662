"""core.mesh (labels, tables, the labelled mesh) and core.graph (the vertex graph)."""

from __future__ import annotations

import numpy as np
import pytest

from atlasseg.core.errors import MeshValidationError
from atlasseg.core.graph import adjacency, components, edges, label_areas, vertex_areas
from atlasseg.core.mesh import UNLABELLED, Label, LabelledMesh, LabelTable, palette_color

# two triangles sharing an edge (a unit square in z=0) plus a separate triangle
PTS = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [5, 5, 5], [6, 5, 5], [5, 6, 5]], dtype=float)
FACES = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6]])


def _table() -> LabelTable:
    return LabelTable((Label(1, "frontal bone", (10, 20, 30)), Label(4, "mandible", (1, 2, 3))))


# ---------------------------------------------------------------------------------------
# Label and LabelTable
# ---------------------------------------------------------------------------------------
def test_label_validates_and_normalises():
    lab = Label(np.int64(3), "vomer", (np.uint8(1), 2.0, 3))
    assert lab.id == 3 and type(lab.id) is int and lab.color == (1, 2, 3)
    for bad in (dict(id=-1), dict(id=2**31), dict(color=(1, 2)), dict(color=(0, 0, 256))):
        kwargs = dict(id=1, name="x", color=(0, 0, 0)) | bad
        with pytest.raises(MeshValidationError):
            Label(**kwargs)


def test_table_queries():
    table = _table()
    assert len(table) == 2
    assert table.ids.dtype == np.int32 and list(table.ids) == [1, 4]
    assert table.names == ["frontal bone", "mandible"]
    assert table.colors.dtype == np.uint8 and table.colors.shape == (2, 3)
    assert 4 in table and 2 not in table and np.int32(1) in table
    assert table.get(4).name == "mandible" and table.get(2) is None
    assert table.name_of(UNLABELLED) == "other"  # the not-skull class
    assert table.name_of(9) == "label 9"
    assert table.next_id() == 5
    assert LabelTable().next_id() == 1
    lut = table.color_lut()
    assert lut.shape == (5, 3)
    assert tuple(lut[4]) == (1, 2, 3) and tuple(lut[0]) == (200, 200, 200)


def test_table_rejects_duplicate_ids():
    with pytest.raises(MeshValidationError, match="duplicate"):
        LabelTable((Label(1, "a", (0, 0, 0)), Label(1, "b", (0, 0, 0))))


def test_table_from_arrays():
    table = LabelTable.from_arrays([2, 5], ["a", "b"], [[1, 2, 3], [4, 5, 6]])
    assert table.get(5).color == (4, 5, 6)
    assert LabelTable.from_arrays([2], ["a"]).get(2).color == palette_color(2)
    with pytest.raises(MeshValidationError):
        LabelTable.from_arrays([1, 2], ["a"])
    with pytest.raises(MeshValidationError):
        LabelTable.from_arrays([1, 2], ["a", "b"], [[0, 0, 0]])


def test_table_edits_return_new_tables():
    table = _table()
    renamed = table.with_label(Label(1, "os frontale", (9, 9, 9)))
    assert renamed.names == ["os frontale", "mandible"]  # replaced in place, order kept
    assert table.names == ["frontal bone", "mandible"]
    added = table.with_label(Label(2, "vomer", (0, 0, 0)))
    assert list(added.ids) == [1, 4, 2]
    assert list(added.without(4).ids) == [1, 2]


def test_default_table_and_completion():
    assert LabelTable.default_for([0, 3, 3, 1]).names == ["label 1", "label 3"]
    table = _table()
    assert table.completed_for([0, 1, 4], warn=True) is table  # nothing missing: no warning
    with pytest.warns(UserWarning, match=r"\[2, 7\]"):
        done = table.completed_for([1, 2, 7, 0])
    assert list(done.ids) == [1, 4, 2, 7]
    assert done.name_of(7) == "label 7"


def test_palette_is_deterministic_and_distinct():
    colors = [palette_color(i) for i in range(1, 40)]
    assert colors == [palette_color(i) for i in range(1, 40)]
    assert len(set(colors)) == len(colors)
    assert all(0 <= c <= 255 for col in colors for c in col)


# ---------------------------------------------------------------------------------------
# LabelledMesh
# ---------------------------------------------------------------------------------------
def test_mesh_dtypes_and_defaults():
    mesh = LabelledMesh(PTS.astype(np.float32), FACES.astype(np.int32))
    assert mesh.points.dtype == np.float64 and mesh.points.flags.c_contiguous
    assert mesh.faces.dtype == np.int64
    assert mesh.labels.dtype == np.int32 and not mesh.labels.any()
    assert not mesh.has_labels  # no labels were given
    assert mesh.n_points == 7 and mesh.n_faces == 3
    assert mesh.labelled_fraction == 0.0
    assert "n_points=7" in repr(mesh)


def test_mesh_labels_and_counts():
    labels = np.array([1, 1, 1, 4, 0, 0, 4])
    mesh = LabelledMesh(PTS, FACES, labels, _table())
    assert mesh.has_labels
    assert mesh.labels.dtype == np.int32
    assert mesh.label_counts() == {0: 2, 1: 3, 4: 2}
    assert mesh.labelled_fraction == pytest.approx(5 / 7)
    # integral float labels (ASCII PLY) are accepted
    assert LabelledMesh(PTS, FACES, labels.astype(float), _table()).labels.tolist() == labels.tolist()


def test_mesh_adds_unknown_label_ids_with_a_warning():
    with pytest.warns(UserWarning, match=r"label ids \[9\]"):
        mesh = LabelledMesh(PTS, FACES, np.array([1, 1, 9, 9, 0, 0, 0]), _table())
    assert list(mesh.table.ids) == [1, 4, 9]


def test_mesh_drops_degenerate_faces():
    faces = np.vstack([FACES, [[1, 1, 2]]])
    assert LabelledMesh(PTS, faces).n_faces == 3
    with pytest.raises(MeshValidationError, match="degenerate"):
        LabelledMesh(PTS, [[0, 0, 1], [2, 3, 3]])


@pytest.mark.parametrize(
    "points, faces, labels, match",
    [
        (PTS[:, :2], FACES, None, r"points must be an \(n, 3\) array"),
        (np.zeros((0, 3)), FACES, None, "no points"),
        (
            np.where(np.arange(21).reshape(7, 3) == 4, np.nan, PTS),
            FACES,
            None,
            "NaN or infinite.*index 1",
        ),
        (np.where(np.arange(21).reshape(7, 3) == 20, np.inf, PTS), FACES, None, "NaN or infinite"),
        (PTS, np.zeros((0, 3), dtype=int), None, "no faces"),
        (PTS, FACES[:, :2], None, "triangles"),
        (PTS, FACES.astype(float), None, "integers"),
        (PTS, FACES + 5, None, "out of range"),
        (PTS, FACES - 1, None, "out of range"),
        (PTS, FACES, np.zeros(6), "one value per vertex"),
        (PTS, FACES, np.full(7, 1.5), "integers"),
        (PTS, FACES, np.full(7, -1), ">= 0"),
        (PTS, FACES, np.full(7, 2**31), "int32"),
    ],
)
def test_mesh_validation(points, faces, labels, match):
    with pytest.raises(MeshValidationError, match=match):
        LabelledMesh(points, faces, labels)


def test_mesh_validation_errors_are_value_errors():
    with pytest.raises(ValueError):
        LabelledMesh(PTS, FACES + 100)


def test_point_data_is_checked_and_kept():
    conf = np.linspace(0, 1, 7)
    mesh = LabelledMesh(PTS, FACES, None, point_data={"confidence": conf})
    np.testing.assert_array_equal(mesh.point_data["confidence"], conf)
    with pytest.raises(MeshValidationError, match="confidence"):
        LabelledMesh(PTS, FACES, None, point_data={"confidence": conf[:3]})


def test_with_labels_and_with_points_share_geometry():
    mesh = LabelledMesh(PTS, FACES, np.ones(7, dtype=int), _table(), {"distance": np.zeros(7)})
    relabelled = mesh.with_labels(np.full(7, 4), confidence=np.ones(7))
    assert relabelled.has_labels
    assert relabelled.points is mesh.points or np.shares_memory(relabelled.points, mesh.points)
    assert set(relabelled.point_data) == {"distance", "confidence"}
    assert mesh.labels.tolist() == [1] * 7  # the original is unchanged
    moved = mesh.with_points(PTS + 1)
    np.testing.assert_array_equal(moved.points, PTS + 1)
    np.testing.assert_array_equal(moved.labels, mesh.labels)
    assert moved.table is mesh.table
    plain = LabelledMesh(PTS, FACES)
    assert not plain.with_points(PTS * 2).has_labels


def test_bounds_and_diagonal():
    mesh = LabelledMesh(PTS, FACES)
    lo, hi = mesh.bounds()
    np.testing.assert_array_equal(lo, [0, 0, 0])
    np.testing.assert_array_equal(hi, [6, 6, 5])
    assert mesh.diagonal() == pytest.approx(np.sqrt(36 + 36 + 25))


def test_to_pyvista_keeps_arrays_and_precision(rng):
    pts = PTS + rng.normal(scale=1e-9, size=PTS.shape)  # not representable in float32
    mesh = LabelledMesh(pts, FACES, np.array([1, 1, 1, 4, 0, 0, 4]), _table(), {"distance": np.arange(7.0)})
    poly = mesh.to_pyvista()
    np.testing.assert_array_equal(np.asarray(poly.points), pts)
    np.testing.assert_array_equal(poly.point_data["label"], mesh.labels)
    np.testing.assert_array_equal(poly.point_data["distance"], np.arange(7.0))
    np.testing.assert_array_equal(poly.faces.reshape(-1, 4)[:, 1:], FACES)
    # float32-exact points are stored as float32
    assert LabelledMesh(PTS, FACES).to_pyvista().points.dtype == np.float32


# ---------------------------------------------------------------------------------------
# graph
# ---------------------------------------------------------------------------------------
def test_edges_unique_and_sorted():
    e = edges(FACES)
    assert e.dtype == np.int64
    assert (e[:, 0] < e[:, 1]).all()
    assert {tuple(x) for x in e} == {(0, 1), (1, 2), (0, 2), (2, 3), (0, 3), (4, 5), (5, 6), (4, 6)}
    assert len(e) == 8


def test_edges_of_no_faces():
    assert edges(np.zeros((0, 3), dtype=np.int64)).shape == (0, 2)


def test_adjacency_symmetric_with_lengths():
    a = adjacency(FACES, 8)  # one isolated vertex (7)
    assert a.shape == (8, 8)
    assert (a != a.T).nnz == 0
    assert a[0, 2] == 1.0 and a[1, 3] == 0
    assert a[7].nnz == 0
    w = adjacency(FACES, 7, PTS)
    assert w[0, 2] == pytest.approx(np.sqrt(2))
    assert w[4, 5] == pytest.approx(1.0)
    # coincident vertices keep their edge
    pts = PTS.copy()
    pts[1] = pts[0]
    assert adjacency(FACES, 7, pts)[0, 1] > 0


def test_components_counts_isolated_vertices():
    count, comp = components(FACES, 8)
    assert count == 3
    assert comp.dtype == np.int32
    assert comp[0] == comp[1] == comp[2] == comp[3]
    assert comp[4] == comp[5] == comp[6] != comp[0]
    assert comp[7] not in (comp[0], comp[4])


def test_vertex_and_label_areas():
    va = vertex_areas(PTS, FACES)
    total = 1.0 + 0.5  # the square + the right triangle
    assert va.sum() == pytest.approx(total)
    assert va[0] == pytest.approx((0.5 + 0.5) / 3)
    assert va[1] == pytest.approx(0.5 / 3)
    areas = label_areas(PTS, FACES, np.array([1, 1, 1, 1, 2, 2, 0]))
    assert areas[1] == pytest.approx(1.0)
    assert areas[2] == pytest.approx(2 * 0.5 / 3)
    assert areas[0] == pytest.approx(0.5 / 3)
    assert sum(areas.values()) == pytest.approx(total)


def test_graph_on_a_real_closed_part(bones_dir):
    from atlasseg.core.io import read_mesh

    mesh = read_mesh(bones_dir / "FMA53647.stl")
    e = edges(mesh.faces)
    # a closed triangle surface: every edge is shared by exactly two faces, and E = 3F/2
    assert len(e) * 2 == mesh.n_faces * 3
    count, _ = components(mesh.faces, mesh.n_points)
    assert count >= 1
    assert vertex_areas(mesh.points, mesh.faces).min() > 0


def test_graph_of_no_faces_is_all_isolated():
    none = np.zeros((0, 3), dtype=np.int64)
    assert adjacency(none, 4).nnz == 0
    count, comp = components(none, 4)
    assert count == 4 and sorted(comp.tolist()) == [0, 1, 2, 3]


def test_components_equal_those_of_the_full_adjacency(bundled_atlas, rng):
    """components() builds two edges per face; the numbering equals the full graph's."""
    from scipy.sparse.csgraph import connected_components

    from atlasseg.core.graph import component_sizes

    faces = bundled_atlas.faces[rng.permutation(bundled_atlas.n_faces)[: bundled_atlas.n_faces // 3]]
    n = bundled_atlas.n_points
    count, comp = components(faces, n)
    ref_count, ref = connected_components(adjacency(faces, n), directed=False)
    assert count == ref_count > 100  # a third of the faces: many pieces and isolated vertices
    np.testing.assert_array_equal(comp, ref)
    sizes = component_sizes(faces, n)
    assert sizes.sum() == np.bincount(ref).astype(np.int64) @ np.bincount(ref)


# ---------------------------------------------------------------------------------------
# names are data; unused vertices
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["a\x00b", "bell\x07", "tab\tname", "line\nbreak", "\x85next", "x" * 257])
def test_check_name_refuses_control_characters_and_long_names(name):
    from atlasseg.core.mesh import check_name, name_problem

    assert name_problem(name) is not None
    with pytest.raises(MeshValidationError, match=r"^t.ctbl:3: "):
        check_name(name, "t.ctbl:3")


@pytest.mark.parametrize("name", ["os zygomaticum (Jochbein)", "Unterkiefer – Kieferköpfchen", "x" * 256, ""])
def test_check_name_accepts_ordinary_names(name):
    from atlasseg.core.mesh import check_name

    assert check_name(name, "here") == name


def _doubled(mesh: LabelledMesh, rng) -> tuple[LabelledMesh, np.ndarray]:
    """``mesh`` with an unused duplicate of every vertex, shuffled in: the issue's case."""
    n = mesh.n_points
    order = rng.permutation(2 * n)  # position of old vertex i (and of its twin n + i)
    pts = np.empty((2 * n, 3))
    pts[order] = np.vstack([mesh.points, mesh.points])
    labels = np.empty(2 * n, dtype=np.int32)
    labels[order] = np.concatenate([mesh.labels, np.zeros(n, dtype=np.int32)])
    return LabelledMesh(pts, order[mesh.faces], labels, mesh.table), order


def test_used_vertices_and_without_unused_drop_only_unreferenced_vertices(rng):
    from atlasseg.core.mesh import used_vertices, without_unused

    pts = rng.normal(size=(8, 3))
    faces = np.array([[0, 2, 3], [3, 2, 6]])
    np.testing.assert_array_equal(used_vertices(faces, 8), [0, 2, 3, 6])
    mesh = LabelledMesh(
        pts,
        faces,
        np.arange(8, dtype=np.int32) % 3,
        LabelTable.default_for([1, 2]),
        point_data={"d": np.arange(8.0)},
    )
    compact, kept = without_unused(mesh)
    np.testing.assert_array_equal(kept, [0, 2, 3, 6])
    np.testing.assert_array_equal(compact.points, pts[kept])
    np.testing.assert_array_equal(compact.points[compact.faces], pts[faces])
    np.testing.assert_array_equal(compact.labels, mesh.labels[kept])
    np.testing.assert_array_equal(compact.point_data["d"], kept.astype(float))
    full = LabelledMesh(pts[:4], [[0, 1, 2], [1, 2, 3]])
    assert without_unused(full)[0] is full


def test_every_vertex_with_an_unused_duplicate_keeps_its_bones(rng):
    """The duplicates carry no surface: matching sees the clean mesh, and the labels come back
    in the input's vertex order, each twin with the label of its used vertex."""
    from atlasseg.core.mesh import labels_for_all, without_unused

    pts = rng.normal(size=(40, 3))
    faces = np.array([[i, (i + 1) % 40, (i + 7) % 40] for i in range(40)])
    labels = (np.arange(40) // 7 + 1).astype(np.int32)
    clean = LabelledMesh(pts, faces, labels, LabelTable.default_for(labels))
    doubled, order = _doubled(clean, rng)
    compact, kept = without_unused(doubled)
    assert compact.n_points == clean.n_points
    np.testing.assert_array_equal(compact.points[compact.faces], clean.points[clean.faces])
    back = labels_for_all(compact.labels, kept, doubled.points)
    assert back.shape == (80,) and back.dtype == np.int32
    np.testing.assert_array_equal(back[order[:40]], clean.labels)
    np.testing.assert_array_equal(back[order[40:]], clean.labels)  # the twins
    with pytest.raises(MeshValidationError, match="labels for"):
        labels_for_all(compact.labels[:-1], kept, doubled.points)


def test_restore_unused_puts_a_result_back_on_the_input_vertices(rng):
    from atlasseg.core.mesh import restore_unused, without_unused

    pts = rng.normal(size=(30, 3))
    faces = np.array([[i, (i + 1) % 30, (i + 5) % 30] for i in range(30)])
    labels = (np.arange(30) % 4 + 1).astype(np.int32)
    clean = LabelledMesh(pts, faces, labels, LabelTable.default_for(labels))
    doubled, order = _doubled(clean, rng)
    compact, kept = without_unused(doubled)
    result = compact.with_labels(compact.labels, confidence=np.linspace(0, 1, compact.n_points))
    back = restore_unused(doubled, result, kept)
    assert back.n_points == doubled.n_points and back.n_faces == doubled.n_faces
    np.testing.assert_array_equal(back.points, doubled.points)
    np.testing.assert_array_equal(back.labels[order[30:]], back.labels[order[:30]])
    np.testing.assert_array_equal(back.point_data["confidence"][order[30:]], back.point_data["confidence"][order[:30]])
    np.testing.assert_array_equal(back.point_data["confidence"][kept], result.point_data["confidence"])
    assert restore_unused(clean, clean, np.arange(30)) is clean

"""core.parts: atlases from one surface per structure (BodyParts3D), names CSVs."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from atlasseg.core.errors import AtlassegError, MeshReadError
from atlasseg.core.labels.parts import (
    Part,
    atlas_from_parts,
    iter_atlas_from_parts,
    load_parts,
    parse_color,
    read_names_csv,
)
from atlasseg.core.progress import Progress

# four small neighbouring bones of the face (about 500 vertices each)
SMALL = ["FMA53647.stl", "FMA53648.stl", "FMA53645.stl", "FMA53646.stl"]
SMALL_NAMES = ["right nasal bone", "left nasal bone", "right lacrimal bone", "left lacrimal bone"]


@pytest.fixture(scope="module")
def small_parts(bones_dir):
    names = read_names_csv(bones_dir / "parts.csv")
    return load_parts([bones_dir / f for f in SMALL], names)


@pytest.fixture(scope="module")
def union_atlas(small_parts):
    return atlas_from_parts(small_parts, surface="union", voxel_size=1.0)


def _edge_face_counts(faces: np.ndarray) -> np.ndarray:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e.sort(axis=1)
    return np.unique(e, axis=0, return_counts=True)[1]


# ---------------------------------------------------------------------------------------
# names CSV and colours
# ---------------------------------------------------------------------------------------
def test_read_parts_csv_with_header(bones_dir):
    names = read_names_csv(bones_dir / "parts.csv")
    assert len(names) == 51
    assert names["FMA52734.stl"] == ("frontal bone", None)
    assert names["FMA53647.stl"] == ("right nasal bone", None)


def test_read_headerless_csv_with_hex_colours(tmp_path):
    path = tmp_path / "names.csv"
    path.write_text(
        "# my bones\n"
        "parts/FMA53647.stl,nose,#ff8000\n"
        "FMA53648.stl, nose ,#00FF10\n"
        "FMA53645.stl,tear bone\n"
        "FMA53646.stl,tear bone,\n"
    )
    names = read_names_csv(path)
    assert names == {
        "FMA53647.stl": ("nose", (255, 128, 0)),  # keyed by base name
        "FMA53648.stl": ("nose", (0, 255, 16)),
        "FMA53645.stl": ("tear bone", None),
        "FMA53646.stl": ("tear bone", None),
    }


def test_read_csv_with_colour_column_and_byte_order_mark(tmp_path):
    path = tmp_path / "names.csv"
    path.write_bytes("\ufefffile,name,colour\nA.stl,Jochbein (rechts),10 20 30\n".encode("utf-8"))
    assert read_names_csv(path) == {"A.stl": ("Jochbein (rechts)", (10, 20, 30))}


@pytest.mark.parametrize(
    "text, match",
    [
        ("", "empty"),
        ("# only a comment\n", "empty"),
        ("A.stl,bone,#zzzzzz\n", r"names.csv:1: .*colour"),
        ("file,name,colour\nA.stl,bone,300 0 0\n", r"names.csv:2: .*colour"),
        ("A.stl\n", "names.csv:1: expected file,name"),
    ],
)
def test_bad_names_csv(tmp_path, text, match):
    path = tmp_path / "names.csv"
    path.write_text(text)
    with pytest.raises(MeshReadError, match=match):
        read_names_csv(path)


def test_missing_names_csv(tmp_path):
    with pytest.raises(MeshReadError, match="no such file"):
        read_names_csv(tmp_path / "nope.csv")


@pytest.mark.parametrize(
    "text, rgb",
    [
        ("#0a0B0c", (10, 11, 12)),
        ("1 2 3", (1, 2, 3)),
        ("1;2;3", (1, 2, 3)),
        ("1,2,3", (1, 2, 3)),
        ("  ", None),
        ("", None),
    ],
)
def test_parse_color(text, rgb):
    assert parse_color(text) == rgb


@pytest.mark.parametrize("text", ["#fff", "red", "1 2", "1 2 256", "-1 0 0"])
def test_parse_color_rejects(text):
    with pytest.raises(ValueError):
        parse_color(text)


def test_load_parts_names_default_to_the_file_stem(bones_dir):
    assert load_parts([bones_dir / "FMA53647.stl"])[0].name == "FMA53647"
    # a part the CSV does not name (a typo?) is named by its stem, with a warning
    with pytest.warns(UserWarning, match="FMA53647.stl is not in the names CSV"):
        parts = load_parts([bones_dir / "FMA53647.stl"], {"other.stl": ("x", None)})
    assert parts[0].name == "FMA53647" and parts[0].color is None


def test_names_csv_with_windows_paths(tmp_path):
    path = tmp_path / "names.csv"
    path.write_text("file,name\r\nC:\\scans\\FMA1.stl,vomer\r\n", newline="")
    assert read_names_csv(path) == {"FMA1.stl": ("vomer", None)}


# ---------------------------------------------------------------------------------------
# concat
# ---------------------------------------------------------------------------------------
def test_concat_labels_every_vertex_by_its_part(small_parts):
    atlas = atlas_from_parts(small_parts, surface="concat")
    assert atlas.table.names == SMALL_NAMES
    assert atlas.n_points == sum(p.mesh.n_points for p in small_parts)
    assert atlas.n_faces == sum(p.mesh.n_faces for p in small_parts)
    start = 0
    for part in small_parts:
        stop = start + part.mesh.n_points
        np.testing.assert_array_equal(atlas.points[start:stop], part.mesh.points)
        lid = [lab.id for lab in atlas.table if lab.name == part.name]
        assert len(lid) == 1
        assert (atlas.labels[start:stop] == lid[0]).all()
        start = stop
    # every face stays inside one part
    face_labels = atlas.labels[atlas.faces]
    assert (face_labels == face_labels[:, :1]).all()
    assert atlas.labelled_fraction == 1.0


def test_concat_each_point_labelled_by_the_part_it_lies_on(small_parts):
    """Independently of the vertex order: each atlas vertex is a vertex of its label's part."""
    atlas = atlas_from_parts(list(reversed(small_parts)), surface="concat")
    for part in small_parts:
        lid = next(lab.id for lab in atlas.table if lab.name == part.name)
        dist, _ = cKDTree(part.mesh.points).query(atlas.points[atlas.labels == lid])
        assert dist.max() == 0.0
        assert (atlas.labels == lid).sum() == part.mesh.n_points


def test_same_name_same_label(bones_dir, tmp_path):
    csv_path = tmp_path / "names.csv"
    csv_path.write_text("FMA53647.stl,nasal bones,#102030\nFMA53648.stl,nasal bones,#405060\nFMA53645.stl,lacrimal\n")
    parts = load_parts([bones_dir / f for f in SMALL[:3]], read_names_csv(csv_path))
    atlas = atlas_from_parts(parts, surface="concat")
    assert atlas.table.names == ["nasal bones", "lacrimal"]
    assert atlas.table.get(1).color == (16, 32, 48)  # the first part's colour wins
    n0, n1 = parts[0].mesh.n_points, parts[1].mesh.n_points
    assert (atlas.labels[: n0 + n1] == 1).all()
    assert (atlas.labels[n0 + n1 :] == 2).all()


def test_concat_with_target_points(small_parts):
    atlas = atlas_from_parts(small_parts, surface="concat", target_points=1000)
    assert 600 <= atlas.n_points <= 1400
    assert set(atlas.label_counts()) == {1, 2, 3, 4}
    # each (moved) vertex is still closest to its own part
    trees = [cKDTree(p.mesh.points) for p in small_parts]
    dist = np.stack([t.query(atlas.points)[0] for t in trees], axis=1)
    assert (np.argmin(dist, axis=1) + 1 == atlas.labels).mean() > 0.97


# ---------------------------------------------------------------------------------------
# union
# ---------------------------------------------------------------------------------------
def test_union_is_a_closed_labelled_surface(union_atlas, small_parts):
    atlas = union_atlas
    assert atlas.table.names == SMALL_NAMES
    assert atlas.n_points > 1000
    assert atlas.labelled_fraction == 1.0
    assert set(atlas.label_counts()) == {1, 2, 3, 4}
    # a closed 2-manifold: every edge is shared by exactly two triangles
    assert (_edge_face_counts(atlas.faces) == 2).all()
    # the surface lies on the parts' surfaces (within about a voxel)
    import pyvista as pv

    shells = pv.merge([p.mesh.to_pyvista() for p in small_parts])
    _, closest = shells.find_closest_cell(atlas.points, return_closest_point=True)
    dist = np.linalg.norm(closest - atlas.points, axis=1)
    assert np.median(dist) < 0.5 and dist.max() < 1.5


def _surface_distances(points, meshes) -> np.ndarray:
    """(n, k) distance from each point to each mesh's surface (VTK cell locator)."""
    cols = []
    for mesh in meshes:
        _, closest = mesh.to_pyvista().find_closest_cell(points, return_closest_point=True)
        cols.append(np.linalg.norm(closest - points, axis=1))
    return np.stack(cols, axis=1)


def test_union_labels_are_the_nearest_part(union_atlas, small_parts):
    dist = _surface_distances(union_atlas.points, [p.mesh for p in small_parts])
    mine = dist[np.arange(union_atlas.n_points), union_atlas.labels - 1]
    np.testing.assert_allclose(mine, dist.min(axis=1), rtol=0, atol=1e-6)


def test_nearest_part_uses_the_surface_not_the_vertices():
    """A coarse big triangle next to a finely meshed small one: the surface decides."""
    from atlasseg.core.labels.parts import nearest_part
    from atlasseg.core.mesh import LabelledMesh

    coarse = LabelledMesh(np.array([[-50.0, -50, 0], [50, -50, 0], [0, 60, 0]]), [[0, 1, 2]])
    g = np.linspace(0, 1, 6)
    xx, yy = np.meshgrid(g, g)
    fine_pts = np.c_[xx.ravel() + 0.2, yy.ravel(), np.full(36, 3.0)]
    quads = [(i * 6 + j, i * 6 + j + 1, (i + 1) * 6 + j) for i in range(5) for j in range(5)]
    fine = LabelledMesh(fine_pts, quads)
    probe = np.array([[0.5, 0.5, 1.0], [0.5, 0.5, 2.5], [30.0, -30.0, 0.5]])
    # nearest *vertex* would say "fine" for the first point (3 mm up vs 50+ mm to a corner)
    np.testing.assert_array_equal(nearest_part(probe, [coarse, fine]), [0, 1, 0])


def test_union_merges_touching_bones(union_atlas):
    from atlasseg.core.graph import components

    # the two nasal bones touch and become one shell; the lacrimal bones stay apart
    count, comp = components(union_atlas.faces, union_atlas.n_points)
    assert count == 3
    nasal = np.unique(comp[np.isin(union_atlas.labels, [1, 2])])
    assert len(nasal) == 1


def test_union_with_target_points_and_progress(small_parts):
    gen = iter_atlas_from_parts(small_parts, surface="union", voxel_size=1.0, target_points=1500)
    events = []
    try:
        while True:
            events.append(next(gen))
    except StopIteration as stop:
        atlas = stop.value
    assert all(isinstance(e, Progress) for e in events)
    assert {e.stage for e in events} >= {"voxelise", "surface"}
    assert all(0.0 <= e.fraction <= 1.0 for e in events)
    assert atlas.n_points <= 1700
    assert atlas.labelled_fraction == 1.0


# ---------------------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(surface="blend"), "unknown surface mode"),
        (dict(surface="union", voxel_size=0.0), "voxel size must be a positive"),
        (dict(surface="union", voxel_size=-1.0), "voxel size must be a positive"),
        (dict(surface="union", voxel_size=float("nan")), "voxel size must be a positive"),
        (dict(surface="union", voxel_size=0.001), "too large; use a voxel size of at least"),
        (dict(surface="concat", target_points=-5), "target points"),
    ],
)
def test_bad_options(small_parts, kwargs, match):
    with pytest.raises(AtlassegError, match=match):
        atlas_from_parts(small_parts, **kwargs)


def test_no_parts():
    with pytest.raises(AtlassegError, match="no parts"):
        atlas_from_parts([])


def test_union_of_an_open_sliver_encloses_nothing():
    from atlasseg.core.mesh import LabelledMesh

    pts = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0]], dtype=float)
    flat = Part(LabelledMesh(pts, [[0, 1, 2]]), "sliver")
    with pytest.raises(AtlassegError, match="enclose no volume"):
        atlas_from_parts([flat], surface="union", voxel_size=1.0)

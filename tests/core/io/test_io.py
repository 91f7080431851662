"""core.io: every format's round trip, the public label contract, atomic writes, bad input."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np
import pytest

from atlasseg.core.errors import (
    AtlassegError,
    MeshReadError,
    MeshValidationError,
    MeshWriteError,
    MissingLabelsError,
)
from atlasseg.core.io import (
    atomic_write,
    color_table_text,
    merge_corners,
    read_color_table,
    read_mesh,
    stl_bytes,
    write_color_table,
    write_mesh,
)
from atlasseg.core.mesh import Label, LabelledMesh, LabelTable
from tests.helpers import BAD_INPUTS, ascii_ply, make_bad_input


# ---------------------------------------------------------------------------------------
# fixtures
# ---------------------------------------------------------------------------------------
def _sphere_geometry(rng):
    """A closed triangulated sphere with float64 jitter (so float32 would be lossy)."""
    import pyvista as pv

    sph = pv.Sphere(theta_resolution=16, phi_resolution=10)
    pts = np.asarray(sph.points, dtype=np.float64) * 37.0
    pts = pts + rng.normal(scale=1e-3, size=pts.shape)
    faces = sph.faces.reshape(-1, 4)[:, 1:].astype(np.int64)
    return pts, faces


@pytest.fixture
def labelled(rng) -> LabelledMesh:
    pts, faces = _sphere_geometry(rng)
    n = len(pts)
    labels = np.where(pts[:, 2] > 10, 1, np.where(pts[:, 2] < -10, 7, 3)).astype(np.int32)
    labels[:5] = 0  # a few unlabelled vertices
    table = LabelTable(
        (
            Label(1, "frontal bone", (70, 110, 200)),
            Label(3, "upper teeth", (250, 250, 235)),
            Label(7, "mandible", (90, 180, 80)),
        )
    )
    pdata = {
        "confidence": rng.random(n).astype(np.float32),
        "distance": rng.random(n).astype(np.float32) * 5,
    }
    return LabelledMesh(pts, faces, labels, table, pdata)


def _assert_same_table(a: LabelTable, b: LabelTable) -> None:
    assert list(a.ids) == list(b.ids)
    assert a.names == b.names
    np.testing.assert_array_equal(a.colors, b.colors)


def _assert_same_mesh(a: LabelledMesh, b: LabelledMesh, *, exact: bool = True, extra=("confidence", "distance")):
    assert b.n_points == a.n_points
    if exact:
        np.testing.assert_array_equal(b.points, a.points)
    else:
        np.testing.assert_allclose(b.points, a.points, rtol=0, atol=1e-5 * a.diagonal())
    np.testing.assert_array_equal(b.faces, a.faces)
    np.testing.assert_array_equal(b.labels, a.labels)
    assert b.has_labels
    _assert_same_table(a.table, b.table)
    for key in extra:
        assert key in b.point_data, key
        np.testing.assert_allclose(b.point_data[key], a.point_data[key], rtol=1e-6)


# ---------------------------------------------------------------------------------------
# round trips through our own writers
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("ext", [".vtp", ".vtk", ".ply"])
def test_labelled_round_trip(labelled, tmp_path, ext):
    path = write_mesh(labelled, tmp_path / f"atlas{ext}")
    assert path == tmp_path / f"atlas{ext}"
    back = read_mesh(path, require_labels=True)
    _assert_same_mesh(labelled, back)


def test_ply_round_trip_without_sidecar_keeps_the_table(labelled, tmp_path):
    """The table lives in the PLY header comments too, not only in the .ctbl sidecar."""
    path = write_mesh(labelled, tmp_path / "atlas.ply")
    sidecar = tmp_path / "atlas.ctbl"
    assert sidecar.exists()  # PLY gets a Slicer sidecar by default
    _assert_same_table(labelled.table, read_color_table(sidecar))
    sidecar.unlink()
    _assert_same_mesh(labelled, read_mesh(path))


def test_vtp_has_no_sidecar_by_default_but_can_have_one(labelled, tmp_path):
    write_mesh(labelled, tmp_path / "a.vtp")
    assert not (tmp_path / "a.ctbl").exists()
    write_mesh(labelled, tmp_path / "b.vtp", color_table=True)
    _assert_same_table(labelled.table, read_color_table(tmp_path / "b.ctbl"))


@pytest.mark.parametrize("ext", [".vtp", ".vtk", ".ply"])
def test_a_table_of_only_other_still_gets_its_colour_table(labelled, tmp_path, ext):
    """A result whose only entry is label 0 "other" (nothing matched a bone) gets the
    ``0 other 200 200 200 255`` line Slicer reads, as its mesh file keeps the entry; a table
    with no entry at all gets no sidecar."""
    only_other = LabelledMesh(
        labelled.points, labelled.faces, np.zeros(labelled.n_points, np.int32), LabelTable().with_other()
    )
    path = write_mesh(only_other, tmp_path / f"nothing{ext}", color_table=True)
    sidecar = path.with_suffix(".ctbl")
    rows = [line for line in sidecar.read_text(encoding="utf-8").splitlines() if not line.startswith("#")]
    assert rows == ["0 other 200 200 200 255"]
    assert read_color_table(sidecar) == only_other.table
    back = read_mesh(path, require_labels=True)
    assert back.table == only_other.table and not back.labels.any()
    sidecar.unlink()
    assert read_mesh(path).table == only_other.table  # the mesh file keeps the entry itself
    empty = LabelledMesh(labelled.points, labelled.faces, np.zeros(labelled.n_points, np.int32), LabelTable())
    write_mesh(empty, tmp_path / f"empty{ext}", color_table=True)
    assert not (tmp_path / "empty.ctbl").exists()


@pytest.mark.parametrize("ext", [".stl", ".off"])
def test_geometry_only_formats_keep_the_surface(labelled, tmp_path, ext):
    path = write_mesh(labelled, tmp_path / f"shape{ext}")
    back = read_mesh(path)
    assert not back.has_labels
    assert back.n_points == labelled.n_points
    assert back.n_faces == labelled.n_faces
    if ext == ".off":  # OFF keeps the vertex order and full precision
        np.testing.assert_array_equal(back.points, labelled.points)
        np.testing.assert_array_equal(back.faces, labelled.faces)
    else:  # STL is float32, corners merged in order of first appearance
        order = np.unique(labelled.faces.ravel(), return_index=True)
        first = order[0][np.argsort(order[1])]
        np.testing.assert_allclose(back.points, labelled.points[first], atol=1e-4)


def test_round_trip_of_an_unlabelled_mesh_stays_unlabelled(labelled, tmp_path):
    plain = LabelledMesh(labelled.points, labelled.faces)
    for ext in (".vtp", ".vtk", ".ply"):
        back = read_mesh(write_mesh(plain, tmp_path / f"plain{ext}"))
        assert not back.has_labels, ext
        with pytest.raises(MissingLabelsError, match="atlas-from-parts"):
            read_mesh(tmp_path / f"plain{ext}", require_labels=True)


def test_round_trip_keeps_vertex_order_of_a_real_part(bones_dir, tmp_path, rng):
    part = read_mesh(bones_dir / "FMA53647.stl")
    perm = rng.permutation(part.n_points)
    inv = np.argsort(perm)
    with pytest.warns(UserWarning, match="not in the label table"):
        shuffled = LabelledMesh(part.points[perm], inv[part.faces], (perm % 4).astype(np.int32) + 1)
    assert shuffled.table.names == ["label 1", "label 2", "label 3", "label 4"]
    for ext in (".vtp", ".vtk", ".ply"):
        back = read_mesh(write_mesh(shuffled, tmp_path / f"p{ext}"))
        np.testing.assert_array_equal(back.points, shuffled.points)
        np.testing.assert_array_equal(back.labels, shuffled.labels)


# ---------------------------------------------------------------------------------------
# the public label contract, checked with VTK's own readers
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("ext", [".vtp", ".vtk"])
def test_vtk_label_contract(labelled, tmp_path, ext):
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkCommonCore import VTK_INT, VTK_UNSIGNED_CHAR
    from vtkmodules.vtkIOLegacy import vtkPolyDataReader
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    path = write_mesh(labelled, tmp_path / f"atlas{ext}")
    reader = vtkXMLPolyDataReader() if ext == ".vtp" else vtkPolyDataReader()
    reader.SetFileName(str(path))
    if ext == ".vtk":
        reader.ReadAllFieldsOn()
    reader.Update()
    poly = reader.GetOutput()
    label = poly.GetPointData().GetArray("label")
    assert label.GetDataType() == VTK_INT and label.GetNumberOfComponents() == 1
    np.testing.assert_array_equal(vtk_to_numpy(label), labelled.labels)
    for key in ("confidence", "distance"):
        np.testing.assert_allclose(vtk_to_numpy(poly.GetPointData().GetArray(key)), labelled.point_data[key])
    fd = poly.GetFieldData()
    ids = fd.GetAbstractArray("label_ids")
    assert ids.GetDataType() == VTK_INT
    np.testing.assert_array_equal(vtk_to_numpy(ids), [1, 3, 7])
    names = fd.GetAbstractArray("label_names")
    assert names.GetClassName() == "vtkStringArray"
    assert [names.GetValue(i) for i in range(names.GetNumberOfValues())] == [
        "frontal bone",
        "upper teeth",
        "mandible",
    ]
    colors = fd.GetAbstractArray("label_colors")
    assert colors.GetDataType() == VTK_UNSIGNED_CHAR and colors.GetNumberOfComponents() == 3
    np.testing.assert_array_equal(vtk_to_numpy(colors), labelled.table.colors)


def test_ply_label_contract(labelled, tmp_path):
    """Integer vertex property ``label`` plus red/green/blue from the table."""
    from vtkmodules.util.numpy_support import vtk_to_numpy
    from vtkmodules.vtkIOPLY import vtkPLYReader

    path = write_mesh(labelled, tmp_path / "atlas.ply")
    data = path.read_bytes()
    header = data[: data.index(b"end_header")].decode("ascii").splitlines()
    assert "property int label" in header
    for c in ("red", "green", "blue"):
        assert f"property uchar {c}" in header
    # an independent PLY reader (VTK) sees the same geometry and the region colours
    reader = vtkPLYReader()
    reader.SetFileName(str(path))
    reader.Update()
    poly = reader.GetOutput()
    np.testing.assert_allclose(vtk_to_numpy(poly.GetPoints().GetData()), labelled.points, atol=1e-9)
    rgb = vtk_to_numpy(poly.GetPointData().GetArray("RGB"))
    lut = labelled.table.color_lut()
    np.testing.assert_array_equal(rgb, lut[labelled.labels])
    assert tuple(rgb[labelled.labels == 7][0]) == (90, 180, 80)


# ---------------------------------------------------------------------------------------
# reading files written by other tools
# ---------------------------------------------------------------------------------------
def test_read_ascii_ply_with_labels_names_and_extra_arrays(labelled, tmp_path):
    comments = [f"label {lab.id} {lab.color[0]} {lab.color[1]} {lab.color[2]} {lab.name}" for lab in labelled.table]
    text = ascii_ply(labelled.points, labelled.faces, labelled.labels, comments, labelled.point_data)
    path = tmp_path / "ascii.ply"
    path.write_text(text)
    back = read_mesh(path, require_labels=True)
    _assert_same_mesh(labelled, back)


def test_read_big_endian_binary_ply(labelled, tmp_path):
    n, m = labelled.n_points, labelled.n_faces
    head = (
        "ply\nformat binary_big_endian 1.0\n"
        f"element vertex {n}\nproperty double x\nproperty double y\nproperty double z\n"
        "property ushort label\n"
        f"element face {m}\nproperty list uchar uint vertex_indices\nend_header\n"
    ).encode()
    vert = np.empty(n, dtype=[("p", ">f8", 3), ("label", ">u2")])
    vert["p"] = labelled.points
    vert["label"] = labelled.labels
    face = np.empty(m, dtype=[("c", "u1"), ("v", ">u4", 3)])
    face["c"] = 3
    face["v"] = labelled.faces
    path = tmp_path / "be.ply"
    path.write_bytes(head + vert.tobytes() + face.tobytes())
    with pytest.warns(UserWarning, match="not in the label table"):
        back = read_mesh(path)
    np.testing.assert_array_equal(back.points, labelled.points)
    np.testing.assert_array_equal(back.faces, labelled.faces)
    np.testing.assert_array_equal(back.labels, labelled.labels)
    assert back.table.names == ["label 1", "label 3", "label 7"]


def test_read_ply_written_by_vtk(labelled, tmp_path):
    from vtkmodules.vtkIOPLY import vtkPLYWriter

    path = tmp_path / "vtk.ply"
    writer = vtkPLYWriter()
    writer.SetFileName(str(path))
    writer.SetInputData(LabelledMesh(labelled.points, labelled.faces).to_pyvista())
    writer.SetFileTypeToBinary()
    assert writer.Write() == 1
    back = read_mesh(path)
    np.testing.assert_allclose(back.points, labelled.points, atol=1e-4)
    np.testing.assert_array_equal(back.faces, labelled.faces)


def test_read_ply_polygons_are_triangulated(tmp_path):
    pts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0]], dtype=float)
    path = tmp_path / "quad.ply"
    path.write_text(ascii_ply(pts, [[0, 1, 2, 3], [1, 4, 2]]))
    back = read_mesh(path)
    assert back.n_faces == 3
    np.testing.assert_array_equal(back.points, pts)


def test_stl_binary_merges_corners_like_vtk(bones_dir, tmp_path):
    """Our STL reader equals VTK's (merged corners, first-appearance order)."""
    import pyvista as pv
    from vtkmodules.vtkIOGeometry import vtkSTLReader

    for name in ("FMA53647.stl", "FMA53645.stl"):
        reader = vtkSTLReader()
        reader.SetFileName(str(bones_dir / name))
        reader.Update()
        ref = pv.wrap(reader.GetOutput())
        ours = read_mesh(bones_dir / name)
        np.testing.assert_array_equal(ours.points, np.asarray(ref.points, dtype=np.float64))
        np.testing.assert_array_equal(ours.faces, ref.faces.reshape(-1, 4)[:, 1:])
        # and every triangle of the file is there, with its corners
        data = (bones_dir / name).read_bytes()
        n = int.from_bytes(data[80:84], "little")
        tris = np.frombuffer(data, dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")], count=n, offset=84)["v"]
        np.testing.assert_array_equal(ours.points[ours.faces], tris.astype(np.float64))


def test_ascii_stl_equals_binary_stl(bones_dir, tmp_path):
    from vtkmodules.vtkIOGeometry import vtkSTLWriter

    src = read_mesh(bones_dir / "FMA53647.stl")
    path = tmp_path / "ascii.stl"
    writer = vtkSTLWriter()
    writer.SetFileName(str(path))
    writer.SetInputData(src.to_pyvista())
    writer.SetFileTypeToASCII()
    assert writer.Write() == 1
    assert path.read_bytes().startswith(b"solid")
    back = read_mesh(path)
    np.testing.assert_allclose(back.points, src.points, rtol=1e-6)
    np.testing.assert_array_equal(back.faces, src.faces)


def test_binary_stl_whose_header_starts_with_solid(bones_dir, tmp_path):
    src = read_mesh(bones_dir / "FMA53647.stl")
    data = stl_bytes(src)
    path = tmp_path / "solid.stl"
    path.write_bytes(b"solid but binary".ljust(80, b" ") + data[80:])
    back = read_mesh(path)
    np.testing.assert_array_equal(back.faces, src.faces)


def test_merge_corners_order_of_first_appearance():
    corners = np.array([[2, 0, 0], [0, 0, 0], [1, 0, 0], [0, 0, 0], [3, 0, 0], [2, 0, 0]], dtype=float)
    points, faces = merge_corners(corners)
    np.testing.assert_array_equal(points[:, 0], [2, 0, 1, 3])
    np.testing.assert_array_equal(faces, [[0, 1, 2], [1, 3, 0]])


def test_read_obj_keeps_vertex_order_with_normals_and_negative_indices(tmp_path):
    pts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 1]], dtype=float)
    text = "# cube-ish\no thing\n" + "".join(f"v {x} {y} {z}\n" for x, y, z in pts)
    text += "vn 0 0 1\nvt 0 0\n"
    text += "f 1/1/1 2/1/1 3/1/1 4/1/1\n"  # a quad, with texture and normal indices
    text += "f 1//1 2//1 5//1\n"
    text += "f -4 -3 -1\n"  # relative indices: 2 3 5
    path = tmp_path / "thing.obj"
    path.write_text(text)
    back = read_mesh(path)
    np.testing.assert_array_equal(back.points, pts)  # no vertex was split or reordered
    np.testing.assert_array_equal(back.faces, [[0, 1, 2], [0, 2, 3], [0, 1, 4], [1, 2, 4]])


@pytest.mark.slow
def test_obj_with_normal_and_texture_indices_keeps_shared_vertices(sample_patient_path, tmp_path):
    """The sample patient written as OBJ with ``f v/t/n`` records reads back as one surface
    with the file's vertices (VTK's OBJ reader would split them into a triangle soup)."""
    from atlasseg.core.geometry import vertex_normals
    from atlasseg.core.graph import components

    mesh = read_mesh(sample_patient_path)
    normals = vertex_normals(mesh.points, mesh.faces)
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in mesh.points.tolist()]
    lines += [f"vn {x:.6f} {y:.6f} {z:.6f}" for x, y, z in normals.tolist()]
    lines += ["vt 0 0", "vt 1 0", "vt 0 1"]
    lines += [f"f {a + 1}/1/{a + 1} {b + 1}/2/{b + 1} {c + 1}/3/{c + 1}" for a, b, c in mesh.faces.tolist()]
    path = tmp_path / "skull.obj"
    path.write_text("# sample patient\n" + "\n".join(lines) + "\n")
    back = read_mesh(path)
    np.testing.assert_array_equal(back.points, mesh.points)
    np.testing.assert_array_equal(back.faces, mesh.faces)
    assert components(back.faces, back.n_points)[0] == components(mesh.faces, mesh.n_points)[0] == 1


def test_read_real_obj_with_normals_is_one_connected_surface(yahoo_dir):
    from atlasseg.core.graph import components

    path = yahoo_dir / "skull_low_resolution.obj"
    mesh = read_mesh(path)
    n_v = sum(1 for line in path.read_text().splitlines() if line.startswith("v "))
    assert mesh.n_points == n_v == 5154
    assert components(mesh.faces, mesh.n_points)[0] == 1


def test_read_off_with_comments_and_quads(tmp_path):
    text = "OFF\n# a comment\n5 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n2 0 0\n4 0 1 2 3\n3 1 4 2\n"
    path = tmp_path / "q.off"
    path.write_text(text)
    back = read_mesh(path)
    assert back.n_points == 5 and back.n_faces == 3
    np.testing.assert_array_equal(back.points[4], [2, 0, 0])


def test_quads_in_vtp_and_vtk_are_triangulated(tmp_path):
    import pyvista as pv

    plane = pv.Plane(i_resolution=4, j_resolution=3)  # 12 quads
    for ext in (".vtp", ".vtk"):
        path = tmp_path / f"plane{ext}"
        plane.save(path)
        back = read_mesh(path)
        assert back.n_faces == 24
        np.testing.assert_allclose(back.points, plane.points)


# ---------------------------------------------------------------------------------------
# Slicer colour tables
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("ext", [".ctbl", ".txt"])
def test_color_table_round_trip(labelled, tmp_path, ext):
    path = write_color_table(labelled.table, tmp_path / f"table{ext}")
    lines = [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]
    assert lines[0] == "0 Background 0 0 0 0"
    assert "3 upper_teeth 250 250 235 255" in lines
    _assert_same_table(labelled.table, read_color_table(path))


def test_read_slicer_style_color_table(tmp_path):
    path = tmp_path / "GenericAnatomyColors.txt"
    path.write_text(
        "# Color table file GenericAnatomyColors.txt\n# 3 values\n"
        "0 background 0 0 0 0\n1 tissue 128 174 128 255\n\n2 left_maxilla 241 214 145 255\n"
    )
    table = read_color_table(path)
    assert list(table.ids) == [1, 2]
    assert table.names == ["tissue", "left maxilla"]
    assert table.get(2).color == (241, 214, 145)


def test_color_table_sidecar_names_stl_labels(labelled, tmp_path):
    # a VTP without field data plus a .ctbl beside it: the names come from the sidecar
    import pyvista as pv

    poly = pv.PolyData(labelled.points, np.hstack([np.full((labelled.n_faces, 1), 3), labelled.faces]).ravel())
    poly.point_data["label"] = labelled.labels
    poly.save(tmp_path / "bare.vtp")
    write_color_table(labelled.table, tmp_path / "bare.ctbl")
    back = read_mesh(tmp_path / "bare.vtp")
    _assert_same_table(labelled.table, back.table)


@pytest.mark.parametrize(
    "text",
    [
        "1 bone 1 2\n",
        "x bone 1 2 3 255\n",
        "1 bone 300 0 0 255\n",
        "1 a 1 2 3 255\n1 b 1 2 3 255\n",
    ],
)
def test_bad_color_tables(tmp_path, text):
    path = tmp_path / "bad.ctbl"
    path.write_text(text)
    with pytest.raises(MeshReadError, match=r"bad.ctbl"):
        read_color_table(path)


def test_color_table_text_escapes_whitespace():
    table = LabelTable((Label(4, "left  lacrimal bone", (1, 2, 3)),))
    assert "4 left_lacrimal_bone 1 2 3 255" in color_table_text(table)


def test_color_table_text_refuses_control_characters():
    """A tab or NUL is a control character: names are data, no writer emits them."""
    for name in ("left\tbone", "nul\x00here"):
        with pytest.raises(MeshWriteError, match=r"label 4: name .* control character"):
            color_table_text(LabelTable((Label(4, name, (1, 2, 3)),)))


# ---------------------------------------------------------------------------------------
# atomic writes
# ---------------------------------------------------------------------------------------
def _leftovers(directory: Path, keep: set[str]) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if p.name not in keep)


@pytest.mark.parametrize("exc", [RuntimeError("disk on fire"), KeyboardInterrupt()])
def test_atomic_write_failure_keeps_old_file(tmp_path, exc):
    target = tmp_path / "out.vtp"
    target.write_bytes(b"old content")
    with pytest.raises(type(exc)):
        with atomic_write(target) as tmp:
            assert tmp.parent == tmp_path and tmp.suffix == ".vtp" and tmp != target
            tmp.write_bytes(b"half of the new")
            raise exc
    assert target.read_bytes() == b"old content"
    assert _leftovers(tmp_path, {"out.vtp"}) == []


def test_atomic_write_replaces_whole_file(tmp_path):
    target = tmp_path / "out.txt"
    target.write_bytes(b"x" * 10000)
    with atomic_write(target) as tmp:
        tmp.write_bytes(b"short")
    assert target.read_bytes() == b"short"
    assert _leftovers(tmp_path, {"out.txt"}) == []


@pytest.mark.parametrize("ext", [".ply", ".stl", ".off"])
def test_write_mesh_failing_midway_keeps_old_file(labelled, tmp_path, monkeypatch, ext):
    target = tmp_path / f"out{ext}"
    target.write_bytes(b"old content")

    real_write = os.write
    written = []

    def half_then_fail(fd, data):  # a disk that fills up half-way through the file
        if written:
            raise OSError(errno.ENOSPC, "No space left on device")
        written.append(real_write(fd, bytes(data[: len(data) // 2])))
        return written[-1]

    monkeypatch.setattr(os, "write", half_then_fail)
    with pytest.raises(MeshWriteError, match="No space left"):
        write_mesh(labelled, target, color_table=False)
    monkeypatch.undo()
    assert target.read_bytes() == b"old content"
    assert _leftovers(tmp_path, {target.name}) == []


@pytest.mark.parametrize("ext", [".vtp", ".vtk"])
def test_vtk_writer_interrupted_keeps_old_file(labelled, tmp_path, monkeypatch, ext):
    import vtkmodules.vtkIOLegacy as legacy
    import vtkmodules.vtkIOXML as xml

    target = tmp_path / f"out{ext}"
    target.write_bytes(b"old content")
    real = xml.vtkXMLPolyDataWriter if ext == ".vtp" else legacy.vtkPolyDataWriter

    class Interrupted(real):
        def Write(self):  # noqa: N802 - overrides VTK's method  # noqa: N802 - VTK naming
            super().Write()  # the temporary file is complete, then the user hits Ctrl-C
            raise KeyboardInterrupt

    monkeypatch.setattr(xml if ext == ".vtp" else legacy, real.__name__, Interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_mesh(labelled, target)
    assert target.read_bytes() == b"old content"
    assert _leftovers(tmp_path, {target.name}) == []


@pytest.mark.parametrize("ext", [".vtp", ".vtk", ".ply"])
def test_write_mesh_replaces_existing_file_whole(labelled, tmp_path, ext):
    target = tmp_path / f"out{ext}"
    target.write_bytes(b"\0" * 2_000_000)  # much longer than the new file
    write_mesh(labelled, target, color_table=False)
    assert target.stat().st_size < 2_000_000
    _assert_same_mesh(labelled, read_mesh(target))
    assert _leftovers(tmp_path, {target.name}) == []


def test_write_keeps_permissions_of_replaced_file(labelled, tmp_path):
    target = tmp_path / "out.vtp"
    target.write_bytes(b"old")
    os.chmod(target, 0o640)
    write_mesh(labelled, target)
    assert target.stat().st_mode & 0o777 == 0o640


# ---------------------------------------------------------------------------------------
# bad input: each is an AtlassegError naming the file
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", sorted(BAD_INPUTS))
def test_bad_input_raises_one_line_error_naming_the_file(kind, tmp_path, bones_dir):
    path = make_bad_input(kind, tmp_path, bones_dir)
    cls, pattern = BAD_INPUTS[kind]
    with pytest.raises(cls, match=pattern) as info:
        read_mesh(path)
    assert isinstance(info.value, AtlassegError)
    message = str(info.value)
    assert "\n" not in message
    assert str(path) in message


def test_atlas_without_labels_says_how_to_make_one(bones_dir):
    with pytest.raises(MissingLabelsError) as info:
        read_mesh(bones_dir / "FMA53647.stl", require_labels=True)
    assert "atlas-from-parts" in str(info.value) and "FMA53647.stl" in str(info.value)


def test_label_ids_missing_from_table_are_added_with_a_warning(labelled, tmp_path):
    relabelled = labelled.labels.copy()
    relabelled[relabelled == 7] = 9
    with pytest.warns(UserWarning, match=r"\[9\]"):
        mesh = labelled.with_labels(relabelled)
    path = write_mesh(mesh, tmp_path / "m.vtp")
    back = read_mesh(path)  # the written table now has 9: no warning on reading
    assert back.table.name_of(9) == "label 9"
    assert back.table.name_of(7) == "mandible"  # an unused entry is kept


def test_unknown_output_format(labelled, tmp_path):
    with pytest.raises(MeshWriteError, match="unknown output format"):
        write_mesh(labelled, tmp_path / "x.obj")


def test_output_in_missing_directory(labelled, tmp_path):
    with pytest.raises(MeshWriteError, match="does not exist"):
        write_mesh(labelled, tmp_path / "nope" / "x.vtp")
    assert not (tmp_path / "nope").exists()


def test_output_whose_parent_is_a_file(labelled, tmp_path):
    (tmp_path / "file").write_text("x")
    for ext in (".vtp", ".ply", ".ctbl"):
        with pytest.raises(MeshWriteError, match="not a directory"):
            if ext == ".ctbl":
                write_color_table(labelled.table, tmp_path / "file" / f"x{ext}")
            else:
                write_mesh(labelled, tmp_path / "file" / f"x{ext}")


@pytest.mark.parametrize("ext", [".vtp", ".vtk", ".ply", ".stl"])
def test_unwritable_output_even_as_root(labelled, ext):
    # /proc refuses new files even for root
    with pytest.raises(MeshWriteError, match="cannot write /proc/"):
        write_mesh(labelled, Path("/proc") / f"atlasseg-test{ext}")


def test_output_is_a_directory(labelled, tmp_path):
    (tmp_path / "d.vtp").mkdir()
    with pytest.raises(MeshWriteError, match="is a directory"):
        write_mesh(labelled, tmp_path / "d.vtp")


def test_unrelated_txt_beside_a_mesh_does_not_break_reading(bones_dir, tmp_path):
    (tmp_path / "skull.stl").write_bytes((bones_dir / "FMA53647.stl").read_bytes())
    (tmp_path / "skull.txt").write_text("Notes about this scan: taken 2019, see the paper.\n")
    with pytest.warns(UserWarning, match="not a colour table"):
        mesh = read_mesh(tmp_path / "skull.stl")
    assert mesh.n_points == 514


def test_broken_ctbl_sidecar_is_an_error(bones_dir, tmp_path):
    (tmp_path / "skull.stl").write_bytes((bones_dir / "FMA53647.stl").read_bytes())
    (tmp_path / "skull.ctbl").write_text("1 bone red green blue\n")
    with pytest.raises(MeshReadError, match=r"skull.ctbl"):
        read_mesh(tmp_path / "skull.stl")


def test_awkward_label_names_survive_every_format(tmp_path, rng):
    pts, faces = _sphere_geometry(rng)
    labels = (np.arange(len(pts)) % 3 + 1).astype(np.int32)
    table = LabelTable(
        (
            Label(1, "os zygomaticum (Jochbein)", (1, 2, 3)),
            Label(2, "Unterkiefer – Kieferköpfchen", (4, 5, 6)),
            Label(3, "multi  space  name", (7, 8, 9)),
        )
    )
    mesh = LabelledMesh(pts, faces, labels, table)
    for ext in (".vtp", ".vtk", ".ply"):
        path = write_mesh(mesh, tmp_path / f"n{ext}", color_table=False)
        back = read_mesh(path)
        assert back.table.names[:2] == table.names[:2], ext
        np.testing.assert_array_equal(back.labels, labels)
    # PLY keeps one header line per label and the colour table one token: spaces collapse
    assert read_mesh(tmp_path / "n.ply").table.names[2] == "multi space name"
    back = read_color_table(write_color_table(table, tmp_path / "n.ctbl"))
    assert back.names == [
        "os zygomaticum (Jochbein)",
        "Unterkiefer – Kieferköpfchen",
        "multi space name",
    ]


def test_read_off_with_vertex_and_face_colours(tmp_path):
    """COFF: RGBA after each vertex; a colour after a face's indices; counts on line 1."""
    text = (
        "COFF 4 2 0\n"
        "0 0 0 255 0 0 255\n1 0 0 0 255 0 255\n1 1 0 0 0 255 255\n0 1 0 9 9 9 255\n"
        "3 0 1 2 200 10 10\n3 0 2 3 10 200 10\n"
    )
    path = tmp_path / "c.off"
    path.write_text(text)
    back = read_mesh(path)
    np.testing.assert_array_equal(back.points, [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    np.testing.assert_array_equal(back.faces, [[0, 1, 2], [0, 2, 3]])


def test_read_binary_ply_with_face_colours(labelled, tmp_path):
    n, m = labelled.n_points, labelled.n_faces
    head = (
        "ply\r\nformat binary_little_endian 1.0\r\ncomment from some scanner\r\n"
        f"element vertex {n}\r\nproperty float x\r\nproperty float y\r\nproperty float z\r\n"
        f"element face {m}\r\nproperty list uchar int vertex_indices\r\n"
        "property uchar red\r\nproperty uchar green\r\nproperty uchar blue\r\nend_header\r\n"
    ).encode()
    vert = labelled.points.astype("<f4")
    face = np.empty(m, dtype=[("c", "u1"), ("v", "<i4", 3), ("rgb", "u1", 3)])
    face["c"] = 3
    face["v"] = labelled.faces
    face["rgb"] = 7
    path = tmp_path / "fc.ply"
    path.write_bytes(head + vert.tobytes() + face.tobytes())
    back = read_mesh(path)
    np.testing.assert_array_equal(back.points, vert.astype(np.float64))
    np.testing.assert_array_equal(back.faces, labelled.faces)
    # and truncated in the middle of the faces: an error, not garbage
    path.write_bytes(head + vert.tobytes() + face.tobytes()[:-9])
    with pytest.raises(MeshReadError, match="truncated"):
        read_mesh(path)


def test_binary_stl_with_trailing_padding(bones_dir, tmp_path):
    data = (bones_dir / "FMA53647.stl").read_bytes()
    path = tmp_path / "padded.stl"
    path.write_bytes(data + b"\0" * 16)
    back = read_mesh(path)
    assert back.n_points == 514 and back.n_faces == 1024


def test_unstructured_grid_of_triangles_keeps_vertex_order(labelled, tmp_path, rng):
    import pyvista as pv

    perm = rng.permutation(labelled.n_points)
    inv = np.argsort(perm)
    pts, faces, labels = labelled.points[perm], inv[labelled.faces], labelled.labels[perm]
    grid = pv.UnstructuredGrid(
        np.hstack([np.full((len(faces), 1), 3), faces]).ravel(),
        np.full(len(faces), 5, np.uint8),
        pts,
    )
    grid.point_data["label"] = labels
    grid.point_data["confidence"] = labelled.point_data["confidence"][perm]
    grid.field_data["label_ids"] = labelled.table.ids
    grid.field_data["label_names"] = np.array(labelled.table.names)
    grid.field_data["label_colors"] = labelled.table.colors
    grid.save(tmp_path / "tris.vtk")
    back = read_mesh(tmp_path / "tris.vtk", require_labels=True)
    np.testing.assert_array_equal(back.points, pts)
    np.testing.assert_array_equal(back.labels, labels)
    np.testing.assert_array_equal(back.point_data["confidence"], grid.point_data["confidence"])
    _assert_same_table(labelled.table, back.table)
    assert {tuple(sorted(f)) for f in back.faces} == {tuple(sorted(f)) for f in faces}


def test_unstructured_grid_of_vertices_is_a_point_cloud(tmp_path):
    import pyvista as pv

    grid = pv.UnstructuredGrid(np.array([1, 0, 1, 1, 1, 2]), np.full(3, 1, np.uint8), np.eye(3))
    grid.save(tmp_path / "cloud.vtk")
    with pytest.raises(MeshValidationError, match="no faces"):
        read_mesh(tmp_path / "cloud.vtk")


def test_ascii_ply_with_fractional_labels_is_rejected(tmp_path):
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=float)
    text = ascii_ply(pts, [[0, 1, 2]], labels=[1, 1, 1]).replace("\n0.0 1.0 0.0 1\n", "\n0.0 1.0 0.0 1.5\n")
    assert "1.5" in text
    path = tmp_path / "frac.ply"
    path.write_text(text)
    with pytest.raises(MeshValidationError, match=r"frac.ply: labels must be integers"):
        read_mesh(path)


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_vtk_writer_error_is_one_quiet_line(labelled, tmp_path, monkeypatch, capfd):
    """A VTK writer that fails (here: its file is /dev/full) gives a MeshWriteError, no VTK noise."""
    import contextlib

    import atlasseg.core.io.vtk_formats as vtk_formats

    real = vtk_formats.atomic_write

    @contextlib.contextmanager
    def to_dev_full(path, **kw):
        with real(path, **kw) as tmp:
            tmp.unlink()
            tmp.symlink_to("/dev/full")
            yield tmp

    monkeypatch.setattr(vtk_formats, "atomic_write", to_dev_full)
    (tmp_path / "out.vtp").write_bytes(b"old")
    with pytest.raises(MeshWriteError, match=r"out.vtp: VTK writer failed"):
        write_mesh(labelled, tmp_path / "out.vtp")
    assert (tmp_path / "out.vtp").read_bytes() == b"old"
    _out, err = capfd.readouterr()
    assert "ERROR" not in err and "vtk" not in err.lower()

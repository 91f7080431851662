"""Length units kept (issue 22, item 5): VTP and VTK keep the unit as field data ``units``,
PLY as a ``comment units`` header line; every reader restores it onto
:attr:`atlasseg.core.mesh.LabelledMesh.units`. STL and OFF have no place for it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from atlasseg.core.io import read_mesh, write_mesh
from atlasseg.core.mesh import LabelledMesh, normalize_units
from tests.helpers import RESOURCES


@pytest.fixture(scope="module")
def atlas_mm():
    mesh = read_mesh(RESOURCES / "skull_atlas.vtp", require_labels=True)
    return replace(mesh, units="mm")


@pytest.mark.parametrize("suffix", [".vtp", ".vtk", ".ply"])
def test_the_bundled_atlas_keeps_mm_through_each_format(atlas_mm, tmp_path, suffix):
    path = write_mesh(atlas_mm, tmp_path / f"my_atlas{suffix}")
    back = read_mesh(path, require_labels=True)
    assert back.units == "mm"
    np.testing.assert_array_equal(back.labels, atlas_mm.labels)
    again = read_mesh(write_mesh(back, tmp_path / f"again{suffix}"))  # and once more
    assert again.units == "mm"


@pytest.mark.slow
@pytest.mark.parametrize("suffix", [".stl", ".off"])
def test_geometry_only_formats_have_no_unit(atlas_mm, tmp_path, suffix):
    assert read_mesh(write_mesh(atlas_mm, tmp_path / f"g{suffix}")).units == ""


def test_where_the_unit_is_stored(atlas_mm, tmp_path):
    ply = (write_mesh(atlas_mm, tmp_path / "a.ply")).read_bytes()
    head = ply[: ply.index(b"end_header")].decode()
    assert "\ncomment units mm\n" in head
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

    r = vtkXMLPolyDataReader()
    r.SetFileName(str(write_mesh(atlas_mm, tmp_path / "a.vtp")))
    r.Update()
    arr = r.GetOutput().GetFieldData().GetAbstractArray("units")
    assert arr is not None and arr.GetValue(0) == "mm"


def test_unknown_units_write_nothing_and_read_as_unknown(tmp_path):
    mesh = LabelledMesh(np.eye(3), [[0, 1, 2]])
    assert mesh.units == ""
    for suffix in (".vtp", ".vtk", ".ply"):
        path = write_mesh(mesh, tmp_path / f"u{suffix}")
        assert read_mesh(path).units == ""
    assert b"comment units" not in (tmp_path / "u.ply").read_bytes()


def test_other_spellings_and_units_from_other_writers(tmp_path):
    """A PLY from elsewhere saying 'millimetres', a VTP whose field array is 'length_unit'."""
    mesh = LabelledMesh(np.eye(3), [[0, 1, 2]])
    text = (
        "ply\nformat ascii 1.0\ncomment units Millimetres\nelement vertex 3\nproperty float x\n"
        "property float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\n"
        "end_header\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n"
    )
    (tmp_path / "other.ply").write_text(text)
    assert read_mesh(tmp_path / "other.ply").units == "mm"
    from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter

    from atlasseg.core.polydata import add_field_array, triangles_polydata

    poly = triangles_polydata(mesh.points, mesh.faces)
    add_field_array(poly, "length_unit", ["cm"])
    w = vtkXMLPolyDataWriter()
    w.SetFileName(str(tmp_path / "cm.vtp"))
    w.SetInputData(poly)
    w.Write()
    back = read_mesh(tmp_path / "cm.vtp")
    assert back.units == "cm"
    assert read_mesh(write_mesh(back, tmp_path / "cm.ply")).units == "cm"


def test_normalize_units():
    assert [normalize_units(v) for v in ("mm", " MM ", "millimeter", "Millimetres")] == ["mm"] * 4
    assert normalize_units("cm") == "cm"
    assert [normalize_units(v) for v in (None, "", "   ", "m\x00m", "x" * 33)] == [""] * 5
    mesh = LabelledMesh(np.eye(3), [[0, 1, 2]], units="Millimeters")
    assert mesh.units == "mm"
    assert mesh.with_labels(np.array([0, 0, 0])).units == "mm" and mesh.with_points(np.eye(3) * 2).units == "mm"

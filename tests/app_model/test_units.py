"""The document's length unit survives save and reopen in every mesh format that can hold
it (issue 22, item 5): the bundled atlas is mm, and so is every copy saved from it."""

from __future__ import annotations

import pytest

from atlasseg.app.model.document import Document
from atlasseg.app.model.units import ARBITRARY, MM, file_units
from atlasseg.core.io import read_mesh
from tests.helpers import RESOURCES


@pytest.mark.parametrize("suffix", [".vtp", ".vtk", ".ply"])
def test_a_saved_copy_of_the_bundled_atlas_is_in_mm(tmp_path, suffix):
    doc = Document.open(RESOURCES / "skull_atlas.vtp")
    assert doc.units == MM
    out = doc.save(tmp_path / f"my_atlas{suffix}")
    assert read_mesh(out).units == "mm"  # the file itself says so
    back = Document.open(out)
    assert back.units == MM
    again = Document.open(back.save(tmp_path / f"again{suffix}"))
    assert again.units == MM


def test_a_mesh_in_arbitrary_units_stays_so(grid_mesh, tmp_path):
    doc = Document(grid_mesh)
    assert doc.units == ARBITRARY
    out = doc.save(tmp_path / "grid.ply")
    assert read_mesh(out).units == "" and Document.open(out).units == ARBITRARY


def test_a_document_takes_the_unit_of_its_mesh(grid_mesh):
    from dataclasses import replace

    assert Document(replace(grid_mesh, units="mm")).units == MM  # e.g. a run's result
    assert Document(replace(grid_mesh, units="cm")).units == "cm"


def test_file_units():
    assert file_units(None) == ARBITRARY and file_units("x.vtp", "cm") == "cm"
    assert file_units(RESOURCES / "skull_atlas.vtp") == MM
    assert file_units(RESOURCES / "skull_atlas.vtp", "") == MM

"""The bundled resources: default atlas, its Slicer colour table, the sample patient."""

from __future__ import annotations

import numpy as np
import pytest

from atlasseg.core.graph import components
from atlasseg.core.io import read_color_table, read_mesh
from tests.helpers import RESOURCES


@pytest.fixture(scope="module")
def atlas(default_atlas_path):
    return read_mesh(default_atlas_path, require_labels=True)


def test_atlas_has_the_24_named_bones(atlas):
    names = atlas.table.names
    assert len(names) == 24 and len(set(names)) == 24
    for bone in (
        "mandible",
        "upper teeth",
        "lower teeth",
        "frontal bone",
        "vomer",
        "left maxilla",
        "right maxilla",
        "sphenoid bone",
        "occipital bone",
    ):
        assert bone in names
    assert "hyoid bone" not in names  # left out on purpose (see scripts/build_resources.py)
    assert list(atlas.table.ids) == list(range(1, 25))


def test_atlas_matches_the_build_script(atlas):
    from scripts.build_resources import BONE_COLORS

    assert atlas.table.names == list(BONE_COLORS)
    for lab in atlas.table:
        assert lab.color == BONE_COLORS[lab.name]


def test_atlas_size_and_labelling(atlas):
    assert 40_000 <= atlas.n_points <= 80_000
    assert atlas.labelled_fraction == 1.0
    counts = atlas.label_counts()
    assert set(counts) == set(range(1, 25))  # every bone has vertices
    assert min(counts.values()) >= 50
    assert atlas.labels.dtype == np.int32


def test_atlas_is_a_closed_surface_in_millimetres(atlas):
    e = np.concatenate([atlas.faces[:, [0, 1]], atlas.faces[:, [1, 2]], atlas.faces[:, [2, 0]]])
    e.sort(axis=1)
    _, per_edge = np.unique(e, axis=0, return_counts=True)
    assert (per_edge == 2).mean() > 0.999
    size = atlas.bounds()[1] - atlas.bounds()[0]
    assert (size > 120).all() and (size < 260).all()  # a human skull, in mm
    count, _ = components(atlas.faces, atlas.n_points)
    assert count <= 10  # cranium + mandible + a few loose small bones, no dust


def test_atlas_colour_table_sidecar_agrees(atlas):
    table = read_color_table(RESOURCES / "skull_atlas.ctbl")
    assert table.names == atlas.table.names
    np.testing.assert_array_equal(table.ids, atlas.table.ids)
    np.testing.assert_array_equal(table.colors, atlas.table.colors)


def test_sample_patient_is_the_unlabelled_yahoo_skull(sample_patient_path, yahoo_dir):
    patient = read_mesh(sample_patient_path)
    assert not patient.has_labels
    assert patient.labelled_fraction == 0.0
    assert patient.n_points == 49_999 and patient.n_faces == 100_002
    assert components(patient.faces, patient.n_points)[0] == 1
    source = read_mesh(yahoo_dir / "skull.obj")
    np.testing.assert_allclose(patient.points, source.points, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(patient.faces, source.faces)


def test_resources_stay_small():
    files = [p for p in RESOURCES.rglob("*") if p.is_file()]
    assert {"skull_atlas.vtp", "skull_atlas.ctbl", "sample_patient.vtp"} <= {p.name for p in files}
    total = sum(p.stat().st_size for p in files)
    assert total < 6_000_000, f"resources/ is {total / 1e6:.1f} MB"

"""Meshes cleaned where it is safe (issue 20, item 6): patient vertices no face uses are left
out of the matching, and every result is written back in the input's vertex order."""

from __future__ import annotations

import numpy as np
import pytest

from atlasseg.core.mesh import LabelledMesh
from atlasseg.core.runs.pipeline import segment
from atlasseg.core.runs.validate import CaseSpec, make_case


@pytest.fixture(scope="module")
def runs(small_atlas):
    """(clean patient, its result, the patient with an unused twin before every vertex, its result)."""
    patient = make_case(small_atlas, CaseSpec(seed=3, deform=0.08, patient_points=6000)).patient
    clean = segment(small_atlas, patient)
    n = patient.n_points
    points = np.repeat(patient.points, 2, axis=0)  # vertex 2i: an unused twin of vertex 2i + 1
    doubled = LabelledMesh(points, 2 * patient.faces + 1, np.zeros(2 * n, dtype=np.int32), patient.table)
    return patient, clean, doubled, segment(small_atlas, doubled)


@pytest.mark.slow
def test_every_vertex_with_an_unused_duplicate_agrees_with_the_clean_mesh(runs):
    patient, clean, doubled, dup = runs
    assert dup.mesh.n_points == doubled.n_points
    np.testing.assert_array_equal(dup.mesh.faces, doubled.faces)
    np.testing.assert_array_equal(dup.mesh.points, doubled.points)
    used = dup.mesh.labels[1::2]
    agreement = float(np.mean(used == clean.mesh.labels))
    assert agreement >= 0.97, agreement
    # the used vertices are the clean mesh, in its order: the same run, the same labels (with
    # the unused twins matched, 0.9987 of them agreed here and the probe lost 6 bones)
    np.testing.assert_array_equal(used, clean.mesh.labels)
    np.testing.assert_array_equal(dup.mesh.labels[0::2], used)  # a twin takes its used vertex's label
    assert set(np.unique(used)) == set(np.unique(clean.mesh.labels))  # no bone lost
    for key in ("confidence", "distance"):
        np.testing.assert_array_equal(dup.mesh.point_data[key][0::2], dup.mesh.point_data[key][1::2])
    assert dup.warnings[0].startswith(f"{patient.n_points} patient vertices are used by no face")
    assert not any("used by no face" in w for w in clean.warnings)


@pytest.mark.slow
def test_stages_transfer_and_normals_are_on_the_input_vertices(runs):
    _, clean, doubled, dup = runs
    assert list(dup.stages) == list(clean.stages)
    for name, stage in dup.stages.items():
        assert stage.patient_labels.shape == (doubled.n_points,), name
        np.testing.assert_array_equal(stage.patient_labels[1::2], clean.stages[name].patient_labels)
    assert dup.transfer.labels.shape == dup.transfer.confidence.shape == (doubled.n_points,)
    assert dup.patient_normals.shape == (doubled.n_points, 3)
    report = dup.report()
    assert report["patient"]["points"] == doubled.n_points
    assert sum(d["vertices"] for d in report["labels"]) == doubled.n_points

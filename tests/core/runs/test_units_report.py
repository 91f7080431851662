"""A run keeps the patient's length unit (issue 22, item 5): the labelled patient carries it,
the report states it (``patient.units``, null when the file did not say), and the written
result mesh stores it again."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from atlasseg.core.io import read_mesh
from atlasseg.core.runs.outputs import build_report, write_outputs
from atlasseg.core.runs.params import SegmentParams
from atlasseg.core.runs.pipeline import segment
from atlasseg.core.runs.validate import CaseSpec, make_case


@pytest.fixture(scope="module")
def case(small_atlas):
    return make_case(small_atlas, CaseSpec(seed=3, deform=0.04, patient_points=3000))


@pytest.mark.slow
def test_the_result_and_its_report_keep_mm(small_atlas, case, tmp_path):
    patient = replace(case.patient, units="mm")
    result = segment(small_atlas, patient, SegmentParams(seed=2))
    assert result.mesh.units == "mm"
    report = build_report(result, atlas_path="a.vtp", patient_path="p.vtp", output="out.vtp")
    assert report["patient"]["units"] == "mm"
    out, rep = tmp_path / "out.vtp", tmp_path / "out.json"
    write_outputs(result, out, report, rep)
    assert read_mesh(out).units == "mm"
    assert json.loads(rep.read_text())["patient"]["units"] == "mm"


@pytest.mark.slow
def test_a_patient_of_unknown_unit_says_so(small_atlas, case):
    assert case.patient.units == ""
    result = segment(small_atlas, case.patient, SegmentParams(seed=2))
    assert result.mesh.units == "" and result.report()["patient"]["units"] is None

"""Atlas structures absent from the patient: detected, left out, listed; --exclude-labels."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from atlasseg.core.errors import ConfigError
from atlasseg.core.labels.transfer import AbsentParams, absent_labels
from atlasseg.core.runs.params import SegmentParams
from atlasseg.core.runs.pipeline import resolve_labels, segment
from atlasseg.core.runs.validate import CaseSpec, make_case

pytestmark = pytest.mark.slow


def _lower_jaw(table) -> set[int]:
    return {lab.id for lab in table if lab.name.lower() in ("mandible", "lower teeth")}


@pytest.fixture(scope="module")
def cranium(small_atlas):
    """A synthetic cranium: the atlas re-meshed, deformed, posed, without its mandible."""
    return make_case(small_atlas, CaseSpec(seed=3, deform=0.08, missing="mandible", patient_points=8000))


@pytest.fixture(scope="module")
def whole(small_atlas):
    return make_case(small_atlas, CaseSpec(seed=4, deform=0.08, patient_points=8000))


@pytest.fixture(scope="module")
def whole_result(small_atlas, whole):
    return segment(small_atlas, whole.patient)


def test_cranium_gets_no_mandible_or_lower_teeth(small_atlas, cranium):
    jaw = _lower_jaw(small_atlas.table)
    assert len(jaw) == 2 and not np.isin(cranium.truth, list(jaw)).any()
    result = segment(small_atlas, cranium.patient)
    assert not np.isin(result.mesh.labels, list(jaw)).any()
    assert set(result.absent_labels) == jaw
    assert all(result.coverage[i] < 0.1 for i in jaw)
    assert np.mean(result.mesh.labels == cranium.truth) > 0.9
    report = result.report()
    assert {a["name"].lower() for a in report["absent_labels"]} == {"mandible", "lower teeth"}
    json.dumps(report)  # JSON-able
    assert any("without a patient counterpart" in w for w in result.warnings)
    # with the detection off (the same warp), some vertices get lower-jaw labels
    off = SegmentParams()
    off = replace(off, transfer=replace(off.transfer, absent=AbsentParams(enabled=False)))
    plain = segment(small_atlas, cranium.patient, off)
    np.testing.assert_array_equal(plain.stages["labels"].atlas_points, result.stages["labels"].atlas_points)
    assert plain.absent_labels == () and plain.coverage == {}
    assert plain.report()["absent_labels"] == []
    assert np.isin(plain.mesh.labels, list(jaw)).sum() > 0
    assert not any("without a patient counterpart" in w for w in plain.warnings)


def test_whole_skull_keeps_every_label(small_atlas, whole, whole_result):
    jaw = _lower_jaw(small_atlas.table)
    result = whole_result
    assert result.absent_labels == () and result.report()["absent_labels"] == []
    for lid in jaw:
        truth = np.sum(whole.truth == lid)
        assert np.sum(result.mesh.labels == lid) > 0.8 * truth
    assert min(result.coverage.values()) > 0.2


def test_exclude_labels_by_name_or_id(small_atlas, whole, whole_result):
    jaw = _lower_jaw(small_atlas.table)
    assert resolve_labels(small_atlas.table, ["MANDIBLE", str(max(jaw))]) == tuple(sorted(jaw))
    with pytest.raises(ConfigError, match="no label 'tail'"):
        resolve_labels(small_atlas.table, ["tail"])
    params = SegmentParams()
    params = replace(params, transfer=replace(params.transfer, exclude_labels=("mandible", "lower teeth")))
    result = segment(small_atlas, whole.patient, params)
    np.testing.assert_array_equal(
        result.stages["labels"].atlas_points, whole_result.stages["labels"].atlas_points
    )  # the same warp
    assert np.isin(whole_result.mesh.labels, list(jaw)).sum() > 0
    assert not np.isin(result.mesh.labels, list(jaw)).any()
    assert set(result.excluded_labels) == jaw and result.absent_labels == ()
    assert {e["name"].lower() for e in result.report()["excluded_labels"]} == {
        "mandible",
        "lower teeth",
    }
    assert result.mesh.labels.min() > 0  # their vertices went to the neighbouring labels


def test_exclude_labels_flag(small_atlas, whole, tmp_path):
    from atlasseg.core.cli import main
    from atlasseg.core.io import write_mesh

    atlas_path, patient_path = tmp_path / "atlas.vtp", tmp_path / "patient.vtp"
    write_mesh(small_atlas, atlas_path)
    write_mesh(whole.patient, patient_path)
    out, rep = tmp_path / "out.vtp", tmp_path / "r.json"
    assert (
        main(
            [
                "segment",
                str(atlas_path),
                str(patient_path),
                "-o",
                str(out),
                "--report",
                str(rep),
                "--exclude-labels",
                "mandible,lower teeth",
                "--threads",
                "1",
                "-q",
                "--preset",
                "fast",
            ]
        )
        == 0
    )
    report = json.loads(rep.read_text())
    assert {e["name"].lower() for e in report["excluded_labels"]} == {"mandible", "lower teeth"}
    assert all(lab["name"].lower() not in ("mandible", "lower teeth") for lab in report["labels"])
    assert (
        main(
            [
                "segment",
                str(atlas_path),
                str(patient_path),
                "-o",
                str(out),
                "--exclude-labels",
                "tail",
                "-q",
            ]
        )
        == 2
    )


def test_absent_labels_rule():
    cov = {1: 0.9, 2: 0.01, 3: 0.2}
    assert absent_labels(cov) == (2,)
    assert absent_labels(cov, AbsentParams(min_coverage=0.5)) == (2, 3)
    assert absent_labels(cov, AbsentParams(enabled=False)) == ()
    assert absent_labels({1: 0.0, 2: 0.0}) == ()  # never every label

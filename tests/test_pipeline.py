"""The pipeline generator, the segment CLI contract, cancellation and validation."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from atlasseg.core.errors import MissingLabelsError
from atlasseg.core.io import read_mesh, write_mesh
from atlasseg.core.params import SegmentParams
from atlasseg.core.pipeline import STAGES, StageResult, iter_segment, segment
from atlasseg.core.progress import Progress
from atlasseg.core.validate import CaseSpec, make_case
from tests.conftest import ROOT


@pytest.fixture(scope="module")
def case(small_atlas):
    return make_case(small_atlas, CaseSpec(seed=3, deform=0.08, patient_points=8000))


def test_stages_in_order_and_labels_everywhere(small_atlas, case):
    events = list(iter_segment(small_atlas, case.patient, SegmentParams()))
    stages = [e.stage for e in events if isinstance(e, StageResult)]
    assert stages == list(STAGES)
    assert all(0.0 <= e.fraction <= 1.0 for e in events if isinstance(e, Progress))
    result = segment(small_atlas, case.patient)
    assert set(result.stages) == set(STAGES)
    labels = result.mesh.labels
    assert labels.shape == (case.patient.n_points,) and labels.min() > 0
    np.testing.assert_array_equal(result.mesh.points, case.patient.points)
    acc = np.mean(labels == case.truth)
    rigid_acc = np.mean(result.stages["rigid"].patient_labels == case.truth)
    assert acc > 0.9, acc
    assert acc >= rigid_acc - 0.002
    conf = result.mesh.point_data["confidence"]
    assert conf.dtype == np.float32 and 0 <= conf.min() and conf.max() <= 1


def test_deterministic(small_atlas, case):
    a = segment(small_atlas, case.patient, SegmentParams(seed=5))
    b = segment(small_atlas, case.patient, SegmentParams(seed=5))
    np.testing.assert_array_equal(a.mesh.labels, b.mesh.labels)
    np.testing.assert_allclose(a.rigid.matrix, b.rigid.matrix)


def test_cancel_between_steps(small_atlas, case):
    gen = iter_segment(small_atlas, case.patient)
    seen = []
    for event in gen:
        seen.append(event)
        if isinstance(event, StageResult) and event.stage == "rigid":
            gen.close()
            break
    assert not any(isinstance(e, StageResult) and e.stage == "labels" for e in seen)
    with pytest.raises(StopIteration):
        next(gen)


def test_atlas_without_labels(small_atlas, case):
    bare = small_atlas.with_labels(np.zeros(small_atlas.n_points, dtype=np.int32))
    with pytest.raises(MissingLabelsError, match="atlas-from-parts"):
        segment(bare, case.patient)


def _cli(*args, check=True):
    out = subprocess.run([sys.executable, "-m", "atlasseg", *map(str, args)], capture_output=True,
                         text=True, cwd=ROOT)
    if check and out.returncode != 0:
        raise AssertionError(out.stderr)
    return out


def test_segment_cli_contract(tmp_path, small_atlas, case):
    atlas_path = tmp_path / "atlas.vtp"
    patient_path = tmp_path / "patient.ply"
    write_mesh(small_atlas, atlas_path)
    write_mesh(case.patient, patient_path)
    out = tmp_path / "out.vtp"
    report = tmp_path / "r.json"
    stages = tmp_path / "stages"
    _cli("segment", atlas_path, patient_path, "-o", out, "--report", report, "--stages-dir", stages,
         "--seed", 1, "-q")
    result = read_mesh(out)
    patient = read_mesh(patient_path)
    np.testing.assert_array_equal(result.points, patient.points)  # input vertex order kept
    np.testing.assert_array_equal(result.faces, patient.faces)
    assert result.labels.dtype == np.int32 and result.labels.min() > 0
    assert result.point_data["confidence"].dtype == np.float32
    assert result.point_data["distance"].dtype == np.float32
    assert result.table == small_atlas.table
    rep = json.loads(report.read_text())
    for key in ("params", "timings_s", "rigid", "elastic", "labels"):
        assert key in rep
    assert rep["params"]["seed"] == 1
    assert rep["elastic"]["n_control"] > 0
    assert sum(lab["vertices"] for lab in rep["labels"]) == patient.n_points
    for name in ("atlas_rigid.vtp", "atlas_elastic.vtp", "patient_none.vtp", "patient_rigid.vtp",
                 "patient_elastic.vtp", "patient_final.vtp"):
        assert (stages / name).exists(), name
    aligned = read_mesh(stages / "atlas_rigid.vtp")
    assert aligned.n_points == small_atlas.n_points


def test_segment_cli_bad_inputs(tmp_path, small_atlas, case):
    atlas_path = tmp_path / "atlas.vtp"
    write_mesh(small_atlas, atlas_path)
    bare = tmp_path / "bare.vtp"
    write_mesh(case.patient, bare)
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"rigid": {"no_such_key": 1}}))
    for args, needle in [
        ((bare, bare, "-o", tmp_path / "o.vtp"), "label"),
        ((atlas_path, tmp_path / "missing.vtp", "-o", tmp_path / "o.vtp"), "no such file"),
        ((atlas_path, bare, "-o", tmp_path / "o.vtp", "--config", cfg), "no_such_key"),
        ((atlas_path, bare, "-o", tmp_path / "nodir" / "o.vtp"), "does not exist"),
    ]:
        out = _cli("segment", *args, check=False)
        assert out.returncode == 2
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], out.stderr
        assert "Traceback" not in out.stderr
    assert not (tmp_path / "o.vtp").exists()


def test_evaluate_and_render_cli(tmp_path, small_atlas, case):
    truth = tmp_path / "truth.vtp"
    write_mesh(case.patient.with_labels(case.truth, small_atlas.table), truth)
    out = _cli("evaluate", truth, truth)
    assert "accuracy        1.0000" in out.stdout
    png = tmp_path / "t.png"
    _cli("render", truth, "-o", png)
    assert png.stat().st_size > 1000

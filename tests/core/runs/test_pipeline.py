"""The pipeline generator, the segment CLI contract, cancellation and validation."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from atlasseg.core.errors import MissingLabelsError
from atlasseg.core.io import read_mesh, write_mesh
from atlasseg.core.progress import Progress
from atlasseg.core.runs.params import SegmentParams
from atlasseg.core.runs.pipeline import STAGES, StageResult, iter_segment, segment
from atlasseg.core.runs.validate import CaseSpec, make_case
from tests.helpers import ROOT


@pytest.fixture(scope="module")
def case(small_atlas):
    return make_case(small_atlas, CaseSpec(seed=3, deform=0.08, patient_points=8000))


@pytest.mark.slow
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


@pytest.mark.slow
def test_deterministic(small_atlas, case):
    a = segment(small_atlas, case.patient, SegmentParams(seed=5))
    b = segment(small_atlas, case.patient, SegmentParams(seed=5))
    np.testing.assert_array_equal(a.mesh.labels, b.mesh.labels)
    np.testing.assert_allclose(a.rigid.matrix, b.rigid.matrix)


@pytest.mark.slow
def test_given_patient_geometry_gives_the_same_result(small_atlas, case):
    """The CLI computes the patient's geometry while it imports; passing it is the same as
    the pipeline computing it, and one of another mesh is refused."""
    from atlasseg.core.errors import AtlassegError
    from atlasseg.core.geometry import SurfaceGeometry

    p = case.patient
    a = segment(small_atlas, p, SegmentParams(seed=5))
    b = segment(
        small_atlas,
        p,
        SegmentParams(seed=5),
        patient_geometry=SurfaceGeometry.of(p.points, p.faces),
    )
    np.testing.assert_array_equal(a.mesh.labels, b.mesh.labels)
    np.testing.assert_array_equal(a.patient_normals, b.patient_normals)
    other = SurfaceGeometry.of(small_atlas.points, small_atlas.faces)
    with pytest.raises(AtlassegError, match="surface geometry is for"):
        segment(small_atlas, p, patient_geometry=other)


@pytest.mark.slow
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
    out = subprocess.run(
        [sys.executable, "-m", "atlasseg", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    if check and out.returncode != 0:
        raise AssertionError(out.stderr)
    return out


@pytest.mark.slow
def test_segment_cli_contract(tmp_path, small_atlas, case):
    atlas_path = tmp_path / "atlas.vtp"
    patient_path = tmp_path / "patient.ply"
    write_mesh(small_atlas, atlas_path)
    write_mesh(case.patient, patient_path)
    out = tmp_path / "out.vtp"
    report = tmp_path / "r.json"
    stages = tmp_path / "stages"
    _cli(
        "segment",
        atlas_path,
        patient_path,
        "-o",
        out,
        "--report",
        report,
        "--stages-dir",
        stages,
        "--seed",
        1,
        "-q",
    )
    result = read_mesh(out)
    patient = read_mesh(patient_path)
    np.testing.assert_array_equal(result.points, patient.points)  # input vertex order kept
    np.testing.assert_array_equal(result.faces, patient.faces)
    assert result.labels.dtype == np.int32 and result.labels.min() > 0
    assert result.point_data["confidence"].dtype == np.float32
    assert result.point_data["distance"].dtype == np.float32
    # the atlas's bones, and the result's label 0 "other" (core.mesh.LabelTable.other)
    assert result.table == small_atlas.table.with_other()
    assert result.table.other is not None and result.table.other.name == "other"
    rep = json.loads(report.read_text())
    for key in ("params", "timings_s", "rigid", "elastic", "labels"):
        assert key in rep
    assert rep["params"]["seed"] == 1
    assert rep["elastic"]["n_control"] > 0
    assert sum(lab["vertices"] for lab in rep["labels"]) == patient.n_points
    for name in (
        "atlas_rigid.vtp",
        "atlas_elastic.vtp",
        "patient_none.vtp",
        "patient_rigid.vtp",
        "patient_elastic.vtp",
        "patient_final.vtp",
    ):
        assert (stages / name).exists(), name
    aligned = read_mesh(stages / "atlas_rigid.vtp")
    assert aligned.n_points == small_atlas.n_points


@pytest.mark.slow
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


@pytest.mark.slow
def test_evaluate_and_render_cli(tmp_path, small_atlas, case):
    truth = tmp_path / "truth.vtp"
    write_mesh(case.patient.with_labels(case.truth, small_atlas.table), truth)
    out = _cli("evaluate", truth, truth)
    assert "accuracy        1.0000" in out.stdout
    png = tmp_path / "t.png"
    _cli("render", truth, "-o", png)
    assert png.stat().st_size > 1000


def _ct_like(case, small_atlas, depth: float = 0.03, n_specks: int = 30):
    """The synthetic patient as a CT isosurface has it: plus an inner shell (the inner
    cortex) ``depth`` RMS radii under the parietal bones, reversed, and specks in the
    cranial cavity. Returns (mesh, truth of the outer surface, inner-shell slice, specks slice)."""
    from atlasseg.core.mesh import LabelledMesh
    from atlasseg.core.runs.pipeline import outward_normals

    pat = case.patient
    normals = outward_normals(pat.points, pat.faces)
    centred = pat.points - pat.points.mean(axis=0)
    radius = float(np.sqrt(np.mean(np.sum(centred**2, axis=1))))
    ids = [lab.id for lab in small_atlas.table if "parietal" in lab.name.lower()]
    shell = np.isin(case.truth, ids)
    new_id = np.full(pat.n_points, -1)
    new_id[shell] = pat.n_points + np.arange(shell.sum())
    inner_faces = new_id[pat.faces[shell[pat.faces].all(axis=1)]][:, ::-1]
    rng = np.random.default_rng(5)
    tet = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], float) * 0.01 * radius
    tet_faces = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])
    base = pat.n_points + int(shell.sum())
    specks = [pat.points.mean(axis=0) + rng.normal(size=3) * 0.3 * radius + tet for _ in range(n_specks)]
    points = np.vstack([pat.points, pat.points[shell] - depth * radius * normals[shell], *specks])
    faces = np.vstack([pat.faces, inner_faces] + [tet_faces + base + 4 * i for i in range(n_specks)])
    return (
        LabelledMesh(points, faces),
        case.truth,
        slice(pat.n_points, base),
        slice(base, len(points)),
        case.truth[shell],
    )


@pytest.mark.slow
def test_ct_like_surface_rms_and_labels(small_atlas, case):
    mesh, truth, inner, specks, inner_truth = _ct_like(case, small_atlas)
    result = segment(small_atlas, mesh)
    labels = result.mesh.labels
    n_out = case.patient.n_points
    # the warp helped, measured on the trimmed matches the fit used (the inner shell and
    # the specks are trimmed away, so they do not hide it)
    assert result.elastic.rms_after < 0.6 * result.elastic.rms_before
    assert np.mean(labels[:n_out] == truth) > 0.95
    assert np.mean(labels[inner] == inner_truth) > 0.95
    assert result.transfer.n_uncertain <= (specks.stop - specks.start) + 0.01 * n_out
    assert result.absent_labels == ()


def test_inner_shell_is_labelled_with_confidence_specks_stay_uncertain(small_atlas):
    """Transfer alone, the atlas as its own warp: the patient is the atlas surface plus an
    inner shell 2 % of the radius under it (inside the bone) and specks in the cavity."""
    from dataclasses import replace

    from atlasseg.core.labels.transfer import TransferParams, transfer_labels
    from atlasseg.core.mesh import LabelledMesh
    from atlasseg.core.runs.pipeline import outward_normals

    atlas_case = type(
        "C",
        (),
        {
            "patient": LabelledMesh(small_atlas.points, small_atlas.faces),
            "truth": small_atlas.labels,
        },
    )
    mesh, _truth, inner, specks, inner_truth = _ct_like(atlas_case, small_atlas, depth=0.02)
    rng = np.random.default_rng(1)
    pts = mesh.points + rng.normal(scale=0.02, size=mesh.points.shape)
    # a CT surface is much finer than its cortex is thick; the 6k test atlas is not, so the
    # cutoff here rests on the residuals only
    params = TransferParams(cutoff=replace(TransferParams().cutoff, edge_factor=0.0))
    normals = outward_normals(small_atlas.points, small_atlas.faces)
    on = transfer_labels(
        small_atlas.points,
        small_atlas.labels,
        pts,
        mesh.faces,
        params=params,
        source_normals=normals,
    )
    off = transfer_labels(
        small_atlas.points,
        small_atlas.labels,
        pts,
        mesh.faces,
        params=replace(params, inner=replace(params.inner, enabled=False)),
        source_normals=normals,
    )
    n_inner = inner.stop - inner.start
    n_specks = specks.stop - specks.start
    assert off.n_uncertain > 0.9 * n_inner  # the shell is beyond the cutoff ...
    assert on.n_inner > 0.9 * n_inner  # ... but behind the labelled surface
    assert on.n_uncertain <= n_specks + 0.1 * n_inner  # what stays uncertain: the specks
    assert np.all(on.distance[specks] > on.cutoff)
    assert np.mean(on.labels[inner] == inner_truth) > 0.9
    assert np.median(on.confidence[inner]) > 0.5
    # without the rule the shell is uncertain and filled; its filled labels are right, and the
    # uncertain flag (likely wrong) is about the labels, not the distance: it stays off
    assert np.mean(off.labels[inner] == inner_truth) > 0.9
    assert np.mean(off.confidence[inner] < params.confidence.flag_below) < 0.05


def test_signed_volume_of_a_tetrahedron_in_chunks():
    from atlasseg.core.runs.pipeline import outward_normals, signed_volume

    pts = np.array([[0.0, 0, 0], [2, 0, 0], [0, 3, 0], [0, 0, 4]]) + [10.0, -5.0, 7.0]
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])  # outward
    assert signed_volume(pts, faces) == pytest.approx(24.0)  # 6 x (2 * 3 * 4 / 6)
    assert signed_volume(pts, faces, chunk=1) == pytest.approx(24.0)
    assert signed_volume(pts, faces[:, ::-1], chunk=3) == pytest.approx(-24.0)
    normals = np.ones((4, 3))
    np.testing.assert_array_equal(outward_normals(pts, faces[:, ::-1], normals), -normals)
    np.testing.assert_array_equal(outward_normals(pts, faces, normals), normals)
    # from the face normals (the pipeline's shared patient geometry): the same volumes
    from atlasseg.core.geometry import face_normals

    for f in (faces, faces[:, ::-1]):
        for chunk in (1, 3, 500_000):
            assert signed_volume(pts, f, chunk=chunk, face_normals_=face_normals(pts, f)) == pytest.approx(
                signed_volume(pts, f), rel=1e-12
            )


def test_patient_geometry_equals_the_separate_computations(small_atlas):
    from atlasseg.core.geometry import vertex_normals
    from atlasseg.core.graph import vertex_areas
    from atlasseg.core.runs.pipeline import SurfaceGeometry, signed_volume

    g = SurfaceGeometry.of(small_atlas.points, small_atlas.faces)
    np.testing.assert_allclose(g.normals, vertex_normals(small_atlas.points, small_atlas.faces), atol=1e-12)
    np.testing.assert_allclose(g.areas, vertex_areas(small_atlas.points, small_atlas.faces), rtol=1e-12)
    assert g.volume == pytest.approx(signed_volume(small_atlas.points, small_atlas.faces), rel=1e-9)
    assert g.volume > 0


@pytest.mark.slow
def test_pose_free_work_on_a_thread_gives_the_same_result(small_atlas, case):
    """With two threads the control points, the patient's elastic side and its graph are
    made on a thread while the rigid stage runs; with one, in line. Same segmentation."""
    from atlasseg.core.threads import limit_threads

    with limit_threads(1):
        serial = segment(small_atlas, case.patient, SegmentParams(seed=5))
    with limit_threads(2):
        ahead = segment(small_atlas, case.patient, SegmentParams(seed=5))
    np.testing.assert_array_equal(serial.mesh.labels, ahead.mesh.labels)
    np.testing.assert_allclose(serial.elastic.warped_points, ahead.elastic.warped_points, atol=1e-9)
    assert serial.elastic.message == ahead.elastic.message


def test_a_run_closed_during_the_rigid_stage_leaves_no_thread(small_atlas, case):
    import threading

    from atlasseg.core.threads import limit_threads

    with limit_threads(2):
        gen = iter_segment(small_atlas, case.patient)
        for event in gen:
            if isinstance(event, Progress) and event.stage == "rigid":
                assert any(t.name.startswith("atlasseg-prepare") for t in threading.enumerate())
                gen.close()
                break
    assert not any(t.name.startswith("atlasseg-prepare") for t in threading.enumerate())

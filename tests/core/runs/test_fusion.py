"""Multi-atlas fusion: weighted label vote, dropped atlases, robust landmark fusion."""

from __future__ import annotations

import numpy as np
import pytest

from atlasseg.core.errors import AtlassegError
from atlasseg.core.io.markups import read_landmarks
from atlasseg.core.landmarks import attach_landmarks, evaluate_landmarks
from atlasseg.core.mesh import LabelledMesh
from atlasseg.core.runs.fusion import (
    AtlasRun,
    FusionParams,
    choose_atlases,
    fuse_points,
    geometric_median,
    segment_multi,
    vote_labels,
    vote_weights,
)
from atlasseg.core.runs.validate import CaseSpec, make_case, smooth_deformation
from tests.helpers import RESOURCES


def _grid(n=20):
    x, y = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    pts = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = (
        idx[:-1, :-1].ravel(),
        idx[:-1, 1:].ravel(),
        idx[1:, :-1].ravel(),
        idx[1:, 1:].ravel(),
    )
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)])
    return LabelledMesh(pts, faces, None, has_labels=False)


def _rigid(failed: bool):
    from atlasseg.core.registration.rigid import RigidResult

    return RigidResult(
        np.eye(4),
        np.eye(3),
        np.array([1.0, 0, 0, 0]),
        np.zeros(3),
        1.0,
        1.0,
        1.0,
        1,
        True,
        failed,
        "poor" if failed else "",
    )


def _run(name, labels, distance, *, failed=False, residual=None, agree=1.0):
    n = len(labels)
    from atlasseg.core.mesh import LabelTable

    return AtlasRun(
        name,
        np.asarray(labels, np.int32),
        np.ones(n, np.float32),
        np.asarray(distance, np.float32),
        np.full(n, agree, np.float32),
        float(np.median(distance) if residual is None else residual),
        _rigid(failed),
        failed,
        LabelTable.from_arrays([1, 2], ["a", "b"], [(255, 0, 0), (0, 255, 0)])
        if hasattr(LabelTable, "from_arrays")
        else LabelTable(),
        None,
        (),
        {},
        (),
    )


def test_vote_follows_the_locally_better_atlas():
    patient = _grid()
    n = patient.n_points
    left = patient.points[:, 0] < 10
    # atlas A fits the left half well, B the right half; they disagree everywhere
    a = _run("A", np.full(n, 1), np.where(left, 0.1, 3.0))
    b = _run("B", np.full(n, 2), np.where(left, 3.0, 0.1))
    c = _run("C", np.full(n, 2), np.full(n, 2.5))
    w = vote_weights([a, b, c], patient, smooth_passes=1)
    labels, conf = vote_labels([a, b, c], w)
    far_left = patient.points[:, 0] < 7
    far_right = patient.points[:, 0] > 12
    assert np.all(labels[far_left] == 1) and np.all(labels[far_right] == 2)
    assert conf.min() >= 0.5 - 1e-6 and conf.max() <= 1.0 + 1e-6
    # unanimous vertices are fully confident
    same = [_run(k, np.full(n, 2), np.full(n, 0.2)) for k in "XYZ"]
    _, conf2 = vote_labels(same, vote_weights(same, patient))
    np.testing.assert_allclose(conf2, 1.0, atol=1e-6)


def test_normal_disagreement_lowers_the_weight():
    patient = _grid()
    n = patient.n_points
    good = _run("good", np.full(n, 1), np.full(n, 0.5), agree=1.0)
    flipped = _run("flipped", np.full(n, 2), np.full(n, 0.5), agree=0.1)
    labels, _ = vote_labels([good, flipped], vote_weights([good, flipped], patient))
    assert np.all(labels == 1)


def test_failed_and_far_atlases_are_dropped_but_never_all():
    n = 10
    runs = [
        _run("a", np.ones(n), np.full(n, 1.0)),
        _run("b", np.ones(n), np.full(n, 1.2)),
        _run("c", np.ones(n), np.full(n, 9.0)),
        _run("d", np.ones(n), np.full(n, 0.9), failed=True),
    ]
    used, dropped = choose_atlases(runs, 2.5)
    assert [r.name for r in used] == ["a", "b"]
    assert set(dropped) == {"c", "d"} and "residual" in dropped["c"] and "rigid" in dropped["d"]
    only_bad = [
        _run("x", np.ones(n), np.full(n, 2.0), failed=True),
        _run("y", np.ones(n), np.full(n, 1.0), failed=True),
    ]
    used, dropped = choose_atlases(only_bad, 2.5)
    assert [r.name for r in used] == ["y"] and list(dropped) == ["x"]


def test_fuse_points_rejects_an_outlier():
    rng = np.random.default_rng(0)
    truth = np.array([10.0, -4.0, 2.0])
    preds = truth + rng.normal(scale=0.1, size=(5, 3))
    preds[3] = truth + [8.0, 0, 0]
    for method in ("mean", "median"):
        fused, keep, spread = fuse_points(preds, np.ones(5), floor=0.3, method=method)
        assert not keep[3] and keep.sum() == 4
        assert np.linalg.norm(fused - truth) < 0.15
        assert spread < 0.3
    # at (0.5, 0.5) the four unit vectors to the points cancel: that is the geometric median
    np.testing.assert_allclose(
        geometric_median(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [50, 50, 0.0]])),
        [0.5, 0.5, 0],
        atol=1e-6,
    )


def test_bad_options():
    with pytest.raises(AtlassegError, match="mean' or 'median"):
        FusionParams(landmark_method="mode")
    with pytest.raises(AtlassegError, match="no atlas"):
        segment_multi([], _grid())


@pytest.mark.slow
def test_three_perturbed_atlases_and_a_wrong_one(small_atlas):
    """Three perturbed atlases (other 'individuals') and one wrong atlas (a shrunken copy
    of the skull's face only) on a synthetic patient: the wrong one is dropped, the fused
    labels are at least as accurate as the single atlases on average, landmarks are fused."""
    from tests.helpers import decimated_atlas

    base = decimated_atlas(small_atlas, 3000)
    lm = read_landmarks(RESOURCES / "skull_atlas.mrk.json")
    case = make_case(base, CaseSpec(seed=5, deform=0.06, noise=0.001, patient_points=4000))
    truth_lm = case.true_map(attach_landmarks(base.points, base.faces, lm).positions(base.points, base.faces))
    atlases = []
    for s in range(3):
        warp = smooth_deformation(base.points, 0.04, 200 + s)
        m = LabelledMesh(warp(base.points), base.faces, base.labels, base.table)
        atlases.append((f"perturbed{s}", m, attach_landmarks(m.points, m.faces, lm)))
    front = base.points[:, 1] < np.quantile(base.points[:, 1], 0.15)
    keep = front[base.faces].all(1)
    used_v = np.unique(base.faces[keep])
    remap = -np.ones(base.n_points, dtype=np.int64)
    remap[used_v] = np.arange(len(used_v))
    wrong = LabelledMesh(base.points[used_v], remap[base.faces[keep]], base.labels[used_v], base.table)
    atlases.append(("wrong", wrong, None))
    result = segment_multi(atlases, case.patient, fusion=FusionParams(workers=1))
    fused = result.fusion
    assert result.fused and "wrong" in fused.dropped and set(fused.used) == {"perturbed0", "perturbed1", "perturbed2"}
    assert result.rigid is fused.best.rigid and result.elastic is None and not result.stages
    np.testing.assert_array_equal(result.transfer.labels, result.mesh.labels)
    np.testing.assert_array_equal(result.transfer.confidence, result.mesh.point_data["confidence"])
    assert any("wrong" in w for w in result.warnings)
    fused_acc = float(np.mean(result.mesh.labels == case.truth))
    single = [float(np.mean(r.labels == case.truth)) for r in fused.runs if r.name != "wrong"]
    assert fused_acc >= np.mean(single) - 0.002, (fused_acc, single)
    conf = result.mesh.point_data["confidence"]
    assert 0 <= conf.min() and conf.max() <= 1 and conf.mean() > 0.8
    assert sum(fused.weights.values()) == pytest.approx(1.0)
    ev = evaluate_landmarks(result.landmarks.landmarks, lm.with_points(truth_lm))
    assert ev.matched_by == "label" and len(ev.errors) == len(lm)
    spacing = attach_landmarks(base.points, base.faces, lm).spacing * case.scale
    assert ev.mean < 0.6 * spacing, (ev.mean, spacing)
    assert result.landmarks.spread is not None and np.all(np.isfinite(result.landmarks.spread))
    rep = result.report()
    assert [a["name"] for a in rep["atlases"]] == [
        "perturbed0",
        "perturbed1",
        "perturbed2",
        "wrong",
    ]
    assert rep["dropped"]["wrong"] and rep["landmarks"]["landmarks"] == len(lm)


@pytest.mark.slow
def test_segment_cli_with_a_folder_and_a_list_of_atlases(tmp_path, small_atlas, capsys):
    import json

    from atlasseg.core.cli.main import main
    from atlasseg.core.io import read_mesh, write_mesh
    from atlasseg.core.io.markups import write_landmarks
    from tests.helpers import decimated_atlas

    base = decimated_atlas(small_atlas, 2500)
    lm = read_landmarks(RESOURCES / "skull_atlas.mrk.json")
    anchors = attach_landmarks(base.points, base.faces, lm)
    folder = tmp_path / "atlases"
    folder.mkdir()
    for s in range(2):
        warp = smooth_deformation(base.points, 0.03, 400 + s)
        write_mesh(
            LabelledMesh(warp(base.points), base.faces, base.labels, base.table),
            folder / f"a{s}.vtp",
        )
        write_landmarks(
            lm.with_points(warp(anchors.positions(base.points, base.faces))),
            folder / f"a{s}.mrk.json",
        )
    case = make_case(base, CaseSpec(seed=8, deform=0.05, patient_points=3000))
    write_mesh(case.patient, tmp_path / "p.vtp")
    out = tmp_path / "out.vtp"
    assert (
        main(
            [
                "segment",
                str(folder),
                str(tmp_path / "p.vtp"),
                "-o",
                str(out),
                "-q",
                "--workers",
                "1",
                "--report",
                str(tmp_path / "r.json"),
            ]
        )
        == 0
    )
    assert "2 of 2 atlases voted" in capsys.readouterr().out
    rep = json.loads((tmp_path / "r.json").read_text())
    assert rep["multi_atlas"] and [a["name"] for a in rep["atlases"]] == ["a0", "a1"]
    assert all(a["rigid_rms"] > 0 and 0 < a["weight"] < 1 for a in rep["atlases"])
    assert len(rep["landmarks"]["per_landmark"]) == len(lm)
    assert all("spread" in r for r in rep["landmarks"]["per_landmark"])
    assert read_mesh(out).n_points == case.patient.n_points
    assert len(read_landmarks(tmp_path / "out.mrk.json")) == len(lm)
    listing = tmp_path / "atlases.lst"
    listing.write_text("# two atlases\natlases/a0.vtp\natlases/a1.vtp\n")
    assert (
        main(
            [
                "segment",
                str(listing),
                str(tmp_path / "p.vtp"),
                "-o",
                str(tmp_path / "o2.vtp"),
                "-q",
                "--workers",
                "1",
                "--landmarks-out",
                str(tmp_path / "o2.fcsv"),
            ]
        )
        == 0
    )
    assert len(read_landmarks(tmp_path / "o2.fcsv")) == len(lm)
    capsys.readouterr()
    assert (
        main(
            [
                "segment",
                str(folder),
                str(tmp_path / "p.vtp"),
                "-o",
                str(tmp_path / "o3.vtp"),
                "-q",
                "--landmarks",
                str(folder / "a0.mrk.json"),
            ]
        )
        == 2
    )
    assert "single atlas" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["segment", str(empty), str(tmp_path / "p.vtp"), "-o", str(tmp_path / "o4.vtp")]) == 2
    assert "no mesh file" in capsys.readouterr().err


def test_validate_atlases_option_errors(tmp_path, capsys):
    from atlasseg.core.cli.main import main

    assert main(["validate", "default", "--atlases", "1"]) == 2
    assert "--atlases must be 0 (off) or at least 2" in capsys.readouterr().err


@pytest.mark.slow
def test_validate_rows_for_perturbed_atlases_and_landmarks(small_atlas):
    """validate --atlases: the fused row is at least as accurate as the same perturbed atlases
    one by one, and every row has a landmark error through the true deformation."""
    from atlasseg.core.runs.validate import CaseScore, iter_validate, perturbed_atlases, summarise

    lm = read_landmarks(RESOURCES / "skull_atlas.mrk.json")
    anchors = attach_landmarks(small_atlas.points, small_atlas.faces, lm)
    others = perturbed_atlases(small_atlas, 3, 0.04, seed=1000)
    np.testing.assert_array_equal(others[0].faces, small_atlas.faces)
    assert not np.allclose(others[0].points, others[1].points)
    from atlasseg.core.runs.params import SegmentParams

    scores = [
        s
        for s in iter_validate(
            small_atlas,
            [CaseSpec(seed=3, deform=0.08, patient_points=8000)],
            {"default": SegmentParams()},
            anchors=anchors,
            atlases=others,
        )
        if isinstance(s, CaseScore)
    ]
    by = {s.params_name: s for s in scores}
    assert set(by) == {"default", "default: 3 fused", "default: single perturbed"}
    assert by["default: 3 fused"].accuracy >= by["default: single perturbed"].accuracy
    assert by["default: 3 fused"].accuracy >= by["default"].accuracy - 0.002
    spacing = anchors.spacing
    for s in scores:
        assert 0 < s.extra["landmark_error"] < 0.5 * spacing * 1.5
    assert "lm err" in summarise(scores)


@pytest.mark.slow
def test_worker_processes_give_the_same_result(small_atlas):
    from tests.helpers import decimated_atlas

    base = decimated_atlas(small_atlas, 1500)
    case = make_case(base, CaseSpec(seed=9, deform=0.05, patient_points=2000))
    atlases = []
    for s in range(2):
        warp = smooth_deformation(base.points, 0.03, 500 + s)
        atlases.append((f"a{s}", LabelledMesh(warp(base.points), base.faces, base.labels, base.table), None))
    one = segment_multi(atlases, case.patient, fusion=FusionParams(workers=1))
    two = segment_multi(atlases, case.patient, fusion=FusionParams(workers=2))
    np.testing.assert_array_equal(one.mesh.labels, two.mesh.labels)
    assert one.fusion.weights == pytest.approx(two.fusion.weights)

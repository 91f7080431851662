"""Landmarks on surfaces: attachment, transfer through a known warp, evaluation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from atlasseg.core.io.markups import LandmarkError, LandmarkSet, read_landmarks
from atlasseg.core.landmarks import (
    attach_landmarks,
    barycentric,
    closest_on_surface,
    evaluate_landmarks,
    transfer_landmarks,
)
from atlasseg.core.runs.validate import smooth_deformation
from tests.helpers import RESOURCES


@pytest.fixture(scope="module")
def atlas_landmarks():
    return read_landmarks(RESOURCES / "skull_atlas.mrk.json")


def _random_surface_points(mesh, n, seed):
    rng = np.random.default_rng(seed)
    tri = rng.integers(0, mesh.n_faces, n)
    b = rng.dirichlet(np.ones(3), n)
    return np.einsum("kj,kjd->kd", b, mesh.points[mesh.faces[tri]])


def test_closest_point_and_barycentric_on_a_plane():
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0.0]])
    faces = np.array([[0, 1, 2], [1, 3, 2]])
    q = np.array([[0.2, 0.3, 0.5], [0.9, 0.8, -2.0], [-1.0, -1.0, 0.0]])
    tri, closest, dist = closest_on_surface(pts, faces, q)
    np.testing.assert_allclose(closest, [[0.2, 0.3, 0], [0.9, 0.8, 0], [0, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(dist, [0.5, 2.0, np.sqrt(2)], atol=1e-12)
    b = barycentric(pts, faces, tri, closest)
    np.testing.assert_allclose(np.einsum("kj,kjd->kd", b, pts[faces[tri]]), closest, atol=1e-12)
    assert tri[0] == 0 and tri[1] == 1


@pytest.mark.slow
def test_default_atlas_landmarks_sit_on_the_atlas(small_atlas, atlas_landmarks):
    assert len(atlas_landmarks) >= 12 and {
        "bregma",
        "lambda",
        "nasion",
        "pterion_L",
        "asterion_R",
    } <= set(atlas_landmarks.labels)
    anchors = attach_landmarks(small_atlas.points, small_atlas.faces, atlas_landmarks)
    assert anchors.distance.max() < 1.0 * anchors.spacing  # decimated atlas: within an edge
    np.testing.assert_allclose(anchors.bary.sum(1), 1.0)


@pytest.mark.parametrize("kind", ["similarity", "smooth"])
def test_known_warp_moves_each_landmark_where_expected(small_atlas, kind):
    """Patient = the atlas under a known warp W: each landmark must land on W(landmark)."""
    pts = _random_surface_points(small_atlas, 40, seed=1)
    lms = LandmarkSet(pts, tuple(f"p{i}" for i in range(len(pts))))
    anchors = attach_landmarks(small_atlas.points, small_atlas.faces, lms)
    assert anchors.distance.max() < 1e-9 * anchors.spacing
    if kind == "similarity":
        rot = Rotation.from_euler("xyz", [30, -50, 110], degrees=True).as_matrix()

        def warp(x):
            return 1.7 * x @ rot.T + np.array([5.0, -300.0, 20.0])

        scale = 1.7
    else:
        warp = smooth_deformation(small_atlas.points, 0.08, seed=11)
        scale = 1.0
    warped = warp(small_atlas.points)
    out = transfer_landmarks(anchors, warped, small_atlas.faces, warped, small_atlas.faces)
    err = np.linalg.norm(out.landmarks.points - warp(pts), axis=1)
    assert err.max() < 0.01 * anchors.spacing * scale
    assert out.projection_distance.max() < 1e-6 * anchors.spacing * scale
    assert out.landmarks.labels == lms.labels


@pytest.mark.slow
def _from_stage(result, stage: str, anchors, atlas, patient, **kw):
    """:func:`transfer_landmarks` of ``anchors`` onto ``patient`` by the atlas as ``stage``
    of the pipeline's ``result`` left it (``kw``: the transfer's options)."""
    points = result.stages[stage].atlas_points
    return transfer_landmarks(anchors, points, atlas.faces, patient.points, patient.faces, **kw)


@pytest.mark.slow
def test_transfer_through_the_pipeline(small_atlas, atlas_landmarks):
    """Synthetic patient with landmark truth through the true deformation."""
    from atlasseg.core.runs.pipeline import segment
    from atlasseg.core.runs.validate import CaseSpec, make_case

    case = make_case(small_atlas, CaseSpec(seed=4, deform=0.06, noise=0.0, patient_points=7000))
    anchors = attach_landmarks(small_atlas.points, small_atlas.faces, atlas_landmarks)
    truth = case.true_map(anchors.positions(small_atlas.points, small_atlas.faces))
    result = segment(small_atlas, case.patient, landmarks=anchors)
    out = _from_stage(result, "labels", anchors, small_atlas, case.patient)
    # the pipeline's transfer (on a thread, alongside the labels) is the same transfer
    np.testing.assert_array_equal(result.landmarks.landmarks.points, out.landmarks.points)
    assert result.landmarks.extra == out.extra and result.timings["landmarks"] > 0
    assert segment(small_atlas, case.patient).landmarks is None
    ev = evaluate_landmarks(out.landmarks, atlas_landmarks.with_points(truth))
    spacing = anchors.spacing * case.scale
    rigid_only = _from_stage(result, "rigid", anchors, small_atlas, case.patient, refine=None)
    ev_rigid = evaluate_landmarks(rigid_only.landmarks, atlas_landmarks.with_points(truth))
    assert ev.mean < 0.5 * spacing, (ev.mean, spacing)
    assert ev.mean < 0.6 * ev_rigid.mean  # the elastic stage carries the landmarks too


def test_far_landmark_is_an_error_and_near_one_a_warning(small_atlas):
    c = small_atlas.points.mean(0)
    top = small_atlas.points[np.argmax(small_atlas.points[:, 2])]
    h = attach_landmarks(small_atlas.points, small_atlas.faces, LandmarkSet(top[None], ("x",))).spacing
    near = attach_landmarks(small_atlas.points, small_atlas.faces, LandmarkSet((top + [0, 0, 5 * h])[None], ("up",)))
    assert near.warnings and "vertex spacings" in near.warnings[0]
    with pytest.raises(LandmarkError, match=r"'far' is .* from the atlas surface") as info:
        attach_landmarks(
            small_atlas.points,
            small_atlas.faces,
            LandmarkSet(np.array([top, c + [0, 0, 1e4]]), ("ok", "far")),
        )
    assert "\n" not in str(info.value)


def test_evaluate_by_label_and_by_order():
    truth = LandmarkSet(np.array([[0, 0, 0], [1, 0, 0], [0, 2, 0], [5, 5, 5.0]]), ("a", "b", "c", "d"))
    pred = LandmarkSet(np.array([[0, 3, 0], [1, 0, 1], [0, 0, 0.5], [9, 9, 9.0]]), ("c", "b", "a", "zz"))
    ev = evaluate_landmarks(pred, truth)
    assert ev.matched_by == "label" and ev.labels == ("a", "b", "c")
    np.testing.assert_allclose(ev.errors, [0.5, 1.0, 1.0])
    assert ev.unmatched_pred == ("zz",) and ev.unmatched_truth == ("d",)
    assert ev.mean == pytest.approx(2.5 / 3) and ev.median == 1.0 and ev.max == 1.0
    assert ev.p90 == pytest.approx(1.0)
    unnamed = LandmarkSet(truth.points + [[3, 4, 0]], ("",) * 4)
    by_order = evaluate_landmarks(unnamed, truth)
    assert by_order.matched_by == "order"
    np.testing.assert_allclose(by_order.errors, 5.0)
    with pytest.raises(LandmarkError, match="cannot match"):
        evaluate_landmarks(LandmarkSet(np.zeros((2, 3)), ("", "")), truth)


# ---------------------------------------------------------------------------------------
# command line: segment --landmarks / sidecar, evaluate-landmarks
# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cli_case(tmp_path_factory, small_atlas, atlas_landmarks):
    from atlasseg.core.io import write_mesh
    from atlasseg.core.io.markups import write_landmarks
    from atlasseg.core.runs.validate import CaseSpec, make_case
    from tests.helpers import decimated_atlas

    d = tmp_path_factory.mktemp("lmcli")
    atlas = decimated_atlas(small_atlas, 3000)
    write_mesh(atlas, d / "atlas.vtp")
    write_landmarks(atlas_landmarks, d / "atlas.mrk.json", system="RAS")
    case = make_case(atlas, CaseSpec(seed=2, deform=0.05, patient_points=4000))
    write_mesh(case.patient, d / "patient.vtp")
    anchors = attach_landmarks(atlas.points, atlas.faces, atlas_landmarks)
    write_landmarks(
        atlas_landmarks.with_points(case.true_map(anchors.positions(atlas.points, atlas.faces))),
        d / "truth.fcsv",
    )
    return d, atlas, case, anchors


def _segment(d, out, *extra) -> int:
    """The exit status of ``atlasseg segment`` of :func:`cli_case`'s atlas and patient (in
    ``d``) into ``out``, quiet, then ``extra``."""
    from atlasseg.core.cli.main import main

    return main(["segment", str(d / "atlas.vtp"), str(d / "patient.vtp"), "-o", str(out), "-q", *map(str, extra)])


@pytest.mark.slow
def test_segment_writes_landmarks_beside_out(cli_case, capsys):
    import json

    from atlasseg.core.cli.main import main

    d, _atlas, case, anchors = cli_case
    assert _segment(d, d / "out.vtp", "--report", d / "r.json") == 0
    out = read_landmarks(d / "out.mrk.json")
    assert out.coordinate_system == "RAS" and len(out) == len(anchors)  # the atlas landmarks' system
    assert json.loads((d / "out.mrk.json").read_text())["markups"][0]["coordinateSystem"] == "RAS"
    rep = json.loads((d / "r.json").read_text())
    assert rep["landmarks"]["file"] == str(d / "out.mrk.json")
    assert len(rep["landmarks"]["per_landmark"]) == len(anchors)
    assert all(r["projection_distance"] >= 0 for r in rep["landmarks"]["per_landmark"])
    capsys.readouterr()
    assert (
        main(
            [
                "evaluate-landmarks",
                str(d / "out.mrk.json"),
                str(d / "truth.fcsv"),
                "--csv",
                str(d / "e.csv"),
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "matched by label" in text and "p90" in text
    rows = (d / "e.csv").read_text().splitlines()
    assert rows[0] == "label,error,dx,dy,dz" and len(rows) == len(anchors) + 1
    ev = evaluate_landmarks(out, read_landmarks(d / "truth.fcsv"))
    assert ev.mean < 0.5 * anchors.spacing * case.scale


@pytest.mark.slow
def test_segment_config_switches_the_refinement(cli_case):
    # the config's `landmarks` section reaches the CLI's transfer: off, the report says so
    # and the landmarks are the plain warped-atlas ones on the surface
    import json

    d, _atlas, _case, _anchors = cli_case
    # the config is not named like the report: an output may never overwrite an input
    (d / "refine_off.json").write_text(json.dumps({"landmarks": {"enabled": False}}))
    for name, extra in (("on", []), ("off", ["--config", str(d / "refine_off.json")])):
        assert _segment(d, d / f"{name}.vtp", "--report", d / f"{name}.json", *extra) == 0
    on, off = (json.loads((d / f"{n}.json").read_text())["landmarks"]["refinement"] for n in ("on", "off"))
    assert on["applied"] is True and off == {"applied": False}
    assert not np.allclose(read_landmarks(d / "on.mrk.json").points, read_landmarks(d / "off.mrk.json").points)


def test_landmark_cli_errors_are_one_line(cli_case, capsys, tmp_path):
    from atlasseg.core.cli.main import main

    d, _atlas, _case, _anchors = cli_case
    far = tmp_path / "far.csv"
    far.write_text("label,x,y,z\nbregma,0,0,1e6\n")
    out = tmp_path / "o.vtp"
    assert _segment(d, out, "--landmarks", far) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("atlasseg: error:") and "from the atlas" in err and "\n" not in err
    assert not out.exists() and list(tmp_path.iterdir()) == [far]  # nothing written
    assert _segment(d, out, "--landmarks-out", tmp_path / "x.txt") == 2
    assert "unknown landmark format" in capsys.readouterr().err
    bad = tmp_path / "bad.mrk.json"
    bad.write_text('{"@schema": "x", "markups": []}')
    assert main(["evaluate-landmarks", str(bad), str(d / "truth.fcsv")]) == 2
    err = capsys.readouterr().err.strip()
    assert "unknown schema" in err and err.count("\n") == 0


@pytest.mark.slow
def test_batch_writes_landmarks_per_case(cli_case, tmp_path, capsys):
    import json

    from atlasseg.core.cli.main import main

    d, _atlas, case, anchors = cli_case
    out = tmp_path / "out"
    assert (
        main(
            [
                "batch",
                str(d / "atlas.vtp"),
                str(d / "patient.vtp"),
                "-o",
                str(out),
                "--workers",
                "1",
            ]
        )
        == 0
    )
    lm = read_landmarks(out / "patient.mrk.json")
    assert len(lm) == len(anchors) and lm.coordinate_system == "RAS"
    rep = json.loads((out / "patient.report.json").read_text())
    assert rep["landmarks"]["file"] == str(out / "patient.mrk.json")
    ev = evaluate_landmarks(lm, read_landmarks(d / "truth.fcsv"))
    assert ev.mean < 0.5 * anchors.spacing * case.scale


# ---------------------------------------------------------------------------------------
# real skulls: the mouse micro-CT strains (../shared/data/mouse-ct)
# ---------------------------------------------------------------------------------------
def _mouse(name, n_points=20000):
    from atlasseg.core.mesh import Label, LabelledMesh, LabelTable
    from atlasseg.core.volumes.surface import SurfaceParams, read_scan_surface
    from tests.helpers import MOUSE_DIR

    _, surf = read_scan_surface(
        MOUSE_DIR / f"{name}.nii.gz",
        params=SurfaceParams(threshold=40, min_component_fraction=0.3, target_points=n_points),
    )
    m = surf.mesh
    table = LabelTable((Label(1, "cranium", (220, 210, 190)),))
    return (
        LabelledMesh(m.points, m.faces, np.ones(m.n_points, np.int32), table),
        read_landmarks(MOUSE_DIR / f"{name}.mrk.json"),
    )


@pytest.mark.shared_data("mouse-ct")
def test_mouse_landmarks_sit_on_the_lps_bone_surface():
    """The Slicer files are LPS mm; the bone surface is in the scan's LPS mm: no transform is
    needed (flipping x and y, i.e. reading them as RAS, puts them ~20 mm away)."""
    surface, lm = _mouse("CAST_EIJ")
    _, _, d = closest_on_surface(surface.points, surface.faces, lm.points)
    assert d.mean() < 0.15 and d.max() < 0.4  # voxels are 0.14 mm
    _, _, d_ras = closest_on_surface(surface.points, surface.faces, lm.points * [-1, -1, 1])
    assert d_ras.mean() > 10


@pytest.mark.slow
@pytest.mark.shared_data("mouse-ct")
def test_mouse_template_to_another_strain():
    from atlasseg.core.runs.pipeline import segment

    atlas, lm = _mouse("A_J", 30000)  # as in benchmarks/bench_landmarks.py
    patient, truth = _mouse("FVB_NJ", 30000)
    anchors = attach_landmarks(atlas.points, atlas.faces, lm)
    result = segment(atlas, patient)
    out = _from_stage(result, "labels", anchors, atlas, patient)
    ev = evaluate_landmarks(out.landmarks, truth)
    rigid = _from_stage(result, "rigid", anchors, atlas, patient, refine=None)
    plain = _from_stage(result, "labels", anchors, atlas, patient, refine=None)
    assert ev.matched_by == "label" and len(ev.errors) == 45
    # ALPACA: 0.32 mm on this strain; we measured 0.22 at 30k vertices (0.25 unrefined); FVB_NJ
    # was held out when the refinement's parameters were chosen
    assert ev.mean < 0.25
    assert ev.mean < evaluate_landmarks(plain.landmarks, truth).mean - 0.01
    assert evaluate_landmarks(plain.landmarks, truth).mean < evaluate_landmarks(rigid.landmarks, truth).mean


def test_given_patient_normals_give_the_same_refinement(small_atlas, rng):
    # the pipeline's patient normals (SegmentResult.patient_normals) are the refinement's
    # own: passing them changes nothing; a wrong shape is one clear error
    from atlasseg.core.geometry import vertex_normals
    from atlasseg.core.io.markups import LandmarkError
    from atlasseg.core.landmarks import refine_landmarks

    pts, faces = small_atlas.points, small_atlas.faces
    moved = pts + rng.normal(scale=0.2, size=pts.shape)
    picks = pts[rng.choice(len(pts), 8, replace=False)]
    own = refine_landmarks(picks, pts, faces, moved, faces)
    given = refine_landmarks(picks, pts, faces, moved, faces, patient_normals=vertex_normals(moved, faces))
    np.testing.assert_array_equal(own.positions, given.positions)
    with pytest.raises(LandmarkError, match="one \\(3,\\) vector per patient point"):
        refine_landmarks(picks, pts, faces, moved, faces, patient_normals=np.ones((5, 3)))

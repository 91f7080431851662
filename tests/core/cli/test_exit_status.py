"""A failed rigid verdict is not a silent success (issue 21 item 3): ``segment`` writes all
its outputs and exits with status 3, the report and stderr say why; ``batch`` marks the
case *flagged* in summary.csv (not *ok*) and exits with status 3 when no case failed."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from atlasseg.core.cli.main import main
from atlasseg.core.io import write_mesh
from atlasseg.core.mesh import LabelledMesh
from tests.helpers import RESOURCES


@pytest.fixture(scope="module")
def sphere_patient(tmp_path_factory):
    """A sphere the size of the atlas's skull: no pose of the skull fits it."""
    import pyvista as pv

    from tests.helpers import bundled_atlas

    atlas = bundled_atlas()
    c = atlas.points.mean(axis=0)
    r = float(np.sqrt(((atlas.points - c) ** 2).sum(axis=1).mean()))
    poly = pv.Sphere(radius=r, center=c, theta_resolution=90, phi_resolution=90).triangulate().clean()
    mesh = LabelledMesh(
        np.asarray(poly.points, dtype=np.float64),
        poly.faces.reshape(-1, 4)[:, 1:],
        None,
        has_labels=False,
    )
    path = tmp_path_factory.mktemp("sphere") / "sphere.vtp"
    write_mesh(mesh, path)
    return path


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_segment_exits_3_when_the_verdict_is_failed(sphere_patient, tmp_path, capsys):
    out, report = tmp_path / "out.vtp", tmp_path / "out.report.json"
    status = main(
        [
            "segment",
            str(RESOURCES / "skull_atlas.vtp"),
            str(sphere_patient),
            "-o",
            str(out),
            "--report",
            str(report),
            "-q",
        ]
    )
    err = capsys.readouterr().err
    assert status == 3
    assert out.exists() and report.exists()
    rep = json.loads(report.read_text())
    assert rep["rigid"]["failed"] is True
    assert rep["rigid"]["message"].startswith("failed: ")
    assert any("rigid registration looks poor" in w for w in rep["warnings"])
    assert "rigid registration looks poor: failed: " in err
    assert "exit status 3" in err.splitlines()[-1]


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_batch_flags_a_failed_verdict(sphere_patient, tmp_path, capsys):
    status = main(
        [
            "batch",
            str(RESOURCES / "skull_atlas.vtp"),
            str(sphere_patient),
            "-o",
            str(tmp_path / "out"),
            "--workers",
            "1",
            "--no-montage",
            "-q",
        ]
    )
    captured = capsys.readouterr()
    assert status == 3
    with open(tmp_path / "out" / "summary.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["status"] for r in rows] == ["flagged"]
    assert rows[0]["icp_failed"] == "true"
    assert "rigid fit failed" in rows[0]["error"]
    assert "1 flagged" in captured.out
    assert "flagged" in captured.err
    assert (tmp_path / "out" / "sphere.vtp").exists()

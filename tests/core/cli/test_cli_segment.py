"""``atlasseg segment``: one path for one atlas and several; ``--per-label-stl`` writes one
STL per label present (core.runs.outputs.write_label_parts); ``--save-config`` writes every
parameter the field metadata declares."""

from __future__ import annotations

import json

import numpy as np
import pytest

from atlasseg.core.cli.main import main
from atlasseg.core.errors import MeshWriteError
from atlasseg.core.io import read_mesh, write_mesh
from atlasseg.core.mesh import Label, LabelledMesh, LabelTable
from atlasseg.core.runs.outputs import face_labels, label_part, safe_name, write_label_parts
from atlasseg.core.runs.params import SegmentParams, field_help, get_param
from atlasseg.core.runs.validate import CaseSpec, make_case


def _strip():
    """A 2 x 4 quad strip (8 triangles): faces 0-3 label 1, 4-5 label 2, 6-7 label 0; label 3
    is in the table but owns no face."""
    xs = np.arange(5.0)
    pts = np.array([[x, y, 0.0] for y in (0.0, 1.0) for x in xs])
    faces = []
    for i in range(4):
        a, b, c, d = i, i + 1, i + 5, i + 6
        faces += [[a, b, c], [b, d, c]]
    labels = np.array([1, 1, 1, 2, 0, 1, 1, 2, 0, 0], dtype=np.int32)
    table = LabelTable(
        [
            Label(1, "left parietal", (200, 0, 0)),
            Label(2, "os / frontale", (0, 200, 0)),
            Label(3, "mandible", (0, 0, 200)),
        ]
    )
    return LabelledMesh(pts, np.array(faces, dtype=np.int64), labels, table)


def test_write_label_parts_writes_one_stl_per_label_owning_faces(tmp_path):
    mesh = _strip()
    flabels = face_labels(mesh.faces, mesh.labels)
    assert flabels.tolist() == [1, 1, 1, 1, 2, 2, 0, 0]
    folder = tmp_path / "parts"  # made by the call
    paths = write_label_parts(mesh, folder, prefix="p_")
    assert list(paths) == [1, 2]
    assert sorted(p.name for p in folder.iterdir()) == [
        "p_01_left_parietal.stl",
        "p_02_os_frontale.stl",
    ]
    for lid, path in paths.items():
        part = label_part(mesh, lid, flabels)
        back = read_mesh(path)
        assert (
            (back.n_points, back.n_faces)
            == (part.n_points, part.n_faces)
            == (len(np.unique(mesh.faces[flabels == lid])), int(np.sum(flabels == lid)))
        )
        np.testing.assert_allclose(np.sort(back.points, axis=0), np.sort(part.points, axis=0), atol=1e-6)
    assert safe_name("  os / frontale ") == "os_frontale" and safe_name("///") == "label"


def test_write_label_parts_refuses_a_file_and_writes_nothing(tmp_path):
    not_a_folder = tmp_path / "file.txt"
    not_a_folder.write_text("x")
    with pytest.raises(MeshWriteError, match="not a directory"):
        write_label_parts(_strip(), not_a_folder)
    with pytest.raises(MeshWriteError):
        write_label_parts(_strip(), tmp_path / "missing" / "parts")  # parents are not made
    assert not (tmp_path / "missing").exists()


@pytest.fixture(scope="module")
def small_case(small_atlas, tmp_path_factory):
    from tests.helpers import decimated_atlas

    base = decimated_atlas(small_atlas, 1500)
    case = make_case(base, CaseSpec(seed=4, deform=0.04, patient_points=2000))
    d = tmp_path_factory.mktemp("seg")
    write_mesh(base, d / "atlas.vtp")
    write_mesh(case.patient, d / "patient.vtp")
    return d


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


@pytest.mark.slow
def test_segment_per_label_stl_and_save_config(small_case, tmp_path, capsys):
    out, parts, cfg, rep = (
        tmp_path / "out.vtp",
        tmp_path / "parts",
        tmp_path / "p.json",
        tmp_path / "r.json",
    )
    assert (
        main(
            [
                "segment",
                str(small_case / "atlas.vtp"),
                str(small_case / "patient.vtp"),
                "-o",
                str(out),
                "-q",
                "--preset",
                "fast",
                "--seed",
                "3",
                "--per-label-stl",
                str(parts),
                "--save-config",
                str(cfg),
                "--report",
                str(rep),
            ]
        )
        == 0
    )
    assert "ICP rms" in capsys.readouterr().out
    result = read_mesh(out)
    flabels = face_labels(result.faces, result.labels)
    present = sorted(int(i) for i in np.unique(flabels) if i != 0)
    files = sorted(parts.iterdir())
    assert len(files) == len(present) > 3
    assert [f.name for f in files] == sorted(f"{lid:02d}_{safe_name(result.table.name_of(lid))}.stl" for lid in present)
    for f in files:
        lid = int(f.name.split("_")[0])
        back = read_mesh(f)
        assert back.n_faces == int(np.sum(flabels == lid))
        assert back.n_points == len(np.unique(result.faces[flabels == lid]))
    # --save-config: every leaf the field metadata declares, nothing else, as run
    saved = json.loads(cfg.read_text())
    flat = _flat(saved)
    assert set(flat) == set(field_help(SegmentParams))
    params = SegmentParams.from_dict(saved)
    assert params.seed == 3 and params.preset == "fast"
    assert all(np.all(np.asarray(get_param(params, k)) == np.asarray(v)) for k, v in flat.items())
    # the run's report holds them with the stage seeds set from ``seed``
    assert params.seeded().config_hash() == json.loads(rep.read_text())["config_hash"]


@pytest.mark.slow
def test_segment_per_label_stl_is_checked_before_the_run(small_case, tmp_path, capsys):
    blocker = tmp_path / "parts"
    blocker.write_text("a file")
    out = tmp_path / "out.vtp"
    assert (
        main(
            [
                "segment",
                str(small_case / "atlas.vtp"),
                str(small_case / "patient.vtp"),
                "-o",
                str(out),
                "-q",
                "--per-label-stl",
                str(blocker),
            ]
        )
        == 2
    )
    assert "not a folder" in capsys.readouterr().err and not out.exists()

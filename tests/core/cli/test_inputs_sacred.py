"""Inputs are sacred (issue 20, item 1): ``segment``, ``batch``, ``validate`` and the GUI's
export refuse, before any work, an output that lands on an input of the run (or a file read
with it) or on another output: one line, exit status 2, nothing written, the input's bytes
unchanged."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import pytest
import SimpleITK as sitk

from atlasseg.core.cli.main import main
from atlasseg.core.io import write_mesh
from atlasseg.core.io.markups import LandmarkSet, write_landmarks
from atlasseg.core.runs.output_guard import OutputCollision
from tests.helpers import labelled_ball as _ball


def _digest(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` with the sha256 of its bytes."""
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture()
def data(tmp_path):
    """A data folder: an atlas with its colour table and landmarks, a patient mesh with its
    landmarks, a scan A_J.nii.gz with its manual landmarks A_J.mrk.json."""
    d = tmp_path / "m"
    d.mkdir()
    atlas = _ball()
    write_mesh(atlas, d / "atlas.vtp", color_table=True)
    marks = LandmarkSet(atlas.points[[0, 5, 9]], ("a", "b", "c"))
    write_landmarks(marks, d / "atlas.mrk.json")
    write_mesh(_ball(scale=11.0).with_labels(np.zeros(atlas.n_points, dtype=np.int32)), d / "patient.vtp")
    write_landmarks(marks, d / "patient.mrk.json")
    img = sitk.GetImageFromArray(np.full((6, 6, 6), -1000, dtype=np.int16))
    sitk.WriteImage(img, str(d / "A_J.nii.gz"))
    write_landmarks(marks, d / "A_J.mrk.json")
    return d


def _refused(capsys, argv, *needles) -> str:
    """Run the CLI in this process: exit 2 and one ``atlasseg: error:`` line naming ``needles``."""
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("atlasseg: error: "), err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def _segment(data, patient, *options) -> list:
    """``atlasseg segment`` of the data folder's atlas and ``patient``, quiet, with ``options``."""
    return ["segment", data / "atlas.vtp", patient, *options, "-q"]


def _batch(data, patients, out, *options) -> list:
    """``atlasseg batch`` of the data folder's atlas and ``patients`` (a path or a pattern)
    into ``out`` on one worker, quiet, with ``options``."""
    return ["batch", data / "atlas.vtp", patients, "-o", out, *options, "--workers", "1", "-q"]


def test_batch_into_the_data_folder_with_nifti_label_maps_keeps_the_scan_and_its_landmarks(data, capsys):
    before = _digest(data)
    line = _refused(
        capsys, _batch(data, data / "*.nii.gz", data, "--labelmap-format", ".nii.gz"), "A_J.nii.gz", "overwrite"
    )
    assert "label map" in line
    assert _digest(data) == before  # no byte changed, nothing written (no summary, no lock)


def test_batch_into_the_data_folder_refuses_the_landmarks_without_a_label_map(data, capsys):
    before = _digest(data)
    _refused(capsys, _batch(data, data / "A_J.nii.gz", data), "landmarks", "A_J.mrk.json")
    assert _digest(data) == before


def test_batch_checks_every_case_output_against_every_input(data, capsys):
    """A scan named like the atlas: its case's mesh would replace the atlas."""
    (data / "atlas.nii.gz").write_bytes((data / "A_J.nii.gz").read_bytes())
    before = _digest(data)
    _refused(
        capsys,
        _batch(data, data / "atlas.nii.gz", data),
        "atlas mesh output",
        "would overwrite the input",
        "atlas.vtp",
    )
    assert _digest(data) == before


def test_batch_refuses_a_case_output_on_its_config(data, tmp_path, capsys):
    """--config named like a case's report: the report would replace the config."""
    out = tmp_path / "out"
    out.mkdir()
    cfg = out / "patient.report.json"
    cfg.write_text('{"seed": 1}')
    _refused(
        capsys,
        _batch(data, data / "patient.vtp", out, "--config", cfg),
        "would overwrite the input",
        "patient.report.json",
    )
    assert cfg.read_text() == '{"seed": 1}'


@pytest.mark.parametrize("case", ["o_atlas", "o_patient", "report_patient", "report_output", "o_atlas_alias"])
def test_segment_refuses_an_output_on_an_input_or_on_another_output(data, tmp_path, capsys, case):
    before = _digest(data)
    out = tmp_path / "out.vtp"
    argv = {
        "o_atlas": ["-o", data / "atlas.vtp"],
        "o_patient": ["-o", data / "patient.vtp"],
        "report_patient": ["-o", out, "--report", data / "patient.vtp"],
        "report_output": ["-o", out, "--report", out],
        "o_atlas_alias": ["-o", data / ".." / "m" / "atlas.vtp"],
    }[case]
    needle = {"report_output": "are the same file"}.get(case, "would overwrite the input")
    _refused(capsys, _segment(data, data / "patient.vtp", *argv), needle)
    assert _digest(data) == before
    assert not out.exists()


def test_segment_refuses_a_symlink_or_hard_link_to_the_atlas(data, tmp_path, capsys):
    before = _digest(data)
    (tmp_path / "soft.vtp").symlink_to(data / "atlas.vtp")
    _refused(capsys, _segment(data, data / "patient.vtp", "-o", tmp_path / "soft.vtp"), "atlas.vtp")
    os.link(data / "atlas.ctbl", tmp_path / "hard.ctbl")
    _refused(
        capsys,
        _segment(data, data / "patient.vtp", "-o", tmp_path / "hard.vtp"),
        "colour table",
        "atlas.ctbl",
    )
    assert _digest(data) == before


def test_segment_refuses_the_atlas_landmarks_as_the_transferred_landmarks(data, tmp_path, capsys):
    before = _digest(data)
    _refused(
        capsys,
        _segment(data, data / "patient.vtp", "-o", tmp_path / "o.vtp", "--landmarks-out", data / "atlas.mrk.json"),
        "landmarks",
        "atlas.mrk.json",
    )
    # the default <OUT stem>.mrk.json beside the patient is the patient's own landmarks
    _refused(capsys, _segment(data, data / "patient.vtp", "-o", data / "patient.ply"), "patient.mrk.json")
    assert _digest(data) == before


def test_segment_refuses_the_label_map_on_the_input_scan(data, tmp_path, capsys):
    before = _digest(data)
    _refused(
        capsys,
        _segment(data, data / "A_J.nii.gz", "-o", tmp_path / "o.vtp", "--labelmap", data / "A_J.nii.gz"),
        "label map",
        "A_J.nii.gz",
    )
    assert _digest(data) == before
    assert not (tmp_path / "o.vtp").exists()


def test_segment_refuses_config_stage_and_part_files_on_inputs(data, tmp_path, capsys):
    cfg = data / "p.json"
    cfg.write_text("{}\n")
    write_mesh(_ball(), data / "patient_final.vtp")
    write_mesh(_ball(), data / "01_top.stl")
    before = _digest(data)
    out = ["-o", tmp_path / "o.vtp"]
    _refused(
        capsys,
        _segment(data, data / "patient.vtp", *out, "--config", cfg, "--save-config", cfg),
        "--save-config",
        "p.json",
    )
    _refused(
        capsys,
        _segment(data, data / "patient_final.vtp", *out, "--stages-dir", data),
        "stage output",
        "patient_final.vtp",
    )
    _refused(
        capsys,
        _segment(data, data / "01_top.stl", *out, "--per-label-stl", data),
        "per-label STL output",
        "01_top.stl",
    )
    assert _digest(data) == before
    assert not (tmp_path / "o.vtp").exists()


def test_segment_refuses_an_unwritable_stages_dir_before_the_mesh(data, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    _refused(
        capsys,
        _segment(data, data / "patient.vtp", "-o", tmp_path / "o.vtp", "--stages-dir", blocker / "stages"),
        "--stages-dir",
        "not a folder",
    )
    assert not (tmp_path / "o.vtp").exists()


def test_validate_refuses_its_json_on_the_atlas(data, capsys):
    before = _digest(data)
    _refused(
        capsys,
        ["validate", data / "atlas.vtp", "--cases", "1", "--json", data / "atlas.mrk.json"],
        "--json",
        "atlas.mrk.json",
    )
    (data / "case0.vtp").write_bytes((data / "atlas.vtp").read_bytes())
    before = _digest(data)
    _refused(
        capsys,
        [
            "validate",
            data / "case0.vtp",
            "--cases",
            "1",
            "--save-cases",
            data,
            "--landmarks",
            data / "atlas.mrk.json",
        ],
        "saved case",
        "case0.vtp",
    )
    assert _digest(data) == before


def test_gui_export_refuses_the_inputs(data, tmp_path):
    from atlasseg.app.model import export

    before = _digest(data)
    mesh = _ball()
    inputs = [data / "atlas.vtp", data / "patient.vtp"]
    with pytest.raises(OutputCollision, match="would overwrite the input"):
        export.save_result(mesh, data / "patient.vtp", inputs=inputs)
    with pytest.raises(OutputCollision, match=r"atlas.ctbl"):
        export.save_result(mesh, data / "atlas.ply", inputs=inputs)
    with pytest.raises(OutputCollision, match="report"):
        export.write_report(data / "patient.mrk.json", mesh, inputs=inputs)
    write_mesh(_ball(), data / "02_bottom.stl")
    before = _digest(data)
    with pytest.raises(OutputCollision, match="STL"):
        export.export_label_stls(mesh, data, inputs=inputs + [data / "02_bottom.stl"])
    assert _digest(data) == before
    assert export.save_result(mesh, tmp_path / "ok.vtp", inputs=inputs)[0].exists()

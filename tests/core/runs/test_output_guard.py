"""No output lands on an input of the run or on another output (issue: never destroy)."""

from __future__ import annotations

import os

import pytest

from atlasseg.core.runs import output_guard
from atlasseg.core.runs.output_guard import OutputCollision, check_outputs, read_with, same_file


@pytest.fixture
def inputs(tmp_path):
    scan = tmp_path / "A_J.nii.gz"
    scan.write_bytes(b"scan")
    marks = tmp_path / "A_J.mrk.json"
    marks.write_text("{}")
    atlas = tmp_path / "atlas.vtp"
    atlas.write_bytes(b"atlas")
    (tmp_path / "atlas.ctbl").write_text("1 a 1 2 3 255\n")
    return tmp_path


def test_read_with_adds_the_sidecars_that_exist(inputs):
    assert set(read_with(inputs / "A_J.nii.gz")) == {inputs / "A_J.nii.gz", inputs / "A_J.mrk.json"}
    assert set(read_with(inputs / "atlas.vtp")) == {inputs / "atlas.vtp", inputs / "atlas.ctbl"}


def test_read_with_a_folder_lists_its_files(tmp_path):
    series = tmp_path / "dicom"
    (series / "sub").mkdir(parents=True)
    for name in ("a.dcm", "b.dcm", "sub/c.dcm"):
        (series / name).write_bytes(b"x")
    assert set(read_with(series)) == {
        series,
        series / "a.dcm",
        series / "b.dcm",
        series / "sub" / "c.dcm",
    }


def test_read_with_a_metaimage_adds_its_data_file(tmp_path):
    (tmp_path / "ct.raw").write_bytes(b"\0" * 8)
    (tmp_path / "ct.mhd").write_text("NDims = 3\nElementDataFile = ct.raw\n")
    assert tmp_path / "ct.raw" in read_with(tmp_path / "ct.mhd")


@pytest.mark.parametrize("target", ["A_J.nii.gz", "A_J.mrk.json", "atlas.vtp", "atlas.ctbl"])
def test_an_output_on_an_input_or_its_sidecar_is_refused(inputs, target):
    ins = read_with(inputs / "A_J.nii.gz") + read_with(inputs / "atlas.vtp")
    before = (inputs / target).read_bytes()
    with pytest.raises(OutputCollision, match=f"would overwrite the input .*{target}"):
        check_outputs(ins, [("mesh", inputs / "out.vtp"), ("label map", inputs / target)])
    assert (inputs / target).read_bytes() == before


def test_links_and_dotdot_are_followed(inputs, tmp_path):
    ins = read_with(inputs / "atlas.vtp")
    link = tmp_path / "link.vtp"
    os.symlink(inputs / "atlas.vtp", link)
    hard = tmp_path / "hard.vtp"
    os.link(inputs / "atlas.vtp", hard)
    for out in (link, hard, inputs / "x" / ".." / "atlas.vtp"):
        with pytest.raises(OutputCollision):
            check_outputs(ins, [("mesh", out)])
    dir_link = tmp_path / "dirlink"
    os.symlink(inputs, dir_link)
    with pytest.raises(OutputCollision):
        check_outputs(ins, [("report", dir_link / "atlas.ctbl")])


def test_two_outputs_on_one_file_are_refused(inputs):
    with pytest.raises(OutputCollision, match="are the same file"):
        check_outputs([], [("mesh", inputs / "o.vtp"), ("report", inputs / "o.vtp")])


def test_distinct_outputs_pass(inputs):
    check_outputs(
        read_with(inputs / "atlas.vtp"),
        [
            ("mesh", inputs / "o.vtp"),
            ("report", inputs / "o.json"),
            ("landmarks", inputs / "o.mrk.json"),
        ],
    )


def test_case_is_ignored_on_a_case_insensitive_file_system(inputs, monkeypatch):
    ins = read_with(inputs / "atlas.vtp")
    check_outputs(ins, [("mesh", inputs / "ATLAS.vtp")])  # this file system keeps case
    monkeypatch.setattr(output_guard, "_case_insensitive", lambda folder: True)
    with pytest.raises(OutputCollision):
        check_outputs(ins, [("mesh", inputs / "ATLAS.vtp")])
    assert not same_file(inputs / "atlas.vtp", inputs / "other.vtp")

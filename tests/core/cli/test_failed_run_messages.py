"""A failed run says accurately what it wrote and what it did not (issue 20, items 2 and 8):
the line is built from the files actually renamed into place
(:mod:`atlasseg.core.io.written`), and stale temporaries of killed runs are removed by the
next run writing into their folder."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from atlasseg.core.cli.main import main
from atlasseg.core.errors import MeshWriteError
from atlasseg.core.io import write_mesh
from atlasseg.core.io.markups import LandmarkSet, write_landmarks
from atlasseg.core.io.written import Written, note_planned, note_renamed, recording
from tests.helpers import labelled_ball as _ball


@pytest.fixture()
def case(tmp_path):
    atlas = _ball(16, 24)
    write_mesh(atlas, tmp_path / "atlas.vtp", color_table=True)
    write_landmarks(LandmarkSet(atlas.points[[0, 5, 9]], ("a", "b", "c")), tmp_path / "atlas.mrk.json")
    write_mesh(_ball(16, 24, 11.0), tmp_path / "patient.vtp")
    out = tmp_path / "out"
    out.mkdir()
    return tmp_path, out


def _argv(d, out):
    return [
        "segment",
        str(d / "atlas.vtp"),
        str(d / "patient.vtp"),
        "-o",
        str(out / "o.vtp"),
        "--report",
        str(out / "o.json"),
        "-q",
    ]


def test_an_interrupted_run_names_what_it_wrote_and_what_it_did_not(case, capsys, monkeypatch):
    d, out = case
    (out / "o.json").write_text("old report\n")
    (out / "o.mrk.json").write_text("old landmarks\n")

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("atlasseg.core.io.markups.write_landmarks", interrupted)
    assert main(_argv(d, out)) == 130
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1
    line = lines[0]
    assert line.startswith(f"atlasseg: interrupted; wrote {out / 'o.vtp'}, {out / 'o.ctbl'}; not written: ")
    assert str(out / "o.json") in line and str(out / "o.mrk.json") in line
    assert "no partial output" not in line
    assert (out / "o.json").read_text() == "old report\n"  # earlier files untouched
    assert (out / "o.mrk.json").read_text() == "old landmarks\n"


def test_an_interrupt_before_any_write_says_nothing_was_written(case, capsys, monkeypatch):
    d, out = case

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("atlasseg.core.runs.pipeline.segment", interrupted)
    assert main(_argv(d, out)) == 130
    assert capsys.readouterr().err.strip() == "atlasseg: interrupted; nothing was written"
    assert not any(out.iterdir())


def test_a_failed_write_names_nothing_as_written(case, capsys, monkeypatch):
    d, out = case

    def full(mesh, path, **kwargs):
        raise MeshWriteError(f"cannot write {path}: No space left on device")

    monkeypatch.setattr("atlasseg.core.io.write_mesh", full)
    assert main(_argv(d, out)) == 2
    line = capsys.readouterr().err.strip()
    assert line == f"atlasseg: error: cannot write {out / 'o.vtp'}: No space left on device; nothing was written"


def test_a_refusal_before_work_is_unchanged(case, capsys):
    d, _out = case
    assert (
        main(
            [
                "segment",
                str(d / "atlas.vtp"),
                str(d / "patient.vtp"),
                "-o",
                str(d / "atlas.vtp"),
                "-q",
            ]
        )
        == 2
    )
    line = capsys.readouterr().err.strip()
    assert line.endswith("choose another output name or folder")


def test_written_describes_from_the_two_lists(tmp_path):
    with recording() as rec:
        note_planned([tmp_path / "a", tmp_path / "b", tmp_path / "a"])
        assert rec.describe(started=False) == "nothing was written"
        note_renamed(tmp_path / "a")
    assert rec.planned == [tmp_path / "a", tmp_path / "b"]
    assert rec.describe(started=False) == (
        f"wrote {tmp_path / 'a'}; not written: {tmp_path / 'b'} (any earlier file under those names is untouched)"
    )
    note_renamed(tmp_path / "c")  # outside the block: not recorded
    assert rec.renamed == [tmp_path / "a"]
    assert Written().describe(started=False) == ""
    many = Written(renamed=[tmp_path / str(i) for i in range(10)])
    assert many.describe(started=True).endswith("and 2 more")


def test_the_next_run_removes_stale_temporaries_of_a_killed_run(case, capsys):
    d, out = case
    pid = 4_000_000
    while True:  # a pid no process has
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            break
        except OSError:
            pass
        pid += 1
    stale = out / f".o.vtp.{pid}-abcd1234.tmp.vtp"
    stale.write_bytes(np.arange(10, dtype=np.uint8).tobytes())
    old = time.time() - 3600
    os.utime(stale, (old, old))
    keep = out / "notes.tmp"  # not one of ours
    keep.write_text("x")
    assert main(_argv(d, out)) == 0
    capsys.readouterr()
    assert not stale.exists() and keep.exists() and (out / "o.vtp").exists()

"""``atlasseg --help`` builds every command's parser without the numerics: no scipy, pyvista
or VTK gets imported (checked in a fresh interpreter's ``sys.modules``, not by timing)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from tests.helpers import ROOT

HEAVY = ("numpy", "scipy", "pyvista", "vtk", "vtkmodules", "SimpleITK", "PySide6", "threadpoolctl")

CODE = """
import contextlib, io, runpy, sys
sys.argv = ["atlasseg", *sys.argv[1:]]
out = io.StringIO()
with contextlib.redirect_stdout(out):
    try:
        runpy.run_module("atlasseg", run_name="__main__")
    except SystemExit as exc:
        code = exc.code
heavy = sorted({m.split(".")[0] for m in sys.modules} & set(%r))
print(code, "usage:" in out.getvalue(), " ".join(heavy))
""" % (HEAVY,)  # noqa: UP031 - the template holds literal braces of code


@pytest.mark.parametrize("argv", [["--help"], ["segment", "--help"], ["batch", "--help"]])
def test_help_imports_nothing_heavy(argv):
    proc = subprocess.run(
        [sys.executable, "-c", CODE, *argv],
        capture_output=True,
        text=True,
        encoding="utf-8",
        cwd=ROOT,
        timeout=120,
        check=True,
    )
    code, usage, heavy = (proc.stdout.strip().split(" ", 2) + [""])[:3]
    assert (code, usage) == ("0", "True"), proc.stdout + proc.stderr
    assert heavy == "", f"'atlasseg {' '.join(argv)}' imported {heavy}"


def test_the_check_can_fail():
    """The same check sees scipy when a command does import it."""
    code = CODE.replace(
        'runpy.run_module("atlasseg", run_name="__main__")',
        'import scipy.spatial; runpy.run_module("atlasseg", run_name="__main__")',
    )
    proc = subprocess.run(
        [sys.executable, "-c", code, "--help"],
        capture_output=True,
        text=True,
        encoding="utf-8",
        cwd=ROOT,
        timeout=120,
        check=True,
    )
    assert proc.stdout.split()[2:] == ["numpy", "scipy"]  # scipy brings numpy


@pytest.mark.slow
def test_segment_runs_without_pyvista(tmp_path):
    """A whole headless ``segment`` (mesh in, labelled VTP + landmarks out) reads, writes
    and locates through VTK's own modules: pyvista (about 0.1 s of start-up) is never
    imported."""
    from atlasseg.core.bundled import default_atlas, sample_patient

    code = CODE.replace("print(code", "print(code, 'wrote' in out.getvalue()) or print(code")
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            code,
            "segment",
            str(default_atlas()),
            str(sample_patient()),
            "-o",
            str(tmp_path / "out.vtp"),
            "-q",
            "--preset",
            "fast",
        ],
        capture_output=True,
        text=True,
        encoding="utf-8",
        cwd=ROOT,
        timeout=300,
        check=True,
    )
    first, second = proc.stdout.strip().splitlines()[-2:]
    assert first == "0 True", proc.stdout + proc.stderr
    heavy = (second.split(" ", 2) + [""])[2].split()
    assert (tmp_path / "out.vtp").stat().st_size > 0 and (tmp_path / "out.mrk.json").exists()
    assert "pyvista" not in heavy and "vtkmodules" in heavy, heavy


HUGEPAGES = """
import atlasseg.core.cli
import numpy
try:
    from numpy._core.multiarray import _set_madvise_hugepage
except ImportError:  # numpy 1.x
    from numpy.core.multiarray import _set_madvise_hugepage
print(_set_madvise_hugepage(False))
"""


@pytest.mark.parametrize("env, expected", [(None, "False"), ("1", "True"), ("0", "False")])
def test_cli_turns_off_numpy_hugepage_advice_unless_the_user_chose(env, expected):
    """The CLI asks numpy not to madvise huge pages (atlasseg.core.startup), before numpy
    loads; a user's NUMPY_MADVISE_HUGEPAGE wins."""
    e = {k: v for k, v in os.environ.items() if k != "NUMPY_MADVISE_HUGEPAGE"}
    if env is not None:
        e["NUMPY_MADVISE_HUGEPAGE"] = env
    out = subprocess.run(
        [sys.executable, "-c", HUGEPAGES],
        cwd=ROOT,
        env=e,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout.split()
    assert out == [expected]

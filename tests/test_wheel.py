"""A built wheel works on its own: installed into a fresh venv and run from another directory.

The wheel is built (``python -m build``) from a copy of the sources, so the checkout gets no
``build/``. The venv gets the wheel without its dependencies; these come from the test
interpreter's site-packages through a ``.pth`` line, which adds the directory but does not
run its ``.pth`` files, so the checkout's editable install stays out. Every command runs
from a temporary directory: the packaged atlas and sample patient must come from the wheel.
"""

from __future__ import annotations

import os
import shutil
import site
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import ROOT

pytestmark = pytest.mark.slow
pytest.importorskip("build", reason="the 'build' package is not installed (pip install -e '.[test]')")

SOURCES = ("core", "app", "resources", "__main__.py", "pyproject.toml", "README.md")


@pytest.fixture(scope="module")
def wheel_venv(tmp_path_factory):
    """``(venv bin directory, run directory)`` with the wheel installed."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, src / name, ignore=ignore)
        else:
            shutil.copy2(ROOT / name, src / name)
    dist = tmp / "dist"
    subprocess.run(
        [sys.executable, "-m", "build", "--wheel", "--outdir", str(dist), str(src)],
        check=True,
        capture_output=True,
        text=True,
        timeout=300,
    )
    wheels = sorted(dist.glob("atlasseg-*.whl"))
    assert len(wheels) == 1
    venv = tmp / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    venv_site = subprocess.run(
        [str(py), "-c", "import site; print(site.getsitepackages()[0])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    deps = [p for p in site.getsitepackages() if Path(p).is_dir()]
    Path(venv_site, "_atlasseg_test_deps.pth").write_text("\n".join(deps) + "\n")
    subprocess.run(
        [str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheels[0])],
        check=True,
        capture_output=True,
        text=True,
        timeout=300,
    )
    run_dir = tmp / "run"
    run_dir.mkdir()
    return venv / "bin", run_dir


def run(cmd, cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    return subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def test_wheel_imports_atlasseg_and_not_core(wheel_venv):
    bin_dir, cwd = wheel_venv
    ok = run(
        [
            bin_dir / "python",
            "-c",
            "import atlasseg.core, atlasseg.app, atlasseg.core.bundled as b; "
            "print(atlasseg.core.__file__); print(b.default_atlas()); print(b.sample_patient())",
        ],
        cwd,
    )
    assert ok.returncode == 0, ok.stderr
    files = ok.stdout.split()
    assert all(str(bin_dir.parent) in f for f in files), files  # from the venv, not the checkout
    assert all(Path(f).exists() for f in files)
    for name in ("core", "app"):
        bad = run([bin_dir / "python", "-c", f"import {name}"], cwd)
        assert bad.returncode != 0 and "ModuleNotFoundError" in bad.stderr


def test_wheel_segments_the_sample_with_the_packaged_atlas(wheel_venv):
    bin_dir, cwd = wheel_venv
    sample = run(
        [bin_dir / "python", "-c", "import atlasseg.core.bundled as b; print(b.sample_patient())"],
        cwd,
    ).stdout.strip()
    proc = run([bin_dir / "atlasseg", "segment", "default", sample, "-o", "x.vtp", "--preset", "fast"], cwd)
    assert proc.returncode == 0, proc.stderr
    assert "wrote x.vtp: 49999 vertices" in proc.stdout
    check = run(
        [
            bin_dir / "python",
            "-c",
            "from atlasseg.core.io import read_mesh; "
            "m = read_mesh('x.vtp', require_labels=True); "
            "print(m.n_points, m.labelled_fraction, len(m.label_counts()))",
        ],
        cwd,
    )
    n, fraction, n_labels = check.stdout.split()
    # the bundled atlas has 24 bones; a few small ones may be reported absent and left out
    assert int(n) == 49999 and float(fraction) > 0.9 and int(n_labels) >= 15
    version = run([bin_dir / "python", "-m", "atlasseg", "--version"], cwd)
    assert version.returncode == 0 and version.stdout.startswith("atlasseg ")


@pytest.mark.gui
def test_wheel_gui_screenshot(wheel_venv):
    if not os.environ.get("DISPLAY"):
        pytest.skip("needs a display (run under xvfb-run, as make test does)")
    bin_dir, cwd = wheel_venv
    shot = cwd / "s.png"
    proc = run(
        [
            bin_dir / "atlasseg-gui",
            "--atlas",
            "default",
            "--patient",
            "sample",
            "--screenshot",
            shot,
        ],
        cwd,
    )
    assert proc.returncode == 0, proc.stderr
    assert shot.stat().st_size > 10_000

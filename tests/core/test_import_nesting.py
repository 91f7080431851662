"""`import atlasseg.core` stays headless: every core module imports without Qt or the GUI."""

from __future__ import annotations

import pkgutil
import subprocess
import sys

import atlasseg.core
from tests.helpers import ROOT


def core_modules() -> list[str]:
    found = pkgutil.walk_packages(atlasseg.core.__path__, "atlasseg.core.")
    return sorted(m.name for m in found if not m.name.endswith(".__main__"))


CODE = """
import importlib, sys
names = sys.argv[1:]
for name in names:
    importlib.import_module(name)
bad = sorted(m for m in sys.modules
             if m.split('.')[0] in ('PySide6', 'pyvistaqt', 'PyQt5', 'PyQt6', 'shiboken6')
             or m.startswith('atlasseg.app'))
print(len(names), ' '.join(bad))
"""


def test_every_core_module_imports_without_qt():
    names = core_modules()
    assert "atlasseg.core.registration.rigid" in names and "atlasseg.core.cli" in names
    out = subprocess.run(
        [sys.executable, "-c", CODE, *names],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
        check=True,
    )
    count, _, bad = out.stdout.strip().partition(" ")
    assert int(count) == len(names)
    assert bad == "", f"atlasseg.core imported GUI modules: {bad}"


def test_top_level_core_and_app_are_not_importable():
    code = "import importlib.util as u; print(u.find_spec('core') is None, u.find_spec('app') is None)"
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        cwd="/",
        timeout=60,
        check=True,
    )
    assert out.stdout.split() == ["True", "True"]


def test_every_subpackage_is_listed_for_the_wheel():
    """A folder with an __init__.py that pyproject's packages list misses is left out of the
    wheel (an editable install would still find it)."""
    import tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {"atlasseg"} | {
        "atlasseg." + ".".join(p.parent.relative_to(ROOT).parts)
        for top in ("core", "app", "resources")
        for p in (ROOT / top).rglob("__init__.py")
    }
    assert found == listed, f"missing from pyproject: {sorted(found - listed)}; stale: {sorted(listed - found)}"

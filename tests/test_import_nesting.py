"""`import core` must stay headless: no Qt, no pyvistaqt (MNE-style subprocess check)."""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import ROOT

CODE = """
import sys
import core, core.mesh, core.io, core.graph, core.paint, core.history, core.progress, core.errors
bad = sorted(m for m in sys.modules if m.split('.')[0] in ('PySide6', 'pyvistaqt', 'PyQt5', 'PyQt6', 'shiboken6', 'app'))
print(' '.join(bad))
"""


def test_import_core_leaves_qt_out():
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, cwd=ROOT,
                         timeout=120, check=True)
    assert out.stdout.strip() == "", f"core imported GUI modules: {out.stdout}"

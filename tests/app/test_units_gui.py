"""Millimetres kept on save (issue 22, item 5) in the window: the bundled atlas saved as
VTP, VTK or PLY and reopened still shows its brush radius and its counts in mm, and a crash
recovery keeps the unit too."""

from __future__ import annotations

import pytest

pytestmark = pytest.mark.gui


@pytest.mark.slow
@pytest.mark.parametrize("suffix", [".vtp", ".vtk", ".ply"])
def test_brush_reads_mm_after_save_and_reopen(window, tmp_path, suffix):
    from atlasseg.core.bundled import default_atlas

    win = window
    assert win.open_file(default_atlas(), "atlas")
    assert win.options_panel.brush.suffix() == " mm"
    target = tmp_path / f"my_atlas{suffix}"
    assert win._save_to(win.doc, target)  # File ▸ Save as, without its dialog
    assert win.open_file(target, "atlas") and win.doc.path == target
    assert win.doc.units == "mm"
    assert win.options_panel.brush.suffix() == " mm"
    assert win.counts_label.text().endswith("· mm")


@pytest.mark.slow
def test_recovery_keeps_the_unit(make_window, tmp_path):
    from atlasseg.core.bundled import default_atlas

    win = make_window()
    assert win.open_file(default_atlas(), "atlas")
    win.doc.add_label("before the crash")
    win.autosave_now()
    win.autosaver.stop()
    again = make_window()
    assert "atlas" in again.offer_recovery()
    assert again.doc.units == "mm" and again.options_panel.brush.suffix() == " mm"

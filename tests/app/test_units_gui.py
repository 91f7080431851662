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


def test_recovery_keeps_a_results_other_entry(tmp_path):
    """A segmentation result's label 0 "other" comes back from its recovery file, with its
    name and colour (the bones as before)."""
    from atlasseg.app.autosave import Recovery
    from atlasseg.app.model.document import Document
    from tests.helpers import labelled_ball

    ball = labelled_ball()
    labels = ball.labels.copy()
    labels[:5] = 0
    result = ball.with_labels(labels, ball.table.with_other())
    rec = Recovery(tmp_path)
    rec.save("result", Document(result, name="patient (segmented)"))
    (info,) = rec.pending()
    back = rec.load(info)
    assert back.table == result.table and back.table.other is not None and back.table.other.name == "other"
    assert back.table.name_of(0) == "other" and list(back.table.ids) == list(ball.table.ids)
    assert (back.labels == 0).sum() == 5
    # an atlas's table (no entry 0) stays without one
    rec.save("atlas", Document(ball, name="atlas"))
    atlas = rec.load(next(i for i in rec.pending() if i.key == "atlas"))
    assert atlas.table.other is None and atlas.table == ball.table

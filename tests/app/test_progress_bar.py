"""The run panel's progress bar (app.segment.run_panel.LazyProgressBar): a new value is painted
with the window's next repaint, not at once, and the bar drawn shows that value."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.gui

from PySide6 import QtGui


def _filled_share(bar) -> float:
    """Share of the bar's middle row drawn in the highlight colour (what the user sees)."""
    img = bar.grab().toImage().convertToFormat(QtGui.QImage.Format.Format_RGB888)
    w, h = img.width(), img.height()
    row = np.frombuffer(img.constBits(), np.uint8).reshape(h, img.bytesPerLine())[h // 2, : 3 * w].reshape(w, 3)
    hl = bar.palette().color(QtGui.QPalette.ColorRole.Highlight)
    near = np.abs(row.astype(int) - [hl.red(), hl.green(), hl.blue()]).sum(axis=1) < 60
    return float(near.mean())


def test_a_new_value_is_painted_lazily_and_shown(qtbot):
    from atlasseg.app.segment.run_panel import LazyProgressBar

    class Counting(LazyProgressBar):
        paints = 0

        def paintEvent(self, event) -> None:  # noqa: N802 - Qt API
            self.paints += 1
            super().paintEvent(event)

    bar = Counting()
    bar.setRange(0, 1000)
    bar.setFormat("rigid: %p%")
    bar.resize(400, 24)
    bar.show()
    qtbot.waitExposed(bar)
    qtbot.waitUntil(lambda: bar.paints > 0, timeout=5000)  # the first paint on show
    before = bar.paints
    bar.setValue(420)
    assert bar.paints == before  # not repainted inside setValue
    qtbot.waitUntil(lambda: bar.paints > before, timeout=5000)  # with the next repaint
    assert bar.value() == 420 and bar.text() == "rigid: 42%"
    assert 0.30 <= _filled_share(bar) <= 0.50
    bar.setValue(2000)  # clipped to the range
    assert bar.value() == 1000 and bar.text() == "rigid: 100%"
    assert _filled_share(bar) > 0.85
    bar.setValue(0)
    assert _filled_share(bar) < 0.05

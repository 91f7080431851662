"""Never frozen (issue 22, item 3): a run of the sample patient, started by a real click on Run
in the Segment workspace, leaves the GUI thread free. A 20 ms heartbeat timer records every
gap (app.segment.heartbeat).

Targets: the longest stall <= 250 ms and all stalls <= 10 % of the run. On a quiet host (load
average below the CPU count) both the wall-clock gaps and the GUI thread's own work (its CPU
time within the gaps) are held to them. On a loaded host the wall-clock gaps mostly count the
GL threads and the X server waiting for a CPU, and even the GUI thread's CPU time per gap
grows (measured 197-301 ms at load 6-11 on 2 CPUs, the worst gap being the first render of
the rigid stage: 110k new vertices and a see-through overlay): there the GUI thread's share
is held to 10 % and its longest gap to twice the target, and the figures are printed.
"""

from __future__ import annotations

import os

import pytest

pytestmark = [pytest.mark.gui, pytest.mark.slow]

from PySide6 import QtCore, QtWidgets
from PySide6.QtTest import QTest

from tests.app.gui_helpers import RUN_TIMEOUT

LONGEST_MS = 250.0
SHARE = 0.10


def test_run_of_the_sample_keeps_the_window_responsive(make_window, qtbot):
    from atlasseg.app.segment import install
    from atlasseg.app.segment.heartbeat import Heartbeat
    from atlasseg.core.runs.params import preset_params

    win = make_window(interactive=False)
    wf = install(win)
    win.resize(1400, 900)
    win.segment_sample()  # the start panel's button: the sample in the Segment workspace
    wf.run_panel.params_panel.set_params(preset_params("fast"))
    qtbot.waitUntil(lambda: win.workspaces.current == "segment", timeout=10_000)
    qtbot.wait(300)
    ctl = wf.controller
    stages = []
    ctl.stage_reached.connect(stages.append)
    beat = Heartbeat()
    beat.start()
    with qtbot.waitSignal(ctl.run_finished, timeout=RUN_TIMEOUT):
        QTest.mouseClick(wf.run_panel.run_button, QtCore.Qt.MouseButton.LeftButton)
    qtbot.waitUntil(lambda: not ctl.running and not wf.finishing, timeout=10_000)
    QtWidgets.QApplication.processEvents()
    stalls = beat.stop()
    load = os.getloadavg()[0]
    print(f"\n{stalls} (load average {load:.1f}, {os.cpu_count()} CPUs)")
    assert stages == ["input", "rigid", "elastic", "labels"] and ctl.last_error is None
    assert win.workspaces.current == "review" and win.documents["result"] is ctl.document
    assert stalls.duration_s > 1.0
    assert stalls.busy_share <= SHARE, stalls
    if load < (os.cpu_count() or 1):
        assert stalls.longest_busy_ms <= LONGEST_MS, stalls
        assert stalls.longest_ms <= LONGEST_MS, stalls
        assert stalls.share <= SHARE, stalls
    else:
        assert stalls.longest_busy_ms <= 2 * LONGEST_MS, stalls
    win.interactive = False
    win.close()

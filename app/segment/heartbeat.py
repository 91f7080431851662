"""A heartbeat on the GUI thread: how long the window could not react while work went on.

A :class:`Heartbeat` is a 20 ms :class:`QTimer`; each tick records the wall time since the
last one and the GUI thread's own CPU time in that gap. A gap longer than the interval is a
*stall*: the window could not repaint or take a click for that long. The CPU figure tells a
busy GUI thread (its own work) from a waiting one (the GL threads, the X server or another
process had the CPU). Used by the GUI tests and ``benchmarks/bench_editor``.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

from PySide6 import QtCore

INTERVAL_MS = 20


@dataclass(frozen=True)
class Stalls:
    """What one :class:`Heartbeat` saw.

    Attributes
    ----------
    duration_s : wall time from start to stop
    longest_ms : the longest gap between two ticks beyond the interval (wall time)
    total_s : the sum of every gap's excess over the interval (wall time)
    longest_busy_ms : the most GUI-thread CPU time spent within one gap
    busy_s : GUI-thread CPU time in all gaps beyond twice the interval
    """

    duration_s: float
    longest_ms: float
    total_s: float
    longest_busy_ms: float
    busy_s: float

    @property
    def share(self) -> float:
        """Stalled share of the run (wall)."""
        return self.total_s / self.duration_s if self.duration_s > 0 else 0.0

    @property
    def busy_share(self) -> float:
        return self.busy_s / self.duration_s if self.duration_s > 0 else 0.0

    def __str__(self) -> str:
        return (
            f"longest stall {self.longest_ms:.0f} ms, stalled {self.total_s:.2f} s of {self.duration_s:.2f} s "
            f"({self.share:.0%}); GUI thread busy: longest {self.longest_busy_ms:.0f} ms, "
            f"{self.busy_s:.2f} s ({self.busy_share:.0%})"
        )


class Heartbeat(QtCore.QObject):
    """``start()``, let the event loop run, ``stop()`` returns the :class:`Stalls`."""

    def __init__(self, parent: QtCore.QObject | None = None, interval_ms: int = INTERVAL_MS) -> None:
        super().__init__(parent)
        self.interval = interval_ms / 1000.0
        self._timer = QtCore.QTimer(self)
        self._timer.setTimerType(QtCore.Qt.TimerType.PreciseTimer)
        self._timer.setInterval(interval_ms)
        self._timer.timeout.connect(self._tick)
        self._ticks: list[tuple[float, float]] = []

    def start(self) -> None:
        self._ticks = [(time.perf_counter(), time.thread_time())]
        self._timer.start()

    @QtCore.Slot()
    def _tick(self) -> None:
        self._ticks.append((time.perf_counter(), time.thread_time()))

    def stop(self) -> Stalls:
        self._tick()
        self._timer.stop()
        t = self._ticks
        gaps = [(b[0] - a[0], b[1] - a[1]) for a, b in itertools.pairwise(t)]
        excess = [max(0.0, g - self.interval) for g, _ in gaps]
        busy = [c for g, c in gaps if g > 2 * self.interval]
        return Stalls(
            duration_s=t[-1][0] - t[0][0],
            longest_ms=1000 * max(excess, default=0.0),
            total_s=sum(excess),
            longest_busy_ms=1000 * max(busy, default=0.0),
            busy_s=sum(busy),
        )

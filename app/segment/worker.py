"""Run a core generator on a worker thread: progress, cancel and the result back on the GUI thread.

:class:`GeneratorWorker` is a :class:`QObject` moved to a :class:`QThread`. Its ``run`` drives
a plain generator (``core.runs.pipeline.iter_segment``, say), emitting every yielded item. Before
each step it checks a cancel flag; when set it closes the generator (so ``finally`` blocks in
core run) and emits ``cancelled``. Nothing here touches VTK: the items are numpy records and
the GUI thread applies them. The worker thread runs at a lower CPU priority
(:func:`atlasseg.core.threads.lower_thread_priority`), so the window stays the first to get a core.

Signal order for one run: ``started``, then any number of ``progress`` / ``stage``, then
exactly one of ``finished`` (the generator's return value), ``failed`` (a one-line message)
or ``cancelled``, then ``done``.
"""

from __future__ import annotations

import threading
import traceback
from collections.abc import Callable, Generator
from typing import Any

from PySide6 import QtCore

from atlasseg.core.errors import AtlassegError
from atlasseg.core.progress import Progress
from atlasseg.core.threads import lower_thread_priority


class GeneratorWorker(QtCore.QObject):
    """Drives ``make_generator()`` on whatever thread calls :meth:`run`."""

    started = QtCore.Signal()
    progress = QtCore.Signal(object)  # core.progress.Progress
    stage = QtCore.Signal(object)  # anything else yielded (core.runs.pipeline.StageResult)
    finished = QtCore.Signal(object)  # the generator's return value
    failed = QtCore.Signal(str)
    cancelled = QtCore.Signal()
    done = QtCore.Signal()

    def __init__(self, make_generator: Callable[[], Generator[Any, None, Any]]) -> None:
        super().__init__()
        self._make = make_generator
        self._cancel = threading.Event()

    def cancel(self) -> None:
        """Ask the run to stop at the next yield (thread-safe)."""
        self._cancel.set()

    @property
    def cancel_requested(self) -> bool:
        return self._cancel.is_set()

    @QtCore.Slot()
    def run(self) -> None:
        # the window's event loop and render threads come first when they need a core
        lower_thread_priority()
        self.started.emit()
        gen = None
        try:
            if self._cancel.is_set():
                self.cancelled.emit()
                return
            gen = self._make()
            while True:
                if self._cancel.is_set():
                    gen.close()
                    self.cancelled.emit()
                    return
                try:
                    item = next(gen)
                except StopIteration as stop:
                    self.finished.emit(stop.value)
                    return
                if isinstance(item, Progress):
                    self.progress.emit(item)
                else:
                    self.stage.emit(item)
        except AtlassegError as exc:
            self.failed.emit(str(exc))
        except MemoryError:
            self.failed.emit("not enough memory for this run; try fewer control points (elastic n_control)")
        except Exception as exc:  # noqa: BLE001 - a worker must always report back
            tb = traceback.extract_tb(exc.__traceback__)
            where = f" ({tb[-1].filename.rsplit('/', 1)[-1]}:{tb[-1].lineno})" if tb else ""
            self.failed.emit(f"{type(exc).__name__}: {exc}{where}")
        finally:
            if gen is not None:
                gen.close()
            self.done.emit()


class ThreadRunner(QtCore.QObject):
    """Runs one generator at a time on its own :class:`QThread`.

    ``start(make_generator, connect)`` creates the worker, lets ``connect(worker)`` hook its
    signals (delivered queued, on the caller's thread) before the thread starts, and returns
    it. ``running`` is True from ``start`` until the worker's ``done`` has been delivered.
    Threads are kept referenced until they have really finished.
    """

    def __init__(self, parent: QtCore.QObject | None = None) -> None:
        super().__init__(parent)
        self.worker: GeneratorWorker | None = None
        self._alive: dict[QtCore.QThread, GeneratorWorker] = {}

    @property
    def running(self) -> bool:
        return self.worker is not None

    def start(
        self,
        make_generator: Callable[[], Generator[Any, None, Any]],
        connect: Callable[[GeneratorWorker], None] | None = None,
    ) -> GeneratorWorker:
        if self.running:
            raise RuntimeError("a run is already in progress")
        thread = QtCore.QThread()
        thread.setObjectName("atlasseg-worker")
        worker = GeneratorWorker(make_generator)
        worker.moveToThread(thread)
        if connect is not None:
            connect(worker)
        worker.done.connect(self._on_done)  # queued: after the caller's own slots
        thread.started.connect(worker.run)
        # direct: the thread ends even while the GUI thread is blocked in wait()
        worker.done.connect(thread.quit, QtCore.Qt.ConnectionType.DirectConnection)
        thread.finished.connect(self._on_thread_finished)
        self._alive[thread] = worker
        self.worker = worker
        thread.start()
        return worker

    def cancel(self) -> None:
        if self.worker is not None:
            self.worker.cancel()

    def wait(self, ms: int = 30000) -> bool:
        """Block until every worker thread has ended (for shutdown); True if they did."""
        ok = all(t.wait(ms) for t in list(self._alive))
        return ok

    # bound slots (never lambdas: a lambda would run on the emitting worker thread)
    @QtCore.Slot()
    def _on_done(self) -> None:
        sender = self.sender()
        if sender is None or sender is self.worker:
            self.worker = None

    @QtCore.Slot()
    def _on_thread_finished(self) -> None:
        thread = self.sender()
        if thread in self._alive:
            thread.wait()  # ``finished`` comes from the ending thread: let it really end first
            self._alive.pop(thread, None)

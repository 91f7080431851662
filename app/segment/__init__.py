"""The segmentation and review workflow of atlasseg-gui.

``install(window)`` hooks it into the editor's main window; :mod:`app.segment.cli` adds the
``--run`` / ``--stage`` options of ``atlasseg-gui``. Qt-free logic lives in
:mod:`app.model.review` and :mod:`app.model.export`; the run itself is
``core.runs.pipeline.iter_segment`` on a worker thread (:mod:`app.segment.worker`).
"""

from __future__ import annotations


def install(window):
    """Add the Segment menu and docks to ``window``; returns the :class:`SegmentWorkflow`."""
    from atlasseg.app.segment.workflow import install as _install

    return _install(window)

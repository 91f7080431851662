"""What a run has written: the files renamed into place, and the files it meant to write.

A front end opens a :func:`recording` around a run. :func:`note_planned` is told every output
the run will write (the output checks call it), and :func:`note_renamed` every file that an
atomic write put under its final name (:func:`atlasseg.core.io.atomic.atomic_write` calls
it after the rename). When the run fails, :meth:`Written.describe` says accurately what was
written and what was not, from those two lists.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

_lock = threading.Lock()
_active: list[Written] = []
#: at most this many names in a message; the rest are counted
_MAX_NAMED = 8


@dataclass
class Written:
    """The outputs a run planned and the files it renamed into place, in order."""

    planned: list[Path] = field(default_factory=list)
    renamed: list[Path] = field(default_factory=list)

    def not_written(self) -> list[Path]:
        """The planned outputs no rename put in place."""
        done = {os.path.abspath(p) for p in self.renamed}
        return [p for p in self.planned if os.path.abspath(p) not in done]

    def describe(self, started: bool) -> str:
        """``"wrote A, B; not written: C"``, or ``"nothing was written"``; "" when the run
        had not ``started`` (nothing planned) and renamed nothing."""
        if not self.renamed:
            return "nothing was written" if started or self.planned else ""
        text = f"wrote {_names(self.renamed)}"
        missing = self.not_written()
        if missing:
            text += f"; not written: {_names(missing)} (any earlier file under those names is untouched)"
        return text


def _names(paths: list[Path]) -> str:
    shown = ", ".join(str(p) for p in paths[:_MAX_NAMED])
    return shown + (f" and {len(paths) - _MAX_NAMED} more" if len(paths) > _MAX_NAMED else "")


@contextlib.contextmanager
def recording() -> Iterator[Written]:
    """Record, until the block ends, the planned outputs and the renamed files (of every
    thread of this process)."""
    rec = Written()
    with _lock:
        _active.append(rec)
    try:
        yield rec
    finally:
        with _lock:
            _active.remove(rec)


def note_planned(paths) -> None:
    """Tell the open recordings that the run will write ``paths`` (once each, in order)."""
    with _lock:
        for rec in _active:
            seen = {os.path.abspath(p) for p in rec.planned}
            for p in paths:
                if os.path.abspath(p) not in seen:
                    rec.planned.append(Path(p))
                    seen.add(os.path.abspath(p))


def note_renamed(path: str | os.PathLike) -> None:
    """Tell the open recordings that ``path`` is now in place, complete."""
    with _lock:
        for rec in _active:
            rec.renamed.append(Path(path))

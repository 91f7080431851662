"""The editable landmarks of one mesh, Qt-free: place, move, rename, delete, undo / redo.

:class:`LandmarkLayer` holds the landmarks as arrays, a history of named steps (a drag is
one step), the file they came from and a dirty flag; its listeners hear of every change.
A layer attached to a :class:`~atlasseg.app.model.document.Document` (:meth:`LandmarkLayer.attach`)
keeps no history of its own: each edit becomes a step of the document's one history (with the
label edits), so the document is dirty, autosaved and undone with its landmarks.
:mod:`app.landmarks` turns mouse events and the dock's buttons into calls on a layer.
Files go through ``core.io.markups`` (``.mrk.json``, ``.fcsv``, ``.csv``; atomic writes);
the atlas landmarks live in ``<atlas stem>.mrk.json`` beside the atlas (:func:`sidecar_path`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from atlasseg.core.errors import AtlassegError
from atlasseg.core.io.markups import LandmarkSet, read_landmarks, write_landmarks


def sidecar_path(mesh_path: str | Path) -> Path:
    """``<mesh stem>.mrk.json`` beside a mesh file (whether it exists or not)."""
    p = Path(mesh_path)
    return p.with_name((p.name[: -len(p.suffix)] if p.suffix else p.name) + ".mrk.json")


@dataclass(frozen=True, eq=False)
class LandmarkState:
    """An immutable snapshot of a layer (what an undo step restores).

    Attributes
    ----------
    points : (k, 3) float64, never written to
    labels, ids, descriptions : tuples of k str
    """

    points: np.ndarray
    labels: tuple[str, ...]
    ids: tuple[str, ...]
    descriptions: tuple[str, ...]

    def same_as(self, other: LandmarkState | None) -> bool:
        """True when ``other`` holds the same points, labels and descriptions."""
        return (
            other is not None
            and np.array_equal(self.points, other.points)
            and self.labels == other.labels
            and self.descriptions == other.descriptions
        )


@dataclass(frozen=True)
class LandmarkStep:
    """One undoable landmark edit: the layer before and after."""

    name: str
    before: LandmarkState
    after: LandmarkState


class LandmarkLayer:
    """Editable landmarks of one mesh (Qt-free).

    Attributes
    ----------
    points : (k, 3) float64, labels / ids / descriptions : lists of k str
    coordinate_system : "LPS" or "RAS" (the file's; saving keeps it)
    path : Path or None, the file they were read from / saved to
    listeners : callables ``f(what)`` after every change ("edit", "moving", "undo", "redo", "saved")
    """

    def __init__(self, landmarks: LandmarkSet | None = None, path: str | Path | None = None) -> None:
        self.listeners: list[Callable[[str], None]] = []
        self.path = Path(path) if path is not None else None
        self._undo: list[LandmarkStep] = []
        self._redo: list[LandmarkStep] = []
        self._clean: LandmarkState | None = None
        self._drag: tuple[int, LandmarkState] | None = None
        self._owner = None  # the Document whose history records the edits (attach)
        self.coordinate_system = "LPS"
        self._set(LandmarkState(np.zeros((0, 3)), (), (), ()))
        if landmarks is not None:
            # the layer edits placed points: 'missing' ones have no position to show or save
            landmarks = landmarks.only_defined()
            self.coordinate_system = landmarks.coordinate_system
            self._set(LandmarkState(landmarks.points.copy(), landmarks.labels, landmarks.ids, landmarks.descriptions))
        self._clean = self._state()

    # -- state ----------------------------------------------------------------------------
    def _state(self) -> LandmarkState:
        pts = self.points.copy()
        pts.setflags(write=False)
        return LandmarkState(pts, tuple(self.labels), tuple(self.ids), tuple(self.descriptions))

    def snapshot(self) -> LandmarkState:
        """The current landmarks as an immutable :class:`LandmarkState`."""
        return self._state()

    def attach(self, owner) -> LandmarkState:
        """Record the edits in ``owner``'s history from now on (a Document: its
        ``_landmark_step(name, after)`` records a step, its ``undo`` / ``redo`` and ``history``
        serve :meth:`undo`, :meth:`redo` and the names); returns the current snapshot."""
        self._owner = owner
        self._undo.clear()
        self._redo.clear()
        return self._state()

    def restore(self, state: LandmarkState, what: str) -> None:
        """Show ``state`` (the owner's undo or redo); listeners hear ``what``."""
        self._drag = None
        self._set(state)
        self._notify(what)

    def mark_modified(self) -> None:
        """Forget the saved state (recovered landmarks are unsaved work)."""
        self._clean = None

    def mark_saved(self, path: str | Path | None = None) -> None:
        """The current landmarks are on disk (at ``path``, if given)."""
        if path is not None:
            self.path = Path(path)
        self._clean = self._state()
        self._notify("saved")

    def _set(self, st: LandmarkState) -> None:
        self.points = np.array(st.points, dtype=np.float64).reshape(-1, 3)
        self.labels, self.ids, self.descriptions = (
            list(st.labels),
            list(st.ids),
            list(st.descriptions),
        )

    def __len__(self) -> int:
        return len(self.points)

    @property
    def dirty(self) -> bool:
        """True when the landmarks differ from the file they were read from or saved to."""
        return not self._state().same_as(self._clean)

    def to_set(self) -> LandmarkSet:
        return LandmarkSet(
            self.points.copy(),
            tuple(self.labels),
            tuple(self.ids),
            tuple(self.descriptions),
            self.coordinate_system,
        )

    def _notify(self, what: str) -> None:
        for f in list(self.listeners):
            f(what)

    def _record(self, name: str, before: LandmarkState) -> LandmarkStep:
        step = LandmarkStep(name, before, self._state())
        if self._owner is not None:
            self._owner._landmark_step(name, step.after)
        else:
            self._undo.append(step)
            self._redo.clear()
        self._notify("edit")
        return step

    # -- edits ----------------------------------------------------------------------------
    def next_label(self) -> str:
        taken = set(self.labels)
        n = len(self) + 1
        while f"L{n}" in taken:
            n += 1
        return f"L{n}"

    def add(self, point, label: str | None = None) -> int:
        """Append a landmark at ``point`` (3,); returns its index."""
        before = self._state()
        label = label or self.next_label()
        self.points = np.vstack([self.points, np.asarray(point, dtype=np.float64).reshape(1, 3)])
        self.labels.append(label)
        self.ids.append("")
        self.descriptions.append("")
        self._record(f"Place landmark '{label}'", before)
        return len(self) - 1

    def rename(self, i: int, label: str) -> bool:
        label = str(label).strip()
        if not label or label == self.labels[i]:
            return False
        before = self._state()
        old, self.labels[i] = self.labels[i], label
        self._record(f"Rename landmark '{old}' to '{label}'", before)
        return True

    def delete(self, i: int) -> None:
        before = self._state()
        label = self.labels[i]
        self.points = np.delete(self.points, i, axis=0)
        for lst in (self.labels, self.ids, self.descriptions):
            del lst[i]
        self._record(f"Delete landmark '{label}'", before)

    def begin_move(self, i: int) -> None:
        self._drag = (i, self._state())

    def move_to(self, i: int, point) -> None:
        """Move landmark ``i`` (during a drag: no step until :meth:`end_move`)."""
        self.points[i] = np.asarray(point, dtype=np.float64)
        self._notify("moving")

    def end_move(self) -> LandmarkStep | None:
        if self._drag is None:
            return None
        i, before = self._drag
        self._drag = None
        if np.array_equal(before.points[i], self.points[i]):
            return None
        return self._record(f"Move landmark '{self.labels[i]}'", before)

    # -- history (the owner's one history once attached) ---------------------------------
    @property
    def can_undo(self) -> bool:
        return self._owner.history.can_undo if self._owner is not None else bool(self._undo)

    @property
    def can_redo(self) -> bool:
        return self._owner.history.can_redo if self._owner is not None else bool(self._redo)

    @property
    def undo_name(self) -> str:
        if self._owner is not None:
            return self._owner.history.undo_name or ""
        return self._undo[-1].name if self._undo else ""

    @property
    def redo_name(self) -> str:
        if self._owner is not None:
            return self._owner.history.redo_name or ""
        return self._redo[-1].name if self._redo else ""

    def undo(self) -> str | None:
        """Undo the last step (attached: the owner's last step, landmark or label edit)."""
        if self._owner is not None:
            step = self._owner.undo()
            return step.name if step is not None else None
        if not self._undo:
            return None
        step = self._undo.pop()
        self._set(step.before)
        self._redo.append(step)
        self._notify("undo")
        return step.name

    def redo(self) -> str | None:
        if self._owner is not None:
            step = self._owner.redo()
            return step.name if step is not None else None
        if not self._redo:
            return None
        step = self._redo.pop()
        self._set(step.after)
        self._undo.append(step)
        self._notify("redo")
        return step.name

    # -- files ----------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path) -> LandmarkLayer:
        """Read a landmark file (raises LandmarkError)."""
        return cls(read_landmarks(path), path)

    def save(self, path: str | Path | None = None) -> Path:
        """Write the landmarks atomically (the format from the extension; the layer's
        coordinate system); raises AtlassegError, the layer unchanged."""
        target = Path(path) if path is not None else self.path
        if target is None:
            raise AtlassegError("no landmark file name given")
        write_landmarks(self.to_set(), target, system=self.coordinate_system)
        self.mark_saved(target)
        return target

"""Undo and redo as label diffs.

An edit of the label array is a :class:`LabelEdit` atom: the vertex ``indices``, their
``old`` values and the ``new`` value(s). One user action (a click, one brush stroke, a
merge) is one :class:`Step` with a readable name, made of any number of atoms and optionally
a snapshot pair of the (small) label-table state. :class:`History` keeps a bounded undo
stack; a drag is grouped into one step with :meth:`History.begin_stroke`, :meth:`~History.add`
and :meth:`~History.commit` (or :meth:`~History.abort`).

The history never touches the label array itself: :meth:`History.undo` and
:meth:`History.redo` return the :class:`Step` to apply, and :meth:`Step.apply` /
:meth:`Step.revert` write it into a given array.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["History", "LabelEdit", "Step", "make_edit"]


@dataclass(frozen=True, eq=False)
class LabelEdit:
    """One label diff.

    Attributes
    ----------
    name : str
    indices : (k,) int64 vertex indices, unique
    old : (k,) int32 label values before the edit
    new : (k,) int32 values after the edit (a scalar value is broadcast)
    """

    name: str
    indices: np.ndarray
    old: np.ndarray
    new: np.ndarray

    def __post_init__(self) -> None:
        idx = np.asarray(self.indices, dtype=np.int64).ravel()
        old = np.asarray(self.old, dtype=np.int32).ravel()
        new = np.asarray(self.new, dtype=np.int32).ravel()
        if old.shape != idx.shape:
            raise ValueError(f"old has {old.size} values for {idx.size} indices")
        if new.size == 1 and idx.size != 1:
            new = np.full(idx.size, int(new[0]) if new.size else 0, dtype=np.int32)
        if new.shape != idx.shape:
            raise ValueError(f"new has {new.size} values for {idx.size} indices")
        object.__setattr__(self, "indices", idx)
        object.__setattr__(self, "old", old)
        object.__setattr__(self, "new", new)

    def __len__(self) -> int:
        return int(self.indices.size)

    def __repr__(self) -> str:
        return f"LabelEdit({self.name!r}, {self.indices.size} vertices)"

    def apply(self, labels: np.ndarray) -> None:
        labels[self.indices] = self.new

    def revert(self, labels: np.ndarray) -> None:
        labels[self.indices] = self.old

    @property
    def nbytes(self) -> int:
        return int(self.indices.nbytes + self.old.nbytes + self.new.nbytes)


def make_edit(name: str, labels: np.ndarray, indices: np.ndarray, value) -> LabelEdit:
    """The diff that sets ``labels[indices] = value``, keeping only vertices that change.

    Parameters
    ----------
    name : str
    labels : (n,) int current labels (not modified)
    indices : (k,) int
    value : int or (k,) int

    Returns
    -------
    LabelEdit (possibly empty)
    """
    idx = np.asarray(indices, dtype=np.int64).ravel()
    new = np.broadcast_to(np.asarray(value, dtype=np.int32), idx.shape)
    if idx.size:
        idx, first = np.unique(idx, return_index=True)
        new = new[first]
    old = labels[idx]
    change = old != new
    return LabelEdit(name, idx[change], old[change], new[change])


def _merge_atoms(name: str, atoms: Iterable[LabelEdit]) -> LabelEdit:
    """Fold sequential edits into one: first ``old`` and last ``new`` per vertex."""
    atoms = [a for a in atoms if len(a)]
    if not atoms:
        return LabelEdit(name, np.empty(0, np.int64), np.empty(0, np.int32), np.empty(0, np.int32))
    if len(atoms) == 1:
        a = atoms[0]
        return LabelEdit(name, a.indices, a.old, a.new)
    idx = np.concatenate([a.indices for a in atoms])
    old = np.concatenate([a.old for a in atoms])
    new = np.concatenate([a.new for a in atoms])
    uniq, first = np.unique(idx, return_index=True)
    _, last_rev = np.unique(idx[::-1], return_index=True)
    last = idx.size - 1 - last_rev
    o, nw = old[first], new[last]
    keep = o != nw
    return LabelEdit(name, uniq[keep], o[keep], nw[keep])


@dataclass(frozen=True, eq=False)
class Step:
    """One undoable user action.

    Attributes
    ----------
    name : str
        What the user sees in the history list ("Flood 'frontal bone' (51 vertices)").
    edits : tuple of LabelEdit
        Applied in order by :meth:`apply`, reverted in reverse order by :meth:`revert`.
    table_before, table_after : object, optional
        Snapshots of the label-table state (any immutable object, e.g. a LabelTable) to
        restore on undo / redo; None if the step leaves the table alone.
    """

    name: str
    edits: tuple[LabelEdit, ...] = ()
    table_before: Any = None
    table_after: Any = None

    @property
    def changes_table(self) -> bool:
        return self.table_before is not None or self.table_after is not None

    @property
    def n_vertices(self) -> int:
        return int(sum(len(e) for e in self.edits))

    @property
    def indices(self) -> np.ndarray:
        """(k,) int64 every vertex touched by the step."""
        if not self.edits:
            return np.empty(0, np.int64)
        return np.unique(np.concatenate([e.indices for e in self.edits]))

    def apply(self, labels: np.ndarray) -> Any:
        """Redo into ``labels`` in place; returns ``table_after``."""
        for e in self.edits:
            e.apply(labels)
        return self.table_after

    def revert(self, labels: np.ndarray) -> Any:
        """Undo into ``labels`` in place; returns ``table_before``."""
        for e in reversed(self.edits):
            e.revert(labels)
        return self.table_before

    def __repr__(self) -> str:
        return f"Step({self.name!r}, {self.n_vertices} vertices, table={self.changes_table})"


@dataclass
class History:
    """A bounded undo/redo stack of :class:`Step`.

    Parameters
    ----------
    max_steps : int
        Oldest steps are dropped beyond this many.
    max_bytes : int
        ... or when the diffs together exceed this many bytes (the newest step always stays).
    """

    max_steps: int = 500
    max_bytes: int = 512 * 2**20
    _undo: deque = field(default_factory=deque, init=False, repr=False)
    _redo: list = field(default_factory=list, init=False, repr=False)
    _stroke: list | None = field(default=None, init=False, repr=False)
    _stroke_name: str = field(default="", init=False, repr=False)
    _clean: int | None = field(default=0, init=False, repr=False)
    _counter: int = field(default=0, init=False, repr=False)

    # -- recording ----------------------------------------------------------------------
    def push(self, step: Step) -> Step | None:
        """Record an already-applied step (empty steps are ignored). Clears the redo stack."""
        if self._stroke is not None:
            raise RuntimeError("a stroke is open: commit or abort it first")
        if not step.edits and not step.changes_table:
            return None
        if step.edits and step.n_vertices == 0 and not step.changes_table:
            return None
        self._undo.append(step)
        self._counter += 1
        if self._clean is not None and self._clean >= self._counter:
            self._clean = None  # the saved state was on the redo branch: unreachable now
        self._redo.clear()
        self._trim()
        return step

    def record(self, name: str, edit: LabelEdit, *, table_before=None, table_after=None):
        """Shorthand: push a one-atom step."""
        return self.push(Step(name, (edit,), table_before, table_after))

    def begin_stroke(self, name: str) -> None:
        """Start grouping edits (one mouse drag) into one step."""
        if self._stroke is not None:
            raise RuntimeError("a stroke is already open")
        self._stroke = []
        self._stroke_name = str(name)

    @property
    def in_stroke(self) -> bool:
        return self._stroke is not None

    def add(self, edit: LabelEdit) -> None:
        """Add an applied edit to the open stroke."""
        if self._stroke is None:
            raise RuntimeError("no stroke is open (call begin_stroke)")
        if len(edit):
            self._stroke.append(edit)

    def commit(self, name: str | None = None) -> Step | None:
        """Close the stroke as one step; returns it (None if it changed nothing)."""
        if self._stroke is None:
            raise RuntimeError("no stroke is open")
        name = self._stroke_name if name is None else str(name)
        atoms, self._stroke = self._stroke, None
        merged = _merge_atoms(name, atoms)
        if len(merged) == 0:
            return None
        return self.push(Step(name, (merged,)))

    def abort(self) -> Step | None:
        """Drop the open stroke; returns the step whose :meth:`Step.revert` undoes it."""
        if self._stroke is None:
            return None
        atoms, self._stroke = self._stroke, None
        return Step(self._stroke_name, tuple(atoms))

    # -- undo / redo --------------------------------------------------------------------
    @property
    def can_undo(self) -> bool:
        return bool(self._undo) and self._stroke is None

    @property
    def can_redo(self) -> bool:
        return bool(self._redo) and self._stroke is None

    @property
    def undo_name(self) -> str | None:
        return self._undo[-1].name if self._undo else None

    @property
    def redo_name(self) -> str | None:
        return self._redo[-1].name if self._redo else None

    def undo(self) -> Step | None:
        """Move one step back; returns the step to :meth:`Step.revert` (None if nothing)."""
        if not self.can_undo:
            return None
        step = self._undo.pop()
        self._redo.append(step)
        self._counter -= 1
        return step

    def redo(self) -> Step | None:
        """Move one step forward; returns the step to :meth:`Step.apply`."""
        if not self.can_redo:
            return None
        step = self._redo.pop()
        self._undo.append(step)
        self._counter += 1
        return step

    # -- listing and the saved marker ---------------------------------------------------
    @property
    def undo_steps(self) -> list[Step]:
        """Applied steps, oldest first."""
        return list(self._undo)

    @property
    def redo_steps(self) -> list[Step]:
        """Undone steps, the next one to redo first."""
        return list(reversed(self._redo))

    def __len__(self) -> int:
        return len(self._undo)

    def mark_clean(self) -> None:
        """Remember the current position as saved."""
        self._clean = self._counter

    @property
    def is_clean(self) -> bool:
        """True when undo/redo brought the state back to the last save."""
        return self._clean is not None and self._clean == self._counter and self._stroke is None

    def mark_modified(self) -> None:
        """Forget the saved position (e.g. after recovering unsaved work)."""
        self._clean = None

    def clear(self) -> None:
        self._undo.clear()
        self._redo.clear()
        self._stroke = None
        self._counter = 0
        self._clean = 0

    def _trim(self) -> None:
        total = sum(sum(e.nbytes for e in s.edits) for s in self._undo)
        while len(self._undo) > 1 and (len(self._undo) > self.max_steps or total > self.max_bytes):
            old = self._undo.popleft()
            total -= sum(e.nbytes for e in old.edits)
            # the dropped step is below the bottom: positions shift
            self._counter -= 1
            if self._clean is not None:
                self._clean -= 1
                if self._clean < 0:
                    self._clean = None

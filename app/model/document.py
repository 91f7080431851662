"""The open documents: a mesh with its editable labels, table, history and file path.

Qt-free on purpose (tests drive it directly). Every computation is delegated to ``core``:
the document only holds state and turns tool results into undoable steps.

A document also owns the landmarks of its mesh (:attr:`Document.landmarks`, a
:class:`~atlasseg.app.model.landmarks.LandmarkLayer` read from and saved to
``<stem>.mrk.json`` beside the mesh): their edits are steps of the same history as the label
edits, so they mark the document unsaved, are autosaved and are undone in order with them.

A :class:`Workspace` holds several documents under string keys (``"atlas"``, ``"patient"``,
``"result"`` for a segmentation result); one of them is *active* and receives the edits.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from atlasseg.app.model.landmarks import LandmarkLayer, LandmarkState, sidecar_path
from atlasseg.app.model.units import ARBITRARY, file_units, saved_units
from atlasseg.core import graph
from atlasseg.core.errors import AtlassegError
from atlasseg.core.io import read_color_table, read_mesh, write_color_table, write_mesh
from atlasseg.core.io.markups import landmark_sidecar
from atlasseg.core.labels import paint
from atlasseg.core.labels.history import History, LabelEdit, Step, make_edit
from atlasseg.core.mesh import UNLABELLED, Label, LabelledMesh, LabelTable, palette_color

#: point array holding, for each vertex of a merged group, the member label it had before
#: the merge (0 elsewhere); the members' names and colours stay in the saved label table
MERGE_ARRAY = "merged_from"

#: The paper's coarser grouping: its 9 bones (:data:`DEFAULT_SKULL_LABELS`) as 6 groups, left
#: and right joined. Each group lists name fragments matched against the label names (the
#: bundled atlas's 24 BodyParts3D bones as well as the 9 default labels).
PAPER_GROUPS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("frontal bone", ("frontal",)),
    ("parietal bones", ("parietal",)),
    ("occipital bone", ("occipital",)),
    ("temporal bones", ("temporal",)),
    (
        "sphenoid and facial bones",
        (
            "sphenoid",
            "ethmoid",
            "facial",
            "zygomatic",
            "lacrimal",
            "nasal",
            "maxilla",
            "palatine",
            "concha",
            "vomer",
            "upper teeth",
        ),
    ),
    ("mandible", ("mandible", "lower teeth")),
)


def paper_groups(table: LabelTable) -> list[tuple[str, list[int]]]:
    """[(group name, [label ids])] of :data:`PAPER_GROUPS` present in ``table`` (first match wins)."""
    taken: set[int] = set()
    out = []
    for name, keys in PAPER_GROUPS:
        ids = [int(lab.id) for lab in table if int(lab.id) not in taken and any(k in lab.name.lower() for k in keys)]
        taken.update(ids)
        if ids:
            out.append((name, ids))
    return out


#: A starting point for a skull atlas: the nine bones of the paper's first segmentation.
DEFAULT_SKULL_LABELS: tuple[tuple[str, tuple[int, int, int]], ...] = (
    ("frontal bone", (230, 159, 0)),
    ("left parietal bone", (86, 180, 233)),
    ("right parietal bone", (0, 114, 178)),
    ("occipital bone", (0, 158, 115)),
    ("left temporal bone", (240, 228, 66)),
    ("right temporal bone", (213, 94, 0)),
    ("sphenoid bone", (204, 121, 167)),
    ("facial bones", (170, 110, 60)),
    ("mandible", (120, 120, 220)),
)


def default_skull_table(start_id: int = 1) -> LabelTable:
    """A :class:`LabelTable` of :data:`DEFAULT_SKULL_LABELS` with ids from ``start_id``."""
    return LabelTable(tuple(Label(start_id + i, name, col) for i, (name, col) in enumerate(DEFAULT_SKULL_LABELS)))


@dataclass(frozen=True)
class Merge:
    """A merge that can be split again: the original labels of the merged vertices."""

    group_id: int
    members: tuple[Label, ...]
    indices: np.ndarray  # (k,) vertices that carried a member label
    labels: np.ndarray  # (k,) their original labels


@dataclass(frozen=True)
class TableState:
    """The small, immutable part of a document that undo snapshots (the landmarks too)."""

    table: LabelTable
    merges: tuple[Merge, ...] = ()
    landmarks: LandmarkState | None = None


@dataclass
class LabelView:
    """Per-label display state (not part of the saved atlas)."""

    hidden: set[int] = field(default_factory=set)
    locked: set[int] = field(default_factory=set)
    opacity: dict[int, float] = field(default_factory=dict)


class Document:
    """One open mesh.

    Attributes
    ----------
    mesh : LabelledMesh
        Geometry as loaded (its ``labels`` are the labels at load time).
    labels : (n,) int32
        The live, edited label array (mutated in place by edits, undo and redo).
    state : TableState
        Label table and merge records.
    history : core.labels.history.History
        Label, table and landmark edits, in the order they were made.
    landmarks : LandmarkLayer
        The mesh's landmarks, attached to :attr:`history`.
    landmark_error : str or None
        Why the landmark file beside the mesh could not be read (then there are none).
    path : Path or None
    """

    def __init__(self, mesh: LabelledMesh, path: str | Path | None = None, *, name: str = "") -> None:
        self.mesh = mesh
        self.labels = np.array(mesh.labels, dtype=np.int32, copy=True)
        self.state = TableState(mesh.table)
        self.history = History()
        self.path = Path(path) if path is not None else None
        self.name = name or (self.path.name if self.path else "untitled")
        self.view = LabelView()
        #: length unit of the coordinates ("mm" only when the file is known to be in mm)
        self.units = mesh.units or ARBITRARY
        self.listeners: list[Callable[[str, np.ndarray | None], None]] = []
        self._adj = None
        self._normals = None
        self._vertex_areas = None
        self._creases: dict[float, np.ndarray] = {}
        #: (Volume, BoneSurface) when the mesh is the bone surface of a scan (label maps)
        self.scan = None
        self.modified_at = time.time()
        self.landmark_error: str | None = None
        self.attach_landmarks(LandmarkLayer())

    # -- loading / saving ---------------------------------------------------------------
    @classmethod
    def open(cls, path: str | Path) -> Document:
        """Read any supported mesh format (raises core.errors.AtlassegError).

        Merge groups saved with :meth:`save` (a ``merged_from`` point array) are restored, so
        a group can still be split after reopening.
        """
        mesh = read_mesh(path)
        merges: tuple[Merge, ...] = ()
        if MERGE_ARRAY in mesh.point_data:
            mesh, merges = _restore_merges(mesh)
        doc = cls(mesh, path)
        if merges:
            doc.state = replace(doc.state, merges=merges)
        doc.units = file_units(path, mesh.units)
        doc._read_landmarks()
        return doc

    def _read_landmarks(self) -> None:
        """Attach the landmarks of ``<stem>.mrk.json`` beside the mesh (none if absent; an
        unreadable file leaves none and its reason in :attr:`landmark_error`)."""
        side = landmark_sidecar(self.path)
        layer = LandmarkLayer(path=sidecar_path(self.path))
        if side is not None:
            try:
                layer = LandmarkLayer.load(side)
            except AtlassegError as exc:
                self.landmark_error = str(exc)
        self.attach_landmarks(layer)

    def attach_landmarks(self, layer: LandmarkLayer) -> None:
        """Make ``layer`` this document's landmarks (not an undoable step: a load)."""
        self.landmarks = layer
        self.state = replace(self.state, landmarks=layer.attach(self))

    def _landmark_step(self, name: str, after: LandmarkState) -> Step | None:
        """Record a landmark edit the layer has made (called by the attached layer)."""
        return self._push(Step(name, (), self.state, replace(self.state, landmarks=after)))

    def to_mesh(self) -> LabelledMesh:
        """The current state as a LabelledMesh (table completed for used ids)."""
        return self.mesh.with_labels(self.labels.copy(), self.table)

    def to_saved_mesh(self) -> LabelledMesh:
        """:meth:`to_mesh` plus the merge records: a ``merged_from`` point array and the
        members' labels kept in the table (unused by any vertex) so reopening can split; and
        the document's length unit (:attr:`units`, unless arbitrary)."""
        mesh = self.to_mesh()
        if mesh.units != saved_units(self.units):
            mesh = replace(mesh, units=saved_units(self.units))
        pdata = {k: v for k, v in mesh.point_data.items() if k != MERGE_ARRAY}
        if not self.state.merges:
            return replace(mesh, point_data=pdata) if MERGE_ARRAY in mesh.point_data else mesh
        merged_from = np.zeros(self.n_points, dtype=np.int32)
        table = mesh.table
        for rec in self.state.merges:
            still = self.labels[rec.indices] == rec.group_id
            merged_from[rec.indices[still]] = rec.labels[still]
            for m in rec.members:
                if m.id not in table:
                    table = table.with_label(m)
        pdata[MERGE_ARRAY] = merged_from
        return LabelledMesh(mesh.points, mesh.faces, mesh.labels, table, pdata, mesh.has_labels, mesh.units)

    def save(self, path: str | Path | None = None) -> Path:
        """Write the mesh (VTP/PLY/VTK) and a Slicer colour table beside it.

        Raises core.errors.MeshWriteError; on failure the document is unchanged.
        """
        target = Path(path) if path is not None else self.path
        if target is None:
            raise ValueError("no file name given")
        mesh = self.to_saved_mesh()
        write_mesh(mesh, target, color_table=True)
        self._save_landmarks(target)
        self.path = target
        self.name = target.name
        self.history.mark_clean()
        self._notify("saved", None)
        return target

    def _save_landmarks(self, mesh_path: Path) -> None:
        """Write the landmarks to ``<stem>.mrk.json`` beside ``mesh_path``; with none left,
        remove that file if it is the one they were read from (else reopening brings them back)."""
        layer, side = self.landmarks, sidecar_path(mesh_path)
        if len(layer):
            layer.save(side)
            return
        if layer.path is not None and side.is_file() and layer.path.resolve() == side.resolve():
            try:
                side.unlink()
            except OSError as exc:
                raise AtlassegError(f"cannot remove {side} (no landmarks left): {exc}") from None
        layer.mark_saved(side)

    # -- derived data (cached per mesh) -------------------------------------------------
    @property
    def n_points(self) -> int:
        return self.mesh.n_points

    @property
    def points(self) -> np.ndarray:
        return self.mesh.points

    @property
    def faces(self) -> np.ndarray:
        return self.mesh.faces

    @property
    def adjacency(self):
        """CSR adjacency with edge-length weights (== core.graph.adjacency), computed once."""
        if self._adj is None:
            self._adj = graph.adjacency(self.mesh.faces, self.n_points, self.mesh.points)
        return self._adj

    @property
    def normals(self) -> np.ndarray:
        if self._normals is None:
            self._normals = paint.vertex_normals(self.mesh.points, self.mesh.faces)
        return self._normals

    @property
    def vertex_areas(self) -> np.ndarray:
        if self._vertex_areas is None:
            self._vertex_areas = graph.vertex_areas(self.mesh.points, self.mesh.faces)
        return self._vertex_areas

    def crease_mask(self, angle_deg: float) -> np.ndarray:
        key = round(float(angle_deg), 3)
        if key not in self._creases:
            self._creases = {key: paint.crease_mask(self.adjacency, self.points, self.faces, key)}
        return self._creases[key]

    # -- table ----------------------------------------------------------------------------
    @property
    def table(self) -> LabelTable:
        return self.state.table

    @property
    def dirty(self) -> bool:
        return not self.history.is_clean

    def label_stats(self) -> dict[int, tuple[int, float]]:
        """{label id: (vertex count, surface area)} for every label in the table and 0."""
        counts = np.bincount(self.labels, minlength=int(self.table.next_id()))
        areas = np.bincount(self.labels, weights=self.vertex_areas, minlength=len(counts))
        ids = [UNLABELLED] + [int(i) for i in self.table.ids]
        return {
            i: (
                int(counts[i]) if i < len(counts) else 0,
                float(areas[i]) if i < len(areas) else 0.0,
            )
            for i in ids
        }

    def colors(self, unlabelled=(200, 200, 200)) -> np.ndarray:
        """(n, 4) uint8 RGBA per vertex from the table and per-label opacity."""
        return self.rgba_lut(unlabelled)[self.labels]

    def rgba_lut(self, unlabelled=(200, 200, 200)) -> np.ndarray:
        size = max(int(self.labels.max(initial=0)), int(self.table.next_id()) - 1) + 1
        lut = np.empty((size, 4), dtype=np.uint8)
        lut[:, :3] = unlabelled
        lut[:, 3] = 255
        for lab in self.table:
            lut[lab.id, :3] = lab.color
        for lid, op in self.view.opacity.items():
            if 0 <= lid < size:
                lut[lid, 3] = int(round(255 * min(max(op, 0.0), 1.0)))
        return lut

    # -- applying steps -----------------------------------------------------------------
    def _notify(self, what: str, indices: np.ndarray | None) -> None:
        self.modified_at = time.time()
        for fn in list(self.listeners):
            fn(what, indices)

    def _enter(self, step: Step, state: TableState, restore: str | None) -> None:
        """Take ``state`` after ``step`` was applied or reverted and tell the listeners:
        "landmarks" for a landmark edit (the layer shows ``state``'s landmarks when
        ``restore`` names why), "table" for a table edit, "labels" for a label edit."""
        if not step.changes_table:
            self._notify("labels", step.indices)
            return
        old, self.state = self.state, state
        if state.landmarks is not old.landmarks and restore is not None:
            self.landmarks.restore(state.landmarks, restore)
        if state.table is old.table and state.merges is old.merges and not step.edits:
            self._notify("landmarks", None)
        else:
            self._notify("table", None)

    def _push(self, step: Step) -> Step | None:
        """Apply a new step and record it."""
        state = step.apply(self.labels)
        pushed = self.history.push(step)
        self._enter(step, state, None)
        return pushed

    def undo(self) -> Step | None:
        step = self.history.undo()
        if step is not None:
            self._enter(step, step.revert(self.labels), "undo")
        return step

    def redo(self) -> Step | None:
        step = self.history.redo()
        if step is not None:
            self._enter(step, step.apply(self.labels), "redo")
        return step

    # -- painting -------------------------------------------------------------------------
    def paint(self, name: str, indices: np.ndarray, value: int) -> Step | None:
        """Set ``labels[indices] = value`` (skipping locked labels) as one step."""
        edit = self._edit(name, indices, value)
        if len(edit) == 0:
            return None
        if self.history.in_stroke:
            edit.apply(self.labels)
            self.history.add(edit)
            self._notify("labels", edit.indices)
            return None
        return self._push(Step(name, (edit,)))

    def _edit(self, name: str, indices: np.ndarray, value: int) -> LabelEdit:
        idx = np.asarray(indices, dtype=np.int64)
        if self.view.locked and idx.size:
            idx = idx[~np.isin(self.labels[idx], list(self.view.locked))]
        return make_edit(name, self.labels, idx, int(value))

    def begin_stroke(self, name: str) -> None:
        if self.history.in_stroke:
            self.history.commit()
        self.history.begin_stroke(name)

    def end_stroke(self, name: str | None = None) -> Step | None:
        if not self.history.in_stroke:
            return None
        step = self.history.commit(name)
        self._notify("committed", None)
        return step

    def abort_stroke(self) -> None:
        step = self.history.abort()
        if step is not None:
            step.revert(self.labels)
            self._notify("labels", step.indices)

    # -- label-table edits (all undoable) -------------------------------------------------
    def _table_step(self, name: str, new_state: TableState, edits: Iterable[LabelEdit] = ()):
        return self._push(Step(name, tuple(e for e in edits if len(e)), self.state, new_state))

    def add_label(self, name: str | None = None, color=None, label_id: int | None = None) -> Label:
        lid = int(label_id) if label_id is not None else self.table.next_id()
        label = Label(lid, name or f"label {lid}", tuple(color) if color is not None else palette_color(lid))
        self._table_step(f"Add label '{label.name}'", replace(self.state, table=self.table.with_label(label)))
        return label

    def add_labels(self, labels: Iterable[Label], name: str = "Add labels") -> None:
        table = self.table
        for lab in labels:
            table = table.with_label(lab)
        self._table_step(name, replace(self.state, table=table))

    def add_default_skull_labels(self) -> None:
        start = self.table.next_id()
        self.add_labels(default_skull_table(start), "Add default skull labels")

    def rename_label(self, label_id: int, name: str) -> None:
        lab = self.table.get(label_id)
        if lab is None or lab.name == name or not name.strip():
            return
        self._table_step(
            f"Rename '{lab.name}' to '{name}'",
            replace(self.state, table=self.table.with_label(replace(lab, name=name.strip()))),
        )

    def recolor_label(self, label_id: int, color) -> None:
        lab = self.table.get(label_id)
        color = tuple(int(c) for c in color)
        if lab is None or lab.color == color:
            return
        self._table_step(
            f"Recolour '{lab.name}'",
            replace(self.state, table=self.table.with_label(replace(lab, color=color))),
        )

    def delete_label(self, label_id: int) -> None:
        """Remove a label from the table; its vertices become unlabelled."""
        lab = self.table.get(label_id)
        if lab is None:
            return
        idx = np.flatnonzero(self.labels == lab.id)
        edit = make_edit(f"Delete '{lab.name}'", self.labels, idx, UNLABELLED)
        self._table_step(
            f"Delete label '{lab.name}'",
            replace(self.state, table=self.table.without(lab.id)),
            [edit],
        )
        self.view.hidden.discard(lab.id)
        self.view.locked.discard(lab.id)

    def import_table(self, path: str | Path) -> None:
        """Replace names and colours from a Slicer colour table (ids in use are kept)."""
        new = read_color_table(path)
        table = self.table
        for lab in new:
            table = table.with_label(lab)
        self._table_step(f"Import colour table {Path(path).name}", replace(self.state, table=table))

    def export_table(self, path: str | Path) -> Path:
        return write_color_table(self.table, path)

    def merge_labels(self, ids: Iterable[int], name: str | None = None) -> Label | None:
        """Merge several labels into a new group label; :meth:`split_label` undoes it later."""
        ids = [int(i) for i in ids if int(i) in self.table]
        if len(ids) < 2:
            return None
        members = tuple(self.table.get(i) for i in ids)
        gid = self.table.next_id()
        group = Label(gid, name or " + ".join(m.name for m in members), members[0].color)
        idx = np.flatnonzero(np.isin(self.labels, ids))
        record = Merge(gid, members, idx, self.labels[idx].copy())
        table = self.table
        for i in ids:
            table = table.without(i)
        table = table.with_label(group)
        edit = make_edit("merge", self.labels, idx, gid)
        self._table_step(
            f"Merge {len(ids)} labels into '{group.name}'",
            replace(self.state, table=table, merges=self.state.merges + (record,)),
            [edit],
        )
        return group

    def apply_paper_groups(self) -> int:
        """Merge the labels into the paper's 6 groups (:data:`PAPER_GROUPS`), each one an
        undoable, splittable merge; returns the number of groups made."""
        made = 0
        for name, ids in paper_groups(self.table):
            if len(ids) >= 2:
                made += self.merge_labels(ids, name) is not None
            elif len(ids) == 1 and self.table.get(ids[0]).name != name:
                self.rename_label(ids[0], name)
        return made

    def can_split(self, label_id: int) -> bool:
        return any(m.group_id == int(label_id) for m in self.state.merges)

    def split_label(self, label_id: int) -> bool:
        """Split a merged group back into its member labels.

        Vertices that still carry the group label get their original member label back;
        vertices painted with the group label after the merge take the member label of
        the nearest (Euclidean) vertex that still carries the group label from the merge.
        """
        rec = next((m for m in self.state.merges if m.group_id == int(label_id)), None)
        if rec is None:
            return False
        current = np.flatnonzero(self.labels == rec.group_id)
        new_vals = np.full(current.size, rec.members[0].id, dtype=np.int32)
        lookup = dict(zip(rec.indices.tolist(), rec.labels.tolist()))
        known = np.array([v in lookup for v in current.tolist()], dtype=bool)
        new_vals[known] = [lookup[v] for v in current[known].tolist()]
        if (~known).any() and known.any():
            from scipy.spatial import cKDTree

            tree = cKDTree(self.points[current[known]])
            _, nn = tree.query(self.points[current[~known]])
            new_vals[~known] = new_vals[known][nn]
        table = self.table.without(rec.group_id)
        for m in rec.members:
            table = table.with_label(m)
        edit = LabelEdit("split", current, self.labels[current], new_vals)
        merges = tuple(m for m in self.state.merges if m is not rec)
        group = self.table.get(rec.group_id)
        self._table_step(
            f"Split '{group.name if group else rec.group_id}'",
            replace(self.state, table=table, merges=merges),
            [edit],
        )
        return True


def _restore_merges(mesh: LabelledMesh) -> tuple[LabelledMesh, tuple[Merge, ...]]:
    """Split a saved mesh into (mesh without the members in its table, merge records)."""
    merged_from = np.asarray(mesh.point_data[MERGE_ARRAY]).astype(np.int32).ravel()
    pdata = {k: v for k, v in mesh.point_data.items() if k != MERGE_ARRAY}
    if merged_from.shape != (mesh.n_points,):
        return replace(mesh, point_data=pdata), ()
    idx = np.flatnonzero(merged_from)
    records = []
    table = mesh.table
    groups = np.unique(mesh.labels[idx]) if idx.size else []
    for gid in groups:
        sel = idx[mesh.labels[idx] == gid]
        member_ids = list(dict.fromkeys(merged_from[sel].tolist()))
        members = tuple(mesh.table.get(i) or Label(i, f"label {i}", palette_color(i)) for i in member_ids)
        if len(members) < 1 or int(gid) in member_ids:
            continue
        records.append(Merge(int(gid), members, sel.astype(np.int64), merged_from[sel].copy()))
        for i in member_ids:
            if i in table and not np.any(mesh.labels == i):
                table = table.without(i)
    return (
        LabelledMesh(mesh.points, mesh.faces, mesh.labels, table, pdata, mesh.has_labels, mesh.units),
        tuple(records),
    )


class Workspace:
    """Documents by key (``"atlas"``, ``"patient"``, ...), one of them active for editing."""

    def __init__(self) -> None:
        self.docs: dict[str, Document] = {}
        self.active_key: str | None = None

    def set(self, key: str, doc: Document | None) -> None:
        if doc is None:
            self.docs.pop(key, None)
            if self.active_key == key:
                self.active_key = next(iter(self.docs), None)
            return
        self.docs[key] = doc
        if self.active_key is None or key == "atlas":
            self.active_key = key

    @property
    def active(self) -> Document | None:
        return self.docs.get(self.active_key) if self.active_key else None

    def get(self, key: str) -> Document | None:
        return self.docs.get(key)

    def dirty_docs(self) -> list[Document]:
        return [d for d in self.docs.values() if d.dirty]

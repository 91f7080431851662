"""The labelled triangle surface: points, triangles, per-vertex labels and a label table.

Label 0 is the *not skull* class, named "other" (:data:`OTHER_NAME`): patient surface with
no counterpart on the atlas (:mod:`atlasseg.core.labels.not_skull`), or not labelled (an
erased vertex, an atlas vertex that is no donor).

The rule for label 0 in a :class:`LabelTable`:

* A **segmentation result's** table holds label 0 as a real entry, ``Label(0, "other",
  OTHER_COLOR)`` (:meth:`LabelTable.with_other`), kept apart from the bones in
  :attr:`LabelTable.other`: ``table.get(0)``, ``0 in table``, :meth:`LabelTable.name_of` and
  :attr:`LabelTable.entries` (``other`` first, then the bones) see it, so every writer of a
  result (VTP/VTK field data, PLY comments, the ``.ctbl``, the label map's sidecars) writes
  ``0 other`` and every reader gets it back.
* Iterating a table, ``len``, :attr:`LabelTable.ids`, ``names`` and ``colors`` are the
  **bones only** (ids > 0): entry 0 is never a bone, a donor, a part or a DICOM segment.
* An **atlas's** table has no entry 0: its vertices of label 0 are unpainted (the editor's
  eraser makes them so). A result opened as an atlas keeps its entry 0, which changes
  nothing but the name shown for those vertices.
"""

from __future__ import annotations

import colorsys
import unicodedata
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from atlasseg.core.errors import MeshValidationError
from atlasseg.core.geometry import check_points

UNLABELLED = 0
#: the name of label 0, the not-skull class (reports, label tables' :meth:`LabelTable.name_of`)
OTHER_NAME = "other"
#: the colour of label 0 (the grey every view has always given unlabelled vertices)
OTHER_COLOR = (200, 200, 200)
#: the longest label or landmark name a file may carry (characters)
MAX_NAME_LENGTH = 256
#: the largest coordinate magnitude a mesh file may hold (beyond it, float arithmetic on
#: distances overflows or loses every digit of a millimetre)
MAX_COORDINATE = 1e15
#: the longest length-unit name kept from a file (a longer one is not a unit: dropped)
MAX_UNITS_LENGTH = 32
_MM_NAMES = ("mm", "millimeter", "millimetre", "millimeters", "millimetres")


def normalize_units(value) -> str:
    """A file's length unit as stored on a :class:`LabelledMesh`: ``"mm"`` for any spelling
    of millimetres, else the stripped lower-case name; ``""`` (unknown) for None, a blank, a
    name longer than :data:`MAX_UNITS_LENGTH` or one with control characters."""
    text = "" if value is None else str(value).strip().lower()
    if len(text) > MAX_UNITS_LENGTH or any(unicodedata.category(c).startswith("C") for c in text):
        return ""
    return "mm" if text in _MM_NAMES else text


def name_problem(name: str) -> str | None:
    """Why ``name`` cannot be a label or landmark name, or None if it can.

    Names are data: they reach file headers, CSV cells, VTK string arrays and C libraries,
    so NUL and every other control character (Unicode category Cc, tabs and line breaks
    included) and names over :data:`MAX_NAME_LENGTH` characters are refused.
    """
    name = str(name)
    if len(name) > MAX_NAME_LENGTH:
        return f"name of {len(name)} characters (at most {MAX_NAME_LENGTH}): {name[:24]!r}..."
    for i, ch in enumerate(name):
        if unicodedata.category(ch) in ("Cc", "Cs"):
            return f"name {name[:40]!r} holds control character U+{ord(ch):04X} at position {i}"
    return None


def check_name(name: str, where: str, *, error: type[Exception] = MeshValidationError) -> str:
    """``name`` as ``str``, or ``error("<where>: <problem>")`` (see :func:`name_problem`).

    The one name check of every reader and writer of label tables and landmarks.
    """
    problem = name_problem(name)
    if problem is not None:
        raise error(f"{where}: {problem}")
    return str(name)


def check_table_names(table: LabelTable, where: str, *, error: type[Exception] = MeshValidationError) -> None:
    """:func:`check_name` on every entry of ``table`` (entry 0 included; named as ``label <id>``)."""
    for lab in table.entries:
        check_name(lab.name, f"{where}: label {lab.id}", error=error)


def palette_color(label_id: int) -> tuple[int, int, int]:
    """A distinct, deterministic RGB colour for ``label_id`` (golden-ratio hue walk)."""
    hue = (label_id * 0.618033988749895) % 1.0
    sat = 0.55 + 0.25 * ((label_id * 7) % 3) / 2.0
    val = 0.95 - 0.15 * ((label_id * 5) % 2)
    r, g, b = colorsys.hsv_to_rgb(hue, sat, val)
    return int(round(r * 255)), int(round(g * 255)), int(round(b * 255))


@dataclass(frozen=True)
class Label:
    """One region: an integer id, a readable name and an RGB colour (0-255).

    Bones have ids > 0; id 0 is the not-skull entry ("other"), which a :class:`LabelTable`
    keeps as :attr:`LabelTable.other`.
    """

    id: int
    name: str
    color: tuple[int, int, int]

    def __post_init__(self) -> None:
        if int(self.id) < 0 or int(self.id) > np.iinfo(np.int32).max:
            raise MeshValidationError(f"label id must be an integer from 0 to 2^31 - 1, got {self.id}")
        color = tuple(int(c) for c in self.color)
        if len(color) != 3 or any(c < 0 or c > 255 for c in color):
            raise MeshValidationError(f"label {self.id}: colour must be 3 values in 0-255")
        object.__setattr__(self, "id", int(self.id))
        object.__setattr__(self, "name", str(self.name))
        object.__setattr__(self, "color", color)


@dataclass(frozen=True)
class LabelTable:
    """An ordered, immutable set of :class:`Label` with unique ids.

    Attributes
    ----------
    labels : tuple of Label
        The bones (ids > 0), in table order. A label of id 0 given here becomes ``other``.
    other : Label or None
        The not-skull entry (id 0, normally named :data:`OTHER_NAME`) of a segmentation
        result's table; None for an atlas (its label 0 is unpainted). See the module notes.
    """

    labels: tuple[Label, ...] = ()
    other: Label | None = None

    def __post_init__(self) -> None:
        labels = tuple(self.labels)
        other = self.other
        zero = [lab for lab in labels if lab.id == UNLABELLED]
        if zero:
            if len(zero) > 1 or other is not None:
                raise MeshValidationError("label table has duplicate ids")
            other = zero[0]
            labels = tuple(lab for lab in labels if lab.id != UNLABELLED)
        if other is not None and other.id != UNLABELLED:
            raise MeshValidationError(f"the not-skull entry must have id 0, got {other.id}")
        ids = [lab.id for lab in labels]
        if len(set(ids)) != len(ids):
            raise MeshValidationError("label table has duplicate ids")
        object.__setattr__(self, "labels", labels)
        object.__setattr__(self, "other", other)

    # -- construction -------------------------------------------------------------------
    @classmethod
    def from_arrays(
        cls, ids: Iterable[int], names: Iterable[str], colors: Iterable[Iterable[int]] | None = None
    ) -> LabelTable:
        """Build from parallel sequences; ``colors`` may be None (a palette is used)."""
        ids = [int(i) for i in ids]
        names = [str(n) for n in names]
        if len(names) != len(ids):
            raise MeshValidationError("label_ids and label_names have different lengths")
        if colors is None:
            cols = [palette_color(i) for i in ids]
        else:
            cols = [tuple(int(c) for c in col) for col in colors]
            if len(cols) != len(ids):
                raise MeshValidationError("label_ids and label_colors have different lengths")
        return cls(tuple(Label(i, n, c) for i, n, c in zip(ids, names, cols)))

    @staticmethod
    def other_label(name: str = OTHER_NAME, color: tuple[int, int, int] = OTHER_COLOR) -> Label:
        """The not-skull entry: ``Label(0, name, color)``."""
        return Label(UNLABELLED, name, color)

    @classmethod
    def default_for(cls, ids: Iterable[int]) -> LabelTable:
        """A table naming each id ``label <id>`` with palette colours."""
        ids = sorted({int(i) for i in ids if int(i) != UNLABELLED})
        return cls(tuple(Label(i, f"label {i}", palette_color(i)) for i in ids))

    # -- queries ------------------------------------------------------------------------
    @property
    def entries(self) -> tuple[Label, ...]:
        """Every entry a file writes: :attr:`other` (if set) first, then the bones."""
        return ((self.other,) if self.other is not None else ()) + self.labels

    @property
    def ids(self) -> np.ndarray:
        """(k,) int32 bone ids (> 0) in table order (entry 0 is not a bone: :attr:`entries`)."""
        return np.array([lab.id for lab in self.labels], dtype=np.int32)

    @property
    def names(self) -> list[str]:
        return [lab.name for lab in self.labels]

    @property
    def colors(self) -> np.ndarray:
        """(k, 3) uint8 colours in table order."""
        return np.array([lab.color for lab in self.labels], dtype=np.uint8).reshape(-1, 3)

    def __len__(self) -> int:
        return len(self.labels)

    def __iter__(self):
        return iter(self.labels)

    def __contains__(self, label_id: object) -> bool:
        return any(lab.id == label_id for lab in self.entries)

    def get(self, label_id: int) -> Label | None:
        """The entry of ``label_id`` (0: :attr:`other`), None if the table has none."""
        for lab in self.entries:
            if lab.id == int(label_id):
                return lab
        return None

    def name_of(self, label_id: int) -> str:
        """The name of ``label_id``: 0 is :attr:`other`'s name, else :data:`OTHER_NAME`."""
        lab = self.get(label_id)
        if lab is not None:
            return lab.name
        return OTHER_NAME if int(label_id) == UNLABELLED else f"label {int(label_id)}"

    def next_id(self) -> int:
        return int(max((lab.id for lab in self.labels), default=0)) + 1

    def color_lut(self, unlabelled: tuple[int, int, int] = (200, 200, 200)) -> np.ndarray:
        """(max_id + 1, 3) uint8 lookup: ``lut[labels]`` colours a label array (0: the colour
        of :attr:`other` when set, else ``unlabelled``)."""
        size = max((lab.id for lab in self.labels), default=0) + 1
        lut = np.empty((size, 3), dtype=np.uint8)
        lut[:] = unlabelled
        for lab in self.entries:
            lut[lab.id] = lab.color
        return lut

    def colors_of(self, labels: np.ndarray, unlabelled: tuple[int, int, int] = (200, 200, 200)) -> np.ndarray:
        """(n, 3) uint8 colours of a label array ((n,) int); ids not in the table (and 0
        without an :attr:`other` entry) get ``unlabelled``. The one per-vertex colouring
        (renders, PLY colours)."""
        lut = self.color_lut(unlabelled)
        labels = np.asarray(labels)
        out = np.empty((len(labels), 3), dtype=np.uint8)
        out[:] = unlabelled
        known = (labels >= 0) & (labels < len(lut))
        out[known] = lut[labels[known]]
        return out

    # -- edits (each returns a new table) -----------------------------------------------
    def with_label(self, label: Label) -> LabelTable:
        """Add ``label``, or replace the label with the same id in place (id 0: :attr:`other`)."""
        if label.id == UNLABELLED:
            return LabelTable(self.labels, label)
        labels = list(self.labels)
        for i, lab in enumerate(labels):
            if lab.id == label.id:
                labels[i] = label
                return LabelTable(tuple(labels), self.other)
        return LabelTable(tuple(labels) + (label,), self.other)

    def without(self, label_id: int) -> LabelTable:
        """The table without ``label_id`` (0: without :attr:`other`)."""
        if int(label_id) == UNLABELLED:
            return LabelTable(self.labels)
        return LabelTable(tuple(lab for lab in self.labels if lab.id != int(label_id)), self.other)

    def with_other(self, label: Label | None = None) -> LabelTable:
        """The table with its not-skull entry: ``label`` (id 0), else the present one, else
        :meth:`other_label` (the table of a segmentation result)."""
        if label is None:
            label = self.other if self.other is not None else self.other_label()
        return self.with_label(label)

    def without_other(self) -> LabelTable:
        """The bones only (``self`` when it has no entry 0)."""
        return self if self.other is None else LabelTable(self.labels)

    def completed_for(self, label_ids: Iterable[int], *, warn: bool = True) -> LabelTable:
        """Add a default entry for each id in ``label_ids`` that the table lacks."""
        present = {lab.id for lab in self.labels}
        missing = sorted({int(i) for i in label_ids} - present - {UNLABELLED})
        if not missing:
            return self
        if warn:
            warnings.warn(
                f"label ids {missing} are not in the label table; added them with default names and colours",
                UserWarning,
                stacklevel=3,
            )
        extra = tuple(Label(i, f"label {i}", palette_color(i)) for i in missing)
        return LabelTable(self.labels + extra, self.other)


def _as_faces(faces: np.ndarray, n_points: int) -> np.ndarray:
    faces = np.asarray(faces)
    if faces.size == 0:
        raise MeshValidationError("mesh has no faces (a point cloud?); atlasseg needs a triangle surface")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise MeshValidationError(f"faces must be (m, 3) triangles, got shape {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise MeshValidationError("face indices must be integers")
    faces = faces.astype(np.int64, copy=False)
    if faces.min() < 0 or faces.max() >= n_points:
        raise MeshValidationError(f"face indices out of range 0..{n_points - 1} (min {faces.min()}, max {faces.max()})")
    return faces


@dataclass(frozen=True, eq=False)
class LabelledMesh:
    """A triangle surface with per-vertex labels.

    Attributes
    ----------
    points : (n, 3) float64
        Vertex coordinates, all finite.
    faces : (m, 3) int64
        Triangle vertex indices into ``points``; m >= 1. Faces that repeat a vertex are dropped.
    labels : (n,) int32
        Per-vertex label id; 0 is the not-skull class "other" (unpainted on an atlas).
    table : LabelTable
        Names and colours of the label ids (a result's table also has entry 0, "other":
        see the module notes). Ids used in ``labels`` but absent from the table are added
        with a warning.
    point_data : mapping of str to (n, ...) arrays
        Extra per-vertex arrays carried through I/O (``confidence``, ``distance``, ...).
    has_labels : bool
        False when the source file had no ``label`` array (labels are then all 0).
    units : str
        Length unit of ``points`` (``"mm"``), ``""`` when unknown; normalised by
        :func:`normalize_units`. VTP, VTK and PLY files keep it.

    Treat instances as immutable: derive new meshes with :meth:`with_labels`.
    """

    points: np.ndarray
    faces: np.ndarray
    labels: np.ndarray | None = None
    table: LabelTable = field(default_factory=LabelTable)
    point_data: Mapping[str, np.ndarray] = field(default_factory=dict)
    has_labels: bool = True
    units: str = ""

    def __post_init__(self) -> None:
        pts = np.ascontiguousarray(check_points(self.points, error=MeshValidationError))
        if pts.shape[0] == 0:
            raise MeshValidationError("mesh has no points")
        n = pts.shape[0]
        faces = _as_faces(self.faces, n)
        degenerate = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 0] == faces[:, 2])
        if degenerate.all():
            raise MeshValidationError("every face is degenerate (repeats a vertex)")
        if degenerate.any():
            faces = faces[~degenerate]
        faces = np.ascontiguousarray(faces)

        if self.labels is None:
            labels = np.zeros(n, dtype=np.int32)
            object.__setattr__(self, "has_labels", False)  # no labels given: none to write
        else:
            labels = np.asarray(self.labels)
            if labels.shape != (n,):
                raise MeshValidationError(f"labels must have one value per vertex ({n}), got shape {labels.shape}")
            if labels.size and not np.issubdtype(labels.dtype, np.integer):
                if not np.all(np.isfinite(labels)) or not np.all(labels == np.round(labels)):
                    raise MeshValidationError("labels must be integers")
            if labels.size and labels.max() > np.iinfo(np.int32).max:
                raise MeshValidationError(f"label ids must fit in int32, got {labels.max()}")
            labels = np.ascontiguousarray(labels, dtype=np.int32)
            if labels.size and labels.min() < 0:
                raise MeshValidationError("labels must be >= 0 (0 means unlabelled)")
        table = self.table if isinstance(self.table, LabelTable) else LabelTable(tuple(self.table))
        table = table.completed_for(np.unique(labels))

        pdata = {}
        for key, arr in dict(self.point_data).items():
            arr = np.asarray(arr)
            if arr.shape[:1] != (n,):
                raise MeshValidationError(f"point array {key!r} must have {n} rows")
            pdata[str(key)] = arr
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "faces", faces)
        object.__setattr__(self, "labels", labels)
        object.__setattr__(self, "table", table)
        object.__setattr__(self, "point_data", pdata)
        object.__setattr__(self, "units", normalize_units(self.units))

    def __repr__(self) -> str:
        return (
            f"LabelledMesh(n_points={self.n_points}, n_faces={self.n_faces}, "
            f"labels={len(self.table)}, labelled={self.labelled_fraction:.1%})"
        )

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def labelled_fraction(self) -> float:
        return float(np.count_nonzero(self.labels)) / max(self.n_points, 1)

    def label_counts(self) -> dict[int, int]:
        """Vertex count per label id present in ``labels`` (0 included if present)."""
        ids, counts = np.unique(self.labels, return_counts=True)
        return {int(i): int(c) for i, c in zip(ids, counts)}

    def with_labels(
        self, labels: np.ndarray, table: LabelTable | None = None, **point_data: np.ndarray
    ) -> LabelledMesh:
        """A copy sharing geometry, with new labels (and optionally table / extra arrays)."""
        pdata = dict(self.point_data)
        pdata.update(point_data)
        return LabelledMesh(
            self.points,
            self.faces,
            labels,
            table if table is not None else self.table,
            pdata,
            units=self.units,
        )

    def with_points(self, points: np.ndarray) -> LabelledMesh:
        """A copy with moved vertices (same faces, labels and table)."""
        return LabelledMesh(
            points,
            self.faces,
            self.labels,
            self.table,
            dict(self.point_data),
            has_labels=self.has_labels,
            units=self.units,
        )

    def vertex_colors(self, unlabelled: tuple[int, int, int] = (200, 200, 200)) -> np.ndarray:
        """(n, 3) uint8 per-vertex colours from the label table (see :meth:`LabelTable.colors_of`)."""
        return self.table.colors_of(self.labels, unlabelled)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """((3,) min, (3,) max) of the points."""
        return self.points.min(axis=0), self.points.max(axis=0)

    def diagonal(self) -> float:
        lo, hi = self.bounds()
        return float(np.linalg.norm(hi - lo))

    def to_pyvista(self):
        """A ``pyvista.PolyData`` with point arrays ``label`` and the extra point data."""
        import pyvista as pv

        from atlasseg.core.polydata import triangles_polydata

        poly = pv.wrap(triangles_polydata(self.points, self.faces))  # float32 where lossless
        poly.point_data["label"] = self.labels
        for key, arr in self.point_data.items():
            poly.point_data[key] = arr
        return poly


def used_vertices(faces: np.ndarray, n_points: int) -> np.ndarray:
    """(k,) int64 sorted indices of the vertices that some face references.

    Parameters
    ----------
    faces : (m, 3) int
        Triangle vertex indices into ``n_points`` vertices.
    n_points : int
    """
    used = np.zeros(int(n_points), dtype=bool)
    used[np.asarray(faces, dtype=np.int64).ravel()] = True
    return np.flatnonzero(used)


def without_unused(mesh: LabelledMesh) -> tuple[LabelledMesh, np.ndarray]:
    """``mesh`` without the vertices no face references, and the kept vertex indices.

    Unused vertices carry no surface, so matching must not see them (a mesh in which every
    vertex has an unused duplicate would otherwise match half its points to nothing).
    :func:`labels_for_all` puts labels back in the input's vertex order.

    Returns
    -------
    mesh : LabelledMesh
        ``mesh`` itself when every vertex is used, else the compacted copy (labels, table
        and point arrays of the kept vertices, faces renumbered).
    kept : (k,) int64
        Indices into ``mesh.points`` of the compacted mesh's vertices.
    """
    kept = used_vertices(mesh.faces, mesh.n_points)
    if len(kept) == mesh.n_points:
        return mesh, kept
    new_index = np.full(mesh.n_points, -1, dtype=np.int64)
    new_index[kept] = np.arange(len(kept))
    pdata = {key: arr[kept] for key, arr in mesh.point_data.items()}
    compact = LabelledMesh(
        mesh.points[kept],
        new_index[mesh.faces],
        mesh.labels[kept],
        mesh.table,
        pdata,
        has_labels=mesh.has_labels,
        units=mesh.units,
    )
    return compact, kept


def values_for_all(values: np.ndarray, kept: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(n, ...) per-vertex values in the input's vertex order from those of the used vertices.

    Parameters
    ----------
    values : (k, ...) array
        Values of the compacted mesh's vertices (see :func:`without_unused`).
    kept : (k,) int64
        Their indices into ``points``.
    points : (n, 3) float
        Every vertex of the input mesh; an unused vertex takes the value of the nearest used
        vertex (an exact duplicate: the value of its twin).
    """
    values = np.asarray(values)
    kept = np.asarray(kept, dtype=np.int64)
    points = np.asarray(points, dtype=np.float64)
    if values.shape[:1] != kept.shape:
        raise MeshValidationError(f"{len(values)} values for {len(kept)} kept vertices")
    if len(kept) == len(points):
        return values.copy()
    from scipy.spatial import cKDTree

    out = np.empty((len(points),) + values.shape[1:], dtype=values.dtype)
    out[kept] = values
    unused = np.ones(len(points), dtype=bool)
    unused[kept] = False
    _, nearest = cKDTree(points[kept]).query(points[unused])
    out[unused] = values[nearest]
    return out


def labels_for_all(labels: np.ndarray, kept: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(n,) int32 labels in the input's vertex order from the labels of the used vertices
    (:func:`values_for_all`: an unused vertex takes the label of the nearest used one)."""
    labels = np.asarray(labels, dtype=np.int32)
    if labels.shape != np.shape(kept):
        raise MeshValidationError(f"{len(labels)} labels for {len(kept)} kept vertices")
    return values_for_all(labels, kept, points)


def restore_unused(original: LabelledMesh, compact: LabelledMesh, kept: np.ndarray) -> LabelledMesh:
    """``compact``'s labels, table and point arrays on ``original``'s vertices and faces.

    The inverse of :func:`without_unused` for results: ``original`` is the input mesh,
    ``compact`` a result on its used vertices (``kept``), and every unused vertex takes the
    label and values of the nearest used vertex. ``compact`` itself when nothing was dropped.
    """
    if len(kept) == original.n_points:
        return compact
    pdata = {key: values_for_all(arr, kept, original.points) for key, arr in compact.point_data.items()}
    return LabelledMesh(
        original.points,
        original.faces,
        labels_for_all(compact.labels, kept, original.points),
        compact.table,
        pdata,
        has_labels=compact.has_labels,
        units=compact.units,
    )

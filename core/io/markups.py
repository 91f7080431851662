"""Landmark files: 3D Slicer markups (``.mrk.json``), Slicer ``.fcsv`` and plain CSV.

A :class:`LandmarkSet` holds its points in the *mesh frame*. Slicer reads and writes
surface models in LPS (since Slicer 4.11), so the mesh frame is LPS: points read from a RAS
file are flipped (``x, y -> -x, -y``) on reading, and flipped back on writing. The set
remembers the file's coordinate system, so a set read from RAS is written in RAS.

Formats
-------
* ``.mrk.json`` (Slicer markups schema v1.x): the first markup with ``controlPoints``;
  ``coordinateSystem`` ``LPS`` or ``RAS`` (missing: LPS, the schema default). Written with
  ``coordinateSystem`` stated (LPS by default, as Slicer does). Each point's
  ``positionStatus`` (:attr:`LandmarkSet.status`) is written and read: ``defined``, or
  ``missing``, Slicer 5's status of a point that was skipped (its position is kept in the
  file as a guess; Slicer does not place or show it). Points of any other status, or
  ``missing`` without a usable position (as Slicer writes them), are skipped on reading.
* ``.fcsv`` (Slicer fiducial CSV, versions 4.x): ``# CoordinateSystem = RAS|LPS|0|1``
  (``0`` is RAS, ``1`` LPS; missing: RAS, as in files before 4.11), columns
  ``id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID``.
* ``.csv``: ``label,x,y,z`` with an optional header row, in the mesh frame.

``.fcsv`` and ``.csv`` have no position status: ``missing`` points are left out of them.

Ids, labels, order and descriptions survive every round trip (CSV keeps labels and order).
Bad files raise :class:`LandmarkError` with one line naming the file; writes are atomic.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from atlasseg.core.errors import AtlassegError
from atlasseg.core.mesh import check_name

COORDINATE_SYSTEMS = ("LPS", "RAS")
LANDMARK_FORMATS = (".mrk.json", ".fcsv", ".csv")
MRK_SCHEMA = (
    "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
    "Resources/Schema/markups-schema-v1.0.3.json#"
)
FCSV_COLUMNS = (
    "id",
    "x",
    "y",
    "z",
    "ow",
    "ox",
    "oy",
    "oz",
    "vis",
    "sel",
    "lock",
    "label",
    "desc",
    "associatedNodeID",
)
_FLIP = np.array([-1.0, -1.0, 1.0])
#: Slicer 5's control-point position statuses (vtkMRMLMarkupsNode::GetPositionStatusAsString).
POSITION_STATUSES = ("undefined", "preview", "defined", "missing")


class LandmarkError(AtlassegError, ValueError):
    """A landmark file or landmark set is invalid (schema, no points, NaN, far from a surface)."""


@dataclass(frozen=True, eq=False)
class LandmarkSet:
    """Named points in the mesh frame (LPS).

    Attributes
    ----------
    points : (k, 3) float64
        Positions in the mesh frame.
    labels : tuple of k str
    ids : tuple of k str
        Slicer control-point ids (may be empty strings).
    descriptions : tuple of k str
    coordinate_system : "LPS" or "RAS"
        The system of the file it came from; writers use it.
    status : tuple of k str
        Slicer's ``positionStatus`` of each point (:data:`POSITION_STATUSES`; default all
        ``defined``). A ``missing`` point's position is a guess, not a landmark.
    """

    points: np.ndarray
    labels: tuple[str, ...]
    ids: tuple[str, ...] = ()
    descriptions: tuple[str, ...] = ()
    coordinate_system: str = "LPS"
    status: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        pts = np.asarray(self.points, dtype=np.float64).reshape(-1, 3) if np.size(self.points) else np.zeros((0, 3))
        k = len(pts)
        object.__setattr__(self, "points", pts)
        object.__setattr__(self, "labels", tuple(str(s) for s in self.labels))
        object.__setattr__(self, "ids", tuple(str(s) for s in self.ids) if self.ids else ("",) * k)
        object.__setattr__(
            self,
            "descriptions",
            tuple(str(s) for s in self.descriptions) if self.descriptions else ("",) * k,
        )
        cs = str(self.coordinate_system).upper()
        if cs not in COORDINATE_SYSTEMS:
            raise LandmarkError(f"unknown coordinate system {self.coordinate_system!r}; use LPS or RAS")
        object.__setattr__(self, "coordinate_system", cs)
        object.__setattr__(self, "status", tuple(str(s) for s in self.status) if self.status else ("defined",) * k)
        unknown = [s for s in self.status if s not in POSITION_STATUSES]
        if unknown:
            raise LandmarkError(f"unknown positionStatus {unknown[0]!r}; use one of {', '.join(POSITION_STATUSES)}")
        for name in ("labels", "ids", "descriptions", "status"):
            if len(getattr(self, name)) != k:
                raise LandmarkError(f"landmark {name}: {len(getattr(self, name))} values for {k} points")
        if not np.isfinite(pts).all():
            bad = int(np.flatnonzero(~np.isfinite(pts).all(axis=1))[0])
            raise LandmarkError(f"landmark {self.labels[bad]!r} (index {bad}) has NaN or infinite coordinates")

    def __len__(self) -> int:
        return len(self.points)

    def __repr__(self) -> str:
        return f"LandmarkSet({len(self)} points, {self.coordinate_system}, labels={list(self.labels[:5])}...)"

    def with_points(self, points: np.ndarray) -> LandmarkSet:
        """The same names (and statuses) in the same order at new positions (k, 3)."""
        return LandmarkSet(points, self.labels, self.ids, self.descriptions, self.coordinate_system, self.status)

    def with_status(self, status) -> LandmarkSet:
        """The same points with new position statuses (k str)."""
        return LandmarkSet(self.points, self.labels, self.ids, self.descriptions, self.coordinate_system, status)

    @property
    def defined(self) -> np.ndarray:
        """(k,) bool: the points whose status is ``defined``."""
        return np.array([s == "defined" for s in self.status], dtype=bool)

    def only_defined(self) -> LandmarkSet:
        """The ``defined`` points only, in order."""
        keep = np.flatnonzero(self.defined)
        return LandmarkSet(
            self.points[keep],
            tuple(self.labels[i] for i in keep),
            tuple(self.ids[i] for i in keep),
            tuple(self.descriptions[i] for i in keep),
            self.coordinate_system,
        )

    def in_system(self, system: str) -> np.ndarray:
        """(k, 3) positions expressed in ``system`` ("LPS" or "RAS")."""
        return self.points * _FLIP if system.upper() == "RAS" else self.points.copy()


# ---------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------
def landmark_format(path: str | os.PathLike) -> str:
    """ ".mrk.json", ".fcsv" or ".csv" from the file name, or LandmarkError."""
    name = Path(path).name.lower()
    for ext in LANDMARK_FORMATS:
        if name.endswith(ext):
            return ext
    if name.endswith(".json"):
        return ".mrk.json"
    raise LandmarkError(f"{path}: unknown landmark format; use {', '.join(LANDMARK_FORMATS)}")


def _read_text(path: Path) -> str:
    if not path.exists():
        raise LandmarkError(f"{path}: no such file")
    if path.is_dir():
        raise LandmarkError(f"{path}: is a directory, not a landmark file")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise LandmarkError(f"{path}: not a text landmark file (not UTF-8)") from None
    except OSError as exc:
        raise LandmarkError(f"{path}: {exc.strerror or exc}") from None
    if not text.strip():
        raise LandmarkError(f"{path}: file is empty")
    return text


def _finite_xyz(values, path: Path, where: str) -> list[float]:
    try:
        xyz = [float(v) for v in values]
    except (TypeError, ValueError):
        raise LandmarkError(f"{path}: {where}: coordinates are not numbers") from None
    if len(xyz) != 3:
        raise LandmarkError(f"{path}: {where}: expected 3 coordinates, got {len(xyz)}")
    if not all(math.isfinite(v) for v in xyz):
        raise LandmarkError(f"{path}: {where}: NaN or infinite coordinates")
    return xyz


def _check_names(landmarks_labels, ids, where: str) -> None:
    """:func:`atlasseg.core.mesh.check_name` on every landmark label and id."""
    for i, label in enumerate(landmarks_labels):
        check_name(label, f"{where}: landmark {i + 1} label", error=LandmarkError)
    for i, cp_id in enumerate(ids):
        check_name(cp_id, f"{where}: landmark {i + 1} id", error=LandmarkError)


def _finish(path: Path, pts, labels, ids, descs, system: str, status=()) -> LandmarkSet:
    if not pts:
        raise LandmarkError(f"{path}: no landmarks in the file")
    _check_names(labels, ids, str(path))
    arr = np.asarray(pts, dtype=np.float64)
    if system == "RAS":
        arr = arr * _FLIP
    return LandmarkSet(arr, tuple(labels), tuple(ids), tuple(descs), system, tuple(status))


def _read_mrk_json(path: Path) -> LandmarkSet:
    text = _read_text(path)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise LandmarkError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except RecursionError:
        raise LandmarkError(f"{path}: not a markups file (JSON nested too deeply)") from None
    schema = data.get("@schema", "") if isinstance(data, dict) else ""
    if not isinstance(data, dict) or "markups-schema" not in str(schema) or not isinstance(data.get("markups"), list):
        raise LandmarkError(
            f"{path}: unknown schema; expected a Slicer markups file (@schema markups-schema-v1, a 'markups' list)"
        )
    found = [m for m in data["markups"] if isinstance(m, dict) and isinstance(m.get("controlPoints"), list)]
    if not found:
        raise LandmarkError(f"{path}: no landmarks in the file (no markup with controlPoints)")
    markup = found[0]
    system = str(markup.get("coordinateSystem", "LPS")).upper()
    if system not in COORDINATE_SYSTEMS:
        raise LandmarkError(f"{path}: unknown coordinateSystem {markup.get('coordinateSystem')!r}; use LPS or RAS")
    units = markup.get("coordinateUnits", "mm")
    if units not in ("mm", None):
        raise LandmarkError(f"{path}: coordinateUnits {units!r} is not supported (mm only)")
    pts, labels, ids, descs, status = [], [], [], [], []
    for i, cp in enumerate(markup["controlPoints"]):
        if not isinstance(cp, dict):
            raise LandmarkError(f"{path}: control point {i} is not an object")
        state = cp.get("positionStatus", "defined")
        if state != "defined" and not (state == "missing" and _has_xyz(cp.get("position"))):
            continue
        if "position" not in cp:
            raise LandmarkError(f"{path}: control point {i} has no position")
        label = str(cp.get("label", ""))
        pts.append(_finite_xyz(cp["position"], path, f"landmark {label or i!r}"))
        labels.append(label)
        ids.append(str(cp.get("id", "")))
        descs.append(str(cp.get("description", "")))
        status.append(state)
    return _finish(path, pts, labels, ids, descs, system, status)


def _has_xyz(value) -> bool:
    """A 3-vector of finite numbers (Slicer writes ``""`` for a point without a position)."""
    return (
        isinstance(value, list)
        and len(value) == 3
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
    )


def _fcsv_system(value: str, path: Path) -> str:
    v = value.strip().upper()
    if v in ("RAS", "0"):
        return "RAS"
    if v in ("LPS", "1"):
        return "LPS"
    raise LandmarkError(f"{path}: unknown CoordinateSystem {value.strip()!r}; use RAS, LPS, 0 or 1")


def _read_fcsv(path: Path) -> LandmarkSet:
    text = _read_text(path)
    system = "RAS"
    columns = list(FCSV_COLUMNS)
    version = None
    body = []
    for line in text.splitlines():
        if line.startswith("#"):
            m = re.match(r"#\s*([A-Za-z ]+?)\s*=\s*(.*)$", line)
            if m:
                key, value = m.group(1).lower(), m.group(2)
                if key == "coordinatesystem":
                    system = _fcsv_system(value, path)
                elif key == "columns":
                    columns = [c.strip() for c in value.split(",")]
                elif "version" in key:
                    version = value.strip()
            continue
        if line.strip():
            body.append(line)
    if version is None or not version.startswith("4."):
        raise LandmarkError(f"{path}: unknown schema; expected '# Markups fiducial file version = 4.x'")
    missing = [c for c in ("x", "y", "z") if c not in columns]
    if missing:
        raise LandmarkError(f"{path}: the columns line lacks {', '.join(missing)}")
    col = {c: i for i, c in enumerate(columns)}
    pts, labels, ids, descs = [], [], [], []
    for lineno, row in enumerate(csv.reader(body), start=1):
        if len(row) < len(columns):
            row = row + [""] * (len(columns) - len(row))
        label = row[col["label"]] if "label" in col else str(lineno)
        pts.append(_finite_xyz([row[col["x"]], row[col["y"]], row[col["z"]]], path, f"landmark {label!r}"))
        labels.append(label)
        ids.append(row[col["id"]] if "id" in col else "")
        descs.append(row[col["desc"]] if "desc" in col else "")
    return _finish(path, pts, labels, ids, descs, system)


def _read_csv(path: Path) -> LandmarkSet:
    text = _read_text(path)
    rows = [
        r
        for r in csv.reader(io.StringIO(text))
        if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")
    ]
    if rows and [c.strip().lower() for c in rows[0][:4]] == ["label", "x", "y", "z"]:
        rows = rows[1:]
    pts, labels = [], []
    for i, row in enumerate(rows, start=1):
        if len(row) != 4:
            raise LandmarkError(f"{path}: row {i}: expected label,x,y,z (4 columns), got {len(row)}")
        pts.append(_finite_xyz(row[1:], path, f"row {i} ({row[0].strip()!r})"))
        labels.append(row[0].strip())
    return _finish(path, pts, labels, (), (), "LPS")


def read_landmarks(path: str | os.PathLike) -> LandmarkSet:
    """Read a ``.mrk.json``, ``.fcsv`` or ``.csv`` landmark file (points in the mesh frame).

    Raises
    ------
    LandmarkError
        Missing or empty file, unknown format or schema, no points, NaN coordinates.
    """
    path = Path(path)
    fmt = landmark_format(path)
    return {".mrk.json": _read_mrk_json, ".fcsv": _read_fcsv, ".csv": _read_csv}[fmt](path)


def landmark_sidecar(mesh_path: str | os.PathLike) -> Path | None:
    """``<mesh stem>.mrk.json`` beside a mesh file, if it exists."""
    p = Path(mesh_path)
    side = p.with_name(p.name[: -len(p.suffix)] + ".mrk.json") if p.suffix else p.with_name(p.name + ".mrk.json")
    return side if side.is_file() else None


# ---------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------
def _num(v: float) -> float:
    return float(f"{v:.9g}")


def mrk_json_text(landmarks: LandmarkSet, system: str | None = None) -> str:
    """Slicer markups JSON of ``landmarks`` in ``system`` (default: the set's own)."""
    system = (system or landmarks.coordinate_system).upper()
    pts = landmarks.in_system(system)
    cps = []
    for i in range(len(landmarks)):
        cps.append(
            {
                "id": landmarks.ids[i] or str(i + 1),
                "label": landmarks.labels[i],
                "description": landmarks.descriptions[i],
                "associatedNodeID": "",
                "position": [_num(v) for v in pts[i]],
                "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
                "selected": True,
                "locked": False,
                "visibility": True,
                "positionStatus": landmarks.status[i],
            }
        )
    doc = {
        "@schema": MRK_SCHEMA,
        "markups": [
            {
                "type": "Fiducial",
                "coordinateSystem": system,
                "coordinateUnits": "mm",
                "locked": False,
                "fixedNumberOfControlPoints": False,
                "labelFormat": "%N-%d",
                "lastUsedControlPointNumber": len(cps),
                "controlPoints": cps,
            }
        ],
    }
    return json.dumps(doc, indent=4) + "\n"


def fcsv_text(landmarks: LandmarkSet, system: str | None = None) -> str:
    """Slicer ``.fcsv`` (version 4.11) of ``landmarks`` in ``system``."""
    system = (system or landmarks.coordinate_system).upper()
    pts = landmarks.in_system(system)
    out = io.StringIO()
    out.write("# Markups fiducial file version = 4.11\n")
    out.write(f"# CoordinateSystem = {system}\n")
    out.write("# columns = " + ",".join(FCSV_COLUMNS) + "\n")
    w = csv.writer(out, lineterminator="\n")
    for i in range(len(landmarks)):
        x, y, z = (repr(_num(v)) for v in pts[i])
        w.writerow(
            [
                landmarks.ids[i] or str(i + 1),
                x,
                y,
                z,
                0,
                0,
                0,
                1,
                1,
                1,
                0,
                landmarks.labels[i],
                landmarks.descriptions[i],
                "",
            ]
        )
    return out.getvalue()


def csv_text(landmarks: LandmarkSet) -> str:
    """Plain ``label,x,y,z`` CSV (mesh frame) with a header row."""
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(["label", "x", "y", "z"])
    for label, p in zip(landmarks.labels, landmarks.points):
        w.writerow([label] + [repr(_num(v)) for v in p])
    return out.getvalue()


def write_landmarks(landmarks: LandmarkSet, path: str | os.PathLike, *, system: str | None = None) -> Path:
    """Write ``landmarks`` atomically in the format named by ``path``'s extension.

    Parameters
    ----------
    system : "LPS" or "RAS", optional
        Coordinate system of ``.mrk.json`` and ``.fcsv`` files (default: the set's own).
    """
    from atlasseg.core.io import write_text_atomic

    path = Path(path)
    fmt = landmark_format(path)
    if len(landmarks) == 0:
        raise LandmarkError(f"cannot write {path}: no landmarks")
    if system is not None and system.upper() not in COORDINATE_SYSTEMS:
        raise LandmarkError(f"unknown coordinate system {system!r}; use LPS or RAS")
    _check_names(landmarks.labels, landmarks.ids, f"cannot write {path}")
    if fmt != ".mrk.json":
        landmarks = landmarks.only_defined()  # no position status in these formats
        if len(landmarks) == 0:
            raise LandmarkError(f"cannot write {path}: no defined landmarks ({fmt} has no 'missing' status)")
    text = {
        ".mrk.json": lambda: mrk_json_text(landmarks, system),
        ".fcsv": lambda: fcsv_text(landmarks, system),
        ".csv": lambda: csv_text(landmarks),
    }[fmt]()
    write_text_atomic(path, text, check=lambda tmp: _check_written(tmp, landmarks))
    return path


def _check_written(tmp: Path, landmarks: LandmarkSet) -> None:
    """Read the written file back: an error unless it holds ``landmarks``' labels."""
    from atlasseg.core.errors import MeshWriteError

    try:
        back = read_landmarks(tmp)
    except LandmarkError:
        raise MeshWriteError("the written landmark file does not read back") from None
    if back.labels != landmarks.labels or back.status != landmarks.status:
        raise MeshWriteError("the written landmark file lost landmarks or their position status")

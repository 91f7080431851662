"""Crash recovery: an autosave of every modified document, offered back at the next start.

A recovery file is a small uncompressed ``.npz`` (points, faces, labels, label table,
the landmarks with their file, original path) written atomically with :func:`core.io.atomic_write`, so a crash while
writing never leaves a broken file. A clean exit (or saving the document) removes it.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PySide6 import QtCore

from atlasseg.app.model.document import Document
from atlasseg.app.model.landmarks import LandmarkLayer
from atlasseg.core.errors import AtlassegError, MeshReadError
from atlasseg.core.io import atomic_write
from atlasseg.core.io.markups import LandmarkSet
from atlasseg.core.mesh import Label, LabelledMesh, LabelTable

AUTOSAVE_INTERVAL_MS = 60_000


@dataclass(frozen=True)
class RecoveryInfo:
    """What a recovery file holds, for the "recover?" question."""

    path: Path
    key: str
    name: str
    source: str | None
    saved_at: float
    n_steps: int

    def describe(self) -> str:
        when = time.strftime("%Y-%m-%d %H:%M", time.localtime(self.saved_at))
        src = self.source or "an unsaved mesh"
        return f"{self.name} ({self.key}, from {src}), autosaved {when}, {self.n_steps} edits"


class Recovery:
    """Reads and writes recovery files in ``directory`` (one per document key)."""

    def __init__(self, directory: str | os.PathLike) -> None:
        self.directory = Path(directory)

    def path_for(self, key: str) -> Path:
        return self.directory / f"recovery-{key}.npz"

    def save(self, key: str, doc: Document) -> Path:
        self.directory.mkdir(parents=True, exist_ok=True)
        target = self.path_for(key)
        table = doc.table
        lm = doc.landmarks
        meta = {
            "key": key,
            "name": doc.name,
            "source": str(doc.path) if doc.path else None,
            "saved_at": time.time(),
            "n_steps": len(doc.history),
            "pid": os.getpid(),
            "hidden": sorted(doc.view.hidden),
            "locked": sorted(doc.view.locked),
            "units": doc.units,
            # a result's label 0 "other" (LabelTable.other): name and colour
            "other": None if table.other is None else {"name": table.other.name, "color": list(table.other.color)},
            "landmarks": {
                "path": str(lm.path) if lm.path else None,
                "system": lm.coordinate_system,
                "labels": list(lm.labels),
                "ids": list(lm.ids),
                "descriptions": list(lm.descriptions),
                "dirty": lm.dirty,
            },
        }
        with atomic_write(target) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(
                    fh,
                    points=doc.points,
                    faces=doc.faces,
                    labels=doc.labels,
                    ids=table.ids,
                    names=np.array(table.names, dtype=str),
                    colors=table.colors,
                    landmark_points=lm.points,
                    meta=np.array(json.dumps(meta)),
                )
        return target

    def pending(self) -> list[RecoveryInfo]:
        if not self.directory.is_dir():
            return []
        out = []
        for p in sorted(self.directory.glob("recovery-*.npz")):
            try:
                with np.load(p, allow_pickle=False) as z:
                    meta = json.loads(str(z["meta"]))
                out.append(
                    RecoveryInfo(
                        p,
                        meta["key"],
                        meta["name"],
                        meta.get("source"),
                        float(meta["saved_at"]),
                        int(meta.get("n_steps", 0)),
                    )
                )
            except (OSError, ValueError, KeyError):
                continue  # unreadable leftovers are ignored (and cleaned by discard)
        return out

    def load(self, info: RecoveryInfo) -> Document:
        try:
            with np.load(info.path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                table = LabelTable.from_arrays(z["ids"], [str(s) for s in z["names"]], z["colors"])
                other = meta.get("other")
                if other is not None:
                    table = table.with_other(Label(0, str(other["name"]), tuple(int(c) for c in other["color"])))
                mesh = LabelledMesh(z["points"], z["faces"], z["labels"], table)
                layer = _landmark_layer(
                    meta.get("landmarks"),
                    z["landmark_points"] if "landmark_points" in z else np.zeros((0, 3)),
                )
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise MeshReadError(f"{info.path}: unreadable recovery file ({exc})") from None
        except AtlassegError as exc:
            raise MeshReadError(f"{info.path}: {exc}") from None
        doc = Document(mesh, meta.get("source"), name=meta.get("name", ""))
        doc.view.hidden.update(meta.get("hidden", []))
        doc.view.locked.update(meta.get("locked", []))
        doc.units = str(meta.get("units", doc.units))
        doc.attach_landmarks(layer)
        doc.history.mark_modified()  # recovered work is unsaved work
        return doc

    def discard(self, key: str | None = None) -> None:
        paths = [self.path_for(key)] if key else list(self.directory.glob("recovery-*.npz"))
        for p in paths:
            try:
                p.unlink()
            except FileNotFoundError:
                pass


def _landmark_layer(meta: dict | None, points: np.ndarray) -> LandmarkLayer:
    """The recovered landmarks (an empty layer for a file written without them)."""
    if not meta:
        return LandmarkLayer()
    lms = LandmarkSet(
        np.asarray(points, dtype=np.float64).reshape(-1, 3),
        tuple(meta["labels"]),
        tuple(meta["ids"]),
        tuple(meta["descriptions"]),
        meta.get("system", "LPS"),
    )
    layer = LandmarkLayer(lms, meta.get("path"))
    if meta.get("dirty", True):
        layer.mark_modified()
    return layer


class Autosaver(QtCore.QObject):
    """Saves every document modified since its last autosave, on a timer and on demand."""

    saved = QtCore.Signal(str)
    failed = QtCore.Signal(str)

    def __init__(self, recovery: Recovery, documents, parent=None, interval_ms: int = AUTOSAVE_INTERVAL_MS) -> None:
        super().__init__(parent)
        self.recovery = recovery
        self.documents = documents  # callable -> dict[key, Document]
        self._stamps: dict[str, float] = {}
        self.timer = QtCore.QTimer(self)
        self.timer.setInterval(int(interval_ms))
        self.timer.timeout.connect(self.save_now)
        self.timer.start()

    def save_now(self, *, force: bool = False) -> list[Path]:
        """Write recovery files for dirty documents; remove them for clean ones."""
        written = []
        for key, doc in dict(self.documents()).items():
            if not doc.dirty:
                if self._stamps.pop(key, None) is not None or self.recovery.path_for(key).exists():
                    self.recovery.discard(key)
                continue
            if not force and self._stamps.get(key) == doc.modified_at:
                continue
            try:
                written.append(self.recovery.save(key, doc))
                self._stamps[key] = doc.modified_at
            except (AtlassegError, OSError) as exc:
                self.failed.emit(f"autosave failed: {exc}")
        if written:
            self.saved.emit(f"autosaved {len(written)} document(s)")
        return written

    def forget(self, key: str) -> None:
        self._stamps.pop(key, None)
        self.recovery.discard(key)

    def stop(self) -> None:
        self.timer.stop()

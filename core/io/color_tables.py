"""3D Slicer colour tables (``.ctbl``/``.txt``: ``id name R G B A`` per line)."""

from __future__ import annotations

import os
import re
from pathlib import Path

from atlasseg.core.errors import MeshReadError, MeshValidationError, MeshWriteError
from atlasseg.core.io.atomic import check_readable, write_text_atomic
from atlasseg.core.mesh import Label, LabelTable, check_name, check_table_names

COLOR_TABLE_FORMATS = (".ctbl", ".txt")


def color_table_sidecar(path: Path) -> Path | None:
    """The ``.ctbl`` (or ``.txt``) colour table beside ``path``, if one exists."""
    for ext in COLOR_TABLE_FORMATS:
        cand = path.with_suffix(ext)
        if cand.exists() and cand != path:
            return cand
    return None


def read_color_table(path: str | os.PathLike) -> LabelTable:
    """Read a 3D Slicer colour table (``id name R G B A`` per line; ``#`` comments).

    Id 0 (background) is skipped: atlasseg reserves 0 for *unlabelled*.
    """
    path = Path(path)
    check_readable(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise MeshReadError(f"{path}: colour table is not UTF-8 text") from None
    labels = []
    # newlines only: str.splitlines would cut a name at \x1c..\x1e or \x85 instead of refusing it
    for lineno, line in enumerate(text.split("\n"), 1):
        line = line.strip(" \t\r")
        if not line or line.startswith("#"):
            continue
        tok = re.split(r"[ \t]+", line)  # not str.split: it would split a name at \x1c..\x1f
        try:
            if len(tok) < 5:
                raise ValueError
            label_id = int(tok[0])
            if len(tok) >= 6:
                rgb = tuple(int(t) for t in tok[-4:-1])
                name = " ".join(tok[1:-4])
            else:
                rgb = tuple(int(t) for t in tok[-3:])
                name = " ".join(tok[1:-3])
        except ValueError:
            raise MeshReadError(f"{path}:{lineno}: expected 'id name R G B A', got {line[:80]!r}") from None
        if label_id == 0:
            continue
        check_name(name, f"{path}:{lineno}: label {label_id}", error=MeshReadError)
        try:
            labels.append(Label(label_id, name.replace("_", " "), rgb))
        except MeshValidationError as exc:
            raise MeshReadError(f"{path}:{lineno}: {exc}") from None
    try:
        return LabelTable(tuple(labels))
    except MeshValidationError as exc:
        raise MeshReadError(f"{path}: {exc}") from None


def color_table_text(table: LabelTable) -> str:
    """The Slicer colour table text of ``table`` (names checked: :class:`MeshWriteError`)."""
    check_table_names(table, "cannot write a colour table", error=MeshWriteError)
    lines = ["# Color table written by atlasseg", "# id name R G B A", "0 Background 0 0 0 0"]
    for lab in table:
        r, g, b = lab.color
        name = re.sub(r"\s+", "_", lab.name.strip()) or f"label_{lab.id}"
        lines.append(f"{lab.id} {name} {r} {g} {b} 255")
    return "\n".join(lines) + "\n"


def write_color_table(table: LabelTable, path: str | os.PathLike) -> Path:
    """Write ``table`` as a Slicer colour table, atomically."""
    path = Path(path)
    write_text_atomic(path, color_table_text(table), check=lambda tmp: _check_written(tmp, table))
    return path


def _check_written(tmp: Path, table: LabelTable) -> None:
    """Read the written table back: :class:`MeshWriteError` unless it holds ``table``'s ids."""
    try:
        back = read_color_table(tmp)
    except MeshReadError:
        raise MeshWriteError("the written colour table does not read back") from None
    if back.ids.tolist() != table.ids.tolist():
        raise MeshWriteError("the written colour table lost labels")

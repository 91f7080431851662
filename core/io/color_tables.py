"""3D Slicer colour tables (``.ctbl``/``.txt``: ``id name R G B A`` per line).

Label 0: a segmentation result's table (one with a not-skull entry,
:attr:`atlasseg.core.mesh.LabelTable.other`) is written with its line ``0 other R G B A``;
a table without one (an atlas) with Slicer's ``0 Background 0 0 0 0``, as Slicer writes it.
Reading keeps a line of id 0 only when it is named ``other`` (case-insensitive): it becomes
the table's entry 0, never a bone; any other id-0 line (``Background``) is skipped.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from atlasseg.core.errors import MeshReadError, MeshValidationError, MeshWriteError
from atlasseg.core.io.atomic import check_readable, write_text_atomic
from atlasseg.core.mesh import OTHER_NAME, UNLABELLED, Label, LabelTable, check_name, check_table_names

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

    A line of id 0 named ``other`` is the table's not-skull entry
    (:attr:`atlasseg.core.mesh.LabelTable.other`); any other id-0 line (Slicer's
    ``Background``) is skipped: 0 is never a bone.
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
        if label_id == UNLABELLED and name.replace("_", " ").strip().lower() != OTHER_NAME:
            continue  # Slicer's background line
        check_name(name, f"{path}:{lineno}: label {label_id}", error=MeshReadError)
        try:
            labels.append(Label(label_id, name.replace("_", " "), rgb))
        except MeshValidationError as exc:
            raise MeshReadError(f"{path}:{lineno}: {exc}") from None
    try:
        return LabelTable(tuple(labels))
    except MeshValidationError as exc:
        raise MeshReadError(f"{path}: {exc}") from None


def color_table_text(table: LabelTable, *, other_alpha: int = 255) -> str:
    """The Slicer colour table text of ``table`` (names checked: :class:`MeshWriteError`).

    Entry 0 is ``0 other R G B <other_alpha>`` when the table has one (a segmentation
    result: 255 for a mesh, whose other vertices are shown; 0 for a label map, whose 0
    voxels are also everything outside the bone), else ``0 Background 0 0 0 0``. The name
    of entry 0 is always written as ``other``, so that it reads back as entry 0.
    """
    check_table_names(table, "cannot write a colour table", error=MeshWriteError)
    lines = ["# Color table written by atlasseg", "# id name R G B A"]
    if table.other is not None:
        r, g, b = table.other.color
        lines += [
            "# 0 other: not skull (no counterpart on the atlas), never a bone",
            f"0 {OTHER_NAME} {r} {g} {b} {other_alpha}",
        ]
    else:
        lines.append("0 Background 0 0 0 0")
    for lab in table:
        r, g, b = lab.color
        name = re.sub(r"\s+", "_", lab.name.strip()) or f"label_{lab.id}"
        lines.append(f"{lab.id} {name} {r} {g} {b} 255")
    return "\n".join(lines) + "\n"


def write_color_table(table: LabelTable, path: str | os.PathLike, *, other_alpha: int = 255) -> Path:
    """Write ``table`` as a Slicer colour table, atomically (``other_alpha``: see
    :func:`color_table_text`)."""
    path = Path(path)
    text = color_table_text(table, other_alpha=other_alpha)
    write_text_atomic(path, text, check=lambda tmp: _check_written(tmp, table))
    return path


def _check_written(tmp: Path, table: LabelTable) -> None:
    """Read the written table back: :class:`MeshWriteError` unless it holds ``table``'s ids."""
    try:
        back = read_color_table(tmp)
    except MeshReadError:
        raise MeshWriteError("the written colour table does not read back") from None
    if [lab.id for lab in back.entries] != [lab.id for lab in table.entries]:
        raise MeshWriteError("the written colour table lost labels")

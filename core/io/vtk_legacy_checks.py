"""Legacy VTK files walked before VTK's reader sees them.

VTK's legacy reader trusts what it reads: a bit flip in a version line, a cell offset or a
field array's header line makes it read out of bounds (a segfault). These checks walk the
file's structure (not its values) and refuse what VTK would crash on.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from atlasseg.core.errors import MeshReadError


def check_legacy_structure(path: Path, data: bytes) -> bytes:
    """:class:`MeshReadError` unless the version line, the cell blocks and the field
    arrays of the legacy file ``data`` are consistent (see the module docstring).

    Returns
    -------
    bytes
        The file's keyword lines, one per line (``POINTS 162 float``, ...).
    """
    starts = line_starts(data)
    _check_legacy_layout(path, data, starts)
    _check_keyword_lines(path, data, starts)
    _check_legacy_cells(path, data, starts)
    _check_field_blocks(path, data, starts)
    return b"\n".join(data[pos : pos + 256].split(b"\n", 1)[0] for pos, _ in starts)


#: the keyword lines of a legacy file and the whole line each must be
_KEYWORD_LINES = {
    b"POINTS": rb"POINTS[ \t]+\d+[ \t]+\w+[ \t\r]*\n",
    b"FIELD": rb"FIELD[ \t]+\S+[ \t]+\d+[ \t\r]*\n",
    b"POINT_DATA": rb"POINT_DATA[ \t]+\d+[ \t\r]*\n",
    b"CELL_DATA": rb"CELL_DATA[ \t]+\d+[ \t\r]*\n",
    b"CELL_TYPES": rb"CELL_TYPES[ \t]+\d+[ \t\r]*\n",
    **{
        k: k + rb"[ \t]+\d+[ \t]+\d+[ \t\r]*\n"
        for k in (b"VERTICES", b"LINES", b"POLYGONS", b"TRIANGLE_STRIPS", b"CELLS")
    },
}


def line_starts(data: bytes, keywords=tuple(_KEYWORD_LINES)) -> list[tuple[int, bytes]]:
    """(position, keyword) of every line of ``data`` that starts with one of ``keywords``
    (followed by a blank or the end), in file order. One numpy pass over the newlines, not a
    multi-line regex or a find per keyword: binary blocks hold many newlines, and this runs
    on every read."""
    arr = np.frombuffer(data, dtype=np.uint8)
    after = np.flatnonzero(arr[:-1] == 10) + 1
    initials = np.frombuffer(bytes({kw[0] for kw in keywords}), dtype=np.uint8)
    found = []
    for pos in after[np.isin(arr[after], initials)].tolist():
        for kw in keywords:
            end = pos + len(kw)
            if data.startswith(kw, pos) and (end == len(data) or data[end] in b" \t\r\n"):
                found.append((pos, kw))
                break
    return found


def _check_keyword_lines(path: Path, data: bytes, starts) -> None:
    """Every keyword line is complete (a file cut inside one crashes VTK), and a POINTS
    line exists."""
    for pos, kw in starts:
        if re.match(_KEYWORD_LINES[kw], data[pos : pos + 256]) is None:
            raise MeshReadError(f"{path}: corrupt or truncated VTK file: an incomplete {kw.decode()} line")
    if not any(kw == b"POINTS" for _, kw in starts):
        raise MeshReadError(f"{path}: corrupt or truncated VTK file: no POINTS")


def _check_legacy_layout(path: Path, data: bytes, starts) -> None:
    """Refuse a legacy file whose version line does not parse or does not match its cell
    layout (5.x: OFFSETS and CONNECTIVITY blocks; before: counted cells). VTK's reader picks
    the layout from the version alone and crashes on the other one."""
    m = re.match(rb"# vtk DataFile Version (\d+)\.(\d+)[ \t\r]*\n", data)
    if m is None:
        raise MeshReadError(f"{path}: corrupt VTK file: the first line is not '# vtk DataFile Version X.Y'")
    new_layout = int(m.group(1)) >= 5
    cells = [(pos, kw) for pos, kw in starts if kw in _CELL_KEYWORDS]
    if cells:
        offsets = re.match(rb"[^\n]*\n[ \t]*OFFSETS[ \t]", data[cells[0][0] : cells[0][0] + 512]) is not None
        if offsets != new_layout:
            raise MeshReadError(
                f"{path}: corrupt VTK file: a version {m.group(1).decode()}.{m.group(2).decode()} "
                f"header with cells in the {'5.x' if offsets else 'pre-5.0'} layout"
            )


_CELL_KEYWORDS = (b"VERTICES", b"LINES", b"POLYGONS", b"TRIANGLE_STRIPS", b"CELLS")
_CELL_BLOCK = re.compile(rb"(VERTICES|LINES|POLYGONS|TRIANGLE_STRIPS|CELLS)[ \t]+(\d+)[ \t]+(\d+)[ \t\r]*\n")
#: the legacy writer stores vtkIdType blocks as 32-bit integers
_INT_TYPES = {
    b"vtktypeint64": ">i8",
    b"vtkidtype": ">i4",
    b"long": ">i8",
    b"vtktypeint32": ">i4",
    b"int": ">i4",
}


def _legacy_ints(data: bytes, pos: int, count: int, dtype: str, binary: bool) -> tuple[np.ndarray, int]:
    """``count`` integers of a legacy block starting at ``data[pos:]``, and the end position."""
    if binary:
        need = count * np.dtype(dtype).itemsize
        if pos + need > len(data):
            raise ValueError("block ends early")
        return np.frombuffer(data, dtype=dtype, count=count, offset=pos), pos + need
    tokens = data[pos:].split(maxsplit=count)
    if len(tokens) < count:
        raise ValueError("block ends early")
    values = np.array([int(t) for t in tokens[:count]], dtype=np.int64)
    return values, len(data) - len(tokens[count]) if len(tokens) > count else len(data)


def _check_legacy_cells(path: Path, data: bytes, starts) -> None:
    """Walk the cell blocks of a legacy file before VTK does: 5.x offsets must start at 0,
    never decrease and end at the connectivity size; pre-5.0 counts must add up to the
    block size. VTK's reader trusts them and crashes on a corrupt one."""
    binary = re.match(rb"[^\n]*\n[^\n]*\n[ \t]*BINARY", data) is not None
    for pos, kw in starts:
        if kw not in _CELL_KEYWORDS:
            continue
        m = _CELL_BLOCK.match(data, pos)
        if m is None:
            continue  # an incomplete line: _check_keyword_lines refused it
        first, second = int(m.group(2)), int(m.group(3))
        try:
            off = re.match(rb"[ \t]*OFFSETS[ \t]+(\w+)[ \t\r]*\n", data[m.end() : m.end() + 64])
            if off is not None:
                dtype = _INT_TYPES.get(off.group(1).lower())
                if dtype is None:
                    raise ValueError(f"offset type {off.group(1).decode(errors='replace')!r}")
                offsets, _ = _legacy_ints(data, m.end() + off.end(), first, dtype, binary)
                offsets = offsets.astype(np.int64)  # np.diff of int32 wraps around
                ok = first == 0 or (offsets[0] == 0 and offsets[-1] == second and bool(np.all(np.diff(offsets) >= 0)))
            else:
                values, _ = _legacy_ints(data, m.end(), second, ">i4", binary)
                at = 0
                for _ in range(first):
                    if at >= len(values) or values[at] < 0:
                        break
                    at += 1 + int(values[at])
                else:
                    at = at if at == second else -1
                ok = at == second
        except ValueError as exc:
            raise MeshReadError(f"{path}: corrupt VTK file: {m.group(1).decode()} block: {exc}") from None
        if not ok:
            raise MeshReadError(f"{path}: corrupt VTK file: the {m.group(1).decode()} block's cell sizes do not add up")


#: bytes per value of the legacy data types
_TYPE_SIZES = {
    "bit": 1,
    "unsigned_char": 1,
    "char": 1,
    "signed_char": 1,
    "short": 2,
    "unsigned_short": 2,
    "int": 4,
    "unsigned_int": 4,
    "long": 8,
    "unsigned_long": 8,
    "float": 4,
    "double": 8,
    "vtkidtype": 4,
    "vtktypeint64": 8,
    "vtktypeuint64": 8,
    "vtktypeint32": 4,
    "vtktypeuint32": 4,
    "vtktypeint8": 1,
    "vtktypeuint8": 1,
    "vtktypeint16": 2,
    "vtktypeuint16": 2,
    "vtktypefloat32": 4,
    "vtktypefloat64": 8,
}
_FIELD = re.compile(rb"FIELD[ \t]+\S+[ \t]+(\d+)[ \t\r]*\n")
_ARRAY_HEAD = re.compile(rb"[ \t\r\n]*(\S+)[ \t]+(\d+)[ \t]+(\d+)[ \t]+(\w+)[ \t\r]*\n")


def _skip_strings(data: bytes, pos: int, count: int, binary: bool) -> int:
    """The position after ``count`` strings of a legacy string array at ``data[pos:]``."""
    for _ in range(count):
        if not binary:
            nl = data.find(b"\n", pos)
            if nl < 0:
                raise ValueError("string data ends early")
            pos = nl + 1
            continue
        if pos >= len(data):
            raise ValueError("string data ends early")
        head = data[pos]
        width = {3: 1, 2: 2, 1: 4, 0: 8}[head >> 6]
        raw = bytearray(data[pos : pos + width])
        raw[0] &= 0x3F
        pos += width + int.from_bytes(bytes(raw), "big")
        if pos > len(data):
            raise ValueError("string data ends early")
    return pos


def _skip_metadata(data: bytes, pos: int) -> int:
    """After an array: skip an optional ``METADATA`` block (it ends at a blank line)."""
    m = re.match(rb"[ \t\r\n]*METADATA[ \t\r]*\n", data[pos : pos + 64])
    if m is None:
        return pos
    end = data.find(b"\n\n", pos + m.end())
    return len(data) if end < 0 else end + 2


def _check_field_blocks(path: Path, data: bytes, starts) -> None:
    """Each array of each ``FIELD`` block: a ``name components tuples type`` line of a
    known type and as many values as it declares, before the next array's line."""
    binary = re.match(rb"[^\n]*\n[^\n]*\n[ \t]*BINARY", data) is not None
    for start, kw in starts:
        if kw != b"FIELD":
            continue
        block = _FIELD.match(data, start)
        if block is None:
            continue
        pos = block.end()
        for i in range(int(block.group(1))):
            if data[pos : pos + 64].lstrip().startswith(b"NULL_ARRAY"):
                pos = data.find(b"\n", data.find(b"NULL_ARRAY", pos)) + 1
                continue
            m = _ARRAY_HEAD.match(data, pos)
            kind = m.group(4).decode("ascii", "replace").lower() if m else ""
            if m is None or (kind not in _TYPE_SIZES and kind not in ("string", "utf8_string")):
                raise MeshReadError(
                    f"{path}: corrupt VTK file: array {i + 1} of a FIELD block has no "
                    "valid 'name components tuples type' line"
                )
            count = int(m.group(2)) * int(m.group(3))
            try:
                if kind in ("string", "utf8_string"):
                    pos = _skip_strings(data, m.end(), count, binary)
                elif binary:
                    pos = m.end() + count * _TYPE_SIZES[kind]
                    if pos > len(data):
                        raise ValueError("array data ends early")
                else:
                    _, pos = _legacy_ints_or_floats(data, m.end(), count)
            except ValueError as exc:
                name = m.group(1).decode("utf-8", "replace")
                raise MeshReadError(f"{path}: corrupt VTK file: field array {name!r}: {exc}") from None
            pos = _skip_metadata(data, pos)


def _legacy_ints_or_floats(data: bytes, pos: int, count: int) -> tuple[None, int]:
    """Skip ``count`` ASCII numbers at ``data[pos:]``: (None, the end position)."""
    tokens = data[pos:].split(maxsplit=count)
    if len(tokens) < count:
        raise ValueError("array data ends early")
    try:
        [float(t) for t in tokens[:count]]
    except ValueError:
        raise ValueError("array data holds something that is not a number") from None
    return None, len(data) - len(tokens[count]) if len(tokens) > count else len(data)

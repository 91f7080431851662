"""Reading and writing labelled meshes, and Slicer colour tables.

Formats
-------
Read: STL (binary/ASCII), PLY (ASCII/binary), OBJ, VTK (legacy), VTP, OFF.
Write: VTP, VTK, PLY, STL (geometry only), OFF (geometry only).

Label contract (public: other tools read it)
--------------------------------------------
* VTP/VTK: point array ``label`` (int32); field data ``label_ids`` (int32), ``label_names``
  (strings) and ``label_colors`` (uint8, k x 3). Extra point arrays (``confidence``,
  ``distance``) are kept.
* PLY: integer vertex property ``label`` plus ``red green blue`` (uchar) colours from the
  table, so viewers without label support still show the regions; the table is also kept in
  header comments (``comment label <id> <r> <g> <b> <name>``) and a ``.ctbl`` sidecar.
* Slicer colour table (``.ctbl``/``.txt``): lines ``id name R G B A``; spaces in names are
  written as ``_`` and read back as spaces.

Vertex order: every reader keeps the file's vertex order, except STL, which stores three
corners per triangle: loading an STL merges exactly coincident corners into shared vertices,
numbered in order of first appearance. Every writer keeps the vertex order of the mesh.

All writes are atomic: the data goes to a temporary file in the target directory which is
synced and checked (its size, and a read-back of its header or content) and renamed over
the target only when complete; a failed write leaves the earlier file untouched. The
temporary files of killed runs are removed at the next write into their folder.

Corrupt files are refused with one line naming the file: truncated or inconsistent files,
cell indices outside the points, NaN or coordinates beyond 1e15, label and landmark names
with control characters or over 256 characters (:func:`atlasseg.core.mesh.check_name`;
no writer emits them). VTK's errors and warnings are captured per call, never muted
globally.

Modules
-------
* ``atomic``: file checks (readable / writable), atomic writes, stale temporaries.
* ``meshes``: ``read_mesh`` / ``write_mesh``, dispatching on the extension; the format lists.
* ``stl``, ``ply``, ``off_obj``, ``vtk_formats``: one reader (and writer) per format family.
* ``vtk_legacy_checks``, ``vtp_strings``: the structure of VTK files walked before VTK's
  readers see them (they crash on what these refuse).
* ``polygons``: fan triangulation shared by the readers.
* ``color_tables``: Slicer colour tables.

This package re-exports the public names, so ``from atlasseg.core.io import read_mesh``
works; new code may import from the module itself.
"""

from __future__ import annotations

from atlasseg.core.io.atomic import (
    atomic_write,
    check_readable,
    check_writable,
    remove_stale_temporaries,
    write_bytes_atomic,
    write_text_atomic,
)
from atlasseg.core.io.color_tables import (
    COLOR_TABLE_FORMATS,
    color_table_sidecar,
    color_table_text,
    read_color_table,
    write_color_table,
)
from atlasseg.core.io.meshes import (
    LABEL_FORMATS,
    READ_FORMATS,
    WRITE_FORMATS,
    read_mesh,
    write_mesh,
)
from atlasseg.core.io.off_obj import off_text
from atlasseg.core.io.ply import ply_bytes
from atlasseg.core.io.stl import merge_corners, stl_bytes

__all__ = [
    "COLOR_TABLE_FORMATS",
    "LABEL_FORMATS",
    "READ_FORMATS",
    "WRITE_FORMATS",
    "atomic_write",
    "check_readable",
    "check_writable",
    "color_table_sidecar",
    "color_table_text",
    "merge_corners",
    "off_text",
    "ply_bytes",
    "read_color_table",
    "read_mesh",
    "remove_stale_temporaries",
    "stl_bytes",
    "write_bytes_atomic",
    "write_color_table",
    "write_mesh",
    "write_text_atomic",
]

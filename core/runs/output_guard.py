"""Inputs are sacred: no output of a run may land on one of its inputs or on another output.

Every front end (``segment``, ``batch``, ``validate``, the GUI's export) lists the files a run
reads and the files it will write, and calls :func:`check_outputs` before any work. A path
"lands on" another when both resolve to the same file: through symbolic links, ``..``, hard
links (same device and inode) and, on a case-insensitive file system, a different case.

What a run reads is more than the files named on the command line: :func:`read_with` adds
the files read beside them (a mesh's ``.ctbl`` colour table, the atlas's ``.mrk.json``
landmarks and ``.groups.json`` structure groups, a label map's ``.ctbl``, every file of a
DICOM folder, a MetaImage's data file).
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path

from atlasseg.core.errors import AtlassegError

#: sidecar suffixes read beside a mesh or a label map (colour tables, landmarks, an atlas's
#: structure groups)
_SIDECARS = (".ctbl", ".txt", ".mrk.json", ".groups.json")
#: the most files of one input folder (a DICOM series) checked one by one
_MAX_FOLDER_FILES = 200_000


class OutputCollision(AtlassegError, ValueError):  # noqa: N818 - names the event, as Cancelled does
    """An output path resolves to an input of the run, or to another output."""


def _stem(path: Path) -> str:
    name = path.name
    for ext in (".seg.nrrd", ".nii.gz", ".mrk.json", ".groups.json"):
        if name.lower().endswith(ext):
            return name[: -len(ext)]
    return path.stem


def read_with(path: str | os.PathLike) -> list[Path]:
    """``path`` and every file read together with it.

    Parameters
    ----------
    path : path-like
        An input of the run: a mesh, a scan file, a DICOM folder, a landmark file.

    Returns
    -------
    list of Path
        The path itself, the sidecars beside it that exist (``<stem>.ctbl``, ``.txt``,
        ``.mrk.json``, ``.groups.json``, the ``.raw``/``.zraw`` of a ``.mhd``) and, for a
        folder, every file in it (a DICOM series).
    """
    p = Path(path)
    out = [p]
    if p.is_dir():
        for i, f in enumerate(sorted(q for q in p.rglob("*") if q.is_file())):
            if i >= _MAX_FOLDER_FILES:
                break
            out.append(f)
        return out
    stem = _stem(p)
    for ext in _SIDECARS:
        cand = p.with_name(stem + ext)
        if cand != p and cand.exists():
            out.append(cand)
    if p.suffix.lower() == ".mhd":
        out.extend(_metaimage_data(p))
    return out


def inputs_of(*paths: str | os.PathLike | None) -> list[Path]:
    """Every file read with each of ``paths`` (:func:`read_with`); None entries are skipped."""
    out: list[Path] = []
    for p in paths:
        if p is not None:
            out.extend(read_with(p))
    return out


def _metaimage_data(path: Path) -> list[Path]:
    """The data file a MetaImage header names (ElementDataFile), if it exists."""
    try:
        head = path.read_bytes()[:65536].decode("latin-1")
    except OSError:
        return []
    for line in head.splitlines():
        key, _, value = line.partition("=")
        if key.strip() == "ElementDataFile" and value.strip() not in ("LOCAL", "LIST", ""):
            cand = path.parent / value.strip()
            return [cand] if cand.is_file() else []
    return []


def _case_insensitive(folder: Path) -> bool:
    """True when ``folder``'s file system ignores case (tested on the folder itself)."""
    probe = folder.resolve()
    swapped = probe.with_name(probe.name.swapcase())
    if probe.name == probe.name.swapcase():
        return False
    try:
        return swapped.exists() and os.path.samefile(probe, swapped)
    except OSError:
        return False


def _key(path: Path) -> str:
    """A comparison key: the resolved path, case-folded on a case-insensitive file system."""
    resolved = path.resolve()
    parent = resolved.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    text = str(resolved)
    return text.casefold() if _case_insensitive(parent) else text


def same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """True when ``a`` and ``b`` name the same file (links, ``..``, hard links, case)."""
    pa, pb = Path(a), Path(b)
    try:
        if pa.exists() and pb.exists():
            return os.path.samefile(pa, pb)
    except OSError:
        pass
    return _key(pa) == _key(pb)


def check_outputs(inputs: Iterable[str | os.PathLike], outputs: Sequence[tuple[str, str | os.PathLike]]) -> None:
    """Refuse, before any work, an output that lands on an input or on another output.

    Parameters
    ----------
    inputs : iterable of path-like
        Every file the run reads (expand named inputs with :func:`read_with`).
    outputs : sequence of (what, path)
        Every file the run will write, with what it is ("mesh", "report", "label map", ...),
        used in the message.

    Raises
    ------
    OutputCollision
        One line naming the output and the input (or the other output) it would replace.

    The outputs are noted as planned (:func:`atlasseg.core.io.written.note_planned`), so the
    message of a run that fails later names those it did not write.
    """
    ins = [Path(p) for p in inputs]
    in_keys: dict[str, Path] = {}
    for p in ins:
        in_keys.setdefault(_key(p), p)
    seen: dict[str, tuple[str, Path]] = {}
    for what, raw in outputs:
        out = Path(raw)
        k = _key(out)
        hit = in_keys.get(k)
        if hit is None and out.exists():
            hit = next((p for p in ins if p.exists() and same_file(p, out)), None)
        if hit is not None:
            raise OutputCollision(
                f"the {what} output {out} would overwrite the input {hit}; choose another output name or folder"
            )
        if k in seen:
            other_what, other = seen[k]
            raise OutputCollision(
                f"the {what} output {out} and the {other_what} output {other} "
                "are the same file; give them different names"
            )
        seen[k] = (what, out)
    from atlasseg.core.io.written import note_planned

    note_planned([out for _, out in seen.values()])  # a failed run's message names what was not written

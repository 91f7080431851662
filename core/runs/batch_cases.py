"""The cases of a cohort run (:mod:`atlasseg.core.runs.batch`): planning, fingerprints,
resume, the summary CSV, the OUTDIR lock and a killed run's leftovers.

A case is finished when its report says ``status: "ok"``, its mesh (and label map) are
there and the report's ``config_hash`` and input fingerprints (size and mtime of the atlas
and the patient) match the current run: :func:`done_report`.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import re
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from atlasseg.core.errors import AtlassegError

STATUSES = ("ok", "flagged", "failed", "skipped")
SUMMARY_NAME = "summary.csv"
MONTAGE_NAME = "montage.png"
LOCK_NAME = ".atlasseg-batch.lock"
TIMING_STAGES = ("input", "rigid", "elastic", "labels", "total")


# ---------------------------------------------------------------------------------------
# records
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Case:
    """One patient of the cohort: its input and where its outputs go."""

    name: str
    patient: Path
    output: Path
    report: Path
    labelmap: Path | None = None  # a scan's label map (batch --labelmap-format)
    scan: tuple = ()  # a scan's options as (key, value) pairs: threshold, downsample, ...
    parts: Path | None = None  # the folder of its per-label STLs (batch --per-label-stl)


@dataclass(frozen=True)
class CaseOutcome:
    """What happened to one case.

    Attributes
    ----------
    name : str
    status : "ok", "flagged", "failed" or "skipped"
        "flagged": finished, all outputs written, but the rigid verdict is failed.
    error : str
        One-line reason ("" when ok); for a flagged case, the rigid verdict's; for a skipped
        case, why it was not run again.
    report : dict or None
        The case's report (also for a case skipped because it was already done).
    seconds : float
        Wall time of the case in its worker (0 when skipped).
    """

    name: str
    status: str
    error: str = ""
    report: dict | None = None
    seconds: float = 0.0


@dataclass(frozen=True)
class BatchResult:
    """The outcomes in input order, and the files written."""

    outcomes: tuple[CaseOutcome, ...]
    summary: Path
    montage: Path | None
    seconds: float
    workers: int
    engine: str

    def count(self, status: str) -> int:
        return sum(1 for o in self.outcomes if o.status == status)

    @property
    def all_ok(self) -> bool:
        """No case failed (skipped cases were finished before)."""
        return self.count("failed") == 0


# ---------------------------------------------------------------------------------------
# inputs and resume
# ---------------------------------------------------------------------------------------
def fingerprint(path: str | os.PathLike) -> dict[str, Any]:
    """Resolved path, size and mtime of a file (what resume compares)."""
    path = Path(path)
    st = path.stat()
    if path.is_dir():  # a DICOM folder: its files' total size and latest change
        files = [f.stat() for f in path.iterdir() if f.is_file()]
        return {
            "path": str(path.resolve()),
            "size": sum(int(f.st_size) for f in files),
            "mtime_ns": max([int(f.st_mtime_ns) for f in files] + [int(st.st_mtime_ns)]),
        }
    return {"path": str(path.resolve()), "size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns)}


def plan_cases(
    patients: Sequence[str | os.PathLike],
    outdir: str | os.PathLike,
    *,
    labelmap_ext: str | None = None,
    scan_options: dict | None = None,
    label_parts: bool = False,
) -> list[Case]:
    """One :class:`Case` per patient file (duplicates of the same file dropped); with
    ``label_parts`` each case also writes ``OUTDIR/<name>.parts/``, one STL per label.

    Raises :class:`AtlassegError` when two different files share a stem (their outputs
    would collide) or a patient is one of the outputs.
    """
    outdir = Path(outdir)
    seen: dict[Path, Case] = {}
    by_name: dict[str, Path] = {}
    for p in patients:
        path = Path(p)
        key = path.resolve()
        if key in seen:
            continue
        from atlasseg.core.volumes.reading import is_volume_path, volume_stem

        scan = is_volume_path(path)  # a DICOM folder or a volume file
        name = volume_stem(path) if scan else path.stem
        if name in by_name:
            raise AtlassegError(
                f"two patients would write the same outputs {outdir / name}.vtp: {by_name[name]} and {path}; "
                "rename one of them"
            )
        case = Case(
            name,
            path,
            outdir / f"{name}.vtp",
            outdir / f"{name}.report.json",
            outdir / f"{name}{labelmap_ext}" if scan and labelmap_ext else None,
            tuple(sorted((scan_options or {}).items())) if scan else (),
            outdir / f"{name}.parts" if label_parts else None,
        )
        if key in (case.output.resolve(), case.report.resolve()):
            raise AtlassegError(f"{path}: is an output of this batch (OUTDIR {outdir}); choose another OUTDIR")
        by_name[name] = path
        seen[key] = case
    if not seen:
        raise AtlassegError("no patient files given")
    return list(seen.values())


def case_outputs(case: Case, part_names: Sequence[str] = ()) -> list[tuple[str, Path]]:
    """(what, path) of every file a case writes or, when it fails, removes: its mesh and
    colour table, report, landmarks, label map (and its colour table) and per-label STLs
    (``part_names`` in its parts folder)."""
    from atlasseg.core.landmarks import landmarks_output_path

    name = case.name
    out = [
        (f"{name} mesh", case.output),
        (f"{name} colour table", case.output.with_suffix(".ctbl")),
        (f"{name} report", case.report),
    ]
    if case.labelmap is not None:
        from atlasseg.core.volumes.labelmap_files import labelmap_sidecar

        out.append((f"{name} label map", case.labelmap))
        side = labelmap_sidecar(case.labelmap)
        if side is not None:
            out.append((f"{name} label map colour table", side))
    out.append((f"{name} landmarks", landmarks_output_path(case.output)))
    if case.parts is not None:
        out.append((f"{name} per-label STL folder", case.parts))
        out += [(f"{name} per-label STL", case.parts / n) for n in part_names]
    return out


def check_case_paths(
    atlas_path, cases: Sequence[Case], outdir: Path, part_names: Sequence[str] = (), read_too: Sequence = ()
) -> None:
    """Refuse, before any case runs, an output of any case (or the summary, the montage)
    that lands on the atlas, on any case's input (with the files read beside them) or on
    another output (:func:`atlasseg.core.runs.output_guard.check_outputs`); ``read_too``: other
    files the run reads (the ``--config``)."""
    from atlasseg.core.runs.output_guard import check_outputs, inputs_of

    inputs = inputs_of(atlas_path, *(c.patient for c in cases), *read_too)
    outputs = [item for c in cases for item in case_outputs(c, part_names)]
    outputs += [("summary", outdir / SUMMARY_NAME), ("montage", outdir / MONTAGE_NAME)]
    check_outputs(inputs, outputs)


def read_report(path: str | os.PathLike) -> dict | None:
    """The JSON report at ``path``, or None if it is missing or unreadable (malformed, nested
    past the recursion limit): the case is then run again."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        return None
    return data if isinstance(data, dict) else None


def done_report(case: Case, config_hash: str, atlas_fp: dict) -> dict | None:
    """The case's report if the case is finished for this configuration, else None."""
    report = read_report(case.report)
    if report is None or report.get("status") != "ok" or report.get("config_hash") != config_hash:
        return None
    inputs = report.get("inputs") or {}
    try:
        patient_fp = fingerprint(case.patient)
    except OSError:
        return None
    for key, fp in (("atlas", atlas_fp), ("patient", patient_fp)):
        old = inputs.get(key) or {}
        if old.get("size") != fp["size"] or old.get("mtime_ns") != fp["mtime_ns"]:
            return None
    try:
        if case.output.stat().st_size == 0:
            return None
        if case.labelmap is not None and case.labelmap.stat().st_size == 0:
            return None
        if case.parts is not None and not case.parts.is_dir():
            return None
    except OSError:
        return None
    if case.scan and report.get("scan_options") != dict(case.scan):
        return None
    return report


def largest_first(cases: list[Case]) -> list[Case]:
    """The cases by input size, largest first (stable): with several workers the longest
    cases start first, so the last to finish are short ones (no worker idles while one
    large case runs alone). A case whose input cannot be read keeps its place at the end."""

    def size(case: Case) -> int:
        try:
            return int(fingerprint(case.patient)["size"])
        except (OSError, ValueError):
            return -1

    return sorted(cases, key=size, reverse=True)


# ---------------------------------------------------------------------------------------
# the summary, the lock, leftovers
# ---------------------------------------------------------------------------------------
def summary_rows(outcomes: Iterable[CaseOutcome], cases: Sequence[Case], label_names: Sequence[tuple[int, str]]):
    """(header, rows) of the cohort summary."""
    header = (
        ["name", "status", "error", "patient", "seconds"]
        + [f"time_{s}_s" for s in TIMING_STAGES]
        + ["icp_rms", "icp_scale", "icp_failed", "unlabelled"]
        + [f"n_{name}" for _, name in label_names]
        + ["warnings"]
    )
    by_name = {o.name: o for o in outcomes}
    rows = []
    for case in cases:
        o = by_name.get(case.name) or CaseOutcome(case.name, "skipped", "not run")
        rep = o.report if (o.report or {}).get("status") == "ok" else {}
        rep = rep or {}
        timings = rep.get("timings_s") or {}
        rigid = rep.get("rigid") or {}
        counts = {int(d["id"]): int(d["vertices"]) for d in rep.get("labels") or [] if "id" in d}
        row = [
            o.name,
            o.status,
            o.error,
            str(case.patient),
            f"{o.seconds:.3f}" if o.seconds else "",
        ]
        row += [_fmt(timings.get(s)) for s in TIMING_STAGES]
        row += [
            _fmt(rigid.get("rms")),
            _fmt(rigid.get("scale")),
            "" if "failed" not in rigid else str(bool(rigid["failed"])).lower(),
            "" if not rep else str(rep.get("unlabelled_vertices", "")),
        ]
        row += ["" if not rep else str(counts.get(lid, 0)) for lid, _ in label_names]
        row += ["; ".join(rep.get("warnings") or [])]
        rows.append(row)
    return header, rows


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


#: what a spreadsheet takes as the start of a formula (or of a cell it splits)
_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")
_PLAIN_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")


def csv_safe(cell: str) -> str:
    """``cell`` as a CSV cell no spreadsheet runs as a formula: text starting with ``= + -
    @``, a tab or a carriage return gets a leading ``'`` (plain numbers, such as ``-0.5``,
    are left alone)."""
    text = str(cell)
    if not text.startswith(_FORMULA_START) or _PLAIN_NUMBER.fullmatch(text):
        return text
    return "'" + text


def write_summary(path, outcomes, cases, label_names) -> Path:
    """Write the summary CSV (:func:`summary_rows`), every cell :func:`csv_safe`."""
    from atlasseg.core.io import write_text_atomic

    header, rows = summary_rows(outcomes, cases, label_names)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([csv_safe(c) for c in header])
    w.writerows([csv_safe(c) for c in row] for row in rows)
    write_text_atomic(path, buf.getvalue())
    return Path(path)


@contextlib.contextmanager
def outdir_lock(outdir: Path) -> Iterator[None]:
    """Refuse a second batch writing into the same OUTDIR (released even on SIGKILL)."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    fh = open(outdir / LOCK_NAME, "a+")
    try:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise AtlassegError(f"{outdir}: another 'atlasseg batch' is writing to this directory") from None
        yield
    finally:
        fh.close()


def remove_stale_temporaries(outdir: Path, cases: Sequence[Case]) -> list[Path]:
    """Delete the temporary files a killed run left for our outputs (``.<name>.*.tmp*``)."""
    names = [c.output.name for c in cases] + [c.report.name for c in cases]
    names += [c.output.with_suffix(".ctbl").name for c in cases] + [SUMMARY_NAME, MONTAGE_NAME]
    prefixes = tuple(f".{n}." for n in names)
    gone = []
    for p in outdir.iterdir():
        if p.name.startswith(prefixes) and (".tmp" in p.name or p.name.endswith(".probe")):
            with contextlib.suppress(OSError):
                p.unlink()
                gone.append(p)
    return gone

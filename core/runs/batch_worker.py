"""Running one case of a cohort run, in this process, a pool worker or a Dask worker:
:func:`run_case` segments the patient and writes its outputs (mesh, label map, landmarks,
then the report), turning every failure into a failed outcome with a one-line reason.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import threading
import time
import warnings
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any

from atlasseg.core.errors import Cancelled, user_message
from atlasseg.core.runs.batch_cases import Case, CaseOutcome, fingerprint
from atlasseg.core.runs.outputs import build_report, write_outputs

_ATLAS_LOCK = threading.Lock()
_ATLAS_CACHE: dict[tuple, Any] = {}
_ATLAS_LOADS = 0


def load_atlas_cached(path: str | os.PathLike):
    """The atlas at ``path``, read once per process (cache keyed by path, size, mtime)."""
    global _ATLAS_LOADS
    from atlasseg.core.io import read_mesh

    fp = fingerprint(path)
    key = (fp["path"], fp["size"], fp["mtime_ns"])
    with _ATLAS_LOCK:
        atlas = _ATLAS_CACHE.get(key)
        if atlas is None:
            atlas = read_mesh(path, require_labels=True)
            _ATLAS_CACHE.clear()
            _ATLAS_CACHE[key] = atlas
            _ATLAS_LOADS += 1
        return atlas


def _one_line(exc: BaseException) -> str:
    """A failed case's ``error``: the user's line, or the bug's type and message."""
    text = user_message(exc)
    if text is None:
        text = " ".join(f"internal error: {type(exc).__name__}: {exc}".split())
    return text


def _threads() -> int:
    from atlasseg.core.threads import n_threads

    return n_threads()


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def run_case(
    atlas, atlas_path, case: Case, params, atlas_fp: dict, cancel: threading.Event | None = None
) -> CaseOutcome:
    """Segment one patient and write its outputs; every failure becomes a failed outcome.

    The mesh is written before the report. A failed case gets a report with
    ``status: "failed"`` and its one-line ``error`` (its stale mesh, if any, is removed).
    When ``cancel`` is set, the registration stops at its next progress event with
    :class:`~atlasseg.core.errors.Cancelled`, which is raised, not reported: the case was
    not run.
    """
    from atlasseg.core.runs.pipeline import segment

    t0 = time.perf_counter()
    started = _now()
    worker = {
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "atlas_loads": _ATLAS_LOADS,
        "omp_threads": os.environ.get("OMP_NUM_THREADS"),
        "threads": _threads(),
    }
    try:
        patient_fp = fingerprint(case.patient)
    except OSError:
        patient_fp = None
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            if atlas is None:
                atlas = load_atlas_cached(atlas_path)
                worker["atlas_loads"] = _ATLAS_LOADS
            patient, scan = _read_patient(case)
            anchors, lm_path = _case_anchors(atlas, atlas_path, case)
            from atlasseg.core.labels.groups import atlas_groups

            result = segment(
                atlas,
                patient,
                params,
                on_event=_cancel_check(cancel),
                landmarks=anchors,
                groups=atlas_groups(atlas, atlas_path),
            )
            lm = (anchors, result.landmarks) if anchors is not None else None
        report = _ok_report(result, atlas_path, case, scan, lm, lm_path, caught)
        report.update(inputs={"atlas": atlas_fp, "patient": patient_fp}, worker=worker, started_utc=started)
        report["finished_utc"] = _now()
        write_outputs(
            result,
            case.output,
            report,
            case.report,
            before_report=_extra_files(case, scan, result, lm, lm_path),
        )
        if result.rigid.failed:  # finished (its report says ok), but not to be trusted
            return CaseOutcome(
                case.name,
                "flagged",
                f"rigid fit failed: {result.rigid.message}",
                report,
                time.perf_counter() - t0,
            )
        return CaseOutcome(case.name, "ok", "", report, time.perf_counter() - t0)
    except Cancelled:
        raise
    except Exception as exc:  # noqa: BLE001 - one bad case must not stop the cohort
        reason = _one_line(exc)
        report = _failed_report(
            reason, params, atlas_path, case, {"atlas": atlas_fp, "patient": patient_fp}, worker, started
        )
        _write_failed(case, report)
        return CaseOutcome(case.name, "failed", reason, report, time.perf_counter() - t0)


def _failed_report(reason: str, params, atlas_path, case: Case, inputs: dict, worker: dict, started: str) -> dict:
    """The report of a case that failed: its one-line ``error`` and what it ran with."""
    return {
        "atlasseg_report": 1,
        "status": "failed",
        "error": reason,
        "params": params.to_dict(),
        "config_hash": params.config_hash(),
        "atlas": str(atlas_path),
        "patient_file": str(case.patient),
        "output": None,
        "inputs": inputs,
        "worker": worker,
        "started_utc": started,
        "finished_utc": _now(),
    }


def _ok_report(result, atlas_path, case: Case, scan, lm, lm_path, caught) -> dict:
    """A finished case's report: ``segment``'s, with its landmarks, the warnings raised
    while it ran (``caught``), ``status: "ok"`` and, for a scan, its grid and options."""
    report = build_report(result, atlas_path=atlas_path, patient_path=case.patient, output=case.output)
    if lm is not None:
        report["landmarks"] = {"file": str(lm_path), **lm[0].to_dict(), **lm[1].to_dict()}
    report["warnings"] = list(report.get("warnings", [])) + [" ".join(str(w.message).split()) for w in caught]
    report["status"] = "ok"
    if case.parts is not None:
        report["label_parts"] = str(case.parts)
    if scan is not None:
        from atlasseg.core.runs.outputs import scan_report

        volume, surface = scan
        report["scan"] = scan_report(volume, surface, labelmap_path=case.labelmap)
        report["scan_options"] = dict(case.scan)
    return report


def _cancel_check(cancel: threading.Event | None) -> Callable[[Any], None] | None:
    """An ``on_event`` for :func:`~atlasseg.core.runs.pipeline.segment` that raises Cancelled once
    ``cancel`` is set (None: no check)."""
    if cancel is None:
        return None

    def check(_event) -> None:
        if cancel.is_set():
            raise Cancelled("batch stopped")

    return check


def _read_patient(case: Case):
    """``(patient mesh, scan)``: a mesh file as is (scan None), or a scan's bone surface
    (scan = what read_scan_surface returned, for the report and the label map)."""
    if not case.scan:
        from atlasseg.core.io import read_mesh

        return read_mesh(case.patient), None
    from atlasseg.core.volumes.surface import SurfaceParams, read_scan_surface

    opts = dict(case.scan)
    scan = read_scan_surface(
        case.patient,
        series=opts.pop("series", None),
        downsample=opts.pop("downsample", 1),
        allow_gaps=opts.pop("allow_gaps", False),
        params=SurfaceParams(**opts),
    )
    return scan[1].mesh, scan


def _extra_files(case: Case, scan, result, lm, lm_path):
    """The writer of a case's files besides the mesh (label map, per-label STLs, landmarks),
    run before its report so that an "ok" report still marks a complete case."""

    def write() -> None:
        if case.parts is not None:
            from atlasseg.core.runs.outputs import write_label_parts

            write_label_parts(result.mesh, case.parts)
        if scan is not None and case.labelmap is not None:
            from atlasseg.core.runs.outputs import write_scan_labelmap

            write_scan_labelmap(scan, result.mesh, case.labelmap)
        if lm is not None:
            from atlasseg.core.io.markups import write_landmarks

            write_landmarks(lm[1].landmarks, lm_path)

    return write


def _write_failed(case: Case, report: dict) -> None:
    """A failed case's report; its stale mesh, label map and landmarks are removed."""
    with contextlib.suppress(Exception):
        from atlasseg.core.io import write_text_atomic
        from atlasseg.core.landmarks import landmarks_output_path

        for stale in (case.output, case.labelmap, landmarks_output_path(case.output)):
            if stale is not None:
                with contextlib.suppress(FileNotFoundError):
                    stale.unlink()
        write_text_atomic(case.report, json.dumps(report, indent=2) + "\n")


def _case_anchors(atlas, atlas_path, case: Case):
    """(anchors, path): the atlas landmarks (``<atlas stem>.mrk.json`` beside the atlas),
    carried onto this case by the pipeline and written to ``<output stem>.mrk.json``;
    (None, None) when the atlas has none."""
    from atlasseg.core.landmarks import atlas_anchors, landmarks_output_path

    anchors = atlas_anchors(atlas, atlas_path)
    if anchors is None:
        return None, None
    return anchors, landmarks_output_path(case.output)

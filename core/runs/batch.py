"""Cohort runs: the engine behind ``atlasseg batch ATLAS PATIENTS... -o OUTDIR``.

Every patient ``P`` gives ``OUTDIR/<P's stem>.vtp`` (plus its ``.ctbl``) and
``OUTDIR/<stem>.report.json``, exactly as ``atlasseg segment -o ... --report ...`` would, with
more report keys: ``status`` ("ok" or "failed"; a failed case's report also has its
one-line ``error``), ``inputs`` (size and mtime of the atlas and the patient), ``worker``
(host, pid, how many times that worker loaded the atlas, its OMP_NUM_THREADS) and
``started_utc``/``finished_utc``. A cohort summary ``OUTDIR/summary.csv`` has one row per case and
``OUTDIR/montage.png`` shows every case's labels.

Engines
-------
* ``workers == 1``: in this process, one case after the other.
* ``workers > 1``: ``workers`` cases at once, one on a thread of this process (which has
  the atlas and its imports already, so it starts at once) and the others in a
  :class:`~concurrent.futures.ProcessPoolExecutor` (``spawn`` context) whose initializer
  loads the atlas once per worker. Every lane runs with ``cores // workers`` threads: the
  workers through the environment they start with, this process through threadpoolctl.
* ``scheduler="tcp://host:port"``: a Dask distributed cluster (``atlasseg[cluster]``). The
  paths must be readable and OUTDIR writable on the workers (a shared file system); each
  worker keeps the atlas in a cache keyed by path, size and mtime.

Crash safety and resume
-----------------------
Every file is written atomically (temporary file + rename), the mesh before the report, so
a report with ``status == "ok"`` marks a finished case. ``resume=True`` skips a case when
its report says ok, its mesh exists, and the report's ``config_hash`` and the atlas and
patient size/mtime match the current run; everything else is run again. Leftover temporary
files of a killed run are removed at the start. A lock file keeps two runs out of the same
OUTDIR.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import math
import os
import signal
import socket
import sys
import threading
import time
import warnings
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

from atlasseg.core.errors import AtlassegError, Cancelled, user_message
from atlasseg.core.runs.outputs import build_report, write_outputs

STATUSES = ("ok", "failed", "skipped")
SUMMARY_NAME = "summary.csv"
MONTAGE_NAME = "montage.png"
LOCK_NAME = ".atlasseg-batch.lock"
TIMING_STAGES = ("input", "rigid", "elastic", "labels", "total")
# ATLASSEG_THREADS (atlasseg.core.threads) caps KD-tree workers and the TPS pool as well
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "VECLIB_MAXIMUM_THREADS",
              "NUMEXPR_NUM_THREADS", "BLIS_NUM_THREADS", "ATLASSEG_THREADS")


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


@dataclass(frozen=True)
class CaseOutcome:
    """What happened to one case.

    Attributes
    ----------
    name : str
    status : "ok", "failed" or "skipped"
    error : str
        One-line reason ("" when ok); for a skipped case, why it was not run again.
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
# inputs
# ---------------------------------------------------------------------------------------
def fingerprint(path: str | os.PathLike) -> dict[str, Any]:
    """Resolved path, size and mtime of a file (what resume compares)."""
    path = Path(path)
    st = path.stat()
    if path.is_dir():  # a DICOM folder: its files' total size and latest change
        files = [f.stat() for f in path.iterdir() if f.is_file()]
        return {"path": str(path.resolve()), "size": sum(int(f.st_size) for f in files),
                "mtime_ns": max([int(f.st_mtime_ns) for f in files] + [int(st.st_mtime_ns)])}
    return {"path": str(path.resolve()), "size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns)}


def plan_cases(patients: Sequence[str | os.PathLike], outdir: str | os.PathLike, *,
               labelmap_ext: str | None = None, scan_options: dict | None = None) -> list[Case]:
    """One :class:`Case` per patient file (duplicates of the same file dropped).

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
        case = Case(name, path, outdir / f"{name}.vtp", outdir / f"{name}.report.json",
                    outdir / f"{name}{labelmap_ext}" if scan and labelmap_ext else None,
                    tuple(sorted((scan_options or {}).items())) if scan else ())
        if key in (case.output.resolve(), case.report.resolve()):
            raise AtlassegError(f"{path}: is an output of this batch (OUTDIR {outdir}); choose another OUTDIR")
        by_name[name] = path
        seen[key] = case
    if not seen:
        raise AtlassegError("no patient files given")
    return list(seen.values())


def read_report(path: str | os.PathLike) -> dict | None:
    """The JSON report at ``path``, or None if it is missing or unreadable."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError):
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
    except OSError:
        return None
    if case.scan and report.get("scan_options") != dict(case.scan):
        return None
    return report


# ---------------------------------------------------------------------------------------
# running one case (in this process, a pool worker or a Dask worker)
# ---------------------------------------------------------------------------------------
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
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds")


def run_case(atlas, atlas_path, case: Case, params, atlas_fp: dict,
             cancel: threading.Event | None = None) -> CaseOutcome:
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
    worker = {"host": socket.gethostname(), "pid": os.getpid(), "atlas_loads": _ATLAS_LOADS,
              "omp_threads": os.environ.get("OMP_NUM_THREADS"), "threads": _threads()}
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
            result = segment(atlas, patient, params, on_event=_cancel_check(cancel), landmarks=anchors)
            lm = (anchors, result.landmarks) if anchors is not None else None
        report = build_report(result, atlas_path=atlas_path, patient_path=case.patient, output=case.output)
        if lm is not None:
            report["landmarks"] = {"file": str(lm_path), **lm[0].to_dict(), **lm[1].to_dict()}
        report["warnings"] = list(report.get("warnings", [])) + [
            " ".join(str(w.message).split()) for w in caught
        ]
        report["status"] = "ok"
        if scan is not None:
            from atlasseg.core.runs.outputs import scan_report

            report["scan"] = scan_report(*scan, labelmap_path=case.labelmap)
            report["scan_options"] = dict(case.scan)
        report["inputs"] = {"atlas": atlas_fp, "patient": patient_fp}
        report["worker"] = worker
        report["started_utc"] = started
        report["finished_utc"] = _now()
        write_outputs(result, case.output, report, case.report,
                      before_report=_extra_files(case, scan, result, lm, lm_path))
        return CaseOutcome(case.name, "ok", "", report, time.perf_counter() - t0)
    except Cancelled:
        raise
    except Exception as exc:  # one bad case must not stop the cohort
        reason = _one_line(exc)
        report = {
            "atlasseg_report": 1,
            "status": "failed",
            "error": reason,
            "params": params.to_dict(),
            "config_hash": params.config_hash(),
            "atlas": str(atlas_path),
            "patient_file": str(case.patient),
            "output": None,
            "inputs": {"atlas": atlas_fp, "patient": patient_fp},
            "worker": worker,
            "started_utc": started,
            "finished_utc": _now(),
        }
        _write_failed(case, report)
        return CaseOutcome(case.name, "failed", reason, report, time.perf_counter() - t0)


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
    scan = read_scan_surface(case.patient, series=opts.pop("series", None),
                             downsample=opts.pop("downsample", 1), params=SurfaceParams(**opts))
    return scan[1].mesh, scan


def _extra_files(case: Case, scan, result, lm, lm_path):
    """The writer of a case's files besides the mesh (label map, landmarks), run before its
    report so that an "ok" report still marks a complete case."""

    def write() -> None:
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


# local pool workers ---------------------------------------------------------------------
_WORKER: dict[str, Any] = {}


def _die_with_parent(parent: int) -> None:
    """End this worker when the batch process ``parent`` ends, even by SIGKILL, so that no
    orphan goes on taking queued cases and writing files: PR_SET_PDEATHSIG on Linux, else a
    thread watching the parent. A worker whose parent died while it was starting exits."""
    if os.getppid() != parent:
        os._exit(1)
    if sys.platform.startswith("linux"):
        with contextlib.suppress(Exception):
            import ctypes

            if ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL) == 0:  # PR_SET_PDEATHSIG
                if os.getppid() != parent:  # the parent died before prctl
                    os._exit(1)
                return

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="atlasseg-parent-watch", daemon=True).start()


def _init_worker(atlas_path: str, parent: int) -> None:
    """Pool initializer: load the atlas and import the registration once, while the parent
    still prepares; Ctrl+C is the parent's to handle. An atlas that cannot be read here is
    read again by each task, which then fails with the one-line reason."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _die_with_parent(parent)
    with contextlib.suppress(Exception):
        _WORKER["atlas"] = load_atlas_cached(atlas_path)
    import atlasseg.core.landmarks  # noqa: F401  (scipy, the locator: the first case's imports)
    import atlasseg.core.runs.pipeline  # noqa: F401


def _warm_up() -> None:
    """A no-op task: submitted first, it makes the pool start its worker at once."""


def _start_pool(atlas_path, workers: int) -> ProcessPoolExecutor:
    """The ``workers - 1`` spawned workers of a ``workers``-lane local run, started now (their
    interpreter, imports and atlas load overlap this process's preparation)."""
    import multiprocessing as mp

    # spawn, not fork: this process's BLAS has its thread pool already (and it may have
    # other threads); not forkserver: its workers would outlive a SIGKILLed batch
    pool = ProcessPoolExecutor(max_workers=workers - 1, mp_context=mp.get_context("spawn"),
                               initializer=_init_worker, initargs=(str(atlas_path), os.getpid()))
    with limited_thread_env(max(1, default_workers() // workers)):
        pool.submit(_warm_up)
    return pool


def _pool_task(atlas_path: str, case: Case, params, atlas_fp: dict) -> CaseOutcome:
    atlas = _WORKER.get("atlas")
    if atlas is None:
        atlas = load_atlas_cached(atlas_path)
    return run_case(atlas, atlas_path, case, params, atlas_fp)


def dask_task(atlas_path: str, case: Case, params, atlas_fp: dict) -> CaseOutcome:
    """The Dask task: atlas from the worker's cache, then :func:`run_case`."""
    return run_case(None, atlas_path, case, params, atlas_fp)


def default_workers() -> int:
    """Cores this process may use."""
    with contextlib.suppress(AttributeError, OSError):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def limited_thread_env(threads: int) -> Iterator[None]:
    """Set the BLAS/OpenMP thread variables (unless the user set them) while workers start.

    Spawned workers import numpy before any initializer runs, so the limit has to be in
    the environment they are started with.
    """
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    for k in THREAD_ENV:
        os.environ.setdefault(k, str(threads))
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


# ---------------------------------------------------------------------------------------
# engines: each yields CaseOutcome as cases finish; closing it stops the rest
# ---------------------------------------------------------------------------------------
def _serial(atlas, atlas_path, cases, params, atlas_fp) -> Iterator[CaseOutcome]:
    for case in cases:
        yield run_case(atlas, atlas_path, case, params, atlas_fp)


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


def _local_pool(atlas, atlas_path, cases, params, atlas_fp, workers,
                pool: ProcessPoolExecutor | None = None) -> Iterator[CaseOutcome]:
    """``workers`` cases at once: one on a thread of this process (atlas loaded, imports
    done: it starts at once) and ``workers - 1`` in spawned processes.

    Each lane takes the next case (largest first) only when it is free, so no case waits
    queued behind a busy worker while another lane is idle. Every lane runs with
    ``cores // workers`` threads. Closing the stream (Ctrl+C, ``--fail-fast``) cancels the
    case running here at its next progress event and ends the worker processes.
    ``pool``: the workers if already started (:func:`_start_pool` with ``workers``).
    """
    from collections import deque
    from concurrent.futures import ThreadPoolExecutor

    from atlasseg.core.threads import limit_threads, vtk_smp

    threads = max(1, default_workers() // workers)
    todo = deque(largest_first(list(cases)))
    cancel = threading.Event()
    here = ThreadPoolExecutor(max_workers=1, thread_name_prefix="atlasseg-case")
    pool = pool or _start_pool(atlas_path, workers)
    lanes = [(here, 1), (pool, workers - 1)]
    pending: dict = {}

    def fill() -> None:
        with limited_thread_env(threads):  # the pool starts its workers as cases are submitted
            _fill()

    def _fill() -> None:
        for executor, capacity in lanes:
            while todo and sum(ex is executor for ex, _ in pending.values()) < capacity:
                case = todo.popleft()
                try:
                    fut = (here.submit(run_case, atlas, atlas_path, case, params, atlas_fp, cancel=cancel)
                           if executor is here else
                           pool.submit(_pool_task, str(atlas_path), case, params, atlas_fp))
                except Exception as exc:  # the pool broke (a worker died): this case fails
                    fut = Future()
                    fut.set_exception(exc)
                pending[fut] = (executor, case)

    clean = False
    try:
        with limit_threads(threads):  # this process's lane (BLAS, KD-trees, the TPS pool)
            vtk_smp()  # and VTK's filters: set here, on the main thread, for the lane's cases
            fill()
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    _, case = pending.pop(fut)
                    try:
                        outcome = fut.result()
                    except Exception as exc:  # a worker died (BrokenProcessPool) or similar
                        outcome = CaseOutcome(case.name, "failed", f"worker failed: {_one_line(exc)}")
                    fill()  # keep the lanes busy while the outcome is handled
                    yield outcome
        clean = True
    finally:
        cancel.set()
        if clean:
            pool.shutdown(wait=True)
        else:
            _stop_pool(pool)
        here.shutdown(wait=True, cancel_futures=True)  # the case running here stops at its next event


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel what has not started and end the workers now (Ctrl+C, --fail-fast)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(5)


def _dask(address, atlas_path, cases, params, atlas_fp, info: dict) -> Iterator[CaseOutcome]:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise AtlassegError(
            "--scheduler needs Dask distributed, which is not installed: pip install 'atlasseg[cluster]'"
        ) from None
    try:
        client = Client(address, timeout="10s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise AtlassegError(f"cannot connect to the Dask scheduler at {address}: {_one_line(exc)}") from None
    futures = {}
    try:
        with contextlib.suppress(Exception):
            info["workers"] = len(client.scheduler_info().get("workers", {}))
        stamp = f"{os.getpid()}-{time.time_ns()}"
        for case in cases:
            fut = client.submit(dask_task, str(atlas_path), case, params, atlas_fp,
                                key=f"atlasseg-{case.name}-{stamp}", pure=False)
            futures[fut] = case
        for fut in as_completed(list(futures), loop=client.loop):
            case = futures.pop(fut)
            try:
                outcome = fut.result()
            except Exception as exc:  # KilledWorker, lost connection
                outcome = CaseOutcome(case.name, "failed", f"dask task failed: {_one_line(exc)}")
            yield outcome
    finally:
        if futures:  # stopped early: drop what has not run
            with contextlib.suppress(Exception):
                client.cancel(list(futures))
        with contextlib.suppress(Exception):
            client.close()


# ---------------------------------------------------------------------------------------
# summary and montage
# ---------------------------------------------------------------------------------------
def summary_rows(outcomes: Iterable[CaseOutcome], cases: Sequence[Case], label_names: Sequence[tuple[int, str]]):
    """(header, rows) of the cohort summary."""
    header = (["name", "status", "error", "patient", "seconds"]
              + [f"time_{s}_s" for s in TIMING_STAGES]
              + ["icp_rms", "icp_scale", "icp_failed", "unlabelled"]
              + [f"n_{name}" for _, name in label_names] + ["warnings"])
    by_name = {o.name: o for o in outcomes}
    rows = []
    for case in cases:
        o = by_name.get(case.name) or CaseOutcome(case.name, "skipped", "not run")
        rep = o.report if (o.report or {}).get("status") == "ok" else {}
        rep = rep or {}
        timings = rep.get("timings_s") or {}
        rigid = rep.get("rigid") or {}
        counts = {int(d["id"]): int(d["vertices"]) for d in rep.get("labels") or [] if "id" in d}
        row = [o.name, o.status, o.error, str(case.patient), f"{o.seconds:.3f}" if o.seconds else ""]
        row += [_fmt(timings.get(s)) for s in TIMING_STAGES]
        row += [_fmt(rigid.get("rms")), _fmt(rigid.get("scale")),
                "" if "failed" not in rigid else str(bool(rigid["failed"])).lower(),
                "" if not rep else str(rep.get("unlabelled_vertices", ""))]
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


def write_summary(path, outcomes, cases, label_names) -> Path:
    from atlasseg.core.io import write_text_atomic

    header, rows = summary_rows(outcomes, cases, label_names)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    write_text_atomic(path, buf.getvalue())
    return Path(path)


def render_montage(panels: Sequence[tuple[str, Path | None, str]], path, *, panel=(260, 220),
                   max_cols: int = 6, max_panels: int = 120) -> Path:
    """A grid of small label renders, one per case.

    Parameters
    ----------
    panels : (title, mesh path or None, status) per case; a case without a mesh gets an
        empty panel saying why.
    """
    from atlasseg.core.runs.render import _headless_setup, view_axes

    _headless_setup()
    import numpy as np
    import pyvista as pv

    from atlasseg.core.io import atomic_write, read_mesh

    if not panels:
        raise AtlassegError("no cases to show in the montage")
    shown = list(panels[:max_panels])
    extra = len(panels) - len(shown)
    n = len(shown) + (1 if extra else 0)
    cols = min(max_cols, max(1, math.ceil(math.sqrt(n))))
    rows = math.ceil(n / cols)
    plotter = pv.Plotter(off_screen=True, shape=(rows, cols), border=False,
                         window_size=[panel[0] * cols, panel[1] * rows])
    try:
        for i in range(rows * cols):
            plotter.subplot(i // cols, i % cols)
            plotter.set_background("white")
            if i >= len(shown):
                if i == len(shown) and extra:
                    plotter.add_text(f"+{extra} more cases\n(see summary.csv)", font_size=9, color="black",
                                     position="upper_left")
                continue
            title, mesh_path, status = shown[i]
            mesh = None
            if mesh_path is not None:
                with contextlib.suppress(AtlassegError, OSError):
                    mesh = read_mesh(mesh_path)
            if mesh is None:
                plotter.add_text(f"{title}\n{status}", font_size=9, color="red", position="upper_left")
                continue
            poly = mesh.to_pyvista()
            poly.point_data["rgb"] = mesh.vertex_colors()
            plotter.add_mesh(poly, scalars="rgb", rgb=True, smooth_shading=True)
            plotter.add_text(title, font_size=8, color="black", position="upper_left")
            _, view, up = view_axes(np.asarray(mesh.points))
            plotter.view_vector(view, viewup=up)
            plotter.reset_camera()
            plotter.camera.zoom(1.2)
        path = Path(path)
        with atomic_write(path) as tmp:
            plotter.screenshot(str(tmp))
    finally:
        plotter.close()
    return path


# ---------------------------------------------------------------------------------------
# the cohort
# ---------------------------------------------------------------------------------------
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


def run_batch(
    atlas_path: str | os.PathLike,
    patients: Sequence[str | os.PathLike],
    outdir: str | os.PathLike,
    params=None,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
    fail_fast: bool = False,
    montage: bool = True,
    on_outcome: Callable[[CaseOutcome], None] | None = None,
    on_start: Callable[[int, int], None] | None = None,
    labelmap_ext: str | None = None,
    scan_options: dict | None = None,
) -> BatchResult:
    """Segment every patient with the atlas; write per-case outputs, summary and montage.

    Parameters
    ----------
    atlas_path : labelled atlas mesh
    patients : patient mesh files (their stems name the outputs)
    outdir : created if needed
    params : SegmentParams (default: the defaults)
    workers : cases run at once (default: cores): one in this process, the others in
        ``workers - 1`` spawned worker processes (started before the inputs are checked)
    scheduler : Dask scheduler address; overrides ``workers``
    resume : skip cases already finished with the same configuration and inputs
    fail_fast : stop at the first failed case (the cases not run are "skipped")
    montage : write ``montage.png``
    on_outcome : called with each CaseOutcome as it arrives (progress)
    on_start : called with (cases, already done) before the first case runs
    labelmap_ext : for scans (DICOM folders, volume files), also write ``<name><ext>``, a label
        map on the scan's grid (``.seg.nrrd``, ``.nii.gz`` or ``.nrrd``)
    scan_options : SurfaceParams fields, ``series`` and ``downsample`` for the scans

    Returns
    -------
    BatchResult. KeyboardInterrupt is re-raised after the summary of what finished has
    been written.
    """
    t_start = time.perf_counter()
    started = _now()
    lanes = workers or default_workers()
    early = None
    if scheduler is None and lanes > 1 and len(patients) > 1:
        early = _start_pool(atlas_path, lanes)  # starts while the inputs are checked, for `lanes`
    try:
        run = _prepare(atlas_path, patients, outdir, params, workers,
                       dict(labelmap_ext=labelmap_ext, scan_options=scan_options))
    except BaseException:
        if early is not None:
            _stop_pool(early)
        raise
    with outdir_lock(run.outdir), _unused_pool_stopped(early, lanes) as take:
        remove_stale_temporaries(run.outdir, run.cases)
        outcomes, todo = _already_done(run, resume)
        engine, n_workers, stream, info = _engine(run, todo, workers, scheduler, take)
        if on_start is not None:
            on_start(len(run.cases), len(run.cases) - len(todo))
        try:
            stopped = _collect(stream, outcomes, on_outcome, fail_fast)
        except KeyboardInterrupt:
            stream.close()
            _finish(run, outcomes, "not run: interrupted", started)
            remove_stale_temporaries(run.outdir, run.cases)
            raise
        finally:
            stream.close()
        ordered = _finish(run, outcomes, stopped or "not run", started)
        remove_stale_temporaries(run.outdir, run.cases)
        montage_path = _write_montage(run, ordered) if montage else None
    n_used = info.get("workers", 0) if scheduler else (1 if engine == "serial" else n_workers)
    return BatchResult(tuple(ordered), run.outdir / SUMMARY_NAME, montage_path,
                       time.perf_counter() - t_start, n_used, engine)


@dataclass(frozen=True)
class _Run:
    """What every step of a batch run needs: inputs checked, cases planned."""

    atlas: Any
    atlas_path: Path
    atlas_fp: dict
    label_names: list
    outdir: Path
    cases: list
    params: Any
    config_hash: str


def _prepare(atlas_path, patients, outdir, params, workers, plan: dict | None = None) -> _Run:
    """Check everything that can fail before a case runs: atlas, OUTDIR, the summary path."""
    from atlasseg.core.io import check_writable
    from atlasseg.core.runs.params import SegmentParams

    params = params or SegmentParams()
    atlas_path = Path(atlas_path)
    outdir = Path(outdir)
    if workers is not None and workers < 1:
        raise AtlassegError("--workers must be at least 1")
    atlas = load_atlas_cached(atlas_path)  # fail early, before any worker starts
    atlas_fp = fingerprint(atlas_path)
    label_names = [(lab.id, lab.name) for lab in atlas.table]
    if outdir.exists() and not outdir.is_dir():
        raise AtlassegError(f"cannot write to {outdir}: it is not a directory")
    try:
        outdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise AtlassegError(f"cannot create {outdir}: {exc.strerror or exc}") from None
    cases = plan_cases(patients, outdir, **(plan or {}))
    check_writable(outdir / SUMMARY_NAME)
    return _Run(atlas, atlas_path, atlas_fp, label_names, outdir, cases, params,
                params.config_hash())


def _already_done(run: _Run, resume: bool) -> tuple[dict[str, CaseOutcome], list[Case]]:
    """The outcomes of cases finished before (with ``resume``), and the cases to run."""
    outcomes: dict[str, CaseOutcome] = {}
    todo = []
    for case in run.cases:
        rep = done_report(case, run.config_hash, run.atlas_fp) if resume else None
        if rep is not None:
            outcomes[case.name] = CaseOutcome(case.name, "skipped", "", rep)
        else:
            todo.append(case)
    return outcomes, todo


@contextlib.contextmanager
def _unused_pool_stopped(pool: ProcessPoolExecutor | None, started_for: int):
    """Yields ``take(lanes)``: the early-started pool (started for ``started_for`` lanes) if
    the run has that many lanes, else None. On exit the pool is stopped whatever happened
    (a no-op once the engine has shut it down)."""
    def take(lanes: int) -> ProcessPoolExecutor | None:
        return pool if lanes == started_for else None

    try:
        yield take
    finally:
        if pool is not None:
            _stop_pool(pool)


def _engine(run: _Run, todo: list[Case], workers, scheduler, take_pool=lambda lanes: None):
    """``(engine name, workers, outcome stream, info)`` for the cases to run; ``take_pool(n)``
    gives the already started workers of an ``n``-lane run, if any."""
    n_workers = max(1, min(workers or default_workers(), len(todo) or 1))
    info: dict[str, Any] = {}
    if scheduler:
        # the workers may run elsewhere (shared file system): give them absolute paths
        remote = [replace(c, patient=c.patient.resolve(), output=c.output.resolve(), report=c.report.resolve(),
                          labelmap=c.labelmap.resolve() if c.labelmap else None) for c in todo]
        stream = (_dask(scheduler, run.atlas_path.resolve(), remote, run.params, run.atlas_fp, info)
                  if todo else _serial(run.atlas, run.atlas_path, [], run.params, run.atlas_fp))
        return f"dask {scheduler}", n_workers, stream, info
    if n_workers == 1:
        return "serial", 1, _serial(run.atlas, run.atlas_path, todo, run.params, run.atlas_fp), info
    return "processes", n_workers, _local_pool(run.atlas, run.atlas_path, todo, run.params, run.atlas_fp,
                                               n_workers, take_pool(n_workers)), info


def _collect(stream, outcomes: dict[str, CaseOutcome], on_outcome, fail_fast: bool) -> str:
    """Take outcomes as they arrive; return why the rest was not run ("" if all were)."""
    for outcome in stream:
        outcomes[outcome.name] = outcome
        if on_outcome is not None:
            on_outcome(outcome)
        if fail_fast and outcome.status == "failed":
            return f"not run: --fail-fast stopped the batch after {outcome.name} failed"
    return ""


def _write_montage(run: _Run, ordered: list[CaseOutcome]) -> Path | None:
    panels = [(o.name, c.output if o.status != "failed" and o.report is not None else None,
               o.status if not o.error else f"{o.status}: {o.error[:60]}")
              for o, c in zip(ordered, run.cases)]
    try:
        return render_montage(panels, run.outdir / MONTAGE_NAME)
    except Exception as exc:  # a missing OpenGL must not fail a finished cohort
        warnings.warn(f"montage not written: {_one_line(exc)}", RuntimeWarning, stacklevel=3)
        return None


def _finish(run: _Run, outcomes: dict[str, CaseOutcome], not_run_reason: str,
            started_utc: str) -> list[CaseOutcome]:
    """Write the summary. A case without an outcome (interrupted, --fail-fast) whose
    outputs are complete anyway is "ok" if a worker of this run finished it, else
    "skipped" (done before)."""
    ordered = []
    for c in run.cases:
        outcome = outcomes.get(c.name)
        if outcome is None:
            rep = done_report(c, run.config_hash, run.atlas_fp)
            if rep is None:
                outcome = CaseOutcome(c.name, "skipped", not_run_reason)
            else:
                status = "ok" if str(rep.get("finished_utc", "")) >= started_utc else "skipped"
                outcome = CaseOutcome(c.name, status, "", rep)
        ordered.append(outcome)
    write_summary(run.outdir / SUMMARY_NAME, ordered, run.cases, run.label_names)
    return ordered

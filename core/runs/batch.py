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
import os
import time
import warnings
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from atlasseg.core.errors import AtlassegError
from atlasseg.core.fields import check_number
from atlasseg.core.runs.batch_cases import (  # noqa: F401  (Case, largest_first: re-exported)
    MONTAGE_NAME,
    SUMMARY_NAME,
    BatchResult,
    Case,
    CaseOutcome,
    check_case_paths,
    done_report,
    fingerprint,
    largest_first,
    outdir_lock,
    plan_cases,
    remove_stale_temporaries,
    write_summary,
)
from atlasseg.core.runs.batch_pool import (
    _dask,
    _local_pool,
    _serial,
    _start_pool,
    _stop_pool,
    check_scheduler,
    default_workers,
)
from atlasseg.core.runs.batch_worker import _now, _one_line, load_atlas_cached
from atlasseg.core.threads import (  # noqa: F401  (THREAD_ENV, limited_thread_env: their old home)
    MAX_THREADS_PER_CORE,
    THREAD_ENV,
    available_cores,
    limited_thread_env,
)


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
    label_parts: bool = False,
    scan_options: dict | None = None,
    read_too: Sequence[str | os.PathLike] = (),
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
    read_too : other files the run reads (the ``--config``): no case output may land on them
    resume : skip cases already finished with the same configuration and inputs
    fail_fast : stop at the first failed case (the cases not run are "skipped")
    montage : write ``montage.png``
    on_outcome : called with each CaseOutcome as it arrives (progress)
    on_start : called with (cases, already done) before the first case runs
    labelmap_ext : for scans (DICOM folders, volume files), also write ``<name><ext>``, a label
        map on the scan's grid (``.seg.nrrd``, ``.nii.gz`` or ``.nrrd``)
    scan_options : SurfaceParams fields, ``series`` and ``downsample`` for the scans
    label_parts : also write ``<name>.parts/``, one STL per label present
        (:func:`atlasseg.core.runs.outputs.write_label_parts`)

    Returns
    -------
    BatchResult. KeyboardInterrupt is re-raised after the summary of what finished has
    been written.
    """
    t_start = time.perf_counter()
    started = _now()
    if scheduler is not None:
        check_scheduler(scheduler)  # before any work: Dask itself waits past its timeout
    if workers is not None:  # processes, each with its own copy of the atlas: bounded like threads
        check_number(workers, "--workers", 1, MAX_THREADS_PER_CORE * available_cores(), integer=True)
    lanes = workers or default_workers()
    early = None
    if scheduler is None and lanes > 1 and len(patients) > 1:
        early = _start_pool(atlas_path, lanes)  # starts while the inputs are checked, for `lanes`
    try:
        run = _prepare(
            atlas_path,
            patients,
            outdir,
            params,
            workers,
            dict(labelmap_ext=labelmap_ext, scan_options=scan_options, label_parts=label_parts),
            read_too,
        )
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
    return BatchResult(
        tuple(ordered),
        run.outdir / SUMMARY_NAME,
        montage_path,
        time.perf_counter() - t_start,
        n_used,
        engine,
    )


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


def _prepare(atlas_path, patients, outdir, params, workers, plan: dict | None = None, read_too=()) -> _Run:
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
    cases = plan_cases(patients, outdir, **(plan or {}))
    from atlasseg.core.runs.outputs import part_file_names

    check_case_paths(atlas_path, cases, outdir, part_file_names([atlas]), read_too)  # inputs are sacred
    try:
        outdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise AtlassegError(f"cannot create {outdir}: {exc.strerror or exc}") from None
    check_writable(outdir / SUMMARY_NAME)
    return _Run(atlas, atlas_path, atlas_fp, label_names, outdir, cases, params, params.config_hash())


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
        remote = [
            replace(
                c,
                patient=c.patient.resolve(),
                output=c.output.resolve(),
                report=c.report.resolve(),
                labelmap=c.labelmap.resolve() if c.labelmap else None,
                parts=c.parts.resolve() if c.parts else None,
            )
            for c in todo
        ]
        stream = (
            _dask(scheduler, run.atlas_path.resolve(), remote, run.params, run.atlas_fp, info)
            if todo
            else _serial(run.atlas, run.atlas_path, [], run.params, run.atlas_fp)
        )
        return f"dask {scheduler}", n_workers, stream, info
    if n_workers == 1:
        return "serial", 1, _serial(run.atlas, run.atlas_path, todo, run.params, run.atlas_fp), info
    return (
        "processes",
        n_workers,
        _local_pool(
            run.atlas,
            run.atlas_path,
            todo,
            run.params,
            run.atlas_fp,
            n_workers,
            take_pool(n_workers),
        ),
        info,
    )


def _collect(stream, outcomes: dict[str, CaseOutcome], on_outcome, fail_fast: bool) -> str:
    """Take outcomes as they arrive; return why the rest was not run ("" if all were)."""
    for outcome in stream:
        outcomes[outcome.name] = outcome
        if on_outcome is not None:
            on_outcome(outcome)
        if fail_fast and outcome.status == "failed":
            return f"not run: --fail-fast stopped the batch after {outcome.name} failed"
    return ""


def _write_montage(run: _Run, ordered: list[CaseOutcome], max_panels: int = 120) -> Path | None:
    """``montage.png``: every case's labels (the first ``max_panels``), or why it has none."""
    from atlasseg.core.runs.render import Panel, render_montage

    panels = [
        Panel(
            o.name,
            c.output if o.status != "failed" and o.report is not None else None,
            o.status if not o.error else f"{o.status}: {o.error[:60]}",
        )
        for o, c in zip(ordered, run.cases)
    ]
    if len(panels) > max_panels:
        panels = panels[:max_panels] + [Panel(f"+{len(panels) - max_panels} more cases\n(see {SUMMARY_NAME})")]
    try:
        return render_montage(panels, run.outdir / MONTAGE_NAME, panel=(260, 220), title_size=8, zoom=1.2)
    except Exception as exc:  # noqa: BLE001 - a missing OpenGL must not fail a finished cohort
        warnings.warn(f"montage not written: {_one_line(exc)}", RuntimeWarning, stacklevel=3)
        return None


def _finish(run: _Run, outcomes: dict[str, CaseOutcome], not_run_reason: str, started_utc: str) -> list[CaseOutcome]:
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

"""``atlasseg batch``: the cohort command and its terminal progress (the engine is core.batch)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from atlasseg.core.cli.common import (
    EXIT_FAILED_CASES,
    EXIT_INTERRUPTED,
    EXIT_OK,
    EXIT_VERDICT_FAILED,
    add_threads_option,
    expand_patterns,
    params_from_args,
    with_threads,
)
from atlasseg.core.runs.batch import SUMMARY_NAME, CaseOutcome, run_batch


class BatchProgress:
    """``done/failed/remaining`` and an ETA: one line per case, or a live line on a tty."""

    def __init__(self, total: int, skipped: int = 0, stream=None, enabled: bool = True) -> None:
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.total = total
        self.to_run = total - skipped
        self.ok = self.failed = 0
        self.skipped = skipped
        self.t0 = time.perf_counter()

    @property
    def remaining(self) -> int:
        return self.to_run - self.ok - self.failed

    def eta(self) -> float | None:
        finished = self.ok + self.failed
        if not finished:
            return None
        return (time.perf_counter() - self.t0) / finished * self.remaining

    def line(self, last: CaseOutcome | None = None) -> str:
        eta = self.eta()
        eta_s = "--" if eta is None else _hms(eta)
        text = (
            f"batch: {self.ok + self.skipped}/{self.total} done, {self.failed} failed, "
            f"{self.remaining} remaining, ETA {eta_s}"
        )
        if last is not None:
            text += f" | {last.name}: {last.status}" + (
                f" ({last.error})" if last.error else f" in {last.seconds:.1f} s"
            )
        return text

    def start(self) -> None:
        if self.enabled:
            extra = f", {self.skipped} already done" if self.skipped else ""
            self._write(f"batch: {self.to_run} case{'s' if self.to_run != 1 else ''} to run{extra}")

    def __call__(self, outcome: CaseOutcome) -> None:
        if outcome.status in ("ok", "flagged"):
            self.ok += 1
        elif outcome.status == "failed":
            self.failed += 1
        if self.enabled:
            self._write(self.line(outcome))

    def _write(self, text: str) -> None:
        if self.tty:
            width = 118
            self.stream.write("\r" + text[:width].ljust(width))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _hms(seconds: float) -> str:
    s = round(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def add_parser(sub) -> None:
    """Register ``atlasseg batch``."""
    from atlasseg.core.presets import PRESET_NAMES

    p = sub.add_parser(
        "batch",
        help="segment a cohort: many patients, local processes or a Dask cluster, resumable",
        description="Segment every PATIENT with ATLAS. Each gives OUTDIR/<name>.vtp and "
        "OUTDIR/<name>.report.json (as 'atlasseg segment'); OUTDIR/summary.csv has a row per case and "
        "OUTDIR/montage.png shows them all. Exit status 1 if any case failed, else 3 if any was "
        "flagged (its rigid fit failed: outputs written, labels likely wrong).",
    )
    p.add_argument("atlas", metavar="ATLAS", help="labelled atlas mesh (label array required)")
    p.add_argument(
        "patients",
        nargs="+",
        metavar="PATIENT",
        help="patient meshes, scans (DICOM folders, volume files) or glob patterns",
    )
    p.add_argument(
        "-o",
        "--outdir",
        required=True,
        metavar="OUTDIR",
        help="output directory (created if needed)",
    )
    p.add_argument("--config", metavar="P.json", help="parameters as JSON (unknown keys are errors)")
    p.add_argument("--preset", choices=PRESET_NAMES, help="start from a preset")
    p.add_argument("--no-elastic", action="store_true", help="skip the thin-plate spline")
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    p.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help="cases at once (default: number of cores): one in this process, N-1 worker processes",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run on a Dask distributed cluster, e.g. tcp://host:8786 (needs atlasseg[cluster])",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="skip cases whose outputs exist with the same config and unchanged inputs",
    )
    p.add_argument("--fail-fast", action="store_true", help="stop at the first failed case")
    p.add_argument("--no-montage", action="store_true", help="do not render montage.png")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.add_argument(
        "--labelmap-format",
        choices=(".seg.nrrd", ".nii.gz", ".nrrd"),
        help="for each scan, also write OUTDIR/<name><ext>: its label map on the scan's grid",
    )
    p.add_argument(
        "--per-label-stl",
        action="store_true",
        help="also write OUTDIR/<name>.parts/: one STL per label present on the case",
    )
    from atlasseg.core.cli.volume import add_scan_options

    add_scan_options(p)
    add_threads_option(p)
    p.set_defaults(func=with_threads(cmd_batch))


def scan_options_from_args(args) -> dict:
    """The scan options of ``batch`` as plain values (they travel to the workers)."""
    from dataclasses import asdict

    from atlasseg.core.cli.volume import check_scan_options, surface_params_from_args

    check_scan_options(args)
    opts = asdict(surface_params_from_args(args))
    opts.update(series=args.series, downsample=int(args.downsample or 1), allow_gaps=bool(args.allow_gaps))
    return opts


def cmd_batch(args) -> int:
    params = params_from_args(args)
    patients = expand_patterns(args.patients)
    progress: BatchProgress | None = None

    def on_start(total: int, skipped: int) -> None:
        nonlocal progress
        progress = BatchProgress(total, skipped, enabled=not args.quiet)
        progress.start()

    def on_outcome(outcome: CaseOutcome) -> None:
        if progress is not None:
            progress(outcome)

    try:
        result = run_batch(
            args.atlas,
            patients,
            args.outdir,
            params,
            workers=args.workers,
            scheduler=args.scheduler,
            resume=args.resume,
            fail_fast=args.fail_fast,
            montage=not args.no_montage,
            on_outcome=on_outcome,
            on_start=on_start,
            labelmap_ext=args.labelmap_format,
            read_too=[args.config] if args.config else [],
            scan_options=scan_options_from_args(args),
            label_parts=args.per_label_stl,
        )
    except KeyboardInterrupt:
        if progress is not None:
            progress.close()
        summary = Path(args.outdir) / SUMMARY_NAME
        print(
            f"atlasseg: interrupted; finished cases are kept ({summary if summary.exists() else args.outdir}); "
            "run the same command with --resume to finish",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    if progress is not None:
        progress.close()
    parts = [f"{result.count(s)} {s}" for s in ("ok", "failed", "skipped")]
    if result.count("flagged"):
        parts.insert(1, f"{result.count('flagged')} flagged")
    wrote = [str(result.summary)] + ([str(result.montage)] if result.montage else [])
    print(
        f"batch: {', '.join(parts)} in {result.seconds:.1f} s ({result.engine}, {result.workers} "
        f"worker{'s' if result.workers != 1 else ''}); wrote {', '.join(wrote)}"
    )
    for o in result.outcomes:
        if o.status == "failed":
            print(f"atlasseg: error: {o.name}: {o.error}", file=sys.stderr)
        elif o.status == "flagged":
            print(f"atlasseg: warning: {o.name}: flagged: {o.error}", file=sys.stderr)
    if not result.all_ok:
        return EXIT_FAILED_CASES
    return EXIT_VERDICT_FAILED if result.count("flagged") else EXIT_OK

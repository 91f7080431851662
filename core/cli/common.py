"""What every command shares: exit codes, one-line errors, terminal progress, options.

This is the only module that maps an exception to the one line a user reads and to an exit
status; the commands raise :class:`~atlasseg.core.errors.AtlassegError` and never print
tracebacks."""

from __future__ import annotations

import glob
import os
import sys
import time
from pathlib import Path

from atlasseg.core.errors import AtlassegError, user_message

EXIT_OK = 0
EXIT_FAILED_CASES = 1
EXIT_ERROR = 2
#: segment: the rigid verdict is failed (all outputs written); batch: a case was flagged so
EXIT_VERDICT_FAILED = 3
EXIT_INTERRUPTED = 130


def error_line(exc: BaseException) -> tuple[str, int]:
    """The one line printed for ``exc`` (without the ``atlasseg: error:`` prefix) and the
    exit status. The line is :func:`~atlasseg.core.errors.user_message`'s; unknown
    exceptions are not handled here: they are bugs."""
    text = user_message(exc)
    if text is None:
        raise TypeError(f"no user message for {type(exc).__name__}")
    return text, EXIT_INTERRUPTED if isinstance(exc, KeyboardInterrupt) else EXIT_ERROR


def failure_line(exc: BaseException, written) -> tuple[str, int]:
    """:func:`error_line` of a failed run, with what it wrote and did not write.

    Parameters
    ----------
    exc : the exception that ended the run
    written : atlasseg.core.io.written.Written
        The run's planned outputs and the files it renamed into place: the line says
        "wrote ...; not written: ..." when some were renamed, "nothing was written" when the
        run was interrupted or failed after its outputs were checked, and nothing more for a
        refusal before any work.
    """
    text, code = error_line(exc)
    if isinstance(exc, KeyboardInterrupt):
        text = "interrupted"
    done = written.describe(started=isinstance(exc, KeyboardInterrupt))
    return (f"{text}; {done}" if done else text), code


# ---------------------------------------------------------------------------------------
# progress on stderr
# ---------------------------------------------------------------------------------------
class ProgressPrinter:
    """Draws a one-line progress bar on a terminal, or one line per stage otherwise."""

    def __init__(self, stream=None, enabled: bool = True) -> None:
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._stage = None
        self._t0 = time.perf_counter()

    def __call__(self, event) -> None:
        from atlasseg.core.progress import Progress

        if not self.enabled or not isinstance(event, Progress):
            return
        if self.tty:
            width = 28
            done = int(round(width * min(max(event.fraction, 0.0), 1.0)))
            bar = "#" * done + "-" * (width - done)
            msg = event.message[:50]
            self.stream.write(f"\r{event.stage:>9} [{bar}] {event.fraction:4.0%} {msg:<50}")
            if event.fraction >= 1.0:
                self.stream.write("\n")
            self.stream.flush()
        elif event.stage != self._stage:
            self.stream.write(f"[{time.perf_counter() - self._t0:6.1f}s] {event.stage}: {event.message}\n")
            self.stream.flush()
        self._stage = event.stage

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


def check_labelled_output(path: str) -> None:
    """Refuse, before any work, an output path whose format cannot hold labels."""
    from atlasseg.core.io import LABEL_FORMATS, check_writable

    suffix = Path(path).suffix.lower()
    if suffix not in LABEL_FORMATS:
        raise AtlassegError(
            f"cannot write {path}: {suffix or '(no extension)'} cannot store labels (unknown output "
            f"format for a labelled mesh); use {', '.join(LABEL_FORMATS)}"
        )
    check_writable(path)


def expand_patterns(patterns: list[str]) -> list[str]:
    out = []
    for pat in patterns:
        hits = sorted(glob.glob(pat)) if any(c in pat for c in "*?[") else [pat]
        if not hits:
            raise AtlassegError(f"no files match {pat!r}")
        out.extend(hits)
    return out


def add_threads_option(p) -> None:
    """``--threads N``: the one thread setting (atlasseg.core.threads) for this command."""
    p.add_argument(
        "--threads",
        type=int,
        metavar="N",
        help="threads for BLAS, KD-tree searches and the spline pool (default: "
        "$ATLASSEG_THREADS or the cores; batch: per worker, default cores // workers)",
    )


def with_threads(func):
    """Wrap a command so it runs under ``--threads`` (or ATLASSEG_THREADS / the cores).

    A given ``--threads`` also goes into the environment (ATLASSEG_THREADS and the BLAS
    variables), so worker processes started by the command inherit it."""
    import functools

    @functools.wraps(func)
    def run(args):
        from atlasseg.core.threads import THREAD_ENV, limit_threads, parse_threads

        n = getattr(args, "threads", None)
        if n is not None:
            n = parse_threads(n, "--threads")
            for key in THREAD_ENV:
                os.environ[key] = str(n)
        with limit_threads(n):
            return func(args)

    return run


def params_from_args(args):
    """SegmentParams from --preset, --config, --no-elastic and --seed."""
    from dataclasses import replace

    from atlasseg.core.runs.params import SegmentParams, preset_params

    base = preset_params(args.preset) if getattr(args, "preset", None) else None
    if getattr(args, "config", None):
        params = SegmentParams.from_json(args.config, base=base)
    else:
        params = base or SegmentParams()
    if getattr(args, "no_elastic", False):
        params = replace(params, elastic_enabled=False)
    if getattr(args, "seed", None) is not None:
        params = replace(params, seed=int(args.seed))
    if getattr(args, "exclude_labels", None):
        extra = tuple(x.strip() for x in args.exclude_labels.split(",") if x.strip())
        params = replace(
            params,
            transfer=replace(params.transfer, exclude_labels=tuple(params.transfer.exclude_labels) + extra),
        )
    return params

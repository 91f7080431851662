"""The ``atlasseg`` entry point: the parser of every command, and ``main``.

Each command lives in its own module of this package with an ``add_parser(sub)`` that
registers it; :data:`COMMANDS` lists them in the order ``--help`` shows them."""

from __future__ import annotations

import argparse
import sys
import warnings

from atlasseg.core.cli import (
    batch,
    evaluate,
    info,
    landmarks,
    parts,
    render,
    segment,
    validate,
    volume,
)
from atlasseg.core.cli.common import failure_line
from atlasseg.core.errors import AtlassegError

COMMANDS = [
    info.add_parser,
    parts.add_parser,
    segment.add_parser,
    evaluate.add_parser,
    landmarks.add_parser,
    render.add_parser,
    validate.add_parser,
    batch.add_parser,
    volume.add_parser,
]


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="atlasseg",
        description="Atlas-based mesh segmentation: ICP + thin-plate spline + label transfer.",
    )
    from atlasseg.core import __version__

    ap.add_argument("--version", action="version", version=f"atlasseg {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for add in COMMANDS:
        add(sub)
    return ap


def _one_line_warnings(message, category, filename, lineno, file=None, line=None):
    print(f"atlasseg: warning: {message}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if isinstance(getattr(args, "atlas", None), str):
        from atlasseg.core.bundled import resolve_atlas

        args.atlas = str(resolve_atlas(args.atlas))  # "default": the bundled atlas
    warnings.showwarning = _one_line_warnings
    import numpy as np  # here, not at the top: building the parser (--help) needs no numerics

    np.seterr(all="ignore")
    from atlasseg.core.io.written import recording

    with recording() as written:
        try:
            return int(args.func(args) or 0)
        except (AtlassegError, KeyboardInterrupt, MemoryError, OSError) as exc:
            line, code = failure_line(exc, written)
            prefix = "atlasseg: " if isinstance(exc, KeyboardInterrupt) else "atlasseg: error: "
            print(prefix + line, file=sys.stderr)
            return code

"""The ``atlasseg`` command line: argparse on the same core functions the GUI uses.

The only place in atlasseg that prints to a terminal. Every user-caused failure is an
:class:`~atlasseg.core.errors.AtlassegError`; :func:`~atlasseg.core.cli.common.error_line`
turns it into one line on stderr (``atlasseg: error: ...``) and exit status 2.

Modules: ``main`` (parser, entry point), ``common`` (exit codes, error lines, progress,
shared options) and one module per command.
"""

from atlasseg.core.startup import configure as _configure

_configure()  # before numpy loads (see atlasseg.core.startup)

from atlasseg.core.cli.main import build_parser, main  # noqa: E402

__all__ = ["build_parser", "main"]

"""Exception types. Every error a user can cause is an :class:`AtlassegError`.

The CLI prints ``str(error)`` as one line and exits non-zero; the GUI shows it in a dialog.
:func:`user_message` is the one place that turns an exception into that line (the CLI's exit
codes sit beside it in :mod:`atlasseg.core.cli.common`; a batch case's ``error`` uses it too).
"""


class AtlassegError(Exception):
    """Base class for every user-facing error (bad input, bad config, I/O failure)."""


class MeshReadError(AtlassegError):
    """A mesh file is missing, empty, truncated, corrupt or of an unknown format."""


class MeshWriteError(AtlassegError):
    """An output could not be written (missing directory, permission, unknown format)."""


class MeshValidationError(AtlassegError, ValueError):
    """Mesh arrays are invalid: non-finite coordinates, bad indices, no faces, ..."""


class MissingLabelsError(AtlassegError):
    """An atlas has no per-vertex ``label`` array."""


class ConfigError(AtlassegError, ValueError):
    """A parameter file or value is invalid (unknown key, wrong type, out of range)."""


class RegistrationError(AtlassegError):
    """Registration could not produce a usable result (degenerate input, memory guard)."""


class Cancelled(AtlassegError):  # noqa: N818 - a state, not a fault: `except Cancelled` reads right
    """A long computation was cancelled by the user."""


def user_message(exc: BaseException) -> str | None:
    """The one readable line for an exception a user can cause, or None for a bug.

    AtlassegError: its message. KeyboardInterrupt, MemoryError and OSError: a fixed or
    file-naming line. Anything else is not the user's doing: None.
    """
    if isinstance(exc, AtlassegError):
        text = str(exc)
    elif isinstance(exc, KeyboardInterrupt):
        text = "interrupted; no partial output was written"
    elif isinstance(exc, MemoryError):
        text = "out of memory; use fewer control points or smaller meshes"
    elif isinstance(exc, OSError):
        text = f"{exc.filename or ''}: {exc.strerror or exc}".replace(": : ", ": ").lstrip(": ")
    else:
        return None
    return " ".join(text.split()) or type(exc).__name__

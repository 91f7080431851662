"""Exception types. Every error a user can cause is an :class:`AtlassegError`.

The CLI prints ``str(error)`` as one line and exits non-zero; the GUI shows it in a dialog.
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


class Cancelled(AtlassegError):
    """A long computation was cancelled by the user."""

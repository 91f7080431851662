"""File checks and atomic writes: every writer in atlasseg goes through here.

The data goes to a temporary file in the target directory, which is renamed over the
target only when complete; on any failure the target is untouched.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator

from atlasseg.core.errors import MeshReadError, MeshWriteError


def check_readable(path: Path) -> None:
    """Raise :class:`MeshReadError` unless ``path`` is a readable, non-empty file."""
    if not path.exists():
        raise MeshReadError(f"{path}: no such file")
    if path.is_dir():
        raise MeshReadError(f"{path}: is a directory, not a mesh file")
    if path.stat().st_size == 0:
        raise MeshReadError(f"{path}: file is empty")
    if not os.access(path, os.R_OK):
        raise MeshReadError(f"{path}: permission denied")


def check_writable(path: str | os.PathLike) -> Path:
    """Raise :class:`MeshWriteError` unless ``path`` can be created or replaced."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.exists():
        raise MeshWriteError(f"cannot write {path}: directory {parent} does not exist")
    if not parent.is_dir():
        raise MeshWriteError(f"cannot write {path}: {parent} is not a directory")
    if path.is_dir():
        raise MeshWriteError(f"cannot write {path}: it is a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise MeshWriteError(f"cannot write {path}: directory {parent} is not writable")
    # os.access says yes to root everywhere (read-only mounts, /proc): try for real, so a
    # long computation does not run only to fail at the end
    try:
        fd, probe = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".probe", dir=parent)
    except OSError as exc:
        raise MeshWriteError(
            f"cannot write {path}: cannot create files in {parent} ({exc.strerror or exc})"
        ) from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)
    if path.exists() and not os.access(path, os.W_OK):
        raise MeshWriteError(f"cannot write {path}: the file is read-only")
    return path


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it over ``path`` on success.

    The temporary name keeps the suffix, so extension-driven writers work. On any
    exception (including KeyboardInterrupt) the temporary file is removed and ``path`` is
    untouched.
    """
    path = check_writable(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if not tmp_path.exists() or tmp_path.stat().st_size == 0:
            raise MeshWriteError(f"cannot write {path}: the writer produced no data")
        with open(tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())
        try:
            mode = path.stat().st_mode & 0o777 if path.exists() else 0o666 & ~_umask()
            os.chmod(tmp_path, mode)
        except OSError:
            pass
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp_path.unlink()
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    try:
        with atomic_write(path) as tmp:
            tmp.write_bytes(data)
    except OSError as exc:
        raise MeshWriteError(f"cannot write {path}: {exc.strerror or exc}") from None


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))

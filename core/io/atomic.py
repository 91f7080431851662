"""File checks and atomic writes: every writer in atlasseg goes through here.

The data goes to a temporary file in the target directory (``.<name>.<pid>-<random>.tmp<suffix>``),
which is flushed to disk (``fsync``), checked (size, and the format's own read-back) and only
then renamed over the target; the directory is synced after the rename where the platform
allows it. On any failure the target is untouched and the temporary file removed. The
temporary files of killed runs are removed (:func:`remove_stale_temporaries`) the first time
this process writes into their folder.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from atlasseg.core.errors import MeshReadError, MeshWriteError
from atlasseg.core.io.written import note_renamed

#: when this process started writing (the import of this module precedes its first write):
#: a temporary file older than this is not one of ours
PROCESS_START = time.time()
#: our temporary names: ``.<target>.<pid>-<random>.tmp<suffix>`` (and the older
#: ``.<target>.<random>.tmp<suffix>``), and the write probe ``.<target>.<random>.probe``
_TEMP_NAME = re.compile(r"^\..+\.(?:(?P<pid>\d+)-)?[a-z0-9_]{8}\.(?:tmp(?:\.[^.]+)?|probe)$")
_cleaned: set[str] = set()
_cleaned_lock = threading.Lock()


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
        raise MeshWriteError(f"cannot write {path}: cannot create files in {parent} ({exc.strerror or exc})") from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)
    if path.exists() and not os.access(path, os.W_OK):
        raise MeshWriteError(f"cannot write {path}: the file is read-only")
    return path


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, but not ours (EPERM)
        return True
    return True


def remove_stale_temporaries(folder: str | os.PathLike[str]) -> list[Path]:
    """Delete the temporary files that killed atlasseg runs left in ``folder``.

    Only files whose name matches our own temporary pattern (see the module docstring),
    last modified before this process started, and whose writer (the pid in the name, when
    there is one) no longer runs, are removed; nothing else is touched.

    Returns
    -------
    list of Path
        The files removed.
    """
    gone: list[Path] = []
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return gone
    for entry in entries:
        m = _TEMP_NAME.match(entry.name)
        if m is None:
            continue
        try:
            if not entry.is_file(follow_symlinks=False) or entry.stat().st_mtime >= PROCESS_START:
                continue
        except OSError:
            continue
        if m.group("pid") and _pid_alive(int(m.group("pid"))):
            continue
        with contextlib.suppress(OSError):
            os.unlink(entry.path)
            gone.append(Path(entry.path))
    return gone


def _clean_once(folder: Path) -> None:
    key = os.path.abspath(folder)
    with _cleaned_lock:
        if key in _cleaned:
            return
        _cleaned.add(key)
    remove_stale_temporaries(folder)


def _fsync_path(path: Path, *, directory: bool = False) -> None:
    """``fsync`` a file (errors raise) or a directory (where the platform allows it)."""
    if directory:
        try:
            fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        except OSError:
            return
        try:
            os.fsync(fd)
        except OSError:  # some file systems cannot sync a directory: the rename still stands
            pass
        finally:
            os.close(fd)
        return
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, *, check: Callable[[Path], None] | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it over ``path`` on success.

    The temporary name keeps the suffix, so extension-driven writers work. Before the rename
    the file is synced to disk and checked: not empty, and ``check(tmp)`` (a read-back of
    the format's header or size, raising on an incomplete file) when given. On any
    exception (including KeyboardInterrupt) the temporary file is removed and ``path`` is
    untouched.
    """
    path = check_writable(path)
    _clean_once(path.parent)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.{os.getpid()}-", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if not tmp_path.exists() or tmp_path.stat().st_size == 0:
            raise MeshWriteError(f"cannot write {path}: the writer produced no data")
        _fsync_path(tmp_path)
        if check is not None:
            check(tmp_path)
        try:
            mode = path.stat().st_mode & 0o777 if path.exists() else 0o666 & ~_umask()
            os.chmod(tmp_path, mode)
        except OSError:
            pass
        os.replace(tmp_path, path)
        note_renamed(path)  # what a failed run's message names as written
    except BaseException:
        with contextlib.suppress(OSError):
            tmp_path.unlink()
        raise
    _fsync_path(path.parent, directory=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _write_all(tmp: Path, data: bytes) -> None:
    """Write every byte of ``data`` to ``tmp`` with ``os.write`` (a short write is retried,
    a write of nothing is a full disk) and check the file's size."""
    view = memoryview(data)
    fd = os.open(tmp, os.O_WRONLY | os.O_TRUNC | getattr(os, "O_BINARY", 0))
    try:
        done = 0
        while done < len(view):
            n = os.write(fd, view[done : done + (1 << 24)])
            if n <= 0:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            done += n
        os.fsync(fd)
        size = os.fstat(fd).st_size
    finally:
        os.close(fd)
    if size != len(data):
        raise MeshWriteError(f"wrote only {size} of {len(data)} bytes")


def write_bytes_atomic(path: str | os.PathLike, data: bytes, *, check: Callable[[Path], None] | None = None) -> None:
    """Write ``data`` to ``path`` atomically: every byte, synced, its size checked, then
    ``check(tmp)`` (see :func:`atomic_write`) before the rename."""
    try:
        with atomic_write(path, check=check) as tmp:
            _write_all(tmp, data)
    except MeshWriteError as exc:
        msg = str(exc)
        raise MeshWriteError(msg if str(path) in msg else f"cannot write {path}: {msg}") from None
    except OSError as exc:
        raise MeshWriteError(f"cannot write {path}: {exc.strerror or exc}") from None


def write_text_atomic(path: str | os.PathLike, text: str, *, check: Callable[[Path], None] | None = None) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically, as :func:`write_bytes_atomic`."""
    write_bytes_atomic(path, text.encode("utf-8"), check=check)

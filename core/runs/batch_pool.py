"""The lanes of a cohort run with several workers: the local pool (one lane on a thread of
this process, the others in spawned worker processes) and a Dask cluster. Each is a stream
of :class:`~atlasseg.core.runs.batch_cases.CaseOutcome` as cases finish; closing it stops
the rest.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

from atlasseg.core.errors import AtlassegError
from atlasseg.core.runs.batch_cases import Case, CaseOutcome, largest_first
from atlasseg.core.runs.batch_worker import _one_line, load_atlas_cached, run_case
from atlasseg.core.threads import limited_thread_env

_WORKER: dict[str, Any] = {}
#: seconds to connect to a Dask scheduler and hear its handshake
SCHEDULER_TIMEOUT_S = 10.0
_NO_DASK = "--scheduler needs Dask distributed, which is not installed: pip install 'atlasseg[cluster]'"
#: the address schemes of Dask's communication backends
SCHEDULER_SCHEMES = ("tcp", "tls", "inproc", "ws", "wss", "ucx")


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
    import atlasseg.core.landmarks
    import atlasseg.core.runs.pipeline  # noqa: F401


def _warm_up() -> None:
    """A no-op task: submitted first, it makes the pool start its worker at once."""


def _start_pool(atlas_path, workers: int) -> ProcessPoolExecutor:
    """The ``workers - 1`` spawned workers of a ``workers``-lane local run, started now (their
    interpreter, imports and atlas load overlap this process's preparation)."""
    import multiprocessing as mp

    # spawn, not fork: this process's BLAS has its thread pool already (and it may have
    # other threads); not forkserver: its workers would outlive a SIGKILLed batch
    pool = ProcessPoolExecutor(
        max_workers=workers - 1,
        mp_context=mp.get_context("spawn"),
        initializer=_init_worker,
        initargs=(str(atlas_path), os.getpid()),
    )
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


def _serial(atlas, atlas_path, cases, params, atlas_fp) -> Iterator[CaseOutcome]:
    for case in cases:
        yield run_case(atlas, atlas_path, case, params, atlas_fp)


def _local_pool(
    atlas, atlas_path, cases, params, atlas_fp, workers, pool: ProcessPoolExecutor | None = None
) -> Iterator[CaseOutcome]:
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
                    fut = (
                        here.submit(run_case, atlas, atlas_path, case, params, atlas_fp, cancel=cancel)
                        if executor is here
                        else pool.submit(_pool_task, str(atlas_path), case, params, atlas_fp)
                    )
                except Exception as exc:  # noqa: BLE001 - the pool broke (a worker died): this case fails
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
                    except Exception as exc:  # noqa: BLE001 - a worker died (BrokenProcessPool) or similar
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


def check_scheduler(address: str, timeout: float | None = None) -> None:
    """Refuse, before any work, a Dask scheduler address that cannot be one: an unknown
    scheme, or (for ``tcp://``) a host that refuses the connection or does not send the
    handshake a Dask server sends first within ``timeout`` seconds (default
    :data:`SCHEDULER_TIMEOUT_S`). One line each; Dask itself would wait past its timeout."""
    import importlib.util
    import socket

    if sys.modules.get("distributed", True) is None or importlib.util.find_spec("distributed") is None:
        raise AtlassegError(_NO_DASK)
    timeout = SCHEDULER_TIMEOUT_S if timeout is None else timeout
    scheme, sep, loc = address.rpartition("://")
    scheme = scheme if sep else "tcp"
    if scheme not in SCHEDULER_SCHEMES:
        raise AtlassegError(
            f"--scheduler {address}: unknown address scheme {scheme!r}; use "
            f"{', '.join(s + '://HOST:PORT' for s in SCHEDULER_SCHEMES)}"
        )
    if scheme != "tcp":
        return
    host, colon, port = loc.rpartition(":")
    if not colon or not port.isdigit() or not 0 < int(port) < 65536:
        host, port = loc, "8786"
    host = host.strip("[]")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout) as sock:
            sock.settimeout(timeout)
            first = sock.recv(1)
    except TimeoutError:
        raise AtlassegError(
            f"--scheduler {address}: no answer within {timeout:g} s (is a Dask scheduler listening there?)"
        ) from None
    except OSError as exc:
        raise AtlassegError(f"cannot connect to the Dask scheduler at {address}: {exc.strerror or exc}") from None
    if not first:
        raise AtlassegError(f"--scheduler {address}: the connection was closed without a Dask handshake")


def _discard(client) -> None:
    """Close a Client whose start failed, and keep its ``__del__`` from closing it again
    (which waits 20 s and prints a traceback at exit)."""
    with contextlib.suppress(BaseException):
        client.close(timeout=2)
    with contextlib.suppress(AttributeError):
        client._Client__loop = None  # Client.__del__ closes only a client with a loop


def _dask(address, atlas_path, cases, params, atlas_fp, info: dict) -> Iterator[CaseOutcome]:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise AtlassegError(_NO_DASK) from None
    client = Client.__new__(Client)
    try:
        Client.__init__(client, address, timeout=f"{SCHEDULER_TIMEOUT_S:g}s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        _discard(client)
        raise AtlassegError(f"cannot connect to the Dask scheduler at {address}: {_one_line(exc)}") from None
    except BaseException:
        _discard(client)
        raise
    futures = {}
    try:
        with contextlib.suppress(Exception):
            info["workers"] = len(client.scheduler_info().get("workers", {}))
        stamp = f"{os.getpid()}-{time.time_ns()}"
        for case in cases:
            fut = client.submit(
                dask_task,
                str(atlas_path),
                case,
                params,
                atlas_fp,
                key=f"atlasseg-{case.name}-{stamp}",
                pure=False,
            )
            futures[fut] = case
        for fut in as_completed(list(futures), loop=client.loop):
            case = futures.pop(fut)
            try:
                outcome = fut.result()
            except Exception as exc:  # noqa: BLE001 - KilledWorker, lost connection
                outcome = CaseOutcome(case.name, "failed", f"dask task failed: {_one_line(exc)}")
            yield outcome
    finally:
        if futures:  # stopped early: drop what has not run
            with contextlib.suppress(Exception):
                client.cancel(list(futures))
        with contextlib.suppress(Exception):
            client.close()

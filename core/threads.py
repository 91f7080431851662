"""One thread setting for every parallel part of a run: BLAS, KD-tree queries, the TPS pool.

The number comes from, in order: the innermost :func:`limit_threads` block (the CLI's
``--threads N`` opens one around the command), the environment variable
``ATLASSEG_THREADS``, and the cores this process may use. It caps together:

* the BLAS/LAPACK/OpenMP pools of numpy and scipy (through threadpoolctl, inside
  :func:`limit_threads`; batch workers also get it in their environment at start-up);
* the ``workers`` argument of every ``cKDTree.query`` (:func:`kdtree_workers`);
* the thread pool that evaluates thin-plate splines in blocks (:func:`pool`);
* VTK's SMP algorithms (cell locators, flying edges) through :func:`vtk_smp`.

Batch workers run with ``cores // workers`` threads each.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

from atlasseg.core.errors import ConfigError

ENV = "ATLASSEG_THREADS"
#: the variables a worker process's thread pools read at start-up (BLAS/OpenMP and ours)
THREAD_ENV = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "BLIS_NUM_THREADS",
    ENV,
)
#: KD-tree queries with fewer points than this run on the calling thread: starting worker
#: threads costs more than the search (near-surface queries on a 137k-vertex tree, 2 cores:
#: 2,000 points take 2.7 ms on 1 thread and 2.6 on 2; 4,000 take 5.2 and 3.2; 8,000 8.0 and 5.2)
MIN_PARALLEL_QUERIES = 3_000

_LOCK = threading.Lock()

#: the niceness of a background computation's thread (the GUI's worker, see
#: :func:`lower_thread_priority`): the window's own threads come first when they need a core
BACKGROUND_NICE = 10


def lower_thread_priority(nice: int = BACKGROUND_NICE) -> bool:
    """Lower the CPU priority of the calling thread only (and of the threads it starts from
    now on) to niceness ``nice``; True when done.

    On Linux a thread has its own niceness (``setpriority`` on its thread id). A GUI that runs
    a long computation on a worker thread calls this there: the event loop and the
    software-GL render threads then get a core when they need one, and the computation gets
    the rest. Elsewhere (no per-thread niceness) nothing changes and False is returned.
    """
    if not sys.platform.startswith("linux"):
        return False
    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid, max(os.getpriority(os.PRIO_PROCESS, tid), int(nice)))
    except OSError:
        return False
    return True


_STACK: list[int] = []
_POOLS: dict[int, ThreadPoolExecutor] = {}


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity), at least 1."""
    with contextlib.suppress(AttributeError, OSError):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


#: the most threads per core a thread setting may ask for (more only thrashes: 10,000
#: threads ran for minutes)
MAX_THREADS_PER_CORE = 4


def parse_threads(value, what: str = ENV) -> int:
    """``value`` as a thread count from 1 to :data:`MAX_THREADS_PER_CORE` x the cores, or a
    ConfigError naming ``what``."""
    most = MAX_THREADS_PER_CORE * available_cores()
    rule = f"a whole number of threads >= 1 and <= {most} ({MAX_THREADS_PER_CORE} x {available_cores()} cores)"
    try:
        n = int(str(value).strip())
    except ValueError:
        raise ConfigError(f"{what} must be {rule}, got {value!r}") from None
    if not 1 <= n <= most:
        raise ConfigError(f"{what} must be {rule}, got {value!r}")
    return n


def n_threads() -> int:
    """The thread count in force (innermost :func:`limit_threads`, ``ATLASSEG_THREADS``,
    else the available cores)."""
    if _STACK:
        return _STACK[-1]
    env = os.environ.get(ENV)
    if env not in (None, ""):
        return parse_threads(env)
    return available_cores()


def kdtree_workers(n_queries: int | None = None) -> int:
    """``workers`` for ``cKDTree.query`` of ``n_queries`` points: the thread count, or 1
    for small queries (below :data:`MIN_PARALLEL_QUERIES`)."""
    if n_queries is not None and n_queries < MIN_PARALLEL_QUERIES:
        return 1
    return n_threads()


def pool() -> ThreadPoolExecutor:
    """The shared thread pool with :func:`n_threads` workers (created on first use)."""
    n = n_threads()
    with _LOCK:
        ex = _POOLS.get(n)
        if ex is None:
            ex = _POOLS[n] = ThreadPoolExecutor(max_workers=n, thread_name_prefix="atlasseg")
        return ex


_VTK_SMP: list[int] = []


def vtk_smp() -> None:
    """Run VTK's SMP algorithms (the static cell locator's build, flying edges) on
    :func:`n_threads` threads: the STDThread backend, where the VTK wheels default to
    Sequential (one thread). Call it before such an algorithm; cheap when nothing changed.
    On a 650k-vertex surface the cell locator's build went 0.31 -> 0.25 s on 2 cores.

    Only the main thread changes VTK's setting (the pipeline calls it before it starts the
    landmark thread; the batch process for the cases of its own lane); called from another
    thread it does nothing, so a GUI's worker never changes it under the render thread."""
    n = n_threads()
    if _VTK_SMP == [n] or threading.current_thread() is not threading.main_thread():
        return
    from vtkmodules.vtkCommonCore import vtkSMPTools

    with _LOCK:
        if vtkSMPTools.GetBackend() != "STDThread":
            vtkSMPTools.SetBackend("STDThread")
        vtkSMPTools.Initialize(n)
        _VTK_SMP[:] = [n]


_CONTROLLER = None


@contextlib.contextmanager
def serial_blas() -> Iterator[None]:
    """Run the block with one BLAS/LAPACK thread (about 10 us to enter).

    For memory-bound LAPACK calls (triangular solves with a few right-hand sides) and
    factorisations of a few thousand unknowns: on 2 busy cores a second BLAS thread
    makes them 2-5x slower, never faster. Callers parallelise over blocks instead.
    """
    global _CONTROLLER
    if _CONTROLLER is None:
        from threadpoolctl import ThreadpoolController

        _CONTROLLER = ThreadpoolController()  # after numpy/scipy loaded their BLAS
    with _CONTROLLER.limit(limits=1, user_api="blas"):
        yield


@contextlib.contextmanager
def limit_threads(n: int | None) -> Iterator[int]:
    """Run the block with ``n`` threads everywhere (BLAS too); ``None`` = the current setting.

    Yields the thread count in force. Blocks nest; the outer setting comes back on exit.
    """
    count = n_threads() if n is None else parse_threads(n, "threads")
    from threadpoolctl import threadpool_limits

    with _LOCK:
        _STACK.append(count)
    try:
        with threadpool_limits(limits=count):
            yield count
    finally:
        with _LOCK:
            _STACK.pop()


@contextlib.contextmanager
def limited_thread_env(threads: int) -> Iterator[None]:
    """Set the :data:`THREAD_ENV` variables (unless the user set them) while workers start.

    Spawned workers import numpy before any initializer runs, so the limit has to be in
    the environment they are started with.
    """
    saved = {k: os.environ.get(k) for k in THREAD_ENV}
    for k in THREAD_ENV:
        os.environ.setdefault(k, str(threads))
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v

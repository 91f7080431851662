"""The spline kernel ``U`` and its blocked evaluation, the hot path of the elastic stage.

``U(r) = r`` (``kernel="r"``) or ``U(r) = r**2 log r`` (``kernel="r2logr"``) between
``n`` points and ``k`` control points is an (n, k) matrix that never exists whole: it is
made in row blocks that stay in the L2 cache (:func:`kernel_blocks`), each consumed at
once (a small GEMM with the spline's weights, :func:`kernel_sum`).

Performance notes: the blocks run on the shared thread pool of
:mod:`atlasseg.core.threads` with reused per-thread buffers. numpy's threaded BLAS is kept
out of the hot paths: a second OpenBLAS thread pool competing with scipy's LAPACK threads
slows the solves and evaluations by an order of magnitude on 2 cores, so the blocks run
under :func:`atlasseg.core.threads.serial_blas`. Within a registration round the atlas
samples are warped by one GEMM with the round's stored float32 kernel matrix
(:class:`FixedPointWarp`), and the final warp of every atlas vertex uses float32 kernel
values from float64 distances (``kernel="r"``; ~1e-6 of the mesh size off the float64
evaluation).
"""

from __future__ import annotations

import threading

import numpy as np

from atlasseg.core.errors import RegistrationError
from atlasseg.core.threads import n_threads, pool, serial_blas


def kernel_inplace(r2: np.ndarray, kernel: str) -> np.ndarray:
    """Turn squared distances ``r2`` (any shape, float32 or float64, >= 0) into ``U(r)`` in
    place (``U = r`` for ``kernel="r"``, ``r**2 log r`` for ``"r2logr"``); returns ``r2``."""
    if kernel == "r":  # r2 >= 0 (clamped by the callers that need it)
        np.sqrt(r2, out=r2)
    else:
        # r^2 log r = 0.5 * r2 * log(r2), 0 at r = 0
        lg = np.log(np.maximum(r2, np.finfo(r2.dtype).tiny))
        r2 *= lg
        r2 *= 0.5
    return r2


def sq_dists(
    x: np.ndarray, c_t: np.ndarray, out: np.ndarray | None = None, tmp: np.ndarray | None = None
) -> np.ndarray:
    """(len(x), k) squared distances from differences (no GEMM: exact near 0, and skinny
    GEMMs thread badly in OpenBLAS); ``c_t`` is the (3, k) transposed control set.
    ``out``/``tmp`` are optional (n, k) buffers, reused to avoid page-faulting new memory."""
    n, k = len(x), c_t.shape[1]
    d = np.empty((n, k)) if out is None else out
    t = np.empty((n, k)) if tmp is None else tmp
    np.subtract(x[:, 0, None], c_t[0][None, :], out=d)
    np.multiply(d, d, out=d)
    for a in (1, 2):
        np.subtract(x[:, a, None], c_t[a][None, :], out=t)
        np.multiply(t, t, out=t)
        np.add(d, t, out=d)
    return d


# Kernel blocks of this many entries (1.6 MB of float64 squared distances per block: in L2).
# The whole evaluation runs under serial_blas, so numpy never wakes its BLAS thread pool
# (which fights scipy's LAPACK threads on 2 cores) and we parallelise over blocks instead;
# smaller blocks (40k) left the numpy call overhead, under the GIL, as the bottleneck
# (60k points x 2000 controls: 0.15 s on 1 or 2 threads; 100k entries: 0.12 s on 2).
_BLOCK_ENTRIES = 100_000
_LOCAL = threading.local()


def scratch_buffer(size: int, dtype=np.float64, key: str | None = None) -> np.ndarray:
    """A flat scratch array of at least ``size`` elements, this thread's, reused between
    calls under ``key`` (default: one per dtype); its content is overwritten, so the caller
    must be done with it before the next call under the same key."""
    name = key or ("buf" if dtype == np.float64 else "buf32")
    buf = getattr(_LOCAL, name, None)
    if buf is None or buf.size < size:
        buf = np.empty(size, dtype=dtype)
        setattr(_LOCAL, name, buf)
    return buf


def kernel_blocks(x: np.ndarray, c: np.ndarray, kernel: str, chunk_size: int, consume, single: bool = False) -> None:
    """Call ``consume(start, U)`` for row blocks of the (n, k) matrix ``U(|x - c_j|)``.

    Squared distances come from one small GEMM per block,
    ``[x, |x|^2, 1] @ [-2 c, 1, |c|^2]^T`` (clamped at 0; absolute error ~1e-16 |x|^2, so
    ~1e-6 of the mesh size in ``r`` at a control point itself), then ``U`` in place.
    Blocks have at most ``chunk_size`` rows and about ``_BLOCK_ENTRIES`` entries, with BLAS
    on one thread; a small thread pool runs them in parallel, each thread reusing one buffer (so
    ``consume`` must not keep ``U``). ``single``: ``U`` in float32 from the float64
    squared distances (no cancellation), about half the time; ~1e-6 relative. Only for
    ``kernel="r"``: the large ``r**2 log r`` terms cancel against the affine part, so that
    kernel is always evaluated in float64.
    """
    single = single and kernel == "r"
    n, k = len(x), len(c)
    rows = max(1, min(int(chunk_size), _BLOCK_ENTRIES // max(k, 1)))
    c_aug = np.empty((5, k))
    c_aug[:3] = -2.0 * c.T
    c_aug[3] = 1.0
    c_aug[4] = np.einsum("ij,ij->i", c, c)
    x_aug = np.empty((n, 5))
    x_aug[:, :3] = x
    x_aug[:, 3] = np.einsum("ij,ij->i", x, x)
    x_aug[:, 4] = 1.0

    def block(start: int) -> None:
        xb = x_aug[start : start + rows]
        m = len(xb)
        d = scratch_buffer(rows * k)[: m * k].reshape(m, k)
        np.matmul(xb, c_aug, out=d)
        np.maximum(d, 0.0, out=d)
        if single:
            d32 = scratch_buffer(rows * k, np.float32)[: m * k].reshape(m, k)
            d32[...] = d
            d = d32
        consume(start, kernel_inplace(d, kernel))

    def run(group: range) -> None:
        for st in group:
            block(st)

    starts = range(0, n, rows)
    workers = n_threads()
    with serial_blas():  # process-wide: the pool's threads run their GEMMs single-threaded too
        if n <= 8 * rows or workers == 1:
            run(starts)
        else:
            per = max(1, len(starts) // (8 * workers))
            groups = [starts[i : i + per] for i in range(0, len(starts), per)]
            list(pool().map(run, groups))  # list(): a block's error is raised here


def kernel_sum(
    x: np.ndarray,
    c: np.ndarray,
    weights: np.ndarray,
    kernel: str,
    chunk_size: int,
    single: bool = False,
) -> np.ndarray:
    """``sum_i weights[i] U(|x - c_i|)`` for every row of ``x`` (both centred), in blocks
    (:func:`kernel_blocks`, then a second small GEMM with the weights per block; float32
    kernel values and weights when ``single``)."""
    single = single and kernel == "r"
    w = np.ascontiguousarray(weights, dtype=np.float32 if single else np.float64)
    out = np.empty((len(x), w.shape[1]), dtype=w.dtype)

    def consume(start: int, u: np.ndarray) -> None:
        np.matmul(u, w, out=out[start : start + len(u)])

    kernel_blocks(x, c, kernel, chunk_size, consume, single)
    return out


class FixedPointWarp:
    """Splines on one control set evaluated at fixed points through a stored kernel matrix.

    The registration warps the same atlas samples with a new spline on the same control
    points at every iteration of a round, so ``U(|x_i - c_j|)`` (n, k) is computed once
    (float32 for ``kernel="r"``: 4 n k bytes; float64 for ``r2logr``) and each evaluation
    is one GEMM. Float32 kernel values and sums are ~1e-6 of the mesh size off the exact
    spline: enough for matching.

    Parameters
    ----------
    points : (n, 3) float64
        The fixed points every spline is evaluated at.
    control : (k, 3) float64
        The control points of every spline passed to :meth:`__call__`.
    kernel : {"r", "r2logr"}
    chunk_size : int
        Upper bound on the rows of one block while the matrix is filled.
    """

    def __init__(self, points: np.ndarray, control: np.ndarray, kernel: str, chunk_size: int):
        self.points, self.control = points, control
        self.centre = control.mean(axis=0)
        dtype = np.float32 if kernel == "r" else np.float64  # as in kernel_blocks
        self.u = np.empty((len(points), len(control)), dtype=dtype)

        def consume(start: int, u: np.ndarray) -> None:
            self.u[start : start + len(u)] = u

        kernel_blocks(points - self.centre, control - self.centre, kernel, chunk_size, consume, single=True)

    def __call__(self, spline) -> np.ndarray:
        """(n, 3) ``spline`` (a :class:`atlasseg.core.registration.elastic.tps.ThinPlateSpline`
        on this set's control points) at the points."""
        if spline.control.shape != self.control.shape:
            raise RegistrationError("spline control points differ from the stored kernel's")
        out = np.einsum("ij,jk->ik", self.points, spline.affine[:3]) + spline.affine[3]
        w = spline.weights.astype(self.u.dtype)
        part = np.empty((len(self.u), w.shape[1]), dtype=self.u.dtype)
        # memory-bound (the (n, k) matrix is read once per call): row blocks on the thread
        # pool, BLAS single-threaded in each; bit-identical to one GEMM. 9000 x 2000 float32
        # on 2 cores: 8.2 -> 4.6 ms.
        workers = n_threads()
        rows = -(-len(self.u) // workers)
        with serial_blas():
            if workers == 1 or self.u.size < 4_000_000:
                np.matmul(self.u, w, out=part)
            else:
                list(
                    pool().map(
                        lambda st: np.matmul(self.u[st : st + rows], w, out=part[st : st + rows]),
                        range(0, len(self.u), rows),
                    )
                )
        out += part
        return out

"""Thin-plate spline (TPS) elastic registration: Bookstein's spline with Rohr's smoothing.

The elastic stage warps the rigidly aligned atlas onto the patient. It fits one
thin-plate spline on a few thousand well-spread *control points* and evaluates the
continuous warp on every vertex in chunks, so memory stays bounded however many vertices
the meshes have (a dense TPS on every vertex needs an N x N system: 800 MB at 10k points).

Model
-----
A spline maps a point ``x`` (3,) to::

    f(x) = [x, 1] @ affine + sum_i weights[i] * U(|x - control[i]|)

with ``U(r) = r`` (``kernel="r"``, the biharmonic Green's function in 3-D, the default)
or ``U(r) = r**2 log r`` (``kernel="r2logr"``, the 2-D kernel the paper uses). The
weights satisfy ``sum_i weights[i] = 0`` and ``sum_i weights[i] * control[i] = 0``, so the
spline is affine at infinity.

Smoothing (Rohr's approximating TPS)
------------------------------------
With smoothing the spline minimises ::

    (1/k) * sum_i w_i * |f(c_i) - d_i|**2 / s**2   +   smoothing * J(f)

where ``c_i``/``d_i`` are the k source/destination control points, ``w_i`` optional
per-point weights (default 1), ``s`` the RMS radius of the source control points about
their centroid and ``J`` the bending energy of the spline in coordinates normalised by
``s`` (the kernel's native semi-norm). So ``smoothing`` is a **dimensionless stiffness**:
invariant to the units, the position and the size of the mesh and (approximately) to the
number of control points. ``0`` interpolates exactly; ``1e-4`` (the registration default)
follows skull-scale shape differences without folding; ``1e-2`` keeps only broad bends;
``1e2`` and above leave only the affine part (the best affine fit). In the solver
(coordinates divided by ``s``) the linear system is ``[[Phi + lam * diag(1/w), P], [P.T, 0]]`` with
``lam = smoothing * k``; :attr:`ThinPlateSpline.smoothing` stores that ``lam``.

Sign convention: the energy-minimising system needs a conditionally *positive* definite
kernel ``Phi``. ``r**2 log r`` is one, ``r`` is conditionally *negative* definite, so the
solver uses ``Phi = -r`` (as scipy's ``RBFInterpolator(kernel="linear")`` does) and
flips the sign of the weights back, so that the stored ``weights`` are for ``U(r) = r``.
(Adding ``+lam * I`` to a matrix of ``+r`` would *reward* bending.)

Registration
------------
:func:`iter_register_elastic` runs ``rounds`` coarse-to-fine rounds with decreasing
smoothing (each 10x smaller, ending at ``params.smoothing``: 1e-2, 1e-3, 1e-4 by default)
and an increasing number of control points (a quarter, a half, then all of them: the
farthest-point samples are nested). Each round makes several correspondence iterations
(``iterations`` in the last round, 4 more per coarser round: 12, 8, 4). Every iteration
fits one spline from the *original* control points to ``current position + residual``
(TPS-RPM style annealing), so the result is a single spline whose bending is controlled by
the final smoothing, and warping all vertices costs one pass. The control set of a round
is fixed at its first iteration, so its system is factorised once (:class:`TPSSystem`)
and later iterations only re-solve. Correspondences are symmetric:

* forward: each warped control point -> its closest patient vertex;
* reverse: patient samples -> closest warped atlas sample, whose displacement is assigned
  to the control point that owns that atlas sample (nearest control point on the atlas),
  averaged per control point. A control point with both gets their mean and double weight.

Point-to-plane fit (when faces are given). Closest-point pairs carry little information
along the surface: on the smooth vault the closest patient vertex lies just below the
control point, so fitting the spline to the matched *points* pins every control point to its
current along-surface position, and that error (the 95th-percentile vertex error of ~6 mm
on the synthetic validation) only relaxes by a small step per iteration. So each matched
pair is instead a 3x3 data metric ``A = eps I + (1 - eps) n n^T`` (``n`` the patient normal
at the forward match, the atlas normal of the control point for the reverse one, ``eps =
tangential_weight``): the distance to the tangent plane counts in full and the along-surface
offset only with weight ``eps``. The spline minimising ``sum_i (f(c_i) - y_i)^T A_i
(f(c_i) - y_i) + bending`` couples the three coordinates (a 3k x 3k system), so it is found
by a few preconditioned conjugate-gradient steps (``solver_iterations``) whose
preconditioner is the round's factorised isotropic system (each step one O(k^2)
re-solve, :meth:`TPSSystem.fitted_displacement`), warm-started from the previous iteration.
The along-surface displacement is then set by the bending energy: it follows the parts with
shape features (face, orbits, skull base) instead of sticking where the rigid stage left
it. ``solver_iterations=0`` gives the plain point-to-point update. The patient's vertex
normals are first averaged twice over their one-ring neighbourhood (noise tilts them).

Both are trimmed (beyond the ``trim_fraction`` quantile of all pair distances, beyond a
robust cutoff ``median + 4 * 1.4826 * MAD``, beyond ``max_distance``) and, when faces are
given, pairs whose vertex normals disagree (> 90 deg) are rejected, which stops the inner
and outer tables of thin bones snapping onto each other (a patient whose normals all point
inward is detected and handled). Control points without any correspondence at the start
of a round are left out of its fit: the spline extrapolates smoothly there, so atlas parts
missing from the patient (a mandible, a cropped vault) follow their neighbours instead of
being dragged onto the wrong surface; ones that lose their correspondence later in the
round hold their current position.

Performance notes: the warp is evaluated in small blocks (two single-threaded GEMMs each)
on a small thread pool with reused buffers. numpy's threaded BLAS is kept out of the hot
paths: a second OpenBLAS thread pool competing with scipy's LAPACK threads slows the solves
and evaluations by an order of magnitude on 2 cores.
"""

from __future__ import annotations

import math
import os
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Generator

import numpy as np
import scipy.linalg
from scipy.spatial import cKDTree

from atlasseg.core.errors import RegistrationError
from atlasseg.core.progress import Progress, run_to_end

KERNELS = ("r", "r2logr")
_BYTES = 8
_MIN_CONTROL = 8


# ---------------------------------------------------------------------------------------
# parameters and records
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ElasticParams:
    """Options of the elastic stage.

    Attributes
    ----------
    kernel : {"r", "r2logr"}
        Radial basis ``U``: ``"r"`` (3-D biharmonic, default) or ``"r2logr"`` (the paper's).
    n_control : int
        Control points, by farthest-point sampling on the (rigidly aligned) source.
    smoothing : float
        Final dimensionless stiffness of Rohr's approximating spline (see the module
        docstring): 0 interpolates, ~1e2 and above is affine only. Earlier rounds use
        ``smoothing * 10**(rounds - 1 - r)``.
    rounds : int
        Coarse-to-fine rounds.
    iterations : int
        Correspondence updates (each a re-solve) in the last round; earlier, cheaper
        rounds do 4 more per round (3 rounds, 4 iterations: 12, 8, 4).
    symmetric : bool
        Use patient -> atlas correspondences as well as atlas -> patient.
    trim_fraction : float in (0, 1]
        Keep at most this fraction of the correspondences (the closest).
    max_distance : float or None
        Drop correspondences longer than this (target units); None = robust automatic.
    chunk_size : int
        Upper bound on the rows per kernel-evaluation block (blocks are kept smaller still,
        ~40k kernel entries, so BLAS stays single-threaded; see the performance notes).
    memory_limit_mb : float
        Budget for the linear system plus one evaluation chunk; ``n_control`` is reduced
        (with a message) to fit, or :class:`RegistrationError` is raised.
    seed : int
        Seeds the sampling; results are deterministic for a given seed.
    tangential_weight : float in [0, 1]
        Weight of the along-surface part of each correspondence relative to the part
        along the surface normal (point-to-plane matching; module docstring). ``1`` is
        plain point-to-point matching. Needs the faces of both meshes (normals).
    solver_iterations : int >= 0
        Conjugate-gradient steps per correspondence update for the point-to-plane fit
        (each one O(k^2) re-solve of the factorised system). ``0`` turns point-to-plane
        off: each update is one isotropic fit to the matched points (the original scheme).
    """

    kernel: str = "r"
    n_control: int = 2000
    smoothing: float = 1e-4
    rounds: int = 3
    iterations: int = 4
    symmetric: bool = True
    trim_fraction: float = 0.9
    max_distance: float | None = None
    chunk_size: int = 20000
    memory_limit_mb: float = 1500.0
    seed: int = 0
    tangential_weight: float = 0.01
    solver_iterations: int = 10

    def __post_init__(self) -> None:
        if self.kernel not in KERNELS:
            raise RegistrationError(f"elastic kernel must be one of {KERNELS}, got {self.kernel!r}")
        if int(self.n_control) < _MIN_CONTROL:
            raise RegistrationError(
                f"elastic n_control must be >= {_MIN_CONTROL}, got {self.n_control}"
            )
        if not (math.isfinite(self.smoothing) and self.smoothing >= 0):
            raise RegistrationError(f"elastic smoothing must be >= 0, got {self.smoothing}")
        if int(self.iterations) < 1:
            raise RegistrationError(f"elastic iterations must be >= 1, got {self.iterations}")
        if int(self.rounds) < 1:
            raise RegistrationError(f"elastic rounds must be >= 1, got {self.rounds}")
        if not (0.0 < self.trim_fraction <= 1.0):
            raise RegistrationError(
                f"elastic trim_fraction must be in (0, 1], got {self.trim_fraction}"
            )
        if self.max_distance is not None and not self.max_distance > 0:
            raise RegistrationError(f"elastic max_distance must be > 0, got {self.max_distance}")
        if int(self.chunk_size) < 1:
            raise RegistrationError(f"elastic chunk_size must be >= 1, got {self.chunk_size}")
        if not (math.isfinite(self.tangential_weight) and 0.0 <= self.tangential_weight <= 1.0):
            raise RegistrationError(
                f"elastic tangential_weight must be in [0, 1], got {self.tangential_weight}"
            )
        if int(self.solver_iterations) < 0:
            raise RegistrationError(
                f"elastic solver_iterations must be >= 0, got {self.solver_iterations}"
            )
        if not self.memory_limit_mb > 0:
            raise RegistrationError(
                f"elastic memory_limit_mb must be > 0, got {self.memory_limit_mb}"
            )


def _check_points(points, name: str) -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise RegistrationError(f"{name} must be an (n, 3) array, got shape {pts.shape}")
    if not np.isfinite(pts).all():
        raise RegistrationError(f"{name} contains NaN or infinite coordinates")
    return pts


def _kernel_inplace(r2: np.ndarray, kernel: str) -> np.ndarray:
    """Turn squared distances into ``U(r)`` in place (``U = r`` or ``r**2 log r``)."""
    if kernel == "r":  # r2 >= 0 (clamped by the callers that need it)
        np.sqrt(r2, out=r2)
    else:
        # r^2 log r = 0.5 * r2 * log(r2), 0 at r = 0
        lg = np.log(np.maximum(r2, 1e-300))
        r2 *= lg
        r2 *= 0.5
    return r2


def _sq_dists(x: np.ndarray, c_t: np.ndarray, out: np.ndarray | None = None,
              tmp: np.ndarray | None = None) -> np.ndarray:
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


# OpenBLAS runs a GEMM on one thread when m*n*k <= 65536 * 4; keep every block below that so
# numpy never wakes its BLAS thread pool (which fights scipy's LAPACK threads on 2 cores)
# and parallelise over blocks ourselves instead
_GEMM_SINGLE_THREAD = 200_000
_WORKERS = max(1, min(4, os.cpu_count() or 1))
_POOL: ThreadPoolExecutor | None = None
_LOCAL = threading.local()


def _pool() -> ThreadPoolExecutor:
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=_WORKERS)
    return _POOL


def _buffer(size: int) -> np.ndarray:
    buf = getattr(_LOCAL, "buf", None)
    if buf is None or buf.size < size:
        buf = np.empty(size)
        _LOCAL.buf = buf
    return buf


def _evaluate_kernel_sum(
    x: np.ndarray, c: np.ndarray, weights: np.ndarray, kernel: str, chunk_size: int
) -> np.ndarray:
    """``sum_i weights[i] U(|x - c_i|)`` for every row of ``x`` (both centred), in blocks.

    Squared distances come from one small GEMM per block,
    ``[x, |x|^2, 1] @ [-2 c, 1, |c|^2]^T`` (clamped at 0; absolute error ~1e-16 |x|^2, so
    ~1e-6 of the mesh size in ``r`` at a control point itself), then ``U`` in place and a
    second GEMM with the weights. Blocks have at most ``chunk_size`` rows and are small
    enough for single-threaded BLAS; a small thread pool runs them in parallel, each
    thread reusing one buffer.
    """
    n, k = len(x), len(c)
    rows = max(1, min(int(chunk_size), _GEMM_SINGLE_THREAD // (5 * max(k, 1))))
    c_aug = np.empty((5, k))
    c_aug[:3] = -2.0 * c.T
    c_aug[3] = 1.0
    c_aug[4] = np.einsum("ij,ij->i", c, c)
    x_aug = np.empty((n, 5))
    x_aug[:, :3] = x
    x_aug[:, 3] = np.einsum("ij,ij->i", x, x)
    x_aug[:, 4] = 1.0
    w = np.ascontiguousarray(weights)
    out = np.empty((n, w.shape[1]))

    def block(start: int) -> None:
        xb = x_aug[start : start + rows]
        m = len(xb)
        d = _buffer(rows * k)[: m * k].reshape(m, k)
        np.matmul(xb, c_aug, out=d)
        np.maximum(d, 0.0, out=d)
        _kernel_inplace(d, kernel)
        np.matmul(d, w, out=out[start : start + m])

    starts = range(0, n, rows)
    if n <= 8 * rows or _WORKERS == 1:
        for st in starts:
            block(st)
    else:
        per = max(1, len(starts) // (8 * _WORKERS))
        groups = [starts[i : i + per] for i in range(0, len(starts), per)]
        list(_pool().map(lambda g: [block(st) for st in g], groups))
    return out


@dataclass(frozen=True, eq=False)
class ThinPlateSpline:
    """One fitted spline ``f(x) = [x, 1] @ affine + sum_i weights[i] U(|x - control[i]|)``.

    Attributes
    ----------
    control : (k, 3) float64
        Source control points.
    weights : (k, 3) float64
        Kernel weights for ``U`` (``r`` or ``r**2 log r``), in the input's units.
    affine : (4, 3) float64
        Affine part: rows 0-2 the linear map, row 3 the translation.
    kernel : str
    smoothing : float
        The lambda the solver used (``smoothing * k`` in coordinates normalised by the
        RMS radius; see the module docstring).
    """

    control: np.ndarray
    weights: np.ndarray
    affine: np.ndarray
    kernel: str = "r"
    smoothing: float = 0.0
    _centre: np.ndarray = field(default=None, repr=False, compare=False)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        ctrl = np.ascontiguousarray(self.control, dtype=np.float64).reshape(-1, 3)
        object.__setattr__(self, "control", ctrl)
        object.__setattr__(self, "weights", np.ascontiguousarray(self.weights, dtype=np.float64))
        object.__setattr__(self, "affine", np.ascontiguousarray(self.affine, dtype=np.float64))
        centre = ctrl.mean(axis=0) if len(ctrl) else np.zeros(3)
        object.__setattr__(self, "_centre", centre)

    def __repr__(self) -> str:
        return (
            f"ThinPlateSpline(n_control={len(self.control)}, kernel={self.kernel!r}, "
            f"smoothing={self.smoothing:.3g})"
        )

    @property
    def n_control(self) -> int:
        return int(len(self.control))

    def bending_norm(self) -> float:
        """Size of the non-affine part: ``sqrt(|w^T U w|)`` summed over axes."""
        if not len(self.control):
            return 0.0
        c = self.control - self._centre
        k = _kernel_inplace(_sq_dists(c, np.ascontiguousarray(c.T)), self.kernel)
        return float(math.sqrt(abs(np.einsum("ij,ik,kj->", self.weights, k, self.weights))))

    def __call__(self, points, *, chunk_size: int = 20000) -> np.ndarray:
        """Map ``points`` (n, 3) -> (n, 3), evaluating at most ``chunk_size`` rows at a time."""
        pts = _check_points(points, "points")
        # einsum, not BLAS: a threaded GEMM here wakes a second OpenBLAS pool that then
        # competes with scipy's LAPACK threads (severe slow-downs on 2 cores)
        out = np.einsum("ij,jk->ik", pts, self.affine[:3]) + self.affine[3]
        if not len(self.control) or not len(pts):
            return out
        c = self.control - self._centre
        out += _evaluate_kernel_sum(pts - self._centre, c, self.weights, self.kernel, chunk_size)
        return out


@dataclass(frozen=True, eq=False)
class Warp:
    """A composition of splines applied in order (empty = identity)."""

    splines: tuple[ThinPlateSpline, ...] = ()

    def __call__(self, points, *, chunk_size: int = 20000) -> np.ndarray:
        out = _check_points(points, "points").copy()
        for spline in self.splines:
            out = spline(out, chunk_size=chunk_size)
        return out

    def __repr__(self) -> str:
        return f"Warp(splines={len(self.splines)})"


@dataclass(frozen=True, eq=False)
class ElasticResult:
    """Outcome of :func:`iter_register_elastic`.

    ``lambdas`` are the per-round dimensionless smoothings (``ElasticParams.smoothing``
    units). ``rms_before``/``rms_after`` are the symmetric vertex-to-nearest-vertex RMS
    distance ``sqrt((mean d(s->T)^2 + mean d(t->S)^2) / 2)`` in target units (each mean
    over at most 30k evenly strided vertices), untrimmed: parts missing from one mesh
    count in full.
    """

    warp: Warp
    warped_points: np.ndarray
    n_control: int
    lambdas: tuple[float, ...]
    rms_before: float
    rms_after: float
    rounds: int
    message: str = ""

    def __repr__(self) -> str:
        return (
            f"ElasticResult(n_control={self.n_control}, rounds={self.rounds}, "
            f"rms {self.rms_before:.4g} -> {self.rms_after:.4g})"
        )

    def to_dict(self) -> dict:
        """JSON-ready summary (no arrays)."""
        return {
            "n_control": int(self.n_control),
            "lambdas": [float(x) for x in self.lambdas],
            "rms_before": float(self.rms_before),
            "rms_after": float(self.rms_after),
            "rounds": int(self.rounds),
            "message": str(self.message),
            "kernel": self.warp.splines[-1].kernel if self.warp.splines else None,
        }


# ---------------------------------------------------------------------------------------
# memory guard
# ---------------------------------------------------------------------------------------
def system_bytes(k: int) -> int:
    """Estimated peak bytes of fitting a k-point spline (matrix, factor copy, workspace)."""
    return 3 * _BYTES * (int(k) + 4) ** 2


def chunk_bytes(k: int, chunk_size: int) -> int:
    """Estimated peak bytes of evaluating one chunk (distance matrix plus a temporary)."""
    return 2 * _BYTES * int(k) * int(chunk_size)


def max_control_for(memory_limit_mb: float, chunk_size: int) -> int:
    """Largest k whose fit and one evaluation chunk fit in ``memory_limit_mb``."""
    budget = memory_limit_mb * 2**20
    # 24 (k+4)^2 + 16 k chunk <= budget  ->  quadratic in k
    a, b, c = 3.0 * _BYTES, 2.0 * _BYTES * chunk_size + 24.0 * _BYTES, 48.0 * _BYTES - budget
    disc = b * b - 4 * a * c
    if disc <= 0:
        return 0
    return max(0, int((-b + math.sqrt(disc)) / (2 * a)))


def _guard(k: int, chunk_size: int, memory_limit_mb: float) -> tuple[int, int, str]:
    """(k, chunk, message): shrink the chunk first (to >= 1024 rows), then k."""
    limit = memory_limit_mb * 2**20
    msg = ""
    chunk = int(chunk_size)
    if system_bytes(k) + chunk_bytes(k, chunk) > limit:
        room = limit - system_bytes(k)
        new_chunk = int(room // (2 * _BYTES * max(k, 1))) if room > 0 else 0
        if new_chunk >= min(1024, chunk):
            chunk = min(chunk, new_chunk)
        else:
            chunk = min(chunk, 1024)
            new_k = max_control_for(memory_limit_mb, chunk)
            if new_k < _MIN_CONTROL:
                raise RegistrationError(
                    f"elastic memory_limit_mb={memory_limit_mb:g} is too small for even "
                    f"{_MIN_CONTROL} control points; raise it"
                )
            msg = (
                f"reduced control points from {k} to {new_k} to stay within "
                f"memory_limit_mb={memory_limit_mb:g} (a {k}-point system needs "
                f"{system_bytes(k) / 2**20:.0f} MB)"
            )
            k = new_k
    return k, chunk, msg


# ---------------------------------------------------------------------------------------
# fitting
# ---------------------------------------------------------------------------------------
def fit_tps(
    src_ctrl,
    dst_ctrl,
    *,
    kernel: str = "r",
    smoothing: float = 0.0,
    memory_limit_mb: float = 1500.0,
    weights=None,
) -> ThinPlateSpline:
    """Fit a thin-plate spline mapping ``src_ctrl`` onto ``dst_ctrl``.

    Parameters
    ----------
    src_ctrl, dst_ctrl : (k, 3) float
        Corresponding source and destination control points.
    kernel : {"r", "r2logr"}
    smoothing : float >= 0
        Dimensionless stiffness (module docstring): 0 interpolates, large -> affine only.
    memory_limit_mb : float
        Raise :class:`RegistrationError` instead of allocating a larger system.
    weights : (k,) float > 0, optional
        Per-point confidence: the smoothing of point i is divided by ``weights[i]``.

    Returns
    -------
    ThinPlateSpline

    Degenerate input never surfaces a ``LinAlgError``: duplicate control points are
    merged (their targets averaged), coplanar/collinear/coincident sets get an affine part
    restricted to the directions they span (identity across them), and a system that is
    still singular is solved with a tiny extra smoothing, then by least squares.
    """
    system = TPSSystem(
        src_ctrl, kernel=kernel, smoothing=smoothing, memory_limit_mb=memory_limit_mb,
        weights=weights,
    )
    return system.fit(dst_ctrl)


class TPSSystem:
    """The factorised linear system of one control set: fit many targets cheaply.

    ``TPSSystem(src, ...).fit(dst)`` equals ``fit_tps(src, dst, ...)``; the k x k system
    is built and factorised once, so each further :meth:`fit` costs O(k^2). Registration
    uses this to iterate correspondences within a round.
    """

    def __init__(
        self,
        src_ctrl,
        *,
        kernel: str = "r",
        smoothing: float = 0.0,
        memory_limit_mb: float = 1500.0,
        weights=None,
    ) -> None:
        if kernel not in KERNELS:
            raise RegistrationError(f"TPS kernel must be one of {KERNELS}, got {kernel!r}")
        if not (math.isfinite(smoothing) and smoothing >= 0):
            raise RegistrationError(f"TPS smoothing must be >= 0, got {smoothing}")
        src = _check_points(src_ctrl, "source control points")
        if len(src) == 0:
            raise RegistrationError("TPS needs at least one control point")
        if weights is None:
            wts = np.ones(len(src))
        else:
            wts = np.asarray(weights, dtype=np.float64).ravel()
        if wts.shape != (len(src),) or not np.all(np.isfinite(wts)) or np.any(wts <= 0):
            raise RegistrationError(
                "TPS weights must be one positive finite value per control point"
            )
        if system_bytes(len(src)) > memory_limit_mb * 2**20:
            raise RegistrationError(
                f"a TPS on {len(src)} control points needs about "
                f"{system_bytes(len(src)) / 2**20:.0f} MB, over "
                f"memory_limit_mb={memory_limit_mb:g}; use fewer control points"
            )
        self.kernel = kernel
        self.src = src
        self.weights = wts
        self.centre = src.mean(axis=0)
        xs = src - self.centre
        self.scale = float(np.sqrt(np.mean(np.einsum("ij,ij->i", xs, xs))))
        self.lam = 0.0
        if not self.scale > 0:
            return  # every control point coincides: only a translation can be known
        xn = xs / self.scale
        key = np.round(xn / 1e-9).astype(np.int64)
        _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
        self.inverse = inverse.ravel()
        self.n_unique = len(first)
        self.wsum = np.bincount(self.inverse, weights=wts, minlength=self.n_unique)
        xn = xn[first]
        self.xn = xn
        k = len(xn)
        # affine basis restricted to the directions the control points span
        xc = xn - xn.mean(0)
        ev, vec = np.linalg.eigh(np.einsum("ij,ik->jk", xc, xc))  # 3x3: no threaded LAPACK
        sv = np.sqrt(np.maximum(ev[::-1], 0.0))
        self.axes = vec[:, ::-1].T[sv > 1e-8 * max(sv[0], 1e-300) * math.sqrt(k)]
        basis = np.hstack([np.ones((k, 1)), np.einsum("ij,kj->ik", xn, self.axes)])
        self.lam = float(smoothing) * k
        phi = _kernel_inplace(_sq_dists(xn, np.ascontiguousarray(xn.T)), kernel)
        if kernel == "r":
            phi *= -1.0  # conditionally positive definite sign (module docstring)
        self._factorise(phi, basis, self.lam / self.wsum)

    def _factorise(self, phi: np.ndarray, basis: np.ndarray, diag: np.ndarray) -> None:
        """LU of ``[[phi + diag(diag), B], [B.T, 0]]``, equilibrated, never a LinAlgError."""
        k, q = basis.shape
        # with w' = alpha * w the top-left block stays O(1) however large the smoothing
        self.alpha = alpha = max(1.0, float(np.max(diag)))
        a = np.zeros((k + q, k + q))
        a[:k, :k] = phi
        del phi
        a[np.arange(k), np.arange(k)] += diag
        if alpha > 1.0:
            a[:k, :k] /= alpha
        a[:k, k:] = basis
        a[k:, :k] = basis.T
        self.k, self.q = k, q
        added = 0.0
        for extra in (0.0, 1e-10, 1e-7, 1e-4):
            if extra:
                a[np.arange(k), np.arange(k)] += extra
                added += extra
            # the effective smoothing diagonal (fitted_displacement needs it)
            self._diag = np.asarray(diag, dtype=np.float64) + added * alpha
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("error", scipy.linalg.LinAlgWarning)
                    lu = scipy.linalg.lu_factor(a, check_finite=False, overwrite_a=False)
                diag_u = np.abs(np.diag(lu[0]))
                if np.all(np.isfinite(lu[0])) and diag_u.min() > 1e-13 * diag_u.max():
                    self._lu, self._dense = lu, None
                    return
            except (np.linalg.LinAlgError, scipy.linalg.LinAlgWarning, ValueError):
                continue
        self._lu, self._dense = None, a  # last resort: least squares on every fit

    def fitted_displacement(self, disp: np.ndarray) -> np.ndarray:
        """Values ``f(c_i) - c_i`` of the spline fitted to targets ``c_i + disp[i]`` (k, 3).

        O(k^2) (one solve, no kernel evaluation): with smoothing the fitted values are the
        targets minus ``lam / w_i`` times the kernel weights (the system's first block row).
        This is the linear smoother ``M^-1 W`` of the registration's point-to-plane solver.
        """
        disp = np.asarray(disp, dtype=np.float64)
        if not self.scale > 0:
            shift = np.average(disp, axis=0, weights=self.weights)
            return np.broadcast_to(shift, disp.shape).copy()
        wd = self.weights[:, None] * (disp / self.scale)
        inv, m = self.inverse, self.n_unique
        dn = np.stack([np.bincount(inv, weights=wd[:, j], minlength=m) for j in range(3)], axis=1)
        dn /= self.wsum[:, None]
        k, q = self.k, self.q
        rhs = np.zeros((k + q, 3))
        rhs[:k] = dn
        if self._lu is not None:
            coef = scipy.linalg.lu_solve(self._lu, rhs, check_finite=False)
        else:
            coef = scipy.linalg.lstsq(self._dense, rhs, cond=1e-14, check_finite=False)[0]
        vals = dn - self._diag[:, None] * (coef[:k] / self.alpha)
        return self.scale * vals[inv]

    def fit(self, dst_ctrl) -> ThinPlateSpline:
        """The spline mapping the system's control points onto ``dst_ctrl`` (k, 3)."""
        dst = _check_points(dst_ctrl, "destination control points")
        if dst.shape != self.src.shape:
            raise RegistrationError(
                "source and destination control points differ in shape: "
                f"{self.src.shape} vs {dst.shape}"
            )
        kernel, scale, centre = self.kernel, self.scale, self.centre
        if not scale > 0:
            shift = np.average(dst - self.src, axis=0, weights=self.weights)
            affine = np.vstack([np.eye(3), shift])
            return ThinPlateSpline(self.src[:1], np.zeros((1, 3)), affine, kernel, 0.0)
        dn = (dst - self.src) / scale  # displacements: undetermined directions stay identity
        wd = self.weights[:, None] * dn
        inv, m = self.inverse, self.n_unique
        dn = np.stack([np.bincount(inv, weights=wd[:, j], minlength=m) for j in range(3)], axis=1)
        dn /= self.wsum[:, None]  # duplicates: weighted mean target (least squares)
        k, q = self.k, self.q
        rhs = np.zeros((k + q, 3))
        rhs[:k] = dn
        if self._lu is not None:
            coef = scipy.linalg.lu_solve(self._lu, rhs, check_finite=False)
        else:
            coef = scipy.linalg.lstsq(self._dense, rhs, cond=1e-14, check_finite=False)[0]
        if not np.all(np.isfinite(coef)):  # pragma: no cover - guarded by _factorise
            raise RegistrationError(
                "thin-plate spline system is singular (degenerate control points)"
            )
        w_n, a_n = coef[:k] / self.alpha, coef[k:]
        xn = self.xn
        # back to input units: U scales as s (r) or s^2 (r^2 log r; the log s part is affine)
        w = -w_n if kernel == "r" else w_n / scale
        lin = self.axes.T @ a_n[1:]  # (3, 3) in normalised coordinates
        affine = np.empty((4, 3))
        affine[:3] = np.eye(3) + lin
        # translation: x + s * (a0 + ((x - c)/s) @ lin) = x @ (I + lin) + s*a0 - c @ lin
        affine[3] = scale * a_n[0] - centre @ lin
        if kernel == "r2logr":
            # s * sum w_n (r/s)^2 log(r/s) = sum (w_n/s) r^2 log r - log(s)/s * sum w_n r^2,
            # and sum_i w_i r_i^2 = sum_i w_i |c_i|^2 (a constant) because P^T w = 0
            c_orig = xn * scale
            affine[3] -= math.log(scale) / scale * (w_n.T @ np.einsum("ij,ij->i", c_orig, c_orig))
        return ThinPlateSpline(xn * scale + centre, w, affine, kernel, self.lam)


# ---------------------------------------------------------------------------------------
# sampling
# ---------------------------------------------------------------------------------------
def farthest_point_sampling(points, k: int, *, seed: int = 0) -> np.ndarray:
    """Indices of ``k`` well-spread points, greedy farthest-point order.

    Parameters
    ----------
    points : (n, 3) float
    k : int
    seed : int
        Picks the first point and, for large inputs, the candidate subset.

    Returns
    -------
    (min(k, n_distinct),) int64
        Indices into ``points``, in sampling order: every prefix is itself well spread.
        Fewer than ``k`` only when there are fewer distinct points.

    For speed the greedy search runs over at most ``max(5 k, 10000)`` random candidates
    (all points when there are fewer); the spacing is then within a few percent of exact.
    """
    pts = _check_points(points, "points")
    n = len(pts)
    k = int(k)
    if k <= 0 or n == 0:
        return np.zeros(0, dtype=np.int64)
    rng = np.random.default_rng(seed)
    cap = max(5 * k, 10000)
    cand = np.sort(rng.choice(n, cap, replace=False)) if n > cap else np.arange(n)
    cp = pts[cand] - pts[cand].mean(axis=0)
    m = len(cand)
    k = min(k, m)
    out = np.empty(k, dtype=np.int64)
    first = int(rng.integers(m))
    out[0] = first
    mind = np.einsum("ij,ij->i", cp - cp[first], cp - cp[first])
    diff = np.empty_like(cp)
    d = np.empty(m)
    count = 1
    for i in range(1, k):
        j = int(np.argmax(mind))
        if mind[j] <= 0.0:
            break
        out[i] = j
        count += 1
        np.subtract(cp, cp[j], out=diff)
        np.einsum("ij,ij->i", diff, diff, out=d)
        np.minimum(mind, d, out=mind)
    return cand[out[:count]]


# ---------------------------------------------------------------------------------------
# registration
# ---------------------------------------------------------------------------------------
def _vertex_normals(points: np.ndarray, faces) -> np.ndarray | None:
    if faces is None:
        return None
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or f.size == 0 or f.min() < 0 or f.max() >= len(points):
        raise RegistrationError("faces must be (m, 3) indices into the points")
    fn = np.cross(points[f[:, 1]] - points[f[:, 0]], points[f[:, 2]] - points[f[:, 0]])
    vn = np.stack(
        [
            np.bincount(f.ravel(), weights=np.repeat(fn[:, a], 3), minlength=len(points))
            for a in range(3)
        ],
        axis=1,
    )
    norm = np.linalg.norm(vn, axis=1)
    vn /= np.maximum(norm, 1e-300)[:, None]
    return vn


def _smooth_normals(normals: np.ndarray, faces: np.ndarray, passes: int) -> np.ndarray:
    """Unit vertex normals averaged ``passes`` times over the faces around each vertex."""
    n = len(normals)
    flat = faces.ravel()
    for _ in range(passes):
        fn = normals[faces].sum(axis=1)
        vn = np.stack(
            [np.bincount(flat, weights=np.repeat(fn[:, a], 3), minlength=n) for a in range(3)],
            axis=1,
        )
        norm = np.linalg.norm(vn, axis=1)
        normals = vn / np.maximum(norm, 1e-300)[:, None]
    return normals


def _sym_rms(a: np.ndarray, b: np.ndarray, tree_b: cKDTree | None = None, m: int = 30000) -> float:
    """Symmetric RMS nearest-vertex distance, each direction on at most ``m`` vertices
    (a fixed, evenly strided subset, so the value is deterministic)."""
    tree_b = tree_b if tree_b is not None else cKDTree(b)
    sa = a[:: max(1, len(a) // m)]
    sb = b[:: max(1, len(b) // m)]
    d_ab = tree_b.query(sa, workers=-1)[0]
    d_ba = cKDTree(a).query(sb, workers=-1)[0]
    return float(np.sqrt(0.5 * (np.mean(d_ab**2) + np.mean(d_ba**2))))


def _cutoff(dists: np.ndarray, trim_fraction: float, max_distance: float | None) -> float:
    if not len(dists):
        return 0.0
    med = float(np.median(dists))
    mad = float(np.median(np.abs(dists - med)))
    cut = med + 4.0 * 1.4826 * mad
    if trim_fraction < 1.0:
        cut = min(cut, float(np.quantile(dists, trim_fraction)))
    if max_distance is not None:
        cut = min(cut, float(max_distance))
    return max(cut, 1e-12)


def _subsample(n: int, m: int, rng: np.random.Generator) -> np.ndarray:
    return np.arange(n) if n <= m else np.sort(rng.choice(n, m, replace=False))


_EXTRA_COARSE = 4  # extra (cheap) iterations per coarser round: 12, 8, 4 by default


def _plane_terms(k: int, eps: float, hold_at: np.ndarray, terms) -> tuple[np.ndarray, np.ndarray]:
    """Per-control-point data metrics ``A_i`` (k, 3, 3) and ``A_i y_i`` (k, 3).

    ``terms`` is a list of ``(mask, normals, targets)``: each matched target contributes
    ``eps I + (1 - eps) n n^T`` (its distance to the tangent plane, plus ``eps`` times
    the along-surface part); a point's terms are averaged so that its metric has trace
    at most 3 (eigenvalues in [eps, 1]). Points without a term get ``I`` towards
    ``hold_at`` (they hold their current position)."""
    am = np.zeros((k, 3, 3))
    ay = np.zeros((k, 3))
    cnt = np.zeros(k)
    eye = np.eye(3)
    for mask, nrm, targets in terms:
        pm = eps * eye + (1.0 - eps) * nrm[:, :, None] * nrm[:, None, :]
        am[mask] += pm
        ay[mask] += np.einsum("kij,kj->ki", pm, targets)
        cnt[mask] += 1.0
    hold = cnt == 0
    am[hold] = eye
    ay[hold] = hold_at[hold]
    cnt[hold] = 1.0
    return am / cnt[:, None, None], ay / cnt[:, None]


def _pcg_point_to_plane(system, am, b, x, xq, wcol, maxit, tol=3e-3):
    """Preconditioned CG on ``(lam K + A) x = b`` (K the spline's bending matrix on the
    nodes, A the per-node 3x3 data metrics), preconditioned by the isotropic system
    ``M = W + lam K`` whose inverse is :meth:`TPSSystem.fitted_displacement`. ``xq`` tracks
    ``M x`` so that the spline through the solution is ``system.fit(c + xq / W)``."""
    def amul(v):
        return np.einsum("kij,kj->ki", am, v)

    r = b - (xq - wcol * x + amul(x))
    bn = float(np.sqrt(np.sum(b * b))) or 1.0
    z = system.fitted_displacement(r / wcol)
    pv, pq = z.copy(), r.copy()
    rz = float(np.sum(r * z))
    for _ in range(maxit):
        hp = pq - wcol * pv + amul(pv)
        php = float(np.sum(pv * hp))
        if not php > 0:
            break
        alpha = rz / php
        x = x + alpha * pv
        xq = xq + alpha * pq
        r = r - alpha * hp
        if float(np.sqrt(np.sum(r * r))) < tol * bn:
            break
        z = system.fitted_displacement(r / wcol)
        rz_new = float(np.sum(r * z))
        beta = rz_new / rz if rz > 0 else 0.0
        rz = rz_new
        pv = z + beta * pv
        pq = r + beta * pq
    return x, xq  # extra (cheap) iterations per coarser round: 12, 8, 4 by default
_NORMAL_PASSES = 2  # smoothing passes over the patient's vertex normals (point-to-plane)
_SAMPLE = 8000  # atlas / patient samples used for reverse correspondences


def iter_register_elastic(
    source_points,
    target_points,
    *,
    params: ElasticParams = ElasticParams(),
    source_faces=None,
    target_faces=None,
) -> Generator[Progress, None, ElasticResult]:
    """Warp ``source_points`` (the rigidly aligned atlas) onto ``target_points``.

    Parameters
    ----------
    source_points : (n, 3) float
        Atlas vertices after rigid alignment.
    target_points : (p, 3) float
        Patient vertices.
    params : ElasticParams
    source_faces, target_faces : (m, 3) int, optional
        Enable the normal-compatibility test on correspondences.

    Yields
    ------
    Progress
        ``stage="elastic"``.

    Returns
    -------
    ElasticResult
    """
    src = _check_points(source_points, "source points")
    tgt = _check_points(target_points, "target points")
    if len(src) < 4 or len(tgt) < 4:
        raise RegistrationError("elastic registration needs at least 4 source and 4 target points")
    p = params
    rng = np.random.default_rng(p.seed)
    messages: list[str] = []

    yield Progress("elastic", 0.0, "sampling control points")
    k_req = min(int(p.n_control), len(src))
    k, chunk, msg = _guard(k_req, p.chunk_size, p.memory_limit_mb)
    if msg:
        messages.append(msg)
    ctrl_idx = farthest_point_sampling(src, k, seed=p.seed)
    k = len(ctrl_idx)
    ctrl = src[ctrl_idx]

    src_n = _vertex_normals(src, source_faces)
    tgt_n = _vertex_normals(tgt, target_faces)
    if tgt_n is not None and int(p.solver_iterations) > 0:
        # the patient is noisy: one-ring vertex normals tilt by its noise, and the
        # point-to-plane metric trusts them, so average them over their neighbourhood
        tgt_n = _smooth_normals(tgt_n, np.asarray(target_faces, dtype=np.int64), _NORMAL_PASSES)
    use_normals = src_n is not None and tgt_n is not None
    eps = float(p.tangential_weight)
    point_to_plane = use_normals and int(p.solver_iterations) > 0 and eps < 1.0

    t_tree = cKDTree(tgt)
    s_idx = _subsample(len(src), _SAMPLE, rng)
    s_idx = np.union1d(s_idx, ctrl_idx)
    ctrl_in_s = np.searchsorted(s_idx, ctrl_idx)  # the samples include the control points
    t_idx = _subsample(len(tgt), _SAMPLE, rng)
    s_pts, t_pts = src[s_idx], tgt[t_idx]

    rms_before = _sym_rms(src, tgt, t_tree)
    yield Progress("elastic", 0.05, f"{k} control points; RMS before {rms_before:.4g}")

    rounds = int(p.rounds)
    lambdas = tuple(float(p.smoothing) * 10.0 ** (rounds - 1 - r) for r in range(rounds))
    # coarse to fine: a quarter, a half, ... then all control points (FPS prefixes); more
    # (cheap) correspondence iterations while coarse
    sizes = [
        max(_MIN_CONTROL, min(k, int(math.ceil(k / 2 ** (rounds - 1 - r))))) for r in range(rounds)
    ]
    iters = [max(1, int(p.iterations)) + (rounds - 1 - r) * _EXTRA_COARSE for r in range(rounds)]
    total = float(sum(iters))
    done = 0
    flip = 1.0
    spline: ThinPlateSpline | None = None
    n_used = 0
    cut = 0.0
    for r in range(rounds):
        kr = sizes[r]
        c_r = ctrl[:kr]
        owner = cKDTree(c_r).query(s_pts, workers=-1)[1]  # atlas sample -> its control point
        for it in range(iters[r]):
            cur_s = spline(s_pts, chunk_size=chunk) if spline is not None else s_pts.copy()
            cur_c = cur_s[ctrl_in_s[:kr]]

            # forward: control point -> closest patient vertex
            d_f, j_f = t_tree.query(cur_c, workers=-1)
            disp_f = tgt[j_f] - cur_c
            ok_f = np.ones(kr, dtype=bool)
            if use_normals:
                dots = np.einsum("ij,ij->i", src_n[ctrl_idx[:kr]], tgt_n[j_f])
                if done == 0 and np.mean(dots > 0) < 0.35:
                    flip = -1.0  # the patient is oriented inward: compare flipped normals
                    messages.append("patient normals point the other way; flipped for matching")
                ok_f = flip * dots > 0.0

            # reverse: patient sample -> closest warped atlas sample -> its owner control point
            if p.symmetric:
                d_r, j_r = cKDTree(cur_s).query(t_pts, workers=-1)
                disp_r = t_pts - cur_s[j_r]
                ok_r = np.ones(len(t_pts), dtype=bool)
                if use_normals:
                    ok_r = flip * np.einsum("ij,ij->i", src_n[s_idx[j_r]], tgt_n[t_idx]) > 0.0
            else:
                d_r = np.zeros(0)
                ok_r = np.zeros(0, dtype=bool)

            cut = _cutoff(np.concatenate([d_f[ok_f], d_r[ok_r]]), p.trim_fraction, p.max_distance)
            ok_f &= d_f <= cut
            w = np.zeros(kr)
            acc = np.zeros((kr, 3))
            acc[ok_f] += disp_f[ok_f]
            w[ok_f] += 1.0
            if p.symmetric:
                ok_r &= d_r <= cut
                own = owner[j_r[ok_r]]
                cnt = np.bincount(own, minlength=kr).astype(float)
                mean_r = np.stack(
                    [np.bincount(own, weights=disp_r[ok_r, a], minlength=kr) for a in range(3)], 1
                )
                has = cnt > 0
                mean_r[has] /= cnt[has, None]
                acc[has] += mean_r[has]
                w[has] += 1.0
            if it == 0:
                # the control set and its weights are fixed for the round, so the system
                # is factorised once and later iterations only re-solve (O(k^2))
                keep = w > 0
                n_used = int(keep.sum())
                if n_used < _MIN_CONTROL:
                    raise RegistrationError(
                        f"elastic round {r + 1}: only {n_used} control points found a "
                        "correspondence (do the meshes overlap after rigid alignment?)"
                    )
                system = TPSSystem(
                    c_r[keep], kernel=p.kernel, smoothing=lambdas[r],
                    memory_limit_mb=p.memory_limit_mb,
                    weights=w[keep] / 2.0 if p.symmetric else None,
                )
            if not point_to_plane:
                # a kept control point without a correspondence this time stays where it is
                step = np.where(w[:, None] > 0, acc / np.maximum(w, 1.0)[:, None], 0.0)
                spline = system.fit(cur_c[keep] + step[keep])
            else:
                # point-to-plane: each kept control point gets a 3x3 data metric (mostly
                # along the matched surface normal) and the exact minimiser of metric data
                # term + bending is found by preconditioned CG (see _pcg_point_to_plane)
                am, b = _plane_terms(
                    kr, eps, cur_c,
                    [(ok_f, tgt_n[j_f[ok_f]], tgt[j_f[ok_f]])]
                    + ([(has, src_n[ctrl_idx[:kr]][has], cur_c[has] + mean_r[has])]
                       if p.symmetric else []),
                )
                c0 = c_r[keep]
                wcol = system.weights[:, None]
                am = am[keep] * wcol[:, :, None]
                b = wcol * b[keep] - np.einsum("kij,kj->ki", am, c0)
                if it == 0:
                    xq = wcol * (cur_c[keep] - c0)
                    x = system.fitted_displacement(xq / wcol)
                x, xq = _pcg_point_to_plane(
                    system, am, b, x, xq, wcol, int(p.solver_iterations)
                )
                spline = system.fit(c0 + xq / wcol)
            done += 1
            yield Progress(
                "elastic", 0.05 + 0.85 * done / total,
                f"round {r + 1}/{rounds}, iteration {it + 1}/{iters[r]}: {n_used}/{kr} control "
                f"points, smoothing {lambdas[r]:.3g}, cutoff {cut:.3g}",
            )

    assert spline is not None
    warp = Warp((spline,))
    warped = spline(src, chunk_size=chunk)
    rms_after = _sym_rms(warped, tgt, t_tree)
    messages.append(
        f"{rounds} rounds, {n_used}/{k} control points used, "
        f"RMS {rms_before:.4g} -> {rms_after:.4g}"
    )
    yield Progress("elastic", 1.0, messages[-1])
    return ElasticResult(
        warp=warp,
        warped_points=warped,
        n_control=k,
        lambdas=lambdas,
        rms_before=rms_before,
        rms_after=rms_after,
        rounds=rounds,
        message="; ".join(messages),
    )


def register_elastic(
    source_points,
    target_points,
    *,
    params: ElasticParams = ElasticParams(),
    source_faces=None,
    target_faces=None,
) -> ElasticResult:
    """Blocking :func:`iter_register_elastic`."""
    return run_to_end(
        iter_register_elastic(
            source_points, target_points, params=params,
            source_faces=source_faces, target_faces=target_faces,
        )
    )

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
robust cutoff ``median + matching.mad_factor * 1.4826 * MAD`` (4 by default), beyond
``max_distance``) and, when faces are given, pairs whose vertex normals disagree (> 90 deg)
are rejected, which stops the inner and outer tables of thin bones snapping onto each
other (a patient whose normals all point inward is detected and handled). Control points
without any correspondence at the start of a round are left out of its fit: the spline
extrapolates smoothly there, so atlas parts missing from the patient (a mandible, a
cropped vault) follow their neighbours instead of being dragged onto the wrong surface;
ones that lose their correspondence later in the
round hold their current position.

The reported RMS (:class:`ElasticResult`) is that of the trimmed correspondences, before
and after the warp. The tuning constants of the matching (sample count, extra coarse
iterations, normal smoothing passes, MAD factor, flip vote, CG tolerance) are the fields
of :class:`ElasticMatching` (``elastic.matching`` in a config).

Performance notes: the warp is evaluated in small blocks (two single-threaded GEMMs each)
on the shared thread pool of :mod:`atlasseg.core.threads` with reused buffers; KD-tree
queries take their ``workers`` from the same setting. numpy's threaded BLAS is kept out of
the hot paths: a second OpenBLAS thread pool competing with scipy's LAPACK threads slows
the solves and evaluations by an order of magnitude on 2 cores. The factorisations and
solves run on one LAPACK thread (:func:`~atlasseg.core.threads.serial_blas`: a solve with
three right-hand sides is memory-bound, and a second thread on busy cores made them 2-5x
slower). Within a round the atlas samples are warped by one GEMM with the round's stored
float32 kernel matrix (:class:`_FixedPointWarp`), the CG carries the system's solution
along so that each iteration's spline needs no extra solve, and the final warp of every
atlas vertex uses float32 kernel values from float64 distances (``kernel="r"``; ~1e-6 of
the mesh size off the float64 evaluation).
"""

from __future__ import annotations

import hashlib
import math
import threading
from dataclasses import dataclass, field, replace
from typing import Generator

import numpy as np
import scipy.linalg
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from atlasseg.core.errors import ConfigError, RegistrationError
from atlasseg.core.fields import param_field as _p
from atlasseg.core.geometry import (
    check_normals,
    check_points,
    robust_cutoff,
    smooth_normals,
    surface_tree,
    vertex_normals,
)
from atlasseg.core.progress import Progress, run_to_end
from atlasseg.core.threads import kdtree_workers, n_threads, pool, serial_blas

KERNELS = ("r", "r2logr")
_CONTROL_CACHE: dict[tuple, np.ndarray] = {}  # control_points of the last few atlases
_CONTROL_CACHE_SIZE = 4
_CONTROL_LOCK = threading.Lock()
_BYTES = 8
_MIN_CONTROL = 8


# ---------------------------------------------------------------------------------------
# parameters and records
# ---------------------------------------------------------------------------------------


def _bad(key: str, rule: str, value) -> ConfigError:
    return ConfigError(f"elastic {key} must be {rule}, got {value!r}")


@dataclass(frozen=True)
class ElasticMatching:
    """Tuning of the elastic stage's correspondences (the ``elastic.matching`` section).

    Each field's ``help`` and ``unit`` are in its metadata (:func:`dataclasses.fields`).
    """

    samples: int = _p(8000, "atlas and patient vertices sampled for the reverse "
                      "(patient -> atlas) correspondences", "vertices")
    extra_coarse_iterations: int = _p(4, "extra correspondence iterations per coarser round "
                                      "(12, 8, 4 with 3 rounds of 4)", "iterations")
    normal_passes: int = _p(2, "one-ring smoothing passes over the patient's vertex normals "
                            "before point-to-plane matching", "passes")
    mad_factor: float = _p(4.0, "a correspondence longer than median + this x 1.4826 x MAD of "
                           "all distances is trimmed", "robust sigmas")
    flip_vote: float = _p(0.35, "if fewer than this fraction of the first matches have agreeing "
                          "normals, the patient's normals are taken to point inward", "fraction")
    cg_tolerance: float = _p(3e-3, "relative residual at which the point-to-plane "
                             "conjugate-gradient solve stops", "relative")
    max_target_points: int = _p(600_000, "a larger patient is matched on this many of its "
                                "vertices (a seeded random subset; its normals from the whole "
                                "mesh); the labels still go to every vertex", "vertices")

    def __post_init__(self) -> None:
        if int(self.samples) < _MIN_CONTROL:
            raise _bad("matching.samples", f">= {_MIN_CONTROL}", self.samples)
        if int(self.extra_coarse_iterations) < 0:
            raise _bad("matching.extra_coarse_iterations", ">= 0", self.extra_coarse_iterations)
        if int(self.normal_passes) < 0:
            raise _bad("matching.normal_passes", ">= 0", self.normal_passes)
        if not (math.isfinite(self.mad_factor) and self.mad_factor > 0):
            raise _bad("matching.mad_factor", "> 0", self.mad_factor)
        if not 0.0 <= self.flip_vote <= 1.0:
            raise _bad("matching.flip_vote", "in [0, 1]", self.flip_vote)
        if not (math.isfinite(self.cg_tolerance) and self.cg_tolerance > 0):
            raise _bad("matching.cg_tolerance", "> 0", self.cg_tolerance)
        if int(self.max_target_points) < int(self.samples):
            raise _bad("matching.max_target_points", f">= matching.samples ({self.samples})",
                       self.max_target_points)


@dataclass(frozen=True)
class ElasticParams:
    """Options of the elastic stage (the ``elastic`` section of a config).

    Every field's ``help`` and ``unit`` are in its metadata; :class:`ElasticMatching`
    holds the correspondence tuning. Bad values raise :class:`ConfigError` naming the key.

    Attributes
    ----------
    kernel : {"r", "r2logr"}
        Radial basis ``U``: ``"r"`` (3-D biharmonic, default) or ``"r2logr"`` (the paper's).
    n_control : int
        Control points, by farthest-point sampling on the (rigidly aligned) source.
    smoothing : float
        Final dimensionless stiffness of Rohr's approximating spline (module docstring).
    rounds, iterations : int
        Coarse-to-fine rounds; correspondence updates in the last round.
    symmetric : bool
        Use patient -> atlas correspondences as well as atlas -> patient.
    trim_fraction : float in (0, 1]
        Keep at most this fraction of the correspondences (the closest).
    max_distance : float or None
        Drop correspondences longer than this (target units); None = robust automatic.
    chunk_size : int
        Upper bound on the rows per kernel-evaluation block.
    memory_limit_mb : float
        Budget for the linear system plus one evaluation chunk; ``n_control`` is reduced
        (with a message) to fit, or :class:`RegistrationError` is raised.
    seed : int
        Seeds the sampling; results are deterministic for a given seed.
    tangential_weight : float in [0, 1]
        Weight of the along-surface part of each correspondence (point-to-plane matching).
    solver_iterations : int >= 0
        Conjugate-gradient steps per update of the point-to-plane fit; 0 = point-to-point.
    matching : ElasticMatching
        Correspondence tuning (samples, trimming, normals).
    """

    kernel: str = _p("r", "radial basis U: r (3-D biharmonic) or r2logr (the paper's 2-D "
                     "kernel)", choices=KERNELS)
    n_control: int = _p(2000, "control points, by farthest-point sampling on the aligned atlas",
                        "points")
    smoothing: float = _p(1e-4, "final dimensionless stiffness of Rohr's spline: 0 interpolates, "
                          "1e2 and above is affine only; earlier rounds 10x stiffer each")
    rounds: int = _p(3, "coarse-to-fine rounds (a quarter, a half, then all control points)",
                     "rounds")
    iterations: int = _p(4, "correspondence updates in the last round", "iterations")
    symmetric: bool = _p(True, "use patient -> atlas correspondences as well as atlas -> patient")
    trim_fraction: float = _p(0.9, "keep at most this fraction of the correspondences (the "
                              "closest)", "fraction")
    max_distance: float | None = _p(None, "drop correspondences longer than this; empty = robust "
                                    "automatic", "patient units")
    chunk_size: int = _p(20000, "upper bound on the rows of one kernel-evaluation block", "rows")
    memory_limit_mb: float = _p(1500.0, "budget for the spline system plus one evaluation "
                                "block; control points are reduced to fit", "MB")
    seed: int = _p(0, "seeds the sampling (overridden by the general seed)")
    tangential_weight: float = _p(0.01, "weight of the along-surface offset of a match against "
                                  "its offset along the normal (1 = point-to-point)", "fraction")
    solver_iterations: int = _p(10, "conjugate-gradient steps per point-to-plane update; 0 = "
                                "plain point-to-point fit", "steps")
    matching: ElasticMatching = field(default_factory=ElasticMatching,
                                      metadata={"help": "correspondence tuning", "unit": ""})

    def __post_init__(self) -> None:
        if self.kernel not in KERNELS:
            raise _bad("kernel", f"one of {KERNELS}", self.kernel)
        if int(self.n_control) < _MIN_CONTROL:
            raise _bad("n_control", f">= {_MIN_CONTROL}", self.n_control)
        if not (math.isfinite(self.smoothing) and self.smoothing >= 0):
            raise _bad("smoothing", ">= 0", self.smoothing)
        for key in ("iterations", "rounds", "chunk_size"):
            if int(getattr(self, key)) < 1:
                raise _bad(key, ">= 1", getattr(self, key))
        if not (0.0 < self.trim_fraction <= 1.0):
            raise _bad("trim_fraction", "in (0, 1]", self.trim_fraction)
        if self.max_distance is not None and not self.max_distance > 0:
            raise _bad("max_distance", "> 0", self.max_distance)
        if not (math.isfinite(self.tangential_weight) and 0.0 <= self.tangential_weight <= 1.0):
            raise _bad("tangential_weight", "in [0, 1]", self.tangential_weight)
        if int(self.solver_iterations) < 0:
            raise _bad("solver_iterations", ">= 0", self.solver_iterations)
        if not self.memory_limit_mb > 0:
            raise _bad("memory_limit_mb", "> 0", self.memory_limit_mb)
        if not isinstance(self.matching, ElasticMatching):
            raise _bad("matching", "an ElasticMatching", self.matching)


def _check_points(points, name: str) -> np.ndarray:
    return check_points(points, name, error=RegistrationError)


def _kernel_inplace(r2: np.ndarray, kernel: str) -> np.ndarray:
    """Turn squared distances into ``U(r)`` in place (``U = r`` or ``r**2 log r``)."""
    if kernel == "r":  # r2 >= 0 (clamped by the callers that need it)
        np.sqrt(r2, out=r2)
    else:
        # r^2 log r = 0.5 * r2 * log(r2), 0 at r = 0
        lg = np.log(np.maximum(r2, np.finfo(r2.dtype).tiny))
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


# Kernel blocks of this many entries (1.6 MB of float64 squared distances per block: in L2).
# The whole evaluation runs under serial_blas, so numpy never wakes its BLAS thread pool
# (which fights scipy's LAPACK threads on 2 cores) and we parallelise over blocks instead;
# smaller blocks (40k) left the numpy call overhead, under the GIL, as the bottleneck
# (60k points x 2000 controls: 0.15 s on 1 or 2 threads; 100k entries: 0.12 s on 2).
_BLOCK_ENTRIES = 100_000
_LOCAL = threading.local()


def _buffer(size: int, dtype=np.float64, key: str | None = None) -> np.ndarray:
    """A flat scratch array of at least ``size`` elements, this thread's, reused between
    calls under ``key`` (default: one per dtype); its content is overwritten, so the caller
    must be done with it before the next call under the same key."""
    name = key or ("buf" if dtype == np.float64 else "buf32")
    buf = getattr(_LOCAL, name, None)
    if buf is None or buf.size < size:
        buf = np.empty(size, dtype=dtype)
        setattr(_LOCAL, name, buf)
    return buf


def _kernel_blocks(x: np.ndarray, c: np.ndarray, kernel: str, chunk_size: int, consume,
                   single: bool = False) -> None:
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
        d = _buffer(rows * k)[: m * k].reshape(m, k)
        np.matmul(xb, c_aug, out=d)
        np.maximum(d, 0.0, out=d)
        if single:
            d32 = _buffer(rows * k, np.float32)[: m * k].reshape(m, k)
            d32[...] = d
            d = d32
        consume(start, _kernel_inplace(d, kernel))

    starts = range(0, n, rows)
    workers = n_threads()
    with serial_blas():  # process-wide: the pool's threads run their GEMMs single-threaded too
        if n <= 8 * rows or workers == 1:
            for st in starts:
                block(st)
        else:
            per = max(1, len(starts) // (8 * workers))
            groups = [starts[i : i + per] for i in range(0, len(starts), per)]
            list(pool().map(lambda g: [block(st) for st in g], groups))


def _evaluate_kernel_sum(
    x: np.ndarray, c: np.ndarray, weights: np.ndarray, kernel: str, chunk_size: int,
    single: bool = False,
) -> np.ndarray:
    """``sum_i weights[i] U(|x - c_i|)`` for every row of ``x`` (both centred), in blocks
    (:func:`_kernel_blocks`, then a second small GEMM with the weights per block; float32
    kernel values and weights when ``single``)."""
    single = single and kernel == "r"
    w = np.ascontiguousarray(weights, dtype=np.float32 if single else np.float64)
    out = np.empty((len(x), w.shape[1]), dtype=w.dtype)

    def consume(start: int, u: np.ndarray) -> None:
        np.matmul(u, w, out=out[start : start + len(u)])

    _kernel_blocks(x, c, kernel, chunk_size, consume, single)
    return out


class _FixedPointWarp:
    """Splines on one control set evaluated at fixed points through a stored kernel matrix.

    The registration warps the same atlas samples with a new spline on the same control
    points at every iteration of a round, so ``U(|x_i - c_j|)`` (n, k) is computed once
    (float32 for ``kernel="r"``: 4 n k bytes; float64 for ``r2logr``) and each evaluation
    is one GEMM. Float32 kernel values and sums are ~1e-6 of the mesh size off the exact
    spline: enough for matching.
    """

    def __init__(self, points: np.ndarray, control: np.ndarray, kernel: str, chunk_size: int):
        self.points, self.control = points, control
        self.centre = control.mean(axis=0)
        dtype = np.float32 if kernel == "r" else np.float64  # as in _kernel_blocks
        self.u = np.empty((len(points), len(control)), dtype=dtype)

        def consume(start: int, u: np.ndarray) -> None:
            self.u[start : start + len(u)] = u

        _kernel_blocks(points - self.centre, control - self.centre, kernel, chunk_size, consume,
                       single=True)

    def __call__(self, spline: ThinPlateSpline) -> np.ndarray:
        """(n, 3) ``spline`` at the points; its control points must be this set's."""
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
                list(pool().map(lambda st: np.matmul(self.u[st : st + rows], w, out=part[st : st + rows]),
                                range(0, len(self.u), rows)))
        out += part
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

    def __call__(self, points, *, chunk_size: int = 20000, single: bool = False) -> np.ndarray:
        """Map ``points`` (n, 3) -> (n, 3), evaluating at most ``chunk_size`` rows at a time.

        ``single``: the kernel part in float32 (from float64 distances): about twice as
        fast, ~1e-6 of the mesh size off (the registration's final warp of every vertex);
        ``kernel="r"`` only, ``r2logr`` is always evaluated in float64.
        """
        pts = _check_points(points, "points")
        # einsum, not BLAS: a threaded GEMM here wakes a second OpenBLAS pool that then
        # competes with scipy's LAPACK threads (severe slow-downs on 2 cores)
        out = np.einsum("ij,jk->ik", pts, self.affine[:3]) + self.affine[3]
        if not len(self.control) or not len(pts):
            return out
        c = self.control - self._centre
        out += _evaluate_kernel_sum(pts - self._centre, c, self.weights, self.kernel, chunk_size,
                                    single)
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
    units). ``rms_before``/``rms_after`` are the RMS length of the trimmed correspondences
    (the kind the fit uses: symmetric closest points, normal-compatible, within the robust
    cutoff; atlas samples -> patient and patient samples -> atlas), before and after the
    warp, in target units. Structures
    present in one mesh only (a missing mandible, a CT surface's inner cortex and specks)
    fall beyond the cutoff, so the pair says whether the warp helped.
    ``matched_fraction_before``/``_after`` are the fractions of those matches kept;
    ``cutoff`` is the trim distance after the warp.
    """

    warp: Warp
    warped_points: np.ndarray
    n_control: int
    lambdas: tuple[float, ...]
    rms_before: float
    rms_after: float
    rounds: int
    message: str = ""
    cutoff: float = 0.0
    matched_fraction_before: float = 0.0
    matched_fraction_after: float = 0.0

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
            "matched_fraction_before": float(self.matched_fraction_before),
            "matched_fraction_after": float(self.matched_fraction_after),
            "cutoff": float(self.cutoff),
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
        # one exact C pass, into this thread's reused (k, k) scratch: a fresh 32 MB block
        # (2000 controls) costs as much to fault in as the factorisation itself
        scratch = _buffer(k * k, key="square")[: k * k].reshape(k, k)
        phi = _kernel_inplace(cdist(xn, xn, "sqeuclidean", out=scratch), kernel)
        if kernel == "r":
            phi *= -1.0  # conditionally positive definite sign (module docstring)
        self._factorise(phi, basis, self.lam / self.wsum)

    def _factorise(self, phi: np.ndarray, basis: np.ndarray, diag: np.ndarray) -> None:
        """Factorise ``[[phi + diag(diag), B], [B.T, 0]]`` (equilibrated), never a LinAlgError.

        Null-space method: with ``B = Q [R; 0]`` and ``Q = I - V T V^T`` (``q`` Householder
        reflectors in compact WY form), the kernel weights are ``w = Q [u; y]`` and ``y``
        solves ``C y = ...`` where ``C`` is the trailing ``(k - q)`` block of ``Q^T M Q``
        (``M`` the top-left block). ``C`` is positive definite: the kernel is conditionally
        positive definite and the smoothing diagonal positive. ``Q^T M Q = M - V W^T - W V^T``
        is one rank-2q update of ``M`` in place, and a Cholesky of ``C`` costs a fraction of
        an LU of the whole system (a sixth on one thread at 2000 controls); its solves read
        half the memory. If ``C`` is numerically singular (coincident controls without
        smoothing) a tiny diagonal is added, then least squares as the last resort.
        """
        k, q = basis.shape
        # with w' = alpha * w the top-left block stays O(1) however large the smoothing
        self.alpha = alpha = max(1.0, float(np.max(diag)))
        m = phi  # symmetric, so its transpose view is the Fortran-ordered same matrix
        m[np.arange(k), np.arange(k)] += diag
        if alpha > 1.0:
            m /= alpha
        self.k, self.q = k, q
        lapack, blas = scipy.linalg.lapack, scipy.linalg.blas
        with serial_blas():
            qr, tau, _, info_qr = lapack.dgeqrf(np.asfortranarray(basis))
        v = np.tril(qr, -1)
        v[np.arange(q), np.arange(q)] = 1.0
        t_wy = np.zeros((q, q))  # Q = H_1 ... H_q = I - V T V^T (LAPACK's dlarft, forward)
        for i in range(q):
            t_wy[:i, i] = -tau[i] * (t_wy[:i, :i] @ (v[:, :i].T @ v[:, i]))
            t_wy[i, i] = tau[i]
        self._v, self._t_wy = v, t_wy
        with serial_blas():
            p = m @ v  # (k, q)
            w = p @ t_wy - 0.5 * v @ (t_wy.T @ (v.T @ p) @ t_wy)
            f = m.T if m.flags.c_contiguous else np.asfortranarray(m)
            f = blas.dsyr2k(-1.0, v, w, beta=1.0, c=f, lower=0, overwrite_c=1)
        del m, phi, p, w  # f holds Q^T M Q in its upper triangle (m's memory, updated in place)
        self._r = np.triu(qr[:q, :q])
        upper = np.triu(f[:q, :q])
        self._t11 = upper + np.triu(upper, 1).T
        self._t12 = np.array(f[:q, q:])
        added = 0.0
        for extra in (0.0, 1e-10, 1e-7, 1e-4):
            if info_qr:
                break
            added += extra
            # the effective smoothing diagonal (fitted_displacement needs it)
            self._diag = np.asarray(diag, dtype=np.float64) + added * alpha
            # C, the trailing block (its upper triangle), plus the extra: Q^T (M + e I) Q =
            # Q^T M Q + e I. One copy, factorised in place (f2py would copy it again).
            c = np.array(f[q:, q:], order="F")
            if added:
                c[np.arange(k - q), np.arange(k - q)] += added
            with serial_blas():
                chol, info = lapack.dpotrf(c, lower=0, clean=0, overwrite_a=1)
            piv = np.abs(np.diag(chol)) ** 2 if not info else None
            if piv is not None and np.all(np.isfinite(piv)) and piv.min() > 1e-13 * piv.max():
                self._chol, self._dense = chol, None
                return
        # last resort: least squares on every fit, on the whole (re-assembled) system
        t_full = np.triu(np.asarray(f)) + np.triu(np.asarray(f), 1).T
        del f
        full = np.zeros((k + q, k + q))
        full[:k, :k] = self._q_apply(self._q_apply(t_full, False).T, False).T + added * np.eye(k)
        full[:k, k:] = basis
        full[k:, :k] = basis.T
        self._diag = np.asarray(diag, dtype=np.float64) + added * alpha
        self._chol, self._dense = None, full

    def _q_apply(self, x: np.ndarray, transpose: bool) -> np.ndarray:
        """``Q x`` or ``Q^T x`` for ``x`` (k, c), with ``Q = I - V T V^T``: O(q k c)."""
        t = self._t_wy.T if transpose else self._t_wy
        return x - self._v @ (t @ (self._v.T @ x))

    def _solve(self, rhs: np.ndarray) -> np.ndarray:
        """The system's solution for ``rhs`` (k + q, c), on one LAPACK thread (memory-bound).

        With ``rhs = [d; e]``: ``B^T w = e`` gives ``u = R^-T e``; then ``C y = g2 - T21 u``
        and ``R a = g1 - T11 u - T12 y`` with ``g = Q^T d`` and ``w = Q [u; y]``."""
        if self._chol is None:
            with serial_blas():
                return scipy.linalg.lstsq(self._dense, rhs, cond=1e-14, check_finite=False)[0]
        k, q = self.k, self.q
        rhs = np.asarray(rhs, dtype=np.float64).reshape(k + q, -1)
        e = rhs[k:]
        with serial_blas():
            g = self._q_apply(rhs[:k], True)
            g1, g2 = g[:q], g[q:]
            u = None
            if np.any(e):
                u = scipy.linalg.solve_triangular(self._r, e, trans="T", check_finite=False)
                g2 = g2 - self._t12.T @ u
                g1 = g1 - self._t11 @ u
            y, _ = scipy.linalg.lapack.dpotrs(self._chol, g2, lower=0)
            a = scipy.linalg.solve_triangular(self._r, g1 - self._t12 @ y, check_finite=False)
            wy = np.zeros((k, rhs.shape[1]))
            wy[q:] = y
            if u is not None:
                wy[:q] = u
            w = self._q_apply(wy, False)
        out = np.empty((k + q, rhs.shape[1]))
        out[:k] = w
        out[k:] = a
        return out

    def _rhs(self, disp: np.ndarray) -> np.ndarray:
        """(k + q, 3) right-hand side for target displacements ``disp`` (input units);
        duplicates: weighted mean target (least squares)."""
        wd = self.weights[:, None] * (disp / self.scale)
        inv, m = self.inverse, self.n_unique
        dn = np.stack([np.bincount(inv, weights=wd[:, j], minlength=m) for j in range(3)], axis=1)
        dn /= self.wsum[:, None]
        rhs = np.zeros((self.k + self.q, 3))
        rhs[: self.k] = dn
        return rhs

    def fitted_displacement(self, disp: np.ndarray, *, with_coef: bool = False):
        """Values ``f(c_i) - c_i`` of the spline fitted to targets ``c_i + disp[i]`` (k, 3).

        O(k^2) (one solve, no kernel evaluation): with smoothing the fitted values are the
        targets minus ``lam / w_i`` times the kernel weights (the system's first block row).
        This is the linear smoother ``M^-1 W`` of the registration's point-to-plane solver.
        ``with_coef``: also the system's solution (k + q, 3), linear in ``disp``, so that
        :meth:`spline` of a combination of solutions is the fit to the same combination
        of displacements (None for coincident control points).
        """
        disp = np.asarray(disp, dtype=np.float64)
        if not self.scale > 0:
            shift = np.average(disp, axis=0, weights=self.weights)
            out = np.broadcast_to(shift, disp.shape).copy()
            return (out, None) if with_coef else out
        rhs = self._rhs(disp)
        dn = rhs[: self.k]
        coef = self._solve(rhs)
        vals = dn - self._diag[:, None] * (coef[: self.k] / self.alpha)
        out = self.scale * vals[self.inverse]
        return (out, coef) if with_coef else out

    def fit(self, dst_ctrl) -> ThinPlateSpline:
        """The spline mapping the system's control points onto ``dst_ctrl`` (k, 3)."""
        dst = _check_points(dst_ctrl, "destination control points")
        if dst.shape != self.src.shape:
            raise RegistrationError(
                "source and destination control points differ in shape: "
                f"{self.src.shape} vs {dst.shape}"
            )
        if not self.scale > 0:
            shift = np.average(dst - self.src, axis=0, weights=self.weights)
            affine = np.vstack([np.eye(3), shift])
            return ThinPlateSpline(self.src[:1], np.zeros((1, 3)), affine, self.kernel, 0.0)
        # displacements: undetermined directions stay identity
        return self.spline(self._solve(self._rhs(dst - self.src)))

    def spline(self, coef: np.ndarray) -> ThinPlateSpline:
        """The spline of a solution ``coef`` (k + q, 3) of this system (:meth:`fit`'s last
        step; ``fitted_displacement(..., with_coef=True)`` gives such solutions)."""
        kernel, scale, centre = self.kernel, self.scale, self.centre
        k = self.k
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
    # one contiguous array per axis: three subtract-square-adds per step are ~3x faster
    # than an (m, 3) difference and einsum (same arithmetic, so the same order)
    axes = [np.ascontiguousarray(cp[:, a]) for a in range(3)]
    mind = sum((x - x[first]) ** 2 for x in axes)
    d = np.empty(m)
    t = np.empty(m)
    count = 1
    for i in range(1, k):
        j = int(np.argmax(mind))
        if mind[j] <= 0.0:
            break
        out[i] = j
        count += 1
        for a, x in enumerate(axes):
            np.subtract(x, x[j], out=t if a else d)
            if a:
                np.multiply(t, t, out=t)
                np.add(d, t, out=d)
            else:
                np.multiply(d, d, out=d)
        np.minimum(mind, d, out=mind)
    return cand[out[:count]]


# ---------------------------------------------------------------------------------------
# registration
# ---------------------------------------------------------------------------------------
def _cutoff(dists: np.ndarray, p: ElasticParams) -> float:
    """Trim distance: the robust cutoff, capped by the trim quantile and ``max_distance``."""
    if not len(dists):
        return 0.0
    cut = robust_cutoff(dists, p.matching.mad_factor)
    if p.trim_fraction < 1.0:
        cut = min(cut, float(np.quantile(dists, p.trim_fraction)))
    if p.max_distance is not None:
        cut = min(cut, float(p.max_distance))
    return max(cut, 1e-12)


def _subsample(n: int, m: int, rng: np.random.Generator) -> np.ndarray:
    return np.arange(n) if n <= m else np.sort(rng.choice(n, m, replace=False))


def _query(tree: cKDTree, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return tree.query(pts, workers=kdtree_workers(len(pts)))


def _check_faces(faces, n: int) -> np.ndarray | None:
    if faces is None:
        return None
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or f.size == 0 or f.min() < 0 or f.max() >= n:
        raise RegistrationError("faces must be (m, 3) indices into the points")
    return f


@dataclass(frozen=True, eq=False)
class _Problem:
    """What every iteration of one registration shares (arrays are read-only inputs).

    ``ctrl`` (k, 3) are the control points (``src[ctrl_idx]``, an FPS order, so every
    prefix is well spread); ``s_pts`` (s, 3) the atlas samples, which include the control
    points at ``ctrl_in_s``; ``t_pts`` (t, 3) the patient samples; ``src_n``/``tgt_n``
    unit vertex normals or None; ``flip`` is -1 when the patient's normals point inward.
    """

    src: np.ndarray
    tgt: np.ndarray
    ctrl_idx: np.ndarray
    chunk: int
    src_n: np.ndarray | None
    tgt_n: np.ndarray | None
    t_tree: cKDTree
    s_idx: np.ndarray
    ctrl_in_s: np.ndarray
    t_idx: np.ndarray
    flip: float = 1.0

    @property
    def ctrl(self) -> np.ndarray:
        return self.src[self.ctrl_idx]

    @property
    def s_pts(self) -> np.ndarray:
        return self.src[self.s_idx]

    @property
    def t_pts(self) -> np.ndarray:
        return self.tgt[self.t_idx]

    @property
    def use_normals(self) -> bool:
        return self.src_n is not None and self.tgt_n is not None


@dataclass(frozen=True, eq=False)
class ElasticTarget:
    """The patient's side of an elastic registration (:func:`prepare_target`).

    None of it depends on the atlas or its pose, so the pipeline makes it while the rigid
    stage runs. ``points`` (t, 3) are the vertices matched against (all of the patient's,
    or a seeded subset of ``matching.max_target_points``), ``normals`` (t, 3) their
    smoothed unit normals (None without faces), ``tree`` a KD-tree of ``points``;
    ``n_input`` is the patient's vertex count and ``message`` says when a subset is used.
    """

    points: np.ndarray
    normals: np.ndarray | None
    tree: cKDTree
    n_input: int
    message: str = ""


def prepare_target(target_points, target_faces=None, target_normals=None, *,
                   params: ElasticParams = ElasticParams()) -> ElasticTarget:
    """The patient's normals (smoothed over ``matching.normal_passes`` one-rings for the
    point-to-plane fit), subset and KD-tree, for :func:`iter_register_elastic`'s ``target``.

    Parameters
    ----------
    target_points : (p, 3) float
    target_faces : (m, 3) int, optional
    target_normals : (p, 3) float, optional
        Unit vertex normals when already known (else from the faces).
    params : ElasticParams
    """
    p = params
    tgt = _check_points(target_points, "target points")
    n_input = len(tgt)
    tf = _check_faces(target_faces, n_input)
    tgt_n = None
    if tf is not None:
        tgt_n = (vertex_normals(tgt, tf) if target_normals is None
                 else check_normals(target_normals, tgt, "target normals", "target point",
                                    error=RegistrationError))
    if tgt_n is not None and int(p.solver_iterations) > 0:
        # the patient is noisy: one-ring vertex normals tilt by its noise, and the
        # point-to-plane metric trusts them, so average them over their neighbourhood
        tgt_n = smooth_normals(tgt_n, tf, p.matching.normal_passes)
    message = ""
    if n_input > int(p.matching.max_target_points):
        keep = _subsample(n_input, int(p.matching.max_target_points),
                          np.random.default_rng(p.seed + 1))
        message = f"matched on {len(keep)} of the patient's {n_input} vertices"
        tgt = tgt[keep]
        tgt_n = tgt_n[keep] if tgt_n is not None else None
    return ElasticTarget(tgt, tgt_n, surface_tree(tgt), n_input, message)


def control_points(source_points, params: ElasticParams = ElasticParams()) -> np.ndarray:
    """(k,) int64 indices of the control points: a farthest-point order on the atlas.

    The order depends only on distance ratios, so it is the same for the atlas in its own
    frame and after any rotation, translation and uniform scale (up to rounding ties): the
    pipeline picks them while the rigid stage runs. ``k`` is ``n_control``, reduced to fit
    ``memory_limit_mb``.

    The last few atlases' orders are kept (by a digest of the points, ``k`` and the seed):
    a batch, the validation cases and the GUI's re-runs pick them once per atlas (0.12 s
    for 2000 of 60k vertices). The returned array is read-only."""
    src = _check_points(source_points, "source points")
    k, _, _ = _guard(min(int(params.n_control), len(src)), params.chunk_size, params.memory_limit_mb)
    key = (hashlib.blake2b(src.tobytes(), digest_size=16).digest(), src.shape, k, int(params.seed))
    with _CONTROL_LOCK:
        idx = _CONTROL_CACHE.get(key)
    if idx is None:
        idx = farthest_point_sampling(src, k, seed=params.seed)
        idx.setflags(write=False)
        with _CONTROL_LOCK:
            _CONTROL_CACHE[key] = idx
            while len(_CONTROL_CACHE) > _CONTROL_CACHE_SIZE:
                _CONTROL_CACHE.pop(next(iter(_CONTROL_CACHE)))
    return idx


def _checked_control(ctrl_idx, n: int, k: int) -> np.ndarray:
    idx = np.asarray(ctrl_idx)
    if (idx.ndim != 1 or idx.dtype.kind not in "iu" or not 0 < len(idx) <= k
            or int(idx.min()) < 0 or int(idx.max()) >= n or len(np.unique(idx)) != len(idx)):
        raise RegistrationError(f"control point indices must be up to {k} distinct indices into "
                                f"the {n} source points")
    return idx.astype(np.int64)


def _prepare(src, p: ElasticParams, source_faces, target: ElasticTarget, messages: list[str],
             ctrl_idx=None) -> _Problem:
    """Control points (memory-guarded), samples and normals of the atlas, with the
    patient's side ``target``."""
    rng = np.random.default_rng(p.seed)
    k, chunk, msg = _guard(min(int(p.n_control), len(src)), p.chunk_size, p.memory_limit_mb)
    if msg:
        messages.append(msg)
    ctrl_idx = (farthest_point_sampling(src, k, seed=p.seed) if ctrl_idx is None
                else _checked_control(ctrl_idx, len(src), k))
    sf = _check_faces(source_faces, len(src))
    src_n = vertex_normals(src, sf) if sf is not None else None
    if target.message:
        messages.append(target.message)
    tgt = target.points
    s_idx = np.union1d(_subsample(len(src), p.matching.samples, rng), ctrl_idx)
    t_idx = _subsample(len(tgt), p.matching.samples, rng)
    return _Problem(src, tgt, ctrl_idx, chunk, src_n, target.normals, target.tree, s_idx,
                    np.searchsorted(s_idx, ctrl_idx), t_idx)


def _with_flip(prob: _Problem, kr: int, p: ElasticParams, messages: list[str]) -> _Problem:
    """Detect a patient whose normals all point inward (first matches mostly disagree)."""
    if not prob.use_normals:
        return prob
    j_f = _query(prob.t_tree, prob.ctrl[:kr])[1]
    dots = np.einsum("ij,ij->i", prob.src_n[prob.ctrl_idx[:kr]], prob.tgt_n[j_f])
    if np.mean(dots > 0) < p.matching.flip_vote:
        messages.append("patient normals point the other way; flipped for matching")
        return replace(prob, flip=-1.0)
    return prob


def _schedule(p: ElasticParams, k: int) -> tuple[tuple[float, ...], list[int], list[int]]:
    """Per round: smoothing (10x stiffer per coarser round), control points (a quarter,
    a half, ... then all: FPS prefixes) and correspondence iterations (more while coarse)."""
    rounds = int(p.rounds)
    lambdas = tuple(float(p.smoothing) * 10.0 ** (rounds - 1 - r) for r in range(rounds))
    sizes = [max(_MIN_CONTROL, min(k, int(math.ceil(k / 2 ** (rounds - 1 - r)))))
             for r in range(rounds)]
    extra = int(p.matching.extra_coarse_iterations)
    iters = [max(1, int(p.iterations)) + (rounds - 1 - r) * extra for r in range(rounds)]
    return lambdas, sizes, iters


@dataclass(frozen=True, eq=False)
class _Matches:
    """One iteration's trimmed correspondences of the first ``kr`` control points.

    ``ok_f``/``j_f`` the kept forward matches (control point -> patient vertex); ``acc``
    (kr, 3) the summed displacements and ``w`` (kr,) their count (forward + reverse mean);
    ``has``/``mean_r`` which control points got reverse matches and their mean
    displacement; ``cut`` the trim distance; ``rms`` the RMS of the kept distances."""

    ok_f: np.ndarray
    j_f: np.ndarray
    acc: np.ndarray
    w: np.ndarray
    has: np.ndarray
    mean_r: np.ndarray
    cut: float
    rms: float


def _match(prob: _Problem, cur_s: np.ndarray, kr: int, owner: np.ndarray,
           p: ElasticParams) -> _Matches:
    """Symmetric, trimmed, normal-checked correspondences at the warped samples ``cur_s``.

    Forward: each warped control point -> its closest patient vertex. Reverse: each
    patient sample -> the closest warped atlas sample -> that sample's ``owner`` control
    point, averaged per control point."""
    cur_c = cur_s[prob.ctrl_in_s[:kr]]
    d_f, j_f = _query(prob.t_tree, cur_c)
    ok_f = np.ones(kr, dtype=bool)
    if prob.use_normals:
        ok_f = prob.flip * np.einsum("ij,ij->i", prob.src_n[prob.ctrl_idx[:kr]], prob.tgt_n[j_f]) > 0
    d_r, j_r = np.zeros(0), np.zeros(0, dtype=np.int64)
    ok_r = np.zeros(0, dtype=bool)
    if p.symmetric:
        t_pts = prob.t_pts
        d_r, j_r = _query(cKDTree(cur_s), t_pts)
        ok_r = np.ones(len(t_pts), dtype=bool)
        if prob.use_normals:
            ok_r = prob.flip * np.einsum("ij,ij->i", prob.src_n[prob.s_idx[j_r]],
                                         prob.tgt_n[prob.t_idx]) > 0.0
    cut = _cutoff(np.concatenate([d_f[ok_f], d_r[ok_r]]), p)
    ok_f &= d_f <= cut
    ok_r &= d_r <= cut
    w = ok_f.astype(np.float64)
    acc = np.where(ok_f[:, None], prob.tgt[j_f] - cur_c, 0.0)
    own = owner[j_r[ok_r]]
    cnt = np.bincount(own, minlength=kr).astype(float)
    disp_r = prob.t_pts[ok_r] - cur_s[j_r[ok_r]] if p.symmetric else np.zeros((0, 3))
    mean_r = np.stack([np.bincount(own, weights=disp_r[:, a], minlength=kr) for a in range(3)], 1)
    has = cnt > 0
    mean_r[has] /= cnt[has, None]
    acc[has] += mean_r[has]
    w[has] += 1.0
    kept = np.concatenate([d_f[ok_f], d_r[ok_r]])
    rms = float(np.sqrt(np.mean(kept**2))) if len(kept) else float("nan")
    return _Matches(ok_f, j_f, acc, w, has, mean_r, cut, rms)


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


def _pcg_point_to_plane(system, am, b, x, xq, wcol, maxit, tol=3e-3, cx=None):
    """Preconditioned CG on ``(lam K + A) x = b`` (K the spline's bending matrix on the
    nodes, A the per-node 3x3 data metrics), preconditioned by the isotropic system
    ``M = W + lam K`` whose inverse is :meth:`TPSSystem.fitted_displacement`. ``xq`` tracks
    ``M x`` so that the spline through the solution is ``system.fit(c + xq / W)``.

    ``cx``, if given, is the system's solution for ``xq / W``; it is updated alongside
    (each preconditioner solve gives the solution for its residual, and all updates are
    linear), so ``system.spline(cx)`` is that spline without another solve.
    Returns ``(x, xq, cx)``."""
    def amul(v):
        return np.einsum("kij,kj->ki", am, v)

    track = cx is not None
    r = b - (xq - wcol * x + amul(x))
    bn = float(np.sqrt(np.sum(b * b))) or 1.0
    z, cr = system.fitted_displacement(r / wcol, with_coef=True)
    track = track and cr is not None
    pv, pq = z.copy(), r.copy()
    cp = cr if track else None
    rz = float(np.sum(r * z))
    for _ in range(maxit):
        hp = pq - wcol * pv + amul(pv)
        php = float(np.sum(pv * hp))
        if not php > 0:
            break
        alpha = rz / php
        x = x + alpha * pv
        xq = xq + alpha * pq
        if track:
            cx = cx + alpha * cp
        r = r - alpha * hp
        if float(np.sqrt(np.sum(r * r))) < tol * bn:
            break
        z, cr = system.fitted_displacement(r / wcol, with_coef=True)
        rz_new = float(np.sum(r * z))
        beta = rz_new / rz if rz > 0 else 0.0
        rz = rz_new
        pv = z + beta * pv
        pq = r + beta * pq
        if track:
            cp = cr + beta * cp
    return x, xq, (cx if track else None)


class _RoundFit:
    """The spline updates of one coarse-to-fine round on a fixed control set.

    The control points with a correspondence at the round's first iteration (``keep``)
    and their weights are fixed for the round, so the system is factorised once and later
    iterations only re-solve (O(k^2)); a kept point that loses its match holds its place.
    """

    def __init__(self, prob: _Problem, kr: int, m: _Matches, lam: float, p: ElasticParams,
                 round_no: int) -> None:
        self.keep = m.w > 0
        self.n_used = int(self.keep.sum())
        if self.n_used < _MIN_CONTROL:
            raise RegistrationError(
                f"elastic round {round_no}: only {self.n_used} control points found a "
                "correspondence (do the meshes overlap after rigid alignment?)"
            )
        self.prob, self.kr, self.p = prob, kr, p
        self.c0 = prob.ctrl[:kr][self.keep]
        self.system = TPSSystem(self.c0, kernel=p.kernel, smoothing=lam,
                                memory_limit_mb=p.memory_limit_mb,
                                weights=m.w[self.keep] / 2.0 if p.symmetric else None)
        self.x = self.xq = self.cx = None
        self._samples: _FixedPointWarp | None = None
        eps = float(p.tangential_weight)
        self.point_to_plane = prob.use_normals and int(p.solver_iterations) > 0 and eps < 1.0

    def step(self, cur_c: np.ndarray, m: _Matches) -> ThinPlateSpline:
        """The spline after one correspondence update (``cur_c`` the warped controls)."""
        keep, system = self.keep, self.system
        if not self.point_to_plane:
            step = np.where(m.w[:, None] > 0, m.acc / np.maximum(m.w, 1.0)[:, None], 0.0)
            return system.fit(cur_c[keep] + step[keep])
        # point-to-plane: a 3x3 data metric per kept control point (mostly along the
        # matched surface normal); the minimiser of data term + bending by PCG
        prob, p = self.prob, self.p
        terms = [(m.ok_f, prob.tgt_n[m.j_f[m.ok_f]], prob.tgt[m.j_f[m.ok_f]])]
        if p.symmetric:
            src_n = prob.src_n[prob.ctrl_idx[: self.kr]]
            terms.append((m.has, src_n[m.has], cur_c[m.has] + m.mean_r[m.has]))
        am, b = _plane_terms(self.kr, float(p.tangential_weight), cur_c, terms)
        wcol = system.weights[:, None]
        am = am[keep] * wcol[:, :, None]
        b = wcol * b[keep] - np.einsum("kij,kj->ki", am, self.c0)
        if self.x is None:
            self.xq = wcol * (cur_c[keep] - self.c0)
            self.x, self.cx = system.fitted_displacement(self.xq / wcol, with_coef=True)
        self.x, self.xq, self.cx = _pcg_point_to_plane(
            system, am, b, self.x, self.xq, wcol, int(p.solver_iterations),
            p.matching.cg_tolerance, self.cx)
        if self.cx is not None:  # the solution for xq / W, tracked through the CG steps
            return system.spline(self.cx)
        return system.fit(self.c0 + self.xq / wcol)


    def warp_samples(self, spline: ThinPlateSpline) -> np.ndarray:
        """(s, 3) the atlas samples warped by ``spline`` (one of this round's fits): one
        GEMM with the round's stored kernel matrix when it fits in a quarter of
        ``memory_limit_mb``, else a direct evaluation."""
        s_pts = self.prob.s_pts
        if 8 * len(s_pts) * spline.n_control > self.p.memory_limit_mb * 2**20 / 2:
            return spline(s_pts, chunk_size=self.prob.chunk)
        if self._samples is None:
            self._samples = _FixedPointWarp(s_pts, spline.control, self.p.kernel, self.prob.chunk)
        return self._samples(spline)


def _owner(prob: _Problem, kr: int) -> np.ndarray:
    """For each atlas sample, its nearest of the first ``kr`` control points."""
    s_pts = prob.s_pts
    return _query(cKDTree(prob.ctrl[:kr]), s_pts)[1]


def iter_register_elastic(
    source_points,
    target_points,
    *,
    params: ElasticParams = ElasticParams(),
    source_faces=None,
    target_faces=None,
    target_normals=None,
    target: ElasticTarget | None = None,
    control_idx=None,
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
        Enable the normal-compatibility test and the point-to-plane fit.
    target_normals : (p, 3) float, optional
        The patient's unit vertex normals when already known (else from its faces).
    target : ElasticTarget, optional
        :func:`prepare_target` of these target points and faces, if already made (then
        ``target_faces`` and ``target_normals`` are not used again).
    control_idx : (k,) int, optional
        :func:`control_points` of the source, if already picked.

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
    messages: list[str] = []
    yield Progress("elastic", 0.0, "sampling control points")
    if target is None:
        target = prepare_target(tgt, target_faces, target_normals, params=p)
    elif target.n_input != len(tgt):
        raise RegistrationError(f"the prepared target has {target.n_input} points, the target "
                                f"{len(tgt)}")
    prob = _prepare(src, p, source_faces, target, messages, control_idx)
    k = len(prob.ctrl_idx)
    lambdas, sizes, iters = _schedule(p, k)
    prob = _with_flip(prob, sizes[0], p, messages)
    owner_all = _owner(prob, k)
    rms_before, kept_before, _ = _fit_rms(prob, src, p)
    yield Progress("elastic", 0.05, f"{k} control points; matched RMS before {rms_before:.4g}")

    total, done = float(sum(iters)), 0
    spline: ThinPlateSpline | None = None
    fit: _RoundFit | None = None
    cur_s = prob.s_pts  # the atlas samples as the latest spline puts them
    for r, (kr, lam) in enumerate(zip(sizes, lambdas)):
        owner = owner_all if kr == k else _owner(prob, kr)
        for it in range(iters[r]):
            m = _match(prob, cur_s, kr, owner, p)
            if it == 0:
                fit = _RoundFit(prob, kr, m, lam, p, r + 1)
            spline = fit.step(cur_s[prob.ctrl_in_s[:kr]], m)
            done += 1
            if done < total:
                cur_s = fit.warp_samples(spline)
            yield Progress(
                "elastic", 0.05 + 0.85 * done / total,
                f"round {r + 1}/{len(sizes)}, iteration {it + 1}/{iters[r]}: {fit.n_used}/{kr} "
                f"control points, smoothing {lam:.3g}, cutoff {m.cut:.3g}",
            )
    warped = spline(src, chunk_size=prob.chunk, single=True)
    rms_after, kept_after, cut_after = _fit_rms(prob, warped, p)
    messages.append(f"{len(sizes)} rounds, {fit.n_used}/{k} control points used, "
                    f"matched RMS {rms_before:.4g} -> {rms_after:.4g}")
    yield Progress("elastic", 1.0, messages[-1])
    return ElasticResult(
        warp=Warp((spline,)), warped_points=warped, n_control=k, lambdas=lambdas,
        rms_before=rms_before, rms_after=rms_after, rounds=len(sizes),
        message="; ".join(messages), cutoff=cut_after,
        matched_fraction_before=kept_before, matched_fraction_after=kept_after,
    )


def _fit_rms(prob: _Problem, cur_src: np.ndarray, p: ElasticParams) -> tuple[float, float, float]:
    """(RMS, kept fraction, cutoff) of the trimmed symmetric matches at ``cur_src``.

    The same kind of matches the fit uses (closest points both ways, normal-compatible,
    trimmed by the robust cutoff), from the atlas samples to every patient vertex and from
    the patient samples to every atlas vertex, so the sampling does not inflate it."""
    d_f, j_f = _query(prob.t_tree, cur_src[prob.s_idx])
    d_r, j_r = _query(surface_tree(cur_src), prob.t_pts)
    if prob.use_normals:
        ok_f = prob.flip * np.einsum("ij,ij->i", prob.src_n[prob.s_idx], prob.tgt_n[j_f]) > 0
        ok_r = prob.flip * np.einsum("ij,ij->i", prob.src_n[j_r], prob.tgt_n[prob.t_idx]) > 0
        d = np.concatenate([d_f[ok_f], d_r[ok_r]])
    else:
        d = np.concatenate([d_f, d_r])
    cut = _cutoff(d, p)
    kept = d[d <= cut]
    rms = float(np.sqrt(np.mean(kept**2))) if len(kept) else float("nan")
    return rms, len(kept) / max(1, len(d_f) + len(d_r)), cut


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

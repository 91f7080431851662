"""The thin-plate spline (Bookstein) with Rohr's smoothing: fit, evaluate, memory guard.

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
(coordinates divided by ``s``) the linear system is ``[[Phi + lam * diag(1/w), P], [P.T, 0]]``
with ``lam = smoothing * k``; :attr:`ThinPlateSpline.smoothing` is the value asked for and
:attr:`ThinPlateSpline.lam` that ``lam``.

Sign convention: the energy-minimising system needs a conditionally *positive* definite
kernel ``Phi``. ``r**2 log r`` is one, ``r`` is conditionally *negative* definite, so the
solver uses ``Phi = -r`` (as scipy's ``RBFInterpolator(kernel="linear")`` does) and
flips the sign of the weights back, so that the stored ``weights`` are for ``U(r) = r``.
(Adding ``+lam * I`` to a matrix of ``+r`` would *reward* bending.)

Memory: a dense TPS on every vertex needs an N x N system (800 MB at 10k points), so
splines are fitted on a few thousand control points and evaluated in blocks
(:mod:`atlasseg.core.registration.elastic.kernel`); :func:`system_bytes`,
:func:`chunk_bytes` and :func:`max_control_for` bound what a fit may allocate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
from scipy.spatial.distance import cdist

from atlasseg.core.errors import RegistrationError
from atlasseg.core.geometry import check_points
from atlasseg.core.registration.elastic.kernel import (
    kernel_inplace,
    kernel_sum,
    scratch_buffer,
    sq_dists,
)
from atlasseg.core.registration.elastic.params import KERNELS, MIN_CONTROL
from atlasseg.core.threads import serial_blas

_BYTES = 8


def _check_points(points, name: str) -> np.ndarray:
    return check_points(points, name, error=RegistrationError)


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
    kernel : {"r", "r2logr"}
    smoothing : float
        The dimensionless stiffness the spline was fitted with (as given to
        :func:`fit_tps`; module docstring).
    lam : float
        The lambda the solver used for it: ``smoothing * k`` for the k distinct control
        points, in coordinates normalised by their RMS radius.
    """

    control: np.ndarray
    weights: np.ndarray
    affine: np.ndarray
    kernel: str = "r"
    smoothing: float = 0.0
    lam: float = 0.0
    _centre: np.ndarray = field(init=False, repr=False, compare=False)  # set by __post_init__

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
            f"smoothing={self.smoothing:.3g}, lam={self.lam:.3g})"
        )

    @property
    def n_control(self) -> int:
        return int(len(self.control))

    def bending_norm(self) -> float:
        """Size of the non-affine part: ``sqrt(|w^T U w|)`` summed over axes."""
        if not len(self.control):
            return 0.0
        c = self.control - self._centre
        k = kernel_inplace(sq_dists(c, np.ascontiguousarray(c.T)), self.kernel)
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
        out += kernel_sum(pts - self._centre, c, self.weights, self.kernel, chunk_size, single)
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


def guard_control(k: int, chunk_size: int, memory_limit_mb: float) -> tuple[int, int, str]:
    """``(k, chunk, message)`` within ``memory_limit_mb`` for a k-point spline evaluated in
    blocks of ``chunk_size`` rows: the chunk shrinks first (to >= 1024 rows), then k (the
    message says so); :class:`atlasseg.core.errors.RegistrationError` if not even
    ``MIN_CONTROL`` points fit."""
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
            if new_k < MIN_CONTROL:
                raise RegistrationError(
                    f"elastic memory_limit_mb={memory_limit_mb:g} is too small for even "
                    f"{MIN_CONTROL} control points; raise it"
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
        With ``smoothing`` as given and ``lam`` the solver's ``smoothing * k``.

    Degenerate input never surfaces a ``LinAlgError``: duplicate control points are
    merged (their targets averaged), coplanar/collinear/coincident sets get an affine part
    restricted to the directions they span (identity across them), and a system that is
    still singular is solved with a tiny extra smoothing, then by least squares.
    """
    system = TPSSystem(
        src_ctrl,
        kernel=kernel,
        smoothing=smoothing,
        memory_limit_mb=memory_limit_mb,
        weights=weights,
    )
    return system.fit(dst_ctrl)


def _checked_system_inputs(
    src_ctrl, kernel: str, smoothing: float, memory_limit_mb: float, weights
) -> tuple[np.ndarray, np.ndarray]:
    """``(src (k, 3) float64, weights (k,) float64)`` of a :class:`TPSSystem`, or
    :class:`atlasseg.core.errors.RegistrationError` for a bad kernel, smoothing, weight or
    a system over ``memory_limit_mb``."""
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
        raise RegistrationError("TPS weights must be one positive finite value per control point")
    if system_bytes(len(src)) > memory_limit_mb * 2**20:
        raise RegistrationError(
            f"a TPS on {len(src)} control points needs about "
            f"{system_bytes(len(src)) / 2**20:.0f} MB, over "
            f"memory_limit_mb={memory_limit_mb:g}; use fewer control points"
        )
    return src, wts


class TPSSystem:
    """The factorised linear system of one control set: fit many targets cheaply.

    ``TPSSystem(src, ...).fit(dst)`` equals ``fit_tps(src, dst, ...)``; the k x k system
    is built and factorised once, so each further :meth:`fit` costs O(k^2). Registration
    uses this to iterate correspondences within a round. ``smoothing`` is the
    dimensionless stiffness asked for, ``lam`` the solver's ``smoothing * k`` (k distinct
    control points; 0 when they all coincide), ``weights`` (k,) the per-point weights.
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
        src, wts = _checked_system_inputs(src_ctrl, kernel, smoothing, memory_limit_mb, weights)
        self.kernel = kernel
        self.smoothing = float(smoothing)
        self.src = src
        self.weights = wts
        self.centre = src.mean(axis=0)
        xs = src - self.centre
        self.scale = float(np.sqrt(np.mean(np.einsum("ij,ij->i", xs, xs))))
        self.lam = 0.0
        if not self.scale > 0:
            return  # every control point coincides: only a translation can be known
        xn = self._merge_duplicates(xs / self.scale)
        k = len(xn)
        basis = self._affine_basis(xn)
        self.lam = float(smoothing) * k
        # one exact C pass, into this thread's reused (k, k) scratch: a fresh 32 MB block
        # (2000 controls) costs as much to fault in as the factorisation itself
        scratch = scratch_buffer(k * k, key="square")[: k * k].reshape(k, k)
        phi = kernel_inplace(cdist(xn, xn, "sqeuclidean", out=scratch), kernel)
        if kernel == "r":
            phi *= -1.0  # conditionally positive definite sign (module docstring)
        self._factorise(phi, basis, self.lam / self.wsum)

    def _merge_duplicates(self, xn: np.ndarray) -> np.ndarray:
        """The distinct normalised control points (m, 3) of ``xn`` (k, 3); sets ``inverse``
        (k,) (each point's distinct one), ``n_unique`` and ``wsum`` (m,) (summed weights)."""
        key = np.round(xn / 1e-9).astype(np.int64)
        _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
        self.inverse = inverse.ravel()
        self.n_unique = len(first)
        self.wsum = np.bincount(self.inverse, weights=self.weights, minlength=self.n_unique)
        self.xn = xn[first]
        return self.xn

    def _affine_basis(self, xn: np.ndarray) -> np.ndarray:
        """(m, q) affine basis ``[1, xn @ axes.T]`` restricted to the directions the control
        points ``xn`` (m, 3) span; sets ``axes`` (q - 1, 3)."""
        k = len(xn)
        xc = xn - xn.mean(0)
        ev, vec = np.linalg.eigh(np.einsum("ij,ik->jk", xc, xc))  # 3x3: no threaded LAPACK
        sv = np.sqrt(np.maximum(ev[::-1], 0.0))
        self.axes = vec[:, ::-1].T[sv > 1e-8 * max(sv[0], 1e-300) * math.sqrt(k)]
        return np.hstack([np.ones((k, 1)), np.einsum("ij,kj->ik", xn, self.axes)])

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
        # float64: bincount with weights (numpy's stub says intp whatever the weights)
        dn: np.ndarray = np.stack([np.bincount(inv, weights=wd[:, j], minlength=m) for j in range(3)], axis=1)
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
                f"source and destination control points differ in shape: {self.src.shape} vs {dst.shape}"
            )
        if not self.scale > 0:
            shift = np.average(dst - self.src, axis=0, weights=self.weights)
            affine = np.vstack([np.eye(3), shift])
            return ThinPlateSpline(self.src[:1], np.zeros((1, 3)), affine, self.kernel, self.smoothing, 0.0)
        # displacements: undetermined directions stay identity
        return self.spline(self._solve(self._rhs(dst - self.src)))

    def spline(self, coef: np.ndarray) -> ThinPlateSpline:
        """The spline of a solution ``coef`` (k + q, 3) of this system (:meth:`fit`'s last
        step; ``fitted_displacement(..., with_coef=True)`` gives such solutions)."""
        kernel, scale, centre = self.kernel, self.scale, self.centre
        k = self.k
        if not np.all(np.isfinite(coef)):  # pragma: no cover - guarded by _factorise
            raise RegistrationError("thin-plate spline system is singular (degenerate control points)")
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
        return ThinPlateSpline(xn * scale + centre, w, affine, kernel, self.smoothing, self.lam)

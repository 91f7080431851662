"""Elastic registration: the warp of the rigidly aligned atlas onto the patient.

One thin-plate spline (:mod:`atlasseg.core.registration.elastic.tps`) is fitted on a few
thousand well-spread control points
(:func:`atlasseg.core.registration.elastic.control.control_points`) and the continuous warp
is evaluated on every vertex in chunks, so memory stays bounded however many vertices the
meshes have.

:func:`iter_register_elastic` runs ``rounds`` coarse-to-fine rounds with decreasing
smoothing (each 10x smaller, ending at ``params.smoothing``: 1e-2, 1e-3, 1e-4 by default)
and an increasing number of control points (a quarter, a half, then all of them: the
farthest-point samples are nested). Each round makes several correspondence iterations
(``iterations`` in the last round, 4 more per coarser round: 12, 8, 4). Every iteration
fits one spline from the *original* control points to ``current position + residual``
(TPS-RPM style annealing), so the result is a single spline whose bending is controlled by
the final smoothing, and warping all vertices costs one pass. The control set of a round
is fixed at its first iteration, so its system is factorised once
(:class:`atlasseg.core.registration.elastic.tps.TPSSystem`) and later iterations only
re-solve; the correspondences and the point-to-plane fit are those of
:mod:`atlasseg.core.registration.elastic.matching` (``solver_iterations=0`` gives the plain
point-to-point update). Within a round the atlas samples are warped through the round's
stored kernel matrix
(:class:`atlasseg.core.registration.elastic.kernel.FixedPointWarp`), and the CG carries the
system's solution along so that each iteration's spline needs no extra solve.

Control points without any correspondence at the start of a round are left out of its
fit: the spline extrapolates smoothly there, so atlas parts missing from the patient (a
mandible, a cropped vault) follow their neighbours instead of being dragged onto the wrong
surface; ones that lose their correspondence later in the round hold their current
position.

The reported RMS (:class:`ElasticResult`) is that of the trimmed correspondences, before
and after the warp. The tuning constants of the matching are the fields of
:class:`atlasseg.core.registration.elastic.params.ElasticMatching` (``elastic.matching`` in
a config).
"""

from __future__ import annotations

import math
from collections.abc import Generator
from dataclasses import dataclass

import numpy as np

from atlasseg.core.errors import RegistrationError
from atlasseg.core.geometry import check_points, vertex_normals
from atlasseg.core.progress import Progress, run_to_end
from atlasseg.core.registration.elastic.control import (
    ElasticTarget,
    checked_control,
    checked_faces,
    farthest_point_sampling,
    prepare_target,
    subsample,
)
from atlasseg.core.registration.elastic.kernel import FixedPointWarp
from atlasseg.core.registration.elastic.matching import (
    Matches,
    Problem,
    match,
    matched_rms,
    owners,
    pcg_point_to_plane,
    plane_terms,
    with_flip,
)
from atlasseg.core.registration.elastic.params import MIN_CONTROL, ElasticParams
from atlasseg.core.registration.elastic.tps import (
    ThinPlateSpline,
    TPSSystem,
    Warp,
    guard_control,
)


def _check_points(points, name: str) -> np.ndarray:
    return check_points(points, name, error=RegistrationError)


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


def _prepare(src, p: ElasticParams, source_faces, target: ElasticTarget, messages: list[str], ctrl_idx=None) -> Problem:
    """Control points (memory-guarded), samples and normals of the atlas, with the
    patient's side ``target``."""
    rng = np.random.default_rng(p.seed)
    k, chunk, msg = guard_control(min(int(p.n_control), len(src)), p.chunk_size, p.memory_limit_mb)
    if msg:
        messages.append(msg)
    ctrl_idx = (
        farthest_point_sampling(src, k, seed=p.seed) if ctrl_idx is None else checked_control(ctrl_idx, len(src), k)
    )
    sf = checked_faces(source_faces, len(src), "source faces")
    src_n = vertex_normals(src, sf) if sf is not None else None
    if target.message:
        messages.append(target.message)
    tgt = target.points
    s_idx = np.union1d(subsample(len(src), p.matching.samples, rng), ctrl_idx)
    t_idx = subsample(len(tgt), p.matching.samples, rng)
    return Problem(
        src,
        tgt,
        ctrl_idx,
        chunk,
        src_n,
        target.normals,
        target.tree,
        s_idx,
        np.searchsorted(s_idx, ctrl_idx),
        t_idx,
    )


def _schedule(p: ElasticParams, k: int) -> tuple[tuple[float, ...], list[int], list[int]]:
    """Per round: smoothing (10x stiffer per coarser round), control points (a quarter,
    a half, ... then all: FPS prefixes) and correspondence iterations (more while coarse)."""
    rounds = int(p.rounds)
    lambdas = tuple(float(p.smoothing) * 10.0 ** (rounds - 1 - r) for r in range(rounds))
    sizes = [max(MIN_CONTROL, min(k, int(math.ceil(k / 2 ** (rounds - 1 - r))))) for r in range(rounds)]
    extra = int(p.matching.extra_coarse_iterations)
    iters = [max(1, int(p.iterations)) + (rounds - 1 - r) * extra for r in range(rounds)]
    return lambdas, sizes, iters


class _RoundFit:
    """The spline updates of one coarse-to-fine round on a fixed control set.

    The control points with a correspondence at the round's first iteration (``keep``)
    and their weights are fixed for the round, so the system is factorised once and later
    iterations only re-solve (O(k^2)); a kept point that loses its match holds its place.
    """

    def __init__(self, prob: Problem, kr: int, m: Matches, smoothing: float, p: ElasticParams, round_no: int) -> None:
        self.keep = m.w > 0
        self.n_used = int(self.keep.sum())
        if self.n_used < MIN_CONTROL:
            raise RegistrationError(
                f"elastic round {round_no}: only {self.n_used} control points found a "
                "correspondence (do the meshes overlap after rigid alignment?)"
            )
        self.prob, self.kr, self.p = prob, kr, p
        self.c0 = prob.ctrl[:kr][self.keep]
        self.system = TPSSystem(
            self.c0,
            kernel=p.kernel,
            smoothing=smoothing,
            memory_limit_mb=p.memory_limit_mb,
            weights=m.w[self.keep] / 2.0 if p.symmetric else None,
        )
        # the point-to-plane solve's (x, xq, cx), carried from one iteration to the next
        self._cg: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None
        self._samples: FixedPointWarp | None = None
        # (atlas, patient) vertex normals when the fit is point-to-plane, None: isotropic
        self._normals: tuple[np.ndarray, np.ndarray] | None = None
        if prob.src_n is not None and prob.tgt_n is not None:
            if int(p.solver_iterations) > 0 and float(p.tangential_weight) < 1.0:
                self._normals = (prob.src_n, prob.tgt_n)

    def step(self, cur_c: np.ndarray, m: Matches) -> ThinPlateSpline:
        """The spline after one correspondence update (``cur_c`` the warped controls)."""
        keep, system = self.keep, self.system
        if self._normals is None:
            step = np.where(m.w[:, None] > 0, m.acc / np.maximum(m.w, 1.0)[:, None], 0.0)
            return system.fit(cur_c[keep] + step[keep])
        # point-to-plane: a 3x3 data metric per kept control point (mostly along the
        # matched surface normal); the minimiser of data term + bending by PCG
        prob, p = self.prob, self.p
        src_n, tgt_n = self._normals
        terms = [(m.ok_f, tgt_n[m.j_f[m.ok_f]], prob.tgt[m.j_f[m.ok_f]])]
        if p.symmetric:
            ctrl_n = src_n[prob.ctrl_idx[: self.kr]]
            terms.append((m.has, ctrl_n[m.has], cur_c[m.has] + m.mean_r[m.has]))
        am, b = plane_terms(self.kr, float(p.tangential_weight), cur_c, terms)
        wcol = system.weights[:, None]
        am = am[keep] * wcol[:, :, None]
        b = wcol * b[keep] - np.einsum("kij,kj->ki", am, self.c0)
        if self._cg is None:
            xq = wcol * (cur_c[keep] - self.c0)
            x, cx = system.fitted_displacement(xq / wcol, with_coef=True)
        else:
            x, xq, cx = self._cg
        x, xq, cx = pcg_point_to_plane(
            system, am, b, x, xq, wcol, int(p.solver_iterations), p.matching.cg_tolerance, cx
        )
        self._cg = (x, xq, cx)
        if cx is not None:  # the solution for xq / W, tracked through the CG steps
            return system.spline(cx)
        return system.fit(self.c0 + xq / wcol)

    def warp_samples(self, spline: ThinPlateSpline) -> np.ndarray:
        """(s, 3) the atlas samples warped by ``spline`` (one of this round's fits): one
        GEMM with the round's stored kernel matrix when it fits in a quarter of
        ``memory_limit_mb``, else a direct evaluation."""
        s_pts = self.prob.s_pts
        if 8 * len(s_pts) * spline.n_control > self.p.memory_limit_mb * 2**20 / 2:
            return spline(s_pts, chunk_size=self.prob.chunk)
        if self._samples is None:
            self._samples = FixedPointWarp(s_pts, spline.control, self.p.kernel, self.prob.chunk)
        return self._samples(spline)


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
    target = _checked_target(tgt, target, target_faces, target_normals, p)
    prob = _prepare(src, p, source_faces, target, messages, control_idx)
    k = len(prob.ctrl_idx)
    lambdas, sizes, iters = _schedule(p, k)
    prob = with_flip(prob, sizes[0], p, messages)
    owner_all = owners(prob, k)
    rms_before, kept_before, _ = matched_rms(prob, src, p)
    yield Progress("elastic", 0.05, f"{k} control points; matched RMS before {rms_before:.4g}")
    spline, fit = yield from _iterate(prob, p, lambdas, sizes, iters, owner_all)
    warped = spline(src, chunk_size=prob.chunk, single=True)
    rms_after, kept_after, cut_after = matched_rms(prob, warped, p)
    messages.append(
        f"{len(sizes)} rounds, {fit.n_used}/{k} control points used, matched RMS {rms_before:.4g} -> {rms_after:.4g}"
    )
    yield Progress("elastic", 1.0, messages[-1])
    return ElasticResult(
        warp=Warp((spline,)),
        warped_points=warped,
        n_control=k,
        lambdas=lambdas,
        rms_before=rms_before,
        rms_after=rms_after,
        rounds=len(sizes),
        message="; ".join(messages),
        cutoff=cut_after,
        matched_fraction_before=kept_before,
        matched_fraction_after=kept_after,
    )


def _checked_target(
    tgt: np.ndarray, target: ElasticTarget | None, target_faces, target_normals, p: ElasticParams
) -> ElasticTarget:
    """The patient's side: ``target`` if given (checked against ``tgt`` (p, 3)), else
    :func:`atlasseg.core.registration.elastic.control.prepare_target` of it."""
    if target is None:
        return prepare_target(tgt, target_faces, target_normals, params=p)
    if target.n_input != len(tgt):
        raise RegistrationError(f"the prepared target has {target.n_input} points, the target {len(tgt)}")
    return target


def _iterate(
    prob: Problem,
    p: ElasticParams,
    lambdas: tuple[float, ...],
    sizes: list[int],
    iters: list[int],
    owner_all: np.ndarray,
) -> Generator[Progress, None, tuple[ThinPlateSpline, _RoundFit]]:
    """The coarse-to-fine rounds of :func:`_schedule`: match, fit, warp the samples.

    ``owner_all`` (s,) is :func:`atlasseg.core.registration.elastic.matching.owners` for
    all k control points. Yields progress from 0.05 to 0.9; returns the last spline and
    the last round's fit."""
    k = len(prob.ctrl_idx)
    total, done = float(sum(iters)), 0
    spline: ThinPlateSpline | None = None
    fit: _RoundFit | None = None
    cur_s = prob.s_pts  # the atlas samples as the latest spline puts them
    for r, (kr, smoothing) in enumerate(zip(sizes, lambdas)):
        owner = owner_all if kr == k else owners(prob, kr)
        m = match(prob, cur_s, kr, owner, p)
        fit = _RoundFit(prob, kr, m, smoothing, p, r + 1)
        for it in range(iters[r]):
            if it:
                m = match(prob, cur_s, kr, owner, p)
            spline = fit.step(cur_s[prob.ctrl_in_s[:kr]], m)
            done += 1
            if done < total:
                cur_s = fit.warp_samples(spline)
            yield Progress(
                "elastic",
                0.05 + 0.85 * done / total,
                f"round {r + 1}/{len(sizes)}, iteration {it + 1}/{iters[r]}: {fit.n_used}/{kr} "
                f"control points, smoothing {smoothing:.3g}, cutoff {m.cut:.3g}",
            )
    if spline is None or fit is None:  # ElasticParams checks rounds >= 1, _schedule iterations >= 1
        raise RegistrationError("the elastic schedule has no rounds")
    return spline, fit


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
            source_points,
            target_points,
            params=params,
            source_faces=source_faces,
            target_faces=target_faces,
        )
    )

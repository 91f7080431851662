"""The elastic stage's correspondences and the point-to-plane fit they drive.

Correspondences are symmetric (:func:`match`):

* forward: each warped control point -> its closest patient vertex;
* reverse: patient samples -> closest warped atlas sample, whose displacement is assigned
  to the control point that owns that atlas sample (nearest control point on the atlas,
  :func:`owners`), averaged per control point. A control point with both gets their mean
  and double weight.

Both are trimmed (beyond the ``trim_fraction`` quantile of all pair distances, beyond a
robust cutoff ``median + matching.mad_factor * 1.4826 * MAD`` (4 by default), beyond
``max_distance``: :func:`trim_cutoff`) and, when faces are given, pairs whose vertex
normals disagree (> 90 deg) are rejected, which stops the inner and outer tables of thin
bones snapping onto each other (a patient whose normals all point inward is detected and
handled, :func:`with_flip`).

Point-to-plane fit (when faces are given). Closest-point pairs carry little information
along the surface: on the smooth vault the closest patient vertex lies just below the
control point, so fitting the spline to the matched *points* pins every control point to its
current along-surface position, and that error (the 95th-percentile vertex error of ~6 mm
on the synthetic validation) only relaxes by a small step per iteration. So each matched
pair is instead a 3x3 data metric ``A = eps I + (1 - eps) n n^T`` (``n`` the patient normal
at the forward match, the atlas normal of the control point for the reverse one, ``eps =
tangential_weight``; :func:`plane_terms`): the distance to the tangent plane counts in
full and the along-surface offset only with weight ``eps``. The spline minimising
``sum_i (f(c_i) - y_i)^T A_i (f(c_i) - y_i) + bending`` couples the three coordinates (a
3k x 3k system), so it is found by a few preconditioned conjugate-gradient steps
(:func:`pcg_point_to_plane`) whose preconditioner is the round's factorised isotropic
system (each step one O(k^2) re-solve,
:meth:`atlasseg.core.registration.elastic.tps.TPSSystem.fitted_displacement`). The
along-surface displacement is then set by the bending energy: it follows the parts with
shape features (face, orbits, skull base) instead of sticking where the rigid stage left
it. The patient's vertex normals are first averaged over their one-ring neighbourhood
(:func:`atlasseg.core.registration.elastic.control.prepare_target`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from atlasseg.core.geometry import robust_cutoff, surface_tree
from atlasseg.core.registration.elastic.params import ElasticParams
from atlasseg.core.registration.elastic.tps import TPSSystem
from atlasseg.core.threads import kdtree_workers


@dataclass(frozen=True, eq=False)
class Problem:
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

    def facing(self, src_rows: np.ndarray, tgt_rows: np.ndarray) -> np.ndarray:
        """(m,) bool: atlas vertex ``src_rows[i]`` and patient vertex ``tgt_rows[i]`` have
        normals less than 90 deg apart (after ``flip``); all True without normals."""
        if self.src_n is None or self.tgt_n is None:
            return np.ones(len(src_rows), dtype=bool)
        return self.flip * np.einsum("ij,ij->i", self.src_n[src_rows], self.tgt_n[tgt_rows]) > 0


def trim_cutoff(dists: np.ndarray, p: ElasticParams) -> float:
    """Trim distance: the robust cutoff, capped by the trim quantile and ``max_distance``."""
    if not len(dists):
        return 0.0
    cut = robust_cutoff(dists, p.matching.mad_factor)
    if p.trim_fraction < 1.0:
        cut = min(cut, float(np.quantile(dists, p.trim_fraction)))
    if p.max_distance is not None:
        cut = min(cut, float(p.max_distance))
    return max(cut, 1e-12)


def nearest(tree: cKDTree, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(distances (n,), indices (n,))`` of each of ``pts`` (n, 3) to its nearest point of
    ``tree``, on the shared KD-tree workers."""
    return tree.query(pts, workers=kdtree_workers(len(pts)))


def owners(prob: Problem, kr: int) -> np.ndarray:
    """(s,) int: for each atlas sample, its nearest of the first ``kr`` control points."""
    s_pts = prob.s_pts
    return nearest(cKDTree(prob.ctrl[:kr]), s_pts)[1]


def with_flip(prob: Problem, kr: int, p: ElasticParams, messages: list[str]) -> Problem:
    """``prob`` with ``flip=-1`` when the patient's normals all point inward (the first
    ``kr`` control points' matches mostly disagree), with a line in ``messages``."""
    if prob.src_n is None or prob.tgt_n is None:
        return prob
    j_f = nearest(prob.t_tree, prob.ctrl[:kr])[1]
    dots = np.einsum("ij,ij->i", prob.src_n[prob.ctrl_idx[:kr]], prob.tgt_n[j_f])
    if np.mean(dots > 0) < p.matching.flip_vote:
        messages.append("patient normals point the other way; flipped for matching")
        return replace(prob, flip=-1.0)
    return prob


@dataclass(frozen=True, eq=False)
class Matches:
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


def match(prob: Problem, cur_s: np.ndarray, kr: int, owner: np.ndarray, p: ElasticParams) -> Matches:
    """Symmetric, trimmed, normal-checked correspondences at the warped samples ``cur_s``.

    Forward: each warped control point -> its closest patient vertex. Reverse: each
    patient sample -> the closest warped atlas sample -> that sample's ``owner`` control
    point, averaged per control point."""
    cur_c = cur_s[prob.ctrl_in_s[:kr]]
    d_f, j_f = nearest(prob.t_tree, cur_c)
    ok_f = prob.facing(prob.ctrl_idx[:kr], j_f)
    d_r, j_r = np.zeros(0), np.zeros(0, dtype=np.int64)
    ok_r = np.zeros(0, dtype=bool)
    if p.symmetric:
        d_r, j_r = nearest(cKDTree(cur_s), prob.t_pts)
        ok_r = prob.facing(prob.s_idx[j_r], prob.t_idx)
    cut = trim_cutoff(np.concatenate([d_f[ok_f], d_r[ok_r]]), p)
    ok_f &= d_f <= cut
    ok_r &= d_r <= cut
    w = ok_f.astype(np.float64)
    acc = np.where(ok_f[:, None], prob.tgt[j_f] - cur_c, 0.0)
    own = owner[j_r[ok_r]]
    cnt = np.bincount(own, minlength=kr).astype(float)
    disp_r = prob.t_pts[ok_r] - cur_s[j_r[ok_r]] if p.symmetric else np.zeros((0, 3))
    # float64: bincount with weights (numpy's stub says intp whatever the weights)
    mean_r: np.ndarray = np.stack([np.bincount(own, weights=disp_r[:, a], minlength=kr) for a in range(3)], 1)
    has = cnt > 0
    mean_r[has] /= cnt[has, None]
    acc[has] += mean_r[has]
    w[has] += 1.0
    kept = np.concatenate([d_f[ok_f], d_r[ok_r]])
    rms = float(np.sqrt(np.mean(kept**2))) if len(kept) else float("nan")
    return Matches(ok_f, j_f, acc, w, has, mean_r, cut, rms)


def plane_terms(k: int, eps: float, hold_at: np.ndarray, terms) -> tuple[np.ndarray, np.ndarray]:
    """Per-control-point data metrics ``A_i`` (k, 3, 3) and ``A_i y_i`` (k, 3).

    ``terms`` is a list of ``(mask (k,) bool, normals (m, 3), targets (m, 3))`` with ``m``
    the number of True in ``mask``: each matched target contributes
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


def pcg_point_to_plane(
    system: TPSSystem,
    am: np.ndarray,
    b: np.ndarray,
    x: np.ndarray,
    xq: np.ndarray,
    wcol: np.ndarray,
    maxit: int,
    tol: float = 3e-3,
    cx: np.ndarray | None = None,
):
    """The point-to-plane spline fit: preconditioned CG on ``(lam K + A) x = b``.

    ``K`` is the spline's bending matrix on the k control points, ``A`` the per-point 3x3
    data metrics, ``x`` the displacements of the control points. The preconditioner is
    the isotropic system ``M = W + lam K`` whose inverse is
    :meth:`atlasseg.core.registration.elastic.tps.TPSSystem.fitted_displacement`. ``xq``
    tracks ``M x``, so that the spline through the solution is ``system.fit(c + xq / W)``.

    Parameters
    ----------
    system : TPSSystem
        The factorised system of the k control points ``c`` (its ``weights`` are ``W``).
    am : (k, 3, 3) float
        Data metrics ``A_i``, already scaled by ``W`` (``W_i A_i``).
    b : (k, 3) float
        Right-hand side (``W_i (A_i y_i) - W_i A_i c_i`` for targets ``y_i``).
    x, xq : (k, 3) float
        Start (warm start: the previous solution and its ``M x``).
    wcol : (k, 1) float
        ``system.weights[:, None]``.
    maxit : int
        Most CG steps.
    tol : float
        Stop when the residual is below ``tol`` times ``|b|``.
    cx : (k + q, 3) float, optional
        The system's solution for ``xq / W``; updated alongside (each preconditioner solve
        gives the solution for its residual, and all updates are linear), so that
        ``system.spline(cx)`` is the fitted spline without another solve.

    Returns
    -------
    (x, xq, cx)
        The solution, its ``M x`` and (None unless ``cx`` was given and the control points
        do not all coincide) its system solution.
    """

    def amul(v):
        return np.einsum("kij,kj->ki", am, v)

    r = b - (xq - wcol * x + amul(x))
    bn = float(np.sqrt(np.sum(b * b))) or 1.0
    z, cr = system.fitted_displacement(r / wcol, with_coef=True)
    if cr is None:  # the control points all coincide: no system solution to track
        cx = None
    pv, pq = z.copy(), r.copy()
    cp = cr
    rz = float(np.sum(r * z))
    for _ in range(maxit):
        hp = pq - wcol * pv + amul(pv)
        php = float(np.sum(pv * hp))
        if not php > 0:
            break
        alpha = rz / php
        x = x + alpha * pv
        xq = xq + alpha * pq
        if cx is not None:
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
        if cx is not None:
            cp = cr + beta * cp
    return x, xq, cx


def matched_rms(prob: Problem, cur_src: np.ndarray, p: ElasticParams) -> tuple[float, float, float]:
    """(RMS, kept fraction, cutoff) of the trimmed symmetric matches at ``cur_src``.

    The same kind of matches the fit uses (closest points both ways, normal-compatible,
    trimmed by the robust cutoff), from the atlas samples to every patient vertex and from
    the patient samples to every atlas vertex, so the sampling does not inflate it."""
    d_f, j_f = nearest(prob.t_tree, cur_src[prob.s_idx])
    d_r, j_r = nearest(surface_tree(cur_src), prob.t_pts)
    d = np.concatenate([d_f[prob.facing(prob.s_idx, j_f)], d_r[prob.facing(j_r, prob.t_idx)]])
    cut = trim_cutoff(d, p)
    kept = d[d <= cut]
    rms = float(np.sqrt(np.mean(kept**2))) if len(kept) else float("nan")
    return rms, len(kept) / max(1, len(d_f) + len(d_r)), cut

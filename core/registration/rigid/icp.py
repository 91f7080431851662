"""The ICP machinery: a pose with its statistics
(:class:`atlasseg.core.registration.rigid.icp.State`) and the registration problem
(:class:`atlasseg.core.registration.rigid.icp.Problem`): the two clouds, their KD-trees,
samples at three levels and normals, the scale pre-estimate, matching and trimming, the
closed-form update (one start or a batch of starts at once) and the accelerated ICP run.

The pose maps source to target: ``x' = s R x + t``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from atlasseg.core.errors import RegistrationError
from atlasseg.core.geometry import check_faces, check_normals, surface_tree
from atlasseg.core.registration.rigid.matching import Pairs, keep_batch, matching_cloud
from atlasseg.core.registration.rigid.normals import Normals
from atlasseg.core.registration.rigid.params import RigidParams
from atlasseg.core.registration.rigid.sampling import subsample, validate_cloud, vertex_spacing
from atlasseg.core.registration.rigid.transforms import (
    matrix_to_quaternion,
    quaternion_to_matrix,
    similarity_batch,
    similarity_from_correspondences,
)
from atlasseg.core.threads import kdtree_workers


@dataclass
class State:
    """A pose ``x' = s R x + t`` (``R`` (3, 3), ``t`` (3,)) and the statistics of the run
    that reached it: the trimmed RMS, the ranking score, the inlier fraction, iterations,
    convergence, whether the scale ended on a bound, and the cached pose-check stats."""

    R: np.ndarray
    t: np.ndarray
    s: float
    rms: float = math.inf
    score: float = math.inf
    inlier_fraction: float = 0.0
    iterations: int = 0
    converged: bool = False
    at_bound: bool = False
    checked: dict = field(default_factory=dict, repr=False)  # level -> pose-check stats

    def copy(self, iterations: int = 0) -> State:
        """The same pose, with fresh statistics."""
        return State(R=self.R, t=self.t, s=self.s, iterations=iterations)


class Problem:
    """The two clouds (specks left out), their trees, samples and normals, the scale
    pre-estimate, the trimming rules and the ICP runs.

    Parameters
    ----------
    src, tgt : (n, 3), (m, 3) float64
        The source and target clouds the matching uses.
    params : RigidParams
    rng : numpy Generator
        Draws the samples (the only randomness of the stage).
    normals : ((n, 3) or None, (m, 3) or None)
        Vertex normals of the two clouds where known (else estimated where needed).
    """

    def __init__(
        self,
        src,
        tgt,
        params: RigidParams,
        rng: np.random.Generator,
        normals: tuple[np.ndarray | None, np.ndarray | None] = (None, None),
    ):
        self.src, self.tgt, self.params, self.rng = src, tgt, params, rng
        self.s_idx = subsample(src, int(params.n_samples), rng)
        self.t_idx = subsample(tgt, int(params.n_samples), rng)
        full_s = self._build_trees()
        self.c_s = src[self.s_idx].mean(axis=0)
        self.c_t = tgt[self.t_idx].mean(axis=0)
        self.r_s = math.sqrt(float(((src[self.s_idx] - self.c_s) ** 2).sum(axis=1).mean()))
        self.r_t = math.sqrt(float(((tgt[self.t_idx] - self.c_t) ** 2).sum(axis=1).mean()))
        self.with_scale = params.scale is not False
        self.s0 = self.r_t / self.r_s if self.with_scale else 1.0
        self.bounds = (params.scale_bounds[0] * self.s0, params.scale_bounds[1] * self.s0)
        # typical vertex spacing of each tree: the floor of the outlier cutoff
        self.spacing = {
            key: tuple(vertex_spacing(tree, rng) if tree is not None else 0.0 for tree in pair)
            for key, pair in self.trees.items()
        }
        #: level -> per cloud, the octant of each sampled point (see the pose check)
        self.octant_cache: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        #: what the verdict computes once per problem (the target's orientation)
        self.verdict_cache: dict[str, float] = {}
        k = int(params.check.normal_neighbours)
        self.normals = (
            Normals(src, full_s if full_s is not None else surface_tree(src), normals[0], k),
            Normals(tgt, self.trees["full"][0], normals[1], k),
        )
        self.levels = self._build_levels()

    def _build_trees(self):
        """The KD-trees of the full clouds for accurate matches, and of the samples for the
        coarse level (queries far from a big cloud are slow, and wrong poses put them far;
        the balanced default tree answers such far queries faster). Returns the source's
        full tree (None unless symmetric)."""
        src, tgt, symmetric = self.src, self.tgt, self.params.symmetric
        full_s = surface_tree(src) if symmetric else None
        self.trees = {
            "full": (surface_tree(tgt), full_s),
            "sample": (
                cKDTree(tgt[self.t_idx]),
                cKDTree(src[self.s_idx]) if symmetric else None,
            ),
        }
        self.tree_index = {"full": (None, None), "sample": (self.t_idx, self.s_idx)}
        return full_s

    def _build_levels(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Sample indices (source, target) per level: the samples ("full"), and spatially
        even subsets of them ("medium", "coarse")."""
        params, src, tgt = self.params, self.src, self.tgt
        levels = {"full": (self.s_idx, self.t_idx)}
        search = params.search
        for name, size in (("medium", search.medium_samples), ("coarse", search.coarse_samples)):
            n_l = min(int(size), int(params.n_samples))
            levels[name] = (
                self.s_idx[subsample(src[self.s_idx], n_l, self.rng)],
                self.t_idx[subsample(tgt[self.t_idx], n_l, self.rng)],
            )
        return levels

    def start(self, R: np.ndarray, factor: float = 1.0) -> State:
        """The pose with rotation ``R`` and ``factor`` times the pre-estimated scale that
        maps the source centroid onto the target's."""
        lo, hi = self.bounds
        s = min(max(factor * self.s0, lo), hi) if self.with_scale else 1.0
        return State(R=R, t=self.c_t - s * (R @ self.c_s), s=s)

    # -- correspondences ----------------------------------------------------------------
    def match(self, st: State, level: str, only: str | None = None) -> list[Pairs]:
        """Correspondences in each direction (source->target first).

        ``only="target"`` matches target->source only (the target is taken to be a part of
        the source), ``only="source"`` source->target only; ``None`` both (if symmetric).
        """
        s_idx, t_idx = self.levels[level]
        which = "sample" if level == "coarse" else "full"
        tree_t, tree_s = self.trees[which]
        map_t, map_s = self.tree_index[which]
        gap_t, gap_s = self.spacing[which]
        pairs = []
        if only != "target":
            s_pts = self.src[s_idx]
            d1, i1 = tree_t.query(s_pts @ (st.s * st.R).T + st.t, workers=kdtree_workers(len(s_idx)))
            i1 = map_t[i1] if map_t is not None else i1
            pairs.append(Pairs(s_pts, self.tgt[i1], d1, gap_t, s_idx, i1))
        if only != "source" and tree_s is not None:
            t_pts = self.tgt[t_idx]
            d2, i2 = tree_s.query(((t_pts - st.t) @ st.R) / st.s, workers=kdtree_workers(len(t_idx)))
            i2 = map_s[i2] if map_s is not None else i2
            pairs.append(Pairs(self.src[i2], t_pts, d2 * st.s, gap_s * st.s, i2, t_idx))
        return pairs

    def evaluate(self, pairs: list[Pairs]) -> tuple[list[np.ndarray], float, float, float]:
        """Masks used by the update, the RMS over them, the inlier fraction, and the score.

        Each direction keeps its ``trim_fraction`` closest correspondences that are within
        ``max_distance`` and within ``trim.median_cutoff`` times the smaller of the two
        median distances (but never less than that many vertex spacings of the searched
        cloud). When one cloud is a part of the other, the direction from the part to the
        whole has the small median, and the cutoff then drops the unmatched remainder from
        the other.

        The score (used to rank candidate poses) is ``rms / inlier_fraction**score_power``,
        so that a pose does not win by matching only a small part well (as in Chetverikov's
        trimmed ICP).
        """
        trim = self.params.trim
        ref = min(float(np.median(p.d)) for p in pairs)
        masks, sq, cnt, total = [], 0.0, 0, 0
        for p in pairs:
            cutoff = np.array([trim.median_cutoff * max(ref, p.gap)])
            m = keep_batch(p.d[None], float(self.params.trim_fraction), cutoff, self.params.max_distance)[0]
            masks.append(m)
            sq += float((p.d[m] ** 2).sum())
            cnt += int(m.sum())
            total += len(p.d)
        rms = math.sqrt(sq / cnt) if cnt else math.inf
        fraction = cnt / max(total, 1)
        score = rms / max(fraction, 1e-9) ** trim.score_power
        return masks, rms, fraction, score

    def update(self, st: State, pairs: list[Pairs], masks, with_scale: bool) -> State:
        """The closed-form pose of the kept pairs (each direction weighs the same)."""
        if sum(int(m.sum()) for m in masks) < 3:
            return st
        src = np.concatenate([p.src[m] for p, m in zip(pairs, masks)])
        dst = np.concatenate([p.dst[m] for p, m in zip(pairs, masks)])
        w = np.concatenate([np.full(int(m.sum()), 1.0 / max(int(m.sum()), 1)) for m in masks])
        R, t, s = similarity_from_correspondences(src, dst, w, with_scale=with_scale)
        at_bound = False
        if with_scale:
            lo, hi = self.bounds
            if s < lo or s > hi:
                s = float(min(max(s, lo), hi))
                at_bound = True
                wn = w / w.sum()
                t = wn @ dst - s * (R @ (wn @ src))
        return State(R=R, t=t, s=s, iterations=st.iterations, at_bound=at_bound)

    # -- every start at once ------------------------------------------------------------
    def coarse_batch(self, starts: list[State], n_iter: int, only: str | None = None):
        """Plain ICP from every start together on the coarse samples: one KD-tree query per
        direction and iteration for all starts still moving (a converged start is not
        matched again), the closed form as a batch. Returns the states, each with the
        rms/score of its own final transform."""
        R = np.stack([st.R for st in starts])
        t = np.stack([st.t for st in starts])
        s = np.array([st.s for st in starts], dtype=np.float64)
        K, tol = len(starts), float(self.params.tolerance)
        active, converged, bound = np.ones(K, bool), np.zeros(K, bool), np.zeros(K, bool)
        prev, iters = np.full(K, np.inf), np.zeros(K, dtype=np.int64)
        rms, frac, score = np.full(K, np.inf), np.full(K, np.inf), np.full(K, np.inf)
        for k in range(n_iter + 1):
            idx = np.flatnonzero(active)  # every row below is one of these starts
            src, dst, dist, gaps = self._match_batch(R[idx], t[idx], s[idx], only)
            masks, r_k, f_k, sc_k = self._evaluate_batch(dist, gaps)
            rms[idx], frac[idx], score[idx] = r_k, f_k, sc_k
            p_k = prev[idx]
            done = (r_k <= 1e-12 * self.r_t) | (np.isfinite(p_k) & (np.abs(p_k - r_k) <= tol * np.maximum(p_k, 1e-300)))
            converged[idx[done]] = True
            active[idx[done]] = False
            if k == n_iter or not active.any():
                break
            prev[idx[~done]] = r_k[~done]
            state = (R[idx], t[idx], s[idx], bound[idx], iters[idx])
            R[idx], t[idx], s[idx], bound[idx], iters[idx] = self._update_batch(src, dst, masks, state, ~done)
        return [
            State(
                R=R[j],
                t=t[j],
                s=float(s[j]),
                rms=float(rms[j]),
                score=float(score[j]),
                inlier_fraction=float(frac[j]),
                iterations=int(iters[j]),
                converged=bool(converged[j]),
                at_bound=bool(bound[j]),
            )
            for j in range(K)
        ]

    def _match_batch(self, R: np.ndarray, t: np.ndarray, s: np.ndarray, only: str | None):
        """:meth:`atlasseg.core.registration.rigid.icp.Problem.match` on the coarse samples
        for K poses ``R`` (K, 3, 3), ``t`` (K, 3), ``s`` (K,) at once, with the approximate
        search of ``search.coarse_eps``.

        Returns, per direction (source->target first), lists of the paired points src, dst
        (K, n, 3), the distances (K, n) in target units and the vertex spacings (K,)."""
        s_idx, t_idx = self.levels["coarse"]
        tree_t, tree_s = self.trees["sample"]
        map_t, map_s = self.tree_index["sample"]
        gap_t, gap_s = self.spacing["sample"]
        S, T = self.src[s_idx], self.tgt[t_idx]
        K, eps = len(R), float(self.params.search.coarse_eps)
        src, dst, dist, gaps = [], [], [], []
        if only != "target":
            X = np.matmul(S, (s[:, None, None] * R).transpose(0, 2, 1)) + t[:, None]  # BLAS: 3x einsum's speed
            d1, i1 = tree_t.query(X.reshape(-1, 3), eps=eps, workers=kdtree_workers(X.size // 3))
            src.append(np.broadcast_to(S, X.shape))
            dst.append(self.tgt[map_t[i1]].reshape(X.shape))
            dist.append(d1.reshape(K, -1))
            gaps.append(np.full(K, gap_t))
        if only != "source" and tree_s is not None:
            Y = np.matmul(T[None] - t[:, None], R) / s[:, None, None]
            d2, i2 = tree_s.query(Y.reshape(-1, 3), eps=eps, workers=kdtree_workers(Y.size // 3))
            src.append(self.src[map_s[i2]].reshape(Y.shape))
            dst.append(np.broadcast_to(T, Y.shape))
            dist.append(d2.reshape(K, -1) * s[:, None])
            gaps.append(gap_s * s)
        return src, dst, dist, gaps

    def _evaluate_batch(self, dist, gaps):
        """:meth:`atlasseg.core.registration.rigid.icp.Problem.evaluate` for K poses at
        once: masks, rms, fraction and score, each (K,)."""
        trim = self.params.trim
        ref = np.min(np.stack([np.median(d, axis=1) for d in dist]), axis=0)
        masks, sq, cnt, total = [], 0.0, 0, 0
        for d, gap in zip(dist, gaps):
            m = keep_batch(
                d,
                float(self.params.trim_fraction),
                trim.median_cutoff * np.maximum(ref, gap),
                self.params.max_distance,
            )
            masks.append(m)
            sq = sq + (d**2 * m).sum(axis=1)
            cnt = cnt + m.sum(axis=1)
            total += d.shape[1]
        rms = np.where(cnt > 0, np.sqrt(sq / np.maximum(cnt, 1)), np.inf)
        fraction = cnt / max(total, 1)
        return masks, rms, fraction, rms / np.maximum(fraction, 1e-9) ** trim.score_power

    def _update_batch(self, src, dst, masks, state, active):
        """One closed-form step for the ``active`` poses of ``state = (R, t, s, bound, it)``."""
        R, t, s, bound, iters = (np.array(v, copy=True) for v in state)
        counts = [m.sum(axis=1) for m in masks]
        w = np.concatenate([m / np.maximum(c, 1)[:, None] for m, c in zip(masks, counts)], axis=1)
        ok = active & (sum(counts) >= 3)
        if not ok.any():
            return R, t, s, bound, iters
        R_n, mu_s, mu_d, s_n = similarity_batch(
            np.concatenate(src, axis=1)[ok], np.concatenate(dst, axis=1)[ok], w[ok], self.with_scale
        )
        if self.with_scale:
            lo, hi = self.bounds
            bound[ok] = (s_n < lo) | (s_n > hi)
            s_n = np.clip(s_n, lo, hi)
        R[ok], s[ok] = R_n, s_n
        t[ok] = mu_d - s_n[:, None] * np.einsum("kij,kj->ki", R_n, mu_s)
        iters[ok] += 1
        return R, t, s, bound, iters

    # -- registration state as a vector, for the extrapolation --------------------------
    def _vec(self, st: State, ref: np.ndarray | None) -> np.ndarray:
        """[q (4), log s, image of the source centroid / target radius (3)]."""
        q = matrix_to_quaternion(st.R)
        if ref is not None and q @ ref[:4] < 0:
            q = -q
        m = st.s * (st.R @ self.c_s) + st.t
        return np.concatenate([q, [math.log(st.s)], m / self.r_t])

    def _from_vec(self, v: np.ndarray) -> State:
        R = quaternion_to_matrix(v[:4])
        s = math.exp(float(v[4]))
        t = v[5:] * self.r_t - s * (R @ self.c_s)
        return State(R=R, t=t, s=s)

    def _stretch(self, st: State, new: State, prev_delta, alpha: float):
        """Besl & McKay's extrapolation: (next state, fallback or None, delta, alpha)."""
        search = self.params.search
        v0 = self._vec(st, None)
        delta = self._vec(new, v0) - v0
        norm = float(np.linalg.norm(delta))
        if (
            prev_delta is not None
            and norm > 0
            and delta @ prev_delta > search.accel_cos * norm * float(np.linalg.norm(prev_delta))
        ):
            alpha = min(2.0 * alpha, search.accel_max)
        else:
            alpha = 1.0
        if alpha > 1.0 and not new.at_bound:
            trial = self._from_vec(v0 + alpha * delta)
            lo, hi = self.bounds
            if not (self.with_scale and not (lo <= trial.s <= hi)):
                trial.iterations = new.iterations
                return trial, new, delta, alpha
        return new, None, delta, alpha

    def icp(
        self,
        st: State,
        n_iter: int,
        *,
        level: str,
        with_scale: bool | None = None,
        only: str | None = None,
    ):
        """Run up to ``n_iter`` updates from ``st``; a generator yielding after each, returns
        the final state (whose rms/score describe its own transform).

        Accelerated as Besl & McKay suggest: while successive steps point the same way, the
        step is stretched (doubling, up to ``search.accel_max`` times); an extrapolated pose
        that raises the RMS is replaced by the plain ICP step. Point-to-point ICP otherwise
        creeps along sliding directions (a cropped skull slides in its own bowl).
        """
        with_scale = self.with_scale if with_scale is None else with_scale
        tol = float(self.params.tolerance)
        prev, alpha, prev_delta, fallback = math.inf, 1.0, None, None
        for k in range(n_iter + 1):
            pairs = self.match(st, level, only)
            masks, rms, frac, score = self.evaluate(pairs)
            if fallback is not None:
                if rms > prev:
                    st, alpha, prev_delta = fallback, 1.0, None
                    pairs = self.match(st, level, only)
                    masks, rms, frac, score = self.evaluate(pairs)
                fallback = None
            st.rms, st.score, st.inlier_fraction = rms, score, frac
            exact = rms <= 1e-12 * self.r_t  # noise-free data: the RMS only jitters at 0
            if exact or (prev < math.inf and abs(prev - rms) <= tol * max(prev, 1e-300)):
                st.converged = True
                return st
            if k == n_iter:
                return st
            prev = rms
            new = self.update(st, pairs, masks, with_scale)
            new.iterations = st.iterations + 1
            st, fallback, prev_delta, alpha = self._stretch(st, new, prev_delta, alpha)
            yield k


def prepare(
    source, target, params: RigidParams, source_faces=None, target_faces=None, target_normals=None
) -> tuple[Problem, list[int]]:
    """The checked clouds without their specks as a
    :class:`atlasseg.core.registration.rigid.icp.Problem`, and how many vertices of each
    (source, target) the matching keeps.

    Parameters
    ----------
    source, target : (n, 3), (m, 3) float
    params : RigidParams
    source_faces, target_faces : (f, 3) int or None
    target_normals : (m, 3) float or None

    Raises
    ------
    RegistrationError
        On degenerate clouds, faces out of range or normals of the wrong shape.
    """
    src = validate_cloud(source, "source")
    tgt = validate_cloud(target, "target")
    faces = tuple(
        None if f is None else check_faces(f, len(pts), f"{name} faces", error=RegistrationError)
        for f, pts, name in ((source_faces, src, "source"), (target_faces, tgt, "target"))
    )
    if target_normals is not None:
        target_normals = check_normals(target_normals, tgt, "target normals", "target point", error=RegistrationError)
    trim, chk = params.trim, params.check
    (s_cloud, s_normals, s_kept), (t_cloud, t_normals, t_kept) = (
        matching_cloud(pts, f, given, trim.speck_fraction, chk.normal_passes)
        for pts, f, given in zip((src, tgt), faces, (None, target_normals))
    )
    rng = np.random.default_rng(int(params.seed))
    return Problem(s_cloud, t_cloud, params, rng, (s_normals, t_normals)), [s_kept, t_kept]


def drain(gen, make_event=None):
    """``yield from`` an ICP run, turning its step numbers into Progress events (or none)."""
    while True:
        try:
            k = next(gen)
        except StopIteration as stop:
            return stop.value
        if make_event is not None:
            yield make_event(k)

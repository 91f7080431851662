"""The global start and the refinement of the rigid stage.

The scale is pre-estimated from the RMS radii. Up to 24 initial poses are built in the
principal-axis frames of the two clouds (the proper rotations of the octahedral group, never
a reflection); all get a short ICP together, the best few a longer one, ending early when
one is clearly right. When the best still fails the pose check, the search goes on on the
target's largest piece when the rest is large (objects that are not skull), and rotations
spread evenly over SO(3) are tried, first as if the target were a part of the source (its
centroid at several points of the source, several scales) unless it looks whole (its shape
that of the source, and the best principal-axis pose covering much of it). The best pose is refined
fully, polished one-way when the target is a part of the source, and its scale set to 1
under ``scale="auto"`` when it is that close.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from atlasseg.core.progress import Progress
from atlasseg.core.registration.rigid.icp import Problem, State, drain
from atlasseg.core.registration.rigid.params import STAGE
from atlasseg.core.registration.rigid.transforms import principal_frame, quaternion_to_matrix
from atlasseg.core.registration.rigid.verdict import inlier_fractions, loose, pose_reasons


def octahedral_rotations() -> list[np.ndarray]:
    """The 24 proper rotations that map coordinate axes to coordinate axes.

    Ordered: the 4 sign flips of the axes in place first (the poses that match principal
    axes of equal rank), then the permutations.
    """
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            G = np.zeros((3, 3))
            G[np.arange(3), perm] = signs
            if np.linalg.det(G) > 0:
                out.append(G)
    return out


def spread_quaternions(n: int) -> np.ndarray:
    """(n, 4) unit quaternions evenly spread over SO(3) (super-Fibonacci, Alexa 2022)."""
    phi = math.sqrt(2.0)
    psi = 1.533751168755204288118041
    i = np.arange(n) + 0.5
    r = np.sqrt(i / n)
    big = np.sqrt(1.0 - i / n)
    alpha = 2.0 * np.pi * i / phi
    beta = 2.0 * np.pi * i / psi
    q = np.stack([big * np.cos(beta), r * np.sin(alpha), r * np.cos(alpha), big * np.sin(beta)], 1)
    return q


def principal_rotations(prob: Problem) -> list[np.ndarray]:
    """The initial rotations: principal-axis frames matched by the octahedral group (the 4
    axis-sign flips first), or the identity without ``global_init``."""
    params = prob.params
    if not params.global_init:
        return [np.eye(3)]
    E_s = principal_frame(prob.src[prob.s_idx])
    E_t = principal_frame(prob.tgt[prob.t_idx])
    return [E_t @ G @ E_s.T for G in octahedral_rotations()[: int(params.n_candidates)]]


def rotation_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """The angle (degrees) of the rotation between two (3, 3) rotations."""
    c = (float(np.trace(Ra @ Rb.T)) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def search_poses(
    prob: Problem,
    poses,
    f0: float,
    f1: float,
    label: str,
    *,
    only: str | None = None,
    keep: int | None = None,
):
    """Short ICP from every start (a State, or a (rotation, scale factor) pair for
    :meth:`atlasseg.core.registration.rigid.icp.Problem.start`) together, then longer runs from the
    best few until one is clearly right; returns (best state, ranking margin: the best
    short-run score in another basin, over 20 degrees away, over the best short-run score).

    With ``only``, the ICP runs match in that one direction (see
    :meth:`atlasseg.core.registration.rigid.icp.Problem.match`), and the results are ranked
    by the score of both directions."""
    search = prob.params.search
    keep = int(search.medium_keep) if keep is None else keep
    f_mid = f0 + 0.75 * (f1 - f0)
    starts = [p if isinstance(p, State) else prob.start(*p) for p in poses]
    coarse = prob.coarse_batch(starts, int(search.coarse_iterations), only)
    order = sorted(range(len(coarse)), key=lambda j: coarse[j].score)[:keep]
    yield Progress(STAGE, f_mid, f"{label}: {len(coarse)} short runs, best rms {coarse[order[0]].rms:.4g}")
    medium = []
    for rank, j in enumerate(order):
        st = yield from drain(prob.icp(coarse[j].copy(), int(search.medium_iterations), level="medium", only=only))
        if only is not None:
            _, st.rms, st.inlier_fraction, st.score = prob.evaluate(prob.match(st, "medium"))
        medium.append(st)
        yield Progress(
            STAGE,
            f_mid + (f1 - f_mid) * (rank + 1) / len(order),
            f"{label}: refining the best {rank + 1}/{len(order)}",
        )
        if clearly_right(prob, st):  # early exit: this start is clearly the one
            break
    best = min(medium, key=lambda st: st.score)
    # how clear the ranking of the short runs was: the best score of a run that ended in
    # another basin (over 20 degrees away) over the best score of all
    others = [c.score for c in coarse if rotation_deg(c.R, best.R) > 20.0]
    margin = min(others) / max(min(c.score for c in coarse), 1e-300) if others else math.inf
    return best, margin


def clearly_right(prob: Problem, st: State) -> bool:
    """The pose passes the check with at least ``search.accept_fraction`` inliers."""
    if loose(prob, st):
        return False
    return max(f for f, _ in inlier_fractions(prob, st, "medium")) >= prob.params.search.accept_fraction


def better(prob: Problem, a: State, b: State) -> State:
    """The pose that passes the check if only one does, the lower score if both do, and
    if neither does the lower score of the target->source matches alone
    (:func:`atlasseg.core.registration.rigid.global_search.part_score`: the score of both
    directions punishes a partial target for the parts of the source it lacks)."""
    la, lb = bool(loose(prob, a)), bool(loose(prob, b))
    if la != lb:
        return b if la else a
    if la and prob.params.symmetric:
        return b if part_score(prob, b) < part_score(prob, a) else a
    return b if b.score < a.score else a


def part_score(prob: Problem, st: State) -> float:
    """The ranking score of the pose ``st`` from its target->source matches alone (medium
    level): the target taken as a part of the source."""
    return prob.evaluate(prob.match(st, "medium", only="target"))[3]


def part_anchors(prob: Problem, k: int) -> np.ndarray:
    """(k + 1, 3) source points where the part search puts the target's centroid: the
    source's centroid and ``k`` farthest-point samples of its coarse sample, each halfway to
    the centroid (a part's centroid lies between the whole's surface and its centre)."""
    pts = prob.src[prob.levels["coarse"][0]]
    c = prob.c_s
    picked = [int(np.argmax(((pts - c) ** 2).sum(axis=1)))]
    d = ((pts - pts[picked[0]]) ** 2).sum(axis=1)
    for _ in range(k - 1):
        picked.append(int(np.argmax(d)))
        d = np.minimum(d, ((pts - pts[picked[-1]]) ** 2).sum(axis=1))
    return np.vstack([c, c + 0.5 * (pts[picked[:k]] - c)])


def at_anchor(prob: Problem, R: np.ndarray, factor: float, anchor: np.ndarray) -> State:
    """The pose with rotation ``R`` and ``factor`` times the scale pre-estimate that maps
    the source point ``anchor`` (3,) onto the target's centroid."""
    st = prob.start(R, factor)
    st.t = prob.c_t - st.s * (R @ anchor)
    return st


def rescored(prob: Problem, st: State) -> State:
    """The pose ``st`` with the medium-level rms and score of ``prob`` (another problem's
    pose: the same source and target frames)."""
    out = st.copy(st.iterations)
    _, out.rms, out.inlier_fraction, out.score = prob.evaluate(prob.match(out, "medium"))
    return out


def global_search(prob: Problem, piece=None):
    """The best initial pose: principal-axis starts; if none passes the pose check, the
    same on the target's largest piece (``piece()``: its problem, or None) and spread
    rotations. Returns (state, starts tried, ranking margin of the principal-axis starts
    (see :func:`atlasseg.core.registration.rigid.global_search.search_poses`), explored,
    the problem the pose was found on: ``prob`` or the piece's)."""
    rotations = principal_rotations(prob)
    if len(rotations) == 1:
        return prob.start(rotations[0]), 1, math.inf, False, prob
    best, margin = yield from search_poses(prob, [(R, 1.0) for R in rotations], 0.0, 0.45, "principal-axis pose")
    if not loose(prob, best):
        return best, len(rotations), margin, False, prob
    # Objects that are not the skull (a head holder, a table) move the centroid, the radius
    # and the principal axes: when the target falls into pieces, search on the largest.
    sub = piece() if piece is not None else None
    if sub is not None:
        found, _ = yield from search_poses(
            sub, [(R, 1.0) for R in principal_rotations(sub)], 0.45, 0.5, "principal-axis pose (largest piece)"
        )
        best = better(sub, rescored(sub, best), found)
        if not loose(sub, best):
            return best, len(rotations), margin, True, sub
    on = sub if sub is not None else prob
    best = yield from spread_search(on, best)
    return best, len(rotations), margin, True, on


def shape_gap(prob: Problem) -> float:
    """How far the target's shape is from the source's, whatever their poses and units: the
    largest difference between the two clouds' samples, each in units of its own RMS radius,
    in the 5%, 10%, ..., 95% quantiles of the distance from the centroid and in the principal
    extents (square roots of the eigenvalues of the covariance, sorted).

    Measured against the bundled atlas: whole skulls (deformed, without the mandible, cut
    at the maxilla, synthetic CTs) 0.01-0.15; a face alone 0.23-0.33, half or a third of a
    skull 0.23-0.31 (or principal extents 0.25-0.7 off)."""
    signatures = []
    for pts, c, r in ((prob.src[prob.s_idx], prob.c_s, prob.r_s), (prob.tgt[prob.t_idx], prob.c_t, prob.r_t)):
        y = (pts - c) / max(r, 1e-300)
        radial = np.quantile(np.sqrt((y**2).sum(axis=1)), np.linspace(0.05, 0.95, 19))
        extents = np.sqrt(np.clip(np.linalg.eigvalsh(y.T @ y / len(y)), 0.0, None))
        signatures.append(np.r_[radial, extents])
    return float(np.abs(signatures[0] - signatures[1]).max())


def looks_whole(prob: Problem, best: State) -> bool:
    """The target is taken as the whole of the source, not a part of it whose centroid and
    RMS radius mislead the pre-estimates (so the part search is not needed): its shape is
    within ``search.whole_shape`` of the source's
    (:func:`atlasseg.core.registration.rigid.global_search.shape_gap`) *and* the best
    principal-axis pose ``best`` (the centroids together, the pre-estimated scale) already
    has at least ``search.whole_coverage`` of the target's sampled points (medium level) as
    inliers of the pose check. Measured: whole skulls whose principal-axis poses all
    fail the check 0.37-0.47; a face alone, the bottom, back half or back third of a
    skull 0.07-0.18."""
    search = prob.params.search
    if shape_gap(prob) > search.whole_shape:
        return False
    return inlier_fractions(prob, best, "medium")[-1][0] >= search.whole_coverage


def spread_search(prob: Problem, best: State):
    """Rotations spread evenly over SO(3), first (unless the target looks whole, see
    :func:`atlasseg.core.registration.rigid.global_search.looks_whole`) as if the target
    were a part of the source (at several scales, its centroid at several points of the
    source), then (if still failing the pose check) both ways; returns the better of these
    and ``best``."""
    params, search = prob.params, prob.params.search
    # The principal axes of a partial cloud (a cropped skull) can be far from those of
    # the whole, so that no principal-axis pose is within ICP's reach (~30 degrees).
    rots = [quaternion_to_matrix(q) for q in spread_quaternions(int(search.spread_rotations))]
    if params.symmetric and looks_whole(prob, best):
        yield Progress(STAGE, 0.5, "the target looks whole (its shape, and the principal-axis pose covers it)")
    elif params.symmetric:
        # first as if the target were a part of the source (a cropped patient against a
        # whole atlas): matching only from the target, the unmatched rest of the source
        # cannot pull the scale down while the pose is still far off
        anchors = part_anchors(prob, int(search.part_anchors))
        starts = [at_anchor(prob, R0, f, a) for a in anchors for f in search.part_scales for R0 in rots]
        other, _ = yield from search_poses(
            prob, starts, 0.5, 0.6, "spread pose (part)", only="target", keep=int(search.spread_keep)
        )
        best = better(prob, rescored(prob, best), other)
    if not params.symmetric or loose(prob, best):
        factors = search.spread_scales if prob.with_scale else (1.0,)
        other, _ = yield from search_poses(prob, [(R0, f) for f in factors for R0 in rots], 0.6, 0.7, "spread pose")
        best = better(prob, best, other)
    return best


def target_is_part(prob: Problem, st: State, level: str = "full") -> bool:
    """The target->source median distance is under 1 / ``trim.part_ratio`` of the
    other's and at least ``trim.min_overlap`` of the source points have a match."""
    pairs = prob.match(st, level)
    if len(pairs) != 2:
        return False
    trim = prob.params.trim
    m_src, m_tgt = (float(np.median(p.d)) for p in pairs)
    cutoff = trim.median_cutoff * max(m_tgt, pairs[0].gap)
    overlap = float((pairs[0].d <= cutoff).mean())
    return m_src > trim.part_ratio * m_tgt and overlap >= trim.min_overlap


def refine(prob: Problem, best: State):
    """Full refinement, the one-way polish of a target that is a part of the source (kept
    unless the verdict fails it and not the two-way pose), and
    the scale set to 1 under ``scale="auto"``; returns (state, notes for the message)."""
    params, notes = prob.params, []
    kmax = int(params.max_iterations)
    st = yield from drain(
        prob.icp(best.copy(), kmax, level="full"),
        lambda k: Progress(STAGE, 0.7 + 0.28 * min(1.0, (k + 1) / kmax), f"refining: step {k + 1}"),
    )
    if params.symmetric and target_is_part(prob, st):
        # The target is a part of the source (a cropped patient): the source->target pairs
        # near the rim of the part pull the source into it (the scale shrinks). Matching
        # only from the part to the whole has no such bias; polish the pose that way.
        # It is kept unless the verdict's pose rules fail it and not the two-way pose.
        polished = yield from drain(prob.icp(st.copy(st.iterations), kmax, level="full", only="target"))
        if not loose(prob, polished, "full") and (not pose_reasons(prob, polished) or pose_reasons(prob, st)):
            st = polished
            notes.append("target is a part of the source, polished one-way")
    if params.scale == "auto" and abs(st.s - 1.0) <= params.check.auto_scale_tolerance:
        fixed = State(R=st.R, t=st.t + (st.s - 1.0) * (st.R @ prob.c_s), s=1.0)
        fixed = yield from drain(prob.icp(fixed, kmax, level="full", with_scale=False))
        fixed.iterations += st.iterations
        notes.append(f"scale {st.s:.4f} ~ 1, fixed to 1")
        st = fixed
    return st, notes


def refine_found(prob: Problem, on: Problem, best: State):
    """:func:`atlasseg.core.registration.rigid.global_search.refine` of the pose ``best``
    found on ``on`` (``prob`` or the problem of the target's largest piece). A pose found on
    the piece is refined on the piece too (the rest of the target left out), and the better
    refinement on the piece wins; its statistics are those of the whole target. Returns
    (state, notes)."""
    st, notes = yield from refine(prob, best)
    if on is prob:
        return st, notes
    alt, alt_notes = yield from refine(on, best)
    two_way, on_piece = rescored(on, st), rescored(on, alt)
    if better(on, two_way, on_piece) is not on_piece:
        return st, notes
    st = State(R=alt.R, t=alt.t, s=alt.s, iterations=alt.iterations, converged=alt.converged)
    _, st.rms, st.inlier_fraction, st.score = prob.evaluate(prob.match(st, "full"))
    return st, [*alt_notes, "fitted to the target's largest piece (the rest left out)"]

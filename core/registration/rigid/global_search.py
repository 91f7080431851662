"""The global start and the refinement of the rigid stage.

The scale is pre-estimated from the RMS radii. Up to 24 initial poses are built in the
principal-axis frames of the two clouds (the proper rotations of the octahedral group, never
a reflection); all get a short ICP together, the best few a longer one, ending early when
one is clearly right. When the best still fails the pose check, rotations spread evenly over
SO(3) are tried, first as if the target were a part of the source. The best pose is refined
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
from atlasseg.core.registration.rigid.verdict import inlier_fractions, loose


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
    """Short ICP from every (rotation, scale factor) together, then longer runs from the
    best few until one is clearly right; returns (best state, ranking margin: the best
    short-run score in another basin, over 20 degrees away, over the best short-run score).

    With ``only``, the ICP runs match in that one direction (see
    :meth:`atlasseg.core.registration.rigid.icp.Problem.match`), and the results are ranked
    by the score of both directions."""
    search = prob.params.search
    keep = int(search.medium_keep) if keep is None else keep
    f_mid = f0 + 0.75 * (f1 - f0)
    coarse = prob.coarse_batch([prob.start(R, f) for R, f in poses], int(search.coarse_iterations), only)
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
    """The pose that passes the check if only one does, else the lower score."""
    la, lb = bool(loose(prob, a)), bool(loose(prob, b))
    if la != lb:
        return b if la else a
    return b if b.score < a.score else a


def global_search(prob: Problem):
    """The best initial pose: principal-axis starts, then spread rotations if none passes
    the pose check. Returns (state, starts tried, ranking margin of the principal-axis
    starts (see :func:`atlasseg.core.registration.rigid.global_search.search_poses`), explored)."""
    params, search = prob.params, prob.params.search
    rotations = principal_rotations(prob)
    if len(rotations) == 1:
        return prob.start(rotations[0]), 1, math.inf, False
    best, margin = yield from search_poses(prob, [(R, 1.0) for R in rotations], 0.0, 0.45, "principal-axis pose")
    # The principal axes of a partial cloud (a cropped skull) can be far from those of
    # the whole, so that no principal-axis pose is within ICP's reach (~30 degrees).
    # When the best pose still fails the check, try evenly spread rotations.
    if not loose(prob, best):
        return best, len(rotations), margin, False
    rots = [quaternion_to_matrix(q) for q in spread_quaternions(int(search.spread_rotations))]
    if params.symmetric:
        # first as if the target were a part of the source (a cropped patient against a
        # whole atlas): matching only from the target, the unmatched rest of the source
        # cannot pull the scale down while the pose is still far off
        poses = [(R0, f) for f in search.part_scales for R0 in rots]
        other, _ = yield from search_poses(
            prob,
            poses,
            0.45,
            0.6,
            "spread pose (part)",
            only="target",
            keep=int(search.spread_keep),
        )
        best = better(prob, best, other)
    if not params.symmetric or loose(prob, best):
        factors = search.spread_scales if prob.with_scale else (1.0,)
        other, _ = yield from search_poses(prob, [(R0, f) for f in factors for R0 in rots], 0.6, 0.7, "spread pose")
        best = better(prob, best, other)
    return best, len(rotations), margin, True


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
    """Full refinement, the one-way polish of a target that is a part of the source, and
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
        polished = yield from drain(prob.icp(st.copy(st.iterations), kmax, level="full", only="target"))
        if not loose(prob, polished, "full"):
            st = polished
            notes.append("target is a part of the source, polished one-way")
    if params.scale == "auto" and abs(st.s - 1.0) <= params.check.auto_scale_tolerance:
        fixed = State(R=st.R, t=st.t + (st.s - 1.0) * (st.R @ prob.c_s), s=1.0)
        fixed = yield from drain(prob.icp(fixed, kmax, level="full", with_scale=False))
        fixed.iterations += st.iterations
        notes.append(f"scale {st.s:.4f} ~ 1, fixed to 1")
        st = fixed
    return st, notes

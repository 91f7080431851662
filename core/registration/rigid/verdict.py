"""The pose check of the search and the verdict of the rigid stage.

The verdict, in one sentence: *a rigid fit is called failed when, in some region of the scan
or of the atlas, the two surfaces come close without lying on each other (under 27% of the
nearby points match), when under 30% of both the scan and the atlas is matched, or when the
matched surfaces face opposite ways (a mirrored atlas); parts missing from the scan and
objects in it that are not skull (a head holder, a table) do not count against a fit.*

In detail (:func:`atlasseg.core.registration.rigid.verdict.agreement`): a sampled point is an
inlier when it lies within ``check.verdict_radius`` inlier radii of the other surface with
normals agreeing to ``check.normal_cos`` (either orientation). In each direction (atlas ->
scan, scan -> atlas) and in every octant of the cloud's own principal frame, at least
``check.min_agreement`` of the points within ``check.verdict_near`` of those radii of the
other surface must be inliers: a right fit's surfaces coincide wherever they meet, a wrong
one's cross each other. A point far from the other surface (a part the scan lacks, a head
holder) is not judged. At least ``check.min_coverage`` of one cloud's points must be
inliers, and, both clouds being meshes, at least ``check.min_orientation`` of the inliers
must have normals pointing the same way (the scan's normals taken outward, the atlas's as
given). Measured on the fits of ``tests/verdict_cases.py`` (``python -m
benchmarks.bench_verdict``: 0 false alarms, 0 misses): right fits have an agreement of 0.40
or more on synthetic patients and CTs, 0.35 on another person's skull (0.30 as point clouds
with estimated normals), wrong ones 0.24 or less; a mirrored atlas has under 0.25 of its
inliers oriented alike, right fits 0.5 or more. A mirrored atlas cannot be told on a scan
whose normals are not consistently oriented (then right fits are only half alike too).
The verdict adds the failure rules of
:class:`atlasseg.core.registration.rigid.RigidCheck` on the fit itself (scale on its bound,
RMS, too few correspondences).

The search's pose check (:func:`atlasseg.core.registration.rigid.verdict.loose`) is
simpler: a pose passes when, in at least one direction, enough of the sampled points are
inliers all over the cloud (each octant of its own principal frame); it only ranks the
search's poses.
"""

from __future__ import annotations

import math

import numpy as np

from atlasseg.core.errors import RegistrationError
from atlasseg.core.registration.rigid.icp import Problem, State, prepare
from atlasseg.core.registration.rigid.params import RigidParams
from atlasseg.core.registration.rigid.transforms import principal_frame


def octants(prob: Problem, level: str) -> tuple[np.ndarray, np.ndarray]:
    """Per cloud, the octant (0..7, about its centroid in its principal frame) of each
    sampled point of ``level``: regions fixed to each cloud, whatever the pose."""
    if level not in prob.octant_cache:
        keys = []
        for pts in (prob.src[prob.levels[level][0]], prob.tgt[prob.levels[level][1]]):
            y = (pts - pts.mean(axis=0)) @ principal_frame(pts)
            keys.append((y[:, 0] > 0) * 4 + (y[:, 1] > 0) * 2 + (y[:, 2] > 0))
        prob.octant_cache[level] = (keys[0], keys[1])
    return prob.octant_cache[level]


def inlier_fractions(prob: Problem, st: State, level: str = "full") -> list[tuple[float, float]]:
    """Per direction, (inlier fraction, second-lowest octant rate).

    An inlier is a sampled point within ``check.inlier_radius`` of the target's RMS
    radius (at least ``check.inlier_spacings`` vertex spacings) of the other cloud whose
    normals agree to ``check.normal_cos`` (either orientation). The octant rate is the
    inlier fraction within one octant of the cloud's own principal frame (octants with
    under 3% of the points are left out): a right pose has inliers all over one of the
    clouds, a wrong pose that overlaps them in places leaves octants nearly empty."""
    if level in st.checked:
        return st.checked[level]
    chk = prob.params.check
    out = []
    keys = octants(prob, level)
    for p in prob.match(st, level):
        tau = max(chk.inlier_radius * prob.r_t, chk.inlier_spacings * p.gap)
        near = np.flatnonzero(p.d <= tau)
        n_src = prob.normals[0].at(p.i_src[near]) @ st.R.T
        cos = np.abs(np.einsum("ij,ij->i", n_src, prob.normals[1].at(p.i_dst[near])))
        inlier = np.zeros(len(p.d), dtype=bool)
        inlier[near[cos >= chk.normal_cos]] = True
        key = keys[0] if p.i_src is prob.levels[level][0] else keys[1]
        count = np.bincount(key, minlength=8)
        rate = np.bincount(key, weights=inlier, minlength=8) / np.maximum(count, 1)
        rates = np.sort(rate[count >= 0.03 * len(key)])
        out.append((float(inlier.mean()), float(rates[min(1, len(rates) - 1)])))
    st.checked[level] = out
    return out


def loose(prob: Problem, st: State, level: str = "medium") -> str:
    """Why the pose looks wrong, or "" if it does not: no direction has both
    ``check.min_inlier_fraction`` of its points as inliers and an inlier rate of
    ``check.min_octant_rate`` in all but its poorest octant
    (:func:`atlasseg.core.registration.rigid.verdict.inlier_fractions`)."""
    chk = prob.params.check
    stats = inlier_fractions(prob, st, level)
    if any(f >= chk.min_inlier_fraction and r >= chk.min_octant_rate for f, r in stats):
        return ""
    names = " and ".join(
        f"{f:.0%}, octants down to {r:.0%} ({name})" for (f, r), name in zip(stats, ("source", "target"))
    )
    return (
        f"too few sampled points lie near the other surface with agreeing normals: "
        f"{names}; a right pose has {chk.min_inlier_fraction:.0%}, octants down to "
        f"{chk.min_octant_rate:.0%}, in one direction"
    )


def target_orientation(prob: Problem) -> float:
    """+1 when the target's vertex normals point outward (their mean dot product with the
    offset from the centroid is positive, over the full-level samples), -1 when inward,
    0 when unknown (normals estimated from a cloud without faces)."""
    if "orientation" not in prob.verdict_cache:
        nrm = prob.normals[1]
        idx = prob.levels["full"][1]
        pts = prob.tgt[idx]
        side = float(np.einsum("ij,ij->i", nrm.at(idx), pts - pts.mean(axis=0)).mean())
        prob.verdict_cache["orientation"] = float(np.sign(side)) if nrm.oriented else 0.0
    return prob.verdict_cache["orientation"]


def agreement(prob: Problem, st: State) -> list[tuple[float, float, float, float]]:
    """Per direction (source->target, target->source) at the full level: (coverage,
    agreement, aligned inliers, inliers).

    Coverage is the fraction of the sampled points that are inliers: within
    ``check.verdict_radius`` times the inlier radius of
    :func:`atlasseg.core.registration.rigid.verdict.inlier_fractions` of the other surface,
    normals agreeing in either orientation. Agreement is the inlier share of the points
    within ``check.verdict_near`` times that radius of the other surface, the lowest over
    the octants of the cloud's own principal frame that hold at least 3% of its points and
    2% of them near the other surface (1.0 when no octant does). Aligned inliers are those
    whose normals also point the same way (the target's taken outward, see
    :func:`atlasseg.core.registration.rigid.verdict.target_orientation`)."""
    if "verdict" in st.checked:
        return st.checked["verdict"]
    chk = prob.params.check
    keys = octants(prob, "full")
    sign = target_orientation(prob)
    out = []
    for p in prob.match(st, "full"):
        tau = chk.verdict_radius * max(chk.inlier_radius * prob.r_t, chk.inlier_spacings * p.gap)
        near = np.flatnonzero(p.d <= chk.verdict_near * tau)
        n_src = prob.normals[0].at(p.i_src[near]) @ st.R.T
        cos = np.einsum("ij,ij->i", n_src, prob.normals[1].at(p.i_dst[near]))
        hit = (p.d[near] <= tau) & (np.abs(cos) >= chk.normal_cos)
        inlier = np.zeros(len(p.d))
        inlier[near[hit]] = 1.0
        key = keys[0] if p.i_src is prob.levels["full"][0] else keys[1]
        count = np.bincount(key, minlength=8)
        close = np.bincount(key[near], minlength=8)
        rate = np.bincount(key, weights=inlier, minlength=8) / np.maximum(close, 1)
        rates = rate[(count >= 0.03 * len(key)) & (close >= 0.02 * len(key))]
        share = float(rates.min()) if len(rates) else 1.0
        aligned = float((sign * cos[hit] >= chk.normal_cos).sum())
        out.append((float(inlier.mean()), share, aligned, float(hit.sum())))
    st.checked["verdict"] = out
    return out


def pose_reasons(prob: Problem, st: State) -> list[str]:
    """Why the pose ``st`` looks wrong by the rules of
    :func:`atlasseg.core.registration.rigid.verdict.agreement` (none: it passes)."""
    chk = prob.params.check
    stats = agreement(prob, st)
    names = ("atlas", "scan") if len(stats) == 2 else ("atlas",)
    why = []
    poor = [f"{share:.0%} on the {name}" for (_, share, _, _), name in zip(stats, names) if share < chk.min_agreement]
    if poor:
        why.append(
            f"where the surfaces come close they do not lie on each other: only "
            f"{' and '.join(poor)} of the points near the other surface lie near it "
            f"with agreeing normals in every region (a right fit has "
            f"{chk.min_agreement:.0%})"
        )
    if max(cov for cov, _, _, _ in stats) < chk.min_coverage:
        cover = " and ".join(f"{cov:.0%} of the {name}" for (cov, _, _, _), name in zip(stats, names))
        why.append(
            f"too little of the surfaces lie near the other surface: {cover} "
            f"(a right fit has {chk.min_coverage:.0%} of one)"
        )
    hits = sum(h for _, _, _, h in stats)
    if prob.normals[0].oriented and target_orientation(prob) != 0.0 and hits:
        same = sum(a for _, _, a, _ in stats) / hits
        if same < chk.min_orientation:
            why.append(
                f"the matched surfaces face opposite ways ({same:.0%} of the matches "
                f"alike): a mirrored or inside-out atlas"
            )
    return why


def final_verdict(prob: Problem, st: State, notes: list[str]):
    """(failed, message, (inlier fractions, octant rates) of the search's pose check per
    direction, the verdict's (coverage, agreement) per direction)."""
    params, chk = prob.params, prob.params.check
    stats = inlier_fractions(prob, st, "full")
    fractions = [f for f, _ in stats]
    rates = [r for _, r in stats]
    why = pose_reasons(prob, st)
    if st.at_bound:
        lo, hi = prob.bounds
        why.append(f"scale hit its bound ({st.s:.4g}; allowed {lo:.4g}..{hi:.4g})")
    if not math.isfinite(st.rms) or st.rms > chk.fail_rms_fraction * prob.r_t:
        why.append(f"rms {st.rms:.4g} exceeds {chk.fail_rms_fraction:.0%} of the target radius {prob.r_t:.4g}")
    if st.inlier_fraction < chk.fail_inlier_fraction:
        why.append(f"only {st.inlier_fraction:.1%} of the sampled points have a correspondence")
    verdict = [(cov, share) for cov, share, _, _ in agreement(prob, st)]
    if why:
        return True, f"failed: {'; '.join(why)}", (fractions, rates, verdict)
    status = "converged" if st.converged else f"stopped at kmax={params.max_iterations}"
    tail = "".join(f"; {n}" for n in notes)
    return (
        False,
        (f"{status} after {st.iterations} iterations, rms {st.rms:.4g}, {max(fractions):.0%} inliers{tail}"),
        (fractions, rates, verdict),
    )


def assess_pose(
    source,
    target,
    matrix,
    *,
    params: RigidParams = RigidParams(),
    source_faces=None,
    target_faces=None,
) -> str | list[str]:
    """Why the pose ``matrix`` (4, 4), source -> target, looks wrong, or "" if it passes
    the verdict's pose rules (:func:`atlasseg.core.registration.rigid.verdict.pose_reasons`;
    see :class:`atlasseg.core.registration.rigid.RigidCheck`).

    The linear part may be any similarity, reflections included (a mirrored pose). Given
    a stack of poses (k, 4, 4), returns one reason per pose (the clouds are prepared once)."""
    prob, _ = prepare(source, target, params, source_faces, target_faces)
    M = np.asarray(matrix, dtype=np.float64)
    if M.shape[-2:] != (4, 4) or M.ndim not in (2, 3) or not np.isfinite(M).all():
        raise RegistrationError(f"pose must be a finite (4, 4) matrix, got shape {M.shape}")
    reasons = []
    for one in M.reshape(-1, 4, 4):
        A = one[:3, :3]
        det = float(np.linalg.det(A))
        if abs(det) <= 1e-300:
            raise RegistrationError("pose matrix is singular")
        s = abs(det) ** (1.0 / 3.0)
        reasons.append("; ".join(pose_reasons(prob, State(R=A / s, t=one[:3, 3].copy(), s=s))))
    return reasons[0] if M.ndim == 2 else reasons

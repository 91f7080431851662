"""The pose check and the verdict of the rigid stage.

A pose is right when, in at least one direction, enough of the sampled points lie near the
other surface with agreeing normals, all over the cloud (each octant of its own principal
frame); structures found in one mesh only lower one direction only, while a wrong pose
matches a small part of the surfaces in both. The final verdict adds the failure rules of
:class:`atlasseg.core.registration.rigid.RigidCheck` (scale on its bound, RMS, too few
correspondences).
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
    names = " and ".join(f"{f:.0%}, octants down to {r:.0%} ({name})"
                         for (f, r), name in zip(stats, ("source", "target")))
    return (f"too few sampled points lie near the other surface with agreeing normals: "
            f"{names}; a right pose has {chk.min_inlier_fraction:.0%}, octants down to "
            f"{chk.min_octant_rate:.0%}, in one direction")


def final_verdict(prob: Problem, st: State, notes: list[str]):
    """(failed, message, (inlier fractions, octant rates) of the pose check per direction)."""
    params, chk = prob.params, prob.params.check
    stats = inlier_fractions(prob, st, "full")
    fractions = [f for f, _ in stats]
    why = []
    suspicious = loose(prob, st, "full") if params.symmetric else ""
    if suspicious:
        why.append(suspicious)
    if st.at_bound:
        lo, hi = prob.bounds
        why.append(f"scale hit its bound ({st.s:.4g}; allowed {lo:.4g}..{hi:.4g})")
    if not math.isfinite(st.rms) or st.rms > chk.fail_rms_fraction * prob.r_t:
        why.append(f"rms {st.rms:.4g} exceeds {chk.fail_rms_fraction:.0%} of the target "
                   f"radius {prob.r_t:.4g}")
    if st.inlier_fraction < chk.fail_inlier_fraction:
        why.append(f"only {st.inlier_fraction:.1%} of the sampled points have a correspondence")
    rates = [r for _, r in stats]
    if why:
        return True, f"failed: {'; '.join(why)}", (fractions, rates)
    status = "converged" if st.converged else f"stopped at kmax={params.max_iterations}"
    tail = "".join(f"; {n}" for n in notes)
    return False, (f"{status} after {st.iterations} iterations, rms {st.rms:.4g}, "
                   f"{max(fractions):.0%} inliers{tail}"), (fractions, rates)


def assess_pose(source, target, matrix, *, params: RigidParams = RigidParams(),
                source_faces=None, target_faces=None) -> str | list[str]:
    """Why the pose ``matrix`` (4, 4), source -> target, looks wrong, or "" if it passes
    the pose check of :func:`atlasseg.core.registration.rigid.iter_register_rigid` (see
    :class:`atlasseg.core.registration.rigid.RigidCheck`).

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
        reasons.append(loose(prob, State(R=A / s, t=one[:3, 3].copy(), s=s), "full"))
    return reasons[0] if M.ndim == 2 else reasons

"""The rigid stage as one call: prepare the clouds, search the initial pose, refine it and
judge it (:func:`atlasseg.core.registration.rigid.iter_register_rigid`, a generator of progress events that returns a
:class:`atlasseg.core.registration.rigid.RigidResult`; :func:`atlasseg.core.registration.rigid.register_rigid` blocks).
"""

from __future__ import annotations

import math
from collections.abc import Generator

import numpy as np

from atlasseg.core.errors import ConfigError
from atlasseg.core.progress import Progress, run_to_end
from atlasseg.core.registration.rigid.global_search import global_search, refine_found
from atlasseg.core.registration.rigid.icp import State, prepare
from atlasseg.core.registration.rigid.matching import largest_piece
from atlasseg.core.registration.rigid.params import STAGE, RigidParams, RigidResult
from atlasseg.core.registration.rigid.transforms import matrix_to_quaternion, quaternion_to_matrix
from atlasseg.core.registration.rigid.verdict import final_verdict


def iter_register_rigid(
    source: np.ndarray,
    target: np.ndarray,
    *,
    params: RigidParams = RigidParams(),
    source_faces: np.ndarray | None = None,
    target_faces: np.ndarray | None = None,
    target_normals: np.ndarray | None = None,
) -> Generator[Progress, None, RigidResult]:
    """Fit ``target ~ s R source + t`` by robust ICP.

    Parameters
    ----------
    source : (n, 3) float
        Points to move (e.g. the atlas vertices); n >= 4, finite, not collinear.
    target : (m, 3) float
        Fixed points (e.g. the patient vertices).
    params : RigidParams
    source_faces, target_faces : (f, 3) int, optional
        Triangles of the two meshes. With them, components smaller than
        ``trim.speck_fraction`` are left out of the matching and the pose check uses the
        vertex normals (else principal-component normals of the nearest points).
    target_normals : (m, 3) float, optional
        The target's unit vertex normals when already known (else from its faces).

    Yields
    ------
    atlasseg.core.progress.Progress
        ``stage="rigid"``, fraction in [0, 1].

    Returns
    -------
    RigidResult

    Raises
    ------
    RegistrationError
        On degenerate input (wrong shape, NaN, fewer than 4 points, collinear points, faces
        out of range).
    """
    if not isinstance(params, RigidParams):
        raise ConfigError(f"params must be a RigidParams, got {type(params).__name__}")
    prob, kept = prepare(source, target, params, source_faces, target_faces, target_normals)
    yield Progress(STAGE, 0.0, "search trees and samples built")

    def piece():
        # the faces were checked by prepare; the piece's specks are left out there again
        faces = None if target_faces is None else np.asarray(target_faces, dtype=np.int64)
        part = largest_piece(np.asarray(target, dtype=np.float64), faces, params.search.piece_fraction)
        return None if part is None else prepare(source, part[0], params, source_faces, part[1])[0]

    best, n_starts, margin, explored, on = yield from global_search(prob, piece)
    yield Progress(STAGE, 0.7, f"best initial pose: rms {best.rms:.4g}")
    st, notes = yield from refine_found(prob, on, best)
    failed, message, fractions = final_verdict(prob, st, notes)
    yield Progress(STAGE, 1.0, message)
    return make_result(
        st,
        failed,
        message,
        n_candidates=n_starts,
        initial_scale=prob.s0,
        explored=explored,
        ranking_margin=round(margin, 3) if math.isfinite(margin) else None,
        pose_inliers=[round(f, 4) for f in fractions[0]],
        octant_rates=[round(f, 4) for f in fractions[1]],
        coverage=[round(c, 4) for c, _ in fractions[2]],
        agreement=[round(a, 4) for _, a in fractions[2]],
        matched_points=kept,
    )


def make_result(st: State, failed: bool, message: str, **extra) -> RigidResult:
    """The result record of the final state ``st``, its rotation re-orthonormalised
    through its quaternion; ``extra`` goes to :attr:`RigidResult.extra` (floats as float)."""
    R = st.R
    # re-orthonormalise (it already is, to rounding) so that det = +1 exactly to ~1e-15
    q = matrix_to_quaternion(R)
    R = quaternion_to_matrix(q)
    M = np.eye(4)
    M[:3, :3] = st.s * R
    M[:3, 3] = st.t
    return RigidResult(
        matrix=M,
        rotation=R,
        quaternion=q,
        translation=np.asarray(st.t, dtype=np.float64).copy(),
        scale=float(st.s),
        rms=float(st.rms),
        inlier_fraction=float(st.inlier_fraction),
        iterations=int(st.iterations),
        converged=bool(st.converged),
        failed=bool(failed),
        message=message,
        extra={k: (float(v) if isinstance(v, float) else v) for k, v in extra.items()},
    )


def register_rigid(
    source: np.ndarray,
    target: np.ndarray,
    *,
    params: RigidParams = RigidParams(),
    source_faces: np.ndarray | None = None,
    target_faces: np.ndarray | None = None,
) -> RigidResult:
    """Blocking :func:`atlasseg.core.registration.rigid.iter_register_rigid`: the same fit without progress events."""
    return run_to_end(
        iter_register_rigid(source, target, params=params, source_faces=source_faces, target_faces=target_faces)
    )

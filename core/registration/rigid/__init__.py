"""Rigid registration: similarity ICP with a unit quaternion and scale, a global start for
any pose, trimming, and a verdict.

The package re-exports its public names; its modules hold one step each."""

from __future__ import annotations

from atlasseg.core.registration.rigid.icp import (  # noqa: F401
    STAGE,
    RigidCheck,
    RigidParams,
    RigidResult,
    RigidSearch,
    RigidTrim,
    assess_pose,
    iter_register_rigid,
    matching_vertices,
    matrix_to_quaternion,
    quaternion_to_matrix,
    register_rigid,
    similarity_from_correspondences,
)

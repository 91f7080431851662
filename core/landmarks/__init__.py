"""Landmarks attached to the atlas surface, carried through the warp, refined and evaluated.

The package re-exports its public names; its modules hold one step each."""

from __future__ import annotations

from atlasseg.core.landmarks.transfer import (  # noqa: F401
    MAX_SPACINGS,
    NO_REFINE,
    WARN_SPACINGS,
    LandmarkErrors,
    LandmarkRefinement,
    LandmarkRefineParams,
    LandmarkTransfer,
    SurfaceAnchors,
    atlas_anchors,
    attach_landmarks,
    barycentric,
    closest_on_surface,
    evaluate_landmarks,
    landmarks_output_path,
    project_landmarks,
    refine_landmarks,
    transfer_landmarks,
)

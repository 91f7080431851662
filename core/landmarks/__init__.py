"""Landmarks on surfaces: attached to the atlas, carried through the warp, refined, evaluated.

The package re-exports its public names; its modules hold one step each:

* :mod:`atlasseg.core.landmarks.anchoring`: each atlas landmark anchored to the atlas
  surface (triangle and barycentric weights of its closest surface point).
* :mod:`atlasseg.core.landmarks.transfer`: the anchors moved with the warped atlas, refined,
  then put onto the patient surface by closest point; ``missing`` where the anatomy is not
  there (off the surface, or an anchoring bone absent).
* :mod:`atlasseg.core.landmarks.refinement`: the landmark-aware last step, a local fit of
  the warped atlas patch around each landmark to the patient.
* :mod:`atlasseg.core.landmarks.evaluation`: predicted against true landmarks.
"""

from __future__ import annotations

from atlasseg.core.landmarks.anchoring import (  # noqa: F401
    BONE_SPACINGS,
    MAX_SPACINGS,
    WARN_SPACINGS,
    SurfaceAnchors,
    anchoring_bones,
    atlas_anchors,
    attach_landmarks,
    barycentric,
    closest_on_surface,
)
from atlasseg.core.landmarks.evaluation import LandmarkErrors, evaluate_landmarks  # noqa: F401
from atlasseg.core.landmarks.refinement import (  # noqa: F401
    NO_REFINE,
    LandmarkRefinement,
    LandmarkRefineParams,
    refine_landmarks,
)
from atlasseg.core.landmarks.transfer import (  # noqa: F401
    OFF_SURFACE_SPACINGS,
    LandmarkTransfer,
    landmarks_output_path,
    project_landmarks,
    transfer_landmarks,
)

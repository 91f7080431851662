"""Elastic registration: a thin-plate spline (Bookstein) with Rohr's smoothing on farthest-point control points.

The package re-exports its public names; its modules hold one step each:
:mod:`~atlasseg.core.registration.elastic.params` (the ``elastic`` section),
:mod:`~atlasseg.core.registration.elastic.kernel` (the kernel and its blocked evaluation),
:mod:`~atlasseg.core.registration.elastic.tps` (the spline, its fit and the memory guard),
:mod:`~atlasseg.core.registration.elastic.control` (control points and the patient's side),
:mod:`~atlasseg.core.registration.elastic.matching` (correspondences, point-to-plane fit) and
:mod:`~atlasseg.core.registration.elastic.register` (the coarse-to-fine registration)."""

from __future__ import annotations

from atlasseg.core.registration.elastic.control import (  # noqa: F401
    ElasticTarget,
    control_points,
    farthest_point_sampling,
    prepare_target,
)
from atlasseg.core.registration.elastic.params import (  # noqa: F401
    KERNELS,
    ElasticMatching,
    ElasticParams,
)
from atlasseg.core.registration.elastic.register import (  # noqa: F401
    ElasticResult,
    iter_register_elastic,
    register_elastic,
)
from atlasseg.core.registration.elastic.tps import (  # noqa: F401
    ThinPlateSpline,
    TPSSystem,
    Warp,
    chunk_bytes,
    fit_tps,
    max_control_for,
    system_bytes,
)

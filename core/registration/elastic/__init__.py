"""Elastic registration: a thin-plate spline (Bookstein) with Rohr's smoothing on farthest-point control points.

The package re-exports its public names; its modules hold one step each."""

from __future__ import annotations

from atlasseg.core.registration.elastic.register import (  # noqa: F401
    KERNELS,
    ElasticMatching,
    ElasticParams,
    ElasticResult,
    ElasticTarget,
    ThinPlateSpline,
    TPSSystem,
    Warp,
    chunk_bytes,
    control_points,
    farthest_point_sampling,
    fit_tps,
    iter_register_elastic,
    max_control_for,
    prepare_target,
    register_elastic,
    system_bytes,
)

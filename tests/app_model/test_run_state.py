"""The run state without Qt: the progress bar's stage shares and the worker's generator, which
reads the inputs, runs the pipeline and makes the result's document and stage frames."""

from __future__ import annotations

import numpy as np
import pytest

from atlasseg.app.model.frames import StageFrames
from atlasseg.app.model.run_state import STAGE_WEIGHTS, _run_generator, _with_document, overall_fraction
from atlasseg.core.progress import Progress
from atlasseg.core.runs.params import SegmentParams
from atlasseg.core.runs.pipeline import STAGES, StageResult
from tests.helpers import bundled_atlas, decimated_atlas


def test_progress_shares_add_up_and_grow_with_the_run():
    assert set(STAGE_WEIGHTS) == set(STAGES)
    assert sum(STAGE_WEIGHTS.values()) == pytest.approx(1.0)
    steps = [overall_fraction(s, f) for s in STAGES for f in (0.0, 0.5, 1.0)]
    assert steps == sorted(steps) and steps[0] == 0.0 and steps[-1] == pytest.approx(1.0)
    assert overall_fraction("rigid", 7.0) == overall_fraction("rigid", 1.0)  # clipped to its stage


@pytest.mark.slow
def test_the_worker_generator_segments_and_makes_the_document():
    atlas = decimated_atlas(bundled_atlas(), 6000)
    rng = np.random.default_rng(3)
    angle = np.radians(25.0)
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    patient = atlas.with_points(atlas.points @ rot.T + rng.normal(0.0, 0.05, 3))
    gen = _with_document(_run_generator(atlas, patient, SegmentParams(preset="fast")), "patient (segmented)")
    events = []
    try:
        while True:
            events.append(next(gen))
    except StopIteration as stop:
        _, _, result, _, doc = stop.value
    assert any(isinstance(e, Progress) for e in events)
    frames = [e for e in events if isinstance(e, StageFrames)]
    assert [f.stage for f in frames] == ["inputs", *STAGES]  # every stage drawn from worker arrays
    assert all(isinstance(f.result, StageResult) and f.meshes for f in frames[1:])
    assert doc.mesh.n_points == patient.n_points
    np.testing.assert_array_equal(doc.mesh.labels, result.mesh.labels)
    agree = np.mean(result.mesh.labels == atlas.labels)  # the same mesh, rotated: labels come back
    assert agree > 0.95, agree
